"""The one optimisation driver: ``minimise(fun, x0, *, cfg, ...) -> Solution``.

It runs a solver's optax-style pair (``init``/``update``: ``tuning.solvers.lbfgs``,
``tuning.solvers.adam``; the searches of ``tuning.solvers.es`` with an ``EsConfig``;
Levenberg-Marquardt, ``tuning.solvers.lm``, with an ``LMConfig`` on a least-squares
``lm.Problem``: identify's fits) over the unconstrained gain parameters θ (``tuning.params``) or
any flat point, and owns what they share: the one
``evaluate`` of a trial (``solution.make_evaluate``), the history, the stopping tests, the
checkpoints, Ctrl-C and the progress lines. The methods are compared side by side by
``python -m experiments.studies.compare_optimisers``.

Stopping (``Solution.stopped``, a ``Stopped``): FTOL — the loss fell by less than ftol
(relative) over the last ``patience`` iterations; GTOL — the gradient's ∞-norm in θ is below
gtol; NO_DESCENT — no trial step decreased the loss (converged to the resolution of the loss);
ITERATIONS — the cap (not converged); BUDGET — ``time_budget`` seconds of iterations (a search:
its rollouts); INTERRUPTED — Ctrl-C or ``stop_after``. θ near a bound has a vanishing gradient
(the sigmoid), so the gradient in θ is the projected gradient of the box problem.

Value and gradient come from one jit-compiled function (``tuning.grad.value_and_grad`` in
``cfg.mode``, reverse by default), traced once: a second trace raises (no silent retracing).
Checkpoints (``tuning.solvers.checkpoint``) hold θ, the loss and gradient there, the solver's
memory, the iteration and the history; they are written atomically after every
``checkpoint_every`` iterations, and ``resume=True`` continues from one, giving bit for bit the
result of an uninterrupted run (same compiled function, same inputs, same order); a checkpoint
that cannot be resumed from (unreadable, truncated, another run's) raises ``CheckpointError``.
Ctrl-C under ``tuning.interrupt.watching()`` drops the evaluation in flight and stops with
INTERRUPTED and the checkpoint of the last finished iteration; outside it (library use) the
checkpoint is written and the KeyboardInterrupt re-raised.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path
from typing import Callable

import jax.numpy as jnp
import numpy as np

from tuning import grad, interrupt, params
from tuning.solvers import adam, checkpoint as ckpt, es, lbfgs, lm
from tuning.solvers.options import EsConfig, LMConfig, OptConfig
from tuning.solvers.solution import (Solution, Stopped, add_record, converged, make_evaluate, new_history,
                                     progress_line)

SOLVERS = {"lbfgs": lbfgs, "adam": adam}


def minimise(fun: Callable | None, x0, *, cfg: OptConfig | EsConfig | LMConfig | None = None,
             method: str | None = None, checkpoint=None, resume: bool = False, progress=None,
             meta: dict | None = None, stop_after: int | None = None, compiled=None,
             time_budget: float | None = None, stepped: bool = False, record=(),
             problem: lm.Problem | None = None) -> Solution:
    """Minimise ``fun(θ) -> (loss, aux)`` (aux with rms_mm, max_mm (3,) [mm], diverged) from θ0 = x0
    (``Gains`` or ``GainsFF`` of (n,) each: θ is flattened to (3n,) or (4n,) for the solvers; or a
    flat point (d,) itself, whose aux may hold ``diverged`` alone, as identify's preconditioned
    fit: its history and progress then show the loss without tracking errors).

    cfg: ``OptConfig`` (gradient methods; default ``OptConfig()``), ``EsConfig`` (searches) or
    ``LMConfig`` (Levenberg-Marquardt on ``problem``);
    method: replaces ``cfg.method``. checkpoint: path of the .npz checkpoint (None: none
    written); resume: continue from it if it exists; progress: callable taking a progress line
    (default: print to stderr; False: silent); meta: JSON-able dict stored in the checkpoint (and
    compared on resume: a mismatch raises ``CheckpointError`` naming the file); stop_after: stop
    (as if interrupted) after this many iterations in total — for tests. compiled: an existing
    ``tuning.grad.value_and_grad(fun, cfg.mode)`` pair to reuse (its compilation is then shared
    between runs; the trace guard still holds); a search: the batched loss (``es.batched``).
    time_budget: [s] stop (BUDGET) once the iterations took this long. stepped: ``fun(θ, step)``,
    step the iteration as an int32 (0 for the start point, k for every trial of iteration k; one
    trace for all), for a loss that changes each iteration, e.g. plants resampled from
    ``fold_in(key, step)``; needs method 'adam' (L-BFGS's curvature pairs and line search assume
    one function). record: names of scalar aux entries kept per iteration in the history too.
    problem: with an ``LMConfig``, the least-squares ``tuning.solvers.lm.Problem`` that
    Levenberg-Marquardt minimises from the point x0 (a pytree), ``fun`` unused (``_least_squares``).
    """
    cfg = OptConfig() if cfg is None else cfg
    log = (lambda s: print(s, file=sys.stderr, flush=True)) if progress is None else (progress or (lambda s: None))
    if isinstance(cfg, LMConfig):
        if problem is None:
            raise ValueError("Levenberg-Marquardt (an LMConfig) needs the least-squares problem")
        return _least_squares(problem, x0, cfg=cfg, log=log)
    if method is not None:
        cfg = dataclasses.replace(cfg, method=method)
    if hasattr(x0, "m_bar"):  # gains θ (tuning.params)
        n = np.asarray(x0.m_bar).shape[0]
        dtype = np.asarray(x0.m_bar).dtype
        to_theta = lambda x: params.unflatten(jnp.asarray(x, dtype=dtype), n)  # noqa: E731
        flat = params.flatten
    else:  # a flat point (d,)
        n, dtype = None, np.asarray(x0).dtype
        to_theta = lambda x: jnp.asarray(x, dtype=dtype)  # noqa: E731
        flat = lambda g: g  # noqa: E731
    x0 = np.asarray(flat(x0), dtype=float)
    if isinstance(cfg, EsConfig):
        if n is None:
            raise ValueError("a search runs over gains θ, not a flat point")
        return _search(fun, x0, cfg=cfg, compiled=compiled, to_theta=to_theta, n=n)
    if stepped and cfg.method != "adam":
        raise ValueError(f"a loss that changes every iteration (stepped) needs method 'adam', not {cfg.method!r}")
    solver = SOLVERS[cfg.method]
    vg, traces = compiled if compiled is not None else grad.value_and_grad(fun, cfg.mode)
    evaluate, timing = make_evaluate(vg, traces, to_theta, stepped=stepped, flatten=flat)
    kw = {"cfg": cfg, "unflatten": to_theta}

    if resume and checkpoint is not None and Path(checkpoint).exists():
        st, it, history = ckpt.load(checkpoint, solver=solver, n_theta=x0.size, method=cfg.method, meta=meta, **kw)
        log(f"resumed from {checkpoint} at iteration {it} (loss {st.f:.6g})")
    else:
        try:
            with interrupt.abortable():
                t = evaluate(x0, 0)
        except KeyboardInterrupt:
            log("interrupted before the first iteration finished; nothing to resume from")
            raise
        if not t.ok:
            raise ValueError(f"the start gains give a non-finite or diverged loss ({t.f:.4g}); "
                             "start from gains that are stable on this task")
        history, it = new_history(record), 0
        add_record(history, t.aux, f=t.f, g=t.g, step=0.0, trials=1, rejected=0, dt=t.seconds, x=x0, record=record)
        st = solver.init(x0, t.f, t.g, **kw)
        log(progress_line(0, cfg.iterations, loss=t.f, rms=_shown(history, "rms_mm", t.aux), mx=_shown(history, "max_mm", t.aux),
                          dt=t.seconds, extra=" (start)"))

    def save(st, it):
        if checkpoint is not None:
            ckpt.save(checkpoint, st, solver=solver, iteration=it, history=history, method=cfg.method, meta=meta)

    stop = dict(gtol=cfg.gtol, ftol=cfg.ftol, patience=cfg.patience)
    stopped = converged(history, st.g, **stop)
    while stopped is None:
        if it >= cfg.iterations:
            stopped = Stopped.ITERATIONS
            break
        if (stop_after is not None and it >= stop_after) or interrupt.requested():
            stopped = Stopped.INTERRUPTED
            break
        if time_budget is not None and sum(history["seconds"][1:]) >= time_budget:
            stopped = Stopped.BUDGET
            break
        t_it = time.perf_counter()
        trial = lambda x: evaluate(x, it + 1)  # noqa: E731
        try:  # Ctrl-C drops the iteration in flight; the state is the last finished one
            with interrupt.abortable():
                new, step = solver.update(st, trial, log=log, **kw)
        except KeyboardInterrupt:
            stopped = Stopped.INTERRUPTED
            save(st, it)
            log(f"interrupted during iteration {it + 1}; checkpoint of iteration {it} written to {checkpoint}")
            if not interrupt.active():
                raise
            break
        if not step.accepted:
            st = new  # L-BFGS: a memory reset inside the line search sticks
            stopped = Stopped.NO_DESCENT
            break
        add_record(history, step.aux, f=new.f, g=new.g, step=float(np.max(np.abs(new.x - st.x))), trials=step.trials,
                   rejected=step.rejected, dt=time.perf_counter() - t_it, x=new.x, record=record)
        st, it = new, it + 1
        log(progress_line(it, cfg.iterations, loss=st.f, rms=_shown(history, "rms_mm", step.aux),
                          mx=_shown(history, "max_mm", step.aux),
                          dt=history["seconds"][-1],
                          extra=f"/it, {step.trials} eval" + (f", {step.rejected} rejected" if step.rejected else "")))
        stopped = converged(history, st.g, **stop)
        if it % cfg.checkpoint_every == 0 or stopped is not None:
            save(st, it)
    save(st, it)
    best = int(np.argmin(history["loss"]))
    best_x = np.asarray(history["theta"][best], dtype=float)
    return Solution(theta=to_theta(st.x), best_theta=to_theta(best_x), best_loss=float(min(history["loss"])),
                    history=history, iterations=it, evaluations=timing["evals"], stopped=stopped,
                    compile_s=timing["compile_s"], traces=traces())


def _least_squares(pb: lm.Problem, x0, *, cfg: LMConfig, log) -> Solution:
    """Levenberg-Marquardt (``tuning.solvers.lm``) on ``pb`` from x0, one linearisation per
    iteration. Per iteration: stalled (FTOL) once ``cfg.patience`` accepted iterations in a row
    each lowered the cost by less than ``pb.threshold`` (tested before the next linearisation is
    paid for); the linearisation; converged (GTOL) when the undamped step predicts a decrease
    below the threshold; the damped step (NO_DESCENT when none lowers the cost, or by less than
    the arithmetic resolves: 1e-12 of it); ``pb.refine``; a progress line (the first iteration
    timed apart: it compiles). ITERATIONS at the cap. Ctrl-C raises KeyboardInterrupt as it
    comes (a fit is one step of its caller, which keeps or drops it whole). The history: the cost after each
    iteration, the start's first, and the seconds of each."""
    t_start, t_first = time.perf_counter(), 0.0
    st = lm.init(x0, pb.cost, mu=cfg.mu)
    hist = {"loss": [st.cost], "seconds": [0.0]}
    evals, small, stopped = 1, 0, Stopped.ITERATIONS
    for _ in range(cfg.iterations):
        if small >= cfg.patience:
            stopped = Stopped.FTOL
            break
        t_it = time.perf_counter()
        lin = pb.linearise(st.x)
        thr = 0.0 if pb.threshold is None else float(pb.threshold(st.x))
        if pb.predicted is not None and pb.predicted(lin, st.x) < thr:
            stopped = Stopped.GTOL
            break
        c = st.cost
        st, step = lm.update(st, cost=pb.cost, linearise=lambda x, lin=lin: lin, solve=pb.solve, tries=cfg.tries)
        evals += step.tries
        if not step.accepted:
            stopped = Stopped.NO_DESCENT
            break
        if pb.refine is not None:
            st = pb.refine(st, lin, step.drop)
        hist["loss"].append(st.cost)
        hist["seconds"].append(time.perf_counter() - t_it)
        small = small + 1 if hist["loss"][-2] - st.cost < thr else 0
        it1, now = len(hist["loss"]) - 1, time.perf_counter()
        if it1 == 1:
            t_first = now - t_start
            log(f"iteration 1/{cfg.iterations}, cost {st.cost:.6g}, {t_first:.2f} s (compilation included)")
        else:
            per = (now - t_start - t_first) / (it1 - 1)
            log(f"iteration {it1}/{cfg.iterations}, cost {st.cost:.6g}, {per:.2f} s/iteration, at most about "
                f"{t_first + per * (cfg.iterations - 1):.0f} s for the fit ({per * (cfg.iterations - it1):.0f} s left)")
        if step.drop / max(c, 1e-300) < 1e-12:
            stopped = Stopped.NO_DESCENT
            break
    return Solution(theta=st.x, best_theta=st.x, best_loss=st.cost, history=hist, iterations=len(hist["loss"]) - 1,
                    evaluations=evals, stopped=stopped, compile_s=t_first, traces=0)


def _shown(history, key, aux):
    """The last iteration's tracking errors for the progress line, None for a loss without them."""
    return history[key][-1] if key in aux else None


def _search(fun, x0, *, cfg: EsConfig, compiled, to_theta, n: int) -> Solution:
    """A gradient-free search of ``cfg.method`` from x0 (d,), generations of λ rollouts while the
    budget has room for one and the best loss is above the target. compiled: the batched loss
    (λ, d) -> (λ,) (default ``es.batched`` of ``fun``'s loss)."""
    f_batch = compiled if compiled is not None else es.batched(lambda x: fun(params.unflatten(x, n))[0])
    init, update = es.SEARCHES[cfg.method]
    st = init(x0, float(f_batch(x0[None])[0]), cfg=cfg)
    evals, t0 = 1, time.perf_counter()
    hist = {"rollouts": [evals], "best": [st.f], "seconds": [0.0]}
    while evals + cfg.lam <= cfg.budget and st.f > cfg.target:
        st = update(st, f_batch, cfg=cfg)
        evals += cfg.lam
        hist["rollouts"].append(evals)
        hist["best"].append(st.f)
        hist["seconds"].append(time.perf_counter() - t0)
    theta = to_theta(st.x)
    return Solution(theta=theta, best_theta=theta, best_loss=st.f, history=hist, iterations=len(hist["best"]) - 1,
                    evaluations=evals, stopped=Stopped.TARGET if st.f <= cfg.target else Stopped.BUDGET,
                    compile_s=float("nan"), traces=0)


__all__ = ["minimise", "SOLVERS"]
