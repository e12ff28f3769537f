"""Process supervision: crashed nodes are restarted per the policy, the rest keep running, stop is clean."""
from __future__ import annotations

import os
import time
from pathlib import Path

from cyberloc_ros.orchestrator import NodeProcess, ProcessGraph, RestartPolicy, write_params_file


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


def test_params_file_is_valid_ros_yaml(tmp_path: Path) -> None:
    import yaml

    p = write_params_file(tmp_path / "p.yaml", {"/**": {"maps": ["/a b/m1", 'q"2'], "use_sim_time": True,
                                                         "every": 2, "rate": 0.5}})
    data = yaml.safe_load(p.read_text())
    assert data == {"/**": {"ros__parameters": {"maps": ["/a b/m1", 'q"2'], "use_sim_time": True, "every": 2,
                                                  "rate": 0.5}}}
