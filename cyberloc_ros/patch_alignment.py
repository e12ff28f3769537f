"""Sub-pixel refinement of track observations by affine patch alignment against a reference view.

Detected keypoints (SIFT blob centres, KLT end points, flow matches snapped to a grid) of one
physical point disagree by about half a pixel from view to view, mostly because the image scale
changes fast under forward motion. Along the epipolar line that disagreement is invisible to the
reprojection error yet becomes depth error. Aligning the patch around each track's reference
observation (its first view) with every other view under an affine warp with gain and bias
(Lucas-Kanade, Gauss-Newton, batched per frame pair) makes all observations of a track refer to
the reference pixel's surface point, to about 0.2 px on the synthetic renders.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

__all__ = ["AlignmentConfig", "align_patches", "refine_track_observations"]


@dataclass(frozen=True, kw_only=True)
class AlignmentConfig:
    """Patch size, iterations and the acceptance tests of one alignment."""

    half_size_px: int = 9  # patch of (2h+1)^2 pixels; 6 leaves grid nodes on weak texture poorly constrained
    iterations: int = 15
    max_shift_px: float = 3.0  # a refined position farther than this from the detection is rejected
    min_ncc: float = 0.7  # Gaussian-weighted normalised cross-correlation after alignment (0.8 loses night views)
    chunk: int = 4000


def _sample(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.remap(img, x.astype(np.float32), y.astype(np.float32), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REFLECT)


def align_patches(img_ref: np.ndarray, img: np.ndarray, uv_ref: np.ndarray, uv_init: np.ndarray,
                  scale_init: np.ndarray | None = None, config: AlignmentConfig | None = None
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Positions (N, 2) in `img` of the patch centres `uv_ref` (N, 2) of `img_ref`, and an ok mask (N,).

    Starts at `uv_init` with an isotropic scale `scale_init` (N,) (size in `img` / size in
    `img_ref`, 1 when None) and fits a 6-parameter affine warp plus gain and bias.
    """
    import cv2

    cfg = config or AlignmentConfig()
    uv_ref = np.asarray(uv_ref, np.float64)
    uv_init = np.asarray(uv_init, np.float64)
    if uv_ref.shape != uv_init.shape or uv_ref.ndim != 2 or uv_ref.shape[1] != 2:
        raise ValueError(f"{uv_ref.shape=} {uv_init.shape=} but expected two (N, 2) arrays")
    n = len(uv_ref)
    out = uv_init.copy()
    ok = np.zeros(n, bool)
    if n == 0:
        return out, ok
    a = np.asarray(img_ref, np.float32)
    b = np.asarray(img, np.float32)
    gx = cv2.Sobel(b, cv2.CV_32F, 1, 0, ksize=1) * 0.5  # central differences
    gy = cv2.Sobel(b, cv2.CV_32F, 0, 1, ksize=1) * 0.5
    o = np.arange(-cfg.half_size_px, cfg.half_size_px + 1, dtype=np.float32)
    ox, oy = (g.ravel() for g in np.meshgrid(o, o))
    sigma = cfg.half_size_px / 1.5
    w = np.exp(-(ox**2 + oy**2) / (2 * sigma**2)).astype(np.float32)
    scale = np.ones(n) if scale_init is None else np.clip(np.asarray(scale_init, np.float64), 0.25, 4.0)
    for s0 in range(0, n, cfg.chunk):
        sl = slice(s0, min(n, s0 + cfg.chunk))
        out[sl], ok[sl] = _align_chunk(a, b, gx, gy, uv_ref[sl], uv_init[sl], scale[sl], ox, oy, w, cfg)
    return out, ok


def _align_chunk(a: np.ndarray, b: np.ndarray, gx: np.ndarray, gy: np.ndarray, uv_ref: np.ndarray,
                 uv_init: np.ndarray, scale: np.ndarray, ox: np.ndarray, oy: np.ndarray, w: np.ndarray,
                 cfg: AlignmentConfig) -> tuple[np.ndarray, np.ndarray]:
    n = len(uv_ref)
    tpl = _sample(a, uv_ref[:, 0:1] + ox[None], uv_ref[:, 1:2] + oy[None])  # (n, P)
    m = np.zeros((n, 2, 2))
    m[:, 0, 0] = scale
    m[:, 1, 1] = scale
    t = uv_init.copy()
    gain = np.ones(n)
    bias = np.zeros(n)
    active = np.ones(n, bool)
    for _ in range(cfg.iterations):
        idx = np.flatnonzero(active)
        if len(idx) == 0:
            break
        mi, ti, tp = m[idx], t[idx], tpl[idx]
        xb = ti[:, 0:1] + mi[:, 0, 0:1] * ox + mi[:, 0, 1:2] * oy
        yb = ti[:, 1:2] + mi[:, 1, 0:1] * ox + mi[:, 1, 1:2] * oy
        ib, ix, iy = _sample(b, xb, yb), _sample(gx, xb, yb), _sample(gy, xb, yb)
        r = ib - (gain[idx, None] * tp + bias[idx, None]).astype(np.float32)
        jac = np.empty((len(idx), 8, len(ox)), np.float32)
        jac[:, 0], jac[:, 1], jac[:, 2], jac[:, 3] = ix * ox, iy * ox, ix * oy, iy * oy
        jac[:, 4], jac[:, 5], jac[:, 6], jac[:, 7] = ix, iy, -tp, -1.0
        jw = jac * w
        h = (jw @ jac.transpose(0, 2, 1)).astype(np.float64) + 1e-6 * np.eye(8)
        g = (jw @ r[..., None])[..., 0].astype(np.float64)
        try:
            d = -np.linalg.solve(h, g[..., None])[..., 0]
        except np.linalg.LinAlgError:
            d = -(np.linalg.pinv(h) @ g[..., None])[..., 0]
        m[idx, 0, 0] += d[:, 0]
        m[idx, 1, 0] += d[:, 1]
        m[idx, 0, 1] += d[:, 2]
        m[idx, 1, 1] += d[:, 3]
        t[idx] += d[:, 4:6]
        gain[idx] += d[:, 6]
        bias[idx] += d[:, 7]
        # Converged, or wandered so far that the shift test below rejects it anyway.
        active[idx] = ((np.abs(d[:, 4:6]).max(axis=1) > 1e-3)
                       & (np.linalg.norm(t[idx] - uv_init[idx], axis=1) <= 2 * cfg.max_shift_px))
    xb = t[:, 0:1] + m[:, 0, 0:1] * ox + m[:, 0, 1:2] * oy
    yb = t[:, 1:2] + m[:, 1, 0:1] * ox + m[:, 1, 1:2] * oy
    ib = _sample(b, xb, yb)
    im = ib - (w * ib).sum(1, keepdims=True) / w.sum()
    tm = tpl - (w * tpl).sum(1, keepdims=True) / w.sum()
    ncc = (w * im * tm).sum(1) / np.sqrt((w * im**2).sum(1) * (w * tm**2).sum(1) + 1e-9)
    det = np.linalg.det(m)
    h_img, w_img = b.shape
    inside = (t[:, 0] >= 0) & (t[:, 1] >= 0) & (t[:, 0] <= w_img - 1) & (t[:, 1] <= h_img - 1)
    ok = (np.all(np.isfinite(t), axis=1) & inside & (np.linalg.norm(t - uv_init, axis=1) <= cfg.max_shift_px)
          & (det > 0.1) & (det < 10.0) & (ncc >= cfg.min_ncc))
    return np.where(ok[:, None], t, uv_init), ok


def refine_track_observations(image_of: Callable[[int], np.ndarray], obs_point: np.ndarray, obs_frame: np.ndarray,
                              obs_uv: np.ndarray, depth: np.ndarray, config: AlignmentConfig | None = None
                              ) -> tuple[np.ndarray, np.ndarray]:
    """Refined (M, 2) observations and a keep mask (M,): each track's first observation is its reference.

    `image_of(frame)` returns that frame's (H, W) uint8 image in the observations' pixels; `depth`
    (M,) is each observation's depth from a first triangulation, whose ratio to the reference's
    gives the initial patch scale. Observations whose alignment fails are marked False.
    """
    obs_point = np.asarray(obs_point, np.int64)
    obs_frame = np.asarray(obs_frame, np.int64)
    uv = np.asarray(obs_uv, np.float64).copy()
    m = len(obs_point)
    keep = np.ones(m, bool)
    if m == 0:
        return uv, keep
    order = np.lexsort((obs_frame, obs_point))
    first = np.ones(m, bool)
    first[order[1:]] = obs_point[order[1:]] != obs_point[order[:-1]]
    ref_of_point = np.full(int(obs_point.max()) + 1, -1, np.int64)
    ref_of_point[obs_point[first]] = np.flatnonzero(first)
    ref = ref_of_point[obs_point]
    todo = np.flatnonzero(~first)
    if len(todo) == 0:
        return uv, keep
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = np.where((depth[todo] > 0) & (depth[ref[todo]] > 0), depth[ref[todo]] / depth[todo], 1.0)
    pair_key = obs_frame[ref[todo]] * (int(obs_frame.max()) + 1) + obs_frame[todo]
    grp_order = np.argsort(pair_key, kind="stable")
    bounds = np.flatnonzero(np.diff(pair_key[grp_order])) + 1
    cache: dict[int, np.ndarray] = {}

    def img(f: int) -> np.ndarray:
        if f not in cache:
            if len(cache) > 64:
                cache.clear()
            cache[f] = image_of(f)
        return cache[f]

    for grp in np.split(grp_order, bounds):
        obs = todo[grp]
        fr, fo = int(obs_frame[ref[obs[0]]]), int(obs_frame[obs[0]])
        new_uv, ok = align_patches(img(fr), img(fo), uv[ref[obs]], uv[obs], scale[grp], config)
        uv[obs] = new_uv
        keep[obs] = ok
    return uv, keep
