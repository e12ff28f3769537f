"""Evaluation: recall over ground-truth frames, TUM files (read back by evo), plots."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cyberloc_ros.evaluation import (
    THRESHOLDS_M,
    EvaluationError,
    evaluate_poses,
    format_recall_table,
    plot_errors,
    plot_trajectories,
    read_tum,
    write_tum,
)
from cyberloc_ros.geometry import make_transform, rotmat_from_quat_xyzw

T0 = 1_602_074_877_390_449_152


def _traj(n: int, rng: np.random.Generator) -> dict[int, np.ndarray]:
    out = {}
    for k in range(n):
        q = rng.normal(size=4)
        out[T0 + k * 33_000_000] = make_transform(rotmat_from_quat_xyzw(q / np.linalg.norm(q)), rng.normal(size=3) * 10)
    return out


def test_recall_counts_missing_frames_as_misses() -> None:
    gt = {T0 + k: make_transform(np.eye(3), [k, 0, 0]) for k in range(10)}
    est = {T0 + k: make_transform(np.eye(3), [k + 0.01 * k, 0, 0]) for k in range(8)}  # frames 8, 9 missing
    r = evaluate_poses("x", est, gt)
    assert r.frames == 10 and r.localized == 8
    assert r.recall[0.05] == pytest.approx(0.6)  # errors 0.00 .. 0.07: k <= 5
    assert r.recall[3.0] == pytest.approx(0.8)
    assert list(r.recall) == list(THRESHOLDS_M)
    assert "| 0.05 m | 60.0% |" in format_recall_table([r])


def test_rotation_errors_are_reported_in_degrees() -> None:
    gt = {T0: np.eye(4)}
    c, s = np.cos(np.radians(2.0)), np.sin(np.radians(2.0))
    est = {T0: make_transform(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]), [0, 0, 0])}
    r = evaluate_poses("x", est, gt)
    assert r.rotation_errors_deg[0] == pytest.approx(2.0, abs=1e-9)


def test_tum_round_trip_is_exact_in_time_and_precise_in_pose(tmp_path: Path, rng: np.random.Generator) -> None:
    traj = _traj(20, rng)
    write_tum(tmp_path / "p.tum", traj)
    back = read_tum(tmp_path / "p.tum")
    assert list(back) == sorted(traj)  # nanosecond stamps survive
    for k, t in traj.items():
        np.testing.assert_allclose(back[k], t, atol=2e-6)


def test_tum_file_loads_in_evo(tmp_path: Path, rng: np.random.Generator) -> None:
    from evo.tools import file_interface

    traj = _traj(15, rng)
    write_tum(tmp_path / "p.tum", traj)
    evo_traj = file_interface.read_tum_trajectory_file(str(tmp_path / "p.tum"))
    assert evo_traj.num_poses == 15
    stamps = sorted(traj)
    np.testing.assert_allclose(evo_traj.timestamps, np.array(stamps, np.float64) * 1e-9, rtol=0, atol=1e-6)
    for i, k in enumerate(stamps):
        np.testing.assert_allclose(evo_traj.poses_se3[i], traj[k], atol=2e-6)


def test_malformed_tum_lines_are_named(tmp_path: Path) -> None:
    (tmp_path / "bad.tum").write_text("1.0 0 0 0 0 0 0 1\n2.0 0 0\n")
    with pytest.raises(EvaluationError, match=r"bad\.tum:2: expected 8 values"):
        read_tum(tmp_path / "bad.tum")


def test_plots_are_written(tmp_path: Path, rng: np.random.Generator) -> None:
    gt = _traj(10, rng)
    est = {k: v @ make_transform(np.eye(3), [0.1, 0, 0]) for k, v in gt.items()}
    plot_trajectories(tmp_path / "t.png", gt, {"est": est})
    plot_errors(tmp_path / "e.png", [evaluate_poses("est", est, gt)], sorted(gt))
    assert (tmp_path / "t.png").stat().st_size > 5000 and (tmp_path / "e.png").stat().st_size > 5000


def test_mlad_export_gives_query_from_reference_and_scores_with_the_public_metric(tmp_path: Path,
                                                                                  rng: np.random.Generator) -> None:
    from cyberloc_ros.evaluation import mlad_recall, mlad_relative_poses, read_mlad, read_pairs, write_mlad

    ref = _traj(5, rng)
    query_gt = {k + 7: v @ make_transform(np.eye(3), [1.0, 0, 0]) for k, v in ref.items()}
    query_est = {k: v @ make_transform(np.eye(3), [0.15, 0, 0]) for k, v in query_gt.items()}
    (tmp_path / "pairs.txt").write_text("".join(f"{r} {r + 7}\n" for r in sorted(ref)) + "# comment\n")
    pairs = read_pairs(tmp_path / "pairs.txt")
    est = mlad_relative_poses(pairs, ref, query_est)
    write_mlad(tmp_path / "sub.txt", est)
    back = read_mlad(tmp_path / "sub.txt")
    truth = mlad_relative_poses(pairs, ref, query_gt)
    # query_cam0_from_ref_cam0 maps a reference cam0 point into the query's cam0.
    r0 = sorted(ref)[0]
    p_ref = np.array([0.3, -0.2, 5.0, 1.0])
    np.testing.assert_allclose(truth[(r0, r0 + 7)] @ p_ref, np.linalg.inv(query_gt[r0 + 7]) @ ref[r0] @ p_ref)
    assert mlad_recall(back, truth) == {"0.1m": 0.0, "0.2m": 1.0, "0.5m": 1.0}
    with pytest.raises(EvaluationError, match=r"pairs\.txt:1"):
        (tmp_path / "pairs.txt").write_text("12 abc\n")
        read_pairs(tmp_path / "pairs.txt")


def test_retrieval_recall_counts_a_hit_in_the_first_n_and_only_queries_with_a_positive() -> None:
    from cyberloc_ros.evaluation import retrieval_recall

    # Database frames every 10 m along x; one frame without ground truth (NaN) at the far end.
    db = np.array([[0.0, 0, 0], [10, 0, 0], [20, 0, 0], [30, 0, 0], [np.nan, np.nan, np.nan]])
    queries = np.array([[1.0, 0, 0],     # nearest frame 1 m away
                        [14.0, 0, 0],    # nearest 4 m away
                        [200.0, 0, 0]])  # nothing within 25 m: not counted at all
    retrieved = [np.array([[30.0, 0, 0], [0, 0, 0]]),          # right frame second: a hit @5, not @1
                 np.array([[10.0, 0, 0]]),                     # 4 m: a hit @1 at 5 m and 25 m
                 np.array([[30.0, 0, 0], [np.nan, np.nan, np.nan]])]
    r = retrieval_recall(queries, retrieved, db, top_n=(1, 5), distances_m=(25.0, 5.0))
    assert r["25m"]["queries"] == 2 and r["5m"]["queries"] == 2
    # 25 m: query 0's first frame (29 m) misses, its second (1 m) hits; query 1 hits at once.
    assert r["25m"]["recall@1"] == pytest.approx(0.5) and r["25m"]["recall@5"] == pytest.approx(1.0)
    assert r["5m"]["recall@1"] == pytest.approx(0.5) and r["5m"]["recall@5"] == pytest.approx(1.0)
    tight = retrieval_recall(queries, retrieved, db, top_n=(1,), distances_m=(3.0,))
    assert tight["3m"] == {"queries": 1, "recall@1": 0.0}  # only query 0 has a frame within 3 m


def test_retrieval_recall_without_any_positive_is_none_not_zero() -> None:
    from cyberloc_ros.evaluation import retrieval_recall

    r = retrieval_recall(np.array([[0.0, 0, 0]]), [np.zeros((0, 3))], np.array([[100.0, 0, 0]]))
    assert r["25m"] == {"queries": 0, "recall@1": None, "recall@5": None}


def test_retrieval_recall_rejects_mismatched_inputs_naming_the_shape() -> None:
    from cyberloc_ros.evaluation import EvaluationError, retrieval_recall

    with pytest.raises(EvaluationError, match="one per query"):
        retrieval_recall(np.zeros((2, 3)), [np.zeros((1, 3))], np.zeros((1, 3)))
    with pytest.raises(EvaluationError, match=r"\(Q, 3\)"):
        retrieval_recall(np.zeros((2, 2)), [np.zeros((1, 3))] * 2, np.zeros((1, 3)))


def test_hard_stretch_breakdown_reports_each_threshold_inside_elsewhere_and_for_the_best_other_map() -> None:
    from types import SimpleNamespace

    from cyberloc_ros.bench.localization import format_breakdown, stretch_breakdown

    s = np.arange(0.0, 100.0, 5.0)  # query frames every 5 m
    query = SimpleNamespace(role="query", frame_ns=np.arange(len(s)), s_m=s)
    ref = SimpleNamespace(role="reference", name="A", condition="day", hard_stretch_s_m=(40.0, 70.0),
                          coverage_s_m=(0.0, 100.0), glare_active=np.ones(1, bool))
    other = SimpleNamespace(role="reference", name="B", condition="snow", hard_stretch_s_m=None,
                            coverage_s_m=(0.0, 100.0), glare_active=None)
    inside = (s >= 40) & (s <= 70 - 9)  # evaluated: the last min(15 m, 30 %) of the stretch left out
    err_a = np.where(inside, 0.3, 0.02)  # coarse in its stretch: fails at 0.1 m, passes at 0.5 m
    result = {"map_ids": ["A", "B"], "per_frame": {"stamps_ns": list(range(len(s))), "position_error_m": {
        "A": err_a.tolist(), "B": [0.05] * len(s)}}}
    b = stretch_breakdown(result, SimpleNamespace(sessions=[query, ref, other]))
    assert list(b) == ["A"]
    r = b["A"]
    assert r["frames_in_stretch"] == int(inside.sum()) and r["best_other_map"] == "B"
    assert r["by_threshold_m"]["0.1"]["own_recall_in_stretch"] == 0.0
    assert r["by_threshold_m"]["0.5"]["own_recall_in_stretch"] == r["own_recall_in_stretch"] == 1.0
    assert r["by_threshold_m"]["0.1"]["own_recall_elsewhere_in_coverage"] == 1.0
    assert r["by_threshold_m"]["0.1"]["best_other_recall_in_stretch"] == 1.0
    assert "| A | day + glare | 40-70 | 40-61 | 5 | 0% / 100% | 100% / 100% (13) | 100% / 100% (B) |" in \
        format_breakdown(b)
