"""Map tracking between keyframes, on a textured plane rendered by homographies (known poses)."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from cyberloc_ros.camera import PinholeCamera, StereoRig
from cyberloc_ros.features import match_descriptor_groups, match_descriptor_groups_guided
from cyberloc_ros.geometry import invert_transform
from cyberloc_ros.tracking import MapTracker, TrackingConfig, TrackingError, seed_rows, spread_rows

W, H = 640, 360
CAM = PinholeCamera(fx=400.0, fy=400.0, cx=320.0, cy=180.0, width=W, height=H)
CAM1_FROM_CAM0 = np.eye(4)
CAM1_FROM_CAM0[0, 3] = -0.3
RIG = StereoRig(cam0=CAM, cam1=CAM, cam1_from_cam0=CAM1_FROM_CAM0)
PLANE_Z = 10.0  # a wall 10 m ahead, facing the camera
TEX_M_PER_PX = 0.02
TEX_HALF_M = 15.0


def _texture() -> np.ndarray:
    rng = np.random.default_rng(3)
    n = int(2 * TEX_HALF_M / TEX_M_PER_PX)
    tex = rng.random((n, n)).astype(np.float32)
    tex = cv2.GaussianBlur(tex, (0, 0), 2.0)
    tex = (tex - tex.min()) / (tex.max() - tex.min())
    return (tex * 255).astype(np.uint8)


TEXTURE = _texture()


def _pose(x: float, y: float, z: float, yaw_deg: float) -> np.ndarray:
    """world_from_cam0: position and a rotation about the camera's y axis."""
    a = np.deg2rad(yaw_deg)
    t = np.eye(4)
    t[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    t[:3, 3] = [x, y, z]
    return t


def _render(world_from_cam0: np.ndarray, cam_from_cam0: np.ndarray = np.eye(4)) -> np.ndarray:
    """The wall as seen by a camera: texture pixel -> plane point -> image pixel, one homography."""
    cam_from_world = cam_from_cam0 @ invert_transform(world_from_cam0)
    r, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    # plane point (X, Y, PLANE_Z) with X = s*u - half, Y = s*v - half
    s, h = TEX_M_PER_PX, TEX_HALF_M
    world_from_tex = np.array([[s, 0, -h], [0, s, -h], [0, 0, PLANE_Z]])  # columns: u, v, 1 -> X, Y, Z
    cam_from_tex = r @ world_from_tex
    cam_from_tex[:, 2] += t
    homography = CAM.K @ cam_from_tex
    return cv2.warpPerspective(TEXTURE, homography, (W, H), flags=cv2.INTER_LINEAR)


def _frame(world_from_cam0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return _render(world_from_cam0), _render(world_from_cam0, CAM1_FROM_CAM0)


def _seeds(world_from_cam0: np.ndarray, image0: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Corners of cam0 back-projected onto the wall; the same points' pixels in cam1."""
    uv0 = cv2.goodFeaturesToTrack(image0, 300, 0.01, 12).reshape(-1, 2).astype(np.float64)
    rays = np.c_[(uv0[:, 0] - CAM.cx) / CAM.fx, (uv0[:, 1] - CAM.cy) / CAM.fy, np.ones(len(uv0))]
    rays_w = rays @ world_from_cam0[:3, :3].T
    o = world_from_cam0[:3, 3]
    depth = (PLANE_Z - o[2]) / rays_w[:, 2]
    pts = o + rays_w * depth[:, None]
    c1 = CAM1_FROM_CAM0 @ invert_transform(world_from_cam0)
    p1 = pts @ c1[:3, :3].T + c1[:3, 3]
    uv1 = np.c_[CAM.fx * p1[:, 0] / p1[:, 2] + CAM.cx, CAM.fy * p1[:, 1] / p1[:, 2] + CAM.cy]
    inside = (uv1[:, 0] > 20) & (uv1[:, 0] < W - 20)
    return [uv0, uv1[inside]], [pts, pts[inside]]


def _assert_pose_close(estimate: np.ndarray, truth: np.ndarray, metres: float, degrees: float) -> None:
    d = invert_transform(truth) @ estimate
    angle = np.rad2deg(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1)))
    assert np.linalg.norm(d[:3, 3]) < metres and angle < degrees, (np.linalg.norm(d[:3, 3]), angle)


POSES = [_pose(0.1 * k, 0.02 * k, 0.4 * k, 0.3 * k) for k in range(5)]
STAMPS = [1_000_000_000 + 100_000_000 * k for k in range(5)]


def test_tracked_candidate_follows_the_keyframe_inliers_to_the_next_frame() -> None:
    tracker = MapTracker(["mapA", "mapB"], RIG)
    first = tracker.push(STAMPS[0], *_frame(POSES[0]))
    assert all(c.world_from_cam0 is None and "not tracked yet" in c.failure for c in first.candidates)
    assert first.consecutive is None
    tracker.reseed(STAMPS[0], {"mapA": _seeds(POSES[0], _frame(POSES[0])[0])})
    out = tracker.push(STAMPS[1], *_frame(POSES[1]))
    a, b = out.candidates
    assert b.world_from_cam0 is None and "not tracked yet" in b.failure  # mapB was never seeded
    assert a.ok and a.num_inliers > 250
    _assert_pose_close(a.world_from_cam0, POSES[1], metres=0.02, degrees=0.1)
    assert a.uv_inliers.shape == (len(a.points_in_world), 2) and len(a.uv_inliers) > 150
    assert out.consecutive is not None and len(out.consecutive) > 100
    assert (out.consecutive.stamp_a_ns, out.consecutive.stamp_b_ns) == (STAMPS[0], STAMPS[1])


def test_a_late_keyframe_is_carried_over_the_buffered_frames_to_the_newest() -> None:
    tracker = MapTracker(["mapA"], RIG)
    for k in range(3):
        tracker.push(STAMPS[k], *_frame(POSES[k]))
    carried = tracker.reseed(STAMPS[0], {"mapA": _seeds(POSES[0], _frame(POSES[0])[0])})
    assert carried == 2 and tracker.seed_stamp("mapA") == STAMPS[0]
    _assert_pose_close(tracker.seed_pose("mapA"), POSES[0], metres=0.01, degrees=0.1)  # the seeds at their frame
    out = tracker.push(STAMPS[3], *_frame(POSES[3]))
    assert out.candidates[0].ok
    _assert_pose_close(out.candidates[0].world_from_cam0, POSES[3], metres=0.03, degrees=0.15)


def test_a_map_with_too_few_tracks_fails_with_a_reason_instead_of_a_pose() -> None:
    tracker = MapTracker(["mapA"], RIG, TrackingConfig(min_inliers=15))
    tracker.push(STAMPS[0], *_frame(POSES[0]))
    uvs, pts = _seeds(POSES[0], _frame(POSES[0])[0])
    tracker.reseed(STAMPS[0], {"mapA": ([uvs[0][:8], uvs[1][:0]], [pts[0][:8], pts[1][:0]])})
    c = tracker.push(STAMPS[1], *_frame(POSES[1])).candidates[0]
    assert c.world_from_cam0 is None and c.failure.startswith("tracking lost")


def test_tracker_rejects_stamps_that_do_not_increase_and_reseeds_of_unknown_frames() -> None:
    tracker = MapTracker(["mapA"], RIG)
    tracker.push(STAMPS[1], *_frame(POSES[1]))
    with pytest.raises(TrackingError, match="not after"):
        tracker.push(STAMPS[0], *_frame(POSES[0]))
    with pytest.raises(TrackingError, match="not among"):
        tracker.reseed(STAMPS[0], {"mapA": ([np.zeros((0, 2))] * 2, [np.zeros((0, 3))] * 2)})
    with pytest.raises(TrackingError, match="unknown map"):
        tracker.reseed(STAMPS[1], {"other": ([np.zeros((0, 2))] * 2, [np.zeros((0, 3))] * 2)})


def test_seed_rows_keep_one_row_per_query_keypoint_that_fits_the_pose() -> None:
    pts = np.array([[0.0, 0.0, 10.0], [1.0, 0.0, 10.0], [0.0, 1.0, 10.0], [1.0, 1.0, 10.0]])
    uv = np.c_[CAM.fx * pts[:, 0] / pts[:, 2] + CAM.cx, CAM.fy * pts[:, 1] / pts[:, 2] + CAM.cy]
    uv[2] += 10.0  # does not fit
    camera = np.zeros(4, np.int64)
    query_kp = np.array([0, 1, 2, 1])  # rows 1 and 3 share a query keypoint; row 1 fits better
    uv[3] = uv[1] + 0.5
    rows = seed_rows(uv, pts, camera, query_kp, np.eye(4), RIG, 3.0)
    assert rows.tolist() == [0, 1]


def test_spread_rows_take_the_image_cells_in_turn_and_keep_the_order() -> None:
    rng = np.random.default_rng(5)
    crowd = np.c_[rng.uniform(0, 80, 200), rng.uniform(0, 45, 200)]  # one corner of the image, crowded
    lone = np.array([[600.0, 300.0], [330.0, 20.0], [100.0, 340.0]])  # one pixel in each of three other cells
    uv = np.r_[crowd, lone]
    rows = spread_rows(uv, 20, W, H)
    assert len(rows) == 20 and np.all(np.diff(rows) > 0)
    assert {200, 201, 202} <= set(rows.tolist())  # every cell with pixels keeps some
    assert rows[:17].tolist() == list(range(17))  # the crowded cell gives its first ones
    assert spread_rows(uv, 500, W, H).tolist() == list(range(len(uv)))
    assert len(spread_rows(np.zeros((0, 2)), 10, W, H)) == 0
    with pytest.raises(TrackingError):
        spread_rows(uv, -1, W, H)
    with pytest.raises(TrackingError, match="real_time_max_seeds"):
        TrackingConfig(real_time_max_seeds=5, min_inliers=15)


def test_a_map_tracked_from_a_spread_subset_of_its_seeds_keeps_its_pose() -> None:
    uvs, pts = _seeds(POSES[0], _frame(POSES[0])[0])
    rows = [spread_rows(u, 40, W, H) for u in uvs]
    tracker = MapTracker(["mapA"], RIG)
    tracker.push(STAMPS[0], *_frame(POSES[0]))
    tracker.reseed(STAMPS[0], {"mapA": ([u[r] for u, r in zip(uvs, rows)], [p[r] for p, r in zip(pts, rows)])})
    c = tracker.push(STAMPS[1], *_frame(POSES[1])).candidates[0]
    assert c.ok and 30 <= c.num_inliers <= 80
    _assert_pose_close(c.world_from_cam0, POSES[1], metres=0.03, degrees=0.15)


def test_guided_matching_with_an_unbounded_radius_equals_brute_force_matching() -> None:
    rng = np.random.default_rng(7)
    a = rng.normal(size=(120, 32)).astype(np.float32)
    b = np.concatenate([a[rng.permutation(120)[:60]] + 0.3 * rng.normal(size=(60, 32)),
                        rng.normal(size=(90, 32))]).astype(np.float32)
    offsets = np.array([0, 50, 50, 150])
    uv_a, uv_b = rng.random((120, 2)) * 100, rng.random((150, 2)) * 100
    brute = match_descriptor_groups(a, b, offsets, 0.9, True)
    guided = match_descriptor_groups_guided(a, uv_a, b, uv_b, offsets, 1e6, 0.9, True)
    assert len(brute) > 10
    np.testing.assert_array_equal(guided, brute)


def test_guided_matching_ignores_descriptor_matches_outside_the_radius() -> None:
    a = np.eye(4, dtype=np.float32)
    b = np.eye(4, dtype=np.float32)
    uv_a = np.array([[0.0, 0], [100, 0], [200, 0], [300, 0]])
    uv_b = uv_a + [[1.0, 0], [50, 0], [2, 0], [np.nan, np.nan]]  # b1 too far, b3 not visible
    m = match_descriptor_groups_guided(a, uv_a, b, uv_b, np.array([0, 4]), 10.0, 0.8, True)
    assert m.tolist() == [[0, 0, 0], [2, 2, 0]]


def test_guided_matching_is_the_pairwise_definition_over_groups_with_duplicate_descriptors() -> None:
    rng = np.random.default_rng(21)
    a = rng.random((400, 16)).astype(np.float32)
    b = np.r_[a[:150] + rng.normal(0, 0.02, (150, 16)), rng.random((350, 16))].astype(np.float32)
    b[7] = a[3]  # exact duplicate descriptors: d2 can be 0 (or -0)
    uv_a = rng.uniform([0, 0], [W, H], (400, 2))
    uv_b = np.r_[uv_a[:150] + rng.normal(0, 3, (150, 2)), rng.uniform([0, 0], [W, H], (350, 2))]
    uv_b[rng.random(500) < 0.05] = np.nan
    offsets, radius, ratio = np.array([0, 200, 500]), 25.0, 0.9
    got = match_descriptor_groups_guided(a, uv_a, b, uv_b, offsets, radius, ratio, True)
    group_of = np.searchsorted(offsets, np.arange(500), side="right") - 1
    d2 = ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)
    near = np.linalg.norm(uv_a[:, None] - uv_b[None], axis=-1) <= radius  # NaN: never near
    want = []
    for i in range(400):
        for g in range(2):
            js = np.flatnonzero(near[i] & (group_of == g))
            if not len(js):
                continue
            o = js[np.argsort(d2[i, js], kind="stable")]
            if len(o) > 1 and not d2[i, o[0]] < ratio ** 2 * d2[i, o[1]] - 1e-6:
                continue
            j = o[0]
            mates = np.flatnonzero(near[:, j])
            if mates[np.argmin(d2[mates, j])] == i:
                want.append([i, j, g])
    want = sorted(want, key=lambda r: (r[2], r[0]))
    assert len(want) > 100 and got.tolist() == want


def test_odometry_anchor_moves_the_last_pose_by_the_odometry_and_goes_stale() -> None:
    from cyberloc_ros.records import Candidate
    from cyberloc_ros.tracking import OdometryAnchor

    def pose(x: float) -> np.ndarray:
        t = np.eye(4)
        t[0, 3] = x
        return t

    anchor = OdometryAnchor(min_inliers=15, max_age_s=5.0)
    assert anchor.prior(0, pose(0)) == {}
    weak = [Candidate(map_id="a", world_from_cam0=pose(1.0), num_inliers=3)]
    assert not anchor.update(1_000_000_000, weak, pose(0.0))  # too few inliers to anchor
    good = [Candidate(map_id="a", world_from_cam0=pose(10.0), num_inliers=100),
            Candidate(map_id="b", world_from_cam0=None, failure="PnP failed")]
    assert not anchor.update(1_000_000_000, good, None)  # no odometry at the frame
    assert anchor.update(1_000_000_000, good, pose(2.0))
    prior = anchor.prior(3_000_000_000, pose(5.0))  # moved 3 m by the odometry since the anchor
    assert set(prior) == {"a", "b"}  # a map without a pose borrows the best-supported one's
    np.testing.assert_allclose(prior["a"][:3, 3], [13.0, 0, 0])
    assert anchor.prior(7_000_000_000, pose(9.0)) == {}  # older than max_age_s
    assert anchor.prior(500_000_000, pose(1.0)) == {}  # before the anchor
    # As measurements for a later frame: only the maps solved at the anchor, with its inlier count.
    carried = anchor.carried(3_000_000_000, pose(5.0))
    assert set(carried) == {"a"} and carried["a"].num_inliers == 100 and len(carried["a"].uv_inliers) == 0
    np.testing.assert_allclose(carried["a"].world_from_cam0[:3, 3], [13.0, 0, 0])
    assert carried["a"].stats["odometry_carried_s"] == pytest.approx(2.0)
    assert anchor.carried(7_000_000_000, pose(9.0)) == {}
    anchor.reset()
    assert anchor.stamp_ns is None and anchor.carried(3_000_000_000, pose(5.0)) == {}


def test_a_tracked_pose_that_left_the_keyframe_moved_by_the_odometry_fails_and_its_tracks_go() -> None:
    from cyberloc_ros.records import Candidate
    from cyberloc_ros.tracking import OdometryAnchor, check_against_keyframe

    def pose(x: float, y: float = 0.0) -> np.ndarray:
        t = np.eye(4)
        t[:2, 3] = x, y
        return t

    cfg = TrackingConfig(max_deviation_m=0.5, deviation_per_m=0.02)
    keyframe = OdometryAnchor(min_inliers=15)
    tracked = [Candidate(map_id="a", world_from_cam0=pose(20.0, 0.4), num_inliers=150),   # 0.4 m off: kept
               Candidate(map_id="b", world_from_cam0=pose(20.0, 1.2), num_inliers=150),   # 1.2 m off: fails
               Candidate(map_id="c", world_from_cam0=None, failure="tracking lost")]
    assert check_against_keyframe(tracked, keyframe, 2_000_000_000, pose(10.0), cfg) == (tracked, [])  # no keyframe
    solved = [Candidate(map_id="a", world_from_cam0=pose(10.0), num_inliers=300),
              *(Candidate(map_id=m, world_from_cam0=None, failure="PnP failed") for m in "bc")]
    keyframe.update(1_000_000_000, solved, pose(0.0))  # b and c are checked against a's keyframe pose
    out, drop = check_against_keyframe(tracked, keyframe, 2_000_000_000, pose(10.0), cfg)  # 10 m driven: 0.7 m
    assert drop == ["b"] and out[0] is tracked[0] and out[2] is tracked[2]
    assert out[1].world_from_cam0 is None and "1.20 m from the last keyframe" in out[1].failure
    assert out[1].stats["deviation_m"] == pytest.approx(1.2)
    later = [Candidate(map_id="b", world_from_cam0=pose(50.0, 1.2), num_inliers=150)]
    far, drop = check_against_keyframe(later, keyframe, 4_000_000_000, pose(40.0), cfg)  # 40 m driven: 1.3 m
    assert drop == [] and far == later  # the bound grows with the odometry's drift
    off = TrackingConfig(max_deviation_m=None)
    assert check_against_keyframe(tracked, keyframe, 2_000_000_000, pose(10.0), off) == (tracked, [])


def test_tracks_that_drift_from_the_keyframe_moved_by_the_odometry_fail_whatever_the_keyframe_error() -> None:
    from cyberloc_ros.records import Candidate
    from cyberloc_ros.tracking import OdometryAnchor, TrackDrift

    def pose(x: float, y: float = 0.0) -> np.ndarray:
        t = np.eye(4)
        t[:2, 3] = x, y
        return t

    class Seeds:  # what TrackDrift reads of a MapTracker
        def __init__(self, stamps: dict, poses: dict) -> None:
            self.stamps, self.poses = stamps, poses

        def seed_stamp(self, m: str) -> int | None:
            return self.stamps.get(m)

        def seed_pose(self, m: str) -> np.ndarray | None:
            return self.poses.get(m)

    cfg = TrackingConfig(max_drift_m=0.04, drift_per_m=0.005)
    drift = TrackDrift(cfg)
    keyframe = OdometryAnchor(min_inliers=15)
    kf = 1_000_000_000
    # The keyframe's result for map a is 0.3 m off to the side of its seeds' own pose (say the seeds are right).
    keyframe.update(kf, [Candidate(map_id="a", world_from_cam0=pose(10.0, 0.3), num_inliers=300),
                         Candidate(map_id="b", world_from_cam0=pose(10.0), num_inliers=200)], pose(0.0))
    seeds = Seeds({"a": kf, "b": kf}, {"a": pose(10.0), "b": pose(10.0)})

    def tracked(ya: float, yb: float, x: float) -> list[Candidate]:
        return [Candidate(map_id="a", world_from_cam0=pose(x, ya), num_inliers=150),
                Candidate(map_id="b", world_from_cam0=pose(x, yb), num_inliers=150)]

    # 2 m on: a's tracked pose keeps its seeds' 0.3 m offset from the keyframe (no drift); b slid 3 cm: both kept.
    out, drop = drift.check(tracked(0.0, 0.03, 12.0), keyframe, kf + 100_000_000, pose(2.0), seeds)
    assert drop == [] and all(c.ok for c in out)
    # 10 m on (bound 0.04 + 0.05 m): a slid 8 cm from its seeds' offset (kept), b 12 cm (fails, tracks go).
    out, drop = drift.check(tracked(0.08, 0.12, 20.0), keyframe, kf + 500_000_000, pose(10.0), seeds)
    assert drop == ["b"] and out[0].ok and not out[1].ok
    assert "drifted 0.12 m" in out[1].failure and out[1].stats["drift_m"] == pytest.approx(0.12)
    # Without odometry, or with the check off, nothing is checked.
    assert drift.check(tracked(0.0, 5.0, 20.0), keyframe, kf + 600_000_000, None, seeds)[1] == []
    off = TrackDrift(TrackingConfig(max_drift_m=None))
    assert off.check(tracked(0.0, 5.0, 20.0), keyframe, kf + 600_000_000, pose(10.0), seeds)[1] == []
    # A map tracked from an older keyframe than the anchor's is referenced on its first frame after it.
    old = Seeds({"a": kf - 1_000_000_000}, {})
    fresh = TrackDrift(cfg)
    assert fresh.check(tracked(2.0, 0.0, 12.0)[:1], keyframe, kf + 100_000_000, pose(2.0), old)[1] == []
    assert fresh.check(tracked(2.03, 0.0, 13.0)[:1], keyframe, kf + 200_000_000, pose(3.0), old)[1] == []
    assert fresh.check(tracked(2.2, 0.0, 14.0)[:1], keyframe, kf + 300_000_000, pose(4.0), old)[1] == ["a"]



def test_tracks_aligned_to_their_keyframe_patch_do_not_drift_as_chained_flow_does() -> None:
    # 15 frames at 30 Hz towards the wall (5 m of its 10 m: the texture grows 2x): chained flow adds its sub-pixel
    # errors frame after frame; aligning each track's keyframe patch (scaled by the depth ratio) does not.
    poses = [_pose(0.03 * k, 0.01 * k, 0.35 * k, 0.2 * k) for k in range(16)]
    stamps = [1_000_000_000 + 33_333_333 * k for k in range(16)]
    errors, pose_errors = {}, {}
    for align in (False, True):
        tracker = MapTracker(["mapA"], RIG, TrackingConfig(align_to_keyframe=align, align_every_m=0.0))
        tracker.push(stamps[0], *_frame(poses[0]))
        tracker.reseed(stamps[0], {"mapA": _seeds(poses[0], _frame(poses[0])[0])})
        for k in range(1, 16):
            c = tracker.push(stamps[k], *_frame(poses[k])).candidates[0]
        assert c.ok and c.num_inliers >= 40
        in_cam = (invert_transform(poses[-1]) @ np.c_[c.points_in_world, np.ones(len(c.points_in_world))].T).T
        truth = np.c_[CAM.fx * in_cam[:, 0] / in_cam[:, 2] + CAM.cx, CAM.fy * in_cam[:, 1] / in_cam[:, 2] + CAM.cy]
        errors[align] = float(np.median(np.linalg.norm(truth - c.uv_inliers, axis=1)))
        pose_errors[align] = float(np.linalg.norm(c.world_from_cam0[:3, 3] - poses[-1][:3, 3]))
    assert errors[True] < 0.1 < 0.5 < errors[False], errors  # px (measured: 0.02 against 1.6)
    assert pose_errors[True] < 0.005 < pose_errors[False], pose_errors  # m (0.001 against 0.017)


def test_a_map_keeps_the_share_of_its_seeded_tracks_that_survive() -> None:
    tracker = MapTracker(["mapA", "mapB"], RIG)
    assert tracker.track_fraction() is None  # nothing tracked
    tracker.push(STAMPS[0], *_frame(POSES[0]))
    uvs, pts = _seeds(POSES[0], _frame(POSES[0])[0])
    tracker.reseed(STAMPS[0], {"mapA": (uvs, pts), "mapB": ([uvs[0][:30], uvs[1][:0]], [pts[0][:30], pts[1][:0]])})
    assert tracker.track_fraction() == 1.0
    tracker.push(STAMPS[1], *_frame(POSES[1]))
    n = tracker.num_tracks("mapA")
    assert tracker.track_fraction() == pytest.approx(n / (len(uvs[0]) + len(uvs[1])))  # the map with most tracks
