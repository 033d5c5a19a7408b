"""The paper's main nonlinearities in smooth, differentiable forms: valve dead zone, valve
hysteresis (a Prandtl–Ishlinskii superposition of play operators, with the data sheets' hysteresis
and threshold as its two numbers) and joint Coulomb + Stribeck friction (MODEL.md, eq. 6; the
sticking friction model's impulse step is ``hydrojax.stiction``).

All functions are pure ``jax.numpy`` on (n,) arrays (or broadcastable scalars). The corners of the
dead zone are rounded with a softplus of width ``smooth``:
    relu(x) ≈ s·softplus(x/s) = s·log(1 + exp(x/s)),  error ≤ s·log 2 (at x = 0), C∞.
The play's corners are rounded with a quadratic over ±h instead (C¹, exactly relu for |x| ≥ h):
a softplus is never exactly zero, and a play applied once per period integrates that remainder.
With r = 0.15 mA and s = 0.05 mA, a softplus play followed an input held inside its
band half-way in 5 periods (5 ms): a short lag, not a hysteresis.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from hydrojax.types import Array, Nonlinearities


def _soft_relu(x, smooth):
    """s·softplus(x/s): smooth max(x, 0), at most s·log 2 above it (at x = 0)."""
    return smooth * jax.nn.softplus(x / smooth)


def dead_zone(u: Array, width: Array, smooth: Array) -> Array:
    """Smooth valve dead band: y = s·sp((u − w)/s) − s·sp((−u − w)/s), sp = softplus.

    Ideal map: y = u − w·sgn(u) for |u| > w, y = 0 for |u| ≤ w.

    Args:
        u: (n,) [mA] valve current (any unit; width and smooth in the same unit).
        width: (n,) [mA] half-width w ≥ 0 of the dead band.
        smooth: (n,) [mA] corner smoothing s > 0.

    Returns:
        (n,) [mA] output current. Odd in u. Deviation from the ideal map: at most s·log 2
        (at the corners |u| = w), s·exp(−(|u| − w)/s) outside, s·exp(−(w − |u|)/s) inside.
        For w = 0 the map is the identity exactly (sp(x) − sp(−x) = x), up to rounding.
    """
    return _soft_relu(u - width, smooth) - _soft_relu(-u - width, smooth)


def _corner_relu(x, h):
    """max(x, 0) with its corner rounded by a quadratic over |x| < h: (x + h)²/(4h) there, C¹,
    exactly 0 for x ≤ −h and exactly x for x ≥ h (at most h/4 above relu, at x = 0)."""
    xc = jnp.clip(x, -h, h)  # the quadratic only where it is used: no 0/0 in its gradient
    return jnp.where(x >= h, x, jnp.square(xc + h) / (4.0 * h))


def play_corner(half_width: Array, smooth: Array) -> Array:
    """(n,) [mA] the play's corner half-width h = min(s, r/2) (floored at 1e-9·s): at most half
    the band, so the output holds exactly while |u − y_prev| ≤ r − h, for every r > 0."""
    return jnp.maximum(jnp.minimum(smooth, 0.5 * half_width), 1e-9 * smooth)


def play(u: Array, y_prev: Array, half_width: Array, smooth: Array) -> Array:
    """Discrete play (backlash) hysteresis operator, applied once per control period.

        y = y_prev + relu(u − r − y_prev) − relu(y_prev − u − r)

    with relu's corner rounded by a quadratic over ±h, h = ``play_corner(r, s)`` = min(s, r/2)
    (``_corner_relu``). Inside the band, more than h from its edges, the output holds exactly,
    as a real play does; for r = 0 the operator is the identity exactly (the two corners cancel).

    Args:
        u: (n,) [mA] input current at this period.
        y_prev: (n,) [mA] operator output of the previous period (its state; start at u(0)).
        half_width: (n,) [mA] half-width r ≥ 0 of the play band (loop width 2r).
        smooth: (n,) [mA] corner smoothing s > 0.

    Returns:
        (n,) [mA] new output y, to be fed back as ``y_prev`` next period.
        Smoothing residual: on a branch driven at a constant increment du per call the output lags
        the input by exactly r when |du| ≥ h, and by r − (√h − √|du|)² < r when |du| < h.
    """
    h = play_corner(half_width, smooth)
    x = u - y_prev
    return y_prev + _corner_relu(x - half_width, h) - _corner_relu(-x - half_width, h)


def hysteresis_radii(width: Array, threshold: Array, plays: int) -> Array:
    """(plays, n) [mA] half-widths r_i of the Prandtl–Ishlinskii operator's plays, from a valve's
    data-sheet hysteresis H = ``width`` (n,) [mA] and threshold T = ``threshold`` (n,) [mA].

    Data sheets (Moog, *Electrohydraulic valves: a technical look*, terminology) define
    hysteresis as the difference of the input currents that give the same output on the rising
    and the falling branch when the valve is cycled slowly over ± rated current (the full loop
    width), and threshold as the current change that reverses the output. With equal weights
    1/P and radii spaced evenly from T/2 to H − T/2, the operator has exactly these two numbers:
    after a reversal nothing moves until the input has changed by 2 r_0 = T (threshold), and a
    full-scale cycle's branches lie 2·mean(r_i) = H apart (hysteresis). A small cycle, of
    amplitude a, sees only the plays with r_i < a: its loop is narrower than H (the torque
    motor's minor loops), which a single play of half-width H/2 cannot give. A threshold above
    the hysteresis is taken as the hysteresis (T ≤ H always: the loop is at least as wide as the
    threshold); T = H is a single play of half-width H/2.
    """
    H = jnp.maximum(width, 0.0)
    T = jnp.clip(threshold, 0.0, H)
    frac = jnp.linspace(0.0, 1.0, plays, dtype=H.dtype)[:, None] if plays > 1 else jnp.full((1, 1), 0.5, H.dtype)
    return 0.5 * T + frac * (H - T)


def hysteresis(u: Array, memory: Array, radii: Array, smooth: Array) -> Array:
    """Prandtl–Ishlinskii hysteresis: the mean of P plays (``play``) of half-widths ``radii``.

    u: (n,) [mA] input current at this period. memory: (P, n) [mA] each play's previous output.
    radii: (P, n) [mA] from ``hysteresis_radii``. smooth: (n,) [mA] corner smoothing.
    Returns (y (n,) [mA] output, memory (P, n) [mA] updated).
    """
    memory = play(u[None], memory, radii, smooth[None])
    return jnp.mean(memory, axis=0), memory


def stribeck_level(nl: Nonlinearities, v: Array) -> Array:
    """(n,) [N m or N] the Stribeck friction level F_c + (F_s − F_c) exp(−(v/v_s)²): F_s at rest,
    → F_c for |v| ≫ v_s. v: (n,) [rad/s or m/s] joint velocity."""
    return nl.F_c + (nl.F_s - nl.F_c) * jnp.exp(-jnp.square(v / nl.v_s))


def friction(nl: Nonlinearities, v: Array) -> Array:
    """Smooth joint Coulomb + Stribeck friction (``friction_model = 'smooth'``):
    F(v) = (F_c + (F_s − F_c) exp(−(v/v_s)²)) tanh(v/v_eps).

    Sign convention: F has the sign of v; it OPPOSES motion, i.e. it is subtracted from the
    actuator torque in eq. 6: M q̈ + h = τ_m − B_m v − F(v).

    Args:
        nl: nonlinearity parameters (F_c, F_s, v_s, v_eps).
        v: (n,) [rad/s or m/s] joint velocity.

    Returns:
        (n,) [N m or N] friction torque/force, F(0) = 0 (a joint at rest feels none, so it creeps
        under any load: at |F| < F_s it slides at about v_eps·atanh(|F|/F_s)), |F| → F_c for
        |v| ≫ v_s.
    """
    return stribeck_level(nl, v) * jnp.tanh(v / nl.v_eps)


def sliding_friction(nl: Nonlinearities, v: Array) -> Array:
    """(n,) [N m or N] the sticking model's friction while sliding (``friction_model = 'stick'``):
    the Stribeck level times sgn(v), 0 at v = 0. At rest that model's friction is set-valued (any
    force up to F_s, whatever holds the joint still); the integrator resolves it (``stiction``).
    v: (n,) [rad/s or m/s] joint velocity."""
    return stribeck_level(nl, v) * jnp.sign(v)


def dead_zone_inverse(y: Array, width: Array, smooth: Array, *, iterations: int = 40) -> Array:
    """The current u whose smooth dead-zone output is y: u = dead_zone⁻¹(y) (Newton, elementwise).

    The smooth dead zone is odd and strictly increasing (slope in (0, 1]), so the inverse exists
    for every y. Start from the ideal inverse y + w·sgn(y) and take ``iterations`` safeguarded
    Newton steps (the slope inside the band is tiny, so steps are limited to one band width).

    Args: y (n,) [mA] output to reach; width, smooth (n,) [mA] as ``dead_zone``.
    Returns: (n,) [mA] u with dead_zone(u, width, smooth) = y to rounding (|y| ≳ 1e-6 smooth).
    """
    f = lambda x: dead_zone(x, width, smooth)  # noqa: E731

    def newton(_, u):
        val, slope = jax.jvp(f, (u,), (jnp.ones_like(u),))
        step = (val - y) / jnp.maximum(slope, 1e-12)
        return u - jnp.clip(step, -(width + smooth), width + smooth)

    # a loop, not 40 unrolled copies of the step in every program that starts a rollout at rest
    return jax.lax.fori_loop(0, iterations, newton, y + width * jnp.sign(y))

