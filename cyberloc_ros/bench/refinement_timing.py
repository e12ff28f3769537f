"""Pose-refinement benchmark: batch EM per variant (PGO, PGO_2D2D, PGO_2D3D, PGBA) and the online window.

Synthetic problem of the report's oldtown size (Table 6: 3,296 query frames) from
``cyberloc_ros.refinement.make_synthetic_problem``: a smooth vehicle trajectory, 200-400
2D-3D inliers and 200-400 2D-2D matches per frame (5 % gross outliers), global poses ~8 cm
off with 8 % injected outliers metres off, 8 % frames without a global pose, odometry with
1 % scale bias. Targets (this port, Python + gtsam): PGO <= 3 s, PGO_2D3D <= 20 s,
PGO_2D2D and PGBA <= 120 s per batch run; online PGBA <= 30 ms per frame with a 30-frame
window. The paper's C++/ceres times were 26.7 s, 102.0 s, 2486.7 s and 2245.0 s.
"""
from __future__ import annotations

import argparse
from importlib import metadata
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from cyberloc_ros.refinement import PRESETS, VARIANTS, FixedLagRefiner, make_synthetic_problem, refine_batch

__all__ = ["TARGETS_S", "run_timing_benchmark"]

PAPER_FRAMES = 3296
QUICK_FRAMES = 400
TARGETS_S = {"PGO": 3.0, "PGO_2D3D": 20.0, "PGO_2D2D": 120.0, "PGBA": 120.0}
ONLINE_TARGET_MS = 30.0
PAPER_S = {"PGO": 26.7, "PGO_2D2D": 2486.7, "PGO_2D3D": 102.0, "PGBA": 2245.0}


def _errors(poses: np.ndarray, truth: np.ndarray) -> np.ndarray:
    return np.linalg.norm(poses[:, :3, 3] - truth[:, :3, 3], axis=1)


def _accuracy(err: np.ndarray) -> dict[str, float]:
    """Mean / median over frames with a pose; recalls over all frames (no pose = miss)."""
    finite = np.where(np.isfinite(err), err, np.inf)
    return {"mean_err_m": float(np.nanmean(err)), "median_err_m": float(np.nanmedian(err)),
            "recall_0.05m": float(np.mean(finite < 0.05)), "recall_0.1m": float(np.mean(finite < 0.1)),
            "recall_0.5m": float(np.mean(finite < 0.5))}


def _bench_batch(problem: Any, covariance: bool) -> list[dict[str, Any]]:
    rows = []
    truth = problem.world_from_cam0_true
    for variant in VARIANTS:
        cfg = PRESETS[variant.lower()]
        t0 = time.perf_counter()
        c0 = time.process_time()
        res = refine_batch(problem.frames, cfg, compute_covariance=covariance)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        solve = res.stats["prepare_s"] + res.stats["em_s"]
        w = res.weights
        out, inl = problem.outlier, problem.has_pose & ~problem.outlier
        rows.append({
            "variant": variant, "frames": len(problem.frames), "wall_s": wall, "cpu_s": cpu, "solve_s": solve,
            "covariance_s": res.stats["covariance_s"], "target_s": TARGETS_S[variant],
            "meets_target": solve <= TARGETS_S[variant], "paper_s": PAPER_S[variant],
            "em_iterations": res.em_iterations, "converged": res.converged,
            "lm_iterations": int(res.stats["lm_iterations"]),
            "outlier_weight_max": float(np.nanmax(w[out])) if out.any() else None,
            "inlier_weight_min": float(np.nanmin(w[inl])) if inl.any() else None,
            **_accuracy(_errors(res.world_from_cam0, truth)),
        })
        print(f"  {variant}: {solve:.2f} s solve, {res.em_iterations} EM iterations", file=sys.stderr, flush=True)
    return rows


def _bench_online(problem: Any, window: int) -> dict[str, Any]:
    refiner = FixedLagRefiner(PRESETS["pgba_online"], window=window, compute_covariance=True)
    wall, cpu = [], []
    published = np.full((len(problem.frames), 4, 4), np.nan)
    for k, frame in enumerate(problem.frames):
        t0 = time.perf_counter()
        c0 = time.process_time()
        pose = refiner.push(frame)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        if pose.world_from_cam0 is not None:
            published[k] = pose.world_from_cam0
    steady = np.array(wall[window:] or wall) * 1e3
    truth = problem.world_from_cam0_true
    return {
        "variant": "PGBA", "window": window, "frames": len(problem.frames), "with_covariance": True,
        "mean_ms": float(steady.mean()), "median_ms": float(np.median(steady)),
        "p95_ms": float(np.percentile(steady, 95)), "max_ms": float(steady.max()),
        "cpu_mean_ms": float(np.mean(cpu[window:] or cpu) * 1e3), "all_frames_mean_ms": float(np.mean(wall) * 1e3),
        "target_ms": ONLINE_TARGET_MS, "meets_target": float(steady.mean()) <= ONLINE_TARGET_MS,
        "lm_iterations": int(refiner.stats["lm_iterations"]),
        "published": _accuracy(_errors(published, truth)),
        "smoothed": _accuracy(_errors(refiner.poses().world_from_cam0, truth)),
    }


def _markdown(result: dict[str, Any]) -> str:
    lines = ["Wall-clock times; steady-state online times exclude the first W pushes.", "",
             "| variant | frames | solve (s) | target (s) | met | + covariance (s) | EM it | LM it | "
             "mean err (m) | R@0.05 | R@0.1 | paper C++ (s) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    raw = result["raw"]
    lines.append(f"| raw global poses | {result['frames']} | - | - | - | - | - | - | {raw['mean_err_m']:.3f} | "
                 f"{raw['recall_0.05m']:.3f} | {raw['recall_0.1m']:.3f} | - |")
    for r in result["batch"]:
        lines.append(f"| {r['variant']} | {r['frames']} | {r['solve_s']:.2f} | {r['target_s']:.0f} | "
                     f"{'yes' if r['meets_target'] else 'NO'} | {r['covariance_s']:.2f} | {r['em_iterations']} | "
                     f"{r['lm_iterations']} | {r['mean_err_m']:.3f} | {r['recall_0.05m']:.3f} | "
                     f"{r['recall_0.1m']:.3f} | {r['paper_s']} |")
    o = result["online"]
    lines += ["", "| online | W | frames | mean ms/frame | CPU ms/frame | median | p95 | max | target | met | "
              "published mean err (m) | smoothed mean err (m) |", "|---|---|---|---|---|---|---|---|---|---|---|---|",
              f"| {o['variant']} + covariance | {o['window']} | {o['frames']} | {o['mean_ms']:.1f} | "
              f"{o['cpu_mean_ms']:.1f} | "
              f"{o['median_ms']:.1f} | {o['p95_ms']:.1f} | {o['max_ms']:.1f} | {o['target_ms']:.0f} | "
              f"{'yes' if o['meets_target'] else 'NO'} | {o['published']['mean_err_m']:.3f} | "
              f"{o['smoothed']['mean_err_m']:.3f} |"]
    return "\n".join(lines)


def run_timing_benchmark(out_json: Path, quick: bool = False, *, seed: int = 0, window: int = 30) -> dict[str, Any]:
    """Time batch refinement per variant and the online PGBA window; print a markdown table, write JSON."""
    frames = QUICK_FRAMES if quick else PAPER_FRAMES
    t0 = time.perf_counter()
    problem = make_synthetic_problem(frames, np.random.default_rng(seed), num_2d3d=(200, 400),
                                     num_2d2d=(200, 400), no_pose_block=(frames // 2, 10))
    gen_s = time.perf_counter() - t0
    print(f"generated {frames} frames in {gen_s:.1f} s", file=sys.stderr, flush=True)
    raw_err = _errors(problem.raw_poses(), problem.world_from_cam0_true)
    result: dict[str, Any] = {
        "quick": quick, "seed": seed, "frames": frames, "generate_s": gen_s,
        "matches_per_frame": {"2d3d": [200, 400], "2d2d": [200, 400]},
        "environment": {"python": platform.python_version(), "numpy": np.__version__,
                        "gtsam": metadata.version("gtsam"), "cpus": os.cpu_count(),
                        "machine": platform.machine()},
        "raw": _accuracy(raw_err),
        "batch": _bench_batch(problem, covariance=True),
        "online": _bench_online(problem, window),
    }
    from cyberloc_ros.bench.provenance import write_result

    text = _markdown(result)
    print(text)
    out_json = write_result(out_json, result, title="Refinement timing per variant" + (" (quick)" if quick else ""),
                            markdown=text)
    print(f"\nwrote {out_json}")
    return result


def main(argv: list[str] | None = None) -> int:
    """Command line: python -m cyberloc_ros.bench.refinement_timing [--out FILE] [--quick]."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("runs/bench/refinement.json"), help="JSON output file")
    parser.add_argument("--quick", action="store_true", help=f"{QUICK_FRAMES} frames instead of {PAPER_FRAMES}")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--window", type=int, default=30, help="online fixed-lag window (frames)")
    args = parser.parse_args(argv)
    run_timing_benchmark(args.out, args.quick, seed=args.seed, window=args.window)
    return 0


if __name__ == "__main__":
    sys.exit(main())
