"""Tests of the ROS 2 node tsm_sim: the node runs in its own process (real cross-process discovery) and
is driven from this one through the same services that ``ros2 param set`` and ``ros2 service call`` use.

Every test module gets a ROS_DOMAIN_ID no other process holds (tests/ros_domain.py) and discovery stays
on this host, so parallel runs never hear each other.
"""

import math
import os
import random
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from tests import ros_domain

DOMAIN_ID = ros_domain.allocate(__name__)
os.environ["ROS_DOMAIN_ID"] = str(DOMAIN_ID)
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"

rclpy = pytest.importorskip("rclpy")
from rclpy.node import Node
from rclpy.parameter import Parameter, parameter_value_to_python
from rclpy.parameter_client import AsyncParameterClient
from rcl_interfaces.msg import ParameterEvent
from std_srvs.srv import SetBool, Trigger

from tsm_msgs_py import contract as tm
from tsm_msgs_py import convert
from tsm_sim.geometry import Geometry
from tsm_sim.kinematics import MachineMotion
from tsm_sim.scene import SPECS, Scene, SceneError
from tsm_sim.simulator import Simulator

START_TIMEOUT_S = 180.0  # a cold numba cache compiles the kernels in the node process first


def _plain(v):
    return list(v) if hasattr(v, "__len__") and not isinstance(v, str) else v


def node_env():
    env = dict(
        os.environ, ROS_DOMAIN_ID=str(DOMAIN_ID), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", PYTHONUNBUFFERED="1"
    )
    return env


def start_node(*args):
    """tsm-sim node in a separate process; stderr goes to a pipe read after it ends."""
    cmd = [sys.executable, "-m", "tsm_sim.cli", "node", *args]
    return subprocess.Popen(cmd, env=node_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def stop_node(proc, sig=signal.SIGINT, timeout=20.0):
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
        pytest.fail(f"node did not stop on {sig!r}:\n{out}")
    return proc.returncode, out


class Client:
    """A test node: parameter client, service clients and subscriptions of the contract's topics."""

    def __init__(self, context, name, ns=""):
        self.node = Node(name, context=context)
        self.params = AsyncParameterClient(self.node, f"{ns}/{tm.NODE_SIM}")
        self.reset = self.node.create_client(Trigger, ns + tm.SERVICE_RESET)
        self.pause = self.node.create_client(SetBool, ns + tm.SERVICE_PAUSE)
        self.msgs = {
            t: []
            for t in (
                tm.TOPIC_CLOCK,
                tm.TOPIC_MACHINE_POSE,
                tm.TOPIC_LEVEL_COUNTS,
                tm.TOPIC_PARTICLES,
                tm.TOPIC_MACHINE_MARKERS,
            )
        }
        self.counts_t = []
        for topic in self.msgs:
            cls = tm.TOPICS[topic].msg_class()
            name = topic if topic == tm.TOPIC_CLOCK else ns + topic
            self.node.create_subscription(cls, name, self._cb(topic), tm.qos_profile(topic))
        self.events = []
        self.node.create_subscription(ParameterEvent, "/parameter_events", self.events.append, 100)

    def _cb(self, topic):
        def cb(msg):
            self.msgs[topic].append(msg)
            if topic == tm.TOPIC_LEVEL_COUNTS:
                self.counts_t.append(convert.counts_stamp(msg))

        return cb

    def spin_until(self, pred, timeout, what):
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            self.executor.spin_once(timeout_sec=0.05)
            if pred():
                return
        pytest.fail(f"timed out after {timeout:g} s waiting for {what}")

    def wait(self, future, timeout=20.0, what="a reply"):
        self.spin_until(future.done, timeout, what)
        return future.result()

    def set(self, *params, timeout=20.0):
        return self.wait(self.params.set_parameters(list(params)), timeout, "set_parameters").results

    def get(self, names):
        return [_plain(parameter_value_to_python(v)) for v in self.wait(self.params.get_parameters(names)).values]

    def call(self, client, request):
        assert client.wait_for_service(timeout_sec=30.0)
        return self.wait(client.call_async(request), what=f"{client.srv_name}")

    def sim_time(self):
        clk = self.msgs[tm.TOPIC_CLOCK]
        return convert.to_sec(clk[-1].clock) if clk else -1.0


@pytest.fixture(scope="module")
def context():
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=DOMAIN_ID)
    yield ctx
    ctx.try_shutdown()


def make_client(context, name, ns=""):
    from rclpy.executors import SingleThreadedExecutor

    c = Client(context, name, ns)
    c.executor = SingleThreadedExecutor(context=context)
    c.executor.add_node(c.node)
    return c


@pytest.fixture(scope="class")
def paper_node(context):
    """The paper scene in a node process at wall-clock pace, and a client that sees it."""
    proc = start_node("--ros-args", "-p", "solver.real_time_factor:=1.0")
    client = make_client(context, "tsm_test_paper")
    try:
        client.spin_until(
            lambda: proc.poll() is not None or client.params.services_are_ready(),
            START_TIMEOUT_S,
            "the node's parameter services",
        )
        assert proc.poll() is None, stop_node(proc)[1]
        client.spin_until(lambda: len(client.msgs[tm.TOPIC_MACHINE_POSE]) >= 5, 60.0, "poses")
        yield proc, client
    finally:
        client.node.destroy_node()
        rc, out = stop_node(proc)
        print(out)
        assert rc == 0, out


# ----------------------------------------------------------------------------- parameters
def _axis_azimuth(q):
    """Azimuth [rad] of the vessel's axis R z, R the rotation of the unit quaternion q = (x, y, z, w)."""
    x, y, z, w = q
    return math.atan2(2 * (y * z + x * w), 2 * (x * z - y * w))


def _rate_rpm(poses):
    """Shaft speed [rpm] from consecutive vessel poses: the vessel's axis precesses with the shaft (its
    azimuth is the phase plus a constant, Eq. 7, for the tumbling and the spinning motion alike)."""
    rates = []
    for a, b in zip(poses[:-1], poses[1:]):
        dt = b.stamp_sec - a.stamp_sec
        d = (_axis_azimuth(b.quat_xyzw) - _axis_azimuth(a.quat_xyzw) + math.pi) % (2 * math.pi) - math.pi
        rates.append(d / dt * 60.0 / (2 * math.pi))
    return np.array(rates)


BAD = [
    # (name, type, value, words the reason must contain)
    ("machine.speed_rpm", Parameter.Type.INTEGER, 80, ["Wrong parameter type"]),
    ("machine.speed_rpm", Parameter.Type.DOUBLE, 400.0, ["out of range"]),
    ("machine.speed_rpm", Parameter.Type.DOUBLE, float("nan"), ["speed_rpm"]),
    ("machine.alpha_deg", Parameter.Type.DOUBLE, -1.0, ["out of range"]),
    ("geometry.levels", Parameter.Type.INTEGER, 6, ["read-only"]),
    ("particles.density", Parameter.Type.DOUBLE, 3000.0, ["read-only"]),
    ("mesh.model", Parameter.Type.STRING, "holes", ["mesh.model", "reduced_hole"]),
    ("solver.dt", Parameter.Type.DOUBLE, 0.005, ["solver.dt", "t_c"]),
    ("solver.dt_divisor", Parameter.Type.DOUBLE, 5.0, ["out of range"]),
    ("geometry.radius_m", Parameter.Type.DOUBLE_ARRAY, [0.9], ["read-only"]),
    ("mesh.clearance_ratio", Parameter.Type.DOUBLE_ARRAY, [0.5], ["Wrong parameter type"]),
    ("feed.rate", Parameter.Type.STRING, "fast", ["Wrong parameter type"]),
]


def _random_bad(rng):
    """A random change refused by rclpy's descriptor checks: wrong type, out of range, non-finite or
    read-only (arrays of the right type but a wrong length included: every array key is read-only)."""
    key = rng.choice(sorted(SPECS))
    spec = SPECS[key]
    if spec.read_only:
        if spec.kind.endswith("_array") and rng.random() < 0.5:
            n = (spec.max_len or 10) + 1 + rng.randrange(5) if rng.random() < 0.5 else 0
            if spec.kind == "double_array":
                return Parameter(key, Parameter.Type.DOUBLE_ARRAY, [0.5] * n)
            return Parameter(key, Parameter.Type.INTEGER_ARRAY, [3] * n)
        return (
            Parameter(key, Parameter.Type.STRING, "x")
            if rng.random() < 0.5
            else Parameter(key, Parameter.Type.BOOL, True)
        )
    kind = rng.randrange(4)
    if spec.kind == "double":
        if kind == 0:
            return Parameter(key, Parameter.Type.INTEGER, rng.randrange(-5, 5))
        if kind == 1:
            return Parameter(key, Parameter.Type.DOUBLE, rng.choice([math.nan, math.inf, -math.inf]))
        if kind == 2:
            return Parameter(key, Parameter.Type.DOUBLE, float(spec.hi) * (1.5 + rng.random()) + 1.0)
        return Parameter(key, Parameter.Type.DOUBLE, float(spec.lo) - 1.0 - rng.random())
    if spec.kind == "string":
        return Parameter(key, Parameter.Type.DOUBLE, 1.0)
    return Parameter(key, Parameter.Type.STRING, "true")  # bool keys: a string is refused


# values that pass rclpy's descriptor checks (type, range, writable) for the project's validation to judge:
# the inlet/feed-stream rule (alpha, beta, eccentricity, nozzle radius), the nozzle inside the feed tube, the
# nozzle wider than the largest particle, the time step against t_c, and mesh.model's choices
IN_RANGE = {
    "machine.alpha_deg": lambda r: r.uniform(0.0, 5.0),
    "machine.beta_deg": lambda r: r.uniform(0.0, 5.0),
    "machine.eccentricity_m": lambda r: r.uniform(0.0, 0.3),
    "feed.nozzle_radius_mm": lambda r: r.uniform(5.0, 500.0),
    "feed.nozzle_gap_m": lambda r: r.uniform(0.0, 2.0),
    "solver.dt": lambda r: r.uniform(0.0, 0.01),
    "mesh.model": lambda r: r.choice(
        [
            "",
            "holes",
            "Geometric",
            "reduced_hole ",
            " geometric",
            "reduced-hole",
            "geometric,reduced_hole",
            "REDUCED_HOLE",
            "géométrique",
            "none",
        ]
    ),
}
# pairs that can each be accepted alone and refused together (the inlet/feed-stream rule), sampled in the
# ranges where each is accepted alone in the paper scene (about one draw in ten is refused together)
CROSS_PAIRS = [
    (("machine.eccentricity_m", 0.0, 0.065), ("feed.nozzle_radius_mm", 18.5, 56.5)),
    (("machine.alpha_deg", 0.0, 4.9), ("machine.beta_deg", 0.0, 2.5)),
    (("machine.alpha_deg", 0.0, 4.9), ("feed.nozzle_radius_mm", 18.5, 56.5)),
]


def _param(key, value):
    return Parameter(key, Parameter.Type.STRING if isinstance(value, str) else Parameter.Type.DOUBLE, value)


def _refusal(sim, changes):
    """The reason the project's validation (Simulator.check_changes) gives for changes, None if accepted."""
    try:
        sim.check_changes(changes)
    except SceneError as exc:
        return str(exc)
    return None


def _project_refused(rng, sim):
    """A change in range of a writable key that the project's validation refuses: (Parameter, reason)."""
    for _ in range(5000):
        key = rng.choice(sorted(IN_RANGE))
        value = IN_RANGE[key](rng)
        reason = _refusal(sim, {key: value})
        if reason is not None:
            return _param(key, value), reason
    pytest.fail("no value refused by the project's validation found")


def _cross_refused(rng, sim):
    """Two changes each accepted alone and refused together: ([Parameter, Parameter], reason)."""
    (ka, lo_a, hi_a), (kb, lo_b, hi_b) = rng.choice(CROSS_PAIRS)
    for _ in range(5000):
        a, b = rng.uniform(lo_a, hi_a), rng.uniform(lo_b, hi_b)
        if _refusal(sim, {ka: a}) is None and _refusal(sim, {kb: b}) is None:
            reason = _refusal(sim, {ka: a, kb: b})
            if reason is not None:
                return [_param(ka, a), _param(kb, b)], reason
    pytest.fail(f"no {ka}, {kb} pair refused only together found")


def _tilt_deg(pose, beta_deg):
    """alpha [deg] of a vessel pose: R = A^T has R_zz = cos(alpha) cos(beta) at every phase (Eq. 7)."""
    x, y, _, _ = pose.quat_xyzw
    return math.degrees(math.acos(min(1.0, (1.0 - 2.0 * (x * x + y * y)) / math.cos(math.radians(beta_deg)))))


def _poses_after(c, t, n, timeout=30.0):
    """At least n poses received from now on and stamped after simulated time t (waits for them)."""
    n0 = len(c.msgs[tm.TOPIC_MACHINE_POSE])

    def after():
        return [
            convert.msg_to_pose(m) for m in c.msgs[tm.TOPIC_MACHINE_POSE][n0:] if convert.to_sec(m.header.stamp) > t
        ]

    c.spin_until(lambda: len(after()) >= n, timeout, f"{n} poses after t = {t:.3f} s")
    return after()


def _poses_since_reset(c, n):
    """Poses from the n-th on after the last step back of their stamps (older in-flight ones skipped)."""
    ps = [convert.msg_to_pose(m) for m in c.msgs[tm.TOPIC_MACHINE_POSE][max(n - 1, 0) :]]
    back = [i for i in range(1, len(ps)) if ps[i].stamp_sec < ps[i - 1].stamp_sec]
    return ps[back[-1] :] if back else []


def _pause_and_receive(c):
    """Pause the node (it publishes the state at once); returns (t_pause, the cloud and the counts table
    stamped at the pause)."""
    n_cloud, n_counts = len(c.msgs[tm.TOPIC_PARTICLES]), len(c.msgs[tm.TOPIC_LEVEL_COUNTS])
    res = c.call(c.pause, SetBool.Request(data=True))
    assert res.success, res.message
    t_pause = float(res.message.split("t = ")[1].split()[0])

    def at_pause(stamp):
        return stamp is not None and abs(stamp - t_pause) < 1e-6

    c.spin_until(
        lambda: any(at_pause(convert.to_sec(m.header.stamp)) for m in c.msgs[tm.TOPIC_PARTICLES][n_cloud:]),
        10.0,
        "the cloud at the pause",
    )
    c.spin_until(lambda: any(at_pause(t) for t in c.counts_t[n_counts:]), 10.0, "the counts at the pause")
    cloud = [m for m in c.msgs[tm.TOPIC_PARTICLES][n_cloud:] if at_pause(convert.to_sec(m.header.stamp))][-1]
    k = max(i for i, t in enumerate(c.counts_t) if at_pause(t))
    return t_pause, cloud, convert.msg_to_counts(c.msgs[tm.TOPIC_LEVEL_COUNTS][k])


def _counts_after(c, t, timeout=30.0):
    """The newest level_counts table received from now on and stamped after simulated time t, and its stamp."""
    n0 = len(c.counts_t)

    def newest():
        ks = [k for k in range(n0, len(c.counts_t)) if c.counts_t[k] is not None and c.counts_t[k] > t]
        return ks[-1] if ks else None

    c.spin_until(lambda: newest() is not None, timeout, f"counts after t = {t:.3f} s")
    k = newest()
    return convert.msg_to_counts(c.msgs[tm.TOPIC_LEVEL_COUNTS][k]), c.counts_t[k]


def _check_counts(table, t, feed_rate):
    """The level_counts table is a consistent state: nothing made or lost between the levels."""
    s, g, present, passed = (table[:, j].astype(np.int64) for j in range(4))
    assert g[0] == 0 and passed[0] == 0  # level 1: nothing undersize, a solid floor
    # level k (below the top) gains what fell through the deck above and loses what left or fell on
    np.testing.assert_array_equal(present[:-1], passed[1:] - passed[:-1] - s[:-1] - g[:-1])
    fed = int(present.sum() + s.sum() + g.sum())  # in the machine + left
    assert 0 < fed <= feed_rate * t + 1.0, (fed, feed_rate, t)
    return fed


# keys the tests of TestPaperNode change live (every other parameter keeps its declared value)
LIVE_KEYS = {"machine.speed_rpm", "machine.alpha_deg", "machine.ramp_time_s"}


class TestPaperNode:
    """One node process (the paper scene at wall-clock pace) for all these tests."""

    def test_every_scene_key_is_a_described_parameter(self, paper_node):
        _, c = paper_node
        listed = set(c.wait(c.params.list_parameters()).result.names)
        assert set(SPECS) <= listed
        names = ["machine.speed_rpm", "geometry.levels", "mesh.model", "particles.initial", "publish.pose_rate_hz"]
        d = {x.name: x for x in c.wait(c.params.describe_parameters(names)).descriptors}
        sp = d["machine.speed_rpm"]
        assert "[rpm]" in sp.description and not sp.read_only
        assert sp.floating_point_range[0].from_value == 0.0 and sp.floating_point_range[0].to_value == 300.0
        lv = d["geometry.levels"]
        assert lv.read_only and lv.integer_range[0].from_value == 2 and lv.integer_range[0].to_value == 10
        assert "reduced_hole" in d["mesh.model"].additional_constraints
        assert d["particles.initial"].type == Parameter.Type.DOUBLE_ARRAY.value
        # every key holds the scene's value (the paper scene, -p solver.real_time_factor:=1.0); the keys
        # other tests of this class change live are left out, so the order of the tests does not matter
        keys = sorted(set(SPECS) - LIVE_KEYS)
        want = dict(Scene.defaults().as_flat_dict(), **{"solver.real_time_factor": 1.0})
        assert dict(zip(keys, c.get(keys))) == {k: want[k] for k in keys}
        assert c.get(["feed.mode", "particles.initial"]) == ["continuous", []]

    def test_pose_follows_eq6_7_and_a_speed_change(self, paper_node):
        _, c = paper_node
        # a known history: 50 rpm from t = 0 (a reset keeps the parameters and restarts the motion)
        (res,) = c.set(Parameter("machine.speed_rpm", Parameter.Type.DOUBLE, 50.0))
        assert res.successful, res.reason
        keys = [
            "machine.speed_rpm",
            "machine.alpha_deg",
            "machine.beta_deg",
            "machine.eccentricity_m",
            "machine.plate_u_m",
            "machine.plate_e_m",
            "machine.ramp_time_s",
            "machine.phase0_rad",
            "machine.speed_ramp_time_s",
            "machine.motion",
        ]
        model = MachineMotion(*c.get(keys))
        n = len(c.msgs[tm.TOPIC_MACHINE_POSE])
        res = c.call(c.reset, Trigger.Request())
        assert res.success, res.message

        c.spin_until(lambda: len(_poses_since_reset(c, n)) >= 8, 30.0, "poses after the reset")
        before = _poses_since_reset(c, n)
        assert before[0].stamp_sec == 0.0 and all(p.frame_id == "world" for p in before)
        for p in before:
            r, q = model.pose(p.stamp_sec)
            np.testing.assert_allclose(p.position, r, atol=1e-9)
            assert abs(abs(float(np.dot(q, p.quat_xyzw))) - 1.0) < 1e-9  # same rotation (q ~ -q)
        stamps = np.array([p.stamp_sec for p in before])
        assert np.all(np.diff(stamps) > 0) and np.allclose(np.diff(stamps), 1 / 30, atol=1e-4)  # within a step
        np.testing.assert_allclose(_rate_rpm(before), 50.0, rtol=1e-6)

        n_events = len(c.events)
        (res,) = c.set(Parameter("machine.speed_rpm", Parameter.Type.DOUBLE, 80.0))
        assert res.successful, res.reason
        t_set = c.sim_time()
        # the drive accelerates over machine.speed_ramp_time_s, then turns at the new speed
        after = _poses_after(c, t_set + c.get(["machine.speed_ramp_time_s"])[0] + 0.1, 6)
        np.testing.assert_allclose(_rate_rpm(after), 80.0, rtol=1e-6)
        c.spin_until(
            lambda: any(p.name == "machine.speed_rpm" for e in c.events[n_events:] for p in e.changed_parameters),
            10.0,
            "/parameter_events",
        )
        ev = [
            p
            for e in c.events[n_events:]
            if e.node == "/tsm_sim"
            for p in e.changed_parameters
            if p.name == "machine.speed_rpm"
        ]
        assert ev and ev[-1].value.double_value == 80.0
        assert c.get(["machine.speed_rpm"]) == [80.0]

    def test_tilt_ramps_over_the_ramp_time(self, paper_node):
        """machine.alpha_deg + 3: the published tilt goes linearly from the old to the new value over
        machine.ramp_time_s (docs/model.md section 2), no jump."""
        _, c = paper_node
        ramp = 0.8
        (res,) = c.set(Parameter("machine.ramp_time_s", Parameter.Type.DOUBLE, ramp))
        assert res.successful, res.reason
        a0, beta, rate_hz = c.get(["machine.alpha_deg", "machine.beta_deg", "publish.pose_rate_hz"])
        # settled at a0 (no ramp of an earlier test still running)
        settled = _poses_after(c, c.sim_time() + ramp, 3)
        assert abs(_tilt_deg(settled[-1], beta) - a0) < 1e-9
        a1 = a0 + 3.0 if a0 + 3.0 <= 5.0 else a0 - 3.0
        n = len(c.msgs[tm.TOPIC_MACHINE_POSE])
        (res,) = c.set(Parameter("machine.alpha_deg", Parameter.Type.DOUBLE, a1))
        assert res.successful, res.reason
        t_set = c.sim_time()
        _poses_after(c, t_set + ramp + 0.2, 4)
        poses = [convert.msg_to_pose(m) for m in c.msgs[tm.TOPIC_MACHINE_POSE][n:]]
        t = np.array([p.stamp_sec for p in poses])
        alpha = np.array([_tilt_deg(p, beta) for p in poses])
        up = np.sign(a1 - a0)
        assert np.all(up * np.diff(alpha) >= -1e-9)  # monotone from old to new
        assert np.all((alpha - a0) * up >= -1e-9) and np.all((a1 - alpha) * up >= -1e-9)
        assert abs(alpha[-1] - a1) < 1e-9  # reached the new value
        mid = (np.abs(alpha - a0) > 1e-6) & (np.abs(alpha - a1) > 1e-6)
        assert mid.sum() >= int(0.8 * ramp * rate_hz), alpha  # ~ ramp x rate values in between
        slope = np.polyfit(t[mid], alpha[mid], 1)[0]
        np.testing.assert_allclose(slope, (a1 - a0) / ramp, rtol=1e-6)  # linear, over ramp_time_s
        t_start = t[mid][0] - (alpha[mid][0] - a0) / slope  # where the line leaves a0
        first = int(np.argmax(mid))
        assert first == 0 or t[first - 1] <= t_start + 1e-9  # at a0 until the ramp began
        assert t[mid][-1] - t_start <= ramp + 1e-9 and t[~mid][-1] >= t_start + ramp - 1e-9
        # back to the scene's values for the tests that follow
        for key, value in (("machine.ramp_time_s", Scene.defaults()["machine.ramp_time_s"]), ("machine.alpha_deg", a0)):
            (res,) = c.set(Parameter(key, Parameter.Type.DOUBLE, value))
            assert res.successful, res.reason

    @pytest.mark.parametrize("name,ptype,value,words", BAD, ids=[f"{b[0]}={b[2]!r}" for b in BAD])
    def test_bad_values_are_refused_with_a_reason(self, paper_node, name, ptype, value, words):
        _, c = paper_node
        before = c.get([name])
        (res,) = c.set(Parameter(name, ptype, value))
        assert not res.successful
        for w in words:
            assert w in res.reason, res.reason
        assert c.get([name]) == before

    def test_a_thousand_bad_sets_change_nothing(self, paper_node):
        """1,000 refused sets: caught by rclpy's descriptor checks (type, range, read-only), by the project's
        validation (cross-field and choice rules, values in range), and atomic sets of a good change with a
        bad one or of two changes refused only together. Nothing changes: the parameters, the motion the
        node simulates, the clock, the counts."""
        proc, c = paper_node
        names = sorted(SPECS)
        before = c.get(names)
        assert len(before) == len(names)  # every parameter has a value (none NOT_SET)
        current = dict(zip(names, before))
        speed, alpha, beta, feed_rate = (
            current[k] for k in ("machine.speed_rpm", "machine.alpha_deg", "machine.beta_deg", "feed.rate")
        )
        sim = Simulator(Scene.from_dict(current))  # judges the project's refusals as the node must
        ramps = max(current["machine.ramp_time_s"], current["machine.speed_ramp_time_s"])
        steady = _poses_after(c, c.sim_time() + ramps + 0.2, 4)  # no ramp of an earlier change still running
        np.testing.assert_allclose(_rate_rpm(steady), speed, rtol=1e-6)
        counts0, t0 = _counts_after(c, -1.0)
        fed0 = _check_counts(counts0, t0, feed_rate)

        rng = random.Random(7)
        rclpy_level, project, atomic = [], [], []
        while len(rclpy_level) + len(project) + len(atomic) < 1000:
            u = rng.random()
            if u < 0.47:
                rclpy_level.append(_random_bad(rng))
            elif u < 0.90:
                project.append(_project_refused(rng, sim))
            elif u < 0.95:  # a good change with a refused one: all refused
                good = Parameter("machine.speed_rpm", Parameter.Type.DOUBLE, rng.uniform(10.0, 100.0))
                bad, _ = _project_refused(rng, sim)
                reason = _refusal(sim, {good.name: good.value, bad.name: bad.value})
                atomic.append(([good, bad], reason))
            else:
                atomic.append(_cross_refused(rng, sim))
        assert len(project) > 350 and len(atomic) > 60
        for k in range(0, len(rclpy_level), 50):
            for r in c.set(*rclpy_level[k : k + 50]):
                assert not r.successful and r.reason
        for k in range(0, len(project), 50):
            batch = project[k : k + 50]
            for r, (_, reason) in zip(c.set(*[p for p, _ in batch]), batch):
                assert not r.successful and r.reason == reason  # the project's reason, not rclpy's
        for params, reason in atomic:
            r = c.wait(c.params.set_parameters_atomically(params), what="set_parameters_atomically").result
            assert not r.successful and r.reason == reason

        assert c.get(names) == before
        # the simulation is the same: rotation rate and tilt, a clock that goes on, consistent counts
        t_sets = c.sim_time()
        after = _poses_after(c, t_sets, 6)
        np.testing.assert_allclose(_rate_rpm(after), speed, rtol=1e-6)
        assert all(abs(_tilt_deg(p, beta) - alpha) < 1e-9 for p in after)
        c.spin_until(lambda: c.sim_time() > t_sets + 0.2, 20.0, "the clock to go on")
        counts1, t1 = _counts_after(c, t_sets)
        assert t1 > t0 and _check_counts(counts1, t1, feed_rate) >= fed0
        cumulative = [tm.COUNT_SORTED, tm.COUNT_GANGUE, tm.COUNT_PASSED]
        assert np.all(counts1[:, cumulative] >= counts0[:, cumulative])
        assert proc.poll() is None

    def test_cloud_and_counts_match_the_paused_state(self, paper_node):
        _, c = paper_node
        assert c.call(c.pause, SetBool.Request(data=False)).success  # running, whatever came before
        c.spin_until(
            lambda: c.msgs[tm.TOPIC_PARTICLES] and c.msgs[tm.TOPIC_PARTICLES][-1].width > 10,
            60.0,
            "a cloud with particles",
        )
        t_pause, cloud, counts = _pause_and_receive(c)
        pose = [
            convert.msg_to_pose(m)
            for m in c.msgs[tm.TOPIC_MACHINE_POSE]
            if abs(convert.to_sec(m.header.stamp) - t_pause) < 1e-6
        ][-1]
        pts = convert.cloud_to_particles(cloud)
        sc = Scene.defaults()
        geo = Geometry.from_scene(sc)
        # the cloud and the counts describe the same state
        present = np.bincount(pts["level"], minlength=sc["geometry.levels"] + 1)[1:]
        np.testing.assert_array_equal(present, counts[:, tm.COUNT_PRESENT])
        assert counts[0, tm.COUNT_GANGUE] == 0 and counts[0, tm.COUNT_PASSED] == 0
        # every particle is one of the package's sizes, with its size class, inside the vessel at its pose
        radii = np.asarray(sc["particles.radii_mm"]) / 1000.0
        assert np.all(np.min(np.abs(pts["radius"][:, None] - radii[None, :]), axis=1) < 1e-7)
        np.testing.assert_array_equal(pts["size_class"], geo.target_level(pts["radius"].astype(np.float64)))
        x, y, z, w = pose.quat_xyzw
        rot = np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
            ]
        )
        q_g = np.stack([pts["x"], pts["y"], pts["z"]], axis=1).astype(np.float64)
        q_l = (q_g - pose.position) @ rot  # R^T (q_g - r), row-wise
        rho = np.hypot(q_l[:, 0], q_l[:, 1])
        lev = pts["level"].astype(int) - 1
        in_tube = q_l[:, 2] > geo.z_top
        assert np.all(rho[~in_tube] <= geo.radius[lev[~in_tube]] + 1e-4)
        assert np.all(rho[in_tube] <= geo.inlet_radius + 1e-4)
        falling = pts["state"] == tm.STATE_FALLING
        lo = geo.z[lev] - np.where(falling, 2.0, 0.0) * pts["radius"] - 1e-4
        assert np.all(q_l[:, 2] >= lo)
        assert np.all(q_l[~in_tube, 2] <= geo.z[lev[~in_tube]] + geo.H + pts["radius"][~in_tube] + 1e-4)
        # paused: the clock stands still; resumed: it goes on
        c.spin_until(lambda: len(c.msgs[tm.TOPIC_CLOCK]) > 20, 10.0, "clock")
        time.sleep(0.3)
        c.spin_until(lambda: True, 0.3, "")
        assert abs(c.sim_time() - t_pause) < 1e-9
        res = c.call(c.pause, SetBool.Request(data=False))
        assert res.success
        c.spin_until(lambda: c.sim_time() > t_pause + 0.1, 10.0, "the clock after resume")

    def test_markers_are_latched_in_the_vessel_frame(self, paper_node):
        _, c = paper_node
        late = make_client(c.node.context, "tsm_test_late")
        try:
            late.spin_until(
                lambda: late.msgs[tm.TOPIC_MACHINE_MARKERS] and late.msgs[tm.TOPIC_LEVEL_COUNTS],
                20.0,
                "latched markers and counts for a late subscriber",
            )
            arr = late.msgs[tm.TOPIC_MACHINE_MARKERS][-1]
            assert {m.ns for m in arr.markers} == {"wall", "floor", "deck", "outlet", "inlet"}
            assert all(m.header.frame_id == "vessel" and m.frame_locked for m in arr.markers)
        finally:
            late.node.destroy_node()

    def test_reset_restarts_the_scene(self, paper_node):
        _, c = paper_node
        (res,) = c.set(Parameter("machine.speed_rpm", Parameter.Type.DOUBLE, 65.0))
        assert res.successful, res.reason

        def counted():  # something has left or fallen through a deck since the start
            return (
                bool(c.msgs[tm.TOPIC_LEVEL_COUNTS])
                and convert.msg_to_counts(c.msgs[tm.TOPIC_LEVEL_COUNTS][-1])[
                    :, [tm.COUNT_SORTED, tm.COUNT_GANGUE, tm.COUNT_PASSED]
                ].sum()
                > 0
            )

        c.spin_until(lambda: c.sim_time() > 3.0 and counted(), 60.0, "three simulated seconds and counts")
        n = len(c.msgs[tm.TOPIC_LEVEL_COUNTS])
        n_clk = len(c.msgs[tm.TOPIC_CLOCK])
        n_pose = len(c.msgs[tm.TOPIC_MACHINE_POSE])
        res = c.call(c.reset, Trigger.Request())
        assert res.success, res.message

        def after_reset():
            return [k for k in range(n, len(c.counts_t)) if c.counts_t[k] < 0.05]

        c.spin_until(lambda: after_reset(), 10.0, "counts after the reset")
        counts = convert.msg_to_counts(c.msgs[tm.TOPIC_LEVEL_COUNTS][after_reset()[0]])
        assert counts[:, [tm.COUNT_SORTED, tm.COUNT_GANGUE, tm.COUNT_PASSED]].sum() == 0

        # the clock goes back: /clock keeps only the newest message (depth 1), so a client that lags behind
        # a real-time node may never see t < 0.5; what it must see is a step backwards after the reset
        def clock_went_back():
            t = [convert.to_sec(m.clock) for m in c.msgs[tm.TOPIC_CLOCK][max(n_clk - 1, 0) :]]
            return any(b < a - 1.0 for a, b in zip(t[:-1], t[1:]))

        c.spin_until(clock_went_back, 10.0, "the clock to restart")
        # the live value survives the reset (parameters are the scene): the restarted motion turns at it
        assert c.get(["machine.speed_rpm"]) == [65.0]
        c.spin_until(lambda: len(_poses_since_reset(c, n_pose)) >= 5, 30.0, "poses after the reset")
        np.testing.assert_allclose(_rate_rpm(_poses_since_reset(c, n_pose)), 65.0, rtol=1e-6)

    def test_command_line_verbs_speak_like_ros2(self, paper_node):
        """tsm-sim param/topic/service: the services ros2 param set etc. call, with their output."""

        def cli(*args):
            r = subprocess.run(
                [sys.executable, "-m", "tsm_sim.cli", *args], env=node_env(), capture_output=True, text=True, timeout=60
            )
            return r.returncode, r.stdout, r.stderr

        rc, out, err = cli("param", "set", "/tsm_sim", "machine.speed_rpm", "70")
        assert rc == 1 and "Setting parameter failed: Wrong parameter type" in err
        rc, out, err = cli("param", "set", "/tsm_sim", "machine.speed_rpm", "70.0")
        assert rc == 0 and out.strip() == "Set parameter successful"
        rc, out, err = cli("param", "get", "/tsm_sim", "machine.speed_rpm")
        assert out.strip() == "Double value is: 70.0"
        rc, out, err = cli("param", "describe", "/tsm_sim", "geometry.levels")
        assert "Type: integer" in out and "Read only: true" in out and "Min value: 2" in out
        rc, out, err = cli("topic", "echo", "/tsm/level_counts", "--once")
        assert rc == 0 and out.rstrip().endswith("---")
        assert (
            "  - label: level (1 first)\n" in out
            and "  - label: sorted,gangue,present,passed,present_sorted,present_gangue\n" in out
        )
        rc, out, err = cli("service", "call", "/tsm_sim/pause", "false")
        assert rc == 0 and "success=True" in out


# ----------------------------------------------------------------------------- an analytic scene
def test_resting_spheres_cloud_is_the_static_solution(context, tmp_path):
    """Three spheres on the floor of a still machine: z = h0 + r - m g / k_w, x and y unchanged."""
    scene = tmp_path / "rest.yaml"
    init = [[-0.2, 0.1, 0.06, 0.01], [0.1, -0.3, 0.062, 0.012], [0.3, 0.3, 0.068, 0.018]]
    flat = ", ".join(f"{x}, {y}, {z}, 0.0, 0.0, 0.0, {r}" for x, y, z, r in init)
    scene.write_text(
        "tsm_sim:\n  ros__parameters:\n    machine: {speed_rpm: 0.0, alpha_deg: 0.0, beta_deg: 0.0, "
        "eccentricity_m: 0.0}\n    feed: {mode: none}\n"
        f"    particles: {{initial: [{flat}]}}\n"
    )
    proc = start_node(str(scene), "--ros-args", "-p", "publish.particles_rate_hz:=20.0", "-r", "__ns:=/rest")
    c = make_client(context, "tsm_test_rest", ns="/rest")
    try:
        c.spin_until(
            lambda: (
                proc.poll() is not None
                or any(convert.to_sec(m.header.stamp) >= 0.5 for m in c.msgs[tm.TOPIC_PARTICLES])
            ),
            START_TIMEOUT_S,
            "a cloud after 0.5 s",
        )
        assert proc.poll() is None, stop_node(proc)[1]
        assert c.get(["publish.particles_rate_hz", "feed.mode"]) == [20.0, "none"]
        pts = convert.cloud_to_particles(c.msgs[tm.TOPIC_PARTICLES][-1])
        sc = Scene.defaults()
        k_w, rho, g = sc["contact.wall.stiffness"], sc["particles.density"], sc["solver.gravity"]
        for p, (x, y, _, r) in zip(pts, init):
            m = rho * 4.0 / 3.0 * math.pi * r**3
            assert abs(p["radius"] - r) < 1e-8
            assert abs(p["x"] - x) < 1e-6 and abs(p["y"] - y) < 1e-6
            assert abs(p["z"] - (sc["geometry.base_height_m"] + r - m * g / k_w)) < 1e-6
            assert p["level"] == 1 and p["state"] == tm.STATE_IN_MACHINE
    finally:
        c.node.destroy_node()
        rc, out = stop_node(proc, signal.SIGTERM)
    assert rc == 0 and "shutting down" in out, out


# ----------------------------------------------------------------------------- the simulator's own state
def test_decoded_cloud_and_counts_are_the_simulator_state(context, tmp_path):
    """A subscriber decodes /tsm/particles and /tsm/level_counts through tsm_msgs_py; the node, paused and
    then stopped, writes its simulator's state (--final-state): the two are the same, float32 for float32."""
    out = tmp_path / "final_state"  # no .npz suffix: the file is written under exactly this name
    proc = start_node("--final-state", str(out), "--ros-args", "-r", "__ns:=/final")
    c = make_client(context, "tsm_test_final", ns="/final")
    try:
        c.spin_until(
            lambda: (
                proc.poll() is not None or (c.msgs[tm.TOPIC_PARTICLES] and c.msgs[tm.TOPIC_PARTICLES][-1].width > 40)
            ),
            START_TIMEOUT_S,
            "a cloud of more than 40 particles",
        )
        assert proc.poll() is None, stop_node(proc)[1]
        t_pause, cloud, counts = _pause_and_receive(c)
    finally:
        c.node.destroy_node()
        rc, log = stop_node(proc)  # SIGINT while paused: the state is still the one at the pause
    assert rc == 0 and "shutting down" in log, log
    with np.load(out) as f:
        d = dict(f)
    assert abs(float(d["t"]) - t_pause) < 1e-9
    pts = convert.cloud_to_particles(cloud)
    assert pts.shape[0] == d["position"].shape[0] == cloud.width > 40
    xyz = np.stack([pts["x"], pts["y"], pts["z"]], axis=1)
    np.testing.assert_array_equal(xyz, d["position"].astype(np.float32))
    np.testing.assert_array_equal(pts["radius"], d["radius"].astype(np.float32))
    for name in ("level", "size_class", "state"):
        assert d[name].dtype == np.uint8
        np.testing.assert_array_equal(pts[name], d[name])
    assert d["counts"].dtype == np.uint32
    np.testing.assert_array_equal(counts, d["counts"])


def test_params_file_sets_parameters_at_start(context, tmp_path):
    """--ros-args --params-file FILE (the ROS 2 params-file format, the node's full name as the key)."""
    pf = tmp_path / "params.yaml"
    pf.write_text(
        "/pf/tsm_sim:\n  ros__parameters:\n    machine:\n      speed_rpm: 65.0\n    publish.pose_rate_hz: 50.0\n"
    )
    proc = start_node("--ros-args", "--params-file", str(pf), "-r", "__ns:=/pf")
    c = make_client(context, "tsm_test_params_file", ns="/pf")
    try:
        c.spin_until(
            lambda: proc.poll() is not None or len(c.msgs[tm.TOPIC_MACHINE_POSE]) >= 6, START_TIMEOUT_S, "poses"
        )
        assert proc.poll() is None, stop_node(proc)[1]
        # the poses received while spinning for them (during the parameter request below the depth-10
        # queue of a node running as fast as it can may drop some, which says nothing about the rate)
        poses = [convert.msg_to_pose(m) for m in list(c.msgs[tm.TOPIC_MACHINE_POSE])]
        assert c.get(["machine.speed_rpm", "publish.pose_rate_hz", "machine.alpha_deg"]) == [65.0, 50.0, 1.0]
        np.testing.assert_allclose(np.diff([p.stamp_sec for p in poses]), 1 / 50, atol=1e-4)
        np.testing.assert_allclose(_rate_rpm(poses), 65.0, rtol=1e-6)  # the simulation runs at it
    finally:
        c.node.destroy_node()
        rc, out = stop_node(proc)
    assert rc == 0, out


# ----------------------------------------------------------------------------- command line
def test_node_bad_input_exits_2_without_traceback(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("tsm_sim:\n  ros__parameters:\n    machine: {speed_rpm: 80}\n")
    for args in (
        [str(bad)],
        ["--ros-args", "-p", "machine.speed_rpm:=80"],
        ["--ros-args", "-p", "machine.speed_rpm:=900.0"],
        [str(tmp_path / "missing.yaml")],
        ["--final-state", str(tmp_path / "missing" / "state.npz")],
    ):
        proc = start_node(*args)
        out, _ = proc.communicate(timeout=60)
        assert proc.returncode == 2, out
        assert "Traceback" not in out and ("speed_rpm" in out or "missing" in out), out
