"""Poses: rotation vectors to matrices and back, the hand configuration, composition."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from flexflip_cli.geometry import Pose, hand_in_strip, hand_targets, rotvec_matrix

finite = st.floats(-1e3, 1e3)
# Rotation vectors of every size: below the small-angle switch, ordinary, and near a half turn.
angles = st.one_of(st.floats(0, 1e-7), st.floats(1e-7, math.pi), st.floats(math.pi - 1e-6, math.pi))
directions = st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)).filter(
    lambda v: math.hypot(*v) > 1e-3)


def rotvec(angle: float, direction: tuple[float, float, float]) -> tuple[float, float, float]:
    n = math.hypot(*direction)
    return tuple(angle * c / n for c in direction)


@given(angles, directions)
def test_rodrigues_matches_scipy(angle, direction):
    rv = rotvec(angle, direction)
    assert np.allclose(rotvec_matrix(rv), Rotation.from_rotvec(rv).as_matrix(), atol=1e-14)


@given(angles, directions, st.tuples(finite, finite, finite))
def test_a_pose_round_trips_through_urs_form(angle, direction, t_mm):
    pose = Pose(t_mm, rotvec(angle, direction))
    again = Pose.from_ur(pose.to_ur())
    assert again.distance_mm(pose) < 1e-9
    assert np.allclose(again.matrix(), pose.matrix(), atol=1e-12)
    fresh = Pose.from_matrix(pose.matrix())  # the rotation vector recomputed from the matrix
    assert np.allclose(Pose(fresh.t_mm, fresh.rotvec).matrix(), pose.matrix(), atol=1e-12)


@given(st.floats(0, 150), st.floats(0, 200), st.floats(-45, 45))
def test_the_hand_pose_is_a_turn_about_y_of_the_palm_facing_down(x_mm, z_mm, theta_deg):
    expected = (Rotation.from_euler("y", theta_deg, degrees=True)
                * Rotation.from_euler("x", 180.0, degrees=True)).as_matrix()
    hand = hand_in_strip(x_mm, z_mm, theta_deg)
    assert np.allclose(hand.matrix()[:3, :3], expected, atol=1e-14)
    assert hand.t_mm == (x_mm, 0.0, z_mm)
    # The tool z axis points down at θ = 0 and tips towards the strip's tip (−X) as θ grows.
    tool_z = hand.axis(2)
    assert tool_z[2] == pytest.approx(-math.cos(math.radians(theta_deg)))
    assert tool_z[0] == pytest.approx(-math.sin(math.radians(theta_deg)))


@given(st.tuples(finite, finite, finite), angles, directions, st.tuples(finite, finite, finite))
def test_composition_and_inverse(t1, angle, direction, t2):
    a = Pose(t1, rotvec(angle, direction))
    b = Pose(t2, rotvec(angle / 2, direction[::-1]))
    ab = a @ b
    assert np.allclose(ab.apply([1.0, 2.0, 3.0]), a.apply(b.apply([1.0, 2.0, 3.0])), atol=1e-9)
    assert (ab @ ab.inverse()).distance_mm(Pose()) < 1e-9
    moved = ab.offset(1.0, -2.0, 3.0)
    assert np.allclose(np.subtract(moved.t_mm, ab.t_mm), (1.0, -2.0, 3.0), atol=1e-9)
    assert np.array_equal(moved.matrix()[:3, :3], ab.matrix()[:3, :3])


@given(st.tuples(finite, finite, finite), angles, directions, st.floats(0, 150), st.floats(0, 200),
       st.floats(-45, 45), st.floats(0, 100))
def test_the_hand_targets_in_floats_are_the_matrix_product(t_mm, angle, direction, x_mm, z_mm, theta_deg, lift_mm):
    strip = Pose(t_mm, rotvec(angle, direction))
    pre, target = hand_targets(strip, x_mm, z_mm, theta_deg, lift_mm)
    product = strip.matrix() @ hand_in_strip(x_mm, z_mm, theta_deg).matrix()
    assert np.allclose(target.matrix(), product, atol=1e-9)
    # The pre-approach pose: the same orientation, lifted along the strip's Z.
    assert np.array_equal(pre.matrix()[:3, :3], target.matrix()[:3, :3])
    assert np.allclose(np.subtract(pre.t_mm, target.t_mm), lift_mm * strip.axis(2), atol=1e-9)
    assert np.allclose(Pose.from_ur(target.to_ur()).matrix(), product, atol=1e-9)


@given(st.tuples(finite, finite, finite), angles, directions, st.tuples(finite, finite, finite))
def test_a_pose_built_lazily_equals_one_built_from_its_matrix(t_mm, angle, direction, d_mm):
    pose = Pose(t_mm, rotvec(angle, direction))
    moved = pose.offset(*d_mm)  # before any matrix exists
    assert moved == Pose.from_matrix(moved.matrix()) and hash(moved) == hash(Pose.from_matrix(moved.matrix()))
    assert np.array_equal(moved.matrix()[:3, :3], pose.matrix()[:3, :3])
    assert moved.rotvec == pose.rotvec
    with pytest.raises(ValueError):
        Pose((1.0, 2.0), (0.0, 0.0, 0.0))
