"""The designed experiment: per-joint multi-sines with disjoint frequencies inside the joints'
range and speed, written as joint references that a config's [task] joints runs as they are
(forward kinematics as the tool targets); bad joint files name their line."""

import numpy as np
import pytest

from cases import q_nominal
from experiments.runtime import build, config
from hydrojax.arm import default_arm
from hydrojax.dynamics import tool_pose
from hydrojax.hydraulics import no_load_speed
from hydrojax.joint_path import make_joint_reference, read_joint_csv, write_joint_csv
from hydrojax.path import PathError
from tuning import excite


@pytest.fixture(scope="module")
def arm():
    return default_arm()


def test_multisine_has_disjoint_joint_frequencies_and_starts_and_ends_at_rest():
    L, K, n = 1e-3, 6000, 6
    t, x, freqs = excite.multisine(K, L, n, f_min=0.2, f_max=2.0, fade=1.0)
    assert x.shape == (K + 1, n) and t[-1] == pytest.approx(6.0)
    np.testing.assert_allclose(np.max(np.abs(x), 0), 1.0)
    np.testing.assert_allclose(x[[0, -1]], 0.0, atol=1e-12)
    np.testing.assert_allclose(np.diff(x[:3], axis=0), 0.0, atol=1e-6)  # at rest: quintic fade
    allf = np.concatenate(freqs)
    assert len(np.unique(np.round(allf, 9))) == allf.size  # no frequency shared by two joints
    assert allf.min() >= 0.2 - 1e-12 and allf.max() <= 2.0 + 1e-12
    # orthogonal over the sine period: the joints' signals are nearly uncorrelated
    c = np.corrcoef(x.T)
    assert np.max(np.abs(c - np.eye(n))) < 0.15, c


def test_amplitudes_respect_range_and_speed(arm):
    L, K = 1e-3, 6000
    _, x, _ = excite.multisine(K, L, arm.n, f_min=0.2, f_max=2.0, fade=1.0)
    q_c = np.asarray(q_nominal())
    lo, hi = np.asarray(arm.body.q_min), np.asarray(arm.body.q_max)
    v = np.asarray(no_load_speed(arm.hyd))
    a = excite.amplitudes(x, L, q_c, lo, hi, v, 0.3, 0.2)
    q = q_c + a * x
    room = np.minimum(q_c - lo, hi - q_c)
    assert np.all(np.max(np.abs(q - q_c), 0) <= 0.3 * room + 1e-12)
    assert np.all(np.max(np.abs(np.diff(q, axis=0)), 0) / L <= 0.2 * v * (1 + 1e-9))
    # each joint at one of its two limits: range or speed binds
    binds = np.isclose(np.max(np.abs(q - q_c), 0), 0.3 * room) | np.isclose(np.max(np.abs(np.diff(q, axis=0)), 0) / L, 0.2 * v)
    assert binds.all()
    with pytest.raises(ValueError, match="no room"):
        excite.amplitudes(x, L, lo, lo, hi, v, 0.3, 0.2)


def test_joint_references_run_as_written_with_their_forward_kinematics(tmp_path, arm):
    L, K = 1e-3, 1500
    t, x, _ = excite.multisine(K, L, arm.n, f_min=1.0, f_max=8.0, fade=0.5)
    q_c = np.asarray(q_nominal())
    q = q_c + excite.amplitudes(x, L, q_c, np.asarray(arm.body.q_min), np.asarray(arm.body.q_max),
                                np.asarray(no_load_speed(arm.hyd)), 0.1, 0.1) * x
    path = write_joint_csv(tmp_path / "ex.csv", t, q)
    ref = make_joint_reference(arm, read_joint_csv(path, arm.n), L)
    np.testing.assert_allclose(np.asarray(ref.q_d), q, atol=1e-9)  # the CSV is at the control period
    k = 700
    T = np.asarray(tool_pose(arm, ref.q_d[k]))
    np.testing.assert_allclose(np.asarray(ref.p_d[k]), T[:3, 3], atol=1e-12)
    np.testing.assert_allclose(np.asarray(ref.R_d[k]), T[:3, :3], atol=1e-12)
    # through a config: [task] joints, relative to the config file
    (tmp_path / "c.toml").write_text('[task]\njoints = "ex.csv"\n')
    cfg = config.load(str(tmp_path / "c.toml"))
    run = build.build(cfg)
    np.testing.assert_allclose(np.asarray(run.ref.q_d), q, atol=1e-9)
    assert run.task.p is not None and run.task.duration == pytest.approx(1.5)


def test_bad_joint_files_name_the_line(tmp_path, arm):
    bad = tmp_path / "bad.csv"
    bad.write_text("t,q_1,q_2\n0,0,0\n")
    with pytest.raises(PathError, match="line 1: expected the columns"):
        read_joint_csv(bad, arm.n)
    t = np.arange(3) * 0.1
    q = np.tile(np.asarray(q_nominal()), (3, 1))
    write_joint_csv(bad, t, q)
    lines = bad.read_text().splitlines()
    lines[2] = lines[2].replace("0.1,", "0.0,", 1)
    bad.write_text("\n".join(lines) + "\n")
    with pytest.raises(PathError, match="line 3: time"):
        read_joint_csv(bad, arm.n)
    q[2, 0] = float(arm.body.q_max[0]) + 0.1
    write_joint_csv(bad, t, q)
    with pytest.raises(PathError, match="line 4 .*outside its limits"):
        make_joint_reference(arm, read_joint_csv(bad, arm.n), 0.1)
    q[2, 0] = q[1, 0] + 10.0  # far too fast
    q[2, 0] = min(q[2, 0], float(arm.body.q_max[0]) - 1e-3)
    write_joint_csv(bad, t, q)
    with pytest.raises(PathError, match="no-load speed"):
        make_joint_reference(arm, read_joint_csv(bad, arm.n), 1e-3)
