"""Mapping on the synthetic scene: every kind is built, stored, and accurate against exact geometry."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cyberloc_ros.bench.mapping_accuracy import point_errors, summarize_errors
from cyberloc_ros.mapping import MappingConfig, MappingError, build_map
from cyberloc_ros.mapstore import MapStore
from cyberloc_ros.session import load_session


@pytest.fixture(scope="module")
def built_map(synthetic_tiny: dict[str, Any], tiny_maps: dict[str, Path]) -> tuple[MapStore, Any]:
    return MapStore.open(tiny_maps[synthetic_tiny["references"][0]]), synthetic_tiny["scene"]


def test_all_four_kinds_and_the_retrieval_database_are_stored(built_map: tuple[MapStore, Any]) -> None:
    store, _ = built_map
    assert store.kinds == ["sfm", "slam", "dense", "disparity"]
    f = len(store.array("frames/frame_ns"))
    assert f >= 5
    assert store.array("retrieval/descriptors").shape[0] == f
    n = int(store.array("features/offsets")[-1])
    for kind in ("sfm", "slam", "disparity"):
        kp_point = store.array(f"{kind}/kp_point")
        assert kp_point.shape == (n,)
        assert kp_point.max() < len(store.array(f"{kind}/points"))
        assert store.counts[f"{kind}_points"] > 200
    assert store.array("dense/kp_point").shape[0] == int(store.array("dense/offsets")[-1])


def test_each_kind_is_accurate_against_the_renderer_geometry(built_map: tuple[MapStore, Any]) -> None:
    store, scene = built_map
    acc = summarize_errors(point_errors(store, scene, store.session, max_range_m=30.0))
    # Default preset (detections as they are); bounds measured on this tiny scene (short baselines,
    # forward motion: sfm 0.148, slam 0.389, dense 0.308, disparity 0.158 m); see `cyberloc bench mapping`.
    assert acc["sfm"]["median_m"] < 0.30
    assert acc["slam"]["median_m"] < 0.60
    assert acc["dense"]["median_m"] < 0.60
    assert acc["disparity"]["median_m"] < 0.40
    for kind in acc:
        assert acc[kind]["points"] > 100


@pytest.fixture(scope="module")
def precise_map(synthetic_tiny: dict[str, Any], tmp_path_factory: pytest.TempPathFactory) -> tuple[MapStore, Any]:
    from dataclasses import replace

    from cyberloc_ros.mapping import PRESETS

    out = tmp_path_factory.mktemp("precise_map") / "map"
    build_map(load_session(synthetic_tiny["bags"][synthetic_tiny["references"][0]]), out,
              replace(PRESETS["precise"], progress=False, workers=1))
    return MapStore.open(out), synthetic_tiny["scene"]


def test_the_precise_preset_is_centimetre_level_against_the_renderer_geometry(
        precise_map: tuple[MapStore, Any]) -> None:
    store, scene = precise_map
    acc = summarize_errors(point_errors(store, scene, store.session, max_range_m=30.0))
    # 1.5 to 1.7x the medians (and above the p90s) measured on this tiny scene with patch-aligned
    # observations, guided track extension and sub-pixel disparities (median / p90 measured with the
    # batched alignment: sfm 0.060 / 0.29 m, slam 0.070 / 0.49, dense 0.092 / 0.48, disparity 0.041 / 0.51).
    assert acc["sfm"]["median_m"] < 0.10 and acc["sfm"]["p90_m"] < 0.70
    assert acc["slam"]["median_m"] < 0.12 and acc["slam"]["p90_m"] < 0.90
    assert acc["dense"]["median_m"] < 0.135 and acc["dense"]["p90_m"] < 0.85
    assert acc["disparity"]["median_m"] < 0.06 and acc["disparity"]["p90_m"] < 0.75
    for kind in acc:
        assert acc[kind]["points"] > 100


def test_a_bag_without_ground_truth_cannot_be_mapped(synthetic_tiny: dict[str, Any], tmp_path: Path) -> None:
    session = load_session(synthetic_tiny["bags"][synthetic_tiny["query"]], ground_truth=False)
    with pytest.raises(MappingError, match="has no ground-truth poses on /ground_truth/pose .* a map needs them"):
        build_map(session, tmp_path / "m", MappingConfig(progress=False))


def test_unknown_kinds_are_refused() -> None:
    with pytest.raises(MappingError, match="unknown map kinds"):
        MappingConfig(kinds=("sfm", "lidar"))


def test_map_points_lie_within_the_depth_limit_of_a_database_camera(built_map: tuple[MapStore, Any]) -> None:
    store, _ = built_map
    poses = np.asarray(store.array("frames/map_from_cam0"))
    pts = np.asarray(store.array("sfm/points"))
    # Every point is within the depth limits of some database camera.
    d = np.linalg.norm(pts[:, None, :] - poses[None, :, :3, 3], axis=2).min(axis=1)
    assert np.all(d < 80.0)


def test_mapping_benchmark_table_names_each_session_role_and_which_targets_are_met() -> None:
    from cyberloc_ros.bench.mapping import _table, target_checks

    kinds = ("sfm", "slam", "dense", "disparity")
    entry = {"session": "s", "role": "reference", "condition": "day", "frames": 950, "database_frames": 327,
             "wall_s": 808.5, "peak_rss_mb": 5008.4, "timings_s": dict.fromkeys(kinds, 1.0),
             "counts": {f"{k}_points": 10 for k in kinds},
             "accuracy_under_30m": {k: {"median_m": 0.1} for k in kinds}}
    query = entry | {"session": "q", "role": "query", "frames": 1007, "peak_rss_mb": 6737.4}
    r = {"preset": "benchmark", "sessions": [entry, query], "map_set_load_rss_mb": 787.5}
    r["checks"] = target_checks(r)
    assert r["checks"] == {"all_kinds_wall_s": True, "peak_rss_mb": False, "map_set_load_rss_mb": True}
    table = _table(r)
    assert "| q | query | day | 1007 |" in table and "(1 reference maps)" in table
    assert "peak_rss_mb NOT met" in table
