"""The keyframe policy and state machine (cyberloc_ros.keyframes), fed synthetic odometry: no images, no ROS."""
from __future__ import annotations

import math

import numpy as np
import pytest

from cyberloc_ros.datasets.synth_scene import rig
from cyberloc_ros.keyframes import KeyframeController, KeyframePolicy
from cyberloc_ros.localization import Correspondences
from cyberloc_ros.records import Candidate
from cyberloc_ros.tracking import TrackedFrame, TrackingConfig, TrackingError

NS = 1_000_000_000
BEND_RADIUS_M = 25.0


def _path_pose(s: float) -> np.ndarray:
    """cam0 pose (odom_from_cam0) at arc length `s` of a drive: 60 m straight, a 90 degree bend of radius 25 m,
    then straight again (camera z forward, y down, as the odometry gives it)."""
    straight, radius = 60.0, BEND_RADIUS_M
    bend = 0.5 * math.pi * radius
    if s <= straight:
        x, y, heading = s, 0.0, 0.0
    elif s <= straight + bend:
        a = (s - straight) / radius
        x, y, heading = straight + radius * math.sin(a), radius * (1 - math.cos(a)), a
    else:
        x, y, heading = straight + radius, radius + (s - straight - bend), 0.5 * math.pi
    fwd = np.array([math.cos(heading), math.sin(heading), 0.0])
    down = np.array([0.0, 0.0, -1.0])
    right = np.cross(down, fwd)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = right, down, fwd, [x, y, 1.6]
    return pose


def _keyframe_positions(config: TrackingConfig, rate_hz: float, speed_mps: float,
                        length_m: float = 200.0) -> list[float]:
    """Arc lengths of the frames the policy makes keyframes, on the drive at this frame rate and speed."""
    policy = KeyframePolicy(config)
    out = []
    n = int(length_m / speed_mps * rate_hz)
    for k in range(n):
        stamp = 5 * NS + int(round(k * NS / rate_hz))
        s = k * speed_mps / rate_hz
        if policy.step(stamp, odom_from_cam0=_path_pose(s)) is not None:
            policy.mark(stamp)
            out.append(s)
    return out


def test_keyframes_are_as_many_metres_apart_at_10_and_30_hz_and_at_7_and_27_m_per_s() -> None:
    cfg = TrackingConfig(keyframe_interval_s=10.0)  # distance and rotation decide, the seconds only bound
    runs = {(rate, speed): _keyframe_positions(cfg, rate, speed) for rate in (10.0, 30.0) for speed in (7.3, 27.0)}
    counts = {k: len(v) for k, v in runs.items()}
    spacing = {k: float(np.median(np.diff(v))) for k, v in runs.items()}
    # The same path gets about as many keyframes, however it is sampled (a per-second schedule gave almost four
    # times as many at 7.3 as at 27 m/s). A keyframe is the frame nearest the bound: off by at most half a step.
    assert max(counts.values()) <= 1.1 * min(counts.values()), counts
    for (rate, speed), value in spacing.items():
        assert abs(value - cfg.keyframe_distance_m) <= 0.5 * speed / rate + 0.01, ((rate, speed), spacing)
    # On the bend (10 degrees per 4.4 m) the rotation bound makes keyframes closer, at every rate and speed.
    bend = (62.0, 60.0 + 0.5 * math.pi * BEND_RADIUS_M - 5.0)
    for (rate, speed), positions in runs.items():
        on_bend = [b - a for a, b in zip(positions, positions[1:]) if bend[0] < a < bend[1]]
        assert on_bend and abs(float(np.median(on_bend)) - math.radians(10.0) * BEND_RADIUS_M) <= 0.5 * speed / rate \
            + 0.2, ((rate, speed), on_bend)


def test_the_seconds_bound_the_spacing_when_the_vehicle_is_slow_or_stopped() -> None:
    cfg = TrackingConfig(keyframe_interval_s=1.0, keyframe_distance_m=6.0)
    slow = _keyframe_positions(cfg, 10.0, 3.0, length_m=30.0)
    assert np.allclose(np.diff(slow), 3.0)  # 1 s at 3 m/s: 3 m, before the 6 m
    policy = KeyframePolicy(cfg)
    still = _path_pose(0.0)
    due = []
    for k in range(25):  # stopped for 2.4 s at 10 Hz
        stamp = k * NS // 10
        if policy.step(stamp, odom_from_cam0=still) is not None:
            policy.mark(stamp)
            due.append(stamp)
    assert due == [0, NS, 2 * NS]
    every = KeyframePolicy(TrackingConfig(keyframe_interval_s=0.0))
    every.step(0, odom_from_cam0=still)
    every.mark(0)
    assert every.step(NS // 30, odom_from_cam0=still) == "interval"  # 0 s: every frame a keyframe


def test_a_lost_frame_or_dying_tracks_make_a_keyframe_at_once_and_without_odometry_the_tracked_pose_measures() -> None:
    cfg = TrackingConfig(keyframe_interval_s=10.0, keyframe_distance_m=6.0, keyframe_min_track_fraction=0.4)
    policy = KeyframePolicy(cfg)
    assert policy.step(0) == "first"
    policy.mark(0)
    assert policy.step(NS // 10) is None  # nothing measured the motion: only the bound of 10 s
    assert policy.step(2 * NS // 10, lost=True) == "lost"
    assert policy.step(3 * NS // 10, track_fraction=0.5) is None
    assert policy.step(4 * NS // 10, track_fraction=0.3) == "tracks"
    policy.mark(4 * NS // 10)
    with pytest.raises(TrackingError, match="not the last frame"):
        policy.mark(0)
    # Without odometry, the tracked pose moved 1.5 m a frame: due at the 4th frame (6 m).
    policy = KeyframePolicy(cfg)
    reasons = []
    for k in range(6):
        reasons.append(policy.step(k * NS // 10, world_from_cam0=_path_pose(1.5 * k)))
        if k == 0:
            policy.mark(0)
    assert reasons == ["first", None, None, None, "distance", "distance"]
    assert policy.travelled_m == pytest.approx(7.5)
    # A drive's first frame has no odometry (nor a tracked pose): the distance counts from the next frame that has.
    policy = KeyframePolicy(cfg)
    policy.step(0)
    policy.mark(0)
    reasons = [policy.step(k * NS // 10, odom_from_cam0=_path_pose(1.5 * k)) for k in range(1, 7)]
    assert reasons == [None, None, None, None, "distance", "distance"]


def test_tracking_config_rejects_bad_keyframe_policy_values_with_the_field_name() -> None:
    for kw, name in (({"keyframe_distance_m": 0.0}, "keyframe_distance_m"),
                     ({"keyframe_rotation_deg": -5.0}, "keyframe_rotation_deg"),
                     ({"keyframe_min_track_fraction": 1.0}, "keyframe_min_track_fraction"),
                     ({"keyframe_interval_s": float("inf")}, "keyframe_interval_s")):
        with pytest.raises(TrackingError, match=name):
            TrackingConfig(**kw)
    assert TrackingConfig(keyframe_distance_m=None, keyframe_rotation_deg=None).keyframe_distance_m is None


# ---------------------------------------------------------------------------- the controller


class _Tracker:
    """What the controller reads of a MapTracker (no images): track counts, drops, the buffered stamps, re-seeds."""

    def __init__(self) -> None:
        self.stamps: list[int] = []
        self.dropped: list[str] = []
        self.reseeded: list[tuple[int, dict]] = []
        self.fraction: float | None = None

    latest_stamp_ns = property(lambda self: self.stamps[-1] if self.stamps else None)

    def buffered_stamps(self) -> list[int]:
        return list(self.stamps)

    def track_fraction(self) -> float | None:
        return self.fraction

    def drop(self, map_ids) -> None:
        self.dropped += list(map_ids)

    def seed_stamp(self, map_id: str) -> int | None:
        return None

    def seed_pose(self, map_id: str) -> np.ndarray | None:
        return None

    def reseed(self, stamp_ns: int, seeds: dict, *, newest_world_from_cam0=None) -> int:
        self.reseeded.append((stamp_ns, dict(newest_world_from_cam0 or {})))
        return len(self.stamps) - 1 - self.stamps.index(stamp_ns)


def _pose(x: float) -> np.ndarray:
    t = np.eye(4)
    t[0, 3] = x
    return t


def _frame(tracker: _Tracker, k: int, x: float | None) -> TrackedFrame:
    """Frame k (10 Hz); a tracked pose at `x` for map a (None: not tracked)."""
    stamp = k * NS // 10
    tracker.stamps.append(stamp)
    cand = (Candidate(map_id="a", world_from_cam0=_pose(x), num_inliers=100, stats={"tracked": 1.0}) if x is not None
            else Candidate(map_id="a", world_from_cam0=None, failure="not tracked yet"))
    return TrackedFrame(stamp_ns=stamp, candidates=(cand,), consecutive=None)


def _full(x: float) -> list[Candidate]:
    return [Candidate(map_id="a", world_from_cam0=_pose(x), num_inliers=300)]


NO_CORRESPONDENCES = Correspondences.empty(("a",))
RIG = rig()


def test_held_keyframes_wait_for_their_result_and_publish_it_merged() -> None:
    control = KeyframeController(TrackingConfig(keyframe_distance_m=2.0), hold=True)
    tracker = _Tracker()
    first = control.on_frame(_frame(tracker, 0, None), _pose(0.0), tracker)
    assert first.candidates is None and first.request.reason == "first" and first.request.prior_source == "none"
    done = control.on_result(0, _full(10.0))
    assert [c.num_inliers for c in done.candidates] == [300] and done.request is None
    assert control.outstanding == ()
    # 1 m a frame: tracked frames until 2 m are driven, then a keyframe with the tracked prior.
    assert control.on_frame(_frame(tracker, 1, 11.0), _pose(1.0), tracker).request is None
    second = control.on_frame(_frame(tracker, 2, 12.0), _pose(2.0), tracker)
    assert second.request.reason == "distance" and second.request.prior_source == "tracked"
    np.testing.assert_allclose(second.request.prior["a"][0, 3], 12.0)
    # A keyframe whose full solve fails keeps its tracked pose.
    failed = [Candidate(map_id="a", world_from_cam0=None, failure="PnP failed")]
    assert control.on_result(second.request.stamp_ns, failed).candidates[0].num_inliers == 100
    with pytest.raises(TrackingError, match="not an outstanding keyframe"):
        control.on_result(second.request.stamp_ns, failed)


def test_real_time_one_keyframe_is_outstanding_and_one_due_meanwhile_is_asked_for_the_newest_frame_on_its_result(
        ) -> None:
    control = KeyframeController(TrackingConfig(keyframe_distance_m=2.0, max_drift_m=None), hold=False)
    tracker = _Tracker()
    d0 = control.on_frame(_frame(tracker, 0, None), _pose(0.0), tracker)
    assert d0.request is not None and d0.candidates is not None  # published at once
    d1 = control.on_frame(_frame(tracker, 1, None), _pose(1.0), tracker)  # lost, but one is outstanding
    assert d1.request is None and d1.skipped_busy and control.owed
    d2 = control.on_frame(_frame(tracker, 2, None), None, tracker)  # no odometry: may not be a keyframe
    assert d2.request is None and not d2.skipped_busy
    d3 = control.on_frame(_frame(tracker, 3, None), _pose(3.0), tracker)
    assert d3.request is None and not d3.skipped_busy  # still owed, counted once
    done = control.on_result(0, _full(10.0))
    assert done.request is not None and done.request.stamp_ns == tracker.stamps[-1] and done.request.late
    assert done.request.prior_source == "odometry"  # nothing tracked on frame 3: the fresh result moved there
    np.testing.assert_allclose(done.request.prior["a"][0, 3], 13.0)
    done = control.reseed(done, NO_CORRESPONDENCES, RIG, tracker)
    assert done.frames_carried == 3 and tracker.reseeded[0][0] == 0
    np.testing.assert_allclose(tracker.reseeded[0][1]["a"][0, 3], 13.0)  # the seeds' predicted newest pose
    assert control.outstanding == (tracker.stamps[-1],)
    # At a real rate the tracked poses are withheld (stats kept), and a tracked pose far off the keyframe fails.
    d4 = control.on_frame(_frame(tracker, 4, 14.02), _pose(4.0), tracker)
    assert not d4.candidates[0].ok and d4.candidates[0].stats["withheld_tracked"] == 1.0
    d5 = control.on_frame(_frame(tracker, 5, 17.0), _pose(5.0), tracker)  # 2 m off the keyframe moved by odometry
    assert d5.dropped == ("a",) and tracker.dropped == ["a"]
    assert control.give_up(tracker.stamps[3]) is not None and control.outstanding == ()


def test_a_result_too_late_for_the_frame_chain_and_without_odometry_to_predict_reseeds_nothing() -> None:
    control = KeyframeController(TrackingConfig(max_drift_m=None), hold=False, max_carry_frames=2)
    tracker = _Tracker()
    control.on_frame(_frame(tracker, 0, None), None, tracker, eligible=True)  # a drive without odometry
    for k in range(1, 5):
        control.on_frame(_frame(tracker, k, None), None, tracker, eligible=True)
    done = control.on_result(0, _full(10.0))
    assert done.request.stamp_ns == tracker.stamps[-1] and done.request.prior_source == "none"
    done = control.reseed(done, NO_CORRESPONDENCES, RIG, tracker)
    assert done.reseed_error is not None and "max_carry_frames=2" in done.reseed_error and not tracker.reseeded
