"""RetrievalNode without launch: rendered query images in, cam0 features and top-K database frames out."""
from __future__ import annotations

from typing import Any, Callable

import numpy as np
import pytest

pytestmark = pytest.mark.ros

rclpy = pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import Image, PointCloud2  # noqa: E402

from cyberloc_ros.features import FeatureConfig  # noqa: E402
from cyberloc_ros.localization import (  # noqa: E402
    PRESETS,
    LocalizationConfig,
    QueryFrame,
    extract_query_features,
    load_maps,
    retrieve,
)
from cyberloc_ros.nodes.common import NodeConfigError  # noqa: E402
from cyberloc_ros.nodes.retrieval import RetrievalNode  # noqa: E402
from cyberloc_ros.session import load_session  # noqa: E402
from cyberloc_ros.tables import FEATURES, IMAGE0, RETRIEVAL  # noqa: E402
from msg_bridges import msg_stamp_ns, numpy_to_image, pointcloud2_to_structured, rclpy_types  # noqa: E402

TIMEOUT_S = 20.0
S = 1_000_000_000
RELIABLE = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
CONFIG = LocalizationConfig(top_k=3, features=FeatureConfig(max_keypoints=1000))


class Harness:
    """A feeder/recorder node: publishes cam0 images, records the tables and /diagnostics."""

    def __init__(self, ctx: Any) -> None:
        self.node = Node("retrieval_harness", context=ctx)
        self.image_pub = self.node.create_publisher(Image, IMAGE0, RELIABLE)
        self.got: dict[str, dict[int, Any]] = {FEATURES: {}, RETRIEVAL: {}}
        self.diagnostics: list[DiagnosticArray] = []
        for topic in self.got:
            self.node.create_subscription(PointCloud2, topic, self._recorder(topic), RELIABLE)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self.diagnostics.append, RELIABLE)

    def _recorder(self, topic: str) -> Callable[[Any], None]:
        return lambda msg: self.got[topic].__setitem__(msg_stamp_ns(msg.header), msg)

    def both(self, stamp: int) -> bool:
        return all(stamp in v for v in self.got.values())


@pytest.fixture(scope="module")
def data(synthetic_tiny: dict[str, Any], tiny_maps: dict[str, Any]) -> dict[str, Any]:
    refs = synthetic_tiny["references"]
    map_dirs = [str(tiny_maps[refs[0]]), str(tiny_maps[refs[-1]])]
    maps = load_maps(map_dirs)
    session = load_session(synthetic_tiny["bags"][synthetic_tiny["query"]], anchor=maps[0].store.anchor)
    db = np.asarray(maps[0].store.array("frames/map_from_cam0"))[:, :3, 3]
    # The query keyframe closest to one of map 0's database frames.
    dist = {int(ns): float(np.linalg.norm(db - session.map_from_cam0_gt[int(ns)][:3, 3], axis=1).min())
            for ns in session.keyframes}
    stamp = min(dist, key=dist.get)
    return {"map_dirs": map_dirs, "maps": maps, "session": session, "stamp": stamp, "db_centres": db}


def make_node(ctx: Any, map_dirs: list[str], **params: Any) -> RetrievalNode:
    overrides = [Parameter("maps", value=map_dirs), Parameter("top_k", value=CONFIG.top_k),
                 Parameter("max_keypoints", value=CONFIG.features.max_keypoints),
                 Parameter("diagnostics_period_s", value=0.2), *(Parameter(k, value=v) for k, v in params.items())]
    return RetrievalNode(context=ctx, parameter_overrides=overrides)


def test_a_rendered_query_image_yields_its_features_and_a_nearby_database_frame_first(
        ros_context: Any, executor: Any, spin: Callable[..., bool], data: dict[str, Any]) -> None:
    node = make_node(ros_context, data["map_dirs"])
    harness = Harness(ros_context)
    executor.add_node(node)
    executor.add_node(harness.node)
    assert spin(executor, lambda: harness.image_pub.get_subscription_count() > 0, TIMEOUT_S)
    stamp, session = data["stamp"], data["session"]
    harness.image_pub.publish(numpy_to_image(session.images0[stamp], "mono8", stamp, "cam0", rclpy_types()))
    assert spin(executor, lambda: harness.both(stamp), TIMEOUT_S), "no features + retrieval for the image"

    features_msg, retrieval_msg = harness.got[FEATURES][stamp], harness.got[RETRIEVAL][stamp]
    assert features_msg.header.frame_id == retrieval_msg.header.frame_id == "cam0"  # the image's header
    features, rows = pointcloud2_to_structured(features_msg), pointcloud2_to_structured(retrieval_msg)
    # The same features and retrieval as the core's stages on the same image.
    qf = extract_query_features(QueryFrame(stamp_ns=stamp, image0=session.images0[stamp]), data["maps"], CONFIG)
    assert len(features) == len(qf.cam0) > 100
    np.testing.assert_array_equal(np.stack([features["u"], features["v"]], axis=1), qf.cam0.keypoints)
    np.testing.assert_array_equal(features["desc"], np.clip(np.rint(qf.cam0.descriptors * 255), 0, 255))
    expected = retrieve(qf, data["maps"], CONFIG)
    for i, r in enumerate(expected):
        sel = rows[rows["map"] == i]
        assert len(sel) == len(r.rows) and (i > 0 or len(sel) == CONFIG.top_k)
        np.testing.assert_array_equal(sel["db_row"], r.rows)
        np.testing.assert_allclose(sel["score"], r.similarity, rtol=1e-6)
    top = int(rows[rows["map"] == 0]["db_row"][0])
    gt = session.map_from_cam0_gt[stamp][:3, 3]
    assert np.linalg.norm(data["db_centres"][top] - gt) < 3.0, "the best match of map 0 is not a nearby frame"


def test_an_image_of_an_unsupported_encoding_is_rejected_counted_and_warned_without_output(
        ros_context: Any, executor: Any, spin: Callable[..., bool], data: dict[str, Any]) -> None:
    node = make_node(ros_context, data["map_dirs"][:1])
    harness = Harness(ros_context)
    executor.add_node(node)
    executor.add_node(harness.node)
    assert spin(executor, lambda: harness.image_pub.get_subscription_count() > 0, TIMEOUT_S)
    bad = Image(encoding="32FC1", height=4, width=4, step=16, data=bytes(64))
    bad.header.stamp.sec, bad.header.frame_id = 42, "cam0"
    harness.image_pub.publish(bad)
    harness.image_pub.publish(numpy_to_image(np.zeros((24, 32), np.uint8), "mono8", 43 * S, "cam0", rclpy_types()))
    assert spin(executor, lambda: harness.both(43 * S), TIMEOUT_S)  # the stream goes on
    assert 42 * S not in harness.got[FEATURES] and 42 * S not in harness.got[RETRIEVAL]
    assert node.diagnostics.counts["rejected_cam0_image_rect_encoding"] == 1
    assert node.diagnostics.counts["rejected_messages"] == 1 and node.diagnostics.counts["frames_out"] == 1

    def warned() -> bool:
        return any(s.level == DiagnosticStatus.WARN and "32FC1" in s.message
                   for d in harness.diagnostics for s in d.status)

    assert spin(executor, warned, TIMEOUT_S), "the rejection was not reported on /diagnostics"


def test_an_empty_map_list_or_an_unknown_preset_fails_at_construction(
        ros_context: Any, data: dict[str, Any]) -> None:
    with pytest.raises(NodeConfigError, match="maps"):
        RetrievalNode(context=ros_context)
    with pytest.raises(NodeConfigError, match="preset"):
        RetrievalNode(context=ros_context, parameter_overrides=[Parameter("maps", value=data["map_dirs"]),
                                                                Parameter("preset", value="nope")])


def test_config_parameters_default_to_the_preset(ros_context: Any, data: dict[str, Any]) -> None:
    node = RetrievalNode(context=ros_context, parameter_overrides=[Parameter("maps", value=data["map_dirs"][:1]),
                                                                   Parameter("preset", value="fast")])
    try:
        assert node.config == PRESETS["fast"]
        assert node.get_parameter("top_k").value == PRESETS["fast"].top_k
    finally:
        node.destroy_node()


def _raw_harness(ctx: Any) -> tuple[Harness, Any]:
    """The harness plus a raw-CDR publisher on the image topic (to send bytes rclpy cannot decode)."""
    harness = Harness(ctx)
    return harness, harness.node.create_publisher(Image, IMAGE0, RELIABLE)


def test_truncated_image_cdr_is_rejected_before_its_stamp_reaches_the_stamp_gate(
        ros_context: Any, executor: Any, spin: Callable[..., bool], data: dict[str, Any]) -> None:
    from rclpy.serialization import serialize_message

    node = make_node(ros_context, data["map_dirs"][:1])
    harness, _ = _raw_harness(ros_context)
    executor.add_node(node)
    executor.add_node(harness.node)
    assert spin(executor, lambda: harness.image_pub.get_subscription_count() > 0, TIMEOUT_S)
    good = Image(encoding="mono8", height=40, width=40, step=40, data=bytes(1600))
    good.header.stamp.sec, good.header.frame_id = 4300, "cam0"  # far ahead of the next good frame
    raw = serialize_message(good)[:48]  # the header survives, the image body is cut off
    harness.image_pub.publish(raw)  # rclpy publishers take serialized bytes as they are
    harness.image_pub.publish(numpy_to_image(np.zeros((24, 32), np.uint8), "mono8", 44 * S, "cam0", rclpy_types()))
    assert spin(executor, lambda: harness.both(44 * S), TIMEOUT_S), "the stamp gate was moved by the bad image"
    assert 4300 * S not in harness.got[FEATURES]
    assert node.diagnostics.counts["rejected_cam0_image_rect_cdr"] == 1
    assert node.diagnostics.counts["rejected_stamp"] == 0


def test_zero_repeated_and_backwards_stamps_are_rejected_and_counted_without_output(
        ros_context: Any, executor: Any, spin: Callable[..., bool], data: dict[str, Any]) -> None:
    node = make_node(ros_context, data["map_dirs"][:1])
    harness = Harness(ros_context)
    executor.add_node(node)
    executor.add_node(harness.node)
    assert spin(executor, lambda: harness.image_pub.get_subscription_count() > 0, TIMEOUT_S)
    img = np.zeros((24, 32), np.uint8)
    for sec in (50, 0, 50, 49, 51):
        harness.image_pub.publish(numpy_to_image(img, "mono8", sec * 1_000_000_000, "cam0", rclpy_types()))
    assert spin(executor, lambda: harness.both(51 * 1_000_000_000), TIMEOUT_S)
    assert spin(executor, lambda: node.diagnostics.counts["rejected_stamp"] == 3, TIMEOUT_S)
    assert sorted(harness.got[FEATURES]) == [50 * 1_000_000_000, 51 * 1_000_000_000]
    assert node.diagnostics.counts["frames_out"] == 2


def test_an_image_of_another_size_than_the_camera_info_is_rejected_and_a_bad_camera_info_ignored(
        ros_context: Any, executor: Any, spin: Callable[..., bool], data: dict[str, Any]) -> None:
    from cyberloc_ros.camera import PinholeCamera
    from msg_bridges import pinhole_to_camera_info
    from sensor_msgs.msg import CameraInfo

    from cyberloc_ros.tables import INFO0

    node = make_node(ros_context, data["map_dirs"][:1])
    harness = Harness(ros_context)
    info_pub = harness.node.create_publisher(CameraInfo, INFO0, RELIABLE)
    executor.add_node(node)
    executor.add_node(harness.node)
    assert spin(executor, lambda: info_pub.get_subscription_count() > 0, TIMEOUT_S)
    stamp, session = data["stamp"], data["session"]
    image = session.images0[stamp]
    cam = PinholeCamera(fx=100.0, fy=100.0, cx=10.0, cy=10.0, width=image.shape[1] * 2, height=image.shape[0] * 2)
    info_pub.publish(pinhole_to_camera_info(cam, stamp, "cam0", rclpy_types()))
    assert spin(executor, lambda: node._image_size is not None, TIMEOUT_S)
    huge = pinhole_to_camera_info(cam, stamp, "cam0", rclpy_types())
    huge.width = huge.height = 20000  # refused: the size the node checks images against stays
    info_pub.publish(huge)
    assert spin(executor, lambda: node.diagnostics.counts["rejected_cam0_camera_info_too_large"] == 1, TIMEOUT_S)
    assert node._image_size == (cam.width, cam.height)
    harness.image_pub.publish(numpy_to_image(image, "mono8", stamp, "cam0", rclpy_types()))
    assert spin(executor, lambda: node.diagnostics.counts["rejected_cam0_image_rect_size"] == 1, TIMEOUT_S)
    later = stamp + S
    harness.image_pub.publish(numpy_to_image(np.zeros((cam.height, cam.width), np.uint8), "mono8", later, "cam0",
                                             rclpy_types()))
    assert spin(executor, lambda: harness.both(later), TIMEOUT_S)
    assert stamp not in harness.got[FEATURES] and "camera_info says" in node.diagnostics.last_error
