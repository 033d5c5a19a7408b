"""Tool paths as the task: CSV and segment input, resampling, start from rest, reach checks."""

import numpy as np
import pytest

from cases import q_nominal
from experiments.runtime import build, config
from hydrojax.arm import default_arm
from hydrojax.path import PathError, hermite, make_path_reference, read_path_csv, segments_path
from hydrojax.task import CircleTask, ik_residual, revolutions_for

CONFIGS = build.__file__.rsplit("/", 2)[0] + "/configs"


def _csv(tmp_path, text, name="p.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.fixture(scope="module")
def arm():
    return default_arm(), q_nominal()


def test_hermite_exact_on_samples_and_on_a_straight_line():
    t = np.array([0.0, 0.3, 1.0, 1.2, 2.0])
    y = np.column_stack([0.1 * t + 2.0, -0.05 * t, np.full_like(t, 1.9)])  # constant speed, uneven rate
    s = np.linspace(0, 2, 57)
    np.testing.assert_allclose(hermite(t, y, s), np.column_stack([0.1 * s + 2.0, -0.05 * s, np.full_like(s, 1.9)]),
                               rtol=0, atol=1e-14)
    yy = np.sin(t)[:, None]
    np.testing.assert_allclose(hermite(t, yy, t), yy, atol=1e-15)


def test_non_monotonic_time_names_the_line(tmp_path):
    p = _csv(tmp_path, "t,x,y,z\n0,2.6,0,1.95\n0.1,2.61,0,1.95\n0.1,2.62,0,1.95\n")
    with pytest.raises(PathError, match=r"p\.csv, line 4: time t = 0\.1 s does not increase"):
        read_path_csv(p)


def test_nan_and_missing_column_name_line_and_column(tmp_path):
    p = _csv(tmp_path, "t,x,y,z\n0,2.6,0,1.95\n0.1,nan,0,1.95\n")
    with pytest.raises(PathError, match=r"line 3: column x is nan"):
        read_path_csv(p)
    p = _csv(tmp_path, "t,x,z\n0,2.6,1.95\n0.1,2.6,1.95\n")
    with pytest.raises(PathError, match=r"line 1: missing columns \['y'\]"):
        read_path_csv(p)
    p = _csv(tmp_path, "t,x,y,z,roll\n0,2.6,0,1.95,0\n0.1,2.6,0,1.95,0\n")
    with pytest.raises(PathError, match="roll, pitch, yaw"):
        read_path_csv(p)


@pytest.mark.slow
def test_unreachable_point_names_the_line(tmp_path, arm):
    model, q_nom = arm
    rows = ["t,x,y,z"] + [f"{0.1 * i:.1f},{2.6 + 0.01 * i},0,1.95" for i in range(5)]
    rows += ["0.5,9.0,0,1.95", "0.6,2.66,0,1.95"]  # line 7: 9 m out, beyond the arm's reach
    task = read_path_csv(_csv(tmp_path, "\n".join(rows) + "\n"), ramp=0.1)
    with pytest.raises(PathError, match=r"line (6|7) \(path t = .* out of reach"):
        make_path_reference(model, task, 1e-2, q_nominal=q_nom)


@pytest.mark.slow
def test_path_reference_starts_at_rest_on_the_path(tmp_path, arm):
    model, q_nom = arm
    task = segments_path([2.6, -0.15, 1.95], [{"line": [2.7, -0.15, 1.95], "speed": 0.025},
                                              {"arc": [2.7, -0.10, 1.95], "angle": 90.0, "speed": 0.025}], ramp=1.0)
    ref = make_path_reference(model, task, 1e-3, q_nominal=q_nom)
    p = np.asarray(ref.p_d)
    assert ik_residual(model, ref) < 1e-9
    np.testing.assert_allclose(p[0], [2.6, -0.15, 1.95], atol=1e-15)
    v = np.diff(p, axis=0) / 1e-3
    speed = np.linalg.norm(v, axis=1)
    assert speed[0] < 1e-6 and abs(speed[-1] - 0.025) < 1e-4  # from rest to the path speed
    # the samples stay on the path: on the line (y = -0.15) or on the arc (radius 0.05 about its centre)
    r_arc = np.linalg.norm(p[:, :2] - [2.7, -0.10], axis=1)
    assert np.all(np.minimum(np.abs(p[:, 1] + 0.15), np.abs(r_arc - 0.05)) < 1e-6)
    assert 0 <= task.duration - ref.t[-1] < 1e-3


def test_segments_errors_name_the_segment():
    with pytest.raises(PathError, match=r"segment 2\)\.speed"):
        segments_path([0, 0, 0], [{"line": [1, 0, 0], "speed": 0.1}, {"line": [1, 1, 0], "speed": -1}])
    with pytest.raises(PathError, match=r"segment 1\): the current point"):
        segments_path([0, 0, 1], [{"arc": [0, 1, 0], "angle": 90.0, "speed": 0.1}])


def test_rect_cut_example_is_the_rounded_rectangle():
    cfg = config.load(f"{CONFIGS}/rect_cut.toml")
    task = build.parts(cfg).task
    p = task.p
    assert task.t[-1] == pytest.approx(1.314159 / 0.025, rel=1e-4)
    np.testing.assert_allclose(p.min(0), [2.4, -0.15, 1.95], atol=1e-9)
    np.testing.assert_allclose(p.max(0), [2.8, 0.15, 1.95], atol=1e-9)
    # rounded corners: nothing within the 50 mm corner radius's cut-off of the box corners
    for cx, cy in ((2.75, -0.10), (2.75, 0.10), (2.45, 0.10), (2.45, -0.10)):
        d = np.linalg.norm(p[:, :2] - [cx, cy], axis=1)
        assert d.max() > 0.05 and np.min(np.abs(d - 0.05)[d > 0.05 - 1e-9]) < 1e-9
        corner = np.array([cx + 0.05 * np.sign(cx - 2.6), cy + 0.05 * np.sign(cy)])
        assert np.linalg.norm(p[:, :2] - corner, axis=1).min() > 0.05 * (np.sqrt(2) - 1) - 1e-6
    with pytest.raises(config.ConfigError, match="task.path and task.segments"):
        config.load(f"{CONFIGS}/rect_cut.toml", {"task": {"segments": [{"line": [2.6, 0, 1.95], "speed": 0.1}],
                                                          "start": [2.5, 0, 1.95]}})


def test_a_circle_cut_to_a_duration_lasts_that_long():
    """revolutions_for inverts CircleTask.duration (the ramp costs ramp/2 of path time)."""
    for seconds, speed, ramp in ((72.4, 5.0, 2.0), (3.0, 20.0, 0.1), (10.0, 5.0, 0.0)):
        task = CircleTask.for_duration(seconds, speed=speed, ramp=ramp)
        assert task.duration == pytest.approx(seconds, rel=1e-12)
        assert task.speed == speed and task.ramp == ramp
    assert revolutions_for(72.0) == pytest.approx(1.0)  # the paper's circle: 72 s at 5 deg/s
    with pytest.raises(ValueError, match="no time to sweep"):
        revolutions_for(0.5, ramp=2.0)


def test_uneven_samples_stay_inside_the_box_of_their_neighbours():
    """Samples at t = 0, 0.05, 2.0 s (a 40:1 ratio of intervals): the resampled path stays inside
    the box of the two samples it joins, in every coordinate (a finite-difference tangent
    overshoots by tens of mm here), and is exact at the samples."""
    t = np.array([0.0, 0.05, 2.0, 2.1])
    y = np.array([[2.6, 0.0, 1.95], [2.62, 0.01, 1.95], [2.7, 0.2, 1.9], [2.71, 0.2, 1.9]])
    s = np.linspace(0, 2.1, 4001)
    p = hermite(t, y, s)
    i = np.clip(np.searchsorted(t, s, side="right") - 1, 0, len(t) - 2)
    lo, hi = np.minimum(y[i], y[i + 1]), np.maximum(y[i], y[i + 1])
    assert np.all(p >= lo - 1e-12) and np.all(p <= hi + 1e-12)
    np.testing.assert_allclose(hermite(t, y, t), y, atol=1e-15)


def test_a_corner_stays_on_its_segments(tmp_path, arm):
    """Three samples of a 90-degree corner 40 mm apart: each coordinate stops at the corner
    sample (its tangent is 0 where it turns), so the path runs along the two straight segments."""
    model, q_nom = arm
    rows = ["t,x,y,z", "0,2.6,0,1.95", "1.6,2.64,0,1.95", "3.2,2.64,0.04,1.95"]
    ref = make_path_reference(model, read_path_csv(_csv(tmp_path, "\n".join(rows) + "\n"), ramp=0.5), 1e-2, q_nominal=q_nom)
    p = np.asarray(ref.p_d)
    assert np.all(np.minimum(np.abs(p[:, 1]), np.abs(p[:, 0] - 2.64)) < 1e-9)


def test_a_path_its_samples_do_not_describe_is_refused_naming_the_line(tmp_path, arm):
    """A fast 40 mm step in x, then a slow diagonal: entering the diagonal, x still moves at the
    pace of the step while y starts from rest, so the C¹ curve bows 18 mm off the 57 mm chord,
    beyond the stated 5 %: refused, naming the line to sample more densely there."""
    model, q_nom = arm
    rows = ["t,x,y,z", "0,2.6,0,1.95", "0.4,2.64,0,1.95", "8.0,2.68,0.04,1.95", "8.4,2.68,0.08,1.95"]
    task = read_path_csv(_csv(tmp_path, "\n".join(rows) + "\n"), ramp=0.5)
    with pytest.raises(PathError, match=r"line 3 .*leaves the straight segment.*more densely"):
        make_path_reference(model, task, 1e-2, q_nominal=q_nom)


def test_angles_in_degrees_are_refused(tmp_path):
    rows = ["t,x,y,z,roll,pitch,yaw", "0,2.6,0,1.95,180,0,0", "1,2.61,0,1.95,180,0,0"]
    with pytest.raises(PathError, match=r"line 2: .*radians \(degrees given\?\)"):
        read_path_csv(_csv(tmp_path, "\n".join(rows) + "\n"))


def test_a_path_faster_than_the_arm_names_the_line(tmp_path, arm):
    """A 0.5 m step in 0.1 s: the lift and the arm joints would have to move several times their
    no-load speed; the error names the line and the joint."""
    model, q_nom = arm
    rows = ["t,x,y,z", "0,2.6,0,1.95", "1,2.6,0,1.95", "1.1,2.6,0,1.45", "2,2.6,0,1.45"]
    task = read_path_csv(_csv(tmp_path, "\n".join(rows) + "\n"), ramp=0.2)
    with pytest.raises(PathError, match=r"line [23] .*no-load speed"):
        make_path_reference(model, task, 1e-2, q_nominal=q_nom)
