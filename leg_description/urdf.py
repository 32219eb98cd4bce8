"""The leg as a URDF robot model, generated from Table I (``prosthesis_core.params``).

Frames follow REP 103 (x forward, y left, z up); the paper's (Fig. 1) world frame has z
down, so the hip slide's axis is −z and both revolute axes are +y: a rotation by +q about
+y turns a link's x axis from forward towards down, as q2 and q3 turn in the paper.

    base_link ─hip_vertical (prismatic, −z)─▶ hip_carriage ─thigh (revolute, +y)─▶ thigh_link
      │                                                                               │
      └─treadmill_joint (fixed, s_z below)─▶ treadmill          knee (revolute, +y, l2 along x)
                                                                                      ▼
                                         foot_sole ◀─sole_joint (fixed, l3 along x)─ shank_link

The joint names and signs are those of /joint_states (ros2_ws/INTERFACES.md); ``treadmill``
is the frame of /grf. Masses, centres of mass and the sagittal inertias are Table I's as
Eq. 14 uses them: the thigh's centre of mass lies l2 + c2 from the hip axis (EQUATIONS.md
reading: p2 = m2 (l2 + c2) + m3 l2), the shank's c3 from the knee, and I2z, I3z are about
those centres. ``tests/test_urdf_dynamics.py`` checks M(q), g(q), C(q, q̇) q̇, R(q̇) and the
GRF mapping of the URDF (through Pinocchio) against prosthesis_core.model.
"""

from __future__ import annotations

import argparse
import math
import sys
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

from hardware_bridge.safety import SafetyConfig
from prosthesis_core.params import LegParams, TreadmillParams
from rig_emulator.emulator import END_STOPS
from stack_common.cli_args import positive_float
from stack_contract.names import GRF_FRAME, JOINT_NAMES

ROBOT_NAME = "prosthesis_leg"
BASE_FRAME = "base_link"  # fixed to the rig: origin on the hip slide at q1 = 0
TREADMILL_FRAME = GRF_FRAME  # the belt surface, s_z below base_link: the frame of /grf
SOLE_FRAME = "foot_sole"
LINKS = (BASE_FRAME, "hip_carriage", "thigh_link", "shank_link", SOLE_FRAME, TREADMILL_FRAME)


@dataclass(frozen=True)
class JointLimits:
    """The URDF <limit> of each joint (hip_vertical, thigh, knee): travel in m | rad,
    effort in N | N·m, speed in m/s | rad/s.

    Travel: the rig emulator's end stops (rig_emulator.emulator.END_STOPS). Effort: the
    hardware bridge's default effort limits (hardware_bridge.safety.SafetyConfig). Speed:
    Table I gives none; these are about 4x, 4x and 2.3x the peak speeds of the paper's 4 s
    trial on the bundled gait (0.24 m/s, 2.55 rad/s, 6.42 rad/s).
    """

    lower: tuple[float, float, float] = tuple(lo for lo, _ in END_STOPS)
    upper: tuple[float, float, float] = tuple(hi for _, hi in END_STOPS)
    effort: tuple[float, float, float] = SafetyConfig().effort_limit
    velocity: tuple[float, float, float] = (1.0, 10.0, 15.0)

    def __post_init__(self) -> None:
        for name in ("lower", "upper", "effort", "velocity"):
            values = getattr(self, name)
            if len(values) != 3 or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in values):
                raise ValueError(f"JointLimits.{name} must be 3 finite numbers, got {values!r}")
        for joint, lo, hi in zip(JOINT_NAMES, self.lower, self.upper, strict=True):
            if not lo < hi:
                raise ValueError(f"JointLimits: {joint} lower {lo!r} must be below upper {hi!r}")
        for name in ("effort", "velocity"):
            if any(v <= 0 for v in getattr(self, name)):
                raise ValueError(f"JointLimits.{name} must be > 0, got {getattr(self, name)!r}")


# Display only: none of these enter the dynamics (the carriage only translates; the planar
# links turn about y alone, so their x and z inertias do not enter M(q) either: the test
# varies them). The carriage is drawn as a 0.1 m cube and given that cube's inertia.
CARRIAGE_SIZE_M = 0.1
LINK_RADIUS_M = 0.03  # thigh and shank drawn as cylinders
SLENDER_RATIO = 0.05  # the thigh's and shank's inertia about their own long (x) axis, per I_z
SOLE_SIZE_M = (0.02, 0.08, 0.2)  # thin along the shank (x), long across it
BELT_SIZE_M = (1.5, 0.5, 0.02)


def _num(value: float) -> str:
    return repr(float(value))


def _xyz(*values: float) -> str:
    return " ".join(_num(v) for v in values)


def _origin(parent: ET.Element, xyz=(0.0, 0.0, 0.0), rpy=(0.0, 0.0, 0.0)) -> None:
    ET.SubElement(parent, "origin", xyz=_xyz(*xyz), rpy=_xyz(*rpy))


def _inertial(link: ET.Element, mass: float, com_x: float, ixx: float, iyy: float, izz: float) -> None:
    inertial = ET.SubElement(link, "inertial")
    _origin(inertial, (com_x, 0.0, 0.0))
    ET.SubElement(inertial, "mass", value=_num(mass))
    ET.SubElement(inertial, "inertia", ixx=_num(ixx), ixy="0.0", ixz="0.0", iyy=_num(iyy), iyz="0.0",
                  izz=_num(izz))


def _visual(link: ET.Element, geometry: str, origin_xyz, origin_rpy=(0.0, 0.0, 0.0), **size) -> None:
    visual = ET.SubElement(link, "visual")
    _origin(visual, origin_xyz, origin_rpy)
    shape = ET.SubElement(ET.SubElement(visual, "geometry"), geometry)
    for key, value in size.items():
        shape.set(key, value)


def _joint(robot: ET.Element, name: str, kind: str, parent: str, child: str,
           xyz=(0.0, 0.0, 0.0)) -> ET.Element:
    joint = ET.SubElement(robot, "joint", name=name, type=kind)
    _origin(joint, xyz)
    ET.SubElement(joint, "parent", link=parent)
    ET.SubElement(joint, "child", link=child)
    return joint


def _moving(joint: ET.Element, axis, index: int, limits: JointLimits, *, damping=0.0, friction=0.0) -> None:
    ET.SubElement(joint, "axis", xyz=_xyz(*axis))
    ET.SubElement(joint, "limit", lower=_num(limits.lower[index]), upper=_num(limits.upper[index]),
                  effort=_num(limits.effort[index]), velocity=_num(limits.velocity[index]))
    ET.SubElement(joint, "dynamics", damping=_num(damping), friction=_num(friction))


def leg_urdf(leg: LegParams = LegParams(), treadmill: TreadmillParams = TreadmillParams(),
             limits: JointLimits = JointLimits()) -> str:
    """The URDF XML of the leg with these parameters (Table I by default)."""
    robot = ET.Element("robot", name=ROBOT_NAME)
    robot.append(ET.Comment(" Generated by `python -m leg_description.urdf` from Table I "
                            "(prosthesis_core.params); do not edit by hand. "))
    ET.SubElement(robot, "link", name=BASE_FRAME)

    hip = ET.SubElement(robot, "link", name="hip_carriage")
    cube = leg.m1 * CARRIAGE_SIZE_M ** 2 / 6.0
    _inertial(hip, leg.m1, 0.0, cube, cube, cube)
    _visual(hip, "box", (0.0, 0.0, 0.0), size=_xyz(CARRIAGE_SIZE_M, CARRIAGE_SIZE_M, CARRIAGE_SIZE_M))

    rod = (0.0, math.pi / 2, 0.0)  # a URDF cylinder's axis is z: turn it onto the link's x
    thigh = ET.SubElement(robot, "link", name="thigh_link")
    _inertial(thigh, leg.m2, leg.l2 + leg.c2, SLENDER_RATIO * leg.I2z, leg.I2z, leg.I2z)
    _visual(thigh, "cylinder", (leg.l2 / 2, 0.0, 0.0), rod, radius=_num(LINK_RADIUS_M), length=_num(leg.l2))

    shank = ET.SubElement(robot, "link", name="shank_link")
    _inertial(shank, leg.m3, leg.c3, SLENDER_RATIO * leg.I3z, leg.I3z, leg.I3z)
    _visual(shank, "cylinder", (leg.l3 / 2, 0.0, 0.0), rod, radius=_num(LINK_RADIUS_M), length=_num(leg.l3))

    sole = ET.SubElement(robot, "link", name=SOLE_FRAME)
    _visual(sole, "box", (0.0, 0.0, SOLE_SIZE_M[2] / 4), size=_xyz(*SOLE_SIZE_M))
    belt = ET.SubElement(robot, "link", name=TREADMILL_FRAME)
    _visual(belt, "box", (0.0, 0.0, -BELT_SIZE_M[2] / 2), size=_xyz(*BELT_SIZE_M))

    # R(q̇) of Eq. 1: Coulomb friction f on the hip slide, viscous damping b at the thigh.
    hip_joint, thigh_joint, knee_joint = JOINT_NAMES
    _moving(_joint(robot, hip_joint, "prismatic", BASE_FRAME, "hip_carriage"), (0.0, 0.0, -1.0), 0,
            limits, friction=leg.f)
    _moving(_joint(robot, thigh_joint, "revolute", "hip_carriage", "thigh_link"), (0.0, 1.0, 0.0), 1, limits,
            damping=leg.b)
    _moving(_joint(robot, knee_joint, "revolute", "thigh_link", "shank_link", (leg.l2, 0.0, 0.0)),
            (0.0, 1.0, 0.0), 2, limits)
    _joint(robot, "sole_joint", "fixed", "shank_link", SOLE_FRAME, (leg.l3, 0.0, 0.0))
    _joint(robot, "treadmill_joint", "fixed", BASE_FRAME, TREADMILL_FRAME, (0.0, 0.0, -treadmill.s_z))

    ET.indent(robot, space="  ")
    return '<?xml version="1.0"?>\n' + ET.tostring(robot, encoding="unicode") + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m leg_description.urdf",
                                     description="Write the leg's URDF (Table I) to stdout or a file.")
    parser.add_argument("--out", type=Path, default=None, metavar="FILE.urdf",
                        help="write here (default: stdout)")
    parser.add_argument("--scale", type=positive_float, default=1.0, metavar="K",
                        help="the robustness study's plant: uncertain parameters times K (default 1)")
    args = parser.parse_args(argv)
    text = leg_urdf(LegParams().scaled(args.scale) if args.scale != 1.0 else LegParams())
    if args.out is None:
        sys.stdout.write(text)
    else:
        args.out.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
