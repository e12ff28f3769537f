"""Sub-pixel refinement of track observations by affine patch alignment against a reference view.

Detected keypoints (SIFT blob centres, KLT end points, flow matches snapped to a grid) of one
physical point disagree by about half a pixel from view to view, mostly because the image scale
changes fast under forward motion. Along the epipolar line that disagreement is invisible to the
reprojection error yet becomes depth error. Aligning the patch around each track's reference
observation (its first view) with every other view under an affine warp with gain and bias
(inverse-compositional Lucas-Kanade, Gauss-Newton) makes all observations of a track refer to
the reference pixel's surface point, to about 0.2 px on the synthetic renders.

A map build aligns millions of observations, so the work is batched across frame pairs: the
observations are sorted by target frame, a batch samples all its target frames through one
atlas image (one remap call per iteration), and the inverse-compositional form keeps the normal
equations on the template, fixed per observation (one (8, P) product per iteration).
"""
from __future__ import annotations

from collections import OrderedDict, deque
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, Iterable, Iterator

import cv2
import numpy as np

if TYPE_CHECKING:
    from multiprocessing.pool import AsyncResult, Pool

__all__ = ["AlignmentConfig", "WorkerPool", "align_patches", "align_patches_many", "refine_track_observations"]


@dataclass(frozen=True, kw_only=True)
class AlignmentConfig:
    """Patch size, iterations and the acceptance tests of one alignment."""

    half_size_px: int = 9  # patch of (2h+1)^2 pixels; 6 leaves grid nodes on weak texture poorly constrained
    iterations: int = 15
    max_shift_px: float = 3.0  # a refined position farther than this from the detection is rejected
    min_ncc: float = 0.7  # Gaussian-weighted normalised cross-correlation after alignment (0.8 loses night views)
    chunk: int = 1024  # observations aligned in one batch (its (8, P) operators stay in cache)
    atlas_frames: int = 16  # ... of at most this many target frames


_PAD_PX = 48  # border of every target frame in an atlas; a patch reaching farther out has diverged
_REF_CACHE = 128  # reference frames (float32, 1.3 MB each at 800 x 400) kept between batches


def _padded(img: np.ndarray) -> np.ndarray:
    """(H+2p, W+2p) float32 intensities, border-reflected by `_PAD_PX`: sampling inside the border gives
    what sampling the unpadded image with BORDER_REFLECT gives, so frames can share one atlas."""
    return cv2.copyMakeBorder(np.asarray(img, np.float32), _PAD_PX, _PAD_PX, _PAD_PX, _PAD_PX, cv2.BORDER_REFLECT)


def _templates(img: np.ndarray, uv: np.ndarray, patch: "_Patch") -> np.ndarray:
    """(3, N, P) float32: intensities and central-difference gradients (x, y) of the patches around `uv` (N, 2).

    One bilinear sample of the patch grid grown by a pixel; the differences of neighbouring samples
    are the bilinear samples of the image's central differences."""
    h = patch.half_size_px + 1
    o = np.arange(-h, h + 1, dtype=np.float32)
    xs = (uv[:, 0:1] + o).astype(np.float32)
    ys = (uv[:, 1:2] + o).astype(np.float32)
    n, side = len(uv), len(o)
    grid_x = np.ascontiguousarray(np.broadcast_to(xs[:, None, :], (n, side, side))).reshape(n, -1)
    grid_y = np.ascontiguousarray(np.broadcast_to(ys[:, :, None], (n, side, side))).reshape(n, -1)
    grid = cv2.remap(img, grid_x, grid_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT).reshape(n, side, side)
    out = np.empty((3, n, side - 2, side - 2), np.float32)
    out[0] = grid[:, 1:-1, 1:-1]
    np.subtract(grid[:, 1:-1, 2:], grid[:, 1:-1, :-2], out=out[1])
    np.subtract(grid[:, 2:, 1:-1], grid[:, :-2, 1:-1], out=out[2])
    out[1:] *= 0.5
    return out.reshape(3, n, -1)


class _Patch:
    """The (2h+1)^2 pixel offsets of a patch and their Gaussian weights."""

    def __init__(self, half_size_px: int) -> None:
        o = np.arange(-half_size_px, half_size_px + 1, dtype=np.float32)
        self.ox, self.oy = (g.ravel() for g in np.meshgrid(o, o))
        sigma = half_size_px / 1.5
        self.w = np.exp(-(self.ox**2 + self.oy**2) / (2 * sigma**2)).astype(np.float32)
        self.sqrt_w = np.sqrt(self.w)
        self.basis = np.stack([np.ones_like(self.ox), self.ox, self.oy])  # (3, P): patch positions by one product
        self.half_size_px = half_size_px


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
                       config: AlignmentConfig | None = None, *, pool: WorkerPool | None = None
                       ) -> tuple[np.ndarray, np.ndarray]:
    """`align_patches` for many frame pairs at once: patch `uv_ref[i]` of frame `ref_frame[i]` found in `frame[i]`.

    `image_of(f)` returns frame f's (H, W) uint8 image (all frames of one size). Observations are
    aligned in batches of `config.chunk`, sorted by target frame, each batch sampling its (at most
    `config.atlas_frames`) target frames through one atlas. With a `pool` and enough observations,
    runs of batches go to its processes, each with the images it needs (the batches, and so the
    results, are the same). Returns positions (N, 2) and an ok mask (N,).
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
    order = np.lexsort((ref_frame, frame))
    rf, fr, u_ref, u_init, sc = ref_frame[order], frame[order], uv_ref[order], uv_init[order], scale[order]
    bounds = _batch_bounds(fr, cfg)
    if pool is None or n < _PARALLEL_MIN_OBS:
        out[order], ok[order] = _align_sorted(image_of, rf, fr, u_ref, u_init, sc, bounds, cfg)
        return out, ok
    # Tasks: runs of whole batches of about _TASK_OBS observations, at most 2 per worker in flight.
    cuts = [0]
    for k in range(1, len(bounds)):
        if bounds[k] - bounds[cuts[-1]] >= _TASK_OBS or k == len(bounds) - 1:
            cuts.append(k)

    def payload(k0: int, k1: int) -> tuple[Any, ...]:
        s0, s1 = int(bounds[k0]), int(bounds[k1])
        need = np.union1d(rf[s0:s1], fr[s0:s1])
        return ({int(f): np.asarray(image_of(int(f)), np.uint8) for f in need}, rf[s0:s1], fr[s0:s1],
                u_ref[s0:s1], u_init[s0:s1], sc[s0:s1], bounds[k0:k1 + 1] - s0, cfg)

    res_uv, res_ok = np.empty_like(u_init), np.zeros(n, bool)
    runs = list(zip(cuts[:-1], cuts[1:]))
    for (k0, k1), (uv_t, ok_t) in zip(runs, pool.map_ordered(_align_task, ((payload(k0, k1),) for k0, k1 in runs))):
        sl = slice(int(bounds[k0]), int(bounds[k1]))
        res_uv[sl], res_ok[sl] = uv_t, ok_t
    out[order], ok[order] = res_uv, res_ok
    return out, ok


_PARALLEL_MIN_OBS = 20_000  # fewer observations are aligned in-process (shipping frames costs more)
_TASK_OBS = 16_384  # observations per task sent to a worker (with the frames they need, a few tens of MB)


class WorkerPool:
    """Spawned worker processes (single-threaded OpenCV), started on first use and shared by every call of a
    map build: patch alignment (`align_patches_many`) and other per-frame work of mapping.

    Use as a context manager; the processes end with it.
    """

    def __init__(self, workers: int) -> None:
        if workers < 2:
            raise ValueError(f"WorkerPool({workers=}): a pool needs at least 2 workers (else work in-process)")
        self.workers = workers
        self._pool: Pool | None = None

    def map_ordered(self, fn: Callable[..., Any], args: Iterable[tuple[Any, ...]]) -> Iterator[Any]:
        """`fn(*a)` for every `a` of `args`, in order; at most two tasks per worker in flight (bounded memory)."""
        if self._pool is None:
            import multiprocessing as mp

            # spawn, not fork: forking a process that already runs OpenCV/BLAS threads can deadlock the children.
            self._pool = mp.get_context("spawn").Pool(self.workers, initializer=_init_worker)
        pending: deque[AsyncResult[Any]] = deque()
        for a in args:
            pending.append(self._pool.apply_async(fn, a))
            if len(pending) > 2 * self.workers:
                yield pending.popleft().get()
        while pending:
            yield pending.popleft().get()

    def __enter__(self) -> "WorkerPool":
        return self

    def __exit__(self, *exc: object) -> None:
        if self._pool is not None:
            self._pool.terminate()
            self._pool.join()
            self._pool = None


def _init_worker() -> None:
    cv2.setNumThreads(1)


def _align_task(args: tuple[Any, ...]) -> tuple[np.ndarray, np.ndarray]:
    images, rf, fr, u_ref, u_init, sc, bounds, cfg = args
    return _align_sorted(images.__getitem__, rf, fr, u_ref, u_init, sc, bounds, cfg)


def _batch_bounds(frame_sorted: np.ndarray, cfg: AlignmentConfig) -> np.ndarray:
    """Batch starts (B+1,) over observations sorted by target frame: `chunk` observations, `atlas_frames` frames."""
    n = len(frame_sorted)
    starts = np.flatnonzero(np.r_[True, frame_sorted[1:] != frame_sorted[:-1]])  # first row of each frame
    bounds = [0]
    pos = 0
    chunk, max_frames = max(1, cfg.chunk), max(1, cfg.atlas_frames)
    while pos < n:
        stop = min(n, pos + chunk)
        # The frame of row pos is starts[i]; a batch may not reach into frame i + max_frames.
        i = int(np.searchsorted(starts, pos, side="right")) - 1
        if i + max_frames < len(starts):
            stop = min(stop, int(starts[i + max_frames]))
        bounds.append(stop)
        pos = stop
    return np.asarray(bounds, np.int64)


def _align_sorted(image_of: Callable[[int], np.ndarray], ref_frame: np.ndarray, frame: np.ndarray,
                  uv_ref: np.ndarray, uv_init: np.ndarray, scale: np.ndarray, bounds: np.ndarray,
                  cfg: AlignmentConfig) -> tuple[np.ndarray, np.ndarray]:
    """Every batch [bounds[k], bounds[k+1]) of observations sorted by target frame; (positions, ok)."""
    out = uv_init.copy()
    ok = np.zeros(len(uv_init), bool)
    patch = _Patch(cfg.half_size_px)
    refs: OrderedDict[int, np.ndarray] = OrderedDict()  # float32 reference frames, least recently used out
    targets: dict[int, np.ndarray] = {}
    for s0, s1 in zip(bounds[:-1], bounds[1:]):
        sl = slice(int(s0), int(s1))
        fr = frame[sl]
        uniq = np.unique(fr)
        targets = {int(f): targets[int(f)] if int(f) in targets else _padded(image_of(int(f))) for f in uniq}
        atlas = targets[int(uniq[0])] if len(uniq) == 1 else np.concatenate([targets[int(f)] for f in uniq])
        tpl = np.empty((3, len(fr), len(patch.ox)), np.float32)  # template intensities and gradients
        rf = ref_frame[sl]
        grp_order = np.argsort(rf, kind="stable")
        for grp in np.split(grp_order, np.flatnonzero(np.diff(rf[grp_order])) + 1):
            f = int(rf[grp[0]])
            if f in refs:
                refs.move_to_end(f)
            else:
                refs[f] = np.asarray(image_of(f), np.float32)
                if len(refs) > _REF_CACHE:
                    refs.popitem(last=False)
            tpl[:, grp] = _templates(refs[f], uv_ref[sl][grp], patch)
        out[sl], ok[sl] = _align_batch(atlas, np.searchsorted(uniq, fr), tpl, uv_init[sl], scale[sl], patch, cfg)
    return out, ok


def _align_batch(atlas: np.ndarray, slot: np.ndarray, tpl: np.ndarray, uv_init: np.ndarray, scale: np.ndarray,
                 patch: _Patch, cfg: AlignmentConfig) -> tuple[np.ndarray, np.ndarray]:
    """Inverse-compositional Gauss-Newton on an affine warp plus gain and bias, for one batch.

    `tpl` (3, n, P) holds the templates' intensities and gradients; `atlas` stacks the padded
    target frames, `slot` (n,) says whose. The target patch at template offset o is t + M o; the
    residual r = I(t + M o) - gain T(o) - bias. The Jacobian J = [gain dT/dW, T, 1] lives on the
    template, so (J^T W J)^-1 is fixed per observation but for the gain, which only scales the
    warp block: dW = (H0^-1 J0^T W r)_warp / gain, with J0 the Jacobian at gain 1. The update is
    composed inversely: M <- M (I + dA)^-1, t <- t - M dt.
    """
    n, n_px = tpl.shape[1], len(patch.ox)
    ox, oy, w = patch.ox, patch.oy, patch.w
    slot_h = atlas.shape[0] // (int(slot.max()) + 1)
    h_img, w_img = slot_h - 2 * _PAD_PX, atlas.shape[1] - 2 * _PAD_PX
    y_off = slot * slot_h + _PAD_PX
    t_int, t_x, t_y = tpl
    js = np.empty((n, 8, n_px), np.float32)  # J0 * sqrt(w)
    js[:, 0], js[:, 1], js[:, 2], js[:, 3] = t_x * ox, t_y * ox, t_x * oy, t_y * oy
    js[:, 4], js[:, 5], js[:, 6], js[:, 7] = t_x, t_y, t_int, 1.0
    js *= patch.sqrt_w
    hess = (js @ js.transpose(0, 2, 1)).astype(np.float64) + 1e-6 * np.eye(8)
    js *= patch.sqrt_w  # now J0 * w: g = jw @ I(t + M o) - gain * (jw @ T) - bias * (jw @ 1)
    jw = js
    del js
    try:
        hinv = np.linalg.inv(hess)
    except np.linalg.LinAlgError:
        hinv = np.linalg.pinv(hess)
    g_tpl = (jw @ t_int[..., None])[..., 0].astype(np.float64)
    g_one = jw.sum(axis=2, dtype=np.float64)
    m = np.zeros((n, 2, 2))
    m[:, 0, 0] = scale
    m[:, 1, 1] = scale
    t = uv_init.copy()
    gain = np.ones(n)
    bias = np.zeros(n)
    reach = patch.half_size_px
    lo, hi = np.array([-_PAD_PX, -_PAD_PX]), np.array([w_img - 1 + _PAD_PX, h_img - 1 + _PAD_PX])

    o = np.arange(-patch.half_size_px, patch.half_size_px + 1, dtype=np.float32)
    side = len(o)

    def sample(rows: np.ndarray) -> np.ndarray:
        """Target patches (len(rows), P) at t + M o. The patch grid is separable: x at row i, column j is
        (tx + m01 o_i) + m00 o_j, one broadcast sum of two (k, side) tables (likewise y)."""
        k = len(rows)
        mr = m[rows].astype(np.float32)
        tr = t[rows]
        x_rows = (tr[:, 0] + _PAD_PX).astype(np.float32)[:, None] + mr[:, 0, 1:2] * o
        y_rows = (tr[:, 1] + y_off[rows]).astype(np.float32)[:, None] + mr[:, 1, 1:2] * o
        xs = (x_rows[:, :, None] + (mr[:, 0, 0:1] * o)[:, None, :]).reshape(k, side * side)
        ys = (y_rows[:, :, None] + (mr[:, 1, 0:1] * o)[:, None, :]).reshape(k, side * side)
        return cv2.remap(atlas, xs, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)

    def in_slot(rows: np.ndarray) -> np.ndarray:
        """The whole patch stays within its frame's padded slot of the atlas."""
        mr, tr = m[rows], t[rows]
        ext_x = (np.abs(mr[:, 0, 0]) + np.abs(mr[:, 0, 1])) * reach
        ext_y = (np.abs(mr[:, 1, 0]) + np.abs(mr[:, 1, 1])) * reach
        with np.errstate(invalid="ignore"):
            return ((tr[:, 0] - ext_x >= lo[0]) & (tr[:, 0] + ext_x <= hi[0])
                    & (tr[:, 1] - ext_y >= lo[1]) & (tr[:, 1] + ext_y <= hi[1]))

    diverged = np.zeros(n, bool)
    # Rows whose operators are in the working arrays, and which of them still iterate. Rows that stop are
    # computed along (and not updated) until a fifth of the working set has stopped; then it is compacted.
    work = np.arange(n)
    live = np.ones(n, bool)
    w_jw, w_hinv, w_gt, w_g1 = jw, hinv, g_tpl, g_one
    for _ in range(cfg.iterations):
        lr = np.flatnonzero(live)
        fits = in_slot(work[lr])
        diverged[work[lr[~fits]]] = True
        live[lr[~fits]] = False
        if not live.any():
            break
        if live.sum() < 0.8 * len(work):
            sel = np.flatnonzero(live)
            work, live = work[sel], live[sel]
            w_jw, w_hinv, w_gt, w_g1 = w_jw[sel], w_hinv[sel], w_gt[sel], w_g1[sel]
        ib = sample(work)
        g = (w_jw @ ib[..., None])[..., 0].astype(np.float64) - gain[work, None] * w_gt - bias[work, None] * w_g1
        d = (w_hinv @ g[..., None])[..., 0]
        d[:, :6] /= gain[work, None]
        d[~live] = 0.0
        # M <- M (I + dA)^-1 with dA = [[d0, d2], [d1, d3]]; t <- t - M dt (the new M).
        a, b, c, e = 1.0 + d[:, 0], d[:, 2], d[:, 1], 1.0 + d[:, 3]
        mw = m[work]
        with np.errstate(divide="ignore", invalid="ignore"):
            det = a * e - b * c
            ia, ib_, ic, ie = e / det, -b / det, -c / det, a / det
        m00 = mw[:, 0, 0] * ia + mw[:, 0, 1] * ic
        m01 = mw[:, 0, 0] * ib_ + mw[:, 0, 1] * ie
        m10 = mw[:, 1, 0] * ia + mw[:, 1, 1] * ic
        m11 = mw[:, 1, 0] * ib_ + mw[:, 1, 1] * ie
        step = -np.stack([m00 * d[:, 4] + m01 * d[:, 5], m10 * d[:, 4] + m11 * d[:, 5]], axis=1)
        m[work, 0, 0], m[work, 0, 1], m[work, 1, 0], m[work, 1, 1] = m00, m01, m10, m11
        t[work] += step
        gain[work] += d[:, 6]
        bias[work] += d[:, 7]
        # Converged, or wandered so far that the shift test below rejects it anyway.
        moved = t[work] - uv_init[work]
        live &= (np.abs(step).max(axis=1) > 1e-3) & ((moved**2).sum(axis=1) <= (2 * cfg.max_shift_px) ** 2)
    fits = in_slot(np.arange(n)) & ~diverged
    ib = np.zeros((n, n_px), np.float32)
    rows = np.flatnonzero(fits)
    if len(rows):
        ib[rows] = sample(rows)
    im = ib - (w * ib).sum(1, keepdims=True) / w.sum()
    tm = t_int - (w * t_int).sum(1, keepdims=True) / w.sum()
    ncc = (w * im * tm).sum(1) / np.sqrt((w * im**2).sum(1) * (w * tm**2).sum(1) + 1e-9)
    det = m[:, 0, 0] * m[:, 1, 1] - m[:, 0, 1] * m[:, 1, 0]
    inside = (t[:, 0] >= 0) & (t[:, 1] >= 0) & (t[:, 0] <= w_img - 1) & (t[:, 1] <= h_img - 1)
    ok = (fits & inside & (((t - uv_init) ** 2).sum(axis=1) <= cfg.max_shift_px**2)
          & (det > 0.1) & (det < 10.0) & (ncc >= cfg.min_ncc))
    return np.where(ok[:, None], t, uv_init), ok


def refine_track_observations(image_of: Callable[[int], np.ndarray], obs_point: np.ndarray, obs_frame: np.ndarray,
                              obs_uv: np.ndarray, depth: np.ndarray, config: AlignmentConfig | None = None, *,
                              pool: WorkerPool | None = None) -> tuple[np.ndarray, np.ndarray]:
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
                                    config, pool=pool)
    uv[todo] = new_uv
    keep[todo] = ok
    return uv, keep
