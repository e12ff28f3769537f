"""`cyberloc_matcher`: 2D-3D correspondences of each query frame with its retrieved frames, and k-1 -> k tracks.

Subscribes ``/cyberloc/features`` and ``/cyberloc/retrieval`` (from the retrieval node) and, for
the generalized camera, ``/cam1/image_rect`` (its features are extracted here), joined by stamp
(bounded buffers, ``sync_timeout_s``); ``/cam0/camera_info`` gives the camera of the tracks'
epipolar filter. Publishes, with the frame's header, ``/cyberloc/correspondences`` and
``/cyberloc/tracks`` (cam0 matches with the previous frame; empty for the first frame, after a
failure or a time jump). A frame missing features or retrieval gives empty tables; one missing
its cam1 image is matched with cam0 only; both are counted on ``/diagnostics``.

Tracking mode (``tracking`` true): only keyframes are matched, the frames the pnp node asks for
on ``/cyberloc/keyframes``; the request's prior pose per map guides the matching (nearest
retrieved frames, radius-restricted search; the rig comes from both camera infos). The keyframe's
full candidates are solved here too (RANSAC-PnP gated by the prior), so the pnp node never
stops tracking for a keyframe: ``/cyberloc/keyframe_candidates`` + ``/cyberloc/keyframe_inliers``
(tables as ``/cyberloc/candidates``; failed rows when the frame could not be solved) go with the
correspondences. ``/cyberloc/tracks`` is the pnp node's (from optical flow), not published here.
"""
from __future__ import annotations

import time
from typing import Any, Sequence

import numpy as np
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import CameraInfo, Image, PointCloud2

from cyberloc_ros.camera import PinholeCamera
from cyberloc_ros.dds import ensure_host_local_dds
from cyberloc_ros.features import make_extractor, preprocess
from cyberloc_ros.localization import (
    QueryFeatures,
    localize_keyframe,
    make_query_features,
    match_consecutive,
    match_to_maps,
    uses_cam1,
)
from cyberloc_ros.records import Candidate
from cyberloc_ros.nodes.common import (
    ImageCheck,
    PipelineNode,
    PIPELINE_ERRORS,
    NodeInputError,
    StampSync,
    correspondences_to_table,
    declare_input_qos,
    declare_localization_config,
    declare_maps,
    declare_tracking,
    RigFromInfos,
    decode_table,
    publish_table,
    retrieval_from_table,
    run_node,
    subscribe_table,
    warm_up,
)
from cyberloc_ros.sync import SyncGroup
from cyberloc_ros.sync import StampGate
from cyberloc_ros.tables import (
    CORRESPONDENCE_DTYPE,
    CORRESPONDENCES,
    FEATURES,
    IMAGE1,
    INFO0,
    INFO1,
    KEYFRAME_CANDIDATES,
    KEYFRAME_DTYPE,
    KEYFRAME_INLIERS,
    KEYFRAMES,
    RETRIEVAL,
    RETRIEVAL_DTYPE,
    TRACK_DTYPE,
    TRACKS,
    TableLimits,
    candidates_to_tables,
    features_from_table,
    prior_from_table,
    tracks_to_table,
)
from msg_bridges import BridgeError, camera_info_to_pinhole, msg_stamp_ns, image_to_numpy

__all__ = ["MatcherNode", "main"]


class MatcherNode(PipelineNode):
    """Matches each frame's features with its retrieved database frames and with the previous frame."""

    NODE_NAME = "cyberloc_matcher"

    def _setup(self) -> None:
        self.maps = declare_maps(self)
        self.config = declare_localization_config(
            self, ("max_keypoints", "match_ratio", "use_stereo_generalized", "keyframe_stereo", "consecutive_ratio",
                   "consecutive_epipolar_px", "min_inliers", "pnp_max_reprojection_error_px",
                   "unguided_keyframe_top_k", "unguided_keyframe_stop_inliers"))
        qos = declare_input_qos(self)
        self.diagnostics = self.declare_diagnostics()
        self._stereo = self.config.use_stereo_generalized
        self.tracking = declare_tracking(self) is not None
        keys = ("features", "retrieval", *(("keyframe",) if self.tracking else ()),
                *(("image1",) if self._stereo else ()))
        self.sync = StampSync(self, keys, self._on_frame, self.diagnostics)
        self._gate1 = StampGate()
        self._extractor = make_extractor(self.config.features) if self._stereo else None
        self._camera0: PinholeCamera | None = None
        self._previous: QueryFeatures | None = None
        self._correspondences_pub = self.create_publisher(PointCloud2, CORRESPONDENCES, qos.table)
        self._tracks_pub = None if self.tracking else self.create_publisher(PointCloud2, TRACKS, qos.table)
        self.rigs = RigFromInfos(self.diagnostics, self._stereo)
        warm_up(self, self.maps, self.config, self.diagnostics, extractor=self._extractor, match=True)
        # the caps of the graph (MAX_KEYPOINTS), not this node's max_keypoints: the retrieval node may keep more
        limits = TableLimits.of_maps(self.maps)
        self._image1_check = ImageCheck(IMAGE1)
        if self.tracking:
            subscribe_table(self, self.diagnostics, KEYFRAMES, limits, lambda m: self._add("keyframe", m), qos.table)
            self._kf_candidates_pub = self.create_publisher(PointCloud2, KEYFRAME_CANDIDATES, qos.table)
            self._kf_inliers_pub = self.create_publisher(PointCloud2, KEYFRAME_INLIERS, qos.table)
        if self.tracking or self._stereo:
            self.create_subscription(CameraInfo, INFO1, self._on_info1, qos.image)
        subscribe_table(self, self.diagnostics, FEATURES, limits, lambda m: self._add("features", m), qos.table)
        subscribe_table(self, self.diagnostics, RETRIEVAL, limits, lambda m: self._add("retrieval", m), qos.table)
        if self._stereo:  # raw: checked from its CDR fields before its pixels are copied
            self.create_subscription(Image, IMAGE1, self._on_raw_image1, qos.image, raw=True)
        self.create_subscription(CameraInfo, INFO0, self._on_info0, qos.image)

    def _add(self, key: str, msg: Any) -> None:
        try:
            stamp = msg_stamp_ns(msg.header)
        except BridgeError as err:
            self.diagnostics.error(f"stamp_{key}", err)
            return
        self.sync.add(key, stamp, msg)

    def _on_raw_image1(self, raw: bytes) -> None:
        layout, err = self._image1_check.check(raw)
        if err is not None:  # the frame goes on with cam0 only
            self.diagnostics.reject(IMAGE1, err)
            return
        stamp = layout.stamp_ns
        if (reason := self._gate1.admit(stamp)) is not None:
            self.diagnostics.count("rejected_stamp")  # as the retrieval node does for cam0 (StampGate)
            self.diagnostics.error("stamp_image1", reason)
            return
        try:
            msg = deserialize_message(raw, Image)
        except (RuntimeError, ValueError, TypeError) as exc:  # rclpy raises untyped errors for bad CDR
            self.diagnostics.reject(IMAGE1, exc, "cdr")
            return
        self.sync.add("image1", stamp, msg)

    def _on_info0(self, msg: CameraInfo) -> None:
        try:
            camera = camera_info_to_pinhole(msg)
        except BridgeError as err:
            self.diagnostics.reject(INFO0, err)
            return
        self.rigs.on_info(0, msg)
        self._camera0 = camera

    def _on_info1(self, msg: CameraInfo) -> None:
        self.rigs.on_info(1, msg)  # rejects (and counts) an invalid one
        self._image1_check.on_camera_info(msg)

    def _on_frame(self, group: SyncGroup) -> None:
        if self.tracking and "keyframe" not in group.items:
            self.diagnostics.count("frames_not_keyframe")  # tracked by the pnp node, not matched here
            return
        t0 = time.perf_counter()
        stamp = group.stamp_ns
        frame_id = next(iter(group.items.values())).header.frame_id
        corr = np.zeros(0, CORRESPONDENCE_DTYPE)
        qf = None
        candidates: list[Candidate] | None = None
        try:
            if "features" not in group.items or "retrieval" not in group.items:
                raise NodeInputError(f"frame {stamp}: no {' or '.join(group.missing)} within the sync bounds "
                                     f"({group.reason})")
            cam0 = features_from_table(group.items["features"].table, FEATURES)
            retrieval = retrieval_from_table(decode_table(group.items["retrieval"], RETRIEVAL_DTYPE, RETRIEVAL),
                                             self.maps, RETRIEVAL)
            cam1 = None
            if uses_cam1(self.config, keyframe=self.tracking):
                with self.diagnostics.stage("features_cam1"):
                    cam1 = self._cam1_features(group)
            else:
                self.diagnostics.count("keyframes_cam0_only")  # keyframe_stereo is off
            qf = make_query_features(stamp, cam0, cam1, self.maps, with_vlad=False)  # retrieval was done
            prior, rig = self._prior(group)
            if self.tracking:  # a keyframe: matched and solved here (unguided, map by map until one is solved)
                solved = localize_keyframe(qf, retrieval, self.maps, rig or self.rigs.rig(), self.config, prior)
                self.diagnostics.add_time("matching", solved.matching_s)
                self.diagnostics.add_time("pnp", solved.solving_s)
                corr = correspondences_to_table(solved.correspondences)
                candidates = solved.candidates
            else:
                with self.diagnostics.stage("matching"):
                    matches = match_to_maps(qf, retrieval, self.maps, self.config, prior_world_from_cam0=prior,
                                            rig=rig)
                    corr = correspondences_to_table(matches)
        except PIPELINE_ERRORS as err:
            self.diagnostics.error("frame", err)
            candidates = [Candidate(map_id=m.map_id, world_from_cam0=None, failure=f"other: {err}") for m in self.maps]
        publish_table(self._correspondences_pub, corr, stamp, frame_id)
        if self.tracking:
            rows, inliers = candidates_to_tables(candidates, [m.map_id for m in self.maps])
            publish_table(self._kf_candidates_pub, rows, stamp, frame_id)
            publish_table(self._kf_inliers_pub, inliers, stamp, frame_id)
        if self._tracks_pub is not None:
            tracks = self._tracks(qf, stamp)
            self._previous = qf
            publish_table(self._tracks_pub, tracks, stamp, frame_id)
        self.diagnostics.count("frames_out")
        self.diagnostics.add_time("total", time.perf_counter() - t0)

    def _prior(self, group: SyncGroup) -> tuple[dict[str, np.ndarray] | None, Any]:
        """A keyframe request's prior poses (None without a request or an empty one) and the rig to use them."""
        if "keyframe" not in group.items:
            return None, None
        prior = prior_from_table(decode_table(group.items["keyframe"], KEYFRAME_DTYPE, KEYFRAMES),
                                 [m.map_id for m in self.maps], KEYFRAMES)
        if not prior:
            return None, None
        try:
            return prior, self.rigs.rig()
        except NodeInputError as err:  # no camera infos yet: match unguided
            self.diagnostics.error("prior", err)
            return None, None

    def _cam1_features(self, group: SyncGroup) -> Any:
        """cam1 features for the generalized camera, or None (mono) when the image is missing or bad."""
        if not self._stereo:
            return None
        msg = group.items.get("image1")
        if msg is None:
            self.diagnostics.count("frames_without_cam1")
            return None
        try:
            return self._extractor.extract(preprocess(image_to_numpy(msg), self.config.features.preprocess))
        except PIPELINE_ERRORS as err:
            self.diagnostics.error("image1", err)
            return None

    def _tracks(self, qf: QueryFeatures | None, stamp: int) -> np.ndarray:
        """cam0 matches previous -> this frame, empty without a usable previous frame."""
        prev = self._previous
        if qf is None or prev is None:
            return np.zeros(0, TRACK_DTYPE)
        if prev.stamp_ns >= stamp:
            self.diagnostics.count("time_jumps")
            return np.zeros(0, TRACK_DTYPE)
        if self._camera0 is None and self.config.consecutive_epipolar_px is not None:
            self.diagnostics.count("tracks_without_epipolar_check")  # no /cam0/camera_info yet
        try:
            with self.diagnostics.stage("tracks"):
                return tracks_to_table(match_consecutive(prev, qf, self.config, camera=self._camera0))
        except PIPELINE_ERRORS as err:
            self.diagnostics.error("tracks", err)
            return np.zeros(0, TRACK_DTYPE)


def main(args: Sequence[str] | None = None) -> int:
    """Entry point of `cyberloc_matcher`."""
    ensure_host_local_dds()
    return run_node(MatcherNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
