"""``cyberloc bench faults``: the reliability matrix (bad inputs, killed nodes, overload, determinism).

Every row is executed for real: a bad bag or map is written, ``cyberloc localize`` runs on it in
a subprocess, and the observed behaviour is read back from the run's exit code, stderr,
report.json and the nodes' logs, never assumed from the expectation. A row passes when nothing
is lost silently (every frame that went in is localized, failed with a reason, or counted as
lost/dropped) and nothing is fabricated (no pose for a frame whose input was bad, no pose for a
stamp that never went in).
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

from cyberloc_ros.bagio import BagError, BagMessage, bag_summary, cdr_header_stamp_ns, iter_raw_messages
from cyberloc_ros.replay import LoopedMessages, ReplayConfig, loop_shift_ns, plan_replay
from cyberloc_ros.tables import IMAGE0, IMAGE_TOPICS, INFO_TOPICS, ODOMETRY

__all__ = ["GROUPS", "KILL_NODES", "BagScenario", "FaultRow", "RssVerdict", "bag_scenarios", "first_error_line",
           "format_table", "gap_scenarios", "judge_rss", "judge_run", "overload_loops", "rewrite_bag",
           "run_bag_scenario", "run_determinism_row", "run_faults_benchmark", "run_kill_row", "run_overload_row",
           "run_refusal_rows", "run_stall_row", "view_coverage"]

FRAME_TOPICS = (*IMAGE_TOPICS, *INFO_TOPICS)
_NS = 1_000_000_000

# A message transform: (message, index of its frame among cam0 images) -> messages to write instead.
Transform = Callable[[BagMessage, int], Iterable[BagMessage]]


def _typestore() -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def rewrite_bag(src: Path, dst: Path, *, frames: int | None = None, transform: Transform | None = None,
                custom_data: dict[str, str] | None = None, loops: int = 1) -> dict[str, int]:
    """Copy the first `frames` cam0 frames of bag `src` (all messages up to the next frame) into `dst`.

    With `loops` > 1 the bag is first laid end to end that many times as the replay's ``--loops`` does
    (each lap's log times and header stamps shifted past the previous lap's), so a fault can be placed in
    one lap of a long drive. `transform` may drop, alter or add messages (its frame index counts over
    every lap); returns the messages written per topic.
    """
    from rosbags.rosbag2 import StoragePlugin, Writer

    ts = _typestore()
    summary = bag_summary(src)
    counts: dict[str, int] = {}
    frame = -1
    plan = plan_replay(ReplayConfig(bag=src, loops=loops, publish_clock=False), summary)
    stream = LoopedMessages(lambda: iter_raw_messages(src), plan)
    try:
        with Writer(dst, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
            for key, value in (summary.custom_data if custom_data is None else custom_data).items():
                writer.set_custom_data(key, value)
            conns: dict[str, Any] = {}
            for msg in stream:
                if msg.topic == IMAGE0:
                    frame += 1
                if frames is not None and frame >= frames:
                    break
                for out in (transform(msg, max(frame, 0)) if transform is not None else (msg,)):
                    if out.topic not in conns:
                        conns[out.topic] = writer.add_connection(out.topic, out.msgtype, typestore=ts)
                    writer.write(conns[out.topic], out.log_time_ns, out.data)
                    counts[out.topic] = counts.get(out.topic, 0) + 1
    finally:
        stream.close()
    return counts


def _edit(msg: BagMessage, change: Callable[[Any], None]) -> BagMessage:
    """`msg` deserialised, changed in place by `change`, serialised again."""
    ts = _typestore()
    obj = ts.deserialize_cdr(msg.data, msg.msgtype)
    change(obj)
    return msg._replace(data=bytes(ts.serialize_cdr(obj, msg.msgtype)))


def _set_stamp(obj: Any, stamp_ns: int) -> None:
    obj.header.stamp.sec, obj.header.stamp.nanosec = divmod(int(stamp_ns), _NS)


def _stamp_of(msg: BagMessage) -> int:
    return cdr_header_stamp_ns(msg.data)


# ---------------------------------------------------------------------------- bad-input bags

# Faults of one bag, applied to frames FAULT_FRAMES of a FRAMES-frame window (the stream must go on after).
FRAMES = 8
FAULT_FRAMES = (3, 4)


def _image_fault(change: Callable[[Any], None], topics: Sequence[str] = (IMAGE0,)) -> Transform:
    def t(msg: BagMessage, k: int) -> Iterable[BagMessage]:
        yield _edit(msg, change) if (msg.topic in topics and k in FAULT_FRAMES) else msg
    return t


def _corrupt_cdr(msg: BagMessage, k: int) -> Iterable[BagMessage]:
    if msg.topic == IMAGE0 and k in FAULT_FRAMES:
        # the header survives, the image body is cut off mid-way: the CDR cannot be deserialised
        yield msg._replace(data=msg.data[:64])
    else:
        yield msg


def _short_data(obj: Any) -> None:
    obj.data = obj.data[: len(obj.data) // 3]


def _wrong_encoding(obj: Any) -> None:
    obj.encoding = "yuv422"  # a real encoding the pipeline does not take


def _half_size(obj: Any) -> None:
    img = np.asarray(obj.data, np.uint8).reshape(obj.height, obj.step)[::2, : obj.width:2]
    obj.height, obj.width = img.shape
    obj.step = obj.width
    obj.data = np.ascontiguousarray(img).ravel()


def _stamps(kind: str) -> Transform:
    """Header stamps of frames FAULT_FRAMES (all frame topics): zero, a copy of the previous, or before it."""
    prev: dict[str, int] = {}
    first: dict[str, int] = {}

    def t(msg: BagMessage, k: int) -> Iterable[BagMessage]:
        if msg.topic not in FRAME_TOPICS:
            yield msg
            return
        stamp = _stamp_of(msg)
        out = msg
        if k in FAULT_FRAMES:
            new = {"zero": 0, "duplicate": prev.get(msg.topic, stamp),
                   "backwards": first.get(msg.topic, stamp) - 1_000_000}[kind]
            out = _edit(msg, lambda o: _set_stamp(o, new))
        else:
            prev[msg.topic] = stamp
        first.setdefault(msg.topic, stamp)
        yield out
    return t


def _odometry_fault(change: Callable[[Any], None], frames: Sequence[int] = FAULT_FRAMES) -> Transform:
    def t(msg: BagMessage, k: int) -> Iterable[BagMessage]:
        yield _edit(msg, change) if (msg.topic == ODOMETRY and k in frames) else msg
    return t


def _nan_quat(obj: Any) -> None:
    obj.pose.pose.orientation.x = float("nan")


def _scaled_quat(obj: Any) -> None:
    q = obj.pose.pose.orientation
    q.x, q.y, q.z, q.w = 2 * q.x, 2 * q.y, 2 * q.z, 2 * q.w


def _drop(topics: Sequence[str], frames: Sequence[int] | None = None) -> Transform:
    def t(msg: BagMessage, k: int) -> Iterable[BagMessage]:
        if msg.topic in topics and (frames is None or k in frames):
            return
        yield msg
    return t


def _change_info(obj: Any) -> None:
    obj.k = np.asarray(obj.k, np.float64) * np.array([1.3, 1, 1, 1, 1.3, 1, 1, 1, 1])
    obj.p = np.asarray(obj.p, np.float64) * np.array([1.3, 1, 1, 1, 1, 1.3, 1, 1, 1, 1, 1, 1])


def _info_change_from(frame: int) -> Transform:
    def t(msg: BagMessage, k: int) -> Iterable[BagMessage]:
        yield _edit(msg, _change_info) if (msg.topic in INFO_TOPICS and k >= frame) else msg
    return t


@dataclass(frozen=True)
class BagScenario:
    """A bad query bag: how to make it from a good one, and what the graph must do with it."""

    name: str
    expected: str
    transform: Transform | None
    bad_frames: tuple[int, ...] = ()  # frames whose own input is bad (their pose, if any, is not from it)
    must_not_pose: bool = False  # no pose at all may come out for bad_frames
    extra: tuple[str, ...] = ()
    resume_frame: int | None = None  # the graph goes on: some frame at or after this one is posed
    frames: int = FRAMES  # the window (cam0 frames, over every lap)
    loops: int = 1  # laps of the query laid end to end in the bag (a long drive for the real-rate rows)
    rate: float = 0.0

    @property
    def slug(self) -> str:
        """A file name for the scenario's bag and run."""
        name = f"{self.name} rate{self.rate:g}" if self.rate > 0 else self.name
        return "".join(c if c.isalnum() else "_" for c in name).strip("_")[:60]


def _after(frame: int) -> Transform:
    """Odometry from `frame` on dropped: the SLAM stream ends early, the images go on."""
    def t(msg: BagMessage, k: int) -> Iterable[BagMessage]:
        if msg.topic == ODOMETRY and k >= frame:
            return
        yield msg
    return t


def bag_scenarios() -> list[BagScenario]:
    """The bad-query-bag rows of the matrix (graph runs at --rate 0 on an 8-frame window)."""
    img = ("refused at the graph's entry before the stamp gate (counted, listed as rejected with its reason, "
           "no pose); later frames localize")
    after = FAULT_FRAMES[-1] + 1
    return [
        BagScenario("baseline (clean 8-frame window)", "every frame localized", None, resume_frame=0),
        BagScenario("image: undecodable CDR (truncated message)", img, _corrupt_cdr,
                    FAULT_FRAMES, must_not_pose=True, resume_frame=after),
        BagScenario("image: data shorter than height*step", img, _image_fault(_short_data),
                    FAULT_FRAMES, must_not_pose=True, resume_frame=after),
        BagScenario("image: wrong encoding (yuv422)", img, _image_fault(_wrong_encoding),
                    FAULT_FRAMES, must_not_pose=True, resume_frame=after),
        BagScenario("image: wrong size (half of camera_info's)", img, _image_fault(_half_size),
                    FAULT_FRAMES, must_not_pose=True, resume_frame=after),
        BagScenario("stamps: zero", "frames rejected and counted; stream goes on", _stamps("zero"),
                    FAULT_FRAMES, must_not_pose=True, resume_frame=after),
        BagScenario("stamps: duplicate of previous frame", "duplicates rejected and counted; stream goes on",
                    _stamps("duplicate"), FAULT_FRAMES, must_not_pose=True, resume_frame=after),
        BagScenario("stamps: backwards", "out-of-order frames rejected and counted; stream goes on",
                    _stamps("backwards"), FAULT_FRAMES, must_not_pose=True, resume_frame=after),
        BagScenario("odometry: NaN quaternion", "odometry rejected (diagnostic); frames still localize",
                    _odometry_fault(_nan_quat), resume_frame=after),
        BagScenario("odometry: non-unit quaternion", "odometry rejected or normalised (diagnostic)",
                    _odometry_fault(_scaled_quat), resume_frame=after),
        BagScenario("camera_info: missing", "every frame fails 'no camera_info'; no pose", _drop(INFO_TOPICS),
                    tuple(range(FRAMES)), must_not_pose=True),
        BagScenario("camera_info: changes mid-run (fx, fy x1.3)", "change detected (diagnostic); frames accounted",
                    _info_change_from(FAULT_FRAMES[0]), tuple(range(FAULT_FRAMES[0], FRAMES))),
        *gap_scenarios(rate=0.0),
    ]


# At the recorded rate the gaps sit in lap 3 of a 6-lap drive (186 frames, about 19 s): far from the start-up.
REAL_RATE_GAP_LOOPS = 6
_LAP = 31


def gap_scenarios(*, rate: float) -> list[BagScenario]:
    """Odometry and image gaps, and odometry ending early: at rate 0 on the 8-frame window, at a real rate
    (``rate`` > 0, multi-process, the default tracking mode) in lap 3 of a 6-lap drive."""
    if rate == 0:
        gap, end, frames, loops = (2, 3, 4), 4, FRAMES, 1
    else:
        first = 2 * _LAP + 10
        gap, end, frames, loops = (first, first + 1, first + 2), 3 * _LAP + 7, REAL_RATE_GAP_LOOPS * _LAP, \
            REAL_RATE_GAP_LOOPS
    resume = gap[-1] + 1
    kw = dict(frames=frames, loops=loops, rate=rate)
    return [
        BagScenario("odometry: gap of 3 frames", "frames in the gap still localize (no odometry link)",
                    _drop((ODOMETRY,), gap), resume_frame=resume, **kw),
        BagScenario("odometry: none at all (images only)", "frames localize from images alone",
                    _drop((ODOMETRY,)), resume_frame=0, **kw),
        BagScenario(f"odometry: ends early (none from frame {end} on)", "frames without odometry still localize "
                    "from images; every frame accounted", _after(end), resume_frame=end + 2, **kw),
        BagScenario("images missing for 3 frames (odometry only)", "no frame, no pose for the gap; rest localize",
                    _drop(FRAME_TOPICS, gap), resume_frame=resume, **kw),
    ]


# ---------------------------------------------------------------------------- rows and runs


@dataclass
class FaultRow:
    """One executed scenario: what should happen, what did, and the frame accounting."""

    group: str
    scenario: str
    expected: str
    observed: str = ""
    frames_in: int | None = None
    poses_out: int | None = None
    accounted: int | None = None
    silent_losses: int = 0
    fabricated: int = 0
    ok: bool = False
    details: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return dict(self.__dict__)


def _cli(args: Sequence[str], log: Path, *, timeout_s: float = 900.0,
         during: Callable[[subprocess.Popen, Path], None] | None = None) -> tuple[int, str]:
    """Run ``python -m cyberloc_ros.cli ARGS``; (exit code, its output). `during` runs while it does."""
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("w") as f:
        proc = subprocess.Popen([sys.executable, "-m", "cyberloc_ros.cli", *args], stdout=f, stderr=subprocess.STDOUT,
                                env={**os.environ, "PYTHONFAULTHANDLER": "1"}, start_new_session=True)
        try:
            if during is not None:
                during(proc, log)
            code = proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGINT)
            code = proc.wait(30)
    return code, log.read_text()


def _published_image_stamps(bag: Path, loops: int = 1, loop_shift_ns: int = 0) -> list[int]:
    """The cam0 stamps the replay can publish: the bag's, and with loops each loop's shifted copy."""
    with iter_raw_messages(bag, topics=[IMAGE0]) as stream:
        stamps = [_stamp_of(m) for m in stream]
    return [s + k * loop_shift_ns if s else s for k in range(loops) for s in stamps]


def _looped_stamps(bag: Path, loops: int) -> list[int]:
    """The cam0 stamps of `bag` laid end to end `loops` times (as rewrite_bag and the replay's --loops do)."""
    s = bag_summary(bag)
    shift = loop_shift_ns(s, s.start_ns or 0, None, IMAGE_TOPICS[0]) if loops > 1 else 0
    return _published_image_stamps(bag, loops, shift)


def _cam0_stamps_by_frame(bag: Path) -> dict[int, int]:
    with iter_raw_messages(bag, topics=[IMAGE0]) as stream:
        return {k: _stamp_of(m) for k, m in enumerate(stream)}


def _interesting_counters(report: dict[str, Any]) -> dict[str, int]:
    """Non-zero error / drop / rejection counters of every node, summed over the graph."""
    out: dict[str, int] = {}
    keys = ("errors", "sync_late", "sync_duplicate", "sync_time_jumps", "sync_overflow", "sync_timeout",
            "sync_skipped",
            "rejected", "no_pose", "resets", "dropped", "time_jumps", "camera_info", "tracking_restarts")
    for node, values in (report.get("diagnostics") or {}).items():
        for k, v in values.items():
            if isinstance(v, int) and v and k != "errors" and any(k.startswith(p) for p in keys):
                short = node.rsplit("_", 1)[-1] if node.startswith("cyberloc_") else node
                out[f"{short}.{k}"] = out.get(f"{short}.{k}", 0) + v
    return out


def pose_errors(bag: Path, report: Mapping[str, Any], poses: Mapping[int, np.ndarray]) -> dict[str, Any]:
    """Translation errors (m) of `poses` against the bag's ground truth; a lap k > 0 of a ``--loops`` replay is
    compared with lap 0 (the same frames, stamps shifted by k * loop_shift_ns). Empty without ground truth."""
    from cyberloc_ros.geometry import GeodeticAnchor
    from cyberloc_ros.session import load_session

    try:
        anchor = GeodeticAnchor.from_dict(report["geodetic_anchor"])
        gt = load_session(bag, images=False, anchor=anchor).map_from_cam0_gt
    except (BagError, KeyError, TypeError, ValueError) as exc:  # evidence only: no ground truth, no errors
        return {"error": f"{type(exc).__name__}: {exc}"}
    replay = report.get("replay") or {}
    shift, start = int(replay.get("loop_shift_ns") or 0), int(replay.get("start_ns") or 0)
    errs = []
    for stamp, pose in poses.items():
        s0 = stamp - ((stamp - start) // shift) * shift if shift > 0 and stamp >= start else stamp
        truth = gt.get(stamp, gt.get(s0))
        if truth is not None:
            errs.append(float(np.linalg.norm(pose[:3, 3] - truth[:3, 3])))
    if not errs:
        return {"poses_with_ground_truth": 0}
    return {"poses_with_ground_truth": len(errs), "median_m": round(float(np.median(errs)), 4),
            "max_m": round(max(errs), 4), "over_1m": sum(e > 1.0 for e in errs)}


def first_error_line(run: Path, output: str) -> str | None:
    """The run's first error: the command's own ``error:`` line, else the first WARN / ERROR a node logged."""
    for line in output.splitlines():
        if "error:" in line.lower() and "[" not in line[:2]:
            return line.strip()[:300]
    texts = [output] + [p.read_text(errors="replace") for p in sorted((run / "logs").glob("*.log"))] \
        if (run / "logs").is_dir() else [output]
    for text in texts:
        for line in text.splitlines():
            if "[WARN]" in line or "[ERROR]" in line:
                return line.strip()[:300]
    return None


def _valid_pose(t: np.ndarray) -> bool:
    r = t[:3, :3]
    return bool(np.all(np.isfinite(t)) and np.allclose(r @ r.T, np.eye(3), atol=1e-6)
                and abs(np.linalg.det(r) - 1) < 1e-6)


def judge_run(row: FaultRow, run: Path, bag: Path, code: int, output: str, *,
              bad_stamps: Iterable[int] = (), must_not_pose: bool = False) -> FaultRow:
    """Fill `row` from a finished ``cyberloc localize`` run: accounting, fabricated poses, diagnostics."""
    from cyberloc_ros.evaluation import read_tum

    report_path = run / "report.json"
    if not report_path.is_file():
        row.observed = f"exit {code}, no report.json: {output.strip().splitlines()[-1:]}"
        row.details = {"exit_code": code, "error_line": first_error_line(run, output), "run_dir": str(run)}
        return row
    report = json.loads(report_path.read_text())
    poses = read_tum(run / "poses.tum") if (run / "poses.tum").is_file() else {}
    replay = report.get("replay") or {}
    # with --loops the replay shifts loop k's stamps by k * loop_shift_ns (zero stamps stay zero)
    published = set(_published_image_stamps(bag, int(replay.get("loops", 1)), int(replay.get("loop_shift_ns", 0))))
    statuses: dict[str, int] = {}
    reasons: dict[str, int] = {}
    for f in report["frames"]:
        statuses[f["status"]] = statuses.get(f["status"], 0) + 1
        if f.get("failure"):
            reason = str(f["failure"])[:60]
            reasons[reason] = reasons.get(reason, 0) + 1
    rejected = int(report.get("frames_rejected", 0))
    row.frames_in = int(report["frames_published"] or 0)
    row.poses_out = len(poses)
    seen_lost = statuses.get("lost", 0)
    row.accounted = statuses.get("localized", 0) + statuses.get("failed", 0) + seen_lost + rejected
    row.silent_losses = max(0, row.frames_in - row.accounted)
    bad = set(bad_stamps)
    fabricated = [s for s, t in poses.items() if s not in published or not _valid_pose(t)
                  or (must_not_pose and s in bad)]
    row.fabricated = len(fabricated)
    counters = _interesting_counters(report)
    lost_reported = int(report["frames_lost"])
    exit_ok = code == (0 if lost_reported == 0 else 1)
    row.details = {"exit_code": code, "statuses": statuses, "rejected": rejected, "failure_reasons": reasons,
                   "counters": counters, "frames_lost_reported": lost_reported, "fabricated_stamps": fabricated,
                   "restarts": report.get("restarts", []), "peak_rss_mb": report.get("peak_rss_mb"),
                   "latency_s": report.get("latency_s"), "replay": report.get("replay"),
                   "poses_for_bad_frames": sorted(s for s in poses if s in bad), "run_dir": str(run),
                   "error_line": first_error_line(run, output)}
    parts = [f"exit {code}", ", ".join(f"{k} {v}" for k, v in sorted(statuses.items()))]
    if rejected:
        parts.append(f"rejected {rejected}")
    if reasons:
        parts.append("reasons: " + "; ".join(f"{r} x{n}" for r, n in sorted(reasons.items())))
    if counters:
        parts.append("diagnostics: " + ", ".join(f"{k}={v}" for k, v in sorted(counters.items())))
    if bad:
        parts.append(f"poses for bad frames {len(row.details['poses_for_bad_frames'])}/{len(bad)}")
    errors = pose_errors(bag, report, poses)
    row.details["pose_error_vs_ground_truth"] = errors
    if errors.get("poses_with_ground_truth"):
        parts.append(f"error vs ground truth median {100 * errors['median_m']:.1f} cm, max {100 * errors['max_m']:.1f} "
                     f"cm over {errors['poses_with_ground_truth']} poses")
    row.observed = "; ".join(p for p in parts if p)
    row.ok = row.silent_losses == 0 and row.fabricated == 0 and exit_ok
    return row


def _localize_args(maps: Sequence[Path], bag: Path, run: Path, extra: Sequence[str] = (), *,
                   isolated: bool = True, stall_timeout_s: float = 20.0) -> list[str]:
    return ["localize", "--maps", *map(str, maps), "--bag", str(bag), "--out", str(run), "--stall-timeout",
            f"{stall_timeout_s:g}", *(("--isolated",) if isolated else ()), *extra]


def run_bag_scenario(sc: BagScenario, src: Path, maps: Sequence[Path], work: Path, *,
                     single_process: bool | None = None) -> FaultRow:
    """Write the scenario's bag, localize it (single-process at rate 0 unless told, the multi-process graph at a
    real rate), judge the run: accounting, fabricated poses and, with `resume_frame`, that the graph went on."""
    from cyberloc_ros.evaluation import read_tum

    bag, run = work / "bags" / sc.slug, work / "runs" / sc.slug
    shutil.rmtree(bag, ignore_errors=True)
    shutil.rmtree(run, ignore_errors=True)
    bag.parent.mkdir(parents=True, exist_ok=True)
    rewrite_bag(src, bag, frames=sc.frames, transform=sc.transform, loops=sc.loops)
    good = dict(enumerate(_looped_stamps(src, sc.loops)[: sc.frames]))
    bad_stamps = {good[k] for k in sc.bad_frames if k in good}
    if sc.name.startswith("stamps"):  # the bad frames went in under other stamps
        now = _cam0_stamps_by_frame(bag)
        bad_stamps = {now[k] for k in sc.bad_frames if k in now} - {good[k] for k in range(sc.frames)
                                                                      if k not in sc.bad_frames}
    if single_process is None:
        single_process = sc.rate == 0
    extra = (*(("--single-process",) if single_process else ()), *(("--rate", f"{sc.rate:g}") if sc.rate else ()),
             *sc.extra)
    t0 = time.monotonic()
    code, out = _cli(_localize_args(maps, bag, run, extra), run.parent / f"{sc.slug}.log")
    scenario = sc.name + (f" (--rate {sc.rate:g}, multi-process, lap 3 of {sc.loops})" if sc.rate > 0 else "")
    row = judge_run(FaultRow(group="bad input" if sc.rate == 0 else "gap", scenario=scenario, expected=sc.expected),
                    run, bag, code, out, bad_stamps=bad_stamps, must_not_pose=sc.must_not_pose)
    row.details["wall_s"] = round(time.monotonic() - t0, 1)
    if sc.resume_frame is not None and row.details.get("exit_code") is not None:
        from_stamp = good.get(sc.resume_frame, max(good.values()))
        poses = read_tum(run / "poses.tum") if (run / "poses.tum").is_file() else {}
        later = sum(1 for s in poses if s >= from_stamp)
        row.details["posed_from_resume_frame"] = later
        row.observed += f"; {later} frames posed from frame {sc.resume_frame} on"
        row.ok = row.ok and later > 0
    return row


# ---------------------------------------------------------------------------- bad files (refused up front)


def _bad_bags(src: Path, work: Path, want: Callable[[str], bool] = lambda name: True) -> list[tuple[str, Path]]:
    """(name, bag dir) of bags that must be refused before the graph starts (those `want` picks)."""
    root = work / "bad_bags"
    shutil.rmtree(root, ignore_errors=True)
    root.mkdir(parents=True)

    def truncate(d: Path) -> None:
        for f in d.glob("*.mcap"):
            data = f.read_bytes()
            f.write_bytes(data[: len(data) // 2])

    out = []
    for name, slug, make in (
            ("bag: empty (no messages)", "empty", lambda d: rewrite_bag(src, d, frames=0)),
            ("bag: truncated storage file", "truncated", lambda d: (shutil.copytree(src, d), truncate(d))),
            ("bag: metadata.yaml missing", "no_metadata",
             lambda d: (shutil.copytree(src, d), (d / "metadata.yaml").unlink())),
            ("bag: odometry only, no images", "odometry_only",
             lambda d: rewrite_bag(src, d, transform=_drop(FRAME_TOPICS)))):
        if want(name):
            make(root / slug)
            out.append((name, root / slug))
    return out


def _bad_maps(good: Path, work: Path, want: Callable[[str], bool] = lambda name: True) -> list[tuple[str, Path]]:
    """(name, map dir) of maps that must be refused before the graph starts (those `want` picks)."""
    root = work / "bad_maps"
    shutil.rmtree(root, ignore_errors=True)
    root.mkdir(parents=True)

    def biggest_array(d: Path) -> Path:
        return max((d / "arrays").rglob("*.npy"), key=lambda p: p.stat().st_size)

    def truncate(d: Path) -> None:
        f = biggest_array(d)
        f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])

    def flip(d: Path) -> None:
        f = biggest_array(d)
        data = bytearray(f.read_bytes())
        data[-100] ^= 0xFF
        f.write_bytes(bytes(data))

    def manifest(change: Callable[[dict[str, Any]], None] | None) -> Callable[[Path], None]:
        def edit(d: Path) -> None:
            path = d / "manifest.json"
            if change is None:
                path.write_text(path.read_text()[:50])
            else:
                m = json.loads(path.read_text())
                change(m)
                path.write_text(json.dumps(m))
        return edit

    out = []
    for name, edit in (
            ("map: directory missing", None),
            ("map: array file truncated", truncate),
            ("map: array bytes flipped (same size)", flip),
            ("map: other schema version", manifest(lambda m: m.update(schema_version=m["schema_version"] + 1))),
            ("map: of another place (anchor 900 km away)",
             manifest(lambda m: m["geodetic_anchor"].update(lat_deg=m["geodetic_anchor"]["lat_deg"] + 8.0))),
            ("map: manifest not JSON", manifest(None))):
        if not want(name):
            continue
        d = root / "".join(c if c.isalnum() else "_" for c in name)[:40]
        if edit is not None:
            shutil.copytree(good, d)
            edit(d)
        out.append((name, d))
    return out


def run_refusal_rows(src: Path, maps: Sequence[Path], work: Path, *, only: Sequence[str] = ()) -> list[FaultRow]:
    """Bad bags and maps (all, or the names in `only`): ``cyberloc localize`` must exit 2 with an error naming
    the file, start nothing."""
    def want(name: str) -> bool:
        return not only or name in only

    rows = []
    cases = [(name, bag, list(maps)) for name, bag in _bad_bags(src, work, want)]
    good_bag = work / "bags" / "good"
    if not good_bag.is_dir():
        rewrite_bag(src, good_bag, frames=FRAMES)
    cases += [(name, good_bag, [*maps[:1], bad]) for name, bad in _bad_maps(maps[-1], work, want)]
    for name, bag, map_dirs in cases:
        run = work / "runs" / ("refuse_" + "".join(c if c.isalnum() else "_" for c in name)[:40])
        t0 = time.monotonic()
        code, out = _cli(_localize_args(map_dirs, bag, run), run.parent / f"{run.name}.log", timeout_s=300)
        error = next((ln for ln in out.splitlines() if "error" in ln.lower()), out.strip()[-200:])
        named = str(bag) in error or any(str(m) in error for m in map_dirs)
        started = (run / "logs" / "retrieval.log").is_file()
        poses = (run / "poses.tum").is_file() and bool((run / "poses.tum").read_text().strip())
        row = FaultRow(group="bad file", scenario=name, expected="exit 2, error names the file and the fix; "
                       "no node started, no pose", frames_in=0, poses_out=int(poses), accounted=0)
        row.observed = f"exit {code}; {'graph started; ' if started else ''}{error.strip()[:220]}"
        row.fabricated = int(poses)
        row.ok = code == 2 and named and not started and not poses
        row.details = {"exit_code": code, "error": error, "error_line": error, "names_file": named,
                       "graph_started": started, "wall_s": round(time.monotonic() - t0, 1)}
        rows.append(row)
    return rows


def _wrong_shape_onnx(path: Path) -> Path:
    """A tiny ONNX 'extractor' whose input is (1, 3, 32, 32) RGB, not the (1, 1, H, W) the pipeline feeds."""
    import onnx
    from onnx import TensorProto, helper

    x = helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, 32, 32])
    kp = helper.make_tensor_value_info("keypoints", TensorProto.FLOAT, None)
    desc = helper.make_tensor_value_info("descriptors", TensorProto.FLOAT, None)
    nodes = [helper.make_node("Identity", ["image"], ["keypoints"]), helper.make_node("Identity", ["image"],
                                                                                      ["descriptors"])]
    model = helper.make_model(helper.make_graph(nodes, "wrong_shape", [x], [kp, desc]),
                              opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    onnx.save(model, str(path))
    return path


def run_onnx_row(src: Path, work: Path) -> FaultRow:
    """An ONNX feature model with the wrong input shape: FeatureError naming the model and both shapes."""
    from cyberloc_ros.features import FeatureConfig, FeatureError, make_extractor, preprocess
    from msg_bridges import image_to_numpy

    row = FaultRow(group="bad file", scenario="ONNX model: wrong input shape (1,3,32,32)",
                   expected="FeatureError naming the model and the shapes; no features, no pose", frames_in=1)
    model = _wrong_shape_onnx(work / "wrong_shape.onnx")
    ts = _typestore()
    with iter_raw_messages(src, topics=[IMAGE0]) as stream:
        msg = next(iter(stream))
    image = np.ascontiguousarray(image_to_numpy(ts.deserialize_cdr(msg.data, msg.msgtype)))
    try:
        cfg = FeatureConfig(extractor="onnx", onnx_path=str(model))
        feats = make_extractor(cfg).extract(preprocess(image, cfg.preprocess))
        row.observed = f"no error: {len(feats.keypoints) if hasattr(feats, 'keypoints') else '?'} features"
        row.poses_out = 0
    except FeatureError as err:
        row.observed = f"FeatureError: {err}"[:240]
        row.ok = str(model) in str(err)
        row.poses_out, row.accounted = 0, 1
    return row


# ---------------------------------------------------------------------------- faults, overload, determinism


# Kills and stalls: at rate 0 on a 24-frame window, at the recorded rate on REAL_RATE_LOOPS laps of the query.
KILL_NODES = ("retrieval", "matcher", "pnp", "consensus", "refiner")
KEYFRAME_NODES = ("retrieval", "matcher", "pnp")  # killed the moment a keyframe is asked (it is then outstanding)
KILL_WINDOW: int | None = None  # the whole tiny query (31 frames; keyframes at rate 0 on frames 0, 4, 14, 24)
KILL_FRAME = 8  # the first keyframe asked (or frame finished) at or after this frame of the window, in lap 2 at rate 1
REAL_RATE_LOOPS = 6  # laps of the 3.1 s tiny query: about 19 s of replay, room for a restart (5-10 s) and after
STALL_S = 5.0


def _window(src: Path, work: Path, frames: int | None) -> Path:
    bag = work / "bags" / (f"window{frames}" if frames is not None else "whole")
    if not bag.is_dir():
        rewrite_bag(src, bag, frames=frames)
    return bag


def _trigger_stamp(bag: Path, frame: int, rate: float) -> int:
    """The stamp of `frame` of the bag, in the second lap of the looped replay at a real rate."""
    stamps = _cam0_stamps_by_frame(bag)
    stamp = stamps[min(frame, len(stamps) - 1)]
    if rate > 0:
        s = bag_summary(bag)
        stamp += loop_shift_ns(s, s.start_ns or 0, None, IMAGE_TOPICS[0])
    return stamp


def _rate_args(rate: float) -> tuple[str, ...]:
    return ("--rate", f"{rate:g}", "--loops", str(REAL_RATE_LOOPS)) if rate > 0 else ()


def _where(rate: float, frames: int | None) -> str:
    n = "the whole query" if frames is None else f"{frames} frames"
    return f"--rate {rate:g}, {REAL_RATE_LOOPS} laps of {n}" if rate > 0 else f"--rate 0, {n}"


def _recovery_text(rec: Any) -> str:
    def s(v: float | None) -> str:
        return "never" if v is None else f"{v:.1f} s"
    return (f"recovery: next new pose {s(rec.next_pose_s)}, node back {s(rec.node_back_s)}, next keyframe result "
            f"{s(rec.next_keyframe_result_s)} after the fault")


def run_kill_row(node: str, src: Path, maps: Sequence[Path], work: Path, *, rate: float = 0.0,
                 frames: int | None = KILL_WINDOW, at_frame: int = KILL_FRAME,
                 stall_timeout_s: float = 20.0) -> FaultRow:
    """SIGKILL one node process at a chosen instant: the pnp, retrieval and matcher nodes the moment a keyframe
    is asked (so it is outstanding), the consensus and refiner nodes when a frame is finished (the refiner's
    window then holds the frames before it). The orchestrator restarts it, the graph resumes, every frame is
    accounted for; the row reports whether a keyframe was outstanding and the recovery times."""
    from cyberloc_ros.bench.injection import Injection, run_observed

    bag = _window(src, work, frames)
    run = work / "runs" / f"kill_{node}_rate{rate:g}"
    shutil.rmtree(run, ignore_errors=True)
    on = "keyframe" if node in KEYFRAME_NODES else "done"
    inj = Injection(action="kill", target=node, on=on, min_stamp_ns=_trigger_stamp(bag, at_frame, rate))
    obs = run_observed(_localize_args(maps, bag, run, _rate_args(rate), isolated=False,
                                      stall_timeout_s=stall_timeout_s), run.parent / f"{run.name}.log", inj)
    when = (f"the moment the pnp node asks for a keyframe (at or after frame {at_frame})" if on == "keyframe" else
            f"when frame {at_frame} is finished" + (" (its 30-frame window holding the frames before it)"
                                                     if node == "refiner" else " (its window holding the next frames)"))
    where = _where(rate, frames)
    row = judge_run(FaultRow(group="kill", scenario=f"SIGKILL the {node} node {when} ({where})",
                             expected="restarted (up to 3 restarts, 0.5 s back-off), others keep running; frames in "
                                      "the gap failed or lost and counted; a keyframe asked after the restart is "
                                      "answered and new frames are posed" + ("; the kill lands with a keyframe "
                                                                            "outstanding" if on == "keyframe" else "")),
                    run, bag, obs.code, obs.output)
    rec = obs.record
    recovery = (obs.timeline.recovery(rec.t_s, node=f"cyberloc_{node}", after_stamp_ns=rec.event_stamp_ns)
                if rec.t_s is not None else None)
    restarts = row.details.get("restarts", [])
    restarted = any(e.get("node") == node and e.get("event") == "restarted" for e in restarts)
    others = [e for e in restarts if e.get("node") != node]
    outstanding = rec.outstanding_keyframes
    # for a keyframe trigger: was the very keyframe whose request set it off still unanswered at the kill
    trigger_outstanding = rec.event_stamp_ns is not None and rec.event_stamp_ns in outstanding
    row.details.update(injection=rec.to_dict(), restarted=restarted, other_restarts=others,
                       recovery=recovery.to_dict() if recovery else None,
                       keyframe_outstanding_at_kill=bool(outstanding),
                       triggering_keyframe_outstanding=trigger_outstanding, domain_id=obs.domain_id)
    fired = rec.fired and rec.error is None and rec.t_s is not None
    row.observed = ("; ".join(filter(None, [
        f"killed pid {rec.pid} at frame stamp {rec.event_stamp_ns} after {rec.frames_done_before} frames finished"
        if fired else f"NOT killed ({rec.error or 'trigger never seen'})",
        (f"keyframes outstanding at the kill: {len(outstanding)}"
         + (f" (the one just asked: {'yes' if trigger_outstanding else 'NO'})" if on == "keyframe" else "")
         if fired else None),
        "restarted" if restarted else "NOT restarted", f"other restarts {len(others)}" if others else None,
        _recovery_text(recovery) if recovery else None])) + "; " + row.observed)
    recovered = (recovery is not None and recovery.next_pose_s is not None and recovery.node_back_s is not None
                 and (node not in KEYFRAME_NODES or recovery.next_keyframe_result_s is not None))
    row.ok = (row.ok and fired and restarted and not others and recovered
              and (on != "keyframe" or trigger_outstanding))
    return row


def run_stall_row(src: Path, maps: Sequence[Path], work: Path, *, rate: float = 0.0,
                  frames: int | None = KILL_WINDOW,
                  at_frame: int = KILL_FRAME, stall_s: float = STALL_S) -> FaultRow:
    """Stop the replay process (SIGSTOP) for `stall_s` when frame `at_frame` is finished, then resume it.

    At rate 0 the output must not change at all (poses.tum byte-identical to an unstalled run of the same
    bag); at a real rate the frames due meanwhile are dropped at the replay and counted, and new frames are
    posed after it."""
    from cyberloc_ros.bench.injection import Injection, run_observed

    bag = _window(src, work, frames)
    run = work / "runs" / f"stall_replay_rate{rate:g}"
    shutil.rmtree(run, ignore_errors=True)
    inj = Injection(action="stall", target="replay", on="done", min_stamp_ns=_trigger_stamp(bag, at_frame, rate),
                    stall_s=stall_s)
    obs = run_observed(_localize_args(maps, bag, run, _rate_args(rate), isolated=False), run.parent / f"{run.name}.log",
                       inj)
    where = _where(rate, frames)
    expected = ("no frame lost, no timeout fired; poses.tum byte-identical to an unstalled run" if rate == 0 else
                "frames due during the stall dropped at the replay and counted; new frames posed after it")
    row = judge_run(FaultRow(group="stall", scenario=f"replay stalled (SIGSTOP) for {stall_s:g} s after frame "
                             f"{at_frame}, then resumed ({where})", expected=expected), run, bag, obs.code, obs.output)
    rec = obs.record
    fired = rec.fired and rec.error is None and rec.t_resumed_s is not None
    recovery = obs.timeline.recovery(rec.t_resumed_s) if fired else None
    row.details.update(injection=rec.to_dict(), recovery=recovery.to_dict() if recovery else None)
    parts = [f"replay stopped at frame stamp {rec.event_stamp_ns} for {(rec.t_resumed_s - rec.t_s):.1f} s" if fired
             else f"NOT stalled ({rec.error or 'trigger never seen'})"]
    if recovery is not None:
        parts.append(f"first new pose {'never' if recovery.next_pose_s is None else f'{recovery.next_pose_s:.1f} s'}"
                     " after the replay resumed")
    same = True
    if rate == 0:
        ref = work / "runs" / "stall_reference_rate0"
        shutil.rmtree(ref, ignore_errors=True)
        code, out = _cli(_localize_args(maps, bag, ref), ref.parent / f"{ref.name}.log")
        digests = [hashlib.sha256((r / "poses.tum").read_bytes()).hexdigest() if (r / "poses.tum").is_file() else None
                   for r in (run, ref)]
        same = digests[0] is not None and digests[0] == digests[1]
        row.details.update(sha256=digests, reference_exit_code=code)
        parts.append(f"poses.tum {'identical to' if same else 'DIFFERENT from'} the unstalled run's")
        timeouts = int(((row.details.get("replay") or {}).get("ack_timeouts")) or 0)
        parts.append(f"replay ack timeouts {timeouts}")
        same = same and timeouts == 0
    row.observed = "; ".join(parts) + "; " + row.observed
    row.ok = row.ok and fired and same and recovery is not None and recovery.next_pose_s is not None
    return row


def run_determinism_row(src: Path, maps: Sequence[Path], work: Path, *, frames: int = FRAMES,
                        single_process: bool = False) -> FaultRow:
    """Two ``--rate 0`` runs of one bag: byte-identical poses.tum."""
    bag = work / "bags" / f"window{frames}"
    if not bag.is_dir():
        rewrite_bag(src, bag, frames=frames)
    mode = "single-process" if single_process else "multi-process"
    digests, rows = [], []
    for i in (1, 2):
        run = work / "runs" / f"determinism_{mode}_{i}"
        shutil.rmtree(run, ignore_errors=True)
        code, out = _cli(_localize_args(maps, bag, run, ("--single-process",) if single_process else ()),
                         run.parent / f"{run.name}.log")
        rows.append(judge_run(FaultRow(group="determinism", scenario="", expected=""), run, bag, code, out))
        tum = run / "poses.tum"
        digests.append(hashlib.sha256(tum.read_bytes()).hexdigest() if tum.is_file() else None)
    row = FaultRow(group="determinism", scenario=f"restart the whole graph on the same bag ({mode}, --rate 0, "
                   "twice)", expected="byte-identical poses.tum", frames_in=rows[-1].frames_in,
                   poses_out=rows[-1].poses_out, accounted=rows[-1].accounted,
                   silent_losses=max(r.silent_losses for r in rows), fabricated=max(r.fabricated for r in rows))
    same = digests[0] is not None and digests[0] == digests[1]
    row.observed = (f"poses.tum sha256 {'identical' if same else 'DIFFERENT'} ({digests[0][:12] if digests[0] else None}"
                    f" vs {digests[1][:12] if digests[1] else None}); runs: {rows[0].observed} | {rows[1].observed}")
    row.ok = same and all(r.ok for r in rows)
    row.details = {"sha256": digests, "runs": [r.to_dict() for r in rows]}
    return row


# Overload: how long a full run replays per rate, and when the graph's total RSS counts as flat.
OVERLOAD_MIN_REPLAY_S = 180.0
OVERLOAD_QUICK_LOOPS = 4
RSS_WARMUP_S = 60.0  # caches fill and maps page in first: ignore max(this, RSS_WARMUP_FRACTION of the run)
RSS_WARMUP_FRACTION = 1 / 3
RSS_MIN_SAMPLES = 30  # post-warm-up samples (about 1 s apart) below which nothing is claimed
RSS_MAX_DRIFT_MB = 50.0  # bounded: median of the last post-warm-up quarter minus median of the first
RSS_MAX_SLOPE_MB_PER_MIN = 10.0  # not still growing: Theil-Sen slope over the last half of the post-warm-up part
# Why the last half: under overload the graph takes a pseudo-random subset of the looped bag's views, and the
# first time it meets a view its LRU caches and mapped map pages grow by a bounded step (seen: +19 MiB in the
# matcher 110 s in). A leak keeps growing in any window; a step that is over does not. Theil-Sen, not least
# squares: a few transient bursts of one process's working set swing a least-squares slope by MiB/min.
LATENCY_MAX_S = 60.0


def _theil_sen_per_min(t_s: np.ndarray, mb: np.ndarray) -> float:
    """Median of the pairwise slopes (MiB/min)."""
    i, j = np.triu_indices(len(t_s), k=1)
    dt = (t_s[j] - t_s[i]) / 60.0
    ok = dt > 0
    return float(np.median((mb[j][ok] - mb[i][ok]) / dt[ok]))


@dataclass(frozen=True, kw_only=True)
class RssVerdict:
    """Whether the graph's total RSS stayed flat after warm-up, from (seconds, MiB) samples."""

    samples: int
    warmup_s: float
    post_warmup_samples: int
    drift_mb: float | None  # median of the last post-warm-up quarter minus median of the first
    slope_mb_per_min: float | None  # Theil-Sen over the whole post-warm-up part
    tail_slope_mb_per_min: float | None  # Theil-Sen over its last half: what "still growing" is judged on
    lsq_slope_mb_per_min: float | None  # least squares over the whole post-warm-up part, for reference
    judged: bool
    flat: bool | None  # None when not judged

    def describe(self) -> str:
        """One line for the faults table."""
        if not self.judged:
            return (f"RSS drift not judged (replay too short: {self.post_warmup_samples} samples after a "
                    f"{self.warmup_s:.0f} s warm-up, {RSS_MIN_SAMPLES} needed)")
        return (f"RSS after a {self.warmup_s:.0f} s warm-up ({self.post_warmup_samples} samples): drift "
                f"{self.drift_mb:+.1f} MiB (last vs first quarter), slope {self.tail_slope_mb_per_min:+.2f} "
                f"MiB/min over the last half (whole: {self.slope_mb_per_min:+.2f} Theil-Sen, "
                f"{self.lsq_slope_mb_per_min:+.2f} least squares) (flat: drift < {RSS_MAX_DRIFT_MB:g} MiB and "
                f"last-half slope < {RSS_MAX_SLOPE_MB_PER_MIN:g} MiB/min): {'flat' if self.flat else 'GROWING'}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return dict(self.__dict__)


def judge_rss(series: Sequence[Sequence[float]], *, warmup_s: float = RSS_WARMUP_S,
              warmup_fraction: float = RSS_WARMUP_FRACTION, min_samples: int = RSS_MIN_SAMPLES,
              max_drift_mb: float = RSS_MAX_DRIFT_MB,
              max_slope_mb_per_min: float = RSS_MAX_SLOPE_MB_PER_MIN) -> RssVerdict:
    """Judge RSS after warm-up: bounded (quarter medians) and not still growing (Theil-Sen over the last half)."""
    t = np.asarray([float(p[0]) for p in series], np.float64)
    mb = np.asarray([float(p[1]) for p in series], np.float64)
    cut = max(warmup_s, warmup_fraction * (float(t[-1]) if len(t) else 0.0))
    keep = t >= cut
    t_post, mb_post = t[keep], mb[keep]
    n = len(t_post)
    if n < min_samples:
        return RssVerdict(samples=len(t), warmup_s=cut, post_warmup_samples=n, drift_mb=None,
                          slope_mb_per_min=None, tail_slope_mb_per_min=None, lsq_slope_mb_per_min=None,
                          judged=False, flat=None)
    q = n // 4
    drift = float(np.median(mb_post[-q:]) - np.median(mb_post[:q]))
    slope = _theil_sen_per_min(t_post, mb_post)
    tail = _theil_sen_per_min(t_post[n // 2:], mb_post[n // 2:])
    lsq = float(np.polyfit(t_post / 60.0, mb_post, 1)[0])
    return RssVerdict(samples=len(t), warmup_s=cut, post_warmup_samples=n, drift_mb=round(drift, 1),
                      slope_mb_per_min=round(slope, 3), tail_slope_mb_per_min=round(tail, 3),
                      lsq_slope_mb_per_min=round(lsq, 3), judged=True,
                      flat=drift < max_drift_mb and tail < max_slope_mb_per_min)


def view_coverage(report: Mapping[str, Any]) -> dict[str, Any]:
    """Which of the looped bag's views (frame positions within a loop) the graph processed, and when first.

    A view's first visit is when caches grow; the time is its replay time, (stamp - start) / rate.
    """
    replay = report.get("replay") or {}
    start, shift, rate = replay.get("start_ns"), int(replay.get("loop_shift_ns") or 0), float(report.get("rate") or 0)
    if start is None or shift <= 0:
        return {}
    first: dict[int, float] = {}
    for f in report.get("frames", []):
        offset = int(f["stamp_ns"]) - int(start)
        view = offset % shift
        if view not in first:
            first[view] = offset / 1e9 / rate if rate > 0 else float("nan")
    return {"views_processed": len(first),
            "last_new_view_s": round(max(first.values()), 1) if first else None}


def overload_loops(src: Path, rate: float, *, min_replay_s: float = OVERLOAD_MIN_REPLAY_S) -> int:
    """Loops of bag `src` so that the replay at `rate` lasts at least `min_replay_s` of wall time."""
    s = bag_summary(src)
    loop_s = loop_shift_ns(s, s.start_ns or 0, None, IMAGE_TOPICS[0]) / 1e9
    return max(1, math.ceil(min_replay_s * rate / loop_s))


def run_overload_row(rate: float, src: Path, maps: Sequence[Path], work: Path, *, loops: int,
                     require_rss: bool = True) -> FaultRow:
    """Replay `loops` laps of `src` at `rate` x the recorded speed: bounded queues, every drop counted, RSS flat
    after warm-up, latency bounded. Without `require_rss` a replay too short to judge memory is not failed."""
    run = work / "runs" / f"overload_{rate:g}x"
    shutil.rmtree(run, ignore_errors=True)
    t0 = time.monotonic()
    code, out = _cli(_localize_args(maps, src, run, ("--rate", f"{rate:g}", "--loops", str(loops))),
                     run.parent / f"{run.name}.log", timeout_s=900.0 + 2 * OVERLOAD_MIN_REPLAY_S)
    wall = time.monotonic() - t0
    row = judge_run(FaultRow(group="overload", scenario=f"replay at {rate:g}x the recorded 10 Hz "
                             f"({loops} loops of the bag, stamps shifted per loop)",
                             expected="frames due while 2 are in the graph dropped at the replay and counted, "
                                      "queues bounded (a frame lost in one is reported lost), RSS flat after "
                                      f"warm-up, latency of what is processed bounded (max < {LATENCY_MAX_S:g} s)"),
                    run, src, code, out)
    report = json.loads((run / "report.json").read_text()) if (run / "report.json").is_file() else {}
    series = report.get("rss_total_mb_series", [])
    rss = judge_rss(series)
    # which process would grow: each one's post-warm-up slope (judged with the total's warm-up cut)
    per_process = {name: judge_rss(s, warmup_s=rss.warmup_s, warmup_fraction=0.0)
                   for name, s in (report.get("rss_mb_series_by_process") or {}).items() if s}
    slopes = {name: v.tail_slope_mb_per_min for name, v in per_process.items() if v.judged}
    views = view_coverage(report)
    lat = report.get("latency_s", {})
    replay = report.get("replay") or {}
    taken = int((report.get("diagnostics") or {}).get("cyberloc_retrieval", {}).get("frames_in", 0))
    at_replay = int(report.get("frames_dropped", 0))
    at_queue = (row.frames_in or 0) - taken
    peak = (report.get("peak_rss_mb") or {}).get("total")
    row.details.update(loops=loops, loop_shift_ns=replay.get("loop_shift_ns"), replay_wall_s=replay.get("wall_time_s"),
                       run_wall_s=round(wall, 1), rss=rss.to_dict(), rss_series=series,
                       rss_slope_mb_per_min_by_process=slopes,
                       rss_drift_mb_by_process={n: v.drift_mb for n, v in per_process.items() if v.judged},
                       rss_whole_slope_mb_per_min_by_process={n: v.slope_mb_per_min for n, v in per_process.items()
                                                              if v.judged},
                       view_coverage=views,
                       taken_by_retrieval=taken,
                       dropped_at_replay=at_replay, dropped_at_entry_queue=at_queue, peak_total_rss_mb=peak)
    row.observed = (f"{loops} loops replayed in {_r(replay.get('wall_time_s'))} s (run {wall:.0f} s); replay dropped "
                    f"{at_replay} frames due while 2 were in the graph (counted); retrieval took {taken} of the "
                    f"{row.frames_in} published ({at_queue} dropped at its bounded queue, reported lost); "
                    f"{rss.describe()}"
                    + (f" (steepest process in the last half: {max(slopes, key=slopes.__getitem__)} "
                       f"{max(slopes.values()):+.2f} MiB/min)" if slopes else "")
                    + (f"; the graph met {views['views_processed']} distinct views of the loop, the last new one "
                       f"{views['last_new_view_s']} s into the replay" if views else "")
                    + f"; peak RSS {peak} MiB; latency p95 {_r(lat.get('p95'))} s max "
                    f"{_r(lat.get('max'))} s; " + row.observed)
    bounded = lat.get("max") is not None and lat["max"] < LATENCY_MAX_S
    memory_ok = rss.flat is True if (rss.judged or require_rss) else True
    row.ok = row.ok and bounded and memory_ok
    return row


def _r(v: Any) -> Any:
    return None if v is None else round(float(v), 2)


# ---------------------------------------------------------------------------- the benchmark


GROUPS = ("files", "inputs", "gaps", "kill", "stall", "determinism", "overload")
TIMING_RATES = (0.0, 1.0)  # rows about timing (kills, stalls, gaps) run paced and at the recorded rate


def format_table(rows: Sequence[FaultRow]) -> str:
    """The markdown table: row, expectation, observed (with the frame accounting), verdict."""
    lines = ["| row | expectation | observed | verdict |", "|---|---|---|---|"]
    for r in rows:
        counts = (f"in {r.frames_in}, posed {r.poses_out}, accounted {r.accounted}, silent losses {r.silent_losses}, "
                  f"fabricated {r.fabricated}")
        obs = f"{counts}; {r.observed}".replace("|", "/").replace("\n", " ")
        lines.append(f"| {r.group}: {r.scenario} | {r.expected} | {obs} | {'pass' if r.ok else 'FAIL'} |")
    return "\n".join(lines)


def _write(out_dir: Path, rows: Sequence[FaultRow], *, done: bool) -> None:
    from cyberloc_ros.bench.provenance import write_result

    table = format_table(rows)
    passed = sum(r.ok for r in rows)
    summary = {"rows_total": len(rows), "rows_passed": passed, "complete": done,
               "silent_losses": sum(r.silent_losses for r in rows), "fabricated": sum(r.fabricated for r in rows)}
    write_result(out_dir / "faults.json", {"summary": summary, "rows": [r.to_dict() for r in rows]},
                 title="Fault matrix (cyberloc bench faults)",
                 markdown=f"{passed} of {len(rows)} rows pass; silent losses {summary['silent_losses']}, "
                          f"fabricated poses {summary['fabricated']}.\n\n{table}")
    (out_dir / "faults.md").write_text(f"# cyberloc bench faults\n\n{passed} of {len(rows)} rows pass.\n\n{table}\n")


def run_faults_benchmark(out_dir: Path, data_dir: Path, *, quick: bool = False,
                         only: Sequence[str] = ()) -> list[FaultRow]:
    """Run the matrix on the tiny synthetic scene; write faults.md and faults.json (with provenance) into `out_dir`.

    Timing rows (node kills, replay stalls, odometry and image gaps) run at --rate 0 and at the recorded rate
    with the default tracking mode; `quick` kills only the pnp node, stalls only at the recorded rate, skips
    the real-rate gaps and overloads for a few loops."""
    from cyberloc_ros.bench.data import prepare_synthetic

    unknown = [g for g in only if g not in GROUPS]
    if unknown:
        raise ValueError(f"fault groups {unknown}: choose from {', '.join(GROUPS)}")
    data = prepare_synthetic(data_dir, "tiny", progress=False)
    src, maps = data.bags[data.query], list(data.maps)
    work = out_dir / "work"
    work.mkdir(parents=True, exist_ok=True)
    rows: list[FaultRow] = []

    def want(group: str) -> bool:
        return not only or group in only

    def emit(row: FaultRow) -> None:
        rows.append(row)
        print(f"[{'pass' if row.ok else 'FAIL'}] {row.group}: {row.scenario}: {row.observed[:200]}", flush=True)
        _write(out_dir, rows, done=False)

    if want("files"):
        for row in run_refusal_rows(src, maps, work):
            emit(row)
        emit(run_onnx_row(src, work))
    if want("inputs"):
        for sc in bag_scenarios():
            emit(run_bag_scenario(sc, src, maps, work))
    if want("gaps") and not quick:
        for sc in gap_scenarios(rate=1.0):
            emit(run_bag_scenario(sc, src, maps, work))
    if want("kill"):
        for rate in TIMING_RATES:
            for node in (("pnp",) if quick else KILL_NODES):
                emit(run_kill_row(node, src, maps, work, rate=rate))
    if want("stall"):
        for rate in ((1.0,) if quick else TIMING_RATES):
            emit(run_stall_row(src, maps, work, rate=rate))
    if want("determinism"):
        emit(run_determinism_row(src, maps, work))
    if want("overload"):
        for rate in (2.0, 4.0):
            loops = OVERLOAD_QUICK_LOOPS if quick else overload_loops(src, rate)
            emit(run_overload_row(rate, src, maps, work, loops=loops, require_rss=not quick))
    _write(out_dir, rows, done=True)
    print("\n" + format_table(rows))
    print(f"\n{sum(r.ok for r in rows)} of {len(rows)} rows pass; wrote {out_dir / 'faults.md'} and "
          f"{out_dir / 'faults.json'}")
    return rows
