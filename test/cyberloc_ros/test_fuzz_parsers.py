"""Property tests: every parser of files users hand us fails only with its own clear error, never a crash."""
from __future__ import annotations

import json
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cyberloc_ros.datasets.fourseasons import (
    FourSeasonsError,
    read_gnss_poses,
    read_imu,
    read_nmea,
    read_times,
    read_transformations,
)
from cyberloc_ros.evaluation import EvaluationError, read_mlad, read_pairs, read_tum
from cyberloc_ros.mapstore import MANIFEST, MapError, MapStore

FAST = settings(max_examples=150, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])

# Lines that look like the real files, with junk mixed in.
_TOKEN = st.one_of(st.integers(-10, 2**63).map(str), st.floats(allow_nan=True, allow_infinity=True).map(repr),
                   st.sampled_from(["", "#", "nan", "inf", "-", ",", "1e400", "0x1F", "# transform_S_AS:",
                                    "# GNSS scale", "$GPGGA", "*5A", "\t"]),
                   st.text(alphabet="0123456789.,-+e #$*ABCDEFGN", max_size=12))
_LINE = st.lists(_TOKEN, max_size=12).map(" ".join)
_LINE_CSV = st.lists(_TOKEN, max_size=12).map(",".join)
# Real lines of each file (from the 4Seasons sample) with one token replaced by junk.
_REAL = [
    "1602074877390449152 1602074877.3904490471 0.2457180023",
    "# timestamp_ns, tran_x, tran_y, tran_z, quat_x, quat_y, quat_z, quat_w, scale, fusion_quality, v3",
    "1602074877390449152,-0.060722,0.057625,-0.150040,-0.015376,0.724499,-0.689104,-0.000977,0.962356,2",
    "# transform_S_AS: translation vector, rotation quaternion",
    "0.000000,0.000000,0.000000,-0.010329,-0.015077,0.006809,0.999810",
    "# GNSS scale", "0.962356",
    "1602074877.39045   0.176774297862506 -0.0533624938714062  0.0079154453787863 0.00946312093190947 "
    "0.716685283189359 -0.697283814432023 0.00824234997705618",
    "$GPGGA,124637.60,4811.7614623,N,01137.1671785,E,5,05,2.6,494.6573,M,47.5367,M,0.6,3119*42",
    "1602074877390449152 1602074877390449153",
    "1602074877.390449152 1.0 2.0 3.0 0.0 0.0 0.0 1.0",
]


@st.composite
def _mutated(draw: st.DrawFn) -> str:
    line = draw(st.sampled_from(_REAL))
    sep = "," if line.count(",") > 2 else " "
    parts = line.split(sep)
    i = draw(st.integers(0, len(parts) - 1))
    parts[i] = draw(_TOKEN)
    return sep.join(parts)


_TEXT = st.lists(st.one_of(_LINE, _LINE_CSV, _mutated(), st.sampled_from(_REAL)), max_size=20).map("\n".join)


@contextmanager
def _written(text: str, name: str = "f.txt", encoding: str = "utf-8") -> Iterator[Path]:
    """`text` in a file of a fresh directory, removed afterwards (hypothesis runs hundreds of examples)."""
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / name
        p.write_text(text, encoding=encoding)
        yield p


@FAST
@given(_TEXT)
def test_4seasons_text_parsers_raise_only_fourseasons_errors(text: str) -> None:
    with _written(text) as p:
        for parse in (read_times, read_gnss_poses, read_transformations, read_imu):
            try:
                parse(p)
            except FourSeasonsError:
                pass


@FAST
@given(_TEXT)
def test_nmea_parser_skips_what_it_cannot_read(text: str) -> None:
    with _written(text) as p:
        fixes, skipped = read_nmea(p, 1602074877.39)
    assert skipped >= 0 and all(-90 <= f.lat_deg <= 90 for f in fixes)


@FAST
@given(_TEXT)
def test_pairs_tum_and_mlad_readers_raise_only_evaluation_errors(text: str) -> None:
    with _written(text) as p:
        for parse in (read_pairs, read_tum, read_mlad):
            try:
                parse(p)
            except EvaluationError:
                pass


_JSON = st.recursive(st.one_of(st.none(), st.booleans(), st.integers(), st.floats(allow_nan=False),
                               st.text(max_size=8)),
                     lambda c: st.one_of(st.lists(c, max_size=4), st.dictionaries(st.text(max_size=8), c, max_size=4)),
                     max_leaves=20)


@FAST
@given(st.one_of(_JSON.map(json.dumps), st.binary(max_size=64).map(lambda b: b.decode("latin-1")),
                 st.fixed_dictionaries({"format": st.just("cyberloc-map"), "schema_version": st.just(1),
                                        "geodetic_anchor": _JSON, "rig": _JSON, "arrays": _JSON}).map(json.dumps)))
def test_map_manifests_fail_only_with_map_errors(text: str) -> None:
    with _written(text, MANIFEST, "latin-1") as p:
        try:
            MapStore.open(p.parent)
        except MapError:
            pass
