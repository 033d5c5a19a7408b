"""The lab's machinery beside the studies: the bench's child processes (``bench_children``), what
a compiled program costs (``hlo``) and the close-loop study's tables (``close_loop_tables``). It
imports ``experiments.runtime``, never the commands."""

__all__ = ["bench_children", "close_loop_tables", "hlo"]
