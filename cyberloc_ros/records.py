"""Per-frame records passed between the stages (localization -> consensus -> refinement)."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cyberloc_ros.geometry import check_transform

__all__ = ["Candidate", "FrameCandidates", "RecordError", "TwoViewMatches", "check_uv_points"]


class RecordError(ValueError):
    """A stage record with inconsistent shapes or values."""


def check_uv_points(uv: np.ndarray, points: np.ndarray, what: str,
                    error: type[ValueError] = ValueError) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) pixels and (N, 3) points as contiguous float64, or `error` naming `what` and the problem."""
    u = np.ascontiguousarray(uv, dtype=np.float64)
    p = np.ascontiguousarray(points, dtype=np.float64)
    if u.ndim != 2 or u.shape[1] != 2:
        raise error(f"{what}: uv.shape={u.shape} but expected (N, 2) pixels")
    if p.ndim != 2 or p.shape[1] != 3:
        raise error(f"{what}: points.shape={p.shape} but expected (N, 3) points")
    if len(u) != len(p):
        raise error(f"{what}: {len(u)} pixels but {len(p)} points")
    if not (np.all(np.isfinite(u)) and np.all(np.isfinite(p))):
        raise error(f"{what}: non-finite pixels or points; drop them first")
    return u, p


def _check_table(name: str, arr: np.ndarray, cols: int) -> np.ndarray:
    a = np.asarray(arr, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != cols:
        raise RecordError(f"{name}: {a.shape=} but expected (N, {cols})")
    if not np.all(np.isfinite(a)):
        raise RecordError(f"{name}: non-finite values")
    return a


@dataclass(frozen=True, kw_only=True)
class Candidate:
    """One map's pose estimate for one query frame, or an explicit failure (pose None + reason).

    ``uv_inliers`` (N, 2) are cam0 pixels of the query, ``points_in_world`` (N, 3) the matched
    map points in the common ``map`` frame; ``world_from_cam0`` is ``map`` from query cam0.
    """

    map_id: str
    world_from_cam0: np.ndarray | None
    num_inliers: int = 0
    uv_inliers: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)), repr=False)
    points_in_world: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)), repr=False)
    failure: str | None = None
    stats: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.world_from_cam0 is None:
            if not self.failure:
                raise RecordError(f"candidate of map {self.map_id!r} has no pose and no failure reason")
        else:
            object.__setattr__(self, "world_from_cam0",
                               check_transform(self.world_from_cam0, f"candidate {self.map_id} world_from_cam0"))
        uv = _check_table("uv_inliers", self.uv_inliers, 2)
        xyz = _check_table("points_in_world", self.points_in_world, 3)
        if len(uv) != len(xyz):
            raise RecordError(f"candidate {self.map_id}: {len(uv)} inlier pixels but {len(xyz)} points")
        object.__setattr__(self, "uv_inliers", uv)
        object.__setattr__(self, "points_in_world", xyz)

    @property
    def ok(self) -> bool:
        """True when the candidate has a pose."""
        return self.world_from_cam0 is not None


@dataclass(frozen=True, kw_only=True)
class FrameCandidates:
    """All maps' candidates for one query frame (stamp = image stamp, ns)."""

    stamp_ns: int
    candidates: tuple[Candidate, ...] = ()

    def valid(self) -> list[Candidate]:
        """The candidates that have a pose."""
        return [c for c in self.candidates if c.ok]


@dataclass(frozen=True, kw_only=True)
class TwoViewMatches:
    """2D-2D matches between query frames a -> b (cam0 pixels), e.g. consecutive frames k-1 -> k."""

    stamp_a_ns: int
    stamp_b_ns: int
    uv_a: np.ndarray
    uv_b: np.ndarray

    def __post_init__(self) -> None:
        a = _check_table("uv_a", self.uv_a, 2)
        b = _check_table("uv_b", self.uv_b, 2)
        if len(a) != len(b):
            raise RecordError(f"two-view matches {self.stamp_a_ns}->{self.stamp_b_ns}: {len(a)} vs {len(b)} points")
        object.__setattr__(self, "uv_a", a)
        object.__setattr__(self, "uv_b", b)

    def __len__(self) -> int:
        return int(self.uv_a.shape[0])
