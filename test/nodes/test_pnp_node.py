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
from cyberloc_ros.nodes.common import correspondences_to_table, retrieval_to_table  # noqa: E402
from cyberloc_ros.nodes.pnp import PnPNode  # noqa: E402
from cyberloc_ros.session import load_session  # noqa: E402
from cyberloc_ros.tables import (  # noqa: E402
    CANDIDATE_INLIERS,
    CANDIDATES,
    CORRESPONDENCE_DTYPE,
    CORRESPONDENCES,
    FAILURE_CODES,
    INFO0,
    INFO1,
    RETRIEVAL,
    RETRIEVAL_DTYPE,
    candidates_from_tables,
)
from msg_bridges import (  # noqa: E402
    header_stamp_ns,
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
            self.got[topic][header_stamp_ns(msg.header)] = np.array(pointcloud2_to_structured(msg))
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
