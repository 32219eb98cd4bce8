"""Check launch inputs before any node starts: exit 2 with a message naming the problem.

``python -m stack_common.preflight [--params FILE.yaml] [--gait FILE.csv] [--bag DIR]
[--duration S] [--scale K] [--write-params OUT.yaml]`` prints the controller rate (Hz) from
the parameter file on success, for the launch script to hand to the plant and the reference
node. ``--duration``
and ``--scale`` are checked against the ranges the sim node's parameters have.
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


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="launch.sh preflight")
    parser.add_argument("--params", type=Path)
    parser.add_argument("--gait", type=Path)
    parser.add_argument("--bag", type=Path)
    parser.add_argument("--write-params", type=Path)
    parser.add_argument("--duration", type=float)
    parser.add_argument("--scale", type=float)
    args = parser.parse_args(argv)
    rate = 1000.0
    try:
        if args.duration is not None:
            TRIAL_DURATION_S.check("--duration", args.duration)
        if args.scale is not None:
            SCALE.check("--scale", args.scale)
        if args.params is not None:
            params = load_parameters(args.params)
            rate = params.node["rate_hz"]
            if args.write_params is not None:
                dump_parameters(params, args.write_params, f"{args.params}, for any namespace",
                                node_key=ANY_NAMESPACE_KEY)
        if args.gait is not None:
            load_gait(args.gait)
    except (ParameterFileError, GaitFileError, ValueError) as exc:
        print(f"launch.sh: {exc}", file=sys.stderr)
        return 2
    if args.bag is not None and args.bag.exists() and (not args.bag.is_dir() or any(args.bag.iterdir())):
        print(f"launch.sh: --bag {args.bag} exists and is not an empty directory", file=sys.stderr)
        return 2
    print(f"{rate:g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
