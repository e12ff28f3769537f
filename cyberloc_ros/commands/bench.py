"""``cyberloc bench``: benchmarks that print markdown tables and write JSON (never timed tests)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["add_arguments", "run"]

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
                             "benchmark's, e.g. the three 1,000-frame maps `bench mapping` builds; peer: the maps `cyberloc map` "
                             "built from the --references bags, for the graph's row")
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
    """Run one benchmark."""
    if args.bench == "report":
        from cyberloc_ros.bench.provenance import command_line
        from cyberloc_ros.bench.report import BenchReportError, write_report

        try:
            doc = write_report(args.sources or [args.out], args.doc, command=command_line())
        except BenchReportError as exc:
            print(f"cyberloc bench report: error: {exc}", file=sys.stderr)
            return 2
        print(f"wrote {doc}")
        return 0
    args.out.mkdir(parents=True, exist_ok=True)
    data_dir = args.data or args.out / "data"
    preset = args.preset or ("tiny" if args.quick else "demo")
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
        run_tracking_benchmark(args.out / "tracking.json", data_dir=data_dir, preset=preset, rates=args.rates or (),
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
            maps, bag, gt = list(args.maps), args.bag, args.ground_truth
        else:
            data = prepare_synthetic(data_dir, preset)
            maps, bag, gt = data.maps, data.bags[data.query], data.ground_truth[data.query]
        run_graph_benchmark(maps, bag, args.out, rate=args.rate, tracking=not args.no_tracking,
                            batch=not args.no_batch, ground_truth=gt)
        return 0
    if args.bench == "peer":
        return _run_peer(args, data_dir)
    if args.bench == "soak":
        from cyberloc_ros.bench.soak import SoakConfig, SoakError, run_soak_benchmark

        if bool(args.maps) != bool(args.bag):
            print("cyberloc bench soak: --maps and --bag go together (the maps, and the query bag to loop)",
                  file=sys.stderr)
            return 2
        try:
            cfg = SoakConfig(minutes=args.minutes or (3.0 if args.quick else 30.0),
                             block_minutes=args.block_minutes or (1.0 if args.quick else 5.0),
                             rates=tuple(args.rates or (1.0, 2.0, 4.0)), record=args.record)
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


def _run_peer(args: argparse.Namespace, data_dir: Path) -> int:
    """`cyberloc bench peer`: explicit bags, or the synthetic family `--preset` prepared in `data_dir`."""
    from cyberloc_ros.bagio import BagError
    from cyberloc_ros.bench.peer import PeerConfig, PeerError, run_peer_benchmark
    from cyberloc_ros.session import SessionError

    def fail(msg: str) -> int:
        print(f"cyberloc bench peer: error: {msg}", file=sys.stderr)
        return 2

    explicit = args.references or args.query
    if explicit and not (args.references and args.query):
        return fail("--references and --query go together (the reference bags with ground truth, and the query bag)")
    if args.graph_run and args.no_graph:
        return fail("--graph-run and --no-graph contradict each other; give one")
    if args.bag:
        return fail("the peer's query bag is --query (--bag is the graph benchmark's)")
    extra: dict[str, object] = {}
    if explicit:
        if args.preset:
            return fail("--preset names a synthetic family to prepare; with --references/--query leave it out")
        references, query, maps = list(args.references), args.query, list(args.maps or [])
        if not (maps or args.graph_run or args.no_graph):
            return fail("the graph's row needs --maps (built by `cyberloc map` from the --references bags) or "
                        "--graph-run RUN_DIR; or pass --no-graph")
    else:
        from cyberloc_ros.bench.data import prepare_synthetic
        from cyberloc_ros.datasets.synth import PRESETS as SYNTH_PRESETS

        preset = args.preset or ("tiny" if args.quick else "demo")
        if preset not in SYNTH_PRESETS:
            return fail(f"--preset {preset!r} is not a synthetic family; choose from {', '.join(SYNTH_PRESETS)}")
        if args.maps:
            return fail("--maps goes with --references/--query; a prepared --preset brings its own maps")
        data = prepare_synthetic(data_dir, preset)
        references = [data.bags[n] for n in data.references]
        query, maps = data.bags[data.query], data.maps
        extra = {"preset": preset, "data": str(data_dir)}
    try:
        config = PeerConfig(every=args.every, max_frames=args.max_frames)
        run_peer_benchmark(references, query, args.out, ground_truth=args.ground_truth, maps=maps,
                           graph_run=args.graph_run, graph=not args.no_graph, domain_id=args.domain_id,
                           config=config, extra=extra)
    except (PeerError, BagError, SessionError) as exc:
        return fail(str(exc))
    return 0
