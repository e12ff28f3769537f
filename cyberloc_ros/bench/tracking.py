"""``cyberloc bench tracking``: keyframe localization + map tracking against full per-frame localization.

The offline pipeline (:func:`cyberloc_ros.pipeline.run_batch`) runs once with every frame
localized fully (the paper's setting) and once per keyframe interval with
:class:`~cyberloc_ros.tracking.TrackingConfig` (keyframes localized fully, gated and guided by
the tracked prior; every other frame's candidates from optical-flow tracks of the maps' inliers).
The real-time modes emulate the graph at the recorded rate: each keyframe's result is applied a
fixed number of frames after its own (``BatchConfig.keyframe_delay_frames``; the graph measures
about 0.8-1.1 s, 8-11 frames at 10 Hz, on this machine), with the real-time checks of tracked
poses, so a change of the real-time logic can be measured deterministically, without the graph's
timing noise. ``streamed`` is what the graph publishes at once (online consensus window and
fixed-lag refiner, :func:`cyberloc_ros.pipeline.stream_poses`).
Reported per mode: recall of consensus, PGBA and streamed at every threshold, the gap to full
localization in points, and CPU time per frame (process time of the localization stage, split
into tracking per frame and full localization per keyframe). ``cpu_bound_fps_2_cores`` is
2 / (CPU s per frame): an upper bound for a pipelined graph on two cores, not a measured rate
(``cyberloc bench graph`` measures that). Timings depend on the machine's load: the JSON
records the load average.
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path
from dataclasses import replace
from typing import Any, Callable, Sequence

__all__ = ["format_markdown", "run_tracking_benchmark"]


def _one(map_dirs: Sequence[Path], bag: Path, tracking: Any, gt_all: dict[int, Any], delay: int = 0,
         localization: Any = None) -> dict[str, Any]:
    from cyberloc_ros.evaluation import evaluate_poses
    from cyberloc_ros.pipeline import BatchConfig, localize_sequence, refine_sequence, stream_poses

    cfg = BatchConfig(tracking=tracking, merged_baseline=False, variants=("PGBA",), progress=False,
                      keyframe_delay_frames=delay)
    if localization is not None:
        cfg = replace(cfg, localization=localization)
    c0, w0 = time.process_time(), time.perf_counter()
    res = localize_sequence(map_dirs, bag, cfg)
    cpu_loc, wall_loc = time.process_time() - c0, time.perf_counter() - w0
    refine_sequence(res, cfg)
    gt = {k: gt_all[k] for k in res.stamps if k in gt_all}
    n = max(len(res.stamps), 1)
    out: dict[str, Any] = {
        "keyframe_interval_s": None if tracking is None else tracking.keyframe_interval_s,
        "keyframe_delay_frames": delay,
        "frames": len(res.stamps), "evaluated_frames": len(gt),
        "keyframes": int(res.timings_s.get("keyframes", len(res.stamps))),
        "localization_cpu_s_per_frame": cpu_loc / n, "localization_wall_s_per_frame": wall_loc / n,
        "tracking_s_per_frame": res.timings_s.get("tracking_per_frame"),
        "keyframe_localization_s": res.timings_s.get("keyframe_localization"),
        "cpu_bound_fps_2_cores": 2.0 / (cpu_loc / n) if cpu_loc > 0 else None,
        "recall": {}, "median_rotation_error_deg": {},
    }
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
    return out


def format_markdown(result: dict[str, Any]) -> str:
    """The modes side by side: cost per frame, recall, and the gap to full localization."""
    modes = result["modes"]
    full = next((m for m in modes if m["keyframe_interval_s"] is None), None)
    lines = [f"### Keyframes + map tracking vs full localization ({result['query_bag']})", "",
             "| mode | keyframes | CPU s/frame | tracking s/frame | s per keyframe | CPU-bound fps (2 cores) |",
             "|---|---|---|---|---|---|"]

    def name(m: dict[str, Any]) -> str:
        if m["keyframe_interval_s"] is None:
            return "full, every frame"
        late = m.get("keyframe_delay_frames", 0)
        return f"keyframe every {m['keyframe_interval_s']:g} s" + (f", results {late} frames late" if late else "")

    def f(v: Any, nd: int = 3) -> str:
        return "-" if v is None else f"{v:.{nd}f}"

    for m in modes:
        lines.append(f"| {name(m)} | {m['keyframes']}/{m['frames']} | {f(m['localization_cpu_s_per_frame'])} | "
                     f"{f(m['tracking_s_per_frame'])} | {f(m['keyframe_localization_s'], 2)} | "
                     f"{f(m['cpu_bound_fps_2_cores'], 1)} |")
    thresholds = list(modes[0]["recall"]["PGBA"])
    for method in ("consensus", "PGBA", "streamed"):
        lines += ["", f"{method} recall over {modes[0]['evaluated_frames']} ground-truth frames "
                  "(gap to full localization in points; '-': not measured in the real-time modes, whose "
                  "candidates alone are not what the graph refines)", "",
                  "| threshold | " + " | ".join(name(m) for m in modes) + " |", "|---|" + "---|" * len(modes)]
        for t in thresholds:
            cells = []
            for m in modes:
                if m["recall"][method] is None:
                    cells.append("-")
                    continue
                v = m["recall"][method][t]
                gap = "" if full is None or m is full else f" ({100 * (v - full['recall'][method][t]):+.1f})"
                cells.append(f"{100 * v:.1f}%{gap}")
            lines.append(f"| {t} m | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def run_tracking_benchmark(out_json: Path, *, data_dir: Path, preset: str = "demo",
                           intervals: Sequence[float] = (0.5, 1.0), full: bool = True,
                           delays: Sequence[int] = (9, 12), echo: Callable[[str], None] | None = print
                           ) -> dict[str, Any]:
    """Full localization and keyframe tracking at each interval on the synthetic benchmark, then the real-time
    graph's stages emulated offline with keyframe results `delays` frames late (1 s interval, cam0
    keyframes as at a real rate); JSON + markdown."""
    from cyberloc_ros.bench.data import prepare_synthetic
    from cyberloc_ros.localization import PRESETS as LOCALIZATION_PRESETS
    from cyberloc_ros.localization import load_maps
    from cyberloc_ros.session import load_session
    from cyberloc_ros.tracking import TrackingConfig

    data = prepare_synthetic(data_dir, preset, progress=False)
    maps, bag = list(data.maps), data.bags[data.query]
    anchor = load_maps(maps, verify_checksums=False)[0].store.anchor
    gt_all = load_session(bag, images=False, anchor=anchor).map_from_cam0_gt
    load_before = os.getloadavg()
    modes = []
    runs = [(None, 0)] if full else []
    runs += [(float(i), 0) for i in intervals] + [(1.0, int(d)) for d in delays]
    for interval, delay in runs:
        tracking = None if interval is None else TrackingConfig(keyframe_interval_s=interval)
        cam0 = replace(LOCALIZATION_PRESETS["default"], keyframe_stereo=False) if delay else None
        modes.append(_one(maps, bag, tracking, gt_all, delay, cam0))
        if echo:
            m = modes[-1]
            what = "PGBA" if m["recall"]["PGBA"] is not None else "streamed"
            echo(f"{'full' if interval is None else f'keyframe {interval:g} s, delay {delay}'}: "
                 f"CPU {m['localization_cpu_s_per_frame']:.3f} s/frame, {what} @0.05/0.1 m "
                 f"{m['recall'][what]['0.05']:.3f}/{m['recall'][what]['0.1']:.3f}")
    result = {"query_bag": str(bag), "maps": [str(m) for m in maps], "preset": preset, "modes": modes,
              "load_average_1_5_15": {"before": list(load_before), "after": list(os.getloadavg())}}
    out_json.parent.mkdir(parents=True, exist_ok=True)
    out_json.write_text(json.dumps(result, indent=1))
    md = format_markdown(result)
    out_json.with_suffix(".md").write_text(md + "\n")
    if echo:
        echo(md)
        echo(f"\nwrote {out_json} and {out_json.with_suffix('.md')}")
    return result
