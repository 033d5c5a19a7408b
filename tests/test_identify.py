"""Identification from logs: a synthetic log of a perturbed plant, recovered within the reported
95 % intervals; longer logs give narrower intervals; undeterminable parameters are flagged.

On the two-joint test arm (tests/cases.py: the built-in arm's base yaw and lift, the wrist
locked): a rotary motor and a cylinder, and the payload, as on the full arm, at a sixth of the
window Jacobians' cost."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cases import TWO_JOINTS, q_nominal, two_joint_arm, two_joint_params
from experiments.runtime.toml_writer import identified_tables, write_toml
from hydrojax import plant
from hydrojax.io import runlog
from hydrojax.arm import build_model, default_gains, load_params
from hydrojax.controllers import Gains
from hydrojax.rollout import RolloutConfig, rollout_jit
from hydrojax.types import PlantOptions
from tuning import identify as idf
from hydrojax.sensors import noise as plant_noise

pytestmark = pytest.mark.slow  # one identification fit of a logged run, shared by the module (a long compile)

NAMES = ("beta_e", "Cd_w", "B_m", "payload", "nl.hysteresis")  # hysteresis: off in this plant, no information
TRUE = {"beta_e": [0.8, 1.2], "Cd_w": [1.1, 0.9], "B_m": [1.5, 0.7], "payload": [0.8], "nl.hysteresis": [1.0] * 2}
SIGMA_P = 2e4  # [Pa] pressure sensor noise
CFG = idf.IdentConfig(window=250, iterations=20)


@pytest.fixture(scope="module")
def setup():
    model = two_joint_arm()
    gains = Gains(*(g[:TWO_JOINTS] for g in default_gains(6)))
    opts = PlantOptions.ideal()  # the paper's plant: the identification test was validated on it
    unk, _ = idf.unknowns(model, NAMES, opts)
    theta = jnp.log(jnp.asarray([TRUE[u.name][u.joint or 0] for u in unk]))
    true = idf.apply(model, unk, theta)
    q0 = q_nominal()[:TWO_JOINTS]
    K = 3000
    q_d = jnp.asarray(idf.excitation(q0, K, 1e-3, amplitude=[0.01, 0.005]))
    noise = plant_noise(jax.random.PRNGKey(3), K, true.nl.encoder_noise)
    traj = rollout_jit(true, gains, q_d, RolloutConfig(plant=opts, e_guard=1.0), noise)  # excitation, not tracking
    assert not bool(traj.diverged)
    P0 = plant.rest_state(true, q_d[0])[0].P_L
    t, q, u, P = runlog.log_from_rollout(np.arange(K + 1) * 1e-3, q_d[0], P0, traj=traj, noise=noise)
    P = P + SIGMA_P * np.random.default_rng(1).standard_normal(P.shape)

    def log(rows):
        return runlog.RunLog(t[:rows], q[:rows], u[:rows], P[:rows], f"synthetic ({rows} rows)")

    short = idf.identify(model, opts, [log(1501)], names=NAMES, cfg=CFG)
    long = idf.identify(model, opts, [log(3001)], names=NAMES, cfg=CFG)
    truth = {u.label: u.nominal * float(np.exp(th)) for u, th in zip(unk, np.asarray(theta))}
    return model, short, long, truth


@pytest.mark.slow
def test_recovers_the_perturbed_plant_within_its_intervals(setup):
    _, short, long, truth = setup
    for res in (short, long):
        rows = [r for r in res.table if r["parameter"] != "nl.hysteresis"]
        assert all(r["determined"] for r in rows)
        z = np.array([np.log(r["estimate"] / truth[r["name"]]) / r["std_log"] for r in rows])
        inside = [r["ci95"][0] <= truth[r["name"]] <= r["ci95"][1] for r in rows]
        # 7 parameters at 95 %: one or two may fall outside by chance; none beyond 3.3 sigma (99.9 %)
        assert sum(inside) >= len(rows) - 2, [(r["name"], round(zz, 2)) for r, zz in zip(rows, z)]
        assert np.max(np.abs(z)) < 3.3, [(r["name"], round(zz, 2)) for r, zz in zip(rows, z)]
        # the fit reaches the noise: whitened residual variance 1, position residual at the encoder noise
        assert abs(res.fit["residual_variance_whitened"] - 1) < 0.05
        assert np.all(np.asarray(res.fit["rms_q_after"]) < 1.2 * np.asarray(setup[0].nl.encoder_noise))
        assert np.all(np.asarray(res.fit["rms_q_before"]) > 3 * np.asarray(res.fit["rms_q_after"]))
        # no model error here: σ estimated at the sensor noise, and the intervals no narrower than Gauss-Newton's
        assert np.all(np.asarray(res.fit["model_error_ratio_q"]) < 1.2)
        assert "Newey-West" in res.fit["covariance"] and len(res.fit["whiteness"]) == 2 * TWO_JOINTS
        assert all(r["std_log"] >= r["std_log_gauss_newton"] * (1 - 1e-12) for r in rows)


def test_intervals_shrink_with_a_longer_log(setup):
    _, short, long, _ = setup
    s = np.array([r["std_log"] for r in short.table if r["determined"]])
    lg = np.array([r["std_log"] for r in long.table if r["determined"]])
    assert s.shape == lg.shape
    assert np.all(lg < 0.9 * s), lg / s  # twice the data: about 1/sqrt(2)


def test_posterior_holds_the_reported_intervals(setup):
    from tuning import posterior

    _, short, _, _ = setup
    d = posterior.to_json(short)
    cov = np.asarray(d["cov_log"], float)
    fin = np.asarray(d["finite"])
    assert np.all(np.isfinite(cov)) and fin.tolist() == [r["determined"] for r in short.table]
    np.testing.assert_allclose(np.sqrt(np.diag(cov))[fin], [r["std_log"] for r in short.table if r["determined"]],
                               rtol=1e-9)


def test_undeterminable_parameter_is_flagged(setup):
    _, short, _, _ = setup
    hys = [r for r in short.table if r["parameter"] == "nl.hysteresis"]
    assert len(hys) == TWO_JOINTS
    assert all(not r["determined"] and r["ci95"] == [0.0, float("inf")] for r in hys)
    assert all(abs(r["factor"] - 1.0) < 1e-9 for r in hys)  # no information: left at the nominal value


def test_identified_toml_loads_as_the_arm(tmp_path, setup):
    model, short, _, _ = setup
    params = two_joint_params()
    est = {r["name"]: r["estimate"] for r in short.table}
    write_toml(tmp_path / "identified.toml", identified_tables(params, short, est["payload"]))
    loaded = load_params(tmp_path / "identified.toml")
    m2 = build_model(model.body, loaded)
    j2 = model.body.joint_names[1]
    assert float(m2.hyd.beta_e[1]) == pytest.approx(est[f"beta_e[{j2}]"], rel=1e-12)
    assert float(m2.hyd.Cd_w[1]) == pytest.approx(est[f"Cd_w[{j2}]"], rel=1e-12)
    assert loaded["payload"]["mass"] == pytest.approx(est["payload"], rel=1e-12)
    np.testing.assert_array_equal(np.asarray(m2.hyd.V_t), np.asarray(model.hyd.V_t))  # untouched keys kept


def test_friction_is_not_identified_without_the_friction_model(setup):
    model = setup[0]
    unk, skipped = idf.unknowns(model, ("F_c", "Cd_w"), PlantOptions())
    assert {u.name for u in unk} == {"Cd_w"}
    assert all("friction is off" in why for why in skipped.values()) and len(skipped) == TWO_JOINTS
    with pytest.raises(ValueError, match="unknown parameter 'nl.nope'"):
        idf.unknowns(model, ("nl.nope",), PlantOptions())


@pytest.mark.parametrize("lanes", [3, 200])  # several passes with zero padding; one pass
def test_window_jacobians_in_passes_equal_reverse_mode(monkeypatch, lanes):
    """The forward-mode Jacobian of a window, formed in passes of ``LANES`` tangents, against the
    reverse-mode Jacobian of the same residuals (float64), and the normal-equation blocks against
    the dense products, on the two-joint arm with the nonlinear valve and friction."""
    from tuning import ident_fit

    jax.config.update("jax_enable_x64", True)
    monkeypatch.setattr(ident_fit, "LANES", lanes)
    model = two_joint_arm()
    opts = PlantOptions(dead_zone=True, hysteresis=True, friction=True)
    unk, _ = idf.unknowns(model, ("beta_e", "Cd_w", "F_c", "payload"), opts)
    K, L = 40, 1e-3
    rng = np.random.default_rng(0)
    t = np.arange(K + 1) * L
    q = np.tile(np.asarray(q_nominal()[:TWO_JOINTS]), (K + 1, 1)) + 1e-4 * rng.standard_normal((K + 1, TWO_JOINTS))
    u = 0.3 * np.sin(40.0 * t)[:, None] * np.ones(TWO_JOINTS)
    P = 1e5 * rng.standard_normal((K + 1, TWO_JOINTS))
    w = idf.make_windows([runlog.RunLog(t, q, u, P, "synthetic")], 20, 3)
    pb = idf.Problem(model, tuple(unk), opts, L, True, idf.IdentConfig().bound)
    sq, sp = jnp.full(TWO_JOINTS, 1e-5), jnp.full(TWO_JOINTS, 1e4)
    phi = jnp.asarray(0.1 * rng.standard_normal(len(unk)))
    d = jnp.asarray(rng.standard_normal(idf.NC * TWO_JOINTS))
    w1 = jax.tree.map(lambda x: x[1], w)
    r, Jt, Jd = jax.jit(lambda ph, dd: ident_fit._window_jacobians(pb, ph, dd, w1, sq, sp))(phi, d)
    f = lambda x: idf.window_residual(pb, x[:len(unk)], x[len(unk):], w1=w1, sig_q=sq, sig_P=sp)  # noqa: E731
    J = np.asarray(jax.jit(jax.jacrev(f))(jnp.concatenate([phi, d])))
    scale = np.abs(J).max()
    np.testing.assert_allclose(np.asarray(Jt), J[:, :len(unk)], rtol=1e-9, atol=1e-12 * scale)
    np.testing.assert_allclose(np.asarray(Jd), J[:, len(unk):], rtol=1e-9, atol=1e-12 * scale)
    D = jnp.stack([jnp.zeros_like(d), d])
    bl = jax.jit(lambda ph, DD: ident_fit.blocks(pb, ph, DD, w=w, sig_q=sq, sig_P=sp))(phi, D)
    np.testing.assert_allclose(np.asarray(bl.A[1]), J[:, :len(unk)].T @ J[:, :len(unk)], rtol=1e-9,
                               atol=1e-12 * scale**2)
    np.testing.assert_allclose(np.asarray(bl.h[1]), J[:, len(unk):].T @ np.asarray(r), rtol=1e-9,
                               atol=1e-12 * scale * np.abs(np.asarray(r)).max())


def test_sum_squares_of_a_diverged_replay_is_inf_without_a_warning():
    import warnings

    from tuning.ident_fit import sum_squares

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # an overflow warning would fail here
        assert sum_squares(np.array([1e200, 1.0])) == float("inf")
        assert sum_squares(np.array([np.nan, 1.0])) == float("inf")
    assert sum_squares(np.array([3.0, 4.0])) == 25.0
