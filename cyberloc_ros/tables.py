"""Topic names and the typed tables the nodes exchange (carried as sensor_msgs/PointCloud2 by msg_bridges).

Every table message's header is the query image's header (stamp = frame id in ns), so nodes
synchronise by stamp. Map indices refer to the order of the shared ``maps`` parameter. Stamps
other than the header's are split into (sec, nanosec) uint32 columns: PointCloud2 has no int64.
"""
from __future__ import annotations

import numpy as np

from cyberloc_ros.geometry import quat_xyzw_from_rotmat, transform_from_tq
from cyberloc_ros.records import Candidate, TwoViewMatches

__all__ = [
    "CANDIDATES",
    "CANDIDATE_DTYPE",
    "CANDIDATE_INLIERS",
    "CORRESPONDENCES",
    "CORRESPONDENCE_DTYPE",
    "FAILURE_CODES",
    "FEATURES",
    "FRAME_DONE",
    "INLIER_DTYPE",
    "KIND_CODES",
    "POSE",
    "RETRIEVAL",
    "RETRIEVAL_DTYPE",
    "SELECTED",
    "SELECTED_DTYPE",
    "SELECTED_INLIERS",
    "TRACKS",
    "TRACK_DTYPE",
    "candidates_from_tables",
    "candidates_to_tables",
    "tracks_from_table",
    "tracks_to_table",
    "features_dtype",
]

IMAGE0, IMAGE1 = "/cam0/image_rect", "/cam1/image_rect"
INFO0, INFO1 = "/cam0/camera_info", "/cam1/camera_info"
ODOMETRY = "/slam/odometry"
RETRIEVAL = "/cyberloc/retrieval"
CORRESPONDENCES = "/cyberloc/correspondences"
TRACKS = "/cyberloc/tracks"
CANDIDATES = "/cyberloc/candidates"
CANDIDATE_INLIERS = "/cyberloc/candidate_inliers"
SELECTED = "/cyberloc/selected"
SELECTED_INLIERS = "/cyberloc/selected_inliers"
POSE = "/cyberloc/pose"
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
INLIER_DTYPE = np.dtype([("map", "<u4"), ("u", "<f4"), ("v", "<f4"), ("x", "<f8"), ("y", "<f8"), ("z", "<f8")])
SELECTED_DTYPE = np.dtype([
    ("map", "<i4"), ("score", "<f8"), ("num_inliers", "<u4"), ("tx", "<f8"), ("ty", "<f8"), ("tz", "<f8"),
    ("qx", "<f8"), ("qy", "<f8"), ("qz", "<f8"), ("qw", "<f8"),
])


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
            t = c.world_from_cam0
            q = quat_xyzw_from_rotmat(t[:3, :3])
            rows[i]["tx"], rows[i]["ty"], rows[i]["tz"] = t[:3, 3]
            rows[i]["qx"], rows[i]["qy"], rows[i]["qz"], rows[i]["qw"] = q
            tab = np.zeros(len(c.uv_inliers), INLIER_DTYPE)
            tab["map"] = m
            tab["u"], tab["v"] = c.uv_inliers[:, 0], c.uv_inliers[:, 1]
            tab["x"], tab["y"], tab["z"] = c.points_in_world.T
            inliers.append(tab)
    return rows, (np.concatenate(inliers) if inliers else np.zeros(0, INLIER_DTYPE))


def candidates_from_tables(rows: np.ndarray, inliers: np.ndarray, map_ids: list[str]) -> list[Candidate]:
    """Inverse of :func:`candidates_to_tables` (failure reasons come back as their category)."""
    names = {v: k for k, v in FAILURE_CODES.items()}
    out = []
    for r in rows:
        m = int(r["map"])
        if r["ok"]:
            sel = inliers[inliers["map"] == m]
            pose = transform_from_tq([r["tx"], r["ty"], r["tz"]], [r["qx"], r["qy"], r["qz"], r["qw"]], normalize=True)
            out.append(Candidate(map_id=map_ids[m], world_from_cam0=pose, num_inliers=int(r["num_inliers"]),
                                 uv_inliers=np.stack([sel["u"], sel["v"]], axis=1).astype(np.float64),
                                 points_in_world=np.stack([sel["x"], sel["y"], sel["z"]], axis=1)))
        else:
            out.append(Candidate(map_id=map_ids[m], world_from_cam0=None, num_inliers=int(r["num_inliers"]),
                                 failure=names.get(int(r["failure"])) or "other"))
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


FEATURES = "/cyberloc/features"  # the query's cam0 local features, extracted once by the retrieval node


def features_dtype(descriptor_size: int, descriptor_type: str = "u1") -> np.dtype:
    """Table of keypoints (u, v, score) with a fixed-size descriptor column."""
    return np.dtype([("u", "<f4"), ("v", "<f4"), ("score", "<f4"), ("desc", descriptor_type, (descriptor_size,))])
