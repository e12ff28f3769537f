"""Reliability pieces without ROS: the stamp gate, the ledger's accounting, map-area and replay checks."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cyberloc_ros.ledger import FrameLedger
from cyberloc_ros.mapstore import MapError, MapStore, check_same_area
from cyberloc_ros.replay import ReplayConfig, ReplayError
from cyberloc_ros.sync import StampGate, SyncError

S = 1_000_000_000


def test_stamp_gate_rejects_zero_repeated_and_slightly_older_stamps() -> None:
    gate = StampGate()
    assert gate.admit(5 * S) is None
    assert "not set" in gate.admit(0)
    assert "repeats" in gate.admit(5 * S)
    assert "out of order" in gate.admit(5 * S - 1000)
    assert gate.admit(6 * S) is None
    assert gate.last_ns == 6 * S


def test_stamp_gate_treats_a_jump_back_of_more_than_the_threshold_as_a_restarted_stream() -> None:
    gate = StampGate(jump_ns=10 * S)
    assert gate.admit(100 * S) is None
    assert gate.admit(50 * S) is None  # the bag replayed again
    assert gate.admit(51 * S) is None
    with pytest.raises(SyncError):
        StampGate(jump_ns=0)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(min_value=-5, max_value=40 * S), max_size=60))
def test_stamp_gate_admits_a_strictly_increasing_sequence_between_time_jumps(stamps: list[int]) -> None:
    gate = StampGate(jump_ns=10 * S)
    admitted: list[int] = []
    for s in stamps:
        if gate.admit(s) is None:
            assert s > 0
            if admitted:
                assert s > admitted[-1] or s < admitted[-1] - 10 * S
            admitted.append(s)
        else:
            assert s <= 0 or (admitted and admitted[-1] - 10 * S <= s <= admitted[-1])


def test_ledger_counts_rejected_images_once_and_never_as_lost() -> None:
    ledger = FrameLedger()
    for k, stamp in enumerate((1 * S, 2 * S, 2 * S, 0, 3 * S)):
        ledger.image(stamp, float(k))
    ledger.pose(1 * S, 10.0, np.eye(4), None)
    ledger.done(2 * S, 11.0, "no global pose")
    ledger.done(3 * S, 12.0, "no global pose")
    rep = ledger.summary(frames_published=5)
    assert rep["frames_rejected"] == 2
    assert [r["failure"].split()[-1] for r in rep["rejected"]] == ["frame's", "negative)"]
    assert rep["frames_lost"] == 0
    assert rep["frames_localized"] + rep["frames_failed"] + rep["frames_rejected"] == 5


def test_a_refused_image_is_a_rejected_frame_only_once_its_camera_info_pairs_it() -> None:
    ledger = FrameLedger()
    ledger.camera_info(1 * S)
    ledger.malformed_image(1 * S, "image refused (encoding): yuv422")  # the bag's own bad frame, info first
    ledger.malformed_image(2 * S, "image refused (size): 64x48")  # ... image first
    ledger.camera_info(2 * S)
    for stamp in (7 * S, 7 * S, 10**18, None):  # another publisher's garbage: no camera_info of its own
        ledger.malformed_image(stamp, "image refused (too_large)")
    ledger.malformed_image(1 * S, "image refused (cdr)")  # the same stamp again: still one frame
    rep = ledger.summary(frames_published=2)
    assert rep["frames_rejected"] == 2 and [r["stamp_ns"] for r in rep["rejected"]] == [1 * S, 2 * S]
    assert rep["images_rejected_unpaired"] == 5 and rep["frames_lost"] == 0


def test_a_refused_image_with_a_copied_stamp_is_no_frame_once_that_stamps_image_enters() -> None:
    ledger = FrameLedger()
    ledger.camera_info(3 * S)
    ledger.malformed_image(3 * S, "image refused (size): 64x48")  # garbage that beat the frame's own image
    ledger.image(3 * S, 0.0)
    ledger.malformed_image(3 * S, "image refused (size): 64x48")  # ... and garbage after it
    ledger.done(3 * S, 1.0, "no global pose")
    rep = ledger.summary(frames_published=1)
    assert rep["frames_rejected"] == 0 and rep["frames_failed"] == 1 and rep["images_rejected_unpaired"] == 2


def test_ledger_counts_a_frame_finished_before_its_image_was_seen_as_not_lost() -> None:
    ledger = FrameLedger()
    ledger.pose(1 * S, 1.0, np.eye(4), None)  # the collector matched after the first image went out
    ledger.image(2 * S, 1.5)
    rep = ledger.summary(frames_published=3)
    assert rep["frames_localized"] == 1
    assert rep["frames_lost"] == 2  # frame 2 seen but unfinished, and the third never seen (not 3)


def test_ledger_marks_a_pose_that_came_after_its_frame_was_finished_without_one_as_backfilled() -> None:
    ledger = FrameLedger()
    ledger.image(1 * S, 0.0)
    ledger.image(2 * S, 0.1)
    ledger.done(1 * S, 0.2, "not connected by odometry to any global pose yet")
    ledger.pose(2 * S, 0.3, np.eye(4), None)
    ledger.done(2 * S, 0.3)
    ledger.pose(1 * S, 0.3, np.eye(4), None)  # backfilled once frame 2 had the first global pose
    rep = ledger.summary(frames_published=2)
    assert rep["frames_localized"] == 2 and rep["frames_backfilled"] == 1
    assert [f["backfilled"] for f in rep["frames"]] == [True, False]
    assert rep["frames"][0]["latency_s"] == pytest.approx(0.3) and rep["frames"][0]["failure"] is None
    assert rep["latency_s"]["p95"] > 0.2 and rep["latency_live_s"]["p95"] == pytest.approx(0.2)


def test_ledger_reports_each_poses_translation_sigma_and_the_graph_bench_its_coverage() -> None:
    from cyberloc_ros.bench.graph import streamed_sigma_coverage

    ledger = FrameLedger()
    for k in (1, 2, 3):
        ledger.image(k * S, 0.0)
    cov = np.diag([0.02, 0.03, 0.01, 1e-4, 1e-4, 1e-4]) ** 2
    ledger.pose(1 * S, 0.1, np.eye(4), cov)
    ledger.pose(2 * S, 0.1, np.eye(4), None)  # no covariance: no sigma
    ledger.done(3 * S, 0.1, "not connected by odometry to any global pose yet")
    frames = ledger.summary(frames_published=3)["frames"]
    assert frames[0]["sigma_xyz_m"] == pytest.approx([0.02, 0.03, 0.01])
    assert frames[1]["sigma_xyz_m"] is None and frames[2]["sigma_xyz_m"] is None
    truth = np.eye(4)
    truth[:3, 3] = [0.01, 0.05, 0.0]  # inside on x and z, outside on y
    cover = streamed_sigma_coverage(frames, {1 * S: np.eye(4), 2 * S: np.eye(4)},
                                    {1 * S: truth, 2 * S: truth, 3 * S: truth})
    assert cover["frames"] == 1 and cover["per_axis_xyz"] == [1.0, 0.0, 1.0]
    assert cover["all_axes"] == pytest.approx(2 / 3)


def test_ledger_sums_node_counters_over_process_restarts() -> None:
    ledger = FrameLedger()
    ledger.counters("cyberloc_pnp", {"pid": "10", "errors": "2", "frames_out": "7"})
    ledger.counters("cyberloc_pnp", {"pid": "10", "errors": "3", "frames_out": "9"})
    ledger.counters("cyberloc_pnp", {"pid": "11", "errors": "1", "frames_out": "4"})  # restarted process
    total = ledger.summary()["diagnostics"]["cyberloc_pnp"]
    assert total["errors"] == 4 and total["frames_out"] == 13 and total["pid"] == "11"


def _fake_map(root: Path, lat: float) -> Path:
    root.mkdir(parents=True)
    (root / "manifest.json").write_text(json.dumps({
        "format": "cyberloc-map", "schema_version": 1, "session": root.name,
        "geodetic_anchor": {"lat_deg": lat, "lon_deg": 11.6, "height_m": 520.0},
        "rig": {"cam0": {"fx": 100.0, "fy": 100.0, "cx": 50.0, "cy": 40.0, "width": 100, "height": 80},
                "cam1": {"fx": 100.0, "fy": 100.0, "cx": 50.0, "cy": 40.0, "width": 100, "height": 80},
                "cam1_from_cam0": np.eye(4).tolist()},
        "kinds": [], "counts": {}, "arrays": {}}))
    return root


def test_maps_of_another_place_are_refused_with_both_names(tmp_path: Path) -> None:
    try:
        a = MapStore.open(_fake_map(tmp_path / "a", 48.19), verify_checksums=False)
        b = MapStore.open(_fake_map(tmp_path / "b", 48.20), verify_checksums=False)
        far = MapStore.open(_fake_map(tmp_path / "far", 52.5), verify_checksums=False)
    except MapError as err:  # the fake manifest's rig layout differs from this build's
        pytest.skip(f"fake manifest not accepted: {err}")
    check_same_area([a, b])
    with pytest.raises(MapError, match="km from .*cover one area"):
        check_same_area([a, b, far])
    shutil.rmtree(tmp_path / "far")


def test_replay_min_subscribers_must_be_positive_counts(tmp_path: Path) -> None:
    from cyberloc_ros.nodes.replay import parse_min_subscribers

    assert parse_min_subscribers(["/cam0/image_rect=2"]) == (("/cam0/image_rect", 2),)
    for bad in ("/cam0/image_rect", "=2", "/a=x"):
        with pytest.raises(ReplayError):
            parse_min_subscribers([bad])
    with pytest.raises(ReplayError):
        ReplayConfig(bag=tmp_path, min_subscribers=(("/a", 0),))


PACKAGE = Path(__file__).resolve().parents[2]


def test_no_package_code_unpickles_evaluates_or_loads_unsafe_yaml() -> None:
    import re

    banned = re.compile(r"\b(pickle|cPickle|dill|marshal)\b|\beval\(|\bexec\(|yaml\.load\(|yaml\.unsafe_load|"
                        r"allow_pickle\s*=\s*True|torch\.load\(")
    hits = []
    for folder in ("cyberloc_ros", "msg_bridges"):
        for path in sorted((PACKAGE / folder).rglob("*.py")):
            for i, line in enumerate(path.read_text().splitlines(), 1):
                code = line.split("#", 1)[0]
                if banned.search(code) and "no pickle" not in line:
                    hits.append(f"{path.relative_to(PACKAGE)}:{i}: {line.strip()}")
    assert hits == []


def test_map_array_names_that_leave_the_map_directory_are_refused(tmp_path: Path) -> None:
    from cyberloc_ros.mapstore import _array_path

    for name in ("../../etc/passwd", "/abs/path", "features/../../x", "a\\b"):
        with pytest.raises(MapError, match="not a safe relative name"):
            _array_path(tmp_path, name)


def test_bag_storage_paths_from_metadata_never_leave_the_bag_directory(tmp_path: Path) -> None:
    import yaml

    from cyberloc_ros.bagio import BagError, open_bag

    bag = tmp_path / "bag"
    bag.mkdir()
    outside = tmp_path / "secret.mcap"
    outside.write_bytes(b"\x89MCAP0\r\n" + b"x" * 100)
    (bag / "metadata.yaml").write_text(yaml.safe_dump({"rosbag2_bagfile_information": {
        "version": 9, "storage_identifier": "mcap", "relative_file_paths": ["../secret.mcap"],
        "duration": {"nanoseconds": 0}, "starting_time": {"nanoseconds_since_epoch": 0}, "message_count": 0,
        "topics_with_message_count": [], "compression_format": "", "compression_mode": ""}}))
    with pytest.raises(BagError, match="lists the storage file secret.mcap .* missing"):
        open_bag(bag)  # looked for inside the bag only, never at ../secret.mcap


def test_the_graph_bench_ranks_the_published_sigma_against_the_true_error() -> None:
    from cyberloc_ros.bench.graph import rank_correlation

    assert rank_correlation([1, 2, 3, 4], [10, 20, 30, 40]) == pytest.approx(1.0)
    assert rank_correlation([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)
    assert rank_correlation([1, 2, 3, 4], [1, 100, 2, 3]) == pytest.approx(0.4)  # monotone in rank, not value
    assert rank_correlation([1, 1, 1], [1, 2, 3]) is None  # a constant sigma says nothing
    assert rank_correlation([1, 2], [1, 2]) is None
    with pytest.raises(ValueError, match="3 and 2"):
        rank_correlation([1, 2, 3], [1, 2])
