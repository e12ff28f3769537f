"""Observer node (inside ``cyberloc bench faults``): a run's graph seen from outside, for fault injection.

Subscribes ``/cam0/image_rect`` (the frames entering the graph), ``/cyberloc/keyframes`` (the pnp
node's requests), ``/cyberloc/keyframe_candidates`` (their full results), ``/cyberloc/pose`` and
``/cyberloc/frame_done`` (raw CDR: only the header stamp is read), and ``/diagnostics`` (each node's
process id), and records the arrival times into a
:class:`~cyberloc_ros.bench.timeline.RunTimeline`. `on_event(kind, stamp_ns, t_s)` is called after
each recorded message (kind "image", "keyframe", "keyframe_result", "pose" or "done"), in the executor's
thread, so a fault can be injected at the instant a keyframe is asked. It publishes nothing.
"""
from __future__ import annotations

import time
from typing import Callable

from rclpy.node import Node
from rclpy.qos import QoSHistoryPolicy, QoSProfile, QoSReliabilityPolicy

from cyberloc_ros.bagio import BagError
from cyberloc_ros.bagio import cdr_header_stamp_ns
from cyberloc_ros.bench.timeline import RunTimeline
from cyberloc_ros.tables import DIAGNOSTICS, FRAME_DONE, IMAGE0, KEYFRAMES, KEYFRAME_CANDIDATES, POSE

__all__ = ["ObserverNode"]

RELIABLE = QoSProfile(reliability=QoSReliabilityPolicy.RELIABLE, history=QoSHistoryPolicy.KEEP_LAST, depth=200)
EventCallback = Callable[[str, int, float], None]


class ObserverNode(Node):
    """Records when keyframes are asked and answered, poses and completions arrive, and node processes change."""

    def __init__(self, timeline: RunTimeline, on_event: EventCallback | None = None, **kwargs: object) -> None:
        super().__init__("cyberloc_fault_observer", **kwargs)
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseWithCovarianceStamped
        from sensor_msgs.msg import Image, PointCloud2
        from std_msgs.msg import Header

        self.timeline = timeline
        self._on_event = on_event
        self.undecodable = 0
        for topic, msgtype, kind, record in (
                (IMAGE0, Image, "image", timeline.image),
                (KEYFRAMES, PointCloud2, "keyframe", timeline.keyframe_asked),
                (KEYFRAME_CANDIDATES, PointCloud2, "keyframe_result", timeline.keyframe_answered),
                (POSE, PoseWithCovarianceStamped, "pose", timeline.pose),
                (FRAME_DONE, Header, "done", timeline.frame_done)):
            self.create_subscription(msgtype, topic, lambda raw, k=kind, r=record: self._on_raw(k, r, raw),
                                     RELIABLE, raw=True)
        self.create_subscription(DiagnosticArray, DIAGNOSTICS, self._on_diag, RELIABLE)

    def _on_raw(self, kind: str, record: Callable[[int, float], None], raw: bytes) -> None:
        t = time.monotonic()
        try:
            stamp = cdr_header_stamp_ns(raw)
        except BagError:
            self.undecodable += 1
            return
        record(stamp, t)
        if self._on_event is not None:
            self._on_event(kind, stamp, t)

    def _on_diag(self, msg: object) -> None:
        t = time.monotonic()
        for st in getattr(msg, "status", []):
            pid = next((kv.value for kv in st.values if kv.key == "pid"), None)
            if pid is not None:
                self.timeline.node_pid(str(st.hardware_id), str(pid), t)
