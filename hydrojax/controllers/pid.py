"""PID control in the paper's two forms, as pure ``(init, update)`` pairs.

(a) Velocity (incremental) form, paper eq. 8:

    u(k) = u(k−1) + L K_d [ (e(k−1) − 2e(k−2) + e(k−3)) / L²
                           + (K_p/K_d)(e(k−1) − e(k−2)) / L
                           + (K_i/K_d) e(k−1) ]                       (eq. 8)

    With eq. 9 (K_d = m̄/L, K_p = 2ζω_n K_d, K_i = ω_n² K_d) this is eq. 7 (TDC) term by term.
    Saturation and anti-windup as in TDC: clip to ±u_max and store the clipped current.

(b) Position form, the continuous PID of eq. 10, u = K_p e + K_i ∫e dt + K_d ė, discretised on the
    same delayed samples with a rectangular (backward Euler) integral and a backward-difference
    derivative:

    u(k) = K_p e(k−1) + K_i L Σ_{j≤k−1} e(j) + K_d (e(k−1) − e(k−2)) / L

    (the sum starting from a constant set at ``init``, see below). Differencing two consecutive
    unsaturated outputs:

    u(k) − u(k−1) = K_p (e(k−1) − e(k−2)) + K_i L e(k−1)
                    + K_d (e(k−1) − 2e(k−2) + e(k−3)) / L
                  = L K_d [ (e(k−1) − 2e(k−2) + e(k−3)) / L² + (K_p/K_d)(e(k−1) − e(k−2)) / L
                           + (K_i/K_d) e(k−1) ],

    which is eq. 8: (b) differenced equals (a) as long as no clipping occurs (and (a) starts from
    the same u(k−1), which the clean start below guarantees).

    Memory: ``state.integ`` [rad s] holds I(k−1) = L Σ_{j≤k−2} e(j) + c, the integral used by the
    previous output; a step adds L e(k−1). Clean start: ``init`` chooses c so that the position law
    evaluated on the initial memory (e(k−1) = e(k−2) = e0) reproduces the current already applied,
    K_p e0 + K_i I = u0, i.e. I = (u0 − K_p e0)/K_i. The first update then returns
    u0 + K_i L e0 = u0 + m̄ ω_n² e0, exactly as the velocity form (no derivative or proportional kick).

    Anti-windup by conditional integration (clamping): when the unsaturated output is clipped and
    the integral increment K_i L e(k−1) would push it further past the limit, the integral is held
    (not updated); otherwise it integrates. The output is the clipped unsaturated law.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from hydrojax.controllers.gains import PIDGains
from hydrojax.controllers.tdc import ControllerState, _add, _shift
from hydrojax.controllers.tdc import init as _clean_init

Array = jax.Array


def init(e0, u0) -> ControllerState:
    """Clean start of the velocity-form PID (identical to the TDC one).

    Args:
        e0: (n,) [rad] error at start.
        u0: (n,) or () [mA] current already applied.
    Returns:
        ControllerState with u_prev = u0, e1 = e2 = e3 = e0, integ = 0 (unused).
    """
    return _clean_init(e0, u0)


def update(pid: PIDGains, L, state: ControllerState, e_k, u_max, u_ff=None) -> tuple[Array, ControllerState]:
    """One velocity-form PID step (eq. 8) with saturation and velocity-form anti-windup.

    Args:
        pid: PID gains Kp [mA/rad], Ki [mA/(rad s)], Kd [mA/(rad/s)], each (n,).
        L: () [s] sampling time (may be traced).
        state: memory holding u(k−1), e(k−1), e(k−2), e(k−3).
        e_k: (n,) [rad] newest measured error; used from the next step on (one-sample delay).
        u_max: (n,) or () [mA] current limit.
    Returns:
        u_k: (n,) [mA] saturated current u(k).
        new_state: memory shifted by one step, storing the clipped u_k as u_prev.
    """
    e1, e2, e3 = state.e1, state.e2, state.e3
    du = (L * pid.Kd) * (
        (e1 - 2.0 * e2 + e3) / L**2
        + (pid.Kp / pid.Kd) * (e1 - e2) / L
        + (pid.Ki / pid.Kd) * e1
    )
    u_k = jnp.clip(_add(state.u_prev + du, u_ff), -u_max, u_max)  # u_ff: feed-forward, as in tdc.update
    return u_k, _shift(state, _add(u_k, u_ff, -1.0), jnp.asarray(e_k, dtype=e1.dtype), state.integ)


def position_init(pid: PIDGains, L, e0, u0) -> ControllerState:
    """Clean start of the position-form PID: error history e0 and an integral reproducing u0.

    Args:
        pid: PID gains, each (n,), with Ki > 0.
        L: () [s] sampling time (unused; kept for the uniform signature).
        e0: (n,) [rad] error at start.
        u0: (n,) or () [mA] current already applied.
    Returns:
        ControllerState with u_prev = u0, e1 = e2 = e3 = e0 and integ = (u0 − Kp e0)/Ki [rad s],
        so that Kp e0 + Ki integ = u0.
    """
    del L
    s = _clean_init(e0, u0)
    return s._replace(integ=(s.u_prev - pid.Kp * s.e1) / pid.Ki)


def position_update(
    pid: PIDGains, L, state: ControllerState, e_k, u_max, u_ff=None
) -> tuple[Array, ControllerState]:
    """One position-form PID step (eq. 10 discretised) with conditional-integration anti-windup.

    Args:
        pid: PID gains Kp [mA/rad], Ki [mA/(rad s)], Kd [mA/(rad/s)], each (n,).
        L: () [s] sampling time (may be traced).
        state: memory holding e(k−1), e(k−2) and the integral I(k−1) [rad s].
        e_k: (n,) [rad] newest measured error; used from the next step on (one-sample delay).
        u_max: (n,) or () [mA] current limit.
    Returns:
        u_k: (n,) [mA] saturated current u(k) = clip(Kp e(k−1) + Ki I(k) + Kd (e(k−1) − e(k−2))/L).
        new_state: memory shifted by one step; integ = I(k) = I(k−1) + L e(k−1), or I(k−1) where
            clipped and integrating would push further past the limit.
    """
    e1, e2 = state.e1, state.e2
    integ_new = state.integ + L * e1  # rectangular (backward Euler) integral
    u_unsat = pid.Kp * e1 + pid.Ki * integ_new + pid.Kd * (e1 - e2) / L
    u_unsat = _add(u_unsat, u_ff)  # the feed-forward [mA], as in tdc.update
    u_k = jnp.clip(u_unsat, -u_max, u_max)
    excess = u_unsat - u_k  # nonzero only where clipped
    hold = (excess != 0) & (jnp.sign(pid.Ki * e1) == jnp.sign(excess))
    integ = jnp.where(hold, state.integ, integ_new)
    return u_k, _shift(state, _add(u_k, u_ff, -1.0), jnp.asarray(e_k, dtype=e1.dtype), integ)
