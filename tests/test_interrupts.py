"""Ctrl-C at several moments of ``hydrojax montecarlo`` and ``hydrojax tune``: the work done so far
written (strict JSON), exit 130, one line saying what was kept; and the ``--resume`` line that
``tune`` prints runs as printed.

Ctrl-C is a real SIGINT sent to this process by a hook at the chosen moment (after a chunk of
plants, after the last plant, in the stability certificate, inside a garbage-collector callback,
in the figures; during the training, in the tuned gains' certificate). The commands run in-process
on tiny tasks (a few hundred control periods).
"""

from __future__ import annotations

import gc
import json
import os
import shlex
import signal
import time

import jax
import pytest

from experiments.commands import cli
from experiments.runtime.files import LOCK_NAME, NON_FINITE_KEY

pytestmark = pytest.mark.slow  # the commands end to end, in-process

SHORT = "[task]\nrevolutions = 0.002\nramp = 0.05\n"  # the shapes of tests/test_fuzz_cli.py's studies


@pytest.fixture(autouse=True)
def _keep_float64():
    yield
    jax.config.update("jax_enable_x64", True)


def _sigint():
    os.kill(os.getpid(), signal.SIGINT)


def _strict(path):
    return json.loads(path.read_text(), parse_constant=lambda c: pytest.fail(f"{c} in {path}"))


def _montecarlo(tmp_path, capsys, *extra):
    (tmp_path / "c.toml").write_text(SHORT)
    rc = cli.main(["montecarlo", "--config", str(tmp_path / "c.toml"), "--n", "3", "--chunk", "2", "--horizon", "0.15",
                   "--devices", "1", "--out", str(tmp_path / "o"), *extra])
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    return rc, err.strip().splitlines()[-1], tmp_path / "o"


def _after_last_plant(monkeypatch):
    from tuning import montecarlo as mc

    real = mc.evaluate

    def evaluate(*a, **kw):
        res = real(*a, **kw)
        _sigint()  # every plant done, before the summary and the certificate
        return res

    monkeypatch.setattr(mc, "evaluate", evaluate)


def _in_the_certificate(monkeypatch):
    from tuning import montecarlo as mc

    def plants_rho_max(*a, **kw):
        _sigint()
        time.sleep(5.0)  # abandoned at once, not after 5 s
        raise AssertionError("the certificate went on after Ctrl-C")

    monkeypatch.setattr(mc, "plants_rho_max", plants_rho_max)


def _in_a_gc_callback(monkeypatch):
    """The SIGINT lands while the garbage collector runs a callback (where an exception raised by
    a signal handler is printed and dropped)."""
    from tuning import montecarlo as mc

    real = mc.summarise

    def callback(phase, info):
        if phase == "start":
            _sigint()

    def summarise(*a, **kw):
        gc.callbacks.append(callback)
        try:
            gc.collect()
        finally:
            gc.callbacks.remove(callback)
        return real(*a, **kw)

    monkeypatch.setattr(mc, "summarise", summarise)


def _in_the_figures(monkeypatch):
    from experiments.commands import montecarlo

    def figures(*a, **kw):
        _sigint()
        time.sleep(5.0)
        raise AssertionError("the figures went on after Ctrl-C")

    monkeypatch.setattr(montecarlo, "_figures", figures)


# (id, hook, extra flags, plants in results.json, "during", the line's words, certificate written)
MOMENTS = [
    ("after-the-last-plant", _after_last_plant, ["--no-figures"], 3, "after the evaluation", "3 of 3 plants", False),
    ("in-the-certificate", _in_the_certificate, ["--no-figures"], 3, "certificate",
     "3 of 3 plants of gain set 'default' evaluated (their stability certificate was skipped)", False),
    ("in-a-gc-callback", _in_a_gc_callback, ["--no-figures", "--no-certificate"], 3, "summary", "3 of 3 plants", False),
    ("in-the-figures", _in_the_figures, ["--no-certificate"], 3, None,
     "every plant evaluated, results in {out}/results.json; the figures were left out", False),
]


@pytest.mark.parametrize("moment", MOMENTS, ids=[m[0] for m in MOMENTS])
def test_ctrl_c_in_montecarlo_keeps_the_plants(moment, tmp_path, capsys, monkeypatch):
    _, hook, extra, plants, during, words, _ = moment
    hook(monkeypatch)
    t0 = time.perf_counter()
    rc, line, out = _montecarlo(tmp_path, capsys, *extra)
    assert rc == 130, line
    assert line.startswith("hydrojax montecarlo: interrupted; ") and words.format(out=out) in line, line
    doc = _strict(out / "results.json")
    if during is None:  # the results were complete and written: only the figures are missing
        assert doc["interrupted"] is None
    else:
        assert f"partial results in {out / 'results.json'}" in line, line
        assert doc["interrupted"]["during"] == during and doc["interrupted"]["plants_done"] == plants
    per = doc["gain_sets"]["default"]["per_plant"]
    assert len(per["rms_mm"]) == plants and per["rho_max"] is None
    assert all(v is not None for row in per["rms_mm"] for v in row)
    assert doc[NON_FINITE_KEY] == []
    assert not (out / LOCK_NAME).exists()
    assert not list(out.glob("*.png")) and not list(out.glob(".*.tmp"))
    assert time.perf_counter() - t0 < 120.0


# --- tune --------------------------------------------------------------------------------------

TUNE = SHORT + "[tuning]\nobjective = \"nominal\"\nsegment = 0\n"


def test_tune_resume_line_runs_as_printed_and_a_ctrl_c_in_the_reports_keeps_the_gains(tmp_path, capsys, monkeypatch):
    """Ctrl-C during iteration 2 of 3: exit 130 and a ``--resume`` line; that line, split as a shell
    splits it and run as printed from another folder, resumes the checkpoint (no 'another config'
    refusal) and trains to the end; a Ctrl-C in the stability certificate then keeps the tuned gains (gains.json) and the reports done so far (results.json, 'interrupted')."""
    from hydrojax.analysis import stability
    from tuning import solvers

    (tmp_path / "my config.toml").write_text(TUNE)  # a space in the path: the line must quote it
    real = solvers.minimise

    def interrupted_at_iteration_1(*a, progress=None, **kw):
        def log_and_interrupt(line):
            print(line, flush=True)
            if line.startswith("[") and "   1/3" in line:
                _sigint()

        return real(*a, progress=log_and_interrupt, **kw)

    monkeypatch.setattr(solvers, "minimise", interrupted_at_iteration_1)
    monkeypatch.chdir(tmp_path)
    rc = cli.main(["tune", "--config", "my config.toml", "--out", "o", "--iterations", "3", "--objective", "nominal",
                   "--heldout", "0"])
    err = capsys.readouterr().err
    assert rc == 130 and "Traceback" not in err, err
    line = err.strip().splitlines()[-1]
    assert line.startswith("hydrojax tune: interrupted; stopped after iteration 1; checkpoint "), line
    printed = line.split("resume with: ", 1)[1]
    argv = shlex.split(printed)
    assert argv[:3] == ["hydrojax", "tune", "--resume"], argv
    monkeypatch.setattr(solvers, "minimise", real)

    calls = []

    def analyse(*a, **kw):  # the first report after the tuned gains' evaluation: the start gains' certificate
        calls.append(1)
        _sigint()
        time.sleep(5.0)  # abandoned at once
        raise AssertionError("the certificate went on after Ctrl-C")

    monkeypatch.setattr(stability, "analyse", analyse)
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")  # paths in the line are absolute
    rc = cli.main(argv[1:])
    err = capsys.readouterr()
    assert "Traceback" not in err.err, err.err
    assert rc == 130, err.err
    assert "resumed from" in err.err + err.out
    last = err.err.strip().splitlines()[-1]
    out = tmp_path / "o"
    assert last == (f"hydrojax tune: interrupted; the training had finished (3 iterations): tuned gains in "
                    f"{out / 'gains.json'}; stopped during the stability certificate of the before gains, the reports so "
                    f"far in {out / 'results.json'}"), last
    gains = _strict(out / "gains.json")
    assert len(gains["m_bar"]) == 6 and gains[NON_FINITE_KEY] == []
    res = _strict(out / "results.json")
    assert res["interrupted"] == {"during": "the stability certificate of the before gains"}
    assert res["training"]["iterations"] == 3 and len(res["history"]["loss"]) == 4
    assert res["after"] is not None and res["stability"] == {} and calls == [1]
    assert not (out / LOCK_NAME).exists()
