"""What a user reads: every command's --help works from a folder outside the checkout, no help
text names an internal issue, and every file the docs and docstrings point to is in the
repository."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

HELP_SCRIPT = """
import contextlib, io, json, sys
from experiments import cli
out = {}
for name in cli.COMMANDS:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        try:
            code = cli.main([name, "--help"])
        except SystemExit as e:
            code = e.code
    out[name] = [code, buf.getvalue()]
buf = io.StringIO()
with contextlib.redirect_stdout(buf):
    code = cli.main(["--help"])
out["(top)"] = [code, buf.getvalue()]
print(json.dumps(out))
"""


def test_every_command_help_works_outside_the_checkout(tmp_path):
    """Run where the checkout is not the working folder (the installed package is imported)."""
    r = subprocess.run([sys.executable, "-c", HELP_SCRIPT], cwd=tmp_path, capture_output=True, text=True, timeout=300,
                       env={"PATH": "/usr/bin:/bin", "HOME": str(tmp_path), "JAX_PLATFORMS": "cpu"})
    assert r.returncode == 0, r.stderr[-2000:]
    helps = json.loads(r.stdout.strip().splitlines()[-1])
    from experiments import cli

    assert set(helps) == set(cli.COMMANDS) | {"(top)"}
    for name, (code, text) in helps.items():
        assert code in (0, None), (name, code)
        assert "usage:" in text, (name, text[:200])
        assert not re.search(r"\bissue\s*#?\d", text, re.I), (name, "help text names an issue number")


FILE_REF = re.compile(r"(?<![\w/.-])((?:[\w.-]+/)+[\w.-]+\.(?:md|py|toml|urdf|csv))\b")


def _tracked():
    return set(subprocess.check_output(["git", "ls-files"], cwd=ROOT, text=True).split())


def test_paths_in_docs_and_docstrings_are_in_the_repository():
    """Every path with a folder in it (``hydrojax/arms/ARM.md``, ``experiments/configs/x.toml``) in a
    Markdown file or a Python source resolves: from the repository root, from the file's folder,
    or under ``hydrojax/``. Paths under a folder a command writes (out/, DIR/, ...) are outputs."""
    if not (ROOT / ".git").exists():  # an installed copy, not a checkout
        return
    tracked = _tracked()
    outputs = ("out/", "DIR/", "OUT/", "/tmp/", "shared/")
    missing = []
    for f in sorted(tracked):
        if not f.endswith((".py", ".md")) or f.startswith("tests/"):
            continue
        text = (ROOT / f).read_text(encoding="utf-8")
        for m in FILE_REF.finditer(text):
            ref = m.group(1)
            if ref.startswith(outputs) or "{" in ref:
                continue
            here = os.path.normpath(Path(f).parent / ref)
            if not ({ref, here, f"hydrojax/{ref}", f"experiments/{ref}"} & tracked):
                missing.append(f"{f}: {ref}")
    assert not missing, "references to files not in the repository:\n" + "\n".join(missing)
