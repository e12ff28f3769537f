"""The soak bench's analysis and verdict without a graph: blocks, accounting, latency drift and RSS slope."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bagtools import write_test_bag
from cyberloc_ros.bench.soak import SoakConfig, SoakError, analyse_run, judge, loops_for, rss_slope_mb_per_10min

S = 1_000_000_000
START = 1_000 * S


def _report(minutes: float, rate: float, *, latency: Any, node_mb: Any, drop_every: int = 3,
            lose: int = 0) -> tuple[dict[str, Any], list[int]]:
    """A report.json of a soak at `rate` on a 10 Hz bag: every `drop_every`-th frame dropped at the replay."""
    period = S // 10
    due = [START + k * period for k in range(int(minutes * 60 * 10 * rate))]
    frames, dropped = [], 0
    for k, stamp in enumerate(due):
        if k % drop_every == 0:
            dropped += 1
            continue
        t = (stamp - START) / S / rate
        frames.append({"stamp_ns": stamp, "status": "localized", "latency_s": float(latency(t)), "backfilled": False})
    for f in frames[len(frames) // 2: len(frames) // 2 + lose]:
        f.update(status="lost", latency_s=None)
    secs = np.arange(0.0, minutes * 60.0, 1.0)
    by_process = {"pnp": [(float(t), float(node_mb(t))) for t in secs],
                  "orchestrator": [(float(t), 300.0 + 0.01 * t) for t in secs]}
    total = [(t, a + b) for (t, a), (_, b) in zip(by_process["pnp"], by_process["orchestrator"])]
    report = {"rate": rate, "replay": {"start_ns": START}, "frames": frames, "rejected": [],
              "frames_published": len(frames), "frames_dropped": dropped,
              "frames_localized": len(frames) - lose, "frames_failed": 0, "frames_lost": lose, "frames_rejected": 0,
              "frames_backfilled": 0, "rss_mb_series_by_process": by_process, "rss_total_mb_series": total,
              "restarts": []}
    return report, due


def test_a_steady_run_is_cut_into_blocks_by_replay_time_and_passes(rng: np.random.Generator) -> None:
    noise = rng.normal(0.0, 0.5, 400)
    report, due = _report(6, 2.0, latency=lambda t: 0.2 + 0.01 * np.sin(t), node_mb=lambda t: 800 + noise[int(t)])
    a = analyse_run(report, due, block_s=120.0, warmup_s=120.0)
    assert [b["due"] for b in a["blocks"]] == [2400, 2400, 2400]  # 2x: 20 frames due per second of replay
    assert all(b["due"] == b["in_graph"] + b["not_in_graph"] for b in a["blocks"])
    assert a["blocks"][0]["not_in_graph"] == 800 and a["blocks"][0]["posed"] == 1600
    assert a["totals"]["uncounted_at_replay"] == 0 and a["totals"]["uncounted_in_graph"] == 0
    assert a["blocks"][1]["rss_median_mb"]["pnp"] == pytest.approx(800, abs=1)
    assert abs(a["rss_slope_mb_per_10min"]["graph (nodes + replay)"]) < 0.5
    # the orchestrator's ledger grows by design (0.6 MiB / min here): it is reported, not judged with the graph
    assert a["rss_slope_mb_per_10min"]["orchestrator"] == pytest.approx(6.0, abs=0.01)
    v = judge(a)
    assert v.passed and v.blocks == 3 and v.latency_p95_last_s <= 1.2 * v.latency_p95_first_s


def test_the_tail_of_the_last_lap_joins_the_last_block_rather_than_judging_a_few_frames() -> None:
    report, due = _report(6.05, 1.0, latency=lambda t: 0.2 if t < 360 else 5.0, node_mb=lambda t: 800.0)
    a = analyse_run(report, due, block_s=120.0, warmup_s=120.0)
    assert len(a["blocks"]) == 3 and a["blocks"][-1]["due"] == 1200 + 30 and a["blocks"][-1]["to_min"] == 6.05
    assert sum(b["due"] for b in a["blocks"]) == len(due)
    assert judge(a).latency_p95_last_s == pytest.approx(0.2)  # 20 slow frames of 800 do not make its p95
    report, due = _report(7.2, 1.0, latency=lambda t: 0.2, node_mb=lambda t: 800.0)
    assert len(analyse_run(report, due, block_s=120.0, warmup_s=120.0)["blocks"]) == 4  # 0.6 of a block is one


def test_latency_growing_by_more_than_a_fifth_fails_the_soak() -> None:
    report, due = _report(6, 1.0, latency=lambda t: 0.2 + 0.0005 * t, node_mb=lambda t: 800.0)
    v = judge(analyse_run(report, due, block_s=120.0, warmup_s=120.0))
    assert v.no_uncounted_loss and v.rss_ok
    assert not v.latency_ok and not v.passed and v.latency_p95_last_s > 1.2 * v.latency_p95_first_s


def test_a_leaking_node_fails_the_soak_with_its_slope() -> None:
    report, due = _report(6, 1.0, latency=lambda t: 0.2, node_mb=lambda t: 800 + 1.0 * t / 60)  # 1 MiB / min
    a = analyse_run(report, due, block_s=120.0, warmup_s=120.0)
    assert a["rss_slope_mb_per_10min"]["pnp"] == pytest.approx(10.0, abs=1e-6)
    v = judge(a)
    assert not v.rss_ok and v.rss_slope_graph_mb_per_10min == pytest.approx(10.0, abs=1e-6) and not v.passed


def test_frames_lost_in_the_graph_are_counted_and_a_frame_missing_from_the_accounting_fails() -> None:
    report, due = _report(4, 1.0, latency=lambda t: 0.2, node_mb=lambda t: 800.0, lose=5)
    a = analyse_run(report, due, block_s=120.0, warmup_s=60.0)
    assert sum(b["lost"] for b in a["blocks"]) == 5 and judge(a).no_uncounted_loss
    report["frames_published"] += 1  # a published frame nobody accounted for
    assert not judge(analyse_run(report, due, block_s=120.0, warmup_s=60.0)).no_uncounted_loss
    report["frames_published"] -= 1
    report["frames_dropped"] -= 1  # a due frame neither published nor counted as dropped
    assert analyse_run(report, due, block_s=120.0, warmup_s=60.0)["totals"]["uncounted_at_replay"] == 1


def test_a_run_too_short_for_two_blocks_claims_no_pass() -> None:
    report, due = _report(1, 1.0, latency=lambda t: 0.2, node_mb=lambda t: 800.0)
    v = judge(analyse_run(report, due, block_s=120.0, warmup_s=60.0))
    assert v.blocks == 1 and v.latency_p95_last_s is None and not v.passed


def test_rss_slope_ignores_the_warm_up_and_needs_ten_samples() -> None:
    ramp = [(float(t), 500.0 + min(t, 150) * 2.0) for t in range(300)]  # caches filling for 150 s, then flat
    assert rss_slope_mb_per_10min(ramp, 150.0) == pytest.approx(0.0)
    assert rss_slope_mb_per_10min(ramp, 0.0) > 100.0  # judged from the start, the warm-up reads as growth
    assert rss_slope_mb_per_10min(ramp[:159], 150.0) is None


def test_soak_loops_cover_the_minutes_at_each_rate_and_bad_parameters_are_named(tmp_path: Path) -> None:
    bag = write_test_bag(tmp_path / "bag", frames=6)  # 0.25 s span + one 50 ms period = 0.3 s per lap
    assert loops_for(bag.path, 1.0, 0.1) == (20, 300_000_000, 6)
    assert loops_for(bag.path, 4.0, 0.1)[0] == 80
    with pytest.raises(SoakError, match="--block-minutes 10"):
        SoakConfig(minutes=3, block_minutes=10)
    with pytest.raises(SoakError, match="--rates"):
        SoakConfig(rates=(1.0, 0.0))
    assert SoakConfig(minutes=3, block_minutes=1).warmup_s == 60.0
