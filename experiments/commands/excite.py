"""``hydrojax excite``: design an identification experiment and say what it will determine.

    hydrojax excite [--config C.toml] [--out DIR] [--duration S] [--f-min HZ] [--f-max HZ]
                    [--range-fraction F] [--speed-fraction F] [--params a,b,...]

Per-joint multi-sines (tuning/excite.py: each joint its own harmonics, Schroeder phases, faded
in and out over 1 s) around the task's pose (the config's task.q_nominal, or the arm's), each
joint's amplitude the largest within --range-fraction of its room to the nearer joint limit and
--speed-fraction of its no-load speed. The experiment is simulated on the config's nominal arm
under its gains, with the plant's nonlinearities of [montecarlo.plant] on (dead zone,
hysteresis, friction: what a real arm has); where a valve current saturates, the amplitudes are
scaled down by 0.7 and it is simulated again.

Writes, before anything runs on an arm:

- DIR/excitation.csv: the joint references at the control period (t, q_1..q_n; to run on a real
  arm, logging t, q, valve currents and load pressures at the same period);
- DIR/excitation.toml: a complete config (this one's, with [task] joints = "excitation.csv" and
  the nonlinear [plant]): ``hydrojax simulate --config DIR/excitation.toml --log F.csv`` runs the
  experiment on the model, ``hydrojax identify --config DIR/excitation.toml --log F.csv`` fits it;
- DIR/expected.json and the printed table: per parameter the 95 % interval the experiment's
  information gives at the sensor noise (encoder noise of the arm, --pressure-noise on the
  pressures) with identify's windows: the best it can do (model error widens identify's
  reported intervals), and whether that counts as determined.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path


def main(argv=None) -> int:
    from experiments.runtime import errors, flags

    ap = argparse.ArgumentParser(prog="hydrojax excite", description=__doc__.splitlines()[0],
                                 epilog=errors.exit_help(None),
                                 parents=[flags.config("TOML config: the arm, gains and pose (task.q_nominal) to excite"), flags.out("out/excite")])
    ap.add_argument("--duration", type=float, default=8.0, help="[s] length of the experiment (default 8)")
    ap.add_argument("--f-min", type=float, default=0.2, help="[Hz] lowest excitation frequency (default 0.2)")
    ap.add_argument("--f-max", type=float, default=2.0, help="[Hz] highest excitation frequency (default 2)")
    ap.add_argument("--range-fraction", type=float, default=0.3,
                    help="peak excursion as a fraction of the room to the nearer joint limit (default 0.3)")
    ap.add_argument("--speed-fraction", type=float, default=0.2,
                    help="peak speed as a fraction of the joint's no-load speed (default 0.2)")
    ap.add_argument("--params", default=None, help="parameters to report (default: identify's)")
    ap.add_argument("--window", type=int, default=500, help="identification window [periods] (default 500)")
    ap.add_argument("--pressure-noise", type=float, default=5e4, help="[Pa] pressure sensor noise (default 0.5 bar)")
    args = ap.parse_args(argv)
    errors.number_flag("--duration", args.duration, above=0.0)
    errors.number_flag("--f-min", args.f_min, above=0.0)
    errors.number_flag("--f-max", args.f_max, above=args.f_min)
    errors.number_flag("--range-fraction", args.range_fraction, above=0.0, most=1.0)
    errors.number_flag("--speed-fraction", args.speed_fraction, above=0.0, most=0.8)
    errors.number_flag("--pressure-noise", args.pressure_noise, above=0.0)
    errors.int_flag("--window", args.window, least=2)
    from experiments.runtime.session import prepare

    with prepare("excite", args, build_run=False) as p:  # the experiment is its own task: no run of the config's
        cfg, out = p.cfg, p.out
        return _run(args, cfg, out)


def _run(args, cfg, out: Path) -> int:
    import copy
    import dataclasses

    import numpy as np

    from experiments.runtime import build, errors, files
    from hydrojax.analysis.operating import with_model_basis
    from experiments.runtime.toml_writer import write_toml
    from hydrojax import plant
    from hydrojax.io import runlog
    from hydrojax.joint_path import make_joint_reference, read_joint_csv, write_joint_csv
    from hydrojax.rollout import rollout_jit
    from tuning import excite
    from tuning import identify as idf

    with errors.user_errors():
        model, gains, _, q_c, rcfg = build.parts(cfg)
        rcfg = build.study_rcfg(rcfg, cfg)
        names = tuple(x.strip() for x in args.params.split(",") if x.strip()) if args.params else idf.DEFAULT_NAMES
        for name in names:
            idf.unknowns(model, (name,), rcfg.plant)
    L = rcfg.L
    K = int(round(args.duration / L))
    with errors.user_errors():
        t, _, amp, x, freqs = excite.design(model, q_c, L, duration=args.duration, f_min=args.f_min, f_max=args.f_max, range_fraction=args.range_fraction,
                                     speed_fraction=args.speed_fraction)
    q_c = np.asarray(q_c, float)
    jn = model.body.joint_names
    csv_path = out / "excitation.csv"
    for attempt in range(5):
        q_d = q_c + amp * x
        write_joint_csv(csv_path, t, q_d)
        with errors.user_errors():
            ref = with_model_basis(model, make_joint_reference(model, read_joint_csv(csv_path, model.n), L), rcfg)
        traj = rollout_jit(model, gains, ref.q_d, rcfg, ff=ref.ff)
        sat = int(np.asarray(traj.saturated).any(axis=1).sum())
        if bool(traj.diverged):
            raise errors.UserError("the excitation diverges on the nominal arm under the config's gains: give "
                                   "stabilising gains ([controller] or hydrojax tune) first")
        print(f"design {attempt + 1}: amplitudes " + ", ".join(f"{j} {a:.3g}" for j, a in zip(jn, amp))
              + f" (rad or m); saturated periods {sat} of {K}", flush=True)
        if sat == 0:
            break
        amp = 0.7 * amp
    else:
        raise errors.UserError("the valve still saturates after scaling the excitation down 4 times: lower "
                               "--speed-fraction or --range-fraction")
    P0 = plant.rest_state(model, ref.q_d[0], rcfg.plant)[0].P_L
    lt, lq, lu, lP = runlog.log_from_rollout(ref.t, ref.q_d[0], P0, traj=traj)
    log = runlog.RunLog(lt, lq, lu, lP, "simulated excitation")
    icfg = idf.IdentConfig(window=args.window, sigma_P=args.pressure_noise)
    with errors.user_errors():
        exp = idf.expected_intervals(model, rcfg.plant, [log], names=names, cfg=icfg)

    ecfg = copy.deepcopy(cfg)
    ecfg["task"].update({"joints": "excitation.csv", "path": "", "segments": [], "start": []})
    ecfg["plant"] = dataclasses.asdict(rcfg.plant) if dataclasses.is_dataclass(rcfg.plant) else vars(rcfg.plant)
    written = [str(csv_path), write_toml(out / "excitation.toml", ecfg,
                                         f"# hydrojax excite: per-joint multi-sines of {args.duration:g} s around "
                                         f"task.q_nominal {np.round(q_c, 4).tolist()}\n# run it: hydrojax simulate "
                                         "--config excitation.toml --log run.csv; fit it: hydrojax identify --config "
                                         "excitation.toml --log run.csv")]
    rows = []
    for u, s, ci, det in zip(exp["unknowns"], exp["std_log"], exp["ci95"], exp["determined"]):
        rows.append({"name": u.label, "nominal": u.nominal, "ci95": ci, "std_log": float(s), "determined": det})
    w = max(len(r["name"]) for r in rows)
    print(f"\nexpected 95 % intervals at the sensor noise ({exp['windows']} windows of {args.window} periods; model "
          "error widens identify's):")
    print(f"{'parameter':<{w}} | {'nominal':>11} | {'95 % interval':>25} | {'+/- %':>8} | determined")
    for r in rows:
        lo, hi = r["ci95"]
        ci = f"[{lo:.4g}, {hi:.4g}]" if math.isfinite(hi) else "(no information)"
        pm = f"{(math.exp(1.96 * r['std_log']) - 1) * 100:8.3g}" if math.isfinite(r["std_log"]) else f"{'inf':>8}"
        print(f"{r['name']:<{w}} | {r['nominal']:11.4g} | {ci:>25} | {pm} | {'yes' if r['determined'] else 'NO'}")
    for label, why in exp["skipped"].items():
        print(f"{label:<{w}} | not identifiable: {why}")
    print(f"{sum(r['determined'] for r in rows)} of {len(rows)} parameters expected to be determined")
    files.write_json(out / "expected.json", {
        "duration_s": args.duration, "L_s": L, "pose": q_c.tolist(), "amplitudes": amp.tolist(),
        "frequencies_Hz": {j: f.tolist() for j, f in zip(jn, freqs)}, "saturated_periods": sat,
        "window": args.window, "windows": exp["windows"], "pressure_noise_Pa": args.pressure_noise,
        "expected": rows, "not_identifiable": exp["skipped"], "plant": ecfg["plant"]}, with_provenance=True)
    written.append(str(out / "expected.json"))
    print("wrote " + ", ".join(written))
    return 0


if __name__ == "__main__":  # the same error path as ``hydrojax excite``
    from experiments.commands.cli import run_command

    sys.exit(run_command("excite", sys.argv[1:]))
