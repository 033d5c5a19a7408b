"""Ctrl-C, the output-folder lock, atomic strict-JSON writes and the Python API's input checks.

The tuning loop is driven on a synthetic quadratic loss (compiles in milliseconds), Ctrl-C is a
real SIGINT sent to this process at a chosen moment, and a resumed run must equal the
uninterrupted one bit for bit.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.commands import cli
from experiments.runtime import errors, files
from hydrojax.controllers import Gains
from tuning import interrupt
from tuning import solvers

TARGET = Gains(jnp.array([1.0, -2.0, 0.5]), jnp.array([0.3, 0.0, -1.0]), jnp.array([2.0, 1.0, -0.5]))


def quad_loss(theta):
    """Σ (θ − target)² with the aux a tracking loss has (rms_mm, max_mm (3,), diverged)."""
    d = jax.tree.map(lambda a, b: a - b, theta, TARGET)
    loss = sum(jnp.sum(x * x) for x in d)
    e = jnp.stack([jnp.sum(jnp.abs(x)) for x in d])
    return loss, {"rms_mm": e, "max_mm": 2 * e, "diverged": jnp.asarray(False)}


@pytest.fixture(scope="module")
def compiled():
    return solvers.value_and_grad(quad_loss)


TH0 = Gains(jnp.zeros(3), jnp.zeros(3), jnp.zeros(3))
# Adam with the convergence tests off: exactly 8 iterations (one evaluation each after the start's)
CFG = solvers.OptConfig(method="adam", iterations=8, lr=0.1, checkpoint_every=100, patience=100, ftol=0.0, gtol=0.0)


def _sigint(times=1):
    for _ in range(times):
        os.kill(os.getpid(), signal.SIGINT)


def _same(a, b):
    for key in ("loss", "rms_mm", "max_mm", "grad_norm", "diverged"):  # not "seconds"
        assert a.history[key] == b.history[key], key
    for x, y in zip(jax.tree.leaves(a.theta) + jax.tree.leaves(a.best_theta),
                    jax.tree.leaves(b.theta) + jax.tree.leaves(b.best_theta)):
        assert np.array_equal(np.asarray(x), np.asarray(y))


def test_ctrl_c_between_iterations_checkpoints_and_resume_is_exact(compiled, tmp_path):
    full = solvers.minimise(quad_loss, TH0, cfg=CFG, progress=False, compiled=compiled)

    def log(line):  # Ctrl-C while the loop does its bookkeeping after iteration 3
        if line.startswith("[") and " 3/" in line:
            _sigint()

    with interrupt.watching():
        part = solvers.minimise(quad_loss, TH0, cfg=CFG, checkpoint=tmp_path / "c.npz", progress=log, compiled=compiled)
    assert part.stopped == "interrupted" and part.iterations == 3
    z = json.loads(bytes(np.load(tmp_path / "c.npz")["state.json"]).decode())
    assert z["iteration"] == 3
    res = solvers.minimise(quad_loss, TH0, cfg=CFG, checkpoint=tmp_path / "c.npz", resume=True, progress=False,
                            compiled=compiled)
    assert res.iterations == 8
    _same(res, full)


def test_ctrl_c_during_a_step_drops_it_at_once(compiled, tmp_path):
    """A Ctrl-C while value+grad runs abandons that iteration: the checkpoint holds the
    iterations finished before it, and resuming gives the uninterrupted result."""
    vg, traces = compiled
    calls = [0]

    def slow_vg(theta):
        calls[0] += 1
        if calls[0] == 3:  # the third evaluation (the start point is the first): Ctrl-C in the middle of it
            _sigint()
            time.sleep(5.0)  # interrupted at once, not after 5 s
        return vg(theta)

    full = solvers.minimise(quad_loss, TH0, cfg=CFG, progress=False, compiled=compiled)
    t0 = time.perf_counter()
    with interrupt.watching():
        part = solvers.minimise(quad_loss, TH0, cfg=CFG, checkpoint=tmp_path / "c.npz", progress=False,
                                 compiled=(slow_vg, traces))
    assert time.perf_counter() - t0 < 4.0
    assert part.stopped == "interrupted" and part.iterations == 1
    res = solvers.minimise(quad_loss, TH0, cfg=CFG, checkpoint=tmp_path / "c.npz", resume=True, progress=False,
                            compiled=compiled)
    _same(res, full)


def test_without_watching_ctrl_c_still_raises_after_saving(compiled, tmp_path):
    """Library use (no ``watching()``): Python's KeyboardInterrupt, the finished iterations saved."""
    vg, traces = compiled
    calls = [0]

    def slow_vg(theta):
        calls[0] += 1
        if calls[0] == 3:
            _sigint()
            time.sleep(5.0)
        return vg(theta)

    # Python's own handler, whatever this process inherited (a shell starts background jobs with
    # SIGINT ignored, and Python then installs none)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            solvers.minimise(quad_loss, TH0, cfg=CFG, checkpoint=tmp_path / "c.npz", progress=False,
                              compiled=(slow_vg, traces))
    finally:
        signal.signal(signal.SIGINT, previous)
    assert json.loads(bytes(np.load(tmp_path / "c.npz")["state.json"]).decode())["iteration"] == 1


def test_second_ctrl_c_forces_and_the_last_checkpoint_stays_whole(compiled, tmp_path):
    cfg = solvers.OptConfig(method="adam", iterations=8, lr=0.1, checkpoint_every=2, patience=100, ftol=0.0, gtol=0.0)

    def log(line):
        if line.startswith("[") and " 5/" in line:
            _sigint(2)

    with pytest.raises(KeyboardInterrupt), interrupt.watching():
        solvers.minimise(quad_loss, TH0, cfg=cfg, checkpoint=tmp_path / "c.npz", progress=log, compiled=compiled)
    z = json.loads(bytes(np.load(tmp_path / "c.npz")["state.json"]).decode())
    assert z["iteration"] == 4  # the periodic checkpoint before the forced stop
    assert not list(tmp_path.glob("*.tmp"))


def test_the_handler_is_restored(compiled):
    before = signal.getsignal(signal.SIGINT)
    with interrupt.watching():
        assert signal.getsignal(signal.SIGINT) is not before
    assert signal.getsignal(signal.SIGINT) is before


def test_unreadable_or_foreign_checkpoint_is_a_checkpoint_error(compiled, tmp_path):
    p = tmp_path / "c.npz"
    solvers.minimise(quad_loss, TH0, cfg=CFG, checkpoint=p, progress=False, compiled=compiled, meta={"run": "a"}, stop_after=2)
    with pytest.raises(solvers.CheckpointError, match="written by a different run"):
        solvers.minimise(quad_loss, TH0, cfg=CFG, checkpoint=p, resume=True, progress=False, compiled=compiled, meta={"run": "b"})
    p.write_bytes(p.read_bytes()[:300])
    with pytest.raises(solvers.CheckpointError, match="not a readable checkpoint"):
        solvers.minimise(quad_loss, TH0, cfg=CFG, checkpoint=p, resume=True, progress=False, compiled=compiled, meta={"run": "a"})


# --- the one error path ----------------------------------------------------------------------

@pytest.fixture
def fake_command(monkeypatch):
    mod = types.ModuleType("fake_hydrojax_command")
    monkeypatch.setitem(sys.modules, mod.__name__, mod)
    monkeypatch.setitem(cli.COMMANDS, "fake", (mod.__name__, "a command for the tests"))
    return mod


def test_cli_maps_outcomes_to_exit_codes(fake_command, capsys):
    def interrupted(argv):
        errors.set_interrupt_hint(lambda: "resume with: hydrojax fake --resume")
        raise KeyboardInterrupt

    fake_command.main = interrupted
    assert cli.main(["fake"]) == 130
    assert capsys.readouterr().err.strip() == "hydrojax fake: interrupted; resume with: hydrojax fake --resume"

    def stopped(argv):
        raise errors.Interrupted("stopped after iteration 3; resume with ...")

    fake_command.main = stopped
    assert cli.main(["fake"]) == 130
    assert "hydrojax fake: interrupted; stopped after iteration 3" in capsys.readouterr().err

    def bad(argv):
        import argparse

        argparse.ArgumentParser(prog="hydrojax fake").parse_args(argv)

    fake_command.main = bad
    assert cli.main(["fake", "--nope"]) == 2
    assert capsys.readouterr().err.strip() == "hydrojax fake: unrecognized arguments: --nope"

    def bug(argv):
        raise RuntimeError("an internal error")

    fake_command.main = bug  # a bug keeps its traceback
    with pytest.raises(RuntimeError, match="an internal error"):
        cli.main(["fake"])


def test_user_errors_names_file_and_reason(tmp_path):
    with pytest.raises(errors.UserError, match=r"^--gains: .*nope\.json: No such file"):
        with errors.user_errors("--gains"):
            open(tmp_path / "nope.json")
    with pytest.raises(ValueError) as exc:
        with errors.user_errors():
            raise ValueError("x: bad\n   value")
    assert isinstance(exc.value, errors.UserError) and str(exc.value) == "x: bad value"


# --- the output folder -----------------------------------------------------------------------

def _dead_pid():
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_lock_refuses_a_live_run_and_takes_over_a_stale_one(tmp_path):
    lock = tmp_path / files.LOCK_NAME
    with files.locked_out(tmp_path, "tune"):
        assert json.loads(lock.read_text())["pid"] == os.getpid()
        with pytest.raises(errors.UserError, match=r"--out .*in use by another run \(hydrojax tune, pid"):
            with files.locked_out(tmp_path, "simulate"):
                pass
    assert not lock.exists()
    lock.write_text(json.dumps({"pid": _dead_pid(), "host": socket.gethostname(), "command": "tune"}))
    with files.locked_out(tmp_path, "tune"):  # stale: taken over
        assert json.loads(lock.read_text())["pid"] == os.getpid()
    assert not lock.exists()
    lock.write_text("garbage")  # unreadable: taken over
    with files.locked_out(tmp_path, "tune"):
        pass
    lock.write_text(json.dumps({"pid": 1, "host": "another-host", "command": "tune"}))
    with pytest.raises(errors.UserError, match="on another-host"):
        with files.locked_out(tmp_path, "tune"):
            pass


def test_out_folder_checked(tmp_path):
    (tmp_path / "f").write_text("")
    with pytest.raises(errors.UserError, match="exists and is not a folder"):
        files.prepare_out(tmp_path / "f")
    with pytest.raises(errors.UserError, match="cannot create the folder"):
        files.prepare_out(tmp_path / "f" / "sub")
    assert files.prepare_out(tmp_path / "a" / "b").is_dir()


# --- atomic, strict outputs ------------------------------------------------------------------

def test_write_json_is_strict_and_lists_the_non_finite(tmp_path):
    p = tmp_path / "r.json"
    bad = files.write_json(p, {"a": float("nan"), "b": [1.0, np.inf, np.float32(2.5)], "c": {"d": np.array([1.0, -np.inf])},
                                "e": np.int64(3), "f": jnp.asarray(0.5)})
    doc = json.loads(p.read_text(), parse_constant=lambda c: pytest.fail(f"{c} in strict JSON"))
    assert doc == {"a": None, "b": [1.0, None, 2.5], "c": {"d": [1.0, None]}, "e": 3, "f": 0.5,
                   files.NON_FINITE_KEY: ["a", "b[1]", "c.d[1]"]}
    assert bad == ["a", "b[1]", "c.d[1]"]
    assert oct(p.stat().st_mode & 0o777) != "0o600"  # not the temporary file's private mode


def test_failed_write_leaves_the_old_file(tmp_path):
    p = tmp_path / "r.json"
    files.write_json(p, {"v": 1})
    with pytest.raises(TypeError):
        files.write_json(p, {"v": object()})
    with pytest.raises(RuntimeError):
        with files.atomic_path(p) as tmp:
            tmp.write_text("half")
            raise RuntimeError("interrupted in the middle")
    assert json.loads(p.read_text())["v"] == 1
    assert sorted(x.name for x in tmp_path.iterdir()) == ["r.json"]


def test_figures_written_atomically(tmp_path):
    from experiments.runtime import figures

    path = figures.loss_curve([3.0, 2.0, 1.0], tmp_path / "loss.png")
    assert open(path, "rb").read(8) == b"\x89PNG\r\n\x1a\n"
    assert sorted(x.name for x in tmp_path.iterdir()) == ["loss.png"]


def test_memory_check_names_the_size():
    with pytest.raises(errors.UserError, match=r"task: needs about 2 GB of arrays, more than the 1 GB .*; shorten"):
        errors.check_memory(2e9, "task", "shorten it", available=10**9)
    errors.check_memory(1e8, "task", "shorten it", available=10**9)


# --- the Python API's physical inputs -----------------------------------------------------------

def test_payload_checks_of_the_python_api(builtin_urdf):
    import hydrojax
    from hydrojax.io.urdf import URDFError

    for bad, pattern in (([np.nan, 0.0, 0.0], "payload_p: expected 3 finite numbers"), ((1.0, 2.0), "payload_p"),
                         ("abc", "payload_p")):
        with pytest.raises(URDFError, match=pattern):
            hydrojax.load_urdf(builtin_urdf, payload_p=bad)
    for bad in (-1.0, float("nan"), "10", [1.0]):
        with pytest.raises(URDFError, match="payload_mass: must be a finite number >= 0 kg"):
            hydrojax.load_urdf(builtin_urdf, payload_mass=bad)
        with pytest.raises(ValueError, match="payload_mass: must be a finite number >= 0 kg"):
            hydrojax.default_arm(bad)
    m = hydrojax.default_arm(np.float32(10.0))  # numpy scalars are numbers too
    assert float(m.body.payload_mass) == 10.0
    assert float(hydrojax.default_arm(np.int64(7)).body.payload_mass) == 7.0
    body = hydrojax.load_urdf(builtin_urdf, payload_mass=np.float32(3.0), payload_p=np.array([0.0, 0.0, 0.1]))
    np.testing.assert_allclose(np.asarray(body.payload_p), [0.0, 0.0, 0.1])


def test_api_and_config_say_the_same_about_a_payload():
    import hydrojax
    from experiments.runtime import config

    with pytest.raises(ValueError) as api:
        hydrojax.default_arm(-5.0)
    with pytest.raises(config.ConfigError) as cfg:
        config.load(overrides={"arm": {"payload": -5.0}})
    assert str(api.value).split(": ", 1)[1] == str(cfg.value).split(": ", 1)[1]


def test_uncertainty_plausibility():
    from tuning.plants import DEFAULT_PARAMS, parse_dist, parse_spec

    parse_spec({})  # the defaults pass
    for name, entry in DEFAULT_PARAMS.items():
        parse_dist(name, entry)
    parse_dist("P_s", {"dist": "truncnormal", "mean": 0.85, "std": 0.1, "low": 0.85, "high": 1.1})  # a half-normal
    with pytest.raises(ValueError, match=r"P_s\.mean: must lie inside"):
        parse_dist("P_s", {"dist": "truncnormal", "mean": 0.5, "std": 0.05, "low": 0.85, "high": 1.1})
    with pytest.raises(ValueError, match=r"P_s\.high: 230 is a factor .*unit slip"):
        parse_dist("P_s", {"dist": "truncnormal", "mean": 210.0, "std": 5.0, "low": 190.0, "high": 230.0})
    assert math.isfinite(parse_dist("C_tm", {"dist": "uniform", "low": 0.0, "high": 20.0}).args[1])
