"""The Chang & Jung gain-selection procedure on the built-in arm, as a runnable study.

Chang & Jung (IEEE TCST 17(2), 2009), as the paper applies it:
  1. take the sampling time L as small as the controller allows (1 ms);
  2. choose ζ and ω_n for the desired error dynamics ë + 2ζω_n ė + ω_n² e = 0: critical damping
     ζ = 1 and ω_n well below the lowest hydraulic mode of the arm (≈ 6 Hz ≈ 40 rad/s, ARM.md);
  3. raise m̄ until the loop just starts to chatter, and keep the largest value below that.
Step 3 is done per joint (the others held), doubling m̄ from ``--start``; the doubling stops at
"chatter": an RMS current increment |u(k) − u(k−1)| over the second half of the run above
``--chatter`` mA, a diverged or saturating run, or a joint RMS error that no longer falls by at
least 2 % (a slow limit cycle, e.g. of the wrist, raises the error before it shows in the
current increments), or a loop that the stability certificate (``hydrojax.analysis.stability``: spectral
radius of the linearised one-period map along the task) finds unstable: an instability that
grows slowly (e-folding in seconds) chatters only late in a long run, or hides below one encoder
step, but it is there. The run is on the nominal plant with its encoder noise. The result is
printed and written as JSON; the [gains] table of ``hydrojax/arms/hydraulic_arm.toml`` holds the
values ``python -m experiments.studies.default_gains`` produced.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from experiments.runtime import errors, files


def main(argv=None) -> int:
    from experiments.runtime import flags

    ap = argparse.ArgumentParser(prog="python -m experiments.studies.default_gains", description=__doc__.splitlines()[0],
                                 parents=[flags.out("out/default_gains")])
    ap.add_argument("--zeta", type=float, default=1.0)
    ap.add_argument("--omega-n", type=float, default=20.0, help="[rad/s]")
    ap.add_argument("--start", type=float, default=1e-4, help="first m̄ [mA/(rad/s²)]")
    ap.add_argument("--chatter", type=float, default=0.05, help="RMS current increment [mA] that counts as chatter")
    ap.add_argument("--window", type=float, default=73.0, help="[s] simulated window of the circle (default: all of it)")
    args = ap.parse_args(argv)
    from experiments.runtime.session import started, study_prog

    errors.number_flag("--zeta", args.zeta, above=0.0)
    errors.number_flag("--omega-n", args.omega_n, above=0.0)
    errors.number_flag("--start", args.start, above=0.0)
    errors.number_flag("--chatter", args.chatter, above=0.0)
    errors.number_flag("--window", args.window, above=0.0, most=1e6)
    with started(study_prog("default_gains"), args, config=False) as (_, out):
        return _run(args, out)


def _run(args, outdir) -> int:

    import jax.numpy as jnp
    import numpy as np

    from experiments.runtime import build, config
    from hydrojax.analysis import stability
    from hydrojax.controllers import Gains, tdc_to_pid
    from hydrojax.rollout import rollout_jit

    from hydrojax.task import revolutions_for

    cfg = config.load(overrides={"task": {"revolutions": revolutions_for(args.window)}})
    run = build.build(cfg)
    n = run.model.n
    ops = stability.operating_points(run.model, run.ref.q_d, run.rcfg, n_points=32)

    def chatter(m_bar):
        g = Gains(m_bar=jnp.asarray(m_bar), zeta=jnp.full(n, args.zeta), omega_n=jnp.full(n, args.omega_n))
        tr = rollout_jit(run.model, g, run.ref.q_d, run.rcfg)
        du = np.diff(np.asarray(tr.u), axis=0)
        rms = np.sqrt(np.mean(du[du.shape[0] // 2 :] ** 2, axis=0))
        bad = bool(tr.diverged) or np.asarray(tr.saturated).any(axis=0)
        err = np.sqrt(np.mean((np.asarray(tr.q) - np.asarray(run.ref.q_d[1:])) ** 2, axis=0))
        rho = float(np.max(stability._radii_jit(run.model, g, run.rcfg, ops)))
        return np.where(bad | (rho >= 1.0), np.inf, rms), err

    t0 = time.perf_counter()
    m_bar = np.full(n, args.start)
    for j in range(n):  # joint by joint: double until chatter, keep the last quiet value
        _, err = chatter(m_bar)
        while True:
            trial = m_bar.copy()
            trial[j] *= 2
            c, err_t = chatter(trial)
            if c[j] > args.chatter or np.any(np.isinf(c)) or err_t[j] > 0.98 * err[j] or trial[j] > 1e3:
                break
            m_bar, err = trial, err_t
        print(f"joint {j + 1}: m_bar = {m_bar[j]:.4g} (chatter at {2 * m_bar[j]:.4g})", flush=True)
    gains = Gains(m_bar=jnp.asarray(m_bar), zeta=jnp.full(n, args.zeta), omega_n=jnp.full(n, args.omega_n))
    pid = tdc_to_pid(gains, run.rcfg.L)
    rho = float(np.max(stability._radii_jit(run.model, gains, run.rcfg, ops)))
    out = {
        "procedure": "Chang & Jung: L = 1 ms, zeta = 1, omega_n fixed, m_bar doubled per joint until chatter "
                     "(simulated, or an unstable certificate)",
        "rho_max": rho,
        "chatter_threshold_mA": args.chatter,
        "m_bar": m_bar.tolist(), "zeta": [args.zeta] * n, "omega_n": [args.omega_n] * n,
        "Kp": np.asarray(pid.Kp).tolist(), "Ki": np.asarray(pid.Ki).tolist(), "Kd": np.asarray(pid.Kd).tolist(),
        "wall_s": time.perf_counter() - t0,
    }
    files.write_json(outdir / "default_gains.json", out, with_provenance=True)
    print(json.dumps(files.strict(out), indent=2, allow_nan=False))
    return 0


if __name__ == "__main__":  # the one error path of the commands
    from experiments.runtime.session import run_study

    sys.exit(run_study("default_gains"))
