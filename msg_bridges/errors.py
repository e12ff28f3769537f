"""Exceptions of the message bridges: one base class, one subclass per message family."""
from __future__ import annotations

__all__ = [
    "BridgeError",
    "CameraInfoBridgeError",
    "ImageBridgeError",
    "PointCloudBridgeError",
    "PoseBridgeError",
    "TimeBridgeError",
]


class BridgeError(ValueError):
    """A ROS message or a core record that cannot be converted faithfully."""


class TimeBridgeError(BridgeError):
    """A stamp that is negative, not an integer, or outside the int32-seconds range of ROS time."""


class ImageBridgeError(BridgeError):
    """An Image with an unsupported encoding, an inconsistent size or step, or a bad array."""


class CameraInfoBridgeError(BridgeError):
    """A CameraInfo or camera model that does not describe a valid rectified pinhole camera."""


class PoseBridgeError(BridgeError):
    """A pose, transform, twist or covariance with non-finite, non-unit or non-rigid values."""


class PointCloudBridgeError(BridgeError):
    """A PointCloud2 or structured table with unsupported fields or an inconsistent layout."""
