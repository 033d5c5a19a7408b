"""``hydrojax bench``: the short mode runs, and the baseline it times agrees with the rollout.

No wall-clock assertions: timings depend on the machine; only results and the report's shape.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from experiments import bench, build, config
from hydrojax.rollout import rollout_jit


@pytest.fixture(scope="module")
def short_run():
    return build.build(config.load(overrides=bench._overrides(0.2)))


@pytest.mark.slow
def test_pinocchio_loop_matches_rollout(short_run):
    """The Python loop of pin.aba + numpy hydraulics is the same closed loop as the JAX rollout."""
    r = short_run
    K = 300
    traj = rollout_jit(r.model, r.gains, r.ref.q_d[: K + 1], r.rcfg)
    q_pin, _ = bench.pinocchio_loop(r.model, r.gains, r.ref.q_d, r.rcfg, K)
    diff = np.max(np.abs(q_pin - np.asarray(traj.q)))
    assert diff < bench.PIN_TOL, f"max joint difference Pinocchio loop vs rollout: {diff:.3e} rad"
    assert np.max(np.abs(q_pin[-1] - q_pin[0])) > 1e-6, "the arm should move over the horizon"


@pytest.mark.slow
def test_pinocchio_loop_with_substeps(short_run):
    import dataclasses

    r = short_run
    K = 100
    rcfg = dataclasses.replace(r.rcfg, plant=dataclasses.replace(r.rcfg.plant, substeps=3))
    traj = rollout_jit(r.model, r.gains, r.ref.q_d[: K + 1], rcfg)
    q_pin, _ = bench.pinocchio_loop(r.model, r.gains, r.ref.q_d, rcfg, K)
    assert np.max(np.abs(q_pin - np.asarray(traj.q))) < bench.PIN_TOL


@pytest.mark.slow
def test_kernel_count_reports_the_loop_body(short_run):
    r = short_run
    # the shapes of test_pinocchio_loop_matches_rollout (K = 300): the compile cache has the program
    c = rollout_jit.lower(r.model, r.gains, r.ref.q_d[:301], r.rcfg).compile()
    k = bench.count_kernels(c)
    assert len(k["while_bodies"]) >= 1 and all(n > 0 for n in k["while_bodies"]) and k["total"] >= max(k["while_bodies"])


@pytest.mark.slow
def test_short_mode_runs(tmp_path):
    assert bench.main(["--short", "--out", str(tmp_path)]) == 0
    res = json.loads((tmp_path / "bench.json").read_text())
    s64 = next(s for s in res["single"] if s["dtype"] == "float64")
    assert s64["pin_max_joint_diff"] < bench.PIN_TOL
    assert {s["dtype"] for s in res["single"]} == {"float32", "float64"}
    assert res["float32_vs_float64_tool_mm"] >= 0.0
    for m in res["montecarlo"]:
        assert "rows" in m, m.get("error")
        assert all(r["steps_per_s"] > 0 and r["diverged"] == 0 for r in m["rows"])
