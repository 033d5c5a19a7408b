"""Levenberg-Marquardt as an optax-style pair: ``init(x, cost) -> State``,
``update(state, cost=..., linearise=..., solve=...) -> (State, LMStep)``, for a cost
½ r(x)ᵀr(x) (+ any prior term the caller adds to ``cost``).

The problem comes as callbacks, so that a structured Jacobian never has to be dense:

- ``cost(x) -> float``: the cost at x (a pytree, e.g. an array (p,) or identify's (θ, D));
- ``linearise(x) -> lin``: whatever the step needs at x (a dense Jacobian and residual, or
  identify's per-window Gauss-Newton blocks ``tuning.identify.Blocks``);
- ``solve(lin, mu, x) -> dx``: the damped Gauss-Newton step (same tree as x) for damping mu,
  e.g. (JᵀJ + mu·diag(JᵀJ)) dx = −Jᵀr (``dense`` builds this pair from a residual function;
  identify's ``lm_step`` is the block version, its start corrections eliminated by a Schur
  complement).

The damping follows identify's loop: a step is accepted when the cost is finite and decreases;
otherwise mu ×10 and the step is solved again, at most ``tries`` times (``linearise`` once per
update); after an accepted step mu ÷10 (down to ``mu_min``). Stopping is the caller's (the
update reports the decrease).
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


class State(NamedTuple):
    x: object  # the point (a pytree of arrays)
    cost: float  # cost(x)
    mu: float  # the damping the next update starts from


class Problem(NamedTuple):
    """A least-squares problem for ``tuning.solvers.minimise`` with an ``LMConfig``: ``cost``,
    ``linearise`` and ``solve`` as the module doc says; ``threshold(x) -> float``: a cost decrease
    below it is negligible at x (default 0: none is); ``predicted(lin, x) -> float``: the decrease
    the undamped step predicts (the fit has converged, GTOL, when it is below the threshold;
    default: never tested); ``refine(state, lin, drop) -> state``: more steps after an accepted one
    that lowered the cost by ``drop`` (e.g. chord steps), default none."""

    cost: Callable
    linearise: Callable
    solve: Callable
    threshold: Callable | None = None
    predicted: Callable | None = None
    refine: Callable | None = None


class LMStep(NamedTuple):
    accepted: bool  # a damped step decreased the cost
    tries: int  # steps solved (and costs evaluated)
    drop: float  # cost decrease (0 when not accepted)


def init(x, cost: Callable, *, mu: float = 1e-3) -> State:
    """The state at x with its cost; mu: the first damping (0: a pure Gauss-Newton first try)."""
    return State(x=x, cost=float(cost(x)), mu=float(mu))


def update(state: State, *, cost: Callable, linearise: Callable, solve: Callable, tries: int = 12,
           factor: float = 10.0, mu_min: float = 1e-9):
    """One Levenberg-Marquardt iteration from ``state`` (see the module doc). Returns
    (state, LMStep); without an accepted step the state keeps its point, its mu raised."""
    lin = linearise(state.x)
    mu = state.mu
    for k in range(1, tries + 1):
        dx = solve(lin, mu, state.x)
        x2 = jax.tree.map(lambda a, b: a + jnp.asarray(b, jnp.asarray(a).dtype), state.x, dx)
        c2 = float(cost(x2))
        if np.isfinite(c2) and c2 < state.cost:
            return State(x2, c2, max(mu / factor, mu_min)), LMStep(True, k, state.cost - c2)
        mu *= factor
    return state._replace(mu=mu), LMStep(False, tries, 0.0)


def dense(residual: Callable):
    """(cost, linearise, solve) of the least squares ½ |r(x)|² for a residual x (p,) -> r (m,):
    J (m, p) by forward mode, the step (JᵀJ + mu·diag(JᵀJ)) dx = −Jᵀr by least squares."""
    r_jit = jax.jit(residual)
    jac = jax.jit(jax.jacfwd(residual))

    def cost(x):
        r = np.asarray(r_jit(x))
        return 0.5 * float(r @ r)

    def linearise(x):
        return np.asarray(jac(x)), np.asarray(r_jit(x))

    def solve(lin, mu, x):
        J, r = lin
        A = J.T @ J
        A = A + mu * np.diag(np.diag(A))
        return -np.linalg.lstsq(A, J.T @ r, rcond=1e-13)[0]

    return cost, linearise, solve


__all__ = ["State", "Problem", "LMStep", "init", "update", "dense"]
