"""The tables of the close-loop study (``experiments.studies.close_loop``): each plant's
identification against its truth, the coverage of the intervals over the plants, the Table-1
errors of each gain set per plant and their medians."""

from __future__ import annotations

STATS = tuple((s, a) for s in ("rms", "max") for a in "xyz") + (("rms_3d", None),)  # the Table-1 entries


def true_values(res, hidden, nominal) -> dict:
    """Row name → the hidden plant's value of each identified parameter (the replay sees beta_e
    only through beta_e / V_t: the hidden beta_e at the nominal volume)."""
    import numpy as np

    from tuning import identify as idf
    from tuning.plants import get_leaf

    eff = hidden.replace(hyd=hidden.hyd.replace(beta_e=hidden.hyd.beta_e * nominal.hyd.V_t / hidden.hyd.V_t))
    out = {}
    for row in res.table:
        paths = idf.PARAMS[row["parameter"]][0] if row["parameter"] in idf.PARAMS else (tuple(row["parameter"].split(".")),)
        val = np.asarray(get_leaf(eff, paths[0]), float)
        out[row["name"]] = float(val[row["joint"]] if row["joint"] is not None else val)
    return out


def identification_text(table: list) -> str:
    """The identification table (rows of ``tuning.identify``'s result with 'true' and
    'true_inside_ci95' added) as text."""
    import numpy as np

    w = max(len(r["name"]) for r in table)
    lines = [f"{'parameter':<{w}} | {'nominal':>10} | {'true':>10} | {'estimate':>10} | {'95 % interval':>24} | in? | determined"]
    for r in table:
        lo, hi = r["ci95"]
        ci = f"[{lo:.4g}, {hi:.4g}]" if np.isfinite(hi) else "(no information)"
        lines.append(f"{r['name']:<{w}} | {r['nominal']:10.4g} | {r['true']:10.4g} | {r['estimate']:10.4g} | {ci:>24} | "
                     f"{'yes' if r['true_inside_ci95'] else 'NO':>3} | {'yes' if r['determined'] else 'no'}")
    return "\n".join(lines)


def identification_summary(table: list) -> dict:
    """Counts of the identification table: unknowns, determined, and how many true values lie
    inside their 95 % interval (of all, of the determined)."""
    det = [r for r in table if r["determined"]]
    return {"unknowns": len(table), "determined": len(det),
            "true_inside_ci95": sum(r["true_inside_ci95"] for r in table),
            "determined_true_inside_ci95": sum(r["true_inside_ci95"] for r in det)}


def table1_entry(errors_mm: dict, stat: str, axis) -> float:
    """One Table-1 entry, a diverged run's (NaN) as +inf: the worst."""
    import math

    v = errors_mm[stat] if axis is None else errors_mm[stat][axis]
    return math.inf if v is None or math.isnan(v) else float(v)


def medians(per_plant: list) -> dict:
    """Label → Table-1 form {"rms": {x, y, z}, "max": {x, y, z}, "rms_3d"} of the medians across
    plants of each entry (``per_plant``: per plant label → errors_mm; a diverged run counts as +inf)."""
    import numpy as np

    out = {}
    for label in per_plant[0]:
        col = {"rms": {}, "max": {}}
        for stat, axis in STATS:
            m = float(np.median([table1_entry(p[label], stat, axis) for p in per_plant]))
            if axis is None:
                col[stat] = m
            else:
                col[stat][axis] = m
        out[label] = col
    return out


def winner(errors: dict) -> str:
    """The label of the lowest RMS 3-D error (label → errors_mm; the first on a tie)."""
    return min(errors, key=lambda k: table1_entry(errors[k], "rms_3d", None))


def summary_text(per_plant: list, meds: dict) -> str:
    """One line per plant (its index, the RMS 3-D error of each gain set, the winner, whether
    tuning on the identified plant beat tuning on the nominal one), then the medians' Table 1."""
    from experiments.runtime import report

    labels = list(meds)
    w = max(12, *(len(k) for k in labels))
    head = f"{'plant':>5} | " + " | ".join(f"{k:>{w}}" for k in labels) + f" | {'lowest RMS 3-D':<{w}} | identified < nominal"
    lines = ["RMS 3-D tool error on each hidden plant [mm]:", head, "-" * len(head)]
    for p in per_plant:
        e = p["errors_mm"]
        lines.append(f"{p['index']:>5} | " + " | ".join(f"{table1_entry(e[k], 'rms_3d', None):>{w}.4f}" for k in labels)
                     + f" | {p['winner']:<{w}} | {'yes' if p['identified_beats_nominal'] else 'no'}")
    beats = sum(p["identified_beats_nominal"] for p in per_plant)
    lines += ["", f"medians across {len(per_plant)} plants:", report.table1(meds, rms_3d=True), "",
              f"tuned on identified beats tuned on nominal (RMS 3-D) on {beats} of {len(per_plant)} plants"]
    return "\n".join(lines)


def coverage_table(per_plant: list) -> dict:
    """Per parameter name (beta_e, F_c, ...): over the plants' determined rows, how many have the
    truth inside their 95 % interval, of how many, and the median |z| (z = log(estimate / truth)
    / σ_log); and the totals ("all")."""
    import numpy as np

    rows = [r for p in per_plant for r in p["identification"]["parameters"] if r["determined"]]
    out = {}
    for name in list(dict.fromkeys(r["parameter"] for r in rows)) + ["all"]:
        sel = [r for r in rows if name == "all" or r["parameter"] == name]
        z = [abs(r["z"]) for r in sel if r.get("z") is not None]
        out[name] = {"determined": len(sel), "covered": sum(r["true_inside_ci95"] for r in sel),
                     "median_abs_z": float(np.median(z)) if z else None}
    return out


def coverage_text(table: dict) -> str:
    lines = [f"{'parameter':<14} | {'covered':>7} | {'of':>4} | median |z|"]
    for k, v in table.items():
        mz = f"{v['median_abs_z']:.3g}" if v["median_abs_z"] is not None else "-"
        lines.append(f"{k:<14} | {v['covered']:>7} | {v['determined']:>4} | {mz}")
    return "\n".join(lines)


def tally(doc: dict) -> None:
    """The medians and the wins of the plants done so far, into ``doc``."""
    per = doc["per_plant"]
    doc["medians"] = medians([p["errors_mm"] for p in per])
    doc["wins"] = {k: sum(p["winner"] == k for p in per) for k in doc["medians"]}
    doc["identified_beats_nominal"] = sum(p["identified_beats_nominal"] for p in per)
    doc["coverage"] = coverage_table(per)


# what the shares of one study must agree on to be one study (the code, its seed and settings)
SAME = ("seed", "plant", "uncertainty", "log", "identification", "evaluation_horizon_s", "tuning", "config")


def merge(docs: list) -> dict:
    """One study's results.json from the results.json of its shares (``--first``: plants of one
    seed split between processes or machines): the plants of all, by index, their medians, wins
    and coverage (``tally``), the shares' wall times (``wall_s.total``: their sum, the compute
    spent), and the provenance of the shares, which must be one clean commit. ValueError when the
    shares are not of one study (a setting in ``SAME``, the gains tuned on nominal, the commit),
    overlap, or one was interrupted."""
    from experiments.runtime.provenance import PROVENANCE_KEY

    if not docs:
        raise ValueError("no shares to merge")
    first = docs[0]
    nominal_gains = lambda doc: doc.get("tuned_on_nominal", {}).get("gains")  # noqa: E731
    for i, d in enumerate(docs):
        for key in SAME:
            if first.get(key) != d.get(key):
                raise ValueError(f"share {i + 1}: its {key!r} differs from share 1's: not one study")
        if nominal_gains(first) != nominal_gains(d):
            raise ValueError(f"share {i + 1}: its 'tuned_on_nominal' differs from share 1's: not one study")
        if d.get("interrupted"):
            raise ValueError(f"share {i + 1} was interrupted ({d['interrupted']}): run it again to complete it")
        prov = d.get(PROVENANCE_KEY) or {}
        if not prov.get("commit") or prov.get("dirty") or prov.get("commit") != (first.get(PROVENANCE_KEY) or {}).get("commit"):
            raise ValueError(f"share {i + 1}: commit {prov.get('commit')} (uncommitted changes: {prov.get('dirty')}), "
                             "share 1's " f"{(first.get(PROVENANCE_KEY) or {}).get('commit')}: the shares must run one clean commit")
    per = sorted((p for d in docs for p in d["per_plant"]), key=lambda p: p["index"])
    idx = [p["index"] for p in per]
    if len(set(idx)) != len(idx):
        raise ValueError(f"the shares overlap: plant(s) {sorted({i for i in idx if idx.count(i) > 1})} in more than one")
    out = {k: first[k] for k in SAME + ("tuned_on_nominal",) if k in first}
    out |= {"plants": len(per), "plants_done": len(per), "first": min(idx), "per_plant": per, "interrupted": None,
            "shares": [{"first": d.get("first", 0), "plants": d["plants"], "provenance": d.get(PROVENANCE_KEY)}
                       for d in docs],
            "wall_s": {"shares": [d.get("wall_s", {}).get("total") for d in docs],
                       "total": sum(d.get("wall_s", {}).get("total") or 0.0 for d in docs)}}
    tally(out)
    prov = dict(first[PROVENANCE_KEY])
    prov["command"] = " + ".join(str((d.get(PROVENANCE_KEY) or {}).get("command")) for d in docs)
    out[PROVENANCE_KEY] = prov
    return out
