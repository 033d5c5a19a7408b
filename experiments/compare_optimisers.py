"""Gradient (Adam on value+grad) versus gradient-free search (ES with CSA, random search) for the
same tuning problem and the same rollout budget (issue 4, item 6).

Problem: the tracking loss of ``tuning.losses`` over the first ``--seconds`` of the paper's
circle (a short horizon keeps the study to a few minutes on 2 CPU cores), θ in the box ×/÷10
around the Chang & Jung defaults. The gradient method runs ``--iterations`` Adam steps; a
value+grad counts as r forward rollouts, r = measured time(value+grad)/time(forward) on this
horizon. Each gradient-free method gets the same budget in rollouts and reports how many rollouts
and seconds it needed to reach the gradient method's final (best) loss, if it did.

    python -m experiments.compare_optimisers [--seconds 3] [--iterations 20] [--out out/compare_optimisers.json]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.compare_optimisers", description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3.0, help="[s] simulated horizon (start of the circle)")
    ap.add_argument("--iterations", type=int, default=20)
    ap.add_argument("--lam", type=int, default=8, help="population per generation (vmapped)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="out/compare_optimisers.json")
    args = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    from experiments import build, config
    from tuning import gradient_free, losses, optimise, params

    ramp = 2.0
    cfg = config.load(overrides={"task": {"revolutions": (args.seconds - ramp / 2) * 5.0 / 360.0, "ramp": ramp}})
    run = build.build(cfg)
    K = run.ref.q_d.shape[0] - 1
    tc = cfg["tuning"]
    bounds = params.default_bounds(run.gains, tc["bound_factor"])
    from experiments.tune import make_weights

    w = make_weights(tc)
    n = run.model.n
    loss_th = lambda th: losses.tracking_loss(run.model, params.to_gains(th, bounds), run.ref, run.rcfg, w)
    loss_x = lambda x: loss_th(params.unflatten(x, n))[0]
    th0 = params.from_gains(run.gains, bounds)
    x0 = np.asarray(params.flatten(th0))

    # cost of a value+grad in forward rollouts, measured here
    fwd = jax.jit(loss_x)
    compiled = optimise.value_and_grad(loss_th, "rev")
    jax.block_until_ready(fwd(x0))
    jax.block_until_ready(compiled[0](th0))

    def best_time(fn, arg, reps=3):
        ts = []
        for _ in range(reps):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(arg))
            ts.append(time.perf_counter() - t0)
        return min(ts)

    t_fwd, t_vg = best_time(fwd, jnp.asarray(x0)), best_time(compiled[0], th0)
    ratio = t_vg / t_fwd
    opt = optimise.OptConfig(iterations=args.iterations, lr=tc["lr"], clip=tc["clip"], rtol=0.0, patience=10**6)
    t0 = time.perf_counter()
    g = optimise.optimise(loss_th, th0, opt, log=False, compiled=compiled)
    grad_s = time.perf_counter() - t0
    target = g.best_loss
    budget = int(np.ceil(g.iterations * ratio))
    best_so_far = np.minimum.accumulate(g.history["loss"])
    k_hit = int(np.argmax(best_so_far <= target))  # first iteration reaching the final best
    rows = {"gradient (Adam, reverse mode)": {
        "final_loss": target, "start_loss": g.history["loss"][0], "iterations": g.iterations,
        "rollouts_to_target": (k_hit + 1) * ratio, "seconds_to_target": float(np.sum(g.history["seconds"][1 : k_hit + 1])),
        "seconds_total": grad_s, "rollout_budget": budget}}

    f_batch = gradient_free.batched(loss_x)
    jax.block_until_ready(f_batch(jnp.asarray(np.tile(x0, (args.lam, 1)))))
    jax.block_until_ready(f_batch(jnp.asarray(x0[None])))  # both batch shapes compiled before timing
    t_batch = best_time(f_batch, jnp.asarray(np.tile(x0, (args.lam, 1))))
    for name, method in (("ES (mu/mu_w, lambda) with CSA", gradient_free.es), ("random search (1+lambda)", gradient_free.random_search)):
        r = method(f_batch, x0, budget, lam=args.lam, seed=args.seed)
        best = np.asarray(r.history["best"])
        hit = np.flatnonzero(best <= target)
        rows[name] = {
            "final_loss": r.loss, "rollouts_used": r.history["rollouts"][-1], "rollout_budget": budget,
            "reached_target": bool(hit.size), "rollouts_to_target": r.history["rollouts"][hit[0]] if hit.size else None,
            "seconds_to_target": r.history["seconds"][hit[0]] if hit.size else None,
            "seconds_total": r.history["seconds"][-1], "history": r.history,
        }
    out = {"horizon_s": K * run.rcfg.L, "periods": K, "lam": args.lam, "forward_s": t_fwd, "value_grad_s": t_vg,
           "value_grad_over_forward": ratio, "batch_forward_s": t_batch,
           "batch_speedup_per_rollout": t_fwd * args.lam / t_batch, "methods": rows,
           "gradient_history": g.history}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    from experiments.safety import write_json

    write_json(args.out, out)
    print(f"horizon {K * run.rcfg.L:.1f} s ({K} periods); value+grad / forward = {ratio:.1f}; "
          f"vmapped batch of {args.lam}: {t_fwd * args.lam / t_batch:.2f}x per rollout")
    print(f"{'method':<32}{'final loss':>12}{'rollouts→target':>18}{'s→target':>10}{'budget':>8}")
    for name, r in rows.items():
        rt = r["rollouts_to_target"]
        st = r["seconds_to_target"]
        print(f"{name:<32}{r['final_loss']:12.5g}{(f'{rt:.0f}' if rt is not None else 'not reached'):>18}"
              f"{(f'{st:.1f}' if st is not None else '-'):>10}{r['rollout_budget']:>8}")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
