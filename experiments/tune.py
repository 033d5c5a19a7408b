"""Gradient-based tuning of the TDC gains (m̄, ζ, ω_n per joint) on the paper's task (issue 4).

Starts from the Chang & Jung defaults (``experiments/build.py:DEFAULT_GAINS``, or the config's
[controller] gains), minimises ``tuning.losses`` over the training horizon ([tuning] horizon:
the full 72 s circle with nested-checkpointed reverse mode by default, or vmapped shorter windows)
with the optax loop of ``tuning.optimise``, and evaluates before/after on the FULL circle.

Writes to ``--out`` (default out/tune): gains.json (m̄, ζ, ω_n and Kp, Ki, Kd at L per joint, for
a real controller), results.json (before/after errors in the paper's Table-1 form, loss history,
wall times), loss.png, path.png, errors.png, and checkpoint.npz (``--resume`` continues from it).

    hydrojax tune [--config FILE.toml] [--out DIR] [--iterations N] [--resume]
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import sys
import time
from pathlib import Path

def make_bounds(tcfg: dict, gains0):
    """``GainBounds`` from [tuning]: explicit lo/hi where given (1 or n values), else g0/f, g0·f."""
    import jax.numpy as jnp
    import numpy as np

    from experiments.config import ConfigError
    from hydrojax.controllers import Gains
    from tuning import params

    n = gains0.m_bar.shape[0]
    f = tcfg["bound_factor"]
    lo, hi = {}, {}
    for key in Gains._fields:
        g0 = np.asarray(getattr(gains0, key))
        for side, out, dflt in (("lo", lo, g0 / f), ("hi", hi, g0 * f)):
            v = np.atleast_1d(np.asarray(tcfg[side][key], dtype=float))
            if v.size == 0:
                v = dflt
            elif v.size == 1:
                v = np.full(n, v[0])
            elif v.shape != (n,):
                raise ConfigError(f"tuning.{side}.{key}: expected 1 or {n} values, got {v.size}")
            out[key] = jnp.asarray(v)
    bounds = params.GainBounds(lo=Gains(**lo), hi=Gains(**hi))
    try:
        params.check_bounds(bounds)
        params.inside(gains0, bounds)
    except ValueError as err:
        raise ConfigError(f"tuning bounds: {err}") from None
    return bounds


def make_weights(tcfg: dict):
    import jax.numpy as jnp

    from tuning.losses import LossWeights

    w = dict(tcfg["weights"])
    w["rms"] = jnp.broadcast_to(jnp.asarray(w["rms"], dtype=float), (3,))
    return LossWeights(**{k: (v if k == "rms" else float(v)) for k, v in w.items()})


def make_loss(run, tcfg: dict, bounds, weights):
    """θ → (loss, aux) on the training horizon, and a description of that horizon."""
    from tuning import losses, params

    L = run.rcfg.L
    K = run.ref.q_d.shape[0] - 1
    if tcfg["horizon"] == "full":
        rcfg = dataclasses.replace(run.rcfg, segment=tcfg["segment"])
        desc = {"horizon": "full", "periods": K, "segment": rcfg.segment}
        return (lambda th: losses.tracking_loss(run.model, params.to_gains(th, bounds), run.ref, rcfg, weights)), desc
    length = int(round(tcfg["window_s"] / L))
    skip = int(round(tcfg["skip_s"] / L))
    wref = losses.windows(run.ref, tcfg["windows"], min(length, K))
    rcfg = dataclasses.replace(run.rcfg, segment=tcfg["segment"])
    desc = {"horizon": "windows", "windows": tcfg["windows"], "periods_each": min(length, K), "skip": skip,
            "segment": rcfg.segment}
    return (lambda th: losses.windowed_loss(run.model, params.to_gains(th, bounds), wref, rcfg, weights, skip)), desc


def evaluate(run, gains):
    """Full-circle rollout: (table1 dict, trajectory, tool errors (K, 3) [mm])."""
    import numpy as np

    from hydrojax import metrics
    from hydrojax.rollout import rollout_jit

    traj = rollout_jit(run.model, gains, run.ref.q_d, run.rcfg)
    e = np.asarray(metrics.tool_errors(run.model, traj, run.ref)) * 1e3
    return metrics.table1(run.model, traj, run.ref), traj, e


def plot(out: Path, history, run, e0, e1):
    """loss.png, path.png (tool path in the circle's plane, error magnified), errors.png."""
    from experiments import figures

    p_d = run.ref.p_d[1:]
    paths = {label: p_d + e * 1e-3 for label, e in (("before", e0), ("after", e1))}
    figures.loss_curve(history["loss"], out / "loss.png", ylabel="training loss [mm-equivalent]")
    figures.circle(p_d, paths, out / "path.png", plane=run.task.plane, centre=run.task.centre, exaggerate=100.0)
    figures.errors(run.ref.t[1:], {"before": e0, "after": e1}, out / "errors.png")


def main(argv=None) -> int:
    from experiments import safety  # (reliability) exit codes in --help

    ap = argparse.ArgumentParser(prog="hydrojax tune", description=__doc__.splitlines()[0],
                                 epilog=safety.exit_help("the tuned gains diverge on the full circle"))
    ap.add_argument("--config", default=None, help="TOML config (default: built-in arm and the paper's task)")
    ap.add_argument("--out", default="out/tune", help="output directory")
    ap.add_argument("--iterations", type=int, default=None, help="optimiser iterations (default: [tuning] iterations)")
    ap.add_argument("--resume", action="store_true", help="continue from DIR/checkpoint.npz")
    args = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    from experiments import config

    t_start = time.perf_counter()
    # --- reliability: bad input -> UserError (exit 2 in experiments.cli); a lock on --out --------
    overrides = {"tuning": {"iterations": args.iterations}} if args.iterations is not None else None
    cfg = config.load(args.config, overrides, flags={"tuning.iterations": "--iterations"})
    with safety.locked_out(args.out, "tune") as out:
        return _run(args, cfg, out, t_start)


def _run(args, cfg, out: Path, t_start: float) -> int:
    import numpy as np

    from experiments import build, gains_io, report, safety
    from tuning import interrupt, optimise, params

    ckpt = out / "checkpoint.npz"
    if args.resume and not ckpt.exists():
        print(f"--resume: no checkpoint in {out} yet: starting from the start gains", flush=True)
    elif args.resume:
        check_resume(ckpt, run_meta(cfg))
    safety.set_interrupt_hint(lambda: resume_hint(args, ckpt))
    run = build.build(cfg)
    tcfg = cfg["tuning"]
    bounds = make_bounds(tcfg, run.gains)
    weights = make_weights(tcfg)
    # --- end reliability -----------------------------------------------------------------------
    print(f"setup (model, IK of {run.ref.q_d.shape[0] - 1} periods): {run.setup_s:.1f} s", flush=True)

    t0 = time.perf_counter()
    tab0, traj0, e0 = evaluate(run, run.gains)
    eval_before_s = time.perf_counter() - t0
    loss_fn, horizon = make_loss(run, tcfg, bounds, weights)
    opt_cfg = optimise.OptConfig(iterations=tcfg["iterations"], lr=tcfg["lr"], clip=tcfg["clip"], rtol=tcfg["rtol"],
                                 patience=tcfg["patience"], checkpoint_every=tcfg["checkpoint_every"], mode=tcfg["mode"])
    meta = run_meta(cfg)
    theta0 = params.from_gains(run.gains, bounds)
    print(f"training on {horizon}; {opt_cfg.iterations} iterations at most", flush=True)
    t0 = time.perf_counter()
    try:  # (reliability) Ctrl-C: optimise stops, checkpoints the last finished iteration
        with interrupt.watching():
            res = optimise.optimise(loss_fn, theta0, opt_cfg, checkpoint=ckpt, resume=args.resume, meta=meta)
    except optimise.CheckpointError as err:
        raise safety.UserError(f"--resume: {err}; delete it or run without --resume") from None
    if res.stopped == "interrupted":
        raise safety.Interrupted(f"stopped after iteration {res.iterations}; {resume_hint(args, ckpt)}")
    train_s = time.perf_counter() - t0
    gains1 = params.to_gains(res.best_theta, bounds)

    t0 = time.perf_counter()
    tab1, traj1, e1 = evaluate(run, gains1)
    eval_after_s = time.perf_counter() - t0

    print()
    print(report.table1({"before (Chang & Jung)": tab0["errors_mm"], "after (tuned)": tab1["errors_mm"]}))
    for label, tab in (("before", tab0), ("after", tab1)):
        if tab["diverged"]:
            print(f"{label}: DIVERGED at {tab['diverged_at_s']:.2f} s (errors reported as NaN)")
    per_it = res.history["seconds"]
    L = run.rcfg.L
    start = {k: np.asarray(v).tolist() for k, v in run.gains._asdict().items()}
    gains_io.save_gains(out / "gains.json", gains1, L, run.model.body.joint_names, start=start)
    results = {
        "before": {"errors_mm": {k: tab0["errors_mm"][k] for k in ("rms", "max")}, **tab0},
        "after": {"errors_mm": {k: tab1["errors_mm"][k] for k in ("rms", "max")}, **tab1},
        "paper_table1_mm": report.PAPER_TABLE1,
        "training": {**horizon, "iterations": res.iterations, "stopped": res.stopped, "best_loss": res.best_loss,
                     "mode": opt_cfg.mode, "optimiser": opt_cfg.optimiser, "lr": opt_cfg.lr},
        "history": res.history,
        "wall_s": {"setup": run.setup_s, "evaluation_before": eval_before_s, "evaluation_after": eval_after_s,
                   "compile_first_iteration": res.compile_s, "per_iteration": per_it,
                   "per_iteration_median": float(np.median(per_it[1:])) if len(per_it) > 1 else None,
                   "training": train_s, "total": None},
        "config": cfg,
    }
    plot(out, res.history, run, e0, e1)
    results["wall_s"]["total"] = time.perf_counter() - t_start
    safety.write_json(out / "results.json", results)
    print(f"\nwrote {out}/gains.json, results.json, loss.png, path.png, errors.png "
          f"({results['wall_s']['total']:.0f} s in all)")
    return safety.EXIT_DIVERGED if tab1["diverged"] else 0


def run_meta(cfg: dict) -> dict:
    """What a checkpoint must match to be resumed: the config, less the keys that only say how
    long to run (iterations, patience, checkpoint_every)."""
    ident = {k: v for k, v in cfg.items() if k != "tuning"}
    ident["tuning"] = {k: v for k, v in cfg["tuning"].items() if k not in ("iterations", "patience", "checkpoint_every")}
    return {"config_sha": hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()[:16]}


def check_resume(ckpt: Path, meta: dict) -> None:
    """(reliability) Before any computation: ``UserError`` when ``ckpt`` is unreadable, truncated
    or from another run (``tuning.optimise`` checks the optimiser state again when it loads it)."""
    import numpy as np

    from experiments.safety import UserError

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


def resume_hint(args, ckpt: Path) -> str:
    """(reliability) What to type to go on from ``ckpt``."""
    if not ckpt.exists():
        return "no checkpoint written yet (nothing to resume)"
    cmd = "hydrojax tune --resume --out " + str(args.out)
    cmd += f" --config {args.config}" if args.config else ""
    cmd += f" --iterations {args.iterations}" if args.iterations is not None else ""
    return f"checkpoint {ckpt}; resume with: {cmd}"


if __name__ == "__main__":  # the same error path as ``hydrojax tune``
    from experiments.cli import run_command

    sys.exit(run_command("tune", sys.argv[1:]))
