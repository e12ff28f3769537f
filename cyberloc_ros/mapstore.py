"""Versioned on-disk map store: one directory per session, a JSON manifest and .npy arrays.

Layout::

    MAP_DIR/manifest.json      schema version, geodetic anchor, rig, kinds, counts, array index
    MAP_DIR/arrays/<name>.npy  one array each (no pickles), memory-mapped on load

Every array is listed in the manifest with dtype, shape, byte size and SHA-256; opening a map
checks all of them (a missing, truncated, swapped or corrupted file raises MapError naming it).
"""
from __future__ import annotations

import hashlib
import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from cyberloc_ros.camera import PinholeCamera, StereoRig
from cyberloc_ros.geometry import GeodeticAnchor, GeometryError

__all__ = [
    "MANIFEST",
    "MAX_ANCHOR_DISTANCE_M",
    "SCHEMA_VERSION",
    "MapError",
    "MapStore",
    "MapWriter",
    "check_same_area",
    "rig_from_dict",
    "rig_to_dict",
]

SCHEMA_VERSION = 1
# Maps localized against together must cover one area: anchors further apart than this are a
# mistake (a map of another city), not a long drive.
MAX_ANCHOR_DISTANCE_M = 50_000.0
MANIFEST = "manifest.json"
_NAME = re.compile(r"^[a-z0-9_]+(/[a-z0-9_]+)*$")
_HASH_CHUNK = 1 << 22


class MapError(ValueError):
    """A map directory that is missing, truncated, corrupted, of another schema, or mismatched."""


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        while chunk := f.read(_HASH_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def rig_to_dict(rig: StereoRig) -> dict[str, Any]:
    """JSON form of a stereo rig."""
    def cam(c: PinholeCamera) -> dict[str, float]:
        return {"width": c.width, "height": c.height, "fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy}
    return {"cam0": cam(rig.cam0), "cam1": cam(rig.cam1), "cam1_from_cam0": rig.cam1_from_cam0.tolist()}


def rig_from_dict(d: dict[str, Any]) -> StereoRig:
    """Inverse of :func:`rig_to_dict`."""
    def cam(c: dict[str, Any]) -> PinholeCamera:
        return PinholeCamera(width=int(c["width"]), height=int(c["height"]), fx=float(c["fx"]), fy=float(c["fy"]),
                             cx=float(c["cx"]), cy=float(c["cy"]))
    return StereoRig(cam0=cam(d["cam0"]), cam1=cam(d["cam1"]), cam1_from_cam0=np.asarray(d["cam1_from_cam0"]))


def _array_path(root: Path, name: str) -> Path:
    if not _NAME.match(name):
        raise MapError(f"array name {name!r} is not a safe relative name (lowercase words separated by '/')")
    return root / "arrays" / f"{name}.npy"


class MapWriter:
    """Writes a map directory: arrays first, the manifest last (a map without one is incomplete)."""

    def __init__(self, root: Path | str, *, overwrite: bool = False) -> None:
        self.root = Path(root)
        if (self.root / MANIFEST).exists() and not overwrite:
            raise MapError(f"{self.root} already holds a map; remove it or pass overwrite")
        if (self.root / MANIFEST).exists():
            (self.root / MANIFEST).unlink()
        self.root.mkdir(parents=True, exist_ok=True)
        self._arrays: dict[str, dict[str, Any]] = {}

    def add(self, name: str, array: np.ndarray) -> None:
        """Write one array (C order, no pickle) and index it."""
        arr = np.ascontiguousarray(array)
        if arr.dtype == object:
            raise MapError(f"array {name!r} has dtype object; maps store numeric arrays only")
        path = _array_path(self.root, name)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".npy.tmp")
        with tmp.open("wb") as f:
            np.lib.format.write_array(f, arr, allow_pickle=False)
        os.replace(tmp, path)
        self._arrays[name] = {"dtype": arr.dtype.str, "shape": list(arr.shape), "bytes": path.stat().st_size,
                              "sha256": _sha256(path)}

    def finish(self, *, session: str, anchor: GeodeticAnchor, rig: StereoRig, kinds: Iterable[str],
               counts: dict[str, int], meta: dict[str, Any] | None = None) -> Path:
        """Write the manifest atomically; returns its path."""
        manifest = {
            "schema_version": SCHEMA_VERSION,
            "format": "cyberloc-map",
            "session": session,
            "geodetic_anchor": anchor.to_dict(),
            "rig": rig_to_dict(rig),
            "kinds": list(kinds),
            "counts": dict(counts),
            "meta": meta or {},
            "arrays": self._arrays,
        }
        path = self.root / MANIFEST
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(manifest, indent=1, sort_keys=True))
        os.replace(tmp, path)
        return path


@dataclass
class MapStore:
    """A validated, lazily loaded map: arrays are memory-mapped on first access."""

    root: Path
    manifest: dict[str, Any]
    _cache: dict[str, np.ndarray] = field(default_factory=dict, repr=False)

    @classmethod
    def open(cls, root: Path | str, *, verify_checksums: bool = True) -> "MapStore":
        """Open and validate a map directory (schema, anchor, rig, every array's size/header/checksum)."""
        root = Path(root)
        path = root / MANIFEST
        if not path.is_file():
            raise MapError(f"{root}: no {MANIFEST}; not a map, or the map build did not finish (rebuild it)")
        try:
            manifest = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise MapError(f"{path}: manifest is not valid JSON ({exc}); rebuild the map") from exc
        if not isinstance(manifest, dict) or manifest.get("format") != "cyberloc-map":
            raise MapError(f"{path}: not a cyberloc map manifest")
        version = manifest.get("schema_version")
        if version != SCHEMA_VERSION:
            raise MapError(f"{path}: map schema version {version}, this build reads version {SCHEMA_VERSION}; "
                           "rebuild the map with this version of cyberloc")
        try:
            GeodeticAnchor.from_dict(manifest["geodetic_anchor"])
            rig_from_dict(manifest["rig"])
        except (KeyError, TypeError, ValueError, GeometryError) as exc:
            raise MapError(f"{path}: bad anchor or rig ({exc}); rebuild the map") from exc
        store = cls(root=root, manifest=manifest)
        for name, info in manifest.get("arrays", {}).items():
            store._check_file(name, info, verify_checksums)
        return store

    def _check_file(self, name: str, info: dict[str, Any], verify_checksum: bool) -> None:
        path = _array_path(self.root, name)
        if not path.is_file():
            raise MapError(f"{path}: array {name!r} listed in the manifest is missing; rebuild the map")
        size = path.stat().st_size
        if size != info["bytes"]:
            raise MapError(f"{path}: {size} bytes but the manifest says {info['bytes']} (truncated or replaced); "
                           "rebuild the map")
        try:
            with path.open("rb") as f:
                version = np.lib.format.read_magic(f)
                read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                               else np.lib.format.read_array_header_2_0)
                shape, fortran, dtype = read_header(f)
        except (ValueError, OSError) as exc:
            raise MapError(f"{path}: not a valid .npy file ({exc})") from exc
        if list(shape) != info["shape"] or dtype.str != info["dtype"] or fortran:
            raise MapError(f"{path}: holds {dtype.str}{list(shape)}, manifest says {info['dtype']}{info['shape']}")
        if verify_checksum and _sha256(path) != info["sha256"]:
            raise MapError(f"{path}: checksum mismatch (file corrupted); rebuild the map")

    @property
    def session(self) -> str:
        """Name of the reference session."""
        return str(self.manifest["session"])

    @property
    def anchor(self) -> GeodeticAnchor:
        """Geodetic anchor of this map's ENU frame."""
        return GeodeticAnchor.from_dict(self.manifest["geodetic_anchor"])

    @property
    def rig(self) -> StereoRig:
        """The stereo rig of the reference recording."""
        return rig_from_dict(self.manifest["rig"])

    @property
    def kinds(self) -> list[str]:
        """Map kinds present (sfm, slam, dense, disparity)."""
        return list(self.manifest["kinds"])

    @property
    def counts(self) -> dict[str, int]:
        """Summary counts (frames, points per kind, ...)."""
        return dict(self.manifest["counts"])

    def names(self) -> list[str]:
        """Names of the stored arrays."""
        return sorted(self.manifest.get("arrays", {}))

    def has(self, name: str) -> bool:
        """Whether the map stores array `name`."""
        return name in self.manifest.get("arrays", {})

    def array(self, name: str) -> np.ndarray:
        """Array `name`, memory-mapped read-only on first use."""
        if name not in self._cache:
            if not self.has(name):
                raise MapError(f"{self.root}: map has no array {name!r} (has: {', '.join(self.names())})")
            self._cache[name] = np.load(_array_path(self.root, name), mmap_mode="r", allow_pickle=False)
        return self._cache[name]

    def map_from_this(self, anchor: GeodeticAnchor) -> np.ndarray:
        """4x4 transform from this map's ENU frame into `anchor`'s (exact, through ECEF)."""
        return anchor.map_from_other(self.anchor)

    def summary(self) -> str:
        """Human-readable summary (what ``cyberloc map-info`` prints)."""
        m = self.manifest
        a = self.anchor
        lines = [
            f"map:        {self.root}",
            f"session:    {self.session}",
            f"schema:     v{m['schema_version']}",
            f"anchor:     lat {a.lat_deg:.8f} lon {a.lon_deg:.8f} h {a.height_m:.3f} m (ENU map frame origin)",
            f"rig:        {m['rig']['cam0']['width']}x{m['rig']['cam0']['height']} "
            f"fx {m['rig']['cam0']['fx']:.3f} baseline {self.rig.baseline_m:.4f} m",
            f"kinds:      {', '.join(self.kinds) or '-'}",
        ]
        for k, v in sorted(self.counts.items()):
            lines.append(f"  {k:28s} {v}")
        total = sum(i["bytes"] for i in m.get("arrays", {}).values())
        lines.append(f"arrays:     {len(m.get('arrays', {}))} files, {total / 2**20:.1f} MiB")
        return "\n".join(lines)


def check_same_area(stores: "list[MapStore]", max_distance_m: float = MAX_ANCHOR_DISTANCE_M) -> None:
    """MapError when a map's geodetic anchor is more than `max_distance_m` from the first map's."""
    if not stores:
        return
    first = stores[0]
    origin = first.anchor.ecef_from_map[:3, 3]
    for store in stores[1:]:
        d = float(np.linalg.norm(store.anchor.ecef_from_map[:3, 3] - origin))
        if not d <= max_distance_m:
            raise MapError(f"{store.root}: anchored {d / 1000:.0f} km from {first.root} (more than "
                           f"{max_distance_m / 1000:.0f} km); maps used together must cover one area: "
                           "leave out the map of another place")
