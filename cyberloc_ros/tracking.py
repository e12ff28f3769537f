"""Map tracking between keyframes: every map's 2D-3D inliers followed frame to frame by optical flow.

Full single-image localization (features, retrieval, matching, RANSAC-PnP against every map)
costs seconds per frame on a 2-core machine. A vehicle needs a pose for every frame within a
fraction of a second, so the real-time graph localizes *keyframes* fully and tracks in between:

1. :class:`~cyberloc_ros.keyframes.KeyframePolicy`: a keyframe once the vehicle has driven or turned
   far enough since the last one, its tracks die out, tracking is lost, or at the latest after
   ``keyframe_interval_s`` (:mod:`cyberloc_ros.keyframes` holds the whole keyframe state machine).
2. :meth:`MapTracker.reseed`: a keyframe's correspondences that fit its candidate pose (per map)
   become that map's tracks: query pixels (cam0 and cam1) bound to map points, a query keypoint's
   multi-view (sfm, slam) point before its stereo (disparity, dense) one (``seed_kinds``).
3. :meth:`MapTracker.push`: each new stereo frame moves every track by pyramidal Lucas-Kanade
   with a forward-backward check, refines it (every ``align_every_m`` driven) by aligning the
   track's keyframe patch onto the frame (affine warp, :mod:`cyberloc_ros.patch_alignment`), so the
   flow's sub-pixel errors do not add up over the frames, then solves each map's pose by RANSAC-PnP
   on its tracks (the rig as a generalized camera). The result is one
   :class:`~cyberloc_ros.records.Candidate` per map, as full localization gives, so consensus and
   refinement run unchanged. The same flow gives the cam0 k-1 -> k 2D-2D matches (tracks plus
   fresh corners) for the Sampson terms.

Every tracked pose is still an absolute pose against the map's own 3D points (not chained
relative motion): drift can only come from the 2D tracks, which the forward-backward check and
the PnP inlier test prune. A keyframe whose result arrives late (the real-time graph) is
re-based onto the newest frame through the buffered images (:meth:`MapTracker.reseed` with an
older stamp). Tracks that live that long drift, so the real-time graph also checks every tracked
pose against the last keyframe result carried by the odometry (:func:`check_against_keyframe`
for gross errors, :class:`TrackDrift` for what the tracks added since their seeds).
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field, replace
from typing import Any, Mapping, Sequence

import numpy as np

from cyberloc_ros.camera import StereoRig
from cyberloc_ros.geometry import invert_transform
from cyberloc_ros.localization import KINDS, Correspondences, remove_duplicate_matches
from cyberloc_ros.pnp import (
    MIN_CORRESPONDENCES,
    PnPConfig,
    SolverError,
    camera_dict,
    rig_reprojection_errors_px,
    solve_generalized_pnp_ransac,
    solve_pnp_ransac,
)
from cyberloc_ros.records import Candidate, TwoViewMatches

# cv2, poselib and patch_alignment (which needs cv2) are imported in the functions that use them:
# `cyberloc --help` imports this module (the commands' configuration defaults), and must not pay for them.
__all__ = ["KEYFRAME_POLICY_PARAMETERS", "MapTracker", "OdometryAnchor", "TrackedFrame", "TrackDrift", "TrackingConfig",
           "TrackingError", "check_against_keyframe", "keyframe_seeds", "merge_keyframe", "seed_rows",
           "spread_rows", "tracking_lost", "tracking_prior", "with_keyframe_policy", "withhold_tracked"]


class TrackingError(ValueError):
    """Tracking inputs that do not fit together (images, stamps, maps, config)."""


def _tracking_pnp() -> PnPConfig:
    # Tracks are mostly inliers: RANSAC stops after a few dozen iterations.
    return PnPConfig(max_iterations=1_000, min_iterations=20, success_probability=0.999,
                     max_reprojection_error_px=4.0, min_inliers=MIN_CORRESPONDENCES)


@dataclass(frozen=True, kw_only=True)
class TrackingConfig:
    """Keyframe schedule, optical flow and tracked-PnP settings."""

    # Keyframe policy (:class:`~cyberloc_ros.keyframes.KeyframePolicy`): a frame is localized fully when the
    # vehicle has driven `keyframe_distance_m` or turned `keyframe_rotation_deg` since the last keyframe (SLAM
    # odometry; the tracked pose without it), when fewer than `keyframe_min_track_fraction` of the best map's
    # tracks survive, when tracking is lost, and at the latest `keyframe_interval_s` of stamps after the last
    # one (0 = every frame a keyframe). Distance, not time: the tracks die with the metres driven, whatever
    # the frame rate and the speed (a per-second schedule is one keyframe per 30 m at 30 m/s). Below 8 m/s
    # the interval decides, so a slow drive keeps a keyframe a second. None / 0 turns a trigger off.
    keyframe_interval_s: float = 1.0
    keyframe_distance_m: float | None = 8.0
    keyframe_rotation_deg: float | None = 10.0
    keyframe_min_track_fraction: float = 0.0
    window_px: int = 15  # Lucas-Kanade window side
    pyramid_levels: int = 3
    max_forward_backward_px: float = 0.5  # a track whose backward flow misses its start by more is dropped
    seed_max_error_px: float = 3.0  # keyframe correspondences within this of the candidate pose start tracks
    # ... of these map kinds, a query keypoint's point of an earlier kind first (None: every kind, least error
    # first). Multi-view points before stereo ones: a disparity point's depth error (quadratic in the depth)
    # is invisible at the keyframe and grows into the tracked pose as the car drives towards it, while a
    # multi-view point's error does not grow with the depth that way.
    seed_kinds: tuple[str, ...] | None = ("sfm", "slam", "disparity", "dense")
    min_inliers: int = 15  # a tracked candidate needs this many PnP inliers among its tracks
    corners: int = 200  # extra Shi-Tomasi corners per frame for the k-1 -> k 2D-2D matches
    epipolar_px: float | None = 2.0  # essential-matrix check of the 2D-2D matches; None = off
    buffer_frames: int = 60  # images kept to re-base a late keyframe onto the newest frame (6 s at 10 Hz)
    # A late keyframe's seeds are moved through up to this many buffered images one frame at a time; an
    # older result is projected straight onto the newest frame from its predicted pose (one flow step
    # across a large change of view, which loses far more tracks than the frame-by-frame chain).
    chain_frames: int = 30
    hood_rows: int = 40  # bottom rows without corners (the car hood)
    # Real-time graph (keyframe results come late, tracks live for seconds): a tracked pose farther than this
    # from the last keyframe's pose moved by the odometry fails and its map's tracks are dropped (tracks that
    # slid onto the wrong texture); None = no check. The bound grows by `deviation_per_m` per metre driven
    # since that keyframe (odometry drift). Held keyframes (--rate 0, the batch pipeline) do not check.
    max_deviation_m: float | None = 0.5
    deviation_per_m: float = 0.02
    # Also real time: a tracked pose whose offset from that keyframe prediction changed by more than this
    # since its tracks were seeded fails too (:class:`TrackDrift`: the tracks drift, whatever the keyframe's
    # own error); the bound grows by `drift_per_m` per metre driven since the seeds' first frame.
    max_drift_m: float | None = 0.04
    drift_per_m: float = 0.005
    # Real time only: tracked poses are published as the frame's global pose candidates. Off by default:
    # seeds chained through a late result's buffered frames slide, so even the tracked poses that pass the
    # checks are centimetres off and pull the streamed pose away from what the late keyframe results (in the
    # refiner's window at their own frames) and the scale-corrected odometry give; `cyberloc bench tracking`
    # measures both. They still give the keyframes' priors and the checks; held keyframes (--rate 0, the
    # batch pipeline) always publish them.
    real_time_tracked_poses: bool = False
    # Real time only: a late keyframe result is also published on the next frame, as its pose moved there by
    # the odometry, for the maps without a tracked pose. Off by default: the refiner takes each late result
    # at its own frame (OnlineRefiner.add_late_global), and the carried copy would count it twice, moved by
    # the raw odometry (unscaled) from an anchor the tracked poses also move, so its scale error pulls the
    # streamed pose along the road. On for a refiner without late keyframes.
    carry_keyframe_poses: bool = False
    # Real time only: a keyframe result seeds at most this many tracks per map and camera, spread over the
    # image (:func:`spread_rows`); None = every correspondence that fits the pose. At a real rate the tracked
    # poses are not published, only the keyframe priors and the checks come from them, and the optical flow
    # costs per track: the late results' seeds are moved through every buffered frame since their keyframe.
    real_time_max_seeds: int | None = 150
    # Each track's flow position is refined by aligning its keyframe patch onto the frame, once the tracked pose
    # has moved `align_every_m` since the last alignment (MapTracker._align_to_keyframe): without it the flow's
    # sub-pixel errors add up frame after frame (at 30 Hz three times as many per metre as at 10 Hz), while an
    # alignment to the keyframe patch has the error of one step, however far the track has come.
    # A track is dropped when its patch moves more than `align_max_shift_px` from the flow's position or
    # matches worse than `align_min_ncc`.
    align_to_keyframe: bool = True
    align_max_shift_px: float = 2.0
    align_min_ncc: float = 0.7
    align_half_size_px: int = 9
    align_iterations: int = 15
    align_every_m: float = 1.0  # ... once the tracked pose has moved this far since the last alignment
    pnp: PnPConfig = field(default_factory=_tracking_pnp)

    def __post_init__(self) -> None:
        if self.seed_kinds is not None and (not self.seed_kinds or any(k not in KINDS for k in self.seed_kinds)):
            raise TrackingError(f"tracking config seed_kinds={self.seed_kinds}: expected map kinds among "
                                f"{', '.join(KINDS)} (or None = every kind)")
        for name in ("keyframe_distance_m", "keyframe_rotation_deg"):
            value = getattr(self, name)
            if value is not None and not (np.isfinite(value) and value > 0):
                raise TrackingError(f"tracking config {name}={value}: expected a positive number (or None = off)")
        if not (0.0 <= self.keyframe_min_track_fraction < 1.0) or not np.isfinite(self.keyframe_interval_s):
            raise TrackingError(f"tracking config keyframe_min_track_fraction={self.keyframe_min_track_fraction}, "
                                f"keyframe_interval_s={self.keyframe_interval_s}: expected a fraction in [0, 1) "
                                "(0 = off) and a finite interval >= 0 s (0 = every frame a keyframe)")
        if (self.keyframe_interval_s < 0 or self.window_px < 5 or self.pyramid_levels < 0
                or self.max_forward_backward_px <= 0 or self.seed_max_error_px <= 0
                or self.min_inliers < MIN_CORRESPONDENCES or self.buffer_frames < 2 or self.corners < 0
                or self.chain_frames < 0
                or (self.max_deviation_m is not None and self.max_deviation_m <= 0) or self.deviation_per_m < 0
                or (self.max_drift_m is not None and self.max_drift_m <= 0) or self.drift_per_m < 0
                or (self.real_time_max_seeds is not None and self.real_time_max_seeds < self.min_inliers)):
            raise TrackingError(f"invalid tracking config {self}: need keyframe_interval_s >= 0, window_px >= 5, "
                                f"positive thresholds, min_inliers >= {MIN_CORRESPONDENCES}, buffer_frames >= 2, "
                                "real_time_max_seeds >= min_inliers (or None)")


# The keyframe policy's fields, as ROS parameters of the pnp node (same names; <= 0 turns distance and rotation off)
# and `cyberloc localize` flags; keyframe_interval_s is declared with `tracking` on every node.
KEYFRAME_POLICY_PARAMETERS = {
    "keyframe_distance_m": "a keyframe once the odometry has driven this far since the last one (<= 0: off)",
    "keyframe_rotation_deg": "a keyframe once the odometry has turned this much since the last one (<= 0: off)",
    "keyframe_min_track_fraction": "a keyframe once the best map keeps fewer than this share of its seeded tracks "
                                   "(0: off)",
}


def with_keyframe_policy(config: TrackingConfig, parameters: Mapping[str, Any]) -> TrackingConfig:
    """`config` with the keyframe policy values `parameters` gives, by parameter name (the pnp node's, the
    report's ``tracking`` block): ``keyframe_interval_s`` and :data:`KEYFRAME_POLICY_PARAMETERS`, where a
    distance or rotation <= 0 turns that trigger off; other keys are ignored. Checked by TrackingConfig."""
    values: dict[str, Any] = {}
    if parameters.get("keyframe_interval_s") is not None:
        values["keyframe_interval_s"] = float(parameters["keyframe_interval_s"])
    for name in ("keyframe_distance_m", "keyframe_rotation_deg"):
        if parameters.get(name) is not None:
            values[name] = float(parameters[name]) if float(parameters[name]) > 0 else None
    if parameters.get("keyframe_min_track_fraction") is not None:
        values["keyframe_min_track_fraction"] = float(parameters["keyframe_min_track_fraction"])
    return replace(config, **values)


def tracking_lost(candidates: Sequence[Candidate]) -> bool:
    """No map has a tracked pose: the next keyframe should not wait for the schedule."""
    return not any(c.world_from_cam0 is not None for c in candidates)


def withhold_tracked(candidates: Sequence[Candidate]) -> list[Candidate]:
    """Real time without ``real_time_tracked_poses``: each tracked pose as a failed candidate (stats kept)."""
    return [Candidate(map_id=c.map_id, world_from_cam0=None, num_inliers=c.num_inliers,
                      stats={**c.stats, "withheld_tracked": 1.0},
                      failure="tracked pose not published at a real rate (real_time_tracked_poses is off)")
            if c.world_from_cam0 is not None else c for c in candidates]


class OdometryAnchor:
    """The newest map poses seen, carried to a later frame by the SLAM odometry: a keyframe's prior
    when no map is tracked (after a loss, or a keyframe result too late to carry its tracks).

    Over a few seconds VIO drifts by centimetres to decimetres and a fraction of a degree, well within
    the guided matching radius and the prior gate.
    """

    def __init__(self, min_inliers: int, max_age_s: float = 30.0) -> None:
        self.min_inliers = int(min_inliers)
        self.max_age_ns = int(max_age_s * 1e9)
        self._stamp: int | None = None
        self._odom: np.ndarray | None = None
        self._poses: dict[str, np.ndarray] = {}
        self._support: dict[str, int] = {}      # maps solved at the anchor frame itself: their inliers

    @property
    def stamp_ns(self) -> int | None:
        """Stamp of the anchor frame, or None."""
        return self._stamp

    @property
    def odometry(self) -> np.ndarray | None:
        """Odometry pose of the anchor frame, or None."""
        return None if self._odom is None else self._odom.copy()

    def update(self, stamp_ns: int, candidates: Sequence[Candidate], odom_from_cam0: np.ndarray | None) -> bool:
        """Anchor at this frame when it has a supported pose and its odometry is known; True if it did."""
        poses = tracking_prior(candidates, self.min_inliers)
        if not poses or odom_from_cam0 is None or (self._stamp is not None and int(stamp_ns) < self._stamp):
            return False
        self._stamp, self._odom, self._poses = int(stamp_ns), np.asarray(odom_from_cam0, np.float64), poses
        self._support = {c.map_id: int(c.num_inliers) for c in candidates
                         if c.world_from_cam0 is not None and c.num_inliers >= self.min_inliers}
        return True

    def prior(self, stamp_ns: int, odom_from_cam0: np.ndarray | None) -> dict[str, np.ndarray]:
        """Each anchored map's pose moved to `stamp_ns` by the odometry ({} without anchor, odometry, or when stale)."""
        if (self._stamp is None or odom_from_cam0 is None or int(stamp_ns) < self._stamp
                or int(stamp_ns) - self._stamp > self.max_age_ns):
            return {}
        delta = invert_transform(self._odom) @ np.asarray(odom_from_cam0, np.float64)
        return {mid: pose @ delta for mid, pose in self._poses.items()}

    def travelled_m(self, odom_from_cam0: np.ndarray | None) -> float:
        """Odometry distance (straight line) from the anchor frame to this pose; 0 without either."""
        if self._odom is None or odom_from_cam0 is None:
            return 0.0
        return float(np.linalg.norm(np.asarray(odom_from_cam0, np.float64)[:3, 3] - self._odom[:3, 3]))

    def carried(self, stamp_ns: int, odom_from_cam0: np.ndarray | None) -> dict[str, Candidate]:
        """The anchor frame's own solved poses moved to `stamp_ns`, as candidates ({} as for :meth:`prior`).

        A late keyframe result's way into the graph when its tracks could not be carried over: the
        measurement of the past frame, transported to the present by the odometry (once: the pose
        graph chains the following frames by the odometry itself). `num_inliers` is the anchor
        frame's; the candidate has no 2D-3D inliers of its own frame.
        """
        poses = self.prior(stamp_ns, odom_from_cam0)
        age_s = (int(stamp_ns) - self._stamp) / 1e9 if self._stamp is not None else 0.0
        return {mid: Candidate(map_id=mid, world_from_cam0=poses[mid], num_inliers=n,
                               stats={"odometry_carried_s": age_s})
                for mid, n in self._support.items() if mid in poses}

    def reset(self) -> None:
        """Forget the anchor (a time jump, a new drive)."""
        self._stamp, self._odom, self._poses, self._support = None, None, {}, {}


def check_against_keyframe(candidates: Sequence[Candidate], keyframe: OdometryAnchor, stamp_ns: int,
                           odom_from_cam0: np.ndarray | None, config: TrackingConfig
                           ) -> tuple[list[Candidate], list[str]]:
    """(candidates, map ids whose tracks must go): a tracked pose that left `keyframe` (an anchor updated with
    keyframe results only) moved here by the odometry by more than ``max_deviation_m`` plus
    ``deviation_per_m`` per metre driven since then fails with the distance as its reason.

    Tracks that slid onto the wrong texture still agree among themselves, so RANSAC keeps them and
    the tracked pose can be metres off with a hundred inliers, after a second or two of tracking.
    The keyframe's own pose carried by the odometry drifts by about 1 % of the distance instead.
    Without a keyframe anchor or odometry nothing is checked.
    """
    if config.max_deviation_m is None:
        return list(candidates), []
    predicted = keyframe.prior(stamp_ns, odom_from_cam0)
    if not predicted:
        return list(candidates), []
    travelled = keyframe.travelled_m(odom_from_cam0)
    bound = config.max_deviation_m + config.deviation_per_m * travelled
    out, dropped = [], []
    for c in candidates:
        ref = predicted.get(c.map_id)
        if c.world_from_cam0 is None or ref is None:
            out.append(c)
            continue
        dev = float(np.linalg.norm(c.world_from_cam0[:3, 3] - ref[:3, 3]))
        if dev <= bound:
            out.append(c)
            continue
        dropped.append(c.map_id)
        out.append(Candidate(map_id=c.map_id, world_from_cam0=None, stats={**c.stats, "deviation_m": dev},
                             failure=f"tracking lost: tracked pose {dev:.2f} m from the last keyframe moved by the "
                                     f"odometry (bound {bound:.2f} m after {travelled:.1f} m)"))
    return out, dropped


class TrackDrift:
    """Real time: fails tracked poses whose tracks drifted since they were seeded.

    Tracks slide a little every frame and the slide accumulates over the seconds after a late reseed,
    faster than the keyframe pose carried by the odometry drifts. Per map, the reference is the offset
    between the seeds' own pose at their
    keyframe (:meth:`MapTracker.seed_pose`, before they were moved onto later frames) and that
    keyframe's result; a tracked pose fails, and that map's tracks must go, when its offset from the
    keyframe moved here by the odometry differs from the reference by more than ``max_drift_m`` +
    ``drift_per_m`` per metre driven since the keyframe. The keyframe's own error is in both offsets
    and cancels: only what the tracks added counts. A map tracked from an older keyframe than the
    anchor's (its seeds failed there) takes its reference on its first frame after the new anchor.
    """

    def __init__(self, config: TrackingConfig) -> None:
        self.config = config
        self._ref: dict[str, tuple[int, int, np.ndarray, np.ndarray]] = {}  # map -> (seed, anchor, offset, odom)

    def reset(self) -> None:
        """Forget every reference (a time jump, a new drive)."""
        self._ref.clear()

    def check(self, candidates: Sequence[Candidate], keyframe: OdometryAnchor, stamp_ns: int,
              odom_from_cam0: np.ndarray | None, tracker: "MapTracker") -> tuple[list[Candidate], list[str]]:
        """(candidates, map ids whose tracks must go); `keyframe` is an anchor updated with keyframe results
        only, `tracker` the one that tracked the candidates. Without odometry or a keyframe nothing is checked."""
        cfg = self.config
        predicted = keyframe.prior(stamp_ns, odom_from_cam0) if cfg.max_drift_m is not None else {}
        anchor_stamp = keyframe.stamp_ns
        if not predicted or odom_from_cam0 is None or anchor_stamp is None:
            return list(candidates), []
        odom = np.asarray(odom_from_cam0, np.float64)
        at_anchor = keyframe.prior(anchor_stamp, keyframe.odometry)
        out, dropped = [], []
        for c in candidates:
            ref, seed = predicted.get(c.map_id), tracker.seed_stamp(c.map_id)
            if c.world_from_cam0 is None or ref is None or seed is None:
                self._ref.pop(c.map_id, None)
                out.append(c)
                continue
            offset = c.world_from_cam0[:3, 3] - ref[:3, 3]
            known = self._ref.get(c.map_id)
            if known is None or known[0] != seed or known[1] != anchor_stamp:
                seeded = tracker.seed_pose(c.map_id)
                if seed == anchor_stamp and seeded is not None and c.map_id in at_anchor:
                    known = (seed, anchor_stamp, seeded[:3, 3] - at_anchor[c.map_id][:3, 3],
                             np.asarray(keyframe.odometry, np.float64)[:3, 3].copy())
                else:  # tracked from an older keyframe: referenced here
                    known = (seed, anchor_stamp, offset, odom[:3, 3].copy())
                self._ref[c.map_id] = known
            travelled = float(np.linalg.norm(odom[:3, 3] - known[3]))
            drift = float(np.linalg.norm(offset - known[2]))
            bound = cfg.max_drift_m + cfg.drift_per_m * travelled
            if drift <= bound:
                out.append(c)
                continue
            self._ref.pop(c.map_id, None)
            dropped.append(c.map_id)
            out.append(Candidate(map_id=c.map_id, world_from_cam0=None, stats={**c.stats, "drift_m": drift},
                                 failure=f"tracking lost: tracks drifted {drift:.2f} m against the last keyframe moved "
                                         f"by the odometry since they were seeded (bound {bound:.2f} m after "
                                         f"{travelled:.1f} m)"))
        return out, dropped


def merge_keyframe(full: Sequence[Candidate], tracked: Sequence[Candidate]) -> list[Candidate]:
    """A keyframe's candidates: the full localization's, except where it failed and tracking did not."""
    return [f if f.world_from_cam0 is not None or t.world_from_cam0 is None else t for f, t in zip(full, tracked)]


@dataclass(frozen=True, kw_only=True)
class TrackedFrame:
    """What :meth:`MapTracker.push` gives for one frame: a candidate per map and the k-1 -> k matches."""

    stamp_ns: int
    candidates: tuple[Candidate, ...]
    consecutive: TwoViewMatches | None
    stats: Mapping[str, float] = field(default_factory=dict)


@dataclass
class _Tracks:
    """One map's tracks: per camera, query pixels at the newest frame and their map points."""

    uv: list[np.ndarray]
    points: list[np.ndarray]
    seed_stamp_ns: int
    seed_pose: np.ndarray | None = None  # the seeds' own pose at the keyframe (before they moved)
    seeded: int = 0  # tracks right after the seeds were moved onto the newest frame (the survivors' reference)
    # Per camera, each track's pixel in the keyframe's image (its patch is the reference every frame's
    # position is aligned to), and the keyframe's images; empty / None: not anchored.
    uv_key: list[np.ndarray] = field(default_factory=list)
    key_images: tuple[np.ndarray | None, np.ndarray | None] = (None, None)
    last_pose: np.ndarray | None = None  # the tracks' pose on the newest frame they were solved on
    aligned_pose: np.ndarray | None = None  # last_pose when the tracks were last aligned to the keyframe

    def carried_over(self) -> "_Tracks":
        """An empty copy with this one's keyframe, to be filled camera by camera (`keep`)."""
        return _Tracks(uv=[], points=[], seed_stamp_ns=self.seed_stamp_ns, seed_pose=self.seed_pose,
                       seeded=self.seeded, key_images=self.key_images, last_pose=self.last_pose,
                       aligned_pose=self.aligned_pose)

    def keep(self, source: "_Tracks", c: int, uv: np.ndarray, mask: np.ndarray) -> None:
        """Append camera `c`'s tracks of `source` where `mask` holds, at their new pixels `uv`."""
        self.uv.append(np.asarray(uv, np.float64).reshape(-1, 2)[mask])
        self.points.append(source.points[c][mask])
        if len(source.uv_key) > c:
            self.uv_key.append(source.uv_key[c][mask])

    def keep_none(self) -> None:
        """Append an empty camera."""
        self.uv.append(np.zeros((0, 2)))
        self.points.append(np.zeros((0, 3)))
        self.uv_key.append(np.zeros((0, 2)))

    def __len__(self) -> int:
        return sum(len(u) for u in self.uv)


def seed_rows(uv: np.ndarray, points: np.ndarray, camera: np.ndarray, query_kp: np.ndarray,
              world_from_cam0: np.ndarray, rig: StereoRig, max_error_px: float,
              rank: np.ndarray | None = None) -> np.ndarray:
    """Rows whose point projects within `max_error_px` of its pixel under the pose, one per query keypoint:
    the one of lowest `rank` (N,) (default: all equal), then of least error; rows of negative rank never."""
    err = rig_reprojection_errors_px(world_from_cam0, uv, points, camera, rig)
    rank = np.zeros(len(err), np.int64) if rank is None else np.asarray(rank, np.int64)
    good = np.flatnonzero((err < max_error_px) & (rank >= 0))
    # Lexicographic (rank, error): errors below max_error_px never outweigh one rank.
    keep = remove_duplicate_matches(camera[good], query_kp[good], rank[good] * (2.0 * max_error_px) + err[good])
    return good[keep]


def tracking_prior(candidates: Sequence[Candidate], min_inliers: int) -> dict[str, np.ndarray]:
    """Prior pose per map for a keyframe solve: the map's own tracked pose, else the best-supported one."""
    ok = [c for c in candidates if c.world_from_cam0 is not None and c.num_inliers >= min_inliers]
    if not ok:
        return {}
    best = max(ok, key=lambda c: c.num_inliers)
    return {c.map_id: (c.world_from_cam0 if c.world_from_cam0 is not None and c.num_inliers >= min_inliers
                       else best.world_from_cam0) for c in candidates}


class MapTracker:
    """Tracks every map's keyframe inliers through the query's stereo frames (one tracker per drive)."""

    def __init__(self, map_ids: Sequence[str], rig: StereoRig, config: TrackingConfig | None = None) -> None:
        import cv2

        self.map_ids = tuple(map_ids)
        self.rig = rig
        self.config = config or TrackingConfig()
        self._tracks: dict[str, _Tracks] = {}
        self._frames: deque[tuple[int, np.ndarray, np.ndarray | None]] = deque(maxlen=self.config.buffer_frames)
        self._corners: np.ndarray = np.zeros((0, 2), np.float32)  # corners of the newest frame
        self._lk = dict(winSize=(self.config.window_px, self.config.window_px), maxLevel=self.config.pyramid_levels,
                        criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
        from cyberloc_ros.patch_alignment import AlignmentConfig

        self._alignment = AlignmentConfig(
            max_shift_px=self.config.align_max_shift_px, min_ncc=self.config.align_min_ncc,
            half_size_px=self.config.align_half_size_px, iterations=self.config.align_iterations)

    @property
    def latest_stamp_ns(self) -> int | None:
        """Stamp of the newest frame pushed, or None."""
        return self._frames[-1][0] if self._frames else None

    def buffered_stamps(self) -> list[int]:
        """Stamps of the buffered frames, oldest first."""
        return [s for s, _, _ in self._frames]

    def num_tracks(self, map_id: str) -> int:
        """Tracks (both cameras) held for `map_id`."""
        t = self._tracks.get(map_id)
        return len(t) if t is not None else 0

    def seed_stamp(self, map_id: str) -> int | None:
        """Stamp of the keyframe `map_id`'s tracks were seeded from (None: not tracked)."""
        t = self._tracks.get(map_id)
        return None if t is None else t.seed_stamp_ns

    def seed_pose(self, map_id: str) -> np.ndarray | None:
        """World-from-cam0 pose the seeds of `map_id`'s tracks gave at their keyframe (None: not tracked, or
        too few seeds to solve)."""
        t = self._tracks.get(map_id)
        return None if t is None or t.seed_pose is None else t.seed_pose.copy()

    def track_fraction(self) -> float | None:
        """Of the map with the most tracks, the share of its seeds (as moved onto their first frame) still
        tracked; None when no map is tracked."""
        held = [t for t in self._tracks.values() if t.seeded > 0]
        if not held:
            return None
        best = max(held, key=len)
        return len(best) / best.seeded

    def drop(self, map_ids: Sequence[str]) -> None:
        """Forget these maps' tracks (they fail until the next keyframe re-seeds them)."""
        for mid in map_ids:
            self._tracks.pop(mid, None)

    def reset(self) -> None:
        """Forget every track and image (a time jump, a new drive)."""
        self._tracks.clear()
        self._frames.clear()
        self._corners = np.zeros((0, 2), np.float32)

    # ------------------------------------------------------------------ optical flow

    def _flow(self, prev: np.ndarray, cur: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(moved pixels, kept mask) of `uv` from `prev` to `cur`, forward-backward checked and inside `cur`."""
        import cv2

        if not len(uv):
            return np.zeros((0, 2)), np.zeros(0, bool)
        p0 = np.ascontiguousarray(uv, np.float32).reshape(-1, 1, 2)
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(prev, cur, p0, None, **self._lk)
        back, st2, _ = cv2.calcOpticalFlowPyrLK(cur, prev, p1, None, **self._lk)
        p1, back = p1.reshape(-1, 2), back.reshape(-1, 2)
        h, w = cur.shape
        ok = ((st1.reshape(-1) == 1) & (st2.reshape(-1) == 1)
              & (np.linalg.norm(back - p0.reshape(-1, 2), axis=1) < self.config.max_forward_backward_px)
              & (p1[:, 0] >= 0) & (p1[:, 1] >= 0) & (p1[:, 0] <= w - 1) & (p1[:, 1] <= h - 1))
        return p1.astype(np.float64), ok

    def _advance(self, tracks: Mapping[str, _Tracks], prev: tuple[np.ndarray, np.ndarray | None],
                 cur: tuple[np.ndarray, np.ndarray | None], extra: np.ndarray | None = None
                 ) -> tuple[dict[str, _Tracks], np.ndarray | None, np.ndarray | None]:
        """All maps' tracks moved one frame, in one flow call per camera; `extra` cam0 pixels ride along."""
        out = {mid: t.carried_over() for mid, t in tracks.items()}
        moved_extra = kept_extra = None
        for c in (0, 1):
            if prev[c] is None or cur[c] is None:
                for o in out.values():
                    o.keep_none()
                continue
            parts = [t.uv[c] for t in tracks.values()]
            if c == 0 and extra is not None:
                parts.append(np.asarray(extra, np.float64).reshape(-1, 2))
            uv = np.concatenate(parts) if parts else np.zeros((0, 2))
            moved, ok = self._flow(prev[c], cur[c], uv)
            start = 0
            for mid, t in tracks.items():
                n = len(t.uv[c])
                sel = slice(start, start + n)
                out[mid].keep(t, c, moved[sel], ok[sel])
                start += n
            if c == 0 and extra is not None:
                moved_extra, kept_extra = moved[start:], ok[start:]
        return out, moved_extra, kept_extra

    # ------------------------------------------------------------------ public stages

    def reseed(self, stamp_ns: int, seeds: Mapping[str, tuple[Sequence[np.ndarray], Sequence[np.ndarray]]], *,
               newest_world_from_cam0: Mapping[str, np.ndarray] | None = None, max_chain: int | None = None) -> int:
        """Replace maps' tracks with keyframe `stamp_ns`'s seeds ({map_id: ([uv0, uv1], [points0, points1])}),
        moved onto the newest frame; returns the frames they were carried over.

        Up to `max_chain` frames late (default ``config.chain_frames``; or without a predicted pose) the
        seeds are moved through the buffered images one frame at a time. Later, with a predicted pose of
        the newest frame per map
        (`newest_world_from_cam0`, e.g. the keyframe pose moved by the odometry), each seed's map
        point is projected into the newest frame and that guess refined by one Lucas-Kanade step from
        the keyframe's own image (forward-backward checked): one flow call per camera, however late.
        A keyframe older than every buffered image (or not among them) cannot be re-based: TrackingError.
        """
        stamps = [s for s, _, _ in self._frames]
        if int(stamp_ns) not in stamps:
            raise TrackingError(f"keyframe {stamp_ns} is not among the {len(stamps)} buffered frames; push its "
                                "images before reseeding, or raise buffer_frames")
        i = stamps.index(int(stamp_ns))
        fresh = {}
        for mid, (uvs, pts) in seeds.items():
            if mid not in self.map_ids:
                raise TrackingError(f"seeds for unknown map {mid!r}; maps are {', '.join(self.map_ids)}")
            if len(uvs) != 2 or len(pts) != 2:
                raise TrackingError(f"seeds of map {mid}: expected ([uv0, uv1], [points0, points1])")
            uv = [np.asarray(u, np.float64).reshape(-1, 2) for u in uvs]
            fresh[mid] = _Tracks(uv=uv, points=[np.asarray(p, np.float64).reshape(-1, 3) for p in pts],
                                 seed_stamp_ns=int(stamp_ns), uv_key=[u.copy() for u in uv])
        frames = list(self._frames)
        for t in fresh.values():
            t.seed_pose = t.last_pose = t.aligned_pose = self._seed_pose(t)
            if self.config.align_to_keyframe:
                t.key_images = (frames[i][1], frames[i][2])
        late = len(frames) - 1 - i
        if late > (self.config.chain_frames if max_chain is None else max_chain) and newest_world_from_cam0:
            fresh = self._transfer(fresh, frames[i][1:], frames[-1][1:], newest_world_from_cam0)
        else:
            for k in range(i + 1, len(frames)):
                fresh, _, _ = self._advance(fresh, frames[k - 1][1:], frames[k][1:])
                fresh = self._align_to_keyframe(fresh, frames[k][1:])
        for mid, t in fresh.items():
            t.seeded = len(t)
            self._tracks[mid] = t
        return len(frames) - 1 - i

    def _transfer(self, tracks: Mapping[str, _Tracks], key: tuple[np.ndarray, np.ndarray | None],
                  cur: tuple[np.ndarray, np.ndarray | None], predicted: Mapping[str, np.ndarray]) -> dict[str, _Tracks]:
        """Tracks of a late keyframe moved straight onto the newest frame, from predicted poses (see reseed)."""
        import cv2

        out = {mid: t.carried_over() for mid, t in tracks.items()}
        flags = cv2.OPTFLOW_USE_INITIAL_FLOW
        for c, (cam, ext) in enumerate(((self.rig.cam0, np.eye(4)), (self.rig.cam1, self.rig.cam1_from_cam0))):
            starts, guesses, owners, points = [], [], [], []
            for mid, t in tracks.items():
                pose = predicted.get(mid)
                if pose is None or not len(t.uv[c]) or key[c] is None or cur[c] is None:
                    continue
                in_cam = (ext @ invert_transform(pose) @ np.c_[t.points[c], np.ones(len(t.points[c]))].T).T[:, :3]
                front = in_cam[:, 2] > 0.1
                guess = np.full((len(in_cam), 2), -1.0)
                guess[front] = cam.project(in_cam[front])
                starts.append(t.uv[c])
                guesses.append(guess)
                owners.append(np.full(len(guess), len(points)))
                points.append((mid, t))
            if not starts:
                for o in out.values():
                    o.keep_none()
                continue
            p0 = np.ascontiguousarray(np.concatenate(starts), np.float32).reshape(-1, 1, 2)
            g = np.concatenate(guesses)
            h, w = cur[c].shape
            inside = (g[:, 0] >= 0) & (g[:, 1] >= 0) & (g[:, 0] <= w - 1) & (g[:, 1] <= h - 1)
            p1 = np.ascontiguousarray(np.where(inside[:, None], g, p0.reshape(-1, 2)), np.float32).reshape(-1, 1, 2)
            p1, st1, _ = cv2.calcOpticalFlowPyrLK(key[c], cur[c], p0, p1.copy(), flags=flags, **self._lk)
            back, st2, _ = cv2.calcOpticalFlowPyrLK(cur[c], key[c], p1, p0.copy(), flags=flags, **self._lk)
            p1, back = p1.reshape(-1, 2).astype(np.float64), back.reshape(-1, 2)
            ok = (inside & (st1.reshape(-1) == 1) & (st2.reshape(-1) == 1)
                  & (np.linalg.norm(back - p0.reshape(-1, 2), axis=1) < self.config.max_forward_backward_px)
                  & (p1[:, 0] >= 0) & (p1[:, 1] >= 0) & (p1[:, 0] <= w - 1) & (p1[:, 1] <= h - 1))
            owner = np.concatenate(owners)
            seen = set()
            for k, (mid, t) in enumerate(points):
                sel = owner == k
                out[mid].keep(t, c, p1[sel], ok[sel])
                seen.add(mid)
            for mid, o in out.items():
                if mid not in seen:
                    o.keep_none()
        return out

    def _align_to_keyframe(self, tracks: Mapping[str, _Tracks], cur: tuple[np.ndarray, np.ndarray | None]
                           ) -> dict[str, _Tracks]:
        """Each track's flow position refined by aligning its keyframe patch (affine warp, gain and bias) onto
        this frame: the position then refers to the keyframe pixel's surface point, so the optical flow's
        errors do not add up frame after frame. The initial patch scale is the ratio of the point's depths
        (keyframe pose, and the tracks' last pose for this frame). A track whose patch does not align (its
        surface changed or is hidden) is dropped. Every map and camera in one batch."""
        from cyberloc_ros.patch_alignment import align_patches_many

        if not self.config.align_to_keyframe:
            return dict(tracks)
        images: list[np.ndarray] = []
        index: dict[int, int] = {}

        def slot(img: np.ndarray) -> int:
            if id(img) not in index:
                index[id(img)] = len(images)
                images.append(img)
            return index[id(img)]

        jobs = []  # (map id, camera, key slot, current slot, scale)
        due = []
        for mid, t in tracks.items():
            if t.key_images[0] is None or t.seed_pose is None or len(t.uv_key) != 2:
                continue
            pose_now = t.last_pose if t.last_pose is not None else t.seed_pose
            if t.aligned_pose is not None and np.linalg.norm(pose_now[:3, 3] - t.aligned_pose[:3, 3]) \
                    < self.config.align_every_m:
                continue  # the flow's error since the last alignment is still small
            due.append(mid)
            for c, ext in ((0, np.eye(4)), (1, self.rig.cam1_from_cam0)):
                key, img = t.key_images[c], cur[c]
                if key is None or img is None or not len(t.uv[c]):
                    continue
                homog = np.c_[t.points[c], np.ones(len(t.points[c]))].T
                z_key = (ext @ invert_transform(t.seed_pose) @ homog)[2]
                z_now = (ext @ invert_transform(pose_now) @ homog)[2]
                with np.errstate(divide="ignore", invalid="ignore"):
                    scale = np.where((z_key > 0.1) & (z_now > 0.1), z_key / z_now, 1.0)
                jobs.append((mid, c, slot(key), slot(img), scale))
        if not jobs:
            return dict(tracks)
        sizes = [len(tracks[mid].uv[c]) for mid, c, _, _, _ in jobs]
        uv, ok = align_patches_many(
            images.__getitem__, np.concatenate([np.full(n, k) for n, (_, _, k, _, _) in zip(sizes, jobs)]),
            np.concatenate([np.full(n, f) for n, (_, _, _, f, _) in zip(sizes, jobs)]),
            np.concatenate([tracks[mid].uv_key[c] for mid, c, _, _, _ in jobs]),
            np.concatenate([tracks[mid].uv[c] for mid, c, _, _, _ in jobs]),
            np.concatenate([j[4] for j in jobs]), self._alignment)
        result: dict[str, dict[int, tuple[np.ndarray, np.ndarray]]] = {}
        start = 0
        for n, (mid, c, _, _, _) in zip(sizes, jobs):
            result.setdefault(mid, {})[c] = (uv[start:start + n], ok[start:start + n])
            start += n
        out = dict(tracks)
        for mid, per_camera in result.items():
            t = tracks[mid]
            aligned = t.carried_over()
            for c in (0, 1):
                moved, keep = per_camera.get(c, (t.uv[c], np.ones(len(t.uv[c]), bool)))
                aligned.keep(t, c, moved, keep)
            out[mid] = aligned
        for mid in due:
            out[mid].aligned_pose = out[mid].last_pose
        return out

    def push(self, stamp_ns: int, image0: np.ndarray, image1: np.ndarray | None = None) -> TrackedFrame:
        """Move every track onto this frame and solve each map's pose from its tracks (one Candidate per map)."""
        import time

        t0 = time.perf_counter()
        for name, img in (("image0", image0), ("image1", image1)):
            if img is not None and (img.ndim != 2 or img.dtype != np.uint8):
                raise TrackingError(f"frame {stamp_ns} {name}: {img.shape=} {img.dtype=} but expected (H, W) uint8")
        if self._frames and int(stamp_ns) <= self._frames[-1][0]:
            raise TrackingError(f"frame {stamp_ns} is not after the last tracked frame {self._frames[-1][0]}")
        cur = (np.ascontiguousarray(image0), None if image1 is None else np.ascontiguousarray(image1))
        consecutive = None
        if self._frames:
            prev_stamp, p0, p1 = self._frames[-1]
            self._tracks, moved, kept = self._advance(self._tracks, (p0, p1), cur, extra=self._corners)
            self._tracks = self._align_to_keyframe(self._tracks, cur)
            consecutive = self._consecutive(prev_stamp, int(stamp_ns), self._corners, moved, kept)
        self._frames.append((int(stamp_ns), cur[0], cur[1]))
        self._corners = self._detect_corners(cur[0])
        t_flow = time.perf_counter() - t0
        candidates = tuple(self._solve(mid) for mid in self.map_ids)
        stats = {"time_flow_s": t_flow, "time_tracked_pnp_s": time.perf_counter() - t0 - t_flow,
                 "tracks_total": float(sum(self.num_tracks(m) for m in self.map_ids))}
        return TrackedFrame(stamp_ns=int(stamp_ns), candidates=candidates, consecutive=consecutive, stats=stats)

    def _detect_corners(self, image: np.ndarray) -> np.ndarray:
        import cv2

        if self.config.corners <= 0:
            return np.zeros((0, 2), np.float32)
        mask = np.full(image.shape, 255, np.uint8)
        if self.config.hood_rows:
            mask[-self.config.hood_rows:] = 0
        c = cv2.goodFeaturesToTrack(image, self.config.corners, 0.01, 10, mask=mask)
        return np.zeros((0, 2), np.float32) if c is None else c.reshape(-1, 2)

    def _consecutive(self, stamp_a: int, stamp_b: int, corners: np.ndarray, moved: np.ndarray | None,
                     kept: np.ndarray | None) -> TwoViewMatches:
        """cam0 corner flow a -> b as 2D-2D matches, essential-matrix filtered."""
        if moved is None or kept is None or not kept.any():
            return TwoViewMatches(stamp_a_ns=stamp_a, stamp_b_ns=stamp_b, uv_a=np.zeros((0, 2)), uv_b=np.zeros((0, 2)))
        uv_a, uv_b = np.asarray(corners, np.float64)[kept], moved[kept]
        if self.config.epipolar_px is not None and len(uv_a) >= 8:
            import poselib

            cam = camera_dict(self.rig.cam0)
            _, info = poselib.estimate_relative_pose(uv_a, uv_b, cam, cam,
                                                     {"max_epipolar_error": float(self.config.epipolar_px),
                                                      "seed": 0, "min_iterations": 50, "max_iterations": 1000}, {})
            inl = np.asarray(info.get("inliers", np.zeros(len(uv_a))), bool)
            if inl.shape != (len(uv_a),) or inl.sum() < 5:
                inl = np.zeros(len(uv_a), bool)
            uv_a, uv_b = uv_a[inl], uv_b[inl]
        return TwoViewMatches(stamp_a_ns=stamp_a, stamp_b_ns=stamp_b, uv_a=uv_a, uv_b=uv_b)

    def _seed_pose(self, t: _Tracks) -> np.ndarray | None:
        """Pose of tracks at their own frame, solved as tracked frames are (None if it cannot be)."""
        if len(t) < max(self.config.min_inliers, MIN_CORRESPONDENCES):
            return None
        try:
            if len(t.uv[1]):
                res = solve_generalized_pnp_ransac(t.uv, t.points, self.rig, self.config.pnp)
            else:
                res = solve_pnp_ransac(t.uv[0], t.points[0], self.rig.cam0, self.config.pnp)
        except SolverError:
            return None
        return invert_transform(res.cam_from_world)

    def _solve(self, map_id: str) -> Candidate:
        """This map's pose from its tracks (tracks that are not inliers are dropped)."""
        t = self._tracks.get(map_id)
        stats = {"tracked": 1.0, "tracks": float(len(t) if t is not None else 0)}
        if t is None:
            return Candidate(map_id=map_id, world_from_cam0=None, failure="not tracked yet (no keyframe pose)",
                             stats=stats)
        need = max(self.config.min_inliers, MIN_CORRESPONDENCES)
        if len(t) < need:
            return Candidate(map_id=map_id, world_from_cam0=None, stats=stats,
                             failure=f"tracking lost: {len(t)} tracks left since keyframe {t.seed_stamp_ns}")
        cfg = self.config.pnp
        try:
            if len(t.uv[1]):
                res = solve_generalized_pnp_ransac(t.uv, t.points, self.rig, cfg)
            else:
                res = solve_pnp_ransac(t.uv[0], t.points[0], self.rig.cam0, cfg)
        except SolverError as exc:
            return Candidate(map_id=map_id, world_from_cam0=None, stats=stats, failure=f"tracked PnP failed: {exc}")
        n0 = len(t.uv[0])
        inl = res.inliers
        parts = [inl[:n0], inl[n0:]] if len(t.uv[1]) else [inl, np.zeros(0, bool)]
        t.uv = [u[m] for u, m in zip(t.uv, parts)]
        t.points = [p[m] for p, m in zip(t.points, parts)]
        t.uv_key = [k[m] for k, m in zip(t.uv_key, parts)] if len(t.uv_key) == 2 else t.uv_key
        pose = t.last_pose = invert_transform(res.cam_from_world)
        stats.update(inliers_cam0=float(len(t.uv[0])), inliers_cam1=float(len(t.uv[1])),
                     inlier_error_px_median=float(np.median(res.errors_px[inl])) if inl.any() else float("nan"))
        if res.num_inliers < need:
            return Candidate(map_id=map_id, world_from_cam0=None, stats=stats,
                             failure=f"tracking lost: {res.num_inliers} tracked inliers < {need}")
        return Candidate(map_id=map_id, world_from_cam0=pose,
                         num_inliers=res.num_inliers, uv_inliers=t.uv[0], points_in_world=t.points[0], stats=stats)


def spread_rows(uv: np.ndarray, n: int, width: int, height: int, grid: tuple[int, int] = (4, 8)) -> np.ndarray:
    """Indices (ascending) of at most `n` of the pixels `uv`, spread over the image: the cells of a
    rows x cols `grid` take turns, each giving its pixels in their given order, so every cell that has
    pixels keeps some (a pose from few tracks is conditioned by their spread, not their number)."""
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    if n < 0:
        raise TrackingError(f"spread_rows: n={n}; expected >= 0")
    if len(uv) <= n:
        return np.arange(len(uv))
    rows, cols = grid
    r = np.clip((uv[:, 1] * rows / max(height, 1)).astype(np.int64), 0, rows - 1)
    c = np.clip((uv[:, 0] * cols / max(width, 1)).astype(np.int64), 0, cols - 1)
    cell = r * cols + c
    order = np.argsort(cell, kind="stable")
    sorted_cell = cell[order]
    first = np.searchsorted(sorted_cell, sorted_cell, side="left")
    rank = np.empty(len(uv), np.int64)
    rank[order] = np.arange(len(uv)) - first  # position of each pixel within its cell
    return np.sort(np.lexsort((cell, rank))[:n])


def keyframe_seeds(correspondences: Correspondences, candidates: Sequence[Candidate], rig: StereoRig,
                   max_error_px: float, max_seeds: int | None = None, kinds: Sequence[str] | None = None
                   ) -> dict[str, tuple[list[np.ndarray], list[np.ndarray]]]:
    """Per map with a keyframe pose: its correspondences that fit the pose, as tracker seeds (cam0, cam1);
    at most `max_seeds` per map and camera, spread over the image (:func:`spread_rows`). `kinds`: only
    points of these map kinds, a query keypoint's point of an earlier kind first (default: every kind)."""
    out: dict[str, tuple[list[np.ndarray], list[np.ndarray]]] = {}
    ids = list(correspondences.map_ids)
    unknown = [k for k in (kinds or ()) if k not in KINDS]
    if unknown:
        raise TrackingError(f"seed kinds {unknown} are not map kinds; choose from {', '.join(KINDS)}")
    order = np.full(len(KINDS), -1 if kinds is not None else 0, np.int64)
    for r, k in enumerate(kinds or ()):
        order[KINDS.index(k)] = r
    for c in candidates:
        if c.world_from_cam0 is None or c.map_id not in ids:
            continue
        t = correspondences.select(correspondences.map_index == ids.index(c.map_id))
        rows = seed_rows(t.uv, t.points_in_world, t.camera, t.query_kp, c.world_from_cam0, rig, max_error_px,
                         rank=order[t.kind])
        cam = t.camera[rows]
        uvs, pts = [], []
        for k, camera in ((0, rig.cam0), (1, rig.cam1)):
            rk = rows[cam == k]
            if max_seeds is not None:
                rk = rk[spread_rows(t.uv[rk], max_seeds, camera.width, camera.height)]
            uvs.append(t.uv[rk])
            pts.append(t.points_in_world[rk])
        out[c.map_id] = (uvs, pts)
    return out
