"""Pose, PoseStamped, PoseWithCovarianceStamped and Odometry <-> 4x4 transforms and core records.

Covariances in records are in ROS order [x, y, z, roll, pitch, yaw] (6x6); the gtsam helpers
convert to and from gtsam's Pose3 tangent order [rotation, translation].
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from cyberloc_ros.geometry import GeometryError, check_transform, tq_from_transform, transform_from_tq
from msg_bridges.errors import PoseBridgeError
from msg_bridges.time import check_stamp_ns, msg_stamp_ns, make_header
from msg_bridges.types import MessageTypes, resolve_types

__all__ = [
    "OdometryRecord",
    "StampedPoseWithCovariance",
    "StampedTransform",
    "check_covariance",
    "gtsam_covariance_from_ros",
    "odometry_to_record",
    "pose_stamped_to_record",
    "pose_to_transform",
    "pose_with_covariance_stamped_to_record",
    "record_to_odometry",
    "record_to_pose_stamped",
    "record_to_pose_with_covariance_stamped",
    "ros_covariance_from_gtsam",
    "transform_to_pose",
]

COV_SYMMETRY_RTOL = 1e-9
COV_PSD_RTOL = 1e-8
# ROS [x y z roll pitch yaw] <-> gtsam [rot trans]: the same index swap in both directions.
_SWAP_ROT_TRANS = np.array([3, 4, 5, 0, 1, 2])


def _finite(values: Any, what: str, shape: tuple[int, ...]) -> np.ndarray:
    """`values` as a float64 array of `shape` after checking it is finite."""
    a = np.asarray(values, dtype=np.float64)
    if a.shape != shape:
        raise PoseBridgeError(f"{what}: {a.shape=} but expected {shape}")
    if not np.all(np.isfinite(a)):
        raise PoseBridgeError(f"{what} = {a.tolist()} has non-finite values; fix the producer of this pose")
    return a


def _rigid(transform: Any, what: str) -> np.ndarray:
    """`transform` as float64 after checking it is a finite rigid 4x4 transform."""
    try:
        return check_transform(transform, what)
    except GeometryError as e:
        raise PoseBridgeError(f"{e}; orthonormalise the rotation (e.g. via a quaternion) first") from e


def check_covariance(cov: Any, what: str = "covariance") -> np.ndarray:
    """`cov` (6x6 or 36 row-major values) as 6x6 float64 after checking finite, symmetric and PSD."""
    c = np.asarray(cov, dtype=np.float64)
    if c.shape == (36,):
        c = c.reshape(6, 6)
    if c.shape != (6, 6):
        raise PoseBridgeError(f"{what}: {c.shape=} but expected (6, 6) or (36,)")
    if not np.all(np.isfinite(c)):
        raise PoseBridgeError(f"{what} has non-finite entries; publish a finite covariance (large = unknown)")
    scale = max(float(np.abs(c).max()), np.finfo(np.float64).tiny)
    asym = float(np.abs(c - c.T).max())
    if asym > COV_SYMMETRY_RTOL * scale:
        raise PoseBridgeError(
            f"{what} is not symmetric (max |C - C^T| = {asym:.3g}, max |C| = {scale:.3g}); "
            f"symmetrise it with (C + C^T) / 2 where it is computed")
    eig_min = float(np.linalg.eigvalsh(c).min())
    if eig_min < -COV_PSD_RTOL * scale:
        raise PoseBridgeError(
            f"{what} is not positive semi-definite (smallest eigenvalue {eig_min:.3g}, "
            f"max |C| = {scale:.3g}); a covariance must have non-negative variances and eigenvalues")
    return c


def _axes_rotation(world_from_body: Any) -> np.ndarray | None:
    """6x6 block-diagonal (R, R) of world_from_body's rotation, or None."""
    if world_from_body is None:
        return None
    r = _rigid(world_from_body, "world_from_body")[:3, :3]
    out = np.zeros((6, 6))
    out[:3, :3] = out[3:, 3:] = r
    return out


def ros_covariance_from_gtsam(cov: Any, world_from_body: Any = None) -> np.ndarray:
    """ROS [x y z roll pitch yaw] 6x6 covariance of a gtsam Pose3 [rot, trans] one.

    With `world_from_body` (4x4) the body-frame tangent axes are rotated into the parent frame.
    """
    c = check_covariance(cov, "gtsam Pose3 covariance")[np.ix_(_SWAP_ROT_TRANS, _SWAP_ROT_TRANS)]
    rot = _axes_rotation(world_from_body)
    if rot is None:
        return c
    c = rot @ c @ rot.T
    return 0.5 * (c + c.T)


def gtsam_covariance_from_ros(cov: Any, world_from_body: Any = None) -> np.ndarray:
    """gtsam Pose3 [rot, trans] 6x6 covariance of a ROS [x y z roll pitch yaw] one.

    With `world_from_body` (4x4) the parent-frame axes are rotated into the body frame.
    """
    c = check_covariance(cov, "ROS pose covariance")
    rot = _axes_rotation(world_from_body)
    if rot is not None:
        c = rot.T @ c @ rot
        c = 0.5 * (c + c.T)
    return c[np.ix_(_SWAP_ROT_TRANS, _SWAP_ROT_TRANS)]


def _pose_to_transform(msg: Any, what: str) -> np.ndarray:
    """4x4 transform of a geometry_msgs/Pose-like message; errors name `what`."""
    p, o = msg.position, msg.orientation
    translation = _finite([p.x, p.y, p.z], f"{what}.position", (3,))
    quat_xyzw = _finite([o.x, o.y, o.z, o.w], f"{what}.orientation", (4,))
    try:
        return transform_from_tq(translation, quat_xyzw)
    except GeometryError as e:
        raise PoseBridgeError(f"{what}.orientation: {e}") from e


def pose_to_transform(msg: Any) -> np.ndarray:
    """4x4 parent_from_child transform of a geometry_msgs/Pose (quaternion norm within 1e-3 of 1)."""
    return _pose_to_transform(msg, "pose")


def transform_to_pose(parent_from_child: np.ndarray, types: MessageTypes | None = None) -> Any:
    """geometry_msgs/Pose of a rigid 4x4 parent_from_child transform (quaternion with w >= 0)."""
    t = resolve_types(types)
    translation, q = tq_from_transform(_rigid(parent_from_child, "parent_from_child"))
    x, y, z = (float(v) for v in translation)
    return t.Pose(position=t.Point(x=x, y=y, z=z),
                  orientation=t.Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))


class _ArrayRecord:
    """Value equality for frozen records that hold numpy arrays (stored read-only)."""

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return all(np.array_equal(a, b) if isinstance(a, np.ndarray) else a == b
                   for a, b in ((getattr(self, f.name), getattr(other, f.name)) for f in fields(self)))

    __hash__ = None  # type: ignore[assignment]

    def _validate(self, arrays: dict[str, np.ndarray]) -> None:
        object.__setattr__(self, "stamp_ns", check_stamp_ns(self.stamp_ns, f"{type(self).__name__}.stamp_ns"))
        for name in ("parent_frame", "child_frame"):
            if not isinstance(getattr(self, name), str):
                raise PoseBridgeError(f"{type(self).__name__}.{name}={getattr(self, name)!r} must be a str")
        for name, value in arrays.items():
            value = np.array(value, dtype=np.float64)
            value.setflags(write=False)
            object.__setattr__(self, name, value)


@dataclass(frozen=True, kw_only=True, eq=False)
class StampedTransform(_ArrayRecord):
    """parent_from_child (4x4) at stamp_ns: maps points in child_frame into parent_frame."""

    stamp_ns: int
    parent_frame: str
    child_frame: str
    parent_from_child: np.ndarray = field(repr=False)

    def __post_init__(self) -> None:
        name = type(self).__name__
        self._validate({"parent_from_child": _rigid(self.parent_from_child, f"{name}.parent_from_child")})


@dataclass(frozen=True, kw_only=True, eq=False)
class StampedPoseWithCovariance(_ArrayRecord):
    """A StampedTransform with a 6x6 covariance in ROS order [x y z roll pitch yaw], parent axes."""

    stamp_ns: int
    parent_frame: str
    child_frame: str
    parent_from_child: np.ndarray = field(repr=False)
    covariance_ros: np.ndarray = field(repr=False)

    def __post_init__(self) -> None:
        name = type(self).__name__
        self._validate({
            "parent_from_child": _rigid(self.parent_from_child, f"{name}.parent_from_child"),
            "covariance_ros": check_covariance(self.covariance_ros, f"{name}.covariance_ros"),
        })


@dataclass(frozen=True, kw_only=True, eq=False)
class OdometryRecord(_ArrayRecord):
    """nav_msgs/Odometry as a record: pose in parent_frame, twist (m/s, rad/s) in child_frame axes."""

    stamp_ns: int
    parent_frame: str
    child_frame: str
    parent_from_child: np.ndarray = field(repr=False)
    pose_covariance_ros: np.ndarray = field(repr=False)
    linear_velocity: np.ndarray = field(repr=False)
    angular_velocity: np.ndarray = field(repr=False)
    twist_covariance_ros: np.ndarray = field(repr=False)

    def __post_init__(self) -> None:
        name = type(self).__name__
        self._validate({
            "parent_from_child": _rigid(self.parent_from_child, f"{name}.parent_from_child"),
            "pose_covariance_ros": check_covariance(self.pose_covariance_ros, f"{name}.pose_covariance_ros"),
            "linear_velocity": _finite(self.linear_velocity, f"{name}.linear_velocity", (3,)),
            "angular_velocity": _finite(self.angular_velocity, f"{name}.angular_velocity", (3,)),
            "twist_covariance_ros": check_covariance(self.twist_covariance_ros, f"{name}.twist_covariance_ros"),
        })


def _flat(cov: np.ndarray) -> np.ndarray:
    """A fresh, writable float64[36] for a message's covariance field."""
    return np.array(cov, dtype=np.float64).reshape(36)


def _vector3(types: MessageTypes, v: np.ndarray) -> Any:
    return types.Vector3(x=float(v[0]), y=float(v[1]), z=float(v[2]))


def pose_stamped_to_record(msg: Any, child_frame: str) -> StampedTransform:
    """StampedTransform of a PoseStamped (which does not name its child frame, hence `child_frame`)."""
    return StampedTransform(stamp_ns=msg_stamp_ns(msg.header), parent_frame=msg.header.frame_id,
                            child_frame=child_frame,
                            parent_from_child=_pose_to_transform(msg.pose, "PoseStamped.pose"))


def record_to_pose_stamped(rec: StampedTransform, types: MessageTypes | None = None) -> Any:
    """PoseStamped of a StampedTransform (the child frame is not carried by the message)."""
    t = resolve_types(types)
    return t.PoseStamped(header=make_header(rec.stamp_ns, rec.parent_frame, t),
                         pose=transform_to_pose(rec.parent_from_child, t))


def pose_with_covariance_stamped_to_record(msg: Any, child_frame: str) -> StampedPoseWithCovariance:
    """StampedPoseWithCovariance of a PoseWithCovarianceStamped, covariance kept in ROS order."""
    what = "PoseWithCovarianceStamped.pose"
    return StampedPoseWithCovariance(
        stamp_ns=msg_stamp_ns(msg.header), parent_frame=msg.header.frame_id, child_frame=child_frame,
        parent_from_child=_pose_to_transform(msg.pose.pose, f"{what}.pose"),
        covariance_ros=check_covariance(msg.pose.covariance, f"{what}.covariance"))


def record_to_pose_with_covariance_stamped(rec: StampedPoseWithCovariance,
                                           types: MessageTypes | None = None) -> Any:
    """PoseWithCovarianceStamped of a StampedPoseWithCovariance (the child frame is not carried)."""
    t = resolve_types(types)
    return t.PoseWithCovarianceStamped(
        header=make_header(rec.stamp_ns, rec.parent_frame, t),
        pose=t.PoseWithCovariance(pose=transform_to_pose(rec.parent_from_child, t),
                                  covariance=_flat(rec.covariance_ros)))


def odometry_to_record(msg: Any) -> OdometryRecord:
    """OdometryRecord of a nav_msgs/Odometry."""
    lin, ang = msg.twist.twist.linear, msg.twist.twist.angular
    return OdometryRecord(
        stamp_ns=msg_stamp_ns(msg.header), parent_frame=msg.header.frame_id, child_frame=msg.child_frame_id,
        parent_from_child=_pose_to_transform(msg.pose.pose, "Odometry.pose.pose"),
        pose_covariance_ros=check_covariance(msg.pose.covariance, "Odometry.pose.covariance"),
        linear_velocity=_finite([lin.x, lin.y, lin.z], "Odometry.twist.twist.linear", (3,)),
        angular_velocity=_finite([ang.x, ang.y, ang.z], "Odometry.twist.twist.angular", (3,)),
        twist_covariance_ros=check_covariance(msg.twist.covariance, "Odometry.twist.covariance"))


def record_to_odometry(rec: OdometryRecord, types: MessageTypes | None = None) -> Any:
    """nav_msgs/Odometry of an OdometryRecord."""
    t = resolve_types(types)
    return t.Odometry(
        header=make_header(rec.stamp_ns, rec.parent_frame, t), child_frame_id=rec.child_frame,
        pose=t.PoseWithCovariance(pose=transform_to_pose(rec.parent_from_child, t),
                                  covariance=_flat(rec.pose_covariance_ros)),
        twist=t.TwistWithCovariance(
            twist=t.Twist(linear=_vector3(t, rec.linear_velocity), angular=_vector3(t, rec.angular_velocity)),
            covariance=_flat(rec.twist_covariance_ros)))
