"""Monte Carlo over sampled plants (tuning/montecarlo.py): sampler, vmapped and sharded evaluation.

Short references (≤ 0.2 s) that need no inverse kinematics: joint references are a small smooth
motion about the arm's nominal posture and the tool targets their forward kinematics, so the
Table-1 errors are the closed loop's tracking errors on that path.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.runtime import config
from hydrojax import sensors
from hydrojax.arm import default_arm, default_task
from hydrojax.dynamics import tool_position
from hydrojax.analysis.metrics import table1
from hydrojax.rollout import RolloutConfig, rollout_jit
from hydrojax.task import Reference
from hydrojax.types import PlantOptions
from tuning import montecarlo as mc
from tuning import plants

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RCFG = RolloutConfig(plant=PlantOptions(dead_zone=True, hysteresis=True, friction=True))
GAINS = dict(m_bar=[0.0128, 0.0256, 0.0128, 0.0032, 0.0032, 0.0032], zeta=[1.0] * 6, omega_n=[20.0] * 6)


def short_reference(model, K):
    """(K+1) samples at 1 ms: a smooth 0.02 rad (0.01 m) excursion about q_nominal, targets by FK."""
    q0 = jnp.asarray(default_task()["q_nominal"])
    t = jnp.arange(K + 1) * 1e-3
    s = (1 - jnp.cos(jnp.pi * t / t[-1])) / 2
    amp = jnp.array([0.02, 0.01, 0.02, -0.02, 0.02, 0.02])
    q_d = q0 + s[:, None] * amp
    p_d = jax.vmap(lambda q: tool_position(model, q))(q_d)
    return Reference(t=t, p_d=p_d, R_d=jnp.eye(3), q_d=q_d)


K_TEST, N_TEST, CHUNK, SEED = 150, 3, 2, 3


def make_case():
    """The shared case: default arm and gains, short reference, N_TEST plants of the default spec."""
    from hydrojax.controllers import Gains

    model = default_arm()
    gains = Gains(*(jnp.asarray(GAINS[k]) for k in Gains._fields))
    ref = short_reference(model, K_TEST)
    spec = plants.parse_spec({})
    key = jax.random.PRNGKey(SEED)
    models, axes = plants.sample_models(model, spec, key, N=N_TEST), plants.batch_axes(model, spec)
    keys = plants.plant_keys(key, N_TEST)
    return model, gains, ref, spec, models, axes, keys


@pytest.fixture(scope="module")
def sharded_proc():
    """The 2-device run in a subprocess (XLA_FLAGS must be set before JAX is imported), started
    first so that it compiles on the second core while this process compiles on the first."""
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    p = subprocess.Popen([sys.executable, "-c", SHARD_SCRIPT], cwd=REPO, env=env, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    yield p
    if p.poll() is None:
        p.kill()


@pytest.fixture(scope="module")
def setup(sharded_proc):
    model, gains, ref, spec, models, axes, keys = make_case()
    res = mc.evaluate(models, axes, gains, ref.q_d, ref.p_d, RCFG, keys, chunk=CHUNK)  # 2 chunks, last padded
    return model, gains, ref, spec, (models, axes, keys, res)


def _plant(models, axes, i):
    return plants.plant_at(models, axes, i)


@pytest.mark.slow
def test_sampler_reproducible_and_in_support(setup):
    model, _, _, spec, _ = setup
    key = jax.random.PRNGKey(7)
    a = plants.sample_factors(spec, key, 200, n=model.n)
    b = plants.sample_factors(spec, key, 200, n=model.n)
    c = plants.sample_factors(spec, jax.random.PRNGKey(8), 200, n=model.n)
    first = plants.sample_factors(spec, key, 20, n=model.n)
    last = plants.sample_factors(spec, key, 300, n=model.n)
    assert set(a) == set(plants.PARAMS), "every parameter of the default spec is sampled"
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=f"{name}: same seed, different draws")
        assert not np.array_equal(a[name], c[name]), f"{name}: another seed gave the same draws"
        np.testing.assert_array_equal(a[name][:20], first[name], err_msg=f"{name}: plant i depends on N")
        np.testing.assert_array_equal(a[name], last[name][:200], err_msg=f"{name}: plant i depends on N")
    assert a["payload"].shape == (200,) and a["beta_e"].shape == (200, model.n)
    assert a["payload"].min() >= 0 and a["payload"].max() <= 250, "payload outside [0, 250] kg"
    for name in ("P_s", "beta_e", "V_t", "Cd_w"):
        assert a[name].min() > 0, f"{name}: factor must be > 0"
    for name in ("C_tm", "friction", "dead_zone", "hysteresis", "encoder_noise"):
        assert a[name].min() >= 0, f"{name}: factor must be >= 0"
    lo, hi = plants.DEFAULT_PARAMS["P_s"]["low"], plants.DEFAULT_PARAMS["P_s"]["high"]
    assert lo <= a["P_s"].min() and a["P_s"].max() <= hi, "truncated normal left [low, high]"
    assert 0.5 < np.exp(np.log(a["beta_e"]).mean()) < 2.0, "lognormal factor not centred near 1"

    models = plants.sample_models(model, spec, key, N=200)
    axes = plants.batch_axes(model, spec)
    np.testing.assert_array_equal(models.body.payload_mass, a["payload"])
    np.testing.assert_allclose(models.hyd.beta_e, a["beta_e"] * model.hyd.beta_e, rtol=1e-15)
    np.testing.assert_allclose(models.hyd.P_s, a["P_s"] * model.hyd.P_s, rtol=1e-15)
    assert np.all(models.nl.F_s >= models.nl.F_c), "friction scaling broke F_s >= F_c"
    assert axes.hyd.beta_e == 0 and axes.hyd.rho is None and axes.body.mass is None
    assert models.hyd.rho is model.hyd.rho, "unsampled leaves are the nominal ones (broadcast by vmap)"


@pytest.mark.slow
def test_vmapped_batch_equals_plants_one_by_one(setup):
    model, gains, ref, spec, (models, axes, keys, res) = setup
    N, K = N_TEST, K_TEST
    assert res["rms"].shape == (N, 3) and res["chunk"] == CHUNK
    for i in range(N):
        m = _plant(models, axes, i)
        noise = sensors.noise(keys[i], K, m.nl.encoder_noise)
        assert float(jnp.std(noise)) > 0
        traj = rollout_jit(m, gains, ref.q_d, RCFG, noise)
        t1 = table1(m, traj, ref)
        for stat in ("rms", "max"):
            want = [t1["errors_mm"][stat][a] for a in "xyz"]
            np.testing.assert_allclose(res[stat][i], want, rtol=1e-9, atol=1e-12,
                                       err_msg=f"plant {i}: {stat} error, vmapped vs one by one")
        assert res["saturated"][i] == t1["saturated_periods"], f"plant {i}: saturated periods"
        assert bool(res["diverged"][i]) == t1["diverged"] is False
        np.testing.assert_allclose(res["joint_max"][i], np.max(np.abs(np.asarray(ref.q_d[1:] - traj.q)), axis=0),
                                   rtol=1e-9, atol=1e-15, err_msg=f"plant {i}: max joint error, streamed vs rollout")
    s = mc.summarise(res, e_guard=0.5)
    np.testing.assert_array_equal(s["joint_max"]["worst"], res["joint_max"].max(axis=0))
    assert s["guard_use_worst"] == res["joint_max"].max() / 0.5


@pytest.mark.slow
def test_diverging_plant_is_flagged_and_isolated(setup):
    model, gains, ref, spec, _ = setup
    key = jax.random.PRNGKey(5)
    N = 4
    models = plants.sample_models(model, spec, key, N=N)
    axes = plants.batch_axes(model, spec)
    keys = plants.plant_keys(key, N)
    good = mc.evaluate(models, axes, gains, ref.q_d, ref.p_d, RCFG, keys, chunk=CHUNK)  # same compiled fn
    # plant 2: bulk modulus ×1e6, a hydraulic mode far beyond what a 1 ms explicit step can hold
    bad_models = models.replace(hyd=models.hyd.replace(beta_e=models.hyd.beta_e.at[2].multiply(1e6)))
    bad = mc.evaluate(bad_models, axes, gains, ref.q_d, ref.p_d, RCFG, keys, chunk=CHUNK)
    assert not good["diverged"].any()
    np.testing.assert_array_equal(bad["diverged"], [False, False, True, False])
    assert np.isnan(bad["rms"][2]).all() and np.isnan(bad["max"][2]).all(), "diverged plant must report NaN"
    for i in (0, 1, 3):
        for stat in ("rms", "max"):
            np.testing.assert_allclose(bad[stat][i], good[stat][i], rtol=1e-12, atol=0,
                                       err_msg=f"plant {i} changed because plant 2 diverged")
    assert np.asarray(bad["tripped"][2]).any() and not np.asarray(bad["tripped"])[[0, 1, 3]].any()
    s = mc.summarise(bad)
    assert s["diverged_fraction"] == 0.25 and s["plants"] == 4
    assert sum(s["diverged_by"].values()) == 1, s["diverged_by"]
    assert s["frac_max_under_2mm"] <= 0.75, "a diverged plant counts as over every threshold"
    assert np.isfinite(s["max"]["z"]["worst"])
    ok = [0, 1, 3]
    assert s["rms"]["3d"]["worst"] == pytest.approx(np.max(np.linalg.norm(bad["rms"][ok], axis=1)), rel=1e-12)
    assert s["max"]["any"]["median"] == pytest.approx(np.median(np.max(bad["max"][ok], axis=1)), rel=1e-12)
    assert s["max"]["y"]["p99"] == pytest.approx(np.percentile(bad["max"][ok, 1], 99), rel=1e-12)
    assert s["max"]["y"]["p95"] <= s["max"]["y"]["p99"] <= s["max"]["y"]["worst"]
    assert np.isnan(bad["joint_max"][2]).all() and np.isfinite(s["joint_max"]["worst"]).all()


SHARD_SCRIPT = textwrap.dedent(
    """
    import json, sys
    import jax
    jax.config.update("jax_enable_x64", True)
    assert len(jax.devices()) == 2, jax.devices()
    sys.path.insert(0, "tests")
    from test_montecarlo import CHUNK, RCFG, make_case
    from tuning import montecarlo as mc
    from tuning import plants
    model, gains, ref, spec, models, axes, keys = make_case()
    res = mc.evaluate(models, axes, gains, ref.q_d, ref.p_d, RCFG, keys, chunk=CHUNK, mesh=plants.device_mesh())
    print(json.dumps({"chunk": res["chunk"], "devices": len(jax.devices()),
                      **{f: [float(x).hex() for x in res[f].ravel()] for f in ("rms", "max")},
                      **{f: res[f].astype(int).tolist() for f in ("saturated", "diverged")}}))
    """
)


@pytest.mark.slow
def test_sharded_over_two_host_devices_equals_unsharded(setup, sharded_proc):
    """Each chunk of 2 plants split one per forced host device, against the unsharded batch."""
    *_, (models, axes, keys, res) = setup
    out, err = sharded_proc.communicate(timeout=300)
    assert sharded_proc.returncode == 0, f"sharded run failed:\n{out}\n{err[-3000:]}"
    got = json.loads(out.strip().splitlines()[-1])
    assert got["devices"] == 2 and got["chunk"] == CHUNK
    for f in ("rms", "max"):
        two = np.array([float.fromhex(x) for x in got[f]]).reshape(res[f].shape)
        np.testing.assert_allclose(two, res[f], rtol=1e-12, atol=0, err_msg=f"{f}: sharded over 2 devices vs unsharded")
    np.testing.assert_array_equal(got["saturated"], res["saturated"])
    np.testing.assert_array_equal(got["diverged"], res["diverged"].astype(int))


@pytest.mark.parametrize(
    "params, key",
    [
        ({"payloads": {"dist": "uniform", "low": 0, "high": 1}}, "montecarlo.params.payloads"),
        ({"beta_e": {"dist": "lognormal", "scale": -0.3}}, "montecarlo.params.beta_e.scale"),
        ({"payload": {"dist": "uniform", "low": -10, "high": 250}}, "montecarlo.params.payload.low"),
        ({"P_s": {"dist": "truncnormal", "mean": 1, "std": -0.1, "low": 0.5, "high": 1.5}}, "montecarlo.params.P_s.std"),
        ({"V_t": {"dist": "uniform", "low": 0.0, "high": 2.0}}, "montecarlo.params.V_t.low"),
        ({"C_tm": {"dist": "normal", "std": 0.1}}, "montecarlo.params.C_tm.dist"),
        ({"friction": {"dist": "uniform", "low": 1.2, "high": 0.8}}, "montecarlo.params.friction.high"),
        ({"P_s": {"dist": "uniform", "low": 0.9, "high": 1.1, "per_joint": True}}, "montecarlo.params.P_s.per_joint"),
        ({"dead_zone": {"dist": "uniform", "low": 0.0, "hi": 2.0}}, "montecarlo.params.dead_zone"),
        ({"payload": {"dist": "lognormal", "scale": 0.2}}, "montecarlo.params.payload.median"),
    ],
)
def test_bad_specs_name_the_key(params, key):
    with pytest.raises(ValueError, match=key.replace(".", r"\.")):
        plants.parse_spec(params)
    with pytest.raises(config.ConfigError, match=key.replace(".", r"\.")):
        config.load(overrides={"montecarlo": {"params": params}})


def test_bad_montecarlo_settings_name_the_key():
    # Monte Carlo evaluates gain sets and does not tune: its former tuning table is an unknown key
    assert "robust" not in config.DEFAULTS["montecarlo"]
    with pytest.raises(config.ConfigError, match=r"montecarlo\.robust: unknown key"):
        config.load(overrides={"montecarlo": {"robust": {"risk": "mean"}}})
    with pytest.raises(config.ConfigError, match=r"montecarlo\.nn"):
        config.load(overrides={"montecarlo": {"nn": 3}})
    cfg = config.load(overrides={"montecarlo": {"params": {"payload": {"dist": "none"}}}})
    assert "payload" not in plants.parse_spec(cfg["montecarlo"]["params"]).names


def test_cvar_is_the_mean_of_the_worst_tail():
    from tuning.robust import risk_measure

    x = jnp.array([1.0, 5.0, 2.0, 4.0, 3.0, 0.0, 7.0, 6.0])
    assert float(risk_measure(x, "mean")) == pytest.approx(3.5)
    assert float(risk_measure(x, "cvar", 0.25)) == pytest.approx(6.5)
    assert float(risk_measure(x, "cvar", 1.0)) == pytest.approx(3.5)


def test_entropic_risk_lies_between_mean_and_max_with_softmax_gradient():
    from tuning.robust import risk_measure

    x = jnp.array([1.0, 5.0, 2.0, 4.0, 3.0, 0.0, 7.0, 6.0], dtype=jnp.float64)
    r = float(risk_measure(x, "entropic", temperature=1.0))
    assert 3.5 < r < 7.0
    # closed form: tau * log(mean exp(x / tau))
    assert r == pytest.approx(float(np.log(np.mean(np.exp(np.asarray(x))))), rel=1e-12)
    assert float(risk_measure(x, "entropic", temperature=1e3)) == pytest.approx(3.5, abs=1e-2)  # -> mean
    assert float(risk_measure(x, "entropic", temperature=1e-3)) == pytest.approx(7.0 - 1e-3 * np.log(8), abs=1e-9)
    assert float(risk_measure(jnp.full(8, 2.5), "entropic", temperature=0.3)) == pytest.approx(2.5, rel=1e-12)
    g = np.asarray(jax.grad(lambda v: risk_measure(v, "entropic", temperature=2.0))(x))
    w = np.exp(np.asarray(x) / 2.0)
    np.testing.assert_allclose(g, w / w.sum(), rtol=1e-12)  # each plant weighted by its softmax
    with pytest.raises(ValueError, match="risk must be one of"):
        risk_measure(x, "worst")


def test_the_robust_objective_prices_the_integral_rate_of_a_held_joint_alone():
    """With a joint the task holds still (J2 of the two-joint arm, its reference constant),
    ``make_spec`` prices that joint's integral rate alone, and the 'integral' term of ``hydrojax
    tune``'s robust objective (``robust_parts``) is ``integral_price`` of it against the start
    gains: zero there, and its gradient pulls the held joint's ω_n down and leaves the moving one's."""
    from tuning import params, robust

    from cases import two_joint_case

    jax.config.update("jax_enable_x64", True)
    case = two_joint_case(K_TEST, amplitude=(0.003, 0.0))
    model, gains, ref = case.model, case.gains, case.ref
    rcfg0 = RolloutConfig()
    held = robust.held_joints(model, ref.q_d, rcfg0.L)
    assert held.tolist() == [False, True]
    # the loop-margin hinges left out: this test is about the integral price
    rc = robust.RobustConfig(plants=2, windows=1, window_s=0.01, margin_points=2, integral_weight=0.1,
                             loop_margin_weight=0.0)
    rspec = robust.make_spec(model, ref, rcfg0, uncertainty=plants.parse_spec({}), plant_rcfg=rcfg0, rc=rc, skip_s=0.0, gains0=gains)
    np.testing.assert_array_equal(np.asarray(rspec.w_integral), [0.0, 0.1])
    bounds = params.default_bounds(gains, 10.0)
    nominal = lambda th: (0.0 * th.m_bar[0], {"terms": {}})  # noqa: E731
    parts = robust.robust_parts(nominal, model, lambda th: params.to_gains(th, bounds), weights=None, spec=rspec)
    assert set(parts) == {"nominal", "risk", "margin", "integral"}
    th0 = params.from_gains(gains, bounds)
    assert float(parts["integral"](th0)[0]) == pytest.approx(0.0, abs=1e-12)  # the θ round trip rounds
    g1 = gains._replace(omega_n=gains.omega_n * np.array([1.0, np.e]))
    th1 = params.from_gains(g1, bounds)
    price = float(robust.integral_price(g1, robust.integral_rate(gains), 0.1 * held))
    assert float(parts["integral"](th1)[0]) == pytest.approx(price, rel=1e-12) and price == pytest.approx(0.1, rel=1e-9)
    grad = jax.grad(lambda th: parts["integral"](th)[0])(th1)
    assert float(grad.omega_n[1]) > 0 and float(grad.omega_n[0]) == 0.0
