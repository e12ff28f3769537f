"""`cyberloc_replay`: play a rosbag2 bag into the graph, raw CDR as recorded, with /clock and back-pressure.

QoS: every bag topic is published RELIABLE, KEEP_LAST(qos_depth), VOLATILE. RELIABLE publishers
match RELIABLE and BEST_EFFORT subscribers alike, so sensor consumers may keep
`qos_profile_sensor_data`; a best-effort or shallow subscriber can still drop frames when it
falls behind, which is what acknowledgements prevent.

Acknowledgements (``ack_topic``): the downstream graph publishes a std_msgs/msg/Header per
processed pace-topic frame, RELIABLE, carrying that frame's header stamp (a node handling an
Image can publish ``image.header`` as is). Acks are cumulative: a stamp releases every earlier
frame too. At most ``max_in_flight`` frames are unacknowledged at any time.

Clock: with ``publish_clock`` a rosgraph_msgs/Clock is published on ``clock_topic`` right
before the first message of each new log time, so a ``use_sim_time`` node's clock never runs
ahead of the data it has been sent. Playback itself is paced by the steady clock, so this node
must not itself run with ``use_sim_time``.

Loops (``loops`` > 1): the window is played that many times as one continuous drive, each loop's
log times (so /clock) and header stamps shifted by the window's span plus one frame period, so a
long replay needs no long bag (frames published / dropped count every loop).
"""
from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path
from typing import Any, Sequence

import rclpy
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.clock import Clock, ClockType
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.task import Future
from rosgraph_msgs.msg import Clock as ClockMsg
from std_msgs.msg import Header

from cyberloc_ros.bagio import BagError, bag_summary, iter_raw_messages
from cyberloc_ros.dds import ensure_host_local_dds
from cyberloc_ros.replay import (
    DEFAULT_PACE_TOPIC,
    LoopedMessages,
    PublishTally,
    ReplayConfig,
    ReplayError,
    ReplayReport,
    ReplayScheduler,
    plan_replay,
    write_report,
)
from cyberloc_ros.tables import CLOCK

__all__ = ["ReplayNode", "build_arg_parser", "config_from_args", "main", "message_class", "parse_min_subscribers"]

_WAIT_POLL_NS = 20_000_000
_MATCH_SETTLE_NS = 300_000_000  # after every topic matched (this side), before the first message
_NS = 1_000_000_000

# ROS parameters cannot be None: these sentinels stand for it (documented per parameter).
_PARAMS: dict[str, tuple[Any, str]] = {
    "bag": ("", "rosbag2 bag directory to play (required)"),
    "rate": (1.0, "playback speed: 1.0 recorded speed, 0 as fast as acknowledgements allow"),
    "start_offset_s": (0.0, "skip this many seconds from the bag's first message"),
    "duration_s": (-1.0, "play this many seconds; < 0 plays to the end"),
    "start_ns": (-1, "absolute log time (ns) to start at; -1 unset"),
    "stop_ns": (-1, "absolute log time (ns) to stop before; -1 unset"),
    "topics": (None, "topics to play; unset or empty plays every topic"),
    "publish_clock": (True, "publish rosgraph_msgs/Clock before each new log time"),
    "clock_topic": (CLOCK, "topic of the published clock"),
    "pace_topic": (DEFAULT_PACE_TOPIC, "topic whose messages count as frames for back-pressure"),
    "ack_topic": ("", "std_msgs/Header acknowledgements of processed frames; empty disables"),
    "max_in_flight": (2, "most frames published and not yet acknowledged"),
    "ack_timeout_s": (10.0, "release a frame unacknowledged this long; <= 0 waits forever"),
    "wait_for_subscribers": (False, "wait until every played topic has a subscriber before starting"),
    "wait_timeout_s": (10.0, "give up waiting for subscribers after this long and start anyway"),
    "qos_depth": (50, "KEEP_LAST depth of the RELIABLE publishers"),
    "max_batch": (64, "most messages published per timer callback"),
    "summary_path": ("", "write the per-topic counts as JSON here; empty disables"),
    "every": (1, "replay every N-th frame of the frame topics only"),
    "frame_topics": (None, "topics decimated by `every` (images and camera infos by default)"),
    "min_subscribers": (None, "'TOPIC=N' entries: with wait_for_subscribers, wait for N subscribers on TOPIC"),
    "drop_when_busy": (False, "rate > 0 with acks: drop (and count) frames due while max_in_flight are unacked"),
    "loops": (1, "play the window this many times, each loop's stamps shifted past the previous loop's"),
    "release_topic": ("", "std_msgs/Header releases of unacknowledged frames the graph lost (a restarted node's); "
                          "empty disables"),
}


def message_class(msgtype: str) -> type:
    """The rclpy message class of a ROS type name, e.g. 'sensor_msgs/msg/Image'."""
    parts = msgtype.split("/")
    if len(parts) != 3 or parts[1] != "msg":
        raise ReplayError(f"message type {msgtype!r} is not of the form 'package/msg/Name'")
    try:
        return getattr(importlib.import_module(f"{parts[0]}.msg"), parts[2])
    except (ImportError, AttributeError) as err:
        raise ReplayError(f"message type {msgtype} is not installed ({err}); install its interface package "
                          f"or leave its topic out with --topics") from err


# Accept `-p rate:=0` (an integer on the command line) as well as 0.0.
_FLOAT_PARAMS = ("rate", "start_offset_s", "duration_s", "ack_timeout_s", "wait_timeout_s")

# The parameter value that stands for a config field's None.
_NONE_SENTINELS: dict[str, Any] = {"duration_s": -1.0, "start_ns": -1, "stop_ns": -1, "ack_topic": "",
                                   "ack_timeout_s": 0.0, "summary_path": "", "release_topic": ""}


def _to_param(name: str, value: Any) -> Any:
    if name == "min_subscribers":
        return [f"{t}={n}" for t, n in value]
    if value is None:
        return _NONE_SENTINELS[name]
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, tuple):
        return list(value)
    return value


def _from_params(values: dict[str, Any]) -> ReplayConfig:
    def none_if(v: Any, pred: Any) -> Any:
        return None if pred(v) else v

    return ReplayConfig(
        bag=values["bag"], rate=float(values["rate"]), start_offset_s=float(values["start_offset_s"]),
        duration_s=none_if(float(values["duration_s"]), lambda v: v < 0),
        start_ns=none_if(int(values["start_ns"]), lambda v: v < 0),
        stop_ns=none_if(int(values["stop_ns"]), lambda v: v < 0),
        topics=tuple(values["topics"] or ()), publish_clock=bool(values["publish_clock"]),
        clock_topic=values["clock_topic"], pace_topic=values["pace_topic"],
        ack_topic=values["ack_topic"] or None, max_in_flight=int(values["max_in_flight"]),
        ack_timeout_s=none_if(float(values["ack_timeout_s"]), lambda v: v <= 0),
        wait_for_subscribers=bool(values["wait_for_subscribers"]), wait_timeout_s=float(values["wait_timeout_s"]),
        qos_depth=int(values["qos_depth"]), max_batch=int(values["max_batch"]),
        summary_path=values["summary_path"] or None, every=int(values["every"]),
        frame_topics=tuple(values["frame_topics"] or ReplayConfig.__dataclass_fields__["frame_topics"].default),
        min_subscribers=parse_min_subscribers(values["min_subscribers"] or ()),
        drop_when_busy=bool(values["drop_when_busy"]), loops=int(values["loops"]),
        release_topic=values["release_topic"] or None)


def parse_min_subscribers(entries: Sequence[str]) -> tuple[tuple[str, int], ...]:
    """('TOPIC=N', ...) -> ((TOPIC, N), ...); ReplayError naming a malformed entry."""
    out = []
    for e in entries:
        topic, sep, n = str(e).rpartition("=")
        if not sep or not topic or not n.isdigit():
            raise ReplayError(f"min_subscribers entry {e!r} is not TOPIC=N, e.g. /cam0/image_rect=2")
        out.append((topic, int(n)))
    return tuple(out)


class ReplayNode(Node):
    """Publishes a bag's messages as recorded (raw CDR), paced by wall time or by acknowledgements.

    `done` is a Future completed with the ReplayReport when playback ends; spin until it is done.
    `config` supplies parameter defaults; ROS parameters (e.g. `parameter_overrides`) win.
    """

    def __init__(self, *, config: ReplayConfig | None = None, node_name: str = "cyberloc_replay",
                 **node_kwargs: Any) -> None:
        super().__init__(node_name, **node_kwargs)
        self._stream: Any = None
        try:
            self._setup(config)
        except BaseException:
            self._close_stream()
            super().destroy_node()
            raise

    def _setup(self, base: ReplayConfig | None) -> None:
        values: dict[str, Any] = {}
        for name, (sentinel, description) in _PARAMS.items():
            default = _to_param(name, getattr(base, name)) if base is not None else sentinel
            desc = ParameterDescriptor(description=description, dynamic_typing=name in _FLOAT_PARAMS)
            if name in ("topics", "frame_topics", "min_subscribers") and not default:
                default = Parameter.Type.STRING_ARRAY
            values[name] = self.declare_parameter(name, default, desc).value
        if not values["bag"]:
            raise ReplayError("parameter 'bag' is empty; give the bag directory (--bag or -p bag:=PATH)")
        if self.get_parameter("use_sim_time").value:
            raise ReplayError("cyberloc_replay publishes the clock and cannot run with use_sim_time=true; "
                              "set use_sim_time only on the nodes that consume the bag")
        for name in _FLOAT_PARAMS:
            if isinstance(values[name], bool) or not isinstance(values[name], (int, float)):
                raise ReplayError(f"parameter {name!r}={values[name]!r} must be a number")
        self.config = _from_params(values)
        self.summary = bag_summary(self.config.bag)
        self.plan = plan_replay(self.config, self.summary)
        cfg = self.config
        data_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=cfg.qos_depth,
                              reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
        self._publishers_by_topic = {topic: self.create_publisher(message_class(msgtype), topic, data_qos)
                                     for topic, msgtype in self.plan.topics}
        self._clock_pub = None
        if cfg.publish_clock:
            self._clock_pub = self.create_publisher(
                ClockMsg, cfg.clock_topic, QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
        self._matched_ns: int | None = None  # when every waited-for topic was first seen matched
        self._ack_sub = None
        if cfg.ack_topic is not None:
            self._ack_sub = self.create_subscription(Header, cfg.ack_topic, self._on_ack,
                                                     QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
        if cfg.release_topic is not None:
            self.create_subscription(Header, cfg.release_topic, self._on_release,
                                     QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
        self._stream = LoopedMessages(
            lambda: iter_raw_messages(cfg.bag, topics=self.plan.topic_names, start_ns=self.plan.start_ns,
                                      stop_ns=self.plan.stop_ns), self.plan)
        self._scheduler = ReplayScheduler.from_plan(self.plan, self._stream)
        self.tally = PublishTally()
        self.done: Future = Future()
        self._unmatched: tuple[str, ...] = ()
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._created_ns = self._now()
        self._started_ns: int | None = None
        self._timer = self.create_timer(0.0, self._on_timer, clock=self._steady)
        window = f"[{self.plan.start_ns}, {self.plan.stop_ns if self.plan.stop_ns is not None else 'end'})"
        self.get_logger().info(
            f"replaying {cfg.bag} ({len(self.plan.topics)} topics, window {window} ns) at rate {cfg.rate:g}"
            + (f", acks on {cfg.ack_topic} (max {cfg.max_in_flight} in flight)" if cfg.ack_topic else "")
            + (f", {cfg.loops} loops shifted by {self.plan.loop_shift_ns / 1e9:.3f} s each" if cfg.loops > 1 else ""))

    def _now(self) -> int:
        return self._steady.now().nanoseconds

    def _pending_topics(self) -> list[str]:
        """Played topics without a subscriber, and the ack topic without a publisher."""
        need = dict(self.config.min_subscribers)
        pending = [t for t, p in self._publishers_by_topic.items() if p.get_subscription_count() < need.get(t, 1)]
        # The ack subscription's own matched publishers, not the graph's view: an ack published before the
        # match is lost, and its frame holds an in-flight slot until the ack timeout.
        if self._ack_sub is not None and self._ack_sub.get_publisher_count() == 0:
            pending.append(self.config.ack_topic)
        return pending

    def _on_timer(self) -> None:
        now = self._now()
        if not self._scheduler.started:
            if self.config.wait_for_subscribers:
                pending = self._pending_topics()
                if pending and now - self._created_ns < self.config.wait_timeout_s * _NS:
                    self._matched_ns = None
                    self._arm(_WAIT_POLL_NS)
                    return
                # Each side of a DDS match completes on its own: give the other side a moment too.
                if not pending and self._matched_ns is None:
                    self._matched_ns = now
                if not pending and now - self._matched_ns < _MATCH_SETTLE_NS:
                    self._arm(_WAIT_POLL_NS)
                    return
                if pending:
                    self._unmatched = tuple(pending)
                    self.get_logger().warning(f"starting after {self.config.wait_timeout_s:g} s without a "
                                              f"subscriber (or ack publisher) on {pending}")
            self._scheduler.start(now)
            self._started_ns = now
        self._pump(now)

    def _on_ack(self, msg: Header) -> None:
        self._scheduler.acknowledge(msg.stamp.sec * _NS + msg.stamp.nanosec)
        if self._scheduler.started and not self.done.done():
            self._pump(self._now())

    def _on_release(self, msg: Header) -> None:
        released = self._scheduler.release(msg.stamp.sec * _NS + msg.stamp.nanosec)
        if released:
            self.get_logger().info(f"{released} unacknowledged frames released on {self.config.release_topic} "
                                   "(lost in the graph)")
        if self._scheduler.started and not self.done.done():
            self._pump(self._now())

    def _pump(self, now: int) -> None:
        """Publish what is due, then sleep until the scheduler's next event."""
        if self.done.done():
            return
        try:
            batch = self._scheduler.due(now, max_count=self.config.max_batch)
        except (BagError, ReplayError) as err:
            self.get_logger().error(str(err))
            self._finish(error=str(err))
            return
        for d in batch:
            if d.clock_ns is not None and self._clock_pub is not None:
                clock = ClockMsg()
                clock.clock.sec, clock.clock.nanosec = divmod(d.clock_ns, _NS)
                self._clock_pub.publish(clock)
                self.tally.record_clock()
            self._publishers_by_topic[d.message.topic].publish(d.message.data)
            self.tally.record(d.message.topic)
        if self._scheduler.finished:
            self._finish()
            return
        if len(batch) == self.config.max_batch:
            self._arm(0)
            return
        nxt = self._scheduler.next_event_ns()
        if nxt is None:
            self._timer.cancel()  # nothing to do until an acknowledgement arrives
        else:
            self._arm(max(0, nxt - self._now()))

    def _arm(self, delay_ns: int) -> None:
        self._timer.timer_period_ns = delay_ns
        self._timer.reset()

    def report(self, error: str | None = None) -> ReplayReport:
        """The playback outcome so far."""
        s = self._scheduler
        wall = 0.0 if self._started_ns is None else (self._now() - self._started_ns) / 1e9
        return ReplayReport(bag=str(self.config.bag), rate=self.config.rate, start_ns=self.plan.start_ns,
                            stop_ns=self.plan.stop_ns, published=dict(self.tally.counts),
                            clock_published=self.tally.clock, last_clock_ns=s.last_clock_ns,
                            frames=s.frames_dispatched, ack_timeouts=s.ack_timeouts, stale_acks=s.stale_acks,
                            wall_time_s=wall, unmatched_topics=self._unmatched, error=error,
                            frames_dropped=s.frames_dropped, loops=self.plan.loops,
                            loop_shift_ns=self.plan.loop_shift_ns, frames_released=s.frames_released)

    def stop(self, error: str | None = None) -> ReplayReport:
        """End playback now (e.g. on Ctrl-C): log and write the report, complete `done`."""
        self._finish(error=error)
        return self.done.result()

    def _finish(self, error: str | None = None) -> None:
        if self.done.done():
            return
        self._timer.cancel()
        self._close_stream()
        report = self.report(error)
        counts = ", ".join(f"{t}: {n}" for t, n in sorted(report.published.items())) or "nothing"
        self.get_logger().info(
            f"replay {'stopped' if error else 'done'}: {report.total} messages in {report.wall_time_s:.2f} s "
            f"({counts}; clock {report.clock_published}; ack timeouts {report.ack_timeouts})")
        if report.ack_timeouts:
            self.get_logger().warning(
                f"{report.ack_timeouts} frames were released by the {self.config.ack_timeout_s:g} s ack timeout, "
                f"not by an acknowledgement on {self.config.ack_topic}")
        if self.config.summary_path is not None:
            try:
                write_report(report, self.config.summary_path)
            except ReplayError as err:
                self.get_logger().error(str(err))
        self.done.set_result(report)

    def wait_for_all_acked(self, timeout_s: float = 5.0) -> bool:
        """Block until RELIABLE subscribers acknowledged everything published (call before exiting)."""
        from rclpy.duration import Duration

        deadline = self._now() + int(timeout_s * _NS)
        pubs = [*self._publishers_by_topic.values(), *([self._clock_pub] if self._clock_pub else [])]
        ok = True
        for pub in pubs:
            ok = pub.wait_for_all_acked(Duration(nanoseconds=max(0, deadline - self._now()))) and ok
        return ok

    def _close_stream(self) -> None:
        stream, self._stream = self._stream, None
        if stream is not None:
            stream.close()

    def destroy_node(self) -> None:
        """Release the bag, then the node."""
        self._close_stream()
        super().destroy_node()


def build_arg_parser() -> argparse.ArgumentParser:
    """The command line of `cyberloc_replay` (ROS arguments after --ros-args pass through)."""
    p = argparse.ArgumentParser(prog="cyberloc_replay", description="Play a rosbag2 bag into the ROS graph.")
    p.add_argument("--bag", required=True, type=Path, help="bag directory (metadata.yaml + .mcap)")
    p.add_argument("--rate", type=float, default=1.0, help="1.0 recorded speed (default), 0 as fast as acks allow")
    p.add_argument("--start", type=float, default=0.0, metavar="S", help="start S seconds after the first message")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="play S seconds (default: to the end)")
    p.add_argument("--start-ns", type=int, default=None, help="absolute log time (ns) to start at")
    p.add_argument("--stop-ns", type=int, default=None, help="absolute log time (ns) to stop before")
    p.add_argument("--topics", nargs="+", default=(), metavar="TOPIC", help="play only these topics")
    p.add_argument("--no-clock", action="store_true", help="do not publish /clock")
    p.add_argument("--clock-topic", default=CLOCK)
    p.add_argument("--pace-topic", default=DEFAULT_PACE_TOPIC, help="topic whose messages are frames")
    p.add_argument("--ack-topic", default=None, help="std_msgs/Header acks of processed frames (enables back-pressure)")
    p.add_argument("--max-in-flight", type=int, default=2, help="most unacknowledged frames (default 2)")
    p.add_argument("--ack-timeout", type=float, default=10.0, metavar="S",
                   help="release an unacked frame after S s (0: never)")
    p.add_argument("--wait-for-subscribers", action="store_true", help="wait for a subscriber on every topic")
    p.add_argument("--wait-timeout", type=float, default=10.0, metavar="S")
    p.add_argument("--qos-depth", type=int, default=50)
    p.add_argument("--summary", type=Path, default=None, help="write per-topic counts as JSON here")
    p.add_argument("--every", type=int, default=1, metavar="N",
                   help="replay every N-th frame of the image/camera_info topics only (others unchanged)")
    p.add_argument("--min-subscribers", nargs="+", default=(), metavar="TOPIC=N",
                   help="with --wait-for-subscribers, wait for N subscribers on TOPIC (default 1 per topic)")
    p.add_argument("--drop-when-busy", action="store_true",
                   help="real time (rate > 0 with --ack-topic): drop frames due while --max-in-flight are unacked")
    p.add_argument("--loops", type=int, default=1, metavar="N",
                   help="play the bag (or window) N times as one drive: each loop's log times and header stamps "
                        "shifted by the window's span plus one frame period (default 1)")
    p.add_argument("--release-topic", default=None, metavar="TOPIC",
                   help="std_msgs/Header releases of unacknowledged frames the graph lost, e.g. in a crashed node "
                        "(with --ack-topic; its stamp frees every in-flight frame up to it)")
    return p


def config_from_args(ns: argparse.Namespace) -> ReplayConfig:
    """ReplayConfig from parsed command-line arguments; ReplayError when invalid."""
    return ReplayConfig(bag=ns.bag, rate=ns.rate, start_offset_s=ns.start, duration_s=ns.duration,
                        start_ns=ns.start_ns, stop_ns=ns.stop_ns, topics=tuple(ns.topics),
                        publish_clock=not ns.no_clock, clock_topic=ns.clock_topic, pace_topic=ns.pace_topic,
                        ack_topic=ns.ack_topic, max_in_flight=ns.max_in_flight,
                        ack_timeout_s=ns.ack_timeout if ns.ack_timeout > 0 else None,
                        wait_for_subscribers=ns.wait_for_subscribers, wait_timeout_s=ns.wait_timeout,
                        qos_depth=ns.qos_depth, summary_path=ns.summary, every=ns.every,
                        min_subscribers=parse_min_subscribers(ns.min_subscribers),
                        drop_when_busy=ns.drop_when_busy, loops=ns.loops, release_topic=ns.release_topic)


def main(args: Sequence[str] | None = None) -> int:
    """Entry point: args like sys.argv (program name first); exits when playback is done."""
    ensure_host_local_dds()
    from rclpy.utilities import remove_ros_args

    argv = list(sys.argv if args is None else args)
    parser = build_arg_parser()
    ns = parser.parse_args(remove_ros_args(args=argv)[1:])
    try:
        config = config_from_args(ns)
    except ReplayError as err:
        print(f"cyberloc_replay: error: {err}", file=sys.stderr)
        return 2
    from cyberloc_ros.orchestrator import watch_parent

    rclpy.init(args=argv)
    watch_parent()  # a graph process killed outright takes its replay with it
    node: ReplayNode | None = None
    try:
        node = ReplayNode(config=config)
        rclpy.spin_until_future_complete(node, node.done)
        if not node.wait_for_all_acked():
            node.get_logger().warning("exiting before every subscriber acknowledged the last messages")
        return 0 if node.done.done() and node.done.result().error is None else 1
    except (BagError, ReplayError) as err:
        print(f"cyberloc_replay: error: {err}", file=sys.stderr)
        return 2
    except (KeyboardInterrupt, ExternalShutdownException):
        if node is not None:
            node.stop(error="interrupted")
        return 130
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
