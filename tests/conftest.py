"""Test configuration: float64 everywhere (set here, never at library import), shared fixtures.

The Pinocchio reference bridge lives in ``hydrojax.reference.pinocchio`` (the ``hydrojax validate``
command uses the same code); ``pin_reference`` below is a thin handle on it.
"""

from __future__ import annotations

import os
import pathlib
import sys

# XLA's classic CPU kernel emitters instead of its newer fusion emitters: the same numbers (to
# the last 1-3 digits of a rollout and of forward- and reverse-mode gradients), forward programs
# compile 1.3-2x faster, and compiling is most of this suite's time (docs/notes/PERF-NOTES.md,
# "The test suite's time"). And LLVM at optimisation level 0 instead of 2: compiling is most of
# each test, and at level 0 a margin gradient, the certificate against simulation and the
# closed-loop file took 96 s against 179 s at level 1 (2026-12-20, cold cache, one process; level 1
# had been 12 % faster to compile than 2 on 2026-12-18). Set before JAX starts its CPU backend;
# a user's own value is kept.
for _flag in ("--xla_cpu_use_fusion_emitters=false", "--xla_backend_optimization_level=0"):
    if _flag.split("=")[0] not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _flag).strip()

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)
# compiled programs on disk, shared by the test workers and kept between runs: a program that two
# test files build with the same shapes compiles once (keyed by the program text, the compiler
# options and the jax version, so a code change compiles anew)
jax.config.update("jax_compilation_cache_dir", str(pathlib.Path(__file__).resolve().parent.parent / ".pytest_cache" / "jax"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)

TESTS_DIR = pathlib.Path(__file__).resolve().parent
REPO_ROOT = TESTS_DIR.parent
# the repository root first: the source tree is what is tested (an editable install made before a
# package's __init__.py existed maps it as a namespace package); random_urdf.py sits in tests/
for _p in (TESTS_DIR, REPO_ROOT):
    if str(_p) not in sys.path:
        sys.path.insert(0, str(_p))

BUILTIN_URDF = REPO_ROOT / "hydrojax" / "arms" / "hydraulic_arm.urdf"


def pin_reference(urdf_path, payload_mass=0.0, payload_p=(0.0, 0.0, 0.0), armature=None, tool_link=None):
    """(pin_model, tool_frame_id) of a URDF with hydrojax's payload and armature (tool: leaf link)."""
    from hydrojax.reference.pinocchio import pinocchio_model

    return pinocchio_model(urdf_path, tool_link=tool_link, payload_mass=payload_mass, payload_p=payload_p, armature=armature)


@pytest.fixture(name="pin_reference")
def _pin_reference_fixture():
    return pin_reference


@pytest.fixture(scope="session")
def builtin_urdf():
    """Path of the built-in arm's URDF; skips the test only while the file does not exist yet."""
    if not BUILTIN_URDF.exists():
        pytest.skip(f"built-in arm URDF not there yet: {BUILTIN_URDF}")
    return BUILTIN_URDF
