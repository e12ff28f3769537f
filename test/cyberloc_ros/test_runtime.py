"""The localization runtime without a graph: the run's ROS domain, node parameters, readiness counts, banner,
progress line."""
from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cyberloc_ros.recording import RECORDED_TOPICS
from cyberloc_ros.runtime import (
    ISOLATED_DOMAINS,
    READY_SUBSCRIPTIONS_TRACKING,
    DomainError,
    LocalizeConfig,
    choose_domain,
    format_start_banner,
    node_params,
    ready_subscriptions,
    reserve_private_domain,
)


def test_the_domain_is_the_flag_else_ros_domain_id_else_zero_as_for_every_ros_node() -> None:
    assert (choose_domain(7, environ={"ROS_DOMAIN_ID": "3"}).domain_id, choose_domain(7).source) == (7, "--domain-id")
    env = choose_domain(None, environ={"ROS_DOMAIN_ID": " 3 "})
    assert (env.domain_id, env.source, env.isolated) == (3, "$ROS_DOMAIN_ID", False)
    default = choose_domain(None, environ={})
    assert (default.domain_id, default.source) == (0, "default")
    assert choose_domain(None, environ={"ROS_DOMAIN_ID": ""}).domain_id == 0


@pytest.mark.parametrize(("requested", "environ", "named"), [
    (233, {}, "--domain-id 233"), (-1, {}, "--domain-id -1"), (None, {"ROS_DOMAIN_ID": "abc"}, "'abc'"),
    (None, {"ROS_DOMAIN_ID": "500"}, "$ROS_DOMAIN_ID 500")])
def test_a_domain_that_is_not_one_is_refused_naming_it_and_the_range(requested: int | None, environ: dict[str, str],
                                                                     named: str) -> None:
    with pytest.raises(DomainError, match="0..232") as err:
        choose_domain(requested, environ=environ)
    assert named in str(err.value)


def test_isolated_and_a_given_domain_contradict_each_other(tmp_path: Path) -> None:
    with pytest.raises(DomainError, match="--isolated and --domain-id 5"):
        choose_domain(5, isolated=True, lock_dir=tmp_path)


def test_isolated_runs_get_distinct_private_domains_until_none_is_free_and_a_released_one_is_reused(
        tmp_path: Path) -> None:
    first = reserve_private_domain(lock_dir=tmp_path, domains=[210, 211])
    second = reserve_private_domain(lock_dir=tmp_path, domains=[210, 211])
    assert {first.domain_id, second.domain_id} == {210, 211} and first.isolated and second.isolated
    with pytest.raises(DomainError, match="every private domain 210..211 is held"):
        reserve_private_domain(lock_dir=tmp_path, domains=[210, 211])
    freed = first.domain_id
    first.release()
    with reserve_private_domain(lock_dir=tmp_path, domains=[210, 211]) as again:
        assert again.domain_id == freed
    second.release()
    default = choose_domain(None, isolated=True, lock_dir=tmp_path)
    assert default.domain_id in ISOLATED_DOMAINS and not 100 <= default.domain_id <= 199  # the test sessions'
    default.release()


def test_a_private_domain_held_by_another_process_is_not_handed_out_and_is_freed_when_it_exits(
        tmp_path: Path) -> None:
    holder = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import sys
        from pathlib import Path
        from cyberloc_ros.runtime import reserve_private_domain
        d = reserve_private_domain(lock_dir=Path({str(tmp_path)!r}), domains=[220])
        print(d.domain_id, flush=True)
        sys.stdin.readline()
    """)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "220"
        with pytest.raises(DomainError):
            reserve_private_domain(lock_dir=tmp_path, domains=[220])
    finally:
        holder.communicate("\n", timeout=30)
    with reserve_private_domain(lock_dir=tmp_path, domains=[220]) as mine:  # the kernel dropped its lock
        assert mine.domain_id == 220


def _config(tmp_path: Path, **kw: object) -> LocalizeConfig:
    return LocalizeConfig(maps=(tmp_path / "m0", tmp_path / "m1"), bag=tmp_path / "q", out=tmp_path / "run", **kw)


def test_node_parameters_follow_the_config_and_extra_parameters_override_them(tmp_path: Path) -> None:
    p = node_params(_config(tmp_path, rate=1.0, stall_timeout_s=10.0))
    assert p["/**"]["maps"] == [str((tmp_path / "m0").resolve()), str((tmp_path / "m1").resolve())]
    assert p["/**"]["tracking"] is True and p["/**"]["keyframe_interval_s"] == 1.0
    assert p["/cyberloc_matcher"] == {"keyframe_stereo": False}  # auto at a real rate: cam0 keyframes
    policy = {"keyframe_distance_m": 8.0, "keyframe_rotation_deg": 10.0, "keyframe_min_track_fraction": 0.0}
    assert p["/cyberloc_pnp"] == {"keyframe_wait": False, "keyframe_timeout_s": 5.0, **policy}
    extra = node_params(_config(tmp_path, node_parameters={"/cyberloc_pnp": {"keyframe_wait": True, "x": 2},
                                                           "/cyberloc_new": {"y": 1}}))
    assert extra["/cyberloc_pnp"] == {"keyframe_wait": True, "keyframe_timeout_s": 15.0, "x": 2, **policy}
    assert extra["/cyberloc_new"] == {"y": 1}
    untracked = node_params(_config(tmp_path, tracking=False))
    assert untracked["/**"].get("keyframe_interval_s") is None
    assert "keyframe_distance_m" not in untracked["/cyberloc_pnp"]


def test_the_recorder_adds_its_subscriptions_to_what_the_replay_waits_for(tmp_path: Path) -> None:
    bare = ready_subscriptions(_config(tmp_path, record=False))
    assert bare == READY_SUBSCRIPTIONS_TRACKING
    recorded = ready_subscriptions(_config(tmp_path))
    for t in RECORDED_TOPICS:
        assert recorded[t.name] == bare.get(t.name, 0) + 1, t.name
    assert recorded["/cam0/image_rect"] == bare["/cam0/image_rect"]
    assert ready_subscriptions(_config(tmp_path, record_images=True))["/cam0/image_rect"] == \
        bare["/cam0/image_rect"] + 1
    assert _config(tmp_path).recording == tmp_path / "run" / "recording"
    assert _config(tmp_path, record_path=tmp_path / "r").recording == tmp_path / "r"
    assert _config(tmp_path, record=False).recording is None


def test_the_start_banner_names_the_domain_every_output_topic_with_its_qos_and_how_to_subscribe(
        tmp_path: Path) -> None:
    env = {"FASTRTPS_DEFAULT_PROFILES_FILE": "/x/shm.xml"}
    text = format_start_banner(choose_domain(None, environ={}), recording=tmp_path / "rec", environ=env)
    assert text.splitlines()[0] == "ROS domain 0 ($ROS_DOMAIN_ID is unset: the ROS 2 default)"
    for t in RECORDED_TOPICS:
        line = next(ln for ln in text.splitlines() if ln.split() and ln.split()[0] == t.name)
        assert t.msgtype in line and f"RELIABLE, VOLATILE, KEEP_LAST {t.depth}" in line
    assert ("subscribe: ROS_DOMAIN_ID=0 FASTRTPS_DEFAULT_PROFILES_FILE=/x/shm.xml ros2 topic echo /cyberloc/pose "
            "geometry_msgs/msg/PoseWithCovarianceStamped") in text
    assert f"Foxglove opens {tmp_path / 'rec' / 'rec.mcap'}" in text
    with reserve_private_domain(lock_dir=tmp_path, domains=[230]) as private:
        assert "ROS domain 230 (private (--isolated)" in format_start_banner(private, environ=env)
    network = format_start_banner(choose_domain(4, environ={}), environ={"CYBERLOC_NETWORK_DDS": "1"})
    assert "subscribe: ROS_DOMAIN_ID=4 ros2 topic echo" in network and "recording" not in network


def _progress(phase: str, finished: int, new_poses: tuple = (), rate: float | None = 2.0) -> Any:
    from cyberloc_ros.runtime import RunProgress

    return RunProgress(phase=phase, elapsed_s=float(finished), frames_received=finished, frames_finished=finished,
                       frames_localized=len(new_poses), poses_per_s=rate, new_poses=new_poses)


def test_the_progress_line_shows_frames_done_poses_per_second_and_the_latest_error_against_ground_truth() -> None:
    from cyberloc_ros.runtime import ProgressPrinter

    gt = {10: np.eye(4), 30: np.eye(4)}
    off = np.eye(4)
    off[:3, 3] = [0.03, 0.04, 0.0]  # 5 cm from the ground truth
    out: list[str] = []
    printer = ProgressPrinter(40, gt, write=out.append, tty=False, period_s=3600.0)
    printer(_progress("ready", 0, rate=None))
    printer(_progress("replaying", 5, ((10, off), (20, np.eye(4)))))  # 20 has no ground truth
    printer(_progress("replaying", 9))  # within the period: not printed
    printer(_progress("done", 12, ((30, np.eye(4)),), rate=9.5))
    assert len(out) == 3 and all(line.endswith("\n") for line in out)
    assert "frames 0/40 done, 0 posed, - poses/s  latest error -" in out[0]
    assert "frames 5/40 done, 2 posed, 2.0 poses/s  latest error 5.0 cm" in out[1]
    assert "done" in out[2] and "9.5 poses/s  latest error 0.0 cm" in out[2]
    assert printer.errors_m == pytest.approx({10: 0.05, 30: 0.0})
    tty: list[str] = []
    blind = ProgressPrinter(write=tty.append, tty=True)  # no ground truth: no error column
    blind(_progress("replaying", 3))
    blind(_progress("replaying", 4))
    blind(_progress("done", 4))
    assert len(tty) == 3 and tty[0].startswith("\r") and not tty[0].endswith("\n") and tty[-1].endswith("\n")
    assert "latest error" not in "".join(tty) and "frames 4 done" in tty[1]


def test_localize_refuses_contradicting_flags_before_it_touches_anything(tmp_path: Path,
                                                                          capsys: pytest.CaptureFixture[str]) -> None:
    from cyberloc_ros.cli import main

    base = ["localize", "--maps", str(tmp_path / "m"), "--bag", str(tmp_path / "q"), "--out", str(tmp_path / "run")]
    assert main([*base, "--isolated", "--domain-id", "3"]) == 2
    assert "--isolated and --domain-id 3 contradict each other" in capsys.readouterr().err
    assert main([*base, "--no-record", "--record-images"]) == 2
    assert "--no-record contradicts" in capsys.readouterr().err
    assert main([*base, "--domain-id", "300"]) == 2
    assert "--domain-id 300 is not a ROS domain" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()
