"""Online refinement glue: odometry buffering, frame assembly and time-jump handling around FixedLagRefiner.

The refiner node feeds it the consensus selection, the 2D-2D tracks and the SLAM odometry of each
frame; it returns the refined pose of the newest frame at once (REP-105: a map pose may jump).
"""
from __future__ import annotations

import math
from collections import OrderedDict, deque
from dataclasses import dataclass, field, replace
from typing import Sequence

import numpy as np

from cyberloc_ros.camera import PinholeCamera
from cyberloc_ros.geometry import invert_transform
from cyberloc_ros.records import Candidate, TwoViewMatches
from cyberloc_ros.twoview import sampson_errors_px
from cyberloc_ros.refinement import (PRESETS, FixedLagRefiner, FrameLink, RefineConfig, RefinedPose, RefineError,
                                     RefineFrame)

__all__ = ["CovarianceScale", "KeyframeScatter", "OdometryScale", "OnlineRefiner", "OnlineRefinerConfig",
           "OnlineResult"]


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
    scale_min_baseline_m: float = 5.0
    scale_max_baseline_m: float = 150.0
    scale_max_correction: float = 0.03  # ratios farther from 1 are not used (a wrong global pose)
    # Frames that had no pose yet (before a segment's first global pose) get theirs as soon as it exists
    # (OnlineResult.backfill), while still in the window.
    backfill: bool = True
    # The published covariances are scaled by the factor the late global poses' innovations give
    # (CovarianceScale); False = the refiner's marginals as they are.
    calibrate_covariance: bool = True
    # ... less the late global poses' own error, which is in every innovation too (KeyframeScatter).
    subtract_keyframe_noise: bool = True
    # 2D-2D matches k-1 -> k farther than this Sampson distance (px) from the epipolar geometry of the
    # odometry's own step are dropped before they enter the window (None = kept as they come). Over a short
    # step VIO's rotation and direction of travel are far better than a pixel; the tracks' own
    # essential-matrix check can settle on a wrong model instead (most easily across dropped frames, on a
    # repetitive stretch of road), and the stream would follow those tracks until the next keyframe result.
    odometry_epipolar_gate_px: float | None = 2.0
    # Fewer matches than this left by the gate: the frame pair gets none (its step is the odometry's).
    min_gated_matches: int = 8
    # Relocalization (RelocalizationVote): global poses farther than `relocalize_gate_m` from the pose
    # refined for their frame disagree with the trajectory. Once `relocalize_min_votes` of them, each at
    # least `relocalize_vote_spacing_m` of odometry from the next, place the odometry in the map the same
    # way and outnumber twice over the global poses that agree with the trajectory over the same stretch,
    # the window restarts from the newest of them: a wrong first fix (a look-alike place) would otherwise
    # hold the whole drive, since the fixed-lag window treats every later correct pose as an outlier.
    relocalize: bool = True
    relocalize_gate_m: float = 1.0
    relocalize_min_votes: int = 3
    relocalize_vote_spacing_m: float = 3.0
    relocalize_span_m: float = 300.0  # votes older than this much odometry path are forgotten

    def __post_init__(self) -> None:
        if self.odometry_epipolar_gate_px is not None and self.odometry_epipolar_gate_px <= 0:
            raise RefineError(f"invalid odometry_epipolar_gate_px={self.odometry_epipolar_gate_px}: must be > 0 "
                              "(or None: no gate)")
        if not (self.relocalize_gate_m > 0 and self.relocalize_min_votes >= 2 and self.relocalize_vote_spacing_m >= 0
                and self.relocalize_span_m > 0):
            raise RefineError(f"invalid relocalization settings: gate {self.relocalize_gate_m} m (> 0), min_votes "
                              f"{self.relocalize_min_votes} (>= 2), vote spacing {self.relocalize_vote_spacing_m} m "
                              f"(>= 0), span {self.relocalize_span_m} m (> 0)")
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


# A new odometry scale estimate re-scales the window's odometry links when it moved by more than this.
SCALE_UPDATE_TOLERANCE = 1e-4
CHI2_1_MEDIAN = 0.454936  # median of a chi-square variable with 1 degree of freedom


def had_global_input(selected: Candidate | None) -> bool:
    """Whether a frame came with a global pose (a selected candidate with a pose)."""
    return selected is not None and selected.ok


def _geometric_mean(values: np.ndarray) -> float:
    return float(np.exp(np.mean(np.log(values))))


class KeyframeScatter:
    """The keyframe results' own error variance per camera axis, from how they scatter about the odometry.

    Each late global pose (its translation, rotation and odometry pose) is a fix. Over the last
    `fit_fixes` fixes, each older fix's position is compared with the newest one's carried to it by
    the (scale-corrected) odometry, in the newest one's camera axes; the odometry's drift between
    them is smooth in the distance D driven, so a quadratic in D is fitted per axis and the residual
    variance (``SSR / (n - 3)``) is what the fixes scatter by themselves. The newest fix's own error
    is common to every comparison and goes into the fit's constant. :attr:`variance` is the median of
    the last `estimates` such values (None before `min_fixes` fixes): the median, because one wrong
    keyframe result in a fit would otherwise inflate the estimate for the next `fit_fixes` fixes.
    """

    def __init__(self, min_fixes: int = 8, fit_fixes: int = 12, estimates: int = 20) -> None:
        if not 5 <= min_fixes <= fit_fixes or estimates < 1:
            raise RefineError(f"invalid keyframe scatter settings: min_fixes {min_fixes} (>= 5), fit_fixes "
                              f"{fit_fixes} (>= min_fixes), estimates {estimates}")
        self.min_fixes = int(min_fixes)
        self._fixes: deque[tuple[np.ndarray, np.ndarray]] = deque(maxlen=int(fit_fixes))  # (map pose, odom pose)
        self._estimates: deque[np.ndarray] = deque(maxlen=int(estimates))

    def restart(self) -> None:
        """Forget the fixes (a new odometry segment); the estimates, a property of the maps, stay."""
        self._fixes.clear()

    def add(self, world_from_cam0: np.ndarray, odom_from_cam0: np.ndarray, scale: float = 1.0) -> None:
        """One keyframe result and its frame's odometry pose; `scale` corrects the odometry's translations."""
        self._fixes.append((np.asarray(world_from_cam0, np.float64), np.asarray(odom_from_cam0, np.float64)))
        if len(self._fixes) < self.min_fixes:
            return
        k_new, o_new = self._fixes[-1]
        rows, dist = [], []
        for k_old, o_old in list(self._fixes)[:-1]:
            step = o_new[:3, :3].T @ (o_old[:3, 3] - o_new[:3, 3]) * scale  # newest -> old, newest's cam0 axes
            carried = k_new[:3, 3] + k_new[:3, :3] @ step
            rows.append(k_new[:3, :3].T @ (k_old[:3, 3] - carried))
            dist.append(float(np.linalg.norm(step)))
        d = np.asarray(dist)
        design = np.c_[np.ones_like(d), d, d ** 2]
        coef, *_ = np.linalg.lstsq(design, np.asarray(rows), rcond=None)
        resid = np.asarray(rows) - design @ coef
        self._estimates.append(np.sum(resid ** 2, axis=0) / (len(d) - design.shape[1]))

    @property
    def variance(self) -> np.ndarray | None:
        """Per camera axis (x across, y down, z along) variance of a keyframe result (m^2), or None yet."""
        return np.median(np.array(self._estimates), axis=0) if self._estimates else None


class CovarianceScale:
    """Innovation-based factors for the published covariances (an adaptive filter's covariance matching).

    A late global pose of frame k (a keyframe result, 1-2 s after the frame was published) is an
    independent check of what was published for k. Per camera axis (x right, y down, z forward:
    across, vertical, along the road, whose errors differ) the innovation ``e_i`` of the translation
    and its published variance ``C_ii`` give ``e_i^2 / C_ii``, a chi-square variable with 1 degree of
    freedom if ``C`` is right. :attr:`factors` are the medians of the last `samples` of them over
    that of the chi-square (0.455), once there are `min_samples` (else 1), clipped to `limits`:
    the variance factors along each axis that make the published covariances consistent with what
    the keyframe results show.

    The keyframe result's own error is in ``e`` too: ``Var(e) = Var(published) + Var(keyframe)``.
    Given that variance per axis (:meth:`set_keyframe_variance`, from :class:`KeyframeScatter`),
    each factor is cut by the share of the innovations' variance (``median(e^2) / 0.455``) it
    explains, to no less than `min_share` of it. Without it the factors err on the large side: they
    would make the published bound hold the keyframe results' error as well as the pose's own.
    """

    def __init__(self, min_samples: int = 5, samples: int = 50, limits: tuple[float, float] = (1e-3, 1e3),
                 min_share: float = 0.25) -> None:
        if min_samples < 1 or samples < min_samples or not 0 < limits[0] < limits[1] or not 0 < min_share <= 1:
            raise RefineError(f"invalid covariance scale settings: min_samples {min_samples}, samples {samples}, "
                              f"limits {limits}, min_share {min_share}")
        self.min_samples, self.limits = int(min_samples), (float(limits[0]), float(limits[1]))
        self.min_share = float(min_share)
        self._ratios: deque[np.ndarray] = deque(maxlen=int(samples))
        self._squares: deque[np.ndarray] = deque(maxlen=int(samples))
        self._keyframe_variance: np.ndarray | None = None

    def add(self, error_cam: np.ndarray, covariance_cam: np.ndarray) -> None:
        """One innovation (3,) and the published translation covariance (3, 3) it is checked against, both in
        the camera axes of the published pose."""
        e = np.asarray(error_cam, np.float64).reshape(3)
        var = np.diag(np.asarray(covariance_cam, np.float64).reshape(3, 3))
        if np.all(np.isfinite(e)) and np.all(var > 0):
            self._ratios.append(e ** 2 / var)
            self._squares.append(e ** 2)

    def set_keyframe_variance(self, variance_cam: np.ndarray | None) -> None:
        """The global poses' own error variance per camera axis (m^2; None: not known, nothing subtracted)."""
        v = None if variance_cam is None else np.asarray(variance_cam, np.float64).reshape(3)
        self._keyframe_variance = v if v is not None and np.all(np.isfinite(v)) and np.all(v >= 0) else None

    @property
    def published_share(self) -> np.ndarray:
        """Per axis, the share of the innovations' variance that is the published pose's (ones when unknown)."""
        if self._keyframe_variance is None or len(self._squares) < self.min_samples:
            return np.ones(3)
        total = np.median(np.array(self._squares), axis=0) / CHI2_1_MEDIAN
        share = 1.0 - np.divide(self._keyframe_variance, total, out=np.ones(3), where=total > 0)
        return np.clip(share, self.min_share, 1.0)

    @property
    def factors(self) -> np.ndarray:
        """Variance factors along the camera's x, y, z (ones until there are enough samples)."""
        if len(self._ratios) < self.min_samples:
            return np.ones(3)
        raw = np.median(np.array(self._ratios), axis=0) / CHI2_1_MEDIAN
        return np.clip(raw * self.published_share, *self.limits)

    @property
    def value(self) -> float:
        """The factors' geometric mean (applied to the rotation block)."""
        return _geometric_mean(self.factors)

    @property
    def samples(self) -> int:
        """Innovations behind :attr:`factors`."""
        return len(self._ratios)

    def apply(self, pose: RefinedPose) -> RefinedPose:
        """`pose` with its ROS covariance scaled: translation along the camera axes, rotation by :attr:`value`."""
        if pose.covariance_ros is None or pose.world_from_cam0 is None or self.samples < self.min_samples:
            return pose
        factors = self.factors  # two medians over the samples: once per pose
        r = pose.world_from_cam0[:3, :3]
        j = np.zeros((6, 6))
        j[:3, :3] = r @ np.diag(np.sqrt(factors)) @ r.T
        j[3:, 3:] = math.sqrt(_geometric_mean(factors)) * np.eye(3)
        return replace(pose, covariance_ros=j @ pose.covariance_ros @ j.T)


class OdometryScale:
    """Running estimate of the odometry's scale error: map chord / odometry chord between global poses.

    Each new fix (a frame's odometry position and its global position) is paired with the kept
    fixes whose odometry chord to it is within [min_baseline_m, max_baseline_m]; a pair's ratio
    farther than `max_correction` from 1 is dropped (a wrong global pose). :attr:`value` is the
    weighted median of the kept pairs' ratios, each weighted by its chord squared (a chord's error
    is about that of the two global poses, whatever its length, so a ratio's variance falls with
    the chord squared), once the weights sum to ``min_weight_m`` squared (e.g. one 7 m chord),
    else 1. Fixes (and their pairs) older than `max_baseline_m` of odometry chord from the newest
    are dropped, so the estimate follows a scale error that changes along the drive; beyond
    `max_fixes` (default: the fixes of a straight `max_baseline_m`, one per `spacing_m`) the oldest
    go too, so a drive that stays near where it was (a loop, circling a block, a looped replay)
    keeps memory and time per fix bounded (without it the fixes, and their pairs quadratically, would
    grow with every lap).

    With 1-2 cm global poses (keyframe results) one 7 m chord is good to about 0.2-0.4 %; a VIO
    0.35 % off in scale is 4 cm off 1.5 s (11 m) after the last global pose, so the estimate is
    used from the second keyframe result of a drive on. The minimum baseline (5 m) and the weight
    of one 7 m chord are below the keyframe distance (8 m), so on a drive fast enough for the
    distance trigger the first two keyframe results already give an estimate, and the drive's first
    seconds, where the raw odometry's scale error hurts most, are corrected.
    """

    def __init__(self, min_baseline_m: float = 5.0, max_baseline_m: float = 150.0, max_correction: float = 0.03,
                 min_weight_m: float = 7.0, spacing_m: float = 1.0, max_fixes: int | None = None) -> None:
        if not (0 < min_baseline_m < max_baseline_m and 0 < max_correction < 1 and min_weight_m > 0):
            raise RefineError(f"invalid odometry scale settings: baselines {min_baseline_m}-{max_baseline_m} m, "
                              f"max_correction {max_correction}, min_weight_m {min_weight_m}")
        if max_fixes is None:
            max_fixes = max(2, math.ceil(max_baseline_m / spacing_m) + 1)
        if max_fixes < 2:
            raise RefineError(f"invalid odometry scale settings: max_fixes {max_fixes}; a chord needs 2 fixes")
        self.max_fixes = int(max_fixes)
        self.min_baseline_m, self.max_baseline_m = float(min_baseline_m), float(max_baseline_m)
        self.max_correction, self.min_weight_m, self.spacing_m = float(max_correction), float(min_weight_m), spacing_m
        self._fixes: deque[tuple[int, np.ndarray, np.ndarray]] = deque()  # (id, odometry xyz, map xyz)
        # Kept pairs: the older fix's id, the chord ratio and its weight (chord squared).
        self._pair_id = np.zeros(0, np.int64)
        self._pair_ratio = np.zeros(0)
        self._pair_weight = np.zeros(0)
        self._next_id = 0
        self._value = 1.0
        self.rejected = 0

    def reset(self) -> None:
        """Forget every fix and pair (a new odometry)."""
        self._fixes.clear()
        self._pair_id, self._pair_ratio, self._pair_weight = np.zeros(0, np.int64), np.zeros(0), np.zeros(0)
        self._value = 1.0

    def add_fix(self, odom_xyz: np.ndarray, map_xyz: np.ndarray) -> None:
        """One frame's odometry position and global (map) position."""
        o, m = np.asarray(odom_xyz, np.float64), np.asarray(map_xyz, np.float64)
        if self._fixes:
            # Fixes beyond the longest baseline are of no further use (the drive goes on): drop them and their pairs.
            while self._fixes and np.linalg.norm(self._fixes[0][1] - o) > self.max_baseline_m:
                self._fixes.popleft()
            keep = self._pair_id >= (self._fixes[0][0] if self._fixes else self._next_id)
            if not keep.all():
                self._pair_id, self._pair_ratio, self._pair_weight = (
                    self._pair_id[keep], self._pair_ratio[keep], self._pair_weight[keep])
            if self._fixes:
                ids = np.array([f[0] for f in self._fixes], np.int64)
                fo = np.array([f[1] for f in self._fixes])
                fm = np.array([f[2] for f in self._fixes])
                do = np.linalg.norm(fo - o, axis=1)
                use = np.flatnonzero((do >= self.min_baseline_m) & (do <= self.max_baseline_m))
                ratio = np.linalg.norm(fm[use] - m, axis=1) / do[use]
                good = np.abs(ratio - 1.0) <= self.max_correction
                self.rejected += int((~good).sum())
                self._pair_id = np.concatenate([self._pair_id, ids[use[good]]])
                self._pair_ratio = np.concatenate([self._pair_ratio, ratio[good]])
                self._pair_weight = np.concatenate([self._pair_weight, do[use[good]] ** 2])
                self._update()
                if np.linalg.norm(self._fixes[-1][1] - o) < self.spacing_m:
                    return  # fixes are kept about a metre apart
        self._fixes.append((self._next_id, o, m))
        self._next_id += 1
        while len(self._fixes) > self.max_fixes:  # a drive that stays near where it was: the oldest go
            self._fixes.popleft()  # (their pairs at the next fix)

    def _update(self) -> None:
        r, w = self._pair_ratio, self._pair_weight
        if not len(r) or w.sum() < self.min_weight_m ** 2:
            self._value = 1.0
            return
        order = np.argsort(r)
        c = np.cumsum(w[order])
        self._value = float(r[order][np.searchsorted(c, 0.5 * c[-1])])

    @property
    def value(self) -> float:
        """Factor for the odometry's translations (1 until the pairs weigh enough)."""
        return self._value

    @property
    def samples(self) -> int:
        """Chord pairs behind :attr:`value`."""
        return len(self._pair_ratio)


class RelocalizationVote:
    """Whether the global poses say the trajectory is in the wrong place, and where it is.

    Each global pose of a frame with odometry places the odometry frame in the map
    (``map_from_odom = map_from_cam0 @ inv(odom_from_cam0)``). A pose farther than `gate_m` from the
    pose refined for its frame disagrees with the trajectory. Two disagreeing poses agree with each
    other when their ``map_from_odom`` differ by at most ``0.3 m + 1 %`` of the odometry path between
    them (the VIO's drift) and 3 degrees. Poses closer than `spacing_m` along the odometry count as
    one vote (a tracked stretch is one observation, not one per frame). :meth:`add` returns True when
    the newest pose and those agreeing with it reach `min_votes` and at least twice the votes of the
    poses that agreed with the trajectory over the same stretch (a correct trajectory keeps its own
    poses agreeing, and look-alike places rarely place the odometry the same way several times).
    """

    TOLERANCE_M = 0.3
    TOLERANCE_DRIFT = 0.01
    TOLERANCE_DEG = 3.0

    def __init__(self, *, gate_m: float = 1.0, min_votes: int = 3, spacing_m: float = 3.0,
                 span_m: float = 300.0) -> None:
        self.gate_m, self.min_votes, self.spacing_m, self.span_m = gate_m, min_votes, spacing_m, span_m
        self._fixes: deque[tuple[float, np.ndarray, bool]] = deque()  # (odometry path m, map_from_odom, agrees)
        self._path_m = 0.0
        self._last_odom: np.ndarray | None = None

    def restart(self) -> None:
        """Forget every vote (a relocalization happened, or the stream restarted)."""
        self._fixes.clear()

    def add(self, odom_from_cam0: np.ndarray, fix_world_from_cam0: np.ndarray | None,
            refined_world_from_cam0: np.ndarray | None) -> bool:
        """The newest frame's odometry (the path goes on), its global pose (None: none) and the pose refined
        for it; True = relocalize."""
        odo = np.asarray(odom_from_cam0, np.float64)
        if self._last_odom is not None:
            self._path_m += float(np.linalg.norm(odo[:3, 3] - self._last_odom[:3, 3]))
        self._last_odom = odo
        while self._fixes and self._fixes[0][0] < self._path_m - self.span_m:
            self._fixes.popleft()
        return self.vote(odo, fix_world_from_cam0, refined_world_from_cam0)

    def vote(self, odom_from_cam0: np.ndarray, fix_world_from_cam0: np.ndarray | None,
             refined_world_from_cam0: np.ndarray | None) -> bool:
        """A global pose of a recent frame (a late keyframe result: its odometry, the pose refined for it), at
        the path's current position; True = relocalize."""
        if fix_world_from_cam0 is None or refined_world_from_cam0 is None:
            return False
        odo = np.asarray(odom_from_cam0, np.float64)
        agrees = bool(np.linalg.norm(fix_world_from_cam0[:3, 3] - refined_world_from_cam0[:3, 3]) <= self.gate_m)
        t_new = fix_world_from_cam0 @ invert_transform(odo)
        self._fixes.append((self._path_m, t_new, agrees))
        if agrees:
            return False
        cluster = [d for d, t, a in self._fixes if not a and self._consistent(t, t_new, self._path_m - d)]
        votes = self._votes(cluster)
        if votes < self.min_votes:
            return False
        support = self._votes([d for d, _, a in self._fixes if a and d >= min(cluster)])
        return votes >= 2 * support

    def _consistent(self, a: np.ndarray, b: np.ndarray, path_m: float) -> bool:
        d = invert_transform(a) @ b
        angle = math.degrees(math.acos(float(np.clip((np.trace(d[:3, :3]) - 1.0) / 2.0, -1.0, 1.0))))
        return (float(np.linalg.norm(d[:3, 3])) <= self.TOLERANCE_M + self.TOLERANCE_DRIFT * abs(path_m)
                and angle <= self.TOLERANCE_DEG)

    def _votes(self, path_positions: Sequence[float]) -> int:
        votes, last = 0, -math.inf
        for d in sorted(path_positions):
            if d - last >= self.spacing_m:
                votes, last = votes + 1, d
        return votes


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
        self._applied_scale = 1.0  # the scale the window's odometry links carry (see _apply_scale)
        self.covariance_scale = CovarianceScale()
        self.keyframe_scatter = KeyframeScatter()
        # stamp -> (published translation, rotation, unscaled translation covariance), for the innovations
        self._published: OrderedDict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = OrderedDict()
        self._waiting: list[int] = []  # stamps of this segment refined without a pose so far
        self._last_odom: tuple[int, np.ndarray] | None = None  # the newest refined frame with odometry
        self.gated_matches = 0  # 2D-2D matches dropped by the odometry's epipolar gate
        self.gated_pairs = 0    # frame pairs left with too few of them (no 2D-2D term)
        self.relocalization = RelocalizationVote(gate_m=c.relocalize_gate_m, min_votes=c.relocalize_min_votes,
                                                 spacing_m=c.relocalize_vote_spacing_m, span_m=c.relocalize_span_m)
        self.relocalizations = 0  # restarts of the window the global poses voted for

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
        self._published.clear()
        self._applied_scale = self.scale.value if self.config.estimate_odometry_scale else 1.0
        self.keyframe_scatter.restart()
        self.resets += 1

    def _apply_scale(self) -> None:
        """Bring the window's odometry links to the current scale estimate (it moves most early in a drive,
        while the frames since the last global pose are chained by the earlier one)."""
        if not self.config.estimate_odometry_scale:
            return
        value = self.scale.value
        if abs(value / self._applied_scale - 1.0) > SCALE_UPDATE_TOLERANCE:
            self._refiner.scale_odometry(value / self._applied_scale)
            self._applied_scale = value

    def _odometry_step(self, odom_a: np.ndarray, odom_b: np.ndarray) -> np.ndarray:
        """cam_a_from_cam_b from two odometry poses, its translation corrected by the estimated scale."""
        rel = invert_transform(odom_a) @ odom_b
        if self.config.estimate_odometry_scale:
            rel[:3, 3] *= self.scale.value
        return rel

    def _gate(self, matches: TwoViewMatches, cam_a_from_cam_b: np.ndarray) -> TwoViewMatches | None:
        """The matches consistent with the odometry's step a -> b (``odometry_epipolar_gate_px``)."""
        gate = self.config.odometry_epipolar_gate_px
        if gate is None or not len(matches):
            return matches
        err = sampson_errors_px(invert_transform(cam_a_from_cam_b), matches.uv_a, matches.uv_b,
                                self.camera, self.camera)
        keep = err <= gate
        self.gated_matches += int((~keep).sum())
        if keep.all():
            return matches
        if keep.sum() < self.config.min_gated_matches:
            self.gated_pairs += 1
            return None
        return TwoViewMatches(stamp_a_ns=matches.stamp_a_ns, stamp_b_ns=matches.stamp_b_ns,
                              uv_a=matches.uv_a[keep], uv_b=matches.uv_b[keep])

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
        odo = self.odometry_at(stamp_ns)
        if self.config.relocalize and ok and est is not None and odo is not None:
            strongest = max(ok, key=lambda c: max(c.num_inliers, len(c.uv_inliers)))
            if self.relocalization.vote(odo, strongest.world_from_cam0, est):
                return self._relocalize_late(int(stamp_ns), strongest, odo)
        if est is not None:
            ok = [c for c in ok if np.linalg.norm(c.world_from_cam0[:3, 3] - est[:3, 3])
                  <= self.config.late_global_gate_m]
        if not ok:
            return None
        best = max(ok, key=lambda c: max(c.num_inliers, len(c.uv_inliers)))
        published = self._published.pop(int(stamp_ns), None)
        if published is not None:
            t, r, cov = published
            self.covariance_scale.add(r.T @ (best.world_from_cam0[:3, 3] - t), r.T @ cov @ r)
        if odo is not None:
            self.scale.add_fix(odo[:3, 3], best.world_from_cam0[:3, 3])
            if self.config.subtract_keyframe_noise:
                self.keyframe_scatter.add(best.world_from_cam0, odo, self.scale.value)
                self.covariance_scale.set_keyframe_variance(self.keyframe_scatter.variance)
        done = self._refiner.update_global(stamp_ns, best.world_from_cam0, best.uv_inliers, best.points_in_world,
                                           max(best.num_inliers, len(best.uv_inliers)))
        return best if done else None

    def _relocalize_late(self, stamp_ns: int, fix: Candidate, odo: np.ndarray) -> Candidate:
        """Restart the window from a late global pose the relocalization vote chose: the next frame chains from
        it by the odometry (the frames published since keep what they got)."""
        self.reset()
        self.relocalization.restart()
        self.relocalizations += 1
        self._refiner.push(RefineFrame.from_candidate(stamp_ns, fix, self.camera))
        self._prev_stamp, self._prev_odom, self._last_odom = stamp_ns, odo, (stamp_ns, odo)
        return fix

    def add_frame(self, stamp_ns: int, selected: Candidate | None, tracks: TwoViewMatches | None) -> OnlineResult:
        """Refine frame `stamp_ns`; a stamp not after the previous one resets the window first."""
        did_reset = False
        if self._prev_stamp is not None and stamp_ns <= self._prev_stamp:
            self.reset()
            did_reset = True
        self._apply_scale()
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
        if matches is not None and rel is not None:
            matches = self._gate(matches, rel)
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
        if (self.config.relocalize and odo is not None
                and self.relocalization.add(odo, selected.world_from_cam0 if had_global_input(selected) else None,
                                            pose.world_from_cam0)):
            # The global poses place the drive elsewhere, consistently: start over from this frame's.
            self.reset()
            self.relocalization.restart()
            self.relocalizations += 1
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
        had_global = bool(selected is not None and selected.ok)
        if pose.world_from_cam0 is not None and pose.covariance_ros is not None and not had_global:
            self._published[int(stamp_ns)] = (pose.world_from_cam0[:3, 3].copy(), pose.world_from_cam0[:3, :3].copy(),
                                              pose.covariance_ros[:3, :3].copy())
            while len(self._published) > 4 * self.config.window:
                self._published.popitem(last=False)
        if self.config.calibrate_covariance:
            pose = self.covariance_scale.apply(pose)
            backfill = tuple(self.covariance_scale.apply(p) for p in backfill)
        return OnlineResult(pose=pose, had_global_pose=had_global, had_odometry=odo is not None, reset=did_reset,
                            backfill=backfill)
