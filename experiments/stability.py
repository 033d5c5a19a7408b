"""``hydrojax stability``: a stability certificate of a gain set on the task, before any long run.

Linearises the discrete closed loop (plant, valve, controller memory with its one-sample delay)
with ``jax.jacfwd`` at ``--points`` operating points along the task (``hydrojax.stability``) and
reports, per point, the spectral radius ρ of the one-period map; the worst point with its
dominant mode (frequency in Hz, damping, the joints that move most); the gain margin (largest
factor on m̄, and on all three knobs, that keeps every ρ < 1) and the delay margin (extra samples
of delay tolerated). Writes DIR/stability.json and DIR/stability.png (ρ along the path;
eigenvalues of the worst point in the unit disc).

Loop margins as an engineer reads them (``hydrojax.margins``, from the same one-period maps): per
joint, the loop broken at its valve current with the others closed, the gain margin [dB] at the
phase crossover, the phase margin [deg] at the gain crossover and its frequency [Hz], and the
loop-at-a-time disk margin; the MIMO symmetric disk margin at the valve inputs; at the point of
the smallest disk margin and along the task. In stability.json under "loop_margins"; the worst
loop's Bode and Nyquist plots in DIR/margins.png.

The certificate leaves the valve's play (hysteresis) and dead zone out. Their limit cycles are
predicted by harmonic balance (``hydrojax.hunting``) with the arm's own play and dead-zone widths
switched on: per joint the frequency and size of the cycle the loop would hunt in on a real valve
(``--hunting-points`` points; 0 skips it).

Exit codes: 0 stable (every ρ < 1), 3 not stable (the report is still written), 2 bad input.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="hydrojax stability", description=__doc__.splitlines()[0],
                                 epilog="exit codes: 0 stable, 3 not stable (report written), 2 bad input")
    ap.add_argument("--config", help="TOML config (default: the built-in arm and the paper's task)")
    ap.add_argument("--gains", help="gains.json to analyse instead of the config's / default gains")
    ap.add_argument("--points", type=int, default=64, help="operating points along the task (default 64)")
    ap.add_argument("--out", default="out/stability", help="output folder (default out/stability)")
    ap.add_argument("--no-margins", action="store_true", help="skip the gain, delay and loop margins")
    ap.add_argument("--hunting-points", type=int, default=HUNTING_POINTS,
                    help=f"operating points of the valve-hunting prediction (default {HUNTING_POINTS}; 0: skip it)")
    args = ap.parse_args(argv)
    if args.points < 2:
        print(f"hydrojax stability: --points: must be >= 2, got {args.points}", file=sys.stderr)
        return 2
    if args.hunting_points < 0:
        print(f"hydrojax stability: --hunting-points: must be >= 0, got {args.hunting_points}", file=sys.stderr)
        return 2

    import jax

    jax.config.update("jax_enable_x64", True)
    from experiments import build, config, figures, gains_io
    from hydrojax import stability

    try:
        cfg = config.load(args.config)
        run = build.build(cfg)
        gains = gains_io.gains_for(run, args.gains)
    except (ValueError, FileNotFoundError) as err:
        print(f"hydrojax stability: {err}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    try:
        rep = stability.analyse(run.model, gains, run.ref.q_d, run.rcfg, n_points=args.points,
                                margins=not args.no_margins, joint_names=run.model.body.joint_names)
    except ValueError as err:  # a task too short to linearise, or a non-finite linearisation
        print(f"hydrojax stability: {err}", file=sys.stderr)
        return 2
    if not args.no_margins:
        rep["loop_margins"] = loop_margin_report(run, gains, args.points)
    if args.hunting_points:
        rep["hunting"] = valve_hunting(run, gains, args.hunting_points)
    rep["wall_s"] = time.perf_counter() - t0
    rep["gains"] = gains_io.gains_to_json(gains, run.rcfg.L, run.model.body.joint_names)
    print(report_text(rep))
    (out / "stability.json").write_text(json.dumps(rep, indent=2))
    w = rep["worst"]
    png = figures.stability(rep["t_s"], rep["rho"], rep["eigenvalues_worst"]["re"], rep["eigenvalues_worst"]["im"],
                            out / "stability.png", worst_t=w["t_s"],
                            title=f"max ρ = {rep['rho_max']:.5f} at t = {w['t_s']:.1f} s "
                                  f"({w['mode']['frequency_hz']:.1f} Hz, {', '.join(w['mode']['joints'])})")
    written = [str(out / "stability.json"), str(png)]
    lm = rep.get("loop_margins")
    if lm and "error" not in lm:
        written.append(str(margins_figure(run, gains, lm, out / "margins.png")))
    print(f"wrote {', '.join(written)} ({rep['wall_s']:.0f} s)")
    return 0 if rep["stable"] else 3


HUNTING_POINTS = 8  # operating points of the hunting prediction (the cycles hardly change along the circle)


def valve_hunting(run, gains, n_points: int = HUNTING_POINTS) -> dict:
    """``hydrojax.hunting.hunting`` of a gain set on the task with the valve's play and dead zone
    on (the arm's widths ``nl.hysteresis``, ``nl.dead_zone``), whatever [plant] says: the cycles a
    real valve would hunt in. Returns {"valve": the widths [mA], "joints": per joint the cycle or
    None}."""
    import dataclasses

    import numpy as np

    from hydrojax import hunting, stability

    cfg = dataclasses.replace(run.rcfg, plant=dataclasses.replace(run.rcfg.plant, hysteresis=True, dead_zone=True))
    ops = stability.operating_points(run.model, run.ref.q_d, cfg, n_points)
    nl = run.model.nl
    return {"valve": {"play_mA": np.asarray(nl.hysteresis).tolist(), "dead_zone_mA": np.asarray(nl.dead_zone).tolist()},
            "points": n_points, "joints": hunting.hunting(run.model, gains, cfg, ops, run.model.body.joint_names)}


def loop_margin_report(run, gains, n_points: int) -> dict:
    """``hydrojax.margins.loop_margins`` of a gain set at the ``n_points`` operating points of the
    task (those of ``hydrojax.stability.analyse``), with the points' times [s] added (``t_s``, and
    the worst point's); {"error": why} when no margin can be read (a response that is not finite:
    a closed-loop pole on the unit circle)."""
    from hydrojax import margins, stability

    q_d = run.ref.q_d
    idx = stability.point_indices(q_d.shape[0] - 1, n_points)
    ops = stability.operating_points(run.model, q_d, run.rcfg, n_points)
    t0 = time.perf_counter()
    try:
        rep = margins.loop_margins(run.model, gains, run.rcfg, ops, joint_names=run.model.body.joint_names)
    except ValueError as err:
        return {"error": str(err)}
    rep["wall_s"] = time.perf_counter() - t0  # compile included
    rep["t_s"] = (idx * run.rcfg.L).tolist()
    rep["worst"]["t_s"] = float(idx[rep["worst"]["index"]] * run.rcfg.L)
    for m in rep["min_along_task"].values():
        for v in m.values():
            if v is not None:
                v["t_s"] = float(idx[v["index"]] * run.rcfg.L)
    return rep


def worst_loop(lm: dict) -> str:
    """The joint whose loop has the smallest loop-at-a-time disk margin at the worst point."""
    joints = lm["worst"]["joints"]
    return min(joints, key=lambda k: joints[k]["disk_margin"])


def margins_figure(run, gains, lm: dict, path):
    """The worst loop's Bode and Nyquist plots at the worst point and the margins along the task
    (``experiments.figures.loop_margins``)."""
    import jax
    import numpy as np

    from experiments import figures
    from hydrojax import margins, stability

    names = list(run.model.body.joint_names)
    ops = stability.operating_points(run.model, run.ref.q_d, run.rcfg, len(lm["t_s"]))
    w = lm["worst"]["index"]
    op = jax.tree.map(lambda x: x[w], ops)
    f = margins.frequency_grid(run.rcfg.L)
    Lj = margins.loop_response(run.model, gains, run.rcfg, op, f)
    j = worst_loop(lm)
    return figures.loop_margins(f, Lj[:, names.index(j)], lm["worst"]["joints"][j], lm["t_s"], lm["disk_margin"],
                                {k: np.asarray([np.nan if x is None else x for x in v["pm_deg"]], float)
                                 for k, v in lm["joints"].items()}, path, joint=j,
                                worst_t=lm["worst"]["t_s"])


def loop_margins_text(lm: dict) -> str:
    """Per joint the loop margins at the worst point (and the smallest along the task), then the
    MIMO disk margin, of ``loop_margin_report``'s result."""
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


def hunting_text(h: dict) -> str:
    """One line per hunting joint of ``valve_hunting``'s result (or that none hunts)."""
    play, dz = h["valve"]["play_mA"], h["valve"]["dead_zone_mA"]
    head = (f"valve hunting (play {min(play):.3g}-{max(play):.3g} mA, dead zone {min(dz):.3g}-{max(dz):.3g} mA, "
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
    if "loop_margins" in rep:
        lines.append(loop_margins_text(rep["loop_margins"]))
    if "hunting" in rep:
        lines.append(hunting_text(rep["hunting"]))
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
