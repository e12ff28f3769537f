"""Bounded, stamp-keyed synchronisation of a few streams (pure logic; nodes feed it from callbacks).

Items of the streams named by ``SyncConfig.keys`` are grouped by header stamp (ns). Groups are
released in stamp order: the oldest pending stamp goes out as soon as it has every key, or
incomplete when more than ``capacity`` stamps are pending (drop-oldest, counted as
``overflow``) or when its first item is ``timeout_ns`` old (``timeout``); a group behind an
incomplete one waits for it, so consumers see stamps strictly increasing within a run.

With ``ordered_streams`` (each stream comes from one publisher, in stamp order, as in the node
graph), an incomplete stamp is also released as soon as every stream it misses has delivered a
later stamp (``skipped``): those items can no longer come, e.g. the frames a restarted upstream
process never saw. Without this, every frame behind such a gap would wait the full timeout.

Stamps at or before the last released one are either stragglers (the key was missing when
that stamp was released: dropped, counted as ``late``) or a time jump (the input restarted, e.g.
a bag replayed again): the pending groups are flushed (reason ``jump``) and synchronisation
restarts. Clock readings (``now_ns``) are passed in, so the logic is testable without ROS.
"""
from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any, Mapping

__all__ = ["RELEASE_REASONS", "StampGate", "StampSynchronizer", "SyncConfig", "SyncError", "SyncGroup"]

RELEASE_REASONS = ("complete", "skipped", "overflow", "timeout", "flush", "jump")


class SyncError(ValueError):
    """A synchroniser configured or fed inconsistently (unknown key, bad capacity or timeout)."""


@dataclass(frozen=True, kw_only=True)
class SyncConfig:
    """Streams to join and the bounds on waiting for them."""

    keys: tuple[str, ...]
    capacity: int = 10  # most stamps pending; beyond it the oldest is released incomplete
    timeout_ns: int | None = 2_000_000_000  # release an incomplete stamp this long after its first item
    memory: int = 256  # released stamps remembered to tell stragglers from time jumps
    # each stream delivers its stamps in increasing order: a stream past a stamp will not bring it
    ordered_streams: bool = False

    def __post_init__(self) -> None:
        if not self.keys or len(set(self.keys)) != len(self.keys):
            raise SyncError(f"keys={self.keys!r}; give one or more distinct stream names")
        if self.capacity < 1 or self.memory < 1:
            raise SyncError(f"capacity={self.capacity}, memory={self.memory}; both must be >= 1")
        if self.timeout_ns is not None and self.timeout_ns < 0:
            raise SyncError(f"timeout_ns={self.timeout_ns}; use >= 0, or None to wait without a time limit")


@dataclass(frozen=True)
class SyncGroup:
    """The items of one stamp, and why it was released (one of :data:`RELEASE_REASONS`)."""

    stamp_ns: int
    items: Mapping[str, Any]
    reason: str
    keys: tuple[str, ...] = field(repr=False, default=())

    @property
    def complete(self) -> bool:
        """True when every stream contributed an item."""
        return all(k in self.items for k in self.keys)

    @property
    def missing(self) -> tuple[str, ...]:
        """Streams without an item for this stamp."""
        return tuple(k for k in self.keys if k not in self.items)


@dataclass
class _Pending:
    first_ns: int
    items: dict[str, Any]


class StampSynchronizer:
    """Joins items of `config.keys` by stamp with bounded buffers; see the module docstring."""

    def __init__(self, config: SyncConfig) -> None:
        self.config = config
        self.counts: dict[str, int] = {k: 0 for k in (*RELEASE_REASONS, "late", "duplicate", "time_jumps")}
        self._pending: dict[int, _Pending] = {}
        self._released: OrderedDict[int, frozenset[str]] = OrderedDict()
        self._last_released: int | None = None
        self._latest: dict[str, int] = {}  # stream -> stamp of its latest item (ordered_streams)

    @property
    def pending(self) -> int:
        """Number of stamps waiting for items."""
        return len(self._pending)

    def add(self, key: str, stamp_ns: int, item: Any, now_ns: int) -> list[SyncGroup]:
        """Add one item; returns the groups this releases, oldest first."""
        if key not in self.config.keys:
            raise SyncError(f"unknown stream {key!r}; this synchroniser joins {self.config.keys}")
        stamp = int(stamp_ns)
        out: list[SyncGroup] = []
        if self._last_released is not None and stamp <= self._last_released:
            had = self._released.get(stamp)
            if had is not None and key not in had:
                self.counts["late"] += 1
                return out
            self.counts["time_jumps"] += 1
            out.extend(self._flush("jump"))
            self._released.clear()
            self._last_released = None
            self._latest.clear()  # the other streams' stamps are from before the jump
        self._latest[key] = stamp
        entry = self._pending.get(stamp)
        if entry is None:
            entry = self._pending[stamp] = _Pending(first_ns=int(now_ns), items={})
        elif key in entry.items:
            self.counts["duplicate"] += 1  # the newer item wins
        entry.items[key] = item
        out.extend(self._release(int(now_ns)))
        return out

    def poll(self, now_ns: int) -> list[SyncGroup]:
        """Release the groups whose wait has timed out (call periodically)."""
        return self._release(int(now_ns))

    def flush(self) -> list[SyncGroup]:
        """Release every pending group, oldest first (end of input)."""
        return self._flush("flush")

    def _flush(self, reason: str) -> list[SyncGroup]:
        out = []
        for stamp in sorted(self._pending):
            complete = len(self._pending[stamp].items) == len(self.config.keys)
            out.append(self._pop(stamp, "complete" if complete else reason))
        return out

    def _release(self, now_ns: int) -> list[SyncGroup]:
        cfg = self.config
        out = []
        while self._pending:
            stamp = min(self._pending)
            entry = self._pending[stamp]
            if len(entry.items) == len(cfg.keys):
                reason = "complete"
            elif cfg.ordered_streams and self._passed(stamp, entry):
                reason = "skipped"
            elif len(self._pending) > cfg.capacity:
                reason = "overflow"
            elif cfg.timeout_ns is not None and now_ns - entry.first_ns >= cfg.timeout_ns:
                reason = "timeout"
            else:
                break
            out.append(self._pop(stamp, reason))
        return out

    def _passed(self, stamp: int, entry: _Pending) -> bool:
        """Whether every stream missing at `stamp` has delivered a later stamp (so it will not bring this one)."""
        return all(self._latest.get(k, stamp) > stamp for k in self.config.keys if k not in entry.items)

    def _pop(self, stamp: int, reason: str) -> SyncGroup:
        entry = self._pending.pop(stamp)
        self._released[stamp] = frozenset(entry.items)
        while len(self._released) > self.config.memory:
            self._released.popitem(last=False)
        self._last_released = stamp if self._last_released is None else max(self._last_released, stamp)
        self.counts[reason] += 1
        return SyncGroup(stamp_ns=stamp, items=dict(entry.items), reason=reason, keys=self.config.keys)


class StampGate:
    """Which frame stamps enter the graph: non-zero and strictly after the last admitted one.

    A zero stamp, a repeat of an earlier stamp or a stamp up to ``jump_ns`` before the last
    admitted one is rejected (the reason is returned); a stamp more than ``jump_ns`` before it is
    a time jump (the stream restarted, e.g. a bag replayed again) and starts a new sequence. The
    graph's entry node and the run's frame ledger apply the same gate, so every rejected frame is
    counted once, as rejected, and never answered with a pose.
    """

    def __init__(self, jump_ns: int = 10_000_000_000) -> None:
        if jump_ns <= 0:
            raise SyncError(f"jump_ns={jump_ns}; use a positive time-jump threshold")
        self.jump_ns = int(jump_ns)
        self.last_ns: int | None = None

    def admit(self, stamp_ns: int) -> str | None:
        """None when `stamp_ns` is admitted (and becomes the last), else why it is rejected."""
        stamp = int(stamp_ns)
        if stamp <= 0:
            return f"stamp {stamp} ns is not set (zero or negative)"
        last = self.last_ns
        if last is not None and stamp == last:
            return f"stamp {stamp} ns repeats the previous frame's"
        if last is not None and last - self.jump_ns <= stamp < last:
            return f"stamp {stamp} ns is {(last - stamp) / 1e6:.1f} ms before the previous frame's (out of order)"
        self.last_ns = stamp
        return None
