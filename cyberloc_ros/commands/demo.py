"""``cyberloc demo``: the node graph on the embedded synthetic scene, end to end.

Scene -> bags -> maps (built once, then reused) -> the query bag replayed through the node graph at
the recorded rate (:func:`cyberloc_ros.runtime.run_localization`, what ``cyberloc localize`` runs)
-> the streamed poses against the query's ground truth. The demo's evaluation reads the ground
truth (for its progress line and its tables); the graph never does. ``--with-batch`` adds the
offline batch pipeline over the same frames beside the streamed figures.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any, Mapping

__all__ = ["add_arguments", "format_demo_tables", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the arguments of ``cyberloc demo``."""
    parser.add_argument("--out", type=Path, default=Path("runs/demo"), metavar="DIR",
                        help="folder for data, maps, the run, its recording, report and plots (default runs/demo)")
    parser.add_argument("--preset", choices=("tiny", "demo", "benchmark"), default="demo",
                        help="size of the synthetic scene (default demo)")
    parser.add_argument("--rate", type=float, default=1.0,
                        help="replay rate (default 1: the recorded speed, frames due while two are in the graph "
                             "are dropped and count as misses of all frames; 0: every frame, paced by the graph)")
    parser.add_argument("--every", type=int, default=1, metavar="N",
                        help="replay every N-th query frame only (default 1: every frame)")
    parser.add_argument("--with-batch", action="store_true",
                        help="also run the offline batch pipeline over the frames the graph was given and show it "
                             "beside the streamed poses")
    parser.add_argument("--domain-id", type=int, default=None, metavar="N",
                        help="ROS domain of the graph, as for `cyberloc localize`: default $ROS_DOMAIN_ID, else 0, so "
                             "your own nodes see /cyberloc/pose (printed when the graph starts)")
    parser.add_argument("--isolated", action="store_true",
                        help="run the graph in a private domain reserved on this host instead")
    parser.add_argument("--seed", type=int, help="scene seed (default: the preset's)")
    parser.add_argument("--kinds", default="sfm,slam,dense,disparity", help="map kinds to build")
    parser.add_argument("--quiet", action="store_true", help="no progress bars or progress lines")


def format_demo_tables(figures: Mapping[str, Any]) -> str:
    """The demo's tables from :func:`cyberloc_ros.bench.graph.evaluate_graph_run`'s figures: recall of the
    streamed poses over the frames the graph was given and over all ground-truth frames (batch beside it)."""
    cols = [(f"streamed, frames given ({figures['evaluated_frames']})", figures["streamed"]),
            (f"streamed, of all frames ({figures['ground_truth_frames']})", figures["streamed_all_frames"])]
    if "batch" in figures:
        cols.append((f"batch PGBA ({figures.get('batch_mode')}, same frames)", figures["batch"]))
    lines = ["| threshold | " + " | ".join(c for c, _ in cols) + " |", "|---|" + "---|" * len(cols)]
    for th in figures["streamed"]["recall"]:
        lines.append(f"| {th} | " + " | ".join(f"{100 * c['recall'][th]:.1f}%" for _, c in cols) + " |")
    lines.append("| localized | " + " | ".join(f"{c['localized']}/{c['frames']}" for _, c in cols) + " |")
    fmt = lambda v, spec=".2f": "-" if v is None else format(v, spec)  # noqa: E731
    lat = figures.get("latency_s") or {}
    rss = (figures.get("peak_rss_mb") or {}).get("total")
    lines += ["", "| node graph | value |", "|---|---|",
              f"| frames published / dropped at the replay | {figures.get('frames_published')} / "
              f"{figures.get('frames_dropped')} |",
              f"| frames localized / failed / lost in the graph | {figures.get('frames_localized')} / "
              f"{figures.get('frames_failed')} / {figures.get('frames_lost')} |",
              f"| frames/s (finished / time) | {fmt(figures.get('sustained_fps'))} |",
              f"| latency image-to-pose p50 / p95 (s) | {fmt(lat.get('p50'))} / {fmt(lat.get('p95'))} |",
              f"| peak RSS of the graph (MB) | {fmt(rss, '.0f')} |"]
    return "\n".join(lines)


def _write_plots(run_dir: Path, query_bag: Path, report: Mapping[str, Any]) -> None:
    from cyberloc_ros.evaluation import evaluate_poses, plot_errors, plot_trajectories, read_tum
    from cyberloc_ros.geometry import GeodeticAnchor
    from cyberloc_ros.session import load_session

    anchor = GeodeticAnchor.from_dict(report["geodetic_anchor"])
    gt = load_session(query_bag, images=False, anchor=anchor).map_from_cam0_gt
    poses = read_tum(run_dir / "poses.tum")
    plot_trajectories(run_dir / "trajectory.png", gt, {"streamed /cyberloc/pose": poses},
                      title="query trajectory (top view, map frame)")
    plot_errors(run_dir / "errors.png", [evaluate_poses("streamed /cyberloc/pose", poses, gt)], sorted(gt))


def run(args: argparse.Namespace) -> int:
    """Prepare the data, run the graph, print the tables; write evaluation.json, tables.md and plots."""
    from cyberloc_ros.bagio import bag_summary
    from cyberloc_ros.bench.data import prepare_synthetic
    from cyberloc_ros.bench.graph import evaluate_graph_run
    from cyberloc_ros.mapstore import MapStore
    from cyberloc_ros.runtime import LocalizeConfig, LocalizeError, ProgressPrinter, run_localization
    from cyberloc_ros.session import load_session
    from cyberloc_ros.tables import IMAGE0

    out: Path = args.out
    progress = not args.quiet
    timings: dict[str, float] = {}
    t_all = time.perf_counter()
    kinds = tuple(k.strip() for k in args.kinds.split(",") if k.strip())
    step = iter(range(1, 4))
    data = prepare_synthetic(out / "data", args.preset, kinds=kinds, seed=args.seed, progress=progress,
                             log=lambda m: print(f"[{next(step)}/5] {m}", flush=True))
    timings["prepare_s"] = time.perf_counter() - t_all

    query_bag = data.bags[data.query]
    run_dir = out / "run"
    config = LocalizeConfig(maps=tuple(data.maps), bag=query_bag, out=run_dir, rate=args.rate, every=args.every,
                            domain_id=args.domain_id, isolated=args.isolated)
    images = next((t.count for t in bag_summary(query_bag).topics if t.name == IMAGE0), 0)
    anchor = MapStore.open(data.maps[0], verify_checksums=False).anchor  # the run's map frame (its first map's)
    ground_truth = load_session(query_bag, images=False, anchor=anchor).map_from_cam0_gt
    print(f"[4/5] node graph: {len(data.maps)} maps, query {data.query} ({images} frames, "
          f"{len(ground_truth)} with ground truth) replayed at rate {args.rate:g}", flush=True)
    line = ProgressPrinter(len(range(0, images, max(1, args.every))), ground_truth)
    t0 = time.perf_counter()
    try:
        result = run_localization(config, progress=None if args.quiet else line,
                                  echo=lambda m: print("  " + m.replace("\n", "\n  "), flush=True))
    except LocalizeError as exc:
        print(f"cyberloc demo: error: {exc}", file=sys.stderr)
        return 2
    timings["graph_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    figures = evaluate_graph_run(run_dir, query_bag, data.maps, batch=args.with_batch, full_batch=False)
    _write_plots(run_dir, query_bag, result.report)
    timings["evaluate_s"] = time.perf_counter() - t0
    timings["total_s"] = time.perf_counter() - t_all
    figures["timings_s"] = timings
    tables = format_demo_tables(figures)
    (run_dir / "evaluation.json").write_text(json.dumps(figures, indent=1, default=str))
    (run_dir / "tables.md").write_text(tables + "\n")
    print(f"[5/5] streamed /cyberloc/pose against the ground truth ({figures['evaluated_frames']} of "
          f"{figures['ground_truth_frames']} ground-truth frames given to the graph; a frame without a pose is a "
          "miss)\n")
    print(tables)
    print(f"\nwrote {run_dir} (poses.tum, report.json, evaluation.json, tables.md, trajectory.png, errors.png"
          + (f", {result.recording.name}/" if result.recording is not None else "") + ")")
    print(f"total {timings['total_s']:.0f} s (data {timings['prepare_s']:.0f} s, graph {timings['graph_s']:.0f} s, "
          f"evaluation {timings['evaluate_s']:.0f} s)")
    return result.exit_code
