"""The ``cyberloc`` command line: one entry point, one subcommand per public job."""
from __future__ import annotations

import argparse
import sys
from typing import Callable, Sequence

from cyberloc_ros import __version__
from cyberloc_ros.dds import ensure_host_local_dds

__all__ = ["build_parser", "main"]

# Each subcommand module exposes add_arguments(parser) and run(args) -> int; imported lazily so
# `cyberloc --help` stays fast and a broken optional dependency only breaks its own command.
_SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "convert": ("cyberloc_ros.commands.convert", "convert a 4Seasons recording folder into a ROS 2 MCAP bag"),
    "bag-info": ("cyberloc_ros.commands.bag_info", "summarise a ROS 2 bag (topics, counts, stamps, anchor)"),
    "synth": ("cyberloc_ros.commands.synth", "render a synthetic multi-season scene as 4Seasons recordings"),
    "map": ("cyberloc_ros.commands.map", "build the four maps and the retrieval database of a reference bag"),
    "map-info": ("cyberloc_ros.commands.map_info", "validate a map directory and print its summary"),
    "localize": ("cyberloc_ros.commands.localize", "run the node graph on a replayed query bag: poses.tum, report.json"),
    "evaluate": ("cyberloc_ros.commands.evaluate", "recall of a run's poses against the query bag's ground truth"),
    "export-mlad": ("cyberloc_ros.commands.export_mlad", "export poses in the 4Seasons challenge format (+ its metric)"),
    "demo": ("cyberloc_ros.commands.demo", "synthetic scene -> bags -> maps -> localize -> evaluate (the main job)"),
    "bench": ("cyberloc_ros.commands.bench", "run a benchmark: print a markdown table, write JSON"),
}


def build_parser() -> argparse.ArgumentParser:
    """Build the argparse tree of every registered subcommand."""
    import importlib

    parser = argparse.ArgumentParser(
        prog="cyberloc",
        description="CyberLoc-ROS: long-term visual localization against multi-season maps.",
    )
    parser.add_argument("--version", action="version", version=f"cyberloc {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in _SUBCOMMANDS.items():
        mod = importlib.import_module(module)
        p = sub.add_parser(name, help=help_text, description=help_text)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``cyberloc`` CLI and return its exit code."""
    ensure_host_local_dds()
    parser = build_parser()
    args = parser.parse_args(argv)
    run: Callable[[argparse.Namespace], int] | None = getattr(args, "_run", None)
    if run is None:
        parser.print_help()
        return 0
    try:
        return int(run(args) or 0)
    except BrokenPipeError:  # `cyberloc ... | head`: the reader left, not an error of ours
        sys.stderr.close()
        return 0
    except KeyboardInterrupt:  # Ctrl-C, or SIGTERM during a graph run: its processes are stopped by then
        print(f"cyberloc {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
