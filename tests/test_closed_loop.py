"""Closed loop: TDC = PID in a rollout, IK, convergence, divergence flag, configs."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hydrojax.task import revolutions_for

from cases import circle_case, q_nominal, two_joint_case
from experiments.runtime import build, config
from experiments.runtime.config import ConfigError
from hydrojax.analysis import metrics
from hydrojax.controllers import Gains
from hydrojax.rollout import RolloutConfig, rollout_jit
from hydrojax.task import CircleTask, ik_residual, make_reference

HORIZON = 0.4  # [s] of the circle: short horizons only in tests


@pytest.fixture(scope="module")
def run():
    # a faster sweep (20 deg/s) so that a short horizon covers a real arc of the circle
    return circle_case(revolutions_for(HORIZON, 20.0), speed=20.0, ramp=0.1)


@pytest.fixture(scope="module")
def small():
    """The two-joint test arm (tests/cases.py), 0.4 s of its joint motion: for the identities of
    the loop that do not depend on the arm (its programs compile 2-3x faster)."""
    return two_joint_case(int(round(HORIZON / 1e-3)))


def _gains(run, scale=1.0):
    g = run.gains
    return g._replace(m_bar=g.m_bar * scale)


def test_reference_reproduces_the_circle(run):
    assert ik_residual(run.model, run.ref) < 1e-9  # [m]
    d = np.linalg.norm(np.asarray(run.ref.p_d) - np.asarray(run.task.centre), axis=1)
    np.testing.assert_allclose(d, run.task.radius, rtol=0, atol=1e-12)
    # starts at rest on the path: the first reference steps barely move
    assert np.max(np.abs(np.asarray(run.ref.q_d[1] - run.ref.q_d[0]))) < 1e-8


@pytest.mark.slow
def test_unreachable_circle_is_a_clear_error(run):
    task = CircleTask(centre=(9.0, 0.0, 1.0), radius=0.3, revolutions=0.001)
    with pytest.raises(ValueError, match="misses the circle|joint limits"):
        make_reference(run.model, task, 1e-3, q_nominal=q_nominal())


@pytest.mark.parametrize("kind", ["pid", "pid_position"])
def test_tdc_equals_pid_in_closed_loop(small, kind):
    """Unsaturated, eq. 7 and eq. 8 with eq. 9 (and eq. 10 discretised) are the same law."""
    a = rollout_jit(small.model, small.gains, small.ref.q_d, RolloutConfig(controller="tdc"))
    b = rollout_jit(small.model, small.gains, small.ref.q_d, RolloutConfig(controller=kind))
    assert not np.asarray(a.saturated).any()
    scale = np.max(np.abs(np.asarray(a.u)))
    np.testing.assert_allclose(np.asarray(b.u), np.asarray(a.u), rtol=0, atol=1e-10 * scale)
    np.testing.assert_allclose(np.asarray(b.q), np.asarray(a.q), rtol=0, atol=1e-12)


def test_checkpointed_rollout_with_a_remainder_equals_plain(small):
    """segment = 20 runs as 24 periods (whole blocks of 8) and K = 400 is not a multiple of 24: 17
    segments, the last padded, against the plain loop (values; the gradients of both are compared
    in tests/test_tuning.py)."""
    import dataclasses

    K = small.ref.q_d.shape[0] - 1
    from hydrojax.rollout import BLOCK, effective_segment

    S = effective_segment(K, 20)
    assert S == 24 and S % BLOCK == 0 and K % S != 0
    a = rollout_jit(small.model, small.gains, small.ref.q_d, small.rcfg)
    b = rollout_jit(small.model, small.gains, small.ref.q_d, dataclasses.replace(small.rcfg, segment=20))
    assert b.q.shape == a.q.shape
    for name in ("q", "v", "P_L", "u"):
        np.testing.assert_allclose(np.asarray(getattr(b, name)), np.asarray(getattr(a, name)), rtol=0,
                                   atol=1e-14 * max(1.0, float(np.max(np.abs(np.asarray(getattr(a, name)))))),
                                   err_msg=name)
    assert int(b.diverged_at) == int(a.diverged_at)


def test_blocked_rollout_equals_one_plain_scan(small):
    """The rollout's loop in blocks of BLOCK periods (plus the K % BLOCK left over) against one
    ``lax.scan`` over all K periods of the same ``control_period``: the same numbers."""
    from hydrojax import rollout as R

    K = 8 * 37 + 3
    q_d = small.ref.q_d[: K + 1]
    assert K % R.BLOCK != 0
    got = rollout_jit(small.model, small.gains, q_d, small.rcfg, jnp.zeros((K, small.model.n)))

    @jax.jit
    def plain(model, gains, q_d):
        carry = R.initial_carry(model, gains, q_d[0], cfg=small.rcfg)
        step = lambda c, x: R.control_period(model, gains, small.rcfg, c, x, jnp.zeros_like(x))
        return jax.lax.scan(step, carry, q_d[:-1])[1]

    q, v, P_L, u, sat, div = plain(small.model, small.gains, q_d)
    assert got.q.shape == (K, small.model.n)
    for name, a, b in (("q", got.q, q), ("v", got.v, v), ("P_L", got.P_L, P_L), ("u", got.u, u)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-13, atol=0, err_msg=name)
    np.testing.assert_array_equal(np.asarray(got.saturated), np.asarray(sat))
    assert bool(got.diverged) == bool(np.any(div))


@pytest.mark.slow
def test_error_shrinks_when_gains_grow(run):
    """Within the stable range, a larger m̄ (all PID gains scale with it) tracks better."""
    errs = []
    for s in (0.25, 0.5, 1.0):
        tr = rollout_jit(run.model, _gains(run, s), run.ref.q_d, run.rcfg)
        assert not bool(tr.diverged) and not np.asarray(tr.tripped).any()
        errs.append(metrics.table1(run.model, tr, run.ref)["errors_mm"]["rms_3d"])
    assert errs[0] > errs[1] > errs[2], errs


@pytest.mark.slow
def test_destabilising_gains_are_flagged(run):
    g = Gains(m_bar=run.gains.m_bar * 300, zeta=run.gains.zeta * 0.05, omega_n=run.gains.omega_n * 20)
    tr = rollout_jit(run.model, g, run.ref.q_d, run.rcfg)
    assert bool(tr.diverged)
    assert int(tr.diverged_at) < tr.q.shape[0]
    for leaf in (tr.q, tr.v, tr.P_L):
        assert np.all(np.isfinite(np.asarray(leaf))), "a diverged run must stay finite (frozen)"
    res = metrics.table1(run.model, tr, run.ref)
    assert res["diverged"] and np.isnan(res["errors_mm"]["rms"]["x"])
    assert np.asarray(tr.tripped).any() and res["diverged_by"], "a diverged run must say which guard stopped it"


def test_guard_flags_name_the_guard_and_the_joint(run):
    """Each guard on a state built to break exactly it, on one joint: only that row and column."""
    from hydrojax import rollout as R
    from hydrojax.types import PlantState

    m, cfg, n = run.model, run.rcfg, run.model.n
    q = (m.body.q_min + m.body.q_max) / 2
    ok = PlantState(q=q, v=jnp.zeros(n), P_L=jnp.zeros(n), x_v=jnp.zeros(n))
    p_max, v_max = R.guard_bounds(m, cfg)
    e0 = jnp.zeros(n)
    cases = {
        "non-finite": (ok._replace(v=ok.v.at[0].set(jnp.nan)), e0, 0),
        "pressure": (ok._replace(P_L=ok.P_L.at[2].set(-1.01 * p_max[2])), e0, 2),
        "speed": (ok._replace(v=ok.v.at[3].set(1.01 * v_max[3])), e0, 3),
        "joint range": (ok._replace(q=q.at[1].set(m.body.q_max[1] + 1.01 * cfg.q_margin)), e0, 1),
        "tracking error": (ok, e0.at[4].set(-1.01 * cfg.e_guard), 4),
    }
    assert not np.asarray(R.guard_flags(m, cfg, ok, e=e0)).any()
    assert R.describe_trip(R.guard_flags(m, cfg, ok, e=e0)) is None
    for guard, (state, e, j) in cases.items():
        want = np.zeros((len(R.GUARDS), n), bool)
        want[R.GUARDS.index(guard), j] = True
        np.testing.assert_array_equal(np.asarray(R.guard_flags(m, cfg, state, e=e)), want, err_msg=guard)
        names = m.body.joint_names
        assert R.describe_trip(want, names) == f"{guard} on {names[j]}"


@pytest.mark.parametrize(
    "override,match",
    [
        ({"arm": {"payload": -5.0}}, "arm.payload"),
        ({"plant": {"substeps": "ten"}}, "plant.substeps"),
        ({"plant": {"flwo": "linear"}}, "plant.flwo: unknown key"),
        ({"controller": {"m_bar": [-1.0]}}, "controller.m_bar"),
        ({"task": {"radius": 0.0}}, "task.radius"),
        ({"nonsense": {}}, "nonsense: unknown key"),
    ],
)
def test_config_errors_name_the_key(override, match):
    with pytest.raises(ConfigError, match=match):
        config.load(overrides=override)


def test_config_file_errors(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[plant]\nintegrator = 'euler'\n")
    with pytest.raises(ConfigError, match="plant.integrator"):
        config.load(p)
    with pytest.raises(ConfigError, match="not found"):
        config.load(tmp_path / "missing.toml")


def test_shipped_configs_load():
    from pathlib import Path

    files = sorted((Path(build.__file__).parents[1] / "configs").glob("*.toml"))
    assert files, "experiments/configs/ ships at least the paper's task"
    for f in files:
        config.load(f)


@pytest.mark.slow
def test_simulate_command_writes_results(tmp_path):
    from experiments.commands import simulate

    cfg = tmp_path / "short.toml"
    cfg.write_text("[task]\nrevolutions = 0.01\nramp = 0.2\n")
    assert simulate.main(["--config", str(cfg), "--out", str(tmp_path), "--no-figures"]) == 0
    res = json.loads((tmp_path / "results.json").read_text())
    for stat in ("rms", "max"):
        for ax in "xyz":
            assert np.isfinite(res["errors_mm"][stat][ax])
    gains = json.loads((tmp_path / "gains.json").read_text())
    np.testing.assert_allclose(gains["Kd"], np.asarray(gains["m_bar"]) / gains["L"])
