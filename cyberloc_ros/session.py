"""A recorded session read from a converted bag: stereo images, VIO odometry, ground truth, anchor.

Used offline by mapping (reference sessions, with ground truth) and by the batch pipeline and
evaluation. Images are decoded in one streaming pass; bad messages are skipped and counted.
A query converted from a recording without GNSS has neither ground truth nor a geodetic anchor:
it loads with an empty ``map_from_cam0_gt`` and ``anchor`` None (or the `anchor` asked for).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cyberloc_ros.bagio import BagError, decode_geodetic_anchor, open_bag
from cyberloc_ros.camera import StereoRig
from cyberloc_ros.geometry import GeodeticAnchor, vio_interpolated_poses
from cyberloc_ros.tables import GROUND_TRUTH, IMAGE_TOPICS, INFO_TOPICS, ODOMETRY

__all__ = ["SessionData", "SessionError", "load_session"]


class SessionError(ValueError):
    """A bag that lacks what a session needs (images, camera info, poses, anchor)."""


@dataclass
class SessionData:
    """One session: per-frame stereo images, VIO (odom) and ground-truth (map) cam0 poses.

    `anchor` is the map frame of the ground truth (None: a bag without GNSS, loaded without an
    anchor); `rig` is None only when loaded without images from a bag without camera_info.
    """

    name: str
    bag_path: Path
    anchor: GeodeticAnchor | None
    rig: StereoRig | None
    frame_ns: np.ndarray  # (F,) frames with both images, ascending
    images0: dict[int, np.ndarray]
    images1: dict[int, np.ndarray]
    odom_from_cam0: dict[int, np.ndarray]
    map_from_cam0_gt: dict[int, np.ndarray]  # keyframes only
    skipped: list[tuple[str, int, str]] = field(default_factory=list)  # (topic, stamp, reason)

    @property
    def has_ground_truth(self) -> bool:
        """True when the bag gave at least one ground-truth pose."""
        return bool(self.map_from_cam0_gt)

    @property
    def keyframes(self) -> np.ndarray:
        """Frames that have both images and a ground-truth pose."""
        return np.array([ns for ns in self.frame_ns if int(ns) in self.map_from_cam0_gt], np.int64)

    def interpolated_ground_truth(self) -> dict[int, np.ndarray]:
        """Ground truth for every frame between two keyframes, VIO-interpolated (drift spread by time)."""
        return vio_interpolated_poses(self.map_from_cam0_gt, self.odom_from_cam0, self.frame_ns)


def load_session(bag: Path | str, *, images: bool = True, ground_truth: bool = True,
                 anchor: GeodeticAnchor | None = None) -> SessionData:
    """Read a converted bag in one pass; `anchor` re-expresses ground truth in another map frame.

    A bag without a geodetic anchor loads when it has no ground truth to place (a query without
    GNSS); ground-truth poses without an anchor are an error, since their map frame is unknown.
    """
    from rosbags.typesys import Stores, get_typestore

    from msg_bridges import (
        BridgeError,
        camera_infos_to_stereo_rig,
        msg_stamp_ns,
        image_to_numpy,
        odometry_to_record,
        pose_to_transform,
    )

    ts = get_typestore(Stores.ROS2_JAZZY)
    path = Path(bag)
    with open_bag(path) as b:
        try:
            bag_anchor = decode_geodetic_anchor(b.custom_data, path)
        except BagError as exc:
            raise SessionError(str(exc)) from exc
        read_gt = ground_truth and GROUND_TRUTH in b.topics
        wanted = [t for t in (*INFO_TOPICS, ODOMETRY, *((GROUND_TRUTH,) if read_gt else ()),
                              *(IMAGE_TOPICS if images else ())) if t in b.topics]
        if images and not all(t in b.topics for t in (*IMAGE_TOPICS, *INFO_TOPICS)):
            raise SessionError(f"bag {path} lacks stereo images or camera_info (has {sorted(b.topics)})")
        infos: dict[str, object] = {}
        im0: dict[int, np.ndarray] = {}
        im1: dict[int, np.ndarray] = {}
        odom: dict[int, np.ndarray] = {}
        gt: dict[int, np.ndarray] = {}
        skipped: list[tuple[str, int, str]] = []
        for msg in b.messages(wanted):
            try:
                m = ts.deserialize_cdr(msg.data, msg.msgtype)
            except (ValueError, KeyError, IndexError, AssertionError) as exc:
                skipped.append((msg.topic, msg.log_time_ns, f"undecodable CDR: {exc}"))
                continue
            try:
                stamp = msg_stamp_ns(m.header)
                if msg.topic in INFO_TOPICS:
                    infos.setdefault(msg.topic, m)
                elif msg.topic == IMAGE_TOPICS[0]:
                    im0[stamp] = np.array(image_to_numpy(m), copy=True)
                elif msg.topic == IMAGE_TOPICS[1]:
                    im1[stamp] = np.array(image_to_numpy(m), copy=True)
                elif msg.topic == ODOMETRY:
                    odom[stamp] = odometry_to_record(m).parent_from_child
                elif msg.topic == GROUND_TRUTH:
                    gt[stamp] = pose_to_transform(m.pose)
            except BridgeError as exc:
                skipped.append((msg.topic, msg.log_time_ns, str(exc)))
    if not infos and images:
        raise SessionError(f"bag {path}: no camera_info message could be read")
    rig = None
    if infos or images:
        try:
            rig = camera_infos_to_stereo_rig(infos[INFO_TOPICS[0]], infos[INFO_TOPICS[1]])
        except KeyError as exc:
            raise SessionError(f"bag {path}: missing {exc.args[0]}") from exc
    frames = np.array(sorted(set(im0) & set(im1)) if images else sorted(odom), np.int64)
    if gt and bag_anchor is None:
        raise SessionError(f"bag {path} has {len(gt)} {GROUND_TRUTH} poses but no cyberloc.geodetic_anchor in its "
                           "metadata, so their map frame is unknown; re-create it with `cyberloc convert`")
    if anchor is not None and bag_anchor is not None and anchor != bag_anchor:
        t = anchor.map_from_other(bag_anchor)
        gt = {k: t @ v for k, v in gt.items()}
    return SessionData(name=path.name, bag_path=path, anchor=anchor or bag_anchor, rig=rig, frame_ns=frames,
                       images0=im0, images1=im1, odom_from_cam0=odom, map_from_cam0_gt=gt, skipped=skipped)
