"""The lab's machinery beside the studies: the bench's child processes (``bench_children``) and
what a compiled program costs (``hlo``). It imports ``experiments.runtime``, never the commands."""

__all__ = ["bench_children", "hlo"]
