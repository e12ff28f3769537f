"""A run's recording without a graph: written from serialized messages, read back with rosbags and with mcap."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from bagtools import START_NS, write_test_bag

from cyberloc_ros.bagio import ANCHOR_KEY, bag_summary
from cyberloc_ros.geometry import GeodeticAnchor
from cyberloc_ros.recording import (
    RECORDED_TOPICS,
    RECORDING_KEY,
    RecordedTopic,
    RecordingError,
    RunRecorder,
    is_recording,
    prepare_recording_path,
    read_recording,
    write_run_dir,
)
from cyberloc_ros.tables import GROUND_TRUTH

ANCHOR = GeodeticAnchor(lat_deg=48.15, lon_deg=11.57, height_m=520.25)
PERIOD = 100_000_000


def _typestore() -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def _pose_msg(ts: Any, stamp: int, x: float) -> bytes:
    from msg_bridges import StampedPoseWithCovariance, record_to_pose_with_covariance_stamped, rosbags_types

    t = np.eye(4)
    t[:3, 3] = [x, 2.0, 0.5]
    cov = np.diag([0.01, 0.02, 0.03, 0.001, 0.002, 0.003])
    msg = record_to_pose_with_covariance_stamped(StampedPoseWithCovariance(
        stamp_ns=stamp, parent_frame="map", child_frame="cam0", parent_from_child=t, covariance_ros=cov),
        rosbags_types(ts))
    return bytes(ts.serialize_cdr(msg, "geometry_msgs/msg/PoseWithCovarianceStamped"))


def _header_msg(ts: Any, stamp: int, frame_id: str) -> bytes:
    from msg_bridges import make_header, rosbags_types

    return bytes(ts.serialize_cdr(make_header(stamp, frame_id, rosbags_types(ts)), "std_msgs/msg/Header"))


def _diagnostics_msg(ts: Any, stamp: int) -> bytes:
    from msg_bridges import make_header, rosbags_types

    T = ts.types
    msg = T["diagnostic_msgs/msg/DiagnosticArray"](header=make_header(stamp, "", rosbags_types(ts)), status=[
        T["diagnostic_msgs/msg/DiagnosticStatus"](level=0, name="/n", message="ok", hardware_id="n",
                                                  values=[T["diagnostic_msgs/msg/KeyValue"](key="frames", value="3")])])
    return bytes(ts.serialize_cdr(msg, "diagnostic_msgs/msg/DiagnosticArray"))


@pytest.fixture
def recording(tmp_path: Path) -> dict[str, Any]:
    """A recording of a five-frame drive: a zero-stamped diagnostics message first (logged at the drive's start),
    poses of frames 1..4 in order, then frame 0's pose backfilled late; frame_done of every frame (0 failed
    first), then the ground truth of a converter-like bag copied in."""
    ts = _typestore()
    query = write_test_bag(tmp_path / "query", frames=5, start_ns=START_NS, period_ns=PERIOD)
    rec = RunRecorder(tmp_path / "run" / "recording", RECORDED_TOPICS, start_ns=START_NS,
                      custom_data={ANCHOR_KEY: json.dumps(ANCHOR.to_dict()), RECORDING_KEY: json.dumps({"rate": 1})})
    stamps = [START_NS + k * PERIOD for k in range(5)]
    rec.write("/diagnostics", _diagnostics_msg(ts, 0))
    rec.write("/cyberloc/frame_done", _header_msg(ts, stamps[0], "no_pose: not observable"))
    for k in range(1, 5):
        rec.write("/cyberloc/pose", _pose_msg(ts, stamps[k], float(k)))
        rec.write("/cyberloc/frame_done", _header_msg(ts, stamps[k], "ok"))
    rec.write("/cyberloc/pose", _pose_msg(ts, stamps[0], 0.0))  # backfilled: older stamp, written last
    rec.write("/diagnostics", _diagnostics_msg(ts, 0))  # zero stamp after the drive: the latest time seen
    copied = rec.copy_from_bag(query.path, RecordedTopic(name=GROUND_TRUTH,
                                                         msgtype="geometry_msgs/msg/PoseStamped"))
    summary = rec.close()
    return {"path": tmp_path / "run" / "recording", "stamps": stamps, "query": query, "copied": copied,
            "summary": summary, "typestore": ts}


def test_the_recording_is_a_rosbag2_folder_whose_log_times_are_the_drives_stamps(recording: dict[str, Any]) -> None:
    from rosbags.rosbag2 import Reader

    path, stamps = recording["path"], recording["stamps"]
    assert sorted(p.name for p in path.iterdir()) == ["metadata.yaml", "recording.mcap"]
    assert recording["copied"] == len(recording["query"].on(GROUND_TRUTH)) == 3
    assert recording["summary"]["error"] is None
    assert recording["summary"]["messages"]["/cyberloc/pose"] == 5
    ts = recording["typestore"]
    seen: list[tuple[str, int]] = []
    with Reader(path) as reader:
        for conn, log_time, raw in reader.messages():
            seen.append((conn.topic, log_time))
            msg = ts.deserialize_cdr(raw, conn.msgtype)
            header = msg if conn.msgtype == "std_msgs/msg/Header" else msg.header
            stamp = header.stamp.sec * 1_000_000_000 + header.stamp.nanosec
            if stamp:
                assert log_time == stamp, (conn.topic, log_time, stamp)
    diag = [t for topic, t in seen if topic == "/diagnostics"]
    assert diag == [START_NS, stamps[-1]]  # zero stamps: the drive's start, then its latest time
    assert [t for topic, t in seen] == sorted(t for _, t in seen)  # read back in log-time order
    summary = bag_summary(path)
    assert {t.name: t.count for t in summary.topics} == {"/cyberloc/pose": 5, "/cyberloc/frame_done": 5,
                                                        "/diagnostics": 2, GROUND_TRUTH: 3,
                                                        "/cyberloc/odometry": 0, "/cyberloc/path": 0}
    assert summary.geodetic_anchor == ANCHOR


def test_the_mcap_file_opens_on_its_own_with_complete_ros2msg_schemas_and_each_channels_qos(
        recording: dict[str, Any]) -> None:
    from mcap.reader import make_reader
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    with (recording["path"] / "recording.mcap").open("rb") as f:
        reader = make_reader(f)
        header = reader.get_header()
        summary = reader.get_summary()
        assert header.profile == "ros2"
        assert summary is not None
        schemas = {s.name: s for s in summary.schemas.values()}
        assert set(schemas) == {t.msgtype for t in RECORDED_TOPICS} | {"geometry_msgs/msg/PoseStamped"}
        for channel in summary.channels.values():
            assert channel.message_encoding == "cdr"
            assert "reliability: reliable" in channel.metadata["offered_qos_profiles"]
        # Each schema alone defines its type: an empty typestore learns it from the schema text and decodes
        # the messages (a definition missing a nested type could not be registered).
        decoded: dict[str, int] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            assert schema is not None and schema.encoding == "ros2msg"
            store = get_typestore(Stores.EMPTY)
            text = schema.data.decode()
            parts = text.split("=" * 80 + "\n")
            types = get_types_from_msg(parts[0], schema.name)
            for part in parts[1:]:
                name, _, body = part.partition("\n")
                types.update(get_types_from_msg(body, name.removeprefix("MSG: ")))
            store.register(types)
            msg = store.deserialize_cdr(message.data, schema.name)
            decoded[channel.topic] = decoded.get(channel.topic, 0) + 1
            if channel.topic == "/cyberloc/pose":
                assert msg.header.frame_id == "map"
                assert message.log_time == msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
    assert decoded == {"/cyberloc/pose": 5, "/cyberloc/frame_done": 5, "/diagnostics": 2, GROUND_TRUTH: 3}


def test_read_recording_gives_the_poses_the_finished_frames_and_the_ground_truth(recording: dict[str, Any],
                                                                               tmp_path: Path) -> None:
    run = read_recording(recording["path"])
    stamps = recording["stamps"]
    assert run.anchor == ANCHOR and run.info == {"rate": 1}
    assert sorted(run.map_from_body) == stamps
    np.testing.assert_allclose(run.map_from_body[stamps[3]][:3, 3], [3.0, 2.0, 0.5], atol=1e-12)
    np.testing.assert_allclose(np.diag(run.covariance_ros[stamps[1]]), [0.01, 0.02, 0.03, 0.001, 0.002, 0.003])
    assert run.finished == {stamps[0]: "not observable", **{s: None for s in stamps[1:]}}
    assert sorted(run.ground_truth) == stamps[0::2]
    out = write_run_dir(run, tmp_path / "evaluated")
    report = json.loads((out / "report.json").read_text())
    assert [f["stamp_ns"] for f in report["frames"]] == stamps and report["frames_localized"] == 5
    assert GeodeticAnchor.from_dict(report["geodetic_anchor"]) == ANCHOR
    assert len((out / "poses.tum").read_text().splitlines()) == 5


def test_a_new_recording_replaces_an_earlier_one_but_refuses_anything_else_or_an_input(recording: dict[str, Any],
                                                                                     tmp_path: Path) -> None:
    path = recording["path"]
    assert is_recording(path) and not is_recording(recording["query"].path)
    prepare_recording_path(path)  # the previous run's recording goes
    assert not path.exists()
    other = tmp_path / "notes"
    other.mkdir()
    (other / "keep.txt").write_text("mine")
    with pytest.raises(RecordingError, match="is not a cyberloc recording"):
        prepare_recording_path(other)
    assert (other / "keep.txt").read_text() == "mine"
    with pytest.raises(RecordingError, match="would overwrite the input"):
        prepare_recording_path(recording["query"].path, inputs=[recording["query"].path])
    with pytest.raises(RecordingError, match="would overwrite the input"):
        prepare_recording_path(recording["query"].path / "inside", inputs=[recording["query"].path])
    assert is_recording(recording["query"].path) is False and (recording["query"].path / "metadata.yaml").is_file()
    with pytest.raises(RecordingError, match="is not a cyberloc recording"):
        read_recording(recording["query"].path)


def test_a_throttled_topic_keeps_one_message_a_period_and_its_newest_one(tmp_path: Path) -> None:
    from rosbags.rosbag2 import Reader

    ts = _typestore()
    topic = RecordedTopic(name="/cyberloc/frame_done", msgtype="std_msgs/msg/Header", min_period_ns=10 * PERIOD)
    rec = RunRecorder(tmp_path / "throttled", [topic], start_ns=START_NS)
    stamps = [START_NS + k * PERIOD for k in range(35)]  # 3.5 s of drive at 10 Hz, one period = 1 s
    for s in stamps:
        rec.write(topic.name, _header_msg(ts, s, "ok"))
    summary = rec.close()
    with Reader(tmp_path / "throttled") as r:
        logged = [t for _, t, _ in r.messages()]
    assert logged == [stamps[0], stamps[10], stamps[20], stamps[30], stamps[34]]
    assert summary["messages"][topic.name] == 5
