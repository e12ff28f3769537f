"""``cyberloc bag-info BAG [--json]``: what a bag holds (topics, counts, stamps, rates, anchor, ground truth)."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the arguments of ``cyberloc bag-info``."""
    parser.add_argument("bag", type=Path, metavar="BAG", help="rosbag2 bag directory (metadata.yaml + .mcap)")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.add_argument("--scan", action="store_true",
                        help="read every message instead of the MCAP index (slower; cross-checks the index)")


def run(args: argparse.Namespace) -> int:
    """Print the summary of one bag; exit 2 with a one-line error when it cannot be read."""
    from cyberloc_ros.bagio import BagError, bag_summary, format_summary

    try:
        summary = bag_summary(args.bag, use_index=not args.scan)
    except BagError as exc:
        print(f"cyberloc bag-info: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(summary.to_dict(), indent=2))
    else:
        print(format_summary(summary))
    return 0
