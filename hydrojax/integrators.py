"""Fixed-step integrators of the plant ODE at a held spool command (usable inside ``lax.scan``).

semi-implicit Euler (symplectic Euler, order 1): the mechanical and the hydraulic halves of each
actuator form an oscillator (pressure drives velocity, velocity drives pressure), so velocity is
advanced first and the pressure and position use the new velocity. Stable for ω_h·dt < 2 where
plain explicit Euler grows at every step. RK4 (order 4): the classic four-stage method.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from hydrojax import plant
from hydrojax.dynamics import forward_dynamics
from hydrojax.types import Model, PlantOptions, PlantState


def semi_implicit_euler(model: Model, opts: PlantOptions, state: PlantState, x_cmd, dt) -> PlantState:
    """One step of length dt [s]: v⁺ = v + dt a(q, v, P_L), then q⁺, P_L⁺, x_v⁺ from v⁺."""
    a = forward_dynamics(model, state.q, state.v, plant.joint_torque(model, opts, state))
    dx_v = plant.spool_rate(model, opts, state, x_cmd)
    v = state.v + dt * a
    mid = state._replace(v=v)
    P_L = state.P_L + dt * plant.pressure_rate(model, opts, mid, x_cmd)
    return PlantState(q=state.q + dt * v, v=v, P_L=P_L, x_v=state.x_v + dt * dx_v)


def rk4(model: Model, opts: PlantOptions, state: PlantState, x_cmd, dt) -> PlantState:
    """One classic Runge-Kutta step of length dt [s]."""
    f = lambda s: plant.state_derivative(model, opts, s, x_cmd)
    axpy = lambda a, x, y: jax.tree.map(lambda xi, yi: yi + a * xi, x, y)
    k1 = f(state)
    k2 = f(axpy(dt / 2, k1, state))
    k3 = f(axpy(dt / 2, k2, state))
    k4 = f(axpy(dt, k3, state))
    incr = jax.tree.map(lambda a, b, c, d: (a + 2 * b + 2 * c + d) / 6, k1, k2, k3, k4)
    return axpy(dt, incr, state)


INTEGRATORS = {"semi_implicit_euler": semi_implicit_euler, "rk4": rk4}


def step(model: Model, opts: PlantOptions, state: PlantState, x_cmd, dt) -> PlantState:
    """One plant step with the integrator named by ``opts.integrator``."""
    return INTEGRATORS[opts.integrator](model, opts, state, x_cmd, dt)


def advance(model: Model, opts: PlantOptions, state: PlantState, x_cmd, L) -> PlantState:
    """One control period L [s]: ``opts.substeps`` steps of L / substeps at the held command."""
    dt = L / opts.substeps
    if opts.substeps == 1:
        return step(model, opts, state, x_cmd, dt)
    body = lambda s, _: (step(model, opts, s, x_cmd, dt), None)
    return jax.lax.scan(body, state, None, length=opts.substeps)[0]
