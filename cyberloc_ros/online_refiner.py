"""Online refinement glue: odometry buffering, frame assembly and time-jump handling around FixedLagRefiner.

The refiner node feeds it the consensus selection, the 2D-2D tracks and the SLAM odometry of each
frame; it returns the refined pose of the newest frame at once (REP-105: a map pose may jump).
"""
from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from cyberloc_ros.camera import PinholeCamera
from cyberloc_ros.geometry import invert_transform
from cyberloc_ros.records import Candidate, TwoViewMatches
from cyberloc_ros.refinement import PRESETS, FixedLagRefiner, RefineConfig, RefinedPose, RefineError, RefineFrame

__all__ = ["OnlineRefiner", "OnlineRefinerConfig", "OnlineResult"]


@dataclass(frozen=True, kw_only=True)
class OnlineRefinerConfig:
    """Window, refinement variant and the buffers' bounds."""

    refine: RefineConfig = field(default_factory=lambda: PRESETS["pgba_online"])
    window: int = 30
    odometry_buffer: int = 2000
    odometry_match_tolerance_ns: int = 2_000_000  # odometry within 2 ms of an image stamp belongs to it
    compute_covariance: bool = True


@dataclass(frozen=True, kw_only=True)
class OnlineResult:
    """The refined pose of one frame, with what went into it."""

    pose: RefinedPose
    had_global_pose: bool
    had_odometry: bool
    reset: bool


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
        self.resets += 1

    def add_frame(self, stamp_ns: int, selected: Candidate | None, tracks: TwoViewMatches | None) -> OnlineResult:
        """Refine frame `stamp_ns`; a stamp not after the previous one resets the window first."""
        did_reset = False
        if self._prev_stamp is not None and stamp_ns <= self._prev_stamp:
            self.reset()
            did_reset = True
        odo = self.odometry_at(stamp_ns)
        rel = None
        if odo is not None and self._prev_odom is not None:
            rel = invert_transform(self._prev_odom) @ odo
        matches = tracks if (tracks is not None and self._prev_stamp is not None
                             and tracks.stamp_a_ns == self._prev_stamp and tracks.stamp_b_ns == stamp_ns) else None
        frame = RefineFrame.from_candidate(stamp_ns, selected, self.camera, cam_prev_from_cam=rel,
                                           matches_prev=matches)
        try:
            pose = self._refiner.push(frame)
        except RefineError:
            # A frame the window cannot take (e.g. inconsistent inputs): restart from it.
            self.reset()
            did_reset = True
            pose = self._refiner.push(RefineFrame.from_candidate(stamp_ns, selected, self.camera))
        self._prev_stamp = stamp_ns
        self._prev_odom = odo
        return OnlineResult(pose=pose, had_global_pose=bool(selected is not None and selected.ok),
                            had_odometry=odo is not None, reset=did_reset)
