"""``cyberloc bench soak``: the node graph for a long time at the recorded rate, and under 2x / 4x overload.

One ``cyberloc localize`` run per rate (five node processes + replay, ``--loops`` laps of the
query so that the replay lasts ``minutes`` of wall time, ``--no-record`` by default: a
``/cyberloc/path`` message carries the whole path). Each run is cut into blocks of
``block_minutes`` by the replay time of its frames ((stamp - start) / rate: with drops at the
replay nothing waits, so a frame is due exactly then) and reported per block: frames due, in the
graph, posed, failed, lost, not in the graph (dropped at the replay), latency p50 / p95 / max of
the poses published with their frame, and every process's median RSS. After the warm-up (the
first block) the RSS slope of every process and of the graph is a Theil-Sen fit, in MiB per 10
minutes. A rate passes when no loss is uncounted, the last block's latency p95 is at most 20 %
above the first block's, and the graph's RSS slope after warm-up is under 5 MiB per 10 minutes.

The data is selectable: ``--maps/--bag``, or a synthetic scene re-rendered at ``frame_rate_hz``
(30 Hz by default) with the route of the chosen preset.
"""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from cyberloc_ros.tables import IMAGE0

__all__ = ["SoakConfig", "SoakError", "SoakVerdict", "analyse_run", "format_markdown", "judge", "loops_for",
           "rss_slope_mb_per_10min", "run_soak_benchmark"]

LATENCY_P95_GROWTH_MAX = 0.20  # the last block's p95 at most this much above the first block's
RSS_SLOPE_MAX_MB_PER_10MIN = 5.0
ORCHESTRATOR = "orchestrator"  # the process hosting the collector (ledger) and the replay supervision
_MAX_SLOPE_POINTS = 600  # Theil-Sen over at most this many evenly spaced samples (pairs grow quadratically)


class SoakError(ValueError):
    """Soak parameters or data that cannot be used (the message names the input and the fix)."""


@dataclass(frozen=True, kw_only=True)
class SoakConfig:
    """One soak: how long, in which blocks, at which rates, on which data."""

    minutes: float = 30.0
    block_minutes: float = 5.0
    rates: tuple[float, ...] = (1.0, 2.0, 4.0)
    warmup_minutes: float | None = None  # None: one block
    record: bool = False
    stall_timeout_s: float = 60.0
    extra_args: tuple[str, ...] = ()  # more `cyberloc localize` flags

    def __post_init__(self) -> None:
        if not self.minutes > 0 or not self.block_minutes > 0:
            raise SoakError(f"--minutes {self.minutes} and --block-minutes {self.block_minutes} must be positive")
        if self.block_minutes > self.minutes:
            raise SoakError(f"--block-minutes {self.block_minutes} is longer than the soak ({self.minutes} min); "
                            "choose blocks of at most the soak's length")
        if not self.rates or any(not (r > 0 and math.isfinite(r)) for r in self.rates):
            raise SoakError(f"--rates {list(self.rates)}: give positive replay rates (1 = the recorded speed)")
        if self.warmup_minutes is not None and not 0 <= self.warmup_minutes < self.minutes:
            raise SoakError(f"--warmup-minutes {self.warmup_minutes} must be in [0, {self.minutes})")

    @property
    def warmup_s(self) -> float:
        """Seconds ignored before the RSS slope is fitted."""
        return 60.0 * (self.block_minutes if self.warmup_minutes is None else self.warmup_minutes)


def loops_for(bag: Path, rate: float, minutes: float) -> tuple[int, int, int]:
    """(loops, loop shift ns, frames per loop) so that the replay of `bag` at `rate` lasts `minutes`."""
    from cyberloc_ros.bagio import bag_summary
    from cyberloc_ros.replay import loop_shift_ns

    s = bag_summary(bag)
    shift = loop_shift_ns(s, s.start_ns or 0, None, IMAGE0)
    frames = next((t.count for t in s.topics if t.name == IMAGE0), 0)
    if not frames:
        raise SoakError(f"bag {bag} has no /cam0/image_rect frames to soak with; give a query bag")
    return max(1, math.ceil(minutes * 60.0 * rate * 1e9 / shift)), shift, frames


def rss_slope_mb_per_10min(series: Sequence[Sequence[float]], warmup_s: float) -> float | None:
    """Theil-Sen slope (MiB per 10 minutes) of (seconds, MiB) samples after `warmup_s`; None under 10 samples."""
    t = np.asarray([float(p[0]) for p in series if float(p[0]) >= warmup_s], np.float64)
    mb = np.asarray([float(p[1]) for p in series if float(p[0]) >= warmup_s], np.float64)
    if len(t) < 10:
        return None
    if len(t) > _MAX_SLOPE_POINTS:
        keep = np.linspace(0, len(t) - 1, _MAX_SLOPE_POINTS).round().astype(int)
        t, mb = t[keep], mb[keep]
    i, j = np.triu_indices(len(t), k=1)
    dt = t[j] - t[i]
    ok = dt > 0
    return round(float(np.median((mb[j][ok] - mb[i][ok]) / dt[ok])) * 600.0, 3)


def _pct(values: Sequence[float], q: float) -> float | None:
    return round(float(np.percentile(values, q)), 4) if len(values) else None


def analyse_run(report: Mapping[str, Any], due_stamps: Sequence[int], *, block_s: float,
                warmup_s: float) -> dict[str, Any]:
    """Blocks, totals and RSS slopes of one finished soak run (`report`: its report.json; `due_stamps`: every
    frame the replay had to publish, all loops)."""
    rate = float(report["rate"])
    start = int((report.get("replay") or {}).get("start_ns") or min(due_stamps))

    span_s = (max(due_stamps) - start) / 1e9 / rate if due_stamps else 0.0
    # The last lap overruns the soak by up to a lap: a tail shorter than a quarter block joins the block before
    n_blocks = max(1, int(span_s / block_s + 0.75)) if due_stamps else 0

    def block_of(stamp: int) -> int:
        return min(int(max(0, stamp - start) / 1e9 / rate // block_s), n_blocks - 1)

    blocks = [{"block": b, "from_min": round(b * block_s / 60, 2),
               "to_min": round((b + 1 if b < n_blocks - 1 else max(b + 1, span_s / block_s)) * block_s / 60, 2),
               "due": 0, "in_graph": 0, "posed": 0, "failed": 0, "lost": 0, "rejected": 0, "backfilled": 0,
               "latency": []} for b in range(n_blocks)]
    for s in due_stamps:
        blocks[block_of(s)]["due"] += 1
    for f in report.get("frames", []):
        b = blocks[block_of(int(f["stamp_ns"]))]
        b["in_graph"] += 1
        status = f["status"]
        if status == "localized":
            b["posed"] += 1
            if f.get("backfilled"):
                b["backfilled"] += 1
            elif f.get("latency_s") is not None:
                b["latency"].append(float(f["latency_s"]))
        elif status == "failed":
            b["failed"] += 1
        else:
            b["lost"] += 1
    for r in report.get("rejected", []):
        b = blocks[block_of(int(r["stamp_ns"]))]
        b["in_graph"] += 1
        b["rejected"] += 1
    by_process = report.get("rss_mb_series_by_process") or {}
    for b in blocks:
        lat = b.pop("latency")
        b["not_in_graph"] = b["due"] - b["in_graph"]
        b["latency_s"] = {"p50": _pct(lat, 50), "p95": _pct(lat, 95), "max": round(max(lat), 4) if lat else None}
        lo, hi = b["block"] * block_s, (b["block"] + 1) * block_s if b["block"] < n_blocks - 1 else float("inf")
        b["rss_median_mb"] = {}
        for name, series in sorted(by_process.items()):
            vals = [float(mb) for t, mb in series if lo <= float(t) < hi]
            if vals:
                b["rss_median_mb"][name] = round(float(np.median(vals)), 1)
        b["rss_median_mb"]["total"] = round(sum(b["rss_median_mb"].values()), 1)
    graph_series = _summed({k: v for k, v in by_process.items() if k != ORCHESTRATOR})
    slopes = {name: rss_slope_mb_per_10min(series, warmup_s) for name, series in sorted(by_process.items())}
    slopes["graph (nodes + replay)"] = rss_slope_mb_per_10min(graph_series, warmup_s)
    slopes["total"] = rss_slope_mb_per_10min(report.get("rss_total_mb_series") or [], warmup_s)
    published = int(report.get("frames_published") or 0)
    dropped = int(report.get("frames_dropped") or 0)
    totals = {"due": len(due_stamps), "published": published, "dropped_at_replay": dropped,
              "in_graph": sum(b["in_graph"] for b in blocks), "posed": int(report.get("frames_localized") or 0),
              "failed": int(report.get("frames_failed") or 0), "lost": int(report.get("frames_lost") or 0),
              "rejected": int(report.get("frames_rejected") or 0),
              "backfilled": int(report.get("frames_backfilled") or 0)}
    # Every due frame is published or dropped at the replay (counted); every published one is posed, failed,
    # rejected or reported lost. What is left over was lost without being counted.
    totals["uncounted_at_replay"] = totals["due"] - published - dropped
    totals["uncounted_in_graph"] = published - (totals["posed"] + totals["failed"] + totals["lost"]
                                                + totals["rejected"])
    # The orchestrator's ledger keeps one record per frame (report.json lists them): its growth per frame taken
    per_frame = None
    if slopes.get(ORCHESTRATOR) is not None and totals["in_graph"] and span_s > 0:
        per_frame = round(slopes[ORCHESTRATOR] * 2**20 / (totals["in_graph"] * 600.0 / span_s))
    return {"blocks": blocks, "totals": totals, "rss_slope_mb_per_10min": slopes,
            "orchestrator_bytes_per_frame": per_frame,
            "restarts": report.get("restarts", []), "peak_rss_mb": report.get("peak_rss_mb"),
            "latency_live_s": report.get("latency_live_s"), "run_s": report.get("run_s")}


def _summed(by_process: Mapping[str, Sequence[Sequence[float]]]) -> list[tuple[float, float]]:
    """The sum over processes at the instants every one of them was sampled (a restart's gap is left out)."""
    per_t: dict[float, list[float]] = {}
    for series in by_process.values():
        for t, mb in series:
            per_t.setdefault(float(t), []).append(float(mb))
    n = len(by_process)
    return [(t, sum(v)) for t, v in sorted(per_t.items()) if len(v) == n]


@dataclass(frozen=True, kw_only=True)
class SoakVerdict:
    """The three pass conditions of one rate, each with its measured value."""

    no_uncounted_loss: bool
    latency_p95_first_s: float | None
    latency_p95_last_s: float | None
    latency_ok: bool
    rss_slope_graph_mb_per_10min: float | None
    rss_ok: bool
    blocks: int

    @property
    def passed(self) -> bool:
        """All three conditions hold."""
        return self.no_uncounted_loss and self.latency_ok and self.rss_ok

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {**self.__dict__, "passed": self.passed}


def judge(analysis: Mapping[str, Any]) -> SoakVerdict:
    """Pass: no loss uncounted, last block's latency p95 <= 1.2 x the first's, graph RSS slope < 5 MiB / 10 min.

    The latency and RSS conditions need two blocks and ten samples after warm-up; with less they fail
    (nothing is claimed from a run too short to show it)."""
    tot = analysis["totals"]
    blocks = [b for b in analysis["blocks"] if b["latency_s"]["p95"] is not None]
    first = blocks[0]["latency_s"]["p95"] if blocks else None
    last = blocks[-1]["latency_s"]["p95"] if len(blocks) >= 2 else None
    slope = analysis["rss_slope_mb_per_10min"].get("graph (nodes + replay)")
    return SoakVerdict(no_uncounted_loss=tot["uncounted_at_replay"] == 0 and tot["uncounted_in_graph"] == 0,
                       latency_p95_first_s=first, latency_p95_last_s=last,
                       latency_ok=first is not None and last is not None
                       and last <= (1 + LATENCY_P95_GROWTH_MAX) * first,
                       rss_slope_graph_mb_per_10min=slope,
                       rss_ok=slope is not None and slope < RSS_SLOPE_MAX_MB_PER_10MIN, blocks=len(blocks))


def _fmt(v: Any, spec: str = ".2f") -> str:
    return "-" if v is None else format(v, spec)


def format_markdown(result: Mapping[str, Any]) -> str:
    """Per rate: the block table, the totals, the RSS slopes and the verdict."""
    cfg = result["config"]
    lines = [f"Query `{result['bag']}` ({result['frames_per_loop']} frames per lap, {result['bag_rate_hz']:.1f} Hz), "
             f"{len(result['maps'])} maps; {cfg['minutes']:g} min per rate in blocks of {cfg['block_minutes']:g} min, "
             f"RSS slope after a {cfg['warmup_s'] / 60:g} min warm-up.", ""]
    for run in result["runs"]:
        a, v = run["analysis"], run["verdict"]
        procs = sorted({p for b in a["blocks"] for p in b["rss_median_mb"] if p != "total"})
        lines += [f"### Rate {run['rate']:g} ({run['loops']} laps, replay {_fmt(run.get('replay_wall_s'), '.0f')} s, "
                  f"exit {run['exit_code']})", "",
                  "| block (min) | due | in graph | posed | failed | lost | dropped at replay | latency p50 / p95 / "
                  "max (s) | RSS median (MiB): total; " + ", ".join(procs) + " |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for b in a["blocks"]:
            lat = b["latency_s"]
            rss = b["rss_median_mb"]
            lines.append(f"| {b['from_min']:g}-{b['to_min']:g} | {b['due']} | {b['in_graph']} | {b['posed']} | "
                         f"{b['failed']} | {b['lost']} | {b['not_in_graph']} | {_fmt(lat['p50'])} / "
                         f"{_fmt(lat['p95'])} / {_fmt(lat['max'])} | {_fmt(rss.get('total'), '.0f')}; "
                         + ", ".join(_fmt(rss.get(p), '.0f') for p in procs) + " |")
        t = a["totals"]
        slopes = a["rss_slope_mb_per_10min"]
        lines += ["", f"Totals: {t['due']} due, {t['published']} published, {t['dropped_at_replay']} dropped at the "
                      f"replay (counted), {t['posed']} posed ({t['backfilled']} backfilled), {t['failed']} failed, "
                      f"{t['lost']} lost (counted), {t['rejected']} rejected; uncounted: {t['uncounted_at_replay']} "
                      f"at the replay, {t['uncounted_in_graph']} in the graph. Restarts: {len(a['restarts'])}.",
                  "", "RSS slope after warm-up (MiB per 10 min, Theil-Sen): "
                      + ", ".join(f"{k} {_fmt(s, '+.2f')}" for k, s in slopes.items())
                      + (f" (the orchestrator holds the run's ledger, one record per frame by design: about "
                         f"{a['orchestrator_bytes_per_frame']} bytes per frame taken; it is not judged with the graph)"
                         if a.get("orchestrator_bytes_per_frame") is not None else "") + ".", "",
                  f"Verdict: uncounted loss {'none' if v['no_uncounted_loss'] else 'YES'}; latency p95 first block "
                  f"{_fmt(v['latency_p95_first_s'])} s, last {_fmt(v['latency_p95_last_s'])} s "
                  f"({'ok' if v['latency_ok'] else 'NOT ok'}: at most +{100 * LATENCY_P95_GROWTH_MAX:.0f} %); "
                  "graph RSS "
                  f"slope {_fmt(v['rss_slope_graph_mb_per_10min'], '+.2f')} MiB / 10 min "
                  f"({'ok' if v['rss_ok'] else 'NOT ok'}: under {RSS_SLOPE_MAX_MB_PER_10MIN:g}): "
                  f"**{'pass' if v['passed'] else 'FAIL'}**", ""]
    return "\n".join(lines).rstrip()


def _run_localize(maps: Sequence[Path], bag: Path, run_dir: Path, rate: float, loops: int,
                  cfg: SoakConfig) -> int:
    cmd = [sys.executable, "-m", "cyberloc_ros.cli", "localize", "--maps", *map(str, maps), "--bag", str(bag),
           "--out", str(run_dir), "--rate", f"{rate:g}", "--loops", str(loops), "--isolated",
           "--stall-timeout", f"{cfg.stall_timeout_s:g}", *(() if cfg.record else ("--no-record",)), *cfg.extra_args]
    run_dir.mkdir(parents=True, exist_ok=True)
    with (run_dir.parent / f"{run_dir.name}.log").open("w") as log:
        return subprocess.call(cmd, stdout=log, stderr=subprocess.STDOUT, env=dict(os.environ))


def run_soak_benchmark(maps: Sequence[Path], bag: Path, out_dir: Path, config: SoakConfig | None = None, *,
                       echo: Callable[[str], None] | None = print) -> dict[str, Any]:
    """Soak the graph at every rate of `config`; write soak.json (with provenance) and soak.md into `out_dir`."""
    from cyberloc_ros.bench.faults import _published_image_stamps
    from cyberloc_ros.bench.provenance import write_result

    cfg = config or SoakConfig()
    say = echo or (lambda _: None)
    out_dir.mkdir(parents=True, exist_ok=True)
    result: dict[str, Any] = {"bag": str(bag), "maps": [str(m) for m in maps], "runs": [],
                              "config": {**{k: v for k, v in cfg.__dict__.items()}, "warmup_s": cfg.warmup_s}}
    for rate in cfg.rates:
        loops, shift, frames = loops_for(bag, rate, cfg.minutes)
        result.update(frames_per_loop=frames, bag_rate_hz=frames / (shift / 1e9))
        run_dir = out_dir / f"rate{rate:g}"
        say(f"soak at rate {rate:g}: {loops} laps of {bag} ({cfg.minutes:g} min of replay)")
        t0 = time.monotonic()
        code = _run_localize(maps, bag, run_dir, rate, loops, cfg)
        report_path = run_dir / "report.json"
        if not report_path.is_file():
            raise SoakError(f"cyberloc localize at rate {rate:g} exited with {code} and wrote no report; see "
                            f"{run_dir.parent / (run_dir.name + '.log')}")
        report = json.loads(report_path.read_text())
        due = _published_image_stamps(bag, loops, shift)
        analysis = analyse_run(report, due, block_s=60.0 * cfg.block_minutes, warmup_s=cfg.warmup_s)
        verdict = judge(analysis)
        result["runs"].append({"rate": rate, "loops": loops, "exit_code": code, "run_dir": str(run_dir),
                               "wall_s": round(time.monotonic() - t0, 1),
                               "replay_wall_s": (report.get("replay") or {}).get("wall_time_s"),
                               "analysis": analysis, "verdict": verdict.to_dict()})
        say(f"  rate {rate:g}: {'pass' if verdict.passed else 'FAIL'} ({analysis['totals']})")
    result["passed"] = all(r["verdict"]["passed"] for r in result["runs"])
    text = format_markdown(result)
    rates = ", ".join(f"{r:g}" for r in cfg.rates)
    write_result(out_dir / "soak.json", result, title=f"Soak: the node graph for {cfg.minutes:g} min at rates {rates}",
                 markdown=text)
    (out_dir / "soak.md").write_text(f"# cyberloc bench soak\n\n{text}\n")
    say("\n" + text)
    say(f"\nwrote {out_dir / 'soak.json'} and {out_dir / 'soak.md'}")
    return result
