"""Geometry of the synthetic multi-season street: route, buildings, objects, session plans, ray casting.

Everything here is a deterministic function of a :class:`SynthConfig` (and, for a route laid
along a recorded path, the route pieces stored in ``scene.json``); textures and image
formation live in :mod:`cyberloc_ros.datasets.synth_render`.

The street is a canyon along a route of constant-curvature pieces (lines and circular arcs)
in the scene's ENU frame (x east, y north, z up, ground at z = 0). A point of the street has
route coordinates (s, l): arc length s along the route and lateral offset l (positive to the
left). Facades are the offset curves l = +half_width_left and l = -half_width_right, closed
by an end wall at each end of the route; buildings are blocks of constant height along s.
Parked cars (oriented boxes) differ per session, lamp and sign posts (vertical cylinders)
are static. Rays leave the canyon only over a roof: behind the first facade crossing
nothing is modelled, so every camera inside the canyon sees one consistent world.

The drive family (``family="drive"``, see :func:`_build_drive_scene`) keeps this geometry and
changes what is laid on it: a route along an embedded real 4Seasons path (synth_routes), blocks
of six kinds (BLOCK_*: classic, brick, glass, plaster, and low hedges and walls with the sky
above them), young trees before the open blocks, per-session drives with real speed profiles
rescaled into 5..30 m/s, the real sample's keyframe gaps and dropped frames, a low sun whose
visibility is traced per frame, and queries without GNSS.
"""
from __future__ import annotations

import datetime as _dt
import math
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from cyberloc_ros.camera import PinholeCamera, StereoRig
from cyberloc_ros.datasets.synth_routes import PATHS, SPEED_PROFILES, path_xy, speed_profile
from cyberloc_ros.geometry import (
    GeodeticAnchor,
    GeometryError,
    check_transform,
    enu_from_ecef_rotation,
    geodetic_from_ecef,
    invert_transform,
    make_transform,
    tq_from_transform,
    transform_from_tq,
)

__all__ = [
    "BLOCK_NAMES",
    "CONDITIONS",
    "DRIVE_CONDITIONS",
    "FAMILIES",
    "STREET_CONDITIONS",
    "GLARE_CONDITIONS",
    "PRESETS",
    "HorizontalHits",
    "ObjectSet",
    "Route",
    "Scene",
    "SessionPlan",
    "SynthConfig",
    "SynthError",
    "build_scene",
    "cast_rays",
    "ground_coords",
    "hood_mask",
    "horizontal_hits",
    "image_rays",
    "nearest_surfaces",
    "render_depth",
    "rig",
    "rng_stream",
    "route_from_path",
    "route_from_trajectory",
    "sun_direction_enu",
    "true_poses",
]

# The real rectified 4Seasons rig (calibration/undistorted_calib_*.txt of the dataset).
FX = FY = 501.4757919305817
CX, CY = 421.7953735163109, 167.65799492501083
IMAGE_WIDTH, IMAGE_HEIGHT = 800, 400
BASELINE_M = 0.3004961618953472
CAMERA_HEIGHT_M = 1.55
# GNSS antenna in the cam0 frame (x right, y down, z forward): 0.18 m left, 0.15 m up, 0.02 m
# back, |lever| = 0.24 m; measured on the real sample (NMEA fixes vs. the Transformations chain).
ANTENNA_IN_CAM0_M = (-0.18, -0.15, -0.02)
GEOID_SEPARATION_M = 47.5367  # EGM96 near Munich, as in the real septentrio.nmea
GENERATOR_VERSION = 2  # 2: sun-glare stretch of day references

STREET_CONDITIONS = ("day", "overcast", "dusk", "night", "snow")
# Conditions made for the drive family (synth_render.LIGHTING says what each one looks like).
DRIVE_CONDITIONS = ("low-sun", "rain", "fog", "winter", "night-traffic")
CONDITIONS = STREET_CONDITIONS + DRIVE_CONDITIONS
# Conditions lit by a low sun that can stand in the view (per-frame visibility: SessionPlan.sun_visible).
LOW_SUN_CONDITIONS = ("low-sun",)
# Conditions whose construction stretch is also a glare stretch (sunlit sessions only; see _glare).
GLARE_CONDITIONS = ("day",)
GLARE_ELEVATION_DEG = 15.0  # the glare source: above the truck ahead, inside the 18.5 deg upper field of view
_REFERENCE_CYCLE = ("day", "snow", "night", "dusk", "overcast")
_QUERY_CONDITION = "overcast"
_DRIVE_REFERENCE_CYCLE = ("low-sun", "rain", "dusk", "overcast")
_DRIVE_QUERY_CYCLE = ("winter", "night-traffic", "fog")
_DRIVE_REFERENCE_SPEEDS = (12.0, 9.0, 5.5, 15.0)
_DRIVE_QUERY_SPEEDS = (28.0, 12.0, 18.0)

FAMILIES = ("street", "drive")
# Mean speeds a family allows: the street canyon of the demo, and real drives from walking pace to 108 km/h.
SPEED_RANGE_MPS = {"street": (3.0, 15.0), "drive": (5.0, 30.0)}

# Street cross-section (m, l > 0 is left of the direction of travel).
ROAD_HALF_M = 5.25          # two 3.25 m lanes + a 2.0 m parking lane on each side
LANE_EDGE_M = 3.25          # edge line between the driving lane and the parking lane
PARKING_L_M = 4.25          # centre of the parking lanes
LAMP_L_M = 5.75             # lamp posts on the sidewalk, 0.5 m from the curb
RIGHT_LANE_L_M = -1.625
ROUTE_MARGIN_M = 30.0       # street before the first and after the last frame
# Pieces of a route laid along an embedded real path (synth_routes): 20 m, neighbours whose curvature
# differs by less than 1/400 m merged (the real path's bends stay, its long straights become one piece).
REAL_ROUTE_PIECE_M, REAL_ROUTE_MERGE_PER_M = 20, 0.0025
END_WALL_HEIGHT_M = 24.0


class SynthError(ValueError):
    """Bad parameters or inputs of the synthetic scene generator (the message names the fix)."""


@dataclass(frozen=True, kw_only=True)
class SynthConfig:
    """Parameters of a synthetic scene; `frames` sets the route length (frames of a full-coverage session)."""

    seed: int = 7
    sessions: int = 4
    query: int = 0
    frames: int = 240
    frame_rate_hz: float = 10.0
    mean_speed_mps: float = 7.5
    conditions: tuple[str, ...] = ()
    street_half_width_m: float = 8.0
    anchor_lat_deg: float = 48.1903
    anchor_lon_deg: float = 11.6197
    anchor_height_m: float = 521.0
    trajectory: str | None = None
    # The drive family (FAMILIES) and what only it, or only a scene with several or blind queries, sets.
    # At their defaults these keys are left out of scene.json, so a street scene's file is what it was.
    family: str = "street"
    route_name: str | None = None
    speeds_mps: tuple[float, ...] = ()
    extra_queries: tuple[int, ...] = ()
    blind_queries: bool = False
    write_depth: bool = False
    workers: int = 0
    progress: bool = True

    def __post_init__(self) -> None:
        def bad(name: str, value: Any, fix: str) -> SynthError:
            return SynthError(f"synth parameter {name}={value!r} is invalid: {fix}")

        if not isinstance(self.seed, int) or self.seed < 0:
            raise bad("seed", self.seed, "use a non-negative integer")
        if not 1 <= self.sessions <= 16:
            raise bad("sessions", self.sessions, "use 1..16 sessions (the query counts as one)")
        if not 0 <= self.query < self.sessions:
            raise bad("query", self.query, f"use a session index in 0..{self.sessions - 1}")
        if not 10 <= self.frames <= 20000:
            raise bad("frames", self.frames, "use 10..20000 frames per full-coverage session")
        if not 1.0 <= self.frame_rate_hz <= 60.0:
            raise bad("frame_rate_hz", self.frame_rate_hz, "use a frame rate of 1..60 Hz")
        if self.family not in FAMILIES:
            raise bad("family", self.family, f"use one of {', '.join(FAMILIES)}")
        lo, hi = SPEED_RANGE_MPS[self.family]
        if not lo <= self.mean_speed_mps <= hi:
            raise bad("mean_speed_mps", self.mean_speed_mps,
                      f"use a mean speed of {lo:g}..{hi:g} m/s (the {self.family} family)")
        if self.speeds_mps:
            if self.family != "drive":
                raise bad("speeds_mps", self.speeds_mps, "per-session speeds are for the drive family only")
            if len(self.speeds_mps) != self.sessions:
                raise bad("speeds_mps", self.speeds_mps, f"give exactly one speed per session ({self.sessions})")
            if not all(lo <= v <= hi for v in self.speeds_mps):
                raise bad("speeds_mps", self.speeds_mps, f"use speeds of {lo:g}..{hi:g} m/s")
        queries = (self.query, *self.extra_queries)
        if any(not isinstance(q, int) or not 0 <= q < self.sessions for q in self.extra_queries) \
                or len(set(queries)) != len(queries):
            raise bad("extra_queries", self.extra_queries,
                      f"use distinct session indices in 0..{self.sessions - 1} other than the query {self.query}")
        if self.extra_queries and len(queries) >= self.sessions:
            raise bad("extra_queries", self.extra_queries, "leave at least one session as a reference")
        if self.route_name is not None:
            if self.route_name not in PATHS:
                raise bad("route_name", self.route_name, f"use one of {', '.join(sorted(PATHS))}")
            if self.trajectory:
                raise bad("route_name", self.route_name, "give a route name or a trajectory file, not both")
        if not 6.5 <= self.street_half_width_m <= 15.0:
            raise bad("street_half_width_m", self.street_half_width_m,
                      "use 6.5..15 m (the road alone is 2 x 5.25 m wide)")
        if self.conditions:
            unknown = [c for c in self.conditions if c not in CONDITIONS]
            if unknown:
                raise bad("conditions", ",".join(self.conditions), f"use names from {', '.join(CONDITIONS)}")
            if len(self.conditions) != self.sessions:
                raise bad("conditions", ",".join(self.conditions),
                          f"give exactly one condition per session ({self.sessions}), or none for the default cycle")
        if not isinstance(self.workers, int) or self.workers < 0:
            raise bad("workers", self.workers, "use 0 (all cores) or a positive number of processes")
        try:
            GeodeticAnchor(lat_deg=self.anchor_lat_deg, lon_deg=self.anchor_lon_deg, height_m=self.anchor_height_m)
        except ValueError as exc:
            raise bad("anchor", (self.anchor_lat_deg, self.anchor_lon_deg, self.anchor_height_m),
                      "use a latitude in -90..90 and a longitude in -180..180 degrees") from exc

    def query_indices(self) -> tuple[int, ...]:
        """Indices of the query sessions: the (main) query first, then the extra queries."""
        return (self.query, *self.extra_queries)

    def session_conditions(self) -> tuple[str, ...]:
        """Condition of every session: the explicit list, or the family's query and reference cycles."""
        if self.conditions:
            return tuple(self.conditions)
        if self.family == "drive":
            query_cycle, ref_cycle = _DRIVE_QUERY_CYCLE, _DRIVE_REFERENCE_CYCLE
        else:
            query_cycle, ref_cycle = (_QUERY_CONDITION,), _REFERENCE_CYCLE
        out, k, q = [], 0, 0
        for i in range(self.sessions):
            if i in self.query_indices():
                out.append(query_cycle[q % len(query_cycle)])
                q += 1
            else:
                out.append(ref_cycle[k % len(ref_cycle)])
                k += 1
        return tuple(out)

    def session_speeds(self) -> tuple[float, ...]:
        """Mean speed (m/s) of every session of the drive family: the explicit list or the family's cycles."""
        if self.speeds_mps:
            return tuple(float(v) for v in self.speeds_mps)
        out, k, q = [], 0, 0
        for i in range(self.sessions):
            if i in self.query_indices():
                out.append(self.mean_speed_mps if q == 0 else _DRIVE_QUERY_SPEEDS[q % len(_DRIVE_QUERY_SPEEDS)])
                q += 1
            else:
                out.append(_DRIVE_REFERENCE_SPEEDS[k % len(_DRIVE_REFERENCE_SPEEDS)])
                k += 1
        return tuple(out)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (stored in scene.json); the family keys only where they differ from their defaults."""
        d = asdict(self)
        d["conditions"] = list(self.conditions)
        for f in fields(self):
            if f.name in _OPTIONAL_KEYS and getattr(self, f.name) == f.default:
                del d[f.name]
        d.update({k: list(d[k]) for k in ("speeds_mps", "extra_queries") if k in d})
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "SynthConfig":
        """Inverse of :meth:`to_dict` (unknown keys are an error)."""
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise SynthError(f"scene.json config has unknown keys {sorted(unknown)}; written by a newer generator?")
        kw = dict(d)
        for key in ("conditions", "speeds_mps", "extra_queries"):
            if key in kw:
                kw[key] = tuple(kw[key])
        return cls(**kw)


_OPTIONAL_KEYS = ("family", "route_name", "speeds_mps", "extra_queries", "blind_queries")

# The drive family: the real 4Seasons frame period (33.0 ms, "30 Hz"), real paths and speed profiles,
# blind queries. `frames` and `mean_speed_mps` set the route length as the main query drives it.
DRIVE_FRAME_RATE_HZ = 1000.0 / 33.0
_DRIVE = SynthConfig(family="drive", seed=11, frame_rate_hz=DRIVE_FRAME_RATE_HZ, mean_speed_mps=28.0,
                     street_half_width_m=7.5, blind_queries=True)

PRESETS: dict[str, SynthConfig] = {
    "tiny": SynthConfig(frames=30),
    "demo": SynthConfig(frames=240),
    "benchmark": SynthConfig(frames=1000),
    # Old-town streets (a real 4Seasons path): a fast winter query, night and fog queries, references
    # in a low summer sun, autumn rain and at dusk (the dusk one near walking pace, 5.5 m/s).
    "drive": replace(_DRIVE, route_name="oldtown", frames=450, sessions=6, extra_queries=(4, 5),
                     conditions=("winter", "low-sun", "rain", "dusk", "night-traffic", "fog"),
                     speeds_mps=(28.0, 12.0, 9.0, 5.5, 12.0, 18.0)),
    # The same sessions along a wide, fast city road (another real 4Seasons path).
    "drive-city": replace(_DRIVE, seed=12, route_name="city", street_half_width_m=10.0, frames=450, sessions=6,
                          extra_queries=(4, 5), conditions=("winter", "low-sun", "rain", "dusk", "night-traffic",
                                                            "fog"),
                          speeds_mps=(28.0, 14.0, 10.0, 6.0, 14.0, 20.0)),
    # A short old-town path for tests: the fast winter query, a night query and two references.
    "drive-tiny": replace(_DRIVE, seed=13, route_name="oldtown-short", frames=40, sessions=4, extra_queries=(3,),
                          conditions=("winter", "low-sun", "rain", "night-traffic"),
                          speeds_mps=(28.0, 20.0, 16.0, 24.0)),
}


def rig() -> StereoRig:
    """The rectified 4Seasons stereo rig: cam1 is cam0 shifted 0.3005 m along +x."""
    cam = PinholeCamera(width=IMAGE_WIDTH, height=IMAGE_HEIGHT, fx=FX, fy=FY, cx=CX, cy=CY)
    cam1_from_cam0 = np.eye(4)
    cam1_from_cam0[0, 3] = -BASELINE_M
    return StereoRig(cam0=cam, cam1=cam, cam1_from_cam0=cam1_from_cam0)


def rng_stream(*keys: int) -> np.random.Generator:
    """A generator for one named purpose: independent streams per (seed, purpose, index...)."""
    return np.random.default_rng(np.random.SeedSequence([int(k) for k in keys]))


# Purposes of the random streams (stable numbers: changing one changes that part only).
R_ROUTE, R_BUILDINGS, R_POSTS, R_SPOTS, R_SESSION, R_CARS, R_DRIFT = range(1, 8)
R_NMEA = 9


# ----------------------------------------------------------------------------- route


def _wrap_pi(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2.0 * np.pi) - np.pi


@dataclass(frozen=True, kw_only=True)
class Route:
    """A street route of constant-curvature pieces in the ENU plane, with its facade offsets."""

    start_xy: tuple[float, float]
    start_heading_rad: float
    lengths_m: tuple[float, ...]
    curvatures_per_m: tuple[float, ...]
    half_width_left_m: float
    half_width_right_m: float
    s0: np.ndarray = field(init=False, repr=False)
    p0: np.ndarray = field(init=False, repr=False)
    th0: np.ndarray = field(init=False, repr=False)
    center: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        lengths = np.asarray(self.lengths_m, np.float64)
        kappa = np.asarray(self.curvatures_per_m, np.float64)
        if lengths.ndim != 1 or lengths.shape != kappa.shape or len(lengths) == 0 or np.any(lengths <= 0):
            raise SynthError("route: lengths and curvatures must be equal-length lists of positive lengths")
        w = max(self.half_width_left_m, self.half_width_right_m)
        if np.any(np.abs(kappa) * (w + 2.0) >= 1.0):
            raise SynthError(f"route: a curve is tighter than the street (radius must exceed {w + 2.0:.1f} m)")
        if np.any(np.abs(kappa * lengths) > 2.6):
            raise SynthError("route: an arc turns more than 150 degrees; split it into pieces")
        j = len(lengths)
        s0 = np.concatenate([[0.0], np.cumsum(lengths)[:-1]])
        p0 = np.zeros((j, 2))
        th0 = np.zeros(j)
        center = np.full((j, 2), np.nan)
        p = np.asarray(self.start_xy, np.float64)
        th = float(self.start_heading_rad)
        for i in range(j):
            p0[i], th0[i] = p, th
            k, ln = kappa[i], lengths[i]
            if k == 0.0:
                p = p + ln * np.array([math.cos(th), math.sin(th)])
            else:
                c = p + (1.0 / k) * np.array([-math.sin(th), math.cos(th)])
                center[i] = c
                th2 = th + k * ln
                p = c + (1.0 / k) * np.array([math.sin(th2), -math.cos(th2)])
            th = th + k * ln
        object.__setattr__(self, "s0", s0)
        object.__setattr__(self, "p0", p0)
        object.__setattr__(self, "th0", th0)
        object.__setattr__(self, "center", center)

    @property
    def kappa(self) -> np.ndarray:
        """(J,) curvature of each piece (1/m, positive turns left)."""
        return np.asarray(self.curvatures_per_m, np.float64)

    @property
    def lengths(self) -> np.ndarray:
        """(J,) length of each piece (m)."""
        return np.asarray(self.lengths_m, np.float64)

    @property
    def length_m(self) -> float:
        """Total route length (m)."""
        return float(np.sum(self.lengths))

    def piece_of(self, s: np.ndarray) -> np.ndarray:
        """Index of the piece holding arc length `s` (clamped to the route)."""
        return np.clip(np.searchsorted(self.s0, np.asarray(s, np.float64), side="right") - 1, 0, len(self.s0) - 1)

    def frame_at(self, s: np.ndarray, l: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """ENU xy (N, 2), route heading (N,) and curvature (N,) at route coordinates (s, l)."""
        s = np.atleast_1d(np.asarray(s, np.float64))
        l = np.broadcast_to(np.asarray(l, np.float64), s.shape)
        j = self.piece_of(s)
        sig = s - self.s0[j]
        k = self.kappa[j]
        th = self.th0[j] + k * sig
        straight = k == 0.0
        safe_k = np.where(straight, 1.0, k)
        arc_xy = self.center[j] + ((1.0 / safe_k) - l)[:, None] * np.stack([np.sin(th), -np.cos(th)], axis=1)
        t = np.stack([np.cos(self.th0[j]), np.sin(self.th0[j])], axis=1)
        n = np.stack([-np.sin(self.th0[j]), np.cos(self.th0[j])], axis=1)
        line_xy = self.p0[j] + sig[:, None] * t + l[:, None] * n
        xy = np.where(straight[:, None], line_xy, arc_xy)
        return xy, th, k

    def locate_in_piece(self, xy: np.ndarray, j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Route coordinates (s, l) of ENU points `xy` (N, 2) expressed in pieces `j` (N,)."""
        j = np.asarray(j)
        s_out = np.empty(len(j))
        l_out = np.empty(len(j))
        for jj in range(int(j.min()), int(j.max()) + 1) if len(j) else ():
            m = j == jj
            if not m.any():
                continue
            p = xy[m]
            k, th = self.kappa[jj], self.th0[jj]
            if k == 0.0:
                d = p - self.p0[jj]
                sig = d[:, 0] * math.cos(th) + d[:, 1] * math.sin(th)
                lat = -d[:, 0] * math.sin(th) + d[:, 1] * math.cos(th)
            else:
                v = p - self.center[jj]
                sg = math.copysign(1.0, k)
                phi = np.arctan2(sg * v[:, 0], -sg * v[:, 1])
                half = 0.5 * k * self.lengths[jj]
                sig = (_wrap_pi(phi - th - half) + half) / k
                lat = 1.0 / k - sg * np.hypot(v[:, 0], v[:, 1])
            s_out[m] = self.s0[jj] + sig
            l_out[m] = lat
        return s_out, l_out

    def locate(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Route coordinates (s, l) of ENU points (N, 2): the piece where the point lies in the street."""
        xy = np.atleast_2d(np.asarray(xy, np.float64))
        n, jn = len(xy), len(self.s0)
        jj = np.repeat(np.arange(jn)[None, :], n, axis=0).ravel()
        s, l = self.locate_in_piece(np.repeat(xy, jn, axis=0), jj)
        s, l = s.reshape(n, jn), l.reshape(n, jn)
        inside = (s >= self.s0[None, :] - 1e-9) & (s <= (self.s0 + self.lengths)[None, :] + 1e-9)
        cost = np.where(inside, np.abs(l), np.inf)
        best = np.argmin(cost, axis=1)
        if not np.all(np.isfinite(cost[np.arange(n), best])):
            raise SynthError("route: a point is beyond the ends of the route")
        return s[np.arange(n), best], l[np.arange(n), best]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (stored in scene.json so a route from a trajectory file needs no file later)."""
        return {"start_xy": list(self.start_xy), "start_heading_rad": self.start_heading_rad,
                "lengths_m": list(self.lengths_m), "curvatures_per_m": list(self.curvatures_per_m),
                "half_width_left_m": self.half_width_left_m, "half_width_right_m": self.half_width_right_m}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Route":
        """Inverse of :meth:`to_dict`."""
        return cls(start_xy=(float(d["start_xy"][0]), float(d["start_xy"][1])),
                   start_heading_rad=float(d["start_heading_rad"]),
                   lengths_m=tuple(float(v) for v in d["lengths_m"]),
                   curvatures_per_m=tuple(float(v) for v in d["curvatures_per_m"]),
                   half_width_left_m=float(d["half_width_left_m"]), half_width_right_m=float(d["half_width_right_m"]))


def _route_overlaps(route: Route) -> float | None:
    """Arc length where the street first runs into an earlier part of itself, or None."""
    s = np.arange(0.0, route.length_m, 2.0)
    xy, _, _ = route.frame_at(s, np.zeros_like(s))
    clear = route.half_width_left_m + route.half_width_right_m + 6.0
    for i in range(len(s)):
        far = s < s[i] - 3.0 * clear
        if np.any(far) and np.min(np.hypot(*(xy[far] - xy[i]).T)) < clear:
            return float(s[i])
    return None


def _procedural_route(cfg: SynthConfig, length_m: float) -> Route:
    """Lines and arcs (radius 40-90 m, 20-60 degrees) that keep the street from folding onto itself."""
    w = cfg.street_half_width_m
    for attempt in range(50):
        rng = rng_stream(cfg.seed, R_ROUTE, attempt)
        lengths = [rng.uniform(ROUTE_MARGIN_M + 5.0, ROUTE_MARGIN_M + 30.0)]
        kappas = [0.0]
        heading = 0.0
        while float(np.sum(lengths)) < length_m:
            radius = rng.uniform(max(40.0, w + 25.0), 90.0)
            angle = math.radians(rng.uniform(20.0, 60.0))
            sign = rng.choice([-1.0, 1.0])
            if abs(heading + sign * angle) > math.radians(95.0):
                sign = -sign
            heading += sign * angle
            lengths += [radius * angle, rng.uniform(20.0, 70.0)]
            kappas += [sign / radius, 0.0]
        # Trim the last pieces to the exact length.
        while float(np.sum(lengths[:-1])) >= length_m:
            lengths.pop(), kappas.pop()
        lengths[-1] -= float(np.sum(lengths)) - length_m
        start_heading = rng.uniform(-np.pi, np.pi)
        route = Route(start_xy=(0.0, 0.0), start_heading_rad=float(start_heading), lengths_m=tuple(lengths),
                      curvatures_per_m=tuple(kappas), half_width_left_m=w, half_width_right_m=w)
        if _route_overlaps(route) is None:
            # Centre the route on the anchor, with a small seeded offset.
            mid, _, _ = route.frame_at(np.array([0.5 * route.length_m]), np.zeros(1))
            off = rng.uniform(-20.0, 20.0, 2) - mid[0]
            return replace(route, start_xy=(float(off[0]), float(off[1])))
    raise SynthError(f"could not lay a non-overlapping route of {length_m:.0f} m; try another --seed")


def route_from_trajectory(path: Path | str, cfg: SynthConfig, length_m: float) -> Route:
    """A route along the path of a `t tx ty tz ...` trajectory file (e.g. a 4Seasons GT export).

    The path is resampled every metre, its heading smoothed (sigma 4 m) and cut into 10 m pieces
    of constant curvature; it is cropped where the street would run into itself and to the
    length the scene needs, and extended by straight margins at both ends.
    """
    p = Path(path)
    try:
        rows = np.loadtxt(p, comments="#", ndmin=2)
    except (OSError, ValueError) as exc:
        raise SynthError(f"--trajectory {p}: cannot read a 't tx ty tz ...' table ({exc})") from exc
    if rows.shape[1] < 4 or rows.shape[0] < 10:
        raise SynthError(f"--trajectory {p}: expected at least 10 lines of 't tx ty tz ...', got {rows.shape}")
    return route_from_path(rows[:, 1:3], cfg, length_m, source=f"--trajectory {p}")


def route_from_path(xy: np.ndarray, cfg: SynthConfig, length_m: float, *, source: str = "path",
                    piece_m: int = 10, merge_per_m: float = 0.0) -> Route:
    """A route along the positions `xy` (N, 2) of a drive (metres); see :func:`route_from_trajectory`.

    Headings come from the direction of travel between the positions, never from orientations.
    `piece_m` is the length of the constant-curvature pieces; with `merge_per_m` > 0, neighbouring
    pieces whose curvatures differ by less than that become one piece of their mean curvature
    (the same total turn): fewer pieces, and the ray caster's cost grows with their number.
    """
    from scipy.ndimage import gaussian_filter1d

    xy = np.asarray(xy, np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) < 10:
        raise SynthError(f"{source}: {xy.shape=} but expected (N >= 10, 2) positions")
    step = np.hypot(*np.diff(xy, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(step)])
    if s[-1] < 50.0:
        raise SynthError(f"{source}: the path is only {s[-1]:.1f} m long; need at least 50 m")
    keep = np.concatenate([[True], step > 1e-6])
    s_u, xy_u = s[keep], xy[keep]
    grid = np.arange(0.0, s_u[-1], 1.0)
    gx, gy = np.interp(grid, s_u, xy_u[:, 0]), np.interp(grid, s_u, xy_u[:, 1])
    heading = np.unwrap(np.arctan2(np.diff(gy), np.diff(gx)))
    heading = gaussian_filter1d(heading, 4.0, mode="nearest")
    w = cfg.street_half_width_m
    kmax = 1.0 / (w + 12.0)
    piece = piece_m
    turn = np.clip((heading[piece::piece] - heading[:-piece:piece]) / piece, -kmax, kmax)
    n_pieces = min(len(turn), int(np.ceil((length_m - 2 * ROUTE_MARGIN_M) / piece)))
    lengths = [ROUTE_MARGIN_M] + [float(piece)] * n_pieces
    kappas = [0.0] + [float(k) for k in turn[:n_pieces]]
    if merge_per_m > 0:
        merged_l, merged_k = lengths[:1], kappas[:1]
        for ln, k in zip(lengths[1:], kappas[1:]):
            if len(merged_l) > 1 and abs(k - merged_k[-1]) < merge_per_m:
                total = merged_l[-1] + ln
                merged_k[-1] = (merged_k[-1] * merged_l[-1] + k * ln) / total
                merged_l[-1] = total
            else:
                merged_l.append(ln)
                merged_k.append(k)
        lengths, kappas = merged_l, merged_k
    while True:  # crop the path before the street would run into an earlier part of itself
        route = Route(start_xy=(0.0, 0.0), start_heading_rad=float(heading[0]),
                      lengths_m=tuple(lengths + [ROUTE_MARGIN_M]), curvatures_per_m=tuple(kappas + [0.0]),
                      half_width_left_m=w, half_width_right_m=w)
        hit = _route_overlaps(route)
        if hit is None:
            break
        cut = int(np.searchsorted(route.s0, hit - ROUTE_MARGIN_M - 2 * w, side="right")) - 1
        if cut < 4 or cut >= len(lengths):
            raise SynthError(f"{source}: the path turns back onto itself within its first metres")
        lengths, kappas = lengths[:cut], kappas[:cut]
    mid, _, _ = route.frame_at(np.array([0.5 * route.length_m]), np.zeros(1))
    return replace(route, start_xy=(float(-mid[0, 0]), float(-mid[0, 1])))


# ----------------------------------------------------------------------------- objects


@dataclass(frozen=True, kw_only=True)
class ObjectSet:
    """Vertical boxes (parked cars) and cylinders (posts) standing on the ground, in ENU."""

    box_center: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    box_heading: np.ndarray = field(default_factory=lambda: np.zeros(0))
    box_half_length: np.ndarray = field(default_factory=lambda: np.zeros(0))
    box_half_width: np.ndarray = field(default_factory=lambda: np.zeros(0))
    box_height: np.ndarray = field(default_factory=lambda: np.zeros(0))
    box_style: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))  # kind, albedo, texture seed, resident
    cyl_center: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    cyl_radius: np.ndarray = field(default_factory=lambda: np.zeros(0))
    cyl_height: np.ndarray = field(default_factory=lambda: np.zeros(0))
    cyl_style: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # kind (0 lamp, 1 sign), albedo

    @property
    def num_boxes(self) -> int:
        """Number of boxes."""
        return int(self.box_center.shape[0])

    @property
    def num_cylinders(self) -> int:
        """Number of cylinders."""
        return int(self.cyl_center.shape[0])


def _posts(cfg: SynthConfig, route: Route) -> ObjectSet:
    """Static lamp posts (every 24-34 m, alternating sides) and sign posts."""
    rng = rng_stream(cfg.seed, R_POSTS)
    rows = []  # (s, l, radius, height, kind: 0 lamp, 1 sign)
    s, side = rng.uniform(5.0, 15.0), 1.0
    while s < route.length_m - 5.0:
        rows.append((s, side * LAMP_L_M, 0.09, 5.6, 0.0))
        side, s = -side, s + rng.uniform(24.0, 34.0)
    s = rng.uniform(10.0, 30.0)
    while s < route.length_m - 5.0:
        rows.append((s, rng.choice([-1.0, 1.0]) * (LAMP_L_M - 0.15), 0.035, 2.7, 1.0))
        s += rng.uniform(25.0, 60.0)
    if not rows:
        return ObjectSet()
    r = np.array(rows)
    xy, _, _ = route.frame_at(r[:, 0], r[:, 1])
    albedo = rng.uniform(60, 150, len(r))
    return ObjectSet(cyl_center=xy, cyl_radius=r[:, 2], cyl_height=r[:, 3], cyl_style=np.stack([r[:, 4], albedo], 1))


def _parking_spots(cfg: SynthConfig, route: Route) -> tuple[np.ndarray, np.ndarray]:
    """(s, side) of the parking spots along both curbs (6 m pitch, gaps for driveways)."""
    rng = rng_stream(cfg.seed, R_SPOTS)
    spots = []
    for side in (1.0, -1.0):
        s = rng.uniform(4.0, 10.0)
        while s < route.length_m - 4.0:
            spots.append((s, side))
            s += rng.uniform(5.6, 6.6) if rng.random() > 0.12 else rng.uniform(9.0, 16.0)
    arr = np.array(spots).reshape(-1, 2)
    return arr[:, 0], arr[:, 1]


def _session_cars(cfg: SynthConfig, route: Route, spots: tuple[np.ndarray, np.ndarray], session: int,
                  no_parking: tuple[float, float] | None = None) -> ObjectSet:
    """Parked cars of one session: residents (same car, same spot, often present) and visitors."""
    spot_s, spot_side = spots
    rng_s = rng_stream(cfg.seed, R_CARS, session)
    rows = []  # (s, l, heading offset, half length, half width, height, kind, albedo, texture seed, resident)
    for i, (s, side) in enumerate(zip(spot_s, spot_side)):
        if no_parking is not None and no_parking[0] - 3.0 <= s <= no_parking[1] + 3.0:
            continue
        resident = rng_stream(cfg.seed, R_CARS, 10_000, i)  # the same car every time it is there
        has_resident = resident.random() < 0.5
        car, jitter = resident.random(6), resident.random(3) - 0.5
        u = rng_s.random(2)
        if has_resident and u[0] < 0.8:
            is_res = 1.0
        elif u[1] < 0.45:
            car, jitter, is_res = rng_s.random(6), rng_s.random(3) - 0.5, 0.0
        else:
            continue
        van = car[0] < 0.12
        length = 5.3 if van else 3.9 + 0.9 * car[1]
        width = 2.0 if van else 1.74 + 0.14 * car[2]
        height = 2.25 if van else 1.42 + 0.18 * car[3]
        kind = 2.0 if van else (1.0 if car[1] < 0.35 else 0.0)
        rows.append((s + 0.4 * jitter[0], side * (PARKING_L_M + 0.15 * jitter[1]), math.radians(3.0) * jitter[2],
                     0.5 * length, 0.5 * width, height, kind, 40.0 + 190.0 * car[4], float(int(car[5] * 1e6)), is_res))
    if not rows:
        return ObjectSet()
    r = np.array(rows)
    xy, th, _ = route.frame_at(r[:, 0], r[:, 1])
    return ObjectSet(box_center=xy, box_heading=th + r[:, 2], box_half_length=r[:, 3], box_half_width=r[:, 4],
                     box_height=r[:, 5], box_style=r[:, 6:10])


FENCE_KIND = 3.0  # box_style kind of a construction fence segment (0 car, 1 hatchback, 2 van)
TRUCK_KIND = 4.0  # the construction truck driving ahead through a session's construction stretch
TRUCK_HALF_LENGTH_M, TRUCK_HALF_WIDTH_M, TRUCK_HEIGHT_M = 4.0, 1.27, 3.5


def _construction_fences(cfg: SynthConfig, route: Route, stretch: tuple[float, float], session: int) -> ObjectSet:
    """Hoarding along both curbs of a construction stretch: 2.3 m high, in 5 m straight segments."""
    a, b = stretch
    n = max(1, int(math.ceil((b - a) / 5.0)))
    edges = np.linspace(a, b, n + 1)
    mid = 0.5 * (edges[:-1] + edges[1:])
    length = np.diff(edges) + 0.05  # a little overlap so no gaps open on curves
    s_all = np.concatenate([mid, mid])
    l_all = np.concatenate([np.full(n, PARKING_L_M + 0.3), np.full(n, -PARKING_L_M - 0.3)])
    xy, th, _ = route.frame_at(s_all, l_all)
    seeds = rng_stream(cfg.seed, R_CARS, 20_000 + session).integers(0, 1_000_000, 2 * n).astype(float)
    style = np.stack([np.full(2 * n, FENCE_KIND), np.full(2 * n, 150.0), seeds, np.zeros(2 * n)], axis=1)
    return ObjectSet(box_center=xy, box_heading=th, box_half_length=0.5 * np.concatenate([length, length]),
                     box_half_width=np.full(2 * n, 0.06), box_height=np.full(2 * n, 2.3), box_style=style)


def _glare(route: Route, stretch: tuple[float, float], s: np.ndarray) -> dict[str, np.ndarray]:
    """Where a sunlit session's camera is blinded: its whole construction stretch, and from where.

    The new glass curtain wall of the site's finished wing mirrors the afternoon sun straight
    down this stretch of street. A mirrored sun is at infinity: a fixed ENU direction, halfway
    between the extreme street headings in the stretch (so the view down the street stays close
    to it on a curve), GLARE_ELEVATION_DEG up (above the truck ahead). It is
    seen only from inside the stretch (before and after it the mirror faces away). In the images
    it saturates everything within about 20 degrees of that direction, which is exactly where the
    camera sees the unchanged street beyond the site; so the session's map keeps nothing a query
    inside the stretch could match, neither the site (re-textured) nor the view down the street
    (burnt out). The map of a session without the glare sees that far view, which is how it
    localizes queries deep inside a construction stretch.
    """
    _, th, _ = route.frame_at(np.linspace(stretch[0], stretch[1], 50), np.zeros(50))
    th = np.unwrap(th)
    az, el = 0.5 * (th.min() + th.max()), math.radians(GLARE_ELEVATION_DEG)
    direction = np.array([math.cos(az) * math.cos(el), math.sin(az) * math.cos(el), math.sin(el)])
    return dict(glare_active=(s >= stretch[0]) & (s <= stretch[1]), glare_dir_enu=direction)


def _merge(a: ObjectSet, b: ObjectSet) -> ObjectSet:
    """Union of two object sets (boxes of `b` after those of `a`, same for cylinders)."""
    return ObjectSet(**{f.name: np.concatenate([getattr(a, f.name), getattr(b, f.name)]) for f in fields(ObjectSet)})


# ----------------------------------------------------------------------------- sessions


@dataclass(frozen=True, kw_only=True)
class SessionPlan:
    """One recording: condition, drive (per frame), world frame, GNSS/VIO sampling and its own cars."""

    index: int
    name: str
    role: str
    condition: str
    lane_offset_m: float
    coverage_s_m: tuple[float, float]
    hard_stretch_s_m: tuple[float, float] | None
    frame_ns: np.ndarray = field(repr=False)
    s_m: np.ndarray = field(repr=False)
    l_m: np.ndarray = field(repr=False)
    speed_mps: np.ndarray = field(repr=False)
    enu_from_cam0: np.ndarray = field(repr=False)
    keyframes: np.ndarray = field(repr=False)
    vio_frames: np.ndarray = field(repr=False)
    gnss_scale: float
    transforms_tq: dict[str, tuple[tuple[float, ...], tuple[float, ...]]] = field(repr=False)
    enu_from_world: np.ndarray = field(repr=False)
    objects: ObjectSet = field(repr=False)
    sun_azimuth_rad: float = 0.0
    sun_elevation_rad: float = 0.0
    truck_active: np.ndarray | None = field(default=None, repr=False)  # (F,) bool: a truck drives ahead
    truck_xy: np.ndarray | None = field(default=None, repr=False)      # (F, 2) its centre
    truck_heading: np.ndarray | None = field(default=None, repr=False)  # (F,)
    glare_active: np.ndarray | None = field(default=None, repr=False)  # (F,) bool: sun glare in the image
    glare_dir_enu: np.ndarray | None = field(default=None, repr=False)  # (3,) unit direction to the glare source
    # Drive family: a query without GNSS files (its truth goes to a separate folder), the real speed
    # profile the drive follows, and where a low sun stands in the open sky (not behind a building).
    blind: bool = False
    speed_profile: str | None = None
    sun_visible: np.ndarray | None = field(default=None, repr=False)  # (F,) bool: the sun's ray reaches the sky

    @property
    def num_frames(self) -> int:
        """Number of frames (times.txt lines)."""
        return int(self.frame_ns.shape[0])

    def objects_with_truck(self, frame: int | None) -> ObjectSet:
        """The session's objects, plus the truck ahead at `frame` (None: the truck at its first position).

        The truck, when the session has one, is the last box, so box indices of the parked cars
        and fences are the same with and without it.
        """
        if self.truck_active is None:
            return self.objects
        if frame is None:
            k = int(np.argmax(self.truck_active))
        else:
            if not 0 <= frame < self.num_frames:
                raise SynthError(f"frame {frame} out of range 0..{self.num_frames - 1} of session {self.name}")
            if not self.truck_active[frame]:
                return self.objects
            k = frame
        return _merge(self.objects, ObjectSet(
            box_center=self.truck_xy[k:k + 1], box_heading=self.truck_heading[k:k + 1],
            box_half_length=np.array([TRUCK_HALF_LENGTH_M]), box_half_width=np.array([TRUCK_HALF_WIDTH_M]),
            box_height=np.array([TRUCK_HEIGHT_M]), box_style=np.array([[TRUCK_KIND, 200.0, 4242.0 + self.index, 0.0]])))


def _berlin_utc_offset_h(utc: _dt.datetime) -> int:
    """CET/CEST offset of Munich local time (EU rule: last Sundays of March and October, 01:00 UTC)."""
    def last_sunday(year: int, month: int) -> _dt.datetime:
        d = _dt.datetime(year, month, 31, 1, 0, tzinfo=_dt.timezone.utc)
        return d - _dt.timedelta(days=(d.weekday() + 1) % 7)

    return 2 if last_sunday(utc.year, 3) <= utc < last_sunday(utc.year, 10) else 1


_CONDITION_TIME = {  # condition -> (year, month, first day, local hour range)
    "day": (2020, 7, 1, (12.5, 15.0)),
    "overcast": (2020, 10, 1, (10.0, 12.0)),
    "dusk": (2020, 12, 1, (16.2, 16.6)),
    "night": (2020, 11, 2, (19.5, 21.5)),
    "snow": (2021, 1, 5, (11.0, 13.0)),
    "low-sun": (2020, 8, 3, (19.3, 19.9)),
    "rain": (2020, 10, 5, (14.0, 16.5)),
    "fog": (2020, 11, 2, (8.5, 10.0)),
    "winter": (2021, 2, 1, (10.0, 12.5)),
    "night-traffic": (2021, 3, 1, (20.0, 22.5)),
}


def _session_start(index: int, condition: str, rng: np.random.Generator) -> tuple[int, str]:
    """(first frame ns on a 10 ms grid, recording folder name in Munich local time)."""
    year, month, day0, (h0, h1) = _CONDITION_TIME[condition]
    day = day0 + (index * 3 + int(rng.integers(0, 3))) % 24
    hour = rng.uniform(h0, h1)
    local = _dt.datetime(year, month, day, tzinfo=_dt.timezone.utc) + _dt.timedelta(hours=hour)
    local = local.replace(microsecond=int(rng.integers(0, 100)) * 10_000)
    utc = local - _dt.timedelta(hours=_berlin_utc_offset_h(local - _dt.timedelta(hours=1)))
    start_ns = int(round(utc.timestamp() * 100)) * 10_000_000
    name_time = _dt.datetime.fromtimestamp(start_ns / 1e9, tz=_dt.timezone.utc)
    name_time += _dt.timedelta(hours=_berlin_utc_offset_h(name_time))
    return start_ns, "recording_" + name_time.strftime("%Y-%m-%d_%H-%M-%S")


def _coverage_and_stretch(k: int, drive: tuple[float, float]) -> tuple[tuple[float, float], tuple[float, float]]:
    """Coverage and hard (re-textured) stretch of the k-th reference, as fractions laid on the drive.

    The first reference covers everything, the second the first 70 %, the third the last 70 %;
    the hard stretches are disjoint and each lies where another reference has no hard stretch.
    """
    a, b = drive
    cover = [(0.0, 1.0), (0.0, 0.7), (0.3, 1.0)]
    stretch = [(0.38, 0.63), (0.05, 0.30), (0.70, 0.95)]
    if k < 3:
        c, h = cover[k], stretch[k]
    else:
        # Further references: full or a long part, hard stretch outside the first reference's one.
        slots = [(0.05, 0.30), (0.70, 0.95), (0.12, 0.36), (0.66, 0.90)]
        h = slots[(k - 3) % len(slots)]
        c = (0.0, 1.0) if (k - 3) % 2 == 0 else (max(0.0, h[0] - 0.2), min(1.0, h[1] + 0.2))
    lerp = lambda f: a + f * (b - a)  # noqa: E731
    return (lerp(c[0]), lerp(c[1])), (lerp(h[0]), lerp(h[1]))


_REF_LANE_OFFSETS = (0.9, -0.6, 1.6, 0.3, -0.3, 1.2)  # lane of the k-th reference, from the right lane's centre


def _drive(cfg: SynthConfig, coverage: tuple[float, float], lane: float,
           rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-frame (t_s, s, l, speed) of a drive over `coverage`: speed 5-10 m/s, a slow lateral weave."""
    v0 = float(np.clip(cfg.mean_speed_mps + rng.uniform(-0.8, 0.8), 3.0, 15.0))
    amp = rng.uniform(0.25, 0.55, 3) * min(1.0, (v0 - 2.5) / 2.5)
    omega = 2 * np.pi / rng.uniform([25.0, 11.0, 6.0], [45.0, 20.0, 10.0])
    phase = rng.uniform(0, 2 * np.pi, 3)

    def s_of_t(t: np.ndarray) -> np.ndarray:  # the integral of the speed profile below
        wave = np.cos(omega[:, None] * t + phase[:, None]) - np.cos(phase[:, None])
        return coverage[0] + v0 * t - np.sum(amp[:, None] / omega[:, None] * wave, axis=0)

    dt = 1.0 / cfg.frame_rate_hz
    n_max = int(np.ceil((coverage[1] - coverage[0]) / max(v0 - amp.sum(), 1.0) / dt)) + 2
    t = np.arange(n_max) * dt
    s = s_of_t(t)
    t, s = t[s <= coverage[1]], s[s <= coverage[1]]
    speed = v0 + np.sum(amp[:, None] * np.sin(omega[:, None] * t + phase[:, None]), axis=0)
    w_amp, w_om, w_ph = rng.uniform(0.05, 0.15), 2 * np.pi / rng.uniform(8.0, 16.0), rng.uniform(0, 2 * np.pi)
    l = lane + w_amp * np.sin(w_om * t + w_ph)
    return t, s, l, speed


def _cam0_poses(route: Route, t: np.ndarray, s: np.ndarray, l: np.ndarray, speed: np.ndarray,
                cam_height: np.ndarray) -> np.ndarray:
    """(F, 4, 4) ENU poses of the level cam0 (forward along the velocity, left of the rig centre)."""
    xy, th, k = route.frame_at(s, l)
    l_dot = np.gradient(l, t) if len(t) > 1 else np.zeros_like(l)
    yaw = th + np.arctan2(l_dot, speed * (1.0 - k * l))
    out = np.zeros((len(s), 4, 4))
    right = np.stack([np.sin(yaw), -np.cos(yaw), np.zeros_like(yaw)], axis=1)
    fwd = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], axis=1)
    down = np.broadcast_to(np.array([0.0, 0.0, -1.0]), right.shape)
    out[:, :3, 0], out[:, :3, 1], out[:, :3, 2] = right, down, fwd
    centre = np.concatenate([xy, cam_height[:, None]], axis=1)
    out[:, :3, 3] = centre - 0.5 * BASELINE_M * right
    out[:, 3, 3] = 1.0
    return out


def _quantized(transform: np.ndarray) -> tuple[tuple[float, ...], tuple[float, ...], np.ndarray]:
    """(t, q_xyzw) rounded as Transformations.txt writes them (6 decimals) and the transform they mean."""
    t, q = tq_from_transform(transform)
    t6 = tuple(float(f"{v:.6f}") for v in t)
    q6 = tuple(float(f"{v:.6f}") for v in q)
    return t6, q6, transform_from_tq(np.array(t6), np.array(q6), normalize=True)


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# Camera from IMU of the real rig (Transformations.txt of the sample); the synthetic rig has no IMU
# stream, the block is written so the file has every block of the real one.
_TS_CAM_IMU_TQ = ((0.175412, 0.003689, -0.058106), (-0.007202, 0.708623, -0.705546, -0.002350))


def _world_frame(anchor: GeodeticAnchor, enu_from_cam0_first: np.ndarray, rng: np.random.Generator) -> tuple[
        float, dict[str, tuple[tuple[float, ...], tuple[float, ...]]], np.ndarray]:
    """GNSS scale, the Transformations.txt blocks and the exact metric enu_from_world they define.

    The world frame is gravity aligned with a random yaw and an origin within 2 m of the first
    cam0 position. transform_e_gpsw is the ENU frame at the first cam0 position (as in the real
    file), transform_S_AS a small tilt that transform_w_gpsw compensates. Every block is rounded
    to the 6 decimals of the file first; enu_from_world is computed from the rounded blocks, so
    the file is the exact truth.
    """
    scale = float(f"{rng.uniform(0.95, 1.05):.6f}")
    yaw = rng.uniform(-np.pi, np.pi)
    origin = enu_from_cam0_first[:3, 3] + np.concatenate([rng.uniform(-2.0, 2.0, 2), rng.uniform(-0.3, 0.3, 1)])
    enu_from_world_nominal = make_transform(_rot_z(yaw), origin)
    ecef_from_enu = anchor.ecef_from_map
    gps_ecef = ecef_from_enu[:3, :3] @ enu_from_cam0_first[:3, 3] + ecef_from_enu[:3, 3]
    lat, lon, _ = geodetic_from_ecef(gps_ecef)
    ecef_from_gpsw = make_transform(enu_from_ecef_rotation(lat, lon).T, gps_ecef)
    tilt_axis = rng.normal(size=3) * np.array([1.0, 1.0, 0.3])
    tilt = math.radians(rng.uniform(0.3, 2.0)) * tilt_axis / np.linalg.norm(tilt_axis)
    s_from_as = make_transform(Rotation.from_rotvec(tilt).as_matrix(), np.zeros(3))
    t_sas, q_sas, T_sas = _quantized(s_from_as)  # noqa: N806 - names of the file
    t_eg, q_eg, T_eg = _quantized(ecef_from_gpsw)  # noqa: N806
    world_from_gpsw = invert_transform(enu_from_world_nominal) @ anchor.map_from_ecef @ T_eg
    t_wg, q_wg, T_wg = _quantized(T_sas @ world_from_gpsw)  # noqa: N806
    enu_from_world = anchor.map_from_ecef @ T_eg @ invert_transform(T_wg) @ T_sas
    blocks = {
        "transform_S_AS": (t_sas, q_sas),
        "TS_cam_imu": _TS_CAM_IMU_TQ,
        "transform_w_gpsw": (t_wg, q_wg),
        "transform_gps_imu": ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)),
        "transform_e_gpsw": (t_eg, q_eg),
    }
    return scale, blocks, enu_from_world


def _keyframes_and_vio(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Keyframes every 2nd-4th frame from frame 1; VIO on every frame but the first and ~1 % others."""
    keys, k = [], 1
    while k < n:
        keys.append(k)
        k += int(rng.choice([2, 3, 3, 4]))
    key_arr = np.array(keys, np.int64)
    others = np.setdiff1d(np.arange(1, n), key_arr)
    n_drop = min(len(others), max(1 if n > 20 else 0, int(round(0.01 * n))))
    drop = rng.choice(others, size=n_drop, replace=False) if n_drop else np.zeros(0, np.int64)
    vio = np.setdiff1d(np.arange(1, n), drop)
    return key_arr, vio.astype(np.int64)


@dataclass(frozen=True, kw_only=True)
class Scene:
    """The generated scene: configuration, ENU anchor, route, buildings, static objects and sessions."""

    config: SynthConfig
    anchor: GeodeticAnchor
    route: Route
    building_s0: tuple[np.ndarray, np.ndarray] = field(repr=False)      # left, right: block starts (m)
    building_height: tuple[np.ndarray, np.ndarray] = field(repr=False)  # left, right: heights (m)
    posts: ObjectSet = field(repr=False)
    sessions: tuple[SessionPlan, ...] = ()
    building_kind: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False)  # drive: BLOCK_* per block

    def session(self, key: int | str) -> SessionPlan:
        """A session by index or recording name."""
        if isinstance(key, (int, np.integer)):
            if not 0 <= int(key) < len(self.sessions):
                raise SynthError(f"session index {key} out of range 0..{len(self.sessions) - 1}")
            return self.sessions[int(key)]
        for s in self.sessions:
            if s.name == key:
                return s
        raise SynthError(f"no session named {key!r}; have {[s.name for s in self.sessions]}")

    def objects(self, session: int | str | None) -> ObjectSet:
        """Objects standing in the street during `session` (posts only when None)."""
        return self.posts if session is None else self.session(session).objects

    def building_heights(self, side: np.ndarray, s: np.ndarray) -> np.ndarray:
        """Height (m) of the building at arc length `s` on `side` (0 left, 1 right)."""
        out = np.empty(np.shape(s))
        for k in (0, 1):
            m = side == k
            i = np.clip(np.searchsorted(self.building_s0[k], s[m], side="right") - 1, 0, len(self.building_s0[k]) - 1)
            out[m] = self.building_height[k][i]
        return out


def _buildings(cfg: SynthConfig, route: Route) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """Block starts and heights along each side: 9-26 m long, 8-19 m high."""
    blocks = []
    for side in (0, 1):
        rng = rng_stream(cfg.seed, R_BUILDINGS, side)
        s, rows = -rng.uniform(0.0, 10.0), []
        while s < route.length_m:
            rows.append((s, rng.uniform(8.0, 19.0)))
            s += rng.uniform(9.0, 26.0)
        blocks.append(np.array(rows))
    return (blocks[0][:, 0], blocks[1][:, 0]), (blocks[0][:, 1], blocks[1][:, 1])


def _unique_session_start(index: int, condition: str, rng: np.random.Generator, names: set[str]) -> tuple[int, str]:
    """`_session_start`, shifted by whole minutes until its recording name is not in `names` (then added)."""
    start_ns, name = _session_start(index, condition, rng)
    while name in names:  # two sessions in the same second: shift by a minute
        start_ns += 60_000_000_000
        name_time = _dt.datetime.strptime(name[10:], "%Y-%m-%d_%H-%M-%S") + _dt.timedelta(minutes=1)
        name = "recording_" + name_time.strftime("%Y-%m-%d_%H-%M-%S")
    names.add(name)
    return start_ns, name


def build_scene(cfg: SynthConfig, route: Route | None = None) -> Scene:
    """Lay out the whole scene and every session's drive from the config (deterministic)."""
    drive_len = cfg.frames / cfg.frame_rate_hz * cfg.mean_speed_mps
    if route is None:
        if cfg.trajectory:
            route = route_from_trajectory(cfg.trajectory, cfg, drive_len + 2 * ROUTE_MARGIN_M)
        elif cfg.route_name:
            route = route_from_path(path_xy(cfg.route_name), cfg, drive_len + 2 * ROUTE_MARGIN_M,
                                    source=f"route {cfg.route_name}", piece_m=REAL_ROUTE_PIECE_M,
                                    merge_per_m=REAL_ROUTE_MERGE_PER_M)
        else:
            route = _procedural_route(cfg, drive_len + 2 * ROUTE_MARGIN_M)
    anchor = GeodeticAnchor(lat_deg=cfg.anchor_lat_deg, lon_deg=cfg.anchor_lon_deg, height_m=cfg.anchor_height_m)
    if cfg.family == "drive":
        return _build_drive_scene(cfg, route, anchor)
    b_s0, b_h = _buildings(cfg, route)
    posts = _posts(cfg, route)
    spots = _parking_spots(cfg, route)
    drive = (ROUTE_MARGIN_M, route.length_m - ROUTE_MARGIN_M)
    conditions = cfg.session_conditions()
    sessions, names = [], set()
    ref_k = 0
    for i in range(cfg.sessions):
        rng = rng_stream(cfg.seed, R_SESSION, i)
        is_query = i in cfg.query_indices()
        if is_query:
            coverage, stretch, lane = drive, None, RIGHT_LANE_L_M + rng.uniform(-0.15, 0.15)
        else:
            coverage, stretch = _coverage_and_stretch(ref_k, drive)
            lane = RIGHT_LANE_L_M + _REF_LANE_OFFSETS[ref_k % len(_REF_LANE_OFFSETS)] + rng.uniform(-0.2, 0.2)
            ref_k += 1
        start_ns, name = _unique_session_start(i, conditions[i], rng, names)
        t, s, l, speed = _drive(cfg, coverage, lane, rng)
        if len(t) < 4:
            raise SynthError(f"session {i} has only {len(t)} frames; raise --frames (route too short)")
        cam_h = CAMERA_HEIGHT_M + 0.01 * np.sin(2 * np.pi * t / rng.uniform(2.0, 4.0))
        enu_from_cam0 = _cam0_poses(route, t, s, l, speed, cam_h)
        period_ns = int(round(1e9 / cfg.frame_rate_hz))
        frame_ns = start_ns + np.arange(len(t), dtype=np.int64) * period_ns
        keyframes, vio = _keyframes_and_vio(len(t), rng)
        scale, blocks, enu_from_world = _world_frame(anchor, enu_from_cam0[0], rng)
        objects = _merge(posts, _session_cars(cfg, route, spots, i, stretch))
        truck = {}
        if stretch is not None:
            objects = _merge(objects, _construction_fences(cfg, route, stretch, i))
            # Through its construction stretch this session follows a construction truck 7-9 m ahead
            # in its lane (it pulls out of the site at the start, turns back in 5 m before the end).
            active = (s >= stretch[0]) & (s <= stretch[1] - min(5.0, 0.3 * (stretch[1] - stretch[0])))
            gap = 8.0 + np.sin(2 * np.pi * t / rng.uniform(6.0, 10.0))
            txy, tth, _ = route.frame_at(s + gap + TRUCK_HALF_LENGTH_M, l)
            truck = dict(truck_active=active, truck_xy=txy, truck_heading=tth)
            if conditions[i] in GLARE_CONDITIONS:
                truck.update(_glare(route, stretch, s))
        sun_az, sun_el = rng.uniform(-np.pi, np.pi), math.radians(rng.uniform(38.0, 58.0))
        sessions.append(SessionPlan(
            index=i, name=name, role="query" if is_query else "reference", condition=conditions[i],
            lane_offset_m=float(lane), coverage_s_m=(float(coverage[0]), float(coverage[1])),
            hard_stretch_s_m=None if stretch is None else (float(stretch[0]), float(stretch[1])),
            frame_ns=frame_ns, s_m=s, l_m=l, speed_mps=speed, enu_from_cam0=enu_from_cam0,
            keyframes=keyframes, vio_frames=vio, gnss_scale=scale, transforms_tq=blocks,
            enu_from_world=enu_from_world, objects=objects, sun_azimuth_rad=float(sun_az),
            sun_elevation_rad=float(sun_el), blind=is_query and cfg.blind_queries, **truck))
    return Scene(config=cfg, anchor=anchor, route=route, building_s0=b_s0, building_height=b_h,
                 posts=posts, sessions=tuple(sessions))


def true_poses(scene: Scene, session: int | str) -> dict[int, np.ndarray]:
    """True ENU pose of cam0 (enu_from_cam0, 4x4) for every frame of `session`, keyed by frame ns."""
    plan = scene.session(session)
    return {int(ns): plan.enu_from_cam0[i].copy() for i, ns in enumerate(plan.frame_ns)}


# ----------------------------------------------------------------------------- the drive family

# Facade blocks of the drive family (Scene.building_kind): what stands along the street there.
BLOCK_CLASSIC, BLOCK_BRICK, BLOCK_GLASS, BLOCK_PLASTER, BLOCK_HEDGE, BLOCK_OPEN = range(6)
BLOCK_NAMES = ("classic", "brick", "glass", "plaster", "hedge", "open")
OPEN_BLOCKS = (BLOCK_HEDGE, BLOCK_OPEN)  # low: the sky shows above them (parks, lots, low walls)
# kind -> (weight in narrow streets, weight in wide ones, block length range m, height range m)
_BLOCK_TYPES = {
    BLOCK_CLASSIC: (0.30, 0.14, (9.0, 26.0), (9.0, 19.0)),
    BLOCK_BRICK: (0.24, 0.14, (8.0, 22.0), (8.0, 16.0)),
    BLOCK_GLASS: (0.07, 0.26, (20.0, 45.0), (13.0, 20.0)),
    BLOCK_PLASTER: (0.22, 0.14, (10.0, 30.0), (7.0, 15.0)),
    BLOCK_HEDGE: (0.10, 0.16, (15.0, 40.0), (1.3, 2.4)),
    BLOCK_OPEN: (0.07, 0.16, (12.0, 35.0), (0.8, 1.3)),
}
WIDE_STREET_HALF_WIDTH_M = 9.5
TREE_KIND = 2.0  # cyl_style kind of a tree trunk (0 lamp, 1 sign)
SPEED_MIN_MPS, SPEED_MAX_MPS = SPEED_RANGE_MPS["drive"]
# Gaps between GNSS keyframes (frames) and how often each occurs in the real sample's GNSSPoses.txt
# (2,874 keyframes over 10,030 frames of recording_2020-10-07_14-47-51: mean 3.5 frames).
_REAL_KEYFRAME_GAPS = (1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13)
_REAL_KEYFRAME_GAP_COUNTS = (4, 373, 1375, 680, 318, 80, 20, 9, 7, 1, 4, 1, 1)
# Frames the camera dropped (66 ms gaps in times.txt: 14 of 10,030) and frames without a VIO pose
# besides the first (3 of 10,030) in the same sample.
REAL_FRAME_DROP_RATE = 14 / 10030
REAL_VIO_GAP_RATE = 3 / 10030
R_DRIVE_BUILDINGS, R_DRIVE_TREES = 11, 12


def _drive_buildings(cfg: SynthConfig, route: Route) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
    """Block starts, heights and BLOCK_* kinds along each side (never two open blocks in a row)."""
    wide = cfg.street_half_width_m >= WIDE_STREET_HALF_WIDTH_M
    kinds = list(_BLOCK_TYPES)
    weights = np.array([_BLOCK_TYPES[k][1 if wide else 0] for k in kinds])
    weights = weights / weights.sum()
    out = []
    for side in (0, 1):
        rng = rng_stream(cfg.seed, R_DRIVE_BUILDINGS, side)
        s, rows, prev = -rng.uniform(0.0, 10.0), [], -1
        while s < route.length_m:
            k = int(rng.choice(kinds, p=weights))
            if k in OPEN_BLOCKS and prev in OPEN_BLOCKS:
                k = BLOCK_CLASSIC
            (l0, l1), (h0, h1) = _BLOCK_TYPES[k][2], _BLOCK_TYPES[k][3]
            rows.append((s, rng.uniform(h0, h1), float(k)))
            s += rng.uniform(l0, l1)
            prev = k
        out.append(np.array(rows))
    return ((out[0][:, 0], out[1][:, 0]), (out[0][:, 1], out[1][:, 1]),
            (out[0][:, 2].astype(np.int64), out[1][:, 2].astype(np.int64)))


def _drive_trees(cfg: SynthConfig, route: Route, starts: tuple[np.ndarray, np.ndarray],
                 kinds: tuple[np.ndarray, np.ndarray]) -> ObjectSet:
    """Young trees' trunks (2.2-3.4 m, no crown: the ray caster has none) before parks and lots, every 7-13 m."""
    rng = rng_stream(cfg.seed, R_DRIVE_TREES)
    rows = []
    for side, sign in ((0, 1.0), (1, -1.0)):
        ends = np.append(starts[side][1:], route.length_m)
        for a, e, k in zip(starts[side], ends, kinds[side]):
            if k not in OPEN_BLOCKS:
                continue
            s = max(a, 2.0) + rng.uniform(2.0, 6.0)
            while s < min(e, route.length_m - 2.0):
                rows.append((s, sign * (ROAD_HALF_M + 1.1), rng.uniform(0.12, 0.22), rng.uniform(2.2, 3.4)))
                s += rng.uniform(7.0, 13.0)
    if not rows:
        return ObjectSet()
    r = np.array(rows)
    xy, _, _ = route.frame_at(r[:, 0], r[:, 1])
    style = np.stack([np.full(len(r), TREE_KIND), rng.uniform(70.0, 130.0, len(r))], axis=1)
    return ObjectSet(cyl_center=xy, cyl_radius=r[:, 2], cyl_height=r[:, 3], cyl_style=style)


def _drive_speed_exponent(profile: np.ndarray, target_mps: float) -> float:
    """Exponent b of the speed `target * (v / mean v) ** b`: 1, or less so the profile's peak stays <= 30 m/s."""
    p = np.maximum(np.asarray(profile, np.float64), 0.0) / max(float(np.mean(profile)), 1e-6)
    peak = float(p.max())
    if peak <= 1.0 + 1e-9:
        return 1.0
    return float(np.clip(math.log(SPEED_MAX_MPS / target_mps) / math.log(peak), 0.0, 1.0))


def _real_speed_drive(cfg: SynthConfig, coverage: tuple[float, float], lane: float, target_mps: float,
                      profile: str, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """Per-frame (frame index, t_s, s, l, speed) of a drive with a real speed profile, rescaled.

    The profile (1 Hz samples of a real drive) is read back and forth from a seeded second so the
    speed never jumps; the session drives `target * (v / mean v) ** b` clipped to 5..30 m/s
    (`_drive_speed_exponent`: a fast session keeps its accelerations but not its peaks above 30 m/s, a
    slow one crawls at 5 m/s where the real car stood). Frames dropped at the real sample's rate
    leave gaps of two frame periods; the frame index counts the periods.
    """
    v_src = speed_profile(profile)
    p = np.maximum(v_src, 0.0) / max(float(v_src.mean()), 1e-6)
    b = _drive_speed_exponent(v_src, target_mps)
    period = len(p) - 1
    offset = rng.uniform(0.0, period)
    dt = 1.0 / cfg.frame_rate_hz
    n_max = int(np.ceil((coverage[1] - coverage[0]) / SPEED_MIN_MPS / dt)) + 2
    t = np.arange(n_max) * dt
    tau = np.mod(offset + t, 2.0 * period)
    tau = np.where(tau > period, 2.0 * period - tau, tau)
    speed = np.clip(target_mps * np.interp(tau, np.arange(len(p)), p) ** b, SPEED_MIN_MPS, SPEED_MAX_MPS)
    s = coverage[0] + np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * dt)])
    idx = np.flatnonzero(s <= coverage[1])
    n_drop = int(rng.binomial(len(idx), REAL_FRAME_DROP_RATE)) if len(idx) > 40 else 0
    if n_drop:
        idx = np.delete(idx, rng.choice(np.arange(10, len(idx) - 10), size=n_drop, replace=False))
    t, s, speed = t[idx], s[idx], speed[idx]
    w_amp, w_om, w_ph = rng.uniform(0.05, 0.15), 2 * np.pi / rng.uniform(8.0, 16.0), rng.uniform(0, 2 * np.pi)
    return idx.astype(np.int64), t, s, lane + w_amp * np.sin(w_om * t + w_ph), speed


def _real_keyframes_and_vio(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Keyframes from frame 1 with the real sample's gaps (mostly 3); VIO on all frames but the first and a few."""
    gaps = np.asarray(_REAL_KEYFRAME_GAPS)
    prob = np.asarray(_REAL_KEYFRAME_GAP_COUNTS, np.float64) / sum(_REAL_KEYFRAME_GAP_COUNTS)
    keys, k = [], 1
    while k < n:
        keys.append(k)
        k += int(rng.choice(gaps, p=prob))
    key_arr = np.array(keys, np.int64)
    others = np.setdiff1d(np.arange(1, n), key_arr)
    n_drop = min(len(others), int(rng.binomial(max(n - 1, 0), REAL_VIO_GAP_RATE)))
    drop = rng.choice(others, size=n_drop, replace=False) if n_drop else np.zeros(0, np.int64)
    return key_arr, np.setdiff1d(np.arange(1, n), drop).astype(np.int64)


def _drive_sun(condition: str, route: Route, coverage: tuple[float, float],
               rng: np.random.Generator) -> tuple[float, float]:
    """(azimuth, elevation) of the sun: a low sun stands 5-10 degrees up, near the street's heading somewhere."""
    if condition in LOW_SUN_CONDITIONS:
        _, th, _ = route.frame_at(np.array([rng.uniform(*coverage)]), np.zeros(1))
        return float(th[0] + math.radians(rng.uniform(-20.0, 20.0))), math.radians(rng.uniform(5.0, 10.0))
    return float(rng.uniform(-np.pi, np.pi)), math.radians(rng.uniform(25.0, 50.0))


def sun_direction_enu(plan: SessionPlan) -> np.ndarray:
    """(3,) unit ENU direction towards the session's sun."""
    az, el = plan.sun_azimuth_rad, plan.sun_elevation_rad
    return np.array([math.cos(az) * math.cos(el), math.sin(az) * math.cos(el), math.sin(el)])


def _facade_distance_many(scene: Scene, origins: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Horizontal distance (F,) from each origin (F, 2) along one unit direction d (2,) to the canyon's
    boundary, and the height (F,) of what stands there (what _facade_hits gives, for many origins at once)."""
    route = scene.route
    n = len(origins)
    best_t, best_h = np.full(n, np.inf), np.zeros(n)
    for side, lat in ((0, route.half_width_left_m), (1, -route.half_width_right_m)):
        for j in range(len(route.s0)):
            k, th, p0 = route.kappa[j], route.th0[j], route.p0[j]
            cands = []
            if k == 0.0:
                tvec, nvec = np.array([math.cos(th), math.sin(th)]), np.array([-math.sin(th), math.cos(th)])
                den = float(d @ nvec)
                if abs(den) < 1e-12:
                    continue
                t = ((p0 + lat * nvec - origins) @ nvec) / den
                cands.append((t, (origins - p0) @ tvec + t * float(d @ tvec)))
            else:
                c = route.center[j]
                rho = 1.0 / k - lat
                o = origins - c
                b = o @ d
                disc = b * b - (np.einsum("ij,ij->i", o, o) - rho * rho)
                sq = np.sqrt(np.maximum(disc, 0.0))
                for root in (-1.0, 1.0):
                    t = np.where(disc > 0, -b + root * sq, np.inf)
                    v = (o + t[:, None] * d) / rho
                    half = 0.5 * k * route.lengths[j]
                    cands.append((t, (_wrap_pi(np.arctan2(v[:, 0], -v[:, 1]) - th - half) + half) / k))
            for t, sig in cands:
                ok = (t > _EPS) & (sig >= 0.0) & (sig <= route.lengths[j]) & (t < best_t)
                if ok.any():
                    best_t = np.where(ok, t, best_t)
                    best_h = np.where(ok, scene.building_heights(np.full(n, side), route.s0[j] + sig), best_h)
    ends_xy, ends_th, _ = route.frame_at(np.array([0.0, route.length_m - 1e-9]), np.zeros(2))
    for p0, th in zip(ends_xy, ends_th):
        tvec, nvec = np.array([math.cos(th), math.sin(th)]), np.array([-math.sin(th), math.cos(th)])
        den = float(d @ tvec)
        if abs(den) < 1e-12:
            continue
        t = ((p0 - origins) @ tvec) / den
        lat = (origins - p0) @ nvec + t * float(d @ nvec)
        ok = (t > _EPS) & (lat <= route.half_width_left_m) & (lat >= -route.half_width_right_m) & (t < best_t)
        best_t = np.where(ok, t, best_t)
        best_h = np.where(ok, END_WALL_HEIGHT_M, best_h)
    return best_t, best_h


def _sun_visibility(scene: Scene, plan: SessionPlan) -> np.ndarray:
    """(F,) bool: the ray from cam0 towards the sun reaches the sky (no building, car or post in the way)."""
    sun = sun_direction_enu(plan)
    horiz = np.hypot(sun[0], sun[1])
    d, rise = sun[:2] / horiz, sun[2] / horiz  # unit horizontal direction, rise per horizontal metre
    origins, cz = plan.enu_from_cam0[:, :2, 3], plan.enu_from_cam0[:, 2, 3]
    t_f, h_f = _facade_distance_many(scene, origins, d)
    visible = ~(cz + t_f * rise <= h_f)
    for i in np.flatnonzero(visible):  # parked cars and posts in the way (their side faces: the ray rises)
        t_in, _, h, oid, _, _ = _object_hits(plan.objects, origins[i], d[None, :], t_f[i:i + 1])
        z_in = cz[i] + t_in[:, 0] * rise
        visible[i] = not np.any((oid[:, 0] >= 0) & np.isfinite(t_in[:, 0]) & (z_in >= 0.0) & (z_in <= h[:, 0]))
    return visible


def _build_drive_scene(cfg: SynthConfig, route: Route, anchor: GeodeticAnchor) -> Scene:
    """The drive family: real-path route, varied blocks, real speed profiles and keyframe gaps, blind queries."""
    b_s0, b_h, b_kind = _drive_buildings(cfg, route)
    posts = _merge(_posts(cfg, route), _drive_trees(cfg, route, b_s0, b_kind))
    spots = _parking_spots(cfg, route)
    drive = (ROUTE_MARGIN_M, route.length_m - ROUTE_MARGIN_M)
    conditions, speeds, queries = cfg.session_conditions(), cfg.session_speeds(), cfg.query_indices()
    profiles = sorted(SPEED_PROFILES)
    period_ns = int(round(1e9 / cfg.frame_rate_hz))
    sessions, names, ref_k = [], set(), 0
    for i in range(cfg.sessions):
        rng = rng_stream(cfg.seed, R_SESSION, i)
        is_query = i in queries
        if is_query:
            coverage, lane = drive, RIGHT_LANE_L_M + rng.uniform(-0.15, 0.15)
        else:
            coverage, _ = _coverage_and_stretch(ref_k, drive)
            lane = RIGHT_LANE_L_M + _REF_LANE_OFFSETS[ref_k % len(_REF_LANE_OFFSETS)] + rng.uniform(-0.2, 0.2)
            ref_k += 1
        start_ns, name = _unique_session_start(i, conditions[i], rng, names)
        profile = profiles[(cfg.seed + i) % len(profiles)]
        idx, t, s, l, speed = _real_speed_drive(cfg, coverage, lane, speeds[i], profile, rng)
        if len(t) < 4:
            raise SynthError(f"session {i} has only {len(t)} frames; raise --frames (route too short)")
        cam_h = CAMERA_HEIGHT_M + 0.01 * np.sin(2 * np.pi * t / rng.uniform(2.0, 4.0))
        enu_from_cam0 = _cam0_poses(route, t, s, l, speed, cam_h)
        keyframes, vio = _real_keyframes_and_vio(len(t), rng)
        scale, blocks, enu_from_world = _world_frame(anchor, enu_from_cam0[0], rng)
        sun_az, sun_el = _drive_sun(conditions[i], route, coverage, rng)
        sessions.append(SessionPlan(
            index=i, name=name, role="query" if is_query else "reference", condition=conditions[i],
            lane_offset_m=float(lane), coverage_s_m=(float(coverage[0]), float(coverage[1])), hard_stretch_s_m=None,
            frame_ns=start_ns + idx * period_ns, s_m=s, l_m=l, speed_mps=speed, enu_from_cam0=enu_from_cam0,
            keyframes=keyframes, vio_frames=vio, gnss_scale=scale, transforms_tq=blocks,
            enu_from_world=enu_from_world, objects=_merge(posts, _session_cars(cfg, route, spots, i)),
            sun_azimuth_rad=sun_az, sun_elevation_rad=sun_el, blind=is_query and cfg.blind_queries,
            speed_profile=profile))
    scene = Scene(config=cfg, anchor=anchor, route=route, building_s0=b_s0, building_height=b_h, posts=posts,
                  sessions=tuple(sessions), building_kind=b_kind)
    lit = tuple(replace(p, sun_visible=_sun_visibility(scene, p)) if p.condition in LOW_SUN_CONDITIONS else p
                for p in scene.sessions)
    return replace(scene, sessions=lit)


# ----------------------------------------------------------------------------- ray casting

_EPS = 1e-6
KIND_SKY, KIND_GROUND, KIND_FACADE, KIND_WALL, KIND_BOX, KIND_ROOF, KIND_CYL = range(7)


@dataclass(frozen=True, kw_only=True)
class HorizontalHits:
    """First-facade and object crossings of M horizontal directions from one origin."""

    t_facade: np.ndarray   # (M,)
    facade_kind: np.ndarray  # (M,) KIND_FACADE or KIND_WALL
    facade_side: np.ndarray  # (M,) 0 left / 1 right (facades), 0 start / 1 end (walls)
    facade_coord: np.ndarray  # (M,) s along the facade, l along a wall
    facade_height: np.ndarray  # (M,)
    facade_cos: np.ndarray   # (M,) |cos| of the incidence angle (for texture filtering)
    obj_t_in: np.ndarray     # (K, M), inf where no object
    obj_t_out: np.ndarray    # (K, M)
    obj_height: np.ndarray   # (K, M)
    obj_id: np.ndarray       # (K, M) index into boxes then cylinders, -1 where none
    obj_face: np.ndarray     # (K, M) 0 +x, 1 -x, 2 +y, 3 -y for boxes, 5 for cylinders
    obj_coord: np.ndarray    # (K, M) horizontal texture coordinate on the face (m)


def _facade_hits(scene: Scene, origin: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, ...]:
    """First crossing of the canyon boundary (facades and end walls) for directions d (M, 2)."""
    route = scene.route
    m = d.shape[0]
    best_t = np.full(m, np.inf)
    best_kind = np.full(m, KIND_FACADE, np.int8)
    best_side = np.zeros(m, np.int8)
    best_coord = np.zeros(m)
    best_cos = np.ones(m)
    dn = d / np.linalg.norm(d, axis=1, keepdims=True)
    for side, lat in ((0, route.half_width_left_m), (1, -route.half_width_right_m)):
        for j in range(len(route.s0)):
            k, th, p = route.kappa[j], route.th0[j], route.p0[j]
            if k == 0.0:
                tvec, nvec = np.array([math.cos(th), math.sin(th)]), np.array([-math.sin(th), math.cos(th)])
                q = p + lat * nvec
                den = d @ nvec
                with np.errstate(divide="ignore", invalid="ignore"):
                    t = np.where(np.abs(den) > 1e-12, ((q - origin) @ nvec) / den, np.inf)
                sig = (origin - p) @ tvec + t * (d @ tvec)
                ok = (t > _EPS) & (sig >= 0.0) & (sig <= route.lengths[j])
                cosv = np.abs(dn @ nvec)
                cand = [(np.where(ok, t, np.inf), sig, cosv)]
            else:
                c = route.center[j]
                rho = 1.0 / k - lat
                o = origin - c
                a2 = np.einsum("ij,ij->i", d, d)
                b = d @ o
                c0 = o @ o - rho * rho
                disc = b * b - a2 * c0
                sq = np.sqrt(np.maximum(disc, 0.0))
                cand = []
                for root in (-1.0, 1.0):
                    t = (-b + root * sq) / a2
                    pt = origin + t[:, None] * d
                    v = (pt - c) / rho
                    phi = np.arctan2(v[:, 0], -v[:, 1])
                    half = 0.5 * k * route.lengths[j]
                    sig = (_wrap_pi(phi - th - half) + half) / k
                    ok = (disc > 0) & (t > _EPS) & (sig >= 0.0) & (sig <= route.lengths[j])
                    radial = (pt - c) / np.abs(rho)
                    cosv = np.abs(np.einsum("ij,ij->i", dn, radial))
                    cand.append((np.where(ok, t, np.inf), sig, cosv))
            for t, sig, cosv in cand:
                better = t < best_t
                best_t = np.where(better, t, best_t)
                best_kind = np.where(better, KIND_FACADE, best_kind)
                best_side = np.where(better, side, best_side)
                best_coord = np.where(better, route.s0[j] + sig, best_coord)
                best_cos = np.where(better, cosv, best_cos)
    # End walls: the normal lines at s = 0 and s = length.
    ends_xy, ends_th, _ = route.frame_at(np.array([0.0, route.length_m - 1e-9]), np.zeros(2))
    for side in (0, 1):
        p, th = ends_xy[side], ends_th[side]
        tvec, nvec = np.array([math.cos(th), math.sin(th)]), np.array([-math.sin(th), math.cos(th)])
        den = d @ tvec
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(np.abs(den) > 1e-12, ((p - origin) @ tvec) / den, np.inf)
        lat = (origin - p) @ nvec + t * (d @ nvec)
        ok = (t > _EPS) & (lat <= route.half_width_left_m) & (lat >= -route.half_width_right_m)
        t = np.where(ok, t, np.inf)
        better = t < best_t
        best_t = np.where(better, t, best_t)
        best_kind = np.where(better, KIND_WALL, best_kind)
        best_side = np.where(better, side, best_side)
        best_coord = np.where(better, lat, best_coord)
        best_cos = np.where(better, np.abs(dn @ tvec), best_cos)
    height = np.full(m, END_WALL_HEIGHT_M)
    fac = best_kind == KIND_FACADE
    height[fac] = scene.building_heights(best_side[fac], best_coord[fac])
    return best_t, best_kind, best_side, best_coord, height, best_cos


def _object_hits(objects: ObjectSet, origin: np.ndarray, d: np.ndarray, t_limit: np.ndarray,
                 max_range_m: float = 150.0) -> tuple[np.ndarray, ...]:
    """Entry/exit parameters of directions d (M, 2) through the objects, nearest K per direction."""
    m = d.shape[0]
    t_in_all, t_out_all, h_all, id_all, face_all, coord_all = [], [], [], [], [], []
    if objects.num_boxes:
        near = np.hypot(*(objects.box_center - origin).T) < max_range_m
        idx = np.nonzero(near)[0]
        if len(idx):
            c, th = objects.box_center[idx], objects.box_heading[idx]
            a, b = objects.box_half_length[idx][:, None], objects.box_half_width[idx][:, None]
            u = np.stack([np.cos(th), np.sin(th)], axis=1)
            w = np.stack([-np.sin(th), np.cos(th)], axis=1)
            o = origin - c
            ox, oy = np.einsum("ij,ij->i", o, u)[:, None], np.einsum("ij,ij->i", o, w)[:, None]
            dx, dy = u @ d.T, w @ d.T
            with np.errstate(divide="ignore", invalid="ignore"):
                tx1, tx2 = (-a - ox) / dx, (a - ox) / dx
                ty1, ty2 = (-b - oy) / dy, (b - oy) / dy
            par_x = np.abs(dx) < 1e-12
            par_y = np.abs(dy) < 1e-12
            txmin = np.where(par_x, np.where(np.abs(ox) < a, -np.inf, np.inf), np.minimum(tx1, tx2))
            txmax = np.where(par_x, np.where(np.abs(ox) < a, np.inf, -np.inf), np.maximum(tx1, tx2))
            tymin = np.where(par_y, np.where(np.abs(oy) < b, -np.inf, np.inf), np.minimum(ty1, ty2))
            tymax = np.where(par_y, np.where(np.abs(oy) < b, np.inf, -np.inf), np.maximum(ty1, ty2))
            t_in = np.maximum(txmin, tymin)
            t_out = np.minimum(txmax, tymax)
            x_face = txmin >= tymin
            face = np.where(x_face, np.where(dx < 0, 0, 1), np.where(dy < 0, 2, 3))
            hx, hy = ox + t_in * dx, oy + t_in * dy
            coord = np.select([face == 0, face == 1, face == 2], [hy + b, b - hy, a - hx], default=hx + a)
            ok = (t_in < t_out) & (t_in > _EPS) & (t_in < t_limit[None, :])
            t_in_all.append(np.where(ok, t_in, np.inf)), t_out_all.append(t_out)
            h_all.append(np.broadcast_to(objects.box_height[idx][:, None], t_in.shape))
            id_all.append(np.broadcast_to(idx[:, None], t_in.shape))
            face_all.append(face), coord_all.append(coord)
    if objects.num_cylinders:
        near = np.hypot(*(objects.cyl_center - origin).T) < max_range_m
        idx = np.nonzero(near)[0]
        if len(idx):
            o = origin - objects.cyl_center[idx]
            r = objects.cyl_radius[idx][:, None]
            a2 = np.einsum("ij,ij->i", d, d)[None, :]
            b = o @ d.T
            c0 = np.einsum("ij,ij->i", o, o)[:, None] - r * r
            disc = b * b - a2 * c0
            sq = np.sqrt(np.maximum(disc, 0.0))
            t_in, t_out = (-b - sq) / a2, (-b + sq) / a2
            hx = o[:, 0:1] + t_in * d[None, :, 0]
            hy = o[:, 1:2] + t_in * d[None, :, 1]
            coord = (np.arctan2(hy, hx) + np.pi) * r
            ok = (disc > 0) & (t_in > _EPS) & (t_in < t_limit[None, :])
            t_in_all.append(np.where(ok, t_in, np.inf)), t_out_all.append(t_out)
            h_all.append(np.broadcast_to(objects.cyl_height[idx][:, None], t_in.shape))
            id_all.append(np.broadcast_to(objects.num_boxes + idx[:, None], t_in.shape))
            face_all.append(np.full(t_in.shape, 5)), coord_all.append(coord)
    if not t_in_all:
        empty = np.zeros((0, m))
        return empty, empty, empty, empty.astype(np.int64), empty.astype(np.int8), empty
    t_in = np.concatenate(t_in_all)
    hit = np.isfinite(t_in)
    k = int(hit.sum(axis=0).max()) if hit.size else 0
    if k == 0:
        empty = np.zeros((0, m))
        return empty, empty, empty, empty.astype(np.int64), empty.astype(np.int8), empty
    order = np.argsort(t_in, axis=0, kind="stable")[:k]
    take = lambda arr: np.take_along_axis(np.concatenate(arr), order, axis=0)  # noqa: E731
    obj_id = np.where(np.isfinite(take(t_in_all)), take(id_all), -1)
    return (take(t_in_all), take(t_out_all), take(h_all), obj_id, take(face_all).astype(np.int8), take(coord_all))


def horizontal_hits(scene: Scene, objects: ObjectSet, origin_xy: np.ndarray, d: np.ndarray) -> HorizontalHits:
    """All horizontal crossings for directions d (M, 2) from `origin_xy`."""
    t_f, kind, side, coord, height, cosv = _facade_hits(scene, origin_xy, d)
    t_in, t_out, h, oid, face, ocoord = _object_hits(objects, origin_xy, d, t_f)
    return HorizontalHits(t_facade=t_f, facade_kind=kind, facade_side=side, facade_coord=coord, facade_height=height,
                   facade_cos=cosv, obj_t_in=t_in, obj_t_out=t_out, obj_height=h, obj_id=oid, obj_face=face,
                   obj_coord=ocoord)


def nearest_surfaces(hits: HorizontalHits, cz: float, dz: np.ndarray,
                     dtype: type = np.float64) -> tuple[np.ndarray, ...]:
    """Nearest surface of rays sharing the horizontal crossings `hits` of M directions.

    `dz` is the vertical rise per unit ray parameter: (H, 1) for the rows of an image whose
    columns are the M directions, or (1, M) for M independent rays. Returns (t, kind, layer)
    of shape (H, M) or (1, M): the ray parameter (the z-depth for image rays, inf for the
    sky), the KIND_* of the surface and the object layer of `hits` (-1: not an object).
    """
    dz = np.asarray(dz, dtype)
    t_f = hits.t_facade.astype(dtype)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        t_ground = np.where(dz < -1e-12, dtype(cz) / -dz, np.inf).astype(dtype)
        z_f = dtype(cz) + t_f[None, :] * dz
        fac_ok = (z_f >= 0.0) & (z_f <= hits.facade_height.astype(dtype)[None, :])
        shape = np.broadcast_shapes(t_ground.shape, fac_ok.shape)
        use_fac = fac_ok & (t_f[None, :] < t_ground)
        t_best = np.where(use_fac, t_f[None, :], t_ground).astype(dtype)
        t_best = np.broadcast_to(t_best, shape).copy()
        kind = np.where(use_fac, hits.facade_kind[None, :],
                        np.where(np.isfinite(t_ground), KIND_GROUND, KIND_SKY)).astype(np.int8)
        kind = np.broadcast_to(kind, shape).copy()
        layer = np.full(shape, -1, np.int8)
        per_column_dz = dz.shape[1] != 1
        for k in range(hits.obj_t_in.shape[0]):
            cols = np.nonzero(np.isfinite(hits.obj_t_in[k]))[0]
            if len(cols) == 0:
                continue
            t_in = hits.obj_t_in[k, cols].astype(dtype)[None, :]
            t_out = hits.obj_t_out[k, cols].astype(dtype)[None, :]
            h = hits.obj_height[k, cols].astype(dtype)[None, :]
            dzk = dz[:, cols] if per_column_dz else dz
            z_in = dtype(cz) + t_in * dzk
            side_hit = (z_in >= 0.0) & (z_in <= h)
            t_roof = (h - dtype(cz)) / dzk
            roof_hit = (dzk < -1e-12) & (h < cz) & (t_roof > t_in) & (t_roof < t_out)
            t_obj = np.where(side_hit, t_in, np.where(roof_hit, t_roof, np.inf))
            sub = t_best[:, cols]
            better = t_obj < sub
            if not better.any():
                continue
            t_best[:, cols] = np.where(better, t_obj, sub)
            is_cyl = hits.obj_face[k, cols][None, :] == 5
            okind = np.where(side_hit, np.where(is_cyl, KIND_CYL, KIND_BOX), KIND_ROOF).astype(np.int8)
            kind[:, cols] = np.where(better, okind, kind[:, cols])
            layer[:, cols] = np.where(better, k, layer[:, cols])
    return t_best, kind, layer


def ground_coords(scene: Scene, origin_xy: np.ndarray, d: np.ndarray, cols: np.ndarray,
                  t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Route coordinates (s, l) (float32) of ground points origin + t * d[cols] seen inside the canyon.

    The piece holding each point is the origin's piece plus the signed count of piece joints
    (normal lines across the street) the horizontal ray crosses before reaching it. For
    texturing: float32, relative to each piece, about 1 mm.
    """
    route = scene.route
    origin_xy = np.asarray(origin_xy, np.float64)
    s_o, _ = route.locate(origin_xy[None, :])
    j_cam = int(route.piece_of(s_o)[0])
    j = np.full(len(t), j_cam, np.int16)
    t = np.asarray(t, np.float32)
    w = max(route.half_width_left_m, route.half_width_right_m) + 1.0
    for k in range(1, len(route.s0)):
        p, th = route.p0[k], route.th0[k]
        if np.hypot(*(p - origin_xy)) > 400.0:
            continue
        tk, nk = np.array([math.cos(th), math.sin(th)]), np.array([-math.sin(th), math.cos(th)])
        den = d @ tk
        with np.errstate(divide="ignore", invalid="ignore"):
            tc = np.where(np.abs(den) > 1e-12, ((p - origin_xy) @ tk) / den, np.inf)
        lat = (origin_xy - p) @ nk + tc * (d @ nk)
        valid = (tc > 0) & (np.abs(lat) <= w)
        if not valid.any():
            continue
        step = np.where(valid, np.sign(den), 0.0).astype(np.int16)
        j += step[cols] * (tc.astype(np.float32)[cols] < t)
    j = np.clip(j, 0, len(route.s0) - 1)
    s_out = np.empty(len(t), np.float32)
    l_out = np.empty(len(t), np.float32)
    d32 = d.astype(np.float32)
    for jj in range(int(j.min()), int(j.max()) + 1) if len(j) else ():
        m = j == jj
        if not m.any():
            continue
        tt, dc = t[m], d32[cols[m]]
        k, th = route.kappa[jj], route.th0[jj]
        ref = route.p0[jj] if k == 0.0 else route.center[jj]
        x = np.float32(origin_xy[0] - ref[0]) + tt * dc[:, 0]
        y = np.float32(origin_xy[1] - ref[1]) + tt * dc[:, 1]
        if k == 0.0:
            sig = x * np.float32(math.cos(th)) + y * np.float32(math.sin(th))
            lat = y * np.float32(math.cos(th)) - x * np.float32(math.sin(th))
        else:
            sg = math.copysign(1.0, k)
            half = 0.5 * k * route.lengths[jj]
            phi = np.arctan2(np.float32(sg) * x, np.float32(-sg) * y)
            sig = (((phi - np.float32(th + half) + np.float32(np.pi)) % np.float32(2 * np.pi)) - np.float32(np.pi)
                   + np.float32(half)) / np.float32(k)
            lat = np.float32(1.0 / k) - np.float32(sg) * np.hypot(x, y)
        s_out[m] = np.float32(route.s0[jj]) + sig
        l_out[m] = lat
    return s_out, l_out


def _check_level(enu_from_cam: np.ndarray) -> bool:
    r = np.asarray(enu_from_cam)[:3, :3]
    return bool(abs(r[2, 1] + 1.0) < 1e-9 and abs(r[2, 0]) < 1e-9 and abs(r[2, 2]) < 1e-9)


def _check_pose(scene: Scene, enu_from_cam: np.ndarray) -> np.ndarray:
    try:
        pose = check_transform(enu_from_cam, "enu_from_cam")
    except GeometryError as exc:
        raise SynthError(str(exc)) from exc
    c = pose[:3, 3]
    if not 0.05 < c[2] < 30.0:
        raise SynthError(f"camera height {c[2]:.2f} m is outside the street (0.05..30 m above the ground)")
    _, l = scene.route.locate(c[None, :2])
    if not -scene.route.half_width_right_m < l[0] < scene.route.half_width_left_m:
        raise SynthError(f"camera at lateral offset {l[0]:.2f} m is outside the street canyon")
    return pose


def image_rays(camera: PinholeCamera, enu_from_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For a level camera: per-column horizontal directions (W, 2) and per-row slope dz (H, 1) per unit depth."""
    u = (np.arange(camera.width) - camera.cx) / camera.fx
    r = enu_from_cam[:3, :3]
    d = r[:2, 2][None, :] + u[:, None] * r[:2, 0][None, :]
    dz = -((np.arange(camera.height) - camera.cy) / camera.fy)[:, None]
    return d, dz


def render_depth(scene: Scene, enu_from_cam: np.ndarray, camera: PinholeCamera, *,
                 session: int | str | None = None, frame: int | None = None) -> np.ndarray:
    """(H, W) float32 z-depth (m) of the scene seen by `camera` at `enu_from_cam`; inf where the sky is.

    `session` adds that session's parked cars and construction fences (None: buildings, ground
    and posts only); `frame` (with `session`) also the truck that session follows at that frame.
    Level cameras (roll = pitch = 0, every generated frame) are traced per column, any other
    pose per pixel. The hood painted into the images is not part of the scene (see `hood_mask`).
    """
    pose = _check_pose(scene, enu_from_cam)
    if frame is not None and session is None:
        raise SynthError("render_depth: `frame` needs `session` (the truck belongs to a session's drive)")
    objects = scene.objects(session) if frame is None else scene.session(session).objects_with_truck(frame)
    if _check_level(pose):
        d, dz = image_rays(camera, pose)
        hits = horizontal_hits(scene, objects, pose[:2, 3], d)
        t, _, _ = nearest_surfaces(hits, float(pose[2, 3]), dz, np.float32)
        return t
    u, v = np.meshgrid(np.arange(camera.width), np.arange(camera.height))
    rays_cam = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones_like(u, float)], axis=-1)
    dirs = rays_cam.reshape(-1, 3) @ pose[:3, :3].T
    t = np.empty(dirs.shape[0])
    for i in range(0, len(t), 20000):  # bounded memory: (objects x rays) tables per chunk
        t[i:i + 20000] = _cast(scene, objects, pose[:3, 3], dirs[i:i + 20000])
    return t.reshape(camera.height, camera.width).astype(np.float32)


def _cast(scene: Scene, objects: ObjectSet, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    horiz = dirs[:, :2].copy()
    vertical = np.linalg.norm(horiz, axis=1) < 1e-12
    horiz[vertical] = [1e-12, 0.0]
    hits = horizontal_hits(scene, objects, origin[:2], horiz)
    t, _, _ = nearest_surfaces(hits, float(origin[2]), dirs[None, :, 2])
    return t[0]


def cast_rays(scene: Scene, origin_enu: np.ndarray, dirs_enu: np.ndarray, *,
              session: int | str | None = None) -> np.ndarray:
    """Ray parameter t (N,) of the first surface hit by rays origin + t * dir (float64, inf: sky).

    With unit directions t is the distance in metres.
    """
    o = np.asarray(origin_enu, np.float64).reshape(3)
    d = np.asarray(dirs_enu, np.float64)
    if d.ndim != 2 or d.shape[1] != 3:
        raise SynthError(f"{d.shape=} but expected (N, 3) ray directions")
    _check_pose(scene, make_transform(np.eye(3), o))
    return _cast(scene, scene.objects(session), o, d)


def hood_mask(camera_name: str, width: int = IMAGE_WIDTH, height: int = IMAGE_HEIGHT) -> np.ndarray:
    """(H, W) bool: pixels covered by the static car hood in images of "cam0" or "cam1"."""
    if camera_name not in ("cam0", "cam1"):
        raise SynthError(f"camera {camera_name!r} is not 'cam0' or 'cam1'")
    u = np.arange(width)
    # The hood is centred ahead of the rig centre, 1.4 m in front: 0.15 m right of cam0, left of cam1.
    centre = CX + FX * (0.5 * BASELINE_M if camera_name == "cam0" else -0.5 * BASELINE_M) / 1.4
    edge = height - 0.095 * height + 16.0 * ((u - centre) / (0.6 * width)) ** 2
    return np.arange(height)[:, None] >= edge[None, :]
