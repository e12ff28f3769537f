"""`cyberloc bench` by name from plain options: options that do not fit together fail before anything runs."""
from __future__ import annotations

from pathlib import Path

import pytest

from cyberloc_ros.bench.suite import BENCHES, BenchOptions, BenchUsageError, run_bench
from cyberloc_ros.cli import main
from cyberloc_ros.commands import bench as bench_command


def test_the_command_offers_exactly_the_benchmarks_the_suite_runs() -> None:
    assert bench_command.BENCHES == BENCHES


@pytest.mark.parametrize("name,opts,message", [
    ("graph", {"maps": (Path("m"),)}, "--maps and --bag go together"),
    ("soak", {"bag": Path("b")}, "--maps and --bag go together"),
    ("tracking", {"rates": (30.0,)}, "--rates and --speeds go together"),
    ("peer", {"references": (Path("r"),)}, "--references and --query go together"),
    ("peer", {"graph_run": Path("run"), "graph": False}, "contradict"),
    ("peer", {"references": (Path("r"),), "query": Path("q")}, "the graph's row needs --maps"),
    ("nothing", {}, "unknown benchmark 'nothing'"),
])
def test_options_that_do_not_fit_together_are_a_usage_error_naming_the_flags(name: str, opts: dict, message: str,
                                                                          tmp_path: Path) -> None:
    with pytest.raises(BenchUsageError, match=message):
        run_bench(name, BenchOptions(out=tmp_path / "out", **opts))
    assert not (tmp_path / "out" / "data").exists()  # nothing prepared


def test_the_command_prints_a_usage_error_in_one_line_and_exits_2(tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "report", "--from", str(tmp_path / "none"), "--doc", str(tmp_path / "b.md")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("cyberloc bench report: error: ") and "\n" not in err and "none" in err
