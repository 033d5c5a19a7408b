"""``python -m experiments.results``: docs/results.md, regenerated from the JSON the commands write.

Reads the results JSON of each command behind a number the docs quote (``SOURCES``: simulate,
validate, stability, montecarlo, bench, tune, and the studies plausibility and close_loop) under
``--from`` (default out/results/<name>/),
and writes one row per claim (``CLAIMS``): the value, the command line that produced it, the
source's git commit (``+`` when the checkout had uncommitted changes), the machine (CPU model,
cores) and the UTC date, every field read from the JSON's ``provenance`` block
(``experiments.runtime.provenance.provenance``), none typed by hand. ``--run`` first runs the cheap commands
itself on short horizons (one after the other, each in its own process and without the persistent
compilation cache, so compile times are a cold start's: several minutes in all);
``--run-all`` also runs
``hydrojax tune`` on the full task and the long studies (tens of minutes each; the close-loop study, hours);
``--skip`` leaves named sources out of either. A source that is missing is listed as not
measured, its rows left out, unless the ``--docs`` folder's results.json has rows of an earlier
run of it: those are kept, with their own command, commit and date (``keep_earlier``), so a
source measured again replaces its rows and the others stand as last measured.

Writes, into the ``--docs`` folder (default docs), results.json (the rows, with each value's key
in its source JSON) and results.md (rendered from results.json alone: ``render``), atomically.
Exit status: 0 written; 1 written, but a command that ``--run`` ran failed (named on stderr); 2 bad
input (no usable results JSON, a ``--docs`` folder that cannot be written to).

    python -m experiments.results [--run | --run-all] [--skip NAMES] [--from DIR] [--docs DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path
from typing import NamedTuple


class Source(NamedTuple):
    """A command whose results JSON holds claims: the file under its folder, the ``hydrojax``
    arguments ``--run`` gives it (its ``--out`` added), whether ``--run`` runs it (else only
    ``--run-all``), and how long a run may take [s] before it is stopped."""

    file: str
    argv: tuple
    cheap: bool = True
    timeout_s: float = 1800.0


SOURCES = {
    "simulate": Source("results.json", ("simulate", "--horizon", "10", "--no-figures")),
    "validate": Source("validate.json", ("validate", "--samples", "8")),
    "stability": Source("stability.json", ("stability", "--points", "16")),
    "montecarlo": Source("results.json", ("montecarlo", "--n", "16", "--horizon", "5", "--no-figures")),
    "bench": Source("bench.json", ("bench", "--short", "--dtype", "float64")),
    "tune": Source("results.json", ("tune",), cheap=False),
    "plausibility": Source("plausibility.json", ("-m", "experiments.studies.plausibility", "--n", "256"), cheap=False),
    "close_loop": Source("results.json", ("-m", "experiments.studies.close_loop"), cheap=False, timeout_s=8 * 3600.0),
}


class Claim(NamedTuple):
    """One row: ``source``'s value at ``key`` (dotted, ``[i]`` for a list item), described by
    ``what`` and printed with ``fmt``."""

    source: str
    what: str
    key: str
    fmt: str = ".4g"


_AXES = (("x", "X"), ("y", "Y"), ("z", "Z"), ("3d", "in space"))
_DECILES = ((10, "lower decile"), (50, "median"), (90, "upper decile"))

def _of(source: str, *rows) -> tuple:
    """The claims of one source: each row (what, key[, fmt])."""
    return tuple(Claim(source, *row) for row in rows)


CLAIMS = (
    *_of("simulate",
         *((f"{stat} tool error {a.upper()} [mm], default gains", f"errors_mm.{stat.lower()}.{a}", ".4f")
           for stat in ("RMS", "max") for a in "xyz"),
         ("periods simulated (control period L_s [s] in the same JSON)", "periods", "d"),
         ("diverged", "diverged", ""),
         ("rollout run time [s] (after compiling)", "timing_s.run", ".3g"),
         ("rollout compile time [s]", "timing_s.compile", ".3g"),
         ("plant-steps per second", "plant_steps_per_s", ".3g")),
    *_of("validate",
         *((f"max relative error against Pinocchio: {q}", f"quantities.{q}.max_rel", ".2e")
           for q in ("fk", "tool_pose", "tool_jacobian", "M", "h", "g", "rnea", "aba")),
         ("all quantities within the tolerance", "passed", "")),
    *_of("stability",
         ("default gains certified stable", "stable", ""),
         ("max spectral radius along the task", "rho_max", ".6f"),
         ("gain margin on m_bar [x]", "gain_margin_m_bar", ".3g"),
         ("delay margin [extra samples]", "delay_margin_samples", "")),
    *_of("montecarlo",
         ("sampled plants", "plants", "d"),
         ("default gains: fraction of plants diverged", "gain_sets.default.summary.diverged_fraction", ".3g"),
         ("default gains: median max error Y [mm]", "gain_sets.default.summary.max.y.median", ".4f"),
         ("default gains: plant-steps per second, compiling included", "gain_sets.default.timing.plant_steps_per_s",
          ".3g")),
    *_of("bench",
         ("forward rollout [µs per control period]", "single[0].forward_us_per_step", ".3g"),
         ("speed-up against a Python loop of Pinocchio aba + numpy hydraulics [x]", "speedup_vs_pinocchio.float64",
          ".3g"),
         ("Monte Carlo, the CPU split into two host devices [plant-steps/s]", "montecarlo_best_2dev_steps_per_s", ".3g"),
         ("the bench's own wall time [s], compiling included", "bench_s", ".3g")),
    *_of("tune",
         *((f"after tuning: RMS tool error {a.upper()} [mm], whole task", f"after.errors_mm.rms.{a}", ".4f") for a in "xyz"),
         ("stopped by", "training.stopped", ""),
         ("iterations", "training.iterations", "d"),
         ("tuned gains certified stable", "stability.after.stable", ""),
         ("tuned gains: gain margin on m_bar [x]", "stability.after.gain_margin_m_bar", ".3g"),
         ("wall time in all [s]", "wall_s.total", ".3g")),
    *_of("plausibility",
         ("sampled plants (default gains, whole task)", "plants", "d"),
         *((f"plants' RMS tool error {name} [mm], {q}", f"rms.{a}.p{p}", ".3f") for a, name in _AXES for p, q in _DECILES),
         *((f"the real arm's RMS tool error {name} (the paper's experiment): its percentile among the plants [%]",
            f"rms.{a}.table2_percentile", ".1f") for a, name in _AXES),
         ("the real arm's RMS error in space lies between the plants' lower and upper decile", "plausible", "")),
    *_of("close_loop",
         ("hidden plants, each identified from one logged run", "plants_done", "d"),
         *((f"median over the hidden plants: RMS tool error in space [mm], {label}", f"medians.{label}.rms_3d", ".4f")
           for label in ("defaults", "tuned on nominal", "tuned on identified")),
         *((f"median over the hidden plants: max tool error {a.upper()} [mm], {label}", f"medians.{label}.max.{a}", ".4f")
           for label in ("tuned on nominal", "tuned on identified") for a in "xyz"),
         ("hidden plants where the gains tuned on the identified plant beat those tuned on the nominal one (RMS error "
          "in space)", "identified_beats_nominal", "d"),
         ("determined parameters over the hidden plants", "coverage.all.determined", "d"),
         ("of those, the ones whose reported interval holds the truth", "coverage.all.covered", "d"),
         ("median absolute z of the determined parameters (log error over its reported standard deviation)",
          "coverage.all.median_abs_z", ".3g"),
         ("wall time in all [s]", "wall_s.total", ".3g")),
)

_KEY = re.compile(r"([^.\[\]]+)|\[(\d+)\]")


def lookup(doc, key: str):
    """The value at a dotted ``key`` of a JSON document (``a.b[0].c``); KeyError when absent."""
    for name, index in _KEY.findall(key):
        doc = doc[int(index)] if index else doc[name]
    return doc


def fmt(value, spec: str) -> str:
    """A JSON value as the table prints it."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, str) or not spec or not isinstance(value, (int, float)):
        return str(value)
    try:
        return format(value, spec)
    except ValueError:  # e.g. a float where the claim expects an integer (a file of another version)
        return str(value)


PROVENANCE_FIELDS = ("command", "commit", "dirty", "cpu", "cores", "date")  # what a row quotes


def _read(path: Path):
    """(doc, None) for a results JSON with a whole provenance block, else (None, why not)."""
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None, f"{path}: not found"
    except (OSError, ValueError) as err:
        return None, f"{path}: not readable JSON ({type(err).__name__}: {' '.join(str(err).split())})"
    if not isinstance(doc, dict):
        return None, f"{path}: expected a JSON object, got {type(doc).__name__}"
    p = doc.get("provenance")
    if p is None:
        return None, f"{path}: no provenance block (written by an older version)"
    lacking = [k for k in PROVENANCE_FIELDS if not isinstance(p, dict) or k not in p]
    if lacking:
        return None, f"{path}: incomplete provenance block (no {', '.join(lacking)})"
    return doc, None


def collect(root: Path) -> tuple[list, dict]:
    """(rows, missing) from the results JSON under ``root``/<source>/: one row per claim whose
    source exists; ``missing``: source → why it gave no rows (missing, not JSON, not an object,
    no or an incomplete provenance block)."""
    rows, missing, docs = [], {}, {}
    for name, src in SOURCES.items():
        path = root / name / src.file
        doc, why = _read(path)
        if why:
            missing[name] = why
        else:
            docs[name] = (path, doc)
    for c in CLAIMS:
        if c.source not in docs:
            continue
        path, doc = docs[c.source]
        try:
            value = lookup(doc, c.key)
        except (KeyError, IndexError, TypeError):
            continue  # e.g. a gain set or a measurement that run did not make
        p = doc["provenance"]
        rows.append({"source": c.source, "file": str(path), "key": c.key, "what": c.what, "value": value,
                     "text": fmt(value, c.fmt), "command": p["command"], "commit": p["commit"], "dirty": p["dirty"],
                     "cpu": p["cpu"], "cores": p["cores"], "date": p["date"]})
    return rows, missing


def keep_earlier(rows: list, missing: dict, earlier: dict) -> tuple[list, dict, list]:
    """(rows, missing, kept) with the rows of ``earlier`` (the docs/results.json of a previous
    run) for the sources not measured now: a source found under --from replaces its rows, one not
    found keeps those of its last run (each row carries its own command, commit and date).
    ``kept``: the sources whose earlier rows were kept. Rows of claims no longer in ``CLAIMS``
    are dropped; the rows come in the order of ``CLAIMS``."""
    order = {(c.source, c.key): i for i, c in enumerate(CLAIMS)}
    have = {r["source"] for r in rows}
    old = [r for r in earlier.get("rows", []) if isinstance(r, dict) and r.get("source") in missing
           and r["source"] not in have and (r["source"], r.get("key")) in order]
    kept = list(dict.fromkeys(r["source"] for r in old))
    merged = sorted(rows + old, key=lambda r: order[(r["source"], r["key"])])
    return merged, {k: v for k, v in missing.items() if k not in kept}, kept


def shown_command(line: str) -> str:
    """A command line as the table shows it: without its ``--out`` folder (where that run wrote
    is not what it measured, and a temporary folder is no command to rerun), and an input given
    by an absolute path as its file name (the folder was that machine's; the name says which
    file, e.g. ``gains.json``)."""
    words = line.split(" ")
    keep, skip = [], False
    for w in words:
        if skip:
            skip = False
        elif w == "--out":
            skip = True
        elif not w.startswith("--out="):
            flag, eq, value = w.partition("=") if w.startswith("--") and "=" in w else ("", "", w)
            if value.startswith("/") and len(value) > 1:
                value = Path(value).name
            keep.append(flag + eq + value)
    return " ".join(keep)


def render(doc: dict) -> str:
    """docs/results.md from the document ``main`` writes as docs/results.json (nothing else)."""
    lines = ["# Results", "",
             "Generated by `python -m experiments.results` from the JSON the commands wrote; do not edit by hand.",
             "Each row: the value, the command that produced it, the commit of the code (`+`: with uncommitted",
             "changes), the machine and the UTC date, as recorded in that JSON. Rerun the command (or",
             "`python -m experiments.results --run`) to check a number; how the numbers came about is in",
             "[`notes/`](notes/).", ""]
    by_source: dict = {}
    for row in doc["rows"]:
        by_source.setdefault(row["source"], []).append(row)
    for source, rows in by_source.items():
        head = rows[0]
        commit = (head["commit"] or "not a checkout")[:10] + ("+" if head["dirty"] else "")
        lines += [f"## {source}", "",
                  f"`{shown_command(head['command'])}` at commit `{commit}` on {head['cpu']} ({head['cores']} cores), "
                  f"{head['date']}", "",
                  "| claim | value |", "|---|---|"]
        for row in rows:
            assert (row["command"], row["commit"], row["date"]) == (head["command"], head["commit"], head["date"])
            lines.append(f"| {row['what']} | {row['text']} |")
        lines.append("")
    if doc["missing"]:
        lines += ["## Not measured", ""] + [f"- `{name}`: {why}" for name, why in doc["missing"].items()] + [""]
    return "\n".join(lines)


def run_sources(root: Path, names, say=print) -> dict:
    """Run the ``hydrojax`` command of each source in ``names`` (one after the other, each in its
    own process, stopped after its ``timeout_s``), writing to ``root``/<name>; name → exit status
    (None: stopped)."""
    status = {}
    for name in names:
        argv = [*SOURCES[name].argv, "--out", str(root / name)]
        module = argv[0] == "-m"  # a study: python -m experiments.studies.<name>
        say(f"running: {'python' if module else 'hydrojax'} {' '.join(argv)}", flush=True)
        t0 = time.perf_counter()
        cmd = [sys.executable, *argv] if module else [sys.executable, "-m", "experiments.commands.cli", *argv]
        try:  # without the persistent compilation cache: compile times are a cold start's
            r = subprocess.run(cmd, timeout=SOURCES[name].timeout_s,
                               stdout=subprocess.DEVNULL, env={**os.environ, "HYDROJAX_CACHE_DIR": ""})
            status[name] = r.returncode
        except subprocess.TimeoutExpired:
            status[name] = None
        say(f"  exit {status[name]} after {time.perf_counter() - t0:.0f} s", flush=True)
    return status


def main(argv=None) -> int:
    from experiments.runtime import errors, files

    ap = argparse.ArgumentParser(prog="python -m experiments.results", description=__doc__.splitlines()[0])
    ap.add_argument("--run", action="store_true", help="first run the cheap commands (short horizons, a few minutes)")
    ap.add_argument("--run-all", action="store_true", help="also run hydrojax tune on the full task and the studies (hours)")
    ap.add_argument("--skip", default="", metavar="NAMES",
                    help=f"comma-separated sources --run / --run-all leave out (of {', '.join(SOURCES)}): their rows stay "
                         "those of their last run")
    ap.add_argument("--from", dest="root", default="out/results", help="folder of the commands' outputs (default out/results)")
    ap.add_argument("--docs", default="docs", help="folder to write results.md and results.json to (default docs)")
    args = ap.parse_args(argv)
    root, docs = Path(args.root), Path(args.docs)
    skip = [x.strip() for x in args.skip.split(",") if x.strip()]
    unknown = [x for x in skip if x not in SOURCES]
    if unknown:
        raise errors.UserError(f"--skip {args.skip}: no source {', '.join(unknown)} (the sources: {', '.join(SOURCES)})")
    if root.exists() and not root.is_dir():
        raise errors.UserError(f"--from {root}: exists and is not a folder")
    files.prepare_out(docs, "--docs")  # before any run: a folder we can write to
    failed = {}
    if args.run or args.run_all:
        status = run_sources(root, [n for n, s in SOURCES.items() if (s.cheap or args.run_all) and n not in skip])
        failed = {n: c for n, c in status.items() if c not in (errors.EXIT_OK, errors.EXIT_DIVERGED)}
    rows, missing = collect(root)
    kept = []
    if (docs / "results.json").is_file():  # the sources not measured now keep the rows of their last run
        try:
            earlier = json.loads((docs / "results.json").read_text(encoding="utf-8"))
        except (OSError, ValueError):
            earlier = {}
        rows, missing, kept = keep_earlier(rows, missing, earlier if isinstance(earlier, dict) else {})
    if not rows:
        raise errors.UserError(f"--from {root}: no results JSON with a provenance block (run with --run)"
                               + (f"; every command run failed ({_failures(failed)})" if failed else ""))
    doc = {"rows": rows, "missing": missing}
    files.write_json(docs / "results.json", doc)
    files.write_text(docs / "results.md", render(doc))
    print(f"wrote {docs / 'results.md'} and results.json: {len(rows)} rows"
          + (f"; the rows of earlier runs kept for {', '.join(kept)} (not under {root})" if kept else "")
          + (f"; not measured: {', '.join(missing)}" if missing else ""))
    if failed:
        print(f"python -m experiments.results: {len(failed)} of the commands run failed ({_failures(failed)}); "
              "their rows are those of earlier runs, if any", file=sys.stderr)
        return errors.EXIT_FAILED
    return 0


def _failures(failed: dict) -> str:
    return ", ".join(f"{n}: {'stopped after its time limit' if c is None else f'exit {c}'}" for n, c in failed.items())


if __name__ == "__main__":  # the one error path of the commands
    from experiments.runtime.session import program_exit, run_main

    sys.exit(program_exit(run_main("python -m experiments.results", main, sys.argv[1:])))
