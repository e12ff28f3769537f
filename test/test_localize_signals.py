"""A graph run stopped from outside leaves no node process behind.

SIGTERM (a service manager, `kill`, a CI timeout) ends `cyberloc localize` as Ctrl-C does: the node
processes are stopped and it exits 130. SIGKILL gives the run no chance to clean up; each node process
watches its parent and stops itself once the parent is gone.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import pytest

from cyberloc_ros.orchestrator import PARENT_PID_ENV, watch_parent

pytestmark = pytest.mark.ros


def _children(pid: int) -> set[int]:
    out: set[int] = set()
    for task in Path(f"/proc/{pid}/task").iterdir():
        out |= {int(c) for c in (task / "children").read_text().split()}
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return False
    return state != "Z"


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()[:160]
    except FileNotFoundError:
        return "(gone)"


def _wait_gone(pids: set[int], timeout_s: float) -> set[int]:
    deadline = time.monotonic() + timeout_s
    while (left := {p for p in pids if _alive(p)}) and time.monotonic() < deadline:
        time.sleep(0.2)
    return left


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL], ids=["sigterm", "sigkill"])
def test_a_run_stopped_by_a_signal_leaves_no_node_process_behind(sig: int, synthetic_tiny: dict[str, Any],
                                                                  tiny_maps: dict[str, Path], tmp_path: Path) -> None:
    bag = synthetic_tiny["bags"][synthetic_tiny["query"]]
    proc = subprocess.Popen([sys.executable, "-m", "cyberloc_ros.cli", "localize", "--maps",
                             *map(str, tiny_maps.values()), "--bag", str(bag), "--out", str(tmp_path / "run"),
                             "--rate", "0.25", "--isolated", "--no-record"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        for line in proc.stdout:  # the replay starts once the graph is ready: every node is running
            if line.startswith("graph ready"):
                break
        deadline = time.monotonic() + 20
        while len(nodes := _children(proc.pid)) < 6 and time.monotonic() < deadline:
            time.sleep(0.1)  # the replay starts just after the line
        assert len(nodes) >= 6, nodes  # five nodes and the replay
        os.kill(proc.pid, sig)
        rc = proc.wait(timeout=60)
        left = _wait_gone(nodes, 20.0)
    finally:
        if proc.poll() is None:
            proc.kill()
    names = {p: _cmdline(p) for p in left}
    for p in left:  # do not leave them to the next test either
        os.kill(p, signal.SIGKILL)
    assert not left, f"node processes still running after {signal.Signals(sig).name}: {names}"
    if sig == signal.SIGTERM:
        assert rc == 130, rc
        assert "interrupted" in proc.stderr.read()
    else:
        assert rc == -signal.SIGKILL


def test_a_process_watching_its_parent_acts_once_the_parent_is_gone(tmp_path: Path) -> None:
    flag = tmp_path / "orphaned"
    grandchild = textwrap.dedent(f"""
        import time
        from pathlib import Path
        from cyberloc_ros.orchestrator import watch_parent
        assert watch_parent(period_s=0.05, on_orphaned=lambda: Path({str(flag)!r}).write_text("yes"))
        print("watching", flush=True)
        time.sleep(30)
    """)
    child = textwrap.dedent(f"""
        import os, subprocess, sys, time
        env = dict(os.environ, {PARENT_PID_ENV}=str(os.getpid()))
        p = subprocess.Popen([sys.executable, "-c", {grandchild!r}], env=env, stdout=subprocess.PIPE, text=True)
        assert p.stdout.readline().strip() == "watching"
        print(p.pid, flush=True)
        time.sleep(30)
    """)
    parent = subprocess.Popen([sys.executable, "-c", child], stdout=subprocess.PIPE, text=True)
    assert parent.stdout is not None
    watcher = int(parent.stdout.readline())
    assert not flag.exists()
    parent.kill()
    parent.wait()
    deadline = time.monotonic() + 10
    while not flag.exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    os.kill(watcher, signal.SIGKILL)
    assert flag.read_text() == "yes"


def test_no_watch_without_a_parent_pid_or_with_one_that_is_not_the_parent() -> None:
    assert not watch_parent({})
    assert not watch_parent({PARENT_PID_ENV: "not a pid"})
    assert not watch_parent({PARENT_PID_ENV: str(os.getpid())})  # alive, but not this process's parent


def test_a_process_whose_parent_died_before_the_watch_started_acts_at_once() -> None:
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()  # a pid that no longer runs, as a parent killed while its node was still importing
    acted: list[bool] = []
    assert watch_parent({PARENT_PID_ENV: str(gone.pid)}, period_s=0.01, on_orphaned=lambda: acted.append(True))
    deadline = time.monotonic() + 5
    while not acted and time.monotonic() < deadline:
        time.sleep(0.01)
    assert acted == [True]
