"""Reading rosbag2 bags (MCAP or sqlite3 storage) without ROS: validation, summaries, raw messages.

Everything here streams: messages come out one at a time in log-time order, and summaries of
MCAP bags are built from the file's chunk and message indexes without reading message data.
"""
from __future__ import annotations

import json
import struct
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import datetime, timezone
from functools import lru_cache
from pathlib import Path
from types import TracebackType
from typing import Any, NamedTuple

import yaml

from cyberloc_ros.geometry import GeodeticAnchor, GeometryError
from cyberloc_ros.tables import GROUND_TRUTH

__all__ = [
    "ANCHOR_KEY",
    "GEOREFERENCE_KEY",
    "SOURCE_KEY",
    "SUPPORTED_STORAGE",
    "BagError",
    "BagMessage",
    "BagSummary",
    "MessageStream",
    "OpenBag",
    "TopicSummary",
    "bag_summary",
    "cdr_header_stamp_ns",
    "decode_geodetic_anchor",
    "format_summary",
    "iter_raw_messages",
    "msgtype_has_header",
    "open_bag",
    "read_geodetic_anchor",
    "shift_header_stamp",
]

ANCHOR_KEY = "cyberloc.geodetic_anchor"
SOURCE_KEY = "cyberloc.source"
# JSON written by the converter for every bag: where the anchor came from ("recording", "given" or
# null: a recording without GNSS has none of its own), the ground-truth pose count, the ECEF tie.
GEOREFERENCE_KEY = "cyberloc.georeference"
SUPPORTED_STORAGE: Mapping[str, str] = {"mcap": ".mcap", "sqlite3": ".db3"}
_MCAP_MAGIC = b"\x89MCAP0\r\n"
_MCAP_OP_MESSAGE_INDEX = 0x07
_CONVERT_HINT = "re-create it with `cyberloc convert`"


class BagError(RuntimeError):
    """A bag that cannot be read: missing, malformed, truncated, or an unknown storage format."""


class BagMessage(NamedTuple):
    """One serialized message as stored in the bag: topic, ROS type name, log time, raw CDR."""

    topic: str
    msgtype: str
    log_time_ns: int
    data: bytes


@dataclass(frozen=True, kw_only=True)
class TopicSummary:
    """Per-topic statistics: type, message count, first/last log time and mean frequency."""

    name: str
    msgtype: str
    count: int
    first_ns: int | None
    last_ns: int | None

    @property
    def frequency_hz(self) -> float | None:
        """Mean message rate over the topic's own span; None with fewer than two messages."""
        if self.count < 2 or self.first_ns is None or self.last_ns is None or self.last_ns <= self.first_ns:
            return None
        return (self.count - 1) * 1e9 / (self.last_ns - self.first_ns)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {"name": self.name, "type": self.msgtype, "count": self.count, "first_ns": self.first_ns,
                "last_ns": self.last_ns, "frequency_hz": self.frequency_hz}


@dataclass(frozen=True, kw_only=True)
class BagSummary:
    """What `cyberloc bag-info` shows: storage, time span, counts, topics and custom data."""

    path: Path
    storage_id: str
    files: tuple[str, ...]
    size_bytes: int
    ros_distro: str | None
    compression: str | None
    start_ns: int | None
    end_ns: int | None
    message_count: int
    topics: tuple[TopicSummary, ...]
    custom_data: Mapping[str, str] = field(default_factory=dict)
    geodetic_anchor: GeodeticAnchor | None = None
    source: Any = None
    georeference: Any = None
    warnings: tuple[str, ...] = ()

    @property
    def ground_truth_poses(self) -> int:
        """Messages on /ground_truth/pose (0 for a query converted from a recording without GNSS)."""
        return next((t.count for t in self.topics if t.name == GROUND_TRUTH), 0)

    @property
    def duration_ns(self) -> int:
        """Last minus first log time (0 for an empty bag)."""
        if self.start_ns is None or self.end_ns is None:
            return 0
        return self.end_ns - self.start_ns

    def topic(self, name: str) -> TopicSummary:
        """The summary of one topic; BagError naming the available topics when absent."""
        for t in self.topics:
            if t.name == name:
                return t
        raise BagError(f"bag {self.path} has no topic {name!r}; it has {[t.name for t in self.topics]}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (the output of `cyberloc bag-info --json`)."""
        return {
            "path": str(self.path), "storage_id": self.storage_id, "files": list(self.files),
            "size_bytes": self.size_bytes, "ros_distro": self.ros_distro, "compression": self.compression,
            "start_ns": self.start_ns, "end_ns": self.end_ns, "duration_ns": self.duration_ns,
            "message_count": self.message_count, "topics": [t.to_dict() for t in self.topics],
            "custom_data": dict(self.custom_data),
            "geodetic_anchor": None if self.geodetic_anchor is None else self.geodetic_anchor.to_dict(),
            "ground_truth_poses": self.ground_truth_poses, "georeference": self.georeference,
            "source": self.source, "warnings": list(self.warnings),
        }


def _bag_dir_hint() -> str:
    return "pass the bag directory written by `cyberloc convert` (it holds metadata.yaml and a .mcap file)"


def _load_metadata(bag: Path) -> dict[str, Any]:
    """Parse and check metadata.yaml; BagError naming the file and the fix on any problem."""
    meta_path = bag / "metadata.yaml"
    if not meta_path.is_file():
        raise BagError(
            f"bag {bag} has no metadata.yaml, so it is not a complete rosbag2 bag (an interrupted "
            f"recording leaves only the storage file); {_CONVERT_HINT} or rebuild the metadata with "
            f"`ros2 bag reindex {bag}`")
    try:
        doc = yaml.safe_load(meta_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as err:
        raise BagError(f"cannot parse {meta_path}: {err}; {_CONVERT_HINT} or repair the YAML") from err
    info = doc.get("rosbag2_bagfile_information") if isinstance(doc, dict) else None
    if not isinstance(info, dict):
        raise BagError(f"{meta_path} has no 'rosbag2_bagfile_information' mapping, so it is not rosbag2 "
                       f"metadata; {_CONVERT_HINT}")
    missing = [k for k in ("version", "storage_identifier", "relative_file_paths", "topics_with_message_count")
               if k not in info]
    if missing:
        raise BagError(f"{meta_path} lacks the keys {missing}; {_CONVERT_HINT} or rebuild the metadata with "
                       f"`ros2 bag reindex {bag}`")
    storage_id = info["storage_identifier"]
    if storage_id not in SUPPORTED_STORAGE:
        raise BagError(f"{meta_path} names storage {storage_id!r}, which cannot be read here (supported: "
                       f"{sorted(SUPPORTED_STORAGE)}); convert the bag to MCAP with "
                       f"`ros2 bag convert` or {_CONVERT_HINT}")
    return info


def _check_storage_file(bag: Path, file: Path, storage_id: str) -> None:
    """Catch the common storage failures with a clear message before the back end sees them."""
    if not file.is_file():
        raise BagError(f"bag {bag} lists the storage file {file.name} in metadata.yaml but it is missing; "
                       f"copy the whole bag directory or {_CONVERT_HINT}")
    size = file.stat().st_size
    if size == 0:
        raise BagError(f"storage file {file} is empty (the writer never wrote to it); {_CONVERT_HINT}")
    if storage_id == "mcap":
        with file.open("rb") as f:
            head = f.read(8)
            f.seek(max(0, size - 8))
            tail = f.read(8)
        if head != _MCAP_MAGIC:
            raise BagError(f"storage file {file} does not start with the MCAP magic, so it is not an MCAP "
                           f"file; {_CONVERT_HINT}")
        if tail != _MCAP_MAGIC or size < 2 * len(_MCAP_MAGIC) + 37:
            raise BagError(f"storage file {file} is truncated (no MCAP footer: the writer did not close it); "
                           f"recover it with `mcap recover` or {_CONVERT_HINT}")


class OpenBag:
    """An open, validated rosbag2 bag: topics, custom data, and a message stream; use as a context."""

    def __init__(self, path: Path, info: Mapping[str, Any], storage_paths: Sequence[Path]) -> None:
        from rosbags.rosbag2 import Reader
        from rosbags.rosbag2.errors import ReaderError

        self.path = path
        self.info = info
        self.storage_id: str = info["storage_identifier"]
        self.storage_paths = tuple(storage_paths)
        try:
            self.reader = Reader(path)
            self.reader.open()
        except (ReaderError, OSError, KeyError, ValueError) as err:
            raise BagError(f"cannot open bag {path}: {err}; the storage is corrupt or truncated; "
                           f"recover it with `mcap recover` or {_CONVERT_HINT}") from err
        self.topics: dict[str, str] = {c.topic: c.msgtype for c in self.reader.connections}
        custom = info.get("custom_data") or {}
        if not isinstance(custom, dict):
            custom = {}
        self.custom_data: dict[str, str] = {str(k): str(v) for k, v in custom.items()}

    def close(self) -> None:
        """Release the storage files."""
        if self.reader.is_open:
            self.reader.close()

    def __enter__(self) -> "OpenBag":
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def _connections(self, topics: Iterable[str] | None) -> list[Any]:
        conns = list(self.reader.connections)
        if topics is None:
            return conns
        wanted = set(topics)
        if unknown := sorted(wanted - set(self.topics)):
            raise BagError(f"bag {self.path} has no topics {unknown}; it has {sorted(self.topics)}; "
                           f"fix the topic filter")
        return [c for c in conns if c.topic in wanted]

    def messages(self, topics: Iterable[str] | None = None, start_ns: int | None = None,
                 stop_ns: int | None = None) -> Iterator[BagMessage]:
        """Messages of `topics` (all when None) with start_ns <= log time < stop_ns, in log-time order."""
        from rosbags.rosbag2.errors import ReaderError

        conns = self._connections(topics)
        if not conns:
            return
        previous = -1
        try:
            for conn, log_time, data in self.reader.messages(conns, start=start_ns, stop=stop_ns):
                if log_time < previous:
                    raise BagError(f"bag {self.path} stores {conn.topic} at {log_time} ns after a message at "
                                   f"{previous} ns (storage files overlap in time); {_CONVERT_HINT}")
                previous = log_time
                yield BagMessage(conn.topic, conn.msgtype, log_time, bytes(data))
        except (ReaderError, OSError, struct.error) as err:
            raise BagError(f"bag {self.path} is corrupt after {previous} ns: {err}; recover it with "
                           f"`mcap recover` or {_CONVERT_HINT}") from err


def open_bag(path: str | Path) -> OpenBag:
    """Validate and open a rosbag2 bag directory; BagError naming the path and the fix."""
    bag = Path(path)
    if not bag.exists():
        raise BagError(f"bag {bag} does not exist; {_bag_dir_hint()}")
    if not bag.is_dir():
        hint = (f"pass its directory {bag.parent}" if (bag.parent / "metadata.yaml").is_file()
                else _bag_dir_hint())
        raise BagError(f"bag {bag} is a file, not a rosbag2 bag directory; {hint}")
    info = _load_metadata(bag)
    files = info["relative_file_paths"]
    if not isinstance(files, list) or not files:
        raise BagError(f"{bag / 'metadata.yaml'} lists no storage files; {_CONVERT_HINT}")
    storage_paths = [bag / Path(str(f)).name for f in files]
    for file in storage_paths:
        _check_storage_file(bag, file, info["storage_identifier"])
    return OpenBag(bag, info, storage_paths)


class MessageStream:
    """An iterator of BagMessage that owns its open bag; closes it when exhausted or on close()."""

    def __init__(self, bag: OpenBag, messages: Iterator[BagMessage]) -> None:
        self._bag: OpenBag | None = bag
        self._messages = messages

    def __iter__(self) -> "MessageStream":
        return self

    def __next__(self) -> BagMessage:
        if self._bag is None:
            raise StopIteration
        try:
            return next(self._messages)
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        """Stop reading and release the bag."""
        bag, self._bag = self._bag, None
        if bag is not None:
            close = getattr(self._messages, "close", None)
            if close is not None:
                close()
            bag.close()

    def __enter__(self) -> "MessageStream":
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def iter_raw_messages(path: str | Path, topics: Iterable[str] | None = None, start_ns: int | None = None,
                      stop_ns: int | None = None) -> MessageStream:
    """Stream (topic, msgtype, log_time_ns, raw_cdr) of a bag in log-time order, start <= t < stop.

    The bag is validated (and the topic filter checked) when this is called, not on first use.
    """
    bag = open_bag(path)
    try:
        bag._connections(topics)
    except BaseException:
        bag.close()
        raise
    return MessageStream(bag, bag.messages(topics, start_ns, stop_ns))


def cdr_header_stamp_ns(raw: bytes) -> int:
    """The std_msgs/Header stamp (ns) of a raw CDR message whose first field is a Header.

    For a deserialized message object use :func:`msg_bridges.msg_stamp_ns` on its header.
    """
    if len(raw) < 12:
        raise BagError(f"a {len(raw)}-byte CDR message is too short to start with a std_msgs/Header")
    endian = "<" if raw[1] & 1 else ">"
    sec, nanosec = struct.unpack_from(f"{endian}iI", raw, 4)
    return sec * 1_000_000_000 + nanosec


# CDR encapsulation (representation identifier, big-endian 2 bytes): plain CDR, big or little endian.
_CDR_BE, _CDR_LE = 0x0000, 0x0001
_INT32_MAX = 2**31 - 1


def shift_header_stamp(data: bytes, shift_ns: int, msgtype: str | None = None) -> bytes:
    """`data` (raw CDR starting with a std_msgs/Header) with its header stamp moved by `shift_ns`.

    Only the 8 stamp bytes after the 4-byte encapsulation header change (int32 sec, uint32 nanosec,
    in the message's own byte order). A zero stamp means "not set" in ROS and stays zero. With
    `msgtype`, a type that does not start with a Header is refused up front.
    """
    if msgtype is not None and not msgtype_has_header(msgtype):
        raise BagError(f"cannot shift the header stamp of a {msgtype} message: the type does not start with a "
                       f"std_msgs/msg/Header; leave its topic out of the replay")
    if len(data) < 12:
        raise BagError(f"a {len(data)}-byte CDR message is too short to start with a std_msgs/Header")
    representation = (data[0] << 8) | data[1]
    if representation not in (_CDR_BE, _CDR_LE):
        raise BagError(f"CDR encapsulation 0x{representation:04x} is not plain CDR (0x0000 big endian, 0x0001 "
                       f"little endian); its header stamp cannot be patched in place")
    endian = "<" if representation == _CDR_LE else ">"
    sec, nanosec = struct.unpack_from(f"{endian}iI", data, 4)
    if sec == 0 and nanosec == 0:
        return bytes(data)
    if nanosec >= 1_000_000_000:
        raise BagError(f"header stamp nanosec={nanosec} is not below 1e9; the message is malformed")
    new_sec, new_nanosec = divmod(sec * 1_000_000_000 + nanosec + int(shift_ns), 1_000_000_000)
    if not -_INT32_MAX - 1 <= new_sec <= _INT32_MAX:
        raise BagError(f"header stamp {sec}.{nanosec:09d} s shifted by {shift_ns} ns leaves the int32 seconds range")
    out = bytearray(data)
    struct.pack_into(f"{endian}iI", out, 4, new_sec, new_nanosec)
    return bytes(out)


@lru_cache(maxsize=None)
def msgtype_has_header(msgtype: str) -> bool:
    """True when the ROS 2 (Jazzy) message type's first field is a std_msgs/msg/Header."""
    from rosbags.typesys import Stores, get_typestore

    fielddefs = get_typestore(Stores.ROS2_JAZZY).fielddefs
    if msgtype not in fielddefs:
        return False
    fields = fielddefs[msgtype][1]
    return bool(fields) and fields[0][1][1] == "std_msgs/msg/Header"


def _mcap_index_stats(file: Path) -> dict[str, list[int]] | None:
    """Per-topic [count, first, last] from an MCAP file's message indexes; None when unindexed."""
    from mcap.exceptions import McapError
    from mcap.reader import SeekingReader

    stats: dict[str, list[int]] = {}
    try:
        with file.open("rb") as f:
            summary = SeekingReader(f).get_summary()
            if summary is None or not summary.chunk_indexes:
                return None
            for chunk in summary.chunk_indexes:
                for channel_id, offset in chunk.message_index_offsets.items():
                    f.seek(offset)
                    op, length = struct.unpack("<BQ", f.read(9))
                    record = f.read(length)
                    if op != _MCAP_OP_MESSAGE_INDEX or len(record) != length:
                        return None
                    _, entries_len = struct.unpack_from("<HI", record, 0)
                    times = [t for t, _ in struct.iter_unpack("<QQ", record[6:6 + entries_len])]
                    if not times:
                        continue
                    topic = summary.channels[channel_id].topic
                    s = stats.setdefault(topic, [0, min(times), max(times)])
                    s[0] += len(times)
                    s[1] = min(s[1], min(times))
                    s[2] = max(s[2], max(times))
    except (McapError, OSError, KeyError, struct.error, ValueError):
        return None
    return stats


def _scan_stats(bag: OpenBag) -> dict[str, list[int]]:
    """Per-topic [count, first, last] by streaming every message (for unindexed storage)."""
    stats: dict[str, list[int]] = {}
    for msg in bag.messages():
        s = stats.setdefault(msg.topic, [0, msg.log_time_ns, msg.log_time_ns])
        s[0] += 1
        s[1] = min(s[1], msg.log_time_ns)
        s[2] = max(s[2], msg.log_time_ns)
    return stats


def _decode_custom(custom: Mapping[str, str], bag: Path) -> tuple[GeodeticAnchor | None, Any, Any, list[str]]:
    warnings: list[str] = []
    anchor: GeodeticAnchor | None = None
    decoded: dict[str, Any] = {SOURCE_KEY: None, GEOREFERENCE_KEY: None}
    if ANCHOR_KEY in custom:
        try:
            anchor = _anchor_from_json(custom[ANCHOR_KEY], bag)
        except BagError as err:
            warnings.append(str(err))
    for key in decoded:
        if key in custom:
            try:
                decoded[key] = json.loads(custom[key])
            except json.JSONDecodeError:
                decoded[key] = custom[key]
                warnings.append(f"custom_data {key} of {bag} is not JSON; shown as text")
    return anchor, decoded[SOURCE_KEY], decoded[GEOREFERENCE_KEY], warnings


def _anchor_from_json(text: str, bag: Path) -> GeodeticAnchor:
    try:
        d = json.loads(text)
        return GeodeticAnchor(lat_deg=float(d["lat_deg"]), lon_deg=float(d["lon_deg"]),
                              height_m=float(d["height_m"]))
    except (json.JSONDecodeError, TypeError, KeyError, ValueError, GeometryError) as err:
        raise BagError(f"custom_data {ANCHOR_KEY} of {bag} is not a JSON object with finite lat_deg, "
                       f"lon_deg, height_m ({err!r}); {_CONVERT_HINT}") from err


def decode_geodetic_anchor(custom_data: Mapping[str, str], bag: str | Path) -> GeodeticAnchor | None:
    """The anchor in a bag's custom_data; None when the bag has none (a query without GNSS);
    BagError naming `bag` when it is malformed."""
    if ANCHOR_KEY not in custom_data:
        return None
    return _anchor_from_json(str(custom_data[ANCHOR_KEY]), Path(bag))


def read_geodetic_anchor(path: str | Path) -> GeodeticAnchor:
    """The bag's geodetic anchor from custom_data; BagError when missing or malformed."""
    bag = Path(path)
    info = _load_metadata(bag) if bag.is_dir() else None
    if info is None:
        raise BagError(f"bag {bag} is not a bag directory; {_bag_dir_hint()}")
    custom = info.get("custom_data") or {}
    if ANCHOR_KEY not in custom:
        raise BagError(f"bag {bag} has no custom_data {ANCHOR_KEY}; {_CONVERT_HINT} (the converter stores "
                       f"the map anchor there)")
    return _anchor_from_json(str(custom[ANCHOR_KEY]), bag)


def bag_summary(path: str | Path, *, use_index: bool = True) -> BagSummary:
    """Summarise a bag; MCAP indexes give per-topic times without reading message data."""
    with open_bag(path) as bag:
        stats: dict[str, list[int]] | None = None
        if use_index and bag.storage_id == "mcap":
            per_file = [_mcap_index_stats(f) for f in bag.storage_paths]
            if all(s is not None for s in per_file):
                stats = {}
                for s in per_file:
                    assert s is not None
                    for topic, (n, first, last) in s.items():
                        acc = stats.setdefault(topic, [0, first, last])
                        acc[0] += n
                        acc[1], acc[2] = min(acc[1], first), max(acc[2], last)
        if stats is None:
            stats = _scan_stats(bag)
        warnings: list[str] = []
        declared = {x["topic_metadata"]["name"]: int(x.get("message_count", 0))
                    for x in bag.info["topics_with_message_count"]}
        topics = []
        for name in sorted(bag.topics):
            n, first, last = stats.get(name, [0, None, None])
            if declared.get(name, n) != n:
                warnings.append(f"metadata.yaml of {bag.path} counts {declared[name]} messages on {name} but "
                                f"the storage holds {n}; rebuild the metadata with `ros2 bag reindex`")
            topics.append(TopicSummary(name=name, msgtype=bag.topics[name], count=n, first_ns=first, last_ns=last))
        firsts = [t.first_ns for t in topics if t.first_ns is not None]
        lasts = [t.last_ns for t in topics if t.last_ns is not None]
        anchor, source, georeference, custom_warnings = _decode_custom(bag.custom_data, bag.path)
        compression = bag.info.get("compression_mode") or None
        if compression and bag.info.get("compression_format"):
            compression = f"{bag.info['compression_format']} ({compression})"
        return BagSummary(
            path=bag.path, storage_id=bag.storage_id, files=tuple(p.name for p in bag.storage_paths),
            size_bytes=sum(p.stat().st_size for p in bag.storage_paths), ros_distro=bag.info.get("ros_distro"),
            compression=compression, start_ns=min(firsts) if firsts else None,
            end_ns=max(lasts) if lasts else None, message_count=sum(t.count for t in topics),
            topics=tuple(topics), custom_data=dict(bag.custom_data), geodetic_anchor=anchor, source=source,
            georeference=georeference, warnings=tuple(warnings + custom_warnings))


def _fmt_size(n: int) -> str:
    size = float(n)
    for unit in ("B", "KiB", "MiB", "GiB"):
        if size < 1024.0 or unit == "GiB":
            return f"{size:.1f} {unit}" if unit != "B" else f"{n} B"
        size /= 1024.0
    return f"{n} B"  # pragma: no cover - loop always returns


def _fmt_time(ns: int | None) -> str:
    if ns is None:
        return "-"
    utc = datetime.fromtimestamp(ns / 1e9, tz=timezone.utc).strftime("%Y-%m-%d %H:%M:%S")
    return f"{ns // 1_000_000_000}.{ns % 1_000_000_000:09d} s ({utc}.{ns % 1_000_000_000:09d} UTC)"


def _fmt_row(row: Sequence[str], widths: Sequence[int]) -> str:
    """Names left-aligned, numbers (columns 2 and on) right-aligned."""
    cells = (c.rjust(w) if i >= 2 else c.ljust(w) for i, (c, w) in enumerate(zip(row, widths)))
    return "  ".join(cells).rstrip()


def format_summary(summary: BagSummary) -> str:
    """A human-readable table in the spirit of `ros2 bag info`."""
    lines = [
        f"Bag:               {summary.path}",
        f"Files:             {', '.join(summary.files)}",
        f"Bag size:          {_fmt_size(summary.size_bytes)}",
        f"Storage id:        {summary.storage_id}",
        f"ROS distro:        {summary.ros_distro or '-'}",
        f"Compression:       {summary.compression or 'none'}",
        f"Duration:          {summary.duration_ns / 1e9:.9f} s",
        f"Start:             {_fmt_time(summary.start_ns)}",
        f"End:               {_fmt_time(summary.end_ns)}",
        f"Messages:          {summary.message_count}",
    ]
    if summary.geodetic_anchor is not None:
        a = summary.geodetic_anchor
        lines.append(f"Geodetic anchor:   lat {a.lat_deg:.9f} deg, lon {a.lon_deg:.9f} deg, height {a.height_m:.3f} m")
    elif ANCHOR_KEY not in summary.custom_data:
        lines.append("Geodetic anchor:   none (the bag has no map frame of its own; the maps it is localized "
                     "against define it)")
    n_gt = summary.ground_truth_poses
    lines.append(f"Ground truth:      {n_gt} poses on {GROUND_TRUTH}" if n_gt else
                 f"Ground truth:      no ground truth (no {GROUND_TRUTH} poses); the bag can be localized, "
                 "not evaluated")
    if summary.source is not None:
        lines.append(f"Source:            {json.dumps(summary.source, sort_keys=True)}")
    if summary.georeference is not None:
        lines.append(f"Georeference:      {json.dumps(summary.georeference, sort_keys=True)}")
    header = ("Topic", "Type", "Count", "First (s)", "Last (s)", "Hz")
    rows = [(t.name, t.msgtype, str(t.count),
             "-" if t.first_ns is None else f"{t.first_ns / 1e9:.6f}",
             "-" if t.last_ns is None else f"{t.last_ns / 1e9:.6f}",
             "-" if t.frequency_hz is None else f"{t.frequency_hz:.2f}") for t in summary.topics]
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    lines += ["", "Topic information:", "  " + _fmt_row(header, widths), "  " + "  ".join("-" * w for w in widths)]
    lines += ["  " + _fmt_row(r, widths) for r in rows]
    other = {k: v for k, v in summary.custom_data.items() if k not in (ANCHOR_KEY, SOURCE_KEY, GEOREFERENCE_KEY)}
    if other:
        lines += ["", "Custom data:"] + [f"  {k}: {v}" for k, v in sorted(other.items())]
    if summary.warnings:
        lines += ["", "Warnings:"] + [f"  {w}" for w in summary.warnings]
    return "\n".join(lines)
