"""Typed tables between nodes: the keyframe request's prior poses survive the wire; bad ones are refused."""
from __future__ import annotations

import numpy as np
import pytest

from cyberloc_ros.geometry import transform_from_tq
from cyberloc_ros.tables import KEYFRAME_DTYPE, TableError, prior_from_table, prior_to_table

MAPS = ["day", "snow", "night"]


def test_prior_round_trip_keeps_map_order_and_poses() -> None:
    a = transform_from_tq([1.0, 2.0, 3.0], [0.0, 0.0, np.sin(0.2), np.cos(0.2)])
    b = transform_from_tq([-4.0, 0.5, 0.0], [np.sin(0.1), 0.0, 0.0, np.cos(0.1)])
    table = prior_to_table({"night": b, "day": a}, MAPS)
    assert table.dtype == KEYFRAME_DTYPE and list(table["map"]) == [0, 2]
    back = prior_from_table(table, MAPS)
    assert list(back) == ["day", "night"]
    np.testing.assert_allclose(back["day"], a, atol=1e-12)
    np.testing.assert_allclose(back["night"], b, atol=1e-12)
    assert prior_from_table(prior_to_table({}, MAPS), MAPS) == {}  # a keyframe without prior


def test_prior_tables_for_unknown_maps_or_with_bad_poses_are_refused() -> None:
    with pytest.raises(TableError, match="unknown maps"):
        prior_to_table({"fog": np.eye(4)}, MAPS)
    table = prior_to_table({"day": np.eye(4)}, MAPS)
    table["map"] = 7
    with pytest.raises(TableError, match="map index 7"):
        prior_from_table(table, MAPS)
    table = prior_to_table({"day": np.eye(4)}, MAPS)
    table["qx"] = np.nan
    with pytest.raises(TableError, match="'qx' has non-finite values"):
        prior_from_table(table, MAPS)
    table = prior_to_table({"day": np.eye(4)}, MAPS)
    table[["qx", "qy", "qz", "qw"]] = (0.0, 0.0, 0.0, 0.0)
    with pytest.raises(TableError, match="quaternion has norm 0"):
        prior_from_table(table, MAPS)
    table = prior_to_table({"day": np.eye(4), "snow": np.eye(4)}, MAPS)
    table["map"] = 0
    with pytest.raises(TableError, match="repeat the same map"):
        prior_from_table(table, MAPS)
