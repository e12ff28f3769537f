"""The overload row's pure judges: RSS flat after warm-up, loops for a long enough replay (no graph run)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bagtools import write_test_bag
from cyberloc_ros.bench.faults import RSS_MIN_SAMPLES, judge_rss, overload_loops, view_coverage


def _series(seconds: int, mib_at: object) -> list[tuple[float, float]]:
    return [(float(t), float(mib_at(t))) for t in range(seconds)]  # type: ignore[operator]


def test_a_warm_up_ramp_then_a_noisy_plateau_is_judged_flat(rng: np.random.Generator) -> None:
    noise = rng.normal(0.0, 3.0, 240)
    # +300 MiB over the first 40 s (caches filling), then flat around 1000 MiB
    verdict = judge_rss(_series(240, lambda t: 700 + 300 * min(t, 40) / 40 + noise[t]))
    assert verdict.judged and verdict.flat
    assert verdict.warmup_s == pytest.approx(239 / 3)  # a third of the 239 s series beats the 60 s floor
    assert verdict.post_warmup_samples == 160
    assert abs(verdict.drift_mb) < 5.0 and abs(verdict.slope_mb_per_min) < 3.0
    assert abs(verdict.tail_slope_mb_per_min) < 3.0
    assert "flat" in verdict.describe() and "GROWING" not in verdict.describe()


def test_steady_growth_after_warm_up_is_reported_with_its_slope() -> None:
    verdict = judge_rss(_series(240, lambda t: 900 + 0.5 * t))  # 30 MiB/min, a leak
    assert verdict.judged and verdict.flat is False
    assert verdict.slope_mb_per_min == pytest.approx(30.0, abs=1e-6)
    assert verdict.tail_slope_mb_per_min == pytest.approx(30.0, abs=1e-6)  # a leak grows in every window
    assert verdict.drift_mb == pytest.approx(0.5 * 120, abs=1.0)  # quarter centres are 3/4 of 160 s apart
    assert "GROWING" in verdict.describe()


def test_transient_spikes_of_one_process_do_not_swing_the_slope(rng: np.random.Generator) -> None:
    mib = 1000 + rng.normal(0.0, 1.0, 240)
    mib[[70, 71, 90, 91, 100]] += 60  # early post-warm-up bursts of the matcher's working set
    verdict = judge_rss(_series(240, lambda t: mib[t]))
    assert verdict.flat and abs(verdict.slope_mb_per_min) < 0.5 and abs(verdict.tail_slope_mb_per_min) < 0.5
    assert verdict.lsq_slope_mb_per_min < -2.0  # least squares reads the bursts as shrinking memory


def test_a_bounded_step_that_is_over_is_flat_but_growth_until_the_end_is_not(rng: np.random.Generator) -> None:
    noise = rng.normal(0.0, 1.0, 240)
    # a cache filling for a view met for the first time, 150 s in: +20 MiB once, then a plateau
    step = judge_rss(_series(240, lambda t: 1000 + 20 * (t >= 150) + noise[t]))
    assert step.flat and step.lsq_slope_mb_per_min > 10.0  # a whole-window slope alone would call it a leak
    assert abs(step.tail_slope_mb_per_min) < 1.0 and step.drift_mb == pytest.approx(20.0, abs=2.0)
    late = judge_rss(_series(240, lambda t: 1000 + 0.25 * max(0, t - 160) + noise[t]))  # 15 MiB/min from 160 s
    assert late.flat is False and late.tail_slope_mb_per_min > 10.0
    big = judge_rss(_series(240, lambda t: 1000 + 80 * (t >= 110) + noise[t]))  # bounded but too large a step
    assert big.flat is False and big.drift_mb > 50.0


def test_view_coverage_counts_distinct_positions_within_a_loop_and_when_each_was_first_met() -> None:
    shift, start = 3_100_000_000, 1_000_000_000_000
    stamps = [start, start + 100_000_000, start + shift + 100_000_000, start + 2 * shift + 500_000_000]
    report = {"rate": 2.0, "replay": {"start_ns": start, "loop_shift_ns": shift},
              "frames": [{"stamp_ns": s} for s in stamps]}
    assert view_coverage(report) == {"views_processed": 3, "last_new_view_s": round((2 * 3.1 + 0.5) / 2, 1)}
    assert view_coverage({"rate": 2.0, "replay": {"start_ns": start, "loop_shift_ns": 0}, "frames": []}) == {}


def test_a_replay_too_short_to_judge_memory_claims_nothing() -> None:
    verdict = judge_rss(_series(75, lambda t: 650 + 10 * t))  # 15 samples after the 60 s warm-up
    assert not verdict.judged and verdict.flat is None
    assert verdict.drift_mb is None and verdict.slope_mb_per_min is None and verdict.lsq_slope_mb_per_min is None
    assert verdict.post_warmup_samples == 15 < RSS_MIN_SAMPLES
    assert verdict.describe().startswith("RSS drift not judged (replay too short: 15 samples")
    assert not judge_rss([]).judged


def test_overload_loops_cover_the_minimum_replay_time_at_each_rate(tmp_path: Path) -> None:
    bag = write_test_bag(tmp_path / "bag", frames=6)  # 0.25 s span + one 50 ms period = 0.3 s per loop
    assert overload_loops(bag.path, 1.0, min_replay_s=3.0) == 10
    assert overload_loops(bag.path, 2.0, min_replay_s=3.0) == 20
    assert overload_loops(bag.path, 4.0, min_replay_s=3.1) == 42  # rounded up: never shorter than asked
    assert overload_loops(bag.path, 2.0, min_replay_s=0.01) == 1
