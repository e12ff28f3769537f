"""Collector node (inside ``cyberloc localize``): fills the run's frame ledger from the live graph.

Subscribes the query images (raw CDR: only the header and size fields are read), ``/cam0/camera_info``,
``/cyberloc/pose``, ``/cyberloc/frame_done`` (std_msgs/Header; ``frame_id`` = "ok" or "no_pose: <reason>")
and ``/diagnostics`` (per-stage times as ``time_<stage>_ms_last`` values; each publisher's matched
subscriptions as ``matched:<topic>``, which the run waits on before replaying, and each subscription's
matched publishers as ``subscribed:<topic>``, which it waits on before a restarted node gets frames).
Images go through the graph entry's own :class:`~cyberloc_ros.nodes.common.ImageCheck` (then the ledger's stamp gate), so the
ledger counts as frames what the graph takes; a refused image is a rejected frame once its camera_info
is seen (:meth:`~cyberloc_ros.ledger.FrameLedger.malformed_image`).
"""
from __future__ import annotations

import time

from rclpy.node import Node
from rclpy.qos import QoSHistoryPolicy, QoSProfile, QoSReliabilityPolicy

from cyberloc_ros.bagio import BagError
from cyberloc_ros.bagio import cdr_header_stamp_ns
from cyberloc_ros.ledger import FrameLedger
from cyberloc_ros.nodes.common import MATCHED_PREFIX, SUBSCRIBED_PREFIX, ImageCheck
from cyberloc_ros.tables import DIAGNOSTICS, FRAME_DONE, IMAGE0, INFO0, POSE
from msg_bridges import BridgeError, msg_stamp_ns, pose_with_covariance_stamped_to_record

__all__ = ["CollectorNode"]

RELIABLE = QoSProfile(reliability=QoSReliabilityPolicy.RELIABLE, history=QoSHistoryPolicy.KEEP_LAST, depth=200)


class CollectorNode(Node):
    """Records when each frame's image, pose and completion are seen (wall clock)."""

    def __init__(self, ledger: FrameLedger, **kwargs: object) -> None:
        super().__init__("cyberloc_collector", **kwargs)
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseWithCovarianceStamped
        from sensor_msgs.msg import CameraInfo, Image
        from std_msgs.msg import Header

        self.ledger = ledger
        self._check = ImageCheck(IMAGE0)
        self.create_subscription(Image, IMAGE0, self._on_image, RELIABLE, raw=True)
        self.create_subscription(CameraInfo, INFO0, self._on_info, RELIABLE)
        self.create_subscription(PoseWithCovarianceStamped, POSE, self._on_pose, RELIABLE)
        self.create_subscription(Header, FRAME_DONE, self._on_done, RELIABLE)
        self.create_subscription(DiagnosticArray, DIAGNOSTICS, self._on_diag, RELIABLE)

    def _on_image(self, raw: bytes) -> None:
        layout, err = self._check.check(raw)
        if err is None:
            self.ledger.image(layout.stamp_ns, time.monotonic())
            return
        stamp = layout.stamp_ns if layout is not None else None
        if stamp is None:
            try:
                stamp = cdr_header_stamp_ns(raw)
            except BagError:
                stamp = None
        self.ledger.malformed_image(stamp, f"image refused ({err.reason}): {err}")

    def _on_info(self, msg: object) -> None:
        if self._check.on_camera_info(msg) is None:
            try:
                self.ledger.camera_info(msg_stamp_ns(msg.header))  # type: ignore[attr-defined]
            except BridgeError:
                return

    def _on_pose(self, msg: object) -> None:
        try:
            rec = pose_with_covariance_stamped_to_record(msg, "cam0")
        except BridgeError as exc:
            self.get_logger().warning(f"undecodable /cyberloc/pose: {exc}")
            return
        self.ledger.pose(rec.stamp_ns, time.monotonic(), rec.parent_from_child, rec.covariance_ros)

    def _on_done(self, msg: object) -> None:
        status = str(getattr(msg, "frame_id", ""))
        self.ledger.done(msg_stamp_ns(msg), time.monotonic(),
                         None if status in ("", "ok") else status.removeprefix("no_pose:").strip())

    def _on_diag(self, msg: object) -> None:
        for st in getattr(msg, "status", []):
            self.ledger.node_reported_s[str(st.hardware_id)] = time.monotonic()
            self.ledger.counters(str(st.hardware_id), {kv.key: kv.value for kv in st.values if not kv.key.startswith(
                ("time_", MATCHED_PREFIX, SUBSCRIBED_PREFIX))})
            for prefix, into in ((MATCHED_PREFIX, self.ledger.node_matched),
                                 (SUBSCRIBED_PREFIX, self.ledger.node_subscribed)):
                counts = {}
                for kv in st.values:
                    if kv.key.startswith(prefix):
                        try:
                            counts[kv.key[len(prefix):]] = int(kv.value)
                        except ValueError:
                            continue
                into[str(st.hardware_id)] = counts
            for kv in st.values:
                # Nodes report `time_<stage>_ms_last` (see nodes.common.Diagnostics).
                if kv.key.startswith("time_") and kv.key.endswith("_ms_last"):
                    try:
                        self.ledger.stage_time(f"{st.hardware_id}/{kv.key[5:-8]}", float(kv.value) / 1e3)
                    except ValueError:
                        continue
