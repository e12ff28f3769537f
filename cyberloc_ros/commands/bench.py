"""``cyberloc bench``: benchmarks that print markdown tables and write JSON (never timed tests).

This module declares the flags; :func:`cyberloc_ros.bench.suite.run_bench` runs the benchmark.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["add_arguments", "run"]

# = bench.suite.BENCHES (a test checks), written out so that `cyberloc --help` imports nothing heavy
BENCHES = ("mapping", "localization", "consensus", "refinement", "ablation", "faults", "graph", "tracking", "soak",
           "peer", "report")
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
                        help="graph, tracking, soak: run on these maps (with --bag) instead of the synthetic "
                             "benchmark's, e.g. the three 1,000-frame maps `bench mapping` builds; peer: the maps "
                             "`cyberloc map` built from the --references bags, for the graph's row")
    parser.add_argument("--bag", type=Path, metavar="QUERY_BAG", help="graph, tracking, soak: the query bag for --maps")
    parser.add_argument("--rates", nargs="+", type=float, default=None, metavar="X",
                        help="tracking: the benchmark's query drive rendered at these frame rates in Hz (with "
                             "--speeds); soak: replay rates, one run each (default 1 2 4: the recorded speed, 2x "
                             "and 4x overload)")
    parser.add_argument("--speeds", nargs="+", type=float, default=(), metavar="MPS",
                        help="tracking: ... and these mean speeds (3-15 m/s), every combination a query")
    parser.add_argument("--minutes", type=float, default=None, metavar="MIN",
                        help="soak: replay minutes per rate (default 30; 3 with --quick)")
    parser.add_argument("--block-minutes", type=float, default=None, metavar="MIN",
                        help="soak: report blocks of this many minutes (default 5; 1 with --quick)")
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
    report = parser.add_argument_group("report", "docs/benchmarks.md from the JSON the benches wrote")
    report.add_argument("--from", dest="sources", nargs="+", type=Path, metavar="DIR_OR_JSON",
                        help="bench results to include (folders are searched recursively; default: --out)")
    report.add_argument("--doc", type=Path, default=Path("docs/benchmarks.md"), metavar="FILE",
                        help="the document to write (default docs/benchmarks.md)")
    peer = parser.add_argument_group("peer", "the hloc-style pycolmap peer beside the node graph, on the same frames")
    peer.add_argument("--preset", metavar="NAME",
                      help="peer, graph, localization, tracking, ablation: the synthetic scene preset to prepare in "
                           "--data when no bags are given (`cyberloc synth --help` lists them: the street family's "
                           "tiny | demo | benchmark, the drive family's; default demo, tiny with --quick)")
    peer.add_argument("--references", nargs="+", type=Path, metavar="BAG",
                      help="reference bags with ground truth (the known poses); the first one's map frame is the "
                           "common frame")
    peer.add_argument("--query", type=Path, metavar="BAG", help="the query bag (its cam0 images are localized)")
    peer.add_argument("--ground-truth", type=Path, metavar="BAG",
                      help="peer, graph: the bag holding the query's /ground_truth/pose (default: the query bag; a "
                           "query without GNSS has its ground truth in a bag of its own)")
    peer.add_argument("--graph-run", type=Path, metavar="RUN_DIR",
                      help="score this finished `cyberloc localize` run as the graph's row instead of running "
                           "`cyberloc localize --rate 0` on --maps")
    peer.add_argument("--no-graph", action="store_true", help="the peer's rows only")
    peer.add_argument("--every", type=int, default=1, metavar="N", help="localize every N-th ground-truth frame")
    peer.add_argument("--max-frames", type=int, metavar="N", help="localize at most N ground-truth frames")
    peer.add_argument("--domain-id", type=int, metavar="N",
                      help="ROS domain of the graph run (default: a private one, `cyberloc localize --isolated`)")


def run(args: argparse.Namespace) -> int:
    """Run one benchmark; exit 2 with one line on options that do not fit together."""
    from cyberloc_ros.bench.provenance import command_line
    from cyberloc_ros.bench.suite import BenchOptions, BenchUsageError, run_bench

    opts = BenchOptions(
        out=args.out, quick=args.quick, data=args.data, only=tuple(args.only), rate=args.rate,
        map_preset=args.map_preset, tracking=not args.no_tracking, maps=tuple(args.maps or ()), bag=args.bag,
        rates=tuple(args.rates or ()), speeds=tuple(args.speeds), minutes=args.minutes,
        block_minutes=args.block_minutes, frame_rate=args.frame_rate, scene=args.scene, record=args.record,
        batch=not args.no_batch, sources=tuple(args.sources or ()), doc=args.doc, preset=args.preset,
        references=tuple(args.references or ()), query=args.query, ground_truth=args.ground_truth,
        graph_run=args.graph_run, graph=not args.no_graph, every=args.every, max_frames=args.max_frames,
        domain_id=args.domain_id)
    try:
        return run_bench(args.bench, opts, command=command_line())
    except BenchUsageError as exc:
        print(f"cyberloc bench {args.bench}: error: {exc}", file=sys.stderr)
        return 2
