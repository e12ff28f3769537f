"""sensor_msgs/CameraInfo <-> the core's rectified PinholeCamera and StereoRig."""
from __future__ import annotations

from typing import Any

import numpy as np

from cyberloc_ros.camera import CameraError, PinholeCamera, StereoRig
from cyberloc_ros.geometry import make_transform
from msg_bridges.errors import CameraInfoBridgeError
from msg_bridges.image import MAX_IMAGE_PIXELS, MAX_IMAGE_SIDE
from msg_bridges.time import make_header
from msg_bridges.types import MessageTypes, float64_sequence, resolve_types

__all__ = [
    "camera_info_to_pinhole",
    "camera_infos_to_stereo_rig",
    "pinhole_to_camera_info",
    "stereo_rig_to_camera_infos",
]

RECTIFIED_TOL = 1e-9


def _matrix(msg: Any, field: str, shape: tuple[int, int]) -> np.ndarray:
    """A finite float64 matrix field (k, r or p) of a CameraInfo."""
    m = np.asarray(getattr(msg, field), dtype=np.float64)
    if m.size != shape[0] * shape[1] or not np.all(np.isfinite(m)):
        raise CameraInfoBridgeError(
            f"CameraInfo (frame {msg.header.frame_id!r}) field {field} = {m.tolist()} must be "
            f"{shape[0] * shape[1]} finite values; fix the calibration the driver publishes")
    return m.reshape(shape)


def camera_info_to_pinhole(msg: Any) -> PinholeCamera:
    """PinholeCamera of a CameraInfo describing a rectified (distortion-free) image, from K."""
    frame = msg.header.frame_id
    width, height = int(msg.width), int(msg.height)
    k = _matrix(msg, "k", (3, 3))
    d = np.asarray(msg.d, dtype=np.float64)
    if width <= 0 or height <= 0:
        raise CameraInfoBridgeError(
            f"CameraInfo (frame {frame!r}) has image size {width}x{height}; the driver must publish "
            f"a calibrated camera (width and height > 0)")
    if width > MAX_IMAGE_SIDE or height > MAX_IMAGE_SIDE or width * height > MAX_IMAGE_PIXELS:
        raise CameraInfoBridgeError(
            f"CameraInfo (frame {frame!r}) has image size {width}x{height}, above the graph's cap of "
            f"{MAX_IMAGE_PIXELS} pixels (side {MAX_IMAGE_SIDE})", reason="too_large")
    if k[0, 0] <= 0 or k[1, 1] <= 0:
        raise CameraInfoBridgeError(
            f"CameraInfo (frame {frame!r}) has fx={k[0, 0]}, fy={k[1, 1]}; focal lengths must be "
            f"positive (an all-zero K means the camera is uncalibrated)")
    if np.abs(k[[0, 1, 2, 2, 2], [1, 0, 0, 1, 2]] - [0, 0, 0, 0, 1]).max() > RECTIFIED_TOL:
        raise CameraInfoBridgeError(
            f"CameraInfo (frame {frame!r}) K = {k.tolist()} is not [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]; "
            f"a PinholeCamera has no skew")
    if np.any(d != 0):  # NaN counts as distortion too
        raise CameraInfoBridgeError(
            f"CameraInfo (frame {frame!r}) has distortion D = {d.tolist()}; PinholeCamera is "
            f"distortion-free: subscribe to the rectified image and its CameraInfo instead")
    roi = msg.roi
    roi_box = (roi.x_offset, roi.y_offset, roi.width, roi.height)
    if max(int(msg.binning_x), int(msg.binning_y)) > 1 or roi_box not in ((0, 0, 0, 0), (0, 0, width, height)):
        raise CameraInfoBridgeError(
            f"CameraInfo (frame {frame!r}) uses binning ({msg.binning_x}, {msg.binning_y}) or ROI {roi}; "
            f"apply them to K and the size before converting (not supported here)")
    try:
        return PinholeCamera.from_K(k, width, height)
    except CameraError as e:
        raise CameraInfoBridgeError(f"CameraInfo (frame {frame!r}): {e}") from e


def pinhole_to_camera_info(cam: PinholeCamera, stamp_ns: int, frame_id: str,
                           types: MessageTypes | None = None, *, tx: float = 0.0,
                           ty: float = 0.0) -> Any:
    """CameraInfo of a rectified camera: plumb_bob, D = 0, R = I, P = [K | (tx, ty, 0)]."""
    if not np.all(np.isfinite([tx, ty])):
        raise CameraInfoBridgeError(f"cannot publish {cam} with tx={tx}, ty={ty}: P's translation must be finite")
    t = resolve_types(types)
    p = np.zeros((3, 4))
    p[:, :3] = cam.K
    p[:2, 3] = (tx, ty)
    return t.CameraInfo(
        header=make_header(stamp_ns, frame_id, t), height=int(cam.height), width=int(cam.width),
        distortion_model="plumb_bob", d=float64_sequence(t, np.zeros(5)), k=cam.K.reshape(9),
        r=np.eye(3).reshape(9), p=p.reshape(12), binning_x=0, binning_y=0,
        roi=t.RegionOfInterest(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))


def stereo_rig_to_camera_infos(rig: StereoRig, stamp_ns: int,
                               frame_ids: tuple[str, str] = ("cam0", "cam1"),
                               types: MessageTypes | None = None) -> tuple[Any, Any]:
    """(info0, info1) of a rectified rig; info1's P carries Tx = fx1 * t_x (= -fx1 * B for cam1 on the right)."""
    r, t_cam1_cam0 = rig.cam1_from_cam0[:3, :3], rig.cam1_from_cam0[:3, 3]
    if np.abs(r - np.eye(3)).max() > RECTIFIED_TOL or abs(t_cam1_cam0[2]) > RECTIFIED_TOL:
        raise CameraInfoBridgeError(
            f"stereo rig cam1_from_cam0 = {rig.cam1_from_cam0.tolist()} is not rectified (rotation must be "
            f"identity and the baseline in the image plane); rectify the rig before publishing it")
    info0 = pinhole_to_camera_info(rig.cam0, stamp_ns, frame_ids[0], types)
    info1 = pinhole_to_camera_info(rig.cam1, stamp_ns, frame_ids[1], types,
                                   tx=rig.cam1.fx * float(t_cam1_cam0[0]), ty=rig.cam1.fy * float(t_cam1_cam0[1]))
    return info0, info1


def camera_infos_to_stereo_rig(info0: Any, info1: Any) -> StereoRig:
    """StereoRig of a rectified pair's CameraInfos: cam1_from_cam0 = (I, (P1[0,3]/fx1, P1[1,3]/fy1, 0))."""
    cam0, cam1 = camera_info_to_pinhole(info0), camera_info_to_pinhole(info1)
    p0, p1 = _matrix(info0, "p", (3, 4)), _matrix(info1, "p", (3, 4))
    if np.abs(p0[:, 3]).max() > 0:
        raise CameraInfoBridgeError(
            f"CameraInfo (frame {info0.header.frame_id!r}) P[:, 3] = {p0[:, 3].tolist()} is not zero; "
            f"info0 must be the reference (left) camera of the pair")
    if p1[0, 0] <= 0 or p1[1, 1] <= 0 or p1[2, 3] != 0:
        raise CameraInfoBridgeError(
            f"CameraInfo (frame {info1.header.frame_id!r}) P = {p1.tolist()} is not a rectified "
            f"projection [fx' 0 cx' Tx; 0 fy' cy' Ty; 0 0 1 0]")
    translation = (p1[0, 3] / p1[0, 0], p1[1, 3] / p1[1, 1], 0.0)
    return StereoRig(cam0=cam0, cam1=cam1, cam1_from_cam0=make_transform(np.eye(3), translation))
