"""Pose, PoseStamped, PoseWithCovarianceStamped and Odometry bridges and covariance conventions."""
from __future__ import annotations

import numpy as np
import pytest

from cyberloc_ros.geometry import make_transform, rotmat_from_quat_xyzw
from msg_bridges import (
    OdometryRecord,
    PoseBridgeError,
    StampedPoseWithCovariance,
    StampedTransform,
    TimeBridgeError,
    gtsam_covariance_from_ros,
    odometry_to_record,
    pose_stamped_to_record,
    pose_to_transform,
    pose_with_covariance_stamped_to_record,
    record_to_odometry,
    record_to_pose_stamped,
    record_to_pose_with_covariance_stamped,
    ros_covariance_from_gtsam,
    transform_to_pose,
)

STAMP_NS = 1_585_312_345_123_456_789


def _random_transform(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return make_transform(rotmat_from_quat_xyzw(q / np.linalg.norm(q)), rng.uniform(-50, 50, size=3))


def _random_covariance(rng: np.random.Generator) -> np.ndarray:
    a = rng.normal(size=(6, 6)) * np.array([0.5, 0.5, 0.5, 0.01, 0.01, 0.01])
    return a @ a.T


def _pose_msg(types, xyz, quat_xyzw):
    return types.Pose(position=types.Point(x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2])),
                      orientation=types.Quaternion(x=float(quat_xyzw[0]), y=float(quat_xyzw[1]),
                                                   z=float(quat_xyzw[2]), w=float(quat_xyzw[3])))


def _assert_rotation(transform: np.ndarray) -> None:
    r = transform[:3, :3]
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-12)
    np.testing.assert_array_equal(transform[3], [0, 0, 0, 1])


def _rotvec(r: np.ndarray) -> np.ndarray:
    """Rotation vector of a rotation close to identity (first order)."""
    return 0.5 * np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])


def test_transform_pose_round_trip_keeps_the_transform(types, rng) -> None:
    for _ in range(20):
        parent_from_child = _random_transform(rng)
        msg = transform_to_pose(parent_from_child, types)
        assert msg.orientation.w >= 0
        out = pose_to_transform(msg)
        _assert_rotation(out)
        np.testing.assert_allclose(out, parent_from_child, atol=1e-12)


def test_pose_to_transform_uses_x_y_z_w_quaternion_order(types) -> None:
    half = np.sqrt(0.5)
    out = pose_to_transform(_pose_msg(types, [1.0, 2.0, 3.0], [0.0, 0.0, half, half]))  # yaw +90 deg
    np.testing.assert_allclose(out[:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)
    np.testing.assert_array_equal(out[:3, 3], [1.0, 2.0, 3.0])


def test_a_slightly_non_unit_quaternion_within_tolerance_is_normalised(types) -> None:
    out = pose_to_transform(_pose_msg(types, [0, 0, 0], [0.0, 0.0, 0.0, 1.0009]))
    np.testing.assert_allclose(out, np.eye(4), atol=1e-15)


@pytest.mark.parametrize("quat_xyzw", [[0.0, 0.0, 0.0, 1.002], [0.0, 0.0, 0.0, 0.0], [0.5, 0.5, 0.5, 0.5 * 0.99]])
def test_non_unit_quaternions_are_rejected_naming_the_orientation_field(types, quat_xyzw) -> None:
    with pytest.raises(PoseBridgeError, match=r"pose\.orientation: quaternion .* (norm|zero)"):
        pose_to_transform(_pose_msg(types, [0, 0, 0], quat_xyzw))


@pytest.mark.parametrize(("xyz", "quat_xyzw", "field"), [
    ([np.nan, 0, 0], [0, 0, 0, 1], "position"),
    ([0, np.inf, 0], [0, 0, 0, 1], "position"),
    ([0, 0, 0], [0, np.nan, 0, 1], "orientation"),
])
def test_non_finite_poses_are_rejected_naming_the_field(types, xyz, quat_xyzw, field) -> None:
    with pytest.raises(PoseBridgeError, match=rf"pose\.{field} = .* has non-finite values"):
        pose_to_transform(_pose_msg(types, xyz, quat_xyzw))


@pytest.mark.parametrize(("transform", "match"), [
    (np.diag([1.0, 1.0, 2.0, 1.0]), r"parent_from_child is not a rigid transform"),
    (np.diag([1.0, 1.0, -1.0, 1.0]), r"parent_from_child is not a rigid transform"),
    (np.full((4, 4), np.nan), r"parent_from_child has non-finite entries"),
    (np.eye(3), r"parent_from_child: t.shape=\(3, 3\) but expected \(4, 4\)"),
])
def test_transform_to_pose_rejects_non_rigid_transforms(types, transform, match) -> None:
    with pytest.raises(PoseBridgeError, match=match):
        transform_to_pose(transform, types)


def test_pose_stamped_round_trips_through_a_stamped_transform(types, rng) -> None:
    rec = StampedTransform(stamp_ns=STAMP_NS, parent_frame="map", child_frame="cam0",
                           parent_from_child=_random_transform(rng))
    msg = record_to_pose_stamped(rec, types)
    assert msg.header.frame_id == "map"
    out = pose_stamped_to_record(msg, "cam0")
    assert (out.stamp_ns, out.parent_frame, out.child_frame) == (STAMP_NS, "map", "cam0")
    np.testing.assert_allclose(out.parent_from_child, rec.parent_from_child, atol=1e-12)


def test_pose_with_covariance_round_trips_and_keeps_the_covariance_bit_exact(types, rng) -> None:
    cov = _random_covariance(rng)
    rec = StampedPoseWithCovariance(stamp_ns=STAMP_NS, parent_frame="map", child_frame="base_link",
                                    parent_from_child=_random_transform(rng), covariance_ros=cov)
    msg = record_to_pose_with_covariance_stamped(rec, types)
    np.testing.assert_array_equal(np.asarray(msg.pose.covariance), cov.reshape(36))  # row-major
    out = pose_with_covariance_stamped_to_record(msg, "base_link")
    np.testing.assert_array_equal(out.covariance_ros, cov)
    np.testing.assert_allclose(out.parent_from_child, rec.parent_from_child, atol=1e-12)
    assert (out.stamp_ns, out.parent_frame, out.child_frame) == (STAMP_NS, "map", "base_link")


def test_odometry_round_trips_through_an_odometry_record(types, rng) -> None:
    rec = OdometryRecord(stamp_ns=STAMP_NS, parent_frame="odom", child_frame="base_link",
                         parent_from_child=_random_transform(rng), pose_covariance_ros=_random_covariance(rng),
                         linear_velocity=[1.5, -0.1, 0.0], angular_velocity=[0.0, 0.01, 0.3],
                         twist_covariance_ros=np.diag([0.1, 0.1, 0.1, 0.01, 0.01, 0.01]))
    msg = record_to_odometry(rec, types)
    assert (msg.header.frame_id, msg.child_frame_id) == ("odom", "base_link")
    assert (msg.twist.twist.linear.x, msg.twist.twist.angular.z) == (1.5, 0.3)
    out = odometry_to_record(msg)
    np.testing.assert_allclose(out.parent_from_child, rec.parent_from_child, atol=1e-12)
    out_exact = OdometryRecord(**{**out.__dict__, "parent_from_child": rec.parent_from_child})
    assert out_exact == rec


def test_records_compare_by_value_and_are_read_only(rng) -> None:
    t = _random_transform(rng)
    a = StampedTransform(stamp_ns=1, parent_frame="map", child_frame="cam0", parent_from_child=t)
    assert a == StampedTransform(stamp_ns=1, parent_frame="map", child_frame="cam0", parent_from_child=t.copy())
    assert a != StampedTransform(stamp_ns=2, parent_frame="map", child_frame="cam0", parent_from_child=t)
    t[0, 3] += 1.0
    assert a.parent_from_child[0, 3] != t[0, 3]  # the record holds its own copy
    with pytest.raises(ValueError, match="read-only"):
        a.parent_from_child[0, 0] = 2.0


@pytest.mark.parametrize(("cov", "match"), [
    (np.eye(6) + np.triu(np.full((6, 6), 0.1), 1), r"covariance_ros is not symmetric.*\(C \+ C\^T\) / 2"),
    (np.diag([1.0, 1.0, 1.0, 1.0, 1.0, np.nan]), r"covariance_ros has non-finite entries"),
    (np.diag([1.0, 1.0, -1.0, 1.0, 1.0, 1.0]), r"covariance_ros is not positive semi-definite"),
    (np.array([[1.0, 2.0], [2.0, 1.0]]), r"covariance_ros: c.shape=\(2, 2\) but expected \(6, 6\) or \(36,\)"),
])
def test_records_reject_bad_covariances_naming_the_field(rng, cov, match) -> None:
    with pytest.raises(PoseBridgeError, match=r"StampedPoseWithCovariance\." + match):
        StampedPoseWithCovariance(stamp_ns=0, parent_frame="map", child_frame="base_link",
                                  parent_from_child=np.eye(4), covariance_ros=cov)


def test_a_bad_covariance_in_a_message_is_rejected_naming_the_message_field(types) -> None:
    rec = StampedPoseWithCovariance(stamp_ns=0, parent_frame="map", child_frame="base_link",
                                    parent_from_child=np.eye(4), covariance_ros=np.eye(6))
    msg = record_to_pose_with_covariance_stamped(rec, types)
    bad = np.eye(6).reshape(36)
    bad[1] = 0.5  # C[0, 1] without C[1, 0]
    msg.pose.covariance = bad
    with pytest.raises(PoseBridgeError, match=r"PoseWithCovarianceStamped\.pose\.covariance is not symmetric"):
        pose_with_covariance_stamped_to_record(msg, "base_link")


def test_records_reject_bad_stamps_frames_and_velocities() -> None:
    with pytest.raises(TimeBridgeError, match=r"StampedTransform\.stamp_ns=-1"):
        StampedTransform(stamp_ns=-1, parent_frame="map", child_frame="cam0", parent_from_child=np.eye(4))
    with pytest.raises(PoseBridgeError, match=r"StampedTransform\.child_frame=None must be a str"):
        StampedTransform(stamp_ns=0, parent_frame="map", child_frame=None, parent_from_child=np.eye(4))
    with pytest.raises(PoseBridgeError, match=r"OdometryRecord\.linear_velocity = \[nan, 0.0, 0.0\]"):
        OdometryRecord(stamp_ns=0, parent_frame="odom", child_frame="base_link", parent_from_child=np.eye(4),
                       pose_covariance_ros=np.eye(6), linear_velocity=[np.nan, 0.0, 0.0],
                       angular_velocity=[0.0, 0.0, 0.0], twist_covariance_ros=np.eye(6))


def test_gtsam_to_ros_covariance_swaps_rotation_and_translation_blocks() -> None:
    gtsam_cov = np.diag([1e-4, 2e-4, 3e-4, 4.0, 5.0, 6.0])
    gtsam_cov[0, 3] = gtsam_cov[3, 0] = 1e-3  # rot x with trans x
    ros = ros_covariance_from_gtsam(gtsam_cov)
    np.testing.assert_array_equal(np.diag(ros), [4.0, 5.0, 6.0, 1e-4, 2e-4, 3e-4])
    assert ros[0, 3] == ros[3, 0] == 1e-3
    np.testing.assert_array_equal(gtsam_covariance_from_ros(ros), gtsam_cov)


def test_covariance_conversion_with_a_pose_round_trips(rng) -> None:
    for _ in range(10):
        world_from_body, gtsam_cov = _random_transform(rng), _random_covariance(rng)
        ros = ros_covariance_from_gtsam(gtsam_cov, world_from_body)
        np.testing.assert_array_equal(ros, ros.T)
        np.testing.assert_allclose(gtsam_covariance_from_ros(ros, world_from_body), gtsam_cov, atol=1e-15)


def test_body_frame_uncertainty_is_expressed_in_parent_axes(rng) -> None:
    # Forward (body x) uncertainty of a robot facing world +y must appear along world y.
    yaw90 = make_transform([[0, -1, 0], [1, 0, 0], [0, 0, 1]], [10.0, 0.0, 0.0])
    gtsam_cov = np.diag([1e-6, 1e-6, 1e-2, 4.0, 0.01, 0.01])  # [rot xyz, trans xyz] in body axes
    ros = ros_covariance_from_gtsam(gtsam_cov, yaw90)
    np.testing.assert_allclose(np.diag(ros), [0.01, 4.0, 0.01, 1e-6, 1e-6, 1e-2], atol=1e-15)


def test_ros_covariance_matches_the_spread_of_body_frame_perturbations_measured_in_the_parent(rng) -> None:
    # gtsam perturbs on the right: world_from_body * Exp([w, v]). For a small xi the parent-frame
    # change is eta = [dt, dtheta]; a rank-1 covariance xi xi^T must map to eta eta^T.
    world_from_body = _random_transform(rng)
    xi = rng.normal(size=6) * 1e-6
    w, v = xi[:3], xi[3:]
    angle = np.linalg.norm(w)
    body_delta = make_transform(rotmat_from_quat_xyzw([*(np.sin(angle / 2) * w / angle), np.cos(angle / 2)]), v)
    perturbed = world_from_body @ body_delta
    eta = np.concatenate([perturbed[:3, 3] - world_from_body[:3, 3],
                          _rotvec(perturbed[:3, :3] @ world_from_body[:3, :3].T)])
    ros = ros_covariance_from_gtsam(np.outer(xi, xi), world_from_body)
    np.testing.assert_allclose(ros, np.outer(eta, eta), rtol=0, atol=1e-18)


def test_covariance_conversions_reject_bad_input() -> None:
    with pytest.raises(PoseBridgeError, match=r"gtsam Pose3 covariance is not symmetric"):
        ros_covariance_from_gtsam(np.triu(np.ones((6, 6))))
    with pytest.raises(PoseBridgeError, match=r"ROS pose covariance has non-finite entries"):
        gtsam_covariance_from_ros(np.full(36, np.inf))
    with pytest.raises(PoseBridgeError, match=r"world_from_body is not a rigid transform"):
        ros_covariance_from_gtsam(np.eye(6), np.diag([2.0, 1.0, 1.0, 1.0]))
