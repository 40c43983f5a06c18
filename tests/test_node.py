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
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter, parameter_value_to_python  # noqa: E402
from rclpy.parameter_client import AsyncParameterClient  # noqa: E402
from rcl_interfaces.msg import ParameterEvent  # noqa: E402
from std_srvs.srv import SetBool, Trigger  # noqa: E402

from tsm_msgs_py import contract as tm  # noqa: E402
from tsm_msgs_py import convert  # noqa: E402
from tsm_sim.geometry import Geometry  # noqa: E402
from tsm_sim.kinematics import MachineMotion  # noqa: E402
from tsm_sim.scene import SPECS, Scene  # noqa: E402

START_TIMEOUT_S = 180.0   # a cold numba cache compiles the kernels in the node process first


def _plain(v):
    return list(v) if hasattr(v, "__len__") and not isinstance(v, str) else v


def node_env():
    env = dict(os.environ, ROS_DOMAIN_ID=str(DOMAIN_ID), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               PYTHONUNBUFFERED="1")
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
        self.msgs = {t: [] for t in (tm.TOPIC_CLOCK, tm.TOPIC_MACHINE_POSE, tm.TOPIC_LEVEL_COUNTS,
                                     tm.TOPIC_PARTICLES, tm.TOPIC_MACHINE_MARKERS)}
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
        client.spin_until(lambda: proc.poll() is not None or client.params.services_are_ready(),
                          START_TIMEOUT_S, "the node's parameter services")
        assert proc.poll() is None, stop_node(proc)[1]
        client.spin_until(lambda: len(client.msgs[tm.TOPIC_MACHINE_POSE]) >= 5, 60.0, "poses")
        yield proc, client
    finally:
        client.node.destroy_node()
        rc, out = stop_node(proc)
        print(out)
        assert rc == 0, out


# ----------------------------------------------------------------------------- parameters
def _rate_rpm(poses):
    """Rotation rate [rpm] from consecutive vessel orientations: the angle of q2 q1^-1 over the time."""
    rates = []
    for a, b in zip(poses[:-1], poses[1:]):
        dt = b.stamp_sec - a.stamp_sec
        ang = 2.0 * math.acos(min(1.0, abs(float(np.dot(a.quat_xyzw, b.quat_xyzw)))))
        rates.append(ang / dt * 60.0 / (2 * math.pi))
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
    """A random refused change: wrong type, out of range, non-finite, read-only or an unknown choice."""
    key = rng.choice(sorted(SPECS))
    spec = SPECS[key]
    if spec.read_only:
        return Parameter(key, Parameter.Type.STRING, "x") if rng.random() < 0.5 else \
            Parameter(key, Parameter.Type.BOOL, True)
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
        return Parameter(key, Parameter.Type.STRING, f"no_such_{rng.randrange(100)}") if kind < 2 else \
            Parameter(key, Parameter.Type.DOUBLE, 1.0)
    return Parameter(key, Parameter.Type.STRING, "true")   # bool keys: a string is refused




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
        assert c.get(["machine.speed_rpm", "solver.real_time_factor", "feed.mode", "particles.initial"]) == \
            [50.0, 1.0, "continuous", []]


    def test_pose_follows_eq6_7_and_a_speed_change(self, paper_node):
        _, c = paper_node
        sc = Scene.defaults()
        model = MachineMotion(sc["machine.speed_rpm"], sc["machine.alpha_deg"], sc["machine.beta_deg"],
                              sc["machine.eccentricity_m"], sc["machine.plate_u_m"], sc["machine.plate_e_m"],
                              sc["machine.ramp_time_s"], sc["machine.phase0_rad"])
        before = [convert.msg_to_pose(m) for m in c.msgs[tm.TOPIC_MACHINE_POSE]]
        assert all(p.frame_id == "world" for p in before)
        for p in before:
            r, q = model.pose(p.stamp_sec)
            np.testing.assert_allclose(p.position, r, atol=1e-9)
            assert abs(abs(float(np.dot(q, p.quat_xyzw))) - 1.0) < 1e-9   # same rotation (q ~ -q)
        stamps = np.array([p.stamp_sec for p in before])
        assert np.all(np.diff(stamps) > 0) and np.allclose(np.diff(stamps), 1 / 30, atol=1e-4)  # within a step
        np.testing.assert_allclose(_rate_rpm(before), 50.0, rtol=1e-6)

        n_events = len(c.events)
        (res,) = c.set(Parameter("machine.speed_rpm", Parameter.Type.DOUBLE, 80.0))
        assert res.successful, res.reason
        t_set = c.sim_time()
        # the drive accelerates over machine.speed_ramp_time_s (0.5 s), then turns at the new speed
        t_done = t_set + Scene.defaults()["machine.speed_ramp_time_s"] + 0.1
        c.spin_until(lambda: sum(convert.to_sec(m.header.stamp) > t_done
                                 for m in c.msgs[tm.TOPIC_MACHINE_POSE]) >= 6, 30.0, "poses after the change")
        after = [convert.msg_to_pose(m) for m in c.msgs[tm.TOPIC_MACHINE_POSE]
                 if convert.to_sec(m.header.stamp) > t_done]
        np.testing.assert_allclose(_rate_rpm(after), 80.0, rtol=1e-6)
        c.spin_until(lambda: any(p.name == "machine.speed_rpm" for e in c.events[n_events:]
                                 for p in e.changed_parameters), 10.0, "/parameter_events")
        ev = [p for e in c.events[n_events:] if e.node == "/tsm_sim" for p in e.changed_parameters
              if p.name == "machine.speed_rpm"]
        assert ev and ev[-1].value.double_value == 80.0
        assert c.get(["machine.speed_rpm"]) == [80.0]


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
        proc, c = paper_node
        names = sorted(SPECS)
        before = c.get(names)
        assert len(before) == len(names)   # every parameter has a value (none NOT_SET)
        rng = random.Random(7)
        bad = [_random_bad(rng) for _ in range(1000)]
        refused = 0
        for k in range(0, len(bad), 50):
            results = c.set(*bad[k:k + 50])
            refused += sum(not r.successful and len(r.reason) > 0 for r in results)
        assert refused == 1000
        assert c.get(names) == before
        t0 = c.sim_time()
        c.spin_until(lambda: c.sim_time() > t0 + 0.2, 20.0, "the clock to go on")
        assert proc.poll() is None


    def test_cloud_and_counts_match_the_paused_state(self, paper_node):
        _, c = paper_node
        c.spin_until(lambda: c.msgs[tm.TOPIC_PARTICLES] and c.msgs[tm.TOPIC_PARTICLES][-1].width > 10, 60.0,
                     "a cloud with particles")
        n_cloud, n_counts = len(c.msgs[tm.TOPIC_PARTICLES]), len(c.msgs[tm.TOPIC_LEVEL_COUNTS])
        res = c.call(c.pause, SetBool.Request(data=True))
        assert res.success, res.message
        t_pause = float(res.message.split("t = ")[1].split()[0])
        c.spin_until(lambda: any(abs(convert.to_sec(m.header.stamp) - t_pause) < 1e-6
                                 for m in c.msgs[tm.TOPIC_PARTICLES][n_cloud:]), 10.0, "the cloud at the pause")
        c.spin_until(lambda: any(t is not None and abs(t - t_pause) < 1e-6
                                 for t in c.counts_t[n_counts:]), 10.0, "the counts at the pause")
        cloud = [m for m in c.msgs[tm.TOPIC_PARTICLES][n_cloud:] if abs(convert.to_sec(m.header.stamp) - t_pause) < 1e-6][-1]
        k = max(i for i, t in enumerate(c.counts_t) if t is not None and abs(t - t_pause) < 1e-6)
        counts = convert.msg_to_counts(c.msgs[tm.TOPIC_LEVEL_COUNTS][k])
        pose = [convert.msg_to_pose(m) for m in c.msgs[tm.TOPIC_MACHINE_POSE]
                if abs(convert.to_sec(m.header.stamp) - t_pause) < 1e-6][-1]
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
        rot = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
        q_g = np.stack([pts["x"], pts["y"], pts["z"]], axis=1).astype(np.float64)
        q_l = (q_g - pose.position) @ rot          # R^T (q_g - r), row-wise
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


    def test_markers_are_latched_in_world(self, paper_node):
        _, c = paper_node
        late = make_client(c.node.context, "tsm_test_late")
        try:
            late.spin_until(lambda: late.msgs[tm.TOPIC_MACHINE_MARKERS] and late.msgs[tm.TOPIC_LEVEL_COUNTS], 20.0,
                            "latched markers and counts for a late subscriber")
            arr = late.msgs[tm.TOPIC_MACHINE_MARKERS][-1]
            assert {m.ns for m in arr.markers} == {"wall", "floor", "deck", "outlet", "inlet"}
            assert all(m.header.frame_id == "world" for m in arr.markers)
        finally:
            late.node.destroy_node()


    def test_reset_restarts_the_scene(self, paper_node):
        _, c = paper_node
        c.spin_until(lambda: c.sim_time() > 3.0, 30.0, "three simulated seconds")
        n = len(c.msgs[tm.TOPIC_LEVEL_COUNTS])
        n_clk = len(c.msgs[tm.TOPIC_CLOCK])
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
            t = [convert.to_sec(m.clock) for m in c.msgs[tm.TOPIC_CLOCK][max(n_clk - 1, 0):]]
            return any(b < a - 1.0 for a, b in zip(t[:-1], t[1:]))
        c.spin_until(clock_went_back, 10.0, "the clock to restart")
        # the live value survives the reset (parameters are the scene)
        assert c.get(["machine.speed_rpm"]) == [80.0]

    def test_command_line_verbs_speak_like_ros2(self, paper_node):
        """tsm-sim param/topic/service: the services ros2 param set etc. call, with their output."""
        def cli(*args):
            r = subprocess.run([sys.executable, "-m", "tsm_sim.cli", *args], env=node_env(), capture_output=True,
                               text=True, timeout=60)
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
        assert "  - label: level (1 first)\n" in out and "  - label: sorted,gangue,present,passed\n" in out
        rc, out, err = cli("service", "call", "/tsm_sim/pause", "false")
        assert rc == 0 and "success=True" in out


# ----------------------------------------------------------------------------- an analytic scene
def test_resting_spheres_cloud_is_the_static_solution(context, tmp_path):
    """Three spheres on the floor of a still machine: z = h0 + r - m g / k_w, x and y unchanged."""
    scene = tmp_path / "rest.yaml"
    init = [[-0.2, 0.1, 0.06, 0.01], [0.1, -0.3, 0.062, 0.012], [0.3, 0.3, 0.068, 0.018]]
    flat = ", ".join(f"{x}, {y}, {z}, 0.0, 0.0, 0.0, {r}" for x, y, z, r in init)
    scene.write_text("tsm_sim:\n  ros__parameters:\n    machine: {speed_rpm: 0.0, alpha_deg: 0.0, beta_deg: 0.0, "
                     "eccentricity_m: 0.0}\n    feed: {mode: none}\n"
                     f"    particles: {{initial: [{flat}]}}\n")
    proc = start_node(str(scene), "--ros-args", "-p", "publish.particles_rate_hz:=20.0", "-r", "__ns:=/rest")
    c = make_client(context, "tsm_test_rest", ns="/rest")
    try:
        c.spin_until(lambda: proc.poll() is not None or any(convert.to_sec(m.header.stamp) >= 0.5
                                                           for m in c.msgs[tm.TOPIC_PARTICLES]),
                     START_TIMEOUT_S, "a cloud after 0.5 s")
        assert proc.poll() is None, stop_node(proc)[1]
        assert c.get(["publish.particles_rate_hz", "feed.mode"]) == [20.0, "none"]
        pts = convert.cloud_to_particles(c.msgs[tm.TOPIC_PARTICLES][-1])
        sc = Scene.defaults()
        k_w, rho, g = sc["contact.wall.stiffness"], sc["particles.density"], sc["solver.gravity"]
        for p, (x, y, _, r) in zip(pts, init):
            m = rho * 4.0 / 3.0 * math.pi * r ** 3
            assert abs(p["radius"] - r) < 1e-8
            assert abs(p["x"] - x) < 1e-6 and abs(p["y"] - y) < 1e-6
            assert abs(p["z"] - (sc["geometry.base_height_m"] + r - m * g / k_w)) < 1e-6
            assert p["level"] == 1 and p["state"] == tm.STATE_IN_MACHINE
    finally:
        c.node.destroy_node()
        rc, out = stop_node(proc, signal.SIGTERM)
    assert rc == 0 and "shutting down" in out, out


# ----------------------------------------------------------------------------- command line
def test_node_bad_input_exits_2_without_traceback(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("tsm_sim:\n  ros__parameters:\n    machine: {speed_rpm: 80}\n")
    for args in ([str(bad)], ["--ros-args", "-p", "machine.speed_rpm:=80"],
                 ["--ros-args", "-p", "machine.speed_rpm:=900.0"], [str(tmp_path / "missing.yaml")]):
        proc = start_node(*args)
        out, _ = proc.communicate(timeout=60)
        assert proc.returncode == 2, out
        assert "Traceback" not in out and ("speed_rpm" in out or "missing" in out), out
