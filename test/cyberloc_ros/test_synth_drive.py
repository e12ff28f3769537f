"""The drive scene family: real 4Seasons paths, 30 Hz, 5-30 m/s, blind queries with separate truth, harsh looks."""
from __future__ import annotations

import hashlib
import json
import math
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from cyberloc_ros.datasets import synth_render, synth_routes, synth_scene
from cyberloc_ros.datasets.synth import (
    BLIND_TRANSFORMS,
    GROUND_TRUTH_DIR,
    PRESETS,
    SCENE_FILE,
    SynthConfig,
    SynthError,
    generate,
    ground_truth_folder,
    load_scene,
    true_poses,
    vio_poses,
)
from cyberloc_ros.geometry import GeodeticAnchor, transform_from_tq

DRIVE_PRESETS = ("drive", "drive-city", "drive-tiny")
TINY = replace(PRESETS["drive-tiny"], progress=False)
TRAJECTORIES = Path(__file__).resolve().parents[2].parent / "shared" / "datasets" / "4seasons_trajectories"
HEADER = "# timestamp_ns, tran_x, tran_y, tran_z, quat_x, quat_y, quat_z, quat_w, scale, fusion_quality, v3"
IDENTITY_BLOCK = "0.000000,0.000000,0.000000,0.000000,0.000000,0.000000,1.000000"
PERIOD_NS = 33_000_000  # the real recordings' frame period


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("synth_drive") / "scene"
    generate(TINY, out)
    return out


@pytest.fixture(scope="module")
def scene(scene_dir: Path):
    return load_scene(scene_dir)


@pytest.fixture(scope="module")
def built() -> dict:
    """Every drive preset laid out (no rendering)."""
    return {name: synth_scene.build_scene(PRESETS[name]) for name in DRIVE_PRESETS}


def _blocks(path: Path) -> dict[str, str]:
    lines = path.read_text().splitlines()
    return {lines[i][2:].split(":")[0]: lines[i + 1] for i in range(len(lines)) if lines[i].startswith("# ")}


def _bag_poses(bag: Path, topic: str) -> dict[int, np.ndarray]:
    """{stamp: parent_from_child} of a PoseStamped topic, read with rosbags."""
    from rosbags.typesys import Stores, get_typestore

    from cyberloc_ros.bagio import open_bag
    from msg_bridges import msg_stamp_ns, pose_to_transform

    ts = get_typestore(Stores.ROS2_JAZZY)
    out = {}
    with open_bag(bag) as b:
        if topic not in b.topics:
            return out
        for msg in b.messages([topic]):
            m = ts.deserialize_cdr(msg.data, msg.msgtype)
            out[msg_stamp_ns(m.header)] = pose_to_transform(m.pose)
    return out


def _bag_anchor(bag: Path) -> GeodeticAnchor:
    from cyberloc_ros.bagio import ANCHOR_KEY, open_bag

    with open_bag(bag) as b:
        return GeodeticAnchor.from_dict(json.loads(b.custom_data[ANCHOR_KEY]))


# ----------------------------------------------------------------------------- presets and drives


def test_drive_presets_have_blind_winter_and_night_queries_against_references_of_other_conditions(built) -> None:
    routes = set()
    for name, scene in built.items():
        cfg = PRESETS[name]
        assert cfg.family == "drive" and cfg.blind_queries and cfg.route_name in synth_routes.PATHS
        routes.add(synth_routes.PATHS[cfg.route_name].recording)
        queries = [p for p in scene.sessions if p.role == "query"]
        refs = [p for p in scene.sessions if p.role == "reference"]
        assert [p.index for p in queries] == list(cfg.query_indices()) and len(refs) >= 2
        assert all(p.blind for p in queries) and not any(p.blind for p in refs)
        q_conditions = {p.condition for p in queries}
        assert {"winter", "night-traffic"} <= q_conditions
        assert not q_conditions & {p.condition for p in refs}  # every query against other conditions
        assert queries[0].condition == "winter" and np.mean(queries[0].speed_mps) >= 25.0  # the fast main query
    assert len(routes) >= 2  # laid along at least two real 4Seasons trajectories
    main = built["drive"]
    assert {"low-sun", "rain", "dusk"} <= {p.condition for p in main.sessions if p.role == "reference"}
    assert {"fog"} <= {p.condition for p in main.sessions if p.role == "query"}


def test_drive_speeds_stay_within_5_to_30_mps_and_one_session_drives_near_5(built) -> None:
    slowest = []
    for scene in built.values():
        for p in scene.sessions:
            assert synth_scene.SPEED_MIN_MPS <= p.speed_mps.min() and p.speed_mps.max() <= synth_scene.SPEED_MAX_MPS
            dt = np.diff(p.frame_ns) / 1e9
            assert np.abs(np.diff(p.speed_mps) / dt).max() < 5.0  # a car's accelerations, not jumps
            slowest.append(float(np.mean(p.speed_mps)))
    assert min(slowest) < 7.5 and max(slowest) > 25.0
    # The speed (along the street's centre line) is what the poses move, give or take the lane's offset
    # on curves (1 - curvature * lateral offset).
    p = built["drive"].sessions[0]
    step = np.linalg.norm(np.diff(p.enu_from_cam0[:, :2, 3], axis=0), axis=1) / (np.diff(p.frame_ns) / 1e9)
    ratio = step / (0.5 * (p.speed_mps[1:] + p.speed_mps[:-1]))
    assert abs(np.median(ratio) - 1.0) < 0.01 and np.abs(ratio - 1.0).max() < 0.1


def test_drive_frames_are_30_hz_with_gnss_keyframes_about_every_third_frame(built) -> None:
    gaps_all = []
    for scene in built.values():
        for p in scene.sessions:
            d = np.diff(p.frame_ns)
            assert set(np.unique(d)) <= {PERIOD_NS, 2 * PERIOD_NS}  # 33 ms, a dropped frame now and then
            assert np.mean(d == 2 * PERIOD_NS) < 0.01
            assert p.keyframes[0] == 1 and np.all(np.diff(p.keyframes) >= 1)
            gaps_all.append(np.diff(p.keyframes))
            assert len(p.vio_frames) >= 0.99 * (p.num_frames - 1) and 0 not in p.vio_frames
    gaps = np.concatenate(gaps_all)
    assert 3.0 < gaps.mean() < 4.0 and np.bincount(gaps).argmax() == 3  # as the real sample: mean 3.5, mostly 3
    assert gaps.min() <= 2 and gaps.max() >= 6  # with the real jitter


def test_drive_routes_follow_the_embedded_real_paths(built) -> None:
    for name in ("drive", "drive-city"):
        route = built[name].route
        xy_real = synth_routes.path_xy(PRESETS[name].route_name)
        s = np.arange(0.0, route.length_m - 2 * synth_scene.ROUTE_MARGIN_M, 5.0)
        pts, _, _ = route.frame_at(s + synth_scene.ROUTE_MARGIN_M, np.zeros_like(s))
        arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy_real, axis=0).T))])
        ref = np.stack([np.interp(s, arc, xy_real[:, 0]), np.interp(s, arc, xy_real[:, 1])], axis=1)
        # Same shape up to a rigid motion: pairwise distances agree.
        pair = lambda xy: np.linalg.norm(xy[:, None] - xy[None], axis=2)  # noqa: E731
        err = np.abs(pair(pts) - pair(ref))
        assert err.max() < 0.03 * route.length_m, (name, err.max())
        assert len(route.lengths_m) < len(s)  # merged pieces: the ray caster's cost grows with their number


@pytest.mark.skipif(not TRAJECTORIES.is_dir(), reason=f"{TRAJECTORIES} not present")
def test_the_embedded_paths_and_speed_profiles_are_cut_from_the_real_trajectories() -> None:
    for path in synth_routes.PATHS.values():
        xy = synth_routes.extract_path(TRAJECTORIES / f"{path.recording}.txt", path.start_m,
                                       (len(path.xy_cm) // 2 - 1) * path.spacing_m, path.spacing_m)
        assert xy.ravel().tolist() == list(path.xy_cm)
    for prof in synth_routes.SPEED_PROFILES.values():
        v = synth_routes.extract_speed_profile(TRAJECTORIES / f"{prof.recording}.txt", prof.start_s,
                                               len(prof.speed_dm_s))
        assert v.tolist() == list(prof.speed_dm_s)


@pytest.mark.parametrize("kwargs, name", [
    ({"family": "drive", "mean_speed_mps": 31.0}, "mean_speed_mps"),
    ({"mean_speed_mps": 20.0}, "mean_speed_mps"),  # the street family keeps its 3..15 m/s
    ({"family": "drive", "mean_speed_mps": 20.0, "sessions": 2, "speeds_mps": (20.0, 4.0)}, "speeds_mps"),
    ({"family": "drive", "mean_speed_mps": 20.0, "sessions": 2, "speeds_mps": (20.0,)}, "speeds_mps"),
    ({"sessions": 2, "speeds_mps": (7.0, 7.0)}, "speeds_mps"),
    ({"sessions": 3, "extra_queries": (0,)}, "extra_queries"),
    ({"sessions": 3, "extra_queries": (1, 2)}, "extra_queries"),
    ({"sessions": 3, "extra_queries": (5,)}, "extra_queries"),
    ({"family": "canyon"}, "family"),
    ({"route_name": "atlantis"}, "route_name"),
    ({"route_name": "city", "trajectory": "gt.txt"}, "route_name"),
])
def test_bad_drive_parameters_raise_synth_error_naming_the_parameter(kwargs: dict, name: str) -> None:
    with pytest.raises(SynthError, match=rf"synth parameter {name}=.*: (use|give|leave|per-session)"):
        SynthConfig(**kwargs)


def test_a_drive_config_round_trips_through_scene_json_and_a_street_config_keeps_its_keys() -> None:
    cfg = PRESETS["drive"]
    assert SynthConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    street = PRESETS["demo"].to_dict()
    assert not {"family", "route_name", "speeds_mps", "extra_queries", "blind_queries"} & set(street)


# ----------------------------------------------------------------------------- blind queries and their truth


def test_blind_query_files_are_exactly_those_of_a_recording_without_gnss(scene_dir: Path, scene) -> None:
    queries = [p for p in scene.sessions if p.role == "query"]
    assert len(queries) == 2
    for p in queries:
        rec = scene_dir / p.name
        assert (rec / "GNSSPoses.txt").read_text() == HEADER + "\n"  # header only
        assert not (rec / "septentrio.nmea").exists()
        assert not (rec / "KeyFrameData").exists()  # so no GPS blocks in it either
        blocks = _blocks(rec / "Transformations.txt")
        assert all(blocks[name] == IDENTITY_BLOCK for name in BLIND_TRANSFORMS)
        assert blocks["transform_gps_imu"] == IDENTITY_BLOCK and blocks["GNSS scale"] == "1.000000"
        assert blocks["TS_cam_imu"] == ",".join(f"{v:.6f}" for v in (*synth_scene._TS_CAM_IMU_TQ[0],
                                                                     *synth_scene._TS_CAM_IMU_TQ[1]))
        # result.txt is the metric VIO (scale 1), nearly every frame; times.txt every frame at 33 ms.
        vio = np.array([[float(v) for v in ln.split()] for ln in (rec / "result.txt").read_text().splitlines()])
        expected = vio_poses(scene, p.name)
        assert len(vio) == len(expected) >= 0.99 * (p.num_frames - 1)
        np.testing.assert_allclose(vio[:, 1:4], np.stack([v[:3, 3] for v in expected.values()]), atol=1e-9)
        times = [int(ln.split()[0]) for ln in (rec / "times.txt").read_text().splitlines()]
        assert times == p.frame_ns.tolist()
        pngs = sorted(int(f.stem) for f in (rec / "undistorted_images" / "cam0").glob("*.png"))
        assert pngs == times
    refs = [p for p in scene.sessions if p.role == "reference"]
    for p in refs:  # references keep their GNSS
        assert len((scene_dir / p.name / "GNSSPoses.txt").read_text().splitlines()) == len(p.keyframes) + 1
        assert (scene_dir / p.name / "septentrio.nmea").is_file()
        assert not (scene_dir / GROUND_TRUTH_DIR / p.name).exists()


def test_scene_json_names_the_ground_truth_folder_of_every_blind_query(scene_dir: Path, scene) -> None:
    d = json.loads((scene_dir / SCENE_FILE).read_text())
    queries = [scene.sessions[i] for i in TINY.query_indices()]
    assert d["queries"] == [p.name for p in queries] and d["query_session"] == queries[0].name
    assert d["ground_truth"] == {p.name: f"{GROUND_TRUTH_DIR}/{p.name}" for p in queries}
    for s, p in zip(d["sessions"], scene.sessions):
        assert s["blind"] == p.blind and s["ground_truth"] == (ground_truth_folder(p) if p.blind else p.name)
        assert (scene_dir / s["ground_truth"] / "GNSSPoses.txt").is_file()
        assert s["frame_period_ns"] == PERIOD_NS and s["speed_mps"]["min"] >= 5.0
    gt = scene_dir / GROUND_TRUTH_DIR / queries[0].name
    assert sorted(f.name for f in gt.iterdir()) == ["GNSSPoses.txt", "Transformations.txt", "result.txt", "times.txt"]
    assert (scene_dir / GROUND_TRUTH_DIR / "calibration" / "undistorted_calib_0.txt").is_file()


def test_ground_truth_folder_converts_and_its_poses_are_the_true_poses_in_the_map_frame(
        scene_dir: Path, scene, tmp_path: Path) -> None:
    from cyberloc_ros.datasets.convert import ConvertConfig, convert_recording

    ref = next(p for p in scene.sessions if p.role == "reference")
    ref_bag = tmp_path / "ref"
    convert_recording(scene_dir / ref.name, scene_dir / "calibration", ref_bag, ConvertConfig(progress=False))
    map_anchor = _bag_anchor(ref_bag)  # the first map's frame is the frame of a run's poses
    for q in (p for p in scene.sessions if p.blind):
        bag = tmp_path / f"gt_{q.name}"
        report = convert_recording(scene_dir / ground_truth_folder(q), None, bag,
                                   ConvertConfig(images=False, progress=False))
        assert report.counts["/ground_truth/pose"] == len(q.keyframes)
        gt = _bag_poses(bag, "/ground_truth/pose")
        assert sorted(gt) == q.frame_ns[q.keyframes].tolist()
        map_from_bag = map_anchor.map_from_other(_bag_anchor(bag))
        map_from_enu = map_anchor.map_from_other(scene.anchor)
        truth = true_poses(scene, q.name)
        for ns, pose in gt.items():
            expected = map_from_enu @ truth[ns]
            got = map_from_bag @ pose
            assert np.abs(got[:3, 3] - expected[:3, 3]).max() < 1e-3  # mm
            assert np.abs(got[:3, :3] - expected[:3, :3]).max() < 1e-5


def test_a_blind_query_converts_with_the_defaults_and_has_no_ground_truth(scene_dir: Path, scene,
                                                                          tmp_path: Path) -> None:
    from cyberloc_ros.bagio import open_bag
    from cyberloc_ros.datasets.convert import ConvertConfig, convert_recording

    q = next(p for p in scene.sessions if p.blind)
    bag = tmp_path / "blind"
    convert_recording(scene_dir / q.name, scene_dir / "calibration", bag, ConvertConfig(progress=False))
    with open_bag(bag) as b:
        assert "/ground_truth/pose" not in b.topics and "/cam0/image_rect" in b.topics


def test_evaluate_scores_against_the_ground_truth_bag_of_a_blind_query(scene_dir: Path, scene,
                                                                        tmp_path: Path) -> None:
    from cyberloc_ros.datasets.convert import ConvertConfig, convert_recording
    from cyberloc_ros.session import load_session

    q = next(p for p in scene.sessions if p.blind)
    bag = tmp_path / "gt"
    convert_recording(scene_dir / ground_truth_folder(q), None, bag, ConvertConfig(images=False, progress=False))
    gt = load_session(bag, images=False, anchor=scene.anchor).map_from_cam0_gt
    truth = true_poses(scene, q.name)
    assert sorted(gt) == q.frame_ns[q.keyframes].tolist()
    assert max(np.abs(gt[ns][:3, 3] - truth[ns][:3, 3]).max() for ns in gt) < 1e-3


def test_a_blind_query_converts_with_an_anchor_and_carries_only_images_and_odometry(scene_dir: Path, scene,
                                                                                    tmp_path: Path) -> None:
    from cyberloc_ros.bagio import open_bag
    from cyberloc_ros.datasets.convert import ConvertConfig, convert_recording

    q = next(p for p in scene.sessions if p.blind)
    report = convert_recording(scene_dir / q.name, scene_dir / "calibration", tmp_path / "blind",
                               ConvertConfig(progress=False, anchor=scene.anchor))
    assert set(report.counts) == {"/cam0/image_rect", "/cam1/image_rect", "/cam0/camera_info", "/cam1/camera_info",
                                  "/slam/odometry"}
    assert report.counts["/cam0/image_rect"] == q.num_frames
    with open_bag(tmp_path / "blind") as b:
        assert "/ground_truth/pose" not in b.topics and "/gnss/fix" not in b.topics


# ----------------------------------------------------------------------------- looks


def _images(scene_dir: Path, plan) -> np.ndarray:
    rec = scene_dir / plan.name / "undistorted_images" / "cam0"
    return np.stack([cv2.imread(str(rec / f"{int(ns)}.png"), cv2.IMREAD_UNCHANGED) for ns in plan.frame_ns[::4]])


def test_drive_conditions_differ_like_weather_and_light(scene_dir: Path, scene) -> None:
    by = {p.condition: p for p in scene.sessions}
    imgs = {c: _images(scene_dir, p).astype(np.float32) for c, p in by.items()}
    mean = {c: float(a.mean()) for c, a in imgs.items()}
    dark = {c: float(np.mean(a < 30)) for c, a in imgs.items()}
    road = {c: float(a[:, 260:340].mean()) for c, a in imgs.items()}  # the street just ahead
    # Night: the darkest, most of the image black (lamps, lit windows and the headlights' pool apart).
    assert mean["night-traffic"] < min(mean.values()) + 1e-6 and mean["night-traffic"] < 0.45 * mean["rain"]
    assert dark["night-traffic"] > 0.4 and max(dark["winter"], dark["rain"]) < 0.1
    assert road["winter"] > road["rain"] + 50 and road["winter"] > road["low-sun"] + 50  # snow on the road


def test_a_low_sun_in_the_open_sky_burns_out_the_view_around_it(built) -> None:
    scene = built["drive"]
    sun = next(p for p in scene.sessions if p.condition == "low-sun")
    assert 0.05 < sun.sun_visible.mean() < 0.95  # behind the buildings most of the way, in the sky in places
    direction = synth_scene.sun_direction_enu(sun)
    facing = [i for i in np.flatnonzero(sun.sun_visible)
              if (sun.enu_from_cam0[i, :3, :3].T @ direction)[2] > math.cos(math.radians(20.0))]
    assert facing
    i = facing[len(facing) // 2]
    cam, pose, light = synth_scene.rig().cam0, sun.enu_from_cam0[i], synth_render.LIGHTING["low-sun"]
    flare = synth_render._sun_flare(sun, i, pose, cam, light, 1.0)
    g = pose[:3, :3].T @ direction
    u, v = int(round(cam.cx + cam.fx * g[0] / g[2])), int(round(cam.cy + cam.fy * g[1] / g[2]))
    x, y = np.meshgrid((np.arange(cam.width) - cam.cx) / cam.fx, (np.arange(cam.height) - cam.cy) / cam.fy)
    ang = np.degrees(np.arccos(np.clip((x * g[0] + y * g[1] + g[2]) / np.sqrt(x * x + y * y + 1.0), -1.0, 1.0)))
    if 0 <= u < cam.width and 0 <= v < cam.height:
        assert flare[v, u] > 1000.0
    assert np.all(flare[ang > 40.0] < 100.0)  # a halo, not a wash over the whole image
    hidden = replace(sun, sun_visible=np.zeros(sun.num_frames, bool))
    assert synth_render._sun_flare(hidden, i, pose, cam, light, 1.0) is None  # behind a building: no glare
    img, _ = synth_render.render_image(scene, sun, synth_render.build_look(scene, sun), i, "cam0")
    assert np.mean(img[ang < 4.0] >= 250) > 0.95
    # Auto exposure closes down while the sun is in view.
    assert synth_render.exposure_drift(scene, sun, i) < synth_render.exposure_drift(
        scene, replace(sun, sun_visible=None), i)


def test_motion_blur_grows_with_speed(scene) -> None:
    plan = next(p for p in scene.sessions if p.condition == "night-traffic")  # the longest exposure
    look = synth_render.build_look(scene, plan)
    i = plan.num_frames // 2

    def sharpness(speed: float) -> float:
        fast = replace(plan, speed_mps=np.full(plan.num_frames, speed))
        img, _ = synth_render.render_image(scene, fast, replace(look, oncoming=None), i, "cam0", noise=False)
        return float(cv2.Laplacian(img.astype(np.float32), cv2.CV_32F)[:, :300].var())  # the side, not ahead

    slow, fast = sharpness(5.0), sharpness(30.0)
    assert fast < 0.6 * slow, (slow, fast)


def test_a_wet_road_mirrors_the_street_and_dry_surfaces_do_not(scene) -> None:
    plan = next(p for p in scene.sessions if p.condition == "rain")
    look = synth_render.build_look(scene, plan)
    pose = plan.enu_from_cam0[plan.num_frames // 2]
    cam = synth_scene.rig().cam0
    wet, depth = synth_render._radiance(scene, plan, look, pose, cam, plan.num_frames // 2)
    dry, _ = synth_render._radiance(scene, plan, replace(look, wet=None), pose, cam, plan.num_frames // 2)
    tr = synth_render._trace(scene, plan, pose, cam, plan.num_frames // 2)
    ground = tr.kind == synth_scene.KIND_GROUND
    far = ground & (depth > 12.0)
    assert np.mean(np.abs(wet[far] - dry[far])) > 5.0  # the mirrored facades and sky at grazing angles
    np.testing.assert_array_equal(wet[~ground], dry[~ground])


def test_glass_facades_show_what_stands_across_the_street(scene) -> None:
    assert np.any(np.concatenate(scene.building_kind) == synth_scene.BLOCK_GLASS)
    plan = scene.sessions[0]
    look = synth_render.build_look(scene, plan)
    cam = synth_scene.rig().cam0
    changed = []
    for i in range(0, plan.num_frames, plan.num_frames // 6):
        pose = plan.enu_from_cam0[i]
        with_glass, _ = synth_render._radiance(scene, plan, look, pose, cam, i)
        without, _ = synth_render._radiance(scene, plan, replace(look, gloss=None), pose, cam, i)
        changed.append(np.mean(np.abs(with_glass - without) > 3.0))
    assert max(changed) > 0.02


# ----------------------------------------------------------------------------- determinism, the street family


def _digest(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_same_seed_gives_identical_drive_bytes_and_another_seed_does_not(tmp_path: Path) -> None:
    cfg = SynthConfig(family="drive", route_name="oldtown-short", frames=10, sessions=2, mean_speed_mps=28.0,
                      frame_rate_hz=synth_scene.DRIVE_FRAME_RATE_HZ, conditions=("night-traffic", "rain"),
                      speeds_mps=(30.0, 30.0), blind_queries=True, progress=False)
    generate(replace(cfg, workers=2), tmp_path / "a")
    generate(replace(cfg, workers=1), tmp_path / "b")
    a, b = _digest(tmp_path / "a"), _digest(tmp_path / "b")
    assert a == b and any(k.startswith(GROUND_TRUTH_DIR) for k in a) and sum(k.endswith(".png") for k in a) > 30
    other = synth_scene.build_scene(replace(cfg, seed=cfg.seed + 1))
    plan = other.sessions[0]
    img, _ = synth_render.render_image(other, plan, synth_render.build_look(other, plan), 3, "cam0")
    same_frame = tmp_path / "a" / load_scene(tmp_path / "a").sessions[0].name / "undistorted_images" / "cam0"
    first = sorted(same_frame.glob("*.png"))[3]
    assert not np.array_equal(img, cv2.imread(str(first), cv2.IMREAD_UNCHANGED))


def test_cli_knows_every_preset_and_refuses_bad_drive_parameters(tmp_path: Path, capsys) -> None:
    import argparse

    from cyberloc_ros.commands import synth as cmd

    assert cmd.PRESET_NAMES == tuple(PRESETS)
    parser = argparse.ArgumentParser(prog="cyberloc synth")
    cmd.add_arguments(parser)
    assert cmd.run(parser.parse_args(["--out", str(tmp_path / "x"), "--preset", "drive-tiny", "--frames", "3",
                                      "--quiet"])) == 2
    assert "frames=3" in capsys.readouterr().err
    assert cmd.run(parser.parse_args(["--out", str(tmp_path / "x"), "--preset", "drive-tiny", "--conditions",
                                      "winter,hail,rain,fog", "--quiet"])) == 2
    assert "conditions=" in capsys.readouterr().err
    assert not (tmp_path / "x" / SCENE_FILE).exists()


@pytest.mark.slow
def test_prepare_synthetic_builds_the_drive_family_with_ground_truth_bags(tmp_path: Path) -> None:
    from cyberloc_ros.bench.data import prepare_synthetic

    data = prepare_synthetic(tmp_path, "drive-tiny", kinds=("sfm",), progress=False, log=lambda _: None)
    assert data.queries == [data.scene.sessions[i].name for i in PRESETS["drive-tiny"].query_indices()]
    assert data.query == data.queries[0] and len(data.maps) == len(data.references) == 2
    for q in data.queries:
        assert data.ground_truth[q] != data.bags[q]
        assert not _bag_poses(data.bags[q], "/ground_truth/pose")
        assert len(_bag_poses(data.ground_truth[q], "/ground_truth/pose")) == len(data.scene.session(q).keyframes)
    again = prepare_synthetic(tmp_path, "drive-tiny", kinds=("sfm",), progress=False, log=lambda _: None)
    assert again.ground_truth == data.ground_truth and again.maps == data.maps
