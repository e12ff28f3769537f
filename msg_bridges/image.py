"""sensor_msgs/Image <-> numpy arrays for the mono8, mono16, rgb8 and bgr8 encodings."""
from __future__ import annotations

from typing import Any

import numpy as np

from msg_bridges.errors import ImageBridgeError
from msg_bridges.time import make_header
from msg_bridges.types import MessageTypes, byte_buffer, resolve_types

__all__ = ["ENCODINGS", "image_to_numpy", "numpy_to_image"]

# encoding -> (channel dtype, channels)
ENCODINGS: dict[str, tuple[np.dtype, int]] = {
    "mono8": (np.dtype(np.uint8), 1),
    "mono16": (np.dtype(np.uint16), 1),
    "rgb8": (np.dtype(np.uint8), 3),
    "bgr8": (np.dtype(np.uint8), 3),
}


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
