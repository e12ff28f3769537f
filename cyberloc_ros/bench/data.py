"""The synthetic benchmark data: scene -> bags (real converter) -> maps, built once and reused."""
from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

__all__ = ["SyntheticData", "prepare_synthetic"]


@dataclass(frozen=True)
class SyntheticData:
    """Where everything of one synthetic benchmark lives.

    `query` is the main query; `queries` every query (main first). `ground_truth[q]` is the bag
    whose /ground_truth/pose scores query q: the query's own bag, or for a blind query (the drive
    family: no GNSS in its recording) the bag converted from its ground-truth folder.
    """

    scene_dir: Path
    scene: Any
    bags: dict[str, Path]
    maps: list[Path]
    query: str
    references: list[str]
    queries: list[str] = field(default_factory=list)
    ground_truth: dict[str, Path] = field(default_factory=dict)


def _bag_anchor(bag: Path) -> Any:
    """The geodetic anchor a converted bag records."""
    from cyberloc_ros.bagio import ANCHOR_KEY, open_bag
    from cyberloc_ros.geometry import GeodeticAnchor

    with open_bag(bag) as b:
        return GeodeticAnchor.from_dict(json.loads(b.custom_data[ANCHOR_KEY]))


def _same_config(a: Any, b: Any) -> bool:
    """Two SynthConfigs that render the same scene (workers and progress do not change the bytes)."""
    strip = ("workers", "progress")
    return {k: v for k, v in a.to_dict().items() if k not in strip} == \
        {k: v for k, v in b.to_dict().items() if k not in strip}


def prepare_synthetic(data_dir: Path, preset: str = "demo", *, kinds: tuple[str, ...] = ("sfm", "slam", "dense",
                                                                                        "disparity"),
                      seed: int | None = None, progress: bool = True, log: Any = print,
                      frame_rate_hz: float | None = None) -> SyntheticData:
    """Render (or reuse) the scene of a synth preset (street or drive family), convert every session and the
    ground truth of its blind queries, map every reference; idempotent.

    A blind query is converted with the first reference's geodetic anchor (its recording has no GNSS
    to anchor a map frame of its own; the localizer never reads it) and without ground truth.
    `frame_rate_hz` renders the preset's route at another frame rate (the same drives, more frames per
    second) into its own scene, bags and maps (``<preset>_<rate>hz``) next to the preset's.
    """
    from cyberloc_ros.datasets.convert import ConvertConfig, convert_recording
    from cyberloc_ros.datasets.synth import PRESETS as SYNTH_PRESETS
    from cyberloc_ros.datasets.synth import SynthError, generate, ground_truth_folder, load_scene
    from cyberloc_ros.mapping import PRESETS as MAP_PRESETS
    from cyberloc_ros.mapping import build_map
    from cyberloc_ros.mapstore import MapError, MapStore
    from cyberloc_ros.session import load_session

    if preset not in SYNTH_PRESETS:
        raise SynthError(f"synthetic preset {preset!r} is unknown; use one of {', '.join(SYNTH_PRESETS)}")
    cfg = replace(SYNTH_PRESETS[preset], progress=progress)
    if frame_rate_hz is not None and frame_rate_hz != cfg.frame_rate_hz:
        # frames count a full-coverage session: scaled with the rate, the route (and every drive) stays the same
        cfg = replace(cfg, frame_rate_hz=float(frame_rate_hz),
                      frames=round(cfg.frames * float(frame_rate_hz) / cfg.frame_rate_hz))
        preset = f"{preset}_{frame_rate_hz:g}hz"
    scene_dir = data_dir / f"scene_{preset}"
    if seed is not None:
        cfg = replace(cfg, seed=seed)
    scene = None
    if (scene_dir / "scene.json").is_file():
        try:
            scene = load_scene(scene_dir)
        except SynthError as exc:  # written by another generator version: render it again
            log(f"synthetic scene: {exc}")
        if scene is not None and not _same_config(scene.config, cfg):
            scene = None
    fresh = scene is None  # a new rendering: the bags and maps of an old one are stale
    if fresh:
        scene = generate(cfg, scene_dir, overwrite=True)
        log(f"synthetic scene: {len(scene.sessions)} sessions rendered into {scene_dir}")
    else:
        log(f"synthetic scene: reusing {scene_dir}")
    bag_dir = data_dir / "bags" / preset
    bags: dict[str, Path] = {}
    ground_truth: dict[str, Path] = {}
    # References first: a blind query takes the first reference's anchor.
    first_ref = next((p.name for p in scene.sessions if p.role == "reference"), None)
    for plan in sorted(scene.sessions, key=lambda p: p.blind):
        bag = bag_dir / plan.name
        if fresh or not (bag / "metadata.yaml").is_file():
            anchor = _bag_anchor(bags[first_ref]) if plan.blind and first_ref in bags else None
            convert_recording(scene_dir / plan.name, scene_dir / "calibration", bag,
                              ConvertConfig(progress=progress, overwrite=True, anchor=anchor))
        bags[plan.name] = bag
        ground_truth[plan.name] = bag
        if plan.blind:
            gt_bag = bag_dir / ground_truth_folder(plan)
            if fresh or not (gt_bag / "metadata.yaml").is_file():
                convert_recording(scene_dir / ground_truth_folder(plan), scene_dir / "calibration", gt_bag,
                                  ConvertConfig(images=False, progress=progress, overwrite=True))
            ground_truth[plan.name] = gt_bag
    bags = {p.name: bags[p.name] for p in scene.sessions}
    log(f"bags: {len(bags)} sessions converted into {bag_dir}"
        + (f" (+ {sum(p.blind for p in scene.sessions)} ground-truth bags of blind queries)"
           if any(p.blind for p in scene.sessions) else ""))
    refs = [p.name for p in scene.sessions if p.role == "reference"]
    maps = []
    for name in refs:
        mdir = data_dir / "maps" / preset / name
        try:
            reuse = not fresh and MapStore.open(mdir, verify_checksums=False).kinds == list(kinds)
        except MapError:
            reuse = False
        if not reuse:
            build_map(load_session(bags[name]), mdir, replace(MAP_PRESETS["default"], kinds=kinds, progress=progress),
                      overwrite=True)
        maps.append(mdir)
    log(f"maps: {len(maps)} reference sessions mapped ({', '.join(kinds)})")
    queries = [scene.sessions[i].name for i in scene.config.query_indices()]
    return SyntheticData(scene_dir=scene_dir, scene=scene, bags=bags, maps=maps, query=queries[0], references=refs,
                         queries=queries, ground_truth={q: ground_truth[q] for q in queries})
