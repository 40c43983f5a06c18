"""The ROS 2 node ``tsm_sim`` (docs/architecture.md): a thin rclpy shell around the Simulator.

It declares every scene key as a parameter (same dotted name, a ParameterDescriptor with the unit, the
range and ``read_only`` where a change needs a restart), steps the Simulator from a wall-clock timer and
publishes the contract's topics (tsm_msgs_py): /clock every tick, the vessel pose (Eq. 6-7), the level
counts, the particle cloud (only built while someone subscribes) and the machine markers, each at its
``publish.*`` rate in simulated time.

Live changes go through ``Simulator.check_changes`` (the scene loader's validation plus the time-step
and feed checks): a bad value is refused with the reason and nothing changes. Accepted values are applied
before the next tick; the Simulator ramps alpha, beta and the eccentricity (docs/model.md section 2).

Pacing: ``solver.real_time_factor`` f > 0 keeps simulated time = f x wall time (behind when the machine
cannot keep up, reported); f = 0 runs as fast as possible. A tick simulates for at most TICK_BUDGET_S of
wall time, so services and parameter requests are answered within about that long.
"""
from __future__ import annotations

import array
import math
import time

import numpy as np

from .counting import InvariantError
from .geometry import ST_FALLING
from .scene import SPECS, SceneError
from .simulator import SimulationFault, Simulator, warm_up

TICK_PERIOD_S = 0.01     # wall period of the stepping timer [s]
TICK_BUDGET_S = 0.05     # wall time one tick may simulate before yielding to the executor [s]
MAX_ADVANCE_S = 0.02     # longest simulated stretch between two budget checks [s]
MAX_LAG_S = 1.0          # behind real time by more than this [s wall]: re-anchor instead of catching up
STATUS_EVERY_S = 5.0     # simulated seconds between status log lines

SERVICE_RESET_NAME = "reset"   # private: /tsm_sim/reset (tsm_msgs_py.contract.SERVICE_RESET)
PUBLISH_KEYS = ("publish.pose_rate_hz", "publish.counts_rate_hz", "publish.particles_rate_hz",
                "publish.markers_rate_hz")


# ---------------------------------------------------------------------------- parameters
def ros_type(spec):
    """The rclpy Parameter.Type of a scene ParamSpec."""
    from rclpy.parameter import Parameter
    return {"double": Parameter.Type.DOUBLE, "integer": Parameter.Type.INTEGER, "bool": Parameter.Type.BOOL,
            "string": Parameter.Type.STRING, "double_array": Parameter.Type.DOUBLE_ARRAY,
            "integer_array": Parameter.Type.INTEGER_ARRAY}[spec.kind]


def descriptor(spec):
    """rcl_interfaces/ParameterDescriptor of a scene ParamSpec: description with the unit, range, read-only.

    ROS 2 ranges apply to scalars only; array element ranges, choices and length rules go into
    ``additional_constraints`` (and are enforced by the scene validation).
    """
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

    d = ParameterDescriptor(name=spec.key, type=ros_type(spec).value, description=spec.description,
                            read_only=spec.read_only, dynamic_typing=False)
    notes = []
    if spec.lo is not None and spec.hi is not None:
        if spec.kind == "double":
            d.floating_point_range = [FloatingPointRange(from_value=float(spec.lo), to_value=float(spec.hi),
                                                         step=0.0)]
        elif spec.kind == "integer":
            d.integer_range = [IntegerRange(from_value=int(spec.lo), to_value=int(spec.hi), step=1)]
        else:
            notes.append(f"every element in [{spec.lo}, {spec.hi}]")
    if spec.choices:
        notes.append("one of: " + ", ".join(spec.choices))
    if spec.kind.endswith("_array"):
        n = f"length {spec.min_len}.." + ("" if spec.max_len is None else str(spec.max_len))
        if spec.len_multiple > 1:
            n += f", a multiple of {spec.len_multiple}"
        notes.append(n)
        if spec.default == []:
            notes.append("not set = empty")
    if spec.read_only:
        notes.append("read-only: set it in the scene file or with --ros-args -p, then restart")
    d.additional_constraints = "; ".join(notes)
    return d


def to_ros_value(spec, value):
    """A scene value -> the Python value rclpy expects for the spec's type (None for an empty array)."""
    if spec.kind == "double_array":
        return [float(v) for v in value] or None
    if spec.kind == "integer_array":
        return [int(v) for v in value] or None
    return value


def from_ros_value(spec, value):
    """A parameter value from rclpy -> the scene's plain Python value (arrays as lists)."""
    if value is None and spec.kind.endswith("_array"):
        return []
    if isinstance(value, (array.array, tuple, list, np.ndarray)):
        return list(value.tolist() if isinstance(value, np.ndarray) else value)
    return value


# ---------------------------------------------------------------------------- arrays for the messages
def cloud_arrays(sim):
    """Particles in the machine as the arrays of ``tsm_msgs_py.convert.particles_to_cloud``.

    Returns:
        (xyz (N, 3) [m] in world = K_g, radius (N,) [m], level (N,) 1-based, size_class (N,) 1-based
        target level, state (N,) STATE_IN_MACHINE or STATE_FALLING).
    """
    from tsm_msgs_py.contract import STATE_FALLING, STATE_IN_MACHINE

    s = sim.state
    act = sim.rows_in_machine()          # in particle-id order, stable from one message to the next
    cls = np.asarray(sim.pid_cls, dtype=np.int64)[s.pid[act]]
    state = np.where(s.st[act] == ST_FALLING, STATE_FALLING, STATE_IN_MACHINE)
    return s.pos[act], s.rad[act], s.lev[act] + 1, cls, state


def counts_table(sim):
    """The (M, 6) level_counts table: sorted, gangue (left through the level's outlets), present, passed
    (through the level's deck), present_sorted, present_gangue (in the level now; tsm_msgs_py.contract)."""
    from tsm_msgs_py.contract import pack_counts

    s, g, _, cross = sim.counter.counts()
    passed = np.array(cross)
    passed[0] = 0   # level 1 has a solid floor
    ps, pg = sim.level_content()
    return pack_counts(s, g, sim.present_per_level(), passed, ps, pg)


def markers_at(sim, t):
    """The machine's MarkerArray placed in world at the vessel pose at time t [s]."""
    from tsm_msgs_py.convert import machine_markers, place_markers

    g = sim.geometry
    angles = 2.0 * math.pi * np.arange(g.outlets) / g.outlets
    arr = machine_markers(g.radius, g.z, g.H, g.inlet_radius, angles, g.outlet_half_width, g.outlet_height,
                          stamp_sec=t)
    pos, quat = sim.motion.pose(t)
    return place_markers(arr, pos, quat, stamp_sec=t)


class Schedule:
    """Publication times at a rate in simulated time: due at k / rate, k = 1, 2, ..."""

    def __init__(self, rate_hz, t_now):
        self.set_rate(rate_hz, t_now)

    def set_rate(self, rate_hz, t_now):
        self.rate = float(rate_hz)
        self.next = (math.floor(t_now * self.rate + 1e-9) + 1) / self.rate if self.rate > 0 else math.inf

    def due(self, t, tol):
        """True (and the next time scheduled) if t has reached the next publication time within tol [s]."""
        if t < self.next - tol:
            return False
        self.next = (math.floor((t + tol) * self.rate) + 1) / self.rate
        return True


# ---------------------------------------------------------------------------- the node
def make_node(scene, duration=None, context=None, node_name="tsm_sim", start_paused=False):
    """Build the TsmSimNode (imports rclpy here, so the core never needs it)."""
    from rclpy.node import Node

    class TsmSimNode(Node):
        """The simulation node. Args: scene (validated Scene), duration [s] or None (run until stopped)."""

        def __init__(self):
            super().__init__(node_name, context=context)
            self.duration = duration
            self.finished = False
            self.fault = None
            self.paused = bool(start_paused)   # a recorder can subscribe before t = 0 moves on
            self.wall_running = 0.0            # wall time spent stepping (not paused) [s]
            self.sim = self._declare_and_build(scene)
            self._create_interfaces()
            self.jit_time = warm_up(self.sim.scene)   # a throwaway run of this scene: self.sim is untouched
            self._reset_clocks()
            self.get_logger().info(
                f"ready: {len(SPECS)} parameters, dt = {self.sim.dt * 1e6:.2f} us, JIT/cache load "
                f"{self.jit_time:.1f} s; real_time_factor = {self._rtf:g} (0 = as fast as possible)")
            self._publish_all(force=True)
            # pacing starts now: the warm-up and the first publications are not time to catch up
            self._anchor = (time.monotonic(), self.sim.t)
            self.timer = self.create_timer(TICK_PERIOD_S, self._on_tick)

        # -------------------------------------------------------------- set-up
        def _declare_and_build(self, scene0):
            """Declare every scene key (overrides from --ros-args apply) and build the Simulator."""
            values = {}
            for key, spec in SPECS.items():
                v = to_ros_value(spec, scene0[key])
                try:
                    p = self._declare_empty(key, spec) if v is None else \
                        self.declare_parameter(key, v, descriptor(spec))
                except Exception as exc:   # rclpy raises its own types for a bad override
                    raise SceneError(f"parameter {key}: {exc}") from None
                values[key] = from_ros_value(spec, p.value)
            scene1 = scene0.with_changes({k: v for k, v in values.items() if v != scene0[k]})
            sim = Simulator(scene1)
            self.add_on_set_parameters_callback(self._on_set)
            self.add_post_set_parameters_callback(self._on_post_set)
            return sim

        def _declare_empty(self, key, spec):
            """Declare an array parameter whose value is [] (rclpy cannot infer a type from [])."""
            from rclpy.parameter import Parameter
            d = descriptor(spec)
            d.read_only = False   # set the empty value first, then apply the real descriptor
            p = self.declare_parameter(key, ros_type(spec), d)
            if p.type_ == Parameter.Type.NOT_SET:   # no override from --ros-args / --params-file
                self.set_parameters([Parameter(key, ros_type(spec), [])])
            self.set_descriptor(key, descriptor(spec))
            return self.get_parameter(key)

        def _create_interfaces(self):
            from rosgraph_msgs.msg import Clock
            from std_srvs.srv import SetBool, Trigger
            from tsm_msgs_py import contract as tm

            def pub(topic):
                # relative name: /tsm/... in the root namespace, /<ns>/tsm/... under -r __ns:=/<ns>
                return self.create_publisher(tm.TOPICS[topic].msg_class(), topic.lstrip("/"),
                                             tm.qos_profile(topic))

            self.pub_clock = self.create_publisher(Clock, tm.TOPIC_CLOCK, tm.qos_profile(tm.TOPIC_CLOCK))
            self.pub_pose = pub(tm.TOPIC_MACHINE_POSE)
            self.pub_counts = pub(tm.TOPIC_LEVEL_COUNTS)
            self.pub_particles = pub(tm.TOPIC_PARTICLES)
            self.pub_markers = pub(tm.TOPIC_MACHINE_MARKERS)
            # private names: /tsm_sim/reset in the root namespace, /<ns>/tsm_sim/reset otherwise
            self.srv_reset = self.create_service(Trigger, "~/" + SERVICE_RESET_NAME, self._on_reset)
            self.srv_pause = self.create_service(SetBool, "~/" + tm.SERVICE_PAUSE.rsplit("/", 1)[1],
                                                 self._on_pause)
            self.clouds_built = 0
            self.clouds_skipped = 0
            self.published = {}   # topic -> messages published (the run summary's "published")

        def _reset_clocks(self):
            sc, t = self.sim.scene, self.sim.t
            self._rtf = sc["solver.real_time_factor"]
            self._anchor = (time.monotonic(), t)
            self._sched = {k: Schedule(sc[k], t) for k in PUBLISH_KEYS}
            self._last_pub = {}
            self._next_status = t + STATUS_EVERY_S

        # -------------------------------------------------------------- parameters
        def _scene_changes(self, params):
            return {p.name: from_ros_value(SPECS[p.name], p.value) for p in params if p.name in SPECS}

        def _on_set(self, params):
            """Validate a set of changes together; refuse all with the reason if one is bad."""
            from rcl_interfaces.msg import SetParametersResult
            try:
                changes = self._scene_changes(params)
                for k, v in changes.items():
                    if isinstance(v, float) and not math.isfinite(v):
                        raise SceneError(f"{k} = {v}: a finite number is required")
                if changes:
                    self.sim.check_changes(changes)
            except SceneError as exc:
                return SetParametersResult(successful=False, reason=str(exc))
            return SetParametersResult(successful=True)

        def _on_post_set(self, params):
            """Apply accepted changes (before the next tick); pacing and rates restart from now."""
            for key, value in self._scene_changes(params).items():
                old = self.sim.scene[key]
                try:
                    self.sim.set_param(key, value)
                except SceneError as exc:   # validated in _on_set, so only a change of the world since
                    self.get_logger().error(f"could not apply {key} = {value!r}: {exc}")
                    continue
                self.get_logger().info(f"t = {self.sim.t:.3f} s: {key} {old!r} -> {value!r}")
                if key == "solver.real_time_factor":
                    self._rtf = value
                    self._anchor = (time.monotonic(), self.sim.t)
                elif key in self._sched:
                    self._sched[key].set_rate(value, self.sim.t)

        # -------------------------------------------------------------- services
        def _on_reset(self, request, response):
            """Restart the scene at t = 0 with the current parameter values."""
            try:
                self.sim = Simulator(self.sim.scene)
            except SceneError as exc:
                response.success, response.message = False, str(exc)
                return response
            self.fault, self.finished = None, False
            self._reset_clocks()
            self._publish_all(force=True)
            response.success = True
            response.message = f"reset: t = 0, {self.sim.fed} particles fed"
            self.get_logger().info(response.message)
            return response

        def _on_pause(self, request, response):
            """data = true pauses (the state is published at once), false resumes."""
            if request.data and not self.paused:
                self._publish_all(force=True)
            if not request.data and self.fault:
                response.success, response.message = False, f"cannot resume after a fault ({self.fault}); reset"
                return response
            self.paused = bool(request.data)
            self._anchor = (time.monotonic(), self.sim.t)
            response.success = True
            response.message = f"{'paused' if self.paused else 'running'} at t = {self.sim.t:.9f} s"
            self.get_logger().info(response.message)
            return response

        # -------------------------------------------------------------- stepping
        def _target_time(self, now):
            if self._rtf <= 0.0:
                return math.inf
            w0, t0 = self._anchor
            target = t0 + self._rtf * (now - w0)
            if target - self.sim.t > self._rtf * MAX_LAG_S:
                self.get_logger().warn(
                    f"behind real time: simulated {self.sim.t:.2f} s, wall clock wants {target:.2f} s; "
                    f"real_time_factor {self._rtf:g} is more than this machine can do for this scene",
                    throttle_duration_sec=10.0)
                self._anchor = (now, self.sim.t)
                target = self.sim.t + self._rtf * TICK_BUDGET_S
            return target

        def _on_tick(self):
            try:
                self._tick()
            except Exception:
                if self.context.ok():
                    raise
                # SIGINT/SIGTERM shut the context down during the tick: publishing fails, nothing is lost

        def _tick(self):
            if self.paused or self.fault or self.finished:
                self._publish_clock()
                return
            w_start = time.monotonic()
            try:
                self._step_until(w_start)
            finally:
                self.wall_running += time.monotonic() - w_start
            self._publish_clock()
            self._status()
            sim = self.sim
            if self.duration is not None and sim.t >= self.duration - 0.5 * sim.dt and not self.finished:
                self._publish_all(force=True)
                self.finished = True
                self.get_logger().info(f"finished: {self.duration:g} s simulated")

        def _step_until(self, w_start):
            """Simulate up to the pacing target for at most TICK_BUDGET_S, publishing what falls due."""
            target = self._target_time(w_start)
            if self.duration is not None:
                target = min(target, self.duration)
            sim = self.sim
            try:
                while sim.t < target - 0.5 * sim.dt and time.monotonic() - w_start < TICK_BUDGET_S:
                    nxt = min(s.next for s in self._sched.values())
                    t_to = min(target, sim.t + MAX_ADVANCE_S, max(nxt, sim.t + sim.dt))
                    sim.advance(max(t_to - sim.t, sim.dt))
                    self._publish_all()
            except SimulationFault as exc:   # the simulator rolled back to its last good state
                self._set_fault(f"{exc}; call {self._reset_name()} to start again")
            except InvariantError as exc:
                self._set_fault(f"{type(exc).__name__}: {exc}")

        def _reset_name(self):
            return self.get_fully_qualified_name() + "/" + SERVICE_RESET_NAME

        def _set_fault(self, what):
            self.fault = what
            self._publish_all(force=True)
            self.get_logger().error(f"simulation stopped at t = {self.sim.t:.5f} s: {what}")

        def _status(self):
            if self.sim.t < self._next_status:
                return
            self._next_status = self.sim.t + STATUS_EVERY_S
            row = self.sim.series[-1] if self.sim.series else None
            if row is not None:
                self.get_logger().info(
                    f"t = {self.sim.t:.1f} s: c = {row['efficiency']:.1f} % (window "
                    f"{row['efficiency_window']:.1f} %), fed {row['fed']}, in machine {row['in_machine']}, "
                    f"left {row['left']}, lost {row['lost']}")

        # -------------------------------------------------------------- publishing
        def _send(self, pub, msg):
            """Publish and count it: ``published`` (topic -> messages) goes into the run summary."""
            pub.publish(msg)
            self.published[pub.topic_name] = self.published.get(pub.topic_name, 0) + 1

        def _publish_clock(self):
            from tsm_msgs_py.convert import clock_msg
            self._send(self.pub_clock, clock_msg(self.sim.t))

        def _publish_all(self, force=False):
            """Publish every topic whose time has come (all of them when force)."""
            from tsm_msgs_py.convert import counts_to_msg, particles_to_cloud, pose_to_msg
            sim, t = self.sim, self.sim.t
            tol = 0.5 * sim.dt
            due = {k: s.due(t, tol) or force for k, s in self._sched.items()}
            for k in due:   # a forced publication (pause, end, fault) never repeats one of this instant
                if force and self._last_pub.get(k) == t:
                    due[k] = False
                elif due[k]:
                    self._last_pub[k] = t
            if due["publish.pose_rate_hz"]:
                pos, quat = sim.motion.pose(t)
                self._send(self.pub_pose, pose_to_msg(t, pos, quat))
            if due["publish.counts_rate_hz"]:
                self._send(self.pub_counts, counts_to_msg(counts_table(sim), stamp_sec=t))
            if due["publish.particles_rate_hz"]:
                if self.pub_particles.get_subscription_count() > 0:
                    self._send(self.pub_particles, particles_to_cloud(t, *cloud_arrays(sim)))
                    self.clouds_built += 1
                else:
                    self.clouds_skipped += 1
            if due["publish.markers_rate_hz"] and (force or self._sched["publish.markers_rate_hz"].rate > 0):
                self._send(self.pub_markers, markers_at(sim, t))

    return TsmSimNode()


def write_summary(node, path, wall_time):
    """The run summary of ``tsm-sim run --json`` for the node's simulation, to ``path``."""
    import json
    summary = node.sim.summary(wall_time)
    summary["jit_time"] = node.jit_time
    summary["fault"] = node.fault
    summary["published"] = dict(node.published)   # topic -> messages this node published
    with open(path, "w") as fh:
        json.dump(summary, fh, indent=1)


def write_final_state(node, path):
    """The simulator's state at the end, as /tsm/particles and /tsm/level_counts carry it, to an .npz.

    Arrays: ``t`` (the simulated time [s]), ``position`` (N, 3) [m, world], ``radius`` (N,) [m] (both
    float64, the cloud has them as float32), ``level``, ``size_class``, ``state`` (N,) (the cloud's
    uint8 values) in the cloud's order, and ``counts`` (M, 6) (the level_counts table).
    """
    from tsm_msgs_py.contract import pack_particles
    xyz, rad, lev, cls, state = cloud_arrays(node.sim)
    pts = pack_particles(xyz, rad, lev, cls, state)   # the cloud's integer fields, checked for uint8
    with open(path, "wb") as fh:   # a file object: np.savez would append .npz to a bare name
        np.savez(fh, t=np.float64(node.sim.t), position=np.asarray(xyz, dtype=np.float64),
                 radius=np.asarray(rad, dtype=np.float64), level=pts["level"], size_class=pts["size_class"],
                 state=pts["state"], counts=counts_table(node.sim))


def run_node(scene, ros_args, duration=None, start_paused=False, json_path=None, final_state_path=None):
    """Run the node until SIGINT/SIGTERM (or ``duration`` simulated seconds); returns the exit code.

    Args:
        start_paused: start paused (resume with /tsm_sim/pause false), so that recorders and monitors
            subscribe before the first step. json_path: write the run summary there at the end.
        final_state_path: write the simulator's particles and counts there at the end
            (:func:`write_final_state`).
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException

    from rclpy.executors import SingleThreadedExecutor

    rclpy.init(args=ros_args)
    node = None
    try:
        node = make_node(scene, duration, start_paused=start_paused)
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        while rclpy.ok() and not node.finished:
            executor.spin_once(timeout_sec=0.1)
        return 0
    except (KeyboardInterrupt, ExternalShutdownException):
        return 0
    except Exception:
        if rclpy.ok():
            raise
        # SIGINT/SIGTERM during start-up shut the context down while the node was being built (creating
        # a publisher then fails): a stop, not an error
        rclpy.logging.get_logger("tsm_sim.shutdown").info("stopped during start-up")
        return 0
    finally:
        if node is not None:
            if json_path:
                write_summary(node, json_path, node.wall_running)
            if final_state_path:
                write_final_state(node, final_state_path)
            t_end = node.sim.t
            node.destroy_node()
            # the node's logger would try the shut-down /rosout publisher
            rclpy.logging.get_logger("tsm_sim.shutdown").info(f"shutting down at t = {t_end:.3f} s")
        if rclpy.ok():
            rclpy.shutdown()
