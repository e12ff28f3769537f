"""Readiness before the replay: each node reports what its own publishers matched, and the run waits on it."""
from __future__ import annotations

from typing import Any, Callable

import pytest

from cyberloc_ros.ledger import FrameLedger

pytestmark = pytest.mark.ros


def test_diagnostics_report_each_publishers_matched_subscriptions_and_the_collector_keeps_them(
        ros_context: Any, executor: Any, spin: Callable[..., bool]) -> None:
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Header

    from cyberloc_ros.nodes.collector import CollectorNode
    from cyberloc_ros.nodes.common import Diagnostics

    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    node = Node("cyberloc_probe", context=ros_context)
    node.create_publisher(Header, "/cyberloc/probe", qos)
    diag = Diagnostics(node, period_s=0.0)
    assert diag.matched() == {"matched:/cyberloc/probe": "0"}  # nobody subscribes yet; /diagnostics not listed
    listener = Node("cyberloc_listener", context=ros_context)
    listener.create_subscription(Header, "/cyberloc/probe", lambda m: None, qos)
    ledger = FrameLedger()
    collector = CollectorNode(ledger, context=ros_context)
    for n in (node, listener, collector):
        executor.add_node(n)
    assert spin(executor, lambda: diag.matched()["matched:/cyberloc/probe"] == "1", 10.0)

    def published() -> bool:
        diag.publish()
        return ledger.node_matched.get("cyberloc_probe") == {"/cyberloc/probe": 1}

    assert spin(executor, published, 10.0)
    assert "matched:/cyberloc/probe" not in ledger.node_counters["cyberloc_probe"]  # not a counter


def test_diagnostics_report_each_subscriptions_matched_publishers_for_a_restarted_node_to_be_waited_on(
        ros_context: Any, executor: Any, spin: Callable[..., bool]) -> None:
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Header

    from cyberloc_ros.nodes.collector import CollectorNode
    from cyberloc_ros.nodes.common import Diagnostics

    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    node = Node("cyberloc_probe", context=ros_context)
    node.create_subscription(Header, "/cyberloc/probe_in", lambda m: None, qos)
    diag = Diagnostics(node, period_s=0.0)
    assert diag.matched() == {"subscribed:/cyberloc/probe_in": "0"}  # its input has no publisher yet
    source = Node("cyberloc_source", context=ros_context)
    source.create_publisher(Header, "/cyberloc/probe_in", qos)
    ledger = FrameLedger()
    collector = CollectorNode(ledger, context=ros_context)
    for n in (node, source, collector):
        executor.add_node(n)
    assert spin(executor, lambda: diag.matched()["subscribed:/cyberloc/probe_in"] == "1", 10.0)

    def published() -> bool:
        diag.publish()
        return ledger.node_subscribed.get("cyberloc_probe") == {"/cyberloc/probe_in": 1}

    assert spin(executor, published, 10.0)
    assert not any(k.startswith("subscribed:") for k in ledger.node_counters["cyberloc_probe"])
    assert ledger.node_matched["cyberloc_probe"] == {}


def test_the_run_waits_for_every_node_to_report_its_publishers_matched() -> None:
    from cyberloc_ros.runtime import unmatched_publishers, wait_ready

    ready = {"/cyberloc/selected": 1, "/cyberloc/tracks": 2}
    ledger = FrameLedger()
    nodes = ["cyberloc_pnp", "cyberloc_consensus"]
    assert unmatched_publishers(ledger, nodes, ready) == {"cyberloc_pnp": "no /diagnostics yet",
                                               "cyberloc_consensus": "no /diagnostics yet"}
    ledger.node_matched["cyberloc_pnp"] = {"/cyberloc/tracks": 1, "/cyberloc/candidates": 0}  # not in `ready`
    ledger.node_matched["cyberloc_consensus"] = {"/cyberloc/selected": 1}
    assert unmatched_publishers(ledger, nodes, ready) == {"cyberloc_pnp": {"/cyberloc/tracks": 1}}
    ledger.node_matched["cyberloc_pnp"]["/cyberloc/tracks"] = 2
    assert unmatched_publishers(ledger, nodes, ready) == {}

    class Discovered:  # the collector's view: every subscriber already in the graph
        def count_subscribers(self, topic: str) -> int:
            return ready[topic]

    assert wait_ready(Discovered(), None, 5.0, ready, ledger=ledger, nodes=nodes) == ready
    # A node that never reports only delays the run by the match timeout (then it goes on, with a warning).
    del ledger.node_matched["cyberloc_consensus"]
    assert wait_ready(Discovered(), None, 5.0, ready, ledger=ledger, nodes=nodes, match_timeout_s=0.3) == ready
