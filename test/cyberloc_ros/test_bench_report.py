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
