"""Where a benchmark figure comes from: the command, the commit and the machine, stored with the figure.

Every bench writes its JSON through :func:`write_result`, which adds a ``provenance`` block and the
bench's own markdown table; :mod:`cyberloc_ros.bench.report` builds ``docs/benchmarks.md`` from those
files alone, so a figure in the document always carries the command that made it.
"""
from __future__ import annotations

import datetime as _dt
import json
import os
import platform
import shlex
import subprocess
import sys
from pathlib import Path
from typing import Any, Mapping, Sequence

__all__ = ["command_line", "git_commit", "machine", "provenance", "write_result"]

_REPO = Path(__file__).resolve().parents[2]


def command_line(argv: Sequence[str] | None = None) -> str:
    """The command as a user types it (``cyberloc bench graph --rate 1``), from `argv` or ``sys.argv``."""
    args = list(sys.argv if argv is None else argv)
    prog = Path(args[0]).name if args else "cyberloc"
    if prog in ("cli.py", "__main__.py", "-m", "-c") or prog.startswith("python"):
        prog = "cyberloc"
    return shlex.join([prog, *args[1:]])


def git_commit(repo: Path = _REPO) -> str:
    """The checkout's commit (``<sha>-dirty`` with uncommitted changes to tracked files), or ``unknown``."""
    try:
        sha = subprocess.run(["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return f"{sha}-dirty" if dirty else sha


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _memory_gib() -> float | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                return round(int(line.split()[1]) / 2**20, 1)
    except (OSError, ValueError, IndexError):
        pass
    return None


def machine() -> dict[str, Any]:
    """The machine a figure was measured on: cores, CPU model, memory, OS, Python."""
    return {"cpus": os.cpu_count(), "cpu_model": _cpu_model(), "memory_gib": _memory_gib(),
            "system": f"{platform.system()} {platform.release()}", "python": platform.python_version()}


def provenance(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Command, commit, machine, UTC time and load average of the running benchmark."""
    return {"command": command_line(argv), "commit": git_commit(), "machine": machine(),
            "utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "load_average_1_5_15": list(os.getloadavg())}


def write_result(path: Path | str, result: Mapping[str, Any], *, title: str, markdown: str,
                 argv: Sequence[str] | None = None) -> Path:
    """Write `result` as JSON with its provenance, the bench's `title` and its `markdown` table."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    doc = {**result, "bench": {"title": title, "markdown": markdown}, "provenance": provenance(argv)}
    p.write_text(json.dumps(doc, indent=1, default=str) + "\n")
    return p
