"""The Foxglove layout of the live view: the leg in 3D, q against qd per joint, efforts,
GRF and diagnostics. Generated with foxglove-sdk's layout types, so its panel settings are
the app's own; ``python -m live_view.layout --out FILE.json`` writes it, and the shipped
copy is ``share/prosthesis_description/foxglove/prosthesis_leg.json`` (a test keeps the two
equal and checks every plotted path against the topics' message definitions).

q and qd are plotted by header stamp: /reference is published ahead of the sample it is for
(INTERFACES.md), so its receive time is not its sample's time.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import foxglove.layouts as fl

from leg_description.names import ROBOT_DESCRIPTION
from leg_description.urdf import BASE_FRAME
from stack_contract import names as n

UNITS = ("m", "rad", "rad")


def _topic(name: str) -> str:
    """The topic in the root namespace, where launch.sh runs the stack."""
    return "/" + name.lstrip("/")


def _series(value: str, label: str, *, stamped: bool = False) -> fl.PlotSeries:
    method = "headerStamp" if stamped else "receiveTime"
    return fl.PlotSeries(value=value, label=label, timestamp_method=method)


def _plot(title: str, series: list[fl.PlotSeries], y_label: str) -> fl.PlotPanel:
    config = fl.PlotConfig(paths=series, show_legend=True, y_axis_label=y_label)
    return fl.PlotPanel(title=title, config=config)


def _column(*panels) -> fl.SplitContainer:
    return fl.SplitContainer(direction="column", items=[fl.SplitItem(content=p) for p in panels])


def tracking_plot(index: int) -> fl.PlotPanel:
    joint = n.JOINT_NAMES[index]
    return _plot(f"{joint}: q and qd ({UNITS[index]})", [
        _series(f"{_topic(n.JOINT_STATES)}.position[{index}]", f"q {joint}", stamped=True),
        _series(f"{_topic(n.REFERENCE)}.points[0].positions[{index}]", f"qd {joint}", stamped=True),
    ], UNITS[index])


def leg_view() -> fl.ThreeDeePanel:
    urdf = fl.BaseRendererUrdfLayerSettings(
        instance_id="prosthesis-leg-urdf", layer_id="foxglove.Urdf", label="prosthesis leg",
        source_type="topic", topic=_topic(ROBOT_DESCRIPTION), control_mode="transforms")
    return fl.ThreeDeePanel(title="leg (URDF, TF)", config=fl.ThreeDeeConfig(
        follow_tf=BASE_FRAME, layers={urdf.instance_id: urdf}))


def layout() -> fl.Layout:
    efforts = _plot("efforts commanded", [
        _series(f"{_topic(n.COMMANDS)}.data[1]", "τ thigh (N·m)"),
        _series(f"{_topic(n.COMMANDS)}.data[2]", "τ knee (N·m)"),
    ], "N·m")
    hip_force = _plot("hip force commanded", [_series(f"{_topic(n.COMMANDS)}.data[0]", "f hip (N)")], "N")
    grf = _plot("ground reaction force on the foot (treadmill frame)", [
        _series(f"{_topic(n.GRF)}.wrench.force.z", "Fz (up)", stamped=True),
        _series(f"{_topic(n.GRF)}.wrench.force.x", "−Fx (x forward)", stamped=True),
    ], "N")
    diagnostics = fl.DiagnosticsSummaryPanel(title="diagnostics", config=fl.DiagnosticsSummaryConfig(
        topic_to_render=_topic(n.DIAGNOSTICS), sort_by_level=True))
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=1.2, content=leg_view()),
        fl.SplitItem(content=_column(*(tracking_plot(i) for i in range(len(n.JOINT_NAMES))))),
        fl.SplitItem(content=_column(hip_force, efforts, grf, diagnostics)),
    ]))


def layout_json() -> str:
    return layout().to_json() + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m live_view.layout", description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=None, metavar="FILE.json",
                        help="write here (default: stdout)")
    args = parser.parse_args(argv)
    if args.out is None:
        sys.stdout.write(layout_json())
    else:
        args.out.write_text(layout_json())
    return 0


if __name__ == "__main__":
    sys.exit(main())
