"""Mapping: four complementary 3D maps of one reference session, plus its retrieval database.

Map layout (arrays of the map store; F database frames = keyframes with ground truth, N their
keypoints, P a kind's points; every kind's points are in the map's ENU frame):

- ``frames/frame_ns`` (F,) int64, ``frames/map_from_cam0`` (F, 4, 4)
- ``retrieval/vocabulary`` (k, 128) float32, ``retrieval/descriptors`` (F, k*128) float32 (VLAD)
- ``features/offsets`` (F+1,) int64; ``features/uv`` (N, 2) float32; ``features/desc`` (N, D) uint8
  (RootSIFT * 255) or float16 (ONNX extractors): the database keypoints of the sfm, slam and
  disparity kinds
- ``dense/offsets``, ``dense/uv``, ``dense/desc``: grid keypoints of the dense kind
- ``<kind>/points`` (P, 3) float64, ``<kind>/kp_point`` (N or N_dense,) int32 (-1: no point),
  ``<kind>/point_views`` (P,) int32 for kind in sfm, slam, dense, disparity
"""
from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np

from cyberloc_ros.features import (
    FeatureConfig,
    Features,
    OnnxPairMatcher,
    RootSiftExtractor,
    _OnnxModel,
    make_extractor,
    match_descriptors,
    preprocess,
)
from cyberloc_ros.mapstore import MapWriter
from cyberloc_ros.patch_alignment import (
    AlignmentConfig,
    WorkerPool,
    align_patches,
    align_patches_many,
    refine_track_observations,
)
from cyberloc_ros.retrieval import RetrievalDatabase, learn_vocabulary, vlad
from cyberloc_ros.session import SessionData
from cyberloc_ros.triangulation import (
    TrackFilter,
    Tracks,
    build_tracks,
    filter_tracks,
    refine_points,
    reprojection_errors,
    triangulate_dlt,
)
from cyberloc_ros.twoview import relative_pose, sampson_errors_px

__all__ = ["ALL_KINDS", "PRESETS", "MapBuildReport", "MappingConfig", "MappingError", "build_map"]

ALL_KINDS = ("sfm", "slam", "dense", "disparity")


class MappingError(ValueError):
    """A session that cannot be mapped (too few keyframes, no images) or a bad mapping config."""


@dataclass(frozen=True, kw_only=True)
class MappingConfig:
    """Every mapping setting, with defaults sized for this 2-core machine."""

    kinds: tuple[str, ...] = ALL_KINDS
    features: FeatureConfig = field(default_factory=FeatureConfig)
    vocabulary_size: int = 64
    pairs_per_frame: int = 10  # top-K retrieved database pairs per frame (the paper uses 40)
    sequential_pairs: int = 2  # also pair each keyframe with its next n keyframes
    pair_max_distance_m: float = 40.0  # known poses: retrieved pairs farther apart cannot overlap
    pair_max_angle_deg: float = 60.0
    epipolar_threshold_px: float = 2.0
    track_filter: TrackFilter = field(default_factory=TrackFilter)
    # Align every observation of a track with its first view before the final triangulation, and each
    # disparity keypoint in the right image (sub-pixel; preset "precise": 2-4x smaller point errors on the
    # synthetic scene, 2-4x longer builds, fewer points at night).
    refine_observations: bool = False
    alignment: AlignmentConfig = field(default_factory=AlignmentConfig)
    refined_max_reproj_px: float = 0.75  # aligned observations agree to a fraction of a pixel: a tighter final filter
    keep_unaligned: bool = False  # an observation whose alignment fails stays at its detection (else: dropped)
    # sfm and dense: look for every point in the database frames that do not observe it (guided matching),
    extend_tracks: bool = False  # (needs refine_observations)
    extend_max_scale: float = 2.5  # ... where it looks at most this much larger or smaller than in its first view,
    reject_unverified: bool = True  # and drop a point predicted in two or more of them but found in none
    slam_fb_threshold_px: float = 0.5  # KLT forward-backward consistency
    slam_merge_radius_px: float = 1.5  # a keyframe keypoint this close to a track joins it
    slam_max_tracks: int = 3000
    dense_grid_px: int = 4
    dense_snap_px: float = 0.5  # a flow end point this close to a grid node is a match
    dense_pairs_per_frame: int = 2
    dense_fb_threshold_px: float = 0.5
    dense_matcher_onnx: str | None = None  # pairwise ONNX matcher instead of optical flow
    stereo_onnx: str | None = None  # (1,1,H,W) x2 -> (1,1,H,W) disparity; SGBM otherwise
    stereo_num_disparities: int = 128
    stereo_lr_threshold_px: float = 1.0
    stereo_row_tolerance_px: float = 0.3  # rectified pair: an aligned patch must stay on its row
    max_depth_m: float = 80.0
    workers: int = 2  # processes for feature extraction and (refine_observations) patch alignment
    seed: int = 0
    progress: bool = True

    def __post_init__(self) -> None:
        bad = [k for k in self.kinds if k not in ALL_KINDS]
        if bad or not self.kinds:
            raise MappingError(f"unknown map kinds {bad or '(none)'}; choose from {', '.join(ALL_KINDS)}")
        if (self.pairs_per_frame < 1 or self.dense_grid_px < 2 or self.workers < 1 or self.extend_max_scale <= 1.0
                or self.refined_max_reproj_px <= 0.0):
            raise MappingError(f"invalid mapping config {self}")


PRESETS: dict[str, MappingConfig] = {
    "fast": MappingConfig(pairs_per_frame=5, features=FeatureConfig(max_keypoints=1000), dense_grid_px=6),
    "default": MappingConfig(),
    "precise": MappingConfig(refine_observations=True, extend_tracks=True),
    "accurate": MappingConfig(pairs_per_frame=40, features=FeatureConfig(max_keypoints=4000),
                              refine_observations=True, extend_tracks=True),
}


@dataclass
class MapBuildReport:
    """What a map build produced: per-kind point counts and per-step wall times (s)."""

    map_dir: Path
    frames: int
    counts: dict[str, int] = field(default_factory=dict)
    timings_s: dict[str, float] = field(default_factory=dict)


def _progress(it: Any, desc: str, cfg: MappingConfig, total: int | None = None) -> Any:
    if not cfg.progress:
        return it
    from tqdm import tqdm

    return tqdm(it, desc=desc, total=total, leave=False, unit="it")


# ---------------------------------------------------------------------------- parallel features

_WORKER: dict[str, Any] = {}


def _init_feature_worker(fcfg: FeatureConfig) -> None:
    cv2.setNumThreads(1)
    _WORKER["extractor"] = make_extractor(fcfg)
    _WORKER["pre"] = fcfg.preprocess


def _extract_one(image: np.ndarray) -> Features:
    return _WORKER["extractor"].extract(preprocess(image, _WORKER["pre"]))


def extract_all(images: list[np.ndarray], fcfg: FeatureConfig, workers: int,
                wrap: Callable[[Any, int], Any] = lambda it, n: it) -> list[Features]:
    """Local features of many images, in a process pool when workers > 1 (order kept)."""
    if workers <= 1 or len(images) < 8:
        _init_feature_worker(fcfg)
        return [_extract_one(im) for im in wrap(images, len(images))]
    import multiprocessing as mp

    # spawn, not fork: forking a process that already runs OpenCV/BLAS threads can deadlock the children.
    ctx = mp.get_context("spawn")
    with ctx.Pool(workers, initializer=_init_feature_worker, initargs=(fcfg,)) as pool:
        return list(wrap(pool.imap(_extract_one, images, chunksize=4), len(images)))


# ---------------------------------------------------------------------------- helpers


def _stack_features(feats: list[Features], dtype: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    offsets = np.concatenate([[0], np.cumsum([len(f) for f in feats])]).astype(np.int64)
    uv = np.concatenate([f.keypoints for f in feats]).astype(np.float32) if feats else np.zeros((0, 2), np.float32)
    desc = np.concatenate([f.descriptors for f in feats]) if feats else np.zeros((0, 128), np.float32)
    if dtype == "uint8":
        desc = np.clip(np.rint(desc * 255.0), 0, 255).astype(np.uint8)
    else:
        desc = desc.astype(np.float16)
    return offsets, uv, desc


def _select_pairs(db: RetrievalDatabase, poses: np.ndarray, cfg: MappingConfig) -> np.ndarray:
    """Retrieved top-K pairs plus sequential neighbours, filtered by the known poses; (E, 2), i < j."""
    pairs: set[tuple[int, int]] = set()
    n = len(poses)
    centers = poses[:, :3, 3]
    axes = poses[:, :3, 2]
    for i in range(n):
        idx, _ = db.search(db.descriptors[i], cfg.pairs_per_frame + 1)
        cand = [int(j) for j in idx if j != i] + list(range(i + 1, min(n, i + 1 + cfg.sequential_pairs)))
        for j in cand:
            d = np.linalg.norm(centers[i] - centers[j])
            ang = np.degrees(np.arccos(np.clip(axes[i] @ axes[j], -1, 1)))
            if d <= cfg.pair_max_distance_m and ang <= cfg.pair_max_angle_deg:
                pairs.add((min(i, j), max(i, j)))
    return np.array(sorted(pairs), np.int64).reshape(-1, 2)


def _triangulate(poses: np.ndarray, K: np.ndarray, tracks: Tracks, cfg: MappingConfig,  # noqa: N803
                 min_views: int, image_of: Callable[[int], np.ndarray] | None = None, extend: bool = False,
                 pool: WorkerPool | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """DLT, coarse filter, patch alignment, DLT + structure-only BA, track extension, filter.

    With `extend`, every point is also looked for (by patch alignment) in the frames of `poses`
    that do not observe it; `pool` runs the alignments in worker processes. Returns (points (P,3),
    point_of_track (T,) or -1, views (P,), kept observations (M,) bool).
    """
    flt = replace(cfg.track_filter, min_observations=min_views, max_depth_m=cfg.max_depth_m)
    if tracks.num_points == 0:
        return np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0, np.int32), np.zeros(0, bool)
    obs_point, obs_frame, obs_uv = tracks.obs_point, tracks.obs_frame, tracks.obs_uv
    x = triangulate_dlt(poses, K, obs_point, obs_frame, obs_uv, tracks.num_points)
    keep_p, keep_o = filter_tracks(poses, K, x, obs_point, obs_frame, obs_uv,
                                   replace(flt, max_reproj_px=4 * flt.max_reproj_px))
    aligned = np.zeros(len(obs_uv), bool)
    refine = cfg.refine_observations and image_of is not None
    if refine:
        o = np.flatnonzero(keep_o)
        _, z = reprojection_errors(poses, K, np.where(keep_p[:, None], x, 0.0), obs_point[o], obs_frame[o], obs_uv[o])
        uv_ref, ok = refine_track_observations(image_of, obs_point[o], obs_frame[o], obs_uv[o], z, cfg.alignment,
                                               pool=pool)
        obs_uv = obs_uv.copy()
        obs_uv[o] = uv_ref
        aligned[o[ok]] = True
        if not cfg.keep_unaligned:
            keep_o[o[~ok]] = False
        x = triangulate_dlt(poses, K, obs_point[keep_o], obs_frame[keep_o], obs_uv[keep_o], tracks.num_points)
    o = np.flatnonzero(keep_o)
    x = np.where(np.isfinite(x), x, 0.0)
    if refine:
        x, gate = _refine_and_gate(poses, K, x, obs_point[o], obs_frame[o], obs_uv[o], aligned[o], cfg)
        o = o[gate]
    else:
        x = refine_points(poses, K, x, obs_point[o], obs_frame[o], obs_uv[o])
    m_p, m_f, m_uv = obs_point[o], obs_frame[o], obs_uv[o]
    unverified = np.zeros(tracks.num_points, bool)
    if refine and extend and cfg.extend_tracks:
        keep_p, _ = filter_tracks(poses, K, x, m_p, m_f, m_uv, flt)
        new_p, new_f, new_uv, predicted = _extend_tracks(poses, K, x, keep_p, m_p, m_f, m_uv, image_of, cfg, pool)
        verified = np.bincount(new_p, minlength=tracks.num_points)
        unverified = keep_p & (predicted >= 2) & (verified == 0)
        m_p, m_f, m_uv = np.concatenate([m_p, new_p]), np.concatenate([m_f, new_f]), np.concatenate([m_uv, new_uv])
        x, gate = _refine_and_gate(poses, K, x, m_p, m_f, m_uv,
                                   np.concatenate([aligned[o], np.ones(len(new_p), bool)]), cfg)
        m_p, m_f, m_uv = m_p[gate], m_f[gate], m_uv[gate]
        gate_orig = gate[:len(o)]
        o = o[gate_orig]
    keep_p, keep_o2 = filter_tracks(poses, K, x, m_p, m_f, m_uv, flt)
    if cfg.reject_unverified:
        keep_p &= ~unverified
        keep_o2 &= keep_p[m_p]
    point_of_track = np.full(tracks.num_points, -1, np.int64)
    point_of_track[keep_p] = np.arange(int(keep_p.sum()))
    views = np.bincount(m_p[keep_o2], minlength=tracks.num_points)[keep_p].astype(np.int32)
    kept = np.zeros(len(tracks.obs_point), bool)
    kept[o[keep_o2[:len(o)]]] = True
    return x[keep_p], point_of_track, views, kept


def _refine_and_gate(poses: np.ndarray, K: np.ndarray, x: np.ndarray, obs_point: np.ndarray,  # noqa: N803
                     obs_frame: np.ndarray, obs_uv: np.ndarray, aligned: np.ndarray, cfg: MappingConfig
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Structure-only BA, then drop aligned observations beyond `refined_max_reproj_px` and refine again.

    Aligned observations agree to a fraction of a pixel, so they are held to a tighter bound than
    detections. Returns (points (P, 3), kept observations (M,) bool).
    """
    x = refine_points(poses, K, x, obs_point, obs_frame, obs_uv)
    err, _ = reprojection_errors(poses, K, np.where(np.isfinite(x), x, 0.0), obs_point, obs_frame, obs_uv)
    gate = ~(aligned & (err > cfg.refined_max_reproj_px))
    x = refine_points(poses, K, np.where(np.isfinite(x), x, 0.0), obs_point[gate], obs_frame[gate], obs_uv[gate])
    return x, gate


def _extend_tracks(poses: np.ndarray, K: np.ndarray, x: np.ndarray, point_ok: np.ndarray,  # noqa: N803
                   obs_point: np.ndarray, obs_frame: np.ndarray, obs_uv: np.ndarray,
                   image_of: Callable[[int], np.ndarray], cfg: MappingConfig, pool: WorkerPool | None = None
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Guided matching: each point's first observation patch-aligned at its projection in every frame without one.

    Only frames near the first view (distance, viewing angle, scale change) where the point projects
    inside the image, above the hood, are tried. Returns the found observations (obs_point (K,),
    obs_frame (K,), obs_uv (K, 2)) and per point (P,) how many frames were tried.
    """
    num = len(x)
    predicted = np.zeros(num, np.int64)
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2)), predicted)
    pts = np.flatnonzero(point_ok)
    if len(pts) == 0:
        return empty
    first = np.full(num, -1, np.int64)
    first[obs_point[::-1]] = np.arange(len(obs_point))[::-1]
    ref = first[pts]
    ref_frame = obs_frame[ref]
    n_frames = len(poses)
    observed = np.unique(obs_point * n_frames + obs_frame)
    img0 = image_of(int(ref_frame[0]))
    h, w = img0.shape
    margin = cfg.alignment.half_size_px + 2
    bottom = h - cfg.features.preprocess.hood_rows - margin
    centers, axes = poses[:, :3, 3], poses[:, :3, 2]
    cam_from_world = np.linalg.inv(poses)
    z_ref = np.einsum("ij,ij->i", cam_from_world[ref_frame, 2, :3], x[pts]) + cam_from_world[ref_frame, 2, 3]
    cos_max = np.cos(np.radians(cfg.pair_max_angle_deg))
    # Frame pairs near enough to overlap (as in pair selection), then per frame only the points whose first
    # view is near it are projected; the observed (point, frame) keys are sorted, so a lookup is a search.
    near = ((np.linalg.norm(centers[:, None] - centers[None], axis=2) <= cfg.pair_max_distance_m)
            & (axes @ axes.T >= cos_max))
    c_p, c_f, c_uv, c_scale = [], [], [], []
    for f in range(n_frames):
        sel = np.flatnonzero(near[ref_frame, f])
        pc = x[pts[sel]] @ cam_from_world[f, :3, :3].T + cam_from_world[f, :3, 3]
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.c_[K[0, 0] * pc[:, 0] / z + K[0, 2], K[1, 1] * pc[:, 1] / z + K[1, 2]]
            scale = z_ref[sel] / z
        cand = np.flatnonzero((z >= cfg.track_filter.min_depth_m) & (z <= cfg.max_depth_m)
                              & (uv[:, 0] >= margin) & (uv[:, 0] < w - margin) & (uv[:, 1] >= margin)
                              & (uv[:, 1] < bottom) & (scale > 1 / cfg.extend_max_scale)
                              & (scale < cfg.extend_max_scale))
        keys = pts[sel[cand]] * n_frames + f
        at = np.minimum(np.searchsorted(observed, keys), len(observed) - 1)
        cand = cand[observed[at] != keys]
        c_p.append(pts[sel[cand]])
        c_f.append(np.full(len(cand), f, np.int64))
        c_uv.append(uv[cand])
        c_scale.append(scale[cand])
    cp, cf, cuv, cs = (np.concatenate(a) for a in (c_p, c_f, c_uv, c_scale))
    np.add.at(predicted, cp, 1)
    out_uv, found = align_patches_many(image_of, obs_frame[first[cp]], cf, obs_uv[first[cp]], cuv, cs, cfg.alignment,
                                       pool=pool)
    return cp[found], cf[found], out_uv[found], predicted


def _kp_point_from_tracks(tracks: Tracks, point_of_track: np.ndarray, offsets: np.ndarray, kept: np.ndarray,
                          frame_subset: np.ndarray | None = None) -> np.ndarray:
    """Per-keypoint point id (N,) for the keypoint sets indexed by `offsets`: only observations kept by the filter."""
    kp_point = np.full(int(offsets[-1]), -1, np.int32)
    pid = point_of_track[tracks.obs_point]
    ok = (pid >= 0) & kept
    frames = tracks.obs_frame[ok] if frame_subset is None else frame_subset[tracks.obs_frame[ok]]
    sel = frames >= 0
    kp_point[offsets[frames[sel]] + tracks.obs_kp[ok][sel]] = pid[ok][sel]
    return kp_point


# ---------------------------------------------------------------------------- the four kinds


def _build_sfm(poses: np.ndarray, K: np.ndarray, feats: list[Features], pairs: np.ndarray,  # noqa: N803
               cfg: MappingConfig, offsets: np.ndarray, images: list[np.ndarray], pool: WorkerPool | None = None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    matches = []
    for a, b in _progress(pairs, "sfm: match pairs", cfg):
        m = match_descriptors(feats[a].descriptors, feats[b].descriptors, cfg.features.match_ratio)
        if len(m):
            rel = relative_pose(poses[a], poses[b])
            err = sampson_errors_px(rel, feats[a].keypoints[m[:, 0]], feats[b].keypoints[m[:, 1]], K, K)
            m = m[err < cfg.epipolar_threshold_px]  # epipolar pruning with the known poses
        matches.append(m)
    tracks = build_tracks(np.diff(offsets), pairs, matches, [f.keypoints for f in feats])
    pts, pot, views, kept = _triangulate(poses, K, tracks, cfg, min_views=2, image_of=images.__getitem__,
                                         extend=True, pool=pool)
    return pts, _kp_point_from_tracks(tracks, pot, offsets, kept), views


def _build_slam(session: SessionData, key_ns: np.ndarray, feats: list[Features], offsets: np.ndarray,
                K: np.ndarray, cfg: MappingConfig, pool: WorkerPool | None = None  # noqa: N803
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sequential KLT tracking over every frame; keyframe keypoints seed and join tracks."""
    from scipy.spatial import cKDTree

    all_poses = session.interpolated_ground_truth()
    frames = [int(ns) for ns in session.frame_ns if int(ns) in all_poses]
    frame_index = {ns: i for i, ns in enumerate(frames)}
    key_index = {int(ns): i for i, ns in enumerate(key_ns)}
    poses = np.stack([all_poses[ns] for ns in frames])
    obs_t, obs_f, obs_uv, obs_key_kp = [], [], [], []  # track id, frame, uv, keyframe kp (global) or -1
    active_uv = np.zeros((0, 2), np.float32)
    active_id = np.zeros(0, np.int64)
    next_id = 0
    prev_img = None
    lk = {"winSize": (21, 21), "maxLevel": 3,
          "criteria": (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)}
    for ns in _progress(frames, "slam: track", cfg):
        img = preprocess(session.images0[ns], cfg.features.preprocess).local
        scale = img.shape[1] / session.images0[ns].shape[1]
        f = frame_index[ns]
        if prev_img is not None and len(active_uv):
            p0 = (active_uv * scale).reshape(-1, 1, 2)
            p1, st, _ = cv2.calcOpticalFlowPyrLK(prev_img, img, p0, None, **lk)
            p0r, st2, _ = cv2.calcOpticalFlowPyrLK(img, prev_img, p1, None, **lk)
            fb = np.linalg.norm((p0r - p0).reshape(-1, 2), axis=1) / scale
            h, w = session.images0[ns].shape
            uv = p1.reshape(-1, 2) / scale
            ok = ((st.ravel() == 1) & (st2.ravel() == 1) & (fb < cfg.slam_fb_threshold_px)
                  & (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] < w) & (uv[:, 1] < h - cfg.features.preprocess.hood_rows))
            active_uv, active_id = uv[ok].astype(np.float32), active_id[ok]
            obs_t.append(active_id)
            obs_f.append(np.full(len(active_id), f))
            obs_uv.append(active_uv.copy())
            obs_key_kp.append(np.full(len(active_id), -1))
        if ns in key_index:
            k = key_index[ns]
            kp = feats[k].keypoints
            gidx = offsets[k] + np.arange(len(kp))
            joined = np.full(len(kp), -1, np.int64)
            nn = np.full(len(kp), -1, np.int64)
            if len(active_uv) and len(kp):
                dist, near = cKDTree(active_uv).query(kp, distance_upper_bound=2 * cfg.slam_merge_radius_px)
                close = np.flatnonzero(np.isfinite(dist))
                near = near[close]
                dist = np.linalg.norm(kp[close] - active_uv[near], axis=1)  # as float32, like the pixels
                within = dist < cfg.slam_merge_radius_px
                close, near, dist = close[within], near[within], dist[within]
                # One keypoint per track: the nearest wins.
                by_dist = np.argsort(dist, kind="stable")
                _, first = np.unique(near[by_dist], return_index=True)
                win = by_dist[first]
                nn[close[win]] = near[win]
                joined[close[win]] = active_id[near[win]]
            # The keyframe's observation of a joined track is its (detected) keypoint (the tracked
            # observations of this frame are the active tracks, in order).
            if obs_t and len(obs_t[-1]) and obs_f[-1][0] == f:
                j = np.flatnonzero(joined >= 0)
                obs_uv[-1][nn[j]] = kp[j]
                obs_key_kp[-1][nn[j]] = gidx[j]
            new = np.flatnonzero(joined < 0)
            room = max(0, cfg.slam_max_tracks - len(active_id))
            new = new[:room]
            ids = np.arange(next_id, next_id + len(new))
            next_id += len(new)
            obs_t.append(ids)
            obs_f.append(np.full(len(new), f))
            obs_uv.append(kp[new].astype(np.float32))
            obs_key_kp.append(gidx[new])
            active_uv = np.concatenate([active_uv, kp[new].astype(np.float32)])
            active_id = np.concatenate([active_id, ids])
        prev_img = img
    if not obs_t:
        return np.zeros((0, 3)), np.full(int(offsets[-1]), -1, np.int32), np.zeros(0, np.int32)
    t = np.concatenate(obs_t)
    tracks = Tracks(obs_point=t, obs_frame=np.concatenate(obs_f).astype(np.int64), obs_kp=np.zeros(len(t), np.int64),
                    obs_uv=np.concatenate(obs_uv).astype(np.float64), num_points=next_id)
    pts, pot, views, kept = _triangulate(poses, K, tracks, cfg, min_views=3,
                                         image_of=lambda i: session.images0[frames[i]], pool=pool)
    key_kp = np.concatenate(obs_key_kp)
    kp_point = np.full(int(offsets[-1]), -1, np.int32)
    has = (key_kp >= 0) & (pot[t] >= 0) & kept
    kp_point[key_kp[has]] = pot[t[has]]
    return pts, kp_point, views


def _dense_flow_matches(img_a: np.ndarray, img_b: np.ndarray, cfg: MappingConfig, mask_rows: int
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Grid-node matches a -> b by DIS optical flow with a forward-backward check, snapped to b's grid.

    Returns grid node indices (M,) in a and in b (row-major over the grid)."""
    g = cfg.dense_grid_px
    h, w = img_a.shape
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    fwd = dis.calc(img_a, img_b, None)
    bwd = dis.calc(img_b, img_a, None)
    gy, gx = np.mgrid[g // 2:h - mask_rows:g, g // 2:w:g]
    xa = np.stack([gx.ravel(), gy.ravel()], axis=1).astype(np.float32)
    flow = fwd[xa[:, 1].astype(int), xa[:, 0].astype(int)]
    xb = xa + flow
    inside = (xb[:, 0] >= 0) & (xb[:, 1] >= 0) & (xb[:, 0] <= w - 1) & (xb[:, 1] <= h - 1 - mask_rows)
    back = cv2.remap(bwd, np.clip(xb[:, 0], 0, w - 1).reshape(-1, 1), np.clip(xb[:, 1], 0, h - 1).reshape(-1, 1),
                     cv2.INTER_LINEAR).reshape(-1, 2)
    fb = np.linalg.norm(xb + back - xa, axis=1)
    # Patch2Pix-style quantisation: a match counts only where it lands on one of b's grid nodes.
    nb = np.rint((xb - g // 2) / g)
    snapped = nb * g + g // 2
    near = np.all(np.abs(xb - snapped) <= cfg.dense_snap_px, axis=1)
    ok = inside & (fb < cfg.dense_fb_threshold_px) & near
    cols = len(range(g // 2, w, g))
    node_a = np.flatnonzero(ok)
    rows_a = node_a // gx.shape[1]
    cols_a = node_a % gx.shape[1]
    ia = rows_a * cols + cols_a
    ib = nb[ok, 1].astype(np.int64) * cols + nb[ok, 0].astype(np.int64)
    return ia.astype(np.int64), ib


def _build_dense(images: list[np.ndarray], poses: np.ndarray, K: np.ndarray, pairs: np.ndarray,  # noqa: N803
                 cfg: MappingConfig, pool: WorkerPool | None = None
                 ) -> tuple[list[Features], np.ndarray, np.ndarray, np.ndarray]:
    """Grid keypoints matched by a dense matcher over near pairs, triangulated; keypoints get RootSIFT."""
    g = cfg.dense_grid_px
    h, w = images[0].shape
    hood = cfg.features.preprocess.hood_rows
    cols = len(range(g // 2, w, g))
    rows = len(range(g // 2, h, g))
    node_uv = np.stack(np.meshgrid(np.arange(cols) * g + g // 2, np.arange(rows) * g + g // 2), axis=-1).reshape(-1, 2)
    near_pairs = [p for p in pairs if p[1] - p[0] <= cfg.dense_pairs_per_frame]
    matcher = None
    if cfg.dense_matcher_onnx:
        matcher = OnnxPairMatcher(cfg.dense_matcher_onnx)
    pre = [preprocess(im, cfg.features.preprocess).local for im in images]
    pair_list, match_list = [], []
    # Optical flow is single-threaded per pair: with a pool, the pairs' flows run in its workers (in order).
    flows = (pool.map_ordered(_dense_flow_matches, ((pre[a], pre[b], cfg, hood) for a, b in near_pairs))
             if matcher is None and pool is not None else None)
    for a, b in _progress(near_pairs, "dense: match pairs", cfg):
        if matcher is not None:
            res = matcher.match(images[a], images[b])
            ua = np.rint((res.uv_a - g // 2) / g)
            ub = np.rint((res.uv_b - g // 2) / g)
            ok = (np.all(np.abs(res.uv_b - (ub * g + g // 2)) <= cfg.dense_snap_px * 2, axis=1)
                  & (ua[:, 0] < cols) & (ua[:, 1] < rows) & (ub[:, 0] < cols) & (ub[:, 1] < rows))
            ia = (ua[ok, 1] * cols + ua[ok, 0]).astype(np.int64)
            ib = (ub[ok, 1] * cols + ub[ok, 0]).astype(np.int64)
        else:
            ia, ib = next(flows) if flows is not None else _dense_flow_matches(pre[a], pre[b], cfg, hood)
        if len(ia):
            rel = relative_pose(poses[a], poses[b])
            err = sampson_errors_px(rel, node_uv[ia].astype(np.float64), node_uv[ib].astype(np.float64), K, K)
            keep = err < cfg.epipolar_threshold_px
            ia, ib = ia[keep], ib[keep]
        pair_list.append((a, b))
        match_list.append(np.stack([ia, ib], axis=1))
    n_nodes = rows * cols
    tracks = build_tracks(np.full(len(images), n_nodes), np.array(pair_list, np.int64).reshape(-1, 2), match_list,
                          [node_uv.astype(np.float64)] * len(images))
    pts, pot, views, kept = _triangulate(poses, K, tracks, cfg, min_views=2, image_of=images.__getitem__,
                                         extend=True, pool=pool)
    # Keep only grid nodes that carry a point; describe them with upright RootSIFT.
    used_nodes: list[np.ndarray] = [np.zeros(0, np.int64)] * len(images)
    node_point: list[np.ndarray] = [np.zeros(0, np.int32)] * len(images)
    pid = pot[tracks.obs_point]
    ok = (pid >= 0) & kept
    for f in range(len(images)):
        sel = ok & (tracks.obs_frame == f)
        used_nodes[f] = tracks.obs_kp[sel]
        node_point[f] = pid[sel].astype(np.int32)
    sift = RootSiftExtractor(upright=True)
    feats: list[Features] = []
    kp_points: list[np.ndarray] = []
    for f in _progress(range(len(images)), "dense: describe", cfg):
        uv = node_uv[used_nodes[f]].astype(np.float32)
        kps = [cv2.KeyPoint(float(u), float(v), 12.0, 0.0) for u, v in uv]
        ft = sift.describe(pre[f], kps) if kps else sift.describe(pre[f], [])
        # SIFT may drop keypoints near the border: re-associate by position.
        lookup = {(round(float(u), 1), round(float(v), 1)): int(p) for (u, v), p in zip(uv, node_point[f])}
        pts_of_kp = np.array([lookup.get((round(float(u), 1), round(float(v), 1)), -1) for u, v in ft.keypoints],
                             np.int32)
        feats.append(ft)
        kp_points.append(pts_of_kp)
    kp_point = np.concatenate(kp_points) if kp_points else np.zeros(0, np.int32)
    return feats, pts, kp_point, views


def _stereo_depth(img0: np.ndarray, img1: np.ndarray, cfg: MappingConfig, stereo_model: Any) -> np.ndarray:
    """Disparity (px, NaN invalid) of a rectified pair: SGBM with a left-right check, or an ONNX model."""
    if stereo_model is not None:
        x0 = img0.astype(np.float32)[None, None] / 255.0
        x1 = img1.astype(np.float32)[None, None] / 255.0
        names = [i.name for i in stereo_model.inputs]
        out = np.asarray(next(iter(stereo_model.run({names[0]: x0, names[1]: x1}).values())), np.float32)
        disp = out.reshape(img0.shape)
        return np.where(disp > 0.5, disp, np.nan)
    nd = cfg.stereo_num_disparities
    bs = 5
    sgbm = cv2.StereoSGBM_create(minDisparity=0, numDisparities=nd, blockSize=bs, P1=8 * bs * bs, P2=32 * bs * bs,
                                 disp12MaxDiff=-1, uniquenessRatio=10, speckleWindowSize=100, speckleRange=2,
                                 mode=cv2.STEREO_SGBM_MODE_SGBM)
    left = sgbm.compute(img0, img1).astype(np.float32) / 16.0
    # Right view by mirroring: disparity of the flipped pair (right image as the reference).
    right = sgbm.compute(img1[:, ::-1].copy(), img0[:, ::-1].copy()).astype(np.float32)[:, ::-1] / 16.0
    h, w = left.shape
    xs = np.arange(w)[None, :] - left
    xi = np.clip(np.rint(xs).astype(int), 0, w - 1)
    lr = np.abs(left - right[np.arange(h)[:, None], xi])
    valid = (left > 0.5) & (lr <= cfg.stereo_lr_threshold_px) & (xs >= 0)
    return np.where(valid, left, np.nan)


def _refine_disparity(img0: np.ndarray, img1: np.ndarray, uv: np.ndarray, disparity: np.ndarray,
                      cfg: MappingConfig) -> np.ndarray:
    """Sub-pixel disparity (N,) at keypoints `uv` (N, 2): each left patch aligned in the right image.

    Starts from the stereo matcher's disparity; an alignment that fails, leaves the row, or moves
    farther than one pixel from that disparity marks the keypoint invalid (NaN).
    """
    out = np.full(len(uv), np.nan)
    fin = np.flatnonzero(np.isfinite(disparity))
    if len(fin) == 0:
        return out
    uv0 = np.asarray(uv, np.float64)[fin]
    init = uv0 - np.c_[disparity[fin], np.zeros(len(fin))]
    uv1, ok = align_patches(img0, img1, uv0, init, config=cfg.alignment)
    refined = uv0[:, 0] - uv1[:, 0]
    ok &= (np.abs(uv1[:, 1] - uv0[:, 1]) <= cfg.stereo_row_tolerance_px) & (np.abs(refined - disparity[fin]) <= 1.0)
    out[fin[ok]] = refined[ok]
    return out


def _keypoint_disparity(img0: np.ndarray, img1: np.ndarray, uv: np.ndarray, cfg: MappingConfig,
                        stereo_model: Any = None) -> np.ndarray:
    """Disparity (N,) at keypoints `uv` (N, 2) of a rectified pair: bilinear where the 2x2 neighbourhood
    agrees, then (refine_observations) patch-aligned in the right image; NaN where invalid."""
    disp = _stereo_depth(img0, img1, cfg, stereo_model)
    x0 = np.floor(uv[:, 0]).astype(int)
    y0 = np.floor(uv[:, 1]).astype(int)
    h, w = disp.shape
    inb = (x0 >= 0) & (y0 >= 0) & (x0 < w - 1) & (y0 < h - 1)
    d = np.full(len(uv), np.nan)
    if inb.any():
        xa, ya = x0[inb], y0[inb]
        ax, ay = uv[inb, 0] - xa, uv[inb, 1] - ya
        q = np.stack([disp[ya, xa], disp[ya, xa + 1], disp[ya + 1, xa], disp[ya + 1, xa + 1]], axis=1)
        # Only where the 2x2 neighbourhood agrees (no interpolation across depth edges).
        finite = np.all(np.isfinite(q), axis=1)
        qf = np.where(finite[:, None], q, 0.0)
        ok = finite & (qf.max(axis=1) - qf.min(axis=1) < 1.0)
        wts = np.stack([(1 - ax) * (1 - ay), ax * (1 - ay), (1 - ax) * ay, ax * ay], axis=1)
        val = np.where(ok, (np.nan_to_num(q) * wts).sum(axis=1), np.nan)
        d[inb] = val
    if cfg.refine_observations:
        d = _refine_disparity(img0, img1, uv, d, cfg)
    return d


def _build_disparity(session: SessionData, key_ns: np.ndarray, poses: np.ndarray, feats: list[Features],
                     cfg: MappingConfig, pool: WorkerPool | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A 3D point for every database keypoint with a valid stereo disparity (bilinear, consistent)."""
    rig = session.rig
    fx, cx, cy, fy = rig.cam0.fx, rig.cam0.cx, rig.cam0.cy, rig.cam0.fy
    baseline = rig.baseline_m
    model = _OnnxModel(cfg.stereo_onnx, "stereo") if cfg.stereo_onnx else None
    pts_list, kp_list = [], []
    count = 0
    args = ((session.images0[int(ns)], session.images1[int(ns)], feats[k].keypoints, cfg)
            for k, ns in enumerate(key_ns))
    # SGBM is single-threaded: with a pool (and no ONNX model), the keyframes run in its workers (in order).
    disparities = (pool.map_ordered(_keypoint_disparity, args) if pool is not None and model is None
                   else (_keypoint_disparity(*a, model) for a in args))
    for k, d in enumerate(_progress(disparities, "disparity: stereo", cfg, total=len(key_ns))):
        uv = feats[k].keypoints
        z = fx * baseline / d
        valid = np.isfinite(z) & (z > 0) & (z <= cfg.max_depth_m)
        pc = np.stack([(uv[valid, 0] - cx) / fx * z[valid], (uv[valid, 1] - cy) / fy * z[valid], z[valid]], axis=1)
        pw = pc @ poses[k][:3, :3].T + poses[k][:3, 3]
        kp = np.full(len(uv), -1, np.int32)
        kp[valid] = np.arange(count, count + int(valid.sum()))
        count += int(valid.sum())
        pts_list.append(pw)
        kp_list.append(kp)
    pts = np.concatenate(pts_list) if pts_list else np.zeros((0, 3))
    return pts, np.concatenate(kp_list) if kp_list else np.zeros(0, np.int32), np.ones(len(pts), np.int32)


# ---------------------------------------------------------------------------- entry point


def build_map(session: SessionData, out_dir: Path | str, config: MappingConfig | None = None, *,
              overwrite: bool = False) -> MapBuildReport:
    """Build the retrieval database and the configured map kinds of one reference session."""
    cfg = config or MappingConfig()
    if not session.has_ground_truth or session.anchor is None:
        raise MappingError(f"session {session.name} (bag {session.bag_path}) has no ground-truth poses on "
                           "/ground_truth/pose (a query without GNSS, or loaded with ground_truth=False); a map needs "
                           "them: build maps from bags converted from recordings whose GNSSPoses.txt has poses, and "
                           "localize this bag against them with `cyberloc localize`")
    if session.rig is None:
        raise MappingError(f"session {session.name} (bag {session.bag_path}) was loaded without camera_info; "
                           "a map needs the stereo images and their camera_info")
    key_ns = session.keyframes
    if len(key_ns) < 2:
        raise MappingError(f"session {session.name}: {len(key_ns)} keyframes with images and ground truth; "
                           "a map needs at least 2 (is this a query bag without ground truth?)")
    rig = session.rig
    K = rig.cam0.K  # noqa: N806
    poses = np.stack([session.map_from_cam0_gt[int(ns)] for ns in key_ns])
    images = [session.images0[int(ns)] for ns in key_ns]
    report = MapBuildReport(map_dir=Path(out_dir), frames=len(key_ns))
    writer = MapWriter(out_dir, overwrite=overwrite)
    writer.add("frames/frame_ns", key_ns)
    writer.add("frames/map_from_cam0", poses)

    t0 = time.perf_counter()
    feats = extract_all(images, cfg.features, cfg.workers,
                        lambda it, n: _progress(it, "features", cfg, total=n))
    report.timings_s["features"] = time.perf_counter() - t0
    desc_dtype = "uint8" if cfg.features.extractor == "rootsift" else "float16"
    offsets, uv, desc = _stack_features(feats, desc_dtype)
    writer.add("features/offsets", offsets)
    writer.add("features/uv", uv)
    writer.add("features/desc", desc)

    t0 = time.perf_counter()
    all_desc = np.concatenate([f.descriptors for f in feats])
    vocab = learn_vocabulary(all_desc, k=min(cfg.vocabulary_size, max(2, len(all_desc) // 20)), seed=cfg.seed)
    gdesc = np.stack([vlad(f.descriptors, vocab) for f in feats])
    db = RetrievalDatabase(gdesc, key_ns)
    writer.add("retrieval/vocabulary", vocab.centroids)
    writer.add("retrieval/descriptors", gdesc)
    report.timings_s["retrieval"] = time.perf_counter() - t0
    pairs = _select_pairs(db, poses, cfg)
    report.counts["pairs"] = len(pairs)

    # One pool of workers for the whole build, started on first use (each start costs about a second per worker).
    with contextlib.ExitStack() as stack:
        pool = stack.enter_context(WorkerPool(cfg.workers)) if cfg.workers > 1 else None
        builders: dict[str, Callable[[], tuple[np.ndarray, np.ndarray, np.ndarray]]] = {
            "sfm": lambda: _build_sfm(poses, K, feats, pairs, cfg, offsets, images, pool),
            "slam": lambda: _build_slam(session, key_ns, feats, offsets, K, cfg, pool),
            "disparity": lambda: _build_disparity(session, key_ns, poses, feats, cfg, pool),
        }
        for kind in cfg.kinds:
            t0 = time.perf_counter()
            if kind == "dense":
                dfeats, pts, kp_point, views = _build_dense(images, poses, K, pairs, cfg, pool)
                d_off, d_uv, d_desc = _stack_features(dfeats, "uint8")
                writer.add("dense/offsets", d_off)
                writer.add("dense/uv", d_uv)
                writer.add("dense/desc", d_desc)
            else:
                pts, kp_point, views = builders[kind]()
            writer.add(f"{kind}/points", pts)
            writer.add(f"{kind}/kp_point", kp_point)
            writer.add(f"{kind}/point_views", views)
            report.counts[f"{kind}_points"] = len(pts)
            report.counts[f"{kind}_keypoints_with_point"] = int((kp_point >= 0).sum())
            report.timings_s[kind] = time.perf_counter() - t0
    report.counts["frames"] = len(key_ns)
    report.counts["keypoints"] = int(offsets[-1])
    writer.finish(session=session.name, anchor=session.anchor, rig=rig, kinds=cfg.kinds, counts=report.counts,
                  meta={"feature_extractor": cfg.features.extractor, "descriptor_dtype": desc_dtype,
                        "upright_descriptors": True, "dense_grid_px": cfg.dense_grid_px,
                        "source_bag": str(session.bag_path), "timings_s": report.timings_s})
    return report

