"""Cost of the gradient of the tracking loss over long horizons.

For each variant — reverse mode without checkpointing, reverse mode with nested checkpointing
(``RolloutConfig(segment=S)``), forward mode (``jax.jacfwd`` over the 3n = 18 gain parameters) —
one fresh subprocess builds the run (float64), compiles value+grad, times it (best of ``--repeat``)
against the forward loss on the same horizon, and reports peak resident memory
(``ru_maxrss``) and XLA's compiled memory analysis (temporaries). Prints one JSON line per variant
and writes them all to ``--out``.

    python -m experiments.studies.bench_grad [--seconds 72] [--variants rev0,rev1000,fwd1000]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path


def _one(variant: str, seconds: float, repeat: int) -> dict:
    import jax

    jax.config.update("jax_enable_x64", True)
    import dataclasses

    from experiments.runtime import build, config
    from experiments.lab.hlo import compile_and_time, peak_rss_mb
    from hydrojax.rollout import effective_segment
    from tuning import losses, params

    from hydrojax.task import revolutions_for

    revs = revolutions_for(seconds)  # seconds of sweep at 5 deg/s; the ramp adds ramp/2 s
    run = build.build(config.load(overrides={"task": {"revolutions": revs}}))
    K = run.ref.q_d.shape[0] - 1
    mode, seg = variant[:3], int(variant[3:])
    rcfg = dataclasses.replace(run.rcfg, segment=seg)
    effective = effective_segment(K, seg)
    b = params.default_bounds(run.gains, 10.0)
    th0 = params.from_gains(run.gains, b)
    w = losses.LossWeights()
    f = lambda th: losses.tracking_loss(run.model, params.to_gains(th, b), run.ref, cfg=rcfg, weights=w)[0]
    vg = jax.value_and_grad(f) if mode == "rev" else jax.jacfwd(lambda t: (lambda l: (l, l))(f(t)), has_aux=True)
    _, fw = compile_and_time(f, (th0,), repeat)
    rss_fwd = peak_rss_mb()
    _, g = compile_and_time(vg, (th0,), repeat)
    rss = peak_rss_mb()
    return {
        "variant": variant, "mode": mode, "segment": seg, "effective_segment": effective, "periods": K, "sim_s": K * run.rcfg.L,
        "forward_s": fw["best_s"], "forward_compile_s": fw["compile_s"], "value_grad_s": g["best_s"],
        "value_grad_compile_s": g["compile_s"], "ratio": g["best_s"] / fw["best_s"], "peak_rss_MB": rss,
        "rss_after_forward_MB": rss_fwd, "xla_temp_MB": g["temp_MB"], "xla_output_MB": g["output_MB"],
    }


def main(argv=None) -> int:
    from experiments.runtime import flags

    ap = argparse.ArgumentParser(prog="python -m experiments.studies.bench_grad", description=__doc__.splitlines()[0],
                                 parents=[flags.out("out/bench_grad.json")])
    ap.add_argument("--seconds", type=float, default=72.0, help="[s] swept time (the full circle: 72)")
    ap.add_argument("--variants", default="rev0,rev1000,fwd1000", help="comma list of rev<S>/fwd<S>, S = segment (0: none)")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(_one(args.child, args.seconds, args.repeat)), flush=True)
        return 0
    from experiments.runtime import errors, files
    from experiments.runtime.session import study_prog

    errors.number_flag("--seconds", args.seconds, above=0.0, most=1e6)
    errors.positive_int("--repeat", args.repeat, most=1000)
    out = files.prepare_out_file(args.out, "--out")
    # --out is a JSON file the rows are appended to (the commands' prologue is for an output
    # folder): its folder checked, and the file locked by a lock of its own name beside it
    with files.locked_out(out.parent, study_prog("bench_grad"), "--out", lock_name=f".{out.name}.lock"):
        return _run(args, out)


def _run(args, out: Path) -> int:
    from experiments.runtime import errors, files

    old = []
    if out.exists():  # rows of earlier runs, kept: read before any work
        with errors.user_errors(f"--out {out}"):
            old = json.loads(out.read_text(encoding="utf-8"))
            if not isinstance(old, list):
                raise ValueError(f"expected a JSON list of rows, got {type(old).__name__}")
    rows = []
    for v in args.variants.split(","):
        cmd = [sys.executable, "-m", "experiments.studies.bench_grad", "--child", v, "--seconds", str(args.seconds),
               "--repeat", str(args.repeat)]
        p = subprocess.run(cmd, capture_output=True, text=True)
        if p.returncode != 0:
            row = {"variant": v, "sim_s": args.seconds, "error": (p.stderr.strip().splitlines() or ["?"])[-1],
                   "returncode": p.returncode}
        else:
            row = json.loads(p.stdout.strip().splitlines()[-1])
        print(json.dumps(row), flush=True)
        rows.append(row)
    files.write_text(out, json.dumps(files.strict(old + rows), indent=2, allow_nan=False) + "\n")
    return 0


if __name__ == "__main__":  # the one error path of the commands
    from experiments.runtime.session import run_study

    sys.exit(run_study("bench_grad"))
