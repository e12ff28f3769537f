"""Time, Clock and Header bridges: exact integer nanoseconds, range checks."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from msg_bridges import (
    TimeBridgeError,
    clock_to_ns,
    msg_stamp_ns,
    make_header,
    ns_to_clock,
    ns_to_time,
    time_to_ns,
)
from msg_bridges.time import MAX_STAMP_NS
from msg_bridges.types import rosbags_types

# A 4Seasons-era stamp whose nanoseconds a float64 of seconds cannot hold.
STAMP_2020_NS = 1_585_312_345_123_456_789


@pytest.mark.parametrize("ns", [0, 1, 999_999_999, 1_000_000_000, STAMP_2020_NS, MAX_STAMP_NS])
def test_time_round_trips_exactly_through_sec_and_nanosec(types, ns: int) -> None:
    msg = ns_to_time(ns, types)
    assert (msg.sec, msg.nanosec) == divmod(ns, 1_000_000_000)
    assert type(msg.sec) is int and type(msg.nanosec) is int
    assert time_to_ns(msg) == ns


def test_a_2020_stamp_keeps_its_last_nanosecond_which_float_seconds_would_lose(types) -> None:
    assert int(float(STAMP_2020_NS) / 1e9 * 1e9) != STAMP_2020_NS
    assert time_to_ns(ns_to_time(STAMP_2020_NS, types)) == STAMP_2020_NS


def test_numpy_integer_stamps_are_accepted_and_stored_as_python_ints(types) -> None:
    msg = ns_to_time(np.int64(STAMP_2020_NS), types)
    assert type(msg.sec) is int and time_to_ns(msg) == STAMP_2020_NS


@pytest.mark.parametrize("bad", [-1, MAX_STAMP_NS + 1, 2**63])
def test_ns_to_time_rejects_negative_and_beyond_int32_seconds(types, bad: int) -> None:
    with pytest.raises(TimeBridgeError, match=r"outside ROS time"):
        ns_to_time(bad, types)


@pytest.mark.parametrize("bad", [1.5e9, np.float64(1e9), True, "1000", None])
def test_ns_to_time_rejects_non_integer_stamps(bad) -> None:
    with pytest.raises(TimeBridgeError, match=r"not an integer number of nanoseconds"):
        ns_to_time(bad)


@pytest.mark.parametrize(("sec", "nanosec"), [(-1, 0), (0, 1_000_000_000), (0, -1)])
def test_time_to_ns_rejects_negative_seconds_and_out_of_range_nanoseconds(sec: int, nanosec: int) -> None:
    bag_time = rosbags_types().Time(sec=sec, nanosec=nanosec)
    with pytest.raises(TimeBridgeError, match=rf"sec={sec}, nanosec={nanosec}"):
        time_to_ns(bag_time)


def test_clock_round_trips(types) -> None:
    msg = ns_to_clock(STAMP_2020_NS, types)
    assert clock_to_ns(msg) == STAMP_2020_NS
    assert time_to_ns(msg.clock) == STAMP_2020_NS


def test_header_carries_stamp_and_frame_id(types) -> None:
    header = make_header(STAMP_2020_NS, "cam0", types)
    assert header.frame_id == "cam0" and msg_stamp_ns(header) == STAMP_2020_NS


def test_make_header_rejects_a_non_string_frame_id(types) -> None:
    with pytest.raises(TimeBridgeError, match=r"frame_id=b'cam0'"):
        make_header(0, b"cam0", types)


@settings(max_examples=80, deadline=None, derandomize=True, database=None)
@given(ns=st.integers(min_value=0, max_value=MAX_STAMP_NS))
def test_any_valid_stamp_round_trips_through_time_clock_and_header(types, ns: int) -> None:
    assert time_to_ns(ns_to_time(ns, types)) == ns
    assert clock_to_ns(ns_to_clock(ns, types)) == ns
    assert msg_stamp_ns(make_header(ns, "map", types)) == ns
