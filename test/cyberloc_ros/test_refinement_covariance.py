"""Calibrated covariances: variance components from residuals and the estimator's sandwich."""
from __future__ import annotations

from dataclasses import replace

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X

from cyberloc_ros.refinement import (
    PRESETS,
    RefineConfig,
    RefineError,
    make_synthetic_problem,
    map_error_terms,
    refine_batch,
    ros_covariance_from_gtsam,
)
from cyberloc_ros.refinement_covariance import CovarianceError, calibrated_covariances


def _chain(n: int, rng: np.random.Generator, prior_sigma: float, prior_true: float, odom_sigma: float,
           odom_true: float) -> tuple[dict[str, list], gtsam.Values, list]:
    """A solved pose chain whose priors / odometry carry `*_true` noise but are modelled with `*_sigma`."""
    truth = [gtsam.Pose3(gtsam.Rot3.Yaw(0.01 * k), np.array([1.0 * k, 0.0, 0.0])) for k in range(n)]
    prior_noise = gtsam.noiseModel.Isotropic.Sigma(6, prior_sigma)
    odom_noise = gtsam.noiseModel.Isotropic.Sigma(6, odom_sigma)
    priors, odoms = [], []
    graph = gtsam.NonlinearFactorGraph()
    for k in range(n):
        z = truth[k].retract(rng.normal(0.0, prior_true, 6))
        priors.append(gtsam.PriorFactorPose3(X(k), z, prior_noise))
        if k:
            rel = truth[k - 1].between(truth[k]).retract(rng.normal(0.0, odom_true, 6))
            odoms.append(gtsam.BetweenFactorPose3(X(k - 1), X(k), rel, odom_noise))
    for f in priors + odoms:
        graph.add(f)
    initial = gtsam.Values()
    for k in range(n):
        initial.insert(X(k), truth[k])
    values = gtsam.LevenbergMarquardtOptimizer(graph, initial).optimize()
    return {"global_pose": priors, "odometry": odoms}, values, truth


def test_design_mode_equals_the_gtsam_marginals_also_across_windows():
    groups, values, _ = _chain(150, np.random.default_rng(1), 0.1, 0.1, 0.05, 0.05)
    graph = gtsam.NonlinearFactorGraph()
    for fs in groups.values():
        for f in fs:
            graph.add(f)
    marg = gtsam.Marginals(graph, values)
    covs, comps = calibrated_covariances(groups, values, {k: X(k) for k in range(150)}, estimate=False,
                                         window=40, margin=20)
    assert comps.factors == {"global_pose": 1.0, "odometry": 1.0}
    for k in (0, 39, 40, 75, 149):
        np.testing.assert_allclose(covs[k], marg.marginalCovariance(X(k)), rtol=1e-6, atol=1e-12)


def test_variance_factors_recover_noise_that_is_larger_or_smaller_than_modelled():
    # Priors modelled at 0.1 but 0.2 true (s^2 = 4); odometry modelled at 0.05 but 0.025 true (s^2 = 0.25).
    n = 400
    groups, values, truth = _chain(n, np.random.default_rng(2), 0.1, 0.2, 0.05, 0.025)
    covs, comps = calibrated_covariances(groups, values, {k: X(k) for k in range(n)})
    assert comps.factors["global_pose"] == pytest.approx(4.0, rel=0.15)
    assert comps.factors["odometry"] == pytest.approx(0.25, rel=0.15)
    design, _ = calibrated_covariances(groups, values, {k: X(k) for k in range(n)}, estimate=False)

    def mean_chi2(c):
        e = [values.atPose3(X(k)).localCoordinates(truth[k]) for k in range(n)]
        return float(np.mean([ek @ np.linalg.solve(c[k], ek) for k, ek in enumerate(e)]))

    # The true errors are consistent with the sandwich covariance (chi-square with 6 dof), not the design one.
    print(f"mean chi2: sandwich {mean_chi2(covs):.2f}, design {mean_chi2(design):.2f} (6 dof)")
    assert mean_chi2(covs) == pytest.approx(6.0, rel=0.2)
    assert mean_chi2(design) > 9.0


def test_refinement_covariance_is_calibrated_on_the_synthetic_problem_where_design_sigmas_are_not():
    prob = make_synthetic_problem(160, np.random.default_rng(11))
    cover = {}
    for method in ("design", "calibrated"):
        res = refine_batch(prob.frames, replace(PRESETS["pgba"], covariance=method))
        sigma = np.sqrt(np.diagonal(res.covariances_ros[:, :3, :3], axis1=1, axis2=2))
        err = np.abs(res.world_from_cam0[:, :3, 3] - prob.world_from_cam0_true[:, :3, 3])
        cover[method] = float((err < sigma).mean())
        if method == "calibrated":
            # The generator's odometry noise is 2 cm / 2 mrad against 3 cm / 3 mrad modelled: s^2 ~ 0.44.
            assert 0.3 < res.stats["variance_factor_odometry"] < 0.6
    print(f"1-sigma position coverage: {cover}")
    assert 0.58 <= cover["calibrated"] <= 0.78          # Gaussian: 0.683 (480 correlated samples)
    assert cover["design"] > cover["calibrated"]


def test_unknown_covariance_method_and_unknown_group_are_rejected():
    with pytest.raises(RefineError, match="covariance="):
        RefineConfig(covariance="sandwich")
    groups, values, _ = _chain(5, np.random.default_rng(3), 0.1, 0.1, 0.05, 0.05)
    with pytest.raises(CovarianceError, match="unknown factor groups"):
        calibrated_covariances({"landmarks": groups["odometry"]}, values, {k: X(k) for k in range(5)})


def test_a_frame_without_any_constraint_is_reported_as_singular():
    groups, values, _ = _chain(6, np.random.default_rng(4), 0.1, 0.1, 0.05, 0.05)
    groups = {"global_pose": groups["global_pose"][:3], "odometry": groups["odometry"][:2]}   # frames 3-5 float
    with pytest.raises(CovarianceError, match="singular"):
        calibrated_covariances(groups, values, {k: X(k) for k in range(6)})


def _shared_map_problem(n: int, rng: np.random.Generator, point_sigma_m: float, pixel_sigma: float):
    """A forward drive through one fixed map whose points carry persistent errors, seen by many frames each."""
    from cyberloc_ros.camera import PinholeCamera
    from cyberloc_ros.refinement import RefineFrame
    from cyberloc_ros.refinement_factors import solve_pose_from_points

    cam = PinholeCamera(width=800, height=400, fx=500.0, fy=500.0, cx=400.0, cy=200.0)
    m = 60 * n
    true_pts = np.stack([rng.choice([-1.0, 1.0], m) * rng.uniform(3.0, 15.0, m), rng.uniform(-3.0, 1.5, m),
                         rng.uniform(-5.0, n + 45.0, m)], axis=1)
    map_pts = true_pts + rng.normal(0.0, point_sigma_m, true_pts.shape)       # the map's own, fixed errors
    truth, frames = [], []
    for k in range(n):
        pose = gtsam.Pose3(gtsam.Rot3.Yaw(0.02 * np.sin(k / 9.0)), np.array([0.3 * np.sin(k / 13.0), 0.0, 1.0 * k]))
        truth.append(pose.matrix())
        pc = (true_pts - truth[k][:3, 3]) @ truth[k][:3, :3]
        seen = (pc[:, 2] > 3.0) & (pc[:, 2] < 40.0)
        uv = pc[seen, :2] / pc[seen, 2:3] * [cam.fx, cam.fy] + [cam.cx, cam.cy]
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
        uv = uv[inside] + rng.normal(0.0, pixel_sigma, (int(inside.sum()), 2))
        pts = map_pts[np.flatnonzero(seen)[inside]]
        p_k, _ = solve_pose_from_points(truth[k], uv, pts, cam, sigma_px=pixel_sigma)
        rel = None
        if k:
            rel = (np.linalg.inv(truth[k - 1]) @ truth[k])
            rel = gtsam.Pose3(rel).retract(rng.normal(0.0, [0.001] * 3 + [0.01] * 3)).matrix()
        frames.append(RefineFrame(stamp_ns=k + 1, camera=cam, world_from_cam0=p_k, uv_inliers=uv,
                                  points_in_world=pts, cam_prev_from_cam=rel))
    return frames, np.array(truth)


def test_map_errors_shared_by_consecutive_frames_enter_the_calibrated_covariance():
    # 3 cm persistent point errors against 0.3 px keypoint noise: most of the 2D-3D residual is the
    # map's and repeats from frame to frame, so averaging neighbours does not remove it.
    frames, truth = _shared_map_problem(120, np.random.default_rng(21), point_sigma_m=0.03, pixel_sigma=0.3)
    cover, sig = {}, {}
    for method in ("design", "calibrated"):
        res = refine_batch(frames, replace(PRESETS["pgo_2d3d"], covariance=method))
        sigma = np.sqrt(np.diagonal(res.covariances_ros[:, :3, :3], axis1=1, axis2=2))
        err = np.abs(res.world_from_cam0[:, :3, 3] - truth[:, :3, 3])
        cover[method], sig[method] = float((err < sigma).mean()), float(np.median(sigma))
    rho = res.stats["map_error_share"]
    # The map term adds what the calibrated marginals alone miss.
    poses = {k: res.world_from_cam0[k] for k in range(len(frames))}
    terms, rho_again = map_error_terms(frames, poses, PRESETS["pgo_2d3d"])
    alone = np.stack([res.covariances_ros[k] - ros_covariance_from_gtsam(poses[k], terms[k]) for k in poses])
    sigma_alone = np.sqrt(np.diagonal(alone[:, :3, :3], axis1=1, axis2=2))
    cover["marginals alone"] = float((err < sigma_alone).mean())
    print(f"1-sigma position coverage {cover}, median sigma {sig}, map share {rho:.2f}")
    assert rho_again == pytest.approx(rho) and len(terms) == len(frames)
    assert 0.5 < rho < 1.0
    assert 0.55 <= cover["calibrated"] <= 0.85           # Gaussian: 0.683 (360 strongly correlated samples)
    assert cover["marginals alone"] < cover["calibrated"]
    assert cover["design"] > 0.95


def test_map_error_share_is_zero_without_shared_points_and_one_for_identical_residuals():
    from cyberloc_ros.refinement_covariance import MapErrorShare

    share = MapErrorShare()
    rng = np.random.default_rng(3)
    a = {bytes([i]): rng.normal(size=2) for i in range(40)}
    share.add(a, {bytes([100 + i]): rng.normal(size=2) for i in range(40)})
    assert share.value == 0.0 and share.shared == 0
    share.add(a, dict(a))
    assert share.value == pytest.approx(1.0)
    indep = MapErrorShare()
    for _ in range(50):
        indep.add({bytes([i]): rng.normal(size=2) for i in range(40)}, {bytes([i]): rng.normal(size=2) for i in range(40)})
    assert indep.value < 0.1
