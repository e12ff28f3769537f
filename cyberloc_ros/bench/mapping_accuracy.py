"""Accuracy of a map's 3D points against the synthetic scene's exact geometry."""
from __future__ import annotations

from typing import Any

import numpy as np

from cyberloc_ros.mapstore import MapStore

__all__ = ["point_errors", "summarize_errors"]


def point_errors(store: MapStore, scene: Any, session: int | str, max_range_m: float = 30.0
                 ) -> dict[str, dict[str, np.ndarray]]:
    """Per kind: error (m) of every point w.r.t. the true surface along the ray of one observing keypoint.

    For a point X seen by database keypoint uv in frame f, the truth is where the ray from the true
    camera through uv first hits the scene (exact ray casting); the error is |X - X_true|.
    Returns {kind: {"error_m": (P,), "range_m": (P,)}} for points within `max_range_m` of that camera.
    """
    from cyberloc_ros.datasets.synth import cast_rays

    enu_from_map = scene.anchor.map_from_other(store.anchor)
    poses_map = np.asarray(store.array("frames/map_from_cam0"))
    K = store.rig.cam0.K  # noqa: N806
    kinv = np.linalg.inv(K)
    out: dict[str, dict[str, np.ndarray]] = {}
    for kind in store.kinds:
        prefix = "dense" if kind == "dense" else "features"
        offsets = np.asarray(store.array(f"{prefix}/offsets"))
        uv = np.asarray(store.array(f"{prefix}/uv"), np.float64)
        kp_point = np.asarray(store.array(f"{kind}/kp_point"))
        pts = np.asarray(store.array(f"{kind}/points"))
        kp_idx = np.flatnonzero(kp_point >= 0)
        pid, first = np.unique(kp_point[kp_idx], return_index=True)
        kp_idx = kp_idx[first]
        frame_of = np.searchsorted(offsets, kp_idx, side="right") - 1
        errs, ranges = [], []
        for f in np.unique(frame_of):
            sel = frame_of == f
            pose_enu = enu_from_map @ poses_map[f]
            rays = (np.c_[uv[kp_idx[sel]], np.ones(int(sel.sum()))] @ kinv.T) @ pose_enu[:3, :3].T
            rays /= np.linalg.norm(rays, axis=1, keepdims=True)
            t = cast_rays(scene, pose_enu[:3, 3], rays, session=session)
            truth = pose_enu[:3, 3] + t[:, None] * rays
            x = pts[pid[sel]] @ enu_from_map[:3, :3].T + enu_from_map[:3, 3]
            ok = np.isfinite(t) & (t <= max_range_m)
            errs.append(np.linalg.norm(x - truth, axis=1)[ok])
            ranges.append(t[ok])
        out[kind] = {"error_m": np.concatenate(errs) if errs else np.zeros(0),
                     "range_m": np.concatenate(ranges) if ranges else np.zeros(0)}
    return out


def summarize_errors(errors: dict[str, dict[str, np.ndarray]]) -> dict[str, dict[str, float]]:
    """Median / p90 error and point count per kind."""
    return {k: {"points": int(len(v["error_m"])),
                "median_m": float(np.median(v["error_m"])) if len(v["error_m"]) else float("nan"),
                "p90_m": float(np.percentile(v["error_m"], 90)) if len(v["error_m"]) else float("nan")}
            for k, v in errors.items()}
