"""1-D numpy structured arrays (the pipeline's tables) <-> sensor_msgs/PointCloud2."""
from __future__ import annotations

import sys
from typing import Any

import numpy as np

from msg_bridges.errors import PointCloudBridgeError
from msg_bridges.time import make_header
from msg_bridges.types import MessageTypes, byte_buffer, resolve_types

__all__ = ["MAX_TABLE_FIELDS", "POINTFIELD_DTYPES", "pointcloud2_to_structured", "pointcloud2_to_table",
           "structured_to_pointcloud2"]

# sensor_msgs/PointField datatype constants -> numpy base types (byte order applied separately).
POINTFIELD_DTYPES: dict[int, np.dtype] = {
    1: np.dtype(np.int8), 2: np.dtype(np.uint8), 3: np.dtype(np.int16), 4: np.dtype(np.uint16),
    5: np.dtype(np.int32), 6: np.dtype(np.uint32), 7: np.dtype(np.float32), 8: np.dtype(np.float64),
}
_DATATYPE_OF = {(dt.kind, dt.itemsize): code for code, dt in POINTFIELD_DTYPES.items()}
# More fields than any table of the graph has (the features table: 4): a message with more is not one of them.
MAX_TABLE_FIELDS = 64


def _little_endian_layout(dtype: np.dtype) -> tuple[np.dtype, list[tuple[str, int, int, int]]]:
    """Little-endian copy of a table dtype (same offsets, itemsize) and its (name, offset, datatype, count)."""
    if not dtype.names:
        raise PointCloudBridgeError(
            f"table dtype {dtype} has no named fields; build it as a structured array, "
            f"e.g. np.zeros(n, dtype=[('u', 'f4'), ('v', 'f4')])")
    formats, layout = [], []
    for name in dtype.names:
        ftype, offset = dtype.fields[name][:2]
        base, shape = ftype.base, ftype.shape
        code = _DATATYPE_OF.get((base.kind, base.itemsize))
        if code is None or len(shape) > 1:
            raise PointCloudBridgeError(
                f"table field {name!r} has dtype {ftype}; PointCloud2 fields must be scalars or 1-D "
                f"subarrays of int8/uint8/int16/uint16/int32/uint32/float32/float64 (cast it, e.g. int64 -> "
                f"int32 or float64, bool -> uint8)")
        count = shape[0] if shape else 1
        if count < 1:
            raise PointCloudBridgeError(f"table field {name!r} has an empty subarray shape {shape}")
        formats.append((base.newbyteorder("<"), shape) if shape else base.newbyteorder("<"))
        layout.append((name, int(offset), code, int(count)))
    le = np.dtype({"names": list(dtype.names), "formats": formats,
                   "offsets": [entry[1] for entry in layout], "itemsize": dtype.itemsize})
    return le, layout


def structured_to_pointcloud2(table: np.ndarray, stamp_ns: int, frame_id: str,
                              types: MessageTypes | None = None) -> Any:
    """PointCloud2 (height 1, width N, little-endian, dense) of a 1-D structured array."""
    a = np.asarray(table)
    if a.ndim != 1:
        raise PointCloudBridgeError(f"table {a.shape=} but expected (N,); flatten it with table.reshape(-1)")
    le, layout = _little_endian_layout(a.dtype)
    t = resolve_types(types)
    data, buf = byte_buffer(t, a.shape[0] * le.itemsize)  # zeroed: padding bytes are deterministic
    buf.view(le)[...] = a
    return t.PointCloud2(
        header=make_header(stamp_ns, frame_id, t), height=1, width=int(a.shape[0]),
        fields=[t.PointField(name=name, offset=offset, datatype=code, count=count)
                for name, offset, code, count in layout],
        is_bigendian=False, point_step=int(le.itemsize), row_step=int(le.itemsize * a.shape[0]),
        data=data, is_dense=True)


def _message_dtype(msg: Any) -> np.dtype:
    """numpy dtype (wire byte order, itemsize = point_step) of a PointCloud2's fields."""
    order = ">" if msg.is_bigendian else "<"
    point_step = int(msg.point_step)
    names, formats, offsets = [], [], []
    for f in msg.fields:
        base = POINTFIELD_DTYPES.get(int(f.datatype))
        count, offset = int(f.count), int(f.offset)
        if base is None or count < 1:
            raise PointCloudBridgeError(
                f"PointCloud2 field {f.name!r} has datatype {f.datatype}, count {count}; expected a "
                f"sensor_msgs/PointField datatype 1..8 and count >= 1")
        if offset < 0 or offset + base.itemsize * count > point_step:
            raise PointCloudBridgeError(
                f"PointCloud2 field {f.name!r} at offset {offset} ({count} x {base.name}) does not fit in "
                f"point_step {point_step}; the publisher's fields and point_step disagree")
        names.append(f.name)
        formats.append((base.newbyteorder(order), (count,)) if count > 1 else base.newbyteorder(order))
        offsets.append(offset)
    if not names:
        raise PointCloudBridgeError("PointCloud2 has no fields; nothing to decode")
    try:
        return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step})
    except ValueError as e:
        raise PointCloudBridgeError(f"PointCloud2 fields {names} do not form a table: {e}") from e


def pointcloud2_to_structured(msg: Any) -> np.ndarray:
    """1-D structured array (height * width rows, native byte order) of a PointCloud2.

    A view of `msg.data` (read-only for rosbags messages) when rows are unpadded or height is 1
    and the byte order is native; a copy otherwise.
    """
    dtype = _message_dtype(msg)
    height, width, row_step = int(msg.height), int(msg.width), int(msg.row_step)
    data = np.frombuffer(msg.data, dtype=np.uint8)
    if row_step < width * dtype.itemsize:
        raise PointCloudBridgeError(
            f"PointCloud2 {height}x{width}: row_step {row_step} < width * point_step = "
            f"{width * dtype.itemsize}; fix the publisher's row_step")
    needed = (height - 1) * row_step + width * dtype.itemsize if height and width else 0
    if data.size < needed:
        raise PointCloudBridgeError(
            f"PointCloud2 {height}x{width} (point_step {dtype.itemsize}, row_step {row_step}) needs "
            f"{needed} bytes but data has {data.size}; the message is truncated")
    if height * width == 0:
        table = np.zeros(0, dtype=dtype)
    elif height == 1 or row_step == width * dtype.itemsize:
        table = np.frombuffer(data, dtype=dtype, count=height * width)
    else:
        table = np.ndarray((height, width), dtype=dtype, buffer=data, strides=(row_step, dtype.itemsize))
        table = table.reshape(-1)
    wire_is_native = bool(msg.is_bigendian) == (sys.byteorder == "big")
    return table if wire_is_native else table.astype(dtype.newbyteorder("="))


def pointcloud2_to_table(msg: Any, dtype: np.dtype, *, max_rows: int, what: str = "PointCloud2") -> np.ndarray:
    """The rows of a PointCloud2 that carries exactly the 1-D table `dtype` (as `structured_to_pointcloud2` writes it).

    The fields must be `dtype`'s (same names, datatypes, counts and offsets, nothing missing or
    extra), height 1, ``point_step`` the dtype's size, ``row_step`` and the data length
    ``width * point_step``, and ``width <= max_rows``; sizes are checked before any row is read, so
    a message claiming 10^9 rows costs nothing. Returns a native-order copy of dtype `dtype`; any
    mismatch is a PointCloudBridgeError (``reason`` "fields", "dtype", "layout" or "too_large")
    naming `what` and the field.
    """
    _, expected = _little_endian_layout(np.dtype(dtype))
    fields = list(msg.fields)
    if len(fields) > MAX_TABLE_FIELDS:
        raise PointCloudBridgeError(f"{what}: {len(fields)} fields; a table has {len(expected)}", reason="too_large")
    got = {}
    for f in fields:
        name = str(f.name)
        if name in got:
            raise PointCloudBridgeError(f"{what}: field {name!r} appears twice", reason="fields")
        got[name] = (int(f.offset), int(f.datatype), int(f.count))
    names = [e[0] for e in expected]
    missing = [n for n in names if n not in got]
    extra = sorted(n for n in got if n not in names)
    if missing or extra:
        raise PointCloudBridgeError(
            f"{what}: fields {sorted(got)} but the table has exactly {names} (missing {missing}, unexpected "
            f"{extra}); the publisher is not this graph's node of that topic", reason="fields")
    for name, offset, code, count in expected:
        g_offset, g_code, g_count = got[name]
        if (g_code, g_count) != (code, count):
            raise PointCloudBridgeError(
                f"{what}: field {name!r} has datatype {g_code} x {g_count}, expected {code} x {count} "
                f"({POINTFIELD_DTYPES[code].name})", reason="dtype")
        if g_offset != offset:
            raise PointCloudBridgeError(f"{what}: field {name!r} at offset {g_offset}, expected {offset}",
                                        reason="layout")
    itemsize = np.dtype(dtype).itemsize
    height, width = int(msg.height), int(msg.width)
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    if height != 1 or point_step != itemsize:
        raise PointCloudBridgeError(
            f"{what}: height {height}, point_step {point_step}; a table has height 1 and point_step {itemsize}",
            reason="layout")
    if not 0 <= width <= max_rows:
        raise PointCloudBridgeError(f"{what}: {width} rows, more than the {max_rows} this table can have",
                                    reason="too_large")
    data = np.frombuffer(msg.data, dtype=np.uint8)
    if row_step != width * itemsize or data.size != row_step:
        raise PointCloudBridgeError(
            f"{what}: {width} rows of {itemsize} bytes need row_step and data of {width * itemsize} bytes, "
            f"got row_step {row_step} and {data.size} bytes of data", reason="layout")
    order = ">" if msg.is_bigendian else "<"
    wire = np.dtype({"names": names, "offsets": [e[1] for e in expected], "itemsize": itemsize,
                     "formats": [np.dtype(dtype).fields[n][0].newbyteorder(order) for n in names]})
    return np.frombuffer(data, dtype=wire, count=width).astype(np.dtype(dtype))
