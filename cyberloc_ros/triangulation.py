"""Multi-view triangulation with known poses: tracks, linear DLT, structure-only refinement, filters.

Observations are a flat table: ``obs_point`` (M,) track index, ``obs_frame`` (M,) frame index,
``obs_uv`` (M, 2) pixels. Poses are ``world_from_cam`` (F, 4, 4); one pinhole K for all frames.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "TrackFilter",
    "TriangulationError",
    "Tracks",
    "build_tracks",
    "filter_tracks",
    "reprojection_errors",
    "refine_points",
    "triangulate_dlt",
]


class TriangulationError(ValueError):
    """Inconsistent triangulation inputs (shapes, indices)."""


@dataclass(frozen=True)
class Tracks:
    """Observations grouped into tracks: each observation is (frame, keypoint) with its pixel."""

    obs_point: np.ndarray  # (M,) int64, track id in [0, P)
    obs_frame: np.ndarray  # (M,) int64
    obs_kp: np.ndarray  # (M,) int64, keypoint index within its frame
    obs_uv: np.ndarray  # (M, 2) float64
    num_points: int


def build_tracks(num_kp_per_frame: np.ndarray, pair_frames: np.ndarray, pair_matches: list[np.ndarray],
                 kp_uv: list[np.ndarray]) -> Tracks:
    """Union-find of pairwise matches into tracks; tracks seeing one frame twice are dropped.

    `pair_frames` (E, 2) frame indices, `pair_matches[e]` (m, 2) keypoint indices of that pair,
    `kp_uv[f]` (n_f, 2) keypoint pixels of frame f.
    """
    counts = np.asarray(num_kp_per_frame, np.int64)
    offsets = np.concatenate([[0], np.cumsum(counts)])
    parent = np.arange(int(offsets[-1]), dtype=np.int64)

    def find(x: np.ndarray) -> np.ndarray:
        # Vectorised path halving until every node points at a root.
        while True:
            p = parent[x]
            pp = parent[p]
            if np.array_equal(p, pp):
                return p
            parent[x] = pp
            x = pp

    for (fa, fb), m in zip(np.asarray(pair_frames, np.int64), pair_matches):
        if len(m) == 0:
            continue
        a = offsets[fa] + m[:, 0]
        b = offsets[fb] + m[:, 1]
        for _ in range(64):  # iterate unions until stable (vectorised union by min root)
            ra, rb = find(a), find(b)
            diff = ra != rb
            if not diff.any():
                break
            lo, hi = np.minimum(ra[diff], rb[diff]), np.maximum(ra[diff], rb[diff])
            np.minimum.at(parent, hi, lo)
    roots = find(np.arange(len(parent)))
    sizes = np.bincount(roots, minlength=len(parent))
    nodes = np.flatnonzero(sizes[roots] >= 2)
    frame_of = np.searchsorted(offsets, nodes, side="right") - 1
    r = roots[nodes]
    # Drop tracks that contain two keypoints of one frame (inconsistent matches).
    key = r * (len(counts) + 1) + frame_of
    _, first, cnt = np.unique(key, return_index=True, return_counts=True)
    bad_roots = np.unique(r[first[cnt > 1]])
    keep = ~np.isin(r, bad_roots)
    nodes, frame_of, r = nodes[keep], frame_of[keep], r[keep]
    uniq, track_id = np.unique(r, return_inverse=True)
    kp = nodes - offsets[frame_of]
    # One gather from all keypoints (a per-node row view would keep a float64 copy of its whole frame alive).
    all_uv = (np.concatenate([np.asarray(u, np.float64).reshape(-1, 2) for u in kp_uv]) if len(kp_uv)
              else np.zeros((0, 2)))
    uv = all_uv[nodes] if len(nodes) else np.zeros((0, 2))
    order = np.lexsort((frame_of, track_id))
    return Tracks(obs_point=track_id[order].astype(np.int64), obs_frame=frame_of[order].astype(np.int64),
                  obs_kp=kp[order].astype(np.int64), obs_uv=uv[order], num_points=len(uniq))


def _cam_from_world(world_from_cam: np.ndarray) -> np.ndarray:
    r = world_from_cam[:, :3, :3]
    t = world_from_cam[:, :3, 3]
    rt = np.transpose(r, (0, 2, 1))
    out = np.zeros_like(world_from_cam)
    out[:, :3, :3] = rt
    out[:, :3, 3] = -np.einsum("nij,nj->ni", rt, t)
    out[:, 3, 3] = 1.0
    return out


_DLT_CHUNK = 200_000  # observations per pass of triangulate_dlt and of each refine_points iteration


def triangulate_dlt(world_from_cam: np.ndarray, K: np.ndarray, obs_point: np.ndarray, obs_frame: np.ndarray,  # noqa: N803
                    obs_uv: np.ndarray, num_points: int) -> np.ndarray:
    """Linear (DLT, normalised coordinates) triangulation of every track; (P, 3) world points."""
    if obs_uv.shape != (len(obs_point), 2) or obs_frame.shape != obs_point.shape:
        raise TriangulationError(f"{obs_uv.shape=} {obs_point.shape=} {obs_frame.shape=} do not agree")
    cfw = _cam_from_world(np.asarray(world_from_cam, np.float64))[:, :3, :]
    kinv = np.linalg.inv(K)
    # Accumulate A^T A per track (4x4), then the smallest eigenvector. In chunks of observations: the
    # per-observation temporaries are ~0.5 kB each (a 1,000-frame SLAM map has millions of observations);
    # np.add.at adds in order, so the sums are the same as in one pass.
    ata = np.zeros((num_points, 4, 4))
    for a in range(0, len(obs_point), _DLT_CHUNK):
        sl = slice(a, a + _DLT_CHUNK)
        xn = (np.c_[obs_uv[sl], np.ones(len(obs_uv[sl]))] @ kinv.T)[:, :2]
        p = cfw[obs_frame[sl]]  # (m, 3, 4)
        rows1 = xn[:, 0:1] * p[:, 2] - p[:, 0]
        rows2 = xn[:, 1:2] * p[:, 2] - p[:, 1]
        np.add.at(ata, obs_point[sl], np.einsum("mi,mj->mij", rows1, rows1) + np.einsum("mi,mj->mij", rows2, rows2))
    _, vecs = np.linalg.eigh(ata)
    xh = vecs[:, :, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        pts = xh[:, :3] / xh[:, 3:4]
    return pts


def reprojection_errors(world_from_cam: np.ndarray, K: np.ndarray, points: np.ndarray, obs_point: np.ndarray,  # noqa: N803
                        obs_frame: np.ndarray, obs_uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-observation reprojection error (px) and depth (m) in the observing camera."""
    cfw = _cam_from_world(np.asarray(world_from_cam, np.float64))
    pc = np.einsum("mij,mj->mi", cfw[obs_frame, :3, :3], points[obs_point]) + cfw[obs_frame, :3, 3]
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([K[0, 0] * pc[:, 0] / z + K[0, 2], K[1, 1] * pc[:, 1] / z + K[1, 2]], axis=1)
    err = np.linalg.norm(uv - obs_uv, axis=1)
    return np.where(np.isfinite(err), err, np.inf), z


def refine_points(world_from_cam: np.ndarray, K: np.ndarray, points: np.ndarray, obs_point: np.ndarray,  # noqa: N803
                  obs_frame: np.ndarray, obs_uv: np.ndarray, iterations: int = 10,
                  huber_px: float = 2.0) -> np.ndarray:
    """Structure-only bundle adjustment (poses fixed): Gauss-Newton per point, Huber-weighted, batched."""
    cfw = _cam_from_world(np.asarray(world_from_cam, np.float64))
    r_all = cfw[obs_frame, :3, :3]
    t_all = cfw[obs_frame, :3, 3]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    x = np.array(points, np.float64, copy=True)
    n = len(x)
    for _ in range(iterations):
        h = np.zeros((n, 3, 3))
        g = np.zeros((n, 3))
        # In chunks of observations (as triangulate_dlt): np.add.at adds in order, the sums are the same.
        for a in range(0, len(obs_point), _DLT_CHUNK):
            sl = slice(a, a + _DLT_CHUNK)
            r_c = r_all[sl]
            pc = np.einsum("mij,mj->mi", r_c, x[obs_point[sl]]) + t_all[sl]
            z = np.where(np.abs(pc[:, 2]) < 1e-6, 1e-6, pc[:, 2])
            u = fx * pc[:, 0] / z + cx
            v = fy * pc[:, 1] / z + cy
            res = np.stack([u - obs_uv[sl, 0], v - obs_uv[sl, 1]], axis=1)
            # d(u,v)/d(pc) then chain with R.
            j_pc = np.zeros((len(z), 2, 3))
            j_pc[:, 0, 0] = fx / z
            j_pc[:, 0, 2] = -fx * pc[:, 0] / z**2
            j_pc[:, 1, 1] = fy / z
            j_pc[:, 1, 2] = -fy * pc[:, 1] / z**2
            jac = np.einsum("mij,mjk->mik", j_pc, r_c)
            e = np.linalg.norm(res, axis=1)
            w = np.where(e <= huber_px, 1.0, huber_px / np.maximum(e, 1e-12))
            np.add.at(h, obs_point[sl], w[:, None, None] * np.einsum("mji,mjk->mik", jac, jac))
            np.add.at(g, obs_point[sl], w[:, None] * np.einsum("mji,mj->mi", jac, res))
        h += np.eye(3) * 1e-9
        ok = np.linalg.det(h) > 1e-12
        step = np.zeros_like(x)
        step[ok] = np.linalg.solve(h[ok], g[ok][..., None])[..., 0]
        x -= step
        if np.abs(step).max(initial=0.0) < 1e-7:
            break
    return x


@dataclass(frozen=True, kw_only=True)
class TrackFilter:
    """Thresholds for keeping a triangulated point."""

    max_reproj_px: float = 2.0
    min_angle_deg: float = 1.0
    min_depth_m: float = 0.5
    max_depth_m: float = 80.0
    min_observations: int = 2


def filter_tracks(world_from_cam: np.ndarray, K: np.ndarray, points: np.ndarray, obs_point: np.ndarray,  # noqa: N803
                  obs_frame: np.ndarray, obs_uv: np.ndarray, flt: TrackFilter) -> tuple[np.ndarray, np.ndarray]:
    """Drop bad observations (reprojection, depth), then bad points (too few views, small angle).

    Returns (keep_point (P,) bool, keep_obs (M,) bool).
    """
    num = len(points)
    finite = np.all(np.isfinite(points), axis=1)
    err, z = reprojection_errors(world_from_cam, K, np.where(finite[:, None], points, 0.0), obs_point, obs_frame,
                                 obs_uv)
    keep_obs = finite[obs_point] & (err <= flt.max_reproj_px) & (z >= flt.min_depth_m) & (z <= flt.max_depth_m)
    nobs = np.bincount(obs_point[keep_obs], minlength=num)
    # Largest angle between viewing rays among the kept observations (min/max of ray directions).
    centers = np.asarray(world_from_cam)[obs_frame, :3, 3]
    rays = points[obs_point] - centers
    rays /= np.maximum(np.linalg.norm(rays, axis=1, keepdims=True), 1e-12)
    ref = np.full((num, 3), np.nan)
    sel = np.flatnonzero(keep_obs)
    first_idx = np.full(num, -1)
    first_idx[obs_point[sel][::-1]] = sel[::-1]
    has = first_idx >= 0
    ref[has] = rays[first_idx[has]]
    cosang = np.einsum("mi,mi->m", rays, ref[obs_point])
    cos_min = np.ones(num)
    np.minimum.at(cos_min, obs_point[keep_obs], np.clip(cosang[keep_obs], -1, 1))
    angle = np.degrees(np.arccos(cos_min))
    keep_point = finite & (nobs >= flt.min_observations) & (angle >= flt.min_angle_deg)
    return keep_point, keep_obs & keep_point[obs_point]
