"""TDC with a measured acceleration against eq. 7 under encoder noise, on the circle (Table-1 form).

Eq. 7 of the source paper uses no acceleration measurement: the raw second difference of the
error stands in for q̈_d − q̈. The classical alternative differentiates the measured positions
and low-pass filters the result (controller kind ``tdc_accel``, hydrojax/controllers/tdc_accel.py).
This study runs the config's task and plant (by default the paper's circle on the nominal plant,
with the default gains) with ``tdc`` and with ``tdc_accel`` at a few filter cut-offs, each with
noise-free and with noisy encoders (the arm's own ``encoder_noise`` std per joint, the same
noise realisation for every controller), and prints:

  - the Table-1 errors (RMS and max |error| of the tool, X/Y/Z in mm) over the whole circle and
    over its steady part (after the start-up ramp), beside the paper's numbers;
  - the chatter: RMS over the periods of the current increment u(k) − u(k−1) per joint [mA]
    (a diverged run: over the periods before it diverged).

A run that diverges reports NaN errors and the time it diverged.

    python -m experiments.studies.accel_tdc [--config F] [--gains G] [--m-bar-scale S] [--out D]
                                    [--cutoffs 10,30,100] [--seed S] [--horizon SECONDS]

Writes D/results.json (default out/accel_tdc).
"""

from __future__ import annotations

import argparse
import sys
import time

from experiments.runtime import errors, files


def _cutoffs(text: str) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--cutoffs: expected comma-separated numbers in Hz, got {text!r}") from None
    if not vals or not all(0 < v < float("inf") for v in vals):
        raise argparse.ArgumentTypeError(f"--cutoffs: every cut-off must be a finite number > 0 Hz, got {text!r}")
    return vals


def chatter_ma(u):
    """(n,) [mA] RMS over the periods of the current increment u(k) − u(k−1); u: (K, n) [mA]."""
    import numpy as np

    du = np.diff(np.asarray(u), axis=0)
    return np.sqrt(np.mean(du**2, axis=0))


def oscillation(e, L: float, start: int, *, end: int, names, window_s: float = 1.0) -> dict | None:
    """Where the joint errors oscillate most: e (K, n) [rad or m] per period, over the periods
    start..end (the steady part, before any divergence). The RMS of the error increment
    e(k) − e(k−1) (a high-pass the slow tracking error barely passes) in consecutive windows of
    ``window_s`` s; returns the joint and window with the largest one: its time [s] (window
    start), that RMS [rad or m per period], its ratio to the median window of the same joint
    and the frequency [Hz] of the largest spectral peak of that joint's error in that window.
    None when the span is shorter than two windows."""
    import numpy as np

    w = int(round(window_s / L))
    nw = (end - start) // w
    if nw < 2:
        return None
    d = np.diff(np.asarray(e)[start : start + nw * w + 1], axis=0).reshape(nw, w, -1)
    rms = np.sqrt(np.mean(d**2, axis=1))  # (nw, n)
    iw, j = np.unravel_index(int(np.argmax(rms)), rms.shape)
    a = start + iw * w
    x = np.asarray(e)[a : a + w, j]
    x = (x - np.polyval(np.polyfit(np.arange(w), x, 2), np.arange(w))) * np.hanning(w)
    spec = np.abs(np.fft.rfft(x))
    k = int(np.argmax(spec[1:])) + 1
    return {"joint": names[j], "t_s": float(a * L), "freq_hz": float(np.fft.rfftfreq(w, L)[k]),
            "increment_rms": float(rms[iw, j]), "over_median": float(rms[iw, j] / np.median(rms[:, j]))}


def errors_mm(e) -> dict:
    """Table-1 errors of tool errors e (K, 3) [mm]: {"rms": {x,y,z}, "max": {x,y,z}}."""
    import numpy as np

    rms, mx = np.sqrt(np.mean(e**2, axis=0)), np.max(np.abs(e), axis=0)
    return {"rms": dict(zip("xyz", map(float, rms))), "max": dict(zip("xyz", map(float, mx)))}


def main(argv=None) -> int:
    from experiments.runtime import flags

    ap = argparse.ArgumentParser(prog="python -m experiments.studies.accel_tdc", description=__doc__.splitlines()[0],
                                 parents=[flags.config(), flags.gains("use"), flags.out("out/accel_tdc"),
                                          flags.horizon("simulate"), flags.seed(0, "the encoder noise")])
    ap.add_argument("--m-bar-scale", type=float, default=1.0,
                    help="factor on m_bar of every joint, for both laws (default 1)")
    ap.add_argument("--cutoffs", type=_cutoffs, default=[10.0, 30.0, 100.0],
                    help="acceleration filter cut-offs [Hz], comma-separated (default 10,30,100)")
    args = ap.parse_args(argv)
    from experiments.runtime.session import prepare, study_prog

    errors.number_flag("--m-bar-scale", args.m_bar_scale, above=0.0)
    errors.int_flag("--seed", args.seed)
    with prepare(study_prog("accel_tdc"), args, cut=False) as p:
        return _run(args, p)


def _run(args, p) -> int:
    import dataclasses

    import jax

    import jax.numpy as jnp
    import numpy as np

    from experiments.runtime import gains_io, report
    from hydrojax.analysis import metrics
    from hydrojax.rollout import rollout_jit
    from hydrojax.sensors import noise as plant_noise

    cfg, out, run, gains = p
    gains = gains._replace(m_bar=gains.m_bar * args.m_bar_scale)
    with errors.user_errors("--cutoffs"):
        variants = {"tdc (eq. 7)": dataclasses.replace(run.rcfg, controller="tdc")}
        for f_c in args.cutoffs:
            variants[f"accel {f_c:g} Hz"] = dataclasses.replace(run.rcfg, controller="tdc_accel", accel_filter_hz=f_c)

    ref = run.ref
    K = ref.q_d.shape[0] - 1
    if args.horizon:
        K = min(K, max(1, int(round(args.horizon / run.rcfg.L))))
        ref = ref._replace(t=ref.t[: K + 1], p_d=ref.p_d[: K + 1], q_d=ref.q_d[: K + 1])
    t = np.asarray(ref.t[1:])
    steady = t > run.task.ramp
    sigma = run.model.nl.encoder_noise
    noises = {"noise-free": jnp.zeros((K, run.model.n)), "noisy": plant_noise(jax.random.PRNGKey(args.seed), K, sigma)}
    print(f"task: {K} periods of {run.rcfg.L * 1e3:g} ms ({K * run.rcfg.L:.1f} s, ramp {run.task.ramp:g} s), "
          f"plant {run.rcfg.plant}; encoder noise std {np.asarray(sigma).tolist()} rad (m)", flush=True)

    results, tables = {}, {"noise-free": {}, "noisy": {}}
    for name, rcfg in variants.items():
        t0 = time.perf_counter()
        compiled = rollout_jit.lower(run.model, gains, ref.q_d, rcfg, noises["noisy"]).compile()
        t_compile = time.perf_counter() - t0
        for nname, noise in noises.items():
            t0 = time.perf_counter()
            traj = compiled(run.model, gains, ref.q_d, noise)
            traj.q.block_until_ready()
            t_run = time.perf_counter() - t0
            res = metrics.table1(run.model, traj, ref)
            e = np.asarray(metrics.tool_errors(run.model, traj, ref)) * 1e3
            if res["diverged"]:
                e = np.full_like(e, np.nan)
            entry = {
                "controller": rcfg.controller,
                "accel_filter_hz": rcfg.accel_filter_hz if rcfg.controller == "tdc_accel" else None,
                "noise": nname,
                "errors_mm": res["errors_mm"],
                "errors_mm_steady": errors_mm(e[steady]) if steady.any() else None,
                "chatter_mA": [float(x) for x in chatter_ma(np.asarray(traj.u)[: int(traj.diverged_at)])],
                "oscillation": oscillation(np.asarray(traj.q - ref.q_d[1:]), run.rcfg.L, int(np.argmax(steady)),
                                           end=int(traj.diverged_at) - 1, names=run.model.body.joint_names),
                "saturated_periods": res["saturated_periods"],
                "diverged": res["diverged"],
                "diverged_at_s": res["diverged_at_s"],
                "timing_s": {"compile": t_compile, "run": t_run},
            }
            results[f"{name}, {nname}"] = entry
            tables[nname][name] = entry
            state = f"DIVERGED at {res['diverged_at_s']:.3f} s" if res["diverged"] else "ok"
            print(f"{name:>14}, {nname:>10}: {state}; compile {t_compile:.1f} s, run {t_run:.2f} s", flush=True)

    for nname, cols in tables.items():
        print(f"\n{nname} encoders, whole task:")
        print(report.table1({k: c["errors_mm"] for k, c in cols.items()}))
        if steady.any():
            print(f"{nname} encoders, steady part (t > {run.task.ramp:g} s):")
            print(report.table1({k: c["errors_mm_steady"] for k, c in cols.items()}))
    print("\noscillation: the joint and 1 s window (steady part, before any divergence) with the largest RMS "
          "error increment e(k) - e(k-1), its ratio to that joint's median window, and its frequency")
    for k, r in results.items():
        o = r["oscillation"]
        print(f"{k:<{max(len(k) for k in results)}} | " + ("span too short" if o is None else
              f"{o['joint']} at t = {o['t_s']:.0f} s: {o['increment_rms']:.2g} per period, "
              f"x {o['over_median']:.3g} the median, {o['freq_hz']:.1f} Hz"))
    print("\nchatter: RMS current increment u(k) − u(k−1) [mA] (a diverged run: before it diverged)")
    width, names = max(len(k) for k in results), run.model.body.joint_names
    cw = [max(8, len(j)) for j in names]
    print(f"{'':<{width}} | " + " | ".join(f"{j:>{w}}" for j, w in zip(names, cw)))
    for k, r in results.items():
        div = f"  diverged at {r['diverged_at_s']:.2f} s" if r["diverged"] else ""
        print(f"{k:<{width}} | " + " | ".join(f"{x:>{w}.4f}" for x, w in zip(r["chatter_mA"], cw)) + div)

    files.write_json(out / "results.json", {
        "runs": results,
        "paper_table1_mm": report.PAPER_TABLE1,
        "periods": K, "L_s": run.rcfg.L, "m_bar_scale": args.m_bar_scale, "ramp_s": run.task.ramp, "seed": args.seed,
        "encoder_noise": np.asarray(sigma).tolist(), "plant": vars(run.rcfg.plant),
        "joints": list(run.model.body.joint_names),
        "gains": gains_io.gains_to_json(gains, run.rcfg.L, run.model.body.joint_names),
        "config": cfg,
    }, with_provenance=True)
    print(f"wrote {out / 'results.json'}")
    return 0


if __name__ == "__main__":  # the one error path of the commands
    from experiments.runtime.session import run_study

    sys.exit(run_study("accel_tdc"))
