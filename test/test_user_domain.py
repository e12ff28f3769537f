"""A user's own rclpy node in the run's ROS domain receives every pose; the run's recording holds the same poses.

`cyberloc localize` runs in a subprocess in this test session's domain (test/conftest.py picks it, so
parallel sessions never meet), and a separate rclpy process subscribes `/cyberloc/pose` as a user's
stack would (RELIABLE), without launch. The library entry point is checked with its progress reports.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cyberloc_ros.evaluation import read_tum

pytestmark = pytest.mark.ros

# The user's side: nothing of cyberloc but the host-local DDS profile every process on this host uses.
_SUBSCRIBER = textwrap.dedent("""
    import json, sys, time
    from pathlib import Path
    from cyberloc_ros.dds import ensure_host_local_dds
    ensure_host_local_dds()
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from geometry_msgs.msg import PoseWithCovarianceStamped

    ctx = Context(); rclpy.init(context=ctx)  # the domain of $ROS_DOMAIN_ID, as any ROS 2 node
    node = rclpy.create_node("user_subscriber", context=ctx)
    got = []
    def on_pose(m):
        p = m.pose.pose.position
        got.append({"stamp_ns": m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec,
                    "frame_id": m.header.frame_id, "xyz": [p.x, p.y, p.z], "covariance": list(m.pose.covariance)})
    node.create_subscription(PoseWithCovarianceStamped, "/cyberloc/pose", on_pose,
                             QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE))
    ex = SingleThreadedExecutor(context=ctx); ex.add_node(node)
    print("subscribed", flush=True)
    stop, out = Path(sys.argv[1]), Path(sys.argv[2])
    deadline = time.monotonic() + 900
    while not stop.exists() and time.monotonic() < deadline:
        ex.spin_once(timeout_sec=0.05)
    for _ in range(40):  # what is still in flight
        ex.spin_once(timeout_sec=0.05)
    out.write_text(json.dumps(got))
    ex.shutdown(); node.destroy_node(); rclpy.try_shutdown(context=ctx)
""")


@pytest.fixture(scope="module")
def user_domain_run(synthetic_tiny: dict[str, Any], tiny_maps: dict[str, Path],
                    tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """One multi-process run of the tiny query in the session's domain, with a user's subscriber listening."""
    root = tmp_path_factory.mktemp("user_domain")
    domain = int(os.environ["ROS_DOMAIN_ID"])
    bag = synthetic_tiny["bags"][synthetic_tiny["query"]]
    run = root / "run"
    env = dict(os.environ)
    sub = subprocess.Popen([sys.executable, "-c", _SUBSCRIBER, str(root / "stop"), str(root / "received.json")],
                           env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert sub.stdout is not None and sub.stdout.readline().strip() == "subscribed"
        out = subprocess.run([sys.executable, "-m", "cyberloc_ros.cli", "localize", "--maps",
                              *map(str, tiny_maps.values()), "--bag", str(bag), "--out", str(run),
                              "--domain-id", str(domain)], capture_output=True, text=True, timeout=600, env=env)
    finally:
        (root / "stop").touch()
        _, err = sub.communicate(timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr
    assert sub.returncode == 0, err
    return {"domain": domain, "bag": bag, "run": run, "stdout": out.stdout,
            "received": json.loads((root / "received.json").read_text()),
            "report": json.loads((run / "report.json").read_text())}


def test_a_subscriber_in_the_users_domain_receives_every_localized_frame_in_stamp_order(
        user_domain_run: dict[str, Any]) -> None:
    r = user_domain_run
    assert f"ROS domain {r['domain']} (from --domain-id)" in r["stdout"]
    assert "subscribe: ROS_DOMAIN_ID=" + str(r["domain"]) in r["stdout"]
    assert r["report"]["domain"] == {"id": r["domain"], "source": "--domain-id"}
    localized = [f["stamp_ns"] for f in r["report"]["frames"] if f["status"] == "localized"]
    assert len(localized) == r["report"]["frames_localized"] >= r["report"]["frames_received"] - 1 > 20
    stamps = [m["stamp_ns"] for m in r["received"]]
    assert stamps == sorted(localized)  # every localized frame, once, in stamp order
    tum = read_tum(r["run"] / "poses.tum")
    for m in r["received"]:
        assert m["frame_id"] == "map"
        np.testing.assert_allclose(m["xyz"], tum[m["stamp_ns"]][:3, 3], atol=1e-6)
        cov = np.asarray(m["covariance"], np.float64).reshape(6, 6)
        assert np.all(np.isfinite(cov))
        np.testing.assert_allclose(cov, cov.T, atol=1e-12)
        assert np.linalg.eigvalsh(cov).min() > 0, m["stamp_ns"]


def _last_path_length(recording: Path) -> int:
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    with Reader(recording) as reader:
        conns = [c for c in reader.connections if c.topic == "/cyberloc/path"]
        last = None
        for conn, _, raw in reader.messages(connections=conns):
            last = ts.deserialize_cdr(raw, conn.msgtype)
    return len(last.poses) if last is not None else 0


def test_the_runs_recording_holds_what_the_user_received_and_the_ground_truth_and_evaluates_like_the_run(
        user_domain_run: dict[str, Any]) -> None:
    from cyberloc_ros.bagio import bag_summary
    from cyberloc_ros.recording import read_recording

    r = user_domain_run
    recording = r["run"] / "recording"
    rec = read_recording(recording)
    assert sorted(rec.map_from_body) == [m["stamp_ns"] for m in r["received"]]
    for m in r["received"]:
        np.testing.assert_allclose(rec.map_from_body[m["stamp_ns"]][:3, 3], m["xyz"], atol=1e-12)
    gt_count = next(t.count for t in bag_summary(r["bag"]).topics if t.name == "/ground_truth/pose")
    assert len(rec.ground_truth) == gt_count == r["report"]["recording"]["ground_truth_copied"] > 0
    assert set(rec.finished) | set(rec.map_from_body) == {f["stamp_ns"] for f in r["report"]["frames"]}
    counts = {t.name: t.count for t in bag_summary(recording).topics}
    assert counts["/cyberloc/odometry"] == len(r["received"])
    # The path once a second of drive time, and its newest message last: it holds every pose the user received.
    stamps = [m["stamp_ns"] for m in r["received"]]
    assert 1 <= counts["/cyberloc/path"] <= 2 + (max(stamps) - min(stamps)) // 1_000_000_000 < len(stamps)
    assert _last_path_length(recording) == len(stamps)
    assert counts["/diagnostics"] > 0 and "/cam0/image_rect" not in counts  # images only with --record-images
    for target in (r["run"], recording):
        out = subprocess.run([sys.executable, "-m", "cyberloc_ros.cli", "evaluate", str(target), "--ground-truth",
                              str(r["bag"])], capture_output=True, text=True, timeout=300, env=dict(os.environ))
        assert out.returncode == 0, out.stdout + out.stderr
    from_run = json.loads((r["run"] / "evaluation.json").read_text())["methods"]["final"]
    from_recording = json.loads((r["run"] / "recording_evaluation" / "evaluation.json").read_text())["methods"]["final"]
    assert from_recording["recall"] == from_run["recall"] and from_recording["frames"] == from_run["frames"]


def test_run_localization_reports_progress_while_the_graph_runs(synthetic_tiny: dict[str, Any],
                                                               tiny_maps: dict[str, Path], tmp_path: Path) -> None:
    from cyberloc_ros.runtime import LocalizeConfig, RunProgress, run_localization

    bag = synthetic_tiny["bags"][synthetic_tiny["query"]]
    events: list[RunProgress] = []
    lines: list[str] = []
    result = run_localization(LocalizeConfig(maps=tuple(tiny_maps.values()), bag=bag, out=tmp_path / "run", every=2,
                                             single_process=True, isolated=True, progress_period_s=0.2),
                              progress=events.append, echo=lines.append)
    assert result.exit_code == 0 and result.report["domain"]["source"] == "--isolated"
    assert lines[0].startswith(f"ROS domain {result.report['domain_id']} (private (--isolated)")
    assert events[0].phase == "ready" and events[-1].phase == "done" and len(events) >= 3
    finished = [e.frames_finished for e in events]
    assert finished == sorted(finished) and finished[-1] == result.report["frames_localized"] + \
        result.report["frames_failed"]
    posed = [s for e in events for s, _ in e.new_poses]
    assert len(posed) == len(set(posed))  # each pose reported once
    assert sorted(posed) == sorted(read_tum(tmp_path / "run" / "poses.tum"))
    assert events[-1].frames_localized == result.report["frames_localized"] == len(posed)
    assert (tmp_path / "run" / "recording" / "recording.mcap").is_file()


def test_a_recording_path_inside_the_query_bag_is_refused_and_the_bag_is_untouched(
        synthetic_tiny: dict[str, Any], tiny_maps: dict[str, Path], tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    from cyberloc_ros.cli import main

    bag = synthetic_tiny["bags"][synthetic_tiny["query"]]
    before = sorted((p.name, p.stat().st_size) for p in bag.iterdir())
    code = main(["localize", "--maps", *map(str, tiny_maps.values()), "--bag", str(bag), "--out", str(tmp_path / "run"),
                 "--isolated", "--record", str(bag)])
    assert code == 2
    assert f"recording {bag} would overwrite the input {bag}" in capsys.readouterr().err
    assert sorted((p.name, p.stat().st_size) for p in bag.iterdir()) == before
    assert not (tmp_path / "run").exists()
