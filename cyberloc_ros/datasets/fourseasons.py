"""Reader for 4Seasons recording + calibration folders, and their common ENU `map` frame.

Format facts (checked against real files, see the sample's PROVENANCE.md):
- ``times.txt``: ``frame_id_ns unix_time_s exposure_ms``; the ns id is the image file stem.
- ``GNSSPoses.txt``: ``#`` header, then ``ns, tx, ty, tz, qx, qy, qz, qw, scale, fusion_quality[, ...]``
  for keyframes; cam0-to-world, metric translation = scale * t.
- ``result.txt``: ``t_s tx ty tz qx qy qz qw``, VIO cam0-to-world, same frame and units as GNSSPoses.
- ``Transformations.txt``: ``# name: ...`` blocks of ``tx,ty,tz,qx,qy,qz,qw``; ``T_a_b`` maps b into a.
  ``p_ECEF = T_e_gpsw * inv(T_w_gpsw) * T_S_AS * diag(s,s,s,1) * p_world``.
- ``imu.txt`` (optional): ``timestamp_ns wx wy wz ax ay az`` (rad/s, m/s^2), ``#`` lines skipped.
- ``septentrio.nmea`` (optional): NMEA 0183; ``$GPGGA`` fixes are used, sentences with a bad
  checksum are skipped and counted (the real file starts mid-sentence).

A recording WITHOUT GNSS (a challenge query, a new drive without RTK) has a header-only
``GNSSPoses.txt``, no ``septentrio.nmea`` and a ``Transformations.txt`` whose GNSS blocks are
identity or absent. It reads with zero ground-truth poses and no tie to ECEF: it has no geodetic
anchor of its own (the maps it is localized against define the ``map`` frame). The decisive test
is geometric, not textual: the chain ``T_e_gpsw * inv(T_w_gpsw) * T_S_AS`` ties the world frame to
ECEF only when it puts the world origin near the Earth's surface (identity blocks leave it at the
Earth's centre). A recording with ground-truth poses must have that tie.
"""
from __future__ import annotations

import datetime as _dt
import re
from dataclasses import dataclass, field
from pathlib import Path
import numpy as np

from cyberloc_ros.camera import CameraError, PinholeCamera, StereoRig
from cyberloc_ros.geometry import (
    GeodeticAnchor,
    GeometryError,
    ecef_from_geodetic,
    invert_transform,
    transform_from_tq,
    vio_interpolated_poses,
)

__all__ = [
    "CAMERAS",
    "GNSS_BLOCKS",
    "FourSeasonsError",
    "GnssFix",
    "ImuSamples",
    "KeyframePoses",
    "Recording",
    "Transformations",
    "find_calibration_dir",
    "parse_gga",
    "read_calibration",
    "read_recording",
]

CAMERAS = ("cam0", "cam1")
IMAGE_WIDTH, IMAGE_HEIGHT = 800, 400
# result.txt stamps carry 5 decimals (10 us); a VIO pose farther than this from a frame is no match.
VIO_MATCH_TOLERANCE_NS = 2_000_000
_TRANSFORM_NAMES = ("transform_S_AS", "TS_cam_imu", "transform_w_gpsw", "transform_gps_imu", "transform_e_gpsw")
# Blocks that come from the GNSS alignment: a recording without GNSS may omit them (identity, scale 1).
GNSS_BLOCKS = ("transform_S_AS", "transform_w_gpsw", "transform_gps_imu", "transform_e_gpsw", "GNSS scale")
# The world origin of a georeferenced recording lies on the Earth's surface: between the polar radius
# minus 500 km and the equatorial radius plus 500 km from its centre (any drive, any altitude).
_EARTH_SHELL_M = (6_356_752.0 - 500_000.0, 6_378_137.0 + 500_000.0)


class FourSeasonsError(ValueError):
    """A 4Seasons file that is missing, malformed or inconsistent (the message names file and line)."""


@dataclass(frozen=True, kw_only=True)
class KeyframePoses:
    """Timestamped cam0 poses in a recording's metric world frame (N frames)."""

    frame_ns: np.ndarray  # (N,) int64
    world_from_cam0: np.ndarray  # (N, 4, 4) float64, metric
    fusion_quality: np.ndarray | None = None  # (N,) int64, GNSS poses only

    def __len__(self) -> int:
        return int(self.frame_ns.shape[0])

    def index(self) -> dict[int, int]:
        """Map frame ns -> row."""
        return {int(ns): i for i, ns in enumerate(self.frame_ns)}


@dataclass(frozen=True, kw_only=True)
class Transformations:
    """The blocks of ``Transformations.txt`` (each ``T_a_b`` maps points from b into a) and the GNSS scale."""

    transforms: dict[str, np.ndarray]
    gnss_scale: float
    absent: tuple[str, ...] = ()  # GNSS_BLOCKS the file omits (read as identity / scale 1)

    @property
    def ecef_from_world(self) -> np.ndarray:
        """Rigid 4x4 transform from the recording's METRIC world frame (scale applied) to ECEF."""
        t = self.transforms
        return t["transform_e_gpsw"] @ invert_transform(t["transform_w_gpsw"]) @ t["transform_S_AS"]

    @property
    def ties_to_ecef(self) -> bool:
        """True when the GNSS blocks put the world origin on the Earth's surface (identity blocks do not)."""
        radius = float(np.linalg.norm(self.ecef_from_world[:3, 3]))
        return _EARTH_SHELL_M[0] <= radius <= _EARTH_SHELL_M[1]


@dataclass(frozen=True, kw_only=True)
class ImuSamples:
    """IMU samples: stamps (ns), angular velocity (rad/s) and linear acceleration (m/s^2)."""

    stamp_ns: np.ndarray
    angular_velocity: np.ndarray
    linear_acceleration: np.ndarray


@dataclass(frozen=True, kw_only=True)
class GnssFix:
    """One NMEA GGA fix: UTC time (ns since the epoch), WGS84 position, quality and satellites."""

    stamp_ns: int
    lat_deg: float
    lon_deg: float
    height_m: float  # ellipsoidal: MSL altitude + geoid separation
    quality: int
    num_satellites: int
    hdop: float

    @property
    def ecef(self) -> np.ndarray:
        """ECEF position (m)."""
        return ecef_from_geodetic(self.lat_deg, self.lon_deg, self.height_m)


@dataclass(frozen=True, kw_only=True)
class Recording:
    """One 4Seasons recording: frames, stereo rig, ground truth, VIO and its tie to the globe."""

    path: Path
    name: str
    rig: StereoRig | None  # None only for a ground-truth folder read with require_sensors=False
    frame_ns: np.ndarray  # (F,) int64, every frame of times.txt
    unix_time_s: np.ndarray  # (F,) float64
    exposure_ms: np.ndarray  # (F,) float64
    ground_truth: KeyframePoses  # keyframes only (GNSSPoses.txt), metric
    vio: KeyframePoses  # frames with a VIO pose (result.txt matched to times.txt), metric
    transformations: Transformations
    imu: ImuSamples | None = None
    gnss_fixes: tuple[GnssFix, ...] = ()
    nmea_skipped_lines: int = 0
    _image_cache: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def ecef_from_world(self) -> np.ndarray:
        """4x4 transform from this recording's metric world frame to ECEF."""
        return self.transformations.ecef_from_world

    @property
    def has_ground_truth(self) -> bool:
        """True when GNSSPoses.txt has at least one pose."""
        return len(self.ground_truth) > 0

    @property
    def ties_to_ecef(self) -> bool:
        """True when Transformations.txt ties the world frame to ECEF (see the module docstring)."""
        return self.transformations.ties_to_ecef

    @property
    def has_gnss(self) -> bool:
        """False for a recording without GNSS: no ground-truth pose, no NMEA fix and no tie to ECEF."""
        return self.has_ground_truth or self.ties_to_ecef or bool(self.gnss_fixes)

    def default_anchor(self) -> GeodeticAnchor | None:
        """Geodetic anchor of a local ENU map frame: the first ground-truth cam0 position (the world
        origin when GNSSPoses.txt is empty); None when the recording is not tied to ECEF."""
        if not self.ties_to_ecef:
            return None
        if len(self.ground_truth) == 0:
            origin = self.ecef_from_world[:3, 3]
        else:
            origin = self.ecef_from_world @ self.ground_truth.world_from_cam0[0, :, 3]
        return GeodeticAnchor.from_ecef(origin[:3])

    def map_from_world(self, anchor: GeodeticAnchor) -> np.ndarray:
        """4x4 transform from this recording's metric world frame into `anchor`'s ENU map frame."""
        return anchor.map_from_ecef @ self.ecef_from_world

    def image_path(self, camera: str, frame_ns: int) -> Path:
        """Path of the rectified image of `camera` ("cam0"/"cam1") at frame `frame_ns`."""
        if camera not in CAMERAS:
            raise FourSeasonsError(f"unknown camera {camera!r}; expected one of {CAMERAS}")
        return self.path / "undistorted_images" / camera / f"{int(frame_ns)}.png"

    def load_image(self, camera: str, frame_ns: int) -> np.ndarray:
        """Load a rectified 800x400 mono8 image; corrupt, placeholder or wrong-size files raise."""
        return load_mono8_png(self.image_path(camera, frame_ns), (IMAGE_HEIGHT, IMAGE_WIDTH))

    def ground_truth_all_frames(self) -> tuple[KeyframePoses, np.ndarray]:
        """Ground truth for every frame with a VIO pose, interpolated between keyframes with the VIO.

        Returns the poses and a boolean array, True where the pose is an interpolation (not a
        GNSS keyframe). A frame between keyframes k0 < f < k1 gets the VIO motion from each
        keyframe applied to that keyframe's ground truth, blended by time (drift spread evenly).
        """
        gt, vio = self.ground_truth, self.vio
        key = {int(ns): gt.world_from_cam0[i] for i, ns in enumerate(gt.frame_ns)}
        odo = {int(ns): vio.world_from_cam0[i] for i, ns in enumerate(vio.frame_ns)}
        poses = vio_interpolated_poses(key, odo, vio.frame_ns)
        ns = np.array(sorted(poses), np.int64)
        stacked = np.stack([poses[int(n)] for n in ns]) if len(ns) else np.zeros((0, 4, 4))
        return KeyframePoses(frame_ns=ns, world_from_cam0=stacked), ~np.isin(ns, gt.frame_ns)


# ----------------------------------------------------------------------------- parsing helpers


def _read_lines(path: Path) -> list[str]:
    if not path.is_file():
        raise FourSeasonsError(f"{path}: file is missing; a 4Seasons recording needs it")
    try:
        return path.read_text(encoding="utf-8", errors="strict").splitlines()
    except (UnicodeDecodeError, OSError) as exc:
        raise FourSeasonsError(f"{path}: cannot read as text ({exc})") from exc


def _floats(path: Path, lineno: int, text: str, sep: str | None, count: int | tuple[int, int]) -> list[float]:
    parts = [p for p in (text.split(sep) if sep else text.split()) if p.strip() != ""]
    lo, hi = (count, count) if isinstance(count, int) else count
    if not lo <= len(parts) <= hi:
        want = str(lo) if lo == hi else f"{lo}-{hi}"
        raise FourSeasonsError(f"{path}:{lineno}: expected {want} values, got {len(parts)}: {text.strip()!r}")
    try:
        vals = [float(p) for p in parts]
    except ValueError as exc:
        raise FourSeasonsError(f"{path}:{lineno}: not a number in {text.strip()!r}") from exc
    if not np.all(np.isfinite(vals)):
        raise FourSeasonsError(f"{path}:{lineno}: non-finite value in {text.strip()!r}")
    return vals


def _int_token(path: Path, lineno: int, token: str) -> int:
    token = token.strip()
    if not re.fullmatch(r"\d+", token):
        raise FourSeasonsError(f"{path}:{lineno}: expected an integer nanosecond stamp, got {token!r}")
    return int(token)


def _pose(path: Path, lineno: int, t: list[float], q_xyzw: list[float], scale: float = 1.0, *,
          normalize: bool = True) -> np.ndarray:
    try:
        return transform_from_tq(np.asarray(t) * scale, np.asarray(q_xyzw), normalize=normalize)
    except GeometryError as exc:
        raise FourSeasonsError(f"{path}:{lineno}: bad pose ({exc})") from exc


def _check_increasing(path: Path, stamps: list[int], linenos: list[int]) -> None:
    for k in range(1, len(stamps)):
        if stamps[k] <= stamps[k - 1]:
            raise FourSeasonsError(
                f"{path}:{linenos[k]}: stamp {stamps[k]} is not after the previous one {stamps[k - 1]} "
                "(duplicate or backwards stamps)")


def read_times(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Parse ``times.txt`` into (frame_ns int64, unix_time_s, exposure_ms)."""
    ns, unix, expo, linenos = [], [], [], []
    for i, line in enumerate(_read_lines(path), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 3:
            raise FourSeasonsError(f"{path}:{i}: expected 'frame_ns unix_time_s exposure_ms', got {line.strip()!r}")
        ns.append(_int_token(path, i, parts[0]))
        vals = _floats(path, i, " ".join(parts[1:]), None, 2)
        unix.append(vals[0])
        expo.append(vals[1])
        linenos.append(i)
    if not ns:
        raise FourSeasonsError(f"{path}: no frames")
    _check_increasing(path, ns, linenos)
    return np.asarray(ns, np.int64), np.asarray(unix), np.asarray(expo)


def read_gnss_poses(path: Path, expected_scale: float | None = None) -> KeyframePoses:
    """Parse ``GNSSPoses.txt``: keyframe cam0-to-world poses, metric (scale column applied).

    A header-only file (as a challenge query without ground truth) gives zero poses. With
    `expected_scale` (the Transformations.txt GNSS scale) every line's scale must agree.
    """
    ns, poses, quality, linenos = [], [], [], []
    for i, line in enumerate(_read_lines(path), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        parts = line.split(",")
        if len(parts) < 10:
            raise FourSeasonsError(
                f"{path}:{i}: expected 'ns, tx, ty, tz, qx, qy, qz, qw, scale, fusion_quality', got {line.strip()!r}")
        stamp = _int_token(path, i, parts[0])
        vals = _floats(path, i, ",".join(parts[1:9]), ",", 8)
        scale = _floats(path, i, parts[8], ",", 1)[0]
        if scale <= 0:
            raise FourSeasonsError(f"{path}:{i}: GNSS scale must be positive, got {scale}")
        if expected_scale is not None and abs(scale - expected_scale) > 1e-6:
            raise FourSeasonsError(f"{path}:{i}: scale {scale} disagrees with the Transformations.txt "
                                   f"GNSS scale {expected_scale}")
        ns.append(stamp)
        poses.append(_pose(path, i, vals[:3], vals[3:7], scale))
        quality.append(int(_floats(path, i, parts[9], ",", 1)[0]))
        linenos.append(i)
    _check_increasing(path, ns, linenos)
    return KeyframePoses(
        frame_ns=np.asarray(ns, np.int64),
        world_from_cam0=np.stack(poses) if poses else np.zeros((0, 4, 4)),
        fusion_quality=np.asarray(quality, np.int64),
    )


def read_vio(path: Path, frame_ns: np.ndarray, scale: float) -> KeyframePoses:
    """Parse ``result.txt`` and match each VIO pose to the nearest frame of times.txt (metric)."""
    t_ns, poses, linenos = [], [], []
    for i, line in enumerate(_read_lines(path), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        vals = _floats(path, i, line, None, 8)
        # Decimal string -> ns without float rounding of the 10-digit seconds.
        tok = line.split()[0]
        sec, _, frac = tok.partition(".")
        if not sec.isdigit() or (frac and not frac.isdigit()):
            raise FourSeasonsError(f"{path}:{i}: bad timestamp {tok!r}")
        t_ns.append(int(sec) * 1_000_000_000 + int((frac + "000000000")[:9]))
        poses.append(_pose(path, i, vals[1:4], vals[4:8], scale))
        linenos.append(i)
    _check_increasing(path, t_ns, linenos)
    if not t_ns:
        return KeyframePoses(frame_ns=np.zeros(0, np.int64), world_from_cam0=np.zeros((0, 4, 4)))
    t = np.asarray(t_ns, np.int64)
    j = np.clip(np.searchsorted(frame_ns, t), 1, len(frame_ns) - 1) if len(frame_ns) > 1 else np.zeros(len(t), int)
    cand = np.stack([frame_ns[np.maximum(j - 1, 0)], frame_ns[j]], axis=1)
    best = cand[np.arange(len(t)), np.argmin(np.abs(cand - t[:, None]), axis=1)]
    ok = np.abs(best - t) <= VIO_MATCH_TOLERANCE_NS
    matched_ns = best[ok]
    if len(np.unique(matched_ns)) != len(matched_ns):
        dup = int(matched_ns[np.argmax(np.diff(matched_ns) == 0)])
        raise FourSeasonsError(f"{path}: two VIO poses match frame {dup}; result.txt is not one pose per frame")
    return KeyframePoses(frame_ns=matched_ns, world_from_cam0=np.stack(poses)[ok])


def read_transformations(path: Path) -> Transformations:
    """Parse ``Transformations.txt``: five transform blocks and the GNSS scale.

    ``TS_cam_imu`` is required; the GNSS_BLOCKS may be absent (a recording without GNSS) and then
    read as identity and scale 1, listed in ``absent``. Quaternions must be unit (to the file's
    6 digits): a block with a non-unit quaternion is malformed, not silently normalised.
    """
    lines = _read_lines(path)
    blocks: dict[str, tuple[int, str]] = {}
    i = 0
    while i < len(lines):
        line = lines[i].strip()
        if line.startswith("#"):
            name = line.lstrip("#").split(":")[0].strip()
            j = i + 1
            while j < len(lines) and not lines[j].strip():
                j += 1
            if j >= len(lines) or lines[j].strip().startswith("#"):
                raise FourSeasonsError(f"{path}:{i + 1}: block {name!r} has no values")
            blocks[name] = (j + 1, lines[j])
            i = j + 1
        else:
            i += 1
    transforms: dict[str, np.ndarray] = {}
    absent = tuple(name for name in GNSS_BLOCKS if name not in blocks)
    for name in _TRANSFORM_NAMES:
        if name not in blocks:
            if name in GNSS_BLOCKS:
                transforms[name] = np.eye(4)
                continue
            raise FourSeasonsError(f"{path}: block '# {name}' is missing")
        lineno, text = blocks[name]
        vals = _floats(path, lineno, text, ",", 7)
        transforms[name] = _pose(path, lineno, vals[:3], vals[3:], normalize=False)
    scale = 1.0
    if "GNSS scale" in blocks:
        lineno, text = blocks["GNSS scale"]
        scale = _floats(path, lineno, text, ",", 1)[0]
        if scale <= 0:
            raise FourSeasonsError(f"{path}:{lineno}: GNSS scale must be positive, got {scale}")
    return Transformations(transforms=transforms, gnss_scale=scale, absent=absent)


def read_imu(path: Path) -> ImuSamples:
    """Parse ``imu.txt``: ``timestamp_ns wx wy wz ax ay az`` per line (comma or space separated)."""
    ns, vals, linenos = [], [], []
    for i, line in enumerate(_read_lines(path), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        if len(parts) != 7:
            raise FourSeasonsError(f"{path}:{i}: expected 'timestamp_ns wx wy wz ax ay az', got {line.strip()!r}")
        ns.append(_int_token(path, i, parts[0]))
        vals.append(_floats(path, i, " ".join(parts[1:]), None, 6))
        linenos.append(i)
    _check_increasing(path, ns, linenos)
    v = np.asarray(vals, np.float64).reshape(-1, 6)
    return ImuSamples(stamp_ns=np.asarray(ns, np.int64), angular_velocity=v[:, :3], linear_acceleration=v[:, 3:])


def _nmea_checksum_ok(sentence: str) -> bool:
    if not sentence.startswith("$") or "*" not in sentence:
        return False
    body, _, given = sentence[1:].partition("*")
    calc = 0
    for ch in body:
        calc ^= ord(ch)
    return given[:2].upper() == f"{calc:02X}"


def parse_gga(sentence: str, date: _dt.date) -> GnssFix | None:
    """Parse one ``$GPGGA``/``$GNGGA`` sentence on `date` (UTC); None when it has no fix."""
    f = sentence.split("*")[0].split(",")
    if len(f) < 12 or not f[2] or not f[4] or not f[9]:
        return None
    quality = int(f[6] or 0)
    if quality == 0:
        return None
    hh, mm, ss = int(f[1][0:2]), int(f[1][2:4]), float(f[1][4:])
    lat = int(f[2][:2]) + float(f[2][2:]) / 60.0
    lon = int(f[4][:3]) + float(f[4][3:]) / 60.0
    lat = -lat if f[3] == "S" else lat
    lon = -lon if f[5] == "W" else lon
    day_ns = int(_dt.datetime(date.year, date.month, date.day, tzinfo=_dt.timezone.utc).timestamp()) * 1_000_000_000
    stamp = day_ns + (hh * 3600 + mm * 60) * 1_000_000_000 + int(round(ss * 1e9))
    return GnssFix(stamp_ns=stamp, lat_deg=lat, lon_deg=lon, height_m=float(f[9]) + float(f[11] or 0.0),
                   quality=quality, num_satellites=int(f[7] or 0), hdop=float(f[8] or "nan"))


def read_nmea(path: Path, first_unix_time_s: float) -> tuple[tuple[GnssFix, ...], int]:
    """Parse GGA fixes of ``septentrio.nmea`` (dates from RMC, else from the first frame's UTC day).

    Returns the fixes and the number of skipped (bad-checksum or truncated) lines.
    """
    date = _dt.datetime.fromtimestamp(first_unix_time_s, tz=_dt.timezone.utc).date()
    fixes: list[GnssFix] = []
    skipped = 0
    for line in _read_lines(path):
        s = line.strip()
        if not s:
            continue
        if not _nmea_checksum_ok(s):
            skipped += 1
            continue
        kind = s[3:6]
        try:
            if kind == "RMC":
                f = s.split(",")
                if len(f) > 9 and len(f[9]) == 6:
                    date = _dt.date(2000 + int(f[9][4:6]), int(f[9][2:4]), int(f[9][0:2]))
            elif kind == "GGA":
                fix = parse_gga(s, date)
                if fix is not None:
                    fixes.append(fix)
        except (ValueError, IndexError):
            skipped += 1
    return tuple(fixes), skipped


def load_mono8_png(path: Path, shape_hw: tuple[int, int] | None = None) -> np.ndarray:
    """Decode a mono8 PNG; placeholder, corrupt or wrongly sized files raise FourSeasonsError."""
    import cv2

    if not path.is_file():
        raise FourSeasonsError(f"{path}: image file is missing")
    raw = np.fromfile(path, dtype=np.uint8)
    if raw.size < 67:  # the smallest valid PNG is 67 bytes; the sample ships 1-byte placeholders
        raise FourSeasonsError(f"{path}: {raw.size}-byte file is a placeholder, not a PNG; supply the real image")
    img = cv2.imdecode(raw, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise FourSeasonsError(f"{path}: corrupt image (PNG decode failed); re-extract the recording")
    if img.ndim != 2 or img.dtype != np.uint8:
        raise FourSeasonsError(f"{path}: expected mono8, got {img.dtype} with shape {img.shape}")
    if shape_hw is not None and img.shape != shape_hw:
        raise FourSeasonsError(f"{path}: image is {img.shape[1]}x{img.shape[0]}, expected {shape_hw[1]}x{shape_hw[0]}")
    return img


def _read_pinhole(path: Path) -> PinholeCamera:
    lines = [ln for ln in _read_lines(path) if ln.strip()]
    if len(lines) < 2:
        raise FourSeasonsError(f"{path}: expected a model line and an 'width height' line")
    parts = lines[0].split()
    if parts[0] != "Pinhole":
        raise FourSeasonsError(f"{path}:1: expected a rectified 'Pinhole' model, got {parts[0]!r}; "
                               "use the undistorted_calib_*.txt files")
    fx, fy, cx, cy, *dist = _floats(path, 1, " ".join(parts[1:]), None, (4, 8))
    if any(abs(d) > 0 for d in dist):
        raise FourSeasonsError(f"{path}:1: rectified camera has non-zero distortion {dist}")
    # Line 4 (after 'crop') is the output size; fall back to line 2, the input size.
    size_line = 4 if len(lines) >= 4 else 2
    w, h = _floats(path, size_line, lines[size_line - 1], None, 2)
    try:
        return PinholeCamera(width=int(w), height=int(h), fx=fx, fy=fy, cx=cx, cy=cy)
    except CameraError as exc:
        raise FourSeasonsError(f"{path}: {exc}") from exc


def read_calibration(calibration_dir: Path) -> StereoRig:
    """Read the rectified stereo rig from ``undistorted_calib_0/1.txt`` and ``undistorted_calib_stereo.txt``."""
    d = Path(calibration_dir)
    cam0 = _read_pinhole(d / "undistorted_calib_0.txt")
    cam1 = _read_pinhole(d / "undistorted_calib_1.txt")
    spath = d / "undistorted_calib_stereo.txt"
    rows = [ln for ln in _read_lines(spath) if ln.strip()]
    if len(rows) != 4:
        raise FourSeasonsError(f"{spath}: expected 4 rows of a 4x4 matrix, got {len(rows)}")
    m = np.asarray([_floats(spath, i + 1, r, None, 4) for i, r in enumerate(rows)])
    try:
        return StereoRig(cam0=cam0, cam1=cam1, cam1_from_cam0=m)
    except (GeometryError, CameraError) as exc:
        raise FourSeasonsError(f"{spath}: {exc}") from exc


def find_calibration_dir(recording_dir: Path) -> Path | None:
    """A ``calibration/`` folder beside or inside the recording, as the dataset is laid out."""
    for cand in (Path(recording_dir) / "calibration", Path(recording_dir).parent / "calibration"):
        if (cand / "undistorted_calib_0.txt").is_file():
            return cand
    return None


def _check_georeference(rdir: Path, transformations: Transformations, gt: KeyframePoses) -> None:
    """Ground-truth poses are only usable through a tie to ECEF; refuse them without one."""
    if len(gt) == 0:
        return
    tpath = rdir / "Transformations.txt"
    if transformations.absent:
        raise FourSeasonsError(
            f"{tpath}: blocks {list(transformations.absent)} are missing, but {rdir / 'GNSSPoses.txt'} has "
            f"{len(gt)} poses, which need them to reach ECEF; supply the recording's full Transformations.txt, or "
            "blank GNSSPoses.txt to its header line to convert the recording as a query without ground truth")
    if not transformations.ties_to_ecef:
        radius = float(np.linalg.norm(transformations.ecef_from_world[:3, 3]))
        raise FourSeasonsError(
            f"{tpath}: the GNSS blocks (transform_e_gpsw, transform_w_gpsw, transform_S_AS) put the world origin "
            f"{radius:.0f} m from the Earth's centre, so they do not tie the recording to ECEF (identity blocks?), "
            f"but {rdir / 'GNSSPoses.txt'} has {len(gt)} poses; supply the recording's real Transformations.txt, or "
            "blank GNSSPoses.txt to its header line to convert the recording as a query without ground truth")


def read_recording(recording_dir: Path | str, calibration_dir: Path | str | None = None, *,
                   require_sensors: bool = True) -> Recording:
    """Read every text and calibration file of one 4Seasons recording (images are loaded on demand).

    With ``require_sensors=False`` (a conversion without images, e.g. a ground-truth-only folder of
    ``times.txt``, ``GNSSPoses.txt`` and ``Transformations.txt``) the calibration and ``result.txt``
    may be absent: the recording then has no rig and no VIO.
    """
    rdir = Path(recording_dir)
    if not rdir.is_dir():
        raise FourSeasonsError(f"{rdir}: recording folder does not exist")
    cdir = Path(calibration_dir) if calibration_dir is not None else find_calibration_dir(rdir)
    if cdir is None and require_sensors:
        raise FourSeasonsError(f"{rdir}: no calibration folder found; pass --calibration CALIB_DIR")
    rig = read_calibration(cdir) if cdir is not None else None
    frame_ns, unix, expo = read_times(rdir / "times.txt")
    transformations = read_transformations(rdir / "Transformations.txt")
    # Without a GNSS scale block there is no scale to check the GNSSPoses lines against (and with
    # poses, _check_georeference refuses the recording with the reason).
    expected_scale = None if "GNSS scale" in transformations.absent else transformations.gnss_scale
    gt = read_gnss_poses(rdir / "GNSSPoses.txt", expected_scale)
    _check_georeference(rdir, transformations, gt)
    if require_sensors or (rdir / "result.txt").exists():
        vio = read_vio(rdir / "result.txt", frame_ns, transformations.gnss_scale)
    else:
        vio = KeyframePoses(frame_ns=np.zeros(0, np.int64), world_from_cam0=np.zeros((0, 4, 4)))
    missing = set(gt.frame_ns.tolist()) - set(frame_ns.tolist())
    if missing:
        raise FourSeasonsError(f"{rdir / 'GNSSPoses.txt'}: {len(missing)} keyframe stamps are not in times.txt "
                               f"(e.g. {min(missing)})")
    imu = read_imu(rdir / "imu.txt") if (rdir / "imu.txt").exists() else None
    fixes: tuple[GnssFix, ...] = ()
    skipped = 0
    if (rdir / "septentrio.nmea").exists():
        fixes, skipped = read_nmea(rdir / "septentrio.nmea", float(unix[0]))
    return Recording(path=rdir, name=rdir.name, rig=rig, frame_ns=frame_ns, unix_time_s=unix, exposure_ms=expo,
                     ground_truth=gt, vio=vio, transformations=transformations, imu=imu, gnss_fixes=fixes,
                     nmea_skipped_lines=skipped)

