"""CameraInfo bridge: the 4Seasons rectified rig, ROS' stereo P convention, validation."""
from __future__ import annotations

import numpy as np
import pytest

from cyberloc_ros.camera import PinholeCamera, StereoRig
from cyberloc_ros.geometry import make_transform, rotmat_from_quat_xyzw
from msg_bridges import (
    CameraInfoBridgeError,
    camera_info_to_pinhole,
    camera_infos_to_stereo_rig,
    msg_stamp_ns,
    pinhole_to_camera_info,
    stereo_rig_to_camera_infos,
)

STAMP_NS = 1_585_312_345_123_456_789


def test_pinhole_camera_info_round_trip_is_exact(types, fourseasons_cam) -> None:
    msg = pinhole_to_camera_info(fourseasons_cam, STAMP_NS, "cam0", types)
    assert camera_info_to_pinhole(msg) == fourseasons_cam
    assert msg.header.frame_id == "cam0" and msg_stamp_ns(msg.header) == STAMP_NS


def test_camera_info_is_plumb_bob_with_zero_d_identity_r_and_p_equal_to_k(types, fourseasons_cam) -> None:
    msg = pinhole_to_camera_info(fourseasons_cam, STAMP_NS, "cam0", types)
    assert (msg.width, msg.height, msg.distortion_model) == (800, 400, "plumb_bob")
    np.testing.assert_array_equal(np.asarray(msg.d), np.zeros(5))
    np.testing.assert_array_equal(np.asarray(msg.k).reshape(3, 3), fourseasons_cam.K)
    np.testing.assert_array_equal(np.asarray(msg.r).reshape(3, 3), np.eye(3))
    p = np.asarray(msg.p).reshape(3, 4)
    np.testing.assert_array_equal(p[:, :3], fourseasons_cam.K)
    np.testing.assert_array_equal(p[:, 3], 0.0)
    assert (msg.binning_x, msg.binning_y, msg.roi.width, msg.roi.height, msg.roi.do_rectify) == (0, 0, 0, 0, False)


def test_stereo_infos_put_tx_equal_minus_fx_times_baseline_in_the_right_camera(types, fourseasons_rig) -> None:
    info0, info1 = stereo_rig_to_camera_infos(fourseasons_rig, STAMP_NS, types=types)
    p0, p1 = np.asarray(info0.p).reshape(3, 4), np.asarray(info1.p).reshape(3, 4)
    assert (info0.header.frame_id, info1.header.frame_id) == ("cam0", "cam1")
    np.testing.assert_array_equal(p0[:, 3], 0.0)
    np.testing.assert_allclose(p1[0, 3], -501.4757919305817 * 0.3004961618953472, rtol=1e-15)
    assert p1[0, 3] < 0 and p1[1, 3] == 0.0 and p1[2, 3] == 0.0


def test_stereo_rig_round_trips_through_camera_infos(types, fourseasons_rig) -> None:
    info0, info1 = stereo_rig_to_camera_infos(fourseasons_rig, STAMP_NS, ("left", "right"), types)
    assert (info0.header.frame_id, info1.header.frame_id) == ("left", "right")
    rig = camera_infos_to_stereo_rig(info0, info1)
    assert rig.cam0 == fourseasons_rig.cam0 and rig.cam1 == fourseasons_rig.cam1
    np.testing.assert_allclose(rig.cam1_from_cam0, fourseasons_rig.cam1_from_cam0, rtol=0, atol=1e-15)
    np.testing.assert_allclose(rig.baseline_m, 0.3004961618953472, rtol=1e-15)
    assert rig.cam1_from_cam0[0, 3] < 0  # cam0's centre lies at -B along cam1's x: cam1 is on the right


def test_a_vertical_baseline_round_trips_through_ty(types, fourseasons_cam) -> None:
    cam1_from_cam0 = make_transform(np.eye(3), [0.0, -0.12, 0.0])
    rig = StereoRig(cam0=fourseasons_cam, cam1=fourseasons_cam, cam1_from_cam0=cam1_from_cam0)
    info0, info1 = stereo_rig_to_camera_infos(rig, 0, types=types)
    np.testing.assert_allclose(np.asarray(info1.p)[7], -fourseasons_cam.fy * 0.12, rtol=1e-15)
    np.testing.assert_allclose(camera_infos_to_stereo_rig(info0, info1).cam1_from_cam0, cam1_from_cam0, atol=1e-15)


def _info(types, cam: PinholeCamera, **changes):
    msg = pinhole_to_camera_info(cam, 0, "cam0", types)
    for name, value in changes.items():
        setattr(msg, name, value)
    return msg


def _k(fx=500.0, fy=500.0, cx=400.0, cy=200.0, skew=0.0) -> np.ndarray:
    return np.array([fx, skew, cx, 0.0, fy, cy, 0.0, 0.0, 1.0])


@pytest.mark.parametrize(("changes", "match"), [
    ({"k": _k(fx=0.0)}, r"fx=0.0, fy=500.0; focal lengths must be positive"),
    ({"k": _k(fy=-1.0)}, r"focal lengths must be positive"),
    ({"k": np.zeros(9)}, r"focal lengths must be positive \(an all-zero K means the camera is uncalibrated\)"),
    ({"k": _k(cx=np.nan)}, r"field k = .* must be 9 finite values"),
    ({"k": _k(fx=np.inf)}, r"field k = .* must be 9 finite values"),
    ({"k": _k(skew=0.5)}, r"has no skew"),
    ({"width": 0}, r"image size 0x400"),
    ({"height": 0}, r"image size 800x0"),
])
def test_invalid_intrinsics_or_sizes_are_rejected(types, fourseasons_cam, changes, match) -> None:
    with pytest.raises(CameraInfoBridgeError, match=r"CameraInfo \(frame 'cam0'\).*" + match):
        camera_info_to_pinhole(_info(types, fourseasons_cam, **changes))


def test_a_camera_info_with_distortion_is_rejected_since_pinhole_cameras_are_rectified(types, fourseasons_cam):
    from msg_bridges.types import float64_sequence

    msg = _info(types, fourseasons_cam, d=float64_sequence(types, [0.1, 0.0, 0.0, 0.0, 0.0]))
    with pytest.raises(CameraInfoBridgeError, match=r"distortion D = \[0.1, .*rectified image"):
        camera_info_to_pinhole(msg)


def test_empty_distortion_is_accepted(types, fourseasons_cam) -> None:
    from msg_bridges.types import float64_sequence

    msg = _info(types, fourseasons_cam, d=float64_sequence(types, []))
    assert camera_info_to_pinhole(msg) == fourseasons_cam


def test_binning_is_rejected(types, fourseasons_cam) -> None:
    with pytest.raises(CameraInfoBridgeError, match=r"binning \(2, 2\)"):
        camera_info_to_pinhole(_info(types, fourseasons_cam, binning_x=2, binning_y=2))


def test_stereo_rig_with_a_rotation_is_rejected_as_not_rectified(types, fourseasons_cam) -> None:
    s = np.sin(0.005)
    rotated = make_transform(rotmat_from_quat_xyzw([0.0, s, 0.0, np.sqrt(1 - s * s)]), [-0.3, 0.0, 0.0])
    rig = StereoRig(cam0=fourseasons_cam, cam1=fourseasons_cam, cam1_from_cam0=rotated)
    with pytest.raises(CameraInfoBridgeError, match=r"is not rectified"):
        stereo_rig_to_camera_infos(rig, 0, types=types)


def test_swapped_camera_infos_are_rejected_since_info0_must_be_the_reference(types, fourseasons_rig) -> None:
    info0, info1 = stereo_rig_to_camera_infos(fourseasons_rig, 0, types=types)
    with pytest.raises(CameraInfoBridgeError, match=r"frame 'cam1'.*info0 must be the reference"):
        camera_infos_to_stereo_rig(info1, info0)


def test_non_finite_tx_is_rejected(types, fourseasons_cam) -> None:
    with pytest.raises(CameraInfoBridgeError, match=r"tx=nan"):
        pinhole_to_camera_info(fourseasons_cam, 0, "cam0", types, tx=float("nan"))
