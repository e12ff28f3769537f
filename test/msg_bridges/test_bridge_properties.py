"""Property tests of the camera_info, pose/odometry/covariance and serialization bridges (hypothesis).

Every bridge either returns a valid result or raises its BridgeError subclass, never anything
else, for any field values; and each to/from pair round-trips.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

import msg_bridges as mb
from cyberloc_ros.bagio import BagError
from cyberloc_ros.bagio import cdr_header_stamp_ns
from cyberloc_ros.camera import PinholeCamera, StereoRig
from cyberloc_ros.geometry import make_transform, rotmat_from_quat_xyzw
from msg_bridges.types import rclpy_types, rosbags_types

SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
ANY_FLOAT = st.floats(allow_nan=True, allow_infinity=True, width=64)
FINITE = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False)
STAMPS = st.integers(min_value=0, max_value=2**31 * 1_000_000_000 - 1)
TYPES = {"rclpy": rclpy_types, "rosbags": rosbags_types}


@pytest.fixture(params=sorted(TYPES))
def types(request: pytest.FixtureRequest) -> mb.MessageTypes:
    """Message classes of each back end."""
    return TYPES[request.param]()


def _rigid(r: np.ndarray) -> None:
    np.testing.assert_allclose(r[:3, :3] @ r[:3, :3].T, np.eye(3), atol=1e-9)
    assert abs(np.linalg.det(r[:3, :3]) - 1.0) < 1e-9
    np.testing.assert_array_equal(r[3], [0, 0, 0, 1])


cameras = st.builds(lambda fx, fy, cx, cy, w, h: PinholeCamera(fx=fx, fy=fy, cx=cx, cy=cy, width=w, height=h),
                    st.floats(1.0, 5000.0), st.floats(1.0, 5000.0), st.floats(0.0, 2000.0), st.floats(0.0, 2000.0),
                    st.integers(1, 4096), st.integers(1, 4096))
quaternions = st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 0.1)


@SETTINGS
@given(cam=cameras, stamp=STAMPS)
def test_camera_info_round_trips_every_valid_pinhole_camera(types: mb.MessageTypes, cam: PinholeCamera,
                                                            stamp: int) -> None:
    back = mb.camera_info_to_pinhole(mb.pinhole_to_camera_info(cam, stamp, "cam0", types))
    np.testing.assert_allclose(back.K, cam.K, rtol=0, atol=0)
    assert (back.width, back.height) == (cam.width, cam.height)


@SETTINGS
@given(k=st.lists(ANY_FLOAT, min_size=9, max_size=9), w=st.integers(-5, 5000), h=st.integers(-5, 5000),
       d=st.lists(ANY_FLOAT, min_size=0, max_size=5))
def test_camera_info_of_any_values_is_a_valid_camera_or_a_camera_info_error(types: mb.MessageTypes, k: list[float],
                                                                            w: int, h: int, d: list[float]) -> None:
    msg = mb.pinhole_to_camera_info(PinholeCamera(fx=100.0, fy=100.0, cx=50.0, cy=40.0, width=100, height=80),
                                    0, "cam0", types)
    msg.k, msg.width, msg.height = np.asarray(k, np.float64), max(w, 0), max(h, 0)
    msg.d = np.asarray(d, np.float64) if types.kind == "rosbags" else [float(x) for x in d]
    try:
        cam = mb.camera_info_to_pinhole(msg)
    except mb.CameraInfoBridgeError:
        return
    assert cam.fx > 0 and cam.fy > 0 and math.isfinite(cam.cx) and math.isfinite(cam.cy)
    assert cam.width > 0 and cam.height > 0


@SETTINGS
@given(cam=cameras, baseline=st.floats(0.01, 2.0), stamp=STAMPS)
def test_stereo_camera_infos_round_trip_the_baseline(types: mb.MessageTypes, cam: PinholeCamera, baseline: float,
                                                     stamp: int) -> None:
    rig = StereoRig(cam0=cam, cam1=cam, cam1_from_cam0=make_transform(np.eye(3), np.array([-baseline, 0.0, 0.0])))
    back = mb.camera_infos_to_stereo_rig(*mb.stereo_rig_to_camera_infos(rig, stamp, types=types))
    np.testing.assert_allclose(back.cam1_from_cam0, rig.cam1_from_cam0, atol=1e-9 * max(1.0, cam.fx))


@SETTINGS
@given(xyz=st.lists(ANY_FLOAT, min_size=3, max_size=3), q=st.lists(ANY_FLOAT, min_size=4, max_size=4))
def test_pose_of_any_values_is_rigid_or_a_pose_error(types: mb.MessageTypes, xyz: list[float],
                                                     q: list[float]) -> None:
    msg = types.Pose(position=types.Point(x=xyz[0], y=xyz[1], z=xyz[2]),
                     orientation=types.Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]))
    try:
        t = mb.pose_to_transform(msg)
    except mb.PoseBridgeError:
        return
    _rigid(t)
    assert np.all(np.isfinite(t))
    assert abs(np.linalg.norm(q) - 1.0) <= 1e-3  # only (near-)unit quaternions are taken


@SETTINGS
@given(q=quaternions, xyz=st.lists(FINITE, min_size=3, max_size=3), stamp=STAMPS)
def test_pose_stamped_round_trips_any_rigid_transform(types: mb.MessageTypes, q: list[float], xyz: list[float],
                                                      stamp: int) -> None:
    q_unit = np.asarray(q) / np.linalg.norm(q)
    t = make_transform(rotmat_from_quat_xyzw(q_unit), np.asarray(xyz))
    rec = mb.StampedTransform(stamp_ns=stamp, parent_frame="map", child_frame="cam0", parent_from_child=t)
    back = mb.pose_stamped_to_record(mb.record_to_pose_stamped(rec, types), "cam0")
    assert back.stamp_ns == stamp and back.parent_frame == "map"
    np.testing.assert_allclose(back.parent_from_child, t, atol=1e-9 * max(1.0, np.abs(xyz).max()))


@SETTINGS
@given(values=st.lists(ANY_FLOAT, min_size=36, max_size=36))
def test_covariance_check_accepts_only_finite_symmetric_psd_matrices(values: list[float]) -> None:
    try:
        c = mb.check_covariance(values)
    except mb.PoseBridgeError:
        return
    assert np.all(np.isfinite(c)) and c.shape == (6, 6)
    scale = max(float(np.abs(c).max()), 1e-300)
    assert np.abs(c - c.T).max() <= 1e-6 * scale + 1e-300
    assert np.linalg.eigvalsh(c).min() >= -1e-6 * scale


@SETTINGS
@given(a=st.lists(st.floats(-3, 3), min_size=36, max_size=36), q=quaternions)
def test_gtsam_and_ros_covariance_orders_are_inverse_conversions(a: list[float], q: list[float]) -> None:
    m = np.asarray(a).reshape(6, 6)
    cov = m @ m.T + 1e-6 * np.eye(6)
    pose = make_transform(rotmat_from_quat_xyzw(np.asarray(q) / np.linalg.norm(q)), np.zeros(3))
    for world in (None, pose):
        ros = mb.ros_covariance_from_gtsam(cov, world)
        np.testing.assert_allclose(mb.gtsam_covariance_from_ros(ros, world), cov, atol=1e-9 * np.abs(cov).max())


@SETTINGS
@given(q=quaternions, xyz=st.lists(FINITE, min_size=3, max_size=3), v=st.lists(FINITE, min_size=6, max_size=6),
       a=st.lists(st.floats(-3, 3), min_size=36, max_size=36), stamp=STAMPS)
def test_odometry_round_trips_pose_twist_and_covariances(types: mb.MessageTypes, q: list[float], xyz: list[float],
                                                         v: list[float], a: list[float], stamp: int) -> None:
    m = np.asarray(a).reshape(6, 6)
    cov = m @ m.T
    t = make_transform(rotmat_from_quat_xyzw(np.asarray(q) / np.linalg.norm(q)), np.asarray(xyz))
    rec = mb.OdometryRecord(stamp_ns=stamp, parent_frame="odom", child_frame="base_link", parent_from_child=t,
                            pose_covariance_ros=cov, linear_velocity=np.asarray(v[:3]),
                            angular_velocity=np.asarray(v[3:]), twist_covariance_ros=cov)
    back = mb.odometry_to_record(mb.record_to_odometry(rec, types))
    assert (back.stamp_ns, back.parent_frame, back.child_frame) == (stamp, "odom", "base_link")
    np.testing.assert_allclose(back.parent_from_child, t, atol=1e-9 * max(1.0, np.abs(xyz).max()))
    np.testing.assert_array_equal(back.pose_covariance_ros, cov)
    np.testing.assert_array_equal(np.r_[back.linear_velocity, back.angular_velocity], v)


@SETTINGS
@given(q=st.lists(ANY_FLOAT, min_size=4, max_size=4))
def test_odometry_with_a_bad_quaternion_is_an_odometry_error_never_a_pose(types: mb.MessageTypes,
                                                                          q: list[float]) -> None:
    assume(not (all(math.isfinite(x) for x in q) and abs(np.linalg.norm(q) - 1.0) <= 1e-3))
    rec = mb.OdometryRecord(stamp_ns=1, parent_frame="odom", child_frame="base_link", parent_from_child=np.eye(4),
                            pose_covariance_ros=np.eye(6), linear_velocity=np.zeros(3),
                            angular_velocity=np.zeros(3), twist_covariance_ros=np.eye(6))
    msg = mb.record_to_odometry(rec, types)
    o = msg.pose.pose.orientation
    o.x, o.y, o.z, o.w = q
    with pytest.raises(mb.PoseBridgeError, match="orientation"):
        mb.odometry_to_record(msg)


@SETTINGS
@given(data=st.binary(max_size=300))
def test_raw_header_stamp_of_any_bytes_is_an_int_or_a_bag_error(data: bytes) -> None:
    try:
        stamp = cdr_header_stamp_ns(data)
    except BagError:
        assert len(data) < 12
        return
    assert isinstance(stamp, int)


@SETTINGS
@given(data=st.binary(max_size=400))
def test_rclpy_deserialisation_of_any_bytes_raises_or_returns_never_crashes(data: bytes) -> None:
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import Image

    try:
        msg = deserialize_message(data, Image)
    except (RuntimeError, ValueError, TypeError):
        return  # what the retrieval node catches for an undecodable image
    try:
        mb.image_to_numpy(msg)
    except mb.BridgeError:
        pass


@SETTINGS
@given(stamp=STAMPS, frame=st.text(max_size=20).filter(lambda s: "\x00" not in s),
       q=quaternions, xyz=st.lists(FINITE, min_size=3, max_size=3))
def test_pose_with_covariance_survives_cdr_between_rclpy_and_rosbags(stamp: int, frame: str, q: list[float],
                                                                     xyz: list[float]) -> None:
    from rclpy.serialization import deserialize_message
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    t = make_transform(rotmat_from_quat_xyzw(np.asarray(q) / np.linalg.norm(q)), np.asarray(xyz))
    rec = mb.StampedPoseWithCovariance(stamp_ns=stamp, parent_frame=frame, child_frame="cam0", parent_from_child=t,
                                       covariance_ros=np.eye(6))
    raw = bytes(ts.serialize_cdr(mb.record_to_pose_with_covariance_stamped(rec, rosbags_types(ts)),
                                 "geometry_msgs/msg/PoseWithCovarianceStamped"))
    assert cdr_header_stamp_ns(raw) == stamp
    cls = type(mb.record_to_pose_with_covariance_stamped(rec, rclpy_types()))
    back = mb.pose_with_covariance_stamped_to_record(deserialize_message(raw, cls), "cam0")
    assert back.stamp_ns == stamp and back.parent_frame == frame
    np.testing.assert_allclose(back.parent_from_child, t, atol=1e-9 * max(1.0, np.abs(xyz).max()))
