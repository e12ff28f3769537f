"""A query drive without GNSS (no ground truth, no geodetic anchor) flows through the whole pipeline.

The tiny scene's query recording is copied without its GNSS (header-only GNSSPoses.txt, no NMEA,
identity GNSS transforms) and converted. The localizer never reads the query's ground truth, so the
blind bag must get the poses of the same query with GNSS; its ground truth comes back as a separate
ground-truth-only folder converted with --no-images, which `cyberloc evaluate` scores against.
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from blindtools import make_blind_recording
from cyberloc_ros.cli import main
from cyberloc_ros.datasets.convert import ConvertConfig, convert_recording
from cyberloc_ros.evaluation import read_tum
from cyberloc_ros.geometry import GeodeticAnchor
from cyberloc_ros.session import SessionError, load_session

# Two runs of the batch pipeline on one bag differ by up to ~3e-8 (threaded floating-point
# reductions); a pose that depended on the ground truth in any way would differ by far more.
SAME_POSE_ATOL = 1e-6
# poses.tum stores translations with 6 decimals: one unit of the last digit, plus that noise.
SAME_TUM_ATOL = 2e-6


@pytest.fixture(scope="module")
def blind(synthetic_tiny: dict[str, Any], tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The tiny query converted without its GNSS, and its ground truth as a ground-truth-only bag."""
    root = tmp_path_factory.mktemp("blind_query")
    scene, name = synthetic_tiny["scene_dir"], synthetic_tiny["query"]
    recording = make_blind_recording(scene / name, root / "recordings" / name)
    bag = root / "bags" / name
    convert_recording(recording, scene / "calibration", bag, ConvertConfig(progress=False))
    truth = root / "ground_truth" / name
    truth.mkdir(parents=True)
    for f in ("times.txt", "GNSSPoses.txt", "Transformations.txt"):
        shutil.copy(scene / name / f, truth / f)
    gt_bag = root / "bags" / f"{name}_ground_truth"
    convert_recording(truth, None, gt_bag, ConvertConfig(progress=False, images=False))
    return {"recording": recording, "bag": bag, "gt_bag": gt_bag, "gnss_bag": synthetic_tiny["bags"][name],
            "root": root}


@pytest.fixture(scope="module")
def batch_runs(blind: dict[str, Path], tiny_maps: dict[str, Path]) -> dict[str, Any]:
    """The offline batch pipeline on the blind bag and on the same query with GNSS, as run directories."""
    from cyberloc_ros.commands.evaluate import write_run
    from cyberloc_ros.pipeline import BatchConfig, run_batch

    out: dict[str, Any] = {}
    for kind in ("bag", "gnss_bag"):
        res = run_batch(list(tiny_maps.values()), blind[kind], BatchConfig(every=4, progress=False))
        run_dir = blind["root"] / "runs" / kind
        write_run(run_dir, res)
        out[kind] = (res, run_dir)
    return out


def _one_error_line(err: str, command: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"cyberloc {command}: error: "), err
    assert "Traceback" not in err
    return lines[0]


def test_a_blind_query_bag_loads_without_ground_truth_or_anchor_and_with_every_sensor_frame(
        blind: dict[str, Path]) -> None:
    s = load_session(blind["bag"])
    with_gnss = load_session(blind["gnss_bag"])
    assert s.anchor is None and s.map_from_cam0_gt == {} and not s.has_ground_truth
    assert with_gnss.has_ground_truth and with_gnss.anchor is not None
    np.testing.assert_array_equal(s.frame_ns, with_gnss.frame_ns)
    assert s.rig == with_gnss.rig and s.odom_from_cam0.keys() == with_gnss.odom_from_cam0.keys()
    for ns in s.frame_ns[::7]:
        np.testing.assert_array_equal(s.images0[int(ns)], with_gnss.images0[int(ns)])
    for ns, pose in s.odom_from_cam0.items():
        np.testing.assert_array_equal(pose, with_gnss.odom_from_cam0[ns])
    # An anchor asked for is the session's map frame; there is still no ground truth in it.
    given = GeodeticAnchor(lat_deg=48.1, lon_deg=11.5, height_m=500.0)
    s = load_session(blind["bag"], images=False, anchor=given)
    assert s.anchor == given and s.map_from_cam0_gt == {}


def test_a_ground_truth_only_bag_loads_without_camera_info(blind: dict[str, Path]) -> None:
    s = load_session(blind["gt_bag"], images=False)
    with_gnss = load_session(blind["gnss_bag"], images=False)
    assert s.rig is None and s.odom_from_cam0 == {}
    assert s.anchor == with_gnss.anchor and s.map_from_cam0_gt.keys() == with_gnss.map_from_cam0_gt.keys()
    for ns, pose in s.map_from_cam0_gt.items():
        np.testing.assert_array_equal(pose, with_gnss.map_from_cam0_gt[ns])


def test_ground_truth_without_an_anchor_in_the_bag_is_an_error_naming_the_bag(blind: dict[str, Path],
                                                                              tmp_path: Path) -> None:
    bag = tmp_path / "stripped"
    shutil.copytree(blind["gt_bag"], bag)
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())
    del meta["rosbag2_bagfile_information"]["custom_data"]["cyberloc.geodetic_anchor"]
    (bag / "metadata.yaml").write_text(yaml.safe_dump(meta))
    with pytest.raises(SessionError, match=rf"bag {bag} has \d+ /ground_truth/pose poses but no "
                                           r"cyberloc.geodetic_anchor"):
        load_session(bag, images=False)
    assert load_session(bag, images=False, ground_truth=False).map_from_cam0_gt == {}


def test_mapping_refuses_a_blind_bag_because_a_map_needs_ground_truth(blind: dict[str, Path], tmp_path: Path,
                                                                      capsys: pytest.CaptureFixture[str]) -> None:
    from cyberloc_ros.mapping import MappingConfig, MappingError, build_map

    with pytest.raises(MappingError, match=r"has no ground-truth poses on /ground_truth/pose .* a map needs them"):
        build_map(load_session(blind["bag"]), tmp_path / "map", MappingConfig(progress=False, workers=1))
    assert not (tmp_path / "map").exists()
    assert main(["map", str(blind["bag"]), "--out", str(tmp_path / "map"), "--quiet"]) == 2
    assert str(blind["bag"]) in _one_error_line(capsys.readouterr().err, "map")


def test_the_batch_pipeline_gives_a_blind_query_the_poses_of_the_same_query_with_gnss(
        batch_runs: dict[str, Any]) -> None:
    blind_res, gnss_res = batch_runs["bag"][0], batch_runs["gnss_bag"][0]
    assert blind_res.stamps == gnss_res.stamps and blind_res.map_ids == gnss_res.map_ids
    for method in (*blind_res.map_ids, "consensus", "PGBA"):
        got, want = blind_res.poses_of(method), gnss_res.poses_of(method)
        assert got.keys() == want.keys(), method
        for ns in got:
            np.testing.assert_allclose(got[ns], want[ns], rtol=0, atol=SAME_POSE_ATOL, err_msg=f"{method} {ns}")
    assert len(blind_res.poses_of("PGBA")) >= len(blind_res.stamps) - 1 >= 6


def test_evaluate_scores_a_blind_run_against_the_ground_truth_only_bag(batch_runs: dict[str, Any],
                                                                       blind: dict[str, Path]) -> None:
    run_dir = batch_runs["bag"][1]
    assert main(["evaluate", str(run_dir), "--ground-truth", str(blind["gt_bag"])]) == 0
    from_gt_bag = json.loads((run_dir / "evaluation.json").read_text())
    assert main(["evaluate", str(run_dir), "--ground-truth", str(blind["gnss_bag"])]) == 0
    from_query_bag = json.loads((run_dir / "evaluation.json").read_text())
    assert from_gt_bag == from_query_bag
    final = from_gt_bag["methods"]["final"]
    assert from_gt_bag["evaluated_frames"] >= 2 and final["recall"]["0.5m"] == 1.0, final


def test_evaluate_against_a_bag_without_ground_truth_exits_2_with_one_line_naming_bag_and_fix(
        batch_runs: dict[str, Any], blind: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    run_dir = batch_runs["gnss_bag"][1]
    (run_dir / "evaluation.json").unlink(missing_ok=True)
    assert main(["evaluate", str(run_dir), "--ground-truth", str(blind["bag"])]) == 2
    line = _one_error_line(capsys.readouterr().err, "evaluate")
    assert f"bag {blind['bag']} has no ground truth" in line and "nothing to score" in line
    assert "pass --ground-truth a bag converted from this query's recording with its GNSSPoses.txt" in line
    assert not (run_dir / "evaluation.json").exists()


def test_evaluate_exits_2_when_none_of_the_runs_frames_has_ground_truth(
        batch_runs: dict[str, Any], synthetic_tiny: dict[str, Any], capsys: pytest.CaptureFixture[str]) -> None:
    run_dir = batch_runs["gnss_bag"][1]
    other = synthetic_tiny["bags"][synthetic_tiny["references"][0]]  # another session: no common stamp
    assert main(["evaluate", str(run_dir), "--ground-truth", str(other)]) == 2
    line = _one_error_line(capsys.readouterr().err, "evaluate")
    assert f"none of the {len(batch_runs['gnss_bag'][0].stamps)} frames of {run_dir}" in line
    assert f"has a ground-truth pose in {other}" in line and "pass --ground-truth the ground-truth bag" in line


def test_export_mlad_works_for_a_run_of_a_blind_query(batch_runs: dict[str, Any], blind: dict[str, Path],
                                                      synthetic_tiny: dict[str, Any], tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    run_dir = batch_runs["bag"][1]
    ref_bag = synthetic_tiny["bags"][synthetic_tiny["references"][0]]
    ref_frames = sorted(load_session(ref_bag, images=False).map_from_cam0_gt)
    # the query frames with a pose in the run and a ground-truth keyframe (only those can be scored)
    truth = load_session(blind["gt_bag"], images=False).map_from_cam0_gt
    query_frames = sorted(set(read_tum(run_dir / "poses.tum")) & set(truth))
    pairs = [(ref_frames[i % len(ref_frames)], q) for i, q in enumerate(query_frames)]
    (tmp_path / "pairs.txt").write_text("".join(f"{r} {q}\n" for r, q in pairs))
    args = ["export-mlad", str(run_dir), "--pairs", str(tmp_path / "pairs.txt"), "--reference", str(ref_bag),
            "--out", str(tmp_path / "submission.txt")]
    assert main(args) == 0
    assert len((tmp_path / "submission.txt").read_text().splitlines()) == len(pairs) >= 2
    capsys.readouterr()
    assert main([*args, "--ground-truth", str(blind["gt_bag"])]) == 0
    metric = json.loads(capsys.readouterr().out.splitlines()[-1])
    assert metric["pairs_scored"] == len(pairs) and metric["recall"]["0.5m"] == 1.0
    assert main([*args, "--ground-truth", str(blind["bag"])]) == 2
    line = _one_error_line(capsys.readouterr().err, "export-mlad")
    assert f"bag {blind['bag']} has no ground truth" in line
    assert main([*args[:5], str(blind["bag"]), *args[6:]]) == 2  # a blind bag as the reference
    assert "reference bag" in _one_error_line(capsys.readouterr().err, "export-mlad")


@pytest.mark.ros
def test_the_node_graph_at_rate_0_gives_a_blind_query_the_poses_of_the_same_query_with_gnss(
        blind: dict[str, Path], tiny_maps: dict[str, Path], tmp_path: Path) -> None:
    poses = {}
    for kind in ("bag", "gnss_bag"):
        run = tmp_path / kind
        assert main(["localize", "--maps", *map(str, tiny_maps.values()), "--bag", str(blind[kind]),
                     "--out", str(run), "--single-process", "--rate", "0", "--every", "3"]) == 0
        report = json.loads((run / "report.json").read_text())
        assert report["reads_query_ground_truth"] is False and report["frames_lost"] == 0
        assert report["frames_localized"] >= report["frames_received"] - 1 >= 8
        poses[kind] = read_tum(run / "poses.tum")
    assert poses["bag"].keys() == poses["gnss_bag"].keys()
    for ns, pose in poses["bag"].items():
        np.testing.assert_allclose(pose, poses["gnss_bag"][ns], rtol=0, atol=SAME_TUM_ATOL, err_msg=str(ns))
