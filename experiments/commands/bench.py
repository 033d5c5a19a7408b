"""``hydrojax bench``: speed of the simulator on the paper's task.

Measured after compilation (compile time reported apart), on the paper's 72 s circle
(73 000 control periods of 1 ms, ramp included) with the built-in arm and default gains:

  forward     one closed-loop rollout (``rollout_jit``): plant-steps/s, real-time factor, kernels
              per loop body, flops per control period (XLA cost analysis, ``period_flops``), HLO
              instructions and thunks executed per period and per innermost loop body with its
              loop-state leaves (``hlo_counts``), leaves of the rollout's ``Carry``;
  grad        value + gradient of ``tuning.losses.tracking_loss`` w.r.t. the gains over the full
              circle, nested checkpointing (``RolloutConfig.segment``): time, ratio to the forward
              rollout and to the forward loss, HLO instructions per period, XLA temporaries
              (compiled memory analysis) and the process's max RSS;
  pinocchio   the loop a user would otherwise write: Python over the periods, ``pin.aba`` plus
              numpy hydraulics (eq. 1 with hydrojax's smoothing, eq. 3, eq. 5, semi-implicit
              Euler, TDC eq. 7 with its one-sample delay and saturation). The first periods of
              the circle are run in at least 5 rounds interleaved with the JAX rollout in the same
              process (both see the same load); the ratio is reported best-vs-best and as the
              median of the per-round ratios; it is checked to agree with the JAX rollout
              (float64: max joint difference < 1e-9 rad);
  montecarlo  ``tuning.montecarlo.evaluate`` (vmapped, sharded over host devices): batches 256
              (first dtype) and 4096 on 2 host devices, 4096 also with
              ``--xla_cpu_experimental_ynn_fusion_type=``, in each dtype (horizons shorten with
              the batch: printed);
  steps       (full mode) accuracy kept by 1 substep of 1 ms semi-implicit Euler against finer
              steps and RK4;
  segments    (full mode) checkpoint segment length (0: every period's carry stored) against
              gradient time, memory and thunks per period.

float32 and float64 both (``--dtype``); a float32 rollout sums the joint positions in compensated
arithmetic (``hydrojax.rollout.compensates``), and the difference of the two is reported as the
max tool-position difference [mm] over the circle (full mode: also that of the plain float32
sums, ``RolloutConfig(compensated=False)``). Monte Carlo batches of 4096 run in either dtype with
XLA's default flags and with ``--xla_cpu_experimental_ynn_fusion_type=`` (what ``hydrojax
montecarlo`` sets): with the default flags XLA:CPU hands the batched 6-vector reductions to its
YNN library, where float32 ran slower than float64. Every part that needs its own JAX set-up (dtype, device
count, XLA flags, a fresh RSS) runs in a subprocess (``experiments.lab.bench_children``); the reference (IK of the
circle) is solved once and handed over in a .npz. Prints a table, writes DIR/bench.json (at its top
level the headline figures, ``headline``: the interleaved median speed-up against Pinocchio, the
value+grad/forward-loss ratio, the best Monte Carlo plant-steps/s per dtype).

    hydrojax bench [--short] [--out out/bench] [--dtype float32|float64|both]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from experiments.lab.bench_children import overrides
from experiments.runtime.session import YNN_FLAG

SEGMENTS = (0, 3650)  # checkpoint segment lengths of the full mode's gradient children (1000: the float64 single's)


# ------------------------------------------------------------------------------------------------
# set-up shared by the children


# ------------------------------------------------------------------------------------------------
# the Pinocchio + numpy baseline


# ------------------------------------------------------------------------------------------------
# children


# ------------------------------------------------------------------------------------------------
# parent


def _spawn(args: list, env_extra: dict | None = None):
    """Start ``python -m experiments.lab.bench_children <args>`` in a fresh process (its own XLA flags)."""
    from experiments.runtime.session import known_flag

    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    env.update(env_extra or {})
    if "XLA_FLAGS" in env:  # less the flags the installed jaxlib does not know (it would abort)
        env["XLA_FLAGS"] = " ".join(f for f in env["XLA_FLAGS"].split() if known_flag(f))
    root = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.Popen([sys.executable, "-m", "experiments.lab.bench_children", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, cwd=root)


def _collect(p, args: list) -> dict:
    stdout, stderr = p.communicate()
    lines = [ln for ln in stdout.splitlines() if ln.startswith("{")]
    if p.returncode != 0 or not lines:
        msg = (stderr.strip().splitlines() or ["?"])[-1]
        raise RuntimeError(f"bench child {args[:2]} failed (rc {p.returncode}): {msg}")
    return json.loads(lines[-1])


def _child(args: list, env_extra: dict | None = None) -> dict:
    return _collect(_spawn(args, env_extra), args)


def _hlo_line(h: dict) -> str:
    return (f"{h['instructions_per_period']:,.0f} instructions and {h['thunks_per_period']:.0f} thunks executed per period; "
            f"innermost loop bodies {h['body_instructions']} instructions, loop-state leaves {h['body_tuple_elements']}")


def _ran(res: dict, key: str, out: list):
    """The children of ``res[key]`` (a list, none if absent) that ran; for each that failed, its
    error as a line ``[key] error`` appended to ``out`` in its place."""
    for child in res.get(key, []):
        if "error" in child:
            out.append(f"[{key}] {child['error']}")
        else:
            yield child


def _table(res: dict) -> str:
    out = []
    for s in res["single"]:
        d = s["dtype"]
        out.append(f"[{d}] forward rollout, {s['periods']} periods ({s['sim_s']:.0f} s): {s['forward_s'] * 1e3:8.1f} ms "
                   f"(median {s['forward_median_s'] * 1e3:.1f}), {s['forward_steps_per_s']:,.0f} plant-steps/s, "
                   f"{s['forward_us_per_step']:.2f} us/step, real-time x{s['forward_rtf']:.0f}; compile {s['forward_compile_s']:.1f} s; "
                   f"kernels per loop body {s['kernels']['while_bodies']}, largest loop-state buffer "
                   f"{s.get('loop_max_buffer_bytes', '?')} B; " + (
                       f"{s['flops_per_period']:,.0f} flops per period (+{s['flops_invariant']:,.0f} loop-invariant)"
                       if "flops_per_period" in s else "flops per period: full mode only"))
        if "hlo" in s:
            out.append(f"[{d}] forward HLO: {_hlo_line(s['hlo'])}; Carry pytree leaves {s['carry_leaves']}")
        if "grad_s" in s:
            out.append(f"[{d}] value+grad ({s['loss']}, segment {s['segment']}): {s['grad_s']:.3f} s = "
                       f"{s['grad_ratio_forward']:.2f}x forward rollout, {s['grad_ratio_loss']:.2f}x forward loss; "
                       f"XLA temp {s['grad_xla_temp_MB']:.1f} MB; process max RSS {s['max_rss_MB']:.0f} MB; compile {s['grad_compile_s']:.1f} s")
            out.append(f"[{d}] value+grad HLO: {_hlo_line(s['grad_hlo'])}")
        if "pin_us_per_step" in s:
            out.append(f"[{d}] Pinocchio+numpy loop: {s['pin_us_per_step']:.2f} us/step (best of {len(s.get('pin_runs_s', [1]))} "
                       f"runs of {s['pin_periods']} periods, "
                       f"extrapolated {s['pin_extrapolated_full_s']:.1f} s for the circle); agreement max |dq| "
                       f"{s['pin_max_joint_diff']:.2e} rad; JAX forward is {s['speedup_vs_pinocchio']:.1f}x faster")
            out.append(f"[{d}] interleaved, {s['interleaved_rounds']} rounds: JAX {min(s['interleaved_jax_us']):.2f} us/step, "
                       f"Pinocchio {min(s['interleaved_pin_us']):.2f} us/step (best of each): "
                       f"{s['speedup_interleaved_best']:.1f}x best, {s['speedup_interleaved_median']:.1f}x median of the rounds")
    for k, v in res.get("speedup_vs_pinocchio", {}).items():
        out.append(f"speed vs Pinocchio loop [{k}]: {v:.1f}x")
    if res.get("speedup_interleaved_median") is not None:
        out.append(f"headline: forward {res['speedup_interleaved_median']:.2f}x the Pinocchio loop (median of the "
                   f"interleaved rounds)")
    if res.get("value_grad_over_forward_loss") is not None:
        out.append(f"headline: value+grad {res['value_grad_over_forward_loss']:.2f}x the forward loss (same child)")
    for d, v in (res.get("montecarlo_best_steps_per_s") or {}).items():
        if v is not None:
            out.append(f"headline: best Monte Carlo {d}: {v:,.0f} plant-steps/s")
    for key, sums in (("float32", "compensated position sums"), ("float32_plain", "plain sums")):
        if f"{key}_vs_float64_tool_mm" in res:
            out.append(f"float32 ({sums}) vs float64: max tool-position difference "
                       f"{res[f'{key}_vs_float64_tool_mm']:.4f} mm, max joint difference {res[f'{key}_vs_float64_joint']:.2e} rad")
    for g in _ran(res, "segments", out):
        ratio = f" = {g['grad_ratio_loss']:.2f}x forward loss" if "grad_ratio_loss" in g else ""
        out.append(f"[{g['dtype']}] grad, segment {g['segment']:5d}: {g['grad_s']:.3f} s{ratio}, XLA temp {g['grad_xla_temp_MB']:.1f} MB, "
                   f"{'max RSS of ' + g['rss_of'] if 'rss_of' in g else 'fresh-process max RSS'} {g['max_rss_MB']:.0f} MB, "
                   f"compile {g['grad_compile_s']:.0f} s, "
                   f"{g['hlo']['thunks_per_period']:.0f} thunks per period")
    for m in _ran(res, "montecarlo", out):
        flags = m["xla_flags"] or "default flags"
        for r in m["rows"]:
            out.append(f"[{m['dtype']}] Monte Carlo {m['devices']} dev, {flags:45s} batch {r['batch']:5d} x {r['periods']:5d} periods: "
                       f"{r['steps_per_s']:>13,.0f} plant-steps/s (first call {r['first_call_s']:.1f} s)")
    st = res.get("steps")
    if st:
        out.append(f"integration step, first {st['seconds']:.0f} s, against {st['reference']}:")
        for r in st["rows"]:
            out.append(f"   {r['integrator']:20s} x{r['substeps']:2d} (dt {r['dt_ms']:.2f} ms): max |dq| {r['max_joint_diff_rad']:.2e} rad, "
                       f"max tool diff {r['max_tool_diff_mm']:.4f} mm, {r['us_per_period']:.2f} us/period")
    return "\n".join(out)


def headline(res: dict) -> dict:
    """The bench's headline figures, each from one run of this bench (none typed in):
    ``speedup_interleaved_median`` (and ``_best``): the float64 JAX rollout against the Pinocchio
    loop, the median (best) of the per-round ratios of the interleaved rounds in one child;
    ``value_grad_over_forward_loss``: value+grad of the loss over the forward loss, float64, both
    timed in the same child (None where the mode ran no value+grad, e.g. ``--short``);
    ``montecarlo_best_steps_per_s``: {dtype: the best plant-steps/s of any Monte Carlo row of that
    dtype, any devices and flags} (None for a dtype none of whose children ran)."""
    pin = next((s for s in res["single"] if "speedup_interleaved_median" in s), None)
    s64 = next((s for s in res["single"] if s["dtype"] == "float64" and "grad_ratio_loss" in s), None)
    best = {}
    for m in res.get("montecarlo", []):
        if "rows" in m and "dtype" in m:
            rates = [r["steps_per_s"] for r in m["rows"]]
            best[m["dtype"]] = max([best.get(m["dtype"]) or 0.0, *rates])
    dtypes = sorted({s["dtype"] for s in res["single"]} | set(best))
    return {"speedup_interleaved_median": pin["speedup_interleaved_median"] if pin else None,
            "speedup_interleaved_best": pin["speedup_interleaved_best"] if pin else None,
            "value_grad_over_forward_loss": s64["grad_ratio_loss"] if s64 else None,
            "montecarlo_best_steps_per_s": {d: best.get(d) for d in dtypes}}


def main(argv=None) -> int:
    from experiments.runtime import errors, flags

    ap = argparse.ArgumentParser(prog="hydrojax bench", description=__doc__.splitlines()[0],
                                 epilog=errors.exit_help(None),
                                 parents=[flags.out("out/bench")])
    ap.add_argument("--short", action="store_true", help="quick mode (under a minute on 2 cores, most of it compiling): "
                    "short horizons, one small Monte Carlo batch, no value+grad, no flop count")
    ap.add_argument("--dtype", default="both", choices=("float32", "float64", "both"))
    ap.add_argument("--repeat", type=int, default=None, help="timed repeats per measurement (best reported)")
    args = ap.parse_args(argv)
    errors.positive_int("--repeat", args.repeat, most=1000)
    from experiments.runtime.session import prepare

    with prepare("bench", args, build_run=False, config=False) as p:
        out = p.out  # the children build their own runs
        return _run(args, out)


def _run(args, out: Path) -> int:
    from experiments.runtime import files

    t_start = time.perf_counter()
    short = args.short
    repeat = args.repeat or (2 if short else 3)
    dtypes = ["float64", "float32"] if args.dtype == "both" else [args.dtype]


    import numpy as np

    from experiments.runtime import build, config

    seconds = 0.2 if short else None  # short: 0.2 s swept + the ramp (1.2 s, 1200 periods)
    ov = overrides(seconds)
    run = build.build(config.load(overrides=ov))
    cache = out / "reference.npz"
    files.save_npz(cache, t=np.asarray(run.ref.t), p_d=np.asarray(run.ref.p_d), R_d=np.asarray(run.ref.R_d),
             q_d=np.asarray(run.ref.q_d), overrides=json.dumps(ov))
    K = run.ref.q_d.shape[0] - 1
    print(f"task: circle r = {run.task.radius * 1e3:g} mm at {run.task.speed:g} deg/s, {K} periods of "
          f"{run.rcfg.L * 1e3:g} ms, plant {run.rcfg.plant}; reference (IK) {run.setup_s:.1f} s; "
          f"{os.cpu_count()} CPUs", flush=True)
    res = {"short": short, "periods": K, "plant": str(run.rcfg.plant), "cpus": os.cpu_count(), "single": []}
    c = str(cache)
    segment = 0 if short else 1000  # short: 1200 periods, plain reverse mode
    pin_periods = 200 if short else 5000
    # Monte Carlo runs (dtype, devices, XLA flags, batches): every program is a compile of ~25 s
    # CPU, most of the child's time, so the full mode keeps a few, all on 2 devices: batches 256
    # and 4096 in the first dtype, 4096 in the other, and 4096 with the YNN flag off in each (the
    # dtypes compared under the same flags: with YNN on, float32 ran slower than float64)
    if short:
        mc_runs = [(dtypes[0], 2, "", [8])]  # one program
    else:
        mc_runs = [(dtypes[0], 2, "", [256, 4096])] + [(d, 2, "", [4096]) for d in dtypes[1:]]
        mc_runs += [(d, 2, YNN_FLAG, [4096]) for d in dtypes]
    jobs = []  # (kind, args, extra env)
    for d in dtypes:
        # value+grad in float64 (the dtype of tuning), full mode (its compile alone is > 15 s);
        # flops per period in full mode, one dtype (compiling the period alone: ~14 s CPU)
        kw = {"segment": segment, "pin_periods": pin_periods, "grad": not short and d == "float64",
              "flops": not short and d == dtypes[0],  # the same program in either dtype: counted once
              "plain": not short and d == "float32" and len(dtypes) == 2}  # plain float32 sums, compared
        jobs.append(("single", ["--child", "single", "--cache", c, "--dtype", d, "--out", str(out), "--repeat",
                                str(repeat), "--arg", json.dumps(kw)], {}))
    if not short:
        for S in SEGMENTS:
            jobs.append(("segments", ["--child", "grad", "--cache", c, "--dtype", "float64", "--repeat", "2",
                                      "--arg", json.dumps({"segment": S})], {}))
    for d, nd, fl, batches in mc_runs:
        # horizons shorten with the batch (printed per row); the short mode: 50 periods
        horizons = [50] if short else [max(250, min(5000, 32000 // B)) for B in batches]
        flags = " ".join(x for x in (fl, f"--xla_force_host_platform_device_count={nd}" if nd > 1 else "") if x)
        jobs.append(("montecarlo", ["--child", "mc", "--cache", c, "--dtype", d, "--repeat", str(repeat), "--arg",
                                    json.dumps({"batches": batches, "horizons": horizons})], {"XLA_FLAGS": flags}))
    if not short:
        jobs.append(("steps", ["--child", "steps", "--cache", c, "--arg", json.dumps({"seconds": 10.0})], {}))
    res.update(segments=[], montecarlo=[])
    # short mode: every child at once (timings are then only indicative); full: one after the other,
    # except the integration-step child (accuracy; its times per period are then indicative),
    # which runs beside the others from the start
    procs = [_spawn(a, e) if short or kind == "steps" else None for kind, a, e in jobs]
    for (kind, a, e), p in zip(jobs, procs):
        t_child = time.perf_counter()
        try:
            r = _collect(p, a) if p is not None else _child(a, e)
        except RuntimeError as err:
            if kind == "single":
                raise
            r = {"error": str(err), "args": a, "xla_flags": e.get("XLA_FLAGS", "")}
        # wall time of the child from its start (one started with the others: from the common start)
        r["child_wall_s"] = time.perf_counter() - (t_start if p is not None else t_child)
        if kind == "steps":
            res["steps"] = r
        else:
            res[kind].append(r)
        print(_table({"single": [r] if kind == "single" else [], kind: [r]}) if kind != "steps" else "", flush=True)
    pin = [s for s in res["single"] if "pin_us_per_step" in s]
    if pin:
        res["speedup_vs_pinocchio"] = {s["dtype"]: pin[0]["pin_us_per_step"] / s["forward_us_per_step"] for s in res["single"]}
    if len(dtypes) == 2:
        a, b = (np.load(out / f"traj_{d}.npz") for d in dtypes)
        res["float32_vs_float64_tool_mm"] = float(np.max(np.linalg.norm(a["p"] - b["p"], axis=1)) * 1e3)
        res["float32_vs_float64_joint"] = float(np.max(np.abs(a["q"] - b["q"])))
        if (out / "traj_float32_plain.npz").exists() and not short:
            c = np.load(out / "traj_float32_plain.npz")
            res["float32_plain_vs_float64_tool_mm"] = float(np.max(np.linalg.norm(c["p"] - a["p"], axis=1)) * 1e3)
            res["float32_plain_vs_float64_joint"] = float(np.max(np.abs(c["q"] - a["q"])))
    ok = [r["steps_per_s"] for m in res["montecarlo"] if "rows" in m and m["devices"] == 2 for r in m["rows"]]
    res["montecarlo_best_2dev_steps_per_s"] = max(ok) if ok else None
    s64 = next((s for s in res["single"] if s["dtype"] == "float64" and "grad_s" in s), None)
    loss64 = s64["loss_s"] if s64 else None
    if s64 and not short:  # the single's value+grad is the row of its segment length
        res["segments"].append({"dtype": "float64", "segment": s64["segment"], "periods": s64["periods"],
                                "grad_s": s64["grad_s"], "grad_median_s": s64["grad_median_s"],
                                "grad_compile_s": s64["grad_compile_s"], "grad_xla_temp_MB": s64["grad_xla_temp_MB"],
                                "max_rss_MB": s64["max_rss_MB"], "rss_of": "the float64 single child", "hlo": s64["grad_hlo"]})
        res["segments"].sort(key=lambda g: g.get("segment", -1))
    for g in res["segments"]:
        if "grad_s" in g and loss64:  # the forward loss of the float64 single child, same run
            g["grad_ratio_loss"] = g["grad_s"] / loss64
    res.update(headline(res))
    res["bench_s"] = time.perf_counter() - t_start
    print("\n" + _table(res))
    files.write_json(out / "bench.json", res, with_provenance=True)
    print(f"\nwrote {out / 'bench.json'} ({res['bench_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
