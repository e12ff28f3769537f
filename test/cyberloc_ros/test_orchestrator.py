"""Process supervision: crashed nodes are restarted per the policy, the rest keep running, stop is clean."""
from __future__ import annotations

import os
import time
from pathlib import Path

from cyberloc_ros.orchestrator import NodeProcess, ProcessGraph, RestartPolicy, RestartWatch, write_params_file


def _proc(tmp_path: Path, name: str, module: str, argv: list[str]) -> NodeProcess:
    return NodeProcess(name=name, module=module, argv=argv, log_path=tmp_path / f"{name}.log", env=dict(os.environ))


def test_a_crashing_node_is_restarted_then_given_up_while_the_others_keep_running(tmp_path: Path) -> None:
    sleeper = _proc(tmp_path, "sleeper", "timeit", ["-n", "1", "-r", "1", "import time; time.sleep(60)"])
    crasher = _proc(tmp_path, "crasher", "this", [])  # prints the Zen of Python and exits at once
    graph = ProcessGraph([sleeper, crasher], RestartPolicy(max_restarts=2, backoff_s=0.0))
    graph.start()
    try:
        deadline = time.monotonic() + 30
        while not crasher.gave_up and time.monotonic() < deadline:
            graph.supervise()
            time.sleep(0.05)
        assert crasher.gave_up and crasher.restarts == 2
        assert [e["event"] for e in graph.events if e["node"] == "crasher"] == ["restarted", "restarted", "gave up"]
        assert sleeper.alive and sleeper.restarts == 0
        assert (tmp_path / "crasher.log").read_text().count("--- start") == 3
    finally:
        codes = graph.stop()
    assert not sleeper.alive and codes["sleeper"] is not None


def test_a_restarted_node_counts_as_back_once_its_new_process_reports_and_stays_ready_for_the_settle_time() -> None:
    watch = RestartWatch(settle_s=0.5)
    watch.restarted("cyberloc_pnp", "100")
    watch.restarted("cyberloc_matcher", None)  # died before it ever reported
    counters = {"cyberloc_pnp": {"pid": "100"}, "cyberloc_retrieval": {"pid": "7"}}
    assert watch.back(counters, now_s=0.0) == [] and watch.waiting == ("cyberloc_pnp", "cyberloc_matcher")
    counters["cyberloc_pnp"] = {"pid": "231"}
    counters["cyberloc_matcher"] = {"pid": "232"}
    not_matcher = lambda node: node != "cyberloc_matcher"  # noqa: E731  (its inputs are not matched yet)
    assert watch.back(counters, not_matcher, now_s=1.0) == []  # ready from now on: it settles first
    assert watch.back(counters, not_matcher, now_s=1.4) == []
    assert watch.back(counters, not_matcher, now_s=1.5) == ["cyberloc_pnp"]
    assert watch.back(counters, now_s=2.0) == []  # the matcher's inputs matched now
    assert watch.back(counters, lambda node: False, now_s=2.4) == []  # ... and unmatched again: settling restarts
    assert watch.back(counters, now_s=2.6) == [] and watch.back(counters, now_s=3.1) == ["cyberloc_matcher"]
    assert watch.back(counters, now_s=9.0) == [] and watch.waiting == ()


def test_params_file_is_valid_ros_yaml(tmp_path: Path) -> None:
    import yaml

    p = write_params_file(tmp_path / "p.yaml", {"/**": {"maps": ["/a b/m1", 'q"2'], "use_sim_time": True,
                                                         "every": 2, "rate": 0.5}})
    data = yaml.safe_load(p.read_text())
    assert data == {"/**": {"ros__parameters": {"maps": ["/a b/m1", 'q"2'], "use_sim_time": True, "every": 2,
                                                  "rate": 0.5}}}
