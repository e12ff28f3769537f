"""``cyberloc evaluate``: recall of a run's poses against the query bag's ground truth, tables, JSON, plots.

A run directory holds ``poses.tum`` (the final poses, ``map`` from cam0), optionally one
``methods/<name>.tum`` per stage or baseline (Ref_i, merged, greedy, consensus, PGO, ...), and
``report.json`` (with ``ecef_from_map``: the map frame of the poses).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["add_arguments", "evaluate_run", "run", "write_run"]

STAGE_ORDER = ("merged", "greedy", "consensus", "PGO", "PGO_2D2D", "PGO_2D3D", "PGBA")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the arguments of ``cyberloc evaluate``."""
    parser.add_argument("run_dir", type=Path, metavar="RUN_DIR",
                        help="a run folder (poses.tum, report.json) or the recording `cyberloc localize` wrote "
                             "(RUN_DIR/recording; evaluated into a sibling folder <recording>_evaluation)")
    parser.add_argument("--ground-truth", type=Path, required=True, metavar="QUERY_BAG",
                        help="the query bag, or a ground-truth bag of the query (`cyberloc convert --no-images` of "
                             "a folder with its GNSSPoses.txt); its /ground_truth/pose keyframes are the reference")


def write_run(run_dir: Path, result: Any, *, final: str = "PGBA", timings: dict[str, float] | None = None) -> None:
    """Write a batch result as a run directory (poses.tum, methods/*.tum, report.json)."""
    from cyberloc_ros.evaluation import write_tum

    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "methods").mkdir(exist_ok=True)
    names = {m: f"Ref_{i}" for i, m in enumerate(result.map_ids)}
    for m, label in names.items():
        write_tum(run_dir / "methods" / f"{label}.tum", result.poses_of(m))
    for method in STAGE_ORDER:
        if method in ("merged",) and not result.merged:
            continue
        if method in result.refined or method in ("merged", "greedy", "consensus"):
            write_tum(run_dir / "methods" / f"{method}.tum", result.poses_of(method))
    final_poses = result.poses_of(final)
    write_tum(run_dir / "poses.tum", final_poses)
    frames = []
    for f in result.frames:
        ok = f.stamp_ns in final_poses
        reasons = sorted({c.failure for c in f.candidates if not c.ok and c.failure})
        frames.append({"stamp_ns": f.stamp_ns, "received": True, "localized": ok,
                       "failure": None if ok else ("; ".join(reasons) or "no pose")})
    report = {
        "mode": "offline batch",
        "final_method": final,
        "reference_sessions": {f"Ref_{i}": m for i, m in enumerate(result.map_ids)},
        "ecef_from_map": result.anchor.ecef_from_map.tolist(),
        "geodetic_anchor": result.anchor.to_dict(),
        "frames_received": len(frames),
        "frames_localized": int(sum(fr["localized"] for fr in frames)),
        "frames": frames,
        "timings_s": {**(timings or {}), **result.timings_s},
    }
    (run_dir / "report.json").write_text(json.dumps(report, indent=1))


def evaluate_run(run_dir: Path, query_bag: Path) -> dict[str, Any]:
    """Recall tables of every method in `run_dir` against the query's ground truth; plots; returns the JSON."""
    from cyberloc_ros.evaluation import (
        EvaluationError,
        evaluate_poses,
        format_recall_table,
        plot_errors,
        plot_trajectories,
        read_tum,
    )
    from cyberloc_ros.geometry import GeodeticAnchor
    from cyberloc_ros.session import load_session

    report = json.loads((run_dir / "report.json").read_text())
    run_anchor = GeodeticAnchor.from_dict(report["geodetic_anchor"])
    gt_all = load_session(query_bag, images=False, anchor=run_anchor).map_from_cam0_gt
    if not gt_all:
        raise EvaluationError(
            f"bag {query_bag} has no ground truth (no /ground_truth/pose poses: it was converted from a recording "
            "without GNSS), so there is nothing to score the run against; pass --ground-truth a bag converted from "
            "this query's recording with its GNSSPoses.txt poses (`cyberloc convert RECORDING --no-images --out "
            "GT_BAG` works for a folder of times.txt, GNSSPoses.txt and Transformations.txt)")
    # Every frame the run was given counts (a frame without a pose is a miss); frames a run was
    # never given (--every N) are outside it.
    given = {int(f["stamp_ns"]) for f in report.get("frames", [])}
    gt = {k: v for k, v in gt_all.items() if not given or k in given}
    if not gt:
        raise EvaluationError(
            f"none of the {len(given)} frames of {run_dir} has a ground-truth pose in {query_bag} (its "
            f"{len(gt_all)} poses span stamps {min(gt_all)}..{max(gt_all)} ns), so there is nothing to score; pass "
            "--ground-truth the ground-truth bag of the query this run localized")
    print(f"evaluated on {len(gt)} of {len(gt_all)} ground-truth frames (those the run was given)")
    methods: dict[str, dict[int, np.ndarray]] = {}
    mdir = run_dir / "methods"
    if mdir.is_dir():
        refs = sorted(p for p in mdir.glob("Ref_*.tum"))
        for p in refs:
            methods[p.stem] = read_tum(p)
        for name in STAGE_ORDER:
            if (mdir / f"{name}.tum").is_file():
                methods[name] = read_tum(mdir / f"{name}.tum")
    methods["final"] = read_tum(run_dir / "poses.tum")
    res = {name: evaluate_poses(name, poses, gt) for name, poses in methods.items()}
    single = [res[n] for n in res if n.startswith("Ref_")] + [res[n] for n in ("merged", "greedy", "consensus")
                                                              if n in res]
    refine = [res[n] for n in ("consensus", "PGO", "PGO_2D2D", "PGO_2D3D", "PGBA") if n in res]
    text = [format_recall_table(single, "Localization and consensus (paper Tables 2-3)")]
    if len(refine) > 1:
        text.append(format_recall_table(refine, "Refinement (paper Tables 4-5; consensus = Baseline)"))
    text.append(format_recall_table([res["final"]], "Final poses (poses.tum)"))
    print("\n\n".join(text))
    (run_dir / "tables.md").write_text("\n\n".join(text) + "\n")
    stamps = sorted(gt)
    before = methods.get("consensus", {})
    after = methods["final"]
    plot_trajectories(run_dir / "trajectory.png", gt, {"before refinement (consensus)": before,
                                                       "after refinement": after},
                      title="query trajectory (top view, map frame)")
    plot_errors(run_dir / "errors.png", [r for r in (res.get("consensus"), res["final"]) if r is not None], stamps)
    out = {"ground_truth_frames": len(gt_all), "evaluated_frames": len(gt), "methods": {n: r.to_dict() for n, r in res.items()},
           "reference_sessions": report.get("reference_sessions", {})}
    (run_dir / "evaluation.json").write_text(json.dumps(out, indent=1))
    return out


def run(args: argparse.Namespace) -> int:
    """Evaluate; exit 2 with a clear message on a bad run directory or bag."""
    from cyberloc_ros.bagio import BagError
    from cyberloc_ros.evaluation import EvaluationError
    from cyberloc_ros.recording import RecordingError, is_recording, read_recording, write_run_dir

    if is_recording(args.run_dir):  # its poses and finished frames as a run folder beside it
        try:
            args.run_dir = write_run_dir(read_recording(args.run_dir),
                                         args.run_dir.with_name(args.run_dir.name + "_evaluation"))
        except RecordingError as exc:
            print(f"cyberloc evaluate: error: {exc}", file=sys.stderr)
            return 2
    if not (args.run_dir / "poses.tum").is_file() or not (args.run_dir / "report.json").is_file():
        print(f"cyberloc evaluate: error: {args.run_dir} has no poses.tum/report.json; run `cyberloc localize` first",
              file=sys.stderr)
        return 2
    try:
        evaluate_run(args.run_dir, args.ground_truth)
    except (BagError, EvaluationError, ValueError) as exc:
        print(f"cyberloc evaluate: error: {exc}", file=sys.stderr)
        return 2
    return 0
