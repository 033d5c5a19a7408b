"""What a user reads: every command's --help works from a folder outside the checkout, no help
text names an internal issue, every file the docs and docstrings point to is in the repository,
the README is a short manual whose commands and links are real, and the dated notes are frozen
history that the code no longer cites."""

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
from experiments.commands import cli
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
    from experiments.commands import cli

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
                if f in NOTE_CITES_PENDING and Path(ref).name in NOTES:
                    continue  # a note cited by its old path (NOTE_CITES_PENDING)
                missing.append(f"{f}: {ref}")
    assert not missing, "references to files not in the repository:\n" + "\n".join(missing)


README = ROOT / "README.md"
NOTES_DIR = ROOT / "docs" / "notes"
NOTES = {p.name for p in NOTES_DIR.glob("*.md")}
NOTE_NAME = re.compile(r"\b(?:[A-Z][A-Z-]*NOTES|CERTIFICATE|MONTECARLO|RELIABILITY)\.md\b")
# library modules that still cite a dated note by its path (the plant's modules, to be reworded
# with their next change): the test below fails when this set is larger or smaller than the truth
NOTE_CITES_PENDING = set()


def _readme() -> str:
    return README.read_text(encoding="utf-8")


def test_readme_is_a_short_manual_without_dated_rows():
    text = _readme()
    lines = text.splitlines()
    assert len(lines) <= 120, f"README.md has {len(lines)} lines; the manual's details belong in docs/usage.md"
    assert not re.search(r"\b20\d\d-\d\d-\d\d\b", text), "a dated row in the README (results go to docs/results.md)"
    # measured figures (times, rates, speed-ups) are generated into docs/results.md, not typed here
    timing = re.findall(r"\d[\d.,–-]*\s*(?:µs|ms per|min\b|s in all|M plant-steps|M/s|× faster|x faster)", text)
    assert not timing, f"hand-typed measurements in the README: {timing}"
    assert not re.search(r"\bissue\s*#?\d", text, re.I)


def test_readme_quick_start_is_the_two_lines():
    text = _readme()
    block = text.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    commands = [ln.strip() for ln in block.splitlines() if ln.startswith("    ")]
    assert commands == ["pip install . && hydrojax tune", "pip install '.[test]' && python -m pytest"], commands
    # the second is what CI runs
    assert "python -m pytest\n" in (ROOT / ".ci" / "run").read_text()


def test_every_command_the_readme_lists_exists_and_every_command_is_listed():
    from experiments.commands import cli

    text = _readme()
    listed = set(re.findall(r"^\| `hydrojax ([a-z]+)", text, re.M))
    assert listed == set(cli.COMMANDS), (listed ^ set(cli.COMMANDS))
    usage = (ROOT / "docs" / "usage.md").read_text(encoding="utf-8")
    assert set(re.findall(r"^\| `hydrojax ([a-z]+)", usage, re.M)) == set(cli.COMMANDS)


def test_every_study_the_docs_name_is_a_module():
    import importlib.util

    docs = [README, ROOT / "docs" / "usage.md"]
    named = set()
    for doc in docs:
        text = doc.read_text(encoding="utf-8")
        named |= set(re.findall(r"python -m\s+(experiments(?:\.[a-z_]+)+)", text))
    # the README lists the studies by name after the command form
    block = _readme().split("python -m experiments.studies.<name>", 1)[1].split("\n\n", 1)[0]
    named |= {f"experiments.studies.{n}" for n in re.findall(r"`([a-z_]+)`", block)}
    studies = {p.stem for p in (ROOT / "experiments" / "studies").glob("*.py") if p.stem != "__init__"}
    assert {n.rsplit(".", 1)[1] for n in named if n.startswith("experiments.studies.")} == studies
    for name in named:
        assert importlib.util.find_spec(name) is not None, f"{name}: no such module"


def test_every_markdown_link_resolves():
    """Relative links ``[text](target)`` of the README and of docs/ point at files or folders."""
    bad = []
    for md in [README, *sorted((ROOT / "docs").rglob("*.md"))]:
        for target in re.findall(r"\]\(([^)\s]+)\)", md.read_text(encoding="utf-8")):
            if re.match(r"[a-z]+:", target) or target.startswith("#"):
                continue
            if not (md.parent / target.split("#", 1)[0]).exists():
                bad.append(f"{md.relative_to(ROOT)}: {target}")
    assert not bad, "links to nothing:\n" + "\n".join(bad)


def test_notes_are_frozen_history_headed_by_what_supersedes_them():
    assert NOTES, "docs/notes/ holds the dated notes"
    for name in sorted(NOTES):
        head = (NOTES_DIR / name).read_text(encoding="utf-8").split("\n", 1)[0]
        assert head.startswith("> **Frozen history.**") and "Superseded by:" in head, (name, head)
    # none ships inside a package any more
    for pkg in ("hydrojax", "tuning", "experiments"):
        assert not NOTE_NAME.findall(" ".join(p.name for p in (ROOT / pkg).rglob("*.md"))), pkg


def test_library_and_commands_do_not_cite_the_notes():
    if not (ROOT / ".git").exists():
        return
    citing = set()
    for f in _tracked():
        if f.endswith(".py") and f.split("/", 1)[0] in ("hydrojax", "tuning", "experiments"):
            if NOTE_NAME.search((ROOT / f).read_text(encoding="utf-8")):
                citing.add(f)
    assert citing == NOTE_CITES_PENDING, f"modules citing a note by path: {sorted(citing)}"


# files that still name a study by its module path before the studies moved to
# experiments/studies/ (the plant's files, to be reworded with their next change)
MODULE_CITES_PENDING = set()


def test_every_python_m_module_named_anywhere_exists():
    """``python -m experiments.<...>`` in any tracked source, config or document names a module
    that exists (the notes excepted: they are history)."""
    import importlib.util

    if not (ROOT / ".git").exists():
        return
    stale = {}
    for f in _tracked():
        if not f.endswith((".py", ".md", ".toml")) or f.startswith("docs/notes/"):
            continue
        for name in re.findall(r"python -m\s+(experiments(?:\.[A-Za-z_]+)+)", (ROOT / f).read_text(encoding="utf-8")):
            if importlib.util.find_spec(name) is None:
                stale.setdefault(f, set()).add(name)
    assert set(stale) == MODULE_CITES_PENDING, f"files naming a module that does not exist: {stale}"
