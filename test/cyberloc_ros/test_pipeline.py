"""The offline batch pipeline on the tiny scene: every stage runs and the final poses are accurate."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cyberloc_ros.evaluation import evaluate_poses
from cyberloc_ros.pipeline import BatchConfig, run_batch
from cyberloc_ros.session import load_session


def test_batch_pipeline_gives_candidates_baselines_consensus_and_refined_poses(synthetic_tiny: dict[str, Any],
                                                                               tiny_maps: dict[str, Path]) -> None:
    bag = synthetic_tiny["bags"][synthetic_tiny["query"]]
    res = run_batch(list(tiny_maps.values()), bag, BatchConfig(every=2, progress=False, variants=("PGO", "PGBA"),
                                                                skip_matches=True, polish=True))
    assert len(res.frames) == len(res.stamps) == len(res.tracks) >= 10
    assert all(len(f.candidates) == len(tiny_maps) for f in res.frames)
    assert res.tracks[0] is None and all(t is not None and len(t) > 0 for t in res.tracks[1:])
    given = set(res.stamps)
    gt = {k: v for k, v in load_session(bag, images=False, anchor=res.anchor).map_from_cam0_gt.items() if k in given}
    assert len(gt) >= 4
    single = max(evaluate_poses(m, res.poses_of(m), gt).recall[0.1] for m in res.map_ids)
    consensus = evaluate_poses("consensus", res.poses_of("consensus"), gt)
    pgba = evaluate_poses("PGBA", res.poses_of("PGBA"), gt)
    assert consensus.recall[0.1] >= single
    assert pgba.recall[0.1] >= 0.9 and pgba.recall[0.5] == 1.0
    assert set(res.refined) == {"PGO", "PGBA", "polished"} and res.merged
    assert len(res.skip_tracks) == len(res.stamps) - 2

    from cyberloc_ros.bench.ablation import ablation_tables

    tables = ablation_tables(res, load_session(bag, images=False, anchor=res.anchor).map_from_cam0_gt)
    assert tables["checks"]["consensus_at_least_best_single_map"]
    assert set(tables["consensus_table"]) == {"Ref_0", "Ref_1", "Ref_2", "merged", "greedy", "consensus"}
    assert set(tables["refinement_table"]) == {"Baseline", "PGO", "PGBA"} and "polish_table" in tables
    assert 0.0 <= tables["pgba_1sigma_coverage"] <= 1.0 and set(tables["skip_edges"]) == {"1", "2"}


def test_batch_pipeline_localizes_exactly_the_requested_stamps(synthetic_tiny: dict[str, Any],
                                                               tiny_maps: dict[str, Path]) -> None:
    import pytest

    from cyberloc_ros.pipeline import localize_sequence
    from cyberloc_ros.session import SessionError

    bag = synthetic_tiny["bags"][synthetic_tiny["query"]]
    frames = [int(s) for s in load_session(bag, images=False, ground_truth=False).frame_ns]
    wanted = (frames[5], frames[1], frames[2])  # irregular gaps (as frames dropped at real time leave them)
    res = localize_sequence(list(tiny_maps.values())[:1], bag, BatchConfig(stamps=wanted, progress=False,
                                                                           merged_baseline=False))
    assert res.stamps == sorted(wanted) and [f.stamp_ns for f in res.frames] == sorted(wanted)
    with pytest.raises(SessionError, match="not frames of"):
        localize_sequence(list(tiny_maps.values())[:1], bag, BatchConfig(stamps=(frames[0] + 1,), progress=False))


def test_tracked_batch_localizes_keyframes_fully_and_tracks_every_frame_between(
        synthetic_tiny: dict[str, Any], tiny_maps: dict[str, Path]) -> None:
    from cyberloc_ros.tracking import TrackingConfig

    bag = synthetic_tiny["bags"][synthetic_tiny["query"]]
    tcfg = TrackingConfig(keyframe_interval_s=1.0, keyframe_distance_m=4.0)
    res = run_batch(list(tiny_maps.values()), bag,
                    BatchConfig(tracking=tcfg, progress=False, variants=("PGBA",), merged_baseline=False))
    # A keyframe per 4 m driven (odometry path) or per second, whichever comes first; each the frame nearest
    # its bound (at most half a frame's step past it).
    stamps = [k for k, _ in res.keyframes]
    assert res.timings_s["keyframes"] == len(stamps) >= 4 and res.keyframes[0][1] == "first"
    odo = res.odom_from_cam0
    with_odometry = [k for k in res.stamps if k in odo]  # the first frame (and ~1 %) have none
    path = np.cumsum([0.0] + [float(np.linalg.norm(odo[b][:3, 3] - odo[a][:3, 3]))
                              for a, b in zip(with_odometry, with_odometry[1:])])
    at = dict(zip(with_odometry, path))
    step = float(np.max(np.diff(path)))
    for (a, _), (b, why) in zip(res.keyframes, res.keyframes[1:]):
        assert why in ("distance", "interval", "rotation"), res.keyframes
        if a in at and b in at:
            assert at[b] - at[a] <= tcfg.keyframe_distance_m + 0.5 * step + 1e-6
        assert (b - a) / 1e9 <= tcfg.keyframe_interval_s + 0.1
    keyframe_frames = [f for f in res.frames if f.stamp_ns in set(stamps)]
    assert all(any(c.ok and not c.stats.get("tracked") for c in f.candidates) for f in keyframe_frames)
    tracked = [f for f in res.frames if any(c.stats.get("tracked") for c in f.candidates)]
    assert len(tracked) >= len(res.frames) - len(stamps)
    assert res.tracks[0] is None and all(t is not None and len(t) > 20 for t in res.tracks[1:])
    gt = load_session(bag, images=False, anchor=res.anchor).map_from_cam0_gt
    gt = {k: v for k, v in gt.items() if k in set(res.stamps)}
    pgba = evaluate_poses("PGBA", res.poses_of("PGBA"), gt)
    assert pgba.recall[0.1] >= 0.9 and pgba.recall[0.5] == 1.0


def test_tracked_batch_with_keyframe_stereo_off_matches_keyframes_with_cam0_only(
        synthetic_tiny: dict[str, Any], tiny_maps: dict[str, Path]) -> None:
    from dataclasses import replace

    from cyberloc_ros.localization import LocalizationConfig
    from cyberloc_ros.tracking import TrackingConfig

    bag = synthetic_tiny["bags"][synthetic_tiny["query"]]
    res = run_batch(list(tiny_maps.values()), bag,
                    BatchConfig(tracking=TrackingConfig(keyframe_interval_s=1.0), progress=False, variants=("PGBA",),
                                merged_baseline=False, localization=replace(LocalizationConfig(), keyframe_stereo=False)))
    keyframes = [f for f in res.frames if any(c.ok and not c.stats.get("tracked") for c in f.candidates)]
    assert len(keyframes) >= 3
    cam1 = [max(c.stats.get("inliers_cam1", 0.0) for c in f.candidates if c.ok and not c.stats.get("tracked"))
            for f in keyframes]
    assert all(n == 0 for n in cam1)  # no keyframe matched cam1
    full = run_batch(list(tiny_maps.values()), bag, BatchConfig(stamps=res.stamps[:1], progress=False,
                                                                  variants=("PGBA",), merged_baseline=False))
    assert max(c.stats.get("inliers_cam1", 0.0) for c in full.frames[0].candidates if c.ok) > 0  # per frame: the rig
    gt = load_session(bag, images=False, anchor=res.anchor).map_from_cam0_gt
    gt = {k: v for k, v in gt.items() if k in set(res.stamps)}
    pgba = evaluate_poses("PGBA", res.poses_of("PGBA"), gt)
    assert pgba.recall[0.1] >= 0.9 and pgba.recall[0.5] == 1.0


def test_tracked_batch_with_late_keyframe_results_emulates_the_real_time_graph(
        synthetic_tiny: dict[str, Any], tiny_maps: dict[str, Path]) -> None:
    import pytest

    from cyberloc_ros.pipeline import localize_sequence, stream_poses
    from cyberloc_ros.tracking import TrackingConfig, TrackingError

    bag = synthetic_tiny["bags"][synthetic_tiny["query"]]
    cfg = BatchConfig(tracking=TrackingConfig(keyframe_interval_s=1.0), progress=False, variants=("PGBA",),
                      merged_baseline=False, keyframe_delay_frames=3)
    res = localize_sequence(list(tiny_maps.values()), bag, cfg)
    # No frame's own candidate is a pose: tracked poses are withheld (real_time_tracked_poses is off) and the
    # late results are not carried to a later frame (carry_keyframe_poses is off); they reach the refiner
    # at their own frames (res.late_keyframes).
    assert not any(c.ok for f in res.frames for c in f.candidates)
    assert any(c.stats.get("withheld_tracked") for f in res.frames for c in f.candidates)
    assert res.timings_s["keyframes"] >= 3
    applied, kf_ns, _ = res.late_keyframes[0]
    assert applied == res.stamps.index(kf_ns) + 3
    streamed = stream_poses(res, cfg)
    # The first keyframe's result, 3 frames late, goes into the refiner at its own frame, and the frames
    # from there on are backfilled.
    assert set(streamed) <= set(res.stamps) and min(streamed) <= kf_ns
    gt = load_session(bag, images=False, anchor=res.anchor).map_from_cam0_gt
    gt = {k: v for k, v in gt.items() if k in set(res.stamps)}
    rec = evaluate_poses("streamed", streamed, gt)
    assert rec.recall[0.1] >= 0.85 and rec.recall[0.2] == 1.0
    with pytest.raises(TrackingError, match="keyframe_delay_frames"):
        localize_sequence(list(tiny_maps.values()), bag, BatchConfig(tracking=TrackingConfig(), progress=False,
                                                                     keyframe_delay_frames=-1))


@pytest.mark.slow
def test_tracked_poses_of_a_30_hz_drive_are_as_precise_as_full_localization_of_the_same_frames(
        tiny_maps: dict[str, Path], tmp_path: Path) -> None:
    from dataclasses import replace

    from cyberloc_ros.bench.tracking import prepare_query_variant, tracked_error_by_distance
    from cyberloc_ros.localization import load_maps
    from cyberloc_ros.pipeline import localize_sequence
    from cyberloc_ros.tracking import TrackingConfig

    # The tiny scene's query drive at 30 Hz and 15 m/s (0.5 m a frame), against the tiny scene's maps.
    bag = prepare_query_variant(tmp_path, "tiny", 30.0, 15.0, echo=None)
    maps = list(tiny_maps.values())
    anchor = load_maps(maps, verify_checksums=False)[0].store.anchor
    gt = load_session(bag, images=False, anchor=anchor).map_from_cam0_gt
    policy = TrackingConfig()

    def tracked(tracking: TrackingConfig) -> Any:
        return localize_sequence(maps, bag, BatchConfig(tracking=tracking, progress=False, merged_baseline=False))

    full = localize_sequence(maps, bag, BatchConfig(stamps=tuple(sorted(gt)), progress=False, merged_baseline=False))
    res = tracked(policy)
    rows = tracked_error_by_distance(res, full, gt)
    n = sum(r["frames"] for r in rows)
    tracked_recall = sum(r["tracked_recall_0.05"] * r["frames"] for r in rows) / n
    full_recall = sum(r["full_recall_0.05"] * r["frames"] for r in rows) / n
    # Within 10 points of full localization at 0.05 m (93 % against 100 % when written), with a keyframe per
    # keyframe_distance_m driven.
    assert n >= 10 and tracked_recall >= full_recall - 0.1, rows
    assert len(res.keyframes) >= 3 and all(why == "distance" for _, why in res.keyframes[1:]), res.keyframes
    # A keyframe per second of stamps (15 m here, the behaviour before the distance policy), chained flow, every
    # map kind seeded alike: the tracked poses between them are not as precise (60 % when written).
    old = tracked(replace(policy, keyframe_interval_s=1.0, keyframe_distance_m=None, keyframe_rotation_deg=None,
                          align_to_keyframe=False, seed_kinds=None))
    old_rows = tracked_error_by_distance(old, full, gt)
    old_recall = sum(r["tracked_recall_0.05"] * r["frames"] for r in old_rows) / sum(r["frames"] for r in old_rows)
    assert old_recall < tracked_recall
