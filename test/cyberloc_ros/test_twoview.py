"""Two-view geometry: relative poses, essential matrices, Sampson errors in pixels."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize

from cyberloc_ros.camera import PinholeCamera
from cyberloc_ros.geometry import invert_transform, make_transform, transform_points
from cyberloc_ros.twoview import (
    TwoViewError,
    count_sampson_inliers,
    essential_matrix,
    relative_pose,
    sampson_errors_px,
    sampson_errors_px_batch,
)

K = np.array([[500.0, 0.0, 400.0], [0.0, 500.0, 300.0], [0.0, 0.0, 1.0]])


def _rot(axis: np.ndarray, angle: float) -> np.ndarray:
    a = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    s = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * s + (1 - np.cos(angle)) * s @ s


def _project(k: np.ndarray, points_in_cam: np.ndarray) -> np.ndarray:
    p = points_in_cam @ k.T
    return p[:, :2] / p[:, 2:]


def _scene(rng: np.random.Generator, n: int = 50) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Two generic poses and n points seen by both: (world_from_a, world_from_b, uv_a, uv_b)."""
    world_from_a = make_transform(_rot([0.1, 1.0, 0.2], 0.1), [0.2, -0.1, 0.0])
    world_from_b = make_transform(_rot([1.0, 0.3, -0.2], -0.15), [1.0, 0.2, 0.6])
    points = rng.uniform([-4, -3, 6], [4, 3, 14], size=(n, 3))
    uv_a = _project(K, transform_points(invert_transform(world_from_a), points))
    uv_b = _project(K, transform_points(invert_transform(world_from_b), points))
    return world_from_a, world_from_b, uv_a, uv_b


def _fundamental(cam_b_from_cam_a: np.ndarray) -> np.ndarray:
    ki = np.linalg.inv(K)
    return ki.T @ essential_matrix(cam_b_from_cam_a) @ ki


def test_relative_pose_maps_cam_a_into_cam_b() -> None:
    world_from_a = make_transform(_rot([0, 0, 1], 0.3), [1.0, 2.0, 3.0])
    world_from_b = make_transform(_rot([1, 0, 0], -0.2), [-1.0, 0.5, 2.0])
    b_from_a = relative_pose(world_from_a, world_from_b)
    np.testing.assert_allclose(world_from_b @ b_from_a, world_from_a, atol=1e-12)
    np.testing.assert_allclose(relative_pose(world_from_a, world_from_a), np.eye(4), atol=1e-12)


def test_essential_matrix_has_two_equal_singular_values_and_annihilates_correspondences(rng) -> None:
    world_from_a, world_from_b, uv_a, uv_b = _scene(rng)
    e = essential_matrix(relative_pose(world_from_a, world_from_b))
    np.testing.assert_allclose(np.linalg.svd(e, compute_uv=False), [1.0, 1.0, 0.0], atol=1e-12)
    xa = np.linalg.solve(K, np.c_[uv_a, np.ones(len(uv_a))].T).T
    xb = np.linalg.solve(K, np.c_[uv_b, np.ones(len(uv_b))].T).T
    np.testing.assert_allclose(np.einsum("mi,ij,mj->m", xb, e, xa), 0.0, atol=1e-12)


def test_sampson_error_is_zero_for_exact_correspondences(rng) -> None:
    world_from_a, world_from_b, uv_a, uv_b = _scene(rng)
    err = sampson_errors_px(relative_pose(world_from_a, world_from_b), uv_a, uv_b, K, K)
    assert err.shape == (len(uv_a),)
    np.testing.assert_allclose(err, 0.0, atol=1e-8)


def test_moving_a_point_along_its_epipolar_line_keeps_the_sampson_error_zero(rng) -> None:
    world_from_a, world_from_b, uv_a, uv_b = _scene(rng)
    b_from_a = relative_pose(world_from_a, world_from_b)
    lines = np.c_[uv_a, np.ones(len(uv_a))] @ _fundamental(b_from_a).T      # l_b = F x_a
    along = np.stack([-lines[:, 1], lines[:, 0]], axis=1)
    along /= np.linalg.norm(along, axis=1, keepdims=True)
    err = sampson_errors_px(b_from_a, uv_a, uv_b + 7.0 * along, K, K)
    np.testing.assert_allclose(err, 0.0, atol=1e-8)


def test_perpendicular_offset_of_d_px_in_a_rectified_pair_gives_d_over_sqrt2() -> None:
    # Sideways baseline, no rotation: epipolar lines are image rows. Sampson splits an offset
    # of d px in one image between both images: first-order geometric error d / sqrt(2).
    b_from_a = make_transform(np.eye(3), [-0.5, 0.0, 0.0])
    uv_a = np.array([[100.0, 50.0], [400.0, 300.0], [700.0, 550.0]])
    for d in (0.5, 1.0, 3.0, 10.0):
        uv_b = uv_a + [[-40.0, d], [-25.0, -d], [-10.0, d]]
        np.testing.assert_allclose(sampson_errors_px(b_from_a, uv_a, uv_b, K, K), d / np.sqrt(2), rtol=1e-12)


def test_sampson_error_matches_the_gold_standard_geometric_error_for_small_offsets(rng) -> None:
    # Minimal total displacement of both pixels onto a pair consistent with F (solved
    # numerically) agrees with the first-order Sampson distance to within 1 %.
    world_from_a, world_from_b, uv_a, uv_b = _scene(rng, n=6)
    b_from_a = relative_pose(world_from_a, world_from_b)
    f = _fundamental(b_from_a)
    noisy_b = uv_b + rng.normal(0.0, 1.5, uv_b.shape)
    err = sampson_errors_px(b_from_a, uv_a, noisy_b, K, K)
    for a, b, e in zip(uv_a, noisy_b, err):
        def constraint(x: np.ndarray) -> float:
            return float(np.r_[x[2:], 1.0] @ f @ np.r_[x[:2], 1.0])
        res = minimize(lambda x: float(np.sum((x - np.r_[a, b]) ** 2)), np.r_[a, b], method="SLSQP",
                       constraints=[{"type": "eq", "fun": constraint}], options={"ftol": 1e-14, "maxiter": 200})
        assert res.success
        assert np.sqrt(res.fun) == pytest.approx(e, rel=1e-2, abs=1e-4)


def test_sampson_error_in_pixels_equals_the_pixel_fundamental_matrix_form_for_square_pixels(rng) -> None:
    world_from_a, world_from_b, uv_a, uv_b = _scene(rng)
    b_from_a = relative_pose(world_from_a, world_from_b)
    noisy_b = uv_b + rng.normal(0.0, 3.0, uv_b.shape)
    f = _fundamental(b_from_a)
    ha, hb = np.c_[uv_a, np.ones(len(uv_a))], np.c_[noisy_b, np.ones(len(noisy_b))]
    fx, ftx = ha @ f.T, hb @ f
    den = fx[:, 0] ** 2 + fx[:, 1] ** 2 + ftx[:, 0] ** 2 + ftx[:, 1] ** 2
    expected = np.abs(np.sum(hb * fx, axis=1)) / np.sqrt(den)
    np.testing.assert_allclose(sampson_errors_px(b_from_a, uv_a, noisy_b, K, K), expected, rtol=1e-9)


def test_sampson_error_grows_with_the_perpendicular_offset(rng) -> None:
    world_from_a, world_from_b, uv_a, uv_b = _scene(rng)
    b_from_a = relative_pose(world_from_a, world_from_b)
    lines = np.c_[uv_a, np.ones(len(uv_a))] @ _fundamental(b_from_a).T
    normal = lines[:, :2] / np.linalg.norm(lines[:, :2], axis=1, keepdims=True)
    errs = [sampson_errors_px(b_from_a, uv_a, uv_b + d * normal, K, K) for d in (0.0, 1.0, 2.0, 4.0)]
    assert np.all(np.diff(np.stack(errs), axis=0) > 0)
    # A one-sided offset of d px is at most d px and, first order, linear in d.
    assert np.all(errs[1] <= 1.0 + 1e-9)
    np.testing.assert_allclose(errs[2], 2 * errs[1], rtol=2e-2)


def test_pure_rotation_scores_matches_by_rotational_transfer_error(rng) -> None:
    b_from_a = make_transform(_rot([0.2, 1.0, 0.0], 0.2), [0.0, 0.0, 0.0])
    np.testing.assert_array_equal(essential_matrix(b_from_a), np.zeros((3, 3)))
    points_in_a = rng.uniform([-3, -2, 2], [3, 2, 30], size=(40, 3))   # any depth: no parallax
    uv_a = _project(K, points_in_a)
    uv_b = _project(K, transform_points(b_from_a, points_in_a))
    np.testing.assert_allclose(sampson_errors_px(b_from_a, uv_a, uv_b, K, K), 0.0, atol=1e-8)
    shift = rng.normal(size=(40, 2))
    shift *= 3.0 / np.linalg.norm(shift, axis=1, keepdims=True)        # 3 px in any direction
    np.testing.assert_allclose(sampson_errors_px(b_from_a, uv_a, uv_b + shift, K, K), 3.0, rtol=1e-9)


def test_pure_rotation_rejects_rays_that_rotate_behind_camera_b() -> None:
    b_from_a = make_transform(_rot([0.0, 1.0, 0.0], np.pi), [0.0, 0.0, 0.0])
    err = sampson_errors_px(b_from_a, np.array([[400.0, 300.0]]), np.array([[400.0, 300.0]]), K, K)
    assert np.isinf(err).all()
    assert count_sampson_inliers(b_from_a, np.array([[400.0, 300.0]]), np.array([[400.0, 300.0]]), K, K, 1e6) == 0


def test_baseline_below_the_threshold_counts_as_zero_and_above_uses_epipolar_geometry(rng) -> None:
    rot = _rot([0.0, 0.0, 1.0], 0.1)
    tiny = make_transform(rot, [1e-9, 0.0, 0.0])
    assert np.all(essential_matrix(tiny) == 0.0)
    assert np.abs(essential_matrix(tiny, min_baseline_m=1e-12)).max() > 0.5
    uv = np.array([[300.0, 200.0]])
    # Off the rotation by 5 px along the (sideways) epipolar line: 0 px epipolar, 5 px rotational.
    b_from_a = make_transform(rot, [1.0, 0.0, 0.0])
    ray_b = rot @ np.linalg.solve(K, [300.0, 200.0, 1.0])
    uv_rot = (K @ ray_b)[:2] / (K @ ray_b)[2]
    line = _fundamental(b_from_a) @ [300.0, 200.0, 1.0]
    along = np.array([-line[1], line[0]]) / np.linalg.norm(line[:2])
    uv_b = (uv_rot + 5.0 * along)[None]
    assert sampson_errors_px(b_from_a, uv, uv_b, K, K)[0] == pytest.approx(0.0, abs=1e-8)
    assert sampson_errors_px(make_transform(rot, [1e-9, 0, 0]), uv, uv_b, K, K)[0] == pytest.approx(5.0, rel=1e-6)


def test_count_sampson_inliers_counts_errors_strictly_below_the_threshold() -> None:
    b_from_a = make_transform(np.eye(3), [-0.5, 0.0, 0.0])
    uv_a = np.array([[100.0, 50.0]] * 4)
    offsets = np.array([0.0, 1.0, 2.0, 3.0]) * np.sqrt(2)                # errors ~0, 1, 2, 3 px
    uv_b = uv_a + np.c_[np.full(4, -30.0), offsets]
    err = sampson_errors_px(b_from_a, uv_a, uv_b, K, K)
    np.testing.assert_allclose(err, [0.0, 1.0, 2.0, 3.0], atol=1e-9)
    assert count_sampson_inliers(b_from_a, uv_a, uv_b, K, K, float(err[2])) == 2
    assert count_sampson_inliers(b_from_a, uv_a, uv_b, K, K, float(np.nextafter(err[2], np.inf))) == 3


def test_batch_errors_equal_single_pose_errors_and_accept_a_pinhole_camera(rng) -> None:
    world_from_a, world_from_b, uv_a, uv_b = _scene(rng)
    cam = PinholeCamera.from_K(K, 800, 600)
    poses = np.stack([relative_pose(world_from_a, world_from_b), make_transform(_rot([1, 1, 0], 0.05), [0.3, 0, 1]),
                      make_transform(_rot([0, 1, 0], 0.1), [0, 0, 0])])
    batch = sampson_errors_px_batch(poses, uv_a, uv_b + 1.0, cam, cam)
    assert batch.shape == (3, len(uv_a))
    for p, row in zip(poses, batch):
        np.testing.assert_allclose(sampson_errors_px(p, uv_a, uv_b + 1.0, K, K), row, rtol=1e-12)


def test_twoview_rejects_malformed_pixels_intrinsics_and_poses() -> None:
    uv = np.zeros((3, 2))
    with pytest.raises(TwoViewError, match=r"uv_a: a.shape=\(3, 3\)"):
        sampson_errors_px(np.eye(4), np.zeros((3, 3)), uv, K, K)
    with pytest.raises(TwoViewError, match="3 pixels in uv_a but 2"):
        sampson_errors_px(np.eye(4), uv, np.zeros((2, 2)), K, K)
    with pytest.raises(TwoViewError, match="K_b"):
        sampson_errors_px(np.eye(4), uv, uv, K, np.eye(2))
    with pytest.raises(TwoViewError, match=r"\(P, 4, 4\)"):
        sampson_errors_px_batch(np.eye(4), uv, uv, K, K)
