"""StampSynchronizer: stamp-ordered joins with bounded buffers, timeouts, stragglers and time jumps (no ROS)."""
from __future__ import annotations

import numpy as np
import pytest

from cyberloc_ros.sync import StampSynchronizer, SyncConfig, SyncError

KEYS = ("a", "b", "c")
S = 1_000_000_000


def sync(**kw: object) -> StampSynchronizer:
    return StampSynchronizer(SyncConfig(keys=KEYS, **kw))


def stamps(groups: list) -> list[int]:
    return [g.stamp_ns for g in groups]


def test_a_stamp_is_released_once_every_stream_contributed_whatever_the_arrival_order() -> None:
    s = sync()
    assert s.add("c", 5, "c5", 0) == []
    assert s.add("a", 5, "a5", 0) == []
    (g,) = s.add("b", 5, "b5", 0)
    assert g.stamp_ns == 5 and g.complete and g.reason == "complete"
    assert dict(g.items) == {"a": "a5", "b": "b5", "c": "c5"} and g.missing == ()
    assert s.pending == 0 and s.counts["complete"] == 1


def test_groups_complete_out_of_order_are_released_in_stamp_order() -> None:
    s = sync()
    s.add("a", 10, "a", 0)
    for k in KEYS:
        assert s.add(k, 20, k, 0) == []  # 20 is complete but waits behind 10
    s.add("b", 10, "b", 0)
    assert stamps(s.add("c", 10, "c", 0)) == [10, 20]


def test_beyond_capacity_the_oldest_stamp_is_released_incomplete_and_counted() -> None:
    s = sync(capacity=2, timeout_ns=None)
    s.add("a", 1, "a1", 0)
    s.add("a", 2, "a2", 0)
    (g,) = s.add("a", 3, "a3", 0)
    assert g.stamp_ns == 1 and g.reason == "overflow" and not g.complete and g.missing == ("b", "c")
    assert s.pending == 2 and s.counts["overflow"] == 1


def test_an_incomplete_stamp_times_out_from_its_first_item_and_frees_the_ones_behind_it() -> None:
    s = sync(timeout_ns=2 * S)
    s.add("a", 1, "a1", 0)
    s.add("b", 1, "b1", S)
    for k in KEYS:
        s.add(k, 2, k, S)
    assert s.poll(2 * S - 1) == []
    out = s.poll(2 * S)
    assert [(g.stamp_ns, g.reason) for g in out] == [(1, "timeout"), (2, "complete")]
    assert out[0].missing == ("c",)


def test_an_item_for_a_stamp_released_without_it_is_a_late_straggler_and_dropped() -> None:
    s = sync(timeout_ns=0)
    (g,) = s.add("a", 7, "a7", 0)
    assert g.reason == "timeout"
    assert s.add("b", 7, "b7", 1) == []
    assert s.counts["late"] == 1 and s.pending == 0
    assert s.counts["time_jumps"] == 0


def test_a_stamp_going_back_in_time_flushes_the_pending_groups_and_restarts() -> None:
    s = sync()
    for k in KEYS:
        s.add(k, 100, k, 0)
    s.add("a", 200, "a200", 0)  # pending, incomplete
    out = s.add("a", 50, "a50", 0)  # the input restarted before 100 (a already seen at 100)
    assert [(g.stamp_ns, g.reason) for g in out] == [(200, "jump")]
    assert s.counts["time_jumps"] == 1 and s.pending == 1
    s.add("b", 50, "b", 0)
    assert stamps(s.add("c", 50, "c", 0)) == [50]
    # A repeat of an already-released stamp with a key it had is a restart too, not a straggler.
    assert s.add("a", 50, "again", 0) == [] and s.counts["time_jumps"] == 2


def test_a_duplicate_item_replaces_the_earlier_one_and_is_counted() -> None:
    s = sync()
    s.add("a", 1, "old", 0)
    s.add("a", 1, "new", 0)
    s.add("b", 1, "b", 0)
    (g,) = s.add("c", 1, "c", 0)
    assert g.items["a"] == "new" and s.counts["duplicate"] == 1


def test_flush_releases_everything_pending_oldest_first() -> None:
    s = sync(timeout_ns=None)
    s.add("b", 3, "b3", 0)
    s.add("a", 2, "a2", 0)
    out = s.flush()
    assert [(g.stamp_ns, g.reason) for g in out] == [(2, "flush"), (3, "flush")]
    assert s.pending == 0


def test_memory_is_bounded() -> None:
    s = sync(timeout_ns=0, memory=3)
    for t in range(10):
        s.add("a", t, t, 0)
    assert len(s._released) == 3


def test_a_flood_of_stamps_on_one_stream_never_holds_more_than_capacity_frames_or_memory_stamps() -> None:
    # what another publisher can do to a node's synchroniser with well-formed tables: every stamp it sends
    # opens a frame, and only `capacity` of them (plus the one being added) are ever held
    rng = np.random.default_rng(3)
    s = StampSynchronizer(SyncConfig(keys=("a", "b"), capacity=10, timeout_ns=None, memory=64, ordered_streams=True))
    held = 0
    for k, t in enumerate(rng.integers(1, 2**62, 20_000)):
        s.add("a", int(t), bytes(16), k)
        held = max(held, s.pending)
    assert held <= 11 and len(s._released) <= 64 and len(s._latest) <= 2
    assert sum(s.counts[r] for r in ("overflow", "jump", "complete", "skipped")) >= 20_000 - 11


@pytest.mark.parametrize("kw", [dict(keys=()), dict(keys=("a", "a")), dict(keys=("a",), capacity=0),
                                dict(keys=("a",), timeout_ns=-1)])
def test_invalid_configurations_are_rejected(kw: dict) -> None:
    with pytest.raises(SyncError):
        SyncConfig(**kw)


def test_an_unknown_stream_is_rejected() -> None:
    with pytest.raises(SyncError, match="unknown stream"):
        sync().add("d", 1, None, 0)


def test_with_ordered_streams_a_stamp_every_missing_stream_has_passed_goes_out_at_once() -> None:
    # The frames an upstream process never saw (it was down): its streams resume at a later stamp.
    s = sync(timeout_ns=60 * S, ordered_streams=True)
    s.add("c", 1, "c1", 0)
    s.add("c", 2, "c2", 0)
    assert s.add("a", 3, "a3", S) == []  # b has not passed 1 yet: 1 still waits
    out = s.add("b", 3, "b3", S)
    assert [(g.stamp_ns, g.reason) for g in out] == [(1, "skipped"), (2, "skipped")]
    assert out[0].missing == ("a", "b") and s.counts["skipped"] == 2 and s.counts["timeout"] == 0
    assert stamps(s.add("c", 3, "c3", S)) == [3]
    assert s.add("a", 2, "a2", S) == [] and s.counts["late"] == 1  # a straggler after all: dropped


def test_with_ordered_streams_a_stamp_waits_for_a_stream_that_has_not_passed_it() -> None:
    s = sync(timeout_ns=60 * S, ordered_streams=True)
    for t in (1, 2):
        for k in ("a", "b"):
            s.add(k, t, k, 0)
    assert s.pending == 2  # c is only slow: it has delivered nothing yet
    out = s.add("c", 1, "c1", 0)
    assert [(g.stamp_ns, g.reason) for g in out] == [(1, "complete")]
    assert s.pending == 1  # c is at 1, not past 2
    assert stamps(s.add("c", 2, "c2", 0)) == [2] and s.counts["skipped"] == 0


def test_with_ordered_streams_a_time_jump_forgets_where_the_streams_were() -> None:
    s = sync(timeout_ns=60 * S, ordered_streams=True)
    for k in KEYS:
        s.add(k, 100, k, 0)
    s.add("a", 10, "a10", 0)  # the input restarted: b and c are not past 10
    assert s.pending == 1 and s.counts["time_jumps"] == 1 and s.counts["skipped"] == 0
