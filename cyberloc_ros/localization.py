"""Single-image localization of a query stereo frame against several reference maps.

The stages are functions, called in order by :func:`localize_frame` (and one by one by nodes):

1. :func:`extract_query_features`: RootSIFT (or the configured extractor) of cam0 and, for
   the generalized camera, cam1; the query's VLAD per map, from each map's own vocabulary.
2. :func:`retrieve`: top-K database frames per map by VLAD cosine similarity.
3. :func:`match_to_maps`: query keypoints against each retrieved frame's keypoints (ratio
   test + mutual check); a database keypoint's 3D point in each map kind (sfm, slam, dense,
   disparity) makes a 2D-3D correspondence, expressed in the caller's common frame.
4. :func:`solve_candidates`: per map, RANSAC-PnP per kind, removal of duplicates (one 3D point
   per query keypoint: the one with least reprojection error), then one more RANSAC-PnP on the
   kinds' merged inliers (report Sec. "Localization", Remark 2). Every map yields a
   :class:`~cyberloc_ros.records.Candidate`: a pose or an explicit failure reason.

:func:`localize_merged` is the report's "2D-3D merge" baseline: all maps' correspondences in
one solve. :func:`match_consecutive` gives the query k-1 -> k matches of the tracks topic.
:func:`localize_keyframe` runs stages 3 and 4 for a tracked mode's keyframe (guided by a prior
pose, or unguided map by map until one is solved).
"""
from __future__ import annotations

import time
from collections import OrderedDict
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from cyberloc_ros.camera import PinholeCamera, StereoRig
from cyberloc_ros.features import (
    FeatureConfig,
    Features,
    LocalFeatureExtractor,
    make_extractor,
    match_descriptor_groups,
    match_descriptor_groups_guided,
    match_descriptors,
    preprocess,
)
from cyberloc_ros.geometry import GeodeticAnchor, check_transform, invert_transform
from cyberloc_ros.mapstore import MapStore
from cyberloc_ros.pnp import (
    MIN_CORRESPONDENCES,
    PnPConfig,
    PnPResult,
    SolverError,
    camera_dict,
    rig_reprojection_errors_px,
    solve_generalized_pnp_ransac,
    solve_pnp_ransac,
)
from cyberloc_ros.records import Candidate, TwoViewMatches
from cyberloc_ros.retrieval import RetrievalDatabase, VladVocabulary, vlad

__all__ = [
    "KINDS",
    "MERGE_MODES",
    "PRESETS",
    "Correspondences",
    "KeyframeSolve",
    "LoadedMap",
    "LocalizationConfig",
    "LocalizationError",
    "MapRetrieval",
    "QueryFeatures",
    "QueryFrame",
    "extract_query_features",
    "keyframe_retrieval",
    "load_maps",
    "localize_frame",
    "localize_keyframe",
    "localize_merged",
    "make_query_features",
    "match_consecutive",
    "match_to_maps",
    "remove_duplicate_matches",
    "retrieve",
    "prior_gate",
    "solve_candidates",
    "solve_merged",
    "uses_cam1",
]

KINDS = ("sfm", "slam", "dense", "disparity")
MERGE_MODES = ("per_kind", "pooled")
# Which keypoint set of the map a kind's kp_point column is aligned with.
_KEYPOINT_SET = {"sfm": "features", "slam": "features", "disparity": "features", "dense": "dense"}


class LocalizationError(ValueError):
    """Localization inputs that do not fit together (maps, query images, descriptors, config)."""


@dataclass(frozen=True, kw_only=True)
class LocalizationConfig:
    """Every single-image localization setting (retrieval, matching, PnP, merging)."""

    top_k: int = 10  # retrieved database frames per map (the report uses 40)
    min_retrieval_similarity: float = 0.0  # frames at or below this VLAD cosine similarity are not used
    kinds: tuple[str, ...] = KINDS
    features: FeatureConfig = field(default_factory=FeatureConfig)
    match_ratio: float = 0.85  # Lowe's ratio test for query -> database matching
    mutual: bool = True
    match_points_only: bool = True  # match only database keypoints with a 3D point in some used kind
    pnp: PnPConfig = field(default_factory=PnPConfig)  # its min_inliers applies to every per-kind solve
    min_inliers: int = 15  # a map's final pose needs this many inliers
    use_stereo_generalized: bool = True  # also match cam1 and solve the rig as a generalized camera
    merge_mode: str = "per_kind"  # "per_kind": RANSAC per kind, dedupe, solve again; "pooled": one RANSAC
    consecutive_ratio: float = 0.85
    consecutive_epipolar_px: float | None = 2.0  # essential-matrix check of k-1 -> k matches; None = off
    # With a prior pose (a tracked keyframe): guided matching radius and PnP gate (px); None = not used.
    guided_radius_px: float | None = 20.0
    prior_gate_px: float | None = 30.0
    prior_top_k: int = 4  # of the retrieved frames, match the ones nearest the prior
    # A tracked keyframe without a prior (a drive's first, or after tracking and odometry were both lost)
    # matches only its most similar retrieved frames per map (None: all top_k): matching and PnP cost grows
    # with the frames matched, the best-map pose comes from the most similar frames anyway, and the first
    # keyframe result, which every pose of a drive's first seconds hangs on, comes back sooner.
    unguided_keyframe_top_k: int | None = 4
    # ... and tries its maps one at a time, in the order of their best retrieval similarity, until one is
    # solved with at least this many inliers (None: every map). Unguided, a less similar map (another season
    # seen from afar) seldom gives a usable pose, and a solved map with this many inliers is reliable, so the
    # first keyframe's result comes back without the other maps' matching and full RANSAC runs.
    unguided_keyframe_stop_inliers: int | None = 100
    # Tracked mode's keyframes also extract and match cam1 (generalized camera); False: cam0 only, about
    # half a keyframe's CPU, so a real-rate graph's keyframes come back sooner. Frames localized one by
    # one (no tracking) always use the rig.
    keyframe_stereo: bool = True

    def __post_init__(self) -> None:
        bad = [k for k in self.kinds if k not in KINDS]
        if bad or not self.kinds:
            raise LocalizationError(f"unknown map kinds {bad or '(none)'}; choose from {', '.join(KINDS)}")
        if self.merge_mode not in MERGE_MODES:
            raise LocalizationError(f"merge_mode={self.merge_mode!r}; expected one of {', '.join(MERGE_MODES)}")
        if self.top_k < 1 or not 0 < self.match_ratio <= 1 or not 0 < self.consecutive_ratio <= 1:
            raise LocalizationError(f"invalid localization config: top_k={self.top_k} must be >= 1 and the "
                                    f"ratios ({self.match_ratio}, {self.consecutive_ratio}) in (0, 1]")
        if self.unguided_keyframe_stop_inliers is not None and self.unguided_keyframe_stop_inliers < 1:
            raise LocalizationError(f"invalid unguided_keyframe_stop_inliers={self.unguided_keyframe_stop_inliers}: "
                                    "must be >= 1 (or None: every map)")
        if self.unguided_keyframe_top_k is not None and self.unguided_keyframe_top_k < 1:
            raise LocalizationError(f"invalid unguided_keyframe_top_k={self.unguided_keyframe_top_k}: must be >= 1 "
                                    "(or None: every retrieved frame)")
        if self.prior_top_k < 1 or any(v is not None and v <= 0 for v in (self.guided_radius_px, self.prior_gate_px)):
            raise LocalizationError(f"invalid prior settings: prior_top_k={self.prior_top_k} must be >= 1, "
                                    f"guided_radius_px={self.guided_radius_px} and prior_gate_px={self.prior_gate_px} "
                                    "> 0 (or None = off)")
        if self.min_inliers < MIN_CORRESPONDENCES:
            raise LocalizationError(f"min_inliers={self.min_inliers}; a pose needs at least {MIN_CORRESPONDENCES}")


PRESETS: dict[str, LocalizationConfig] = {
    "fast": LocalizationConfig(top_k=5, features=FeatureConfig(max_keypoints=1000), use_stereo_generalized=False,
                               pnp=PnPConfig(max_iterations=2_000, success_probability=0.999)),
    "default": LocalizationConfig(),
    "accurate": LocalizationConfig(top_k=40, features=FeatureConfig(max_keypoints=4000)),
}


# ---------------------------------------------------------------------------- maps


@dataclass(eq=False)
class LoadedMap:
    """A map store with its transform into the common frame and an LRU cache of decoded frame descriptors."""

    map_id: str
    store: MapStore
    common_from_map: np.ndarray
    cache_frames: int = 64
    _cache: OrderedDict = field(default_factory=OrderedDict, init=False, repr=False)
    _match_cache: OrderedDict = field(default_factory=OrderedDict, init=False, repr=False)
    _vocabulary: VladVocabulary | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        self.common_from_map = check_transform(self.common_from_map, f"map {self.map_id} common_from_map")
        for name in ("frames/frame_ns", "retrieval/vocabulary", "retrieval/descriptors"):
            if not self.store.has(name):
                raise LocalizationError(f"map {self.map_id} ({self.store.root}) has no {name!r}; rebuild it with "
                                        "`cyberloc map`")

    @property
    def kinds(self) -> tuple[str, ...]:
        """Map kinds stored in this map."""
        return tuple(k for k in self.store.kinds if k in KINDS)

    @property
    def num_frames(self) -> int:
        """Number of database frames."""
        return int(self.store.array("frames/frame_ns").shape[0])

    @property
    def vocabulary(self) -> VladVocabulary:
        """This map's VLAD vocabulary (small, read once)."""
        if self._vocabulary is None:
            self._vocabulary = VladVocabulary(np.array(self.store.array("retrieval/vocabulary"), np.float32))
        return self._vocabulary

    @property
    def database(self) -> RetrievalDatabase:
        """The retrieval database over the memory-mapped VLAD descriptors."""
        return RetrievalDatabase(self.store.array("retrieval/descriptors"), self.store.array("frames/frame_ns"))

    def kp_point(self, kind: str) -> np.ndarray:
        """Memory-mapped (N,) point index of each keypoint of `kind`'s keypoint set (-1 = none)."""
        return self.store.array(f"{kind}/kp_point")

    def points(self, kind: str) -> np.ndarray:
        """Memory-mapped (P, 3) points of `kind` in this map's ENU frame."""
        return self.store.array(f"{kind}/points")

    def frame_features(self, keypoint_set: str, row: int) -> tuple[np.ndarray, np.ndarray, int]:
        """(uv (n, 2), float32 descriptors (n, D), index of the first keypoint) of database frame `row`."""
        key = (keypoint_set, int(row))
        hit = self._cache.get(key)
        if hit is not None:
            self._cache.move_to_end(key)
            return hit
        offsets = self.store.array(f"{keypoint_set}/offsets")
        if not 0 <= row < len(offsets) - 1:
            raise LocalizationError(f"map {self.map_id}: frame row {row} outside 0..{len(offsets) - 2}")
        a, b = int(offsets[row]), int(offsets[row + 1])
        raw = self.store.array(f"{keypoint_set}/desc")[a:b]
        desc = raw.astype(np.float32) / 255.0 if raw.dtype == np.uint8 else raw.astype(np.float32)
        uv = np.array(self.store.array(f"{keypoint_set}/uv")[a:b], np.float64)
        entry = (uv, desc, a)
        self._cache[key] = entry
        if len(self._cache) > self.cache_frames:
            self._cache.popitem(last=False)
        return entry

    def frame_match_set(self, keypoint_set: str, row: int, kinds: tuple[str, ...],
                        points_only: bool) -> tuple[np.ndarray, np.ndarray]:
        """(float32 descriptors (n, D), keypoint indices (n,) into the set) of frame `row` worth matching:
        every keypoint, or (`points_only`) those with a 3D point in one of `kinds`."""
        key = (keypoint_set, int(row), kinds, bool(points_only))
        hit = self._match_cache.get(key)
        if hit is not None:
            self._match_cache.move_to_end(key)
            return hit
        _, desc, start = self.frame_features(keypoint_set, row)
        index = np.arange(start, start + len(desc), dtype=np.int64)
        if points_only and len(index):
            has = np.zeros(len(index), bool)
            for kind in kinds:
                has |= np.asarray(self.kp_point(kind)[start:start + len(desc)]) >= 0
            desc, index = np.ascontiguousarray(desc[has]), index[has]
        entry = (desc, index)
        self._match_cache[key] = entry
        if len(self._match_cache) > self.cache_frames:
            self._match_cache.popitem(last=False)
        return entry


def load_maps(map_dirs: Sequence[Path | str], common_anchor: GeodeticAnchor | None = None, *,
              cache_frames: int = 64, verify_checksums: bool = True) -> list[LoadedMap]:
    """Open maps and express each in the common frame (`common_anchor`, default: the first map's anchor)."""
    if not map_dirs:
        raise LocalizationError("no map directories given; pass at least one map built by `cyberloc map`")
    stores = [MapStore.open(d, verify_checksums=verify_checksums) for d in map_dirs]
    anchor = common_anchor or stores[0].anchor
    out: list[LoadedMap] = []
    seen: dict[str, int] = {}
    for store in stores:
        name = store.session
        seen[name] = seen.get(name, 0) + 1
        map_id = name if seen[name] == 1 else f"{name}#{seen[name]}"
        out.append(LoadedMap(map_id=map_id, store=store, common_from_map=store.map_from_this(anchor),
                             cache_frames=cache_frames))
    return out


# ---------------------------------------------------------------------------- query features


@dataclass(frozen=True, kw_only=True)
class QueryFrame:
    """A query stereo frame: image stamp (ns), rectified mono8 cam0 image and optional cam1 image."""

    stamp_ns: int
    image0: np.ndarray
    image1: np.ndarray | None = None

    def __post_init__(self) -> None:
        for name, img in (("image0", self.image0), ("image1", self.image1)):
            if img is None:
                continue
            a = np.asarray(img)
            if a.ndim != 2 or a.dtype != np.uint8 or a.size == 0:
                raise LocalizationError(f"query {self.stamp_ns} {name}: {a.shape=} {a.dtype=} but expected a "
                                        "non-empty (H, W) uint8 image")


@dataclass(frozen=True, kw_only=True)
class QueryFeatures:
    """Local features of the query's cam0 (and cam1) and its VLAD vector per map id."""

    stamp_ns: int
    cam0: Features
    cam1: Features | None = None
    vlad_by_map: Mapping[str, np.ndarray] = field(default_factory=dict, repr=False)
    timings_s: Mapping[str, float] = field(default_factory=dict)


def make_query_features(stamp_ns: int, cam0: Features, cam1: Features | None, maps: Sequence[LoadedMap], *,
                        timings_s: Mapping[str, float] | None = None, with_vlad: bool = True) -> QueryFeatures:
    """QueryFeatures from extracted local features: VLAD of cam0's descriptors in each map's vocabulary.

    `with_vlad` False: the descriptors are checked against every vocabulary but no VLAD is computed
    (a stage that matches against retrieval results computed elsewhere, as the matcher node, need not
    pay for it)."""
    t0 = time.perf_counter()
    vecs = {}
    for m in maps:
        voc = m.vocabulary
        d = cam0.descriptors
        if len(d) and d.shape[1] != voc.centroids.shape[1]:
            raise LocalizationError(f"query descriptors have {d.shape[1]} values, map {m.map_id}'s vocabulary "
                                    f"{voc.centroids.shape[1]}; localize with the extractor the map was built with")
        if with_vlad:
            vecs[m.map_id] = vlad(d, voc)
    timings = dict(timings_s or {})
    if with_vlad:
        timings["vlad"] = time.perf_counter() - t0
    return QueryFeatures(stamp_ns=int(stamp_ns), cam0=cam0, cam1=cam1, vlad_by_map=vecs, timings_s=timings)


def uses_cam1(config: LocalizationConfig, *, keyframe: bool = False) -> bool:
    """Whether a frame's cam1 is extracted and matched: the generalized camera, except for a tracked
    mode's keyframe with ``keyframe_stereo`` off."""
    return config.use_stereo_generalized and (config.keyframe_stereo or not keyframe)


def extract_query_features(query: QueryFrame, maps: Sequence[LoadedMap], config: LocalizationConfig, *,
                           extractor: LocalFeatureExtractor | None = None, keyframe: bool = False) -> QueryFeatures:
    """Pre-process and describe the query images (cam1 only for the generalized camera, see
    :func:`uses_cam1`; `keyframe`: a tracked mode's keyframe) and its VLADs."""
    ex = extractor or make_extractor(config.features)
    t0 = time.perf_counter()
    cam0 = ex.extract(preprocess(query.image0, config.features.preprocess))
    cam1 = None
    if uses_cam1(config, keyframe=keyframe) and query.image1 is not None:
        cam1 = ex.extract(preprocess(query.image1, config.features.preprocess))
    return make_query_features(query.stamp_ns, cam0, cam1, maps, timings_s={"features": time.perf_counter() - t0})


# ---------------------------------------------------------------------------- retrieval


@dataclass(frozen=True, kw_only=True)
class MapRetrieval:
    """One map's retrieved database frames (rows of frames/*), best first, and their similarities."""

    map_id: str
    rows: np.ndarray
    frame_ns: np.ndarray
    similarity: np.ndarray
    time_s: float = 0.0


def retrieve(query_features: QueryFeatures, maps: Sequence[LoadedMap], config: LocalizationConfig) -> list[MapRetrieval]:
    """Top-K database frames of every map by VLAD similarity (frames at or below the minimum dropped)."""
    out = []
    for m in maps:
        t0 = time.perf_counter()
        q = query_features.vlad_by_map.get(m.map_id)
        if q is None:
            raise LocalizationError(f"query {query_features.stamp_ns} has no VLAD for map {m.map_id}; build its "
                                    "features with make_query_features over the same maps")
        rows, sims = m.database.search(q, config.top_k)
        keep = sims > config.min_retrieval_similarity
        rows, sims = rows[keep], sims[keep]
        frame_ns = np.asarray(m.store.array("frames/frame_ns")[rows], np.int64)
        out.append(MapRetrieval(map_id=m.map_id, rows=rows, frame_ns=frame_ns, similarity=sims,
                                time_s=time.perf_counter() - t0))
    return out


# ---------------------------------------------------------------------------- matching


@dataclass(frozen=True, kw_only=True)
class Correspondences:
    """A table of 2D-3D correspondences, one row each; 3D points in the common frame.

    Columns: map_index (into ``map_ids``), kind (into :data:`KINDS`), camera (0 = cam0, 1 = cam1),
    query_kp (row of that camera's query keypoints), uv (query pixels of that camera),
    points_in_world, point_id (row of the map's ``<kind>/points``), db_frame (row of the map's
    ``frames/*``) and score (cosine similarity of the matched descriptors).
    """

    map_ids: tuple[str, ...]
    map_index: np.ndarray
    kind: np.ndarray
    camera: np.ndarray
    query_kp: np.ndarray
    uv: np.ndarray
    points_in_world: np.ndarray
    point_id: np.ndarray
    db_frame: np.ndarray
    score: np.ndarray
    matching_time_s: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        n = len(self.map_index)
        cols = {"kind": self.kind, "camera": self.camera, "query_kp": self.query_kp, "point_id": self.point_id,
                "db_frame": self.db_frame, "score": self.score}
        bad = {k: v.shape for k, v in cols.items() if v.shape != (n,)}
        if bad or self.uv.shape != (n, 2) or self.points_in_world.shape != (n, 3):
            raise LocalizationError(f"correspondence table of {n} rows has columns {bad}, {self.uv.shape=}, "
                                    f"{self.points_in_world.shape=}")

    def __len__(self) -> int:
        return int(self.map_index.shape[0])

    def select(self, rows: np.ndarray) -> "Correspondences":
        """The table restricted to `rows` (a boolean mask or indices)."""
        return replace(self, map_index=self.map_index[rows], kind=self.kind[rows], camera=self.camera[rows],
                       query_kp=self.query_kp[rows], uv=self.uv[rows], points_in_world=self.points_in_world[rows],
                       point_id=self.point_id[rows], db_frame=self.db_frame[rows], score=self.score[rows])

    @classmethod
    def empty(cls, map_ids: Sequence[str] = ()) -> "Correspondences":
        """A table without rows."""
        z = np.zeros(0, np.int64)
        return cls(map_ids=tuple(map_ids), map_index=z, kind=z, camera=z, query_kp=z, uv=np.zeros((0, 2)),
                   points_in_world=np.zeros((0, 3)), point_id=z, db_frame=z, score=np.zeros(0, np.float32),
                   matching_time_s=tuple(0.0 for _ in map_ids))

    @classmethod
    def concatenate(cls, map_ids: Sequence[str], parts: Sequence["Correspondences"],
                    matching_time_s: Sequence[float] = ()) -> "Correspondences":
        """Stack tables that share `map_ids`."""
        if not parts:
            return replace(cls.empty(map_ids), matching_time_s=tuple(matching_time_s))
        cat = {name: np.concatenate([getattr(p, name) for p in parts])
               for name in ("map_index", "kind", "camera", "query_kp", "uv", "points_in_world", "point_id",
                            "db_frame", "score")}
        return cls(map_ids=tuple(map_ids), matching_time_s=tuple(matching_time_s), **cat)


def _as_float32(f: Features) -> Features:
    d = np.ascontiguousarray(f.descriptors, np.float32)
    return f if d is f.descriptors else Features(f.keypoints, d, f.scores)


def _collapse_repeats(t: Correspondences) -> Correspondences:
    """Keep one row (the best score) per (map, kind, camera, query keypoint, 3D point): the same
    point seen in several retrieved frames is one correspondence, not several votes."""
    if len(t) < 2:
        return t
    order = np.lexsort((-t.score, t.point_id, t.query_kp, t.camera, t.kind, t.map_index))
    keys = np.stack([t.map_index, t.kind, t.camera, t.query_kp, t.point_id], axis=1)[order]
    first = np.ones(len(order), bool)
    first[1:] = np.any(keys[1:] != keys[:-1], axis=1)
    return t.select(np.sort(order[first]))


def _predicted_uv(m: LoadedMap, kinds: Sequence[str], kp_db: np.ndarray, world_from_cam0: np.ndarray,
                  rig: StereoRig) -> list[np.ndarray]:
    """Per camera, (n, 2) pixels where the database keypoints' 3D points (first kind that has one) project
    from the prior pose; NaN for keypoints without a point or behind / outside the camera."""
    xyz = np.full((len(kp_db), 3), np.nan)
    todo = np.ones(len(kp_db), bool)
    for kind in kinds:
        if not todo.any():
            break
        pid = np.asarray(m.kp_point(kind)[kp_db[todo]], np.int64)
        ok = pid >= 0
        rows = np.flatnonzero(todo)[ok]
        xyz[rows] = np.asarray(m.points(kind)[pid[ok]], np.float64)
        todo[rows] = False
    xyz = xyz @ m.common_from_map[:3, :3].T + m.common_from_map[:3, 3]
    cam0_from_world = invert_transform(world_from_cam0)
    out = []
    for cam, ext in ((rig.cam0, np.eye(4)), (rig.cam1, rig.cam1_from_cam0)):
        t = ext @ cam0_from_world
        p = xyz @ t[:3, :3].T + t[:3, 3]
        uv = np.full((len(p), 2), np.nan)
        front = p[:, 2] > 0.1
        uv[front] = np.stack([cam.fx * p[front, 0] / p[front, 2] + cam.cx,
                              cam.fy * p[front, 1] / p[front, 2] + cam.cy], axis=1)
        outside = ~((uv[:, 0] >= -50) & (uv[:, 0] < cam.width + 50) & (uv[:, 1] >= -50) & (uv[:, 1] < cam.height + 50))
        uv[outside] = np.nan
        out.append(uv)
    return out


def keyframe_retrieval(retrieval: Sequence[MapRetrieval], config: LocalizationConfig,
                       prior_world_from_cam0: Mapping[str, np.ndarray] | None) -> list[MapRetrieval]:
    """The retrieved frames a tracked keyframe matches: a map with a prior pose keeps them all (guided
    matching takes the nearest), one without keeps its ``config.unguided_keyframe_top_k`` most similar."""
    n, prior = config.unguided_keyframe_top_k, prior_world_from_cam0 or {}
    if n is None:
        return list(retrieval)
    return [r if r.map_id in prior
            else replace(r, rows=r.rows[:n], frame_ns=r.frame_ns[:n], similarity=r.similarity[:n]) for r in retrieval]


def _nearest_retrieved(m: LoadedMap, r: MapRetrieval, world_from_cam0: np.ndarray, top_k: int) -> MapRetrieval:
    """The `top_k` retrieved frames nearest the prior pose (distance plus 10 m per radian of heading)."""
    if len(r.rows) <= top_k:
        return r
    poses = np.asarray(m.store.array("frames/map_from_cam0")[np.asarray(r.rows)], np.float64)
    world = m.common_from_map[None] @ poses
    dist = np.linalg.norm(world[:, :3, 3] - world_from_cam0[:3, 3], axis=1)
    cos = np.clip(world[:, :3, 2] @ world_from_cam0[:3, 2], -1.0, 1.0)
    keep = np.sort(np.argsort(dist + 10.0 * np.arccos(cos), kind="stable")[:top_k])
    return replace(r, rows=r.rows[keep], frame_ns=r.frame_ns[keep], similarity=r.similarity[keep])


def match_to_maps(query_features: QueryFeatures, retrieval: Sequence[MapRetrieval], maps: Sequence[LoadedMap],
                  config: LocalizationConfig, *, prior_world_from_cam0: Mapping[str, np.ndarray] | None = None,
                  rig: StereoRig | None = None) -> Correspondences:
    """2D-3D correspondences of the query with every retrieved frame of every map, for each used kind.

    With a prior pose for a map (and the `rig`), matching is guided: a query keypoint is compared
    only with database keypoints whose 3D point projects within ``config.guided_radius_px`` of it.
    """
    if len(retrieval) != len(maps):
        raise LocalizationError(f"{len(retrieval)} retrieval results for {len(maps)} maps")
    if prior_world_from_cam0 and rig is None:
        raise LocalizationError("guided matching needs the rig: pass rig= with prior_world_from_cam0")
    cams: list[tuple[int, Features]] = [(0, _as_float32(query_features.cam0))]
    if config.use_stereo_generalized and query_features.cam1 is not None:
        cams.append((1, _as_float32(query_features.cam1)))
    map_ids = [m.map_id for m in maps]
    parts: list[Correspondences] = []
    times: list[float] = []
    order_keys: list[np.ndarray] = []
    for mi, (m, r) in enumerate(zip(maps, retrieval)):
        t0 = time.perf_counter()
        if r.map_id != m.map_id:
            raise LocalizationError(f"retrieval result {mi} is for map {r.map_id}, expected {m.map_id}")
        prior = (prior_world_from_cam0 or {}).get(m.map_id)
        r = _nearest_retrieved(m, r, prior, config.prior_top_k) if prior is not None else r
        by_set: dict[str, list[str]] = {}
        for kind in config.kinds:
            if kind in m.kinds:
                by_set.setdefault(_KEYPOINT_SET[kind], []).append(kind)
        map_parts: list[Correspondences] = []
        for set_index, (kp_set, kinds) in enumerate(by_set.items()):
            # All retrieved frames in one grouped match (each frame still matched on its own).
            per_frame = [m.frame_match_set(kp_set, int(row), tuple(kinds), config.match_points_only)
                         for row in r.rows]
            if not per_frame:
                continue
            desc_db = np.concatenate([d for d, _ in per_frame])
            kp_db = np.concatenate([i for _, i in per_frame])
            offsets = np.concatenate([[0], np.cumsum([len(i) for _, i in per_frame])])
            guide = (_predicted_uv(m, kinds, kp_db, prior, rig)
                     if prior is not None and rig is not None and config.guided_radius_px and len(kp_db) else None)
            for cam_index, feats in cams:
                if len(feats) < 2 or not len(desc_db):
                    continue
                if feats.descriptors.shape[1] != desc_db.shape[1]:
                    raise LocalizationError(
                        f"query descriptors have {feats.descriptors.shape[1]} values, map {m.map_id}'s "
                        f"{kp_set} descriptors {desc_db.shape[1]}; use the extractor the map was built with")
                if guide is not None:
                    mt = match_descriptor_groups_guided(feats.descriptors, feats.keypoints, desc_db, guide[cam_index],
                                                        offsets, config.guided_radius_px, config.match_ratio,
                                                        config.mutual)
                else:
                    mt = match_descriptor_groups(feats.descriptors, desc_db, offsets, config.match_ratio,
                                                 config.mutual)
                if not len(mt):
                    continue
                q, d, g = mt[:, 0], mt[:, 1], mt[:, 2]
                score = np.einsum("ij,ij->i", feats.descriptors[q], desc_db[d]).astype(np.float32)
                for kind in kinds:
                    pid = np.asarray(m.kp_point(kind)[kp_db[d]], np.int64)
                    ok = pid >= 0
                    if not ok.any():
                        continue
                    pts = np.asarray(m.points(kind)[pid[ok]], np.float64)
                    pts = pts @ m.common_from_map[:3, :3].T + m.common_from_map[:3, 3]
                    n = int(ok.sum())
                    map_parts.append(Correspondences(
                        map_ids=tuple(map_ids), map_index=np.full(n, mi, np.int64),
                        kind=np.full(n, KINDS.index(kind), np.int64), camera=np.full(n, cam_index, np.int64),
                        query_kp=q[ok].astype(np.int64), uv=np.asarray(feats.keypoints[q[ok]], np.float64),
                        points_in_world=pts, point_id=pid[ok], db_frame=np.asarray(r.rows, np.int64)[g[ok]],
                        score=score[ok]))
                    order_keys.append(np.stack([g[ok], np.full(n, set_index), np.full(n, cam_index),
                                                np.full(n, len(order_keys))], axis=1))
        if map_parts:
            # Row order of frame-by-frame matching (frame, keypoint set, camera, kind, query keypoint), which
            # RANSAC's sampling sees.
            t = Correspondences.concatenate(map_ids, map_parts)
            keys = np.concatenate(order_keys)
            t = t.select(np.lexsort((t.query_kp, keys[:, 3], keys[:, 2], keys[:, 1], keys[:, 0])))
            map_parts = [t]
            order_keys.clear()
        if map_parts:
            parts.append(_collapse_repeats(Correspondences.concatenate(map_ids, map_parts)))
        times.append(time.perf_counter() - t0)
    return Correspondences.concatenate(map_ids, parts, times)


# ---------------------------------------------------------------------------- solving


def remove_duplicate_matches(camera: np.ndarray, query_kp: np.ndarray, errors_px: np.ndarray) -> np.ndarray:
    """Sorted row indices that keep, per query keypoint (camera, keypoint), the row of least error."""
    cam = np.asarray(camera)
    kp = np.asarray(query_kp)
    err = np.asarray(errors_px, np.float64)
    if not (cam.shape == kp.shape == err.shape and cam.ndim == 1):
        raise LocalizationError(f"{cam.shape=} {kp.shape=} {err.shape=}; expected three (N,) columns")
    if not len(cam):
        return np.zeros(0, np.int64)
    order = np.lexsort((np.arange(len(err)), err, kp, cam))
    c, k = cam[order], kp[order]
    first = np.ones(len(order), bool)
    first[1:] = (c[1:] != c[:-1]) | (k[1:] != k[:-1])
    return np.sort(order[first]).astype(np.int64)


def _solve_rows(t: Correspondences, rows: np.ndarray, rig: StereoRig, pnp: PnPConfig,
                generalized: bool) -> tuple[np.ndarray, PnPResult]:
    """Solve the table rows `rows`; returns the rows in the result's order and the result."""
    if not generalized:
        rows = rows[t.camera[rows] == 0]
        return rows, solve_pnp_ransac(t.uv[rows], t.points_in_world[rows], rig.cam0, pnp)
    r0, r1 = rows[t.camera[rows] == 0], rows[t.camera[rows] == 1]
    res = solve_generalized_pnp_ransac([t.uv[r0], t.uv[r1]], [t.points_in_world[r0], t.points_in_world[r1]], rig, pnp)
    return np.concatenate([r0, r1]), res


def _failure(map_id: str, reason: str, stats: dict[str, float]) -> Candidate:
    return Candidate(map_id=map_id, world_from_cam0=None, failure=reason, stats=stats)


def _solve_group(map_id: str, t: Correspondences, rig: StereoRig, config: LocalizationConfig) -> Candidate:
    """Per-kind RANSAC-PnP, duplicate removal, a final RANSAC-PnP on the merged inliers -> one Candidate."""
    t0 = time.perf_counter()
    stats: dict[str, float] = {"matches_total": float(len(t))}
    for i, kind in enumerate(KINDS):
        if kind in config.kinds:
            stats[f"matches_{kind}"] = float(np.count_nonzero(t.kind == i))
            stats[f"inliers_{kind}"] = 0.0
    generalized = bool(config.use_stereo_generalized and np.any(t.camera == 1))
    usable = np.arange(len(t)) if generalized else np.flatnonzero(t.camera == 0)
    stats["matches_cam1"] = float(np.count_nonzero(t.camera[usable] == 1))
    need = max(config.pnp.min_inliers, MIN_CORRESPONDENCES)

    def done(reason: str) -> Candidate:
        stats["time_pnp_s"] = time.perf_counter() - t0
        return _failure(map_id, reason, stats)

    if len(usable) < max(need, config.min_inliers):
        return done(f"too few 2D-3D matches ({len(usable)})")
    groups = ([(None, usable)] if config.merge_mode == "pooled"
              else [(k, usable[t.kind[usable] == KINDS.index(k)]) for k in config.kinds])
    kept_rows, kept_err, reasons = [], [], []
    for kind, rows in groups:
        if len(rows) < need:
            reasons.append(f"{kind or 'all'}: {len(rows)} matches")
            continue
        try:
            ordered, res = _solve_rows(t, rows, rig, config.pnp, generalized)
        except SolverError as exc:
            reasons.append(f"{kind or 'all'}: {exc}")
            continue
        inl_rows, inl_err = ordered[res.inliers], res.errors_px[res.inliers]
        # The same query keypoint matched to several 3D points must not vote several times.
        distinct = len(remove_duplicate_matches(t.camera[inl_rows], t.query_kp[inl_rows], inl_err))
        if distinct < need:
            reasons.append(f"{kind or 'all'}: {distinct} distinct query keypoints among the inliers")
            continue
        if kind is not None:
            stats[f"inliers_{kind}"] = float(distinct)
        kept_rows.append(inl_rows)
        kept_err.append(inl_err)
    if not kept_rows:
        return done("PnP failed: " + "; ".join(reasons))
    rows = np.concatenate(kept_rows)
    keep = remove_duplicate_matches(t.camera[rows], t.query_kp[rows], np.concatenate(kept_err))
    stats["inliers_before_dedupe"] = float(len(rows))
    stats["duplicates_removed"] = float(len(rows) - len(keep))
    rows = rows[keep]
    if len(rows) < config.min_inliers:
        return done(f"too few inliers after merging the kinds ({len(rows)} < min_inliers={config.min_inliers})")
    try:
        ordered, res = _solve_rows(t, rows, rig, replace(config.pnp, min_inliers=config.min_inliers), generalized)
    except SolverError as exc:
        return done(f"PnP failed on the merged inliers: {exc}")
    final = ordered[res.inliers]
    cam0 = final[t.camera[final] == 0]
    stats["inliers_cam0"] = float(len(cam0))
    stats["inliers_cam1"] = float(len(final) - len(cam0))
    stats["inlier_error_px_median"] = float(np.median(res.errors_px[res.inliers]))
    stats["time_pnp_s"] = time.perf_counter() - t0
    return Candidate(map_id=map_id, world_from_cam0=invert_transform(res.cam_from_world), num_inliers=len(final),
                     uv_inliers=t.uv[cam0], points_in_world=t.points_in_world[cam0], stats=stats)


def prior_gate(t: Correspondences, rig: StereoRig, world_from_cam0: np.ndarray, gate_px: float) -> np.ndarray:
    """Rows of `t` whose point projects within `gate_px` of its pixel from the prior pose (both cameras)."""
    pose = check_transform(world_from_cam0, "prior world_from_cam0")
    return np.flatnonzero(rig_reprojection_errors_px(pose, t.uv, t.points_in_world, t.camera, rig) < gate_px)


def solve_candidates(correspondences: Correspondences, rig: StereoRig, maps: Sequence[LoadedMap],
                     config: LocalizationConfig, *,
                     retrieval: Sequence[MapRetrieval] | None = None,
                     prior_world_from_cam0: Mapping[str, np.ndarray] | None = None) -> list[Candidate]:
    """One Candidate per map (pose in the common frame, or an explicit failure reason), in `maps` order.

    With a prior pose for a map (e.g. the tracked pose of a keyframe), only correspondences within
    ``config.prior_gate_px`` of the prior's projection enter that map's RANSAC: most
    outliers go before sampling, so RANSAC stops early.
    """
    ids = tuple(m.map_id for m in maps)
    if correspondences.map_ids != ids:
        raise LocalizationError(f"correspondences are for maps {correspondences.map_ids}, not {ids}")
    out = []
    for mi, m in enumerate(maps):
        if retrieval is not None and len(retrieval[mi].rows) == 0:
            out.append(_failure(m.map_id, "no retrieval match", {"matches_total": 0.0}))
            continue
        t = correspondences.select(correspondences.map_index == mi)
        prior = (prior_world_from_cam0 or {}).get(m.map_id)
        gated = None
        if prior is not None and config.prior_gate_px is not None:
            n = len(t)
            t = t.select(prior_gate(t, rig, prior, config.prior_gate_px))
            gated = float(n - len(t))
        c = _solve_group(m.map_id, t, rig, config)
        if gated is not None:
            c = replace(c, stats={**c.stats, "prior_gated_out": gated})
        out.append(c)
    return out


@dataclass(frozen=True, kw_only=True)
class KeyframeSolve:
    """A tracked keyframe's full localization: its retrieval, correspondences and one candidate per map."""

    retrieval: list[MapRetrieval]
    correspondences: Correspondences
    candidates: list[Candidate]
    matching_s: float
    solving_s: float


def localize_keyframe(query_features: QueryFeatures, retrieval: Sequence[MapRetrieval], maps: Sequence[LoadedMap],
                      rig: StereoRig, config: LocalizationConfig,
                      prior_world_from_cam0: Mapping[str, np.ndarray] | None = None) -> KeyframeSolve:
    """Match and solve a tracked keyframe (the matcher node and the batch pipeline's tracked mode).

    With a prior pose (any map), every map is matched (guided where it has one) and solved. Without
    one (a drive's first keyframe, or after tracking and odometry were both lost), each map keeps its
    ``unguided_keyframe_top_k`` most similar frames (:func:`keyframe_retrieval`) and, with
    ``unguided_keyframe_stop_inliers``, the maps are tried one at a time, the most similar first (by
    their best VLAD similarity), until one is solved with that many inliers; the maps not tried fail
    with a reason that says so.
    """
    prior = dict(prior_world_from_cam0 or {})
    ret = keyframe_retrieval(retrieval, config, prior)
    stop = config.unguided_keyframe_stop_inliers
    if prior or stop is None or len(maps) < 2:
        t0 = time.perf_counter()
        corr = match_to_maps(query_features, ret, maps, config, prior_world_from_cam0=prior, rig=rig)
        t1 = time.perf_counter()
        cands = solve_candidates(corr, rig, maps, config, retrieval=ret, prior_world_from_cam0=prior)
        return KeyframeSolve(retrieval=ret, correspondences=corr, candidates=cands, matching_s=t1 - t0,
                             solving_s=time.perf_counter() - t1)
    ids = [m.map_id for m in maps]
    best_sim = [float(r.similarity[0]) if len(r.similarity) else -np.inf for r in ret]
    order = sorted(range(len(maps)), key=lambda i: -best_sim[i])
    cands: list[Candidate | None] = [None] * len(maps)
    parts: list[Correspondences] = []
    times = [0.0] * len(maps)
    match_s = solve_s = 0.0
    solved_by: str | None = None
    for i in order:
        if solved_by is not None:
            cands[i] = _failure(ids[i], f"not tried: map {solved_by} solved this unguided keyframe "
                                        f"(unguided_keyframe_stop_inliers={stop})", {})
            continue
        t0 = time.perf_counter()
        one = match_to_maps(query_features, [ret[i]], [maps[i]], config)
        t1 = time.perf_counter()
        c = solve_candidates(one, rig, [maps[i]], config, retrieval=[ret[i]])[0]
        solve_s += time.perf_counter() - t1
        match_s += t1 - t0
        times[i] = t1 - t0
        parts.append(replace(one, map_ids=tuple(ids), map_index=np.full(len(one), i, np.int64)))
        cands[i] = c
        if c.ok and c.num_inliers >= stop:
            solved_by = ids[i]
    corr = Correspondences.concatenate(ids, parts, times)
    corr = corr.select(np.argsort(corr.map_index, kind="stable"))  # in map order, as match_to_maps gives
    return KeyframeSolve(retrieval=ret, correspondences=corr, candidates=[c for c in cands if c is not None],
                         matching_s=match_s, solving_s=solve_s)


def _features_of(query: QueryFrame | QueryFeatures, maps: Sequence[LoadedMap], config: LocalizationConfig,
                 extractor: LocalFeatureExtractor | None) -> QueryFeatures:
    if isinstance(query, QueryFeatures):
        return query
    if isinstance(query, QueryFrame):
        return extract_query_features(query, maps, config, extractor=extractor)
    raise LocalizationError(f"query is a {type(query).__name__}; expected a QueryFrame or QueryFeatures")


def _with_timings(c: Candidate, timings: dict[str, float]) -> Candidate:
    return replace(c, stats={**c.stats, **timings})


def localize_frame(query: QueryFrame | QueryFeatures, rig: StereoRig, maps: Sequence[LoadedMap],
                   config: LocalizationConfig | None = None, *,
                   extractor: LocalFeatureExtractor | None = None) -> list[Candidate]:
    """Localize one query frame against every map: one Candidate per map, in `maps` order."""
    cfg = config or LocalizationConfig()
    if not maps:
        raise LocalizationError("localize_frame needs at least one map")
    qf = _features_of(query, maps, cfg, extractor)
    ret = retrieve(qf, maps, cfg)
    corr = match_to_maps(qf, ret, maps, cfg)
    cands = solve_candidates(corr, rig, maps, cfg, retrieval=ret)
    shared = {"time_features_s": float(qf.timings_s.get("features", 0.0)),
              "num_query_keypoints_cam0": float(len(qf.cam0)),
              "num_query_keypoints_cam1": float(len(qf.cam1) if qf.cam1 is not None else 0)}
    vlad_s = float(qf.timings_s.get("vlad", 0.0)) / len(maps)
    return [_with_timings(c, {**shared, "time_retrieval_s": vlad_s + r.time_s, "time_matching_s": tm,
                              "retrieved_frames": float(len(r.rows))})
            for c, r, tm in zip(cands, ret, corr.matching_time_s)]


def localize_merged(query: QueryFrame | QueryFeatures, rig: StereoRig, maps: Sequence[LoadedMap],
                    config: LocalizationConfig | None = None, *,
                    extractor: LocalFeatureExtractor | None = None, map_id: str = "merged") -> Candidate:
    """The "2D-3D merge" baseline: every map's correspondences in one solve (same per-kind pipeline)."""
    cfg = config or LocalizationConfig()
    if not maps:
        raise LocalizationError("localize_merged needs at least one map")
    qf = _features_of(query, maps, cfg, extractor)
    ret = retrieve(qf, maps, cfg)
    corr = match_to_maps(qf, ret, maps, cfg)
    timings = {"time_features_s": float(qf.timings_s.get("features", 0.0)),
               "time_retrieval_s": float(qf.timings_s.get("vlad", 0.0)) + sum(r.time_s for r in ret),
               "time_matching_s": float(sum(corr.matching_time_s))}
    return _with_timings(solve_merged(corr, rig, cfg, retrieval=ret, map_id=map_id), timings)


def solve_merged(correspondences: Correspondences, rig: StereoRig, config: LocalizationConfig, *,
                 retrieval: Sequence[MapRetrieval] | None = None, map_id: str = "merged") -> Candidate:
    """One Candidate from all maps' correspondences together (the merge baseline's solve stage)."""
    if retrieval is not None and all(len(r.rows) == 0 for r in retrieval):
        return _failure(map_id, "no retrieval match", {"matches_total": 0.0})
    return _solve_group(map_id, correspondences, rig, config)


# ---------------------------------------------------------------------------- consecutive frames


def match_consecutive(prev_features: QueryFeatures, features: QueryFeatures, config: LocalizationConfig, *,
                      camera: PinholeCamera | None = None) -> TwoViewMatches:
    """cam0 matches of query k-1 -> k (ratio test + mutual), essential-matrix filtered when `camera` is given."""
    a, b = prev_features.cam0, features.cam0
    m = match_descriptors(a.descriptors, b.descriptors, config.consecutive_ratio, mutual=True)
    uv_a = np.asarray(a.keypoints[m[:, 0]], np.float64)
    uv_b = np.asarray(b.keypoints[m[:, 1]], np.float64)
    if camera is not None and config.consecutive_epipolar_px is not None and len(m) >= 8:
        import poselib

        cam = camera_dict(camera)
        _, info = poselib.estimate_relative_pose(
            uv_a, uv_b, cam, cam, {"max_epipolar_error": float(config.consecutive_epipolar_px),
                                   "seed": int(config.pnp.seed), "min_iterations": 100,
                                   "max_iterations": int(config.pnp.max_iterations)}, {})
        inl = np.asarray(info.get("inliers", np.zeros(len(m))), bool)
        if inl.shape != (len(m),) or inl.sum() < 5:
            inl = np.zeros(len(m), bool)  # no epipolar geometry supports the matches: keep none
        uv_a, uv_b = uv_a[inl], uv_b[inl]
    return TwoViewMatches(stamp_a_ns=prev_features.stamp_ns, stamp_b_ns=features.stamp_ns, uv_a=uv_a, uv_b=uv_b)
