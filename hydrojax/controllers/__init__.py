"""Discrete controllers of the hydraulic arm: TDC (paper eq. 7), its PID forms (eq. 8–10) and TDC
with a measured, low-pass filtered acceleration (the form eq. 7 avoids).

Every law is a pure ``(init, update)`` pair over one shared ``ControllerState`` (optax style),
single-robot per-joint arrays (n,); batch with ``jax.vmap`` outside. Currents in mA, errors
e = q_d − q in rad (m for prismatic joints), sampling time ``L`` in s (may be traced).

Public API:
    Gains(m_bar, zeta, omega_n), PIDGains(Kp, Ki, Kd)     gain pytrees, fields (n,)
    GainsFF(m_bar, zeta, omega_n, ff), with_ff(gains, ff)  gains with feed-forward coefficients
    tdc_to_pid(gains, L) -> PIDGains                      eq. 9
    pid_to_tdc(pid, L) -> Gains                           inverse of eq. 9
    check_gains(gains, L) -> None                         host-side validator (ValueError)
    ControllerState(u_prev, e1, e2, e3, integ, acc)       shared controller memory (acc: None
                                                          except for "tdc_accel")
    tdc_init(e0, u0); tdc_update(gains, L, state, e_k, u_max)        TDC, eq. 7
    pid_init(e0, u0); pid_update(pid, L, state, e_k, u_max)          velocity PID, eq. 8
    pid_position_init(pid, L, e0, u0);
    pid_position_update(pid, L, state, e_k, u_max)                   position PID, eq. 10
    tdc_accel_init(e0, u0);
    tdc_accel_update(gains, L, state, e_k, u_max, accel_filter_hz)   TDC, filtered measured q̈
    make_controller(kind, accel_filter_hz=DEFAULT_ACCEL_FILTER_HZ) -> (init, update)
                                                          uniform pair taking TDC ``Gains``
    KINDS                                                 the kinds make_controller knows

Every ``update`` returns ``(u_k, new_state)``: u(k) from the stored e(k−1), e(k−2), e(k−3) (one
sample of computation delay), clipped to ±u_max, and the memory with e_k shifted in.
"""

from __future__ import annotations

from typing import Literal, get_args

from hydrojax.controllers.gains import FEEDBACK, Gains, GainsFF, PIDGains, check_gains, pid_to_tdc, tdc_to_pid, with_ff
from hydrojax.controllers.pid import init as pid_init
from hydrojax.controllers.pid import position_init as pid_position_init
from hydrojax.controllers.pid import position_update as pid_position_update
from hydrojax.controllers.pid import update as pid_update
from hydrojax.controllers.tdc import ControllerState
from hydrojax.controllers.tdc import init as tdc_init
from hydrojax.controllers.tdc import update as tdc_update
from hydrojax.controllers.tdc_accel import DEFAULT_ACCEL_FILTER_HZ, check_filter_hz
from hydrojax.controllers.tdc_accel import init as tdc_accel_init
from hydrojax.controllers.tdc_accel import update as tdc_accel_update

Kind = Literal["tdc", "pid", "pid_position", "tdc_accel"]
KINDS = get_args(Kind)


def make_controller(kind: str, accel_filter_hz: float = DEFAULT_ACCEL_FILTER_HZ):
    """The ``(init, update)`` pair of a law chosen by a static string, with TDC gains for all.

    Args:
        kind: "tdc" (eq. 7), "pid" (velocity form, eq. 8), "pid_position" (eq. 10 discretised)
            or "tdc_accel" (TDC with the low-pass filtered measured acceleration).
        accel_filter_hz: static cut-off [Hz] of the acceleration filter of "tdc_accel" (> 0;
            inf: no filtering, eq. 7 exactly); unused by the other kinds.
    Returns:
        init(gains: Gains, L, e0, u0) -> ControllerState  (clean start; gains used by
            "pid_position" only, to set the integral so that the law reproduces u0)
        update(gains: Gains, L, state, e_k, u_max, u_ff=None) -> (u_k, new_state); the PID kinds
            convert the gains with ``tdc_to_pid(gains, L)`` inside; u_ff [mA]: the feed-forward
            current added to the output (the memory keeps the feedback part).
    Raises:
        ValueError for an unknown kind or a cut-off that is not > 0.
    """
    accel_filter_hz = check_filter_hz(accel_filter_hz)
    if kind == "tdc":

        def init(gains, L, e0, u0):
            return tdc_init(e0, u0)

        return init, tdc_update
    if kind == "pid":

        def init(gains, L, e0, u0):
            return pid_init(e0, u0)

        def update(gains, L, state, e_k, u_max, u_ff=None):
            return pid_update(tdc_to_pid(gains, L), L, state, e_k, u_max, u_ff)

        return init, update
    if kind == "pid_position":

        def init(gains, L, e0, u0):
            return pid_position_init(tdc_to_pid(gains, L), L, e0, u0)

        def update(gains, L, state, e_k, u_max, u_ff=None):
            return pid_position_update(tdc_to_pid(gains, L), L, state, e_k, u_max, u_ff)

        return init, update
    if kind == "tdc_accel":

        def init(gains, L, e0, u0):
            return tdc_accel_init(e0, u0)

        def update(gains, L, state, e_k, u_max, u_ff=None):
            return tdc_accel_update(gains, L, state, e_k, u_max, accel_filter_hz, u_ff)

        return init, update
    raise ValueError(f"unknown controller kind {kind!r}; expected one of {KINDS}")


__all__ = [
    "Gains",
    "GainsFF",
    "with_ff",
    "FEEDBACK",
    "PIDGains",
    "tdc_to_pid",
    "pid_to_tdc",
    "check_gains",
    "ControllerState",
    "tdc_init",
    "tdc_update",
    "pid_init",
    "pid_update",
    "pid_position_init",
    "pid_position_update",
    "tdc_accel_init",
    "tdc_accel_update",
    "DEFAULT_ACCEL_FILTER_HZ",
    "make_controller",
    "KINDS",
    "Kind",
]
