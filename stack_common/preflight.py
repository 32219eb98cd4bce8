"""Check launch inputs before any node starts: exit 2 with one line naming the problem.

``python -m stack_common.preflight [--params FILE.yaml] [--gait FILE.csv] [--gait-period S]
[--bag DIR] [--duration S] [--scale K] [--write-params OUT.yaml]`` prints, on success, the
controller rate (Hz) from the parameter file (for the launch script to hand to the plant and
the reference node) and, on a second line, where the trial's reference comes from (the gait
loaded by the reference node's rules, against the trial of ``--duration``, default 4 s).
``--duration`` and ``--scale`` are checked against the ranges the sim node's parameters have.
``--write-params``: the parameters, validated, in a file keyed ``/**/controller_node``,
which applies in any namespace (a file keyed ``controller_node`` applies at the root only).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from prosthesis_core.bounds import SCALE, TRIAL_DURATION_S
from prosthesis_core.gains_file import ANY_NAMESPACE_KEY, ParameterFileError, dump_parameters, load_parameters
from prosthesis_core.gait import GaitFileError, load_gait
from prosthesis_core.plant import last_sample_time
from recorder.bag import bag_directory_problem

from .cli_args import positive_float

DEFAULT_DURATION_S = 4.0  # launch.sh's and the nodes' default trial


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="launch.sh preflight")
    parser.add_argument("--params", type=Path)
    parser.add_argument("--gait", type=Path)
    parser.add_argument("--gait-period", type=positive_float)
    parser.add_argument("--bag", type=Path)
    parser.add_argument("--write-params", type=Path)
    parser.add_argument("--duration", type=float)
    parser.add_argument("--scale", type=float)
    args = parser.parse_args(argv)
    if args.gait_period is not None and args.gait is None:
        print("launch.sh: --gait-period needs --gait FILE.csv", file=sys.stderr)
        return 2
    rate = 1000.0
    try:
        duration = DEFAULT_DURATION_S
        if args.duration is not None:
            duration = TRIAL_DURATION_S.check("--duration", args.duration)
        if args.scale is not None:
            SCALE.check("--scale", args.scale)
        if args.params is not None:
            params = load_parameters(args.params)
            rate = params.node["rate_hz"]
            if args.write_params is not None:
                dump_parameters(params, args.write_params, f"{args.params}, for any namespace",
                                node_key=ANY_NAMESPACE_KEY)
        gait = load_gait(args.gait, period_s=args.gait_period,
                         last_sample_s=last_sample_time(duration, rate))
    except GaitFileError as exc:
        print(f"launch.sh: --gait: {exc}", file=sys.stderr)
        return 2
    except ParameterFileError as exc:
        print(f"launch.sh: --params: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:
        print(f"launch.sh: {exc}", file=sys.stderr)
        return 2
    problem = bag_directory_problem(args.bag) if args.bag is not None else None
    if problem is not None:
        print(f"launch.sh: --bag: {problem}", file=sys.stderr)
        return 2
    print(f"{rate:g}")
    print(gait.provenance.describe())
    return 0


if __name__ == "__main__":
    sys.exit(main())
