"""Controller gains: the TDC parameters (m̄, ζ, ω_n) and their PID equivalent (paper eq. 9).

Source: section 4 of the source paper. TDC (eq. 7) and the velocity-form PID (eq. 8) are the same
discrete law when

    K_d = m̄ / L,    K_p = 2 ζ ω_n K_d,    K_i = ω_n² K_d          (eq. 9)

with L the sampling time [s]. Units (valve current u in mA, joint error e in rad; for a prismatic
joint read m for rad): m̄ [mA/(rad/s²)], ζ [-], ω_n [rad/s]; K_p [mA/rad], K_i [mA/(rad s)],
K_d [mA/(rad/s)].
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array


class Gains(NamedTuple):
    """TDC gains, one entry per joint (the pytree an optimiser sees)."""

    m_bar: Array  # (n,) [mA/(rad/s²)] inertia term m̄ of TDC
    zeta: Array  # (n,) [-] damping ratio ζ of the desired error dynamics
    omega_n: Array  # (n,) [rad/s] natural frequency ω_n of the desired error dynamics


class GainsFF(NamedTuple):
    """TDC gains with the feed-forward coefficient per joint of ``RolloutConfig.feedforward``
    (``hydrojax.controllers.feedforward``): ``ff`` is k_ff [mA/(rad/s) or mA/(m/s)] of 'velocity',
    the scale [-] of 'model'. Every function of ``Gains`` takes it (they read the fields by name);
    the paper's controller without feed-forward uses ``Gains``."""

    m_bar: Array  # (n,) [mA/(rad/s²)]
    zeta: Array  # (n,) [-]
    omega_n: Array  # (n,) [rad/s]
    ff: Array  # (n,) feed-forward coefficient


FEEDBACK = Gains._fields  # the fields of the feedback law (eq. 7); ``GainsFF`` adds the feed-forward's ``ff``


def with_ff(gains, ff) -> "Gains | GainsFF":
    """``gains``' feedback fields with feed-forward coefficients ff (n,) (``GainsFF``), or as
    ``Gains`` when ff is None."""
    fb = {k: getattr(gains, k) for k in FEEDBACK}
    return Gains(**fb) if ff is None else GainsFF(**fb, ff=ff)


class PIDGains(NamedTuple):
    """PID gains of eq. 8/10, one entry per joint."""

    Kp: Array  # (n,) [mA/rad] proportional gain
    Ki: Array  # (n,) [mA/(rad s)] integral gain
    Kd: Array  # (n,) [mA/(rad/s)] derivative gain


def tdc_to_pid(gains: Gains, L) -> PIDGains:
    """PID gains equivalent to TDC gains (paper eq. 9).

    Args:
        gains: TDC gains, fields (n,).
        L: () [s] sampling time (may be traced).
    Returns:
        PIDGains with Kd = m̄/L, Kp = 2ζω_n·Kd, Ki = ω_n²·Kd, fields (n,).
    """
    Kd = gains.m_bar / L
    Kp = 2.0 * gains.zeta * gains.omega_n * Kd
    Ki = gains.omega_n**2 * Kd
    return PIDGains(Kp=Kp, Ki=Ki, Kd=Kd)


def pid_to_tdc(pid: PIDGains, L) -> Gains:
    """TDC gains equivalent to PID gains (inverse of eq. 9).

    Args:
        pid: PID gains, fields (n,), with Kd > 0 and Ki > 0.
        L: () [s] sampling time (may be traced).
    Returns:
        Gains with m̄ = L·Kd, ω_n = sqrt(Ki/Kd), ζ = Kp/(2 ω_n Kd), fields (n,).
    """
    m_bar = L * pid.Kd
    omega_n = jnp.sqrt(pid.Ki / pid.Kd)
    zeta = pid.Kp / (2.0 * omega_n * pid.Kd)
    return Gains(m_bar=m_bar, zeta=zeta, omega_n=omega_n)


def check_gains(gains: Gains, L) -> None:
    """Host-side validation of TDC gains and sampling time; call outside ``jit``.

    Args:
        gains: TDC gains; each field must be a 1-D array (n,), all of the same shape, with
            finite, strictly positive entries.
        L: () [s] sampling time, a finite positive scalar.
    Raises:
        ValueError naming the offending gain (``m_bar``, ``zeta``, ``omega_n`` or ``L``) and the
        joint indices at fault.
    """
    if not isinstance(gains, (Gains, GainsFF)):
        raise ValueError(f"gains must be a Gains(m_bar, zeta, omega_n), got {type(gains).__name__}")
    L_np = np.asarray(L)
    if L_np.shape != ():
        raise ValueError(f"L (sampling time [s]) must be a scalar, got shape {L_np.shape}")
    if not (np.isfinite(L_np) and L_np > 0):
        raise ValueError(f"L (sampling time [s]) must be finite and > 0, got {L_np.item()!r}")
    shapes = {}
    for name in type(gains)._fields:
        x = np.asarray(getattr(gains, name))
        if x.ndim != 1:
            raise ValueError(f"gain {name} must have shape (n,), got shape {x.shape}")
        shapes[name] = x.shape
        bad = ~(np.isfinite(x) & (x > 0))
        if bad.any():
            idx = np.flatnonzero(bad).tolist()
            raise ValueError(
                f"gain {name} must be finite and > 0 for every joint; joints {idx} have "
                f"{x[bad].tolist()}"
            )
    if len(set(shapes.values())) != 1:
        raise ValueError(f"gains {', '.join(shapes)} must share one shape (n,), got {shapes}")
