"""An external, hloc-style peer for the benchmark: per-frame localization with pycolmap on the same bags.

The peer follows hloc's SfM-localization recipe with classical parts only:

1. COLMAP SIFT (``pycolmap.FeatureExtractor``, CPU, RootSIFT-normalised) of every reference
   keyframe (a reference frame with a ground-truth pose), cam0 only.
2. Reference-reference pairs by pose proximity (each image with its nearest reference images by
   camera centre whose viewing directions differ by less than a bound, as hloc's
   ``pairs_from_poses``), matched by mutual nearest neighbour with Lowe's ratio test, and kept
   where they fit the epipolar geometry of the known poses.
3. ONE ``pycolmap.Reconstruction`` holding every reference image at its known pose (the common
   frame: the first reference bag's map frame) with the rectified pinhole intrinsics of its
   bag's camera_info, written with the keypoints and verified matches into a COLMAP database
   and triangulated by ``pycolmap.triangulate_points`` (COLMAP's point triangulator: the poses
   and intrinsics stay fixed, only points are created, merged, completed and bundle-adjusted),
   hloc's ``triangulation.py`` approach.
4. Per query frame (cam0): top-k reference images by (a) the project's VLAD
   (:mod:`cyberloc_ros.retrieval`, a vocabulary learnt from the reference SIFT descriptors) or
   (b) an oracle, the k reference images nearest the query's TRUE position; SIFT matches to them,
   lifted to 2D-3D through the reconstruction's tracks (every (query keypoint, 3D point) pair
   once, as hloc's ``localize_sfm``), and ``pycolmap.estimate_and_refine_absolute_pose``
   (LO-RANSAC, then non-linear refinement). A frame without a pose is a miss; unlike hloc, no
   pose of the top retrieved image is substituted.

Pixel coordinates handed to COLMAP follow its convention (the centre of the top-left pixel is
(0.5, 0.5)): COLMAP's SIFT returns them so, and the cameras get ``cx + 0.5, cy + 0.5`` from the
ROS camera_info (centre of the top-left pixel at (0, 0)).

:func:`run_peer` is independent of the data layout (bags in, :class:`PeerResult` out);
:func:`run_peer_benchmark` adds the node graph's row (a ``cyberloc localize`` run scored on the
very same frames) and writes the markdown table and JSON.
"""
from __future__ import annotations

import contextlib
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

import numpy as np

from cyberloc_ros.bench.provenance import write_result
from cyberloc_ros.evaluation import THRESHOLDS_M, Recall, evaluate_poses, read_tum
from cyberloc_ros.features import match_descriptors
from cyberloc_ros.geometry import GeodeticAnchor, invert_transform
from cyberloc_ros.retrieval import RetrievalDatabase, VladVocabulary, learn_vocabulary, vlad
from cyberloc_ros.session import SessionError, load_session

__all__ = [
    "PYCOLMAP_VERSION",
    "RETRIEVALS",
    "PeerConfig",
    "PeerError",
    "PeerModel",
    "PeerResult",
    "build_reference_model",
    "epipolar_inliers",
    "format_markdown",
    "graph_row",
    "localize_query",
    "oracle_top_k",
    "pose_proximity_pairs",
    "run_graph",
    "run_peer",
    "row_name",
    "run_peer_benchmark",
]

PYCOLMAP_VERSION = "4.2.1"  # the version pinned in requirements.lock (the API used here is 4.x's)
RETRIEVALS = ("vlad", "oracle")
GRAPH_ROW = "graph (cyberloc localize)"
# hloc's absolute-pose RANSAC threshold is 12 px for its 1024-px-wide images (Aachen day-night);
# the same angle on a W-px-wide image is 12 * W / 1024 px (9.4 px at the rectified 800 px).
HLOC_RANSAC_PX = 12.0
HLOC_IMAGE_PX = 1024.0


def row_name(retrieval: str, top_k: int) -> str:
    """The table row of the peer with `retrieval` ("vlad" or "oracle") and `top_k` retrieved images."""
    return "peer (VLAD)" if retrieval == "vlad" else f"peer (oracle top-{top_k})"


class PeerError(ValueError):
    """Inputs the peer cannot use (a reference without ground truth, no query frame with ground truth, ...)."""


@dataclass(frozen=True, kw_only=True)
class PeerConfig:
    """Every setting of the peer (features, pairs, matching, triangulation, retrieval, pose solver)."""

    max_features: int = 2048  # COLMAP SIFT features per image (the project's RootSIFT keeps 2000)
    reference_stride: int = 1  # use every N-th reference keyframe
    pair_neighbors: int = 10  # reference-reference pairs: this many nearest images per image
    pair_max_angle_deg: float = 30.0  # ... whose viewing directions differ by less (hloc pairs_from_poses)
    match_ratio: float = 0.8  # Lowe's ratio (hloc's NN-ratio matcher), with the mutual check
    epipolar_max_error_px: float = 4.0  # known-pose verification: point-to-epipolar-line distance, both images
    min_pair_matches: int = 15  # a pair with fewer verified matches is dropped (COLMAP's min_num_inliers)
    triangulation_min_angle_deg: float = 1.5  # COLMAP's default
    top_k: int = 10  # reference images retrieved per query frame, both retrievals
    vlad_clusters: int = 64
    vlad_samples: int = 100_000  # descriptors sampled to learn the VLAD vocabulary
    # None: hloc's 12 px scaled to the query image's width (12 * W / 1024).
    ransac_max_error_px: float | None = None
    every: int = 1  # localize every N-th ground-truth frame of the query
    max_frames: int | None = None
    retrievals: tuple[str, ...] = RETRIEVALS
    seed: int = 0
    num_threads: int = 1  # COLMAP threads (SIFT, triangulation, RANSAC); 1 keeps runs reproducible

    def __post_init__(self) -> None:
        bad = [r for r in self.retrievals if r not in RETRIEVALS]
        if bad or not self.retrievals:
            raise PeerError(f"retrievals {bad or '(none)'}: choose from {', '.join(RETRIEVALS)}")
        for name in ("max_features", "reference_stride", "pair_neighbors", "top_k", "vlad_clusters", "every",
                     "num_threads"):
            if int(getattr(self, name)) < 1:
                raise PeerError(f"peer setting {name}={getattr(self, name)} must be >= 1")
        if not 0 < self.match_ratio <= 1:
            raise PeerError(f"match_ratio={self.match_ratio} must be in (0, 1]")
        if self.epipolar_max_error_px <= 0 or (self.ransac_max_error_px is not None and self.ransac_max_error_px <= 0):
            raise PeerError(f"pixel thresholds must be > 0 (epipolar {self.epipolar_max_error_px}, "
                            f"RANSAC {self.ransac_max_error_px})")
        if self.max_frames is not None and self.max_frames < 1:
            raise PeerError(f"max_frames={self.max_frames} must be >= 1 (or None: every frame)")

    def ransac_threshold_px(self, image_width: int) -> float:
        """The LO-RANSAC reprojection threshold (px) for query images `image_width` pixels wide."""
        if self.ransac_max_error_px is not None:
            return float(self.ransac_max_error_px)
        return HLOC_RANSAC_PX * float(image_width) / HLOC_IMAGE_PX


def _pycolmap() -> Any:
    try:
        import pycolmap
    except ImportError as exc:
        raise PeerError(f"the peer needs pycolmap: `.venv/bin/pip install pycolmap=={PYCOLMAP_VERSION}` "
                        "(pinned in requirements.lock; `make setup` installs it)") from exc
    return pycolmap


@contextlib.contextmanager
def _quiet_colmap(pycolmap: Any, level: int = 1) -> Iterator[None]:
    """COLMAP logs every extractor and triangulated image at INFO: log from `level` up only (1 warnings,
    2 errors) while it runs."""
    old = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = level
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = old


class _Clock:
    """Wall and process CPU seconds since creation (CPU: every thread of this process)."""

    def __init__(self) -> None:
        self.wall0, self.cpu0 = time.perf_counter(), time.process_time()

    def lap(self) -> tuple[float, float]:
        """(wall, cpu) seconds since creation."""
        return time.perf_counter() - self.wall0, time.process_time() - self.cpu0


def _sift(pycolmap: Any, config: PeerConfig) -> Any:
    opts = pycolmap.FeatureExtractionOptions()
    opts.num_threads = int(config.num_threads)
    opts.sift.max_num_features = int(config.max_features)
    return pycolmap.FeatureExtractor.create(opts, pycolmap.Device.cpu)


def _extract(extractor: Any, pycolmap: Any, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(uv (n, 2) float64, COLMAP convention; descriptors (n, 128) float32, unit L2) of a mono8 image."""
    img = np.ascontiguousarray(image, np.uint8)
    if img.ndim != 2 or img.size == 0:
        raise PeerError(f"{img.shape=} but expected a non-empty (H, W) mono8 image")
    kps, desc = extractor.extract_from_uint8_array(img)
    uv = np.asarray(pycolmap.keypoints_to_matrix(kps), np.float64)[:, :2].reshape(-1, 2)
    d = np.asarray(desc.data, np.float32).reshape(len(uv), -1)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    return uv, d


def _colmap_camera(pycolmap: Any, cam: Any, camera_id: int) -> Any:
    """A PINHOLE camera of a rectified ROS camera (pixel centres shifted to COLMAP's convention)."""
    return pycolmap.Camera(model="PINHOLE", width=int(cam.width), height=int(cam.height),
                           params=[float(cam.fx), float(cam.fy), float(cam.cx) + 0.5, float(cam.cy) + 0.5],
                           camera_id=int(camera_id))


def pose_proximity_pairs(world_from_cam: np.ndarray, neighbors: int, max_angle_deg: float) -> np.ndarray:
    """Unordered image pairs (P, 2), i < j: each image with its `neighbors` nearest images by camera
    centre among those whose optical axes differ by less than `max_angle_deg` (hloc pairs_from_poses)."""
    poses = np.asarray(world_from_cam, np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise PeerError(f"{poses.shape=} but expected (N, 4, 4) world_from_cam poses")
    centres = poses[:, :3, 3]
    axes = poses[:, :3, 2]
    dist = np.linalg.norm(centres[:, None] - centres[None], axis=2)
    cos = np.clip(axes @ axes.T, -1.0, 1.0)
    dist[cos < np.cos(np.radians(max_angle_deg))] = np.inf
    np.fill_diagonal(dist, np.inf)
    pairs = set()
    for i in range(len(poses)):
        order = np.argsort(dist[i], kind="stable")[:neighbors]
        for j in order[np.isfinite(dist[i, order])]:
            pairs.add((min(i, int(j)), max(i, int(j))))
    return np.array(sorted(pairs), np.int64).reshape(-1, 2)


def epipolar_inliers(uv_a: np.ndarray, uv_b: np.ndarray, world_from_a: np.ndarray, world_from_b: np.ndarray,
                     k_a: np.ndarray, k_b: np.ndarray, max_error_px: float) -> np.ndarray:
    """(M,) bool: matches uv_a[m] <-> uv_b[m] within `max_error_px` of the other's epipolar line, in both
    images, given the two known camera poses and intrinsics (the same pixel convention throughout)."""
    if uv_a.shape != uv_b.shape or uv_a.ndim != 2 or uv_a.shape[1:] != (2,):
        raise PeerError(f"{uv_a.shape=} {uv_b.shape=} but expected two (M, 2) arrays")
    b_from_a = invert_transform(world_from_b) @ world_from_a
    t = b_from_a[:3, 3]
    tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    f = np.linalg.inv(k_b).T @ (tx @ b_from_a[:3, :3]) @ np.linalg.inv(k_a)
    xa = np.c_[uv_a, np.ones(len(uv_a))]
    xb = np.c_[uv_b, np.ones(len(uv_b))]
    line_b = xa @ f.T  # epipolar lines of a's points in b
    line_a = xb @ f  # ... of b's points in a
    num = np.abs(np.einsum("ij,ij->i", xb, line_b))
    d_b = num / np.maximum(np.linalg.norm(line_b[:, :2], axis=1), 1e-12)
    d_a = num / np.maximum(np.linalg.norm(line_a[:, :2], axis=1), 1e-12)
    return (d_a <= max_error_px) & (d_b <= max_error_px)


@dataclass(eq=False)
class PeerModel:
    """The triangulated reference model and what localization needs of it, row r = image id r + 1."""

    reconstruction: Any  # pycolmap.Reconstruction
    names: list[str]  # "<session>/<stamp ns>"
    sessions: list[str]
    stamps_ns: np.ndarray  # (R,)
    world_from_cam: np.ndarray  # (R, 4, 4) known poses, common frame
    uv: list[np.ndarray]  # (n_r, 2) keypoints, COLMAP convention
    descriptors: list[np.ndarray]  # (n_r, 128) float32 unit L2
    point_of_kp: list[np.ndarray]  # (n_r,) int64 3D point id of each keypoint, -1: none
    points_xyz: dict[int, np.ndarray] = field(repr=False)
    vocabulary: VladVocabulary | None = None
    database: RetrievalDatabase | None = None
    stats: dict[str, Any] = field(default_factory=dict)

    @property
    def centres(self) -> np.ndarray:
        """(R, 3) true camera centres in the common frame."""
        return self.world_from_cam[:, :3, 3]


def _check_references(references: Sequence[Path | str], anchor: GeodeticAnchor) -> list[str]:
    """Session names of the reference bags, each checked for ground truth (poses only: one quick pass)."""
    names = []
    for bag in references:
        try:
            s = load_session(bag, images=False, anchor=anchor)
        except SessionError as exc:
            raise PeerError(f"reference bag {bag}: {exc}") from exc
        if not s.map_from_cam0_gt:
            raise PeerError(f"reference bag {bag} has no /ground_truth/pose; the peer triangulates from the "
                            "references' known poses: pass reference sessions converted with their ground truth")
        names.append(s.name)
    if len(set(names)) != len(names):
        raise PeerError(f"reference bags {[str(b) for b in references]} repeat a session name; pass each once")
    return names


def build_reference_model(references: Sequence[Path | str], config: PeerConfig, *, anchor: GeodeticAnchor,
                          work_dir: Path | str | None = None,
                          echo: Callable[[str], None] | None = print) -> PeerModel:
    """SIFT of every reference keyframe, pose-proximity pairs, verified matches, one triangulated
    pycolmap reconstruction at the known poses (in `anchor`'s map frame), and the VLAD database.

    With `work_dir` the COLMAP database and the model (COLMAP binary files) are kept there."""
    pycolmap = _pycolmap()
    pycolmap.set_random_seed(int(config.seed))

    session_names = _check_references(references, anchor)
    say = echo or (lambda _msg: None)
    clock = _Clock()
    rec = pycolmap.Reconstruction()
    names: list[str] = []
    sess_of: list[str] = []
    stamps: list[int] = []
    poses: list[np.ndarray] = []
    uvs: list[np.ndarray] = []
    descs: list[np.ndarray] = []
    cams = []
    with _quiet_colmap(pycolmap):
        extractor = _sift(pycolmap, config)
        for ci, bag in enumerate(references, start=1):
            s = load_session(bag, anchor=anchor)  # one session's images in memory at a time
            if not len(s.keyframes):
                raise PeerError(f"reference bag {bag}: no frame with both images has a /ground_truth/pose")
            cam = _colmap_camera(pycolmap, s.rig.cam0, ci)
            rec.add_camera_with_trivial_rig(cam)
            cams.append(cam)
            for ns in s.keyframes[:: config.reference_stride]:
                ns = int(ns)
                world_from_cam = s.map_from_cam0_gt[ns]
                uv, d = _extract(extractor, pycolmap, s.images0.pop(ns))
                image_id = len(names) + 1
                name = f"{s.name}/{ns}"
                cam_from_world = pycolmap.Rigid3d(invert_transform(world_from_cam)[:3, :])
                rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=ci, image_id=image_id),
                                                 cam_from_world)
                names.append(name)
                sess_of.append(s.name)
                stamps.append(ns)
                poses.append(world_from_cam)
                uvs.append(uv)
                descs.append(d)
            del s
    t_features = clock.lap()
    say(f"peer: {len(names)} reference images from {len(session_names)} sessions, "
        f"{int(np.mean([len(u) for u in uvs]))} SIFT features each on average ({t_features[0]:.0f} s)")
    world_from_cam = np.stack(poses)
    k_by_session = {name: cam.calibration_matrix() for name, cam in zip(session_names, cams)}
    k_of = [k_by_session[sn] for sn in sess_of]
    pairs = pose_proximity_pairs(world_from_cam, config.pair_neighbors, config.pair_max_angle_deg)
    verified: list[tuple[int, int, np.ndarray]] = []
    raw_total = 0
    for i, j in pairs:
        m = match_descriptors(descs[i], descs[j], ratio=config.match_ratio, mutual=True)
        raw_total += len(m)
        if len(m):
            m = m[epipolar_inliers(uvs[i][m[:, 0]], uvs[j][m[:, 1]], world_from_cam[i], world_from_cam[j],
                                   k_of[i], k_of[j], config.epipolar_max_error_px)]
        if len(m) >= config.min_pair_matches:
            verified.append((int(i), int(j), m))
    t_matching = clock.lap()
    say(f"peer: {len(pairs)} pose-proximity pairs, {len(verified)} with >= {config.min_pair_matches} verified "
        f"matches ({sum(len(v[2]) for v in verified)} of {raw_total}; {t_matching[0] - t_features[0]:.0f} s)")

    tmp = tempfile.TemporaryDirectory(prefix="cyberloc_peer_") if work_dir is None else None
    root = Path(tmp.name if tmp is not None else work_dir)  # type: ignore[arg-type]
    try:
        root.mkdir(parents=True, exist_ok=True)
        db_path = root / "database.db"
        if db_path.exists():
            db_path.unlink()
        model_dir = root / "model"
        model_dir.mkdir(exist_ok=True)
        # Errors only: the triangulator warns once per image that it cannot read it to colour the
        # points (the images are in the bags, not on disk; colours are not used).
        with _quiet_colmap(pycolmap, level=2):
            db = pycolmap.Database.open(db_path)
            try:
                for cam in rec.cameras.values():
                    db.write_camera(cam, use_camera_id=True)
                for rig in rec.rigs.values():
                    db.write_rig(rig, use_rig_id=True)
                for frame in rec.frames.values():
                    db.write_frame(frame, use_frame_id=True)
                for image_id in sorted(rec.images):
                    db.write_image(rec.images[image_id], use_image_id=True)
                    db.write_keypoints(image_id, uvs[image_id - 1].astype(np.float32))
                for i, j, m in verified:
                    mm = m.astype(np.uint32)
                    db.write_matches(i + 1, j + 1, mm)
                    geometry = pycolmap.TwoViewGeometry()
                    geometry.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
                    geometry.inlier_matches = mm
                    db.write_two_view_geometry(i + 1, j + 1, geometry)
            finally:
                db.close()
            opts = pycolmap.IncrementalPipelineOptions()
            opts.extract_colors = False
            opts.num_threads = int(config.num_threads)
            opts.random_seed = int(config.seed)
            opts.triangulation.min_angle = float(config.triangulation_min_angle_deg)
            opts.triangulation.random_seed = int(config.seed)
            tri = pycolmap.triangulate_points(rec, db_path, root, model_dir, clear_points=True, options=opts,
                                              refine_intrinsics=False)
    finally:
        if tmp is not None:
            tmp.cleanup()
    t_tri = clock.lap()
    point_of_kp = []
    for image_id in range(1, len(names) + 1):
        img = tri.images[image_id]
        ids = np.array([p.point3D_id if p.has_point3D() else -1 for p in img.points2D], np.int64)
        if len(ids) != len(uvs[image_id - 1]):
            raise PeerError(f"reference image {names[image_id - 1]}: the triangulated model has {len(ids)} "
                            f"keypoints, the extractor gave {len(uvs[image_id - 1])}")
        point_of_kp.append(ids)
    points = {int(pid): np.asarray(p.xyz, np.float64) for pid, p in tri.points3D.items()}
    say(f"peer: triangulated {len(points)} points, mean track length {tri.compute_mean_track_length():.2f}, "
        f"mean reprojection error {tri.compute_mean_reprojection_error():.2f} px ({t_tri[0] - t_matching[0]:.0f} s)")

    vocabulary = database = None
    if "vlad" in config.retrievals:
        all_desc = np.concatenate(descs)
        vocabulary = learn_vocabulary(all_desc, k=config.vlad_clusters, seed=config.seed,
                                      max_samples=config.vlad_samples)
        database = RetrievalDatabase(np.stack([vlad(d, vocabulary) for d in descs]), np.asarray(stamps, np.int64))
    t_total = clock.lap()
    stats = {
        "reference_images": len(names), "reference_sessions": session_names,
        "features_per_image_mean": float(np.mean([len(u) for u in uvs])),
        "pairs": int(len(pairs)), "verified_pairs": len(verified),
        "raw_matches": int(raw_total), "verified_matches": int(sum(len(v[2]) for v in verified)),
        "points3d": len(points), "observations": int(tri.compute_num_observations()),
        "mean_track_length": float(tri.compute_mean_track_length()),
        "mean_reprojection_error_px": float(tri.compute_mean_reprojection_error()),
        "build_wall_s": t_total[0], "build_cpu_s": t_total[1],
        "stage_wall_s": {"features": t_features[0], "matching": t_matching[0] - t_features[0],
                         "triangulation": t_tri[0] - t_matching[0], "vlad": t_total[0] - t_tri[0]},
        "stage_cpu_s": {"features": t_features[1], "matching": t_matching[1] - t_features[1],
                        "triangulation": t_tri[1] - t_matching[1], "vlad": t_total[1] - t_tri[1]},
        "model_dir": None if work_dir is None else str(Path(work_dir) / "model"),
    }
    return PeerModel(reconstruction=tri, names=names, sessions=sess_of, stamps_ns=np.asarray(stamps, np.int64),
                     world_from_cam=world_from_cam, uv=uvs, descriptors=descs, point_of_kp=point_of_kp,
                     points_xyz=points, vocabulary=vocabulary, database=database, stats=stats)


def oracle_top_k(model: PeerModel, world_from_cam_true: np.ndarray, k: int) -> np.ndarray:
    """Rows of the `k` reference images whose true camera centres are nearest the query's true one."""
    d = np.linalg.norm(model.centres - np.asarray(world_from_cam_true)[:3, 3], axis=1)
    return np.argsort(d, kind="stable")[:k].astype(np.int64)


@dataclass(frozen=True, kw_only=True)
class FrameSolve:
    """One query frame's peer result for one retrieval."""

    world_from_cam: np.ndarray | None
    rows: np.ndarray
    correspondences: int
    inliers: int
    failure: str | None = None


def localize_query(model: PeerModel, uv: np.ndarray, descriptors: np.ndarray, rows: np.ndarray, camera: Any,
                   config: PeerConfig) -> FrameSolve:
    """Match the query's features to reference images `rows`, lift to 2D-3D, solve with LO-RANSAC + refinement."""
    pycolmap = _pycolmap()
    pairs = set()
    for r in rows:
        m = match_descriptors(descriptors, model.descriptors[int(r)], ratio=config.match_ratio, mutual=True)
        if not len(m):
            continue
        pid = model.point_of_kp[int(r)][m[:, 1]]
        ok = pid >= 0
        pairs.update(zip(m[ok, 0].tolist(), pid[ok].tolist()))
    if len(pairs) < 4:
        return FrameSolve(world_from_cam=None, rows=rows, correspondences=len(pairs), inliers=0,
                          failure=f"{len(pairs)} 2D-3D correspondences (need 4)")
    ordered = sorted(pairs)
    p2d = uv[np.array([q for q, _ in ordered])]
    p3d = np.stack([model.points_xyz[p] for _, p in ordered])
    est = pycolmap.AbsolutePoseEstimationOptions()
    est.ransac.max_error = config.ransac_threshold_px(camera.width)
    est.ransac.random_seed = int(config.seed)
    est.ransac.num_threads = int(config.num_threads)
    ret = pycolmap.estimate_and_refine_absolute_pose(p2d, p3d, camera, est, pycolmap.AbsolutePoseRefinementOptions())
    if ret is None:
        return FrameSolve(world_from_cam=None, rows=rows, correspondences=len(ordered), inliers=0,
                          failure="LO-RANSAC found no pose")
    cam_from_world = np.eye(4)
    cam_from_world[:3, :] = ret["cam_from_world"].matrix()
    return FrameSolve(world_from_cam=invert_transform(cam_from_world), rows=rows, correspondences=len(ordered),
                      inliers=int(ret["num_inliers"]))


@dataclass(frozen=True, kw_only=True)
class PeerResult:
    """The peer's poses and scores on the query's ground-truth frames, in the first reference's map frame."""

    anchor: GeodeticAnchor
    stamps_ns: tuple[int, ...]
    poses: dict[str, dict[int, np.ndarray]]  # retrieval -> stamp -> world_from_cam0
    recall: dict[str, Recall]
    seconds_per_frame: dict[str, dict[str, float]]  # retrieval -> {"wall": .., "cpu": ..}
    per_frame: dict[str, dict[str, list[Any]]]  # retrieval -> rows, inliers, correspondences, failure
    model: dict[str, Any]
    config: PeerConfig

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {
            "geodetic_anchor": self.anchor.to_dict(), "ecef_from_map": self.anchor.ecef_from_map.tolist(),
            "frames": len(self.stamps_ns), "stamps_ns": list(self.stamps_ns),
            "rows": {row_name(r, self.config.top_k): {**self.recall[r].to_dict(),
                                                      "seconds_per_frame": self.seconds_per_frame[r]}
                     for r in self.recall},
            "per_frame": {row_name(r, self.config.top_k): {**v, "position_error_m": [
                None if not np.isfinite(e) else float(e) for e in self.recall[r].translation_errors_m]}
                for r, v in self.per_frame.items()},
            "model": self.model, "config": asdict(self.config),
        }


def _query_frames(query: Path | str, ground_truth: Path | str, anchor: GeodeticAnchor,
                  config: PeerConfig) -> tuple[Any, dict[int, np.ndarray], list[int]]:
    try:
        session = load_session(query, ground_truth=False, anchor=anchor)
    except SessionError as exc:
        raise PeerError(f"query bag {query}: {exc}") from exc
    try:
        gt = load_session(ground_truth, images=False, anchor=anchor).map_from_cam0_gt
    except SessionError as exc:
        raise PeerError(f"ground-truth bag {ground_truth}: {exc}") from exc
    stamps = sorted(ns for ns in gt if ns in session.images0)
    if not stamps:
        raise PeerError(f"no cam0 image of query bag {query} has a /ground_truth/pose in {ground_truth} "
                        f"({len(gt)} ground-truth poses); pass the query's ground-truth bag with --ground-truth")
    stamps = stamps[:: config.every]
    if config.max_frames is not None:
        stamps = stamps[: config.max_frames]
    return session, {ns: gt[ns] for ns in stamps}, stamps


def run_peer(references: Sequence[Path | str], query: Path | str, ground_truth: Path | str | None,
             config: PeerConfig | None = None, *, work_dir: Path | str | None = None,
             echo: Callable[[str], None] | None = print) -> PeerResult:
    """The peer on the query's ground-truth frames: model from `references` (bags with ground truth),
    VLAD and oracle retrieval, pycolmap absolute pose; scored against `ground_truth` (default the query bag).

    Everything is expressed in the first reference bag's map frame (its geodetic anchor), as the
    product expresses its poses in the first map's."""
    from cyberloc_ros.bagio import ANCHOR_KEY, BagError, open_bag

    cfg = config or PeerConfig()
    if not references:
        raise PeerError("no reference bags given; pass the reference sessions' bags (with ground truth)")
    try:
        with open_bag(Path(references[0])) as b:
            if ANCHOR_KEY not in b.custom_data:
                raise PeerError(f"reference bag {references[0]} has no {ANCHOR_KEY}; convert it with "
                                "`cyberloc convert`")
            anchor = GeodeticAnchor.from_dict(json.loads(b.custom_data[ANCHOR_KEY]))
    except BagError as exc:
        raise PeerError(f"reference bag {references[0]}: {exc}") from exc
    gt_bag = ground_truth if ground_truth is not None else query
    session, gt, stamps = _query_frames(query, gt_bag, anchor, cfg)  # before the long model build: bad input first
    model = build_reference_model(references, cfg, anchor=anchor, work_dir=work_dir, echo=echo)
    pycolmap = _pycolmap()
    camera = _colmap_camera(pycolmap, session.rig.cam0, 1)
    poses: dict[str, dict[int, np.ndarray]] = {r: {} for r in cfg.retrievals}
    per_frame: dict[str, dict[str, list[Any]]] = {r: {"rows": [], "inliers": [], "correspondences": [],
                                                     "failure": []} for r in cfg.retrievals}
    spent = {r: [0.0, 0.0] for r in cfg.retrievals}
    t_start = time.perf_counter()
    with _quiet_colmap(pycolmap):
        extractor = _sift(pycolmap, cfg)
        for k, ns in enumerate(stamps):
            # The localizer sees only the images; gt[ns] is read for the oracle's retrieval and for scoring.
            clock = _Clock()
            uv, desc = _extract(extractor, pycolmap, session.images0.pop(ns))
            feat_wall, feat_cpu = clock.lap()
            for r in cfg.retrievals:
                c = _Clock()
                if r == "vlad":
                    assert model.vocabulary is not None and model.database is not None
                    rows, _ = model.database.search(vlad(desc, model.vocabulary), cfg.top_k)
                else:
                    rows = oracle_top_k(model, gt[ns], cfg.top_k)
                solve = localize_query(model, uv, desc, rows, camera, cfg)
                w, cpu = c.lap()
                spent[r][0] += feat_wall + w
                spent[r][1] += feat_cpu + cpu
                if solve.world_from_cam is not None:
                    poses[r][ns] = solve.world_from_cam
                per_frame[r]["rows"].append([model.names[int(i)] for i in solve.rows])
                per_frame[r]["inliers"].append(solve.inliers)
                per_frame[r]["correspondences"].append(solve.correspondences)
                per_frame[r]["failure"].append(solve.failure)
            if echo is not None and (k + 1) % 25 == 0:
                echo(f"  peer: {k + 1}/{len(stamps)} query frames, {time.perf_counter() - t_start:.0f} s")
    session.images0.clear()
    session.images1.clear()
    n = max(len(stamps), 1)
    recall = {r: evaluate_poses(row_name(r, cfg.top_k), poses[r], gt) for r in cfg.retrievals}
    return PeerResult(anchor=anchor, stamps_ns=tuple(stamps), poses=poses, recall=recall,
                      seconds_per_frame={r: {"wall": spent[r][0] / n, "cpu": spent[r][1] / n} for r in cfg.retrievals},
                      per_frame=per_frame, model=model.stats, config=cfg)


# ---------------------------------------------------------------------------- the graph's row


def _children_cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return float(ru.ru_utime + ru.ru_stime)


def run_graph(map_dirs: Sequence[Path | str], query: Path | str, run_dir: Path | str, *, domain_id: int | None = None,
              stall_timeout_s: float = 60.0) -> dict[str, Any]:
    """``cyberloc localize --rate 0`` (every frame, back-pressure: deterministic) on `query` into `run_dir`;
    returns its exit code, wall time and the CPU seconds of the whole run (every node process included)."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    # A private domain reserved for the run (--isolated) unless one is asked for.
    domain_args = ["--isolated"] if domain_id is None else ["--domain-id", str(domain_id)]
    cmd = [sys.executable, "-m", "cyberloc_ros.cli", "localize", "--maps", *map(str, map_dirs), "--bag", str(query),
           "--out", str(run_dir), "--rate", "0", "--stall-timeout", str(stall_timeout_s), "--no-record", *domain_args]
    cpu0, t0 = _children_cpu_s(), time.perf_counter()
    with (run_dir / "localize.log").open("w") as log:
        rc = subprocess.call(cmd, stdout=log, stderr=subprocess.STDOUT)
    return {"exit_code": rc, "wall_s": time.perf_counter() - t0, "cpu_s": _children_cpu_s() - cpu0,
            "domain_id": domain_id, "command": cmd}


def graph_row(run_dir: Path | str, ground_truth: Path | str, stamps_ns: Sequence[int]) -> tuple[Recall, dict[str, Any]]:
    """The graph run's streamed poses (poses.tum, its report's map frame) scored on exactly `stamps_ns`
    (a frame without a pose is a miss), with what the run says about itself."""
    run_dir = Path(run_dir)
    if not (run_dir / "report.json").is_file() or not (run_dir / "poses.tum").is_file():
        raise PeerError(f"{run_dir} is not a finished `cyberloc localize` run (no report.json / poses.tum); "
                        "pass the --out folder of a localize run, or leave --graph-run out to run it here")
    rep = json.loads((run_dir / "report.json").read_text())
    anchor = GeodeticAnchor.from_dict(rep["geodetic_anchor"])
    gt_all = load_session(ground_truth, images=False, anchor=anchor).map_from_cam0_gt
    missing = [ns for ns in stamps_ns if ns not in gt_all]
    if missing:
        raise PeerError(f"{len(missing)} of the peer's frames have no ground truth in {ground_truth}")
    gt = {int(ns): gt_all[int(ns)] for ns in stamps_ns}
    given = {int(f["stamp_ns"]) for f in rep.get("frames", [])}
    published = int(rep.get("frames_published") or 0)
    info = {"run_dir": str(run_dir), "geodetic_anchor": rep["geodetic_anchor"],
            "frames_given_of_evaluated": sum(1 for ns in gt if ns in given) if given else None,
            "frames_published": published, "run_s": rep.get("run_s"), "graph_ready_s": rep.get("graph_ready_s"),
            "tracking": rep.get("tracking"), "rate": rep.get("rate"), "every": rep.get("every"),
            "wall_s_per_frame": (float(rep["run_s"]) / published if published and rep.get("run_s") else None)}
    return evaluate_poses(GRAPH_ROW, read_tum(run_dir / "poses.tum"), gt), info


# ---------------------------------------------------------------------------- the benchmark


def format_markdown(result: Mapping[str, Any]) -> str:
    """Graph and peer side by side on the same frames: recall, median error, seconds per frame; the model."""
    rows: dict[str, Any] = result["rows"]
    head = ("| method | frames | poses | " + " | ".join(f"{t:g} m" for t in THRESHOLDS_M)
            + " | median err (cm / deg) | s/frame wall | s/frame CPU |")
    lines = [f"### Peer (hloc-style, pycolmap {result.get('pycolmap_version', '?')}) and graph on the same "
             f"{result['frames']} query frames", "", head, "|---|" + "---|" * (len(THRESHOLDS_M) + 5)]
    fmt = lambda v, spec: "-" if v is None else format(v, spec)  # noqa: E731
    for name, r in rows.items():
        te, re = r["translation_error_m"]["median"], r["rotation_error_deg"]["median"]
        med = "-" if te is None else f"{100 * te:.1f} / {re:.2f}"
        sp = r.get("seconds_per_frame") or {}
        lines.append(f"| {name} | {r['frames']} | {r['localized']} | "
                     + " | ".join(f"{100 * r['recall'][f'{t:g}m']:.1f}" for t in THRESHOLDS_M)
                     + f" | {med} | {fmt(sp.get('wall'), '.3f')} | {fmt(sp.get('cpu'), '.3f')} |")
    m = result["peer"]["model"]
    sw, sc = m["stage_wall_s"], m["stage_cpu_s"]
    lines += ["", f"Peer model: {m['reference_images']} reference images of {len(m['reference_sessions'])} sessions "
                  f"({m['features_per_image_mean']:.0f} SIFT features each), {m['verified_pairs']} of {m['pairs']} "
                  f"pose-proximity pairs verified, {m['points3d']} points, mean track length "
                  f"{m['mean_track_length']:.2f}, mean reprojection error {m['mean_reprojection_error_px']:.2f} px; "
                  f"built in {m['build_wall_s']:.0f} s wall / {m['build_cpu_s']:.0f} s CPU (features "
                  f"{sw['features']:.0f} / {sc['features']:.0f}, matching {sw['matching']:.0f} / {sc['matching']:.0f}, "
                  f"triangulation {sw['triangulation']:.0f} / {sc['triangulation']:.0f}, VLAD {sw['vlad']:.0f} / "
                  f"{sc['vlad']:.0f} s)."]
    g = result.get("graph")
    if g:
        given = g.get("frames_given_of_evaluated")
        lines.append(f"Graph: `cyberloc localize` run {g['run_dir']} (rate {g.get('rate')}, "
                     f"{'tracking' if g.get('tracking') else 'every frame localized'}); s/frame wall = replay time / "
                     f"{g.get('frames_published')} frames published"
                     + (f", CPU = every process of the run incl. start-up / frames published" if
                        g.get("cpu_s") is not None else ", CPU not measured (a given run)")
                     + ("" if given is None or given == result["frames"] else
                        f"; the run was given {given} of these frames, the others count as misses") + ".")
    la = result.get("load_average_1_5_15")
    if la:
        lines.append(f"Load average (1 min) before / after: {la['before'][0]:.1f} / {la['after'][0]:.1f} "
                     f"on {os.cpu_count()} CPUs; timings depend on it.")
    return "\n".join(lines)


def run_peer_benchmark(references: Sequence[Path | str], query: Path | str, out_dir: Path | str, *,
                       ground_truth: Path | str | None = None, maps: Sequence[Path | str] | None = None,
                       graph_run: Path | str | None = None, graph: bool = True, domain_id: int | None = None,
                       config: PeerConfig | None = None, extra: Mapping[str, Any] | None = None,
                       echo: Callable[[str], None] | None = print) -> dict[str, Any]:
    """`cyberloc bench peer`: the peer, and the graph (`graph_run`, or a fresh `cyberloc localize --rate 0` on
    `maps`) scored on the same frames; writes OUT/peer.json and OUT/peer.md and returns the JSON."""
    cfg = config or PeerConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    gt_bag = Path(ground_truth) if ground_truth is not None else Path(query)
    if graph and graph_run is None and not maps:
        raise PeerError("the graph's row needs maps (--maps, built by `cyberloc map` from the same reference bags) "
                        "or a finished run (--graph-run); or leave the graph out (--no-graph)")
    load_before = os.getloadavg()
    peer = run_peer(references, query, gt_bag, cfg, work_dir=out / "peer_model", echo=echo)
    result: dict[str, Any] = {
        "pycolmap_version": _pycolmap().__version__, "references": [str(r) for r in references],
        "query": str(query), "ground_truth": str(gt_bag), "frames": len(peer.stamps_ns),
        "thresholds_m": list(THRESHOLDS_M), **dict(extra or {}),
    }
    rows: dict[str, Any] = {}
    if graph:
        run_info: dict[str, Any] = {}
        if graph_run is None:
            run_dir = out / "peer_graph" / "run"
            if echo is not None:
                echo(f"graph: cyberloc localize --rate 0 on {len(maps or [])} maps into {run_dir}")
            run_info = run_graph(maps or [], query, run_dir, domain_id=domain_id)
            graph_run = run_dir
            if run_info["exit_code"] not in (0, 1):
                raise PeerError(f"cyberloc localize exited with {run_info['exit_code']}; see "
                                f"{run_dir / 'localize.log'}")
        recall, info = graph_row(graph_run, gt_bag, peer.stamps_ns)
        info.update({k: run_info[k] for k in ("exit_code", "wall_s", "cpu_s", "domain_id") if k in run_info})
        published = info.get("frames_published") or 0
        cpu = run_info.get("cpu_s")
        rows[GRAPH_ROW] = {**recall.to_dict(), "seconds_per_frame": {
            "wall": info.get("wall_s_per_frame"), "cpu": cpu / published if cpu is not None and published else None}}
        result["graph"] = info
        result["graph_per_frame_position_error_m"] = [None if not np.isfinite(e) else float(e)
                                                      for e in recall.translation_errors_m]
    peer_d = peer.to_dict()
    rows.update(peer_d.pop("rows"))
    result["rows"] = rows
    result["peer"] = peer_d
    result["load_average_1_5_15"] = {"before": list(load_before), "after": list(os.getloadavg())}
    text = format_markdown(result)
    write_result(out / "peer.json", result, markdown=text,
                 title=f"External peer (hloc-style, pycolmap) beside the graph: query {Path(query).name}")
    (out / "peer.md").write_text(text + "\n")
    if echo is not None:
        echo(text)
        echo(f"\nwrote {out / 'peer.json'} and {out / 'peer.md'}")
    return result
