"""End to end: `cyberloc localize` runs the node graph on a replayed query bag; poses are accurate."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cyberloc_ros.evaluation import evaluate_poses, read_tum
from cyberloc_ros.geometry import GeodeticAnchor
from cyberloc_ros.session import load_session
from cyberloc_ros.tracking import TrackingConfig

pytestmark = pytest.mark.ros


def _ground_truth(bag: Path, run_dir: Path) -> dict[int, np.ndarray]:
    anchor = GeodeticAnchor.from_dict(json.loads((run_dir / "report.json").read_text())["geodetic_anchor"])
    return load_session(bag, images=False, anchor=anchor).map_from_cam0_gt


@pytest.mark.parametrize("mode", ["tracking", "no-tracking", "cam0-only-keyframes"])
def test_single_process_graph_localizes_every_frame_of_the_tiny_scene(synthetic_tiny: dict[str, Any],
                                                                    tiny_maps: dict[str, Path],
                                                                    tmp_path: Path, mode: str) -> None:
    from cyberloc_ros.cli import main

    bag = synthetic_tiny["bags"][synthetic_tiny["query"]]
    run = tmp_path / "run"
    code = main(["localize", "--maps", *map(str, tiny_maps.values()), "--bag", str(bag), "--out", str(run),
                 "--single-process", "--isolated", *{"tracking": [], "no-tracking": ["--no-tracking"],
                                       "cam0-only-keyframes": ["--keyframe-cameras", "cam0"]}[mode]])
    assert code == 0
    report = json.loads((run / "report.json").read_text())
    if mode != "no-tracking":  # keyframes fully localized, every other frame tracked (wait mode at --rate 0)
        pnp = report["diagnostics"]["cyberloc_pnp"]
        cam0_only = mode == "cam0-only-keyframes"
        defaults = TrackingConfig()
        assert report["tracking"] == {"keyframe_interval_s": defaults.keyframe_interval_s, "keyframe_wait": True,
                                      "keyframe_cameras": "cam0" if cam0_only else "stereo",
                                      "keyframe_distance_m": defaults.keyframe_distance_m,
                                      "keyframe_rotation_deg": defaults.keyframe_rotation_deg,
                                      "keyframe_min_track_fraction": defaults.keyframe_min_track_fraction}
        assert 0 < int(pnp["keyframes_done"]) == int(pnp["keyframes_asked"]) < report["frames_received"] / 2
        assert int(pnp.get("keyframe_timeouts", 0)) == 0
        # in that mode every keyframe is matched with cam0 only
        mono = int(report["diagnostics"]["cyberloc_matcher"].get("keyframes_cam0_only", 0))
        assert mono == (int(pnp["keyframes_done"]) if cam0_only else 0)
    else:
        assert report["tracking"] is None
    assert report["frames_published"] == report["frames_received"] > 20
    assert report["frames_lost"] == 0
    assert report["frames_localized"] + report["frames_failed"] == report["frames_received"]
    assert report["reads_query_ground_truth"] is False
    assert np.asarray(report["ecef_from_map"]).shape == (4, 4)
    rec = evaluate_poses("graph", read_tum(run / "poses.tum"), _ground_truth(bag, run))
    assert rec.recall[0.1] >= 0.9 and rec.recall[0.5] >= 0.99, rec.to_dict()
    if mode == "tracking":
        _assert_equals_the_batch_pipeline(report, run, list(tiny_maps.values()), bag)


def _assert_equals_the_batch_pipeline(report: dict[str, Any], run: Path, maps: list[Path], bag: Path) -> None:
    """`--rate 0` in the graph is the batch pipeline in tracked mode (one keyframe state machine, fed the same
    events): the same keyframes for the same reasons, and the same streamed poses."""
    from cyberloc_ros.pipeline import BatchConfig, localize_sequence, stream_poses
    from cyberloc_ros.tracking import with_keyframe_policy

    received = tuple(sorted(int(f["stamp_ns"]) for f in report["frames"]))
    cfg = BatchConfig(stamps=received, progress=False, merged_baseline=False, variants=("PGBA",),
                      tracking=with_keyframe_policy(TrackingConfig(), report["tracking"]))
    res = localize_sequence(maps, bag, cfg)
    pnp = report["diagnostics"]["cyberloc_pnp"]
    assert int(pnp["keyframes_asked"]) == len(res.keyframes) >= 2
    for reason in {r for _, r in res.keyframes}:
        assert int(pnp[f"keyframes_for_{reason}"]) == sum(1 for _, r in res.keyframes if r == reason), reason
    graph = read_tum(run / "poses.tum")
    batch = stream_poses(res, cfg)
    assert set(graph) == set(batch)
    # Not bit-identical: poses cross the topics as quaternions (float64 round trip), and a last-digit change of
    # a keyframe pose can move a patch alignment or a RANSAC tie, a fraction of a millimetre per frame.
    gaps = np.array([float(np.linalg.norm(graph[k][:3, 3] - batch[k][:3, 3])) for k in batch])
    assert gaps.max() < 0.01 and np.median(gaps) < 0.002, gaps


def test_multi_process_graph_smoke_run_with_every_third_frame(synthetic_tiny: dict[str, Any],
                                                             tiny_maps: dict[str, Path], tmp_path: Path) -> None:
    bag = synthetic_tiny["bags"][synthetic_tiny["query"]]
    run = tmp_path / "run"
    out = subprocess.run([sys.executable, "-m", "cyberloc_ros.cli", "localize", "--maps",
                          *map(str, tiny_maps.values()), "--bag", str(bag), "--out", str(run), "--every", "3",
                          "--isolated"],
                         capture_output=True, text=True, timeout=600, env=dict(os.environ))
    assert out.returncode == 0, out.stdout + out.stderr
    report = json.loads((run / "report.json").read_text())
    assert report["mode"] == "multi-process" and report["restarts"] == []
    from cyberloc_ros.bagio import bag_summary

    images = next(t.count for t in bag_summary(bag).topics if t.name == "/cam0/image_rect")
    assert report["frames_received"] == report["frames_published"] == len(range(0, images, 3))
    assert report["frames_lost"] == 0 and report["frames_localized"] >= report["frames_received"] - 1
    assert set(report["peak_rss_mb"]) >= {"retrieval", "matcher", "pnp", "consensus", "refiner", "total"}
    for name in ("retrieval", "matcher", "pnp", "consensus", "refiner", "replay"):
        assert (run / "logs" / f"{name}.log").is_file()
