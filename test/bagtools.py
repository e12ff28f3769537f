"""Test helper: write small ROS 2 MCAP bags (rosbags Writer + ROS2_JAZZY typestore) with known contents."""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cyberloc_ros.bagio import ANCHOR_KEY, SOURCE_KEY, BagMessage

__all__ = ["ANCHOR", "TestBag", "write_bag", "write_test_bag"]

ANCHOR = {"lat_deg": 48.15, "lon_deg": 11.57, "height_m": 520.25}
START_NS = 1_585_926_456_000_000_000  # a 4Seasons-like epoch stamp
FRAME_PERIOD_NS = 50_000_000  # 20 Hz: fast to replay at rate 1.0


@dataclass(frozen=True)
class TestBag:
    """A written bag and the exact messages it holds, in log-time order."""

    __test__ = False  # not a pytest class

    path: Path
    messages: list[BagMessage]

    def on(self, topic: str) -> list[BagMessage]:
        """The messages of one topic, in order."""
        return [m for m in self.messages if m.topic == topic]

    def counts(self) -> dict[str, int]:
        """Messages per topic."""
        out: dict[str, int] = {}
        for m in self.messages:
            out[m.topic] = out.get(m.topic, 0) + 1
        return out


def _typestore() -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def write_bag(path: Path, records: list[tuple[str, str, int, Any]], *,
              custom_data: dict[str, str] | None = None) -> TestBag:
    """Write (topic, msgtype, log_time_ns, rosbags message object) records to a new MCAP bag."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    ts = _typestore()
    written: list[BagMessage] = []
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        for key, value in (custom_data or {}).items():
            writer.set_custom_data(key, value)
        conns: dict[str, Any] = {}
        for topic, msgtype, _, _ in records:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=ts)
        for topic, msgtype, t_ns, msg in records:
            raw = bytes(ts.serialize_cdr(msg, msgtype))
            writer.write(conns[topic], t_ns, raw)
            written.append(BagMessage(topic, msgtype, t_ns, raw))
    written.sort(key=lambda m: m.log_time_ns)  # stable: equal stamps keep write order
    return TestBag(path=path, messages=written)


def write_test_bag(path: Path, *, frames: int = 5, start_ns: int = START_NS,
                   period_ns: int = FRAME_PERIOD_NS, stereo: bool = False, width: int = 8, height: int = 4,
                   custom_data: dict[str, str] | None = None) -> TestBag:
    """A converter-like bag: per frame an Image, a CameraInfo, an Odometry and a PoseStamped.

    Header stamps equal log times; image pixels encode the frame index so frames differ. Images of
    a few hundred KiB make the writer split the bag into several 1 MiB MCAP chunks.
    """
    ts = _typestore()
    Header = ts.types["std_msgs/msg/Header"]
    Time = ts.types["builtin_interfaces/msg/Time"]
    Image = ts.types["sensor_msgs/msg/Image"]
    CameraInfo = ts.types["sensor_msgs/msg/CameraInfo"]
    RegionOfInterest = ts.types["sensor_msgs/msg/RegionOfInterest"]
    Odometry = ts.types["nav_msgs/msg/Odometry"]
    PoseStamped = ts.types["geometry_msgs/msg/PoseStamped"]
    PoseWithCovariance = ts.types["geometry_msgs/msg/PoseWithCovariance"]
    TwistWithCovariance = ts.types["geometry_msgs/msg/TwistWithCovariance"]
    Pose = ts.types["geometry_msgs/msg/Pose"]
    Point = ts.types["geometry_msgs/msg/Point"]
    Quaternion = ts.types["geometry_msgs/msg/Quaternion"]
    Twist = ts.types["geometry_msgs/msg/Twist"]
    Vector3 = ts.types["geometry_msgs/msg/Vector3"]

    def header(t_ns: int, frame_id: str) -> Any:
        return Header(stamp=Time(sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000), frame_id=frame_id)

    def pose(k: int) -> Any:
        return Pose(position=Point(x=0.5 * k, y=-0.25 * k, z=0.1), orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))

    cams = ["cam0", "cam1"] if stereo else ["cam0"]
    records: list[tuple[str, str, int, Any]] = []
    for k in range(frames):
        t = start_ns + k * period_ns
        for cam in cams:
            frame_id = f"{cam}_optical"
            pixels = ((np.arange(width * height) + 17 * k + (cam == "cam1")) % 256).astype(np.uint8)
            records.append((f"/{cam}/image_rect", "sensor_msgs/msg/Image", t,
                            Image(header=header(t, frame_id), height=height, width=width, encoding="mono8",
                                  is_bigendian=0, step=width, data=pixels)))
            records.append((f"/{cam}/camera_info", "sensor_msgs/msg/CameraInfo", t,
                            CameraInfo(header=header(t, frame_id), height=height, width=width,
                                       distortion_model="plumb_bob", d=np.zeros(5),
                                       k=np.array([100.0, 0, 4, 0, 100.0, 2, 0, 0, 1]),
                                       r=np.eye(3).ravel(), p=np.array([100.0, 0, 4, 0, 0, 100.0, 2, 0, 0, 0, 1, 0]),
                                       binning_x=0, binning_y=0,
                                       roi=RegionOfInterest(x_offset=0, y_offset=0, height=0, width=0,
                                                            do_rectify=False))))
        records.append(("/slam/odometry", "nav_msgs/msg/Odometry", t,
                        Odometry(header=header(t, "odom"), child_frame_id="base_link",
                                 pose=PoseWithCovariance(pose=pose(k), covariance=np.eye(6).ravel() * 0.01),
                                 twist=TwistWithCovariance(twist=Twist(linear=Vector3(x=1.0, y=0.0, z=0.0),
                                                                       angular=Vector3(x=0.0, y=0.0, z=0.0)),
                                                           covariance=np.zeros(36)))))
        if k % 2 == 0:  # ground truth at half rate, as a sparser topic
            records.append(("/ground_truth/pose", "geometry_msgs/msg/PoseStamped", t,
                            PoseStamped(header=header(t, "map"), pose=pose(k))))
    if custom_data is None:
        custom_data = {ANCHOR_KEY: json.dumps(ANCHOR),
                       SOURCE_KEY: json.dumps({"dataset": "synthetic", "frames": frames})}
    return write_bag(path, records, custom_data=custom_data)
