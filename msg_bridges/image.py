"""sensor_msgs/Image <-> numpy arrays for the mono8, mono16, rgb8 and bgr8 encodings."""
from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Any

import numpy as np

from msg_bridges.errors import ImageBridgeError
from msg_bridges.time import make_header
from msg_bridges.types import MessageTypes, byte_buffer, resolve_types

__all__ = [
    "ENCODINGS",
    "ImageLayout",
    "MAX_IMAGE_PIXELS",
    "MAX_IMAGE_SIDE",
    "check_image_layout",
    "image_layout",
    "image_layout_from_cdr",
    "image_to_numpy",
    "numpy_to_image",
]

# encoding -> (channel dtype, channels)
ENCODINGS: dict[str, tuple[np.dtype, int]] = {
    "mono8": (np.dtype(np.uint8), 1),
    "mono16": (np.dtype(np.uint16), 1),
    "rgb8": (np.dtype(np.uint8), 3),
    "bgr8": (np.dtype(np.uint8), 3),
}

# The largest image the graph takes: 8K UHD, and no side beyond 16384 px. A claimed size above it is
# refused from the message's size fields alone, before the pixels are read or copied.
MAX_IMAGE_SIDE = 16384
MAX_IMAGE_PIXELS = 7680 * 4320
_MAX_NAME_BYTES = 4096  # frame_id and encoding strings: longer is not a camera driver's message
_NS = 1_000_000_000


@dataclass(frozen=True)
class ImageLayout:
    """What an Image claims about itself (header and size fields), without its pixels."""

    sec: int
    nanosec: int
    frame_id: str
    height: int
    width: int
    encoding: str
    is_bigendian: int
    step: int
    data_size: int  # bytes actually carried

    @property
    def stamp_ns(self) -> int:
        """The header stamp in ns as the raw-CDR readers compute it (sec * 1e9 + nanosec)."""
        return self.sec * _NS + self.nanosec


class _Cdr:
    """A cursor over plain CDR (XCDR1) bytes; alignment is relative to the payload after the 4-byte header."""

    def __init__(self, raw: bytes) -> None:
        if len(raw) < 4 or raw[0] != 0 or raw[1] not in (0, 1):
            raise ImageBridgeError(f"{len(raw)}-byte message is not plain CDR (encapsulation "
                                   f"{bytes(raw[:2]).hex() or 'missing'})", reason="cdr")
        self.raw, self.pos, self.end = raw, 4, "<" if raw[1] == 1 else ">"

    def _take(self, fmt: str, size: int, what: str) -> Any:
        self.pos += (-(self.pos - 4)) % size
        if self.pos + size > len(self.raw):
            raise ImageBridgeError(f"Image CDR of {len(self.raw)} bytes ends inside {what}", reason="cdr")
        (value,) = struct.unpack_from(self.end + fmt, self.raw, self.pos)
        self.pos += size
        return value

    def u32(self, what: str) -> int:
        return int(self._take("I", 4, what))

    def i32(self, what: str) -> int:
        return int(self._take("i", 4, what))

    def u8(self, what: str) -> int:
        return int(self._take("B", 1, what))

    def string(self, what: str) -> str:
        n = self.u32(what)
        if n > _MAX_NAME_BYTES or self.pos + n > len(self.raw):
            raise ImageBridgeError(f"Image CDR: {what} claims {n} bytes ({len(self.raw) - self.pos} left)",
                                   reason="cdr")
        text = bytes(self.raw[self.pos:self.pos + n]).split(b"\0", 1)[0]
        self.pos += n
        return text.decode("utf-8", errors="replace")


def image_layout_from_cdr(raw: bytes) -> ImageLayout:
    """The ImageLayout of a serialized sensor_msgs/Image, read field by field without copying the pixels."""
    c = _Cdr(memoryview(raw).cast("B") if not isinstance(raw, bytes) else raw)
    sec, nanosec = c.i32("header.stamp.sec"), c.u32("header.stamp.nanosec")
    frame_id = c.string("header.frame_id")
    height, width = c.u32("height"), c.u32("width")
    encoding = c.string("encoding")
    is_bigendian = c.u8("is_bigendian")
    step = c.u32("step")
    size = c.u32("data")
    if c.pos + size > len(c.raw):
        raise ImageBridgeError(f"Image CDR of {len(c.raw)} bytes claims {size} bytes of data but carries "
                               f"{len(c.raw) - c.pos}; the message is truncated", reason="cdr")
    return ImageLayout(sec=sec, nanosec=nanosec, frame_id=frame_id, height=height, width=width, encoding=encoding,
                       is_bigendian=is_bigendian, step=step, data_size=size)


def image_layout(msg: Any) -> ImageLayout:
    """The ImageLayout of a deserialized Image message."""
    return ImageLayout(sec=int(msg.header.stamp.sec), nanosec=int(msg.header.stamp.nanosec),
                       frame_id=str(msg.header.frame_id), height=int(msg.height), width=int(msg.width),
                       encoding=str(msg.encoding), is_bigendian=int(msg.is_bigendian), step=int(msg.step),
                       data_size=len(msg.data))


def check_image_layout(layout: ImageLayout, *, expected_size: tuple[int, int] | None = None,
                       max_pixels: int = MAX_IMAGE_PIXELS, what: str = "image") -> None:
    """Refuse an image the graph cannot take, from its claimed fields alone (ImageBridgeError with a reason).

    Checked: a valid stamp (nanosec < 1e9; zero is left to the stamp gate), a supported encoding,
    a non-empty size under MAX_IMAGE_SIDE / `max_pixels` ("too_large"), ``step`` at least a row
    (and rows under the byte cap), data of exactly ``height * step`` bytes ("layout"), and (width, height) equal to
    `expected_size`, the camera_info's, when given ("size").
    """
    where = f"{what} at {layout.sec}.{layout.nanosec:09d} s" if 0 <= layout.nanosec < _NS else what
    if not (0 <= layout.sec and 0 <= layout.nanosec < _NS):
        raise ImageBridgeError(f"{what}: header stamp sec={layout.sec}, nanosec={layout.nanosec} is not a valid "
                               f"ROS time (sec >= 0, nanosec < 1e9)", reason="stamp")
    if layout.encoding not in ENCODINGS:
        raise ImageBridgeError(f"{where}: encoding {layout.encoding!r} is not one of {sorted(ENCODINGS)}",
                               reason="encoding")
    w, h = layout.width, layout.height
    if w < 1 or h < 1:
        raise ImageBridgeError(f"{where}: size {w}x{h} is empty", reason="size")
    if w > MAX_IMAGE_SIDE or h > MAX_IMAGE_SIDE or w * h > max_pixels:
        raise ImageBridgeError(f"{where}: size {w}x{h} is above the {max_pixels}-pixel (side {MAX_IMAGE_SIDE}) "
                               f"cap of the graph's images", reason="too_large")
    dtype, channels = ENCODINGS[layout.encoding]
    row_bytes = w * channels * dtype.itemsize
    if layout.step < row_bytes:
        raise ImageBridgeError(f"{where}: step {layout.step} < {row_bytes}, the bytes of a {w}-px {layout.encoding} "
                               f"row", reason="layout")
    if h * layout.step > 6 * max_pixels:  # 3 bytes a pixel at most, and as much again of row padding
        raise ImageBridgeError(f"{where}: {h} rows of step {layout.step} are above the graph's cap of "
                               f"{6 * max_pixels} bytes", reason="too_large")
    if layout.data_size != h * layout.step:
        raise ImageBridgeError(f"{where}: {layout.data_size} bytes of data, height * step = {h * layout.step}",
                               reason="layout")
    if expected_size is not None and (w, h) != tuple(expected_size):
        raise ImageBridgeError(f"{where} is {w}x{h} but its camera_info says {expected_size[0]}x{expected_size[1]}",
                               reason="size")


def _encoding(encoding: str) -> tuple[np.dtype, int]:
    """(channel dtype, channels) of a supported encoding."""
    if encoding not in ENCODINGS:
        raise ImageBridgeError(
            f"image encoding {encoding!r} is not supported; expected one of {sorted(ENCODINGS)} "
            f"(convert the image, e.g. with cv2.cvtColor, before bridging)")
    return ENCODINGS[encoding]


def _strided(shape: tuple[int, ...], dtype: np.dtype, buffer: Any, step: int) -> np.ndarray:
    """A view of `buffer` as rows `step` bytes apart, pixels and channels packed."""
    channels = shape[2] if len(shape) == 3 else 1
    strides = (step, channels * dtype.itemsize, dtype.itemsize)[:len(shape)]
    return np.ndarray(shape, dtype=dtype, buffer=buffer, strides=strides)


def image_to_numpy(msg: Any) -> np.ndarray:
    """(H, W) or (H, W, 3) array of an Image, a view of `msg.data` unless a byte swap is needed."""
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    dtype, channels = _encoding(msg.encoding)
    row_bytes = width * channels * dtype.itemsize
    data = np.frombuffer(msg.data, dtype=np.uint8)
    if step < row_bytes:
        raise ImageBridgeError(
            f"{msg.encoding} image {width}x{height}: step {step} < width*bytes_per_pixel = {row_bytes}; "
            f"the publisher must set step >= {row_bytes}")
    if data.size < step * height:
        raise ImageBridgeError(
            f"{msg.encoding} image {width}x{height} with step {step} needs {step * height} bytes "
            f"but data has {data.size}; check the publisher's height, step and data")
    big = bool(msg.is_bigendian) and dtype.itemsize > 1
    wire = dtype.newbyteorder(">" if big else "<")
    shape = (height, width) if channels == 1 else (height, width, channels)
    arr = _strided(shape, wire, data, step)
    return arr if wire.isnative else arr.astype(dtype.newbyteorder("="))


def numpy_to_image(arr: np.ndarray, encoding: str, stamp_ns: int, frame_id: str,
                   types: MessageTypes | None = None, step: int | None = None) -> Any:
    """Image message of an (H, W) or (H, W, 3) array; rows padded with zeros to `step` bytes."""
    a = np.asarray(arr)
    dtype, channels = _encoding(encoding)
    expected = "(H, W)" if channels == 1 else "(H, W, 3)"
    if (a.dtype.kind != dtype.kind or a.dtype.itemsize != dtype.itemsize
            or a.ndim != (2 if channels == 1 else 3) or (channels == 3 and a.shape[2] != 3)):
        raise ImageBridgeError(
            f"{encoding} image needs a {expected} {dtype.name} array but got {a.shape=} {a.dtype=}; "
            f"convert it (e.g. arr.astype(np.{dtype.name})) or choose the matching encoding")
    height, width = a.shape[:2]
    row_bytes = width * channels * dtype.itemsize
    step = row_bytes if step is None else int(step)
    if step < row_bytes:
        raise ImageBridgeError(
            f"{encoding} image {width}x{height}: step {step} < width*bytes_per_pixel = {row_bytes}; "
            f"pass step=None or step >= {row_bytes}")
    t = resolve_types(types)
    data, buf = byte_buffer(t, height * step)
    _strided(a.shape, dtype.newbyteorder("<"), buf, step)[...] = a
    return t.Image(header=make_header(stamp_ns, frame_id, t), height=int(height), width=int(width),
                   encoding=encoding, is_bigendian=0, step=step, data=data)
