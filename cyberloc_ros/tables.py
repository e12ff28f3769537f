"""Topic names and the typed tables the nodes exchange (carried as sensor_msgs/PointCloud2 by msg_bridges).

Every table message's header is the query image's header (stamp = frame id in ns), so nodes
synchronise by stamp. Map indices refer to the order of the shared ``maps`` parameter. Stamps
other than the header's are split into (sec, nanosec) uint32 columns: PointCloud2 has no int64.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from cyberloc_ros.consensus import Decision
from cyberloc_ros.features import Features
from cyberloc_ros.geometry import quat_xyzw_from_rotmat, transform_from_tq
from cyberloc_ros.localization import Correspondences, LoadedMap, MapRetrieval
from cyberloc_ros.records import Candidate, TwoViewMatches

__all__ = [
    "CANDIDATES",
    "CANDIDATE_DTYPE",
    "CANDIDATE_INLIERS",
    "CORRESPONDENCES",
    "CORRESPONDENCE_DTYPE",
    "DIAGNOSTICS",
    "DIAGNOSTICS_QOS_DEPTH",
    "FAILURE_CODES",
    "FEATURES",
    "FRAME_DONE",
    "INLIER_DTYPE",
    "KEYFRAMES",
    "KEYFRAME_CANDIDATES",
    "KEYFRAME_INLIERS",
    "KEYFRAME_DTYPE",
    "KIND_CODES",
    "POSE",
    "POSE_ODOMETRY",
    "POSE_PATH",
    "RETRIEVAL",
    "RETRIEVAL_DTYPE",
    "SELECTED",
    "SELECTED_DTYPE",
    "SELECTED_INLIERS",
    "TABLE_QOS_DEPTH",
    "TRACKS",
    "TRACK_DTYPE",
    "TableError",
    "candidates_from_tables",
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
    """A table whose columns or values do not fit the receiving stage (the message names the topic)."""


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


def candidates_from_tables(rows: np.ndarray, inliers: np.ndarray, map_ids: list[str]) -> list[Candidate]:
    """Inverse of :func:`candidates_to_tables` (failure reasons come back as their category)."""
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
    """Inverse of :func:`prior_to_table`; a bad map index or a non-finite pose is a TableError."""
    _check_maps(table, len(map_ids), topic)
    out = {}
    for r in table:
        vals = np.array([r[k] for k in ("tx", "ty", "tz", "qx", "qy", "qz", "qw")], np.float64)
        if not np.all(np.isfinite(vals)) or np.linalg.norm(vals[3:]) < 1e-9:
            raise TableError(f"{topic}: prior of map {int(r['map'])} is not a finite pose with a unit quaternion")
        out[map_ids[int(r["map"])]] = _pose_of(r)
    return out


def tracks_to_table(matches: TwoViewMatches) -> np.ndarray:
    """2D-2D matches a -> b as a table (a's stamp repeated in every row)."""
    tab = np.zeros(len(matches), TRACK_DTYPE)
    tab["prev_sec"], tab["prev_nanosec"] = divmod(int(matches.stamp_a_ns), 1_000_000_000)
    tab["u_prev"], tab["v_prev"] = matches.uv_a[:, 0], matches.uv_a[:, 1]
    tab["u"], tab["v"] = matches.uv_b[:, 0], matches.uv_b[:, 1]
    return tab


def tracks_from_table(table: np.ndarray, stamp_ns: int, prev_stamp_ns: int | None = None) -> TwoViewMatches | None:
    """Inverse of :func:`tracks_to_table`; an empty table gives None unless `prev_stamp_ns` is known."""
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


def _check_maps(table: np.ndarray, num_maps: int, topic: str) -> None:
    if len(table) and int(table["map"].max()) >= num_maps:
        raise TableError(f"{topic}: map index {int(table['map'].max())} but only {num_maps} maps are loaded; "
                             "give every node the same 'maps' list")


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


def features_from_table(raw: np.ndarray, topic: str) -> Features:
    """Features of a decoded features table (uint8 descriptors become float32 / 255, as the maps' are read)."""
    names = raw.dtype.names or ()
    if not {"u", "v", "score", "desc"} <= set(names) or len(raw.dtype["desc"].shape) != 1:
        raise TableError(f"{topic}: table has columns {list(names)}; expected u, v, score and a desc vector")
    desc = raw["desc"]
    d = desc.astype(np.float32) / 255.0 if desc.dtype == np.uint8 else desc.astype(np.float32)
    uv = np.stack([raw["u"], raw["v"]], axis=1).astype(np.float32)
    if not (np.all(np.isfinite(uv)) and np.all(np.isfinite(d))):
        raise TableError(f"{topic}: non-finite keypoints or descriptors")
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
    """One MapRetrieval per map (table order kept) from a retrieval table."""
    _check_maps(table, len(maps), topic)
    out = []
    for i, m in enumerate(maps):
        sel = table[table["map"] == i]
        rows = sel["db_row"].astype(np.int64)
        if len(rows) and int(rows.max()) >= m.num_frames:
            raise TableError(f"{topic}: map {m.map_id} has {m.num_frames} frames, row {int(rows.max())} "
                                 "was retrieved; give every node the same 'maps' list")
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
    """The core's Correspondences of a correspondence table."""
    _check_maps(table, len(map_ids), topic)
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


def selected_from_tables(row: np.ndarray, inliers: np.ndarray) -> Candidate | None:
    """Inverse of :func:`decision_to_tables`: the selected candidate (map id "map<i>"), None for no pose."""
    if len(row) != 1 or int(row["map"][0]) < 0:
        return None
    r = row[0]
    return Candidate(map_id=f"map{int(r['map'])}", world_from_cam0=_pose_of(r), num_inliers=int(r["num_inliers"]),
                     uv_inliers=np.stack([inliers["u"], inliers["v"]], axis=1).astype(np.float64),
                     points_in_world=np.stack([inliers["x"], inliers["y"], inliers["z"]], axis=1))
