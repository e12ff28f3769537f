"""Property tests of the table decoders (hypothesis): whatever arrives on a table topic, the receiving node
gets a valid record or a TableError, never another exception and never a non-finite value.

Messages are built three ways: the topic's own tables with values drawn from everything a column can
hold (NaN, infinities, huge and out-of-range numbers); the exact layout with arbitrary data bytes; and
arbitrary field layouts, sizes and stamps (missing, extra or retyped fields, row_step / data length
mismatches, claimed sizes of 10^7 rows and more).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cyberloc_ros import tables as T
from cyberloc_ros.records import Candidate, TwoViewMatches
from cyberloc_ros.tables import TableError, TableLimits
from msg_bridges import structured_to_pointcloud2, table_from_pointcloud2
from msg_bridges.types import rosbags_types

SETTINGS = settings(max_examples=80, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
S = 1_000_000_000
MAP_IDS = ["day", "snow", "night"]
FRAMES = (7, 5, 9)
DESC = 8
LIMITS = TableLimits(num_maps=3, frames_per_map=FRAMES, descriptor_size=DESC, max_keypoints=4096)
TOPICS = sorted(T.TABLE_TOPICS)
TYPES = rosbags_types()


@dataclass
class _Store:
    frames: int

    def array(self, name: str) -> np.ndarray:
        assert name == "frames/frame_ns"
        return np.arange(1, self.frames + 1, dtype=np.int64) * S


@dataclass
class _Map:
    """What retrieval_from_table reads of a LoadedMap."""

    map_id: str
    num_frames: int

    @property
    def store(self) -> _Store:
        return _Store(self.num_frames)


MAPS = [_Map(m, n) for m, n in zip(MAP_IDS, FRAMES)]


def _rigid(t: np.ndarray) -> None:
    assert t.shape == (4, 4) and np.all(np.isfinite(t))
    np.testing.assert_allclose(t[:3, :3] @ t[:3, :3].T, np.eye(3), atol=1e-9)
    assert abs(np.linalg.det(t[:3, :3]) - 1.0) < 1e-9


def _finite(*arrays: np.ndarray) -> None:
    for a in arrays:
        assert np.all(np.isfinite(np.asarray(a, np.float64)))


def _all_ok_candidates() -> np.ndarray:
    rows = np.zeros(3, T.CANDIDATE_DTYPE)
    rows["map"], rows["ok"], rows["num_inliers"], rows["qw"] = [0, 1, 2], 1, 10, 1.0
    return rows


def _decode_record(topic: str, table: np.ndarray, stamp: int) -> None:
    """Turn a table that passed table_from_pointcloud2 into the node's record; check it (TableError allowed)."""
    schema = T.TABLE_TOPICS[topic]
    if schema == "features":
        f = T.features_from_table(table, topic, LIMITS)
        _finite(f.keypoints, f.descriptors, f.scores)
        assert f.descriptors.shape[1] == DESC
    elif schema == "retrieval":
        for r, m in zip(T.retrieval_from_table(table, MAPS, topic), MAPS):
            assert np.all((r.rows >= 0) & (r.rows < m.num_frames)) and len(np.unique(r.rows)) == len(r.rows)
            _finite(r.similarity)
    elif schema == "correspondences":
        c = T.correspondences_from_table(table, MAP_IDS, topic)
        _finite(c.uv, c.points_in_world, c.score)
        assert np.all((c.map_index >= 0) & (c.map_index < 3)) and np.all((c.camera >= 0) & (c.camera < 2))
    elif schema == "tracks":
        m = T.tracks_from_table(table, stamp, topic=topic)
        assert m is None or (isinstance(m, TwoViewMatches) and 0 < m.stamp_a_ns < stamp)
    elif schema == "candidates":
        for c in T.candidates_from_tables(table, np.zeros(0, T.INLIER_DTYPE), MAP_IDS, topic):
            assert isinstance(c, Candidate)
            if c.ok:
                _rigid(c.world_from_cam0)
            else:
                assert c.failure
    elif schema == "inliers":
        for c in T.candidates_from_tables(_all_ok_candidates(), table, MAP_IDS, inliers_topic=topic):
            _finite(c.uv_inliers, c.points_in_world)
    elif schema == "keyframes":
        for pose in T.prior_from_table(table, MAP_IDS, topic).values():
            _rigid(pose)
    elif schema == "selected":
        c = T.selected_from_tables(table, np.zeros(0, T.INLIER_DTYPE), topic, limits=LIMITS)
        if c is not None:
            _rigid(c.world_from_cam0)
            _finite(c.uv_inliers)


def _receive(msg: Any, topic: str) -> None:
    """The property: a valid record (checked) or a TableError; anything else fails the test."""
    try:
        got = table_from_pointcloud2(msg, topic, LIMITS)
    except TableError as err:
        assert err.topic == topic and err.reason and str(err).startswith(topic)
        return
    assert got.table.dtype in T.table_dtypes(topic, LIMITS) and got.table.ndim == 1
    assert len(got.table) <= T.table_row_cap(topic, LIMITS) and got.stamp_ns > 0
    try:
        _decode_record(topic, got.table, got.stamp_ns)
    except TableError as err:  # cross-table checks (e.g. inliers of a map that failed)
        assert err.topic


def _dtype(topic: str, desc_type: str) -> np.dtype:
    return T.features_dtype(DESC, desc_type) if T.TABLE_TOPICS[topic] == "features" else T.table_dtypes(topic,
                                                                                                         LIMITS)[0]


_SPECIAL = [0.0, -0.0, 1.0, -1.0, 0.5, 1e-300, 1e8, 1.5e8, -1e9, 1e300, math.nan, math.inf, -math.inf]


def _column(dtype: np.dtype) -> st.SearchStrategy:
    """Values of one column: around the valid range, its edges and beyond, and anything the dtype holds."""
    base = dtype.base
    if base.kind == "f":
        scalar = st.one_of(st.sampled_from(_SPECIAL), st.floats(-10.0, 10.0),
                           st.floats(allow_nan=True, allow_infinity=True, width=64))
    else:
        info = np.iinfo(base)
        scalar = st.one_of(st.integers(-2, 12).filter(lambda v: info.min <= v <= info.max),
                           st.integers(int(info.min), int(info.max)))
    if dtype.shape:
        return st.lists(scalar, min_size=dtype.shape[0], max_size=dtype.shape[0])
    return scalar


@st.composite
def _tables(draw: st.DrawFn, topic: str) -> tuple[np.ndarray, int]:
    """A table of `topic`'s own dtype with drawn values (mostly plausible, sometimes anything)."""
    dtype = _dtype(topic, draw(st.sampled_from(["u1", "<f4"])))
    n = draw(st.integers(0, 6))
    table = np.zeros(n, dtype)
    if T.TABLE_TOPICS[topic] in ("candidates", "keyframes", "selected") or draw(st.booleans()):
        for name in ("qx", "qy", "qz", "qw"):  # start from unit quaternions where the table has poses
            if name in dtype.names:
                table[name] = 1.0 if name == "qw" else 0.0
        if "map" in dtype.names:
            table["map"] = np.arange(n) % 3
    for name in dtype.names:
        if draw(st.integers(0, 3)) == 0:  # this column is drawn freely
            with np.errstate(all="ignore"):
                for i in range(n):
                    v = draw(_column(dtype[name]))
                    table[name][i] = np.asarray(v).astype(dtype[name].base)
    stamp = draw(st.one_of(st.just(5 * S), st.integers(0, 2**31 * S - 1)))
    if "prev_sec" in dtype.names and n and draw(st.booleans()):
        table["prev_sec"], table["prev_nanosec"] = divmod(max(stamp - S, 1), S)
    return table, stamp


@pytest.mark.parametrize("topic", TOPICS)
@SETTINGS
@given(data=st.data())
def test_a_table_of_the_topics_own_dtype_with_any_values_is_a_valid_record_or_a_table_error(
        topic: str, data: st.DataObject) -> None:
    table, stamp = data.draw(_tables(topic))
    _receive(structured_to_pointcloud2(table, stamp, "cam0", TYPES), topic)


@pytest.mark.parametrize("topic", TOPICS)
@SETTINGS
@given(data=st.data())
def test_the_exact_layout_with_any_data_bytes_is_a_valid_record_or_a_table_error(topic: str,
                                                                                 data: st.DataObject) -> None:
    dtype = _dtype(topic, data.draw(st.sampled_from(["u1", "<f4"])))
    n = data.draw(st.integers(0, 5))
    msg = structured_to_pointcloud2(np.zeros(n, dtype), 7 * S, "cam0", TYPES)
    msg.data = np.frombuffer(data.draw(st.binary(min_size=len(msg.data), max_size=len(msg.data))) or b"",
                             np.uint8).copy()
    msg.is_bigendian = data.draw(st.booleans())
    _receive(msg, topic)


@st.composite
def _any_layout(draw: st.DrawFn, topic: str) -> Any:
    """A PointCloud2 whose fields, sizes, stamp and data are drawn around (and far from) `topic`'s schema."""
    dtype = _dtype(topic, draw(st.sampled_from(["u1", "<f4"])))
    n = draw(st.integers(0, 4))
    msg = structured_to_pointcloud2(np.zeros(n, dtype), 9 * S, "cam0", TYPES)
    fields = list(msg.fields)
    for _ in range(draw(st.integers(0, 3))):
        kind = draw(st.sampled_from(["drop", "extra", "retype", "recount", "move", "rename", "duplicate"]))
        if not fields and kind != "extra":
            continue
        i = draw(st.integers(0, max(len(fields) - 1, 0)))
        if kind == "drop":
            fields.pop(i)
        elif kind == "extra":
            fields.append(TYPES.PointField(name=draw(st.text(max_size=6)), offset=draw(st.integers(0, 64)),
                                           datatype=draw(st.integers(0, 9)), count=draw(st.integers(0, 3))))
        else:
            f = fields[i]
            name, offset, datatype, count = f.name, f.offset, f.datatype, f.count
            if kind == "retype":
                datatype = draw(st.sampled_from([d for d in range(0, 10) if d != datatype]))
            elif kind == "recount":
                count = draw(st.integers(0, 300))
            elif kind == "move":
                offset = draw(st.integers(0, 2**31 - 1))
            elif kind == "rename":
                name = draw(st.text(max_size=6))
            new = TYPES.PointField(name=name, offset=offset, datatype=datatype, count=count)
            if kind == "duplicate":
                fields.append(new)
            else:
                fields[i] = new
    msg.fields = fields
    big = st.sampled_from([10**7, 2**31 - 1, 2**32 - 1])
    msg.height = draw(st.one_of(st.just(1), st.integers(0, 3), big))
    msg.width = draw(st.one_of(st.just(n), st.integers(0, 8), big))
    msg.point_step = draw(st.one_of(st.just(dtype.itemsize), st.integers(0, 200), big))
    msg.row_step = draw(st.one_of(st.just(dtype.itemsize * n), st.integers(0, 1000), big))
    msg.is_bigendian = draw(st.booleans())
    size = draw(st.one_of(st.just(len(msg.data)), st.integers(0, 600)))
    msg.data = np.frombuffer(draw(st.binary(min_size=size, max_size=size)) or b"", np.uint8).copy()
    msg.header.stamp.sec = draw(st.one_of(st.just(9), st.integers(-2**31, 2**31 - 1)))
    msg.header.stamp.nanosec = draw(st.one_of(st.just(0), st.integers(0, 2**32 - 1)))
    return msg


@pytest.mark.parametrize("topic", TOPICS)
@SETTINGS
@given(data=st.data())
def test_any_field_layout_size_or_stamp_is_a_valid_record_or_a_table_error(topic: str, data: st.DataObject) -> None:
    _receive(data.draw(_any_layout(topic)), topic)


def test_a_table_claiming_ten_million_rows_is_refused_as_too_large_before_its_data_is_read() -> None:
    msg = structured_to_pointcloud2(np.zeros(2, T.CORRESPONDENCE_DTYPE), 5 * S, "cam0", TYPES)
    msg.width, msg.row_step = 10**7, 10**7 * msg.point_step  # the data stays 2 rows long
    with pytest.raises(TableError, match="10000000 rows") as err:
        table_from_pointcloud2(msg, T.CORRESPONDENCES, LIMITS)
    assert err.value.reason == "too_large"


@pytest.mark.parametrize(("change", "reason", "column"), [
    (lambda t: t.__setitem__("qw", np.nan), "nonfinite", "qw"),
    (lambda t: t.__setitem__("tx", np.inf), "nonfinite", "tx"),
    (lambda t: t.__setitem__("qw", 1.5), "pose", "qw"),
    (lambda t: t.__setitem__("map", 3), "range", "map"),
    (lambda t: t.__setitem__("failure", 9), "range", "failure"),
])
def test_a_candidates_table_with_a_bad_value_names_the_topic_the_column_and_the_reason(change: Any, reason: str,
                                                                                      column: str) -> None:
    table = _all_ok_candidates()
    change(table)
    with pytest.raises(TableError) as err:
        table_from_pointcloud2(structured_to_pointcloud2(table, 5 * S, "cam0", TYPES), T.CANDIDATES, LIMITS)
    assert (err.value.topic, err.value.reason, err.value.field) == (T.CANDIDATES, reason, column)
    assert str(err.value).startswith(f"{T.CANDIDATES}: ")


@pytest.mark.parametrize(("edit", "reason"), [
    (lambda m: setattr(m, "fields", m.fields[:-1]), "fields"),
    (lambda m: setattr(m, "fields", [*m.fields, TYPES.PointField(name="extra", offset=0, datatype=7, count=1)]),
     "fields"),
    (lambda m: setattr(m, "fields", [TYPES.PointField(name=f.name, offset=f.offset, datatype=8 if f.name == "u"
                                                      else f.datatype, count=f.count) for f in m.fields]), "dtype"),
    (lambda m: setattr(m, "row_step", m.row_step + 1), "layout"),
    (lambda m: setattr(m, "data", m.data[:-1]), "layout"),
    (lambda m: setattr(m.header.stamp, "sec", 0), "stamp"),
    (lambda m: setattr(m.header.stamp, "nanosec", 2 * S), "stamp"),
])
def test_a_malformed_correspondence_message_is_refused_with_its_reason(edit: Any, reason: str) -> None:
    msg = structured_to_pointcloud2(np.zeros(3, T.CORRESPONDENCE_DTYPE), 5 * S, "cam0", TYPES)
    edit(msg)
    with pytest.raises(TableError) as err:
        table_from_pointcloud2(msg, T.CORRESPONDENCES, LIMITS)
    assert err.value.reason == reason


def test_every_table_the_nodes_publish_round_trips_bit_exactly(rng: np.random.Generator) -> None:
    from cyberloc_ros.consensus import Decision
    from cyberloc_ros.geometry import transform_from_tq

    pose = transform_from_tq([1.0, -2.0, 0.5], [0.0, 0.0, math.sin(0.3), math.cos(0.3)])
    good = Candidate(map_id="snow", world_from_cam0=pose, num_inliers=4, uv_inliers=rng.uniform(0, 99, (4, 2)),
                     points_in_world=rng.normal(size=(4, 3)))
    bad = Candidate(map_id="day", world_from_cam0=None, failure="PnP failed")
    rows, inliers = T.candidates_to_tables([bad, good, Candidate(map_id="night", world_from_cam0=None,
                                                                 failure="no retrieval match")], MAP_IDS)
    selected, selected_inliers = T.decision_to_tables(
        Decision(stamp_ns=5 * S, map_id="snow", candidate=good, candidate_index=1, score=0.8), MAP_IDS)
    none, none_inliers = T.decision_to_tables(
        Decision(stamp_ns=5 * S, map_id=None, candidate=None, candidate_index=None, score=0.0), MAP_IDS)
    feats = np.zeros(3, T.features_dtype(DESC, "u1"))
    feats["u"], feats["v"], feats["desc"] = [1.0, 2.0, 3.0], [4.0, 5.0, 6.0], rng.integers(0, 256, (3, DESC))
    retrieval = np.zeros(2, T.RETRIEVAL_DTYPE)
    retrieval["map"], retrieval["db_row"], retrieval["score"] = [0, 2], [6, 8], [0.9, 0.4]
    tracks = np.zeros(2, T.TRACK_DTYPE)
    tracks["prev_sec"], tracks["u"] = 4, [1.0, 2.0]
    for topic, table in [(T.CANDIDATES, rows), (T.CANDIDATE_INLIERS, inliers), (T.KEYFRAME_CANDIDATES, rows),
                         (T.SELECTED, selected), (T.SELECTED_INLIERS, selected_inliers), (T.SELECTED, none),
                         (T.SELECTED_INLIERS, none_inliers), (T.FEATURES, feats), (T.RETRIEVAL, retrieval),
                         (T.TRACKS, tracks), (T.KEYFRAMES, T.prior_to_table({"night": pose}, MAP_IDS)),
                         (T.CORRESPONDENCES, np.zeros(2, T.CORRESPONDENCE_DTYPE))]:
        got = table_from_pointcloud2(structured_to_pointcloud2(table, 5 * S, "cam0", TYPES), topic, LIMITS)
        assert got.stamp_ns == 5 * S and got.table.dtype == table.dtype
        assert got.table.tobytes() == np.ascontiguousarray(table).tobytes(), topic
    back = T.candidates_from_tables(rows, inliers, MAP_IDS)
    assert [c.ok for c in back] == [False, True, False] and back[2].failure == "no retrieval match"
    np.testing.assert_allclose(back[1].world_from_cam0, pose, atol=1e-12)

