"""What produced a results file, where and when: the command line, the commit (``+`` when the
tree had uncommitted changes), the machine, the library versions and the date."""

from __future__ import annotations

import os
import time
from pathlib import Path


PROVENANCE_KEY = "provenance"  # a command's results JSON: what produced it, where and when


_COMMAND = {"line": None}


def set_command_line(line: str | None) -> None:
    """The command line of the running command (``experiments.commands.cli.run_command`` sets it), for
    ``provenance``."""
    _COMMAND["line"] = line


def _git(*args) -> str | None:
    import subprocess

    root = Path(__file__).resolve().parents[2]
    try:
        r = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return r.stdout.strip() if r.returncode == 0 else None


def cpu_model() -> str:
    """The CPU's model name (/proc/cpuinfo on Linux, else ``platform.processor()``), or 'unknown'."""
    import platform

    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.lower().startswith(("model name", "hardware", "cpu model")):
                    return " ".join(line.split(":", 1)[1].split())
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def provenance() -> dict:
    """What produced a result, where and when: the command line, the source's git commit (None
    outside a checkout) and whether the checkout had uncommitted changes, the CPU model and its
    core count, the Python and JAX versions, and the UTC date and time."""
    import platform
    import sys

    commit = _git("rev-parse", "HEAD")
    status = _git("status", "--porcelain", "--untracked-files=no") if commit else None
    jax = sys.modules.get("jax")
    return {"command": _COMMAND["line"], "commit": commit, "dirty": bool(status) if commit else None,
            "cpu": cpu_model(), "cores": os.cpu_count(), "python": platform.python_version(),
            "jax": getattr(jax, "__version__", None),
            "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
