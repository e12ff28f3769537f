"""The synthetic multi-season generator: genuine 4Seasons files, exact geometry, seasons that differ."""
from __future__ import annotations

import argparse
import datetime as dt
import hashlib
import json
import re
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from cyberloc_ros.datasets import synth_render, synth_scene
from cyberloc_ros.datasets.synth import (
    PRESETS,
    SCENE_FILE,
    SynthConfig,
    SynthError,
    antenna_enu,
    cast_rays,
    generate,
    hood_mask,
    load_scene,
    render_depth,
    rig,
    true_poses,
    vio_poses,
    world_poses,
)
from cyberloc_ros.geometry import (
    GeodeticAnchor,
    ecef_from_geodetic,
    invert_transform,
    rotmat_from_quat_xyzw,
    transform_from_tq,
)

REAL_REC = "recording_2020-10-07_14-47-51"
# Tiny scene with one session per condition the checks need; depth files for the exact checks.
TINY = replace(PRESETS["tiny"], conditions=("overcast", "day", "snow", "night"), write_depth=True, progress=False)


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("synth") / "scene"
    generate(TINY, out)
    return out


@pytest.fixture(scope="module")
def scene(scene_dir: Path):
    return load_scene(scene_dir)


def _rec(scene_dir: Path, plan) -> Path:
    return scene_dir / plan.name


def _read_table(path: Path, sep: str | None) -> np.ndarray:
    lines = [ln for ln in path.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    return np.array([[float(v) for v in (ln.split(sep) if sep else ln.split())] for ln in lines])


def _read_transformations(path: Path) -> tuple[dict[str, np.ndarray], float]:
    lines = path.read_text().splitlines()
    blocks = {lines[i][2:].split(":")[0]: lines[i + 1] for i in range(len(lines)) if lines[i].startswith("# ")}
    transforms = {k: transform_from_tq(np.array([float(x) for x in v.split(",")[:3]]),
                                       np.array([float(x) for x in v.split(",")[3:]]), normalize=True)
                  for k, v in blocks.items() if k != "GNSS scale"}
    return transforms, float(blocks["GNSS scale"])


def _enu_from_world_of_files(scene, rec: Path) -> tuple[np.ndarray, float]:
    """Metric world -> scene ENU from Transformations.txt alone (the 4Seasons chain)."""
    t, s = _read_transformations(rec / "Transformations.txt")
    ecef_from_world = t["transform_e_gpsw"] @ invert_transform(t["transform_w_gpsw"]) @ t["transform_S_AS"]
    return scene.anchor.map_from_ecef @ ecef_from_world, s


def _gnss_poses(rec: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ns, metric world_from_cam0 (N, 4, 4), scale column) of GNSSPoses.txt."""
    rows = [ln.split(",") for ln in (rec / "GNSSPoses.txt").read_text().splitlines()[1:]]
    ns = np.array([int(r[0]) for r in rows], np.int64)
    vals = np.array([[float(v) for v in r[1:9]] for r in rows])  # t, q_xyzw, scale
    poses = np.stack([transform_from_tq(v[:3] * v[7], v[3:7], normalize=True) for v in vals])
    return ns, poses, vals[:, 7]


# ----------------------------------------------------------------------------- formats


# What the real sample's files look like (checked against the sample itself below when it is there).
REAL_GNSS_HEADER = ("# timestamp_ns, tran_x, tran_y, tran_z, quat_x, quat_y, quat_z, quat_w, scale, fusion_quality, v3")
REAL_BLOCKS = [f"# {name}: translation vector, rotation quaternion" for name in (
    "transform_S_AS", "TS_cam_imu", "transform_w_gpsw", "transform_gps_imu", "transform_e_gpsw")] + ["# GNSS scale"]
REAL_GGA_FIELDS = 15
REAL_CALIB_0 = ("Pinhole 501.4757919305817 501.4757919305817 421.7953735163109 167.65799492501083 0.0 0.0 0.0 0.0\n"
                "800 400\ncrop\n800 400\n")
REAL_CALIB_STEREO = "1.0 0.0 0.0 -0.3004961618953472\n0.0 1.0 0.0 0.0\n0.0 0.0 1.0 0.0\n0.0 0.0 0.0 1.0\n"


def test_the_format_facts_used_here_are_those_of_the_real_sample(fourseasons_sample: Path) -> None:
    real = fourseasons_sample / REAL_REC
    assert (real / "GNSSPoses.txt").read_text().splitlines()[0] == REAL_GNSS_HEADER
    assert [ln for ln in (real / "Transformations.txt").read_text().splitlines() if ln.startswith("#")] == REAL_BLOCKS
    gga = next(ln for ln in (real / "septentrio.nmea").read_text().splitlines() if ln.startswith("$GPGGA"))
    assert len(gga.split(",")) == REAL_GGA_FIELDS
    assert len((real / "GNSSPoses.txt").read_text().splitlines()[1].split(",")) == 10
    calib = fourseasons_sample / "calibration"
    for name, text in (("undistorted_calib_0.txt", REAL_CALIB_0), ("undistorted_calib_1.txt", REAL_CALIB_0),
                       ("undistorted_calib_stereo.txt", REAL_CALIB_STEREO)):
        assert (calib / name).read_text() == text, name  # byte for byte


def test_calibration_files_are_the_real_rectified_rig(scene_dir: Path) -> None:
    for name, text in (("undistorted_calib_0.txt", REAL_CALIB_0), ("undistorted_calib_1.txt", REAL_CALIB_0),
                       ("undistorted_calib_stereo.txt", REAL_CALIB_STEREO)):
        assert (scene_dir / "calibration" / name).read_text() == text, name


def test_recording_text_files_have_the_real_formats(scene_dir: Path, scene) -> None:
    for plan in scene.sessions:
        rec = _rec(scene_dir, plan)
        times = (rec / "times.txt").read_text().splitlines()
        assert len(times) == plan.num_frames
        for ln in times:  # e.g. "1602074877357449216 1602074877.3574492931 0.2457180023"
            assert re.fullmatch(r"\d{19} \d{10}\.\d{10} \d+\.\d{10}", ln), ln
            ns, unix, _ = ln.split()
            assert abs(int(ns) / 1e9 - float(unix)) < 1e-6
        gnss = (rec / "GNSSPoses.txt").read_text().splitlines()
        assert gnss[0] == REAL_GNSS_HEADER
        for ln in gnss[1:]:
            parts = ln.split(",")
            assert len(parts) == 10
            assert all(re.fullmatch(r"-?\d+\.\d{6}", p) for p in parts[1:9]) and parts[9] == "2"
        result = _read_table(rec / "result.txt", None)
        assert result.shape[1] == 8
        np.testing.assert_allclose(np.linalg.norm(result[:, 4:], axis=1), 1.0, atol=1e-12)
        blocks = [ln for ln in (rec / "Transformations.txt").read_text().splitlines() if ln.startswith("#")]
        assert blocks == REAL_BLOCKS
        raw = (rec / "septentrio.nmea").read_bytes()
        assert raw.count(b"\r\n") == raw.count(b"\n") > 0  # CRLF like the receiver's file
        ggas = [ln for ln in raw.decode().splitlines() if ln.startswith("$GPGGA")]
        assert len(ggas) == len(plan.keyframes)
        assert all(len(g.split(",")) == REAL_GGA_FIELDS for g in ggas)
        for sentence in raw.decode().splitlines():
            body, _, given = sentence[1:].partition("*")
            check = 0
            for ch in body:
                check ^= ord(ch)
            assert given == f"{check:02X}", sentence


def test_images_are_800x400_mono8_pngs_for_both_cameras_of_every_frame(scene_dir: Path, scene) -> None:
    for plan in scene.sessions:
        for cam in ("cam0", "cam1"):
            files = sorted((_rec(scene_dir, plan) / "undistorted_images" / cam).glob("*.png"))
            assert [int(f.stem) for f in files] == plan.frame_ns.tolist()
            img = cv2.imread(str(files[len(files) // 2]), cv2.IMREAD_UNCHANGED)
            assert img.dtype == np.uint8 and img.shape == (400, 800)
            assert img.std() > 10  # textured, not blank


def test_gnss_keyframes_are_a_subset_of_times_every_second_to_fourth_frame(scene_dir: Path, scene) -> None:
    for plan in scene.sessions:
        rec = _rec(scene_dir, plan)
        frames = [int(ln.split()[0]) for ln in (rec / "times.txt").read_text().splitlines()]
        keys, _, _ = _gnss_poses(rec)
        idx = np.searchsorted(frames, keys)
        assert np.array_equal(np.asarray(frames)[idx], keys)
        assert set(np.diff(idx)) <= {2, 3, 4} and idx[0] == 1
        vio_ns = np.round(_read_table(rec / "result.txt", None)[:, 0] * 1e5).astype(np.int64) * 10_000
        assert set(keys) <= set(vio_ns.tolist())  # every keyframe has a VIO pose
        assert 1 <= len(frames) - len(vio_ns) <= max(2, len(frames) // 50)  # nearly every frame


# ----------------------------------------------------------------------------- frames and the ECEF chain


def test_gnss_scaled_ground_truth_is_the_true_pose(scene_dir: Path, scene) -> None:
    for plan in scene.sessions:
        rec = _rec(scene_dir, plan)
        ns, world_from_cam0, scale = _gnss_poses(rec)
        assert np.all(scale == plan.gnss_scale) and 0.95 <= plan.gnss_scale <= 1.05
        stored = json.loads((scene_dir / SCENE_FILE).read_text())["sessions"][plan.index]["world"]
        enu_from_world = np.array(stored["enu_from_world"])
        truth = true_poses(scene, plan.name)
        for k, pose in zip(ns, world_from_cam0):
            enu = enu_from_world @ pose
            assert np.abs(enu[:3, 3] - truth[int(k)][:3, 3]).max() < 1e-6  # 6 decimals of the file
            assert np.abs(enu[:3, :3] - truth[int(k)][:3, :3]).max() < 3e-6


def test_transformations_chain_maps_every_session_into_one_enu_frame(scene_dir: Path, scene) -> None:
    near_pairs = 0
    positions, chains = {}, {}
    for plan in scene.sessions:
        rec = _rec(scene_dir, plan)
        enu_from_world, s = _enu_from_world_of_files(scene, rec)
        assert s == plan.gnss_scale
        r = enu_from_world[:3, :3]
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-9)
        assert abs(r[2, 2] - 1.0) < 1e-9  # gravity aligned: the world frames differ by yaw and offset only
        ns, world_from_cam0, _ = _gnss_poses(rec)
        enu = np.einsum("ij,njk->nik", enu_from_world, world_from_cam0)
        truth = np.stack([true_poses(scene, plan.name)[int(k)] for k in ns])
        assert np.abs(enu[:, :3, 3] - truth[:, :3, 3]).max() < 1e-6
        positions[plan.name] = (world_from_cam0[:, :3, 3], enu[:, :3, 3], truth[:, :3, 3])
        chains[plan.name] = enu_from_world
    names = list(positions)
    for a in names:
        for b in names:
            if a >= b:
                continue
            wa, ea, ta = positions[a]
            wb, eb, tb = positions[b]
            dist = np.linalg.norm(ta[:, None] - tb[None], axis=2)
            i, j = np.unravel_index(np.argmin(dist), dist.shape)
            if dist[i, j] > 3.0:
                continue
            near_pairs += 1
            # The same place in two sessions is one ENU point through each session's own chain, and
            # the world frames are really different: the other session's chain puts it elsewhere.
            np.testing.assert_allclose(ea[i] - eb[j], ta[i] - tb[j], atol=2e-6)
            wrong = chains[a] @ np.r_[wb[j], 1.0]
            assert np.linalg.norm(wrong[:3] - tb[j]) > 0.5
    assert near_pairs >= 3


def test_a_surface_point_cast_from_one_session_is_reached_exactly_from_another(scene_dir: Path, scene) -> None:
    cam = rig().cam0
    qa, qb = scene.sessions[0], scene.sessions[1]
    enu_a, _ = _enu_from_world_of_files(scene, _rec(scene_dir, qa))
    enu_b, _ = _enu_from_world_of_files(scene, _rec(scene_dir, qb))
    ns_a, poses_a, _ = _gnss_poses(_rec(scene_dir, qa))
    ns_b, poses_b, _ = _gnss_poses(_rec(scene_dir, qb))
    pose_a, pose_b = enu_a @ poses_a[len(ns_a) // 2], enu_b @ poses_b[len(ns_b) // 2]
    depth_a = render_depth(scene, pose_a, cam)  # static geometry: buildings, ground, posts
    uv = np.array([[u, v] for v in range(20, 150, 13) for u in range(40, 800, 37) if np.isfinite(depth_a[v, u])])
    z = depth_a[uv[:, 1], uv[:, 0]].astype(np.float64)
    rays = np.stack([(uv[:, 0] - cam.cx) / cam.fx, (uv[:, 1] - cam.cy) / cam.fy, np.ones(len(uv))], axis=1)
    points = (pose_a[:3, :3] @ (rays * z[:, None]).T).T + pose_a[:3, 3]
    # The same points from session B's camera: rays towards them stop exactly there when visible.
    to_p = points - pose_b[:3, 3]
    t = cast_rays(scene, pose_b[:3, 3], to_p)
    visible = np.abs(t - 1.0) < 1e-3
    assert visible.mean() > 0.5
    hit = pose_b[:3, 3] + t[visible, None] * to_p[visible]
    np.testing.assert_allclose(hit, points[visible], atol=1e-6 * 30)  # float32 depth of the image
    # Exact in float64: a point cast from A lies on the surface B's rays reach.
    dirs_a = points - pose_a[:3, 3]
    ta = cast_rays(scene, pose_a[:3, 3], dirs_a)
    pa = pose_a[:3, 3] + ta[:, None] * dirs_a
    tb = cast_rays(scene, pose_b[:3, 3], pa - pose_b[:3, 3])
    vis = np.abs(tb - 1.0) < 1e-3
    np.testing.assert_allclose(pose_b[:3, 3] + tb[vis, None] * (pa[vis] - pose_b[:3, 3]), pa[vis], atol=1e-6)


def _parse_gga_ecef(sentence: str) -> tuple[str, np.ndarray]:
    f = sentence.split("*")[0].split(",")
    lat = int(f[2][:2]) + float(f[2][2:]) / 60.0
    lon = int(f[4][:3]) + float(f[4][3:]) / 60.0
    return f[1], ecef_from_geodetic(lat, lon, float(f[9]) + float(f[11]))


def test_nmea_fixes_agree_with_the_chain_within_the_noise_and_lever_arm(scene_dir: Path, scene) -> None:
    lever = np.array(synth_scene.ANTENNA_IN_CAM0_M)
    assert 0.2 < np.linalg.norm(lever) < 0.3
    all_res, all_res_no_lever = [], []
    for plan in scene.sessions:
        rec = _rec(scene_dir, plan)
        t, s = _read_transformations(rec / "Transformations.txt")
        ecef_from_world = t["transform_e_gpsw"] @ invert_transform(t["transform_w_gpsw"]) @ t["transform_S_AS"]
        ns, world_from_cam0, _ = _gnss_poses(rec)
        ggas = [ln for ln in (rec / "septentrio.nmea").read_text().splitlines() if ln.startswith("$GPGGA")]
        enu_from_ecef = scene.anchor.map_from_ecef[:3, :3]
        for k, pose, gga in zip(ns, world_from_cam0, ggas):
            hms, fix = _parse_gga_ecef(gga)
            utc = dt.datetime.fromtimestamp(int(k) / 1e9, tz=dt.timezone.utc)
            assert hms == f"{utc:%H%M%S}.{(int(k) // 10_000_000) % 100:02d}"
            cam = ecef_from_world @ pose
            all_res.append(enu_from_ecef @ (fix - (cam[:3, :3] @ lever + cam[:3, 3])))
            all_res_no_lever.append(enu_from_ecef @ (fix - cam[:3, 3]))
    res = np.array(all_res)
    assert np.abs(res.mean(axis=0)).max() < 0.02
    assert 0.01 < res[:, 0].std() < 0.035 and 0.015 < res[:, 2].std() < 0.05  # 2 cm E/N, 3 cm up
    assert np.linalg.norm(res, axis=1).max() < 0.18
    assert np.linalg.norm(np.mean(all_res_no_lever, axis=0)) > 0.15  # the lever arm is really there


# ----------------------------------------------------------------------------- geometry and images


def test_depth_files_are_render_depth_of_the_rebuilt_scene(scene_dir: Path, scene) -> None:
    cam = rig().cam0
    hood = hood_mask("cam0")
    assert 0.05 < hood.mean() < 0.12 and hood[-1].all() and not hood[:300].any()
    for plan in scene.sessions:
        # A frame behind the truck where the session has one, else one a third into the drive.
        i = int(np.argmax(plan.truck_active)) + 1 if plan.truck_active is not None else plan.num_frames // 3
        ns = int(plan.frame_ns[i])
        stored = np.load(_rec(scene_dir, plan) / "undistorted_images" / "depth_cam0" / f"{ns}.npy")
        assert stored.dtype == np.float32 and stored.shape == (400, 800)
        assert np.isnan(stored[hood]).all()
        depth = render_depth(scene, true_poses(scene, plan.name)[ns], cam, session=plan.name, frame=i)
        np.testing.assert_array_equal(stored[~hood], depth[~hood])
        assert np.isinf(depth[:40]).any() and np.isfinite(depth[300:]).all()


def test_level_camera_depth_equals_per_ray_casting(scene) -> None:
    cam = rig().cam0
    plan = scene.sessions[1]
    pose = plan.enu_from_cam0[plan.num_frames // 2]
    depth = render_depth(scene, pose, cam, session=plan.index)
    rng = np.random.default_rng(0)
    u, v = rng.integers(0, 800, 400), rng.integers(0, 400, 400)
    rays = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones(len(u))], axis=1) @ pose[:3, :3].T
    t = cast_rays(scene, pose[:3, 3], rays, session=plan.index)  # rays with unit z in the camera: t = depth
    fin = np.isfinite(t)
    assert np.array_equal(fin, np.isfinite(depth[v, u])) and fin.mean() > 0.5
    np.testing.assert_allclose(depth[v, u][fin], t[fin], rtol=1e-5)
    # A slightly tilted camera takes the general per-pixel path and agrees away from edges.
    tilt = pose.copy()
    tilt[:3, :3] = pose[:3, :3] @ cv2.Rodrigues(np.array([1e-7, 0.0, 0.0]))[0]
    d2 = render_depth(scene, tilt, cam, session=plan.index)
    both = np.isfinite(depth) & np.isfinite(d2) & (depth < 40)
    assert np.median(np.abs(depth[both] - d2[both])) < 1e-4


def test_stereo_pair_shows_a_textured_point_shifted_by_fx_b_over_z(scene_dir: Path, scene) -> None:
    r = rig()
    cam = r.cam0
    plan = scene.sessions[1]  # day: low noise; a frame outside its glare stretch (burnt-out pixels have no NCC)
    clear = np.flatnonzero(~plan.glare_active)
    i = int(clear[np.argmin(np.abs(clear - plan.num_frames // 2))])
    ns = int(plan.frame_ns[i])
    img0 = cv2.imread(str(_rec(scene_dir, plan) / "undistorted_images" / "cam0" / f"{ns}.png"), 0).astype(np.float32)
    img1 = cv2.imread(str(_rec(scene_dir, plan) / "undistorted_images" / "cam1" / f"{ns}.png"), 0).astype(np.float32)
    pose0 = true_poses(scene, plan.name)[ns]
    pose1 = pose0 @ invert_transform(r.cam1_from_cam0)
    d0 = render_depth(scene, pose0, cam, session=plan.name)
    d1 = render_depth(scene, pose1, r.cam1, session=plan.name)
    grad = np.abs(cv2.Sobel(img0, cv2.CV_32F, 1, 0, ksize=3))
    ncc_true, ncc_zero, depth_err = [], [], []
    for v in range(30, 330, 6):
        for u in range(60, 760, 6):
            z = d0[v, u]
            if not (3.0 < z < 40.0) or grad[v, u] < 40:
                continue
            disp = cam.fx * r.baseline_m / z
            u1 = u - disp
            k = int(np.floor(u1))
            if k < 8 or k > 790 or not np.isfinite(d1[v, k:k + 2]).all() or abs(d1[v, k] - d1[v, k + 1]) > 0.05 * z:
                continue
            depth_err.append(abs((d1[v, k] * (k + 1 - u1) + d1[v, k + 1] * (u1 - k)) - z) / z)
            p0 = img0[v - 5:v + 6, u - 5:u + 6]
            p1 = cv2.getRectSubPix(img1, (11, 11), (float(u1), float(v)))
            pz = img1[v - 5:v + 6, u - 5:u + 6]
            ncc = lambda a, b: float(np.corrcoef(a.ravel(), b.ravel())[0, 1])  # noqa: E731
            ncc_true.append(ncc(p0, p1))
            ncc_zero.append(ncc(p0, pz))
    assert len(ncc_true) > 50
    assert np.median(depth_err) < 1e-3  # the same surface point, same depth, in cam1 at u - fx*B/Z
    assert np.median(ncc_true) > 0.9 and np.median(ncc_true) > np.median(ncc_zero) + 0.2


def test_sessions_differ_like_seasons(scene_dir: Path, scene) -> None:
    means, ground = {}, {}
    for plan in scene.sessions:
        rec = _rec(scene_dir, plan) / "undistorted_images"
        m, g = [], []
        # The condition's look, without the day session's glare stretch (tested on its own below).
        clear = np.ones(plan.num_frames, bool) if plan.glare_active is None else ~plan.glare_active
        for ns in plan.frame_ns[clear][::3]:
            img = cv2.imread(str(rec / "cam0" / f"{int(ns)}.png"), cv2.IMREAD_UNCHANGED)
            depth = np.load(rec / "depth_cam0" / f"{int(ns)}.npy")
            road = np.nan_to_num(depth, nan=np.inf) < 12.0  # the street just ahead
            road[:250] = False
            road[:, :250] = road[:, 550:] = False
            m.append(img.mean())
            g.append(img[road].mean())
        means[plan.condition], ground[plan.condition] = float(np.mean(m)), float(np.mean(g))
    assert means["night"] < 0.5 * means["day"] and means["night"] < 0.5 * means["overcast"]
    assert ground["snow"] > ground["overcast"] + 50 and ground["snow"] > ground["day"] + 50
    lanes = sorted(p.lane_offset_m for p in scene.sessions)
    assert lanes[-1] - lanes[0] > 1.0  # sessions drive different lanes
    assert len({p.coverage_s_m for p in scene.sessions}) >= 3  # partial coverage


def test_a_session_follows_a_truck_through_its_construction_stretch(scene) -> None:
    cam = rig().cam0
    for plan in scene.sessions:
        if plan.hard_stretch_s_m is None:
            assert plan.truck_active is None
            continue
        frames = np.nonzero(plan.truck_active)[0]
        assert len(frames) and np.all(plan.s_m[frames] >= plan.hard_stretch_s_m[0])
        k = int(frames[len(frames) // 2])
        pose = plan.enu_from_cam0[k]
        with_truck = render_depth(scene, pose, cam, session=plan.name, frame=k)
        without = render_depth(scene, pose, cam, session=plan.name)
        centre = with_truck[120:300, 330:520]  # straight ahead, between horizon and hood
        assert 6.0 < np.median(centre) < 10.0 and np.median(without[120:300, 330:520]) > np.median(centre)
        fences = plan.objects.box_style[:, 0] == synth_scene.FENCE_KIND
        assert fences.sum() >= 2  # hoarding along both curbs


def _angle_to_deg(pose: np.ndarray, direction_enu: np.ndarray) -> np.ndarray:
    """(H, W) angle (deg) between each cam0 pixel's ray and a world direction."""
    cam = rig().cam0
    u, v = np.meshgrid((np.arange(cam.width) - cam.cx) / cam.fx, (np.arange(cam.height) - cam.cy) / cam.fy)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ pose[:3, :3].T
    cos_a = rays @ direction_enu / np.linalg.norm(rays, axis=-1)
    return np.degrees(np.arccos(np.clip(cos_a, -1.0, 1.0)))


def test_the_day_stretch_burns_out_the_view_down_the_street_in_that_session_only(scene_dir: Path, scene) -> None:
    day = next(p for p in scene.sessions if p.condition == "day")
    a, b = day.hard_stretch_s_m
    np.testing.assert_array_equal(day.glare_active, (day.s_m >= a) & (day.s_m <= b))
    assert day.glare_active.sum() >= 5
    assert all(p.glare_active is None for p in scene.sessions if p.condition != "day")
    g = day.glare_dir_enu
    assert abs(np.linalg.norm(g) - 1.0) < 1e-12 and np.degrees(np.arcsin(g[2])) == pytest.approx(
        synth_scene.GLARE_ELEVATION_DEG)
    cam0 = _rec(scene_dir, day) / "undistorted_images" / "cam0"
    times = _read_table(_rec(scene_dir, day) / "times.txt", None)
    for i in range(day.num_frames):
        img = cv2.imread(str(cam0 / f"{int(day.frame_ns[i])}.png"), cv2.IMREAD_UNCHANGED)
        pose = day.enu_from_cam0[i]
        ahead = _angle_to_deg(pose, g) < 18.0  # where the camera looks down the street
        # The view ahead is the far street (beyond the truck), not only the truck.
        depth = np.load(_rec(scene_dir, day) / "undistorted_images" / "depth_cam0" / f"{int(day.frame_ns[i])}.npy")
        saturated = np.mean(img[ahead] >= 250)
        if day.glare_active[i]:
            assert np.mean(np.nan_to_num(depth[ahead], nan=0.0) > 15.0) > 0.2
            assert saturated > 0.97, (i, saturated)  # burnt out: no texture left to map
        else:
            assert saturated < 0.05, (i, saturated)
    # Auto exposure closes down in the glare (times.txt third column).
    e = times[:, 2]
    assert np.median(e[day.glare_active]) < 0.8 * np.median(e[~day.glare_active])
    # Without the glare the same frame shows the scene there: the glare is what burns it out.
    k = int(np.nonzero(day.glare_active)[0][len(np.nonzero(day.glare_active)[0]) // 2])
    look = synth_render.build_look(scene, day)
    plain = replace(day, glare_active=None)
    img_plain, _ = synth_render.render_image(scene, plain, look, k, "cam0")
    ahead = _angle_to_deg(day.enu_from_cam0[k], g) < 18.0
    assert np.mean(img_plain[ahead] >= 250) < 0.05 and np.std(img_plain[ahead].astype(float)) > 10.0


def test_vio_drift_is_bounded_smooth_and_not_zero(scene_dir: Path, scene) -> None:
    for plan in scene.sessions:
        rec = _rec(scene_dir, plan)
        vio = _read_table(rec / "result.txt", None)
        ns = np.round(vio[:, 0] * 1e5).astype(np.int64) * 10_000
        truth = world_poses(scene, plan.name)
        expected = vio_poses(scene, plan.name)
        assert list(expected) == ns.tolist()
        np.testing.assert_allclose(vio[:, 1:4] * plan.gnss_scale, [expected[int(k)][:3, 3] for k in ns], atol=1e-9)
        p_vio = vio[:, 1:4] * plan.gnss_scale
        p_true = np.stack([truth[int(k)][:3, 3] for k in ns])
        err = np.linalg.norm(p_vio - p_true, axis=1)
        dist = np.sum(np.linalg.norm(np.diff(p_true, axis=0), axis=1))
        assert 0.001 * dist < err[-1] < 0.02 * dist + 0.05, (err[-1], dist)
        assert np.all(np.abs(np.diff(err)) < 0.02)  # smooth: no jumps between frames
        r_vio = np.stack([rotmat_from_quat_xyzw(q, normalize=True) for q in vio[:, 4:]])
        r_true = np.stack([truth[int(k)][:3, :3] for k in ns])
        ang = np.degrees(np.arccos(np.clip((np.einsum("nij,nij->n", r_vio, r_true) - 1) / 2, -1, 1)))
        assert ang.max() < 1.0


def test_scene_json_describes_sessions_and_hard_stretches(scene_dir: Path, scene) -> None:
    d = json.loads((scene_dir / SCENE_FILE).read_text())
    assert d["config"]["seed"] == TINY.seed and d["query_session"] == scene.sessions[0].name
    assert GeodeticAnchor.from_dict(d["anchor"]) == scene.anchor
    assert abs(scene.anchor.lat_deg - 48.19) < 0.05 and abs(scene.anchor.lon_deg - 11.62) < 0.05
    assert [s["condition"] for s in d["sessions"]] == list(TINY.conditions)
    for s, plan in zip(d["sessions"], scene.sessions):
        assert (scene_dir / s["recording"] / "times.txt").is_file()
        assert s["coverage_frames"] == [0, plan.num_frames - 1]
        assert np.array(s["world"]["enu_from_world"]).shape == (4, 4)
    stretches = d["hard_stretches"]
    assert [h["map_session"] for h in stretches] == [p.name for p in scene.sessions if p.role == "reference"]
    query = scene.sessions[0].name
    for h in stretches:
        a, b = h["s_range_m"]
        assert h["reason"] and query in h["frames"]
        # Another reference covers the stretch without a changed stretch of its own there.
        others = [p for p in scene.sessions if p.role == "reference" and p.name != h["map_session"]]
        assert any(p.coverage_s_m[0] <= a and b <= p.coverage_s_m[1]
                   and (p.hard_stretch_s_m[1] <= a or b <= p.hard_stretch_s_m[0]) for p in others)
        first, last = h["frames"][query][0]
        plan_q = scene.sessions[0]
        assert a <= plan_q.s_m[first] <= plan_q.s_m[last] <= b
        assert h["frame_ns"][query][0] == [int(plan_q.frame_ns[first]), int(plan_q.frame_ns[last])]


def test_the_changed_stretch_changes_only_that_sessions_facades(scene) -> None:
    plan = scene.sessions[1]
    a, b = plan.hard_stretch_s_m
    day = synth_render.LIGHTING["day"]
    changed = synth_render._facade_texture(scene, plan, day, 0)
    normal = synth_render._facade_texture(scene, replace(plan, hard_stretch_s_m=None), day, 0)
    row_y = lambda z, n: np.full(n, synth_render.FACADE_TEX_HEIGHT_M - z)  # noqa: E731 - rows count from the top
    inside = np.arange(0.5 * (a + b) - 1.0, 0.5 * (a + b) + 1.0, 0.03)
    assert np.mean(np.abs(changed.sample(inside, row_y(2.0, len(inside)), 0.03)
                          - normal.sample(inside, row_y(2.0, len(inside)), 0.03))) > 10
    outside = np.arange(max(0.0, a - 6.0), a - 4.0, 0.03)
    np.testing.assert_array_equal(changed.sample(outside, row_y(4.0, len(outside)), 0.03),
                                  normal.sample(outside, row_y(4.0, len(outside)), 0.03))


# ----------------------------------------------------------------------------- determinism, CLI, errors


def _digest(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_same_seed_gives_identical_bytes_and_another_seed_does_not(tmp_path: Path) -> None:
    cfg = SynthConfig(frames=10, sessions=2, conditions=("overcast", "night"), progress=False)
    generate(replace(cfg, workers=2), tmp_path / "a")
    generate(replace(cfg, workers=1), tmp_path / "b")
    generate(replace(cfg, seed=cfg.seed + 1, workers=2), tmp_path / "c")
    a, b, c = _digest(tmp_path / "a"), _digest(tmp_path / "b"), _digest(tmp_path / "c")
    assert a == b and len(a) > 40
    png_a = sorted(v for k, v in a.items() if k.endswith(".png"))
    png_c = sorted(v for k, v in c.items() if k.endswith(".png"))
    assert not set(png_a) & set(png_c)
    assert json.loads((tmp_path / "a" / SCENE_FILE).read_text())["route"] != \
        json.loads((tmp_path / "c" / SCENE_FILE).read_text())["route"]


def _cli(argv: list[str]) -> int:
    from cyberloc_ros.commands import synth as cmd

    parser = argparse.ArgumentParser(prog="cyberloc synth")
    cmd.add_arguments(parser)
    return cmd.run(parser.parse_args(argv))


# sha256 over (relative path, sha256 of the bytes) of every file `generate(PRESETS["tiny"])` writes, recorded
# before the drive family joined the generator (pinned requirements.lock, x86-64): the street family's
# scenes, the demo's among them, are what they were, byte for byte.
TINY_STREET_DIGEST = "1b92acf8e445f5562235879238c5583c21f33e1238befeaab3ee46680aabf63d"


def test_the_street_presets_render_byte_identically_to_the_recorded_tiny_scene(synthetic_tiny: dict) -> None:
    folder = synthetic_tiny["scene_dir"]
    files = sorted(p for p in folder.rglob("*") if p.is_file())
    h = hashlib.sha256()
    for p in files:
        h.update(str(p.relative_to(folder)).encode() + b"\0" + hashlib.sha256(p.read_bytes()).digest())
    assert len(files) == 234 and h.hexdigest() == TINY_STREET_DIGEST


def test_cli_writes_a_scene_and_refuses_to_overwrite_it(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "cli"
    assert _cli(["--out", str(out), "--preset", "tiny", "--frames", "10", "--sessions", "1", "--quiet"]) == 0
    assert "wrote 1 recordings" in capsys.readouterr().out
    assert load_scene(out).sessions[0].role == "query"
    assert _cli(["--out", str(out), "--preset", "tiny", "--frames", "10", "--sessions", "1", "--quiet"]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert _cli(["--out", str(out), "--frames", "3", "--quiet"]) == 2
    assert "frames=3" in capsys.readouterr().err


@pytest.mark.parametrize("kwargs, name", [
    ({"frames": 3}, "frames"),
    ({"sessions": 0}, "sessions"),
    ({"sessions": 2, "query": 2}, "query"),
    ({"sessions": 2, "conditions": ("day",)}, "conditions"),
    ({"conditions": ("day", "hail", "night", "snow")}, "conditions"),
    ({"seed": -1}, "seed"),
    ({"anchor_lat_deg": 123.0}, "anchor"),
])
def test_bad_parameters_raise_synth_error_naming_the_parameter(kwargs: dict, name: str) -> None:
    with pytest.raises(SynthError, match=rf"synth parameter {name}=.*: (use|give)"):
        SynthConfig(**kwargs)


def test_load_scene_refuses_a_folder_without_scene_json(tmp_path: Path) -> None:
    with pytest.raises(SynthError, match="scene.json is missing"):
        load_scene(tmp_path)


def test_route_follows_a_trajectory_file(tmp_path: Path) -> None:
    t = np.linspace(0.0, 60.0, 601)
    heading = 0.4 + 0.6 * np.sin(t / 20.0)
    xy = np.cumsum(np.stack([np.cos(heading), np.sin(heading)], axis=1) * 0.75, axis=0)  # 7.5 m/s at 10 Hz
    path = tmp_path / "gt.txt"
    np.savetxt(path, np.column_stack([t, xy, np.zeros_like(t), np.zeros((len(t), 3)), np.ones_like(t)]))
    cfg = SynthConfig(frames=300, sessions=1, trajectory=str(path))
    built = synth_scene.build_scene(cfg)
    route = built.route
    s = np.arange(0.0, route.length_m - 2 * synth_scene.ROUTE_MARGIN_M, 5.0)
    pts, _, _ = route.frame_at(s + synth_scene.ROUTE_MARGIN_M, np.zeros_like(s))
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    ref = np.stack([np.interp(s, arc, xy[:, 0]), np.interp(s, arc, xy[:, 1])], axis=1)
    # Same shape up to a rigid motion: compare pairwise distances.
    d_route = np.linalg.norm(pts[:, None] - pts[None], axis=2)
    d_ref = np.linalg.norm(ref[:, None] - ref[None], axis=2)
    assert np.abs(d_route - d_ref).max() < 0.03 * route.length_m
    assert built.sessions[0].num_frames > 200


def test_reader_reads_every_generated_session(scene_dir: Path, scene) -> None:
    fourseasons = pytest.importorskip("cyberloc_ros.datasets.fourseasons")
    for plan in scene.sessions:
        rec = fourseasons.read_recording(_rec(scene_dir, plan), scene_dir / "calibration")
        assert rec.rig == rig()
        assert np.array_equal(rec.frame_ns, plan.frame_ns)
        assert np.array_equal(rec.ground_truth.frame_ns, plan.frame_ns[plan.keyframes])
        assert np.array_equal(rec.vio.frame_ns, plan.frame_ns[plan.vio_frames])
        assert len(rec.gnss_fixes) == len(plan.keyframes) and rec.nmea_skipped_lines == 0
        np.testing.assert_allclose(rec.map_from_world(scene.anchor), plan.enu_from_world, atol=1e-8)
        truth = true_poses(scene, plan.name)
        for ns, pose in zip(rec.ground_truth.frame_ns, rec.ground_truth.world_from_cam0):
            assert np.abs((plan.enu_from_world @ pose)[:3, 3] - truth[int(ns)][:3, 3]).max() < 1e-6
        ant = antenna_enu(plan, plan.keyframes)
        fixes = np.stack([(scene.anchor.map_from_ecef @ np.r_[f.ecef, 1.0])[:3] for f in rec.gnss_fixes])
        assert np.linalg.norm(fixes - ant, axis=1).max() < 0.18
        img = rec.load_image("cam1", rec.frame_ns[-1])
        assert img.shape == (400, 800)
