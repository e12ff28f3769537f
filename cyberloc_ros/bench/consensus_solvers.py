"""Consensus solver benchmark: the paper's IP (PuLP + CBC) vs the exact DP, and the online window.

Random problems at the report's sizes (Table 4: oldtown K=3296, C=3; cityloop K=10224, C=2)
with realistic scores: correct candidates have 100-300 PnP inliers and their pairs keep ~90 %
of the tracked 2D-2D matches; wrong candidates have 10-60 inliers (10 % of them 300-500, the
confident failures greedy falls for) and keep ~3 % of the matches; 3 % of candidates fail.
"""
from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from cyberloc_ros.consensus import (
    ChainProblem,
    ConsensusConfig,
    ConsensusWindow,
    score_matrix,
    solve_viterbi,
)
from cyberloc_ros.consensus_ip import solve_paper_ip
from cyberloc_ros.geometry import make_transform
from cyberloc_ros.records import Candidate, FrameCandidates, TwoViewMatches

__all__ = ["PAPER_SIZES", "random_problem", "run_solver_benchmark"]

PAPER_SIZES = ((3296, 3), (10224, 2))           # (K frames, C maps), report Table 4
PAPER_MS_PER_FRAME = {(3296, 3): 7.4, (10224, 2): 6.9}
K_CAM = np.array([[500.0, 0.0, 400.0], [0.0, 500.0, 300.0], [0.0, 0.0, 1.0]])


def random_problem(rng: np.random.Generator, n_frames: int, n_maps: int) -> tuple[ChainProblem, np.ndarray]:
    """A chain problem with realistic scores and the (K, C) mask of correct candidates."""
    correct = rng.random((n_frames, n_maps)) < 0.85
    valid = rng.random((n_frames, n_maps)) >= 0.03
    inliers = np.where(correct, rng.integers(100, 301, correct.shape), rng.integers(10, 61, correct.shape))
    confident = ~correct & (rng.random(correct.shape) < 0.1)
    inliers = np.where(confident, rng.integers(300, 501, correct.shape), inliers).astype(float)
    tracked = rng.integers(150, 400, n_frames - 1)
    scores = []
    for k in range(n_frames - 1):
        both = correct[k][:, None] & correct[k + 1][None, :]
        s = np.where(both, rng.binomial(tracked[k], 0.9, (n_maps, n_maps)),
                     rng.binomial(tracked[k], 0.03, (n_maps, n_maps))).astype(float)
        scores.append(np.where(valid[k][:, None] & valid[k + 1][None, :], s, -np.inf))
    problem = ChainProblem(valid=tuple(valid), scores=tuple(scores), priority=tuple(np.where(valid, inliers, 0.0)))
    return problem, correct & valid


def _accuracy(choice: np.ndarray, correct: np.ndarray) -> float:
    """Fraction of frames that have a correct candidate and got one."""
    has = correct.any(axis=1)
    got = np.array([c >= 0 and correct[k, c] for k, c in enumerate(choice)])
    return float(np.count_nonzero(got & has) / max(np.count_nonzero(has), 1))


def _greedy_choice(problem: ChainProblem) -> np.ndarray:
    return np.array([int(np.argmax(np.where(v, p, -np.inf))) if v.any() else -1
                     for v, p in zip(problem.valid, problem.priority)])


def _bench_solvers(rng: np.random.Generator, sizes: tuple[tuple[int, int], ...], dp_repeats: int) -> list[dict]:
    rows = []
    for n_frames, n_maps in sizes:
        problem, correct = random_problem(rng, n_frames, n_maps)
        dp_times = []
        for _ in range(dp_repeats):
            t0 = time.perf_counter()
            dp = solve_viterbi(problem)
            dp_times.append(time.perf_counter() - t0)
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        ip = solve_paper_ip(problem, threads=1, timings=timings)
        ip_s = time.perf_counter() - t0
        dp_s = statistics.median(dp_times)
        rows.append({
            "K": n_frames, "C": n_maps,
            "ip_total_s": ip_s, "ip_build_s": timings["build_s"], "ip_cbc_s": timings["solve_s"],
            "ip_ms_per_frame": 1e3 * ip_s / n_frames,
            "dp_total_s": dp_s, "dp_ms_per_frame": 1e3 * dp_s / n_frames, "dp_repeats": dp_repeats,
            "ip_over_dp": ip_s / dp_s,
            "paper_ms_per_frame": PAPER_MS_PER_FRAME.get((n_frames, n_maps)),
            "scores_equal": dp.score == ip.score, "score": dp.score,
            "dp_accuracy": _accuracy(dp.choice, correct), "ip_accuracy": _accuracy(ip.choice, correct),
            "greedy_accuracy": _accuracy(_greedy_choice(problem), correct),
        })
    return rows


def _online_frames(rng: np.random.Generator, n_frames: int, n_maps: int) -> list[FrameCandidates]:
    frames = []
    for k in range(n_frames):
        cands = tuple(Candidate(map_id=f"m{i}", world_from_cam0=make_transform(np.eye(3), [0.01 * i, 0.0, 1.0 * k]),
                                num_inliers=int(rng.integers(10, 300))) for i in range(n_maps))
        frames.append(FrameCandidates(stamp_ns=(k + 1) * 50_000_000, candidates=cands))
    return frames


def _per_frame_us(times: list[float], warmup: int) -> dict[str, float]:
    a = np.array(times[warmup:]) * 1e6
    return {"median_us": float(np.median(a)), "mean_us": float(a.mean()), "p95_us": float(np.percentile(a, 95)),
            "max_us": float(a.max()), "frames": int(len(a))}


def _bench_online(rng: np.random.Generator, n_frames: int, n_matches: int) -> list[dict]:
    n_maps, window = 3, 30
    frames = _online_frames(rng, n_frames, n_maps)
    scores = [rng.integers(0, 300, (n_maps, n_maps)).astype(float) for _ in range(n_frames)]
    matches = [TwoViewMatches(stamp_a_ns=frames[k - 1].stamp_ns, stamp_b_ns=frames[k].stamp_ns,
                              uv_a=rng.uniform(0, 600, (n_matches, 2)), uv_b=rng.uniform(0, 600, (n_matches, 2)))
               if k else None for k in range(n_frames)]
    warmup = min(window + 10, n_frames // 4)
    rows = []
    for lag in (0, 5):
        config = ConsensusConfig(window=window, lag=lag)
        win = ConsensusWindow(config, camera=K_CAM)
        times = []
        for k, f in enumerate(frames):
            t0 = time.perf_counter()
            win.push_scores(f, scores[k] if k else None)
            times.append(time.perf_counter() - t0)
        rows.append({"what": "push_scores (DP update)", "C": n_maps, "W": window, "lag": lag,
                     **_per_frame_us(times, warmup)})
        win = ConsensusWindow(config, camera=K_CAM)
        times = []
        for k, f in enumerate(frames):
            t0 = time.perf_counter()
            win.push(f, matches[k])
            times.append(time.perf_counter() - t0)
        rows.append({"what": f"push (Sampson scores of {n_matches} matches + DP)", "C": n_maps, "W": window,
                     "lag": lag, **_per_frame_us(times, warmup)})
    cfg = ConsensusConfig()
    times = []
    for k in range(1, min(n_frames, 500)):
        t0 = time.perf_counter()
        score_matrix(frames[k - 1], frames[k], matches[k], K_CAM, cfg)
        times.append(time.perf_counter() - t0)
    rows.append({"what": f"score_matrix alone ({n_matches} matches, 3x3 pairs)", "C": n_maps, "W": None, "lag": None,
                 **_per_frame_us(times, 10)})
    return rows


def _markdown(result: dict) -> str:
    lines = ["| K | C | CBC total (s) | CBC ms/frame | build / CBC (s) | DP total (ms) | DP us/frame | CBC/DP |"
             " paper ms/frame | same score | DP acc | greedy acc |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in result["solver"]:
        lines.append(f"| {r['K']} | {r['C']} | {r['ip_total_s']:.2f} | {r['ip_ms_per_frame']:.3f} | "
                     f"{r['ip_build_s']:.2f} / {r['ip_cbc_s']:.2f} | {1e3 * r['dp_total_s']:.1f} | "
                     f"{1e3 * r['dp_ms_per_frame']:.2f} | {r['ip_over_dp']:.0f}x | {r['paper_ms_per_frame']} | "
                     f"{r['scores_equal']} | {r['dp_accuracy']:.3f} | {r['greedy_accuracy']:.3f} |")
    lines += ["", "| online | C | W | lag | median us/frame | p95 us | max us | frames |",
              "|---|---|---|---|---|---|---|---|"]
    for r in result["online"]:
        lines.append(f"| {r['what']} | {r['C']} | {r['W']} | {r['lag']} | {r['median_us']:.1f} | "
                     f"{r['p95_us']:.1f} | {r['max_us']:.1f} | {r['frames']} |")
    return "\n".join(lines)


def run_solver_benchmark(out_json: Path, *, quick: bool = False, seed: int = 0) -> dict[str, Any]:
    """Time CBC vs DP at the paper's sizes and the online window; print a markdown table, write JSON."""
    rng = np.random.default_rng(seed)
    sizes = PAPER_SIZES              # CBC needs a few seconds here: quick keeps the sizes, cuts repeats
    result: dict[str, Any] = {
        "quick": quick, "seed": seed, "sizes_run": [list(s) for s in sizes],
        "environment": {"python": platform.python_version(), "numpy": np.__version__,
                        "pulp": __import__("pulp").__version__, "cpus": os.cpu_count(),
                        "machine": platform.machine(), "cbc_threads": 1},
        "solver": _bench_solvers(rng, sizes, dp_repeats=3 if quick else 7),
        "online": _bench_online(rng, 1000 if quick else 5000, n_matches=300),
    }
    from cyberloc_ros.bench.provenance import write_result

    text = _markdown(result)
    print(text)
    out_json = write_result(out_json, result, title="Consensus solvers: CBC against DP" + (" (quick)" if quick else ""),
                            markdown=text)
    print(f"\nwrote {out_json}")
    return result


def main(argv: list[str] | None = None) -> int:
    """Command line: python -m cyberloc_ros.bench.consensus_solvers [--out FILE] [--quick]."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("runs/bench/consensus.json"), help="JSON output file")
    parser.add_argument("--quick", action="store_true", help="fewer DP repeats and online frames")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    run_solver_benchmark(args.out, quick=args.quick, seed=args.seed)
    return 0


if __name__ == "__main__":
    sys.exit(main())
