"""``cyberloc bench``: benchmarks that print markdown tables and write JSON (never timed tests)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["add_arguments", "run"]

BENCHES = ("mapping", "localization", "consensus", "refinement", "ablation", "faults", "graph", "tracking")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the arguments of ``cyberloc bench``."""
    parser.add_argument("bench", choices=BENCHES, help="which benchmark")
    parser.add_argument("--out", type=Path, default=Path("runs/bench"), metavar="DIR",
                        help="folder for the JSON results (default runs/bench)")
    parser.add_argument("--quick", action="store_true", help="smaller problem sizes")
    parser.add_argument("--data", type=Path, metavar="DIR",
                        help="work folder for generated scenes, bags and maps (default: OUT/data)")
    parser.add_argument("--only", nargs="+", default=(), metavar="GROUP",
                        choices=("files", "inputs", "kill", "determinism", "overload"),
                        help="faults: run only these groups of the matrix")
    parser.add_argument("--rate", type=float, default=1.0,
                        help="graph: replay rate (1.0 recorded speed, the target; 0 every frame, deterministic)")
    parser.add_argument("--map-preset", default="default", metavar="PRESET",
                        help="mapping: the `cyberloc map --preset` to build with (fast | default | precise | accurate)")
    parser.add_argument("--no-tracking", action="store_true",
                        help="graph: localize every frame fully instead of keyframes + map tracking")
    parser.add_argument("--maps", nargs="+", type=Path, metavar="MAP_DIR",
                        help="graph, tracking: run on these maps (with --bag) instead of the synthetic benchmark's, "
                             "e.g. the three 1,000-frame maps `bench mapping` builds")
    parser.add_argument("--bag", type=Path, metavar="QUERY_BAG", help="graph, tracking: the query bag for --maps")
    parser.add_argument("--rates", nargs="+", type=float, default=(), metavar="HZ",
                        help="tracking: the benchmark's query drive rendered at these frame rates (with --speeds)")
    parser.add_argument("--speeds", nargs="+", type=float, default=(), metavar="MPS",
                        help="tracking: ... and these mean speeds (3-15 m/s), every combination a query")
    parser.add_argument("--no-batch", action="store_true",
                        help="graph: skip the offline batch references (long drives: full per-frame localization "
                             "of 1,000 frames takes about half an hour here)")


def run(args: argparse.Namespace) -> int:
    """Run one benchmark."""
    args.out.mkdir(parents=True, exist_ok=True)
    data_dir = args.data or args.out / "data"
    preset = "tiny" if args.quick else "demo"
    if args.bench in ("consensus", "refinement", "ablation"):
        # The recall tables on the synthetic benchmark (one pipeline run), then the solver timings.
        from cyberloc_ros.bench.ablation import run_ablation

        run_ablation(args.out / f"{args.bench}_tables.json", data_dir=data_dir, preset=preset)
    if args.bench == "consensus":
        from cyberloc_ros.bench.consensus_solvers import run_solver_benchmark

        run_solver_benchmark(args.out / "consensus.json", quick=args.quick)
    if args.bench == "refinement":
        from cyberloc_ros.bench.refinement_timing import run_timing_benchmark

        run_timing_benchmark(args.out / "refinement_timing.json", quick=args.quick)
    if args.bench in ("consensus", "refinement", "ablation"):
        return 0
    if args.bench == "localization":
        from cyberloc_ros.bench.localization import run_synthetic_localization_benchmark

        run_synthetic_localization_benchmark(args.out / "localization.json", data_dir=data_dir, preset=preset)
        return 0
    if args.bench == "tracking":
        from cyberloc_ros.bench.tracking import run_tracking_benchmark

        if bool(args.maps) != bool(args.bag) or bool(args.rates) != bool(args.speeds):
            print("cyberloc bench tracking: --maps and --bag go together, and so do --rates and --speeds",
                  file=sys.stderr)
            return 2
        run_tracking_benchmark(args.out / "tracking.json", data_dir=data_dir, preset=preset, rates=args.rates,
                               speeds=args.speeds, maps=args.maps, bag=args.bag)
        return 0
    if args.bench == "faults":
        from cyberloc_ros.bench.faults import run_faults_benchmark

        rows = run_faults_benchmark(args.out, data_dir, quick=args.quick, only=args.only)
        return 0 if all(r.ok for r in rows) else 1
    if args.bench == "graph":
        from cyberloc_ros.bench.data import prepare_synthetic
        from cyberloc_ros.bench.graph import run_graph_benchmark

        if bool(args.maps) != bool(args.bag):
            print("cyberloc bench graph: --maps and --bag go together (the maps, and the query bag to localize)",
                  file=sys.stderr)
            return 2
        if args.maps:
            maps, bag = list(args.maps), args.bag
        else:
            data = prepare_synthetic(data_dir, preset)
            maps, bag = data.maps, data.bags[data.query]
        run_graph_benchmark(maps, bag, args.out, rate=args.rate, tracking=not args.no_tracking,
                            batch=not args.no_batch)
        return 0
    if args.bench == "mapping":
        from cyberloc_ros.bench.mapping import run_mapping_benchmark

        run_mapping_benchmark(args.out / "mapping.json", data_dir=data_dir, quick=args.quick,
                              map_preset=args.map_preset)
        return 0
    print(f"cyberloc bench: unknown benchmark {args.bench}", file=sys.stderr)
    return 2
