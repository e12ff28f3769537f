"""Synthetic multi-season street scenes written as genuine 4Seasons recording folders.

``generate(config, out_dir)`` renders every session of a seeded scene and writes

- ``calibration/undistorted_calib_{0,1,stereo}.txt``: the real rectified 4Seasons rig;
- ``recording_<local date time>/`` per session: ``times.txt``, ``undistorted_images/cam{0,1}/<ns>.png``
  (800x400 mono8, rectified), ``GNSSPoses.txt`` (keyframes, cam0-to-world, unscaled),
  ``result.txt`` (VIO with drift, same frame and units), ``Transformations.txt`` (chain to
  ECEF, exact for the files' 6 decimals), ``septentrio.nmea`` (RMC/GGA/GST at the keyframes
  from the true antenna positions, 2 cm / 3 cm noise) and, with ``write_depth``,
  ``undistorted_images/depth_cam0/<ns>.npy`` (float32 z-depth, inf: sky, NaN: hood);
- ``scene.json``: parameters, sessions (condition, lane, coverage, world frame), anchor and
  the hard stretches, from which :func:`load_scene` rebuilds the exact geometry.

Session ``config.query`` (default 0) is the query (overcast, full coverage, no changed
stretch); the others are references (the first full, the next two 70 % of the route), each
with one construction stretch of its own (scaffolding, hoarding, fresh asphalt, no parked
cars, a truck ahead; in a sunlit "day" session also sun glare mirrored down the street by the
site's new glass facade, which burns out the view ahead) where its map is expected to fail
while another reference's map does not; ``scene.json`` lists those frames per session.

The GNSS antenna is ``ANTENNA_IN_CAM0_M`` = (-0.18, -0.15, -0.02) m in cam0 (0.24 m, as
measured on the real sample). Poses are exact to the files' decimals: GNSS-scaled keyframes
through the Transformations chain equal the true ENU poses to 1e-6 m.

Two scene families (``SynthConfig.family``). The street family above is the demo's (presets
tiny, demo, benchmark). The drive family (presets drive, drive-city, drive-tiny) lays the street
along a real 4Seasons path at the real 33 ms frame period, drives every session with a real
speed profile rescaled into 5..30 m/s, draws GNSS keyframes with the real sample's gaps, has no
construction stretches, and renders other block families, road materials, weather and camera
effects (synth_scene, synth_render). A blind query (every query of the drive family, or any with
``blind_queries``) is written as a drive without GNSS: a header-only ``GNSSPoses.txt``, no
``septentrio.nmea``, identity GNSS blocks and scale 1 in ``Transformations.txt`` (so its
``result.txt`` is the metric VIO); its truth goes to ``ground_truth/<recording>/`` (times.txt,
GNSSPoses.txt, Transformations.txt, result.txt; calibration beside it), which
``cyberloc convert --no-images`` turns into a ground-truth bag. ``scene.json`` lists the queries
and which folder holds each one's truth.
"""
from __future__ import annotations

import contextlib
import datetime as _dt
import json
import math
import multiprocessing
import os
import shutil
from pathlib import Path
from typing import Any, Iterator

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from cyberloc_ros.datasets import synth_render
from cyberloc_ros.datasets.synth_scene import (
    ANTENNA_IN_CAM0_M,
    BASELINE_M,
    CX,
    CY,
    FX,
    GENERATOR_VERSION,
    GEOID_SEPARATION_M,
    IMAGE_HEIGHT,
    IMAGE_WIDTH,
    PRESETS,
    R_DRIFT,
    R_NMEA,
    Route,
    Scene,
    SessionPlan,
    SynthConfig,
    SynthError,
    build_scene,
    cast_rays,
    hood_mask,
    render_depth,
    rig,
    rng_stream,
    true_poses,
)
from cyberloc_ros.geometry import geodetic_from_ecef, invert_transform, quat_xyzw_from_rotmat

__all__ = [
    "BLIND_TRANSFORMS",
    "DRIVE_VERSION",
    "GROUND_TRUTH_DIR",
    "PRESETS",
    "SCENE_FILE",
    "Scene",
    "SessionPlan",
    "SynthConfig",
    "SynthError",
    "antenna_enu",
    "cast_rays",
    "generate",
    "ground_truth_folder",
    "hard_stretches",
    "hood_mask",
    "load_scene",
    "render_depth",
    "rig",
    "true_poses",
    "vio_poses",
    "world_poses",
]

SCENE_FILE = "scene.json"
GROUND_TRUTH_DIR = "ground_truth"  # <scene>/ground_truth/<recording>/: the truth of each blind query
DRIVE_VERSION = 1  # the drive family's layout and look (the street family's is GENERATOR_VERSION)
GNSS_HEADER = "# timestamp_ns, tran_x, tran_y, tran_z, quat_x, quat_y, quat_z, quat_w, scale, fusion_quality, v3"
NMEA_NOISE_STD_M = {"east": 0.02, "north": 0.02, "up": 0.03}
_TRANSFORM_ORDER = ("transform_S_AS", "TS_cam_imu", "transform_w_gpsw", "transform_gps_imu", "transform_e_gpsw")
_CALIB_MONO = f"Pinhole {FX!r} {FX!r} {CX!r} {CY!r} 0.0 0.0 0.0 0.0\n800 400\ncrop\n800 400\n"
_CALIB_STEREO = (f"1.0 0.0 0.0 {-BASELINE_M!r}\n0.0 1.0 0.0 0.0\n0.0 0.0 1.0 0.0\n0.0 0.0 0.0 1.0\n")


# ----------------------------------------------------------------------------- poses


def world_poses(scene: Scene, session: int | str) -> dict[int, np.ndarray]:
    """True cam0 poses in the session's METRIC world frame (world_from_cam0, 4x4) keyed by frame ns."""
    plan = scene.session(session)
    world_from_enu = invert_transform(plan.enu_from_world)
    return {int(ns): world_from_enu @ plan.enu_from_cam0[i] for i, ns in enumerate(plan.frame_ns)}


def _rot_z_batch(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    r = np.zeros((len(a), 3, 3))
    r[:, 0, 0], r[:, 0, 1], r[:, 1, 0], r[:, 1, 1], r[:, 2, 2] = c, -s, s, c, 1.0
    return r


def _vio_trajectory(scene: Scene, plan: SessionPlan) -> np.ndarray:
    """(F, 4, 4) VIO cam0 poses in the metric world frame: scale error, slow yaw and height drift.

    The true frame-to-frame motion is integrated with a scale error of 0.3-0.7 % (slowly
    varying), a heading drift of 0.1-0.3 degrees per 100 m plus a slow wobble, a height drift
    of up to 0.2 % of the distance and a small roll/pitch wobble: smooth, about 0.5-1 % of
    the distance travelled in position, from the session seed.
    """
    rng = rng_stream(scene.config.seed, R_DRIFT, plan.index)
    world_from_enu = invert_transform(plan.enu_from_world)
    w = world_from_enu[None] @ plan.enu_from_cam0
    p, r = w[:, :3, 3], w[:, :3, :3]
    step = np.diff(p, axis=0)
    dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(step, axis=1))])
    sign = rng.choice([-1.0, 1.0], 2)
    scale_err = sign[0] * rng.uniform(0.003, 0.007) + 0.001 * np.sin(2 * np.pi * dist / rng.uniform(60, 120)
                                                                      + rng.uniform(0, 2 * np.pi))
    yaw = sign[1] * math.radians(rng.uniform(0.1, 0.3)) / 100.0 * dist \
        + math.radians(0.05) * np.sin(2 * np.pi * dist / rng.uniform(40, 90) + rng.uniform(0, 2 * np.pi))
    z_rate = rng.uniform(-0.002, 0.002)
    rz = _rot_z_batch(yaw)
    deltas = np.einsum("nij,nj->ni", rz[1:], step * (1.0 + scale_err[1:, None]))
    deltas[:, 2] += z_rate * np.linalg.norm(step, axis=1)
    out = np.repeat(np.eye(4)[None], len(p), axis=0)
    out[:, :3, 3] = p[0] + np.concatenate([np.zeros((1, 3)), np.cumsum(deltas, axis=0)])
    wob = math.radians(0.05) * np.stack([np.sin(2 * np.pi * dist / 37.0 + rng.uniform(0, 6)),
                                         np.sin(2 * np.pi * dist / 53.0 + rng.uniform(0, 6)),
                                         np.zeros_like(dist)], axis=1)
    out[:, :3, :3] = rz @ r @ Rotation.from_rotvec(wob).as_matrix()
    return out


def vio_poses(scene: Scene, session: int | str) -> dict[int, np.ndarray]:
    """VIO cam0 poses written to result.txt, metric world frame (world_from_cam0), keyed by frame ns."""
    plan = scene.session(session)
    traj = _vio_trajectory(scene, plan)
    return {int(plan.frame_ns[i]): traj[i] for i in plan.vio_frames}


# ----------------------------------------------------------------------------- 4Seasons writers


def _g15(v: float) -> str:
    """A number as C++ streams print it with setprecision(15)."""
    return f"{v:.15g}"


def _eigen_row(values: np.ndarray) -> str:
    """A row vector as Eigen prints it: every coefficient right-aligned to the widest one."""
    s = [_g15(float(v)) for v in values]
    width = max(len(x) for x in s)
    return " ".join(x.rjust(width) for x in s)


def _write_text(path: Path, text: str) -> None:
    """Write ASCII text with its line endings as given (no platform translation)."""
    with open(path, "w", encoding="ascii", newline="") as f:
        f.write(text)


def write_calibration(calibration_dir: Path) -> None:
    """The rectified rig files of the real dataset (same values, same layout)."""
    calibration_dir.mkdir(parents=True, exist_ok=True)
    _write_text(calibration_dir / "undistorted_calib_0.txt", _CALIB_MONO)
    _write_text(calibration_dir / "undistorted_calib_1.txt", _CALIB_MONO)
    _write_text(calibration_dir / "undistorted_calib_stereo.txt", _CALIB_STEREO)


def _exposures_ms(scene: Scene, plan: SessionPlan) -> np.ndarray:
    light = synth_render.LIGHTING[plan.condition]
    return np.array([light.exposure_ms * synth_render.exposure_drift(scene, plan, i) for i in range(plan.num_frames)])


def _write_times(scene: Scene, plan: SessionPlan, path: Path) -> None:
    lines = [f"{int(ns)} {int(ns) / 1e9:.10f} {np.float32(e):.10f}"
             for ns, e in zip(plan.frame_ns, _exposures_ms(scene, plan))]
    _write_text(path, "\n".join(lines) + "\n")


def _write_gnss_poses(scene: Scene, plan: SessionPlan, path: Path, *, poses: bool = True) -> None:
    world_from_enu = invert_transform(plan.enu_from_world)
    lines = [GNSS_HEADER]
    for k in plan.keyframes if poses else ():
        w = world_from_enu @ plan.enu_from_cam0[k]
        t = w[:3, 3] / plan.gnss_scale
        q = quat_xyzw_from_rotmat(w[:3, :3])
        vals = ",".join(f"{v:.6f}" for v in (*t, *q))
        lines.append(f"{int(plan.frame_ns[k])},{vals},{plan.gnss_scale:.6f},2")
    _write_text(path, "\n".join(lines) + "\n")


def _write_result(scene: Scene, plan: SessionPlan, path: Path, *, scale: float | None = None) -> None:
    traj = _vio_trajectory(scene, plan)
    scale = plan.gnss_scale if scale is None else scale
    lines = []
    for k in plan.vio_frames:
        t = traj[k, :3, 3] / scale
        q = quat_xyzw_from_rotmat(traj[k, :3, :3])
        lines.append(f"{_g15(int(plan.frame_ns[k]) / 1e9)} {_eigen_row(t)} {' '.join(_g15(float(v)) for v in q)}")
    _write_text(path, "\n".join(lines) + "\n")


_IDENTITY_TQ = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
# What a recording without GNSS leaves of the Transformations.txt blocks: the rig's camera-IMU
# calibration only; the GNSS alignment blocks are identities and the GNSS scale 1.
BLIND_TRANSFORMS = ("transform_S_AS", "transform_w_gpsw", "transform_e_gpsw")


def _write_transformations(plan: SessionPlan, path: Path, *, blind: bool = False) -> None:
    parts = []
    for name in _TRANSFORM_ORDER:
        t, q = _IDENTITY_TQ if blind and name in BLIND_TRANSFORMS else plan.transforms_tq[name]
        parts.append(f"# {name}: translation vector, rotation quaternion\n" + ",".join(f"{v:.6f}" for v in (*t, *q)))
    parts.append(f"# GNSS scale\n{1.0 if blind else plan.gnss_scale:.6f}")
    _write_text(path, "\n\n".join(parts) + "\n\n")


def _nmea(body: str) -> str:
    """A sentence with its checksum (XOR of the characters between '$' and '*')."""
    c = 0
    for ch in body:
        c ^= ord(ch)
    return f"${body}*{c:02X}"


def _nmea_lat_lon(lat: float, lon: float) -> str:
    la, lo = abs(lat), abs(lon)
    lat_s = f"{int(la):02d}{(la - int(la)) * 60.0:010.7f},{'N' if lat >= 0 else 'S'}"
    lon_s = f"{int(lo):03d}{(lo - int(lo)) * 60.0:010.7f},{'E' if lon >= 0 else 'W'}"
    return f"{lat_s},{lon_s}"


def antenna_enu(plan: SessionPlan, frames: np.ndarray) -> np.ndarray:
    """(N, 3) true ENU position of the GNSS antenna (lever arm ANTENNA_IN_CAM0_M) at `frames`."""
    pose = plan.enu_from_cam0[frames]
    return pose[:, :3, 3] + pose[:, :3, :3] @ np.asarray(ANTENNA_IN_CAM0_M)


def _write_nmea(scene: Scene, plan: SessionPlan, path: Path) -> None:
    rng = rng_stream(scene.config.seed, R_NMEA, plan.index)
    ant = antenna_enu(plan, plan.keyframes)
    noise = rng.normal(0.0, 1.0, ant.shape) * np.array([NMEA_NOISE_STD_M[k] for k in ("east", "north", "up")])
    ecef_from_enu = scene.anchor.ecef_from_map
    ecef = (ant + noise) @ ecef_from_enu[:3, :3].T + ecef_from_enu[:3, 3]
    sats = 9 + rng.integers(0, 5)
    lines = []
    for n, k in enumerate(plan.keyframes):
        ns = int(plan.frame_ns[k])
        utc = _dt.datetime.fromtimestamp(ns // 1_000_000_000, tz=_dt.timezone.utc)
        cs = (ns // 10_000_000) % 100
        hms = f"{utc:%H%M%S}.{cs:02d}"
        lat, lon, h = geodetic_from_ecef(ecef[n])
        pos = _nmea_lat_lon(lat, lon)
        yaw = math.atan2(plan.enu_from_cam0[k, 1, 2], plan.enu_from_cam0[k, 0, 2])
        course = (90.0 - math.degrees(yaw)) % 360.0
        knots = plan.speed_mps[k] * 3600.0 / 1852.0
        if rng.random() < 0.03:
            sats = int(np.clip(sats + rng.choice([-1, 1]), 7, 14))
        hdop = 0.7 + 0.1 * (14 - sats) + 0.05 * rng.random()
        lines.append(_nmea(f"GPRMC,{hms},A,{pos},{knots:.1f},{course:.1f},{utc:%d%m%y},3.5,W,D"))
        lines.append(_nmea(f"GPGGA,{hms},{pos},4,{sats:02d},{hdop:.1f},{h - GEOID_SEPARATION_M:.4f},M,"
                           f"{GEOID_SEPARATION_M:.4f},M,{(n % 10) / 10:.1f},3119"))
        sd = np.array([NMEA_NOISE_STD_M["north"], NMEA_NOISE_STD_M["east"], NMEA_NOISE_STD_M["up"]])
        sd = sd * (1.0 + 0.1 * rng.random(3))
        lines.append(_nmea(f"GPGST,{hms},{float(np.linalg.norm(sd)):.3f},{sd[:2].max():.3f},{sd[:2].min():.3f},"
                           f"{rng.uniform(0, 180):.3f},{sd[0]:.3f},{sd[1]:.3f},{sd[2]:.3f}"))
    _write_text(path, "\r\n".join(lines) + "\r\n")


# ----------------------------------------------------------------------------- scene.json


def _ranges(mask: np.ndarray) -> list[list[int]]:
    """Contiguous [first, last] index ranges where `mask` holds."""
    out, start = [], None
    for i, m in enumerate(list(mask) + [False]):
        if m and start is None:
            start = i
        elif not m and start is not None:
            out.append([start, i - 1])
            start = None
    return out


def hard_stretches(scene: Scene) -> list[dict[str, Any]]:
    """Per reference session: its re-textured stretch and the frames of every other session in it.

    A frame counts when its cam0 is in the stretch but not in its last 15 m (from there the
    camera sees mostly unchanged street ahead).
    """
    out = []
    for plan in scene.sessions:
        if plan.hard_stretch_s_m is None:
            continue
        a, b = plan.hard_stretch_s_m
        b_eff = b - min(15.0, 0.3 * (b - a))
        frames, frame_ns = {}, {}
        for other in scene.sessions:
            if other.index == plan.index:
                continue
            rng_ = _ranges((other.s_m >= a) & (other.s_m <= b_eff))
            if rng_:
                frames[other.name] = rng_
                frame_ns[other.name] = [[int(other.frame_ns[i]), int(other.frame_ns[j])] for i, j in rng_]
        out.append({
            "map_session": plan.name,
            "s_range_m": [a, b],
            "reason": ("construction site in this session only: scaffolding and tarps on both facades, "
                       "hoarding along both curbs hiding sidewalks and shop fronts, no parked cars, fresh "
                       "asphalt with temporary markings, and a construction truck 7-9 m ahead blocking the "
                       "view down the street; its map shares no texture with the other sessions there"),
            "frames": frames,
            "frame_ns": frame_ns,
        })
        if plan.glare_active is not None:
            out[-1]["reason"] += ("; and sun glare: the new glass facade at the end of the site mirrors the sun "
                                  "straight down the street, burning out everything within ~20 degrees of the "
                                  "view ahead (the unchanged street beyond the site) in this session's images")
    return out


def _scene_dict(scene: Scene) -> dict[str, Any]:
    cfg = scene.config
    sessions = []
    for plan in scene.sessions:
        vio = _vio_trajectory(scene, plan)
        truth = invert_transform(plan.enu_from_world)[None] @ plan.enu_from_cam0
        err = np.linalg.norm(vio[-1, :3, 3] - truth[-1, :3, 3])
        dist = float(np.sum(np.linalg.norm(np.diff(truth[:, :3, 3], axis=0), axis=1)))
        sessions.append({
            "index": plan.index,
            "name": plan.name,
            "recording": plan.name,
            "role": plan.role,
            "condition": plan.condition,
            "lane_offset_m": plan.lane_offset_m,
            "coverage_s_m": list(plan.coverage_s_m),
            "coverage_frames": [0, plan.num_frames - 1],
            "frames": plan.num_frames,
            "keyframes": int(len(plan.keyframes)),
            "vio_frames": int(len(plan.vio_frames)),
            "first_frame_ns": int(plan.frame_ns[0]),
            "frame_period_ns": int(plan.frame_ns[1] - plan.frame_ns[0]),
            "world": {"enu_from_world": plan.enu_from_world.tolist(), "gnss_scale": plan.gnss_scale},
            "hard_stretch_s_m": None if plan.hard_stretch_s_m is None else list(plan.hard_stretch_s_m),
            "glare": None if plan.glare_active is None else {
                "frames": _ranges(plan.glare_active), "direction_enu": plan.glare_dir_enu.tolist()},
            "vio_drift": {"distance_m": dist, "final_position_error_m": float(err)},
            "check_enu_from_cam0_first": plan.enu_from_cam0[0].tolist(),
        })
        if cfg.family == "drive" or plan.blind:
            sessions[-1].update(_drive_session_dict(plan))
    extra: dict[str, Any] = {}
    if cfg.family == "drive":
        extra["drive_version"] = DRIVE_VERSION
    if cfg.family == "drive" or any(p.blind for p in scene.sessions):
        queries = [scene.sessions[i] for i in cfg.query_indices()]
        extra["queries"] = [p.name for p in queries]
        extra["ground_truth"] = {p.name: ground_truth_folder(p) for p in queries if p.blind}
    return {
        "format": "cyberloc-synth-scene",
        "generator_version": GENERATOR_VERSION,
        **extra,
        "config": {k: v for k, v in cfg.to_dict().items() if k not in ("workers", "progress")},
        "anchor": scene.anchor.to_dict(),
        "route": scene.route.to_dict(),
        "query_session": scene.sessions[cfg.query].name,
        "sessions": sessions,
        "hard_stretches": hard_stretches(scene),
        "rig": {
            "calibration": "calibration",
            "image_size": [IMAGE_WIDTH, IMAGE_HEIGHT],
            "fx": FX, "fy": FX, "cx": CX, "cy": CY,
            "baseline_m": BASELINE_M,
            "cam1_from_cam0": rig().cam1_from_cam0.tolist(),
            "hood": "static car hood in the bottom ~10 % of rows (synth_scene.hood_mask); not in render_depth",
        },
        "gnss": {
            "antenna_in_cam0_m": list(ANTENNA_IN_CAM0_M),
            "nmea_noise_std_m": NMEA_NOISE_STD_M,
            "geoid_separation_m": GEOID_SEPARATION_M,
            "nmea_epochs": "keyframes of GNSSPoses.txt",
        },
        "depth_files": "undistorted_images/depth_cam0/<ns>.npy: float32 z-depth (m), inf sky, NaN hood"
                       if cfg.write_depth else None,
    }


def ground_truth_folder(plan: SessionPlan) -> str:
    """Where (relative to the scene folder) the ground truth of a blind query is written."""
    return f"{GROUND_TRUTH_DIR}/{plan.name}"


def _drive_session_dict(plan: SessionPlan) -> dict[str, Any]:
    """scene.json keys of a drive-family or blind session: speeds, frame gaps, GNSS, where its truth is."""
    gaps = np.diff(plan.frame_ns)
    period = int(np.min(gaps)) if len(gaps) else 0
    out: dict[str, Any] = {
        "blind": plan.blind,
        "ground_truth": ground_truth_folder(plan) if plan.blind else plan.name,
        "speed_mps": {"mean": float(np.mean(plan.speed_mps)), "min": float(np.min(plan.speed_mps)),
                      "max": float(np.max(plan.speed_mps))},
        "speed_profile": plan.speed_profile,
        "duration_s": float((int(plan.frame_ns[-1]) - int(plan.frame_ns[0])) / 1e9),
        "dropped_frames": int(np.sum(gaps > 1.5 * period)) if period else 0,
        "keyframe_gap_frames_mean": float(np.mean(np.diff(plan.keyframes))) if len(plan.keyframes) > 1 else None,
    }
    if plan.sun_visible is not None:
        out["sun"] = {"azimuth_deg": math.degrees(plan.sun_azimuth_rad),
                      "elevation_deg": math.degrees(plan.sun_elevation_rad),
                      "visible_frames": _ranges(plan.sun_visible)}
    return out


def load_scene(out_dir: Path | str) -> Scene:
    """Rebuild the exact scene geometry of a generated folder from its scene.json."""
    path = Path(out_dir) / SCENE_FILE
    if not path.is_file():
        raise SynthError(f"{path} is missing; generate the scene with `cyberloc synth --out {out_dir}`")
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise SynthError(f"{path}: not readable JSON ({exc})") from exc
    if d.get("format") != "cyberloc-synth-scene" or d.get("generator_version") != GENERATOR_VERSION:
        raise SynthError(f"{path}: format {d.get('format')!r} version {d.get('generator_version')!r}, this "
                         f"generator reads version {GENERATOR_VERSION}; regenerate the scene")
    cfg = SynthConfig.from_dict(d["config"])
    if cfg.family == "drive" and d.get("drive_version") != DRIVE_VERSION:
        raise SynthError(f"{path}: drive family version {d.get('drive_version')!r}, this generator writes version "
                         f"{DRIVE_VERSION}; regenerate the scene")
    scene = build_scene(cfg, Route.from_dict(d["route"]))
    for plan, stored in zip(scene.sessions, d["sessions"]):
        same = (plan.name == stored["name"] and plan.num_frames == stored["frames"]
                and np.allclose(plan.enu_from_world, stored["world"]["enu_from_world"], atol=1e-9, rtol=0)
                and np.allclose(plan.enu_from_cam0[0], stored["check_enu_from_cam0_first"], atol=1e-9, rtol=0))
        if not same:
            raise SynthError(f"{path}: session {stored['name']} does not rebuild identically (written by another "
                             "generator build); regenerate the scene")
    return scene


# ----------------------------------------------------------------------------- rendering


_WORKER: dict[str, Any] = {}


def _render_frames(frames: list[int]) -> int:
    """Render and write both cameras of `frames` of the session in _WORKER (runs in a worker)."""
    scene, plan, look, rec = _WORKER["scene"], _WORKER["plan"], _WORKER["look"], _WORKER["rec"]
    for i in frames:
        ns = int(plan.frame_ns[i])
        for cam in ("cam0", "cam1"):
            img, depth = synth_render.render_image(scene, plan, look, i, cam)
            if not cv2.imwrite(str(rec / "undistorted_images" / cam / f"{ns}.png"), img):
                raise SynthError(f"cannot write {rec / 'undistorted_images' / cam / f'{ns}.png'}")
            if cam == "cam0" and _WORKER["depth"]:
                np.save(rec / "undistorted_images" / "depth_cam0" / f"{ns}.npy",
                        np.where(hood_mask("cam0"), np.float32(np.nan), depth).astype(np.float32))
    return len(frames)


def _chunks(n: int, size: int) -> Iterator[list[int]]:
    for i in range(0, n, size):
        yield list(range(i, min(n, i + size)))


def _build_look(index: int) -> synth_render.SessionLook:
    """The textures of session `index` of the scene in _WORKER (runs in a worker)."""
    scene = _WORKER["scene"]
    return synth_render.build_look(scene, scene.sessions[index])


@contextlib.contextmanager
def _no_helper_threads() -> Iterator[None]:
    from tqdm import tqdm

    threads, monitor = cv2.getNumThreads(), tqdm.monitor_interval
    cv2.setNumThreads(0)
    tqdm.monitor_interval = 0
    try:
        yield
    finally:
        cv2.setNumThreads(threads)
        tqdm.monitor_interval = monitor


def _render_sessions(scene: Scene, out: Path, workers: int, progress: bool) -> None:
    """Render every session; a worker builds the next session's textures while the others render."""
    from tqdm import tqdm

    parallel = workers > 1 and "fork" in multiprocessing.get_all_start_methods()
    look = synth_render.build_look(scene, scene.sessions[0])
    for k, plan in enumerate(scene.sessions):
        rec = out / plan.name
        for sub in ("cam0", "cam1") + (("depth_cam0",) if scene.config.write_depth else ()):
            (rec / "undistorted_images" / sub).mkdir(parents=True, exist_ok=True)
        _WORKER.update(scene=scene, plan=plan, look=look, rec=rec, depth=scene.config.write_depth)
        nxt = k + 1 if k + 1 < len(scene.sessions) else None
        chunks = list(_chunks(plan.num_frames, 4))
        desc = f"{plan.name} ({plan.condition})"
        try:
            if not parallel:
                with tqdm(total=plan.num_frames, desc=desc, unit="frame", disable=not progress) as bar:
                    for c in chunks:
                        bar.update(_render_frames(c))
                look = synth_render.build_look(scene, scene.sessions[nxt]) if nxt is not None else None
                continue
            # fork shares the textures with the workers without copying them (the pool is forked
            # before the progress bar exists). A forked child must not inherit a live OpenCV thread
            # pool or tqdm monitor (their locks could deadlock it): the parent's OpenCV and tqdm
            # run without helper threads while the pool exists.
            with _no_helper_threads(), multiprocessing.get_context("fork").Pool(workers) as pool:
                pending = pool.apply_async(_build_look, (nxt,)) if nxt is not None else None
                with tqdm(total=plan.num_frames, desc=desc, unit="frame", disable=not progress) as bar:
                    for n in pool.imap_unordered(_render_frames, chunks):
                        bar.update(n)
                look = pending.get() if pending is not None else None
        finally:
            _WORKER.clear()


def _write_blind_recording(scene: Scene, plan: SessionPlan, rec: Path) -> None:
    """A query as a drive without GNSS records it: a header-only GNSSPoses.txt, no septentrio.nmea, the
    GNSS blocks of Transformations.txt identities (scale 1, so result.txt is the metric VIO)."""
    _write_gnss_poses(scene, plan, rec / "GNSSPoses.txt", poses=False)
    _write_result(scene, plan, rec / "result.txt", scale=1.0)
    _write_transformations(plan, rec / "Transformations.txt", blind=True)


def _write_ground_truth_folder(scene: Scene, plan: SessionPlan, out: Path) -> None:
    """The blind query's truth as a 4Seasons recording without images: times.txt, GNSSPoses.txt (keyframes),
    Transformations.txt (the chain to ECEF), result.txt; `cyberloc convert --no-images` makes it a bag."""
    gt = out / ground_truth_folder(plan)
    gt.mkdir(parents=True)
    if not (gt.parent / "calibration").is_dir():
        write_calibration(gt.parent / "calibration")
    _write_times(scene, plan, gt / "times.txt")
    _write_gnss_poses(scene, plan, gt / "GNSSPoses.txt")
    _write_result(scene, plan, gt / "result.txt")
    _write_transformations(plan, gt / "Transformations.txt")


def _prepare_out(out: Path, overwrite: bool) -> None:
    """Create `out`, or clear what a previous run wrote there (only with `overwrite`)."""
    if out.exists() and not out.is_dir():
        raise SynthError(f"--out {out} is a file; give a folder")
    ours = [p for p in out.glob("recording_*") if p.is_dir()] + [out / "calibration", out / SCENE_FILE,
                                                                  out / GROUND_TRUTH_DIR]
    present = [p for p in ours if p.exists()]
    if present and not overwrite:
        raise SynthError(f"--out {out} already holds a scene ({present[0].name}); pass --overwrite or another folder")
    for p in present:
        shutil.rmtree(p) if p.is_dir() else p.unlink()
    out.mkdir(parents=True, exist_ok=True)


def generate(config: SynthConfig, out_dir: Path | str, *, overwrite: bool = False) -> Scene:
    """Lay out, render and write the scene of `config` under `out_dir`; returns the scene."""
    out = Path(out_dir)
    scene = build_scene(config)
    _prepare_out(out, overwrite)
    write_calibration(out / "calibration")
    workers = config.workers or os.cpu_count() or 1
    for plan in scene.sessions:
        rec = out / plan.name
        rec.mkdir()
        _write_times(scene, plan, rec / "times.txt")
        if plan.blind:
            _write_blind_recording(scene, plan, rec)
            _write_ground_truth_folder(scene, plan, out)
            continue
        _write_gnss_poses(scene, plan, rec / "GNSSPoses.txt")
        _write_result(scene, plan, rec / "result.txt")
        _write_transformations(plan, rec / "Transformations.txt")
        _write_nmea(scene, plan, rec / "septentrio.nmea")
    _render_sessions(scene, out, workers, config.progress)
    tmp = out / (SCENE_FILE + ".tmp")
    tmp.write_text(json.dumps(_scene_dict(scene), indent=1) + "\n", encoding="utf-8")
    tmp.replace(out / SCENE_FILE)
    return scene
