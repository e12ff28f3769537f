"""The runtime of a localization run: its ROS domain, readiness, resources, and the run itself.

``cyberloc localize`` and ``cyberloc demo`` parse their arguments and call :func:`run_localization`;
tests and benchmarks use the same public names. No ROS import at module level: rclpy is imported
when a run starts.
"""
from __future__ import annotations

from cyberloc_ros.runtime.domain import (
    DOMAIN_ENV,
    ISOLATED_DOMAINS,
    MAX_DOMAIN_ID,
    DomainChoice,
    DomainError,
    choose_domain,
    reserve_private_domain,
)
from cyberloc_ros.runtime.localize import (
    KEYFRAME_CAMERAS,
    OUTPUT_TOPICS,
    REPLAYED_TOPICS,
    LocalizeConfig,
    LocalizeError,
    LocalizeResult,
    RunProgress,
    format_start_banner,
    node_params,
    ready_subscriptions,
    run_localization,
)
from cyberloc_ros.runtime.progress import ProgressPrinter
from cyberloc_ros.runtime.readiness import (
    READY_SUBSCRIPTIONS,
    READY_SUBSCRIPTIONS_TRACKING,
    unmatched_publishers,
    wait_ready,
)
from cyberloc_ros.runtime.resources import MALLOC_MMAP_THRESHOLD, RssMonitor, node_environment

__all__ = [
    "DOMAIN_ENV",
    "ISOLATED_DOMAINS",
    "KEYFRAME_CAMERAS",
    "MALLOC_MMAP_THRESHOLD",
    "MAX_DOMAIN_ID",
    "OUTPUT_TOPICS",
    "READY_SUBSCRIPTIONS",
    "READY_SUBSCRIPTIONS_TRACKING",
    "REPLAYED_TOPICS",
    "DomainChoice",
    "DomainError",
    "LocalizeConfig",
    "LocalizeError",
    "LocalizeResult",
    "ProgressPrinter",
    "RssMonitor",
    "RunProgress",
    "choose_domain",
    "format_start_banner",
    "node_environment",
    "node_params",
    "ready_subscriptions",
    "reserve_private_domain",
    "run_localization",
    "unmatched_publishers",
    "wait_ready",
]
