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

__all__ = ["AlignmentConfig", "align_patches", "align_patches_many", "refine_track_observations"]


@dataclass(frozen=True, kw_only=True)
class AlignmentConfig:
    """Patch size, iterations and the acceptance tests of one alignment."""

    half_size_px: int = 9  # patch of (2h+1)^2 pixels; 6 leaves grid nodes on weak texture poorly constrained
    iterations: int = 15
    max_shift_px: float = 3.0  # a refined position farther than this from the detection is rejected
    min_ncc: float = 0.7  # Gaussian-weighted normalised cross-correlation after alignment (0.8 loses night views)
    chunk: int = 4000  # observations aligned in one batch
    atlas_frames: int = 16  # ... of at most this many target frames


_PAD_PX = 48  # border of every frame in a batch's atlas: a patch may reach this far outside its image


def _sample(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.remap(img, x.astype(np.float32), y.astype(np.float32), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REFLECT)


def _padded_channels(img: np.ndarray) -> np.ndarray:
    """(3, H+2p, W+2p) float32: intensity and central-difference gradients, border-reflected by `_PAD_PX`.

    Sampling it inside the border gives what sampling the unpadded image and its gradient images
    with BORDER_REFLECT gives, so frames can share one atlas (one remap call per iteration)."""
    import cv2

    b = np.asarray(img, np.float32)
    gx = cv2.Sobel(b, cv2.CV_32F, 1, 0, ksize=1) * 0.5  # central differences
    gy = cv2.Sobel(b, cv2.CV_32F, 0, 1, ksize=1) * 0.5
    return np.stack([cv2.copyMakeBorder(c, _PAD_PX, _PAD_PX, _PAD_PX, _PAD_PX, cv2.BORDER_REFLECT) for c in (b, gx, gy)])


class _Patch:
    """The (2h+1)^2 pixel offsets of a patch, their Gaussian weights, and index tables of the normal equations.

    The Jacobian row of parameter a (warp m00, m10, m01, m11, tx, ty, gain, bias) at a pixel is
    f_a * m_a, f in (Ix, Iy, -T, -1), m in (1, ox, oy). Every entry of J^T W J and J^T W r is
    then one weighted pixel sum of a product of two f (or f and the residual) times a monomial in
    (ox, oy): one (n*11, P) x (P, 6) matrix product per iteration instead of n (8, P) x (P, 8) ones.
    """

    # (f, m) of the 8 parameters; f: 0 Ix, 1 Iy, 2 -T, 3 -1; m: 0 one, 1 ox, 2 oy.
    _F = (0, 1, 0, 1, 0, 1, 2, 3)
    _M = (1, 1, 2, 2, 0, 0, 0, 0)

    def __init__(self, half_size_px: int) -> None:
        o = np.arange(-half_size_px, half_size_px + 1, dtype=np.float32)
        self.ox, self.oy = (g.ravel() for g in np.meshgrid(o, o))
        sigma = half_size_px / 1.5
        self.w = np.exp(-(self.ox**2 + self.oy**2) / (2 * sigma**2)).astype(np.float32)
        ox, oy = self.ox, self.oy
        # Weighted monomials: 1, ox, oy, ox^2, ox*oy, oy^2.
        self.mono = np.ascontiguousarray(np.stack([np.ones_like(ox), ox, oy, ox * ox, ox * oy, oy * oy], 1)
                                         * self.w[:, None], np.float32)
        mono_of = {(0, 0): 0, (0, 1): 1, (0, 2): 2, (1, 1): 3, (1, 2): 4, (2, 2): 5}
        # Products sampled per pixel (rows of the per-iteration stack): Ix^2, IxIy, Iy^2, IxT, IyT, Ix, Iy,
        # then Ix r, Iy r, T r, r. Products of the template with itself (T^2, T, 1) are fixed per patch and
        # come after the 11 x 6 sums as three constant columns (66, 67, 68).
        prod_of = {(0, 0): (0, 1.0), (0, 1): (1, 1.0), (1, 1): (2, 1.0), (0, 2): (3, -1.0), (1, 2): (4, -1.0),
                   (0, 3): (5, -1.0), (1, 3): (6, -1.0)}
        const_of = {(2, 2): 66, (2, 3): 67, (3, 3): 68}
        self.h_index = np.zeros(64, np.int64)
        self.h_sign = np.zeros(64, np.float64)
        for a in range(8):
            for b in range(8):
                fa, fb = sorted((self._F[a], self._F[b]))
                k = a * 8 + b
                if (fa, fb) in const_of:
                    self.h_index[k], self.h_sign[k] = const_of[(fa, fb)], 1.0
                else:
                    row, sign = prod_of[(fa, fb)]
                    self.h_index[k] = row * 6 + mono_of[tuple(sorted((self._M[a], self._M[b])))]
                    self.h_sign[k] = sign
        g_row = (7, 8, 9, 10)
        g_sign = (1.0, 1.0, -1.0, -1.0)
        self.g_index = np.array([g_row[self._F[a]] * 6 + self._M[a] for a in range(8)], np.int64)
        self.g_sign = np.array([g_sign[self._F[a]] for a in range(8)], np.float64)


def align_patches(img_ref: np.ndarray, img: np.ndarray, uv_ref: np.ndarray, uv_init: np.ndarray,
                  scale_init: np.ndarray | None = None, config: AlignmentConfig | None = None
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Positions (N, 2) in `img` of the patch centres `uv_ref` (N, 2) of `img_ref`, and an ok mask (N,).

    Starts at `uv_init` with an isotropic scale `scale_init` (N,) (size in `img` / size in
    `img_ref`, 1 when None) and fits a 6-parameter affine warp plus gain and bias.
    """
    uv_ref = np.asarray(uv_ref, np.float64)
    uv_init = np.asarray(uv_init, np.float64)
    if uv_ref.shape != uv_init.shape or uv_ref.ndim != 2 or uv_ref.shape[1] != 2:
        raise ValueError(f"{uv_ref.shape=} {uv_init.shape=} but expected two (N, 2) arrays")
    frames = (img_ref, img)
    zeros = np.zeros(len(uv_ref), np.int64)
    return align_patches_many(frames.__getitem__, zeros, zeros + 1, uv_ref, uv_init, scale_init, config)


def align_patches_many(image_of: Callable[[int], np.ndarray], ref_frame: np.ndarray, frame: np.ndarray,
                       uv_ref: np.ndarray, uv_init: np.ndarray, scale_init: np.ndarray | None = None,
                       config: AlignmentConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """`align_patches` for many frame pairs at once: patch `uv_ref[i]` of frame `ref_frame[i]` found in `frame[i]`.

    `image_of(f)` returns frame f's (H, W) uint8 image (all of one size). The observations are
    aligned in batches of about `config.chunk`, sorted by target frame; each batch samples all its
    target frames through one atlas, so the cost does not grow with the number of frame pairs.
    Returns positions (N, 2) and an ok mask (N,), as `align_patches`.
    """
    cfg = config or AlignmentConfig()
    uv_ref = np.asarray(uv_ref, np.float64)
    uv_init = np.asarray(uv_init, np.float64)
    ref_frame = np.asarray(ref_frame, np.int64)
    frame = np.asarray(frame, np.int64)
    n = len(uv_ref)
    if (uv_ref.shape != uv_init.shape or uv_ref.ndim != 2 or uv_ref.shape[1] != 2
            or ref_frame.shape != (n,) or frame.shape != (n,)):
        raise ValueError(f"{uv_ref.shape=} {uv_init.shape=} {ref_frame.shape=} {frame.shape=} but expected "
                         "(N, 2), (N, 2), (N,), (N,)")
    out = uv_init.copy()
    ok = np.zeros(n, bool)
    if n == 0:
        return out, ok
    scale = np.ones(n) if scale_init is None else np.clip(np.asarray(scale_init, np.float64), 0.25, 4.0)
    patch = _Patch(cfg.half_size_px)
    order = np.lexsort((ref_frame, frame))
    max_slots = max(1, cfg.atlas_frames)
    refs: dict[int, np.ndarray] = {}  # float32 reference images, a bounded cache
    padded: dict[int, np.ndarray] = {}
    pos = 0
    while pos < n:
        # One batch: up to `chunk` observations of at most `atlas_frames` consecutive target frames.
        stop = min(n, pos + cfg.chunk)
        fr_sorted = frame[order[pos:stop]]
        uniq = np.unique(fr_sorted)
        if len(uniq) > max_slots:
            stop = pos + int(np.searchsorted(fr_sorted, uniq[max_slots]))
            uniq = uniq[:max_slots]
        idx = order[pos:stop]
        pos = stop
        for f in list(padded):
            if f not in uniq:
                del padded[f]
        for f in uniq:
            if int(f) not in padded:
                padded[int(f)] = _padded_channels(image_of(int(f)))
        atlas = padded[int(uniq[0])] if len(uniq) == 1 else np.concatenate([padded[int(f)] for f in uniq], axis=1)
        slot = np.searchsorted(uniq, frame[idx])
        tpl = np.empty((len(idx), len(patch.ox)), np.float32)
        rf = ref_frame[idx]
        grp_order = np.argsort(rf, kind="stable")
        bounds = np.flatnonzero(np.diff(rf[grp_order])) + 1
        for grp in np.split(grp_order, bounds):
            f = int(rf[grp[0]])
            if f not in refs:
                if len(refs) >= 64:
                    refs.clear()
                refs[f] = np.asarray(image_of(f), np.float32)
            u = uv_ref[idx[grp]]
            tpl[grp] = _sample(refs[f], u[:, 0:1] + patch.ox[None], u[:, 1:2] + patch.oy[None])
        out[idx], ok[idx] = _align_batch(atlas, slot, tpl, uv_init[idx], scale[idx], patch, cfg)
    return out, ok


def _align_batch(atlas: np.ndarray, slot: np.ndarray, tpl: np.ndarray, uv_init: np.ndarray, scale: np.ndarray,
                 patch: _Patch, cfg: AlignmentConfig) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Newton on an affine warp plus gain and bias for every template `tpl` (n, P) of one batch."""
    import cv2

    ox, oy, w = patch.ox, patch.oy, patch.w
    n = len(tpl)
    slot_h = atlas.shape[1] // (int(slot.max()) + 1) if n else 0
    h_img, w_img = slot_h - 2 * _PAD_PX, atlas.shape[2] - 2 * _PAD_PX
    y_slot = (slot * slot_h + _PAD_PX).astype(np.float64)[:, None]

    def sample(xb: np.ndarray, yb: np.ndarray, rows: np.ndarray, channels: int = 3) -> list[np.ndarray]:
        # Clipped to the frame's own padded slot (a patch that far out has diverged and is rejected).
        xs = np.clip(xb, -_PAD_PX, w_img - 1 + _PAD_PX) + _PAD_PX
        ys = np.clip(yb, -_PAD_PX, h_img - 1 + _PAD_PX) + y_slot[rows]
        xs, ys = xs.astype(np.float32), ys.astype(np.float32)
        return [cv2.remap(c, xs, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT) for c in atlas[:channels]]

    m = np.zeros((n, 2, 2))
    m[:, 0, 0] = scale
    m[:, 1, 1] = scale
    t = uv_init.copy()
    gain = np.ones(n)
    bias = np.zeros(n)
    active = np.ones(n, bool)
    tpl_const = np.stack([(w * tpl * tpl).sum(1), (w * tpl).sum(1), np.full(n, w.sum())], 1).astype(np.float64)
    n_px = len(ox)
    eye = 1e-6 * np.eye(8)
    for _ in range(cfg.iterations):
        idx = np.flatnonzero(active)
        if len(idx) == 0:
            break
        k = len(idx)
        mi, ti, tp = m[idx], t[idx], tpl[idx]
        xb = ti[:, 0:1] + mi[:, 0, 0:1] * ox + mi[:, 0, 1:2] * oy
        yb = ti[:, 1:2] + mi[:, 1, 0:1] * ox + mi[:, 1, 1:2] * oy
        ib, ix, iy = sample(xb, yb, idx)
        q = np.empty((k, 11, n_px), np.float32)
        np.multiply(ix, ix, out=q[:, 0])
        np.multiply(ix, iy, out=q[:, 1])
        np.multiply(iy, iy, out=q[:, 2])
        np.multiply(ix, tp, out=q[:, 3])
        np.multiply(iy, tp, out=q[:, 4])
        q[:, 5] = ix
        q[:, 6] = iy
        r = q[:, 10]
        np.subtract(ib, (gain[idx, None] * tp + bias[idx, None]).astype(np.float32), out=r)
        np.multiply(ix, r, out=q[:, 7])
        np.multiply(iy, r, out=q[:, 8])
        np.multiply(tp, r, out=q[:, 9])
        sums = np.empty((k, 69))
        sums[:, :66] = (q.reshape(k * 11, n_px) @ patch.mono).reshape(k, 66)
        sums[:, 66:] = tpl_const[idx]
        h = (sums[:, patch.h_index] * patch.h_sign).reshape(k, 8, 8) + eye
        g = sums[:, patch.g_index] * patch.g_sign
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
    ib = sample(xb, yb, np.arange(n), 1)[0]
    im = ib - (w * ib).sum(1, keepdims=True) / w.sum()
    tm = tpl - (w * tpl).sum(1, keepdims=True) / w.sum()
    ncc = (w * im * tm).sum(1) / np.sqrt((w * im**2).sum(1) * (w * tm**2).sum(1) + 1e-9)
    det = np.linalg.det(m)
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
    new_uv, ok = align_patches_many(image_of, obs_frame[ref[todo]], obs_frame[todo], uv[ref[todo]], uv[todo], scale,
                                    config)
    uv[todo] = new_uv
    keep[todo] = ok
    return uv, keep
