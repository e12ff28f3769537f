"""The node graph next to a hostile publisher: another process of the same ROS domain floods the graph's
own topics with malformed messages (cyberloc_ros.nodes.rogue), and the run localizes exactly as without it.

The rogue's stamps are far in the past or future, repeated, or those of the frames in flight (learnt from
/cam0/camera_info): every message is dropped by the node that receives it and counted on /diagnostics, so
`--rate 0` writes byte-identical poses, no frame of the rogue is counted, and memory stays bounded.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from cyberloc_ros.nodes.common import topic_key
from cyberloc_ros.nodes.rogue import ROGUE_TOPICS

pytestmark = pytest.mark.ros

# Extra memory the graph may take with the rogue (MiB): its large messages sit in the DDS reader histories
# (image_qos_depth / table_qos_depth deep) until taken; measured about +160 MiB in total on the tiny scene.
RSS_MARGIN_TOTAL_MB = 450.0
RSS_MARGIN_PROCESS_MB = 250.0


def _localize(maps: list[Path], bag: Path, out: Path, domain: int) -> list[str]:
    return [sys.executable, "-m", "cyberloc_ros.cli", "localize", "--maps", *map(str, maps), "--bag", str(bag),
            "--out", str(out), "--rate", "0", "--every", "2", "--domain-id", str(domain)]


def _wait_for_line(log: Path, text: str, proc: subprocess.Popen, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if log.is_file() and text in log.read_text(errors="replace"):
            return
        if proc.poll() is not None:
            pytest.fail(f"localize exited ({proc.returncode}) before {text!r}: {log.read_text()[-2000:]}")
        time.sleep(0.2)
    pytest.fail(f"no {text!r} after {timeout_s} s: {log.read_text()[-2000:]}")


def _stop(proc: subprocess.Popen | None) -> None:
    if proc is not None and proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)


def test_a_rogue_flooding_every_topic_with_malformed_messages_changes_no_pose_and_is_counted(
        synthetic_tiny: dict[str, Any], tiny_maps: dict[str, Path], tmp_path: Path) -> None:
    domain = int(os.environ["ROS_DOMAIN_ID"])  # the test session's own domain: the rogue joins the graph's
    bag, maps = synthetic_tiny["bags"][synthetic_tiny["query"]], list(tiny_maps.values())
    env = dict(os.environ)
    base = tmp_path / "without_rogue"
    done = subprocess.run(_localize(maps, bag, base, domain), capture_output=True, text=True, timeout=600, env=env)
    assert done.returncode == 0, done.stdout + done.stderr

    run, log = tmp_path / "with_rogue", tmp_path / "with_rogue.log"
    rogue = None
    with log.open("w") as f:
        graph = subprocess.Popen(_localize(maps, bag, run, domain), stdout=f, stderr=subprocess.STDOUT, env=env)
        try:
            _wait_for_line(log, "graph ready", graph, 300)
            # 2 rounds a second, one message per topic each: a node busy for up to 5 s (10 images) still takes
            # its own messages before the rogue's push them out of a KEEP_LAST 10 history
            rogue = subprocess.Popen([sys.executable, "-m", "cyberloc_ros.nodes.rogue", "--duration", "600",
                                      "--rate", "2", "--match-stamps", "--summary", str(tmp_path / "rogue.json")],
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
            code = graph.wait(600)
        finally:
            _stop(graph)
            _stop(rogue)
    assert code == 0, log.read_text()[-3000:]
    assert rogue is not None and rogue.returncode == 0, rogue.stdout.read() if rogue and rogue.stdout else ""
    sent = json.loads((tmp_path / "rogue.json").read_text())
    assert sent["messages"] >= 15 * len(ROGUE_TOPICS) and sent["matched_stamps_seen"] > 0, sent

    # Nothing the rogue sent reached a pose: the same poses, byte for byte, and the same frames.
    assert (run / "poses.tum").read_bytes() == (base / "poses.tum").read_bytes()
    before, after = (json.loads((d / "report.json").read_text()) for d in (base, run))
    for key in ("frames_published", "frames_received", "frames_localized", "frames_failed"):
        assert after[key] == before[key], key
    assert after["frames_lost"] == 0 and after["frames_rejected"] == 0  # no rogue image counted as a frame
    assert after["images_rejected_unpaired"] > 0

    # Every node counted what it dropped, under the topic it came on; every flooded topic was refused somewhere.
    counters = after["diagnostics"]
    nodes = [f"cyberloc_{n}" for n in ("retrieval", "matcher", "pnp", "consensus", "refiner")]
    assert all(int(counters[n].get("rejected_messages", 0)) > 0 for n in nodes), {n: counters[n] for n in nodes}
    refused = {k for values in counters.values() for k, v in values.items() if k.startswith("rejected_") and int(v)}
    missing = [t for t in ROGUE_TOPICS if not any(k.startswith(f"rejected_{topic_key(t)}_") for k in refused)]
    assert not missing, missing
    assert not any(int(v) for n in nodes for k, v in counters[n].items() if k.startswith("errors_stamp"))

    # Memory stays bounded: the rogue's large messages cost DDS buffers, not a growing heap.
    rss0, rss1 = before["peak_rss_mb"], after["peak_rss_mb"]
    assert rss1["total"] <= rss0["total"] + RSS_MARGIN_TOTAL_MB, (rss0, rss1)
    for name in ("retrieval", "matcher", "pnp", "consensus", "refiner"):
        assert rss1[name] <= rss0[name] + RSS_MARGIN_PROCESS_MB, (name, rss0, rss1)
