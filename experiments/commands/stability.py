"""``hydrojax stability``: a stability certificate of a gain set on the task, before any long run.

Linearises the discrete closed loop (plant, valve, controller memory with its one-sample delay)
with ``jax.jacfwd`` at ``--points`` operating points along the task (``hydrojax.analysis.stability``) and
reports, per point, the spectral radius ρ of the one-period map; the worst point with its
dominant mode (frequency in Hz, damping, the joints that move most); the gain margin (largest
factor on m̄, and on all three knobs, that keeps every ρ < 1) and the delay margin (extra samples
of delay tolerated). Writes DIR/stability.json and DIR/stability.png (ρ along the path;
eigenvalues of the worst point in the unit disc).

Loop margins as an engineer reads them (``hydrojax.analysis.margins``, from the same one-period maps): per
joint, the loop broken at its valve current with the others closed, the gain margin [dB] at the
phase crossover, the phase margin [deg] at the gain crossover and its frequency [Hz], and the
loop-at-a-time disk margin; the MIMO symmetric disk margin at the valve inputs; at the point of
the smallest disk margin and along the task. In stability.json under "loop_margins"; the worst
loop's Bode and Nyquist plots in DIR/margins.png (not with --no-margins, nor when no margin can be read).

The certificate leaves the valve's play (hysteresis) and dead zone out. Their limit cycles are
predicted by harmonic balance (``hydrojax.analysis.hunting``) with the arm's own play and dead-zone widths
switched on: per joint the frequency and size of the cycle the loop would hunt in on a real valve
(``--hunting-points`` points; 0 skips it).

Exit codes: 0 stable (every ρ < 1), 3 not stable (the report is still written), 2 bad input.
"""

from __future__ import annotations

import argparse
import sys
import time

from experiments.runtime.figures import margins_figure
from experiments.runtime.report import HUNTING_POINTS, report_text


def main(argv=None) -> int:
    from experiments.runtime import errors, flags

    ap = argparse.ArgumentParser(prog="hydrojax stability", description=__doc__.splitlines()[0],
                                 epilog="exit codes: 0 stable, 3 not stable (report written), 2 bad input",
                                 parents=[flags.config(), flags.gains("analyse"), flags.out("out/stability")])
    ap.add_argument("--points", type=int, default=64, help="operating points along the task (default 64)")
    ap.add_argument("--no-margins", action="store_true", help="skip the gain, delay and loop margins")
    ap.add_argument("--hunting-points", type=int, default=HUNTING_POINTS,
                    help=f"operating points of the valve-hunting prediction (default {HUNTING_POINTS}; 0: skip it)")
    args = ap.parse_args(argv)
    errors.int_flag("--points", args.points, least=2, most=100_000)
    errors.int_flag("--hunting-points", args.hunting_points, least=0, most=100_000)

    from experiments.runtime.session import prepare

    with prepare("stability", args) as p:
        return _run(args, p)


def _run(args, p) -> int:
    from experiments.runtime import errors, figures, files, gains_io
    from hydrojax.analysis import stability
    from hydrojax.analysis.hunting import task_hunting
    from hydrojax.analysis.margins import task_margins

    _, out, run, gains = p
    t0 = time.perf_counter()
    with errors.user_errors():  # a task too short to linearise, or a non-finite linearisation
        rep = stability.analyse(run.model, gains, run.ref.q_d, run.rcfg, n_points=args.points,
                                margins=not args.no_margins, joint_names=run.model.body.joint_names)
    if not args.no_margins:  # {"error": why} when no margin can be read
        rep["loop_margins"] = task_margins(run.model, gains, run.rcfg, q_d=run.ref.q_d, n_points=args.points)
    if args.hunting_points:
        rep["hunting"] = task_hunting(run.model, gains, run.rcfg, q_d=run.ref.q_d, n_points=args.hunting_points)
    rep["wall_s"] = time.perf_counter() - t0
    rep["gains"] = gains_io.gains_to_json(gains, run.rcfg.L, run.model.body.joint_names, feedforward=run.rcfg.feedforward)
    print(report_text(rep))
    files.write_json(out / "stability.json", rep, with_provenance=True)
    w = rep["worst"]
    png = figures.stability(rep["t_s"], rep["rho"], rep["eigenvalues_worst"]["re"], rep["eigenvalues_worst"]["im"],
                            out / "stability.png", worst_t=w["t_s"],
                            title=f"max ρ = {rep['rho_max']:.5f} at t = {w['t_s']:.1f} s "
                                  f"({w['mode']['frequency_hz']:.1f} Hz, {', '.join(w['mode']['joints'])})")
    written = [str(out / "stability.json"), png]
    lm = rep.get("loop_margins")
    if lm and "error" not in lm:  # the worst loop's Bode and Nyquist plots (none when no margin could be read)
        written.append(margins_figure(run, gains, lm, out / "margins.png"))
    print(f"wrote {', '.join(written)} ({rep['wall_s']:.0f} s)")
    return 0 if rep["stable"] else 3


if __name__ == "__main__":  # the same error path as ``hydrojax stability``
    from experiments.commands.cli import run_command

    sys.exit(run_command("stability", sys.argv[1:]))
