"""ReplayNode without launch: a private context, subscriber nodes and the replay node in one executor."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Callable

import pytest

from bagtools import FRAME_PERIOD_NS, START_NS, write_test_bag

pytestmark = pytest.mark.ros

rclpy = pytest.importorskip("rclpy")

from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402

from cyberloc_ros.bagio import BagError  # noqa: E402
from cyberloc_ros.nodes.replay import ReplayNode, main, message_class  # noqa: E402
from cyberloc_ros.replay import ReplayConfig, ReplayError  # noqa: E402

ACK_TOPIC = "/test/frame_ack"
TIMEOUT_S = 10.0


def replay_node(ctx: Any, bag: Path, **params: Any) -> ReplayNode:
    """A ReplayNode on `ctx` configured through parameter_overrides."""
    overrides = [Parameter("bag", value=str(bag)), *(Parameter(k, value=v) for k, v in params.items())]
    return ReplayNode(context=ctx, parameter_overrides=overrides)


def finish(executor: Any, spin: Callable[..., bool], node: ReplayNode) -> Any:
    """Spin until playback is done; the ReplayReport."""
    assert spin(executor, node.done.done, TIMEOUT_S), "playback did not finish"
    return node.done.result()


class RawRecorder:
    """A use_sim_time node that records every topic's raw bytes and its own clock at each message."""

    def __init__(self, ctx: Any, topics: dict[str, str]) -> None:
        self.node = Node("recorder", context=ctx, parameter_overrides=[Parameter("use_sim_time", value=True)])
        self.raw: dict[str, list[bytes]] = {t: [] for t in topics}
        self.clock_seen: list[int] = []
        qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        for topic, msgtype in topics.items():
            self.node.create_subscription(message_class(msgtype), topic, self._make_cb(topic), qos, raw=True)

    def _make_cb(self, topic: str) -> Callable[[bytes], None]:
        def cb(raw: bytes) -> None:
            self.raw[topic].append(raw)
            self.clock_seen.append(self.node.get_clock().now().nanoseconds)
        return cb

    def counts(self) -> dict[str, int]:
        return {t: len(v) for t, v in self.raw.items()}


def test_replay_delivers_every_message_in_order_byte_identical_and_drives_sim_time(
        ros_context: Any, executor: Any, spin: Callable[..., bool], tmp_path: Path) -> None:
    bag = write_test_bag(tmp_path / "bag", frames=8, stereo=True)
    recorder = RawRecorder(ros_context, {m.topic: m.msgtype for m in bag.messages})
    summary_path = tmp_path / "replay_summary.json"
    replay = replay_node(ros_context, bag.path, rate=1.0, wait_for_subscribers=True,
                         summary_path=str(summary_path))
    executor.add_node(recorder.node)
    executor.add_node(replay)

    report = finish(executor, spin, replay)
    last_ns = bag.messages[-1].log_time_ns
    assert spin(executor, lambda: recorder.counts() == bag.counts()
                and recorder.node.get_clock().now().nanoseconds == last_ns, TIMEOUT_S), recorder.counts()

    for topic in bag.counts():  # per-topic order and bytes exactly as stored in the bag
        assert recorder.raw[topic] == [m.data for m in bag.on(topic)], topic
    assert report.published == bag.counts()
    assert report.error is None and report.unmatched_topics == ()
    assert report.clock_published == len({m.log_time_ns for m in bag.messages})
    assert report.last_clock_ns == last_ns
    assert report.frames == 8
    # Paced at recorded speed: the last message cannot go out before the bag's duration has passed.
    assert report.wall_time_s >= 7 * FRAME_PERIOD_NS / 1e9
    # The subscriber's clock only ever held bag times from /clock (0 before the first), never going back.
    seen = recorder.clock_seen
    assert seen == sorted(seen)
    assert all(t == 0 or START_NS <= t <= last_ns for t in seen)
    assert seen[-1] >= START_NS
    doc = json.loads(summary_path.read_text())
    assert doc["published"] == bag.counts() and doc["last_clock_ns"] == last_ns


def test_two_loops_publish_every_frame_twice_with_stamps_and_clock_always_increasing(
        ros_context: Any, executor: Any, spin: Callable[..., bool], tmp_path: Path) -> None:
    from cyberloc_ros.bagio import cdr_header_stamp_ns

    bag = write_test_bag(tmp_path / "bag", frames=4, stereo=True)
    topics = {m.topic: m.msgtype for m in bag.messages if m.topic != "/ground_truth/pose"}
    recorder = RawRecorder(ros_context, topics)
    summary_path = tmp_path / "replay_summary.json"
    replay = replay_node(ros_context, bag.path, rate=1.0, loops=2, topics=sorted(topics), wait_for_subscribers=True,
                         summary_path=str(summary_path))
    executor.add_node(recorder.node)
    executor.add_node(replay)

    report = finish(executor, spin, replay)
    once = {t: n for t, n in bag.counts().items() if t in topics}
    twice = {t: 2 * n for t, n in once.items()}
    assert spin(executor, lambda: recorder.counts() == twice, TIMEOUT_S), recorder.counts()

    shift = 4 * FRAME_PERIOD_NS  # span of 3 periods plus one
    assert report.published == twice and report.frames == 8 and report.frames_dropped == 0
    assert (report.loops, report.loop_shift_ns) == (2, shift)
    for topic in topics:
        stamps = [cdr_header_stamp_ns(raw) for raw in recorder.raw[topic]]
        recorded = [cdr_header_stamp_ns(m.data) for m in bag.on(topic)]
        assert stamps == recorded + [s + shift for s in recorded], topic
        assert recorder.raw[topic][:once[topic]] == [m.data for m in bag.on(topic)]  # loop 1 byte-identical
    seen = recorder.clock_seen
    assert seen == sorted(seen)
    assert report.last_clock_ns == bag.messages[-1].log_time_ns + shift
    doc = json.loads(summary_path.read_text())
    assert (doc["loops"], doc["loop_shift_ns"], doc["frames"]) == (2, shift, 8)


class SlowAcker:
    """A consumer that keeps at most `depth` undelivered frames and acknowledges one per tick."""

    def __init__(self, ctx: Any, *, ack: bool, depth: int = 2, period_s: float = 0.01) -> None:
        from nav_msgs.msg import Odometry
        from sensor_msgs.msg import Image
        from std_msgs.msg import Header

        self.node = Node("slow_acker", context=ctx)
        self.received: list[int] = []
        self.pending: list[Header] = []
        self.max_pending = 0
        shallow = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.RELIABLE)
        self.node.create_subscription(Image, "/cam0/image_rect", self._on_image, shallow)
        self.odometry = 0
        self.node.create_subscription(Odometry, "/slam/odometry", self._on_odometry, QoSProfile(depth=100))
        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self.ack_pub = self.node.create_publisher(Header, ACK_TOPIC, reliable)
        if ack:
            self.node.create_timer(period_s, self._ack_one)

    def _on_image(self, msg: Any) -> None:
        self.received.append(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)
        self.pending.append(msg.header)
        self.max_pending = max(self.max_pending, len(self.pending))

    def _on_odometry(self, msg: Any) -> None:
        self.odometry += 1

    def _ack_one(self) -> None:
        if self.pending:
            self.ack_pub.publish(self.pending.pop(0))


def test_rate_zero_with_acks_lets_a_slow_shallow_subscriber_receive_every_frame(
        ros_context: Any, executor: Any, spin: Callable[..., bool], tmp_path: Path) -> None:
    bag = write_test_bag(tmp_path / "bag", frames=12)
    consumer = SlowAcker(ros_context, ack=True, depth=2)
    replay = replay_node(ros_context, bag.path, rate=0.0, ack_topic=ACK_TOPIC, max_in_flight=2,
                         wait_for_subscribers=True, topics=["/cam0/image_rect", "/slam/odometry"])
    executor.add_node(consumer.node)
    executor.add_node(replay)

    report = finish(executor, spin, replay)
    stamps = [m.log_time_ns for m in bag.on("/cam0/image_rect")]
    assert consumer.received == stamps  # all 12 frames, in order
    assert consumer.max_pending <= 2
    assert spin(executor, lambda: consumer.odometry == 12, TIMEOUT_S)
    assert report.frames == 12 and report.ack_timeouts == 0
    assert report.published == {"/cam0/image_rect": 12, "/slam/odometry": 12}


def test_rate_zero_without_acks_overruns_the_same_shallow_subscriber(
        ros_context: Any, executor: Any, spin: Callable[..., bool], tmp_path: Path) -> None:
    # The control for the test above: the same consumer loses frames when nothing holds playback back.
    bag = write_test_bag(tmp_path / "bag", frames=12)
    consumer = SlowAcker(ros_context, ack=False, depth=2)
    replay = replay_node(ros_context, bag.path, rate=0.0, wait_for_subscribers=True, topics=["/cam0/image_rect"])
    executor.add_node(consumer.node)
    executor.add_node(replay)

    report = finish(executor, spin, replay)
    spin(executor, lambda: len(consumer.received) == 12, 0.5)
    assert report.published == {"/cam0/image_rect": 12}
    assert len(consumer.received) < 12


def test_waiting_for_absent_subscribers_times_out_and_plays_the_window_anyway(
        ros_context: Any, executor: Any, spin: Callable[..., bool], tmp_path: Path) -> None:
    bag = write_test_bag(tmp_path / "bag", frames=6)
    replay = replay_node(ros_context, bag.path, rate=0.0, wait_for_subscribers=True, wait_timeout_s=0.2,
                         start_offset_s=0.05, duration_s=0.1, topics=["/cam0/image_rect", "/ground_truth/pose"])
    executor.add_node(replay)
    report = finish(executor, spin, replay)
    assert set(report.unmatched_topics) == {"/cam0/image_rect", "/ground_truth/pose"}
    assert report.published == {"/cam0/image_rect": 2, "/ground_truth/pose": 1}  # frames 1 and 2
    assert report.start_ns == START_NS + FRAME_PERIOD_NS
    assert report.stop_ns == START_NS + 3 * FRAME_PERIOD_NS


def test_config_argument_gives_defaults_and_parameter_overrides_win(ros_context: Any, tmp_path: Path) -> None:
    bag = write_test_bag(tmp_path / "bag", frames=2)
    cfg = ReplayConfig(bag=bag.path, rate=0.5, topics=("/slam/odometry",), ack_timeout_s=None)
    node = ReplayNode(config=cfg, context=ros_context, parameter_overrides=[Parameter("rate", value=0.0)])
    try:
        assert node.config.rate == 0.0
        assert node.config.topics == ("/slam/odometry",)
        assert node.config.ack_timeout_s is None
        assert node.get_parameter("topics").value == ["/slam/odometry"]
        assert node.get_parameter("ack_timeout_s").value == 0.0  # the "wait forever" sentinel
    finally:
        node.destroy_node()


@pytest.mark.parametrize(("params", "error", "message"), [
    ({"bag": ""}, ReplayError, "parameter 'bag' is empty"),
    ({"use_sim_time": True}, ReplayError, "cannot run with use_sim_time"),
    ({"rate": -2.0}, ReplayError, "rate=-2.0"),
    ({"topics": ["/nope"]}, ReplayError, r"no topics \['/nope'\]"),
    ({"rate": "fast"}, ReplayError, "parameter 'rate'='fast' must be a number"),
])
def test_bad_parameters_fail_at_construction_with_a_clear_error(
        ros_context: Any, tmp_path: Path, params: dict, error: type, message: str) -> None:
    bag = write_test_bag(tmp_path / "bag", frames=1)
    overrides = {"bag": str(bag.path), **params}
    with pytest.raises(error, match=message):
        ReplayNode(context=ros_context, parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()])


def test_integer_values_are_accepted_for_float_parameters(ros_context: Any, tmp_path: Path) -> None:
    bag = write_test_bag(tmp_path / "bag", frames=1)
    node = replay_node(ros_context, bag.path, rate=0, duration_s=1, ack_timeout_s=3)  # as `-p rate:=0` gives
    try:
        assert (node.config.rate, node.config.duration_s, node.config.ack_timeout_s) == (0.0, 1.0, 3.0)
    finally:
        node.destroy_node()


def test_a_missing_bag_fails_at_construction_with_a_bag_error(ros_context: Any, tmp_path: Path) -> None:
    with pytest.raises(BagError, match="does not exist"):
        replay_node(ros_context, tmp_path / "missing")


def test_message_class_resolves_ros_type_names() -> None:
    from sensor_msgs.msg import Image

    assert message_class("sensor_msgs/msg/Image") is Image
    with pytest.raises(ReplayError, match="not installed"):
        message_class("no_such_msgs/msg/Thing")
    with pytest.raises(ReplayError, match="package/msg/Name"):
        message_class("sensor_msgs/Image")


def test_main_plays_the_bag_writes_the_summary_and_exits_zero(tmp_path: Path) -> None:
    bag = write_test_bag(tmp_path / "bag", frames=3)
    summary = tmp_path / "summary.json"
    assert main(["cyberloc_replay", "--bag", str(bag.path), "--rate", "0", "--summary", str(summary),
                 "--ros-args", "-p", "max_batch:=2"]) == 0
    doc = json.loads(summary.read_text())
    assert doc["published"] == bag.counts() and doc["rate"] == 0.0 and doc["error"] is None


def test_main_exits_two_on_a_bad_bag_or_config(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["cyberloc_replay", "--bag", str(tmp_path / "missing")]) == 2
    assert "cyberloc_replay: error: bag" in capsys.readouterr().err
    assert main(["cyberloc_replay", "--bag", str(tmp_path), "--rate", "-1"]) == 2
    assert "rate=-1.0" in capsys.readouterr().err


def test_main_with_loops_counts_every_loop_in_the_summary(tmp_path: Path) -> None:
    bag = write_test_bag(tmp_path / "bag", frames=3)
    summary = tmp_path / "summary.json"
    assert main(["cyberloc_replay", "--bag", str(bag.path), "--rate", "0", "--loops", "3",
                 "--summary", str(summary)]) == 0
    doc = json.loads(summary.read_text())
    assert doc["published"] == {t: 3 * n for t, n in bag.counts().items()}
    assert (doc["frames"], doc["loops"], doc["loop_shift_ns"]) == (9, 3, 3 * FRAME_PERIOD_NS)
    assert doc["last_clock_ns"] == bag.messages[-1].log_time_ns + 2 * 3 * FRAME_PERIOD_NS
