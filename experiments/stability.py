"""``hydrojax stability``: a stability certificate of a gain set on the task, before any long run.

Linearises the discrete closed loop (plant, valve, controller memory with its one-sample delay)
with ``jax.jacfwd`` at ``--points`` operating points along the task (``hydrojax.stability``) and
reports, per point, the spectral radius ρ of the one-period map; the worst point with its
dominant mode (frequency in Hz, damping, the joints that move most); the gain margin (largest
factor on m̄, and on all three knobs, that keeps every ρ < 1) and the delay margin (extra samples
of delay tolerated). Writes DIR/stability.json and DIR/stability.png (ρ along the path;
eigenvalues of the worst point in the unit disc).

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
    ap.add_argument("--no-margins", action="store_true", help="skip the gain and delay margins")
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
    print(f"wrote {out / 'stability.json'}, {png} ({rep['wall_s']:.0f} s)")
    return 0 if rep["stable"] else 3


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


if __name__ == "__main__":
    sys.exit(main())
