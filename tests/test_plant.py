"""Plant step: energy-consistent coupling, integrator order, gradients, rest state."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import hydrojax
from hydrojax import integrators, plant
from hydrojax.arm import default_arm
from hydrojax.dynamics import mass_matrix
from hydrojax.types import PlantOptions, PlantState


@pytest.fixture(scope="module")
def model():
    return default_arm()


@pytest.fixture(scope="module")
def q_nom():
    return jnp.asarray(hydrojax.arm.default_task()["q_nominal"])


@pytest.mark.slow
def test_rest_state_is_an_equilibrium(model, q_nom):
    s, u0 = plant.rest_state(model, q_nom)
    x_cmd = model.hyd.K_v * u0
    d = plant.state_derivative(model, PlantOptions(), s, x_cmd=x_cmd)
    # accelerations vanish (pressures hold gravity) and pressures are stationary
    assert np.max(np.abs(d.v)) < 1e-9, d.v
    assert np.max(np.abs(d.P_L)) < 1e-6 * float(model.hyd.P_s), d.P_L
    assert np.all(np.abs(s.P_L) < model.hyd.P_s)


def _open_loop(model, opts, s0, x_cmd, T, dt):
    """Integrate T seconds at a held spool command with steps of dt (one compile per opts)."""
    steps = int(round(T / dt))
    return _integrate(model, opts, s0, x_cmd, jnp.asarray(dt), jnp.asarray(steps))


def _integrate(model, opts, s0, x_cmd, dt, steps):
    return _integrator_loop(opts)(model, s0, x_cmd, dt, steps)


@functools.cache
def _integrator_loop(opts):
    step = lambda m, x, dt: lambda i, s: integrators.step(m, opts, s, x, dt)
    return jax.jit(lambda m, s, x, dt, k: jax.lax.fori_loop(0, k, step(m, x, dt), s))


@pytest.mark.parametrize("name,order", [("semi_implicit_euler", 1.0), ("rk4", 4.0)])
@pytest.mark.slow
def test_integrator_order(model, q_nom, name, order):
    """Slope of log(error) against log(dt) matches the method's order (diffrax-style check).

    The spool is held open (no lag): with the spool crossing zero, the smoothed sign of eq. 1
    (width 0.1 % of the stroke) is a near-kink that costs RK4 its order."""
    opts = PlantOptions.ideal(integrator=name)
    s0, u0 = plant.rest_state(model, q_nom, opts)
    x_cmd = model.hyd.K_v * (u0 + 0.3 * model.hyd.u_max * jnp.array([1, -1, 1, -1, 1, -1.0]))
    T = 0.02
    ref = _open_loop(model, PlantOptions.ideal(integrator="rk4"), s0, x_cmd, T, T / 4000)
    dts = [T / 40, T / 80, T / 160, T / 320] if name == "rk4" else [T / 200, T / 400, T / 800, T / 1600]
    errs = []
    for dt in dts:
        s = _open_loop(model, opts, s0, x_cmd, T, dt)
        errs.append(float(jnp.max(jnp.abs(s.q - ref.q))))
    slope = np.polyfit(np.log(dts), np.log(errs), 1)[0]
    assert abs(slope - order) < 0.3, (name, slope, errs)


@pytest.mark.slow
def test_hydraulic_mode_from_full_plant(model, q_nom):
    """Linearise the full plant at rest: its fastest oscillatory mode matches
    sqrt(4 β_e (D N)² η / (V_t J)) with J = M_ii + N² J_m for the joint that dominates it
    (the paper's plant: constant efficiency, no spool lag)."""
    opts = PlantOptions.ideal()
    s0, u0 = plant.rest_state(model, q_nom, opts)
    x_cmd = model.hyd.K_v * u0
    n = model.n

    def f(z):
        s = PlantState(q=z[:n], v=z[n:2 * n], P_L=z[2 * n:], x_v=s0.x_v)
        d = plant.state_derivative(model, opts, s, x_cmd=x_cmd)
        return jnp.concatenate([d.q, d.v, d.P_L])

    z0 = jnp.concatenate([s0.q, s0.v, s0.P_L])
    A = np.asarray(jax.jit(jax.jacfwd(f))(z0))
    w = np.sort(np.abs(np.linalg.eigvals(A)))
    M = np.asarray(mass_matrix(model, q_nom))
    h = model.hyd
    w_h = np.sqrt(4 * h.beta_e * (h.D * h.N) ** 2 * h.eta / (h.V_t * np.diag(M)))
    # the fastest joint mode is decoupled enough that the diagonal estimate is within 10 %
    assert abs(w[-1] - w_h.max()) / w_h.max() < 0.1, (w[-3:], w_h)


@pytest.mark.slow
def test_plant_step_gradients(model, q_nom):
    """check_grads (fwd and rev) of one semi-implicit step w.r.t. a scaled state and the oil
    stiffness, supply pressure and payload (a rigid-body leaf)."""
    opts = PlantOptions(spool_lag=True, friction=True, dead_zone=True)
    s0, u0 = plant.rest_state(model, q_nom)
    P_s = float(model.hyd.P_s)
    x_cmd = model.hyd.K_v * (u0 + 1.0)

    def f(zq, zv, zp, beta_scale, ps_scale, payload):
        m = model.replace(
            hyd=model.hyd.replace(beta_e=model.hyd.beta_e * beta_scale, P_s=model.hyd.P_s * ps_scale),
            body=model.body.replace(payload_mass=payload),
        )
        s = PlantState(q=zq, v=zv, P_L=zp * P_s, x_v=s0.x_v)
        out = integrators.step(m, opts, s, x_cmd, 1e-3)
        return jnp.concatenate([out.q, out.v, out.P_L / P_s])

    args = (s0.q, s0.v + 0.01, s0.P_L / P_s, 1.0, 1.0, 250.0)
    # eps 1e-7 (float64): the friction corner (v_eps 2-4 mm/s) is sharp at this speed
    # f compiled: check_grads then compiles f, its JVP and its VJP once each (op by op: ~350 programs)
    check_grads(jax.jit(f), args, order=1, modes=["fwd", "rev"], atol=1e-6, rtol=1e-6, eps=1e-7)


def test_friction_opposes_motion(model, q_nom):
    s0, _ = plant.rest_state(model, q_nom)
    for sign in (1.0, -1.0):
        s = s0._replace(v=s0.v + sign * 0.05)
        d = plant.joint_torque(model, PlantOptions(friction=True), s) - plant.joint_torque(model, PlantOptions(), s)
        assert np.all(sign * np.asarray(d) < 0), d
