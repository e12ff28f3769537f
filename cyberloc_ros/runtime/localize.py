"""One localization run: the node graph on a replayed query bag, supervised, accounted for, recorded.

:func:`run_localization` is what ``cyberloc localize`` and ``cyberloc demo`` call. By default the
five nodes run as separate processes (supervised: a crashed node is restarted, see
:mod:`cyberloc_ros.orchestrator`), the replay as a sixth; ``single_process`` runs them all in this
process. The run waits until the graph is ready (:mod:`cyberloc_ros.runtime.readiness`), replays,
waits until every published frame is accounted for (or a stall timeout), and shuts down cleanly.
This process also hosts the collector (the frame ledger) and, unless disabled, the recorder (the
run's MCAP recording). The localizer never reads the query's ground truth; the recording gets a
copy of it after the graph has stopped.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping

import numpy as np

from cyberloc_ros.bagio import ANCHOR_KEY, BagError, bag_summary
from cyberloc_ros.recording import (
    IMAGE_TOPIC,
    RECORDED_TOPICS,
    RECORDING_KEY,
    RecordedTopic,
    RecordingError,
    RunRecorder,
    prepare_recording_path,
)
from cyberloc_ros.runtime.domain import DomainChoice, DomainError, choose_domain
from cyberloc_ros.runtime.readiness import (
    READY_SUBSCRIPTIONS,
    READY_SUBSCRIPTIONS_TRACKING,
    unmatched_publishers,
    wait_ready,
)
from cyberloc_ros.tables import (
    FRAME_DONE,
    GROUND_TRUTH,
    IMAGE0,
    IMAGE_TOPICS,
    INFO_TOPICS,
    ODOMETRY,
    POSE,
    REPLAY_RELEASE,
)

__all__ = ["KEYFRAME_CAMERAS", "OUTPUT_TOPICS", "REPLAYED_TOPICS", "LocalizeConfig",
           "LocalizeError", "LocalizeResult", "RunProgress", "format_start_banner", "node_params",
           "ready_subscriptions", "run_localization"]

REPLAYED_TOPICS = (*IMAGE_TOPICS, *INFO_TOPICS, ODOMETRY)
KEYFRAME_CAMERAS = ("auto", "stereo", "cam0")
# What the graph publishes for a user's stack: (topic and type from the recording's table, what it carries).
OUTPUT_TOPICS: tuple[tuple[RecordedTopic, str], ...] = tuple(zip(RECORDED_TOPICS, (
    "each localized frame's pose: frame_id map, stamp = its image's, body cam0 (refiner parameter body_frame); "
    "covariance 6x6 row-major over x y z (m) and rotations about the map's x y z (rad)",
    "the same pose as nav_msgs/Odometry (child_frame_id = the body frame; twist zero)",
    "every pose published so far (map frame)",
    "one per finished frame: stamp = its image's, frame_id 'ok' or 'no_pose: <reason>'",
    "every node's counters, stage times and last error, once a second",
)))


class LocalizeError(ValueError):
    """A run that cannot start or did not become ready: the message names the input or the cause and the fix."""


# At most this long after the last frame the run waits for every node's next /diagnostics (published once a
# second), so the report's counters are complete.
DIAGNOSTICS_SETTLE_S = 2.5


@dataclass(frozen=True, kw_only=True)
class LocalizeConfig:
    """Everything one run takes (``cyberloc localize``'s flags, one field each)."""

    maps: tuple[Path, ...]
    bag: Path
    out: Path
    rate: float = 0.0  # 1.0 = the recorded speed (frames due while two are in the graph are dropped), 0 = paced
    every: int = 1
    loops: int = 1
    single_process: bool = False
    # The keyframe policy (TrackingConfig's fields of the same names, checked there; 0 turns the distance,
    # rotation and track-share triggers off): a keyframe per metres driven or degrees turned, seconds a bound.
    keyframe_interval_s: float = 1.0
    keyframe_distance_m: float = 8.0
    keyframe_rotation_deg: float = 10.0
    keyframe_min_track_fraction: float = 0.0
    keyframe_cameras: str = "auto"  # "auto": cam0 at a real rate, stereo at rate 0
    tracking: bool = True
    variant: str = "PGBA"
    ready_timeout_s: float = 180.0
    stall_timeout_s: float = 60.0
    max_restarts: int = 3
    domain_id: int | None = None  # None: $ROS_DOMAIN_ID, else 0
    isolated: bool = False  # a private domain reserved on this host instead
    sync_timeout_s: float = 60.0
    record: bool = True
    record_path: Path | None = None  # None: out / "recording"
    record_images: bool = False
    # Extra ROS parameters per node name ("/**" for all, "/cyberloc_<node>" for one), over the run's own.
    node_parameters: Mapping[str, Mapping[str, object]] = field(default_factory=dict)
    progress_period_s: float = 1.0

    @property
    def resolved_keyframe_cameras(self) -> str:
        """stereo or cam0: `keyframe_cameras` with auto resolved by the rate."""
        if self.keyframe_cameras == "auto":
            return "stereo" if self.rate == 0 else "cam0"
        return self.keyframe_cameras

    @property
    def recording(self) -> Path | None:
        """Where the recording goes (None without one)."""
        if not self.record:
            return None
        return self.record_path if self.record_path is not None else self.out / "recording"


@dataclass(frozen=True, kw_only=True)
class RunProgress:
    """What the run reports while it goes (about once per `progress_period_s`)."""

    phase: str  # "ready" (the replay starts), "replaying", "draining" (the replay is done), "done"
    elapsed_s: float  # since the replay started
    frames_received: int
    frames_finished: int
    frames_localized: int
    poses_per_s: float | None  # over the last few seconds
    # poses published since the previous report, oldest first: (stamp_ns, map_from_body)
    new_poses: tuple[tuple[int, np.ndarray], ...] = ()


@dataclass(frozen=True, kw_only=True)
class LocalizeResult:
    """The outcome: exit code (0 every frame accounted for, 1 some lost), report.json's content, paths."""

    exit_code: int
    report: dict[str, Any]
    run_dir: Path
    recording: Path | None


def keyframe_policy(config: LocalizeConfig) -> dict[str, float]:
    """The pnp node's keyframe policy parameters of a tracking run ({} without tracking)."""
    if not config.tracking:
        return {}
    return {"keyframe_distance_m": float(config.keyframe_distance_m),
            "keyframe_rotation_deg": float(config.keyframe_rotation_deg),
            "keyframe_min_track_fraction": float(config.keyframe_min_track_fraction)}


def node_params(config: LocalizeConfig) -> dict[str, dict[str, object]]:
    """The nodes' ROS parameters: {node name or '/**': {parameter: value}} (the params file of the run)."""
    maps = [str(Path(p).resolve()) for p in config.maps]
    # Stages run in order, so a frame's inputs arrive late only by the upstream processing time: the
    # synchronisers wait long (bounded by their capacity) instead of releasing frames incomplete.
    common: dict[str, object] = {"maps": maps, "use_sim_time": True, "sync_timeout_s": float(config.sync_timeout_s),
                                 "sync_capacity": 50, "tracking": config.tracking}
    if config.tracking:
        common["keyframe_interval_s"] = float(config.keyframe_interval_s)
    params: dict[str, dict[str, object]] = {
        "/**": common, "/cyberloc_refiner": {"variant": config.variant},
        "/cyberloc_matcher": {"keyframe_stereo": config.resolved_keyframe_cameras == "stereo"},
        # rate 0: each keyframe's full result before the next frame (deterministic, as the batch pipeline)
        "/cyberloc_pnp": {"keyframe_wait": config.rate == 0, **keyframe_policy(config),
                          # a held keyframe gives up well before the run's stall timeout
                          "keyframe_timeout_s": max(1.0, min(15.0, 0.5 * float(config.stall_timeout_s)))}}
    for node, extra in config.node_parameters.items():
        params.setdefault(node, {}).update(extra)
    return params


def ready_subscriptions(config: LocalizeConfig) -> dict[str, int]:
    """Topic -> subscribers the graph must have before the replay: the nodes', the collector's, the recorder's."""
    ready = dict(READY_SUBSCRIPTIONS_TRACKING if config.tracking else READY_SUBSCRIPTIONS)
    if config.recording is not None:
        for topic in _recorded_topics(config):
            ready[topic.name] = ready.get(topic.name, 0) + 1
    return ready


def _recorded_topics(config: LocalizeConfig) -> tuple[RecordedTopic, ...]:
    return RECORDED_TOPICS + ((IMAGE_TOPIC,) if config.record_images else ())


def _qos_text(topic: RecordedTopic) -> str:
    return f"{'RELIABLE' if topic.reliable else 'BEST_EFFORT'}, VOLATILE, KEEP_LAST {topic.depth}"


def format_start_banner(domain: DomainChoice, *, recording: Path | None = None,
                        environ: Mapping[str, str] | None = None) -> str:
    """What a run prints at its start: its ROS domain, the DDS transport, the output topics with their types and
    QoS, how to subscribe to them, and where the recording goes."""
    from cyberloc_ros.dds import NETWORK_OPT_OUT_ENV, PROFILE_ENV

    env = os.environ if environ is None else environ
    why = {"--domain-id": "from --domain-id", "$ROS_DOMAIN_ID": "from $ROS_DOMAIN_ID",
           "default": "$ROS_DOMAIN_ID is unset: the ROS 2 default",
           "--isolated": "private (--isolated): reserved for this run on this host"}[domain.source]
    lines = [f"ROS domain {domain.domain_id} ({why})"]
    profile = env.get(PROFILE_ENV)
    network = env.get(NETWORK_OPT_OUT_ENV, "") not in ("", "0")
    if network:
        lines.append(f"DDS: the default transports ({NETWORK_OPT_OUT_ENV}=1): any ROS 2 node of domain "
                     f"{domain.domain_id} on the network sees the graph")
        prefix = f"ROS_DOMAIN_ID={domain.domain_id}"
    else:
        lines.append(f"DDS: Fast DDS profile {profile} (shared memory only): subscribers run on this host with "
                     f"{PROFILE_ENV} set to it; a node on the default profile does not discover the graph")
        prefix = f"ROS_DOMAIN_ID={domain.domain_id} {PROFILE_ENV}={profile}"
    lines.append("outputs:")
    width = max(len(t.name) for t, _ in OUTPUT_TOPICS)
    twidth = max(len(t.msgtype) for t, _ in OUTPUT_TOPICS)
    for topic, what in OUTPUT_TOPICS:
        lines.append(f"  {topic.name:<{width}}  {topic.msgtype:<{twidth}}  {_qos_text(topic)}")
        lines.append(f"  {'':<{width}}  {what}")
    lines.append(f"subscribe: {prefix} ros2 topic echo {POSE} geometry_msgs/msg/PoseWithCovarianceStamped")
    if recording is not None:
        lines.append(f"recording: {recording} (ros2 bag play {recording}; Foxglove opens "
                     f"{recording / (recording.name + '.mcap')})")
    return "\n".join(lines)


def _validate(config: LocalizeConfig) -> tuple[Any, list[Any], set[str], dict[str, str]]:
    """The bag summary, the opened maps, the bag's topics and their types; LocalizeError on bad input."""
    from cyberloc_ros.mapstore import MapError, MapStore, check_same_area
    from cyberloc_ros.tracking import TrackingConfig, TrackingError, with_keyframe_policy

    if config.keyframe_interval_s < 0:
        raise LocalizeError(f"--keyframe-interval {config.keyframe_interval_s} must be >= 0")
    try:
        with_keyframe_policy(TrackingConfig(), {"keyframe_interval_s": config.keyframe_interval_s,
                                                **keyframe_policy(config)})
    except TrackingError as exc:
        raise LocalizeError(f"keyframe policy: {exc}") from exc
    if config.loops < 1:
        raise LocalizeError(f"--loops {config.loops} must be >= 1 (1 plays the bag once)")
    if config.every < 1:
        raise LocalizeError(f"--every {config.every} must be >= 1 (1 localizes every frame)")
    if config.rate < 0:
        raise LocalizeError(f"--rate {config.rate} must be >= 0 (1 = the recorded speed, 0 = paced by the graph)")
    if config.keyframe_cameras not in KEYFRAME_CAMERAS:
        raise LocalizeError(f"keyframe cameras {config.keyframe_cameras!r}: choose one of "
                            f"{', '.join(KEYFRAME_CAMERAS)}")
    if not config.maps:
        raise LocalizeError("no maps given; pass --maps MAP_DIR [MAP_DIR ...] (built with `cyberloc map`)")
    try:
        summary = bag_summary(config.bag)
        # full validation up front (checksums too): a truncated or corrupted map is an error here, with
        # its name, rather than a node that cannot start
        stores = [MapStore.open(p, verify_checksums=True) for p in config.maps]
        check_same_area(stores)
    except (BagError, MapError) as exc:
        raise LocalizeError(str(exc)) from exc
    types = {t.name: t.msgtype for t in summary.topics}
    if IMAGE0 not in types:
        raise LocalizeError(f"bag {config.bag} has no {IMAGE0}")
    if config.recording is not None:
        try:
            prepare_recording_path(config.recording, inputs=[config.bag, *config.maps])
        except RecordingError as exc:
            raise LocalizeError(str(exc)) from exc
    return summary, stores, set(types), types


def run_localization(config: LocalizeConfig, *, progress: Callable[[RunProgress], None] | None = None,
                     echo: Callable[[str], None] | None = print) -> LocalizeResult:
    """Run the graph on the query bag; write poses.tum, report.json (and the recording) into ``config.out``.

    `progress` is called about once per ``config.progress_period_s`` while the replay runs and once at the
    end; `echo` gets the lines a user reads (the start banner, readiness, the summary). LocalizeError on bad
    input (before anything starts) or when the graph does not become ready. SIGTERM ends the run as Ctrl-C
    does (KeyboardInterrupt, after the node processes are stopped).
    """
    with _sigterm_as_interrupt():
        return _run_localization(config, progress, echo)


@contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """SIGTERM (a service manager, `kill`, a CI timeout) ends the run as Ctrl-C does, through the clean-up that
    stops the node processes and closes the recording; Python's default would exit without it. Main thread only
    (where signal handlers can be set); elsewhere the caller's handling stands."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt(f"signal {signum}")

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _run_localization(config: LocalizeConfig, progress: Callable[[RunProgress], None] | None,
                      echo: Callable[[str], None] | None) -> LocalizeResult:
    from cyberloc_ros.evaluation import write_tum
    from cyberloc_ros.orchestrator import PARENT_PID_ENV, write_params_file
    from cyberloc_ros.runtime.resources import node_environment

    say = echo or (lambda _: None)
    try:  # first: a bad domain request must not cost the previous recording (replaced in _validate)
        domain = choose_domain(config.domain_id, isolated=config.isolated)
    except DomainError as exc:
        raise LocalizeError(str(exc)) from exc
    recorder: RunRecorder | None = None
    out = config.out
    with domain:
        summary, stores, bag_topics, bag_types = _validate(config)
        anchor = stores[0].anchor
        (out / "logs").mkdir(parents=True, exist_ok=True)
        params = write_params_file(out / "params.yaml", node_params(config))
        if config.recording is not None:
            run_info = {"bag": str(config.bag), "maps": [str(p) for p in config.maps], "rate": config.rate,
                        "every": config.every, "loops": config.loops, "domain_id": domain.domain_id,
                        "run_dir": str(out), "started_unix_s": round(time.time(), 3)}
            try:
                recorder = RunRecorder(config.recording, _recorded_topics(config), start_ns=summary.start_ns,
                                       custom_data={ANCHOR_KEY: json.dumps(anchor.to_dict()),
                                                    RECORDING_KEY: json.dumps(run_info)})
            except RecordingError as exc:
                raise LocalizeError(str(exc)) from exc
        env = node_environment(os.environ)
        env["ROS_DOMAIN_ID"] = str(domain.domain_id)  # the node and replay processes join the run's domain
        env[PARENT_PID_ENV] = str(os.getpid())  # they stop when this process is gone
        say(format_start_banner(domain, recording=config.recording))
        try:
            report = _run_graph(config, domain, params, env, bag_topics, recorder, progress, say)
        except BaseException:
            if recorder is not None:
                recorder.close()
            raise
    recording_summary = None
    if recorder is not None:
        gt_copied = 0
        if GROUND_TRUTH in bag_topics:  # after the graph has stopped: it never saw these
            gt_copied = recorder.copy_from_bag(config.bag, RecordedTopic(name=GROUND_TRUTH,
                                                                         msgtype=bag_types[GROUND_TRUTH]))
        recording_summary = {**recorder.close(), "ground_truth_copied": gt_copied,
                             "images": config.record_images}
        if recording_summary["error"]:
            say(f"warning: {recording_summary['error']}")
    poses = report.pop("_poses")
    write_tum(out / "poses.tum", poses)
    report.update({
        "ecef_from_map": anchor.ecef_from_map.tolist(), "geodetic_anchor": anchor.to_dict(),
        "domain": {"id": domain.domain_id, "source": domain.source}, "recording": recording_summary,
    })
    (out / "report.json").write_text(json.dumps(report, indent=1))
    lost = report["frames_lost"]
    expected = report["frames_published"]
    say(f"{report['frames_localized']}/{expected} frames localized, {report['frames_failed']} failed, {lost} lost; "
        f"latency p50 {report['latency_s']['p50']} s p95 {report['latency_s']['p95']} s; wrote {out}")
    return LocalizeResult(exit_code=0 if lost == 0 else 1, report=report, run_dir=out, recording=config.recording)


class _Progress:
    """Turns the ledger into RunProgress reports at most once per period (poses/s over a sliding window)."""

    def __init__(self, ledger: Any, callback: Callable[[RunProgress], None] | None, period_s: float,
                 window_s: float = 5.0) -> None:
        self._ledger = ledger
        self._callback = callback
        self._period_s = period_s
        self._window_s = window_s
        self._t0: float | None = None
        self._last_report = -float("inf")
        self._last_pose_wall = -float("inf")
        self.phase = "ready"

    def start(self) -> None:
        """The replay starts now."""
        self._t0 = time.monotonic()
        self.report(force=True)
        self.phase = "replaying"

    def report(self, *, force: bool = False) -> None:
        """Report now if a period has passed since the last report (or `force`)."""
        now = time.monotonic()
        if self._callback is None or (not force and now - self._last_report < self._period_s):
            return
        self._last_report = now
        entries = list(self._ledger.entries.values())  # one C-level copy: the spin thread keeps adding
        posed = sorted((e.pose_wall_s, e.stamp_ns, e.map_from_cam0) for e in entries
                       if e.pose_wall_s is not None and e.map_from_cam0 is not None)
        new = tuple((stamp, pose) for wall, stamp, pose in posed if wall > self._last_pose_wall)
        if posed:
            self._last_pose_wall = posed[-1][0]
        t0 = self._t0 if self._t0 is not None else now
        if self.phase == "done":  # the whole run's rate: the graph has stopped, a recent window would be empty
            span = (posed[-1][0] - t0) if posed else 0.0
            rate = len(posed) / span if span > 0.5 else None
        else:
            recent = [wall for wall, _, _ in posed if wall >= now - self._window_s]
            span = min(self._window_s, now - t0)
            rate = len(recent) / span if span > 0.5 else None
        self._callback(RunProgress(
            phase=self.phase, elapsed_s=now - t0,
            frames_received=sum(1 for e in entries if e.image_wall_s is not None),
            frames_finished=sum(1 for e in entries if e.done_wall_s is not None or e.pose_wall_s is not None),
            frames_localized=len(posed), poses_per_s=rate, new_poses=new))


def _run_graph(config: LocalizeConfig, domain: DomainChoice, params: Path, env: dict[str, str], bag_topics: set[str],
               recorder: Any, progress: Callable[[RunProgress], None] | None,
               say: Callable[[str], None]) -> dict[str, Any]:
    """Start the graph, wait until ready, replay, drain, stop; the report (its ``_poses``: the ledger's poses)."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import MultiThreadedExecutor, SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Header

    from cyberloc_ros.ledger import FrameLedger
    from cyberloc_ros.nodes.collector import CollectorNode
    from cyberloc_ros.orchestrator import GRAPH_NODES, NodeProcess, ProcessGraph, RestartPolicy, RestartWatch
    from cyberloc_ros.runtime.resources import RssMonitor
    from msg_bridges import make_header

    out = config.out
    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain.domain_id)
    ledger = FrameLedger()
    collector = CollectorNode(ledger, context=ctx)
    extra_nodes: list[Any] = []
    if recorder is not None:
        from cyberloc_ros.nodes.recorder import RecorderNode

        extra_nodes.append(RecorderNode(recorder, _recorded_topics(config), context=ctx))
    nodes_inproc: list[Any] = []
    graph = None
    replay_proc = None
    t_start = time.monotonic()
    executor: Any = None
    spin: threading.Thread | None = None
    rss = RssMonitor()
    report_progress = _Progress(ledger, progress, config.progress_period_s)

    ready_subs = ready_subscriptions(config)
    watch = RestartWatch()
    release_pub = collector.create_publisher(Header, REPLAY_RELEASE, QoSProfile(
        depth=10, reliability=ReliabilityPolicy.RELIABLE))

    def restarted_node_ready(node: str) -> bool:
        """Its publishers matched the graph's subscribers, and each of its subscriptions matched a publisher
        (where the graph has one: the orchestrator's view still counts the dead process's endpoints)."""
        if unmatched_publishers(ledger, [node], ready_subs):
            return False
        subscribed = ledger.node_subscribed.get(node)
        if subscribed is None:
            return False
        return all(n > 0 or collector.count_publishers(topic) == 0 for topic, n in subscribed.items())

    def tick(replay_pid: int | None) -> None:
        if graph is None:
            rss.sample(graph, replay_pid)
            report_progress.report()
            return
        for name in graph.supervise():
            node = f"cyberloc_{name}"
            watch.restarted(node, (ledger.node_counters.get(node) or {}).get("pid"))
        # A restarted node is back (new pid, its publishers and its inputs matched): the frames lost in the dead
        # process will never be acknowledged, so the replay is told to stop waiting for them.
        for node in watch.back(ledger.node_counters, restarted_node_ready):
            newest = max(list(ledger.entries), default=None)
            if newest is not None:
                release_pub.publish(make_header(newest, ""))
            graph.events.append({"node": node.removeprefix("cyberloc_"), "event": "back", "t": time.time(),
                                 "released_up_to_ns": newest})
        rss.sample(graph, replay_pid)
        report_progress.report()

    try:
        if config.single_process:
            from rclpy.parameter import Parameter

            from cyberloc_ros.nodes.consensus import ConsensusNode
            from cyberloc_ros.nodes.matcher import MatcherNode
            from cyberloc_ros.nodes.pnp import PnPNode
            from cyberloc_ros.nodes.refiner import RefinerNode
            from cyberloc_ros.nodes.retrieval import RetrievalNode

            per_node = node_params(config)

            def overrides(node_name: str) -> list[Parameter]:  # as the params file gives each process
                merged = {**per_node["/**"], **per_node.get(f"/{node_name}", {})}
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
            graph = ProcessGraph(procs, RestartPolicy(max_restarts=config.max_restarts))
            graph.start()
            executor = SingleThreadedExecutor(context=ctx)
        executor.add_node(collector)
        for n in extra_nodes:
            executor.add_node(n)
        spin = threading.Thread(target=executor.spin, daemon=True)
        spin.start()
        try:
            ready = wait_ready(collector, graph, config.ready_timeout_s, ready_subs, ledger=ledger,
                               nodes=[f"cyberloc_{name}" for name, _ in GRAPH_NODES])
        except TimeoutError as exc:
            raise LocalizeError(f"{exc} (logs in {out / 'logs'})") from exc
        t_ready = time.monotonic()
        say(f"graph ready in {t_ready - t_start:.1f} s ({len(ready)} topics subscribed); replaying {config.bag}")
        # every N: the replay publishes every N-th frame's images (odometry untouched), so no node sees the rest.
        # Only what the localizer consumes is replayed (never the query's ground truth), and the replay
        # starts once each of those topics has matched its subscribers, so no frame is lost at the start.
        replay_cmd = [sys.executable, "-m", "cyberloc_ros.nodes.replay", "--bag", str(config.bag), "--rate",
                      str(config.rate), "--summary", str(out / "replay.json"), "--every", str(config.every),
                      "--loops", str(config.loops),
                      "--topics", *[t for t in REPLAYED_TOPICS if t in bag_topics],
                      "--wait-for-subscribers", "--wait-timeout", "30",
                      # every subscriber of a replayed topic, the collector's included, must have matched
                      "--min-subscribers", *[f"{t}={ready_subs.get(t, 1)}" for t in REPLAYED_TOPICS
                                             if t in bag_topics]]
        replay_cmd += ["--ack-topic", FRAME_DONE, "--max-in-flight", "2", "--release-topic", REPLAY_RELEASE]
        if config.rate > 0:
            # Real time: a frame due while two are in the graph is dropped at the source (all its topics).
            replay_cmd += ["--drop-when-busy"]
        report_progress.start()
        with (out / "logs" / "replay.log").open("w") as log:
            replay_proc = subprocess.Popen(replay_cmd, env=env, stdout=log, stderr=log)
            while replay_proc.poll() is None:
                tick(replay_proc.pid)
                time.sleep(0.25)
        replay = json.loads((out / "replay.json").read_text()) if (out / "replay.json").is_file() else {}
        expected = int(replay.get("published", {}).get(IMAGE0, 0))
        report_progress.phase = "draining"
        last_progress, last_finished = time.monotonic(), -1
        while ledger.finished + len(ledger.rejected) < expected:
            if ledger.finished != last_finished:
                last_finished, last_progress = ledger.finished, time.monotonic()
            if time.monotonic() - last_progress > config.stall_timeout_s:
                break
            tick(None)
            time.sleep(0.25)
        t_end = time.monotonic()
        # Counters come once a second on /diagnostics: one more report from every node that reported, so the
        # report's counters include the last frames' work (bounded: a node that has died does not hold the run).
        last_done = max((e.done_wall_s for e in list(ledger.entries.values()) if e.done_wall_s is not None),
                        default=t_end)
        settle = last_done + 0.05  # a report after the last frame was acknowledged counts its work
        deadline = t_end + DIAGNOSTICS_SETTLE_S
        while (time.monotonic() < deadline
               and any(t < settle for t in list(ledger.node_reported_s.values()))):
            tick(None)
            time.sleep(0.05)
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
        for n in nodes_inproc + extra_nodes:
            n.destroy_node()
        collector.destroy_node()
        rclpy.try_shutdown(context=ctx)
    report_progress.phase = "done"
    report_progress.report(force=True)

    rep = ledger.summary(frames_published=expected)
    rep.update({
        "mode": "single-process" if config.single_process else "multi-process",
        "bag": str(config.bag), "maps": [str(p) for p in config.maps], "rate": config.rate, "every": config.every,
        "loops": config.loops,
        "tracking": ({"keyframe_interval_s": config.keyframe_interval_s, "keyframe_wait": config.rate == 0,
                      "keyframe_cameras": config.resolved_keyframe_cameras, **keyframe_policy(config)}
                     if config.tracking else None),
        "graph_ready_s": t_ready - t_start, "run_s": t_end - t_ready,
        "frames_dropped": int(replay.get("frames_dropped", 0)), "replay": replay, "peak_rss_mb": rss.peak,
        "rss_total_mb_series": rss.series, "rss_mb_series_by_process": rss.by_process,
        "restarts": graph.events if graph is not None else [], "domain_id": domain.domain_id,
        "restart_policy": ({"max_restarts": graph.policy.max_restarts, "backoff_s": graph.policy.backoff_s}
                           if graph is not None else None),
        "reads_query_ground_truth": False,
        "_poses": ledger.poses(),
    })
    return rep
