"""``hydrojax identify``: estimate the uncertain plant parameters from logged runs.

    hydrojax identify --log F.csv [--log G.csv ...] [--config C.toml] [--out DIR]
                      [--params beta_e,Cd_w,...] [--window N] [--iterations N] [--max-windows N]
                      [--calibration K]

Replays each log's valve currents open loop through the plant of the config (its [arm] and
[plant] sections: the options must match the arm the logs come from, e.g. friction and dead zone
on to identify them), in windows of N periods started from the logged state (multiple
shooting), and fits log-factors on the nominal parameters by Levenberg-Marquardt (or optax
L-BFGS, ``--optimiser lbfgs``) on exact forward-mode derivatives (tuning/identify.py). Logs:
columns t, q_1..q_n, u_1..u_n [mA], optional P_L_1..P_L_n [Pa], uniform sampling (hydrojax/
runlog.py; ``hydrojax simulate --log`` writes one), sampled at the config's controller.L. A log no
run of the arm can give (currents beyond twice the valve's rating, positions outside the joints'
ranges, speeds beyond twice the no-load speed: a unit slip) is refused naming its line and
column. Progress (iteration, cost, seconds per iteration, estimated time) is printed as the fit
goes; a long log is fitted on ``--max-windows`` N evenly spaced windows (default 16, 0: all).

Writes DIR/identified.toml (the actuator table of the arm with the estimates, same format as
hydrojax/arms/hydraulic_arm.toml), DIR/config.toml (an [arm] and [plant] section that uses it,
payload included, and the config's [montecarlo] params when it set them: the prior of what the
log did not determine; ``hydrojax tune --config DIR/config.toml`` tunes over the posterior),
DIR/results.json (per parameter: nominal, estimate, 95 % interval robust to correlated
residuals, determined or not; the fit residuals before and after, σ estimated against the
sensor noise, the whiteness test, the sloppy pairs), DIR/posterior.json (the log-factors'
covariance: ``tuning.posterior``) and DIR/fit.png (logged against replayed joints, before and after the fit). A parameter the logs do
not determine (interval wider than a factor 2 either side, or no information) is flagged, not
claimed; its estimate stays near the nominal value.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path


def model_error_text(fit: dict, joint_names) -> str:
    """The fit's model-error report (``tuning.identify`` fit statistics) as text: per channel the
    estimated residual σ against the sensor's noise, the whiteness test, the covariance used for
    the intervals, and the sloppy pairs with the combination the data determine."""
    lines = ["residual sigma per joint, estimated / sensor noise (1: the fit reaches the noise; above: model error):"]
    lines.append("  positions: " + ", ".join(f"{j} {r:.3g}" for j, r in zip(joint_names, fit["model_error_ratio_q"])))
    if fit.get("model_error_ratio_P"):
        lines.append("  pressures: " + ", ".join(f"{j} {r:.3g}" for j, r in zip(joint_names, fit["model_error_ratio_P"])))
    bad = {k: v for k, v in fit["whiteness"].items() if not v["white"]}
    lines.append(f"whiteness (Ljung-Box, {next(iter(fit['whiteness'].values()))['ljung_box_lags']} lags, 5 %): "
                 + ("every channel white" if not bad else f"{len(bad)} of {len(fit['whiteness'])} channels NOT white: "
                    + ", ".join(f"{k} (lag-1 {v['lag1_autocorrelation']:.2f}, correlation time "
                                f"{v['correlation_time_samples']:.3g} samples)" for k, v in bad.items())))
    lines.append(f"intervals: {fit['covariance']}")
    if not fit.get("converged", True):
        lines.append(f"NOT CONVERGED: the last fit stopped at the iteration cap ({fit['iterations'][-1]}); the intervals "
                     "assume a converged fit: raise --iterations")
    pairs = sorted(fit["sloppy_pairs"], key=lambda q: -abs(q["corr"]))
    if len(pairs) > 8:
        lines.append(f"{len(pairs)} sloppy pairs (|correlation| > 0.9), the 8 strongest (all in results.json):")
    for q in pairs[:8]:
        lines.append(f"sloppy pair {q['pair'][0]} / {q['pair'][1]} (correlation {q['corr']:+.3f}): the data determine "
                     f"{q['determined']} = {q['value']:.4g} (x{q['factor_on_nominal']:.4g} on nominal, 95 % within a "
                     f"factor {q['ci95_factor']:.4g}); the other direction "
                     + (f"within a factor {q['undetermined_direction_ci95_factor']:.3g}"
                        if q["undetermined_direction_ci95_factor"] < 1e3 else "undetermined"))
    return "\n".join(lines)


def identified_config(cfg: dict, out, payload: float) -> dict:
    """DIR/config.toml's tables: the identified arm (DIR/identified.toml, the payload estimated),
    the [plant] replayed and, when the config set one, its [montecarlo] params: the prior that
    ``hydrojax tune`` draws the parameters the log did not determine from (``tuning.posterior``)."""
    tables = {"arm": {"urdf": cfg["arm"]["urdf"], "params": str((out / "identified.toml").resolve()), "payload": payload},
              "plant": cfg["plant"]}
    if cfg["montecarlo"]["params"]:
        tables["montecarlo"] = {"params": cfg["montecarlo"]["params"]}
    return tables


def main(argv=None) -> int:
    from experiments.runtime import errors, flags

    ap = argparse.ArgumentParser(prog="hydrojax identify", description=__doc__.splitlines()[0],
                                 epilog=errors.exit_help(None),
                                 parents=[flags.config("TOML config: the arm ([arm]) and plant options ([plant]) to identify"), flags.out("out/identify"), flags.no_figures()])
    ap.add_argument("--log", action="append", required=True, metavar="F.csv", help="a logged run (repeat for more)")
    ap.add_argument("--params", default=None,
                    help="comma-separated parameters (default: beta_e,C_tm,Cd_w,F_c,B_m,dead_zone,hysteresis,threshold,"
                         "payload, those the plant options model; "
                         "also any Model leaf such as hyd.tau_v, nl.hysteresis)")
    ap.add_argument("--window", type=int, default=None, help="periods per shooting window (default 500)")
    ap.add_argument("--iterations", type=int, default=None, help="optimiser iterations per fit (default 30)")
    ap.add_argument("--max-windows", type=int, default=None, metavar="N",
                    help="fit at most N windows, evenly spaced over the logs (default 16: a long log in minutes, "
                         "with wider intervals; 0: all windows)")
    ap.add_argument("--optimiser", choices=("lm", "lbfgs"), default="lm")
    ap.add_argument("--profile", action="store_true",
                    help="also profile-likelihood intervals for the non-smooth parameters (dead zone, threshold, "
                         "hysteresis, F_c; the interval reported: the union with the Wald one); minutes more")
    ap.add_argument("--calibration", type=float, default=None, metavar="K",
                    help="the intervals' half-widths are K times the robust ones (default: the calibration measured "
                         "on synthetic hidden plants, tuning/identify.py CALIBRATION; 1: uncalibrated)")
    args = ap.parse_args(argv)

    from experiments.runtime.session import prepare

    with prepare("identify", args, build_run=False) as p:  # the logs are the runs: no task to build
        cfg, out = p.cfg, p.out
        return _run(args, cfg, out)


def _run(args, cfg, out: Path) -> int:
    import dataclasses

    from experiments.runtime import build, config, errors, files
    from experiments.runtime.toml_writer import identified_tables, write_toml
    from hydrojax.arm import DEFAULT_PARAMS, load_params
    from hydrojax.io.runlog import check_plausible, read_log
    from hydrojax.types import PlantOptions
    from tuning import identify as idf

    icfg = idf.IdentConfig()
    for flag, key, least in (("--window", "window", 2), ("--iterations", "iterations", 0), ("--max-windows", "max_windows", 0)):
        value = getattr(args, key)
        if value is not None:
            icfg = dataclasses.replace(icfg, **{key: errors.int_flag(flag, value, least=least, most=10**7)})
    icfg = dataclasses.replace(icfg, optimiser=args.optimiser, profile=args.profile)
    if args.calibration is not None:
        icfg = dataclasses.replace(icfg, calibration=errors.number_flag("--calibration", args.calibration, least=1.0))
    names = tuple(x.strip() for x in args.params.split(",") if x.strip()) if args.params else idf.DEFAULT_NAMES
    twice = sorted({x for x in names if names.count(x) > 1})
    if twice:
        raise errors.UserError(f"--params: {', '.join(twice)} given twice (each parameter is fitted once)")
    if not names:
        raise errors.UserError(f"--params: no parameter named in {args.params!r}")
    seen = {}
    for p in args.log:  # the same run twice would count its evidence twice
        key = Path(p).resolve()
        if key in seen:
            raise errors.UserError(f"--log: {p} given twice (as {seen[key]} before)")
        seen[key] = p
    with errors.user_errors():
        model = build.make_model(cfg)
        config.check_replay(cfg)  # [plant] options the replay cannot honour
        opts = PlantOptions(**cfg["plant"])
        logs = []
        for p in args.log:
            logs.append(read_log(p, n=model.n))
            check_plausible(logs[-1], model, cfg["controller"]["L"])  # currents, positions, speeds, period
        for name in names:
            idf.unknowns(model, (name,), opts)  # unknown names fail here, before any compilation
    L = logs[0].L
    rows = sum(lg.q.shape[0] for lg in logs)
    print(f"logs: {len(logs)} ({rows} rows, {rows * L:.1f} s at {L * 1e3:g} ms; pressures "
          f"{'logged' if all(lg.P_L is not None for lg in logs) else 'not logged: from the inverse dynamics'}); "
          f"plant {opts}", flush=True)
    t0 = time.perf_counter()
    windows = sum((lg.q.shape[0] - 1) // icfg.window for lg in logs)
    if icfg.max_windows and windows > icfg.max_windows:
        print(f"fitting {icfg.max_windows} of the {windows} windows (--max-windows), evenly spaced; --max-windows 0 "
              f"fits all of them (each iteration{' and profile point' if icfg.profile else ''} then costs "
              f"{windows / icfg.max_windows:.1f} times "
              "as long, the intervals narrower)", flush=True)
    with errors.user_errors():  # a log too short for a window, a numerical failure: one line naming what failed
        res = idf.identify(model, opts, logs, names=names, cfg=icfg, progress=lambda line: print("  " + line, flush=True))
    fit_s = time.perf_counter() - t0

    w = max(len(r["name"]) for r in res.table)
    print(f"\n{'parameter':<{w}} | {'nominal':>11} | {'estimate':>11} | {'95 % interval':>25} | {'kind':<12} | determined")
    for r in res.table:
        lo, hi = r["ci95"]
        ci = (f"[{lo:.4g}, {hi:.4g}]" if math.isfinite(hi) else f"[{lo:.4g}, open]" if lo > 0 else "(no information)")
        kind = r.get("interval", "wald") if math.isfinite(r["std_log"]) else "-"
        print(f"{r['name']:<{w}} | {r['nominal']:11.4g} | {r['estimate']:11.4g} | {ci:>25} | {kind:<12} | "
              f"{'yes' if r['determined'] else 'NO'}")
    if f_prof := res.fit.get("profiled"):
        print(f"kind 'profile+wald': the union of the profile-likelihood and the Wald interval (each in results.json, "
              f"ci95_profile and ci95_wald): "
              f"{len(f_prof)} parameters, {res.fit['profile_seconds']:.0f} s")
    for label, why in res.skipped.items():
        print(f"{label:<{w}} | not identified: {why}")
    f = res.fit
    print(f"\nfit: {f['windows']} windows of {f['periods_per_window']} periods, {f['unknowns']} parameters + "
          f"{f['start_corrections']} window-start corrections, {f['iterations']} iterations, {fit_s:.1f} s")
    print("RMS replay error per joint before -> after [mrad or mm]: " + ", ".join(
        f"{a * 1e3:.3g} -> {b * 1e3:.3g}" for a, b in zip(f["rms_q_before"], f["rms_q_after"])))
    print(model_error_text(f, model.body.joint_names))
    print(f"intervals: {f['calibration']:g} times the robust ones (--calibration; 1: uncalibrated)")

    params_path = cfg["arm"]["params"] or DEFAULT_PARAMS
    params = load_params(params_path)
    payload = next((r["estimate"] for r in res.table if r["parameter"] == "payload"), cfg["arm"]["payload"])
    tables = identified_tables(params, res, payload)
    written = [write_toml(out / "identified.toml", tables,
                          f"# hydrojax identify: {params_path} with the estimates from {', '.join(args.log)}\n"
                          "# (results.json: intervals; parameters marked undetermined there keep near-nominal values)")]
    written.append(write_toml(out / "config.toml", identified_config(cfg, out, payload),
                              "# hydrojax identify: the identified arm; merge into a run's config or use as --config"))
    results = {
        "parameters": res.table,
        "not_identified": res.skipped,
        "fit": {**f, "seconds": fit_s},
        "logs": args.log,
        "plant": vars(opts),
        "config": cfg,
    }
    files.write_json(out / "results.json", results, with_provenance=True)
    written.append(str(out / "results.json"))
    from tuning import posterior

    files.write_json(out / posterior.FILE, posterior.to_json(res), with_provenance=True)
    written.append(str(out / posterior.FILE))
    if not args.no_figures:
        from experiments.runtime import figures

        has_P = f["pressures_logged"]
        before = idf.simulated(model, opts, None, logs_windows=res.windows, L=L, has_P=has_P)
        after = idf.simulated(model, opts, res, logs_windows=res.windows, L=L, has_P=has_P)
        written.append(figures.identification(res.windows.t, res.windows.q, before, after=after, path=out / "fit.png",
                                              joint_names=model.body.joint_names))
    print("wrote " + ", ".join(written))
    return 0


if __name__ == "__main__":  # the same error path as ``hydrojax identify``
    from experiments.commands.cli import run_command

    sys.exit(run_command("identify", sys.argv[1:]))
