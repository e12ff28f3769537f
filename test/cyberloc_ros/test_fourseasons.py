"""The 4Seasons reader on the real shared sample, and its error paths."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from blindtools import identity_gnss_transforms, make_blind_recording
from cyberloc_ros.datasets.fourseasons import (
    GNSS_BLOCKS,
    FourSeasonsError,
    read_calibration,
    read_recording,
)
from cyberloc_ros.geometry import GeodeticAnchor, invert_transform, transform_points

REC = "recording_2020-10-07_14-47-51"


@pytest.fixture(scope="module")
def sample(fourseasons_sample: Path):
    return read_recording(fourseasons_sample / REC, fourseasons_sample / "calibration")


def _copy_recording(fourseasons_sample: Path, tmp_path: Path) -> Path:
    dst = tmp_path / REC
    shutil.copytree(fourseasons_sample / REC, dst)
    shutil.copytree(fourseasons_sample / "calibration", tmp_path / "calibration")
    return dst


def test_reader_parses_every_real_text_file_of_the_sample(sample) -> None:
    assert len(sample.frame_ns) == 10030
    assert len(sample.ground_truth) == 2874
    assert len(sample.vio) >= 10000
    assert sample.ground_truth.frame_ns[0] == 1602074877390449152
    assert np.all(np.diff(sample.frame_ns) > 0)
    assert sample.transformations.gnss_scale == pytest.approx(0.962356)
    assert sample.imu is None  # imu.txt is absent in the sample
    assert len(sample.gnss_fixes) > 3000
    assert sample.nmea_skipped_lines >= 1  # the real file starts mid-sentence
    r = sample.ground_truth.world_from_cam0[:, :3, :3]
    np.testing.assert_allclose(np.einsum("nij,nkj->nik", r, r), np.broadcast_to(np.eye(3), r.shape), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-9)


def test_ground_truth_is_metric_scale_times_file_translation(sample, fourseasons_sample: Path) -> None:
    first = (fourseasons_sample / REC / "GNSSPoses.txt").read_text().splitlines()[1].split(",")
    t_file = np.array([float(v) for v in first[1:4]])
    np.testing.assert_allclose(sample.ground_truth.world_from_cam0[0, :3, 3], 0.962356 * t_file, atol=1e-12)


def test_vio_poses_are_matched_to_frames_and_agree_with_ground_truth_locally(sample) -> None:
    frames = set(sample.frame_ns.tolist())
    assert set(sample.vio.frame_ns.tolist()) <= frames
    idx = sample.vio.index()
    gt = sample.ground_truth
    ks = [i for i, ns in enumerate(gt.frame_ns) if int(ns) in idx]
    p_gt = gt.world_from_cam0[ks, :3, 3]
    p_vio = np.stack([sample.vio.world_from_cam0[idx[int(gt.frame_ns[i])], :3, 3] for i in ks])
    # Same frame and same (metric after scaling) units: starts together, equal step lengths.
    assert np.linalg.norm(p_gt[0] - p_vio[0]) < 0.5
    ratio = np.linalg.norm(np.diff(p_vio, axis=0), axis=1) / np.maximum(np.linalg.norm(np.diff(p_gt, axis=0), axis=1), 1e-3)
    assert abs(np.median(ratio) - 1.0) < 0.02


def test_calibration_gives_the_rectified_stereo_rig(fourseasons_sample: Path) -> None:
    rig = read_calibration(fourseasons_sample / "calibration")
    assert (rig.cam0.width, rig.cam0.height) == (800, 400)
    assert rig.cam0.fx == pytest.approx(501.4757919305817)
    assert rig.cam0.cx == pytest.approx(421.7953735163109)
    assert rig.baseline_m == pytest.approx(0.3004961618953472)
    assert rig.cam1_from_cam0[0, 3] == pytest.approx(-0.3004961618953472)


def test_ecef_chain_agrees_with_the_septentrio_fixes(sample) -> None:
    fixes = sample.gnss_fixes
    t_fix = np.array([f.stamp_ns for f in fixes], dtype=np.float64)
    e_fix = np.stack([f.ecef for f in fixes])
    gt = sample.ground_truth
    e_gt = transform_points(sample.ecef_from_world, gt.world_from_cam0[:, :3, 3])
    t_gt = gt.frame_ns.astype(np.float64)
    inside = (t_gt > t_fix[0]) & (t_gt < t_fix[-1])
    interp = np.stack([np.interp(t_gt[inside], t_fix, e_fix[:, k]) for k in range(3)], axis=1)
    err = np.linalg.norm(interp - e_gt[inside], axis=1)
    assert inside.sum() > 2000
    # The antenna sits ~0.24 m from cam0: the chain is right to well under half a metre.
    assert np.median(err) < 0.4
    assert abs(np.median(err) - 0.24) < 0.1


def test_map_frame_is_enu_at_the_anchor_and_gravity_aligned(sample) -> None:
    anchor = sample.default_anchor()
    map_from_world = sample.map_from_world(anchor)
    p_map = transform_points(map_from_world, sample.ground_truth.world_from_cam0[:, :3, 3])
    np.testing.assert_allclose(p_map[0], 0.0, atol=1e-6)
    # A drive through a neighbourhood: kilometres of horizontal motion, tens of metres vertical.
    assert np.ptp(p_map[:, 2]) < 50 and np.ptp(p_map[:, :2], axis=0).max() > 200


def test_maps_with_different_anchors_align_exactly(sample) -> None:
    a = sample.default_anchor()
    b = GeodeticAnchor(lat_deg=a.lat_deg + 0.01, lon_deg=a.lon_deg - 0.02, height_m=a.height_m + 3.0)
    pts = sample.ground_truth.world_from_cam0[:50, :3, 3]
    in_a = transform_points(sample.map_from_world(a), pts)
    in_b = transform_points(sample.map_from_world(b), pts)
    np.testing.assert_allclose(transform_points(a.map_from_other(b), in_b), in_a, atol=1e-6)
    np.testing.assert_allclose(a.map_from_other(b) @ b.map_from_other(a), np.eye(4), atol=1e-9)


def test_interpolated_ground_truth_keeps_keyframes_and_is_continuous(sample) -> None:
    poses, interpolated = sample.ground_truth_all_frames()
    assert len(poses) > 10000 and interpolated.sum() > 7000
    idx = poses.index()
    gt = sample.ground_truth
    for i in range(0, 2874, 287):
        ns = int(gt.frame_ns[i])
        if ns in idx:
            np.testing.assert_allclose(poses.world_from_cam0[idx[ns]], gt.world_from_cam0[i], atol=1e-12)
    steps = np.linalg.norm(np.diff(poses.world_from_cam0[:, :3, 3], axis=0), axis=1)
    assert steps.max() < 3.0  # < 3 m between consecutive 30 Hz frames: no jumps


def test_placeholder_pngs_of_the_sample_are_rejected_by_name(sample) -> None:
    ns = int(sample.ground_truth.frame_ns[0])
    with pytest.raises(FourSeasonsError, match=rf"{ns}\.png: 1-byte file is a placeholder"):
        sample.load_image("cam0", ns)
    with pytest.raises(FourSeasonsError, match="image file is missing"):
        sample.load_image("cam1", int(sample.frame_ns[0]))


def test_corrupt_and_wrong_size_images_are_rejected(sample, tmp_path: Path) -> None:
    import cv2

    from cyberloc_ros.datasets.fourseasons import load_mono8_png

    bad = tmp_path / "bad.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(200))
    with pytest.raises(FourSeasonsError, match="corrupt image"):
        load_mono8_png(bad, (400, 800))
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.zeros((10, 20), np.uint8))
    with pytest.raises(FourSeasonsError, match="image is 20x10, expected 800x400"):
        load_mono8_png(small, (400, 800))
    rgb = tmp_path / "rgb.png"
    cv2.imwrite(str(rgb), np.zeros((400, 800, 3), np.uint8))
    with pytest.raises(FourSeasonsError, match="expected mono8"):
        load_mono8_png(rgb, (400, 800))


@pytest.mark.parametrize(
    ("filename", "line_index", "replacement", "message"),
    [
        ("times.txt", 5, "1602074877390449152 abc 0.2", r"times\.txt:6: not a number"),
        ("times.txt", 3, "1602074877357449216 1602074877.35 0.2", r"times\.txt:4: stamp .* not after"),
        ("GNSSPoses.txt", 2, "1602074877423449344,1,2,3", r"GNSSPoses\.txt:3: expected 'ns, tx"),
        ("GNSSPoses.txt", 2, "1602074877423449344,1,2,3,nan,0,0,1,0.962356,2", r"GNSSPoses\.txt:3: non-finite"),
        ("GNSSPoses.txt", 1, "1602074877390449152,1,2,3,0,0,0,0,0.962356,2", r"GNSSPoses\.txt:2: bad pose .*zero norm"),
        ("result.txt", 0, "1602074877.39045 1 2 3", r"result\.txt:1: expected 8 values"),
        ("Transformations.txt", 1, "0,0,0,0,0,0", r"Transformations\.txt:2: expected 7 values"),
    ],
)
def test_malformed_lines_raise_naming_file_and_line(fourseasons_sample: Path, tmp_path: Path, filename: str,
                                                    line_index: int, replacement: str, message: str) -> None:
    rec = _copy_recording(fourseasons_sample, tmp_path)
    lines = (rec / filename).read_text().splitlines()
    lines[line_index] = replacement
    (rec / filename).write_text("\n".join(lines) + "\n")
    with pytest.raises(FourSeasonsError, match=message):
        read_recording(rec, tmp_path / "calibration")


@pytest.mark.parametrize("filename", ["times.txt", "GNSSPoses.txt", "result.txt", "Transformations.txt"])
def test_missing_required_files_are_named(fourseasons_sample: Path, tmp_path: Path, filename: str) -> None:
    rec = _copy_recording(fourseasons_sample, tmp_path)
    (rec / filename).unlink()
    with pytest.raises(FourSeasonsError, match=rf"{filename}: file is missing"):
        read_recording(rec, tmp_path / "calibration")


def test_a_query_without_ground_truth_reads_with_zero_keyframes(fourseasons_sample: Path, tmp_path: Path) -> None:
    rec = _copy_recording(fourseasons_sample, tmp_path)
    header = (rec / "GNSSPoses.txt").read_text().splitlines()[0]
    (rec / "GNSSPoses.txt").write_text(header + "\n")
    r = read_recording(rec, tmp_path / "calibration")
    assert len(r.ground_truth) == 0 and len(r.vio) > 10000
    anchor = r.default_anchor()  # still tied to the globe through Transformations.txt
    assert abs(anchor.lat_deg - 48.19) < 0.1


def test_imu_file_is_parsed_when_present(fourseasons_sample: Path, tmp_path: Path) -> None:
    rec = _copy_recording(fourseasons_sample, tmp_path)
    (rec / "imu.txt").write_text("# timestamp gx gy gz ax ay az\n"
                                 "1602074877390449152 0.1 0.2 0.3 0.0 9.81 0.0\n"
                                 "1602074877395449152 0.1 0.2 0.3 0.0 9.80 0.1\n")
    r = read_recording(rec, tmp_path / "calibration")
    assert r.imu is not None
    np.testing.assert_array_equal(r.imu.stamp_ns, [1602074877390449152, 1602074877395449152])
    np.testing.assert_allclose(r.imu.linear_acceleration[1], [0.0, 9.80, 0.1])
    (rec / "imu.txt").write_text("1602074877390449152 0.1 0.2\n")
    with pytest.raises(FourSeasonsError, match=r"imu\.txt:1"):
        read_recording(rec, tmp_path / "calibration")


def test_distorted_calibration_is_refused_with_a_pointer_to_the_rectified_files(fourseasons_sample: Path,
                                                                                 tmp_path: Path) -> None:
    calib = tmp_path / "calib"
    shutil.copytree(fourseasons_sample / "calibration", calib)
    shutil.copy(calib / "calib_0.txt", calib / "undistorted_calib_0.txt")
    with pytest.raises(FourSeasonsError, match="undistorted_calib"):
        read_calibration(calib)


def test_world_to_map_transform_is_rigid(sample) -> None:
    t = sample.map_from_world(sample.default_anchor())
    np.testing.assert_allclose(t[:3, :3] @ t[:3, :3].T, np.eye(3), atol=1e-9)
    np.testing.assert_allclose(invert_transform(t) @ t, np.eye(4), atol=1e-9)


def _blind_copy(fourseasons_sample: Path, tmp_path: Path) -> Path:
    shutil.copytree(fourseasons_sample / "calibration", tmp_path / "calibration")
    return make_blind_recording(fourseasons_sample / REC, tmp_path / REC)


def _drop_blocks(path: Path, names: tuple[str, ...]) -> None:
    """Remove the named '# name' blocks (header and value line) from a Transformations.txt."""
    lines, out, skip = path.read_text().splitlines(), [], False
    for line in lines:
        if line.startswith("#"):
            skip = line.lstrip("#").split(":")[0].strip() in names
        if not skip:
            out.append(line)
    path.write_text("\n".join(out) + "\n")


def test_a_recording_without_gnss_reads_with_no_ground_truth_no_tie_to_ecef_and_no_anchor(
        fourseasons_sample: Path, tmp_path: Path) -> None:
    rec = _blind_copy(fourseasons_sample, tmp_path)
    r = read_recording(rec, tmp_path / "calibration")
    assert len(r.ground_truth) == 0 and r.gnss_fixes == () and not r.has_ground_truth
    assert not r.ties_to_ecef and not r.has_gnss
    assert r.default_anchor() is None
    # the sensors are untouched: every VIO pose, metric with the file's scale
    full = read_recording(fourseasons_sample / REC, fourseasons_sample / "calibration")
    np.testing.assert_array_equal(r.vio.frame_ns, full.vio.frame_ns)
    np.testing.assert_array_equal(r.vio.world_from_cam0, full.vio.world_from_cam0)
    assert full.has_gnss and full.ties_to_ecef and full.has_ground_truth


def test_a_recording_without_gnss_may_omit_every_gnss_block(fourseasons_sample: Path, tmp_path: Path) -> None:
    rec = _blind_copy(fourseasons_sample, tmp_path)
    _drop_blocks(rec / "Transformations.txt", GNSS_BLOCKS)
    r = read_recording(rec, tmp_path / "calibration")
    assert r.transformations.absent == GNSS_BLOCKS and r.transformations.gnss_scale == 1.0
    assert not r.ties_to_ecef and r.default_anchor() is None
    first = [float(v) for v in (rec / "result.txt").read_text().splitlines()[0].split()]
    np.testing.assert_allclose(r.vio.world_from_cam0[0, :3, 3], first[1:4], atol=1e-12)  # scale 1: the VIO's units


def test_ground_truth_without_a_tie_to_ecef_is_refused_naming_transformations(fourseasons_sample: Path,
                                                                               tmp_path: Path) -> None:
    rec = _copy_recording(fourseasons_sample, tmp_path)
    tfile = rec / "Transformations.txt"
    real = tfile.read_text()
    tfile.write_text(identity_gnss_transforms(real))
    with pytest.raises(FourSeasonsError, match=r"Transformations\.txt: .* do not tie the recording to ECEF.*"
                                               r"GNSSPoses\.txt has 2874 poses.*blank GNSSPoses\.txt"):
        read_recording(rec, tmp_path / "calibration")
    tfile.write_text(real)
    _drop_blocks(tfile, ("transform_e_gpsw",))
    with pytest.raises(FourSeasonsError, match=r"Transformations\.txt: blocks \['transform_e_gpsw'\] are missing"):
        read_recording(rec, tmp_path / "calibration")
    tfile.write_text(real)
    _drop_blocks(tfile, ("TS_cam_imu",))  # not a GNSS block: required with or without GNSS
    with pytest.raises(FourSeasonsError, match=r"block '# TS_cam_imu' is missing"):
        read_recording(rec, tmp_path / "calibration")


@pytest.mark.parametrize("gnss", [True, False], ids=["with-gnss", "without-gnss"])
@pytest.mark.parametrize(
    ("block_line", "values", "message"),
    [
        (2, "0,0,0,nan,0,0,1", r"Transformations\.txt:2: non-finite value"),
        (8, "0,0,0,0,0,0.5,0.5", r"Transformations\.txt:8: bad pose .*norm 0\.707107, expected 1"),
        (14, "0,0,0,0,0,0,0", r"Transformations\.txt:14: bad pose .*zero norm"),
        (17, "nan", r"Transformations\.txt:17: non-finite value"),
    ],
    ids=["nan-translation", "non-unit-quaternion", "zero-quaternion", "nan-scale"],
)
def test_a_malformed_transformations_file_is_an_error_naming_file_and_line_with_or_without_gnss(
        fourseasons_sample: Path, tmp_path: Path, gnss: bool, block_line: int, values: str, message: str) -> None:
    rec = _copy_recording(fourseasons_sample, tmp_path) if gnss else _blind_copy(fourseasons_sample, tmp_path)
    tfile = rec / "Transformations.txt"
    lines = tfile.read_text().splitlines()
    assert lines[block_line - 2].startswith("#")  # the value line of a block
    lines[block_line - 1] = values
    tfile.write_text("\n".join(lines) + "\n")
    with pytest.raises(FourSeasonsError, match=message):
        read_recording(rec, tmp_path / "calibration")
