"""The ROS 2 node ``tsm_sim`` (docs/architecture.md): a thin rclpy shell around the Simulator.

It declares every scene key as a parameter (same dotted name, a ParameterDescriptor with the unit, the
range and ``read_only`` where a change needs a restart), steps the Simulator from a steady-clock timer and
publishes the contract's topics (tsm_msgs_py): clock every tick (``publish.clock``), the vessel pose
(Eq. 6-7) as a PoseStamped and as the TF ``world -> <prefix>vessel``, the level frames on /tf_static, the
level counts, the particle cloud (only built while someone subscribes), the machine markers (latched, in
the vessel frame) and /diagnostics, each at its ``publish.*`` rate in simulated time.

Time: the stepping timer runs on the steady clock, so ``use_sim_time`` (which launch files often set for
every node) never stalls it; messages are stamped with the simulated time. The clock topic is relative:
/clock in the root namespace, /<ns>/clock under ``-r __ns:=/<ns>``, so two twins never mix their clocks.

Live changes go through ``Simulator.check_changes`` (the scene loader's validation plus the time-step
and feed checks): a bad value is refused with the reason and nothing changes. Accepted values are applied
before the next tick; the Simulator ramps alpha, beta and the eccentricity (docs/model.md section 2).

Pacing: ``solver.real_time_factor`` f > 0 keeps simulated time = f x wall time (behind when the machine
cannot keep up, reported on /diagnostics and in the log); f = 0 runs as fast as possible. A tick simulates
for at most TICK_BUDGET_S of wall time, so services and parameter requests are answered within about that.
"""

from __future__ import annotations

import array
import math
import os
import time

import numpy as np

from rclpy.node import Node
from std_msgs.msg import Header

from tsm_msgs_py import contract as tm

from .cli_common import clip
from .counting import InvariantError
from .geometry import ST_FALLING
from .scene import SPECS, SceneError
from .simulator import SimulationFault, Simulator, warm_up

TICK_PERIOD_S = 0.01  # wall period of the stepping timer [s]
TICK_BUDGET_S = 0.05  # wall time one tick may simulate before yielding to the executor [s]
MAX_ADVANCE_S = 0.02  # longest simulated stretch between two budget checks [s]
MAX_LAG_S = 1.0  # behind real time by more than this [s wall]: re-anchor instead of catching up
STATUS_EVERY_S = 5.0  # simulated seconds between status log lines

SERVICE_RESET_NAME = "reset"  # private: /tsm_sim/reset (tsm_msgs_py.contract.SERVICE_RESET)
PUBLISH_KEYS = (
    "publish.pose_rate_hz",
    "publish.counts_rate_hz",
    "publish.particles_rate_hz",
    "publish.markers_rate_hz",
)


# ---------------------------------------------------------------------------- parameters
def ros_type(spec):
    """The rclpy Parameter.Type of a scene ParamSpec."""
    from rclpy.parameter import Parameter

    return {
        "double": Parameter.Type.DOUBLE,
        "integer": Parameter.Type.INTEGER,
        "bool": Parameter.Type.BOOL,
        "string": Parameter.Type.STRING,
        "double_array": Parameter.Type.DOUBLE_ARRAY,
        "integer_array": Parameter.Type.INTEGER_ARRAY,
    }[spec.kind]


def descriptor(spec):
    """rcl_interfaces/ParameterDescriptor of a scene ParamSpec: description with the unit, range, read-only.

    ROS 2 ranges apply to scalars only; array element ranges, choices and length rules go into
    ``additional_constraints`` (and are enforced by the scene validation).
    """
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

    d = ParameterDescriptor(
        name=spec.key,
        type=ros_type(spec).value,
        description=spec.description,
        read_only=spec.read_only,
        dynamic_typing=False,
    )
    notes = []
    if spec.lo is not None and spec.hi is not None:
        if spec.kind == "double":
            d.floating_point_range = [FloatingPointRange(from_value=float(spec.lo), to_value=float(spec.hi), step=0.0)]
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
    act = sim.rows_in_machine()  # in particle-id order, stable from one message to the next
    cls = np.asarray(sim.pid_cls, dtype=np.int64)[s.pid[act]]
    state = np.where(s.st[act] == ST_FALLING, STATE_FALLING, STATE_IN_MACHINE)
    return s.pos[act], s.rad[act], s.lev[act] + 1, cls, state


def counts_table(sim):
    """The (M, 6) level_counts table: sorted, gangue (left through the level's outlets), present, passed
    (through the level's deck), present_sorted, present_gangue (in the level now; tsm_msgs_py.contract)."""
    from tsm_msgs_py.contract import pack_counts

    s, g, _, cross = sim.counter.counts()
    passed = np.array(cross)
    passed[0] = 0  # level 1 has a solid floor
    ps, pg = sim.level_content()
    return pack_counts(s, g, sim.present_per_level(), passed, ps, pg)


def vessel_markers(sim, frame_id, t):
    """The machine's MarkerArray in the vessel frame ``frame_id``, stamped t [s] (frame-locked)."""
    from tsm_msgs_py.convert import machine_markers

    g = sim.geometry
    angles = 2.0 * math.pi * np.arange(g.outlets) / g.outlets
    return machine_markers(
        g.radius, g.z, g.H, g.inlet_radius, angles, g.outlet_half_width, g.outlet_height, frame_id=frame_id, stamp_sec=t
    )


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


# ---------------------------------------------------------------------------- TF
def transform_stamped(stamp_sec, parent, child, position, quat_xyzw):
    """geometry_msgs/TransformStamped: ``child`` placed in ``parent`` at (position [m], quat (x, y, z, w)),
    stamped ``stamp_sec`` (REP 105: the transform of child coordinates into the parent frame)."""
    from geometry_msgs.msg import TransformStamped
    from tsm_msgs_py.convert import stamp

    t = TransformStamped()
    t.header.stamp = stamp(stamp_sec)
    t.header.frame_id = parent
    t.child_frame_id = child
    p = np.asarray(position, dtype=np.float64).reshape(3)
    q = np.asarray(quat_xyzw, dtype=np.float64).reshape(4)
    t.transform.translation.x, t.transform.translation.y, t.transform.translation.z = (float(v) for v in p)
    t.transform.rotation.x, t.transform.rotation.y, t.transform.rotation.z, t.transform.rotation.w = (
        float(v) for v in q
    )
    return t


def tf_message_class():
    """tf2_msgs/msg/TFMessage, or None where the interface is not installed (``make install`` builds it)."""
    try:
        from tf2_msgs.msg import TFMessage
    except ImportError:
        return None
    return TFMessage


def static_frames(sim, prefix):
    """The static TF frames: ``<prefix>level_<k>`` (k = 1 .. M, the floor or deck under level k) in
    ``<prefix>vessel``, as TransformStamped at t = 0."""
    vessel = prefix + tm.FRAME_VESSEL
    return [
        transform_stamped(0.0, vessel, f"{prefix}level_{k + 1}", (0.0, 0.0, z), (0.0, 0.0, 0.0, 1.0))
        for k, z in enumerate(np.asarray(sim.geometry.z, dtype=np.float64))
    ]


# ---------------------------------------------------------------------------- the node
TWIN_WATCH_S = 10.0  # wall time after the start in which a node of the same name is looked for [s]
DIAGNOSTICS_PERIOD_S = 1.0  # wall period of /diagnostics [s]
TF_QOS_DEPTH = 100  # tf2_ros' dynamic broadcaster depth


def _steady_clock():
    from rclpy.clock import Clock, ClockType

    return Clock(clock_type=ClockType.STEADY_TIME)


class Pacing:
    """Where the simulation should be: simulated time = f x wall time from an anchor (``real_time_factor``
    f > 0), and how far behind it is since the pacing last started (resume, reset, a change of f)."""

    def __init__(self, rtf, t_now):
        self.restart(rtf, t_now)

    def restart(self, rtf, t_now):
        self.rtf = float(rtf)
        self.anchor = (time.monotonic(), t_now)  # re-anchored when too far behind (no catch-up burst)
        self.origin = self.anchor  # kept: the lag is measured from here

    def resume(self, t_now):
        self.restart(self.rtf, t_now)

    def lag(self, t_now, now=None):
        """Wall-clock seconds the simulation is behind f x wall time since the origin (0 when f = 0)."""
        if self.rtf <= 0.0:
            return 0.0
        w0, t0 = self.origin
        now = time.monotonic() if now is None else now
        return max(0.0, (now - w0) - (t_now - t0) / self.rtf)


class TsmSimNode(Node):
    """The simulation node: a thin rclpy shell around the Simulator.

    Args:
        scene: a validated Scene. duration: simulated seconds to run, None = until stopped.
        context: rclpy context (None: the default). node_name: the node's name.
        start_paused: start paused (resume with the pause service, data: false).
    """

    def __init__(self, scene, duration=None, *, context=None, node_name=tm.NODE_SIM, start_paused=False):
        # undeclared names reach _on_set, which refuses them naming the parameter (rclpy's own refusal
        # names none)
        super().__init__(node_name, context=context, allow_undeclared_parameters=True)
        self._created = time.monotonic()
        self._started_ns = time.time_ns()  # told on /diagnostics, so that of two twins the newer one stops
        self._status_name = f"{self.get_name()}: simulation"
        self._instance = f"{os.getpid()}.{id(self)}"  # this node among others of its name
        self._peers = {}  # instance -> start time [ns] of other nodes of this name (their /diagnostics)
        self.refused = None  # why this node stopped: an older node of the same name runs
        self.duration = duration
        self.finished = False
        self.fault = None
        self.paused = bool(start_paused)  # a recorder can subscribe before t = 0 moves on
        self.wall_running = 0.0  # wall time spent stepping (not paused) [s]
        self.published = {}  # topic -> messages published (the run summary's "published")
        self.clouds_built = 0
        self.clouds_skipped = 0
        self.sim = self._declare_and_build(scene)
        self.prefix = self.sim.scene["publish.frame_prefix"]
        self._create_interfaces()
        self.jit_time = warm_up(self.sim.scene)  # a throwaway run of this scene: self.sim is untouched
        self._refuse_a_twin_of_the_same_name()
        self._reset_clocks()
        self.get_logger().info(
            f"ready: {len(SPECS)} parameters, dt = {self.sim.dt * 1e6:.2f} us, JIT/cache load "
            f"{self.jit_time:.1f} s; real_time_factor = {self.pacing.rtf:g} (0 = as fast as possible)"
        )
        if self.get_parameter("use_sim_time").value:
            self.get_logger().info(
                "use_sim_time is true: the node still steps on the steady clock, and "
                "stamps what it publishes with the simulated time"
            )
        self._publish_static()
        self._publish_all(force=True)
        self.pacing.resume(self.sim.t)  # the warm-up and the first publications are not time to catch up
        # steady clocks: the stepping never waits for /clock, whatever use_sim_time says
        self.timer = self.create_timer(TICK_PERIOD_S, self._on_tick, clock=_steady_clock())
        self.diag_timer = self.create_timer(DIAGNOSTICS_PERIOD_S, self._publish_diagnostics, clock=_steady_clock())

    # ------------------------------------------------------------------ set-up
    def _twin_message(self):
        return (
            f"a node {self.get_fully_qualified_name()} already runs on ROS_DOMAIN_ID "
            f"{os.environ.get('ROS_DOMAIN_ID', '0')}: give this one another name "
            f"(--ros-args -r __node:=NAME) or namespace (-r __ns:=/NS)"
        )

    def _twins_in_graph(self):
        me = (self.get_name(), self.get_namespace())
        return sum(1 for n in self.get_node_names_and_namespaces() if tuple(n) == me) > 1

    def _refuse_a_twin_of_the_same_name(self):
        """Two nodes of one name in one domain answer each other's parameter and service calls at random:
        refuse to start beside one already in the graph. Discovery can take longer than the warm-up on a
        loaded host, so for TWIN_WATCH_S the node goes on looking (:meth:`_watch_for_an_older_twin`)."""
        if self._twins_in_graph():
            raise SceneError(self._twin_message())

    def _on_peer_status(self, msg):
        """/diagnostics of nodes with this node's name: their pid and start time (the older one stays)."""
        for st in msg.status:
            if st.name == self._status_name and st.hardware_id == self.get_fully_qualified_name():
                vals = {kv.key: kv.value for kv in st.values}
                try:
                    who, started = vals["instance"], int(vals["started_ns"])
                except (KeyError, ValueError):
                    continue
                if who != self._instance:
                    self._peers[who] = started

    def _watch_for_an_older_twin(self):
        """Within TWIN_WATCH_S of the start: a node of this name that started earlier makes this one stop
        (``refused``; ``tsm-sim node`` then exits 2 with the reason)."""
        if self.refused or time.monotonic() - self._created > TWIN_WATCH_S:
            return
        me = (self._started_ns, self._instance)
        if self._twins_in_graph() and any((t, who) < me for who, t in self._peers.items()):
            self.refused = self._twin_message()
            self.get_logger().error(self.refused)

    def _declare_and_build(self, scene0):
        """Declare every scene key (overrides from --ros-args apply) and build the Simulator."""
        values = {}
        for key, spec in SPECS.items():
            v = to_ros_value(spec, scene0[key])
            try:
                p = self._declare_empty(key, spec) if v is None else self.declare_parameter(key, v, descriptor(spec))
            except Exception as exc:  # rclpy raises its own types for a bad override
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
        d.read_only = False  # set the empty value first, then apply the real descriptor
        p = self.declare_parameter(key, ros_type(spec), d)
        if p.type_ == Parameter.Type.NOT_SET:  # no override from --ros-args / --params-file
            self.set_parameters([Parameter(key, ros_type(spec), [])])
        self.set_descriptor(key, descriptor(spec))
        return self.get_parameter(key)

    def _create_interfaces(self):
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from std_srvs.srv import SetBool, Trigger

        def pub(topic, qos=None):
            # relative name: /tsm/... in the root namespace, /<ns>/tsm/... under -r __ns:=/<ns>
            return self.create_publisher(tm.TOPICS[topic].msg_class(), topic.lstrip("/"), qos or tm.qos_profile(topic))

        self.pub_clock = None
        self._set_clock_publisher(self.sim.scene["publish.clock"])
        self.pub_pose = pub(tm.TOPIC_MACHINE_POSE)
        self.pub_counts = pub(tm.TOPIC_LEVEL_COUNTS)
        cloud_qos = tm.qos_profile(tm.TOPIC_PARTICLES)
        cloud_qos.reliability = (
            ReliabilityPolicy.RELIABLE
            if self.sim.scene["publish.particles_reliability"] == tm.RELIABLE
            else ReliabilityPolicy.BEST_EFFORT
        )
        self.pub_particles = pub(tm.TOPIC_PARTICLES, cloud_qos)
        self.pub_markers = pub(tm.TOPIC_MACHINE_MARKERS)
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_subscription(DiagnosticArray, "/diagnostics", self._on_peer_status, 10)
        tf = tf_message_class()
        self.pub_tf = self.pub_tf_static = None
        if tf is None:
            self.get_logger().warn(
                "tf2_msgs is not installed (make install builds it): no /tf; the vessel "
                "pose is on " + tm.TOPIC_MACHINE_POSE
            )
        else:  # tf2_ros' QoS: /tf reliable, depth 100; /tf_static reliable, transient local
            self.pub_tf = self.create_publisher(tf, "/tf", QoSProfile(depth=TF_QOS_DEPTH))
            self.pub_tf_static = self.create_publisher(
                tf,
                "/tf_static",
                QoSProfile(
                    depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
                ),
            )
        # private names: /tsm_sim/reset in the root namespace, /<ns>/tsm_sim/reset otherwise
        self.srv_reset = self.create_service(Trigger, "~/" + SERVICE_RESET_NAME, self._on_reset)
        self.srv_pause = self.create_service(SetBool, "~/" + tm.SERVICE_PAUSE.rsplit("/", 1)[1], self._on_pause)

    def _set_clock_publisher(self, on):
        """publish.clock: a clock publisher (relative name: /clock, or /<ns>/clock under a namespace)."""
        from rosgraph_msgs.msg import Clock

        if on and self.pub_clock is None:
            self.pub_clock = self.create_publisher(Clock, tm.TOPIC_CLOCK.lstrip("/"), tm.qos_profile(tm.TOPIC_CLOCK))
        elif not on and self.pub_clock is not None:
            self.destroy_publisher(self.pub_clock)
            self.pub_clock = None

    def _reset_clocks(self):
        sc, t = self.sim.scene, self.sim.t
        self.pacing = Pacing(sc["solver.real_time_factor"], t)
        self._sched = {k: Schedule(sc[k], t) for k in PUBLISH_KEYS}
        self._last_pub = {}
        self._next_status = t + STATUS_EVERY_S
        self._diag_mark = (time.monotonic(), t, self.sim.engine.kernel_time)

    # ------------------------------------------------------------------ parameters
    def _scene_changes(self, params):
        return {p.name: from_ros_value(SPECS[p.name], p.value) for p in params if p.name in SPECS}

    def _on_set(self, params):
        """Validate a set of changes together; refuse all with the reason if one is bad: an unknown name, a
        locked parameter (``security.lock``), a bad value. The reason is clipped to a readable length."""
        from rcl_interfaces.msg import SetParametersResult

        try:
            for p in params:
                if p.name not in SPECS and not self.has_parameter(p.name):
                    raise SceneError(
                        f"unknown parameter {clip(p.name, 80)!r}: the node has the scene keys "
                        f"(tsm-sim param list) and rclpy's use_sim_time"
                    )
            locked = self._locked(params)
            if locked:
                raise SceneError(
                    f"{locked} is locked: security.lock is true and security.writable = "
                    f"{self.sim.scene['security.writable']!r}"
                )
            changes = self._scene_changes(params)
            for k, v in changes.items():
                if isinstance(v, float) and not math.isfinite(v):
                    raise SceneError(f"{k} = {v}: a finite number is required")
            if changes:
                self.sim.check_changes(changes)
        except SceneError as exc:
            return SetParametersResult(successful=False, reason=clip(str(exc)))
        return SetParametersResult(successful=True)

    def _locked(self, params):
        """The first parameter of ``params`` that security.lock refuses, or None. The node's own sets at
        start (before the lock holds) are not refused."""
        sc = self.sim.scene if hasattr(self, "sim") else None
        if sc is None or not sc["security.lock"]:
            return None
        writable = {k.strip() for k in sc["security.writable"].split(",") if k.strip()}
        for p in params:
            if p.name not in writable:
                return p.name
        return None

    def _on_post_set(self, params):
        """Apply accepted changes (before the next tick); pacing and rates restart from now."""
        for key, value in self._scene_changes(params).items():
            old = self.sim.scene[key]
            try:
                self.sim.set_param(key, value)
            except SceneError as exc:  # validated in _on_set, so only a change of the world since
                self.get_logger().error(f"could not apply {key} = {value!r}: {exc}")
                continue
            self.get_logger().info(f"t = {self.sim.t:.3f} s: {key} {old!r} -> {value!r}")
            self._apply_live(key, value)

    def _apply_live(self, key, value):
        """What the node itself does on an accepted change, beyond the Simulator's own."""
        if key == "solver.real_time_factor":
            self.pacing.restart(value, self.sim.t)
        elif key in self._sched:
            self._sched[key].set_rate(value, self.sim.t)
        elif key == "publish.clock":
            self._set_clock_publisher(value)

    # ------------------------------------------------------------------ services
    def _on_reset(self, request, response):
        """Restart the scene at t = 0 with the current parameter values."""
        try:
            self.sim = Simulator(self.sim.scene)
        except SceneError as exc:
            response.success, response.message = False, str(exc)
            return response
        self.fault, self.finished = None, False
        self._reset_clocks()
        self._publish_static()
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
        self.pacing.resume(self.sim.t)
        response.success = True
        response.message = f"{'paused' if self.paused else 'running'} at t = {self.sim.t:.9f} s"
        self.get_logger().info(response.message)
        return response

    # ------------------------------------------------------------------ stepping
    def _target_time(self, now):
        pacing = self.pacing
        if pacing.rtf <= 0.0:
            return math.inf
        w0, t0 = pacing.anchor
        target = t0 + pacing.rtf * (now - w0)
        if target - self.sim.t > pacing.rtf * MAX_LAG_S:
            self.get_logger().warn(
                f"behind real time: simulated {self.sim.t:.2f} s, wall clock wants {target:.2f} s; "
                f"real_time_factor {pacing.rtf:g} is more than this machine can do for this scene",
                throttle_duration_sec=10.0,
            )
            pacing.anchor = (now, self.sim.t)
            target = self.sim.t + pacing.rtf * TICK_BUDGET_S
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
            self._publish_diagnostics()  # the final status, however short the run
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
        except SimulationFault as exc:  # the simulator rolled back to its last good state
            self._set_fault(f"{exc}; call {self._reset_name()} to start again")
        except InvariantError as exc:
            self._set_fault(f"{type(exc).__name__}: {exc}")

    def _reset_name(self):
        return self.get_fully_qualified_name() + "/" + SERVICE_RESET_NAME

    def _set_fault(self, what):
        self.fault = what
        self._publish_all(force=True)
        self._publish_diagnostics()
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
                f"left {row['left']}, lost {row['lost']}"
            )

    # ------------------------------------------------------------------ publishing
    def _send(self, pub, msg):
        """Publish and count it: ``published`` (topic -> messages) goes into the run summary."""
        pub.publish(msg)
        self.published[pub.topic_name] = self.published.get(pub.topic_name, 0) + 1

    def _publish_clock(self):
        if self.pub_clock is not None:
            from tsm_msgs_py.convert import clock_msg

            self._send(self.pub_clock, clock_msg(self.sim.t))

    def _publish_static(self):
        """/tf_static (the level frames in the vessel frame) and the machine markers, both latched."""
        if self.pub_tf_static is not None:
            self._send(self.pub_tf_static, tf_message_class()(transforms=static_frames(self.sim, self.prefix)))
        self._send(self.pub_markers, vessel_markers(self.sim, self.prefix + tm.FRAME_VESSEL, self.sim.t))

    def _publish_all(self, force=False):
        """Publish every topic whose time has come (all of them when force)."""
        from tsm_msgs_py.convert import counts_to_msg, particles_to_cloud, pose_to_msg

        sim, t = self.sim, self.sim.t
        tol = 0.5 * sim.dt
        due = {k: s.due(t, tol) or force for k, s in self._sched.items()}
        for k in due:  # a forced publication (pause, end, fault) never repeats one of this instant
            if force and self._last_pub.get(k) == t:
                due[k] = False
            elif due[k]:
                self._last_pub[k] = t
        if due["publish.pose_rate_hz"]:
            pos, quat = sim.motion.pose(t)
            self._send(self.pub_pose, pose_to_msg(t, pos, quat))
            if self.pub_tf is not None:
                vessel = transform_stamped(t, tm.FRAME_WORLD, self.prefix + tm.FRAME_VESSEL, pos, quat)
                self._send(self.pub_tf, tf_message_class()(transforms=[vessel]))
        if due["publish.counts_rate_hz"]:
            self._send(self.pub_counts, counts_to_msg(counts_table(sim), stamp_sec=t))
        if due["publish.particles_rate_hz"]:
            if self.pub_particles.get_subscription_count() > 0:
                self._send(self.pub_particles, particles_to_cloud(t, *cloud_arrays(sim)))
                self.clouds_built += 1
            else:
                self.clouds_skipped += 1
        if due["publish.markers_rate_hz"] and not force and self._sched["publish.markers_rate_hz"].rate > 0:
            self._publish_static()

    def diagnostics(self, now=None):
        """The node's diagnostic_msgs/DiagnosticStatus: OK, WARN (behind real time, paused) or ERROR (fault),
        with the simulated time, the real-time factor set and achieved, the lag, the step and the counts."""
        from diagnostic_msgs.msg import DiagnosticStatus, KeyValue

        now = time.monotonic() if now is None else now
        sim = self.sim
        w0, t0, k0 = self._diag_mark
        achieved = (sim.t - t0) / (now - w0) if now > w0 else 0.0
        # the kernels' own pace over the same stretch: the most real-time factor they allow now
        kernel_s = sim.engine.kernel_time - k0
        kernel_rtf = (sim.t - t0) / kernel_s if kernel_s > 0.0 else math.nan
        self._diag_mark = (now, sim.t, sim.engine.kernel_time)
        lag = 0.0 if self.paused or self.finished else self.pacing.lag(sim.t, now)
        if self.fault:
            level, message = DiagnosticStatus.ERROR, f"fault: {self.fault}"
        elif lag > MAX_LAG_S:
            level, message = DiagnosticStatus.WARN, f"behind real time by {lag:.1f} s"
        elif self.paused:
            level, message = DiagnosticStatus.OK, "paused"
        elif self.finished:
            level, message = DiagnosticStatus.OK, "finished"
        else:
            level, message = DiagnosticStatus.OK, "running"
        row = sim.series[-1] if sim.series else {}
        values = {
            "sim_time_s": f"{sim.t:.6f}",
            "real_time_factor_set": f"{self.pacing.rtf:g}",
            "real_time_factor": f"{achieved:.3f}",
            "lag_s": f"{lag:.3f}",
            "dt_us": f"{sim.dt * 1e6:.3f}",
            "kernel_real_time_factor": f"{kernel_rtf:.3f}",
            "kernel_threads": str(sim.engine.threads_for(len(sim.state))),
            "paused": str(self.paused).lower(),
            "fault": self.fault or "",
            "fed": str(sim.fed),
            "in_machine": str(row.get("in_machine", sim.fed)),
            "lost": str(row.get("lost", 0)),
            "efficiency_pct": f"{row.get('efficiency', float('nan')):.3f}",
            "instance": self._instance,
            "started_ns": str(self._started_ns),
        }
        return DiagnosticStatus(
            level=level,
            name=self._status_name,
            message=message,
            hardware_id=self.get_fully_qualified_name(),
            values=[KeyValue(key=k, value=v) for k, v in values.items()],
        )

    def _publish_diagnostics(self):
        """/diagnostics, stamped with the node's clock as every node's diagnostics are (the wall clock, or
        /clock under use_sim_time), so they interleave in order with the monitor's."""
        from diagnostic_msgs.msg import DiagnosticArray

        header = Header(stamp=self.get_clock().now().to_msg())
        self._send(self.pub_diag, DiagnosticArray(header=header, status=[self.diagnostics()]))
        self._watch_for_an_older_twin()


def make_node(scene, duration=None, context=None, node_name=tm.NODE_SIM, start_paused=False):
    """The TsmSimNode (the factory callers and tests use)."""
    return TsmSimNode(scene, duration, context=context, node_name=node_name, start_paused=start_paused)


def write_summary(node, path, wall_time):
    """The run summary of ``tsm-sim run --json`` for the node's simulation, to ``path``."""
    import json

    summary = node.sim.summary(wall_time)
    summary["jit_time"] = node.jit_time
    summary["fault"] = node.fault
    summary["published"] = dict(node.published)  # topic -> messages this node published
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
    pts = pack_particles(xyz, rad, lev, cls, state)  # the cloud's integer fields, checked for uint8
    with open(path, "wb") as fh:  # a file object: np.savez would append .npz to a bare name
        np.savez(
            fh,
            t=np.float64(node.sim.t),
            position=np.asarray(xyz, dtype=np.float64),
            radius=np.asarray(rad, dtype=np.float64),
            level=pts["level"],
            size_class=pts["size_class"],
            state=pts["state"],
            counts=counts_table(node.sim),
        )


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
        while rclpy.ok() and not node.finished and node.refused is None:
            executor.spin_once(timeout_sec=0.1)
        if node.refused is not None:
            raise SceneError(node.refused)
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
