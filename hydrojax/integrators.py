"""Fixed-step integrators of the plant ODE at a held spool command (usable inside ``lax.scan``).

semi-implicit Euler (symplectic Euler, order 1): the mechanical and the hydraulic halves of each
actuator form an oscillator (pressure drives velocity, velocity drives pressure), so velocity is
advanced first and the pressure and position use the new velocity. Stable for ω_h·dt < 2 where
plain explicit Euler grows at every step. The stiff parts are treated exactly or implicitly, so
that a 1 ms step stays stable with realistic numbers:
  * spool lag (τ_v ≈ 1-2 ms for the servo valves of ARM.md): exact for the held command,
    x_v⁺ = x_cmd + (x_v − x_cmd) exp(−dt/τ_v);
  * relief valve (4β_e K_relief/V_t·dt ≈ 7 at full opening): linearly implicit in P_L,
    ΔP_L = dt Ṗ_L / (1 + dt (4β_e/V_t) ∂Q_r/∂P_L);
  * friction, sticking model (``friction_model = 'stick'``, the default): the velocity without
    friction v* = v + dt M⁻¹(τ − h), then the implicit Coulomb/Stribeck impulse v⁺ = v* − dt M⁻¹F,
    |F_j| ≤ the Stribeck level (F_s at rest), which stops a joint exactly when it can
    (``hydrojax.stiction``); dissipative for any dt, the other velocity terms explicit;
  * friction, smooth model (F_s/v_eps·dt/J up to ~20 with the sharp Coulomb corner of ARM.md): linearly
    implicit in v per joint, Δv = dt a / (1 + dt c/J_min), c = −∂τ_joint/∂v ≥ 0 (friction,
    viscous damping and the directional efficiency) and J_min ≤ M_ii a lower bound of the joint
    inertia (``nl.J_min``). For a joint of true inertia J ≥ J_min the update factor of that mode,
    1 − (dt c/J)/(1 + dt c/J_min), lies in [0, 1): stable for any c. Away from zero speed c is
    small and the step is the explicit one. Without friction the step is explicit (the other
    velocity terms are not stiff at 1 ms, ``hydraulics.ETA_V_REL``), since the correction's own
    dependence on v adds O(dt) damping of either sign to the lightly damped hydraulic modes.
RK4 (order 4): the classic four-stage method, all terms explicit; with the relief valve or sharp
friction on it needs substeps (dt ≲ 0.3 ms). It runs the smooth friction model only (the sticking
model is a step of the semi-implicit method; ``PlantOptions`` refuses the combination).
Float32 (``step_compensated``, ``advance_compensated``): the joint positions are summed in
compensated arithmetic, their rounding error carried as a second term. The other states need not
be: on the paper's ideal plant over the whole circle, rounding P_L, v, x_v or the controller's
memory to float32 after every period moved the tool by at most 2e-5 mm from float64, rounding the
positions by 0.013 mm (measured in float64 with that one rounding added).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from hydrojax import hydraulics, plant, stiction
from hydrojax.dynamics import forward_dynamics
from hydrojax.types import Model, PlantOptions, PlantState


def semi_implicit_euler(model: Model, opts: PlantOptions, state: PlantState, x_cmd, dt) -> PlantState:
    """One step of length dt [s]: v⁺ from a(q, v, P_L), then x_v⁺ (exact lag), P_L⁺ and q⁺ from v⁺."""
    return _semi_implicit_euler(model, opts, state, x_cmd, dt)[0]


def _semi_implicit_euler(model: Model, opts: PlantOptions, state: PlantState, x_cmd, dt):
    """``semi_implicit_euler``'s step and its position increment dq = dt v⁺ (n,): (state, dq)."""
    if opts.friction and opts.friction_model == "stick":
        # frictionless velocity, then the implicit Coulomb/Stribeck impulse (stiction module doc)
        a = forward_dynamics(model, state.q, state.v, tau=plant.drive_torque(model, opts, state))
        v = stiction.step(model, state.q, state.v, state.v + dt * a, dt)
    else:
        torque = lambda v: plant.joint_torque(model, opts, state._replace(v=v))  # noqa: E731 (elementwise in v)
        if opts.friction:
            tau, dtau = jax.jvp(torque, (state.v,), (jnp.ones_like(state.v),))
            c = jnp.maximum(-dtau, 0.0)
        else:
            tau = torque(state.v)
        a = forward_dynamics(model, state.q, state.v, tau=tau)
        if opts.friction:
            a = a / (1.0 + dt * c / model.nl.J_min)
        v = state.v + dt * a
    if opts.spool_lag:
        x_v = x_cmd + (state.x_v - x_cmd) * jnp.exp(-dt / model.hyd.tau_v)
    else:
        x_v = state.x_v
    mid = state._replace(v=v)
    rate = plant.pressure_rate(model, opts, mid, x_cmd, relief=False)
    if opts.relief:
        hyd = model.hyd
        gain = 4.0 * hyd.beta_e / hyd.V_t
        Q_r, dQ_r = hydraulics.relief_flow(hyd, state.P_L)
        dP = dt * (rate - gain * Q_r) / (1.0 + dt * gain * dQ_r)
    else:
        dP = dt * rate
    dq = dt * v
    return PlantState(q=state.q + dq, v=v, P_L=state.P_L + dP, x_v=x_v), dq


def rk4(model: Model, opts: PlantOptions, state: PlantState, x_cmd, dt) -> PlantState:
    """One classic Runge-Kutta step of length dt [s]."""
    return _rk4(model, opts, state, x_cmd, dt)[0]


def _rk4(model: Model, opts: PlantOptions, state: PlantState, x_cmd, dt):
    """``rk4``'s step and its position increment dq = dt (k1 + 2 k2 + 2 k3 + k4)_q / 6: (state, dq)."""
    f = lambda s: plant.state_derivative(model, opts, s, x_cmd=x_cmd)
    axpy = lambda a, x, y: jax.tree.map(lambda xi, yi: yi + a * xi, x, y)
    k1 = f(state)
    k2 = f(axpy(dt / 2, k1, state))
    k3 = f(axpy(dt / 2, k2, state))
    k4 = f(axpy(dt, k3, state))
    incr = jax.tree.map(lambda a, b, c, d: (a + 2 * b + 2 * c + d) / 6, k1, k2, k3, k4)
    return axpy(dt, incr, state), dt * incr.q


INTEGRATORS = {"semi_implicit_euler": semi_implicit_euler, "rk4": rk4}
_WITH_INCREMENT = {"semi_implicit_euler": _semi_implicit_euler, "rk4": _rk4}


def step(model: Model, opts: PlantOptions, state: PlantState, x_cmd, dt) -> PlantState:
    """One plant step with the integrator named by ``opts.integrator``."""
    return INTEGRATORS[opts.integrator](model, opts, state, x_cmd, dt)


def advance(model: Model, opts: PlantOptions, state: PlantState, *, x_cmd, L) -> PlantState:
    """One control period L [s]: ``opts.substeps`` steps of L / substeps at the held command."""
    return advance_compensated(model, opts, state, q_lo=None, x_cmd=x_cmd, L=L)[0]


def two_sum(a, b):
    """(s, err): s = fl(a + b) and its rounding error, a + b = s + err exactly (Knuth's TwoSum: any
    magnitudes, no branch; elementwise)."""
    s = a + b
    bb = s - a
    return s, (a - (s - bb)) + (b - bb)


def step_compensated(model: Model, opts: PlantOptions, state: PlantState, q_lo, x_cmd, dt):
    """``step`` with the joint positions summed in compensated arithmetic: the position is
    state.q + q_lo, q_lo (n,) [rad or m] the part of the earlier increments that rounding to
    state.q's precision dropped (Kahan / TwoSum summation); the plant sees state.q. In float32 a
    1 ms increment dt·v ≈ 1e-5 rad added to q ≈ 1 rad keeps only ~7 of its 24 bits, and the
    rounding, biased while v changes slowly, moved the arm by up to 7e-6 rad (0.01 mm at the
    tool) from float64 over the circle; with the compensated sum q + q_lo keeps the increments'
    own precision. In float64 state.q is the plain sum to the bit. q_lo None: the plain ``step``
    (no compensation carried). Returns (state, q_lo)."""
    if q_lo is None:
        return step(model, opts, state, x_cmd, dt), None
    new, dq = _WITH_INCREMENT[opts.integrator](model, opts, state, x_cmd, dt)
    q, q_lo = two_sum(state.q, dq + q_lo)
    return new._replace(q=q), q_lo


def advance_compensated(model: Model, opts: PlantOptions, state: PlantState, *, q_lo, x_cmd, L):
    """``advance`` with ``step_compensated``: one control period L [s] of ``opts.substeps`` steps,
    the positions summed in compensated arithmetic (q_lo None: plain sums, ``advance``'s steps).
    Returns (state, q_lo)."""
    dt = L / opts.substeps
    if opts.substeps == 1:
        return step_compensated(model, opts, state, q_lo, x_cmd, dt)
    body = lambda c, _: (step_compensated(model, opts, *c, x_cmd, dt), None)
    return jax.lax.scan(body, (state, q_lo), None, length=opts.substeps)[0]
