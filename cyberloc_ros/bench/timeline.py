"""A run seen from outside its graph: when each keyframe was asked and answered, each pose and each node process.

:class:`RunTimeline` is filled by :class:`cyberloc_ros.nodes.observer.ObserverNode` (a participant of
the run's ROS domain in the benchmarking process) and read by the fault rows of ``cyberloc bench
faults``: whether a keyframe was outstanding at the instant a node was killed, and how long the
graph took to recover. Times are ``time.monotonic()`` seconds of this host (the clock the fault
injector also reads). No ROS import: the timeline is tested without a graph.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Any

__all__ = ["Recovery", "RunTimeline"]


@dataclass(frozen=True, kw_only=True)
class Recovery:
    """How the graph came back after a fault at `t_fault_s` (None: not seen before the run ended)."""

    next_pose_s: float | None  # to the first pose of a frame newer than every frame posed before the fault
    next_pose_stamp_ns: int | None
    node_back_s: float | None  # to the first /diagnostics of the faulted node from a new process
    next_keyframe_result_s: float | None  # to the first full keyframe result for a keyframe asked after the fault
    poses_before: int
    poses_after: int  # poses of new frames (as for next_pose_s)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return dict(self.__dict__)


@dataclass
class RunTimeline:
    """Arrival times (monotonic seconds) of what a run's graph published; safe to fill from another thread."""

    images: dict[int, float] = field(default_factory=dict)  # stamp -> its cam0 image first seen (entered the graph)
    keyframes_asked: dict[int, float] = field(default_factory=dict)  # stamp -> first request seen
    keyframes_answered: dict[int, float] = field(default_factory=dict)  # stamp -> first full result seen
    poses: list[tuple[float, int]] = field(default_factory=list)  # (arrival, stamp), arrival order
    done: list[tuple[float, int]] = field(default_factory=list)  # (arrival, stamp) of /cyberloc/frame_done
    pids: dict[str, list[tuple[float, str]]] = field(default_factory=dict)  # node -> (first seen, pid) per process
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False, compare=False)

    def image(self, stamp_ns: int, t_s: float) -> None:
        """The cam0 image of frame `stamp_ns` was published into the graph."""
        with self._lock:
            self.images.setdefault(int(stamp_ns), float(t_s))

    def keyframe_asked(self, stamp_ns: int, t_s: float) -> None:
        """The pnp node asked for the full localization of frame `stamp_ns`."""
        with self._lock:
            self.keyframes_asked.setdefault(int(stamp_ns), float(t_s))

    def keyframe_answered(self, stamp_ns: int, t_s: float) -> None:
        """The full result (keyframe candidates) of frame `stamp_ns` came back."""
        with self._lock:
            self.keyframes_answered.setdefault(int(stamp_ns), float(t_s))

    def pose(self, stamp_ns: int, t_s: float) -> None:
        """A pose was published for frame `stamp_ns`."""
        with self._lock:
            self.poses.append((float(t_s), int(stamp_ns)))

    def frame_done(self, stamp_ns: int, t_s: float) -> None:
        """The graph finished frame `stamp_ns` (with or without a pose)."""
        with self._lock:
            self.done.append((float(t_s), int(stamp_ns)))

    def node_pid(self, node: str, pid: str, t_s: float) -> None:
        """Node `node` reported process id `pid` on /diagnostics (a new pid: the process was restarted)."""
        with self._lock:
            seen = self.pids.setdefault(node, [])
            if not seen or seen[-1][1] != pid:
                seen.append((float(t_s), str(pid)))

    def outstanding(self, t_s: float) -> list[int]:
        """Stamps of the keyframes asked by `t_s` whose full result had not come by then."""
        with self._lock:
            return sorted(s for s, ta in self.keyframes_asked.items()
                          if ta <= t_s and not self.keyframes_answered.get(s, float("inf")) <= t_s)

    def frames_done_by(self, t_s: float) -> int:
        """Frames finished by `t_s`."""
        with self._lock:
            return sum(1 for ta, _ in self.done if ta <= t_s)

    def pid_at(self, node: str, t_s: float) -> str | None:
        """The process id `node` last reported by `t_s`."""
        with self._lock:
            before = [pid for ta, pid in self.pids.get(node, []) if ta <= t_s]
        return before[-1] if before else None

    def recovery(self, t_fault_s: float, node: str | None = None, *, after_stamp_ns: int | None = None) -> Recovery:
        """How long after `t_fault_s` the graph posed a new frame, `node` ran again and a keyframe was answered.

        A new frame is newer than every frame posed before the fault and than `after_stamp_ns` (the frame the
        faulted node was at: frames behind it may still come out of the stages downstream of it) and, where
        images were seen, entered the graph after the fault."""
        with self._lock:
            before = [s for ta, s in self.poses if ta <= t_fault_s]
            newest = max([*before, *([after_stamp_ns] if after_stamp_ns is not None else [])], default=None)
            after = [(ta, s) for ta, s in self.poses if ta > t_fault_s and (newest is None or s > newest)
                     and self.images.get(s, float("inf")) > t_fault_s]
            new_pid = None
            if node is not None:
                old = [pid for ta, pid in self.pids.get(node, []) if ta <= t_fault_s]
                new_pid = next((ta for ta, pid in self.pids.get(node, []) if ta > t_fault_s
                                and (not old or pid != old[-1])), None)
            answers = [self.keyframes_answered[s] for s, ta in self.keyframes_asked.items()
                       if ta > t_fault_s and s in self.keyframes_answered]
        first = min(after, default=None)
        return Recovery(next_pose_s=None if first is None else round(first[0] - t_fault_s, 3),
                        next_pose_stamp_ns=None if first is None else first[1],
                        node_back_s=None if new_pid is None else round(new_pid - t_fault_s, 3),
                        next_keyframe_result_s=round(min(answers) - t_fault_s, 3) if answers else None,
                        poses_before=len(before), poses_after=len(after))
