"""``cyberloc convert``: a 4Seasons recording folder -> a ROS 2 MCAP bag."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the arguments of ``cyberloc convert``."""
    parser.add_argument("recording", type=Path, metavar="RECORDING_DIR", help="4Seasons recording folder")
    parser.add_argument("--calibration", type=Path, metavar="CALIB_DIR",
                        help="calibration folder (default: ./calibration beside or inside the recording)")
    parser.add_argument("--out", type=Path, required=True, metavar="BAG_DIR", help="bag folder to write")
    parser.add_argument("--keyframes-only", action="store_true", help="only frames with a GNSS ground-truth pose")
    parser.add_argument("--start", type=float, default=0.0, metavar="S", help="skip the first S seconds")
    parser.add_argument("--duration", type=float, metavar="S", help="convert at most S seconds")
    parser.add_argument("--no-images", action="store_true",
                        help="write odometry, ground truth, IMU, GNSS only (the calibration and result.txt may then "
                             "be absent: a ground-truth-only folder converts too)")
    parser.add_argument("--interpolated-ground-truth", action="store_true",
                        help="also write /ground_truth/pose_interpolated for every frame")
    parser.add_argument("--anchor", metavar="LAT,LON,H",
                        help="ENU map origin (default: the first ground-truth position; a recording without "
                             "GNSS has none and needs none: the maps define the map frame)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing bag at --out")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """Convert; print a one-line summary (and skipped frames); exit 2 on bad input."""
    from cyberloc_ros.datasets.convert import ConvertConfig, ConvertError, convert_recording
    from cyberloc_ros.datasets.fourseasons import FourSeasonsError
    from cyberloc_ros.geometry import GeodeticAnchor, GeometryError

    try:
        anchor = None
        if args.anchor:
            parts = args.anchor.split(",")
            if len(parts) != 3:
                raise ValueError(f"--anchor {args.anchor!r} is not LAT,LON,H (three comma-separated numbers)")
            lat, lon, h = (float(v) for v in parts)
            anchor = GeodeticAnchor(lat_deg=lat, lon_deg=lon, height_m=h)
        cfg = ConvertConfig(keyframes_only=args.keyframes_only, start_s=args.start, duration_s=args.duration,
                            images=not args.no_images, interpolated_ground_truth=args.interpolated_ground_truth,
                            anchor=anchor, overwrite=args.overwrite, progress=not args.quiet)
        report = convert_recording(args.recording, args.calibration, args.out, cfg)
    except (ConvertError, FourSeasonsError, GeometryError, ValueError) as exc:
        print(f"cyberloc convert: error: {exc}", file=sys.stderr)
        return 2
    total = sum(report.counts.values())
    anchor = "none (no GNSS)" if report.anchor is None else json.dumps(report.anchor.to_dict())
    print(f"wrote {report.bag_path}: {total} messages on {len(report.counts)} topics; anchor {anchor}")
    for topic, n in sorted(report.counts.items()):
        print(f"  {topic:34s} {n}")
    for note in report.notes:
        print(f"note: {note}")
    if report.skipped_frames:
        print(f"skipped {len(report.skipped_frames)} frames with unreadable images, e.g. "
              f"{report.skipped_frames[0][1]}", file=sys.stderr)
    return 0
