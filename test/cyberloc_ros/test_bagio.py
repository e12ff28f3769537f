"""Bag reading: round trips with rosbags and the mcap library, summaries, windows, and clear errors."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from bagtools import ANCHOR, FRAME_PERIOD_NS, START_NS, write_bag, write_test_bag
from cyberloc_ros.bagio import (
    ANCHOR_KEY,
    BagError,
    BagMessage,
    bag_summary,
    format_summary,
    cdr_header_stamp_ns,
    iter_raw_messages,
    msgtype_has_header,
    open_bag,
    read_geodetic_anchor,
)
from cyberloc_ros.commands import bag_info
from cyberloc_ros.geometry import GeodeticAnchor


@pytest.fixture
def bag(tmp_path: Path):
    """A 6-frame stereo bag like the converter writes."""
    return write_test_bag(tmp_path / "bag", frames=6, stereo=True)


def test_raw_messages_round_trip_byte_identical_in_log_time_order(bag) -> None:
    read = list(iter_raw_messages(bag.path))
    assert read == bag.messages
    assert all(isinstance(m, BagMessage) for m in read)
    times = [m.log_time_ns for m in read]
    assert times == sorted(times)


def test_bag_written_for_tests_reads_back_with_the_mcap_library(bag) -> None:
    from mcap.reader import make_reader

    (mcap_file,) = bag.path.glob("*.mcap")
    with mcap_file.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == len(bag.messages)
        assert reader.get_header().profile == "ros2"
        read = [BagMessage(ch.topic, schema.name, msg.log_time, msg.data)
                for schema, ch, msg in reader.iter_messages(log_time_order=True)]
    assert sorted(read, key=lambda m: (m.log_time_ns, m.topic)) == sorted(
        bag.messages, key=lambda m: (m.log_time_ns, m.topic))


def test_topic_filter_and_half_open_window_select_the_right_messages(bag) -> None:
    start, stop = START_NS + FRAME_PERIOD_NS, START_NS + 4 * FRAME_PERIOD_NS
    read = list(iter_raw_messages(bag.path, topics=["/cam0/image_rect", "/slam/odometry"],
                                  start_ns=start, stop_ns=stop))
    expected = [m for m in bag.messages if m.topic in ("/cam0/image_rect", "/slam/odometry")
                and start <= m.log_time_ns < stop]
    assert read == expected
    assert len(read) == 6  # frames 1, 2, 3: stop is exclusive


def test_unknown_topic_in_the_filter_is_a_bag_error_naming_the_topics(bag) -> None:
    with pytest.raises(BagError, match=r"no topics \['/nope'\].*/cam0/image_rect"):
        iter_raw_messages(bag.path, topics=["/nope"])


def test_message_stream_closes_its_bag_when_closed_early(bag) -> None:
    stream = iter_raw_messages(bag.path)
    assert next(stream) == bag.messages[0]
    stream.close()
    assert list(stream) == []


def test_summary_reports_storage_span_counts_frequencies_and_anchor(bag) -> None:
    s = bag_summary(bag.path)
    assert s.storage_id == "mcap"
    assert s.files == ("bag.mcap",)
    assert s.message_count == len(bag.messages)
    assert (s.start_ns, s.end_ns) == (START_NS, START_NS + 5 * FRAME_PERIOD_NS)
    assert s.duration_ns == 5 * FRAME_PERIOD_NS
    assert {t.name: t.count for t in s.topics} == bag.counts()
    cam0 = s.topic("/cam0/image_rect")
    assert cam0.msgtype == "sensor_msgs/msg/Image"
    assert (cam0.first_ns, cam0.last_ns) == (START_NS, START_NS + 5 * FRAME_PERIOD_NS)
    assert cam0.frequency_hz == pytest.approx(20.0, rel=1e-12)
    assert s.topic("/ground_truth/pose").frequency_hz == pytest.approx(10.0, rel=1e-12)
    assert s.geodetic_anchor == GeodeticAnchor(**ANCHOR)
    assert s.source == {"dataset": "synthetic", "frames": 6}
    assert s.warnings == ()
    with pytest.raises(BagError, match="no topic '/imu'"):
        s.topic("/imu")


def test_summary_from_mcap_index_equals_full_scan_on_a_multi_chunk_bag(tmp_path: Path) -> None:
    from mcap.reader import make_reader

    bag = write_test_bag(tmp_path / "big", frames=10, width=512, height=256)  # 128 KiB images
    with next(bag.path.glob("*.mcap")).open("rb") as f:
        summary = make_reader(f).get_summary()
        assert summary is not None and len(summary.chunk_indexes) >= 2
    assert bag_summary(bag.path) == bag_summary(bag.path, use_index=False)
    assert bag_summary(bag.path).message_count == len(bag.messages)


def test_summary_of_a_bag_without_messages_has_no_span(tmp_path: Path) -> None:
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    path = tmp_path / "empty"
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        w.add_connection("/imu", "sensor_msgs/msg/Imu", typestore=get_typestore(Stores.ROS2_JAZZY))
    s = bag_summary(path)
    assert (s.message_count, s.start_ns, s.end_ns, s.duration_ns) == (0, None, None, 0)
    assert s.topic("/imu").count == 0 and s.topic("/imu").frequency_hz is None
    assert list(iter_raw_messages(path)) == []


def test_malformed_anchor_is_a_summary_warning_and_a_read_error(tmp_path: Path) -> None:
    path = tmp_path / "bad_anchor"
    write_test_bag(path, frames=2, custom_data={ANCHOR_KEY: '{"lat_deg": 95.0, "lon_deg": 0, "height_m": 0}'})
    s = bag_summary(path)
    assert s.geodetic_anchor is None
    assert len(s.warnings) == 1 and ANCHOR_KEY in s.warnings[0]
    with pytest.raises(BagError, match=ANCHOR_KEY):
        read_geodetic_anchor(path)


def test_read_geodetic_anchor_decodes_the_converter_json(bag, tmp_path: Path) -> None:
    assert read_geodetic_anchor(bag.path) == GeodeticAnchor(**ANCHOR)
    write_test_bag(tmp_path / "no_anchor", frames=1, custom_data={})
    with pytest.raises(BagError, match="has no custom_data cyberloc.geodetic_anchor"):
        read_geodetic_anchor(tmp_path / "no_anchor")


def test_summary_counts_ground_truth_poses_and_says_when_there_are_none_or_no_anchor(bag, tmp_path: Path) -> None:
    s = bag_summary(bag.path)
    assert s.ground_truth_poses == bag.counts()["/ground_truth/pose"] == 3
    text = format_summary(s)
    assert "Ground truth:      3 poses on /ground_truth/pose" in text and "Geodetic anchor:   lat" in text
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    records = [(m.topic, m.msgtype, m.log_time_ns, ts.deserialize_cdr(m.data, m.msgtype)) for m in bag.messages
               if m.topic != "/ground_truth/pose"]
    blind = write_bag(tmp_path / "blind", records, custom_data={})
    s = bag_summary(blind.path)
    assert s.ground_truth_poses == 0 and s.geodetic_anchor is None and s.to_dict()["ground_truth_poses"] == 0
    text = format_summary(s)
    assert "Ground truth:      no ground truth" in text and "Geodetic anchor:   none" in text


def test_format_summary_shows_one_row_per_topic_with_count_and_rate(bag) -> None:
    text = format_summary(bag_summary(bag.path))
    assert "Storage id:        mcap" in text
    assert f"Messages:          {len(bag.messages)}" in text
    rows = [line.split() for line in text.splitlines() if line.strip().startswith("/")]
    assert {r[0]: (r[1], int(r[2]), r[-1]) for r in rows} == {
        "/cam0/camera_info": ("sensor_msgs/msg/CameraInfo", 6, "20.00"),
        "/cam0/image_rect": ("sensor_msgs/msg/Image", 6, "20.00"),
        "/cam1/camera_info": ("sensor_msgs/msg/CameraInfo", 6, "20.00"),
        "/cam1/image_rect": ("sensor_msgs/msg/Image", 6, "20.00"),
        "/ground_truth/pose": ("geometry_msgs/msg/PoseStamped", 3, "10.00"),
        "/slam/odometry": ("nav_msgs/msg/Odometry", 6, "20.00"),
    }
    assert "lat 48.150000000 deg" in text


def test_header_stamp_is_read_from_raw_cdr_of_stamped_messages(bag) -> None:
    for m in bag.messages:
        assert msgtype_has_header(m.msgtype)
        assert cdr_header_stamp_ns(m.data) == m.log_time_ns
    assert not msgtype_has_header("std_msgs/msg/String")
    assert not msgtype_has_header("no_such_msgs/msg/Thing")
    with pytest.raises(BagError, match="too short"):
        cdr_header_stamp_ns(b"\x00\x01\x00\x00")


def test_big_endian_header_stamp_is_decoded() -> None:
    raw = b"\x00\x00\x00\x00" + (7).to_bytes(4, "big") + (9).to_bytes(4, "big")
    assert cdr_header_stamp_ns(raw) == 7_000_000_009


# ---------------------------------------------------------------- errors: path, metadata, storage


def test_missing_bag_directory_is_a_bag_error_naming_path_and_fix(tmp_path: Path) -> None:
    with pytest.raises(BagError, match=r"nowhere does not exist; pass the bag directory"):
        open_bag(tmp_path / "nowhere")


def test_passing_the_mcap_file_instead_of_its_directory_names_the_directory(bag) -> None:
    with pytest.raises(BagError, match=rf"is a file.*pass its directory {bag.path}"):
        open_bag(bag.path / "bag.mcap")


def test_bag_directory_without_metadata_yaml_is_a_bag_error(bag) -> None:
    (bag.path / "metadata.yaml").unlink()
    with pytest.raises(BagError, match=r"has no metadata.yaml.*ros2 bag reindex"):
        bag_summary(bag.path)


def test_empty_directory_is_a_bag_error(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    with pytest.raises(BagError, match="has no metadata.yaml"):
        open_bag(tmp_path / "empty")


@pytest.mark.parametrize(("text", "message"), [
    ("rosbag2_bagfile_information: [unclosed", "cannot parse"),
    ("just a string", "no 'rosbag2_bagfile_information' mapping"),
    ("rosbag2_bagfile_information:\n  version: 9\n", "lacks the keys"),
])
def test_invalid_metadata_yaml_is_a_bag_error_naming_the_file(bag, text: str, message: str) -> None:
    (bag.path / "metadata.yaml").write_text(text)
    with pytest.raises(BagError, match=message) as info:
        open_bag(bag.path)
    assert str(bag.path / "metadata.yaml") in str(info.value)


def test_unknown_storage_identifier_is_a_bag_error_listing_supported_ones(bag) -> None:
    meta = bag.path / "metadata.yaml"
    meta.write_text(meta.read_text().replace("storage_identifier: mcap", "storage_identifier: hdf5"))
    with pytest.raises(BagError, match=r"storage 'hdf5'.*supported: \['mcap', 'sqlite3'\]"):
        open_bag(bag.path)


def test_missing_storage_file_is_a_bag_error(bag) -> None:
    (bag.path / "bag.mcap").unlink()
    with pytest.raises(BagError, match="bag.mcap in metadata.yaml but it is missing"):
        open_bag(bag.path)


def test_empty_mcap_file_is_a_bag_error(bag) -> None:
    (bag.path / "bag.mcap").write_bytes(b"")
    with pytest.raises(BagError, match="is empty"):
        iter_raw_messages(bag.path)


def test_truncated_mcap_file_is_a_bag_error_suggesting_recovery(bag) -> None:
    mcap_file = bag.path / "bag.mcap"
    data = mcap_file.read_bytes()
    mcap_file.write_bytes(data[: len(data) // 2])
    with pytest.raises(BagError, match=r"truncated.*mcap recover") as info:
        bag_summary(bag.path)
    assert str(mcap_file) in str(info.value)


def test_non_mcap_storage_file_is_a_bag_error(bag) -> None:
    (bag.path / "bag.mcap").write_bytes(b"not an mcap file at all, just text" * 4)
    with pytest.raises(BagError, match="does not start with the MCAP magic"):
        open_bag(bag.path)


# ---------------------------------------------------------------- `cyberloc bag-info`


def _bag_info_args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    bag_info.add_arguments(parser)
    return parser.parse_args(list(argv))


def test_bag_info_prints_the_table(bag, capsys: pytest.CaptureFixture[str]) -> None:
    assert bag_info.run(_bag_info_args(str(bag.path))) == 0
    out = capsys.readouterr().out
    assert "/cam0/image_rect" in out and "sensor_msgs/msg/Image" in out


def test_bag_info_json_is_the_summary_dict(bag, capsys: pytest.CaptureFixture[str]) -> None:
    assert bag_info.run(_bag_info_args(str(bag.path), "--json")) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc == json.loads(json.dumps(bag_summary(bag.path).to_dict()))
    assert doc["geodetic_anchor"] == ANCHOR
    assert {t["name"]: t["count"] for t in doc["topics"]} == bag.counts()


def test_bag_info_on_a_bad_bag_exits_2_with_one_error_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert bag_info.run(_bag_info_args(str(tmp_path / "missing"))) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("cyberloc bag-info: error: bag ")


def test_records_with_equal_stamps_keep_their_write_order(tmp_path: Path) -> None:
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    String = ts.types["std_msgs/msg/String"]
    records = [("/a", "std_msgs/msg/String", 5, String(data="first")),
               ("/b", "std_msgs/msg/String", 5, String(data="second")),
               ("/a", "std_msgs/msg/String", 3, String(data="earliest"))]
    written = write_bag(tmp_path / "eq", records)
    assert [m.topic for m in iter_raw_messages(written.path)] == ["/a", "/a", "/b"]
    assert list(iter_raw_messages(written.path)) == written.messages
