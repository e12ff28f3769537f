"""A run's progress for a person watching: frames done, poses per second and, given ground truth, the latest error.

The runtime reports :class:`~cyberloc_ros.runtime.localize.RunProgress`; :class:`ProgressPrinter` turns
those reports into one line rewritten in place on a terminal, or a line per period in a log. The
ground truth is the caller's (the demo reads the query's; ``cyberloc localize`` has none): the
localizer itself never sees it.
"""
from __future__ import annotations

import sys
import time
from typing import Any, Callable, Mapping

import numpy as np

__all__ = ["ProgressPrinter"]


class ProgressPrinter:
    """Prints RunProgress reports (call it with each one); keeps the errors of the poses with ground truth."""

    def __init__(self, total_frames: int | None = None, ground_truth: Mapping[int, np.ndarray] | None = None, *,
                 write: Callable[[str], None] | None = None, tty: bool | None = None, period_s: float = 5.0,
                 indent: str = "  ") -> None:
        self.total_frames = total_frames
        self.ground_truth = ground_truth
        self._write = write or (lambda s: (sys.stdout.write(s), sys.stdout.flush()))
        self._tty = sys.stdout.isatty() if tty is None else tty
        self._period_s = period_s
        self._indent = indent
        self._last = -float("inf")
        self._last_phase = ""
        self.latest_error_m: float | None = None
        self.errors_m: dict[int, float] = {}  # stamp -> translation error of its pose, where ground truth has it

    def __call__(self, p: Any) -> None:
        """Take one report; print it if the phase changed or a period passed (every report on a terminal)."""
        if self.ground_truth is not None:
            for stamp, pose in p.new_poses:
                gt = self.ground_truth.get(int(stamp))
                if gt is not None:
                    self.latest_error_m = self.errors_m[int(stamp)] = float(np.linalg.norm(pose[:3, 3] - gt[:3, 3]))
        now = time.monotonic()
        changed = p.phase != self._last_phase
        if not self._tty and not changed and now - self._last < self._period_s:
            return
        self._last, self._last_phase = now, p.phase
        self._write(("\r" if self._tty else "") + self.format(p).ljust(100 if self._tty else 0)
                    + ("\n" if not self._tty or p.phase == "done" else ""))

    def format(self, p: Any) -> str:
        """One report as a line."""
        total = "" if self.total_frames is None else f"/{self.total_frames}"
        rate = "-" if p.poses_per_s is None else f"{p.poses_per_s:.1f}"
        line = (f"{self._indent}{p.elapsed_s:5.0f} s  {p.phase:<9}  frames {p.frames_finished}{total} done, "
                f"{p.frames_localized} posed, {rate} poses/s")
        if self.ground_truth is not None:
            line += "  latest error " + ("-" if self.latest_error_m is None else f"{100 * self.latest_error_m:.1f} cm")
        return line
