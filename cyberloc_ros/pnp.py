"""Absolute pose from 2D-3D correspondences: LO-RANSAC PnP (poselib) or USAC-MAGSAC (OpenCV).

Poses follow poselib's convention: ``cam_from_world`` maps world points into the camera,
``x_cam = R @ x_world + t``. The stereo rig is solved as a generalized camera whose reference
frame is cam0 (cam0 at identity, cam1 at ``rig.cam1_from_cam0``), so the pose is always cam0's.

Every solver either returns a pose with at least ``config.min_inliers`` inliers or raises
:class:`SolverError` (fewer than four correspondences, degenerate input, too few inliers,
non-finite result); it never returns a made-up pose. The returned inlier mask and errors are
recomputed from the returned (refined) pose, so they agree with it exactly.

Determinism: poselib's RANSAC is seeded with ``config.seed`` (its sampler is a seeded
LCG, results are bit-identical across runs); OpenCV's USAC is seeded with ``cv2.setRNGSeed``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from cyberloc_ros.camera import PinholeCamera, StereoRig
from cyberloc_ros.geometry import invert_transform, make_transform
from cyberloc_ros.records import check_uv_points

# cv2 and poselib are imported in the functions that use them: `cyberloc --help` imports this module
# (the commands' configuration defaults), and must not pay for them.
__all__ = [
    "BACKENDS",
    "PRESETS",
    "PnPConfig",
    "PnPResult",
    "SolverError",
    "camera_dict",
    "reprojection_errors_px",
    "rig_reprojection_errors_px",
    "solve_generalized_pnp_ransac",
    "solve_pnp_ransac",
]

BACKENDS = ("poselib", "opencv")
MIN_CORRESPONDENCES = 4
_MIN_DEPTH_M = 1e-6


class SolverError(ValueError):
    """A PnP problem without a trustworthy solution (too few or degenerate correspondences, too few inliers)."""


@dataclass(frozen=True, kw_only=True)
class PnPConfig:
    """RANSAC-PnP settings: backend, inlier threshold (px), iteration bounds, refinement and seed."""

    backend: str = "poselib"  # "poselib" (LO-RANSAC) | "opencv" (cv2.solvePnPRansac with USAC_MAGSAC)
    max_reprojection_error_px: float = 8.0
    min_inliers: int = 12
    max_iterations: int = 10_000
    min_iterations: int = 100
    success_probability: float = 0.9999
    refine: bool = True  # non-linear (Cauchy) refinement on the inliers after RANSAC
    loss_scale_px: float | None = None  # Cauchy scale of the refinement; None = half the threshold
    seed: int = 0

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise SolverError(f"PnP backend {self.backend!r}; choose one of {', '.join(BACKENDS)}")
        if not (self.max_reprojection_error_px > 0 and 0 < self.success_probability < 1
                and 1 <= self.min_iterations <= self.max_iterations and self.min_inliers >= MIN_CORRESPONDENCES):
            raise SolverError(f"invalid PnP config {self}: need threshold > 0, 0 < success_probability < 1, "
                              f"1 <= min_iterations <= max_iterations, min_inliers >= {MIN_CORRESPONDENCES}")

    @property
    def loss_scale(self) -> float:
        """Cauchy loss scale (px) used by the refinement."""
        return self.loss_scale_px if self.loss_scale_px is not None else 0.5 * self.max_reprojection_error_px


PRESETS: dict[str, PnPConfig] = {
    "fast": PnPConfig(max_iterations=2_000, success_probability=0.999),
    "default": PnPConfig(),
    "accurate": PnPConfig(max_iterations=100_000, min_iterations=1_000, max_reprojection_error_px=6.0),
}


@dataclass(frozen=True, kw_only=True)
class PnPResult:
    """A solved pose (cam0's for a rig) with per-correspondence inlier mask, errors (px) and camera index."""

    cam_from_world: np.ndarray
    inliers: np.ndarray  # (N,) bool, in input order (cameras concatenated for a rig)
    errors_px: np.ndarray  # (N,) reprojection errors, inf behind the camera
    camera_index: np.ndarray  # (N,) int: 0 = cam0, 1 = cam1
    iterations: int
    backend: str

    @property
    def num_inliers(self) -> int:
        """Number of inliers of the returned pose."""
        return int(np.count_nonzero(self.inliers))

    @property
    def world_from_cam(self) -> np.ndarray:
        """Inverse of ``cam_from_world`` (the camera pose in the world)."""
        return invert_transform(self.cam_from_world)


def _check_pair(uv: np.ndarray, points: np.ndarray, what: str) -> tuple[np.ndarray, np.ndarray]:
    return check_uv_points(uv, points, what, SolverError)


def _check_well_posed(uv: np.ndarray, points: np.ndarray, what: str) -> None:
    """Reject < 4 distinct correspondences and collinear (or coincident) 3D points."""
    n = len(points)
    if n < MIN_CORRESPONDENCES:
        raise SolverError(f"{what}: {n} correspondences; PnP needs at least {MIN_CORRESPONDENCES}")
    distinct = len(np.unique(np.round(np.concatenate([uv, points], axis=1), 9), axis=0))
    if distinct < MIN_CORRESPONDENCES:
        raise SolverError(f"{what}: only {distinct} distinct correspondences; PnP needs at least "
                          f"{MIN_CORRESPONDENCES}")
    centred = points - points.mean(axis=0)
    s = np.linalg.svd(centred, compute_uv=False)
    if s[0] <= 1e-9 or s[1] <= 1e-6 * s[0]:
        raise SolverError(f"{what}: the 3D points are coincident or collinear (singular values {s.tolist()}); "
                          "the pose is not determined")


def reprojection_errors_px(cam_from_world: np.ndarray, uv: np.ndarray, points: np.ndarray,
                           camera: PinholeCamera) -> np.ndarray:
    """(N,) pixel distances between `uv` and the projections of `points`; inf behind the camera."""
    p = np.asarray(points, dtype=np.float64) @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    err = np.full(len(p), np.inf)
    front = p[:, 2] > _MIN_DEPTH_M
    if front.any():
        proj = camera.project(p[front])
        err[front] = np.linalg.norm(proj - np.asarray(uv, dtype=np.float64)[front], axis=1)
    return err


def camera_dict(camera: PinholeCamera) -> dict[str, Any]:
    """poselib's camera dict (PINHOLE fx, fy, cx, cy) of a pinhole camera."""
    return {"model": "PINHOLE", "width": int(camera.width), "height": int(camera.height),
            "params": [camera.fx, camera.fy, camera.cx, camera.cy]}


def _poselib_pose(transform: np.ndarray) -> Any:
    import poselib

    pose = poselib.CameraPose()
    pose.R = transform[:3, :3]
    pose.t = transform[:3, 3]
    return pose


def _transform_of(pose: Any) -> np.ndarray:
    return _validated(np.asarray(pose.R, dtype=np.float64), np.asarray(pose.t, dtype=np.float64))


def _validated(rotmat: np.ndarray, translation: np.ndarray) -> np.ndarray:
    t = make_transform(rotmat, translation)
    if not np.all(np.isfinite(t)):
        raise SolverError("the solver returned a non-finite pose")
    r = t[:3, :3]
    if np.abs(r @ r.T - np.eye(3)).max() > 1e-6 or abs(np.linalg.det(r) - 1.0) > 1e-6:
        raise SolverError("the solver returned a rotation that is not orthonormal")
    return t


def _ransac_options(config: PnPConfig) -> dict[str, Any]:
    return {"max_reproj_error": float(config.max_reprojection_error_px), "max_iterations": int(config.max_iterations),
            "min_iterations": int(config.min_iterations), "success_prob": float(config.success_probability),
            "seed": int(config.seed)}


def rig_reprojection_errors_px(world_from_cam0: np.ndarray, uv: np.ndarray, points: np.ndarray,
                               camera_index: np.ndarray, rig: StereoRig) -> np.ndarray:
    """(N,) pixel errors of rows observed by cam0 (index 0) or cam1 (index 1) of `rig` at pose `world_from_cam0`."""
    cam0_from_world = invert_transform(world_from_cam0)
    err = np.full(len(uv), np.inf)
    for c, (cam, ext) in enumerate(((rig.cam0, np.eye(4)), (rig.cam1, rig.cam1_from_cam0))):
        sel = np.asarray(camera_index) == c
        if sel.any():
            err[sel] = reprojection_errors_px(ext @ cam0_from_world, uv[sel], points[sel], cam)
    return err


def _bundle_options(config: PnPConfig) -> dict[str, Any]:
    return {"loss_type": "CAUCHY", "loss_scale": float(config.loss_scale),
            "max_iterations": 100 if config.refine else 0}


def _finish(cam0_from_world: np.ndarray, uvs: Sequence[np.ndarray], pts: Sequence[np.ndarray],
            cameras: Sequence[PinholeCamera], cam_from_rig: Sequence[np.ndarray], config: PnPConfig,
            iterations: int, what: str) -> PnPResult:
    errors, index = [], []
    for i, (u, p, cam, ext) in enumerate(zip(uvs, pts, cameras, cam_from_rig)):
        errors.append(reprojection_errors_px(ext @ cam0_from_world, u, p, cam))
        index.append(np.full(len(u), i, np.int64))
    err = np.concatenate(errors)
    inliers = err < config.max_reprojection_error_px
    n = int(np.count_nonzero(inliers))
    if n < config.min_inliers:
        raise SolverError(f"{what}: {n} inliers of {len(err)} at {config.max_reprojection_error_px} px, "
                          f"fewer than min_inliers={config.min_inliers}")
    return PnPResult(cam_from_world=cam0_from_world, inliers=inliers, errors_px=err,
                     camera_index=np.concatenate(index), iterations=int(iterations), backend=config.backend)


def _opencv_single(uv: np.ndarray, points: np.ndarray, camera: PinholeCamera, config: PnPConfig) -> tuple[
        np.ndarray, int]:
    """cam_from_world from cv2.solvePnPRansac with USAC_MAGSAC, refined with LM on its inliers."""
    import cv2

    cv2.setRNGSeed(int(config.seed))
    try:
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            np.ascontiguousarray(points), np.ascontiguousarray(uv), camera.K, None,
            iterationsCount=int(config.max_iterations), reprojectionError=float(config.max_reprojection_error_px),
            confidence=float(config.success_probability), flags=cv2.USAC_MAGSAC)
    except cv2.error as exc:
        raise SolverError(f"OpenCV USAC PnP failed: {exc}") from exc
    if not ok or inl is None or len(inl) < MIN_CORRESPONDENCES:
        raise SolverError("OpenCV USAC PnP found no pose")
    if config.refine:
        idx = inl.reshape(-1)
        rvec, tvec = cv2.solvePnPRefineLM(np.ascontiguousarray(points[idx]), np.ascontiguousarray(uv[idx]),
                                          camera.K, None, rvec, tvec)
    rot, _ = cv2.Rodrigues(rvec)
    return _validated(rot, np.asarray(tvec, dtype=np.float64).reshape(3)), 0


def solve_pnp_ransac(uv: np.ndarray, points: np.ndarray, camera: PinholeCamera,
                     config: PnPConfig | None = None) -> PnPResult:
    """RANSAC-PnP of (N, 2) pixels and (N, 3) world points for one pinhole camera; raises SolverError."""
    cfg = config or PnPConfig()
    u, p = _check_pair(uv, points, "solve_pnp_ransac")
    _check_well_posed(u, p, "solve_pnp_ransac")
    if cfg.backend == "opencv":
        cam_from_world, iterations = _opencv_single(u, p, camera, cfg)
    else:
        import poselib

        pose, info = poselib.estimate_absolute_pose(u, p, camera_dict(camera), _ransac_options(cfg),
                                                    _bundle_options(cfg))
        if int(info.get("num_inliers", 0)) < MIN_CORRESPONDENCES:
            raise SolverError(f"solve_pnp_ransac: poselib found no pose ({info.get('num_inliers', 0)} inliers)")
        cam_from_world, iterations = _transform_of(pose), int(info.get("iterations", 0))
    return _finish(cam_from_world, [u], [p], [camera], [np.eye(4)], cfg, iterations, "solve_pnp_ransac")


def solve_generalized_pnp_ransac(uv_per_camera: Sequence[np.ndarray], points_per_camera: Sequence[np.ndarray],
                                 rig: StereoRig, config: PnPConfig | None = None) -> PnPResult:
    """RANSAC-PnP of the stereo rig as a generalized camera; returns cam0_from_world (raises SolverError)."""
    cfg = config or PnPConfig()
    if len(uv_per_camera) != 2 or len(points_per_camera) != 2:
        raise SolverError(f"solve_generalized_pnp_ransac: {len(uv_per_camera)} pixel tables and "
                          f"{len(points_per_camera)} point tables, expected 2 each (cam0, cam1)")
    pairs = [_check_pair(u, p, f"solve_generalized_pnp_ransac cam{i}")
             for i, (u, p) in enumerate(zip(uv_per_camera, points_per_camera))]
    uvs = [a for a, _ in pairs]
    pts = [b for _, b in pairs]
    _check_well_posed(np.concatenate(uvs), np.concatenate(pts), "solve_generalized_pnp_ransac")
    cameras = [rig.cam0, rig.cam1]
    cam_from_rig = [np.eye(4), rig.cam1_from_cam0]
    import poselib

    exts = [_poselib_pose(t) for t in cam_from_rig]
    if cfg.backend == "opencv":
        cam0_from_world, iterations = _opencv_generalized(uvs, pts, cameras, cam_from_rig, cfg)
        if cfg.refine:
            err = np.concatenate([reprojection_errors_px(ext @ cam0_from_world, u, p, c)
                                  for u, p, c, ext in zip(uvs, pts, cameras, cam_from_rig)])
            keep = err < cfg.max_reprojection_error_px
            splits = np.cumsum([len(u) for u in uvs])[:-1]
            masks = np.split(keep, splits)
            pose, _ = poselib.refine_generalized_absolute_pose(
                [u[m] for u, m in zip(uvs, masks)], [p[m] for p, m in zip(pts, masks)],
                _poselib_pose(cam0_from_world), exts, [camera_dict(c) for c in cameras], _bundle_options(cfg))
            cam0_from_world = _transform_of(pose)
    else:
        pose, info = poselib.estimate_generalized_absolute_pose(uvs, pts, exts, [camera_dict(c) for c in cameras],
                                                                _ransac_options(cfg), _bundle_options(cfg))
        if int(info.get("num_inliers", 0)) < MIN_CORRESPONDENCES:
            raise SolverError(f"solve_generalized_pnp_ransac: poselib found no pose "
                              f"({info.get('num_inliers', 0)} inliers)")
        cam0_from_world, iterations = _transform_of(pose), int(info.get("iterations", 0))
    return _finish(cam0_from_world, uvs, pts, cameras, cam_from_rig, cfg, iterations, "solve_generalized_pnp_ransac")


def _opencv_generalized(uvs: Sequence[np.ndarray], pts: Sequence[np.ndarray], cameras: Sequence[PinholeCamera],
                        cam_from_rig: Sequence[np.ndarray], cfg: PnPConfig) -> tuple[np.ndarray, int]:
    """OpenCV has no generalized PnP: solve each camera alone, keep the rig pose with most inliers overall."""
    best: tuple[int, np.ndarray] | None = None
    reasons = []
    for i, (u, p, cam, ext) in enumerate(zip(uvs, pts, cameras, cam_from_rig)):
        if len(u) < MIN_CORRESPONDENCES:
            continue
        try:
            cam_i_from_world, _ = _opencv_single(u, p, cam, cfg)
        except SolverError as exc:
            reasons.append(f"cam{i}: {exc}")
            continue
        cam0_from_world = invert_transform(ext) @ cam_i_from_world
        count = sum(int(np.count_nonzero(reprojection_errors_px(e @ cam0_from_world, uu, pp, c)
                                         < cfg.max_reprojection_error_px))
                    for uu, pp, c, e in zip(uvs, pts, cameras, cam_from_rig))
        if best is None or count > best[0]:
            best = (count, cam0_from_world)
    if best is None:
        raise SolverError("OpenCV generalized PnP: no camera could be solved ("
                          + ("; ".join(reasons) or "no camera has 4 correspondences") + ")")
    return best[1], 0
