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

PAPER_TABLE1 = {"rms": {"x": 0.0423, "y": 0.0322, "z": 0.4835}, "max": {"x": 0.1760, "y": 0.3220, "z": 1.9310}}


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


def segment_for(K: int, S: int) -> int:
    """A segment length dividing K near S (nested checkpointing needs K % S == 0), or 0."""
    if S <= 0 or K <= S:
        return 0
    divs = [d for d in range(max(1, S // 2), min(K - 1, 2 * S) + 1) if K % d == 0]
    return min(divs, key=lambda d: abs(d - S)) if divs else 0


def make_loss(run, tcfg: dict, bounds, weights):
    """θ → (loss, aux) on the training horizon, and a description of that horizon."""
    from tuning import losses, params

    L = run.rcfg.L
    K = run.ref.q_d.shape[0] - 1
    if tcfg["horizon"] == "full":
        rcfg = dataclasses.replace(run.rcfg, segment=segment_for(K, tcfg["segment"]))
        desc = {"horizon": "full", "periods": K, "segment": rcfg.segment}
        return (lambda th: losses.tracking_loss(run.model, params.to_gains(th, bounds), run.ref, rcfg, weights)), desc
    length = int(round(tcfg["window_s"] / L))
    skip = int(round(tcfg["skip_s"] / L))
    wref = losses.windows(run.ref, tcfg["windows"], min(length, K))
    rcfg = dataclasses.replace(run.rcfg, segment=segment_for(min(length, K), tcfg["segment"]))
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


def table_text(rows: dict) -> str:
    """rows: label → errors_mm dict (or None for a diverged run with a note)."""
    head = f"{'[mm]':<22}" + "".join(f"{h:>9}" for h in ("RMS X", "RMS Y", "RMS Z", "max X", "max Y", "max Z"))
    lines = [head]
    for label, (err, note) in rows.items():
        vals = [err["rms"][a] for a in "xyz"] + [err["max"][a] for a in "xyz"]
        lines.append(f"{label:<22}" + "".join(f"{v:9.4f}" for v in vals) + (f"   {note}" if note else ""))
    return "\n".join(lines)


def gains_json(gains, L, joint_names, before=None) -> dict:
    import numpy as np

    from hydrojax.controllers import tdc_to_pid

    pid = tdc_to_pid(gains, L)
    out = {
        "L": L,
        "units": {"L": "s", "m_bar": "mA/(rad/s^2) (prismatic: mA/(m/s^2))", "zeta": "-", "omega_n": "rad/s",
                  "Kp": "mA/rad (mA/m)", "Ki": "mA/(rad s) (mA/(m s))", "Kd": "mA/(rad/s) (mA/(m/s))"},
        "law": "TDC eq. 7; PID eq. 8 with Kd = m_bar/L, Kp = 2 zeta omega_n Kd, Ki = omega_n^2 Kd (eq. 9)",
        "joints": [],
    }
    for j, name in enumerate(joint_names):
        out["joints"].append({"joint": name, **{k: float(np.asarray(getattr(gains, k))[j]) for k in ("m_bar", "zeta", "omega_n")},
                              **{k: float(np.asarray(getattr(pid, k))[j]) for k in ("Kp", "Ki", "Kd")}})
    if before is not None:
        out["start"] = {k: np.asarray(getattr(before, k)).tolist() for k in ("m_bar", "zeta", "omega_n")}
    return out


def plot(out: Path, history, run, before, after):
    """loss.png, path.png (tool path in the circle's plane, error magnified), errors.png."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(6, 4))
    ax.semilogy(np.arange(1, len(history["loss"]) + 1), history["loss"], "o-")
    ax.set_xlabel("iteration")
    ax.set_ylabel("training loss [mm-equivalent]")
    ax.set_title("tuning loss")
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "loss.png", dpi=120)
    plt.close(fig)

    a, b = (np.asarray(x, float) for x in run.task.plane)
    c = np.asarray(run.task.centre, float)
    p_d = np.asarray(run.ref.p_d[1:])
    mag = 100.0
    fig, ax = plt.subplots(figsize=(6, 6))
    ax.plot((p_d - c) @ a * 1e3, (p_d - c) @ b * 1e3, "k-", lw=0.8, label="target")
    for label, (tab, e), style in (("before", before, "r-"), ("after", after, "b-")):
        p = p_d + mag * e * 1e-3
        ok = np.all(np.isfinite(p), axis=1)
        ax.plot(((p - c) @ a * 1e3)[ok], ((p - c) @ b * 1e3)[ok], style, lw=0.8, label=f"{label} (error ×{mag:g})")
    ax.set_aspect("equal")
    ax.set_xlabel("in-plane axis 1 [mm]")
    ax.set_ylabel("in-plane axis 2 [mm]")
    ax.set_title("tool path in the circle's plane")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "path.png", dpi=120)
    plt.close(fig)

    t = np.asarray(run.ref.t[1:])
    fig, axs = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for i, name in enumerate("XYZ"):
        for label, (tab, e), style in (("before", before, "r-"), ("after", after, "b-")):
            axs[i].plot(t, e[:, i], style, lw=0.6, label=label)
        axs[i].set_ylabel(f"e_{name} [mm]")
        axs[i].grid(True, alpha=0.3)
    axs[0].legend(fontsize=8)
    axs[-1].set_xlabel("t [s]")
    fig.suptitle("tool position error per axis, full circle")
    fig.tight_layout()
    fig.savefig(out / "errors.png", dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="hydrojax tune", description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=None, help="TOML config (default: built-in arm and the paper's task)")
    ap.add_argument("--out", default="out/tune", help="output directory")
    ap.add_argument("--iterations", type=int, default=None, help="optimiser iterations (default: [tuning] iterations)")
    ap.add_argument("--resume", action="store_true", help="continue from DIR/checkpoint.npz")
    args = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    from experiments import build, config
    from tuning import optimise, params

    t_start = time.perf_counter()
    try:
        overrides = {"tuning": {"iterations": args.iterations}} if args.iterations is not None else None
        cfg = config.load(args.config, overrides)
        run = build.build(cfg)
        tcfg = cfg["tuning"]
        bounds = make_bounds(tcfg, run.gains)
    except config.ConfigError as err:
        print(f"hydrojax tune: {err}", file=sys.stderr)
        return 2
    weights = make_weights(tcfg)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    print(f"setup (model, IK of {run.ref.q_d.shape[0] - 1} periods): {run.setup_s:.1f} s", flush=True)

    t0 = time.perf_counter()
    tab0, traj0, e0 = evaluate(run, run.gains)
    eval_before_s = time.perf_counter() - t0
    loss_fn, horizon = make_loss(run, tcfg, bounds, weights)
    opt_cfg = optimise.OptConfig(iterations=tcfg["iterations"], lr=tcfg["lr"], clip=tcfg["clip"], rtol=tcfg["rtol"],
                                 patience=tcfg["patience"], checkpoint_every=tcfg["checkpoint_every"], mode=tcfg["mode"])
    ident = {k: v for k, v in cfg.items() if k != "tuning"}
    ident["tuning"] = {k: v for k, v in tcfg.items() if k not in ("iterations", "patience", "checkpoint_every")}
    meta = {"config_sha": hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()[:16]}
    theta0 = params.from_gains(run.gains, bounds)
    print(f"training on {horizon}; {opt_cfg.iterations} iterations at most", flush=True)
    t0 = time.perf_counter()
    res = optimise.optimise(loss_fn, theta0, opt_cfg, checkpoint=out / "checkpoint.npz", resume=args.resume, meta=meta)
    train_s = time.perf_counter() - t0
    gains1 = params.to_gains(res.best_theta, bounds)

    t0 = time.perf_counter()
    tab1, traj1, e1 = evaluate(run, gains1)
    eval_after_s = time.perf_counter() - t0

    def note(tab):
        return f"diverged at {tab['diverged_at_s']:.2f} s" if tab["diverged"] else ""

    print()
    print(table_text({"paper (Table 1, sim)": (PAPER_TABLE1, ""), "before (Chang & Jung)": (tab0["errors_mm"], note(tab0)),
                      "after (tuned)": (tab1["errors_mm"], note(tab1))}))
    per_it = res.history["seconds"]
    L = run.rcfg.L
    (out / "gains.json").write_text(json.dumps(gains_json(gains1, L, run.model.body.joint_names, run.gains), indent=2))
    results = {
        "before": {"errors_mm": {k: tab0["errors_mm"][k] for k in ("rms", "max")}, **tab0},
        "after": {"errors_mm": {k: tab1["errors_mm"][k] for k in ("rms", "max")}, **tab1},
        "paper_table1_mm": PAPER_TABLE1,
        "training": {**horizon, "iterations": res.iterations, "stopped": res.stopped, "best_loss": res.best_loss,
                     "mode": opt_cfg.mode, "optimiser": opt_cfg.optimiser, "lr": opt_cfg.lr},
        "history": res.history,
        "wall_s": {"setup": run.setup_s, "evaluation_before": eval_before_s, "evaluation_after": eval_after_s,
                   "compile_first_iteration": res.compile_s, "per_iteration": per_it,
                   "per_iteration_median": float(np.median(per_it[1:])) if len(per_it) > 1 else None,
                   "training": train_s, "total": None},
        "config": cfg,
    }
    plot(out, res.history, run, (tab0, e0), (tab1, e1))
    results["wall_s"]["total"] = time.perf_counter() - t_start
    (out / "results.json").write_text(json.dumps(results, indent=2, default=float))
    print(f"\nwrote {out}/gains.json, results.json, loss.png, path.png, errors.png "
          f"({results['wall_s']['total']:.0f} s in all)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
