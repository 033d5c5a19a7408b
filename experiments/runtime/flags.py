"""The flags the commands and studies share, each declared once, as argparse parent parsers.

    ap = argparse.ArgumentParser(prog="hydrojax simulate", description=...,
                                 parents=[flags.config(), flags.gains("use"), flags.out("out/simulate"),
                                          flags.float32(), flags.no_figures(), flags.horizon("simulate")])

A command adds its own flags after them; one that draws at random takes ``flags.seed``.
``session.prepare`` reads the shared ones (``config``, ``gains``, ``horizon``, ``out``) back.
"""

from __future__ import annotations

import argparse

CONFIG_HELP = "TOML config (default: the built-in arm and the paper's task)"


def _parent() -> argparse.ArgumentParser:
    return argparse.ArgumentParser(add_help=False)


def config(help: str = CONFIG_HELP) -> argparse.ArgumentParser:
    """``--config C.toml``: merged over the built-in defaults (``experiments.runtime.config.load``)."""
    p = _parent()
    p.add_argument("--config", help=help)
    return p


def out(default: str, help: str | None = None) -> argparse.ArgumentParser:
    """``--out DIR``: the output folder (checked and locked for the run, ``files.locked_out``)."""
    p = _parent()
    p.add_argument("--out", default=default, help=help or f"output folder (default {default})")
    return p


def gains(verb: str = "use") -> argparse.ArgumentParser:
    """``--gains G.json``: a gain set instead of the config's (checked against the arm,
    ``gains_io.gains_for``); ``verb``: what the command does with it ("use", "analyse")."""
    p = _parent()
    p.add_argument("--gains", help=f"gains.json to {verb} instead of the config's / default gains")
    return p


def float32() -> argparse.ArgumentParser:
    p = _parent()
    p.add_argument("--float32", action="store_true", help="run in float32 (default float64)")
    return p


def no_figures() -> argparse.ArgumentParser:
    p = _parent()
    p.add_argument("--no-figures", action="store_true", help="write no figures")
    return p


def seed(default: int, of: str) -> argparse.ArgumentParser:
    """``--seed N``: the PRNG seed of ``of`` (e.g. "the encoder noise"); the caller checks it
    (``errors.int_flag``)."""
    p = _parent()
    p.add_argument("--seed", type=int, default=default, help=f"PRNG seed of {of} (default {default})")
    return p


def horizon(what: str = "simulate", default: float | None = 0.0) -> argparse.ArgumentParser:
    """``--horizon S``: only the first S seconds of the task (0: all of it)."""
    p = _parent()
    p.add_argument("--horizon", type=float, default=default, metavar="S",
                   help=f"{what} only the first S seconds of the task (default {default:g}: all of it)"
                   if default is not None else f"{what} only the first S seconds of the task (default: all of it)")
    return p
