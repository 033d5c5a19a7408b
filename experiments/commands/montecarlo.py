"""``hydrojax montecarlo``: robustness of gain sets over N sampled plants.

Draws N plants from the [montecarlo] uncertainty of the config (payload, supply pressure, bulk
modulus, line volume, valve coefficient, leakage, friction, dead zone, hysteresis, encoder noise;
``tuning.plants``), runs every gain set on all of them, vmapped and jit-compiled in chunks and
sharded over every JAX device (``jax.sharding``, 1-D mesh 'plants'), and writes per-plant Table-1
errors and their summaries to DIR/results.json with PNG figures (error CDFs per axis side by side,
error against each uncertain parameter). Gain sets: the default (Chang & Jung) gains and every
``--gains`` / ``--compare`` file. It evaluates gain sets and does not tune them: ``hydrojax tune``
is the robust tuning.

Devices: on CPU the command splits the machine into one XLA host device per core it may use
(``--host-devices K`` to choose K; it sets ``--xla_force_host_platform_device_count``), because one
XLA CPU device runs a batch on one core; several hosts: ``--distributed`` with
``--coordinator HOST:PORT --num-processes P --process-id I`` on every host (docs/usage.md).
XLA_FLAGS must be set before JAX is imported, so this command sets them itself
(``--xla_cpu_experimental_ynn_fusion_type=`` removes the vmap throughput cliff at batch >= 32 on
CPU) unless the user has set XLA_FLAGS.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

DISTRIBUTED_TIMEOUT_S = 300  # [s] how long a process waits for the others to join
# the --distributed flags: (flag, attribute of the parsed args, keyword of jax.distributed.initialize)
DISTRIBUTED_FLAGS = (("--coordinator", "coordinator", "coordinator_address"),
                     ("--num-processes", "num_processes", "num_processes"),
                     ("--process-id", "process_id", "process_id"))


def _check_distributed_flags(args) -> None:
    """--coordinator HOST:PORT, --num-processes P >= 1 and 0 <= --process-id < P, only with
    --distributed (a clear error before anything waits for the other processes)."""
    from experiments.runtime import errors

    given = [flag for flag, attr, _ in DISTRIBUTED_FLAGS if getattr(args, attr) is not None]
    if given and not args.distributed:
        raise errors.UserError(f"{', '.join(given)}: only with --distributed")
    if args.coordinator is not None:
        host, _, port = args.coordinator.rpartition(":")
        ok = bool(host) and port.isdigit() and 1 <= int(port) <= 65535
        errors.check_flag("--coordinator", args.coordinator, ok, what="must be HOST:PORT (port 1-65535)")
    errors.positive_int("--num-processes", args.num_processes)
    if args.process_id is not None:
        ok = args.process_id >= 0 and (args.num_processes is None or args.process_id < args.num_processes)
        errors.check_flag("--process-id", args.process_id, ok,
                          what="must be an integer >= 0 and below --num-processes")


def _init_distributed(jax, args) -> None:
    """``jax.distributed.initialize`` with the flags given (the rest detected by JAX, e.g. under
    SLURM); its refusals become one clear line. A coordinator that never answers ends the process
    after the timeout with JAX's own abort (raised in C++, it cannot be caught here)."""
    from experiments.runtime import errors

    kw = {key: getattr(args, attr) for _, attr, key in DISTRIBUTED_FLAGS if getattr(args, attr) is not None}
    where = f"coordinator {args.coordinator}" if args.coordinator else "the cluster's coordinator"
    print(f"montecarlo: process {args.process_id if args.process_id is not None else '?'} of "
          f"{args.num_processes or '?'} joining {where} (waits up to {DISTRIBUTED_TIMEOUT_S} s for the others, then stops)",
          file=sys.stderr, flush=True)
    try:
        jax.distributed.initialize(**kw, initialization_timeout=DISTRIBUTED_TIMEOUT_S)
    except (ValueError, RuntimeError) as err:  # XlaRuntimeError is a RuntimeError
        text = " ".join(str(err).split())[:300]
        raise errors.UserError(f"--distributed: {text} (give --coordinator HOST:PORT, --num-processes and "
                               f"--process-id unless the cluster provides them)") from None


def _label(path: str, used: set) -> str:
    p = Path(path)
    label = p.parent.name if p.stem == "gains" and p.parent.name else p.stem
    label = label[len("gains_"):] if label.startswith("gains_") and len(label) > 6 else label
    base, i = label, 2
    while label in used:
        label, i = f"{base}-{i}", i + 1
    used.add(label)
    return label


def main(argv=None) -> int:
    from experiments.runtime import errors, flags

    ap = argparse.ArgumentParser(prog="hydrojax montecarlo", description=__doc__.splitlines()[0],
                                 epilog=errors.exit_help("a gain set diverged on every plant (some plants "
                                                         "diverging is a result: diverged_fraction)"),
                                 parents=[flags.config("TOML config; its [montecarlo] section sets the uncertainty (docs/usage.md in the repository)"), flags.out("out/montecarlo"), flags.no_figures()])
    ap.add_argument("--gains", action="append", default=[], help="gains.json to evaluate (repeatable)")
    ap.add_argument("--compare", nargs="+", default=[], metavar="GAINS", help="more gains.json files to compare")
    ap.add_argument("--no-default", action="store_true", help="leave out the default (Chang & Jung) gains")
    ap.add_argument("--n", type=int, help="number of plants (default [montecarlo] n = 1024)")
    ap.add_argument("--seed", type=int, help="seed of the evaluation sample (default [montecarlo] seed)")
    ap.add_argument("--chunk", type=int, help="plants per device per compiled call (default [montecarlo] chunk = 128)")
    ap.add_argument("--horizon", type=float, help="[s] simulate only the first SECONDS of the circle")
    ap.add_argument("--dtype", choices=("float64", "float32"),
                    help="precision of the plants' closed loop (default [montecarlo] dtype = float64); float32: "
                         "the compensated float32 rollout (faster at large batches); sampling, the reference and "
                         "the stability certificate stay float64")
    ap.add_argument("--float32", action="store_true", help="the same as --dtype float32")
    ap.add_argument("--host-devices", type=int,
                    help="split the CPU into this many XLA host devices (default: one per available core)")
    ap.add_argument("--devices", type=int, help="use only the first this-many devices (default all)")
    ap.add_argument("--distributed", action="store_true", help="one of several processes (hosts) sharing the plants through jax.distributed; process 0 writes the files")
    ap.add_argument("--coordinator", help="jax.distributed coordinator address HOST:PORT")
    ap.add_argument("--num-processes", type=int)
    ap.add_argument("--process-id", type=int)
    ap.add_argument("--no-certificate", action="store_true",
                    help="skip each plant's stability certificate (worst spectral radius along the task)")
    args = ap.parse_args(argv)

    errors.positive_int("--host-devices", args.host_devices, most=4096)
    errors.positive_int("--devices", args.devices)
    _check_distributed_flags(args)
    from experiments.runtime.session import YNN_FLAG, set_xla_flags

    note = set_xla_flags(args.host_devices, (YNN_FLAG,))
    import jax

    if args.distributed:
        _init_distributed(jax, args)

    from experiments.runtime.session import prepare

    # flags go through the checks of the config keys they override
    if args.float32 and args.dtype == "float64":
        raise errors.UserError("--float32 and --dtype float64: give one of them")
    given = {"n": args.n, "seed": args.seed, "chunk": args.chunk, "horizon": args.horizon,
             "dtype": "float32" if args.float32 else args.dtype}
    overrides = {"montecarlo": {k: v for k, v in given.items() if v is not None}}
    f32 = lambda cfg: cfg["montecarlo"]["dtype"] == "float32"  # noqa: E731
    main_proc = jax.process_index() == 0
    # float64 on either way: a float32 study samples, solves the reference and certifies in
    # float64 and runs only the plants' closed loop in float32 (``_run``)
    with prepare("montecarlo", args, cut=False, inputs=lambda cfg, out, model: _inputs(args, cfg, model),
                 float64=True, overrides=overrides if overrides["montecarlo"] else None,
                 flags={f"montecarlo.{k}": f"--{k}" for k in given}, lock=main_proc) as p:
        say = (lambda *a, **k: print(*a, **k, flush=True)) if main_proc else (lambda *a, **k: None)
        from tuning import plants

        spec = plants.parse_spec(p.cfg["montecarlo"]["params"])
        return _run(args, p, note, spec, f32(p.cfg), say, main_proc)


def _inputs(args, cfg: dict, model):
    """``prepare``'s inputs of montecarlo, every one checked before the reference's inverse
    kinematics (the first computation): --devices against those there are, the uncertainty,
    the memory of the sample, the gain files (``--gains``, ``--compare``: label -> ``Gains``,
    the default gains added after the build unless --no-default); the config with the task cut
    to [montecarlo] horizon (``_shorten``). Returns (cfg, gain files)."""
    import jax

    from experiments.runtime import config, errors, gains_io
    from tuning import plants

    if args.devices is not None and args.devices > len(jax.devices()):
        raise errors.UserError(f"--devices: {args.devices} asked for, {len(jax.devices())} available "
                               f"(--host-devices K splits the CPU into K)")
    spec = plants.parse_spec(cfg["montecarlo"]["params"])
    study = config.make(cfg, "montecarlo")  # tuning.montecarlo.StudyConfig
    names = model.body.joint_names
    errors.check_memory(montecarlo_bytes(study.n, len(names), spec), f"montecarlo.n ({study.n:,} plants)",
                        "sample fewer plants (--n) and run several seeds")
    files, used = {}, set() if args.no_default else {"default"}
    for flag, paths in (("--gains", args.gains), ("--compare", args.compare)):
        for path in paths:
            with errors.user_errors(flag):
                files[_label(path, used)] = gains_io.load_gains(path, len(names), cfg["controller"]["L"], joint_names=names)
    if args.no_default and not files:
        raise errors.UserError("--no-default: no gain set left to evaluate (give --gains or --compare)")
    return _shorten(cfg, study.horizon), files


def montecarlo_bytes(N: int, n: int, spec) -> int:
    """[bytes] rough size of the host and device arrays of N sampled plants: the draws and the
    batched model leaves (one number per plant, or n with per-joint leaves, per uncertain
    parameter; twice: host and device, and the sampler's power-of-two bucket), the noise keys
    and the per-plant results."""
    per = sum(n if d.per_joint else 1 for d in spec.dists) + 1
    return int(N) * 8 * (4 * per * 2 + 2 + 16)


def _run(args, p, note, spec, f32, say, main_proc) -> int:
    import jax
    import numpy as np

    from experiments.runtime import build, config, errors
    from tuning import interrupt, plants
    from tuning import montecarlo as mc

    cfg, out, run, files = p.cfg, p.out, p.run, p.gains
    study = config.make(cfg, "montecarlo")  # tuning.montecarlo.StudyConfig
    n_plants, seed, chunk_per_device, horizon = study.n, study.seed, study.chunk, study.horizon
    gain_sets = ({} if args.no_default else {"default": run.gains}) | files
    K = run.ref.q_d.shape[0] - 1
    if horizon > 0:
        K = min(K, int(round(horizon / run.rcfg.L)))
    q_d, p_d = run.ref.q_d[: K + 1], run.ref.p_d[: K + 1]
    ff = None if run.ref.ff is None else run.ref.ff[:K]  # the nominal plant's feed-forward basis ('model')
    rcfg = build.study_rcfg(run.rcfg, cfg)
    opts = rcfg.plant
    devices = jax.devices()[: args.devices] if args.devices else jax.devices()
    mesh = plants.device_mesh(devices) if len(devices) > 1 else None
    chunk = chunk_per_device * len(devices)
    say(note)
    say(f"montecarlo: {n_plants} plants, seed {seed}, {K} control periods ({K * rcfg.L:g} s of the circle), "
        f"{'float32 (closed loop)' if f32 else 'float64'}, plant {opts}, {len(devices)} device(s) "
        f"[{devices[0].platform}] over {jax.process_count()} process(es), chunk {chunk}")
    say("uncertain: " + ", ".join(f"{d.name} {d.kind}{d.args}{' per joint' if d.per_joint else ''}" for d in spec.dists))

    key = jax.random.PRNGKey(seed)
    factors, models, axes, keys = plants.sample(run.model, spec, key, N=n_plants, dtype=q_d.dtype)
    # the closed loop in the study's dtype: the float64 plants, reference and noise rounded to
    # float32 (so plant i is the float64 study's plant i); the certificate stays float64
    loop_dtype = np.float32 if f32 else np.float64
    loop_models, loop_q_d, loop_p_d, loop_ff = mc.cast((models, q_d, p_d, ff), loop_dtype)

    results = {}
    # Ctrl-C at any moment (under interrupt.watching(): the first one only sets a flag, except inside
    # an abortable() computation, which it abandons): the plants finished so far are written.
    # stopped: {"gain_set", "plants_done", "during"} once a Ctrl-C came
    stopped = None
    with interrupt.watching():
        for label, gains in gain_sets.items():
            t0 = time.perf_counter()

            def progress(done, total, dt, label=label):
                say(f"  [{label}] {done}/{total} plants, chunk {dt:.2f} s, elapsed {time.perf_counter() - t0:.1f} s")

            res = mc.evaluate(loop_models, axes, mc.cast(gains, loop_dtype), loop_q_d, loop_p_d, rcfg, keys,
                              chunk=chunk, mesh=mesh, noise=study.encoder_noise, progress=progress, ff=loop_ff)
            if res["interrupted"] or interrupt.requested():  # during the evaluation, or after its last plant
                stopped = {"gain_set": label, "plants_done": res["plants_done"],
                           "during": "evaluation" if res["interrupted"] else "after the evaluation"}
                if res["plants_done"] == 0:
                    break
            wall = time.perf_counter() - t0
            summary = mc.summarise(res, run.model.body.joint_names, rcfg.e_guard)
            if not args.no_certificate and stopped is None:
                t1 = time.perf_counter()
                try:
                    with interrupt.abortable():  # a Ctrl-C drops the certificate, not the plants
                        rho = mc.plants_rho_max(models, axes, gains, q_d, rcfg, 16)
                except KeyboardInterrupt:
                    stopped = {"gain_set": label, "plants_done": res["plants_done"], "during": "certificate"}
                else:
                    res["rho_max"] = rho
                    summary["certified_stable_fraction"] = float(np.mean(res["rho_max"] < 1.0))
                    summary["rho_max"] = {"median": float(np.median(res["rho_max"])),
                                          "worst": float(np.max(res["rho_max"]))}
                    say(f"  [{label}] stability certificate of every plant (16 points each): "
                        f"{time.perf_counter() - t1:.1f} s, {summary['certified_stable_fraction']:.3f} certified stable")
            steps = res["plants_done"] * K * rcfg.plant.substeps
            later = n_plants - res["chunk"]
            rate = later * K * rcfg.plant.substeps / res["run_s"] if later > 0 and res["run_s"] > 0 else None
            results[label] = {"res": res, "summary": summary, "wall_s": wall,
                              "compile_and_first_chunk_s": res["compile_s"], "plant_steps": steps,
                              "plant_steps_per_s": steps / wall, "plant_steps_per_s_after_compile": rate}
            say(f"[{label}] {wall:.1f} s wall ({steps / wall / 1e6:.3f} M plant-steps/s overall"
                + (f", {rate / 1e6:.3f} M/s after the first chunk" if rate else "") + ")")
            if stopped is None and interrupt.requested():  # a Ctrl-C during the bookkeeping above
                stopped = {"gain_set": label, "plants_done": res["plants_done"], "during": "summary"}
            if stopped:
                break
        if results:
            say(_table(results))
        if not main_proc:
            return 0
        written = _write(args, out, results, gain_sets, factors, spec, stopped, run, rcfg, opts, devices, chunk,
                         n_plants, seed, K, f32, study, cfg, say)
        late = stopped is None and interrupt.requested()  # while writing: results.json is whole and complete
    say("wrote " + ", ".join(written))
    if late:
        raise errors.Interrupted(f"every plant evaluated, results in {out / 'results.json'}; "
                                 + ("the figures were left out" if not args.no_figures else "nothing left out"))
    if stopped is not None:
        what = {"evaluation": "evaluated", "after the evaluation": "evaluated",
                "certificate": "evaluated (their stability certificate was skipped)", "summary": "evaluated"}[stopped["during"]]
        left = [g for g in gain_sets if g not in results]
        raise errors.Interrupted(f"{stopped['plants_done']} of {n_plants} plants of gain set {stopped['gain_set']!r} "
                                 f"{what}" + (f", gain set(s) {', '.join(map(repr, left))} not evaluated" if left else "")
                                 + f"; partial results in {out / 'results.json'} (run again to complete)")
    all_diverged = [label for label, r in results.items() if r["res"]["diverged"].size and r["res"]["diverged"].all()]
    if all_diverged:
        say(f"gain set(s) {', '.join(all_diverged)} diverged on every plant")
        return errors.EXIT_DIVERGED
    return 0


def _write(args, out, results, gain_sets, factors, spec, stopped, run, rcfg, opts, devices, chunk, n_plants, seed, K,
           f32, study, cfg, say) -> list:
    """results.json (atomic, strict) and the figures of the gain sets evaluated so far; the written
    paths. A Ctrl-C during the figures leaves them out (results.json is written first)."""
    import jax
    import numpy as np

    from experiments.runtime import gains_io, files
    from hydrojax.rollout import describe_trip
    from tuning import interrupt, plants

    doc = {
        "plants": n_plants, "seed": seed, "periods": K, "horizon_s": K * rcfg.L, "dtype": "float32" if f32 else "float64",
        "devices": len(devices), "processes": jax.process_count(), "platform": devices[0].platform,
        "xla_flags": os.environ.get("XLA_FLAGS", ""), "chunk": chunk, "plant": vars(opts),
        "controller": rcfg.controller, "L_s": rcfg.L, "encoder_noise": study.encoder_noise,
        "uncertainty": {d.name: {"dist": d.kind, "args": list(d.args), "per_joint": d.per_joint,
                                 "unit": plants.UNITS.get(d.name, "factor on nominal")} for d in spec.dists},
        "samples": {k: np.asarray(v).tolist() for k, v in factors.items()},
        "gain_sets": {},
        "config": cfg,
        "interrupted": None if stopped is None else {
            "gain_set": stopped["gain_set"], "plants_done": stopped["plants_done"],
            "not_evaluated": [g for g in gain_sets if g not in results], "during": stopped["during"]},
    }
    for label, r in results.items():
        res = r["res"]
        doc["gain_sets"][label] = {
            "plants_done": res["plants_done"],
            "gains": gains_io.gains_to_json(gain_sets[label], rcfg.L, run.model.body.joint_names, feedforward=rcfg.feedforward),
            "summary": r["summary"],
            "timing": {"wall_s": r["wall_s"], "compile_and_first_chunk_s": r["compile_and_first_chunk_s"],
                       "plant_steps": r["plant_steps"], "plant_steps_per_s": r["plant_steps_per_s"],
                       "plant_steps_per_s_after_compile": r["plant_steps_per_s_after_compile"]},
            "per_plant": {
                "rms_mm": _nan_list(res["rms"]), "max_mm": _nan_list(res["max"]),
                "saturated_periods": res["saturated"].tolist(), "diverged": res["diverged"].tolist(),
                "diverged_at_s": [None if not d else float(k) * rcfg.L for d, k in zip(res["diverged"], res["diverged_at"])],
                "diverged_by": [describe_trip(t, run.model.body.joint_names) for t in res["tripped"]],
                "behaviour": res.get("behaviour"),
                "rho_max": None if "rho_max" not in res else np.asarray(res["rho_max"]).tolist(),
                "joint_max": _nan_list(res["joint_max"]),
            },
        }
    files.write_json(out / "results.json", doc, indent=1, with_provenance=True)
    written = [str(out / "results.json")]
    if not args.no_figures and results and not interrupt.requested():
        try:
            with interrupt.abortable():
                written += _figures(out, results, factors, spec)
        except KeyboardInterrupt:
            say("figures left out (Ctrl-C)")
    return written


def _nan_list(a):
    return [[None if not math.isfinite(x) else float(x) for x in row] for row in a.tolist()]


def _shorten(cfg: dict, horizon: float) -> dict:
    """The config with the circle cut to about ``horizon`` s (IK solved only that far; the
    reference is then truncated exactly). 0: unchanged."""
    if horizon <= 0:
        return cfg
    from hydrojax.task import CircleTask, revolutions_for

    t = cfg["task"]
    if horizon >= CircleTask(speed=t["speed"], revolutions=t["revolutions"], ramp=t["ramp"]).duration:
        return cfg
    rev = max(revolutions_for(max(horizon + 0.01, t["ramp"] / 2 + 1e-3), t["speed"], t["ramp"]), 1e-4)
    return {**cfg, "task": {**t, "revolutions": rev}}


def _table(results: dict) -> str:
    labels = list(results)
    w = max(14, *(len(x) for x in labels))
    head = f"{'over plants':<26}" + "".join(f" | {x:>{w}}" for x in labels)
    lines = [head, "-" * len(head)]
    fmt = lambda v: f"{v:>{w}.4f}" if v is not None else f"{'-':>{w}}"
    for stat, axes in (("rms", ("x", "y", "z", "3d")), ("max", ("x", "y", "z", "any"))):
        for a in axes:
            for q in ("mean", "median", "p95", "p99", "worst"):
                row = f"{stat.upper()} {a.upper() if len(a) == 1 else a} {q} [mm]".ljust(26)
                row += "".join(" | " + fmt(results[x]["summary"][stat][a][q]) for x in labels)
                lines.append(row)
    for key, name in (("frac_max_under_1mm", "max < 1 mm (fraction)"), ("frac_max_under_2mm", "max < 2 mm (fraction)"),
                      ("diverged_fraction", "diverged (fraction)"), ("limit_cycle_fraction", "limit cycle (fraction)"),
                      ("saturated_periods_mean", "saturated periods (mean)"),
                      ("certified_stable_fraction", "certified stable (fraction)"),
                      ("guard_use_worst", "worst joint error / guard")):
        lines.append(name.ljust(26) + "".join(" | " + fmt(results[x]["summary"].get(key)) for x in labels))
    for x in labels:
        for why, count in results[x]["summary"].get("diverged_by", {}).items():
            lines.append(f"[{x}] {count} plant(s) diverged by the {why} guard")
    return "\n".join(lines)


def _figures(out: Path, results: dict, factors: dict, spec) -> list:
    from experiments.runtime import figures

    per_plant = {label: res["res"] for label, res in results.items()}
    written = [figures.error_cdf(per_plant, out / "error_cdf.png")]
    if spec.dists:
        written.append(figures.error_vs_params(per_plant, {d.name: factors[d.name] for d in spec.dists},
                                               out / "error_vs_params.png"))
    return written


if __name__ == "__main__":  # the same error path as ``hydrojax montecarlo``
    from experiments.commands.cli import run_command

    sys.exit(run_command("montecarlo", sys.argv[1:]))
