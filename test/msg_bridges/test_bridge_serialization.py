"""One bridge for both worlds: CDR bytes from rclpy decode with rosbags and vice versa."""
from __future__ import annotations

from typing import Any, Callable

import numpy as np
import pytest

import msg_bridges as mb
from cyberloc_ros.geometry import make_transform, rotmat_from_quat_xyzw
from msg_bridges.types import rclpy_types, rosbags_types

STAMP_NS = 1_585_312_345_123_456_789


def _rclpy_to_rosbags(msg: Any, typestore: Any) -> Any:
    from rclpy.serialization import serialize_message

    return typestore.deserialize_cdr(serialize_message(msg), _typename(msg))


def _rosbags_to_rclpy(msg: Any, typestore: Any) -> Any:
    from rclpy.serialization import deserialize_message

    cls = getattr(rclpy_types(), type(msg).__name__.split("__")[-1])
    return deserialize_message(bytes(typestore.serialize_cdr(msg, msg.__msgtype__)), cls)


def _typename(rclpy_msg: Any) -> str:
    return f"{type(rclpy_msg).__module__.split('.')[0]}/msg/{type(rclpy_msg).__name__}"


@pytest.fixture(params=["rclpy_to_rosbags", "rosbags_to_rclpy"])
def crossing(request: pytest.FixtureRequest, typestore: Any) -> tuple[Any, Callable[[Any], Any]]:
    """(types to build with, function carrying a message across through CDR bytes)."""
    if request.param == "rclpy_to_rosbags":
        return rclpy_types(), lambda msg: _rclpy_to_rosbags(msg, typestore)
    return rosbags_types(typestore), lambda msg: _rosbags_to_rclpy(msg, typestore)


@pytest.mark.parametrize(("encoding", "shape", "dtype"), [
    ("mono8", (400, 800), np.uint8), ("mono16", (40, 80), np.uint16), ("bgr8", (40, 80, 3), np.uint8)])
def test_images_decode_to_the_same_array_after_crossing(crossing, rng, encoding, shape, dtype) -> None:
    types, cross = crossing
    arr = rng.integers(0, np.iinfo(dtype).max, size=shape, dtype=dtype, endpoint=True)
    msg = cross(mb.numpy_to_image(arr, encoding, STAMP_NS, "cam0", types, step=shape[1] * arr[0, 0].nbytes + 6))
    np.testing.assert_array_equal(mb.image_to_numpy(msg), arr)
    assert mb.msg_stamp_ns(msg.header) == STAMP_NS and msg.header.frame_id == "cam0"


def test_a_deserialised_rosbags_image_decodes_as_a_zero_copy_view(typestore, rng) -> None:
    arr = rng.integers(0, 255, size=(40, 80, 3), dtype=np.uint8)
    bag_msg = _rclpy_to_rosbags(mb.numpy_to_image(arr, "rgb8", 0, "cam0"), typestore)
    out = mb.image_to_numpy(bag_msg)
    assert np.shares_memory(out, bag_msg.data)
    np.testing.assert_array_equal(out, arr)


def test_camera_infos_give_the_same_rig_after_crossing(crossing, fourseasons_rig) -> None:
    types, cross = crossing
    info0, info1 = mb.stereo_rig_to_camera_infos(fourseasons_rig, STAMP_NS, types=types)
    rig = mb.camera_infos_to_stereo_rig(cross(info0), cross(info1))
    assert rig == fourseasons_rig


def test_pointcloud_tables_decode_identically_after_crossing(crossing, rng) -> None:
    types, cross = crossing
    table = np.zeros(50, dtype=[("uv", "f4", (2,)), ("xyz", "f8", (3,)), ("id", "u4"), ("map", "u1")])
    table["uv"], table["xyz"] = rng.uniform(0, 800, (50, 2)), rng.normal(size=(50, 3))
    table["id"], table["map"] = rng.integers(0, 2**32, 50), rng.integers(0, 4, 50)
    out = mb.pointcloud2_to_structured(cross(mb.structured_to_pointcloud2(table, STAMP_NS, "map", types)))
    assert out.dtype == table.dtype
    np.testing.assert_array_equal(out, table)


def test_pose_records_survive_crossing(crossing, rng) -> None:
    types, cross = crossing
    parent_from_child = make_transform(rotmat_from_quat_xyzw([0.1, -0.2, 0.3, 0.9], normalize=True), [1, 2, 3])
    a = rng.normal(size=(6, 6))
    rec = mb.StampedPoseWithCovariance(stamp_ns=STAMP_NS, parent_frame="map", child_frame="base_link",
                                       parent_from_child=parent_from_child, covariance_ros=a @ a.T)
    out = mb.pose_with_covariance_stamped_to_record(
        cross(mb.record_to_pose_with_covariance_stamped(rec, types)), "base_link")
    np.testing.assert_allclose(out.parent_from_child, rec.parent_from_child, atol=1e-12)
    np.testing.assert_array_equal(out.covariance_ros, rec.covariance_ros)
    stamped = mb.StampedTransform(stamp_ns=STAMP_NS, parent_frame="map", child_frame="cam0",
                                  parent_from_child=parent_from_child)
    back = mb.pose_stamped_to_record(cross(mb.record_to_pose_stamped(stamped, types)), "cam0")
    np.testing.assert_allclose(back.parent_from_child, parent_from_child, atol=1e-12)


def test_odometry_survives_crossing(crossing) -> None:
    types, cross = crossing
    rec = mb.OdometryRecord(stamp_ns=STAMP_NS, parent_frame="odom", child_frame="base_link",
                            parent_from_child=np.eye(4), pose_covariance_ros=np.diag([1.0, 2, 3, 4, 5, 6]),
                            linear_velocity=[1.0, 0.0, 0.0], angular_velocity=[0.0, 0.0, 0.25],
                            twist_covariance_ros=np.eye(6) * 0.01)
    assert mb.odometry_to_record(cross(mb.record_to_odometry(rec, types))) == rec


def test_clock_survives_crossing(crossing) -> None:
    types, cross = crossing
    assert mb.clock_to_ns(cross(mb.ns_to_clock(STAMP_NS, types))) == STAMP_NS
