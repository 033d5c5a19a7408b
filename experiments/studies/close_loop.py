"""Closing the loop: identify a hidden plant from one logged run, re-tune on it, compare.

    python -m experiments.studies.close_loop [--config C.toml] [--seed S] [--log-horizon S]
                                     [--horizon S] [--iterations N] [--out DIR] [--oracle]

1. A hidden plant: one draw of the Monte Carlo sampler (tuning.plants.parse_spec /
   sample_models over the config's [montecarlo] table), with the study's nonlinearities on
   ([montecarlo] plant: dead zone, hysteresis, friction) and its own encoder noise.
2. One logged run on it: the task (the config's circle or path, its first --log-horizon
   seconds) under the default gains, positions as the encoder saw them (noise included),
   currents, and load pressures with ``--pressure-noise`` [Pa] of sensor noise (``--no-pressures``:
   positions and currents only).
3. Identification (tuning.identify) of the parameters in ``NAMES`` on the nominal arm with the
   same plant options.
4. Tuning (the tuning library, ``tune_gains`` below: the same loss, bounds and optimiser as
   ``hydrojax tune``) on the first --horizon seconds of the task, once on the nominal plant
   and once on the identified plant (``--oracle``: also on the hidden plant itself).
5. Evaluation of defaults and each tuned gain set on the hidden plant, encoder noise included,
   over the same --horizon: the paper's Table-1 form.

Writes DIR/results.json (the hidden factors, the identification table, the Table-1 errors of
each gain set, wall times) and DIR/identified.toml. Short horizons make it a smoke run
(minutes); the figures of a study need the full task and more iterations.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from experiments import safety

# identified: the hidden plant's sampled parameters (V_t only through beta_e / V_t, which the
# replay cannot split: beta_e absorbs it) plus viscous friction; encoder noise is not a dynamic
# parameter
NAMES = ("beta_e", "C_tm", "Cd_w", "F_c", "B_m", "dead_zone", "nl.hysteresis", "hyd.P_s", "payload")


def hidden_plant(model, mc: dict, seed: int):
    """(hidden Model, its sampled factors): plant 0 of the Monte Carlo sample of ``seed``."""
    import jax

    from tuning import plants

    spec = plants.parse_spec(mc["params"])
    key = jax.random.PRNGKey(seed)
    models = plants.sample_models(model, spec, key, 1)
    axes = plants.batch_axes(model, spec)
    hidden = plants.plant_at(models, axes, 0)
    factors = {k: v[0].tolist() for k, v in plants.sample_factors(spec, key, 1, model.n).items()}
    return hidden, factors


def tune_gains(run, cfg: dict, iterations: int, out: Path, label: str):
    """Gains tuned on ``run`` (its model, reference, rollout config) with the [tuning] loss,
    bounds and optimiser of ``hydrojax tune``. Returns (gains, optimiser result)."""
    from experiments import build, config
    from tuning import objective, optimise, params

    tcfg = cfg["tuning"]
    bounds = build.make_bounds(tcfg, run.gains)
    weights = config.make(cfg, "tuning.weights")
    loss_fn, _ = objective.nominal_loss(run.model, run.ref, run.rcfg, bounds, weights, **build.horizon(tcfg))
    opt_cfg = config.make(cfg, "tuning", iterations=iterations, checkpoint_every=max(iterations, 1))
    res = optimise.optimise(loss_fn, params.from_gains(run.gains, bounds), opt_cfg,
                            checkpoint=out / f"checkpoint_{label}.npz")
    return params.to_gains(res.best_theta, bounds), res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.studies.close_loop", description=__doc__.splitlines()[0])
    ap.add_argument("--config", help="TOML config (default: built-in arm, the paper's circle, default [montecarlo])")
    ap.add_argument("--seed", type=int, default=7, help="which hidden plant (Monte Carlo seed)")
    ap.add_argument("--log-horizon", type=float, default=4.0, help="[s] length of the logged run")
    ap.add_argument("--horizon", type=float, default=8.0, help="[s] tuning and evaluation horizon (0: the whole task)")
    ap.add_argument("--iterations", type=int, default=10, help="tuning iterations per gain set")
    ap.add_argument("--window", type=int, default=500, help="identification window [periods]")
    ap.add_argument("--pressure-noise", type=float, default=5e4, help="[Pa] std of the logged pressures' noise")
    ap.add_argument("--no-pressures", action="store_true", help="log positions and currents only")
    ap.add_argument("--oracle", action="store_true", help="also tune on the hidden plant itself")
    ap.add_argument("--out", default="out/close_loop")
    args = ap.parse_args(argv)
    from experiments.cli import started, study_prog

    safety.int_flag("--seed", args.seed)
    safety.number_flag("--log-horizon", args.log_horizon, above=0.0)
    safety.int_flag("--iterations", args.iterations, least=0, most=100_000)
    safety.int_flag("--window", args.window, least=2)
    safety.number_flag("--pressure-noise", args.pressure_noise, least=0.0)
    with started(study_prog("close_loop"), args) as (cfg, out):
        safety.horizon_flag("--horizon", args.horizon, cfg["controller"]["L"])
        safety.horizon_flag("--log-horizon", args.log_horizon, cfg["controller"]["L"])
        return _run(args, cfg, out)


def _run(args, cfg, out: Path) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    from experiments import build, config, report
    from experiments.identify import identified_tables, write_toml
    from hydrojax import metrics, plant, runlog
    from hydrojax.arm import DEFAULT_PARAMS, load_params
    from hydrojax.rollout import rollout_jit
    from tuning import identify as idf
    from hydrojax.sensors import noise as plant_noise
    from tuning.plants import get_leaf

    t_all = time.perf_counter()
    with safety.user_errors():
        run = build.build(cfg)
    L = run.rcfg.L
    if args.horizon > 0:
        run = run._replace(ref=build.truncate(run.ref, args.horizon, L))
    rcfg_h = build.study_rcfg(run.rcfg, cfg)
    opts_h = rcfg_h.plant
    hidden, hidden_factors = hidden_plant(run.model, cfg["montecarlo"], args.seed)
    print(f"hidden plant: Monte Carlo draw of seed {args.seed}, plant options {opts_h}")
    for k, v in hidden_factors.items():
        print(f"  {k:<14} {np.round(v, 3).tolist()}")

    # 2. one logged run on the hidden plant (default gains, encoder noise as the controller saw it)
    ref_log = build.truncate(run.ref, args.log_horizon, L)
    K = ref_log.q_d.shape[0] - 1
    noise = plant_noise(jax.random.fold_in(jax.random.PRNGKey(args.seed), 1), K, hidden.nl.encoder_noise)
    traj = rollout_jit(hidden, run.gains, ref_log.q_d, rcfg_h, noise)
    P0 = plant.rest_state(hidden, ref_log.q_d[0], rcfg_h.plant)[0].P_L
    t, q, u, P = runlog.log_from_rollout(ref_log.t, ref_log.q_d[0], P0, traj, noise=noise,
                                         pressures=not args.no_pressures)
    if P is not None:
        P = P + args.pressure_noise * np.random.default_rng(args.seed).standard_normal(P.shape)
    log_path = runlog.write_log(out / "hidden_run.csv", t, q, u, P)
    log = runlog.read_log(log_path, n=run.model.n)
    print(f"logged {K} periods ({args.log_horizon:g} s) to {log_path}", flush=True)

    # 3. identification on the nominal arm, same plant options
    t0 = time.perf_counter()
    try:
        res = idf.identify(run.model, opts_h, [log], NAMES, idf.IdentConfig(window=args.window))
    except ValueError as err:  # a log too short for one window, a bad window: one line, exit 2
        raise safety.UserError(f"{' '.join(str(err).split())} (lengthen --log-horizon or shorten --window)") from None
    ident_s = time.perf_counter() - t0
    model_id = idf.identified_model(run.model, res)
    truth = {}
    # the replay sees beta_e only through beta_e / V_t: the true value to compare is the hidden
    # beta_e at the nominal volume
    eff = hidden.replace(hyd=hidden.hyd.replace(beta_e=hidden.hyd.beta_e * run.model.hyd.V_t / hidden.hyd.V_t))
    for row in res.table:
        paths = idf.PARAMS[row["parameter"]][0] if row["parameter"] in idf.PARAMS else (tuple(row["parameter"].split(".")),)
        val = np.asarray(get_leaf(eff, paths[0]), float)
        truth[row["name"]] = float(val[row["joint"]] if row["joint"] is not None else val)
    print(f"\nidentification ({ident_s:.0f} s, {res.fit['iterations']} iterations):")
    w = max(len(r["name"]) for r in res.table)
    print(f"{'parameter':<{w}} | {'nominal':>10} | {'true':>10} | {'estimate':>10} | {'95 % interval':>24} | in? | determined")
    for r in res.table:
        lo, hi = r["ci95"]
        tv = truth[r["name"]]
        inside = lo <= tv <= hi
        ci = f"[{lo:.4g}, {hi:.4g}]" if np.isfinite(hi) else "(no information)"
        r["true"] = tv
        r["true_inside_ci95"] = bool(inside)
        print(f"{r['name']:<{w}} | {r['nominal']:10.4g} | {tv:10.4g} | {r['estimate']:10.4g} | {ci:>24} | "
              f"{'yes' if inside else 'NO':>3} | {'yes' if r['determined'] else 'no'}")
    params = load_params(cfg["arm"]["params"] or DEFAULT_PARAMS)
    payload = next(r["estimate"] for r in res.table if r["parameter"] == "payload")
    write_toml(out / "identified.toml", identified_tables(params, res, payload),
               "# experiments.studies.close_loop: the identified hidden plant")

    # 4. tuning on the nominal and on the identified plant
    tuned, walls = {}, {}
    cases = [("nominal", run), ("identified", run._replace(model=model_id, rcfg=rcfg_h))]
    if args.oracle:
        cases.append(("hidden (oracle)", run._replace(model=hidden, rcfg=rcfg_h)))
    for label, r in cases:
        t0 = time.perf_counter()
        print(f"\ntuning on the {label} plant ({args.iterations} iterations, {r.ref.t[-1]:.1f} s)", flush=True)
        tuned[label], _ = tune_gains(r, cfg, args.iterations, out, label.split()[0])
        walls[label] = time.perf_counter() - t0

    # 5. every gain set on the hidden plant, its encoder noise included
    Ke = run.ref.q_d.shape[0] - 1
    noise_e = plant_noise(jax.random.fold_in(jax.random.PRNGKey(args.seed), 2), Ke, hidden.nl.encoder_noise)
    table, rows = {}, {}
    for label, g in [("defaults", run.gains)] + [(f"tuned on {k}", v) for k, v in tuned.items()]:
        tab = metrics.evaluate(hidden, g, run.ref, rcfg_h, noise=noise_e).table
        rows[label] = tab
        table[label] = tab["errors_mm"]
    print(f"\nall gain sets on the hidden plant, first {run.ref.t[-1]:.1f} s of the task (encoder noise on):")
    print(report.table1(table))
    results = {
        "hidden": {"seed": args.seed, "factors": hidden_factors, "plant": vars(opts_h)},
        "log": {"path": log_path, "seconds": args.log_horizon, "pressures": not args.no_pressures,
                "pressure_noise_Pa": None if args.no_pressures else args.pressure_noise},
        "identification": {"parameters": res.table, "not_identified": res.skipped, "fit": res.fit, "seconds": ident_s},
        "evaluation_horizon_s": float(run.ref.t[-1]), "tuning_iterations": args.iterations,
        "table1_on_hidden": rows,
        "gains": {k: {f: np.asarray(getattr(v, f)).tolist() for f in v._fields} for k, v in tuned.items()},
        "wall_s": {"tuning": walls, "total": time.perf_counter() - t_all},
    }
    safety.write_json(out / "results.json", results, with_provenance=True)
    print(f"wrote {out}/results.json, {out}/identified.toml ({results['wall_s']['total']:.0f} s in all)")
    return 0


if __name__ == "__main__":  # the one error path of the commands
    from experiments.cli import run_study

    sys.exit(run_study("close_loop"))
