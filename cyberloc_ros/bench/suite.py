"""Run one benchmark of ``cyberloc bench`` by name, from plain options (the command only parses its flags).

Each benchmark prints its markdown table and writes JSON with its provenance
(:func:`cyberloc_ros.bench.provenance.write_result`); ``report`` turns those JSON files into
``docs/benchmarks.md``. Options that do not fit together are a :class:`BenchUsageError` naming the
flags, before anything runs. Heavy modules are imported by the benchmark that needs them.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

__all__ = ["BENCHES", "BenchOptions", "BenchUsageError", "run_bench"]

BENCHES = ("mapping", "localization", "consensus", "refinement", "ablation", "faults", "graph", "tracking", "soak",
           "peer", "report")


class BenchUsageError(ValueError):
    """Options that do not fit together; the message names the flags and what to give instead."""


@dataclass(frozen=True, kw_only=True)
class BenchOptions:
    """``cyberloc bench``'s flags, one field each (see ``cyberloc bench --help`` for what they do)."""

    out: Path = Path("runs/bench")
    quick: bool = False
    data: Path | None = None  # None: out / "data"
    only: tuple[str, ...] = ()
    rate: float = 1.0
    map_preset: str = "default"
    tracking: bool = True
    maps: tuple[Path, ...] = ()
    bag: Path | None = None
    rates: tuple[float, ...] = ()
    speeds: tuple[float, ...] = ()
    minutes: float | None = None
    block_minutes: float | None = None
    frame_rate: float = 30.0
    scene: str = "tiny"
    record: bool = False
    batch: bool = True
    sources: tuple[Path, ...] = ()
    doc: Path = Path("docs/benchmarks.md")
    preset: str | None = None
    references: tuple[Path, ...] = ()
    query: Path | None = None
    ground_truth: Path | None = None
    graph_run: Path | None = None
    graph: bool = True
    every: int = 1
    max_frames: int | None = None
    domain_id: int | None = None

    @property
    def data_dir(self) -> Path:
        """The work folder for generated scenes, bags and maps."""
        return self.data if self.data is not None else self.out / "data"

    @property
    def scene_preset(self) -> str:
        """The synthetic preset a benchmark prepares when no bags are given."""
        return self.preset or ("tiny" if self.quick else "demo")


def run_bench(name: str, opts: BenchOptions, *, command: str = "") -> int:
    """Run benchmark `name`; its exit code (0 done / passed, 1 a failed check, 2 bad input).

    `command` is the command line recorded by ``report`` in the document it writes.
    """
    if name not in BENCHES:
        raise BenchUsageError(f"unknown benchmark {name!r}; choose one of {', '.join(BENCHES)}")
    if name == "report":
        return _report(opts, command)
    opts.out.mkdir(parents=True, exist_ok=True)
    runner = {"mapping": _mapping, "localization": _localization, "consensus": _tables, "refinement": _tables,
              "ablation": _tables, "faults": _faults, "graph": _graph, "tracking": _tracking, "soak": _soak,
              "peer": _peer}[name]
    return runner(name, opts)


def _pair(opts: BenchOptions, what: str) -> None:
    if bool(opts.maps) != bool(opts.bag):
        raise BenchUsageError(f"--maps and --bag go together ({what}); give both or neither")


def _report(opts: BenchOptions, command: str) -> int:
    from cyberloc_ros.bench.report import BenchReportError, write_report

    try:
        doc = write_report(list(opts.sources) or [opts.out], opts.doc, command=command)
    except BenchReportError as exc:
        raise BenchUsageError(str(exc)) from exc
    print(f"wrote {doc}")
    return 0


def _tables(name: str, opts: BenchOptions) -> int:
    """consensus, refinement, ablation: the recall tables on the synthetic benchmark (one pipeline run), then
    the solver timings of consensus and refinement."""
    from cyberloc_ros.bench.ablation import run_ablation

    run_ablation(opts.out / f"{name}_tables.json", data_dir=opts.data_dir, preset=opts.scene_preset)
    if name == "consensus":
        from cyberloc_ros.bench.consensus_solvers import run_solver_benchmark

        run_solver_benchmark(opts.out / "consensus.json", quick=opts.quick)
    if name == "refinement":
        from cyberloc_ros.bench.refinement_timing import run_timing_benchmark

        run_timing_benchmark(opts.out / "refinement_timing.json", quick=opts.quick)
    return 0


def _localization(name: str, opts: BenchOptions) -> int:
    from cyberloc_ros.bench.localization import run_synthetic_localization_benchmark

    run_synthetic_localization_benchmark(opts.out / "localization.json", data_dir=opts.data_dir,
                                         preset=opts.scene_preset)
    return 0


def _mapping(name: str, opts: BenchOptions) -> int:
    from cyberloc_ros.bench.mapping import run_mapping_benchmark

    run_mapping_benchmark(opts.out / "mapping.json", data_dir=opts.data_dir, quick=opts.quick,
                          map_preset=opts.map_preset)
    return 0


def _tracking(name: str, opts: BenchOptions) -> int:
    from cyberloc_ros.bench.tracking import run_tracking_benchmark

    _pair(opts, "the maps, and the query bag to track")
    if bool(opts.rates) != bool(opts.speeds):
        raise BenchUsageError("--rates and --speeds go together (every combination is rendered as a query)")
    run_tracking_benchmark(opts.out / "tracking.json", data_dir=opts.data_dir, preset=opts.scene_preset,
                           rates=opts.rates, speeds=opts.speeds, maps=list(opts.maps) or None, bag=opts.bag)
    return 0


def _faults(name: str, opts: BenchOptions) -> int:
    from cyberloc_ros.bench.faults import run_faults_benchmark

    rows = run_faults_benchmark(opts.out, opts.data_dir, quick=opts.quick, only=opts.only)
    return 0 if all(r.ok for r in rows) else 1


def _graph(name: str, opts: BenchOptions) -> int:
    from cyberloc_ros.bench.graph import run_graph_benchmark

    _pair(opts, "the maps, and the query bag to localize")
    if opts.maps:
        maps, bag, gt = list(opts.maps), opts.bag, opts.ground_truth
    else:
        from cyberloc_ros.bench.data import prepare_synthetic

        data = prepare_synthetic(opts.data_dir, opts.scene_preset)
        maps, bag, gt = data.maps, data.bags[data.query], data.ground_truth[data.query]
    assert bag is not None
    run_graph_benchmark(maps, bag, opts.out, rate=opts.rate, tracking=opts.tracking, batch=opts.batch,
                        ground_truth=gt)
    return 0


def _soak(name: str, opts: BenchOptions) -> int:
    from cyberloc_ros.bench.soak import SoakConfig, SoakError, run_soak_benchmark

    _pair(opts, "the maps, and the query bag to loop")
    try:
        cfg = SoakConfig(minutes=opts.minutes or (3.0 if opts.quick else 30.0),
                         block_minutes=opts.block_minutes or (1.0 if opts.quick else 5.0),
                         rates=tuple(opts.rates or (1.0, 2.0, 4.0)), record=opts.record)
    except SoakError as exc:
        raise BenchUsageError(str(exc)) from exc
    if opts.maps:
        maps, bag = list(opts.maps), opts.bag
    else:
        from cyberloc_ros.bench.data import prepare_synthetic

        data = prepare_synthetic(opts.data_dir, opts.scene, frame_rate_hz=opts.frame_rate)
        maps, bag = data.maps, data.bags[data.query]
    assert bag is not None
    result = run_soak_benchmark(maps, bag, opts.out, cfg)
    return 0 if result["passed"] else 1


def _peer(name: str, opts: BenchOptions) -> int:
    """Explicit bags (--references, --query), or the synthetic family --preset prepared in the data folder."""
    from cyberloc_ros.bagio import BagError
    from cyberloc_ros.bench.peer import PeerConfig, PeerError, run_peer_benchmark
    from cyberloc_ros.session import SessionError

    explicit = bool(opts.references or opts.query)
    if explicit and not (opts.references and opts.query):
        raise BenchUsageError("--references and --query go together (the reference bags with ground truth, and "
                              "the query bag)")
    if opts.graph_run and not opts.graph:
        raise BenchUsageError("--graph-run and --no-graph contradict each other; give one")
    if opts.bag:
        raise BenchUsageError("the peer's query bag is --query (--bag is the graph benchmark's)")
    extra: dict[str, object] = {}
    references: Sequence[Path]
    if explicit:
        if opts.preset:
            raise BenchUsageError("--preset names a synthetic family to prepare; with --references/--query leave "
                                  "it out")
        references, query, maps = list(opts.references), opts.query, list(opts.maps)
        ground_truth = opts.ground_truth
        if not (maps or opts.graph_run or not opts.graph):
            raise BenchUsageError("the graph's row needs --maps (built by `cyberloc map` from the --references "
                                  "bags) or --graph-run RUN_DIR; or pass --no-graph")
    else:
        from cyberloc_ros.bench.data import prepare_synthetic
        from cyberloc_ros.datasets.synth import PRESETS as SYNTH_PRESETS

        preset = opts.scene_preset
        if preset not in SYNTH_PRESETS:
            raise BenchUsageError(f"--preset {preset!r} is not a synthetic family; choose from "
                                  f"{', '.join(SYNTH_PRESETS)}")
        if opts.maps:
            raise BenchUsageError("--maps goes with --references/--query; a prepared --preset brings its own maps")
        data = prepare_synthetic(opts.data_dir, preset)
        references = [data.bags[n] for n in data.references]
        query, maps = data.bags[data.query], data.maps
        ground_truth = opts.ground_truth or data.ground_truth[data.query]  # a blind query's own ground-truth bag
        extra = {"preset": preset, "data": str(opts.data_dir)}
    assert query is not None
    try:
        config = PeerConfig(every=opts.every, max_frames=opts.max_frames)
        run_peer_benchmark(references, query, opts.out, ground_truth=ground_truth, maps=maps,
                           graph_run=opts.graph_run, graph=opts.graph, domain_id=opts.domain_id,
                           config=config, extra=extra)
    except (PeerError, BagError, SessionError) as exc:
        raise BenchUsageError(str(exc)) from exc
    return 0
