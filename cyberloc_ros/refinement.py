"""Pose refinement (CyberLoc Sec. "Pose Refinement"): EM-weighted pose graph + 2D-3D / 2D-2D terms.

Objective (report Eq. 4), over query poses X_k = map_from_cam0 and weights w_k in [0, 1]::

    sum_k  w_k (d2_k + lambda_1 pi_k)  +  sum_edges  |Log(Z_ab^-1 X_a^-1 X_b)|^2_odom  +  lambda_2 rho_ab

with these exact definitions (all terms are dimensionless squared Mahalanobis norms):

* ``d2_k = |P_k.localCoordinates(X_k) / sigma_prior|^2``: gtsam's ``Log(P_k^-1 X_k)`` ([rot, trans])
  under the prior sigmas; exactly twice the error of the unweighted ``PriorFactorPose3``.
* ``pi_k = (1/N_k) sum_i 2 rho(|u_i - proj(X_k, p_i)| / sigma_2d3d)``: the *mean* squared
  reprojection error in pixel sigmas over the frame's N_k 2D-3D inliers (``rho(e) = e^2/2``;
  with ``robust_pixel_terms`` Huber at ``robust_threshold`` sigmas). The mean makes
  ``lambda_1`` independent of N_k: lambda_1 counts "how many pose priors" one frame's 2D-3D
  set is worth, and an inlier frame's ``pi_k`` stays ~2 whatever its N_k.
* ``rho_ab = (1/M) sum_j 2 rho(s_j / sigma_2d2d)``: the mean squared signed pixel Sampson
  distance of the pair's M 2D-2D matches, likewise (Cauchy kernel when robust: SLAM matches
  hold gross outliers, which a convex kernel lets bias the relative pose).

E-step (closed form): ``w_k = U^2 / (U^2 + d2_k + lambda_1 pi_k)`` (``pi_k`` only for the
variants with 2D-3D terms). M-step: Levenberg-Marquardt with the weights folded into the noise
models (prior sigmas / sqrt(w_k), sigma_2d3d * sqrt(N_k / (lambda_1 w_k)), sigma_2d2d *
sqrt(M / lambda_2)). The weights start from an E-step at the seed initialisation. EM stops when
``max_k |w_k^{t+1} - w_k^t| < em_weight_tol``.

Variants: PGO = priors + odometry; PGO_2D2D adds Sampson terms; PGO_2D3D adds reprojection
terms; PGBA has all four. Frames without a global pose keep only odometry and 2D-2D terms;
frames not connected by odometry to any global pose are unobservable and get no pose.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Sequence

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from cyberloc_ros.camera import PinholeCamera
from cyberloc_ros.geometry import check_transform, invert_transform
from cyberloc_ros.least_squares import levenberg_marquardt
from cyberloc_ros.records import Candidate, FrameCandidates, TwoViewMatches, check_uv_points
from cyberloc_ros.refinement_covariance import GROUPS as COVARIANCE_GROUPS
from cyberloc_ros.refinement_covariance import (
    CovarianceError,
    MapErrorShare,
    calibrated_covariances,
    evidence_covariance,
    point_keys,
)
from cyberloc_ros.refinement_factors import (
    ROBUST_KERNELS,
    make_sampson_factor,
    ReprojectionCallback,
    reprojection_residuals,
    solve_pose_from_points,
)

__all__ = [
    "PRESETS",
    "VARIANTS",
    "FixedLagRefiner",
    "FrameLink",
    "PolishConfig",
    "RefineConfig",
    "RefineError",
    "RefineFrame",
    "RefinedPose",
    "RefinedPoses",
    "SyntheticProblem",
    "build_graph",
    "map_error_terms",
    "pose_covariances",
    "e_step",
    "initial_poses",
    "make_synthetic_problem",
    "polish_candidates",
    "polish_frames",
    "prepare_problem",
    "refine_batch",
    "ros_covariance_from_gtsam",
]

VARIANTS = ("PGO", "PGO_2D2D", "PGO_2D3D", "PGBA")
COVARIANCE_METHODS = ("calibrated", "design")


class RefineError(ValueError):
    """Refinement input that is inconsistent (stamps, shapes, links) or a configuration that is invalid."""


# --------------------------------------------------------------------------------------------
# Configuration and records
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True, kw_only=True)
class RefineConfig:
    """Weights, noise levels and solver settings of the refinement (see the module doc for the terms)."""

    variant: str = "PGBA"
    lambda_1: float = 0.3                 # 2D-3D term, in "pose-prior equivalents" per frame
    lambda_2: float = 10.0                # 2D-2D term, likewise per frame pair
    U: float = 6.0                        # EM regulariser; w_k = U^2 / (U^2 + residual)
    prior_sigma_rot_rad: float = 0.01
    prior_sigma_trans_m: float = 0.07
    odom_sigma_rot_rad: float = 0.003
    odom_sigma_trans_m: float = 0.03
    pixel_sigma_2d3d: float = 3.0         # reprojection noise of map points (includes map point error)
    pixel_sigma_2d2d: float = 1.0         # frame-to-frame match noise (Sampson distance)
    seed_min_inliers: int = 50
    em_max_iterations: int = 20
    em_weight_tol: float = 0.01
    robust_pixel_terms: bool = True
    robust_kernel_2d3d: str = "huber"     # 2D-3D sets are RANSAC inliers: a convex kernel suffices
    robust_kernel_2d2d: str = "cauchy"    # SLAM 2D-2D matches may hold gross outliers: redescending
    robust_threshold: float = 3.0         # pixel sigmas
    min_depth_m: float = 0.1
    min_baseline_m: float = 0.05          # pairs moving less get no Sampson term (epipolar geometry degenerates)
    min_weight: float = 1e-6              # floor on w_k so the noise models stay finite
    lm_max_iterations: int = 30
    cache_jacobians: bool = True          # reuse each factor's Jacobian at the point LM just evaluated (~2x fewer
                                          # callbacks; ~60 kB per frame at 300 + 300 matches)
    lm_relative_tol: float = 1e-5
    warm_start_pgo: bool = True           # batch: run the PGO EM first, then the variant's EM from its poses
    online_em_iterations: int = 1         # EM iterations per FixedLagRefiner.push
    online_lm_iterations: int = 1         # one warm-started LM step per push; each frame gets `window` of them
    covariance: str = "design"            # "design": raw marginals of the M-step graph (conservative: the design
                                          # noise levels are upper bounds); "calibrated": noise levels estimated per
                                          # term group from the residuals (refinement_covariance) plus each frame's
                                          # map-error term (the share of its 2D-3D residual that repeats on the same
                                          # map points frame to frame); not the default, because map errors smooth
                                          # over many metres move the pose without leaving a residual

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise RefineError(f"unknown refinement variant {self.variant!r}; use one of {VARIANTS}")
        positive = {k: getattr(self, k) for k in (
            "U", "prior_sigma_rot_rad", "prior_sigma_trans_m", "odom_sigma_rot_rad", "odom_sigma_trans_m",
            "pixel_sigma_2d3d", "pixel_sigma_2d2d", "robust_threshold", "min_depth_m", "min_weight",
            "em_weight_tol", "lm_relative_tol")}
        bad = [k for k, v in positive.items() if not (math.isfinite(v) and v > 0)]
        if bad or self.lambda_1 < 0 or self.lambda_2 < 0 or self.em_max_iterations < 1 or self.lm_max_iterations < 1:
            raise RefineError(f"invalid RefineConfig ({bad or 'lambda/iterations'}): sigmas, U and tolerances "
                              "must be positive, lambdas >= 0, iteration counts >= 1")
        if self.covariance not in COVARIANCE_METHODS:
            raise RefineError(f"covariance={self.covariance!r}; use one of {COVARIANCE_METHODS}")
        for kernel in (self.robust_kernel_2d3d, self.robust_kernel_2d2d):
            if kernel not in ROBUST_KERNELS:
                raise RefineError(f"unknown robust kernel {kernel!r}; use one of {ROBUST_KERNELS}")

    @property
    def uses_reprojection(self) -> bool:
        """True for the variants with 2D-3D reprojection terms (PGO_2D3D, PGBA)."""
        return self.variant in ("PGO_2D3D", "PGBA") and self.lambda_1 > 0

    @property
    def uses_sampson(self) -> bool:
        """True for the variants with 2D-2D Sampson terms (PGO_2D2D, PGBA)."""
        return self.variant in ("PGO_2D2D", "PGBA") and self.lambda_2 > 0

    @property
    def robust_2d3d(self) -> tuple[str, float] | None:
        """(kernel, threshold in pixel sigmas) of the 2D-3D terms, None for plain least squares."""
        return (self.robust_kernel_2d3d, self.robust_threshold) if self.robust_pixel_terms else None

    @property
    def robust_2d2d(self) -> tuple[str, float] | None:
        """(kernel, threshold in pixel sigmas) of the 2D-2D terms, None for plain least squares."""
        return (self.robust_kernel_2d2d, self.robust_threshold) if self.robust_pixel_terms else None

    @property
    def prior_sigmas(self) -> np.ndarray:
        """Unweighted prior sigmas in gtsam order [rot x3 (rad), trans x3 (m)]."""
        return np.array([self.prior_sigma_rot_rad] * 3 + [self.prior_sigma_trans_m] * 3)

    @property
    def odom_sigmas(self) -> np.ndarray:
        """Odometry (between-factor) sigmas in gtsam order [rot x3 (rad), trans x3 (m)]."""
        return np.array([self.odom_sigma_rot_rad] * 3 + [self.odom_sigma_trans_m] * 3)


PRESETS: dict[str, RefineConfig] = {
    "pgo": RefineConfig(variant="PGO"),
    "pgo_2d2d": RefineConfig(variant="PGO_2D2D"),
    "pgo_2d3d": RefineConfig(variant="PGO_2D3D"),
    "pgba": RefineConfig(variant="PGBA"),
    # Online: the window re-runs every frame, so each push does one warm-started EM step.
    "pgba_online": RefineConfig(variant="PGBA", online_em_iterations=1, online_lm_iterations=1),
}


def _check_uv_points(name: str, uv: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return check_uv_points(uv, pts, name, RefineError)


@dataclass(frozen=True, kw_only=True)
class FrameLink:
    """A relative constraint from an earlier frame a (by stamp) to the frame holding it (b): Z_ab and Q_ab."""

    stamp_a_ns: int
    cam_a_from_cam_b: np.ndarray | None = None      # metric SLAM relative pose cam0_a from cam0_b
    matches: TwoViewMatches | None = None           # uv_a in frame a, uv_b in frame b

    def __post_init__(self) -> None:
        if self.cam_a_from_cam_b is not None:
            object.__setattr__(self, "cam_a_from_cam_b", check_transform(self.cam_a_from_cam_b, "cam_a_from_cam_b"))
        if self.matches is not None and self.matches.stamp_a_ns != self.stamp_a_ns:
            raise RefineError(f"link from {self.stamp_a_ns}: matches start at {self.matches.stamp_a_ns}")


@dataclass(frozen=True, kw_only=True)
class RefineFrame:
    """Refinement input of one query frame k.

    ``world_from_cam0`` is the selected global pose P_k (map from cam0) or None;
    ``uv_inliers`` (N, 2) cam0 pixels and ``points_in_world`` (N, 3) map points are its 2D-3D
    inliers F_k. ``cam_prev_from_cam`` is the SLAM relative pose Z_{k-1,k} (cam0_{k-1} from
    cam0_k) to the previous frame of the sequence, None for the first frame or a tracking gap;
    ``matches_prev`` the 2D-2D matches Q_{k-1,k}. ``skips`` are extra constraints (m, k), m < k-1.
    """

    stamp_ns: int
    camera: PinholeCamera
    world_from_cam0: np.ndarray | None = None
    uv_inliers: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)), repr=False)
    points_in_world: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)), repr=False)
    num_inliers: int | None = None          # seeds use this; defaults to len(uv_inliers)
    cam_prev_from_cam: np.ndarray | None = field(default=None, repr=False)
    matches_prev: TwoViewMatches | None = field(default=None, repr=False)
    skips: tuple[FrameLink, ...] = ()

    def __post_init__(self) -> None:
        if self.world_from_cam0 is not None:
            object.__setattr__(self, "world_from_cam0",
                               check_transform(self.world_from_cam0, f"frame {self.stamp_ns} world_from_cam0"))
        uv, pts = _check_uv_points(f"frame {self.stamp_ns} 2D-3D inliers", self.uv_inliers, self.points_in_world)
        object.__setattr__(self, "uv_inliers", uv)
        object.__setattr__(self, "points_in_world", pts)
        if self.num_inliers is None:
            object.__setattr__(self, "num_inliers", len(uv))
        if self.cam_prev_from_cam is not None:
            object.__setattr__(self, "cam_prev_from_cam",
                               check_transform(self.cam_prev_from_cam, f"frame {self.stamp_ns} cam_prev_from_cam"))
        if self.matches_prev is not None and self.matches_prev.stamp_b_ns != self.stamp_ns:
            raise RefineError(f"frame {self.stamp_ns}: matches_prev end at {self.matches_prev.stamp_b_ns}")
        for link in self.skips:
            if link.matches is not None and link.matches.stamp_b_ns != self.stamp_ns:
                raise RefineError(f"frame {self.stamp_ns}: skip matches end at {link.matches.stamp_b_ns}")
            if link.stamp_a_ns >= self.stamp_ns:
                raise RefineError(f"frame {self.stamp_ns}: skip constraint from a later frame {link.stamp_a_ns}")

    @property
    def has_pose(self) -> bool:
        """True when the frame has a global pose P_k."""
        return self.world_from_cam0 is not None

    @classmethod
    def from_candidate(cls, stamp_ns: int, candidate: Candidate | None, camera: PinholeCamera, *,
                       cam_prev_from_cam: np.ndarray | None = None, matches_prev: TwoViewMatches | None = None,
                       skips: tuple[FrameLink, ...] = ()) -> "RefineFrame":
        """Frame input from the consensus-selected candidate (None or a failed candidate: no global pose)."""
        if candidate is None or not candidate.ok:
            return cls(stamp_ns=stamp_ns, camera=camera, cam_prev_from_cam=cam_prev_from_cam,
                       matches_prev=matches_prev, skips=skips)
        return cls(stamp_ns=stamp_ns, camera=camera, world_from_cam0=candidate.world_from_cam0,
                   uv_inliers=candidate.uv_inliers, points_in_world=candidate.points_in_world,
                   num_inliers=max(candidate.num_inliers, len(candidate.uv_inliers)),
                   cam_prev_from_cam=cam_prev_from_cam, matches_prev=matches_prev, skips=skips)


@dataclass(frozen=True, kw_only=True)
class RefinedPose:
    """One refined frame: map_from_cam0 (None if unobservable), EM weight (nan: no global pose), ROS covariance."""

    stamp_ns: int
    world_from_cam0: np.ndarray | None
    weight: float = float("nan")
    covariance_ros: np.ndarray | None = field(default=None, repr=False)   # 6x6 [x y z roll pitch yaw], map frame
    failure: str | None = None


@dataclass(frozen=True, kw_only=True)
class RefinedPoses:
    """Refined poses of a sequence: (K, 4, 4) map_from_cam0 (nan rows where not observable), weights, covariances.

    ``covariances_ros`` (K, 6, 6) are marginal covariances in ROS order [x, y, z, roll, pitch,
    yaw]: position in the map frame and a small rotation vector about the map axes.
    """

    stamps_ns: np.ndarray
    world_from_cam0: np.ndarray = field(repr=False)
    valid: np.ndarray = field(repr=False)
    weights: np.ndarray = field(repr=False)
    covariances_ros: np.ndarray | None = field(default=None, repr=False)
    variant: str = "PGBA"
    em_iterations: int = 0
    converged: bool = False
    stats: dict[str, float] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(len(self.stamps_ns))

    def pose(self, i: int) -> RefinedPose:
        """Frame i as a RefinedPose record."""
        ok = bool(self.valid[i])
        return RefinedPose(
            stamp_ns=int(self.stamps_ns[i]), world_from_cam0=self.world_from_cam0[i].copy() if ok else None,
            weight=float(self.weights[i]),
            covariance_ros=(self.covariances_ros[i].copy() if ok and self.covariances_ros is not None else None),
            failure=None if ok else "not connected by odometry to any global pose")


def ros_covariance_from_gtsam(world_from_cam: np.ndarray, cov_gtsam: np.ndarray) -> np.ndarray:
    """ROS-order [x y z roll pitch yaw] map-frame covariance of a gtsam Pose3 marginal ([rot, trans], body frame).

    gtsam perturbs X * Exp([omega, v]): the position moves by R v and the orientation by the
    map-frame rotation vector R omega, so cov_ros = J cov J^T with J = [[0, R], [R, 0]].
    """
    rot = np.asarray(world_from_cam, dtype=np.float64)[:3, :3]
    jac = np.zeros((6, 6))
    jac[:3, 3:] = rot
    jac[3:, :3] = rot
    out = jac @ np.asarray(cov_gtsam, dtype=np.float64) @ jac.T
    return 0.5 * (out + out.T)


# --------------------------------------------------------------------------------------------
# Problem preparation, initialisation, E-step, graph
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class _Edge:
    a: int
    b: int
    cam_a_from_cam_b: np.ndarray | None
    between: gtsam.NonlinearFactor | None
    sampson: gtsam.NonlinearFactor | None


@dataclass
class RefineProblem:
    """Validated frames plus the weight-independent factors (odometry, Sampson), built once per run."""

    frames: tuple[RefineFrame, ...]
    config: RefineConfig
    edges: list[_Edge]
    index_of: dict[int, int]
    reprojection: list                     # per frame: 2D-3D CustomFactor callback or None


def _make_edge(frames: Sequence[RefineFrame], a: int, b: int, z: np.ndarray | None,
               matches: TwoViewMatches | None, config: RefineConfig, odom_noise: gtsam.noiseModel.Base,
               cache: bool = False) -> _Edge:
    between = gtsam.BetweenFactorPose3(X(a), X(b), gtsam.Pose3(z), odom_noise) if z is not None else None
    sampson = None
    if config.uses_sampson and matches is not None and len(matches) > 0:
        baseline_ok = z is None or float(np.linalg.norm(z[:3, 3])) >= config.min_baseline_m
        if baseline_ok:
            m = len(matches)
            noise = gtsam.noiseModel.Isotropic.Sigma(m, config.pixel_sigma_2d2d * math.sqrt(m / config.lambda_2))
            sampson = make_sampson_factor(X(a), X(b), matches.uv_a, matches.uv_b, frames[a].camera,
                                          frames[b].camera, noise, sigma_px=config.pixel_sigma_2d2d,
                                          robust=config.robust_2d2d, cache=cache)
    return _Edge(a, b, z, between, sampson)


def _frame_edges(frames: Sequence[RefineFrame], b: int, index_of: dict[int, int], config: RefineConfig,
                 odom_noise: gtsam.noiseModel.Base, first_index: int = 0,
                 cache: bool = False) -> tuple[list[_Edge], int]:
    """Edges ending at frame b (previous-frame link and skips); returns them and the number of dropped skips."""
    fr = frames[b]
    edges = []
    if b > first_index and (fr.cam_prev_from_cam is not None or fr.matches_prev is not None):
        if fr.matches_prev is not None and fr.matches_prev.stamp_a_ns != frames[b - 1].stamp_ns:
            raise RefineError(f"frame {fr.stamp_ns}: matches_prev start at {fr.matches_prev.stamp_a_ns}, "
                              f"but the previous frame is {frames[b - 1].stamp_ns}")
        edges.append(_make_edge(frames, b - 1, b, fr.cam_prev_from_cam, fr.matches_prev, config, odom_noise, cache))
    dropped = 0
    for link in fr.skips:
        a = index_of.get(link.stamp_a_ns)
        if a is None or a < first_index:
            dropped += 1
            continue
        edges.append(_make_edge(frames, a, b, link.cam_a_from_cam_b, link.matches, config, odom_noise, cache))
    return edges, dropped


def _check_sequence(frames: Sequence[RefineFrame]) -> dict[int, int]:
    stamps = [f.stamp_ns for f in frames]
    if any(b <= a for a, b in zip(stamps, stamps[1:])):
        raise RefineError("refinement frames must have strictly increasing stamp_ns")
    return {s: i for i, s in enumerate(stamps)}


def prepare_problem(frames: Sequence[RefineFrame], config: RefineConfig) -> RefineProblem:
    """Validate a sequence and build its weight-independent factors (odometry, Sampson) once."""
    frames = tuple(frames)
    if not frames:
        raise RefineError("refine_batch needs at least one frame")
    index_of = _check_sequence(frames)
    odom_noise = gtsam.noiseModel.Diagonal.Sigmas(config.odom_sigmas)
    edges: list[_Edge] = []
    for b in range(len(frames)):
        new, dropped = _frame_edges(frames, b, index_of, config, odom_noise, cache=config.cache_jacobians)
        if dropped:
            raise RefineError(f"frame {frames[b].stamp_ns}: a skip constraint starts at a stamp not in the sequence")
        edges.extend(new)
    reprojection = [_reprojection_function(f, k, config, cache=config.cache_jacobians) for k, f in enumerate(frames)]
    return RefineProblem(frames=frames, config=config, edges=edges, index_of=index_of, reprojection=reprojection)


def initial_poses(frames: Sequence[RefineFrame], edges: Sequence[_Edge], seed_min_inliers: int,
                  existing: dict[int, np.ndarray] | None = None, indices: Sequence[int] | None = None,
                  ) -> dict[int, np.ndarray]:
    """Initial map_from_cam0 of each frame reachable from a global pose (paper's seed initialisation).

    Existing estimates are kept and propagated first. Then seeds (a global pose with
    >= seed_min_inliers inliers) take P_k; every other frame is chained from the most recent
    seed along the odometry, frames before a segment's first seed backwards from it. A segment
    without seeds is seeded with its frame with the most inliers. Frames no odometry path
    connects to a pose are left out (unobservable).
    """
    idx = list(range(len(frames))) if indices is None else list(indices)
    pool = set(idx)
    est: dict[int, np.ndarray] = dict(existing or {})
    # By target frame, the previous-frame link before skips: "most recent" wins.
    links = sorted((e for e in edges if e.cam_a_from_cam_b is not None and e.a in pool and e.b in pool),
                   key=lambda e: (e.b, -e.a))

    def propagate() -> None:
        changed = True
        while changed:
            changed = False
            for e in links:                       # forward: from the most recent estimate
                if e.a in est and e.b not in est:
                    est[e.b] = est[e.a] @ e.cam_a_from_cam_b
                    changed = True
            for e in reversed(links):             # backward: before a segment's first seed
                if e.b in est and e.a not in est:
                    est[e.a] = est[e.b] @ invert_transform(e.cam_a_from_cam_b)
                    changed = True

    propagate()
    seeds = [k for k in idx if k not in est and frames[k].has_pose and frames[k].num_inliers >= seed_min_inliers]
    for k in seeds:
        est[k] = frames[k].world_from_cam0
    while True:
        propagate()
        rest = [k for k in idx if k not in est and frames[k].has_pose]
        if not rest:
            break
        best = max(rest, key=lambda k: (frames[k].num_inliers, -k))
        est[best] = frames[best].world_from_cam0
    return est


def e_step(frames: Sequence[RefineFrame], poses: dict[int, np.ndarray], config: RefineConfig,
           indices: Sequence[int] | None = None, reprojection: Sequence | dict | None = None,
           ) -> tuple[dict[int, float], dict[int, float], dict[int, float]]:
    """Closed-form E-step: (w_k, d2_k, pi_k) of every estimated frame with a global pose (module doc).

    `reprojection` (per frame index) are the frames' 2D-3D callbacks, whose cached residuals
    at the current pose are reused.
    """
    inv_sig = 1.0 / config.prior_sigmas
    u2 = config.U ** 2
    w, d2s, pis = {}, {}, {}
    for k in (poses.keys() if indices is None else indices):
        fr = frames[k]
        if not fr.has_pose or k not in poses:
            continue
        xi = gtsam.Pose3(fr.world_from_cam0).localCoordinates(gtsam.Pose3(poses[k])) * inv_sig
        d2 = float(xi @ xi)
        pi = 0.0
        if config.uses_reprojection and len(fr.uv_inliers):
            cb = reprojection[k] if reprojection is not None else None
            if cb is not None:
                r = cb.residuals(poses[k])[0]
            else:
                r, _ = reprojection_residuals(poses[k], fr.uv_inliers, fr.points_in_world, fr.camera,
                                              sigma_px=config.pixel_sigma_2d3d, robust=config.robust_2d3d,
                                              min_depth_m=config.min_depth_m)
            pi = float(np.dot(r.ravel(), r.ravel())) / (len(fr.uv_inliers) * config.pixel_sigma_2d3d ** 2)
        w[k] = max(u2 / (u2 + d2 + config.lambda_1 * pi), config.min_weight)
        d2s[k], pis[k] = d2, pi
    return w, d2s, pis


def _reprojection_function(fr: RefineFrame, k: int, config: RefineConfig,
                           cache: bool = False) -> ReprojectionCallback | None:
    if not (config.uses_reprojection and fr.has_pose and len(fr.uv_inliers)):
        return None
    return ReprojectionCallback(X(k), fr.uv_inliers, fr.points_in_world, fr.camera,
                                       sigma_px=config.pixel_sigma_2d3d, robust=config.robust_2d3d,
                                       min_depth_m=config.min_depth_m, cache=cache)


def _frame_factors(fr: RefineFrame, k: int, weight: float | None, config: RefineConfig,
                   reprojection: ReprojectionCallback | None) -> list:
    """The weighted global factors of frame k: prior from P_k and its 2D-3D term (callback `reprojection` or None)."""
    if not fr.has_pose or weight is None:
        return []
    w = max(weight, config.min_weight)
    out = [gtsam.PriorFactorPose3(X(k), gtsam.Pose3(fr.world_from_cam0),
                                  gtsam.noiseModel.Diagonal.Sigmas(config.prior_sigmas / math.sqrt(w)))]
    if reprojection is not None:
        n = len(fr.uv_inliers)
        sigma = config.pixel_sigma_2d3d * math.sqrt(n / (config.lambda_1 * w))
        out.append(gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(2 * n, sigma), [X(k)], reprojection))
    return out


def _grouped_graph(problem: RefineProblem, weights: dict[int, float], poses: dict[int, np.ndarray],
                   ) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values, dict[str, list]]:
    """The M-step graph, its initial values and its factors by covariance group (refinement_covariance)."""
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    groups: dict[str, list] = {g: [] for g in COVARIANCE_GROUPS}
    cfg = problem.config
    for k, pose in poses.items():
        values.insert(X(k), gtsam.Pose3(pose))
        _add_frame_factors(graph, groups, _frame_factors(problem.frames[k], k, weights.get(k), cfg,
                                                         problem.reprojection[k]))
    for e in problem.edges:
        if e.a in poses and e.b in poses:
            _add_edge_factors(graph, groups, e)
    return graph, values, groups


def _add_frame_factors(graph: gtsam.NonlinearFactorGraph, groups: dict[str, list], factors: list) -> None:
    for i, f in enumerate(factors):        # _frame_factors: [prior, 2D-3D term?]
        graph.add(f)
        groups["global_pose" if i == 0 else "reprojection_2d3d"].append(f)


def _add_edge_factors(graph: gtsam.NonlinearFactorGraph, groups: dict[str, list], e: _Edge) -> None:
    if e.between is not None:
        graph.add(e.between)
        groups["odometry"].append(e.between)
    if e.sampson is not None:
        graph.add(e.sampson)
        groups["sampson_2d2d"].append(e.sampson)


def build_graph(problem: RefineProblem, weights: dict[int, float], poses: dict[int, np.ndarray],
                ) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """The M-step graph of Eq. (4) at fixed weights, over the frames that have an estimate (initial values)."""
    graph, values, _ = _grouped_graph(problem, weights, poses)
    return graph, values


def pose_covariances(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, groups: dict[str, list],
                     frames: Sequence[int], wanted: Sequence[int], method: str,
                     map_terms: dict[int, np.ndarray] | None = None,
                     ) -> tuple[dict[int, np.ndarray], dict[str, float]]:
    """gtsam-order marginal covariances of `wanted` frames: raw design marginals or calibrated (module doc).

    `map_terms` (calibrated only) are per-frame map-error covariances (:func:`map_error_terms`) added
    to the calibrated marginals.
    """
    if method == "design":
        marg = _marginals(graph, values)
        return {k: marg.marginalCovariance(X(k)) for k in wanted}, {}
    try:
        cov, comps = calibrated_covariances(groups, values, {k: X(k) for k in frames}, wanted)
    except CovarianceError as err:
        raise RefineError(f"marginal covariances failed: {err}") from err
    for k, extra in (map_terms or {}).items():
        if k in cov:
            cov[k] = cov[k] + extra
    return cov, comps.as_stats()


def _frame_evidence(fr: RefineFrame | None, pose: np.ndarray | None, config: RefineConfig,
                    ) -> tuple[np.ndarray | None, dict[bytes, np.ndarray] | None]:
    """A frame's own 2D-3D evidence covariance at `pose` and its residuals by map point (None, None if none)."""
    if fr is None or pose is None or not fr.has_pose:
        return None, None
    ev = evidence_covariance(pose, fr.uv_inliers, fr.points_in_world, fr.camera, min_depth_m=config.min_depth_m)
    if ev is None:
        return None, None
    return ev[0], dict(zip(point_keys(fr.points_in_world), ev[1]))


def map_error_terms(frames: Sequence[RefineFrame], poses: dict[int, np.ndarray], config: RefineConfig,
                    ) -> tuple[dict[int, np.ndarray], float]:
    """Per-frame map-error covariances (gtsam order) of a sequence and the map share rho they use.

    The map share of the 2D-3D residual (refinement_covariance.MapErrorShare, over consecutive
    frames of `frames` with poses) times each frame's own evidence covariance: the part of its
    uncertainty that averaging over neighbouring frames does not remove, because they see the
    same map points with the same errors.
    """
    share = MapErrorShare()
    evidence: dict[int, np.ndarray] = {}
    prev: dict[bytes, np.ndarray] | None = None
    prev_k = None
    for k in sorted(poses):
        cov, resid = _frame_evidence(frames[k], poses[k], config)
        share.add(prev if prev_k == k - 1 else None, resid)
        prev, prev_k = resid, k
        if cov is not None:
            evidence[k] = cov
    rho = share.value
    return {k: rho * c for k, c in evidence.items()}, rho


def _lm(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, max_iterations: int,
        relative_tol: float) -> tuple[gtsam.Values, int]:
    """Levenberg-Marquardt (gtsam's lambda * I damping) driven from Python; returns (values, iterations).

    Not ``gtsam.LevenbergMarquardtOptimizer``: inside it every Python CustomFactor callback
    receives the optimizer's internal Values, which pybind11 copies (no Python owner), so an
    iteration costs O(frames^2) instead of O(frames). Linearising and
    evaluating Python-owned Values here avoids the copy.
    """
    ordering = gtsam.Ordering.ColamdNonlinearFactorGraph(graph)
    keys = list(values.keys())
    eye = np.eye(6)
    zero = np.zeros(6)

    def try_step(current: gtsam.Values, linear: gtsam.GaussianFactorGraph,
                 lam: float) -> tuple[gtsam.Values, float, None]:
        damped = gtsam.GaussianFactorGraph()
        damped.push_back(linear)
        noise = gtsam.noiseModel.Isotropic.Sigma(6, 1.0 / math.sqrt(lam))
        for key in keys:
            damped.push_back(gtsam.JacobianFactor(key, eye, zero, noise))
        try:
            delta = damped.optimize(ordering)
        except RuntimeError as err:
            raise RefineError(f"refinement linear solve failed ({err}); a frame is probably constrained by "
                              "2D-2D matches only: give it odometry or a global pose") from err
        candidate = current.retract(delta)
        return candidate, graph.error(candidate), None

    def converged(decrease: float, error: float, _: None) -> bool:
        return decrease <= relative_tol * error or decrease <= 1e-9 or error <= 1e-9

    result = levenberg_marquardt(values, graph.error(values), linearize=graph.linearize, try_step=try_step,
                                 converged=converged, max_iterations=max_iterations, initial_lambda=1e-5,
                                 max_lambda=1e10, accept_equal=True)
    return result.estimate, result.iterations


def _marginals(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> gtsam.Marginals:
    try:
        return gtsam.Marginals(graph, values)
    except RuntimeError as err:
        raise RefineError(f"marginal covariances failed: {err}") from err


def _poses_from_values(values: gtsam.Values, keys: Sequence[int]) -> dict[int, np.ndarray]:
    return {k: values.atPose3(X(k)).matrix() for k in keys}


# --------------------------------------------------------------------------------------------
# Batch refinement
# --------------------------------------------------------------------------------------------

def _run_em(problem: RefineProblem, poses: dict[int, np.ndarray], weights: dict[int, float],
            ) -> tuple[dict[int, np.ndarray], dict[int, float], int, bool, int]:
    """Alternate LM M-steps and closed-form E-steps; returns (poses, weights, EM its, converged, LM its)."""
    cfg = problem.config
    lm_iters = 0
    for it in range(1, cfg.em_max_iterations + 1):
        graph, values = build_graph(problem, weights, poses)
        result, n = _lm(graph, values, cfg.lm_max_iterations, cfg.lm_relative_tol)
        lm_iters += n
        poses = _poses_from_values(result, poses.keys())
        new_w, _, _ = e_step(problem.frames, poses, cfg, reprojection=problem.reprojection)
        delta = max((abs(new_w[k] - weights[k]) for k in new_w), default=0.0)
        weights = new_w
        if delta < cfg.em_weight_tol:
            return poses, weights, it, True, lm_iters
    return poses, weights, cfg.em_max_iterations, False, lm_iters


def refine_batch(frames: Sequence[RefineFrame], config: RefineConfig, *,
                 compute_covariance: bool = True) -> RefinedPoses:
    """EM refinement of a whole sequence: seeds initialisation, alternate E-step and LM M-step until weights settle.

    With ``config.warm_start_pgo`` the variants with pixel terms first run the (cheap, native)
    PGO EM from the seeds and start their own EM from its poses: outlier seeds, which the
    seed initialisation places exactly on their wrong P_k (d2 = 0, weight ~1), are then
    already down-weighted before the first expensive M-step.
    """
    t0 = time.perf_counter()
    problem = prepare_problem(frames, config)
    frames = problem.frames
    poses = initial_poses(frames, problem.edges, config.seed_min_inliers)
    stats: dict[str, float] = {}
    if config.warm_start_pgo and config.variant != "PGO" and poses:
        pgo = prepare_problem(frames, replace(config, variant="PGO"))
        w0, _, _ = e_step(frames, poses, pgo.config)
        poses, _, pgo_it, _, pgo_lm = _run_em(pgo, poses, w0)
        stats.update(warm_start_em_iterations=float(pgo_it), warm_start_lm_iterations=float(pgo_lm))
    weights, _, _ = e_step(frames, poses, config, reprojection=problem.reprojection)
    t_prep = time.perf_counter() - t0
    poses, weights, it, converged, lm_iters = _run_em(problem, poses, weights)
    t_em = time.perf_counter() - t0 - t_prep
    n = len(frames)
    out = np.full((n, 4, 4), np.nan)
    valid = np.zeros(n, dtype=bool)
    for k, p in poses.items():
        out[k] = p
        valid[k] = True
    w_arr = np.full(n, np.nan)
    for k, v in weights.items():
        w_arr[k] = v
    cov = None
    t_cov = 0.0
    if compute_covariance:
        t1 = time.perf_counter()
        cov = np.full((n, 6, 6), np.nan)
        if poses:
            graph, values, groups = _grouped_graph(problem, weights, poses)
            terms = None
            if config.covariance == "calibrated":
                terms, rho = map_error_terms(frames, poses, config)
                stats["map_error_share"] = rho
            covs, cstats = pose_covariances(graph, values, groups, sorted(poses), sorted(poses), config.covariance,
                                            terms)
            stats.update(cstats)
            for k, p in poses.items():
                cov[k] = ros_covariance_from_gtsam(p, covs[k])
        t_cov = time.perf_counter() - t1
    stats.update(lm_iterations=float(lm_iters), prepare_s=t_prep, em_s=t_em, covariance_s=t_cov,
                 total_s=time.perf_counter() - t0, frames_estimated=float(valid.sum()))
    return RefinedPoses(stamps_ns=np.array([f.stamp_ns for f in frames], dtype=np.int64), world_from_cam0=out,
                        valid=valid, weights=w_arr, covariances_ros=cov, variant=config.variant,
                        em_iterations=it, converged=converged, stats=stats)


# --------------------------------------------------------------------------------------------
# Online fixed-lag refinement
# --------------------------------------------------------------------------------------------

class FixedLagRefiner:
    """Online refinement over the newest `window` frames; frames leaving the window are marginalised.

    Each ``push`` adds the frame (initialised along the odometry from the current estimate of
    its predecessor, or from its global pose when it starts a new odometry segment), runs
    ``config.online_em_iterations`` warm-started EM iterations (E-step, LM M-step, E-step) over
    the window and returns the newest frame's pose at once. When the window overflows, the
    oldest frame is marginalised properly: all its factors (prior and 2D-3D at its last weight,
    odometry / Sampson links, earlier marginals) are linearised at the current estimates and
    the frame is eliminated; the resulting Gaussian on its neighbours becomes a
    ``LinearContainerFactor`` (linearisation point frozen at that time). Its estimate and
    weight are then final and its matches are released. Skip constraints to already
    marginalised frames are dropped (counted in ``stats["dropped_skips"]``). With the default
    one LM step per push every frame still gets `window` warm-started steps before it leaves.
    """

    def __init__(self, config: RefineConfig, window: int = 30, *, compute_covariance: bool = True) -> None:
        if window < 2:
            raise RefineError(f"FixedLagRefiner window={window}; need at least 2 frames")
        self.config = config
        self.window = int(window)
        self.compute_covariance = compute_covariance
        self._frames: list[RefineFrame | None] = []       # None once marginalised (frees its matches)
        self._stamps: list[int] = []
        self._index_of: dict[int, int] = {}                 # stamp -> index, for frames in the window
        self._edges: dict[int, list[_Edge]] = {}          # edges ending at frame b (within the window)
        self._reproj: dict[int, object] = {}               # 2D-3D callbacks (with Jacobian caches) in the window
        self._poses: dict[int, np.ndarray] = {}
        self._final: dict[int, np.ndarray] = {}
        self._weights: dict[int, float] = {}
        self._marginals: list[tuple[frozenset[int], gtsam.NonlinearFactor]] = []
        self._start = 0
        self._odom_noise = gtsam.noiseModel.Diagonal.Sigmas(config.odom_sigmas)
        self.stats = {"pushes": 0.0, "dropped_skips": 0.0, "lm_iterations": 0.0, "marginalised": 0.0}
        self.last_variance_factors: dict[str, float] = {}   # of the newest covariance (calibrated method)
        self.last_earlier: list[RefinedPose] = []            # the `earlier` frames of the last push
        self._map_share = MapErrorShare()                    # running over the whole stream (calibrated method)

    def _window_graph(self, active: Sequence[int]) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
        graph, values, _ = self._grouped_window_graph(active)
        return graph, values

    def _grouped_window_graph(self, active: Sequence[int],
                              ) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values, dict[str, list]]:
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        groups: dict[str, list] = {g: [] for g in (*COVARIANCE_GROUPS, "marginalised")}
        act = set(active)
        for k in active:
            values.insert(X(k), gtsam.Pose3(self._poses[k]))
            _add_frame_factors(graph, groups, _frame_factors(self._frames[k], k, self._weights.get(k), self.config,
                                                             self._reproj.get(k)))
            for e in self._edges.get(k, ()):
                if e.a in act:
                    _add_edge_factors(graph, groups, e)
        for keys, f in self._marginals:
            if keys <= act:
                graph.add(f)
                groups["marginalised"].append(f)
        return graph, values, groups

    def _marginalise(self, o: int) -> None:
        """Eliminate frame o from the window into a linear factor on its estimated neighbours."""
        self._start = o + 1
        self.stats["marginalised"] += 1
        self._final[o] = self._poses.get(o, np.full((4, 4), np.nan))
        frame = self._frames[o]
        self._frames[o] = None
        self._index_of.pop(self._stamps[o], None)
        if o not in self._poses:
            self._edges.pop(o, None)
            self._reproj.pop(o, None)
            return
        graph = gtsam.NonlinearFactorGraph()
        keys = {o}
        for f in _frame_factors(frame, o, self._weights.get(o), self.config, self._reproj.get(o)):
            graph.add(f)
        incident = [e for e in self._edges.get(o, ()) if e.a in self._poses]
        for b in range(o + 1, len(self._frames)):
            incident += [e for e in self._edges.get(b, ()) if e.a == o and b in self._poses]
        for e in incident:
            for f in (e.between, e.sampson):
                if f is not None:
                    graph.add(f)
            keys.update((e.a, e.b))
        kept = []
        for mk, f in self._marginals:
            if o in mk:
                graph.add(f)
                keys.update(mk)
            else:
                kept.append((mk, f))
        self._marginals = kept
        self._edges.pop(o, None)
        self._reproj.pop(o, None)
        for b in range(o + 1, len(self._frames)):
            if b in self._edges:
                self._edges[b] = [e for e in self._edges[b] if e.a != o]
        self._poses.pop(o)
        neighbours = sorted(keys - {o})
        if not neighbours or graph.size() == 0:
            return
        values = gtsam.Values()
        values.insert(X(o), gtsam.Pose3(self._final[o]))
        for k in neighbours:
            values.insert(X(k), gtsam.Pose3(self._poses[k]))
        try:
            _, remaining = graph.linearize(values).eliminatePartialSequential(gtsam.Ordering([X(o)]))
        except RuntimeError as err:
            raise RefineError(f"marginalising frame {self._stamps[o]} failed: {err}") from err
        lin_point = gtsam.Values()
        for k in neighbours:
            lin_point.insert(X(k), gtsam.Pose3(self._poses[k]))
        for i in range(remaining.size()):
            f = remaining.at(i)
            if f is None or len(f.keys()) == 0:
                continue
            fkeys = frozenset(gtsam.Symbol(key).index() for key in f.keys())
            self._marginals.append((fkeys, gtsam.LinearContainerFactor(f, lin_point)))

    def push(self, frame: RefineFrame, earlier: Sequence[int] = ()) -> RefinedPose:
        """Add the next frame, update the window and return the newest frame's refined pose.

        `earlier` are stamps of frames in the window whose poses (with covariances) are wanted too:
        they are in :attr:`last_earlier` afterwards (those with an estimate).
        """
        self.last_earlier = []
        cfg = self.config
        if self._stamps and frame.stamp_ns <= self._stamps[-1]:
            raise RefineError(f"push: stamp {frame.stamp_ns} not after the previous {self._stamps[-1]}")
        b = len(self._frames)
        self._frames.append(frame)
        self._stamps.append(frame.stamp_ns)
        self._index_of[frame.stamp_ns] = b
        edges, dropped = _frame_edges(self._frames, b, self._index_of, cfg, self._odom_noise, self._start,
                                      cache=True)
        self._edges[b] = edges
        self._reproj[b] = _reprojection_function(frame, b, cfg, cache=True)
        self.stats["dropped_skips"] += dropped
        self.stats["pushes"] += 1
        while b - self._start + 1 > self.window:
            self._marginalise(self._start)
        idx = list(range(self._start, b + 1))
        all_edges = [e for k in idx for e in self._edges.get(k, ())]
        existing = {k: self._poses[k] for k in idx if k in self._poses}
        self._poses = initial_poses(self._frames, all_edges, cfg.seed_min_inliers, existing, idx)
        active = [k for k in idx if k in self._poses]
        graph = None
        if active:
            for _ in range(cfg.online_em_iterations):
                w, _, _ = e_step(self._frames, self._poses, cfg, active, self._reproj)
                self._weights.update(w)
                graph, values = self._window_graph(active)
                result, n = _lm(graph, values, cfg.online_lm_iterations, cfg.lm_relative_tol)
                self.stats["lm_iterations"] += n
                self._poses.update(_poses_from_values(result, active))
            w, _, _ = e_step(self._frames, self._poses, cfg, active, self._reproj)
            self._weights.update(w)
        if b not in self._poses:
            return RefinedPose(stamp_ns=frame.stamp_ns, world_from_cam0=None,
                               failure="not connected by odometry to any global pose yet")
        extra = [k for k in (self._index_of.get(int(s_)) for s_ in earlier) if k is not None and k in self._poses
                 and k != b]
        cov = None
        covs: dict[int, np.ndarray] = {}
        if self.compute_covariance:
            graph, values, groups = self._grouped_window_graph(active)
            terms = None
            if self.config.covariance == "calibrated":
                terms = self._map_error_term(b)
            covs, cstats = pose_covariances(graph, values, groups, active, [b, *extra], self.config.covariance,
                                            terms)
            if terms is not None:
                cstats["map_error_share"] = self._map_share.value
            self.last_variance_factors = cstats
            cov = ros_covariance_from_gtsam(self._poses[b], covs[b])
        self.last_earlier = [RefinedPose(stamp_ns=self._stamps[k], world_from_cam0=self._poses[k].copy(),
                                         weight=self._weights.get(k, float("nan")),
                                         covariance_ros=(ros_covariance_from_gtsam(self._poses[k], covs[k])
                                                         if k in covs else None)) for k in extra]
        return RefinedPose(stamp_ns=frame.stamp_ns, world_from_cam0=self._poses[b].copy(),
                           weight=self._weights.get(b, float("nan")), covariance_ros=cov)

    def scale_odometry(self, factor: float) -> int:
        """Multiply the translations of the odometry links in the window by `factor` (a new estimate of
        the odometry's scale error); links already marginalised keep theirs. Returns the links changed.

        The online refiner chains each frame by the odometry as it comes, with the scale estimated
        then; early in a drive that estimate is still 1 and then moves, and without this the frames
        since the last global pose stay chained with the old scale (a VIO 0.4 % off: 4 cm after 10 m).
        """
        if not (math.isfinite(factor) and factor > 0):
            raise RefineError(f"scale_odometry factor {factor}; expected a positive number")
        changed = 0
        for b in range(self._start, len(self._frames)):
            edges = self._edges.get(b)
            if not edges:
                continue
            new = []
            for e in edges:
                if e.cam_a_from_cam_b is None or e.between is None:
                    new.append(e)
                    continue
                z = np.array(e.cam_a_from_cam_b, np.float64)
                z[:3, 3] *= factor
                new.append(replace(e, cam_a_from_cam_b=z,
                                   between=gtsam.BetweenFactorPose3(X(e.a), X(e.b), gtsam.Pose3(z), self._odom_noise)))
                changed += 1
            self._edges[b] = new
        return changed

    def estimate(self, stamp_ns: int) -> np.ndarray | None:
        """Current estimate of a frame still in the window (None: not in it, or not observable yet)."""
        k = self._index_of.get(int(stamp_ns))
        return None if k is None or k not in self._poses else self._poses[k].copy()

    def update_global(self, stamp_ns: int, world_from_cam0: np.ndarray, uv_inliers: np.ndarray,
                      points_in_world: np.ndarray, num_inliers: int | None = None) -> bool:
        """Replace the global pose (and its 2D-3D inliers) of a frame still in the window: a late measurement.

        The real-time graph's keyframe results come several frames after their own frame; this puts
        one where it belongs, and the next :meth:`push` optimises the window with it. A frame no
        longer in the window (marginalised, or never pushed) is left alone: returns False.
        """
        k = self._index_of.get(int(stamp_ns))
        if k is None or k < self._start or self._frames[k] is None:
            return False
        new = replace(self._frames[k], world_from_cam0=world_from_cam0, uv_inliers=uv_inliers,
                      points_in_world=points_in_world, num_inliers=num_inliers)
        self._frames[k] = new
        self._reproj[k] = _reprojection_function(new, k, self.config, cache=True)
        self._weights.pop(k, None)
        self.stats["late_globals"] = self.stats.get("late_globals", 0.0) + 1
        return True

    def _map_error_term(self, b: int) -> dict[int, np.ndarray]:
        """The newest frame's map-error covariance; the (b-1, b) residuals update the running map share."""
        cov, resid = _frame_evidence(self._frames[b], self._poses.get(b), self.config)
        if b - 1 >= self._start:
            _, prev = _frame_evidence(self._frames[b - 1], self._poses.get(b - 1), self.config)
            self._map_share.add(prev, resid)
        return {} if cov is None else {b: self._map_share.value * cov}

    def poses(self) -> RefinedPoses:
        """Current best estimates of every frame seen (final for marginalised frames); no covariances."""
        n = len(self._frames)
        out = np.full((n, 4, 4), np.nan)
        for k, p in self._final.items():
            out[k] = p
        for k, p in self._poses.items():
            out[k] = p
        valid = np.isfinite(out[:, 0, 0])
        w = np.full(n, np.nan)
        for k, v in self._weights.items():
            w[k] = v
        return RefinedPoses(stamps_ns=np.array(self._stamps, dtype=np.int64),
                            world_from_cam0=out, valid=valid, weights=w, covariances_ros=None,
                            variant=self.config.variant, em_iterations=int(self.stats["pushes"]),
                            converged=False, stats=dict(self.stats))


# --------------------------------------------------------------------------------------------
# Pose polishing
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True, kw_only=True)
class PolishConfig:
    """Guided pose polishing: keep 2D-3D matches within `threshold_px` of the refined pose, re-solve per map."""

    threshold_px: float = 4.0
    min_inliers: int = 12
    pixel_sigma: float = 1.0
    robust: tuple[str, float] | None = None   # (kernel, pixel sigmas); None = least squares on the kept matches
    max_iterations: int = 20
    min_depth_m: float = 0.1

    def __post_init__(self) -> None:
        if not (self.threshold_px > 0 and self.min_inliers >= 4 and self.pixel_sigma > 0 and self.max_iterations > 0):
            raise RefineError(f"invalid PolishConfig {self}: need threshold_px > 0, min_inliers >= 4")


def polish_candidates(world_from_cam0_refined: np.ndarray, candidates: Sequence[Candidate],
                      camera: PinholeCamera, config: PolishConfig = PolishConfig()) -> tuple[Candidate, ...]:
    """Prune each map's 2D-3D matches by reprojection error under the refined pose and re-solve that map's pose."""
    anchor = check_transform(world_from_cam0_refined, "world_from_cam0_refined")
    out = []
    for cand in candidates:
        m = len(cand.uv_inliers)
        if m == 0:
            out.append(cand)
            continue
        r, _ = reprojection_residuals(anchor, cand.uv_inliers, cand.points_in_world, camera,
                                      min_depth_m=config.min_depth_m)
        depth = (cand.points_in_world - anchor[:3, 3]) @ anchor[:3, 2]
        keep = (np.hypot(r[:, 0], r[:, 1]) < config.threshold_px) & (depth > config.min_depth_m)
        n = int(keep.sum())
        stats = dict(cand.stats)
        stats.update(polish_kept=float(n), polish_total=float(m))
        if n < config.min_inliers:
            out.append(Candidate(map_id=cand.map_id, world_from_cam0=None, stats=stats,
                                 failure=f"polish: {n} of {m} matches within {config.threshold_px} px of the "
                                         f"refined pose (< {config.min_inliers})"))
            continue
        uv, pts = cand.uv_inliers[keep], cand.points_in_world[keep]
        pose, cost = solve_pose_from_points(anchor, uv, pts, camera, sigma_px=config.pixel_sigma,
                                            robust=config.robust, min_depth_m=config.min_depth_m,
                                            max_iterations=config.max_iterations)
        stats["polish_rmse_px"] = float(config.pixel_sigma * math.sqrt(2.0 * cost / (2 * n)))
        out.append(Candidate(map_id=cand.map_id, world_from_cam0=pose, num_inliers=n, uv_inliers=uv,
                             points_in_world=pts, stats=stats))
    return tuple(out)


def polish_frames(refined: RefinedPoses, frames: Sequence[FrameCandidates], camera: PinholeCamera,
                  config: PolishConfig = PolishConfig()) -> list[FrameCandidates]:
    """Polish every frame's candidates with its refined pose (frames without a refined pose pass unchanged)."""
    index = {int(s): i for i, s in enumerate(refined.stamps_ns)}
    out = []
    for fc in frames:
        i = index.get(fc.stamp_ns)
        if i is None or not refined.valid[i]:
            out.append(fc)
            continue
        out.append(FrameCandidates(stamp_ns=fc.stamp_ns,
                                   candidates=polish_candidates(refined.world_from_cam0[i], fc.candidates,
                                                                camera, config)))
    return out


# --------------------------------------------------------------------------------------------
# Synthetic problems (tests and benchmarks)
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True, kw_only=True)
class SyntheticProblem:
    """A synthetic refinement problem with ground truth: frames, true map_from_cam0 (K, 4, 4) and masks."""

    frames: tuple[RefineFrame, ...]
    world_from_cam0_true: np.ndarray = field(repr=False)
    outlier: np.ndarray = field(repr=False)          # (K,) bool: P_k injected metres off
    has_pose: np.ndarray = field(repr=False)         # (K,) bool
    camera: PinholeCamera

    def raw_poses(self) -> np.ndarray:
        """(K, 4, 4) global poses P_k as given (nan where none)."""
        out = np.full((len(self.frames), 4, 4), np.nan)
        for k, f in enumerate(self.frames):
            if f.has_pose:
                out[k] = f.world_from_cam0
        return out


def _rot_xyz(rx: float, ry: float, rz: float) -> np.ndarray:
    return gtsam.Rot3.RzRyRx(rx, ry, rz).matrix()


def _exp(xi: np.ndarray) -> np.ndarray:
    return gtsam.Pose3.Expmap(np.asarray(xi, dtype=np.float64)).matrix()


def make_synthetic_problem(num_frames: int, rng: np.random.Generator, *,
                           camera: PinholeCamera | None = None,
                           num_2d3d: tuple[int, int] = (30, 150),
                           num_2d2d: tuple[int, int] = (60, 150),
                           spacing_m: float = 1.0,
                           pixel_sigma: float = 1.0,
                           map_offset_sigma_m: float = 0.05,
                           map_rot_sigma_rad: float = 0.002,
                           point_sigma_m: float = 0.01,
                           point_sigma_per_m: float = 0.006,
                           outlier_fraction: float = 0.08,
                           outlier_offset_m: tuple[float, float] = (2.0, 10.0),
                           no_pose_fraction: float = 0.08,
                           no_pose_block: tuple[int, int] | None = None,
                           gaps: Sequence[int] = (),
                           odom_rot_sigma_rad: float = 0.002,
                           odom_trans_sigma_m: float = 0.02,
                           odom_scale_bias: float = 0.01,
                           match_outlier_fraction: float = 0.05,
                           skip_every: int = 0,
                           skip_length: int = 5,
                           depth_range_m: tuple[float, float] = (3.0, 40.0)) -> SyntheticProblem:
    """A smooth vehicle trajectory with noisy global poses (some metres off), odometry and 2D-3D / 2D-2D matches.

    Inlier frames: 2D-3D inliers observe true points with `pixel_sigma` noise while the map
    stores them with a per-frame rigid misalignment (about the camera) plus per-point noise
    growing with depth (``point_sigma_m + point_sigma_per_m * depth``, like triangulation); P_k
    is their PnP optimum, so P_k and F_k agree, as after RANSAC. Outlier frames: P_k is metres
    off and F_k is consistent with that wrong pose. Odometry carries a scale bias and noise;
    consecutive frames share 2D-2D matches with a fraction of gross outliers. ``gaps`` lists
    frames whose link to the previous one is missing; ``no_pose_block`` = (start, length)
    forces a stretch without global poses.
    """
    cam = camera or PinholeCamera(width=800, height=400, fx=500.0, fy=500.0, cx=400.0, cy=200.0)
    n = int(num_frames)
    if n < 2:
        raise RefineError("make_synthetic_problem needs at least 2 frames")
    # Trajectory: arc length with varying speed, smoothly varying heading, gentle hills.
    step = spacing_m * (1.0 + 0.3 * np.sin(np.arange(n) / 37.0))
    s = np.concatenate([[0.0], np.cumsum(step[1:])])
    heading = 0.8 * np.sin(s / 60.0) + 0.4 * np.sin(s / 23.0 + 1.0) + s / 250.0
    xy = np.zeros((n, 2))
    xy[1:] = np.cumsum(step[1:, None] * np.stack([np.cos(heading[1:]), np.sin(heading[1:])], 1), axis=0)
    z = 1.6 + 2.0 * np.sin(s / 150.0)
    body_r_cam = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    truth = np.zeros((n, 4, 4))
    for k in range(n):
        r_wb = _rot_xyz(0.01 * np.sin(s[k] / 13.0), 0.02 * np.sin(s[k] / 19.0), heading[k])
        truth[k] = np.eye(4)
        truth[k, :3, :3] = r_wb @ body_r_cam
        truth[k, :3, 3] = [xy[k, 0], xy[k, 1], z[k]]
    kinv = np.linalg.inv(cam.K)

    def sample_in_cam(m: int) -> tuple[np.ndarray, np.ndarray]:
        uv = np.stack([rng.uniform(0, cam.width, m), rng.uniform(0, cam.height, m)], 1)
        inv_depth = rng.uniform(1.0 / depth_range_m[1], 1.0 / depth_range_m[0], m)
        rays = np.concatenate([uv, np.ones((m, 1))], 1) @ kinv.T
        return uv, rays / inv_depth[:, None]

    outlier = rng.random(n) < outlier_fraction
    has_pose = rng.random(n) >= no_pose_fraction
    if no_pose_block is not None:
        has_pose[no_pose_block[0]:no_pose_block[0] + no_pose_block[1]] = False
    outlier &= has_pose
    gap_set = set(int(g) for g in gaps)
    frames = []
    prev_z: list[np.ndarray | None] = [None] * n
    for k in range(n):
        x_true = truth[k]
        pose = None
        uv_in = np.zeros((0, 2))
        pts_in = np.zeros((0, 3))
        if has_pose[k]:
            m = int(rng.integers(num_2d3d[0], num_2d3d[1] + 1))
            uv, pc = sample_in_cam(m)
            if outlier[k]:
                d = rng.normal(size=3) * [1.0, 1.0, 0.1]
                d *= rng.uniform(*outlier_offset_m) / np.linalg.norm(d)
                off = np.eye(4)
                off[:3, :3] = _rot_xyz(*(rng.normal(size=3) * [0.02, 0.02, 0.1]))
                off[:3, 3] = d
                pose = x_true @ off
                pts_in = pc @ pose[:3, :3].T + pose[:3, 3] + rng.normal(size=(m, 3)) * point_sigma_m
                uv_in = uv + rng.normal(size=(m, 2)) * pixel_sigma
            else:
                pw = pc @ x_true[:3, :3].T + x_true[:3, 3]
                mis = np.eye(4)
                mis[:3, :3] = _rot_xyz(*(rng.normal(size=3) * map_rot_sigma_rad))
                mis[:3, 3] = rng.normal(size=3) * map_offset_sigma_m
                centre = x_true[:3, 3]
                sig = point_sigma_m + point_sigma_per_m * pc[:, 2:3]
                pts_in = (pw - centre) @ mis[:3, :3].T + centre + mis[:3, 3] + rng.normal(size=(m, 3)) * sig
                uv_in = uv + rng.normal(size=(m, 2)) * pixel_sigma
                pose, _ = solve_pose_from_points(x_true, uv_in, pts_in, cam, sigma_px=pixel_sigma)
        z_rel = matches = None
        if k > 0 and k not in gap_set:
            rel = invert_transform(truth[k - 1]) @ x_true
            rel_b = rel.copy()
            rel_b[:3, 3] *= 1.0 + odom_scale_bias
            noise = np.concatenate([rng.normal(size=3) * odom_rot_sigma_rad, rng.normal(size=3) * odom_trans_sigma_m])
            z_rel = rel_b @ _exp(noise)
            matches = _synthetic_matches(truth[k - 1], x_true, frames[k - 1].stamp_ns, 1000 + k * 100_000_000,
                                         cam, rng, num_2d2d, pixel_sigma, match_outlier_fraction, sample_in_cam)
        prev_z[k] = z_rel
        skips: tuple[FrameLink, ...] = ()
        a = k - skip_length
        if skip_every and k % skip_every == 0 and a >= 0 and all(prev_z[j] is not None for j in range(a + 1, k + 1)):
            rel = invert_transform(truth[a]) @ x_true
            rel[:3, 3] *= 1.0 + odom_scale_bias
            noise = np.concatenate([rng.normal(size=3) * odom_rot_sigma_rad, rng.normal(size=3) * odom_trans_sigma_m])
            skips = (FrameLink(stamp_a_ns=frames[a].stamp_ns, cam_a_from_cam_b=rel @ _exp(noise),
                               matches=_synthetic_matches(truth[a], x_true, frames[a].stamp_ns,
                                                          1000 + k * 100_000_000, cam, rng, num_2d2d,
                                                          pixel_sigma, match_outlier_fraction, sample_in_cam)),)
        frames.append(RefineFrame(stamp_ns=1000 + k * 100_000_000, camera=cam, world_from_cam0=pose,
                                  uv_inliers=uv_in, points_in_world=pts_in, cam_prev_from_cam=z_rel,
                                  matches_prev=matches, skips=skips))
    return SyntheticProblem(frames=tuple(frames), world_from_cam0_true=truth, outlier=outlier,
                            has_pose=has_pose, camera=cam)


def _synthetic_matches(world_from_a: np.ndarray, world_from_b: np.ndarray, stamp_a: int, stamp_b: int,
                       cam: PinholeCamera, rng: np.random.Generator, count: tuple[int, int], pixel_sigma: float,
                       outlier_fraction: float, sample_in_cam) -> TwoViewMatches:
    m = int(rng.integers(count[0], count[1] + 1))
    uv_b, pc_b = sample_in_cam(2 * m)
    pw = pc_b @ world_from_b[:3, :3].T + world_from_b[:3, 3]
    pc_a = (pw - world_from_a[:3, 3]) @ world_from_a[:3, :3]
    ok = pc_a[:, 2] > 1.0
    uv_a = np.full((len(pc_a), 2), -1.0)
    uv_a[ok] = cam.project(pc_a[ok])
    ok &= (uv_a[:, 0] >= 0) & (uv_a[:, 0] < cam.width) & (uv_a[:, 1] >= 0) & (uv_a[:, 1] < cam.height)
    uv_a, uv_b = uv_a[ok][:m], uv_b[ok][:m]
    uv_a = uv_a + rng.normal(size=uv_a.shape) * pixel_sigma
    uv_b = uv_b + rng.normal(size=uv_b.shape) * pixel_sigma
    bad = rng.random(len(uv_a)) < outlier_fraction
    uv_a[bad] = np.stack([rng.uniform(0, cam.width, bad.sum()), rng.uniform(0, cam.height, bad.sum())], 1)
    return TwoViewMatches(stamp_a_ns=stamp_a, stamp_b_ns=stamp_b, uv_a=uv_a, uv_b=uv_b)
