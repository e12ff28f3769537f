"""``cyberloc bench tracking``: keyframe localization + map tracking against full per-frame localization.

The offline pipeline (:func:`cyberloc_ros.pipeline.run_batch`) runs once with every frame
localized fully (the paper's setting), once with the default keyframe policy
(:class:`~cyberloc_ros.keyframes.KeyframePolicy`: a keyframe per metres driven or degrees turned,
keyframe results applied at once as ``cyberloc localize --rate 0`` does) and once with a keyframe
per second of stamps only (the policy's distance and rotation off), for comparison. The real-time
modes emulate the graph at the recorded rate: each keyframe's result is applied a fixed number of
frames after its own (``BatchConfig.keyframe_delay_frames``: 0.9 and 1.2 s in frames of the query's
rate, about how late the graph's keyframe results come on two cores), with the real-time checks of tracked poses,
so a change of the real-time logic can be measured deterministically, without the graph's timing
noise. ``streamed`` is what the graph publishes at once (online consensus window and
fixed-lag refiner, :func:`cyberloc_ros.pipeline.stream_poses`).

Reported per mode: recall of consensus, PGBA and streamed at every threshold, the gap to full
localization in points, keyframes and their spacing in metres (odometry path), and CPU time per
frame (process time of the localization stage, split into tracking per frame and full
localization per keyframe). ``cpu_bound_fps_2_cores`` is 2 / (CPU s per frame): an upper bound
for a pipelined graph on two cores, not a measured rate (``cyberloc bench graph`` measures that).
With the full mode, each tracked mode also gets the error of its tracked poses against full
localization on the same ground-truth frames, binned by the distance driven since the keyframe
(each frame's best-supported candidate: the one with most inliers).

The query can be the synthetic benchmark's own (10 Hz, about 7.5 m/s), or the same drive at other
frame rates and speeds (``rates``, ``speeds``: :func:`prepare_query_variant` renders the query
session alone at that rate and speed through the same street, for the benchmark's maps), or any
maps and query bag. Timings depend on the machine's load: the JSON records the load average.
"""
from __future__ import annotations

import os
import time
from collections import Counter
from dataclasses import replace
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

__all__ = ["DISTANCE_BINS_M", "format_markdown", "prepare_query_variant", "run_tracking_benchmark",
           "tracked_error_by_distance"]

DISTANCE_BINS_M = (0.0, 2.0, 4.0, 6.0, 8.0, 10.0, 15.0, float("inf"))


def prepare_query_variant(data_dir: Path, preset: str, rate_hz: float, speed_mps: float,
                          echo: Callable[[str], None] | None = print) -> Path:
    """The bag of the synthetic benchmark's query drive at another frame rate and mean speed (idempotent).

    The query session alone is rendered (``sessions=1``): the street, its buildings and objects and the
    query's own cars depend on the seed and the route length only, so the benchmark's maps of the other
    sessions fit it; ``frames`` is scaled so the route keeps its length.
    """
    from cyberloc_ros.datasets.convert import ConvertConfig, convert_recording
    from cyberloc_ros.datasets.synth import PRESETS as SYNTH_PRESETS
    from cyberloc_ros.datasets.synth import SynthError, generate, load_scene

    base = SYNTH_PRESETS[preset]
    frames = int(round(base.frames / base.frame_rate_hz * base.mean_speed_mps * rate_hz / speed_mps))
    cfg = replace(base, sessions=1, query=0, frames=frames, frame_rate_hz=float(rate_hz),
                  mean_speed_mps=float(speed_mps), progress=False)
    name = f"{preset}_query_{rate_hz:g}hz_{speed_mps:g}mps"
    scene_dir = data_dir / "variants" / name
    scene = None
    if (scene_dir / "scene.json").is_file():
        try:
            scene = load_scene(scene_dir)
        except SynthError:
            scene = None
    fresh = scene is None or scene.config != cfg
    if fresh:
        scene = generate(cfg, scene_dir, overwrite=True)
    bag = data_dir / "variants" / "bags" / name
    if fresh or not (bag / "metadata.yaml").is_file():
        convert_recording(scene_dir / scene.sessions[0].name, scene_dir / "calibration", bag,
                          ConvertConfig(progress=False, overwrite=True))
    if echo:
        echo(f"query variant {name}: {len(scene.sessions[0].frame_ns)} frames, {bag}")
    return bag


def _path_m(stamps: Sequence[int], odom: dict[int, np.ndarray]) -> dict[int, float]:
    """Odometry path length from the first frame, per stamp (frames without odometry keep the last value)."""
    out, acc, prev = {}, 0.0, None
    for s in stamps:
        if s in odom:
            if prev is not None:
                acc += float(np.linalg.norm(odom[s][:3, 3] - odom[prev][:3, 3]))
            prev = s
        out[s] = acc
    return out


def _best_error_m(candidates: Sequence[Any], truth: np.ndarray) -> float:
    ok = [c for c in candidates if c.world_from_cam0 is not None]
    if not ok:
        return float("inf")
    best = max(ok, key=lambda c: c.num_inliers)
    return float(np.linalg.norm(best.world_from_cam0[:3, 3] - truth[:3, 3]))


def tracked_error_by_distance(tracked: Any, full: Any | None, gt: dict[int, np.ndarray],
                              bins: Sequence[float] = DISTANCE_BINS_M) -> list[dict[str, Any]]:
    """Per bin of the distance driven since the last keyframe: frames, median error and recall at 5 cm of the
    tracked run's best-supported candidate, and (with `full`, a run localizing the same frames fully) the same
    of full localization's. Both are BatchResults; ground-truth frames only."""
    keyframes = sorted(k for k, _ in tracked.keyframes)
    path = _path_m(tracked.stamps, tracked.odom_from_cam0)
    full_frames = {f.stamp_ns: f for f in full.frames} if full is not None else {}
    rows: list[tuple[float, float, float | None]] = []
    for f in tracked.frames:
        k = int(np.searchsorted(keyframes, f.stamp_ns, side="right")) - 1
        if f.stamp_ns not in gt or k < 0:
            continue
        ff = full_frames.get(f.stamp_ns)
        rows.append((path[f.stamp_ns] - path[keyframes[k]], _best_error_m(f.candidates, gt[f.stamp_ns]),
                     _best_error_m(ff.candidates, gt[f.stamp_ns]) if ff is not None else None))
    out = []
    for lo, hi in zip(bins, bins[1:]):
        sel = [r for r in rows if lo <= r[0] < hi]
        if not sel:
            continue
        et = np.array([r[1] for r in sel])
        row: dict[str, Any] = {"from_m": lo, "to_m": None if not np.isfinite(hi) else hi, "frames": len(sel),
                               "tracked_median_m": float(np.median(et)),
                               "tracked_recall_0.05": float(np.mean(et < 0.05))}
        ef = np.array([r[2] for r in sel if r[2] is not None])
        if len(ef):
            row.update({"full_median_m": float(np.median(ef)), "full_recall_0.05": float(np.mean(ef < 0.05))})
        out.append(row)
    return out


def _run(map_dirs: Sequence[Path], bag: Path, tracking: Any, delay: int = 0, localization: Any = None) -> tuple[
        Any, Any, float, float]:
    from cyberloc_ros.pipeline import BatchConfig, localize_sequence, refine_sequence

    cfg = BatchConfig(tracking=tracking, merged_baseline=False, variants=("PGBA",), progress=False,
                      keyframe_delay_frames=delay)
    if localization is not None:
        cfg = replace(cfg, localization=localization)
    c0, w0 = time.process_time(), time.perf_counter()
    res = localize_sequence(map_dirs, bag, cfg)
    cpu_loc, wall_loc = time.process_time() - c0, time.perf_counter() - w0
    refine_sequence(res, cfg)
    return res, cfg, cpu_loc, wall_loc


def _summary(name: str, res: Any, cfg: Any, cpu_loc: float, wall_loc: float, gt_all: dict[int, Any], delay: int,
             full: Any | None) -> dict[str, Any]:
    from cyberloc_ros.evaluation import evaluate_poses
    from cyberloc_ros.pipeline import stream_poses

    gt = {k: gt_all[k] for k in res.stamps if k in gt_all}
    n = max(len(res.stamps), 1)
    tracking = cfg.tracking
    out: dict[str, Any] = {
        "mode": name, "keyframe_delay_frames": delay,
        "policy": None if tracking is None else {
            "keyframe_interval_s": tracking.keyframe_interval_s, "keyframe_distance_m": tracking.keyframe_distance_m,
            "keyframe_rotation_deg": tracking.keyframe_rotation_deg,
            "keyframe_min_track_fraction": tracking.keyframe_min_track_fraction,
            "align_to_keyframe": tracking.align_to_keyframe},
        "frames": len(res.stamps), "evaluated_frames": len(gt),
        "keyframes": int(res.timings_s.get("keyframes", len(res.stamps))),
        "keyframe_reasons": (dict(sorted(Counter(r for _, r in res.keyframes).items()))
                             if tracking is not None else None),
        "localization_cpu_s_per_frame": cpu_loc / n, "localization_wall_s_per_frame": wall_loc / n,
        "tracking_s_per_frame": res.timings_s.get("tracking_per_frame"),
        "keyframe_localization_s": res.timings_s.get("keyframe_localization"),
        "cpu_bound_fps_2_cores": 2.0 / (cpu_loc / n) if cpu_loc > 0 else None,
        "recall": {}, "median_rotation_error_deg": {},
    }
    if tracking is not None and len(res.keyframes) > 1:
        path = _path_m(res.stamps, res.odom_from_cam0)
        ks = [k for k, _ in res.keyframes]
        out["keyframe_spacing_m_median"] = float(np.median([path[b] - path[a] for a, b in zip(ks, ks[1:])]))
    streamed = stream_poses(res, cfg)
    for method, poses in (("consensus", res.poses_of("consensus")), ("PGBA", res.poses_of("PGBA")),
                          ("streamed", streamed)):
        if delay and method != "streamed":
            # Real time: the frames' candidates are what the graph publishes (tracked poses withheld, keyframe
            # results reach the refiner on their own), so a batch over them alone measures nothing the graph does.
            out["recall"][method] = None
            out["median_rotation_error_deg"][method] = None
            continue
        r = evaluate_poses(method, poses, gt)
        out["recall"][method] = {f"{t:g}": v for t, v in r.recall.items()}
        out["median_rotation_error_deg"][method] = r.to_dict().get("rotation_error_deg", {}).get("median")
    if tracking is not None and not delay:
        out["tracked_error_by_distance"] = tracked_error_by_distance(res, full, gt)
    return out


def format_markdown(result: dict[str, Any]) -> str:
    """Per query: the modes side by side (cost, keyframes, recall and the gap to full localization), then the
    tracked poses' error by distance since the keyframe."""
    lines: list[str] = []
    for q in result["queries"]:
        modes = q["modes"]
        full = next((m for m in modes if m["policy"] is None), None)
        lines += [f"### Keyframes + map tracking vs full localization ({q['query_bag']})", "",
                  "| mode | keyframes (spacing) | CPU s/frame | tracking s/frame | s per keyframe | "
                  "CPU-bound fps (2 cores) |", "|---|---|---|---|---|---|"]

        def f(v: Any, nd: int = 3) -> str:
            return "-" if v is None else f"{v:.{nd}f}"

        for m in modes:
            spacing = f" ({m['keyframe_spacing_m_median']:.1f} m)" if m.get("keyframe_spacing_m_median") else ""
            lines.append(f"| {m['mode']} | {m['keyframes']}/{m['frames']}{spacing} | "
                         f"{f(m['localization_cpu_s_per_frame'])} | {f(m['tracking_s_per_frame'])} | "
                         f"{f(m['keyframe_localization_s'], 2)} | {f(m['cpu_bound_fps_2_cores'], 1)} |")
        thresholds = list(next(m for m in modes if m["recall"]["streamed"] is not None)["recall"]["streamed"])
        for method in ("consensus", "PGBA", "streamed"):
            lines += ["", f"{method} recall over {modes[0]['evaluated_frames']} ground-truth frames "
                      "(gap to full localization in points; '-': not measured in the real-time modes, whose "
                      "candidates alone are not what the graph refines)", "",
                      "| threshold | " + " | ".join(m["mode"] for m in modes) + " |", "|---|" + "---|" * len(modes)]
            for t in thresholds:
                cells = []
                for m in modes:
                    if m["recall"][method] is None:
                        cells.append("-")
                        continue
                    v = m["recall"][method][t]
                    gap = ("" if full is None or m is full or full["recall"][method] is None
                           else f" ({100 * (v - full['recall'][method][t]):+.1f})")
                    cells.append(f"{100 * v:.1f}%{gap}")
                lines.append(f"| {t} m | " + " | ".join(cells) + " |")
        for m in modes:
            rows = m.get("tracked_error_by_distance")
            if not rows:
                continue
            lines += ["", f"tracked poses against full localization of the same frames, by distance since the "
                      f"keyframe ({m['mode']}; best-supported candidate per frame)", "",
                      "| since keyframe | frames | tracked median | tracked @0.05 m | full median | full @0.05 m |",
                      "|---|---|---|---|---|---|"]
            for r in rows:
                hi = "" if r["to_m"] is None else f"{r['to_m']:g}"
                lines.append(f"| {r['from_m']:g}-{hi} m | {r['frames']} | {100 * r['tracked_median_m']:.1f} cm | "
                             f"{100 * r['tracked_recall_0.05']:.0f}% | "
                             + (f"{100 * r['full_median_m']:.1f} cm | {100 * r['full_recall_0.05']:.0f}% |"
                                if "full_median_m" in r else "- | - |"))
        lines.append("")
    return "\n".join(lines)


def run_tracking_benchmark(out_json: Path, *, data_dir: Path, preset: str = "demo", full: bool = True,
                           delays_s: Sequence[float] = (0.9, 1.2), rates: Sequence[float] = (),
                           speeds: Sequence[float] = (),
                           maps: Sequence[Path] | None = None, bag: Path | None = None,
                           echo: Callable[[str], None] | None = print) -> dict[str, Any]:
    """Full localization, the default keyframe policy and a keyframe per second on each query (the benchmark's,
    its variants at `rates` x `speeds`, or `bag` against `maps`), then the real-time graph's stages emulated
    offline with keyframe results `delays_s` late (as frames of the query's rate; cam0 keyframes as at a real
    rate); JSON + markdown."""
    from cyberloc_ros.bench.data import prepare_synthetic
    from cyberloc_ros.localization import PRESETS as LOCALIZATION_PRESETS
    from cyberloc_ros.localization import load_maps
    from cyberloc_ros.session import load_session
    from cyberloc_ros.tracking import TrackingConfig

    if maps is not None and bag is not None:
        map_dirs, bags = list(maps), [Path(bag)]
    else:
        data = prepare_synthetic(data_dir, preset, progress=False)
        map_dirs = list(data.maps)
        bags = ([prepare_query_variant(data_dir, preset, r, v, echo) for r in rates for v in speeds]
                if rates and speeds else [data.bags[data.query]])
    anchor = load_maps(map_dirs, verify_checksums=False)[0].store.anchor
    load_before = os.getloadavg()
    policy = TrackingConfig()
    per_second = replace(policy, keyframe_interval_s=1.0, keyframe_distance_m=None, keyframe_rotation_deg=None)
    cam0 = replace(LOCALIZATION_PRESETS["default"], keyframe_stereo=False)
    queries = []
    for query in bags:
        session = load_session(query, images=False, anchor=anchor)
        gt_all = session.map_from_cam0_gt
        period_s = float(np.median(np.diff(np.asarray(session.frame_ns, np.int64)))) / 1e9
        delays = [max(1, int(round(d / period_s))) for d in delays_s]
        runs: list[tuple[str, Any, int, Any]] = [("full, every frame", None, 0, None)] if full else []
        runs += [(f"policy ({policy.keyframe_distance_m:g} m / {policy.keyframe_rotation_deg:g} deg / "
                  f"{policy.keyframe_interval_s:g} s)", policy, 0, None),
                 ("a keyframe per second", per_second, 0, None)]
        runs += [(f"policy, results {d} frames late", policy, int(d), cam0) for d in delays]
        modes, full_res = [], None
        for name, tracking, delay, localization in runs:
            res, cfg, cpu_loc, wall_loc = _run(map_dirs, query, tracking, delay, localization)
            if tracking is None:
                full_res = res
            modes.append(_summary(name, res, cfg, cpu_loc, wall_loc, gt_all, delay, full_res))
            if echo:
                m = modes[-1]
                what = "PGBA" if m["recall"]["PGBA"] is not None else "streamed"
                echo(f"{query.name}: {name}: CPU {m['localization_cpu_s_per_frame']:.3f} s/frame, {m['keyframes']} "
                     f"keyframes, {what} @0.05/0.1 m {m['recall'][what]['0.05']:.3f}/{m['recall'][what]['0.1']:.3f}")
        queries.append({"query_bag": str(query), "frame_rate_hz": 1.0 / period_s, "modes": modes})
    result = {"maps": [str(m) for m in map_dirs], "preset": preset, "queries": queries,
              "load_average_1_5_15": {"before": list(load_before), "after": list(os.getloadavg())}}
    from cyberloc_ros.bench.provenance import write_result

    md = format_markdown(result)
    write_result(out_json, result, title=f"Tracking against full localization: {preset} scene"
                 + (f", {len(queries)} queries" if len(queries) > 1 else ""), markdown=md)
    out_json.with_suffix(".md").write_text(md + "\n")
    if echo:
        echo(md)
        echo(f"\nwrote {out_json} and {out_json.with_suffix('.md')}")
    return result
