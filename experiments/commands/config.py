"""``hydrojax config show [--config F]``: the effective config (built-in defaults merged with the
file) printed as TOML, a file to start from; checked as every command checks it before its
computation (``experiments.runtime.build.parts``: the keys, the arm files, the gains, the task,
its memory), all but the inverse kinematics of the task, which only a run solves."""

from __future__ import annotations

import argparse


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="hydrojax config", description="the effective config (defaults merged "
                                 "with a file) as TOML, checked as the commands check it before they compute (all "
                                 "but the inverse kinematics of the task); exit 2 on a config error")
    sub = ap.add_subparsers(dest="action", required=True)
    show = sub.add_parser("show", help="print the effective config as TOML (redirect it to a file to start one)")
    show.add_argument("--config", help="TOML config to merge over the defaults (default: none)")
    args = ap.parse_args(argv)
    from experiments.runtime import build, config, errors
    from experiments.runtime.toml_writer import to_toml

    cfg = config.load(args.config)
    with errors.user_errors():
        build.parts(cfg)
    print(to_toml(cfg))
    return 0
