"""Helpers shared by the pipeline nodes: parameters, QoS, stamp synchronisation, diagnostics, tables, main().

Conventions every pipeline node follows:

* ``maps`` (string array) lists the map directories in one order for the whole graph: a table's
  ``map`` column is a position in that list.
* Subscriptions of images are RELIABLE (depth ``image_qos_depth``) when ``reliable_inputs`` is
  true (the replay publishes RELIABLE, so ``--rate 0`` loses nothing), else
  ``qos_profile_sensor_data``; table topics are RELIABLE, depth ``table_qos_depth``.
* Every input frame yields its outputs with the input's header (stamp and frame id), empty or
  failed when the frame could not be processed; the failure is counted and reported on
  ``/diagnostics`` with per-stage timings.
* Every received message is checked before it touches any of the node's state (any process of the
  ROS domain may publish on the graph's topics): a table through
  :func:`msg_bridges.table_from_pointcloud2` (:func:`subscribe_table`), an image through
  :class:`ImageCheck` before its stamp reaches the stamp gate, a camera_info or odometry message
  through its bridge. A message that fails is dropped and counted as ``rejected_messages`` and
  ``rejected_<topic>_<reason>`` (e.g. ``rejected_cyberloc_candidates_nonfinite``) on ``/diagnostics``;
  it never yields a frame or a pose.
"""
from __future__ import annotations

import os
import sys
import time
from collections import Counter
from contextlib import contextmanager
from dataclasses import dataclass, replace
from typing import Any, Callable, Iterator, Mapping, Sequence

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.clock import Clock, ClockType
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
    qos_profile_sensor_data,
)

from cyberloc_ros import tables
from cyberloc_ros.camera import CameraError, StereoRig
from cyberloc_ros.consensus import ConsensusError
from cyberloc_ros.features import FeatureError
from cyberloc_ros.geometry import GeometryError
from cyberloc_ros.localization import PRESETS as LOCALIZATION_PRESETS
from cyberloc_ros.localization import (
    LoadedMap,
    LocalizationConfig,
    LocalizationError,
    QueryFrame,
    extract_query_features,
    load_maps,
    localize_keyframe,
    match_to_maps,
    retrieve,
    solve_candidates,
)
from cyberloc_ros.mapstore import MapError, check_same_area
from cyberloc_ros.pnp import SolverError
from cyberloc_ros.records import RecordError
from cyberloc_ros.retrieval import RetrievalError
from cyberloc_ros.sync import StampSynchronizer, SyncConfig, SyncError, SyncGroup
from cyberloc_ros.tables import (
    DIAGNOSTICS_QOS_DEPTH,
    MAX_KEYPOINTS,
    TABLE_QOS_DEPTH,
    TableError,
    TableLimits,
    correspondences_from_table,
    correspondences_to_table,
    decision_to_tables,
    features_to_table,
    retrieval_from_table,
    retrieval_to_table,
)
from cyberloc_ros.tracking import TrackingConfig, TrackingError
from cyberloc_ros.twoview import TwoViewError
from msg_bridges import (
    BridgeError,
    ImageBridgeError,
    ImageLayout,
    TableMessage,
    camera_info_to_pinhole,
    camera_infos_to_stereo_rig,
    check_image_layout,
    msg_stamp_ns,
    image_layout_from_cdr,
    structured_to_pointcloud2,
    table_from_pointcloud2,
)

__all__ = [
    "PIPELINE_ERRORS",
    "Diagnostics",
    "ImageCheck",
    "InputQoS",
    "RigFromInfos",
    "NodeConfigError",
    "NodeInputError",
    "PipelineNode",
    "StampSync",
    "correspondences_from_table",
    "correspondences_to_table",
    "decision_to_tables",
    "declare_input_qos",
    "declare_localization_config",
    "declare_maps",
    "declare_parameter",
    "declare_tracking",
    "decode_table",
    "features_to_table",
    "publish_table",
    "retrieval_from_table",
    "retrieval_to_table",
    "run_node",
    "subscribe_table",
    "topic_key",
]


class NodeConfigError(ValueError):
    """A node parameter that is missing or invalid (the message names the parameter and the fix)."""


class NodeInputError(ValueError):
    """An input message (or a missing one) that a node cannot process for one frame."""


# Subsystem errors a node counts, reports and survives (one frame's output becomes empty / failed).
PIPELINE_ERRORS: tuple[type[Exception], ...] = (
    BridgeError, NodeInputError, LocalizationError, FeatureError, RetrievalError, SolverError, RecordError,
    ConsensusError, TwoViewError, CameraError, GeometryError, MapError, SyncError, TableError, TrackingError)

_NS = 1_000_000_000


# ---------------------------------------------------------------------------- parameters


def declare_parameter(node: Node, name: str, default: Any, description: str) -> Any:
    """Declare one parameter (floats accept integers from the command line) and return its value.

    A parameter the node already declared (two helpers sharing one) returns its value.
    """
    if node.has_parameter(name):
        return node.get_parameter(name).value
    is_float = isinstance(default, float)
    value = node.declare_parameter(
        name, default, ParameterDescriptor(description=description, dynamic_typing=is_float)).value
    if is_float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise NodeConfigError(f"parameter {name!r}={value!r} must be a number")
        return float(value)
    return value


def declare_maps(node: Node) -> list[LoadedMap]:
    """Declare ``maps`` (+ ``verify_map_checksums``) and open the maps in that order (index = position)."""
    dirs = node.declare_parameter(
        "maps", Parameter.Type.STRING_ARRAY,
        ParameterDescriptor(description="map directories, in the same order on every node (map index = position)"),
    ).value
    verify = declare_parameter(node, "verify_map_checksums", True, "check every map array's SHA-256 at start-up")
    if not dirs:
        raise NodeConfigError("parameter 'maps' is empty; give the map directories (-p maps:=\"['/path/a', ...]\")")
    maps = load_maps(list(dirs), verify_checksums=bool(verify))
    check_same_area([m.store for m in maps])
    return maps


def _set_features(c: LocalizationConfig, **kw: Any) -> LocalizationConfig:
    return replace(c, features=replace(c.features, **kw))


def _set_pnp(c: LocalizationConfig, **kw: Any) -> LocalizationConfig:
    return replace(c, pnp=replace(c.pnp, **kw))


# parameter -> (read from a config, write into a config, description); float defaults accept ints.
_LOCALIZATION_PARAMS: dict[str, tuple[Callable[[LocalizationConfig], Any],
                                      Callable[[LocalizationConfig, Any], LocalizationConfig], str]] = {
    "top_k": (lambda c: c.top_k, lambda c, v: replace(c, top_k=int(v)), "retrieved database frames per map"),
    "min_retrieval_similarity": (lambda c: float(c.min_retrieval_similarity),
                                 lambda c, v: replace(c, min_retrieval_similarity=v),
                                 "database frames at or below this VLAD similarity are not used"),
    "max_keypoints": (lambda c: c.features.max_keypoints, lambda c, v: _set_features(c, max_keypoints=int(v)),
                      "local features kept per image"),
    "match_ratio": (lambda c: float(c.match_ratio), lambda c, v: replace(c, match_ratio=v),
                    "Lowe ratio of query -> database matching"),
    "use_stereo_generalized": (lambda c: c.use_stereo_generalized,
                               lambda c, v: replace(c, use_stereo_generalized=bool(v)),
                               "also match cam1 and solve the rig as a generalized camera"),
    "keyframe_stereo": (lambda c: c.keyframe_stereo, lambda c, v: replace(c, keyframe_stereo=bool(v)),
                        "tracking mode: keyframes also extract and match cam1; false: cam0 only (about half "
                        "the keyframe CPU)"),
    "min_inliers": (lambda c: c.min_inliers, lambda c, v: replace(c, min_inliers=int(v)),
                    "inliers a map's final pose needs"),
    "pnp_max_reprojection_error_px": (lambda c: float(c.pnp.max_reprojection_error_px),
                                      lambda c, v: _set_pnp(c, max_reprojection_error_px=v),
                                      "RANSAC-PnP inlier threshold (px)"),
    "consecutive_ratio": (lambda c: float(c.consecutive_ratio), lambda c, v: replace(c, consecutive_ratio=v),
                          "Lowe ratio of frame k-1 -> k matching"),
    "consecutive_epipolar_px": (lambda c: float(c.consecutive_epipolar_px or 0.0),
                                lambda c, v: replace(c, consecutive_epipolar_px=v if v > 0 else None),
                                "epipolar filter of frame k-1 -> k matches (px); <= 0 disables it"),
    "unguided_keyframe_top_k": (lambda c: int(c.unguided_keyframe_top_k or 0),
                                lambda c, v: replace(c, unguided_keyframe_top_k=int(v) if v > 0 else None),
                                "tracking mode: a map with no prior pose for a keyframe (a drive's first) matches "
                                "only its this many most similar retrieved frames; <= 0: all top_k"),
    "unguided_keyframe_stop_inliers": (
        lambda c: int(c.unguided_keyframe_stop_inliers or 0),
        lambda c, v: replace(c, unguided_keyframe_stop_inliers=int(v) if v > 0 else None),
        "tracking mode: a keyframe without any prior pose tries the maps one at a time, most similar first, until "
        "one is solved with this many inliers; <= 0: every map"),
}


def declare_localization_config(node: Node, names: Sequence[str]) -> LocalizationConfig:
    """Declare ``preset`` and the named overrides (defaults: the preset's values); the LocalizationConfig."""
    preset = declare_parameter(node, "preset", "default",
                               f"localization preset: {', '.join(LOCALIZATION_PRESETS)}")
    if preset not in LOCALIZATION_PRESETS:
        raise NodeConfigError(f"parameter 'preset'={preset!r}; choose one of {', '.join(LOCALIZATION_PRESETS)}")
    config = LOCALIZATION_PRESETS[preset]
    for name in names:
        get, put, description = _LOCALIZATION_PARAMS[name]
        config = put(config, declare_parameter(node, name, get(config), description))
    if not 0 < config.features.max_keypoints <= MAX_KEYPOINTS:
        # the receiving nodes refuse features tables longer than this (cyberloc_ros.tables.MAX_KEYPOINTS)
        raise NodeConfigError(f"parameter 'max_keypoints'={config.features.max_keypoints}; use 1..{MAX_KEYPOINTS}")
    return config


def declare_tracking(node: Node) -> TrackingConfig | None:
    """Declare ``tracking`` and ``keyframe_interval_s``; the TrackingConfig, or None when not tracking.

    Tracking mode (the real-time graph): the pnp node tracks every frame against the maps and asks
    for a full localization of keyframes only (``/cyberloc/keyframes``); the retrieval and matcher
    nodes work on those frames only. Every node of a graph must be given the same value.
    """
    on = declare_parameter(node, "tracking", False,
                           "keyframe mode: full localization of keyframes only, map tracking in between "
                           "(give every node the same value)")
    interval = declare_parameter(node, "keyframe_interval_s", 1.0,
                                 "a keyframe per this many seconds of stamps (and whenever tracking is lost)")
    if not isinstance(on, bool):
        raise NodeConfigError(f"parameter 'tracking'={on!r} must be true or false")
    if interval < 0:
        raise NodeConfigError(f"parameter 'keyframe_interval_s'={interval} must be >= 0 (0: every frame)")
    return TrackingConfig(keyframe_interval_s=float(interval)) if on else None


@dataclass(frozen=True)
class InputQoS:
    """The QoS of a node's image and table subscriptions (and of its table publishers)."""

    image: QoSProfile
    table: QoSProfile


def declare_input_qos(node: Node) -> InputQoS:
    """Declare ``reliable_inputs``, ``image_qos_depth`` and ``table_qos_depth``; the profiles."""
    reliable = declare_parameter(node, "reliable_inputs", True,
                                 "RELIABLE image subscriptions (matches the replay; loses nothing at --rate 0); "
                                 "false: qos_profile_sensor_data")
    image_depth = declare_parameter(node, "image_qos_depth", 10, "KEEP_LAST depth of RELIABLE image subscriptions")
    table_depth = declare_parameter(node, "table_qos_depth", TABLE_QOS_DEPTH,
                                    "KEEP_LAST depth of table topics (RELIABLE)")
    if image_depth < 1 or table_depth < 1:
        raise NodeConfigError(f"image_qos_depth={image_depth}, table_qos_depth={table_depth}; both must be >= 1")

    def reliable_qos(depth: int) -> QoSProfile:
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=int(depth), reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE)

    return InputQoS(image=reliable_qos(image_depth) if reliable else qos_profile_sensor_data,
                    table=reliable_qos(table_depth))


# ---------------------------------------------------------------------------- diagnostics


@dataclass
class _Timing:
    count: int = 0
    total_s: float = 0.0
    max_s: float = 0.0
    last_s: float = 0.0

    def add(self, seconds: float) -> None:
        self.count += 1
        self.total_s += seconds
        self.max_s = max(self.max_s, seconds)
        self.last_s = seconds


def topic_key(topic: str) -> str:
    """A topic name as a diagnostics key part: ``/cyberloc/candidates`` -> ``cyberloc_candidates``."""
    return topic.strip("/").replace("/", "_")


MATCHED_PREFIX = "matched:"  # /diagnostics keys: subscriptions matched per publisher (Diagnostics.matched)
SUBSCRIBED_PREFIX = "subscribed:"  # /diagnostics keys: publishers matched per subscription (Diagnostics.matched)
MATCH_IGNORED_TOPICS = frozenset({tables.DIAGNOSTICS, "/rosout", "/parameter_events", tables.TF, tables.TF_STATIC})


class Diagnostics:
    """One node's counters, per-stage timings and last error, published as a DiagnosticArray."""

    def __init__(self, node: Node, *, period_s: float = 1.0, topic: str = tables.DIAGNOSTICS) -> None:
        self._node = node
        self.counts: Counter[str] = Counter()
        self.timings: dict[str, _Timing] = {}
        self.last_error = ""
        self._errors_reported = 0
        self._sources: list[Callable[[], Mapping[str, Any]]] = []
        self._pub = node.create_publisher(DiagnosticArray, topic, QoSProfile(depth=DIAGNOSTICS_QOS_DEPTH,
                                                                             reliability=ReliabilityPolicy.RELIABLE))
        if period_s > 0:  # steady clock: a paused /clock must not silence the diagnostics
            node.create_timer(period_s, self.publish, clock=Clock(clock_type=ClockType.STEADY_TIME))

    def count(self, key: str, n: int = 1) -> None:
        """Add `n` to counter `key`."""
        self.counts[key] += n

    def reject(self, topic: str, err: BaseException | str, reason: str | None = None) -> None:
        """Count a dropped input message: ``rejected_messages`` and ``rejected_<topic>_<reason>``, and log it.

        `reason` defaults to the error's own ``reason`` (TableError, BridgeError), else "invalid".
        """
        why = reason or getattr(err, "reason", None) or "invalid"
        self.counts["rejected_messages"] += 1
        self.counts[f"rejected_{topic_key(topic)}_{why}"] += 1
        self.last_error = f"rejected {topic} ({why}): {err}"
        self._node.get_logger().warning(self.last_error, throttle_duration_sec=1.0)

    def error(self, what: str, err: BaseException | str) -> None:
        """Count an error of kind `what` and log it (throttled)."""
        self.counts["errors"] += 1
        self.counts[f"errors_{what}"] += 1
        self.last_error = f"{what}: {err}"
        self._node.get_logger().warning(self.last_error, throttle_duration_sec=1.0)

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        """Time the enclosed block as stage `name` (also when it raises)."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.add_time(name, time.perf_counter() - t0)

    def add_time(self, name: str, seconds: float) -> None:
        """Record one duration of stage `name`."""
        self.timings.setdefault(name, _Timing()).add(float(seconds))

    def add_source(self, source: Callable[[], Mapping[str, Any]]) -> None:
        """Add values (e.g. a synchroniser's counters) read at every publish."""
        self._sources.append(source)

    def matched(self) -> dict[str, str]:
        """``matched:<topic>``: subscriptions matched by each of the node's publishers (its own DDS view).

        The run waits on these, not only on the graph's discovery, before replaying: a subscription
        another participant already sees may not yet be matched by this node's publisher, and a
        RELIABLE VOLATILE message published before that match is lost to it.
        """
        counts: dict[str, int] = {}  # the fewest over a node's publishers of one topic
        for pub in self._node.publishers:
            if pub.topic_name not in MATCH_IGNORED_TOPICS:
                n = int(pub.get_subscription_count())
                counts[pub.topic_name] = min(counts.get(pub.topic_name, n), n)
        # and ``subscribed:<topic>``, the publishers each subscription matched: a restarted node takes frames
        # once its inputs are matched (the run's supervisor waits on it before the replay goes on)
        subscribed: dict[str, int] = {}
        for sub in self._node.subscriptions:
            if sub.topic_name not in MATCH_IGNORED_TOPICS:
                n = int(sub.get_publisher_count())
                subscribed[sub.topic_name] = min(subscribed.get(sub.topic_name, n), n)
        return ({f"{MATCHED_PREFIX}{t}": str(n) for t, n in counts.items()}
                | {f"{SUBSCRIBED_PREFIX}{t}": str(n) for t, n in subscribed.items()})

    def status(self) -> DiagnosticStatus:
        """The current status: WARN when errors happened since the last publish, else OK."""
        values = {k: str(v) for k, v in sorted(self.counts.items())}
        values["pid"] = str(os.getpid())  # tells a restarted process's counters from the earlier one's
        for source in self._sources:
            values.update({k: str(v) for k, v in source().items()})
        values.update(self.matched())
        for name, t in sorted(self.timings.items()):
            values[f"time_{name}_ms_last"] = f"{1e3 * t.last_s:.2f}"
            values[f"time_{name}_ms_mean"] = f"{1e3 * t.total_s / max(t.count, 1):.2f}"
            values[f"time_{name}_ms_max"] = f"{1e3 * t.max_s:.2f}"
        fresh = self.counts["errors"] + self.counts["rejected_messages"] > self._errors_reported
        return DiagnosticStatus(level=DiagnosticStatus.WARN if fresh else DiagnosticStatus.OK,
                                name=self._node.get_fully_qualified_name(),
                                message=self.last_error if fresh else "ok",
                                hardware_id=self._node.get_name(),
                                values=[KeyValue(key=k, value=v) for k, v in values.items()])

    def publish(self) -> None:
        """Publish the status now."""
        status = self.status()
        self._errors_reported = self.counts["errors"] + self.counts["rejected_messages"]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self._node.get_clock().now().to_msg()
        self._pub.publish(msg)


# ---------------------------------------------------------------------------- camera rig


class RigFromInfos:
    """The stereo rig of the latest /cam0 and /cam1 camera infos (cam0 alone for a mono graph).

    CameraInfo comes with every image: the rig is rebuilt only when a calibration changes; a bad
    one is reported and the previous rig kept.
    """

    def __init__(self, diagnostics: "Diagnostics", stereo: bool) -> None:
        self._diagnostics = diagnostics
        self.stereo = bool(stereo)
        self._infos: dict[int, Any] = {}
        self._keys: dict[int, tuple] = {}
        self._rig: StereoRig | None = None
        self._stale = False

    def on_info(self, index: int, msg: Any) -> None:
        """Take camera `index`'s CameraInfo; one that is no valid rectified camera is rejected and dropped.

        Only valid infos reach the rig, so a stream of bad ones between good ones does not rebuild
        it (which would restart tracking).
        """
        try:
            camera_info_to_pinhole(msg)
        except BridgeError as err:
            self._diagnostics.reject(tables.INFO1 if index else tables.INFO0, err)
            return
        key = (tuple(msg.k), tuple(msg.p), tuple(msg.d), msg.width, msg.height)
        if self._keys.get(index) != key:
            self._infos[index], self._keys[index] = msg, key
            self._stale = True

    def rig(self) -> StereoRig:
        """The current rig; NodeInputError before valid infos have come."""
        if self._stale:
            rig = None
            try:
                if self.stereo and 1 in self._infos and 0 in self._infos:
                    rig = camera_infos_to_stereo_rig(self._infos[0], self._infos[1])
                elif 0 in self._infos and not self.stereo:
                    cam0 = camera_info_to_pinhole(self._infos[0])
                    rig = StereoRig(cam0=cam0, cam1=cam0, cam1_from_cam0=np.eye(4))
            except BridgeError as err:
                self._diagnostics.error("camera_info", err)  # keep the previous rig
            if rig is not None and rig != self._rig:  # the same calibration keeps the same rig object
                self._rig = rig
            self._stale = False
        if self._rig is None:
            need = (f"{tables.INFO0} and {tables.INFO1}" if self.stereo else tables.INFO0)
            raise NodeInputError(f"no valid {need} received yet; cannot solve PnP")
        return self._rig


# ---------------------------------------------------------------------------- base class


class PipelineNode(Node):
    """A pipeline node built by ``_setup``; a node whose set-up fails is destroyed, never left half-built."""

    NODE_NAME = "cyberloc_node"

    def __init__(self, *, node_name: str | None = None, **node_kwargs: Any) -> None:
        super().__init__(node_name or self.NODE_NAME, **node_kwargs)
        try:
            self._setup()
        except BaseException:
            super().destroy_node()  # a half-built node must not linger in the context
            raise

    def _setup(self) -> None:
        raise NotImplementedError

    def declare_diagnostics(self) -> Diagnostics:
        """Declare ``diagnostics_period_s`` and create the node's Diagnostics."""
        return Diagnostics(self, period_s=declare_parameter(self, "diagnostics_period_s", 1.0,
                                                            "seconds between /diagnostics"))


# ---------------------------------------------------------------------------- synchronisation


class StampSync:
    """A StampSynchronizer fed from subscriptions, timed by the steady clock, polled by a timer.

    Declares ``sync_capacity`` and ``sync_timeout_s``; `on_group` gets every released group
    (complete or not) in stamp order, inside the callback that released it.
    Streams are taken as ordered (``SyncConfig.ordered_streams``).
    """

    def __init__(self, node: Node, keys: Sequence[str], on_group: Callable[[SyncGroup], None],
                 diagnostics: Diagnostics, *, timeout_s: float = 2.0, capacity: int = 10,
                 label: str = "sync", timeout_param: str = "sync_timeout_s") -> None:
        capacity = declare_parameter(node, "sync_capacity", capacity,
                                     "most frames waiting for their other inputs; the oldest goes out incomplete")
        timeout_s = declare_parameter(node, timeout_param, float(timeout_s),
                                      "a frame waits this long for its other inputs, then goes out incomplete")
        try:
            # Every input topic has one publisher sending in stamp order (the replay, or an upstream
            # node releasing in stamp order), so a stream past a frame will never bring it: such a
            # frame (e.g. one a restarted upstream node never saw) goes out at once, not after the timeout.
            self.core = StampSynchronizer(SyncConfig(keys=tuple(keys), capacity=int(capacity),
                                                     timeout_ns=int(timeout_s * _NS), ordered_streams=True))
        except SyncError as err:
            raise NodeConfigError(f"invalid synchroniser parameters: {err}") from err
        self._on_group = on_group
        self._diagnostics = diagnostics
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        diagnostics.add_source(lambda: {f"{label}_{k}": v for k, v in self.core.counts.items()}
                               | {f"{label}_pending": self.core.pending})
        node.create_timer(min(0.1, max(timeout_s / 4, 0.01)), self.poll, clock=self._steady)

    def add(self, key: str, stamp_ns: int, item: Any) -> None:
        """Add one input; released groups are handled at once."""
        self._emit(self.core.add(key, stamp_ns, item, self._steady.now().nanoseconds))

    def add_message(self, key: str, msg: Any) -> None:
        """Add a message under its header stamp; a bad stamp is counted as error ``stamp_<key>`` and dropped."""
        try:
            stamp = msg_stamp_ns(msg.header)
        except BridgeError as err:
            self._diagnostics.error(f"stamp_{key}", err)
            return
        self.add(key, stamp, msg)

    def poll(self) -> None:
        """Release the frames whose wait timed out."""
        self._emit(self.core.poll(self._steady.now().nanoseconds))

    def flush(self) -> None:
        """Release every pending frame."""
        self._emit(self.core.flush())

    def _emit(self, groups: list[SyncGroup]) -> None:
        for g in groups:
            self._on_group(g)


# ---------------------------------------------------------------------------- tables


def subscribe_table(node: Node, diagnostics: Diagnostics, topic: str, limits: TableLimits,
                    on_table: Callable[[TableMessage], None], qos: QoSProfile) -> Any:
    """Subscribe PointCloud2 `topic`; `on_table` gets each message that is a valid table of it (a TableMessage).

    Anything else is counted (:meth:`Diagnostics.reject`) and dropped before the node sees it.
    """
    from sensor_msgs.msg import PointCloud2

    def callback(msg: Any) -> None:
        try:
            decoded = table_from_pointcloud2(msg, topic, limits)
        except TableError as err:
            diagnostics.reject(topic, err)
            return
        on_table(decoded)

    return node.create_subscription(PointCloud2, topic, callback, qos)


def decode_table(msg: Any, dtype: np.dtype, topic: str) -> np.ndarray:
    """The rows of a received table: a TableMessage's (already checked), or a PointCloud2 checked now.

    Raises TableError when the message is not a valid table of `topic` with dtype `dtype`.
    """
    decoded = msg if isinstance(msg, TableMessage) else table_from_pointcloud2(msg, topic)
    if decoded.table.dtype != np.dtype(dtype):
        raise TableError(f"{topic}: table of dtype {decoded.table.dtype}, expected {np.dtype(dtype)}", topic=topic,
                         reason="dtype")
    return decoded.table


def publish_table(publisher: Any, table: np.ndarray, stamp_ns: int, frame_id: str) -> None:
    """Publish a table as PointCloud2 with the given header."""
    publisher.publish(structured_to_pointcloud2(table, stamp_ns, frame_id))


# ---------------------------------------------------------------------------- images


class ImageCheck:
    """Which raw (CDR) images of one camera topic may enter the graph, decided from their claimed fields.

    An image is taken when it parses as a sensor_msgs/Image, its stamp is a valid time, its encoding
    is supported, its size is under the cap (``msg_bridges.MAX_IMAGE_PIXELS``) and equal to the
    latest valid camera_info's of that camera, and its data is exactly ``height * step`` bytes: all
    read without touching (or copying) the pixels. The entry nodes (retrieval, pnp) check before the
    stamp gate, so a malformed image with a far-future stamp cannot move the gate; the run's
    collector applies the same check so both count the same frames.
    """

    def __init__(self, topic: str) -> None:
        self.topic = topic
        self.size: tuple[int, int] | None = None  # (width, height) of the latest valid camera_info

    def on_camera_info(self, msg: Any) -> BridgeError | None:
        """Take a camera_info's image size; the error (nothing taken) when it is no valid rectified camera."""
        try:
            cam = camera_info_to_pinhole(msg)
        except BridgeError as err:
            return err
        self.size = (int(cam.width), int(cam.height))
        return None

    def check(self, raw: bytes) -> tuple[ImageLayout | None, ImageBridgeError | None]:
        """(layout, None) for an image the graph takes, else (layout or None, the error with its reason)."""
        layout = None
        try:
            layout = image_layout_from_cdr(raw)
            check_image_layout(layout, expected_size=self.size, what=self.topic)
        except ImageBridgeError as err:
            return layout, err
        return layout, None


# ---------------------------------------------------------------------------- main


def run_node(factory: Callable[[], Node], args: Sequence[str] | None, *,
             on_exit: Callable[[Node], None] | None = None) -> int:
    """Jazzy main(): init, build the node, spin until shut down; `on_exit` runs before the node is destroyed.

    Returns 0 on a normal or interrupted end, 2 when the node cannot start (bad parameters or maps).
    """
    from cyberloc_ros.orchestrator import watch_parent

    rclpy.init(args=args)
    watch_parent()  # a graph process killed outright takes its nodes with it
    node: Node | None = None
    try:
        node = factory()
        rclpy.spin(node)
        return 0
    except (NodeConfigError, *PIPELINE_ERRORS) as err:
        if node is not None:
            raise
        print(f"error: {err}", file=sys.stderr)
        return 2
    except (KeyboardInterrupt, ExternalShutdownException):
        return 0
    finally:
        if node is not None:
            if on_exit is not None:
                on_exit(node)
            node.destroy_node()
        rclpy.try_shutdown()


def warm_up(node: Node, maps: Sequence[LoadedMap], config: LocalizationConfig, diagnostics: Diagnostics, *,
            extractor: Any = None, match: bool = False) -> None:
    """Run the node's stages once on a synthetic image before it subscribes (parameter ``warm_up``).

    The first call of each stage pays for lazy imports, allocations and the first reads of the
    memory-mapped maps (about 0.3 s on this machine); without a warm-up the drive's first keyframe
    pays it, and the first pose comes that much later. With `match`, matching and solving run
    unguided and guided (by a map frame's pose), as a drive's first keyframe and the ones after it.
    Never fatal: a failure is logged.
    """
    if not declare_parameter(node, "warm_up", True, "run the stages once on a synthetic image at start-up "
                                                    "(the first keyframe then does not pay the first-call costs)"):
        return
    import cv2  # here, not at the top: the collector and recorder import this module and never need cv2

    t0 = time.perf_counter()
    try:
        rig = maps[0].store.rig
        rng = np.random.default_rng(0)
        image = rng.integers(0, 256, (rig.cam0.height, rig.cam0.width), dtype=np.uint8)
        image = cv2.GaussianBlur(image, (0, 0), 2.0)  # blobs at several scales: keypoints like a real image's
        image = cv2.normalize(image, None, 0, 255, cv2.NORM_MINMAX)
        qf = extract_query_features(QueryFrame(stamp_ns=1, image0=image), maps, config, extractor=extractor,
                                    keyframe=True)
        ret = retrieve(qf, maps, config)
        if match:
            corr = match_to_maps(qf, ret, maps, config)
            solve_candidates(corr, rig, maps, config, retrieval=ret)
            # ... and guided by a prior pose (a map frame's own), as every keyframe after a drive's first: its
            # first call imports scipy.spatial, which would otherwise delay the drive's second keyframe result.
            prior = {m.map_id: m.common_from_map @ np.asarray(m.store.array("frames/map_from_cam0")[0], np.float64)
                     for m in maps if m.num_frames}
            if prior:
                localize_keyframe(qf, ret, maps, rig, config, prior)
    except (*PIPELINE_ERRORS, ValueError, RuntimeError, cv2.error) as err:  # never stops the node
        diagnostics.error("warm_up", err)
        return
    diagnostics.add_time("warm_up", time.perf_counter() - t0)
    node.get_logger().info(f"warmed up in {time.perf_counter() - t0:.2f} s")
