"""Limited-memory BFGS as an optax-style pair: ``init(x, f, g) -> State``,
``update(state, evaluate, cfg=...) -> (State, Step)``.

The direction is the two-loop recursion (Nocedal & Wright, Numerical Optimization, alg. 7.4,
initial scaling sᵀy/yᵀy); the step length comes from a backtracking line search on the Armijo
condition f(x + αd) ≤ f(x) + c₁ α ∇fᵀd. A trial point is REJECTED when its loss is not finite or
its rollout diverged (the divergence guard of ``hydrojax.rollout``), exactly as when it does not
decrease enough: the step shrinks (by quadratic interpolation, ``backtrack``; ×1/4 after a
rejected trial) and the search goes on from the last good point, so it never steps into
instability. Without curvature pairs the first trial moves x by ``FIRST_STEP``. Steps are capped
at ``max_step`` (∞-norm; a trust region of ×2.5 per gain at the default bound factor), the
curvature pair is kept only when sᵀy > 0, and when no step along the L-BFGS direction is accepted
the memory is reset to steepest descent once before the update reports no descent.

Why this hand L-BFGS and not ``optax.lbfgs`` (zoom line search), measured on the default
nominal tune objective with the same start and evaluation budget (the notes keep the numbers):
optax's reached no lower loss, so it does not converge better; and it cannot do what the tuner
relies on:
- no rejection: it never sees the rollout's diverged flag, and where the divergence guard's
  large finite loss lies beyond a stability edge it ended ON a diverged point (a toy with the
  minimum past the edge);
- its line search calls the loss inside its own jitted update: a second compilation of the
  loss and gradient next to the tuner's value+grad (and a third one after the first update, whose
  state changes dtype), which cannot be the threaded per-part programs of the
  robust objective (``tuning.grad.value_and_grad_parts``) nor share the trace guard;
- the checkpoint/resume and Ctrl-C contract of ``minimise`` works per evaluation here, inside
  one compiled while-loop there.
It is also identify's L-BFGS (``tuning.ident_fit.lbfgs_fit``, without a step cap), where it
reached costs as low as optax's (measured in the identification notes).
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import numpy as np

from tuning.solvers.solution import Step, Trial

FIRST_STEP = 0.1  # |Δx|∞ of the first trial without curvature pairs (steepest descent): ×1.1 on a gain


class State(NamedTuple):
    """The point and the memory (x, g and each pair: (d,) float64 numpy)."""

    x: np.ndarray  # (d,) the last accepted point
    f: float  # loss at x
    g: np.ndarray  # (d,) gradient at x
    S: tuple = ()  # steps s = Δx of the kept curvature pairs, oldest first
    Y: tuple = ()  # their gradient changes y = Δg


def init(x, f, g, *, cfg=None, unflatten=None) -> State:
    """The state at the start point x (d,) with loss f and gradient g (d,): no curvature pairs."""
    return State(x=np.asarray(x, dtype=float), f=float(f), g=np.asarray(g, dtype=float))


def direction(g, S, Y):
    """Two-loop recursion: d = −H g for the L-BFGS inverse Hessian of the pairs (S, Y) (oldest
    first, each (d,)), H₀ = (sᵀy/yᵀy) I of the newest pair (I without pairs)."""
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


def backtrack(alpha, f, slope, f_t):
    """Next trial step after a trial at ``alpha`` that was finite but failed the Armijo test:
    the minimiser of the quadratic through f(0) = f, f'(0) = slope and f(alpha) = f_t
    (Nocedal & Wright, eq. 3.57), kept in [alpha/10, alpha/2]. On a loss whose curvature along d
    is far above what the step assumed (the valley is narrow) this reaches the valley floor in a
    few trials, where halving needs one trial per factor 2."""
    curv = f_t - f - slope * alpha
    a = -slope * alpha * alpha / (2.0 * curv) if curv > 0 else 0.5 * alpha
    return float(np.clip(a, 0.1 * alpha, 0.5 * alpha))


def update(state: State, evaluate: Callable[[np.ndarray], Trial], *, cfg, unflatten=None, log=None):
    """One iteration from ``state``: the line search along the L-BFGS direction, then (memory
    reset) along steepest descent. ``evaluate(x) -> Trial`` of a trial point; cfg: the
    ``OptConfig`` (max_step, c1, max_trials, memory); log: callable taking a line (the reset).
    Returns (state, Step). Without an accepted trial the state keeps its point and, when the
    L-BFGS direction failed, has its memory reset."""
    log = log or (lambda s: None)
    x, f, g = state.x, state.f, state.g
    S, Y = list(state.S), list(state.Y)
    trials = rejected = 0
    for memory in (True, False):
        d = direction(g, S, Y) if memory and S else -g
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
            t = evaluate(x_t)
            trials += 1
            if t.ok and t.f <= f + cfg.c1 * alpha * slope:
                s_, y_ = x_t - x, t.g - g
                if float(s_ @ y_) > 1e-12 * float(np.linalg.norm(s_) * np.linalg.norm(y_)):
                    S, Y = (S + [s_])[-cfg.memory:], (Y + [y_])[-cfg.memory:]
                return State(x_t, t.f, t.g, tuple(S), tuple(Y)), Step(True, t.aux, trials, rejected)
            if not t.ok:
                rejected += 1
                alpha *= 0.25
            else:
                alpha = backtrack(alpha, f, slope, t.f)
        if memory and S:
            log(f"line search found no decrease along the L-BFGS direction ({trials} trials): memory reset")
            S.clear()
            Y.clear()
        else:
            break
    return state._replace(S=tuple(S), Y=tuple(Y)), Step(False, None, trials, rejected)


def state_arrays(state: State) -> tuple[dict, dict]:
    """(arrays, info) of the memory for a checkpoint: S0.., Y0.. and {'pairs', 'lr_scale'}."""
    arrays = {f"S{i}": s for i, s in enumerate(state.S)}
    arrays.update({f"Y{i}": y for i, y in enumerate(state.Y)})
    return arrays, {"pairs": len(state.S), "lr_scale": 1.0}


def from_arrays(arrays: dict, info: dict, *, cfg=None, unflatten=None) -> State:
    """The state a checkpoint holds: x, g and the pairs in ``arrays``, the loss and 'pairs' in ``info``."""
    m = int(info["pairs"])
    return State(x=arrays["x"], f=info["loss"], g=arrays["g"], S=tuple(arrays[f"S{i}"] for i in range(m)), Y=tuple(arrays[f"Y{i}"] for i in range(m)))


__all__ = ["State", "init", "update", "direction", "backtrack", "FIRST_STEP", "state_arrays", "from_arrays"]
