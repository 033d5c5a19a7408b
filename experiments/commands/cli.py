"""The ``hydrojax`` command line: ``hydrojax <command> [options]``.

Each command lives in its own module under ``experiments.commands`` with a ``main(argv) -> int``;
the flags they share are declared once (``experiments.commands.common``), and every command runs
under the one error path of ``experiments.runtime.session.run_main``.
"""

from __future__ import annotations

import importlib
import sys

from experiments.runtime.session import program_exit, run_main, use_compile_cache

COMMANDS = {
    "validate": ("experiments.commands.validate", "compare the JAX rigid-body dynamics with Pinocchio"),
    "tune": ("experiments.commands.tune", "tune the TDC gains (m_bar, zeta, omega_n) by gradient descent on the circle"),
    "simulate": ("experiments.commands.simulate", "run the paper's circle task and print the Table-1 errors"),
    "bench": ("experiments.commands.bench", "speed of rollout, gradient and Monte Carlo against a Pinocchio loop (float32/64)"),
    "excite": ("experiments.commands.excite", "design an identification experiment (joint multi-sines) and its expected intervals"),
    "identify": ("experiments.commands.identify", "estimate uncertain plant parameters from logged runs (with 95 % intervals)"),
    "montecarlo": ("experiments.commands.montecarlo", "robustness of gain sets over sampled plants (vmap, sharded over devices)"),
    "stability": ("experiments.commands.stability", "stability certificate of a gain set: spectral radius along the task, margins"),
    "config": ("experiments.commands.config", "show the effective config (defaults merged with a file) as TOML"),
}


def run_command(name: str, argv: list[str]) -> int:
    """Run command ``name`` with its arguments under the one error path (``run_main``)."""
    return run_main(f"hydrojax {name}", lambda a: importlib.import_module(COMMANDS[name][0]).main(a), argv)


def main(argv: list[str] | None = None) -> int:
    """``hydrojax <command>``; ``argv`` None: the program's own (it then exits at once after an
    interrupt, ``program_exit``)."""
    if argv is None:
        return program_exit(main(sys.argv[1:]))
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        width = max(map(len, COMMANDS))
        lines = [f"  {name:<{width}}  {doc}" for name, (_, doc) in COMMANDS.items()]
        print("usage: hydrojax <command> [options]\n\ncommands:\n" + "\n".join(lines))
        if argv and argv[0] not in ("-h", "--help"):
            print(f"\nhydrojax: unknown command {argv[0]!r}", file=sys.stderr)
            return 2
        return 0
    use_compile_cache(argv[0])
    return run_command(argv[0], argv[1:])


if __name__ == "__main__":
    sys.exit(main())
