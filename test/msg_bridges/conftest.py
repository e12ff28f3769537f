"""Fixtures of the bridge tests: every bridge runs against each message back end."""
from __future__ import annotations

import dataclasses
import functools
from typing import Any

import numpy as np
import pytest

from cyberloc_ros.camera import PinholeCamera, StereoRig
from msg_bridges.types import MessageTypes, rclpy_types, rosbags_types

BACKENDS = ("rclpy", "rclpy_checked", "rosbags")

# The real 4Seasons rectified stereo rig.
FOURSEASONS_FX = 501.4757919305817
FOURSEASONS_CX = 421.7953735163109
FOURSEASONS_CY = 167.65799492501083
FOURSEASONS_BASELINE_M = 0.3004961618953472


def checked_rclpy_types() -> MessageTypes:
    """rclpy classes that type-check every field (as with ROS_PYTHON_CHECK_FIELDS=1)."""
    base = rclpy_types()
    names = [f.name for f in dataclasses.fields(MessageTypes) if f.name != "kind"]
    return dataclasses.replace(base, **{n: functools.partial(getattr(base, n), check_fields=True) for n in names})


def types_of(backend: str) -> MessageTypes:
    """The MessageTypes of one back end name of BACKENDS."""
    return {"rclpy": rclpy_types, "rclpy_checked": checked_rclpy_types, "rosbags": rosbags_types}[backend]()


@pytest.fixture(scope="session", params=BACKENDS)
def types(request: pytest.FixtureRequest) -> MessageTypes:
    """Message classes of each back end in turn: rclpy, rclpy with field checks, rosbags."""
    return types_of(request.param)


@pytest.fixture(scope="session")
def typestore() -> Any:
    """The rosbags ROS 2 Jazzy typestore."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


@pytest.fixture(scope="session")
def fourseasons_cam() -> PinholeCamera:
    """One camera of the 4Seasons rectified rig (800x400)."""
    return PinholeCamera(width=800, height=400, fx=FOURSEASONS_FX, fy=FOURSEASONS_FX,
                         cx=FOURSEASONS_CX, cy=FOURSEASONS_CY)


@pytest.fixture(scope="session")
def fourseasons_rig(fourseasons_cam: PinholeCamera) -> StereoRig:
    """The 4Seasons rectified rig: cam1 to the right of cam0 by the baseline."""
    cam1_from_cam0 = np.eye(4)
    cam1_from_cam0[0, 3] = -FOURSEASONS_BASELINE_M
    return StereoRig(cam0=fourseasons_cam, cam1=fourseasons_cam, cam1_from_cam0=cam1_from_cam0)
