"""The stability certificate against simulation: confusion matrices over sampled plants.

For N plants of the Monte Carlo sampler (``tuning.plants``, the [montecarlo] uncertainty and
plant flags of the config: dead zone, hysteresis, friction and quantisation on) and a few gain
sets that put plants on both sides of the edge (the default gains, or those of ``--gains``, and
m̄ scaled by ``--factors``), the certificate's verdict (worst spectral radius < 1,
``tuning.montecarlo.plants_rho_max``, each plant at its own operating points) is compared with
simulated truths of the full nonlinear plant:

divergence   the rollout over the whole task trips the guard (non-finite, pressure past the
             relief valve, speed past 3× no-load, tracking error > 20 mm);
growth       local stability, what the certificate claims: the same rollout twice, once with a
             pulse of ``--pulse`` encoder counts on every joint's reference at ``--at`` s into
             the task; unstable when the RMS difference of the two runs (same noise) over the
             last 5 s of the ``--window`` s after the pulse is larger than over the 5 s before
             (it did not decay; 5 s spans a period of the slowest loop modes, ~0.2 Hz, so the
             phase of an oscillation does not decide). The certificate of this comparison looks at
             the same stretch of the task (operating points after the pulse). A bounded limit
             cycle, invisible to the divergence guard, reads unstable here: its phase is
             neutral, so the two runs stay apart. Both runs read an exact encoder (no
             quantiser): the quantiser's staircase splits two nearby runs by a count at random
             and would hold their difference at ~1 count however stable the loop (the
             certificate sees the quantiser as its straight-through identity too); the noise is
             kept, the same in both.
visible      growth, and the two runs still differ by at least a count of the encoder over the
             last 5 s (``VISIBLE_COUNTS``): a difference below one count is a motion that the
             controller's (quantising) encoder does not see, 24 µrad on the arm's rotary joints,
             and that does not matter at the millimetre (the stick-slip of the friction's Stribeck
             branch on the light J6 is such a cycle).
oscillation  growth, or the loop's own oscillation grew: in the run without the pulse, the RMS
             of each joint's per-period tracking-error increment over the last 5 s is at least
             ``OWN_GROWTH`` (2) times that over the last two thirds of the time before the pulse. An
             unstable loop that the noise has already driven into a bounded cycle before the pulse
             reads "decayed" in the growth test (the two runs differ by a phase of the same
             cycle); its own oscillation still shows the growth.

Both growth tests compare 5 s stretches: a mode with |ln ρ| < L / 5 s (an e-folding time over 5 s)
changes a stretch's RMS by less than e, and a stable one's noise-driven variance is still building
up over the window, so the study also gives the matrices over the plants outside that band (the
ones a 12 s simulation can decide). Over the growth stretch the certificate gives two verdicts:
the worst frozen point (max ρ(A_k) ≥ 1) and the piecewise-frozen product of the maps over the
stretch (``hydrojax.analysis.stability.stretch_rate`` ≥ 1: a perturbation grows over the stretch as a
whole). With the valve's play or dead zone on in the sampled plants, a third verdict adds their
limit cycles (``hydrojax.analysis.hunting``, harmonic balance at ``HUNTING_POINTS`` points of the stretch):
"with hunting" calls a plant unstable when the worst frozen point is, or when some joint is
predicted to hunt in a cycle of a count or more. Every disagreement is listed with its ρ, growth ratio,
outcome and the reason; for every plant the certificate calls unstable over the growth stretch,
the dominant mode at its worst point and the loop states that carry it (participation factors,
``hydrojax.analysis.stability.participation_factors``).

    python -m experiments.studies.certificate [--config F] [--gains G] [--n 256] [--factors 1 2] [--out DIR]

Writes DIR/certificate.json (per plant ρ, growth and outcome, the matrices) and prints them.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time

from experiments.runtime import errors, files


def explain(rho: float, diverged: bool, diverged_at_s, *, max_mm: float, growth: float | None = None,
            rough: bool = True) -> str:
    """The reason of a disagreement with the divergence truth, from the growth test's evidence."""
    g = "" if growth is None else f"; the pulse response grew x{growth:.3g}"
    if not diverged and rho >= 1.0:
        if growth is not None and growth >= 1.0:
            return (f"locally unstable (ρ {rho:.5f}{g}) but bounded by the valve nonlinearities into a limit "
                    f"cycle below the 20 mm guard (max error {max_mm:.2f} mm): not divergence, not stable")
        if growth is not None:
            return (f"certificate on the safe side: ρ {rho:.5f} at the worst point of the task, but the pulse decayed "
                    f"(x{growth:.3g}) in the nonlinear loop"
                    + (" (dead zone, hysteresis and friction, left out of the linearisation, may add damping)" if rough
                       else " (ρ ≥ 1 at a few frozen operating points; the time-varying loop contracts)"))
        return f"ρ {rho:.5f} ≥ 1 without divergence (max error {max_mm:.2f} mm)"
    if diverged and rho < 1.0:
        return ("nonlinear divergence that the small-signal certificate does not see (a large-signal effect)"
                + (f" at {diverged_at_s:.1f} s" if diverged_at_s is not None else "") + g)
    return "agree"


def growth_ratios(models, axes, gains, *, q_d, rcfg, keys, k_pulse: int, counts: float, noise: bool, chunk: int = 32):
    """(N,) growth ratio of a reference pulse per sampled plant, (N,) own-oscillation ratio, (N,)
    the pulse difference's RMS over the last 5 s [counts] and (N,) diverged: two rollouts of each plant over q_d (K+1, n), the second with ``counts``
    encoder counts added to every joint's reference at period ``k_pulse``; the growth ratio is the
    RMS of |Δq| (in counts, max over the joints) over the last 5 s against the RMS over the 5 s
    before them. The own-oscillation ratio is that of the first run alone: the RMS of the
    per-period increment of each joint's tracking error (counts; the increment passes a loop
    mode and hardly the slow error of the path) over the last 5 s against over the last two thirds
    of the time before the pulse, max over the joints. It sees an instability that the noise
    has already driven into a bounded cycle before the pulse, where the two runs' difference, a
    phase of the same cycle, no longer grows. The difference's size says whether the controller
    can see it at all: below a count it is invisible to a (quantising) encoder."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from hydrojax.rollout import rollout
    from hydrojax.sensors import noise as encoder_noise
    from tuning import plants

    K = q_d.shape[0] - 1
    span = int(round(5.0 / rcfg.L))
    early = (2 * k_pulse) // 3  # the last two thirds of the task before the pulse (the ramp left out)

    def one(model, key):
        res = model.nl.encoder_res
        w = encoder_noise(key, K, model.nl.encoder_noise) if noise else jnp.zeros_like(q_d[1:])
        a = rollout(model, gains, q_d, rcfg, w)
        b = rollout(model, gains, q_d.at[k_pulse].add(counts * res), rcfg, w)
        d = jnp.max(jnp.abs(b.q - a.q) / res, axis=1)  # (K,) [counts]
        rms = lambda x, axis=None: jnp.sqrt(jnp.mean(x * x, axis=axis))  # noqa: E731
        de = jnp.diff((a.q - q_d[1:]) / res, axis=0)  # (K-1, n) [counts per period]
        own = jnp.max(rms(de[-span:], 0) / rms(de[k_pulse - early:k_pulse - 1], 0))
        late = rms(d[-span:])
        return late / rms(d[-2 * span:-span]), own, late, a.diverged | b.diverged

    rcfg = dataclasses.replace(rcfg, plant=dataclasses.replace(rcfg.plant, quantise=False))  # module doc
    fn = jax.jit(jax.vmap(one, in_axes=(axes, 0)))
    ratio, own, late, div = plants.map_plants(fn, models, axes, keys, chunk=chunk).out
    return np.asarray(ratio), np.asarray(own), np.asarray(late), np.asarray(div, bool)


TRUTHS = ("divergence", "growth", "visible", "oscillation")
VISIBLE_COUNTS = 1.0  # [counts] the pulse difference over the last 5 s that an encoder can see (module doc)
OWN_GROWTH = 2.0  # [-] own-oscillation ratio (``growth_ratios``) that reads as a growing loop mode


def window_modes(models, axes, gains, *, q_d, rcfg, plants, n_points: int, joint_names) -> dict:
    """plant index → the dominant mode (``hydrojax.analysis.stability.dominant_mode``: frequency, the loop
    states that carry it) at the worst of ``n_points`` operating points of q_d, for each of
    ``plants``: which state crosses 1 where the certificate says unstable."""
    import jax
    import numpy as np

    from hydrojax.analysis import stability
    from tuning.plants import plant_at

    out = {}
    for i in plants:
        m = plant_at(models, axes, i)
        ops = stability.operating_points(m, q_d, rcfg, n_points=n_points)
        w = int(np.argmax(np.asarray(stability._radii_jit(m, gains, rcfg, ops))))
        mode = stability.dominant_mode(m, gains, rcfg, op=jax.tree.map(lambda x: x[w], ops), joint_names=joint_names)
        out[int(i)] = {"frequency_hz": mode["frequency_hz"], "modulus": mode["modulus"], "states": mode["states"]}
    return out


HUNTING_POINTS = 2  # operating points of the stretch for the hunting verdict (the cycles hardly change along it)


def plants_hunting(models, axes, gains, *, q_d, rcfg, n_points: int = HUNTING_POINTS):
    """(N, n) the predicted valve cycle of each plant's joints [counts] (the largest over
    ``n_points`` operating points of q_d; 0 where the joint does not hunt):
    ``hydrojax.analysis.hunting.hunting`` with the plant flags of ``rcfg``."""
    import numpy as np

    from hydrojax.analysis import hunting, stability
    from tuning.plants import n_plants, plant_at

    out = np.zeros((n_plants(models, axes), q_d.shape[-1]))
    for i in range(out.shape[0]):
        m = plant_at(models, axes, i)
        ops = stability.operating_points(m, q_d, rcfg, n_points=n_points)
        out[i] = [0.0 if c is None else c["amplitude_counts"] for c in hunting.hunting(m, gains, rcfg, ops).values()]
    return out


def _agreement(m) -> str:
    """(TP + TN) / N of a confusion matrix, 'n/a' over no plants."""
    n = sum(m.values())
    return f"{(m['tp'] + m['tn']) / n:.3f}" if n else "n/a (no plants)"


def _matrix(unstable, truth):
    import numpy as np

    return {"tp": int(np.sum(unstable & truth)), "tn": int(np.sum(~unstable & ~truth)),
            "fp": int(np.sum(unstable & ~truth)), "fn": int(np.sum(~unstable & truth))}


def main(argv=None) -> int:
    from experiments.runtime import flags

    ap = argparse.ArgumentParser(prog="python -m experiments.studies.certificate", description=__doc__.splitlines()[0],
                                 parents=[flags.config("TOML config (default: built-in arm, paper's task, default uncertainty)"),
                                          flags.out("out/certificate"), flags.seed(11, "the sampled plants"),
                                          flags.horizon("simulate")])
    ap.add_argument("--n", type=int, default=256, help="sampled plants (default 256)")
    ap.add_argument("--gains", help="gains.json whose m_bar the factors scale (default: the config's gains)")
    ap.add_argument("--factors", type=float, nargs="+", default=[1.0, 2.0],
                    help="factors on m_bar (each a gain set)")
    ap.add_argument("--at", type=float, default=3.0, help="[s] pulse time of the growth test (default 3)")
    ap.add_argument("--window", type=float, default=12.0, help="[s] simulated after the pulse (>= 10; default 12)")
    ap.add_argument("--pulse", type=float, default=20.0, help="pulse height in encoder counts (default 20)")
    ap.add_argument("--points", type=int, default=32, help="operating points per plant")
    args = ap.parse_args(argv)
    from experiments.runtime.session import prepare, study_prog

    errors.positive_int("--n", args.n)
    errors.int_flag("--points", args.points, least=2, most=100_000)
    errors.int_flag("--seed", args.seed)
    for f in args.factors:
        errors.number_flag("--factors", f, above=0.0)
    errors.number_flag("--at", args.at, above=0.0)
    errors.number_flag("--window", args.window, least=10.0)
    errors.number_flag("--pulse", args.pulse, above=0.0)
    with prepare(study_prog("certificate"), args, cut=False) as p:
        return _run(args, p)


def _run(args, p) -> int:
    import jax

    import numpy as np

    from experiments.runtime import build
    from tuning import montecarlo as mc
    from tuning import plants

    cfg, outdir, run, base = p
    spec, rcfg = build.montecarlo_setup(run, cfg)
    q_d, p_d = run.ref.q_d, run.ref.p_d
    if args.horizon > 0:
        K = min(q_d.shape[0] - 1, int(round(args.horizon / rcfg.L)))
        q_d, p_d = q_d[: K + 1], p_d[: K + 1]
    key = jax.random.PRNGKey(args.seed)
    _, models, axes, keys = plants.sample(run.model, spec, key, N=args.n)
    k_pulse = int(round(args.at / rcfg.L))
    K_g = k_pulse + int(round(args.window / rcfg.L))
    if K_g > q_d.shape[0] - 1:
        raise errors.UserError(f"--at + --window: {args.at + args.window:g} s is longer than the task "
                               f"({(q_d.shape[0] - 1) * rcfg.L:g} s)")
    noise = cfg["montecarlo"]["encoder_noise"]
    out = {"n": args.n, "seed": args.seed, "periods": int(q_d.shape[0] - 1), "points": args.points,
           "growth_test": {"pulse_s": args.at, "window_s": args.window, "pulse_counts": args.pulse,
                           "own_growth": OWN_GROWTH},
           "plant": vars(rcfg.plant), "uncertain": list(spec.names), "gains": args.gains or "default",
           "visible_counts": VISIBLE_COUNTS, "gain_sets": {}}
    total = {t: {"tp": 0, "tn": 0, "fp": 0, "fn": 0} for t in TRUTHS}
    valve_nl = rcfg.plant.hysteresis or rcfg.plant.dead_zone  # the hunting verdict's nonlinearities
    for f in args.factors:
        g = base._replace(m_bar=base.m_bar * f)
        t0 = time.perf_counter()
        rho = mc.plants_rho_max(models, axes, g, q_d, rcfg, args.points)
        rho_w, rate_w = mc.plants_rho_and_rate(models, axes, g, q_d=q_d[k_pulse:K_g + 1], cfg=rcfg, n_points=args.points)
        nonfinite = np.flatnonzero(~(np.isfinite(rho) & np.isfinite(rho_w) & np.isfinite(rate_w)))
        if nonfinite.size:  # no verdict there: counted unstable (ρ = inf), never silently stable
            print(f"m_bar x{f:g}: the linearised loop is not finite for plants {nonfinite.tolist()}: counted unstable",
                  flush=True)
            rho, rho_w, rate_w = (np.where(np.isfinite(x), x, np.inf) for x in (rho, rho_w, rate_w))
        t_cert = time.perf_counter() - t0
        t0 = time.perf_counter()
        cycles = (plants_hunting(models, axes, g, q_d=q_d[k_pulse:K_g + 1], rcfg=rcfg)
                  if valve_nl else np.zeros((args.n, run.model.n)))
        hunts = cycles.max(axis=1)
        t_hunt = time.perf_counter() - t0
        t0 = time.perf_counter()
        sim = mc.evaluate(models, axes, g, q_d, p_d, rcfg, keys, chunk=64, noise=noise)
        t_sim = time.perf_counter() - t0
        t0 = time.perf_counter()
        growth, own, late, g_div = growth_ratios(models, axes, g, q_d=q_d[:K_g + 1], rcfg=rcfg, keys=keys, k_pulse=k_pulse, counts=args.pulse, noise=noise)
        t_growth = time.perf_counter() - t0
        div = np.asarray(sim["diverged"], bool)
        grows = (growth >= 1.0) | g_div | ~np.isfinite(growth)
        visible = grows & ((late >= VISIBLE_COUNTS) | ~np.isfinite(late))
        oscillates = grows | (own >= OWN_GROWTH) | ~np.isfinite(own)
        modes = window_modes(models, axes, g, q_d=q_d[k_pulse:K_g + 1], rcfg=rcfg, plants=np.flatnonzero(rho_w >= 1.0), n_points=args.points,
                             joint_names=run.model.body.joint_names)
        m = {"divergence": _matrix(rho >= 1.0, div), "growth": _matrix(rho_w >= 1.0, grows),
             "visible": _matrix(rho_w >= 1.0, visible), "oscillation": _matrix(rho_w >= 1.0, oscillates)}
        # the plants whose worst mode the 5 s comparisons can resolve: |ln ρ| >= L / 5 s, an
        # e-folding time of at most 5 s (closer to 1, a decay or growth changes a stretch's RMS by
        # less than e, and a stable mode's noise-driven variance is still building up over the window)
        res = np.abs(np.log(rho_w)) >= rcfg.L / 5.0
        local = (("growth", grows), ("visible", visible), ("oscillation", oscillates))
        m_res = {t: _matrix(rho_w[res] >= 1.0, tr[res]) for t, tr in local}
        # the second verdict: the piecewise-frozen product over the stretch (its mean growth per
        # period) instead of the worst frozen point
        res_p = np.abs(np.log(rate_w)) >= rcfg.L / 5.0
        m_prod = {t: _matrix(rate_w >= 1.0, tr) for t, tr in local}
        m_prod_res = {t: _matrix(rate_w[res_p] >= 1.0, tr[res_p]) for t, tr in local}
        # the third verdict: the frozen point, or a predicted valve cycle of a count or more
        nl_unstable = (rho_w >= 1.0) | (hunts >= VISIBLE_COUNTS)
        m_hunt = {t: _matrix(nl_unstable, tr) for t, tr in local}
        for t in total:
            for k in total[t]:
                total[t][k] += m[t][k]
        dis = {t: [] for t in TRUTHS}
        rough = rcfg.plant.dead_zone or rcfg.plant.hysteresis or rcfg.plant.friction
        for i in np.flatnonzero((rho >= 1.0) != div):
            at = None if not div[i] else float(sim["diverged_at"][i]) * rcfg.L
            mx = float(np.nanmax(sim["max"][i])) if not div[i] else float("nan")
            dis["divergence"].append({"plant": int(i), "rho": float(rho[i]), "diverged": bool(div[i]), "diverged_at_s": at,
                                      "max_error_mm": None if div[i] else mx, "growth": float(growth[i]),
                                      "reason": explain(float(rho[i]), bool(div[i]), at, max_mm=mx, growth=float(growth[i]), rough=rough)})
        for i in np.flatnonzero((rho_w >= 1.0) != grows):
            if abs(rho_w[i] - 1.0) < 2e-5:
                why = "marginal: |ρ − 1| < 2e-5, an e-folding time over 50 s, far longer than the test window"
            elif rho_w[i] >= 1.0:
                why = ("frozen-time verdict on the safe side: ρ ≥ 1 at the worst operating point of the stretch, "
                       "but the time-varying loop contracts over the stretch as a whole (the pulse decayed)"
                       + ("; the dead zone, hysteresis and friction left out of the linearisation may add damping"
                          if rough else ""))
            elif not rough:
                why = "certificate stable but the pulse grew: the loop leaves the linear range (saturation, relief valve)"
            elif late[i] < VISIBLE_COUNTS:
                why = (f"certificate stable but the pulse grew, to {late[i]:.2g} counts: a cycle below one encoder count "
                       "(with friction on, the stick-slip of its Stribeck branch), which the linearisation leaves out")
            else:
                why = (f"certificate stable but the pulse grew, to {late[i]:.3g} counts: a limit cycle of the dead zone / "
                       "hysteresis / friction (alone, the valve hysteresis makes most of them: a hunting of the integrating "
                       "loop), which the linearisation leaves out")
            entry = {"plant": int(i), "rho_window": float(rho_w[i]), "growth": float(growth[i]),
                     "late_counts": float(late[i]), "own_oscillation": float(own[i]), "reason": why,
                     **({"mode": modes[int(i)]} if int(i) in modes else {})}
            dis["growth"].append(entry)
            if (rho_w[i] >= 1.0) != visible[i]:
                dis["visible"].append(entry)
        for i in np.flatnonzero((rho_w >= 1.0) & grows & ~visible):  # certificate unstable, growth below a count
            dis["visible"].append({"plant": int(i), "rho_window": float(rho_w[i]), "growth": float(growth[i]),
                                   "late_counts": float(late[i]), "reason": (
                                       f"certificate unstable and the pulse grew, but only to {late[i]:.2g} counts: "
                                       "a cycle below what the encoder sees")})
        for i in np.flatnonzero((rho_w >= 1.0) != oscillates):
            why = ("certificate unstable, but neither the pulse nor the loop's own oscillation grew" if rho_w[i] >= 1.0
                   else "certificate stable, but the loop's own oscillation grew: "
                   + ("a limit cycle of the dead zone / hysteresis / friction" if rough else "outside the linear range"))
            dis["oscillation"].append({"plant": int(i), "rho_window": float(rho_w[i]), "growth": float(growth[i]),
                                       "own_oscillation": float(own[i]), "reason": why})
        out["gain_sets"][f"m_bar x{f:g}"] = {
            "matrix": m, "agreement": {t: (m[t]["tp"] + m[t]["tn"]) / args.n for t in m},
            "resolvable": {"plants": int(res.sum()), "matrix": m_res,
                           "agreement": {t: (mm["tp"] + mm["tn"]) / max(int(res.sum()), 1) for t, mm in m_res.items()}},
            "product": {"matrix": m_prod, "agreement": {t: (mm["tp"] + mm["tn"]) / args.n for t, mm in m_prod.items()},
                        "resolvable": {"plants": int(res_p.sum()), "matrix": m_prod_res,
                                       "agreement": {t: (mm["tp"] + mm["tn"]) / max(int(res_p.sum()), 1)
                                                     for t, mm in m_prod_res.items()}},
                        "rate_window": rate_w.tolist()},
            "with_hunting": {"matrix": m_hunt, "agreement": {t: (mm["tp"] + mm["tn"]) / args.n for t, mm in m_hunt.items()},
                             "cycle_counts": cycles.tolist(), "hunting_s": t_hunt},
            "certificate_s": t_cert, "simulation_s": t_sim, "growth_s": t_growth,
            "rho": rho.tolist(), "rho_window": rho_w.tolist(), "diverged": div.tolist(), "growth": growth.tolist(),
            "own_oscillation": own.tolist(), "pulse_late_counts": late.tolist(),
            "max_error_mm": np.nanmax(np.asarray(sim["max"]), axis=1).tolist(), "disagreements": dis,
            "modes_window": {str(i): dict(md, grew=bool(grows[i]), own_oscillation=float(own[i]))
                             for i, md in modes.items()}}
        for t in TRUTHS:
            mm = m[t]
            print(f"m_bar x{f:g} vs {t}: certificate unstable {mm['tp'] + mm['fp']}/{args.n}, simulation unstable "
                  f"{mm['tp'] + mm['fn']}/{args.n}; agreement {(mm['tp'] + mm['tn']) / args.n:.3f} "
                  f"(TP {mm['tp']} TN {mm['tn']} FP {mm['fp']} FN {mm['fn']})", flush=True)
        for t, mm in m_res.items():
            print(f"m_bar x{f:g} vs {t}, the {int(res.sum())} plants with |ln ρ| >= L / 5 s: agreement "
                  f"{_agreement(mm)} (TP {mm['tp']} TN {mm['tn']} FP {mm['fp']} "
                  f"FN {mm['fn']})", flush=True)
        for t, mm in m_prod.items():
            mr = m_prod_res[t]
            print(f"m_bar x{f:g} vs {t}, product over the stretch: agreement {_agreement(mm)} "
                  f"(TP {mm['tp']} TN {mm['tn']} FP {mm['fp']} FN {mm['fn']}); the {int(res_p.sum())} resolvable "
                  f"{_agreement(mr)} (TP {mr['tp']} TN {mr['tn']} FP {mr['fp']} "
                  f"FN {mr['fn']})", flush=True)
        if grows.any():  # how large the difference that "grew" is: below a count no encoder sees it
            decayed = f", {np.median(late[~grows]):.3g} where it decayed" if (~grows).any() else ""
            print(f"   pulse difference over the last 5 s, median: {np.median(late[grows]):.3g} counts where it grew "
                  f"({int(np.sum(grows & (late < 1.0)))} of {int(grows.sum())} below one count){decayed}", flush=True)
        if valve_nl:
            for t, mm in m_hunt.items():
                print(f"m_bar x{f:g} vs {t}, with hunting (frozen point or a valve cycle >= {VISIBLE_COUNTS:g} count): "
                      f"agreement {_agreement(mm)} (TP {mm['tp']} TN {mm['tn']} FP {mm['fp']} FN {mm['fn']}); "
                      f"predicted cycles, median per joint: {np.round(np.median(cycles, axis=0)).tolist()} counts",
                      flush=True)
        print(f"   certificate {t_cert:.0f} s, hunting {t_hunt:.0f} s, whole-task simulation {t_sim:.0f} s, "
              f"growth test {t_growth:.0f} s")
        for i, md in modes.items():
            print(f"   [mode] plant {i} ({'grew' if grows[i] else 'decayed'}, own oscillation x{own[i]:.2f}): "
                  f"{md['frequency_hz']:.2f} Hz, |λ| "
                  f"{md['modulus']:.6f}, " + ", ".join(f"{k} {v:.2f}" for k, v in md["states"].items()))
        for t in TRUTHS:
            for d in dis[t]:
                print(f"   [{t}] plant {d['plant']}: " + ", ".join(f"{k} {v:.5g}" if isinstance(v, float) else f"{k} {v}"
                                                          for k, v in d.items() if k not in ("plant", "reason"))
                      + f": {d['reason']}")
    out["total"] = {}
    for t in total:
        n_all = sum(total[t].values())
        out["total"][t] = {**total[t], "agreement": (total[t]["tp"] + total[t]["tn"]) / n_all}
        print(f"all gain sets vs {t}: agreement {out['total'][t]['agreement']:.3f} over {n_all} plant runs "
              f"(TP {total[t]['tp']} TN {total[t]['tn']} FP {total[t]['fp']} FN {total[t]['fn']})")
    files.write_json(outdir / "certificate.json", out, with_provenance=True)
    print(f"wrote {outdir / 'certificate.json'}")
    return 0


if __name__ == "__main__":  # the one error path of the commands
    from experiments.runtime.session import run_study

    sys.exit(run_study("certificate"))
