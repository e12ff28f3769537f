"""The frame ledger of a run: every query frame accounted for (received, localized, failed with reason).

Wall-clock times of when each frame's image, pose and completion were seen give end-to-end
latency (image-to-pose) and throughput; per-stage times come from the nodes' diagnostics.
"""
from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cyberloc_ros.sync import StampGate

__all__ = ["FrameEntry", "FrameLedger"]

# Stamps remembered to pair a refused image with its camera_info (either may come first).
PAIRING_MEMORY = 512


@dataclass
class FrameEntry:
    """What happened to one frame."""

    stamp_ns: int
    image_wall_s: float | None = None
    pose_wall_s: float | None = None
    done_wall_s: float | None = None
    map_from_cam0: np.ndarray | None = None
    covariance_ros: np.ndarray | None = None
    failure: str | None = None
    backfilled: bool = False  # its pose came after the graph had finished it without one (refiner backfill)


@dataclass
class FrameLedger:
    """Per-stamp records, filled by the collector as messages arrive."""

    entries: dict[int, FrameEntry] = field(default_factory=dict)
    stage_times_s: dict[str, list[float]] = field(default_factory=dict)
    # node name -> the latest counters of its /diagnostics (errors_*, sync_*, frames_*, ...); a restarted
    # node starts from zero, so `node_counters_before_restart` keeps what the earlier instances counted.
    node_counters: dict[str, dict[str, str]] = field(default_factory=dict)
    # node name -> {topic: subscriptions its publisher of that topic has matched} (latest /diagnostics)
    node_matched: dict[str, dict[str, int]] = field(default_factory=dict)
    # node name -> {topic: publishers its subscription of that topic has matched} (latest /diagnostics)
    node_subscribed: dict[str, dict[str, int]] = field(default_factory=dict)
    # node name -> when (time.monotonic()) its latest /diagnostics arrived: the run waits for one more round
    # after the last frame, so the report's counters include that frame's work
    node_reported_s: dict[str, float] = field(default_factory=dict)
    # images the graph's entry rejects by stamp (the retrieval node applies the same StampGate)
    rejected: list[dict[str, Any]] = field(default_factory=list)
    gate: StampGate = field(default_factory=StampGate)
    # Images refused for their content (see malformed_image) that no camera_info of theirs has paired yet:
    # not frames of the run, e.g. another publisher's garbage on the image topic.
    unpaired_rejections: int = 0
    _info_stamps: OrderedDict[int, None] = field(default_factory=OrderedDict, repr=False)
    _refused: OrderedDict[int, str] = field(default_factory=OrderedDict, repr=False)
    _paired: OrderedDict[int, None] = field(default_factory=OrderedDict, repr=False)

    def _entry(self, stamp_ns: int) -> FrameEntry:
        e = self.entries.get(stamp_ns)
        if e is None:
            e = self.entries[stamp_ns] = FrameEntry(stamp_ns=stamp_ns)
        return e

    def image(self, stamp_ns: int, wall_s: float) -> None:
        """The query image of `stamp_ns` entered the graph (or was rejected by its stamp)."""
        reason = self.gate.admit(stamp_ns)
        if reason is not None:
            self.rejected.append({"stamp_ns": int(stamp_ns), "status": "rejected", "failure": reason})
            return
        e = self._entry(stamp_ns)
        if e.image_wall_s is None:
            e.image_wall_s = wall_s
        stamp = int(stamp_ns)
        self._refused.pop(stamp, None)
        if self._paired.pop(stamp, "absent") is None:
            # a refused image of this stamp came first (another publisher's, with a copied stamp): the frame is
            # this one, so that refusal was not a frame of the run after all
            self.rejected = [r for r in self.rejected if not (r["stamp_ns"] == stamp and r.get("refused"))]
            self.unpaired_rejections += 1

    def malformed_image(self, stamp_ns: int | None, failure: str) -> None:
        """The graph's entry refused an image for its content (encoding, size, layout, CDR) before its stamp.

        It is a rejected frame of the run once a valid camera_info with the same stamp has come too (a
        recording publishes one with every image) and no image of that stamp entered the graph; until
        then it counts as ``unpaired_rejections``, so another process's garbage on the image topic is
        not taken for frames of the replayed bag.
        """
        self.unpaired_rejections += 1
        if stamp_ns is None or int(stamp_ns) in self.entries or int(stamp_ns) in self._paired:
            return
        stamp = int(stamp_ns)
        if stamp in self._info_stamps:
            self._pair(stamp, failure)
        else:
            self._refused[stamp] = failure
            _trim(self._refused)

    def camera_info(self, stamp_ns: int) -> None:
        """A valid camera_info of the query camera with this stamp was seen."""
        stamp = int(stamp_ns)
        self._info_stamps[stamp] = None
        _trim(self._info_stamps)
        failure = self._refused.pop(stamp, None)
        if failure is not None and stamp not in self.entries and stamp not in self._paired:
            self._pair(stamp, failure)

    def _pair(self, stamp: int, failure: str) -> None:
        self.unpaired_rejections -= 1
        self._paired[stamp] = None
        _trim(self._paired)
        self.rejected.append({"stamp_ns": stamp, "status": "rejected", "failure": failure, "refused": True})

    def pose(self, stamp_ns: int, wall_s: float, map_from_cam0: np.ndarray, covariance_ros: np.ndarray | None) -> None:
        """A pose was published for `stamp_ns`."""
        e = self._entry(stamp_ns)
        if e.done_wall_s is not None and e.failure is not None and e.map_from_cam0 is None:
            e.backfilled = True
        e.pose_wall_s = wall_s
        e.map_from_cam0 = map_from_cam0
        e.covariance_ros = covariance_ros
        e.failure = None

    def done(self, stamp_ns: int, wall_s: float, failure: str | None = None) -> None:
        """The graph finished `stamp_ns` (with or without a pose)."""
        e = self._entry(stamp_ns)
        e.done_wall_s = wall_s
        if e.map_from_cam0 is None and failure:
            e.failure = failure

    def stage_time(self, stage: str, seconds: float) -> None:
        """A per-stage processing time reported by a node."""
        self.stage_times_s.setdefault(stage, []).append(float(seconds))

    def counters(self, node: str, values: dict[str, str]) -> None:
        """The latest diagnostic counters of `node` (summed over its restarts in `summary`)."""
        old = self.node_counters.get(node)
        if old is not None and _restarted(old, values):
            base = self._restart_base.setdefault(node, {})
            for k, v in old.items():
                if _is_int(v) and k != "pid":
                    base[k] = str(int(base.get(k, "0")) + int(v))
        self.node_counters[node] = dict(values)

    def counters_total(self) -> dict[str, dict[str, Any]]:
        """Every node's counters, summed over its process restarts (integers), other values as last seen."""
        out: dict[str, dict[str, Any]] = {}
        for node, values in sorted(self.node_counters.items()):
            base = self._restart_base.get(node, {})
            merged = {k: (int(v) + int(base.get(k, "0")) if _is_int(v) and k != "pid" else v)
                      for k, v in sorted(values.items())}
            out[node] = merged
        return out

    @property
    def _restart_base(self) -> dict[str, dict[str, str]]:
        base = self.__dict__.get("_base")
        if base is None:
            base = self.__dict__["_base"] = {}
        return base

    # The collector's thread adds entries while the run's thread counts them: count over a copy of the
    # values (one C-level step), so the dict never changes size under an iteration.
    @property
    def received(self) -> int:
        """Frames whose image was seen."""
        return sum(1 for e in list(self.entries.values()) if e.image_wall_s is not None)

    @property
    def finished(self) -> int:
        """Frames the graph finished."""
        return sum(1 for e in list(self.entries.values()) if e.done_wall_s is not None or e.pose_wall_s is not None)

    def poses(self) -> dict[int, np.ndarray]:
        """map_from_cam0 of every localized frame."""
        return {k: e.map_from_cam0 for k, e in sorted(self.entries.items()) if e.map_from_cam0 is not None}

    def summary(self, frames_published: int | None = None) -> dict[str, Any]:
        """Counts, latency p50/p95, throughput and the per-frame ledger (JSON-ready)."""
        lat = np.array([e.pose_wall_s - e.image_wall_s for e in self.entries.values()
                        if e.pose_wall_s is not None and e.image_wall_s is not None])
        live = np.array([e.pose_wall_s - e.image_wall_s for e in self.entries.values()
                         if e.pose_wall_s is not None and e.image_wall_s is not None and not e.backfilled])
        imgs = sorted(e.image_wall_s for e in self.entries.values() if e.image_wall_s is not None)
        ends = [e.done_wall_s or e.pose_wall_s for e in self.entries.values() if (e.done_wall_s or e.pose_wall_s)]
        span = (max(ends) - imgs[0]) if imgs and ends else 0.0
        frames = []
        for k, e in sorted(self.entries.items()):
            status = ("localized" if e.map_from_cam0 is not None else
                      "failed" if e.done_wall_s is not None else
                      "lost" if e.image_wall_s is not None else "unknown")
            frames.append({"stamp_ns": k, "status": status, "failure": e.failure if status != "localized" else None,
                           "latency_s": (round(e.pose_wall_s - e.image_wall_s, 4)
                                         if e.pose_wall_s is not None and e.image_wall_s is not None else None),
                           "backfilled": e.backfilled,
                           # 1-sigma of the published translation (map frame x, y, z; the covariance's diagonal)
                           "sigma_xyz_m": ([round(float(v), 5) for v in np.sqrt(np.maximum(
                               np.diag(np.asarray(e.covariance_ros, np.float64))[:3], 0.0))]
                               if status == "localized" and e.covariance_ros is not None else None)})
        counts = {s: sum(1 for f in frames if f["status"] == s) for s in ("localized", "failed", "lost", "unknown")}

        def pct(a: list[float] | np.ndarray, q: float) -> float | None:
            return float(np.percentile(a, q)) if len(a) else None

        return {
            "frames_published": frames_published,
            "frames_received": self.received,
            "frames_localized": counts["localized"],
            "frames_failed": counts["failed"],
            # frames published but never seen at all (neither image, nor pose, nor completion) are lost too
            "frames_rejected": len(self.rejected),
            # images refused for their content without a camera_info of their stamp: not frames of the bag
            "images_rejected_unpaired": self.unpaired_rejections,
            "frames_lost": counts["lost"] + max(0, (frames_published or 0) - len(self.entries) - len(self.rejected)),
            "latency_s": {"p50": pct(lat, 50), "p95": pct(lat, 95), "max": float(lat.max()) if len(lat) else None},
            # the same over the poses published with their frame (not backfilled ones)
            "latency_live_s": {"p50": pct(live, 50), "p95": pct(live, 95)},
            "frames_backfilled": sum(1 for e in self.entries.values() if e.backfilled),
            "throughput_fps": (self.finished / span) if span > 0 else None,
            "stage_time_s": {k: {"p50": pct(v, 50), "p95": pct(v, 95)} for k, v in self.stage_times_s.items()},
            "diagnostics": self.counters_total(),
            "frames": frames,
            "rejected": list(self.rejected),
        }


def _trim(d: OrderedDict) -> None:
    while len(d) > PAIRING_MEMORY:
        d.popitem(last=False)


def _is_int(v: str) -> bool:
    return v.lstrip("-").isdigit()


def _restarted(old: dict[str, str], new: dict[str, str]) -> bool:
    """Whether the counters come from a new process of the node (Diagnostics reports its pid)."""
    return "pid" in old and "pid" in new and old["pid"] != new["pid"]
