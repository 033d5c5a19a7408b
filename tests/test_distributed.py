"""``hydrojax montecarlo --distributed`` as two processes on this machine (coordinator on
127.0.0.1, one CPU device each, JAX's CPU collectives for the gather) against one process with
two host devices: the same plants, the same per-plant results."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
# 3 plants, one per device per call (2 calls, the last padded), 50 control periods of the circle's start
ARGS = ["--n", "3", "--chunk", "1", "--horizon", "0.05", "--seed", "5", "--no-figures", "--no-certificate"]
# the linear plant with the valve's nonlinearities off: the gather does not depend on what the
# plants are, and this program compiles in half the time of the study's nonlinear one (three
# processes compile it side by side)
PLANT = """[plant]
flow = "linear"
spool_lag = false
relief = false
directional_eta = false

[montecarlo.plant]
dead_zone = false
hysteresis = false
friction = false
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(args, out, cache):
    config = out.parent / "plant.toml"
    if not config.exists():
        config.write_text(PLANT)
    env = dict(os.environ, HYDROJAX_CACHE_DIR=str(cache), JAX_PLATFORMS="cpu")
    env.pop("XLA_FLAGS", None)  # the command sets its own
    cmd = [sys.executable, "-m", "experiments.commands.cli", "montecarlo", *ARGS, "--config", str(config), *args, "--out", str(out)]
    return subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _wait(p, what):
    try:
        out, _ = p.communicate(timeout=600)
    except subprocess.TimeoutExpired:
        p.kill()
        out, _ = p.communicate()
        raise AssertionError(f"{what} did not finish in 600 s:\n{out[-3000:]}")
    assert p.returncode == 0, f"{what} failed (exit {p.returncode}):\n{out[-3000:]}"
    return out


@pytest.mark.slow
def test_two_processes_equal_one(tmp_path):
    port = _free_port()
    dist = [_start(["--distributed", "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2",
                    "--process-id", str(i), "--host-devices", "1"], tmp_path / "two", tmp_path / f"cache{i}")
            for i in range(2)]
    one = _start(["--host-devices", "2"], tmp_path / "one", tmp_path / "cache_one")
    try:
        logs = [_wait(p, f"process {i} of 2") for i, p in enumerate(dist)]
        _wait(one, "the one-process run")
    finally:  # a failed process leaves none of the others running
        for p in (*dist, one):
            if p.poll() is None:
                p.kill()
                p.communicate()
    assert "over 2 process(es)" in logs[0], logs[0][-2000:]
    a = json.loads((tmp_path / "one" / "results.json").read_text())
    b = json.loads((tmp_path / "two" / "results.json").read_text())
    assert (a["processes"], b["processes"]) == (1, 2) and a["devices"] == b["devices"] == 2
    assert a["samples"] == b["samples"], "the processes drew other plants"
    pa, pb = a["gain_sets"]["default"]["per_plant"], b["gain_sets"]["default"]["per_plant"]
    assert set(pa) == set(pb) and len(pa["rms_mm"]) == 3
    for k in ("rms_mm", "max_mm"):
        np.testing.assert_allclose(np.asarray(pb[k], float), np.asarray(pa[k], float), rtol=1e-12, atol=0, err_msg=k)
    for k in ("saturated_periods", "diverged", "diverged_at_s", "diverged_by"):
        assert pa[k] == pb[k], k
    assert a["gain_sets"]["default"]["summary"] == b["gain_sets"]["default"]["summary"]
