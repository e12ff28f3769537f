"""builtin_interfaces/Time, rosgraph_msgs/Clock and std_msgs/Header <-> integer nanoseconds."""
from __future__ import annotations

from typing import Any

import numpy as np

from msg_bridges.errors import TimeBridgeError
from msg_bridges.types import MessageTypes, resolve_types

__all__ = [
    "check_stamp_ns",
    "clock_to_ns",
    "make_header",
    "msg_stamp_ns",
    "ns_to_clock",
    "ns_to_time",
    "time_to_ns",
]

NS_PER_S = 1_000_000_000
INT32_MAX = 2**31 - 1
MAX_STAMP_NS = INT32_MAX * NS_PER_S + NS_PER_S - 1


def check_stamp_ns(stamp_ns: Any, what: str = "stamp_ns") -> int:
    """`stamp_ns` as a Python int after checking it is an integer in [0, MAX_STAMP_NS]."""
    if isinstance(stamp_ns, (bool, np.bool_)) or not isinstance(stamp_ns, (int, np.integer)):
        raise TimeBridgeError(
            f"{what}={stamp_ns!r} ({type(stamp_ns).__name__}) is not an integer number of nanoseconds; "
            f"convert with int(round(seconds * 1e9)) where the rounding is intended")
    ns = int(stamp_ns)
    if not 0 <= ns <= MAX_STAMP_NS:
        raise TimeBridgeError(
            f"{what}={ns} ns is outside ROS time [0, {MAX_STAMP_NS}] (non-negative, int32 seconds); "
            f"check the clock source or the offset applied to it")
    return ns


def time_to_ns(msg: Any) -> int:
    """Exact integer nanoseconds of a builtin_interfaces/Time-like message (sec, nanosec)."""
    sec, nanosec = int(msg.sec), int(msg.nanosec)
    if not 0 <= sec <= INT32_MAX or not 0 <= nanosec < NS_PER_S:
        raise TimeBridgeError(
            f"Time(sec={sec}, nanosec={nanosec}) is not a valid ROS time: sec must be in [0, {INT32_MAX}] "
            f"and nanosec in [0, {NS_PER_S}); fix the publisher's stamp")
    return sec * NS_PER_S + nanosec


def ns_to_time(ns: int, types: MessageTypes | None = None) -> Any:
    """builtin_interfaces/Time of integer nanoseconds."""
    sec, nanosec = divmod(check_stamp_ns(ns, "ns"), NS_PER_S)
    return resolve_types(types).Time(sec=sec, nanosec=nanosec)


def clock_to_ns(msg: Any) -> int:
    """Integer nanoseconds of a rosgraph_msgs/Clock message."""
    return time_to_ns(msg.clock)


def ns_to_clock(ns: int, types: MessageTypes | None = None) -> Any:
    """rosgraph_msgs/Clock of integer nanoseconds."""
    t = resolve_types(types)
    return t.Clock(clock=ns_to_time(ns, t))


def make_header(stamp_ns: int, frame_id: str, types: MessageTypes | None = None) -> Any:
    """std_msgs/Header with a stamp in integer nanoseconds and a frame id."""
    if not isinstance(frame_id, str):
        raise TimeBridgeError(f"frame_id={frame_id!r} is a {type(frame_id).__name__}, expected str")
    t = resolve_types(types)
    return t.Header(stamp=ns_to_time(stamp_ns, t), frame_id=frame_id)


def msg_stamp_ns(header: Any) -> int:
    """Integer nanoseconds of a std_msgs/Header message's stamp (raw CDR bytes: ``bagio.cdr_header_stamp_ns``)."""
    return time_to_ns(header.stamp)
