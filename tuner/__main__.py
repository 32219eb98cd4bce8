"""``python -m tuner {evaluate,pso,study}``: offline trials, gain tuning and robustness studies."""

from __future__ import annotations

import argparse
import sys

from stack_common.cli_args import CommandLine

from . import evaluate, pso_cli, study

SUBCOMMANDS = [evaluate, pso_cli, study]


def build_parser() -> argparse.ArgumentParser:
    parser = CommandLine(prog="python -m tuner", description=__doc__)
    subparsers = parser.add_subparsers(dest="command", required=True)
    for module in SUBCOMMANDS:
        module.add_parser(subparsers)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser.parse_args(argv)
    args.subcommand_argv = argv[1:]  # for given_options: what was typed, not defaulted
    subparser = parser._subparsers._group_actions[0].choices[args.command]  # noqa: SLF001
    return args.run(args, subparser)


if __name__ == "__main__":
    sys.exit(main())
