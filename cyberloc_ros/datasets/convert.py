"""Convert a 4Seasons recording folder into a ROS 2 bag (rosbag2, MCAP storage) with rosbags.

Topics (header stamps are the frame ids in ns; bag log time = header stamp):
- ``/cam0/image_rect``, ``/cam1/image_rect`` (sensor_msgs/Image mono8, frames ``cam0``/``cam1``)
- ``/cam0/camera_info``, ``/cam1/camera_info`` (one per image; the right P carries Tx = -fx * B)
- ``/slam/odometry`` (nav_msgs/Odometry: VIO, metric, frame ``odom`` = the recording's world frame,
  child ``cam0``)
- ``/ground_truth/pose`` (geometry_msgs/PoseStamped: GNSS keyframes, ``map`` from cam0 in the
  common ENU map frame of the bag's geodetic anchor)
- ``/ground_truth/pose_interpolated`` (optional: every frame, VIO-interpolated between keyframes)
- ``/imu`` (sensor_msgs/Imu) and ``/gnss/fix`` (sensor_msgs/NavSatFix) when the inputs exist.

The bag's ``metadata.yaml`` custom_data holds JSON under ``cyberloc.geodetic_anchor`` (the ENU
origin of ``map``), ``cyberloc.ecef_from_odom``, ``cyberloc.georeference`` and ``cyberloc.source``.

A recording without GNSS (header-only GNSSPoses.txt, no NMEA, identity or absent GNSS blocks in
Transformations.txt; see ``datasets.fourseasons``) converts to a bag without ``/ground_truth/pose``,
without ``cyberloc.geodetic_anchor`` and without ``cyberloc.ecef_from_odom`` (its odom frame is tied
to nothing); ``cyberloc.georeference`` says so (``"geodetic_anchor": null``). Such a bag is a query:
the maps it is localized against define the ``map`` frame. ``--anchor`` gives it an anchor anyway.
"""
from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cyberloc_ros import __version__
from cyberloc_ros.bagio import ANCHOR_KEY, GEOREFERENCE_KEY, SOURCE_KEY
from cyberloc_ros.datasets.fourseasons import FourSeasonsError, Recording, read_recording
from cyberloc_ros.geometry import GeodeticAnchor
from cyberloc_ros.tables import (
    GNSS_FIX,
    GROUND_TRUTH,
    GROUND_TRUTH_INTERPOLATED,
    IMAGE0,
    IMAGE1,
    IMU,
    INFO0,
    INFO1,
    ODOMETRY,
)

__all__ = [
    "ANCHOR_KEY",
    "ECEF_FROM_ODOM_KEY",
    "GEOREFERENCE_KEY",
    "SOURCE_KEY",
    "TOPICS",
    "ConvertConfig",
    "ConvertError",
    "ConvertReport",
    "convert_recording",
]

ECEF_FROM_ODOM_KEY = "cyberloc.ecef_from_odom"

TOPICS: dict[str, str] = {
    IMAGE0: "sensor_msgs/msg/Image",
    IMAGE1: "sensor_msgs/msg/Image",
    INFO0: "sensor_msgs/msg/CameraInfo",
    INFO1: "sensor_msgs/msg/CameraInfo",
    ODOMETRY: "nav_msgs/msg/Odometry",
    GROUND_TRUTH: "geometry_msgs/msg/PoseStamped",
    GROUND_TRUTH_INTERPOLATED: "geometry_msgs/msg/PoseStamped",
    IMU: "sensor_msgs/msg/Imu",
    GNSS_FIX: "sensor_msgs/msg/NavSatFix",
}
MAP_FRAME, ODOM_FRAME = "map", "odom"
CAMERA_FRAMES = ("cam0", "cam1")


class ConvertError(RuntimeError):
    """The conversion cannot proceed (bad input folder, existing output, no usable frame)."""


@dataclass(frozen=True, kw_only=True)
class ConvertConfig:
    """What to convert: frame selection, time window, images, extra ground truth, anchor."""

    keyframes_only: bool = False
    start_s: float = 0.0  # offset from the first frame
    duration_s: float | None = None
    images: bool = True
    interpolated_ground_truth: bool = False
    anchor: GeodeticAnchor | None = None  # default: the recording's first ground-truth position (none without GNSS)
    overwrite: bool = False
    progress: bool = True

    def __post_init__(self) -> None:
        if self.start_s < 0 or (self.duration_s is not None and self.duration_s <= 0):
            raise ConvertError(f"invalid window start={self.start_s} s duration={self.duration_s} s: "
                               "start must be >= 0 and duration > 0")


@dataclass(kw_only=True)
class ConvertReport:
    """What was written: per-topic counts, frames skipped with their reasons, the anchor (None: the
    recording has no GNSS and none was given), and notes on what the recording lacks."""

    bag_path: Path
    anchor: GeodeticAnchor | None
    counts: dict[str, int] = field(default_factory=dict)
    skipped_frames: list[tuple[int, str]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {"bag": str(self.bag_path), "anchor": None if self.anchor is None else self.anchor.to_dict(),
                "counts": self.counts, "notes": self.notes,
                "skipped_frames": [{"frame_ns": ns, "reason": r} for ns, r in self.skipped_frames]}


def _select_frames(rec: Recording, cfg: ConvertConfig) -> np.ndarray:
    frames = rec.frame_ns
    if cfg.keyframes_only:
        frames = frames[np.isin(frames, rec.ground_truth.frame_ns)]
    t0 = int(rec.frame_ns[0]) + int(round(cfg.start_s * 1e9))
    keep = frames >= t0
    if cfg.duration_s is not None:
        keep &= frames < t0 + int(round(cfg.duration_s * 1e9))
    return frames[keep]


def convert_recording(recording_dir: Path | str, calibration_dir: Path | str | None, out_dir: Path | str,
                      config: ConvertConfig | None = None) -> ConvertReport:
    """Write one recording as a rosbag2 MCAP bag; bad frames are skipped and reported, not fatal."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    from msg_bridges import (
        OdometryRecord,
        StampedTransform,
        make_header,
        numpy_to_image,
        record_to_odometry,
        record_to_pose_stamped,
        stereo_rig_to_camera_infos,
    )
    from msg_bridges.types import rosbags_types

    cfg = config or ConvertConfig()
    out = Path(out_dir)
    rec = read_recording(recording_dir, calibration_dir, require_sensors=cfg.images)
    if not rec.has_ground_truth and (cfg.keyframes_only or cfg.interpolated_ground_truth):
        flag = "--keyframes-only" if cfg.keyframes_only else "--interpolated-ground-truth"
        raise ConvertError(f"{rec.path / 'GNSSPoses.txt'} has no poses, so {flag} has nothing to work from; "
                           f"convert the recording without {flag}")
    frames = _select_frames(rec, cfg)
    if len(frames) == 0:
        raise ConvertError(f"{rec.path}: no frame in the window start={cfg.start_s} s duration={cfg.duration_s} s")
    if out.exists():
        if not cfg.overwrite:
            raise ConvertError(f"{out} exists already; remove it or pass --overwrite")
        if not (out / "metadata.yaml").is_file() and any(out.iterdir()):
            raise ConvertError(f"{out} exists and is not a bag; refusing to overwrite it")
        shutil.rmtree(out)
    out.parent.mkdir(parents=True, exist_ok=True)

    anchor = cfg.anchor or rec.default_anchor()
    # Ground truth exists only with the tie to ECEF (read_recording checks it), hence with an anchor.
    map_from_odom = rec.map_from_world(anchor) if anchor is not None and rec.ties_to_ecef else None
    typestore = get_typestore(Stores.ROS2_JAZZY)
    types = rosbags_types(typestore)
    report = ConvertReport(bag_path=out, anchor=anchor)
    if not rec.has_ground_truth:
        report.notes.append(f"{rec.path / 'GNSSPoses.txt'} has no poses: the bag has no /ground_truth/pose "
                            "(it can be localized, not evaluated)")
    if anchor is None:
        report.notes.append("the recording has no GNSS (no tie to ECEF in Transformations.txt): the bag has no "
                            "geodetic anchor; the maps it is localized against define the map frame")
    if len(rec.vio) == 0:
        report.notes.append(f"{rec.path / 'result.txt'} is absent or empty: the bag has no /slam/odometry")
    first, last = int(frames[0]), int(frames[-1])

    gt = rec.ground_truth
    gt_sel = (gt.frame_ns >= first) & (gt.frame_ns <= last) & np.isin(gt.frame_ns, frames)
    vio_idx = rec.vio.index()
    events: list[tuple[int, int, str, Any]] = []  # (stamp, order, topic, payload)

    for i in np.flatnonzero(gt_sel):
        assert map_from_odom is not None  # ground truth implies the ECEF tie and an anchor
        events.append((int(gt.frame_ns[i]), 3, GROUND_TRUTH, map_from_odom @ gt.world_from_cam0[i]))
    if cfg.interpolated_ground_truth:
        all_gt, _ = rec.ground_truth_all_frames()
        sel = np.isin(all_gt.frame_ns, frames)
        for i in np.flatnonzero(sel):
            assert map_from_odom is not None
            events.append((int(all_gt.frame_ns[i]), 4, GROUND_TRUTH_INTERPOLATED,
                           map_from_odom @ all_gt.world_from_cam0[i]))
    for ns in frames:
        ns = int(ns)
        if cfg.images:
            events.append((ns, 0, "frame", None))
        if ns in vio_idx:
            events.append((ns, 2, ODOMETRY, rec.vio.world_from_cam0[vio_idx[ns]]))
    if rec.imu is not None:
        sel = (rec.imu.stamp_ns >= first) & (rec.imu.stamp_ns <= last)
        for i in np.flatnonzero(sel):
            events.append((int(rec.imu.stamp_ns[i]), 5, IMU, i))
    for fix in rec.gnss_fixes:
        if first <= fix.stamp_ns <= last:
            events.append((fix.stamp_ns, 6, GNSS_FIX, fix))
    events.sort(key=lambda e: (e[0], e[1]))

    source = {
        "converter": f"cyberloc_ros {__version__}",
        "recording": rec.name,
        "keyframes_only": cfg.keyframes_only,
        "window_ns": [first, last],
        "odometry": "result.txt VIO of cam0 in the recording world frame (odom), metric (GNSS scale applied)",
        "ground_truth": ("GNSSPoses.txt keyframes (metric) in the map frame of cyberloc.geodetic_anchor"
                         if rec.has_ground_truth else None),
        "ground_truth_interpolated": ("every frame between keyframes: VIO motion from both neighbouring keyframes,"
                                      " blended by time" if cfg.interpolated_ground_truth else None),
        "map_frame": ("local ENU (x east, y north, z up) at the geodetic anchor" if anchor is not None
                      else "none of its own: the maps it is localized against define it"),
    }
    georeference = {
        "geodetic_anchor": None if anchor is None else ("given" if cfg.anchor is not None else "recording"),
        "ground_truth_poses": int(gt_sel.sum()),
        "ecef_from_odom": rec.ties_to_ecef,
        "gnss": {"gnss_poses": len(rec.ground_truth), "nmea_fixes": len(rec.gnss_fixes),
                 "transformations_tie_to_ecef": rec.ties_to_ecef,
                 "transformations_absent_blocks": list(rec.transformations.absent)},
    }

    used_topics = {e[2] for e in events}
    if cfg.images:
        used_topics |= {IMAGE0, IMAGE1, INFO0, INFO1}
    used_topics.discard("frame")

    def build(topic: str, stamp: int, payload: Any) -> Any:
        if topic in (GROUND_TRUTH, GROUND_TRUTH_INTERPOLATED):
            return record_to_pose_stamped(StampedTransform(stamp_ns=stamp, parent_frame=MAP_FRAME,
                                                           child_frame="cam0", parent_from_child=payload), types)
        if topic == ODOMETRY:
            zeros = np.zeros((6, 6))
            return record_to_odometry(OdometryRecord(
                stamp_ns=stamp, parent_frame=ODOM_FRAME, child_frame="cam0", parent_from_child=payload,
                pose_covariance_ros=zeros, linear_velocity=np.zeros(3), angular_velocity=np.zeros(3),
                twist_covariance_ros=zeros), types)
        if topic == IMU:
            return _imu_msg(types, make_header(stamp, "imu", types), rec.imu.angular_velocity[payload],
                            rec.imu.linear_acceleration[payload])
        if topic == GNSS_FIX:
            return _navsatfix_msg(types, make_header(stamp, "gnss", types), payload)
        raise AssertionError(topic)

    writer = Writer(out, version=9, storage_plugin=StoragePlugin.MCAP)
    if anchor is not None:
        writer.set_custom_data(ANCHOR_KEY, json.dumps(anchor.to_dict()))
    if rec.ties_to_ecef:
        writer.set_custom_data(ECEF_FROM_ODOM_KEY, json.dumps(rec.ecef_from_world.tolist()))
    writer.set_custom_data(GEOREFERENCE_KEY, json.dumps(georeference))
    writer.set_custom_data(SOURCE_KEY, json.dumps(source))
    written_images = 0
    try:
        writer.open()
        conns = {t: writer.add_connection(t, TOPICS[t], typestore=typestore) for t in TOPICS if t in used_topics}
        counts = dict.fromkeys(conns, 0)

        def emit(topic: str, stamp: int, msg: Any) -> None:
            writer.write(conns[topic], stamp, typestore.serialize_cdr(msg, TOPICS[topic]))
            counts[topic] += 1

        iterator: Any = events
        if cfg.progress:
            from tqdm import tqdm

            iterator = tqdm(events, desc=f"convert {rec.name}", unit="msg", leave=False)
        for stamp, _, topic, payload in iterator:
            if topic != "frame":
                emit(topic, stamp, build(topic, stamp, payload))
                continue
            try:
                images = [rec.load_image(cam, stamp) for cam in CAMERA_FRAMES]
            except FourSeasonsError as exc:
                report.skipped_frames.append((stamp, str(exc)))
                continue
            assert rec.rig is not None  # read_recording requires the calibration when images are converted
            infos = stereo_rig_to_camera_infos(rec.rig, stamp, CAMERA_FRAMES, types)
            for cam, img, info in zip(CAMERA_FRAMES, images, infos):
                emit(f"/{cam}/image_rect", stamp, numpy_to_image(img, "mono8", stamp, cam, types))
                emit(f"/{cam}/camera_info", stamp, info)
            written_images += 1
    except BaseException:
        writer.abort()
        shutil.rmtree(out, ignore_errors=True)
        raise
    writer.close()
    report.counts = counts
    if cfg.images and written_images == 0:
        shutil.rmtree(out, ignore_errors=True)
        first_reason = report.skipped_frames[0][1] if report.skipped_frames else "no frames"
        raise ConvertError(f"{rec.path}: none of {len(frames)} frames has readable images (first: {first_reason}); "
                           "supply the images or convert without them (--no-images)")
    return report


def _imu_msg(types: Any, header: Any, gyro: np.ndarray, accel: np.ndarray) -> Any:
    from msg_bridges.types import float64_sequence

    unknown = np.zeros(9)
    unknown[0] = -1.0  # REP-145: orientation not provided
    return types.Imu(
        header=header,
        orientation=types.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0),
        orientation_covariance=float64_sequence(types, unknown),
        angular_velocity=types.Vector3(x=float(gyro[0]), y=float(gyro[1]), z=float(gyro[2])),
        angular_velocity_covariance=float64_sequence(types, np.zeros(9)),
        linear_acceleration=types.Vector3(x=float(accel[0]), y=float(accel[1]), z=float(accel[2])),
        linear_acceleration_covariance=float64_sequence(types, np.zeros(9)),
    )


def _navsatfix_msg(types: Any, header: Any, fix: Any) -> Any:
    from msg_bridges.types import float64_sequence

    # GGA quality 4/5 are RTK fixed/float: augmented (GBAS) fixes in NavSatStatus terms.
    status = 2 if fix.quality in (4, 5) else (1 if fix.quality == 2 else 0)
    sigma = max(fix.hdop, 0.01) if np.isfinite(fix.hdop) else 1.0
    cov = np.diag([sigma**2, sigma**2, (2 * sigma) ** 2]).reshape(9)
    return types.NavSatFix(
        header=header,
        status=types.NavSatStatus(status=status, service=1),
        latitude=fix.lat_deg, longitude=fix.lon_deg, altitude=fix.height_m,
        position_covariance=float64_sequence(types, cov),
        position_covariance_type=1,  # COVARIANCE_TYPE_APPROXIMATED
    )

