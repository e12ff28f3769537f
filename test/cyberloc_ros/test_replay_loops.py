"""Looped replay without ROS: header stamps patched in raw CDR, loop planning, and loop accounting."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bagtools import FRAME_PERIOD_NS, START_NS, write_bag, write_test_bag
from cyberloc_ros.bagio import BagError, BagMessage, bag_summary, cdr_header_stamp_ns, iter_raw_messages, shift_header_stamp
from cyberloc_ros.replay import (
    LoopedMessages,
    ReplayConfig,
    ReplayError,
    ReplayScheduler,
    plan_replay,
)

PACE = "/cam0/image_rect"
S = 1_000_000_000


def _typestore() -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def _point(t_ns: int, stamp_s: int) -> tuple[str, str, int, Any]:
    """A /frame geometry_msgs/PointStamped record logged at t_ns and stamped stamp_s."""
    ts = _typestore()
    header = ts.types["std_msgs/msg/Header"](stamp=ts.types["builtin_interfaces/msg/Time"](sec=stamp_s, nanosec=0),
                                             frame_id="f")
    point = ts.types["geometry_msgs/msg/Point"](x=1.0, y=2.0, z=3.0)
    return ("/frame", "geometry_msgs/msg/PointStamped", t_ns,
            ts.types["geometry_msgs/msg/PointStamped"](header=header, point=point))


def _stamp(obj: Any) -> int:
    return obj.header.stamp.sec * S + obj.header.stamp.nanosec


def _looped(bag_path: Path, **kwargs: Any) -> tuple[Any, LoopedMessages]:
    plan = plan_replay(ReplayConfig(bag=bag_path, **kwargs), bag_summary(bag_path))
    stream = LoopedMessages(lambda: iter_raw_messages(bag_path, topics=plan.topic_names, start_ns=plan.start_ns,
                                                      stop_ns=plan.stop_ns), plan)
    return plan, stream


# ---------------------------------------------------------------- stamp patching


@pytest.mark.parametrize("little_endian", [True, False])
def test_shifted_image_cdr_deserialises_with_the_new_stamp_and_nothing_else_changed(little_endian: bool) -> None:
    ts = _typestore()
    Image = ts.types["sensor_msgs/msg/Image"]
    Header = ts.types["std_msgs/msg/Header"]
    Time = ts.types["builtin_interfaces/msg/Time"]
    image = Image(header=Header(stamp=Time(sec=1_601_715_699, nanosec=960_000_000), frame_id="cam0_optical"),
                  height=2, width=3, encoding="mono8", is_bigendian=0, step=3,
                  data=np.arange(6, dtype=np.uint8))
    raw = bytes(ts.serialize_cdr(image, "sensor_msgs/msg/Image", little_endian=little_endian))

    shifted = shift_header_stamp(raw, 3_100_000_000, "sensor_msgs/msg/Image")  # 0.96 + 3.1 s: carries a second

    assert len(shifted) == len(raw) and shifted[:4] == raw[:4] and shifted[12:] == raw[12:]
    back = ts.deserialize_cdr(shifted, "sensor_msgs/msg/Image")
    assert (back.header.stamp.sec, back.header.stamp.nanosec) == (1_601_715_703, 60_000_000)
    assert cdr_header_stamp_ns(shifted) == _stamp(image) + 3_100_000_000
    assert back.header.frame_id == "cam0_optical" and (back.height, back.width, back.encoding) == (2, 3, "mono8")
    np.testing.assert_array_equal(back.data, np.arange(6, dtype=np.uint8))


def test_shifted_odometry_cdr_keeps_its_pose_and_moves_only_the_stamp(tmp_path: Path) -> None:
    ts = _typestore()
    bag = write_test_bag(tmp_path / "bag", frames=2)
    odo = bag.on("/slam/odometry")[1]

    shifted = shift_header_stamp(odo.data, 7 * S + 5, "nav_msgs/msg/Odometry")

    before = ts.deserialize_cdr(odo.data, odo.msgtype)
    after = ts.deserialize_cdr(shifted, odo.msgtype)
    assert _stamp(after) == _stamp(before) + 7 * S + 5
    assert after.child_frame_id == before.child_frame_id
    np.testing.assert_array_equal(after.pose.covariance, before.pose.covariance)
    assert (after.pose.pose.position.x, after.pose.pose.orientation.w) == (before.pose.pose.position.x, 1.0)


def test_a_zero_stamp_means_unset_and_stays_zero() -> None:
    ts = _typestore()
    header = ts.types["std_msgs/msg/Header"](stamp=ts.types["builtin_interfaces/msg/Time"](sec=0, nanosec=0),
                                             frame_id="x")
    raw = bytes(ts.serialize_cdr(header, "std_msgs/msg/Header"))
    assert cdr_header_stamp_ns(shift_header_stamp(raw, 5 * S)) == 0


def test_shifting_a_type_without_a_leading_header_is_refused_with_the_type_named() -> None:
    ts = _typestore()
    raw = bytes(ts.serialize_cdr(ts.types["std_msgs/msg/String"](data="hello there"), "std_msgs/msg/String"))
    with pytest.raises(BagError, match=r"std_msgs/msg/String message: the type does not start with a std_msgs/msg/"
                                       r"Header; leave its topic out"):
        shift_header_stamp(raw, S, "std_msgs/msg/String")


def test_shifting_refuses_short_data_and_non_plain_cdr_encapsulations() -> None:
    with pytest.raises(BagError, match="too short"):
        shift_header_stamp(b"\x00\x01\x00\x00\x01", S)
    with pytest.raises(BagError, match="encapsulation 0x0003 is not plain CDR"):
        shift_header_stamp(b"\x00\x03\x00\x00" + bytes(12), S)
    with pytest.raises(BagError, match="int32 seconds range"):
        shift_header_stamp(b"\x00\x01\x00\x00" + (2**31 - 2).to_bytes(4, "little") + bytes(8), 5 * S)


# ---------------------------------------------------------------- planning


def test_loops_must_be_a_positive_integer() -> None:
    for bad in (0, -2, 1.5, True):
        with pytest.raises(ReplayError, match=r"loops=.* must be an integer >= 1"):
            ReplayConfig(bag="b", loops=bad)


def test_one_loop_plans_no_shift_and_several_shift_by_the_span_plus_one_frame_period(tmp_path: Path) -> None:
    bag = write_test_bag(tmp_path / "bag", frames=6)  # 6 frames, 50 ms apart: 0.25 s span
    summary = bag_summary(bag.path)
    once = plan_replay(ReplayConfig(bag=bag.path), summary)
    assert (once.loops, once.loop_shift_ns) == (1, 0)
    looped = plan_replay(ReplayConfig(bag=bag.path, loops=3), summary)
    assert (looped.loops, looped.loop_shift_ns) == (3, 5 * FRAME_PERIOD_NS + FRAME_PERIOD_NS)
    window = plan_replay(ReplayConfig(bag=bag.path, loops=2, start_ns=START_NS + FRAME_PERIOD_NS,
                                      stop_ns=START_NS + 3 * FRAME_PERIOD_NS), summary)
    # the window holds frames 1 and 2; its span is bounded by the exclusive stop, plus one period
    assert window.loop_shift_ns == 2 * FRAME_PERIOD_NS - 1 + FRAME_PERIOD_NS


def test_looping_a_topic_without_a_header_is_refused_naming_the_topic(tmp_path: Path) -> None:
    ts = _typestore()
    records = [("/status", "std_msgs/msg/String", START_NS, ts.types["std_msgs/msg/String"](data="ok")),
               _point(START_NS, 1)]
    bag = write_bag(tmp_path / "bag", records)
    summary = bag_summary(bag.path)
    with pytest.raises(ReplayError, match=r"topics \['/status \(std_msgs/msg/String\)'\] .* do not start with a "
                                          r"std_msgs/msg/Header; leave them out"):
        plan_replay(ReplayConfig(bag=bag.path, loops=2), summary)
    assert plan_replay(ReplayConfig(bag=bag.path, loops=2, topics=("/frame",)), summary).loops == 2
    assert plan_replay(ReplayConfig(bag=bag.path), summary).loops == 1  # once needs no header


# ---------------------------------------------------------------- the looped stream


def test_looped_stream_repeats_the_bag_with_log_times_and_stamps_shifted_per_loop(tmp_path: Path) -> None:
    bag = write_test_bag(tmp_path / "bag", frames=4, stereo=True)
    plan, stream = _looped(bag.path, loops=3)
    got = list(stream)
    n = len(bag.messages)
    assert len(got) == 3 * n
    for k in range(3):
        for orig, out in zip(bag.messages, got[k * n:(k + 1) * n]):
            assert (out.topic, out.msgtype) == (orig.topic, orig.msgtype)
            assert out.log_time_ns == orig.log_time_ns + k * plan.loop_shift_ns
            assert cdr_header_stamp_ns(out.data) == cdr_header_stamp_ns(orig.data) + k * plan.loop_shift_ns
            assert out.data[12:] == orig.data[12:]
    assert [m.data for m in got[:n]] == [m.data for m in bag.messages]  # loop 0 is the bag as recorded
    logs = [m.log_time_ns for m in got]
    assert logs == sorted(logs)
    for topic in bag.counts():  # every topic's stamps strictly increase across the loops
        stamps = [cdr_header_stamp_ns(m.data) for m in got if m.topic == topic]
        assert all(b > a for a, b in zip(stamps, stamps[1:])), topic
    assert stream.loop == 2


def test_closing_the_looped_stream_mid_loop_stops_it(tmp_path: Path) -> None:
    bag = write_test_bag(tmp_path / "bag", frames=3)
    _, stream = _looped(bag.path, loops=5)
    first = [next(stream) for _ in range(len(bag.messages) + 1)]  # into the second loop
    assert stream.loop == 1 and len(first) == len(bag.messages) + 1
    stream.close()
    assert list(stream) == []


def test_a_loop_whose_stamps_would_overlap_the_next_one_stops_with_a_clear_error(tmp_path: Path) -> None:
    # log times 0.1 s apart, but the header stamps span 5 s: shifting by 0.2 s would repeat stamps
    records = [_point(START_NS + k * 100_000_000, 100 + 5 * k) for k in range(2)]
    bag = write_bag(tmp_path / "bag", records)
    _, stream = _looped(bag.path, loops=2, pace_topic="/frame")
    with pytest.raises(ReplayError, match=r"header stamps of /frame span 5.000 s, not less than the loop shift "
                                          r"0.200 s"):
        list(stream)


def test_the_scheduler_counts_frames_and_drops_of_every_loop(tmp_path: Path) -> None:
    bag = write_test_bag(tmp_path / "bag", frames=5, stereo=True)
    plan, stream = _looped(bag.path, loops=4, rate=1.0, ack_topic="/ack", max_in_flight=1, drop_when_busy=True)
    sched = ReplayScheduler.from_plan(plan, stream)
    sched.start(0)
    published: list[BagMessage] = []
    pending: list[tuple[int, int]] = []  # (stamp, when the graph finishes it): 1.5 frame periods per frame
    now = 0
    while not sched.exhausted:
        for stamp, done_at in [p for p in pending if p[1] <= now]:
            sched.acknowledge(stamp)
            pending.remove((stamp, done_at))
        for d in sched.due(now):
            published.append(d.message)
            if d.frame_stamp_ns is not None:
                pending.append((d.frame_stamp_ns, now + 3 * FRAME_PERIOD_NS // 2))
        now += FRAME_PERIOD_NS // 10
    frames = [m for m in published if m.topic == PACE]
    assert sched.frames_dispatched == len(frames)
    assert sched.frames_dispatched + sched.frames_dropped == 4 * 5  # every frame of every loop accounted for
    assert sched.frames_dropped > 0
    stamps = [cdr_header_stamp_ns(m.data) for m in frames]
    assert stamps == sorted(set(stamps)) and stamps[-1] > START_NS + 3 * plan.loop_shift_ns
    clocks = [m.log_time_ns for m in published]
    assert clocks == sorted(clocks)
