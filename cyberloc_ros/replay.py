"""Bag playback without ROS: the replay configuration, its plan for one bag, and a pure scheduler.

The scheduler decides, for a given monotonic "now", which bag messages are due. At ``rate > 0``
message k is due ``(t_k - t_0) / rate`` after playback started; at ``rate == 0`` every message is
due at once. With acknowledgements enabled, at most ``max_in_flight`` frames (messages of the
pace topic) may be published and not yet acknowledged: the next frame, and everything after it
in log-time order, waits. An acknowledgement is cumulative: a stamp ``s`` releases every frame
whose stamp is ``<= s``. A frame unacknowledged for ``ack_timeout`` is released and counted as a
timeout so that a downstream that died cannot stall playback forever. While blocked at
``rate > 0`` the timeline is shifted by the time spent waiting, so pacing resumes, not catches up.

Loops (``loops > 1``) play the window again and again as one continuous drive: loop k has every log
time and header stamp moved by ``k * loop_shift_ns`` (the window's span plus one frame period), so
clock and stamps keep increasing (unlike ``ros2 bag play --loop``, whose time jumps back and makes
the graph reset). Every played topic must then start with a std_msgs/Header.
"""
from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

from cyberloc_ros.bagio import BagMessage, BagSummary, cdr_header_stamp_ns, msgtype_has_header, shift_header_stamp
from cyberloc_ros.tables import CLOCK, IMAGE0, IMAGE_TOPICS, INFO_TOPICS

__all__ = [
    "DEFAULT_PACE_TOPIC",
    "Dispatch",
    "LoopedMessages",
    "PublishTally",
    "ReplayConfig",
    "ReplayError",
    "ReplayPlan",
    "ReplayReport",
    "ReplayScheduler",
    "frame_period_ns",
    "loop_shift_ns",
    "plan_replay",
    "write_report",
]

DEFAULT_PACE_TOPIC = IMAGE0
_NS = 1_000_000_000


class ReplayError(ValueError):
    """A replay configuration that is invalid, or that does not fit the bag it is applied to."""


def _check_topic_name(name: str, what: str) -> None:
    if not name or any(c.isspace() for c in name):
        raise ReplayError(f"{what} {name!r} is not a valid topic name; give a name like {DEFAULT_PACE_TOPIC!r}")


@dataclass(frozen=True, kw_only=True)
class ReplayConfig:
    """How to play one bag back: speed, time window, topics, clock and back-pressure.

    rate: 1.0 plays at recorded speed, 2.0 twice as fast, 0 as fast as acknowledgements allow.
    start_offset_s / duration_s: a window relative to the bag's first message; start_ns / stop_ns
    give it in absolute log time instead (stop is exclusive). topics: () replays every topic.
    ack_topic: std_msgs/msg/Header acknowledgements of processed pace-topic frames (None: off).
    release_topic: std_msgs/msg/Header releases of unacknowledged frames the graph lost (None: off).
    loops: play the window this many times, each loop's stamps shifted past the previous one's.
    """

    bag: Path
    rate: float = 1.0
    start_offset_s: float = 0.0
    duration_s: float | None = None
    start_ns: int | None = None
    stop_ns: int | None = None
    topics: tuple[str, ...] = ()
    publish_clock: bool = True
    clock_topic: str = CLOCK
    pace_topic: str = DEFAULT_PACE_TOPIC
    ack_topic: str | None = None
    max_in_flight: int = 2
    ack_timeout_s: float | None = 10.0
    wait_for_subscribers: bool = False
    wait_timeout_s: float = 10.0
    qos_depth: int = 50
    max_batch: int = 64
    summary_path: Path | None = None
    every: int = 1  # replay every N-th frame of the frame topics (images and camera infos) only
    frame_topics: tuple[str, ...] = (*IMAGE_TOPICS, *INFO_TOPICS)
    # (topic, n): with wait_for_subscribers, wait until `topic` has n subscribers, not just one (e.g. a
    # recorder next to the consumer: starting when only one matched loses the other's first frames).
    min_subscribers: tuple[tuple[str, int], ...] = ()
    # Real time (rate > 0 with acks): a frame due while max_in_flight frames are unacknowledged is
    # skipped on every frame topic (counted as dropped) instead of delaying playback.
    drop_when_busy: bool = False
    loops: int = 1
    # A supervisor that restarted a crashed node releases the frames lost in it here (a Header whose stamp
    # frees every in-flight frame at or before it), so playback goes on once the node is back instead of
    # after the ack timeout; counted as released, not as acknowledged.
    release_topic: str | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "bag", Path(self.bag))
        if self.summary_path is not None:
            object.__setattr__(self, "summary_path", Path(self.summary_path))
        if isinstance(self.topics, str):
            raise ReplayError(f"topics={self.topics!r} must be a sequence of topic names, not one string")
        object.__setattr__(self, "topics", tuple(self.topics))
        if not isinstance(self.every, int) or isinstance(self.every, bool) or self.every < 1:
            raise ReplayError(f"every={self.every!r} must be an integer >= 1")
        if not isinstance(self.loops, int) or isinstance(self.loops, bool) or self.loops < 1:
            raise ReplayError(f"loops={self.loops!r} must be an integer >= 1 (1 plays the window once)")
        if not (isinstance(self.rate, (int, float)) and math.isfinite(self.rate) and self.rate >= 0):
            raise ReplayError(f"rate={self.rate!r} must be a finite number >= 0 (1.0 = recorded speed, "
                              f"0 = as fast as the graph acknowledges)")
        if not (math.isfinite(self.start_offset_s) and self.start_offset_s >= 0):
            raise ReplayError(f"start_offset_s={self.start_offset_s!r} must be finite and >= 0")
        if self.duration_s is not None and not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ReplayError(f"duration_s={self.duration_s!r} must be finite and > 0, or None for the whole bag")
        for name in ("start_ns", "stop_ns"):
            v = getattr(self, name)
            if v is not None and (not isinstance(v, int) or isinstance(v, bool) or v < 0):
                raise ReplayError(f"{name}={v!r} must be a non-negative integer log time in ns, or None")
        if self.start_ns is not None and self.start_offset_s:
            raise ReplayError("give the window start either as start_offset_s or as start_ns, not both")
        if self.stop_ns is not None and self.duration_s is not None:
            raise ReplayError("give the window end either as duration_s or as stop_ns, not both")
        if self.start_ns is not None and self.stop_ns is not None and self.stop_ns <= self.start_ns:
            raise ReplayError(f"stop_ns={self.stop_ns} must be after start_ns={self.start_ns}")
        for t in self.topics:
            _check_topic_name(t, "topic")
            if not t.startswith("/"):
                raise ReplayError(f"topic {t!r} must be an absolute name as stored in the bag, e.g. '/{t}'")
        if len(set(self.topics)) != len(self.topics):
            raise ReplayError(f"topics {list(self.topics)} lists a topic twice")
        _check_topic_name(self.clock_topic, "clock_topic")
        _check_topic_name(self.pace_topic, "pace_topic")
        if self.ack_topic is not None:
            _check_topic_name(self.ack_topic, "ack_topic")
        if self.release_topic is not None:
            _check_topic_name(self.release_topic, "release_topic")
            if self.ack_topic is None:
                raise ReplayError(f"release_topic {self.release_topic} releases unacknowledged frames; it needs an "
                                  "ack_topic (without acknowledgements nothing is in flight)")
        if not (isinstance(self.max_in_flight, int) and self.max_in_flight >= 1):
            raise ReplayError(f"max_in_flight={self.max_in_flight!r} must be an integer >= 1")
        if self.ack_timeout_s is not None and not (math.isfinite(self.ack_timeout_s) and self.ack_timeout_s > 0):
            raise ReplayError(f"ack_timeout_s={self.ack_timeout_s!r} must be finite and > 0, or None to wait forever")
        if not (math.isfinite(self.wait_timeout_s) and self.wait_timeout_s >= 0):
            raise ReplayError(f"wait_timeout_s={self.wait_timeout_s!r} must be finite and >= 0")
        if not (isinstance(self.qos_depth, int) and self.qos_depth >= 1):
            raise ReplayError(f"qos_depth={self.qos_depth!r} must be an integer >= 1")
        if not (isinstance(self.max_batch, int) and self.max_batch >= 1):
            raise ReplayError(f"max_batch={self.max_batch!r} must be an integer >= 1")
        object.__setattr__(self, "min_subscribers", tuple((str(t), n) for t, n in self.min_subscribers))
        for t, n in self.min_subscribers:
            _check_topic_name(t, "min_subscribers topic")
            if not isinstance(n, int) or isinstance(n, bool) or n < 1:
                raise ReplayError(f"min_subscribers {t}={n!r} must be an integer >= 1")
        if self.drop_when_busy and (self.ack_topic is None or self.rate <= 0):
            raise ReplayError("drop_when_busy needs rate > 0 and an ack_topic (frames are dropped while the "
                              "graph has max_in_flight frames unacknowledged)")

    @property
    def acks_enabled(self) -> bool:
        """True when frames are paced by acknowledgements on ack_topic."""
        return self.ack_topic is not None


@dataclass(frozen=True, kw_only=True)
class ReplayPlan:
    """A config resolved against one bag: absolute window, topics with types, how frames are stamped."""

    config: ReplayConfig
    start_ns: int
    stop_ns: int | None
    topics: tuple[tuple[str, str], ...]
    pace_topic: str | None
    frame_stamp_from_header: bool
    loops: int = 1
    loop_shift_ns: int = 0  # how far loop k+1's log times and stamps lie after loop k's (0 with one loop)

    @property
    def topic_names(self) -> tuple[str, ...]:
        """The replayed topic names."""
        return tuple(name for name, _ in self.topics)

    def frame_stamp_ns(self, message: BagMessage) -> int:
        """The stamp an acknowledgement of this frame carries: its header stamp, else its log time."""
        return cdr_header_stamp_ns(message.data) if self.frame_stamp_from_header else message.log_time_ns


def plan_replay(config: ReplayConfig, summary: BagSummary) -> ReplayPlan:
    """Resolve `config` against the bag described by `summary`; ReplayError when they do not fit."""
    if summary.message_count == 0 or summary.start_ns is None or summary.end_ns is None:
        raise ReplayError(f"bag {summary.path} holds no messages; nothing to replay")
    types = {t.name: t.msgtype for t in summary.topics}
    if config.topics:
        if unknown := [t for t in config.topics if t not in types]:
            raise ReplayError(f"bag {summary.path} has no topics {unknown}; it has {sorted(types)}")
        names = list(config.topics)
    else:
        names = sorted(types)
    if config.publish_clock and config.clock_topic in names:
        raise ReplayError(f"bag {summary.path} records {config.clock_topic} itself; exclude it with the topic "
                          f"filter or turn clock publishing off")
    start = config.start_ns if config.start_ns is not None else summary.start_ns + round(config.start_offset_s * _NS)
    if config.stop_ns is not None:
        stop: int | None = config.stop_ns
    elif config.duration_s is not None:
        stop = start + round(config.duration_s * _NS)
    else:
        stop = None
    span = f"[{summary.start_ns}, {summary.end_ns}] ns ({summary.duration_ns / 1e9:.3f} s)"
    if start > summary.end_ns:
        raise ReplayError(f"replay window starts at {start} ns, after bag {summary.path} ends; the bag spans {span}")
    if stop is not None and stop <= summary.start_ns:
        raise ReplayError(f"replay window ends at {stop} ns, before bag {summary.path} starts; the bag spans {span}")
    pace = config.pace_topic if config.pace_topic in names else None
    if config.acks_enabled and pace is None:
        raise ReplayError(f"ack_topic {config.ack_topic} is set but the pace topic {config.pace_topic} is not "
                          f"replayed from bag {summary.path}; set pace_topic to one of {names}")
    shift = 0
    if config.loops > 1:
        if headerless := [f"{n} ({types[n]})" for n in names if not msgtype_has_header(types[n])]:
            raise ReplayError(f"loops={config.loops} shifts every message's header stamp, but topics {headerless} "
                              f"of bag {summary.path} do not start with a std_msgs/msg/Header; leave them out "
                              f"with the topic filter or play the bag once")
        shift = loop_shift_ns(summary, start, stop, config.pace_topic)
    return ReplayPlan(config=config, start_ns=start, stop_ns=stop, topics=tuple((n, types[n]) for n in names),
                      pace_topic=pace, frame_stamp_from_header=pace is not None and msgtype_has_header(types[pace]),
                      loops=config.loops, loop_shift_ns=shift)


def frame_period_ns(summary: BagSummary, pace_topic: str) -> int:
    """The bag's frame period: the pace topic's mean, else the most frequent topic's, else one second."""
    by_name = {t.name: t for t in summary.topics}
    pace = by_name.get(pace_topic)
    hz = pace.frequency_hz if pace is not None else None
    if hz is None:
        hz = max((f for t in summary.topics if (f := t.frequency_hz) is not None), default=None)
    return _NS if hz is None else max(1, round(_NS / hz))


def loop_shift_ns(summary: BagSummary, start_ns: int, stop_ns: int | None, pace_topic: str) -> int:
    """How far each loop of the window [start_ns, stop_ns) is shifted: its span plus one frame period."""
    if summary.start_ns is None or summary.end_ns is None:
        raise ReplayError(f"bag {summary.path} holds no messages; nothing to loop")
    first = max(start_ns, summary.start_ns)
    last = summary.end_ns if stop_ns is None else min(stop_ns - 1, summary.end_ns)
    return max(0, last - first) + frame_period_ns(summary, pace_topic)


class LoopedMessages:
    """A plan's window `plan.loops` times as one drive; loop k's log times and header stamps move by k * shift.

    `open_window()` returns a fresh stream of the window (an iterable of BagMessage, closed with
    close() when it has one); the first is opened here, so a bad bag fails now, not on first use.
    Only the 8 stamp bytes of each message are patched (see bagio.shift_header_stamp).
    """

    def __init__(self, open_window: Callable[[], Iterable[BagMessage]], plan: ReplayPlan) -> None:
        self._open = open_window
        self.loops = plan.loops
        self.shift_ns = plan.loop_shift_ns
        self.loop = 0
        self.messages_in_first_loop = 0
        self._stream: Any = open_window()
        self._it: Iterator[BagMessage] = iter(self._stream)
        self._stamp_range: dict[str, tuple[int, int]] = {}  # loop 0, per topic: (min, max) non-zero stamp

    def __iter__(self) -> "LoopedMessages":
        return self

    def __next__(self) -> BagMessage:
        while True:
            if self._stream is None:
                raise StopIteration
            msg = next(self._it, None)
            if msg is not None:
                break
            self._close_current()
            if self.loop + 1 >= self.loops or self.messages_in_first_loop == 0:
                raise StopIteration
            if self.loop == 0:
                self._check_shift()
            self.loop += 1
            self._stream = self._open()
            self._it = iter(self._stream)
        if self.loop == 0:
            self.messages_in_first_loop += 1
            if self.loops > 1 and msgtype_has_header(msg.msgtype):
                stamp = cdr_header_stamp_ns(msg.data)
                if stamp:
                    lo, hi = self._stamp_range.get(msg.topic, (stamp, stamp))
                    self._stamp_range[msg.topic] = (min(lo, stamp), max(hi, stamp))
            return msg
        shift = self.loop * self.shift_ns
        data = shift_header_stamp(msg.data, shift) if msgtype_has_header(msg.msgtype) else msg.data
        return msg._replace(log_time_ns=msg.log_time_ns + shift, data=data)

    def _check_shift(self) -> None:
        """Loop 1 must start after loop 0 on every topic: its stamps may span less than the shift only."""
        for topic, (lo, hi) in sorted(self._stamp_range.items()):
            if hi - lo >= self.shift_ns:
                raise ReplayError(
                    f"header stamps of {topic} span {(hi - lo) / 1e9:.3f} s, not less than the loop shift "
                    f"{self.shift_ns / 1e9:.3f} s (the window's log-time span plus one frame period): a second "
                    f"loop would repeat its stamps; play the bag once or leave {topic} out")

    def _close_current(self) -> None:
        stream, self._stream = self._stream, None
        close = getattr(stream, "close", None)
        if close is not None:
            close()

    def close(self) -> None:
        """Stop reading and release the bag."""
        self._close_current()


class Dispatch(NamedTuple):
    """A message to publish now; publish the clock first when clock_ns is set."""

    message: BagMessage
    clock_ns: int | None
    frame_stamp_ns: int | None  # set when the message is a pace-topic frame


class _InFlight(NamedTuple):
    stamp_ns: int
    deadline_ns: int | None


def decimate_frames(messages: Iterable[BagMessage], every: int, frame_topics: Iterable[str]
                    ) -> Iterator[BagMessage]:
    """Keep every `every`-th frame of `frame_topics` (a frame = one header stamp shared by those topics,
    counted in order of first appearance); other topics pass untouched."""
    topics = set(frame_topics)
    decided: dict[int, bool] = {}
    count = 0
    for m in messages:
        if m.topic not in topics or not msgtype_has_header(m.msgtype):
            yield m
            continue
        stamp = cdr_header_stamp_ns(m.data)
        keep = decided.get(stamp)
        if keep is None:
            keep = decided[stamp] = count % every == 0
            count += 1
            if len(decided) > 64:  # frames are contiguous in log time: old stamps are never seen again
                decided.pop(next(iter(decided)))
        if keep:
            yield m


class ReplayScheduler:
    """Which messages are due at a given monotonic time; pure, so it is tested without ROS.

    Feed it the bag's messages (any iterable in log-time order), call start(now) once, then
    due(now) whenever woken, acknowledge(stamp) per acknowledgement, and sleep until
    next_event_ns() (None: nothing to do until an acknowledgement arrives, or finished).
    """

    def __init__(self, messages: Iterable[BagMessage], *, rate: float = 1.0, pace_topic: str | None = None,
                 acks_enabled: bool = False, max_in_flight: int = 2, ack_timeout_ns: int | None = None,
                 publish_clock: bool = True,
                 frame_stamp: Callable[[BagMessage], int] = lambda m: m.log_time_ns,
                 drop_when_busy: bool = False, frame_topics: Iterable[str] = ()) -> None:
        if not (math.isfinite(rate) and rate >= 0):
            raise ReplayError(f"rate={rate!r} must be finite and >= 0")
        if max_in_flight < 1:
            raise ReplayError(f"max_in_flight={max_in_flight!r} must be >= 1")
        if acks_enabled and pace_topic is None:
            raise ReplayError("acknowledgements need a pace topic whose messages count as frames")
        self._messages: Iterator[BagMessage] = iter(messages)
        self.rate = float(rate)
        self.pace_topic = pace_topic
        self.acks_enabled = acks_enabled
        self.max_in_flight = max_in_flight
        self.ack_timeout_ns = ack_timeout_ns
        self.publish_clock = publish_clock
        self._frame_stamp = frame_stamp
        self._peeked: BagMessage | None = None
        self._exhausted = False
        self._in_flight: list[_InFlight] = []
        self._t0: int | None = None
        self._base_ns: int | None = None
        self._shift_ns = 0
        self._blocked_due_ns: int | None = None
        self._last_clock_ns: int | None = None
        self.frames_dispatched = 0
        self.messages_dispatched = 0
        self.drop_when_busy = bool(drop_when_busy and acks_enabled and rate > 0)
        self._frame_topics = set(frame_topics) | ({pace_topic} if pace_topic else set())
        self._kept: dict[int, bool] = {}
        self.frames_dropped = 0
        self.messages_dropped = 0
        self.ack_timeouts = 0
        self.stale_acks = 0
        self.frames_released = 0

    @classmethod
    def from_plan(cls, plan: ReplayPlan, messages: Iterable[BagMessage]) -> "ReplayScheduler":
        """A scheduler configured by a plan, over that plan's messages."""
        c = plan.config
        if c.every > 1:
            messages = decimate_frames(messages, c.every, c.frame_topics)
        return cls(messages, rate=c.rate, pace_topic=plan.pace_topic, acks_enabled=c.acks_enabled,
                   max_in_flight=c.max_in_flight,
                   ack_timeout_ns=None if c.ack_timeout_s is None else round(c.ack_timeout_s * _NS),
                   publish_clock=c.publish_clock, frame_stamp=plan.frame_stamp_ns,
                   drop_when_busy=c.drop_when_busy, frame_topics=c.frame_topics)

    def _peek(self) -> BagMessage | None:
        if self._peeked is None and not self._exhausted:
            nxt = next(self._messages, None)
            if nxt is None:
                self._exhausted = True
            self._peeked = nxt
        return self._peeked

    @property
    def started(self) -> bool:
        """True once start() was called."""
        return self._t0 is not None

    def start(self, now_ns: int) -> None:
        """Begin playback: the first message is due at now_ns."""
        if self._t0 is not None:
            raise ReplayError("the scheduler was already started")
        self._t0 = now_ns
        first = self._peek()
        self._base_ns = first.log_time_ns if first is not None else 0

    @property
    def in_flight(self) -> int:
        """Frames published and not yet acknowledged (0 when acknowledgements are off)."""
        return len(self._in_flight)

    @property
    def exhausted(self) -> bool:
        """True when every message has been dispatched."""
        return self._peek() is None

    @property
    def finished(self) -> bool:
        """True when every message has been dispatched and every frame acknowledged (or timed out)."""
        return self.exhausted and not self._in_flight

    @property
    def last_clock_ns(self) -> int | None:
        """The last clock time handed out (the bag time the graph should be at)."""
        return self._last_clock_ns

    def _due_at(self, message: BagMessage) -> int:
        assert self._t0 is not None and self._base_ns is not None
        if self.rate == 0:
            return self._t0
        return self._t0 + self._shift_ns + int((message.log_time_ns - self._base_ns) / self.rate)

    def _would_block(self, message: BagMessage) -> bool:
        return (self.acks_enabled and not self.drop_when_busy and message.topic == self.pace_topic
                and len(self._in_flight) >= self.max_in_flight)

    def _expire(self, now_ns: int) -> None:
        keep = [f for f in self._in_flight if f.deadline_ns is None or f.deadline_ns > now_ns]
        self.ack_timeouts += len(self._in_flight) - len(keep)
        self._in_flight = keep

    @property
    def blocked(self) -> bool:
        """True when the next message is a frame that must wait for an acknowledgement."""
        nxt = self._peek()
        return nxt is not None and self._would_block(nxt)

    def due(self, now_ns: int, max_count: int | None = None) -> list[Dispatch]:
        """Pop the messages due at now_ns (at most max_count), in log-time order."""
        if self._t0 is None:
            raise ReplayError("call start(now_ns) before due()")
        self._expire(now_ns)
        out: list[Dispatch] = []
        while max_count is None or len(out) < max_count:
            msg = self._peek()
            if msg is None:
                break
            due_at = self._due_at(msg)
            if due_at > now_ns:
                break
            if self.drop_when_busy and not self._keep_frame(msg):
                self._peeked = None
                self.messages_dropped += 1
                continue
            if self._would_block(msg):
                if self._blocked_due_ns is None:
                    self._blocked_due_ns = due_at
                break
            if self._blocked_due_ns is not None:
                # Resume pacing from here instead of bursting to catch up on the time spent waiting.
                if self.rate > 0:
                    self._shift_ns += max(0, now_ns - self._blocked_due_ns)
                self._blocked_due_ns = None
            self._peeked = None
            clock_ns = None
            if self.publish_clock and (self._last_clock_ns is None or msg.log_time_ns > self._last_clock_ns):
                clock_ns = self._last_clock_ns = msg.log_time_ns
            frame_stamp = None
            if msg.topic == self.pace_topic:
                frame_stamp = self._frame_stamp(msg)
                self.frames_dispatched += 1
                if self.acks_enabled:
                    deadline = None if self.ack_timeout_ns is None else now_ns + self.ack_timeout_ns
                    self._in_flight.append(_InFlight(frame_stamp, deadline))
            self.messages_dispatched += 1
            out.append(Dispatch(msg, clock_ns, frame_stamp))
        return out

    def _keep_frame(self, msg: BagMessage) -> bool:
        """Drop mode: a frame (header stamp on the frame topics) is kept when, at its first message,
        fewer than max_in_flight frames are unacknowledged; every message of a dropped frame is skipped."""
        if msg.topic not in self._frame_topics or not msgtype_has_header(msg.msgtype):
            return True
        stamp = cdr_header_stamp_ns(msg.data)
        keep = self._kept.get(stamp)
        if keep is None:
            keep = self._kept[stamp] = len(self._in_flight) < self.max_in_flight
            self.frames_dropped += 0 if keep else 1
            if len(self._kept) > 64:  # frames are contiguous in log time: old stamps are never seen again
                self._kept.pop(next(iter(self._kept)))
        return keep

    def acknowledge(self, stamp_ns: int) -> int:
        """Release every in-flight frame stamped <= stamp_ns; return how many were released."""
        keep = [f for f in self._in_flight if f.stamp_ns > stamp_ns]
        released = len(self._in_flight) - len(keep)
        if released == 0:
            self.stale_acks += 1
        self._in_flight = keep
        return released

    def release(self, stamp_ns: int) -> int:
        """Free every in-flight frame stamped <= stamp_ns without an acknowledgement (the graph lost it)."""
        keep = [f for f in self._in_flight if f.stamp_ns > stamp_ns]
        released = len(self._in_flight) - len(keep)
        self.frames_released += released
        self._in_flight = keep
        return released

    def next_event_ns(self) -> int | None:
        """When due() next has work: a message's due time, an ack deadline, or None (wait / done)."""
        if self._t0 is None:
            return None
        msg = self._peek()
        deadlines = [f.deadline_ns for f in self._in_flight if f.deadline_ns is not None]
        if msg is not None and not self._would_block(msg):
            return self._due_at(msg)
        return min(deadlines) if deadlines else None


@dataclass
class PublishTally:
    """How many messages were published per topic, plus clock messages."""

    counts: dict[str, int] = field(default_factory=dict)
    clock: int = 0

    def record(self, topic: str) -> None:
        """Count one published message on `topic`."""
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def record_clock(self) -> None:
        """Count one published clock message."""
        self.clock += 1

    @property
    def total(self) -> int:
        """Bag messages published over all topics (clock excluded)."""
        return sum(self.counts.values())


@dataclass(frozen=True, kw_only=True)
class ReplayReport:
    """The outcome of one playback, logged by the node and written as JSON to summary_path."""

    bag: str
    rate: float
    start_ns: int
    stop_ns: int | None
    published: Mapping[str, int]
    clock_published: int
    last_clock_ns: int | None
    frames: int
    ack_timeouts: int
    stale_acks: int
    wall_time_s: float
    unmatched_topics: tuple[str, ...] = ()
    error: str | None = None
    frames_dropped: int = 0
    loops: int = 1
    loop_shift_ns: int = 0
    frames_released: int = 0

    @property
    def total(self) -> int:
        """Bag messages published over all topics."""
        return sum(self.published.values())

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {"bag": self.bag, "rate": self.rate, "start_ns": self.start_ns, "stop_ns": self.stop_ns,
                "published": dict(sorted(self.published.items())), "total": self.total,
                "clock_published": self.clock_published, "last_clock_ns": self.last_clock_ns,
                "frames": self.frames, "ack_timeouts": self.ack_timeouts, "stale_acks": self.stale_acks,
                "wall_time_s": self.wall_time_s, "unmatched_topics": list(self.unmatched_topics),
                "frames_dropped": self.frames_dropped, "loops": self.loops, "loop_shift_ns": self.loop_shift_ns,
                "frames_released": self.frames_released, "error": self.error}


def write_report(report: ReplayReport, path: str | Path) -> None:
    """Write the report as JSON (parent directories are created)."""
    p = Path(path)
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(report.to_dict(), indent=2) + "\n", encoding="utf-8")
    except OSError as err:
        raise ReplayError(f"cannot write the replay summary {p}: {err}; choose a writable summary path") from err
