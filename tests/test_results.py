"""docs/results.md holds no hand-typed figure: it is rendered from docs/results.json, whose every
row is a value read from a command's results JSON with that JSON's provenance, and a real
command's output goes through ``experiments.results`` to a table whose numbers are all that
command's."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import pytest

from experiments import results
from experiments.runtime import errors

ROOT = Path(__file__).resolve().parents[1]
# a number as a token of its own: not a digit inside a word, a commit hash or a path
NUMBER = re.compile(r"(?<![\w.])[-+]?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?(?![\w])")


def numbers(text: str) -> list:
    return [m.group(0) for m in NUMBER.finditer(text)]


def json_tokens(doc) -> set:
    """Every number of a JSON document, as written there and as each string's own tokens."""
    out = set()
    if isinstance(doc, dict):
        for k, v in doc.items():
            out |= set(numbers(str(k))) | json_tokens(v)
    elif isinstance(doc, list):
        for v in doc:
            out |= json_tokens(v)
    elif isinstance(doc, str):
        out |= set(numbers(doc))
    elif isinstance(doc, (int, float)) and not isinstance(doc, bool):
        out.add(repr(doc))
    return out


def _numbers_from(md: str, doc) -> list:
    """The numeric tokens of ``md`` that no value of ``doc`` accounts for: neither a number of it
    printed with the token's own precision nor a token of one of its strings."""
    tokens = json_tokens(doc)
    values = [float(t) for t in tokens]
    bad = []
    for tok in numbers(md):
        if tok in tokens:
            continue
        x = float(tok)
        digits = len(tok.split("e")[0].split(".")[1]) if "." in tok.split("e")[0] else 0
        if not any(math.isclose(v, x, rel_tol=0, abs_tol=0.5 * 10 ** -digits * (10 ** int(tok.split("e")[1]) if "e" in tok else 1))
                   for v in values):
            bad.append(tok)
    return bad


def test_docs_results_md_is_rendered_from_results_json_alone():
    doc = json.loads((ROOT / "docs" / "results.json").read_text(encoding="utf-8"))
    md = (ROOT / "docs" / "results.md").read_text(encoding="utf-8")
    assert md == results.render(doc), "docs/results.md is not what python -m experiments.results renders"
    assert doc["rows"], "no rows"
    claims = {(c.source, c.key): c for c in results.CLAIMS}
    for row in doc["rows"]:
        c = claims[(row["source"], row["key"])]  # every row is a claim of the command's table
        assert row["text"] == results.fmt(row["value"], c.fmt), row
        argv = results.SOURCES[row["source"]].argv
        made_by = " ".join(argv[:2]) if argv[0] == "-m" else "hydrojax " + row["source"]  # a study: -m module
        assert row["command"].replace("python -m", "-m", 1).startswith(made_by), row
        for field in ("commit", "cpu", "cores", "date"):
            assert row[field] not in (None, ""), (row["key"], field)
    # the numbers of the table are the rows' values and provenance, not the claims' descriptions
    assert not any(re.search(r"\d", c.what) for c in results.CLAIMS), "a number typed into a claim's description"
    bad = _numbers_from(md, [{k: v for k, v in row.items() if k != "what"} for row in doc["rows"]] + [doc["missing"]])
    assert not bad, f"numbers in docs/results.md that docs/results.json does not hold: {bad}"


@pytest.mark.slow
def test_a_command_output_becomes_rows_whose_numbers_are_all_that_commands(tmp_path, capsys):
    """``hydrojax validate`` run for real, then ``experiments.results`` over its output: each row's
    value is the one at its key in validate.json, the provenance is that JSON's, and every number
    of the rendered table is a number of that JSON."""
    import jax

    from experiments.commands import cli

    try:
        assert cli.main(["validate", "--samples", "2", "--out", str(tmp_path / "validate")]) == 0
    finally:
        jax.config.update("jax_enable_x64", True)
    src = json.loads((tmp_path / "validate" / "validate.json").read_text())
    p = src["provenance"]
    assert p["command"] == f"hydrojax validate --samples 2 --out {tmp_path / 'validate'}"
    assert p["cores"] >= 1 and p["cpu"] and re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ", p["date"])
    rows, missing = results.collect(tmp_path)
    assert {r["source"] for r in rows} == {"validate"} and "validate" not in missing
    assert len(rows) == sum(c.source == "validate" for c in results.CLAIMS)
    for row in rows:
        assert row["value"] == results.lookup(src, row["key"])
        assert (row["command"], row["commit"], row["cores"], row["date"]) == (p["command"], p["commit"], p["cores"], p["date"])
    md = results.render({"rows": rows, "missing": {}})
    assert "`hydrojax validate --samples 2` at commit" in md and str(tmp_path) not in md  # no output folder shown
    # the commit is shown by its first 10 hex digits, which can read as a number (e.g. 0780536e37)
    shown = md.replace(f"`{(p['commit'] or '')[:10]}", "`")
    assert not _numbers_from(shown, src), "a number in the table that the command did not write"
    # and the command-line entry point writes both files from that folder
    assert results.main(["--from", str(tmp_path), "--docs", str(tmp_path / "docs")]) == 0
    written = json.loads((tmp_path / "docs" / "results.json").read_text())
    assert (tmp_path / "docs" / "results.md").read_text() == results.render(written)


def test_the_table_shows_a_command_without_its_output_folder_nor_its_input_folders():
    assert results.shown_command("hydrojax tune --out /tmp/x --iterations 3") == "hydrojax tune --iterations 3"
    assert results.shown_command("hydrojax tune --out=/tmp/x") == "hydrojax tune"
    assert results.shown_command("python -m experiments.studies.close_loop --seed 3") == (
        "python -m experiments.studies.close_loop --seed 3")
    # an input by an absolute path: its file name (the folder was that machine's)
    assert results.shown_command("python -m experiments.studies.close_loop --nominal-gains /tmp/a/gains.json --seed 3") == (
        "python -m experiments.studies.close_loop --nominal-gains gains.json --seed 3")
    assert results.shown_command("hydrojax simulate --gains=/x/y/g.json --config cfg/c.toml") == (
        "hydrojax simulate --gains=g.json --config cfg/c.toml")


def test_lookup_and_fmt():
    doc = {"a": {"b": [{"c": 1.5}]}, "ok": True}
    assert results.lookup(doc, "a.b[0].c") == 1.5
    with pytest.raises(KeyError):
        results.lookup(doc, "a.x")
    assert results.fmt(True, "") == "yes" and results.fmt(0.123456, ".3g") == "0.123" and results.fmt(None, ".3g") == "null"
    assert _numbers_from("value 0.123 and 2", {"x": 0.12345, "y": "2 s"}) == []
    assert _numbers_from("value 0.124", {"x": 0.12345}) == ["0.124"]


def test_sources_not_measured_now_keep_the_rows_of_their_last_run():
    claim = {c.source: c for c in reversed(results.CLAIMS)}  # the first claim of each source

    def row(source, commit):
        c = claim[source]
        return {"source": source, "file": "f", "key": c.key, "what": c.what, "value": 1, "text": "1",
                "command": f"hydrojax {source}", "commit": commit, "dirty": False, "cpu": "c", "cores": 2, "date": "d"}

    earlier = {"rows": [row("bench", "old"), row("validate", "old"),
                        {**row("tune", "old"), "key": "a.claim.no.longer.made"}], "missing": {}}
    now = [row("validate", "new")]
    missing = {"bench": "not found", "tune": "not found"}
    rows, still, kept = results.keep_earlier(now, missing, earlier)
    assert [(r["source"], r["commit"]) for r in rows] == [("validate", "new"), ("bench", "old")]  # in claims' order
    assert kept == ["bench"] and still == {"tune": "not found"}  # a dropped claim is not kept
    md = results.render({"rows": rows, "missing": still})
    assert "## bench" in md and "`tune`: not found" in md


def test_skip_leaves_sources_out_of_the_run_and_refuses_an_unknown_name(tmp_path, monkeypatch):
    ran = []
    monkeypatch.setattr(results, "run_sources", lambda root, names, say=print: ran.extend(names) or {})
    with pytest.raises(errors.UserError, match="--skip tune,nope: no source nope"):
        results.main(["--run-all", "--skip", "tune,nope", "--from", str(tmp_path), "--docs", str(tmp_path / "d")])
    assert ran == []  # refused before anything ran
    with pytest.raises(errors.UserError, match="no results JSON"):  # nothing under --from: no rows
        results.main(["--run-all", "--skip", "close_loop, tune", "--from", str(tmp_path), "--docs", str(tmp_path / "d")])
    assert ran == [n for n in results.SOURCES if n not in ("close_loop", "tune")]

