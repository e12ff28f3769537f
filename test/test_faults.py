"""Graph-level reliability in the default test run: one row of `cyberloc bench faults` per failure class.

Bad bag, bad map (refused before anything starts), bad frame, bad stamp, bad odometry (the graph
goes on and accounts for every frame), a node killed while a keyframe is outstanding (restarted,
recovers) and determinism (two --rate 0 runs, identical poses), each a real ``cyberloc localize``
run in a private domain on the tiny scene. The whole matrix, at the recorded rate too, is
``cyberloc bench faults``.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from cyberloc_ros.bench.faults import (
    bag_scenarios,
    run_bag_scenario,
    run_determinism_row,
    run_kill_row,
    run_refusal_rows,
)

pytestmark = [pytest.mark.ros]


@pytest.fixture(scope="module")
def query(synthetic_tiny: dict[str, Any]) -> Path:
    """The tiny scene's query bag."""
    return synthetic_tiny["bags"][synthetic_tiny["query"]]


@pytest.fixture(scope="module")
def maps(tiny_maps: dict[str, Path]) -> list[Path]:
    """The tiny scene's three maps."""
    return list(tiny_maps.values())


def _scenario(name: str) -> Any:
    return next(s for s in bag_scenarios() if s.name == name)


def test_a_truncated_bag_and_a_corrupted_map_are_refused_by_name_before_any_node_starts(
        query: Path, maps: list[Path], tmp_path: Path) -> None:
    rows = run_refusal_rows(query, maps, tmp_path, only=("bag: truncated storage file",
                                                         "map: array bytes flipped (same size)"))
    assert [r.scenario for r in rows] == ["bag: truncated storage file", "map: array bytes flipped (same size)"]
    for row in rows:
        assert row.details["exit_code"] == 2, row.observed
        assert row.details["names_file"] and not row.details["graph_started"], row.observed
        assert row.poses_out == 0 and row.ok


def test_undecodable_images_fail_their_frames_with_a_diagnostic_and_the_frames_after_them_localize(
        query: Path, maps: list[Path], tmp_path: Path) -> None:
    row = run_bag_scenario(_scenario("image: undecodable CDR (truncated message)"), query, maps, tmp_path)
    assert row.accounted == row.frames_in == 8 and row.silent_losses == 0 and row.fabricated == 0, row.observed
    # each bad image refused by name at the graph's entry, before it can become a frame
    assert row.details["counters"].get("pnp.rejected_cam0_image_rect_cdr", 0) >= 2, row.observed
    assert row.details["posed_from_resume_frame"] >= 2, row.observed
    assert row.ok


def test_zero_stamped_frames_are_rejected_counted_and_never_posed_while_the_rest_localize(
        query: Path, maps: list[Path], tmp_path: Path) -> None:
    row = run_bag_scenario(_scenario("stamps: zero"), query, maps, tmp_path)
    assert row.details["rejected"] == 2 and row.accounted == row.frames_in, row.observed
    assert row.fabricated == 0 and row.details["poses_for_bad_frames"] == []
    assert row.poses_out >= row.frames_in - 2 - 1, row.observed
    assert row.ok


def test_odometry_with_a_nan_quaternion_is_rejected_with_a_diagnostic_and_every_frame_still_localizes(
        query: Path, maps: list[Path], tmp_path: Path) -> None:
    row = run_bag_scenario(_scenario("odometry: NaN quaternion"), query, maps, tmp_path)
    assert row.accounted == row.frames_in == 8 and row.fabricated == 0, row.observed
    assert row.details["counters"].get("pnp.rejected_slam_odometry_pose", 0) >= 2, row.details["counters"]
    assert row.poses_out >= 6 and row.ok, row.observed


def test_a_pnp_node_killed_while_a_keyframe_is_outstanding_is_restarted_and_the_graph_recovers(
        query: Path, maps: list[Path], tmp_path: Path) -> None:
    row = run_kill_row("pnp", query, maps, tmp_path, rate=0.0, stall_timeout_s=8.0)
    kill = row.details["injection"]
    assert kill["fired"] and kill["error"] is None, row.observed
    assert row.details["triggering_keyframe_outstanding"], row.observed  # the kill landed mid-keyframe
    assert row.details["restarted"] and row.details["other_restarts"] == [], row.observed
    assert row.silent_losses == 0 and row.fabricated == 0 and row.accounted == row.frames_in == 31, row.observed
    rec = row.details["recovery"]
    assert rec["node_back_s"] is not None and rec["next_pose_s"] is not None, row.observed
    assert rec["next_keyframe_result_s"] is not None, row.observed  # a keyframe asked after the restart answered
    assert row.ok


def test_two_rate_zero_runs_of_one_bag_write_byte_identical_poses(
        query: Path, maps: list[Path], tmp_path: Path) -> None:
    row = run_determinism_row(query, maps, tmp_path, frames=6)
    assert row.details["sha256"][0] is not None
    assert row.details["sha256"][0] == row.details["sha256"][1], row.observed
    assert row.ok


@pytest.mark.slow
def test_a_retrieval_node_killed_at_the_recorded_rate_while_a_keyframe_is_outstanding_recovers(
        query: Path, maps: list[Path], tmp_path: Path) -> None:
    row = run_kill_row("retrieval", query, maps, tmp_path, rate=1.0)
    assert row.details["triggering_keyframe_outstanding"] and row.details["restarted"], row.observed
    assert row.silent_losses == 0 and row.fabricated == 0, row.observed
    assert row.details["recovery"]["next_keyframe_result_s"] is not None and row.ok, row.observed
