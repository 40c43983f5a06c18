"""The monitor node ``tsm_monitor``: efficiency live from /tsm/level_counts (paper Eq. 23-24).

It publishes /tsm/efficiency (std_msgs/Float64MultiArray, rows cumulative and window, columns c, c_1 ..
c_M, all in percent, the simulated time in the layout's padding) and /diagnostics (one status for the
machine and one per level, for rqt_runtime_monitor and other operator tools), marks every change of the
sim node's parameters seen on /parameter_events (what, from, to, when), and optionally logs everything to
rerun (tsm_monitor.rerun_log) and records the topics to MCAP (tsm_monitor.record).
"""
from __future__ import annotations

import math
import time

from .efficiency import COUNTING, DEFAULT_WINDOW_S, EfficiencyTracker

STALE_AFTER_S = 3.0      # no counts for this long [s wall]: the diagnostics say STALE
CLASS_KEYS = ("particles.radii_mm", "mesh.half_width_mm", "geometry.levels")   # what the rerun labels show


def _param_value(v):
    """rcl_interfaces/ParameterValue -> Python value (arrays as lists)."""
    from rclpy.parameter import parameter_value_to_python
    out = parameter_value_to_python(v)
    return list(out) if hasattr(out, "__len__") and not isinstance(out, str) else out


def make_monitor(context=None, window_s=DEFAULT_WINDOW_S, sim_node="/tsm_sim", rerun_log=None, particles=True,
                 node_name="tsm_monitor"):
    """Build the monitor node (rclpy imported here so the efficiency maths needs no ROS)."""
    from diagnostic_msgs.msg import DiagnosticArray
    from rcl_interfaces.msg import ParameterEvent
    from rclpy.node import Node
    from rclpy.parameter_client import AsyncParameterClient
    from tsm_msgs_py import contract as tm

    class MonitorNode(Node):
        """Efficiency, diagnostics, parameter-change marks, rerun logging."""

        def __init__(self):
            super().__init__(node_name, context=context)
            self.tracker = EfficiencyTracker(window_s)
            self.sim_node = sim_node
            self.rerun = rerun_log
            self.changes = []
            self.params = {}
            self.sim_time = 0.0
            self.last_counts = None
            self._last_counts_wall = None
            self.pub_eff = self.create_publisher(tm.TOPICS[tm.TOPIC_EFFICIENCY].msg_class(), tm.TOPIC_EFFICIENCY,
                                                 tm.qos_profile(tm.TOPIC_EFFICIENCY))
            self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
            self.published = {}   # topic -> messages this node published
            self._sub(tm.TOPIC_LEVEL_COUNTS, self._on_counts)
            self._sub(tm.TOPIC_CLOCK, self._on_clock)
            if rerun_log is not None:
                self._sub(tm.TOPIC_MACHINE_POSE, self._on_pose)
                self._sub(tm.TOPIC_MACHINE_MARKERS, self._on_markers)
                if particles:
                    self._sub(tm.TOPIC_PARTICLES, self._on_particles)
            self.create_subscription(ParameterEvent, "/parameter_events", self._on_param_event, 100)
            self._param_client = AsyncParameterClient(self, sim_node)
            self._param_request = None
            self.create_timer(1.0, self._on_timer)

        def _sub(self, topic, cb):
            from .record import subscription_qos
            spec = tm.TOPICS[topic]
            # the contract's reliability and durability, a deeper history: a busy executor (rerun logging
            # a cloud) must not drop counts
            depth = 5 if topic == tm.TOPIC_PARTICLES else 100
            self.create_subscription(spec.msg_class(), topic, cb, subscription_qos(spec, depth))

        def _send(self, pub, msg):
            pub.publish(msg)
            self.published[pub.topic_name] = self.published.get(pub.topic_name, 0) + 1

        # ------------------------------------------------------------------ inputs
        def _on_clock(self, msg):
            from tsm_msgs_py.convert import to_sec
            self.sim_time = to_sec(msg.clock)

        def _on_counts(self, msg):
            from tsm_msgs_py.convert import counts_stamp, efficiency_to_msg, msg_to_counts
            counts = msg_to_counts(msg)
            t = counts_stamp(msg)
            t = self.sim_time if t is None else t
            p = self.tracker.add(t, counts)
            self.last_counts = counts
            self._last_counts_wall = time.monotonic()
            self._send(self.pub_eff, efficiency_to_msg(p.c, p.c_i, p.c_window, p.c_i_window, stamp_sec=t))
            self._send(self.pub_diag, self._diagnostics(p, counts))
            if self.rerun is not None:
                self.rerun.log_efficiency(p, counts)

        def _on_pose(self, msg):
            from tsm_msgs_py.convert import msg_to_pose
            pose = msg_to_pose(msg)
            self.rerun.log_pose(pose.stamp_sec, pose.position, pose.quat_xyzw)

        def _on_particles(self, msg):
            from tsm_msgs_py.convert import cloud_to_particles, to_sec
            self.rerun.log_particles(to_sec(msg.header.stamp), cloud_to_particles(msg))

        def _on_markers(self, msg):
            from tsm_msgs_py.convert import to_sec
            if msg.markers:
                self.rerun.log_markers(to_sec(msg.markers[0].header.stamp), msg)

        def _on_param_event(self, event):
            if event.node != self.sim_node:
                return
            for p in event.new_parameters:
                self.params[p.name] = _param_value(p.value)
            for p in event.changed_parameters:
                new = _param_value(p.value)
                old = self.params.get(p.name)
                self.params[p.name] = new
                if p.name == "solver.counting" and new in COUNTING:
                    self.tracker.counting = new
                change = dict(t=self.sim_time, name=p.name, old=old, new=new, wall=time.time())
                self.changes.append(change)
                self.get_logger().info(f"t = {self.sim_time:.3f} s: {p.name} {old!r} -> {new!r}")
                if self.rerun is not None:
                    self.rerun.log_change(self.sim_time, p.name, old, new)
                    if p.name in CLASS_KEYS:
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
                self.tracker.counting = self.params["solver.counting"]   # the sim node's reading
            self._param_request = ("done", fut)
            self._relabel()

        def _relabel(self):
            """The rerun class labels from the sim node's package radii and hole half-widths."""
            if self.rerun is None:
                return
            try:
                self.rerun.set_classes(self.params.get("particles.radii_mm"), self.params.get("mesh.half_width_mm"),
                                       self.params.get("geometry.levels"))
            except ValueError as exc:
                self.get_logger().warn(f"rerun class labels without radii: {exc}")

        # ------------------------------------------------------------------ diagnostics
        def _diagnostics(self, p, counts):
            from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
            from tsm_msgs_py.convert import stamp
            arr = DiagnosticArray()
            arr.header.stamp = stamp(p.t)
            steady = self.tracker.steady_since()
            top = DiagnosticStatus(level=DiagnosticStatus.OK, name="tsm_monitor: screening efficiency",
                                   hardware_id=self.sim_node,
                                   message=f"c = {p.c:.1f} % cumulative, {p.c_window:.1f} % over "
                                           f"{self.tracker.window_s:g} s")
            top.values = [KeyValue(key=k, value=v) for k, v in (
                ("t [s]", f"{p.t:.3f}"), ("c [%]", f"{p.c:.2f}"), ("c window [%]", f"{p.c_window:.2f}"),
                ("steady since [s]", "no" if math.isnan(steady) else f"{steady:.1f}"),
                ("in machine", str(int(counts[:, 2].sum()))), ("left", str(int(counts[:, :2].sum()))))]
            arr.status.append(top)
            for k in range(len(counts)):
                st = DiagnosticStatus(level=DiagnosticStatus.OK, name=f"tsm_monitor: level {k + 1}",
                                      hardware_id=self.sim_node,
                                      message="no data" if math.isnan(p.c_i[k]) else f"c_{k + 1} = {p.c_i[k]:.1f} %")
                st.values = [KeyValue(key=n, value=str(int(counts[k, j])))
                             for j, n in enumerate(("sorted", "gangue", "present", "passed"))]
                st.values.append(KeyValue(key="sift rate [1/s]", value=f"{p.sift_rate[k]:.2f}"))
                arr.status.append(st)
            return arr

        def _stale(self):
            from diagnostic_msgs.msg import DiagnosticStatus
            arr = DiagnosticArray()
            arr.status.append(DiagnosticStatus(level=DiagnosticStatus.STALE, name="tsm_monitor: screening efficiency",
                                               hardware_id=self.sim_node,
                                               message=f"no level counts for {STALE_AFTER_S:g} s"))
            return arr

    return MonitorNode()
