"""Camera models of the core: rectified pinhole cameras and a rectified stereo rig."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cyberloc_ros.geometry import check_transform

__all__ = ["CameraError", "PinholeCamera", "StereoRig"]


class CameraError(ValueError):
    """A camera model that is malformed (non-positive size or focal length, bad extrinsic)."""


@dataclass(frozen=True, kw_only=True)
class PinholeCamera:
    """A rectified pinhole camera (no distortion): image size in pixels and intrinsics."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        vals = [self.fx, self.fy, self.cx, self.cy]
        if self.width <= 0 or self.height <= 0 or not np.all(np.isfinite(vals)) or self.fx <= 0 or self.fy <= 0:
            raise CameraError(f"invalid pinhole camera {self}: size and focal lengths must be positive, finite")

    @property
    def K(self) -> np.ndarray:  # noqa: N802 - the standard name
        """3x3 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @classmethod
    def from_K(cls, K: np.ndarray, width: int, height: int) -> "PinholeCamera":  # noqa: N803
        """Camera from a 3x3 intrinsic matrix and an image size."""
        k = np.asarray(K, dtype=np.float64).reshape(3, 3)
        return cls(width=int(width), height=int(height), fx=float(k[0, 0]), fy=float(k[1, 1]),
                   cx=float(k[0, 2]), cy=float(k[1, 2]))

    def project(self, points_in_cam: np.ndarray) -> np.ndarray:
        """Project (N, 3) points in the camera frame to (N, 2) pixels (no visibility check)."""
        p = np.asarray(points_in_cam, dtype=np.float64)
        return np.stack([self.fx * p[:, 0] / p[:, 2] + self.cx, self.fy * p[:, 1] / p[:, 2] + self.cy], axis=1)


@dataclass(frozen=True, kw_only=True)
class StereoRig:
    """A rectified stereo pair: cam1_from_cam0 maps points from cam0 into cam1 (4x4)."""

    cam0: PinholeCamera
    cam1: PinholeCamera
    cam1_from_cam0: np.ndarray = field(repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "cam1_from_cam0", check_transform(self.cam1_from_cam0, "cam1_from_cam0"))

    @property
    def baseline_m(self) -> float:
        """Distance between the two optical centres (m)."""
        return float(np.linalg.norm(self.cam1_from_cam0[:3, 3]))

    def __eq__(self, other: object) -> bool:
        return (isinstance(other, StereoRig) and self.cam0 == other.cam0 and self.cam1 == other.cam1
                and np.array_equal(self.cam1_from_cam0, other.cam1_from_cam0))

    __hash__ = None  # type: ignore[assignment]
