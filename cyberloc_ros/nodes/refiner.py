"""Refiner node: EM fixed-lag refinement of the selected poses with the SLAM odometry; publishes /cyberloc/pose.

Subscribes ``/cyberloc/selected`` + ``/cyberloc/selected_inliers`` + ``/cyberloc/tracks`` (joined by
stamp), ``/slam/odometry`` and ``/cam0/camera_info``. Publishes, for every frame it can refine,
``/cyberloc/pose`` (geometry_msgs/PoseWithCovarianceStamped, frame ``map``, stamp = the image's,
RELIABLE, ROS-order covariance: parameter ``covariance``, see ``RefineConfig``), ``/cyberloc/odometry``
(nav_msgs/Odometry), ``/cyberloc/path`` (nav_msgs/Path); for every frame ``/cyberloc/frame_done``
(std_msgs/Header, frame_id "ok" or "no_pose: <reason>": the replay's back-pressure ack); and
``/diagnostics``. Frames refined before their segment's first global pose (the drive's first
seconds, until the first keyframe's result) get their poses, chained back from it by the odometry,
as soon as it exists: published then on ``/cyberloc/pose`` and ``/cyberloc/path`` with their own
stamps, oldest first, before the current frame's (parameter ``backfill``; counted as
``backfilled``; no ``/tf``). The odometry's scale error is estimated from global poses at least
5 m apart and corrected, in the window's links too (parameter ``estimate_odometry_scale``; diagnostics
``odometry_scale``). In the real-time graph it also takes each keyframe's full result
(``/cyberloc/keyframe_candidates`` + ``/cyberloc/keyframe_inliers``), which comes several frames
after its own: the candidate with the most inliers within ``late_keyframe_gate_m`` of that frame's
estimate becomes its global pose in the window (parameter ``late_keyframes``; counted as
``late_keyframes_used``), so the next frames' poses are refined with it; each such result also
checks the pose published for its frame, and the published covariances are scaled per camera axis
by what those innovations show (parameter ``calibrate_covariance``; diagnostics
``covariance_scale_xyz``, :class:`~cyberloc_ros.online_refiner.CovarianceScale`). 2D-2D tracks that
disagree with the odometry's own step (Sampson distance over ``odometry_epipolar_gate_px``) are
dropped first (diagnostics ``tracks_gated_by_odometry``). The body frame is
``cam0`` by default, or ``base_link`` (any name) through the static ``base_from_cam0`` extrinsic.
With ``publish_tf`` and tf2_msgs importable, ``map -> odom``
goes on ``/tf`` as robot_localization / AMCL do. Received tables, odometry and camera infos are
checked before use (``nodes.common``); the graph's ``maps`` parameter, when given, only bounds the
map indices of received tables (the maps are not opened here).
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node
from rclpy.parameter import Parameter

from cyberloc_ros.dds import ensure_host_local_dds
from cyberloc_ros.geometry import check_transform, invert_transform
from cyberloc_ros.nodes.common import (
    PIPELINE_ERRORS,
    Diagnostics,
    NodeConfigError,
    StampSync,
    declare_input_qos,
    declare_parameter,
    decode_table,
    run_node,
    subscribe_table,
)
from cyberloc_ros.online_refiner import OnlineRefiner, OnlineRefinerConfig
from cyberloc_ros.records import Candidate
from cyberloc_ros.refinement import COVARIANCE_METHODS, RefineConfig, RefineError
from cyberloc_ros.refinement import PRESETS as REFINE_PRESETS
from cyberloc_ros.sync import SyncGroup
from msg_bridges import (
    BridgeError,
    OdometryRecord,
    StampedPoseWithCovariance,
    TableMessage,
    camera_info_to_pinhole,
    make_header,
    odometry_to_record,
    record_to_odometry,
    record_to_pose_with_covariance_stamped,
    transform_to_pose,
)
from cyberloc_ros.tables import (
    CANDIDATE_DTYPE,
    FRAME_DONE,
    INFO0,
    INLIER_DTYPE,
    KEYFRAME_CANDIDATES,
    KEYFRAME_INLIERS,
    ODOMETRY,
    POSE,
    POSE_ODOMETRY,
    POSE_PATH,
    SELECTED,
    SELECTED_DTYPE,
    SELECTED_INLIERS,
    TF,
    TRACKS,
    TRACK_DTYPE,
    TableLimits,
    candidates_from_tables,
    selected_from_tables,
    tracks_from_table,
)

__all__ = ["RefinerNode", "body_pose_and_covariance", "main"]

MAP_FRAME = "map"


def body_pose_and_covariance(map_from_cam0: np.ndarray, cov_ros: np.ndarray | None,
                             base_from_cam0: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """Pose and ROS-order covariance of the body (base) frame from those of cam0 (static extrinsic)."""
    cam0_from_base = invert_transform(base_from_cam0)
    map_from_base = map_from_cam0 @ cam0_from_base
    if cov_ros is None:
        return map_from_base, None
    lever = map_from_cam0[:3, :3] @ cam0_from_base[:3, 3]
    jac = np.eye(6)
    jac[:3, 3:] = -np.array([[0, -lever[2], lever[1]], [lever[2], 0, -lever[0]], [-lever[1], lever[0], 0]])
    return map_from_base, jac @ cov_ros @ jac.T


class RefinerNode(Node):
    """Thin wiring around :class:`cyberloc_ros.online_refiner.OnlineRefiner`."""

    def __init__(self, **kwargs: object) -> None:
        super().__init__("cyberloc_refiner", **kwargs)
        from geometry_msgs.msg import PoseWithCovarianceStamped
        from nav_msgs.msg import Odometry, Path
        from sensor_msgs.msg import CameraInfo
        from std_msgs.msg import Header

        variant = declare_parameter(self, "variant", "PGBA", "refinement variant: PGO, PGO_2D2D, PGO_2D3D or PGBA")
        window = declare_parameter(self, "window", 30, "fixed-lag window (frames)")
        self.body_frame = declare_parameter(self, "body_frame", "cam0", "published body frame (cam0 or base_link)")
        extr = declare_parameter(self, "base_from_cam0", [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0,
                                                          0.0, 0.0, 0.0, 0.0, 1.0],
                                 "static extrinsic base_from_cam0, 16 values row-major (used unless body_frame=cam0)")
        self.publish_tf = declare_parameter(self, "publish_tf", False, "broadcast map -> odom on /tf (needs tf2_msgs)")
        self.path_length = declare_parameter(self, "path_length", 10000, "poses kept in /cyberloc/path")
        covariance = declare_parameter(self, "covariance", RefineConfig().covariance,
                                       "covariance of /cyberloc/pose: calibrated (noise levels from the residuals "
                                       "plus map error) or design (raw graph marginals)")
        if covariance not in COVARIANCE_METHODS:
            raise NodeConfigError(f"parameter 'covariance'={covariance!r}; choose one of "
                                  f"{', '.join(COVARIANCE_METHODS)}")
        presets = {"PGO": "pgo", "PGO_2D2D": "pgo_2d2d", "PGO_2D3D": "pgo_2d3d", "PGBA": "pgba_online"}
        if variant not in presets:
            raise NodeConfigError(f"parameter 'variant'={variant!r}; choose one of {', '.join(presets)}")
        try:
            self.base_from_cam0 = check_transform(np.asarray(extr, np.float64).reshape(4, 4), "base_from_cam0")
        except ValueError as err:
            raise NodeConfigError(f"parameter 'base_from_cam0': {err}") from err
        backfill = declare_parameter(self, "backfill", True,
                                     "publish the frames before a segment's first global pose once it exists "
                                     "(older stamps, once; their latency counts from their own image)")
        scale = declare_parameter(self, "estimate_odometry_scale", True,
                                  "correct the odometry's scale by map / odometry chords between distant global poses")
        late = declare_parameter(self, "late_keyframes", True,
                                 "use each keyframe's full result (it comes frames late in real time) as its "
                                 "frame's global pose in the window")
        gate = declare_parameter(self, "late_keyframe_gate_m", OnlineRefinerConfig().late_global_gate_m,
                                 "a late keyframe candidate farther than this from its frame's estimate is not used")
        calibrate = declare_parameter(self, "calibrate_covariance", True,
                                      "scale the published covariances by the factor the late keyframe results' "
                                      "innovations give (diagnostics covariance_scale_xyz); false: the raw marginals")
        noise = declare_parameter(self, "subtract_keyframe_noise", True,
                                  "calibrate_covariance: take the keyframe results' own scatter out of the "
                                  "innovations (diagnostics keyframe_noise_sigma_xyz_m)")
        epipolar = declare_parameter(self, "odometry_epipolar_gate_px", OnlineRefinerConfig().odometry_epipolar_gate_px,
                                     "drop 2D-2D tracks farther than this Sampson distance (px) from the odometry "
                                     "step's epipolar geometry (diagnostics tracks_gated_by_odometry); <= 0: keep all")
        try:
            self.config = OnlineRefinerConfig(refine=replace(REFINE_PRESETS[presets[variant]], covariance=covariance),
                                              window=int(window), late_global_gate_m=float(gate),
                                              backfill=bool(backfill), estimate_odometry_scale=bool(scale),
                                              calibrate_covariance=bool(calibrate),
                                              subtract_keyframe_noise=bool(noise),
                                              odometry_epipolar_gate_px=float(epipolar) if epipolar > 0 else None)
        except RefineError as err:
            raise NodeConfigError(f"refiner parameters: {err}") from err
        qos = declare_input_qos(self)
        self.diag = Diagnostics(self)
        # The graph's map list (not loaded here): only its length, to check the map indices of received tables.
        dirs = self.declare_parameter("maps", Parameter.Type.STRING_ARRAY, ParameterDescriptor(
            description="map directories of the graph (only their number is used here)")).value
        self.limits = TableLimits(num_maps=len(dirs) if dirs else None)
        self.refiner: OnlineRefiner | None = None
        self._tf_pub = self._make_tf_publisher() if self.publish_tf else None
        self.pub_pose = self.create_publisher(PoseWithCovarianceStamped, POSE, qos.table)
        self.pub_odom = self.create_publisher(Odometry, POSE_ODOMETRY, qos.table)
        self.pub_path = self.create_publisher(Path, POSE_PATH, qos.table)
        self.pub_done = self.create_publisher(Header, FRAME_DONE, qos.table)
        self._path: list = []
        self._pending_odom: list = []
        self._last_weight = float("nan")
        self._header_cls = Header
        self.diag.add_source(self._diag_values)
        self.sync = StampSync(self, ("selected", "inliers", "tracks"), self._on_group, self.diag, timeout_s=5.0,
                              capacity=50)
        self.create_subscription(CameraInfo, INFO0, self._on_info, qos.table)
        self.create_subscription(Odometry, ODOMETRY, self._on_odometry, qos.image)
        for key, topic in (("selected", SELECTED), ("inliers", SELECTED_INLIERS), ("tracks", TRACKS)):
            subscribe_table(self, self.diag, topic, self.limits, lambda m, k=key: self._on_table(k, m), qos.table)
        if late:
            self.keyframes = StampSync(self, ("candidates", "inliers"), self._on_keyframe, self.diag,
                                       label="sync_keyframe", timeout_param="keyframe_sync_timeout_s")
            for key, topic in (("candidates", KEYFRAME_CANDIDATES), ("inliers", KEYFRAME_INLIERS)):
                subscribe_table(self, self.diag, topic, self.limits,
                                lambda m, k=key: self.keyframes.add(k, m.stamp_ns, m), qos.table)

    def _make_tf_publisher(self) -> object | None:
        try:
            from tf2_msgs.msg import TFMessage
        except ImportError:
            self.get_logger().warning("publish_tf: tf2_msgs is not importable here; /tf is not published")
            return None
        return self.create_publisher(TFMessage, TF, 50)

    def _diag_values(self) -> dict[str, str]:
        out = {"last_weight": f"{self._last_weight:.3f}"}
        if self.refiner is not None:
            out["odometry_scale"] = f"{self.refiner.scale.value:.5f}"
            out["odometry_scale_samples"] = str(self.refiner.scale.samples)
            out["covariance_scale_xyz"] = " ".join(f"{v:.4g}" for v in self.refiner.covariance_scale.factors)
            out["covariance_scale_samples"] = str(self.refiner.covariance_scale.samples)
            kf = self.refiner.keyframe_scatter.variance
            if kf is not None:
                out["keyframe_noise_sigma_xyz_m"] = " ".join(f"{v:.4g}" for v in np.sqrt(kf))
            out["tracks_gated_by_odometry"] = str(self.refiner.gated_matches)
            out["track_pairs_gated_out"] = str(self.refiner.gated_pairs)
            out["relocalizations"] = str(self.refiner.relocalizations)  # restarts the global poses voted for
            out.update({k: f"{v:.4g}" for k, v in self.refiner.variance_factors.items()})
        return out

    def _on_info(self, msg: object) -> None:
        try:
            camera = camera_info_to_pinhole(msg)
        except BridgeError as err:
            self.diag.reject(INFO0, err)
            return
        if self.refiner is None:
            try:
                self.refiner = OnlineRefiner(camera, self.config)
            except PIPELINE_ERRORS as err:
                self.diag.error("camera_info", err)

    def _on_odometry(self, msg: object) -> None:
        try:
            rec = odometry_to_record(msg)
            if rec.stamp_ns == 0:
                raise BridgeError(f"{ODOMETRY}: header stamp is zero (not set)", reason="stamp")
        except BridgeError as err:
            self.diag.reject(ODOMETRY, err)
            return
        if self.refiner is None:  # odometry before the first camera_info: keep the latest few
            self._pending_odom = self._pending_odom[-200:] + [rec]
            return
        for r in self._pending_odom:
            self.refiner.add_odometry(r.stamp_ns, r.parent_from_child)
        self._pending_odom = []
        self.refiner.add_odometry(rec.stamp_ns, rec.parent_from_child)

    def _on_table(self, key: str, msg: TableMessage) -> None:
        self.sync.add(key, msg.stamp_ns, msg)

    def _selected(self, group: SyncGroup) -> Candidate | None:
        if "selected" not in group.items:
            raise ValueError("selection never arrived")
        row = decode_table(group.items["selected"], SELECTED_DTYPE, SELECTED)
        inl = (decode_table(group.items["inliers"], INLIER_DTYPE, SELECTED_INLIERS) if "inliers" in group.items
               else np.zeros(0, INLIER_DTYPE))
        return selected_from_tables(row, inl, limits=self.limits)

    def _on_keyframe(self, group: SyncGroup) -> None:
        """A keyframe's full result, frames after its own: its frame's global pose in the window, if still there."""
        try:
            if self.refiner is None:
                return
            if "candidates" not in group.items or "inliers" not in group.items:
                raise ValueError(f"keyframe {group.stamp_ns}: {KEYFRAME_CANDIDATES} or {KEYFRAME_INLIERS} missing "
                                 f"({group.reason})")
            rows = decode_table(group.items["candidates"], CANDIDATE_DTYPE, KEYFRAME_CANDIDATES)
            inl = decode_table(group.items["inliers"], INLIER_DTYPE, KEYFRAME_INLIERS)
            n = int(rows["map"].max()) + 1 if len(rows) else 0
            cands = candidates_from_tables(rows, inl, [f"map{i}" for i in range(n)], KEYFRAME_CANDIDATES,
                                           KEYFRAME_INLIERS)
            used = self.refiner.add_late_global(group.stamp_ns, cands)
            self.diag.count("late_keyframes_used" if used is not None else "late_keyframes_unused")
        except (*PIPELINE_ERRORS, ValueError) as err:
            self.diag.error("keyframe", err)

    def _on_group(self, group: SyncGroup) -> None:
        stamp = group.stamp_ns
        status = "ok"
        try:
            if self.refiner is None:
                raise ValueError("no /cam0/camera_info received yet")
            selected = self._selected(group)
            tracks = None
            if "tracks" in group.items:
                tracks = tracks_from_table(decode_table(group.items["tracks"], TRACK_DTYPE, TRACKS), stamp)
            with self.diag.stage("refine"):
                result = self.refiner.add_frame(stamp, selected, tracks)
            self.diag.count("frames")
            self.diag.count("with_global_pose", int(result.had_global_pose))
            self.diag.count("resets", int(result.reset))
            pose = result.pose
            for early in result.backfill:  # frames before this segment's first global pose, oldest first
                if early.world_from_cam0 is not None:
                    self._publish(early.stamp_ns, early.world_from_cam0, early.covariance_ros, tf=False)
                    self.diag.count("backfilled")
            if pose.world_from_cam0 is None:
                status = f"no_pose: {pose.failure or 'not observable'}"
                self.diag.count("no_pose")
            else:
                self._publish(stamp, pose.world_from_cam0, pose.covariance_ros)
                self._last_weight = float(pose.weight)
        except (*PIPELINE_ERRORS, ValueError) as err:
            self.diag.error("frame", err)
            status = f"no_pose: {err}"
        done = self._header_cls()
        done.stamp.sec, done.stamp.nanosec = divmod(int(stamp), 1_000_000_000)
        done.frame_id = status
        self.pub_done.publish(done)

    def _publish(self, stamp: int, map_from_cam0: np.ndarray, cov: np.ndarray | None, *, tf: bool = True) -> None:
        from geometry_msgs.msg import PoseStamped

        body = self.body_frame
        pose, cov_b = (map_from_cam0, cov) if body == "cam0" else body_pose_and_covariance(map_from_cam0, cov,
                                                                                          self.base_from_cam0)
        cov_b = np.zeros((6, 6)) if cov_b is None else 0.5 * (cov_b + cov_b.T)
        self.pub_pose.publish(record_to_pose_with_covariance_stamped(StampedPoseWithCovariance(
            stamp_ns=stamp, parent_frame=MAP_FRAME, child_frame=body, parent_from_child=pose, covariance_ros=cov_b)))
        self.pub_odom.publish(record_to_odometry(OdometryRecord(
            stamp_ns=stamp, parent_frame=MAP_FRAME, child_frame=body, parent_from_child=pose,
            pose_covariance_ros=cov_b, linear_velocity=np.zeros(3), angular_velocity=np.zeros(3),
            twist_covariance_ros=np.zeros((6, 6)))))
        ps = PoseStamped(header=make_header(stamp, MAP_FRAME), pose=transform_to_pose(pose))
        self._path = (self._path + [ps])[-int(self.path_length):]
        from nav_msgs.msg import Path

        self.pub_path.publish(Path(header=make_header(stamp, MAP_FRAME), poses=self._path))
        if tf and self._tf_pub is not None and self.refiner is not None:
            odo = self.refiner.odometry_at(stamp)
            if odo is not None:
                self._publish_tf(stamp, map_from_cam0 @ invert_transform(odo))

    def _publish_tf(self, stamp: int, map_from_odom: np.ndarray) -> None:
        from geometry_msgs.msg import TransformStamped, Vector3
        from tf2_msgs.msg import TFMessage

        p = transform_to_pose(map_from_odom)
        tf = TransformStamped(header=make_header(stamp, MAP_FRAME), child_frame_id="odom")
        tf.transform.translation = Vector3(x=p.position.x, y=p.position.y, z=p.position.z)
        tf.transform.rotation = p.orientation
        self._tf_pub.publish(TFMessage(transforms=[tf]))  # type: ignore[union-attr]


def main(args: list[str] | None = None) -> int:
    """Entry point ``cyberloc_refiner``."""
    ensure_host_local_dds()
    return run_node(RefinerNode, args, on_exit=lambda n: n.sync.flush())  # type: ignore[attr-defined]


if __name__ == "__main__":
    raise SystemExit(main())
