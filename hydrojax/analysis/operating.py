"""Operating points of the loop along a task: the arm exactly on the reference.

At instant k of the reference the arm is on it, q = q_d, v = q̇_d, pressures producing the torque
of inverse dynamics (RNEA + viscous + friction, with the efficiency of the power direction), the
spool opening whose flow carries v plus the leakage, the tracking errors zero and u(k−1) the
current of that opening. They depend on the plant and the task only, not on the gains, so what
is linearised about them (``hydrojax.analysis.stability``, ``hydrojax.analysis.margins``) is a
smooth function of the gains. The same inversion, period by period, is the 'model' feed-forward
basis (``model_basis``). ``cfg`` is the loop's ``hydrojax.rollout.RolloutConfig`` throughout (not
imported: the rollout reaches this module through its feed-forward).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from hydrojax import hydraulics
from hydrojax.dynamics import inverse_dynamics
from hydrojax.plant import friction_torque
from hydrojax.types import Model, PlantState


DEFAULT_POINTS = 64


class OperatingPoint(NamedTuple):
    """The loop on the reference at instant k (a batch adds a leading axis P to every field)."""

    plant: PlantState  # q (n,) = q_d(k), v (n,) = q̇_d(k), P_L (n,) [Pa], x_v (n,) [m]
    u0: jax.Array  # (n,) [mA] current of the spool opening x_v (the controller's u(k−1))
    q_d: jax.Array  # (n,) reference at k (the error e_k = q_d − q_meas shifted in)
    k: jax.Array  # () int, the period index


def analysis_config(cfg):
    """The loop that is linearised: ``cfg`` without dead zone, hysteresis, friction and the driver's
    dither (module doc; the dither is far above the loop's modes and averages out of its map)."""
    return dataclasses.replace(cfg, plant=dataclasses.replace(cfg.plant, dead_zone=False, hysteresis=False,
                                                              friction=False, dither_mA=0.0))


def _pressure_for_torque(model: Model, cfg, tau, v, iterations: int = 12):
    """(n,) [Pa] P_L with actuator_torque(P_L, v) = tau (fixed point on the efficiency's exponent)."""
    hyd = model.hyd
    if not cfg.plant.directional_eta:
        return tau / (hyd.eta * hyd.N * hyd.D)
    v_w = hydraulics.ETA_V_REL * hydraulics.no_load_speed(hyd)

    def step(_, P):
        sigma = jnp.tanh(v / v_w) * jnp.tanh(P / (hydraulics.ETA_P_REL * hyd.P_s))
        return tau / (jnp.power(hyd.eta, sigma) * hyd.N * hyd.D)

    # a loop, not unrolled: one copy of the step in the compiled program
    return jax.lax.fori_loop(0, iterations, step, tau / (hyd.N * hyd.D))


def _spool_for_flow(model: Model, cfg, P_L, v, iterations: int = 12):
    """(n,) [m] spool opening whose load flow carries the swept flow D N v plus leakage (and relief)."""
    hyd = model.hyd
    need = hyd.D * hyd.N * v
    if cfg.plant.relief:
        need = need + hydraulics.relief_flow(hyd, P_L)[0]
    if cfg.plant.flow == "linear":
        return (need + hyd.K_c * P_L) / hydraulics.null_flow_gain(hyd)
    need = need + hyd.C_tm * P_L
    K_q, _ = hydraulics.valve_coefficients(hyd, need, P_L)
    return hydraulics.spool_for_flow(hyd, need, P_L, x0=need / K_q, iterations=iterations)


def operating_point(model: Model, q_d, k, *, cfg) -> OperatingPoint:
    """The ``OperatingPoint`` at period k (1 ≤ k ≤ K−1) of joint references q_d (K+1, n)."""
    L = cfg.L
    q = q_d[k]
    v = (q_d[k + 1] - q_d[k - 1]) / (2 * L)
    a = (q_d[k + 1] - 2 * q_d[k] + q_d[k - 1]) / L**2
    tau = inverse_dynamics(model, q, v, a=a) + model.hyd.B_m * v
    if cfg.plant.friction:
        tau = tau + friction_torque(model, cfg.plant, v)
    P_L = _pressure_for_torque(model, cfg, tau, v)
    x_v = _spool_for_flow(model, cfg, P_L, v)
    return OperatingPoint(plant=PlantState(q=q, v=v, P_L=P_L, x_v=x_v), u0=x_v / model.hyd.K_v, q_d=q, k=k)


def point_indices(K: int, n_points: int = DEFAULT_POINTS) -> np.ndarray:
    """(P,) int: n_points period indices spread evenly over 1..K−1 (host-side)."""
    if K < 2:
        raise ValueError(f"a task of {K} periods is too short to linearise (need >= 2)")
    if n_points < 1:
        raise ValueError(f"n_points must be >= 1, got {n_points}")
    return np.unique(np.linspace(1, K - 1, n_points).round().astype(int))


def operating_points(model: Model, q_d, cfg, *, n_points: int = DEFAULT_POINTS) -> OperatingPoint:
    """``OperatingPoint`` batch (leading axis P) at ``point_indices(K, n_points)`` of q_d (K+1, n)."""
    idx = jnp.asarray(point_indices(q_d.shape[0] - 1, n_points))
    return _operating_points(model, q_d, idx, analysis_config(cfg))


@functools.partial(jax.jit, static_argnums=3)
def _operating_points(model, q_d, idx, acfg):
    # one program (op by op under vmap it is ~130 small ones to compile)
    return jax.vmap(lambda k: operating_point(model, q_d, k, cfg=acfg))(idx)


def model_basis(model, q_d, cfg) -> jax.Array:
    """(K, n) [mA] the valve current of the nominal model's inversion at each period k of the
    reference q_d (K+1, n): ``operating_point`` at k (the inverse dynamics'
    torque with the viscous damping, the pressure of that torque, the spool opening that passes
    the swept flow plus leakage and relief at that pressure; the loop linearised without the
    valve's and joints' nonlinearities, which the controller does not model), k clipped to
    1..K−1 at the ends. ``model``: the NOMINAL model (the controller's, never a sampled plant)."""
    K = q_d.shape[0] - 1
    acfg = analysis_config(cfg)
    ks = jnp.clip(jnp.arange(K), 1, K - 1)
    return jax.vmap(lambda k: operating_point(model, q_d, k, cfg=acfg).u0)(ks)


def with_model_basis(model: Model, ref, cfg):
    """The ``hydrojax.task.Reference`` ``ref`` with its feed-forward basis (``ref.ff``, ``model_basis``)
    where the controller's feed-forward ``cfg.feedforward`` is 'model' (the nominal model's
    inversion, computed once along the task: the sampled plants' runs share it); else ``ref``."""
    if cfg.feedforward != "model":
        return ref
    return ref._replace(ff=jax.jit(model_basis, static_argnums=2)(model, ref.q_d, cfg))
