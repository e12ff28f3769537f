"""Triangulation with known poses on a synthetic scene with exact ground truth."""
from __future__ import annotations

import numpy as np

from cyberloc_ros.geometry import invert_transform, make_transform
from cyberloc_ros.triangulation import (
    TrackFilter,
    build_tracks,
    filter_tracks,
    refine_points,
    reprojection_errors,
    triangulate_dlt,
)

K = np.array([[501.4757919305817, 0, 421.7953735163109], [0, 501.4757919305817, 167.65799492501083], [0, 0, 1]])


def _scene(rng: np.random.Generator, num_frames: int = 8, num_points: int = 300, noise_px: float = 0.5):
    """Cameras moving diagonally (1 m forward, 1 m sideways per frame), points 12-40 m ahead, pixel noise."""
    poses = np.stack([make_transform(np.eye(3), [1.0 * i, 0.0, 1.0 * i]) for i in range(num_frames)])
    pts = np.c_[rng.uniform(-8, 8, num_points), rng.uniform(-3, 2, num_points), rng.uniform(12, 40, num_points)]
    kp_uv, truth = [], []
    for f in range(num_frames):
        pc = (invert_transform(poses[f]) @ np.c_[pts, np.ones(num_points)].T).T[:, :3]
        uv = np.c_[K[0, 0] * pc[:, 0] / pc[:, 2] + K[0, 2], K[1, 1] * pc[:, 1] / pc[:, 2] + K[1, 2]]
        perm = rng.permutation(num_points)  # keypoint order differs per frame
        kp = np.empty_like(uv)
        kp[perm] = uv + rng.normal(scale=noise_px, size=uv.shape)
        kp_uv.append(kp)
        truth.append(perm)  # keypoint perm[p] of frame f observes point p
    return poses, pts, kp_uv, truth


def _pairs(num_frames: int, truth: list[np.ndarray]) -> tuple[np.ndarray, list[np.ndarray]]:
    frames, matches = [], []
    for a in range(num_frames):
        for b in range(a + 1, min(num_frames, a + 3)):
            frames.append((a, b))
            matches.append(np.stack([truth[a], truth[b]], axis=1))
    return np.array(frames), matches


def test_tracks_join_pairwise_matches_into_one_track_per_point(rng: np.random.Generator) -> None:
    poses, pts, kp_uv, truth = _scene(rng, num_frames=5, num_points=50)
    frames, matches = _pairs(5, truth)
    tracks = build_tracks(np.array([len(k) for k in kp_uv]), frames, matches, kp_uv)
    assert tracks.num_points == 50
    assert np.bincount(tracks.obs_point).tolist() == [5] * 50


def test_a_track_seeing_one_frame_twice_is_dropped(rng: np.random.Generator) -> None:
    kp_uv = [np.zeros((3, 2)), np.zeros((3, 2))]
    frames = np.array([[0, 1], [0, 1]])
    matches = [np.array([[0, 0], [1, 1]]), np.array([[2, 0]])]  # kp 0 and kp 2 of frame 0 both -> kp 0 of frame 1
    tracks = build_tracks(np.array([3, 3]), frames, matches, kp_uv)
    assert tracks.num_points == 1 and set(tracks.obs_kp.tolist()) == {1}


def test_dlt_then_refinement_recovers_points_to_centimetres(rng: np.random.Generator) -> None:
    poses, pts, kp_uv, truth = _scene(rng)
    frames, matches = _pairs(len(poses), truth)
    tr = build_tracks(np.array([len(k) for k in kp_uv]), frames, matches, kp_uv)
    lin = triangulate_dlt(poses, K, tr.obs_point, tr.obs_frame, tr.obs_uv, tr.num_points)
    ref = refine_points(poses, K, lin, tr.obs_point, tr.obs_frame, tr.obs_uv)
    # Map each track back to its true point through frame 0's keypoint permutation.
    first = np.flatnonzero(tr.obs_frame == 0)
    point_of_kp = np.argsort(truth[0])
    true_pts = np.empty((tr.num_points, 3))
    true_pts[tr.obs_point[first]] = pts[point_of_kp[tr.obs_kp[first]]]
    err_lin = np.linalg.norm(lin - true_pts, axis=1)
    err_ref = np.linalg.norm(ref - true_pts, axis=1)
    assert np.median(err_ref) <= np.median(err_lin) + 1e-9
    assert np.median(err_ref) < 0.05  # 0.5 px noise, ~10 m baseline, 12-40 m range
    e_before, _ = reprojection_errors(poses, K, lin, tr.obs_point, tr.obs_frame, tr.obs_uv)
    e_after, _ = reprojection_errors(poses, K, ref, tr.obs_point, tr.obs_frame, tr.obs_uv)
    assert e_after.mean() <= e_before.mean()


def test_exact_observations_triangulate_exactly(rng: np.random.Generator) -> None:
    poses, pts, kp_uv, truth = _scene(rng, noise_px=0.0)
    frames, matches = _pairs(len(poses), truth)
    tr = build_tracks(np.array([len(k) for k in kp_uv]), frames, matches, kp_uv)
    lin = triangulate_dlt(poses, K, tr.obs_point, tr.obs_frame, tr.obs_uv, tr.num_points)
    err, _ = reprojection_errors(poses, K, lin, tr.obs_point, tr.obs_frame, tr.obs_uv)
    np.testing.assert_allclose(err, 0.0, atol=1e-6)


def test_filters_drop_outlier_observations_points_behind_and_small_angles(rng: np.random.Generator) -> None:
    poses, pts, kp_uv, truth = _scene(rng, num_frames=3, num_points=20, noise_px=0.0)
    frames, matches = _pairs(3, truth)
    tr = build_tracks(np.array([len(k) for k in kp_uv]), frames, matches, kp_uv)
    x = triangulate_dlt(poses, K, tr.obs_point, tr.obs_frame, tr.obs_uv, tr.num_points)
    uv = tr.obs_uv.copy()
    uv[0] += 30.0  # one wild observation
    keep_p, keep_o = filter_tracks(poses, K, x, tr.obs_point, tr.obs_frame, uv, TrackFilter())
    assert not keep_o[0] and keep_o[1:].sum() >= len(uv) - 4
    behind = x.copy()
    behind[3] = [0.0, 0.0, -10.0]
    keep_p, _ = filter_tracks(poses, K, behind, tr.obs_point, tr.obs_frame, tr.obs_uv, TrackFilter())
    assert not keep_p[3]
    keep_p, _ = filter_tracks(poses, K, x, tr.obs_point, tr.obs_frame, tr.obs_uv, TrackFilter(min_angle_deg=20.0))
    assert not keep_p.any()


def test_dlt_and_point_refinement_in_chunks_of_observations_give_the_same_points_as_one_pass(monkeypatch) -> None:
    import cyberloc_ros.triangulation as tri

    rng = np.random.default_rng(4)
    poses = np.tile(np.eye(4), (6, 1, 1))
    poses[:, 0, 3] = np.arange(6) * 0.5
    K = np.array([[500.0, 0, 400], [0, 500, 200], [0, 0, 1]])  # noqa: N806
    op, of, uv = np.sort(rng.integers(0, 40, 500)), rng.integers(0, 6, 500), rng.uniform(0, 800, (500, 2))
    one = tri.triangulate_dlt(poses, K, op, of, uv, 40)
    refined = tri.refine_points(poses, K, np.where(np.isfinite(one), one, 0.0), op, of, uv)
    monkeypatch.setattr(tri, "_DLT_CHUNK", 7)
    np.testing.assert_array_equal(tri.triangulate_dlt(poses, K, op, of, uv, 40), one)
    np.testing.assert_array_equal(tri.refine_points(poses, K, np.where(np.isfinite(one), one, 0.0), op, of, uv),
                                  refined)
