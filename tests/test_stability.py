"""Stability certificate: the linearised one-period map against finite differences and against
simulation; the realistic plant's holding state, relief valve, friction and efficiency."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hydrojax.task import revolutions_for

from cases import circle_case, q_nominal, two_joint_case
from hydrojax import hydraulics, integrators, nonlinearities
from hydrojax.analysis import stability
from hydrojax.dynamics import mass_matrix
from hydrojax.rollout import RolloutConfig, rollout_jit
from hydrojax.types import PlantOptions, PlantState

HORIZON = 0.6  # [s]


@pytest.fixture(scope="module")
def run():
    return circle_case(revolutions_for(HORIZON, 20.0), speed=20.0, ramp=0.1)


@pytest.fixture(scope="module")
def small():
    """The two-joint test arm (tests/cases.py) over the same horizon: for the linearisation's
    properties that do not depend on the arm (its programs compile 2-3x faster)."""
    return two_joint_case(int(round(HORIZON / 1e-3)))


def test_linearisation_equals_central_differences(small):
    """jacfwd of one control period = central differences of it (float64, nominal plant with an
    exact sensor: the quantiser's staircase has no finite difference)."""
    cfg = dataclasses.replace(small.rcfg, plant=dataclasses.replace(small.rcfg.plant, quantise=False))
    ops = stability.operating_points(small.model, small.ref.q_d, cfg, n_points=4)
    op = jax.tree.map(lambda x: x[2], ops)
    f, x0 = stability.period_map(small.model, small.gains, cfg, op=op)
    f = jax.jit(f)
    A = np.asarray(jax.jit(jax.jacfwd(f))(x0))
    x0 = np.asarray(x0)
    n = small.model.n
    # per-component step: 1e-6 of the component's natural scale (rad, rad/s, Pa, m, mA, rad)
    typical = np.concatenate([np.full(n, 1.0), np.full(n, 0.1), np.full(n, float(small.model.hyd.P_s)),
                              np.full(n, 4e-4), np.full(n, 10.0), np.full(3 * n, 1e-3)])
    assert typical.shape == x0.shape
    fd = np.zeros_like(A)
    for j in range(x0.size):
        h = 1e-6 * max(abs(x0[j]), typical[j])
        e = np.zeros_like(x0)
        e[j] = h
        fd[:, j] = (np.asarray(f(x0 + e)) - np.asarray(f(x0 - e))) / (2 * h)
    # compare in scaled coordinates (every state divided by its natural scale)
    As, fds = A * typical[None, :] / typical[:, None], fd * typical[None, :] / typical[:, None]
    err = np.linalg.norm(As - fds) / np.linalg.norm(As)
    assert err <= 1e-6, f"‖A − FD‖/‖A‖ = {err:.2e}"


@pytest.mark.slow
def test_certificate_agrees_with_simulation(run):
    """A gain set that diverges in simulation (its tracking error past 20 mm, the point where an
    arm on a millimetre task is lost) has ρ > 1 where it diverges; a stable one ρ < 1 everywhere
    (and does not diverge)."""
    cfg = dataclasses.replace(run.rcfg, e_guard=0.02)
    ops = stability.operating_points(run.model, run.ref.q_d, cfg, n_points=24)
    idx = stability.point_indices(run.ref.q_d.shape[0] - 1, 24)
    for factor in (16.0, 32.0, 64.0):  # the first factor on m_bar that diverges within the horizon
        bad = run.gains._replace(m_bar=run.gains.m_bar * factor)
        tr = rollout_jit(run.model, bad, run.ref.q_d, cfg)
        if bool(tr.diverged):
            break
    assert bool(tr.diverged), "m_bar x16 .. x64 was expected to diverge within the horizon"
    rho_bad = np.asarray(stability._radii_jit(run.model, bad, cfg, ops))
    k_div = int(tr.diverged_at)
    at = int(np.argmin(np.abs(idx - min(k_div, idx[-1]))))
    before = rho_bad[: at + 1]
    assert before.max() > 1.0, f"diverged at period {k_div} but ρ ≤ 1 up to it: {before}"
    good = run.gains._replace(m_bar=run.gains.m_bar * 0.5)
    rho_good = np.asarray(stability._radii_jit(run.model, good, cfg, ops))
    assert rho_good.max() < 1.0, rho_good
    assert not bool(rollout_jit(run.model, good, run.ref.q_d, cfg).diverged)


def test_margin_gradient_matches_central_differences(small):
    cfg = small.rcfg
    ops = stability.operating_points(small.model, small.ref.q_d, cfg, n_points=6)
    m0 = small.gains.m_bar

    def marg(m):
        return stability.margin(small.model, small.gains._replace(m_bar=m), cfg, ops)

    vg = jax.jit(jax.value_and_grad(marg))  # one compiled program for the gradient and the differences
    g = np.asarray(vg(m0)[1])
    f = lambda m: vg(m)[0]  # noqa: E731
    fd = np.zeros(m0.shape[0])
    # h = 1e-3 relative: the margin (1 − ρ ≈ 5e-4 here) carries the eigenvalues' roundoff, which
    # gives 2e-5..1e-3 of error at h <= 3e-5 and 3e-7 at 1e-3 (truncation; measured 2026-12-18)
    for j in range(m0.shape[0]):
        h = 1e-3 * float(m0[j])
        e = jnp.zeros_like(m0).at[j].set(h)
        fd[j] = (float(f(m0 + e)) - float(f(m0 - e))) / (2 * h)
    scale = np.linalg.norm(fd)
    assert scale > 0
    assert np.linalg.norm(g - fd) / scale <= 1e-5, (g, fd)


@pytest.mark.slow
def test_stability_command_rejects_bad_gains_file(tmp_path, capsys):
    from experiments.commands import cli

    bad = tmp_path / "gains.json"
    bad.write_text("{not json")
    assert cli.main(["stability", "--gains", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "gains.json" in capsys.readouterr().err
    assert cli.main(["stability", "--gains", str(tmp_path / "missing.json"), "--out", str(tmp_path / "o")]) == 2
    assert "missing.json" in capsys.readouterr().err


# --- the realistic nominal plant -----------------------------------------------------------------

@pytest.fixture(scope="module")
def q_nom():
    return q_nominal()


OPTION_SETS = [
    PlantOptions.ideal(),
    PlantOptions(quantise=False, encoder_noise=False),
    PlantOptions(quantise=False, encoder_noise=False, flow="linear"),
    PlantOptions(quantise=False, encoder_noise=False, dead_zone=True),
    PlantOptions(quantise=False, encoder_noise=False, hysteresis=True),
    PlantOptions(quantise=False, encoder_noise=False, friction=True),
    PlantOptions(quantise=False, encoder_noise=False, dead_zone=True, hysteresis=True, friction=True),
    PlantOptions(quantise=False, encoder_noise=False, flow="linear", dead_zone=True, hysteresis=True,
                 friction=True, spool_lag=False),
]


@pytest.mark.parametrize("opts", OPTION_SETS, ids=lambda o: ",".join(k for k, v in vars(o).items() if v is True) + "," + o.flow)
@pytest.mark.slow
def test_rest_stays_rest(run, q_nom, opts):
    """Zero reference motion for 1 s keeps the arm at rest for every plant option (drift ≤ 1e-9)."""
    q_d = jnp.broadcast_to(q_nom, (1001, q_nom.shape[0]))
    tr = rollout_jit(run.model, run.gains, q_d, RolloutConfig(plant=opts))
    drift = float(jnp.max(jnp.abs(tr.q - q_nom)))
    assert not bool(tr.diverged)
    assert drift <= 1e-9, f"drift {drift:.3g} rad with {opts}"


@pytest.mark.slow
def test_quantised_encoder_at_rest_on_a_count(run, q_nom):
    """With the quantised encoder a start exactly on an encoder count is rest too."""
    res = np.asarray(run.model.nl.encoder_res)
    q0 = jnp.asarray(np.round(np.asarray(q_nom) / res) * res)
    q_d = jnp.broadcast_to(q0, (1001, q0.shape[0]))
    tr = rollout_jit(run.model, run.gains, q_d, RolloutConfig(plant=PlantOptions(encoder_noise=False)))
    assert float(jnp.max(jnp.abs(tr.q - q0))) <= 1e-9


@pytest.mark.slow
def test_relief_valve_bounds_the_load_pressure(run, q_nom):
    """Full valve opening against a joint moving the other way at its no-load speed: without the
    relief valve P_L overshoots the supply; with it |P_L| stays below P_relief + 10 % (the
    full-flow override of the cartridge)."""
    model = run.model
    v0 = -hydraulics.no_load_speed(model.hyd)
    s0 = PlantState(q=q_nom, v=v0, P_L=jnp.zeros_like(v0), x_v=jnp.zeros_like(v0))
    x_cmd = model.hyd.K_v * model.hyd.u_max

    def peak(opts):
        def body(s, _):
            s = integrators.advance(model, opts, s, x_cmd=x_cmd, L=1e-3)
            return s, jnp.abs(s.P_L)

        return np.asarray(jax.jit(lambda s: jax.lax.scan(body, s, None, length=300)[1])(s0)).max(0)

    with_relief = peak(PlantOptions())
    limit = 1.1 * np.asarray(model.hyd.P_relief)
    assert np.all(with_relief <= limit), (with_relief / 1e5, limit / 1e5)
    assert np.all(np.isfinite(with_relief))
    without = peak(PlantOptions(relief=False))
    assert np.any(without > limit), "the test case must drive the pressure past the relief setting"


def test_relief_flow_closed_form(run):
    hyd = run.model.hyd
    w = hydraulics.RELIEF_W_REL * float(hyd.P_s)
    P_r, K_r = float(hyd.P_relief[0]), float(hyd.K_relief[0])
    for dp, expect in ((-1e5, 0.0), (0.0, 0.0), (0.5 * w, K_r * (0.5 * w) ** 2 / (2 * w)), (3 * w, K_r * 2.5 * w)):
        for sign in (1.0, -1.0):
            P = jnp.full(hyd.D.shape, sign * (P_r + dp))
            Q, dQ = hydraulics.relief_flow(hyd, P)
            assert float(Q[0]) == pytest.approx(sign * expect, rel=1e-12, abs=1e-30)
            g = jax.grad(lambda p: hydraulics.relief_flow(hyd, jnp.full(hyd.D.shape, p))[0][0])(sign * (P_r + dp))
            assert float(dQ[0]) == pytest.approx(float(g) * 1.0, rel=1e-9, abs=1e-30)


@pytest.mark.slow
def test_friction_is_coulomb_at_task_speed(run):
    """At each moving joint's RMS speed on the task, friction is within 5 % of F_c."""
    qd = np.asarray(run.ref.q_d)
    full = circle_case(0.1)
    v = np.diff(np.asarray(full.ref.q_d), axis=0) / full.rcfg.L
    v_task = np.sqrt(np.mean(v[v.shape[0] // 4 :] ** 2, axis=0))
    moving = v_task > 1e-6
    assert moving.sum() >= 4 and qd.shape[0] > 0
    F = np.asarray(nonlinearities.friction(run.model.nl, jnp.asarray(v_task)))
    F_c = np.asarray(run.model.nl.F_c)
    rel = np.abs(F[moving] / F_c[moving] - 1.0)
    assert np.all(rel <= 0.05), dict(zip(np.flatnonzero(moving).tolist(), rel.tolist()))


def _energy_run(model, opts, q0, v0, T=0.5, dt=5e-5):
    """Valve closed, no gravity, no viscous damping or leakage: kinetic + oil-spring energy."""
    body = model.body.replace(gravity=jnp.zeros(3))
    hyd = model.hyd.replace(B_m=jnp.zeros_like(model.hyd.B_m), C_tm=jnp.zeros_like(model.hyd.C_tm))
    m = model.replace(body=body, hyd=hyd)
    s0 = PlantState(q=q0, v=v0, P_L=jnp.zeros_like(v0), x_v=jnp.zeros_like(v0))

    def energy(s):
        M = mass_matrix(m, s.q)
        return 0.5 * s.v @ M @ s.v + jnp.sum(m.hyd.V_t / (8 * m.hyd.beta_e) * s.P_L**2)

    def step(s, _):
        s = integrators.step(m, opts, s, jnp.zeros_like(s.v), dt)
        return s, energy(s)

    es = jax.jit(lambda s: jax.lax.scan(step, s, None, length=int(T / dt))[1])(s0)
    return float(jax.jit(energy)(s0)), np.asarray(es)  # jit: one program, not ~70 op-by-op ones


@pytest.mark.slow
def test_no_energy_created_with_the_valve_closed(run, q_nom):
    """Valve closed, lossless otherwise: with the directional efficiency the energy never grows;
    with the constant efficiency of eq. 5 it does (the load drives the motor backwards at times)."""
    v0 = 0.5 * hydraulics.no_load_speed(run.model.hyd)
    e0, es = _energy_run(run.model, PlantOptions.ideal(integrator="rk4", directional_eta=True), q_nom, v0)
    assert es.max() <= e0 * (1 + 1e-6), (es.max() / e0)
    assert es[-1] < 0.99 * e0  # efficiency losses dissipate
    e0c, esc = _energy_run(run.model, PlantOptions.ideal(integrator="rk4"), q_nom, v0)
    assert esc.max() > e0c * 1.01


@pytest.mark.slow
def test_delay_blocks_reproduce_the_period_map(small):
    """The loop assembled from the Jacobian blocks with d extra samples of delay has the spectral
    radius of the directly linearised delayed map (d = 0 and 2), at 24 points."""
    ops = stability.operating_points(small.model, small.ref.q_d, small.rcfg, n_points=24)
    Jc, Jp = stability._blocks_jit(small.model, small.gains, small.rcfg, ops)
    for d in (0, 2):
        direct = np.asarray(stability._radii_jit(small.model, small.gains, small.rcfg, ops, d))
        built = [stability.delay_radius(np.asarray(Jc[i]), np.asarray(Jp[i]), small.model.n, delay=d) for i in range(24)]
        np.testing.assert_allclose(built, direct, rtol=1e-9)


@pytest.mark.slow
def test_certificate_study_rejects_bad_arguments(capsys, tmp_path):
    from experiments.runtime import session
    from experiments.studies import certificate

    prog = session.study_prog("certificate")
    for argv, flag in ((["--n", "0"], "--n"), (["--window", "5"], "--window"), (["--pulse", "0"], "--pulse"),
                       (["--factors", "-1"], "--factors"), (["--at", "nan"], "--at"), (["--horizon", "inf"], "--horizon")):
        assert session.run_study("certificate", argv + ["--out", str(tmp_path / "o")]) == 2, argv
        assert capsys.readouterr().err.strip().splitlines()[-1].startswith(f"{prog}: {flag}: "), argv
    assert session.run_study("certificate", ["--gains", str(tmp_path / "none.json"), "--out", str(tmp_path / "o")]) == 2
    assert "gains file not found" in capsys.readouterr().err
    # the reasons name the evidence: a bounded limit cycle is told from a damped pulse
    assert "limit cycle" in certificate.explain(1.001, False, None, max_mm=3.0, growth=2.0)
    assert "pulse decayed" in certificate.explain(1.001, False, None, max_mm=3.0, growth=0.5, rough=False)


def test_participation_factors_are_the_eigenvalue_sensitivities():
    """p_i ∝ |∂λ/∂A_ii| (the classical definition of a participation factor), measured by finite
    differences of the eigenvalue; unchanged when the states are rescaled; a mode that one state's
    row alone decides has all its participation there, although its eigenvector moves others."""
    rng = np.random.default_rng(3)
    A = rng.normal(size=(7, 7)) / 3
    lam, p = stability.participation_factors(A)
    h = 1e-7
    sens = []
    for i in range(7):
        Ah = A.copy()
        Ah[i, i] += h
        lam_h = np.linalg.eigvals(Ah)
        sens.append(abs(lam_h[np.argmin(abs(lam_h - lam))] - lam) / h)
    np.testing.assert_allclose(p, np.array(sens) / sum(sens), rtol=1e-5)
    np.testing.assert_allclose(p.sum(), 1.0, rtol=1e-12)
    D = np.diag(10.0 ** rng.uniform(-5, 5, 7))  # states in Pa, rad, mA …
    lam2, p2 = stability.participation_factors(D @ A @ np.linalg.inv(D))
    np.testing.assert_allclose(abs(lam2), abs(lam), rtol=1e-9)
    np.testing.assert_allclose(p2, p, rtol=1e-6)
    B = np.array([[0.5, 1.0, 0.0], [0.0, 0.9, 0.0], [0.2, 0.0, 0.3]])  # λ = 0.9, eigenvector (2.5, 1, 0.83)
    lam3, p3 = stability.participation_factors(B)
    assert lam3 == pytest.approx(0.9)
    np.testing.assert_allclose(p3, [0.0, 1.0, 0.0], atol=1e-12)


@pytest.mark.slow
def test_stretch_rate_is_the_growth_of_the_frozen_product():
    """ρ(A_P^n ⋯ A_1^n)^(1/Pn) against numpy's own matrix powers and product (float64); a constant
    map gives its own ρ; a switched pair of stable maps whose product grows reads > 1 where
    max ρ(A_k) < 1; unchanged when the states are rescaled by 10 decades either way; a stretch
    long enough to overflow a plain product (ρ 1.05 over 40 000 periods) stays finite."""
    rng = np.random.default_rng(5)
    m = 6
    As = rng.normal(size=(3, m, m)) / 2.5
    n = 7
    Phi = np.eye(m)
    for A in As:
        Phi = np.linalg.matrix_power(A, n) @ Phi
    want = np.max(np.abs(np.linalg.eigvals(Phi))) ** (1.0 / (3 * n))
    assert float(stability.stretch_rate(jnp.asarray(As), n)) == pytest.approx(want, rel=1e-10)
    rho0 = np.max(np.abs(np.linalg.eigvals(As[0])))
    assert float(stability.stretch_rate(jnp.asarray(As[:1].repeat(4, 0)), 50)) == pytest.approx(rho0, rel=1e-10)
    A1 = np.array([[0.5, 2.0], [0.0, 0.5]])  # each ρ = 0.5; A2 A1 has ρ 1.28 (switched-system growth)
    A2 = A1.T.copy()
    pair = jnp.asarray(np.stack([A1, A2]))
    assert np.max(np.abs(np.linalg.eigvals(A1))) < 1 and np.max(np.abs(np.linalg.eigvals(A2))) < 1
    r = float(stability.stretch_rate(pair, 1))
    assert r == pytest.approx(np.max(np.abs(np.linalg.eigvals(A2 @ A1))) ** 0.5, rel=1e-12) and r > 1
    D = 10.0 ** rng.uniform(-5, 5, m)  # states in Pa, rad, mA …
    scaled = jnp.asarray(As * D[None, :, None] / D[None, None, :])
    assert float(stability.stretch_rate(scaled, n)) == pytest.approx(want, rel=1e-8)
    Q, _ = np.linalg.qr(rng.normal(size=(m, m)))
    fast = jnp.asarray((1.05 * Q)[None].repeat(4, 0))  # 1.05^40000 overflows float64
    assert float(stability.stretch_rate(fast, 10_000)) == pytest.approx(1.05, rel=1e-10)


@pytest.mark.slow
def test_plants_rho_and_rate_per_plant_and_near_the_frozen_radii(small):
    """Two sampled plants of the two-joint arm: the batched worst radius and rate equal each
    plant's own max ρ(A_k) and product of its maps; over a slowly varying stretch ρ̄ lies within
    the range of the frozen radii (up to the O(1/n) coupling of the points' eigenvectors)."""
    from tuning import montecarlo as mc
    from tuning import plants

    cfg, q_d, P = small.rcfg, small.ref.q_d, 8
    spec = plants.parse_spec({})
    models = plants.sample_models(small.model, spec, jax.random.PRNGKey(2), N=2)
    axes = plants.batch_axes(small.model, spec)
    worst, rates = mc.plants_rho_and_rate(models, axes, small.gains, q_d=q_d, cfg=cfg, n_points=P, chunk=2)
    n = stability.periods_per_point(q_d.shape[0] - 1, P)
    for i in range(2):
        m = plants.plant_at(models, axes, i)
        ops = stability.operating_points(m, q_d, cfg, n_points=P)
        As = np.stack([np.asarray(stability.jacobian(m, small.gains, cfg, jax.tree.map(lambda x: x[k], ops)))
                       for k in range(P)])
        rho = np.max(np.abs(np.linalg.eigvals(As)), axis=-1)
        assert float(stability.stretch_rate(jnp.asarray(As), n)) == pytest.approx(rates[i], rel=1e-10)
        assert worst[i] == pytest.approx(rho.max(), rel=1e-10)
        assert rho.min() - 1e-4 <= rates[i] <= rho.max() + 1e-4, (rates[i], rho)


def test_state_labels_name_the_period_maps_states(small):
    """One label per entry of ``period_map``'s state (with a delay FIFO too), each at its place:
    the q entries hold the operating point's q, the error history zeros, u(k-1) its current."""
    cfg = dataclasses.replace(small.rcfg, plant=dataclasses.replace(small.rcfg.plant, spool_lag=True))
    op = jax.tree.map(lambda x: x[1], stability.operating_points(small.model, small.ref.q_d, cfg, n_points=3))
    _, x0 = stability.period_map(small.model, small.gains, cfg, op=op, delay=2)
    labels = stability.state_labels(cfg, ["J1", "J2"], delay=2)
    assert len(labels) == x0.size and len(set(labels)) == len(labels)
    x0 = np.asarray(x0)
    for j, name in enumerate(["J1", "J2"]):
        assert x0[labels.index(f"{name} q")] == float(op.plant.q[j])
        assert x0[labels.index(f"{name} x_v")] == float(op.plant.x_v[j])
        assert x0[labels.index(f"{name} u(k-1)")] == float(op.u0[j])
        assert x0[labels.index(f"{name} u FIFO 2")] == float(op.u0[j])
        assert x0[labels.index(f"{name} e(k-3)")] == 0.0


@pytest.mark.slow
def test_analyse_reports_the_worst_mode_its_states_and_margins(small):
    """The report of a stable gain set: its worst mode is the largest eigenvalue at the worst
    point (the modulus equals ρ_max), with its e-folding time L / |ln ρ|, the loop states that
    carry it (labels of ``state_labels``, shares that sum to at most 1), and a gain margin above 1
    (the loop stays stable with m̄ scaled up to it) and below the scale at which ρ ≥ 1."""
    names = ["J1", "J2"]
    rep = stability.analyse(small.model, small.gains, small.ref.q_d, small.rcfg, n_points=24, joint_names=names)
    assert rep["stable"] and rep["rho_max"] < 1.0 and len(rep["rho"]) == 24
    m = rep["worst"]["mode"]
    assert m["modulus"] == pytest.approx(rep["rho_max"], rel=1e-10)
    assert m["e_folding_s"] == pytest.approx(small.rcfg.L / -np.log(rep["rho_max"]), rel=1e-6)
    assert set(m["states"]) <= set(stability.state_labels(small.rcfg, names)) and len(m["states"]) == 4
    assert 0.0 < sum(m["states"].values()) <= 1.0 + 1e-12
    kappa = rep["gain_margin_m_bar"]
    assert kappa > 1.0
    ops = stability.operating_points(small.model, small.ref.q_d, small.rcfg, n_points=24)
    radii = lambda k: float(np.max(stability._radii_jit(small.model, small.gains._replace(m_bar=small.gains.m_bar * k),  # noqa: E731
                                                         small.rcfg, ops)))
    assert radii(0.99 * kappa) < 1.0 <= radii(1.02 * kappa)
    # the task as a whole: the product of the same 24 maps, below 1 for this stable loop
    As = stability.jacobians(small.model, small.gains, small.rcfg, ops=ops)
    n = stability.periods_per_point(small.ref.q_d.shape[0] - 1, 24)
    assert rep["rate_task"] == pytest.approx(float(stability.stretch_rate(As, n)), rel=1e-12) and rep["rate_task"] < 1.0
    assert rep["rate_e_folding_s"] == pytest.approx(small.rcfg.L / -np.log(rep["rate_task"]), rel=1e-9)


@pytest.mark.slow
def test_analyse_names_a_non_finite_linearisation(small):
    """A plant whose one-period map is not finite (an oil stiffness of NaN) is a clear error naming
    how many operating points and where, not a report with NaN radii or a linear-algebra crash."""
    bad = small.model.replace(hyd=small.model.hyd.replace(beta_e=small.model.hyd.beta_e * jnp.nan))
    with pytest.raises(ValueError, match=r"not finite at 24 of 24 operating points \(the first at t = "):
        stability.analyse(bad, small.gains, small.ref.q_d, small.rcfg, n_points=24, margins=False)
