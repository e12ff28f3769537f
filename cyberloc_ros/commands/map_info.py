"""``cyberloc map-info``: validate a map directory and print its summary."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the arguments of ``cyberloc map-info``."""
    parser.add_argument("map_dir", type=Path, metavar="MAP_DIR")
    parser.add_argument("--json", action="store_true", help="print the manifest as JSON")
    parser.add_argument("--no-verify", action="store_true", help="skip checksum verification")


def run(args: argparse.Namespace) -> int:
    """Print the summary (or manifest); exit 2 with the reason when the map is damaged."""
    from cyberloc_ros.mapstore import MapError, MapStore

    try:
        store = MapStore.open(args.map_dir, verify_checksums=not args.no_verify)
    except MapError as exc:
        print(f"cyberloc map-info: error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(store.manifest, indent=1, sort_keys=True) if args.json else store.summary())
    return 0
