"""`cyberloc_consensus`: the online multi-session consensus, one selected map pose (or none) per frame.

Subscribes ``/cyberloc/candidates``, ``/cyberloc/candidate_inliers`` and ``/cyberloc/tracks``,
joined by stamp (a frame whose tracks do not come within ``sync_timeout_s`` is scored without
2D-2D matches, counted), and ``/cam0/camera_info`` for the Sampson scores. A ConsensusWindow
(``window``, ``lag``, ``sampson_threshold_px``, ``max_gap_s``) decides frame t - lag when frame t
arrives; a stamp <= the previous one (or later by more than ``max_gap_s``) is a time jump: the
pending frames are decided and the window restarts. Publishes for every frame, in stamp order,
``/cyberloc/selected`` (one row; map -1 and a NaN pose = no global pose) and
``/cyberloc/selected_inliers``, and with ``frame_done`` a std_msgs/Header on /cyberloc/frame_done
(the replay's acknowledgement). Pending frames are decided after ``idle_flush_s`` without input
and on shutdown (published while the context is still up).
"""
from __future__ import annotations

import time
from dataclasses import replace
from typing import Any, Sequence

import numpy as np
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, PointCloud2
from std_msgs.msg import Header

from cyberloc_ros.consensus import PRESETS, ConsensusConfig, ConsensusError, ConsensusWindow, Decision, score_matrix
from cyberloc_ros.dds import ensure_host_local_dds
from cyberloc_ros.nodes.common import (
    PipelineNode,
    PIPELINE_ERRORS,
    NodeConfigError,
    NodeInputError,
    StampSync,
    decision_to_tables,
    declare_input_qos,
    declare_maps,
    declare_parameter,
    decode_table,
    publish_table,
    run_node,
    subscribe_table,
)
from cyberloc_ros.records import FrameCandidates, TwoViewMatches
from cyberloc_ros.sync import SyncGroup
from cyberloc_ros.tables import (
    CANDIDATE_DTYPE,
    CANDIDATE_INLIERS,
    CANDIDATES,
    FRAME_DONE,
    INFO0,
    INLIER_DTYPE,
    SELECTED,
    SELECTED_INLIERS,
    TRACK_DTYPE,
    TRACKS,
    TableLimits,
    candidates_from_tables,
    tracks_from_table,
)
from msg_bridges import BridgeError, camera_info_to_pinhole, msg_stamp_ns, make_header, rclpy_types

__all__ = ["ConsensusNode", "main"]


class ConsensusNode(PipelineNode):
    """Keeps a ConsensusWindow over the frames' candidates and publishes each frame's decision."""

    NODE_NAME = "cyberloc_consensus"

    def _setup(self) -> None:
        self.map_ids = [m.map_id for m in declare_maps(self)]
        self.config = self._declare_config()
        try:
            self.window = ConsensusWindow(self.config)
        except ConsensusError as err:
            raise NodeConfigError(f"consensus preset or parameters unusable online: {err}") from err
        qos = declare_input_qos(self)
        self.diagnostics = self.declare_diagnostics()
        self._idle_flush_s = declare_parameter(self, "idle_flush_s", 5.0,
                                               "decide pending frames after this long without input; <= 0 never")
        frame_done = declare_parameter(self, "frame_done", False, f"publish a std_msgs/Header on {FRAME_DONE} "
                                       "per decided frame (the replay's acknowledgement)")
        self.sync = StampSync(self, ("candidates", "inliers", "tracks"), self._on_frame, self.diagnostics)
        self.diagnostics.add_source(lambda: {"window_resets": self.window.num_resets,
                                             "window_pending": self.window.pending})
        self._camera: np.ndarray | None = None
        self._previous: FrameCandidates | None = None
        self._frame_ids: dict[int, str] = {}
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._last_input_ns = self._steady.now().nanoseconds
        self._selected_pub = self.create_publisher(PointCloud2, SELECTED, qos.table)
        self._inliers_pub = self.create_publisher(PointCloud2, SELECTED_INLIERS, qos.table)
        self._done_pub = (self.create_publisher(Header, FRAME_DONE, QoSProfile(depth=100,
                                                reliability=ReliabilityPolicy.RELIABLE)) if frame_done else None)
        limits = TableLimits(num_maps=len(self.map_ids))
        for key, topic in (("candidates", CANDIDATES), ("inliers", CANDIDATE_INLIERS), ("tracks", TRACKS)):
            subscribe_table(self, self.diagnostics, topic, limits, lambda m, k=key: self._add(k, m), qos.table)
        self.create_subscription(CameraInfo, INFO0, self._on_info0, qos.image)
        if self._idle_flush_s > 0:
            self.create_timer(min(0.5, self._idle_flush_s / 2), self._on_idle_timer, clock=self._steady)

    def _declare_config(self) -> ConsensusConfig:
        preset = declare_parameter(self, "consensus_preset", "online", f"consensus preset: {', '.join(PRESETS)}")
        if preset not in PRESETS:
            raise NodeConfigError(f"parameter 'consensus_preset'={preset!r}; choose one of {', '.join(PRESETS)}")
        base = PRESETS[preset]
        values = {
            "window": declare_parameter(self, "window", base.window, "frames kept in the sliding window (W)"),
            "lag": declare_parameter(self, "lag", base.lag, "decide frame t - lag when frame t arrives (L)"),
            "sampson_threshold_px": declare_parameter(self, "sampson_threshold_px", float(base.sampson_threshold_px),
                                                      "a 2D-2D match supports a candidate pair below this error"),
            "max_gap_s": declare_parameter(self, "max_gap_s", float(base.max_gap_s),
                                           "a larger forward stamp gap restarts the window"),
        }
        try:
            return replace(base, **values)
        except ConsensusError as err:
            raise NodeConfigError(f"invalid consensus parameters: {err}") from err

    def _add(self, key: str, msg: Any) -> None:
        try:
            stamp = msg_stamp_ns(msg.header)
        except BridgeError as err:
            self.diagnostics.error(f"stamp_{key}", err)
            return
        self._last_input_ns = self._steady.now().nanoseconds
        self.sync.add(key, stamp, msg)

    def _on_info0(self, msg: CameraInfo) -> None:
        try:
            self._camera = camera_info_to_pinhole(msg).K
        except BridgeError as err:
            self.diagnostics.reject(INFO0, err)

    def _on_frame(self, group: SyncGroup) -> None:
        t0 = time.perf_counter()
        stamp = group.stamp_ns
        frame = FrameCandidates(stamp_ns=stamp)
        matches = None
        try:
            frame = self._frame(group)
            matches = self._matches(group)
        except PIPELINE_ERRORS as err:
            self.diagnostics.error("frame", err)
        self._frame_ids[stamp] = next(iter(group.items.values())).header.frame_id
        with self.diagnostics.stage("consensus"):
            try:
                decisions = self.window.push_scores(frame, self._scores(frame, matches))
            except PIPELINE_ERRORS as err:
                self.diagnostics.error("scores", err)
                decisions = self.window.push_scores(frame, None)
        self._previous = frame
        self._publish(decisions)
        self.diagnostics.add_time("total", time.perf_counter() - t0)

    def _frame(self, group: SyncGroup) -> FrameCandidates:
        if "candidates" not in group.items:
            self.diagnostics.count("frames_without_candidates")  # decided as "no global pose"
            return FrameCandidates(stamp_ns=group.stamp_ns)
        rows = decode_table(group.items["candidates"], CANDIDATE_DTYPE, CANDIDATES)
        if len(rows) and int(rows["map"].max()) >= len(self.map_ids):
            raise NodeInputError(f"{CANDIDATES}: map index {int(rows['map'].max())} but {len(self.map_ids)} maps; "
                              "give every node the same 'maps' list")
        if "inliers" in group.items:
            inliers = decode_table(group.items["inliers"], INLIER_DTYPE, CANDIDATE_INLIERS)
        else:
            self.diagnostics.count("frames_without_inliers")
            inliers = np.zeros(0, INLIER_DTYPE)
        return FrameCandidates(stamp_ns=group.stamp_ns,
                               candidates=tuple(candidates_from_tables(rows, inliers, self.map_ids)))

    def _matches(self, group: SyncGroup) -> TwoViewMatches | None:
        if "tracks" not in group.items:
            self.diagnostics.count("frames_without_tracks")
            return None
        return tracks_from_table(decode_table(group.items["tracks"], TRACK_DTYPE, TRACKS), group.stamp_ns)

    def _scores(self, frame: FrameCandidates, matches: TwoViewMatches | None) -> np.ndarray | None:
        """Sampson scores previous -> this frame, or None (no evidence) when they cannot be computed."""
        prev = self._previous
        if matches is None or prev is None or not prev.valid() or not frame.valid():
            return None
        if matches.stamp_a_ns != prev.stamp_ns:
            self.diagnostics.count("tracks_not_from_previous_frame")
            return None
        if self._camera is None:
            self.diagnostics.count("tracks_without_camera_info")
            return None
        return score_matrix(prev, frame, matches, self._camera, self.config)

    def _publish(self, decisions: list[Decision]) -> None:
        for d in decisions:
            frame_id = self._frame_ids.pop(d.stamp_ns, "")
            row, inliers = decision_to_tables(d, self.map_ids)
            publish_table(self._selected_pub, row, d.stamp_ns, frame_id)
            publish_table(self._inliers_pub, inliers, d.stamp_ns, frame_id)
            if self._done_pub is not None:
                self._done_pub.publish(make_header(d.stamp_ns, frame_id, rclpy_types()))
            self.diagnostics.count("frames_out")
            self.diagnostics.count("selected_ok" if d.ok else "selected_none")
        if len(self._frame_ids) > 4 * self.config.window:  # frames the window never decided (should not happen)
            for stamp in sorted(self._frame_ids)[:-self.config.window]:
                del self._frame_ids[stamp]

    def flush(self) -> None:
        """Release every frame waiting for inputs and decide every pending frame (end of input)."""
        self.sync.flush()
        self._publish(self.window.flush())
        self._previous = None

    def _on_idle_timer(self) -> None:
        idle_s = (self._steady.now().nanoseconds - self._last_input_ns) / 1e9
        if idle_s >= self._idle_flush_s and (self.window.pending or self.sync.core.pending):
            self.flush()


def _flush_on_exit(node: Node) -> None:
    assert isinstance(node, ConsensusNode)
    if node.context.ok():
        node.flush()
    elif node.window.pending:
        node.get_logger().warning(f"shut down with {node.window.pending} undecided frames (context already down)")


def main(args: Sequence[str] | None = None) -> int:
    """Entry point of `cyberloc_consensus`."""
    ensure_host_local_dds()
    return run_node(ConsensusNode, args, on_exit=_flush_on_exit)


if __name__ == "__main__":
    raise SystemExit(main())
