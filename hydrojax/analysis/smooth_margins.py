"""Smooth loop margins for tuning losses: functions of the gains, differentiable by ``jax.grad``.

``disk_margin_smooth``, ``loop_disk_margins_smooth``, ``phase_margins_smooth``,
``gain_margins_smooth``: the margins of ``hydrojax.analysis.margins`` with a soft-min over the
frequency grid, the crossovers and the operating points; a crossover's frequency is refined by
Newton's method and its derivative taken implicitly (the last Newton step carries the gradient),
so the phase margin's gradient includes the moving crossover.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from hydrojax.analysis.response import disk_peaks, frequency_response, input_loops
from hydrojax.analysis.margins import MAX_CROSSOVERS, Crossovers, crossovers, gain_margin_db, phase_margin_deg
from hydrojax.rollout import RolloutConfig

_BIG = 1e6  # stands in for an absent crossover inside a soft-min (its weight exp(−BIG/τ) is zero)


def _softmin(x, valid, temperature, axis):
    """−τ log Σ exp(−x/τ) over the valid entries along ``axis`` (a lower bound of their min, by at
    most τ log N); +inf (no gradient) where none is valid."""
    xs = jnp.where(valid, x, _BIG)
    val = -temperature * jax.nn.logsumexp(-xs / temperature, axis=axis)
    return jnp.where(jnp.any(valid, axis=axis), val, jnp.inf)


def _smax(x, temperature, axis=None):
    return temperature * jax.nn.logsumexp(x / temperature, axis=axis)


def disk_margin_smooth(model, gains, cfg: RolloutConfig, *, ops, f_hz, temperature: float = 1e-3):
    """() smooth MIMO disk margin: 1 / smax over the grid f_hz (F,) [Hz] and the P points of the μ
    bound of S − I/2 (smax: log-sum-exp at ``temperature``, ≥ the max by at most
    temperature·log(P F)), so it lies below the grid's disk margin. Differentiable in the gains
    (distinct largest singular values)."""
    loops = input_loops(model, gains, cfg, ops)
    mu = jax.lax.map(lambda lp: disk_peaks(frequency_response(lp, f_hz, cfg.L))[0], loops)  # (P, F)
    return 1.0 / _smax(mu.ravel(), temperature)


def loop_disk_margins_smooth(model, gains, cfg: RolloutConfig, *, ops, f_hz, temperature: float = 1e-3):
    """(n,) smooth loop-at-a-time disk margins α_j = 1 / smax over (P, F) of |S_jj − 1/2|."""
    loops = input_loops(model, gains, cfg, ops)
    mjj = jax.lax.map(lambda lp: disk_peaks(frequency_response(lp, f_hz, cfg.L))[1], loops)  # (P, F, n)
    return 1.0 / _smax(mjj.reshape(-1, mjj.shape[-1]), temperature, axis=0)


def _smooth_crossovers(model, gains, cfg, ops, f_hz, max_crossovers):
    loops = input_loops(model, gains, cfg, ops)
    return jax.lax.map(lambda lp: crossovers(lp, jnp.asarray(f_hz), cfg.L, max_crossovers=max_crossovers), loops)


def _pm_smooth(X: Crossovers, temperature):
    pm = jnp.abs(phase_margin_deg(X.gain_L))  # (P, n, K)
    return _softmin(jnp.moveaxis(pm, 1, 0).reshape(pm.shape[1], -1),
                    jnp.moveaxis(X.gain_valid, 1, 0).reshape(pm.shape[1], -1), temperature, axis=1)


def _gm_smooth(X: Crossovers, temperature):
    safe = jnp.where(X.phase_valid, X.phase_L, -0.5)  # (P, n, K + 1)
    gm = jnp.moveaxis(gain_margin_db(safe), 1, 0).reshape(X.phase_L.shape[1], -1)
    v = jnp.moveaxis(X.phase_valid, 1, 0).reshape(gm.shape)
    up = _softmin(gm, v & (gm > 0), temperature, axis=1)
    down = -_softmin(-gm, v & (gm < 0), temperature, axis=1)
    return up, down


def phase_margins_smooth(model, gains, cfg: RolloutConfig, ops, f_hz, temperature: float = 1.0,
                         max_crossovers: int = MAX_CROSSOVERS):
    """(n,) [deg] smooth phase margins: per joint the soft-min (``temperature`` [deg]) of |PM| over
    the gain crossovers of the P points (at most ``max_crossovers`` per point); +inf for a loop
    without a crossover. Each crossover's frequency moves with the gains (implicit derivative),
    so the gradient is the phase margin's total derivative while the set of crossovers stays the
    same (a crossover that appears or disappears changes the soft-min by a step)."""
    return _pm_smooth(_smooth_crossovers(model, gains, cfg, ops, f_hz, max_crossovers), temperature)


def gain_margins_smooth(model, gains, cfg: RolloutConfig, *, ops, f_hz, temperature: float = 0.1,
                        max_crossovers: int = MAX_CROSSOVERS):
    """((n,), (n,)) [dB] smooth gain margins per joint over the P points' phase crossovers: the
    soft-min (``temperature`` [dB]) of the positive ones (the gain may grow by that much; +inf
    when there is none) and the soft-max of the negative ones (the gain-reduction margin; −inf
    when none)."""
    return _gm_smooth(_smooth_crossovers(model, gains, cfg, ops, f_hz, max_crossovers), temperature)


def phase_and_gain_margins_smooth(model, gains, cfg: RolloutConfig, *, ops, f_hz, pm_temperature: float = 1.0,
                                  gm_temperature: float = 0.1, max_crossovers: int = MAX_CROSSOVERS):
    """(pm (n,) [deg], (gm_up (n,), gm_down (n,)) [dB]): ``phase_margins_smooth`` and
    ``gain_margins_smooth`` from one computation of the loops' crossovers."""
    X = _smooth_crossovers(model, gains, cfg, ops, f_hz, max_crossovers)
    return _pm_smooth(X, pm_temperature), _gm_smooth(X, gm_temperature)
