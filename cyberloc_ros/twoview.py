"""Two-view geometry of query frames: relative poses, essential matrices and Sampson errors.

Errors are first-order geometric (Sampson) distances computed on normalised image
coordinates and reported in pixels of a camera with focal length
``f = mean(fx_a, fy_a, fx_b, fy_b)``; for one square-pixel camera this is exactly the pixel
Sampson distance of the fundamental matrix ``F = K^-T E K^-1``.

Zero baseline: when ``|t| < min_baseline_m`` the essential matrix ``[t]x R`` vanishes and the
epipolar constraint says nothing. Such a relative pose is scored as a pure rotation instead:
the error of a match is its transfer error under the infinite homography ``H = K_b R K_a^-1``
(distance in ``f`` pixels between ``uv_b`` and the rotated ray of ``uv_a``; ``inf`` when the
rotated ray points behind camera b), which is zero exactly for rotation-consistent matches.
"""
from __future__ import annotations

from typing import Union

import numpy as np

from cyberloc_ros.camera import PinholeCamera
from cyberloc_ros.geometry import check_transform, invert_transform

__all__ = [
    "MIN_BASELINE_M",
    "CameraLike",
    "TwoViewError",
    "count_sampson_inliers",
    "essential_matrix",
    "intrinsic_matrix",
    "relative_pose",
    "sampson_errors_px",
    "sampson_errors_px_batch",
]

# Below this the direction of t is floating-point noise for map-sized coordinates (1e4 m * 1e-16).
MIN_BASELINE_M = 1e-6

CameraLike = Union[np.ndarray, PinholeCamera]


class TwoViewError(ValueError):
    """Malformed two-view input (pixel tables, intrinsics or relative poses of the wrong shape)."""


def intrinsic_matrix(camera: CameraLike, name: str = "K") -> np.ndarray:
    """The 3x3 intrinsic matrix of a `PinholeCamera` or a 3x3 array, after checking it."""
    k = camera.K if isinstance(camera, PinholeCamera) else np.asarray(camera, dtype=np.float64)
    if k.shape != (3, 3):
        raise TwoViewError(f"{name}: {k.shape=} but expected (3, 3) intrinsic matrix")
    if not np.all(np.isfinite(k)) or k[0, 0] <= 0 or k[1, 1] <= 0 or np.abs(k[2] - [0, 0, 1]).max() > 1e-12:
        raise TwoViewError(f"{name} is not an intrinsic matrix (need fx, fy > 0 and last row 0 0 1): {k.tolist()}")
    return k


def relative_pose(world_from_cam_a: np.ndarray, world_from_cam_b: np.ndarray) -> np.ndarray:
    """cam_b_from_cam_a (4x4) of two camera poses given in one world frame."""
    a = check_transform(world_from_cam_a, "world_from_cam_a")
    b = check_transform(world_from_cam_b, "world_from_cam_b")
    return invert_transform(b) @ a


def _skew(v: np.ndarray) -> np.ndarray:
    """(..., 3, 3) cross-product matrices of (..., 3) vectors."""
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def essential_matrix(cam_b_from_cam_a: np.ndarray, *, min_baseline_m: float = MIN_BASELINE_M) -> np.ndarray:
    """E = [t/|t|]x R with x_b^T E x_a = 0 on normalised coordinates; all zeros when |t| < min_baseline_m."""
    t = check_transform(cam_b_from_cam_a, "cam_b_from_cam_a")
    norm = float(np.linalg.norm(t[:3, 3]))
    if norm < min_baseline_m:
        return np.zeros((3, 3))
    return _skew(t[:3, 3] / norm) @ t[:3, :3]


def _check_uv(name: str, uv: np.ndarray) -> np.ndarray:
    a = np.asarray(uv, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 2:
        raise TwoViewError(f"{name}: {a.shape=} but expected (M, 2)")
    return a


def _normalised(uv: np.ndarray, k: np.ndarray) -> np.ndarray:
    """(M, 3) rays K^-1 [u, v, 1] (last coordinate 1, since K's last row is 0 0 1)."""
    a = k[:2, :2]
    inv = np.array([[a[1, 1], -a[0, 1]], [-a[1, 0], a[0, 0]]]) / (a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0])
    out = np.ones((len(uv), 3))
    out[:, :2] = (uv - k[:2, 2]) @ inv.T
    return out


def sampson_errors_px_batch(cam_b_from_cam_a: np.ndarray, uv_a: np.ndarray, uv_b: np.ndarray,
                            K_a: CameraLike, K_b: CameraLike, *,  # noqa: N803
                            min_baseline_m: float = MIN_BASELINE_M) -> np.ndarray:
    """(P, M) Sampson errors in pixels of M matches under P relative poses (P, 4, 4); see the module doc."""
    poses = np.asarray(cam_b_from_cam_a, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise TwoViewError(f"cam_b_from_cam_a: {poses.shape=} but expected (P, 4, 4)")
    a, b = _check_uv("uv_a", uv_a), _check_uv("uv_b", uv_b)
    if len(a) != len(b):
        raise TwoViewError(f"{len(a)} pixels in uv_a but {len(b)} in uv_b")
    ka, kb = intrinsic_matrix(K_a, "K_a"), intrinsic_matrix(K_b, "K_b")
    f = 0.25 * (ka[0, 0] + ka[1, 1] + kb[0, 0] + kb[1, 1])
    xa, xb = _normalised(a, ka), _normalised(b, kb)
    rot, trans = poses[:, :3, :3], poses[:, :3, 3]
    norm = np.linalg.norm(trans, axis=1)
    degenerate = norm < min_baseline_m
    unit = trans / np.where(degenerate, 1.0, norm)[:, None]
    ess = _skew(unit) @ rot
    ex = xa @ ess.transpose(0, 2, 1)           # (P, M, 3): epipolar lines in b
    etx = xb @ ess                             # (P, M, 3): epipolar lines in a
    num = np.abs(np.einsum("mi,pmi->pm", xb, ex))
    den = ex[..., 0] ** 2 + ex[..., 1] ** 2 + etx[..., 0] ** 2 + etx[..., 1] ** 2
    # A match at both epipoles (den == 0) carries no evidence: it never counts as an inlier.
    err = np.divide(num, np.sqrt(den), out=np.full(num.shape, np.inf), where=den > 0.0) * f
    if degenerate.any():
        rays = xa @ rot[degenerate].transpose(0, 2, 1)   # (D, M, 3) rotated rays of a in b
        z = rays[..., 2]
        safe = np.where(z > 0.0, z, 1.0)
        d = np.hypot(rays[..., 0] / safe - xb[:, 0], rays[..., 1] / safe - xb[:, 1]) * f
        err[degenerate] = np.where(z > 0.0, d, np.inf)
    return err


def sampson_errors_px(cam_b_from_cam_a: np.ndarray, uv_a: np.ndarray, uv_b: np.ndarray,
                      K_a: CameraLike, K_b: CameraLike, *,  # noqa: N803
                      min_baseline_m: float = MIN_BASELINE_M) -> np.ndarray:
    """(M,) first-order geometric (Sampson) distances in pixels of a camera with focal f = mean(fx, fy)."""
    pose = check_transform(cam_b_from_cam_a, "cam_b_from_cam_a")
    return sampson_errors_px_batch(pose[None], uv_a, uv_b, K_a, K_b, min_baseline_m=min_baseline_m)[0]


def count_sampson_inliers(cam_b_from_cam_a: np.ndarray, uv_a: np.ndarray, uv_b: np.ndarray,
                          K_a: CameraLike, K_b: CameraLike, threshold_px: float, *,  # noqa: N803
                          min_baseline_m: float = MIN_BASELINE_M) -> int:
    """Number of matches whose Sampson error is strictly below `threshold_px`."""
    err = sampson_errors_px(cam_b_from_cam_a, uv_a, uv_b, K_a, K_b, min_baseline_m=min_baseline_m)
    return int(np.count_nonzero(err < threshold_px))
