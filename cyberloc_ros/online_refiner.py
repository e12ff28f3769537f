"""Online refinement glue: odometry buffering, frame assembly and time-jump handling around FixedLagRefiner.

The refiner node feeds it the consensus selection, the 2D-2D tracks and the SLAM odometry of each
frame; it returns the refined pose of the newest frame at once (REP-105: a map pose may jump).
"""
from __future__ import annotations

from collections import OrderedDict, deque
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from cyberloc_ros.camera import PinholeCamera
from cyberloc_ros.geometry import invert_transform
from cyberloc_ros.records import Candidate, TwoViewMatches
from cyberloc_ros.refinement import (PRESETS, FixedLagRefiner, FrameLink, RefineConfig, RefinedPose, RefineError,
                                     RefineFrame)

__all__ = ["OdometryScale", "OnlineRefiner", "OnlineRefinerConfig", "OnlineResult"]


@dataclass(frozen=True, kw_only=True)
class OnlineRefinerConfig:
    """Window, refinement variant and the buffers' bounds."""

    refine: RefineConfig = field(default_factory=lambda: PRESETS["pgba_online"])
    window: int = 30
    odometry_buffer: int = 2000
    odometry_match_tolerance_ns: int = 2_000_000  # odometry within 2 ms of an image stamp belongs to it
    compute_covariance: bool = True
    # A late full localization (add_late_global) farther than this from its frame's estimate is not used.
    late_global_gate_m: float = 0.5
    # The odometry's scale error, estimated from global poses at least `scale_min_baseline_m` apart (chord
    # lengths in the map against the odometry's), corrects the odometry's steps; False = raw odometry.
    # Between fixes the newest pose is chained by the odometry, so a VIO 0.5 % off in scale is 4 cm off
    # after 10 frames at 7.5 m/s.
    estimate_odometry_scale: bool = True
    scale_min_baseline_m: float = 15.0
    scale_max_baseline_m: float = 150.0
    scale_max_correction: float = 0.03  # ratios farther from 1 are not used (a wrong global pose)
    # Frames that had no pose yet (before a segment's first global pose) get theirs as soon as it exists
    # (OnlineResult.backfill), while still in the window.
    backfill: bool = True

    def __post_init__(self) -> None:
        if not (self.window >= 2 and self.late_global_gate_m > 0 and self.scale_max_correction > 0
                and 0 < self.scale_min_baseline_m < self.scale_max_baseline_m):
            raise RefineError(f"invalid online refiner settings: window {self.window} (>= 2), late_global_gate_m "
                              f"{self.late_global_gate_m} (> 0), scale baselines {self.scale_min_baseline_m}-"
                              f"{self.scale_max_baseline_m} m (0 < min < max), scale_max_correction "
                              f"{self.scale_max_correction} (> 0)")


@dataclass(frozen=True, kw_only=True)
class OnlineResult:
    """The refined pose of one frame, with what went into it."""

    pose: RefinedPose
    had_global_pose: bool
    had_odometry: bool
    reset: bool
    # Earlier frames of this segment that had no pose when they came and have one now (oldest first):
    # the poses before the segment's first global pose, chained back from it by the odometry.
    backfill: tuple[RefinedPose, ...] = ()


class OdometryScale:
    """Running estimate of the odometry's scale error: map chord / odometry chord between distant global poses.

    Each new fix (a frame's odometry position and its global position) is paired with the kept
    fixes whose odometry chord to it is within [min_baseline_m, max_baseline_m]; the median of
    its ratios is one sample (dropped when farther than `max_correction` from 1: a wrong global
    pose). :attr:`value` is the median of the last `samples` samples once there are
    `min_samples`, else 1. With 3 to 5 cm global poses and 15 m chords one sample is good to
    about 0.3 % (the median over many pairs: better); the median of many samples to about 0.05 %.
    """

    def __init__(self, min_baseline_m: float = 15.0, max_baseline_m: float = 150.0, max_correction: float = 0.03,
                 min_samples: int = 3, samples: int = 100, spacing_m: float = 1.0) -> None:
        if not (0 < min_baseline_m < max_baseline_m and 0 < max_correction < 1 and min_samples >= 1):
            raise RefineError(f"invalid odometry scale settings: baselines {min_baseline_m}-{max_baseline_m} m, "
                              f"max_correction {max_correction}, min_samples {min_samples}")
        self.min_baseline_m, self.max_baseline_m = float(min_baseline_m), float(max_baseline_m)
        self.max_correction, self.min_samples, self.spacing_m = float(max_correction), int(min_samples), spacing_m
        self._samples: deque[float] = deque(maxlen=int(samples))
        self._fixes: deque[tuple[np.ndarray, np.ndarray]] = deque()
        self.rejected = 0

    def reset(self) -> None:
        """Forget every fix and sample (a new odometry)."""
        self._samples.clear()
        self._fixes.clear()

    def add_fix(self, odom_xyz: np.ndarray, map_xyz: np.ndarray) -> None:
        """One frame's odometry position and global (map) position."""
        o, m = np.asarray(odom_xyz, np.float64), np.asarray(map_xyz, np.float64)
        if self._fixes:
            fo = np.array([f[0] for f in self._fixes])
            fm = np.array([f[1] for f in self._fixes])
            do = np.linalg.norm(fo - o, axis=1)
            use = (do >= self.min_baseline_m) & (do <= self.max_baseline_m)
            if use.any():
                r = float(np.median(np.linalg.norm(fm[use] - m, axis=1) / do[use]))
                if abs(r - 1.0) <= self.max_correction:
                    self._samples.append(r)
                else:
                    self.rejected += 1
            # Fixes beyond the longest baseline are of no further use (the drive goes on).
            while self._fixes and np.linalg.norm(self._fixes[0][0] - o) > self.max_baseline_m:
                self._fixes.popleft()
            if self._fixes and np.linalg.norm(self._fixes[-1][0] - o) < self.spacing_m:
                return  # fixes are kept about a metre apart
        self._fixes.append((o, m))

    @property
    def value(self) -> float:
        """Factor for the odometry's translations (1 until there are enough samples)."""
        if len(self._samples) < self.min_samples:
            return 1.0
        return float(np.median(self._samples))

    @property
    def samples(self) -> int:
        """Samples behind :attr:`value`."""
        return len(self._samples)


class OnlineRefiner:
    """Assembles RefineFrames from per-frame inputs and runs the fixed-lag refiner."""

    def __init__(self, camera: PinholeCamera, config: OnlineRefinerConfig | None = None) -> None:
        self.camera = camera
        self.config = config or OnlineRefinerConfig()
        self._odom: OrderedDict[int, np.ndarray] = OrderedDict()
        self._refiner = self._new_refiner()
        self._prev_stamp: int | None = None
        self._prev_odom: np.ndarray | None = None
        self.resets = 0
        c = self.config
        self.scale = OdometryScale(c.scale_min_baseline_m, c.scale_max_baseline_m, c.scale_max_correction)
        self._waiting: list[int] = []  # stamps of this segment refined without a pose so far
        self._last_odom: tuple[int, np.ndarray] | None = None  # the newest refined frame with odometry

    def _new_refiner(self) -> FixedLagRefiner:
        return FixedLagRefiner(self.config.refine, window=self.config.window,
                               compute_covariance=self.config.compute_covariance)

    def add_odometry(self, stamp_ns: int, odom_from_cam0: np.ndarray) -> None:
        """Buffer one SLAM pose (bounded; the oldest is dropped first)."""
        self._odom[int(stamp_ns)] = np.asarray(odom_from_cam0, np.float64)
        while len(self._odom) > self.config.odometry_buffer:
            self._odom.popitem(last=False)

    def odometry_at(self, stamp_ns: int) -> np.ndarray | None:
        """The buffered odometry pose of `stamp_ns` (exact, or within the match tolerance)."""
        if stamp_ns in self._odom:
            return self._odom[stamp_ns]
        if not self._odom:
            return None
        keys = np.fromiter(self._odom.keys(), np.int64, len(self._odom))
        j = int(np.argmin(np.abs(keys - stamp_ns)))
        return self._odom[int(keys[j])] if abs(int(keys[j]) - stamp_ns) <= self.config.odometry_match_tolerance_ns \
            else None

    @property
    def variance_factors(self) -> dict[str, float]:
        """Noise level per term group behind the newest covariance (1 = the configured sigmas were right)."""
        return dict(self._refiner.last_variance_factors)

    def reset(self) -> None:
        """Forget the window (a time jump or a restart of the stream)."""
        self._refiner = self._new_refiner()
        self._prev_stamp = None
        self._prev_odom = None
        self._last_odom = None
        self._waiting = []
        self.resets += 1

    def _odometry_step(self, odom_a: np.ndarray, odom_b: np.ndarray) -> np.ndarray:
        """cam_a_from_cam_b from two odometry poses, its translation corrected by the estimated scale."""
        rel = invert_transform(odom_a) @ odom_b
        if self.config.estimate_odometry_scale:
            rel[:3, 3] *= self.scale.value
        return rel

    def add_late_global(self, stamp_ns: int, candidates: Sequence[Candidate]) -> Candidate | None:
        """A frame's full localization that came after the frame was refined (a real-time keyframe result).

        Of `candidates` (one per map), the one with the most 2D-3D inliers among those within
        ``late_global_gate_m`` of the frame's current estimate (any, when the frame has none yet)
        replaces the frame's global pose in the window; the next :meth:`add_frame` optimises with
        it. Returns the candidate used, or None (frame out of the window, nothing within the gate, or
        not older than the newest frame: a result in time went in with its frame, as at ``--rate 0``).
        """
        if self._prev_stamp is None or int(stamp_ns) >= self._prev_stamp:
            return None
        est = self._refiner.estimate(stamp_ns)
        ok = [c for c in candidates if c.ok and len(c.uv_inliers)]
        if est is not None:
            ok = [c for c in ok if np.linalg.norm(c.world_from_cam0[:3, 3] - est[:3, 3])
                  <= self.config.late_global_gate_m]
        if not ok:
            return None
        best = max(ok, key=lambda c: max(c.num_inliers, len(c.uv_inliers)))
        odo = self.odometry_at(stamp_ns)
        if odo is not None:
            self.scale.add_fix(odo[:3, 3], best.world_from_cam0[:3, 3])
        done = self._refiner.update_global(stamp_ns, best.world_from_cam0, best.uv_inliers, best.points_in_world,
                                           max(best.num_inliers, len(best.uv_inliers)))
        return best if done else None

    def add_frame(self, stamp_ns: int, selected: Candidate | None, tracks: TwoViewMatches | None) -> OnlineResult:
        """Refine frame `stamp_ns`; a stamp not after the previous one resets the window first."""
        did_reset = False
        if self._prev_stamp is not None and stamp_ns <= self._prev_stamp:
            self.reset()
            did_reset = True
        odo = self.odometry_at(stamp_ns)
        rel = None
        skips: tuple[FrameLink, ...] = ()
        if odo is not None and self._prev_odom is not None:
            rel = self._odometry_step(self._prev_odom, odo)
        elif odo is not None and self._last_odom is not None and self._prev_stamp is not None:
            # The previous frame had no odometry (a VIO gap of a frame or two): link to the last frame that had,
            # so the chain from the last global pose goes on instead of starting an unconnected segment.
            skips = (FrameLink(stamp_a_ns=self._last_odom[0],
                               cam_a_from_cam_b=self._odometry_step(self._last_odom[1], odo)),)
        if odo is not None and selected is not None and selected.ok:
            self.scale.add_fix(odo[:3, 3], selected.world_from_cam0[:3, 3])
        matches = tracks if (tracks is not None and self._prev_stamp is not None
                             and tracks.stamp_a_ns == self._prev_stamp and tracks.stamp_b_ns == stamp_ns) else None
        frame = RefineFrame.from_candidate(stamp_ns, selected, self.camera, cam_prev_from_cam=rel,
                                           matches_prev=matches, skips=skips)
        waiting = self._waiting[-self.config.window:] if self.config.backfill else []
        try:
            pose = self._refiner.push(frame, earlier=waiting)
        except RefineError:
            # A frame the window cannot take (e.g. inconsistent inputs): restart from it.
            self.reset()
            did_reset = True
            waiting = []
            pose = self._refiner.push(RefineFrame.from_candidate(stamp_ns, selected, self.camera))
        backfill = tuple(self._refiner.last_earlier) if waiting else ()
        if backfill or len(self._waiting) > self.config.window:
            got = {p.stamp_ns for p in backfill}
            self._waiting = [s for s in self._waiting[-self.config.window:] if s not in got]
        if pose.world_from_cam0 is None:
            self._waiting.append(int(stamp_ns))
        self._prev_stamp = stamp_ns
        self._prev_odom = odo
        if odo is not None:
            self._last_odom = (int(stamp_ns), odo)
        return OnlineResult(pose=pose, had_global_pose=bool(selected is not None and selected.ok),
                            had_odometry=odo is not None, reset=did_reset, backfill=backfill)
