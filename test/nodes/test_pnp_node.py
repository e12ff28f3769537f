"""PnPNode without launch: correspondence + retrieval tables in, one candidate row per map out."""
from __future__ import annotations

from typing import Any, Callable

import numpy as np
import pytest

pytestmark = pytest.mark.ros

rclpy = pytest.importorskip("rclpy")

from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import CameraInfo, PointCloud2  # noqa: E402

from cyberloc_ros.features import FeatureConfig  # noqa: E402
from cyberloc_ros.localization import (  # noqa: E402
    LocalizationConfig,
    QueryFrame,
    extract_query_features,
    load_maps,
    localize_frame,
    match_to_maps,
    retrieve,
)
from cyberloc_ros.nodes.common import NodeConfigError, correspondences_to_table, retrieval_to_table  # noqa: E402
from cyberloc_ros.nodes.pnp import PnPNode  # noqa: E402
from cyberloc_ros.session import load_session  # noqa: E402
from cyberloc_ros.tables import (  # noqa: E402
    CANDIDATE_INLIERS,
    CANDIDATES,
    CORRESPONDENCE_DTYPE,
    CORRESPONDENCES,
    FAILURE_CODES,
    IMAGE0,
    IMAGE1,
    INFO0,
    INFO1,
    KEYFRAME_CANDIDATES,
    KEYFRAME_INLIERS,
    KEYFRAMES,
    ODOMETRY,
    RETRIEVAL,
    RETRIEVAL_DTYPE,
    TRACKS,
    candidates_from_tables,
    candidates_to_tables,
)
from msg_bridges import (  # noqa: E402
    OdometryRecord,
    record_to_odometry,
    msg_stamp_ns,
    numpy_to_image,
    pointcloud2_to_structured,
    rclpy_types,
    stereo_rig_to_camera_infos,
    structured_to_pointcloud2,
)

TIMEOUT_S = 20.0
RELIABLE = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
CONFIG = LocalizationConfig(top_k=3, features=FeatureConfig(max_keypoints=1000))


class Harness:
    """Publishes correspondences, retrieval and camera infos; records candidates and inliers by stamp."""

    def __init__(self, ctx: Any) -> None:
        self.node = Node("pnp_harness", context=ctx)
        self.pubs = {t: self.node.create_publisher(PointCloud2, t, RELIABLE) for t in (CORRESPONDENCES, RETRIEVAL)}
        self.pubs |= {t: self.node.create_publisher(CameraInfo, t, RELIABLE) for t in (INFO0, INFO1)}
        self.got: dict[str, dict[int, np.ndarray]] = {CANDIDATES: {}, CANDIDATE_INLIERS: {}}
        for topic in self.got:
            self.node.create_subscription(PointCloud2, topic, self._recorder(topic), RELIABLE)

    def _recorder(self, topic: str) -> Callable[[Any], None]:
        def record(msg: Any) -> None:
            self.got[topic][msg_stamp_ns(msg.header)] = np.array(pointcloud2_to_structured(msg))
        return record

    def send(self, stamp: int, correspondences: np.ndarray, retrieval: np.ndarray) -> None:
        self.pubs[RETRIEVAL].publish(structured_to_pointcloud2(retrieval, stamp, "cam0"))
        self.pubs[CORRESPONDENCES].publish(structured_to_pointcloud2(correspondences, stamp, "cam0"))

    def done(self, *stamps: int) -> bool:
        return all(s in v for v in self.got.values() for s in stamps)


@pytest.fixture(scope="module")
def frame(synthetic_tiny: dict[str, Any], tiny_maps: dict[str, Any]) -> dict[str, Any]:
    """A query keyframe, its correspondence and retrieval tables over two maps and localize_frame's candidates."""
    refs = synthetic_tiny["references"]
    map_dirs = [str(tiny_maps[refs[0]]), str(tiny_maps[refs[-1]])]
    maps = load_maps(map_dirs)
    session = load_session(synthetic_tiny["bags"][synthetic_tiny["query"]], anchor=maps[0].store.anchor)
    db = np.asarray(maps[0].store.array("frames/map_from_cam0"))[:, :3, 3]
    stamp = min((int(ns) for ns in session.keyframes),
                key=lambda ns: np.linalg.norm(db - session.map_from_cam0_gt[ns][:3, 3], axis=1).min())
    query = QueryFrame(stamp_ns=stamp, image0=session.images0[stamp], image1=session.images1[stamp])
    qf = extract_query_features(query, maps, CONFIG)
    retrieval = retrieve(qf, maps, CONFIG)
    return {"map_dirs": map_dirs, "maps": maps, "session": session, "stamp": stamp,
            "correspondences": correspondences_to_table(match_to_maps(qf, retrieval, maps, CONFIG)),
            "retrieval": retrieval_to_table(retrieval),
            "expected": localize_frame(qf, session.rig, maps, CONFIG)}


def start(ros_context: Any, executor: Any, spin: Callable[..., bool], frame: dict[str, Any],
          **params: Any) -> tuple[PnPNode, Harness]:
    overrides = [Parameter("maps", value=frame["map_dirs"]), *(Parameter(k, value=v) for k, v in params.items())]
    node = PnPNode(context=ros_context, parameter_overrides=overrides)
    harness = Harness(ros_context)
    executor.add_node(node)
    executor.add_node(harness.node)
    assert spin(executor, lambda: all(p.get_subscription_count() > 0 for p in harness.pubs.values()), TIMEOUT_S)
    info0, info1 = stereo_rig_to_camera_infos(frame["session"].rig, frame["stamp"], types=rclpy_types())
    harness.pubs[INFO0].publish(info0)
    harness.pubs[INFO1].publish(info1)
    assert spin(executor, lambda: len(node._infos) == 2, TIMEOUT_S)
    return node, harness


def test_candidates_equal_localize_frame_and_unsolvable_frames_still_get_a_failed_row_per_map(
        ros_context: Any, executor: Any, spin: Callable[..., bool], frame: dict[str, Any]) -> None:
    node, harness = start(ros_context, executor, spin, frame)
    stamp = frame["stamp"]
    nothing_retrieved, undecodable = stamp + 100_000_000, stamp + 200_000_000
    harness.send(stamp, frame["correspondences"], frame["retrieval"])
    harness.send(nothing_retrieved, np.zeros(0, CORRESPONDENCE_DTYPE), np.zeros(0, RETRIEVAL_DTYPE))
    harness.send(undecodable, np.zeros(3, [("u", "<f4"), ("v", "<f4")]), frame["retrieval"])
    assert spin(executor, lambda: harness.done(stamp, nothing_retrieved, undecodable), 2 * TIMEOUT_S), harness.got

    map_ids = [m.map_id for m in frame["maps"]]
    rows, inliers = harness.got[CANDIDATES][stamp], harness.got[CANDIDATE_INLIERS][stamp]
    np.testing.assert_array_equal(rows["map"], [0, 1])
    got = candidates_from_tables(rows, inliers, map_ids)
    assert any(c.ok for c in frame["expected"])
    errors_m = []
    for c, e in zip(got, frame["expected"]):
        assert (c.map_id, c.ok, c.num_inliers) == (e.map_id, e.ok, e.num_inliers)
        if e.ok:
            # Same inliers and points; the poses agree to the final refinement's convergence (poselib's
            # bundle stops at a step of 1e-8): the same optimum reached from another RANSAC model when the
            # table's row order differs from the in-process one.
            np.testing.assert_allclose(c.world_from_cam0, e.world_from_cam0, atol=1e-7)
            np.testing.assert_allclose(c.uv_inliers, e.uv_inliers, atol=1e-4)  # float32 pixels on the wire
            np.testing.assert_allclose(c.points_in_world, e.points_in_world, atol=0)
            gt = frame["session"].map_from_cam0_gt[stamp]
            errors_m.append(float(np.linalg.norm(c.world_from_cam0[:3, 3] - gt[:3, 3])))
    assert min(errors_m) < 0.2, errors_m  # the frame next to map 0 localizes well in at least one map

    failed = harness.got[CANDIDATES][nothing_retrieved]
    np.testing.assert_array_equal(failed["map"], [0, 1])
    assert not failed["ok"].any() and np.all(failed["failure"] == FAILURE_CODES["no retrieval match"])
    assert len(harness.got[CANDIDATE_INLIERS][nothing_retrieved]) == 0
    bad = harness.got[CANDIDATES][undecodable]
    assert not bad["ok"].any() and np.all(bad["failure"] == FAILURE_CODES["other"]) and len(bad) == 2
    assert node.diagnostics.counts["errors_frame"] == 1 and node.diagnostics.counts["frames_out"] == 3


def test_frames_before_any_camera_info_fail_for_every_map_instead_of_waiting(
        ros_context: Any, executor: Any, spin: Callable[..., bool], frame: dict[str, Any]) -> None:
    node = PnPNode(context=ros_context, parameter_overrides=[Parameter("maps", value=frame["map_dirs"])])
    harness = Harness(ros_context)
    executor.add_node(node)
    executor.add_node(harness.node)
    assert spin(executor, lambda: all(harness.pubs[t].get_subscription_count() > 0
                                      for t in (CORRESPONDENCES, RETRIEVAL)), TIMEOUT_S)
    harness.send(frame["stamp"], frame["correspondences"], frame["retrieval"])
    assert spin(executor, lambda: harness.done(frame["stamp"]), TIMEOUT_S)
    rows = harness.got[CANDIDATES][frame["stamp"]]
    assert len(rows) == 2 and not rows["ok"].any()
    assert "camera_info" in node.diagnostics.last_error


# ---------------------------------------------------------------------------- tracking mode


class TrackingHarness(Harness):
    """Also publishes the stereo images and records keyframe requests and tracks."""

    def __init__(self, ctx: Any) -> None:
        super().__init__(ctx)
        from sensor_msgs.msg import Image

        self.node.destroy_publisher(self.pubs.pop(RETRIEVAL))  # tracking: the matcher solves keyframes
        from nav_msgs.msg import Odometry

        self.pubs |= {t: self.node.create_publisher(Image, t, RELIABLE) for t in (IMAGE0, IMAGE1)}
        self.pubs[ODOMETRY] = self.node.create_publisher(Odometry, ODOMETRY, RELIABLE)
        self.pubs |= {t: self.node.create_publisher(PointCloud2, t, RELIABLE)
                      for t in (KEYFRAME_CANDIDATES, KEYFRAME_INLIERS)}
        self.got |= {KEYFRAMES: {}, TRACKS: {}}
        for topic in (KEYFRAMES, TRACKS):
            self.node.create_subscription(PointCloud2, topic, self._recorder(topic), RELIABLE)

    def done(self, *stamps: int) -> bool:
        return all(s in self.got[t] for t in (CANDIDATES, CANDIDATE_INLIERS, TRACKS) for s in stamps)

    def result(self, stamp: int, frame: dict[str, Any], *, seeds: bool = True) -> None:
        """The matcher's answer to keyframe `stamp`: correspondences (none without `seeds`) and full candidates."""
        rows, inliers = candidates_to_tables(frame["expected"], [m.map_id for m in frame["maps"]])
        self.pubs[KEYFRAME_CANDIDATES].publish(structured_to_pointcloud2(rows, stamp, "cam0"))
        self.pubs[KEYFRAME_INLIERS].publish(structured_to_pointcloud2(inliers, stamp, "cam0"))
        corr = frame["correspondences"] if seeds else frame["correspondences"][:0]
        self.pubs[CORRESPONDENCES].publish(structured_to_pointcloud2(corr, stamp, "cam0"))

    def images(self, session: Any, stamp: int, odometry: bool = True) -> None:
        """One frame as the replay sends it: both images and (when the session has it) the SLAM pose."""
        for topic, image in ((IMAGE0, session.images0[stamp]), (IMAGE1, session.images1[stamp])):
            self.pubs[topic].publish(numpy_to_image(image, "mono8", stamp, "cam0", types=rclpy_types()))
        if odometry and stamp in session.odom_from_cam0:
            z = np.zeros((6, 6))
            rec = OdometryRecord(stamp_ns=stamp, parent_frame="odom", child_frame="cam0",
                                 parent_from_child=session.odom_from_cam0[stamp], pose_covariance_ros=z,
                                 linear_velocity=np.zeros(3), angular_velocity=np.zeros(3), twist_covariance_ros=z)
            self.pubs[ODOMETRY].publish(record_to_odometry(rec, types=rclpy_types()))


@pytest.fixture(scope="module")
def track_frame(frame: dict[str, Any]) -> dict[str, Any]:
    """As `frame`, for a ground-truth frame near map 0 that two more frames follow (a keyframe to track from)."""
    maps, session = frame["maps"], frame["session"]
    stamps = sorted(session.images0)
    db = np.asarray(maps[0].store.array("frames/map_from_cam0"))[:, :3, 3]
    truth = session.interpolated_ground_truth()
    stamp = min((int(ns) for ns in session.keyframes
                 if stamps.index(int(ns)) + 3 <= len(stamps)
                 and all(int(t) in truth and int(t) in session.odom_from_cam0
                         for t in stamps[stamps.index(int(ns)):stamps.index(int(ns)) + 3])),
                key=lambda ns: np.linalg.norm(db - session.map_from_cam0_gt[ns][:3, 3], axis=1).min())
    qf = extract_query_features(QueryFrame(stamp_ns=stamp, image0=session.images0[stamp],
                                           image1=session.images1[stamp]), maps, CONFIG)
    retrieval = retrieve(qf, maps, CONFIG)
    return frame | {"stamp": stamp, "correspondences": correspondences_to_table(match_to_maps(qf, retrieval, maps,
                                                                                                CONFIG)),
                    "retrieval": retrieval_to_table(retrieval), "expected": localize_frame(qf, session.rig, maps, CONFIG)}


def start_tracking(ros_context: Any, executor: Any, spin: Callable[..., bool], frame: dict[str, Any],
                   **params: Any) -> tuple[PnPNode, TrackingHarness, list[int]]:
    overrides = [Parameter("maps", value=frame["map_dirs"]), Parameter("tracking", value=True),
                 Parameter("keyframe_interval_s", value=100.0), *(Parameter(k, value=v) for k, v in params.items())]
    node = PnPNode(context=ros_context, parameter_overrides=overrides)
    harness = TrackingHarness(ros_context)
    executor.add_node(node)
    executor.add_node(harness.node)
    assert spin(executor, lambda: all(p.get_subscription_count() > 0 for p in harness.pubs.values()), TIMEOUT_S)
    session = frame["session"]
    info0, info1 = stereo_rig_to_camera_infos(session.rig, frame["stamp"], types=rclpy_types())
    harness.pubs[INFO0].publish(info0)
    harness.pubs[INFO1].publish(info1)
    assert spin(executor, lambda: len(node._infos) == 2, TIMEOUT_S)
    stamps = sorted(session.images0)
    i = stamps.index(frame["stamp"])
    return node, harness, stamps[i:i + 3]


def _error_m(rows: np.ndarray, inliers: np.ndarray, frame: dict[str, Any], stamp: int) -> float:
    got = candidates_from_tables(rows, inliers, [m.map_id for m in frame["maps"]])
    truth = frame["session"].interpolated_ground_truth()[int(stamp)]  # VIO-interpolated between keyframes
    ok = [c for c in got if c.ok]
    assert ok, rows
    return min(float(np.linalg.norm(c.world_from_cam0[:3, 3] - truth[:3, 3])) for c in ok)


def test_tracking_mode_holds_a_keyframe_for_its_full_result_then_tracks_the_next_frames(
        ros_context: Any, executor: Any, spin: Callable[..., bool], track_frame: dict[str, Any]) -> None:
    frame = track_frame
    node, harness, (s0, s1, s2) = start_tracking(ros_context, executor, spin, frame, keyframe_wait=True)
    for s in (s0, s1, s2):
        harness.images(frame["session"], s)
    assert spin(executor, lambda: s0 in harness.got[KEYFRAMES], TIMEOUT_S)
    assert len(harness.got[KEYFRAMES][s0]) == 0  # nothing tracked yet: a keyframe without prior
    spin(executor, lambda: False, 1.0)
    assert harness.got[CANDIDATES] == {}, "a held keyframe (and the frames behind it) must wait for its result"
    harness.result(s0, frame)
    assert spin(executor, lambda: harness.done(s0, s1, s2), 2 * TIMEOUT_S), harness.got
    got0 = candidates_from_tables(harness.got[CANDIDATES][s0], harness.got[CANDIDATE_INLIERS][s0],
                                  [m.map_id for m in frame["maps"]])
    assert [c.num_inliers for c in got0] == [e.num_inliers for e in frame["expected"]]  # the keyframe's full solve
    assert len(harness.got[TRACKS][s0]) == 0 and len(harness.got[TRACKS][s1]) > 50  # flow k-1 -> k
    for s in (s1, s2):  # tracked from the keyframe's inliers: still an absolute pose against the map
        assert harness.got[CANDIDATES][s]["ok"].any(), str(sorted(node.diagnostics.counts.items()))
        assert _error_m(harness.got[CANDIDATES][s], harness.got[CANDIDATE_INLIERS][s], frame, s) < 0.2
    assert s1 not in harness.got[KEYFRAMES] and s2 not in harness.got[KEYFRAMES]
    assert node.diagnostics.counts["keyframes_done"] == 1 and node.diagnostics.counts["frames_out"] == 3


def test_tracking_mode_gives_up_a_keyframe_after_its_timeout_and_goes_on(
        ros_context: Any, executor: Any, spin: Callable[..., bool], track_frame: dict[str, Any]) -> None:
    frame = track_frame
    node, harness, (s0, s1, _) = start_tracking(ros_context, executor, spin, frame, keyframe_wait=True,
                                                keyframe_timeout_s=0.5)
    for s in (s0, s1):
        harness.images(frame["session"], s)
    assert spin(executor, lambda: harness.done(s0, s1), TIMEOUT_S)
    for s in (s0, s1):  # never localized: failed rows, never a made-up pose; each asked as a keyframe
        assert not harness.got[CANDIDATES][s]["ok"].any() and len(harness.got[CANDIDATES][s]) == 2
        assert s in harness.got[KEYFRAMES]
    assert node.diagnostics.counts["keyframe_timeouts"] == 2


def _late_keyframe_result(ros_context: Any, executor: Any, spin: Callable[..., bool], frame: dict[str, Any], *,
                          seeds: bool, **params: Any) -> tuple[PnPNode, TrackingHarness, list[int]]:
    """Real time: frames s0 (the keyframe) and s1 published at once, then s0's full result comes in."""
    node, harness, (s0, s1, s2) = start_tracking(ros_context, executor, spin, frame, keyframe_wait=False, **params)
    for s in (s0, s1):
        harness.images(frame["session"], s)
    assert spin(executor, lambda: harness.done(s0, s1), TIMEOUT_S)
    assert not harness.got[CANDIDATES][s1]["ok"].any()  # the keyframe's result is not in yet
    assert list(harness.got[KEYFRAMES]) == [s0]  # one keyframe outstanding at a time
    harness.result(s0, frame, seeds=seeds)
    assert spin(executor, lambda: node.diagnostics.counts["keyframes_done"] == 1, TIMEOUT_S)
    return node, harness, [s0, s1, s2]


def test_real_time_tracking_publishes_at_once_and_a_late_keyframe_result_reseeds_through_buffered_frames(
        ros_context: Any, executor: Any, spin: Callable[..., bool], track_frame: dict[str, Any]) -> None:
    frame = track_frame
    # The tiny scene's map points are tens of centimetres off, so its tracked pose moves by decimetres against
    # the keyframe's as tracks drop out: the drift check (next test) is off here.
    node, harness, (_, _, s2) = _late_keyframe_result(ros_context, executor, spin, frame, seeds=True,
                                                      max_track_drift_m=0.0, publish_tracked_poses=True)
    assert node.diagnostics.counts["keyframe_frames_carried"] == 1  # s0's seeds moved onto s1
    harness.images(frame["session"], s2)
    assert spin(executor, lambda: harness.done(s2), TIMEOUT_S)
    assert len(harness.got[CANDIDATE_INLIERS][s2]) > 0  # tracked: this frame's own inliers
    assert _error_m(harness.got[CANDIDATES][s2], harness.got[CANDIDATE_INLIERS][s2], frame, s2) < 0.2


def test_real_time_tracked_poses_are_not_published_by_default_but_still_tracked(
        ros_context: Any, executor: Any, spin: Callable[..., bool], track_frame: dict[str, Any]) -> None:
    frame = track_frame
    node, harness, (_, _, s2) = _late_keyframe_result(ros_context, executor, spin, frame, seeds=True,
                                                      max_track_drift_m=0.0, carry_keyframe_poses=True)
    harness.images(frame["session"], s2)
    assert spin(executor, lambda: harness.done(s2), TIMEOUT_S)
    assert node._tracker.num_tracks(frame["maps"][0].map_id) > 0
    assert node.diagnostics.counts["candidates_tracked"] > 0
    # No tracked pose goes out (none with this frame's own inliers): s2's only poses are s0's result moved by
    # the odometry (s0 anchored it: nothing was tracked on s1).
    rows = harness.got[CANDIDATES][s2]
    assert len(harness.got[CANDIDATE_INLIERS][s2]) == 0
    assert rows["ok"].sum() == node.diagnostics.counts["keyframe_poses_carried_by_odometry"]


def test_real_time_once_the_odometry_has_stopped_the_tracked_poses_are_published(
        ros_context: Any, executor: Any, spin: Callable[..., bool], track_frame: dict[str, Any]) -> None:
    frame = track_frame
    node, harness, (s0, s1, s2) = start_tracking(ros_context, executor, spin, frame, keyframe_wait=False,
                                                 max_track_drift_m=0.0, frame_sync_timeout_s=0.3)
    stamps = sorted(frame["session"].images0)
    s3 = stamps[stamps.index(s2) + 1]
    harness.images(frame["session"], s0)  # the keyframe, with odometry; then the SLAM stream ends
    assert spin(executor, lambda: harness.done(s0) and s0 in harness.got[KEYFRAMES], TIMEOUT_S)
    harness.result(s0, frame)
    assert spin(executor, lambda: node.diagnostics.counts["keyframes_done"] == 1, TIMEOUT_S)
    for s in (s1, s2):
        harness.images(frame["session"], s, odometry=False)
    assert spin(executor, lambda: harness.done(s1, s2), TIMEOUT_S)
    assert len(harness.got[CANDIDATE_INLIERS][s2]) == 0  # odometry still expected: tracked poses withheld
    harness.images(frame["session"], s3, odometry=False)
    assert spin(executor, lambda: harness.done(s3), TIMEOUT_S)
    assert node.diagnostics.counts["frames_without_odometry"] == 3 and not node._odom_expected
    # the refiner has no odometry to carry the keyframe results with now: the tracked pose goes out
    assert len(harness.got[CANDIDATE_INLIERS][s3]) > 0
    assert _error_m(harness.got[CANDIDATES][s3], harness.got[CANDIDATE_INLIERS][s3], frame, s3) < 0.2


def test_real_time_a_late_keyframe_result_seeds_at_most_max_track_seeds_per_map_and_camera(
        ros_context: Any, executor: Any, spin: Callable[..., bool], track_frame: dict[str, Any]) -> None:
    frame = track_frame
    node, _, _ = _late_keyframe_result(ros_context, executor, spin, frame, seeds=True, max_track_drift_m=0.0,
                                       max_track_seeds=16)
    counts = [node._tracker.num_tracks(m.map_id) for m in frame["maps"]]
    assert 0 < max(counts) and all(n <= 2 * 16 for n in counts), counts  # cam0 + cam1, moved onto s1
    with pytest.raises(NodeConfigError, match="max_track_seeds"):
        PnPNode(context=ros_context, parameter_overrides=[Parameter("maps", value=frame["map_dirs"]),
                                                          Parameter("tracking", value=True),
                                                          Parameter("max_track_seeds", value=5)])


def test_real_time_a_keyframe_due_while_one_is_outstanding_is_asked_for_the_newest_frame_once_its_result_is_in(
        ros_context: Any, executor: Any, spin: Callable[..., bool], track_frame: dict[str, Any]) -> None:
    frame = track_frame
    # s1 is due (nothing tracked yet) while s0 is outstanding. s0's result comes in after s1 was taken: the owed
    # keyframe is asked for s1 then and there, not on the next frame.
    node, harness, (s0, s1, s2) = _late_keyframe_result(ros_context, executor, spin, frame, seeds=True,
                                                        max_track_drift_m=0.0)
    assert node.diagnostics.counts["keyframes_skipped_busy"] == 1
    assert spin(executor, lambda: s1 in harness.got[KEYFRAMES], TIMEOUT_S)
    assert node.diagnostics.counts["keyframes_asked_late"] == 1
    assert node.diagnostics.counts["keyframes_asked_on_result"] == 1
    assert len(harness.got[KEYFRAMES][s1]) > 0  # prior: s0's result moved by the odometry (nothing tracked on s1)
    # s2 is tracked and not due by the schedule (100 s interval): no third keyframe.
    harness.images(frame["session"], s2)
    assert spin(executor, lambda: harness.done(s2), TIMEOUT_S)
    assert sorted(harness.got[KEYFRAMES]) == [s0, s1]


def test_real_time_a_tracked_pose_that_drifted_from_its_seeds_fails_and_the_keyframe_comes_by_odometry(
        ros_context: Any, executor: Any, spin: Callable[..., bool], track_frame: dict[str, Any]) -> None:
    frame = track_frame
    # With the default bound: on the tiny scene s2's tracked pose moved 0.25 m against the keyframe's pose
    # carried by the odometry since its seeds (bound about 0.12 m): it fails, its tracks go, and the map's
    # candidate is the keyframe's result moved to s2 instead.
    node, harness, (s0, _, s2) = _late_keyframe_result(ros_context, executor, spin, frame, seeds=True,
                                                       carry_keyframe_poses=True)
    harness.images(frame["session"], s2)
    assert spin(executor, lambda: harness.done(s2), TIMEOUT_S)
    assert node.diagnostics.counts["tracked_poses_drifted"] == 1
    assert node._tracker.num_tracks(frame["maps"][0].map_id) == 0
    rows = harness.got[CANDIDATES][s2]
    assert len(harness.got[CANDIDATE_INLIERS][s2]) == 0
    assert node.diagnostics.counts["keyframe_poses_carried_by_odometry"] >= 1
    odo = frame["session"].odom_from_cam0
    got = {c.map_id: c for c in candidates_from_tables(rows, harness.got[CANDIDATE_INLIERS][s2],
                                                       [m.map_id for m in frame["maps"]])}
    for e in frame["expected"]:
        if e.ok:
            moved = e.world_from_cam0 @ np.linalg.solve(odo[s0], odo[s2])
            np.testing.assert_allclose(got[e.map_id].world_from_cam0, moved, atol=1e-6)


def test_real_time_a_late_keyframe_result_is_not_carried_to_the_next_frame_by_default(
        ros_context: Any, executor: Any, spin: Callable[..., bool], track_frame: dict[str, Any]) -> None:
    frame = track_frame
    # Solved, but no track survives onto the newest frame: the refiner takes the result at its own frame
    # (/cyberloc/keyframe_candidates), so s2 gets no copy of it moved by the odometry.
    node, harness, (_, _, s2) = _late_keyframe_result(ros_context, executor, spin, frame, seeds=False)
    harness.images(frame["session"], s2)
    assert spin(executor, lambda: harness.done(s2), TIMEOUT_S)
    assert not harness.got[CANDIDATES][s2]["ok"].any()
    assert node.diagnostics.counts["keyframe_poses_carried_by_odometry"] == 0


def test_real_time_a_late_keyframe_result_without_surviving_tracks_reaches_the_next_frame_by_odometry(
        ros_context: Any, executor: Any, spin: Callable[..., bool], track_frame: dict[str, Any]) -> None:
    frame = track_frame
    # Solved, but no track survives onto the newest frame; carry_keyframe_poses on (a refiner without late
    # keyframes).
    node, harness, (s0, _, s2) = _late_keyframe_result(ros_context, executor, spin, frame, seeds=False,
                                                       carry_keyframe_poses=True)
    harness.images(frame["session"], s2)
    assert spin(executor, lambda: harness.done(s2), TIMEOUT_S)
    rows = harness.got[CANDIDATES][s2]
    solved = [e for e in frame["expected"] if e.ok]
    assert rows["ok"].sum() == len(solved) and node.diagnostics.counts["keyframe_poses_carried_by_odometry"] >= 1
    # The keyframe's measurement, moved by the odometry: its inlier count, none of this frame's own.
    assert sorted(rows["num_inliers"][rows["ok"] == 1]) == sorted(e.num_inliers for e in solved)
    assert len(harness.got[CANDIDATE_INLIERS][s2]) == 0
    got = {c.map_id: c for c in candidates_from_tables(rows, harness.got[CANDIDATE_INLIERS][s2],
                                                       [m.map_id for m in frame["maps"]])}
    odo, truth = frame["session"].odom_from_cam0, frame["session"].interpolated_ground_truth()
    for e in solved:
        moved = e.world_from_cam0 @ np.linalg.solve(odo[s0], odo[s2])
        np.testing.assert_allclose(got[e.map_id].world_from_cam0, moved, atol=1e-6)
    # Two frames of odometry add millimetres to the best keyframe solve's own error.
    best = min(np.linalg.norm(e.world_from_cam0[:3, 3] - truth[s0][:3, 3]) for e in solved)
    assert _error_m(rows, harness.got[CANDIDATE_INLIERS][s2], frame, s2) < best + 0.05


def test_tracking_mode_rejects_a_missized_image_without_output_and_takes_the_next_frame(
        ros_context: Any, executor: Any, spin: Callable[..., bool], track_frame: dict[str, Any]) -> None:
    frame = track_frame
    node, harness, (s0, s1, _) = start_tracking(ros_context, executor, spin, frame, keyframe_wait=False)
    small = frame["session"].images0[s0][::2, ::2]
    harness.pubs[IMAGE0].publish(numpy_to_image(small, "mono8", s0, "cam0", types=rclpy_types()))
    assert spin(executor, lambda: node.diagnostics.counts["rejected_cam0_image_rect_size"] == 1, TIMEOUT_S)
    assert "camera_info says" in node.diagnostics.last_error
    harness.images(frame["session"], s1)  # the stream goes on
    assert spin(executor, lambda: s1 in harness.got[KEYFRAMES], TIMEOUT_S)
    assert s0 not in harness.got[CANDIDATES] and s0 not in harness.got[TRACKS]  # the rejected frame yields nothing
    assert node.diagnostics.counts["rejected_stamp"] == 0


def test_a_frame_whose_correspondences_were_replaced_by_garbage_gets_a_failed_row_per_map_never_a_pose(
        ros_context: Any, executor: Any, spin: Callable[..., bool], frame: dict[str, Any]) -> None:
    node, harness = start(ros_context, executor, spin, frame)
    stamp = frame["stamp"]
    corr = frame["correspondences"]
    nan, far, maps, kind = corr.copy(), corr.copy(), corr.copy(), corr.copy()
    nan["x"][len(nan) // 2] = np.nan  # one bad row spoils the table
    far["z"] += 1e9
    maps["map"][0] = 7
    kind["kind"][-1] = 200
    harness.pubs[RETRIEVAL].publish(structured_to_pointcloud2(frame["retrieval"], stamp, "cam0"))
    for garbage in (nan, far, maps, kind):
        harness.pubs[CORRESPONDENCES].publish(structured_to_pointcloud2(garbage, stamp, "cam0"))
    assert spin(executor, lambda: harness.done(stamp), 2 * TIMEOUT_S)  # after the sync timeout: no correspondences
    rows = harness.got[CANDIDATES][stamp]
    np.testing.assert_array_equal(rows["map"], [0, 1])
    assert not rows["ok"].any() and len(harness.got[CANDIDATE_INLIERS][stamp]) == 0
    c = node.diagnostics.counts
    assert c["rejected_cyberloc_correspondences_nonfinite"] == 1 and c["rejected_cyberloc_correspondences_range"] == 3
    assert c["rejected_messages"] == 4 and "no correspondences" in node.diagnostics.last_error


def test_tracking_mode_maps_the_keyframe_policy_parameters_onto_the_tracking_config_and_rejects_bad_ones(
        ros_context: Any, frame: dict[str, Any]) -> None:
    def node(**params: Any) -> PnPNode:
        return PnPNode(context=ros_context, parameter_overrides=[
            Parameter("maps", value=frame["map_dirs"]), Parameter("tracking", value=True),
            *(Parameter(k, value=v) for k, v in params.items())])

    n = node(keyframe_distance_m=12.5, keyframe_rotation_deg=0.0, keyframe_min_track_fraction=0.3,
             keyframe_interval_s=3.0)
    cfg = n.track_config
    assert (cfg.keyframe_distance_m, cfg.keyframe_rotation_deg, cfg.keyframe_min_track_fraction,
            cfg.keyframe_interval_s) == (12.5, None, 0.3, 3.0)  # a rotation <= 0 turns that trigger off
    assert n._control.config is cfg
    n.destroy_node()
    with pytest.raises(NodeConfigError, match="keyframe_min_track_fraction"):
        node(keyframe_min_track_fraction=1.5)
