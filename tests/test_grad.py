"""tuning.grad: 'auto' picks the mode by size; a bad name is an error. (Forward against reverse
mode through plain and checkpointed closed-loop rollouts: tests/test_tuning.py, whose compiled
programs it shares.)"""

from __future__ import annotations

import jax.numpy as jnp
import pytest

from tuning import grad


def test_auto_mode_picks_forward_for_few_parameters_and_reverse_for_many():
    assert grad.choose_mode(jnp.zeros(3)) == "fwd"
    assert grad.choose_mode({"a": jnp.zeros((6,)), "b": jnp.zeros((6,)), "c": jnp.zeros((6,))}) == "rev"
    assert grad.choose_mode(jnp.zeros(3), "rev") == "rev"
    with pytest.raises(ValueError, match="gradient mode"):
        grad.value_and_grad(lambda t: (jnp.sum(t), None), "sideways")
