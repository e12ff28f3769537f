"""`cyberloc_pnp`: one pose candidate per map from each frame's 2D-3D correspondences.

Subscribes ``/cyberloc/correspondences`` and ``/cyberloc/retrieval`` (joined by stamp; a frame
whose retrieval does not come within ``sync_timeout_s``, or never will (the retrieval stream has
passed it, e.g. the retrieval process was down), is solved without it: maps with nothing
retrieved then fail as "too few 2D-3D matches" instead of "no retrieval match"), and
``/cam0/camera_info`` + ``/cam1/camera_info`` for the rig. Publishes, with the frame's header,
``/cyberloc/candidates`` (one row per map, failures included) and ``/cyberloc/candidate_inliers``.
A frame that cannot be solved (no rig yet, undecodable table) gets a failed row for every map.
"""
from __future__ import annotations

import time
from typing import Any, Sequence

import numpy as np
from sensor_msgs.msg import CameraInfo, PointCloud2

from cyberloc_ros.camera import StereoRig
from cyberloc_ros.dds import ensure_host_local_dds
from cyberloc_ros.localization import solve_candidates
from cyberloc_ros.nodes.common import (
    PipelineNode,
    PIPELINE_ERRORS,
    NodeInputError,
    StampSync,
    correspondences_from_table,
    declare_input_qos,
    declare_localization_config,
    declare_maps,
    decode_table,
    publish_table,
    retrieval_from_table,
    run_node,
)
from cyberloc_ros.records import Candidate
from cyberloc_ros.sync import SyncGroup
from cyberloc_ros.tables import (
    CANDIDATE_INLIERS,
    CANDIDATES,
    CORRESPONDENCE_DTYPE,
    CORRESPONDENCES,
    INFO0,
    INFO1,
    RETRIEVAL,
    RETRIEVAL_DTYPE,
    candidates_to_tables,
)
from msg_bridges import BridgeError, camera_info_to_pinhole, camera_infos_to_stereo_rig, header_stamp_ns

__all__ = ["PnPNode", "main"]


class PnPNode(PipelineNode):
    """Solves every map's pose candidate (RANSAC-PnP per kind, merged) for each frame."""

    NODE_NAME = "cyberloc_pnp"

    def _setup(self) -> None:
        self.maps = declare_maps(self)
        self.map_ids = [m.map_id for m in self.maps]
        self.config = declare_localization_config(
            self, ("use_stereo_generalized", "min_inliers", "pnp_max_reprojection_error_px"))
        qos = declare_input_qos(self)
        self.diagnostics = self.declare_diagnostics()
        self.sync = StampSync(self, ("correspondences", "retrieval"), self._on_frame, self.diagnostics)
        self._infos: dict[int, CameraInfo] = {}
        self._info_keys: dict[int, tuple] = {}
        self._rig: StereoRig | None = None
        self._rig_stale = False
        self._candidates_pub = self.create_publisher(PointCloud2, CANDIDATES, qos.table)
        self._inliers_pub = self.create_publisher(PointCloud2, CANDIDATE_INLIERS, qos.table)
        self.create_subscription(PointCloud2, CORRESPONDENCES, lambda m: self._add("correspondences", m), qos.table)
        self.create_subscription(PointCloud2, RETRIEVAL, lambda m: self._add("retrieval", m), qos.table)
        self.create_subscription(CameraInfo, INFO0, lambda m: self._on_info(0, m), qos.image)
        self.create_subscription(CameraInfo, INFO1, lambda m: self._on_info(1, m), qos.image)

    def _add(self, key: str, msg: Any) -> None:
        try:
            stamp = header_stamp_ns(msg.header)
        except BridgeError as err:
            self.diagnostics.error(f"stamp_{key}", err)
            return
        self.sync.add(key, stamp, msg)

    def _on_info(self, index: int, msg: CameraInfo) -> None:
        # CameraInfo comes with every image: rebuild the rig only when the calibration changes.
        key = (tuple(msg.k), tuple(msg.p), tuple(msg.d), msg.width, msg.height)
        if self._info_keys.get(index) != key:
            self._infos[index], self._info_keys[index] = msg, key
            self._rig_stale = True

    def rig(self) -> StereoRig:
        """The rig of the latest camera infos (cam0 alone when not solving the generalized camera)."""
        if self._rig_stale:
            try:
                if self.config.use_stereo_generalized and 1 in self._infos and 0 in self._infos:
                    self._rig = camera_infos_to_stereo_rig(self._infos[0], self._infos[1])
                elif 0 in self._infos and not self.config.use_stereo_generalized:
                    cam0 = camera_info_to_pinhole(self._infos[0])
                    self._rig = StereoRig(cam0=cam0, cam1=cam0, cam1_from_cam0=np.eye(4))
            except BridgeError as err:
                self.diagnostics.error("camera_info", err)  # keep the previous rig
            self._rig_stale = False
        if self._rig is None:
            need = "/cam0/camera_info and /cam1/camera_info" if self.config.use_stereo_generalized else INFO0
            raise NodeInputError(f"no valid {need} received yet; cannot solve PnP")
        return self._rig

    def _on_frame(self, group: SyncGroup) -> None:
        t0 = time.perf_counter()
        stamp = group.stamp_ns
        frame_id = next(iter(group.items.values())).header.frame_id
        try:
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
                candidates = solve_candidates(corr, self.rig(), self.maps, self.config, retrieval=retrieval)
        except PIPELINE_ERRORS as err:
            self.diagnostics.error("frame", err)
            candidates = [Candidate(map_id=i, world_from_cam0=None, failure=f"other: {err}") for i in self.map_ids]
        rows, inliers = candidates_to_tables(candidates, self.map_ids)
        publish_table(self._candidates_pub, rows, stamp, frame_id)
        publish_table(self._inliers_pub, inliers, stamp, frame_id)
        self.diagnostics.count("frames_out")
        self.diagnostics.count("candidates_ok", int(rows["ok"].sum()))
        self.diagnostics.add_time("total", time.perf_counter() - t0)


def main(args: Sequence[str] | None = None) -> int:
    """Entry point of `cyberloc_pnp`."""
    ensure_host_local_dds()
    return run_node(PnPNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
