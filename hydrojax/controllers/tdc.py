"""Discrete Time-Delay Control, paper eq. 7, as a pure ``(init, update)`` pair.

    u(k) = u(k−1) + m̄ [ (e(k−1) − 2e(k−2) + e(k−3)) / L²
                       + 2ζω_n (e(k−1) − e(k−2)) / L
                       + ω_n² e(k−1) ]                              (eq. 7)

with e = q_d − q [rad] and L the sampling time [s]. The controller is causal with one sample of
computation delay, as the indices say: at control step k, ``update`` receives the newest measured
error e_k, returns u(k) computed from the *stored* e(k−1), e(k−2), e(k−3) and u(k−1), and only
then shifts e_k into its memory. No acceleration measurement is used: the second difference of the
error plays its role.

Saturation: hard clip to ±u_max (servo amplifier). Anti-windup (velocity form): the clipped
current is what is stored as u(k−1), so the law is exactly eq. 7 wherever no clipping occurs and
the output leaves the limit as soon as the increments reverse.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from hydrojax.controllers.gains import Gains

Array = jax.Array


class ControllerState(NamedTuple):
    """Controller memory shared by all the laws (TDC, velocity PID, position PID, TDC with a
    measured acceleration). A field a law does not use is None (no leaf), so the carried pytree
    has the same structure at every step of a given law."""

    u_prev: Array  # (n,) [mA] last applied (saturated) current u(k−1)
    e1: Array  # (n,) [rad] e(k−1)
    e2: Array  # (n,) [rad] e(k−2)
    e3: Array  # (n,) [rad] e(k−3)
    integ: Array  # (n,) [rad s] running error integral of the position-form PID (else zeros)
    acc: Array | None = None  # (n,) [rad/s²] filtered acceleration error of "tdc_accel" (else None)


def init(e0, u0) -> ControllerState:
    """Clean start: error history filled with e0 (all differences zero: no derivative kick).

    Args:
        e0: (n,) [rad] error at start (e.g. q_d(0) − q(0)).
        u0: (n,) or () [mA] current already applied (e.g. the one that holds the arm at rest).
    Returns:
        ControllerState with u_prev = u0, e1 = e2 = e3 = e0, integ = 0.
    """
    e0 = jnp.asarray(e0)
    e0 = e0.astype(jnp.result_type(e0, float))
    u0 = jnp.broadcast_to(jnp.asarray(u0, dtype=e0.dtype), e0.shape)
    return ControllerState(u_prev=u0, e1=e0, e2=e0, e3=e0, integ=jnp.zeros_like(e0))


def _add(x, u_ff, sign: float = 1.0):
    """x + sign · u_ff, or x itself when there is no feed-forward (u_ff None: no op in the program)."""
    return x if u_ff is None else x + sign * u_ff


def _shift(state: ControllerState, u_k: Array, e_k: Array, integ: Array) -> ControllerState:
    """Memory shift after a control step: e(k) enters, e(k−3) leaves, u(k) becomes u(k−1);
    ``acc`` is kept (a law that filters replaces it)."""
    return ControllerState(u_prev=u_k, e1=e_k, e2=state.e1, e3=state.e2, integ=integ, acc=state.acc)


def update(gains: Gains, L, state: ControllerState, e_k, u_max, u_ff=None) -> tuple[Array, ControllerState]:
    """One TDC step (eq. 7) with saturation and velocity-form anti-windup.

    Args:
        gains: TDC gains m̄ [mA/(rad/s²)], ζ [-], ω_n [rad/s], each (n,).
        L: () [s] sampling time (may be traced).
        state: memory holding u(k−1), e(k−1), e(k−2), e(k−3).
        e_k: (n,) [rad] newest measured error; used from the next step on (one-sample delay).
        u_max: (n,) or () [mA] current limit; u(k) is clipped to [−u_max, u_max].
        u_ff: (n,) or None [mA] feed-forward current of period k (``hydrojax.controllers.feedforward``),
            added to the law's output: u(k) = clip(u_fb(k−1) + Δu + u_ff(k)).
    Returns:
        u_k: (n,) [mA] saturated current u(k) to apply during the coming period.
        new_state: memory shifted by one step, storing the feedback part of the clipped u_k,
            u_k − u_ff, as u_prev (without feed-forward: the clipped u_k itself).
    """
    e1, e2, e3 = state.e1, state.e2, state.e3
    du = gains.m_bar * (
        (e1 - 2.0 * e2 + e3) / L**2
        + 2.0 * gains.zeta * gains.omega_n * (e1 - e2) / L
        + gains.omega_n**2 * e1
    )
    u_k = jnp.clip(_add(state.u_prev + du, u_ff), -u_max, u_max)
    return u_k, _shift(state, _add(u_k, u_ff, -1.0), jnp.asarray(e_k, dtype=e1.dtype), state.integ)
