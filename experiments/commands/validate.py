"""``hydrojax validate``: compare the JAX rigid-body dynamics with Pinocchio, the reference engine.

Purpose: prove, on seeded random states of the built-in arm, that ``hydrojax.dynamics`` computes
the same forward kinematics, tool pose, tool Jacobian (LOCAL_WORLD_ALIGNED), mass matrix (CRBA),
nonlinear effects h(q, v), generalized gravity g(q), inverse dynamics (RNEA) and forward dynamics
(ABA) as Pinocchio built from the same URDF, with the same payload and armature.

The comparison itself lives in ``hydrojax.reference.pinocchio`` (shared with the tests and the
bench). Pinocchio is only a reference: the simulator never imports it.

    hydrojax validate [--samples 20] [--seed 0] [--out out/validate] [--payload KG]

Errors: for each quantity, the max over samples of max|x - y| (absolute, SI units) and of
max|x - y| / max(max|y|, tiny) (relative, per sample); the check passes at relative 1e-9.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

from hydrojax.reference.pinocchio import DESCRIPTIONS, TOL, armature_of, compare


# ------------------------------------------------------------------------------------------------
# Command


def builtin_urdf() -> pathlib.Path:
    import hydrojax

    return pathlib.Path(hydrojax.__file__).parent / "arms" / "hydraulic_arm.urdf"


def format_table(result: dict, tol: float = TOL) -> str:
    rows = [("quantity", "max abs err", "max rel err", f"pass at {tol:g}")]
    for name, e in result.items():
        rows.append((name, f"{e['max_abs']:.3e}", f"{e['max_rel']:.3e}", "yes" if e["max_rel"] <= tol else "NO"))
    widths = [max(len(r[k]) for r in rows) for k in range(4)]
    lines = [" | ".join(c.ljust(w) for c, w in zip(r, widths)) for r in rows]
    lines.insert(1, "-+-".join("-" * w for w in widths))
    return "\n".join(lines)


def main(argv=None) -> int:
    from experiments.runtime import errors, flags

    parser = argparse.ArgumentParser(prog="hydrojax validate", description=__doc__.split("\n\n")[0],
                                     epilog="exit status: 0 every quantity agrees; 1 one does not (named on stderr); "
                                            "2 bad input (one line on stderr naming the flag); 130 interrupted (Ctrl-C).",
                                     parents=[flags.out("out/validate"), flags.seed(0, "the random states")])
    parser.add_argument("--samples", type=int, default=20, help="number of random states (default 20)")
    parser.add_argument("--payload", type=float, default=None, help="payload [kg] (default: the built-in arm's)")
    args = parser.parse_args(argv)
    errors.positive_int("--samples", args.samples, most=1_000_000)
    errors.int_flag("--seed", args.seed)

    from experiments.runtime.session import prepare

    # float64 (a command, not a library import); --payload through the check of the key it stands for
    over = {"arm": {"payload": args.payload}} if args.payload is not None else None
    with prepare("validate", args, build_run=False, overrides=over, flags={"arm.payload": "--payload"}) as p:
        out = p.out  # the arm against Pinocchio: no task to build
        return _run(args, out)


def _run(args, out) -> int:
    import hydrojax
    from experiments.runtime import files

    model = hydrojax.default_arm(payload_mass=args.payload)
    urdf = builtin_urdf()
    payload = float(model.body.payload_mass)
    print(f"hydrojax validate: {urdf.name}, n = {model.n}, payload {payload:g} kg, "
          f"{args.samples} samples, seed {args.seed}, float64")
    t0 = time.perf_counter()
    result = compare(model, urdf, n_samples=args.samples, seed=args.seed)
    elapsed = time.perf_counter() - t0
    print(format_table(result, TOL))
    failed = [k for k, e in result.items() if not e["max_rel"] <= TOL]

    report = {
        "urdf": str(urdf),
        "n": model.n,
        "payload_kg": payload,
        "armature": armature_of(model).tolist(),
        "samples": args.samples,
        "seed": args.seed,
        "tolerance_rel": TOL,
        "seconds": elapsed,
        "quantities": {k: dict(e, passed=bool(e["max_rel"] <= TOL), what=DESCRIPTIONS[k]) for k, e in result.items()},
        "passed": not failed,
    }
    files.write_json(out / "validate.json", report, with_provenance=True)
    print(f"wrote {out / 'validate.json'} ({elapsed:.1f} s)")
    if failed:
        for k in failed:
            print(
                f"FAIL {k} ({DESCRIPTIONS[k]}): max relative error {result[k]['max_rel']:.3e} > {TOL:g}",
                file=sys.stderr,
            )
        return 1
    print(f"all {len(result)} quantities agree with Pinocchio to relative {TOL:g}")
    return 0


if __name__ == "__main__":  # the same error path as ``hydrojax validate``
    from experiments.commands.cli import run_command

    sys.exit(run_command("validate", sys.argv[1:]))
