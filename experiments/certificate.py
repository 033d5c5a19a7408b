"""The stability certificate against simulation: a confusion matrix over sampled plants.

For N plants of the Monte Carlo sampler (``tuning.montecarlo``, the [montecarlo] uncertainty and
plant flags of the config) and a few gain sets that put plants on both sides of the edge (the
default gains and m̄ scaled by ``--factors``), compares the certificate's verdict (worst spectral
radius along the task < 1, ``hydrojax.stability.plants_rho_max``, each plant at its own operating
points) with the full nonlinear rollout over the whole task (diverged or not, the rollout's
guard: non-finite, pressure past the relief valve, speed past 3× no-load, tracking error > 20 mm).
Every disagreement is listed with its ρ, when the rollout diverged, and the likely reason.

    python -m experiments.certificate [--config F] [--n 256] [--factors 1 2 3 4] [--out DIR]

Writes DIR/certificate.json (per plant ρ and outcome, the matrices) and prints the matrices.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def explain(rho: float, diverged: bool, diverged_at_s, max_mm: float) -> str:
    """The likely reason of a disagreement (host-side, from the numbers alone)."""
    if not diverged and rho >= 1.0:
        if rho < 1.002:
            return ("marginal: ρ within 0.2 % of 1, growth e-folding in over 0.5 s, held below the guard by "
                    "the encoder's quantisation and the valve nonlinearities (a bounded limit cycle)")
        return ("unstable mode bounded by saturation / the relief valve into a limit cycle below the "
                f"guard (max error {max_mm:.2f} mm)")
    if diverged and rho < 1.0:
        return ("nonlinear divergence that the small-signal certificate does not see: dead-zone / hysteresis "
                "limit cycle or saturation growing past the guard"
                + (f" at {diverged_at_s:.1f} s" if diverged_at_s is not None else ""))
    return "agree"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.certificate", description=__doc__.splitlines()[0])
    ap.add_argument("--config", help="TOML config (default: built-in arm, paper's task, default uncertainty)")
    ap.add_argument("--n", type=int, default=256, help="sampled plants (default 256)")
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--factors", type=float, nargs="+", default=[1.0, 2.0, 3.0, 4.0],
                    help="factors on the default m_bar (each a gain set)")
    ap.add_argument("--points", type=int, default=32, help="operating points per plant")
    ap.add_argument("--horizon", type=float, default=0.0, help="[s] simulated part of the task (0: all)")
    ap.add_argument("--out", default="out/certificate")
    args = ap.parse_args(argv)
    if args.n < 1 or args.points < 2 or any(f <= 0 for f in args.factors) or args.horizon < 0:
        print("certificate: --n >= 1, --points >= 2, --factors > 0, --horizon >= 0", file=sys.stderr)
        return 2

    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    from experiments import build, config
    from experiments.tune import montecarlo_setup
    from hydrojax import stability
    from tuning import montecarlo as mc

    cfg = config.load(args.config)
    run = build.build(cfg)
    spec, rcfg = montecarlo_setup(run, cfg)
    q_d, p_d = run.ref.q_d, run.ref.p_d
    if args.horizon > 0:
        K = min(q_d.shape[0] - 1, int(round(args.horizon / rcfg.L)))
        q_d, p_d = q_d[: K + 1], p_d[: K + 1]
    key = jax.random.PRNGKey(args.seed)
    models = mc.sample_models(run.model, spec, key, args.n)
    axes = mc.batch_axes(run.model, spec)
    keys = mc.plant_keys(key, args.n)
    out = {"n": args.n, "seed": args.seed, "periods": int(q_d.shape[0] - 1), "points": args.points,
           "plant": vars(rcfg.plant), "uncertain": list(spec.names), "gain_sets": {}}
    total = {"tp": 0, "tn": 0, "fp": 0, "fn": 0}
    for f in args.factors:
        g = run.gains._replace(m_bar=run.gains.m_bar * f)
        t0 = time.perf_counter()
        rho = stability.plants_rho_max(models, axes, g, q_d, rcfg, args.points)
        t_cert = time.perf_counter() - t0
        t0 = time.perf_counter()
        sim = mc.evaluate(models, axes, g, q_d, p_d, rcfg, keys, chunk=64, noise=cfg["montecarlo"]["encoder_noise"])
        t_sim = time.perf_counter() - t0
        div = np.asarray(sim["diverged"], bool)
        unstable = rho >= 1.0
        m = {"tp": int(np.sum(unstable & div)), "tn": int(np.sum(~unstable & ~div)),
             "fp": int(np.sum(unstable & ~div)), "fn": int(np.sum(~unstable & div))}
        for k in total:
            total[k] += m[k]
        dis = []
        for i in np.flatnonzero(unstable != div):
            at = None if not div[i] else float(sim["diverged_at"][i]) * rcfg.L
            mx = float(np.nanmax(sim["max"][i])) if not div[i] else float("nan")
            dis.append({"plant": int(i), "rho": float(rho[i]), "diverged": bool(div[i]), "diverged_at_s": at,
                        "max_error_mm": None if div[i] else mx, "reason": explain(float(rho[i]), bool(div[i]), at, mx)})
        out["gain_sets"][f"m_bar x{f:g}"] = {
            "matrix": m, "agreement": (m["tp"] + m["tn"]) / args.n, "certificate_s": t_cert, "simulation_s": t_sim,
            "rho": rho.tolist(), "diverged": div.tolist(), "disagreements": dis}
        print(f"m_bar x{f:g}: certificate unstable {int(unstable.sum())}/{args.n}, simulation diverged "
              f"{int(div.sum())}/{args.n}; agreement {(m['tp'] + m['tn']) / args.n:.3f} "
              f"(TP {m['tp']} TN {m['tn']} FP {m['fp']} FN {m['fn']}); certificate {t_cert:.0f} s, "
              f"simulation {t_sim:.0f} s", flush=True)
        for d in dis:
            print(f"   plant {d['plant']}: rho {d['rho']:.5f}, diverged {d['diverged']}"
                  + (f" at {d['diverged_at_s']:.1f} s" if d['diverged_at_s'] is not None else "")
                  + f": {d['reason']}")
    n_all = sum(total.values())
    out["total"] = {**total, "agreement": (total["tp"] + total["tn"]) / n_all}
    print(f"all gain sets: agreement {out['total']['agreement']:.3f} over {n_all} plant runs "
          f"(TP {total['tp']} TN {total['tn']} FP {total['fp']} FN {total['fn']})")
    Path(args.out).mkdir(parents=True, exist_ok=True)
    tmp = Path(args.out) / "certificate.json.tmp"
    tmp.write_text(json.dumps(out, indent=2))
    tmp.replace(Path(args.out) / "certificate.json")
    print(f"wrote {Path(args.out) / 'certificate.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
