"""``cyberloc bench graph``: the multi-process node graph at the recorded rate, against the issue's targets.

One ``cyberloc localize`` run (five node processes + replay) on the synthetic benchmark query at
``--rate 1.0``: frames due while two frames are in the graph are dropped at the replay and
counted. Reported: sustained frames per second, image-to-pose latency p50/p95, drops, total and
per-process peak RSS, and the recall of the streamed ``/cyberloc/pose`` (poses.tum) next to the
offline batch pipeline (:func:`cyberloc_ros.pipeline.run_batch`, PGBA) on exactly the frames the
graph was given. Timings depend on the machine's load: the JSON records the load average.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from cyberloc_ros.bench.provenance import write_result
from cyberloc_ros.tables import IMAGE0

__all__ = ["TARGETS", "evaluate_graph_run", "format_markdown", "run_graph_benchmark", "streamed_sigma_coverage"]

# The issue's "done when" figures.
TARGETS = {"fps_min": 5.0, "latency_p95_s_max": 0.5, "rss_total_mb_max": 3 * 1024.0,
           "recall_min": {"0.1": 0.90, "0.5": 0.99}, "batch_gap_points_max": 2.0}


def _run_localize(map_dirs: Sequence[Path], bag: Path, run_dir: Path, rate: float, every: int,
                  stall_timeout_s: float, tracking: bool = True) -> tuple[int, float]:
    cmd = [sys.executable, "-m", "cyberloc_ros.cli", "localize", "--maps", *map(str, map_dirs), "--bag", str(bag),
           "--out", str(run_dir), "--rate", str(rate), "--every", str(every),
           "--stall-timeout", str(stall_timeout_s), "--isolated", *([] if tracking else ["--no-tracking"])]
    run_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    with (run_dir.parent / "localize.log").open("w") as log:
        rc = subprocess.call(cmd, stdout=log, stderr=subprocess.STDOUT, env=dict(os.environ))
    return rc, time.monotonic() - t0


def run_graph_benchmark(map_dirs: Sequence[Path], query_bag: Path, out_dir: Path, *, rate: float = 1.0,
                        every: int = 1, batch: bool = True, stall_timeout_s: float = 20.0,
                        tracking: bool = True, full_batch: bool = True, ground_truth: Path | None = None,
                        echo: Callable[[str], None] | None = print) -> dict[str, Any]:
    """Run the graph at `rate`, evaluate its streamed poses and the batch pipeline's; write graph.json/.md.

    `ground_truth`: the bag holding the query's /ground_truth/pose (a query without GNSS has its ground
    truth in a bag of its own); default the query bag.

    The batch references: the same mode as the graph (tracked keyframes over every frame the graph
    was given, or full localization of each), and with `full_batch` also full per-frame
    localization of the ground-truth frames. The streamed poses must be within 2 points of both.
    """
    from cyberloc_ros.bagio import bag_summary

    out_dir.mkdir(parents=True, exist_ok=True)
    run_dir = out_dir / "run"
    load_before = os.getloadavg()
    rc, wall_s = _run_localize(map_dirs, query_bag, run_dir, rate, every, stall_timeout_s, tracking)
    load_after = os.getloadavg()
    if not (run_dir / "report.json").is_file():
        raise RuntimeError(f"cyberloc localize exited with {rc} and wrote no report; see {out_dir / 'localize.log'}")
    summary = bag_summary(query_bag)
    images = next((t.count for t in summary.topics if t.name == IMAGE0), 0)
    duration_s = ((summary.end_ns - summary.start_ns) / 1e9 if summary.start_ns is not None
                  and summary.end_ns is not None else None)
    result: dict[str, Any] = {
        "query_bag": str(query_bag), "maps": [str(m) for m in map_dirs], "rate": rate, "every": every,
        "exit_code": rc, "wall_s": wall_s,
        "load_average_1_5_15": {"before": list(load_before), "after": list(load_after)},
        "images_in_bag": images, "bag_duration_s": duration_s,
    }
    result["ground_truth_bag"] = str(ground_truth if ground_truth is not None else query_bag)
    result.update(evaluate_graph_run(run_dir, query_bag, map_dirs, batch=batch, full_batch=full_batch,
                                     ground_truth=ground_truth))
    result["targets"] = _check_targets(result)
    text = format_markdown(result)
    write_result(out_dir / "graph.json", result, markdown=text,
                 title=f"Node graph at rate {rate:g}: query {Path(query_bag).name}")
    (out_dir / "graph.md").write_text(text + "\n")
    if echo is not None:
        echo(text)
        echo(f"\nwrote {out_dir / 'graph.json'} and {out_dir / 'graph.md'}")
    return result


def evaluate_graph_run(run_dir: Path, query_bag: Path, map_dirs: Sequence[Path], *, batch: bool = True,
                       full_batch: bool = True, ground_truth: Path | None = None) -> dict[str, Any]:
    """The figures of a finished ``cyberloc localize`` run in `run_dir` against the query's ground truth.

    ``streamed``: the recall of poses.tum over the ground-truth frames the graph was given (a frame
    without a pose is a miss); ``streamed_all_frames``: over every ground-truth frame of the bag (a
    frame dropped at the replay or skipped by ``--every`` is a miss too). With `batch`, the offline
    batch pipeline in the run's mode over the same frames (and with `full_batch`, in tracking mode,
    full per-frame localization as well) and the streamed poses' gap to it in points.
    """
    from dataclasses import replace

    from cyberloc_ros.evaluation import evaluate_poses, read_tum
    from cyberloc_ros.geometry import GeodeticAnchor
    from cyberloc_ros.localization import PRESETS as LOCALIZATION_PRESETS
    from cyberloc_ros.pipeline import BatchConfig, run_batch
    from cyberloc_ros.session import load_session
    from cyberloc_ros.tracking import TrackingConfig, with_keyframe_policy

    rep = json.loads((run_dir / "report.json").read_text())
    tracking = rep.get("tracking") is not None
    # Streamed poses against ground truth, over every frame the graph was given (no pose = a miss).
    anchor = GeodeticAnchor.from_dict(rep["geodetic_anchor"])
    gt_all = load_session(ground_truth if ground_truth is not None else query_bag, images=False,
                          anchor=anchor).map_from_cam0_gt
    given = sorted(int(f["stamp_ns"]) for f in rep.get("frames", []) if int(f["stamp_ns"]) in gt_all)
    gt = {k: gt_all[k] for k in given}
    poses = read_tum(run_dir / "poses.tum")
    streamed = evaluate_poses("graph /cyberloc/pose", poses, gt)
    result: dict[str, Any] = {
        "tracking": rep.get("tracking"),
        "frames_published": rep.get("frames_published"), "frames_dropped": rep.get("frames_dropped"),
        "frames_localized": rep.get("frames_localized"), "frames_failed": rep.get("frames_failed"),
        "frames_lost": rep.get("frames_lost"),
        "sustained_fps": rep.get("throughput_fps"),
        "latency_s": rep.get("latency_s"), "latency_live_s": rep.get("latency_live_s"),
        "frames_backfilled": rep.get("frames_backfilled"), "stage_time_s": rep.get("stage_time_s"),
        "peak_rss_mb": rep.get("peak_rss_mb"), "graph_ready_s": rep.get("graph_ready_s"), "run_s": rep.get("run_s"),
        "maps_source_images": _map_source_images(map_dirs),
        "rss_with_three_1000_frame_maps_mb": None,
        "streamed": streamed.to_dict(), "evaluated_frames": len(gt),
        "streamed_all_frames": evaluate_poses("graph /cyberloc/pose (of all frames)", poses, gt_all).to_dict(),
        "ground_truth_frames": len(gt_all),
        "streamed_1sigma_coverage": streamed_sigma_coverage(rep.get("frames", []), poses, gt),
    }
    src = list(result["maps_source_images"].values())
    if len(src) >= 3 and all(n is not None and n >= 1000 for n in src):  # maps of 1,000-image recordings
        result["rss_with_three_1000_frame_maps_mb"] = (result.get("peak_rss_mb") or {}).get("total")
    if batch and gt:
        t0 = time.perf_counter()
        if tracking:  # the same keyframes-and-tracking pipeline, over the frames the graph was given
            received = tuple(sorted(int(f["stamp_ns"]) for f in rep.get("frames", [])))
            stereo = (rep.get("tracking") or {}).get("keyframe_cameras", "stereo") == "stereo"
            cfg = BatchConfig(stamps=received, progress=False, merged_baseline=False, variants=("PGBA",),
                              tracking=with_keyframe_policy(TrackingConfig(), rep.get("tracking") or {}),
                              localization=replace(LOCALIZATION_PRESETS["default"], keyframe_stereo=stereo))
        else:
            cfg = BatchConfig(stamps=tuple(given), progress=False, merged_baseline=False, variants=("PGBA",))
        res = run_batch(map_dirs, query_bag, cfg)
        offline = evaluate_poses("batch PGBA", res.poses_of("PGBA"), gt)
        consensus = evaluate_poses("batch consensus", res.poses_of("consensus"), gt)
        result["batch_mode"] = "tracking" if tracking else "full"
        result["batch"] = offline.to_dict()
        result["batch_consensus"] = consensus.to_dict()
        result["batch_s"] = time.perf_counter() - t0
        gaps = {f"{t:g}": 100 * (streamed.recall[t] - offline.recall[t]) for t in streamed.recall}
        if tracking and full_batch:  # and full per-frame localization, the pipeline tracking replaces
            t0 = time.perf_counter()
            full = run_batch(map_dirs, query_bag, BatchConfig(stamps=tuple(given), progress=False,
                                                             merged_baseline=False, variants=("PGBA",)))
            full_rec = evaluate_poses("batch PGBA (full per frame)", full.poses_of("PGBA"), gt)
            result["batch_full"] = full_rec.to_dict()
            result["batch_full_s"] = time.perf_counter() - t0
            result["streamed_minus_batch_full_points"] = {f"{t:g}": 100 * (streamed.recall[t] - full_rec.recall[t])
                                                          for t in streamed.recall}
            gaps = {k: min(v, result["streamed_minus_batch_full_points"][k]) for k, v in gaps.items()}
        result["streamed_minus_batch_points"] = gaps
    return result


def streamed_sigma_coverage(frames: Sequence[dict[str, Any]], poses: dict[int, np.ndarray],
                            gt: dict[int, np.ndarray]) -> dict[str, Any] | None:
    """How often the published 1-sigma bound (report.json ``sigma_xyz_m``, map axes) holds the true
    translation error, over the ground-truth frames with a pose and a covariance: all axes and per axis
    (a Gaussian: 68.3 %), with the median sigma and the median absolute error per axis, and the rank
    (Spearman) correlation between each frame's published sigma and its true error (norms over the axes):
    whether a larger sigma marks a worse pose, which coverage alone does not say."""
    sig = {int(f["stamp_ns"]): np.asarray(f["sigma_xyz_m"], np.float64) for f in frames
           if f.get("sigma_xyz_m") is not None}
    keys = [k for k in sorted(gt) if k in poses and k in sig]
    if not keys:
        return None
    err = np.abs(np.array([poses[k][:3, 3] - gt[k][:3, 3] for k in keys]))
    s = np.array([sig[k] for k in keys])
    inside = err <= s
    return {"frames": len(keys), "all_axes": float(inside.mean()), "per_axis_xyz": inside.mean(axis=0).tolist(),
            "median_sigma_xyz_m": np.median(s, axis=0).tolist(),
            "median_abs_error_xyz_m": np.median(err, axis=0).tolist(),
            "rank_correlation": rank_correlation(np.linalg.norm(s, axis=1), np.linalg.norm(err, axis=1))}


def rank_correlation(a: np.ndarray, b: np.ndarray) -> float | None:
    """Spearman's rank correlation of two samples (ties get their mean rank); None below 3 values or when one
    sample is constant."""
    a, b = np.asarray(a, np.float64).ravel(), np.asarray(b, np.float64).ravel()
    if len(a) != len(b):
        raise ValueError(f"rank correlation of samples of {len(a)} and {len(b)} values")
    if len(a) < 3:
        return None
    from scipy.stats import rankdata

    ra, rb = rankdata(a), rankdata(b)
    if np.ptp(ra) == 0 or np.ptp(rb) == 0:
        return None
    return float(np.corrcoef(ra, rb)[0, 1])


def _map_source_images(map_dirs: Sequence[Path]) -> dict[str, int | None]:
    """cam0 images of each map's source recording (None when its bag is not there any more)."""
    from cyberloc_ros.bagio import BagError, bag_summary
    from cyberloc_ros.mapstore import MapError, MapStore

    out: dict[str, int | None] = {}
    for m in map_dirs:
        n = None
        try:
            src = MapStore.open(m, verify_checksums=False).manifest.get("meta", {}).get("source_bag")
            if src and Path(src).is_dir():
                n = next((t.count for t in bag_summary(Path(src)).topics if t.name == IMAGE0), None)
        except (MapError, BagError, OSError):
            n = None
        out[str(m)] = n
    return out


def _check_targets(r: dict[str, Any]) -> dict[str, Any]:
    """Each target with its measured value and whether it is met (None: not measured)."""
    rss = (r.get("peak_rss_mb") or {}).get("total")
    p95 = (r.get("latency_s") or {}).get("p95")
    rec = r["streamed"]["recall"]
    out: dict[str, Any] = {
        "sustained_fps >= 5": {"value": r.get("sustained_fps"),
                               "met": None if r.get("sustained_fps") is None
                               else r["sustained_fps"] >= TARGETS["fps_min"]},
        "latency p95 <= 0.5 s": {"value": p95, "met": None if p95 is None else p95 <= TARGETS["latency_p95_s_max"]},
        "total RSS <= 3 GB (these maps)": {"value": rss, "met": None if rss is None
                                           else rss <= TARGETS["rss_total_mb_max"]},
        "total RSS <= 3 GB (three 1,000-frame maps)": {
            "value": r.get("rss_with_three_1000_frame_maps_mb"),
            "met": None if r.get("rss_with_three_1000_frame_maps_mb") is None
            else r["rss_with_three_1000_frame_maps_mb"] <= TARGETS["rss_total_mb_max"]},
    }
    for th, want in TARGETS["recall_min"].items():
        v = rec.get(f"{th}m")
        out[f"streamed recall @ {th} m >= {100 * want:.0f}%"] = {"value": v, "met": None if v is None else v >= want}
    gap = r.get("streamed_minus_batch_points")
    if gap is not None:
        worst = min(gap.values())
        out["streamed no worse than batch by > 2 points"] = {"value": worst,
                                                            "met": worst >= -TARGETS["batch_gap_points_max"]}
    return out


def format_markdown(r: dict[str, Any]) -> str:
    """The run's figures, the recall comparison and the target check as markdown tables."""
    fmt = lambda v, spec=".2f": "-" if v is None else format(v, spec)  # noqa: E731
    lat = r.get("latency_s") or {}
    rss = r.get("peak_rss_mb") or {}
    kf = r.get("tracking") or {}
    mode = (f"tracking, a keyframe per {kf.get('keyframe_distance_m', '-')} m / {kf.get('keyframe_rotation_deg', '-')} "
            f"deg, at most {kf.get('keyframe_interval_s')} s apart" if r.get("tracking")
            else "full localization of every frame")
    lines = [f"### Node graph at rate {r['rate']:g}, {mode} ({r['query_bag']})", "",
             "| figure | value |", "|---|---|",
             f"| images in the bag (recorded {fmt(r.get('bag_duration_s'), '.1f')} s) | {r['images_in_bag']} |",
             f"| frames published / dropped at the replay | {r.get('frames_published')} / {r.get('frames_dropped')} |",
             f"| frames localized / failed / lost in the graph | {r.get('frames_localized')} / "
             f"{r.get('frames_failed')} / {r.get('frames_lost')} |",
             f"| sustained fps (frames finished / time) | {fmt(r.get('sustained_fps'))} |",
             f"| latency image-to-pose p50 / p95 / max (s) | {fmt(lat.get('p50'))} / {fmt(lat.get('p95'))} / "
             f"{fmt(lat.get('max'))} |",
             f"| latency p50 / p95 (s) of the poses published with their frame; frames backfilled later | "
             f"{fmt((r.get('latency_live_s') or {}).get('p50'))} / {fmt((r.get('latency_live_s') or {}).get('p95'))}"
             f"; {r.get('frames_backfilled')} |",
             f"| peak RSS total (MB) | {fmt(rss.get('total'), '.0f')} |",
             "| peak RSS per process (MB) | " + ", ".join(f"{k} {v:.0f}" for k, v in sorted(rss.items())
                                                       if k != "total") + " |",
             f"| load average before / after (1 min) | {r['load_average_1_5_15']['before'][0]:.1f} / "
             f"{r['load_average_1_5_15']['after'][0]:.1f} |", ""]
    stages = r.get("stage_time_s") or {}
    if stages:
        lines += ["| node stage | p50 (s) | p95 (s) |", "|---|---|---|"]
        lines += [f"| {k} | {fmt(v.get('p50'), '.3f')} | {fmt(v.get('p95'), '.3f')} |" for k, v in sorted(stages.items())]
        lines.append("")
    cols = [("streamed /cyberloc/pose", r["streamed"])]
    if r.get("streamed_all_frames") is not None:
        cols.append((f"streamed, of all {r.get('ground_truth_frames')} ground-truth frames (dropped = miss)",
                     r["streamed_all_frames"]))
    if "batch" in r:
        cols += [(f"batch PGBA ({r.get('batch_mode', 'full')}, same frames)", r["batch"]),
                 ("batch consensus", r["batch_consensus"])]
    if "batch_full" in r:
        cols.append(("batch PGBA (full per frame)", r["batch_full"]))
    ths = list(r["streamed"]["recall"])
    lines += [f"Recall over the {r['evaluated_frames']} frames the graph was given (a frame without a pose is a miss)",
              "", "| threshold | " + " | ".join(c for c, _ in cols) + (" | streamed - batch (points, worst) |"
                                                                       if "batch" in r else " |"),
              "|---|" + "---|" * (len(cols) + ("batch" in r))]
    for th in ths:
        row = f"| {th} | " + " | ".join(f"{100 * c['recall'][th]:.1f}%" for _, c in cols)
        if "batch" in r:
            row += f" | {r['streamed_minus_batch_points'][th.rstrip('m')]:+.1f}"
        lines.append(row + " |")
    cov = r.get("streamed_1sigma_coverage")
    if cov:
        lines += ["", f"Published covariance: the 1-sigma bound holds the true translation error on "
                      f"{100 * cov['all_axes']:.1f}% of (frame, axis) pairs over {cov['frames']} frames (Gaussian: "
                      f"68.3%); x / y / z {' / '.join(f'{100 * v:.0f}%' for v in cov['per_axis_xyz'])}, median sigma "
                      f"{' / '.join(f'{100 * v:.1f}' for v in cov['median_sigma_xyz_m'])} cm, median |error| "
                      f"{' / '.join(f'{100 * v:.1f}' for v in cov['median_abs_error_xyz_m'])} cm; rank correlation "
                      f"of sigma and error {fmt(cov.get('rank_correlation'), '.2f')}"]
    lines += ["", "| target | measured | met |", "|---|---|---|"]
    for name, t in r["targets"].items():
        v = t["value"]
        lines.append(f"| {name} | {'not measured' if v is None else fmt(v, '.3f')} | "
                     f"{'-' if t['met'] is None else ('yes' if t['met'] else 'no')} |")
    return "\n".join(lines)
