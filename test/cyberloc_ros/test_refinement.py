"""Pose refinement: EM pose graph with 2D-3D / 2D-2D terms, fixed-lag window, polishing, factors."""
from __future__ import annotations

from dataclasses import replace

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X

from cyberloc_ros.camera import PinholeCamera
from cyberloc_ros.records import Candidate, FrameCandidates, TwoViewMatches
from cyberloc_ros.refinement import (
    PRESETS,
    VARIANTS,
    FixedLagRefiner,
    FrameLink,
    RefineConfig,
    RefineError,
    RefineFrame,
    build_graph,
    initial_poses,
    make_synthetic_problem,
    polish_candidates,
    polish_frames,
    prepare_problem,
    refine_batch,
    ros_covariance_from_gtsam,
)
from cyberloc_ros.refinement_factors import (
    make_reprojection_factor,
    make_sampson_factor,
    solve_pose_from_points,
)

CAM = PinholeCamera(width=800, height=400, fx=500.0, fy=480.0, cx=400.0, cy=200.0)
N_FRAMES = 80
NO_POSE_BLOCK = (40, 8)


def _trans_err(poses: np.ndarray, truth: np.ndarray) -> np.ndarray:
    return np.linalg.norm(poses[:, :3, 3] - truth[:, :3, 3], axis=1)


@pytest.fixture(scope="module")
def problem():
    """80 frames: ~8 cm global poses, 8 % outliers metres off, an 8-frame stretch without poses, a gap."""
    return make_synthetic_problem(N_FRAMES, np.random.default_rng(7), no_pose_block=NO_POSE_BLOCK, gaps=(25,))


@pytest.fixture(scope="module")
def results(problem):
    """Batch result of every variant on the shared problem (computed once)."""
    return {v: refine_batch(problem.frames, PRESETS[v.lower()]) for v in VARIANTS}


def _numeric_jacobians(factor, values, keys, eps=1e-6):
    out = []
    for key in keys:
        cols = []
        for i in range(6):
            d = np.zeros(6)
            d[i] = eps
            plus, minus = gtsam.Values(values), gtsam.Values(values)
            plus.update(key, values.atPose3(key).retract(d))
            minus.update(key, values.atPose3(key).retract(-d))
            cols.append((factor.unwhitenedError(plus) - factor.unwhitenedError(minus)) / (2 * eps))
        out.append(np.stack(cols, axis=1))
    return out


def _scene(rng, n=60):
    """Two camera poses b = a * rel and n points seen by both: (pose_a, pose_b, uv_a, uv_b, points)."""
    pose_a = gtsam.Pose3(gtsam.Rot3.RzRyRx(0.05, -0.3, 0.1), np.array([3.0, -2.0, 1.5]))
    rel = gtsam.Pose3(gtsam.Rot3.RzRyRx(0.01, 0.03, -0.02), np.array([0.2, -0.05, 1.1]))
    pose_b = pose_a.compose(rel)
    pc_b = np.column_stack([rng.uniform(-4, 4, (n, 2)), rng.uniform(4, 30, n)])
    pts = pc_b @ pose_b.rotation().matrix().T + pose_b.translation()
    pc_a = (pts - pose_a.translation()) @ pose_a.rotation().matrix()
    return pose_a, pose_b, CAM.project(pc_a), CAM.project(pc_b), pts


# ---------------------------------------------------------------------------------- factors

@pytest.mark.parametrize("robust", [None, ("huber", 3.0), ("cauchy", 3.0)])
def test_sampson_factor_is_zero_for_exact_matches_and_its_jacobian_matches_numerical_differentiation(rng, robust):
    pose_a, pose_b, uv_a, uv_b, _ = _scene(rng)
    factor = make_sampson_factor(X(0), X(1), uv_a, uv_b, CAM, CAM, gtsam.noiseModel.Unit.Create(len(uv_a)),
                                 sigma_px=1.0, robust=robust)
    values = gtsam.Values()
    values.insert(X(0), pose_a)
    values.insert(X(1), pose_b)
    np.testing.assert_allclose(factor.unwhitenedError(values), 0.0, atol=1e-9)
    # Away from the optimum (and with noisy matches so the robust kernels bend) the Jacobian is exact.
    noisy = make_sampson_factor(X(0), X(1), uv_a + rng.normal(size=uv_a.shape) * 4.0, uv_b, CAM, CAM,
                                gtsam.noiseModel.Unit.Create(len(uv_a)), sigma_px=1.0, robust=robust)
    values.update(X(1), pose_b.retract(rng.normal(size=6) * 0.01))
    analytic = noisy.linearize(values).jacobian()[0]
    numeric = _numeric_jacobians(noisy, values, [X(0), X(1)])
    scale = max(np.abs(numeric[0]).max(), np.abs(numeric[1]).max())
    np.testing.assert_allclose(analytic[:, :6], numeric[0], atol=1e-6 * scale)
    np.testing.assert_allclose(analytic[:, 6:], numeric[1], atol=1e-6 * scale)


def test_sampson_residual_magnitude_equals_the_twoview_sampson_error_in_pixels(rng):
    twoview = pytest.importorskip("cyberloc_ros.twoview")
    square = PinholeCamera(width=800, height=400, fx=500.0, fy=500.0, cx=400.0, cy=200.0)
    pose_a, pose_b, uv_a, uv_b, _ = _scene(rng)
    uv_a = uv_a + rng.normal(size=uv_a.shape)
    factor = make_sampson_factor(X(0), X(1), uv_a, uv_b, square, square, gtsam.noiseModel.Unit.Create(len(uv_a)),
                                 sigma_px=1.0, robust=None)
    values = gtsam.Values()
    values.insert(X(0), pose_a)
    values.insert(X(1), pose_b)
    cam_b_from_cam_a = pose_b.between(pose_a).matrix()
    expected = twoview.sampson_errors_px(cam_b_from_cam_a, uv_a, uv_b, square, square)
    np.testing.assert_allclose(np.abs(factor.unwhitenedError(values)), expected, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("robust", [None, ("huber", 3.0), ("cauchy", 3.0)])
def test_reprojection_factor_is_zero_for_exact_points_and_its_jacobian_matches_numerical_differentiation(
        rng, robust):
    _, pose, _, uv, pts = _scene(rng)
    factor = make_reprojection_factor(X(0), uv, pts, CAM, gtsam.noiseModel.Unit.Create(2 * len(uv)),
                                      sigma_px=1.0, robust=robust, min_depth_m=0.1)
    values = gtsam.Values()
    values.insert(X(0), pose)
    np.testing.assert_allclose(factor.unwhitenedError(values), 0.0, atol=1e-9)
    noisy = make_reprojection_factor(X(0), uv + rng.normal(size=uv.shape) * 4.0, pts, CAM,
                                     gtsam.noiseModel.Unit.Create(2 * len(uv)), sigma_px=1.0, robust=robust,
                                     min_depth_m=0.1)
    values.update(X(0), pose.retract(rng.normal(size=6) * 0.01))
    analytic = noisy.linearize(values).jacobian()[0]
    numeric = _numeric_jacobians(noisy, values, [X(0)])[0]
    np.testing.assert_allclose(analytic, numeric, atol=1e-6 * np.abs(numeric).max())


def test_cached_factor_returns_the_same_residual_and_jacobian_as_an_uncached_one(rng):
    _, pose, _, uv, pts = _scene(rng)
    uv = uv + rng.normal(size=uv.shape)
    plain, cached = (make_reprojection_factor(X(0), uv, pts, CAM, gtsam.noiseModel.Unit.Create(2 * len(uv)),
                                              sigma_px=1.0, robust=("huber", 3.0), min_depth_m=0.1, cache=c)
                     for c in (False, True))
    values = gtsam.Values()
    for step in (0.0, 0.01):
        values.insert_or_assign(X(0), pose.retract(np.full(6, step)))
        for _ in range(2):
            np.testing.assert_array_equal(cached.unwhitenedError(values), plain.unwhitenedError(values))
            np.testing.assert_array_equal(cached.linearize(values).jacobian()[0],
                                          plain.linearize(values).jacobian()[0])


def test_pose_solver_recovers_the_pose_from_exact_correspondences(rng):
    _, pose, _, uv, pts = _scene(rng)
    start = pose.retract(np.array([0.02, -0.01, 0.03, 0.3, -0.2, 0.4])).matrix()
    solved, cost = solve_pose_from_points(start, uv, pts, CAM)
    np.testing.assert_allclose(solved, pose.matrix(), atol=1e-6)
    assert cost < 1e-12


# ---------------------------------------------------------------------------------- batch

@pytest.mark.parametrize("variant", VARIANTS)
def test_each_variant_reduces_the_error_of_the_raw_global_poses(problem, results, variant):
    truth = problem.world_from_cam0_true
    inlier = problem.has_pose & ~problem.outlier
    raw = _trans_err(problem.raw_poses(), truth)[inlier]
    res = results[variant]
    err = _trans_err(res.world_from_cam0, truth)
    assert res.valid.all() and res.converged
    assert err[inlier].mean() < 0.75 * raw.mean(), (variant, err[inlier].mean(), raw.mean())
    assert np.mean(err < 0.1) > np.mean(np.where(problem.has_pose, _trans_err(problem.raw_poses(), truth), 1e9) < 0.1)
    assert err.max() < 0.2          # outliers are metres off; refined poses all come back


def test_pgba_is_at_least_as_good_as_pgo_in_mean_error_and_recall(problem, results):
    truth = problem.world_from_cam0_true
    pgo = _trans_err(results["PGO"].world_from_cam0, truth)
    pgba = _trans_err(results["PGBA"].world_from_cam0, truth)
    assert pgba.mean() <= pgo.mean()
    assert np.mean(pgba < 0.1) >= np.mean(pgo < 0.1)
    assert np.mean(pgba < 0.05) >= np.mean(pgo < 0.05)


@pytest.mark.parametrize("variant", ["PGO", "PGBA"])
def test_injected_outlier_poses_end_with_weight_below_0_1_and_inliers_above_0_5(problem, results, variant):
    w = results[variant].weights
    assert problem.outlier.sum() >= 3
    assert np.all(w[problem.outlier] < 0.1), w[problem.outlier]
    assert np.all(w[problem.has_pose & ~problem.outlier] > 0.5)
    assert np.all(np.isnan(w[~problem.has_pose]))


def test_frames_without_a_global_pose_are_bridged_by_odometry(problem, results):
    start, length = NO_POSE_BLOCK
    block = np.arange(start, start + length)
    assert not problem.has_pose[block].any()
    res = results["PGBA"]
    assert res.valid[block].all()
    err = _trans_err(res.world_from_cam0, problem.world_from_cam0_true)
    assert err[block].max() < 0.15          # 8 frames of 2 cm-per-axis odometry noise: ~7 cm mid-bridge
    # Poses stay consistent with the odometry across the bridge.
    for k in block:
        rel = np.linalg.inv(res.world_from_cam0[k - 1]) @ res.world_from_cam0[k]
        z = problem.frames[k].cam_prev_from_cam
        assert np.linalg.norm(rel[:3, 3] - z[:3, 3]) < 0.1


# The generator's noise: P_k ~5 cm per axis (+ PnP noise), odometry 2 cm / 2 mrad (+1 % scale bias).
MATCHED = dict(prior_sigma_trans_m=0.052, prior_sigma_rot_rad=0.004, odom_sigma_trans_m=0.02, odom_sigma_rot_rad=0.002)


@pytest.mark.parametrize("sigmas", [{}, MATCHED], ids=["default-sigmas", "matched-sigmas"])
def test_covariance_is_symmetric_psd_and_one_sigma_covers_about_68_percent_of_position_errors(sigmas):
    prob = make_synthetic_problem(160, np.random.default_rng(11))
    res = refine_batch(prob.frames, replace(PRESETS["pgba"], **sigmas))
    cov = res.covariances_ros
    assert cov.shape == (160, 6, 6)
    np.testing.assert_allclose(cov, cov.transpose(0, 2, 1), atol=1e-15)
    assert np.linalg.eigvalsh(cov).min() > 0
    sigma = np.sqrt(np.diagonal(cov[:, :3, :3], axis1=1, axis2=2))
    inside = np.abs(res.world_from_cam0[:, :3, 3] - prob.world_from_cam0_true[:, :3, 3]) < sigma
    coverage = float(inside.mean())
    print(f"1-sigma position coverage (PGBA, 160 frames x 3 axes, {sigmas or 'default'}): {coverage:.3f}")
    assert 0.45 <= coverage <= 0.90
    # Translations are metres, rotations radians: ROS order puts the ~5 cm block first.
    assert np.median(sigma) > 5 * np.median(np.sqrt(np.diagonal(cov[:, 3:, 3:], axis1=1, axis2=2)))


def test_ros_covariance_reorders_to_position_first_and_rotates_into_the_map_frame():
    rot = gtsam.Rot3.Rz(np.pi / 2).matrix()
    pose = np.eye(4)
    pose[:3, :3] = rot
    pose[:3, 3] = [10.0, 5.0, 1.0]
    body = np.diag([1e-4, 2e-4, 3e-4, 1.0, 4.0, 9.0])         # gtsam: [rot xyz, trans xyz] in the camera frame
    ros = ros_covariance_from_gtsam(pose, body)
    # Rz(90 deg) maps camera x to map y: map-frame position variances are (4, 1, 9).
    np.testing.assert_allclose(np.diag(ros), [4.0, 1.0, 9.0, 2e-4, 1e-4, 3e-4], atol=1e-12)


def test_single_frame_covariance_equals_the_weighted_prior_in_ros_order():
    cfg = replace(PRESETS["pgo"], prior_sigma_rot_rad=0.02, prior_sigma_trans_m=0.3)
    frame = RefineFrame(stamp_ns=1, camera=CAM, world_from_cam0=gtsam.Pose3(gtsam.Rot3.Ry(0.4),
                                                                              np.array([1.0, 2, 3])).matrix())
    res = refine_batch([frame], cfg)
    w = res.weights[0]
    assert w == pytest.approx(1.0)          # X = P: d2 = 0
    np.testing.assert_allclose(np.diag(res.covariances_ros[0]), [0.09] * 3 + [4e-4] * 3, rtol=1e-6)


def test_skip_constraints_enter_the_graph_and_keep_the_result_accurate():
    prob = make_synthetic_problem(60, np.random.default_rng(5), skip_every=10, skip_length=5)
    assert sum(len(f.skips) for f in prob.frames) >= 4
    cfg = PRESETS["pgba"]
    problem = prepare_problem(prob.frames, cfg)
    assert sum(e.b - e.a == 5 for e in problem.edges) == sum(len(f.skips) for f in prob.frames)
    poses = initial_poses(problem.frames, problem.edges, cfg.seed_min_inliers)
    graph, values = build_graph(problem, {k: 1.0 for k in poses}, poses)
    assert values.size() == 60
    res = refine_batch(prob.frames, cfg, compute_covariance=False)
    assert _trans_err(res.world_from_cam0, prob.world_from_cam0_true).mean() < 0.05


def test_initialisation_starts_at_seeds_and_chains_odometry_from_the_most_recent_seed():
    step = np.eye(4)
    step[:3, 3] = [0.0, 0.0, 1.0]                              # each frame 1 m forward
    seeds = {1: np.eye(4), 3: np.eye(4)}
    seeds[3] = seeds[3].copy()
    seeds[3][:3, 3] = [5.0, 0.0, 0.0]                          # deliberately inconsistent with frame 1
    uv = np.zeros((60, 2))
    pts = np.zeros((60, 3))
    frames = []
    for k in range(5):
        pose = seeds.get(k)
        frames.append(RefineFrame(stamp_ns=k + 1, camera=CAM, world_from_cam0=pose,
                                  uv_inliers=uv if pose is not None else np.zeros((0, 2)),
                                  points_in_world=pts if pose is not None else np.zeros((0, 3)),
                                  cam_prev_from_cam=step if k else None))
    problem = prepare_problem(frames, PRESETS["pgo"])
    init = initial_poses(problem.frames, problem.edges, seed_min_inliers=50)
    np.testing.assert_allclose(init[0][:3, 3], [0, 0, -1])     # before the first seed: backwards
    np.testing.assert_allclose(init[2][:3, 3], [0, 0, 1])      # from the seed at 1
    np.testing.assert_allclose(init[3][:3, 3], [5, 0, 0])      # seeds keep P_k
    np.testing.assert_allclose(init[4][:3, 3], [5, 0, 1])      # from the most recent seed, 3


def test_frames_unconnected_to_any_global_pose_are_reported_unobservable():
    prob = make_synthetic_problem(12, np.random.default_rng(3), no_pose_fraction=0.0, outlier_fraction=0.0)
    frames = list(prob.frames)
    # A tracking gap at 8, and no global poses from 8 on: frames 8-11 float free.
    for k in range(8, 12):
        frames[k] = replace(frames[k], world_from_cam0=None, uv_inliers=np.zeros((0, 2)),
                            points_in_world=np.zeros((0, 3)), num_inliers=None)
    frames[8] = replace(frames[8], cam_prev_from_cam=None, matches_prev=None)
    res = refine_batch(frames, PRESETS["pgba"])
    assert res.valid[:8].all() and not res.valid[8:].any()
    assert np.isnan(res.world_from_cam0[8:]).all()
    assert res.pose(9).world_from_cam0 is None and "odometry" in res.pose(9).failure


def test_inputs_with_wrong_shapes_or_stamps_are_rejected_with_named_errors():
    with pytest.raises(RefineError, match="variant"):
        RefineConfig(variant="BA")
    with pytest.raises(RefineError, match=r"\(N, 3\)"):
        RefineFrame(stamp_ns=1, camera=CAM, world_from_cam0=np.eye(4), uv_inliers=np.zeros((4, 2)),
                    points_in_world=np.zeros((4, 2)))
    matches = TwoViewMatches(stamp_a_ns=5, stamp_b_ns=2, uv_a=np.zeros((3, 2)), uv_b=np.zeros((3, 2)))
    with pytest.raises(RefineError, match="matches_prev"):
        RefineFrame(stamp_ns=3, camera=CAM, matches_prev=matches)
    frames = [RefineFrame(stamp_ns=2, camera=CAM, world_from_cam0=np.eye(4)),
              RefineFrame(stamp_ns=2, camera=CAM, world_from_cam0=np.eye(4))]
    with pytest.raises(RefineError, match="increasing"):
        refine_batch(frames, PRESETS["pgo"])
    with pytest.raises(RefineError, match="later frame"):
        RefineFrame(stamp_ns=3, camera=CAM, skips=(FrameLink(stamp_a_ns=4, cam_a_from_cam_b=np.eye(4)),))


# ---------------------------------------------------------------------------------- online

def test_fixed_lag_refiner_publishes_each_frame_at_once_and_ends_close_to_batch(problem, results):
    refiner = FixedLagRefiner(PRESETS["pgba_online"], window=30)
    for k, frame in enumerate(problem.frames):
        out = refiner.push(frame)
        assert out.stamp_ns == frame.stamp_ns
        assert out.world_from_cam0 is not None and out.covariance_ros.shape == (6, 6)
        assert np.isnan(out.weight) != problem.has_pose[k]
    online = refiner.poses()
    batch = results["PGBA"]
    diff = _trans_err(online.world_from_cam0, batch.world_from_cam0)
    assert online.valid.all()
    assert diff.mean() < 0.005 and diff.max() < 0.03, (diff.mean(), diff.max())
    truth = problem.world_from_cam0_true
    assert _trans_err(online.world_from_cam0, truth).mean() < 1.1 * _trans_err(batch.world_from_cam0, truth).mean()
    assert np.all(online.weights[problem.outlier] < 0.1)
    assert refiner.stats["marginalised"] == len(problem.frames) - 30


def test_fixed_lag_refiner_back_fills_frames_pushed_before_the_first_global_pose():
    prob = make_synthetic_problem(20, np.random.default_rng(9), no_pose_fraction=0.0, outlier_fraction=0.0)
    frames = [replace(f, world_from_cam0=None, uv_inliers=np.zeros((0, 2)), points_in_world=np.zeros((0, 3)),
                      num_inliers=None) if k < 4 else f for k, f in enumerate(prob.frames)]
    refiner = FixedLagRefiner(PRESETS["pgba_online"], window=10)
    first = [refiner.push(f) for f in frames[:4]]
    assert all(p.world_from_cam0 is None and p.failure for p in first)
    for f in frames[4:]:
        refiner.push(f)
    err = _trans_err(refiner.poses().world_from_cam0, prob.world_from_cam0_true)
    assert np.isfinite(err).all() and err.max() < 0.2


def _without_pose(f):
    return replace(f, world_from_cam0=None, uv_inliers=np.zeros((0, 2)), points_in_world=np.zeros((0, 3)),
                   num_inliers=None)


def test_a_late_global_pose_put_into_the_window_pulls_the_next_frames_onto_it():
    prob = make_synthetic_problem(30, np.random.default_rng(11), no_pose_fraction=0.0, outlier_fraction=0.0,
                                  odom_trans_sigma_m=0.002, odom_scale_bias=0.001, odom_rot_sigma_rad=0.0002)
    truth = prob.world_from_cam0_true
    frames = [_without_pose(f) if 2 <= k else f for k, f in enumerate(prob.frames)]
    # Frames 0-1 have global poses 40 cm off, the others none; frame 8's comes in after frame 12.
    off = np.eye(4)
    off[:3, 3] = [0.4, 0.0, 0.0]
    frames[0] = replace(frames[0], world_from_cam0=off @ frames[0].world_from_cam0,
                        points_in_world=frames[0].points_in_world + off[:3, 3])
    frames[1] = replace(frames[1], world_from_cam0=off @ frames[1].world_from_cam0,
                        points_in_world=frames[1].points_in_world + off[:3, 3])
    refiner = FixedLagRefiner(PRESETS["pgba_online"], window=10)
    before = [refiner.push(f) for f in frames[:13]]
    err_before = np.linalg.norm(before[12].world_from_cam0[:3, 3] - truth[12][:3, 3])
    assert err_before > 0.3
    f8 = prob.frames[8]
    assert refiner.estimate(f8.stamp_ns) is not None
    assert refiner.update_global(f8.stamp_ns, f8.world_from_cam0, f8.uv_inliers, f8.points_in_world)
    after = refiner.push(frames[13])
    # Two frames 40 cm off against one right: least squares ends halfway (about 0.2 m after a few pushes).
    assert np.linalg.norm(after.world_from_cam0[:3, 3] - truth[13][:3, 3]) < 0.7 * err_before
    assert refiner.stats["late_globals"] == 1
    # A frame that left the window (or never came) is not changed.
    assert not refiner.update_global(frames[0].stamp_ns, f8.world_from_cam0, f8.uv_inliers, f8.points_in_world)
    assert not refiner.update_global(10**18, f8.world_from_cam0, f8.uv_inliers, f8.points_in_world)
    assert refiner.estimate(frames[0].stamp_ns) is None


def _online_refiner(prob, missing_odometry=(), config=None):
    """An OnlineRefiner fed the problem's odometry (chained relative poses), except for the given frames."""
    from cyberloc_ros.online_refiner import OnlineRefiner

    refiner = OnlineRefiner(CAM, config)
    odom = np.eye(4)
    for k, f in enumerate(prob.frames):
        if k:
            odom = odom @ f.cam_prev_from_cam
        if k not in missing_odometry:
            refiner.add_odometry(f.stamp_ns, odom)
    return refiner


def _candidate(f, map_id="a"):
    """The problem frame's global pose and 2D-3D inliers as a map candidate."""
    return Candidate(map_id=map_id, world_from_cam0=f.world_from_cam0, num_inliers=len(f.uv_inliers),
                     uv_inliers=f.uv_inliers, points_in_world=f.points_in_world)


def test_online_refiner_takes_the_late_candidate_nearest_its_frame_and_only_for_past_frames():
    prob = make_synthetic_problem(12, np.random.default_rng(12), no_pose_fraction=0.0, outlier_fraction=0.0)
    refiner = _online_refiner(prob)
    cand = [_candidate(f) for f in prob.frames]
    for k in range(6):
        refiner.add_frame(prob.frames[k].stamp_ns, cand[k] if k == 0 else None, None)
    f3 = prob.frames[3]
    far = np.eye(4)
    far[:3, 3] = [3.0, 0.0, 0.0]
    wrong = Candidate(map_id="b", world_from_cam0=far @ f3.world_from_cam0, num_inliers=500,
                      uv_inliers=f3.uv_inliers, points_in_world=f3.points_in_world + far[:3, 3])
    failed = Candidate(map_id="c", world_from_cam0=None, failure="too few 2D-3D matches")
    used = refiner.add_late_global(f3.stamp_ns, [wrong, cand[3], failed])
    assert used is cand[3]  # the 500-inlier candidate is 3 m from the frame's estimate
    assert refiner.add_late_global(prob.frames[5].stamp_ns, [cand[5]]) is None  # the newest: not late
    assert refiner.add_late_global(prob.frames[3].stamp_ns, [wrong]) is None


def test_odometry_scale_is_estimated_from_distant_global_poses_and_ignores_a_wrong_one():
    from cyberloc_ros.online_refiner import OdometryScale

    rng = np.random.default_rng(5)
    t = np.arange(0.0, 120.0, 0.75)
    path = np.column_stack([t, 20 * np.sin(t / 40), np.zeros_like(t)])  # a curved road, 0.75 m per frame
    odom = 0.994 * path  # the VIO is 0.6 % short
    est = OdometryScale()
    for k, (o, m) in enumerate(zip(odom, path)):
        if k < 9:
            assert est.value == 1.0  # the chords (5 m and longer) do not weigh one 7 m chord yet
        est.add_fix(o, m + rng.normal(0, 0.04, 3) + (np.array([6.0, 0, 0]) if k == 60 else 0.0))
    assert abs(est.value * 0.994 - 1.0) < 0.001, est.value
    assert est.rejected >= 1 and est.samples > 50
    with pytest.raises(RefineError, match="odometry scale"):
        OdometryScale(min_baseline_m=0.0)


def test_odometry_scale_keeps_bounded_fixes_and_pairs_on_a_drive_that_loops_and_still_estimates_the_scale():
    from cyberloc_ros.online_refiner import OdometryScale

    rng = np.random.default_rng(6)
    lap = np.column_stack([np.linspace(0.0, 22.0, 60), np.zeros(60), np.zeros(60)])  # a 22 m loop, driven again
    est = OdometryScale()
    assert est.max_fixes == 151  # the 1 m-spaced fixes of a straight 150 m
    sizes = []
    for _ in range(40):
        for m in lap:
            est.add_fix(0.99 * m, m + rng.normal(0, 0.02, 3))  # the VIO is 1 % short
        sizes.append((len(est._fixes), est.samples))
    assert max(f for f, _ in sizes) == len(est._fixes) == 151
    pairs = [p for _, p in sizes]
    assert max(pairs[-10:]) <= 1.01 * max(pairs[10:20])  # bounded: no longer growing, lap after lap
    assert abs(est.value * 0.99 - 1.0) < 0.002, est.value
    with pytest.raises(RefineError, match="max_fixes 1"):
        OdometryScale(max_fixes=1)


def test_a_new_scale_estimate_rescales_the_odometry_links_still_in_the_window(monkeypatch):
    import cyberloc_ros.online_refiner as online

    prob = make_synthetic_problem(40, np.random.default_rng(15), no_pose_fraction=0.0, outlier_fraction=0.0,
                                  odom_scale_bias=0.0, odom_trans_sigma_m=0.0005, odom_rot_sigma_rad=1e-4,
                                  map_offset_sigma_m=0.005, map_rot_sigma_rad=2e-4)
    truth = prob.world_from_cam0_true

    def newest_error(estimate: bool, rescale: bool) -> float:
        monkeypatch.setattr(online, "SCALE_UPDATE_TOLERANCE", 1e-4 if rescale else np.inf)
        refiner = online.OnlineRefiner(CAM, online.OnlineRefinerConfig(estimate_odometry_scale=estimate))
        odom = np.eye(4)
        for k, f in enumerate(prob.frames):
            if k:
                step = f.cam_prev_from_cam.copy()
                step[:3, 3] *= 0.99  # the VIO is 1 % short
                odom = odom @ step
            refiner.add_odometry(f.stamp_ns, odom)
        # Global poses at frames 0 and 12 only; frame 12's comes late (when frame 20 is the newest), as a
        # real-time keyframe result: frames 13-20 were chained before any scale estimate existed.
        exact = {k: replace(_candidate(prob.frames[k]), world_from_cam0=truth[k]) for k in (0, 12)}
        for k, f in enumerate(prob.frames[:30]):
            if k == 21:
                assert refiner.add_late_global(prob.frames[12].stamp_ns, [exact[12]]) is not None
            pose = refiner.add_frame(f.stamp_ns, exact[0] if k == 0 else None, None).pose
        if estimate:
            assert abs(refiner.scale.value * 0.99 - 1.0) < 1e-3, refiner.scale.value
        return float(np.linalg.norm(pose.world_from_cam0[:3, 3] - truth[29][:3, 3]))

    raw, new_links_only, rescaled = newest_error(False, False), newest_error(True, False), newest_error(True, True)
    # 17 m after frame 12 at 1 % short: about 17 cm off on the raw odometry; scaling only the links pushed
    # after the estimate leaves the 8 before it; rescaling those too takes the rest.
    assert raw > 0.12, (raw, new_links_only, rescaled)
    assert rescaled < new_links_only - 0.04 and rescaled < 0.45 * raw, (raw, new_links_only, rescaled)


def test_covariance_scale_matches_the_published_covariance_to_the_innovations_per_camera_axis():
    from cyberloc_ros.geometry import make_transform
    from cyberloc_ros.online_refiner import CovarianceScale
    from cyberloc_ros.refinement import RefinedPose

    rng = np.random.default_rng(17)
    scale = CovarianceScale(min_samples=5, samples=400)
    design = np.diag([0.10, 0.10, 0.10]) ** 2  # published: 10 cm on every axis
    true_sigma = np.array([0.02, 0.01, 0.04])  # the errors: 2 cm across, 1 cm vertical, 4 cm along the road
    for _ in range(4):
        scale.add(rng.normal(0.0, true_sigma), design)
    assert np.all(scale.factors == 1.0)  # too few innovations yet
    for _ in range(396):
        scale.add(rng.normal(0.0, true_sigma), design)
    np.testing.assert_allclose(np.sqrt(scale.factors) * 0.10, true_sigma, rtol=0.15)
    # Applied to a pose looking along the map's y axis (camera z = map y, camera x = map -x, camera y = map -z).
    r = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
    pose = RefinedPose(stamp_ns=1, world_from_cam0=make_transform(r, [0.0, 0.0, 0.0]),
                       covariance_ros=np.diag([0.01] * 3 + [1e-4] * 3))
    sig = np.sqrt(np.diag(scale.apply(pose).covariance_ros))
    np.testing.assert_allclose(sig[:3], np.array([true_sigma[0], true_sigma[2], true_sigma[1]]), rtol=0.15)
    np.testing.assert_allclose(sig[3:], 0.01 * np.sqrt(scale.value))
    with pytest.raises(RefineError, match="covariance scale"):
        CovarianceScale(min_samples=0)


def test_online_refiner_scales_its_published_covariance_by_the_late_global_poses_innovations():
    from cyberloc_ros.online_refiner import OnlineRefiner, OnlineRefinerConfig

    prob = make_synthetic_problem(60, np.random.default_rng(18), no_pose_fraction=0.0, outlier_fraction=0.0)
    sigmas = {}
    for calibrate in (True, False):
        refiner = OnlineRefiner(CAM, OnlineRefinerConfig(calibrate_covariance=calibrate))
        odom = np.eye(4)
        for k, f in enumerate(prob.frames):
            if k:
                odom = odom @ f.cam_prev_from_cam
            refiner.add_odometry(f.stamp_ns, odom)
        out = []
        for k, f in enumerate(prob.frames):
            if k % 6 == 3 and k > 6:  # every 6th frame's global pose comes 3 frames late
                refiner.add_late_global(prob.frames[k - 3].stamp_ns, [_candidate(prob.frames[k - 3])])
            out.append(refiner.add_frame(f.stamp_ns, _candidate(f) if k == 0 else None, None).pose)
        sigmas[calibrate] = np.sqrt(np.diag(out[-1].covariance_ros)[:3])
        if calibrate:
            assert refiner.covariance_scale.samples >= 5
            factors = refiner.covariance_scale.factors
    assert not np.allclose(sigmas[True], sigmas[False])
    assert np.all(factors != 1.0)


def test_fixed_lag_refiner_scale_odometry_scales_only_the_links_in_the_window():
    prob = make_synthetic_problem(10, np.random.default_rng(16), no_pose_fraction=0.0, outlier_fraction=0.0)
    refiner = FixedLagRefiner(PRESETS["pgo"], window=4)
    for f in prob.frames[:8]:
        refiner.push(f)
    before = {b: [e.cam_a_from_cam_b.copy() for e in es] for b, es in refiner._edges.items()}
    assert refiner.scale_odometry(1.02) == sum(len(v) for v in before.values()) > 0
    for b, es in refiner._edges.items():
        for e, z in zip(es, before[b]):
            np.testing.assert_allclose(e.cam_a_from_cam_b[:3, 3], 1.02 * z[:3, 3])
            np.testing.assert_allclose(e.cam_a_from_cam_b[:3, :3], z[:3, :3])
    with pytest.raises(RefineError, match="positive"):
        refiner.scale_odometry(0.0)


def test_online_refiner_backfills_the_frames_before_the_first_global_pose_once_and_in_order():
    prob = make_synthetic_problem(12, np.random.default_rng(13), no_pose_fraction=0.0, outlier_fraction=0.0)
    truth = prob.world_from_cam0_true
    refiner = _online_refiner(prob)
    results = [refiner.add_frame(f.stamp_ns, None if k < 5 else _candidate(f), None)
               for k, f in enumerate(prob.frames)]
    assert all(r.pose.world_from_cam0 is None and not r.backfill for r in results[:5])
    back = results[5].backfill
    assert [p.stamp_ns for p in back] == [f.stamp_ns for f in prob.frames[:5]]
    for p, k in zip(back, range(5)):
        assert np.linalg.norm(p.world_from_cam0[:3, 3] - truth[k][:3, 3]) < 0.3
        assert p.covariance_ros.shape == (6, 6)
    assert not any(r.backfill for r in results[6:])


def test_a_frame_without_odometry_does_not_cut_the_chain_of_the_next_frames():
    prob = make_synthetic_problem(12, np.random.default_rng(14), no_pose_fraction=0.0, outlier_fraction=0.0)
    truth = prob.world_from_cam0_true
    refiner = _online_refiner(prob, missing_odometry={6})  # the VIO has no pose for frame 6
    out = [refiner.add_frame(f.stamp_ns, None if k > 2 else _candidate(f), None).pose
           for k, f in enumerate(prob.frames)]
    assert out[6].world_from_cam0 is None  # nothing links it: no odometry, no global pose
    for k in range(7, 12):  # chained from frame 5 across the gap
        assert out[k].world_from_cam0 is not None
        assert np.linalg.norm(out[k].world_from_cam0[:3, 3] - truth[k][:3, 3]) < 0.5


def test_fixed_lag_refiner_rejects_out_of_order_stamps(problem):
    refiner = FixedLagRefiner(PRESETS["pgo"], window=5)
    refiner.push(problem.frames[1])
    with pytest.raises(RefineError, match="not after"):
        refiner.push(problem.frames[0])


# ---------------------------------------------------------------------------------- polishing

def test_polishing_prunes_correspondences_far_from_the_refined_pose_and_resolves_the_map_pose(rng):
    _, pose, _, uv, pts = _scene(rng, n=120)
    truth = pose.matrix()
    uv = uv + rng.normal(size=uv.shape) * 0.5
    # 40 matches that agree with another place (a pose 3 m away) pull a plain solve off.
    wrong_pose = pose.compose(gtsam.Pose3(gtsam.Rot3.Rz(0.05), np.array([3.0, 0.0, 0.5]))).matrix()
    pc = np.column_stack([rng.uniform(-4, 4, (40, 2)), rng.uniform(5, 30, 40)])
    uv_bad = CAM.project(pc)
    pts_bad = pc @ wrong_pose[:3, :3].T + wrong_pose[:3, 3]
    biased, _ = solve_pose_from_points(truth, np.vstack([uv, uv_bad]), np.vstack([pts, pts_bad]), CAM)
    assert np.linalg.norm(biased[:3, 3] - truth[:3, 3]) > 0.3
    cand = Candidate(map_id="m1", world_from_cam0=biased, num_inliers=160, uv_inliers=np.vstack([uv, uv_bad]),
                     points_in_world=np.vstack([pts, pts_bad]))
    failed = Candidate(map_id="m2", world_from_cam0=None, failure="no retrieval")
    refined = gtsam.Pose3(truth).retract(np.array([5e-4, -3e-4, 2e-4, 0.01, -0.008, 0.006])).matrix()
    polished = polish_candidates(refined, [cand, failed], CAM)
    assert polished[1] is failed
    assert polished[0].num_inliers == 120 and polished[0].stats["polish_total"] == 160
    assert np.linalg.norm(polished[0].world_from_cam0[:3, 3] - truth[:3, 3]) < 0.02
    # Frame-level helper: frames without a refined pose pass through unchanged.
    res = refine_batch([RefineFrame(stamp_ns=7, camera=CAM, world_from_cam0=refined)], PRESETS["pgo"],
                       compute_covariance=False)
    out = polish_frames(res, [FrameCandidates(stamp_ns=7, candidates=(cand,)),
                              FrameCandidates(stamp_ns=8, candidates=(cand,))], CAM)
    assert out[0].candidates[0].num_inliers == 120 and out[1].candidates[0] is cand


def test_polishing_reports_a_failure_when_too_few_matches_agree_with_the_refined_pose(rng):
    _, pose, _, uv, pts = _scene(rng, n=30)
    far = pose.compose(gtsam.Pose3(gtsam.Rot3(), np.array([5.0, 0.0, 0.0]))).matrix()
    cand = Candidate(map_id="m1", world_from_cam0=pose.matrix(), num_inliers=30, uv_inliers=uv, points_in_world=pts)
    out = polish_candidates(far, [cand], CAM)[0]
    assert not out.ok and "polish" in out.failure


def test_refine_frame_from_candidate_takes_the_pose_and_inliers_or_nothing_on_failure(rng):
    uv = rng.uniform(0, 400, (20, 2))
    pts = rng.uniform(-5, 5, (20, 3)) + [0, 0, 10]
    ok = Candidate(map_id="m", world_from_cam0=np.eye(4), num_inliers=25, uv_inliers=uv, points_in_world=pts)
    frame = RefineFrame.from_candidate(5, ok, CAM, cam_prev_from_cam=np.eye(4))
    assert frame.has_pose and frame.num_inliers == 25 and len(frame.uv_inliers) == 20
    failed = RefineFrame.from_candidate(5, Candidate(map_id="m", world_from_cam0=None, failure="pnp"), CAM)
    assert not failed.has_pose and failed.num_inliers == 0 and failed.cam_prev_from_cam is None


def _mistracks(matches: TwoViewMatches, step: np.ndarray, n: int) -> TwoViewMatches:
    """`n` wrong pairings of the matches' pixels (each at least 4 px off the step's epipolar geometry)."""
    from cyberloc_ros.twoview import sampson_errors_px

    uv_b = np.roll(matches.uv_b, 7, axis=0)
    far = np.flatnonzero(sampson_errors_px(np.linalg.inv(step), matches.uv_a, uv_b, CAM, CAM) > 4.0)[:n]
    assert len(far) == n
    return TwoViewMatches(stamp_a_ns=matches.stamp_a_ns, stamp_b_ns=matches.stamp_b_ns, uv_a=matches.uv_a[far],
                          uv_b=uv_b[far])


def test_online_refiner_drops_2d2d_matches_that_disagree_with_the_odometry_step():
    """Tracks that a wrong essential matrix let through (far off the odometry step's epipolar geometry) never
    reach the window; a pair left with too few matches gets none."""
    from cyberloc_ros.online_refiner import OnlineRefiner, OnlineRefinerConfig

    prob = make_synthetic_problem(6, np.random.default_rng(5), no_pose_fraction=0.0, outlier_fraction=0.0,
                                  pixel_sigma=0.3, odom_rot_sigma_rad=1e-4, odom_trans_sigma_m=1e-3,
                                  match_outlier_fraction=0.0)
    f1, f2 = prob.frames[1], prob.frames[2]
    good = f1.matches_prev
    assert good is not None and len(good) >= 60
    bad = _mistracks(good, f1.cam_prev_from_cam, 20)
    mixed = TwoViewMatches(stamp_a_ns=good.stamp_a_ns, stamp_b_ns=good.stamp_b_ns,
                           uv_a=np.vstack([good.uv_a, bad.uv_a]), uv_b=np.vstack([good.uv_b, bad.uv_b]))

    def run(gate):
        refiner = OnlineRefiner(CAM, OnlineRefinerConfig(odometry_epipolar_gate_px=gate))
        odom = np.eye(4)
        for k, f in enumerate(prob.frames[:3]):
            if k:
                odom = odom @ f.cam_prev_from_cam
            refiner.add_odometry(f.stamp_ns, odom)
        refiner.add_frame(prob.frames[0].stamp_ns, _candidate(prob.frames[0]), None)
        refiner.add_frame(f1.stamp_ns, None, mixed)
        return refiner

    gated = run(2.0)
    assert 20 <= gated.gated_matches <= 20 + len(good) // 10 and gated.gated_pairs == 0
    assert run(None).gated_matches == 0
    # Only mis-tracks: nothing is left for the pair.
    refiner = run(2.0)
    refiner.add_frame(f2.stamp_ns, None, _mistracks(f2.matches_prev, f2.cam_prev_from_cam, 20))
    assert refiner.gated_pairs == 1
    with pytest.raises(RefineError, match="odometry_epipolar_gate_px"):
        OnlineRefinerConfig(odometry_epipolar_gate_px=0.0)


def test_covariance_scale_takes_the_global_poses_own_variance_out_of_the_innovations():
    from cyberloc_ros.online_refiner import CovarianceScale

    rng = np.random.default_rng(23)
    design = np.diag([0.10, 0.10, 0.10]) ** 2
    published = np.array([0.02, 0.01, 0.03])   # the published poses' true errors
    keyframe = np.array([0.02, 0.005, 0.04])   # the keyframe results' own errors (also in every innovation)
    scale = CovarianceScale(min_samples=5, samples=2000)
    for _ in range(2000):
        scale.add(rng.normal(0.0, published) + rng.normal(0.0, keyframe), design)
    np.testing.assert_allclose(np.sqrt(scale.factors) * 0.10, np.hypot(published, keyframe), rtol=0.1)
    scale.set_keyframe_variance(keyframe ** 2)
    sigma = np.sqrt(scale.factors) * 0.10
    np.testing.assert_allclose(sigma[:2], published[:2], rtol=0.12)
    # Along z the keyframe results explain 64 % of the innovations: the share left is 0.36, above the floor.
    np.testing.assert_allclose(sigma[2], published[2], rtol=0.12)
    # A keyframe variance larger than the innovations' own (a bad estimate) cuts to no less than min_share.
    scale.set_keyframe_variance(np.full(3, 1.0))
    np.testing.assert_allclose(scale.published_share, np.full(3, scale.min_share))
    scale.set_keyframe_variance(None)
    np.testing.assert_allclose(scale.published_share, np.ones(3))


def test_keyframe_scatter_recovers_the_global_poses_own_error_per_camera_axis_under_odometry_drift():
    from cyberloc_ros.geometry import make_transform
    from cyberloc_ros.online_refiner import KeyframeScatter

    def cam(h):
        """cam0 axes in the map for heading h: x right, y down, z forward (map (sin h, cos h, 0))."""
        z = np.array([np.sin(h), np.cos(h), 0.0])
        x = np.array([np.cos(h), -np.sin(h), 0.0])
        return np.c_[x, np.cross(z, x), z]

    rng = np.random.default_rng(31)
    sigma = np.array([0.02, 0.005, 0.01])  # across, vertical, along the road (camera x, y, z)
    scatter = KeyframeScatter()
    assert scatter.variance is None
    heading, pos, odo_pos, odo_heading = 0.0, np.zeros(3), np.zeros(3), 0.0
    for k in range(60):
        step = 7.0  # a keyframe result every 7 m, on a slowly turning road
        turn = 0.02 * np.sin(k / 6.0)
        heading += turn
        pos = pos + step * np.array([np.sin(heading), np.cos(heading), 0.0])
        # VIO: 0.4 % long, heading drifting 0.3 degrees per 100 m, height drifting 0.1 % of the distance
        odo_heading += turn + np.radians(0.3) / 100.0 * step
        odo_pos = odo_pos + 1.004 * step * np.array([np.sin(odo_heading), np.cos(odo_heading), 0.001])
        r = cam(heading)
        result = make_transform(r, pos + r @ rng.normal(0.0, sigma))
        scatter.add(result, make_transform(cam(odo_heading), odo_pos), 1.0 / 1.004)
    np.testing.assert_allclose(np.sqrt(scatter.variance), sigma, rtol=0.4)
    scatter.restart()  # a new odometry: the fixes go, the estimate (a property of the maps) stays
    assert scatter.variance is not None
    with pytest.raises(RefineError, match="keyframe scatter"):
        KeyframeScatter(min_fixes=3)


def _shifted(f, shift_m, map_id="look-alike"):
    """The frame's candidate placed `shift_m` along the map's x axis, its 2D-3D points with it (a look-alike place)."""
    t = np.eye(4)
    t[:3, 3] = [shift_m, 0.0, 0.0]
    return Candidate(map_id=map_id, world_from_cam0=t @ f.world_from_cam0, num_inliers=len(f.uv_inliers),
                     uv_inliers=f.uv_inliers, points_in_world=f.points_in_world + t[:3, 3])


def _drive_with_a_wrong_first_fix(relocalize: bool, fixes_every: int = 6) -> tuple[list, object, object]:
    from cyberloc_ros.online_refiner import OnlineRefinerConfig

    prob = make_synthetic_problem(70, np.random.default_rng(31), no_pose_fraction=0.0, outlier_fraction=0.0,
                                  odom_scale_bias=0.0)
    refiner = _online_refiner(prob, config=OnlineRefinerConfig(relocalize=relocalize, estimate_odometry_scale=False))
    errors = []
    for k, f in enumerate(prob.frames):
        # The drive starts on a look-alike place 70 m off; later, full localizations every few frames are right.
        selected = _shifted(f, 70.0) if k == 0 else _candidate(f) if k % fixes_every == 0 else None
        pose = refiner.add_frame(f.stamp_ns, selected, None).pose
        errors.append(np.linalg.norm(pose.world_from_cam0[:3, 3] - f.world_from_cam0[:3, 3]))
    return errors, refiner, prob


def test_a_wrong_first_fix_is_left_once_several_later_global_poses_place_the_drive_elsewhere_consistently():
    stuck, _, _ = _drive_with_a_wrong_first_fix(relocalize=False)
    assert min(stuck[30:]) > 10.0  # without it, every correct pose is an outlier to the window: the drive stays off
    errors, refiner, _ = _drive_with_a_wrong_first_fix(relocalize=True)
    assert refiner.relocalizations == 1
    assert max(errors[30:]) < 0.3, np.round(errors, 2)  # the synthetic fixes and odometry are a few cm off
    # The vote needs 3 places 3 m apart (fixes every 6 m here): the third correct fix, frame 18, restarts it.
    assert min(errors[:18]) > 10.0 and errors[18] < 0.3


def test_look_alike_fixes_that_agree_with_each_other_do_not_move_a_trajectory_its_own_poses_support():
    prob = make_synthetic_problem(80, np.random.default_rng(32), no_pose_fraction=0.0, outlier_fraction=0.0)
    refiner = _online_refiner(prob)
    errors = []
    for k, f in enumerate(prob.frames):
        # Right fixes every 2 frames; every 7th frame a repeating facade 12 m on gives a fix just as consistent.
        selected = _shifted(f, 12.0) if k % 7 == 6 else _candidate(f) if k % 2 == 0 else None
        pose = refiner.add_frame(f.stamp_ns, selected, None).pose
        errors.append(np.linalg.norm(pose.world_from_cam0[:3, 3] - f.world_from_cam0[:3, 3]))
    assert refiner.relocalizations == 0
    assert max(errors) < 1.0


def test_relocalization_vote_settings_are_checked():
    from cyberloc_ros.online_refiner import OnlineRefinerConfig

    with pytest.raises(RefineError, match="relocalization settings"):
        OnlineRefinerConfig(relocalize_min_votes=1)
    with pytest.raises(RefineError, match="relocalization settings"):
        OnlineRefinerConfig(relocalize_gate_m=0.0)


def test_at_a_real_rate_late_keyframe_results_vote_too_and_the_drive_continues_from_the_one_that_relocalizes():
    prob = make_synthetic_problem(70, np.random.default_rng(33), no_pose_fraction=0.0, outlier_fraction=0.0,
                                  odom_scale_bias=0.0)
    refiner = _online_refiner(prob)
    errors, used = [], []
    for k, f in enumerate(prob.frames):
        if k >= 9 and k % 6 == 3:  # the full localization of frame k - 3 comes now, right (the first fix was not)
            used.append(refiner.add_late_global(prob.frames[k - 3].stamp_ns, [_candidate(prob.frames[k - 3])]))
        pose = refiner.add_frame(f.stamp_ns, _shifted(f, 70.0) if k == 0 else None, None).pose
        errors.append(np.linalg.norm(pose.world_from_cam0[:3, 3] - f.world_from_cam0[:3, 3]))
    assert refiner.relocalizations == 1
    assert all(u is None for u in used[:2]) and used[2] is not None  # the third vote relocalizes (frame 18)
    # from there on the odometry (2 cm a frame of noise here) chains it between the late results
    assert min(errors[:21]) > 10.0 and max(errors[21:]) < 0.5, np.round(errors, 2)
