"""Calibrated covariances: variance components from residuals and the estimator's sandwich."""
from __future__ import annotations

from dataclasses import replace

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X

from cyberloc_ros.refinement import PRESETS, RefineConfig, RefineError, make_synthetic_problem, refine_batch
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
