"""Gradient (L-BFGS, and Adam, on value+grad) versus gradient-free search (ES with CSA, random
search) on the same tuning objective under the same wall-clock budget: loss against wall time.

Objective: the nominal tracking loss of ``tuning.losses`` (the default weights of [tuning]) over
the whole circle (``--seconds 0``, the default) or its first ``--seconds``, θ in the box ×/÷10
around the default gains. Every method gets ``--budget`` seconds of wall time after its programs
are compiled (compilation is reported apart); the gradient-free methods evaluate populations of
``--lam`` rollouts with one vmapped program. The best loss so far is recorded against wall time
for each, plotted in one figure and written as JSON.

    python -m experiments.studies.compare_optimisers [--seconds 0] [--budget 120] [--lam 8] [--out out/compare_optimisers]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from experiments.runtime import errors, files


def main(argv=None) -> int:
    from experiments.runtime import flags

    ap = argparse.ArgumentParser(prog="python -m experiments.studies.compare_optimisers", description=__doc__.splitlines()[0],
                                 parents=[flags.out("out/compare_optimisers"), flags.seed(0, "the gradient-free searches")])
    ap.add_argument("--seconds", type=float, default=0.0, help="[s] simulated horizon (0: the whole circle)")
    ap.add_argument("--budget", type=float, default=120.0, help="[s] wall time per method, after compilation")
    ap.add_argument("--lam", type=int, default=8, help="population per generation (vmapped)")
    args = ap.parse_args(argv)
    from experiments.runtime.session import started, study_prog

    errors.number_flag("--budget", args.budget, above=0.0)
    errors.int_flag("--lam", args.lam, least=2, most=4096)
    errors.int_flag("--seed", args.seed)
    errors.number_flag("--seconds", args.seconds, least=0.0, most=1e6)
    with started(study_prog("compare_optimisers"), args, config=False) as (_, d):
        return _run(args, d)


def _run(args, d: Path) -> int:
    import jax

    import jax.numpy as jnp
    import numpy as np

    from experiments.runtime import build, config, figures
    from hydrojax.task import CircleTask, revolutions_for
    from tuning import losses, params
    from tuning import solvers

    over = {}
    if args.seconds > 0:  # at least 0.1 s of sweep after the default ramp
        ramp = CircleTask.ramp
        over = {"task": {"revolutions": revolutions_for(max(args.seconds, ramp / 2 + 0.1), ramp=ramp)}}
    cfg = config.load(overrides=over or None)
    run = build.build(cfg)
    K = run.ref.q_d.shape[0] - 1
    tc = cfg["tuning"]
    bounds = params.default_bounds(run.gains, tc["bound_factor"])
    w = config.make(cfg, "tuning.weights")
    n = run.model.n
    import dataclasses

    # the loss `hydrojax tune` trains on: the exact encoder (through the quantiser it is a staircase)
    rcfg = dataclasses.replace(run.rcfg, segment=tc["segment"] if K > tc["segment"] else 0,
                               plant=losses.training_plant(run.rcfg.plant))
    loss_th = lambda th: losses.tracking_loss(run.model, params.to_gains(th, bounds), run.ref, cfg=rcfg, weights=w)  # noqa: E731
    loss_x = lambda x: loss_th(params.unflatten(x, n))[0]  # noqa: E731
    th0 = params.from_gains(run.gains, bounds)
    x0 = np.asarray(params.flatten(th0))

    t0 = time.perf_counter()
    compiled = solvers.value_and_grad(loss_th, "rev")
    jax.block_until_ready(compiled[0](th0))
    compile_grad = time.perf_counter() - t0
    f_batch = solvers.batched(loss_x)
    t0 = time.perf_counter()
    jax.block_until_ready(f_batch(jnp.asarray(np.tile(x0, (args.lam, 1)))))
    jax.block_until_ready(f_batch(jnp.asarray(x0[None])))
    compile_batch = time.perf_counter() - t0
    start_loss = float(compiled[0](th0)[0][0])

    rows, curves = {}, {}
    for method in ("lbfgs", "adam"):
        evals_t = []

        def log(_line, evals_t=evals_t):
            evals_t.append(time.perf_counter())

        t_start = time.perf_counter()
        opt = solvers.OptConfig(method=method, iterations=10**6, ftol=0.0, gtol=0.0, patience=1, lr=tc["lr"])
        res = _run_for(solvers.minimise, loss_th, th0, opt, compiled, args.budget, log)
        times = np.asarray(res.history["seconds"]).cumsum()
        best = np.minimum.accumulate(res.history["loss"])
        name = f"gradient ({'L-BFGS' if method == 'lbfgs' else 'Adam'}, reverse mode)"
        curves[name] = (times.tolist(), best.tolist())
        rows[name] = {"final_loss": float(best[-1]), "iterations": res.iterations, "evaluations": res.evaluations,
                      "stopped": res.stopped, "seconds": float(times[-1]),
                      "wall_s": time.perf_counter() - t_start}
    for name, method in (("ES (mu/mu_w, lambda) with CSA", "es"), ("random search (1+lambda)", "random")):
        # rollouts per second of the vmapped batch, then the budget in rollouts that fits the wall time
        t0 = time.perf_counter()
        jax.block_until_ready(f_batch(jnp.asarray(np.tile(x0, (args.lam, 1)))))
        per_gen = time.perf_counter() - t0
        budget = int(max(args.lam, args.lam * args.budget / per_gen))
        r = solvers.minimise(loss_th, th0, cfg=solvers.EsConfig(method=method, budget=budget, lam=args.lam, seed=args.seed),
                             compiled=f_batch)
        curves[name] = (list(r.history["seconds"]), list(r.history["best"]))
        rows[name] = {"final_loss": float(r.best_loss), "rollouts": int(r.history["rollouts"][-1]),
                      "seconds": float(r.history["seconds"][-1])}
    out = {"horizon_s": K * run.rcfg.L, "periods": K, "lam": args.lam, "budget_s": args.budget,
           "start_loss": start_loss, "compile_s": {"value_grad": compile_grad, "batch": compile_batch},
           "methods": rows, "curves": curves}
    files.write_json(d / "compare_optimisers.json", out, with_provenance=True)
    figures.loss_vs_time(curves, d / "loss_vs_time.png", title=f"tuning loss, {K * run.rcfg.L:.0f} s of the circle, "
                         f"{args.budget:.0f} s each")
    print(f"horizon {K * run.rcfg.L:.1f} s ({K} periods); start loss {start_loss:.5g}; compile: value+grad "
          f"{compile_grad:.1f} s, batch of {args.lam} {compile_batch:.1f} s")
    print(f"{'method':<36}{'best loss':>12}{'seconds':>10}")
    for name, r in rows.items():
        print(f"{name:<36}{r['final_loss']:12.5g}{r['seconds']:10.1f}")
    print(f"wrote {d / 'compare_optimisers.json'}, {d / 'loss_vs_time.png'}")
    return 0


def _run_for(minimise_fn, loss_fn, th0, opt, compiled, budget, log):
    """``minimise`` with no convergence stop, ended after ``budget`` seconds of iterations."""
    return minimise_fn(loss_fn, th0, cfg=opt, progress=log, compiled=compiled, time_budget=budget)


if __name__ == "__main__":  # the one error path of the commands
    from experiments.runtime.session import run_study

    sys.exit(run_study("compare_optimisers"))
