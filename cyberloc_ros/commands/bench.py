"""``cyberloc bench``: benchmarks that print markdown tables and write JSON (never timed tests)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["add_arguments", "run"]

BENCHES = ("mapping", "localization", "consensus", "refinement", "ablation", "faults", "graph", "tracking", "soak")
FAULT_GROUPS = ("files", "inputs", "gaps", "kill", "stall", "determinism", "overload")  # = bench.faults.GROUPS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the arguments of ``cyberloc bench``."""
    parser.add_argument("bench", choices=BENCHES, help="which benchmark")
    parser.add_argument("--out", type=Path, default=Path("runs/bench"), metavar="DIR",
                        help="folder for the JSON results (default runs/bench)")
    parser.add_argument("--quick", action="store_true", help="smaller problem sizes")
    parser.add_argument("--data", type=Path, metavar="DIR",
                        help="work folder for generated scenes, bags and maps (default: OUT/data)")
    parser.add_argument("--only", nargs="+", default=(), metavar="GROUP",
                        choices=FAULT_GROUPS, help="faults: run only these groups of the matrix")
    parser.add_argument("--rate", type=float, default=1.0,
                        help="graph: replay rate (1.0 recorded speed, the target; 0 every frame, deterministic)")
    parser.add_argument("--map-preset", default="default", metavar="PRESET",
                        help="mapping: the `cyberloc map --preset` to build with (fast | default | precise | accurate)")
    parser.add_argument("--no-tracking", action="store_true",
                        help="graph: localize every frame fully instead of keyframes + map tracking")
    parser.add_argument("--maps", nargs="+", type=Path, metavar="MAP_DIR",
                        help="graph, soak: run on these maps (with --bag) instead of the synthetic benchmark's, e.g. "
                             "the three 1,000-frame maps `bench mapping` builds")
    parser.add_argument("--bag", type=Path, metavar="QUERY_BAG", help="graph, soak: the query bag for --maps")
    parser.add_argument("--minutes", type=float, default=None, metavar="MIN",
                        help="soak: replay minutes per rate (default 30; 3 with --quick)")
    parser.add_argument("--block-minutes", type=float, default=None, metavar="MIN",
                        help="soak: report blocks of this many minutes (default 5; 1 with --quick)")
    parser.add_argument("--rates", type=float, nargs="+", default=(1.0, 2.0, 4.0), metavar="RATE",
                        help="soak: replay rates, one run each (default 1 2 4: the recorded speed, 2x and 4x "
                             "overload)")
    parser.add_argument("--frame-rate", type=float, default=30.0, metavar="HZ",
                        help="soak: frame rate of the synthetic query and maps (default 30; ignored with --maps)")
    parser.add_argument("--scene", default="tiny", metavar="PRESET",
                        help="soak: synthetic scene preset whose route is rendered at --frame-rate (default tiny: "
                             "3 s laps; demo: 24 s laps)")
    parser.add_argument("--record", action="store_true",
                        help="soak: record the graph's outputs (off by default: /cyberloc/path carries the whole "
                             "path in every message)")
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

        run_tracking_benchmark(args.out / "tracking.json", data_dir=data_dir, preset=preset)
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
    if args.bench == "soak":
        from cyberloc_ros.bench.soak import SoakConfig, SoakError, run_soak_benchmark

        if bool(args.maps) != bool(args.bag):
            print("cyberloc bench soak: --maps and --bag go together (the maps, and the query bag to loop)",
                  file=sys.stderr)
            return 2
        try:
            cfg = SoakConfig(minutes=args.minutes or (3.0 if args.quick else 30.0),
                             block_minutes=args.block_minutes or (1.0 if args.quick else 5.0),
                             rates=tuple(args.rates), record=args.record)
        except SoakError as exc:
            print(f"cyberloc bench soak: error: {exc}", file=sys.stderr)
            return 2
        if args.maps:
            maps, bag = list(args.maps), args.bag
        else:
            from cyberloc_ros.bench.data import prepare_synthetic

            data = prepare_synthetic(data_dir, args.scene, frame_rate_hz=args.frame_rate)
            maps, bag = data.maps, data.bags[data.query]
        result = run_soak_benchmark(maps, bag, args.out, cfg)
        return 0 if result["passed"] else 1
    if args.bench == "mapping":
        from cyberloc_ros.bench.mapping import run_mapping_benchmark

        run_mapping_benchmark(args.out / "mapping.json", data_dir=data_dir, quick=args.quick,
                              map_preset=args.map_preset)
        return 0
    print(f"cyberloc bench: unknown benchmark {args.bench}", file=sys.stderr)
    return 2
