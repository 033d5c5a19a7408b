"""Joint position measurement: encoder noise and quantisation (what the controller reads).

    q_meas = Q(q + w),   w ~ N(0, σ²) per joint and period,   Q(x) = r · round(x / r)

with σ = ``nl.encoder_noise`` and the resolution r = ``nl.encoder_res`` [rad or m] per joint
(r = 0: no quantisation). Quantisation is a staircase whose derivative is zero almost
everywhere; a gradient through it would say that the controller does not see the arm at all. It
is therefore written straight-through: the value is the staircase, the derivative is 1 (the
staircase's mean slope), so gradients and the linearisation of the loop (``hydrojax.analysis.stability``)
see the feedback path. Noise rows are drawn per period from ``fold_in(key, k)``, so a run of K
periods and the first K' < K periods of a longer run see the same noise.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from hydrojax.types import Model, PlantOptions


def noise_row(key, k, sigma):
    """(n,) [rad or m] encoder noise of period k: sigma · N(0, 1) drawn from fold_in(key, k).

    The normal numbers are drawn in the widest float type enabled (float64 under
    ``jax_enable_x64``) and rounded to sigma's type: a float32 run then sees the noise of the
    float64 run of the same key (to rounding), not another sample."""
    z = jax.random.normal(jax.random.fold_in(key, k), sigma.shape, jax.dtypes.canonicalize_dtype(jnp.float64))
    return sigma * z.astype(sigma.dtype)


def noise(key, K: int, sigma, first=0):
    """(K, n) [rad or m] encoder noise of K periods from period ``first`` on (row i =
    ``noise_row(key, first + i, sigma)``; ``first`` may be traced): a window of a task from its
    period ``first`` sees the noise the whole run saw there."""
    return jax.vmap(lambda k: noise_row(key, first + k, sigma))(jnp.arange(K))


def quantise(x, res):
    """Encoder staircase r·round(x/r) with a straight-through derivative (1); r = 0 passes x.

    x: (n,) [rad or m]; res: (n,) [rad or m] resolution, >= 0. Returns (n,)."""
    safe = jnp.where(res > 0, res, 1.0)
    stair = jnp.where(res > 0, safe * jnp.round(x / safe), x)
    return x + jax.lax.stop_gradient(stair - x)


def measure(model: Model, opts: PlantOptions, q, *, w=None):
    """(n,) [rad or m] the encoder reading of joint positions q (n,) with noise w (n,) or None."""
    y = q if w is None else q + w
    return quantise(y, model.nl.encoder_res) if opts.quantise else y
