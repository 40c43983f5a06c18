"""The monitor node ``tsm_monitor``: efficiency live from /tsm/level_counts (paper Eq. 23-24).

It publishes /tsm/efficiency (std_msgs/Float64MultiArray, rows cumulative and window, columns c, c_1 ..
c_M, all in percent, the simulated time in the layout's padding) and /diagnostics (one status for the
machine and one per level, for rqt_runtime_monitor and other operator tools), marks every change of the
sim node's parameters seen on /parameter_events (what, from, to, when), and optionally shows everything
in viewers: rerun (tsm_monitor.rerun_log) and a live Foxglove server (tsm_monitor.foxglove_view); the
MCAP recorder (tsm_monitor.record) subscribes on this node too.

Time: the node honours ``use_sim_time``. Its clock (the /diagnostics stamps) is the wall clock by default
and follows /clock with ``use_sim_time:=true``. Its periodic work (reading the sim node's parameters, the
STALE diagnostics) runs on a steady clock, so it goes on while the simulation is paused.

This module imports rclpy; the efficiency maths (tsm_monitor.efficiency) and the viewers import without
ROS.
"""

from __future__ import annotations

import math
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import ParameterEvent
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.parameter import parameter_value_to_python
from rclpy.parameter_client import AsyncParameterClient

from tsm_msgs_py import contract as tm
from tsm_msgs_py.convert import cloud_to_particles, counts_stamp, efficiency_to_msg, msg_to_counts, msg_to_pose, to_sec

from .efficiency import COUNTING, DEFAULT_WINDOW_S, EfficiencyTracker
from .record import subscription_qos

STALE_AFTER_S = 3.0  # no counts for this long [s wall]: the diagnostics say STALE
CLASS_KEYS = ("particles.radii_mm", "mesh.half_width_mm", "geometry.levels")  # what the class labels show
TIMER_PERIOD_S = 1.0  # parameter reading and STALE check [s, steady clock]
MACHINE_NAME = "tsm_monitor: screening efficiency"


def _param_value(v):
    """rcl_interfaces/ParameterValue -> Python value (arrays as lists)."""
    out = parameter_value_to_python(v)
    return list(out) if hasattr(out, "__len__") and not isinstance(out, str) else out


class MonitorNode(Node):
    """Efficiency, diagnostics, parameter-change marks, and the viewers (rerun, Foxglove).

    Args:
        context: the rclpy context (None: the default one).
        window_s: the sliding window of the windowed efficiency [s].
        sim_node: fully qualified name of the sim node whose parameters are marked.
        rerun_log: a tsm_monitor.rerun_log.RerunLog, or None.
        particles: subscribe to /tsm/particles for the viewers.
        node_name: this node's name.
        foxglove: a tsm_monitor.foxglove_view.FoxgloveView, or None.

    Attributes:
        tracker: the EfficiencyTracker of every counts table received.
        params: the sim node's parameters as last seen (name -> value).
        changes: one dict per parameter change: t (simulated s), name, old, new, wall (s since the epoch).
        sim_time: the last /clock [s]; last_counts: the last (M, 6) counts table.
        published: topic -> number of messages this node published.
        views: the viewers fed (rerun first, then Foxglove).
    """

    def __init__(
        self,
        context=None,
        window_s=DEFAULT_WINDOW_S,
        sim_node="/tsm_sim",
        rerun_log=None,
        particles=True,
        node_name=tm.NODE_MONITOR,
        foxglove=None,
    ):
        super().__init__(node_name, context=context)
        self.tracker = EfficiencyTracker(window_s)
        self.sim_node = sim_node
        self.rerun = rerun_log
        self.foxglove = foxglove
        self.views = [v for v in (rerun_log, foxglove) if v is not None]
        self.changes = []
        self.params = {}
        self.sim_time = 0.0
        self.last_counts = None
        self.published = {}
        self._last_counts_wall = None
        self.pub_eff = self.create_publisher(
            tm.TOPICS[tm.TOPIC_EFFICIENCY].msg_class(), tm.TOPIC_EFFICIENCY, tm.qos_profile(tm.TOPIC_EFFICIENCY)
        )
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self._sub(tm.TOPIC_LEVEL_COUNTS, self._on_counts)
        self._sub(tm.TOPIC_CLOCK, self._on_clock)
        if self.views:
            self._sub(tm.TOPIC_MACHINE_POSE, self._on_pose)
            self._sub(tm.TOPIC_MACHINE_MARKERS, self._on_markers)
            if particles:
                self._sub(tm.TOPIC_PARTICLES, self._on_particles)
        self.create_subscription(ParameterEvent, "/parameter_events", self._on_param_event, 100)
        self._param_client = AsyncParameterClient(self, sim_node)
        self._param_request = None
        self.create_timer(TIMER_PERIOD_S, self._on_timer, clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _sub(self, topic, cb):
        # the contract's reliability and durability (best effort where the graph's publisher offers only
        # that), a deeper history: a busy executor (a viewer logging a cloud) must not drop counts
        spec = tm.TOPICS[topic]
        depth = 5 if topic == tm.TOPIC_PARTICLES else 100
        self.create_subscription(spec.msg_class(), topic, cb, subscription_qos(spec, depth, self))

    def _send(self, pub, msg):
        pub.publish(msg)
        self.published[pub.topic_name] = self.published.get(pub.topic_name, 0) + 1

    def _each_view(self, method, *args):
        for view in self.views:
            getattr(view, method)(*args)

    # ------------------------------------------------------------------ inputs
    def _on_clock(self, msg):
        self.sim_time = to_sec(msg.clock)

    def _on_counts(self, msg):
        counts = msg_to_counts(msg)
        t = counts_stamp(msg)
        p = self.tracker.add(self.sim_time if t is None else t, counts)
        self.last_counts = counts
        self._last_counts_wall = time.monotonic()
        self._send(self.pub_eff, efficiency_to_msg(p.c, p.c_i, p.c_window, p.c_i_window, stamp_sec=p.t))
        self._send(self.pub_diag, self._diagnostics(p, counts))
        self._each_view("log_efficiency", p, counts)

    def _on_pose(self, msg):
        pose = msg_to_pose(msg)
        self._each_view("log_pose", pose.stamp_sec, pose.position, pose.quat_xyzw)

    def _on_particles(self, msg):
        self._each_view("log_particles", to_sec(msg.header.stamp), cloud_to_particles(msg))

    def _on_markers(self, msg):
        if msg.markers:
            self._each_view("log_markers", to_sec(msg.markers[0].header.stamp), msg)

    def _on_param_event(self, event):
        if event.node != self.sim_node:
            return
        for p in event.new_parameters:
            self.params[p.name] = _param_value(p.value)
        for p in event.changed_parameters:
            self._mark_change(p.name, _param_value(p.value))

    def _mark_change(self, name, new):
        """A change of a sim node's parameter: the record, the log line, the viewers' marks."""
        old = self.params.get(name)
        self.params[name] = new
        if name == "solver.counting" and new in COUNTING:
            self.tracker.counting = new
        self.changes.append({"t": self.sim_time, "name": name, "old": old, "new": new, "wall": time.time()})
        self.get_logger().info(f"t = {self.sim_time:.3f} s: {name} {old!r} -> {new!r}")
        self._each_view("log_change", self.sim_time, name, old, new)
        if name in CLASS_KEYS:
            self._relabel()

    # ------------------------------------------------------------------ the sim node's parameters
    def _on_timer(self):
        """Fetch the sim node's parameters once (the 'from' of later changes); STALE diagnostics."""
        self._fetch_params()
        if self._last_counts_wall is not None and time.monotonic() - self._last_counts_wall > STALE_AFTER_S:
            self._send(self.pub_diag, self._stale())

    def _fetch_params(self):
        """list_parameters, then get_parameters, polled from the timer (no nested callbacks)."""
        req = self._param_request
        if req is None:
            if not self.params and self._param_client.services_are_ready():
                self._param_request = ("list", self._param_client.list_parameters())
            return
        kind, fut = req[0], req[1]
        if kind == "done" or not fut.done():
            return
        if kind == "list":
            names = list(fut.result().result.names)
            self._param_request = ("get", self._param_client.get_parameters(names), names)
            return
        for n, v in zip(req[2], fut.result().values):
            self.params.setdefault(n, _param_value(v))
        if self.params.get("solver.counting") in COUNTING:
            self.tracker.counting = self.params["solver.counting"]  # the sim node's reading
        self._param_request = ("done", fut)
        self._relabel()

    def _relabel(self):
        """The viewers' class labels from the sim node's package radii and hole half-widths."""
        for view in self.views:
            try:
                view.set_classes(
                    self.params.get("particles.radii_mm"),
                    self.params.get("mesh.half_width_mm"),
                    self.params.get("geometry.levels"),
                )
            except ValueError as exc:
                self.get_logger().warn(f"class labels without radii: {exc}")

    # ------------------------------------------------------------------ diagnostics
    def _diagnostics(self, p, counts):
        """One status for the machine, one per level; stamped with this node's clock."""
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        arr.status.append(self._machine_status(p, counts))
        arr.status.extend(self._level_status(p, counts, k) for k in range(len(counts)))
        return arr

    def _machine_status(self, p, counts):
        steady = self.tracker.steady_since()
        st = DiagnosticStatus(
            level=DiagnosticStatus.OK,
            name=MACHINE_NAME,
            hardware_id=self.sim_node,
            message=f"c = {p.c:.1f} % cumulative, {p.c_window:.1f} % over {self.tracker.window_s:g} s",
        )
        st.values = [
            KeyValue(key=k, value=v)
            for k, v in (
                ("t [s]", f"{p.t:.3f}"),
                ("c [%]", f"{p.c:.2f}"),
                ("c window [%]", f"{p.c_window:.2f}"),
                ("steady since [s]", "no" if math.isnan(steady) else f"{steady:.1f}"),
                ("in machine", str(int(counts[:, 2].sum()))),
                ("left", str(int(counts[:, :2].sum()))),
            )
        ]
        return st

    def _level_status(self, p, counts, k):
        st = DiagnosticStatus(
            level=DiagnosticStatus.OK,
            name=f"tsm_monitor: level {k + 1}",
            hardware_id=self.sim_node,
            message="no data" if math.isnan(p.c_i[k]) else f"c_{k + 1} = {p.c_i[k]:.1f} %",
        )
        st.values = [
            KeyValue(key=n, value=str(int(counts[k, j])))
            for j, n in enumerate(("sorted", "gangue", "present", "passed"))
        ]
        st.values.append(KeyValue(key="sift rate [1/s]", value=f"{p.sift_rate[k]:.2f}"))
        return st

    def _stale(self):
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        arr.status.append(
            DiagnosticStatus(
                level=DiagnosticStatus.STALE,
                name=MACHINE_NAME,
                hardware_id=self.sim_node,
                message=f"no level counts for {STALE_AFTER_S:g} s",
            )
        )
        return arr


def make_monitor(
    context=None,
    window_s=DEFAULT_WINDOW_S,
    sim_node="/tsm_sim",
    rerun_log=None,
    particles=True,
    node_name=tm.NODE_MONITOR,
    foxglove=None,
):
    """The monitor node (:class:`MonitorNode`)."""
    return MonitorNode(
        context=context,
        window_s=window_s,
        sim_node=sim_node,
        rerun_log=rerun_log,
        particles=particles,
        node_name=node_name,
        foxglove=foxglove,
    )
