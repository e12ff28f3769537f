"""The generated benchmark document: figures only from bench JSON files, each with command, commit and machine."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from cyberloc_ros.bench.provenance import command_line, provenance, write_result
from cyberloc_ros.bench.report import BenchReportError, collect, render, write_report


def test_a_written_result_carries_its_command_commit_and_machine(tmp_path: Path) -> None:
    p = write_result(tmp_path / "graph.json", {"fps": 9.5}, title="Graph at the recorded rate",
                     markdown="| fps |\n|---|\n| 9.5 |", argv=["/x/bin/cyberloc", "bench", "graph", "--rate", "1"])
    doc = json.loads(p.read_text())
    assert doc["fps"] == 9.5
    assert doc["provenance"]["command"] == "cyberloc bench graph --rate 1"
    assert doc["provenance"]["machine"]["cpus"] >= 1
    assert doc["provenance"]["commit"]
    assert doc["bench"]["title"] == "Graph at the recorded rate"


def test_the_document_lists_each_result_with_its_provenance_and_table(tmp_path: Path) -> None:
    write_result(tmp_path / "a" / "peer.json", {}, title="B peer", markdown="| peer |", argv=["cyberloc", "bench", "peer"])
    write_result(tmp_path / "b" / "graph.json", {}, title="A graph", markdown="| graph |",
                 argv=["cyberloc", "bench", "graph"])
    (tmp_path / "a" / "report.json").write_text(json.dumps({"frames": []}))  # a run's report: not a bench result
    out = write_report([tmp_path], tmp_path / "docs" / "benchmarks.md", command="cyberloc bench report")
    text = out.read_text()
    assert text.index("## A graph") < text.index("## B peer")
    assert "- command: `cyberloc bench graph`" in text and "| graph |" in text and "| peer |" in text
    assert "report.json" not in text
    assert len(collect([tmp_path])) == 2


def test_no_results_is_an_error_that_says_to_run_a_bench(tmp_path: Path) -> None:
    with pytest.raises(BenchReportError, match="run `cyberloc bench"):
        collect([tmp_path])
    with pytest.raises(BenchReportError, match="no such file"):
        collect([tmp_path / "missing"])


def test_an_unreadable_result_file_is_named(tmp_path: Path) -> None:
    (tmp_path / "x.json").write_text("{not json")
    with pytest.raises(BenchReportError, match="x.json"):
        collect([tmp_path])


def test_the_command_line_reads_as_the_user_typed_it() -> None:
    assert command_line(["/venv/bin/cyberloc", "bench", "peer", "--out", "a b"]) == "cyberloc bench peer --out 'a b'"
    assert command_line(["/usr/lib/python3.11/cyberloc_ros/cli.py", "bench"]) == "cyberloc bench"
    assert render([], command="c").startswith("# Benchmarks")
    assert set(provenance(["cyberloc"])) >= {"command", "commit", "machine", "utc"}


def _result(path: Path, *, title: str, commit: str, utc: str, command: str = "cyberloc bench soak") -> None:
    """A bench result as write_result stores it, with a chosen commit and time."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"bench": {"title": title, "markdown": f"| {utc} |"},
                                "provenance": {"command": command, "commit": commit, "utc": utc,
                                               "machine": {"cpus": 2, "cpu_model": "CPU X", "memory_gib": 8.0,
                                                           "system": "Linux 6", "python": "3.11.7"},
                                               "load_average_1_5_15": [1.5, 1.0, 0.5]}}))


def test_each_section_states_command_commit_machine_and_utc_time_and_a_dirty_checkout_says_so(tmp_path: Path) -> None:
    _result(tmp_path / "a.json", title="Soak", commit="0123456789abcdef0123-dirty", utc="2026-01-02T03:04:05+00:00",
            command="cyberloc bench soak --rates 1 | tee")
    text = render(collect([tmp_path]), command="cyberloc bench report")
    section = text[text.index("## Soak"):]
    assert "- command: `cyberloc bench soak --rates 1 | tee`" in section
    assert "- commit: `0123456789ab` with uncommitted changes" in section
    assert "- finished: 2026-01-02T03:04:05+00:00 (UTC)" in section
    assert "- machine: 2 cores (CPU X), 8.0 GiB, Linux 6, Python 3.11.7; load average (1 min) when it finished 1.50" \
        in section
    # the contents table links the section and escapes the pipe of the command inside the table
    assert "| [Soak](#soak) | `cyberloc bench soak --rates 1 \\| tee` | `0123456789ab` with uncommitted changes |" in text
    clean = render(collect([tmp_path]), command="c").replace("with uncommitted changes", "")
    assert "-dirty" not in clean


def test_results_of_one_bench_are_listed_newest_first_with_distinct_anchors(tmp_path: Path) -> None:
    _result(tmp_path / "old" / "soak.json", title="Soak", commit="a" * 40, utc="2026-01-01T00:00:00+00:00")
    _result(tmp_path / "new" / "soak.json", title="Soak", commit="b" * 40, utc="2026-02-01T00:00:00+00:00")
    _result(tmp_path / "faults.json", title="Fault matrix", commit="c" * 40, utc="2026-03-01T00:00:00+00:00")
    text = render(collect([tmp_path]), command="c")
    body = text[text.index("\n## "):]  # the sections, after the contents table
    assert body.index("## Fault matrix") < body.index("| 2026-02-01") < body.index("| 2026-01-01")
    assert "(#soak)" in text and "(#soak-1)" in text and "(#fault-matrix)" in text
    assert text.count("## Soak") == 2


def test_the_solver_and_refinement_benches_write_results_the_document_includes(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from types import SimpleNamespace

    from cyberloc_ros.bench import consensus_solvers, refinement_timing

    # The measurements themselves are replaced: this checks what the benches write, not their timings.
    monkeypatch.setattr(consensus_solvers, "_bench_solvers", lambda *a, **k: [])
    monkeypatch.setattr(consensus_solvers, "_bench_online", lambda *a, **k: [])
    monkeypatch.setattr(consensus_solvers, "_markdown", lambda r: "| solver table |")
    monkeypatch.setattr(refinement_timing, "make_synthetic_problem",
                        lambda *a, **k: SimpleNamespace(raw_poses=lambda: {}, world_from_cam0_true={}))
    for name in ("_errors", "_accuracy", "_bench_batch", "_bench_online"):
        monkeypatch.setattr(refinement_timing, name, lambda *a, **k: {})
    monkeypatch.setattr(refinement_timing, "_markdown", lambda r: "| refinement table |")
    consensus_solvers.run_solver_benchmark(tmp_path / "consensus.json", quick=True)
    refinement_timing.run_timing_benchmark(tmp_path / "refinement_timing.json", quick=True)
    titles = {doc["bench"]["title"]: doc for _, doc in collect([tmp_path])}
    assert set(titles) == {"Consensus solvers: CBC against DP (quick)", "Refinement timing per variant (quick)"}
    assert all(doc["provenance"]["commit"] and doc["provenance"]["machine"]["cpus"] for doc in titles.values())
    assert titles["Consensus solvers: CBC against DP (quick)"]["quick"] is True  # the bench's own fields stay
    text = render(collect([tmp_path]), command="c")
    assert "| solver table |" in text and "| refinement table |" in text


def test_a_benchs_own_headings_move_one_level_down_inside_its_section(tmp_path: Path) -> None:
    write_result(tmp_path / "m.json", {}, title="Mapping", argv=["cyberloc", "bench", "mapping"],
                 markdown="## Mapping benchmark\n\n| a |\n\n### Rate 1\n\n```\n# not a heading\n```\n#hashtag")
    text = render(collect([tmp_path]), command="c")
    assert "\n### Mapping benchmark\n" in text and "\n#### Rate 1\n" in text
    assert "\n# not a heading\n" in text and "\n#hashtag" in text
    assert [line for line in text.splitlines() if line.startswith("## ")] == ["## Mapping"]
