"""Readiness before the replay: every subscriber in the graph, and every node's publishers matched to them.

Discovery by the orchestrator's own node does not mean the publishing node has matched the
subscription yet, and a RELIABLE VOLATILE message published before that match is lost (the first
frames of a run): each node reports what its publishers matched on /diagnostics
(``matched:<topic>``, read into the run's :class:`~cyberloc_ros.ledger.FrameLedger`), and the run
waits on both.
"""
from __future__ import annotations

import sys
import time
from typing import Any, Mapping, Sequence

from cyberloc_ros.tables import (
    CANDIDATES,
    CANDIDATE_INLIERS,
    CORRESPONDENCES,
    FEATURES,
    FRAME_DONE,
    IMAGE0,
    IMAGE1,
    KEYFRAMES,
    KEYFRAME_CANDIDATES,
    KEYFRAME_INLIERS,
    ODOMETRY,
    POSE,
    RETRIEVAL,
    SELECTED,
    SELECTED_INLIERS,
    TRACKS,
)

__all__ = ["READY_SUBSCRIPTIONS", "READY_SUBSCRIPTIONS_TRACKING", "unmatched_publishers", "wait_ready"]

# Topic -> subscribers that must exist before replay starts (the collector adds one on images).
READY_SUBSCRIPTIONS: dict[str, int] = {
    IMAGE0: 2, IMAGE1: 1, FEATURES: 1, RETRIEVAL: 1,
    CORRESPONDENCES: 1, CANDIDATES: 1, CANDIDATE_INLIERS: 1,
    SELECTED: 1, SELECTED_INLIERS: 1, TRACKS: 2, ODOMETRY: 1,
    POSE: 1, FRAME_DONE: 1,
}
# Tracking mode: the pnp node takes both images too, and retrieval + matcher take its keyframe requests.
READY_SUBSCRIPTIONS_TRACKING: dict[str, int] = READY_SUBSCRIPTIONS | {
    IMAGE0: 3, IMAGE1: 2, ODOMETRY: 2, KEYFRAMES: 2,
    KEYFRAME_CANDIDATES: 1, KEYFRAME_INLIERS: 1}


def unmatched_publishers(ledger: Any, nodes: Sequence[str], ready: Mapping[str, int]) -> dict[str, Any]:
    """Per node: the topics of `ready` its publishers have not matched enough subscriptions of yet
    (``"no /diagnostics yet"`` for a node not heard from); {} when every publisher is matched."""
    out: dict[str, Any] = {}
    for n in nodes:
        m = ledger.node_matched.get(n)
        if m is None:
            out[n] = "no /diagnostics yet"
            continue
        short = {t: c for t, c in m.items() if t in ready and c < ready[t]}
        if short:
            out[n] = short
    return out


def wait_ready(node: Any, graph: Any, timeout_s: float, ready: Mapping[str, int] | None = None, *,
               ledger: Any = None, nodes: Sequence[str] = (), match_timeout_s: float = 20.0) -> dict[str, int]:
    """Wait until every topic of `ready` has its subscribers (counted by `node`, an rclpy node) and then,
    with a `ledger`, until each of `nodes` reports that its own publishers have matched them; `graph` (a
    ProcessGraph or None) is supervised meanwhile. TimeoutError after `timeout_s` without the subscribers;
    a node that does not report its matches within `match_timeout_s` only gets a warning (the run goes on).
    Returns the subscriber count of each topic."""
    ready = READY_SUBSCRIPTIONS if ready is None else ready
    deadline = time.monotonic() + timeout_s
    while True:
        counts = {t: node.count_subscribers(t) for t in ready}
        missing = {t: c for t, c in counts.items() if c < ready[t]}
        if not missing:
            break
        if graph is not None:
            graph.supervise()
        if time.monotonic() > deadline:
            raise TimeoutError(f"graph not ready after {timeout_s:.0f} s; topics without subscribers: {missing}")
        time.sleep(0.2)
    if ledger is None or not nodes:
        return counts
    match_deadline = min(deadline, time.monotonic() + match_timeout_s)
    while (short := unmatched_publishers(ledger, nodes, ready)):
        if graph is not None:
            graph.supervise()
        if time.monotonic() > match_deadline:
            print(f"warning: publishers not matched after {match_timeout_s:.0f} s ({short}); replaying anyway, "
                  "the first frames may be lost", file=sys.stderr, flush=True)
            break
        time.sleep(0.1)
    return counts
