"""The refiner node alone: selections + odometry in, /cyberloc/pose (+ frame_done, path) out."""
from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from cyberloc_ros.camera import PinholeCamera
from cyberloc_ros.geometry import invert_transform, make_transform
from cyberloc_ros.tables import INLIER_DTYPE, SELECTED_DTYPE, TRACK_DTYPE

pytestmark = pytest.mark.ros

CAM = PinholeCamera(width=800, height=400, fx=501.4757919305817, fy=501.4757919305817, cx=421.7953735163109,
                    cy=167.65799492501083)
T0 = 1_600_000_000_000_000_000
DT = 100_000_000


def _poses(n: int) -> list[np.ndarray]:
    """A camera driving along its optical axis (z), 0.8 m per frame."""
    return [make_transform(np.eye(3), [0.0, 0.0, 0.8 * k]) for k in range(n)]


def _selected(pose: np.ndarray | None, rng: np.random.Generator, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    from cyberloc_ros.geometry import quat_xyzw_from_rotmat

    row = np.zeros(1, SELECTED_DTYPE)
    if pose is None:
        row["map"] = -1
        return row, np.zeros(0, INLIER_DTYPE)
    row["map"], row["num_inliers"], row["score"] = 0, 60, 100.0
    row["tx"], row["ty"], row["tz"] = pose[:3, 3]
    row["qx"], row["qy"], row["qz"], row["qw"] = quat_xyzw_from_rotmat(pose[:3, :3])
    pc = (invert_transform(pose) @ np.c_[pts, np.ones(len(pts))].T).T[:, :3]
    vis = pc[:, 2] > 1.0
    uv = CAM.project(pc[vis]) + rng.normal(scale=0.3, size=(int(vis.sum()), 2))
    inl = np.zeros(len(uv), INLIER_DTYPE)
    inl["u"], inl["v"] = uv[:, 0], uv[:, 1]
    inl["x"], inl["y"], inl["z"] = pts[vis].T
    return row, inl


def _make_nodes(ros_context: Any, overrides: list) -> tuple[Any, Any, dict[str, list]]:
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from nav_msgs.msg import Odometry, Path
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CameraInfo, PointCloud2
    from std_msgs.msg import Header

    from cyberloc_ros.nodes.refiner import RefinerNode

    refiner = RefinerNode(context=ros_context, parameter_overrides=[Parameter("window", value=10), *overrides])
    src = Node("refiner_test_source", context=ros_context)
    qos = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
    got: dict[str, list] = {"pose": [], "done": [], "path": [], "odom": []}
    src.create_subscription(PoseWithCovarianceStamped, "/cyberloc/pose", got["pose"].append, qos)
    src.create_subscription(Header, "/cyberloc/frame_done", got["done"].append, qos)
    src.create_subscription(Path, "/cyberloc/path", got["path"].append, qos)
    src.create_subscription(Odometry, "/cyberloc/odometry", got["odom"].append, qos)
    src.pubs = {name: src.create_publisher(t, topic, qos) for name, t, topic in (
        ("info", CameraInfo, "/cam0/camera_info"), ("odom", Odometry, "/slam/odometry"),
        ("selected", PointCloud2, "/cyberloc/selected"), ("inliers", PointCloud2, "/cyberloc/selected_inliers"),
        ("tracks", PointCloud2, "/cyberloc/tracks"))}
    return refiner, src, got


def _drive(executor: Any, spin: Any, src: Any, got: dict[str, list], n: int, rng: np.random.Generator,
           missing: set[int] = frozenset()) -> list[np.ndarray]:
    from msg_bridges import OdometryRecord, pinhole_to_camera_info, record_to_odometry, structured_to_pointcloud2

    truth = _poses(n)
    pts = np.c_[rng.uniform(-10, 10, 400), rng.uniform(-3, 1, 400), rng.uniform(5, 70, 400)]
    assert spin(executor, lambda: all(p.get_subscription_count() > 0 for p in src.pubs.values()), 10.0)
    src.pubs["info"].publish(pinhole_to_camera_info(CAM, T0, "cam0"))
    for k in range(n):
        stamp = T0 + k * DT
        odo = truth[k] @ make_transform(np.eye(3), [0.0, 0.0, 0.01 * k])  # drifting odometry
        src.pubs["odom"].publish(record_to_odometry(OdometryRecord(
            stamp_ns=stamp, parent_frame="odom", child_frame="cam0", parent_from_child=odo,
            pose_covariance_ros=np.zeros((6, 6)), linear_velocity=np.zeros(3), angular_velocity=np.zeros(3),
            twist_covariance_ros=np.zeros((6, 6)))))
        executor.spin_once(timeout_sec=0.01)
        row, inl = _selected(None if k in missing else truth[k], rng, pts)
        src.pubs["selected"].publish(structured_to_pointcloud2(row, stamp, "cam0"))
        src.pubs["inliers"].publish(structured_to_pointcloud2(inl, stamp, "cam0"))
        src.pubs["tracks"].publish(structured_to_pointcloud2(np.zeros(0, TRACK_DTYPE), stamp, "cam0"))
        assert spin(executor, lambda: len(got["done"]) >= k + 1, 20.0), f"frame {k} never finished"
    return truth


def test_refiner_publishes_a_map_pose_with_covariance_for_every_frame(ros_context: Any, executor: Any, spin: Any,
                                                                     rng: np.random.Generator) -> None:
    from msg_bridges import msg_stamp_ns, pose_with_covariance_stamped_to_record

    refiner, src, got = _make_nodes(ros_context, [])
    executor.add_node(refiner)
    executor.add_node(src)
    truth = _drive(executor, spin, src, got, 12, rng, missing={5, 6})
    assert spin(executor, lambda: len(got["pose"]) >= 12, 10.0)
    assert [msg_stamp_ns(d) for d in got["done"]] == [T0 + k * DT for k in range(12)]
    assert all(d.frame_id == "ok" for d in got["done"])
    for msg in got["pose"]:
        rec = pose_with_covariance_stamped_to_record(msg, "cam0")
        k = (rec.stamp_ns - T0) // DT
        assert msg.header.frame_id == "map"
        assert np.linalg.norm(rec.parent_from_child[:3, 3] - truth[k][:3, 3]) < 0.05
        cov = rec.covariance_ros
        assert np.allclose(cov, cov.T) and np.all(np.linalg.eigvalsh(cov) > 0)
    # Frames 5 and 6 had no global pose: bridged by odometry, still published.
    assert {(msg_stamp_ns(m.header) - T0) // DT for m in got["pose"]} >= {5, 6}
    assert spin(executor, lambda: len(got["path"]) >= 12, 10.0)
    assert len(got["path"][-1].poses) == len(got["pose"])
    assert got["odom"][-1].child_frame_id == "cam0"


def test_refiner_reports_no_pose_before_any_global_pose_and_never_fabricates_one(
        ros_context: Any, executor: Any, spin: Any, rng: np.random.Generator) -> None:
    refiner, src, got = _make_nodes(ros_context, [])
    executor.add_node(refiner)
    executor.add_node(src)
    _drive(executor, spin, src, got, 4, rng, missing={0, 1, 2, 3})
    assert got["pose"] == []
    assert all(d.frame_id.startswith("no_pose") for d in got["done"])


def test_base_link_body_frame_applies_the_static_extrinsic(ros_context: Any, executor: Any, spin: Any,
                                                            rng: np.random.Generator) -> None:
    from rclpy.parameter import Parameter

    from msg_bridges import pose_with_covariance_stamped_to_record

    base_from_cam0 = make_transform(np.eye(3), [0.0, -1.5, 1.0])
    refiner, src, got = _make_nodes(ros_context, [Parameter("body_frame", value="base_link"),
                                                  Parameter("base_from_cam0", value=base_from_cam0.ravel().tolist())])
    executor.add_node(refiner)
    executor.add_node(src)
    truth = _drive(executor, spin, src, got, 3, rng)
    assert spin(executor, lambda: len(got["pose"]) >= 3, 10.0)
    rec = pose_with_covariance_stamped_to_record(got["pose"][-1], "base_link")
    assert got["pose"][-1].header.frame_id == "map"
    expected = truth[2] @ invert_transform(base_from_cam0)
    assert np.linalg.norm(rec.parent_from_child[:3, 3] - expected[:3, 3]) < 0.05


@pytest.mark.parametrize("backfill", [True, False])
def test_frames_before_the_first_global_pose_are_published_once_it_exists_in_stamp_order(
        ros_context: Any, executor: Any, spin: Any, rng: np.random.Generator, backfill: bool) -> None:
    from rclpy.parameter import Parameter

    from msg_bridges import msg_stamp_ns, pose_with_covariance_stamped_to_record

    refiner, src, got = _make_nodes(ros_context, [Parameter("backfill", value=backfill)])
    executor.add_node(refiner)
    executor.add_node(src)
    truth = _drive(executor, spin, src, got, 8, rng, missing={0, 1, 2})
    assert all(d.frame_id.startswith("no_pose") for d in got["done"][:3])  # no pose when they were done
    want = 8 if backfill else 5
    assert spin(executor, lambda: len(got["pose"]) >= want, 10.0)
    stamps = [msg_stamp_ns(m.header) for m in got["pose"]]
    assert stamps == sorted(stamps) and len(stamps) == want
    assert stamps[0] == T0 + (0 if backfill else 3) * DT
    for msg in got["pose"]:
        rec = pose_with_covariance_stamped_to_record(msg, "cam0")
        k = (rec.stamp_ns - T0) // DT
        assert np.linalg.norm(rec.parent_from_child[:3, 3] - truth[k][:3, 3]) < 0.1
    assert refiner.diag.counts["backfilled"] == (3 if backfill else 0)


def test_a_late_keyframe_result_becomes_its_frames_global_pose_in_the_window(
        ros_context: Any, executor: Any, spin: Any, rng: np.random.Generator) -> None:
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2

    from cyberloc_ros.tables import CANDIDATE_DTYPE
    from msg_bridges import structured_to_pointcloud2

    refiner, src, got = _make_nodes(ros_context, [])
    qos = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
    kf_c = src.create_publisher(PointCloud2, "/cyberloc/keyframe_candidates", qos)
    kf_i = src.create_publisher(PointCloud2, "/cyberloc/keyframe_inliers", qos)
    executor.add_node(refiner)
    executor.add_node(src)
    truth = _drive(executor, spin, src, got, 6, rng, missing={3, 4, 5})
    assert spin(executor, lambda: kf_c.get_subscription_count() > 0 and kf_i.get_subscription_count() > 0, 10.0)

    def send(k: int, offset: float) -> None:
        pts = np.c_[rng.uniform(-10, 10, 300), rng.uniform(-3, 1, 300), rng.uniform(5, 70, 300)]
        pose = truth[k] @ make_transform(np.eye(3), [offset, 0.0, 0.0])
        sel, inl = _selected(pose, rng, pts)
        rows = np.zeros(2, CANDIDATE_DTYPE)
        rows["map"] = [0, 1]
        rows[0]["ok"], rows[0]["num_inliers"] = 1, len(inl)
        for f in ("tx", "ty", "tz", "qx", "qy", "qz", "qw"):
            rows[0][f] = sel[0][f]
        rows[1]["failure"] = 1
        inl["map"] = 0
        kf_c.publish(structured_to_pointcloud2(rows, T0 + k * DT, "cam0"))
        kf_i.publish(structured_to_pointcloud2(inl, T0 + k * DT, "cam0"))

    send(4, 0.0)   # frame 4's full result, two frames late: used
    send(3, 3.0)   # 3 m from frame 3's estimate: not used
    assert spin(executor, lambda: refiner.diag.counts["late_keyframes_used"] + refiner.diag.counts[
        "late_keyframes_unused"] >= 2, 10.0)
    assert refiner.diag.counts["late_keyframes_used"] == 1
    assert refiner.diag.counts["late_keyframes_unused"] == 1


def _garbage_selections(stamp: int, pose: np.ndarray) -> list[Any]:
    """Messages on /cyberloc/selected for `stamp` that no consensus node sends: each must be dropped."""
    from msg_bridges import structured_to_pointcloud2
    from msg_bridges.types import rclpy_types

    t = rclpy_types()
    row, _ = _selected(pose, np.random.default_rng(0), np.zeros((0, 3)))
    nan, huge = row.copy(), row.copy()
    nan["qw"] = np.nan
    huge["tx"] = 1e12
    unit = row.copy()
    unit[["qx", "qy", "qz", "qw"]] = (0.0, 0.0, 0.0, 2.0)
    extra = np.zeros(1, SELECTED_DTYPE.descr + [("extra", "<f4")])
    wrong = np.zeros(1, [(n, "<f4") for n in SELECTED_DTYPE.names])  # every column float32
    msgs = [structured_to_pointcloud2(a, stamp, "cam0", t) for a in (nan, huge, unit, extra, wrong)]
    short = structured_to_pointcloud2(row, stamp, "cam0", t)
    short.data = short.data[:-3]
    claims = structured_to_pointcloud2(row, stamp, "cam0", t)
    claims.width, claims.row_step = 10**7, 10**7 * claims.point_step
    two = structured_to_pointcloud2(np.concatenate([row, row]), stamp, "cam0", t)
    return [*msgs, short, claims, two]


def test_a_frame_whose_selection_was_replaced_by_garbage_gets_no_pose_and_the_drive_goes_on(
        ros_context: Any, executor: Any, spin: Any, rng: np.random.Generator) -> None:
    from msg_bridges import (OdometryRecord, msg_stamp_ns, pinhole_to_camera_info, record_to_odometry,
                             structured_to_pointcloud2)

    refiner, src, got = _make_nodes(ros_context, [])
    executor.add_node(refiner)
    executor.add_node(src)
    n, bad = 8, 4
    truth = _poses(n)
    pts = np.c_[rng.uniform(-10, 10, 400), rng.uniform(-3, 1, 400), rng.uniform(5, 70, 400)]
    assert spin(executor, lambda: all(p.get_subscription_count() > 0 for p in src.pubs.values()), 10.0)
    src.pubs["info"].publish(pinhole_to_camera_info(CAM, T0, "cam0"))
    garbage = _garbage_selections(T0 + bad * DT, truth[bad] @ make_transform(np.eye(3), [5.0, 0.0, 0.0]))
    for k in range(n):
        stamp = T0 + k * DT
        src.pubs["odom"].publish(record_to_odometry(OdometryRecord(
            stamp_ns=stamp, parent_frame="odom", child_frame="cam0", parent_from_child=truth[k],
            pose_covariance_ros=np.zeros((6, 6)), linear_velocity=np.zeros(3), angular_velocity=np.zeros(3),
            twist_covariance_ros=np.zeros((6, 6)))))
        row, inl = _selected(truth[k], rng, pts)
        if k == bad:  # the consensus node's selection never comes: garbage with its stamp does
            for msg in garbage:
                src.pubs["selected"].publish(msg)
        else:
            src.pubs["selected"].publish(structured_to_pointcloud2(row, stamp, "cam0"))
        src.pubs["inliers"].publish(structured_to_pointcloud2(inl, stamp, "cam0"))
        src.pubs["tracks"].publish(structured_to_pointcloud2(np.zeros(0, TRACK_DTYPE), stamp, "cam0"))
        assert spin(executor, lambda: len(got["done"]) >= k + (k != bad), 20.0), f"frame {k} never finished"
    assert spin(executor, lambda: len(got["done"]) >= n, 20.0)
    done = {msg_stamp_ns(d): d.frame_id for d in got["done"]}
    assert sorted(done) == [T0 + k * DT for k in range(n)]
    assert done[T0 + bad * DT].startswith("no_pose") and "selection never arrived" in done[T0 + bad * DT]
    posed = {msg_stamp_ns(m.header): m for m in got["pose"]}
    assert T0 + bad * DT not in posed and set(posed) == {T0 + k * DT for k in range(n) if k != bad}
    c = refiner.diag.counts
    assert c["rejected_messages"] == len(garbage)
    assert {k: v for k, v in c.items() if k.startswith("rejected_cyberloc_selected_")} == {
        "rejected_cyberloc_selected_nonfinite": 1, "rejected_cyberloc_selected_range": 1,
        "rejected_cyberloc_selected_pose": 1, "rejected_cyberloc_selected_fields": 1,
        "rejected_cyberloc_selected_dtype": 1, "rejected_cyberloc_selected_layout": 1,
        "rejected_cyberloc_selected_too_large": 2}  # 10^7 rows claimed, and two rows where one is all there is
