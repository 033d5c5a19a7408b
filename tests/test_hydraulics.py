"""Tests of hydrojax.hydraulics (paper eq. 1-5) and hydrojax.nonlinearities against closed forms.

Two actuators: joint 0 a rotary motor behind a 100:1 gear, joint 1 a cylinder (N = 1, D = area).
Gradient checks run in nondimensional variables (x_v / stroke, P_L / P_s, ...) so that the
finite-difference step of ``check_grads`` has a meaning in every argument.
"""

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from jax.test_util import check_grads  # noqa: E402

from hydrojax import hydraulics as hy  # noqa: E402
from hydrojax import nonlinearities as nl_  # noqa: E402
from hydrojax.types import Hydraulics, Nonlinearities  # noqa: E402

P_S = 210e5  # [Pa] supply
RHO = 870.0  # [kg/m³]
STROKE = 2e-4  # [m] spool stroke at the current limit: K_v · u_max
J_JOINT = np.array([50.0, 400.0])  # [kg m², kg] link inertia / moving mass felt at the joint


def make_hyd() -> Hydraulics:
    a = lambda *x: jnp.asarray(x, dtype=jnp.float64)  # noqa: E731
    return Hydraulics(
        P_s=jnp.asarray(P_S),
        rho=jnp.asarray(RHO),
        Cd_w=a(0.61 * 0.02, 0.61 * 0.02),  # [m] C_d · w, 20 mm of port width
        K_v=a(2e-5, 2e-5),  # [m/mA] 0.2 mm at 10 mA
        u_max=a(10.0, 10.0),  # [mA]
        tau_v=a(5e-3, 5e-3),  # [s]
        D=a(1.3e-5, 2e-3),  # [m³/rad] motor, [m²] piston area
        N=a(100.0, 1.0),
        eta=a(0.9, 0.95),
        J_m=a(1e-4, 5.0),  # [kg m²] rotor, [kg] piston
        V_t=a(1e-3, 1.5e-3),  # [m³]
        beta_e=a(1.4e9, 1.4e9),  # [Pa]
        C_tm=a(1e-12, 1e-12),  # [m³/(s Pa)]
        K_c=a(3e-12, 3e-12),  # [m³/(s Pa)]
        B_m=a(200.0, 2000.0),  # [N m s/rad, N s/m]
    )


def make_nl() -> Nonlinearities:
    a = lambda *x: jnp.asarray(x, dtype=jnp.float64)  # noqa: E731
    return Nonlinearities(
        dead_zone=a(0.3, 0.3),
        hysteresis=a(0.4, 0.4),
        threshold=a(0.05, 0.05),
        smooth_u=a(0.01, 0.01),
        F_c=a(50.0, 400.0),
        F_s=a(80.0, 600.0),
        v_s=a(0.01, 0.005),
        v_eps=a(1e-3, 5e-4),
        encoder_noise=a(0.0, 0.0),
    )


def joint_inertia(hyd):
    """(n,) total joint-side inertia: link + reflected rotor N² J_m."""
    return J_JOINT + hyd.N**2 * hyd.J_m


def relerr(a, b):
    return np.max(np.abs(np.asarray(a) - np.asarray(b)) / np.abs(np.asarray(b)))


# ---------------------------------------------------------------- blocked actuator (eq. 1 + 3)


def blocked_closed_form(hyd, x_v):
    """Root of Cd_w |x_v| sqrt((P_s − |P|)/ρ) = C_tm |P|, sign of x_v (stable quadratic form)."""
    a2 = (np.asarray(hyd.Cd_w) * np.abs(x_v)) ** 2 / RHO
    c2 = np.asarray(hyd.C_tm) ** 2
    # c2 P² + a2 P − a2 P_s = 0  ⇒  P = 2 a2 P_s / (a2 + sqrt(a2² + 4 c2 a2 P_s))
    P = 2.0 * a2 * P_S / (a2 + np.sqrt(a2 * a2 + 4.0 * c2 * a2 * P_S))
    return np.sign(x_v) * P


@pytest.mark.parametrize(
    "x_v", [np.array([3e-6, -1e-5]), np.array([1e-5, 4e-5]), np.array([-4e-5, 3e-6])]
)
def test_blocked_actuator_settles_at_closed_form_pressure(x_v):
    hyd = make_hyd().replace(K_c=make_hyd().C_tm)  # eq. 1 alone: no null leakage (K_c0 = K_c − C_tm = 0)
    x_v = jnp.asarray(x_v)
    dt, steps = 1e-3, 20000  # explicit Euler: its fixed point is the root of Ṗ_L = 0

    def step(P, _):
        return P + dt * hy.pressure_rate(hyd, x_v, P, jnp.zeros_like(P)), None

    P_end, _ = jax.jit(lambda P0: jax.lax.scan(step, P0, None, length=steps))(jnp.zeros(2))
    rate_end = hy.pressure_rate(hyd, x_v, P_end, jnp.zeros(2))
    assert np.all(np.abs(rate_end) * 1.0 < 1e-6 * P_S), f"not settled: Ṗ_L = {rate_end}"
    P_ref = blocked_closed_form(hyd, np.asarray(x_v))
    assert np.all(np.abs(P_ref) < P_S)
    assert relerr(P_end, P_ref) < 1e-6, f"blocked P_L {P_end} vs closed form {P_ref}"


# ------------------------------------------------------------- linearisation (eq. 2, 4)


@pytest.mark.parametrize("null_leak", [False, True])
def test_linear_and_nonlinear_agree_to_first_order_near_null(null_leak):
    """The linearised valve (eq. 4, K_c the total flow-pressure coefficient) is the nonlinear one's
    first order at null: with null leakage the nonlinear valve's K_c at null is the table's K_c
    (valve K_c0 + actuator C_tm); without (K_c = C_tm) it is C_tm."""
    hyd = make_hyd() if null_leak else make_hyd().replace(K_c=make_hyd().C_tm)
    hyd_lin = hyd
    # with null leakage the second-order terms scale with x_v/x_c (x_c ≈ 0.2 of the stroke here)
    errs, xis = [], ([0.02, 0.01, 0.005, 0.0025] if null_leak else [0.1, 0.05, 0.025, 0.0125])
    for xi in xis:
        x_v = xi * STROKE * jnp.array([1.0, -0.7])
        P_L = xi * P_S * jnp.array([0.5, 0.3])
        v = xi * jnp.array([0.05, -0.01])  # [rad/s, m/s]
        nonlin = hy.pressure_rate(hyd, x_v, P_L, v, flow="nonlinear")
        lin = hy.pressure_rate(hyd_lin, x_v, P_L, v, flow="linear")
        errs.append(relerr(nonlin, lin))
    errs = np.array(errs)
    ratios = errs[:-1] / errs[1:]
    assert errs[-1] < 1e-2, f"linear vs nonlinear Ṗ_L rel. difference {errs}"
    assert np.all((ratios > 1.8) & (ratios < 2.2)), f"rel. difference not O(x_v): {errs}, ratios {ratios}"
    # exactly at P_L = 0 the two flows coincide (up to the p_eps smoothing, (p_eps/P_s)²/4 = 2.5e-9)
    x_v = 0.3 * STROKE * jnp.array([1.0, -1.0])
    z = jnp.zeros(2)
    assert relerr(hy.pressure_rate(hyd, x_v, z, z), hy.pressure_rate(hyd_lin, x_v, z, z, "linear")) < 1e-8


@pytest.mark.parametrize(
    "x_v0, P_L0",
    [
        (np.array([6e-5, -1.1e-4]), np.array([4e6, -7e6])),
        (np.array([-3e-5, 1.5e-4]), np.array([9e6, -1.2e7])),
    ],
)
def test_valve_coefficients_match_central_differences(x_v0, P_L0):
    hyd = make_hyd()
    K_q, K_c = hy.valve_coefficients(hyd, jnp.asarray(x_v0), jnp.asarray(P_L0))
    hx, hp = 1e-6 * STROKE, 1e-6 * P_S
    Q = lambda x, p: np.asarray(hy.valve_flow(hyd, jnp.asarray(x), jnp.asarray(p)))  # noqa: E731
    K_q_fd = (Q(x_v0 + hx, P_L0) - Q(x_v0 - hx, P_L0)) / (2 * hx)
    K_c_fd = -(Q(x_v0, P_L0 + hp) - Q(x_v0, P_L0 - hp)) / (2 * hp)
    assert relerr(K_q, K_q_fd) < 1e-6, f"K_q {K_q} vs finite differences {K_q_fd}"
    assert relerr(K_c, K_c_fd) < 1e-6, f"K_c {K_c} vs finite differences {K_c_fd}"
    assert np.all(np.asarray(K_q) > 0) and np.all(np.asarray(K_c) > 0)


def test_valve_coefficients_at_null_point():
    hyd = make_hyd()
    K_q, K_c = hy.valve_coefficients(hyd, jnp.zeros(2), jnp.zeros(2))
    np.testing.assert_allclose(K_q, np.asarray(hyd.Cd_w) * np.sqrt(P_S / RHO), rtol=1e-14)
    np.testing.assert_allclose(hy.null_flow_gain(hyd), K_q, rtol=1e-14)
    # the valve's null leakage: the table's K_c less the actuator's leakage C_tm
    np.testing.assert_allclose(K_c, np.asarray(hyd.K_c) - np.asarray(hyd.C_tm), rtol=1e-14)
    K_q, K_c = hy.valve_coefficients(hyd.replace(K_c=hyd.C_tm), jnp.zeros(2), jnp.zeros(2))
    np.testing.assert_array_equal(K_c, 0.0)


@pytest.mark.parametrize("P_frac", [0.0, 0.3, -0.6])
def test_null_leakage_coefficient_against_finite_differences(P_frac):
    """K_c = −∂Q_L/∂P_L of the nonlinear valve by central differences, at null and across the
    opening where the leakage path closes (x/x_c from 0 to 30): it starts at the table's valve
    part K_c − C_tm and ends at the orifice's own C_d w |x_v| / (2 sqrt(ρ ΔP)), within 1 % beyond
    x/x_c = 30 (the leakage left, 1/(1 + 900), is 0.1 % of K_c0)."""
    hyd = make_hyd()
    K_c0, x_c = (np.asarray(a) for a in hy.null_leakage(hyd))
    P0 = P_frac * P_S * np.ones(2)
    Q = lambda x, p: np.asarray(hy.valve_flow(hyd, jnp.asarray(x), jnp.asarray(p)))  # noqa: E731
    hp = 1e-6 * P_S
    for r in (0.0, 0.5, 1.0, 3.0, 30.0):
        x0 = r * x_c * np.array([1.0, -1.0]) if r else np.zeros(2)
        fd = -(Q(x0, P0 + hp) - Q(x0, P0 - hp)) / (2 * hp)
        _, K_c = hy.valve_coefficients(hyd, jnp.asarray(x0), jnp.asarray(P0))
        if r == 0.0 and P_frac == 0.0:
            np.testing.assert_allclose(fd, K_c0, rtol=1e-6)
        if abs(r) >= 1.0:  # away from the smooth sign's corner (x_eps ≪ x_c): the closed form holds
            assert relerr(K_c, fd) < 1e-5, f"x/x_c = {r}: K_c {K_c} vs finite differences {fd}"
        if r == 30.0:
            dP = P_S - np.sign(x0) * P0
            orifice = np.asarray(hyd.Cd_w) * np.abs(x0) / (2 * np.sqrt(RHO * dP))
            assert relerr(fd, orifice) < 1e-2, f"far from null {fd} vs the orifice's {orifice}"


# -------------------------------------------------------------- hydraulic natural frequency


def test_natural_frequency_matches_jacobian_eigenvalues():
    hyd = make_hyd()
    J = joint_inertia(hyd)

    def f(s):  # single-joint plants side by side: s = [v (n), P_L (n)], blocked valve x_v = 0
        v, P = s[:2], s[2:]
        a = (hy.actuator_torque(hyd, P) - hyd.B_m * v) / J
        return jnp.concatenate([a, hy.pressure_rate(hyd, jnp.zeros(2), P, v)])

    A = np.asarray(jax.jacfwd(f)(jnp.zeros(4)))
    w_h = np.asarray(hy.natural_frequency(hyd, J))
    for i in range(2):
        Ai = A[np.ix_([i, 2 + i], [i, 2 + i])]
        assert np.allclose(A[np.ix_([i, 2 + i], [1 - i, 3 - i])], 0.0)  # decoupled joints
        lam = np.linalg.eigvals(Ai)
        assert np.all(np.abs(lam.imag) > 0), f"joint {i}: not underdamped, eigenvalues {lam}"
        w_undamped = np.sqrt(np.prod(np.abs(lam)))
        w_damped = np.max(lam.imag)
        assert abs(w_undamped / w_h[i] - 1) < 0.01, f"joint {i}: |λ| {w_undamped} vs ω_h {w_h[i]}"
        assert abs(w_damped / w_h[i] - 1) < 0.03, f"joint {i}: Im λ {w_damped} vs ω_h {w_h[i]}"
    # the η-free form of MODEL.md differs by sqrt(η)
    np.testing.assert_allclose(
        hy.natural_frequency(hyd, J, include_eta=False) * np.sqrt(np.asarray(hyd.eta)), w_h, rtol=1e-14
    )


# ----------------------------------------------------------------------- sign conventions


@pytest.mark.parametrize("sgn", [1.0, -1.0])
def test_sign_chain_current_to_acceleration(sgn):
    hyd = make_hyd()
    J = joint_inertia(hyd)
    u = sgn * jnp.array([2.0, 3.0])  # [mA]
    x_v = hyd.K_v * hy.saturate_current(hyd, u)
    z = jnp.zeros(2)
    Q = hy.valve_flow(hyd, x_v, z)
    assert np.all(sgn * np.asarray(x_v) > 0) and np.all(sgn * np.asarray(Q) > 0)
    for flow in ("nonlinear", "linear"):
        assert np.all(sgn * np.asarray(hy.pressure_rate(hyd, x_v, z, z, flow)) > 0), flow
    P, v = z, z
    for _ in range(50):  # 5 ms of blocked-then-released joint, semi-implicit Euler
        P = P + 1e-4 * hy.pressure_rate(hyd, x_v, P, v)
        a = (hy.actuator_torque(hyd, P) - hyd.B_m * v) / J
        v = v + 1e-4 * a
    assert np.all(sgn * np.asarray(P) > 0)
    assert np.all(sgn * np.asarray(hy.actuator_torque(hyd, P)) > 0)
    assert np.all(sgn * np.asarray(hy.actuator_torque(hyd, P) / J) > 0)
    assert np.all(sgn * np.asarray(v) > 0)
    # swept flow of a positive joint speed lowers P_L
    assert np.all(np.asarray(hy.pressure_rate(hyd, z, z, jnp.full(2, sgn))) * sgn < 0)


def test_saturation_and_spool_lag():
    hyd = make_hyd()
    np.testing.assert_array_equal(hy.saturate_current(hyd, jnp.array([25.0, -11.0])), [10.0, -10.0])
    np.testing.assert_array_equal(hy.saturate_current(hyd, jnp.array([3.0, -9.0])), [3.0, -9.0])
    np.testing.assert_allclose(
        hy.spool_rate(hyd, jnp.array([1e-5, 0.0]), jnp.array([2e-5, -1e-5])), [2e-3, -2e-3], rtol=1e-14
    )
    np.testing.assert_allclose(hy.actuator_torque(hyd, jnp.full(2, 1e7)), [0.9 * 100 * 1.3e-5 * 1e7, 0.95 * 2e-3 * 1e7])


# ----------------------------------------------------------------------------- no NaN


_NAN_FNS = {
    "valve_flow": lambda hyd, x, p, v: hy.valve_flow(hyd, x, p),
    "pressure_rate/nonlinear": lambda hyd, x, p, v: hy.pressure_rate(hyd, x, p, v, "nonlinear"),
    "pressure_rate/linear": lambda hyd, x, p, v: hy.pressure_rate(hyd, x, p, v, "linear"),
    "valve_coefficients": lambda hyd, x, p, v: jnp.stack(hy.valve_coefficients(hyd, x, p)),
}


@jax.jit
def _values_and_derivatives(hyd, x_v, P_L, v):
    """name -> [value, grad of the sum wrt (hyd, x_v, P_L), jacfwd and jacrev wrt (x_v, P_L)]."""
    out = {}
    for name, f in _NAN_FNS.items():
        out[name] = [
            f(hyd, x_v, P_L, v),
            jax.grad(lambda *a: jnp.sum(f(*a)), argnums=(0, 1, 2))(hyd, x_v, P_L, v),
            jax.jacfwd(f, argnums=(1, 2))(hyd, x_v, P_L, v),
            jax.jacrev(f, argnums=(1, 2))(hyd, x_v, P_L, v),
        ]
    return out


@pytest.mark.parametrize("x_frac", [0.0, 0.5, -0.5, 1e-6])
@pytest.mark.parametrize("p_frac", [0.0, 1.0, -1.0, 1.2, -1.2])
def test_values_and_gradients_finite_everywhere(x_frac, p_frac):
    hyd = make_hyd()
    x_v = jnp.full(2, x_frac * STROKE)
    P_L = jnp.full(2, p_frac * P_S)
    v = jnp.array([0.01, -0.02])
    out = _values_and_derivatives(hyd, x_v, P_L, v)
    for name, results in out.items():
        for what, r in zip(("value", "grad", "jacfwd", "jacrev"), results):
            for leaf in jax.tree_util.tree_leaves(r):
                assert np.all(np.isfinite(leaf)), f"{name} {what} at x_v={x_frac}·stroke, P_L={p_frac}·P_s"
    if abs(p_frac) > 1 and abs(x_frac) > 0.1:  # beyond supply the flow reverses (pushes P_L back)
        Q = hy.valve_flow(hyd, x_v, P_L)
        if np.sign(x_frac) == np.sign(p_frac):
            assert np.all(np.sign(np.asarray(Q)) == -np.sign(x_frac))


# ------------------------------------------------------------------------ check_grads


X_SCALE = jnp.array([STROKE, STROKE])
V_SCALE = jnp.array([0.3, 0.2])  # [rad/s, m/s]


def _nd_flow(hyd):
    Q0 = hyd.Cd_w * STROKE * jnp.sqrt(hyd.P_s / hyd.rho)
    return lambda xs, ps: hy.valve_flow(hyd, xs * X_SCALE, ps * hyd.P_s) / Q0


def _nd_rate(hyd, flow):
    R0 = 4 * hyd.beta_e / hyd.V_t * hyd.Cd_w * STROKE * jnp.sqrt(hyd.P_s / hyd.rho) / hyd.P_s
    return lambda xs, ps, vs: hy.pressure_rate(hyd, xs * X_SCALE, ps * hyd.P_s, vs * V_SCALE, flow) / (hyd.P_s * R0)


GENERIC = (jnp.array([0.3, -0.45]), jnp.array([0.2, -0.6]))
AT_ZERO = (jnp.array([0.0, 0.0]), jnp.array([0.3, -0.5]))


@pytest.mark.parametrize("point", [GENERIC, AT_ZERO, (jnp.array([0.4, -0.2]), jnp.array([1.0, -1.0]))],
                         ids=["generic", "x_v=0", "P_L=P_s"])
def test_check_grads_valve_flow(point):
    # FD step far below the smoothing widths x_eps/stroke = 1e-3, p_eps/P_s = 1e-4
    check_grads(_nd_flow(make_hyd()), point, order=1, modes=["fwd", "rev"], eps=1e-7)


@pytest.mark.parametrize("flow", ["nonlinear", "linear"])
@pytest.mark.parametrize("point", [GENERIC, AT_ZERO], ids=["generic", "x_v=0"])
def test_check_grads_pressure_rate(flow, point):
    args = point + (jnp.array([0.4, -0.7]),)
    check_grads(_nd_rate(make_hyd(), flow), args, order=1, modes=["fwd", "rev"], eps=1e-7)


def test_check_grads_params():
    """Gradients with respect to the physical parameters (Monte Carlo / identification)."""
    hyd = make_hyd()
    x_v, P_L, v = 0.3 * X_SCALE, jnp.array([0.2, -0.6]) * P_S, jnp.array([0.1, -0.05])

    def f(logs):  # log-scaled Cd_w, C_tm, beta_e, V_t
        h = hyd.replace(Cd_w=hyd.Cd_w * jnp.exp(logs[0]), C_tm=hyd.C_tm * jnp.exp(logs[1]),
                        beta_e=hyd.beta_e * jnp.exp(logs[2]), V_t=hyd.V_t * jnp.exp(logs[3]))
        return hy.pressure_rate(h, x_v, P_L, v) / P_S

    check_grads(f, (jnp.zeros(4),), order=1, modes=["fwd", "rev"])


@pytest.mark.parametrize("u", [jnp.array([1.3, -0.2, 0.31, 0.0]), jnp.array([-0.7, 0.05, -0.29, 2.0])])
def test_check_grads_dead_zone_and_play(u):
    w = jnp.full(4, 0.3)
    s = jnp.full(4, 0.05)
    check_grads(nl_.dead_zone, (u, w, s), order=1, modes=["fwd", "rev"])
    y_prev = jnp.array([0.9, 0.1, -0.1, 0.0])
    check_grads(nl_.play, (u, y_prev, w, s), order=1, modes=["fwd", "rev"])


@pytest.mark.parametrize("vn", [jnp.array([0.5, -2.0]), jnp.array([0.0, 0.0]), jnp.array([0.05, -0.1])])
def test_check_grads_friction(vn):
    nl = make_nl()

    def f(vn, F_c, F_s, v_s, v_eps):
        p = nl.replace(F_c=F_c, F_s=F_s, v_s=v_s, v_eps=v_eps)
        return nl_.friction(p, vn * nl.v_s) / nl.F_s

    check_grads(f, (vn, nl.F_c, nl.F_s, nl.v_s, nl.v_eps), order=1, modes=["fwd", "rev"], eps=1e-6)


# ------------------------------------------------------------------------- holding state


@pytest.mark.parametrize("tau", [np.array([3000.0, -8000.0]), np.array([-15000.0, 30000.0]), np.array([20.0, -50.0])])
def test_holding_state_is_an_equilibrium(tau):
    hyd = make_hyd()
    P_L, x_v = jax.jit(hy.holding_state)(hyd, jnp.asarray(tau))
    assert np.all(np.abs(np.asarray(P_L)) < P_S)
    assert relerr(hy.actuator_torque(hyd, P_L), tau) < 1e-12
    assert np.all(np.sign(np.asarray(x_v)) == np.sign(tau))
    rate = hy.pressure_rate(hyd, x_v, P_L, jnp.zeros(2))
    leak_rate = 4 * hyd.beta_e / hyd.V_t * hyd.C_tm * P_L  # each of the balanced terms
    assert np.all(np.abs(rate) < 1e-9 * np.abs(leak_rate)), f"Ṗ_L at hold {rate} vs leakage term {leak_rate}"
    # independent check with the exact (unsmoothed) eq. 1 less the null leakage K_c0 P_L/(1 + (x_v/x_c)²),
    # K_c0 = K_c − C_tm, x_c = 2 K_c0 sqrt(ρ P_s)/C_d w: the opening balances the actuator's leakage
    K_c0 = np.asarray(hyd.K_c) - np.asarray(hyd.C_tm)
    x_c = 2 * K_c0 * np.sqrt(RHO * P_S) / np.asarray(hyd.Cd_w)
    # (relative to the orifice flow, which the smooth sign perturbs)
    Q_exact = np.asarray(hyd.Cd_w) * x_v * np.sqrt((P_S - np.abs(P_L)) / RHO)
    tol = 1e-7 if np.all(np.abs(x_v) > 12 * 1e-3 * STROKE) else 1e-3  # smooth-sign zone |x_v| ≲ x_eps
    assert relerr(Q_exact, np.asarray(hyd.C_tm) * P_L + K_c0 * P_L / (1 + (np.asarray(x_v) / x_c) ** 2)) < tol
    assert np.all(np.isfinite(jax.jit(jax.jacfwd(lambda t: hy.holding_state(hyd, t)[1]))(jnp.asarray(tau))))


# --------------------------------------------------------------------------- nonlinearities


def test_dead_zone_shape():
    w, s = 0.5, 1e-3
    u = jnp.linspace(-3.0, 3.0, 601)
    y = np.asarray(nl_.dead_zone(u, w, s))
    un = np.asarray(u)
    out = np.abs(un) > w + 20 * s
    ins = np.abs(un) < w - 20 * s
    np.testing.assert_allclose(y[out], un[out] - w * np.sign(un[out]), atol=1e-10)
    np.testing.assert_allclose(y[ins], 0.0, atol=1e-10)
    np.testing.assert_allclose(np.abs(y[np.isclose(np.abs(un), w)]), s * np.log(2.0), rtol=1e-6)
    # width 0: the identity, up to rounding
    np.testing.assert_allclose(nl_.dead_zone(u, 0.0, 0.05), u, atol=1e-14)


def test_play_triangle_wave_loop_width():
    r, s, du = 0.2, 1e-3, 0.01  # [mA]; du ≥ the corner h = min(s, r/2): the lag is exactly r
    up = np.arange(0.0, 1.0 + du / 2, du)
    tri = np.concatenate([up, up[::-1][1:] , -up[1:], -up[::-1][1:], up[1:]])  # 0 → 1 → −1 → 1
    tri = np.concatenate([tri, tri[1:]])

    def step(y, u):
        y = nl_.play(u, y, r, s)
        return y, y

    _, y = jax.lax.scan(step, jnp.asarray(0.0), jnp.asarray(tri))
    y = np.asarray(y)
    dtri = np.diff(tri, prepend=0.0)
    k = np.arange(tri.size)
    # well inside a branch (more than 2r past a turn): output lags the input by r
    last_turn = np.maximum.accumulate(np.where(np.r_[True, np.sign(dtri[1:]) != np.sign(dtri[:-1])], k, 0))
    settled = (np.abs(tri - tri[last_turn]) > 2 * r + 2 * du) & (k > up.size)
    rising, falling = settled & (dtri > 0), settled & (dtri < 0)
    assert rising.sum() > 50 and falling.sum() > 50
    np.testing.assert_allclose(tri[rising] - y[rising], r, atol=1e-9)
    np.testing.assert_allclose(y[falling] - tri[falling], r, atol=1e-9)
    # loop width: horizontal distance between the branches at equal output = sum of the two lags
    y_star = 0.3
    sel_r = rising & (y > 0) & (y < 0.7)
    sel_f = falling & (y > 0) & (y < 0.7)
    order_f = np.argsort(y[sel_f])
    width = np.interp(y_star, y[sel_r], tri[sel_r]) - np.interp(y_star, y[sel_f][order_f], tri[sel_f][order_f])
    np.testing.assert_allclose(width, 2 * r, atol=1e-6)
    # at a turn the output holds still for 2r of input travel
    assert np.max(np.abs(y)) < 1.0 - r + 1e-6


def _valve_hysteresis_response(u, H, T, plays=4, s=1e-4):
    """Output of the valve's Prandtl–Ishlinskii hysteresis (data-sheet H, T [mA]) along u (K,)."""
    radii = nl_.hysteresis_radii(jnp.asarray([H]), jnp.asarray([T]), plays)
    step = lambda m, uk: (lambda y, m: (m, y[0]))(*nl_.hysteresis(uk[None], m, radii, jnp.asarray([s])))  # noqa: E731
    _, y = jax.lax.scan(step, jnp.zeros((plays, 1)), jnp.asarray(u))
    return np.asarray(y)


@pytest.mark.parametrize("H,T", [(0.3, 0.05), (0.1, 0.02), (0.2, 0.2)])
def test_valve_hysteresis_has_the_data_sheet_numbers(H, T):
    """Cycled slowly over ± rated current (10 mA), the rising and falling branches lie exactly H
    apart at equal output (data sheets' hysteresis: the full loop width); after a reversal the
    output holds until the input has moved T, and moves once it has moved more (threshold)."""
    du = 1e-3
    up = np.arange(-10.0, 10.0 + du / 2, du)
    u = np.concatenate([up, up[::-1][1:], up[1:]])  # −10 → 10 → −10 → 10 mA
    y = _valve_hysteresis_response(u, H, T)
    K = up.size
    rise, fall = slice(2 * K - 2, 3 * K - 2), slice(K - 1, 2 * K - 1)
    yr, ur = y[rise], u[rise]
    yf, uf = y[fall][::-1], u[fall][::-1]  # increasing u
    for y_star in (-5.0, 0.0, 3.0):
        width = np.interp(y_star, yf, uf) - np.interp(y_star, yr, ur)
        np.testing.assert_allclose(-width, H, atol=2 * du)
    # threshold: reverse at +10 mA (index K − 1) and step down in increments of du
    top = y[K - 1]
    moved = np.flatnonzero(np.abs(y[K - 1:2 * K - 1] - top) > 1e-9)[0] * du
    np.testing.assert_allclose(moved, T, atol=2 * du)


def test_valve_hysteresis_minor_loops_are_narrower():
    """A small cycle (± 0.05 mA around 1 mA) sees only the plays narrower than it: its loop is
    narrower than the full-scale hysteresis H (the torque motor's minor loops), and a single play
    (T = H) has none at this amplitude (it holds: the cycle is inside its band)."""
    H, T, a = 0.3, 0.02, 0.05
    th = np.linspace(0, 6 * np.pi, 6001)
    u = np.concatenate([np.linspace(0, 1.0, 1001), 1.0 + a * np.sin(th)])
    y = _valve_hysteresis_response(u, H, T)[-2000:]
    assert 0.2 * a < y.max() - y.min() < 2 * a
    single = _valve_hysteresis_response(u, H, H)[-2000:]
    assert single.max() - single.min() < 1e-4 * a  # holds (up to where the sampled peaks fall)


def test_valve_hysteresis_single_play_and_identity():
    """T = H is one play of half-width H/2; H = T = 0 is the identity."""
    u = np.concatenate([np.linspace(0, 2, 200), np.linspace(2, -1, 300)])
    y = _valve_hysteresis_response(u, 0.4, 0.4)
    ref = np.asarray(jax.lax.scan(lambda m, uk: (nl_.play(uk, m, 0.2, 1e-4),) * 2, jnp.asarray(0.0), jnp.asarray(u))[1])
    np.testing.assert_allclose(y, ref, atol=1e-12)
    np.testing.assert_allclose(_valve_hysteresis_response(u, 0.0, 0.0), u, atol=1e-12)


def test_play_slow_input_smoothing_residual():
    """On a branch driven at du per call the lag is r for du ≥ h and r − (√h − √du)² below
    (documented closed form; h = min(s, r/2) = s here)."""
    r, s = 0.2, 0.01
    for du in (0.02, 0.005, 0.001):
        u = jnp.arange(0.0, 1.0, du)
        _, y = jax.lax.scan(lambda y, u: (nl_.play(u, y, r, s),) * 2, jnp.asarray(0.0), u)
        lag = float(u[-1] - y[-1])
        expect = r if du >= s else r - (np.sqrt(s) - np.sqrt(du)) ** 2
        np.testing.assert_allclose(lag, expect, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("r", [0.15, 0.3, 0.02])
def test_play_holds_inside_its_band(r):
    """A real play holds its output while the input stays inside the band, however long: with
    s = 0.05 mA and r = 0.15, 0.3 and 0.02 mA (plays of the width of a valve's hysteresis) an input held
    half-way into the band for 10 000 periods leaves the output where it was. (A softplus play
    of the same s followed it half-way within 5 periods at r = 0.15.) Width 0 is the identity."""
    s = 0.05
    u = jnp.full(10_000, r / 2)
    _, y = jax.lax.scan(lambda y, u: (nl_.play(u, y, r, s),) * 2, jnp.asarray(0.0), u)
    assert float(jnp.max(jnp.abs(y))) == 0.0
    # past the band the output follows at the lag r (the input beyond the corner)
    y1 = nl_.play(jnp.asarray(r + 0.5), jnp.asarray(0.0), r, s)
    np.testing.assert_allclose(float(y1), 0.5, atol=1e-15)
    uu = jnp.linspace(-1.0, 1.0, 41)
    np.testing.assert_allclose(nl_.play(uu, jnp.zeros(41), 0.0, s), uu, atol=1e-15)


def test_friction_shape():
    nl = make_nl()
    v = jnp.array([1.0, -1.0])  # ≫ v_s: Coulomb level, opposing motion sign
    np.testing.assert_allclose(nl_.friction(nl, v), np.asarray(nl.F_c) * np.array([1, -1]), rtol=1e-12)
    np.testing.assert_array_equal(nl_.friction(nl, jnp.zeros(2)), 0.0)
    v = 20 * nl.v_eps * jnp.array([1.0, -1.0])  # v_eps ≪ v ≪ v_s would be near F_s
    ref = (nl.F_c + (nl.F_s - nl.F_c) * np.exp(-((v / nl.v_s) ** 2))) * np.tanh(v / nl.v_eps)
    np.testing.assert_allclose(nl_.friction(nl, v), ref, rtol=1e-12)
    assert np.all(np.asarray(nl_.friction(nl, v)) * np.sign(v) > np.asarray(nl.F_c))
