"""Single-image localization benchmark: per-map candidate recall, the 2D-3D merge baseline, stage times.

The localizer only ever sees the query's images (a :class:`~cyberloc_ros.localization.QueryFrame`);
the ground truth of the query bag, re-expressed in the common frame, is used for scoring only.
Recall at a threshold is the fraction of evaluated frames whose candidate lies within that
distance of the ground truth (failures count as misses), as in the report's Ref_i rows.
"""
from __future__ import annotations

import json
import re
import statistics
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from cyberloc_ros.geometry import GeodeticAnchor, invert_transform
from cyberloc_ros.localization import (
    LocalizationConfig,
    QueryFrame,
    extract_query_features,
    load_maps,
    match_to_maps,
    retrieve,
    solve_candidates,
    solve_merged,
)
from cyberloc_ros.records import Candidate

__all__ = ["THRESHOLDS_M", "format_markdown", "pose_errors", "run_localization_benchmark"]

THRESHOLDS_M = (0.05, 0.1, 0.2, 0.5, 1.0, 3.0)
STAGES = ("features", "retrieval", "matching", "pnp")


def pose_errors(world_from_cam: np.ndarray, world_from_cam_true: np.ndarray) -> tuple[float, float]:
    """(position error m, rotation error deg) of a camera pose against the truth."""
    d = invert_transform(world_from_cam_true) @ world_from_cam
    angle = float(np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1.0) / 2.0, -1.0, 1.0))))
    return float(np.linalg.norm(world_from_cam[:3, 3] - world_from_cam_true[:3, 3])), angle


def _summary(errors: list[tuple[float, float] | None], failures: list[str]) -> dict[str, Any]:
    n = len(errors)
    ok = [e for e in errors if e is not None]
    t = [e[0] for e in ok]
    reasons: dict[str, int] = {}
    for f in failures:
        key = re.sub(r"\d+(\.\d+)?", "n", f)[:120]
        reasons[key] = reasons.get(key, 0) + 1
    return {
        "frames": n,
        "candidates": len(ok),
        "recall": {f"{th:g}": (sum(1 for x in t if x <= th) / n if n else 0.0) for th in THRESHOLDS_M},
        "median_position_error_m": statistics.median(t) if t else None,
        "median_rotation_error_deg": statistics.median(e[1] for e in ok) if ok else None,
        "failures": dict(sorted(reasons.items(), key=lambda kv: -kv[1])),
    }


def format_markdown(result: dict[str, Any]) -> str:
    """The recall and timing tables of a benchmark result as markdown."""
    head = "| candidates of | frames | poses | " + " | ".join(f"{th:g} m" for th in THRESHOLDS_M) + \
           " | median err (m / deg) |"
    lines = [head, "|" + "---|" * (len(THRESHOLDS_M) + 4)]
    for name, s in result["recall"].items():
        med = ("-" if s["median_position_error_m"] is None
               else f"{s['median_position_error_m']:.3f} / {s['median_rotation_error_deg']:.2f}")
        lines.append(f"| {name} | {s['frames']} | {s['candidates']} | "
                     + " | ".join(f"{100 * s['recall'][f'{th:g}']:.1f}" for th in THRESHOLDS_M) + f" | {med} |")
    lines += ["", "| stage (ms per frame, all maps; merge baseline reuses the matches) | mean | median |",
              "|---|---|---|"]
    for stage, s in result["timing_ms"].items():
        lines.append(f"| {stage} | {s['mean']:.1f} | {s['median']:.1f} |")
    return "\n".join(lines)


def run_localization_benchmark(map_dirs: Sequence[Path | str], query_bag: Path | str, *,
                               config: LocalizationConfig | None = None, max_frames: int | None = None,
                               stride: int = 1, common_anchor: GeodeticAnchor | None = None,
                               merged: bool = True, out_json: Path | str | None = None,
                               echo: Callable[[str], None] | None = print) -> dict[str, Any]:
    """Localize the query bag's ground-truth frames against every map; recall, merge baseline, stage times."""
    # The stages of localize_frame are called one by one (the same calls) to time each and to give
    # the merge baseline the very same correspondences.
    from cyberloc_ros.features import make_extractor
    from cyberloc_ros.session import load_session

    cfg = config or LocalizationConfig()
    maps = load_maps(map_dirs, common_anchor)
    anchor = common_anchor or maps[0].store.anchor
    session = load_session(query_bag, anchor=anchor)  # ground truth in the common frame, scoring only
    truth = session.map_from_cam0_gt
    stamps = [int(ns) for ns in session.keyframes][:: max(1, stride)]
    if max_frames is not None:
        stamps = stamps[:max_frames]
    rig = session.rig
    extractor = make_extractor(cfg.features)
    names = [m.map_id for m in maps] + (["merged (2D-3D merge)"] if merged else [])
    errors: dict[str, list[tuple[float, float] | None]] = {n: [] for n in names + ["any map"]}
    failures: dict[str, list[str]] = {n: [] for n in names + ["any map"]}
    times: dict[str, list[float]] = {s: [] for s in (*STAGES, "total", "merged pnp")}
    t_start = time.perf_counter()
    for k, ns in enumerate(stamps):
        # The localizer gets the images and nothing else; truth[ns] is only read below, for scoring.
        query = QueryFrame(stamp_ns=ns, image0=session.images0.pop(ns), image1=session.images1.pop(ns, None))
        t0 = time.perf_counter()
        qf = extract_query_features(query, maps, cfg, extractor=extractor)
        t1 = time.perf_counter()
        ret = retrieve(qf, maps, cfg)
        t2 = time.perf_counter()
        corr = match_to_maps(qf, ret, maps, cfg)
        t3 = time.perf_counter()
        cands: list[Candidate] = solve_candidates(corr, rig, maps, cfg, retrieval=ret)
        t4 = time.perf_counter()
        # VLAD encoding (inside feature extraction) belongs to retrieval.
        vlad_s = float(qf.timings_s.get("vlad", 0.0))
        for stage, dt in (("features", t1 - t0 - vlad_s), ("retrieval", t2 - t1 + vlad_s), ("matching", t3 - t2),
                          ("pnp", t4 - t3), ("total", t4 - t0)):
            times[stage].append(dt)
        if merged:
            cands = [*cands, solve_merged(corr, rig, cfg, retrieval=ret, map_id=names[-1])]
            times["merged pnp"].append(time.perf_counter() - t4)
        for name, c in zip(names, cands):
            errors[name].append(pose_errors(c.world_from_cam0, truth[ns]) if c.ok else None)
            if not c.ok:
                failures[name].append(c.failure or "")
        # The oracle: the best single-map candidate (an upper bound for the consensus stage).
        per_map = [errors[n][-1] for n in names[: len(maps)] if errors[n][-1] is not None]
        best = min(per_map, key=lambda e: e[0]) if per_map else None
        errors["any map"].append(best)
        if best is None:
            failures["any map"].append("no map gave a pose")
        if echo is not None and (k + 1) % 10 == 0:
            echo(f"  {k + 1}/{len(stamps)} frames, {time.perf_counter() - t_start:.0f} s")
    result = {
        "query_bag": str(query_bag),
        "maps": [str(d) for d in map_dirs],
        "map_ids": [m.map_id for m in maps],
        "frames": len(stamps),
        "thresholds_m": list(THRESHOLDS_M),
        "recall": {n: _summary(errors[n], failures[n]) for n in errors},  # "any map" = best map per frame
        "timing_ms": {s: {"mean": 1e3 * statistics.fmean(v), "median": 1e3 * statistics.median(v)}
                      for s, v in times.items() if v},
        "config": asdict(cfg),
        "per_frame": {"stamps_ns": stamps,
                      "position_error_m": {n: [None if e is None else e[0] for e in errors[n]] for n in errors}},
    }
    if echo is not None:
        echo(format_markdown(result))
    if out_json is not None:
        Path(out_json).parent.mkdir(parents=True, exist_ok=True)
        Path(out_json).write_text(json.dumps(result, indent=1, default=str))
    return result


def stretch_breakdown(result: dict[str, Any], scene: Any, threshold_m: float = 0.5) -> dict[str, Any]:
    """Synthetic scenes: each reference map's recall inside its own hard stretch, elsewhere, and the best
    other map's recall inside that stretch (the stretch is where that map is meant to fail)."""
    query = next(p for p in scene.sessions if p.role == "query")
    s_of = dict(zip((int(n) for n in query.frame_ns), (float(v) for v in query.s_m)))
    stamps = result["per_frame"]["stamps_ns"]
    err = result["per_frame"]["position_error_m"]
    ok = {n: np.array([e is not None and e <= threshold_m for e in v]) for n, v in err.items()}
    s = np.array([s_of.get(int(ns), np.nan) for ns in stamps])
    out = {}
    for plan in scene.sessions:
        if plan.role != "reference" or not plan.hard_stretch_s_m or plan.name not in ok:
            continue
        lo, hi = plan.hard_stretch_s_m
        inside = (s >= lo) & (s <= hi)
        covered = (s >= plan.coverage_s_m[0]) & (s <= plan.coverage_s_m[1])
        others = [n for n in result["map_ids"] if n != plan.name]
        best_other = max(others, key=lambda n: ok[n][inside].mean() if inside.any() else 0.0) if others else None
        out[plan.name] = {
            "condition": plan.condition, "stretch_s_m": [lo, hi], "frames_in_stretch": int(inside.sum()),
            "own_recall_in_stretch": float(ok[plan.name][inside].mean()) if inside.any() else None,
            "own_recall_elsewhere_in_coverage": (float(ok[plan.name][covered & ~inside].mean())
                                                 if (covered & ~inside).any() else None),
            "best_other_map": best_other,
            "best_other_recall_in_stretch": (float(ok[best_other][inside].mean())
                                             if best_other and inside.any() else None),
        }
    return out


def format_breakdown(b: dict[str, Any], threshold_m: float = 0.5) -> str:
    """Markdown table of :func:`stretch_breakdown`."""
    lines = [f"### Hard stretches (recall at {threshold_m:g} m)", "",
             "| map | condition | stretch s (m) | frames | own map inside | own map elsewhere | best other map inside |",
             "|---|---|---|---|---|---|---|"]
    pct = lambda v: "-" if v is None else f"{100 * v:.0f}%"  # noqa: E731
    for name, r in b.items():
        lines.append(f"| {name} | {r['condition']} | {r['stretch_s_m'][0]:.0f}-{r['stretch_s_m'][1]:.0f} | "
                     f"{r['frames_in_stretch']} | {pct(r['own_recall_in_stretch'])} | "
                     f"{pct(r['own_recall_elsewhere_in_coverage'])} | {pct(r['best_other_recall_in_stretch'])} |")
    return "\n".join(lines)
