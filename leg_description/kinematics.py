"""A URDF's joint tree as transforms, as robot_state_publisher computes them.

Each joint gives the transform from its parent link to its child link: the joint's
<origin> (xyz, then fixed-axis roll-pitch-yaw) followed by its motion, a rotation about
<axis> by the joint position (revolute, continuous) or a translation along it (prismatic).
Fixed joints are published once on /tf_static, moving ones on /tf with every joint state.
No rclpy here: ``leg_description.node`` turns these into messages.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass

MOVING_KINDS = ("revolute", "continuous", "prismatic")
KINDS = MOVING_KINDS + ("fixed",)

Vector = tuple[float, float, float]
Quaternion = tuple[float, float, float, float]  # x, y, z, w (geometry_msgs order)


class UrdfError(ValueError):
    """A robot description this module cannot use; the message says what and where."""


@dataclass(frozen=True)
class Transform:
    parent: str
    child: str
    translation: Vector
    rotation: Quaternion


def quaternion_from_rpy(roll: float, pitch: float, yaw: float) -> Quaternion:
    """URDF's rpy: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy, cr * cp * cy + sr * sp * sy)


def quaternion_about(axis: Vector, angle: float) -> Quaternion:
    s = math.sin(angle / 2)
    return (axis[0] * s, axis[1] * s, axis[2] * s, math.cos(angle / 2))


def multiply(a: Quaternion, b: Quaternion) -> Quaternion:
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz)


def rotate(q: Quaternion, v: Vector) -> Vector:
    x, y, z, w = q
    # v' = v + 2 w (u × v) + 2 u × (u × v), u = (x, y, z)
    tx, ty, tz = 2 * (y * v[2] - z * v[1]), 2 * (z * v[0] - x * v[2]), 2 * (x * v[1] - y * v[0])
    return (v[0] + w * tx + y * tz - z * ty, v[1] + w * ty + z * tx - x * tz,
            v[2] + w * tz + x * ty - y * tx)


def _floats(text: str | None, default: Vector, what: str) -> Vector:
    if text is None:
        return default
    try:
        values = tuple(float(v) for v in text.split())
    except ValueError:
        raise UrdfError(f"{what}: {text!r} is not three numbers") from None
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise UrdfError(f"{what}: {text!r} is not three finite numbers")
    return values  # type: ignore[return-value]


@dataclass(frozen=True)
class UrdfJoint:
    name: str
    kind: str
    parent: str
    child: str
    xyz: Vector
    rotation: Quaternion  # of the joint's origin
    axis: Vector  # unit length

    def transform(self, position: float = 0.0) -> Transform:
        rotation, translation = self.rotation, self.xyz
        if self.kind == "prismatic":
            step = rotate(self.rotation, tuple(a * position for a in self.axis))
            translation = (translation[0] + step[0], translation[1] + step[1], translation[2] + step[2])
        elif self.kind in ("revolute", "continuous"):
            rotation = multiply(self.rotation, quaternion_about(self.axis, position))
        return Transform(self.parent, self.child, translation, rotation)


def _joint(element: ET.Element) -> UrdfJoint:
    name = element.get("name")
    kind = element.get("type")
    if not name:
        raise UrdfError("a <joint> has no name")
    if kind not in KINDS:
        raise UrdfError(f"joint {name!r}: type {kind!r} is not one of {', '.join(KINDS)}")
    parent, child = element.find("parent"), element.find("child")
    if parent is None or child is None or not parent.get("link") or not child.get("link"):
        raise UrdfError(f"joint {name!r}: needs <parent link=...> and <child link=...>")
    origin = element.find("origin")
    zero = (0.0, 0.0, 0.0)
    xyz = _floats(origin.get("xyz") if origin is not None else None, zero, f"joint {name!r} origin xyz")
    rpy = _floats(origin.get("rpy") if origin is not None else None, zero, f"joint {name!r} origin rpy")
    axis_element = element.find("axis")
    axis = _floats(axis_element.get("xyz") if axis_element is not None else None, (1.0, 0.0, 0.0),
                   f"joint {name!r} axis")
    norm = math.sqrt(sum(a * a for a in axis))
    if kind in MOVING_KINDS and norm == 0.0:
        raise UrdfError(f"joint {name!r}: axis has zero length")
    unit = tuple(a / norm for a in axis) if norm else axis
    return UrdfJoint(name, kind, parent.get("link"), child.get("link"), xyz, quaternion_from_rpy(*rpy), unit)


class JointTree:
    """The joints of one URDF, checked to form a tree of its links."""

    def __init__(self, urdf_xml: str) -> None:
        try:
            root = ET.fromstring(urdf_xml)
        except ET.ParseError as exc:
            raise UrdfError(f"robot description is not XML: {exc}") from None
        if root.tag != "robot":
            raise UrdfError(f"robot description's root element is <{root.tag}>, not <robot>")
        self.robot_name = root.get("name", "")
        links = [link.get("name") for link in root.findall("link")]
        if len(set(links)) != len(links):
            raise UrdfError("robot description names a link twice")
        self.joints = tuple(_joint(j) for j in root.findall("joint"))
        names = [j.name for j in self.joints]
        if len(set(names)) != len(names):
            raise UrdfError("robot description names a joint twice")
        children = [j.child for j in self.joints]
        for joint in self.joints:
            for link in (joint.parent, joint.child):
                if link not in links:
                    raise UrdfError(f"joint {joint.name!r} refers to link {link!r}, which is not defined")
        if len(set(children)) != len(children):
            raise UrdfError("a link is the child of two joints: the joints do not form a tree")
        roots = [link for link in links if link not in children]
        if len(roots) != 1:
            raise UrdfError(f"the links must form one tree with one root, found roots {roots}")
        self.root = roots[0]
        self.moving = tuple(j for j in self.joints if j.kind in MOVING_KINDS)
        self.fixed = tuple(j for j in self.joints if j.kind == "fixed")
        self.moving_names = tuple(j.name for j in self.moving)

    def static_transforms(self) -> list[Transform]:
        return [j.transform() for j in self.fixed]

    def transforms(self, positions) -> list[Transform]:
        """The moving joints' transforms, ``positions`` in ``moving_names`` order."""
        return [joint.transform(float(p)) for joint, p in zip(self.moving, positions, strict=True)]
