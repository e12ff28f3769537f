"""``cyberloc synth``: render a synthetic multi-season street as 4Seasons recording folders."""
from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

__all__ = ["PRESET_NAMES", "add_arguments", "run"]

# The names of synth_scene.PRESETS (kept here so `cyberloc --help` does not import the generator).
PRESET_NAMES = ("tiny", "demo", "benchmark", "drive", "drive-city", "drive-tiny")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the arguments of ``cyberloc synth``."""
    parser.add_argument("--out", type=Path, required=True, metavar="DIR",
                        help="folder to write calibration/, recording_*/ and scene.json into")
    parser.add_argument("--preset", choices=PRESET_NAMES, default="demo",
                        help="street family (the demo's canyon, 10 Hz): tiny ~30, demo ~240, benchmark ~1000 "
                             "frames per full session; drive family (real 4Seasons paths, 30 Hz, 5-30 m/s, blind "
                             "winter/night/fog queries, low sun, rain, dusk references): drive (old town), "
                             "drive-city, drive-tiny (default: demo)")
    parser.add_argument("--sessions", type=int, metavar="N",
                        help="number of recordings including the queries (default: the preset's; street 4: the "
                             "query + 3 references)")
    parser.add_argument("--query", type=int, metavar="I",
                        help="index of the (main) query session (default 0); it covers the whole route and has "
                             "no changed stretch, the others are references")
    parser.add_argument("--frames", type=int, metavar="N",
                        help="frames of a full-coverage session (drive: of the main query); sets the route length "
                             "(overrides the preset)")
    parser.add_argument("--seed", type=int, metavar="S", help="random seed (default: the preset's); same seed, "
                        "same bytes")
    parser.add_argument("--conditions", metavar="C1,C2,...",
                        help="condition per session from day, overcast, dusk, night, snow, low-sun, rain, fog, "
                             "winter, night-traffic (default: the preset's)")
    parser.add_argument("--trajectory", type=Path, metavar="FILE",
                        help="lay the street along the path of a 't tx ty tz ...' trajectory file")
    parser.add_argument("--blind-queries", action="store_true",
                        help="write the queries without GNSS (header-only GNSSPoses.txt, no septentrio.nmea, "
                             "identity GNSS transforms) and their truth under ground_truth/<recording>/ (the drive "
                             "presets always do)")
    parser.add_argument("--write-depth", action="store_true",
                        help="also write undistorted_images/depth_cam0/<ns>.npy (float32 z-depth, m)")
    parser.add_argument("--workers", type=int, metavar="N", help="render processes (default: all cores)")
    parser.add_argument("--overwrite", action="store_true", help="replace a scene already in --out")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """Generate the scene; print a summary per session; exit 2 on bad parameters."""
    from cyberloc_ros.datasets.synth import PRESETS, SynthError, generate, ground_truth_folder

    try:
        cfg = PRESETS[args.preset]
        overrides = {k: getattr(args, k) for k in ("sessions", "query", "frames", "seed", "workers")
                     if getattr(args, k) is not None}
        if args.sessions is not None and args.sessions != cfg.sessions:
            # The preset's per-session lists no longer fit: the family's default cycles take over.
            overrides.update(conditions=(), speeds_mps=(),
                             extra_queries=tuple(q for q in cfg.extra_queries
                                                 if q < args.sessions and q != overrides.get("query", cfg.query)))
        if args.conditions:
            overrides["conditions"] = tuple(c.strip() for c in args.conditions.split(",") if c.strip())
        if args.trajectory is not None:
            if not args.trajectory.is_file():
                raise SynthError(f"--trajectory {args.trajectory}: file not found")
            overrides.update(trajectory=str(args.trajectory), route_name=None)
        if args.blind_queries:
            overrides["blind_queries"] = True
        cfg = replace(cfg, write_depth=args.write_depth, progress=not args.quiet, **overrides)
        t0 = time.monotonic()
        scene = generate(cfg, args.out, overwrite=args.overwrite)
    except (SynthError, OSError) as exc:
        print(f"cyberloc synth: error: {exc}", file=sys.stderr)
        return 2
    frames = sum(p.num_frames for p in scene.sessions)
    print(f"wrote {len(scene.sessions)} recordings ({frames} frames, {2 * frames} images) and scene.json to "
          f"{args.out} in {time.monotonic() - t0:.1f} s")
    for p in scene.sessions:
        stretch = "" if p.hard_stretch_s_m is None else \
            f", changed stretch s={p.hard_stretch_s_m[0]:.0f}-{p.hard_stretch_s_m[1]:.0f} m"
        speed = "" if cfg.family != "drive" else f", {p.speed_mps.mean():.1f} m/s"
        blind = "" if not p.blind else f", no GNSS (truth: {ground_truth_folder(p)})"
        print(f"  {p.name}  {p.role:9s} {p.condition:13s} {p.num_frames:5d} frames, "
              f"s={p.coverage_s_m[0]:.0f}-{p.coverage_s_m[1]:.0f} m, lane {p.lane_offset_m:+.2f} m{speed}{stretch}"
              f"{blind}")
    return 0
