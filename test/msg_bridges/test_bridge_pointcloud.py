"""PointCloud2 bridge: structured tables, layouts, byte order, zero-copy views, errors."""
from __future__ import annotations

import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from msg_bridges import PointCloudBridgeError, msg_stamp_ns, pointcloud2_to_structured, structured_to_pointcloud2
from msg_bridges.time import make_header
from msg_bridges.types import byte_buffer

SUPPORTED = ["i1", "u1", "i2", "u2", "i4", "u4", "f4", "f8"]
CORRESPONDENCES = np.dtype([("u", "f4"), ("v", "f4"), ("xyz", "f8", (3,)), ("point_id", "u4"),
                            ("score", "f4"), ("map_index", "u1")])
OTHER_ORDER = ">" if sys.byteorder == "little" else "<"


def _table(rng: np.random.Generator, n: int, dtype: np.dtype = CORRESPONDENCES) -> np.ndarray:
    """A table of random bytes in every field (padding left zero)."""
    table = np.zeros(n, dtype=dtype)
    for name in dtype.names:
        view = table[name]
        view[...] = np.frombuffer(rng.bytes(view.nbytes), dtype=view.dtype.base).reshape(view.shape)
    return table


def _assert_tables_equal(out: np.ndarray, table: np.ndarray) -> None:
    """Same field names, shapes and bit-identical values (NaN payloads included)."""
    assert out.dtype.names == table.dtype.names and out.shape == table.shape
    for name in table.dtype.names:
        a, b = out[name], table[name].astype(table.dtype[name].base.newbyteorder("="))
        assert a.dtype == b.dtype and a.shape == b.shape
        assert a.tobytes() == b.tobytes(), name


def _bytes_field(types, data: bytes):
    seq, buf = byte_buffer(types, len(data))
    buf[:] = np.frombuffer(data, np.uint8)
    return seq


def _raw_cloud(types, *, fields, height, width, point_step, row_step, data, is_bigendian=False):
    return types.PointCloud2(
        header=make_header(0, "map", types), height=height, width=width,
        fields=[types.PointField(name=n, offset=o, datatype=d, count=c) for n, o, d, c in fields],
        is_bigendian=is_bigendian, point_step=point_step, row_step=row_step,
        data=_bytes_field(types, data), is_dense=True)


def test_a_correspondence_table_round_trips_with_its_layout(types, rng) -> None:
    table = _table(rng, 17)
    msg = structured_to_pointcloud2(table, 1_585_312_345_123_456_789, "map", types)
    assert (msg.height, msg.width, msg.point_step, msg.row_step) == (1, 17, 41, 17 * 41)
    assert msg.is_bigendian is False and msg.is_dense is True
    assert msg.header.frame_id == "map" and msg_stamp_ns(msg.header) == 1_585_312_345_123_456_789
    assert [(f.name, f.offset, f.datatype, f.count) for f in msg.fields] == [
        ("u", 0, 7, 1), ("v", 4, 7, 1), ("xyz", 8, 8, 3), ("point_id", 32, 6, 1), ("score", 36, 7, 1),
        ("map_index", 40, 2, 1)]
    _assert_tables_equal(pointcloud2_to_structured(msg), table)


@pytest.mark.parametrize("code", SUPPORTED)
def test_every_supported_dtype_round_trips_and_maps_to_its_pointfield_datatype(types, rng, code) -> None:
    table = _table(rng, 5, np.dtype([("a", code), ("b", code, (2,))]))
    msg = structured_to_pointcloud2(table, 0, "map", types)
    assert [f.datatype for f in msg.fields] == [SUPPORTED.index(code) + 1] * 2
    assert [f.count for f in msg.fields] == [1, 2]
    _assert_tables_equal(pointcloud2_to_structured(msg), table)


def test_decoding_returns_a_view_of_the_message_data(types, rng) -> None:
    msg = structured_to_pointcloud2(_table(rng, 8), 0, "map", types)
    assert np.shares_memory(pointcloud2_to_structured(msg), np.frombuffer(msg.data, np.uint8))


def test_a_big_endian_table_is_published_little_endian_and_decodes_to_native_order(types, rng) -> None:
    table = _table(rng, 6).astype(CORRESPONDENCES.newbyteorder(OTHER_ORDER))
    msg = structured_to_pointcloud2(table, 0, "map", types)
    assert msg.is_bigendian is False
    out = pointcloud2_to_structured(msg)
    assert all(out.dtype[n].base.isnative or out.dtype[n].base.itemsize == 1 for n in out.dtype.names)
    _assert_tables_equal(out, table)


def test_padded_and_aligned_tables_round_trip_with_zeroed_padding(types, rng) -> None:
    dtype = np.dtype({"names": ["score", "id"], "formats": ["f4", "u2"], "offsets": [8, 2], "itemsize": 16})
    table = np.empty(4, dtype=dtype)  # uninitialised padding must not leak into the message
    table["score"], table["id"] = [0.5, 1.5, 2.5, 3.5], [1, 2, 3, 4]
    msg = structured_to_pointcloud2(table, 0, "map", types)
    assert msg.point_step == 16 and [(f.name, f.offset) for f in msg.fields] == [("score", 8), ("id", 2)]
    raw = np.frombuffer(msg.data, np.uint8).reshape(4, 16)
    assert not raw[:, [0, 1, 4, 5, 6, 7, 12, 13, 14, 15]].any()
    _assert_tables_equal(pointcloud2_to_structured(msg), table)


def test_an_empty_table_round_trips_with_its_fields(types) -> None:
    table = np.zeros(0, dtype=CORRESPONDENCES)
    msg = structured_to_pointcloud2(table, 0, "map", types)
    assert (msg.width, msg.row_step, len(msg.data), msg.point_step) == (0, 0, 0, 41)
    out = pointcloud2_to_structured(msg)
    assert out.shape == (0,) and out.dtype == CORRESPONDENCES


def test_an_organised_cloud_with_row_padding_decodes_row_major(types) -> None:
    points = np.arange(6, dtype="<f4").reshape(2, 3)
    rows = [points[r].tobytes() + b"\xaa" * 4 for r in range(2)]
    msg = _raw_cloud(types, fields=[("x", 0, 7, 1)], height=2, width=3, point_step=4, row_step=16,
                     data=b"".join(rows))
    out = pointcloud2_to_structured(msg)
    assert out.shape == (6,) and out["x"].tolist() == [0, 1, 2, 3, 4, 5]


def test_an_unpadded_organised_cloud_decodes_as_a_view(types) -> None:
    data = np.arange(6, dtype="<u2").tobytes()
    msg = _raw_cloud(types, fields=[("i", 0, 4, 1)], height=3, width=2, point_step=2, row_step=4, data=data)
    out = pointcloud2_to_structured(msg)
    assert out["i"].tolist() == [0, 1, 2, 3, 4, 5]
    assert np.shares_memory(out, np.frombuffer(msg.data, np.uint8))


def test_a_big_endian_cloud_with_a_subarray_field_decodes_to_native_values(types) -> None:
    point = np.array([1.25, -2.0], dtype=">f8").tobytes() + np.array([7], dtype=">i4").tobytes() + b"\x00" * 4
    msg = _raw_cloud(types, fields=[("xy", 0, 8, 2), ("label", 16, 5, 1)], height=1, width=2, point_step=24,
                     row_step=48, data=point * 2, is_bigendian=True)
    out = pointcloud2_to_structured(msg)
    assert out.dtype["xy"].shape == (2,) and out.dtype["xy"].base.isnative and out.dtype["label"].isnative
    assert out["xy"].tolist() == [[1.25, -2.0]] * 2 and out["label"].tolist() == [7, 7]


@pytest.mark.parametrize(("dtype", "match"), [
    (np.dtype([("id", "i8")]), r"field 'id' has dtype int64.*int64 -> int32"),
    (np.dtype([("ok", "u1"), ("valid", "?")]), r"field 'valid' has dtype bool.*bool -> uint8"),
    (np.dtype([("x", "f2")]), r"field 'x' has dtype float16"),
    (np.dtype([("z", "c8")]), r"field 'z' has dtype complex64"),
    (np.dtype([("m", "f4", (2, 2))]), r"field 'm' has dtype \('<f4', \(2, 2\)\).*1-D subarrays"),
    (np.dtype([("e", "f4", (0,))]), r"field 'e' has an empty subarray"),
    (np.dtype("f4"), r"has no named fields"),
])
def test_tables_with_unsupported_fields_are_rejected(types, dtype, match) -> None:
    with pytest.raises(PointCloudBridgeError, match=match):
        structured_to_pointcloud2(np.zeros(2, dtype=dtype), 0, "map", types)


def test_a_two_dimensional_table_is_rejected(types) -> None:
    with pytest.raises(PointCloudBridgeError, match=r"a.shape=\(2, 3\) but expected \(N,\)"):
        structured_to_pointcloud2(np.zeros((2, 3), dtype=CORRESPONDENCES), 0, "map", types)


@pytest.mark.parametrize(("fields", "point_step", "row_step", "size", "match"), [
    ([("x", 0, 9, 1)], 4, 8, 8, r"field 'x' has datatype 9, count 1"),
    ([("x", 0, 7, 0)], 4, 8, 8, r"field 'x' has datatype 7, count 0"),
    ([("x", 2, 7, 1)], 4, 8, 8, r"field 'x' at offset 2 \(1 x float32\) does not fit in point_step 4"),
    ([("x", 0, 7, 2)], 4, 8, 8, r"field 'x' at offset 0 \(2 x float32\)"),
    ([("x", 0, 7, 1), ("x", 0, 7, 1)], 4, 8, 8, r"fields \['x', 'x'\] do not form a table"),
    ([], 4, 8, 8, r"has no fields"),
    ([("x", 0, 7, 1)], 4, 8, 7, r"needs 8 bytes but data has 7; the message is truncated"),
    ([("x", 0, 7, 1)], 4, 7, 8, r"row_step 7 < width \* point_step = 8"),
])
def test_malformed_clouds_are_rejected(types, fields, point_step, row_step, size, match) -> None:
    msg = _raw_cloud(types, fields=fields, height=1, width=2, point_step=point_step, row_step=row_step,
                     data=bytes(size))
    with pytest.raises(PointCloudBridgeError, match=match):
        pointcloud2_to_structured(msg)


@settings(max_examples=60, deadline=None, derandomize=True, database=None)
@given(codes=st.lists(st.sampled_from(SUPPORTED), min_size=1, max_size=5),
       counts=st.lists(st.integers(1, 3), min_size=5, max_size=5),
       byte_order=st.sampled_from("<>"), n=st.integers(0, 20), seed=st.integers(0, 2**32 - 1))
def test_any_supported_table_round_trips_bit_exactly(types, codes, counts, byte_order, n, seed) -> None:
    dtype = np.dtype([(f"f{i}", np.dtype(c).newbyteorder(byte_order), (k,)) if k > 1
                      else (f"f{i}", np.dtype(c).newbyteorder(byte_order)) for i, (c, k) in
                      enumerate(zip(codes, counts))])
    table = _table(np.random.default_rng(seed), n, dtype)
    _assert_tables_equal(pointcloud2_to_structured(structured_to_pointcloud2(table, 0, "map", types)), table)
