"""The image checks of the graph's entry: an Image's claimed fields read from raw CDR, and refused or taken.

Whatever bytes arrive on an image topic, reading the layout gives an ImageLayout or an
ImageBridgeError; an image the check takes decodes to exactly its claimed shape; a claimed size
above the cap is refused from its size fields alone.
"""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import msg_bridges as mb
from msg_bridges.types import rosbags_types

SETTINGS = settings(max_examples=200, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


def _typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def _cdr(msg, little_endian: bool = True) -> bytes:
    return bytes(_typestore().serialize_cdr(msg, "sensor_msgs/msg/Image", little_endian=little_endian))


@SETTINGS
@given(encoding=st.sampled_from(sorted(mb.image.ENCODINGS)), h=st.integers(1, 6), w=st.integers(1, 7),
       pad=st.integers(0, 5), frame=st.text(max_size=12).filter(lambda s: "\x00" not in s),
       stamp=st.integers(0, 2**31 * 1_000_000_000 - 1), little=st.booleans())
def test_the_layout_read_from_raw_cdr_equals_the_deserialized_messages_fields(
        encoding: str, h: int, w: int, pad: int, frame: str, stamp: int, little: bool) -> None:
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import Image

    dtype, channels = mb.image.ENCODINGS[encoding]
    arr = np.zeros((h, w, channels) if channels > 1 else (h, w), dtype)
    msg = mb.numpy_to_image(arr, encoding, stamp, frame, rosbags_types(),
                            step=w * channels * dtype.itemsize + pad)
    raw = _cdr(msg, little)
    layout = mb.image_layout_from_cdr(raw)
    if little:  # rclpy deserializes little-endian CDR as published on this host
        assert layout == mb.image_layout(deserialize_message(raw, Image))
    assert (layout.stamp_ns, layout.frame_id, layout.height, layout.width, layout.step) == (
        stamp, frame, h, w, msg.step)
    mb.check_image_layout(layout, expected_size=(w, h))


@SETTINGS
@given(data=st.binary(max_size=200))
def test_the_layout_of_any_bytes_is_a_layout_or_an_image_error(data: bytes) -> None:
    try:
        layout = mb.image_layout_from_cdr(data)
    except mb.ImageBridgeError as err:
        assert err.reason == "cdr"
        return
    assert layout.data_size <= len(data)


@SETTINGS
@given(height=st.one_of(st.integers(0, 6), st.sampled_from([20000, 2**32 - 1])),
       width=st.one_of(st.integers(0, 6), st.sampled_from([20000, 2**32 - 1])),
       step=st.one_of(st.integers(0, 30), st.sampled_from([2**31, 2**32 - 1])),
       encoding=st.sampled_from(["mono8", "mono16", "rgb8", "bgr8", "yuv422", "32FC1", ""]),
       size=st.integers(0, 200), nanosec=st.sampled_from([0, 999_999_999, 1_000_000_000, 2**32 - 1]),
       expected=st.one_of(st.none(), st.tuples(st.integers(1, 6), st.integers(1, 6))))
def test_an_image_the_check_takes_decodes_to_its_claimed_shape_and_any_other_is_refused_with_a_reason(
        height: int, width: int, step: int, encoding: str, size: int, nanosec: int,
        expected: tuple[int, int] | None) -> None:
    t = rosbags_types()
    msg = t.Image(header=t.Header(stamp=t.Time(sec=3, nanosec=nanosec), frame_id="cam0"), height=height, width=width,
                  encoding=encoding, is_bigendian=0, step=step, data=np.zeros(size, np.uint8))
    layout = mb.image_layout_from_cdr(_cdr(msg))
    try:
        mb.check_image_layout(layout, expected_size=expected)
    except mb.ImageBridgeError as err:
        assert err.reason in ("stamp", "encoding", "size", "too_large", "layout")
        return
    arr = mb.image_to_numpy(msg)
    assert arr.shape[:2] == (height, width) and (expected is None or (width, height) == expected)
    assert height * width <= mb.MAX_IMAGE_PIXELS


def test_a_20000_by_20000_image_is_refused_from_its_size_fields_without_its_pixels() -> None:
    t = rosbags_types()
    msg = t.Image(header=t.Header(stamp=t.Time(sec=3, nanosec=0), frame_id="cam0"), height=20000, width=20000,
                  encoding="mono8", is_bigendian=0, step=20000, data=np.zeros(16, np.uint8))
    with pytest.raises(mb.ImageBridgeError, match="20000x20000") as err:
        mb.check_image_layout(mb.image_layout_from_cdr(_cdr(msg)))
    assert err.value.reason == "too_large"


def test_a_truncated_message_is_a_cdr_error_naming_the_field_it_ends_in() -> None:
    t = rosbags_types()
    msg = mb.numpy_to_image(np.zeros((4, 4), np.uint8), "mono8", 5, "cam0", t)
    raw = _cdr(msg)
    with pytest.raises(mb.ImageBridgeError, match="truncated") as err:
        mb.image_layout_from_cdr(raw[:-3])
    assert err.value.reason == "cdr"
    with pytest.raises(mb.ImageBridgeError, match="encoding"):
        mb.image_layout_from_cdr(raw[:34])  # 4 + 8 (stamp) + 9 (frame id) + 3 padding + 8 (size) + 2


def test_a_camera_info_claiming_a_size_above_the_cap_is_refused() -> None:
    from cyberloc_ros.camera import PinholeCamera

    cam = PinholeCamera(width=800, height=400, fx=500.0, fy=500.0, cx=400.0, cy=200.0)
    info = mb.pinhole_to_camera_info(cam, 5, "cam0", rosbags_types())
    info.width = info.height = 20000
    with pytest.raises(mb.CameraInfoBridgeError, match="20000x20000") as err:
        mb.camera_info_to_pinhole(info)
    assert err.value.reason == "too_large"
