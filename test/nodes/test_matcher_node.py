"""MatcherNode without launch: features + retrieval tables and cam1 images in, correspondences and tracks out."""
from __future__ import annotations

from typing import Any, Callable

import numpy as np
import pytest

pytestmark = pytest.mark.ros

rclpy = pytest.importorskip("rclpy")

from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import CameraInfo, Image, PointCloud2  # noqa: E402

from cyberloc_ros.features import FeatureConfig, make_extractor, preprocess  # noqa: E402
from cyberloc_ros.geometry import invert_transform  # noqa: E402
from cyberloc_ros.localization import (  # noqa: E402
    LocalizationConfig,
    QueryFrame,
    extract_query_features,
    load_maps,
    make_query_features,
    match_consecutive,
    match_to_maps,
    retrieve,
)
from cyberloc_ros.nodes.common import (  # noqa: E402
    correspondences_to_table,
    features_to_table,
    retrieval_to_table,
)
from cyberloc_ros.nodes.matcher import MatcherNode  # noqa: E402
from cyberloc_ros.session import load_session  # noqa: E402
from cyberloc_ros.tables import (  # noqa: E402
    CORRESPONDENCES,
    FEATURES,
    IMAGE1,
    INFO0,
    RETRIEVAL,
    TRACKS,
    features_from_table,
    tracks_to_table,
)
from cyberloc_ros.twoview import sampson_errors_px  # noqa: E402
from msg_bridges import (  # noqa: E402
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
    """Publishes the matcher's inputs and records its outputs by stamp."""

    def __init__(self, ctx: Any) -> None:
        self.node = Node("matcher_harness", context=ctx)
        self.pubs = {FEATURES: self.node.create_publisher(PointCloud2, FEATURES, RELIABLE),
                     RETRIEVAL: self.node.create_publisher(PointCloud2, RETRIEVAL, RELIABLE),
                     IMAGE1: self.node.create_publisher(Image, IMAGE1, RELIABLE),
                     INFO0: self.node.create_publisher(CameraInfo, INFO0, RELIABLE)}
        self.got: dict[str, dict[int, np.ndarray]] = {CORRESPONDENCES: {}, TRACKS: {}}
        for topic in self.got:
            self.node.create_subscription(PointCloud2, topic, self._recorder(topic), RELIABLE)

    def _recorder(self, topic: str) -> Callable[[Any], None]:
        def record(msg: Any) -> None:
            self.got[topic][msg_stamp_ns(msg.header)] = np.array(pointcloud2_to_structured(msg))
        return record

    def connected(self) -> bool:
        return all(p.get_subscription_count() > 0 for p in self.pubs.values())

    def done(self, *stamps: int) -> bool:
        return all(s in v for v in self.got.values() for s in stamps)


@pytest.fixture(scope="module")
def frames(synthetic_tiny: dict[str, Any], tiny_maps: dict[str, Any]) -> dict[str, Any]:
    """Two consecutive query keyframes next to map 0, their inputs as published and the expected outputs."""
    map_dirs = [str(tiny_maps[synthetic_tiny["references"][0]])]
    maps = load_maps(map_dirs)
    session = load_session(synthetic_tiny["bags"][synthetic_tiny["query"]], anchor=maps[0].store.anchor)
    db = np.asarray(maps[0].store.array("frames/map_from_cam0"))[:, :3, 3]
    keys = [int(ns) for ns in session.keyframes]
    dist = [float(np.linalg.norm(db - session.map_from_cam0_gt[ns][:3, 3], axis=1).min()) for ns in keys]
    i = min(max(int(np.argmin(dist)), 1), len(keys) - 1)
    stamps = keys[i - 1:i + 1]
    extractor = make_extractor(CONFIG.features)
    out: dict[str, Any] = {"map_dirs": map_dirs, "maps": maps, "session": session, "stamps": stamps,
                           "inputs": {}, "corr": {}}
    prev = None
    for ns in stamps:
        qf0 = extract_query_features(QueryFrame(stamp_ns=ns, image0=session.images0[ns]), maps, CONFIG)
        features = features_to_table(qf0.cam0, 128, quantize=True)
        retrieval = retrieve(qf0, maps, CONFIG)
        out["inputs"][ns] = (features, retrieval_to_table(retrieval))
        # What the node must compute: cam0 as carried by the table (uint8), cam1 extracted from the image.
        cam0 = features_from_table(features, FEATURES)
        cam1 = extractor.extract(preprocess(session.images1[ns], CONFIG.features.preprocess))
        qf = make_query_features(ns, cam0, cam1, maps)
        out["corr"][ns] = correspondences_to_table(match_to_maps(qf, retrieval, maps, CONFIG))
        if prev is not None:
            out["tracks"] = tracks_to_table(match_consecutive(prev, qf, CONFIG, camera=session.rig.cam0))
        prev = qf
    return out


def make_node(ctx: Any, map_dirs: list[str], **params: Any) -> MatcherNode:
    overrides = [Parameter("maps", value=map_dirs), Parameter("max_keypoints", value=CONFIG.features.max_keypoints),
                 *(Parameter(k, value=v) for k, v in params.items())]
    return MatcherNode(context=ctx, parameter_overrides=overrides)


def start(ros_context: Any, executor: Any, spin: Callable[..., bool], frames: dict[str, Any],
          **params: Any) -> tuple[MatcherNode, Harness]:
    node = make_node(ros_context, frames["map_dirs"], **params)
    harness = Harness(ros_context)
    executor.add_node(node)
    executor.add_node(harness.node)
    assert spin(executor, harness.connected, TIMEOUT_S)
    stamp0 = frames["stamps"][0]
    info0, _ = stereo_rig_to_camera_infos(frames["session"].rig, stamp0, types=rclpy_types())
    harness.pubs[INFO0].publish(info0)
    assert spin(executor, lambda: node._camera0 is not None, TIMEOUT_S)
    return node, harness


def test_each_frame_gets_the_cores_correspondences_and_the_second_its_tracks_from_the_first(
        ros_context: Any, executor: Any, spin: Callable[..., bool], frames: dict[str, Any]) -> None:
    node, harness = start(ros_context, executor, spin, frames)
    session = frames["session"]
    (s1, s2) = frames["stamps"]
    # Inputs arrive in different orders per frame; the synchroniser joins them by stamp.
    for ns, order in ((s1, (IMAGE1, RETRIEVAL, FEATURES)), (s2, (FEATURES, IMAGE1, RETRIEVAL))):
        features, retrieval = frames["inputs"][ns]
        msgs = {FEATURES: structured_to_pointcloud2(features, ns, "cam0"),
                RETRIEVAL: structured_to_pointcloud2(retrieval, ns, "cam0"),
                IMAGE1: numpy_to_image(session.images1[ns], "mono8", ns, "cam1", rclpy_types())}
        for topic in order:
            harness.pubs[topic].publish(msgs[topic])
    assert spin(executor, lambda: harness.done(s1, s2), 2 * TIMEOUT_S), harness.got

    rig = session.rig
    for ns in (s1, s2):
        corr = harness.got[CORRESPONDENCES][ns]
        assert len(corr) > 100
        np.testing.assert_array_equal(corr, frames["corr"][ns])
        assert set(np.unique(corr["camera"])) == {0, 1}  # the generalized camera: cam1 matched too
        # Consistent with the true pose: most rows reproject close to their query pixel.
        cam0_from_world = invert_transform(session.map_from_cam0_gt[ns])
        xyz = np.stack([corr["x"], corr["y"], corr["z"]], axis=1)
        err = np.empty(len(corr))
        for cam, cam_from_world in ((0, cam0_from_world), (1, rig.cam1_from_cam0 @ cam0_from_world)):
            sel = corr["camera"] == cam
            pc = xyz[sel] @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
            uv = (rig.cam0 if cam == 0 else rig.cam1).project(pc)
            err[sel] = np.linalg.norm(uv - np.stack([corr["u"][sel], corr["v"][sel]], axis=1), axis=1)
        assert np.median(err) < 4.0 and np.mean(err < 4.0) > 0.5, (np.median(err), np.mean(err < 4.0))

    assert len(harness.got[TRACKS][s1]) == 0  # the first frame has no previous one
    tracks = harness.got[TRACKS][s2]
    assert len(tracks) > 50
    np.testing.assert_array_equal(tracks, frames["tracks"])
    assert np.all(tracks["prev_sec"].astype(np.int64) * 1_000_000_000 + tracks["prev_nanosec"] == s1)
    b_from_a = invert_transform(session.map_from_cam0_gt[s2]) @ session.map_from_cam0_gt[s1]
    sampson = sampson_errors_px(b_from_a, np.stack([tracks["u_prev"], tracks["v_prev"]], axis=1),
                                np.stack([tracks["u"], tracks["v"]], axis=1), rig.cam0, rig.cam0)
    assert np.median(sampson) < 1.0 and np.percentile(sampson, 90) < 3.0
    assert node.diagnostics.counts["frames_out"] == 2 and node.diagnostics.counts["errors"] == 0
    assert "warm_up" in node.diagnostics.timings  # unguided and guided, without an error


def test_a_frame_whose_features_never_come_gets_empty_tables_after_the_sync_timeout(
        ros_context: Any, executor: Any, spin: Callable[..., bool], frames: dict[str, Any]) -> None:
    node, harness = start(ros_context, executor, spin, frames, sync_timeout_s=0.3)
    ns = frames["stamps"][0]
    _, retrieval = frames["inputs"][ns]
    harness.pubs[RETRIEVAL].publish(structured_to_pointcloud2(retrieval, ns, "cam0"))
    harness.pubs[IMAGE1].publish(numpy_to_image(frames["session"].images1[ns], "mono8", ns, "cam1", rclpy_types()))
    assert spin(executor, lambda: harness.done(ns), TIMEOUT_S)
    assert len(harness.got[CORRESPONDENCES][ns]) == 0 and len(harness.got[TRACKS][ns]) == 0
    counts = node.diagnostics.counts
    assert counts["errors_frame"] == 1 and counts["frames_out"] == 1
    assert node.sync.core.counts["timeout"] == 1


def test_a_frame_the_retrieval_stream_has_passed_goes_out_at_once_not_after_the_sync_timeout(
        ros_context: Any, executor: Any, spin: Callable[..., bool], frames: dict[str, Any]) -> None:
    # The retrieval process was down for s1 (only its cam1 image came) and restarted before s2.
    node, harness = start(ros_context, executor, spin, frames, sync_timeout_s=60.0)
    s1, s2 = frames["stamps"]
    images1 = frames["session"].images1
    harness.pubs[IMAGE1].publish(numpy_to_image(images1[s1], "mono8", s1, "cam1", rclpy_types()))
    harness.pubs[IMAGE1].publish(numpy_to_image(images1[s2], "mono8", s2, "cam1", rclpy_types()))
    features, retrieval = frames["inputs"][s2]
    harness.pubs[FEATURES].publish(structured_to_pointcloud2(features, s2, "cam0"))
    harness.pubs[RETRIEVAL].publish(structured_to_pointcloud2(retrieval, s2, "cam0"))
    assert spin(executor, lambda: harness.done(s1, s2), TIMEOUT_S), harness.got  # well before 60 s
    assert len(harness.got[CORRESPONDENCES][s1]) == 0
    np.testing.assert_array_equal(harness.got[CORRESPONDENCES][s2], frames["corr"][s2])
    counts = node.sync.core.counts
    assert counts["skipped"] == 1 and counts["complete"] == 1 and counts["timeout"] == 0
