"""``hydrojax simulate``: the paper's task (section 5) with the built-in arm and default gains.

Runs the circle (radius 300 mm, 5 deg/s, 250 kg, 210 bar by default; all set by ``--config``),
prints the Table-1 form beside the paper's numbers, writes DIR/results.json, DIR/gains.json and
PNG figures (paper Fig. 2 in 3-D and in plane, error per axis against time, valve currents and
load pressures).
"""

from __future__ import annotations

import argparse
import sys


def main(argv=None) -> int:
    from experiments.runtime import errors, flags

    ap = argparse.ArgumentParser(prog="hydrojax simulate", description=__doc__.splitlines()[0],
                                 epilog=errors.exit_help("the rollout diverged"),
                                 parents=[flags.config(), flags.gains("use"), flags.out("out/simulate"), flags.float32(),
                                          flags.no_figures(), flags.horizon("simulate")])
    ap.add_argument("--log", metavar="F.csv", help="also write the run as a log (t, q_j, u_j [mA], P_L_j; "
                    "the format hydrojax identify reads)")
    args = ap.parse_args(argv)
    from experiments.runtime.session import prepare

    with prepare("simulate", args, float64=not args.float32, out_files={"--log": args.log}) as p:
        return _run(args, p)


def _run(args, p) -> int:
    import numpy as np

    from experiments.runtime import errors, figures, files, gains_io, report
    from hydrojax.analysis import metrics

    cfg, out, run, gains = p
    K = run.ref.q_d.shape[0] - 1
    print(f"task: {run.task.describe()}, "
          f"{K} control periods of {run.rcfg.L * 1e3:g} ms, payload {cfg['arm']['payload']:g} kg, "
          f"P_s {float(run.model.hyd.P_s) / 1e5:g} bar, controller {run.rcfg.controller} (feed-forward {run.rcfg.feedforward}), plant {run.rcfg.plant}")
    print(f"setup (arm, IK of the reference): {run.setup_s:.1f} s", flush=True)

    ev = metrics.evaluate(run.model, gains, run.ref, run.rcfg, ramp_s=run.task.ramp)
    res, traj, t_compile, t_run = ev.table, ev.traj, ev.compile_s, ev.run_s
    steps = K * run.rcfg.plant.substeps
    print(f"rollout: compile {t_compile:.2f} s, run {t_run:.2f} s ({steps / t_run:,.0f} plant-steps/s, "
          f"real-time factor {run.task.duration / t_run:.1f})")
    if res["diverged"]:
        print(f"DIVERGED at t = {res['diverged_at_s']:.3f} s (the {res['diverged_by']} guard): the gains "
              "destabilise this plant; no errors reported")
    else:
        print(report.table1({"hydrojax": res["errors_mm"]}))
        print(report.phases_table({"hydrojax": res}))
    print(report.behaviour_text(res["behaviour"]))
    print(f"saturated periods: {res['saturated_periods']} of {K}")
    gj = gains_io.gains_to_json(gains, run.rcfg.L, run.model.body.joint_names, feedforward=run.rcfg.feedforward)
    print(report.gains_table(gj))

    results = {
        **res,
        "paper_table1_mm": report.PAPER_TABLE1,
        "task": {**run.task.summary(), "payload_kg": cfg["arm"]["payload"],
                 "P_s_bar": float(run.model.hyd.P_s) / 1e5},
        "controller": run.rcfg.controller, "L_s": run.rcfg.L, "plant": vars(run.rcfg.plant),
        "gains": gj,
        "timing_s": {"setup": run.setup_s, "compile": t_compile, "run": t_run},
        "plant_steps_per_s": steps / t_run,
        "dtype": "float32" if args.float32 else "float64",
        "config": cfg,
    }
    files.write_json(out / "results.json", results, with_provenance=True)
    gains_io.save_gains(out / "gains.json", gains, run.rcfg.L, joint_names=run.model.body.joint_names, feedforward=run.rcfg.feedforward)
    written = [str(out / "results.json"), str(out / "gains.json")]
    if args.log:
        from hydrojax import plant
        from hydrojax.io import runlog

        P_L0 = plant.rest_state(run.model, run.ref.q_d[0], run.rcfg.plant)[0].P_L
        written.append(runlog.write_log(args.log, *runlog.log_from_rollout(run.ref.t, run.ref.q_d[0], P_L0, traj=traj)))
    if not args.no_figures and not res["diverged"]:
        p = np.asarray(run.ref.p_d[1:]) + ev.errors_mm * 1e-3
        t = np.asarray(run.ref.t[1:])
        written += [
            figures.circle(run.ref.p_d[1:], {"simulated": p}, out / "circle.png", plane=run.task.plane,
                           centre=run.task.centre, exaggerate=50.0),
            figures.errors(t, {"hydrojax": ev.errors_mm}, out / "errors.png"),
            figures.actuators(t, traj.u, traj.P_L, path=out / "actuators.png", u_max=run.model.hyd.u_max),
        ]
    print("wrote " + ", ".join(written))
    return errors.EXIT_DIVERGED if res["behaviour"]["verdict"] == "diverged" else 0


if __name__ == "__main__":  # the same error path as ``hydrojax simulate``
    from experiments.commands.cli import run_command

    sys.exit(run_command("simulate", sys.argv[1:]))
