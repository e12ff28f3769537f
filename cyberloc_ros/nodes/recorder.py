"""Recorder node (inside ``cyberloc localize``): writes what the graph publishes into the run's recording.

Raw (serialized) subscriptions, RELIABLE with the depth each topic's publisher offers: the bytes go
to :class:`~cyberloc_ros.recording.RunRecorder` as they came off the wire, logged at their header
stamps. ``/clock`` is subscribed too (not recorded): it gives the drive's time to messages that
carry a zero stamp.
"""
from __future__ import annotations

from typing import Sequence

from rclpy.node import Node
from rclpy.qos import QoSHistoryPolicy, QoSProfile, QoSReliabilityPolicy

from cyberloc_ros.bagio import BagError, cdr_header_stamp_ns
from cyberloc_ros.recording import RecordedTopic, RunRecorder
from cyberloc_ros.nodes.replay import message_class
from cyberloc_ros.tables import CLOCK

__all__ = ["RecorderNode"]

_DEPTH_FLOOR = 200  # the recorder must not fall behind a burst of backfilled poses


class RecorderNode(Node):
    """Subscribes each of `topics` raw and hands every message to `recorder`."""

    def __init__(self, recorder: RunRecorder, topics: Sequence[RecordedTopic], **kwargs: object) -> None:
        super().__init__("cyberloc_recorder", **kwargs)
        from rosgraph_msgs.msg import Clock

        self.recorder = recorder
        for t in topics:
            qos = QoSProfile(reliability=QoSReliabilityPolicy.RELIABLE, history=QoSHistoryPolicy.KEEP_LAST,
                             depth=max(_DEPTH_FLOOR, t.depth))
            self.create_subscription(message_class(t.msgtype), t.name,
                                     lambda raw, name=t.name: self.recorder.write(name, raw), qos, raw=True)
        self.create_subscription(Clock, CLOCK, self._on_clock, QoSProfile(depth=10), raw=True)

    def _on_clock(self, raw: bytes) -> None:
        try:
            self.recorder.note_time(cdr_header_stamp_ns(raw))  # Clock's first field is its Time, as a Header's
        except BagError:
            return
