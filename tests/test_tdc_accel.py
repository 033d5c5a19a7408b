"""TDC with a measured, low-pass filtered acceleration ("tdc_accel").

Checked against: eq. 7 (the pass-through filter gives it exactly), a plain numpy loop of the
filtered law written here, the continuous step response of the first-order lag, and the closed
loop on a short arc of the circle.
"""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hydrojax.task import revolutions_for
from test_controllers import (
    SEEDS,
    _assert_regime,
    _check_gain_gradients,
    _numpy_tdc_reference,
    _random_case,
    _rel_err,
    _rollout_jit,
    _u_max_for,
)

from cases import circle_case
from experiments.runtime import build, config
from experiments.runtime.config import ConfigError
from hydrojax.controllers import (
    DEFAULT_ACCEL_FILTER_HZ,
    KINDS,
    Gains,
    make_controller,
    tdc_accel_init,
    tdc_accel_update,
    tdc_init,
    tdc_update,
)
from hydrojax.controllers.tdc_accel import filter_pole, lowpass
from hydrojax.rollout import RolloutConfig, rollout_jit
from hydrojax.sensors import noise as plant_noise


def _numpy_filtered_reference(m_bar, zeta, omega_n, L, e0, u0, es, u_max, f_c):
    """Plain numpy loop: y(k) = a y(k−1) + (1−a) D²e(k−1), u(k) = u(k−1) + m̄[y + 2ζω_n De + ω_n² e]."""
    m_bar, zeta, omega_n, e0, u0, es = map(np.asarray, (m_bar, zeta, omega_n, e0, u0, es))
    a = math.exp(-2.0 * math.pi * f_c * L)

    def e(j):
        return es[j] if j >= 0 else e0

    us = np.empty_like(es)
    u_prev, y = u0.copy(), np.zeros_like(e0)
    for k in range(es.shape[0]):
        y = a * y + (1.0 - a) * (e(k - 1) - 2 * e(k - 2) + e(k - 3)) / L**2
        u = u_prev + m_bar * (y + 2 * zeta * omega_n * (e(k - 1) - e(k - 2)) / L + omega_n**2 * e(k - 1))
        u = np.minimum(np.maximum(u, -u_max), u_max)
        us[k] = u_prev = u
    return us


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("saturated", [False, True])
def test_pass_through_filter_is_eq7(seed, saturated):
    """f_c = inf: the filter passes the second difference through; the law is eq. 7 exactly."""
    gains, L, e0, u0, es = _random_case(seed)
    u_max = _u_max_for(saturated, gains, L, e0, u0, es)
    init, update = make_controller("tdc_accel", math.inf)
    us = _rollout_jit(update, gains, L, init(gains, L, e0, u0), es, u_max)
    ref = _numpy_tdc_reference(*gains, L, e0, u0, es, u_max)
    _assert_regime(ref, u_max, saturated)
    assert _rel_err(us, ref) < 1e-12, f"pass-through tdc_accel vs numpy eq. 7: {_rel_err(us, ref):.3e}"
    u7 = _rollout_jit(tdc_update, gains, L, tdc_init(e0, u0), es, u_max)
    assert _rel_err(us, u7) < 1e-12, "pass-through tdc_accel vs tdc_update"


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("saturated", [False, True])
def test_filtered_law_matches_numpy_loop(seed, saturated):
    gains, L, e0, u0, es = _random_case(seed)
    f_c = 0.1 / L  # a fifth of the Nyquist frequency: a = exp(-0.2 pi) = 0.53
    u_max = _u_max_for(saturated, gains, L, e0, u0, es)
    init, update = make_controller("tdc_accel", f_c)
    us = _rollout_jit(update, gains, L, init(gains, L, e0, u0), es, u_max)
    ref = _numpy_filtered_reference(*gains, L, e0, u0, es, u_max, f_c)
    _assert_regime(ref, u_max, saturated)
    assert _rel_err(us, ref) < 1e-12, f"tdc_accel vs numpy loop: {_rel_err(us, ref):.3e}"
    # the filter matters: the result is not eq. 7's
    assert _rel_err(us, _numpy_tdc_reference(*gains, L, e0, u0, es, u_max)) > 1e-3


@pytest.mark.parametrize("f_c", [5.0, 30.0, 200.0])
def test_filter_step_response_is_the_continuous_one(f_c):
    """A unit step of the second difference from sample 1 on gives y(k) = 1 − exp(−2π f_c k L),
    the step response of τ ẏ = x − y (τ = 1/(2π f_c)) at t = kL; through the controller's memory."""
    L, n, N = 2.0**-10, 2, 400  # [s] ~1 ms, a power of two: the errors and their differences are exact
    j = np.arange(N)
    es = L**2 * ((j + 1) * (j + 2) // 2)  # e(j) for j >= 0, e(j < 0) = 0: D²e = 1 rad/s² from e(0) on
    es = jnp.asarray(np.stack([es, -2.0 * es], axis=1))  # second joint: a step of -2
    gains = Gains(jnp.full(n, 0.01), jnp.full(n, 1.0), jnp.full(n, 20.0))

    def step(state, e_k):
        _, state = tdc_accel_update(gains, L, state, e_k, 1e9, f_c)
        return state, state.acc

    _, acc = jax.lax.scan(step, tdc_accel_init(jnp.zeros(n), jnp.zeros(n)), es)
    k = np.arange(N)  # acc after step k is ë_f(k−1); the step enters at k = 1
    closed = 1.0 - np.exp(-2.0 * np.pi * f_c * k * L)
    np.testing.assert_allclose(np.asarray(acc[:, 0]), closed, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(acc[:, 1]), -2.0 * closed, rtol=0, atol=2e-12)
    # the stand-alone filter: the same numbers from the same recursion
    a = filter_pole(f_c, L)
    y = jax.lax.scan(lambda y, x: (lowpass(y, x, a),) * 2, 0.0, jnp.ones(N))[1]
    np.testing.assert_allclose(np.asarray(y), 1.0 - np.exp(-2.0 * np.pi * f_c * (k + 1) * L), rtol=0, atol=1e-12)


def test_gradients_wrt_gains():
    _check_gain_gradients(lambda L: make_controller("tdc_accel", 0.1 / L))


# ---------------------------------------------------------------------------------------------
# validation: one list of kinds, the cut-off checked where it is set


def test_bad_cut_off_is_a_clear_error():
    for bad in (0.0, -5.0, float("nan"), "fast"):
        with pytest.raises(ValueError, match="accel_filter_hz"):
            make_controller("tdc_accel", bad)
    with pytest.raises(ValueError, match="Nyquist"):
        RolloutConfig(controller="tdc_accel", L=1e-3, accel_filter_hz=500.0)
    with pytest.raises(ValueError, match="accel_filter_hz"):
        RolloutConfig(accel_filter_hz=0.0)
    RolloutConfig(controller="tdc", L=1e-2, accel_filter_hz=DEFAULT_ACCEL_FILTER_HZ)  # unused: no Nyquist check
    assert RolloutConfig().accel_filter_hz == DEFAULT_ACCEL_FILTER_HZ


def test_config_kinds_and_cut_off():
    assert "tdc_accel" in KINDS
    for kind in KINDS:
        RolloutConfig(controller=kind)
        config.load(overrides={"controller": {"kind": kind}})
    with pytest.raises(ConfigError, match=r"controller\.kind.*tdc_accel"):
        config.load(overrides={"controller": {"kind": "lqr"}})
    with pytest.raises(ValueError, match="unknown controller kind.*tdc_accel"):
        make_controller("lqr")
    with pytest.raises(ConfigError, match=r"controller\.accel_filter_hz.*Nyquist.*500"):
        config.load(overrides={"controller": {"kind": "tdc_accel", "accel_filter_hz": 600.0}})
    with pytest.raises(ConfigError, match=r"controller\.accel_filter_hz"):
        config.load(overrides={"controller": {"accel_filter_hz": -1.0}})
    with pytest.raises(ConfigError, match=r"controller\.accel_filter_hz.*Nyquist"):  # the default 30 Hz at L = 50 ms
        config.load(overrides={"controller": {"kind": "tdc_accel", "L": 0.05}})
    cfg = config.load(overrides={"controller": {"kind": "tdc_accel", "accel_filter_hz": 100}})
    assert build.make_rollout_config(cfg).accel_filter_hz == 100.0
    cfg = config.load(overrides={"controller": {"kind": "tdc_accel"}})
    assert build.make_rollout_config(cfg).accel_filter_hz == DEFAULT_ACCEL_FILTER_HZ


# ---------------------------------------------------------------------------------------------
# closed loop

HORIZON = 0.4  # [s] of the circle


@pytest.fixture(scope="module")
def run():
    return circle_case(revolutions_for(HORIZON, 20.0), speed=20.0, ramp=0.1)


@pytest.mark.slow
def test_closed_loop_with_noise(run):
    """Under the arm's encoder noise tdc_accel (a low cut-off, 10 Hz) tracks about as eq. 7 does,
    without diverging, and its cut-off reaches the loop (the currents differ from eq. 7's)."""
    K = run.ref.q_d.shape[0] - 1
    noise = plant_noise(jax.random.PRNGKey(0), K, run.model.nl.encoder_noise)
    accel = dataclasses.replace(run.rcfg, controller="tdc_accel", accel_filter_hz=10.0)
    tr = {k: rollout_jit(run.model, run.gains, run.ref.q_d, c, noise) for k, c in (("tdc", run.rcfg), ("accel", accel))}
    rms = {}
    for k, t in tr.items():
        assert not bool(t.diverged), k
        assert np.all(np.isfinite(np.asarray(t.u))), k
        rms[k] = np.sqrt(np.mean((np.asarray(t.q) - np.asarray(run.ref.q_d[1:])) ** 2, axis=0))  # (n,) [rad]
    assert np.all(rms["accel"] < 2.0 * rms["tdc"]), (rms["accel"], rms["tdc"])
    du = np.max(np.abs(np.asarray(tr["accel"].u) - np.asarray(tr["tdc"].u)))
    assert du > 1e-3 * np.max(np.abs(np.asarray(tr["tdc"].u)))


# ---------------------------------------------------------------------------------------------
# the study's reductions (experiments/studies/accel_tdc.py)


def test_study_reductions_on_synthetic_signals(tmp_path):
    from experiments.studies import accel_tdc

    u = np.array([[0.0, 1.0], [0.5, 1.0], [-0.5, 3.0]])  # increments [0.5, 0], [-1, 2]
    np.testing.assert_allclose(accel_tdc.chatter_ma(u), [np.sqrt((0.25 + 1.0) / 2), np.sqrt(2.0)], rtol=1e-15)
    L, K = 1e-3, 6000
    t = np.arange(K) * L
    e = np.stack([1e-3 * t, np.zeros(K)], axis=1)  # joint a: a slow ramp; joint b: a burst of 22 Hz in [3, 4) s
    burst = (t >= 3.0) & (t < 4.0)
    e[burst, 1] = 1e-4 * np.sin(2 * np.pi * 22.0 * t[burst])
    o = accel_tdc.oscillation(e, L, 1000, end=K - 1, names=("a", "b"))
    assert o["joint"] == "b" and o["t_s"] == 3.0 and o["freq_hz"] == 22.0
    assert accel_tdc.oscillation(e, L, 0, end=1500, names=("a", "b")) is None  # shorter than two windows
    with pytest.raises(SystemExit):
        accel_tdc.main(["--cutoffs", "ten"])
    with pytest.raises(SystemExit):
        accel_tdc.main(["--cutoffs", "10,-3"])
