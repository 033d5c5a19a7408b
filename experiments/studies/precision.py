"""How close float32 runs come to float64, and how much faster they are.

A float32 rollout sums the joint positions in compensated arithmetic (``hydrojax.rollout.compensates``:
a 1 ms increment of ~1e-5 rad added to an angle near 1 rad keeps ~7 of its 24 bits in a plain
float32 sum, and the rounding, biased while the speed changes slowly, drifts the arm);
``RolloutConfig(compensated=False)`` gives the plain sums. Everything runs in one process with
float64 enabled; every float32 input is the float64 one rounded, the encoder noise drawn in float64
and rounded (``hydrojax.sensors.noise_row``), so the runs differ by their arithmetic alone:

  nominal  the circle (``--horizon`` s, 0: the whole task) on the nominal plant and on the paper's
           ideal plant: float32 compensated and plain against float64, the max tool-position
           difference [mm], its RMS per axis X, Y, Z [mm] and the max joint difference [rad];
  sampled  ``--plants`` plants of the default [montecarlo] uncertainty with the study's
           nonlinearities (dead zone, hysteresis, sticking friction), and the same plants without
           the hysteresis: per plant the relative difference of the RMS tool error (worst axis) to
           float64, max and median over the plants, for compensated and plain float32 and for
           float64 with the reference moved by 1e-8 rad (less than float32's rounding of an angle
           near 1 rad: how far the plants' own sensitivity lets any float32 computation agree);
  speed    plant-steps/s of the batched Monte Carlo (``tuning.montecarlo.batch_metrics``, the
           study's plant) on ``--speed-plants`` plants x ``--speed-periods`` periods, float64 and
           float32 compiled here and timed in ``--rounds`` interleaved rounds (best of each, wall
           and CPU time), with the compiled programs' HLO instructions counted by result type,
           under the XLA flags of ``hydrojax montecarlo`` (one host device). With XLA's default
           flags instead (``XLA_FLAGS=`` set empty) XLA:CPU hands the batched 6-vector reductions
           to its YNN library, where float32 ran 1.2x slower than float64 (and both 3-4x slower
           than without it) at a batch of 4096: the float32 Monte Carlo row measured slower.

Writes DIR/precision.json and prints the tables.

    python -m experiments.studies.precision [--horizon 0] [--plants 16] [--speed-plants 32] [--speed-periods 2000]
                                          [--rounds 5] [--out out/precision]
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import sys
import time
from collections import Counter

from experiments.runtime.config import OWN

PERTURB_RAD = 1e-8  # [rad] the float64 reference moved by this: the sensitivity floor of "sampled"
IDEAL_PLANT = {"spool_lag": False, "relief": False, "directional_eta": False, "quantise": False,
               "encoder_noise": False}
MC_PLANT = OWN["montecarlo"]["plant"]  # the Monte Carlo study's nonlinearities, [montecarlo.plant]'s defaults


def _runs(horizon: float):
    """(nominal run, ideal run) of the built-in config cut to ``horizon`` s (0: the whole task)."""
    from experiments.runtime import build, config
    from hydrojax.task import revolutions_for

    task = {"task": {"revolutions": revolutions_for(horizon)}} if horizon > 0 else {}
    return [build.build(config.load(overrides={**task, "plant": p})) for p in ({}, IDEAL_PLANT)]


def nominal(run) -> dict:
    """float32 (compensated, plain) against float64 on one run's plant over its whole reference."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from hydrojax.dynamics import tool_position
    from hydrojax.rollout import rollout_jit
    from tuning.montecarlo import cast

    tool = jax.jit(jax.vmap(lambda q: tool_position(run.model, q)))
    ref = rollout_jit(run.model, run.gains, run.ref.q_d, run.rcfg)
    p64 = np.asarray(tool(ref.q))
    out = {"periods": int(ref.q.shape[0]), "float64_diverged": bool(ref.diverged)}
    for name, comp in (("compensated", True), ("plain", False)):
        cfg = dataclasses.replace(run.rcfg, compensated=comp)
        traj = rollout_jit(*cast((run.model, run.gains, run.ref.q_d), jnp.float32), cfg)
        assert traj.q.dtype == jnp.float32, traj.q.dtype
        d = (np.asarray(tool(traj.q.astype(ref.q.dtype))) - p64) * 1e3
        out[name] = {"max_tool_diff_mm": float(np.max(np.linalg.norm(d, axis=1))),
                     "rms_tool_diff_mm": np.sqrt(np.mean(d * d, axis=0)).tolist(),
                     "max_joint_diff": float(np.max(np.abs(np.asarray(traj.q, np.float64) - np.asarray(ref.q)))),
                     "diverged": bool(traj.diverged)}
    return out


def _batch(run, B: int, flags: dict):
    """(models, axes, keys, rcfg) of B plants of the default uncertainty with plant ``flags``."""
    import jax

    from tuning import plants

    spec = plants.parse_spec({})
    _, models, axes, keys = plants.sample(run.model, spec, jax.random.PRNGKey(0), N=B, noise_key=jax.random.PRNGKey(1))
    rcfg = dataclasses.replace(run.rcfg, plant=dataclasses.replace(run.rcfg.plant, **flags))
    return models, axes, keys, rcfg


def sampled(run, B: int, flags: dict) -> dict:
    """Per-plant RMS tool errors of float32 (compensated, plain) and of float64 with the reference
    moved by ``PERTURB_RAD``, relative to float64, on B sampled plants."""
    import jax.numpy as jnp
    import numpy as np

    from tuning import montecarlo as mc

    models, axes, keys, rcfg = _batch(run, B, flags)
    q_d, p_d = run.ref.q_d, run.ref.p_d
    variants = {"float64": (jnp.float64, True, 0.0), "float64 moved": (jnp.float64, True, PERTURB_RAD),
                "compensated": (jnp.float32, True, 0.0), "plain": (jnp.float32, False, 0.0)}
    got = {}
    for name, (dt, comp, dq) in variants.items():
        args = mc.cast((models, run.gains, q_d + dq, p_d), dt)
        r = mc.batch_metrics(args[0], args[1], args[2], args[3], None, keys, axes=axes,
                             rcfg=dataclasses.replace(rcfg, compensated=comp))
        got[name] = (np.asarray(r.rms, np.float64), np.asarray(r.diverged))
    ref, div = got["float64"]
    out = {"plants": B, "flags": flags, "float64_rms_median_mm": np.median(ref, axis=0).tolist(),
           "float64_diverged": int(div.sum())}
    for name in ("compensated", "plain", "float64 moved"):
        rms, d = got[name]
        ok = ~(div | d)
        rel = (np.abs(rms - ref) / ref)[ok].max(axis=1)
        out[name] = {"rms_rel_diff_max": float(rel.max()) if rel.size else None,
                     "rms_rel_diff_median": float(np.median(rel)) if rel.size else None,
                     "median_rms_mm": np.median(rms[ok], axis=0).tolist(), "diverged": int(d.sum())}
    return out


def _hlo_types(compiled) -> dict:
    """HLO instructions of a compiled program counted by their result's element type."""
    return dict(Counter(re.findall(r"= (f64|f32|s64|s32|u64|u32|pred)\[", compiled.as_text())))


def speed(run, B: int, K: int, rounds: int) -> dict:
    """plant-steps/s of ``batch_metrics`` in float64 and float32 (compiled here, interleaved rounds)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from tuning import montecarlo as mc

    models, axes, keys, rcfg = _batch(run, B, MC_PLANT)
    K = min(K, run.ref.q_d.shape[0] - 1)
    progs = {}
    for name, dt in (("float64", jnp.float64), ("float32", jnp.float32)):
        m, g, q_d, p_d = mc.cast((models, run.gains, run.ref.q_d[: K + 1], run.ref.p_d[: K + 1]), dt)
        fn = jax.jit(lambda m, k, g=g, q_d=q_d, p_d=p_d: mc.batch_metrics.__wrapped__(m, g, q_d, p_d, None, k, axes=axes,
                                                                                      rcfg=rcfg))
        t0 = time.perf_counter()
        c = fn.lower(m, keys).compile()
        progs[name] = (c, m, {"compile_s": time.perf_counter() - t0, "hlo_by_type": _hlo_types(c)})
    wall = {k: [] for k in progs}
    cpu = {k: [] for k in progs}
    for _ in range(rounds):
        for name, (c, m, _) in progs.items():
            t0, c0 = time.perf_counter(), time.process_time()
            jax.block_until_ready(c(m, keys))
            wall[name].append(time.perf_counter() - t0)
            cpu[name].append(time.process_time() - c0)
    out = {"plants": B, "periods": K, "rounds": rounds}
    for name, (_, _, info) in progs.items():
        out[name] = {**info, "wall_best_s": min(wall[name]), "wall_median_s": float(np.median(wall[name])),
                     "cpu_best_s": min(cpu[name]), "steps_per_s": B * K / min(wall[name]),
                     "steps_per_cpu_s": B * K / min(cpu[name])}
    out["float32_speedup_wall"] = out["float64"]["wall_best_s"] / out["float32"]["wall_best_s"]
    out["float32_speedup_cpu"] = out["float64"]["cpu_best_s"] / out["float32"]["cpu_best_s"]
    return out


def text(res: dict) -> str:
    lines = ["float32 against float64 (tool position, computed in float64 from each run's joints):"]
    for plant, r in res["nominal"].items():
        for name in ("compensated", "plain"):
            x = r[name]
            lines.append(f"  {plant:8s} {r['periods']:6d} periods, float32 {name:11s}: max {x['max_tool_diff_mm']:.2e} mm, "
                         f"RMS X Y Z {' '.join(f'{v:.1e}' for v in x['rms_tool_diff_mm'])} mm, "
                         f"max joint {x['max_joint_diff']:.1e} rad")
    for label, r in res["sampled"].items():
        lines.append(f"  {r['plants']} sampled plants, {label}: per-plant RMS tool error, relative difference to float64 "
                     f"(worst axis), max / median over the plants:")
        for name in ("compensated", "plain", "float64 moved"):
            x = r[name]
            what = f"float64, reference +{PERTURB_RAD:g} rad" if name == "float64 moved" else f"float32 {name}"
            lines.append(f"    {what:32s} {x['rms_rel_diff_max']:.2e} / {x['rms_rel_diff_median']:.2e}")
    s = res.get("speed")
    if s:
        lines.append(f"batched Monte Carlo, {s['plants']} plants x {s['periods']} periods, best of {s['rounds']} interleaved rounds:")
        for name in ("float64", "float32"):
            x = s[name]
            lines.append(f"  {name}: {x['steps_per_s']:,.0f} plant-steps/s wall, {x['steps_per_cpu_s']:,.0f} per CPU second; "
                         f"compile {x['compile_s']:.1f} s; HLO instructions by result type {x['hlo_by_type']}")
        lines.append(f"  float32 / float64: {s['float32_speedup_wall']:.2f}x wall, {s['float32_speedup_cpu']:.2f}x CPU time")
    return "\n".join(lines)


def main(argv=None) -> int:
    from experiments.runtime import errors, files, flags

    ap = argparse.ArgumentParser(prog="python -m experiments.studies.precision", description=__doc__.splitlines()[0],
                                 parents=[flags.out("out/precision"), flags.horizon("simulate")])
    ap.add_argument("--plants", type=int, default=16, help="sampled plants (default 16; 0: none)")
    ap.add_argument("--speed-plants", type=int, default=32, help="plants of the speed batch (default 32; 0: no speed part)")
    ap.add_argument("--speed-periods", type=int, default=2000, help="periods of the speed batch (default 2000)")
    ap.add_argument("--rounds", type=int, default=5, help="timed rounds per dtype (default 5)")
    args = ap.parse_args(argv)
    from experiments.runtime.session import YNN_FLAG, set_xla_flags, started, study_prog

    errors.number_flag("--horizon", args.horizon, least=0.0, most=1e5)
    for flag, v in (("--plants", args.plants), ("--speed-plants", args.speed_plants)):
        errors.int_flag(flag, v, least=0, most=4096)
    errors.positive_int("--speed-periods", args.speed_periods, most=10 ** 6)
    errors.positive_int("--rounds", args.rounds, most=1000)
    # the XLA flags of hydrojax montecarlo (its speed is measured), on one host device
    note = set_xla_flags(1, (YNN_FLAG,))
    with started(study_prog("precision"), args, config=False) as (_, out):
        print(note, flush=True)
        nominal_run, ideal_run = _runs(args.horizon)
        res = {"horizon_s": args.horizon, "xla_flags": note, "nominal": {}, "sampled": {}}
        for plant, run in (("nominal", nominal_run), ("ideal", ideal_run)):
            res["nominal"][plant] = nominal(run)
            print(f"{plant} plant done", flush=True)
        if args.plants:
            no_hys = {**MC_PLANT, "hysteresis": False}
            for flags in (MC_PLANT, no_hys):
                label = ", ".join(k.replace("_", " ") for k, on in flags.items() if on)
                res["sampled"][label] = sampled(nominal_run, args.plants, flags)
                print(f"sampled plants ({label}) done", flush=True)
        if args.speed_plants:
            res["speed"] = speed(nominal_run, args.speed_plants, args.speed_periods, args.rounds)
        print(text(res))
        files.write_json(out / "precision.json", res, with_provenance=True)
        print(f"wrote {out / 'precision.json'}")
    return 0


if __name__ == "__main__":  # the one error path of the commands
    from experiments.runtime.session import run_study

    sys.exit(run_study("precision"))
