"""RANSAC-PnP: exact recovery on synthetic scenes, the stereo rig as a generalized camera, explicit failures."""
from __future__ import annotations

import numpy as np
import pytest

from cyberloc_ros.camera import PinholeCamera, StereoRig
from cyberloc_ros.geometry import invert_transform, make_transform
from cyberloc_ros.pnp import PnPConfig, SolverError, solve_generalized_pnp_ransac, solve_pnp_ransac

CAM = PinholeCamera(width=800, height=400, fx=501.4757919305817, fy=501.4757919305817, cx=421.7953735163109,
                    cy=167.65799492501083)
RIG = StereoRig(cam0=CAM, cam1=CAM, cam1_from_cam0=make_transform(np.eye(3), [-0.3004961618953472, 0, 0]))


def _rot(axis: np.ndarray, angle: float) -> np.ndarray:
    import cv2

    return cv2.Rodrigues(np.asarray(axis, float) / np.linalg.norm(axis) * angle)[0]


def _scene(rng: np.random.Generator, n: int, cam_from_world: np.ndarray,
           camera: PinholeCamera = CAM) -> tuple[np.ndarray, np.ndarray]:
    """n world points visible in `camera` at 5-40 m depth and their exact pixels."""
    z = rng.uniform(5.0, 40.0, n)
    uv = np.stack([rng.uniform(0, camera.width, n), rng.uniform(0, camera.height, n)], axis=1)
    in_cam = np.stack([(uv[:, 0] - camera.cx) / camera.fx * z, (uv[:, 1] - camera.cy) / camera.fy * z, z], axis=1)
    world_from_cam = invert_transform(cam_from_world)
    return uv, in_cam @ world_from_cam[:3, :3].T + world_from_cam[:3, 3]


def _pose_errors(a_from_b: np.ndarray, a_from_b_true: np.ndarray) -> tuple[float, float]:
    d = invert_transform(a_from_b_true) @ a_from_b
    angle = np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1)))
    return float(np.linalg.norm(invert_transform(a_from_b)[:3, 3] - invert_transform(a_from_b_true)[:3, 3])), angle


TRUE = make_transform(_rot([0.2, 1.0, 0.1], 0.7), [1.5, -0.4, 3.0])  # cam0_from_world


@pytest.mark.parametrize("backend", ["poselib", "opencv"])
def test_pnp_recovers_the_pose_with_noise_and_half_outliers(rng: np.random.Generator, backend: str) -> None:
    uv, pts = _scene(rng, 400, TRUE)
    uv_noisy = uv + rng.normal(0.0, 0.5, uv.shape)
    outliers = rng.random(400) < 0.5
    uv_noisy[outliers] = np.stack([rng.uniform(0, 800, outliers.sum()), rng.uniform(0, 400, outliers.sum())], 1)
    res = solve_pnp_ransac(uv_noisy, pts, CAM, PnPConfig(backend=backend, max_reprojection_error_px=3.0))
    t_err, r_err = _pose_errors(res.cam_from_world, TRUE)
    assert t_err < 0.05 and r_err < 0.1
    # Nearly all true inliers are found; outliers landing within 3 px of their projection are rare.
    assert np.count_nonzero(res.inliers & ~outliers) >= 0.97 * np.count_nonzero(~outliers)
    assert np.count_nonzero(res.inliers & outliers) <= 5
    assert res.num_inliers == np.count_nonzero(res.errors_px < 3.0)
    r = res.cam_from_world[:3, :3]
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-9)
    assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-9)
    np.testing.assert_allclose(res.world_from_cam @ res.cam_from_world, np.eye(4), atol=1e-9)


def test_pnp_is_exact_without_noise(rng: np.random.Generator) -> None:
    uv, pts = _scene(rng, 50, TRUE)
    res = solve_pnp_ransac(uv, pts, CAM, PnPConfig(max_reprojection_error_px=1.0))
    np.testing.assert_allclose(res.cam_from_world, TRUE, atol=1e-8)
    assert res.num_inliers == 50 and res.errors_px.max() < 1e-6


def test_pnp_is_deterministic_for_a_seed(rng: np.random.Generator) -> None:
    uv, pts = _scene(rng, 200, TRUE)
    uv[::2] = rng.uniform(0, 400, (100, 2))
    a = solve_pnp_ransac(uv, pts, CAM)
    b = solve_pnp_ransac(uv, pts, CAM)
    np.testing.assert_array_equal(a.cam_from_world, b.cam_from_world)
    np.testing.assert_array_equal(a.inliers, b.inliers)


def test_pnp_rejects_fewer_than_four_correspondences(rng: np.random.Generator) -> None:
    uv, pts = _scene(rng, 3, TRUE)
    with pytest.raises(SolverError, match="3 correspondences; PnP needs at least 4"):
        solve_pnp_ransac(uv, pts, CAM)


def test_pnp_rejects_collinear_points_and_repeated_correspondences(rng: np.random.Generator) -> None:
    s = rng.uniform(1.0, 10.0, 30)[:, None]
    line = np.array([0.0, 0.0, 10.0]) + s * np.array([1.0, 0.2, 0.5])
    uv = CAM.project(line)
    with pytest.raises(SolverError, match="collinear"):
        solve_pnp_ransac(uv, line, CAM)
    uv3, pts3 = _scene(rng, 3, TRUE)
    with pytest.raises(SolverError, match="only 3 distinct correspondences"):
        solve_pnp_ransac(np.tile(uv3, (10, 1)), np.tile(pts3, (10, 1)), CAM)


def test_pnp_fails_explicitly_when_there_are_too_few_inliers(rng: np.random.Generator) -> None:
    uv, pts = _scene(rng, 100, TRUE)
    uv[10:] = rng.uniform(0, 400, (90, 2))  # 10 consistent correspondences
    with pytest.raises(SolverError, match="fewer than min_inliers=20"):
        solve_pnp_ransac(uv, pts, CAM, PnPConfig(min_inliers=20, max_reprojection_error_px=2.0))


def test_pnp_rejects_tables_of_the_wrong_shape() -> None:
    with pytest.raises(SolverError, match=r"uv\.shape=\(5, 3\) but expected \(N, 2\)"):
        solve_pnp_ransac(np.zeros((5, 3)), np.zeros((5, 3)), CAM)
    with pytest.raises(SolverError, match="non-finite"):
        solve_pnp_ransac(np.full((5, 2), np.nan), np.zeros((5, 3)), CAM)


def test_generalized_pnp_equals_monocular_when_cam1_has_no_points(rng: np.random.Generator) -> None:
    uv, pts = _scene(rng, 300, TRUE)
    uv = uv + rng.normal(0.0, 0.5, uv.shape)
    uv[::3] = rng.uniform(0, 400, (100, 2))
    mono = solve_pnp_ransac(uv, pts, CAM)
    gen = solve_generalized_pnp_ransac([uv, np.zeros((0, 2))], [pts, np.zeros((0, 3))], RIG)
    np.testing.assert_allclose(gen.cam_from_world, mono.cam_from_world, atol=1e-6)
    np.testing.assert_array_equal(gen.inliers, mono.inliers)
    assert np.all(gen.camera_index == 0)


@pytest.mark.parametrize("backend", ["poselib", "opencv"])
def test_generalized_pnp_recovers_cam0_when_only_cam1_sees_points(rng: np.random.Generator, backend: str) -> None:
    cam1_from_world = RIG.cam1_from_cam0 @ TRUE
    uv1, pts1 = _scene(rng, 200, cam1_from_world)
    uv1 = uv1 + rng.normal(0.0, 0.5, uv1.shape)
    cfg = PnPConfig(backend=backend, max_reprojection_error_px=3.0)
    gen = solve_generalized_pnp_ransac([np.zeros((0, 2)), uv1], [np.zeros((0, 3)), pts1], RIG, cfg)
    t_err, r_err = _pose_errors(gen.cam_from_world, TRUE)
    assert t_err < 0.05 and r_err < 0.1
    assert np.all(gen.camera_index == 1) and gen.num_inliers >= 195
    # Treating cam1's pixels as cam0's puts cam0 where cam1 is: off by the 0.30 m baseline.
    mono = solve_pnp_ransac(uv1, pts1, CAM, cfg)
    assert _pose_errors(mono.cam_from_world, TRUE)[0] == pytest.approx(RIG.baseline_m, abs=0.05)


def test_generalized_pnp_uses_both_cameras(rng: np.random.Generator) -> None:
    uv0, pts0 = _scene(rng, 150, TRUE)
    uv1, pts1 = _scene(rng, 150, RIG.cam1_from_cam0 @ TRUE)
    uv0, uv1 = uv0 + rng.normal(0, 0.5, uv0.shape), uv1 + rng.normal(0, 0.5, uv1.shape)
    gen = solve_generalized_pnp_ransac([uv0, uv1], [pts0, pts1], RIG, PnPConfig(max_reprojection_error_px=3.0))
    assert _pose_errors(gen.cam_from_world, TRUE)[0] < 0.05
    assert np.count_nonzero(gen.inliers[gen.camera_index == 0]) >= 145
    assert np.count_nonzero(gen.inliers[gen.camera_index == 1]) >= 145


def test_generalized_pnp_rejects_fewer_than_four_correspondences(rng: np.random.Generator) -> None:
    uv, pts = _scene(rng, 3, TRUE)
    with pytest.raises(SolverError, match="3 correspondences"):
        solve_generalized_pnp_ransac([uv[:2], uv[2:]], [pts[:2], pts[2:]], RIG)
