"""`cyberloc demo` runs the node graph at the recorded rate and counts every ground-truth frame."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

pytestmark = pytest.mark.ros


def _reuse_tiny_data(data: Path, synthetic_tiny: dict[str, Any], tiny_maps: dict[str, Path]) -> None:
    """Lay the session's tiny scene, bags and maps out as `bench.data.prepare_synthetic` keeps them, so the
    demo reuses them instead of rendering and mapping again (it checks seed, frame count and map kinds)."""
    (data / "bags" / "tiny").mkdir(parents=True)
    (data / "maps" / "tiny").mkdir(parents=True)
    (data / "scene_tiny").symlink_to(synthetic_tiny["scene_dir"])
    for name, bag in synthetic_tiny["bags"].items():
        (data / "bags" / "tiny" / name).symlink_to(bag)
    for name, m in tiny_maps.items():
        (data / "maps" / "tiny" / name).symlink_to(m)


def test_the_demo_replays_the_query_through_the_graph_and_counts_dropped_frames_as_misses_of_all_frames(
        synthetic_tiny: dict[str, Any], tiny_maps: dict[str, Path], tmp_path: Path) -> None:
    from cyberloc_ros.bagio import bag_summary

    _reuse_tiny_data(tmp_path / "data", synthetic_tiny, tiny_maps)
    out = subprocess.run([sys.executable, "-m", "cyberloc_ros.cli", "demo", "--preset", "tiny", "--out", str(tmp_path),
                          "--isolated"],
                         capture_output=True, text=True, timeout=600, env=dict(os.environ))
    assert out.returncode == 0, out.stdout + out.stderr
    assert "synthetic scene: reusing" in out.stdout and "maps: 3 reference sessions mapped" in out.stdout
    assert "ROS domain 2" in out.stdout and "(private (--isolated)" in out.stdout  # 200..232
    assert "frames" in out.stdout and "poses/s" in out.stdout and "latest error" in out.stdout  # progress lines
    run = tmp_path / "run"
    report = json.loads((run / "report.json").read_text())
    assert report["rate"] == 1.0 and report["mode"] == "multi-process"
    images = next(t.count for t in bag_summary(synthetic_tiny["bags"][synthetic_tiny["query"]]).topics
                  if t.name == "/cam0/image_rect")
    assert report["frames_published"] + report["frames_dropped"] == images
    ev = json.loads((run / "evaluation.json").read_text())
    gt_frames = ev["ground_truth_frames"]
    assert ev["streamed_all_frames"]["frames"] == gt_frames >= ev["streamed"]["frames"] == ev["evaluated_frames"]
    for th, given in ev["streamed"]["recall"].items():
        # the same poses over more frames: a frame the graph was never given counts as a miss
        assert ev["streamed_all_frames"]["recall"][th] == pytest.approx(given * ev["evaluated_frames"] / gt_frames)
    assert ev["streamed"]["recall"]["0.5m"] >= 0.9, ev["streamed"]
    assert "batch" not in ev  # only with --with-batch
    tables = (run / "tables.md").read_text()
    assert f"streamed, of all frames ({gt_frames})" in tables and tables in out.stdout
    for name in ("poses.tum", "trajectory.png", "errors.png", "recording/recording.mcap"):
        assert (run / name).is_file(), name
