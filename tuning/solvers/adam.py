"""Adam as an optax-style pair: ``init(x, f, g) -> State``, ``update(state, evaluate, cfg=...) ->
(State, Step)``.

The step is optax's clip_by_global_norm → Adam on the θ pytree (``unflatten`` of the flat point),
the earlier default of the tuner; a trial whose loss is not finite or whose rollout diverged is
REJECTED and the step retried at half the learning rate (the scale stays halved for the
iterations after).
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from tuning.solvers.solution import Step, Trial


def make_optimiser(cfg, lr: float | None = None) -> optax.GradientTransformation:
    """clip_by_global_norm(cfg.clip) → Adam(lr, default cfg.lr)."""
    return optax.chain(optax.clip_by_global_norm(cfg.clip), optax.adam(cfg.lr if lr is None else lr))


class State(NamedTuple):
    x: np.ndarray  # (d,) the last accepted point (flat θ)
    f: float  # loss at x
    g: np.ndarray  # (d,) gradient at x
    opt_state: object  # optax's state of ``make_optimiser`` over the θ pytree
    lr_scale: float  # step scale, halved by every rejected trial


def _identity(x):
    return x


def init(x, f, g, *, cfg, unflatten: Callable = _identity) -> State:
    """The state at x (d,) with loss f and gradient g (d,); unflatten: x → the θ pytree Adam's
    state is kept over (its global-norm clip and moments as the tuner has always had them)."""
    x = np.asarray(x, dtype=float)
    return State(x=x, f=float(f), g=np.asarray(g, dtype=float),
                 opt_state=make_optimiser(cfg).init(unflatten(x)), lr_scale=1.0)


def update(state: State, evaluate: Callable[[np.ndarray], Trial], *, cfg, unflatten: Callable = _identity,
           log=None):
    """One Adam step from ``state``; a non-finite or diverged trial is rejected and retried at half
    the step, at most ``cfg.max_trials`` trials. Returns (state, Step); the state is unchanged
    when every trial was rejected."""
    from tuning import params

    tx = make_optimiser(cfg)
    x, lr_scale = state.x, state.lr_scale
    trials = rejected = 0
    for _ in range(cfg.max_trials):
        upd, new_opt = tx.update(unflatten(state.g), state.opt_state, unflatten(x))
        x_t = x + np.asarray(params.flatten(upd), dtype=float) * lr_scale
        t = evaluate(x_t)
        trials += 1
        if t.ok:
            return State(x_t, t.f, t.g, new_opt, lr_scale), Step(True, t.aux, trials, rejected)
        rejected += 1
        lr_scale *= 0.5
    return state, Step(False, None, trials, rejected)


def state_arrays(state: State) -> tuple[dict, dict]:
    """(arrays, info) for a checkpoint: optax's leaves opt0.. and {'pairs': 0, 'lr_scale'}."""
    return ({f"opt{i}": np.asarray(l) for i, l in enumerate(jax.tree.leaves(state.opt_state))},
            {"pairs": 0, "lr_scale": state.lr_scale})


def from_arrays(arrays: dict, info: dict, *, cfg, unflatten: Callable = _identity) -> State:
    """The state a checkpoint holds: x, g and optax's leaves in ``arrays``, the loss and 'lr_scale' in
    ``info`` (optax's tree and dtypes from a fresh state)."""
    x = arrays["x"]
    leaves, treedef = jax.tree.flatten(make_optimiser(cfg).init(unflatten(np.asarray(x, dtype=float))))
    opt_state = jax.tree.unflatten(treedef, [jnp.asarray(arrays[f"opt{i}"], dtype=jnp.asarray(l).dtype)
                                             for i, l in enumerate(leaves)])
    return State(x=x, f=info["loss"], g=arrays["g"], opt_state=opt_state, lr_scale=info["lr_scale"])


__all__ = ["State", "init", "update", "make_optimiser", "state_arrays", "from_arrays"]
