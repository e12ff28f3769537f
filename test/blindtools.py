"""Test helper: a copy of a 4Seasons recording as a drive without GNSS looks (a challenge query)."""
from __future__ import annotations

import shutil
from pathlib import Path

IDENTITY_BLOCK = "0.000000,0.000000,0.000000,0.000000,0.000000,0.000000,1.000000"
GNSS_TRANSFORMS = ("transform_w_gpsw", "transform_e_gpsw", "transform_gps_imu")


def identity_gnss_transforms(text: str) -> str:
    """Transformations.txt text with the GNSS transform blocks replaced by the identity."""
    out, block = [], None
    for line in text.splitlines():
        if line.startswith("#"):
            block = line.lstrip("#").split(":")[0].strip()
            out.append(line)
        elif line.strip() and block in GNSS_TRANSFORMS:
            out.append(IDENTITY_BLOCK)
        else:
            out.append(line)
    return "\n".join(out) + "\n"


def make_blind_recording(src: Path, dst: Path) -> Path:
    """Copy recording `src` to `dst` without its GNSS: GNSSPoses.txt blanked to its header line,
    septentrio.nmea deleted, identity GNSS transforms. KeyFrameData/ (never read by the converter)
    is dropped; images are linked, not copied."""
    dst.mkdir(parents=True)
    for item in src.iterdir():
        if item.name in ("septentrio.nmea", "KeyFrameData"):
            continue
        if item.is_dir():
            (dst / item.name).symlink_to(item.resolve(), target_is_directory=True)
        else:
            shutil.copy(item, dst / item.name)
    header = (src / "GNSSPoses.txt").read_text().splitlines()[0]
    assert header.startswith("#"), header
    (dst / "GNSSPoses.txt").write_text(header + "\n")
    (dst / "Transformations.txt").write_text(identity_gnss_transforms((src / "Transformations.txt").read_text()))
    return dst
