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


def table1(columns: dict, rms_3d: bool = False) -> str:
    """columns: label → errors_mm dict {"rms": {x,y,z}, "max": {x,y,z}} → a text table; with
    ``rms_3d`` a last row of each column's "rms_3d" entry (the 3-D RMS error; '-' where a column,
    such as the paper's, has none)."""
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
    if rms_3d:
        lines.append(f"{'RMS 3-D':<12}" + "".join(f" | {c['rms_3d']:>{width}.4f}" if "rms_3d" in c else f" | {'-':>{width}}"
                                                  for c in cols.values()))
    return "\n".join(lines)


def gains_table(gains_json: dict) -> str:
    """Per-joint m̄, ζ, ω_n and Kp, Ki, Kd as a text table."""
    from hydrojax.controllers import Gains, PIDGains

    keys = (*(k for k in Gains._fields if k in gains_json), *PIDGains._fields)
    n = len(gains_json["m_bar"])
    lines = ["joint | " + " | ".join(f"{k:>10}" for k in keys)]
    for j in range(n):
        lines.append(f"J{j + 1:<4} | " + " | ".join(f"{gains_json[k][j]:>10.4g}" for k in keys))
    return "\n".join(lines)


def phases_table(results: dict) -> str:
    """results: label → ``hydrojax.analysis.metrics.table1`` dict → whole / ramp / steady rows, position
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
    """One line for ``hydrojax.analysis.metrics.cycles``' verdict, then one per cycling joint (amplitude in
    encoder counts and rad or m, frequency, growth between the last two thirds of the run)."""
    from hydrojax.analysis.metrics import CYCLE_COUNTS

    head = {"tracks": f"loop: tracks (no joint cycles by {CYCLE_COUNTS:g} encoder counts or more)",
            "limit cycle": "loop: LIMIT CYCLE (bounded)",
            "diverged": f"loop: DIVERGED ({b['reason']})"}[b["verdict"]]
    rows = [f"  {name}: ±{c['amplitude_counts']:.0f} counts (±{c['amplitude']:.3g} rad or m) at {c['frequency_hz']:.2f} Hz, "
            f"last third / middle third {c['growth']:.2f}" for name, c in b["joints"].items()]
    return "\n".join([head] + rows)


HUNTING_POINTS = 8  # operating points of the hunting prediction (the cycles hardly change along the circle)


def hunting_text(h: dict) -> str:
    """One line per hunting joint of ``hydrojax.analysis.hunting.task_hunting``'s result (or that none hunts)."""
    hy, th, dz = h["valve"]["hysteresis_mA"], h["valve"]["threshold_mA"], h["valve"]["dead_zone_mA"]
    span = lambda x: f"{min(x):.3g}" if min(x) == max(x) else f"{min(x):.3g}-{max(x):.3g}"  # noqa: E731
    head = (f"valve hunting (hysteresis {span(hy)} mA, threshold {span(th)} mA, dead band ±{span(dz)} mA, "
            "as on the arm's valves; harmonic balance, hydrojax.analysis.hunting):")
    def row(name, c):
        line = (f"  {name}: {c['frequency_hz']:.2f} Hz, ±{c['amplitude_counts']:.0f} counts ({c['amplitude']:.3g} "
                f"rad or m), valve current ±{c['current_mA']:.2f} mA")
        if c["grows_from_mA"] > 0.01 * c["current_mA"]:  # the cycle needs a disturbance to start
            line += (f" (grows from ±{c['grows_from_mA']:.2g} mA: a joint whose command never moves that much, "
                     "as one the task holds still, may not start it)")
        return line

    rows = [row(name, c) for name, c in h["joints"].items() if c is not None]
    return "\n".join([head] + (rows or ["  none predicted (no joint has a cycle, or the linear loop is unstable already)"]))


def loop_margins_text(lm: dict) -> str:
    """Per joint the loop margins at the worst point (and the smallest along the task), then the
    MIMO disk margin, of ``hydrojax.analysis.margins.task_margins``'s result."""
    if "error" in lm:
        return f"loop margins: not available ({lm['error']})"
    w = lm["worst"]
    fmt = lambda x, spec: "none" if x is None else format(x, spec)  # noqa: E731
    lines = [f"loop margins (loop broken at each joint's valve current, the others closed) at t = {w['t_s']:.2f} s, "
             f"the point of the smallest disk margin" + ("" if w["stable"] else " (closed loop UNSTABLE there: the "
                                                            "margins are not meaningful)") + ":",
             f"  {'joint':<18} {'GM [dB]':>8} {'at [Hz]':>8} {'PM [deg]':>9} {'fc [Hz]':>8} {'disk':>6} "
             f"{'(gain [dB], phase [deg])':>25} | smallest along the task: GM [dB], PM [deg]"]
    for name, m in w["joints"].items():
        red = f" (gain reduction {m['gm_reduction_db']:.1f} dB)" if m["gm_reduction_db"] is not None else ""
        along = lm["min_along_task"][name]
        lines.append(f"  {name:<18} {fmt(m['gm_db'], '8.2f')} {fmt(m['gm_f_hz'], '8.2f')} {fmt(m['pm_deg'], '9.2f')} "
                     f"{fmt(m['fc_hz'], '8.3f')} {m['disk_margin']:6.3f} "
                     f"{'(±' + fmt(m['disk_gain_db'][1], '.2f') + ', ±' + format(m['disk_phase_deg'], '.1f') + ')':>25}"
                     f" | {fmt(along['gm_db'] and along['gm_db']['value'], '.2f')}, "
                     f"{fmt(along['pm_deg'] and along['pm_deg']['value'], '.2f')}{red}")
    a = min(lm["disk_margin"])
    lines.append(f"  MIMO disk margin at the valve inputs (symmetric, all joints at once; a lower bound): "
                 f"{w['disk_margin']:.4f} at {w['disk_f_hz']:.2f} Hz: gain ±{fmt(w['disk_gain_db'][1], '.2f')} dB, "
                 f"phase ±{w['disk_phase_deg']:.1f} deg (smallest along the task {a:.4f})")
    if not lm["all_stable"]:
        lines.append(f"  closed loop unstable at {lm['stable'].count(False)} of {lm['points']} points: the margins "
                     "there are not meaningful")
    return "\n".join(lines)


def report_text(rep: dict) -> str:
    """Human-readable summary of ``hydrojax.analysis.stability.analyse``'s report."""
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
    if "loop_margins" in rep:
        lines.append(loop_margins_text(rep["loop_margins"]))
    if "hunting" in rep:
        lines.append(hunting_text(rep["hunting"]))
    return "\n".join(lines)


def front_row(kind: str, pm_target: float, results: dict) -> dict:
    """One point of the front from a tune's results.json: the nominal 3-D RMS and max error of the
    tuned gains, the held-out p50/p95/p99 of the max error (largest axis) and the fraction under
    2 mm, the smallest phase and gain margin met over the joints along the task; and the same of
    the default gains ('defaults')."""
    def point(tab, held, stab):
        lm = (stab or {}).get("loop_margins", {}).get("min_along_task", {})
        pms = [v["pm_deg"]["value"] for v in lm.values() if v.get("pm_deg")]
        gms = [v["gm_db"]["value"] for v in lm.values() if v.get("gm_db")]
        e = (tab or {}).get("errors_mm", {})
        mx = held.get("max", {}).get("any", {}) if held else {}
        return {"nominal_rms_3d_mm": e.get("rms_3d"), "nominal_max_mm": max(e["max"].values()) if e.get("max") else None,
                "heldout_max_p50_mm": mx.get("median"), "heldout_max_p95_mm": mx.get("p95"),
                "heldout_max_p99_mm": mx.get("p99"),
                "heldout_under_2mm": held.get("frac_max_under_2mm") if held else None,
                "heldout_diverged": held.get("diverged_fraction") if held else None,
                "pm_met_deg": min(pms) if pms else None, "gm_met_db": min(gms) if gms else None}

    held = results.get("heldout", {})
    row = {"feedforward": kind, "pm_target_deg": pm_target,
           **point(results.get("after"), held.get("after (tuned)"), results.get("stability", {}).get("after")),
           "defaults": point(results.get("before"), held.get("before (Chang & Jung)"),
                             results.get("stability", {}).get("before")),
           "stopped": results.get("training", {}).get("stopped"), "iterations": results.get("training", {}).get("iterations")}
    tuned = results.get("training", {})
    row["gains"] = tuned.get("gains")
    return row


def front_table(rows: list) -> str:
    def f(x, fmt=".3f"):
        return "-" if x is None else format(x, fmt)

    head = (f"{'feed-forward':<12} {'PM target':>9} | {'RMS 3-D':>8} {'max':>7} | {'held-out max p50':>16} {'p95':>7} "
            f"{'p99':>7} {'<2mm':>5} | {'PM met':>7} {'GM met':>7}")
    lines = [head, "-" * len(head)]
    shown = set()
    for r in rows:
        for label, p in ((f"{r['pm_target_deg']:g}", r), ("defaults", r["defaults"])):
            if label == "defaults" and r["feedforward"] in shown:
                continue
            lines.append(f"{r['feedforward']:<12} {label:>9} | {f(p['nominal_rms_3d_mm'], '.4f'):>8} "
                         f"{f(p['nominal_max_mm']):>7} | {f(p['heldout_max_p50_mm']):>16} {f(p['heldout_max_p95_mm']):>7} "
                         f"{f(p['heldout_max_p99_mm']):>7} {f(p['heldout_under_2mm'], '.2f'):>5} | "
                         f"{f(p['pm_met_deg'], '.1f'):>7} {f(p['gm_met_db'], '.2f'):>7}")
        shown.add(r["feedforward"])
    return "\n".join(lines)
