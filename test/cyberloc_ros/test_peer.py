"""The hloc-style pycolmap peer of `cyberloc bench peer`, on the tiny synthetic scene with exact geometry."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cyberloc_ros.bench.peer import (
    GRAPH_ROW,
    PeerConfig,
    PeerError,
    epipolar_inliers,
    format_markdown,
    graph_row,
    pose_proximity_pairs,
    run_peer,
    run_peer_benchmark,
)
from cyberloc_ros.evaluation import write_tum
from cyberloc_ros.geometry import invert_transform, make_transform
from cyberloc_ros.session import load_session

import pycolmap  # pinned in requirements.lock: a missing install must fail, not skip


def _references(tiny: dict[str, Any]) -> list[Path]:
    return [tiny["bags"][n] for n in tiny["references"]]


@pytest.fixture(scope="module")
def peer_run(synthetic_tiny: dict[str, Any], tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """One peer benchmark (no graph) of the tiny query against the three tiny references."""
    out = tmp_path_factory.mktemp("peer")
    result = run_peer_benchmark(_references(synthetic_tiny), synthetic_tiny["bags"][synthetic_tiny["query"]], out,
                                graph=False, config=PeerConfig(), echo=None)
    return {"result": result, "out": out}


def test_the_peer_localizes_the_tiny_query_within_half_a_metre_with_both_retrievals(peer_run: dict[str, Any]) -> None:
    rows = peer_run["result"]["rows"]
    assert set(rows) == {"peer (VLAD)", "peer (oracle top-10)"}
    for name, r in rows.items():
        assert r["frames"] == peer_run["result"]["frames"] >= 10
        # Measured: every one of the 11 ground-truth frames within 0.5 m (median 5-6 mm) with either
        # retrieval. 80 % leaves room for two frames to fail on another COLMAP build; a wrong frame
        # convention or pixel convention fails every frame by metres (or by far more than 5 cm at the median).
        assert r["recall"]["0.5m"] >= 0.8, name
        assert r["translation_error_m"]["median"] < 0.05, name
        assert r["seconds_per_frame"]["wall"] > 0 and r["seconds_per_frame"]["cpu"] > 0


def test_the_oracle_retrieves_the_ten_reference_images_nearest_the_true_position(
        peer_run: dict[str, Any], synthetic_tiny: dict[str, Any]) -> None:
    peer = peer_run["result"]["peer"]
    refs = _references(synthetic_tiny)
    anchor = load_session(refs[0], images=False).anchor
    # The truth of every reference keyframe and of the query, read again here in the first reference's frame.
    names, centres = [], []
    for bag in refs:
        s = load_session(bag, images=False, anchor=anchor)
        for ns, t in sorted(s.map_from_cam0_gt.items()):
            names.append(f"{s.name}/{ns}")
            centres.append(t[:3, 3])
    centres_a = np.array(centres)
    gt = load_session(synthetic_tiny["bags"][synthetic_tiny["query"]], images=False, anchor=anchor).map_from_cam0_gt
    rows = peer["per_frame"]["peer (oracle top-10)"]["rows"]
    assert len(rows) == len(peer["stamps_ns"])
    for ns, got in zip(peer["stamps_ns"], rows):
        d = np.linalg.norm(centres_a - gt[ns][:3, 3], axis=1)
        assert len(got) == 10
        want = {names[i] for i in np.argsort(d)[:10]}
        assert set(got) == want
        assert float(np.sort(d)[0]) < 5.0  # the references do drive past each query frame


def test_the_triangulated_points_lie_near_the_renderers_true_surfaces(
        peer_run: dict[str, Any], synthetic_tiny: dict[str, Any]) -> None:
    from cyberloc_ros.datasets.synth import cast_rays

    scene = synthetic_tiny["scene"]
    rec = pycolmap.Reconstruction(str(peer_run["out"] / "peer_model" / "model"))
    anchor = load_session(_references(synthetic_tiny)[0], images=False).anchor
    enu_from_common = scene.anchor.map_from_other(anchor)
    errors = []
    for point in rec.points3D.values():
        # Truth: where the ray of the point's first observation, from the true camera, meets the scene.
        el = point.track.elements[0]
        img = rec.images[el.image_id]
        k = rec.cameras[img.camera_id].calibration_matrix()  # COLMAP pixel convention, as the keypoints
        cam_from_common = np.eye(4)
        cam_from_common[:3, :] = img.cam_from_world().matrix()
        enu_from_cam = enu_from_common @ invert_transform(cam_from_common)
        ray = enu_from_cam[:3, :3] @ np.linalg.solve(k, np.r_[img.points2D[el.point2D_idx].xy, 1.0])
        ray /= np.linalg.norm(ray)
        t = cast_rays(scene, enu_from_cam[:3, 3], ray[None], session=img.name.split("/")[0])[0]
        if np.isfinite(t) and t <= 30.0:
            x = enu_from_common[:3, :3] @ point.xyz + enu_from_common[:3, 3]
            errors.append(float(np.linalg.norm(x - (enu_from_cam[:3, 3] + t * ray))))
    # Measured on this scene: 1,280 points within 30 m, median 0.13 m (forward motion, short
    # baselines: the project's own sfm map measures 0.15 m here); about 2x as the bound.
    assert len(errors) > 500
    assert float(np.median(errors)) < 0.30


def test_triangulation_keeps_the_known_reference_poses(peer_run: dict[str, Any],
                                                       synthetic_tiny: dict[str, Any]) -> None:
    rec = pycolmap.Reconstruction(str(peer_run["out"] / "peer_model" / "model"))
    refs = _references(synthetic_tiny)
    anchor = load_session(refs[0], images=False).anchor
    truth = {}
    for bag in refs:
        s = load_session(bag, images=False, anchor=anchor)
        truth.update({f"{s.name}/{ns}": t for ns, t in s.map_from_cam0_gt.items()})
    assert rec.num_reg_images() == peer_run["result"]["peer"]["model"]["reference_images"] > 20
    for img in rec.images.values():
        got = np.eye(4)
        got[:3, :] = img.cam_from_world().inverse().matrix()
        np.testing.assert_allclose(got, truth[img.name], atol=1e-6)


def test_the_benchmark_writes_its_table_and_json(peer_run: dict[str, Any]) -> None:
    out = peer_run["out"]
    saved = json.loads((out / "peer.json").read_text())
    assert saved["frames"] == peer_run["result"]["frames"]
    assert np.allclose(np.array(saved["peer"]["ecef_from_map"])[3], [0, 0, 0, 1])
    md = (out / "peer.md").read_text()
    for needle in ("| peer (VLAD) |", "| peer (oracle top-10) |", "0.05 m", "3 m", "s/frame CPU", "Peer model:"):
        assert needle in md


def test_the_graphs_row_is_scored_on_exactly_the_peers_frames_and_a_missing_pose_is_a_miss(
        synthetic_tiny: dict[str, Any], tmp_path: Path) -> None:
    query = synthetic_tiny["bags"][synthetic_tiny["query"]]
    s = load_session(query, images=False)
    stamps = sorted(s.map_from_cam0_gt)[:6]
    run = tmp_path / "run"
    run.mkdir()
    # A run whose poses: frame 0 exact, frame 1 0.3 m off, frame 2 missing, frames 3-5 exact, plus a
    # pose at a stamp outside the evaluated frames (never counted).
    poses = {ns: s.map_from_cam0_gt[ns] for ns in stamps}
    poses[stamps[1]] = make_transform(np.eye(3), [0.3, 0.0, 0.0]) @ poses[stamps[1]]
    del poses[stamps[2]]
    poses[stamps[0] + 1] = np.eye(4)
    write_tum(run / "poses.tum", poses)
    (run / "report.json").write_text(json.dumps({
        "geodetic_anchor": s.anchor.to_dict(), "frames": [{"stamp_ns": ns} for ns in stamps],
        "frames_published": 6, "run_s": 3.0, "rate": 0.0, "tracking": None}))
    recall, info = graph_row(run, query, stamps)
    assert recall.frames == 6 and recall.localized == 5
    assert recall.recall[0.1] == pytest.approx(4 / 6, abs=1e-3)  # TUM keeps 6 decimals
    assert recall.recall[0.5] == pytest.approx(5 / 6)
    assert info["frames_given_of_evaluated"] == 6 and info["wall_s_per_frame"] == pytest.approx(0.5)
    text = format_markdown({"frames": 6, "rows": {GRAPH_ROW: {**recall.to_dict(), "seconds_per_frame": {
        "wall": 0.5, "cpu": None}}}, "peer": {"model": _model_stats()}, "graph": info})
    assert f"| {GRAPH_ROW} | 6 | 5 |" in text


def test_a_finished_run_is_required_for_the_graphs_row(synthetic_tiny: dict[str, Any], tmp_path: Path) -> None:
    with pytest.raises(PeerError, match="not a finished `cyberloc localize` run"):
        graph_row(tmp_path, synthetic_tiny["bags"][synthetic_tiny["query"]], [1])


def test_a_ground_truth_bag_without_the_querys_frames_is_refused_before_the_model_is_built(
        synthetic_tiny: dict[str, Any]) -> None:
    refs = _references(synthetic_tiny)
    with pytest.raises(PeerError, match="pass the query's ground-truth bag"):
        run_peer(refs, synthetic_tiny["bags"][synthetic_tiny["query"]], refs[0], PeerConfig(), echo=None)


def test_epipolar_verification_keeps_true_matches_and_drops_shifted_ones(rng: np.random.Generator) -> None:
    k = np.array([[500.0, 0, 400.5], [0, 500.0, 200.5], [0, 0, 1]])
    world_from_a = np.eye(4)
    world_from_b = make_transform(np.eye(3), [1.0, 0.1, 0.5])
    x = rng.uniform([-4, -2, 6], [4, 2, 20], (50, 3))

    def project(world_from_cam: np.ndarray) -> np.ndarray:
        p = (invert_transform(world_from_cam) @ np.c_[x, np.ones(len(x))].T)[:3].T @ k.T
        return p[:, :2] / p[:, 2:]

    uv_a, uv_b = project(world_from_a), project(world_from_b)
    assert epipolar_inliers(uv_a, uv_b, world_from_a, world_from_b, k, k, 1.0).all()
    # Shifted across the epipolar lines (roughly vertical motion of b's image: lines mostly horizontal).
    shifted = uv_b + np.array([0.0, 15.0])
    assert not epipolar_inliers(uv_a, shifted, world_from_a, world_from_b, k, k, 4.0).any()


def test_pose_pairs_join_near_cameras_that_look_the_same_way() -> None:
    turn = np.array([[-1.0, 0, 0], [0, 1, 0], [0, 0, -1]])  # optical axis reversed
    poses = np.stack([make_transform(np.eye(3), [0, 0, 0]), make_transform(np.eye(3), [0, 0, 1]),
                      make_transform(turn, [0, 0, 0.5]), make_transform(np.eye(3), [0, 0, 50])])
    pairs = pose_proximity_pairs(poses, neighbors=1, max_angle_deg=30.0)
    assert pairs.tolist() == [[0, 1], [1, 3]]


def test_peer_settings_are_validated() -> None:
    with pytest.raises(PeerError, match="retrievals"):
        PeerConfig(retrievals=("netvlad",))
    with pytest.raises(PeerError, match="every=0"):
        PeerConfig(every=0)
    assert PeerConfig().ransac_threshold_px(800) == pytest.approx(9.375)
    assert PeerConfig(ransac_max_error_px=6.0).ransac_threshold_px(800) == 6.0


def _model_stats() -> dict[str, Any]:
    return {"reference_images": 1, "reference_sessions": ["a"], "features_per_image_mean": 1.0, "verified_pairs": 0,
            "pairs": 0, "points3d": 0, "mean_track_length": 0.0, "mean_reprojection_error_px": 0.0,
            "build_wall_s": 0.0, "build_cpu_s": 0.0,
            "stage_wall_s": {"features": 0, "matching": 0, "triangulation": 0, "vlad": 0},
            "stage_cpu_s": {"features": 0, "matching": 0, "triangulation": 0, "vlad": 0}}


@pytest.mark.slow
def test_bench_peer_runs_the_graph_and_prints_its_row_beside_the_peers_on_the_same_frames(
        synthetic_tiny: dict[str, Any], tiny_maps: dict[str, Path], tmp_path: Path) -> None:
    from cyberloc_ros.cli import main

    refs = _references(synthetic_tiny)
    rc = main(["bench", "peer", "--references", *map(str, refs), "--query",
               str(synthetic_tiny["bags"][synthetic_tiny["query"]]), "--maps",
               *[str(tiny_maps[n]) for n in synthetic_tiny["references"]], "--out", str(tmp_path)])
    assert rc == 0
    result = json.loads((tmp_path / "peer.json").read_text())
    rows = result["rows"]
    assert list(rows) == [GRAPH_ROW, "peer (VLAD)", "peer (oracle top-10)"]
    assert {r["frames"] for r in rows.values()} == {result["frames"]}
    assert result["graph"]["exit_code"] == 0 and result["graph"]["frames_given_of_evaluated"] == result["frames"]
    assert rows[GRAPH_ROW]["recall"]["0.5m"] >= 0.8  # the graph's own tests hold it to this on the tiny scene
    assert f"| {GRAPH_ROW} | {result['frames']} |" in (tmp_path / "peer.md").read_text()


def test_bench_peer_refuses_half_an_explicit_data_selection(tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    from cyberloc_ros.cli import main

    assert main(["bench", "peer", "--query", str(tmp_path), "--out", str(tmp_path)]) == 2
    assert "--references and --query go together" in capsys.readouterr().err
    assert main(["bench", "peer", "--references", str(tmp_path), "--query", str(tmp_path), "--out",
                 str(tmp_path)]) == 2
    assert "needs --maps" in capsys.readouterr().err
