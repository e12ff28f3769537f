"""Pure conversions between ROS 2 messages (rclpy or rosbags classes) and numpy / core records."""
from __future__ import annotations

from msg_bridges.camera_info import (
    camera_info_to_pinhole,
    camera_infos_to_stereo_rig,
    pinhole_to_camera_info,
    stereo_rig_to_camera_infos,
)
from msg_bridges.errors import (
    BridgeError,
    CameraInfoBridgeError,
    ImageBridgeError,
    PointCloudBridgeError,
    PoseBridgeError,
    TimeBridgeError,
)
from msg_bridges.image import image_to_numpy, numpy_to_image
from msg_bridges.pointcloud import pointcloud2_to_structured, structured_to_pointcloud2
from msg_bridges.pose import (
    OdometryRecord,
    StampedPoseWithCovariance,
    StampedTransform,
    check_covariance,
    gtsam_covariance_from_ros,
    odometry_to_record,
    pose_stamped_to_record,
    pose_to_transform,
    pose_with_covariance_stamped_to_record,
    record_to_odometry,
    record_to_pose_stamped,
    record_to_pose_with_covariance_stamped,
    ros_covariance_from_gtsam,
    transform_to_pose,
)
from msg_bridges.time import clock_to_ns, header_stamp_ns, make_header, ns_to_clock, ns_to_time, time_to_ns
from msg_bridges.types import MessageTypes, rclpy_types, rosbags_types

__all__ = [
    "BridgeError",
    "CameraInfoBridgeError",
    "ImageBridgeError",
    "MessageTypes",
    "OdometryRecord",
    "PointCloudBridgeError",
    "PoseBridgeError",
    "StampedPoseWithCovariance",
    "StampedTransform",
    "TimeBridgeError",
    "camera_info_to_pinhole",
    "camera_infos_to_stereo_rig",
    "check_covariance",
    "clock_to_ns",
    "gtsam_covariance_from_ros",
    "header_stamp_ns",
    "image_to_numpy",
    "make_header",
    "ns_to_clock",
    "ns_to_time",
    "numpy_to_image",
    "odometry_to_record",
    "pinhole_to_camera_info",
    "pointcloud2_to_structured",
    "pose_stamped_to_record",
    "pose_to_transform",
    "pose_with_covariance_stamped_to_record",
    "rclpy_types",
    "record_to_odometry",
    "record_to_pose_stamped",
    "record_to_pose_with_covariance_stamped",
    "ros_covariance_from_gtsam",
    "rosbags_types",
    "stereo_rig_to_camera_infos",
    "structured_to_pointcloud2",
    "time_to_ns",
    "transform_to_pose",
]
