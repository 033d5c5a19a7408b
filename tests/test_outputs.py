"""One output discipline for every command and study: the same output-folder faults, refused the
same way before any work.

Every ``hydrojax`` command that writes files and every study under ``experiments/studies`` is run
in-process (``experiments.commands.cli.run_command`` / ``run_study``, the path ``hydrojax <command>`` and
``python -m experiments.studies.<name>`` take) against each fault of ``FAULTS``: ``--out`` is a
file, lies under a file, cannot be written, or is locked by a live run. Each must end with exit 2
and one line ``<program>: --out <path>: <reason>``, leave no lock and no file behind, and do so
before any computation (the whole matrix runs in seconds: nothing is compiled).
"""

from __future__ import annotations

import json
import os
import socket
import sys
import time
from pathlib import Path

import jax
import pytest

from experiments.commands import cli
from experiments.runtime import errors, files, session

# the command lines (before --out): each would run its whole work if --out were fine
COMMANDS = {
    "simulate": ["simulate"],
    "tune": ["tune"],
    "stability": ["stability"],
    "montecarlo": ["montecarlo"],
    "identify": ["identify", "--log", "{d}/in/l.csv"],
    "excite": ["excite"],
    "validate": ["validate"],
    "bench": ["bench", "--short"],
}
STUDIES = ["accel_tdc", "certificate", "close_loop", "compare_optimisers", "default_gains", "plausibility", "precision", "runtimes"]
FILE_OUT = ["bench_grad"]  # a study whose --out is a file (JSON rows appended)


def _live_lock(folder):
    folder.mkdir(parents=True, exist_ok=True)
    (folder / files.LOCK_NAME).write_text(json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                                                       "command": "tune", "started": "now"}))


# (id, --out path relative to the case folder or absolute, setup(d), regex of the reason)
FAULTS = [
    ("out-is-a-file", "{d}/f", lambda d: (d / "f").write_text("x"), r"exists and is not a folder"),
    ("out-under-a-file", "{d}/f/sub", lambda d: (d / "f").write_text("x"), r"cannot create the folder"),
    ("out-not-writable", "/proc/self", None, r"cannot write in the folder"),
    ("out-locked", "{d}/o", lambda d: _live_lock(d / "o"), r"in use by another run \(hydrojax tune, pid"),
]


@pytest.fixture(autouse=True)
def _keep_float64():
    yield
    jax.config.update("jax_enable_x64", True)  # a command may switch precision in-process


def _run(kind, name, argv, capsys):
    capsys.readouterr()
    rc = cli.run_command(argv[0], argv[1:]) if kind == "command" else session.run_study(name, argv)
    return rc, capsys.readouterr().err


def _programs():
    for name, argv in COMMANDS.items():
        yield "command", name, argv
    for name in STUDIES:
        yield "study", name, []


PROGRAMS = list(_programs())


def test_every_program_is_covered():
    """Every command that writes files and every study module is in this matrix."""
    studies = {p.stem for p in (Path(cli.__file__).parents[1] / "studies").glob("*.py") if p.stem != "__init__"}
    assert studies == set(STUDIES) | set(FILE_OUT)
    assert set(COMMANDS) == set(cli.COMMANDS) - {"config"}  # config show prints to stdout only


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc/self: a folder no one can write in")
@pytest.mark.parametrize("fault", FAULTS, ids=[f[0] for f in FAULTS])
@pytest.mark.parametrize("program", PROGRAMS, ids=[p[1] for p in PROGRAMS])
def test_output_folder_faults_refused_before_any_work(program, fault, tmp_path, capsys, monkeypatch):
    kind, name, argv = program
    from experiments.runtime import build

    def work(*a, **kw):  # the first computation of every program: the reference's IK, or validate's comparison
        raise AssertionError("the work began before --out was checked")

    for target, attr in ((build, "build"), (build, "task_reference")):
        monkeypatch.setattr(target, attr, work)
    monkeypatch.setattr("experiments.commands.validate.compare", work)
    _, out, setup, reason = fault
    (tmp_path / "in").mkdir()
    (tmp_path / "in" / "l.csv").write_text("t,q_1,u_1\n0,0,0\n")
    if setup is not None:
        setup(tmp_path)
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    out = out.replace("{d}", str(tmp_path))
    t0 = time.perf_counter()
    rc, err = _run(kind, name, [a.replace("{d}", str(tmp_path)) for a in argv] + ["--out", out], capsys)
    assert "Traceback" not in err, err
    assert rc == errors.EXIT_USAGE, err
    line = err.strip().splitlines()[-1]
    prog = f"hydrojax {argv[0]}" if kind == "command" else session.study_prog(name)
    assert line.startswith(f"{prog}: --out {out}: "), line
    assert __import__("re").search(reason, line), line
    after = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    assert after == before, "a refused run wrote something"
    assert time.perf_counter() - t0 < 60.0  # refused before any computation (nothing compiled)


@pytest.mark.parametrize("fault", ["is-a-folder", "under-a-file", "locked"])
def test_a_study_whose_out_is_a_file(fault, tmp_path, capsys):
    (tmp_path / "f").write_text("x")
    (tmp_path / "dir").mkdir()
    out = {"is-a-folder": tmp_path / "dir", "under-a-file": tmp_path / "f" / "rows.json",
           "locked": tmp_path / "dir" / "rows.json"}[fault]
    if fault == "locked":
        (tmp_path / "dir" / ".rows.json.lock").write_text(json.dumps(
            {"pid": os.getpid(), "host": socket.gethostname(), "command": session.study_prog("bench_grad")}))
    rc, err = _run("study", "bench_grad", ["--out", str(out)], capsys)
    assert rc == 2 and "Traceback" not in err, err
    line = err.strip().splitlines()[-1]
    assert line.startswith(f"{session.study_prog('bench_grad')}: --out {out if fault != 'locked' else out.parent}"), line
    assert {"is-a-folder": "is a folder", "under-a-file": "exists and is not a folder",
            "locked": "in use by another run (python -m experiments.studies.bench_grad"}[fault] in line


@pytest.mark.parametrize("fault", ["is-a-folder", "under-a-file", "not-writable"])
def test_simulate_log_checked_with_the_out_folder(fault, tmp_path, capsys):
    """``simulate --log F.csv``: the file's folder checked before any work, as --out is."""
    (tmp_path / "f").write_text("x")
    log = {"is-a-folder": tmp_path, "under-a-file": tmp_path / "f" / "run.csv",
           "not-writable": "/proc/self/run.csv"}[fault]
    rc, err = _run("command", "simulate", ["simulate", "--log", str(log), "--out", str(tmp_path / "o")], capsys)
    assert rc == 2 and "Traceback" not in err, err
    line = err.strip().splitlines()[-1]
    assert line.startswith(f"hydrojax simulate: --log {log}: "), line
    assert not (tmp_path / "o").exists()


def test_strict_json_everywhere_in_the_sources():
    """No JSON written by hand: every ``json.dump`` / ``json.dumps`` in the package either goes to
    a parent process (the bench's and studies' child lines, read by ``json.loads``) or is strict
    (``allow_nan=False``); files go through ``files.write_json`` (strict, ``non_finite``)."""
    import ast

    root = Path(cli.__file__).resolve().parents[2]
    loose = []
    for path in [*root.glob("experiments/**/*.py"), *root.glob("tuning/*.py"), *root.glob("hydrojax/**/*.py")]:
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr in ("dump", "dumps")
                    and isinstance(node.func.value, ast.Name) and node.func.value.id == "json"):
                strict = any(k.arg == "allow_nan" and isinstance(k.value, ast.Constant) and k.value.value is False
                             for k in node.keywords)
                if not strict:
                    loose.append(f"{path.relative_to(root)}:{node.lineno}")
    # the allowed ones: child -> parent lines, the lock file (pid, host, dates), the TOML writer's strings,
    # a checkpoint's state (numbers of the optimiser, read back by json.loads)
    allowed_files = {"experiments/commands/bench.py", "experiments/studies/bench_grad.py", "experiments/studies/runtimes.py", "experiments/runtime/files.py",
                     "experiments/runtime/config.py", "experiments/runtime/toml_writer.py", "experiments/lab/bench_children.py", "tuning/solvers/checkpoint.py", "experiments/commands/tune.py"}
    assert [x for x in loose if x.split(":")[0] not in allowed_files] == []
