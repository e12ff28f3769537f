"""``cyberloc export-mlad``: a run's poses as 4Seasons map-based localization challenge lines (+ its metric)."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the arguments of ``cyberloc export-mlad``."""
    parser.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="a `cyberloc localize` run (poses.tum)")
    parser.add_argument("--pairs", type=Path, required=True, metavar="FILE", help="`ref_ns query_ns` per line")
    parser.add_argument("--reference", type=Path, required=True, metavar="MAP_DIR|REF_BAG",
                        help="the reference session: its map (database frame poses) or its bag (ground truth)")
    parser.add_argument("--out", type=Path, required=True, metavar="FILE", help="submission file to write")
    parser.add_argument("--ground-truth", type=Path, metavar="QUERY_BAG",
                        help="also score the export with the public metric (recall at 0.1/0.2/0.5 m)")


def run(args: argparse.Namespace) -> int:
    """Export, and score when ground truth is given."""
    import numpy as np

    from cyberloc_ros.bagio import BagError
    from cyberloc_ros.evaluation import (
        EvaluationError,
        mlad_recall,
        mlad_relative_poses,
        read_pairs,
        read_tum,
        write_mlad,
    )
    from cyberloc_ros.geometry import GeodeticAnchor
    from cyberloc_ros.mapstore import MapError, MapStore
    from cyberloc_ros.session import load_session

    try:
        report = json.loads((args.run_dir / "report.json").read_text())
        anchor = GeodeticAnchor.from_dict(report["geodetic_anchor"])
        query = read_tum(args.run_dir / "poses.tum")
        pairs = read_pairs(args.pairs)
        if (args.reference / "manifest.json").is_file():
            store = MapStore.open(args.reference, verify_checksums=False)
            t = store.map_from_this(anchor)
            ref = {int(ns): t @ p for ns, p in zip(np.asarray(store.array("frames/frame_ns")),
                                                   np.asarray(store.array("frames/map_from_cam0")))}
        else:
            ref = load_session(args.reference, images=False, anchor=anchor).map_from_cam0_gt
            if not ref:
                raise EvaluationError(f"reference bag {args.reference} has no /ground_truth/pose poses, so the "
                                      "reference frames have no pose; pass --reference the reference session's map "
                                      "or a bag converted from a recording with GNSSPoses.txt poses")
        est = mlad_relative_poses(pairs, ref, query)
        write_mlad(args.out, est)
        print(f"wrote {len(est)} of {len(pairs)} pairs to {args.out}")
        if args.ground_truth:
            gt = load_session(args.ground_truth, images=False, anchor=anchor).map_from_cam0_gt
            if not gt:
                raise EvaluationError(f"bag {args.ground_truth} has no ground truth (no /ground_truth/pose poses), so "
                                      "there is nothing to score the export against; pass --ground-truth a bag "
                                      "converted from the query's recording with its GNSSPoses.txt poses, or leave "
                                      "--ground-truth out to export only")
            truth = mlad_relative_poses(pairs, ref, gt)
            metric = mlad_recall(est, truth)
            print(json.dumps({"pairs_scored": len(truth), "recall": metric}))
    except (OSError, KeyError, BagError, MapError, EvaluationError, ValueError) as exc:
        print(f"cyberloc export-mlad: error: {exc}", file=sys.stderr)
        return 2
    return 0
