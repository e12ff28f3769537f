"""Faults injected into a running ``cyberloc localize`` at a chosen instant, seen by an observer in its domain.

:func:`run_observed` starts ``cyberloc localize`` in a private ROS domain that this process reserves
(so it can join it), waits until the graph is ready, then joins the domain with an
:class:`~cyberloc_ros.nodes.observer.ObserverNode` and applies an :class:`Injection` at the first
matching event: e.g. SIGKILL the retrieval process the moment the pnp node asks for a keyframe at or
after a given frame, so the kill lands while that keyframe is outstanding rather than whenever a
timer fires. SIGSTOP / SIGCONT of the replay process is a stalled source. The record says what was
done, when, and which keyframes were outstanding at that instant; the timeline gives the recovery.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

from cyberloc_ros.bench.timeline import RunTimeline

__all__ = ["ACTIONS", "EVENTS", "Injection", "InjectionError", "InjectionRecord", "ObservedRun", "run_observed"]

ACTIONS = ("kill", "stall")
EVENTS = ("keyframe", "done")  # a keyframe asked (/cyberloc/keyframes), a frame finished (/cyberloc/frame_done)
_READY_LINE = "graph ready"


class InjectionError(ValueError):
    """An injection that cannot be applied as asked (unknown action, event or target)."""


@dataclass(frozen=True, kw_only=True)
class Injection:
    """What to do to a running graph and when: `action` on process `target` at the first `on` event of a frame
    stamped at or after `min_stamp_ns` (seen at least `not_before_s` after the graph became ready)."""

    action: str  # "kill" (SIGKILL) or "stall" (SIGSTOP, then SIGCONT after stall_s)
    target: str  # a graph node (retrieval, matcher, pnp, consensus, refiner) or "replay"
    on: str = "keyframe"
    min_stamp_ns: int = 0
    not_before_s: float = 0.0
    stall_s: float = 5.0

    def __post_init__(self) -> None:
        if self.action not in ACTIONS:
            raise InjectionError(f"injection action {self.action!r}: choose one of {', '.join(ACTIONS)}")
        if self.on not in EVENTS:
            raise InjectionError(f"injection event {self.on!r}: choose one of {', '.join(EVENTS)}")
        if self.action == "stall" and not self.stall_s > 0:
            raise InjectionError(f"stall_s={self.stall_s!r}: a stall lasts a positive number of seconds")

    @property
    def module(self) -> str:
        """The Python module the target process runs (``-m``)."""
        return f"cyberloc_ros.nodes.{self.target}"


@dataclass
class InjectionRecord:
    """What was done: when (monotonic s), to which process, for which frame, and what was outstanding then."""

    fired: bool = False
    t_s: float | None = None
    t_resumed_s: float | None = None  # stall: when SIGCONT was sent
    event_stamp_ns: int | None = None
    pid: int | None = None
    outstanding_keyframes: list[int] = field(default_factory=list)
    frames_done_before: int = 0
    error: str | None = None
    t_ready_s: float | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return dict(self.__dict__)


@dataclass
class ObservedRun:
    """One finished run: exit code, its output, the observer's timeline and the injection record."""

    code: int
    output: str
    timeline: RunTimeline
    record: InjectionRecord
    domain_id: int


def _find_process(root_pid: int, module: str) -> int | None:
    import psutil

    try:
        children = psutil.Process(root_pid).children(recursive=True)
    except psutil.Error:
        return None
    for child in children:
        try:
            cmd = child.cmdline()
        except psutil.Error:
            continue
        if "-m" in cmd and module in cmd and child.is_running() and child.status() != psutil.STATUS_ZOMBIE:
            return child.pid
    return None


class _Injector:
    """Applies one Injection at its first matching event (called from the observer's executor thread)."""

    def __init__(self, injection: Injection, proc: subprocess.Popen, timeline: RunTimeline,
                 record: InjectionRecord) -> None:
        self.injection = injection
        self.proc = proc
        self.timeline = timeline
        self.record = record
        self._lock = threading.Lock()
        self._timer: threading.Timer | None = None

    def on_event(self, kind: str, stamp_ns: int, t_s: float) -> None:
        inj = self.injection
        if self.record.fired or kind != inj.on or stamp_ns < inj.min_stamp_ns:
            return
        if self.record.t_ready_s is not None and t_s - self.record.t_ready_s < inj.not_before_s:
            return
        with self._lock:
            if self.record.fired:
                return
            self.record.fired = True
            pid = _find_process(self.proc.pid, inj.module)
            if pid is None:
                self.record.error = f"no process of the run runs {inj.module}"
                return
            sig = signal.SIGKILL if inj.action == "kill" else signal.SIGSTOP
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                self.record.error = f"process {pid} ({inj.module}) exited before the {inj.action}"
                return
            now = time.monotonic()
            self.record.t_s, self.record.pid, self.record.event_stamp_ns = now, pid, int(stamp_ns)
            self.record.outstanding_keyframes = self.timeline.outstanding(now)
            self.record.frames_done_before = self.timeline.frames_done_by(now)
            if inj.action == "stall":
                self._timer = threading.Timer(inj.stall_s, self._resume, args=(pid,))
                self._timer.daemon = True
                self._timer.start()

    def _resume(self, pid: int) -> None:
        try:
            os.kill(pid, signal.SIGCONT)
        except ProcessLookupError:
            self.record.error = f"process {pid} was gone when the stall ended"
        self.record.t_resumed_s = time.monotonic()

    def finish(self) -> None:
        """Never leave a stopped process behind: resume it now if the stall has not ended."""
        timer = self._timer
        if timer is not None and timer.is_alive():
            timer.cancel()
            if self.record.pid is not None:
                self._resume(self.record.pid)


def _wait_ready(log: Path, proc: subprocess.Popen, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        if log.is_file() and _READY_LINE in log.read_text(errors="replace"):
            return True
        time.sleep(0.1)
    return False


def run_observed(args: Sequence[str], log: Path, injection: Injection | None = None, *,
                 timeout_s: float = 900.0, ready_timeout_s: float = 300.0) -> ObservedRun:
    """Run ``cyberloc ARGS`` (a ``localize`` without a domain flag) in a domain reserved here, observe it from
    the moment the graph is ready, apply `injection` (if any) and wait for the run to end."""
    from cyberloc_ros.dds import ensure_host_local_dds
    from cyberloc_ros.runtime.domain import reserve_private_domain

    if "--isolated" in args or "--domain-id" in args:
        raise InjectionError("run_observed chooses the run's domain itself; leave --isolated / --domain-id out")
    ensure_host_local_dds()  # before rclpy: the observer stays on this host like the graph
    timeline, record = RunTimeline(), InjectionRecord()
    log.parent.mkdir(parents=True, exist_ok=True)
    with reserve_private_domain() as domain, log.open("w") as f:
        cmd = [sys.executable, "-m", "cyberloc_ros.cli", *args, "--domain-id", str(domain.domain_id)]
        proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT,
                                env={**os.environ, "PYTHONFAULTHANDLER": "1"}, start_new_session=True)
        injector = _Injector(injection, proc, timeline, record) if injection is not None else None
        observer = None
        try:
            if _wait_ready(log, proc, ready_timeout_s):
                record.t_ready_s = time.monotonic()
                observer = _Observer(domain.domain_id, timeline, injector.on_event if injector else None)
            elif injection is not None:
                record.error = "the graph never became ready"
            code = proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGINT)
            code = proc.wait(30)
        finally:
            if injector is not None:
                injector.finish()
            if observer is not None:
                observer.close()
    return ObservedRun(code=code, output=log.read_text(errors="replace"), timeline=timeline, record=record,
                       domain_id=domain.domain_id)


class _Observer:
    """An ObserverNode spinning in its own context and thread, in the run's domain."""

    def __init__(self, domain_id: int, timeline: RunTimeline, on_event: Any) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor

        from cyberloc_ros.nodes.observer import ObserverNode

        self._ctx = Context()
        rclpy.init(context=self._ctx, domain_id=domain_id)
        self.node = ObserverNode(timeline, on_event, context=self._ctx)
        self._executor = SingleThreadedExecutor(context=self._ctx)
        self._executor.add_node(self.node)
        self._thread = threading.Thread(target=self._executor.spin, daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop spinning, then destroy the node and the context."""
        import rclpy

        self._executor.shutdown(timeout_sec=5.0)
        self._thread.join(timeout=5.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self._ctx)
