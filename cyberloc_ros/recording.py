"""A run's recording: what the node graph published, as a rosbag2 bag (MCAP storage), and reading it back.

Layout: a rosbag2 directory (``metadata.yaml`` + ``<name>.mcap``), the form ``ros2 bag play`` and
``ros2 bag info`` take; the ``.mcap`` file inside is self-contained (ros2msg schemas with complete
message definitions, each channel's offered QoS, the rosbag2 metadata record), so Foxglove opens
it on its own. Log times are the messages' header stamps, i.e. the times of the drive, not the wall
clock of the run (a backfilled pose is logged at its own frame's stamp). Messages arrive serialized
and are written as they are (no deserialization), in chunks of about 1 MiB flushed to disk as they
fill, so memory stays bounded however long the run. The query's ``/ground_truth/pose`` is copied in
from the query bag after the graph has stopped: it is never published into the graph.

No ROS imports here: the recorder node (:mod:`cyberloc_ros.nodes.recorder`) feeds :class:`RunRecorder`
from raw subscriptions; :func:`read_recording` decodes with rosbags.
"""
from __future__ import annotations

import json
import shutil
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from cyberloc_ros.bagio import ANCHOR_KEY, BagError, cdr_header_stamp_ns, iter_raw_messages, open_bag
from cyberloc_ros.geometry import GeodeticAnchor
from cyberloc_ros.tables import (
    DIAGNOSTICS,
    DIAGNOSTICS_QOS_DEPTH,
    FRAME_DONE,
    GROUND_TRUTH,
    IMAGE0,
    POSE,
    POSE_ODOMETRY,
    POSE_PATH,
    TABLE_QOS_DEPTH,
)

__all__ = [
    "IMAGE_TOPIC",
    "RECORDED_TOPICS",
    "RECORDING_KEY",
    "RecordedRun",
    "RecordedTopic",
    "RecordingError",
    "RunRecorder",
    "is_recording",
    "prepare_recording_path",
    "read_recording",
    "write_run_dir",
]

RECORDING_KEY = "cyberloc.recording"  # custom data of the bag: what was run (JSON); marks a cyberloc recording
_INFINITE = {"sec": 9223372036, "nsec": 854775807}  # rosbag2's "infinite" duration in metadata.yaml


@dataclass(frozen=True, kw_only=True)
class RecordedTopic:
    """One topic of the recording, with the QoS its publisher offers (written for ``ros2 bag play``)."""

    name: str
    msgtype: str
    depth: int = TABLE_QOS_DEPTH
    reliable: bool = True
    # At most one message per this many ns of drive time (0: every message); the newest one held back is
    # written when the recording closes, so the last state is always there.
    min_period_ns: int = 0


# What the graph publishes for the user (the refiner's outputs, per-frame completion, every node's diagnostics).
RECORDED_TOPICS: tuple[RecordedTopic, ...] = (
    RecordedTopic(name=POSE, msgtype="geometry_msgs/msg/PoseWithCovarianceStamped"),
    RecordedTopic(name=POSE_ODOMETRY, msgtype="nav_msgs/msg/Odometry"),
    # Each Path message carries every pose so far: recorded in full, a drive's recording would grow with the
    # square of its length (about 40 MB at 1,000 frames); once a second of drive time it grows linearly.
    RecordedTopic(name=POSE_PATH, msgtype="nav_msgs/msg/Path", min_period_ns=1_000_000_000),
    RecordedTopic(name=FRAME_DONE, msgtype="std_msgs/msg/Header"),
    RecordedTopic(name=DIAGNOSTICS, msgtype="diagnostic_msgs/msg/DiagnosticArray", depth=DIAGNOSTICS_QOS_DEPTH),
)
IMAGE_TOPIC = RecordedTopic(name=IMAGE0, msgtype="sensor_msgs/msg/Image", depth=50)  # as the replay offers it


class RecordingError(RuntimeError):
    """A recording that cannot be written or read: a bad path, a failed write, or not a cyberloc recording."""


def _qos(topic: RecordedTopic) -> Any:
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    inf = QosTime(**_INFINITE)
    return Qos(history=QosHistory.KEEP_LAST, depth=int(topic.depth),
               reliability=QosReliability.RELIABLE if topic.reliable else QosReliability.BEST_EFFORT,
               durability=QosDurability.VOLATILE, deadline=inf, lifespan=inf, liveliness=QosLiveliness.AUTOMATIC,
               liveliness_lease_duration=inf, avoid_ros_namespace_conventions=False)


def _custom_data(path: Path) -> dict[str, str] | None:
    """The custom data of the rosbag2 bag at `path`, None when it is not a readable bag."""
    import yaml

    try:
        info = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    except (OSError, yaml.YAMLError, KeyError, TypeError):
        return None
    custom = info.get("custom_data") or {}
    return {str(k): str(v) for k, v in custom.items()} if isinstance(custom, dict) else {}


def is_recording(path: Path) -> bool:
    """Whether `path` is a bag written by :class:`RunRecorder` (a rosbag2 directory marked as a recording)."""
    if not (path.is_dir() and (path / "metadata.yaml").is_file()):
        return False
    custom = _custom_data(path)
    return custom is not None and RECORDING_KEY in custom


def prepare_recording_path(path: Path, *, inputs: Sequence[Path] = ()) -> None:
    """Make `path` ready for a new recording: an earlier recording there is replaced, anything else is refused
    (RecordingError naming it and the fix), and so is a path that is, or lies inside, one of `inputs`."""
    target = path.resolve()
    for p in inputs:
        src = Path(p).resolve()
        if target == src or src in target.parents:
            raise RecordingError(f"recording {path} would overwrite the input {p}; pass another --record path")
    if not path.exists():
        return
    if not path.is_dir():
        raise RecordingError(f"recording {path} exists and is a file; pass another --record path or remove it")
    if is_recording(path):
        shutil.rmtree(path)  # the previous run's recording in this place, as poses.tum is replaced
        return
    if any(path.iterdir()):
        raise RecordingError(f"recording {path} exists and is not a cyberloc recording; pass another --record "
                             "path or remove it")
    path.rmdir()


class RunRecorder:
    """Writes serialized messages into a rosbag2 MCAP bag, logged at their header stamps; thread-safe.

    A message whose stamp is zero (a node's diagnostics before its first /clock) is logged at the latest
    drive time seen (see :meth:`note_time`), or at `start_ns`. A failed write (disk full) stops the
    recording, keeps the run going, and is reported by :meth:`close`.
    """

    def __init__(self, path: Path, topics: Sequence[RecordedTopic], *, custom_data: Mapping[str, str] | None = None,
                 start_ns: int | None = None) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.rosbag2.errors import WriterError
        from rosbags.typesys import Stores, get_typestore

        self.path = Path(path)
        self._typestore = get_typestore(Stores.ROS2_JAZZY)
        self._lock = threading.Lock()
        self._last_ns = int(start_ns or 0)
        self.counts: dict[str, int] = {}
        self.error: str | None = None
        self._closed = False
        try:
            self._writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
            custom = {RECORDING_KEY: "{}", **(custom_data or {})}  # the key marks the bag as a recording
            for k, v in custom.items():
                self._writer.set_custom_data(k, v)
            self._writer.open()
        except (WriterError, OSError) as err:
            raise RecordingError(f"cannot create the recording {self.path}: {err}; pass another --record path "
                                 "or --no-record") from err
        self._connections: dict[str, Any] = {}
        self._min_period_ns: dict[str, int] = {}
        self._last_written_ns: dict[str, int] = {}
        self._held: dict[str, tuple[int, bytes]] = {}  # throttled topics: the newest message not written
        for t in topics:
            self.add_topic(t)

    @property
    def storage_file(self) -> Path:
        """The .mcap file inside the bag directory (what Foxglove opens)."""
        return self.path / f"{self.path.name}.mcap"

    def add_topic(self, topic: RecordedTopic) -> None:
        """Declare a topic (its schema, type and offered QoS) before writing to it."""
        with self._lock:
            if topic.name in self._connections:
                return
            self._connections[topic.name] = self._writer.add_connection(
                topic.name, topic.msgtype, typestore=self._typestore, offered_qos_profiles=[_qos(topic)])
            self._min_period_ns[topic.name] = int(topic.min_period_ns)
            self.counts[topic.name] = 0

    @property
    def topics(self) -> tuple[str, ...]:
        """The declared topics."""
        return tuple(self._connections)

    def note_time(self, stamp_ns: int) -> None:
        """The drive's time now (e.g. a /clock message): the log time of messages that carry no stamp."""
        if stamp_ns > self._last_ns:
            self._last_ns = int(stamp_ns)

    def write(self, topic: str, raw: bytes, log_time_ns: int | None = None) -> None:
        """Write one serialized message of a declared `topic`, at `log_time_ns` or else its header stamp."""
        if self.error is not None or self._closed:
            return
        if log_time_ns is None:
            try:
                log_time_ns = cdr_header_stamp_ns(raw)
            except BagError:
                log_time_ns = 0
        with self._lock:
            if log_time_ns <= 0:
                log_time_ns = self._last_ns
            else:
                self.note_time(log_time_ns)
            period = self._min_period_ns.get(topic, 0)
            if period > 0:
                last = self._last_written_ns.get(topic)
                if last is not None and log_time_ns - last < period:
                    self._held[topic] = (int(log_time_ns), raw)
                    return
                self._held.pop(topic, None)
                self._last_written_ns[topic] = int(log_time_ns)
            self._write_locked(topic, int(log_time_ns), raw)

    def _write_locked(self, topic: str, log_time_ns: int, raw: bytes) -> None:
        try:
            self._writer.write(self._connections[topic], log_time_ns, raw)
        except OSError as err:
            self.error = f"writing {topic} to {self.storage_file} failed: {err}; the recording stops here"
            return
        self.counts[topic] += 1

    def copy_from_bag(self, bag: Path, topic: RecordedTopic) -> int:
        """Copy every message of `topic` from `bag` (log time = header stamp); 0 when the bag has no such topic."""
        with open_bag(bag) as b:
            if topic.name not in b.topics:
                return 0
        self.add_topic(topic)
        n = 0
        with iter_raw_messages(bag, topics=[topic.name]) as stream:
            for msg in stream:
                self.write(topic.name, msg.data)
                n += 1
        return n

    def close(self) -> dict[str, Any]:
        """Finish the file (index, summary, metadata.yaml); the recording's summary (JSON-ready)."""
        with self._lock:
            if not self._closed:
                for topic, (log_time_ns, raw) in sorted(self._held.items()):
                    if self.error is None:
                        self._write_locked(topic, log_time_ns, raw)
                self._held.clear()
                self._closed = True
                try:
                    self._writer.close()
                except OSError as err:
                    self.error = self.error or f"closing {self.storage_file} failed: {err}"
        return {"path": str(self.path), "mcap": str(self.storage_file), "messages": dict(self.counts),
                "error": self.error}


@dataclass(frozen=True, kw_only=True)
class RecordedRun:
    """What :func:`read_recording` finds in a recording."""

    path: Path
    anchor: GeodeticAnchor | None
    info: dict[str, Any]
    map_from_body: dict[int, np.ndarray]  # /cyberloc/pose by stamp (the last one published for a stamp)
    covariance_ros: dict[int, np.ndarray]
    finished: dict[int, str | None]  # /cyberloc/frame_done by stamp: None = ok, else the failure
    counts: dict[str, int] = field(default_factory=dict)
    ground_truth: dict[int, np.ndarray] = field(default_factory=dict)  # /ground_truth/pose, when copied in


def read_recording(path: Path) -> RecordedRun:
    """Read a recording's poses, frame completions and ground truth (RecordingError when it is not one)."""
    from rosbags.typesys import Stores, get_typestore

    from msg_bridges import BridgeError, pose_to_transform, pose_with_covariance_stamped_to_record
    from msg_bridges import msg_stamp_ns

    if not is_recording(path):
        raise RecordingError(f"{path} is not a cyberloc recording (a rosbag2 folder whose metadata has "
                             f"{RECORDING_KEY}); pass a run folder or the recording `cyberloc localize` wrote")
    ts = get_typestore(Stores.ROS2_JAZZY)
    poses: dict[int, np.ndarray] = {}
    covs: dict[int, np.ndarray] = {}
    done: dict[int, str | None] = {}
    gt: dict[int, np.ndarray] = {}
    counts: dict[str, int] = {}
    try:
        with open_bag(path) as b:
            custom = dict(b.custom_data)
            wanted = [t for t in (POSE, FRAME_DONE, GROUND_TRUTH) if t in b.topics]
            for msg in b.messages(wanted):
                counts[msg.topic] = counts.get(msg.topic, 0) + 1
                m = ts.deserialize_cdr(msg.data, msg.msgtype)
                if msg.topic == POSE:
                    rec = pose_with_covariance_stamped_to_record(m, "body")
                    poses[rec.stamp_ns] = rec.parent_from_child
                    covs[rec.stamp_ns] = rec.covariance_ros
                elif msg.topic == FRAME_DONE:
                    status = str(m.frame_id)
                    done[msg_stamp_ns(m)] = None if status in ("", "ok") else status.removeprefix("no_pose:").strip()
                else:
                    gt[msg_stamp_ns(m.header)] = pose_to_transform(m.pose)
    except (BagError, BridgeError, ValueError, KeyError, AssertionError) as err:
        raise RecordingError(f"recording {path} cannot be read: {err}; record the run again") from err
    anchor = GeodeticAnchor.from_dict(json.loads(custom[ANCHOR_KEY])) if ANCHOR_KEY in custom else None
    try:
        info = json.loads(custom.get(RECORDING_KEY, "{}"))
    except json.JSONDecodeError:
        info = {}
    return RecordedRun(path=path, anchor=anchor, info=info, map_from_body=poses, covariance_ros=covs,
                       finished=done, counts=counts, ground_truth=gt)


def write_run_dir(recorded: RecordedRun, out_dir: Path) -> Path:
    """Write a recording's poses as a run folder (poses.tum, report.json) that ``cyberloc evaluate`` reads.

    The frames the run was given are those the graph finished or posed (a frame lost inside the graph
    is not in the recording, so it is not counted here; report.json of the run counts it)."""
    from cyberloc_ros.evaluation import write_tum

    if recorded.anchor is None:
        raise RecordingError(f"recording {recorded.path} has no {ANCHOR_KEY} in its metadata; evaluate the run "
                             "folder it was recorded into instead")
    out_dir.mkdir(parents=True, exist_ok=True)
    write_tum(out_dir / "poses.tum", recorded.map_from_body)
    stamps = sorted(set(recorded.finished) | set(recorded.map_from_body))
    frames = [{"stamp_ns": s, "status": "localized" if s in recorded.map_from_body else "failed",
               "failure": None if s in recorded.map_from_body else recorded.finished.get(s)} for s in stamps]
    report = {"mode": "recording", "recording": str(recorded.path), "run": recorded.info,
              "ecef_from_map": recorded.anchor.ecef_from_map.tolist(), "geodetic_anchor": recorded.anchor.to_dict(),
              "frames_received": len(frames), "frames_localized": len(recorded.map_from_body), "frames": frames}
    (out_dir / "report.json").write_text(json.dumps(report, indent=1))
    return out_dir
