"""``cyberloc map``: build the maps and retrieval database of a reference session bag."""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the arguments of ``cyberloc map``."""
    parser.add_argument("bag", type=Path, metavar="BAG", help="reference session bag (from `cyberloc convert`)")
    parser.add_argument("--out", type=Path, required=True, metavar="MAP_DIR", help="map directory to write")
    parser.add_argument("--kinds", default="sfm,slam,dense,disparity",
                        help="comma-separated map kinds (default: all four)")
    parser.add_argument("--preset", default="default", help="fast | default | precise (sub-pixel patch-aligned points, 2-4x smaller errors, 2-4x slower) | accurate (precise + 40 pairs, 4000 features)")
    parser.add_argument("--pairs", type=int, metavar="K", help="retrieved pairs per frame (paper: 40)")
    parser.add_argument("--workers", type=int, help="feature extraction and patch alignment processes (default 2)")
    parser.add_argument("--dense-matcher-onnx", metavar="FILE", help="pairwise ONNX matcher for the dense map")
    parser.add_argument("--stereo-onnx", metavar="FILE", help="ONNX stereo model for the disparity map")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing map at --out")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    """Build the map; print counts and timings; exit 2 on bad input."""
    from cyberloc_ros.bagio import BagError
    from cyberloc_ros.features import FeatureError
    from cyberloc_ros.mapping import PRESETS, MappingError, build_map
    from cyberloc_ros.mapstore import MapError
    from cyberloc_ros.session import SessionError, load_session

    if args.preset not in PRESETS:
        print(f"cyberloc map: error: unknown preset {args.preset!r}; choose from {', '.join(PRESETS)}",
              file=sys.stderr)
        return 2
    try:
        cfg = replace(PRESETS[args.preset], kinds=tuple(k.strip() for k in args.kinds.split(",") if k.strip()),
                      progress=not args.quiet)
        if args.pairs:
            cfg = replace(cfg, pairs_per_frame=args.pairs)
        if args.workers:
            cfg = replace(cfg, workers=args.workers)
        if args.dense_matcher_onnx:
            cfg = replace(cfg, dense_matcher_onnx=args.dense_matcher_onnx)
        if args.stereo_onnx:
            cfg = replace(cfg, stereo_onnx=args.stereo_onnx)
        session = load_session(args.bag)
        report = build_map(session, args.out, cfg, overwrite=args.overwrite)
    except (BagError, SessionError, MappingError, MapError, FeatureError) as exc:
        print(f"cyberloc map: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote map {report.map_dir} ({report.frames} database frames)")
    print(json.dumps({"counts": report.counts, "timings_s": {k: round(v, 2) for k, v in report.timings_s.items()}},
                     indent=1))
    return 0
