"""Closing the loop over hidden plants: identify each from one logged run, re-tune on it, compare.

    python -m experiments.studies.close_loop [--config C.toml] [--plants N] [--first I] [--seed S]
                                     [--log-horizon S] [--horizon S] [--iterations N]
                                     [--tune-horizon full|windows] [--max-windows N]
                                     [--ident-iterations N] [--experiment excite|task]
                                     [--guard-draws N] [--calibration K] [--profile] [--coverage-only]
                                     [--out DIR] [--oracle] [--no-figure]
    python -m experiments.studies.close_loop --merge DIR [DIR ...] [--out DIR]

1. Hidden plants: --plants draws (default 16) of the Monte Carlo sampler (tuning.plants.parse_spec
   / sample_models over the config's [montecarlo] table) from a seed of their own (--seed,
   default 2024: robust training draws from 1, the held-out checks from 7 and 99), with the
   study's nonlinearities on ([montecarlo] plant: dead zone, hysteresis, friction) and each
   plant's own encoder noise.
2. Tuning on the nominal plant, once: the same gain set for every hidden plant (--nominal-gains
   G: the gains.json G of ``hydrojax tune`` on the same config instead, today's default tune:
   robust over the [montecarlo] prior). ``make_tuner``:
   the nominal tracking loss (tuning.objective.nominal_loss) with the [tuning] bounds, weights and
   optimiser of ``hydrojax tune``, at most --iterations iterations, on the evaluation horizon of
   the task: all of it (--tune-horizon full) or the [tuning] windows spread over it
   (--tune-horizon windows, the default: with the study's nonlinearities on, one value+grad of the
   whole task costs several times that of the windows).
3. Per hidden plant: one logged run (--experiment excite, the default: the designed multi-sine
   of ``hydrojax excite`` around task.q_nominal, --log-horizon seconds, default 8; --experiment
   task: the first --log-horizon seconds of the task), under the default gains; positions as the
   encoder saw them, noise included, currents, and load pressures with ``--pressure-noise`` [Pa]
   of sensor noise (``--no-pressures``: positions and currents only); identification
   (tuning.identify) of the parameters in ``NAMES`` on the nominal arm with the same plant
   options, on all windows of the log (--max-windows N: at most N), --ident-iterations
   Levenberg-Marquardt iterations per fit (default 40); each row gets the truth, whether its
   95 % interval holds it and its z = log(estimate / truth) / σ (σ and the intervals calibrated as
   identify's, ``--calibration 1``: uncalibrated, what the calibration is measured on). Then tuning on the identified
   plant with the same loss (``--oracle``: also on the hidden plant itself) from the start gains
   (the defaults, or with ``--retune-from nominal`` the gains tuned on nominal: a user's gains
   before the identification), and the guard of ``hydrojax tune`` (``tuning.posterior.guard``:
   the tuned gains kept only if certified stable on the identified plant and better than the
   start gains on --guard-draws draws of the identification's posterior, its undetermined
   parameters from the [montecarlo] prior, else the start gains). One compiled value+grad serves every plant:
   the model is its argument. ``--coverage-only``: identification alone, and the coverage table
   (per parameter: covered, of how many determined, median |z|).
4. Every gain set (defaults, tuned on nominal, tuned on identified) on each hidden plant, encoder
   noise included, over --horizon (default 0: the whole task): the paper's Table-1 form per plant;
   then the medians across plants (a diverged run counts as the worst), which gain set has the
   lowest RMS 3-D error on each plant, and on how many plants the gains tuned on the identified
   plant beat those tuned on the nominal one.

Writes DIR/results.json after every plant ("plants_done" of "plants"; per plant the hidden
factors, the identification table and its summary, the Table-1 errors of each gain set; the
medians, the wins; wall times), per plant i DIR/hidden_run_<i>.csv (the logged run),
DIR/identified_<i>.toml and DIR/posterior_<i>.json (``tuning.posterior``: the guard's draws can be
drawn again from it), and at the end DIR/close_loop.png (each plant's RMS 3-D error of each
gain set). Ctrl-C drops the plant in flight: results.json keeps the plants finished, exit 130.

Cost: compiling (the identification's programs, the two tuning losses' value+grad, the
rollouts) happens once, on the first plant; each further plant is mostly its identification
(the Levenberg-Marquardt iterations over the windows' exact forward-mode derivatives), then its
tuning. The defaults take hours on a 2-core CPU (--coverage-only: the identifications alone); --max-windows, --ident-iterations and
--iterations trade the identification's and the tuning's convergence for time, --plants 2
--log-horizon 4 --horizon 8 makes a smoke run.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from experiments.runtime import errors, files
from experiments.lab.close_loop_tables import (  # noqa: F401 (STATS: the Table-1 entries, for the tests)
    STATS,
    coverage_table,
    coverage_text,
    identification_summary,
    identification_text,
    medians,
    summary_text,
    table1_entry,
    tally,
    true_values,
    winner,
)

# identified: the hidden plant's sampled parameters (V_t only through beta_e / V_t, which the
# replay cannot split: beta_e absorbs it) plus viscous friction; encoder noise is not a dynamic
# parameter
NAMES = ("beta_e", "C_tm", "Cd_w", "F_c", "B_m", "dead_zone", "hysteresis", "threshold", "hyd.P_s", "payload")
DEFAULTS, NOMINAL, IDENTIFIED, ORACLE = "defaults", "tuned on nominal", "tuned on identified", "tuned on hidden"
SEED = 2024  # robust training draws its plants from seed 1, the held-out checks from 7 and 99
MAX_PLANTS = 10_000


def hidden_plants(model, mc: dict, seed: int, *, N: int):
    """(N hidden ``Model``s, their sampled factors: per plant name → number or (n,) list): plants
    0..N−1 of the Monte Carlo sample of ``seed`` over ``mc['params']`` (plant i does not depend on
    N beyond i)."""
    import jax

    from tuning import plants

    spec = plants.parse_spec(mc["params"])
    key = jax.random.PRNGKey(seed)
    draws, models, axes, _ = plants.sample(model, spec, key, N=N)
    factors = {k: v.tolist() for k, v in draws.items()}
    return ([canonical(plants.plant_at(models, axes, i)) for i in range(N)],
            [{k: v[i] for k, v in factors.items()} for i in range(N)])


def canonical(model):
    """``model`` with every leaf a strongly typed array of its own dtype: the nominal arm, a
    sampled plant and an identified one then have the same abstract values, and a function
    compiled for one runs the others without retracing."""
    import jax
    import jax.numpy as jnp

    return jax.tree.map(lambda x: jnp.asarray(x, jnp.asarray(x).dtype), model)


def make_tuner(model0, ref, rcfg, gains0, cfg: dict, iterations: int, horizon: str):
    """(tune, description of the loss). ``tune(model, log=None) -> (gains, optimiser result)``
    tunes ``gains0`` on ``model`` along ``ref`` with the loop choices ``rcfg``: the nominal
    tracking loss (``tuning.objective.nominal_loss``; ``horizon`` 'full', or 'windows': the
    [tuning] windows) with the [tuning] bounds, weights and optimiser of ``hydrojax tune``, at most
    ``iterations``. The calls share one compiled value+grad (θ, model) → ((loss, aux), grad),
    compiled at the first call and for no other model of the structure of ``model0`` (the
    optimiser's trace guard raises if one retraced)."""
    import functools

    from experiments.runtime import build, config
    from tuning import grad, objective, params
    from tuning import solvers

    tcfg = cfg["tuning"]
    bounds = build.make_bounds(tcfg, gains0)
    weights = config.make(cfg, "tuning.weights")
    kw = {**build.horizon(tcfg), "horizon": horizon, "gains0": gains0}

    def loss(theta, model):
        return objective.nominal_loss(model, ref, rcfg, bounds, weights, **kw)[0](theta)

    opt_cfg = config.make(cfg, "tuning", iterations=iterations)
    compiled = grad.value_and_grad(loss, opt_cfg.mode)
    theta0 = params.from_gains(gains0, bounds)

    def tune(model, log=None):
        model = canonical(model)
        vg, traces = compiled
        res = solvers.minimise(functools.partial(loss, model=model), theta0, cfg=opt_cfg, progress=log,
                               compiled=(lambda theta: vg(theta, model), traces))
        return params.to_gains(res.best_theta, bounds), res

    return tune, objective.nominal_loss(model0, ref, rcfg, bounds, weights, **kw)[1]


def logged_run(hidden, gains, ref, *, rcfg, key, path, pressures: bool, pressure_noise: float, rng_seed):
    """One run of ``gains`` on ``hidden`` along ``ref`` with ``rcfg``, logged as a controller
    logs it (``hydrojax.io.runlog``): positions as the encoder saw them (noise from ``key``), valve
    currents, and with ``pressures`` the load pressures plus ``pressure_noise`` [Pa] of Gaussian
    noise (numpy generator of ``rng_seed``). Written to ``path`` (CSV) and read back: the
    ``RunLog``."""
    import numpy as np

    from hydrojax import plant
    from hydrojax.io import runlog
    from hydrojax.rollout import rollout_jit
    from hydrojax.sensors import noise as plant_noise

    K = ref.q_d.shape[0] - 1
    noise = plant_noise(key, K, hidden.nl.encoder_noise)
    traj = rollout_jit(hidden, gains, ref.q_d, rcfg, noise)
    P0 = plant.rest_state(hidden, ref.q_d[0], rcfg.plant)[0].P_L
    t, q, u, P = runlog.log_from_rollout(ref.t, ref.q_d[0], P0, traj=traj, noise=noise, pressures=pressures)
    if P is not None:
        P = P + pressure_noise * np.random.default_rng(rng_seed).standard_normal(P.shape)
    return runlog.read_log(runlog.write_log(path, t, q, u, P), n=hidden.n)


def evaluate_on(hidden, gain_sets: dict, ref, rcfg, noise) -> dict:
    """Label → ``hydrojax.analysis.metrics.evaluate`` table of each gain set rolled out on ``hidden`` along
    ``ref`` with ``rcfg`` and the (K, n) encoder noise ``noise``."""
    from hydrojax.analysis import metrics

    return {label: metrics.evaluate(hidden, g, ref, rcfg, noise=noise).table for label, g in gain_sets.items()}


def experiment_reference(run, cfg: dict, args):
    """The ``Reference`` of the designed experiment (``tuning.excite.design`` around
    task.q_nominal, --log-horizon seconds, the defaults of ``hydrojax excite``) on the nominal arm."""
    from tuning import excite
    from experiments.runtime import build
    from hydrojax.analysis.operating import with_model_basis
    from hydrojax.joint_path import JointTask, make_joint_reference

    q_c = build.parts(cfg, model=run.model).q_nominal
    t, q_d, _, _, _ = excite.design(run.model, q_c, run.rcfg.L, duration=args.log_horizon)
    return with_model_basis(run.model, make_joint_reference(run.model, JointTask(t=t, q=q_d, source="designed "
                                                                                "excitation"), run.rcfg.L), run.rcfg)


def calibration(args) -> float:
    """The identification intervals' κ: --calibration, else identify's ``CALIBRATION``."""
    from tuning import identify as idf

    return idf.CALIBRATION if args.calibration is None else args.calibration


def identify_plant(args, run, rcfg_h, *, hid, key, i, out, ref_log):
    """Plant ``hid``'s logged run of ``ref_log`` and its identification (``tuning.identify`` of
    ``NAMES``), the truth and the z-score of each row added: (result, wall times)."""
    import math
    import time

    from tuning import identify as idf

    w = {}
    t0 = time.perf_counter()
    log = logged_run(hid, run.gains, ref_log, rcfg=rcfg_h, key=key, path=out / f"hidden_run_{i}.csv",
                     pressures=not args.no_pressures, pressure_noise=args.pressure_noise, rng_seed=[args.seed, i])
    w["log"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    try:
        res = idf.identify(run.model, rcfg_h.plant, [log], names=NAMES,
                           cfg=idf.IdentConfig(window=args.window, max_windows=args.max_windows,
                                               iterations=args.ident_iterations, calibration=calibration(args),
                                               profile=args.profile),
                           progress=lambda line: print("  " + line, flush=True))
    except ValueError as err:  # a log too short for one window, a bad window: one line, exit 2
        raise errors.UserError(f"{' '.join(str(err).split())} (lengthen --log-horizon or shorten --window)") from None
    w["identification"] = time.perf_counter() - t0
    truth = true_values(res, hid, run.model)
    for r in res.table:
        lo, hi = r["ci95"]
        r["true"] = truth[r["name"]]
        r["true_inside_ci95"] = bool(lo <= r["true"] <= hi)
        ok = math.isfinite(r.get("std_log", math.inf)) and r["true"] > 0 and r["estimate"] > 0
        r["z"] = math.log(r["estimate"] / r["true"]) / r["std_log"] if ok else None
    return res, w


def guard_on_posterior(model_id, res, gains0, *, gains1, ref, rcfg, draws: int, seed: int, cert_rcfg=None, prior=None):
    """(accept, why) of ``tuning.posterior.guard`` for the gains ``gains1`` tuned on the identified
    plant ``model_id`` against the start gains ``gains0``: the certificate of ``gains1`` on
    ``model_id`` (``hydrojax.analysis.stability.analyse``) and both gain sets on ``draws`` plants from the
    identification's posterior (``res``; its undetermined parameters from ``prior``, the
    [montecarlo] ``tuning.plants.Spec``, as ``hydrojax tune`` draws them) over ``ref`` with the
    loop choices ``rcfg``, encoder noise on; the certificate with ``cert_rcfg`` (default ``rcfg``;
    hydrojax tune certifies the config's loop)."""
    import jax

    from hydrojax.analysis import stability
    from tuning import montecarlo as mc
    from tuning import plants, posterior

    post = posterior.Posterior(**{k: v for k, v in _posterior_fields(res).items()})
    models, axes = posterior.draws(model_id, post, draws, seed, prior=prior)
    keys = plants.plant_keys(jax.random.PRNGKey(seed), draws)
    held = {}
    for label, g in (("start", gains0), ("tuned", gains1)):
        held[label] = mc.summarise(mc.evaluate(models, axes, g, ref.q_d, ref.p_d, rcfg, keys, chunk=draws, ff=ref.ff),
                                   model_id.body.joint_names, rcfg.e_guard)
    cert = stability.analyse(model_id, gains1, ref.q_d, cert_rcfg or rcfg, n_points=stability.DEFAULT_POINTS)
    return posterior.guard(cert, held, "start", "tuned")


def _posterior_fields(res) -> dict:
    """``tuning.posterior.Posterior`` fields of an identification result (``posterior.to_json``)."""
    import numpy as np

    from tuning import posterior

    d = posterior.to_json(res)
    return {"labels": d["labels"], "parameters": d["parameters"], "joints": d["joints"],
            "cov": np.asarray(d["cov_log"]), "finite": np.asarray(d["finite"]), "source": "identification",
            "theta": np.asarray(d["theta"])}


def _coverage_study(args, out, run, rcfg_h, hidden, ref_log, doc, write, stop, walls) -> int:
    """--coverage-only: per hidden plant its logged experiment and identification; the coverage
    table after every plant (results.json "coverage")."""
    import jax

    from tuning import interrupt

    walls["per_plant"] = []
    for i, hid in enumerate(hidden, start=args.first):
        print(f"\n=== hidden plant {i + 1}/{args.plants} (index {i}) ===", flush=True)
        key = jax.random.fold_in(jax.random.PRNGKey(args.seed), i)
        try:
            with interrupt.abortable():
                res, w = identify_plant(args, run, rcfg_h, hid=hid, key=jax.random.fold_in(key, 1), i=i, out=out, ref_log=ref_log)
        except KeyboardInterrupt:
            return stop("the logged run or the identification", i)
        summ = identification_summary(res.table)
        print(identification_text(res.table))
        print(f"plant {i}: {summ['determined']} of {summ['unknowns']} determined, {summ['determined_true_inside_ci95']} "
              f"inside; identification {w['identification']:.0f} s", flush=True)
        doc["per_plant"].append({"index": i, "identification": {"summary": summ, "parameters": res.table,
                                                                "fit": res.fit, "seconds": w["identification"]},
                                 "wall_s": w})
        walls["per_plant"].append(w)
        doc["plants_done"] = i + 1 - args.first
        doc["coverage"] = coverage_table(doc["per_plant"])
        write()
        print(coverage_text(doc["coverage"]), flush=True)
    return 0


def main(argv=None) -> int:
    from experiments.runtime import flags

    ap = argparse.ArgumentParser(prog="python -m experiments.studies.close_loop", description=__doc__.splitlines()[0],
                                 parents=[flags.config("TOML config (default: built-in arm, the paper's circle, default [montecarlo])"), flags.out("out/close_loop"),
                                          flags.seed(SEED, "the hidden plants' Monte Carlo draws"),
                                          flags.horizon("tune and evaluate on")])
    ap.add_argument("--plants", type=int, default=16, help="hidden plants (default 16)")
    ap.add_argument("--first", type=int, default=0,
                    help="start at hidden plant FIRST (0-based): plants FIRST..PLANTS-1, to share a study between "
                         "processes or machines (each plant's draws, log and noise do not depend on the others)")
    ap.add_argument("--log-horizon", type=float, default=8.0, help="[s] length of each logged run (default 8)")
    ap.add_argument("--iterations", type=int, default=15, help="tuning iterations per gain set")
    ap.add_argument("--tune-horizon", choices=("full", "windows"), default="windows",
                    help="the tuning loss over all of the horizon, or over the [tuning] windows spread over it")
    ap.add_argument("--window", type=int, default=500, help="identification window [periods]")
    ap.add_argument("--max-windows", type=int, default=0, help="identification windows at most, evenly spaced (0: all, the default)")
    ap.add_argument("--ident-iterations", type=int, default=40,
                    help="Levenberg-Marquardt iterations per identification fit (default 40)")
    ap.add_argument("--pressure-noise", type=float, default=5e4, help="[Pa] std of the logged pressures' noise")
    ap.add_argument("--no-pressures", action="store_true", help="log positions and currents only")
    ap.add_argument("--experiment", choices=("excite", "task"), default="excite",
                    help="the logged run: the designed multi-sine of hydrojax excite (default) or the first "
                         "--log-horizon seconds of the task")
    ap.add_argument("--guard-draws", type=int, default=16,
                    help="posterior draws the guard compares the identified tuning with the defaults on (0: no guard)")
    ap.add_argument("--calibration", type=float, default=None, metavar="K",
                    help="identification intervals K times the robust ones (default: identify's calibration; 1: "
                         "uncalibrated, to measure it)")
    ap.add_argument("--profile", action="store_true",
                    help="profile-likelihood intervals for the non-smooth parameters too (identify --profile)")
    ap.add_argument("--coverage-only", action="store_true",
                    help="identify only (no tuning, no evaluation): the coverage of the 95 %% intervals")
    ap.add_argument("--nominal-gains", default="", metavar="GAINS_JSON",
                    help="the 'tuned on nominal' gain set from this gains.json (hydrojax tune's default robust tune "
                         "on the config) instead of the study's own tuning of the nominal loss")
    ap.add_argument("--retune-from", choices=("defaults", "nominal"), default="defaults",
                    help="the gains each identified plant's retune starts from and its guard falls back to: the "
                         "defaults, or the gains tuned on nominal (a user's gains before the identification)")
    ap.add_argument("--oracle", action="store_true", help="also tune on each hidden plant itself")
    ap.add_argument("--no-figure", action="store_true", help="no close_loop.png")
    ap.add_argument("--merge", nargs="+", default=None, metavar="DIR",
                    help="run nothing: merge the results.json of a study's shares (--first, one clean commit) into "
                         "--out's results.json, and print its tables")
    args = ap.parse_args(argv)
    from experiments.runtime.session import started, study_prog

    if args.merge:
        with started(study_prog("close_loop"), args, config=False) as (_, out):
            return _merge(args.merge, out)
    errors.int_flag("--plants", args.plants, least=1, most=MAX_PLANTS)
    errors.int_flag("--first", args.first, least=0, most=args.plants - 1)
    errors.int_flag("--seed", args.seed)
    errors.number_flag("--log-horizon", args.log_horizon, above=0.0)
    errors.int_flag("--iterations", args.iterations, least=0, most=100_000)
    errors.int_flag("--window", args.window, least=2)
    errors.int_flag("--max-windows", args.max_windows, least=0)
    errors.int_flag("--ident-iterations", args.ident_iterations, least=1, most=100_000)
    errors.int_flag("--guard-draws", args.guard_draws, least=0, most=4096)
    errors.number_flag("--pressure-noise", args.pressure_noise, least=0.0)
    errors.number_flag("--calibration", args.calibration, least=1.0)
    with started(study_prog("close_loop"), args) as (cfg, out):
        errors.horizon_flag("--horizon", args.horizon, cfg["controller"]["L"])
        errors.horizon_flag("--log-horizon", args.log_horizon, cfg["controller"]["L"])
        return _run(args, cfg, out)


def _merge(dirs: list, out: Path) -> int:
    """--merge: the shares' DIR/results.json into one (``close_loop_tables.merge``), written to
    out/results.json; its tables printed. A missing or unreadable share, or shares that are not one
    study: one line, exit 2."""
    import json

    from experiments.lab.close_loop_tables import merge

    docs = []
    for d in dirs:
        path = Path(d) / "results.json"
        try:
            docs.append(json.loads(path.read_text(encoding="utf-8")))
        except (OSError, ValueError) as err:
            raise errors.UserError(f"--merge: {path}: not a readable results.json ({err})") from None
    try:
        doc = merge(docs)
    except (ValueError, KeyError, TypeError) as err:
        raise errors.UserError(f"--merge: {err}") from None
    files.write_json(out / "results.json", doc, indent=1)
    print(summary_text(doc["per_plant"], doc["medians"]))
    print(coverage_text(doc["coverage"]))
    print(f"wrote {out / 'results.json'}: {doc['plants']} plants of seed {doc['seed']} from {len(docs)} shares")
    return 0


def _run(args, cfg, out: Path) -> int:
    from experiments.runtime import build
    from tuning import interrupt

    t_all = time.perf_counter()
    with errors.user_errors():
        run = build.build(cfg)
    if args.horizon > 0:
        run = run._replace(ref=build.truncate(run.ref, args.horizon, run.rcfg.L))
    rcfg_h = build.study_rcfg(run.rcfg, cfg)
    with errors.user_errors():
        hidden, factors = hidden_plants(run.model, cfg["montecarlo"], args.seed, N=args.plants)
    hidden, factors = hidden[args.first:], factors[args.first:]  # --first: plants first..N-1 (a share of a study)
    print(f"{args.plants} hidden plants: Monte Carlo draws of seed {args.seed}, plant options {rcfg_h.plant}; "
          f"task {float(run.ref.t[-1]):.1f} s, logged runs {args.log_horizon:g} s", flush=True)
    with interrupt.watching():
        return _study(args, cfg, out, run, rcfg_h, hidden, factors, t_all)


def _study(args, cfg, out, run, rcfg_h, hidden, factors, t_all) -> int:
    """Steps 2-4 of the module doc over the ``hidden`` plants (their sampled ``factors``), under
    ``tuning.interrupt.watching()``; results.json after every plant. Returns the exit status."""
    import jax
    import numpy as np

    from experiments.runtime import build, gains_io, report
    from experiments.runtime.toml_writer import identified_tables, write_toml
    from hydrojax.arm import DEFAULT_PARAMS, load_params
    from hydrojax.sensors import noise as plant_noise
    from tuning import identify as idf
    from tuning import interrupt, plants, posterior

    L, names = run.rcfg.L, run.model.body.joint_names
    gj = lambda g: gains_io.gains_to_json(g, L, names)  # noqa: E731
    arm_params = load_params(cfg["arm"]["params"] or DEFAULT_PARAMS)
    ref_log = experiment_reference(run, cfg, args) if args.experiment == "excite" else build.truncate(run.ref, args.log_horizon, L)
    Ke = run.ref.q_d.shape[0] - 1
    doc = {"plants": args.plants - args.first, "first": args.first, "plants_done": 0, "seed": args.seed, "plant": vars(rcfg_h.plant),
           "uncertainty": cfg["montecarlo"]["params"],
           "log": {"seconds": float(ref_log.t[-1]), "pressures": not args.no_pressures,
                   "pressure_noise_Pa": None if args.no_pressures else args.pressure_noise},
           "identification": {"names": list(NAMES), "window": args.window, "max_windows": args.max_windows,
                              "iterations_per_fit": args.ident_iterations,
                              "calibration": calibration(args)},
           "evaluation_horizon_s": float(run.ref.t[-1]), "per_plant": [], "medians": None, "wins": None,
           "identified_beats_nominal": None, "interrupted": None, "config": cfg}
    walls = {"setup": time.perf_counter() - t_all}

    def write():
        doc["wall_s"] = {**walls, "total": time.perf_counter() - t_all}
        files.write_json(out / "results.json", doc, indent=1, with_provenance=True)

    def stop(during: str, plant: int | None = None) -> int:
        doc["interrupted"] = {"during": during, "plant": plant}
        write()
        raise errors.Interrupted(f"{doc['plants_done']} of {doc['plants']} plants done (stopped during {during}); "
                                 f"partial results in {out / 'results.json'}")

    if args.coverage_only:
        return _coverage_study(args, out, run, rcfg_h, hidden, ref_log, doc, write, stop, walls)
    # 1. the nominal plant's gains: one tuning for every hidden plant (or --nominal-gains: hydrojax tune's)
    if not args.nominal_gains:
        tune_nom, desc = make_tuner(run.model, run.ref, run.rcfg, run.gains, cfg, args.iterations, args.tune_horizon)
    if args.nominal_gains:
        with errors.user_errors():
            g_nom = gains_io.gains_for(run, args.nominal_gains)
        doc["tuned_on_nominal"] = {"gains": gj(g_nom), "file": str(args.nominal_gains)}
        print(f"\ntuned on the nominal prior: the gains of {args.nominal_gains}", flush=True)
    else:
        print(f"\ntuning on the nominal plant ({args.iterations} iterations at most, loss over {desc})", flush=True)
        t0 = time.perf_counter()
        try:  # a Ctrl-C in the first value+grad raises; in an iteration it stops the optimiser
            g_nom, res_nom = tune_nom(run.model)
        except KeyboardInterrupt:
            res_nom = None
        walls["tuning_on_nominal"] = time.perf_counter() - t0
        if res_nom is None or res_nom.stopped == "interrupted":
            return stop("the tuning on the nominal plant")
        doc["tuned_on_nominal"] = {"gains": gj(g_nom), "stopped": res_nom.stopped, "iterations": res_nom.iterations,
                                   "evaluations": res_nom.evaluations, "first_evaluation_s": res_nom.compile_s,
                                   "traces": res_nom.traces, "wall_s": walls["tuning_on_nominal"]}
        print(f"  {res_nom.iterations} iterations ({res_nom.stopped}), {walls['tuning_on_nominal']:.0f} s "
              f"(first value+grad, compiling included: {res_nom.compile_s:.1f} s)", flush=True)
    # the retune on each identified plant starts from, and its guard compares with, the defaults or
    # (--retune-from nominal) the gains tuned on nominal: a user's gains before the identification
    start = g_nom if args.retune_from == "nominal" else run.gains
    tune_id, desc = make_tuner(run.model, run.ref, rcfg_h, start, cfg, args.iterations, args.tune_horizon)
    doc["tuning"] = {"loss": "tuning.objective.nominal_loss", **desc, "iterations_max": args.iterations,
                     "retune_from": args.retune_from}

    walls["per_plant"] = []
    for i, (hid, fac) in enumerate(zip(hidden, factors), start=args.first):
        if interrupt.requested():
            return stop("the bookkeeping between plants", i)
        t_p = time.perf_counter()
        print(f"\n=== hidden plant {i + 1}/{args.plants} (index {i}) ===", flush=True)
        for k, v in fac.items():
            print(f"  {k:<14} {np.round(v, 3).tolist()}")
        key = jax.random.fold_in(jax.random.PRNGKey(args.seed), i)
        try:
            with interrupt.abortable():  # logging, identification and evaluation: a Ctrl-C drops the plant
                res, w = identify_plant(args, run, rcfg_h, hid=hid, key=jax.random.fold_in(key, 1), i=i, out=out, ref_log=ref_log)
        except KeyboardInterrupt:
            return stop("the logged run or the identification", i)
        summ = identification_summary(res.table)
        print(f"identification ({w['identification']:.0f} s, {res.fit['windows']} windows, iterations "
              f"{res.fit['iterations']}): {summ['determined']} of {summ['unknowns']} determined, "
              f"{summ['determined_true_inside_ci95']} of those inside their 95 % interval", flush=True)
        print(identification_text(res.table))
        model_id = idf.identified_model(run.model, res)
        payload = next(r["estimate"] for r in res.table if r["parameter"] == "payload")
        write_toml(out / f"identified_{i}.toml", identified_tables(arm_params, res, payload),
                   f"# experiments.studies.close_loop: hidden plant {i}, identified")
        if res.cov is not None:  # the identification's posterior, which the guard drew from
            files.write_json(out / f"posterior_{i}.json", posterior.to_json(res), with_provenance=True)

        tuned = {}
        for label, model in [(IDENTIFIED, model_id)] + ([(ORACLE, hid)] if args.oracle else []):
            print(f"tuning on the {label.split(' on ')[1]} plant", flush=True)
            t0 = time.perf_counter()
            try:
                g, r_ = tune_id(model)
            except KeyboardInterrupt:
                r_ = None
            w[label] = time.perf_counter() - t0
            if r_ is None or r_.stopped == "interrupted":
                return stop(f"the tuning on plant {i}'s {label.split(' on ')[1]} model", i)
            tuned[label] = (g, r_)
            print(f"  {r_.iterations} iterations ({r_.stopped}), {w[label]:.0f} s (first value+grad "
                  f"{r_.compile_s:.1f} s)", flush=True)

        if args.guard_draws > 0:  # retuning that never hurts: the guard of hydrojax tune on the posterior
            t0 = time.perf_counter()
            try:
                with interrupt.abortable():
                    ok, why = guard_on_posterior(model_id, res, start, gains1=tuned[IDENTIFIED][0], ref=run.ref, rcfg=rcfg_h,
                                                 draws=args.guard_draws, seed=args.seed + i, cert_rcfg=run.rcfg,
                                                 prior=plants.parse_spec(cfg["montecarlo"]["params"]))
            except KeyboardInterrupt:
                return stop(f"the guard on plant {i}", i)
            w["guard"] = time.perf_counter() - t0
            print(f"guard ({w['guard']:.0f} s): {'tuned gains kept' if ok else 'START gains kept'}: {why}", flush=True)
            if not ok:
                tuned[IDENTIFIED] = (start, tuned[IDENTIFIED][1])
            w["guard_accepted"], w["guard_why"] = ok, why
        gain_sets = {DEFAULTS: run.gains, NOMINAL: g_nom} | {k: v[0] for k, v in tuned.items()}
        t0 = time.perf_counter()
        noise_e = plant_noise(jax.random.fold_in(key, 2), Ke, hid.nl.encoder_noise)
        try:
            with interrupt.abortable():
                tables = evaluate_on(hid, gain_sets, run.ref, rcfg_h, noise_e)
        except KeyboardInterrupt:
            return stop(f"the evaluation on plant {i}", i)
        w["evaluation"] = time.perf_counter() - t0
        w["total"] = time.perf_counter() - t_p
        errs_mm = {k: t["errors_mm"] for k, t in tables.items()}
        print(f"every gain set on hidden plant {i}, {float(run.ref.t[-1]):.1f} s of the task (encoder noise on):")
        print(report.table1(errs_mm, rms_3d=True), flush=True)
        entry = {
            "index": i, "factors": fac,
            "identification": {"summary": summ, "parameters": res.table, "not_identified": res.skipped,
                               "fit": res.fit, "seconds": w["identification"]},
            "tuned": {k: {"gains": gj(g), "stopped": r_.stopped, "iterations": r_.iterations,
                          "evaluations": r_.evaluations, "first_evaluation_s": r_.compile_s, "traces": r_.traces,
                          "wall_s": w[k]}
                      for k, (g, r_) in tuned.items()},
            "table1_on_hidden": tables, "errors_mm": errs_mm, "winner": winner(errs_mm),
            "identified_beats_nominal": table1_entry(errs_mm[IDENTIFIED], "rms_3d", None) < table1_entry(errs_mm[NOMINAL], "rms_3d", None),
            "wall_s": w,
        }
        doc["per_plant"].append(entry)
        walls["per_plant"].append(w)
        doc["plants_done"] = i + 1 - args.first
        tally(doc)
        write()
        print(f"plant {i}: RMS 3-D " + ", ".join(f"{k} {table1_entry(e, 'rms_3d', None):.4f}" for k, e in errs_mm.items())
              + f" mm; lowest: {entry['winner']}; {w['total']:.0f} s (log {w['log']:.0f}, identification "
              f"{w['identification']:.0f}, tuning {w[IDENTIFIED]:.0f}, evaluation {w['evaluation']:.0f}); "
              f"results.json: {doc['plants_done']} of {args.plants - args.first} plants", flush=True)

    print("\n" + summary_text(doc["per_plant"], doc["medians"]))
    written = [str(out / "results.json")]
    if not args.no_figure and not interrupt.requested():
        from experiments.runtime import figures

        try:
            with interrupt.abortable():
                written.append(figures.close_loop({k: [table1_entry(p["errors_mm"][k], "rms_3d", None) for p in doc["per_plant"]]
                                                   for k in doc["medians"]}, out / "close_loop.png"))
        except KeyboardInterrupt:
            print("figure left out (Ctrl-C)")
    write()
    print(f"wrote {', '.join(written)} ({doc['wall_s']['total']:.0f} s in all)")
    if interrupt.requested():
        raise errors.Interrupted(f"every plant done, results in {out / 'results.json'}")
    return 0


if __name__ == "__main__":  # the one error path of the commands
    from experiments.runtime.session import run_study

    sys.exit(run_study("close_loop"))
