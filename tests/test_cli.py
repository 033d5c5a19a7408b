"""The command line's process set-up: the compilation cache and the Monte Carlo host devices.

Both act through environment variables read when JAX is imported, so each check runs in a fresh
interpreter that has not imported JAX (cheap: nothing is compiled)."""

import json
import os
import subprocess
import sys

import pytest

from experiments.runtime import session


def _fresh(code: str, env: dict) -> dict:
    full = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "XLA_", "HYDROJAX_"))}
    full.update(env)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=full, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


CACHE = """
import json, os, sys
from experiments.runtime import session
got = {c: session.use_compile_cache(c) for c in ("bench", "tune")}
print(json.dumps({"got": got, "env": os.environ.get("JAX_COMPILATION_CACHE_DIR"), "jax": "jax" in sys.modules}))
"""


def test_compile_cache_for_commands_but_not_bench(tmp_path):
    r = _fresh(CACHE, {"HYDROJAX_CACHE_DIR": str(tmp_path / "c")})
    assert r["got"] == {"bench": None, "tune": str(tmp_path / "c")}
    assert r["env"] == str(tmp_path / "c") and not r["jax"]
    r = _fresh(CACHE, {"XDG_CACHE_HOME": str(tmp_path)})
    assert r["got"]["tune"] == str(tmp_path / "hydrojax" / "xla")


def test_compile_cache_switched_off_by_an_empty_dir():
    r = _fresh(CACHE, {"HYDROJAX_CACHE_DIR": ""})
    assert r["got"] == {"bench": None, "tune": None} and r["env"] is None


FLAGS = """
import json, os
from experiments.runtime import session
from experiments.runtime.session import YNN_FLAG
note = session.set_xla_flags({hd}, (YNN_FLAG,))
print(json.dumps({{"flags": os.environ.get("XLA_FLAGS", ""), "cores": session.available_cores(), "note": note}}))
"""


@pytest.mark.parametrize("hd", [None, 1, 3])
def test_montecarlo_host_devices(hd):
    r = _fresh(FLAGS.format(hd=hd), {})
    want = r["cores"] if hd is None else hd

    # the YNN flag where the installed jaxlib knows it (an unknown flag aborts XLA)
    assert ("--xla_cpu_experimental_ynn_fusion_type=" in r["flags"]) == session.known_flag("--xla_cpu_experimental_ynn_fusion_type=")
    if want > 1:
        assert f"--xla_force_host_platform_device_count={want}" in r["flags"]
    else:
        assert "device_count" not in r["flags"]


def test_montecarlo_leaves_the_users_xla_flags_alone():
    r = _fresh(FLAGS.format(hd=None), {"XLA_FLAGS": "--xla_force_host_platform_device_count=5"})
    assert r["flags"] == "--xla_force_host_platform_device_count=5" and "user" in r["note"]


@pytest.mark.parametrize("version, ynn", [((0, 4), False), ((0, 6), False), ((0, 7), True), ((0, 10), True)])
def test_flags_an_older_jaxlib_does_not_know_are_left_out(monkeypatch, version, ynn):
    """An unknown flag in XLA_FLAGS aborts XLA: the YNN flag only where the jaxlib has it (0.6.2
    has not), every other flag always."""

    monkeypatch.setattr(session, "jaxlib_version", lambda: version)
    assert session.known_flag("--xla_cpu_experimental_ynn_fusion_type=") == ynn
    assert session.known_flag("--xla_force_host_platform_device_count=2")
