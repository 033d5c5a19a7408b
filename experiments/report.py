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
