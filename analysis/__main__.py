"""``python -m analysis {report,robustness}``: Table II and the paper's figures from recorded bags.

    python -m analysis report BAG [--json] [--plots DIR] [--compare BAG ...]
    python -m analysis robustness NOMINAL MINUS30 PLUS30 --out DIR

Exit status: 0 done, 1 a bag that cannot be analysed (message on stderr), 2 a bad
command line: a flag, an output directory that cannot be written, or a path that is no
bag (no such file, no metadata.yaml or .mcap in it, not MCAP, unreadable metadata).
Warnings (a truncated file, skipped samples) go to stderr, and so does a progress line per
bag when stderr is a terminal (not with --json).
"""

from __future__ import annotations

import sys
from pathlib import Path

from stack_common.cli_args import CommandLine, json_text, positive_float, unwritable_directory
from stack_common.progress import progress_line

from .bag import BagError, open_bag


def build_parser() -> CommandLine:
    parser = CommandLine(prog="python -m analysis", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    rep = sub.add_parser("report", help="Table II (and figures) of one bag, or several compared")
    rep.add_argument("bag", type=Path, metavar="BAG", help="bag directory or .mcap file")
    rep.add_argument("--json", action="store_true",
                     help="print the keys of `tuner evaluate --json` (a list with --compare)")
    rep.add_argument("--plots", type=Path, metavar="DIR", help="write Figs. 5–10 and report.md here")
    rep.add_argument("--compare", type=Path, nargs="+", default=[], metavar="BAG",
                     help="more bags to overlay and tabulate beside BAG")
    rep.add_argument("--label", action="append", default=None, metavar="TEXT",
                     help="legend label per bag, in order (repeat)")
    rep.add_argument("--scale", type=positive_float, metavar="K",
                     help="the plant's scale, when the bag's metadata does not say (for the true p)")
    rep.add_argument("--scale-geometry", action="store_true", default=None,
                     help="the plant's l2, l3 were scaled too")
    rep.add_argument("--effort", choices=("command", "applied"), default="command",
                     help="u_k of Table II: the command for sample k (default; what tuner evaluate "
                          "counts) or the effort the plant applied (/joint_states of k+1; realtime runs)")
    rob = sub.add_parser("robustness", help="the ±30 %% study's table and overlaid figures")
    rob.add_argument("bags", type=Path, nargs=3, metavar="BAG", help="nominal, −30 %%, +30 %% bags")
    rob.add_argument("--out", type=Path, required=True, metavar="DIR")
    rob.add_argument("--made-with", default="", metavar="TEXT",
                     help="the command that made the bags (for the report)")
    return parser


def open_bags(parser, paths) -> list:
    """Each path opened as a bag, before any work: one that is no bag exits 2 naming it."""
    bags = []
    for path in paths:
        try:
            bags.append(open_bag(path))
        except BagError as exc:
            parser.error(str(exc))
    return bags


def check_out_dir(parser, flag: str, out) -> None:
    if out is not None and (problem := unwritable_directory(out)) is not None:
        parser.error(f"{flag} {out}: {problem}")


def _analyse(bags, scale=None, scale_geometry=None, assumed_scales=None, effort="command",
             show_progress=True):
    """Each bag analysed, its warnings on stderr; a progress line per bag on a terminal."""
    from .trial import analyse

    trials = []
    for n, bag in enumerate(bags):
        path = bag.path
        assumed = {"scale": assumed_scales[n]} if assumed_scales else None
        label = f"analysis [{n + 1}/{len(bags)}] {Path(path).name}" if len(bags) > 1 else \
            f"analysis {Path(path).name}"
        line = progress_line(sys.stderr, bag.size_bytes, label, enabled=show_progress)
        try:
            trial = analyse(bag, scale=scale, scale_geometry=scale_geometry, assumed=assumed, effort=effort,
                            progress=line)
        except BaseException:
            if line is not None:
                line.close()  # the error message on a line of its own
            raise
        if line is not None:
            line.finish()
        for warning in trial.warnings:
            print(f"warning: {path}: {warning}", file=sys.stderr)
        trials.append(trial)
    return trials


def run_report(args, parser) -> int:
    paths = [args.bag, *args.compare]
    if args.label and len(args.label) != len(paths):
        parser.error(f"--label given {len(args.label)} time(s) for {len(paths)} bag(s)")
    if args.plots is not None and args.plots.exists() and not args.plots.is_dir():
        parser.error(f"--plots {args.plots}: exists and is not a directory")
    check_out_dir(parser, "--plots", args.plots)
    bags = open_bags(parser, paths)
    trials = _analyse(bags, args.scale, args.scale_geometry, effort=args.effort, show_progress=not args.json)
    if args.plots is not None:
        from .figures import write_figures
        from .report import write_markdown

        write_figures(trials, args.plots, args.label)
        report = write_markdown(trials, args.plots, args.label)
        print(f"figures and {report} written", file=sys.stderr)
    if args.json:
        summaries = [t.summary() for t in trials]
        print(json_text(summaries[0] if len(summaries) == 1 else summaries))
    else:
        from .report import format_text

        print(format_text(trials))
    return 0


def run_robustness(args, parser) -> int:
    from .robustness import EXPECTED_SCALES, write_study

    if args.out.exists() and not args.out.is_dir():
        parser.error(f"--out {args.out}: exists and is not a directory")
    check_out_dir(parser, "--out", args.out)
    trials = _analyse(open_bags(parser, args.bags), assumed_scales=EXPECTED_SCALES)
    report = write_study(trials, args.out, command=args.made_with)
    print(report.read_text())
    return 0


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    sub = parser._subparsers._group_actions[0].choices[args.command]  # noqa: SLF001
    try:
        return (run_report if args.command == "report" else run_robustness)(args, sub)
    except BagError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
