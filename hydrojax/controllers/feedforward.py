"""Feed-forward of the reference motion, added to the feedback law's current (``RolloutConfig.feedforward``).

A flow-control servo valve turns current into speed: at a constant reference speed q̇_d the
TDC-PID loop (type 2 on a valve) holds the speed only through a standing error, and the start
ramp of the task lags by millimetres. A feed-forward current supplies what the motion needs, so
the feedback law corrects only what the model misses:

    u(k) = clip(u_fb(k) + u_ff(k)),    u_ff(k) = c ⊙ b(k)          (per joint, c = ``Gains.ff``)

    'none'      the paper's controller (no feed-forward; ``Gains.ff`` is None)
    'velocity'  b(k) = q̇_d(k) = (q_d(k+1) − q_d(k)) / L [rad/s or m/s], the reference speed over
                the coming period; c = k_ff [mA/(rad/s) or mA/(m/s)], initialised to the inverse
                of the actuator's no-load velocity gain, 1/K_vel = D N / (K_q0 K_v)
                (``velocity_coefficient``)
    'model'     b(k) = the current of the plant's own valve and actuator inversion along the
                reference (``model_basis``: the load pressure of the nominal inverse dynamics,
                the spool opening that passes the swept flow plus leakage at that pressure, the
                valve current of that opening) [mA]; c = a per-joint scale [-], initialised to 1

The basis depends on the reference only (and, for 'model', on the nominal model: the controller's
knowledge, never the sampled plant's), so a run computes it once (``basis``) and the tuner tunes
c beside m̄, ζ, ω_n. The feedback memory keeps its own part (u − u_ff, the anti-windup of the
velocity-form laws acting on the total), and a run that starts at rest starts the feedback part
at the holding current less u_ff(0) (``hydrojax.rollout.initial_carry``): no jolt.

A real controller loads c per joint (``experiments.runtime.gains_io``) and computes b from its own
reference (velocity) or from the same inversion of its model (model).
"""

from __future__ import annotations

from typing import Literal, get_args

import jax
import jax.numpy as jnp

FeedForward = Literal["none", "velocity", "model"]
FEEDFORWARDS = get_args(FeedForward)
UNITS = {"velocity": "mA/(rad/s) (mA/(m/s) for a prismatic joint)", "model": "- (scale of the model current)"}


def velocity_basis(q_d) -> jax.Array:
    """(K, n) [rad or m per period] q_d(k+1) − q_d(k) of joint references q_d (K+1, n); divide by
    L for the speed (``basis`` does)."""
    return q_d[1:] - q_d[:-1]


def velocity_coefficient(hyd) -> jax.Array:
    """(n,) [mA/(rad/s) or mA/(m/s)] 1/K_vel = D N / (K_q0 K_v): the current whose no-load
    spool opening passes the swept flow of a unit joint speed (K_q0 the null flow gain)."""
    from hydrojax.hydraulics import null_flow_gain

    return hyd.D * hyd.N / (null_flow_gain(hyd) * hyd.K_v)


def basis(kind: str, model, q_d, cfg):
    """(K, n) feed-forward basis b of ``kind`` along q_d (K+1, n) (module doc; None for 'none'):
    'velocity' the reference speed [rad/s or m/s], 'model' the nominal inversion's current [mA]
    (``model``: the nominal model; cfg: the ``RolloutConfig``)."""
    if kind == "none":
        return None
    if kind == "velocity":
        return velocity_basis(q_d) / cfg.L
    if kind == "model":
        from hydrojax.analysis.operating import model_basis

        return model_basis(model, q_d, cfg)
    raise ValueError(f"feedforward must be one of {', '.join(map(repr, FEEDFORWARDS))}, got {kind!r}")


def default_coefficient(kind: str, hyd):
    """(n,) start value of ``Gains.ff`` for ``kind`` (module doc); None for 'none'."""
    if kind == "none":
        return None
    if kind == "velocity":
        return velocity_coefficient(hyd)
    if kind == "model":
        return jnp.ones_like(hyd.D)
    raise ValueError(f"feedforward must be one of {', '.join(map(repr, FEEDFORWARDS))}, got {kind!r}")


__all__ = ["FEEDFORWARDS", "FeedForward", "UNITS", "basis", "default_coefficient", "velocity_basis",
           "velocity_coefficient"]
