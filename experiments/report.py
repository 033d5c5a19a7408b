"""Tables printed by the commands: the paper's Table-1 form beside the paper's numbers."""

from __future__ import annotations

PAPER_TABLE1 = {  # simulation, error in mm (Kim & Lee, Table 1)
    "rms": {"x": 0.0423, "y": 0.0322, "z": 0.4835},
    "max": {"x": 0.1760, "y": 0.3220, "z": 1.9310},
}
PAPER_TABLE2 = {  # experiment, error in mm (Table 2)
    "rms": {"x": 0.7752, "y": 0.1460, "z": 0.7639},
    "max": {"x": 5.2652, "y": 0.3439, "z": 2.0391},
}


def table1(columns: dict) -> str:
    """columns: label → errors_mm dict {"rms": {x,y,z}, "max": {x,y,z}} → a text table."""
    cols = dict(columns)
    cols.setdefault("paper Table 1 (sim)", PAPER_TABLE1)
    width = max(12, *(len(k) for k in cols))
    head = f"{'error [mm]':<12}" + "".join(f" | {k:>{width}}" for k in cols)
    lines = [head, "-" * len(head)]
    for stat in ("rms", "max"):
        for ax in ("x", "y", "z"):
            row = f"{stat.upper() + ' ' + ax.upper():<12}"
            for c in cols.values():
                v = c[stat][ax]
                row += f" | {v:>{width}.4f}"
            lines.append(row)
    return "\n".join(lines)


def gains_table(gains_json: dict) -> str:
    """Per-joint m̄, ζ, ω_n and Kp, Ki, Kd as a text table."""
    keys = ("m_bar", "zeta", "omega_n", "Kp", "Ki", "Kd")
    n = len(gains_json["m_bar"])
    lines = ["joint | " + " | ".join(f"{k:>10}" for k in keys)]
    for j in range(n):
        lines.append(f"J{j + 1:<4} | " + " | ".join(f"{gains_json[k][j]:>10.4g}" for k in keys))
    return "\n".join(lines)


def phases_table(results: dict) -> str:
    """results: label → ``hydrojax.metrics.table1`` dict → whole / ramp / steady rows, position
    [mm] and tool orientation [mrad], RMS and max per axis."""
    head = (f"{'':<24} {'part':<7} | {'RMS X':>7} {'RMS Y':>7} {'RMS Z':>7} | {'max X':>7} {'max Y':>7} {'max Z':>7}"
            f" [mm] | {'RMS rx':>7} {'RMS ry':>7} {'RMS rz':>7} | {'max rx':>7} {'max ry':>7} {'max rz':>7} [mrad]")
    lines = [head, "-" * len(head)]
    for label, tab in results.items():
        parts = [("whole", tab)] + [(k, v) for k, v in tab.get("phases", {}).items()]
        for name, p in parts:
            e, r = p["errors_mm"], p.get("orientation_mrad")
            row = f"{label[:24]:<24} {name:<7} | " + " ".join(f"{e['rms'][a]:>7.4f}" for a in "xyz") + " | "
            row += " ".join(f"{e['max'][a]:>7.4f}" for a in "xyz") + "      | "
            if r is not None:
                row += " ".join(f"{r['rms'][a]:>7.4f}" for a in ("rx", "ry", "rz")) + " | "
                row += " ".join(f"{r['max'][a]:>7.4f}" for a in ("rx", "ry", "rz"))
            lines.append(row)
    return "\n".join(lines)


def behaviour_text(b: dict) -> str:
    """One line for ``hydrojax.metrics.cycles``' verdict, then one per cycling joint (amplitude in
    encoder counts and rad or m, frequency, growth between the last two thirds of the run)."""
    head = {"tracks": "loop: tracks (no joint cycles by 5 encoder counts or more)",
            "limit cycle": "loop: LIMIT CYCLE (bounded)",
            "diverged": f"loop: DIVERGED ({b['reason']})"}[b["verdict"]]
    rows = [f"  {name}: ±{c['amplitude_counts']:.0f} counts (±{c['amplitude']:.3g} rad or m) at {c['frequency_hz']:.2f} Hz, "
            f"last third / middle third {c['growth']:.2f}" for name, c in b["joints"].items()]
    return "\n".join([head] + rows)
