"""`cyberloc_pnp`: one pose candidate per map for each frame, from full localization or from map tracking.

Full mode (``tracking`` false): subscribes ``/cyberloc/correspondences`` and
``/cyberloc/retrieval`` (joined by stamp; a frame whose retrieval does not come within
``sync_timeout_s``, or never will (the retrieval stream has passed it, e.g. the retrieval
process was down), is solved without it: maps with nothing retrieved then fail as "too few 2D-3D
matches" instead of "no retrieval match"), and ``/cam0/camera_info`` + ``/cam1/camera_info`` for
the rig. Publishes, with the frame's header, ``/cyberloc/candidates`` (one row per map, failures
included) and ``/cyberloc/candidate_inliers``. A frame that cannot be solved (no rig yet,
undecodable table) gets a failed row for every map.

Tracking mode (``tracking`` true, the real-time graph; see :mod:`cyberloc_ros.tracking`): the
node also subscribes the stereo images and is the graph's entry for candidates. Every frame's
map tracks are moved by optical flow and each map's pose solved from them; the node publishes the
candidates, the inliers and ``/cyberloc/tracks`` (cam0 k-1 -> k matches from the same flow) for
every frame. A keyframe (:class:`~cyberloc_ros.keyframes.KeyframePolicy`: once the odometry has
driven ``keyframe_distance_m`` or turned ``keyframe_rotation_deg`` since the last one, when the best
map keeps fewer than ``keyframe_min_track_fraction`` of its tracks, when no map is tracked, and at
the latest ``keyframe_interval_s`` after the last one) is also published on ``/cyberloc/keyframes``
with its tracked pose per map as the prior; the retrieval and matcher nodes localize it fully (the
matcher solves its candidates, gated by the prior, at a lower priority), and its correspondences
and candidates (``/cyberloc/keyframe_candidates`` + ``/cyberloc/keyframe_inliers``) come back here
to re-seed the tracks. Tracking never stops for a keyframe. Which frames are keyframes and what a
result does is :class:`~cyberloc_ros.keyframes.KeyframeController`'s decision, the state machine
the batch pipeline drives too; ``keyframes_for_<reason>`` counts the keyframes by reason.

* ``keyframe_wait`` true (``cyberloc localize --rate 0``): a keyframe's candidates are published
  once its full result is in (at most ``keyframe_timeout_s`` later), and later frames wait:
  the output is deterministic and equals the batch pipeline's (``BatchConfig(tracking=...)``).
* ``keyframe_wait`` false (real time): a keyframe is published at once from tracking; its full
  result, when it comes, re-seeds the tracks through the buffered images (at most
  ``max_carry_frames``; an older result only anchors the odometry prior). At most one keyframe
  is outstanding; one that comes due meanwhile is asked on the first frame after the result
  (``keyframes_asked_late``). The refiner takes each full result at its own frame
  (``/cyberloc/keyframe_candidates``); with ``carry_keyframe_poses`` (off by default) a map whose
  tracks did not survive the delay also gets, on the next frame, the keyframe's pose moved there
  by the odometry (once per result, no inliers of that frame), for a refiner without late keyframes.
  A late result's seeds are moved through the buffered images frame by frame (up to the tracking
  config's ``chain_frames``). A tracked pose farther than ``max_track_deviation_m`` (+ 2 % of the
  distance driven) from the last keyframe's result moved by the odometry fails, and that map's
  tracks are dropped (:func:`~cyberloc_ros.tracking.check_against_keyframe`); so does one whose
  offset from that prediction changed by more than ``max_track_drift_m`` (+ 0.5 % of the distance
  driven) since its tracks were seeded (:class:`~cyberloc_ros.tracking.TrackDrift`).
  Tracked poses are not published at a real rate unless ``publish_tracked_poses`` is true (their
  frames' rows fail, "tracked pose not published"): chained seeds slide, and the refiner does better
  with the late keyframe results and the odometry alone; in a drive without odometry (3 frames in a
  row without it) they are published, since the refiner then has nothing to carry the results with.
  They still give the keyframes' priors, so a late result seeds at most ``max_track_seeds`` tracks
  per map and camera (150, spread over the image; the flow through the buffered images costs per track).

A keyframe's prior is each map's tracked pose or, when no map is tracked, the newest map pose
carried to the frame by ``/slam/odometry`` (:class:`~cyberloc_ros.tracking.OdometryAnchor`);
only the very first keyframe of a drive is localized without one.

Images go through the same checks as the retrieval node's: an image that is not one the graph can
take (:class:`~cyberloc_ros.nodes.common.ImageCheck`: undecodable, bad encoding, a size above the cap or
other than its camera_info's) is rejected and counted, and so is one with a stamp the stamp gate rejects;
neither yields anything. A frame that still cannot be processed gives failed candidates and empty tracks,
and tracking goes on from the previous good frame. Keyframe results for a stamp no request is
outstanding for are dropped (``rejected_<topic>_unasked``) before they reach the synchroniser.
"""
from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field, replace
from typing import Any, Sequence

import cv2
import numpy as np
from rclpy.clock import Clock, ClockType
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import CameraInfo, Image, PointCloud2

from cyberloc_ros.camera import StereoRig
from cyberloc_ros.dds import ensure_host_local_dds
from cyberloc_ros.localization import solve_candidates
from cyberloc_ros.nodes.common import (
    ImageCheck,
    PipelineNode,
    PIPELINE_ERRORS,
    NodeConfigError,
    NodeInputError,
    RigFromInfos,
    StampSync,
    correspondences_from_table,
    declare_input_qos,
    declare_localization_config,
    declare_maps,
    declare_parameter,
    declare_tracking,
    decode_table,
    publish_table,
    retrieval_from_table,
    run_node,
    subscribe_table,
)

from nav_msgs.msg import Odometry

from cyberloc_ros.records import Candidate, TwoViewMatches
from cyberloc_ros.sync import StampGate, SyncGroup
from cyberloc_ros.tables import (
    CANDIDATE_DTYPE,
    CANDIDATE_INLIERS,
    CANDIDATES,
    CORRESPONDENCE_DTYPE,
    CORRESPONDENCES,
    IMAGE0,
    IMAGE1,
    INFO0,
    INFO1,
    INLIER_DTYPE,
    KEYFRAME_CANDIDATES,
    KEYFRAME_INLIERS,
    KEYFRAMES,
    ODOMETRY,
    RETRIEVAL,
    RETRIEVAL_DTYPE,
    TRACK_DTYPE,
    TRACKS,
    TableLimits,
    candidates_from_tables,
    candidates_to_tables,
    prior_to_table,
    tracks_to_table,
)
from cyberloc_ros.keyframes import KeyframeController, KeyframeRequest, tracker_config
from cyberloc_ros.tracking import (KEYFRAME_POLICY_PARAMETERS, MapTracker, TrackedFrame, TrackingError,
                                   with_keyframe_policy)
from msg_bridges import BridgeError, image_to_numpy, odometry_to_record

__all__ = ["PnPNode", "main"]

_NS = 1_000_000_000


@dataclass
class _Request:
    """A keyframe asked for: its tracked result, prior and when it was asked."""

    stamp_ns: int
    frame_id: str
    tracked: TrackedFrame
    prior: dict[str, np.ndarray]
    asked_ns: int
    t_frame: float  # perf_counter when the frame's images were taken up
    hold: bool  # keyframe_wait: the frame's output waits for the result
    extra: dict[str, Any] = field(default_factory=dict)


def gray8(image: np.ndarray, what: str) -> np.ndarray:
    """An image as (H, W) uint8 for optical flow (colour to gray, 16-bit scaled); NodeInputError else."""
    a = np.asarray(image)
    if a.ndim == 3 and a.shape[2] in (3, 4):
        a = cv2.cvtColor(np.ascontiguousarray(a), cv2.COLOR_RGB2GRAY if a.shape[2] == 3 else cv2.COLOR_RGBA2GRAY)
    elif a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    if a.ndim != 2:
        raise NodeInputError(f"{what}: image of shape {a.shape} is not a gray or colour image")
    if a.dtype == np.uint16:
        a = (a >> 8).astype(np.uint8)
    if a.dtype != np.uint8:
        raise NodeInputError(f"{what}: {a.dtype} pixels; expected 8- or 16-bit images (mono8, rgb8, bgr8, mono16)")
    return np.ascontiguousarray(a)


class PnPNode(PipelineNode):
    """Solves every map's pose candidate for each frame (full RANSAC-PnP, or map tracking between keyframes)."""

    NODE_NAME = "cyberloc_pnp"

    def _setup(self) -> None:
        self.maps = declare_maps(self)
        self.map_ids = [m.map_id for m in self.maps]
        self.config = declare_localization_config(
            self, ("use_stereo_generalized", "min_inliers", "pnp_max_reprojection_error_px"))
        self.track_config = declare_tracking(self)
        qos = declare_input_qos(self)
        self.diagnostics = self.declare_diagnostics()
        self.rigs = RigFromInfos(self.diagnostics, self.config.use_stereo_generalized)
        self._candidates_pub = self.create_publisher(PointCloud2, CANDIDATES, qos.table)
        self._inliers_pub = self.create_publisher(PointCloud2, CANDIDATE_INLIERS, qos.table)
        self._limits = TableLimits.of_maps(self.maps)
        self._image_checks = (ImageCheck(IMAGE0), ImageCheck(IMAGE1))
        self.create_subscription(CameraInfo, INFO0, lambda m: self._on_info(0, m), qos.image)
        self.create_subscription(CameraInfo, INFO1, lambda m: self._on_info(1, m), qos.image)
        if self.track_config is None:
            self.sync = StampSync(self, ("correspondences", "retrieval"), self._on_frame, self.diagnostics)
            subscribe_table(self, self.diagnostics, RETRIEVAL, self._limits, lambda m: self._add("retrieval", m),
                            qos.table)
        else:
            self._setup_tracking(qos)
        subscribe_table(self, self.diagnostics, CORRESPONDENCES, self._limits,
                        lambda m: self._add("correspondences", m), qos.table)

    def _on_info(self, index: int, msg: CameraInfo) -> None:
        self.rigs.on_info(index, msg)  # rejects (and counts) an invalid one
        self._image_checks[index].on_camera_info(msg)
        if self.track_config is not None and self._rig_wait is not None:
            try:
                self.rigs.rig()
            except NodeInputError:
                return
            group, self._rig_wait = self._rig_wait[0], None
            self._take(group)
            self._drain()

    @property
    def _infos(self) -> dict[int, CameraInfo]:
        return self.rigs._infos

    def rig(self) -> StereoRig:
        """The rig of the latest camera infos (cam0 alone when not solving the generalized camera)."""
        return self.rigs.rig()

    def _add(self, key: str, msg: Any) -> None:
        if self.track_config is not None and msg.stamp_ns not in self._requests:
            # a keyframe result nobody asked for (e.g. after its timeout): it must not reach the synchroniser
            self.diagnostics.reject(msg.topic, f"stamp {msg.stamp_ns} ns is no outstanding keyframe request",
                                    "unasked")
            return
        (self.sync if self.track_config is None else self.results).add_message(key, msg)

    def _publish(self, stamp: int, frame_id: str, candidates: Sequence[Candidate],
                 consecutive: TwoViewMatches | None = None, *, tracks: bool = False) -> None:
        rows, inliers = candidates_to_tables(list(candidates), self.map_ids)
        publish_table(self._candidates_pub, rows, stamp, frame_id)
        publish_table(self._inliers_pub, inliers, stamp, frame_id)
        if tracks:
            table = tracks_to_table(consecutive) if consecutive is not None else np.zeros(0, TRACK_DTYPE)
            publish_table(self._tracks_pub, table, stamp, frame_id)
        self.diagnostics.count("frames_out")
        self.diagnostics.count("candidates_ok", int(rows["ok"].sum()))

    def _solve_full(self, group: SyncGroup) -> list[Candidate]:
        """One candidate per map of a frame's correspondences (+ retrieval) group."""
        stamp = group.stamp_ns
        if "correspondences" not in group.items:
            raise NodeInputError(f"frame {stamp}: no correspondences within the sync bounds ({group.reason})")
        table = decode_table(group.items["correspondences"], CORRESPONDENCE_DTYPE, CORRESPONDENCES)
        corr = correspondences_from_table(table, self.map_ids, CORRESPONDENCES)
        retrieval = None
        if "retrieval" in group.items:
            retrieval = retrieval_from_table(decode_table(group.items["retrieval"], RETRIEVAL_DTYPE, RETRIEVAL),
                                             self.maps, RETRIEVAL)
        else:
            self.diagnostics.count("frames_without_retrieval")
        with self.diagnostics.stage("pnp"):
            return solve_candidates(corr, self.rig(), self.maps, self.config, retrieval=retrieval)

    # ------------------------------------------------------------------ full mode

    def _on_frame(self, group: SyncGroup) -> None:
        t0 = time.perf_counter()
        stamp = group.stamp_ns
        frame_id = next(iter(group.items.values())).header.frame_id
        try:
            candidates = self._solve_full(group)
        except PIPELINE_ERRORS as err:
            self.diagnostics.error("frame", err)
            candidates = [Candidate(map_id=i, world_from_cam0=None, failure=f"other: {err}") for i in self.map_ids]
        self._publish(stamp, frame_id, candidates)
        self.diagnostics.add_time("total", time.perf_counter() - t0)

    # ------------------------------------------------------------------ tracking mode

    def _setup_tracking(self, qos: Any) -> None:
        cfg = self.track_config
        self._wait = bool(declare_parameter(self, "keyframe_wait", False,
                                            "publish a keyframe only with its full result and hold later frames "
                                            "until then (deterministic; --rate 0)"))
        self._kf_timeout_ns = int(_NS * declare_parameter(
            self, "keyframe_timeout_s", 15.0, "a keyframe's full result is given up after this long"))
        self._max_gap_ns = int(_NS * declare_parameter(
            self, "tracking_max_gap_s", 2.0, "a larger gap between frames restarts tracking"))
        self._max_carry = int(declare_parameter(self, "max_carry_frames", 30,
                                                "a keyframe result this many frames late re-seeds no tracks "
                                                "(it anchors the odometry prior)"))
        deviation = float(declare_parameter(
            self, "max_track_deviation_m", cfg.max_deviation_m or 0.0,
            "real time: a tracked pose farther than this (plus 2 % of the distance driven since) from the last "
            "keyframe moved by the odometry fails and its tracks are dropped; <= 0 disables the check"))
        drift = float(declare_parameter(
            self, "max_track_drift_m", cfg.max_drift_m or 0.0,
            "real time: a tracked pose whose offset from the last keyframe moved by the odometry changed by more "
            "than this (plus 0.5 % of the distance driven) since its tracks were seeded fails and its tracks are "
            "dropped; <= 0 disables the check"))
        publish_tracked = bool(declare_parameter(
            self, "publish_tracked_poses", cfg.real_time_tracked_poses,
            "real time: publish tracked poses as candidates (off: they still give the keyframe priors and the "
            "checks, and the candidates are the keyframe results' poses; --rate 0 always publishes them)"))
        carry = bool(declare_parameter(
            self, "carry_keyframe_poses", cfg.carry_keyframe_poses,
            "real time: also publish each late keyframe result on the next frame, moved there by the odometry "
            "(off: the refiner takes the late results at their own frames on /cyberloc/keyframe_candidates; on "
            "for a refiner without late_keyframes)"))
        max_seeds = int(declare_parameter(
            self, "max_track_seeds", cfg.real_time_max_seeds or 0,
            "real time: a keyframe result seeds at most this many tracks per map and camera, spread over the "
            "image (the optical flow costs per track); <= 0: every correspondence that fits its pose"))
        if 0 < max_seeds < cfg.min_inliers:
            raise NodeConfigError(f"parameter 'max_track_seeds'={max_seeds}: a tracked pose needs {cfg.min_inliers} "
                                  f"inliers; use at least {cfg.min_inliers}, or 0 to seed every correspondence")
        policy = {name: declare_parameter(self, name, float(getattr(cfg, name) or 0.0), text)
                  for name, text in KEYFRAME_POLICY_PARAMETERS.items()}
        try:
            cfg = self.track_config = with_keyframe_policy(replace(
                cfg, max_deviation_m=deviation if deviation > 0 else None, max_drift_m=drift if drift > 0 else None,
                real_time_tracked_poses=publish_tracked, carry_keyframe_poses=carry,
                real_time_max_seeds=max_seeds if max_seeds > 0 else None), policy)
        except TrackingError as exc:
            raise NodeConfigError(f"keyframe policy parameters {policy}: {exc}") from exc
        self._control = KeyframeController(cfg, hold=self._wait, max_carry_frames=self._max_carry)
        # The keyframe state machine, as the batch pipeline drives it (cyberloc_ros.keyframes); the node keeps
        # what only it needs: frame ids, the tracked frames of outstanding requests, timings.
        self._newest: tuple[str, TrackedFrame] | None = None  # frame id and tracking of the newest frame taken
        keys = ("image0", "image1", "odom") if self.config.use_stereo_generalized else ("image0", "odom")
        # A frame's images and odometry come from one source at one time: a short wait joins them.
        self.frames = StampSync(self, keys, self._on_images, self.diagnostics, label="sync_frame",
                                timeout_param="frame_sync_timeout_s", timeout_s=2.0)
        self._odom_expected = True  # until frames keep coming without odometry (a drive without SLAM)
        self._odom_misses = 0
        self.results = StampSync(self, ("correspondences", "candidates", "inliers"), self._on_result,
                                 self.diagnostics, label="sync_keyframe")
        self._tracker: MapTracker | None = None
        self._gate = StampGate()
        self._gate1 = StampGate()
        self._requests: dict[int, _Request] = {}
        self._held: _Request | None = None
        self._queue: deque[SyncGroup] = deque()
        # The first frame may come before its camera infos (other topics of the same instant): it waits for
        # them (once, up to frame_sync_timeout_s), so a run does not depend on which message came first.
        self._rig_wait: tuple[SyncGroup, int] | None = None
        self._rig_waited = False
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._tracks_pub = self.create_publisher(PointCloud2, TRACKS, qos.table)
        self._keyframes_pub = self.create_publisher(PointCloud2, KEYFRAMES, qos.table)
        subscribe_table(self, self.diagnostics, KEYFRAME_CANDIDATES, self._limits,
                        lambda m: self._add("candidates", m), qos.table)
        subscribe_table(self, self.diagnostics, KEYFRAME_INLIERS, self._limits, lambda m: self._add("inliers", m),
                        qos.table)
        self.create_subscription(Image, IMAGE0, self._on_raw_image0, qos.image, raw=True)
        self.create_subscription(Odometry, ODOMETRY, self._on_odometry, qos.image)
        if self.config.use_stereo_generalized:
            self.create_subscription(Image, IMAGE1, self._on_raw_image1, qos.image, raw=True)
        self.create_timer(0.2, self._on_timer, clock=self._steady)
        self.diagnostics.add_source(lambda: {"keyframes_outstanding": len(self._requests),
                                             "frames_held": len(self._queue) + (self._held is not None)})
        self.get_logger().info(f"tracking {len(self.maps)} maps, a keyframe per {cfg.keyframe_distance_m} m or "
                               f"{cfg.keyframe_rotation_deg} deg driven, at most {cfg.keyframe_interval_s} s apart, "
                               f"{'waiting for' if self._wait else 'not waiting for'} keyframe results")

    def _on_raw_image0(self, raw: bytes) -> None:
        self.diagnostics.count("frames_in")
        layout, err = self._image_checks[0].check(raw)
        if err is not None:  # before the stamp gate, as the retrieval node (and the run's ledger) do
            self.diagnostics.reject(IMAGE0, err)
            return
        stamp = layout.stamp_ns
        reason = self._gate.admit(stamp)
        if reason is not None:  # the retrieval node and the run's ledger reject the same frames
            self.diagnostics.count("rejected_stamp")
            self.diagnostics.error("stamp", reason)
            return
        try:
            item: Any = deserialize_message(raw, Image)
        except (RuntimeError, ValueError, TypeError) as err:  # rclpy raises untyped errors for bad CDR
            item = NodeInputError(f"{IMAGE0} at {stamp} ns: {len(raw)}-byte CDR cannot be decoded: {err}")
        self.frames.add("image0", stamp, item)
        if not self._odom_expected:  # no odometry stream: do not wait for it
            self.frames.add("odom", stamp, None)

    def _on_raw_image1(self, raw: bytes) -> None:
        layout, err = self._image_checks[1].check(raw)
        if err is not None:  # its frame goes on with cam0 only
            self.diagnostics.reject(IMAGE1, err)
            return
        if (reason := self._gate1.admit(layout.stamp_ns)) is not None:  # as the matcher's cam1 (StampGate)
            self.diagnostics.count("rejected_stamp")
            self.diagnostics.error("stamp_image1", reason)
            return
        try:
            msg = deserialize_message(raw, Image)
        except (RuntimeError, ValueError, TypeError) as exc:  # rclpy raises untyped errors for bad CDR
            self.diagnostics.reject(IMAGE1, exc, "cdr")
            return
        self.frames.add("image1", layout.stamp_ns, msg)

    def _on_odometry(self, msg: Odometry) -> None:
        try:
            rec = odometry_to_record(msg)
            if rec.stamp_ns == 0:
                raise BridgeError(f"{ODOMETRY}: header stamp is zero (not set)", reason="stamp")
        except BridgeError as err:
            self.diagnostics.reject(ODOMETRY, err)
            return
        if not self._odom_expected:
            self._odom_expected = True
            self.diagnostics.count("odometry_resumed")
        self.frames.add("odom", rec.stamp_ns, rec.parent_from_child)

    def _on_images(self, group: SyncGroup) -> None:
        if "image0" not in group.items:
            return  # odometry or a cam1 image whose cam0 image was rejected or lost: not a frame of the graph
        if group.items.get("odom") is not None:
            self._odom_misses = 0
        elif self._odom_expected and "odom" not in group.items:
            self.diagnostics.count("frames_without_odometry")
            self._odom_misses += 1
            if self._odom_misses >= 3:
                self._odom_expected = False
                self.diagnostics.error("odometry", f"3 frames in a row without {ODOMETRY}; frames no longer wait "
                                                   "for it (keyframe priors come from tracking only)")
        if self._held is not None or self._rig_wait is not None:
            self._queue.append(group)
            return
        if not self._rig_waited:
            try:
                self.rigs.rig()
            except NodeInputError:
                self._rig_waited = True
                self._rig_wait = (group, self._steady.now().nanoseconds)
                self.diagnostics.count("frames_waiting_for_camera_info")
                return
            self._rig_waited = True
        self._take(group)

    def _drain(self) -> None:
        """Take the frames that waited (until the next held keyframe)."""
        while self._queue and self._held is None and self._rig_wait is None:
            self._take(self._queue.popleft())

    def _images(self, group: SyncGroup) -> tuple[np.ndarray, np.ndarray | None]:
        stamp = group.stamp_ns
        item0 = group.items["image0"]
        if isinstance(item0, Exception):
            raise item0
        rig = self.rig()
        image0 = gray8(image_to_numpy(item0), f"{IMAGE0} at {stamp} ns")
        size = (rig.cam0.height, rig.cam0.width)
        if image0.shape != size:
            raise NodeInputError(f"{IMAGE0} at {stamp} ns is {image0.shape[1]}x{image0.shape[0]} but "
                                 f"{INFO0} says {size[1]}x{size[0]}")
        image1 = None
        if self.config.use_stereo_generalized:
            msg1 = group.items.get("image1")
            if msg1 is None:
                self.diagnostics.count("frames_without_cam1")
            else:
                try:
                    image1 = gray8(image_to_numpy(msg1), f"{IMAGE1} at {stamp} ns")
                    if image1.shape != (rig.cam1.height, rig.cam1.width):
                        raise NodeInputError(f"{IMAGE1} at {stamp} ns is {image1.shape[1]}x{image1.shape[0]} but "
                                             f"{INFO1} says {rig.cam1.width}x{rig.cam1.height}")
                except PIPELINE_ERRORS as err:
                    self.diagnostics.error("image1", err)
                    image1 = None
        return image0, image1

    def _track(self, stamp: int, image0: np.ndarray, image1: np.ndarray | None) -> TrackedFrame:
        rig = self.rig()
        t = self._tracker
        if t is None or t.rig is not rig:
            if t is not None:
                self.diagnostics.count("tracking_restarts_calibration")
            t = self._tracker = MapTracker(self.map_ids, rig, tracker_config(self.track_config, hold=self._wait))
            self._control.reset()
        last = t.latest_stamp_ns
        if last is not None and (stamp <= last or stamp - last > self._max_gap_ns):
            self.diagnostics.count("tracking_restarts_gap")
            t.reset()
            self._control.reset(anchors=stamp <= last)
        with self.diagnostics.stage("tracking"):
            return t.push(stamp, image0, image1)

    def _take(self, group: SyncGroup) -> None:
        """One frame: track it; publish it, or ask for its full localization (and maybe hold it)."""
        t0 = time.perf_counter()
        stamp = group.stamp_ns
        item0 = group.items["image0"]
        frame_id = "" if isinstance(item0, Exception) else item0.header.frame_id
        try:
            tracked = self._track(stamp, *self._images(group))
        except PIPELINE_ERRORS as err:
            self.diagnostics.error("frame", err)
            self._publish(stamp, frame_id, [Candidate(map_id=i, world_from_cam0=None, failure=f"other: {err}")
                                            for i in self.map_ids], None, tracks=True)
            return
        odom = group.items.get("odom")
        eligible = self._wait or odom is not None or not self._odom_expected
        decision = self._control.on_frame(tracked, odom, self._tracker, eligible=eligible,
                                          odometry_expected=self._odom_expected)
        self.diagnostics.count("tracked_poses_off_the_keyframe_odometry", len(decision.dropped))
        self.diagnostics.count("tracked_poses_drifted", len(decision.drifted))
        self.diagnostics.count("candidates_tracked", decision.tracked_ok)
        self._newest = (frame_id, tracked)
        if decision.skipped_busy:
            self.diagnostics.count("keyframes_skipped_busy")
        if decision.request is not None:
            self._ask(decision.request, frame_id, tracked, t0)
            if decision.candidates is None:  # held for its full result
                return
        self.diagnostics.count("keyframe_poses_carried_by_odometry", decision.carried)
        assert decision.candidates is not None
        self._publish(stamp, frame_id, decision.candidates, tracked.consecutive, tracks=True)
        self.diagnostics.add_time("total", time.perf_counter() - t0)

    def _ask(self, request: KeyframeRequest, frame_id: str, tracked: TrackedFrame, t0: float) -> None:
        """Publish a keyframe request (the controller's) on /cyberloc/keyframes; hold the frame when waiting."""
        if request.prior_source != "tracked":
            self.diagnostics.count("keyframes_odometry_prior" if request.prior else "keyframes_without_prior")
        if request.late:
            self.diagnostics.count("keyframes_asked_late")
        self.diagnostics.count(f"keyframes_for_{request.reason}")
        req = _Request(stamp_ns=request.stamp_ns, frame_id=frame_id, tracked=tracked, prior=request.prior,
                       asked_ns=self._steady.now().nanoseconds, t_frame=t0, hold=request.hold)
        self._requests[request.stamp_ns] = req
        if request.hold:
            self._held = req
        publish_table(self._keyframes_pub, prior_to_table(request.prior, self.map_ids), request.stamp_ns, frame_id)
        self.diagnostics.count("keyframes_asked")

    def _on_result(self, group: SyncGroup) -> None:
        """A keyframe's correspondences: solve it fully, re-seed the tracks, publish it if held."""
        stamp = group.stamp_ns
        for old in [s for s in self._requests if s < stamp]:  # answered out of order: never will be
            self._give_up(self._requests[old], "its full result never came (a later keyframe's did)")
        req = self._requests.pop(stamp, None)
        if req is None:
            self.diagnostics.count("keyframe_results_unasked")  # e.g. after its timeout
            return
        merged = None
        try:
            missing = [k for k in ("correspondences", "candidates", "inliers") if k not in group.items]
            if missing:
                raise NodeInputError(f"keyframe {stamp}: no {' or '.join(missing)} within the sync bounds "
                                     f"({group.reason})")
            corr = correspondences_from_table(
                decode_table(group.items["correspondences"], CORRESPONDENCE_DTYPE, CORRESPONDENCES),
                self.map_ids, CORRESPONDENCES)
            full = candidates_from_tables(decode_table(group.items["candidates"], CANDIDATE_DTYPE, KEYFRAME_CANDIDATES),
                                          decode_table(group.items["inliers"], INLIER_DTYPE, KEYFRAME_INLIERS),
                                          self.map_ids)
            if [c.map_id for c in full] != self.map_ids:
                raise NodeInputError(f"{KEYFRAME_CANDIDATES} at {stamp}: rows for maps {[c.map_id for c in full]}, "
                                     f"expected one per map in order {self.map_ids}")
            done = self._control.on_result(stamp, full)
            merged = done.candidates
            if done.request is not None:  # owed: asked for the newest frame taken, before the tracks are re-seeded
                newest = self._newest_taken(done.request.stamp_ns)
                if newest is None:
                    self._control.give_up(done.request.stamp_ns)
                    self.diagnostics.error("keyframe", f"owed keyframe {done.request.stamp_ns} is not the newest "
                                                       "frame taken; not asked")
                else:
                    self.diagnostics.count("keyframes_asked_on_result")
                    self._ask(done.request, *newest, time.perf_counter())
            with self.diagnostics.stage("reseed"):
                done = self._control.reseed(done, corr, self.rig(), self._tracker)
            if done.reseed_error is not None:
                raise NodeInputError(done.reseed_error)
            self.diagnostics.count("keyframes_done")
            self.diagnostics.add_time("keyframe_delay", (self._steady.now().nanoseconds - req.asked_ns) / _NS)
            self.diagnostics.count("keyframe_frames_carried", done.frames_carried)
        except PIPELINE_ERRORS as err:
            self.diagnostics.error("keyframe", err)
            if merged is None:
                self._control.give_up(stamp)
        if req.hold:
            self._release(req, merged if merged is not None else req.tracked.candidates)

    def _newest_taken(self, stamp: int) -> tuple[str, TrackedFrame] | None:
        """Frame id and tracked frame of the newest frame taken if it is `stamp` (an owed keyframe's), else None."""
        if self._newest is None or self._newest[1].stamp_ns != stamp:
            return None
        return self._newest

    def _give_up(self, req: _Request, why: str) -> None:
        self._requests.pop(req.stamp_ns, None)
        self._control.give_up(req.stamp_ns)
        self.diagnostics.count("keyframe_timeouts")
        self.diagnostics.error("keyframe", f"keyframe {req.stamp_ns}: {why}; its tracked candidates stand")
        if req.hold:
            self._release(req, req.tracked.candidates)

    def _release(self, req: _Request, candidates: Sequence[Candidate]) -> None:
        """Publish a held keyframe, then the frames that waited behind it (until the next held keyframe)."""
        if self._held is not req:
            return
        self._held = None
        self._publish(req.stamp_ns, req.frame_id, candidates, req.tracked.consecutive, tracks=True)
        self.diagnostics.add_time("total", time.perf_counter() - req.t_frame)
        self._drain()

    def _on_timer(self) -> None:
        now = self._steady.now().nanoseconds
        if self._rig_wait is not None and now - self._rig_wait[1] > self.frames.core.config.timeout_ns:
            group, self._rig_wait = self._rig_wait[0], None
            self._take(group)  # fails for every map: no camera info
            self._drain()
        for req in [r for r in self._requests.values() if now - r.asked_ns > self._kf_timeout_ns]:
            self._give_up(req, f"no full result within keyframe_timeout_s={self._kf_timeout_ns / _NS:g} s")


def main(args: Sequence[str] | None = None) -> int:
    """Entry point of `cyberloc_pnp`."""
    ensure_host_local_dds()
    return run_node(PnPNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
