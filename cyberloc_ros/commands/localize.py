"""``cyberloc localize``: run the node graph on a replayed query bag; write poses.tum, report.json, a recording.

The graph publishes in the user's ROS domain (``--domain-id``, else ``$ROS_DOMAIN_ID``, else 0) unless
``--isolated`` asks for a private one; the run prints its domain, its output topics and how to
subscribe when it starts. The runtime is :func:`cyberloc_ros.runtime.run_localization`; this
module only maps the flags onto its :class:`~cyberloc_ros.runtime.LocalizeConfig`.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # imported when a run starts: `cyberloc --help` imports every command module
    from cyberloc_ros.runtime import LocalizeConfig

__all__ = ["add_arguments", "config_from_args", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare the arguments of ``cyberloc localize``."""
    parser.add_argument("--maps", type=Path, nargs="+", required=True, metavar="MAP_DIR", help="reference maps")
    parser.add_argument("--bag", type=Path, required=True, metavar="QUERY_BAG", help="query bag to replay")
    parser.add_argument("--out", type=Path, required=True, metavar="RUN_DIR", help="run directory to write")
    parser.add_argument("--rate", type=float, default=0.0,
                        help="replay rate: 1.0 = recorded speed (a frame due while two frames are in the graph is "
                             "dropped at the replay and counted), 0 = as fast as the graph takes it with "
                             "back-pressure (default)")
    parser.add_argument("--every", type=int, default=1, metavar="N", help="localize every N-th image only")
    parser.add_argument("--loops", type=int, default=1, metavar="N",
                        help="replay the bag N times as one long drive, each loop's stamps shifted past the "
                             "previous one's (soak / overload tests; only loop 1 has ground truth)")
    parser.add_argument("--single-process", action="store_true", help="all nodes in this process")
    _add_keyframe_policy_arguments(parser)
    parser.add_argument("--keyframe-cameras", choices=("auto", "stereo", "cam0"), default="auto",
                        help="what keyframes extract and match: the stereo rig, or cam0 only (about half the "
                             "CPU, so at a real rate their results come back sooner); auto (default): cam0 at a "
                             "real rate, stereo at --rate 0 (matcher parameter keyframe_stereo)")
    parser.add_argument("--no-tracking", action="store_true",
                        help="localize every frame fully (retrieval, matching, PnP per frame; no map tracking)")
    parser.add_argument("--variant", default="PGBA", help="refinement variant (PGO, PGO_2D2D, PGO_2D3D, PGBA)")
    parser.add_argument("--ready-timeout", type=float, default=180.0, metavar="S",
                        help="give up if the graph is not ready after S seconds")
    parser.add_argument("--stall-timeout", type=float, default=60.0, metavar="S",
                        help="after the replay ends, stop when no frame finished for S seconds")
    parser.add_argument("--max-restarts", type=int, default=3, help="restarts per crashed node process")
    parser.add_argument("--domain-id", type=int, default=None, metavar="N",
                        help="ROS domain of the graph (default: $ROS_DOMAIN_ID if set, else 0, as every ROS 2 node)")
    parser.add_argument("--isolated", action="store_true",
                        help="run in a private ROS domain reserved on this host (200..232) instead, so that "
                             "simultaneous runs (benchmarks, tests) never see each other's frames")
    parser.add_argument("--sync-timeout", type=float, default=60.0, metavar="S",
                        help="how long a node waits for a frame's other inputs before processing it without them")
    parser.add_argument("--record", type=Path, default=None, metavar="BAG_DIR",
                        help="write what the graph published (/cyberloc/pose, /cyberloc/odometry, /cyberloc/path, "
                             "/cyberloc/frame_done, /diagnostics; then the query's /ground_truth/pose) as a rosbag2 "
                             "folder with one .mcap file (default RUN_DIR/recording; an earlier recording there is "
                             "replaced)")
    parser.add_argument("--no-record", action="store_true", help="write no recording")
    parser.add_argument("--record-images", action="store_true",
                        help="also record the replayed /cam0/image_rect (about 0.3 MB a frame)")


def _add_keyframe_policy_arguments(parser: argparse.ArgumentParser) -> None:
    """The keyframe policy's flags (TrackingConfig fields, pnp node parameters of the same names), each value
    checked by the dataclass when parsed."""
    from cyberloc_ros.tracking import TrackingConfig, TrackingError

    defaults = TrackingConfig()

    def checked(name: str, off_when_zero: bool) -> Any:
        def parse(text: str) -> float:
            try:
                value = float(text)
                TrackingConfig(**{name: None if off_when_zero and value == 0 else value})
            except (ValueError, TrackingError) as exc:
                raise argparse.ArgumentTypeError(str(exc)) from exc
            return value
        return parse

    parser.add_argument("--keyframe-max-interval", "--keyframe-interval", dest="keyframe_interval",
                        type=checked("keyframe_interval_s", False), default=defaults.keyframe_interval_s, metavar="S",
                        help="track every map between keyframes (frames localized fully) and make a keyframe at the "
                             "latest S seconds of stamps after the last one (default %(default)s; 0 = every frame a "
                             "keyframe); --keyframe-interval is the same flag")
    parser.add_argument("--keyframe-distance", type=checked("keyframe_distance_m", True),
                        default=defaults.keyframe_distance_m or 0.0, metavar="M",
                        help="a keyframe once the SLAM odometry has driven M metres since the last one, whatever the "
                             "frame rate and speed (default %(default)s; 0 = off)")
    parser.add_argument("--keyframe-rotation", type=checked("keyframe_rotation_deg", True),
                        default=defaults.keyframe_rotation_deg or 0.0, metavar="DEG",
                        help="a keyframe once the odometry has turned DEG degrees since the last one "
                             "(default %(default)s; 0 = off)")
    parser.add_argument("--keyframe-min-tracks", type=checked("keyframe_min_track_fraction", False),
                        default=defaults.keyframe_min_track_fraction, metavar="FRACTION",
                        help="a keyframe once the best map keeps fewer than FRACTION of the tracks its last keyframe "
                             "seeded (default %(default)s; 0 = off)")


def config_from_args(args: argparse.Namespace) -> LocalizeConfig:
    """The run's configuration from the parsed flags."""
    from cyberloc_ros.runtime import LocalizeConfig

    return LocalizeConfig(
        maps=tuple(args.maps), bag=args.bag, out=args.out, rate=args.rate, every=args.every, loops=args.loops,
        single_process=args.single_process, keyframe_interval_s=args.keyframe_interval,
        keyframe_distance_m=args.keyframe_distance, keyframe_rotation_deg=args.keyframe_rotation,
        keyframe_min_track_fraction=args.keyframe_min_tracks,
        keyframe_cameras=args.keyframe_cameras, tracking=not args.no_tracking, variant=args.variant,
        ready_timeout_s=args.ready_timeout, stall_timeout_s=args.stall_timeout, max_restarts=args.max_restarts,
        domain_id=args.domain_id, isolated=args.isolated, sync_timeout_s=args.sync_timeout,
        record=not args.no_record, record_path=args.record, record_images=args.record_images)


def run(args: argparse.Namespace) -> int:
    """Run the graph; exit 0 when every frame is accounted for, 1 when some were lost, 2 on bad input."""
    from cyberloc_ros.runtime import LocalizeError, ProgressPrinter, run_localization

    if args.no_record and (args.record is not None or args.record_images):
        print("cyberloc localize: error: --no-record contradicts --record/--record-images; pass one of them",
              file=sys.stderr)
        return 2
    try:
        result = run_localization(config_from_args(args), progress=ProgressPrinter(period_s=10.0, indent=""),
                                  echo=lambda line: print(line, flush=True))
    except LocalizeError as exc:
        print(f"cyberloc localize: error: {exc}", file=sys.stderr)
        return 2
    return result.exit_code
