"""SIGINT and SIGTERM at several moments of the commands: exit 130 (SIGINT) or 143 (SIGTERM), one
line on stderr, no traceback, no half-written file, no lock left; never a signal dropped (one that
lands in a garbage-collector callback is sent again, ``tuning.interrupt.handled``).

Early moments (while JAX is imported, while the arm and task are built) compile nothing; the late
ones (in the figures, after the results are written) run a tiny task and are marked slow.
tests/test_interrupts.py has Ctrl-C inside montecarlo's and tune's own loops.
"""

from __future__ import annotations

import gc
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import pytest

from experiments.commands import cli
from experiments.runtime import session
from experiments.runtime.files import LOCK_NAME

SHORT = "[task]\nrevolutions = 0.002\nramp = 0.05\n"
ROOT = Path(__file__).resolve().parents[1]
CODE = {signal.SIGINT: 130, signal.SIGTERM: 143}


@pytest.fixture(autouse=True)
def _keep_float64():
    yield
    jax.config.update("jax_enable_x64", True)


def _send(sig):
    os.kill(os.getpid(), sig)


def _no_debris(out: Path):
    """No lock and no temporary file of an atomic write left in ``out``."""
    if out.exists():
        left = [p.name for p in out.iterdir() if p.name == LOCK_NAME or p.name.endswith(".tmp")]
        assert not left, left


def _signalling(sig, what: str):
    """A stand-in for a step of a command: it sends ``sig`` to this process and waits; an
    AssertionError if the command is still in it after the signal."""
    def step(*a, **kw):
        _send(sig)
        time.sleep(2.0)
        raise AssertionError(f"{what} went on after the signal")

    return step


def _last_line(err: str) -> str:
    assert "Traceback" not in err and "Exception ignored" not in err, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    return lines[-1]


def _in_build(sig, gc_callback=False):
    """A hook on ``experiments.runtime.build.build`` (the arm, the task's IK: before any compiling) that sends
    ``sig``; with ``gc_callback`` from inside a garbage-collector callback (where an exception raised
    by a signal handler is printed and dropped)."""
    from experiments.runtime import build

    real = build.build

    def hooked(cfg, **kw):
        if gc_callback:
            def cb(phase, info):
                if phase == "start":
                    _send(sig)

            gc.callbacks.append(cb)
            try:
                gc.collect()
            finally:
                gc.callbacks.remove(cb)
        else:
            _send(sig)
        time.sleep(2.0)  # abandoned at once (or at the latest when the signal is sent again)
        return real(cfg, **kw)

    return build, hooked


@pytest.mark.parametrize("command", ["simulate", "stability", "tune", "montecarlo"])
@pytest.mark.parametrize("sig,gc_callback", [(signal.SIGINT, False), (signal.SIGTERM, False), (signal.SIGINT, True)],
                         ids=["sigint", "sigterm", "sigint-in-gc-callback"])
def test_a_signal_before_compiling_ends_the_command(command, sig, gc_callback, tmp_path, capsys, monkeypatch):
    build, hooked = _in_build(sig, gc_callback)
    monkeypatch.setattr(build, "build", hooked)
    (tmp_path / "c.toml").write_text(SHORT)
    out = tmp_path / "o"
    t0 = time.perf_counter()
    rc = cli.main([command, "--config", str(tmp_path / "c.toml"), "--out", str(out)])
    last = _last_line(capsys.readouterr().err)
    assert rc == CODE[sig], last
    word = "terminated (SIGTERM)" if sig == signal.SIGTERM else "interrupted"
    assert last.startswith(f"hydrojax {command}: {word}"), last
    assert time.perf_counter() - t0 < 30.0  # it did not go on to compile and run the task
    assert not any(p.suffix in (".json", ".png", ".npz") for p in out.iterdir()), list(out.iterdir())
    _no_debris(out)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["sigint", "sigterm"])
def test_a_signal_while_identify_reads_its_logs_ends_it(sig, tmp_path, capsys, monkeypatch):
    from hydrojax.io import runlog

    monkeypatch.setattr(runlog, "read_log", _signalling(sig, "identify"))
    (tmp_path / "l.csv").write_text("t,q_1,u_1\n0,0,0\n")
    out = tmp_path / "o"
    rc = cli.main(["identify", "--log", str(tmp_path / "l.csv"), "--out", str(out)])
    last = _last_line(capsys.readouterr().err)
    assert rc == CODE[sig] and last.startswith("hydrojax identify: "), last
    _no_debris(out)


@pytest.mark.slow
@pytest.mark.parametrize("module,step,argv,results,figures", [
    ("experiments.commands.stability", "margins_figure", ["stability", "--points", "4", "--hunting-points", "0"],
     "stability.json", ["margins.png"]),
    ("experiments.runtime.figures", "errors", ["simulate", "--horizon", "0.1"], "results.json",
     ["errors.png", "actuators.png"]),
], ids=["stability-margins-figure", "simulate-figures"])
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["sigint", "sigterm"])
def test_a_signal_in_the_figures_keeps_the_results_whole(module, step, argv, results, figures, sig, tmp_path, capsys,
                                                         monkeypatch):
    """Late: the results are written, the figures are not (none half-written)."""
    import importlib
    import json

    monkeypatch.setattr(importlib.import_module(module), step, _signalling(sig, f"the figure step {step}"))
    (tmp_path / "c.toml").write_text(SHORT)
    out = tmp_path / "o"
    rc = cli.main([argv[0], "--config", str(tmp_path / "c.toml"), *argv[1:], "--out", str(out)])
    last = _last_line(capsys.readouterr().err)
    assert rc == CODE[sig], last
    json.loads((out / results).read_text())  # whole
    for name in figures:
        assert not (out / name).exists(), name
    _no_debris(out)


@pytest.mark.slow
@pytest.mark.parametrize("command", ["simulate", "tune"])
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["sigint", "sigterm"])
def test_a_signal_while_the_program_starts_ends_it_cleanly(command, sig, tmp_path):
    """The program itself (a subprocess), signalled while it imports JAX and builds the task: the
    exit status, one line, nothing written but the folder."""
    (tmp_path / "c.toml").write_text(SHORT)
    out = tmp_path / "o"
    p = subprocess.Popen([sys.executable, "-m", "experiments.commands.cli", command, "--config", str(tmp_path / "c.toml"),
                          "--out", str(out)], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env={**os.environ, "HYDROJAX_CACHE_DIR": ""})
    time.sleep(1.0)
    p.send_signal(sig)
    _, err = p.communicate(timeout=120)
    last = _last_line(err)
    assert p.returncode == CODE[sig], err
    assert last.startswith(f"hydrojax {command}: "), last
    _no_debris(out)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["sigint", "sigterm"])
def test_an_interrupt_a_library_turned_into_its_own_error_is_an_interrupt(sig, capsys):
    """numpy's and jaxlib's extensions turn a KeyboardInterrupt during their import into an
    ImportError; any other error stays a bug with its traceback."""

    def main(argv):
        try:
            _send(sig)
            time.sleep(2.0)
        except KeyboardInterrupt as err:
            raise ImportError("numpy._core.multiarray failed to import") from err

    rc = session.run_main("hydrojax simulate", main, [])
    assert rc == CODE[sig] and _last_line(capsys.readouterr().err).startswith("hydrojax simulate: "), rc

    def buggy(argv):
        raise ImportError("a real bug")

    with pytest.raises(ImportError, match="a real bug"):
        session.run_main("hydrojax simulate", buggy, [])
