"""The fault injector's timeline and injections without a graph: outstanding keyframes and recovery times."""
from __future__ import annotations

import threading

import pytest

from cyberloc_ros.bench.injection import Injection, InjectionError
from cyberloc_ros.bench.timeline import RunTimeline

S = 1_000_000_000


def _timeline() -> RunTimeline:
    tl = RunTimeline()
    tl.node_pid("cyberloc_retrieval", "100", 0.5)
    tl.keyframe_asked(1 * S, 1.0)
    tl.keyframe_answered(1 * S, 1.6)
    for k, t in enumerate((1.7, 1.8, 1.9), start=1):
        tl.pose(k * S, t)
        tl.frame_done(k * S, t)
    tl.keyframe_asked(4 * S, 2.0)  # outstanding when the retrieval process dies at 2.05
    tl.node_pid("cyberloc_retrieval", "100", 2.02)
    tl.node_pid("cyberloc_retrieval", "231", 6.5)  # the restarted process reports
    tl.pose(2 * S, 7.0)  # a backfill of an old frame: not a new frame
    tl.keyframe_asked(9 * S, 8.0)
    tl.keyframe_answered(9 * S, 8.7)
    tl.pose(9 * S, 8.8)
    return tl


def test_a_keyframe_asked_and_not_yet_answered_is_outstanding_only_until_its_result_comes() -> None:
    tl = _timeline()
    assert tl.outstanding(0.9) == []
    assert tl.outstanding(1.2) == [1 * S]
    assert tl.outstanding(1.6) == []  # answered at that very instant
    assert tl.outstanding(2.05) == [4 * S]
    assert tl.outstanding(9.0) == [4 * S]  # never answered: the request died with the process
    assert tl.frames_done_by(1.85) == 2


def test_recovery_counts_from_the_fault_to_the_first_new_frame_the_new_process_and_a_fresh_keyframe() -> None:
    rec = _timeline().recovery(2.05, node="cyberloc_retrieval")
    assert rec.next_pose_s == pytest.approx(8.8 - 2.05)  # the backfilled old frame at 7.0 does not count
    assert rec.next_pose_stamp_ns == 9 * S
    assert rec.node_back_s == pytest.approx(6.5 - 2.05)  # the same pid after the fault is not a new process
    assert rec.next_keyframe_result_s == pytest.approx(8.7 - 2.05)  # frame 4's request was never answered
    assert (rec.poses_before, rec.poses_after) == (3, 1)


def test_frames_behind_the_faulted_node_coming_out_downstream_are_not_a_recovery() -> None:
    tl = RunTimeline()
    tl.pose(1 * S, 1.0)
    tl.pose(2 * S, 2.5)  # frame 2 was already past the killed pnp node (at frame 3) when it died at 2.0
    tl.pose(5 * S, 9.0)  # the first frame through the restarted node
    assert tl.recovery(2.0).next_pose_stamp_ns == 2 * S
    rec = tl.recovery(2.0, after_stamp_ns=3 * S)
    assert rec.next_pose_stamp_ns == 5 * S and rec.next_pose_s == pytest.approx(7.0) and rec.poses_after == 1


def test_a_frame_that_entered_the_graph_before_the_fault_is_not_a_recovery_where_images_were_seen() -> None:
    tl = RunTimeline()
    for k, t in ((1, 0.5), (2, 1.5), (3, 4.0)):
        tl.image(k * S, t)
    tl.pose(1 * S, 1.0)
    tl.pose(2 * S, 3.0)  # its image went in at 1.5, before the consensus node died at 2.0
    tl.pose(3 * S, 4.5)
    rec = tl.recovery(2.0)
    assert rec.next_pose_stamp_ns == 3 * S and rec.next_pose_s == pytest.approx(2.5)


def test_a_graph_that_never_recovers_reports_none_rather_than_a_time() -> None:
    tl = RunTimeline()
    tl.node_pid("cyberloc_pnp", "7", 0.1)
    tl.pose(1 * S, 0.5)
    rec = tl.recovery(1.0, node="cyberloc_pnp")
    assert rec.next_pose_s is None and rec.node_back_s is None and rec.next_keyframe_result_s is None
    assert rec.poses_after == 0 and tl.pid_at("cyberloc_pnp", 2.0) == "7"


def test_the_timeline_takes_events_from_several_threads_without_losing_any() -> None:
    tl = RunTimeline()

    def feed(base: int) -> None:
        for k in range(500):
            tl.pose(base + k, float(k))
            tl.keyframe_asked(base + k, float(k))

    threads = [threading.Thread(target=feed, args=(i * 10_000,)) for i in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert len(tl.poses) == 2000 and len(tl.keyframes_asked) == 2000


def test_injections_name_the_bad_action_event_or_stall() -> None:
    with pytest.raises(InjectionError, match="action 'pause'"):
        Injection(action="pause", target="pnp")
    with pytest.raises(InjectionError, match="event 'pose'"):
        Injection(action="kill", target="pnp", on="pose")
    with pytest.raises(InjectionError, match="stall_s=0"):
        Injection(action="stall", target="replay", stall_s=0)
    assert Injection(action="kill", target="refiner", on="done").module == "cyberloc_ros.nodes.refiner"


def test_the_bench_command_offers_exactly_the_fault_groups_of_the_matrix() -> None:
    from cyberloc_ros.bench.faults import GROUPS
    from cyberloc_ros.commands.bench import FAULT_GROUPS

    assert FAULT_GROUPS == GROUPS
