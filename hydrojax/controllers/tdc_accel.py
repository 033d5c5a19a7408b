"""Time-Delay Control with a measured (differentiated, low-pass filtered) acceleration.

The classical TDC estimates the unknown dynamics from the previous input and the measured
acceleration, u(k) = u(k−1) + m̄ [ q̈_d − q̈_meas + 2ζω_n ė + ω_n² e ]. Eq. 7 of the source paper
takes the raw second difference of the error for q̈_d − q̈_meas; this law takes it through a
low-pass filter F, as one must when the acceleration is measured by numerical differentiation:

    ë_f(k−1) = F[ (e(k−1) − 2e(k−2) + e(k−3)) / L² ]                      [rad/s²]
    u(k)     = u(k−1) + m̄ [ ë_f(k−1) + 2ζω_n (e(k−1) − e(k−2)) / L + ω_n² e(k−1) ]

with e = q_d − q_meas [rad] (m for a prismatic joint), L the sampling time [s] and the same one
sample of computation delay as eq. 7 (u(k) uses e(k−1), e(k−2), e(k−3)).

Reference acceleration: F is linear, so ë_f = F[D² q_d] − F[D² q_meas]: the filtered second
difference of the measured positions (q̈_meas) subtracted from the reference acceleration q̈_d,
taken as the second difference of q_d through the same filter. The reference's acceleration
therefore arrives with the filter's lag (≈ 1/(2π f_c) s at frequencies well below f_c); on the
paper's circle it is small and slowly varying. This keeps the update's signature the same as the
other laws' (it sees only the error e_k).

Filter F: the first-order lag τ ẏ = x − y, τ = 1/(2π f_c), f_c = ``accel_filter_hz`` [Hz], with
the newest second difference held over the sampling interval that ends at its sample; sampled
exactly at the end of that interval (step-invariant discretisation):

    y(k) = a y(k−1) + (1 − a) x(k),     a = exp(−2π f_c L)

so a unit step of x from sample 1 on gives y(k) = 1 − exp(−2π f_c k L), the continuous step
response at t = kL; unit gain at DC; no sample of delay beyond eq. 7's own. f_c = inf gives a = 0:
the filter passes the difference through and the law is eq. 7 exactly. In velocity form the law
is the PID of eq. 8 with a first-order low-pass on its derivative term.

Saturation and anti-windup as in eq. 7 (``hydrojax.controllers.tdc``): clip to ±u_max and store
the clipped current as u(k−1). The filter runs on the measurement, unaffected by clipping.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from hydrojax.controllers.gains import Gains
from hydrojax.controllers.tdc import ControllerState, _add, _shift
from hydrojax.controllers.tdc import init as _clean_init

Array = jax.Array

DEFAULT_ACCEL_FILTER_HZ = 30.0  # [Hz] cut-off of the acceleration low-pass filter


def check_filter_hz(accel_filter_hz) -> float:
    """The cut-off as a float, or ValueError: must be a number > 0 (inf: no filtering)."""
    try:
        f = float(accel_filter_hz)
    except (TypeError, ValueError):
        raise ValueError(f"accel_filter_hz (cut-off [Hz]) must be a number, got {accel_filter_hz!r}") from None
    if not f > 0:  # also refuses NaN
        raise ValueError(f"accel_filter_hz (cut-off [Hz]) must be > 0, got {accel_filter_hz!r}")
    return f


def filter_pole(accel_filter_hz: float, L) -> Array:
    """a = exp(−2π f_c L) [-], the pole of the exactly discretised first-order low-pass.

    Args:
        accel_filter_hz: () [Hz] cut-off f_c (static float; inf gives a = 0, a pass-through).
        L: () [s] sampling time (may be traced).
    """
    return jnp.exp(-2.0 * math.pi * accel_filter_hz * jnp.asarray(L))


def lowpass(y_prev, x, a):
    """One step of the filter, y(k) = a y(k−1) + (1 − a) x(k); shapes broadcast, (n,) here."""
    return a * y_prev + (1.0 - a) * x


def init(e0, u0) -> ControllerState:
    """Clean start: error history e0 (no derivative kick) and a filter at rest (ë_f = 0).

    Args:
        e0: (n,) [rad] error at start. u0: (n,) or () [mA] current already applied.
    Returns:
        ControllerState with u_prev = u0, e1 = e2 = e3 = e0, integ = 0, acc = 0.
    """
    s = _clean_init(e0, u0)
    return s._replace(acc=jnp.zeros_like(s.e1))


def update(
    gains: Gains, L, state: ControllerState, e_k, u_max, accel_filter_hz: float = DEFAULT_ACCEL_FILTER_HZ,
    u_ff=None,
) -> tuple[Array, ControllerState]:
    """One step of TDC with the filtered measured acceleration, saturation and anti-windup.

    Args:
        gains: TDC gains m̄ [mA/(rad/s²)], ζ [-], ω_n [rad/s], each (n,).
        L: () [s] sampling time (may be traced).
        state: memory holding u(k−1), e(k−1), e(k−2), e(k−3) and the filter output ë_f(k−2) in
            ``acc`` [rad/s²] (from ``init`` of this module).
        e_k: (n,) [rad] newest measured error; used from the next step on (one-sample delay).
        u_max: (n,) or () [mA] current limit; u(k) is clipped to [−u_max, u_max].
        accel_filter_hz: static cut-off f_c [Hz] of the low-pass (inf: eq. 7 exactly).
    Returns:
        u_k: (n,) [mA] saturated current u(k).
        new_state: memory shifted by one step, with the clipped u_k as u_prev and ë_f(k−1) as acc.
    """
    e1, e2, e3 = state.e1, state.e2, state.e3
    acc = lowpass(state.acc, (e1 - 2.0 * e2 + e3) / L**2, filter_pole(accel_filter_hz, L))
    du = gains.m_bar * (acc + 2.0 * gains.zeta * gains.omega_n * (e1 - e2) / L + gains.omega_n**2 * e1)
    u_k = jnp.clip(_add(state.u_prev + du, u_ff), -u_max, u_max)  # u_ff: feed-forward, as in tdc.update
    new = _shift(state, _add(u_k, u_ff, -1.0), jnp.asarray(e_k, dtype=e1.dtype), state.integ)
    return u_k, new._replace(acc=acc)
