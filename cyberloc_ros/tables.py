"""Topic names and the typed tables the nodes exchange (carried as sensor_msgs/PointCloud2 by msg_bridges).

Every table message's header is the query image's header (stamp = frame id in ns), so nodes
synchronise by stamp. Map indices refer to the order of the shared ``maps`` parameter. Stamps
other than the header's are split into (sec, nanosec) uint32 columns: PointCloud2 has no int64.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from cyberloc_ros.consensus import Decision
from cyberloc_ros.features import Features
from cyberloc_ros.geometry import UNIT_QUAT_TOL, quat_xyzw_from_rotmat, transform_from_tq
from cyberloc_ros.localization import Correspondences, LoadedMap, MapRetrieval
from cyberloc_ros.records import Candidate, TwoViewMatches

__all__ = [
    "CANDIDATES",
    "CANDIDATE_DTYPE",
    "CANDIDATE_INLIERS",
    "CLOCK",
    "CORRESPONDENCES",
    "CORRESPONDENCE_DTYPE",
    "DIAGNOSTICS",
    "DIAGNOSTICS_QOS_DEPTH",
    "FAILURE_CODES",
    "FEATURES",
    "FRAME_DONE",
    "GNSS_FIX",
    "GROUND_TRUTH",
    "GROUND_TRUTH_INTERPOLATED",
    "IMAGE0",
    "IMAGE1",
    "IMAGE_TOPICS",
    "IMU",
    "INFO0",
    "INFO1",
    "INFO_TOPICS",
    "INLIER_DTYPE",
    "KEYFRAMES",
    "KEYFRAME_CANDIDATES",
    "KEYFRAME_DTYPE",
    "KEYFRAME_INLIERS",
    "KIND_CODES",
    "MAX_KEYPOINTS",
    "MAX_MAPS",
    "MAX_TABLE_ROWS",
    "ODOMETRY",
    "POSE",
    "POSE_ODOMETRY",
    "POSE_PATH",
    "REPLAY_RELEASE",
    "RETRIEVAL",
    "RETRIEVAL_DTYPE",
    "SELECTED",
    "SELECTED_DTYPE",
    "SELECTED_INLIERS",
    "TABLE_QOS_DEPTH",
    "TABLE_TOPICS",
    "TF",
    "TF_STATIC",
    "TRACKS",
    "TRACK_DTYPE",
    "TableError",
    "TableLimits",
    "candidates_from_tables",
    "check_table",
    "correspondences_from_table",
    "correspondences_to_table",
    "decision_to_tables",
    "features_from_table",
    "features_to_table",
    "retrieval_from_table",
    "retrieval_to_table",
    "selected_from_tables",
    "candidates_to_tables",
    "tracks_from_table",
    "tracks_to_table",
    "features_dtype",
    "prior_from_table",
    "prior_to_table",
    "table_dtypes",
    "table_row_cap",
]

IMAGE0, IMAGE1 = "/cam0/image_rect", "/cam1/image_rect"
INFO0, INFO1 = "/cam0/camera_info", "/cam1/camera_info"
ODOMETRY = "/slam/odometry"
RETRIEVAL = "/cyberloc/retrieval"
FEATURES = "/cyberloc/features"  # the query's cam0 local features, extracted once by the retrieval node
CORRESPONDENCES = "/cyberloc/correspondences"
TRACKS = "/cyberloc/tracks"
CANDIDATES = "/cyberloc/candidates"
CANDIDATE_INLIERS = "/cyberloc/candidate_inliers"
SELECTED = "/cyberloc/selected"
SELECTED_INLIERS = "/cyberloc/selected_inliers"
POSE = "/cyberloc/pose"
# The refiner's other outputs for the user: the same poses as nav_msgs/Odometry and the drive's nav_msgs/Path
POSE_ODOMETRY = "/cyberloc/odometry"
POSE_PATH = "/cyberloc/path"
DIAGNOSTICS = "/diagnostics"  # every node's diagnostic_msgs/DiagnosticArray
# KEEP_LAST depths of the RELIABLE, VOLATILE topics: tables and the refiner's outputs (node parameter
# table_qos_depth), and /diagnostics
TABLE_QOS_DEPTH = 20
DIAGNOSTICS_QOS_DEPTH = 10
# Tracking mode: the pnp node asks for a frame's full localization, with its tracked prior pose per map
KEYFRAMES = "/cyberloc/keyframes"
# ... and the matcher answers with the keyframe's full candidates (tables as /cyberloc/candidates)
KEYFRAME_CANDIDATES = "/cyberloc/keyframe_candidates"
KEYFRAME_INLIERS = "/cyberloc/keyframe_inliers"
FRAME_DONE = "/cyberloc/frame_done"  # std_msgs/Header per finished frame: the replay's back-pressure ack
# The run tells the replay which unacknowledged frames the graph lost (in a crashed node, once it is back).
REPLAY_RELEASE = "/cyberloc/replay_release"
IMAGE_TOPICS, INFO_TOPICS = (IMAGE0, IMAGE1), (INFO0, INFO1)
# What else a converted bag carries: ground truth (keyframes; every frame), IMU, GNSS fixes
GROUND_TRUTH = "/ground_truth/pose"
GROUND_TRUTH_INTERPOLATED = "/ground_truth/pose_interpolated"
IMU = "/imu"
GNSS_FIX = "/gnss/fix"
# ROS topics the graph publishes or reads: the replay's clock, the refiner's map -> odom transform
CLOCK = "/clock"
TF, TF_STATIC = "/tf", "/tf_static"

KIND_CODES = {"sfm": 0, "slam": 1, "dense": 2, "disparity": 3}
FAILURE_CODES = {None: 0, "no retrieval match": 1, "too few 2D-3D matches": 2, "PnP failed": 3, "other": 4}

RETRIEVAL_DTYPE = np.dtype([("map", "<u4"), ("db_row", "<u4"), ("score", "<f4")])
CORRESPONDENCE_DTYPE = np.dtype([
    ("map", "<u4"), ("kind", "u1"), ("camera", "u1"), ("u", "<f4"), ("v", "<f4"), ("x", "<f8"), ("y", "<f8"),
    ("z", "<f8"), ("point_id", "<i4"), ("db_row", "<u4"), ("score", "<f4"), ("query_kp", "<u4"),
])
TRACK_DTYPE = np.dtype([("prev_sec", "<u4"), ("prev_nanosec", "<u4"), ("u_prev", "<f4"), ("v_prev", "<f4"),
                        ("u", "<f4"), ("v", "<f4")])
CANDIDATE_DTYPE = np.dtype([
    ("map", "<u4"), ("ok", "u1"), ("failure", "u1"), ("num_inliers", "<u4"), ("tx", "<f8"), ("ty", "<f8"),
    ("tz", "<f8"), ("qx", "<f8"), ("qy", "<f8"), ("qz", "<f8"), ("qw", "<f8"),
])
# one row per map with a prior pose (map from cam0); an empty table asks for a keyframe without prior
KEYFRAME_DTYPE = np.dtype([("map", "<u4"), ("tx", "<f8"), ("ty", "<f8"), ("tz", "<f8"), ("qx", "<f8"),
                           ("qy", "<f8"), ("qz", "<f8"), ("qw", "<f8")])
INLIER_DTYPE = np.dtype([("map", "<u4"), ("u", "<f4"), ("v", "<f4"), ("x", "<f8"), ("y", "<f8"), ("z", "<f8")])
SELECTED_DTYPE = np.dtype([
    ("map", "<i4"), ("score", "<f8"), ("num_inliers", "<u4"), ("tx", "<f8"), ("ty", "<f8"), ("tz", "<f8"),
    ("qx", "<f8"), ("qy", "<f8"), ("qz", "<f8"), ("qw", "<f8"),
])


class TableError(ValueError):
    """A table whose columns or values do not fit the receiving stage (the message names the topic).

    ``topic``, ``field`` and ``reason`` (a short category: "fields", "dtype", "layout",
    "too_large", "nonfinite", "range", "pose", "stamp", ...) say what was wrong; nodes count a
    dropped message under its topic and reason on /diagnostics.
    """

    def __init__(self, message: str, *, topic: str = "", field: str = "", reason: str = "invalid") -> None:
        super().__init__(message)
        self.topic, self.field, self.reason = topic, field, reason


# ---------------------------------------------------------------------------- validation of received tables

# Caps on what a table can hold, from what the graph's nodes can produce: a features table has at most
# the extractor's max_keypoints rows (nodes refuse a max_keypoints above MAX_KEYPOINTS); a candidates or
# keyframes table one row per map (at most MAX_MAPS maps); a correspondence table one row per
# (map, kind, camera, retrieved frame, query keypoint) that passed the mutual ratio test, which stays
# far below MAX_TABLE_ROWS (the ratio test keeps at most a few per query keypoint); no table has more.
MAX_KEYPOINTS = 65_536
MAX_MAPS = 1024
MAX_TABLE_ROWS = 1 << 21
MAX_COORDINATE = 1e8  # metres (map points, poses) and pixels: beyond it a value is not a measurement
_NS = 1_000_000_000
_INT32_MAX = 2**31 - 1

# topic -> schema name (the keyframe results share the candidates' schemas)
TABLE_TOPICS: dict[str, str] = {
    FEATURES: "features", RETRIEVAL: "retrieval", CORRESPONDENCES: "correspondences", TRACKS: "tracks",
    CANDIDATES: "candidates", CANDIDATE_INLIERS: "inliers", KEYFRAME_CANDIDATES: "candidates",
    KEYFRAME_INLIERS: "inliers", SELECTED: "selected", SELECTED_INLIERS: "inliers", KEYFRAMES: "keyframes",
}


@dataclass(frozen=True, kw_only=True)
class TableLimits:
    """What a receiving node knows about valid tables: its maps and its features' descriptors.

    None means unknown: map indices are then only checked against MAX_MAPS, database rows only
    for being non-negative, descriptor sizes not at all.
    """

    num_maps: int | None = None
    frames_per_map: tuple[int, ...] | None = None
    descriptor_size: int | None = None
    max_keypoints: int = MAX_KEYPOINTS
    max_rows: int = MAX_TABLE_ROWS

    def __post_init__(self) -> None:
        if self.frames_per_map is not None and self.num_maps is not None and len(self.frames_per_map) != self.num_maps:
            raise TableError(f"TableLimits: {len(self.frames_per_map)} frame counts for {self.num_maps} maps")
        if not 0 < self.max_keypoints <= MAX_KEYPOINTS:
            raise TableError(f"max_keypoints={self.max_keypoints}; the graph's tables take 1..{MAX_KEYPOINTS} "
                             "keypoints per image (lower the extractor's max_keypoints)")

    @classmethod
    def of_maps(cls, maps: Sequence[Any], **kw: Any) -> "TableLimits":
        """Limits of a node holding `maps` (LoadedMap): their count, frames and vocabulary's descriptor size."""
        desc = int(maps[0].vocabulary.centroids.shape[1]) if maps else None
        return cls(num_maps=len(maps), frames_per_map=tuple(int(m.num_frames) for m in maps),
                   descriptor_size=desc, **kw)

    @property
    def maps_cap(self) -> int:
        """Number of valid map indices."""
        return MAX_MAPS if self.num_maps is None else self.num_maps


def table_dtypes(topic: str, limits: TableLimits) -> tuple[np.dtype, ...]:
    """The dtypes a table of `topic` may have (features: uint8 or float32 descriptors of the maps' size)."""
    schema = _schema(topic)
    if schema == "features":
        if limits.descriptor_size is None:
            raise TableError(f"{topic}: the receiving node does not know the descriptor size", topic=topic)
        return (features_dtype(limits.descriptor_size, "u1"), features_dtype(limits.descriptor_size, "<f4"))
    return (_DTYPES[schema],)


def table_row_cap(topic: str, limits: TableLimits) -> int:
    """The most rows a table of `topic` can have (see MAX_TABLE_ROWS)."""
    schema = _schema(topic)
    if schema == "features":
        return min(limits.max_keypoints, limits.max_rows)
    if schema in ("candidates", "keyframes"):
        return limits.maps_cap
    if schema == "selected":
        return 1
    if schema == "retrieval" and limits.frames_per_map is not None:
        return min(sum(limits.frames_per_map), limits.max_rows)
    return limits.max_rows


def _schema(topic: str) -> str:
    try:
        return TABLE_TOPICS[topic]
    except KeyError:
        raise TableError(f"{topic!r} is not a table topic of the graph ({sorted(TABLE_TOPICS)})", topic=topic) from None


def _bad(topic: str, field: str, reason: str, problem: str) -> TableError:
    return TableError(f"{topic}: {problem}; the publisher is not this graph's node of {topic}, or the nodes "
                      f"were given different 'maps' or parameters", topic=topic, field=field, reason=reason)


def _finite(table: np.ndarray, topic: str, names: Sequence[str], bound: float = MAX_COORDINATE,
            rows: np.ndarray | None = None) -> None:
    for name in names:
        with np.errstate(invalid="ignore"):  # signalling NaN bit patterns of float32 columns
            col = np.asarray(table[name], np.float64)
        if rows is not None:
            col = col[rows]
        if col.size and not np.all(np.isfinite(col)):
            raise _bad(topic, name, "nonfinite", f"column {name!r} has non-finite values")
        if col.size and float(np.abs(col).max()) > bound:
            raise _bad(topic, name, "range", f"column {name!r} has |value| {float(np.abs(col).max()):.3g} "
                                             f"above {bound:g}")


def _in_range(table: np.ndarray, topic: str, name: str, low: int, high: int, what: str) -> None:
    col = np.asarray(table[name], np.int64)
    if col.size and (int(col.min()) < low or int(col.max()) >= high):
        bad = int(col.min()) if int(col.min()) < low else int(col.max())
        raise _bad(topic, name, "range", f"{name} {bad} is outside [{low}, {high}) ({what})")


def _check_map_column(table: np.ndarray, topic: str, limits: TableLimits) -> None:
    if len(table) and int(np.asarray(table["map"], np.int64).max()) >= limits.maps_cap:
        raise TableError(f"{topic}: map index {int(table['map'].max())} but only {limits.maps_cap} maps are loaded; "
                         "give every node the same 'maps' list", topic=topic, field="map", reason="range")
    _in_range(table, topic, "map", 0, limits.maps_cap, f"{limits.maps_cap} maps")


def _check_db_rows(table: np.ndarray, topic: str, limits: TableLimits) -> None:
    rows = np.asarray(table["db_row"], np.int64)
    if limits.frames_per_map is None or not len(rows):
        return
    frames = np.asarray(limits.frames_per_map, np.int64)[np.asarray(table["map"], np.int64)]
    over = rows >= frames
    if over.any():
        i = int(np.argmax(over))
        raise _bad(topic, "db_row", "range", f"db_row {int(rows[i])} of map {int(table['map'][i])}, which has "
                                             f"{int(frames[i])} frames")


def _check_unique(table: np.ndarray, topic: str, names: Sequence[str]) -> None:
    if len(table) > 1:
        keys = np.stack([np.asarray(table[n], np.int64) for n in names], axis=1)
        if len(np.unique(keys, axis=0)) != len(table):
            raise _bad(topic, names[0], "duplicate", f"rows repeat the same {', '.join(names)}")


def _check_poses(table: np.ndarray, topic: str, rows: np.ndarray | None = None) -> None:
    """Finite translations and unit quaternions (within UNIT_QUAT_TOL: rotations orthonormal) in `rows`."""
    _finite(table, topic, ("tx", "ty", "tz"), rows=rows)
    _finite(table, topic, ("qx", "qy", "qz", "qw"), bound=2.0, rows=rows)
    q = np.stack([np.asarray(table[k], np.float64) for k in ("qx", "qy", "qz", "qw")], axis=-1)
    if rows is not None:
        q = q[rows]
    if len(q):
        norm = np.linalg.norm(q, axis=1)
        worst = int(np.argmax(np.abs(norm - 1.0)))
        if abs(float(norm[worst]) - 1.0) > UNIT_QUAT_TOL:
            raise _bad(topic, "qw", "pose", f"a quaternion has norm {float(norm[worst]):.6g} (unit within "
                                            f"{UNIT_QUAT_TOL:g} expected)")


def check_table(table: np.ndarray, topic: str, limits: TableLimits = TableLimits(), *,
                stamp_ns: int | None = None) -> np.ndarray:
    """`table` after checking it is a valid table of `topic`: its schema's dtype, row cap and value domains.

    Value domains: finite pixels, points and poses (under MAX_COORDINATE), unit quaternions, map
    indices below the node's map count, database rows below the map's frame count, codes that
    exist (kind, camera, ok, failure), one row per map where a table has that, and a tracks table's
    previous stamp a valid time before `stamp_ns`. Raises TableError naming the topic and column.
    """
    schema = _schema(topic)
    a = np.asarray(table)
    dtypes = table_dtypes(topic, limits)
    if a.ndim != 1 or a.dtype not in dtypes:
        raise _bad(topic, "", "dtype", f"table {a.shape=} of dtype {a.dtype} but expected (N,) of {dtypes[0]}")
    cap = table_row_cap(topic, limits)
    if len(a) > cap:
        raise _bad(topic, "", "too_large", f"{len(a)} rows, more than the {cap} this table can have")
    _CHECKS[schema](a, topic, limits, stamp_ns)
    return a


def _check_features(a: np.ndarray, topic: str, limits: TableLimits, stamp_ns: int | None) -> None:
    _finite(a, topic, ("u", "v", "score"))
    if a.dtype["desc"].base != np.uint8 and len(a) and not np.all(np.isfinite(a["desc"])):
        raise _bad(topic, "desc", "nonfinite", "column 'desc' has non-finite values")


def _check_retrieval(a: np.ndarray, topic: str, limits: TableLimits, stamp_ns: int | None) -> None:
    _check_map_column(a, topic, limits)
    _check_db_rows(a, topic, limits)
    _finite(a, topic, ("score",))
    _check_unique(a, topic, ("map", "db_row"))


def _check_correspondences(a: np.ndarray, topic: str, limits: TableLimits, stamp_ns: int | None) -> None:
    _check_map_column(a, topic, limits)
    _in_range(a, topic, "kind", 0, len(KIND_CODES), f"kinds {list(KIND_CODES)}")
    _in_range(a, topic, "camera", 0, 2, "cam0 or cam1")
    _in_range(a, topic, "point_id", 0, 2**31 - 1, "a map point")
    _in_range(a, topic, "query_kp", 0, limits.max_keypoints, f"max_keypoints {limits.max_keypoints}")
    _check_db_rows(a, topic, limits)
    _finite(a, topic, ("u", "v", "x", "y", "z", "score"))


def _check_tracks(a: np.ndarray, topic: str, limits: TableLimits, stamp_ns: int | None) -> None:
    _finite(a, topic, ("u_prev", "v_prev", "u", "v"))
    if not len(a):
        return
    sec, nanosec = np.asarray(a["prev_sec"], np.int64), np.asarray(a["prev_nanosec"], np.int64)
    if np.any(sec != sec[0]) or np.any(nanosec != nanosec[0]):
        raise _bad(topic, "prev_sec", "stamp", "rows name different previous frames (one expected)")
    if int(sec[0]) > _INT32_MAX or int(nanosec[0]) >= _NS:
        raise _bad(topic, "prev_nanosec", "stamp", f"previous stamp sec={int(sec[0])}, nanosec={int(nanosec[0])} "
                                                   "is not a valid ROS time")
    prev = int(sec[0]) * _NS + int(nanosec[0])
    if prev <= 0 or (stamp_ns is not None and prev >= stamp_ns):
        raise _bad(topic, "prev_sec", "stamp", f"previous frame {prev} ns is not before the table's own "
                                               f"stamp {stamp_ns} ns")


def _check_candidates(a: np.ndarray, topic: str, limits: TableLimits, stamp_ns: int | None) -> None:
    _check_map_column(a, topic, limits)
    _check_unique(a, topic, ("map",))
    _in_range(a, topic, "ok", 0, 2, "0 or 1")
    _in_range(a, topic, "failure", 0, len(FAILURE_CODES), "a FAILURE_CODES value")
    ok = np.asarray(a["ok"], bool)
    if np.any(~ok & (np.asarray(a["failure"]) == 0)):
        raise _bad(topic, "failure", "range", "a failed row (ok 0) without a failure code")
    _in_range(a, topic, "num_inliers", 0, limits.max_rows + 1, "inliers")
    _check_poses(a, topic, rows=ok)


def _check_inliers(a: np.ndarray, topic: str, limits: TableLimits, stamp_ns: int | None) -> None:
    _check_map_column(a, topic, limits)
    _finite(a, topic, ("u", "v", "x", "y", "z"))


def _check_keyframes(a: np.ndarray, topic: str, limits: TableLimits, stamp_ns: int | None) -> None:
    _check_map_column(a, topic, limits)
    _check_unique(a, topic, ("map",))
    _check_poses(a, topic)


def _check_selected(a: np.ndarray, topic: str, limits: TableLimits, stamp_ns: int | None) -> None:
    if len(a) != 1:
        raise _bad(topic, "", "layout", f"{len(a)} rows; a selection has exactly one")
    _in_range(a, topic, "map", -1, limits.maps_cap, f"-1 (no pose) or one of {limits.maps_cap} maps")
    ok = np.asarray(a["map"]) >= 0
    _in_range(a, topic, "num_inliers", 0, limits.max_rows + 1, "inliers")
    _finite(a, topic, ("score",), bound=np.inf, rows=ok)
    _check_poses(a, topic, rows=ok)


def _set_pose(row: np.void, world_from_cam0: np.ndarray) -> None:
    row["tx"], row["ty"], row["tz"] = world_from_cam0[:3, 3]
    row["qx"], row["qy"], row["qz"], row["qw"] = quat_xyzw_from_rotmat(world_from_cam0[:3, :3])


def _pose_of(row: np.void) -> np.ndarray:
    return transform_from_tq([row["tx"], row["ty"], row["tz"]], [row["qx"], row["qy"], row["qz"], row["qw"]],
                             normalize=True)


def _inlier_table(c: Candidate, map_index: int) -> np.ndarray:
    tab = np.zeros(len(c.uv_inliers), INLIER_DTYPE)
    tab["map"] = map_index
    tab["u"], tab["v"] = c.uv_inliers[:, 0], c.uv_inliers[:, 1]
    tab["x"], tab["y"], tab["z"] = c.points_in_world.T
    return tab


def _failure_code(reason: str | None) -> int:
    if reason is None:
        return 0
    for text, code in FAILURE_CODES.items():
        if text and reason.startswith(text):
            return code
    return FAILURE_CODES["other"]


def candidates_to_tables(candidates: list[Candidate], map_ids: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """(candidates table, inliers table) of one frame's candidates; map ids become indices of `map_ids`."""
    rows = np.zeros(len(candidates), CANDIDATE_DTYPE)
    inliers = []
    for i, c in enumerate(candidates):
        m = map_ids.index(c.map_id)
        rows[i]["map"] = m
        rows[i]["ok"] = c.ok
        rows[i]["failure"] = _failure_code(c.failure)
        rows[i]["num_inliers"] = c.num_inliers
        if c.ok:
            _set_pose(rows[i], c.world_from_cam0)
            inliers.append(_inlier_table(c, m))
    return rows, (np.concatenate(inliers) if inliers else np.zeros(0, INLIER_DTYPE))


def candidates_from_tables(rows: np.ndarray, inliers: np.ndarray, map_ids: list[str], topic: str = CANDIDATES,
                           inliers_topic: str = CANDIDATE_INLIERS) -> list[Candidate]:
    """Inverse of :func:`candidates_to_tables` (failure reasons come back as their category).

    Both tables are checked (:func:`check_table`), and inlier rows must belong to a solved map.
    """
    limits = TableLimits(num_maps=len(map_ids))
    check_table(rows, topic, limits)
    check_table(inliers, inliers_topic, limits)
    solved = np.asarray(rows["map"][rows["ok"] == 1], np.int64)
    if len(inliers) and not np.all(np.isin(np.asarray(inliers["map"], np.int64), solved)):
        raise _bad(inliers_topic, "map", "range", f"inliers of maps {sorted(set(inliers['map'].tolist()))} but "
                                                  f"{topic} solved only {sorted(solved.tolist())}")
    names = {v: k for k, v in FAILURE_CODES.items()}
    out = []
    for r in rows:
        m = int(r["map"])
        if r["ok"]:
            sel = inliers[inliers["map"] == m]
            out.append(Candidate(map_id=map_ids[m], world_from_cam0=_pose_of(r), num_inliers=int(r["num_inliers"]),
                                 uv_inliers=np.stack([sel["u"], sel["v"]], axis=1).astype(np.float64),
                                 points_in_world=np.stack([sel["x"], sel["y"], sel["z"]], axis=1)))
        else:
            out.append(Candidate(map_id=map_ids[m], world_from_cam0=None, num_inliers=int(r["num_inliers"]),
                                 failure=names.get(int(r["failure"])) or "other"))
    return out


def prior_to_table(prior: dict[str, np.ndarray], map_ids: Sequence[str]) -> np.ndarray:
    """A keyframe request's prior poses ({map_id: world_from_cam0}) as a table, in map order."""
    ids = list(map_ids)
    unknown = set(prior) - set(ids)
    if unknown:
        raise TableError(f"{KEYFRAMES}: prior for unknown maps {sorted(unknown)}; maps are {ids}")
    rows = np.zeros(len(prior), KEYFRAME_DTYPE)
    for i, mid in enumerate(sorted(prior, key=ids.index)):
        rows[i]["map"] = ids.index(mid)
        _set_pose(rows[i], np.asarray(prior[mid], np.float64))
    return rows


def prior_from_table(table: np.ndarray, map_ids: Sequence[str], topic: str = KEYFRAMES) -> dict[str, np.ndarray]:
    """Inverse of :func:`prior_to_table`; a bad map index, a repeated map or a non-unit pose is a TableError."""
    check_table(table, topic, TableLimits(num_maps=len(map_ids)))
    return {map_ids[int(r["map"])]: _pose_of(r) for r in table}


def tracks_to_table(matches: TwoViewMatches) -> np.ndarray:
    """2D-2D matches a -> b as a table (a's stamp repeated in every row)."""
    tab = np.zeros(len(matches), TRACK_DTYPE)
    tab["prev_sec"], tab["prev_nanosec"] = divmod(int(matches.stamp_a_ns), 1_000_000_000)
    tab["u_prev"], tab["v_prev"] = matches.uv_a[:, 0], matches.uv_a[:, 1]
    tab["u"], tab["v"] = matches.uv_b[:, 0], matches.uv_b[:, 1]
    return tab


def tracks_from_table(table: np.ndarray, stamp_ns: int, prev_stamp_ns: int | None = None,
                      topic: str = TRACKS) -> TwoViewMatches | None:
    """Inverse of :func:`tracks_to_table`; an empty table gives None unless `prev_stamp_ns` is known."""
    check_table(table, topic, stamp_ns=stamp_ns)
    if len(table):
        prev = int(table["prev_sec"][0]) * 1_000_000_000 + int(table["prev_nanosec"][0])
    elif prev_stamp_ns is not None:
        prev = prev_stamp_ns
    else:
        return None
    return TwoViewMatches(stamp_a_ns=prev, stamp_b_ns=stamp_ns,
                          uv_a=np.stack([table["u_prev"], table["v_prev"]], axis=1).astype(np.float64),
                          uv_b=np.stack([table["u"], table["v"]], axis=1).astype(np.float64))



def features_dtype(descriptor_size: int, descriptor_type: str = "u1") -> np.dtype:
    """Table of keypoints (u, v, score) with a fixed-size descriptor column."""
    return np.dtype([("u", "<f4"), ("v", "<f4"), ("score", "<f4"), ("desc", descriptor_type, (descriptor_size,))])


def features_to_table(features: Features, descriptor_size: int, quantize: bool) -> np.ndarray:
    """Keypoints (u, v, score, desc) of one image; RootSIFT descriptors quantised to uint8 (x 255) like the maps."""
    n = len(features)
    table = np.zeros(n, features_dtype(descriptor_size, "u1" if quantize else "<f4"))
    if n:
        d = np.asarray(features.descriptors, np.float32)
        if d.shape[1] != descriptor_size:
            raise TableError(f"descriptors have {d.shape[1]} values, the maps' vocabulary {descriptor_size}")
        table["u"], table["v"] = features.keypoints[:, 0], features.keypoints[:, 1]
        table["score"] = features.scores
        table["desc"] = np.clip(np.rint(d * 255.0), 0, 255).astype(np.uint8) if quantize else d
    return table


def features_from_table(raw: np.ndarray, topic: str, limits: TableLimits | None = None) -> Features:
    """Features of a decoded features table (uint8 descriptors become float32 / 255, as the maps' are read).

    Without `limits` the descriptor size is the table's own (any size is taken).
    """
    names = raw.dtype.names or ()
    if not {"u", "v", "score", "desc"} <= set(names) or len(raw.dtype["desc"].shape) != 1:
        raise TableError(f"{topic}: table has columns {list(names)}; expected u, v, score and a desc vector",
                         topic=topic, field="desc", reason="fields")
    if limits is None:
        limits = TableLimits(descriptor_size=int(raw.dtype["desc"].shape[0]))
    check_table(raw, topic, limits)
    desc = raw["desc"]
    d = desc.astype(np.float32) / 255.0 if desc.dtype == np.uint8 else desc.astype(np.float32)
    uv = np.stack([raw["u"], raw["v"]], axis=1).astype(np.float32)
    return Features(uv, np.ascontiguousarray(d), raw["score"].astype(np.float32))


def retrieval_to_table(retrieval: Sequence[MapRetrieval]) -> np.ndarray:
    """(map, db_row, score) rows of every map's retrieved frames, best first within a map."""
    parts = []
    for i, r in enumerate(retrieval):
        t = np.zeros(len(r.rows), RETRIEVAL_DTYPE)
        t["map"], t["db_row"], t["score"] = i, r.rows, r.similarity
        parts.append(t)
    return np.concatenate(parts) if parts else np.zeros(0, RETRIEVAL_DTYPE)


def retrieval_from_table(table: np.ndarray, maps: Sequence[LoadedMap], topic: str) -> list[MapRetrieval]:
    """One MapRetrieval per map (table order kept) from a retrieval table (checked with the maps' frame counts)."""
    check_table(table, topic, TableLimits(num_maps=len(maps), frames_per_map=tuple(int(m.num_frames) for m in maps)))
    out = []
    for i, m in enumerate(maps):
        sel = table[table["map"] == i]
        rows = sel["db_row"].astype(np.int64)
        frame_ns = np.asarray(m.store.array("frames/frame_ns")[rows], np.int64)
        out.append(MapRetrieval(map_id=m.map_id, rows=rows, frame_ns=frame_ns,
                                similarity=sel["score"].astype(np.float32)))
    return out


def correspondences_to_table(corr: Correspondences) -> np.ndarray:
    """A correspondence table of the core's Correspondences."""
    t = np.zeros(len(corr), CORRESPONDENCE_DTYPE)
    t["map"], t["kind"], t["camera"] = corr.map_index, corr.kind, corr.camera
    t["u"], t["v"] = corr.uv[:, 0], corr.uv[:, 1]
    t["x"], t["y"], t["z"] = corr.points_in_world.T
    t["point_id"], t["db_row"] = corr.point_id, corr.db_frame
    t["score"], t["query_kp"] = corr.score, corr.query_kp
    return t


def correspondences_from_table(table: np.ndarray, map_ids: Sequence[str], topic: str) -> Correspondences:
    """The core's Correspondences of a correspondence table (checked, :func:`check_table`)."""
    check_table(table, topic, TableLimits(num_maps=len(map_ids)))
    i64 = np.int64
    return Correspondences(
        map_ids=tuple(map_ids), map_index=table["map"].astype(i64), kind=table["kind"].astype(i64),
        camera=table["camera"].astype(i64), query_kp=table["query_kp"].astype(i64),
        uv=np.stack([table["u"], table["v"]], axis=1).astype(np.float64),
        points_in_world=np.stack([table["x"], table["y"], table["z"]], axis=1),
        point_id=table["point_id"].astype(i64), db_frame=table["db_row"].astype(i64),
        score=table["score"].astype(np.float32))


def decision_to_tables(decision: Decision, map_ids: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """(selected (1,), inliers) of a consensus decision; "no global pose" is map -1 with a NaN pose."""
    row = np.zeros(1, SELECTED_DTYPE)
    c = decision.candidate
    if c is None:
        row["map"] = -1
        for f in ("score", "tx", "ty", "tz", "qx", "qy", "qz", "qw"):
            row[f] = np.nan
        return row, np.zeros(0, INLIER_DTYPE)
    m = list(map_ids).index(c.map_id)
    row["map"], row["score"], row["num_inliers"] = m, decision.score, c.num_inliers
    _set_pose(row[0], c.world_from_cam0)
    return row, _inlier_table(c, m)


def selected_from_tables(row: np.ndarray, inliers: np.ndarray, topic: str = SELECTED,
                         inliers_topic: str = SELECTED_INLIERS,
                         limits: TableLimits = TableLimits()) -> Candidate | None:
    """Inverse of :func:`decision_to_tables`: the selected candidate (map id "map<i>"), None for no pose.

    Both tables are checked; inliers must be of the selected map (none with no pose).
    """
    check_table(row, topic, limits)
    check_table(inliers, inliers_topic, limits)
    m = int(row["map"][0])
    if len(inliers) and np.any(np.asarray(inliers["map"], np.int64) != m):
        raise _bad(inliers_topic, "map", "range", f"inliers of maps {sorted(set(inliers['map'].tolist()))} but "
                                                  f"{topic} selected map {m}")
    if m < 0:
        return None
    r = row[0]
    return Candidate(map_id=f"map{int(r['map'])}", world_from_cam0=_pose_of(r), num_inliers=int(r["num_inliers"]),
                     uv_inliers=np.stack([inliers["u"], inliers["v"]], axis=1).astype(np.float64),
                     points_in_world=np.stack([inliers["x"], inliers["y"], inliers["z"]], axis=1))


_DTYPES: dict[str, np.dtype] = {
    "retrieval": RETRIEVAL_DTYPE, "correspondences": CORRESPONDENCE_DTYPE, "tracks": TRACK_DTYPE,
    "candidates": CANDIDATE_DTYPE, "inliers": INLIER_DTYPE, "selected": SELECTED_DTYPE, "keyframes": KEYFRAME_DTYPE,
}
_CHECKS = {
    "features": _check_features, "retrieval": _check_retrieval, "correspondences": _check_correspondences,
    "tracks": _check_tracks, "candidates": _check_candidates, "inliers": _check_inliers,
    "keyframes": _check_keyframes, "selected": _check_selected,
}
