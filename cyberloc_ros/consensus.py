"""Multi-session consensus set maximization: pick one map's pose per query frame (tech report Sec. 5).

The frames of a query sequence form a layered graph: node (k, i) is candidate i of frame k
(index into ``FrameCandidates.candidates``), and the edge (k, i) -> (k+1, j) scores
S[k, i, j] = number of 2D-2D matches between the frames whose Sampson error under the
relative pose implied by the two candidates is below ``sampson_threshold_px``. The
selection maximises the summed score of the chosen path.

Conventions, fixed here and used by every solver:

* A failed candidate (``world_from_cam0 is None``) is not a node: its score rows and columns
  are ``-inf`` and no solver ever chooses it.
* A frame with no valid candidate ends the chain: the frames on either side are independent
  segments, solved separately, and the frame gets a "no global pose" decision. Skip edges
  (``max_skip > 1``) that jump over such a frame keep its neighbours in one segment.
* Missing 2D-2D matches between two frames give zero scores (no evidence, no split).
* Ties: among paths of equal score the solvers prefer the larger sum of the chosen
  candidates' inlier counts, then lower candidate indices (the DP keeps the lowest-index
  predecessor and end node). A single-frame segment therefore takes the candidate with most
  inliers. The integer programs return *an* optimal path, not necessarily the same tie.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, replace
from typing import Iterable, Sequence

import numpy as np

from cyberloc_ros.consensus_chain import (
    ChainProblem,
    ChainSolution,
    ConsensusError,
    chain_pairs,
    chain_segments,
    evaluate_choice,
    segment_scores,
)
from cyberloc_ros.geometry import invert_transform
from cyberloc_ros.records import Candidate, FrameCandidates, TwoViewMatches
from cyberloc_ros.twoview import MIN_BASELINE_M, CameraLike, intrinsic_matrix, sampson_errors_px_batch

__all__ = [
    "PRESETS",
    "ChainProblem",
    "ChainSolution",
    "ConsensusConfig",
    "ConsensusError",
    "ConsensusWindow",
    "Decision",
    "Selection",
    "build_chain",
    "chain_segments",
    "evaluate_choice",
    "pose_recall",
    "score_matrix",
    "select_consensus",
    "select_greedy",
    "select_reference",
    "skip_benefit",
    "solve_chain",
    "solve_skip_dp",
    "solve_viterbi",
]

SOLVERS = ("dp", "ip")


@dataclass(frozen=True, kw_only=True)
class ConsensusConfig:
    """Parameters of the consensus stage (batch selection and the online window)."""

    sampson_threshold_px: float = 2.0   # a 2D-2D match supports a candidate pair below this error
    min_baseline_m: float = MIN_BASELINE_M  # relative poses shorter than this are scored as rotations
    solver: str = "dp"                  # batch solver: "dp" (exact, default) or "ip" (paper, PuLP + CBC)
    max_skip: int = 1                   # 1 = consecutive edges (paper); s > 1 adds edges k -> k+2..k+s
    window: int = 30                    # online: frames kept in the sliding window
    lag: int = 0                        # online: decide frame t - lag when frame t arrives
    max_gap_s: float = 1.0              # online: a larger forward stamp gap resets the window
    ip_threads: int = 1                 # CBC threads (1 keeps runs reproducible)
    ip_time_limit_s: float | None = None  # CBC time limit; a non-optimal stop raises ConsensusError

    def __post_init__(self) -> None:
        if not (self.sampson_threshold_px > 0 and math.isfinite(self.sampson_threshold_px)):
            raise ConsensusError(f"sampson_threshold_px={self.sampson_threshold_px} must be positive and finite")
        if self.solver not in SOLVERS:
            raise ConsensusError(f"solver={self.solver!r} but expected one of {SOLVERS}")
        if self.max_skip < 1:
            raise ConsensusError(f"max_skip={self.max_skip} must be >= 1 (1 = consecutive edges only)")
        if self.window < 1 or not 0 <= self.lag < self.window:
            raise ConsensusError(f"need window >= 1 and 0 <= lag < window, got {self.window=}, {self.lag=}")
        if not self.max_gap_s > 0:
            raise ConsensusError(f"max_gap_s={self.max_gap_s} must be positive")
        if self.ip_threads < 1:
            raise ConsensusError(f"ip_threads={self.ip_threads} must be >= 1")


PRESETS: dict[str, ConsensusConfig] = {
    "online": ConsensusConfig(),                 # DP, decide the newest frame at once
    "smoothed": ConsensusConfig(lag=5),          # DP, 5 frames of look-ahead
    "paper": ConsensusConfig(solver="ip"),       # the report's integer program (batch)
    "skip2": ConsensusConfig(max_skip=2),        # beyond the paper: edges k -> k+2 too
}


# ----------------------------------------------------------------------------------------------
# Exact dynamic programs


def _lex_step(p: np.ndarray, q: np.ndarray, s: np.ndarray,
              prio_next: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One max-plus step (..., n) -> (..., m): best score, best tie-break sum among them, argmax."""
    tot = p[..., :, None] + s
    best = tot.max(axis=-2)
    qq = np.where(tot == best[..., None, :], q[..., :, None], -np.inf)
    return best, qq.max(axis=-2) + prio_next, qq.argmax(axis=-2)


def _lex_argmax(p: np.ndarray, q: np.ndarray) -> int:
    """Flat index of the largest p, ties by largest q, then lowest index."""
    return int(np.argmax(np.where(p == p.max(), q, -np.inf)))


# Up to this many candidates per frame a scalar Python loop beats numpy's per-call overhead.
_SCALAR_KERNEL_MAX_C = 8
# From this many frames on, the log-depth scan kernel beats the scalar loop.
_SCAN_KERNEL_MIN_FRAMES = 256
# The scan sums in another order than the sequential kernels: it runs only while every sum is
# an exactly representable integer.
_EXACT_INT_LIMIT = 2.0 ** 53
KERNELS = ("auto", "scalar", "numpy", "scan")


def _viterbi_scalar(s_rows: list[list[list[float]]], prio: list[list[float]],
                    p0: list[float]) -> tuple[list[int], float]:
    """Lexicographic Viterbi on nested lists; same rule as `_lex_step` (first index among exact ties)."""
    p = p0
    q = list(prio[0])
    backs = []
    for s, pr in zip(s_rows, prio[1:]):
        np_, nq, nb = [], [], []
        for j in range(len(pr)):
            bi, bp, bq = 0, p[0] + s[0][j], q[0]
            for i in range(1, len(p)):
                v = p[i] + s[i][j]
                if v > bp or (v == bp and q[i] > bq):
                    bi, bp, bq = i, v, q[i]
            np_.append(bp)
            nq.append(bq + pr[j])
            nb.append(bi)
        p, q = np_, nq
        backs.append(nb)
    j, bp, bq = 0, p[0], q[0]
    for i in range(1, len(p)):
        if p[i] > bp or (p[i] == bp and q[i] > bq):
            j, bp, bq = i, p[i], q[i]
    return _backtrack(backs, j), bp


def _backtrack(backs: list[list[int]], j: int) -> list[int]:
    path = [j]
    for nb in reversed(backs):
        j = nb[j]
        path.append(j)
    return path[::-1]


def _viterbi_numpy(s_mats: list[np.ndarray], prio: list[np.ndarray], p0: np.ndarray) -> tuple[list[int], float]:
    """Lexicographic Viterbi with `_lex_step` (the kernel the online window uses)."""
    p, q = p0, prio[0]
    backs = []
    for s, pr in zip(s_mats, prio[1:]):
        p, q, back = _lex_step(p, q, s, pr)
        backs.append(back.tolist())
    j = _lex_argmax(p, q)
    return _backtrack(backs, j), float(p[j])


def _max_over(t: np.ndarray, axis: int) -> np.ndarray:
    """Max over a short axis by pairwise maxima (much faster than a strided reduction)."""
    t = np.moveaxis(t, axis, 0)
    best = t[0]
    for i in range(1, len(t)):
        best = np.maximum(best, t[i])
    return best


def _scan_forward(v0: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """Max-plus forward values at frames 0..N of N transfers (N, C, C), by recursive doubling."""
    n = len(trans)
    if n <= 16:
        out = [v0]
        for k in range(n):
            v0 = _max_over(v0[:, None] + trans[k], 0)
            out.append(v0)
        return np.stack(out)
    half = n // 2
    even, odd = trans[0:2 * half:2], trans[1:2 * half:2]
    coarse = _scan_forward(v0, _max_over(even[:, :, :, None] + odd[:, None], 2))   # frames 0, 2, ..
    out = np.empty((n + 1, trans.shape[2]))
    out[0:2 * half + 1:2] = coarse
    out[1:2 * half:2] = _max_over(coarse[:half, :, None] + even, 1)
    if n % 2:
        out[n] = _max_over(out[n - 1][:, None] + trans[n - 1], 0)
    return out


def _viterbi_scan(s: np.ndarray, prio: np.ndarray, p0: np.ndarray) -> tuple[list[int], float] | None:
    """Lexicographic Viterbi by a log-depth max-plus scan on keys score * B + inliers; None if not exact.

    With integer scores, non-negative integer priorities and B a power of two above any path's
    priority sum, the keys order paths exactly like (score, priority sum) and every sum is
    exact, so forward values and first-index ties equal the sequential kernels'.
    """
    fin = s[np.isfinite(s)]
    if not (np.all(fin == np.round(fin)) and np.all(prio == np.round(prio)) and prio.min(initial=0.0) >= 0):
        return None
    q_total = float(prio.max(axis=1).sum())
    base = 2.0 ** math.ceil(math.log2(q_total + 1.0))
    if float(np.abs(fin).max(initial=0.0)) * max(len(s), 1) * base + q_total >= _EXACT_INT_LIMIT:
        return None
    trans = s * base + prio[1:, None, :]
    fwd = _scan_forward(np.where(np.isfinite(p0), prio[0], -np.inf), trans)
    back = np.argmax(fwd[:-1, :, None] + trans, axis=1)
    path = _backtrack(back.tolist(), int(np.argmax(fwd[-1])))
    idx = np.asarray(path)
    return path, float(s[np.arange(len(s)), idx[:-1], idx[1:]].sum())


def solve_viterbi(problem: ChainProblem, *, kernel: str = "auto") -> ChainSolution:
    """Exact longest path over the layered graph (consecutive edges only), segment by segment.

    Kernels: "scalar" (Python loops), "numpy" (the online window's step), "scan" (log-depth
    max-plus scan; integer scores and inlier counts only, else it falls back to "scalar");
    "auto" picks the fastest. All apply the same tie rule and choose identically.
    """
    if problem.skip_scores:
        raise ConsensusError("solve_viterbi handles consecutive edges only; use solve_skip_dp for skip edges")
    if kernel not in KERNELS:
        raise ConsensusError(f"kernel={kernel!r} but expected one of {KERNELS}")
    choice = np.full(problem.num_frames, -1, dtype=np.int64)
    segs = chain_segments(problem)
    seg_scores = []
    c = problem.stacked_priority.shape[1] if problem.num_frames else 0
    for a, b in segs:
        # Failed and padding candidates stay in place: their -inf scores never beat a valid node.
        s, prio = problem.stacked_scores[a:b - 1], problem.stacked_priority[a:b]
        p0 = np.full(c, -np.inf)
        p0[:len(problem.valid[a])][problem.valid[a]] = 0.0
        use = kernel
        if use == "scan" or (use == "auto" and b - a >= _SCAN_KERNEL_MIN_FRAMES):
            found = _viterbi_scan(s, prio, p0)
            if found is not None:
                choice[a:b] = found[0]
                seg_scores.append(found[1])
                continue
            use = "scalar" if use == "scan" else "auto"
        if use == "auto":
            use = "scalar" if c <= _SCALAR_KERNEL_MAX_C else "numpy"
        if use == "scalar":
            path, best = _viterbi_scalar(s.tolist(), prio.tolist(), p0.tolist())
        else:
            path, best = _viterbi_numpy(list(s), list(prio), p0)
        choice[a:b] = path
        seg_scores.append(float(best))
    return ChainSolution(choice=choice, score=float(sum(seg_scores)), segments=segs,
                         segment_scores=tuple(seg_scores))


def solve_skip_dp(problem: ChainProblem) -> ChainSolution:
    """Exact DP with skip edges: the state is the last s choices (s = problem.max_skip); C^s states."""
    s_max = problem.max_skip
    choice = np.full(problem.num_frames, -1, dtype=np.int64)
    segs = chain_segments(problem)
    for a, b in segs:
        n_loc = b - a
        idx = [np.flatnonzero(problem.valid[k]) for k in range(a, b)]
        size = [max(1, len(i)) for i in idx]     # an empty inner frame is one dummy node
        prio = [problem.priority[a + t][idx[t]] if len(idx[t]) else np.zeros(1) for t in range(n_loc)]

        def pair(t0: int, t1: int) -> np.ndarray | None:
            full = problem.scores[a + t0] if t1 == t0 + 1 else problem.skip_scores.get((a + t0, a + t1))
            if full is None or not len(idx[t0]) or not len(idx[t1]):
                return None
            return full[np.ix_(idx[t0], idx[t1])]

        v = np.zeros(size[0])
        q = prio[0].copy()
        backs: list[np.ndarray | None] = [None]
        for t in range(1, n_loc):
            m = min(t, s_max)                     # v spans frames t-m .. t-1
            gain = np.zeros(v.shape + (size[t],))
            for d in range(1, m + 1):
                sc = pair(t - d, t)
                if sc is not None:
                    shape = [1] * (m + 1)
                    shape[m - d], shape[m] = size[t - d], size[t]
                    gain = gain + sc.reshape(shape)
            tot = v[..., None] + gain
            tq = np.broadcast_to(q[..., None] + prio[t], tot.shape)
            if m == s_max:                        # drop frame t - s_max, keep its best value
                best = tot.max(axis=0)
                qq = np.where(tot == best[None], tq, -np.inf)
                backs.append(qq.argmax(axis=0))
                v, q = best, qq.max(axis=0)
            else:
                backs.append(None)
                v, q = tot, np.array(tq)
        state = list(np.unravel_index(_lex_argmax(v.ravel(), q.ravel()), v.shape))
        loc = np.zeros(n_loc, dtype=np.int64)
        first = n_loc - len(state)
        loc[first:] = state
        for t in range(n_loc - 1, s_max - 1, -1):  # backs[t] gives frame t - s_max from frames t-s_max+1..t
            back = backs[t]
            if back is not None:
                loc[t - s_max] = back[tuple(loc[t - s_max + 1:t + 1])]
        for t in range(n_loc):
            if len(idx[t]):
                choice[a + t] = idx[t][loc[t]]
    seg_scores = segment_scores(problem, choice, segs)
    return ChainSolution(choice=choice, score=float(sum(seg_scores)), segments=segs, segment_scores=seg_scores)


def solve_chain(problem: ChainProblem, config: ConsensusConfig) -> ChainSolution:
    """Solve with the configured solver: DP (Viterbi or skip DP) or the integer program (paper or skip)."""
    skip = bool(problem.skip_scores)
    if config.solver == "dp":
        return solve_skip_dp(problem) if skip else solve_viterbi(problem)
    from cyberloc_ros import consensus_ip

    solve = consensus_ip.solve_skip_ip if skip else consensus_ip.solve_paper_ip
    return solve(problem, threads=config.ip_threads, time_limit_s=config.ip_time_limit_s)


# ----------------------------------------------------------------------------------------------
# Scores from poses and 2D-2D matches


def score_matrix(frame_k: FrameCandidates, frame_m: FrameCandidates, matches: TwoViewMatches,
                 camera: CameraLike, config: ConsensusConfig) -> np.ndarray:
    """(C_k, C_m) Sampson inlier counts of `matches` (k -> m) per candidate pair; -inf for failed candidates."""
    if (matches.stamp_a_ns, matches.stamp_b_ns) != (frame_k.stamp_ns, frame_m.stamp_ns):
        raise ConsensusError(f"matches {matches.stamp_a_ns}->{matches.stamp_b_ns} do not link frames "
                             f"{frame_k.stamp_ns}->{frame_m.stamp_ns}")
    k = intrinsic_matrix(camera)
    out = np.full((len(frame_k.candidates), len(frame_m.candidates)), -np.inf)
    ia = [i for i, c in enumerate(frame_k.candidates) if c.ok]
    ib = [j for j, c in enumerate(frame_m.candidates) if c.ok]
    if not ia or not ib:
        return out
    if len(matches) == 0:
        out[np.ix_(ia, ib)] = 0.0
        return out
    world_from_a = np.stack([frame_k.candidates[i].world_from_cam0 for i in ia])   # (A, 4, 4)
    b_from_world = np.stack([invert_transform(frame_m.candidates[j].world_from_cam0) for j in ib])
    b_from_a = np.einsum("bij,ajk->abik", b_from_world, world_from_a).reshape(-1, 4, 4)
    err = sampson_errors_px_batch(b_from_a, matches.uv_a, matches.uv_b, k, k,
                                  min_baseline_m=config.min_baseline_m)
    counts = np.count_nonzero(err < config.sampson_threshold_px, axis=1).reshape(len(ia), len(ib))
    out[np.ix_(ia, ib)] = counts
    return out


def _priority(frame: FrameCandidates) -> np.ndarray:
    return np.array([float(c.num_inliers) if c.ok else 0.0 for c in frame.candidates])


def build_chain(frames: Sequence[FrameCandidates], matches: Iterable[TwoViewMatches | None],
                camera: CameraLike, config: ConsensusConfig) -> ChainProblem:
    """The chain problem of a sequence; `matches` are linked to frames by stamps.

    Pairs of frames 1 apart give consecutive scores, 2..max_skip apart skip scores; pairs
    further apart are ignored. Consecutive frames without matches score 0.
    """
    stamps = [f.stamp_ns for f in frames]
    if any(b <= a for a, b in zip(stamps, stamps[1:])):
        raise ConsensusError("frame stamps must be strictly increasing")
    index = {s: k for k, s in enumerate(stamps)}
    valid = [np.array([c.ok for c in f.candidates], dtype=bool) for f in frames]
    scores: list[np.ndarray | None] = [None] * max(len(frames) - 1, 0)
    skips: dict[tuple[int, int], np.ndarray] = {}
    for m in matches:
        if m is None:
            continue
        if m.stamp_a_ns not in index or m.stamp_b_ns not in index:
            raise ConsensusError(f"matches {m.stamp_a_ns}->{m.stamp_b_ns} refer to a stamp not in the frames")
        k, l = index[m.stamp_a_ns], index[m.stamp_b_ns]
        if l <= k:
            raise ConsensusError(f"matches {m.stamp_a_ns}->{m.stamp_b_ns} must go forward in time")
        if l - k > config.max_skip:
            continue
        if (l == k + 1 and scores[k] is not None) or (k, l) in skips:
            raise ConsensusError(f"two sets of matches for frames {m.stamp_a_ns}->{m.stamp_b_ns}")
        s = score_matrix(frames[k], frames[l], m, camera, config)
        if l == k + 1:
            scores[k] = s
        else:
            skips[(k, l)] = s
    filled = tuple(np.zeros((len(valid[k]), len(valid[k + 1]))) if s is None else s for k, s in enumerate(scores))
    return ChainProblem(valid=tuple(valid), scores=filled, priority=tuple(_priority(f) for f in frames),
                        skip_scores=skips)


# ----------------------------------------------------------------------------------------------
# Decisions


@dataclass(frozen=True, kw_only=True, eq=False)
class Decision:
    """The consensus outcome for one frame: the chosen candidate, or no global pose and why.

    ``score`` is the total score of the optimal path the decision was read from (its segment,
    and online its window); ``support`` the scores of that path's edges touching this frame.
    """

    stamp_ns: int
    map_id: str | None
    candidate: Candidate | None
    candidate_index: int | None
    score: float
    support: float = 0.0
    reason: str | None = None

    @property
    def ok(self) -> bool:
        """True when a global pose was chosen."""
        return self.candidate is not None


def _no_pose_reason(frame: FrameCandidates) -> str:
    if not frame.candidates:
        return "no candidates"
    why = "; ".join(f"{c.map_id}: {c.failure}" for c in frame.candidates)
    return f"all {len(frame.candidates)} candidates failed ({why})"


def _no_pose(frame: FrameCandidates, reason: str | None = None) -> Decision:
    return Decision(stamp_ns=frame.stamp_ns, map_id=None, candidate=None, candidate_index=None,
                    score=0.0, reason=reason or _no_pose_reason(frame))


def _chosen(frame: FrameCandidates, index: int, score: float, support: float) -> Decision:
    c = frame.candidates[index]
    return Decision(stamp_ns=frame.stamp_ns, map_id=c.map_id, candidate=c, candidate_index=int(index),
                    score=float(score), support=float(support))


@dataclass(frozen=True, kw_only=True, eq=False)
class Selection:
    """A batch consensus result: one decision per frame and the solver's solution."""

    decisions: tuple[Decision, ...]
    solution: ChainSolution


def _decisions(frames: Sequence[FrameCandidates], problem: ChainProblem, sol: ChainSolution) -> tuple[Decision, ...]:
    seg_of = {}
    for si, (a, b) in enumerate(sol.segments):
        for k in range(a, b):
            seg_of[k] = si
    support = np.zeros(problem.num_frames)
    c = sol.choice
    for k, l, s in chain_pairs(problem):
        if c[k] >= 0 and c[l] >= 0:
            support[k] += s[c[k], c[l]]
            support[l] += s[c[k], c[l]]
    out = []
    for k, f in enumerate(frames):
        if c[k] < 0:
            out.append(_no_pose(f))
        else:
            out.append(_chosen(f, int(c[k]), sol.segment_scores[seg_of[k]], support[k]))
    return tuple(out)


def select_consensus(frames: Sequence[FrameCandidates], matches: Iterable[TwoViewMatches | None],
                     camera: CameraLike, config: ConsensusConfig) -> Selection:
    """Batch consensus over a whole sequence with the configured solver."""
    problem = build_chain(frames, matches, camera, config)
    sol = solve_chain(problem, config)
    return Selection(decisions=_decisions(frames, problem, sol), solution=sol)


def select_greedy(frames: Sequence[FrameCandidates]) -> list[Decision]:
    """Baseline: per frame the valid candidate with most inliers (ties: lowest index; score NaN)."""
    out = []
    for f in frames:
        ok = [i for i, c in enumerate(f.candidates) if c.ok]
        if not ok:
            out.append(_no_pose(f))
        else:
            best = max(ok, key=lambda i: (f.candidates[i].num_inliers, -i))
            out.append(_chosen(f, best, math.nan, math.nan))
    return out


def select_reference(frames: Sequence[FrameCandidates], map_id: str) -> list[Decision]:
    """Baseline Ref_i: map `map_id`'s candidate in every frame, or no pose when absent or failed (score NaN)."""
    out = []
    for f in frames:
        hits = [i for i, c in enumerate(f.candidates) if c.map_id == map_id]
        if not hits:
            out.append(_no_pose(f, f"map {map_id!r} has no candidate"))
        elif not f.candidates[hits[0]].ok:
            out.append(_no_pose(f, f"map {map_id!r} failed: {f.candidates[hits[0]].failure}"))
        else:
            out.append(_chosen(f, hits[0], math.nan, math.nan))
    return out


# ----------------------------------------------------------------------------------------------
# Evaluation helpers (whether skip edges help is measured on real data with these)


def pose_recall(decisions: Sequence[Decision], world_from_cam0_gt: Sequence[np.ndarray | None],
                thresholds_m: Sequence[float] = (0.05, 0.1, 0.2, 0.5, 1.0, 3.0)) -> dict[str, float]:
    """Fraction of frames with ground truth whose chosen position is within each threshold (no pose = miss)."""
    if len(decisions) != len(world_from_cam0_gt):
        raise ConsensusError(f"{len(decisions)} decisions but {len(world_from_cam0_gt)} ground-truth poses")
    errs = [np.inf if not d.ok else float(np.linalg.norm(d.candidate.world_from_cam0[:3, 3] - gt[:3, 3]))
            for d, gt in zip(decisions, world_from_cam0_gt) if gt is not None]
    n = max(len(errs), 1)
    return {f"recall@{t:g}m": sum(e <= t for e in errs) / n for t in thresholds_m}


def skip_benefit(frames: Sequence[FrameCandidates], matches: Sequence[TwoViewMatches | None],
                 camera: CameraLike, world_from_cam0_gt: Sequence[np.ndarray | None], *,
                 config: ConsensusConfig = ConsensusConfig(), max_skips: Sequence[int] = (1, 2, 3),
                 thresholds_m: Sequence[float] = (0.05, 0.1, 0.2, 0.5, 1.0, 3.0)) -> dict[int, dict[str, float]]:
    """Recall per max_skip (with `matches` holding consecutive and skip pairs) and frames changed vs max_skip=1."""
    results: dict[int, dict[str, float]] = {}
    base: np.ndarray | None = None
    for s in sorted(set([1, *max_skips])):
        sel = select_consensus(frames, matches, camera, replace(config, max_skip=s))
        row = pose_recall(sel.decisions, world_from_cam0_gt, thresholds_m)
        if base is None:
            base = sel.solution.choice
        row["changed_frames"] = float(np.count_nonzero(sel.solution.choice != base))
        row["score"] = sel.solution.score
        if s in max_skips:
            results[s] = row
    return results


# ----------------------------------------------------------------------------------------------
# Online sliding window


@dataclass
class _Step:
    t: int                # absolute frame index this step enters
    row0: int             # start frame of row 0 of the forward rows it was computed from
    back: np.ndarray      # (rows, n_t) predecessor (compressed index) per start row and node
    scores: np.ndarray    # (n_{t-1}, n_t) compressed edge scores


class ConsensusWindow:
    """Online consensus over the last `config.window` frames, deciding frame t - `config.lag` at frame t.

    The decision for frame d emitted while frame t is the newest equals the batch DP
    (:func:`solve_viterbi`) over frames [t - window + 1, t] read at d. Forward scores are kept
    for every start frame in the window, so a push is one vectorised max-plus step plus a
    backtrack of `lag` steps. Frames with no valid candidate close the segment: its pending
    frames are decided at once, then the empty frame gets a "no global pose" decision.
    A push whose stamp is <= the previous stamp, or later by more than `max_gap_s`, is a time
    jump: the pending frames are decided (as by :meth:`flush`) and the window restarts.
    Online selection always uses the DP and consecutive edges (``max_skip`` must be 1).
    """

    def __init__(self, config: ConsensusConfig, camera: CameraLike | None = None) -> None:
        if config.max_skip != 1:
            raise ConsensusError(f"the online window supports max_skip=1 only, got {config.max_skip}")
        self.config = config
        self.camera = None if camera is None else intrinsic_matrix(camera)
        self.num_resets = 0
        self.reset()

    def reset(self) -> None:
        """Forget everything, including pending frames (no decisions are emitted)."""
        self._t = 0                                # absolute index of the next frame
        self._last_stamp: int | None = None
        self._last_frame: FrameCandidates | None = None
        self._seg_start: int | None = None         # None: the previous frame ended a segment
        self._pending: deque[tuple[int, FrameCandidates, np.ndarray]] = deque()
        self._steps: deque[_Step] = deque(maxlen=self.config.lag + 1)
        self._rows_p = np.zeros((0, 0))
        self._rows_q = np.zeros((0, 0))
        self._row0 = 0
        self._idx_prev = np.zeros(0, dtype=np.int64)

    @property
    def pending(self) -> int:
        """Number of frames pushed but not yet decided."""
        return len(self._pending)

    def push(self, frame: FrameCandidates, matches_from_previous: TwoViewMatches | None) -> list[Decision]:
        """Add the newest frame with its 2D-2D matches from the previous frame; return new decisions."""
        scores = None
        prev = self._last_frame
        if (matches_from_previous is not None and prev is not None and not self._is_jump(frame.stamp_ns)
                and self._seg_start is not None and frame.valid()):
            if self.camera is None:
                raise ConsensusError("ConsensusWindow needs a camera to score 2D-2D matches; pass camera=")
            scores = score_matrix(prev, frame, matches_from_previous, self.camera, self.config)
        return self.push_scores(frame, scores)

    def push_scores(self, frame: FrameCandidates, scores_from_previous: np.ndarray | None) -> list[Decision]:
        """Like :meth:`push` with the (C_prev, C) score matrix precomputed (None = no matches, zeros)."""
        out: list[Decision] = []
        jump = self._is_jump(frame.stamp_ns)
        idx = np.array([i for i, c in enumerate(frame.candidates) if c.ok], dtype=np.int64)
        linked = not jump and self._seg_start is not None and len(idx) > 0
        s = None
        if linked:                                 # validate before touching the state
            if scores_from_previous is None:
                s = np.zeros((len(self._idx_prev), len(idx)))
            else:
                full = np.asarray(scores_from_previous, dtype=np.float64)
                expected = (len(self._last_frame.candidates), len(frame.candidates))
                if full.shape != expected:
                    raise ConsensusError(f"scores_from_previous: {full.shape=} but expected {expected}")
                s = full[np.ix_(self._idx_prev, idx)]
                if not np.all(np.isfinite(s)):
                    raise ConsensusError(f"frame {frame.stamp_ns}: non-finite score between valid candidates")
        if jump:
            out.extend(self.flush())
            self.num_resets += 1
        t = self._t
        self._t += 1
        self._last_stamp = frame.stamp_ns
        self._last_frame = frame
        if not len(idx):
            out.extend(self._decide(t, len(self._pending)))
            out.append(_no_pose(frame))
            self._seg_start = None
            return out
        prio = _priority(frame)[idx]
        if not linked:
            self._seg_start, self._row0 = t, t
            self._rows_p, self._rows_q = np.zeros((1, len(idx))), prio[None].copy()
            self._steps.clear()
        else:
            p, q, back = _lex_step(self._rows_p, self._rows_q, s, prio)
            self._steps.append(_Step(t=t, row0=self._row0, back=back, scores=s))
            drop = max(0, t - self.config.window + 1 - self._row0)   # starts that left the window
            self._rows_p = np.concatenate([p[drop:], np.zeros((1, len(idx)))])
            self._rows_q = np.concatenate([q[drop:], prio[None]])
            self._row0 += drop
        self._idx_prev = idx
        self._pending.append((t, frame, idx))
        if self._pending[0][0] <= t - self.config.lag:
            out.extend(self._decide(t, 1))
        return out

    def flush(self) -> list[Decision]:
        """Decide every pending frame with the current window, then restart (end of sequence)."""
        out = self._decide(self._t - 1, len(self._pending))
        self.reset()
        return out

    def _is_jump(self, stamp_ns: int) -> bool:
        last = self._last_stamp
        return last is not None and (stamp_ns <= last or stamp_ns - last > self.config.max_gap_s * 1e9)

    def _decide(self, t_now: int, count: int) -> list[Decision]:
        """Decide the `count` oldest pending frames with the window whose newest frame is `t_now`.

        The segment ends at the newest pending frame; `t_now` may be one later (an empty frame).
        """
        if not count or not self._pending:
            return []
        end = self._pending[-1][0]
        start = max(self._seg_start, t_now - self.config.window + 1)
        r = start - self._row0
        j = _lex_argmax(self._rows_p[r], self._rows_q[r])
        total = float(self._rows_p[r, j])
        oldest = self._pending[0][0]
        path = {end: j}
        edge = {}                                  # frame tau -> score of edge (tau-1, tau) on the path
        steps = {st.t: st for st in self._steps}
        for tau in range(end, max(oldest, start + 1) - 1, -1):
            st = steps[tau]
            jp = int(st.back[start - st.row0, path[tau]])
            edge[tau] = float(st.scores[jp, path[tau]])
            path[tau - 1] = jp
        out = []
        for _ in range(count):
            d, frame, idx = self._pending.popleft()
            support = edge.get(d, 0.0) + edge.get(d + 1, 0.0)
            out.append(_chosen(frame, int(idx[path[d]]), total, support))
        return out
