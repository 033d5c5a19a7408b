"""Test cases built from the library alone (no config, no command): the built-in arm, its
default gains and a circle of its [task] table; and a two-joint test arm (the built-in arm's base
yaw and lift, its wrist locked) for the closed-loop properties that do not depend on the arm:
gradients against finite differences, the linearisation, the loop's identities, identification."""

from __future__ import annotations

import functools
import pathlib
import tempfile
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hydrojax.arm import default_arm, default_gains, default_task
from hydrojax.controllers import Gains
from hydrojax.rollout import RolloutConfig
from hydrojax.task import CircleTask, Reference, make_reference
from hydrojax.types import Model, PlantOptions


class Case(NamedTuple):
    model: Model
    gains: Gains
    task: CircleTask
    ref: Reference
    rcfg: RolloutConfig


def q_nominal():
    """(n,) the built-in arm's nominal posture (the start of the inverse kinematics)."""
    return jnp.asarray(default_task()["q_nominal"])


def circle_case(revolutions: float, speed: float = CircleTask.speed, ramp: float = CircleTask.ramp,
                plant: PlantOptions = PlantOptions()) -> Case:
    """The built-in arm with its default gains on a circle of its [task] centre: ``revolutions``
    turns at ``speed`` [deg/s] after a start-up ramp of ``ramp`` [s], the default loop choices
    with ``plant``."""
    model = default_arm()
    task = CircleTask(centre=tuple(default_task()["centre"]), speed=speed, ramp=ramp, revolutions=revolutions)
    rcfg = RolloutConfig(plant=plant)
    return Case(model, default_gains(model.n), task, make_reference(model, task, rcfg.L, q_nominal=q_nominal()), rcfg)


# --- a two-joint arm for the closed-loop properties that do not depend on the arm ------------------

#: joints of the built-in arm that the two-joint arm keeps: the base yaw (a rotary motor) and the
#: lift (a cylinder), so both actuator kinds and a body with a parent are in every program
TWO_JOINTS = 2


def _rpy(R) -> list:
    """(3, 3) rotation → URDF roll-pitch-yaw (inverse of ``urdf.rpy_to_matrix``, |pitch| < π/2)."""
    return [float(np.arctan2(R[2, 1], R[2, 2])), float(-np.arcsin(np.clip(R[2, 0], -1, 1))),
            float(np.arctan2(R[1, 0], R[0, 0]))]


def _axis_rotation(axis, angle) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def two_joint_arm() -> Model:
    """``locked_arm(TWO_JOINTS)``: the built-in arm's base yaw and lift, joints 3-6 locked."""
    return locked_arm(TWO_JOINTS)


@functools.lru_cache(maxsize=None)
def locked_arm(keep: int) -> Model:
    """The built-in arm with joints keep+1..6 locked at its nominal posture: each becomes a fixed joint
    whose origin carries the locked rotation, and the URDF loader merges the links beyond it into
    the last kept joint's body (payload included). The first ``keep`` rows of the arm's actuator
    tables. ``locked_arm(1)`` is the base yaw alone, a single joint of constant inertia.

    Closed-loop programs of this arm compile 2-3x faster than the six-joint arm's (a 500-period
    reverse-mode value+grad: 12 s against 32 s) and run 5x faster, while taking every code path
    of the plant, the controller and the recursions. The properties that depend on the arm
    (Pinocchio parity, the circle, the tuned and default gains' numbers) stay on the built-in arm.
    """
    import xml.etree.ElementTree as ET

    from hydrojax.arm import DEFAULT_URDF, build_model, payload_of
    from hydrojax.io.urdf import load_urdf, rpy_to_matrix

    q_nom = np.asarray(default_task()["q_nominal"], float)
    tree = ET.parse(DEFAULT_URDF)
    moving = [j for j in tree.getroot().iter("joint") if j.get("type") != "fixed"]
    for j, q in zip(moving[keep:], q_nom[keep:]):
        assert j.get("type") in ("revolute", "continuous", "prismatic"), j.get("name")
        origin = j.find("origin")
        R = rpy_to_matrix([float(x) for x in origin.get("rpy", "0 0 0").split()])
        axis = [float(x) for x in j.find("axis").get("xyz").split()]
        if j.get("type") == "prismatic":  # the locked slide's offset along its axis
            xyz = np.asarray([float(x) for x in origin.get("xyz", "0 0 0").split()])
            origin.set("xyz", " ".join(repr(float(x)) for x in xyz + R @ (np.asarray(axis) * q)))
        else:
            origin.set("rpy", " ".join(repr(x) for x in _rpy(R @ _axis_rotation(axis, q))))
        j.set("type", "fixed")
        for tag in ("axis", "limit"):
            if j.find(tag) is not None:
                j.remove(j.find(tag))
    params = two_joint_params(keep)
    mass, p = payload_of(params)
    with tempfile.TemporaryDirectory() as d:
        path = pathlib.Path(d) / "two_joint_arm.urdf"
        tree.write(path)
        body = load_urdf(path, tool_link="tool", payload_mass=mass, payload_p=p)
    return build_model(body, params)


def two_joint_params(keep: int = TWO_JOINTS) -> dict:
    """The built-in arm's parameter tables (``hydrojax.arm.load_params`` form) cut to the
    two-joint arm (or ``locked_arm(keep)``): the first ``keep`` values of every per-joint list (a
    fresh copy per call)."""
    from hydrojax.arm import load_params

    params = load_params()
    for section in ("actuators", "nonlinearities"):
        params[section] = {k: (v[:keep] if isinstance(v, list) else v) for k, v in params[section].items()}
    return params


def two_joint_case(periods: int, plant: PlantOptions = PlantOptions(), amplitude=(0.003, 0.002),
                   frequency=(0.5, 0.7)) -> Case:
    """``two_joint_arm`` with the built-in arm's default gains of its two joints on a joint-space
    reference that starts at rest: q_d(t) = q0 + a (1 − cos 2π f t) per joint (a [rad, m],
    f [Hz]: peak speeds 9.4 mrad/s and 8.8 mm/s, the circle's 9.0 mrad/s and 7.6 mm/s on
    these joints), ``periods`` control
    periods; the tool targets p_d, R_d (one per sample) are the forward kinematics of q_d."""
    from hydrojax.rbda.kinematics import tool_pose

    model = two_joint_arm()
    rcfg = RolloutConfig(plant=plant)
    t = np.arange(periods + 1) * rcfg.L
    q0 = np.asarray(default_task()["q_nominal"], float)[:TWO_JOINTS]
    q_d = q0 + np.asarray(amplitude) * (1 - np.cos(2 * np.pi * np.asarray(frequency) * t[:, None]))
    q_d = jnp.asarray(q_d)
    T = jax.jit(jax.vmap(lambda q: tool_pose(model, q)))(q_d)
    ref = Reference(t=jnp.asarray(t), p_d=T[:, :3, 3], R_d=T[:, :3, :3], q_d=q_d)
    gains = Gains(*(g[:TWO_JOINTS] for g in default_gains(6)))
    return Case(model, gains, None, ref, rcfg)


def assert_gain_gradient_matches_fd(f, x0, grad, n: int, rtol: float, rel_step: float = 1e-6):
    """Central differences of f (flat gains (3n,) → () loss, jit-compiled) at x0 (3n,) with a
    step of ``rel_step`` × each gain against ``grad`` (3n,): the worst relative error, each entry
    relative to max(|fd|, 1e-3 · max |fd|), below ``rtol``; the message names the gain and joint."""
    grad = np.asarray(grad)
    x = np.asarray(x0)
    fd = np.zeros_like(grad)
    for i in range(x.size):
        e = np.zeros_like(x)
        e[i] = rel_step * x[i]
        fd[i] = (float(f(jnp.asarray(x + e))) - float(f(jnp.asarray(x - e)))) / (2 * e[i])
    names = [f"{k}[J{j + 1}]" for k in Gains._fields for j in range(n)]
    rel = np.abs(grad - fd) / np.maximum(np.abs(fd), 1e-3 * np.abs(fd).max())
    worst = int(np.argmax(rel))
    assert rel[worst] < rtol, f"dL/d{names[worst]}: AD {grad[worst]:.8e} vs FD {fd[worst]:.8e} (rel {rel[worst]:.1e})"


def write_files(d: pathlib.Path, files: dict) -> None:
    """Write a fuzz case's files under d: name → bytes (as is), a dict or list (as JSON) or text
    (with ``{d}`` replaced by the folder)."""
    import json

    for name, content in files.items():
        p = d / name
        p.parent.mkdir(parents=True, exist_ok=True)
        if isinstance(content, bytes):
            p.write_bytes(content)
        elif isinstance(content, (dict, list)):
            p.write_text(json.dumps(content))
        else:
            p.write_text(content.replace("{d}", str(d)))


@pytest.fixture(autouse=True)
def keep_float64():
    """Import into a test module: JAX back in float64 after each test (a command may switch its
    precision in-process)."""
    yield
    jax.config.update("jax_enable_x64", True)


def program_name(argv) -> str:
    """How the program of a fuzz case's ``argv`` is typed: ``hydrojax <command>``, the study's
    ``python -m`` line (``studies.<name>``) or that of the results page (``results``)."""
    from experiments.runtime import session

    if argv[0] == "results":
        return "python -m experiments.results"
    return session.study_prog(argv[0].split(".", 1)[1]) if argv[0].startswith("studies.") else f"hydrojax {argv[0]}"


def run_program(d: pathlib.Path, capsys, argv, files):
    """(exit code, captured output) of a fuzz case run in-process in folder d: its ``files``
    written, ``{d}`` replaced in ``argv``, an ``--out d/o`` added where the program has one."""
    from experiments.commands import cli
    from experiments.runtime import session

    write_files(d, files)
    argv = [a.replace("{d}", str(d)) for a in argv]
    if argv[0] not in ("config", "results") and "--out" not in argv:
        argv += ["--out", str(d / "o")]
    capsys.readouterr()
    if argv[0] == "results":
        from experiments import results

        rc = session.run_main(program_name(argv), results.main, argv[1:])
    elif argv[0].startswith("studies."):
        rc = session.run_study(argv[0].split(".", 1)[1], argv[1:])
    else:
        rc = cli.main(argv)
    return rc, capsys.readouterr()


def assert_refused_with_one_line(d: pathlib.Path, capsys, argv, files, *, code: int, pattern: str) -> None:
    """Run a fuzz case (``run_program``) and check it is refused as a user reads it: no
    traceback, exit ``code``, the last line of stderr the program's name then a message matching
    ``pattern``, and no lock left in the output folder."""
    import re

    from experiments.runtime.files import LOCK_NAME

    rc, got = run_program(d, capsys, argv, files)
    err = got.err
    assert "Traceback" not in err, err
    assert rc == code, err
    last = [ln for ln in err.splitlines() if ln.strip()][-1]
    assert last.startswith(f"{program_name(argv)}: "), last
    assert re.search(pattern, last), f"{pattern!r} not in {last!r}"
    assert not (d / "o" / LOCK_NAME).exists()


def refusal_tests(kinds: dict, *, least: int):
    """The two tests of a table of refusal cases, ``kinds``: kind → cases, each a tuple
    (id, command line, files, ..., exit code, regex on the last stderr line). Returns (the test
    that every kind has at least ``least`` cases and the ids are unique, the test parametrised
    over every case that it is refused with one clear line: ``assert_refused_with_one_line``),
    to be bound to test names in the module that holds the table."""
    cases = [c for group in kinds.values() for c in group]

    def every_kind_has_cases():
        assert all(len(group) >= least for group in kinds.values()), {k: len(v) for k, v in kinds.items()}
        assert len({c[0] for c in cases}) == len(cases)

    @pytest.mark.parametrize("case", cases, ids=[c[0] for c in cases])
    def refused_with_one_clear_line(case, tmp_path, capsys):
        argv, files, code, pattern = case[1], case[2], case[-2], case[-1]
        assert_refused_with_one_line(tmp_path, capsys, argv, files, code=code, pattern=pattern)

    return every_kind_has_cases, refused_with_one_clear_line
