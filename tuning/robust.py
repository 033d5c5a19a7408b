"""Robust gain tuning: m̄, ζ, ω_n minimising the mean or the CVaR of ``tracking_loss`` over a batch
of plants sampled from the Monte Carlo uncertainty (``tuning.montecarlo``), and the nominal
counterpart (the same loop on the nominal plant alone) for a like-for-like comparison.

The loss of one plant is ``tuning.losses.windowed_loss``: the mean tracking loss over a few short
windows of the circle (each starting at rest on the path), so one step costs a few thousand
plant-steps per plant, forward and reverse. Over the batch of B plants:

    risk = mean_b loss_b                          (risk = "mean")
    risk = mean of the ceil(α B) largest loss_b   (risk = "cvar": CVaR_α, the worst α tail)

The plants are resampled every step from ``fold_in(key, step)`` (``resample``) or drawn once. The
gains are the unconstrained θ of ``tuning.params`` (log-sigmoid box around the start), stepped by
``tuning.optimise.make_optimiser`` (global-norm clip → Adam, skipped on a non-finite gradient);
non-finite gradient entries are zeroed first. (``tuning.optimise.optimise`` takes a loss of θ
alone, traced once, so it cannot resample the plants each step; this loop can.)
"""

from __future__ import annotations

import math
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from tuning import montecarlo as mc
from tuning.losses import LossWeights, windowed_loss
from tuning.optimise import OptConfig, make_optimiser
from tuning.params import default_bounds, from_gains, to_gains


class TuneResult(NamedTuple):
    gains: object  # Gains (n,) each: final gains
    history: list  # per step: {"step", "risk", "loss_mean", "loss_max", "diverged", "s"}
    wall_s: float
    compile_s: float


def risk_measure(losses, risk: str = "mean", alpha: float = 0.25):
    """() risk of a (B,) vector of per-plant losses: their mean, or CVaR_α (mean of the worst
    ceil(α B))."""
    if risk == "mean":
        return jnp.mean(losses)
    if risk == "cvar":
        k = max(1, math.ceil(alpha * losses.shape[0]))
        return jnp.mean(jax.lax.top_k(losses, k)[0])
    raise ValueError(f"risk must be 'mean' or 'cvar', got {risk!r}")


def tune(model, gains0, wref, rcfg, *, spec=None, steps=40, batch=8, risk="mean", alpha=0.25, resample=True,
         key=None, lr=0.05, clip=1.0, bound_factor=10.0, weights=LossWeights(), skip=0, progress=None) -> TuneResult:
    """Tune gains on the nominal ``model`` (``spec`` None) or robustly over plants drawn from ``spec``.

    gains0: start ``Gains`` (n,) each (the box is [g0/f, g0·f], f = bound_factor); wref: batch of
    training windows (``tuning.losses.windows``); rcfg: loop choices (set ``segment`` for
    checkpointing); key: PRNG key of the training plants; skip: periods of each window left out of
    the loss (start-up transient). progress: optional callable(record) per step.
    """
    bounds = default_bounds(gains0, bound_factor)
    theta = from_gains(gains0, bounds)
    opt = make_optimiser(OptConfig(iterations=steps, lr=lr, clip=clip))
    state = opt.init(theta)
    robust = spec is not None and len(spec.dists) > 0
    axes = mc.batch_axes(model, spec) if robust else None

    def plant_loss(m, gains):
        return windowed_loss(m, gains, wref, rcfg, weights, skip)

    def objective(theta, models):
        gains = to_gains(theta, bounds)
        if robust:
            losses, aux = jax.vmap(plant_loss, in_axes=(axes, None))(models, gains)
        else:
            loss, aux = plant_loss(models, gains)
            losses, aux = loss[None], jax.tree.map(lambda x: x[None], aux)
        return risk_measure(losses, risk, alpha), (losses, aux["diverged"])

    @jax.jit
    def step(theta, state, models):
        (r, (losses, div)), g = jax.value_and_grad(objective, has_aux=True)(theta, models)
        g = jax.tree.map(lambda x: jnp.where(jnp.isfinite(x), x, 0.0), g)
        upd, state = opt.update(g, state, theta)
        return optax.apply_updates(theta, upd), state, r, losses, div

    key = jax.random.PRNGKey(0) if key is None else key
    draw = lambda i: mc.sample_models(model, spec, jax.random.fold_in(key, i), batch) if robust else model
    models = draw(0)
    history = []
    t_start = time.perf_counter()
    compile_s = 0.0
    for i in range(steps):
        if robust and resample and i > 0:
            models = draw(i)
        t0 = time.perf_counter()
        theta, state, r, losses, div = step(theta, state, models)
        r = float(r)
        dt = time.perf_counter() - t0
        if i == 0:
            compile_s = dt
        rec = {"step": i, "risk": r, "loss_mean": float(jnp.mean(losses)), "loss_max": float(jnp.max(losses)),
               "diverged": int(np.sum(np.asarray(div))), "s": dt}
        history.append(rec)
        if progress is not None:
            progress(rec)
    return TuneResult(gains=to_gains(theta, bounds), history=history, wall_s=time.perf_counter() - t_start,
                      compile_s=compile_s)
