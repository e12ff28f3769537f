"""`cyberloc convert`: 4Seasons folder -> MCAP bag, read back with plain rosbags and mcap."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from blindtools import make_blind_recording
from cyberloc_ros.datasets.convert import (
    ANCHOR_KEY,
    ECEF_FROM_ODOM_KEY,
    GEOREFERENCE_KEY,
    ConvertConfig,
    ConvertError,
    convert_recording,
)
from cyberloc_ros.datasets.fourseasons import read_recording
from cyberloc_ros.geometry import GeodeticAnchor, transform_from_tq

REC = "recording_2020-10-07_14-47-51"
N_FRAMES = 40


def _mini_recording(sample: Path, dst: Path, rng: np.random.Generator) -> Path:
    """The real sample's first frames, with real (random-texture) PNGs in place of the placeholders."""
    rec = dst / REC
    (rec / "undistorted_images" / "cam0").mkdir(parents=True)
    (rec / "undistorted_images" / "cam1").mkdir(parents=True)
    shutil.copytree(sample / "calibration", dst / "calibration")
    times = (sample / REC / "times.txt").read_text().splitlines()[:N_FRAMES]
    (rec / "times.txt").write_text("\n".join(times) + "\n")
    frame_ns = [int(line.split()[0]) for line in times]
    last = frame_ns[-1]
    gnss = (sample / REC / "GNSSPoses.txt").read_text().splitlines()
    (rec / "GNSSPoses.txt").write_text("\n".join([gnss[0]] + [g for g in gnss[1:] if int(g.split(",")[0]) <= last])
                                       + "\n")
    vio = (sample / REC / "result.txt").read_text().splitlines()
    (rec / "result.txt").write_text("\n".join(v for v in vio if float(v.split()[0]) <= last * 1e-9 + 1e-3) + "\n")
    shutil.copy(sample / REC / "Transformations.txt", rec / "Transformations.txt")
    shutil.copy(sample / REC / "septentrio.nmea", rec / "septentrio.nmea")
    for ns in frame_ns:
        for cam in ("cam0", "cam1"):
            img = rng.integers(0, 255, (400, 800), dtype=np.uint8)
            cv2.imwrite(str(rec / "undistorted_images" / cam / f"{ns}.png"), img)
    return rec


@pytest.fixture
def mini(fourseasons_sample: Path, tmp_path: Path, rng: np.random.Generator) -> Path:
    return _mini_recording(fourseasons_sample, tmp_path / "data", rng)


def _read_rosbags(bag: Path) -> tuple[dict[str, list], dict[str, str], dict[str, str]]:
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    msgs: dict[str, list] = {}
    with Reader(bag) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        for conn, log_ns, raw in reader.messages():
            msgs.setdefault(conn.topic, []).append((log_ns, ts.deserialize_cdr(raw, conn.msgtype)))
    import yaml

    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    custom = dict(meta.get("custom_data") or {})
    return msgs, types, custom


def test_converted_bag_reads_back_with_rosbags_and_matches_the_inputs(mini: Path, tmp_path: Path) -> None:
    bag = tmp_path / "bag"
    report = convert_recording(mini, mini.parent / "calibration", bag, ConvertConfig(progress=False))
    rec = read_recording(mini, mini.parent / "calibration")
    msgs, types, custom = _read_rosbags(bag)

    assert types == {
        "/cam0/image_rect": "sensor_msgs/msg/Image", "/cam1/image_rect": "sensor_msgs/msg/Image",
        "/cam0/camera_info": "sensor_msgs/msg/CameraInfo", "/cam1/camera_info": "sensor_msgs/msg/CameraInfo",
        "/slam/odometry": "nav_msgs/msg/Odometry", "/ground_truth/pose": "geometry_msgs/msg/PoseStamped",
        "/gnss/fix": "sensor_msgs/msg/NavSatFix",
    }
    assert {t: len(v) for t, v in msgs.items()} == report.counts
    assert len(msgs["/cam0/image_rect"]) == N_FRAMES
    assert len(msgs["/slam/odometry"]) == len(rec.vio)
    assert len(msgs["/ground_truth/pose"]) == len(rec.ground_truth)

    # Stamps are the frame ids, and the log time equals the header stamp.
    stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for _, m in msgs["/cam0/image_rect"]]
    assert stamps == rec.frame_ns.tolist()
    assert all(log == m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for log, m in msgs["/cam1/image_rect"])

    # Images are the PNGs, pixel for pixel.
    ns0 = int(rec.frame_ns[0])
    img = msgs["/cam1/image_rect"][0][1]
    assert (img.width, img.height, img.encoding, img.step) == (800, 400, "mono8", 800)
    np.testing.assert_array_equal(img.data.reshape(400, 800), rec.load_image("cam1", ns0))

    # CameraInfo: K, and the right camera's P carries Tx = -fx * baseline.
    info0, info1 = msgs["/cam0/camera_info"][0][1], msgs["/cam1/camera_info"][0][1]
    np.testing.assert_allclose(info0.k.reshape(3, 3), rec.rig.cam0.K)
    assert info1.p[3] == pytest.approx(-rec.rig.cam1.fx * 0.3004961618953472)
    assert info0.p[3] == 0.0 and info1.header.frame_id == "cam1"

    # Odometry is the VIO, metric (GNSS scale applied), in the recording's own frame.
    odo = msgs["/slam/odometry"][0][1]
    assert (odo.header.frame_id, odo.child_frame_id) == ("odom", "cam0")
    first_vio = [float(v) for v in (mini / "result.txt").read_text().split("\n")[0].split()]
    p = odo.pose.pose.position
    np.testing.assert_allclose([p.x, p.y, p.z], 0.962356 * np.array(first_vio[1:4]), atol=1e-9)

    # Ground truth is in the ENU map frame of the stored anchor.
    anchor = GeodeticAnchor.from_dict(json.loads(custom[ANCHOR_KEY]))
    assert anchor == report.anchor
    map_from_world = rec.map_from_world(anchor)
    for (_, msg), pose in zip(msgs["/ground_truth/pose"], rec.ground_truth.world_from_cam0):
        q, t = msg.pose.orientation, msg.pose.position
        got = transform_from_tq([t.x, t.y, t.z], [q.x, q.y, q.z, q.w])
        np.testing.assert_allclose(got, map_from_world @ pose, atol=1e-6)
        assert msg.header.frame_id == "map"


def test_converted_bag_reads_back_with_the_mcap_library(mini: Path, tmp_path: Path) -> None:
    from mcap.reader import make_reader

    bag = tmp_path / "bag"
    report = convert_recording(mini, None, bag, ConvertConfig(progress=False))
    files = list(bag.glob("*.mcap"))
    assert len(files) == 1
    counts: dict[str, int] = {}
    with files[0].open("rb") as f:
        reader = make_reader(f)
        schemas = {}
        last_log = 0
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            schemas[channel.topic] = schema.name
            assert channel.message_encoding == "cdr"
            assert message.log_time >= last_log
            last_log = message.log_time
    assert counts == report.counts
    assert schemas["/cam0/image_rect"] == "sensor_msgs/msg/Image"


def test_a_corrupt_image_skips_its_frame_and_the_rest_is_written(mini: Path, tmp_path: Path) -> None:
    rec = read_recording(mini, None)
    bad = int(rec.frame_ns[5])
    (mini / "undistorted_images" / "cam1" / f"{bad}.png").write_bytes(b"\x89PNG garbage" * 20)
    report = convert_recording(mini, None, tmp_path / "bag", ConvertConfig(progress=False))
    assert [ns for ns, _ in report.skipped_frames] == [bad]
    assert "corrupt image" in report.skipped_frames[0][1]
    assert report.counts["/cam0/image_rect"] == N_FRAMES - 1
    assert report.counts["/slam/odometry"] == len(rec.vio)  # odometry of that frame is kept


def test_keyframes_only_and_time_window_cut_the_recording(mini: Path, tmp_path: Path) -> None:
    rec = read_recording(mini, None)
    r1 = convert_recording(mini, None, tmp_path / "k", ConvertConfig(keyframes_only=True, progress=False))
    assert r1.counts["/cam0/image_rect"] == len(rec.ground_truth)
    r2 = convert_recording(mini, None, tmp_path / "w", ConvertConfig(start_s=0.3, duration_s=0.5, progress=False))
    t = (rec.frame_ns - rec.frame_ns[0]) * 1e-9
    assert r2.counts["/cam0/image_rect"] == int(((t >= 0.3 - 1e-9) & (t < 0.8)).sum())


def test_existing_output_is_not_overwritten_unless_asked(mini: Path, tmp_path: Path) -> None:
    bag = tmp_path / "bag"
    convert_recording(mini, None, bag, ConvertConfig(progress=False, images=False))
    with pytest.raises(ConvertError, match="exists already"):
        convert_recording(mini, None, bag, ConvertConfig(progress=False, images=False))
    convert_recording(mini, None, bag, ConvertConfig(progress=False, images=False, overwrite=True))


def test_the_real_sample_without_images_converts_its_text_data(fourseasons_sample: Path, tmp_path: Path) -> None:
    with pytest.raises(ConvertError, match="none of .* frames has readable images"):
        convert_recording(fourseasons_sample / REC, fourseasons_sample / "calibration", tmp_path / "a",
                          ConvertConfig(progress=False, duration_s=1.0))
    assert not (tmp_path / "a").exists()
    report = convert_recording(fourseasons_sample / REC, fourseasons_sample / "calibration", tmp_path / "b",
                               ConvertConfig(progress=False, images=False))
    assert report.counts["/slam/odometry"] == 10026
    assert report.counts["/ground_truth/pose"] == 2874
    assert report.counts["/gnss/fix"] > 3000


def test_a_synthetic_recording_converts_and_reads_back_matching_its_inputs(synthetic_tiny: dict) -> None:
    from cyberloc_ros.datasets.synth import true_poses

    name = synthetic_tiny["query"]
    rec = read_recording(synthetic_tiny["scene_dir"] / name, synthetic_tiny["scene_dir"] / "calibration")
    msgs, types, custom = _read_rosbags(synthetic_tiny["bags"][name])
    assert set(types) >= {"/cam0/image_rect", "/cam1/image_rect", "/cam0/camera_info", "/cam1/camera_info",
                          "/slam/odometry", "/ground_truth/pose", "/gnss/fix"}
    # Counts and stamps: one image pair per frame, odometry per VIO pose, ground truth per keyframe.
    assert [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for _, m in msgs["/cam0/image_rect"]] == \
        rec.frame_ns.tolist()
    assert len(msgs["/slam/odometry"]) == len(rec.vio) and len(msgs["/ground_truth/pose"]) == len(rec.ground_truth)
    # CameraInfo: K and the baseline term of the right camera's P.
    info1 = msgs["/cam1/camera_info"][0][1]
    np.testing.assert_allclose(info1.k.reshape(3, 3), rec.rig.cam1.K)
    assert -info1.p[3] / info1.p[0] == pytest.approx(0.3004961618953472)
    # Odometry is metric: the VIO step lengths equal the true ones within the simulated drift.
    odo = np.array([[m.pose.pose.position.x, m.pose.pose.position.y, m.pose.pose.position.z]
                    for _, m in msgs["/slam/odometry"]])
    truth = true_poses(synthetic_tiny["scene"], name)
    true_xyz = np.array([truth[int(m.header.stamp.sec * 10**9 + m.header.stamp.nanosec)][:3, 3]
                         for _, m in msgs["/slam/odometry"]])
    steps, true_steps = np.linalg.norm(np.diff(odo, axis=0), axis=1), np.linalg.norm(np.diff(true_xyz, axis=0), axis=1)
    assert abs(steps.sum() / true_steps.sum() - 1.0) < 0.03
    # Ground truth in the bag's ENU map frame equals the renderer's true pose (through the anchors).
    anchor = GeodeticAnchor.from_dict(json.loads(custom[ANCHOR_KEY]))
    map_from_scene = anchor.map_from_other(synthetic_tiny["scene"].anchor)
    for _, msg in msgs["/ground_truth/pose"]:
        ns = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
        q, t = msg.pose.orientation, msg.pose.position
        got = transform_from_tq([t.x, t.y, t.z], [q.x, q.y, q.z, q.w])
        np.testing.assert_allclose(got, map_from_scene @ truth[ns], atol=1e-5)


def _raw_by_topic(bag: Path) -> dict[str, list[tuple[int, bytes]]]:
    from cyberloc_ros.bagio import iter_raw_messages

    out: dict[str, list[tuple[int, bytes]]] = {}
    for m in iter_raw_messages(bag):
        out.setdefault(m.topic, []).append((m.log_time_ns, m.data))
    return out


def test_a_recording_without_gnss_converts_its_sensors_without_ground_truth_or_anchor(mini: Path,
                                                                                       tmp_path: Path) -> None:
    blind = make_blind_recording(mini, tmp_path / "blind" / REC)
    calib = mini.parent / "calibration"
    report = convert_recording(blind, calib, tmp_path / "blind_bag", ConvertConfig(progress=False))
    convert_recording(mini, calib, tmp_path / "gnss_bag", ConvertConfig(progress=False))
    assert report.anchor is None and report.to_dict()["anchor"] is None
    assert any("no /ground_truth/pose" in n for n in report.notes) and any("no geodetic anchor" in n
                                                                             for n in report.notes)
    msgs, types, custom = _read_rosbags(tmp_path / "blind_bag")
    assert set(types) == {"/cam0/image_rect", "/cam1/image_rect", "/cam0/camera_info", "/cam1/camera_info",
                          "/slam/odometry"}
    assert ANCHOR_KEY not in custom and ECEF_FROM_ODOM_KEY not in custom
    geo = json.loads(custom[GEOREFERENCE_KEY])
    assert geo["geodetic_anchor"] is None and geo["ground_truth_poses"] == 0 and geo["ecef_from_odom"] is False
    assert geo["gnss"] == {"gnss_poses": 0, "nmea_fixes": 0, "transformations_tie_to_ecef": False,
                           "transformations_absent_blocks": []}
    # Every sensor message is byte for byte the one of the same recording with its GNSS.
    blind_raw, gnss_raw = _raw_by_topic(tmp_path / "blind_bag"), _raw_by_topic(tmp_path / "gnss_bag")
    assert set(gnss_raw) - set(blind_raw) == {"/ground_truth/pose", "/gnss/fix"}
    for topic, messages in blind_raw.items():
        assert messages == gnss_raw[topic], topic
    assert len(blind_raw["/cam0/image_rect"]) == N_FRAMES
    # The GNSS bag records where its anchor came from.
    gnss_geo = json.loads(_read_rosbags(tmp_path / "gnss_bag")[2][GEOREFERENCE_KEY])
    assert gnss_geo["geodetic_anchor"] == "recording" and gnss_geo["ecef_from_odom"] is True
    assert gnss_geo["ground_truth_poses"] == len(read_recording(mini, calib).ground_truth) > 0


def test_a_recording_without_gnss_takes_a_given_anchor_and_still_has_no_ground_truth(mini: Path,
                                                                                     tmp_path: Path) -> None:
    blind = make_blind_recording(mini, tmp_path / "blind" / REC)
    given = GeodeticAnchor(lat_deg=48.19, lon_deg=11.6, height_m=520.0)
    report = convert_recording(blind, mini.parent / "calibration", tmp_path / "bag",
                               ConvertConfig(progress=False, anchor=given))
    msgs, types, custom = _read_rosbags(tmp_path / "bag")
    assert report.anchor == given == GeodeticAnchor.from_dict(json.loads(custom[ANCHOR_KEY]))
    assert "/ground_truth/pose" not in types and ECEF_FROM_ODOM_KEY not in custom
    assert json.loads(custom[GEOREFERENCE_KEY])["geodetic_anchor"] == "given"


def test_ground_truth_options_on_a_recording_without_gnss_are_refused_naming_gnss_poses(mini: Path,
                                                                                       tmp_path: Path) -> None:
    blind = make_blind_recording(mini, tmp_path / "blind" / REC)
    for cfg, flag in ((ConvertConfig(progress=False, keyframes_only=True), "--keyframes-only"),
                      (ConvertConfig(progress=False, interpolated_ground_truth=True), "--interpolated-ground-truth")):
        with pytest.raises(ConvertError, match=rf"GNSSPoses\.txt has no poses, so {flag} has nothing"):
            convert_recording(blind, mini.parent / "calibration", tmp_path / "bag", cfg)
        assert not (tmp_path / "bag").exists()


def test_the_cli_converts_a_blind_recording_and_bag_info_says_it_has_no_ground_truth(
        fourseasons_sample: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from cyberloc_ros.cli import main

    shutil.copytree(fourseasons_sample / "calibration", tmp_path / "calibration")
    blind = make_blind_recording(fourseasons_sample / REC, tmp_path / REC)
    assert main(["convert", str(blind), "--out", str(tmp_path / "bag"), "--no-images", "--quiet",
                 "--duration", "3"]) == 0
    out = capsys.readouterr().out
    assert "anchor none (no GNSS)" in out and "/ground_truth/pose" not in out.split("note:")[0]
    assert main(["bag-info", str(tmp_path / "bag")]) == 0
    info = capsys.readouterr().out
    assert "Ground truth:      no ground truth" in info and "Geodetic anchor:   none" in info
    assert main(["bag-info", str(tmp_path / "bag"), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["ground_truth_poses"] == 0 and doc["geodetic_anchor"] is None
    assert doc["georeference"]["geodetic_anchor"] is None
    assert [t["name"] for t in doc["topics"]] == ["/slam/odometry"] and doc["topics"][0]["count"] > 80
    # --anchor still works, and the GNSS sample itself says how much ground truth it has
    assert main(["convert", str(blind), "--out", str(tmp_path / "anchored"), "--no-images", "--quiet",
                 "--duration", "3", "--anchor", "48.19,11.6,520"]) == 0
    assert '"lat_deg": 48.19' in capsys.readouterr().out
    assert main(["convert", str(fourseasons_sample / REC), "--calibration", str(tmp_path / "calibration"),
                 "--out", str(tmp_path / "gnss"), "--no-images", "--quiet", "--duration", "2"]) == 0
    capsys.readouterr()
    assert main(["bag-info", str(tmp_path / "gnss")]) == 0
    assert "poses on /ground_truth/pose" in capsys.readouterr().out


def test_a_ground_truth_only_folder_converts_without_images_calibration_or_odometry(
        fourseasons_sample: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from cyberloc_ros.cli import main

    folder = tmp_path / "query_ground_truth"
    folder.mkdir()
    for name in ("times.txt", "GNSSPoses.txt", "Transformations.txt"):
        shutil.copy(fourseasons_sample / REC / name, folder / name)
    window = {"progress": False, "images": False, "duration_s": 3.0}
    report = convert_recording(folder, None, tmp_path / "gt_bag", ConvertConfig(**window))
    assert list(report.counts) == ["/ground_truth/pose"] and report.counts["/ground_truth/pose"] >= 10
    assert report.anchor is not None
    assert any("no /slam/odometry" in n for n in report.notes)
    # the same poses as from the full recording
    full = convert_recording(fourseasons_sample / REC, fourseasons_sample / "calibration", tmp_path / "full_bag",
                             ConvertConfig(**window))
    assert full.anchor == report.anchor
    gt = _raw_by_topic(tmp_path / "gt_bag")["/ground_truth/pose"]
    assert gt == _raw_by_topic(tmp_path / "full_bag")["/ground_truth/pose"]
    # with images asked for, the missing calibration is the error
    assert main(["convert", str(folder), "--out", str(tmp_path / "with_images"), "--quiet"]) == 2
    assert "no calibration folder found" in capsys.readouterr().err
