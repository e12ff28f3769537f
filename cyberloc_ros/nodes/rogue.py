"""`python -m cyberloc_ros.nodes.rogue`: a hostile publisher on the graph's own topics (robustness tests).

Another process of the ROS domain can publish on every topic the nodes subscribe. This one
does, with messages no node of the graph sends: tables with missing, extra or retyped fields,
``row_step`` / data length mismatches, NaN / infinite / non-unit poses and points, out-of-range
indices, claimed sizes of 10^7 rows and more, header stamps that are zero or invalid; images of a
claimed 20000 x 20000 pixels, of unsupported encodings, truncated, or of another size than the
camera's; odometry with NaN or non-unit quaternions and bad covariances; camera infos that are no
rectified camera. Stamps are far in the past or future, repeated, or (``--match-stamps``) those of
the frames in flight, learnt from ``/cam0/camera_info``. Every message is malformed: a graph that
checks what it receives drops each one and localizes exactly as without the rogue.

By default the rogue starts once it has seen a /cam0/camera_info (``--no-wait`` starts at once): until
a node has a camera_info it cannot tell an image of another size from the camera's, so a well-formed
image of another size is one it takes.

A few messages really are large (a 2000 x 2000 image, a 10^5-row table) to show that memory stays
bounded. ``--summary`` writes the messages sent per topic and kind as JSON.
"""
from __future__ import annotations

import argparse
import itertools
import json
import time
from collections import Counter
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np

from cyberloc_ros import tables as T
from cyberloc_ros.dds import ensure_host_local_dds
from msg_bridges import (
    OdometryRecord,
    msg_stamp_ns,
    numpy_to_image,
    pinhole_to_camera_info,
    rclpy_types,
    record_to_odometry,
    structured_to_pointcloud2,
)

__all__ = ["ROGUE_TOPICS", "main", "malformed_messages"]

_NS = 1_000_000_000
# Stamps that match no frame of any recording: the epoch's first second, 2001, the end of int32 time.
FAR_STAMPS = (1, 1 * _NS, 1_000_000_000 * _NS, (2**31 - 1) * _NS + 999_999_999)
ROGUE_TOPICS = (T.CORRESPONDENCES, T.CANDIDATES, T.TRACKS, T.SELECTED, T.FEATURES, T.RETRIEVAL,
                T.CANDIDATE_INLIERS, T.SELECTED_INLIERS, T.KEYFRAMES, T.KEYFRAME_CANDIDATES, T.KEYFRAME_INLIERS,
                T.IMAGE0, T.IMAGE1, T.INFO0, T.INFO1, T.ODOMETRY)
_DESC = 128  # RootSIFT descriptors of the maps' vocabulary


def _table_dtype(topic: str) -> np.dtype:
    schema = T.TABLE_TOPICS[topic]
    return T.features_dtype(_DESC, "u1") if schema == "features" else T.table_dtypes(topic, T.TableLimits())[0]


def _valid_rows(topic: str, n: int) -> np.ndarray:
    """`n` rows of `topic`'s schema that would be valid (unit quaternions, map 0, ok candidates)."""
    t = np.zeros(n, _table_dtype(topic))
    names = t.dtype.names
    if "qw" in names:
        t["qw"] = 1.0
    if "ok" in names:
        t["ok"] = 1
    if "prev_sec" in names:
        t["prev_sec"] = 1
    return t


def _tables(topic: str, stamp: int, types: Any) -> Iterator[tuple[str, Any]]:
    """(kind, PointCloud2) of every malformed table of `topic` at `stamp`."""
    dtype = _table_dtype(topic)
    n = 1 if T.TABLE_TOPICS[topic] == "selected" else 3

    def msg(table: np.ndarray, s: int = stamp) -> Any:
        return structured_to_pointcloud2(table, s, "cam0", types)

    yield "missing_field", msg(np.zeros(n, [(f, dtype[f]) for f in dtype.names[1:]]))
    yield "extra_field", msg(np.zeros(n, [*[(f, dtype[f]) for f in dtype.names], ("rogue", "<f8")]))
    yield "wrong_dtype", msg(np.zeros(n, [(f, "<f8") for f in dtype.names if not dtype[f].shape]))
    m = msg(_valid_rows(topic, n))
    m.row_step += 1
    yield "row_step", m
    m = msg(_valid_rows(topic, n))
    m.data = m.data[:-5] if len(m.data) > 5 else m.data
    yield "short_data", m
    m = msg(_valid_rows(topic, n))
    m.width, m.row_step = 10**7, 10**7 * m.point_step
    yield "ten_million_rows", m
    m = msg(_valid_rows(topic, 2 * n))
    m.height, m.width = 2, n
    yield "height_2", m
    floats = [f for f in dtype.names if dtype[f].kind == "f" and not dtype[f].shape]
    for kind, value in (("nan", np.nan), ("inf", np.inf)):
        if floats:
            t = _valid_rows(topic, n)
            t[floats[-1]] = value
            t[floats[0]] = value
            yield kind, msg(t)
    if "qw" in dtype.names:
        t = _valid_rows(topic, n)
        t["qw"] = 7.0
        yield "non_unit_quaternion", msg(t)
    if "map" in dtype.names:
        t = _valid_rows(topic, n)
        t["map"] = 9999
        yield "map_out_of_range", msg(t)
    m = msg(_valid_rows(topic, n))
    m.header.stamp.nanosec = 1_500_000_000
    yield "invalid_stamp", m
    yield "zero_stamp", msg(_valid_rows(topic, n), 0)


def _images(topic: str, stamp: int, types: Any) -> Iterator[tuple[str, Any]]:
    """(kind, Image or raw CDR bytes) of every malformed image at `stamp`."""
    from rclpy.serialization import serialize_message

    def img(h: int, w: int) -> Any:
        return numpy_to_image(np.zeros((h, w), np.uint8), "mono8", stamp, topic.split("/")[1], types)

    m = img(4, 4)
    m.height, m.width, m.step = 20000, 20000, 20000
    yield "claims_20000x20000", m
    m = img(8, 8)
    m.encoding = "yuv422"
    yield "encoding", m
    m = img(8, 8)
    m.data = m.data[:20]
    yield "short_data", m
    m = img(8, 8)
    m.step = 3
    yield "step", m
    yield "other_size", img(48, 64)
    yield "truncated_cdr", serialize_message(img(40, 40))[:48]
    m = img(8, 8)
    m.header.stamp.nanosec = 1_999_999_999
    yield "invalid_stamp", m


def _infos(stamp: int, types: Any) -> Iterator[tuple[str, Any]]:
    """(kind, CameraInfo) of camera infos that describe no rectified pinhole camera."""
    from cyberloc_ros.camera import PinholeCamera

    cam = PinholeCamera(width=800, height=400, fx=500.0, fy=500.0, cx=400.0, cy=200.0)

    def info() -> Any:
        return pinhole_to_camera_info(cam, stamp, "cam0", types)

    m = info()
    m.k = np.full(9, np.nan)
    yield "nan_k", m
    m = info()
    m.width = m.height = 20000
    yield "claims_20000x20000", m
    m = info()
    m.width = 0
    yield "zero_size", m
    m = info()
    m.d = [0.1, 0.0, 0.0, 0.0, 0.0]
    yield "distortion", m
    m = info()
    k = np.asarray(m.k, np.float64).copy()
    k[1] = 3.0
    m.k = k
    yield "skew", m


def _odometry(stamp: int, types: Any) -> Iterator[tuple[str, Any]]:
    """(kind, Odometry) of odometry no SLAM publishes."""
    z = np.zeros((6, 6))
    rec = OdometryRecord(stamp_ns=max(stamp, 1), parent_frame="odom", child_frame="cam0", parent_from_child=np.eye(4),
                         pose_covariance_ros=z, linear_velocity=np.zeros(3), angular_velocity=np.zeros(3),
                         twist_covariance_ros=z)

    def odo() -> Any:
        return record_to_odometry(rec, types)

    m = odo()
    m.pose.pose.orientation.x = float("nan")
    yield "nan_quaternion", m
    m = odo()
    m.pose.pose.orientation.w = 3.0
    yield "non_unit_quaternion", m
    m = odo()
    m.pose.pose.position.y = float("inf")
    yield "inf_position", m
    m = odo()
    cov = np.zeros(36)
    cov[1] = 1.0  # not symmetric
    m.pose.covariance = cov
    yield "asymmetric_covariance", m
    m = odo()
    m.header.stamp.sec, m.header.stamp.nanosec = 0, 0
    yield "zero_stamp", m


def malformed_messages(topic: str, stamp: int, types: Any = None) -> list[tuple[str, Any]]:
    """Every malformed message of `topic` the rogue sends at `stamp`: (kind, message or raw CDR bytes)."""
    t = types or rclpy_types()
    if topic in T.TABLE_TOPICS:
        return list(_tables(topic, stamp, t))
    if topic in (T.IMAGE0, T.IMAGE1):
        return list(_images(topic, stamp, t))
    if topic in (T.INFO0, T.INFO1):
        return list(_infos(stamp, t))
    if topic == T.ODOMETRY:
        return list(_odometry(stamp, t))
    raise ValueError(f"{topic} is not a topic the rogue publishes on; choose from {ROGUE_TOPICS}")


def _large(topic: str, stamp: int) -> tuple[str, Any] | None:
    """A message of `topic` that really is large (and malformed): memory must stay bounded."""
    if topic in (T.IMAGE0, T.IMAGE1):  # valid apart from its size: 2000 x 2000 is not the camera's
        return "large_image", numpy_to_image(np.zeros((2000, 2000), np.uint8), "mono8", stamp, "cam0",
                                             rclpy_types())
    if topic == T.CORRESPONDENCES:
        t = _valid_rows(topic, 100_000)
        t["x"][-1] = np.nan
        return "large_nan_table", structured_to_pointcloud2(t, stamp, "cam0", rclpy_types())
    return None


def _message_class(topic: str) -> Any:
    from nav_msgs.msg import Odometry
    from sensor_msgs.msg import CameraInfo, Image, PointCloud2

    if topic in T.TABLE_TOPICS:
        return PointCloud2
    return {T.IMAGE0: Image, T.IMAGE1: Image, T.INFO0: CameraInfo, T.INFO1: CameraInfo, T.ODOMETRY: Odometry}[topic]


def run(*, duration_s: float, rate_hz: float, match_stamps: bool, large_every: int,
        topics: Sequence[str] = ROGUE_TOPICS, wait_for_camera_info: bool = True,
        log: Callable[[str], None] = print) -> dict[str, Any]:
    """Publish malformed messages on `topics` for `duration_s` (one per topic every 1 / `rate_hz` s)."""
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CameraInfo

    rclpy.init()
    node = rclpy.create_node("cyberloc_rogue")
    # RELIABLE: it matches the graph's RELIABLE subscriptions (a BEST_EFFORT writer would reach none of them)
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    pubs = {t: node.create_publisher(_message_class(t), t, qos) for t in topics}
    seen: list[int] = []
    node.create_subscription(CameraInfo, T.INFO0, lambda m: seen.append(msg_stamp_ns(m.header)), qos)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    deadline = time.monotonic() + duration_s
    while wait_for_camera_info and not seen and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.05)
    sent: Counter[str] = Counter()
    cache: dict[tuple[str, int], list[tuple[str, Any]]] = {}  # building messages costs more than sending them
    stamps = itertools.cycle(FAR_STAMPS + FAR_STAMPS[:1])  # the repeat makes duplicates
    kinds = {t: itertools.cycle(range(64)) for t in topics}
    t_end = deadline
    t_start = time.monotonic()
    k = 0
    try:
        while time.monotonic() < t_end:
            stamp = seen[-1] if match_stamps and seen and k % 2 else next(stamps)
            if len(cache) > 8 * len(topics):
                cache.clear()
            for topic in topics:
                msgs = cache.get((topic, stamp))
                if msgs is None:
                    msgs = cache[(topic, stamp)] = malformed_messages(topic, stamp)
                kind, msg = msgs[next(kinds[topic]) % len(msgs)]
                if large_every and k % large_every == large_every - 1 and (big := _large(topic, stamp)):
                    kind, msg = big
                pubs[topic].publish(msg)  # raw CDR bytes are published as they are
                sent[f"{topic} {kind}"] += 1
            k += 1
            tick = t_start + k / rate_hz  # paced by the clock: callbacks (e.g. camera infos) do not speed it up
            while (left := tick - time.monotonic()) > 0:
                executor.spin_once(timeout_sec=left)
    except (KeyboardInterrupt, ExternalShutdownException):  # Ctrl-C / SIGINT ends the run with its summary
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    summary = {"rounds": k, "messages": sum(sent.values()), "matched_stamps_seen": len(seen),
               "sent": dict(sorted(sent.items()))}
    log(f"rogue: {summary['messages']} malformed messages in {k} rounds on {len(topics)} topics")
    return summary


def main(args: Sequence[str] | None = None) -> int:
    """Entry point: publish malformed messages for a while, write the summary."""
    p = argparse.ArgumentParser(prog="python -m cyberloc_ros.nodes.rogue", description=__doc__.split("\n")[0])
    p.add_argument("--duration", type=float, default=60.0, metavar="S", help="seconds to publish (default 60)")
    p.add_argument("--rate", type=float, default=4.0, metavar="HZ",
                   help="rounds per second, one message per topic each (default 4)")
    p.add_argument("--match-stamps", action="store_true",
                   help="every other round uses the stamp of the newest frame seen on /cam0/camera_info")
    p.add_argument("--large-every", type=int, default=8, metavar="N",
                   help="every N-th round, the image and correspondence messages are really large (0: never)")
    p.add_argument("--no-wait", action="store_true", help="start at once, not after the first /cam0/camera_info")
    p.add_argument("--topics", nargs="+", default=list(ROGUE_TOPICS), choices=ROGUE_TOPICS)
    p.add_argument("--summary", type=Path, default=None, help="write the messages sent as JSON here")
    ns = p.parse_args(args)
    if ns.rate <= 0 or ns.duration < 0:
        p.error(f"--rate {ns.rate} must be > 0 and --duration {ns.duration} >= 0")
    ensure_host_local_dds()
    summary = run(duration_s=ns.duration, rate_hz=ns.rate, match_stamps=ns.match_stamps,
                  large_every=ns.large_every, topics=ns.topics, wait_for_camera_info=not ns.no_wait)
    if ns.summary is not None:
        ns.summary.write_text(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
