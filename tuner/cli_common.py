"""Argument parsing shared by the ``tuner`` subcommands: every value is checked
before any work starts, and a bad one exits with status 2 and a message."""

from __future__ import annotations

import argparse
from pathlib import Path

from prosthesis_core.closed_loop import X0_CHOICES, ClosedLoopSettings
from prosthesis_core.controller import PAPER_GAINS
from prosthesis_core.gains_file import ParameterFileError, load_parameters
from prosthesis_core.gait import GaitFileError, load_gait
from stack_common.cli_args import (
    available_memory_bytes,
    non_negative_int,
    positive_float,
    positive_int,
    size_text,
)

__all__ = ["add_trial_arguments", "fail", "given_options", "positive_float", "positive_int", "resolve_gait",
           "resolve_gains", "trial_settings"]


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


# The flag that sets each ClosedLoopSettings field: an error from the core's checks names it.
SETTING_FLAGS = {"rate_hz": "--rate", "duration_s": "--duration", "substeps": "--substeps",
                 "scale": "--scale", "command_delay": "--command-delay", "x0": "--x0"}


def refuse_naming_the_flag(parser: argparse.ArgumentParser, exc: Exception, flags: dict) -> None:
    """Exit 2 with the core's message ``exc``, led by the flag (and its value) of the field
    the message names first. ``flags``: field name -> (flag, value)."""
    message = str(exc)
    found = sorted((message.find(field), flag, value) for field, (flag, value) in flags.items()
                   if field in message)
    lead = f"{found[0][1]} {_shown(found[0][2])}: " if found else ""
    parser.error(f"{lead}{message}")


def trial_settings(parser: argparse.ArgumentParser, args: argparse.Namespace, *, recorded: bool,
                   **fields) -> ClosedLoopSettings:
    """The trial of the command line, checked before any work: every field by the core's own
    rules (an error names the flag and its value), and its memory against what is available
    (``recorded``: the trial keeps its trajectories, as ``tuner evaluate`` does)."""
    values = {"rate_hz": args.rate, "duration_s": args.duration, "substeps": args.substeps, "x0": args.x0,
              **fields}
    try:
        settings = ClosedLoopSettings(**values)
    except (TypeError, ValueError) as exc:
        refuse_naming_the_flag(parser, exc, {field: (flag, values.get(field))
                                             for field, flag in SETTING_FLAGS.items()})
    problem = memory_problem(settings, recorded)
    if problem is not None:
        parser.error(f"--duration {args.duration:g} at --rate {args.rate:g}: {problem}")
    return settings


def memory_problem(settings: ClosedLoopSettings, recorded: bool) -> str | None:
    """None if this machine has the memory the trial holds, else how much is missing."""
    needed, available = settings.memory_bytes(recorded), available_memory_bytes()
    if available is None or needed <= available:
        return None
    return (f"the trial's {settings.n_samples} samples need {size_text(needed)} of memory, "
            f"{size_text(available)} are available")


def _shown(value) -> str:
    if isinstance(value, tuple) and len(value) == 2 and all(isinstance(v, float) for v in value):
        return f"{value[0]:g},{value[1]:g}"
    return f"{value:g}" if isinstance(value, float) else str(value)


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
        parser.error(f"--gains: {exc}")
    return params.gains, params.impedance
