"""The offline batch pipeline: the same stage functions the nodes call, chained over a query bag.

localize every frame against every map -> consensus over the sequence -> EM refinement with the
SLAM odometry and the 2D-2D tracks (-> optional polishing). The query's ground truth is never read.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from cyberloc_ros.consensus import PRESETS as CONSENSUS_PRESETS
from cyberloc_ros.consensus import ConsensusConfig, ConsensusWindow, select_consensus, select_greedy
from cyberloc_ros.geometry import invert_transform
from cyberloc_ros.keyframes import KeyframeController, KeyframeRequest, tracker_config
from cyberloc_ros.localization import (
    PRESETS as LOCALIZATION_PRESETS,
)
from cyberloc_ros.localization import (
    LocalizationConfig,
    QueryFrame,
    extract_query_features,
    load_maps,
    localize_keyframe,
    match_consecutive,
    match_to_maps,
    retrieve,
    solve_candidates,
    solve_merged,
)
from cyberloc_ros.records import Candidate, FrameCandidates, TwoViewMatches
from cyberloc_ros.refinement import PRESETS as REFINE_PRESETS
from cyberloc_ros.refinement import RefineConfig, RefineFrame, polish_frames, refine_batch
from cyberloc_ros.session import SessionError, load_session
from cyberloc_ros.tracking import MapTracker, TrackingConfig, TrackingError

__all__ = ["BatchConfig", "BatchResult", "localize_sequence", "refine_inputs", "refine_sequence", "run_batch",
           "stream_poses"]


@dataclass(frozen=True, kw_only=True)
class BatchConfig:
    """Settings of every stage of the offline pipeline."""

    localization: LocalizationConfig = field(default_factory=lambda: LOCALIZATION_PRESETS["default"])
    consensus: ConsensusConfig = field(default_factory=lambda: CONSENSUS_PRESETS["online"])
    refinement: RefineConfig = field(default_factory=lambda: REFINE_PRESETS["pgba"])
    every: int = 1  # localize every n-th frame
    max_frames: int | None = None
    stamps: tuple[int, ...] | None = None  # localize exactly these frames of the query (then every/max_frames unused)
    merged_baseline: bool = True
    variants: tuple[str, ...] = ("PGO", "PGO_2D2D", "PGO_2D3D", "PGBA")
    skip_matches: bool = False  # also match k-2 -> k (for consensus skip edges)
    polish: bool = False  # one round of pose polishing (prune, re-solve, consensus, PGBA) after PGBA
    tracking: TrackingConfig | None = None  # keyframes localized fully, frames between tracked (the graph's mode)
    # Tracked mode: each keyframe's full result is applied this many frames after its own, as the real-time graph
    # gets it (one outstanding; the checks of tracked poses on); 0 = at once, as held keyframes (--rate 0).
    keyframe_delay_frames: int = 0
    progress: bool = True


@dataclass
class BatchResult:
    """Per-frame candidates, tracks, the consensus choice and refined poses (map frame of maps[0])."""

    stamps: list[int]
    map_ids: list[str]
    frames: list[FrameCandidates]
    tracks: list[TwoViewMatches | None]
    odom_from_cam0: dict[int, np.ndarray]
    skip_tracks: list[TwoViewMatches] = field(default_factory=list)
    merged: dict[int, Candidate] = field(default_factory=dict)
    consensus: dict[int, Candidate | None] = field(default_factory=dict)
    greedy: dict[int, Candidate | None] = field(default_factory=dict)
    refined: dict[str, dict[int, np.ndarray]] = field(default_factory=dict)
    refined_weights: dict[str, dict[int, float]] = field(default_factory=dict)
    refined_covariances: dict[str, dict[int, np.ndarray]] = field(default_factory=dict)
    polished_consensus: dict[int, Candidate | None] = field(default_factory=dict)
    # Tracked mode with keyframe_delay_frames: (frame index the result came before, keyframe stamp, its candidates)
    late_keyframes: list[tuple[int, int, tuple[Candidate, ...]]] = field(default_factory=list)
    # Tracked mode: every keyframe asked, in order: (stamp, why; see cyberloc_ros.keyframes.KeyframePolicy)
    keyframes: list[tuple[int, str]] = field(default_factory=list)
    timings_s: dict[str, float] = field(default_factory=dict)
    anchor: Any = None
    camera: Any = None

    def poses_of(self, method: str) -> dict[int, np.ndarray]:
        """map_from_cam0 per stamp of one method: a map id (Ref_i), merged, greedy, consensus or a variant."""
        if method in self.refined:
            return self.refined[method]
        if method == "merged":
            return {k: c.world_from_cam0 for k, c in self.merged.items() if c.ok}
        if method in ("consensus", "greedy"):
            src = self.consensus if method == "consensus" else self.greedy
            return {k: c.world_from_cam0 for k, c in src.items() if c is not None and c.ok}
        i = self.map_ids.index(method)
        return {f.stamp_ns: f.candidates[i].world_from_cam0 for f in self.frames if f.candidates[i].ok}


def _progress(it: Any, desc: str, on: bool, total: int | None = None) -> Any:
    if not on:
        return it
    from tqdm import tqdm

    return tqdm(it, desc=desc, total=total, leave=False, unit="frame")


def localize_sequence(map_dirs: Sequence[Path | str], query_bag: Path | str, config: BatchConfig) -> BatchResult:
    """Stage 1 over the whole query: candidates per map, tracks k-1 -> k, and the merge baseline."""
    maps = load_maps(map_dirs)
    anchor = maps[0].store.anchor
    session = load_session(query_bag, ground_truth=False, anchor=anchor)
    stamps = [int(s) for s in session.frame_ns[:: config.every]]
    if config.stamps is not None:
        wanted = {int(s) for s in config.stamps}
        stamps = [int(s) for s in session.frame_ns if int(s) in wanted]
        if len(stamps) != len(wanted):
            raise SessionError(f"{len(wanted) - len(stamps)} of the {len(wanted)} requested stamps are not frames of "
                             f"{query_bag}; pass image stamps of that bag")
    elif config.max_frames is not None:
        stamps = stamps[: config.max_frames]
    lcfg = config.localization
    cam = session.rig.cam0
    res = BatchResult(stamps=stamps, map_ids=[m.map_id for m in maps], frames=[], tracks=[],
                      odom_from_cam0=session.odom_from_cam0, anchor=anchor, camera=cam)
    if config.tracking is not None:
        _localize_tracked(res, stamps, maps, session, config)
        return res
    prev = prev2 = None
    t_loc = 0.0
    for ns in _progress(stamps, "localize", config.progress, len(stamps)):
        t0 = time.perf_counter()
        qf = extract_query_features(QueryFrame(stamp_ns=ns, image0=session.images0.pop(ns),
                                               image1=session.images1.pop(ns)), maps, lcfg)
        # The stages of localize_frame, so the merge baseline reuses this frame's correspondences.
        ret = retrieve(qf, maps, lcfg)
        corr = match_to_maps(qf, ret, maps, lcfg)
        cands = solve_candidates(corr, session.rig, maps, lcfg, retrieval=ret)
        res.frames.append(FrameCandidates(stamp_ns=ns, candidates=tuple(cands)))
        res.tracks.append(match_consecutive(prev, qf, lcfg, camera=cam) if prev is not None else None)
        if config.merged_baseline:
            res.merged[ns] = solve_merged(corr, session.rig, lcfg, retrieval=ret)
        if config.skip_matches and prev2 is not None:
            res.skip_tracks.append(match_consecutive(prev2, qf, lcfg, camera=cam))
        prev2, prev = prev, qf
        t_loc += time.perf_counter() - t0
    res.timings_s["localization_per_frame"] = t_loc / max(len(stamps), 1)
    return res


def _localize_tracked(res: BatchResult, stamps: Sequence[int], maps: Sequence[Any], session: Any,
                      config: BatchConfig) -> None:
    """Stage 1 as the real-time graph runs it: keyframes localized fully (gated by the tracked prior),
    every other frame's candidates from the map tracks; the 2D-2D tracks from optical flow.

    The keyframe decisions are :class:`~cyberloc_ros.keyframes.KeyframeController`'s, the pnp node's
    state machine, fed the same events. With ``keyframe_delay_frames`` D > 0 a keyframe's result is
    applied D frames later, as the real-time graph gets it (``hold=False``: one outstanding at a
    time, the checks of tracked poses on, an owed keyframe asked for the newest frame as soon as the
    result is in); with D = 0 each result is applied at once (``hold=True``, ``--rate 0``).
    """
    tcfg = config.tracking
    assert tcfg is not None
    delay = int(config.keyframe_delay_frames)
    if delay < 0:
        raise TrackingError(f"keyframe_delay_frames={delay}; expected >= 0 (0 = results at once)")
    lcfg = config.localization
    use_cam1 = lcfg.use_stereo_generalized
    tracker = MapTracker(res.map_ids, session.rig, tracker_config(tcfg, hold=delay == 0))
    control = KeyframeController(tcfg, hold=delay == 0)
    odom = session.odom_from_cam0
    pending: dict[int, tuple[int, Any, list[Candidate]]] = {}  # apply before frame i: (keyframe, corr, full)
    t_loc = t_track = 0.0
    # The previous frame's images: an owed keyframe is asked for it as soon as a result comes in.
    previous: tuple[int, np.ndarray, Any] | None = None

    def solve_keyframe(req: KeyframeRequest, image0: np.ndarray, image1: Any) -> tuple[Any, list[Candidate]]:
        res.keyframes.append((req.stamp_ns, req.reason))
        qf = extract_query_features(QueryFrame(stamp_ns=req.stamp_ns, image0=image0, image1=image1), maps, lcfg,
                                    keyframe=True)
        solved = localize_keyframe(qf, retrieve(qf, maps, lcfg), maps, session.rig, lcfg, req.prior)
        if config.merged_baseline:
            res.merged[req.stamp_ns] = solve_merged(solved.correspondences, session.rig, lcfg,
                                                    retrieval=solved.retrieval)
        return solved.correspondences, solved.candidates

    for i, ns in enumerate(_progress(stamps, "localize (tracked)", config.progress, len(stamps))):
        t0 = time.perf_counter()
        image0, image1 = session.images0.pop(ns), session.images1.pop(ns)
        if i in pending:  # a late result comes in before this frame is tracked
            k_ns, corr, full = pending.pop(i)
            res.late_keyframes.append((i, k_ns, tuple(full)))
            done = control.on_result(k_ns, full)
            owed = done.request
            if owed is not None:
                # As the pnp node: an owed keyframe is asked for the newest frame taken (the previous one) at once;
                # its result comes D frames after that frame.
                if previous is None or previous[0] != owed.stamp_ns:
                    raise TrackingError(f"owed keyframe {owed.stamp_ns} is not the previous frame; the keyframe "
                                        "controller and the pipeline disagree on the frames taken")
                pending[i - 1 + delay] = (owed.stamp_ns, *solve_keyframe(owed, *previous[1:]))
            control.reseed(done, corr, session.rig, tracker)
        tracked = tracker.push(ns, image0, image1 if use_cam1 else None)
        t_track += time.perf_counter() - t0
        # A drive without any odometry: every frame may be a keyframe (the node finds that out after 3 frames).
        decision = control.on_frame(tracked, odom.get(ns), tracker, eligible=True if not odom else None)
        cands = decision.candidates
        if decision.request is not None:
            corr, full = solve_keyframe(decision.request, image0, image1)
            if delay > 0:
                pending[i + delay] = (ns, corr, full)
            else:  # held: the frame's output is its keyframe result
                done = control.reseed(control.on_result(ns, full), corr, session.rig, tracker)
                cands = done.candidates
        assert cands is not None  # held only until its result, which came just above
        previous = (ns, image0, image1)
        res.frames.append(FrameCandidates(stamp_ns=ns, candidates=tuple(cands)))
        res.tracks.append(tracked.consecutive)
        t_loc += time.perf_counter() - t0
    keyframes = len(res.keyframes)
    res.timings_s["localization_per_frame"] = t_loc / max(len(stamps), 1)
    res.timings_s["keyframes"] = float(keyframes)
    res.timings_s["tracking_per_frame"] = t_track / max(len(stamps), 1)
    res.timings_s["keyframe_localization"] = (t_loc - t_track) / max(keyframes, 1)


def stream_poses(res: BatchResult, config: BatchConfig, *, late_keyframes: bool = True) -> dict[int, np.ndarray]:
    """What the graph streams on /cyberloc/pose for these candidates: each frame's pose at once, from the
    online consensus window and the fixed-lag refiner fed frame by frame (with the SLAM odometry).

    With `late_keyframes`, each late keyframe result (``res.late_keyframes``) reaches the refiner
    just before the frame it came before, as the refiner node takes ``/cyberloc/keyframe_candidates``."""
    from cyberloc_ros.online_refiner import OnlineRefiner

    window = ConsensusWindow(config.consensus, camera=res.camera)
    refiner = OnlineRefiner(res.camera)
    tracks = dict(zip(res.stamps, res.tracks))
    late: dict[int, list[tuple[int, tuple[Candidate, ...]]]] = {}
    for i, k_ns, full in (res.late_keyframes if late_keyframes else ()):
        late.setdefault(i, []).append((k_ns, full))
    out: dict[int, np.ndarray] = {}
    for i, (frame, tr) in enumerate(zip(res.frames, res.tracks)):
        for k_ns, full in late.get(i, ()):
            refiner.add_late_global(k_ns, full)
        if frame.stamp_ns in res.odom_from_cam0:
            refiner.add_odometry(frame.stamp_ns, res.odom_from_cam0[frame.stamp_ns])
        for d in window.push(frame, tr):
            result = refiner.add_frame(d.stamp_ns, d.candidate, tracks.get(d.stamp_ns))
            for pose in (*result.backfill, result.pose):
                if pose.world_from_cam0 is not None:
                    out[pose.stamp_ns] = pose.world_from_cam0
    return out


def refine_sequence(res: BatchResult, config: BatchConfig) -> None:
    """Stages 2-3: consensus, baselines, and each refinement variant, in place."""
    t0 = time.perf_counter()
    camera = res.camera
    sel = select_consensus(res.frames, res.tracks, camera, config.consensus)
    res.timings_s["consensus_total"] = time.perf_counter() - t0
    res.consensus = {d.stamp_ns: d.candidate for d in sel.decisions}
    res.greedy = {d.stamp_ns: d.candidate for d in select_greedy(res.frames)}
    for variant in config.variants:
        t0 = time.perf_counter()
        out = refine_batch(refine_inputs(res, res.consensus), replace(config.refinement, variant=variant))
        res.timings_s[f"refine_{variant}"] = time.perf_counter() - t0
        _store(res, variant, out)
        if variant == "PGBA" and config.polish:
            t0 = time.perf_counter()
            polished = polish_frames(out, res.frames, camera)
            sel2 = select_consensus(polished, res.tracks, camera, config.consensus)
            res.polished_consensus = {d.stamp_ns: d.candidate for d in sel2.decisions}
            out2 = refine_batch(refine_inputs(res, res.polished_consensus), replace(config.refinement, variant=variant))
            res.timings_s["polish"] = time.perf_counter() - t0
            _store(res, "polished", out2)


def refine_inputs(res: BatchResult, selection: dict[int, Candidate | None]) -> list[RefineFrame]:
    """Refinement inputs: the selected candidate, SLAM relative pose and 2D-2D tracks of every frame."""
    odo = res.odom_from_cam0
    frames = []
    prev_ns = None
    for ns, tr in zip(res.stamps, res.tracks):
        rel = None
        if prev_ns is not None and prev_ns in odo and ns in odo:
            rel = invert_transform(odo[prev_ns]) @ odo[ns]
        frames.append(RefineFrame.from_candidate(ns, selection.get(ns), res.camera, cam_prev_from_cam=rel,
                                                 matches_prev=tr if prev_ns is not None else None))
        prev_ns = ns
    return frames


def _store(res: BatchResult, name: str, out: Any) -> None:
    res.refined[name] = {int(s): out.world_from_cam0[i] for i, s in enumerate(out.stamps_ns) if out.valid[i]}
    res.refined_weights[name] = {int(s): float(out.weights[i]) for i, s in enumerate(out.stamps_ns)}
    if out.covariances_ros is not None:
        res.refined_covariances[name] = {int(s): out.covariances_ros[i] for i, s in enumerate(out.stamps_ns)
                                         if out.valid[i]}


def run_batch(map_dirs: Sequence[Path | str], query_bag: Path | str, config: BatchConfig | None = None
              ) -> BatchResult:
    """The whole offline pipeline on one query bag."""
    cfg = config or BatchConfig()
    res = localize_sequence(map_dirs, query_bag, cfg)
    refine_sequence(res, cfg)
    return res
