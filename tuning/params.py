"""Gain parameterisation: unconstrained θ ↔ TDC gains (m̄, ζ, ω_n) inside an open box.

Each gain g of each joint lives in (lo, hi), 0 < lo < hi, and is reached from an unconstrained
real θ through a sigmoid in log space,

    g = exp(log lo + (log hi − log lo) · sigmoid(θ)),     θ = logit((log g − log lo)/(log hi − log lo)),

so an optimiser steps θ freely while g stays positive and bounded, and equal steps in θ near the
middle of the box are equal *relative* changes of the gain (the gains span decades: m̄ ~ 1e-3,
ω_n ~ 10). θ is a ``Gains``-shaped pytree of (n,) arrays, the pytree optax sees; its ``ff`` (the
feed-forward coefficients, ``hydrojax.controllers.feedforward``) is None for the paper's controller
and otherwise tuned in its own box like the others (k_ff > 0, a model scale > 0).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from hydrojax.controllers import Gains, GainsFF


def fields(gains) -> tuple:
    """The names of the fields of ``gains``: m_bar, zeta, omega_n (``Gains``), and ff (``GainsFF``)."""
    return type(gains)._fields


def _map(fn, *gs):
    """The gains (of the first one's type) of fn(field of each of gs) for every field."""
    return type(gs[0])(**{k: fn(*(getattr(g, k) for g in gs)) for k in fields(gs[0])})


class GainBounds(NamedTuple):
    """Box of the gains: lo, hi are ``Gains`` of (n,) arrays with 0 < lo < hi (same units as Gains)."""

    lo: Gains  # (n,) each: lower bounds m̄ [mA/(rad/s²)], ζ [-], ω_n [rad/s]
    hi: Gains  # (n,) each: upper bounds, same units


def check_bounds(bounds: GainBounds) -> GainBounds:
    """Host-side validation; returns ``bounds`` unchanged.

    Raises:
        ValueError naming the gain and joint (1-based) when a bound is not finite, not > 0, when
        lo >= hi, or when shapes differ.
    """
    if not isinstance(bounds, GainBounds):
        raise ValueError(f"bounds must be a GainBounds(lo, hi), got {type(bounds).__name__}")
    shape = None
    if fields(bounds.lo) != fields(bounds.hi):
        raise ValueError(f"bounds: lo has {fields(bounds.lo)}, hi {fields(bounds.hi)}")
    for name in fields(bounds.lo):
        lo = np.asarray(getattr(bounds.lo, name), dtype=float)
        hi = np.asarray(getattr(bounds.hi, name), dtype=float)
        if lo.ndim != 1 or lo.shape != hi.shape:
            raise ValueError(f"bounds of {name}: lo and hi must both have shape (n,), got {lo.shape} and {hi.shape}")
        if shape is not None and lo.shape != shape:
            raise ValueError(f"bounds of {name}: shape {lo.shape} differs from the other gains' {shape}")
        shape = lo.shape
        for side, x in (("lower", lo), ("upper", hi)):
            bad = np.flatnonzero(~(np.isfinite(x) & (x > 0)))
            if bad.size:
                j = bad[0]
                raise ValueError(
                    f"{side} bound of {name} for joint {j + 1} must be finite and > 0, got {x[j]!r}"
                    + (f" (joints {[int(b) + 1 for b in bad]} at fault)" if bad.size > 1 else "")
                )
        bad = np.flatnonzero(~(lo < hi))
        if bad.size:
            j = bad[0]
            raise ValueError(
                f"bounds of {name} for joint {j + 1}: lower bound {lo[j]!r} must be < upper bound {hi[j]!r}"
                + (f" (joints {[int(b) + 1 for b in bad]} at fault)" if bad.size > 1 else "")
            )
    return bounds


def default_bounds(gains0: Gains, factor=10.0) -> GainBounds:
    """The box [g0/factor, g0·factor] around a gain set (factor > 1, one number or a ``Gains`` of
    per-gain factors, each a scalar or (n,)). The start g0 then sits at θ = 0 (the box centre in
    log space)."""
    f = factor if isinstance(factor, (Gains, GainsFF)) else GainsFF(factor, factor, factor, factor)
    for name in fields(gains0):
        fx = np.asarray(getattr(f, name), dtype=float)
        if not np.all(np.isfinite(fx) & (fx > 1)):
            raise ValueError(f"bound factor of {name} must be finite and > 1, got {fx.tolist()}")
    lo = type(gains0)(**{k: jnp.asarray(getattr(gains0, k)) / jnp.asarray(getattr(f, k)) for k in fields(gains0)})
    hi = type(gains0)(**{k: jnp.asarray(getattr(gains0, k)) * jnp.asarray(getattr(f, k)) for k in fields(gains0)})
    return check_bounds(GainBounds(lo=lo, hi=hi))


def to_gains(theta: Gains, bounds: GainBounds) -> Gains:
    """θ (unconstrained, ``Gains`` of (n,)) → gains inside the box: strictly inside (lo, hi) for
    moderate θ, on a bound only where the sigmoid rounds to 0 or 1 (|θ| ≳ 37). Pure, jit/grad-able."""
    def one(t, lo, hi):
        a, b = jnp.log(lo), jnp.log(hi)
        # clip: exp(log hi) may round just past hi where the sigmoid saturates (|θ| ≳ 37)
        return jnp.clip(jnp.exp(a + (b - a) * jax.nn.sigmoid(t)), lo, hi)

    return _map(one, theta, bounds.lo, bounds.hi)


def from_gains(gains: Gains, bounds: GainBounds) -> Gains:
    """Inverse of ``to_gains``: gains strictly inside (lo, hi) → θ. A gain on or outside a bound
    gives ±inf or NaN (see ``inside``)."""
    def one(g, lo, hi):
        a, b = jnp.log(lo), jnp.log(hi)
        s = (jnp.log(g) - a) / (b - a)
        return jnp.log(s) - jnp.log1p(-s)  # logit

    return _map(one, gains, bounds.lo, bounds.hi)


def check_bound_tables(lo: dict | None, hi: dict | None) -> None:
    """The explicit bounds of ``make_bounds`` without the gains: every entry of ``lo`` / ``hi``
    (gain name → 1 or n values) finite and > 0, and lo < hi where both are given. ValueError whose
    message starts with the entry's name, 'lo.<gain>' or 'hi.<gain>'."""
    for side, table in (("lo", lo or {}), ("hi", hi or {})):
        for key, v in table.items():
            v = np.atleast_1d(np.asarray(v, dtype=float))
            if v.size and not np.all(np.isfinite(v) & (v > 0)):
                bad = [j + 1 for j in np.flatnonzero(~(np.isfinite(v) & (v > 0)))]
                raise ValueError(f"{side}.{key}: bounds must be finite and > 0, got {v.tolist()} (joints {bad})")
    for key in Gains._fields:
        a = np.atleast_1d(np.asarray((lo or {}).get(key, []), dtype=float))
        b = np.atleast_1d(np.asarray((hi or {}).get(key, []), dtype=float))
        if a.size and b.size:
            try:
                a, b = np.broadcast_arrays(a, b)
            except ValueError:
                raise ValueError(f"lo.{key} and hi.{key}: {a.size} and {b.size} values do not match") from None
            bad = np.flatnonzero(~(a < b))
            if bad.size:
                j = bad[0]
                raise ValueError(f"lo.{key} > hi.{key} for joint {j + 1}: {a[j]} >= {b[j]} (lower must be < upper)")


def make_bounds(gains0: Gains, factor: float = 10.0, lo: dict | None = None, hi: dict | None = None) -> GainBounds:
    """The box of a tuning run around the start gains ``gains0`` ((n,) each): per gain name the
    explicit lower / upper bounds of ``lo`` / ``hi`` (1 value for every joint or n values; empty
    or missing: the default) or else g0/factor, g0·factor (``default_bounds``). Checked
    (``check_bound_tables``, ``check_bounds``) and with g0 strictly inside (``inside``);
    ValueError, starting with 'lo.<gain>' / 'hi.<gain>' when a table entry is at fault."""
    check_bound_tables(lo, hi)
    n = np.asarray(gains0.m_bar).shape[0]
    box = {"lo": {}, "hi": {}}
    for key in fields(gains0):
        g0 = np.asarray(getattr(gains0, key), dtype=float)
        for side, table, dflt in (("lo", lo or {}, g0 / factor), ("hi", hi or {}, g0 * factor)):
            v = np.atleast_1d(np.asarray(table.get(key, []), dtype=float))
            if v.size == 0:
                v = dflt
            elif v.size == 1:
                v = np.full(n, v[0])
            elif v.shape != (n,):
                raise ValueError(f"{side}.{key}: expected 1 or {n} values, got {v.size}")
            box[side][key] = jnp.asarray(v)
    bounds = check_bounds(GainBounds(lo=type(gains0)(**box["lo"]), hi=type(gains0)(**box["hi"])))
    inside(gains0, bounds)
    return bounds


def inside(gains: Gains, bounds: GainBounds) -> None:
    """Host-side check that every gain lies strictly inside its box; ValueError naming gain and joint."""
    for name in fields(bounds.lo):
        g = np.asarray(getattr(gains, name), dtype=float)
        lo = np.asarray(getattr(bounds.lo, name), dtype=float)
        hi = np.asarray(getattr(bounds.hi, name), dtype=float)
        bad = np.flatnonzero(~((g > lo) & (g < hi)))
        if bad.size:
            j = bad[0]
            raise ValueError(f"start gain {name} of joint {j + 1} = {float(g[j])!r} is not inside its bounds "
                             f"({float(lo[j])!r}, {float(hi[j])!r})")


def flatten(theta: Gains):
    """``Gains`` of (n,) → (3n,) vector [m̄..., ζ..., ω_n...], (4n,) with the feed-forward's [..., ff...]
    (for forward mode / gradient-free search)."""
    return jnp.concatenate([jnp.ravel(x) for x in theta])


def unflatten(x, n: int) -> Gains:
    """(3n,) vector → ``Gains`` of (n,), (4n,) → ``GainsFF``; inverse of ``flatten``."""
    if x.shape[0] == 4 * n:
        return GainsFF(x[:n], x[n : 2 * n], x[2 * n : 3 * n], x[3 * n :])
    return Gains(x[:n], x[n : 2 * n], x[2 * n : 3 * n])


__all__ = ["fields", "GainBounds", "check_bounds", "check_bound_tables", "make_bounds", "default_bounds", "to_gains", "from_gains", "inside", "flatten", "unflatten"]
