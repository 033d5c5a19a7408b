"""Gradient-based tuning of the TDC gains (m̄, ζ, ω_n per joint) on the task: the main job.

Starts from the Chang & Jung defaults (the [gains] table of the arm, or the config's [controller]
gains) and minimises, by default, the ROBUST objective (``tuning.robust.robust_objective``): the
tracking loss on the nominal plant over the whole circle (nested-checkpointed reverse mode), plus
a risk of the loss ([tuning.robust] risk, by default the entropic risk, a soft maximum) over a fixed batch of plants sampled from the [montecarlo] uncertainty
(windows of the circle, nonlinearities on), plus a hinge that keeps the loop stable with m̄ ×
[tuning.robust] margin_factor (the stated gain margin, ``hydrojax.analysis.stability``), plus a price on
the integral rate Ki/Kp of the joints the task holds still ([tuning.robust] integral_weight: their
stick-slip hunting grows beyond every training window). ``--objective nominal`` keeps the nominal
loss alone. The optimiser is the L-BFGS of ``tuning.solvers`` (``minimise``)
(rejects any step into divergence; stops on a convergence test and says which). Afterwards it
evaluates start and tuned gains on the FULL circle (Table-1 form, whole / ramp / steady, tool
orientation), their stability margins, and a Monte Carlo check on held-out plants (a seed other
than the training plants').

Writes to ``--out`` (default out/tune): gains.json (m̄, ζ, ω_n and Kp, Ki, Kd at L per joint, for
a real controller), results.json (before/after errors, margins, held-out summary, loss history,
wall times), loss.png, path.png, errors.png, and checkpoint.npz (``--resume`` continues from it).

    hydrojax tune [--config FILE.toml] [--out DIR] [--iterations N] [--objective robust|nominal] [--resume]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path

from experiments.runtime.config import OBJECTIVES  # no JAX imported: the command sets it up first


def heldout(run, cfg: dict, gain_sets: dict, say=print) -> dict:
    """Monte Carlo summary (``tuning.montecarlo.summarise``) of each gain set on [tuning.heldout]
    plants over the whole task, split over the JAX devices (``main`` makes one XLA host device per
    core: one device runs a batch on one core); {} with 0 plants."""
    import jax

    from experiments.runtime import build
    from tuning import montecarlo as mc
    from tuning import plants, posterior

    h = cfg["tuning"]["heldout"]
    if h["plants"] == 0:
        return {}
    spec, mrcfg = build.montecarlo_setup(run, cfg)
    key = jax.random.PRNGKey(h["seed"])
    post = posterior.load(cfg)
    if post is None:
        _, models, axes, keys = plants.sample(run.model, spec, key, N=h["plants"])
    else:  # a config from identify: held-out draws of its posterior (tuning.posterior)
        (models, axes), keys = (posterior.draws(run.model, post, h["plants"], h["seed"], prior=spec),
                                plants.plant_keys(key, h["plants"]))
    mesh = plants.device_mesh() if len(jax.devices()) > 1 else None
    out = {}
    for label, g in gain_sets.items():
        t0 = time.perf_counter()
        res = mc.evaluate(models, axes, g, run.ref.q_d, run.ref.p_d, mrcfg, keys, chunk=64, mesh=mesh, ff=run.ref.ff,
                          noise=cfg["montecarlo"]["encoder_noise"])
        out[label] = mc.summarise(res, run.model.body.joint_names, mrcfg.e_guard)
        out[label]["wall_s"] = time.perf_counter() - t0
        say(f"held-out Monte Carlo [{label}]: {h['plants']} plants (seed {h['seed']}) in {out[label]['wall_s']:.0f} s")
    return out


def loop_margin_text(targets: dict) -> str:
    """The loop-margin hinges' per-joint targets (``tuning.objective.robust_terms``) in one clause."""
    pm = "/".join(f"{x:.0f}" for x in targets["pm_deg"])
    gm = "/".join(f"{x:.1f}" for x in targets["gm_db"])
    return f", loop margins held per joint (smooth minima along the task) to PM >= {pm} deg, GM >= {gm} dB"


def held_joints(run) -> list:
    """Names of the joints the task holds still (``tuning.robust.held_joints``)."""
    from tuning import robust

    return [name for name, h in zip(run.model.body.joint_names, robust.held_joints(run.model, run.ref.q_d, run.rcfg.L)) if h]


def heldout_table(summ: dict) -> str:
    lines = [f"{'held-out plants':<22} | {'diverged':>8} | {'cycling':>7} | {'max<2mm':>7} | {'median RMS x/y/z [mm]':>24} | "
             f"{'p95 max x/y/z [mm]':>24} | {'err/guard':>9}"]
    for label, s in summ.items():
        def trip(stat, q):
            v = [s[stat][a][q] for a in "xyz"]
            return "/".join("-" if x is None else f"{x:.3f}" for x in v)

        lines.append(f"{label:<22} | {s['diverged_fraction']:>8.3f} | {s.get('limit_cycle_fraction', 0.0):>7.3f} | "
                     f"{s['frac_max_under_2mm']:>7.3f} | "
                     f"{trip('rms', 'median'):>24} | {trip('max', 'p95'):>24} | "
                     + (f"{s['guard_use_worst']:>9.3f}" if s.get("guard_use_worst") is not None else f"{'-':>9}"))
    for label, s in summ.items():
        for why, count in s.get("diverged_by", {}).items():
            lines.append(f"  {label}: {count} diverged by the {why} guard")
    return "\n".join(lines)


def plot(out: Path, history, run, e0, e1):
    """loss.png, path.png (tool path in the circle's plane, error magnified), errors.png."""
    from experiments.runtime import figures

    p_d = run.ref.p_d[1:]
    paths = {label: p_d + e * 1e-3 for label, e in (("before", e0), ("after", e1))}
    figures.loss_curve(history["loss"], out / "loss.png", ylabel="training loss [mm-equivalent]")
    figures.circle(p_d, paths, out / "path.png", plane=run.task.plane, centre=run.task.centre, exaggerate=100.0)
    figures.errors(run.ref.t[1:], {"before": e0, "after": e1}, out / "errors.png")


def main(argv=None) -> int:
    from experiments.runtime import errors, flags

    ap = argparse.ArgumentParser(prog="hydrojax tune", description=__doc__.splitlines()[0],
                                 epilog=errors.exit_help("the tuned gains diverge on the full circle"),
                                 parents=[flags.config(), flags.out("out/tune")])
    ap.add_argument("--iterations", type=int, default=None, help="optimiser iterations at most (default: [tuning] iterations)")
    ap.add_argument("--objective", choices=OBJECTIVES, default=None,
                    help="robust (default: nominal + sampled plants + stability margin) or nominal only")
    ap.add_argument("--heldout", type=int, default=None,
                    help="held-out Monte Carlo plants (default [tuning.heldout] plants; 0: none)")
    ap.add_argument("--resume", action="store_true", help="continue from DIR/checkpoint.npz")
    ap.add_argument("--front", action="store_true",
                    help="the accuracy-margin front: the robust tune at each phase-margin target of --front-pm, "
                         "every joint held to it (and to [tuning.robust] gm_target_db), for each controller of "
                         "--front-feedforward; writes DIR/front.json, DIR/front.png and one folder per point")
    ap.add_argument("--front-pm", default=",".join(f"{x:g}" for x in FRONT_PM_DEG),
                    help="phase-margin targets [deg] of --front, comma-separated (default %(default)s)")
    ap.add_argument("--front-feedforward", default=",".join(FRONT_FEEDFORWARDS),
                    help="controllers of --front ([controller] feedforward), comma-separated (default %(default)s)")
    args = ap.parse_args(argv)

    from experiments.runtime.session import prepare, set_xla_flags

    set_xla_flags()  # before JAX: one host device per core, for the held-out plants
    t_start = time.perf_counter()
    over, flags = {}, {}
    if args.iterations is not None:
        over["iterations"], flags["tuning.iterations"] = args.iterations, "--iterations"
    if args.objective is not None:
        over["objective"] = args.objective
    if args.heldout is not None:
        over["heldout"], flags["tuning.heldout.plants"] = {"plants": args.heldout}, "--heldout"
    front_pm, front_ff = parse_front(args, ap)
    with prepare("tune", args, inputs=resume_check(args), build_run=not args.front,
                 overrides={"tuning": over} if over else None, flags=flags) as p:
        if args.front:  # a run per point of the front
            return run_front(args, p.cfg, p.out, pm_targets=front_pm, kinds=front_ff)
        return _run(args, p.cfg, p.out, t_start, run=p.run)


def resume_check(args):
    """``prepare``'s inputs of tune: with --resume, DIR/checkpoint.npz checked against this run
    (``check_resume``) before the build, or said to be absent; the Ctrl-C hint set (from the build on)."""
    from experiments.runtime import errors

    def inputs(cfg, out, model):
        ckpt = out / "checkpoint.npz"
        errors.set_interrupt_hint(lambda: resume_hint(args, ckpt))
        if args.resume and not ckpt.exists():
            print(f"--resume: no checkpoint in {out} yet: starting from the start gains", flush=True)
        elif args.resume:
            check_resume(ckpt, run_meta(cfg))
        return cfg, None
    return inputs


FRONT_PM_DEG = (30.0, 40.0, 45.0, 50.0, 60.0)  # [deg] the phase-margin targets of --front
FRONT_FEEDFORWARDS = ("none", "velocity")


def parse_front(args, ap):
    """(pm targets, feed-forward kinds) of --front-pm and --front-feedforward; ``ap.error`` (exit 2)
    on a bad list, and on --front with --resume or --objective nominal."""
    from hydrojax.controllers.feedforward import FEEDFORWARDS

    try:
        pm = tuple(float(x) for x in args.front_pm.split(","))
    except ValueError:
        ap.error(f"--front-pm: expected comma-separated numbers [deg], got {args.front_pm!r}")
    if not pm or not all(0 < x < 90 for x in pm):
        ap.error(f"--front-pm: every target must be in (0, 90) deg, got {args.front_pm!r}")
    ff = tuple(x.strip() for x in args.front_feedforward.split(","))
    if not ff or any(x not in FEEDFORWARDS for x in ff):
        ap.error(f"--front-feedforward: each must be one of {', '.join(FEEDFORWARDS)}, got {args.front_feedforward!r}")
    if args.front and args.resume:
        ap.error("--front runs several tunes from the start gains: it does not --resume")
    if args.front and args.objective == "nominal":
        ap.error("--front holds the loop margins with the robust objective's hinges: not with --objective nominal")
    return pm, ff


def run_front(args, cfg: dict, out: Path, *, pm_targets, kinds) -> int:
    """``--front``: for each feed-forward kind and phase-margin target, the default robust tune
    (``_run``) with every joint held to the target (``loop_margin_floor = 'target'``: the front
    says what a margin costs, so no joint keeps the start gains' smaller margin), written to
    DIR/<kind>_pm<target>/; the table of ``report.front_row``s after each point (DIR/front.json, written
    as it grows: nothing done is lost), and DIR/front.png. Exit 3 when a point's tuned gains
    diverged on the whole task."""
    import copy

    from experiments.runtime import figures, files, report

    rows, worst = [], 0
    for kind in kinds:
        for pm in pm_targets:
            c = copy.deepcopy(cfg)
            if c["controller"].get("feedforward", "none") != kind:
                c["controller"]["ff"] = []
            c["controller"]["feedforward"] = kind
            c["tuning"]["robust"] = {**c["tuning"]["robust"], "pm_target_deg": pm, "loop_margin_floor": "target"}
            sub = out / f"{kind}_pm{pm:g}"
            sub.mkdir(parents=True, exist_ok=True)
            print(f"\n=== front: feed-forward {kind}, phase-margin target {pm:g} deg ({sub}) ===", flush=True)
            worst = max(worst, _run(args, c, sub, time.perf_counter()))
            results = json.loads((sub / "results.json").read_text(encoding="utf-8"))
            results.setdefault("training", {})["gains"] = json.loads((sub / "gains.json").read_text(encoding="utf-8"))
            rows.append(report.front_row(kind, pm, results))
            files.write_json(out / "front.json", {"rows": rows, "pm_targets_deg": list(pm_targets),
                                                   "gm_target_db": c["tuning"]["robust"].get("gm_target_db", 6.0),
                                                   "feedforward": list(kinds)}, with_provenance=True)
    print("\naccuracy-margin front (nominal whole task; held-out plants' max error on any axis; margins: the smallest "
          "over the joints along the task)")
    print(report.front_table(rows))
    figures.front(rows, out / "front.png")
    print(f"\nwrote {out}/front.json, front.png and one folder per point")
    return worst


def _run(args, cfg, out: Path, t_start: float, run=None) -> int:
    """One tune of ``cfg`` into ``out``: the prepared ``run``, or (a point of the front) built here."""
    import numpy as np

    from experiments.runtime import build, config, gains_io, report, errors, files
    from hydrojax.analysis import metrics
    from tuning import grad, interrupt, objective, params, posterior, robust
    from tuning import solvers

    ckpt = out / "checkpoint.npz"
    errors.set_interrupt_hint(lambda: resume_hint(args, ckpt))
    if run is None:
        with errors.user_errors():
            run = build.build(cfg)
    tcfg = cfg["tuning"]
    with errors.user_errors():
        post = posterior.load(cfg)  # a config written by hydrojax identify: tune over its posterior
    bounds = build.make_bounds(tcfg, run.gains)
    opt_cfg = config.make(cfg, "tuning")  # tuning.solvers.OptConfig
    weights = config.make(cfg, "tuning.weights")  # tuning.losses.LossWeights, checked
    print(f"setup (model, IK of {run.ref.q_d.shape[0] - 1} periods): {run.setup_s:.1f} s", flush=True)

    t0 = time.perf_counter()
    ev0 = metrics.evaluate(run.model, run.gains, run.ref, run.rcfg, ramp_s=run.task.ramp)
    tab0, e0 = ev0.table, ev0.errors_mm
    eval_before_s = time.perf_counter() - t0
    loss_fn, horizon = objective.nominal_loss(run.model, run.ref, run.rcfg, bounds, weights, **build.horizon(tcfg),
                                              gains0=run.gains)
    robust_desc, compiled = None, None
    if tcfg["objective"] == "robust":  # its terms compiled one after another, then run side by side (tuning.grad.value_and_grad_parts)
        spec, mrcfg = build.montecarlo_setup(run, cfg)
        rc = config.make(cfg, "tuning.robust")
        batch = None if post is None else posterior.draws(run.model, post, rc.plants, rc.seed, prior=spec)
        parts, robust_desc = objective.robust_terms(run.model, run.ref, run.rcfg, gains0=run.gains, bounds=bounds, weights=weights, nominal=loss_fn,
                                                    uncertainty=spec, plant_rcfg=mrcfg, rc=rc, skip_s=tcfg["skip_s"], plants_batch=batch)
        if post is not None:
            robust_desc["posterior"] = post.source
            print(f"plants: {rc.plants} draws of the identified posterior ({post.source}) instead of the "
                  "[montecarlo] prior", flush=True)
        loss_fn = robust.summed(parts)
        compiled = grad.value_and_grad_parts(parts, robust.combine, opt_cfg.mode)
    meta = run_meta(cfg)
    theta0 = params.from_gains(run.gains, bounds)
    print(f"objective: {tcfg['objective']}; training on {horizon}" + (f"; robust {robust_desc['plants']} plants "
          f"({robust_desc['risk']}), gain margin x{robust_desc['margin_factor']:g} on m_bar"
          + (f", integral rate of {', '.join(robust_desc['priced_joints'])} priced" if robust_desc["priced_joints"] else "")
          + (loop_margin_text(robust_desc["loop_margin_targets"]) if robust_desc.get("loop_margin_targets") else "")
          if robust_desc else ""),
          flush=True)
    print(f"optimiser: {opt_cfg.method}, {opt_cfg.iterations} iterations at most, stops when the loss falls by less "
          f"than {opt_cfg.ftol:g} (relative) over {opt_cfg.patience} iterations or |grad| < {opt_cfg.gtol:g}", flush=True)
    t0 = time.perf_counter()
    try:  # Ctrl-C: minimise stops and checkpoints the last finished iteration
        with interrupt.watching():
            res = solvers.minimise(loss_fn, theta0, cfg=opt_cfg, checkpoint=ckpt, resume=args.resume, meta=meta,
                                   compiled=compiled)
    except solvers.CheckpointError as err:
        raise errors.UserError(f"--resume: {err}; delete it or run without --resume") from None
    except ValueError as err:  # the start gains diverge on the task
        raise errors.UserError(str(err)) from None
    if res.stopped == "interrupted":
        raise errors.Interrupted(f"stopped after iteration {res.iterations}; {resume_hint(args, ckpt)}")
    train_s = time.perf_counter() - t0
    gains1 = params.to_gains(res.best_theta, bounds)
    print(f"stopped by: {res.stopped} after {res.iterations} iterations, {res.evaluations} evaluations, {train_s:.0f} s")
    L = run.rcfg.L
    start = {k: np.asarray(v).tolist() for k, v in run.gains._asdict().items() if v is not None}
    # the work so far, written before the reports: a Ctrl-C from here on keeps the tuned gains
    # (on a posterior the start gains, until the guard after the reports accepts the tuned ones)
    gains_io.save_gains(out / "gains.json", gains1 if post is None else run.gains, L, joint_names=run.model.body.joint_names,
                        feedforward=run.rcfg.feedforward, start=start)
    per_it = res.history["seconds"]
    results = {
        "before": tab0, "after": None, "stability": {}, "heldout": {}, "held_joints": [],
        "paper_table1_mm": report.PAPER_TABLE1,
        "training": {**horizon, "objective": tcfg["objective"], "robust": robust_desc, "iterations": res.iterations,
                     "evaluations": res.evaluations, "stopped": res.stopped, "best_loss": res.best_loss,
                     "mode": opt_cfg.mode, "method": opt_cfg.method, "optimiser": vars(opt_cfg)},
        "history": res.history,
        "wall_s": {"setup": run.setup_s, "evaluation_before": eval_before_s, "evaluation_after": None,
                   "compile_first_evaluation": res.compile_s, "per_iteration": per_it,
                   "per_iteration_median": float(np.median(per_it[1:])) if len(per_it) > 1 else None,
                   "training": train_s, "stability": None, "heldout": None, "total": None},
        "config": cfg,
    }
    try:  # Ctrl-C in a report: what is done so far is written (results.json, "interrupted")
        with interrupt.watching():
            tab1 = _reports(run, cfg, gains1, tab0, e0, robust_desc, res, out, results)
    except _Stopped as stop:
        results["interrupted"] = {"during": stop.stage}
        results["wall_s"]["total"] = time.perf_counter() - t_start
        files.write_json(out / "results.json", results, with_provenance=True)
        raise errors.Interrupted(f"the training had finished ({res.iterations} iterations): "
                                 f"{'tuned' if post is None else 'start (the guard had not run)'} gains in "
                                 f"{out / 'gains.json'}; stopped during {stop.stage}, the reports so far in "
                                 f"{out / 'results.json'}") from None
    if post is not None:  # retuning on identified plants: keep the start gains unless the tuned ones are better
        ok, why = posterior.guard(results["stability"].get("after"), results["heldout"], "before (Chang & Jung)",
                                  "after (tuned)")
        results["guard"] = {"accepted": ok, "why": why}
        if ok:
            gains_io.save_gains(out / "gains.json", gains1, L, joint_names=run.model.body.joint_names, feedforward=run.rcfg.feedforward,
                                start=start)
            print(f"guard: tuned gains written ({why})")
        else:
            print(f"guard: the START gains are kept in gains.json: {why}")
    results["wall_s"]["total"] = time.perf_counter() - t_start
    files.write_json(out / "results.json", results, with_provenance=True)
    print(f"\nwrote {out}/gains.json, results.json, loss.png, path.png, errors.png "
          f"({results['wall_s']['total']:.0f} s in all)")
    return errors.EXIT_DIVERGED if tab1["behaviour"]["verdict"] == "diverged" else 0


class _Stopped(Exception):
    """Ctrl-C during a report after the training; ``stage``: which one."""

    def __init__(self, stage: str):
        super().__init__(stage)
        self.stage = stage


def _stage(stage: str, fn):
    """``fn()``, abandoned at once by a Ctrl-C (``tuning.interrupt.abortable``): ``_Stopped(stage)``;
    a Ctrl-C that came between two stages stops before this one."""
    from tuning import interrupt

    if interrupt.requested():
        raise _Stopped(stage)
    try:
        with interrupt.abortable():
            return fn()
    except KeyboardInterrupt:
        raise _Stopped(stage) from None


def _reports(run, cfg, gains1, tab0, e0, robust_desc, res, out: Path, results: dict) -> dict:
    """The reports on the tuned gains, each filled into ``results`` as it is done: the whole
    task's errors, the stability certificates and loop margins of the start and tuned gains, the
    held-out Monte Carlo, the figures. Returns the tuned gains' table."""
    from experiments.runtime import report
    from experiments.runtime.report import HUNTING_POINTS, report_text
    from hydrojax.analysis.hunting import task_hunting
    from hydrojax.analysis.margins import task_margins
    from hydrojax.analysis import metrics, stability

    t0 = time.perf_counter()
    ev1 = _stage("the evaluation of the tuned gains", lambda: metrics.evaluate(run.model, gains1, run.ref, run.rcfg,
                                                                                 ramp_s=run.task.ramp))
    tab1, e1 = ev1.table, ev1.errors_mm
    results["after"] = tab1
    results["wall_s"]["evaluation_after"] = time.perf_counter() - t0

    print()
    print(report.table1({"before (Chang & Jung)": tab0["errors_mm"], "after (tuned)": tab1["errors_mm"]}))
    print(report.phases_table({"before (Chang & Jung)": tab0, "after (tuned)": tab1}))
    for label, tab in (("before", tab0), ("after", tab1)):
        if tab["diverged"]:
            print(f"{label}: DIVERGED at {tab['diverged_at_s']:.2f} s, {tab['diverged_by']} (errors reported as NaN)")
        print(f"{label}: " + report.behaviour_text(tab["behaviour"]))
    # one after the other: XLA:CPU programs run from more threads than the training's parts can
    # deadlock on 2 cores (seen once when the start gains' reports ran beside the training)
    t0 = time.perf_counter()
    for label, g in (("before", run.gains), ("after", gains1)):
        def analyse(g=g):
            rep = stability.analyse(run.model, g, run.ref.q_d, run.rcfg, n_points=stability.DEFAULT_POINTS,
                                    joint_names=run.model.body.joint_names)
            rep["hunting"] = task_hunting(run.model, g, run.rcfg, q_d=run.ref.q_d, n_points=HUNTING_POINTS)
            # the margins an engineer signs off: gain [dB] and phase [deg] per joint, the disk margin
            rep["loop_margins"] = task_margins(run.model, g, run.rcfg, q_d=run.ref.q_d, n_points=16)
            return rep

        rep = _stage(f"the stability certificate of the {label} gains", analyse)
        results["stability"][label] = {kk: rep[kk] for kk in ("rho_max", "margin", "stable", "worst", "gain_margin_m_bar",
                                                                "gain_margin_all", "delay_margin_samples", "loop_margins",
                                                                "hunting")}
        print(f"stability {label}: " + report_text(rep).replace("\n", "\n  "))
    results["wall_s"]["stability"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    held = _stage("the held-out Monte Carlo", lambda: heldout(run, cfg, {"before (Chang & Jung)": run.gains,
                                                                         "after (tuned)": gains1}))
    results["heldout"] = held
    results["wall_s"]["heldout"] = time.perf_counter() - t0
    held_still = held_joints(run)
    results["held_joints"] = held_still
    if held_still:
        priced = bool(robust_desc) and robust_desc["integral_weight"] > 0
        print(f"note: the task holds {', '.join(held_still)} still (reference speed below the Stribeck velocity): "
              "the tracking loss hardly moves their gains, and the training windows do not see stick-slip hunting "
              "of a held joint (friction with integral action grows over tens of seconds); "
              + ("the objective prices their integral rate Ki/Kp instead ([tuning.robust] integral_weight); "
                 if priced else "their integral action is not priced ([tuning.robust] integral_weight = 0); ")
              + "the held-out check and hydrojax montecarlo see the hunting (their 'diverged_by' names the joint)")
    if held:
        print(heldout_table(held))
    _stage("the figures", lambda: plot(out, res.history, run, e0, e1))
    return tab1


def run_meta(cfg: dict) -> dict:
    """What a checkpoint must match to be resumed: the config, less the keys that only say how
    long to run (iterations, patience, checkpoint_every)."""
    ident = {k: v for k, v in cfg.items() if k != "tuning"}
    ident["tuning"] = {k: v for k, v in cfg["tuning"].items()
                       if k not in ("iterations", "patience", "checkpoint_every", "heldout")}
    return {"config_sha": hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()[:16]}


def check_resume(ckpt: Path, meta: dict) -> None:
    """Before any computation: ``UserError`` when ``ckpt`` is unreadable, truncated
    or from another run (``tuning.solvers.minimise`` checks the optimiser state again when it loads it)."""
    import numpy as np

    from experiments.runtime.errors import UserError

    try:
        with np.load(ckpt) as z:
            for name in z.files:
                z[name]  # reads every member: a truncated file fails here
            old = json.loads(bytes(z["state.json"]).decode()).get("meta")
    except Exception as err:  # noqa: BLE001 - BadZipFile, EOFError, KeyError, ValueError, OSError ...
        raise UserError(f"--resume: {ckpt}: not a readable checkpoint ({type(err).__name__}: "
                        f"{' '.join(str(err).split())[:160]}); delete it or run without --resume") from None
    if old != meta:
        raise UserError(f"--resume: {ckpt}: written by a run with another config ({old} here, {meta} now); "
                        f"delete it, choose another --out, or run without --resume")


def resume_argv(args) -> list:
    """The command line that goes on from this run's checkpoint: ``--resume`` and every flag the
    checkpoint's config depends on or the run was given (config, objective, iterations, held-out
    plants), paths made absolute (it runs from any folder)."""
    argv = ["hydrojax", "tune", "--resume", "--out", str(Path(args.out).resolve())]
    if args.config:
        argv += ["--config", str(Path(args.config).resolve())]
    for flag, value in (("--objective", args.objective), ("--iterations", args.iterations),
                        ("--heldout", args.heldout)):
        if value is not None:
            argv += [flag, str(value)]
    return argv


def resume_hint(args, ckpt: Path) -> str:
    """What to type to go on from ``ckpt`` (shell-quoted: it runs as printed)."""
    import shlex

    if not ckpt.exists():
        return "no checkpoint written yet (nothing to resume)"
    return f"checkpoint {ckpt}; resume with: {shlex.join(resume_argv(args))}"


if __name__ == "__main__":  # the same error path as ``hydrojax tune``
    from experiments.commands.cli import run_command

    sys.exit(run_command("tune", sys.argv[1:]))
