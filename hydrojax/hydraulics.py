"""Valve-controlled actuator per joint: servo-valve flow, pressure dynamics, torque (paper eq. 1-5).

Every function is pure ``jax.numpy`` on per-actuator arrays of shape (n,) (or broadcastable
scalars), so it can be ``jit``-ed, ``vmap``-ed over perturbed ``Hydraulics`` and differentiated.
Units are SI except the valve current ``u`` [mA] (see ``hydrojax.types``).

Joint coordinates throughout: ``v`` is the JOINT speed; the motor shaft turns at N·v, so the
swept flow of eq. 3 is D·N·v (for the cylinder N = 1, D = piston area, v = piston speed).

Smoothing of the orifice law (eq. 1), chosen so that values and gradients exist everywhere:
  * sgn(x_v) → tanh(x_v / x_eps), x_eps = 1e-3 · K_v · u_max (0.1 % of the spool stroke at the
    current limit). The flow error this introduces is confined to |x_v| ≲ 3 x_eps, where it is
    below C_d w · 3 x_eps · sqrt(2 P_s / ρ), i.e. < 0.5 % of the full-stroke flow, and it
    vanishes at P_L = 0.
  * sqrt(ΔP) → ΔP / (ΔP² + p_eps²)^(1/4), ΔP = P_s − sgn(x_v) P_L, p_eps = 1e-4 · P_s. This is a
    *signed* square root: for ΔP ≫ p_eps it equals sqrt(ΔP) to a relative 1 − (p_eps/ΔP)²/4; at
    ΔP = 0 it is 0 with finite slope p_eps^(-1/2); for ΔP < 0 (load pressure above supply, e.g.
    after an integration overshoot) it is negative, i.e. the flow reverses, which physically
    pushes P_L back inside (−P_s, P_s). The unsmoothed root would be NaN there.
Both smoothing widths can be overridden per call (``x_eps``, ``p_eps``).

Null leakage (``null_leakage``): a critically lapped servo valve leaks across its lands at null
(radial clearance), so its flow-pressure coefficient there is not 0 but K_c0 = K_c − C_tm, the
valve part of the table's linearised K_c (Merritt, *Hydraulic Control Systems*, 1967, §5.4: the
null leakage coefficient of a practical critical-centre valve; the table's K_c comes from the
class's null pressure gain K_p = K_q0/K_c0). ``valve_flow`` subtracts K_c0 P_L / (1 + (x_v/x_c)²):
the leakage path closes as the metering edge opens, over the opening x_c = 2 K_c0 sqrt(ρ P_s)/C_d w
at which the orifice's own coefficient C_d w |x_v| / (2 sqrt(ρ P_s)) equals K_c0. At null the
nonlinear valve then has exactly the linearised valve's K_c − C_tm; away from null the orifice's
coefficient takes over (``valve_coefficients`` gives both).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from hydrojax.types import Array, Hydraulics

# Dimensionless smoothing widths of eq. 1 (relative to the spool stroke K_v u_max and to P_s).
X_EPS_REL = 1e-3
P_EPS_REL = 1e-4
# Width of the relief valve's smooth opening (C¹ quadratic onset), relative to P_s: 1 % = 2.1 bar.
RELIEF_W_REL = 1e-2
# Widths of the smooth signs in the directional efficiency: of P_L relative to P_s, and of the
# joint speed relative to the joint's no-load speed (5 %: J1 0.013 rad/s ... J6 0.026 rad/s). The
# speed width is wider than friction's Coulomb corner on purpose: the torque's slope in v there,
# |ln η| τ / v_w, then stays below ~1 in dt·slope/J at dt = 1 ms for every joint, so the explicit
# step is stable without an implicit correction (which would add O(dt) numerical damping of either
# sign to the lightly damped hydraulic modes).
ETA_P_REL = 1e-2
ETA_V_REL = 5e-2
_X_EPS_REL, _P_EPS_REL = X_EPS_REL, P_EPS_REL  # old private names


def _smooth_sign(x, x_eps):
    """Smooth sgn(x) = tanh(x / x_eps): C∞, odd, exact 0 at x = 0."""
    return jnp.tanh(x / x_eps)


def _signed_sqrt(dp, p_eps):
    """Smooth signed square root dp / (dp² + p_eps²)^(1/4) [sqrt(Pa)]: ≈ sign(dp) sqrt(|dp|)."""
    return dp / jnp.power(dp * dp + p_eps * p_eps, 0.25)


def _default_eps(hyd: Hydraulics, x_eps, p_eps):
    if x_eps is None:
        x_eps = X_EPS_REL * hyd.K_v * hyd.u_max
    if p_eps is None:
        p_eps = P_EPS_REL * hyd.P_s
    return x_eps, p_eps


def null_leakage(hyd: Hydraulics) -> tuple[Array, Array]:
    """(K_c0 (n,) [m³/(s Pa)], x_c (n,) [m]): the valve's null leakage coefficient K_c0 =
    max(K_c − C_tm, 0) and the opening x_c = 2 K_c0 sqrt(ρ P_s)/(C_d w) over which its leakage
    path closes (module doc). x_c is floored at 1e-12 m so that K_c0 = 0 (no null leakage)
    stays finite."""
    K_c0 = jnp.maximum(hyd.K_c - hyd.C_tm, 0.0)
    x_c = jnp.maximum(2.0 * K_c0 * jnp.sqrt(hyd.rho * hyd.P_s) / hyd.Cd_w, 1e-12)
    return K_c0, x_c


def _leak_shape(x_v, x_c):
    """g(x_v) = 1 / (1 + (x_v/x_c)²): 1 at null, → 0 as the spool opens."""
    r = x_v / x_c
    return 1.0 / (1.0 + r * r)


def valve_flow(hyd: Hydraulics, x_v: Array, P_L: Array, *, x_eps=None, p_eps=None) -> Array:
    """Load flow of the servo valve, paper eq. 1 (smoothed) less the null leakage (module doc):
    Q_L = C_d w x_v sqrt((P_s − sgn(x_v) P_L)/ρ) − K_c0 P_L / (1 + (x_v/x_c)²).

    Args:
        hyd: actuator parameters (uses P_s, rho, Cd_w; K_v, u_max for the default x_eps).
        x_v: (n,) [m] spool displacement.
        P_L: (n,) [Pa] load pressure difference.
        x_eps: () or (n,) [m] width of the smooth sign tanh(x_v/x_eps); default 1e-3·K_v·u_max.
        p_eps: () or (n,) [Pa] width of the smooth signed square root; default 1e-4·P_s.

    Returns:
        (n,) [m³/s] load flow Q_L. Finite, with finite gradients, for every finite x_v and P_L,
        including x_v = 0, P_L = 0 and |P_L| ≥ P_s (where the flow reverses; see module doc).
    """
    x_eps, p_eps = _default_eps(hyd, x_eps, p_eps)
    dP = hyd.P_s - _smooth_sign(x_v, x_eps) * P_L
    K_c0, x_c = null_leakage(hyd)
    return hyd.Cd_w * x_v * _signed_sqrt(dP, p_eps) / jnp.sqrt(hyd.rho) - K_c0 * P_L * _leak_shape(x_v, x_c)


def valve_coefficients(hyd: Hydraulics, x_v0: Array, P_L0: Array) -> tuple[Array, Array]:
    """Flow gain and flow-pressure coefficient of eq. 2 at an operating point, from the exact eq. 1
    with the null leakage K_c0 P_L g(x_v), g = 1/(1 + (x_v/x_c)²) (``null_leakage``):

        K_q = ∂Q_L/∂x_v = C_d w sqrt((P_s − sgn(x_v0) P_L0)/ρ) + 2 K_c0 P_L0 x_v0 g² / x_c²
        K_c = −∂Q_L/∂P_L = C_d w |x_v0| / (2 sqrt(ρ (P_s − sgn(x_v0) P_L0))) + K_c0 g(x_v0)

    Args:
        hyd: actuator parameters (P_s, rho, Cd_w).
        x_v0: (n,) [m] spool displacement of the operating point.
        P_L0: (n,) [Pa] load pressure of the operating point, |P_L0| < P_s.

    Returns:
        K_q: (n,) [m²/s] flow gain; at x_v0 = 0 (where eq. 1 has a kink in x_v if P_L0 ≠ 0) sgn(0)
            = 0 is used, giving the null-point gain C_d w sqrt(P_s/ρ).
        K_c: (n,) [m³/(s Pa)] valve flow-pressure coefficient, the null leakage included (K_c0 at
            null), the actuator's leakage C_tm not.
        The pressure drop P_s − sgn(x_v0) P_L0 is floored at 1e-4·P_s, so the result stays finite
        (but is no longer the exact derivative) outside the valid range |P_L0| < P_s.
    """
    dP = jnp.maximum(hyd.P_s - jnp.sign(x_v0) * P_L0, P_EPS_REL * hyd.P_s)
    K_q = hyd.Cd_w * jnp.sqrt(dP / hyd.rho)
    K_c = hyd.Cd_w * jnp.abs(x_v0) / (2.0 * jnp.sqrt(hyd.rho * dP))
    K_c0, x_c = null_leakage(hyd)
    g = _leak_shape(x_v0, x_c)
    return K_q + 2.0 * K_c0 * P_L0 * x_v0 * g * g / (x_c * x_c), K_c + K_c0 * g


def null_flow_gain(hyd: Hydraulics) -> Array:
    """Null-point flow gain K_q0 = C_d w sqrt(P_s/ρ), eq. 2 at x_v = 0, P_L = 0.

    Returns: (n,) [m²/s].
    """
    return hyd.Cd_w * jnp.sqrt(hyd.P_s / hyd.rho)


def pressure_rate(
    hyd: Hydraulics,
    x_v: Array,
    P_L: Array,
    v: Array,
    flow: str = "nonlinear",
    *,
    x_eps=None,
    p_eps=None,
) -> Array:
    """Load-pressure rate from the continuity equation, paper eq. 3 with eq. 1 (or eq. 4).

        nonlinear: Ṗ_L = 4β_e/V_t (Q_L(x_v, P_L) − D N v − C_tm P_L)      (eq. 1 in eq. 3)
        linear:    Ṗ_L = 4β_e/V_t (K_q0 x_v − D N v − K_c P_L)            (eq. 4)

    with K_q0 = C_d w sqrt(P_s/ρ) the null-point flow gain and ``hyd.K_c`` the total
    flow-pressure coefficient (valve plus leakage) of the linearised model.

    Args:
        hyd: actuator parameters.
        x_v: (n,) [m] spool displacement (x_v = K_v u without spool lag).
        P_L: (n,) [Pa] load pressure.
        v: (n,) [rad/s or m/s] JOINT speed (the motor turns at N v; swept flow D N v).
        flow: 'nonlinear' (default) or 'linear'; static Python choice.
        x_eps, p_eps: smoothing widths passed to ``valve_flow`` (nonlinear form only).

    Returns:
        (n,) [Pa/s] Ṗ_L.
    """
    gain = 4.0 * hyd.beta_e / hyd.V_t
    swept = hyd.D * hyd.N * v
    if flow == "nonlinear":
        Q_L = valve_flow(hyd, x_v, P_L, x_eps=x_eps, p_eps=p_eps)
        return gain * (Q_L - swept - hyd.C_tm * P_L)
    if flow == "linear":
        return gain * (null_flow_gain(hyd) * x_v - swept - hyd.K_c * P_L)
    raise ValueError(f"flow must be 'nonlinear' or 'linear', got {flow!r}")


def actuator_torque(hyd: Hydraulics, P_L: Array, v: Array | None = None) -> Array:
    """Actuator torque at the joint, paper eq. 5: τ = η N D P_L, or with the direction of power flow.

    With ``v`` (joint speed) the efficiency depends on who drives whom: τ = η^σ N D P_L with
    σ = tanh(v/v_w)·tanh(P_L/p_w) ∈ (−1, 1), v_w = 5 % of the joint's no-load speed, p_w = 1 % of
    P_s (``ETA_V_REL``, ``ETA_P_REL``). σ → +1 when the actuator drives its load (P_L v > 0: the
    losses reduce the torque, eq. 5), σ → −1 when the load drives the actuator backwards (P_L v < 0:
    the torque needed to pump the oil is N D P_L / η). Either way the mechanical power
    η^σ N D P_L v is at most the hydraulic power N D P_L v taken from the oil, and at least it when
    returned to it: no energy is created (with constant η, a load driving the motor would get
    back 1/η of what it put in).

    Args:
        hyd: actuator parameters (eta, N, D; P_s, Cd_w, K_v, u_max for the directional form).
        P_L: (n,) [Pa] load pressure.
        v: optional (n,) [rad/s or m/s] joint speed (directional efficiency).

    Returns:
        (n,) [N m] joint torque (revolute) or [N] piston force (prismatic: N = 1, D = area).
    """
    if v is None:
        return hyd.eta * hyd.N * hyd.D * P_L
    sigma = jnp.tanh(v / (ETA_V_REL * no_load_speed(hyd))) * jnp.tanh(P_L / (ETA_P_REL * hyd.P_s))
    return jnp.power(hyd.eta, sigma) * hyd.N * hyd.D * P_L


def relief_flow(hyd: Hydraulics, P_L: Array) -> tuple[Array, Array]:
    """Cross-port relief valve flow from the high- to the low-pressure line, and its slope.

        Q_r = K_relief · s(|P_L| − P_relief) · sgn(P_L),
        s(x) = 0 (x ≤ 0),  x²/(2w) (0 < x < w),  x − w/2 (x ≥ w),   w = 0.01 P_s

    exactly zero below the cracking pressure (so it leaves every state below it untouched) and
    C¹ at the opening. It enters the continuity equation (eq. 3) as a flow out of the load side.

    Args:
        hyd: actuator parameters (P_relief, K_relief, P_s).
        P_L: (n,) [Pa] load pressure.

    Returns:
        Q_r: (n,) [m³/s] relief flow (sign of P_L); dQ_r: (n,) [m³/(s Pa)] ∂Q_r/∂P_L ≥ 0.
    """
    w = RELIEF_W_REL * hyd.P_s
    x = jnp.abs(P_L) - hyd.P_relief
    xc = jnp.clip(x, 0.0, w)
    s = jnp.where(x >= w, x - 0.5 * w, xc * xc / (2.0 * w))
    return hyd.K_relief * s * jnp.sign(P_L), hyd.K_relief * xc / w


def spool_rate(hyd: Hydraulics, x_v: Array, x_cmd: Array) -> Array:
    """First-order spool lag: ẋ_v = (x_cmd − x_v) / tau_v.

    Args:
        hyd: actuator parameters (tau_v).
        x_v: (n,) [m] spool displacement.
        x_cmd: (n,) [m] commanded displacement K_v u.

    Returns:
        (n,) [m/s] ẋ_v.
    """
    return (x_cmd - x_v) / hyd.tau_v


def saturate_current(hyd: Hydraulics, u: Array) -> Array:
    """Servo-amplifier current limit: hard clip of u to [−u_max, u_max].

    Args:
        hyd: actuator parameters (u_max).
        u: (n,) [mA] requested valve current.

    Returns:
        (n,) [mA] applied current (gradient 0 where saturated).
    """
    return jnp.clip(u, -hyd.u_max, hyd.u_max)


def holding_state(hyd: Hydraulics, tau: Array, *, flow: str = "nonlinear", directional_eta: bool = False,
                  x_eps=None, p_eps=None) -> tuple[Array, Array]:
    """Equilibrium at rest (v = 0) producing joint torque ``tau``: inverse of eq. 5, then flow = leakage.

        P_L = tau / (η N D)        (eq. 5; at rest the directional efficiency is η^0 = 1: tau / (N D))
        nonlinear: Q_L(x_v, P_L) = C_tm P_L                    (eq. 1 = eq. 3 at rest)
                   ⇒ x_v ≈ K_c P_L sqrt(ρ) / (C_d w sqrt(P_s − |P_L|))   (the null leakage's full K_c)
        linear:    K_q0 x_v = K_c P_L                           (eq. 4 at rest)

    The nonlinear closed form (exact for the unsmoothed eq. 1 with the null leakage at its null
    value) is polished by six Newton steps on the smoothed ``valve_flow`` (same x_eps, p_eps), so that the nonlinear
    ``pressure_rate`` is 0 at (x_v, P_L, v = 0) to rounding: the smooth sign tanh(x_v/x_eps)
    matters here because the leakage-balancing opening is below x_eps for |P_L| ≲ 2 % of P_s with
    typical leakage. The correction is below 1e-3 of x_v; without it a rollout would start with a
    pressure drift. The relief valve is closed at rest (|P_L| < P_relief for any holdable torque).

    Args:
        hyd: actuator parameters.
        tau: (n,) [N m or N] joint torque to hold, |tau| < η N D P_s (a larger torque cannot be
            held; the result is then finite but meaningless).
        flow: 'nonlinear' or 'linear', as ``pressure_rate``; directional_eta: as
            ``PlantOptions.directional_eta`` (static).
        x_eps, p_eps: smoothing widths of ``valve_flow`` (defaults as there).

    Returns:
        P_L: (n,) [Pa] load pressure.
        x_v: (n,) [m] spool displacement (divide by K_v for the current in mA).
    """
    x_eps, p_eps = _default_eps(hyd, x_eps, p_eps)
    eta = 1.0 if directional_eta else hyd.eta
    P_L = tau / (eta * hyd.N * hyd.D)
    if flow == "linear":
        return P_L, hyd.K_c * P_L / null_flow_gain(hyd)
    leak = hyd.C_tm * P_L
    root = jnp.sqrt(jnp.maximum(hyd.P_s - jnp.abs(P_L), p_eps))
    x_v = jnp.maximum(hyd.K_c, hyd.C_tm) * P_L * jnp.sqrt(hyd.rho) / (hyd.Cd_w * root)
    return P_L, spool_for_flow(hyd, leak, P_L, x0=x_v, iterations=6, x_eps=x_eps, p_eps=p_eps)


def spool_for_flow(hyd: Hydraulics, Q: Array, P_L: Array, *, x0: Array, iterations: int, x_eps=None,
                   p_eps=None) -> Array:
    """(n,) [m] spool opening whose smoothed ``valve_flow`` at P_L (n,) [Pa] is Q (n,) [m³/s]:
    ``iterations`` Newton steps from x0 (elementwise, so a jvp with ones is the diagonal), the
    slope floored at 0.1 C_d w sqrt(p_eps/ρ) to keep out-of-range input finite; a loop, one copy
    of the step in the compiled program. x_eps, p_eps: as ``valve_flow``."""
    x_eps, p_eps = _default_eps(hyd, x_eps, p_eps)
    floor = 0.1 * hyd.Cd_w * jnp.sqrt(p_eps / hyd.rho)
    flow = lambda x: valve_flow(hyd, x, P_L, x_eps=x_eps, p_eps=p_eps)  # noqa: E731

    def newton(_, x):
        F, dF = jax.jvp(flow, (x,), (jnp.ones_like(x),))
        return x - (F - Q) / jnp.maximum(dF, floor)

    return jax.lax.fori_loop(0, iterations, newton, x0)


def no_load_speed(hyd: Hydraulics) -> Array:
    """(n,) [rad/s or m/s] joint speed at full valve opening and no load: C_d w K_v u_max sqrt(P_s/ρ) / (D N)."""
    return null_flow_gain(hyd) * hyd.K_v * hyd.u_max / (hyd.D * hyd.N)


def natural_frequency(hyd: Hydraulics, J: Array, include_eta: bool = True) -> Array:
    """Undamped hydraulic natural frequency ω_h = sqrt(4 β_e (D N)² η / (V_t J)).

    Linearising J v̇ = η N D P_L (eq. 5, 6) and Ṗ_L = 4β_e/V_t (… − D N v) (eq. 3) at rest, with
    the damping terms (B_m, C_tm, K_c) dropped, gives ω_h² = (4β_e/V_t)(D N)(η N D)/J. η enters
    because hydrojax applies the efficiency to the torque only (eq. 5), not to the swept flow; with
    ``include_eta=False`` this is MODEL.md's η-free form sqrt(4 β_e (D N)² / (V_t J)) (η = 1).

    Args:
        hyd: actuator parameters (beta_e, D, N, eta, V_t).
        J: (n,) [kg m² or kg] total joint-side inertia seen by the actuator, including the
            reflected rotor inertia N² J_m (e.g. the diagonal of M(q) with armature).
        include_eta: static; include the mechanical efficiency η (default True).

    Returns:
        (n,) [rad/s] ω_h.
    """
    DN = hyd.D * hyd.N
    eta = hyd.eta if include_eta else 1.0
    return jnp.sqrt(4.0 * hyd.beta_e * DN * DN * eta / (hyd.V_t * J))
