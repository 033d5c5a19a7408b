"""Feed-forward of the reference motion (``hydrojax.controllers.feedforward``, ``RolloutConfig.feedforward``).

Independent references: the TDC = PID identity with the feed-forward added to both; the law's
definition (u = u_fb + c·b with the feedback memory keeping u − u_ff) against a numpy loop of it;
the start at rest (the applied current starts at the holding current); the closed form of the
velocity coefficient; finite differences of the loss in the coefficient; the gains file round
trip. On the two-joint test arm (its base yaw motor and lift cylinder), float64.
"""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cases import two_joint_case
from hydrojax.controllers import GainsFF, feedforward, make_controller, tdc_init, with_ff
from hydrojax.hydraulics import no_load_speed
from hydrojax.rollout import RolloutConfig, rollout_jit
from tuning import losses, params

PERIODS = 1500


@pytest.fixture(scope="module")
def case():
    return two_joint_case(PERIODS)


def _cfg(case, kind, controller="tdc"):
    return dataclasses.replace(case.rcfg, feedforward=kind, controller=controller)


def test_velocity_coefficient_is_the_inverse_no_load_velocity_gain(case):
    """1/K_vel: the current whose no-load opening drives a unit speed; the no-load speed at u_max
    is K_vel·u_max (``hydraulics.no_load_speed``, an independent formula of the same quantity)."""
    hyd = case.model.hyd
    k = np.asarray(feedforward.velocity_coefficient(hyd))
    np.testing.assert_allclose(np.asarray(no_load_speed(hyd)) * k, np.asarray(hyd.u_max), rtol=1e-12)


def test_tdc_and_pid_agree_with_feed_forward(case):
    """The TDC = PID identity (eq. 9) holds with the feed-forward added to both laws."""
    g = with_ff(case.gains, feedforward.velocity_coefficient(case.model.hyd))
    a = rollout_jit(case.model, g, case.ref.q_d, _cfg(case, "velocity", "tdc"))
    b = rollout_jit(case.model, g, case.ref.q_d, _cfg(case, "velocity", "pid"))
    np.testing.assert_allclose(np.asarray(a.u), np.asarray(b.u), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(np.asarray(a.q), np.asarray(b.q), rtol=0, atol=1e-12)


def test_law_with_feed_forward_against_a_numpy_loop():
    """u(k) = clip(u_fb(k−1) + Δu(e) + u_ff(k)); the memory keeps u(k) − u_ff(k): a numpy loop of
    the definition over errors and feed-forward currents that drive the output into the clip."""
    rng = np.random.default_rng(4)
    n, K, L = 3, 400, 1e-3
    g = GainsFF(m_bar=jnp.asarray(rng.uniform(1e-3, 5e-3, n)), zeta=jnp.asarray(rng.uniform(0.5, 3, n)),
                omega_n=jnp.asarray(rng.uniform(5, 30, n)), ff=jnp.ones(n))
    es = rng.normal(0, 2e-3, (K, n))
    uff = 6.0 * np.sin(np.linspace(0, 6, K))[:, None] * np.ones(n)
    u_max = 5.0
    _, update = make_controller("tdc")

    def step(s, x):
        u, s = update(g, L, s, x[0], u_max, x[1])
        return s, u

    us = np.asarray(jax.lax.scan(step, tdc_init(jnp.zeros(n), jnp.zeros(n)), (jnp.asarray(es), jnp.asarray(uff)))[1])
    m, z, w = (np.asarray(x) for x in g[:3])
    ufb, e1, e2, e3 = np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n)
    ref = []
    for k in range(K):
        du = m * ((e1 - 2 * e2 + e3) / L**2 + 2 * z * w * (e1 - e2) / L + w**2 * e1)
        u = np.clip(ufb + du + uff[k], -u_max, u_max)
        ufb, e3, e2, e1 = u - uff[k], e2, e1, es[k]
        ref.append(u)
    assert np.abs(np.asarray(ref)).max() == pytest.approx(u_max)  # the clip is exercised
    np.testing.assert_allclose(us, np.asarray(ref), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("kind", ["velocity", "model"])
def test_start_at_rest_applies_the_holding_current(case, kind):
    """The first period applies the holding current plus the first increment, whatever u_ff(0):
    with a feed-forward whose first current is not 0 (the 'model' inversion holds the load) the
    first current equals the run's without feed-forward (the errors are zero at rest)."""
    c0 = rollout_jit(case.model, case.gains, case.ref.q_d, _cfg(case, "none"))
    g = with_ff(case.gains, feedforward.default_coefficient(kind, case.model.hyd))
    c1 = rollout_jit(case.model, g, case.ref.q_d, _cfg(case, kind))
    np.testing.assert_allclose(np.asarray(c1.u[0]), np.asarray(c0.u[0]), rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("kind", ["velocity", "model"])
def test_feed_forward_cuts_the_tracking_error(case, kind):
    """On this joint-space motion at the circle's speeds, the feed-forward of the reference speed
    cuts the joints' RMS tracking error at least 3× (the loop is type 2 on a flow valve: without
    it the speed is held by a standing error); the model's inversion at least as much again."""
    def rms(kind, g):
        t = rollout_jit(case.model, g, case.ref.q_d, _cfg(case, kind))
        assert not bool(t.diverged)
        return np.sqrt(np.mean((np.asarray(case.ref.q_d[1:]) - np.asarray(t.q)) ** 2, axis=0))

    base = rms("none", case.gains)
    got = rms(kind, with_ff(case.gains, feedforward.default_coefficient(kind, case.model.hyd)))
    assert np.all(got < base / 3), f"{kind}: joint RMS {got} vs without feed-forward {base}"


def test_loss_gradient_in_the_coefficient_matches_finite_differences(case):
    """d loss / d k_ff by AD through the rollout against central differences (float64)."""
    rcfg = dataclasses.replace(_cfg(case, "velocity"), plant=dataclasses.replace(case.rcfg.plant, quantise=False))
    k0 = feedforward.velocity_coefficient(case.model.hyd)

    def loss(k):
        return losses.tracking_loss(case.model, with_ff(case.gains, k), case.ref, cfg=rcfg)[0]

    f = jax.jit(loss)
    g = np.asarray(jax.jit(jax.grad(loss))(k0 * 0.8))
    for j in range(k0.shape[0]):
        h = 1e-6 * float(k0[j])
        e = jnp.zeros_like(k0).at[j].set(h)
        fd = (float(f(k0 * 0.8 + e)) - float(f(k0 * 0.8 - e))) / (2 * h)
        assert g[j] == pytest.approx(fd, rel=1e-4, abs=1e-9 * abs(fd) + 1e-12), f"joint {j}: AD {g[j]} vs FD {fd}"


def test_feed_forward_coefficients_are_tuned_in_their_own_box(case):
    """θ of ``GainsFF`` round-trips through the box and flattens to 4n."""
    g = with_ff(case.gains, feedforward.velocity_coefficient(case.model.hyd))
    b = params.make_bounds(g, 10.0)
    th = params.from_gains(g, b)
    back = params.to_gains(th, b)
    assert isinstance(back, GainsFF)
    for x, y in zip(back, g):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-12)
    flat = params.flatten(th)
    assert flat.shape == (4 * g.m_bar.shape[0],)
    assert isinstance(params.unflatten(flat, g.m_bar.shape[0]), GainsFF)


def test_gains_file_carries_the_feed_forward(tmp_path, case):
    """gains.json holds the kind and the coefficients; reading it back for another kind is an error
    that names both; the paper's controller's file has no coefficients."""
    from experiments.runtime import gains_io

    g = with_ff(case.gains, feedforward.velocity_coefficient(case.model.hyd))
    p = tmp_path / "gains.json"
    gains_io.save_gains(p, g, 1e-3, joint_names=["a", "b"], feedforward="velocity")
    data = json.loads(p.read_text())
    assert data["feedforward"] == "velocity" and len(data["ff"]) == 2 and "ff" in data["units"]
    back = gains_io.load_gains(p, 2, 1e-3, feedforward="velocity")
    np.testing.assert_allclose(np.asarray(back.ff), np.asarray(g.ff), rtol=1e-15)
    with pytest.raises(ValueError, match="feed-forward 'velocity'.*'none'"):
        gains_io.load_gains(p, 2, 1e-3, feedforward="none")
    gains_io.save_gains(p, case.gains, 1e-3, joint_names=["a", "b"])
    data = json.loads(p.read_text())
    assert data["feedforward"] == "none" and "ff" not in data
    with pytest.raises(ValueError, match="'none'.*'velocity'"):
        gains_io.load_gains(p, 2, 1e-3, feedforward="velocity")


def test_feedforward_needs_coefficients(case):
    with pytest.raises(ValueError, match="feed-forward coefficients"):
        rollout_jit(case.model, case.gains, case.ref.q_d, _cfg(case, "velocity"))
    with pytest.raises(ValueError, match="feedforward must be one of"):
        RolloutConfig(feedforward="acceleration")
