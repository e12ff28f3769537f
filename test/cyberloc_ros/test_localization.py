"""Single-image localization against synthetic maps written with MapWriter (known query pose)."""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pytest

from cyberloc_ros.camera import PinholeCamera, StereoRig
from cyberloc_ros.features import Features
from cyberloc_ros.geometry import GeodeticAnchor, invert_transform, make_transform, transform_points
from cyberloc_ros.localization import (
    KINDS,
    Correspondences,
    LocalizationConfig,
    LocalizationError,
    MapRetrieval,
    QueryFeatures,
    keyframe_retrieval,
    load_maps,
    localize_frame,
    localize_keyframe,
    localize_merged,
    make_query_features,
    match_consecutive,
    match_to_maps,
    remove_duplicate_matches,
    retrieve,
    solve_candidates,
)
from cyberloc_ros.mapstore import MapWriter
from cyberloc_ros.pnp import PnPConfig
from cyberloc_ros.retrieval import VladVocabulary, vlad

CAM = PinholeCamera(width=800, height=400, fx=501.4757919305817, fy=501.4757919305817, cx=421.7953735163109,
                    cy=167.65799492501083)
RIG = StereoRig(cam0=CAM, cam1=CAM, cam1_from_cam0=make_transform(np.eye(3), [-0.3004961618953472, 0, 0]))
ANCHOR = GeodeticAnchor(lat_deg=48.1962, lon_deg=11.6204, height_m=541.27)
# Camera looking north (ENU): x right = east, y down = -up, z forward = north.
R_NORTH = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
CONFIG = LocalizationConfig(top_k=4, pnp=PnPConfig(max_reprojection_error_px=4.0))


def _yaw(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])


def _pose(x: float, y: float, yaw_deg: float = 0.0) -> np.ndarray:
    """map_from_cam0 of a camera 1.5 m up at (x, y), looking north turned by yaw."""
    return make_transform(_yaw(yaw_deg) @ R_NORTH, [x, y, 1.5])


def _unit_desc(rng: np.random.Generator, n: int) -> np.ndarray:
    d = np.abs(rng.normal(size=(n, 128)))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _noisy(desc: np.ndarray, rng: np.random.Generator, sigma: float = 0.02) -> np.ndarray:
    d = np.clip(desc + rng.normal(0.0, sigma, desc.shape), 0.0, None)
    return (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)


def _observe(map_from_cam: np.ndarray, points: np.ndarray, camera: PinholeCamera = CAM) -> np.ndarray:
    """Indices of the points visible in the image (1-80 m in front)."""
    pc = transform_points(invert_transform(map_from_cam), points)
    ok = (pc[:, 2] > 1.0) & (pc[:, 2] < 80.0)
    uv = np.full((len(points), 2), -1.0)
    uv[ok] = camera.project(pc[ok])
    ok &= (uv[:, 0] >= 0) & (uv[:, 0] < camera.width) & (uv[:, 1] >= 0) & (uv[:, 1] < camera.height)
    return np.flatnonzero(ok)


def _project(map_from_cam: np.ndarray, points: np.ndarray, camera: PinholeCamera = CAM) -> np.ndarray:
    return camera.project(transform_points(invert_transform(map_from_cam), points))


@dataclass
class Scene:
    """3D points (in ANCHOR's ENU frame) with a unit RootSIFT-like descriptor each, and a vocabulary."""

    points: np.ndarray
    desc: np.ndarray
    vocabulary: VladVocabulary


@pytest.fixture
def scene(rng: np.random.Generator) -> Scene:
    n = 1500
    pts = np.stack([rng.uniform(-15, 15, n), rng.uniform(12, 60, n), rng.uniform(-1.0, 8.0, n)], axis=1)
    desc = _unit_desc(rng, n)
    return Scene(points=pts, desc=desc, vocabulary=VladVocabulary(_unit_desc(rng, 4).astype(np.float32)))


def write_map(root: Path, scene: Scene, rng: np.random.Generator, *, anchor: GeodeticAnchor = ANCHOR,
              shift: np.ndarray | None = None, kinds: tuple[str, ...] = KINDS, only_points: int | None = None,
              slam_lateral_error_m: float = 0.0, session: str = "ref") -> Path:
    """A map of 6 database frames observing `scene`; points shifted by `shift` (scene frame), then
    expressed in `anchor`'s frame; `only_points` keeps that many points with 3D; slam points off sideways."""
    this_from_scene = anchor.map_from_other(ANCHOR) @ make_transform(np.eye(3), shift if shift is not None
                                                                     else np.zeros(3))
    frames = [_pose(x, y) for x, y in [(-1.0, 0.0), (1.0, 2.0), (0.0, 4.0), (-0.5, 6.0), (0.5, 8.0), (0.0, 10.0)]]
    with_point = np.arange(len(scene.points)) if only_points is None else np.arange(only_points)
    offsets, uvs, descs, kp_pt = [0], [], [], []
    for f in frames:
        idx = _observe(f, scene.points)
        uvs.append(_project(f, scene.points[idx]) + rng.normal(0, 0.3, (len(idx), 2)))
        descs.append(_noisy(scene.desc[idx], rng))
        kp_pt.append(np.where(np.isin(idx, with_point), idx, -1))
        offsets.append(offsets[-1] + len(idx))
    uv, desc, kp_point = np.concatenate(uvs), np.concatenate(descs), np.concatenate(kp_pt).astype(np.int32)
    points = transform_points(this_from_scene, scene.points)
    w = MapWriter(root)
    w.add("frames/frame_ns", np.arange(len(frames), dtype=np.int64) * 10**9)
    w.add("frames/map_from_cam0", np.stack([this_from_scene @ f for f in frames]))
    w.add("retrieval/vocabulary", scene.vocabulary.centroids)
    w.add("retrieval/descriptors", np.stack([vlad(d, scene.vocabulary) for d in descs]))
    w.add("features/offsets", np.asarray(offsets, np.int64))
    w.add("features/uv", uv.astype(np.float32))
    w.add("features/desc", np.clip(np.rint(desc * 255), 0, 255).astype(np.uint8))
    # The dense kind has its own keypoints: every second feature keypoint, re-described.
    dense_rows = [np.arange(offsets[i], offsets[i + 1])[::2] for i in range(len(frames))]
    w.add("dense/offsets", np.concatenate([[0], np.cumsum([len(r) for r in dense_rows])]).astype(np.int64))
    dr = np.concatenate(dense_rows)
    w.add("dense/uv", uv[dr].astype(np.float32))
    w.add("dense/desc", np.clip(np.rint(_noisy(scene.desc[np.maximum(kp_point[dr], 0)], rng) * 255), 0, 255)
          .astype(np.uint8))
    for kind in kinds:
        if kind == "dense":
            kp = kp_point[dr]
        elif kind == "disparity":  # one point per keypoint, like stereo depth
            kp = np.where(kp_point >= 0, np.arange(len(kp_point)), -1).astype(np.int32)
        else:
            kp = kp_point
        pts = points[np.maximum(kp_point, 0)] if kind == "disparity" else points
        if kind == "slam" and slam_lateral_error_m:
            side = np.where(rng.random(len(pts)) < 0.5, -1.0, 1.0)
            pts = pts + (this_from_scene[:3, :3] @ np.array([1.0, 0, 0]))[None] * side[:, None] * slam_lateral_error_m
        w.add(f"{kind}/points", pts)
        w.add(f"{kind}/kp_point", kp.astype(np.int32))
        w.add(f"{kind}/point_views", np.ones(len(pts), np.int32))
    w.finish(session=session, anchor=anchor, rig=RIG, kinds=kinds, counts={"frames": len(frames)})
    return root


TRUE = _pose(0.4, 5.0, yaw_deg=3.0)  # query map_from_cam0 in ANCHOR's frame


def make_query(scene: Scene, rng: np.random.Generator, map_from_cam0: np.ndarray = TRUE, *,
               cam0_points: int | None = None, cam1: bool = False, outlier_fraction: float = 0.2,
               stamp_ns: int = 7) -> tuple[Features, Features | None]:
    """Query keypoints carrying the scene descriptors at their true pixels (+0.3 px), 20 % misplaced,
    plus 100 unmatched distractors; cam1 (optional) sees the points cam0 does not use."""
    def feats(idx: np.ndarray, map_from_cam: np.ndarray) -> Features:
        uv = _project(map_from_cam, scene.points[idx]) + rng.normal(0, 0.3, (len(idx), 2))
        bad = rng.random(len(idx)) < outlier_fraction
        uv[bad] = np.stack([rng.uniform(0, 800, bad.sum()), rng.uniform(0, 400, bad.sum())], axis=1)
        desc = _noisy(scene.desc[idx], rng)
        uv = np.concatenate([uv, np.stack([rng.uniform(0, 800, 100), rng.uniform(0, 400, 100)], axis=1)])
        desc = np.concatenate([desc, _unit_desc(rng, 100).astype(np.float32)])
        order = rng.permutation(len(uv))
        return Features(uv[order].astype(np.float32), desc[order], np.ones(len(uv), np.float32))

    seen = _observe(map_from_cam0, scene.points)
    used0 = seen if cam0_points is None else seen[:cam0_points]
    f0 = feats(used0, map_from_cam0)
    f1 = None
    if cam1:
        map_from_cam1 = map_from_cam0 @ invert_transform(RIG.cam1_from_cam0)
        seen1 = np.setdiff1d(_observe(map_from_cam1, scene.points), used0)
        f1 = feats(seen1, map_from_cam1)
    return f0, f1


def _errors(world_from_cam: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    d = invert_transform(truth) @ world_from_cam
    return (float(np.linalg.norm(world_from_cam[:3, 3] - truth[:3, 3])),
            float(np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1)))))


def test_every_map_yields_the_true_pose(tmp_path: Path, scene: Scene, rng: np.random.Generator) -> None:
    maps = load_maps([write_map(tmp_path / "a", scene, rng), write_map(tmp_path / "b", scene, rng, session="b")])
    f0, _ = make_query(scene, rng)
    qf = make_query_features(7, f0, None, maps)
    cands = localize_frame(qf, RIG, maps, CONFIG)
    assert [c.map_id for c in cands] == ["ref", "b"]
    for c in cands:
        assert c.ok, c.failure
        t_err, r_err = _errors(c.world_from_cam0, TRUE)
        assert t_err < 0.01 and r_err < 0.1
        assert c.num_inliers >= 0.7 * len(_observe(TRUE, scene.points))
        assert len(c.uv_inliers) == len(c.points_in_world) == c.num_inliers  # no cam1 here
        np.testing.assert_allclose(_project(c.world_from_cam0, c.points_in_world), c.uv_inliers, atol=4.0)
        for kind in KINDS:
            assert c.stats[f"matches_{kind}"] > 0 and c.stats[f"inliers_{kind}"] > 0
        for stage in ("features", "retrieval", "matching", "pnp"):
            assert c.stats[f"time_{stage}_s"] >= 0.0
        r = c.world_from_cam0[:3, :3]
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-9)
        assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-9)


def test_stages_called_one_by_one_equal_localize_frame(tmp_path: Path, scene: Scene,
                                                       rng: np.random.Generator) -> None:
    maps = load_maps([write_map(tmp_path / "a", scene, rng)])
    qf = make_query_features(7, make_query(scene, rng)[0], None, maps)
    ret = retrieve(qf, maps, CONFIG)
    assert len(ret[0].rows) == CONFIG.top_k and np.all(np.diff(ret[0].similarity) <= 0)
    corr = match_to_maps(qf, ret, maps, CONFIG)
    assert isinstance(corr, Correspondences) and set(np.unique(corr.kind)) == set(range(4))
    assert set(np.unique(corr.db_frame)) <= set(ret[0].rows.tolist())
    staged = solve_candidates(corr, RIG, maps, CONFIG, retrieval=ret)[0]
    direct = localize_frame(qf, RIG, maps, CONFIG)[0]
    np.testing.assert_array_equal(staged.world_from_cam0, direct.world_from_cam0)
    # Only retrieved frames were decoded.
    assert {row for _, row in maps[0]._cache} <= set(ret[0].rows.tolist())


def test_a_map_shifted_by_five_metres_gives_the_shifted_pose_never_a_blend(
        tmp_path: Path, scene: Scene, rng: np.random.Generator) -> None:
    shift = np.array([5.0, 0.0, 0.0])
    maps = load_maps([write_map(tmp_path / "good", scene, rng, session="good"),
                      write_map(tmp_path / "shifted", scene, rng, shift=shift, session="shifted")])
    qf = make_query_features(7, make_query(scene, rng)[0], None, maps)
    good, shifted = localize_frame(qf, RIG, maps, CONFIG)
    assert _errors(good.world_from_cam0, TRUE)[0] < 0.01
    assert not shifted.ok or _errors(shifted.world_from_cam0, make_transform(np.eye(3), shift) @ TRUE)[0] < 0.01
    # The merged baseline sees both maps' correspondences and must pick one of them, not average them.
    merged = localize_merged(qf, RIG, maps, CONFIG)
    assert merged.ok and merged.map_id == "merged"
    errs = [_errors(merged.world_from_cam0, TRUE)[0],
            _errors(merged.world_from_cam0, make_transform(np.eye(3), shift) @ TRUE)[0]]
    assert min(errs) < 0.05


def test_a_map_with_too_few_matches_fails_explicitly(tmp_path: Path, scene: Scene, rng: np.random.Generator) -> None:
    maps = load_maps([write_map(tmp_path / "sparse", scene, rng, kinds=("sfm",), only_points=6)])
    qf = make_query_features(7, make_query(scene, rng, outlier_fraction=0.0)[0], None, maps)
    (cand,) = localize_frame(qf, RIG, maps, CONFIG)
    assert not cand.ok and cand.world_from_cam0 is None
    n = int(cand.stats["matches_total"])
    assert 0 < n <= 6 and cand.failure == f"too few 2D-3D matches ({n})"


def test_a_query_without_features_has_no_retrieval_match(tmp_path: Path, scene: Scene,
                                                          rng: np.random.Generator) -> None:
    maps = load_maps([write_map(tmp_path / "a", scene, rng)])
    empty = Features(np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32), np.zeros(0, np.float32))
    (cand,) = localize_frame(make_query_features(7, empty, None, maps), RIG, maps, CONFIG)
    assert cand.failure == "no retrieval match"


def test_duplicates_keep_the_three_d_point_of_least_reprojection_error() -> None:
    camera = np.array([0, 0, 0, 1, 1, 0])
    query_kp = np.array([5, 5, 7, 5, 5, 5])
    errors = np.array([2.0, 0.5, 1.0, 0.1, 3.0, 0.5])
    keep = remove_duplicate_matches(camera, query_kp, errors)
    # cam0 kp5 -> row 1 (0.5 beats 2.0, and row 5 ties it later); cam0 kp7 -> row 2; cam1 kp5 -> row 3.
    np.testing.assert_array_equal(keep, [1, 2, 3])


def test_merging_the_kinds_keeps_one_point_per_query_keypoint_the_least_error_one(
        tmp_path: Path, scene: Scene, rng: np.random.Generator) -> None:
    maps = load_maps([write_map(tmp_path / "a", scene, rng, slam_lateral_error_m=0.5)])
    qf = make_query_features(7, make_query(scene, rng)[0], None, maps)
    (cand,) = localize_frame(qf, RIG, maps, CONFIG)
    assert cand.ok and _errors(cand.world_from_cam0, TRUE)[0] < 0.01
    assert cand.stats["inliers_slam"] > 0 and cand.stats["duplicates_removed"] > 0
    assert len(np.unique(cand.uv_inliers, axis=0)) == len(cand.uv_inliers)
    # Every slam point was moved 0.5 m sideways; its exact twin from sfm / disparity always wins.
    d = np.linalg.norm(cand.points_in_world[:, None, :] - scene.points[None], axis=2).min(axis=1)
    assert d.max() < 1e-6


def test_maps_with_different_anchors_give_candidates_in_the_common_frame(
        tmp_path: Path, scene: Scene, rng: np.random.Generator) -> None:
    other = GeodeticAnchor(lat_deg=ANCHOR.lat_deg + 0.002, lon_deg=ANCHOR.lon_deg - 0.003, height_m=530.0)
    dirs = [write_map(tmp_path / "a", scene, rng), write_map(tmp_path / "b", scene, rng, anchor=other, session="b")]
    maps = load_maps(dirs)  # common frame = the first map's anchor
    assert np.linalg.norm(maps[1].common_from_map[:3, 3]) > 200.0
    qf = make_query_features(7, make_query(scene, rng)[0], None, maps)
    for c in localize_frame(qf, RIG, maps, CONFIG):
        t_err, r_err = _errors(c.world_from_cam0, TRUE)
        assert t_err < 0.01 and r_err < 0.1
        np.testing.assert_allclose(_project(c.world_from_cam0, c.points_in_world), c.uv_inliers, atol=4.0)
    # With the other anchor as the common frame, the same query lands at the truth expressed there.
    maps_b = load_maps(dirs, common_anchor=other)
    qf_b = make_query_features(7, qf.cam0, None, maps_b)
    truth_b = other.map_from_other(ANCHOR) @ TRUE
    for c in localize_frame(qf_b, RIG, maps_b, CONFIG):
        assert _errors(c.world_from_cam0, truth_b)[0] < 0.01


def test_the_generalized_camera_uses_cam1_observations(tmp_path: Path, scene: Scene,
                                                       rng: np.random.Generator) -> None:
    maps = load_maps([write_map(tmp_path / "a", scene, rng)])
    f0, f1 = make_query(scene, rng, cam0_points=8, cam1=True)
    qf = make_query_features(7, f0, f1, maps)
    (stereo,) = localize_frame(qf, RIG, maps, CONFIG)
    assert stereo.ok, stereo.failure
    assert _errors(stereo.world_from_cam0, TRUE)[0] < 0.01
    assert stereo.stats["inliers_cam1"] > 100 and stereo.stats["inliers_cam0"] <= 8
    assert stereo.num_inliers == stereo.stats["inliers_cam0"] + stereo.stats["inliers_cam1"]
    assert len(stereo.uv_inliers) == stereo.stats["inliers_cam0"]  # Candidate pixels are cam0's only
    (mono,) = localize_frame(qf, RIG, maps, replace(CONFIG, use_stereo_generalized=False))
    assert not mono.ok and mono.stats["matches_cam1"] == 0
    assert mono.failure.startswith("PnP failed: sfm: 8 matches")


def test_consecutive_frames_match_mutually_and_respect_the_epipolar_geometry(
        scene: Scene, rng: np.random.Generator) -> None:
    prev = _pose(0.4, 4.0)
    f_prev, _ = make_query(scene, rng, prev, outlier_fraction=0.0)
    f_cur, _ = make_query(scene, rng, TRUE, outlier_fraction=0.3)
    a = QueryFeatures(stamp_ns=1, cam0=f_prev)
    b = QueryFeatures(stamp_ns=2, cam0=f_cur)
    raw = match_consecutive(a, b, replace(CONFIG, consecutive_epipolar_px=None))
    checked = match_consecutive(a, b, CONFIG, camera=CAM)
    assert raw.stamp_a_ns == 1 and raw.stamp_b_ns == 2
    assert 0 < len(checked) < len(raw)
    # Every kept match is consistent with the true relative motion (Sampson error small).
    from cyberloc_ros.twoview import sampson_errors_px

    err = sampson_errors_px(invert_transform(TRUE) @ prev, checked.uv_a, checked.uv_b, CAM, CAM)
    assert np.percentile(err, 99) < 2.5


def test_a_rendered_query_session_localizes_in_a_map_built_from_another_session(
        synthetic_tiny: dict, tiny_maps: dict) -> None:
    from cyberloc_ros.localization import QueryFrame
    from cyberloc_ros.session import load_session

    scene = synthetic_tiny["scene"]
    query_plan = scene.session(synthetic_tiny["query"])
    ref_plan = scene.session(synthetic_tiny["references"][0])
    bags = synthetic_tiny["bags"]
    maps = load_maps([tiny_maps[ref_plan.name]])
    session = load_session(bags[query_plan.name], anchor=maps[0].store.anchor)
    # Query keyframes next to a database frame and outside the reference's re-textured stretch.
    db_centres = np.asarray(maps[0].store.array("frames/map_from_cam0"))[:, :3, 3]
    s_of = dict(zip(query_plan.frame_ns.tolist(), query_plan.s_m.tolist()))
    hard = ref_plan.hard_stretch_s_m or (np.inf, -np.inf)
    usable = [int(ns) for ns in session.keyframes
              if np.linalg.norm(db_centres - session.map_from_cam0_gt[int(ns)][:3, 3], axis=1).min() < 4.0
              and not hard[0] - 2.0 <= s_of[int(ns)] <= hard[1] + 2.0]
    assert len(usable) >= 3
    errors = []
    for ns in (usable[0], usable[len(usable) // 2], usable[-1]):
        query = QueryFrame(stamp_ns=ns, image0=session.images0[ns], image1=session.images1[ns])
        (cand,) = localize_frame(query, session.rig, maps, LocalizationConfig())
        assert cand.ok, cand.failure
        errors.append(_errors(cand.world_from_cam0, session.map_from_cam0_gt[ns]))
    t_err, r_err = np.array(errors).T
    assert t_err.max() < 0.1 and r_err.max() < 0.5, errors


def test_a_prior_pose_guides_matching_and_gates_pnp_to_the_same_pose(tmp_path: Path, scene: Scene,
                                                                     rng: np.random.Generator) -> None:
    from cyberloc_ros.localization import prior_gate

    maps = load_maps([write_map(tmp_path / "a", scene, rng)])
    qf = make_query_features(7, make_query(scene, rng)[0], None, maps)
    ret = retrieve(qf, maps, CONFIG)
    plain = match_to_maps(qf, ret, maps, CONFIG)
    prior = TRUE @ make_transform(np.eye(3), np.array([0.05, 0.0, 0.05]))  # a tracked pose 7 cm off
    cfg = replace(CONFIG, prior_top_k=3)
    guided = match_to_maps(qf, ret, maps, cfg, prior_world_from_cam0={"ref": prior}, rig=RIG)
    assert 0 < len(guided) < len(plain)
    assert len(np.unique(guided.db_frame)) <= 3  # only the retrieved frames nearest the prior
    # Every guided match is within the radius of its point's projection from the prior.
    kept = prior_gate(guided, RIG, prior, cfg.guided_radius_px + 1.0)
    assert len(kept) == len(guided)
    cand = solve_candidates(guided, RIG, maps, cfg, retrieval=ret, prior_world_from_cam0={"ref": prior})[0]
    assert cand.ok and cand.stats["prior_gated_out"] >= 0
    t_err, r_err = _errors(cand.world_from_cam0, TRUE)
    assert t_err < 0.01 and r_err < 0.1
    with pytest.raises(LocalizationError, match="needs the rig"):
        match_to_maps(qf, ret, maps, cfg, prior_world_from_cam0={"ref": prior})


def test_a_keyframe_without_a_prior_matches_only_its_most_similar_retrieved_frames_per_map() -> None:
    def retrieved(map_id: str) -> MapRetrieval:
        return MapRetrieval(map_id=map_id, rows=np.arange(10), frame_ns=np.arange(10) * 100,
                            similarity=np.linspace(0.9, 0.5, 10))

    ret = [retrieved("a"), retrieved("b")]
    cfg = LocalizationConfig(unguided_keyframe_top_k=3)
    got = keyframe_retrieval(ret, cfg, None)
    assert [list(r.rows) for r in got] == [[0, 1, 2], [0, 1, 2]]  # best first: the three most similar
    assert list(got[0].frame_ns) == [0, 100, 200] and len(got[0].similarity) == 3
    # A map with a prior keeps all (guided matching takes the ones nearest the prior); one without is cut.
    got = keyframe_retrieval(ret, cfg, {"a": np.eye(4)})
    assert [len(r.rows) for r in got] == [10, 3]
    assert keyframe_retrieval(ret, LocalizationConfig(unguided_keyframe_top_k=None), None) == ret
    with pytest.raises(LocalizationError, match="unguided_keyframe_top_k"):
        LocalizationConfig(unguided_keyframe_top_k=0)


def _favour(ret: list[MapRetrieval], map_id: str) -> list[MapRetrieval]:
    """`ret` with `map_id`'s similarities raised above every other map's (the order maps are tried in)."""
    return [replace(r, similarity=r.similarity + 1.0) if r.map_id == map_id else r for r in ret]


def test_an_unguided_keyframe_tries_the_most_similar_map_first_and_stops_once_it_is_solved(
        tmp_path: Path, scene: Scene, rng: np.random.Generator) -> None:
    maps = load_maps([write_map(tmp_path / "a", scene, rng, session="a"), write_map(tmp_path / "b", scene, rng,
                                                                                  session="b")])
    qf = make_query_features(7, make_query(scene, rng)[0], None, maps)
    ret = _favour(retrieve(qf, maps, CONFIG), "b")
    cfg = replace(CONFIG, unguided_keyframe_stop_inliers=50)
    got = localize_keyframe(qf, ret, maps, RIG, cfg, None)
    a, b = got.candidates
    assert [c.map_id for c in got.candidates] == ["a", "b"]  # in map order, whatever the order tried
    assert b.ok and b.num_inliers >= 50 and _errors(b.world_from_cam0, TRUE)[0] < 0.01
    assert not a.ok and a.failure.startswith("not tried: map b solved")
    # Only the map tried has correspondences, and its pose is the one solving every map gives.
    assert got.correspondences.map_ids == ("a", "b") and set(np.unique(got.correspondences.map_index)) == {1}
    every = localize_keyframe(qf, ret, maps, RIG, replace(CONFIG, unguided_keyframe_stop_inliers=None), None)
    assert all(c.ok for c in every.candidates)
    np.testing.assert_allclose(every.candidates[1].world_from_cam0, b.world_from_cam0, atol=1e-9)
    assert got.matching_s >= 0 and got.solving_s >= 0
    # With a prior pose every map is matched (guided) and solved.
    guided = localize_keyframe(qf, ret, maps, RIG, cfg, {"a": TRUE, "b": TRUE})
    assert all(c.ok for c in guided.candidates)
    with pytest.raises(LocalizationError, match="unguided_keyframe_stop_inliers"):
        LocalizationConfig(unguided_keyframe_stop_inliers=0)


def test_an_unguided_keyframe_goes_on_to_the_next_map_when_the_most_similar_one_is_not_solved_well_enough(
        tmp_path: Path, scene: Scene, rng: np.random.Generator) -> None:
    maps = load_maps([write_map(tmp_path / "good", scene, rng, session="good"),
                      write_map(tmp_path / "sparse", scene, rng, kinds=("sfm",), only_points=6, session="sparse")])
    qf = make_query_features(7, make_query(scene, rng)[0], None, maps)
    got = localize_keyframe(qf, _favour(retrieve(qf, maps, CONFIG), "sparse"), maps, RIG,
                            replace(CONFIG, unguided_keyframe_stop_inliers=50), None)
    good, sparse = got.candidates
    assert not sparse.ok and not sparse.failure.startswith("not tried")  # tried first, and failed on its own
    assert good.ok and _errors(good.world_from_cam0, TRUE)[0] < 0.01
    # A map solved with fewer inliers than the stop does not end the search either.
    maps2 = load_maps([write_map(tmp_path / "a2", scene, rng, session="a2"),
                       write_map(tmp_path / "b2", scene, rng, session="b2")])
    qf2 = make_query_features(7, make_query(scene, rng)[0], None, maps2)
    high = localize_keyframe(qf2, _favour(retrieve(qf2, maps2, CONFIG), "a2"), maps2, RIG,
                             replace(CONFIG, unguided_keyframe_stop_inliers=100_000), None)
    assert all(c.ok for c in high.candidates)


def test_vlad_is_the_normalised_sum_of_residuals_to_the_nearest_centroid() -> None:
    rng = np.random.default_rng(11)
    centroids = rng.normal(size=(8, 16)).astype(np.float32)
    d = rng.normal(size=(300, 16)).astype(np.float32)
    out = np.zeros((8, 16))
    for x in d:  # the definition, one descriptor at a time
        k = int(np.argmin(((centroids - x) ** 2).sum(1)))
        out[k] += x - centroids[k]
    out /= np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)
    v = np.sign(out.ravel()) * np.sqrt(np.abs(out.ravel()))
    v /= np.linalg.norm(v)
    got = vlad(d, VladVocabulary(centroids))
    assert got.dtype == np.float32 and got.shape == (8 * 16,)
    np.testing.assert_allclose(got, v, atol=1e-5)
    assert not vlad(np.zeros((0, 16), np.float32), VladVocabulary(centroids)).any()
