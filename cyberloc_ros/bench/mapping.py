"""``cyberloc bench mapping``: per-kind build time, point counts, accuracy and peak memory.

Renders a synthetic scene (benchmark preset: 1,000-frame sessions; ``--quick``: demo preset),
converts it with the real converter, builds every reference session's maps (and, in the benchmark
preset, the full-coverage query session's, 1,000+ frames) in a child process
(`cyberloc map`) whose peak RSS (with its worker processes) is sampled, scores each kind's 3D points against the
scene's exact geometry, and measures the RSS of a process that loads the whole map set for
localization. Writes JSON and prints a markdown table.
"""
from __future__ import annotations

import json
import platform
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

__all__ = ["TARGETS", "run_mapping_benchmark", "target_checks"]

# Issue targets on this 2-core machine: one 1,000-frame session, all four kinds.
TARGETS = {"all_kinds_wall_s_max": 900, "peak_rss_mb_max": 6144, "map_set_load_rss_mb_max": 3072}

_LOAD_PROBE = """
import json, resource, sys
import numpy as np
from cyberloc_ros.mapstore import MapStore
stores = [MapStore.open(p) for p in sys.argv[1:]]
touched = 0
for s in stores:
    for name in s.names():
        a = s.array(name)
        # What localization keeps resident: retrieval descriptors and frame poses; the rest is paged on demand.
        if name.startswith(("retrieval/", "frames/")):
            touched += int(np.asarray(a).sum() != 0)
print(json.dumps({"maxrss_kb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, "maps": len(stores)}))
"""


def _child_peak_rss_mb(cmd: list[str], interval_s: float = 0.2) -> tuple[float, float, str]:
    """Run `cmd` to completion; (wall s, peak RSS MB of it plus its children, sampled, stdout)."""
    import psutil

    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    peak = 0.0
    ps = psutil.Process(proc.pid)
    while proc.poll() is None:
        try:
            rss = ps.memory_info().rss + sum(c.memory_info().rss for c in ps.children(recursive=True))
            peak = max(peak, rss / 2**20)
        except psutil.Error:
            pass
        time.sleep(interval_s)
    out, err = proc.communicate()
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}): {err[-2000:]}")
    return wall, peak, out


def run_mapping_benchmark(out_json: Path, *, data_dir: Path, quick: bool = False,
                          map_preset: str = "default") -> dict[str, Any]:
    """Run the mapping benchmark with `cyberloc map --preset map_preset`; returns (and writes) the results."""
    from cyberloc_ros.mapping import PRESETS as MAP_PRESETS

    if map_preset not in MAP_PRESETS:
        raise ValueError(f"map preset {map_preset!r}; choose from {', '.join(MAP_PRESETS)}")
    from cyberloc_ros.bench.mapping_accuracy import point_errors, summarize_errors
    from cyberloc_ros.datasets.convert import ConvertConfig, convert_recording
    from cyberloc_ros.datasets.synth import PRESETS, generate, load_scene
    from cyberloc_ros.mapstore import MapStore

    preset = "demo" if quick else "benchmark"
    data_dir.mkdir(parents=True, exist_ok=True)
    scene_dir = data_dir / f"scene_{preset}"
    if not (scene_dir / "scene.json").is_file():
        generate(replace(PRESETS[preset], progress=False), scene_dir, overwrite=True)
    scene = load_scene(scene_dir)
    results: dict[str, Any] = {"preset": preset, "map_preset": map_preset, "host": platform.node(),
                               "python": platform.python_version(),
                               "sessions": []}
    map_dirs = []
    # The reference sessions cover stretches of the route; the benchmark preset's query session covers all of
    # it (1,000+ frames) and is also built, as the "1,000-frame session" of the targets (not part of the map set).
    for plan in scene.sessions:
        if plan.role != "reference" and (quick or plan.role != "query"):
            continue
        bag = data_dir / "bags" / preset / plan.name
        if not (bag / "metadata.yaml").is_file():
            convert_recording(scene_dir / plan.name, scene_dir / "calibration", bag,
                              ConvertConfig(progress=False, overwrite=True))
        folder = preset if map_preset == "default" else f"{preset}_{map_preset}"
        map_dir = data_dir / "maps_bench" / folder / plan.name
        wall, peak_mb, _ = _child_peak_rss_mb([sys.executable, "-m", "cyberloc_ros.cli", "map", str(bag), "--out",
                                               str(map_dir), "--overwrite", "--quiet", "--preset", map_preset])
        store = MapStore.open(map_dir)
        acc = summarize_errors(point_errors(store, scene, plan.name))
        entry = {"session": plan.name, "role": plan.role, "condition": plan.condition, "frames": plan.num_frames,
                 "database_frames": store.counts.get("frames"), "wall_s": round(wall, 1),
                 "peak_rss_mb": round(peak_mb, 1), "timings_s": store.manifest["meta"].get("timings_s", {}),
                 "counts": store.counts, "accuracy_under_30m": acc}
        results["sessions"].append(entry)
        if plan.role == "reference":
            map_dirs.append(str(map_dir))
    probe = subprocess.run([sys.executable, "-c", _LOAD_PROBE, *map_dirs], capture_output=True, text=True,
                           check=True)
    load = json.loads(probe.stdout.strip().splitlines()[-1])
    results["map_set_load_rss_mb"] = round(load["maxrss_kb"] / 1024.0, 1)
    results["targets"] = dict(TARGETS)
    results["checks"] = target_checks(results)
    from cyberloc_ros.bench.provenance import write_result

    table = _table(results)
    write_result(out_json, results, markdown=table,
                 title=f"Mapping: {results['preset']} scene, {results.get('map_preset', 'default')} map preset")
    print(table)
    print(f"\nwrote {out_json}")
    return results


def target_checks(r: dict[str, Any]) -> dict[str, bool]:
    """Each target met? Per built session: all kinds' wall time and peak RSS; the reference map set's load RSS."""
    return {"all_kinds_wall_s": all(e["wall_s"] <= TARGETS["all_kinds_wall_s_max"] for e in r["sessions"]),
            "peak_rss_mb": all(e["peak_rss_mb"] <= TARGETS["peak_rss_mb_max"] for e in r["sessions"]),
            "map_set_load_rss_mb": r["map_set_load_rss_mb"] <= TARGETS["map_set_load_rss_mb_max"]}


def _table(r: dict[str, Any]) -> str:
    kinds = ("sfm", "slam", "dense", "disparity")
    lines = [f"## Mapping benchmark ({r['preset']} scene, {r.get('map_preset', 'default')} map preset)", "",
             "| session | role | condition | frames | db frames | wall s | peak RSS MB | "
             + " | ".join(f"{k} s" for k in kinds) + " | " + " | ".join(f"{k} pts" for k in kinds) + " | "
             + " | ".join(f"{k} median err m" for k in kinds) + " |",
             "|" + "---|" * (7 + 3 * len(kinds))]
    for s in r["sessions"]:
        t, c, a = s["timings_s"], s["counts"], s["accuracy_under_30m"]
        lines.append(f"| {s['session']} | {s.get('role', 'reference')} | {s['condition']} | {s['frames']} | {s['database_frames']} | {s['wall_s']} | "
                     f"{s['peak_rss_mb']} | " + " | ".join(f"{t.get(k, float('nan')):.1f}" for k in kinds) + " | "
                     + " | ".join(str(c.get(f"{k}_points", "-")) for k in kinds) + " | "
                     + " | ".join(f"{a[k]['median_m']:.3f}" if k in a else "-" for k in kinds) + " |")
    lines.append("")
    refs = [s for s in r["sessions"] if s.get("role", "reference") == "reference"]
    lines.append(f"map set loaded for localization: {r['map_set_load_rss_mb']} MB RSS "
                 f"({len(refs)} reference maps)")
    if "checks" in r:
        lines.append("targets (per session: all kinds <= 15 min, peak RSS <= 6 GB; map set <= 3 GB): "
                     + ", ".join(f"{k} {'met' if v else 'NOT met'}" for k, v in r["checks"].items()))
    return "\n".join(lines)
