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
    """A ROS message or a core record that cannot be converted faithfully.

    ``reason`` is a short machine-readable category of the problem (``"stamp"``, ``"encoding"``,
    ``"layout"``, ``"too_large"``, ...): nodes count dropped messages under it on /diagnostics.
    """

    default_reason = "invalid"

    def __init__(self, message: str, *, reason: str | None = None) -> None:
        super().__init__(message)
        self.reason = reason or self.default_reason


class TimeBridgeError(BridgeError):
    """A stamp that is negative, not an integer, or outside the int32-seconds range of ROS time."""

    default_reason = "stamp"


class ImageBridgeError(BridgeError):
    """An Image with an unsupported encoding, an inconsistent size or step, or a bad array."""


class CameraInfoBridgeError(BridgeError):
    """A CameraInfo or camera model that does not describe a valid rectified pinhole camera."""


class PoseBridgeError(BridgeError):
    """A pose, transform, twist or covariance with non-finite, non-unit or non-rigid values."""

    default_reason = "pose"


class PointCloudBridgeError(BridgeError):
    """A PointCloud2 or structured table with unsupported fields or an inconsistent layout."""

    default_reason = "layout"
