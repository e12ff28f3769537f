"""What the graph's processes run with and what they use: their environment and their resident memory."""
from __future__ import annotations

import os
import time
from typing import Any, Mapping

__all__ = ["MALLOC_MMAP_THRESHOLD", "RssMonitor", "node_environment"]

MALLOC_MMAP_THRESHOLD = 256 * 1024  # bytes; node processes (see node_environment)


def node_environment(base: Mapping[str, str]) -> dict[str, str]:
    """The environment of the node (and replay) processes: `base` plus defaults the user's own settings override.

    - ``MALLOC_MMAP_THRESHOLD_``: glibc raises its mmap threshold after freeing a large block, so later large
      numpy temporaries (the matcher's distance matrices) stay on the heap and RSS ratchets up in steps; a
      fixed threshold returns them to the OS at once.
    - ``OPENBLAS_NUM_THREADS=1``: the graph's processes share the cores, and OpenBLAS's worker threads spin
      while they wait for one, so a BLAS call with more threads than free cores (the retrieval node's VLAD)
      gets slower, not faster.
    """
    env = dict(base)
    env.setdefault("MALLOC_MMAP_THRESHOLD_", str(MALLOC_MMAP_THRESHOLD))
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    return env


class RssMonitor:
    """Peak RSS per process and the graph's RSS once a second, in total and per process (flat = no leak)."""

    def __init__(self, period_s: float = 1.0) -> None:
        self.peak: dict[str, float] = {}
        self.series: list[tuple[float, float]] = []  # (seconds since the first sample, total MiB)
        self.by_process: dict[str, list[tuple[float, float]]] = {}  # process -> (seconds, MiB), same instants
        self._period_s = period_s
        self._t0: float | None = None

    def sample(self, graph: Any, replay_pid: int | None) -> None:
        """Read every live process's RSS now (`graph`: a ProcessGraph or None; `replay_pid`: the replay's)."""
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
