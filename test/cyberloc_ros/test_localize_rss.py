"""The localize run's RSS monitor (total and per-process series sampled at the same instants) and its node
processes' environment (no graph)."""
from __future__ import annotations

import os

import pytest

from cyberloc_ros.runtime import MALLOC_MMAP_THRESHOLD, RssMonitor, node_environment


def test_rss_monitor_samples_every_process_at_the_instants_of_the_total() -> None:
    psutil = pytest.importorskip("psutil")
    monitor = RssMonitor(period_s=0.0)
    for _ in range(3):
        monitor.sample(None, os.getppid())  # the "replay" is this test's parent process
    assert len(monitor.series) == 3
    assert set(monitor.by_process) == {"orchestrator", "replay"}
    for name, series in monitor.by_process.items():
        assert [t for t, _ in series] == [t for t, _ in monitor.series], name
    for k, (_, total) in enumerate(monitor.series):
        parts = sum(monitor.by_process[name][k][1] for name in monitor.by_process)
        assert total == pytest.approx(parts, abs=0.2)  # each part rounded to 0.1 MiB
    assert monitor.peak["orchestrator"] == pytest.approx(psutil.Process().memory_info().rss / 2**20, rel=0.2)
    assert monitor.peak["total"] >= max(total for _, total in monitor.series) - 0.1


def test_node_processes_get_one_blas_thread_and_a_fixed_mmap_threshold_unless_the_user_set_them() -> None:
    env = node_environment({"PATH": "/bin"})
    assert env == {"PATH": "/bin", "OPENBLAS_NUM_THREADS": "1", "MALLOC_MMAP_THRESHOLD_": str(MALLOC_MMAP_THRESHOLD)}
    mine = {"OPENBLAS_NUM_THREADS": "2", "MALLOC_MMAP_THRESHOLD_": "65536"}
    assert node_environment(mine) == mine and mine == {"OPENBLAS_NUM_THREADS": "2", "MALLOC_MMAP_THRESHOLD_": "65536"}
