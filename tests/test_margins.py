"""Loop margins (``hydrojax.analysis.margins``) against independent references: the closed forms of a
hand-built discrete loop (a valve-driven joint: position the integral of the flow through a
first-order spool lag, the TDC-PID of eq. 7 written out), the closed loop's eigenvalues at the
margins, the Schur complement of the MIMO loop, and central differences of the smooth margins."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.linalg import expm
from scipy.optimize import brentq, minimize_scalar

from cases import circle_case, two_joint_case
from hydrojax.analysis import margins, response, smooth_margins, stability
from hydrojax.controllers import Gains
from hydrojax.task import revolutions_for

# --- a single linear joint, by hand -----------------------------------------------------------------

L = 1e-3  # [s]
TAU = 1.0 / (2 * np.pi * 30.0)  # [s] spool lag: a 30 Hz first-order valve
K_PLANT = 0.09  # [rad/s per mA] speed per valve current at steady state (flow gain × spool gain / displacement)
M_BAR, ZETA, OMEGA_N = 1e-3, 1.0, 20.0  # TDC gains: m̄ [mA/(rad/s²)], ζ, ω_n [rad/s]


def joint_loop(m_bar=M_BAR, zeta=ZETA, omega_n=OMEGA_N):
    """The loop cut at the valve input, states (q, x_v, u(k−1), e(k−1), e(k−2), e(k−3)): the plant
    q' = x_v, x_v' = (K u − x_v)/τ with u held over L (zero-order hold, exact by expm), and
    eq. 7: u_k = u(k−1) + m̄ [(e1 − 2e2 + e3)/L² + 2ζω_n (e1 − e2)/L + ω_n² e1], e_k = −q_k."""
    Ac = np.array([[0.0, 1.0], [0.0, -1.0 / TAU]])
    Bc = np.array([[0.0], [K_PLANT / TAU]])
    E = expm(np.block([[Ac, Bc], [np.zeros((1, 3))]]) * L)
    Ad, Bd = E[:2, :2], E[:2, 2:]
    c = np.array([0.0, 0.0, 1.0, m_bar * (1 / L**2 + 2 * zeta * omega_n / L + omega_n**2),
                  m_bar * (-2 / L**2 - 2 * zeta * omega_n / L), m_bar / L**2])
    A = np.zeros((6, 6))
    A[:2, :2] = Ad
    A[2] = c  # u(k−1)′ = u_k
    A[3, 0] = -1.0  # e(k−1)′ = e_k = −q_k
    A[4, 3] = A[5, 4] = 1.0  # the shift
    B = np.zeros((6, 1))
    B[:2] = Bd
    return response.InputLoop(jnp.asarray(A), jnp.asarray(B), jnp.asarray(c[None, :]))


def closed_form_L(z, m_bar=M_BAR, zeta=ZETA, omega_n=OMEGA_N):
    """L(z) = C(z) P(z) (negative feedback) by formula: the ZOH equivalent of K/(s(τs + 1)),
    P(z) = K [(L − τ(1−a)) z + τ(1−a) − aL] / ((z − 1)(z − a)), a = e^{−L/τ}, and eq. 7 as a
    transfer function from e to u with its one sample of delay,
    C(z) = m̄ z⁻¹ [(1 − z⁻¹)²/L² + 2ζω_n (1 − z⁻¹)/L + ω_n²] / (1 − z⁻¹)."""
    a = np.exp(-L / TAU)
    P = K_PLANT * ((L - TAU * (1 - a)) * z + TAU * (1 - a) - a * L) / ((z - 1) * (z - a))
    w = 1 / z
    C = m_bar * w * ((1 - w) ** 2 / L**2 + 2 * zeta * omega_n * (1 - w) / L + omega_n**2) / (1 - w)
    return C * P


def _z(f):
    return np.exp(1j * 2 * np.pi * f * L)


@pytest.fixture(scope="module")
def joint():
    loop = joint_loop()
    batch = jax.tree.map(lambda x: x[None], loop)
    return loop, margins.report(batch, L)


def test_frequency_response_equals_the_closed_form():
    loop = joint_loop()
    f = response.frequency_grid(L, per_decade=40)
    Lj = np.asarray(response.loop_at_a_time(response.frequency_response(response.balanced(loop), f, L)))[:, 0]
    ref = closed_form_L(_z(f))
    err = np.max(np.abs(Lj - ref) / np.abs(ref))
    assert err < 1e-8, f"max relative error of L(e^(iwL)) against the closed form: {err:.2e}"


def test_single_joint_margins_equal_the_closed_form(joint):
    """Crossovers of the closed form on a dense grid of its own, refined by Brent's method."""
    _, rep = joint
    m = rep["worst"]["joints"]["J1"]
    f = np.geomspace(1e-3, 0.5 / L * (1 - 1e-9), 200_001)
    Lf = closed_form_L(_z(f))
    # gain crossover |L| = 1
    g = np.log(np.abs(Lf))
    (i,) = np.flatnonzero(np.sign(g[:-1]) != np.sign(g[1:]))
    fc = brentq(lambda x: np.log(abs(closed_form_L(_z(x)))), f[i], f[i + 1], xtol=1e-14, rtol=1e-14)
    pm = 180 + np.degrees(np.angle(closed_form_L(_z(fc))))
    # phase crossover arg L = −180°: Im L changes sign with Re L < 0
    h = Lf.imag
    idx = [k for k in np.flatnonzero(np.sign(h[:-1]) != np.sign(h[1:])) if Lf.real[k] < 0]
    assert len(idx) == 1, f"the hand-built loop has one phase crossover, found {len(idx)}"
    fp = brentq(lambda x: closed_form_L(_z(x)).imag, f[idx[0]], f[idx[0] + 1], xtol=1e-14, rtol=1e-14)
    gm = -20 * np.log10(abs(closed_form_L(_z(fp))))
    # the disk margin: 1 / max |1/(1 + L) − 1/2|
    d = np.abs(1 / (1 + Lf) - 0.5)
    k = int(np.argmax(d))
    r = minimize_scalar(lambda x: -abs(1 / (1 + closed_form_L(_z(np.exp(x)))) - 0.5),
                        bounds=(np.log(f[k - 1]), np.log(f[k + 1])), method="bounded", options={"xatol": 1e-12})
    alpha = 1 / max(-r.fun, d[k])
    assert rep["all_stable"]
    np.testing.assert_allclose(m["fc_hz"], fc, rtol=1e-7, err_msg="gain crossover [Hz]")
    np.testing.assert_allclose(m["pm_deg"], pm, rtol=1e-7, err_msg="phase margin [deg]")
    np.testing.assert_allclose(m["gm_f_hz"], fp, rtol=1e-7, err_msg="phase crossover [Hz]")
    np.testing.assert_allclose(m["gm_db"], gm, rtol=1e-7, err_msg="gain margin [dB]")
    assert m["gm_reduction_db"] is None and len(m["gain_crossovers"]) == 1
    np.testing.assert_allclose(m["disk_margin"], alpha, rtol=1e-7, err_msg="loop-at-a-time disk margin")
    # one loop: the MIMO disk margin is the loop's (μ of a scalar is its modulus)
    np.testing.assert_allclose(rep["disk_margin"][0], alpha, rtol=1e-7, err_msg="MIMO disk margin, one loop")
    lo, hi = m["disk_gain_db"]
    np.testing.assert_allclose(hi, 20 * np.log10((2 + alpha) / (2 - alpha)), rtol=1e-12)
    np.testing.assert_allclose(m["disk_phase_deg"], np.degrees(2 * np.arctan(alpha / 2)), rtol=1e-12)
    # the case is the one the delay test needs: a crossover far below the Nyquist frequency
    assert 0.5 < fc < 2 and 20 < pm < 60 and gm > 6, (fc, pm, gm)


def _rho(A):
    return np.max(np.abs(np.linalg.eigvals(A)))


def _with_delay(loop, d, k=1.0):
    """The closed loop with d samples of delay (a FIFO) between controller and valve and the gain k."""
    A, B, C = (np.asarray(x) for x in loop)
    m = A.shape[0]
    M = np.zeros((m + d, m + d))
    M[:m, :m] = A
    if d == 0:
        M[:m, :m] += k * B @ C
        return M
    M[:m, m] = k * B[:, 0]
    for i in range(d - 1):
        M[m + i, m + i + 1] = 1.0
    M[m + d - 1, :m] = C[0]
    return M


def test_gain_margin_puts_an_eigenvalue_on_the_unit_circle(joint):
    loop, rep = joint
    gm = rep["worst"]["joints"]["J1"]["gm_db"]
    k = 10 ** (gm / 20)
    assert _rho(_with_delay(loop, 0)) < 1
    assert abs(_rho(_with_delay(loop, 0, k)) - 1) < 0.02, _rho(_with_delay(loop, 0, k))
    # and it is the first: 0.9 of the factor is stable, 1.1 of it is not
    assert _rho(_with_delay(loop, 0, 0.9 * k)) < 1 < _rho(_with_delay(loop, 0, 1.1 * k))
    lam = np.linalg.eigvals(_with_delay(loop, 0, k))
    i = np.argmin(np.abs(np.abs(lam) - 1))
    np.testing.assert_allclose(abs(np.angle(lam[i])) / (2 * np.pi * L), rep["worst"]["joints"]["J1"]["gm_f_hz"],
                               rtol=0.02, err_msg="the marginal eigenvalue's frequency is the phase crossover's")


def test_phase_margin_as_a_delay_puts_an_eigenvalue_on_the_unit_circle(joint):
    loop, rep = joint
    m = rep["worst"]["joints"]["J1"]
    wc = 2 * np.pi * m["fc_hz"]
    d_exact = np.radians(m["pm_deg"]) / (wc * L)  # [samples]
    d = int(round(d_exact))
    assert d > 20, f"the case should allow many samples of delay, got {d_exact:.1f}"
    lam = np.linalg.eigvals(_with_delay(loop, d))
    near = lam[np.argmin(np.abs(lam - np.exp(1j * wc * L)))]
    assert abs(abs(near) - 1) < 0.02, f"|λ| = {abs(near):.4f} with {d} samples of delay"
    np.testing.assert_allclose(np.angle(near), wc * L, rtol=0.02, err_msg="the eigenvalue sits at the crossover")
    assert _rho(_with_delay(loop, d // 2)) < 1 < _rho(_with_delay(loop, 2 * d))


def test_phase_margin_as_a_phase_rotation_puts_the_pole_at_the_crossover(joint):
    """L e^{−i PM}: the (complex) closed loop has an eigenvalue exactly at e^{iω_c L}."""
    loop, rep = joint
    m = rep["worst"]["joints"]["J1"]
    A, B, C = (np.asarray(x) for x in loop)
    Acl = A + np.exp(-1j * np.radians(m["pm_deg"])) * B @ C
    lam = np.linalg.eigvals(Acl)
    zc = np.exp(1j * 2 * np.pi * m["fc_hz"] * L)
    assert np.min(np.abs(lam - zc)) < 1e-6, np.min(np.abs(lam - zc))


def test_bad_grid_is_refused():
    batch = jax.tree.map(lambda x: x[None], joint_loop())
    with pytest.raises(ValueError, match="Nyquist"):
        margins.report(batch, L, f_hz=np.geomspace(0.01, 100.0, 50))
    with pytest.raises(ValueError, match="increasing"):
        margins.report(batch, L, f_hz=np.array([1.0, 0.5, 500.0]))
    with pytest.raises(ValueError, match="f_min"):
        response.frequency_grid(L, f_min=600.0)


# --- the MIMO loop of the arm -------------------------------------------------------------------------

@pytest.fixture(scope="module")
def small():
    return two_joint_case(600)


@pytest.fixture(scope="module")
def small_loops(small):
    ops = stability.operating_points(small.model, small.ref.q_d, small.rcfg, n_points=2)
    loops = jax.jit(response.input_loops, static_argnames="cfg")(small.model, small.gains, small.rcfg, ops)
    return ops, loops


def test_closed_input_loop_is_the_one_period_map(small, small_loops):
    """w = y closes the loop into the certificate's map (stability.jacobian), and balancing leaves
    the frequency response unchanged."""
    ops, loops = small_loops
    op = jax.tree.map(lambda x: x[1], ops)
    A = np.asarray(stability.jacobian(small.model, small.gains, small.rcfg, op))
    Jc, Jp = stability._blocks(small.model, small.gains, small.rcfg, op)
    raw = response.from_blocks(Jc, Jp, small.model.n, balance=False)
    np.testing.assert_allclose(np.asarray(response.closed_loop(raw)), A, rtol=1e-12, atol=1e-12 * np.abs(A).max())
    f = np.array([0.05, 1.0, 30.0, 499.0])
    lp = jax.tree.map(lambda x: x[1], loops)
    G_raw, G_bal = (np.asarray(response.frequency_response(x, f, L)) for x in (raw, lp))
    np.testing.assert_allclose(G_bal, G_raw, rtol=1e-7, atol=1e-9 * np.abs(G_raw).max())


def test_loop_at_a_time_equals_the_loop_built_with_the_others_closed(small_loops):
    """1/S_jj − 1 against the scalar loop of A + B_o C_o (the other inputs closed) by direct solves."""
    _, loops = small_loops
    lp = jax.tree.map(lambda x: np.asarray(x[0]), loops)
    f = np.array([0.05, 0.7, 3.0, 17.0, 120.0, 480.0])
    got = np.asarray(response.loop_at_a_time(response.frequency_response(jax.tree.map(jnp.asarray, lp), f, L)))
    n = lp.B.shape[1]
    for j in range(n):
        o = [i for i in range(n) if i != j]
        Aj = lp.A + lp.B[:, o] @ lp.C[o]
        ref = [-(lp.C[j] @ np.linalg.solve(z * np.eye(Aj.shape[0]) - Aj, lp.B[:, j])) for z in _z(f)]
        np.testing.assert_allclose(got[:, j], ref, rtol=1e-8, err_msg=f"L_{j + 1}")


def test_arm_gain_margin_puts_an_eigenvalue_on_the_unit_circle(small, small_loops):
    """On the two-joint arm: joint j's input scaled by its gain margin makes the MIMO closed loop
    marginal (the other loop closed, unchanged)."""
    _, loops = small_loops
    rep = margins.report(loops, L)
    lp = jax.tree.map(lambda x: np.asarray(x[rep["worst"]["index"]]), loops)
    for j, m in enumerate(rep["worst"]["joints"].values()):
        k = np.ones(lp.B.shape[1])
        k[j] = 10 ** (m["gm_db"] / 20)
        assert abs(_rho(lp.A + lp.B @ np.diag(k) @ lp.C) - 1) < 0.02, (j, m["gm_db"])
        # the phase margin as a phase rotation of that input: an eigenvalue at the crossover
        r = np.ones(lp.B.shape[1], complex)
        r[j] = np.exp(-1j * np.radians(m["pm_deg"]))
        lam = np.linalg.eigvals(lp.A + lp.B @ np.diag(r) @ lp.C)
        assert np.min(np.abs(lam - _z(m["fc_hz"]))) < 1e-6 * 2 * np.pi * m["fc_hz"] * L + 1e-9, (j, m["pm_deg"])


def test_mu_bound_lies_between_its_lower_bounds_and_the_largest_singular_value():
    rng = np.random.default_rng(3)
    M = rng.normal(size=(20, 4, 4)) + 1j * rng.normal(size=(20, 4, 4))
    M = M * np.geomspace(1e-3, 1e3, 4)[None, :, None]  # badly scaled rows: D helps
    mu = np.asarray(response.mu_upper_bound(jnp.asarray(M)))
    sig = np.linalg.norm(M, 2, axis=(1, 2))
    rho = np.max(np.abs(np.linalg.eigvals(M)), axis=1)
    diag = np.max(np.abs(np.diagonal(M, axis1=1, axis2=2)), axis=1)
    assert np.all(mu <= sig * (1 + 1e-12)) and np.all(mu >= np.maximum(rho, diag) * (1 - 1e-12))
    assert np.median(mu / sig) < 0.5, "the scaling should tighten the bound on badly scaled matrices"


# --- the built-in arm --------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def arm():
    run = circle_case(revolutions_for(0.6, 20.0), speed=20.0, ramp=0.1)
    ops = stability.operating_points(run.model, run.ref.q_d, run.rcfg, n_points=3)
    return run, margins.loop_margins(run.model, run.gains, run.rcfg, ops, joint_names=run.model.body.joint_names)


def test_default_gains_margins_are_finite_and_consistent(arm):
    _, rep = arm
    assert rep["all_stable"]
    alpha = np.asarray(rep["disk_margin"])
    assert np.all(np.isfinite(alpha)) and np.all(alpha > 0)
    for name, m in rep["joints"].items():
        for key in ("gm_db", "pm_deg", "fc_hz", "disk_margin"):
            v = np.asarray(m[key], float)
            assert np.all(np.isfinite(v)), f"{name} {key}: {m[key]}"
        assert np.all(np.asarray(m["gm_db"]) > 0) and np.all(np.asarray(m["pm_deg"]) > 0), name
        # the MIMO disk margin (a lower bound) never exceeds a loop-at-a-time one
        assert np.all(alpha <= np.asarray(m["disk_margin"]) * (1 + 1e-12)), name
        # a disk margin is a guaranteed gain and phase margin: below the loop's own
        ga = response.disk_gain_db(np.asarray(m["disk_margin"]))[1]
        assert np.all(ga <= np.asarray(m["gm_db"]) + 1e-9), name
        assert np.all(response.disk_phase_deg(np.asarray(m["disk_margin"])) <= np.asarray(m["pm_deg"]) + 1e-9), name


# --- smooth margins: gradients against central differences -----------------------------------------

def _fd_check(fun, gains, h=1e-6, rtol=1e-5, f=None):
    """jax.grad of fun (gains → scalar) against central differences per gain component (relative
    step h) of ``f`` (a compiled program equal to fun; default ``jax.jit(fun)``)."""
    val, grad = jax.jit(jax.value_and_grad(fun))(gains)
    f = jax.jit(fun) if f is None else f
    assert np.isfinite(float(val))
    for name in Gains._fields:
        g = np.asarray(getattr(grad, name))
        x = np.asarray(getattr(gains, name))
        for i in range(x.size):
            step = h * abs(x[i])
            up, dn = x.copy(), x.copy()
            up[i] += step
            dn[i] -= step
            fd = (float(f(gains._replace(**{name: jnp.asarray(up)}))) -
                  float(f(gains._replace(**{name: jnp.asarray(dn)})))) / (2 * step)
            assert np.isfinite(g[i]), (name, i)
            np.testing.assert_allclose(g[i], fd, rtol=rtol, atol=1e-9 * abs(float(val)) / abs(x[i]),
                                       err_msg=f"d/d{name}[{i}]")


@pytest.fixture(scope="module")
def smooth_setup(small):
    ops = stability.operating_points(small.model, small.ref.q_d, small.rcfg, n_points=2)
    f = jnp.asarray(response.frequency_grid(L, per_decade=40))
    return small, ops, f


def test_smooth_disk_margins_gradient(smooth_setup):
    small, ops, f = smooth_setup
    fun = lambda g: (smooth_margins.disk_margin_smooth(small.model, g, small.rcfg, ops=ops, f_hz=f)  # noqa: E731
                     + jnp.sum(smooth_margins.loop_disk_margins_smooth(small.model, g, small.rcfg, ops=ops, f_hz=f)))
    _fd_check(fun, small.gains)


def test_smooth_phase_and_gain_margins_gradient_and_values(smooth_setup):
    """The soft-minima the tune's loop-margin hinges use (``phase_and_gain_margins_smooth``, one
    computation of the crossovers, as tuning.robust calls it): within their bounds of the exact
    margins, and their gradient against central differences. Two programs: the margins, and
    their value and gradient (the central differences run the first)."""
    small, ops, f = smooth_setup
    both = jax.jit(lambda g: smooth_margins.phase_and_gain_margins_smooth(small.model, g, small.rcfg, ops=ops, f_hz=f))
    pm, (up, _) = both(small.gains)
    loops = response.input_loops(small.model, small.gains, small.rcfg, ops)
    rep = margins.report(loops, L, f_hz=np.asarray(f))
    for j, name in enumerate(rep["joints"]):
        pms = [abs(x) for x in rep["joints"][name]["pm_deg"]]
        gms = rep["joints"][name]["gm_db"]
        # a soft-min: below the smallest, by at most temperature · log(count)
        assert min(pms) - 1.0 * np.log(16) <= float(pm[j]) <= min(pms) + 1e-9, (name, pm[j], pms)
        assert min(gms) - 0.1 * np.log(18) <= float(up[j]) <= min(gms) + 1e-9, (name, up[j], gms)
    def fun(g):
        pm, (up, _) = smooth_margins.phase_and_gain_margins_smooth(small.model, g, small.rcfg, ops=ops, f_hz=f)
        return jnp.sum(pm) + jnp.sum(up)

    _fd_check(fun, small.gains, f=lambda g: (lambda pm, gm: np.sum(pm) + np.sum(gm[0]))(*both(g)))
