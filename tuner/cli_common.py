"""Argument parsing shared by the ``tuner`` subcommands: every value is checked
before any work starts, and a bad one exits with status 2 and a message."""

from __future__ import annotations

import argparse
from pathlib import Path

from prosthesis_core.closed_loop import X0_CHOICES
from prosthesis_core.controller import PAPER_GAINS
from prosthesis_core.gains_file import ParameterFileError, load_parameters
from prosthesis_core.gait import GaitFileError, load_gait
from stack_common.cli_args import non_negative_int, positive_float, positive_int

__all__ = ["add_trial_arguments", "fail", "given_options", "positive_float", "positive_int", "resolve_gait",
           "resolve_gains"]


def delay_list(text: str) -> tuple[int, ...]:
    """'0,1,2': distinct command delays, each >= 0."""
    values = tuple(non_negative_int(p.strip()) for p in text.split(","))
    if len(set(values)) != len(values):
        raise argparse.ArgumentTypeError(f"{text!r} repeats a delay")
    return values


def add_trial_arguments(parser: argparse.ArgumentParser, *, several_delays: bool = False) -> None:
    """--rate, --duration, --substeps, --gait, --x0, --command-delay: how one trial is run.

    With ``several_delays`` --command-delay takes a list (the tuner's objective covers each).
    """
    parser.add_argument("--rate", type=positive_float, default=1000.0, metavar="HZ",
                        help="controller rate (default 1000)")
    parser.add_argument("--duration", type=positive_float, default=4.0, metavar="S",
                        help="trial length in seconds (default 4, the paper's)")
    parser.add_argument("--substeps", type=positive_int, default=4, metavar="N",
                        help="RK4 sub-steps of the plant per control period (default 4)")
    parser.add_argument("--gait", type=Path, default=None, metavar="FILE.csv",
                        help="desired gait CSV (t,q1,q2,q3[,dq…,ddq…]), followed as given when it "
                             "covers the trial, else looped as one loop; default: bundled CSU data")
    parser.add_argument("--gait-period", type=positive_float, default=None, metavar="S",
                        help="loop the --gait file at this period (a recording of whole strides)")
    parser.add_argument("--x0", choices=X0_CHOICES, default="desired",
                        help="initial state: [qd(0), q̇d(0)] (default) or the paper's x0")
    delay_help = "apply each command N periods after its sample, as a rig behind a network link does"
    if several_delays:
        parser.add_argument("--command-delay", type=delay_list, default=(0,), metavar="N[,N...]",
                            help=delay_help + "; with several, every rollout is run at each and "
                                 "aggregated like the scales (default 0, the paper's loop)")
    else:
        parser.add_argument("--command-delay", type=non_negative_int, default=0, metavar="N",
                            help=delay_help + " (default 0, the paper's loop)")


class _NotGiven:
    def __repr__(self) -> str:
        return "<not given>"


def given_options(parser: argparse.ArgumentParser, argv, dests) -> set[str]:
    """Which of ``dests`` the command line set itself (argparse fills in a default only
    where the namespace lacks the attribute, so a pre-filled marker survives)."""
    marker = _NotGiven()
    namespace = argparse.Namespace(**{d: marker for d in dests})
    parser.parse_args(argv, namespace=namespace)
    return {d for d in dests if getattr(namespace, d) is not marker}


def fail(parser: argparse.ArgumentParser, message: str):
    """Exit 2 with one line (no usage block): for inputs whose message names the value."""
    parser.exit(2, f"{parser.prog}: error: {message}\n")


def resolve_gait(parser: argparse.ArgumentParser, args: argparse.Namespace, settings):
    """The trial's gait from --gait and --gait-period, decided against the trial's last sample."""
    if args.gait_period is not None and args.gait is None:
        fail(parser, "--gait-period needs --gait FILE.csv (the bundled gait's stride comes from its "
                     "own heel strikes)")
    try:
        return load_gait(args.gait, period_s=args.gait_period, last_sample_s=settings.last_sample_s)
    except GaitFileError as exc:
        fail(parser, f"--gait: {exc}")


def resolve_gains(parser: argparse.ArgumentParser, value: str):
    """'paper' or a ros__parameters YAML file: (gains, impedance or None)."""
    if value == "paper":
        return PAPER_GAINS, None
    try:
        params = load_parameters(value)
    except ParameterFileError as exc:
        parser.error(str(exc))
    return params.gains, params.impedance
