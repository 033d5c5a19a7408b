"""The ``hydrojax`` command line: ``hydrojax <command> [options]``.

Each command lives in its own module under ``experiments`` with a ``main(argv) -> int``.
"""

from __future__ import annotations

import importlib
import sys

COMMANDS = {
    "validate": ("experiments.validate", "compare the JAX rigid-body dynamics with Pinocchio"),
    "tune": ("experiments.tune", "tune the TDC gains (m_bar, zeta, omega_n) by gradient descent on the circle"),
    "simulate": ("experiments.simulate", "run the paper's circle task and print the Table-1 errors"),
    "bench": ("experiments.bench", "speed of rollout, gradient and Monte Carlo against a Pinocchio loop (float32/64)"),
    "montecarlo": ("experiments.montecarlo", "robustness of gain sets over sampled plants (vmap, sharded over devices)"),
}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        width = max(map(len, COMMANDS))
        lines = [f"  {name:<{width}}  {doc}" for name, (_, doc) in COMMANDS.items()]
        print("usage: hydrojax <command> [options]\n\ncommands:\n" + "\n".join(lines))
        if argv and argv[0] not in ("-h", "--help"):
            print(f"\nhydrojax: unknown command {argv[0]!r}", file=sys.stderr)
            return 2
        return 0
    module = importlib.import_module(COMMANDS[argv[0]][0])
    return int(module.main(argv[1:]) or 0)


if __name__ == "__main__":
    sys.exit(main())
