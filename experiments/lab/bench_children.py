"""The measurements of ``hydrojax bench``, each in a process of its own (its dtype, device
count, XLA flags and a fresh RSS): ``python -m experiments.lab.bench_children --child
single|grad|mc|steps --cache REF.npz ...`` prints one JSON line. The reference (IK of the circle)
is solved once by the parent and handed over in the .npz.
"""

from __future__ import annotations

import json
import os
import statistics
import time
from pathlib import Path

from experiments.lab.hlo import compile_and_time, count_kernels, loop_buffers, loop_summary, peak_rss_mb, period_flops, timed
from hydrojax.reference.numpy_plant import pinocchio_loop


PIN_TOL = 1e-9  # [rad or m] float64 agreement of the Pinocchio loop and the JAX rollout


# The bench measures the paper's plant (``PlantOptions.ideal()``): the Pinocchio + numpy baseline
# reproduces exactly that plant, so both sides do the same arithmetic. The realistic nominal plant
# adds the spool lag, the relief valve, the directional efficiency and the encoder (a few percent
# of a period's flops).
IDEAL_PLANT = {"spool_lag": False, "relief": False, "directional_eta": False, "quantise": False,
               "encoder_noise": False}


def overrides(seconds: float | None) -> dict:
    """Config overrides for a circle of ``seconds`` swept time (None: the paper's full circle),
    on the paper's plant (``IDEAL_PLANT``)."""
    if seconds is None:
        return {"plant": dict(IDEAL_PLANT)}
    from hydrojax.task import revolutions_for

    return {"task": {"revolutions": revolutions_for(seconds)}, "plant": dict(IDEAL_PLANT)}


def _load(cache: str, dtype: str):
    """(model, gains, ref, rcfg) from the config and the cached reference, cast to ``dtype``."""
    import numpy as np

    from experiments.runtime import build, config
    from hydrojax.task import Reference
    from tuning.montecarlo import cast

    z = np.load(cache, allow_pickle=False)
    cfg = config.load(overrides=json.loads(str(z["overrides"])))
    model, gains, _, _, rcfg = build.parts(cfg)
    ref = Reference(t=z["t"], p_d=z["p_d"], R_d=z["R_d"], q_d=z["q_d"])
    model, gains, ref = cast((model, gains, ref), np.float64 if dtype == "float64" else np.float32)
    return model, gains, ref, rcfg


def child_single(cache: str, dtype: str, repeat: int, *, segment: int, pin_periods: int, outdir: str,
                 grad: bool = True, flops: bool = True, plain: bool = False) -> dict:
    """Forward rollout, value+grad of the loss, and (float64) the Pinocchio loop, one dtype;
    ``plain`` (float32): also the rollout with plain float32 position sums, its trajectory saved
    for the comparison with float64."""
    import jax
    import numpy as np

    from hydrojax.dynamics import tool_position
    from hydrojax.rollout import rollout_jit

    model, gains, ref, rcfg = _load(cache, dtype)
    K = ref.q_d.shape[0] - 1
    steps = K * rcfg.plant.substeps
    res = {"dtype": dtype, "periods": K, "sim_s": K * rcfg.L, "substeps": rcfg.plant.substeps}

    t0 = time.perf_counter()
    fwd = rollout_jit.lower(model, gains, ref.q_d, rcfg).compile()
    res["forward_compile_s"] = time.perf_counter() - t0
    res["kernels"] = count_kernels(fwd)
    res["hlo"] = loop_summary(fwd, K)
    from hydrojax.rollout import initial_carry

    res["carry_leaves"] = len(jax.tree.leaves(initial_carry(model, gains, ref.q_d[0], cfg=rcfg)))
    if flops:
        res.update(period_flops(model, gains, ref.q_d, rcfg=rcfg))
    res["loop_max_buffer_bytes"] = loop_buffers(fwd)
    traj = fwd(model, gains, ref.q_d)
    if traj.q.dtype != np.dtype(dtype):
        raise AssertionError(f"rollout ran in {traj.q.dtype}, expected {dtype}")
    if bool(traj.diverged):
        raise AssertionError(f"the {dtype} rollout diverged at period {int(traj.diverged_at)}")
    best, med = timed(lambda: fwd(model, gains, ref.q_d), repeat)
    res.update(forward_s=best, forward_median_s=med, forward_steps_per_s=steps / best, forward_rtf=K * rcfg.L / best,
               forward_us_per_step=best / steps * 1e6)
    p = jax.jit(jax.vmap(lambda q: tool_position(model, q)))(traj.q)
    from experiments.runtime.files import save_npz

    save_npz(Path(outdir) / f"traj_{dtype}.npz", q=np.asarray(traj.q, np.float64), p=np.asarray(p, np.float64))
    if plain:
        import dataclasses

        q = rollout_jit(model, gains, ref.q_d, dataclasses.replace(rcfg, compensated=False)).q
        p = jax.jit(jax.vmap(lambda q: tool_position(model, q)))(q)
        save_npz(Path(outdir) / f"traj_{dtype}_plain.npz", q=np.asarray(q, np.float64), p=np.asarray(p, np.float64))

    if grad:
        res.update(_value_and_grad(model, gains, ref, rcfg, segment, repeat, best))
    if dtype == "float64" and pin_periods:
        Kp = min(pin_periods, K)
        # interleaved rounds (one JAX rollout, then one Pinocchio loop, `rounds` times): both see
        # the same load on a shared machine; the ratio is reported as best-vs-best and as the
        # median of the per-round ratios
        rounds = max(repeat, 5)
        runs, jax_us = [], []
        for _ in range(rounds):
            t0 = time.perf_counter()
            jax.block_until_ready(fwd(model, gains, ref.q_d))
            jax_us.append((time.perf_counter() - t0) / steps * 1e6)
            runs.append(pinocchio_loop(model, gains, ref.q_d, rcfg=rcfg, K=Kp))
        q_pin, t_pin = runs[0][0], min(t for _, t in runs)
        res["pin_runs_s"] = [t for _, t in runs]
        pin_us = [t / (Kp * rcfg.plant.substeps) * 1e6 for _, t in runs]
        diff = float(np.max(np.abs(q_pin - np.asarray(traj.q[:Kp]))))
        res.update(pin_periods=Kp, pin_s=t_pin, pin_us_per_step=min(pin_us), pin_max_joint_diff=diff,
                   pin_extrapolated_full_s=t_pin / Kp * K, interleaved_rounds=rounds,
                   interleaved_jax_us=jax_us, interleaved_pin_us=pin_us,
                   speedup_interleaved_best=min(pin_us) / min(jax_us),
                   speedup_interleaved_median=statistics.median(p / j for p, j in zip(pin_us, jax_us)))
        res["speedup_vs_pinocchio"] = res["pin_us_per_step"] / res["forward_us_per_step"]
        if not diff < PIN_TOL:
            raise AssertionError(f"Pinocchio loop and JAX rollout differ by {diff:.3e} rad (> {PIN_TOL:g}) over {Kp} periods")
    res["max_rss_MB"] = peak_rss_mb()
    return res


def _value_and_grad(model, gains, ref, rcfg, segment: int, repeat: int, forward_s: float) -> dict:
    """Value + gradient of the tuning loss w.r.t. the gains (nested checkpointing of ``segment``
    periods), against the forward loss and the forward rollout (``forward_s``)."""
    import dataclasses

    import jax
    import numpy as np

    from tuning.losses import LossWeights, tracking_loss

    loss_name = "tuning.losses.tracking_loss"
    lossf = lambda g, c: tracking_loss(model, g, ref, cfg=c, weights=LossWeights())[0]  # noqa: E731

    from hydrojax.rollout import effective_segment

    K = ref.q_d.shape[0] - 1
    seg = effective_segment(K, segment)
    gcfg = dataclasses.replace(rcfg, segment=seg)
    res = {"loss": loss_name, "segment": seg}
    _, t = compile_and_time(lambda g: lossf(g, rcfg), (gains,), repeat)
    res["loss_compile_s"], res["loss_s"] = t["compile_s"], t["best_s"]
    vg, t = compile_and_time(jax.value_and_grad(lambda g: lossf(g, gcfg)), (gains,), repeat)
    value, grad = vg(gains)
    gflat = np.concatenate([np.ravel(x) for x in jax.tree.leaves(grad)])
    if not np.all(np.isfinite(gflat)):
        raise AssertionError("non-finite gradient of the loss")
    res.update(grad_compile_s=t["compile_s"], grad_s=t["best_s"], grad_median_s=t["median_s"],
               grad_hlo=loop_summary(vg, K))
    res.update(loss_value=float(value), grad=[float(x) for x in gflat], grad_ratio_forward=res["grad_s"] / forward_s,
               grad_ratio_loss=res["grad_s"] / res["loss_s"], grad_xla_temp_MB=t["temp_MB"])
    return res


def child_grad(cache: str, dtype: str, repeat: int, *, segment: int) -> dict:
    """Value+grad alone in a fresh process (its max RSS is the gradient's): one segment length."""
    import dataclasses

    import jax

    from tuning.losses import LossWeights, tracking_loss

    model, gains, ref, rcfg = _load(cache, dtype)
    from hydrojax.rollout import effective_segment

    K = ref.q_d.shape[0] - 1
    seg = effective_segment(K, segment)
    gcfg = dataclasses.replace(rcfg, segment=seg)
    vg, t = compile_and_time(jax.value_and_grad(lambda g: tracking_loss(model, g, ref, cfg=gcfg, weights=LossWeights())[0]),
                             (gains,), repeat)
    return {"dtype": dtype, "segment": seg, "periods": K, "grad_s": t["best_s"], "grad_median_s": t["median_s"],
            "grad_compile_s": t["compile_s"], "grad_xla_temp_MB": t["temp_MB"], "max_rss_MB": peak_rss_mb(),
            "hlo": loop_summary(vg, K)}


def child_mc(cache: str, dtype: str, repeat: int, *, batches: list, horizons: list) -> dict:
    """``tuning.montecarlo.evaluate`` throughput per batch on this process's devices."""
    import jax
    import numpy as np

    from tuning import montecarlo as mc
    from tuning import plants

    model, gains, ref, rcfg = _load(cache, dtype)
    spec = plants.parse_spec({})
    nd = len(jax.devices())
    mesh = plants.device_mesh() if nd > 1 else None
    rows = []
    for B, K in zip(batches, horizons):
        K = min(K, ref.q_d.shape[0] - 1)
        _, models, axes, keys = plants.sample(model, spec, jax.random.PRNGKey(0), N=B, noise_key=jax.random.PRNGKey(1))
        args = (models, axes, gains, ref.q_d[: K + 1], ref.p_d[: K + 1], rcfg, keys)
        t0 = time.perf_counter()
        mc.evaluate(*args, chunk=B, mesh=mesh)
        first = time.perf_counter() - t0
        ts = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            r = mc.evaluate(*args, chunk=B, mesh=mesh)
            ts.append(time.perf_counter() - t0)
        best = min(ts)
        steps = B * K * rcfg.plant.substeps
        rows.append({"batch": B, "periods": K, "first_call_s": first, "run_s": best, "steps_per_s": steps / best,
                     "diverged": int(np.sum(r["diverged"]))})
    return {"dtype": dtype, "devices": nd, "xla_flags": os.environ.get("XLA_FLAGS", ""), "rows": rows}


def child_steps(cache: str, seconds: float) -> dict:
    """Accuracy of the integration step: semi-implicit Euler 1, 2, 5, 10 substeps and RK4 against
    RK4 with 10 substeps (0.1 ms), float64, over the first ``seconds`` of the circle."""
    import dataclasses

    import jax
    import numpy as np

    from hydrojax.analysis import metrics
    from hydrojax.dynamics import tool_position
    from hydrojax.rollout import rollout_jit

    model, gains, ref, rcfg = _load(cache, "float64")
    K = min(int(round(seconds / rcfg.L)), ref.q_d.shape[0] - 1)
    q_d = ref.q_d[: K + 1]
    sub = ref._replace(t=ref.t[: K + 1], p_d=ref.p_d[: K + 1], q_d=q_d)
    variants = [("semi_implicit_euler", 1), ("semi_implicit_euler", 2), ("semi_implicit_euler", 5),
                ("semi_implicit_euler", 10), ("rk4", 1), ("rk4", 10)]
    trajs, rows = {}, []
    for integ, ns in variants:
        c = dataclasses.replace(rcfg, plant=dataclasses.replace(rcfg.plant, integrator=integ, substeps=ns))
        f = rollout_jit.lower(model, gains, q_d, c).compile()
        tr = f(model, gains, q_d)
        best, _ = timed(lambda: f(model, gains, q_d), 2)
        trajs[(integ, ns)] = tr
        t1 = metrics.table1(model, tr, sub)
        rows.append({"integrator": integ, "substeps": ns, "dt_ms": rcfg.L / ns * 1e3, "run_s": best,
                     "us_per_period": best / K * 1e6, "diverged": bool(tr.diverged),
                     "rms_mm": t1["errors_mm"]["rms"], "rms_3d_mm": t1["errors_mm"]["rms_3d"]})
    ref_tr = trajs[("rk4", 10)]
    fk = jax.jit(jax.vmap(lambda q: tool_position(model, q)))
    p_ref = np.asarray(fk(ref_tr.q))
    for row, (key, tr) in zip(rows, trajs.items()):
        row["max_joint_diff_rad"] = float(np.max(np.abs(np.asarray(tr.q) - np.asarray(ref_tr.q))))
        row["max_tool_diff_mm"] = float(np.max(np.linalg.norm(np.asarray(fk(tr.q)) - p_ref, axis=1)) * 1e3)
    return {"seconds": K * rcfg.L, "reference": "rk4, 10 substeps (0.1 ms)", "rows": rows}


def run_child(args) -> int:
    kw = json.loads(args.arg)
    import jax

    jax.config.update("jax_enable_x64", args.dtype != "float32")
    repeat = args.repeat or 2
    if args.child == "single":
        r = child_single(args.cache, args.dtype, repeat, segment=kw["segment"], pin_periods=kw["pin_periods"], outdir=args.out, grad=kw.get("grad", True),
                         flops=kw.get("flops", True), plain=kw.get("plain", False))
    elif args.child == "grad":
        r = child_grad(args.cache, args.dtype, repeat, segment=kw["segment"])
    elif args.child == "mc":
        r = child_mc(args.cache, args.dtype, repeat, batches=kw["batches"], horizons=kw["horizons"])
    elif args.child == "steps":
        r = child_steps(args.cache, kw["seconds"])
    else:
        raise ValueError(args.child)
    print(json.dumps(r), flush=True)
    return 0


def main(argv=None) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="python -m experiments.lab.bench_children", description=__doc__.splitlines()[0])
    ap.add_argument("--child", required=True, choices=("single", "grad", "mc", "steps"))
    ap.add_argument("--cache", required=True, help="the reference .npz the parent wrote")
    ap.add_argument("--dtype", default="float64", choices=("float32", "float64"))
    ap.add_argument("--out", default=None, help="folder of the trajectory files (single)")
    ap.add_argument("--repeat", type=int, default=None)
    ap.add_argument("--arg", default="{}", help="the child's keywords as JSON")
    return run_child(ap.parse_args(argv))


if __name__ == "__main__":
    import sys

    sys.exit(main())
