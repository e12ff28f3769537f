"""Graph-level reliability: a killed node is restarted and its gap accounted; reruns give identical poses.

The matrix itself (every bad input, every node, 2x/4x overload) is `cyberloc bench faults`; these
are its two graph scenarios on a short window of the tiny scene.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from cyberloc_ros.bench.faults import bag_scenarios, run_bag_scenario, run_determinism_row, run_kill_row

pytestmark = [pytest.mark.ros, pytest.mark.slow]


def test_a_sigkilled_pnp_node_is_restarted_and_every_frame_is_accounted_for(
        synthetic_tiny: dict[str, Any], tiny_maps: dict[str, Path], tmp_path: Path) -> None:
    row = run_kill_row("pnp", synthetic_tiny["bags"][synthetic_tiny["query"]], list(tiny_maps.values()), tmp_path,
                       frames=20, after_s=4.0)  # mid-run: the tracked graph takes 20 frames in about 10 s
    assert row.details["restarted"], row.observed
    assert row.details["other_restarts"] == []
    assert row.silent_losses == 0 and row.fabricated == 0, row.observed
    assert row.accounted == row.frames_in == 20
    assert row.details["localized_after_restart"] > 0, row.observed


def test_two_rate_zero_runs_of_one_bag_write_byte_identical_poses(
        synthetic_tiny: dict[str, Any], tiny_maps: dict[str, Path], tmp_path: Path) -> None:
    row = run_determinism_row(synthetic_tiny["bags"][synthetic_tiny["query"]], list(tiny_maps.values()), tmp_path,
                              frames=6)
    assert row.details["sha256"][0] is not None
    assert row.details["sha256"][0] == row.details["sha256"][1], row.observed


def test_zero_stamped_frames_are_rejected_counted_and_never_posed_while_the_rest_localize(
        synthetic_tiny: dict[str, Any], tiny_maps: dict[str, Path], tmp_path: Path) -> None:
    sc = next(s for s in bag_scenarios() if s.name == "stamps: zero")
    row = run_bag_scenario(sc, synthetic_tiny["bags"][synthetic_tiny["query"]], list(tiny_maps.values()), tmp_path)
    assert row.details["rejected"] == 2 and row.accounted == row.frames_in, row.observed
    assert row.fabricated == 0 and row.details["poses_for_bad_frames"] == []
    assert row.poses_out >= row.frames_in - 2 - 1, row.observed
