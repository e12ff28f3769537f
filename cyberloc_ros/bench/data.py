"""The synthetic benchmark data: scene -> bags (real converter) -> maps, built once and reused."""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

__all__ = ["SyntheticData", "prepare_synthetic"]


@dataclass(frozen=True)
class SyntheticData:
    """Where everything of one synthetic benchmark lives."""

    scene_dir: Path
    scene: Any
    bags: dict[str, Path]
    maps: list[Path]
    query: str
    references: list[str]


def prepare_synthetic(data_dir: Path, preset: str = "demo", *, kinds: tuple[str, ...] = ("sfm", "slam", "dense",
                                                                                        "disparity"),
                      seed: int | None = None, progress: bool = True, log: Any = print,
                      frame_rate_hz: float | None = None) -> SyntheticData:
    """Render (or reuse) the scene, convert every session, map every reference; idempotent.

    `frame_rate_hz` renders the preset's route at another frame rate (the same drives, more frames per
    second) into its own scene, bags and maps (``<preset>_<rate>hz``) next to the preset's."""
    from cyberloc_ros.datasets.convert import ConvertConfig, convert_recording
    from cyberloc_ros.datasets.synth import PRESETS as SYNTH_PRESETS
    from cyberloc_ros.datasets.synth import SynthError, generate, load_scene
    from cyberloc_ros.mapping import PRESETS as MAP_PRESETS
    from cyberloc_ros.mapping import build_map
    from cyberloc_ros.mapstore import MapError, MapStore
    from cyberloc_ros.session import load_session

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
        if scene is not None and (scene.config.seed != cfg.seed or scene.config.frames != cfg.frames
                                  or scene.config.frame_rate_hz != cfg.frame_rate_hz):
            scene = None
    fresh = scene is None  # a new rendering: the bags and maps of an old one are stale
    if fresh:
        scene = generate(cfg, scene_dir, overwrite=True)
        log(f"synthetic scene: {len(scene.sessions)} sessions rendered into {scene_dir}")
    else:
        log(f"synthetic scene: reusing {scene_dir}")
    bags = {}
    for plan in scene.sessions:
        bag = data_dir / "bags" / preset / plan.name
        if fresh or not (bag / "metadata.yaml").is_file():
            convert_recording(scene_dir / plan.name, scene_dir / "calibration", bag,
                              ConvertConfig(progress=progress, overwrite=True))
        bags[plan.name] = bag
    log(f"bags: {len(bags)} sessions converted into {data_dir / 'bags' / preset}")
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
    query = next(p.name for p in scene.sessions if p.role == "query")
    return SyntheticData(scene_dir=scene_dir, scene=scene, bags=bags, maps=maps, query=query, references=refs)
