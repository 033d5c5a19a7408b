"""What the commands print and write about a gain set: the paper's Table-1 form beside the paper's
numbers, the gains, the phases of the task, and the stability report (the certificate and the
valve's predicted limit cycles) that ``hydrojax stability`` and ``hydrojax tune`` share."""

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


HUNTING_POINTS = 8  # operating points of the hunting prediction (the cycles hardly change along the circle)


def valve_hunting(run, gains, n_points: int = HUNTING_POINTS) -> dict:
    """``hydrojax.hunting.hunting`` of a gain set on the task with the valve's play and dead zone
    on (the arm's ``nl.hysteresis``, ``nl.threshold``, ``nl.dead_zone``), whatever [plant] says: the cycles a
    real valve would hunt in. Returns {"valve": the widths [mA], "joints": per joint the cycle or
    None}."""
    import dataclasses

    import numpy as np

    from hydrojax import hunting, stability

    cfg = dataclasses.replace(run.rcfg, plant=dataclasses.replace(run.rcfg.plant, hysteresis=True, dead_zone=True))
    ops = stability.operating_points(run.model, run.ref.q_d, cfg, n_points)
    nl = run.model.nl
    return {"valve": {"hysteresis_mA": np.asarray(nl.hysteresis).tolist(), "threshold_mA": np.asarray(nl.threshold).tolist(),
                      "dead_zone_mA": np.asarray(nl.dead_zone).tolist()},
            "points": n_points, "joints": hunting.hunting(run.model, gains, cfg, ops, run.model.body.joint_names)}


def hunting_text(h: dict) -> str:
    """One line per hunting joint of ``valve_hunting``'s result (or that none hunts)."""
    hy, th, dz = h["valve"]["hysteresis_mA"], h["valve"]["threshold_mA"], h["valve"]["dead_zone_mA"]
    span = lambda x: f"{min(x):.3g}" if min(x) == max(x) else f"{min(x):.3g}-{max(x):.3g}"  # noqa: E731
    head = (f"valve hunting (hysteresis {span(hy)} mA, threshold {span(th)} mA, dead band ±{span(dz)} mA, "
            "as on the arm's valves; harmonic balance, hydrojax.hunting):")
    def row(name, c):
        line = (f"  {name}: {c['frequency_hz']:.2f} Hz, ±{c['amplitude_counts']:.0f} counts ({c['amplitude']:.3g} "
                f"rad or m), valve current ±{c['current_mA']:.2f} mA")
        if c["grows_from_mA"] > 0.01 * c["current_mA"]:  # the cycle needs a disturbance to start
            line += (f" (grows from ±{c['grows_from_mA']:.2g} mA: a joint whose command never moves that much, "
                     "as one the task holds still, may not start it)")
        return line

    rows = [row(name, c) for name, c in h["joints"].items() if c is not None]
    return "\n".join([head] + (rows or ["  none predicted (no joint has a cycle, or the linear loop is unstable already)"]))


def report_text(rep: dict) -> str:
    """Human-readable summary of ``hydrojax.stability.analyse``'s report."""
    w = rep["worst"]
    m = w["mode"]
    verdict = "STABLE" if rep["stable"] else "NOT STABLE"
    lines = [
        f"{verdict}: max spectral radius {rep['rho_max']:.6f} over {len(rep['rho'])} points "
        f"(margin 1 − ρ = {rep['margin']:+.2e}; {rep['state_size']} loop states)",
        f"worst point t = {w['t_s']:.2f} s: dominant mode {m['frequency_hz']:.2f} Hz, |λ| = {m['modulus']:.6f} "
        f"({'decays' if m['modulus'] < 1 else 'grows'} by e in {m['e_folding_s']:.3g} s), "
        f"damping {m['damping_ratio']:.4f}, joints {', '.join(m['joints'])}",
    ]
    if "states" in m:  # participation factors: the loop states that carry the mode
        lines.append("  carried by " + ", ".join(f"{k} {v:.2f}" for k, v in m["states"].items()))
    if "rate_task" in rep:
        r = rep["rate_task"]
        lines.append(f"over the whole task: mean growth per period {r:.6f} (the product of the points' one-period "
                     f"maps: a perturbation {'decays' if r < 1 else 'grows'} by e in {rep['rate_e_folding_s']:.3g} s)")
    if "gain_margin_m_bar" in rep:
        lines.append(f"gain margin: x{rep['gain_margin_m_bar']:.3g} on m_bar, x{rep['gain_margin_all']:.3g} on all "
                     f"three knobs; delay margin: {rep['delay_margin_samples']} extra samples")
    if "hunting" in rep:
        lines.append(hunting_text(rep["hunting"]))
    return "\n".join(lines)
