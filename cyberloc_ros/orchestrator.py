"""Process supervision for ``cyberloc localize``: start the node processes, restart crashed ones, stop cleanly.

Restart policy: a node process that exits while the run is going is restarted after a short
back-off, at most ``max_restarts`` times per node; every restart is logged and reported, and the
frames that the graph did not finish meanwhile are accounted for by the run's frame ledger.
No ROS imports here: the processes are plain subprocesses with ROS arguments.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Callable, Mapping

__all__ = ["GRAPH_NODES", "NodeProcess", "ProcessGraph", "RestartPolicy", "RestartWatch", "write_params_file"]

# The five nodes of the graph, in data-flow order: (name, module with main()).
GRAPH_NODES: tuple[tuple[str, str], ...] = (
    ("retrieval", "cyberloc_ros.nodes.retrieval"),
    ("matcher", "cyberloc_ros.nodes.matcher"),
    ("pnp", "cyberloc_ros.nodes.pnp"),
    ("consensus", "cyberloc_ros.nodes.consensus"),
    ("refiner", "cyberloc_ros.nodes.refiner"),
)


@dataclass(frozen=True, kw_only=True)
class RestartPolicy:
    """How crashed node processes come back."""

    max_restarts: int = 3
    backoff_s: float = 0.5


def _yaml_value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_yaml_value(x) for x in v) + "]"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    return repr(v)


def write_params_file(path: Path, params: dict[str, dict[str, object]]) -> Path:
    """A ROS 2 parameters YAML: {node name or '/**': {param: value}}."""
    lines = []
    for node, values in params.items():
        lines.append(f"{node}:")
        lines.append("  ros__parameters:")
        for k, v in values.items():
            lines.append(f"    {k}: {_yaml_value(v)}")
    path.write_text("\n".join(lines) + "\n")
    return path


# The pid of the process that runs the graph, in each node process's environment: a node whose parent
# is gone (killed with SIGKILL, or crashed) stops itself instead of running on as an orphan in its own
# session (nodes are started with start_new_session, so no signal to the parent's group reaches them).
PARENT_PID_ENV = "CYBERLOC_PARENT_PID"


def watch_parent(environ: Mapping[str, str] | None = None, *, period_s: float = 1.0,
                 on_orphaned: Callable[[], None] | None = None, grace_s: float = 5.0) -> bool:
    """In a node process: once the process named by ``$CYBERLOC_PARENT_PID`` is no longer this process's
    parent, call `on_orphaned` from a daemon thread. The default ends the process as Ctrl-C does (SIGINT), and
    with SIGKILL if it is still running `grace_s` later (a callback that does not return to the executor never
    sees the shutdown; with the parent gone nobody waits for its output). Returns whether a watch was started:
    not without the variable, nor when the process it names is alive but not this one's parent (the variable
    inherited by a process the graph did not start); a parent already gone counts as orphaned."""
    import threading

    value = (os.environ if environ is None else environ).get(PARENT_PID_ENV)
    try:
        parent = int(value) if value else 0
    except ValueError:
        parent = 0
    if parent <= 0:
        return False
    if os.getppid() != parent:
        try:  # the variable came down to a process the graph did not start: not ours to watch
            os.kill(parent, 0)
            return False
        except ProcessLookupError:
            pass  # the parent was gone before the watch started (killed while this process was starting)
        except PermissionError:
            return False
    def end() -> None:
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(grace_s)
        os.kill(os.getpid(), signal.SIGKILL)

    act = on_orphaned or end

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(period_s)
        act()

    threading.Thread(target=watch, name="cyberloc-parent-watch", daemon=True).start()
    return True


@dataclass
class NodeProcess:
    """One supervised node process."""

    name: str
    module: str
    argv: list[str]
    log_path: Path
    env: dict[str, str]
    proc: subprocess.Popen | None = None
    restarts: int = 0
    exits: list[int] = field(default_factory=list)
    gave_up: bool = False
    _log: IO[str] | None = None

    def start(self) -> None:
        """Start (or restart) the process, appending to its log."""
        self._log = self.log_path.open("a")
        self._log.write(f"--- start {time.strftime('%H:%M:%S')} ---\n")
        self._log.flush()
        # Every node at the same CPU priority: the sooner a keyframe result comes, the better the poses around
        # it, so keyframe localization (retrieval, matcher) must not yield to the tracker. (A lower priority has
        # no effect anyway under the kernel's per-session autogroup scheduling: each node is a session.)
        cmd = [sys.executable, "-m", self.module, *self.argv]
        self.proc = subprocess.Popen(cmd, env=self.env,
                                     stdout=self._log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                     start_new_session=True)

    @property
    def alive(self) -> bool:
        """Whether the process is running."""
        return self.proc is not None and self.proc.poll() is None

    def stop(self, timeout_s: float = 5.0) -> int | None:
        """SIGINT, then SIGTERM, then SIGKILL; returns the exit code."""
        if self.proc is None:
            return None
        for sig, wait in ((signal.SIGINT, timeout_s), (signal.SIGTERM, 2.0), (signal.SIGKILL, 2.0)):
            if self.proc.poll() is not None:
                break
            try:
                os.killpg(self.proc.pid, sig)
            except ProcessLookupError:
                break
            try:
                self.proc.wait(wait)
            except subprocess.TimeoutExpired:
                continue
        if self._log is not None:
            self._log.close()
        return self.proc.poll()


class ProcessGraph:
    """Start, watch and stop the graph's node processes."""

    def __init__(self, nodes: list[NodeProcess], policy: RestartPolicy | None = None) -> None:
        self.nodes = nodes
        self.policy = policy or RestartPolicy()
        self.events: list[dict[str, object]] = []

    def start(self) -> None:
        """Start every node."""
        for n in self.nodes:
            n.start()

    def supervise(self) -> list[str]:
        """Restart nodes that died (per the policy); returns the names restarted now."""
        restarted = []
        for n in self.nodes:
            if n.proc is None or n.alive or n.gave_up:
                continue
            code = n.proc.returncode
            n.exits.append(int(code) if code is not None else -1)
            if n.restarts >= self.policy.max_restarts:
                n.gave_up = True
                self.events.append({"node": n.name, "event": "gave up", "exit_code": code, "t": time.time()})
                continue
            time.sleep(self.policy.backoff_s)
            n.restarts += 1
            n.start()
            self.events.append({"node": n.name, "event": "restarted", "exit_code": code, "t": time.time()})
            restarted.append(n.name)
        return restarted

    def stop(self) -> dict[str, int | None]:
        """Stop every node (reverse data-flow order so producers stop last)."""
        return {n.name: n.stop() for n in reversed(self.nodes)}


class RestartWatch:
    """Restarted nodes, until each one's new process reports (its /diagnostics pid differs from the old one's),
    is ready (e.g. its inputs matched) and has stayed so for `settle_s`.

    Frames that were inside a crashed node are lost and never acknowledged; the replay holds their
    in-flight slots until its ack timeout (10 s). The run releases them once the node is back
    (not at the restart: frames sent to a node still loading its maps, or whose subscriptions the
    replay has not matched yet, would be lost as well), so the graph resumes as soon as it can take
    frames again. Matching completes on each side on its own: `settle_s` gives the publishers' side
    time after the node's own subscriptions have matched.
    """

    def __init__(self, settle_s: float = 0.5) -> None:
        self.settle_s = float(settle_s)
        self._waiting: dict[str, str | None] = {}  # node name -> pid of the process that died (None: unknown)
        self._ready_since: dict[str, float] = {}

    def restarted(self, node: str, old_pid: str | None) -> None:
        """`node` (its ROS name) was restarted; its previous process had `old_pid`."""
        self._waiting[node] = old_pid
        self._ready_since.pop(node, None)

    @property
    def waiting(self) -> tuple[str, ...]:
        """Nodes restarted and not back yet."""
        return tuple(self._waiting)

    def back(self, counters: Mapping[str, Mapping[str, str]], ready: Callable[[str], bool] = lambda node: True,
             now_s: float | None = None) -> list[str]:
        """The restarted nodes whose new process has reported in `counters` (node -> latest /diagnostics values)
        and has been `ready` for `settle_s` by `now_s` (default: the monotonic clock); each is returned once."""
        now = time.monotonic() if now_s is None else now_s
        out = []
        for node, old in list(self._waiting.items()):
            pid = (counters.get(node) or {}).get("pid")
            if pid is None or pid == old or not ready(node):
                self._ready_since.pop(node, None)
                continue
            since = self._ready_since.setdefault(node, now)
            if now - since >= self.settle_s:
                del self._waiting[node]
                del self._ready_since[node]
                out.append(node)
        return out
