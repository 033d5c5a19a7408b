"""The long-horizon training loss: one 20 s window with the valve's play on, as the robust
objective runs it when its windows are long enough for a valve cycle to build
(``tuning.robust.make_spec``: segment 0, ``hydrojax.rollout`` checkpointing every period). Its
gradient must be finite and match central differences (float64, the two-joint test arm with
hysteresis and threshold on)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cases import assert_gain_gradient_matches_fd, two_joint_case
from hydrojax.controllers import Gains
from hydrojax.types import PlantOptions
from tuning import losses

pytestmark = pytest.mark.slow

PERIODS = 20_000  # 20 s at L = 1 ms


def test_long_window_gradient_with_the_valve_play_matches_central_differences():
    case = two_joint_case(PERIODS, plant=PlantOptions(hysteresis=True, quantise=False))
    rcfg = dataclasses.replace(case.rcfg, segment=0)
    wref = losses.windows(case.ref, 1, PERIODS)
    skip = 500

    def flat_loss(x):
        return losses.windowed_loss(case.model, Gains(*jnp.split(x, 3)), wref, cfg=rcfg, weights=losses.LossWeights(), skip=skip)[0]

    x0 = jnp.concatenate(list(case.gains))
    f = jax.jit(flat_loss)
    val, rev = jax.jit(jax.value_and_grad(flat_loss))(x0)
    rev = np.asarray(rev)
    assert np.isfinite(float(val)) and np.all(np.isfinite(rev))
    assert_gain_gradient_matches_fd(f, x0, rev, 2, rtol=1e-4)
