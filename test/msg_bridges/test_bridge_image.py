"""Image bridge: encodings, row padding, byte order, zero-copy views and error messages."""
from __future__ import annotations

import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from msg_bridges import ImageBridgeError, msg_stamp_ns, image_to_numpy, numpy_to_image
from msg_bridges.time import make_header
from msg_bridges.types import byte_buffer

SHAPES = {"mono8": (4, 5), "mono16": (4, 5), "rgb8": (4, 5, 3), "bgr8": (4, 5, 3)}
DTYPES = {"mono8": np.uint8, "mono16": np.uint16, "rgb8": np.uint8, "bgr8": np.uint8}


def _random_image(rng: np.random.Generator, encoding: str, shape: tuple[int, ...] | None = None) -> np.ndarray:
    dtype = DTYPES[encoding]
    return rng.integers(0, np.iinfo(dtype).max, size=shape or SHAPES[encoding], dtype=dtype, endpoint=True)


def _bytes_field(types, data: bytes):
    seq, buf = byte_buffer(types, len(data))
    buf[:] = np.frombuffer(data, np.uint8)
    return seq


def _raw_image(types, *, encoding: str, height: int, width: int, step: int, data: bytes,
               is_bigendian: int = 0):
    return types.Image(header=make_header(0, "cam0", types), height=height, width=width, encoding=encoding,
                       is_bigendian=is_bigendian, step=step,
                       data=_bytes_field(types, data))


@pytest.mark.parametrize("encoding", sorted(SHAPES))
@pytest.mark.parametrize("pad", [0, 3])
def test_image_round_trips_exactly_for_each_encoding_with_and_without_row_padding(types, rng, encoding, pad):
    arr = _random_image(rng, encoding)
    row_bytes = arr.shape[1] * arr[0, 0].size * arr.itemsize
    msg = numpy_to_image(arr, encoding, 1_585_312_345_123_456_789, "cam0", types, step=row_bytes + pad)
    assert (msg.height, msg.width, msg.step, msg.encoding) == (4, 5, row_bytes + pad, encoding)
    assert msg.is_bigendian == 0 and len(msg.data) == 4 * (row_bytes + pad)
    assert msg.header.frame_id == "cam0" and msg_stamp_ns(msg.header) == 1_585_312_345_123_456_789
    out = image_to_numpy(msg)
    assert out.dtype == arr.dtype and out.shape == arr.shape
    np.testing.assert_array_equal(out, arr)


def test_numpy_to_image_zero_fills_row_padding_and_writes_mono16_little_endian(types) -> None:
    arr = np.array([[0x0102, 0x0304]], dtype=np.uint16)
    msg = numpy_to_image(arr, "mono16", 0, "cam0", types, step=6)
    assert bytes(msg.data) == bytes([0x02, 0x01, 0x04, 0x03, 0, 0])


@pytest.mark.parametrize("encoding", sorted(SHAPES))
def test_image_to_numpy_returns_a_view_of_the_message_data(types, rng, encoding) -> None:
    msg = numpy_to_image(_random_image(rng, encoding), encoding, 0, "cam0", types, step=32)
    out = image_to_numpy(msg)
    assert np.shares_memory(out, np.frombuffer(msg.data, np.uint8))


def test_numpy_to_image_copies_so_later_changes_to_the_array_do_not_reach_the_message(types, rng) -> None:
    arr = _random_image(rng, "rgb8")
    msg = numpy_to_image(arr, "rgb8", 0, "cam0", types)
    before = image_to_numpy(msg).copy()
    arr[...] = 0
    np.testing.assert_array_equal(image_to_numpy(msg), before)


def test_numpy_to_image_accepts_non_contiguous_arrays(types, rng) -> None:
    arr = _random_image(rng, "bgr8", (6, 10, 3))[::2, ::3]
    np.testing.assert_array_equal(image_to_numpy(numpy_to_image(arr, "bgr8", 0, "cam0", types)), arr)


def test_image_to_numpy_skips_row_padding_bytes_whatever_they_hold(types) -> None:
    rows = [bytes([1, 2, 3]) + b"\xff\xee", bytes([4, 5, 6]) + b"\xdd\xcc"]
    msg = _raw_image(types, encoding="mono8", height=2, width=3, step=5, data=b"".join(rows))
    np.testing.assert_array_equal(image_to_numpy(msg), [[1, 2, 3], [4, 5, 6]])


def test_big_endian_mono16_decodes_to_native_uint16_values(types) -> None:
    msg = _raw_image(types, encoding="mono16", height=1, width=2, step=4,
                     data=bytes([0x01, 0x02, 0xAB, 0xCD]), is_bigendian=1)
    out = image_to_numpy(msg)
    assert out.dtype == np.uint16 and out.dtype.isnative
    assert out.tolist() == [[0x0102, 0xABCD]]


def test_is_bigendian_is_irrelevant_for_8_bit_encodings(types) -> None:
    msg = _raw_image(types, encoding="mono8", height=1, width=2, step=2, data=b"\x01\x02", is_bigendian=1)
    assert image_to_numpy(msg).tolist() == [[1, 2]]
    assert np.shares_memory(image_to_numpy(msg), np.frombuffer(msg.data, np.uint8))


def test_rgb8_keeps_channel_order(types) -> None:
    msg = _raw_image(types, encoding="rgb8", height=1, width=2, step=6, data=bytes([10, 20, 30, 40, 50, 60]))
    assert image_to_numpy(msg).tolist() == [[[10, 20, 30], [40, 50, 60]]]


def test_empty_images_round_trip(types) -> None:
    for arr, encoding in ((np.zeros((0, 5), np.uint8), "mono8"), (np.zeros((3, 0, 3), np.uint8), "rgb8")):
        out = image_to_numpy(numpy_to_image(arr, encoding, 0, "cam0", types))
        assert out.shape == arr.shape


@pytest.mark.parametrize("encoding", ["yuv422", "32FC1", "16UC1", "MONO8", ""])
def test_unsupported_encodings_are_rejected_naming_the_encoding(types, encoding) -> None:
    msg = _raw_image(types, encoding=encoding, height=1, width=1, step=4, data=bytes(4))
    with pytest.raises(ImageBridgeError, match=rf"encoding '{encoding}' is not supported.*mono16"):
        image_to_numpy(msg)
    with pytest.raises(ImageBridgeError, match=rf"encoding '{encoding}' is not supported"):
        numpy_to_image(np.zeros((1, 1), np.uint8), encoding, 0, "cam0", types)


def test_data_shorter_than_step_times_height_is_rejected_with_both_sizes(types) -> None:
    msg = _raw_image(types, encoding="rgb8", height=3, width=4, step=12, data=bytes(35))
    with pytest.raises(ImageBridgeError, match=r"rgb8 image 4x3 with step 12 needs 36 bytes but data has 35"):
        image_to_numpy(msg)


def test_a_step_smaller_than_a_row_is_rejected_when_decoding(types) -> None:
    msg = _raw_image(types, encoding="mono16", height=2, width=4, step=7, data=bytes(16))
    with pytest.raises(ImageBridgeError, match=r"mono16 image 4x2: step 7 < width\*bytes_per_pixel = 8"):
        image_to_numpy(msg)


def test_a_step_smaller_than_a_row_is_rejected_when_encoding(types) -> None:
    with pytest.raises(ImageBridgeError, match=r"bgr8 image 4x2: step 11 < .* = 12; pass step=None"):
        numpy_to_image(np.zeros((2, 4, 3), np.uint8), "bgr8", 0, "cam0", types, step=11)


@pytest.mark.parametrize(("arr", "encoding"), [
    (np.zeros((2, 3), np.float32), "mono8"),
    (np.zeros((2, 3), np.uint8), "mono16"),
    (np.zeros((2, 3), np.int16), "mono16"),
    (np.zeros((2, 3), np.uint8), "rgb8"),
    (np.zeros((2, 3, 4), np.uint8), "bgr8"),
    (np.zeros((2, 3, 1), np.uint8), "mono8"),
    (np.zeros(6, np.uint8), "mono8"),
])
def test_arrays_of_the_wrong_dtype_or_shape_are_rejected_naming_what_is_expected(types, arr, encoding) -> None:
    with pytest.raises(ImageBridgeError, match=rf"{encoding} image needs a .* array but got a.shape=\("):
        numpy_to_image(arr, encoding, 0, "cam0", types)


@settings(max_examples=60, deadline=None, derandomize=True, database=None)
@given(encoding=st.sampled_from(sorted(SHAPES)), height=st.integers(0, 7), width=st.integers(0, 7),
       pad=st.integers(0, 5), big_endian_input=st.booleans(), seed=st.integers(0, 2**32 - 1))
def test_any_image_round_trips_bit_exactly(types, encoding, height, width, pad, big_endian_input, seed) -> None:
    shape = (height, width) if encoding.startswith("mono") else (height, width, 3)
    arr = _random_image(np.random.default_rng(seed), encoding, shape)
    if big_endian_input:
        arr = arr.astype(arr.dtype.newbyteorder(">" if sys.byteorder == "little" else "<"))
    row_bytes = width * (3 if arr.ndim == 3 else 1) * arr.itemsize
    out = image_to_numpy(numpy_to_image(arr, encoding, 0, "cam0", types, step=row_bytes + pad))
    assert out.shape == arr.shape and out.dtype.isnative
    np.testing.assert_array_equal(out, arr)
