"""The ``hydrojax`` commands, one module each with ``main(argv) -> int``; ``cli`` dispatches.
They import ``experiments.runtime`` and the library, never each other (``cli`` aside)."""

__all__ = ["cli", "simulate", "tune", "montecarlo", "stability", "identify", "excite", "validate", "bench", "config"]
