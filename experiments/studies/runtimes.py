"""Two JAX installs side by side: the same measurements in each, interleaved in one run.

XLA:CPU's thunk runtime (the default since jaxlib 0.4.32) runs a scan's body as one small kernel
per instruction group, and its per-kernel cost is most of a control period here (PERF-NOTES,
round 5: 116 thunks of ~36 ns). jaxlib up to 0.6.2 can still be told to use the older runtime,
``--xla_cpu_use_thunk_runtime=false``, which compiles a loop body into one function. This study
runs the measurements below with each interpreter given by ``--python`` (a venv's python with its
own jax, this checkout on its path), alternating the interpreters round by round (A B, B A, ...),
each child a fresh process, and reports per quantity the median over the rounds of each and of
the per-round ratios A/B (the rounds alternate so that both see the same load):

  single     ``experiments.lab.bench_children`` child ``single``, float64, the paper's plant on ``--seconds`` of
             the circle: forward rollout (µs per period, compile), the forward loss, value+grad
             of the loss (reverse mode, ``--segment``) and their compiles;
  mc         ``experiments.lab.bench_children`` child ``mc`` in float64 and float32 on 2 host devices:
             ``tuning.montecarlo.evaluate`` plant-steps/s per batch (``--batches``);
  objective  the default ``hydrojax tune``'s robust objective (``--config``, default config):
             its parts built as the command builds them, ``tuning.grad.value_and_grad_parts``;
             the first call (compilation of every part, plus one run) and the median of
             ``--repeat`` later calls (one L-BFGS evaluation), the child's peak RSS.

Each interpreter's XLA flags: ``--flags PYTHON=FLAGS`` (default: none for a jax that has no
``--xla_cpu_use_thunk_runtime``, else that flag off; the Monte Carlo children add the device count
and, where the jax knows it, ``--xla_cpu_experimental_ynn_fusion_type=`` as ``hydrojax montecarlo``
does). Prints a table, writes ``--out``/runtimes.json with every child's numbers and the load
averages at each child's start.

    python -m experiments.studies.runtimes --python /venv-new/bin/python --python /venv-old/bin/python
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

from experiments.runtime.session import YNN_FLAG

ROOT = Path(__file__).resolve().parents[2]
THUNK_OFF = "--xla_cpu_use_thunk_runtime=false"


def child_objective(config: str | None, repeat: int) -> dict:
    """First call and later calls of the tune's objective (value and gradient of every part)."""
    import jax

    jax.config.update("jax_enable_x64", True)
    from experiments.runtime import build, config as config_mod
    from experiments.lab.hlo import peak_rss_mb
    from tuning import grad, objective, params, robust

    t0 = time.perf_counter()
    cfg = config_mod.load(config)
    run = build.build(cfg)
    tcfg = cfg["tuning"]
    bounds = build.make_bounds(tcfg, run.gains)
    opt_cfg = config_mod.make(cfg, "tuning")
    weights = config_mod.make(cfg, "tuning.weights")
    loss_fn, horizon = objective.nominal_loss(run.model, run.ref, run.rcfg, bounds, weights, **build.horizon(tcfg))
    spec, mrcfg = build.montecarlo_setup(run, cfg)
    parts, _ = objective.robust_terms(run.model, run.ref, run.rcfg, gains0=run.gains, bounds=bounds, weights=weights, nominal=loss_fn, uncertainty=spec, plant_rcfg=mrcfg,
                                      rc=config_mod.make(cfg, "tuning.robust"), skip_s=tcfg["skip_s"])
    fn, _ = grad.value_and_grad_parts(parts, robust.combine, opt_cfg.mode)
    theta0 = params.from_gains(run.gains, bounds)
    setup_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    (loss, _), g = fn(theta0)
    jax.block_until_ready(g)
    first_s = time.perf_counter() - t0
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(theta0))
        ts.append(time.perf_counter() - t0)
    return {"parts": sorted(parts), "periods": run.ref.q_d.shape[0] - 1, "setup_s": setup_s, "first_call_s": first_s,
            "eval_s": min(ts), "eval_median_s": statistics.median(ts), "loss": float(loss), "max_rss_MB": peak_rss_mb()}


def _has_flag(python: str, flag: str) -> bool:
    """Whether the jaxlib of ``python`` knows XLA flag ``flag`` (an unknown flag aborts XLA)."""
    env = dict(os.environ, XLA_FLAGS=flag, JAX_PLATFORMS="cpu")
    r = subprocess.run([python, "-c", "import jax.numpy as j; j.zeros(1).block_until_ready()"], env=env,
                       capture_output=True, text=True, cwd="/")
    return r.returncode == 0


def _jax_version(python: str) -> str:
    r = subprocess.run([python, "-c", "import jax, jaxlib; print(jax.__version__, jaxlib.__version__)"],
                       capture_output=True, text=True, cwd="/")
    return r.stdout.strip()


def _run(python: str, args: list, flags: str) -> dict:
    env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu", HYDROJAX_CACHE_DIR="")
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    load = os.getloadavg()
    t0 = time.perf_counter()
    p = subprocess.run([python, *args], capture_output=True, text=True, env=env, cwd=str(ROOT))
    wall = time.perf_counter() - t0
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("{")]
    if p.returncode != 0 or not lines:
        msg = (p.stderr.strip().splitlines() or ["?"])[-1]
        return {"error": f"rc {p.returncode}: {msg}", "load_at_start": load, "child_wall_s": wall}
    return {**json.loads(lines[-1]), "load_at_start": load, "child_wall_s": wall}


def _figures(kind: str, r: dict) -> dict:
    """The compared figures of one child's result (smaller is better unless named *_per_s)."""
    if "error" in r:
        return {}
    if kind == "single":
        return {"forward_us_per_period": r["forward_s"] / r["periods"] * 1e6, "forward_compile_s": r["forward_compile_s"],
                "loss_s": r["loss_s"], "loss_compile_s": r["loss_compile_s"], "value_grad_s": r["grad_s"],
                "value_grad_compile_s": r["grad_compile_s"], "value_grad_over_loss": r["grad_ratio_loss"],
                "single_max_rss_MB": r["max_rss_MB"]}
    if kind.startswith("mc"):
        out = {}
        for row in r["rows"]:
            out[f"{kind}_b{row['batch']}_steps_per_s"] = row["steps_per_s"]
            out[f"{kind}_b{row['batch']}_first_call_s"] = row["first_call_s"]
        return out
    if kind == "objective":
        return {"objective_first_call_s": r["first_call_s"], "objective_eval_s": r["eval_s"],
                "objective_max_rss_MB": r["max_rss_MB"]}
    return {}


def main(argv=None) -> int:
    from experiments.runtime import flags

    ap = argparse.ArgumentParser(prog="python -m experiments.studies.runtimes", description=__doc__.splitlines()[0],
                                 parents=[flags.config("the tune config of the objective child (default: the defaults)"), flags.out("out/runtimes")])
    ap.add_argument("--python", action="append", default=None,
                    help="an interpreter (twice: A and B; default: this one alone)")
    ap.add_argument("--flags", action="append", default=[], help="PYTHON=XLA_FLAGS for one interpreter")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--repeat", type=int, default=3, help="timed calls per measurement in a child (best kept)")
    ap.add_argument("--seconds", type=float, default=10.0, help="[s] swept time of the bench children's circle")
    ap.add_argument("--segment", type=int, default=0, help="checkpoint segment of the value+grad (the tune's default: 0)")
    ap.add_argument("--batches", default="256,2048", help="Monte Carlo batches (250 periods each)")
    ap.add_argument("--parts", default="single,mc64,mc32,objective", help="which children, in this order")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child == "objective":
        print(json.dumps(child_objective(args.config, args.repeat)), flush=True)
        return 0
    from experiments.runtime.session import started, study_prog

    with started(study_prog("runtimes"), args, config=False) as (_, out):
        return _study(args, Path(out))


def _study(args, out: Path) -> int:
    pys = args.python or [sys.executable]
    given = dict(f.split("=", 1) for f in args.flags)
    info = {}
    for py in pys:
        base = given.get(py)
        thunk = _has_flag(py, THUNK_OFF)
        # 0.10.2 accepts the flag as a no-op (a warning): off only where the jax is one that obeys it
        ver = _jax_version(py)
        obeys = thunk and tuple(int(x) for x in ver.split()[0].split(".")[:2]) < (0, 7)
        if base is None:
            base = THUNK_OFF if obeys else ""
        info[py] = {"jax": ver, "flags": base, "ynn_flag": _has_flag(py, YNN_FLAG)}
    for py, i in info.items():
        print(f"{py}: jax, jaxlib {i['jax']}; XLA_FLAGS {i['flags']!r}; knows the YNN flag: {i['ynn_flag']}", flush=True)

    # the reference (IK of the circle) once, in this interpreter, as the bench caches it
    import numpy as np

    from experiments.lab.bench_children import overrides
    from experiments.runtime import build, config, files

    ov = overrides(args.seconds)
    run = build.build(config.load(overrides=ov))
    cache = out / "reference.npz"
    files.save_npz(cache, t=np.asarray(run.ref.t), p_d=np.asarray(run.ref.p_d), R_d=np.asarray(run.ref.R_d),
                    q_d=np.asarray(run.ref.q_d), overrides=json.dumps(ov))
    batches = [int(b) for b in args.batches.split(",")]
    c, rep = str(cache), str(args.repeat)

    def child_args(kind):
        if kind == "single":
            kw = {"segment": args.segment, "pin_periods": 0, "grad": True, "flops": False, "plain": False}
            return ["-m", "experiments.lab.bench_children", "--child", "single", "--cache", c, "--dtype", "float64", "--out", str(out),
                    "--repeat", rep, "--arg", json.dumps(kw)]
        if kind in ("mc64", "mc32"):
            d = "float64" if kind == "mc64" else "float32"
            return ["-m", "experiments.lab.bench_children", "--child", "mc", "--cache", c, "--dtype", d, "--repeat", rep, "--arg",
                    json.dumps({"batches": batches, "horizons": [250] * len(batches)})]
        a = ["-m", "experiments.studies.runtimes", "--python", "-", "--child", "objective", "--repeat", rep]
        return a + (["--config", args.config] if args.config else [])

    def flags_for(py, kind):
        f = info[py]["flags"].split()
        if kind.startswith("mc"):
            f += ["--xla_force_host_platform_device_count=2"] + ([YNN_FLAG] if info[py]["ynn_flag"] else [])
        return " ".join(f)

    kinds = args.parts.split(",")
    results = {py: {k: [] for k in kinds} for py in pys}
    for rnd in range(args.rounds):
        order = pys if rnd % 2 == 0 else pys[::-1]
        for kind in kinds:  # per kind, both interpreters back to back: the pair sees the same load
            for py in order:
                r = _run(py, child_args(kind), flags_for(py, kind))
                results[py][kind].append(r)
                print(f"round {rnd + 1} {kind:9s} {info[py]['jax']:14s} load {r['load_at_start'][0]:.2f}: "
                      + (r["error"] if "error" in r else
                         ", ".join(f"{k} {v:.4g}" for k, v in _figures(kind, r).items())), flush=True)

    a, b = pys[0], pys[1] if len(pys) > 1 else None
    table = []
    for kind in kinds:
        fa = [_figures(kind, r) for r in results[a][kind]]
        fb = [_figures(kind, r) for r in results[b][kind]] if b else []
        for name in (fa[0] if fa and fa[0] else {}):
            va = [f[name] for f in fa if name in f]
            vb = [f[name] for f in fb if name in f]
            ratios = [x / y for x, y in zip(va, vb)] if vb else []
            table.append({"figure": name, "A": va, "B": vb, "A_median": statistics.median(va),
                          "B_median": statistics.median(vb) if vb else None,
                          "ratio_A_over_B_median": statistics.median(ratios) if ratios else None,
                          "ratio_min": min(ratios) if ratios else None, "ratio_max": max(ratios) if ratios else None})
    print(f"\nA = {info[a]['jax']} flags {info[a]['flags']!r}" + (f"; B = {info[b]['jax']} flags {info[b]['flags']!r}" if b else "")
          + f"; {args.rounds} rounds alternated")
    for row in table:
        rb = f"{row['B_median']:12.4g}   A/B {row['ratio_A_over_B_median']:.3f} ({row['ratio_min']:.3f}-{row['ratio_max']:.3f})" \
            if row["B_median"] is not None else ""
        print(f"{row['figure']:34s} {row['A_median']:12.4g} {rb}")
    files.write_json(out / "runtimes.json", {"interpreters": info, "rounds": args.rounds, "seconds": args.seconds,
                                              "segment": args.segment, "batches": batches, "table": table,
                                              "children": results}, with_provenance=True)
    print(f"wrote {out / 'runtimes.json'}")
    return 0


if __name__ == "__main__":  # the one error path of the commands
    from experiments.runtime.session import run_study

    if "--child" in sys.argv:  # a child prints one JSON line for its parent
        sys.exit(main())
    sys.exit(run_study("runtimes"))
