"""Consensus set maximization: scores, DP == IP (paper and skip edges), chain splitting, online window."""
from __future__ import annotations

import itertools
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cyberloc_ros.consensus import (
    PRESETS,
    ChainProblem,
    ConsensusConfig,
    ConsensusError,
    ConsensusWindow,
    build_chain,
    chain_segments,
    evaluate_choice,
    pose_recall,
    score_matrix,
    select_consensus,
    select_greedy,
    select_reference,
    skip_benefit,
    solve_skip_dp,
    solve_viterbi,
)
from cyberloc_ros.consensus import _viterbi_scan
from cyberloc_ros.consensus_ip import solve_paper_ip, solve_skip_ip
from cyberloc_ros.geometry import invert_transform, make_transform, transform_points
from cyberloc_ros.records import Candidate, FrameCandidates, TwoViewMatches

K = np.array([[500.0, 0.0, 400.0], [0.0, 500.0, 300.0], [0.0, 0.0, 1.0]])
WIDTH, HEIGHT = 800, 600
FRAME_NS = 100_000_000
MAPS = ("m0", "m1", "m2")


# ----------------------------------------------------------------------------------------------
# Synthetic scene: a camera driving forward through random points, candidates from three maps


def _rot(axis: np.ndarray, angle: float) -> np.ndarray:
    a = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    s = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * s + (1 - np.cos(angle)) * s @ s


def _true_pose(k: int) -> np.ndarray:
    return make_transform(_rot([0.0, 1.0, 0.0], 0.02 * k), [0.1 * k, 0.0, 1.0 * k])


def _wrong_pose(rng: np.random.Generator, pose: np.ndarray) -> np.ndarray:
    """An independent gross error: 2-4 deg about a random axis and 1-2 m of translation."""
    delta = make_transform(_rot(rng.normal(size=3), np.radians(rng.uniform(2, 4))),
                           rng.normal(size=3) / np.sqrt(3) * rng.uniform(1, 2))
    return pose @ delta


def _matches(rng: np.random.Generator, points: np.ndarray, world_from_a: np.ndarray, world_from_b: np.ndarray,
             stamp_a: int, stamp_b: int, outliers: float = 0.1) -> TwoViewMatches:
    """Projections of the points both cameras see, 0.3 px noise, a fraction of random outliers."""
    pa = transform_points(invert_transform(world_from_a), points)
    pb = transform_points(invert_transform(world_from_b), points)
    front = (pa[:, 2] > 0.5) & (pb[:, 2] > 0.5)
    uv_a = pa[front] @ K.T
    uv_b = pb[front] @ K.T
    uv_a, uv_b = uv_a[:, :2] / uv_a[:, 2:], uv_b[:, :2] / uv_b[:, 2:]
    inside = np.all((uv_a >= 0) & (uv_a < [WIDTH, HEIGHT]) & (uv_b >= 0) & (uv_b < [WIDTH, HEIGHT]), axis=1)
    uv_a, uv_b = uv_a[inside], uv_b[inside]
    uv_a = uv_a + rng.normal(0.0, 0.3, uv_a.shape)
    uv_b = uv_b + rng.normal(0.0, 0.3, uv_b.shape)
    bad = rng.random(len(uv_b)) < outliers
    uv_b[bad] = rng.uniform([0, 0], [WIDTH, HEIGHT], size=(int(bad.sum()), 2))
    return TwoViewMatches(stamp_a_ns=stamp_a, stamp_b_ns=stamp_b, uv_a=uv_a, uv_b=uv_b)


def _candidate(map_id: str, pose: np.ndarray | None, inliers: int, rng: np.random.Generator) -> Candidate:
    if pose is None:
        return Candidate(map_id=map_id, world_from_cam0=None, failure="too few 2D-3D matches")
    return Candidate(map_id=map_id, world_from_cam0=pose, num_inliers=inliers,
                     uv_inliers=rng.uniform(0, 600, (inliers, 2)), points_in_world=rng.normal(size=(inliers, 3)))


# Per frame and map: "t" true (100-300 inliers), "w" wrong with many inliers, "f" failed, "-" absent.
PATTERN = [
    "tww", "ttw", "tfw", "wtw", "wtf", "---", "ttw", "twt", "ftw", "fff", "tw-", "ttt",
]
SCENE_FRAMES = len(PATTERN)


def _scene(rng: np.random.Generator, skip: int = 1):
    """(frames, matches (consecutive, then skip pairs up to `skip`), ground truth world_from_cam0)."""
    points = rng.uniform([-15, -4, 4], [15, 4, SCENE_FRAMES + 40], size=(600, 3))
    gt = [_true_pose(k) for k in range(SCENE_FRAMES)]
    frames = []
    for k, row in enumerate(PATTERN):
        cands = []
        for map_id, code in zip(MAPS, row):
            if code == "t":
                cands.append(_candidate(map_id, gt[k] @ make_transform(np.eye(3), rng.normal(0, 0.005, 3)),
                                        int(rng.integers(100, 300)), rng))
            elif code == "w":      # wrong, and with more inliers than any true one: greedy falls for it
                cands.append(_candidate(map_id, _wrong_pose(rng, gt[k]), int(rng.integers(400, 500)), rng))
            elif code == "f":
                cands.append(_candidate(map_id, None, 0, rng))
        frames.append(FrameCandidates(stamp_ns=(k + 1) * FRAME_NS, candidates=tuple(cands)))
    matches = [_matches(rng, points, gt[k], gt[k + d], frames[k].stamp_ns, frames[k + d].stamp_ns)
               for d in range(1, skip + 1) for k in range(SCENE_FRAMES - d)]
    return frames, matches, gt


def _true_indices(frame: FrameCandidates, gt: np.ndarray) -> set[int | None]:
    """Indices of the frame's true candidates ({None} when it has none)."""
    hits = {i for i, c in enumerate(frame.candidates)
            if c.ok and np.linalg.norm(c.world_from_cam0[:3, 3] - gt[:3, 3]) < 0.1}
    return hits or {None}


# ----------------------------------------------------------------------------------------------
# Random chain problems


def _random_problem(rng: np.random.Generator, n_frames: int, max_c: int, max_skip: int = 1,
                    p_fail: float = 0.2, p_empty: float = 0.1, max_score: int = 4,
                    linked_start: int = 0) -> ChainProblem:
    valid = []
    for _ in range(n_frames):
        c = 0 if rng.random() < p_empty else int(rng.integers(1, max_c + 1))
        valid.append(rng.random(c) > p_fail)         # may leave a frame with only failed candidates
    for k in range(min(linked_start, n_frames)):      # guarantee a segment the IP has to solve
        if not valid[k].any():
            valid[k] = np.ones(max(len(valid[k]), 1), bool)

    def mat(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        s = rng.integers(0, max_score + 1, (len(a), len(b))).astype(float)
        return np.where(a[:, None] & b[None, :], s, -np.inf)

    scores = tuple(mat(valid[k], valid[k + 1]) for k in range(n_frames - 1))
    prio = tuple(rng.integers(0, 3, len(v)).astype(float) for v in valid)
    skips = {(k, k + d): mat(valid[k], valid[k + d]) for d in range(2, max_skip + 1)
             for k in range(n_frames - d) if rng.random() < 0.7}
    return ChainProblem(valid=tuple(valid), scores=scores, priority=prio, skip_scores=skips)


def _brute_force(problem: ChainProblem) -> float:
    options = [list(np.flatnonzero(v)) or [-1] for v in problem.valid]
    return max(evaluate_choice(problem, np.array(c)) for c in itertools.product(*options))


def _assert_decides_exactly_the_nonempty_frames(problem: ChainProblem, choice: np.ndarray) -> None:
    for k, v in enumerate(problem.valid):
        assert (choice[k] >= 0) == bool(v.any())
        if choice[k] >= 0:
            assert v[choice[k]]


# ----------------------------------------------------------------------------------------------
# Scores


def test_score_matrix_ranks_the_true_pair_highest_and_masks_failed_candidates(rng) -> None:
    points = rng.uniform([-15, -4, 4], [15, 4, 40], size=(500, 3))
    gt_a, gt_b = _true_pose(0), _true_pose(1)
    frame_a = FrameCandidates(stamp_ns=FRAME_NS, candidates=(
        _candidate("m0", gt_a, 150, rng), _candidate("m1", _wrong_pose(rng, gt_a), 450, rng)))
    frame_b = FrameCandidates(stamp_ns=2 * FRAME_NS, candidates=(
        _candidate("m0", gt_b, 150, rng), _candidate("m1", _wrong_pose(rng, gt_b), 450, rng),
        _candidate("m2", None, 0, rng)))
    m = _matches(rng, points, gt_a, gt_b, FRAME_NS, 2 * FRAME_NS, outliers=0.1)
    s = score_matrix(frame_a, frame_b, m, K, ConsensusConfig())
    assert s.shape == (2, 3)
    assert np.all(np.isneginf(s[:, 2]))
    finite = s[:, :2]
    assert np.unravel_index(np.argmax(finite), finite.shape) == (0, 0)
    assert s[0, 0] >= 0.85 * len(m)                     # 10 % outliers, 0.3 px noise, 2 px threshold
    assert finite[finite != s[0, 0]].max() < 0.2 * s[0, 0]


def test_score_matrix_needs_matches_that_link_the_two_frames(rng) -> None:
    a = FrameCandidates(stamp_ns=1, candidates=(_candidate("m0", np.eye(4), 10, rng),))
    b = FrameCandidates(stamp_ns=2, candidates=(_candidate("m0", np.eye(4), 10, rng),))
    m = TwoViewMatches(stamp_a_ns=1, stamp_b_ns=3, uv_a=np.zeros((0, 2)), uv_b=np.zeros((0, 2)))
    with pytest.raises(ConsensusError, match="do not link frames 1->2"):
        score_matrix(a, b, m, K, ConsensusConfig())
    empty = replace(m, stamp_b_ns=2)
    np.testing.assert_array_equal(score_matrix(a, b, empty, K, ConsensusConfig()), [[0.0]])


# ----------------------------------------------------------------------------------------------
# Exact solvers


@settings(max_examples=1000, deadline=None, derandomize=True, database=None)
@given(n_frames=st.integers(2, 8), max_c=st.integers(1, 4), seed=st.integers(0, 2**32 - 1))
def test_dp_and_paper_ip_find_the_same_optimal_score(n_frames: int, max_c: int, seed: int) -> None:
    # Frames 0 and 1 always have a valid candidate: every instance runs CBC on a real chain.
    problem = _random_problem(np.random.default_rng(seed), n_frames, max_c, linked_start=2)
    dp, ip = solve_viterbi(problem), solve_paper_ip(problem)
    assert dp.score == ip.score
    assert evaluate_choice(problem, dp.choice) == dp.score
    assert evaluate_choice(problem, ip.choice) == ip.score
    _assert_decides_exactly_the_nonempty_frames(problem, dp.choice)
    _assert_decides_exactly_the_nonempty_frames(problem, ip.choice)


@settings(max_examples=300, deadline=None, derandomize=True, database=None)
@given(n_frames=st.integers(2, 6), max_c=st.integers(1, 3), max_skip=st.integers(2, 3),
       seed=st.integers(0, 2**32 - 1))
def test_skip_dp_and_skip_ip_agree_with_brute_force(n_frames: int, max_c: int, max_skip: int, seed: int) -> None:
    problem = _random_problem(np.random.default_rng(seed), n_frames, max_c, max_skip=max_skip, linked_start=2)
    dp, ip = solve_skip_dp(problem), solve_skip_ip(problem)
    assert dp.score == ip.score == _brute_force(problem)
    assert evaluate_choice(problem, dp.choice) == dp.score
    _assert_decides_exactly_the_nonempty_frames(problem, dp.choice)


def test_skip_dp_without_skip_edges_reproduces_viterbi_and_the_node_ip_the_paper_ip() -> None:
    rng = np.random.default_rng(7)
    for _ in range(100):
        problem = _random_problem(rng, int(rng.integers(1, 9)), 4)
        v = solve_viterbi(problem)
        np.testing.assert_array_equal(solve_skip_dp(problem).choice, v.choice)
        assert solve_skip_ip(problem).score == v.score


@pytest.mark.parametrize("n_frames", [12, 300])
def test_scalar_numpy_and_scan_viterbi_kernels_choose_identically(n_frames: int) -> None:
    rng = np.random.default_rng(3)
    for _ in range(100 if n_frames < 100 else 10):
        problem = _random_problem(rng, int(rng.integers(1, n_frames)), 5, max_score=2, p_empty=0.01)
        a = solve_viterbi(problem, kernel="scalar")
        for kernel in ("numpy", "scan", "auto"):
            b = solve_viterbi(problem, kernel=kernel)
            np.testing.assert_array_equal(a.choice, b.choice)
            assert a.segment_scores == b.segment_scores


def test_scan_kernel_declines_fractional_scores_and_the_fallback_chooses_the_same() -> None:
    rng = np.random.default_rng(8)
    problem = _random_problem(rng, 400, 3, max_score=3, p_empty=0.0)
    halves = ChainProblem(valid=problem.valid, scores=tuple(s / 2 + 0.25 for s in problem.scores),
                          priority=problem.priority)
    p0 = np.where(np.r_[halves.valid[0], np.zeros(3 - len(halves.valid[0]), bool)], 0.0, -np.inf)
    assert _viterbi_scan(halves.stacked_scores, halves.stacked_priority, p0) is None
    np.testing.assert_array_equal(solve_viterbi(halves, kernel="scan").choice,
                                  solve_viterbi(halves, kernel="numpy").choice)


def _problem(scores: list[list[list[float]]], priority: list[list[float]], valid=None, skip=None) -> ChainProblem:
    valid = valid or [[True] * len(p) for p in priority]
    return ChainProblem(valid=tuple(np.array(v, bool) for v in valid), scores=tuple(np.array(s) for s in scores),
                        priority=tuple(np.array(p, float) for p in priority), skip_scores=skip or {})


def test_frames_without_candidates_split_the_chain_into_independently_solved_segments() -> None:
    rng = np.random.default_rng(11)
    sizes = [3, 2, 0, 3, 2, 2, 3]
    valid = [np.ones(c, bool) for c in sizes]
    valid[4][:] = False                                    # all candidates failed
    scores = [np.where(valid[k][:, None] & valid[k + 1][None], rng.integers(0, 9, (sizes[k], sizes[k + 1])), -np.inf)
              for k in range(len(sizes) - 1)]
    prio = [rng.integers(0, 50, c).astype(float) for c in sizes]
    problem = ChainProblem(valid=tuple(valid), scores=tuple(scores), priority=tuple(prio))
    sol = solve_viterbi(problem)
    assert sol.segments == ((0, 2), (3, 4), (5, 7)) == chain_segments(problem)
    assert sol.choice[2] == -1 and sol.choice[4] == -1
    assert sol.choice[3] == int(np.argmax(prio[3]))         # single-frame segment: most inliers
    for a, b in sol.segments:                              # each segment on its own gives the same answer
        sub = ChainProblem(valid=tuple(valid[a:b]), scores=tuple(scores[a:b - 1]), priority=tuple(prio[a:b]))
        np.testing.assert_array_equal(solve_viterbi(sub).choice, sol.choice[a:b])
    assert sol.score == sum(sol.segment_scores) == solve_paper_ip(problem).score


def test_a_frame_whose_edges_are_all_zero_is_decided_by_inlier_count() -> None:
    problem = _problem(scores=[[[9, 0], [0, 0]], [[0, 0], [0, 0]]], priority=[[1, 2], [3, 7], [5, 5]])
    sol = solve_viterbi(problem)
    # Frame 0 -> 1 fixes (0, 0); frame 2's edges are all zero: tie on inliers -> lowest index.
    np.testing.assert_array_equal(sol.choice, [0, 0, 0])
    loose = _problem(scores=[[[0, 0], [0, 0]], [[0, 0], [0, 0]]], priority=[[1, 2], [3, 7], [5, 6]])
    np.testing.assert_array_equal(solve_viterbi(loose).choice, [1, 1, 1])
    np.testing.assert_array_equal(solve_skip_dp(loose).choice, [1, 1, 1])


def test_equal_score_paths_are_broken_by_total_inliers_then_lower_indices() -> None:
    problem = _problem(scores=[[[5, 0], [0, 5]]], priority=[[10, 10], [10, 30]])
    np.testing.assert_array_equal(solve_viterbi(problem).choice, [1, 1])
    flat = _problem(scores=[[[5, 0], [0, 5]]], priority=[[10, 10], [10, 10]])
    np.testing.assert_array_equal(solve_viterbi(flat).choice, [0, 0])


def test_skip_edges_can_overrule_a_weakly_better_consecutive_path() -> None:
    s = [[[10.0, 0.0], [0.0, 11.0]], [[10.0, 0.0], [0.0, 11.0]]]
    plain = _problem(scores=s, priority=[[0, 0]] * 3)
    skip = _problem(scores=s, priority=[[0, 0]] * 3, skip={(0, 2): np.array([[50.0, 0.0], [0.0, 0.0]])})
    np.testing.assert_array_equal(solve_viterbi(plain).choice, [1, 1, 1])
    np.testing.assert_array_equal(solve_skip_dp(skip).choice, [0, 0, 0])
    assert solve_skip_dp(skip).score == solve_skip_ip(skip).score == 70.0


def test_a_skip_edge_bridges_a_frame_without_candidates() -> None:
    problem = _problem(scores=[[[-np.inf]] * 2, [[-np.inf, -np.inf]]], priority=[[0, 0], [0], [0, 0]],
                       valid=[[True, True], [False], [True, True]],
                       skip={(0, 2): np.array([[0.0, 1.0], [3.0, 0.0]])})
    sol = solve_skip_dp(problem)
    assert sol.segments == ((0, 3),)
    np.testing.assert_array_equal(sol.choice, [1, -1, 0])
    assert sol.score == 3.0 == solve_skip_ip(problem).score
    with pytest.raises(ConsensusError, match="solve_skip_dp"):
        solve_viterbi(problem)


def test_chain_problem_rejects_bad_shapes_and_non_finite_scores_between_valid_candidates() -> None:
    with pytest.raises(ConsensusError, match=r"scores\[0\]: a.shape=\(2, 2\) but expected \(2, 3\)"):
        ChainProblem(valid=(np.ones(2, bool), np.ones(3, bool)), scores=(np.zeros((2, 2)),))
    with pytest.raises(ConsensusError, match="non-finite score between valid candidates"):
        ChainProblem(valid=(np.ones(1, bool), np.ones(1, bool)), scores=(np.array([[np.nan]]),))
    with pytest.raises(ConsensusError, match="skip edge"):
        ChainProblem(valid=(np.ones(1, bool),) * 2, scores=(np.zeros((1, 1)),), skip_scores={(0, 1): np.zeros((1, 1))})


# ----------------------------------------------------------------------------------------------
# Batch selection on the synthetic scene, baselines


def test_consensus_picks_the_true_candidate_where_greedy_falls_for_confident_wrong_ones(rng) -> None:
    frames, matches, gt = _scene(rng)
    truth = [_true_indices(f, g) for f, g in zip(frames, gt)]
    dp = select_consensus(frames, matches, K, ConsensusConfig())
    ip = select_consensus(frames, matches, K, PRESETS["paper"])
    assert all(d.candidate_index in t for d, t in zip(dp.decisions, truth))
    assert ip.solution.score == dp.solution.score
    assert all(d.candidate_index in t for d, t in zip(ip.decisions, truth))
    greedy = select_greedy(frames)
    assert sum(g.candidate_index not in t for g, t in zip(greedy, truth)) >= 6
    recall = pose_recall(dp.decisions, gt)
    assert recall["recall@0.05m"] == pytest.approx(10 / 12)
    assert pose_recall(greedy, gt)["recall@0.05m"] < recall["recall@0.05m"]
    no_pose = [d for d in dp.decisions if not d.ok]
    assert [d.stamp_ns for d in no_pose] == [6 * FRAME_NS, 10 * FRAME_NS]
    assert no_pose[0].reason == "no candidates" and "all 3 candidates failed" in no_pose[1].reason
    chosen = dp.decisions[0]
    assert chosen.map_id == "m0" and chosen.candidate is frames[0].candidates[0]
    assert chosen.candidate.uv_inliers.shape == (chosen.candidate.num_inliers, 2)


def test_greedy_takes_the_most_inliers_and_reference_takes_one_map_or_nothing(rng) -> None:
    frames, _, _ = _scene(rng)
    greedy = select_greedy(frames)
    for f, d in zip(frames, greedy):
        ok = [c for c in f.candidates if c.ok]
        if ok:
            assert d.candidate.num_inliers == max(c.num_inliers for c in ok)
        else:
            assert not d.ok and d.reason
    ref = select_reference(frames, "m2")
    assert [d.map_id for d in ref] == ["m2", "m2", "m2", "m2", None, None, "m2", "m2", "m2", None, None, "m2"]
    assert ref[4].reason == "map 'm2' failed: too few 2D-3D matches"
    assert ref[10].reason == "map 'm2' has no candidate"


def test_build_chain_links_matches_by_stamp_and_ignores_pairs_beyond_max_skip(rng) -> None:
    frames, matches, _ = _scene(rng, skip=3)
    problem = build_chain(frames, matches, K, ConsensusConfig(max_skip=2))
    assert sorted({l - k for k, l in problem.skip_scores}) == [2]
    assert len(problem.scores) == SCENE_FRAMES - 1
    assert not build_chain(frames, matches, K, ConsensusConfig()).skip_scores
    with pytest.raises(ConsensusError, match="two sets of matches"):
        build_chain(frames, [matches[0], matches[0]], K, ConsensusConfig())
    stray = replace(matches[0], stamp_b_ns=123)
    with pytest.raises(ConsensusError, match="not in the frames"):
        build_chain(frames, [stray], K, ConsensusConfig())
    with pytest.raises(ConsensusError, match="strictly increasing"):
        build_chain(frames[::-1], [], K, ConsensusConfig())


def test_skip_benefit_reports_recall_per_max_skip(rng) -> None:
    frames, matches, gt = _scene(rng, skip=2)
    result = skip_benefit(frames, matches, K, gt, max_skips=(1, 2))
    assert set(result) == {1, 2}
    assert result[1]["changed_frames"] == 0.0
    assert result[1]["recall@0.05m"] == result[2]["recall@0.05m"] == pytest.approx(10 / 12)
    assert result[2]["score"] > result[1]["score"]          # skip pairs add their inliers
    ip = select_consensus(frames, matches, K, ConsensusConfig(max_skip=2, solver="ip"))
    assert ip.solution.score == result[2]["score"]


# ----------------------------------------------------------------------------------------------
# Online window


def _stub_frame(k: int, c: int, rng: np.random.Generator, p_fail: float = 0.25) -> FrameCandidates:
    cands = [Candidate(map_id=f"m{i}", world_from_cam0=None, failure="pnp") if rng.random() < p_fail
             else Candidate(map_id=f"m{i}", world_from_cam0=np.eye(4), num_inliers=int(rng.integers(0, 3)))
             for i in range(c)]
    return FrameCandidates(stamp_ns=(k + 1) * FRAME_NS, candidates=tuple(cands))


def _stub_scores(a: FrameCandidates, b: FrameCandidates, rng: np.random.Generator) -> np.ndarray:
    va, vb = np.array([c.ok for c in a.candidates], bool), np.array([c.ok for c in b.candidates], bool)
    s = rng.integers(0, 4, (len(va), len(vb))).astype(float)
    return np.where(va[:, None] & vb[None, :], s, -np.inf)


def _window_problem(frames: list[FrameCandidates], scores: list[np.ndarray], a: int, t: int) -> ChainProblem:
    return ChainProblem(valid=tuple(np.array([c.ok for c in f.candidates], bool) for f in frames[a:t + 1]),
                        scores=tuple(scores[a:t]),
                        priority=tuple(np.array([float(c.num_inliers) for c in f.candidates]) for f in frames[a:t + 1]))


def test_online_decisions_equal_the_batch_dp_on_the_window_content() -> None:
    rng = np.random.default_rng(5)
    for _ in range(150):
        n, window = int(rng.integers(1, 25)), int(rng.integers(1, 8))
        lag = int(rng.integers(0, window))
        frames = [_stub_frame(k, int(rng.integers(0, 4)), rng) for k in range(n)]
        scores = [_stub_scores(frames[k], frames[k + 1], rng) for k in range(n - 1)]
        win = ConsensusWindow(ConsensusConfig(window=window, lag=lag))
        emitted = [(t, d) for t in range(n) for d in win.push_scores(frames[t], scores[t - 1] if t else None)]
        emitted += [(n - 1, d) for d in win.flush()]
        assert [d.stamp_ns for _, d in emitted] == [f.stamp_ns for f in frames]
        for k, (t, d) in enumerate(emitted):
            a = max(0, t - window + 1)
            sol = solve_viterbi(_window_problem(frames, scores, a, t))
            c = sol.choice[k - a]
            assert d.candidate_index == (None if c < 0 else c)
            if c >= 0:
                seg = next(i for i, (s0, s1) in enumerate(sol.segments) if s0 <= k - a < s1)
                assert d.score == sol.segment_scores[seg]


@pytest.mark.parametrize("lag", [0, 3])
def test_online_window_covering_the_sequence_equals_batch_selection_on_what_it_has_seen(rng, lag: int) -> None:
    frames, matches, _ = _scene(rng)
    win = ConsensusWindow(ConsensusConfig(window=SCENE_FRAMES, lag=lag), camera=K)
    for t, f in enumerate(frames):
        for d in win.push(f, matches[t - 1] if t else None):
            k = next(i for i, g in enumerate(frames) if g.stamp_ns == d.stamp_ns)
            assert k == t - lag or not frames[t].valid() or not d.ok   # lag, or early at a segment end
            batch = select_consensus(frames[:t + 1], matches[:t], K, ConsensusConfig())
            assert d.candidate_index == batch.decisions[k].candidate_index
            assert d.score == batch.decisions[k].score
    rest = win.flush()
    tail = min(lag, 2)                                   # the last segment is frames 10-11
    assert [d.stamp_ns for d in rest] == [f.stamp_ns for f in frames[SCENE_FRAMES - tail:]]
    full = select_consensus(frames, matches, K, ConsensusConfig())
    for d in rest:
        k = next(i for i, g in enumerate(frames) if g.stamp_ns == d.stamp_ns)
        assert d.candidate_index == full.decisions[k].candidate_index
        assert d.support == full.decisions[k].support


def test_online_window_with_lag_emits_frame_t_minus_lag_and_closes_segments_at_once() -> None:
    rng = np.random.default_rng(2)
    frames = [_stub_frame(k, 3, rng, p_fail=0.0) for k in range(6)]
    frames[4] = FrameCandidates(stamp_ns=frames[4].stamp_ns)            # no candidates
    win = ConsensusWindow(ConsensusConfig(lag=2))
    out = [[d.stamp_ns // FRAME_NS - 1 for d in win.push_scores(f, None)] for f in frames]
    assert out == [[], [], [0], [1], [2, 3, 4], []]
    assert win.pending == 1
    assert [d.stamp_ns // FRAME_NS - 1 for d in win.flush()] == [5]
    assert win.pending == 0


def test_a_time_jump_flushes_the_pending_frames_and_restarts_the_window() -> None:
    rng = np.random.default_rng(4)
    frames = [_stub_frame(k, 3, rng, p_fail=0.0) for k in range(4)]
    scores = [_stub_scores(frames[k], frames[k + 1], rng) for k in range(3)]
    win = ConsensusWindow(ConsensusConfig(lag=2, max_gap_s=0.5))
    for t in range(3):
        win.push_scores(frames[t], scores[t - 1] if t else None)
    assert win.pending == 2
    looped = FrameCandidates(stamp_ns=frames[0].stamp_ns, candidates=frames[3].candidates)   # bag loop
    out = win.push_scores(looped, scores[2])
    assert [d.stamp_ns for d in out] == [frames[1].stamp_ns, frames[2].stamp_ns]
    assert win.num_resets == 1 and win.pending == 1
    fresh = ConsensusWindow(ConsensusConfig(lag=2, max_gap_s=0.5))
    fresh.push_scores(looped, None)
    assert [d.candidate_index for d in win.flush()] == [d.candidate_index for d in fresh.flush()]
    win.push_scores(frames[0], None)
    win.push_scores(frames[0], None)                                    # equal stamp: a jump too
    far = FrameCandidates(stamp_ns=frames[0].stamp_ns + 600_000_000, candidates=frames[1].candidates)
    assert len(win.push_scores(far, None)) == 1                          # > max_gap_s forward
    assert win.num_resets == 3


def test_online_window_validates_its_configuration_and_inputs(rng) -> None:
    with pytest.raises(ConsensusError, match="lag < window"):
        ConsensusConfig(window=5, lag=5)
    with pytest.raises(ConsensusError, match="max_skip=1 only"):
        ConsensusWindow(PRESETS["skip2"])
    frames, matches, _ = _scene(rng)
    win = ConsensusWindow(ConsensusConfig())
    win.push(frames[0], None)
    with pytest.raises(ConsensusError, match="needs a camera"):
        win.push(frames[1], matches[0])
    with pytest.raises(ConsensusError, match=r"full.shape=\(2, 2\) but expected \(3, 3\)"):
        win.push_scores(frames[1], np.zeros((2, 2)))
