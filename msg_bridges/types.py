"""The message classes a bridge builds: rclpy's generated classes or a rosbags typestore's."""
from __future__ import annotations

import array
import functools
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

__all__ = [
    "MessageTypes",
    "byte_buffer",
    "float64_sequence",
    "resolve_types",
    "rclpy_types",
    "rosbags_types",
]

# Attribute name -> ROS 2 interface name; one table drives both back ends.
_INTERFACES = {
    "Time": "builtin_interfaces/msg/Time",
    "Duration": "builtin_interfaces/msg/Duration",
    "Header": "std_msgs/msg/Header",
    "Image": "sensor_msgs/msg/Image",
    "CameraInfo": "sensor_msgs/msg/CameraInfo",
    "RegionOfInterest": "sensor_msgs/msg/RegionOfInterest",
    "Point": "geometry_msgs/msg/Point",
    "Quaternion": "geometry_msgs/msg/Quaternion",
    "Pose": "geometry_msgs/msg/Pose",
    "PoseStamped": "geometry_msgs/msg/PoseStamped",
    "PoseWithCovariance": "geometry_msgs/msg/PoseWithCovariance",
    "PoseWithCovarianceStamped": "geometry_msgs/msg/PoseWithCovarianceStamped",
    "Vector3": "geometry_msgs/msg/Vector3",
    "Twist": "geometry_msgs/msg/Twist",
    "TwistWithCovariance": "geometry_msgs/msg/TwistWithCovariance",
    "Odometry": "nav_msgs/msg/Odometry",
    "PointField": "sensor_msgs/msg/PointField",
    "PointCloud2": "sensor_msgs/msg/PointCloud2",
    "Clock": "rosgraph_msgs/msg/Clock",
    "NavSatFix": "sensor_msgs/msg/NavSatFix",
    "NavSatStatus": "sensor_msgs/msg/NavSatStatus",
    "Imu": "sensor_msgs/msg/Imu",
    "Path": "nav_msgs/msg/Path",
}


@dataclass(frozen=True, kw_only=True)
class MessageTypes:
    """Message classes of one back end; `kind` says how array fields must be passed."""

    kind: Literal["rclpy", "rosbags"]
    Time: Any
    Duration: Any
    Header: Any
    Image: Any
    CameraInfo: Any
    RegionOfInterest: Any
    Point: Any
    Quaternion: Any
    Pose: Any
    PoseStamped: Any
    PoseWithCovariance: Any
    PoseWithCovarianceStamped: Any
    Vector3: Any
    Twist: Any
    TwistWithCovariance: Any
    Odometry: Any
    PointField: Any
    PointCloud2: Any
    Clock: Any
    NavSatFix: Any
    NavSatStatus: Any
    Imu: Any
    Path: Any



@functools.cache
def rclpy_types() -> MessageTypes:
    """The rclpy message classes (imported on first call, then cached)."""
    import importlib

    classes = {}
    for attr, name in _INTERFACES.items():
        package, _, cls = name.split("/")
        classes[attr] = getattr(importlib.import_module(f"{package}.msg"), cls)
    return MessageTypes(kind="rclpy", **classes)


@functools.lru_cache(maxsize=8)
def _rosbags_types(typestore: Any) -> MessageTypes:
    return MessageTypes(kind="rosbags", **{attr: typestore.types[name] for attr, name in _INTERFACES.items()})


def rosbags_types(typestore: Any = None) -> MessageTypes:
    """The message classes of a rosbags typestore (default: ROS 2 Jazzy), cached per typestore."""
    if typestore is None:
        return _default_rosbags_types()
    return _rosbags_types(typestore)


@functools.cache
def _default_rosbags_types() -> MessageTypes:
    from rosbags.typesys import Stores, get_typestore

    return _rosbags_types(get_typestore(Stores.ROS2_JAZZY))


def resolve_types(types: MessageTypes | None) -> MessageTypes:
    """`types`, or the rclpy classes when it is None."""
    return rclpy_types() if types is None else types


def byte_buffer(types: MessageTypes, nbytes: int) -> tuple[Any, np.ndarray]:
    """A zeroed `uint8[]` field value of `nbytes` and a writable uint8 view of it to fill in place."""
    if types.kind == "rosbags":
        buf = np.zeros(nbytes, np.uint8)
        return buf, buf
    # rclpy copies array('B') with memcpy but iterates element-wise over numpy arrays.
    seq = array.array("B", b"\0") * nbytes
    return seq, np.frombuffer(seq, np.uint8)


def float64_sequence(types: MessageTypes, values: np.ndarray) -> Any:
    """A `float64[]` (unbounded) field value; fixed-size float64[N] fields take numpy on both back ends."""
    v = np.ascontiguousarray(values, dtype=np.float64).reshape(-1)
    if types.kind == "rosbags":
        return v.copy()
    out = array.array("d")
    out.frombytes(v.view(np.uint8))
    return out
