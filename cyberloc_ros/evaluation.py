"""Evaluation: recall at translation thresholds, rotation errors, TUM trajectory files, plots."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from cyberloc_ros.geometry import invert_transform, quat_xyzw_from_rotmat, transform_from_tq

__all__ = [
    "RETRIEVAL_DISTANCES_M",
    "RETRIEVAL_TOP_N",
    "THRESHOLDS_M",
    "EvaluationError",
    "Recall",
    "evaluate_poses",
    "format_recall_table",
    "plot_errors",
    "plot_trajectories",
    "read_tum",
    "retrieval_recall",
    "write_tum",
]

THRESHOLDS_M = (0.05, 0.1, 0.2, 0.5, 1.0, 3.0)


class EvaluationError(ValueError):
    """Unreadable trajectory files or inconsistent inputs to the evaluation."""


RETRIEVAL_DISTANCES_M = (25.0, 5.0)  # NetVLAD's 25 m, and a tighter 5 m
RETRIEVAL_TOP_N = (1, 5)


def retrieval_recall(query_xyz: np.ndarray, retrieved_xyz: list[np.ndarray], database_xyz: np.ndarray, *,
                     top_n: tuple[int, ...] = RETRIEVAL_TOP_N,
                     distances_m: tuple[float, ...] = RETRIEVAL_DISTANCES_M) -> dict[str, dict[str, Any]]:
    """Image-retrieval recall@N within each distance, NetVLAD's convention, from true camera positions.

    `query_xyz` (Q, 3) are the queries' true positions, `retrieved_xyz[q]` (k_q, 3) the true
    positions of query q's retrieved database frames, best first, and `database_xyz` (D, 3) those
    of every database frame (NaN rows: frames without ground truth, never a match). Query q is a
    hit at (N, d) when one of its first N retrieved frames lies within d metres (3D distance
    between camera centres) of it. Only queries with at least one database frame within d are
    counted (NetVLAD's "queries with a positive"); returns, per distance key "25m", the count of
    such queries and "recall@N" (None when no query has a positive).
    """
    q = np.asarray(query_xyz, np.float64)
    db = np.asarray(database_xyz, np.float64)
    if q.ndim != 2 or q.shape[1] != 3:
        raise EvaluationError(f"{q.shape=} but expected (Q, 3) query positions")
    if db.ndim != 2 or db.shape[1] != 3:
        raise EvaluationError(f"{db.shape=} but expected (D, 3) database positions")
    if len(retrieved_xyz) != len(q):
        raise EvaluationError(f"{len(retrieved_xyz)} retrieval lists for {len(q)} queries; give one per query")
    if not top_n or min(top_n) < 1:
        raise EvaluationError(f"top_n={top_n}: give positive list lengths")
    n_max = max(top_n)
    # (Q, n_max) distance of each query to its i-th retrieved frame (inf past the end of its list).
    ranked = np.full((len(q), n_max), np.inf)
    for i, r in enumerate(retrieved_xyz):
        r = np.asarray(r, np.float64).reshape(-1, 3)[:n_max]
        if len(r):
            ranked[i, :len(r)] = np.nan_to_num(np.linalg.norm(r - q[i], axis=1), nan=np.inf)
    nearest = np.full(len(q), np.inf)
    if len(db) and len(q):
        nearest = np.min(np.nan_to_num(np.linalg.norm(db[None, :, :] - q[:, None, :], axis=2), nan=np.inf), axis=1)
    out: dict[str, dict[str, Any]] = {}
    for d in distances_m:
        has_positive = nearest <= d
        n = int(has_positive.sum())
        row: dict[str, Any] = {"queries": n}
        for k in top_n:
            hit = np.any(ranked[:, :k] <= d, axis=1) & has_positive
            row[f"recall@{k}"] = float(hit.sum()) / n if n else None
        out[f"{d:g}m"] = row
    return out


def write_tum(path: Path | str, poses: Mapping[int, np.ndarray]) -> None:
    """TUM format `t tx ty tz qx qy qz qw` (t in seconds, exact from ns), one line per pose, by time."""
    lines = []
    for ns in sorted(poses):
        t = poses[ns]
        q = quat_xyzw_from_rotmat(t[:3, :3])
        sec, nsec = divmod(int(ns), 1_000_000_000)
        lines.append(f"{sec}.{nsec:09d} {t[0, 3]:.6f} {t[1, 3]:.6f} {t[2, 3]:.6f} "
                     f"{q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}")
    Path(path).write_text("\n".join(lines) + ("\n" if lines else ""))


def read_tum(path: Path | str) -> dict[int, np.ndarray]:
    """Read a TUM file written by :func:`write_tum` (or any `t tx ty tz qx qy qz qw` file)."""
    out: dict[int, np.ndarray] = {}
    for i, line in enumerate(Path(path).read_text().splitlines(), start=1):
        if not line.strip() or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 8:
            raise EvaluationError(f"{path}:{i}: expected 8 values 't tx ty tz qx qy qz qw', got {len(parts)}")
        sec, _, frac = parts[0].partition(".")
        try:
            ns = int(sec) * 1_000_000_000 + int((frac + "000000000")[:9])
            vals = [float(v) for v in parts[1:]]
            out[ns] = transform_from_tq(vals[:3], vals[3:], normalize=True)
        except ValueError as exc:
            raise EvaluationError(f"{path}:{i}: {exc}") from exc
    return out


@dataclass(frozen=True, kw_only=True)
class Recall:
    """Recall of one method over the ground-truth frames (a frame without a pose is a miss)."""

    name: str
    frames: int
    localized: int
    recall: dict[float, float]
    translation_errors_m: np.ndarray = field(repr=False)
    rotation_errors_deg: np.ndarray = field(repr=False)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        te, re = self.translation_errors_m, self.rotation_errors_deg
        fin = np.isfinite(te)
        return {
            "name": self.name, "frames": self.frames, "localized": self.localized,
            "recall": {f"{k:g}m": v for k, v in self.recall.items()},
            "translation_error_m": {"median": _stat(np.median, te[fin]), "p95": _stat(lambda a: np.percentile(a, 95),
                                                                                      te[fin])},
            "rotation_error_deg": {"median": _stat(np.median, re[fin]), "p95": _stat(lambda a: np.percentile(a, 95),
                                                                                     re[fin]),
                                   "max": _stat(np.max, re[fin])},
        }


def _stat(fn: Any, a: np.ndarray) -> float | None:
    return float(fn(a)) if len(a) else None


def evaluate_poses(name: str, estimates: Mapping[int, np.ndarray], ground_truth: Mapping[int, np.ndarray],
                   thresholds: tuple[float, ...] = THRESHOLDS_M) -> Recall:
    """Recall at each translation threshold over every ground-truth frame, plus error arrays."""
    stamps = sorted(ground_truth)
    te = np.full(len(stamps), np.inf)
    re = np.full(len(stamps), np.inf)
    for i, ns in enumerate(stamps):
        est = estimates.get(ns)
        if est is None or not np.all(np.isfinite(est)):
            continue
        d = invert_transform(ground_truth[ns]) @ est
        te[i] = float(np.linalg.norm(est[:3, 3] - ground_truth[ns][:3, 3]))
        re[i] = float(np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1.0) / 2.0, -1.0, 1.0))))
    n = max(len(stamps), 1)
    return Recall(name=name, frames=len(stamps), localized=int(np.isfinite(te).sum()),
                  recall={t: float((te <= t).sum()) / n for t in thresholds},
                  translation_errors_m=te, rotation_errors_deg=re)


def format_recall_table(results: list[Recall], title: str = "") -> str:
    """Markdown table: rows = thresholds, columns = methods (the paper's Tables 2-5 in shape)."""
    if not results:
        return ""
    head = "| Trans. err. | " + " | ".join(r.name for r in results) + " |"
    sep = "|---|" + "---|" * len(results)
    rows = [f"| {t:g} m | " + " | ".join(f"{100 * r.recall[t]:.1f}%" for r in results) + " |"
            for t in results[0].recall]
    rows.append("| localized | " + " | ".join(f"{r.localized}/{r.frames}" for r in results) + " |")
    rows.append("| median rot. err. | " + " | ".join(
        f"{r.to_dict()['rotation_error_deg']['median']:.2f} deg" if r.localized else "-" for r in results) + " |")
    return "\n".join(([f"### {title}", ""] if title else []) + [head, sep, *rows])


def plot_trajectories(path: Path | str, ground_truth: Mapping[int, np.ndarray],
                      tracks: Mapping[str, Mapping[int, np.ndarray]], title: str = "") -> None:
    """Top view (x east, y north) of ground truth and estimated trajectories, as the paper's figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 6), dpi=110)
    g = np.array([ground_truth[k][:3, 3] for k in sorted(ground_truth)])
    if len(g):
        ax.plot(g[:, 0], g[:, 1], "k-", lw=2, label="ground truth")
    styles = ["r.", "b.", "g.", "m.", "c."]
    for (name, poses), st in zip(tracks.items(), styles):
        p = np.array([poses[k][:3, 3] for k in sorted(poses) if np.all(np.isfinite(poses[k]))])
        if len(p):
            ax.plot(p[:, 0], p[:, 1], st, ms=3, label=name)
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.axis("equal")
    ax.grid(True, alpha=0.3)
    ax.legend()
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_errors(path: Path | str, results: list[Recall], stamps: list[int]) -> None:
    """Translation error along the route (log scale), one line per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 4), dpi=110)
    t = (np.asarray(stamps, np.float64) - stamps[0]) * 1e-9 if stamps else np.zeros(0)
    for r in results:
        e = np.where(np.isfinite(r.translation_errors_m), r.translation_errors_m, np.nan)
        ax.semilogy(t, np.maximum(e, 1e-4), ".-", ms=3, lw=0.8, label=r.name)
    for thr in THRESHOLDS_M:
        ax.axhline(thr, color="grey", lw=0.5, ls=":")
    ax.set_xlabel("time along the route (s)")
    ax.set_ylabel("translation error (m)")
    ax.grid(True, which="both", alpha=0.2)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def read_pairs(path: Path | str) -> list[tuple[int, int]]:
    """A 4Seasons challenge pairs file: one `ref_ns query_ns` pair per line (`#` comments allowed)."""
    out = []
    for i, line in enumerate(Path(path).read_text().splitlines(), start=1):
        s = line.split("#")[0].strip()
        if not s:
            continue
        parts = s.replace(",", " ").split()
        if len(parts) != 2 or not all(p.isdigit() for p in parts):
            raise EvaluationError(f"{path}:{i}: expected 'ref_ns query_ns' (two integers), got {line.strip()!r}")
        out.append((int(parts[0]), int(parts[1])))
    return out


def mlad_relative_poses(pairs: list[tuple[int, int]], map_from_ref: Mapping[int, np.ndarray],
                        map_from_query: Mapping[int, np.ndarray]) -> dict[tuple[int, int], np.ndarray]:
    """query_cam0_from_ref_cam0 for every pair whose two poses are known (the challenge's pose)."""
    out = {}
    for ref, q in pairs:
        if ref in map_from_ref and q in map_from_query:
            out[(ref, q)] = invert_transform(map_from_query[q]) @ map_from_ref[ref]
    return out


def write_mlad(path: Path | str, poses: Mapping[tuple[int, int], np.ndarray]) -> None:
    """Challenge submission lines `ref_ts query_ts tx ty tz qx qy qz qw` (stamps in ns)."""
    lines = []
    for (ref, q), t in poses.items():
        qq = quat_xyzw_from_rotmat(t[:3, :3])
        lines.append(f"{ref} {q} {t[0, 3]:.6f} {t[1, 3]:.6f} {t[2, 3]:.6f} {qq[0]:.9f} {qq[1]:.9f} {qq[2]:.9f} "
                     f"{qq[3]:.9f}")
    Path(path).write_text("\n".join(lines) + ("\n" if lines else ""))


def read_mlad(path: Path | str) -> dict[tuple[int, int], np.ndarray]:
    """Inverse of :func:`write_mlad`."""
    out = {}
    for i, line in enumerate(Path(path).read_text().splitlines(), start=1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) != 9:
            raise EvaluationError(f"{path}:{i}: expected 'ref_ts query_ts tx ty tz qx qy qz qw', got {len(parts)} values")
        try:
            vals = [float(v) for v in parts[2:]]
            out[(int(parts[0]), int(parts[1]))] = transform_from_tq(vals[:3], vals[3:], normalize=True)
        except ValueError as exc:
            raise EvaluationError(f"{path}:{i}: {exc}") from exc
    return out


MLAD_THRESHOLDS_M = (0.1, 0.2, 0.5)


def mlad_recall(estimated: Mapping[tuple[int, int], np.ndarray], truth: Mapping[tuple[int, int], np.ndarray],
                thresholds: tuple[float, ...] = MLAD_THRESHOLDS_M) -> dict[str, float]:
    """The challenge's public metric: translation recall of the relative poses over every true pair."""
    errs = np.array([np.linalg.norm(estimated[p][:3, 3] - t[:3, 3]) if p in estimated else np.inf
                     for p, t in truth.items()])
    n = max(len(errs), 1)
    return {f"{t:g}m": float((errs <= t).sum()) / n for t in thresholds}
