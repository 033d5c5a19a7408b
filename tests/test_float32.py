"""The float32 rollout against float64 on the circle's first periods (the nominal plant: spool lag,
relief valves, directional efficiency, encoder quantisation and noise).

A float32 rollout sums the joint positions in compensated arithmetic (``hydrojax.rollout.compensates``,
``hydrojax.integrators.step_compensated``); ``RolloutConfig(compensated=False)`` gives the plain
float32 sums. Measured over the first 1 200 periods (float64 enabled, the same encoder noise: the
noise is drawn in float64 and rounded): max tool-position difference to float64 2.6e-4 mm
compensated, 3.7e-3 mm plain; over the whole circle (73 000 periods) 1.7e-3 mm against 1.0e-2 mm
(``python -m experiments.studies.precision``). ``TOL_MM`` lies between the two at 1 200 periods, ~4x
above the one and ~4x below the other, so the test fails if the compensation stops working.
The float64 numbers themselves are held by ``tests/test_period_regression.py``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

PERIODS = 1200
TOL_MM = 1e-3  # [mm] max |tool position float32 − float64| over PERIODS periods


def test_compensated_sum_keeps_the_increments_that_float32_drops():
    """20 000 increments of ~1e-5 onto 1.0 (a joint angle at 1 ms steps): plain float32 sums
    drift by ~1e-5 (about half of each increment's last bits lost, with a bias), the TwoSum
    compensated sum stays within half an ulp of the exact sum, and q + q_lo within 1e-11."""
    from hydrojax.integrators import two_sum

    k = np.arange(20000)
    d = (1e-5 * (1 + 0.5 * np.sin(k / 700))).astype(np.float32)
    exact = 1.0 + np.sum(d.astype(np.float64))
    plain = jax.lax.scan(lambda q, x: (q + x, None), jnp.float32(1.0), d)[0]
    (q, lo), _ = jax.lax.scan(lambda c, x: (two_sum(c[0], x + c[1]), None), (jnp.float32(1.0), jnp.float32(0.0)), d)
    assert q.dtype == lo.dtype == jnp.float32
    assert abs(float(plain) - exact) > 1e-6
    assert abs(float(q) - exact) <= 0.5 * np.spacing(np.float32(exact))
    assert abs(float(q) + float(lo) - exact) < 1e-11


@pytest.mark.slow  # three rollouts compiled: ~40 s on 2 cores
def test_float32_compensated_rollout_tracks_float64_and_plain_float32_does_not():
    from experiments.runtime import build, config
    from hydrojax.dynamics import tool_position
    from hydrojax.rollout import compensates, rollout_jit
    from hydrojax.task import revolutions_for
    from tuning.montecarlo import cast

    run = build.build(config.load(overrides={"task": {"revolutions": revolutions_for(0.3)}}))
    model, gains, q_d, rcfg = run.model, run.gains, run.ref.q_d[: PERIODS + 1], run.rcfg
    assert rcfg.plant.quantise and rcfg.plant.encoder_noise  # the nominal plant
    assert compensates(rcfg, jnp.float32) and not compensates(rcfg, jnp.float64)
    tool = jax.jit(jax.vmap(lambda q: tool_position(model, q)))
    ref = tool(rollout_jit(model, gains, q_d, rcfg).q)
    diff = {}
    for name, cfg in (("compensated", rcfg), ("plain", dataclasses.replace(rcfg, compensated=False))):
        traj = rollout_jit(*cast((model, gains, q_d), jnp.float32), cfg)
        assert traj.q.dtype == jnp.float32 and traj.P_L.dtype == jnp.float32, name
        assert not bool(traj.diverged), name
        diff[name] = float(jnp.max(jnp.linalg.norm(tool(traj.q.astype(jnp.float64)) - ref, axis=1))) * 1e3
    assert diff["compensated"] < TOL_MM, f"float32 (compensated) tool position {diff['compensated']:.2e} mm from float64"
    # the tolerance tells the paths apart: plain float32 sums drift beyond it
    assert diff["plain"] > TOL_MM, f"plain float32 within {diff['plain']:.2e} mm: the test no longer discriminates"
    assert diff["plain"] > 3 * diff["compensated"], diff
