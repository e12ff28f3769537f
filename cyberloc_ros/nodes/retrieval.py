"""`cyberloc_retrieval`: cam0 local features (extracted once per image) and top-K database frames per map.

Subscribes ``/cam0/image_rect``; publishes, with the image's header, ``/cyberloc/features``
(u, v, score, desc: RootSIFT x 255 as uint8, or float32 for ONNX extractors) and
``/cyberloc/retrieval`` (map, db_row, score; best first per map). The node is the graph's
entry: an image that is not one the graph can take (:class:`~cyberloc_ros.nodes.common.ImageCheck`:
undecodable CDR, unsupported encoding, a size above the cap or other than /cam0/camera_info's,
data not ``height * step`` bytes) is rejected before its stamp is looked at
(``rejected_cam0_image_rect_<reason>``), and an image whose stamp the
:class:`~cyberloc_ros.sync.StampGate` rejects (zero, repeated, out of order) is counted as
``rejected_stamp``; either yields nothing (the run's ledger applies the same checks). Every image
taken yields both messages (empty tables and a diagnostic when its frame could not be processed).

Tracking mode (``tracking`` true): only the frames the pnp node asks for on
``/cyberloc/keyframes`` are processed (images are held by stamp until asked for, or until the
request stream has passed them); a keyframe whose image never came (dropped, or rejected) is answered
with empty tables and a diagnostic, so the pnp node never waits in vain.
"""
from __future__ import annotations

import time
from typing import Sequence

import numpy as np
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import CameraInfo, Image, PointCloud2

from cyberloc_ros.dds import ensure_host_local_dds
from cyberloc_ros.features import make_extractor
from cyberloc_ros.localization import QueryFrame, extract_query_features, retrieve
from cyberloc_ros.nodes.common import (
    ImageCheck,
    PipelineNode,
    PIPELINE_ERRORS,
    declare_input_qos,
    declare_localization_config,
    declare_maps,
    declare_tracking,
    StampSync,
    features_to_table,
    publish_table,
    retrieval_to_table,
    NodeInputError,
    run_node,
    subscribe_table,
    warm_up,
)
from cyberloc_ros.sync import StampGate, SyncGroup
from cyberloc_ros.tables import (
    FEATURES,
    IMAGE0,
    INFO0,
    KEYFRAMES,
    RETRIEVAL,
    RETRIEVAL_DTYPE,
    TableLimits,
    features_dtype,
)
from msg_bridges import image_to_numpy

__all__ = ["RetrievalNode", "main"]


class RetrievalNode(PipelineNode):
    """Extracts the query's cam0 features and retrieves each map's most similar database frames."""

    NODE_NAME = "cyberloc_retrieval"

    def _setup(self) -> None:
        self.maps = declare_maps(self)
        self.config = declare_localization_config(self, ("top_k", "min_retrieval_similarity", "max_keypoints"))
        qos = declare_input_qos(self)
        self.diagnostics = self.declare_diagnostics()
        self._extractor = make_extractor(self.config.features)
        self._descriptor_size = int(self.maps[0].vocabulary.centroids.shape[1])
        self._quantize = self.config.features.extractor == "rootsift"
        self._no_features = np.zeros(0, features_dtype(self._descriptor_size, "u1" if self._quantize else "<f4"))
        self._features_pub = self.create_publisher(PointCloud2, FEATURES, qos.table)
        self._retrieval_pub = self.create_publisher(PointCloud2, RETRIEVAL, qos.table)
        self._gate = StampGate()
        self._image_check = ImageCheck(IMAGE0)
        self.tracking = declare_tracking(self) is not None
        warm_up(self, self.maps, self.config, self.diagnostics, extractor=self._extractor)  # before subscribing
        if self.tracking:  # images wait (by stamp) for the pnp node's keyframe requests
            self.sync = StampSync(self, ("image", "keyframe"), self._on_keyframe_group, self.diagnostics)
            subscribe_table(self, self.diagnostics, KEYFRAMES, TableLimits.of_maps(self.maps),
                            lambda m: self.sync.add_message("keyframe", m), qos.table)
        # raw: an image is checked from its CDR fields (ImageCheck) before its pixels are copied
        self.create_subscription(Image, IMAGE0, self._on_raw_image, qos.image, raw=True)
        self.create_subscription(CameraInfo, INFO0, self._on_info, qos.image)
        self.get_logger().info(f"retrieval over {len(self.maps)} maps ({', '.join(m.map_id for m in self.maps)}), "
                               f"top_k={self.config.top_k}")

    @property
    def _image_size(self) -> tuple[int, int] | None:
        """(width, height) of the latest valid /cam0/camera_info."""
        return self._image_check.size

    def _on_info(self, msg: CameraInfo) -> None:
        err = self._image_check.on_camera_info(msg)
        if err is not None:
            self.diagnostics.reject(INFO0, err)

    def _on_raw_image(self, raw: bytes) -> None:
        self.diagnostics.count("frames_in")
        layout, err = self._image_check.check(raw)
        if err is not None:  # before the stamp gate: a malformed image's stamp must not move it
            self.diagnostics.reject(IMAGE0, err)
            return
        stamp = layout.stamp_ns
        reason = self._gate.admit(stamp)
        if reason is not None:
            self.diagnostics.count("rejected_stamp")
            self.diagnostics.error("stamp", reason)
            return
        if self.tracking:
            self.sync.add("image", stamp, raw)
            return
        self._decode_and_process(raw, stamp)

    def _on_keyframe_group(self, group: SyncGroup) -> None:
        if "keyframe" not in group.items:
            self.diagnostics.count("frames_not_keyframe")
            return
        self.diagnostics.count("keyframes")
        if "image" not in group.items:
            self.diagnostics.error("keyframe", f"keyframe {group.stamp_ns}: its {IMAGE0} image was not received "
                                               f"({group.reason}); answered with empty tables")
            self._publish_empty(group.stamp_ns, group.items["keyframe"].header.frame_id)
            return
        self._decode_and_process(group.items["image"], group.stamp_ns)

    def _decode_and_process(self, raw: bytes, stamp: int) -> None:
        try:
            msg = deserialize_message(raw, Image)
        except (RuntimeError, ValueError, TypeError) as err:  # rclpy raises untyped errors for bad CDR
            self.diagnostics.error("undecodable", f"{IMAGE0} at {stamp} ns: {len(raw)}-byte CDR: {err}")
            self._publish_empty(stamp, "")
            return
        self._on_image(msg, stamp)

    def _publish_empty(self, stamp: int, frame_id: str) -> None:
        publish_table(self._features_pub, self._no_features, stamp, frame_id)
        publish_table(self._retrieval_pub, np.zeros(0, RETRIEVAL_DTYPE), stamp, frame_id)
        self.diagnostics.count("frames_out")

    def _on_image(self, msg: Image, stamp: int) -> None:
        t0 = time.perf_counter()
        try:
            if self._image_size is not None and (int(msg.width), int(msg.height)) != self._image_size:
                raise NodeInputError(f"{IMAGE0} at {stamp} ns is {msg.width}x{msg.height} but "
                                     f"{INFO0} says {self._image_size[0]}x{self._image_size[1]}")
            image = np.ascontiguousarray(image_to_numpy(msg))
            qf = extract_query_features(QueryFrame(stamp_ns=stamp, image0=image), self.maps, self.config,
                                        extractor=self._extractor)
            features = features_to_table(qf.cam0, self._descriptor_size, self._quantize)
            retrieval = retrieve(qf, self.maps, self.config)
            rows = retrieval_to_table(retrieval)
            self.diagnostics.add_time("features", qf.timings_s.get("features", 0.0))
            self.diagnostics.add_time("vlad", qf.timings_s.get("vlad", 0.0))
            self.diagnostics.add_time("retrieval", sum(r.time_s for r in retrieval))
        except PIPELINE_ERRORS as err:
            features, rows = self._no_features, np.zeros(0, RETRIEVAL_DTYPE)
            self.diagnostics.error("frame", err)
        publish_table(self._features_pub, features, stamp, msg.header.frame_id)
        publish_table(self._retrieval_pub, rows, stamp, msg.header.frame_id)
        self.diagnostics.count("frames_out")
        self.diagnostics.add_time("total", time.perf_counter() - t0)


def main(args: Sequence[str] | None = None) -> int:
    """Entry point of `cyberloc_retrieval`."""
    ensure_host_local_dds()
    return run_node(RetrievalNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
