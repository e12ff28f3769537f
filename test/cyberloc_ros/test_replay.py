"""Replay core without ROS: config validation, plans against a bag, and the pure scheduler."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from bagtools import FRAME_PERIOD_NS, START_NS, write_test_bag
from cyberloc_ros.bagio import BagMessage, bag_summary, iter_raw_messages
from cyberloc_ros.replay import (
    PublishTally,
    ReplayConfig,
    ReplayError,
    ReplayReport,
    ReplayScheduler,
    plan_replay,
    write_report,
)

MS = 1_000_000
PACE = "/cam0/image_rect"


def frames_with_odometry(n: int, period_ns: int = 100 * MS, t0: int = 1_000 * MS) -> list[BagMessage]:
    """n frames on the pace topic, each followed by an odometry message at the same stamp."""
    out = []
    for k in range(n):
        t = t0 + k * period_ns
        out.append(BagMessage(PACE, "sensor_msgs/msg/Image", t, b"img%d" % k))
        out.append(BagMessage("/slam/odometry", "nav_msgs/msg/Odometry", t, b"odo%d" % k))
    return out


# ---------------------------------------------------------------- config


def test_config_defaults_play_everything_at_recorded_speed_with_clock() -> None:
    c = ReplayConfig(bag="some/bag")
    assert c.bag == Path("some/bag")
    assert (c.rate, c.topics, c.publish_clock, c.clock_topic, c.pace_topic) == (1.0, (), True, "/clock", PACE)
    assert (c.ack_topic, c.max_in_flight, c.acks_enabled) == (None, 2, False)


def test_config_is_frozen_and_keyword_only() -> None:
    c = ReplayConfig(bag="b")
    with pytest.raises(AttributeError):
        c.rate = 2.0  # type: ignore[misc]
    with pytest.raises(TypeError):
        ReplayConfig("b")  # type: ignore[misc]


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"rate": -1.0}, "rate=-1.0 must be a finite number >= 0"),
    ({"rate": float("nan")}, "rate=nan"),
    ({"start_offset_s": -0.5}, "start_offset_s=-0.5"),
    ({"duration_s": 0.0}, "duration_s=0.0 must be finite and > 0"),
    ({"start_ns": -3}, "start_ns=-3"),
    ({"start_ns": 5, "start_offset_s": 1.0}, "either as start_offset_s or as start_ns"),
    ({"stop_ns": 5, "duration_s": 1.0}, "either as duration_s or as stop_ns"),
    ({"start_ns": 10, "stop_ns": 10}, "stop_ns=10 must be after start_ns=10"),
    ({"topics": "/cam0/image_rect"}, "must be a sequence of topic names"),
    ({"topics": ("cam0/image_rect",)}, "must be an absolute name"),
    ({"topics": ("/a", "/a")}, "lists a topic twice"),
    ({"clock_topic": ""}, "clock_topic '' is not a valid topic name"),
    ({"ack_topic": "has space"}, "ack_topic 'has space'"),
    ({"max_in_flight": 0}, "max_in_flight=0 must be an integer >= 1"),
    ({"ack_timeout_s": 0.0}, "ack_timeout_s=0.0"),
    ({"qos_depth": 0}, "qos_depth=0"),
    ({"max_batch": 0}, "max_batch=0"),
])
def test_invalid_config_is_rejected_with_the_field_and_value(kwargs: dict, message: str) -> None:
    with pytest.raises(ReplayError, match=message.replace("(", r"\(").replace("[", r"\[")):
        ReplayConfig(bag="b", **kwargs)


# ---------------------------------------------------------------- plan against a bag


@pytest.fixture
def bag(tmp_path: Path):
    return write_test_bag(tmp_path / "bag", frames=6)


def test_plan_resolves_offset_and_duration_to_a_half_open_window(bag) -> None:
    cfg = ReplayConfig(bag=bag.path, start_offset_s=0.05, duration_s=0.1)
    plan = plan_replay(cfg, bag_summary(bag.path))
    assert (plan.start_ns, plan.stop_ns) == (START_NS + FRAME_PERIOD_NS, START_NS + 3 * FRAME_PERIOD_NS)
    got = list(iter_raw_messages(bag.path, topics=plan.topic_names, start_ns=plan.start_ns, stop_ns=plan.stop_ns))
    assert {m.log_time_ns for m in got} == {START_NS + FRAME_PERIOD_NS, START_NS + 2 * FRAME_PERIOD_NS}


def test_plan_takes_absolute_start_and_stop_and_all_topics_sorted(bag) -> None:
    cfg = ReplayConfig(bag=bag.path, start_ns=START_NS + 1, stop_ns=START_NS + 2 * FRAME_PERIOD_NS)
    plan = plan_replay(cfg, bag_summary(bag.path))
    assert (plan.start_ns, plan.stop_ns) == (START_NS + 1, START_NS + 2 * FRAME_PERIOD_NS)
    assert plan.topic_names == tuple(sorted(bag.counts()))
    assert dict(plan.topics)[PACE] == "sensor_msgs/msg/Image"
    assert plan.pace_topic == PACE and plan.frame_stamp_from_header


def test_plan_without_the_pace_topic_has_no_frames_unless_acks_need_them(bag) -> None:
    summary = bag_summary(bag.path)
    plan = plan_replay(ReplayConfig(bag=bag.path, topics=("/slam/odometry",)), summary)
    assert plan.pace_topic is None
    with pytest.raises(ReplayError, match=r"pace topic /cam0/image_rect is not replayed.*set pace_topic"):
        plan_replay(ReplayConfig(bag=bag.path, topics=("/slam/odometry",), ack_topic="/ack"), summary)


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"start_offset_s": 10.0}, "starts at .* after bag .* ends; the bag spans"),
    ({"stop_ns": START_NS}, "ends at .* before bag .* starts"),
    ({"topics": ("/imu",)}, r"has no topics \['/imu'\]"),
    ({"clock_topic": "/slam/odometry"}, "records /slam/odometry itself"),
])
def test_plan_rejects_configs_that_do_not_fit_the_bag(bag, kwargs: dict, message: str) -> None:
    with pytest.raises(ReplayError, match=message):
        plan_replay(ReplayConfig(bag=bag.path, **kwargs), bag_summary(bag.path))


def test_frame_stamp_of_a_stamped_pace_topic_is_its_header_stamp(bag) -> None:
    plan = plan_replay(ReplayConfig(bag=bag.path), bag_summary(bag.path))
    shifted = bag.on(PACE)[2]._replace(log_time_ns=0)  # header stamp, not log time, is what acks carry
    assert plan.frame_stamp_ns(shifted) == START_NS + 2 * FRAME_PERIOD_NS


# ---------------------------------------------------------------- scheduler: timing


def test_rate_one_releases_each_message_at_its_recorded_offset() -> None:
    msgs = frames_with_odometry(3)
    s = ReplayScheduler(msgs, rate=1.0, pace_topic=PACE)
    t0 = 5_000 * MS
    s.start(t0)
    assert [d.message for d in s.due(t0)] == msgs[:2]
    assert s.next_event_ns() == t0 + 100 * MS
    assert s.due(t0 + 100 * MS - 1) == []
    assert [d.message for d in s.due(t0 + 100 * MS)] == msgs[2:4]
    assert [d.message for d in s.due(t0 + 10_000 * MS)] == msgs[4:]
    assert s.finished and s.next_event_ns() is None


def test_rate_two_halves_the_gaps_and_late_ticks_catch_up_in_order() -> None:
    msgs = frames_with_odometry(4)
    s = ReplayScheduler(msgs, rate=2.0, pace_topic=PACE)
    s.start(0)
    s.due(0)
    assert s.next_event_ns() == 50 * MS
    late = s.due(120 * MS)  # a late tick gets everything due by then, nothing more
    assert [d.message for d in late] == msgs[2:6]
    assert s.next_event_ns() == 150 * MS


def test_rate_zero_makes_everything_due_at_once_in_batches() -> None:
    msgs = frames_with_odometry(5)
    s = ReplayScheduler(msgs, rate=0.0, pace_topic=PACE)
    s.start(0)
    batches = []
    while not s.finished:
        batch = s.due(0, max_count=3)
        assert 1 <= len(batch) <= 3
        batches.append(batch)
    assert [d.message for b in batches for d in b] == msgs
    assert s.frames_dispatched == 5 and s.messages_dispatched == 10


def test_due_before_start_is_an_error() -> None:
    s = ReplayScheduler([], rate=1.0)
    with pytest.raises(ReplayError, match="start"):
        s.due(0)
    s.start(0)
    assert s.finished and s.due(0) == []
    with pytest.raises(ReplayError, match="already started"):
        s.start(1)


def test_clock_is_published_before_each_new_log_time_only() -> None:
    msgs = frames_with_odometry(3)
    s = ReplayScheduler(msgs, rate=0.0, pace_topic=PACE)
    s.start(0)
    out = s.due(0)
    assert [d.clock_ns for d in out] == [1000 * MS, None, 1100 * MS, None, 1200 * MS, None]
    assert s.last_clock_ns == 1200 * MS
    assert [d.frame_stamp_ns for d in out] == [1000 * MS, None, 1100 * MS, None, 1200 * MS, None]
    quiet = ReplayScheduler(frames_with_odometry(2), rate=0.0, pace_topic=PACE, publish_clock=False)
    quiet.start(0)
    assert all(d.clock_ns is None for d in quiet.due(0))


# ---------------------------------------------------------------- scheduler: back-pressure


def test_rate_zero_with_acks_never_has_more_than_max_in_flight_frames(rng: np.random.Generator) -> None:
    msgs = frames_with_odometry(40)
    s = ReplayScheduler(msgs, rate=0.0, pace_topic=PACE, acks_enabled=True, max_in_flight=3)
    s.start(0)
    published: list[BagMessage] = []
    unacked: list[int] = []  # the consumer's view: frames received, not yet acknowledged
    now = 0
    while not s.finished:
        now += 1
        if rng.random() < 0.5:
            for d in s.due(now, max_count=int(rng.integers(1, 8))):
                published.append(d.message)
                if d.frame_stamp_ns is not None:
                    unacked.append(d.frame_stamp_ns)
        elif unacked:
            # A slow consumer: acknowledges the oldest frame, sometimes two at once (cumulative).
            k = min(len(unacked), int(rng.integers(1, 3)))
            s.acknowledge(unacked[k - 1])
            del unacked[:k]
        assert s.in_flight == len(unacked) <= 3
    assert published == msgs  # nothing lost, nothing reordered
    assert s.ack_timeouts == 0


def test_blocked_frame_holds_back_later_messages_but_not_earlier_ones() -> None:
    msgs = frames_with_odometry(3)
    s = ReplayScheduler(msgs, rate=0.0, pace_topic=PACE, acks_enabled=True, max_in_flight=1)
    s.start(0)
    assert [d.message for d in s.due(0)] == msgs[:2]  # frame 0 and its odometry
    assert s.blocked and s.in_flight == 1
    assert s.due(1) == [] and s.next_event_ns() is None  # no timeout: wait for the ack
    assert s.acknowledge(msgs[0].log_time_ns) == 1
    assert [d.message for d in s.due(2)] == msgs[2:4]


def test_an_acknowledgement_releases_every_frame_up_to_its_stamp() -> None:
    msgs = frames_with_odometry(4)
    s = ReplayScheduler(msgs, rate=0.0, pace_topic=PACE, acks_enabled=True, max_in_flight=3)
    s.start(0)
    s.due(0)
    assert s.in_flight == 3
    assert s.acknowledge(msgs[2].log_time_ns) == 2  # frames 0 and 1 (stamps <= frame 1's)
    assert s.in_flight == 1
    assert s.acknowledge(msgs[0].log_time_ns) == 0 and s.stale_acks == 1


def test_frames_lost_in_the_graph_are_released_at_once_and_counted_apart_from_acknowledgements() -> None:
    msgs = frames_with_odometry(4)
    s = ReplayScheduler(msgs, rate=0.0, pace_topic=PACE, acks_enabled=True, max_in_flight=2,
                        ack_timeout_ns=10_000 * MS)
    s.start(0)
    assert [d.frame_stamp_ns for d in s.due(0) if d.frame_stamp_ns is not None] == [1000 * MS, 1100 * MS]
    assert s.blocked and s.next_event_ns() == 10_000 * MS  # without a release: wait for the ack timeout
    assert s.release(1000 * MS) == 1  # a crashed node lost frame 0: freed long before the timeout
    assert [d.frame_stamp_ns for d in s.due(1) if d.frame_stamp_ns is not None] == [1200 * MS]
    assert s.release(900 * MS) == 0 and s.stale_acks == 0  # an empty release is not a stale ack
    assert s.acknowledge(1200 * MS) == 2
    assert (s.frames_released, s.ack_timeouts) == (1, 0)


def test_a_release_topic_needs_acknowledgements() -> None:
    with pytest.raises(ReplayError, match="release_topic /release .* needs an ack_topic"):
        ReplayConfig(bag=Path("b"), release_topic="/release")
    assert ReplayConfig(bag=Path("b"), ack_topic="/ack", release_topic="/release").release_topic == "/release"


def test_an_unacknowledged_frame_is_released_after_the_timeout_and_counted() -> None:
    msgs = frames_with_odometry(2)
    s = ReplayScheduler(msgs, rate=0.0, pace_topic=PACE, acks_enabled=True, max_in_flight=1,
                        ack_timeout_ns=500 * MS)
    s.start(0)
    s.due(0)
    assert s.next_event_ns() == 500 * MS
    assert s.due(499 * MS) == []
    assert [d.message for d in s.due(500 * MS)] == msgs[2:]
    assert s.ack_timeouts == 1
    assert not s.finished and s.next_event_ns() == 1000 * MS  # the last frame still awaits its ack
    s.due(1000 * MS)
    assert s.finished and s.ack_timeouts == 2


def test_waiting_for_an_ack_at_rate_one_shifts_the_timeline_instead_of_bursting() -> None:
    msgs = frames_with_odometry(3)  # frames at 0, 100, 200 ms
    s = ReplayScheduler(msgs, rate=1.0, pace_topic=PACE, acks_enabled=True, max_in_flight=1)
    s.start(0)
    s.due(0)
    assert s.due(100 * MS) == []  # frame 1 is due but blocked
    s.acknowledge(msgs[0].log_time_ns)
    assert [d.message for d in s.due(160 * MS)] == msgs[2:4]  # released 60 ms late
    s.acknowledge(msgs[2].log_time_ns)
    assert s.next_event_ns() == 260 * MS  # frame 2 keeps its 100 ms gap
    assert s.due(259 * MS) == []
    assert [d.message for d in s.due(260 * MS)] == msgs[4:]


def test_scheduler_built_from_a_plan_streams_the_bag_in_order(bag) -> None:
    plan = plan_replay(ReplayConfig(bag=bag.path, rate=0.0, ack_topic="/ack", max_in_flight=1,
                                    ack_timeout_s=None), bag_summary(bag.path))
    with iter_raw_messages(bag.path, topics=plan.topic_names) as stream:
        s = ReplayScheduler.from_plan(plan, stream)
        s.start(0)
        out: list[BagMessage] = []
        while not s.finished:
            batch = s.due(0)
            out += [d.message for d in batch]
            frames = [d.frame_stamp_ns for d in batch if d.frame_stamp_ns is not None]
            assert len(frames) <= 1
            if frames:
                s.acknowledge(frames[0])
    assert out == bag.messages


# ---------------------------------------------------------------- tally and report


def test_tally_counts_per_topic_and_clock_separately() -> None:
    t = PublishTally()
    for topic in ["/a", "/b", "/a"]:
        t.record(topic)
    t.record_clock()
    assert (t.counts, t.total, t.clock) == ({"/a": 2, "/b": 1}, 3, 1)


def test_report_round_trips_through_json(tmp_path: Path) -> None:
    r = ReplayReport(bag="b", rate=0.0, start_ns=1, stop_ns=None, published={"/b": 1, "/a": 2}, clock_published=2,
                     last_clock_ns=9, frames=2, ack_timeouts=0, stale_acks=0, wall_time_s=0.5)
    write_report(r, tmp_path / "out" / "summary.json")
    doc = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert doc["published"] == {"/a": 2, "/b": 1} and doc["total"] == 3 and doc["error"] is None
    (tmp_path / "file").write_text("")
    with pytest.raises(ReplayError, match="cannot write the replay summary"):
        write_report(r, tmp_path / "file" / "summary.json")


def test_drop_when_busy_skips_whole_frames_due_while_the_graph_is_busy_and_counts_them(tmp_path: Path) -> None:
    bag = write_test_bag(tmp_path / "stereo", frames=6, stereo=True)
    cfg = ReplayConfig(bag=bag.path, rate=1.0, ack_topic="/ack", max_in_flight=1, ack_timeout_s=None,
                       drop_when_busy=True)
    plan = plan_replay(cfg, bag_summary(bag.path))
    with iter_raw_messages(bag.path, topics=plan.topic_names) as stream:
        s = ReplayScheduler.from_plan(plan, stream)
        s.start(0)
        out = [d.message for d in s.due(0)]  # frame 0 goes out and stays unacknowledged
        out += [d.message for d in s.due(2 * FRAME_PERIOD_NS)]  # frames 1 and 2 are due while busy: dropped
        assert s.acknowledge(START_NS) == 1
        for k in (3, 4, 5, 6):  # from frame 3 on, each frame is acknowledged before the next is due
            batch = s.due(k * FRAME_PERIOD_NS)
            out += [d.message for d in batch]
            for d in batch:
                if d.frame_stamp_ns is not None:
                    s.acknowledge(d.frame_stamp_ns)
    kept = {START_NS + k * FRAME_PERIOD_NS for k in (0, 3, 4, 5)}
    frame_topics = set(cfg.frame_topics)
    assert s.exhausted and s.frames_dropped == 2 and s.frames_dispatched == 4
    # Every frame-topic message (both images, both camera infos) of a dropped frame is skipped ...
    assert {m.log_time_ns for m in out if m.topic in frame_topics} == kept
    assert s.messages_dropped == 2 * 4
    # ... while the other topics play on untouched.
    assert [m for m in out if m.topic not in frame_topics] == [m for m in bag.messages if m.topic not in frame_topics]
    with pytest.raises(ReplayError, match="drop_when_busy"):
        ReplayConfig(bag=bag.path, rate=0.0, ack_topic="/ack", drop_when_busy=True)
