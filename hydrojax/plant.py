"""The hydraulic arm as one ODE: valve → oil → actuator → rigid body (paper eq. 1–6).

Two stages, each a pure function:
  ``valve_input``       once per control period (discrete), or once per substep with the
                        driver's dither: current saturation, valve hysteresis (Prandtl–Ishlinskii
                        plays, their own memory) and dead zone → spool command.
  ``state_derivative``  continuous: spool lag, pressure dynamics (eq. 1+3 or eq. 4, with the
                        cross-port relief valves), torque (eq. 5), friction, forward dynamics (eq. 6)
                        (the sticking friction's set-valued part at rest: in the integrator).
Which parts are on is set by the static ``PlantOptions``; ``rest_state`` is the exact holding
equilibrium of every combination of them.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from hydrojax import hydraulics, nonlinearities
from hydrojax.dynamics import forward_dynamics, gravity_forces
from hydrojax.types import Model, PlantOptions, PlantState


def valve_memory(opts: PlantOptions, u0):
    """The valve's hysteresis memory at rest at the current u0 (n,) [mA]: every play's output at
    u0, shape (opts.hysteresis_plays, n) with the hysteresis option, else u0 itself (unused)."""
    if opts.hysteresis:
        return jnp.broadcast_to(u0, (opts.hysteresis_plays,) + jnp.shape(u0))
    return u0


def valve_input(model: Model, opts: PlantOptions, u, *, hys):
    """Valve current → commanded spool displacement, once per control period (per substep with
    dither).

    u: (n,) [mA] driver output (controller output plus dither). hys: the hysteresis memory
    (``valve_memory``: (P, n) [mA] with the hysteresis option). Returns x_cmd: (n,) [m] spool
    command K_v·u_eff, hys: updated memory.
    """
    u = hydraulics.saturate_current(model.hyd, u)
    nl = model.nl
    if opts.hysteresis:
        radii = nonlinearities.hysteresis_radii(nl.hysteresis, nl.threshold, opts.hysteresis_plays)
        u, hys = nonlinearities.hysteresis(u, hys, radii, nl.smooth_u)
    if opts.dead_zone:
        u = nonlinearities.dead_zone(u, nl.dead_zone, nl.smooth_u)
    return model.hyd.K_v * u, hys


def dither(opts: PlantOptions, phase):
    """() [mA] the valve driver's dither at ``phase`` [cycles]: ``opts.dither_mA`` times a sine,
    square (sign of the sine) or triangle ((2/π)·asin of the sine) of unit peak."""
    s = jnp.sin(2.0 * jnp.pi * phase)
    if opts.dither_waveform == "square":
        s = jnp.sign(s)
    elif opts.dither_waveform == "triangle":
        s = (2.0 / jnp.pi) * jnp.arcsin(jnp.clip(s, -1.0, 1.0))
    return opts.dither_mA * s


def drive_torque(model: Model, opts: PlantOptions, state: PlantState):
    """Actuator torque at the joints without friction: eq. 5 minus viscous damping (eq. 6).

    Returns (n,) [N m or N]."""
    v_dir = state.v if opts.directional_eta else None
    return hydraulics.actuator_torque(model.hyd, state.P_L, v_dir) - model.hyd.B_m * state.v


def friction_torque(model: Model, opts: PlantOptions, v):
    """(n,) [N m or N] joint friction at velocity v (n,) (opposing it; zero without the option):
    the smooth model's F(v), or the sticking model's sliding force (its set-valued part at v = 0
    is resolved by the integrator, ``hydrojax.stiction``)."""
    if not opts.friction:
        return jnp.zeros_like(v)
    if opts.friction_model == "smooth":
        return nonlinearities.friction(model.nl, v)
    return nonlinearities.sliding_friction(model.nl, v)


def joint_torque(model: Model, opts: PlantOptions, state: PlantState):
    """Net actuator torque at the joints: eq. 5 minus viscous damping (eq. 6) minus friction.

    Returns (n,) [N m or N]."""
    tau = drive_torque(model, opts, state)
    if opts.friction:
        tau = tau - friction_torque(model, opts, state.v)
    return tau


def spool_position(model: Model, opts: PlantOptions, state: PlantState, *, x_cmd):
    """(n,) [m] spool displacement acting on the flow: the lagged state or the command itself."""
    return state.x_v if opts.spool_lag else x_cmd


def pressure_rate(model: Model, opts: PlantOptions, state: PlantState, x_cmd, relief: bool = True):
    """(n,) [Pa/s] Ṗ_L of every actuator (eq. 1+3, or eq. 4 with ``opts.flow == 'linear'``), minus
    the relief-valve flow when ``opts.relief`` (and ``relief``: False leaves it to the caller)."""
    x_v = spool_position(model, opts, state, x_cmd=x_cmd)
    rate = hydraulics.pressure_rate(model.hyd, x_v, state.P_L, state.v, opts.flow)
    if opts.relief and relief:
        rate = rate - 4.0 * model.hyd.beta_e / model.hyd.V_t * hydraulics.relief_flow(model.hyd, state.P_L)[0]
    return rate


def spool_rate(model: Model, opts: PlantOptions, state: PlantState, x_cmd):
    """(n,) [m/s] ẋ_v: first-order lag, or zero (x_v then unused) without the option."""
    if opts.spool_lag:
        return hydraulics.spool_rate(model.hyd, state.x_v, x_cmd)
    return jnp.zeros_like(state.x_v)


def state_derivative(model: Model, opts: PlantOptions, state: PlantState, *, x_cmd) -> PlantState:
    """d/dt of the plant state at a held spool command x_cmd (n,) [m]; same pytree as the state."""
    a = forward_dynamics(model, state.q, state.v, tau=joint_torque(model, opts, state))
    return PlantState(
        q=state.v,
        v=a,
        P_L=pressure_rate(model, opts, state, x_cmd),
        x_v=spool_rate(model, opts, state, x_cmd),
    )


def valve_current(model: Model, opts: PlantOptions, x_v):
    """(n,) [mA] the current whose valve map (without saturation and play) gives the spool opening
    x_v (n,) [m]: x_v / K_v, through the inverse of the dead zone when that is on."""
    u = x_v / model.hyd.K_v
    if opts.dead_zone:
        nl = model.nl
        u = nonlinearities.dead_zone_inverse(u, nl.dead_zone, nl.smooth_u)
    return u


# compiled as one program (called on the host by every command and test; op by op it is ~30)
@functools.partial(jax.jit, static_argnames="opts")
def rest_state(model: Model, q, opts: PlantOptions = PlantOptions()) -> tuple[PlantState, jnp.ndarray]:
    """The arm at rest at q, pressures holding it against gravity (no start-up kick).

    q: (n,). Returns the state and the valve current u0 (n,) [mA] that the controller must
    output to hold it: its spool opening balances the leakage (eq. 1 or eq. 4, as ``opts.flow``),
    through the inverse of the dead zone when that is on; every play of the hysteresis holds u0
    (``valve_memory``: the rollout starts it there), and friction and the relief valve are zero at rest.
    """
    P_L, x_v = hydraulics.holding_state(model.hyd, gravity_forces(model, q), flow=opts.flow,
                                        directional_eta=opts.directional_eta)
    return PlantState(q=q, v=jnp.zeros_like(q), P_L=P_L, x_v=x_v), valve_current(model, opts, x_v)
