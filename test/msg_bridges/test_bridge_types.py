"""MessageTypes back ends and the no-ROS-at-import contract of msg_bridges."""
from __future__ import annotations

import array
import dataclasses
import subprocess
import sys

import numpy as np

from msg_bridges.types import MessageTypes, byte_buffer, float64_sequence, rclpy_types, rosbags_types

ROS_MODULES = ("rclpy", "builtin_interfaces", "std_msgs", "sensor_msgs", "geometry_msgs", "nav_msgs",
               "rosgraph_msgs", "rosbags")


def test_importing_msg_bridges_imports_neither_rclpy_nor_message_packages_nor_rosbags() -> None:
    code = ("import sys, msg_bridges; "
            f"print(sorted({{m.split('.')[0] for m in sys.modules}} & set({ROS_MODULES!r})))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_rclpy_types_are_the_generated_classes_and_cached() -> None:
    from nav_msgs.msg import Odometry
    from sensor_msgs.msg import Image

    t = rclpy_types()
    assert t.kind == "rclpy" and t.Image is Image and t.Odometry is Odometry
    assert rclpy_types() is t


def test_rosbags_types_come_from_the_jazzy_typestore_and_are_cached_per_typestore(typestore) -> None:
    t = rosbags_types()
    assert t.kind == "rosbags"
    assert t.Image.__msgtype__ == "sensor_msgs/msg/Image"
    assert t.Clock.__msgtype__ == "rosgraph_msgs/msg/Clock"
    assert rosbags_types() is t
    mine = rosbags_types(typestore)
    assert mine is rosbags_types(typestore) and mine.Image is typestore.types["sensor_msgs/msg/Image"]


def test_every_message_type_attribute_names_the_same_interface_in_both_back_ends() -> None:
    ros, bag = rclpy_types(), rosbags_types()
    for f in dataclasses.fields(MessageTypes):
        if f.name == "kind":
            continue
        ros_cls, bag_cls = getattr(ros, f.name), getattr(bag, f.name)
        package = ros_cls.__module__.split(".")[0]
        assert bag_cls.__msgtype__ == f"{package}/msg/{ros_cls.__name__}" and ros_cls.__name__ == f.name


def test_sequence_fields_are_array_array_for_rclpy_and_numpy_for_rosbags() -> None:
    for types, kind in ((rclpy_types(), array.array), (rosbags_types(), np.ndarray)):
        seq, view = byte_buffer(types, 5)
        assert isinstance(seq, kind) and bytes(seq) == bytes(5)
        view[:] = np.arange(5)  # fills the field value in place
        assert bytes(seq) == bytes([0, 1, 2, 3, 4])
    assert byte_buffer(rclpy_types(), 5)[0].typecode == "B" and byte_buffer(rosbags_types(), 5)[0].dtype == np.uint8
    ros_d, bag_d = float64_sequence(rclpy_types(), [0.5, -1.0]), float64_sequence(rosbags_types(), [0.5, -1.0])
    assert isinstance(ros_d, array.array) and ros_d.typecode == "d" and list(ros_d) == [0.5, -1.0]
    assert isinstance(bag_d, np.ndarray) and bag_d.dtype == np.float64 and bag_d.tolist() == [0.5, -1.0]
