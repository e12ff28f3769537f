"""Host-local DDS: the shipped shared-memory profile is the default and opens no UDP socket."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from cyberloc_ros.dds import NETWORK_OPT_OUT_ENV, PROFILE_ENV, default_profile_path, ensure_host_local_dds

# A child process that starts DDS the way every cyberloc entry point does, talks to itself, and
# reports the inet sockets it holds.
_PROBE = textwrap.dedent("""
    import json, os, sys, time
    from cyberloc_ros.dds import ensure_host_local_dds
    ensure_host_local_dds()
    import psutil, rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from std_msgs.msg import String
    ctx = Context(); rclpy.init(context=ctx)
    node = rclpy.create_node("udp_probe", context=ctx)
    got = []
    node.create_subscription(String, "/probe", lambda m: got.append(m.data), 10)
    pub = node.create_publisher(String, "/probe", 10)
    ex = SingleThreadedExecutor(context=ctx); ex.add_node(node)
    deadline = time.monotonic() + 10
    while not got and time.monotonic() < deadline:
        pub.publish(String(data="x")); ex.spin_once(timeout_sec=0.05)
    socks = [(c.type.name, c.laddr.ip, c.laddr.port) for c in psutil.Process().net_connections(kind="inet")]
    print(json.dumps({"received": bool(got), "sockets": socks, "profile": os.environ.get("FASTRTPS_DEFAULT_PROFILES_FILE")}))
    ex.shutdown(); node.destroy_node(); rclpy.try_shutdown(context=ctx)
""")


def _run_probe(env: dict[str, str]) -> dict:
    out = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def _clean_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in (PROFILE_ENV, NETWORK_OPT_OUT_ENV)}
    env.pop("ROS_AUTOMATIC_DISCOVERY_RANGE", None)
    return env


def test_default_profile_is_shipped_in_the_package_and_is_shm_only() -> None:
    text = default_profile_path().read_text()
    assert "<type>SHM</type>" in text
    assert "<useBuiltinTransports>false</useBuiltinTransports>" in text
    assert "<segment_size>16777216</segment_size>" in text
    assert "UDPv4" not in text


def test_profile_is_set_only_when_the_user_has_not_chosen_one() -> None:
    env: dict[str, str] = {}
    assert ensure_host_local_dds(env) == str(default_profile_path())
    assert env[PROFILE_ENV] == str(default_profile_path())
    own = {PROFILE_ENV: "/etc/my_profile.xml"}
    assert ensure_host_local_dds(own) == "/etc/my_profile.xml"
    opted_out: dict[str, str] = {NETWORK_OPT_OUT_ENV: "1"}
    assert ensure_host_local_dds(opted_out) is None and PROFILE_ENV not in opted_out


def test_localhost_discovery_range_is_dropped_because_it_reenables_udp() -> None:
    env = {"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    with pytest.warns(UserWarning, match="re-enables UDP"):
        ensure_host_local_dds(env)
    assert "ROS_AUTOMATIC_DISCOVERY_RANGE" not in env


@pytest.mark.ros
def test_default_dds_setup_opens_no_udp_socket() -> None:
    report = _run_probe(_clean_env())
    assert report["received"], "pub/sub over shared memory failed"
    assert report["profile"] == str(default_profile_path())
    assert [s for s in report["sockets"] if s[0] == "SOCK_DGRAM"] == []


@pytest.mark.ros
def test_network_opt_out_does_use_udp_so_the_socket_check_can_fail() -> None:
    env = _clean_env()
    env[NETWORK_OPT_OUT_ENV] = "1"
    report = _run_probe(env)
    assert report["received"]
    assert any(s[0] == "SOCK_DGRAM" for s in report["sockets"])


@pytest.mark.ros
def test_two_processes_talk_over_shared_memory(tmp_path: Path) -> None:
    sub_code = textwrap.dedent("""
        import sys, time
        from cyberloc_ros.dds import ensure_host_local_dds
        ensure_host_local_dds()
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from std_msgs.msg import String
        ctx = Context(); rclpy.init(context=ctx)
        node = rclpy.create_node("sub", context=ctx)
        got = []
        node.create_subscription(String, "/xproc", lambda m: got.append(m.data), 10)
        ex = SingleThreadedExecutor(context=ctx); ex.add_node(node)
        print("ready", flush=True)
        deadline = time.monotonic() + 20
        while not got and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.05)
        print("got", got[:1], flush=True)
        rclpy.try_shutdown(context=ctx)
    """)
    pub_code = textwrap.dedent("""
        import time
        from cyberloc_ros.dds import ensure_host_local_dds
        ensure_host_local_dds()
        import rclpy
        from rclpy.context import Context
        from std_msgs.msg import String
        ctx = Context(); rclpy.init(context=ctx)
        node = rclpy.create_node("pub", context=ctx)
        pub = node.create_publisher(String, "/xproc", 10)
        deadline = time.monotonic() + 20
        while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        for _ in range(20):
            pub.publish(String(data="hello")); time.sleep(0.05)
        rclpy.try_shutdown(context=ctx)
    """)
    env = _clean_env()
    sub = subprocess.Popen([sys.executable, "-c", sub_code], env=env, stdout=subprocess.PIPE, text=True)
    assert sub.stdout is not None and sub.stdout.readline().strip() == "ready"
    pub = subprocess.run([sys.executable, "-c", pub_code], env=env, timeout=60, capture_output=True, text=True)
    out, _ = sub.communicate(timeout=60)
    assert pub.returncode == 0, pub.stderr
    assert "got ['hello']" in out
