"""Controllers: TDC (eq. 7), velocity PID (eq. 8), position PID (eq. 10), gain maps (eq. 9).

Each law is compared with something independent: the other form of the same law, a plain numpy
loop written here, or numbers computed by hand.
"""

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from jax.test_util import check_grads  # noqa: E402

from hydrojax.controllers import (  # noqa: E402
    ControllerState,
    Gains,
    PIDGains,
    check_gains,
    make_controller,
    pid_init,
    pid_position_init,
    pid_position_update,
    pid_to_tdc,
    pid_update,
    tdc_init,
    tdc_to_pid,
    tdc_update,
)

N_JOINTS = 6
N_STEPS = 256
SEEDS = [0, 1, 2, 3]


# ---------------------------------------------------------------------------------------------
# helpers


def _random_case(seed, n=N_JOINTS, steps=N_STEPS):
    """Random gains, sampling time, start (e0, u0) and a random (rough + drifting) error sequence."""
    rng = np.random.default_rng(seed)
    gains = Gains(
        m_bar=rng.uniform(0.05, 2.0, n),  # [mA/(rad/s²)]
        zeta=rng.uniform(0.4, 1.5, n),  # [-]
        omega_n=rng.uniform(2.0, 40.0, n),  # [rad/s]
    )
    L = float(rng.uniform(5e-4, 1e-2))  # [s]
    drift = np.cumsum(rng.normal(0.0, 2e-4, (steps, n)), axis=0)
    es = 1e-2 * rng.normal(size=n) + drift + rng.normal(0.0, 5e-5, (steps, n))  # [rad]
    e0 = es[0] + rng.normal(0.0, 1e-4, n)
    u0 = rng.uniform(-3.0, 3.0, n)  # [mA]
    return jax.tree.map(jnp.asarray, gains), L, jnp.asarray(e0), jnp.asarray(u0), jnp.asarray(es)


def _rollout(update, gains, L, state0, es, u_max):
    """Current sequence u(0..N−1) of a controller fed the errors es (N, n), via lax.scan."""

    def step(state, e_k):
        u_k, state = update(gains, L, state, e_k, u_max)
        return state, u_k

    _, us = jax.lax.scan(step, state0, es)
    return us


_rollout_jit = jax.jit(_rollout, static_argnums=0)


def _u_max_for(saturated, gains, L, e0, u0, es):
    """Current limit [mA]: inactive, or per joint (n,) at the 70th percentile of |u| unsaturated,
    so that the output enters and leaves saturation many times."""
    if not saturated:
        return 1e9
    free = _numpy_tdc_reference(*gains, L, e0, u0, es, np.inf)
    return np.quantile(np.abs(free), 0.7, axis=0)


def _rel_err(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return np.max(np.abs(a - b)) / np.max(np.abs(b))


def _numpy_tdc_reference(m_bar, zeta, omega_n, L, e0, u0, es, u_max):
    """Plain numpy loop over eq. 7, indices as written: u(k) uses e(k−1), e(k−2), e(k−3), u(k−1).

    Errors before the start are e0 and u(−1) = u0; es[j] is e(j), measured at step j.
    """
    m_bar, zeta, omega_n, e0, u0, es = map(np.asarray, (m_bar, zeta, omega_n, e0, u0, es))
    steps = es.shape[0]

    def e(j):
        return es[j] if j >= 0 else e0

    us = np.empty_like(es)
    u_prev = u0.copy()
    for k in range(steps):
        u = u_prev + m_bar * (
            (e(k - 1) - 2 * e(k - 2) + e(k - 3)) / L**2
            + 2 * zeta * omega_n * (e(k - 1) - e(k - 2)) / L
            + omega_n**2 * e(k - 1)
        )
        u = np.minimum(np.maximum(u, -u_max), u_max)
        us[k] = u
        u_prev = u
    return us


# ---------------------------------------------------------------------------------------------
# eq. 9 gain maps


def test_tdc_to_pid_matches_eq9_by_hand():
    m_bar = np.array([0.3, 1.2])
    zeta = np.array([0.7, 1.1])
    omega_n = np.array([10.0, 25.0])
    L = 2e-3
    pid = tdc_to_pid(Gains(jnp.asarray(m_bar), jnp.asarray(zeta), jnp.asarray(omega_n)), L)
    # by hand: Kd = m̄/L; Kp = 2ζω_n Kd; Ki = ω_n² Kd
    Kd = np.array([0.3 / 2e-3, 1.2 / 2e-3])  # [150, 600]
    Kp = np.array([2 * 0.7 * 10.0 * 150.0, 2 * 1.1 * 25.0 * 600.0])  # [2100, 33000]
    Ki = np.array([100.0 * 150.0, 625.0 * 600.0])  # [15000, 375000]
    np.testing.assert_allclose(pid.Kd, Kd, rtol=1e-14, err_msg="Kd")
    np.testing.assert_allclose(pid.Kp, Kp, rtol=1e-14, err_msg="Kp")
    np.testing.assert_allclose(pid.Ki, Ki, rtol=1e-14, err_msg="Ki")
    np.testing.assert_allclose(pid.Kd, [150.0, 600.0], rtol=1e-14, err_msg="Kd literal")
    np.testing.assert_allclose(pid.Kp, [2100.0, 33000.0], rtol=1e-14, err_msg="Kp literal")
    np.testing.assert_allclose(pid.Ki, [15000.0, 375000.0], rtol=1e-14, err_msg="Ki literal")


@pytest.mark.parametrize("seed", SEEDS)
def test_gain_round_trip(seed):
    gains, L, *_ = _random_case(seed)
    back = pid_to_tdc(tdc_to_pid(gains, L), L)
    for name in Gains._fields:
        np.testing.assert_allclose(
            getattr(back, name), getattr(gains, name), rtol=1e-12, err_msg=f"TDC->PID->TDC {name}"
        )
    pid = tdc_to_pid(gains, L)
    again = tdc_to_pid(pid_to_tdc(pid, L), L)
    for name in PIDGains._fields:
        np.testing.assert_allclose(
            getattr(again, name), getattr(pid, name), rtol=1e-12, err_msg=f"PID->TDC->PID {name}"
        )


# ---------------------------------------------------------------------------------------------
# clean start


def test_clean_start_first_update_by_hand():
    m_bar = jnp.array([0.5, 2.0])
    zeta = jnp.array([0.8, 1.0])
    omega_n = jnp.array([10.0, 4.0])
    gains = Gains(m_bar, zeta, omega_n)
    L = 1e-3
    e0 = jnp.array([0.01, -0.02])  # [rad]
    u0 = jnp.array([1.5, -0.25])  # [mA]
    # by hand: u0 + m̄ ω_n² e0 = [1.5 + 0.5*100*0.01, -0.25 + 2*16*(-0.02)] = [2.0, -0.89]
    expected = np.array([2.0, -0.89])
    pid = tdc_to_pid(gains, L)
    cases = {
        "tdc": (tdc_init(e0, u0), lambda s: tdc_update(gains, L, s, e0, 100.0)),
        "pid": (pid_init(e0, u0), lambda s: pid_update(pid, L, s, e0, 100.0)),
        "pid_position": (
            pid_position_init(pid, L, e0, u0),
            lambda s: pid_position_update(pid, L, s, e0, 100.0),
        ),
    }
    for name, (state, upd) in cases.items():
        assert isinstance(state, ControllerState)
        u1, state = upd(state)
        np.testing.assert_allclose(u1, expected, rtol=1e-12, err_msg=f"{name}: first update")
        # a constant error keeps all differences zero: the second step adds the same amount
        u2, _ = upd(state)
        np.testing.assert_allclose(
            u2, [2.5, -1.53], rtol=1e-12, err_msg=f"{name}: second update, constant error"
        )


def test_init_broadcasts_scalar_u0_and_state_layout():
    e0 = jnp.array([0.1, 0.2, 0.3])
    s = tdc_init(e0, 0.0)
    for name in ControllerState._fields:
        if name == "acc":  # the filter memory of "tdc_accel" only: no leaf for eq. 7
            assert s.acc is None
            continue
        assert getattr(s, name).shape == (3,), name
    np.testing.assert_array_equal(s.e1, e0)
    np.testing.assert_array_equal(s.e2, e0)
    np.testing.assert_array_equal(s.e3, e0)
    np.testing.assert_array_equal(s.u_prev, 0.0)


def test_one_sample_delay_and_shift():
    """u(k) ignores e_k; e_k enters the memory as e(k−1) for the next step."""
    gains, L, e0, u0, es = _random_case(7)
    s = tdc_init(e0, u0)
    ua, sa = tdc_update(gains, L, s, es[3], 1e9)
    ub, sb = tdc_update(gains, L, s, es[3] + 1.0, 1e9)
    np.testing.assert_array_equal(ua, ub)
    np.testing.assert_array_equal(sa.e1, es[3])
    np.testing.assert_array_equal(sa.e2, e0)
    np.testing.assert_array_equal(sa.u_prev, ua)


# ---------------------------------------------------------------------------------------------
# TDC against an independent numpy loop


def _assert_regime(u, u_max, saturated):
    """The case exercises what it says: saturated part of the time, or never."""
    u = np.asarray(u)
    if saturated:
        frac = np.mean(np.abs(u) == u_max)
        assert 0.05 < frac < 0.95, f"saturation should be active part of the time, got {frac}"
    else:
        assert np.all(np.abs(u) < u_max)


def _tdc_case(seed, saturated):
    """A random case (``_random_case``), its current limit (``_u_max_for``) and the TDC law's
    currents on it: (case, u_max, u (K, n))."""
    case = _random_case(seed)
    gains, L, e0, u0, es = case
    u_max = _u_max_for(saturated, gains, L, e0, u0, es)
    return case, u_max, _rollout_jit(tdc_update, gains, L, tdc_init(e0, u0), es, u_max)


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("saturated", [False, True])
def test_tdc_matches_numpy_loop(seed, saturated):
    (gains, L, e0, u0, es), u_max, us = _tdc_case(seed, saturated)
    ref = _numpy_tdc_reference(*gains, L, e0, u0, es, u_max)
    _assert_regime(ref, u_max, saturated)
    assert _rel_err(us, ref) < 1e-12, f"TDC vs numpy eq. 7: rel err {_rel_err(us, ref):.3e}"


# ---------------------------------------------------------------------------------------------
# eq. 7 == eq. 8 under eq. 9


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("saturated", [False, True])
def test_tdc_equals_velocity_pid(seed, saturated):
    (gains, L, e0, u0, es), u_max, u_tdc = _tdc_case(seed, saturated)
    u_pid = _rollout_jit(pid_update, tdc_to_pid(gains, L), L, pid_init(e0, u0), es, u_max)
    _assert_regime(u_tdc, u_max, saturated)
    err = _rel_err(u_pid, u_tdc)
    assert err < 1e-12, f"velocity PID (eq. 8) vs TDC (eq. 7), saturated={saturated}: {err:.3e}"


# ---------------------------------------------------------------------------------------------
# position form


@pytest.mark.parametrize("seed", SEEDS)
def test_position_pid_equals_velocity_pid_unsaturated(seed):
    gains, L, e0, u0, es = _random_case(seed)
    pid = tdc_to_pid(gains, L)
    u_vel = _rollout_jit(pid_update, pid, L, pid_init(e0, u0), es, 1e9)
    u_pos = _rollout_jit(pid_position_update, pid, L, pid_position_init(pid, L, e0, u0), es, 1e9)
    err = _rel_err(u_pos, u_vel)
    assert err < 1e-10, f"position PID (eq. 10) vs velocity PID (eq. 8): rel err {err:.3e}"


def test_position_pid_saturated_stays_bounded():
    """A long, large error drives the output into the limit; the integral must not wind up."""
    rng = np.random.default_rng(11)
    n = 3
    gains = Gains(jnp.full(n, 0.5), jnp.full(n, 0.9), jnp.full(n, 10.0))
    L = 1e-3
    pid = tdc_to_pid(gains, L)
    u_max = 5.0
    e_hi = 0.2  # [rad]: Kp e alone is 2*0.9*10*500*0.2 = 1800 mA >> u_max
    es = np.concatenate([np.full((2000, n), e_hi), np.full((2000, n), -0.01)])
    es = jnp.asarray(es + rng.normal(0.0, 1e-5, es.shape))
    state0 = pid_position_init(pid, L, jnp.zeros(n), jnp.zeros(n))

    def step(state, e_k):
        u_k, state = pid_position_update(pid, L, state, e_k, u_max)
        return state, (u_k, state.integ)

    _, (us, integ) = jax.lax.scan(step, state0, es)
    us, integ = np.asarray(us), np.asarray(integ)
    assert np.all(np.isfinite(us)) and np.all(np.isfinite(integ))
    assert np.all(np.abs(us) <= u_max)
    assert np.all(us[10:2000] == u_max), "should sit at +u_max during the large error"
    # windup: a free integrator would reach 2000 * L * e_hi = 0.4 rad s; the clamp holds it where
    # the output entered saturation (within a couple of steps)
    assert np.max(np.abs(integ[:2000])) < 3 * L * e_hi
    # after the error reverses the output leaves +u_max at once (no windup to unwind) ...
    assert np.all(us[2003:] < u_max)
    # ... and ends at the negative limit (the small negative error integrates, Kp e ≈ −90 mA)
    assert np.all(us[-100:] == -u_max)


# ---------------------------------------------------------------------------------------------
# dispatcher


@pytest.mark.parametrize("kind", ["tdc", "pid", "pid_position"])
def test_make_controller_matches_direct(kind):
    gains, L, e0, u0, es = _random_case(5)
    init, update = make_controller(kind)
    us = _rollout_jit(update, gains, L, init(gains, L, e0, u0), es, 1e9)
    ref = _numpy_tdc_reference(*gains, L, e0, u0, es, 1e9)
    tol = 1e-10 if kind == "pid_position" else 1e-12
    assert _rel_err(us, ref) < tol, f"{kind} via make_controller vs numpy eq. 7"


def test_make_controller_unknown_kind():
    with pytest.raises(ValueError, match="unknown controller kind"):
        make_controller("lqr")


def test_traced_L_and_vmap_over_gains():
    gains, L, e0, u0, es = _random_case(9)
    init, update = make_controller("pid")

    @jax.jit
    def run(g, L):
        return _rollout(update, g, L, init(g, L, e0, u0), es, 1e9)

    batch = jax.tree.map(lambda x: jnp.stack([x, 1.1 * x]), gains)
    us = jax.vmap(run, in_axes=(0, None))(batch, L)
    for i in range(2):
        g = jax.tree.map(lambda x: x[i], batch)
        ref = _numpy_tdc_reference(*g, L, e0, u0, es, 1e9)
        assert _rel_err(us[i], ref) < 1e-12, f"vmapped member {i}"


# ---------------------------------------------------------------------------------------------
# gradients


@pytest.mark.parametrize("kind", ["tdc", "pid", "pid_position"])
def test_gradients_wrt_gains(kind):
    _check_gain_gradients(lambda L: make_controller(kind))


def _check_gain_gradients(controller):
    """``jax.test_util.check_grads`` (forward and reverse mode, against finite differences) of a
    loss of the unsaturated currents w.r.t. m̄, ζ, ω_n; ``controller(L)`` -> (init, update)."""
    gains, L, e0, u0, es = _random_case(3, steps=200)
    init, update = controller(L)
    w = jnp.asarray(np.random.default_rng(0).normal(size=es.shape))

    def loss(m_bar, zeta, omega_n):
        g = Gains(m_bar, zeta, omega_n)
        us = _rollout(update, g, L, init(g, L, e0, u0), es, 1e9)
        return jnp.mean(w * us) + 1e-3 * jnp.mean(us**2)

    check_grads(loss, tuple(gains), order=1, modes=["fwd", "rev"])


# ---------------------------------------------------------------------------------------------
# validation


def _good_gains(n=3):
    return Gains(np.full(n, 0.5), np.full(n, 0.9), np.full(n, 10.0))


def test_check_gains_accepts_valid():
    check_gains(_good_gains(), 1e-3)
    check_gains(jax.tree.map(jnp.asarray, _good_gains()), jnp.asarray(1e-3))


def test_check_gains_rejects_negative_m_bar():
    g = _good_gains()._replace(m_bar=np.array([0.5, -0.1, 0.5]))
    with pytest.raises(ValueError, match="m_bar"):
        check_gains(g, 1e-3)


def test_check_gains_rejects_nan_omega_n():
    g = _good_gains()._replace(omega_n=np.array([10.0, 10.0, np.nan]))
    with pytest.raises(ValueError, match="omega_n"):
        check_gains(g, 1e-3)


def test_check_gains_rejects_zero_L():
    with pytest.raises(ValueError, match=r"\bL\b"):
        check_gains(_good_gains(), 0.0)


def test_check_gains_rejects_bad_shapes():
    with pytest.raises(ValueError, match="zeta"):
        check_gains(_good_gains()._replace(zeta=np.full((3, 1), 0.9)), 1e-3)
    with pytest.raises(ValueError, match="same shape|share one shape"):
        check_gains(_good_gains()._replace(zeta=np.full(2, 0.9)), 1e-3)
    with pytest.raises(ValueError, match=r"\bL\b"):
        check_gains(_good_gains(), np.array([1e-3, 1e-3]))
