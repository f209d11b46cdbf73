"""``localizer``: the BiLoc localizer node (``ros2 run biloc_ros localizer``), a thin rclpy layer over
:class:`biloc_core.inference.OnlineLocalizer`.

A managed (lifecycle) node ``biloc_localizer``: ``configure`` reads the parameters and loads the model, ``activate``
starts localizing, ``deactivate`` stops, ``cleanup`` unloads; with ``autostart`` (default) it configures and activates
itself, and a model that does not load ends the process with one ``localizer: error: ...`` line and exit code 2 (with
``autostart: false`` the configure transition returns FAILURE instead).

Topics (relative names, remappable):

- in: ``velodyne_points`` (sensor_msgs/PointCloud2, a ``raw=True`` subscription; ``cloud_reliability`` picks its
  QoS: ``auto`` = reliable while every matched publisher is reliable, best effort otherwise, re-checked every second);
  ``/tf_static`` (the base -> sensor extrinsic) and, for ``tf_mode: map_to_odom``, ``/tf`` (odom -> base);
- out: ``pose`` (PoseWithCovarianceStamped: stamp = the cloud's, frame = ``global_frame``, the pose of ``base_frame``,
  the K hypotheses' covariance), ``pose_hypotheses`` (PoseArray), ``odom`` (nav_msgs/Odometry, ``publish_odom``),
  ``/tf`` (``publish_tf``), ``/diagnostics`` (~1 Hz on the steady clock, also under sim time); service ``~/reset``
  (std_srvs/Trigger: the next scan starts a new window).

Load: the subscription callback only queues the received bytes for ONE worker thread and returns. The worker takes
the scans oldest first and encodes each (``push(..., decode=False)``: the window has no holes), decoding only when no
newer scan waits; a scan pushed out of the short queue (:data:`PENDING_SCANS`) before it could even be encoded is
dropped as ``overload``. Parameters, lifecycle services, ``~/reset`` and diagnostics stay responsive meanwhile.

Bad input (undecodable CDR, missing fields, wrong datatypes, truncated data, inconsistent steps, a huge cloud, an
empty or all-NaN cloud, an unexpected frame_id, duplicate or out-of-order stamps) is dropped, counted by cause
(:mod:`biloc_ros.diagnostics`) and warned about at most every few seconds per cause. A sensor that does not fit the
model gets one ERROR and the diagnostics status ERROR; an ambiguous estimate is published with its (large)
covariance and status WARN. SIGINT / SIGTERM end the process with exit code 0 (:mod:`biloc_ros.signals`): the worker
is joined before the node is destroyed.
"""

from __future__ import annotations

import argparse
import sys
import textwrap
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn

from biloc_core.errors import BilocError, ModelFileError
from biloc_core.inference import (
    DropReason,
    Estimate,
    LocalizerSettings,
    NoEstimate,
    OnlineLocalizer,
    setting_specs,
)
from biloc_core.inference.stamps import StampCorrection
from biloc_ros import params, rawmsg, signals, transforms
from biloc_ros.cloud_input import MalformedCloud, decode_points, read_header
from biloc_ros.diagnostics import ERROR, LEVEL_NAMES, OK, WARN, NodeStats, Status, WarnThrottle, diagnostic_array

NODE_NAME = "biloc_localizer"
CLOUD_TOPIC = "velodyne_points"
PENDING_SCANS = 4  # scans waiting for the worker; an older one pushed out is dropped as overload
RELIABILITY_CHECK_S = 1.0  # how often cloud_reliability=auto re-reads the matched publishers
INTERNAL_ERROR = "internal_error"  # drop key of a scan whose processing raised unexpectedly (a bug: logged)
# pipeline reasons that are part of normal operation: counted, not warned about
QUIET_REASONS = {DropReason.SUPERSEDED}


class ConfigureError(BilocError):
    """The node could not be configured (the model did not load, a parameter is out of range)."""


def resolve_model(path: str) -> str:
    """The model file to load: ``path``, or for an empty one the package's default model
    (``biloc_core.default_model.default_model_path``); ModelFileError where no default ships."""
    if path:
        return path
    try:
        from biloc_core.default_model import default_model_path
    except ImportError:
        raise ModelFileError(
            "parameter 'model' is empty and this installation ships no default model: "
            "pass a model file with -p model:=/path/to/model.deploy.safetensors"
        ) from None
    return default_model_path()


def choose_reliability(mode: str, publisher_reliabilities: list[str]) -> tuple[str, str]:
    """(reliability, why) of the cloud subscription: ``reliable`` or ``best_effort``.

    ``mode`` is the ``cloud_reliability`` parameter; ``publisher_reliabilities`` the matched publishers'
    (``RELIABLE`` / ``BEST_EFFORT`` names). ``auto``: reliable while every publisher is reliable (or none exists
    yet), best effort as soon as one is best effort (a reliable subscription never matches it).
    """
    if mode != "auto":
        return mode, "set by cloud_reliability"
    if not publisher_reliabilities:
        return "reliable", "auto: no publisher yet"
    best = [r for r in publisher_reliabilities if r == "BEST_EFFORT"]
    if best:
        return "best_effort", f"auto: {len(best)} of {len(publisher_reliabilities)} publisher(s) best effort"
    return "reliable", f"auto: all {len(publisher_reliabilities)} publisher(s) reliable"


@dataclass
class _Scan:
    raw: bytes
    recv_mono: float  # time.monotonic() at the callback (s)
    recv_clock_ns: int  # the node's clock at the callback (sim time under use_sim_time)


def _time_msg(stamp_ns: int) -> Any:
    from builtin_interfaces.msg import Time

    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return Time(sec=sec, nanosec=nsec)


def _pose_msg(t: np.ndarray, q: np.ndarray) -> Any:
    from geometry_msgs.msg import Pose

    p = Pose()
    p.position.x, p.position.y, p.position.z = (float(v) for v in t)
    p.orientation.w, p.orientation.x, p.orientation.y, p.orientation.z = (float(v) for v in q)
    return p


class LocalizerNode(LifecycleNode):
    """The node (module docstring). ``stop``: the run loop's handle, None when embedded elsewhere (tests)."""

    def __init__(self, stop: signals.Stop | None = None, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.clock import Clock, ClockType
        from std_srvs.srv import Trigger

        self.stop_handle = stop
        params.declare_parameters(self)
        self.stats = NodeStats()
        self._throttle = WarnThrottle()
        self._once: set[str] = set()
        self._cv = threading.Condition()
        self._pending: deque[_Scan] = deque()
        self._worker: threading.Thread | None = None
        self._stopping = False
        self._active = False
        self._reset_requested = False
        self._state = "unconfigured"
        self.loc: OnlineLocalizer | None = None
        self.opts: params.NodeOptions | None = None
        self.settings: LocalizerSettings | None = None
        self.model_path = ""
        self._error: str | None = None  # sticky ERROR: failed configure or sensor mismatch
        self._stamps: StampCorrection | None = None
        self._last_ambiguous = ""
        self._sub: Any = None
        self._sub_reliability = ""
        self._pubs: dict[str, Any] = {}
        self._tf_subs: list[Any] = []
        self._tf_type = transforms.tf_message_type()
        self._static = transforms.StaticTree()
        self._odom: transforms.OdomHistory | None = None
        self._extrinsic_from = ""
        self.cloud_topic = self.resolve_topic_name(CLOUD_TOPIC)
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        period = float(self.get_parameter("diagnostics_period_s").value)
        self._diag_timer = self.create_timer(max(period, 0.05), self._publish_diagnostics, clock=steady)
        self._qos_timer = self.create_timer(RELIABILITY_CHECK_S, self._check_reliability, clock=steady)
        self._reset_srv = self.create_service(Trigger, "~/reset", self._on_reset)

    # --- logging helpers -----------------------------------------------------------------------------------------
    def _warn(self, key: str, message: str) -> None:
        text = self._throttle(key, message)
        if text is not None:
            self.get_logger().warning(text)

    def _log_once(self, key: str, message: str, level: str = "info") -> None:
        if key not in self._once:
            self._once.add(key)
            getattr(self.get_logger(), level)(message)

    # --- lifecycle -------------------------------------------------------------------------------------------------
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self._configure()
        except Exception as err:  # a model that does not load, a bad parameter: FAILURE with the reason
            self._error = f"configure failed: {err}"
            self.get_logger().error(self._error)
            self._teardown_entities()
            return TransitionCallbackReturn.FAILURE
        self._error = None
        self._state = "inactive"
        return TransitionCallbackReturn.SUCCESS

    def _configure(self) -> None:
        from geometry_msgs.msg import PoseArray, PoseWithCovarianceStamped
        from nav_msgs.msg import Odometry

        opts = params.read_node_options(self)
        settings = params.read_settings(self)
        path = resolve_model(opts.model)
        loc = OnlineLocalizer.from_file(path, settings)
        self.opts, self.settings, self.loc, self.model_path = opts, settings, loc, path
        self._stamps = StampCorrection(loc.info.stamp_convention)
        self._once.clear()
        self._extrinsic_from = ""
        self.stats.reset()
        info = loc.info
        self.get_logger().info(
            f"model {path}: {info.model.name}, sensor {loc.sensor}, K = {loc.k}, {loc.steps} DDIM steps, kernel path "
            f"{loc.kernel_path}, scan period {info.scan_period_s:g} s, clouds stamped at sweep {info.stamp_convention}"
        )
        for w in loc.warnings:
            self.get_logger().warning(w)
        qos = _qos(reliable=True, depth=10)
        self._pubs["pose"] = self.create_lifecycle_publisher(PoseWithCovarianceStamped, "pose", qos)
        self._pubs["hypotheses"] = self.create_lifecycle_publisher(PoseArray, "pose_hypotheses", qos)
        if opts.publish_odom:
            self._pubs["odom"] = self.create_lifecycle_publisher(Odometry, "odom", qos)
        if self._tf_type is None:
            if opts.publish_tf or not settings.extrinsic:
                self.get_logger().warning(
                    "tf2_msgs does not import here: no TF output and no extrinsic from /tf_static "
                    "(install ROS 2's tf2_msgs)"
                )
        else:
            self._tf_subs.append(
                self.create_subscription(
                    self._tf_type, "/tf_static", self._static.add, _qos(True, 100, transient_local=True)
                )
            )
            if opts.publish_tf:
                self._pubs["tf"] = self.create_lifecycle_publisher(self._tf_type, "/tf", _qos(True, 100))
                if opts.tf_mode == "map_to_odom":
                    self._odom = transforms.OdomHistory(opts.odom_frame, opts.base_frame)
                    self._tf_subs.append(
                        self.create_subscription(self._tf_type, "/tf", self._odom.add, _qos(True, 100))
                    )
        self._create_cloud_subscription()

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        ret = super().on_activate(state)
        if ret != TransitionCallbackReturn.SUCCESS:
            return ret
        self._start_worker()
        with self._cv:
            self._active = True
        self._state = "active"
        self.get_logger().info(f"active: localizing clouds on {self.cloud_topic}")
        return TransitionCallbackReturn.SUCCESS

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._stop_worker()
        self._state = "inactive"
        self.get_logger().info("inactive: clouds are counted as inactive and not localized")
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._stop_worker()
        self._teardown_entities()
        self.loc = None
        self._state = "unconfigured"
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.close()
        self._teardown_entities()
        self._state = "finalized"
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.close()
        self._teardown_entities()
        self._state = "unconfigured"
        return TransitionCallbackReturn.SUCCESS

    def _teardown_entities(self) -> None:
        if self._sub is not None:
            self.destroy_subscription(self._sub)
            self._sub = None
        for sub in self._tf_subs:
            self.destroy_subscription(sub)
        self._tf_subs.clear()
        for pub in self._pubs.values():
            self.destroy_lifecycle_publisher(pub)
        self._pubs.clear()
        self._odom = None

    # --- the cloud subscription and its QoS -------------------------------------------------------------------------
    def _publisher_reliabilities(self) -> list[str]:
        return [i.qos_profile.reliability.name for i in self.get_publishers_info_by_topic(self.cloud_topic)]

    def _create_cloud_subscription(self) -> None:
        from sensor_msgs.msg import PointCloud2

        assert self.opts is not None
        want, why = choose_reliability(self.opts.cloud_reliability, self._publisher_reliabilities())
        if self._sub is not None:
            self.destroy_subscription(self._sub)
        self._sub = self.create_subscription(
            PointCloud2, CLOUD_TOPIC, self._on_cloud, _qos(want == "reliable", 5), raw=True
        )
        self._sub_reliability = want
        self.get_logger().info(f"cloud subscription on {self.cloud_topic}: {want.replace('_', ' ')} ({why})")

    def _check_reliability(self) -> None:
        if self._sub is None or self.opts is None or self.opts.cloud_reliability != "auto":
            return
        want, _ = choose_reliability("auto", self._publisher_reliabilities())
        if want != self._sub_reliability:
            self._create_cloud_subscription()

    def _on_cloud(self, raw: bytes) -> None:
        scan = _Scan(raw, time.monotonic(), self.get_clock().now().nanoseconds)
        with self._cv:
            if not self._active:
                self.stats.on_receive(queued=False)
                self.stats.on_drop(DropReason.INACTIVE, was_in_flight=False)
                return
            self.stats.on_receive(queued=True)
            if len(self._pending) >= PENDING_SCANS:
                self._pending.popleft()
                self.stats.on_drop(DropReason.OVERLOAD)
                self._warn("overload", "overload: a scan was dropped before it could be encoded (the node is too slow)")
            self._pending.append(scan)
            self._cv.notify()

    # --- the worker ------------------------------------------------------------------------------------------------
    def _start_worker(self) -> None:
        with self._cv:
            self._stopping = False
        self._worker = threading.Thread(target=self._work, name="biloc_worker", daemon=True)
        self._worker.start()

    def _stop_worker(self) -> None:
        """Stop and join the worker; scans still queued are dropped as inactive."""
        with self._cv:
            self._active = False
            self._stopping = True
            self._cv.notify_all()
        if self._worker is not None:
            self._worker.join()
            self._worker = None
        with self._cv:
            while self._pending:
                self._pending.popleft()
                self.stats.on_drop(DropReason.INACTIVE)

    def close(self) -> None:
        """Join the worker (the run loop's shutdown hook, before the node is destroyed)."""
        self._stop_worker()

    def _work(self) -> None:
        while True:
            with self._cv:
                while not self._pending and not self._stopping:
                    self._cv.wait()
                if self._stopping:
                    return
                scan = self._pending.popleft()
                newest = not self._pending
            try:
                self._process(scan, decode=newest)
            except Exception as err:  # a bug must not kill the worker: log it, count it, go on
                self.stats.on_drop(INTERNAL_ERROR)
                self._warn(INTERNAL_ERROR, f"internal error while processing a scan: {type(err).__name__}: {err}")

    def _process(self, scan: _Scan, decode: bool) -> None:
        assert self.loc is not None and self.opts is not None and self.settings is not None
        assert self._stamps is not None
        cpu0 = time.thread_time()
        try:
            header = read_header(scan.raw)
        except MalformedCloud as err:
            self._drop_malformed(err)
            return
        now_ns = self.get_clock().now().nanoseconds
        self.stats.on_start((time.monotonic() - scan.recv_mono) * 1e3, (scan.recv_clock_ns - header.stamp_ns) * 1e-6)
        max_age = self.settings.max_scan_age_s
        if max_age > 0 and now_ns - header.stamp_ns > max_age * 1e9:
            self.stats.on_drop(DropReason.STALE)
            self._warn(
                "stale", f"stale scan: {(now_ns - header.stamp_ns) * 1e-9:.3f} s old > max_scan_age_s {max_age:g} s"
            )
            return
        if self.opts.sensor_frame_id and header.frame_id != self.opts.sensor_frame_id:
            self.stats.on_drop(DropReason.WRONG_FRAME)
            self._warn(
                "wrong_frame",
                f"cloud in frame {header.frame_id!r} dropped: sensor_frame_id is {self.opts.sensor_frame_id!r}",
            )
            return
        try:
            cloud = decode_points(header, self.opts.max_cloud_points)
        except MalformedCloud as err:
            self._drop_malformed(err)
            return
        self._update_extrinsic(header.frame_id)
        if self._stamps.observe(cloud.time):
            self._log_stamp_convention(cloud.time)
        stamp_ns = header.stamp_ns + self._stamps.offset_ns(cloud.time)
        if self._reset_requested:
            self._reset_requested = False
            self.loc.reset()
        result = self.loc.push(cloud, stamp_ns, decode=decode)
        if isinstance(result, NoEstimate):
            self._drop_estimate(result)
            return
        if result.reset:
            self._warn(
                f"reset/{result.reset}",
                f"scan at {stamp_ns * 1e-9:.3f} s: the stamps jumped ({result.reset}), the window starts anew",
            )
        self._publish(result)
        self.stats.on_localized(
            (time.monotonic() - scan.recv_mono) * 1e3,
            result.spread_m,
            result.ambiguous,
            cpu_ms=(time.thread_time() - cpu0) * 1e3,
        )

    def _drop_malformed(self, err: MalformedCloud) -> None:
        self.stats.on_drop(DropReason.MALFORMED, defect=err.kind)
        self._warn(f"malformed/{err.kind}", f"malformed cloud dropped ({err.kind}): {err}")

    def _drop_estimate(self, result: NoEstimate) -> None:
        self.stats.on_drop(result.reason)
        if result.reason == DropReason.SENSOR_MISMATCH:
            if self._error is None:
                self._error = f"sensor mismatch: {result.detail}"
                self.get_logger().error(
                    f"the clouds do not fit the model's sensor, no poses will be published: {result.detail}"
                )
            return
        if result.reason not in QUIET_REASONS:
            self._warn(
                result.reason.value,
                f"scan at {result.stamp_ns * 1e-9:.3f} s not localized ({result.reason.value}): {result.detail}",
            )

    def _update_extrinsic(self, cloud_frame: str) -> None:
        """base -> sensor: the ``extrinsic`` parameter, else /tf_static's base_frame -> cloud frame where it has
        one, else the model file's; logged whenever the source changes."""
        assert self.loc is not None and self.opts is not None and self.settings is not None
        if self.settings.extrinsic:
            source = "parameter 'extrinsic'"
        else:
            static = self._static.lookup(self.opts.base_frame, cloud_frame) if cloud_frame else None
            if static is not None:
                source = f"/tf_static {self.opts.base_frame} -> {cloud_frame}"
                if source != self._extrinsic_from:
                    self.loc.set_extrinsic(static[0], static[1], source)
            else:
                source = "the model file"
        if source != self._extrinsic_from:
            self._extrinsic_from = source
            t, q = self.loc.extrinsic
            self.get_logger().info(
                f"sensor extrinsic {self.opts.base_frame} -> sensor from {source}: t = {np.round(t, 4).tolist()} m, "
                f"q (w, x, y, z) = {np.round(q, 5).tolist()}"
            )

    def _log_stamp_convention(self, times: np.ndarray | None) -> None:
        assert self._stamps is not None
        model, seen = self._stamps.model_convention, self._stamps.measured
        if self._stamps.mismatch:
            self.get_logger().warning(
                f"the clouds are stamped at the sweep {seen} (per-point times {float(np.nanmin(times)):+.3f} .. "
                f"{float(np.nanmax(times)):+.3f} s), the model was trained on sweep-{model} stamps: each stamp is "
                f"moved to the sweep's {model} (its {'first' if model == 'start' else 'last'} point's time), and the "
                "pose is published at that stamp"
            )
        else:
            self.get_logger().info(f"clouds stamped at the sweep {seen}, as the model's training clouds")

    # --- output --------------------------------------------------------------------------------------------------
    def _publish(self, est: Estimate) -> None:
        from geometry_msgs.msg import PoseArray, PoseWithCovarianceStamped

        assert self.opts is not None and self.settings is not None
        stamp = _time_msg(est.stamp_ns)
        frame = self.opts.global_frame
        msg = PoseWithCovarianceStamped()
        msg.header.stamp, msg.header.frame_id = stamp, frame
        msg.pose.pose = _pose_msg(est.t, est.q)
        msg.pose.covariance = [float(v) for v in np.asarray(est.covariance, np.float64).reshape(36)]
        self._pubs["pose"].publish(msg)
        arr = PoseArray()
        arr.header.stamp, arr.header.frame_id = stamp, frame
        arr.poses = [_pose_msg(t, q) for t, q in zip(est.t_hyp, est.q_hyp, strict=True)]
        self._pubs["hypotheses"].publish(arr)
        if "odom" in self._pubs:
            self._pubs["odom"].publish(self._odometry(est, stamp))
        if "tf" in self._pubs:
            self._publish_tf(est, stamp)
        if est.ambiguous:
            self._last_ambiguous = (
                f"ambiguous: hypotheses spread {est.spread_m:.2f} m > ambiguity_threshold_m "
                f"{self.settings.ambiguity_threshold_m:g} m (published with its covariance)"
            )
            self._warn("ambiguous", f"scan at {est.stamp_ns * 1e-9:.3f} s {self._last_ambiguous}")

    def _odometry(self, est: Estimate, stamp: Any) -> Any:
        from nav_msgs.msg import Odometry

        assert self.opts is not None
        od = Odometry()
        od.header.stamp, od.header.frame_id = stamp, self.opts.global_frame
        od.child_frame_id = self.opts.base_frame
        od.pose.pose = _pose_msg(est.t, est.q)
        od.pose.covariance = [float(v) for v in np.asarray(est.covariance, np.float64).reshape(36)]
        od.twist.covariance = [float(v) for v in (np.eye(6) * 1e6).reshape(36)]  # no velocity estimate
        return od

    def _publish_tf(self, est: Estimate, stamp: Any) -> None:
        assert self.opts is not None and self._tf_type is not None
        o = self.opts
        if o.tf_mode == "map_to_base":
            tr = transforms.transform_stamped(stamp, o.global_frame, o.base_frame, est.t, est.q)
        else:
            assert self._odom is not None
            odom_base = self._odom.at(est.stamp_ns)
            if odom_base is None:
                self._warn(
                    "tf_odom",
                    f"no {o.odom_frame} -> {o.base_frame} on /tf at {est.stamp_ns * 1e-9:.3f} s: "
                    f"{o.global_frame} -> {o.odom_frame} not published for this scan",
                )
                return
            t, q = transforms.map_to_odom(est.t, est.q, *odom_base)
            tr = transforms.transform_stamped(stamp, o.global_frame, o.odom_frame, t, q)
        self._pubs["tf"].publish(self._tf_type(transforms=[tr]))

    # --- services and diagnostics --------------------------------------------------------------------------------
    def _on_reset(self, request: Any, response: Any) -> Any:
        if self.loc is None:
            response.success, response.message = False, f"not configured (state {self._state})"
            return response
        self._reset_requested = True
        response.success = True
        response.message = "window emptied: the next scan starts a new stream"
        self.get_logger().info("reset: the next scan starts a new window")
        return response

    def status(self) -> Status:
        """OK / WARN / ERROR with a reason (module docstring of biloc_ros.diagnostics for the counters)."""
        if self._error is not None:
            return Status(ERROR, self._error)
        if self._state != "active":
            return Status(WARN, f"{self._state}: not localizing")
        s = self.stats
        if s.received == 0:
            return Status(WARN, f"no cloud received on {self.cloud_topic}")
        outcome = s.last_outcome
        if outcome == "ambiguous":
            return Status(WARN, self._last_ambiguous)
        if outcome in ("localized", DropReason.SUPERSEDED.value, ""):
            return Status(OK, "localizing")
        return Status(WARN, f"last scan not localized: {outcome}")

    def _publish_diagnostics(self) -> None:
        status = self.status()
        values = {"status": LEVEL_NAMES[status.level], "lifecycle state": self._state}
        values.update(self.stats.snapshot())
        loc = self.loc
        values["model file"] = self.model_path
        values["kernel path"] = loc.kernel_path if loc is not None else ""
        if loc is not None:
            values.update(
                {
                    "hypotheses K": str(loc.k),
                    "ddim steps": str(loc.steps),
                    "model sensor": str(loc.info.sensor),
                    "ring mapping": str(loc.sensor),
                    "extrinsic source": self._extrinsic_from or "(no cloud yet)",
                    "stamp convention (model)": loc.info.stamp_convention,
                    "stamp convention (clouds)": (self._stamps.measured if self._stamps else None) or "unknown",
                    "stream resets backwards": str(loc.resets.get("backwards", 0)),
                    "stream resets gap": str(loc.resets.get("gap", 0)),
                }
            )
        values["cloud topic"] = self.cloud_topic
        values["cloud reliability"] = self._sub_reliability
        values["tf output"] = (
            "off" if "tf" not in self._pubs else (self.opts.tf_mode if self.opts is not None else "off")
        )
        name = f"{self.get_fully_qualified_name()}: localization"
        self._diag_pub.publish(diagnostic_array(self.get_clock().now().to_msg(), name, self.model_path, status, values))


def _qos(reliable: bool, depth: int, transient_local: bool = False) -> Any:
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if transient_local else DurabilityPolicy.VOLATILE,
    )


def _make_node(stop: signals.Stop) -> LocalizerNode:
    node = LocalizerNode(stop)
    if not node.get_parameter("autostart").value:
        node.get_logger().info("autostart is false: waiting for the configure transition")
        return node
    node.trigger_configure()
    if node.loc is None:
        raise ConfigureError(node._error or "configure failed")
    node.trigger_activate()
    return node


EPILOG = """\
parameters (all read at configure; defaults and ranges in share/biloc_ros/config/localizer.yaml):
{params}

examples:
  ros2 run biloc_ros localizer --ros-args -p model:=/path/to/model.deploy.safetensors
  ros2 run biloc_ros localizer --ros-args --params-file localizer.yaml -r velodyne_points:=/ouster/points
  ros2 run biloc_ros localizer --ros-args -p autostart:=false      # then: lifecycle configure / activate
"""


def build_parser() -> argparse.ArgumentParser:
    names = [s.name for s in setting_specs()] + [p.name for p in params.NODE_PARAMS]
    return argparse.ArgumentParser(
        prog="localizer",
        description="BiLoc localizer node (lifecycle node biloc_localizer): PointCloud2 on velodyne_points -> pose "
        "with covariance on pose, pose_hypotheses, optionally odom and /tf; /diagnostics; ~/reset.",
        epilog=EPILOG.format(params=textwrap.fill(", ".join(names), 110, initial_indent="  ", subsequent_indent="  ")),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``ros2 run biloc_ros localizer [--ros-args ...]``; returns the exit code."""
    own, ros = signals.split_ros_args(sys.argv if argv is None else argv)
    build_parser().parse_args(own[1:])  # --help; anything else outside --ros-args is an error (exit 2)
    rawmsg.use_shm_profile_by_default()
    return signals.run(_make_node, ros, on_shutdown=LocalizerNode.close)


if __name__ == "__main__":
    sys.exit(main())
