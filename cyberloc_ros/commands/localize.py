"""``cyberloc localize``: run the node graph on a replayed query bag and write poses.tum + report.json.

By default the five nodes run as separate processes (supervised: a crashed node is restarted,
see :mod:`cyberloc_ros.orchestrator`), the replay as a sixth; ``--single-process`` runs them all
in this process. The run waits until the graph is ready (every node subscribed, and every node's own
publishers matched to those subscriptions, from its /diagnostics: discovery alone lost the first
frames of some runs), replays, waits until every published frame is accounted for (or a stall
timeout), and shuts down cleanly. The localizer never reads the query's ground truth.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

__all__ = ["add_arguments", "node_environment", "run"]

# Topic -> subscribers that must exist before replay starts (the collector adds one on images).
READY_SUBSCRIPTIONS = {
    "/cam0/image_rect": 2, "/cam1/image_rect": 1, "/cyberloc/features": 1, "/cyberloc/retrieval": 1,
    "/cyberloc/correspondences": 1, "/cyberloc/candidates": 1, "/cyberloc/candidate_inliers": 1,
    "/cyberloc/selected": 1, "/cyberloc/selected_inliers": 1, "/cyberloc/tracks": 2, "/slam/odometry": 1,
    "/cyberloc/pose": 1, "/cyberloc/frame_done": 1,
}
# Tracking mode: the pnp node takes both images too, and retrieval + matcher take its keyframe requests.
READY_SUBSCRIPTIONS_TRACKING = READY_SUBSCRIPTIONS | {"/cam0/image_rect": 3, "/cam1/image_rect": 2,
                                                      "/slam/odometry": 2, "/cyberloc/keyframes": 2,
                                                      "/cyberloc/keyframe_candidates": 1,
                                                      "/cyberloc/keyframe_inliers": 1}
MALLOC_MMAP_THRESHOLD = 256 * 1024  # bytes; node processes (see node_environment)


def node_environment(base: Mapping[str, str]) -> dict[str, str]:
    """The environment of the node (and replay) processes: `base` plus defaults the user's own settings override.

    - ``MALLOC_MMAP_THRESHOLD_``: glibc raises its mmap threshold after freeing a large block, so later large
      numpy temporaries (the matcher's distance matrices) stay on the heap and RSS ratchets up in steps; a
      fixed threshold returns them to the OS at once.
    - ``OPENBLAS_NUM_THREADS=1``: the graph's processes share the cores, and OpenBLAS's worker threads spin
      while they wait for one (the retrieval node's VLAD took about three times as long with two, p50 over
      demo runs; README).
    """
    env = dict(base)
    env.setdefault("MALLOC_MMAP_THRESHOLD_", str(MALLOC_MMAP_THRESHOLD))
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    return env


REPLAYED_TOPICS = ("/cam0/image_rect", "/cam1/image_rect", "/cam0/camera_info", "/cam1/camera_info", "/slam/odometry")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the arguments of ``cyberloc localize``."""
    parser.add_argument("--maps", type=Path, nargs="+", required=True, metavar="MAP_DIR", help="reference maps")
    parser.add_argument("--bag", type=Path, required=True, metavar="QUERY_BAG", help="query bag to replay")
    parser.add_argument("--out", type=Path, required=True, metavar="RUN_DIR", help="run directory to write")
    parser.add_argument("--rate", type=float, default=0.0,
                        help="replay rate: 1.0 = recorded speed (a frame due while two frames are in the graph is "
                             "dropped at the replay and counted), 0 = as fast as the graph takes it with "
                             "back-pressure (default)")
    parser.add_argument("--every", type=int, default=1, metavar="N", help="localize every N-th image only")
    parser.add_argument("--loops", type=int, default=1, metavar="N",
                        help="replay the bag N times as one long drive, each loop's stamps shifted past the "
                             "previous one's (soak / overload tests; only loop 1 has ground truth)")
    parser.add_argument("--single-process", action="store_true", help="all nodes in this process")
    _add_keyframe_policy_arguments(parser)
    parser.add_argument("--keyframe-cameras", choices=("auto", "stereo", "cam0"), default="auto",
                        help="what keyframes extract and match: the stereo rig, or cam0 only (about half the "
                             "CPU, so at a real rate their results come back sooner); auto (default): cam0 at a "
                             "real rate, stereo at --rate 0 (matcher parameter keyframe_stereo)")
    parser.add_argument("--no-tracking", action="store_true",
                        help="localize every frame fully (retrieval, matching, PnP per frame; no map tracking)")
    parser.add_argument("--variant", default="PGBA", help="refinement variant (PGO, PGO_2D2D, PGO_2D3D, PGBA)")
    parser.add_argument("--ready-timeout", type=float, default=180.0, metavar="S",
                        help="give up if the graph is not ready after S seconds")
    parser.add_argument("--stall-timeout", type=float, default=60.0, metavar="S",
                        help="after the replay ends, stop when no frame finished for S seconds")
    parser.add_argument("--max-restarts", type=int, default=3, help="restarts per crashed node process")
    parser.add_argument("--domain-id", type=int, default=None, metavar="N",
                        help="ROS domain of the run's graph (default: $ROS_DOMAIN_ID if set, else a private one "
                             "so that simultaneous runs on this host never see each other's frames)")
    parser.add_argument("--sync-timeout", type=float, default=60.0, metavar="S",
                        help="how long a node waits for a frame's other inputs before processing it without them")


def _add_keyframe_policy_arguments(parser: argparse.ArgumentParser) -> None:
    """The keyframe policy's flags (TrackingConfig fields, pnp node parameters of the same names), each value
    checked by the dataclass when parsed."""
    from cyberloc_ros.tracking import TrackingConfig, TrackingError

    defaults = TrackingConfig()

    def checked(name: str, off_when_zero: bool) -> Any:
        def parse(text: str) -> float:
            try:
                value = float(text)
                TrackingConfig(**{name: None if off_when_zero and value == 0 else value})
            except (ValueError, TrackingError) as exc:
                raise argparse.ArgumentTypeError(str(exc)) from exc
            return value
        return parse

    parser.add_argument("--keyframe-max-interval", "--keyframe-interval", dest="keyframe_interval",
                        type=checked("keyframe_interval_s", False), default=defaults.keyframe_interval_s, metavar="S",
                        help="track every map between keyframes (frames localized fully) and make a keyframe at the "
                             "latest S seconds of stamps after the last one (default %(default)s; 0 = every frame a "
                             "keyframe); --keyframe-interval is the same flag")
    parser.add_argument("--keyframe-distance", type=checked("keyframe_distance_m", True),
                        default=defaults.keyframe_distance_m or 0.0, metavar="M",
                        help="a keyframe once the SLAM odometry has driven M metres since the last one, whatever the "
                             "frame rate and speed (default %(default)s; 0 = off)")
    parser.add_argument("--keyframe-rotation", type=checked("keyframe_rotation_deg", True),
                        default=defaults.keyframe_rotation_deg or 0.0, metavar="DEG",
                        help="a keyframe once the odometry has turned DEG degrees since the last one "
                             "(default %(default)s; 0 = off)")
    parser.add_argument("--keyframe-min-tracks", type=checked("keyframe_min_track_fraction", False),
                        default=defaults.keyframe_min_track_fraction, metavar="FRACTION",
                        help="a keyframe once the best map keeps fewer than FRACTION of the tracks its last keyframe "
                             "seeded (default %(default)s; 0 = off)")


def _params(args: argparse.Namespace) -> dict[str, dict[str, object]]:
    maps = [str(p.resolve()) for p in args.maps]
    # Stages run in order, so a frame's inputs arrive late only by the upstream processing time: the
    # synchronisers wait long (bounded by their capacity) instead of releasing frames incomplete.
    common: dict[str, object] = {"maps": maps, "use_sim_time": True, "sync_timeout_s": float(args.sync_timeout),
                                 "sync_capacity": 50, "tracking": _tracking(args)}
    if _tracking(args):
        common["keyframe_interval_s"] = float(args.keyframe_interval)
    return {"/**": common, "/cyberloc_refiner": {"variant": args.variant},
            "/cyberloc_matcher": {"keyframe_stereo": _keyframe_cameras(args) == "stereo"},
            # --rate 0: each keyframe's full result before the next frame (deterministic, as the batch pipeline)
            "/cyberloc_pnp": {"keyframe_wait": args.rate == 0, **_keyframe_policy(args),
                              # a held keyframe gives up well before the run's stall timeout
                              "keyframe_timeout_s": max(1.0, min(15.0, 0.5 * float(args.stall_timeout)))}}


def _keyframe_policy(args: argparse.Namespace) -> dict[str, float]:
    """The pnp node's keyframe policy parameters from the flags (a tracking run only)."""
    if not _tracking(args):
        return {}
    return {"keyframe_distance_m": float(args.keyframe_distance),
            "keyframe_rotation_deg": float(args.keyframe_rotation),
            "keyframe_min_track_fraction": float(args.keyframe_min_tracks)}


def _keyframe_cameras(args: argparse.Namespace) -> str:
    """stereo or cam0: --keyframe-cameras, auto resolved by the rate."""
    chosen = getattr(args, "keyframe_cameras", "auto")
    if chosen == "auto":
        return "stereo" if args.rate == 0 else "cam0"
    return chosen


def _tracking(args: argparse.Namespace) -> bool:
    return not getattr(args, "no_tracking", False)


def _ready_subscriptions(args: argparse.Namespace) -> dict[str, int]:
    return READY_SUBSCRIPTIONS_TRACKING if _tracking(args) else READY_SUBSCRIPTIONS


def _unmatched(ledger: Any, nodes: Sequence[str], ready: dict[str, int]) -> dict[str, Any]:
    """Per node: the topics of `ready` its publishers have not matched enough subscriptions of yet
    (``"no /diagnostics yet"`` for a node not heard from); {} when every publisher is matched."""
    out: dict[str, Any] = {}
    for n in nodes:
        m = ledger.node_matched.get(n)
        if m is None:
            out[n] = "no /diagnostics yet"
            continue
        short = {t: c for t, c in m.items() if t in ready and c < ready[t]}
        if short:
            out[n] = short
    return out


def _wait_ready(node: Any, graph: Any, timeout_s: float, ready: dict[str, int] | None = None, *,
                ledger: Any = None, nodes: Sequence[str] = (), match_timeout_s: float = 20.0) -> dict[str, int]:
    """Wait until every topic of `ready` has its subscribers in the graph and then, with a `ledger`,
    until each of `nodes` reports (``matched:<topic>`` on /diagnostics) that its own publishers have
    matched them: discovery by the collector does not mean the publishing node has matched yet, and
    a message published before the match is lost (the first frames of a run). A node that does not
    report within `match_timeout_s` only gets a warning (the run goes on as before)."""
    ready = READY_SUBSCRIPTIONS if ready is None else ready
    deadline = time.monotonic() + timeout_s
    while True:
        counts = {t: node.count_subscribers(t) for t in ready}
        missing = {t: c for t, c in counts.items() if c < ready[t]}
        if not missing:
            break
        if graph is not None:
            graph.supervise()
        if time.monotonic() > deadline:
            raise TimeoutError(f"graph not ready after {timeout_s:.0f} s; topics without subscribers: {missing}")
        time.sleep(0.2)
    if ledger is None or not nodes:
        return counts
    match_deadline = min(deadline, time.monotonic() + match_timeout_s)
    while (short := _unmatched(ledger, nodes, ready)):
        if graph is not None:
            graph.supervise()
        if time.monotonic() > match_deadline:
            print(f"warning: publishers not matched after {match_timeout_s:.0f} s ({short}); replaying anyway, "
                  "the first frames may be lost", file=sys.stderr, flush=True)
            break
        time.sleep(0.1)
    return counts


def run(args: argparse.Namespace) -> int:
    """Run the graph; exit 0 when every frame is accounted for, 1 when some were lost, 2 on bad input."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import MultiThreadedExecutor, SingleThreadedExecutor

    from cyberloc_ros.bagio import BagError, bag_summary
    from cyberloc_ros.evaluation import write_tum
    from cyberloc_ros.ledger import FrameLedger
    from cyberloc_ros.mapstore import MapError, MapStore, check_same_area
    from cyberloc_ros.nodes.collector import CollectorNode
    from cyberloc_ros.orchestrator import GRAPH_NODES, NodeProcess, ProcessGraph, RestartPolicy, write_params_file

    out: Path = args.out
    try:
        summary = bag_summary(args.bag)
        # full validation up front (checksums too): a truncated or corrupted map is an error here, with
        # its name, rather than a node that cannot start
        stores = [MapStore.open(p, verify_checksums=True) for p in args.maps]
        check_same_area(stores)
    except (BagError, MapError) as exc:
        print(f"cyberloc localize: error: {exc}", file=sys.stderr)
        return 2
    if args.keyframe_interval < 0:
        print(f"cyberloc localize: error: --keyframe-interval {args.keyframe_interval} must be >= 0", file=sys.stderr)
        return 2
    if args.loops < 1:
        print(f"cyberloc localize: error: --loops {args.loops} must be >= 1 (1 plays the bag once)", file=sys.stderr)
        return 2
    bag_topics = {t.name for t in summary.topics}
    if "/cam0/image_rect" not in bag_topics:
        print(f"cyberloc localize: error: bag {args.bag} has no /cam0/image_rect", file=sys.stderr)
        return 2
    anchor = stores[0].anchor
    (out / "logs").mkdir(parents=True, exist_ok=True)
    params = write_params_file(out / "params.yaml", _params(args))
    domain = _domain_id(args.domain_id)
    os.environ["ROS_DOMAIN_ID"] = str(domain)  # this process's context and every child use it
    env = node_environment(os.environ)

    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain)
    ledger = FrameLedger()
    collector = CollectorNode(ledger, context=ctx)
    nodes_inproc: list[Any] = []
    graph = None
    replay_proc = None
    t_start = time.monotonic()
    executor: Any = None
    spin: threading.Thread | None = None
    rss = RssMonitor()
    try:
        if args.single_process:
            from rclpy.parameter import Parameter

            from cyberloc_ros.nodes.consensus import ConsensusNode
            from cyberloc_ros.nodes.matcher import MatcherNode
            from cyberloc_ros.nodes.pnp import PnPNode
            from cyberloc_ros.nodes.refiner import RefinerNode
            from cyberloc_ros.nodes.retrieval import RetrievalNode

            node_params = _params(args)

            def overrides(node_name: str) -> list[Parameter]:  # as the params file gives each process
                merged = {**node_params["/**"], **node_params.get(f"/{node_name}", {})}
                return [Parameter(k, value=v) for k, v in merged.items()]

            nodes_inproc = [cls(context=ctx, parameter_overrides=overrides(name)) for cls, name in (
                (RetrievalNode, "cyberloc_retrieval"), (MatcherNode, "cyberloc_matcher"), (PnPNode, "cyberloc_pnp"),
                (ConsensusNode, "cyberloc_consensus"), (RefinerNode, "cyberloc_refiner"))]
            executor = MultiThreadedExecutor(num_threads=4, context=ctx)
            for n in nodes_inproc:
                executor.add_node(n)
        else:
            procs = [NodeProcess(name=name, module=module, env=env, log_path=out / "logs" / f"{name}.log",
                                 argv=["--ros-args", "--params-file", str(params), "-r", f"__node:=cyberloc_{name}"])
                     for name, module in GRAPH_NODES]
            graph = ProcessGraph(procs, RestartPolicy(max_restarts=args.max_restarts))
            graph.start()
            executor = SingleThreadedExecutor(context=ctx)
        executor.add_node(collector)
        spin = threading.Thread(target=executor.spin, daemon=True)
        spin.start()
        ready_subs = _ready_subscriptions(args)
        ready = _wait_ready(collector, graph, args.ready_timeout, ready_subs, ledger=ledger,
                            nodes=[f"cyberloc_{name}" for name, _ in GRAPH_NODES])
        t_ready = time.monotonic()
        print(f"graph ready in {t_ready - t_start:.1f} s ({len(ready)} topics subscribed); replaying {args.bag}",
              flush=True)
        # --every N: the replay publishes every N-th frame's images (odometry untouched), so no node sees the rest.
        # Only what the localizer consumes is replayed (never the query's ground truth), and the replay
        # starts once each of those topics has matched its subscribers, so no frame is lost at the start.
        replay_cmd = [sys.executable, "-m", "cyberloc_ros.nodes.replay", "--bag", str(args.bag), "--rate",
                      str(args.rate), "--summary", str(out / "replay.json"), "--every", str(args.every),
                      "--loops", str(args.loops),
                      "--topics", *[t for t in REPLAYED_TOPICS if t in bag_topics],
                      "--wait-for-subscribers", "--wait-timeout", "30",
                      # every subscriber of a replayed topic, the collector's included, must have matched
                      "--min-subscribers", *[f"{t}={ready_subs.get(t, 1)}" for t in REPLAYED_TOPICS
                                             if t in bag_topics]]
        replay_cmd += ["--ack-topic", "/cyberloc/frame_done", "--max-in-flight", "2"]
        if args.rate > 0:
            # Real time: a frame due while two are in the graph is dropped at the source (all its topics).
            replay_cmd += ["--drop-when-busy"]
        with (out / "logs" / "replay.log").open("w") as log:
            replay_proc = subprocess.Popen(replay_cmd, env=env, stdout=log, stderr=log)
            while replay_proc.poll() is None:
                if graph is not None:
                    graph.supervise()
                rss.sample(graph, replay_proc.pid)
                time.sleep(0.25)
        replay = json.loads((out / "replay.json").read_text()) if (out / "replay.json").is_file() else {}
        published = int(replay.get("published", {}).get("/cam0/image_rect", 0))
        expected = published
        last_progress, last_finished = time.monotonic(), -1
        while ledger.finished + len(ledger.rejected) < expected:
            if ledger.finished != last_finished:
                last_finished, last_progress = ledger.finished, time.monotonic()
            if time.monotonic() - last_progress > args.stall_timeout:
                break
            if graph is not None:
                graph.supervise()
            rss.sample(graph, None)
            time.sleep(0.25)
        t_end = time.monotonic()
    except TimeoutError as exc:
        print(f"cyberloc localize: error: {exc} (logs in {out / 'logs'})", file=sys.stderr)
        return 2
    finally:
        if replay_proc is not None and replay_proc.poll() is None:
            replay_proc.terminate()
        if graph is not None:
            graph.stop()
        # Stop spinning before destroying nodes: destroying a node that another thread still spins
        # crashes the process (SIGSEGV at exit in single-process mode).
        if executor is not None:
            executor.shutdown(timeout_sec=5.0)
        if spin is not None:
            spin.join(timeout=5.0)
        for n in nodes_inproc:
            n.destroy_node()
        collector.destroy_node()
        rclpy.try_shutdown(context=ctx)

    poses = ledger.poses()
    write_tum(out / "poses.tum", poses)
    rep = ledger.summary(frames_published=expected)
    rep.update({
        "mode": "single-process" if args.single_process else "multi-process",
        "bag": str(args.bag), "maps": [str(p) for p in args.maps], "rate": args.rate, "every": args.every,
        "loops": args.loops,
        "tracking": ({"keyframe_interval_s": args.keyframe_interval, "keyframe_wait": args.rate == 0,
                      "keyframe_cameras": _keyframe_cameras(args), **_keyframe_policy(args)}
                     if _tracking(args) else None),
        "ecef_from_map": anchor.ecef_from_map.tolist(), "geodetic_anchor": anchor.to_dict(),
        "graph_ready_s": t_ready - t_start, "run_s": t_end - t_ready,
        "frames_dropped": int(replay.get("frames_dropped", 0)), "replay": replay, "peak_rss_mb": rss.peak,
        "rss_total_mb_series": rss.series, "rss_mb_series_by_process": rss.by_process,
        "restarts": graph.events if graph is not None else [], "domain_id": domain,
        "restart_policy": ({"max_restarts": graph.policy.max_restarts, "backoff_s": graph.policy.backoff_s}
                           if graph is not None else None),
        "reads_query_ground_truth": False,
    })
    (out / "report.json").write_text(json.dumps(rep, indent=1))
    lost = rep["frames_lost"]
    print(f"{rep['frames_localized']}/{expected} frames localized, {rep['frames_failed']} failed, {lost} lost; "
          f"latency p50 {rep['latency_s']['p50']} s p95 {rep['latency_s']['p95']} s; wrote {out}")
    return 0 if lost == 0 else 1


def _domain_id(requested: int | None) -> int:
    """The run's ROS domain: `requested`, else $ROS_DOMAIN_ID, else a private one from this process id.

    A run is a closed graph (replay, nodes, collector): on the default domain two runs on one host
    would exchange frames, and each would count (and localize) the other's.
    """
    if requested is None and os.environ.get("ROS_DOMAIN_ID", "").strip().isdigit():
        requested = int(os.environ["ROS_DOMAIN_ID"])
    if requested is None:
        requested = 1 + os.getpid() % 99  # the tests use 100..199 (test/conftest.py)
    if not 0 <= requested <= 232:
        raise SystemExit(f"cyberloc localize: error: --domain-id {requested} must be in 0..232")
    return requested


class RssMonitor:
    """Peak RSS per process and the graph's RSS once a second, in total and per process (flat = no leak)."""

    def __init__(self, period_s: float = 1.0) -> None:
        self.peak: dict[str, float] = {}
        self.series: list[tuple[float, float]] = []  # (seconds since the first sample, total MiB)
        self.by_process: dict[str, list[tuple[float, float]]] = {}  # process -> (seconds, MiB), same instants
        self._period_s = period_s
        self._t0: float | None = None

    def sample(self, graph: Any, replay_pid: int | None) -> None:
        """Read every live process's RSS now."""
        import psutil

        pids = {"orchestrator": os.getpid()}
        if graph is not None:
            pids.update({n.name: n.proc.pid for n in graph.nodes if n.alive})
        if replay_pid is not None:
            pids["replay"] = replay_pid
        total = 0.0
        now_mb: dict[str, float] = {}
        for name, pid in pids.items():
            try:
                mb = psutil.Process(pid).memory_info().rss / 2**20
            except psutil.Error:
                continue
            total += mb
            now_mb[name] = round(mb, 1)
            self.peak[name] = max(self.peak.get(name, 0.0), round(mb, 1))
        self.peak["total"] = max(self.peak.get("total", 0.0), round(total, 1))
        now = time.monotonic()
        if self._t0 is None:
            self._t0 = now
        if not self.series or now - self._t0 - self.series[-1][0] >= self._period_s:
            t = round(now - self._t0, 2)
            self.series.append((t, round(total, 1)))
            for name, mb in now_mb.items():
                self.by_process.setdefault(name, []).append((t, mb))
