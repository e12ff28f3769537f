"""The consensus stage's chain problem: records, segments and scores that every solver shares.

The dynamic programs (:mod:`cyberloc_ros.consensus`) and the integer programs
(:mod:`cyberloc_ros.consensus_ip`) both build on these, so neither solver module imports
the other's internals. The conventions (invalid candidates, segments, ties) are stated in
:mod:`cyberloc_ros.consensus`.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable, Mapping, Sequence

import numpy as np

__all__ = [
    "ChainProblem",
    "ChainSolution",
    "ConsensusError",
    "best_single",
    "chain_pairs",
    "chain_segments",
    "evaluate_choice",
    "segment_scores",
]


class ConsensusError(ValueError):
    """Inconsistent consensus input (shapes, stamps, configuration) or a failed solver run."""


# ----------------------------------------------------------------------------------------------
# Problem and solution records


@dataclass(frozen=True, kw_only=True, eq=False)
class ChainProblem:
    """Layered candidate graph: per-frame masks and priorities, consecutive and skip edge scores.

    ``valid[k]`` (C_k,) bool, ``priority[k]`` (C_k,) tie-break weights (inlier counts),
    ``scores[k]`` (C_k, C_k+1), ``skip_scores[(k, l)]`` (C_k, C_l) for 2 <= l - k. Entries
    touching an invalid node are ignored (stored as -inf); entries between valid nodes must
    be finite.
    """

    valid: tuple[np.ndarray, ...]
    scores: tuple[np.ndarray, ...]
    priority: tuple[np.ndarray, ...] = ()
    skip_scores: Mapping[tuple[int, int], np.ndarray] = field(default_factory=dict)
    counts: np.ndarray = field(init=False, repr=False)   # (K,) number of valid candidates per frame
    # The same scores padded to C = max C_k with invalid (-inf) nodes, for the DP kernels.
    stacked_scores: np.ndarray = field(init=False, repr=False)     # (K-1, C, C)
    stacked_priority: np.ndarray = field(init=False, repr=False)   # (K, C)

    def __post_init__(self) -> None:
        valid = tuple(np.asarray(v, dtype=bool).reshape(-1) for v in self.valid)
        n = len(valid)
        if len(self.scores) != max(n - 1, 0):
            raise ConsensusError(f"{len(self.scores)} score matrices for {n} frames, expected {max(n - 1, 0)}")
        prio = tuple(self.priority) if len(self.priority) else tuple(np.zeros(len(v)) for v in valid)
        if len(prio) != n:
            raise ConsensusError(f"{len(prio)} priority vectors for {n} frames")
        prio = tuple(self._vector(f"priority[{k}]", p, len(valid[k])) for k, p in enumerate(prio))
        scores = tuple(self._edges(f"scores[{k}]", s, valid[k], valid[k + 1]) for k, s in enumerate(self.scores))
        skips: dict[tuple[int, int], np.ndarray] = {}
        for (k, l), s in sorted(self.skip_scores.items()):
            if not (0 <= k and l < n and l - k >= 2):
                raise ConsensusError(f"skip edge {(k, l)} must satisfy 0 <= k, k + 2 <= l < {n}")
            skips[(int(k), int(l))] = self._edges(f"skip_scores[{(k, l)}]", s, valid[k], valid[l])
        object.__setattr__(self, "valid", valid)
        object.__setattr__(self, "counts", np.array([int(v.sum()) for v in valid], dtype=np.int64))
        object.__setattr__(self, "priority", prio)
        object.__setattr__(self, "scores", scores)
        object.__setattr__(self, "skip_scores", skips)
        sizes = [len(v) for v in valid]
        c = max(sizes, default=0)
        if min(sizes, default=0) == c:
            st_s = np.stack(scores) if scores else np.zeros((0, c, c))
            st_p = np.stack(prio) if prio else np.zeros((0, c))
        else:
            st_s, st_p = np.full((max(n - 1, 0), c, c), -np.inf), np.zeros((n, c))
            for k in range(n):
                st_p[k, :sizes[k]] = prio[k]
                if k < n - 1:
                    st_s[k, :sizes[k], :sizes[k + 1]] = scores[k]
        object.__setattr__(self, "stacked_scores", st_s)
        object.__setattr__(self, "stacked_priority", st_p)

    @staticmethod
    def _vector(name: str, p: np.ndarray, c: int) -> np.ndarray:
        a = np.asarray(p, dtype=np.float64)
        if a.shape != (c,) or not np.all(np.isfinite(a)):
            raise ConsensusError(f"{name}: {a.shape=} but expected finite ({c},)")
        return a

    @staticmethod
    def _edges(name: str, s: np.ndarray, va: np.ndarray, vb: np.ndarray) -> np.ndarray:
        a = np.array(s, dtype=np.float64)
        if a.shape != (len(va), len(vb)):
            raise ConsensusError(f"{name}: {a.shape=} but expected ({len(va)}, {len(vb)})")
        both = va[:, None] & vb[None, :]
        if not np.all(np.isfinite(a[both])):
            raise ConsensusError(f"{name}: non-finite score between valid candidates")
        a[~both] = -np.inf
        return a

    @property
    def num_frames(self) -> int:
        """Number of frames K."""
        return len(self.valid)

    @property
    def max_skip(self) -> int:
        """Largest frame distance of an edge (1 without skip edges)."""
        return max([1, *(l - k for k, l in self.skip_scores)])


@dataclass(frozen=True, kw_only=True, eq=False)
class ChainSolution:
    """Chosen candidate index per frame (-1 = no candidate), total score and per-segment scores."""

    choice: np.ndarray
    score: float
    segments: tuple[tuple[int, int], ...]
    segment_scores: tuple[float, ...]


def chain_segments(problem: ChainProblem) -> tuple[tuple[int, int], ...]:
    """Half-open frame ranges [start, stop) joined by edges; frames with no valid candidate split."""
    nonempty = problem.counts > 0
    if not problem.skip_scores:                      # runs of frames with candidates
        edges = np.diff(np.concatenate([[0], nonempty.astype(np.int8), [0]]))
        return tuple(zip(np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist()))
    reach = np.arange(problem.num_frames)            # furthest frame each frame links forward to
    reach[:-1] = np.where(nonempty[:-1] & nonempty[1:], reach[:-1] + 1, reach[:-1])
    for k, l in problem.skip_scores:
        if nonempty[k] and nonempty[l]:
            reach[k] = max(reach[k], l)
    nonempty = nonempty.tolist()
    reach = reach.tolist()
    segs: list[tuple[int, int]] = []
    k = 0
    while k < problem.num_frames:
        if not nonempty[k]:
            k += 1
            continue
        start, end = k, reach[k]
        while k < end:
            k += 1
            end = max(end, reach[k])
        segs.append((start, end + 1))
        k = end + 1
    return tuple(segs)


def chain_pairs(problem: ChainProblem) -> Iterable[tuple[int, int, np.ndarray]]:
    """Every scored frame pair (k, l, scores): consecutive edges first, then skip edges."""
    for k, s in enumerate(problem.scores):
        yield k, k + 1, s
    for (k, l), s in problem.skip_scores.items():
        yield k, l, s


def evaluate_choice(problem: ChainProblem, choice: Sequence[int] | np.ndarray) -> float:
    """Total score of a selection (one index per frame, -1 exactly for frames with no valid candidate)."""
    c = np.asarray(choice, dtype=np.int64)
    if c.shape != (problem.num_frames,):
        raise ConsensusError(f"{c.shape=} but expected ({problem.num_frames},)")
    for k, v in enumerate(problem.valid):
        if (c[k] < 0) == bool(v.any()) or (c[k] >= 0 and not (c[k] < len(v) and v[c[k]])):
            raise ConsensusError(f"choice {int(c[k])} for frame {k} with valid candidates {np.flatnonzero(v)}")
    return float(sum(s[c[k], c[l]] for k, l, s in chain_pairs(problem) if c[k] >= 0 and c[l] >= 0))


def segment_scores(problem: ChainProblem, choice: np.ndarray,
                   segs: tuple[tuple[int, int], ...]) -> tuple[float, ...]:
    """Summed edge scores of a selection, one total per segment of ``segs``."""
    seg_of = np.zeros(problem.num_frames, dtype=np.int64)
    for i, (a, b) in enumerate(segs):
        seg_of[a:b] = i
    out = [0.0] * len(segs)
    c = choice.tolist()
    for k, l, s in chain_pairs(problem):
        if c[k] >= 0 and c[l] >= 0:                  # both chosen: one segment by construction
            out[seg_of[k]] += float(s[c[k], c[l]])
    return tuple(out)


def best_single(problem: ChainProblem, k: int) -> int:
    """Most inliers (priority), then lowest index, among frame k's valid candidates."""
    idx = np.flatnonzero(problem.valid[k])
    return int(idx[int(np.argmax(problem.priority[k][idx]))])
