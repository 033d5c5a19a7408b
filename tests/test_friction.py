"""The sticking friction model (``PlantOptions.friction_model = 'stick'``, ``hydrojax.stiction``)
against closed forms and an independent solver: a joint loaded below F_s stays put (and the smooth
model creeps), above F_s it breaks away and accelerates at (τ − F_c)/J, a free joint stops in
v0·J/F_c, the impulse never adds kinetic energy and is the box QP's solution, a spring-driven
joint sticks and slips with the classic cycle, and closed-loop gradients match central
differences. Float64 (conftest)."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import integrate, optimize

from cases import assert_gain_gradient_matches_fd, locked_arm, q_nominal, two_joint_case
from hydrojax import hydraulics, integrators, nonlinearities, stiction
from hydrojax.arm import default_arm
from hydrojax.dynamics import forward_dynamics, gravity_forces, mass_matrix
from hydrojax.rollout import RolloutConfig
from hydrojax.types import PlantOptions, PlantState

L = 1e-3  # [s] control period = plant step (one substep)
COUNT = 2 * math.pi / 2**18  # [rad] one count of the 18-bit joint encoders (J2: 1e-6 m)
STICK = PlantOptions(friction=True, quantise=False, encoder_noise=False)


def _counts(n, prismatic=(1,)):
    c = np.full(n, COUNT)
    c[[j for j in prismatic if j < n]] = 1e-6
    return c


def _simulate(model, opts, s0, x_cmd, periods, L=L):
    """(q, v) (periods, n) after each period of ``integrators.advance`` at a held spool command."""
    def body(s, _):
        s = integrators.advance(model, opts, s, x_cmd=x_cmd, L=L)
        return s, (s.q, s.v)

    return jax.jit(lambda s: jax.lax.scan(body, s, None, length=periods)[1])(s0)


# --- one joint driven by a constant torque -------------------------------------------------------

@pytest.fixture(scope="module")
def joint():
    """The base yaw alone (``locked_arm(1)``: the rest of the arm and its payload locked on it, no
    gravity torque, constant inertia J), made a constant-torque drive: β_e = 0 holds the load
    pressure (no pressure dynamics), constant efficiency, no viscous damping."""
    m = locked_arm(1)
    m = m.replace(hyd=m.hyd.replace(beta_e=jnp.zeros_like(m.hyd.beta_e), B_m=jnp.zeros_like(m.hyd.B_m)))
    J = float(mass_matrix(m, jnp.zeros(1))[0, 0])
    opts = PlantOptions.ideal(friction=True)
    return m, J, opts


def _torque_state(m, tau, v0=0.0):
    """The joint at q = 0, speed v0, with the pressure that gives torque tau [N m]."""
    hyd = m.hyd
    P = jnp.asarray([tau]) / (hyd.eta * hyd.N * hyd.D)
    return PlantState(q=jnp.zeros(1), v=jnp.full(1, v0), P_L=P, x_v=jnp.zeros(1))


@pytest.mark.parametrize("frac", [0.5, 0.9, 0.999, -0.999])
def test_a_joint_below_static_friction_stays_at_rest(joint, frac):
    """Torque frac·F_s held for 10 s: the stick model does not move at all; the smooth model
    (friction zero at rest) creeps by far more than an encoder count."""
    m, _, opts = joint
    F_s = float(m.nl.F_s[0])
    s0 = _torque_state(m, frac * F_s)
    q, v = _simulate(m, opts, s0, jnp.zeros(1), 10_000)
    drift = float(np.max(np.abs(np.asarray(q))))
    assert drift < COUNT, f"drift {drift:.3e} rad over 10 s at {frac} F_s"
    assert np.all(np.asarray(v) == 0.0), "a stuck joint's velocity is exactly zero"
    qs, _ = _simulate(m, dataclasses.replace(opts, friction_model="smooth"), s0, jnp.zeros(1), 10_000)
    assert abs(float(qs[-1, 0])) > 100 * COUNT, f"smooth model: drift {float(qs[-1, 0]):.3e} rad (expected creep)"


def test_above_static_friction_it_breaks_away_and_accelerates_at_the_closed_form(joint):
    """Just above F_s it moves, just below it does not; at 1.5 F_s the velocity follows the ODE
    J v̇ = τ − F_lim(v) (Stribeck level, scipy's solution) and, once |v| ≫ v_s, the acceleration
    is (τ − F_c)/J."""
    m, J, opts = joint
    F_s, F_c, v_s = (float(x[0]) for x in (m.nl.F_s, m.nl.F_c, m.nl.v_s))
    for frac, moves in ((1.0 + 1e-6, True), (1.0 - 1e-6, False)):
        q, _ = _simulate(m, opts, _torque_state(m, frac * F_s), jnp.zeros(1), 200)
        assert (float(q[-1, 0]) > 0) == moves, (frac, float(q[-1, 0]))
    tau = 1.5 * F_s
    periods = 2000
    _, v = _simulate(m, opts, _torque_state(m, tau), jnp.zeros(1), periods)
    v = np.asarray(v[:, 0])
    t = L * np.arange(1, periods + 1)
    level = lambda w: F_c + (F_s - F_c) * np.exp(-((w / v_s) ** 2))  # noqa: E731
    ode = integrate.solve_ivp(lambda _, w: (tau - level(w)) / J, (0, t[-1]), [0.0], t_eval=t, rtol=1e-10, atol=1e-14)
    a_c = (tau - F_c) / J
    # first-order step: the velocity lags the ODE's by at most a few steps' worth of acceleration
    lag = np.max(np.abs(v - ode.y[0]))
    assert lag < 3 * L * tau / J, f"|v − v_ode| = {lag:.3e} rad/s, vs 3 dt τ/J = {3 * L * tau / J:.3e}"
    late = v > 8 * v_s  # Stribeck excess below e⁻⁶⁴ of F_s − F_c
    assert late.sum() > 500
    a = np.diff(v)[late[1:]] / L
    np.testing.assert_allclose(a, a_c, rtol=1e-9, err_msg="acceleration after breakaway vs (τ − F_c)/J")


@pytest.mark.parametrize("stribeck", [False, True])
def test_a_free_joint_stops_in_the_closed_form_time_and_stays(joint, stribeck):
    """No torque, v0 = 0.05 rad/s: friction stops it at t = J ∫₀^v0 dv / F_lim(v) (= v0 J/F_c
    with F_s = F_c), within two steps, never reversing; then it stays exactly at rest."""
    m, J, opts = joint
    if not stribeck:
        m = m.replace(nl=m.nl.replace(F_s=m.nl.F_c))
    F_s, F_c, v_s = (float(x[0]) for x in (m.nl.F_s, m.nl.F_c, m.nl.v_s))
    v0 = 0.05
    if stribeck:
        t_stop = J * integrate.quad(lambda w: 1.0 / (F_c + (F_s - F_c) * math.exp(-((w / v_s) ** 2))), 0, v0,
                                    epsabs=1e-14, epsrel=1e-12)[0]
    else:
        t_stop = v0 * J / F_c
    periods = int(t_stop / L) + 500
    _, v = _simulate(m, opts, _torque_state(m, 0.0, v0), jnp.zeros(1), periods)
    v = np.asarray(v[:, 0])
    assert np.all(v >= 0), "friction reversed the joint"
    first_zero = int(np.argmax(v == 0.0))
    assert v[first_zero] == 0.0 and np.all(v[first_zero:] == 0.0)
    t_sim = (first_zero + 1) * L
    assert abs(t_sim - t_stop) <= 2 * L, f"stopped at {t_sim:.4f} s, closed form {t_stop:.4f} s"


# --- coupled joints held by the real actuators ---------------------------------------------------

def _as(dtype, tree):
    return jax.tree.map(lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, tree)


@pytest.mark.parametrize("arm, dtype", [("two_joint", jnp.float64), ("builtin", jnp.float64),
                                        ("two_joint", jnp.float32)])
def test_held_arm_below_static_friction_does_not_drift(arm, dtype):
    """The nominal plant (nonlinear valve, spool lag, relief, directional efficiency) at rest, its
    pressures holding gravity plus 0.8 F_s (alternating sign) on every joint, the spools at the
    openings that balance the leakage: over 10 s no joint moves by an encoder count. Two-joint arm,
    and the built-in arm with its 250 kg payload (joints coupled through M); float32 too."""
    if arm == "two_joint":
        m, q0 = locked_arm(2), q_nominal()[:2]
    else:
        m, q0 = default_arm(), q_nominal()
    n = m.n
    extra = 0.8 * m.nl.F_s * jnp.asarray([(-1.0) ** j for j in range(n)])
    P_L, x_v = hydraulics.holding_state(m.hyd, gravity_forces(m, q0) + extra, directional_eta=True)
    m, s0 = _as(dtype, (m, PlantState(q=q0, v=jnp.zeros(n), P_L=P_L, x_v=x_v)))
    q, v = _simulate(m, STICK, s0, s0.x_v, 10_000)
    assert q.dtype == dtype
    drift = np.max(np.abs(np.asarray(q, np.float64) - np.asarray(s0.q, np.float64)), axis=0)
    assert np.all(drift < _counts(n)), f"drift per joint over 10 s: {drift}"
    # the smooth model under the same load creeps
    qs, _ = _simulate(m, dataclasses.replace(STICK, friction_model="smooth"), s0, s0.x_v, 2_000)
    assert np.any(np.abs(np.asarray(qs[-1], np.float64) - np.asarray(s0.q, np.float64)) > 10 * _counts(n))


# --- the impulse: dissipation and the box QP -----------------------------------------------------

def _box_qp(W, v_star, limit, dt):
    """Independent reference: the friction forces minimising ½ dt FᵀWF − Fᵀv* on |F| ≤ limit, as
    the bounded least-squares problem ½‖CᵀF − C⁻¹v*‖² (dt W = CCᵀ), by scipy's BVLS (an exact
    active-set method); returns v⁺ = v* − dt W F."""
    C = np.linalg.cholesky(dt * W)
    r = optimize.lsq_linear(C.T, np.linalg.solve(C, v_star), bounds=(-limit, limit), method="bvls", tol=1e-15)
    return v_star - dt * W @ r.x


@pytest.mark.parametrize("dt", [1e-3, 1e-2, 0.1])
def test_friction_step_never_adds_kinetic_energy_and_solves_the_box_qp(dt):
    """Built-in arm (payload on), 64 seeded random postures within the limits and velocities (a
    third of the joints at rest, the others up to 0.05 rad/s, m/s), gravity and every actuator
    torque off: the impulse after the frictionless step v* never raises ½ vᵀM(q)v; its sticking
    joints are exactly at rest with |F| ≤ F_lim, its sliding ones at ±F_lim against v⁺; and v⁺
    equals the box QP's (scipy's BVLS) to 1e-9 of |v*| where the active-set result is taken."""
    m = default_arm()
    m = m.replace(body=m.body.replace(gravity=jnp.zeros(3)))
    n = m.n
    rng = np.random.default_rng(0)
    lo, hi = np.clip(np.asarray(m.body.q_min), -np.pi, np.pi), np.clip(np.asarray(m.body.q_max), -np.pi, np.pi)

    def one(q, v):
        v_star = v + dt * forward_dynamics(m, q, v, tau=jnp.zeros(n))
        W = stiction.inverse_inertia(m, q)
        limit = nonlinearities.stribeck_level(m.nl, v)
        v1, F, exact = stiction.solve(W, v_star, limit, dt=dt)
        return v_star, v1, F, exact, W, limit, mass_matrix(m, q)

    f = jax.jit(jax.vmap(one))
    qs = rng.uniform(lo, hi, (64, n))
    vs = rng.uniform(-0.05, 0.05, (64, n)) * (rng.uniform(size=(64, n)) > 1 / 3)
    v_star, v1, F, exact, W, limit, M = (np.asarray(x) for x in f(jnp.asarray(qs), jnp.asarray(vs)))
    ke0 = 0.5 * np.einsum("bi,bij,bj->b", v_star, M, v_star)
    ke1 = 0.5 * np.einsum("bi,bij,bj->b", v1, M, v1)
    assert np.all(ke1 <= ke0 * (1 + 1e-12)), f"kinetic energy raised: max ratio {np.max(ke1 / ke0):.15f}"
    assert np.all(ke1[ke0 > 0] < ke0[ke0 > 0]), "friction removed no energy from a moving arm"
    assert exact.mean() > 0.9, f"active-set result taken in only {exact.mean():.0%} of the steps"
    assert np.all(np.abs(F) <= limit * (1 + 1e-12))
    for b in np.flatnonzero(exact):
        stuck = v1[b] == 0.0
        np.testing.assert_allclose(F[b][~stuck], limit[b][~stuck] * np.sign(v1[b][~stuck]), rtol=1e-12,
                                   err_msg=f"sliding joints' force, state {b}")
        ref = _box_qp(W[b], v_star[b], limit[b], dt)
        err = np.max(np.abs(v1[b] - ref)) / np.max(np.abs(v_star[b]))
        assert err < 1e-9, f"state {b}: |v⁺ − v⁺_QP| / |v*| = {err:.2e}"


# --- stick-slip ----------------------------------------------------------------------------------

def test_spring_driven_joint_sticks_and_slips_with_the_classic_cycle():
    """The classic stick-slip setup: the oil column is the spring (linear flow, no leakage, no
    relief, constant efficiency: torque rate k (v_d − v), k = η (4β_e/V_t) (DN)², v_d the valve
    flow's speed), static friction F_s, kinetic F_c (v_s → 0), no viscous damping. The joint
    sticks with exactly zero velocity until the spring reaches F_s, then slips for θ/ω
    (ω² = k/J, tan(θ/2) = −a/v_d, a = (F_s − F_c)/(Jω)) and sticks again at F_c + x(θ), the
    spring then needing (F_s − F_c − x(θ))/(k v_d) to break it away again (closed form of the
    slip phase: x(t) = (F_s − F_c) cos ωt + (k v_d/ω) sin ωt)."""
    m = locked_arm(1)
    hyd = m.hyd.replace(K_c=jnp.zeros(1), B_m=jnp.zeros(1))
    m = m.replace(hyd=hyd, nl=m.nl.replace(v_s=jnp.full(1, 1e-7)))
    opts = PlantOptions.ideal(friction=True, flow="linear")
    J = float(mass_matrix(m, jnp.zeros(1))[0, 0])
    DN = float(hyd.D[0] * hyd.N[0])
    k = float(hyd.eta[0] * 4 * hyd.beta_e[0] / hyd.V_t[0]) * DN**2
    F_s, F_c = float(m.nl.F_s[0]), float(m.nl.F_c[0])
    w = math.sqrt(k / J)
    a = (F_s - F_c) / (J * w)
    v_d = a / 4
    x_cmd = jnp.full(1, v_d * DN / float(hydraulics.null_flow_gain(hyd)[0]))
    s0 = PlantState(q=jnp.zeros(1), v=jnp.zeros(1), P_L=jnp.zeros(1), x_v=x_cmd)
    _, v = _simulate(m, opts, s0, x_cmd, 3000)
    v = np.asarray(v[:, 0])
    stuck = v == 0.0
    edges = np.flatnonzero(np.diff(stuck.astype(int)))
    starts, ends = edges[1::2] + 1, edges[2::2] + 1  # stick phases after the first (from zero spring force)
    n_full = min(len(starts), len(ends))
    assert n_full >= 5, f"{n_full} stick phases in 3 s"
    stick_len = (ends[:n_full] - starts[:n_full]) * L
    slip_len = (starts[1:n_full] - ends[:n_full - 1]) * L
    theta = 2 * math.pi - 2 * math.atan(a / v_d)
    x_end = (F_s - F_c) * math.cos(theta) + k * v_d / w * math.sin(theta)
    T_slip, T_stick = theta / w, (F_s - F_c - x_end) / (k * v_d)
    assert np.all(np.abs(slip_len - T_slip) <= 2 * L), (slip_len, T_slip)
    np.testing.assert_allclose(stick_len, T_stick, rtol=0.02, atol=2 * L, err_msg="stick phase duration")
    assert np.all(v >= 0), "the driven joint never moves backwards"


# --- gradients through the closed loop -----------------------------------------------------------

def test_closed_loop_gradient_with_sticking_friction_matches_central_differences():
    """Two-joint arm, 0.3 s of the joint motion from rest with sticking friction on (the joints
    start stuck, break away and stick again: about 60 % of the periods at rest):
    d(Σ e²)/d(m̄, ζ, ω_n) by reverse and forward mode against central differences (relative step
    1e-6). The discrete loop is continuous and piecewise smooth in the gains (how far a joint
    breaks away is continuous in what pushes it), so the differences agree wherever no stick/slip
    switch falls between ±h, as here."""
    from hydrojax.controllers import Gains
    from hydrojax.rollout import rollout

    case = two_joint_case(300, plant=STICK)
    rcfg = case.rcfg

    def loss(g):
        tr = rollout(case.model, g, case.ref.q_d, rcfg)
        return jnp.sum(jnp.square(tr.q - case.ref.q_d[1:])) / L

    def flat_loss(x):
        return loss(Gains(*jnp.split(x, 3)))

    x0 = jnp.concatenate(list(case.gains))
    f = jax.jit(flat_loss)
    rev = np.asarray(jax.jit(jax.grad(flat_loss))(x0))
    fwd = np.asarray(jax.jit(jax.jacfwd(flat_loss))(x0))
    assert np.all(np.isfinite(rev))
    np.testing.assert_allclose(fwd, rev, rtol=1e-9, atol=1e-12 * np.abs(rev).max())
    traj = jax.jit(lambda g: rollout(case.model, g, case.ref.q_d, rcfg))(case.gains)
    stuck = np.asarray(traj.v) == 0.0
    assert stuck[:5].all() and stuck.mean() > 0.3 and not stuck.all(axis=0).any(), "the run sticks and slips"
    assert_gain_gradient_matches_fd(f, x0, rev, 2, rtol=1e-5)


def test_bad_friction_model_and_rk4_with_stick_are_clear_errors():
    with pytest.raises(ValueError, match="friction_model must be one of"):
        PlantOptions(friction_model="lugre")
    with pytest.raises(ValueError, match="rk4"):
        PlantOptions(friction=True, integrator="rk4")
    PlantOptions(friction=True, integrator="rk4", friction_model="smooth")  # the smooth model runs with RK4
    PlantOptions(integrator="rk4")  # friction off: no friction model involved
    RolloutConfig(plant=PlantOptions(friction=True))
