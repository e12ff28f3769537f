"""The README describes the code as it is: its commands, flags, defaults, make targets and folders exist.

The README is read as text; every `cyberloc <sub> ... --flag` it shows is checked against that
subcommand's argparse, the defaults of the parameter table against the parser's, each `make <target>`
against the Makefile and each path of the folder map against the checkout. No run history
("session <n>", "issue #") in the README or the package's code.
"""
from __future__ import annotations

import argparse
import re
from pathlib import Path

import pytest

from cyberloc_ros.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
MAX_README_BYTES = 12_000
HISTORY = re.compile(r"\bsessions? \d+|\bissue #", re.IGNORECASE)
FLAG = re.compile(r"(?<![\w-])--[a-z][a-z0-9-]*")
OTHER_TOOLS_FLAGS = {"--packages-select", "--ros-args"}  # colcon's and ROS 2's, not cyberloc's


def _readme() -> str:
    return README.read_text(encoding="utf-8")


def _subparsers() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


def _flags(parser: argparse.ArgumentParser) -> set[str]:
    return {s for a in parser._actions for s in a.option_strings if s.startswith("--")}


def _code_fragments(text: str) -> list[str]:
    """Inline code spans and the lines of fenced code blocks (where the README shows commands)."""
    fragments: list[str] = []
    for block in re.findall(r"```[^\n]*\n(.*?)```", text, flags=re.S):
        fragments += block.splitlines()
    outside = re.sub(r"```.*?```", "", text, flags=re.S)
    fragments += re.findall(r"`([^`\n]+)`", outside)
    return fragments


def _section(text: str, title: str) -> str:
    start = text.index(f"## {title}")
    end = text.find("\n## ", start + 1)
    return text[start:] if end < 0 else text[start:end]


def test_the_readme_is_under_twelve_thousand_bytes() -> None:
    size = len(README.read_bytes())
    assert size < MAX_README_BYTES, f"README.md is {size} bytes; move detail to docstrings or docs/"


def test_every_cyberloc_command_the_readme_shows_uses_flags_that_subcommand_has() -> None:
    subs = _subparsers()
    checked = 0
    for fragment in _code_fragments(_readme()):
        for m in re.finditer(r"\bcyberloc ([a-z][a-z-]*)", fragment):
            sub = m.group(1)
            assert sub in subs, f"README shows `cyberloc {sub}`, which is not a subcommand ({sorted(subs)})"
            # the flags up to the next command of the same fragment (a `|`, `;` or `&&`)
            rest = re.split(r"\||;|&&", fragment[m.end():])[0]
            for flag in FLAG.findall(rest):
                assert flag in _flags(subs[sub]), f"README shows `cyberloc {sub} {flag}`; it has no such flag"
                checked += 1
    assert checked >= 10  # the README does show its commands with flags


def test_every_flag_the_readme_mentions_is_a_flag_of_some_cyberloc_subcommand() -> None:
    known = set().union(*(_flags(p) for p in _subparsers().values()))
    unknown = sorted(set(FLAG.findall(_readme())) - known - OTHER_TOOLS_FLAGS)
    assert not unknown, f"README mentions flags no `cyberloc` subcommand has: {unknown}"


def test_the_parameter_table_gives_the_localize_flags_real_defaults() -> None:
    localize = _subparsers()["localize"]
    by_flag = {s: a for a in localize._actions for s in a.option_strings}
    rows = re.findall(r"^\| `(--[a-z-]+)`[^|]* \| ([^|]+) \|", _section(_readme(), "Parameters that matter"), re.M)
    assert len(rows) >= 10
    for flag, cell in rows:
        assert flag in by_flag, f"the parameter table lists {flag}, which `cyberloc localize` does not have"
        default, shown = by_flag[flag].default, cell.split()[0]
        if isinstance(default, bool) or default is None:
            assert shown == "off" and not default, f"{flag}: README says {cell.strip()!r}, the parser {default!r}"
        elif isinstance(default, (int, float)):
            assert float(shown) == pytest.approx(float(default)), f"{flag}: README says {shown}, the parser {default}"
        else:
            assert shown == str(default), f"{flag}: README says {shown}, the parser {default!r}"


def test_every_make_target_the_readme_names_exists_in_the_makefile() -> None:
    targets = set(re.findall(r"^([A-Za-z][\w-]*):", (ROOT / "Makefile").read_text(), re.M))
    named = set(re.findall(r"`make ([a-z][\w-]*)", _readme())) | set(re.findall(r"^make ([a-z][\w-]*)", _readme(), re.M))
    assert {"demo", "test"} <= named
    assert named <= targets, f"README names make targets the Makefile lacks: {sorted(named - targets)}"


def test_every_path_of_the_folder_map_exists() -> None:
    section = _section(_readme(), "Folder map")
    rows = re.findall(r"^\| (.+?) \| (.+?) \|$", section, re.M)[2:]  # past the header and its rule
    assert rows
    for paths, what in rows:
        for path in re.findall(r"`([^`]+)`", paths):
            assert (ROOT / path).exists(), f"the folder map lists {path}, which is not in the checkout"
        if paths.strip() == "`cyberloc_ros/`":  # the core modules, named without .py
            for name in re.findall(r"`([a-z_]+)\*?`", what):
                assert list((ROOT / "cyberloc_ros").glob(f"{name}*.py")), f"no module cyberloc_ros/{name}.py"


def test_no_run_history_in_the_readme_or_the_package_code() -> None:
    offenders = [f"README.md: {m.group(0)}" for m in HISTORY.finditer(_readme())]
    for path in sorted((ROOT / "cyberloc_ros").rglob("*.py")) + sorted((ROOT / "msg_bridges").rglob("*.py")):
        for lineno, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            if HISTORY.search(line):
                offenders.append(f"{path.relative_to(ROOT)}:{lineno}: {line.strip()}")
    assert not offenders, "history belongs in git log, not in the docs or code:\n" + "\n".join(offenders)
