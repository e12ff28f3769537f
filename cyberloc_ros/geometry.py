"""Rigid transforms, quaternions (x, y, z, w order) and geodesy (WGS84 ECEF, local ENU)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "GeometryError",
    "GeodeticAnchor",
    "check_transform",
    "ecef_from_geodetic",
    "enu_from_ecef_rotation",
    "geodetic_from_ecef",
    "interpolate_transform",
    "invert_transform",
    "make_transform",
    "quat_xyzw_from_rotmat",
    "rotmat_from_quat_xyzw",
    "transform_from_tq",
    "transform_points",
    "tq_from_transform",
    "vio_interpolated_poses",
]

WGS84_A = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)
UNIT_QUAT_TOL = 1e-3


class GeometryError(ValueError):
    """A transform, rotation or quaternion that is malformed (wrong shape, non-finite, non-unit)."""


def rotmat_from_quat_xyzw(quat_xyzw: np.ndarray, *, normalize: bool = False,
                          tol: float = UNIT_QUAT_TOL) -> np.ndarray:
    """Rotation matrix of a quaternion given as (x, y, z, w); rejects non-finite and non-unit input.

    With ``normalize=True`` a finite, non-zero quaternion is normalised instead of rejected
    when its norm is off by more than `tol` (files store quaternions with ~6 digits).
    """
    q = np.asarray(quat_xyzw, dtype=np.float64)
    if q.shape != (4,):
        raise GeometryError(f"{q.shape=} but expected (4,) quaternion in x, y, z, w order")
    if not np.all(np.isfinite(q)):
        raise GeometryError(f"quaternion {q.tolist()} is not finite")
    n = float(np.linalg.norm(q))
    if n < 1e-9:
        raise GeometryError(f"quaternion {q.tolist()} has zero norm")
    if abs(n - 1.0) > tol and not normalize:
        raise GeometryError(
            f"quaternion {q.tolist()} has norm {n:.6f}, expected 1 (tolerance {tol}); normalise it")
    x, y, z, w = q / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def quat_xyzw_from_rotmat(rotmat: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w), w >= 0, of a 3x3 rotation matrix."""
    r = np.asarray(rotmat, dtype=np.float64)
    if r.shape != (3, 3):
        raise GeometryError(f"{r.shape=} but expected (3, 3) rotation matrix")
    # Shepperd's method: pick the numerically largest pivot.
    tr = np.trace(r)
    diag = np.diag(r)
    k = int(np.argmax([tr, *diag]))
    if k == 0:
        s = 2.0 * np.sqrt(max(1.0 + tr, 1e-300))
        q = [(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, 0.25 * s]
    elif k == 1:
        s = 2.0 * np.sqrt(max(1.0 + r[0, 0] - r[1, 1] - r[2, 2], 1e-300))
        q = [0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s, (r[2, 1] - r[1, 2]) / s]
    elif k == 2:
        s = 2.0 * np.sqrt(max(1.0 + r[1, 1] - r[0, 0] - r[2, 2], 1e-300))
        q = [(r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s, (r[0, 2] - r[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(max(1.0 + r[2, 2] - r[0, 0] - r[1, 1], 1e-300))
        q = [(r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s, (r[1, 0] - r[0, 1]) / s]
    qa = np.asarray(q)
    qa /= np.linalg.norm(qa)
    return -qa if qa[3] < 0 else qa


def make_transform(rotmat: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """4x4 homogeneous transform from a 3x3 rotation and a 3-vector."""
    t = np.eye(4)
    t[:3, :3] = rotmat
    t[:3, 3] = np.asarray(translation, dtype=np.float64).reshape(3)
    return t


def check_transform(transform: np.ndarray, name: str = "transform", tol: float = 1e-6) -> np.ndarray:
    """Return `transform` as float64 after checking it is a finite rigid 4x4 transform."""
    t = np.asarray(transform, dtype=np.float64)
    if t.shape != (4, 4):
        raise GeometryError(f"{name}: {t.shape=} but expected (4, 4)")
    if not np.all(np.isfinite(t)):
        raise GeometryError(f"{name} has non-finite entries")
    r = t[:3, :3]
    if (np.abs(r @ r.T - np.eye(3)).max() > tol or abs(np.linalg.det(r) - 1.0) > tol
            or np.abs(t[3] - [0, 0, 0, 1]).max() > tol):
        raise GeometryError(f"{name} is not a rigid transform (rotation not orthonormal or bad last row)")
    return t


def invert_transform(transform: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform."""
    r = transform[:3, :3]
    out = np.eye(4)
    out[:3, :3] = r.T
    out[:3, 3] = -r.T @ transform[:3, 3]
    return out


def transform_points(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to (N, 3) points."""
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise GeometryError(f"{p.shape=} but expected (N, 3)")
    return p @ transform[:3, :3].T + transform[:3, 3]


def transform_from_tq(translation: np.ndarray, quat_xyzw: np.ndarray, *, normalize: bool = False) -> np.ndarray:
    """4x4 transform from a translation and a (x, y, z, w) quaternion."""
    return make_transform(rotmat_from_quat_xyzw(quat_xyzw, normalize=normalize), translation)


def tq_from_transform(transform: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(translation, quat_xyzw) of a 4x4 transform."""
    t = np.asarray(transform, dtype=np.float64)
    return t[:3, 3].copy(), quat_xyzw_from_rotmat(t[:3, :3])


def _slerp_xyzw(q0: np.ndarray, q1: np.ndarray, alpha: float) -> np.ndarray:
    d = float(np.dot(q0, q1))
    if d < 0:
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + alpha * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = np.arccos(d)
    return (np.sin((1 - alpha) * theta) * q0 + np.sin(alpha * theta) * q1) / np.sin(theta)


def interpolate_transform(a_from_b0: np.ndarray, a_from_b1: np.ndarray, alpha: float) -> np.ndarray:
    """Interpolate two poses: linear in translation, slerp in rotation (alpha in [0, 1])."""
    t0, q0 = tq_from_transform(a_from_b0)
    t1, q1 = tq_from_transform(a_from_b1)
    return transform_from_tq((1 - alpha) * t0 + alpha * t1, _slerp_xyzw(q0, q1, alpha))


def ecef_from_geodetic(lat_deg: float, lon_deg: float, height_m: float) -> np.ndarray:
    """WGS84 ECEF position (m) of a geodetic latitude, longitude (deg) and ellipsoidal height (m)."""
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
    return np.array([
        (n + height_m) * np.cos(lat) * np.cos(lon),
        (n + height_m) * np.cos(lat) * np.sin(lon),
        (n * (1.0 - WGS84_E2) + height_m) * np.sin(lat),
    ])


def geodetic_from_ecef(ecef: np.ndarray) -> tuple[float, float, float]:
    """WGS84 (lat_deg, lon_deg, height_m) of an ECEF position, by Bowring's iteration."""
    x, y, z = (float(v) for v in np.asarray(ecef, dtype=np.float64).reshape(3))
    lon = np.arctan2(y, x)
    p = np.hypot(x, y)
    lat = np.arctan2(z, p * (1.0 - WGS84_E2))
    h = 0.0
    for _ in range(10):
        n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
        h = p / np.cos(lat) - n
        lat = np.arctan2(z, p * (1.0 - WGS84_E2 * n / (n + h)))
    return float(np.degrees(lat)), float(np.degrees(lon)), float(h)


def enu_from_ecef_rotation(lat_deg: float, lon_deg: float) -> np.ndarray:
    """3x3 rotation taking ECEF vectors into the local East-North-Up frame at (lat, lon)."""
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    sl, cl, so, co = np.sin(lat), np.cos(lat), np.sin(lon), np.cos(lon)
    return np.array([
        [-so, co, 0.0],
        [-sl * co, -sl * so, cl],
        [cl * co, cl * so, sl],
    ])


@dataclass(frozen=True, kw_only=True)
class GeodeticAnchor:
    """Origin of a local ENU `map` frame: WGS84 latitude/longitude (deg) and ellipsoidal height (m)."""

    lat_deg: float
    lon_deg: float
    height_m: float

    def __post_init__(self) -> None:
        if not (np.isfinite([self.lat_deg, self.lon_deg, self.height_m]).all()
                and -90.0 <= self.lat_deg <= 90.0 and -180.0 <= self.lon_deg <= 180.0):
            raise GeometryError(f"invalid geodetic anchor {self}")

    @property
    def ecef_from_map(self) -> np.ndarray:
        """4x4 transform taking points in this ENU `map` frame into ECEF."""
        r = enu_from_ecef_rotation(self.lat_deg, self.lon_deg)
        return make_transform(r.T, ecef_from_geodetic(self.lat_deg, self.lon_deg, self.height_m))

    @property
    def map_from_ecef(self) -> np.ndarray:
        """4x4 transform taking ECEF points into this ENU `map` frame."""
        return invert_transform(self.ecef_from_map)

    def map_from_other(self, other: "GeodeticAnchor") -> np.ndarray:
        """Exact 4x4 transform taking points of `other`'s map frame into this one."""
        return self.map_from_ecef @ other.ecef_from_map

    def to_dict(self) -> dict[str, float]:
        """JSON-ready form (stored in bags and map manifests)."""
        return {"lat_deg": self.lat_deg, "lon_deg": self.lon_deg, "height_m": self.height_m}

    @classmethod
    def from_dict(cls, d: dict[str, float]) -> "GeodeticAnchor":
        """Inverse of :meth:`to_dict`."""
        return cls(lat_deg=float(d["lat_deg"]), lon_deg=float(d["lon_deg"]), height_m=float(d["height_m"]))

    @classmethod
    def from_ecef(cls, ecef: np.ndarray) -> "GeodeticAnchor":
        """Anchor at an ECEF position."""
        lat, lon, h = geodetic_from_ecef(ecef)
        return cls(lat_deg=lat, lon_deg=lon, height_m=h)


def vio_interpolated_poses(key_poses: dict[int, np.ndarray], vio_poses: dict[int, np.ndarray],
                           stamps: np.ndarray) -> dict[int, np.ndarray]:
    """Poses for `stamps` between keyframes from the VIO: keyframes keep their pose; a stamp between
    keyframes k0 < t < k1 gets the VIO motion from each neighbour applied to it, blended by time
    (drift spread evenly). Stamps outside the keyframe span or without VIO get none."""
    keys = np.array(sorted(k for k in key_poses if k in vio_poses), np.int64)
    out: dict[int, np.ndarray] = {}
    for ns in np.asarray(stamps, np.int64):
        ns = int(ns)
        if ns in key_poses:
            out[ns] = key_poses[ns]
            continue
        if ns not in vio_poses or len(keys) < 2:
            continue
        j = int(np.searchsorted(keys, ns))
        if j == 0 or j == len(keys):
            continue
        k0, k1 = int(keys[j - 1]), int(keys[j])
        v = vio_poses[ns]
        p0 = key_poses[k0] @ invert_transform(vio_poses[k0]) @ v
        p1 = key_poses[k1] @ invert_transform(vio_poses[k1]) @ v
        out[ns] = interpolate_transform(p0, p1, (ns - k0) / (k1 - k0))
    return out
