"""Gradient-based gain tuning: one optimisation loop over the unconstrained gain parameters θ.

Two step rules, chosen by ``OptConfig.method`` (compared side by side by ``python -m experiments.studies.compare_optimisers``):

``lbfgs`` (default): limited-memory BFGS (Nocedal & Wright, Numerical Optimization, alg. 7.4, the
    two-loop recursion, initial scaling sᵀy/yᵀy) with a backtracking line search on the Armijo
    condition f(θ + αd) ≤ f(θ) + c₁ α ∇fᵀd. A trial point is REJECTED when its loss is not finite
    or its rollout diverged (the divergence guard of ``hydrojax.rollout``), exactly as when it
    does not decrease enough: the step shrinks (by quadratic interpolation, ``backtrack``; ×1/4
    after a rejected trial) and the loop goes on from the last good point, so it never steps into
    instability. Without curvature pairs the first trial moves θ by ``FIRST_STEP``. Steps are
    capped at ``max_step`` in θ (a trust region of ×2.5 per gain at the default bound factor),
    the curvature pair is kept only when sᵀy > 0, and
    when no step along the L-BFGS direction is accepted the memory is reset to steepest descent
    once before the run stops.
``adam``: clip_by_global_norm → Adam (optax), the earlier default, with the same rejection of
    non-finite or diverged trials (the step is then retried at half the learning rate).

Stopping (the run says which test stopped it): ``ftol`` — the loss fell by less than ftol
(relative) over the last ``patience`` iterations; ``gtol`` — the gradient's ∞-norm in θ is below
gtol; ``no descent`` — no trial step decreased the loss (converged to the resolution of the loss);
``iterations`` — the cap (not converged). θ near a bound has a vanishing gradient (the sigmoid),
so the gradient in θ is the projected gradient of the box problem.

Value and gradient come from one jit-compiled function (reverse mode by default, ``mode="fwd"``
for forward mode over the 3n parameters), traced once: a second trace raises (no silent
retracing). Checkpoints hold θ, the loss and gradient there, the optimiser memory, the iteration,
the history and the best point; they are written atomically (temporary file, then
``os.replace``) after every iteration, and ``resume=True`` continues from one, giving bit for bit
the result of an uninterrupted run (same compiled function, same inputs, same order); a checkpoint
that cannot be resumed from (unreadable, truncated, another run's) raises ``CheckpointError``.
Ctrl-C under ``tuning.interrupt.watching()`` drops the evaluation in flight and stops with
stopped = 'interrupted' and the checkpoint of the last finished iteration; outside it (library
use) the checkpoint is written and the KeyboardInterrupt re-raised.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from pathlib import Path
from typing import Callable, Literal, NamedTuple, get_args

import jax
import jax.numpy as jnp
import numpy as np
import optax

from hydrojax.controllers import Gains
from tuning import grad, interrupt, params


class CheckpointError(ValueError):
    """A checkpoint that cannot be resumed from: unreadable, truncated, or written by another run."""


Method = Literal["lbfgs", "adam"]
Mode = Literal["rev", "fwd"]
METHODS = get_args(Method)
MODES = get_args(Mode)


@dataclasses.dataclass(frozen=True)
class OptConfig:
    """method: 'lbfgs' | 'adam'; iterations: cap on accepted iterations; ftol, patience: relative
    loss decrease over the last ``patience`` iterations below which the run has converged; gtol:
    gradient ∞-norm in θ that counts as converged; max_step: largest |Δθ| of one step (∞-norm);
    memory: L-BFGS pairs kept; c1: Armijo constant; max_trials: line-search trials per iteration;
    lr, clip: Adam step and global-norm clip; checkpoint_every: iterations between checkpoints;
    mode: 'rev' | 'fwd' gradient."""

    method: Method = "lbfgs"
    iterations: int = 30
    ftol: float = 2e-3
    gtol: float = 1e-4
    patience: int = 3
    max_step: float = 1.0
    memory: int = 8
    c1: float = 1e-4
    max_trials: int = 8
    lr: float = 0.03
    clip: float = 1.0
    checkpoint_every: int = 1
    mode: Mode = "rev"

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        for name in ("iterations",):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 0):
                raise ValueError(f"{name} must be >= 0 (an integer), got {getattr(self, name)!r}")
        for name in ("patience", "memory", "max_trials", "checkpoint_every"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 1):
                raise ValueError(f"{name} must be an integer >= 1, got {getattr(self, name)!r}")
        for name in ("ftol", "gtol"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        for name in ("max_step", "lr", "clip"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if not 0 < self.c1 < 0.5:
            raise ValueError(f"c1 must be in (0, 0.5), got {self.c1!r}")


class Result(NamedTuple):
    theta: Gains  # final θ (n,) each (the last accepted point)
    best_theta: Gains  # θ of the lowest loss seen (= theta for L-BFGS, which only accepts decreases)
    best_loss: float
    history: dict  # per accepted iteration (0 = start): loss, rms_mm (3,), max_mm (3,), diverged, grad_norm, step, trials, rejected, seconds, theta (3n,)
    iterations: int  # accepted iterations (the start point is iteration 0)
    evaluations: int  # value+grad evaluations, rejected trials included
    stopped: str  # 'ftol' | 'gtol' | 'no descent' | 'iterations' | 'interrupted' | 'time budget'
    compile_s: float  # [s] first call (trace + compile + run) of value+grad
    traces: int  # times value+grad was traced (1)


def value_and_grad(loss_fn: Callable, mode: str = "rev"):
    """jit-compiled θ → ((loss, aux), grad) of ``loss_fn(θ) -> (loss, aux)``; non-finite gradient
    entries are zeroed (the divergence guard's last line). Returns (fn, traces) where
    ``traces()`` counts how often it was traced. The one implementation is ``tuning.grad``."""
    return grad.value_and_grad(loss_fn, mode)


def make_optimiser(cfg: OptConfig, lr: float | None = None) -> optax.GradientTransformation:
    """clip_by_global_norm → Adam (the ``adam`` method's step; also used by ``tuning.robust``)."""
    return optax.chain(optax.clip_by_global_norm(cfg.clip), optax.adam(cfg.lr if lr is None else lr))


def lbfgs_direction(g, S, Y):
    """Two-loop recursion: d = −H g for the L-BFGS inverse Hessian of the pairs (S, Y) (oldest
    first, numpy (m, d)), H₀ = (sᵀy/yᵀy) I of the newest pair (I without pairs)."""
    q = np.array(g, dtype=float)
    alphas = []
    for s, y in zip(reversed(S), reversed(Y)):
        rho = 1.0 / float(y @ s)
        a = rho * float(s @ q)
        q -= a * y
        alphas.append((rho, a))
    if S:
        q *= float(S[-1] @ Y[-1]) / float(Y[-1] @ Y[-1])
    for (s, y), (rho, a) in zip(zip(S, Y), reversed(alphas)):
        b = rho * float(y @ q)
        q += (a - b) * s
    return -q


class LoopState(NamedTuple):
    """What the loop carries from one iteration to the next, and what a checkpoint holds."""

    x: np.ndarray  # (3n,) θ flattened (``tuning.params.flatten``): the last accepted point
    f: float  # loss at x
    g: np.ndarray  # (3n,) gradient at x (non-finite entries zeroed)
    S: list  # L-BFGS steps s = Δx of the kept curvature pairs, oldest first, each (3n,)
    Y: list  # their gradient changes y = Δg
    opt_state: object  # Adam's optax state (carried by L-BFGS too: one checkpoint format)
    iteration: int  # accepted iterations so far (the start point is iteration 0)
    lr_scale: float  # Adam: step scale, halved by every rejected trial
    history: dict  # per accepted iteration, see ``Result.history``


# --- checkpoints -----------------------------------------------------------------------------

def _save(path, arrays: dict, state: dict):
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = dict(arrays)
    arrays["state.json"] = np.frombuffer(json.dumps(state).encode(), dtype=np.uint8)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _load(path):
    with np.load(path) as z:
        arrays = {k: np.asarray(z[k]) for k in z.files if k != "state.json"}
        state = json.loads(bytes(z["state.json"]).decode())
    return arrays, state


def save_checkpoint(path, st: LoopState, method: str, meta: dict | None = None) -> None:
    """Write ``st`` atomically to the .npz ``path`` (θ, gradient, curvature pairs and optimiser
    state as arrays; loss, iteration, history, method and ``meta`` as JSON)."""
    arrays = {"x": np.asarray(st.x), "g": np.asarray(st.g)}
    arrays.update({f"S{i}": s for i, s in enumerate(st.S)})
    arrays.update({f"Y{i}": y for i, y in enumerate(st.Y)})
    arrays.update({f"opt{i}": np.asarray(l) for i, l in enumerate(jax.tree.leaves(st.opt_state))})
    _save(path, arrays, {"loss": st.f, "iteration": st.iteration, "history": st.history, "pairs": len(st.S),
                         "meta": meta or {}, "method": method, "lr_scale": st.lr_scale})


def load_checkpoint(path, opt_state0, n_theta: int, method: str, meta: dict | None = None) -> LoopState:
    """The ``LoopState`` saved at ``path``; ``opt_state0`` (a fresh optimiser state) gives the
    tree and dtypes of the optimiser state. ``CheckpointError`` when the file is unreadable or
    truncated, was written with another ``meta`` or method, or holds θ of another size."""
    try:
        arrays, st = _load(path)
        st["loss"], st["iteration"], st["history"], st["pairs"], st["lr_scale"]  # noqa: B018 (all present)
    except Exception as err:  # noqa: BLE001 - truncated zip, missing arrays, bad JSON
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(err).__name__}: "
                              f"{' '.join(str(err).split())[:200]})") from None
    if meta is not None and st.get("meta") != meta:
        raise CheckpointError(f"{path}: written by a different run (config or start gains differ); "
                              "delete it or run without --resume")
    if st.get("method") != method:
        raise CheckpointError(f"{path}: written by the {st.get('method')!r} method, not {method!r}")
    if np.asarray(arrays.get("x")).shape != (n_theta,):
        raise CheckpointError(f"{path}: its gains have {np.asarray(arrays.get('x')).size} numbers, "
                              f"this run's {n_theta}")
    m = int(st["pairs"])
    leaves, treedef = jax.tree.flatten(opt_state0)
    opt_state = jax.tree.unflatten(treedef, [jnp.asarray(arrays[f"opt{i}"], dtype=jnp.asarray(l).dtype)
                                             for i, l in enumerate(leaves)])
    return LoopState(x=arrays["x"], f=st["loss"], g=arrays["g"], S=[arrays[f"S{i}"] for i in range(m)],
                     Y=[arrays[f"Y{i}"] for i in range(m)], opt_state=opt_state, iteration=st["iteration"],
                     lr_scale=st["lr_scale"], history=st["history"])


# --- progress --------------------------------------------------------------------------------

def progress_line(it, total, loss, rms, mx, dt, width=20, extra=""):
    done = int(width * it / max(total, 1))
    bar = "#" * done + "." * (width - done)
    r = "/".join(f"{x:.4f}" for x in rms)
    m = "/".join(f"{x:.4f}" for x in mx)
    return f"[{bar}] {it:4d}/{total} loss {loss:.6g}  rms x/y/z {r} mm  max {m} mm  {dt:.2f} s{extra}"


# --- the loop --------------------------------------------------------------------------------

HISTORY = ("loss", "rms_mm", "max_mm", "diverged", "grad_norm", "step", "trials", "rejected", "seconds", "theta")


def optimise(loss_fn: Callable, theta0: Gains, cfg: OptConfig = OptConfig(), checkpoint=None, resume=False,
             log=None, meta=None, stop_after=None, compiled=None, time_budget=None, stepped=False,
             record=()) -> Result:
    """Minimise ``loss_fn(θ) -> (loss, aux)`` (aux with rms_mm, max_mm, diverged) from θ0.

    checkpoint: path of the .npz checkpoint (None: none written); resume: continue from it if it
    exists; log: callable taking a progress line (default: print to stderr; False: silent);
    meta: JSON-able dict stored in the checkpoint (and compared on resume: a mismatch raises
    ValueError naming the file); stop_after: stop (as if interrupted) after this many
    iterations in total — for tests. compiled: an existing ``value_and_grad(loss_fn, cfg.mode)``
    pair to reuse (its compilation is then shared between runs; the trace guard still holds).
    time_budget: [s] stop (stopped = 'time budget') once the iterations took this long.
    stepped: ``loss_fn(θ, step)``, step the iteration as an int32 (0 for the start point, k for
    every trial of iteration k; one trace for all), for a loss that changes each iteration, e.g.
    plants resampled from ``fold_in(key, step)``; needs method 'adam' (L-BFGS's curvature pairs
    and line search assume one function). record: names of scalar aux entries kept per iteration
    in the history too.
    """
    if stepped and cfg.method != "adam":
        raise ValueError(f"a loss that changes every iteration (stepped) needs method 'adam', not {cfg.method!r}")
    log = (lambda s: print(s, file=sys.stderr, flush=True)) if log is None else (log or (lambda s: None))
    vg, traces = compiled if compiled is not None else value_and_grad(loss_fn, cfg.mode)
    n = np.asarray(theta0.m_bar).shape[0]
    dtype = np.asarray(theta0.m_bar).dtype
    to_theta = lambda x: params.unflatten(jnp.asarray(x, dtype=dtype), n)  # noqa: E731
    timing = {"compile_s": float("nan"), "evals": 0}

    def evaluate(x, step):
        t0 = time.perf_counter()
        (loss, aux), g = vg(to_theta(x), np.int32(step)) if stepped else vg(to_theta(x))
        loss = float(loss)
        dt = time.perf_counter() - t0
        if np.isnan(timing["compile_s"]):
            timing["compile_s"] = dt
        timing["evals"] += 1
        if traces() > 1:
            raise RuntimeError(f"value+grad was traced {traces()} times: something retraces per evaluation")
        ok = np.isfinite(loss) and not bool(aux["diverged"])
        return loss, np.asarray(params.flatten(g), dtype=float), aux, ok, dt

    tx = make_optimiser(cfg)
    x0 = np.asarray(params.flatten(theta0), dtype=float)
    if resume and checkpoint is not None and Path(checkpoint).exists():
        st = load_checkpoint(checkpoint, tx.init(theta0), x0.size, cfg.method, meta)
        log(f"resumed from {checkpoint} at iteration {st.iteration} (loss {st.f:.6g})")
    else:
        try:
            with interrupt.abortable():
                f, g, aux, ok, dt = evaluate(x0, 0)
        except KeyboardInterrupt:
            log("interrupted before the first iteration finished; nothing to resume from")
            raise
        if not ok:
            raise ValueError(f"the start gains give a non-finite or diverged loss ({f:.4g}); "
                             "start from gains that are stable on this task")
        history = {k: [] for k in HISTORY + tuple(record)}
        _record(history, f, aux, g, 0.0, 1, 0, dt, x0, record)
        st = LoopState(x=x0, f=f, g=g, S=[], Y=[], opt_state=tx.init(to_theta(x0)), iteration=0, lr_scale=1.0,
                       history=history)
        log(progress_line(0, cfg.iterations, f, history["rms_mm"][-1], history["max_mm"][-1], dt, extra=" (start)"))

    def save(st):
        if checkpoint is not None:
            save_checkpoint(checkpoint, st, cfg.method, meta)

    stopped = _converged(st.history, st.g, cfg)
    while stopped is None:
        if st.iteration >= cfg.iterations:
            stopped = "iterations"
            break
        if (stop_after is not None and st.iteration >= stop_after) or interrupt.requested():
            stopped = "interrupted"
            break
        if time_budget is not None and sum(st.history["seconds"][1:]) >= time_budget:
            stopped = "time budget"
            break
        t_it = time.perf_counter()
        trial = lambda x: evaluate(x, st.iteration + 1)  # noqa: E731
        try:  # Ctrl-C drops the iteration in flight; the state is the last finished one
            with interrupt.abortable():
                if cfg.method == "lbfgs":
                    S, Y = list(st.S), list(st.Y)
                    step = _lbfgs_step(trial, st.x, st.f, st.g, S, Y, cfg, log)
                    st = st._replace(S=S, Y=Y)  # a memory reset inside the line search sticks
                else:
                    step = _adam_step(trial, tx, st.opt_state, st.x, st.g, to_theta, st.lr_scale, cfg.max_trials)
        except KeyboardInterrupt:
            stopped = "interrupted"
            save(st)
            log(f"interrupted during iteration {st.iteration + 1}; checkpoint of iteration {st.iteration} "
                f"written to {checkpoint}")
            if not interrupt.active():
                raise
            break
        if step is None:
            stopped = "no descent"
            break
        x_new, f_new, g_new, aux, trials, rejected, extra = step
        S, Y, opt_state, lr_scale = list(st.S), list(st.Y), st.opt_state, st.lr_scale
        if cfg.method == "lbfgs":
            s_, y_ = x_new - st.x, g_new - st.g
            if float(s_ @ y_) > 1e-12 * float(np.linalg.norm(s_) * np.linalg.norm(y_)):
                S, Y = (S + [s_])[-cfg.memory:], (Y + [y_])[-cfg.memory:]
        else:
            opt_state, lr_scale = extra
        step_norm = float(np.max(np.abs(x_new - st.x)))
        _record(st.history, f_new, aux, g_new, step_norm, trials, rejected, time.perf_counter() - t_it, x_new, record)
        st = LoopState(x=x_new, f=f_new, g=g_new, S=S, Y=Y, opt_state=opt_state, iteration=st.iteration + 1,
                       lr_scale=lr_scale, history=st.history)
        h = st.history
        log(progress_line(st.iteration, cfg.iterations, st.f, h["rms_mm"][-1], h["max_mm"][-1], h["seconds"][-1],
                          extra=f"/it, {trials} eval" + (f", {rejected} rejected" if rejected else "")))
        stopped = _converged(h, st.g, cfg)
        if st.iteration % cfg.checkpoint_every == 0 or stopped is not None:
            save(st)
    save(st)
    best = int(np.argmin(st.history["loss"]))
    best_x = np.asarray(st.history["theta"][best], dtype=float)
    return Result(theta=to_theta(st.x), best_theta=to_theta(best_x), best_loss=float(min(st.history["loss"])),
                  history=st.history, iterations=st.iteration, evaluations=timing["evals"], stopped=stopped,
                  compile_s=timing["compile_s"], traces=traces())


def _record(history, f, aux, g, step, trials, rejected, dt, x, record=()):
    history["loss"].append(float(f))
    history["rms_mm"].append(np.asarray(aux["rms_mm"]).tolist())
    history["max_mm"].append(np.asarray(aux["max_mm"]).tolist())
    history["diverged"].append(bool(aux["diverged"]))
    history["grad_norm"].append(float(np.max(np.abs(g))))
    history["step"].append(float(step))
    history["trials"].append(int(trials))
    history["rejected"].append(int(rejected))
    history["seconds"].append(float(dt))
    history["theta"].append(np.asarray(x).tolist())
    for name in record:
        history.setdefault(name, []).append(np.asarray(aux[name]).item())


def _converged(history, g, cfg: OptConfig):
    """The stopping test after an iteration: 'gtol', 'ftol' or None."""
    if float(np.max(np.abs(g))) <= cfg.gtol:
        return "gtol"
    losses = history["loss"]
    if len(losses) > cfg.patience:
        old, new = losses[-1 - cfg.patience], losses[-1]
        if old - new <= cfg.ftol * abs(new):
            return "ftol"
    return None


def backtrack(alpha, f, slope, f_t):
    """Next trial step after a trial at ``alpha`` that was finite but failed the Armijo test:
    the minimiser of the quadratic through f(0) = f, f'(0) = slope and f(alpha) = f_t
    (Nocedal & Wright, eq. 3.57), kept in [alpha/10, alpha/2]. On a loss whose curvature along d
    is far above what the step assumed (the valley is narrow) this reaches the valley floor in a
    few trials, where halving needs one trial per factor 2."""
    curv = f_t - f - slope * alpha
    a = -slope * alpha * alpha / (2.0 * curv) if curv > 0 else 0.5 * alpha
    return float(np.clip(a, 0.1 * alpha, 0.5 * alpha))


FIRST_STEP = 0.1  # |Δθ|∞ of the first trial without curvature pairs (steepest descent): ×1.1 on a gain


def _lbfgs_step(evaluate, x, f, g, S, Y, cfg: OptConfig, log):
    """Backtracking Armijo line search (``backtrack``: quadratic interpolation) along the L-BFGS
    direction, then along steepest descent after a failure; returns
    (x, f, g, aux, trials, rejected, None) or None when nothing decreases."""
    trials = rejected = 0
    for memory in (True, False):
        d = lbfgs_direction(g, S, Y) if memory and S else -g
        if float(d @ g) >= 0:  # not a descent direction (numerics): fall back
            d = -g
        big = float(np.max(np.abs(d)))
        if big == 0:
            break
        if memory and S:  # the quasi-Newton step, capped by the trust region
            alpha = min(1.0, cfg.max_step / big)
        else:  # no curvature known: a small first step (the interpolation also finds smaller ones)
            alpha = min(FIRST_STEP, cfg.max_step) / big
        slope = float(d @ g)
        for _ in range(cfg.max_trials):
            x_t = x + alpha * d
            f_t, g_t, aux, ok, _ = evaluate(x_t)
            trials += 1
            if ok and f_t <= f + cfg.c1 * alpha * slope:
                return x_t, f_t, g_t, aux, trials, rejected, None
            if not ok:
                rejected += 1
                alpha *= 0.25
            else:
                alpha = backtrack(alpha, f, slope, f_t)
        if memory and S:
            log(f"line search found no decrease along the L-BFGS direction ({trials} trials): memory reset")
            S.clear()
            Y.clear()
        else:
            break
    return None


def _adam_step(evaluate, tx, opt_state, x, g, to_theta, lr_scale, max_trials):
    """One Adam step; a non-finite or diverged trial is rejected and retried at half the step."""
    trials = rejected = 0
    for _ in range(max_trials):
        upd, new_state = tx.update(to_theta(g), opt_state, to_theta(x))
        dx = np.asarray(params.flatten(upd), dtype=float) * lr_scale
        x_t = x + dx
        f_t, g_t, aux, ok, _ = evaluate(x_t)
        trials += 1
        if ok:
            return x_t, f_t, g_t, aux, trials, rejected, (new_state, lr_scale)
        rejected += 1
        lr_scale *= 0.5
    return None


__all__ = ["OptConfig", "Result", "LoopState", "CheckpointError", "optimise", "save_checkpoint", "load_checkpoint", "value_and_grad", "make_optimiser", "lbfgs_direction",
           "progress_line", "METHODS", "MODES"]
