"""The URDF (leg_description.urdf) against the project's model, with Pinocchio as the oracle.

Pinocchio builds the rigid-body dynamics from the URDF alone (CRBA for M(q), RNEA for
g(q) and C(q, q̇) q̇); prosthesis_core.model writes Eqs. 1, 13–15 out by hand. The two
agreeing to 1e-9 over random states proves both the URDF (masses, centres of mass,
inertias, axes and signs) and the model's matrices. The GRF mapping Te of Eq. 5 and the
sole depth Lz of Eq. 2 are checked against Pinocchio's frame kinematics the same way.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from leg_description.kinematics import JointTree, rotate
from leg_description.urdf import BASE_FRAME, SOLE_FRAME, TREADMILL_FRAME, leg_urdf
from prosthesis_core import model
from prosthesis_core.data_files import data_file
from prosthesis_core.params import LegParams, TreadmillParams
from stack_contract.names import JOINT_NAMES

TOL = 1e-9
angles = st.floats(-2 * math.pi, 2 * math.pi, allow_nan=False)
speeds = st.floats(-20.0, 20.0, allow_nan=False)
states = st.tuples(st.floats(-0.5, 0.5), angles, angles, speeds, speeds, speeds)


def pinocchio_model(urdf: str, leg: LegParams) -> tuple[pin.Model, pin.Data]:
    robot = pin.buildModelFromXML(urdf)
    robot.gravity.linear = np.array([0.0, 0.0, -leg.g])  # z up: gravity along −z
    return robot, robot.createData()


NOMINAL = LegParams()
ROBOT, DATA = pinocchio_model(leg_urdf(NOMINAL), NOMINAL)


def pin_terms(robot, data, q, dq):
    m = pin.crba(robot, data, q)
    m = np.triu(m) + np.triu(m, 1).T  # CRBA fills the upper triangle
    g = pin.computeGeneralizedGravity(robot, data, q).copy()
    coriolis = pin.nonLinearEffects(robot, data, q, dq) - g
    c = pin.computeCoriolisMatrix(robot, data, q, dq).copy()
    return m, g, coriolis, c


def split(state):
    return np.array(state[:3]), np.array(state[3:])


def test_joints_are_named_and_ordered_as_on_joint_states():
    assert tuple(ROBOT.names)[1:] == JOINT_NAMES
    assert ROBOT.nq == ROBOT.nv == 3


@settings(max_examples=100, deadline=None)
@given(states)
def test_mass_matrix_gravity_and_coriolis_vector_equal_the_model(state):
    q, dq = split(state)
    m, c, g, _ = model.matrices(q, dq, NOMINAL.as_array())
    m_pin, g_pin, coriolis_pin, _ = pin_terms(ROBOT, DATA, q, dq)
    np.testing.assert_allclose(m, m_pin, rtol=0, atol=TOL)
    np.testing.assert_allclose(g, g_pin, rtol=0, atol=TOL)
    np.testing.assert_allclose(c @ dq, coriolis_pin, rtol=0, atol=TOL)


@settings(max_examples=100, deadline=None)
@given(states)
def test_coriolis_matrix_is_pinocchios_factorisation(state):
    """Not only C q̇: the model's C(q, q̇) is Pinocchio's (Ṁ − 2C skew), entry by entry,
    so Y(q, q̇, v, v̇) p = M v̇ + C(q, q̇) v + g + R holds for v ≠ q̇ too (next test)."""
    q, dq = split(state)
    _, c, _, _ = model.matrices(q, dq, NOMINAL.as_array())
    np.testing.assert_allclose(c, pin_terms(ROBOT, DATA, q, dq)[3], rtol=0, atol=TOL)


@settings(max_examples=100, deadline=None)
@given(states, st.tuples(speeds, speeds, speeds), st.tuples(speeds, speeds, speeds))
def test_regressor_times_p_is_pinocchios_dynamics(state, v, dv):
    """Eq. 13 with the URDF's dynamics: Y p = M v̇ + C(q, q̇) v + g + R(q̇)."""
    q, dq = split(state)
    v, dv = np.array(v), np.array(dv)
    p = np.empty(model.N_PARAMS)
    model.parameter_vector(NOMINAL.as_array(), p)
    y = np.empty((3, model.N_PARAMS))
    model.regressor(q, dq, v, dv, NOMINAL.g, y)
    m, g, _, c = pin_terms(ROBOT, DATA, q, dq)
    friction = ROBOT.friction * np.sign(dq) + ROBOT.damping * dq
    np.testing.assert_allclose(y @ p, m @ dv + c @ v + g + friction, rtol=0, atol=1e-8)


@settings(max_examples=50, deadline=None)
@given(st.tuples(speeds, speeds, speeds))
def test_joint_dynamics_are_r_of_eq1(dq):
    """<dynamics>: Coulomb friction f on the hip slide, viscous damping b at the thigh, none at the knee."""
    dq = np.array(dq)
    _, _, _, r = model.matrices(np.zeros(3), dq, NOMINAL.as_array())
    np.testing.assert_allclose(ROBOT.friction * np.sign(dq) + ROBOT.damping * dq, r, rtol=0, atol=TOL)


@pytest.mark.parametrize("scale", [0.7, 1.3])
def test_a_scaled_leg_agrees_too(scale):
    """The robustness study's plants: the generator follows every parameter, not just the nominal ones."""
    leg = NOMINAL.scaled(scale)
    robot, data = pinocchio_model(leg_urdf(leg), leg)
    rng = np.random.default_rng(20150101)
    for _ in range(50):
        q, dq = rng.uniform(-3, 3, 3), rng.uniform(-10, 10, 3)
        m, c, g, r = model.matrices(q, dq, leg.as_array())
        m_pin, g_pin, coriolis_pin, _ = pin_terms(robot, data, q, dq)
        np.testing.assert_allclose(m, m_pin, rtol=0, atol=TOL)
        np.testing.assert_allclose(g, g_pin, rtol=0, atol=TOL)
        np.testing.assert_allclose(c @ dq, coriolis_pin, rtol=0, atol=TOL)
        np.testing.assert_allclose(robot.friction * np.sign(dq) + robot.damping * dq, r, rtol=0, atol=TOL)


def with_inertias(urdf: str, ixx: float, izz: float) -> str:
    root = ET.fromstring(urdf)
    for inertia in root.iter("inertia"):
        inertia.set("ixx", repr(ixx))
        inertia.set("izz", repr(izz + float(inertia.get("iyy"))))
    return ET.tostring(root, encoding="unicode")


def test_the_display_only_inertias_do_not_enter_the_dynamics():
    """Table I gives only the sagittal inertias: the URDF's x and z ones (and the carriage's)
    are placeholders, which is sound only because the planar dynamics never see them."""
    robot, data = pinocchio_model(with_inertias(leg_urdf(NOMINAL), 0.5, 0.25), NOMINAL)
    rng = np.random.default_rng(7)
    for _ in range(20):
        q, dq = rng.uniform(-3, 3, 3), rng.uniform(-10, 10, 3)
        for ours, theirs in zip(pin_terms(ROBOT, DATA, q, dq), pin_terms(robot, data, q, dq), strict=True):
            np.testing.assert_allclose(ours, theirs, rtol=0, atol=TOL)


def test_a_thigh_centre_of_mass_c2_from_the_hip_is_not_eq14():
    """Why the URDF puts the thigh's centre of mass at l2 + c2 from the hip (beyond the knee):
    Eq. 14's p2 = m2 (l2 + c2) + m3 l2 and p4 ∋ m2 (l2 + c2)² say so. The other reading of
    Table I ("Center of mass on thigh 0.09 m" from the hip) changes M22 by
    m2 ((l2 + c2)² − c2²) = 2.20 kg·m², far outside any tolerance."""
    leg = NOMINAL
    root = ET.fromstring(leg_urdf(leg))
    thigh = next(link for link in root.iter("link") if link.get("name") == "thigh_link")
    thigh.find("inertial/origin").set("xyz", f"{leg.c2!r} 0 0")
    robot, data = pinocchio_model(ET.tostring(root, encoding="unicode"), leg)
    q = np.array([0.0, 1.13, 0.09])
    m_model = model.matrices(q, np.zeros(3), leg.as_array())[0]
    m_other = pin_terms(robot, data, q, np.zeros(3))[0]
    expected = leg.m2 * ((leg.l2 + leg.c2) ** 2 - leg.c2 ** 2)
    assert m_model[1, 1] - m_other[1, 1] == pytest.approx(expected, abs=1e-9)
    assert expected == pytest.approx(2.20, abs=0.005)


def frame_placement(robot, data, q, frame: str) -> pin.SE3:
    pin.framesForwardKinematics(robot, data, q)
    return data.oMf[robot.getFrameId(frame)]


@settings(max_examples=100, deadline=None)
@given(states)
def test_sole_depth_below_the_treadmill_is_eq2(state):
    """The foot_sole frame, seen from the treadmill frame: z = s_z − Lz (Eq. 2), x = l2 c2 + l3 c23."""
    q, _ = split(state)
    tread = TreadmillParams()
    sole = frame_placement(ROBOT, DATA, q, SOLE_FRAME)
    belt = frame_placement(ROBOT, DATA, q, TREADMILL_FRAME)
    in_belt = belt.actInv(sole).translation
    depth = model.foot_depth(q, NOMINAL.l2, NOMINAL.l3)
    assert in_belt[2] == pytest.approx(tread.s_z - depth, abs=TOL)
    forward = NOMINAL.l2 * math.cos(q[1]) + NOMINAL.l3 * math.cos(q[1] + q[2])
    assert in_belt[0] == pytest.approx(forward, abs=TOL)
    assert in_belt[1] == pytest.approx(0.0, abs=TOL)


@settings(max_examples=100, deadline=None)
@given(states, st.floats(0.0, 5000.0))
def test_grf_torque_of_eq5_is_the_sole_jacobian_transpose(state, fz):
    """/grf carries the belt's force on the foot in the treadmill frame: (−Fx, 0, Fz) with
    Fx = β Fz. Its generalised force is Jᵀ F at the sole, and Eq. 1's −Te must be exactly that."""
    q, _ = split(state)
    fx = TreadmillParams().beta * fz
    pin.computeJointJacobians(ROBOT, DATA, q)
    pin.framesForwardKinematics(ROBOT, DATA, q)
    jac = pin.getFrameJacobian(ROBOT, DATA, ROBOT.getFrameId(SOLE_FRAME), pin.LOCAL_WORLD_ALIGNED)[:3]
    te = np.empty(3)
    model.grf_joint_torque(q, fx, fz, NOMINAL.l2, NOMINAL.l3, te)
    np.testing.assert_allclose(-te, jac.T @ np.array([-fx, 0.0, fz]), rtol=0, atol=1e-8)


@settings(max_examples=100, deadline=None)
@given(states)
def test_joint_tree_transforms_compose_to_pinocchios_placements(state):
    """leg_description.kinematics (what /tf publishes) against Pinocchio's forward kinematics."""
    q, _ = split(state)
    tree = JointTree(leg_urdf(NOMINAL))
    assert tree.moving_names == JOINT_NAMES
    by_child = {t.child: t for t in tree.transforms(q) + tree.static_transforms()}
    for frame in (SOLE_FRAME, TREADMILL_FRAME, "shank_link"):
        translation, rotation, link = np.zeros(3), (0.0, 0.0, 0.0, 1.0), frame
        while link != BASE_FRAME:  # compose child → root
            t = by_child[link]
            translation = np.array(t.translation) + np.array(rotate(t.rotation, tuple(translation)))
            x, y, z, w = t.rotation
            rx, ry, rz, rw = rotation
            rotation = (w * rx + x * rw + y * rz - z * ry, w * ry - x * rz + y * rw + z * rx,
                        w * rz + x * ry - y * rx + z * rw, w * rw - x * rx - y * ry - z * rz)
            link = t.parent
        placement = frame_placement(ROBOT, DATA, q, frame)
        np.testing.assert_allclose(translation, placement.translation, rtol=0, atol=TOL)
        quat = pin.Quaternion(placement.rotation)
        ours = np.array(rotation)
        theirs = np.array([quat.x, quat.y, quat.z, quat.w])
        assert min(np.abs(ours - theirs).max(), np.abs(ours + theirs).max()) < TOL


def test_the_shipped_urdf_is_the_generated_one():
    """urdf/prosthesis_leg.urdf is what `python -m leg_description --urdf` writes from Table I."""
    assert data_file("urdf/prosthesis_leg.urdf").read_text() == leg_urdf()
