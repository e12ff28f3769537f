"""The keyframe state machine of tracked localization, once, clock-free: the pnp node and the batch pipeline drive it.

Tracked localization (:mod:`cyberloc_ros.tracking`) localizes *keyframes* fully and tracks every
map in between. Two things decide how precise the tracked frames are and how much CPU the
keyframes take, and both live here:

- :class:`KeyframePolicy`: which frames are keyframes. The tracks a keyframe seeds leave the view
  with the metres driven and the degrees turned, not with the seconds: at 30 Hz and 30 m/s a
  keyframe per second of stamps is one per 30 m, at 10 Hz and 7.5 m/s one per 7.5 m. So a frame is
  due when the SLAM odometry (the tracked pose without it) has moved ``keyframe_distance_m`` or
  turned ``keyframe_rotation_deg`` since the last keyframe, when the best map keeps fewer than
  ``keyframe_min_track_fraction`` of its seeds, when no map is tracked, and at the latest
  ``keyframe_interval_s`` after the last keyframe. Every threshold is taken at the frame nearest
  it (a frame is due once it is past the threshold by at least half its own step), so the spacing
  in metres does not depend on the frame rate.
- :class:`KeyframeController`: what a frame and a keyframe result do. Per frame
  (:meth:`~KeyframeController.on_frame`): the real-time checks of tracked poses against the last
  keyframe moved by the odometry, the odometry anchor, the keyframe decision (one outstanding at a
  time; a keyframe due meanwhile is owed), the tracked poses withheld at a real rate and a late
  result carried by the odometry. Per result (:meth:`~KeyframeController.on_result`): the merge
  with the tracked candidates, the anchors, the owed keyframe asked for the newest frame, the seeds
  re-based onto the newest frame. ``hold=True`` is ``--rate 0`` (and the batch pipeline without
  ``keyframe_delay_frames``): every keyframe's result is applied before the next frame.

The node and the pipeline give the same events in the same order, so ``--rate 0`` in the graph
equals the batch pipeline by construction; only the delivery (ROS topics, or a function call some
frames later) differs.
"""
from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Sequence

import numpy as np

from cyberloc_ros.camera import StereoRig
from cyberloc_ros.records import Candidate
from cyberloc_ros.tracking import (OdometryAnchor, TrackDrift, TrackedFrame, TrackingConfig, TrackingError,
                                   check_against_keyframe, keyframe_seeds, merge_keyframe, tracking_lost,
                                   tracking_prior, withhold_tracked)

if TYPE_CHECKING:
    from cyberloc_ros.localization import Correspondences
    from cyberloc_ros.tracking import MapTracker

__all__ = ["FrameDecision", "KeyframeController", "KeyframePolicy", "KeyframeRequest", "ResultDecision",
           "tracker_config"]

REASONS = ("first", "lost", "interval", "distance", "rotation", "tracks")


def tracker_config(config: TrackingConfig, *, hold: bool) -> TrackingConfig:
    """The MapTracker's settings for a run: at a real rate with tracked poses withheld (the default) the tracks
    only give the keyframe priors and the checks, so they are not aligned to their keyframe patches (CPU the
    pnp node needs to keep up with the frames)."""
    if hold or config.real_time_tracked_poses:
        return config
    return replace(config, align_to_keyframe=False)


def _rotation_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle of the rotation between two poses' rotation blocks (degrees)."""
    r = np.asarray(a, np.float64)[:3, :3].T @ np.asarray(b, np.float64)[:3, :3]
    return math.degrees(math.acos(float(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0))))


class KeyframePolicy:
    """Decides, frame by frame, whether a frame is due as a keyframe and why (see the module docstring).

    Fed every frame in stamp order with :meth:`step`; :meth:`mark` says the last stepped frame was
    asked as a keyframe (motion, time and tracks are then counted from it). The motion since the
    keyframe comes from the SLAM odometry when that keyframe had it, else from the tracked pose
    (``world_from_cam0``, e.g. the best map's); a keyframe with neither counts from the first later
    frame with either; without any, only tracks, loss and time decide.
    A pure function of what it is fed: the graph and the batch pipeline agree.
    """

    def __init__(self, config: TrackingConfig) -> None:
        self.config = config
        self.reset()

    def reset(self) -> None:
        """Forget the last keyframe (the next frame is due): a time jump, a new drive, a new calibration."""
        self._ref_stamp: int | None = None
        self._ref_motion: tuple[str, np.ndarray] | None = None  # (source, pose at the keyframe)
        self._prev_stamp: int | None = None
        self._prev_pose: np.ndarray | None = None
        self._path_m = self._step_m = self._rot_deg = self._rot_step_deg = 0.0
        self._last: tuple[int, np.ndarray | None, np.ndarray | None] | None = None  # last stepped frame

    @property
    def last_keyframe_ns(self) -> int | None:
        """Stamp of the last frame marked as a keyframe (None: none since the last reset)."""
        return self._ref_stamp

    @property
    def travelled_m(self) -> float:
        """Path length driven since the last keyframe, up to the last stepped frame (odometry or tracked pose)."""
        return self._path_m

    @property
    def turned_deg(self) -> float:
        """Rotation since the last keyframe, at the last stepped frame (degrees)."""
        return self._rot_deg

    def step(self, stamp_ns: int, *, odom_from_cam0: np.ndarray | None = None,
             world_from_cam0: np.ndarray | None = None, track_fraction: float | None = None,
             lost: bool = False) -> str | None:
        """Take one frame; the reason it is due as a keyframe (one of ``REASONS``), or None."""
        cfg = self.config
        stamp = int(stamp_ns)
        period = stamp - self._prev_stamp if self._prev_stamp is not None else 0
        self._prev_stamp = stamp
        self._last = (stamp, None if odom_from_cam0 is None else np.asarray(odom_from_cam0, np.float64),
                      None if world_from_cam0 is None else np.asarray(world_from_cam0, np.float64))
        if self._ref_motion is None and self._ref_stamp is not None:
            # The keyframe had neither (a drive's first frame has no odometry): count from this frame on.
            odom, pose = self._last[1], self._last[2]
            self._ref_motion = ("odometry", odom) if odom is not None else ("pose", pose) if pose is not None else None
        if self._ref_motion is not None:
            source, ref = self._ref_motion
            pose = self._last[1] if source == "odometry" else self._last[2]
            if pose is not None:
                prev = self._prev_pose if self._prev_pose is not None else ref
                self._step_m = float(np.linalg.norm(pose[:3, 3] - prev[:3, 3]))
                self._path_m += self._step_m
                rot = _rotation_deg(ref, pose)
                self._rot_step_deg = abs(rot - self._rot_deg)
                self._rot_deg = rot
                self._prev_pose = pose
        if self._ref_stamp is None:
            return "first"
        if lost:
            return "lost"
        interval_ns = cfg.keyframe_interval_s * 1e9
        if interval_ns <= 0 or stamp - self._ref_stamp + 0.5 * period >= interval_ns:
            return "interval"
        # Taken at the frame nearest the threshold: at 10 and at 30 Hz the same metres on average.
        if cfg.keyframe_distance_m is not None and self._path_m + 0.5 * self._step_m >= cfg.keyframe_distance_m:
            return "distance"
        if cfg.keyframe_rotation_deg is not None \
                and self._rot_deg + 0.5 * self._rot_step_deg >= cfg.keyframe_rotation_deg:
            return "rotation"
        if cfg.keyframe_min_track_fraction > 0 and track_fraction is not None \
                and track_fraction < cfg.keyframe_min_track_fraction:
            return "tracks"
        return None

    def mark(self, stamp_ns: int) -> None:
        """The last stepped frame (`stamp_ns`) was asked as a keyframe: count from here."""
        if self._last is None or self._last[0] != int(stamp_ns):
            raise TrackingError(f"keyframe {stamp_ns} is not the last frame the keyframe policy took "
                                f"({None if self._last is None else self._last[0]}); step it first")
        stamp, odom, pose = self._last
        self._ref_stamp = stamp
        self._ref_motion = ("odometry", odom) if odom is not None else ("pose", pose) if pose is not None else None
        self._prev_pose = None
        self._path_m = self._step_m = self._rot_deg = self._rot_step_deg = 0.0


@dataclass(frozen=True, kw_only=True)
class KeyframeRequest:
    """A frame asked for its full localization: the prior that guides it and what its result is merged with."""

    stamp_ns: int
    prior: dict[str, np.ndarray]
    prior_source: str  # "tracked" (the frame's tracked poses), "odometry" (the anchor moved here) or "none"
    tracked: tuple[Candidate, ...]  # the frame's tracked candidates (checked): kept where the full solve fails
    odom_from_cam0: np.ndarray | None
    reason: str  # why this frame (a KeyframePolicy reason, or "owed": came due on an earlier frame)
    late: bool  # came due while another keyframe was outstanding (owed), asked on this later frame
    hold: bool  # the frame's output waits for the result


@dataclass(frozen=True, kw_only=True)
class FrameDecision:
    """What one tracked frame gives: its candidates now (None: held for its keyframe result) and maybe a request."""

    stamp_ns: int
    candidates: tuple[Candidate, ...] | None
    request: KeyframeRequest | None = None
    dropped: tuple[str, ...] = ()   # maps whose tracked pose left the last keyframe moved by the odometry
    drifted: tuple[str, ...] = ()   # maps whose tracks drifted since their seeds
    skipped_busy: bool = False      # due while a keyframe was outstanding: owed
    carried: int = 0                # maps given a late keyframe result moved here by the odometry
    tracked_ok: int = 0             # maps with a tracked pose (after the checks)


@dataclass(frozen=True, kw_only=True)
class ResultDecision:
    """What a keyframe's full result gives: its merged candidates, maybe the owed keyframe, then the re-seeding."""

    stamp_ns: int
    full: tuple[Candidate, ...]        # the full localization's candidates
    candidates: tuple[Candidate, ...]  # full result, tracked pose where the full solve failed (held: the output)
    odom_from_cam0: np.ndarray | None  # the keyframe's SLAM pose
    request: KeyframeRequest | None = None  # an owed keyframe, asked now for the newest frame
    reseeded: bool = False             # KeyframeController.reseed ran
    frames_carried: int = 0            # frames the seeds were moved over onto the newest frame
    reseed_error: str | None = None    # why the tracks were not re-seeded (the result still anchors the odometry)


class KeyframeController:
    """The keyframe state machine (see the module docstring): fed frames and keyframe results, clock-free.

    `hold`: every keyframe result is applied before the next frame is taken (``--rate 0``): no
    real-time checks, every tracked pose published. Otherwise results come late (real time): at
    most one keyframe is outstanding, tracked poses are checked against the last keyframe moved by
    the odometry and (by default) withheld. `max_carry_frames`: a result this many frames late
    without odometry to predict the newest frame re-seeds nothing (None: no limit).
    """

    def __init__(self, config: TrackingConfig, *, hold: bool, max_carry_frames: int | None = None) -> None:
        self.config = config
        self.hold = bool(hold)
        self.max_carry_frames = max_carry_frames
        self.policy = KeyframePolicy(config)
        self.anchor = OdometryAnchor(config.min_inliers)
        self.keyframe_anchor = OdometryAnchor(config.min_inliers)  # keyframe results only: the checks' reference
        self.drift = TrackDrift(config)
        self._outstanding: dict[int, KeyframeRequest] = {}
        self._owed = False
        self._carry = False
        self._newest: tuple[int, tuple[Candidate, ...], np.ndarray | None] | None = None
        self._odometry: OrderedDict[int, np.ndarray] = OrderedDict()  # of the frames taken (re-basing a result)

    @property
    def outstanding(self) -> tuple[int, ...]:
        """Stamps of the keyframes asked whose results have not come (oldest first)."""
        return tuple(sorted(self._outstanding))

    @property
    def owed(self) -> bool:
        """A keyframe came due while one was outstanding and has not been asked yet."""
        return self._owed

    def reset(self, *, anchors: bool = False) -> None:
        """A new start of tracking (time gap, new calibration): the next frame is due, nothing owed. `anchors`
        (time went backwards): forget the odometry anchors too. Outstanding requests stay (they time out)."""
        self.policy.reset()
        self.drift.reset()
        self._owed = self._carry = False
        self._newest = None
        if anchors:
            self.anchor.reset()
            self.keyframe_anchor.reset()
            self._odometry.clear()

    def _remember_odometry(self, stamp_ns: int, odom_from_cam0: np.ndarray | None) -> None:
        if odom_from_cam0 is None:
            return
        self._odometry[int(stamp_ns)] = np.asarray(odom_from_cam0, np.float64)
        while len(self._odometry) > max(2 * self.config.buffer_frames, 8):
            self._odometry.popitem(last=False)

    def _request(self, stamp_ns: int, candidates: Sequence[Candidate], odom: np.ndarray | None,
                 reason: str) -> KeyframeRequest:
        late, self._owed = self._owed, False
        prior = tracking_prior(candidates, self.config.min_inliers)
        source = "tracked"
        if not prior:
            prior = self.anchor.prior(stamp_ns, odom)
            source = "odometry" if prior else "none"
        self.policy.mark(stamp_ns)
        req = KeyframeRequest(stamp_ns=int(stamp_ns), prior=prior, prior_source=source, tracked=tuple(candidates),
                              odom_from_cam0=odom, reason=reason, late=late, hold=self.hold)
        self._outstanding[req.stamp_ns] = req
        return req

    def on_frame(self, tracked: TrackedFrame, odom_from_cam0: np.ndarray | None, tracker: "MapTracker", *,
                 eligible: bool | None = None, odometry_expected: bool = True) -> FrameDecision:
        """One frame tracked by `tracker` (its SLAM pose `odom_from_cam0`, None without): checks, anchor, keyframe.

        `eligible`: whether the frame may be a keyframe (default: held, or it has odometry; at a real
        rate a late result must anchor the odometry prior, so in a drive with odometry a frame without
        it is skipped; a caller that knows the drive has none passes True). `odometry_expected` False
        (a drive without odometry): tracked poses are published even when ``real_time_tracked_poses``
        is off, since the refiner then has nothing to carry the late keyframe results to later frames.
        """
        cfg = self.config
        stamp = int(tracked.stamp_ns)
        odom = None if odom_from_cam0 is None else np.asarray(odom_from_cam0, np.float64)
        self._remember_odometry(stamp, odom)
        cands: list[Candidate] = list(tracked.candidates)
        dropped: list[str] = []
        drifted: list[str] = []
        if not self.hold:  # held keyframes re-seed the tracks before they age: nothing to check
            cands, dropped = check_against_keyframe(cands, self.keyframe_anchor, stamp, odom, cfg)
            cands, drifted = self.drift.check(cands, self.keyframe_anchor, stamp, odom, tracker)
            tracker.drop([*dropped, *drifted])
        self.anchor.update(stamp, cands, odom)
        ok = [c for c in cands if c.world_from_cam0 is not None]
        best = max(ok, key=lambda c: c.num_inliers).world_from_cam0 if ok else None
        reason = self.policy.step(stamp, odom_from_cam0=odom, world_from_cam0=best,
                                  track_fraction=tracker.track_fraction(), lost=tracking_lost(cands))
        if eligible is None:
            eligible = self.hold or odom is not None
        self._newest = (stamp, tuple(cands), odom) if eligible and not self.hold else None
        request, skipped = None, False
        if eligible and (reason is not None or self._owed):
            if self.hold or not self._outstanding:
                request = self._request(stamp, cands, odom, reason if reason is not None else "owed")
            elif not self._owed:
                self._owed = skipped = True
        tracked_ok = len(ok)
        if request is not None and self.hold:
            return FrameDecision(stamp_ns=stamp, candidates=None, request=request, tracked_ok=tracked_ok)
        out = cands
        if not self.hold and not cfg.real_time_tracked_poses and odometry_expected:
            out = withhold_tracked(out)
        carried = 0
        if self._carry:
            # A late keyframe result whose tracks did not survive reaches the graph as its pose moved here by
            # the odometry (maps with a published tracked pose on this frame keep it).
            self._carry = False
            moved = self.anchor.carried(stamp, odom)
            out = [c if c.world_from_cam0 is not None else moved.get(c.map_id, c) for c in out]
            carried = sum(c is moved.get(c.map_id) for c in out)
        return FrameDecision(stamp_ns=stamp, candidates=tuple(out), request=request, dropped=tuple(dropped),
                             drifted=tuple(drifted), skipped_busy=skipped, carried=carried, tracked_ok=tracked_ok)

    def give_up(self, stamp_ns: int) -> KeyframeRequest | None:
        """An outstanding keyframe's result will not come (timeout, a later one answered): forget it; its request."""
        return self._outstanding.pop(int(stamp_ns), None)

    def on_result(self, stamp_ns: int, full: Sequence[Candidate]) -> ResultDecision:
        """Keyframe `stamp_ns`'s full result (one candidate per map): merge it with the frame's tracked
        candidates, anchor the odometry, and ask an owed keyframe for the newest frame. :meth:`reseed`
        then re-bases the tracks (after the owed request is out: its localization starts sooner).

        Older outstanding keyframes are given up first (answered out of order: theirs will never come).
        A keyframe that was not asked (or was given up) is a TrackingError.
        """
        stamp = int(stamp_ns)
        for old in [s for s in self._outstanding if s < stamp]:
            self._outstanding.pop(old)
        req = self._outstanding.pop(stamp, None)
        if req is None:
            raise TrackingError(f"keyframe result {stamp}: that frame is not an outstanding keyframe (never asked, "
                                "given up after its timeout, or answered twice)")
        if [c.map_id for c in full] != [c.map_id for c in req.tracked]:
            raise TrackingError(f"keyframe result {stamp}: candidates for maps {[c.map_id for c in full]}, expected "
                                f"one per map in order {[c.map_id for c in req.tracked]}")
        merged = tuple(merge_keyframe(full, req.tracked))
        anchored = self.anchor.update(stamp, merged, req.odom_from_cam0)
        self.keyframe_anchor.update(stamp, merged, req.odom_from_cam0)
        owed = self._ask_owed_now(stamp)
        self._carry = anchored and not self.hold and self.config.carry_keyframe_poses
        return ResultDecision(stamp_ns=stamp, full=tuple(full), candidates=merged, odom_from_cam0=req.odom_from_cam0,
                              request=owed)

    def reseed(self, result: ResultDecision, correspondences: "Correspondences", rig: StereoRig,
               tracker: "MapTracker | None") -> ResultDecision:
        """Re-seed `tracker` from a keyframe result (:meth:`on_result`'s decision and the correspondences its
        candidates were solved from), moved onto the newest frame; the decision with the outcome."""
        if tracker is None:
            return replace(result, reseeded=True, reseed_error="no tracker yet")
        stamp = result.stamp_ns
        seeds = keyframe_seeds(correspondences, result.full, rig, self.config.seed_max_error_px,
                               None if self.hold else self.config.real_time_max_seeds, kinds=self.config.seed_kinds)
        predicted = self._predicted_newest(stamp, result.odom_from_cam0, result.full, tracker)
        stamps = tracker.buffered_stamps()
        late = len(stamps) - 1 - stamps.index(stamp) if stamp in stamps else len(stamps)
        if self.max_carry_frames is not None and late > self.max_carry_frames and not predicted:
            return replace(result, reseeded=True,
                           reseed_error=f"keyframe {stamp}: result {late} frames late (max_carry_frames="
                                        f"{self.max_carry_frames}) and no odometry to predict the newest frame; it "
                                        "anchors the odometry prior only")
        try:
            carried = tracker.reseed(stamp, seeds, newest_world_from_cam0=predicted)
        except TrackingError as exc:
            return replace(result, reseeded=True, reseed_error=str(exc))
        return replace(result, reseeded=True, frames_carried=carried)

    def _ask_owed_now(self, result_stamp: int) -> KeyframeRequest | None:
        """Real time: a keyframe owed while this result was outstanding is asked at once, for the newest frame
        taken (its tracked poses or the fresh result moved by the odometry as the prior), before the tracks
        are re-seeded: the keyframe results come more often (the retrieval starts a re-seed plus a frame sooner)."""
        if not self._owed or self._outstanding or self._newest is None or self._newest[0] <= result_stamp:
            return None
        stamp, cands, odom = self._newest
        return self._request(stamp, cands, odom, "owed")

    def _predicted_newest(self, stamp: int, odom_key: np.ndarray | None, full: Sequence[Candidate],
                          tracker: "MapTracker") -> dict[str, np.ndarray]:
        """Each solved map's keyframe pose moved to the tracker's newest frame by the odometry ({} without it)."""
        newest = tracker.latest_stamp_ns
        if newest is None or newest == stamp:
            return {}
        o_new = self._odometry.get(int(newest))
        if odom_key is None or o_new is None:
            return {}
        delta = np.linalg.solve(odom_key, o_new)  # odometry keyframe -> newest (cam0 frames)
        return {c.map_id: c.world_from_cam0 @ delta for c in full if c.world_from_cam0 is not None}
