"""``cyberloc demo``: synthetic scene -> bags -> maps -> localize -> evaluate, on the embedded default data."""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the arguments of ``cyberloc demo``."""
    parser.add_argument("--out", type=Path, default=Path("runs/demo"), metavar="DIR",
                        help="folder for data, maps, poses, report and plots (default runs/demo)")
    parser.add_argument("--preset", choices=("tiny", "demo", "benchmark"), default="demo",
                        help="size of the synthetic scene (default demo)")
    parser.add_argument("--every", type=int, default=2, metavar="N",
                        help="localize every N-th query frame (default 2: the demo fits in ~10 minutes here)")
    parser.add_argument("--seed", type=int, help="scene seed (default: the preset's)")
    parser.add_argument("--kinds", default="sfm,slam,dense,disparity", help="map kinds to build")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    """Run the whole chain; print the tables; write report.json, poses.tum and plots under --out."""
    from cyberloc_ros.bench.data import prepare_synthetic
    from cyberloc_ros.commands.evaluate import evaluate_run, write_run
    from cyberloc_ros.pipeline import BatchConfig, run_batch

    out: Path = args.out
    progress = not args.quiet
    timings: dict[str, float] = {}
    t_all = time.perf_counter()
    t0 = time.perf_counter()
    kinds = tuple(k.strip() for k in args.kinds.split(",") if k.strip())
    step = iter(range(1, 4))
    data = prepare_synthetic(out / "data", args.preset, kinds=kinds, seed=args.seed, progress=progress,
                             log=lambda m: print(f"[{next(step)}/5] {m}", flush=True))
    timings["prepare_s"] = time.perf_counter() - t0
    bags, map_dirs = data.bags, data.maps

    t0 = time.perf_counter()
    query = data.query
    result = run_batch(map_dirs, bags[query], BatchConfig(every=args.every, progress=progress))
    timings["localize_s"] = time.perf_counter() - t0
    print(f"[4/5] localized {len(result.stamps)} query frames of {query} (offline batch pipeline)")

    run_dir = out / "run"
    write_run(run_dir, result, final="PGBA", timings=timings)
    report = evaluate_run(run_dir, bags[query])
    timings["total_s"] = time.perf_counter() - t_all
    report["timings_s"] = timings
    (run_dir / "evaluation.json").write_text(json.dumps(report, indent=1))
    print(f"[5/5] evaluation written to {run_dir} (report.json, evaluation.json, poses.tum, *.png)")
    print(f"total {timings['total_s']:.0f} s")
    return 0 if report else 1

