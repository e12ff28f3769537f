"""Single-image localization benchmark: per-map candidate recall, the 2D-3D merge baseline, stage times.

The localizer only ever sees the query's images (a :class:`~cyberloc_ros.localization.QueryFrame`);
the ground truth of the query bag, re-expressed in the common frame, is used for scoring only.
Recall at a threshold is the fraction of evaluated frames whose candidate lies within that
distance of the ground truth (failures count as misses), as in the report's Ref_i rows.

With the reference sessions' bags, the benchmark also scores the VLAD retrieval itself, per map:
recall@1 and recall@5 within 25 m (NetVLAD's metric) and 5 m. A query is a hit at N when one of
its N best retrieved database frames has its true camera centre within the distance of the
query's true camera centre; only queries with some database frame within that distance are
counted (:func:`cyberloc_ros.evaluation.retrieval_recall`). The truth of the database frames is
read from the reference bags for scoring only.
"""
from __future__ import annotations

import re
import statistics
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from cyberloc_ros.evaluation import RETRIEVAL_DISTANCES_M, RETRIEVAL_TOP_N, retrieval_recall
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

__all__ = ["THRESHOLDS_M", "format_breakdown", "format_markdown", "format_retrieval", "pose_errors",
           "run_localization_benchmark", "run_synthetic_localization_benchmark", "stretch_breakdown"]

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
    if result.get("retrieval"):
        lines += ["", format_retrieval(result["retrieval"])]
    lines += ["", "| stage (ms per frame, all maps; merge baseline reuses the matches) | mean | median |",
              "|---|---|---|"]
    for stage, s in result["timing_ms"].items():
        lines.append(f"| {stage} | {s['mean']:.1f} | {s['median']:.1f} |")
    return "\n".join(lines)


def format_retrieval(retrieval: dict[str, Any]) -> str:
    """Markdown table of the per-map retrieval recall (rows: maps, columns: recall@N within d)."""
    per_map = retrieval["maps"]
    keys = [(d, k) for d in retrieval["distances_m"] for k in retrieval["top_n"]]
    head = ("| VLAD retrieval of | " + " | ".join(f"R@{k} {d:g} m" for d, k in keys)
            + " | queries with a positive (" + " / ".join(f"{d:g} m" for d in retrieval["distances_m"]) + ") |")
    lines = [head, "|---|" + "---|" * (len(keys) + 1)]
    pct = lambda v: "-" if v is None else f"{100 * v:.1f}"  # noqa: E731
    for name, r in per_map.items():
        cells = [pct(r[f"{d:g}m"][f"recall@{k}"]) for d, k in keys]
        counts = " / ".join(str(r[f"{d:g}m"]["queries"]) for d in retrieval["distances_m"])
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {counts} |")
    return "\n".join(lines)


def run_localization_benchmark(map_dirs: Sequence[Path | str], query_bag: Path | str, *,
                               config: LocalizationConfig | None = None, max_frames: int | None = None,
                               stride: int = 1, common_anchor: GeodeticAnchor | None = None,
                               merged: bool = True, out_json: Path | str | None = None,
                               reference_bags: Sequence[Path | str] | None = None,
                               echo: Callable[[str], None] | None = print) -> dict[str, Any]:
    """Localize the query bag's ground-truth frames against every map; recall, merge baseline, stage times.

    `reference_bags` (one per map, in `map_dirs` order) adds the retrieval recall of every map.
    """
    # The stages of localize_frame are called one by one (the same calls) to time each and to give
    # the merge baseline the very same correspondences.
    from cyberloc_ros.features import make_extractor
    from cyberloc_ros.session import load_session

    cfg = config or LocalizationConfig()
    maps = load_maps(map_dirs, common_anchor)
    anchor = common_anchor or maps[0].store.anchor
    session = load_session(query_bag, anchor=anchor)  # ground truth in the common frame, scoring only
    truth = session.map_from_cam0_gt
    if reference_bags is not None and len(reference_bags) != len(maps):
        raise ValueError(f"{len(reference_bags)} reference bags for {len(maps)} maps; give one per map, in order")
    stamps = [int(ns) for ns in session.keyframes][:: max(1, stride)]
    if max_frames is not None:
        stamps = stamps[:max_frames]
    rig = session.rig
    extractor = make_extractor(cfg.features)
    names = [m.map_id for m in maps] + (["merged (2D-3D merge)"] if merged else [])
    errors: dict[str, list[tuple[float, float] | None]] = {n: [] for n in names + ["any map"]}
    failures: dict[str, list[str]] = {n: [] for n in names + ["any map"]}
    times: dict[str, list[float]] = {s: [] for s in (*STAGES, "total", "merged pnp")}
    retrieved_ns: dict[str, list[np.ndarray]] = {m.map_id: [] for m in maps}
    t_start = time.perf_counter()
    for k, ns in enumerate(stamps):
        # The localizer gets the images and nothing else; truth[ns] is only read below, for scoring.
        query = QueryFrame(stamp_ns=ns, image0=session.images0.pop(ns), image1=session.images1.pop(ns, None))
        t0 = time.perf_counter()
        qf = extract_query_features(query, maps, cfg, extractor=extractor)
        t1 = time.perf_counter()
        ret = retrieve(qf, maps, cfg)
        t2 = time.perf_counter()
        for m, r in zip(maps, ret):
            retrieved_ns[m.map_id].append(np.asarray(r.frame_ns, np.int64))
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
    if reference_bags is not None:
        result["retrieval"] = _retrieval_scores(maps, reference_bags, anchor,
                                                np.stack([truth[ns][:3, 3] for ns in stamps]), retrieved_ns)
        result["per_frame"]["retrieved_frame_ns"] = {k: [v.tolist() for v in vs] for k, vs in retrieved_ns.items()}
    if echo is not None:
        echo(format_markdown(result))
    if out_json is not None:
        from cyberloc_ros.bench.provenance import write_result

        write_result(out_json, result, title=f"Single-image localization of {Path(query_bag).name}",
                     markdown=format_markdown(result))
    return result


def _retrieval_scores(maps: Sequence[Any], reference_bags: Sequence[Path | str], anchor: GeodeticAnchor,
                      query_xyz: np.ndarray, retrieved_ns: dict[str, list[np.ndarray]]) -> dict[str, Any]:
    """Retrieval recall of every map, from the reference bags' ground truth (scoring only)."""
    from cyberloc_ros.session import load_session

    nan3 = np.full(3, np.nan)
    per_map = {}
    for m, bag in zip(maps, reference_bags):
        gt = load_session(bag, images=False, anchor=anchor).map_from_cam0_gt
        pos = {int(ns): t[:3, 3] for ns, t in gt.items()}
        db_ns = np.asarray(m.store.array("frames/frame_ns"), np.int64)
        db_xyz = np.stack([pos.get(int(ns), nan3) for ns in db_ns]) if len(db_ns) else np.zeros((0, 3))
        ret_xyz = [np.stack([pos.get(int(ns), nan3) for ns in r]) if len(r) else np.zeros((0, 3))
                   for r in retrieved_ns[m.map_id]]
        per_map[m.map_id] = {**retrieval_recall(query_xyz, ret_xyz, db_xyz),
                             "database_frames": int(len(db_ns)),
                             "database_frames_without_truth": int(np.isnan(db_xyz[:, 0]).sum()) if len(db_ns) else 0}
    return {"top_n": list(RETRIEVAL_TOP_N), "distances_m": list(RETRIEVAL_DISTANCES_M),
            "convention": ("hit at N within d: one of the N best VLAD-retrieved database frames has its true camera "
                           "centre within d m (3D) of the query's; denominator: queries with some database frame "
                           "within d m"),
            "maps": per_map}


def stretch_breakdown(result: dict[str, Any], scene: Any, threshold_m: float = 0.5,
                      thresholds_m: Sequence[float] = (0.1, 0.5)) -> dict[str, Any]:
    """Synthetic scenes: each reference map's recall inside its own hard stretch, elsewhere, and the best
    other map's recall inside that stretch (the stretch is where that map is meant to fail).

    "Inside" are the query frames of ``scene.json``'s hard_stretches: in the stretch but not in its
    last min(15 m, 30 %), from where the camera sees mostly the unchanged street ahead; "elsewhere"
    is the rest of the map's coverage outside the whole stretch. The ``*_recall_*`` keys are at
    `threshold_m` (the best other map is chosen there); ``by_threshold_m`` repeats the three
    recalls at each of `thresholds_m`: a map can still give coarse poses in its stretch (from
    database frames past the site that see the same far street) while failing at 0.1 m.
    """
    query = next(p for p in scene.sessions if p.role == "query")
    s_of = dict(zip((int(n) for n in query.frame_ns), (float(v) for v in query.s_m)))
    stamps = result["per_frame"]["stamps_ns"]
    err = result["per_frame"]["position_error_m"]

    def ok_at(th: float) -> dict[str, np.ndarray]:
        return {n: np.array([e is not None and e <= th for e in v], bool) for n, v in err.items()}

    def mean(x: np.ndarray) -> float | None:
        return float(x.mean()) if len(x) else None

    ok = ok_at(threshold_m)
    ok_by = {th: ok_at(th) for th in thresholds_m}
    s = np.array([s_of.get(int(ns), np.nan) for ns in stamps])
    out = {}
    for plan in scene.sessions:
        if plan.role != "reference" or not plan.hard_stretch_s_m or plan.name not in ok:
            continue
        lo, hi = plan.hard_stretch_s_m
        hi_eval = hi - min(15.0, 0.3 * (hi - lo))
        inside = (s >= lo) & (s <= hi_eval)
        covered = (s >= plan.coverage_s_m[0]) & (s <= plan.coverage_s_m[1]) & ~((s >= lo) & (s <= hi))
        others = [n for n in result["map_ids"] if n != plan.name]
        best_other = max(others, key=lambda n: ok[n][inside].mean() if inside.any() else 0.0) if others else None
        out[plan.name] = {
            "condition": plan.condition, "stretch_s_m": [lo, hi], "evaluated_s_m": [lo, hi_eval],
            "glare": plan.glare_active is not None,
            "frames_in_stretch": int(inside.sum()),
            "own_recall_in_stretch": mean(ok[plan.name][inside]),
            "frames_elsewhere": int(covered.sum()),
            "own_recall_elsewhere_in_coverage": mean(ok[plan.name][covered]),
            "best_other_map": best_other,
            "best_other_recall_in_stretch": mean(ok[best_other][inside]) if best_other else None,
            "threshold_m": threshold_m,
            "by_threshold_m": {f"{th:g}": {
                "own_recall_in_stretch": mean(o[plan.name][inside]),
                "own_recall_elsewhere_in_coverage": mean(o[plan.name][covered]),
                "best_other_recall_in_stretch": mean(o[best_other][inside]) if best_other else None,
            } for th, o in ok_by.items()},
        }
    return out


def format_breakdown(b: dict[str, Any], threshold_m: float = 0.5) -> str:
    """Markdown table of :func:`stretch_breakdown`: each recall at every threshold it was computed at."""
    ths = next((list(r["by_threshold_m"]) for r in b.values() if r.get("by_threshold_m")), [f"{threshold_m:g}"])
    at = " / ".join(f"{t} m" for t in ths)
    lines = [f"### Hard stretches (recall at {at})", "",
             "| map | condition | stretch s (m) | evaluated s (m) | frames | own map inside | own map elsewhere "
             "(frames) | best other map inside |",
             "|---|---|---|---|---|---|---|---|"]
    pct = lambda v: "-" if v is None else f"{100 * v:.0f}%"  # noqa: E731

    def cells(r: dict[str, Any], key: str) -> str:
        by = r.get("by_threshold_m") or {f"{threshold_m:g}": r}
        return " / ".join(pct(by[t][key]) for t in ths)

    for name, r in b.items():
        cond = r["condition"] + (" + glare" if r.get("glare") else "")
        lines.append(f"| {name} | {cond} | {r['stretch_s_m'][0]:.0f}-{r['stretch_s_m'][1]:.0f} | "
                     f"{r['evaluated_s_m'][0]:.0f}-{r['evaluated_s_m'][1]:.0f} | "
                     f"{r['frames_in_stretch']} | {cells(r, 'own_recall_in_stretch')} | "
                     f"{cells(r, 'own_recall_elsewhere_in_coverage')} ({r['frames_elsewhere']}) | "
                     f"{cells(r, 'best_other_recall_in_stretch')} ({r['best_other_map']}) |")
    return "\n".join(lines)


def run_synthetic_localization_benchmark(out_json: Path | str, *, data_dir: Path | str, preset: str = "demo",
                                         echo: Callable[[str], None] = print) -> dict[str, Any]:
    """`cyberloc bench localization`: the synthetic scene's query against every reference map, with the
    retrieval recall and the hard-stretch breakdown; markdown on `echo`, JSON to `out_json`."""
    from cyberloc_ros.bench.data import prepare_synthetic

    data = prepare_synthetic(Path(data_dir), preset)
    result = run_localization_benchmark(data.maps, data.bags[data.query], echo=echo,
                                        reference_bags=[data.bags[n] for n in data.references])
    result["hard_stretches"] = stretch_breakdown(result, data.scene)
    echo("\n" + format_breakdown(result["hard_stretches"]))
    from cyberloc_ros.bench.provenance import write_result

    out = write_result(out_json, result, title=f"Single-image localization: {preset} scene",
                       markdown=format_markdown(result) + "\n\n" + format_breakdown(result["hard_stretches"]))
    echo(f"\nwrote {out}")
    return result
