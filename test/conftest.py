"""Shared test harness: host-local DDS, seeded RNGs, launch-free rclpy fixtures."""
from __future__ import annotations

import os
import random
import time
from dataclasses import replace
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
import pytest

from cyberloc_ros.dds import ensure_host_local_dds

# Before anything imports rclpy: every participant created by the tests stays on this host.
ensure_host_local_dds()
# One DDS domain per test session so parallel sessions on one host never see each other.
os.environ.setdefault("ROS_DOMAIN_ID", str(100 + os.getpid() % 100))

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED = REPO_ROOT.parent / "shared"
FOURSEASONS_SAMPLE = SHARED / "datasets" / "4seasons_sample"
XFEAT_ONNX = SHARED / "models" / "xfeat" / "xfeat_pair_matcher.onnx"


@pytest.fixture
def rng() -> np.random.Generator:
    """A seeded numpy generator (and seeded `random`), fresh for every test."""
    random.seed(12345)
    return np.random.default_rng(12345)


@pytest.fixture(scope="session")
def fourseasons_sample() -> Path:
    """The real 4Seasons sample shipped in ../shared (skips when absent)."""
    if not FOURSEASONS_SAMPLE.is_dir():
        pytest.skip(f"{FOURSEASONS_SAMPLE} not present")
    return FOURSEASONS_SAMPLE


@pytest.fixture
def ros_context() -> Iterator[Any]:
    """A private, initialised rclpy Context, shut down deterministically after the test."""
    import rclpy
    from rclpy.context import Context

    ctx = Context()
    rclpy.init(context=ctx, domain_id=int(os.environ["ROS_DOMAIN_ID"]))
    try:
        yield ctx
    finally:
        rclpy.try_shutdown(context=ctx)


@pytest.fixture
def executor(ros_context: Any) -> Iterator[Any]:
    """A SingleThreadedExecutor bound to the private context; its nodes are destroyed after."""
    from rclpy.executors import SingleThreadedExecutor

    ex = SingleThreadedExecutor(context=ros_context)
    try:
        yield ex
    finally:
        for node in list(ex.get_nodes()):
            ex.remove_node(node)
            node.destroy_node()
        ex.shutdown(timeout_sec=2.0)


def spin_until(executor: Any, predicate: Callable[[], bool], timeout_s: float = 10.0) -> bool:
    """Spin `executor` until `predicate()` holds or `timeout_s` passes; return the predicate."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            return predicate()
        executor.spin_once(timeout_sec=0.05)
    return True


def wait_future(executor: Any, future: Any, timeout_s: float = 10.0) -> Any:
    """Spin until `future` completes; fail the test with a clear message on timeout."""
    executor.spin_until_future_complete(future, timeout_sec=timeout_s)
    if not future.done():
        pytest.fail(f"future not done after {timeout_s} s")
    return future.result()


@pytest.fixture
def spin() -> Callable[..., bool]:
    """The `spin_until(executor, predicate, timeout_s)` helper as a fixture."""
    return spin_until


@pytest.fixture(scope="session")
def synthetic_tiny(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The tiny synthetic scene, rendered once per test session, with every session converted to a bag.

    Returns {"scene_dir", "scene", "bags": {session name: bag dir}, "query": name, "references": [names]}.
    """
    from cyberloc_ros.datasets.convert import ConvertConfig, convert_recording
    from cyberloc_ros.datasets.synth import PRESETS, generate

    root = tmp_path_factory.mktemp("synthetic_tiny")
    scene = generate(replace(PRESETS["tiny"], progress=False, workers=1), root / "scene")
    bags = {}
    for plan in scene.sessions:
        bags[plan.name] = root / "bags" / plan.name
        convert_recording(root / "scene" / plan.name, root / "scene" / "calibration", bags[plan.name],
                          ConvertConfig(progress=False))
    return {"scene_dir": root / "scene", "scene": scene, "bags": bags,
            "query": next(p.name for p in scene.sessions if p.role == "query"),
            "references": [p.name for p in scene.sessions if p.role == "reference"]}


@pytest.fixture(scope="session")
def tiny_maps(synthetic_tiny: dict[str, Any], tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Maps (all four kinds) of every reference session of the tiny scene, built once per test session."""
    from cyberloc_ros.mapping import MappingConfig, build_map
    from cyberloc_ros.session import load_session

    root = tmp_path_factory.mktemp("tiny_maps")
    out = {}
    for name in synthetic_tiny["references"]:
        out[name] = root / name
        build_map(load_session(synthetic_tiny["bags"][name]), out[name], MappingConfig(progress=False, workers=1))
    return out
