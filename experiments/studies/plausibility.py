"""Is the real arm a plausible draw of the uncertain plant? The paper's experiment (Kim & Lee,
Table 2) against the Monte Carlo distribution of the default gains' tracking errors.

Runs ``hydrojax montecarlo`` on N sampled plants of a config's [montecarlo] distribution (the
default gains only, the whole task) or reads a results.json it wrote (``--from``), and reports,
per axis and for the 3-D error, the 10th / 50th / 90th percentiles of the plants' RMS and max
errors and the percentile at which each of Table 2's numbers falls. Table 2 is a plausible draw
when its 3-D RMS lies between the plants' 10th and 90th percentile. Writes DIR/plausibility.json
and DIR/plausibility.png (the CDFs with Table 2 marked).

    python -m experiments.studies.plausibility [--n 256] [--seed 21] [--config F] [--out DIR]
    python -m experiments.studies.plausibility --from out/montecarlo/results.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

PERCENTILES = (10, 50, 90)


def compare(rms_mm, max_mm, table2: dict) -> dict:
    """Percentiles of per-plant errors and where Table 2 falls.

    rms_mm, max_mm: (N, 3) [mm] per-plant RMS and max tool error X, Y, Z (rows with NaN: plants
    that diverged, left out and counted). table2: {"rms": {x, y, z}, "max": {x, y, z}} [mm].
    Returns {"plants", "diverged", "rms"/"max": {axis: {"p10", "p50", "p90", "table2",
    "table2_percentile", "inside_p10_p90"}}} with axis in x, y, z and (rms only) 3d."""
    import numpy as np

    rms, mx = np.asarray(rms_mm, float), np.asarray(max_mm, float)
    ok = np.all(np.isfinite(rms), axis=1) & np.all(np.isfinite(mx), axis=1)
    rms, mx = rms[ok], mx[ok]
    out = {"plants": int(ok.size), "diverged": int((~ok).sum())}
    t2_3d = float(np.sqrt(sum(table2["rms"][a] ** 2 for a in "xyz")))
    for stat, arr in (("rms", rms), ("max", mx)):
        cols = {a: arr[:, j] for j, a in enumerate("xyz")}
        ref = dict(table2[stat])
        if stat == "rms":
            cols["3d"] = np.sqrt(np.sum(arr ** 2, axis=1))
            ref["3d"] = t2_3d
        out[stat] = {}
        for a, col in cols.items():
            row = {f"p{p}": float(np.percentile(col, p)) for p in PERCENTILES} if col.size else {}
            row["table2"] = float(ref[a])
            row["table2_percentile"] = float(100.0 * np.mean(col <= ref[a])) if col.size else None
            row["inside_p10_p90"] = bool(col.size and row["p10"] <= ref[a] <= row["p90"])
            out[stat][a] = row
    out["plausible"] = out["rms"]["3d"]["inside_p10_p90"]
    return out


def read_montecarlo(src, flag: str):
    """(gain set, rms (N, 3), max (N, 3) [mm], verdicts) of a ``hydrojax montecarlo`` results.json:
    its 'default' gain set (else its first); ``UserError`` naming ``flag``, the file and what it
    lacks when it is no such file (not JSON, another command's, a partial one, no plant evaluated)."""
    from experiments.runtime import errors

    where = f"{flag} {src}"
    try:
        doc = json.loads(Path(src).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise errors.UserError(f"{where}: file not found") from None
    except (OSError, ValueError) as err:
        raise errors.UserError(f"{where}: not a readable JSON file ({' '.join(str(err).split())})") from None
    sets = doc.get("gain_sets") if isinstance(doc, dict) else None
    if not isinstance(sets, dict) or not sets:
        raise errors.UserError(f"{where}: no gain_sets: not the results.json of hydrojax montecarlo")
    label = "default" if "default" in sets else next(iter(sets))
    gs = sets[label]
    per = gs.get("per_plant") if isinstance(gs, dict) else None
    nan = float("nan")
    out = []
    for key in ("rms_mm", "max_mm"):
        rows = per.get(key) if isinstance(per, dict) else None
        ok = isinstance(rows, list) and all(
            isinstance(r, list) and len(r) == 3
            and all(v is None or (isinstance(v, (int, float)) and not isinstance(v, bool)) for v in r) for r in rows)
        if not ok:
            raise errors.UserError(f"{where}: gain_sets.{label}.per_plant.{key}: expected one [x, y, z] row of numbers "
                                   "[mm] per plant (a results.json of hydrojax montecarlo)")
        out.append([[nan if v is None else float(v) for v in r] for r in rows])
    rms, mx = out
    if len(rms) != len(mx):
        raise errors.UserError(f"{where}: gain_sets.{label}.per_plant: {len(rms)} rms_mm rows but {len(mx)} max_mm rows")
    finite = [r for r, m in zip(rms, mx) if all(v == v for v in r + m)]
    if not finite:
        raise errors.UserError(f"{where}: gain set {label!r} has no plant with finite errors "
                               f"({len(rms)} plants, every one diverged or none evaluated): nothing to compare")
    summary = gs.get("summary")
    return label, rms, mx, summary.get("verdicts") if isinstance(summary, dict) else None


def text(res: dict) -> str:
    lines = [f"Table 2 (the real arm) against {res['plants'] - res['diverged']} sampled plants "
             f"({res['diverged']} diverged, left out), default gains, whole task [mm]:",
             f"{'':10} | {'p10':>8} {'p50':>8} {'p90':>8} | {'Table 2':>8} {'pct':>6}"]
    for stat in ("rms", "max"):
        for a, r in res[stat].items():
            lines.append(f"{stat.upper() + ' ' + a.upper():10} | {r['p10']:8.3f} {r['p50']:8.3f} {r['p90']:8.3f} | "
                         f"{r['table2']:8.3f} {r['table2_percentile']:5.1f}%")
    verdict = "a plausible draw" if res["plausible"] else "NOT a plausible draw"
    lines.append(f"3-D RMS: Table 2 is {verdict} (between the plants' 10th and 90th percentile: "
                 f"{res['rms']['3d']['p10']:.3f} .. {res['rms']['3d']['p90']:.3f} mm)")
    return "\n".join(lines)


def figure(rms_mm, res: dict, path: Path) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    rms = np.asarray(rms_mm, float)
    rms = rms[np.all(np.isfinite(rms), axis=1)]
    cols = {"X": rms[:, 0], "Y": rms[:, 1], "Z": rms[:, 2], "3-D": np.sqrt(np.sum(rms ** 2, axis=1))}
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for (name, col), key, c in zip(cols.items(), ("x", "y", "z", "3d"), ("C0", "C1", "C2", "k")):
        xs = np.sort(col)
        ax.step(xs, np.arange(1, xs.size + 1) / xs.size, where="post", color=c, label=f"RMS {name}")
        ax.axvline(res["rms"][key]["table2"], color=c, ls="--", lw=1)
    ax.axhspan(0.1, 0.9, color="0.9", zorder=0)
    ax.set_xscale("log")
    ax.set_xlabel("RMS tool error over the task [mm] (dashed: the real arm, Table 2)")
    ax.set_ylabel("fraction of sampled plants")
    ax.legend(loc="lower right")
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    from experiments.runtime import files

    files.save_figure(fig, path, dpi=120)  # atomic: never a half-written figure
    plt.close(fig)
    return str(path)


def main(argv=None) -> int:
    from experiments.runtime import report, errors, files

    from experiments.runtime import flags

    ap = argparse.ArgumentParser(prog="python -m experiments.studies.plausibility", description=__doc__.splitlines()[0],
                                 parents=[flags.config("TOML config whose [montecarlo] sets the uncertainty (default: built-in)"), flags.out("out/plausibility"),
                                          flags.seed(21, "the sample")])
    ap.add_argument("--n", type=int, default=256, help="plants (default 256)")
    ap.add_argument("--from", dest="source", metavar="RESULTS", help="a hydrojax montecarlo results.json to read instead of running")
    args = ap.parse_args(argv)
    from experiments.runtime.session import started, study_prog

    errors.positive_int("--n", args.n)
    errors.int_flag("--seed", args.seed)
    with started(study_prog("plausibility"), args) as (_, out):
        if args.source:
            src = Path(args.source)
        else:
            import subprocess
            import sys

            mc_args = ["--n", str(args.n), "--seed", str(args.seed), "--no-certificate", "--no-figures",
                       "--out", str(out / "montecarlo")] + (["--config", args.config] if args.config else [])
            # the command as a user runs it (its own process: its XLA flags and host devices)
            code = subprocess.run([sys.executable, "-m", "experiments.commands.cli", "montecarlo", *mc_args]).returncode
            if code not in (0, errors.EXIT_DIVERGED):
                return code
            src = out / "montecarlo" / "results.json"
        label, rms, mx, verdicts = read_montecarlo(src, "--from" if args.source else "montecarlo")
        res = {"source": str(src), "gain_set": label, **compare(rms, mx, report.PAPER_TABLE2), "verdicts": verdicts}
        print(text(res))
        files.write_json(out / "plausibility.json", res, with_provenance=True)
        print("wrote " + ", ".join([str(out / "plausibility.json"), figure(rms, res, out / "plausibility.png")]))
    return 0


if __name__ == "__main__":  # the one error path of the commands
    from experiments.runtime.session import run_study

    sys.exit(run_study("plausibility"))
