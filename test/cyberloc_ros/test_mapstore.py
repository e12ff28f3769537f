"""The versioned map store: exact round trips, and every kind of damage is detected by name."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cyberloc_ros.camera import PinholeCamera, StereoRig
from cyberloc_ros.geometry import GeodeticAnchor, make_transform
from cyberloc_ros.mapstore import MANIFEST, SCHEMA_VERSION, MapError, MapStore, MapWriter

CAM = PinholeCamera(width=800, height=400, fx=501.4757919305817, fy=501.4757919305817, cx=421.7953735163109,
                    cy=167.65799492501083)
RIG = StereoRig(cam0=CAM, cam1=CAM, cam1_from_cam0=make_transform(np.eye(3), [-0.3004961618953472, 0, 0]))
ANCHOR = GeodeticAnchor(lat_deg=48.1962, lon_deg=11.6204, height_m=541.27)


def _write(root: Path, rng: np.random.Generator) -> dict[str, np.ndarray]:
    arrays = {
        "frames/frame_ns": np.arange(10, dtype=np.int64) * 100_000_000 + 1602074877390449152,
        "frames/world_from_cam0": np.tile(np.eye(4), (10, 1, 1)),
        "sfm/points": rng.normal(size=(500, 3)),
        "sfm/kp_desc": rng.random((1000, 128)).astype(np.float16),
        "sfm/kp_point_id": rng.integers(-1, 500, 1000).astype(np.int32),
    }
    w = MapWriter(root)
    for name, arr in arrays.items():
        w.add(name, arr)
    w.finish(session="recording_x", anchor=ANCHOR, rig=RIG, kinds=["sfm"], counts={"frames": 10, "sfm_points": 500})
    return arrays


def test_save_load_round_trip_is_exact(tmp_path: Path, rng: np.random.Generator) -> None:
    arrays = _write(tmp_path / "m", rng)
    store = MapStore.open(tmp_path / "m")
    assert store.names() == sorted(arrays)
    for name, arr in arrays.items():
        got = store.array(name)
        assert got.dtype == arr.dtype
        np.testing.assert_array_equal(got, arr)
        assert isinstance(got, np.memmap)  # lazily memory-mapped
    assert store.anchor == ANCHOR and store.rig == RIG
    assert store.kinds == ["sfm"] and store.counts["sfm_points"] == 500
    assert "recording_x" in store.summary()


def test_missing_manifest_means_an_unfinished_map(tmp_path: Path, rng: np.random.Generator) -> None:
    _write(tmp_path / "m", rng)
    (tmp_path / "m" / MANIFEST).unlink()
    with pytest.raises(MapError, match="no manifest.json"):
        MapStore.open(tmp_path / "m")


def test_a_missing_array_file_is_named(tmp_path: Path, rng: np.random.Generator) -> None:
    _write(tmp_path / "m", rng)
    (tmp_path / "m" / "arrays" / "sfm" / "points.npy").unlink()
    with pytest.raises(MapError, match=r"points\.npy: array 'sfm/points' .* missing"):
        MapStore.open(tmp_path / "m")


@pytest.mark.parametrize("name", ["frames/frame_ns", "frames/world_from_cam0", "sfm/points", "sfm/kp_desc",
                                  "sfm/kp_point_id"])
def test_truncating_any_array_is_detected(tmp_path: Path, rng: np.random.Generator, name: str) -> None:
    _write(tmp_path / "m", rng)
    p = tmp_path / "m" / "arrays" / f"{name}.npy"
    p.write_bytes(p.read_bytes()[:-8])
    with pytest.raises(MapError, match="truncated or replaced"):
        MapStore.open(tmp_path / "m")


@pytest.mark.parametrize("name", ["frames/frame_ns", "frames/world_from_cam0", "sfm/points", "sfm/kp_desc",
                                  "sfm/kp_point_id"])
def test_flipping_one_byte_of_any_array_is_detected(tmp_path: Path, rng: np.random.Generator, name: str) -> None:
    _write(tmp_path / "m", rng)
    p = tmp_path / "m" / "arrays" / f"{name}.npy"
    data = bytearray(p.read_bytes())
    data[-3] ^= 0x55
    p.write_bytes(bytes(data))
    with pytest.raises(MapError, match="checksum mismatch"):
        MapStore.open(tmp_path / "m")


def test_a_swapped_array_of_the_same_size_is_detected_by_its_header(tmp_path: Path, rng: np.random.Generator) -> None:
    _write(tmp_path / "m", rng)
    p = tmp_path / "m" / "arrays" / "frames" / "frame_ns.npy"
    np.save(p, np.zeros(10, np.float64))  # same byte size, other dtype
    with pytest.raises(MapError, match="manifest says <i8"):
        MapStore.open(tmp_path / "m", verify_checksums=False)


def test_another_schema_version_and_a_corrupt_manifest_are_refused(tmp_path: Path, rng: np.random.Generator) -> None:
    _write(tmp_path / "m", rng)
    mpath = tmp_path / "m" / MANIFEST
    manifest = json.loads(mpath.read_text())
    manifest["schema_version"] = SCHEMA_VERSION + 1
    mpath.write_text(json.dumps(manifest))
    with pytest.raises(MapError, match=f"schema version {SCHEMA_VERSION + 1}"):
        MapStore.open(tmp_path / "m")
    mpath.write_text("{ not json")
    with pytest.raises(MapError, match="not valid JSON"):
        MapStore.open(tmp_path / "m")


def test_maps_are_never_unpickled(tmp_path: Path) -> None:
    w = MapWriter(tmp_path / "m")
    with pytest.raises(MapError, match="dtype object"):
        w.add("bad/objects", np.array([{"a": 1}], dtype=object))


def test_unsafe_array_names_are_rejected(tmp_path: Path) -> None:
    w = MapWriter(tmp_path / "m")
    with pytest.raises(MapError, match="not a safe relative name"):
        w.add("../escape", np.zeros(3))


def test_maps_with_different_anchors_are_aligned_through_ecef(tmp_path: Path, rng: np.random.Generator) -> None:
    _write(tmp_path / "m", rng)
    store = MapStore.open(tmp_path / "m")
    other = GeodeticAnchor(lat_deg=ANCHOR.lat_deg + 0.001, lon_deg=ANCHOR.lon_deg, height_m=ANCHOR.height_m)
    t = store.map_from_this(other)
    # 0.001 deg of latitude is ~111 m: this map's origin lies ~111 m south of the other's.
    assert t[1, 3] == pytest.approx(-111.2, abs=0.5)
    np.testing.assert_allclose(store.map_from_this(ANCHOR), np.eye(4), atol=1e-9)
