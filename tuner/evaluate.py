"""``tuner evaluate``: one offline closed-loop trial and its Table II (Eqs. 30–34)."""

from __future__ import annotations

import argparse

from prosthesis_core.closed_loop import simulate
from prosthesis_core.cost import table_ii_lines
from prosthesis_core.impedance import ImpedanceModel
from stack_common.cli_args import json_text

from .cli_common import add_trial_arguments, positive_float, resolve_gains, resolve_gait, trial_settings


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser("evaluate", help="run one trial and print its Table II")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--gains", default="paper", metavar="paper|FILE.yaml",
                        help="the paper's gains (default) or a ros__parameters file")
    parser.add_argument("--scale", type=positive_float, default=1.0, metavar="K",
                        help="scale m1 m2 m3 c2 c3 I2z I3z f b of the plant (default 1.0)")
    parser.add_argument("--scale-geometry", action="store_true",
                        help="also scale the link lengths l2, l3")
    add_trial_arguments(parser)
    parser.set_defaults(run=run)


def run(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    gains, impedance = resolve_gains(parser, args.gains)
    settings = trial_settings(parser, args, recorded=True, scale=args.scale,
                              scale_geometry=args.scale_geometry, command_delay=args.command_delay)
    gait = resolve_gait(parser, args, settings)
    result = simulate(gains, settings, gait, impedance=impedance or ImpedanceModel())
    summary = result.summary()
    if args.json:
        print(json_text(summary))
    else:
        print(format_table(summary, gait.provenance.describe()))
    return 0


def format_table(summary: dict, gait: str) -> str:
    lines = [f"Table II  rate {summary['rate_hz']:g} Hz, {summary['duration_s']:g} s, "
             f"scale {summary['scale']:g}"
             + (f", commands applied {summary['command_delay']} period(s) late"
                if summary["command_delay"] else ""),
             f"  gait: {gait}"]
    lines += table_ii_lines(summary)
    if not summary["diverged"]:
        lines.append("  stable")
    return "\n".join(lines)
