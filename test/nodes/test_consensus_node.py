"""ConsensusNode without launch: crafted candidate, inlier and track tables in, one selection per frame out."""
from __future__ import annotations

from typing import Any, Callable

import numpy as np
import pytest

pytestmark = pytest.mark.ros

rclpy = pytest.importorskip("rclpy")

from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import CameraInfo, PointCloud2  # noqa: E402
from std_msgs.msg import Header  # noqa: E402

from cyberloc_ros.camera import PinholeCamera  # noqa: E402
from cyberloc_ros.geometry import invert_transform, make_transform, transform_from_tq  # noqa: E402
from cyberloc_ros.localization import load_maps  # noqa: E402
from cyberloc_ros.nodes.consensus import ConsensusNode  # noqa: E402
from cyberloc_ros.records import Candidate, TwoViewMatches  # noqa: E402
from cyberloc_ros.tables import (  # noqa: E402
    CANDIDATE_DTYPE,
    CANDIDATE_INLIERS,
    CANDIDATES,
    FRAME_DONE,
    INFO0,
    INLIER_DTYPE,
    SELECTED,
    SELECTED_INLIERS,
    TRACK_DTYPE,
    TRACKS,
    candidates_to_tables,
    tracks_to_table,
)
from msg_bridges import (  # noqa: E402
    msg_stamp_ns,
    pinhole_to_camera_info,
    pointcloud2_to_structured,
    rclpy_types,
    structured_to_pointcloud2,
)

TIMEOUT_S = 20.0
RELIABLE = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
CAMERA = PinholeCamera(width=800, height=400, fx=500.0, fy=500.0, cx=400.0, cy=200.0)
S = 1_000_000_000
T0 = 100 * S
STEP = S // 10


class Harness:
    """Publishes candidates, inliers, tracks and cam0 info; records selections (in arrival order) and acks."""

    def __init__(self, ctx: Any) -> None:
        self.node = Node("consensus_harness", context=ctx)
        self.pubs = {t: self.node.create_publisher(PointCloud2, t, RELIABLE)
                     for t in (CANDIDATES, CANDIDATE_INLIERS, TRACKS)}
        self.pubs[INFO0] = self.node.create_publisher(CameraInfo, INFO0, RELIABLE)
        self.selected: list[tuple[int, np.ndarray]] = []
        self.inliers: dict[int, np.ndarray] = {}
        self.acks: list[int] = []
        self.node.create_subscription(PointCloud2, SELECTED, self._on_selected, RELIABLE)
        self.node.create_subscription(PointCloud2, SELECTED_INLIERS, self._on_inliers, RELIABLE)
        self.node.create_subscription(Header, FRAME_DONE, lambda h: self.acks.append(msg_stamp_ns(h)), RELIABLE)

    def _on_selected(self, msg: Any) -> None:
        self.selected.append((msg_stamp_ns(msg.header), np.array(pointcloud2_to_structured(msg))))

    def _on_inliers(self, msg: Any) -> None:
        self.inliers[msg_stamp_ns(msg.header)] = np.array(pointcloud2_to_structured(msg))

    def send(self, stamp: int, candidates: np.ndarray, inliers: np.ndarray, tracks: np.ndarray | None) -> None:
        self.pubs[CANDIDATES].publish(structured_to_pointcloud2(candidates, stamp, "cam0"))
        self.pubs[CANDIDATE_INLIERS].publish(structured_to_pointcloud2(inliers, stamp, "cam0"))
        if tracks is not None:
            self.pubs[TRACKS].publish(structured_to_pointcloud2(tracks, stamp, "cam0"))


@pytest.fixture(scope="module")
def map_ids_dirs(synthetic_tiny: dict[str, Any], tiny_maps: dict[str, Any]) -> tuple[list[str], list[str]]:
    refs = synthetic_tiny["references"]
    dirs = [str(tiny_maps[refs[0]]), str(tiny_maps[refs[-1]])]
    return [m.map_id for m in load_maps(dirs, verify_checksums=False)], dirs


def true_pose(k: int) -> np.ndarray:
    """world_from_cam0 of frame k: driving forward 0.75 m per frame, turning slightly."""
    a = np.radians(1.5 * k)
    r = np.array([[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]])
    return make_transform(r, [0.0, 0.0, 0.75 * k])


def project(world_from_cam: np.ndarray, points: np.ndarray) -> np.ndarray:
    cam_from_world = invert_transform(world_from_cam)
    return CAMERA.project(points @ cam_from_world[:3, :3].T + cam_from_world[:3, 3])


def candidate(map_id: str, pose: np.ndarray, inliers: int, points: np.ndarray) -> Candidate:
    return Candidate(map_id=map_id, world_from_cam0=pose, num_inliers=inliers,
                     uv_inliers=project(pose, points[:10]), points_in_world=points[:10])


def start(ros_context: Any, executor: Any, spin: Callable[..., bool], map_dirs: list[str],
          **params: Any) -> tuple[ConsensusNode, Harness]:
    overrides = [Parameter("maps", value=map_dirs), Parameter("verify_map_checksums", value=False),
                 *(Parameter(k, value=v) for k, v in params.items())]
    node = ConsensusNode(context=ros_context, parameter_overrides=overrides)
    harness = Harness(ros_context)
    executor.add_node(node)
    executor.add_node(harness.node)
    assert spin(executor, lambda: all(p.get_subscription_count() > 0 for p in harness.pubs.values())
                and (not params.get("frame_done") or harness.node.count_publishers(FRAME_DONE) > 0), TIMEOUT_S)
    harness.pubs[INFO0].publish(pinhole_to_camera_info(CAMERA, T0, "cam0", rclpy_types()))
    assert spin(executor, lambda: node._camera is not None, TIMEOUT_S)
    return node, harness


def test_the_consistent_map_wins_over_one_off_by_5_m_then_no_pose_then_a_reset(
        ros_context: Any, executor: Any, spin: Callable[..., bool], rng: np.random.Generator,
        map_ids_dirs: tuple[list[str], list[str]]) -> None:
    map_ids, map_dirs = map_ids_dirs
    node, harness = start(ros_context, executor, spin, map_dirs, window=10, lag=2, sync_timeout_s=0.3,
                          idle_flush_s=1.0, frame_done=True)
    points = np.stack([rng.uniform(-10, 10, 300), rng.uniform(-3, 3, 300), rng.uniform(12, 40, 300)], axis=1)
    stamps = [T0 + k * STEP for k in range(5)]
    for k, stamp in enumerate(stamps):
        # Map 1 is 5 m off sideways, alternating sides, and claims more inliers: greedy would pick it.
        bad = true_pose(k) @ make_transform(np.eye(3), [5.0 if k % 2 else -5.0, 0.0, 0.0])
        rows, inliers = candidates_to_tables([candidate(map_ids[0], true_pose(k), 60, points),
                                              candidate(map_ids[1], bad, 120, points)], map_ids)
        if k == 0:
            tracks = np.zeros(0, TRACK_DTYPE)
        else:
            uv_a, uv_b = project(true_pose(k - 1), points), project(true_pose(k), points)
            noise = rng.normal(0.0, 0.2, (2,) + uv_a.shape)
            tracks = tracks_to_table(TwoViewMatches(stamp_a_ns=stamps[k - 1], stamp_b_ns=stamp,
                                                    uv_a=uv_a + noise[0], uv_b=uv_b + noise[1]))
        harness.send(stamp, rows, inliers, tracks)
    empty = T0 + 5 * STEP  # a frame where no map produced a candidate
    harness.send(empty, np.zeros(0, CANDIDATE_DTYPE), np.zeros(0, INLIER_DTYPE), np.zeros(0, TRACK_DTYPE))
    back = 50 * S  # the input jumps back in time; its tracks never come
    rows, inliers = candidates_to_tables([candidate(map_ids[0], true_pose(0), 40, points),
                                          Candidate(map_id=map_ids[1], world_from_cam0=None, failure="PnP failed")],
                                         map_ids)
    harness.send(back, rows, inliers, None)
    assert spin(executor, lambda: len(harness.selected) == 7 and len(harness.acks) == 7, 2 * TIMEOUT_S), \
        [s for s, _ in harness.selected]

    assert [s for s, _ in harness.selected] == [*stamps, empty, back]  # every frame, in stamp order per run
    assert harness.acks == [*stamps, empty, back]
    for k, (stamp, row) in enumerate(harness.selected[:5]):
        assert row.shape == (1,) and row["map"][0] == 0 and row["num_inliers"][0] == 60
        pose = transform_from_tq([row["tx"][0], row["ty"][0], row["tz"][0]],
                                 [row["qx"][0], row["qy"][0], row["qz"][0], row["qw"][0]], normalize=True)
        np.testing.assert_allclose(pose, true_pose(k), atol=1e-9)
        assert row["score"][0] > 0
        np.testing.assert_allclose(harness.inliers[stamp]["x"], points[:10, 0])
    none_row = harness.selected[5][1]
    assert none_row["map"][0] == -1 and np.isnan(none_row["tx"][0]) and np.isnan(none_row["qw"][0])
    assert len(harness.inliers[empty]) == 0
    assert harness.selected[6][1]["map"][0] == 0
    assert node.window.num_resets == 1
    counts = node.diagnostics.counts
    assert counts["frames_without_tracks"] == 1 and counts["selected_ok"] == 6 and counts["selected_none"] == 1
    assert counts["errors"] == 0


def test_flush_decides_the_frames_still_waiting_for_look_ahead(
        ros_context: Any, executor: Any, spin: Callable[..., bool], rng: np.random.Generator,
        map_ids_dirs: tuple[list[str], list[str]]) -> None:
    map_ids, map_dirs = map_ids_dirs
    node, harness = start(ros_context, executor, spin, map_dirs, lag=3, idle_flush_s=0.0)
    points = np.stack([rng.uniform(-10, 10, 50), rng.uniform(-3, 3, 50), rng.uniform(12, 40, 50)], axis=1)
    for k in range(2):
        rows, inliers = candidates_to_tables([candidate(map_ids[0], true_pose(k), 30, points)], map_ids)
        harness.send(T0 + k * STEP, rows, inliers, np.zeros(0, TRACK_DTYPE))
    assert spin(executor, lambda: node.window.pending == 2, TIMEOUT_S)
    assert harness.selected == []  # lag 3: nothing decided yet
    node.flush()
    assert spin(executor, lambda: len(harness.selected) == 2, TIMEOUT_S)
    assert [s for s, _ in harness.selected] == [T0, T0 + STEP]
