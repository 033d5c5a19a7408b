"""tuning.grad: forward and reverse mode agree through a closed-loop rollout; 'auto' picks by size."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tuning import grad


def test_auto_mode_picks_forward_for_few_parameters_and_reverse_for_many():
    assert grad.choose_mode(jnp.zeros(3)) == "fwd"
    assert grad.choose_mode({"a": jnp.zeros((6,)), "b": jnp.zeros((6,)), "c": jnp.zeros((6,))}) == "rev"
    assert grad.choose_mode(jnp.zeros(3), "rev") == "rev"
    with pytest.raises(ValueError, match="gradient mode"):
        grad.value_and_grad(lambda t: (jnp.sum(t), None), "sideways")


def test_forward_and_reverse_mode_agree_through_a_checkpointed_rollout():
    """d(loss)/d(gains) of a short closed loop (40 periods, nested checkpoints of 16): the two
    modes of ``value_and_grad`` against each other and the loss against a plain evaluation."""
    import hydrojax
    from hydrojax.controllers import Gains
    from hydrojax.rollout import RolloutConfig, rollout

    model = hydrojax.default_arm()
    n = model.n
    q0 = jnp.asarray([0.1, 0.5, 0.3, -0.4, 0.2, 0.1])
    t = jnp.arange(41) * 1e-3
    q_d = q0 + 0.02 * jnp.sin(2 * jnp.pi * t)[:, None] * jnp.ones(n)
    cfg = RolloutConfig(segment=16)
    base = Gains(m_bar=jnp.full(n, 2.0), zeta=jnp.full(n, 1.0), omega_n=jnp.full(n, 20.0))

    def loss_fn(scale):  # 3 parameters: one scale per gain kind
        g = Gains(m_bar=base.m_bar * scale[0], zeta=base.zeta * scale[1], omega_n=base.omega_n * scale[2])
        tr = rollout(model, g, q_d, cfg)
        loss = jnp.mean((tr.q - q_d[1:]) ** 2) * 1e6
        return loss, tr.diverged

    theta = jnp.asarray([1.0, 1.1, 0.9])
    (l_r, _), g_r = grad.value_and_grad(loss_fn, "rev")[0](theta)
    (l_f, _), g_f = grad.value_and_grad(loss_fn, "fwd")[0](theta)
    assert grad.choose_mode(theta) == "fwd"
    np.testing.assert_allclose(float(l_f), float(l_r), rtol=1e-12)
    np.testing.assert_allclose(float(l_r), float(loss_fn(theta)[0]), rtol=1e-12)
    assert np.all(np.isfinite(np.asarray(g_r))) and np.max(np.abs(np.asarray(g_r))) > 0
    np.testing.assert_allclose(np.asarray(g_f), np.asarray(g_r), rtol=1e-9, atol=1e-12 * np.abs(g_r).max())
