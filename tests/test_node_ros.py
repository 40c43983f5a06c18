"""The sim node as ROS tools meet it: steady stepping under use_sim_time, TF, QoS, /diagnostics, the clock
switch, and two namespaced twins side by side. Each node runs in its own process on this module's
ROS_DOMAIN_ID (tests/ros_domain.py), discovery on this host only.
"""

import math
import os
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
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import PointCloud2

from tsm_msgs_py import contract as tm
from tsm_msgs_py import convert
from tsm_sim.scene import Scene

START_TIMEOUT_S = 180.0  # a cold numba cache compiles the kernels in the node process first
SMALL = ["-p", "feed.rate:=40.0", "-p", "solver.real_time_factor:=1.0"]


def start_node(*ros_args, duration=None):
    cmd = [sys.executable, "-m", "tsm_sim.cli", "node"]
    if duration is not None:
        cmd += ["--duration", str(duration)]
    cmd += ["--ros-args", *ros_args]
    env = dict(
        os.environ, ROS_DOMAIN_ID=str(DOMAIN_ID), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", PYTHONUNBUFFERED="1"
    )
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def stop_node(proc, timeout=20.0):
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    return proc.returncode, out


@pytest.fixture(scope="module")
def context():
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=DOMAIN_ID)
    yield ctx
    ctx.try_shutdown()


class Listener:
    """A test node with subscriptions; ``spin_until`` spins its own executor."""

    def __init__(self, context, name):
        from rclpy.executors import SingleThreadedExecutor

        self.node = Node(name, context=context)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self.msgs = {}

    def listen(self, topic, cls, qos):
        self.msgs[topic] = []
        self.node.create_subscription(cls, topic, self.msgs[topic].append, qos)
        return self.msgs[topic]

    def spin_until(self, pred, timeout, what):
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            self.executor.spin_once(timeout_sec=0.05)
            if pred():
                return
        pytest.fail(f"timed out after {timeout:g} s waiting for {what}")

    def spin_for(self, seconds):
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            self.executor.spin_once(timeout_sec=0.05)

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()


def clock_s(msg):
    return convert.to_sec(msg.clock)


def test_use_sim_time_true_does_not_stop_the_node(context):
    """With use_sim_time:=true the stepping timer still runs (it is on the steady clock), and /clock moves
    at about real time (real_time_factor 1)."""
    proc = start_node("-p", "use_sim_time:=true", *SMALL)
    lis = Listener(context, "tsm_test_sim_time")
    try:
        clocks = lis.listen("/clock", Clock, 10)
        lis.spin_until(lambda: clocks and clock_s(clocks[-1]) > 0.5, START_TIMEOUT_S, "/clock beyond 0.5 s")
        t1, w1 = clock_s(clocks[-1]), time.monotonic()
        lis.spin_until(lambda: clock_s(clocks[-1]) > t1 + 1.0, 30.0, "one more simulated second")
        rate = (clock_s(clocks[-1]) - t1) / (time.monotonic() - w1)
        assert 0.3 < rate < 1.5, rate  # paced at real_time_factor 1 (a busy host runs behind)
        # and a set of use_sim_time on the running node (as any participant may send) does not stop it
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter

        cli = lis.node.create_client(SetParameters, "/tsm_sim/set_parameters")
        assert cli.wait_for_service(timeout_sec=30.0)
        fut = cli.call_async(
            SetParameters.Request(parameters=[Parameter("use_sim_time", Parameter.Type.BOOL, True).to_parameter_msg()])
        )
        lis.spin_until(fut.done, 20.0, "the parameter reply")
        t2 = clock_s(clocks[-1])
        lis.spin_until(lambda: clock_s(clocks[-1]) > t2 + 0.5, 30.0, "the clock after setting use_sim_time")
    finally:
        lis.close()
        rc, out = stop_node(proc)
    assert rc == 0, out
    assert "use_sim_time is true" in out


def _quat_close(q, want):
    return abs(abs(float(np.dot(q, want))) - 1.0) < 1e-6


def test_tf_diagnostics_qos_and_latched_markers(context):
    """One node: /tf carries world -> vessel at the pose of Eq. 6-7 (the same as /tsm/machine_pose),
    /tf_static the level frames, /diagnostics the node's status, /tsm/particles reaches a reliable
    subscriber (RViz's default), and the markers are latched in the vessel frame."""
    from tf2_msgs.msg import TFMessage
    from visualization_msgs.msg import MarkerArray

    proc = start_node(*SMALL, "-p", "publish.particles_rate_hz:=5.0")
    lis = Listener(context, "tsm_test_tf")
    static_qos = QoSProfile(
        depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
    )
    try:
        tf = lis.listen("/tf", TFMessage, 100)
        tf_static = lis.listen("/tf_static", TFMessage, static_qos)
        diags = lis.listen("/diagnostics", DiagnosticArray, 10)
        clouds = lis.listen(
            tm.TOPIC_PARTICLES, PointCloud2, QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE)
        )
        markers = lis.listen(tm.TOPIC_MACHINE_MARKERS, MarkerArray, static_qos)
        lis.spin_until(
            lambda: tf and tf_static and len(diags) >= 2 and clouds and markers,
            START_TIMEOUT_S,
            "/tf, /tf_static, /diagnostics, the cloud and the markers",
        )
        lis.spin_for(1.0)
    finally:
        lis.close()
        stop_node(proc)
    # /tf: world -> vessel, at the pose the kinematics give for the stamp
    from tsm_sim.simulator import Simulator

    sim = Simulator(Scene.defaults().with_changes({"feed.rate": 40.0}))
    motion = sim.motion
    checked = 0
    for msg in tf:
        for t in msg.transforms:
            assert (t.header.frame_id, t.child_frame_id) == ("world", "vessel")
            ts = convert.to_sec(t.header.stamp)
            pos, quat = motion.pose(ts)
            tr, ro = t.transform.translation, t.transform.rotation
            np.testing.assert_allclose([tr.x, tr.y, tr.z], pos, atol=1e-9)
            assert _quat_close([ro.x, ro.y, ro.z, ro.w], quat)
            checked += 1
    assert checked >= 3
    # /tf_static: level_k in vessel at the level's floor height
    static = tf_static[-1].transforms
    assert [t.child_frame_id for t in static] == [f"level_{k + 1}" for k in range(5)]
    assert all(t.header.frame_id == "vessel" for t in static)
    np.testing.assert_allclose([t.transform.translation.z for t in static], sim.geometry.z, atol=1e-12)
    # /diagnostics: the simulation's status, with its keys
    st = [s for d in diags for s in d.status if s.name == "tsm_sim: simulation"]
    assert st and st[-1].level in (DiagnosticStatus.OK, DiagnosticStatus.WARN)
    kv = {v.key: v.value for v in st[-1].values}
    assert {"sim_time_s", "real_time_factor", "real_time_factor_set", "lag_s", "dt_us", "fault", "lost"} <= set(kv)
    assert float(kv["real_time_factor_set"]) == 1.0 and kv["lost"] == "0" and kv["fault"] == ""
    assert float(kv["sim_time_s"]) > 0 and float(kv["lag_s"]) >= 0
    # the cloud reached a reliable subscription; the markers are in the vessel frame, frame-locked
    assert clouds[-1].header.frame_id == "world" and clouds[-1].width >= 0
    assert all(m.header.frame_id == "vessel" and m.frame_locked for m in markers[-1].markers)


def test_best_effort_cloud_and_no_clock(context):
    """publish.particles_reliability:=best_effort offers best effort (a reliable subscription is
    incompatible and gets nothing, a best-effort one gets the cloud); publish.clock:=false publishes no
    clock."""
    proc = start_node(
        *SMALL,
        "-p",
        "publish.particles_reliability:=best_effort",
        "-p",
        "publish.clock:=false",
        "-p",
        "publish.particles_rate_hz:=5.0",
    )
    lis = Listener(context, "tsm_test_qos")
    try:
        reliable = lis.listen(
            tm.TOPIC_PARTICLES, PointCloud2, QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE)
        )
        lis.msgs["be"] = best = []
        lis.node.create_subscription(
            PointCloud2, tm.TOPIC_PARTICLES, best.append, QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT)
        )
        clocks = lis.listen("/clock", Clock, 10)
        lis.spin_until(lambda: len(best) >= 3, START_TIMEOUT_S, "best-effort clouds")
        lis.spin_for(0.5)
        pubs = lis.node.get_publishers_info_by_topic(tm.TOPIC_PARTICLES)
        clock_pubs = lis.node.get_publishers_info_by_topic("/clock")
    finally:
        lis.close()
        stop_node(proc)
    assert reliable == [] and clocks == []
    assert [p.qos_profile.reliability for p in pubs] == [ReliabilityPolicy.BEST_EFFORT]
    assert clock_pubs == []


def test_two_namespaced_twins_side_by_side(context):
    """Two twins under /line1 and /line2 with frame prefixes: each has its own clock and its own TF frames,
    and neither hears the other's."""
    from tf2_msgs.msg import TFMessage

    a = start_node("-r", "__ns:=/line1", "-p", "publish.frame_prefix:=line1/", *SMALL)
    b = start_node("-r", "__ns:=/line2", "-p", "publish.frame_prefix:=line2/", *SMALL, "-p", "machine.speed_rpm:=150.0")
    lis = Listener(context, "tsm_test_two")
    try:
        c1 = lis.listen("/line1/clock", Clock, 10)
        c2 = lis.listen("/line2/clock", Clock, 10)
        root = lis.listen("/clock", Clock, 10)
        tf = lis.listen("/tf", TFMessage, 100)
        p1 = lis.listen("/line1" + tm.TOPIC_MACHINE_POSE, tm.TOPICS[tm.TOPIC_MACHINE_POSE].msg_class(), 10)
        lis.spin_until(
            lambda: c1 and c2 and clock_s(c1[-1]) > 0.3 and clock_s(c2[-1]) > 0.3, START_TIMEOUT_S, "both clocks"
        )
        lis.spin_until(
            lambda: {t.child_frame_id for m in tf for t in m.transforms} >= {"line1/vessel", "line2/vessel"},
            30.0,
            "both vessel frames",
        )
    finally:
        lis.close()
        stop_node(a)
        stop_node(b)
    assert root == []
    frames = {(t.header.frame_id, t.child_frame_id) for m in tf for t in m.transforms}
    assert frames == {("world", "line1/vessel"), ("world", "line2/vessel")}
    # line1's TF is line1's pose (50 rpm), not line2's (150 rpm)
    sim_pose = {convert.to_sec(p.header.stamp): p for p in p1}
    for m in tf:
        for t in m.transforms:
            ts = convert.to_sec(t.header.stamp)
            if t.child_frame_id == "line1/vessel" and ts in sim_pose:
                q = sim_pose[ts].pose.orientation
                r = t.transform.rotation
                assert math.isclose(abs(q.x * r.x + q.y * r.y + q.z * r.z + q.w * r.w), 1.0, abs_tol=1e-9)


def test_bad_frame_prefix_is_refused_at_start():
    proc = start_node("-p", "publish.frame_prefix:=/bad prefix")
    try:
        out, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 2, out
    assert "publish.frame_prefix" in out and "Traceback" not in out


def _set_remote(lis, node_name, *params):
    from rcl_interfaces.srv import SetParameters

    cli = lis.node.create_client(SetParameters, f"{node_name}/set_parameters")
    assert cli.wait_for_service(timeout_sec=START_TIMEOUT_S)
    fut = cli.call_async(SetParameters.Request(parameters=[p.to_parameter_msg() for p in params]))
    lis.spin_until(fut.done, 30.0, "the parameter reply")
    return fut.result().results


def test_locked_node_refuses_sets_from_other_nodes(context):
    """security.lock: a set from another process is refused with a reason, except the writable keys; an
    unknown name is refused naming it; a 1 MB value is not echoed back in full."""
    from rclpy.parameter import Parameter

    proc = start_node(
        *SMALL, "-p", "security.lock:=true", "-p", "security.writable:=machine.speed_rpm", "-r", "__node:=tsm_locked"
    )
    lis = Listener(context, "tsm_test_lock")
    try:
        (r,) = _set_remote(lis, "/tsm_locked", Parameter("machine.alpha_deg", Parameter.Type.DOUBLE, 3.0))
        assert not r.successful and "machine.alpha_deg is locked" in r.reason and "security.lock" in r.reason
        (r,) = _set_remote(lis, "/tsm_locked", Parameter("use_sim_time", Parameter.Type.BOOL, True))
        assert not r.successful and "use_sim_time is locked" in r.reason
        (r,) = _set_remote(lis, "/tsm_locked", Parameter("machine.speed_rpm", Parameter.Type.DOUBLE, 80.0))
        assert r.successful, r.reason
        (r,) = _set_remote(lis, "/tsm_locked", Parameter("no.such_key", Parameter.Type.DOUBLE, 1.0))
        assert not r.successful and "unknown parameter 'no.such_key'" in r.reason
        (r,) = _set_remote(lis, "/tsm_locked", Parameter("machine.speed_rpm", Parameter.Type.STRING, "x" * 10**6))
        assert not r.successful and len(r.reason) < 1000
        # the node still runs, with the writable change applied
        clocks = lis.listen("/clock", Clock, 10)
        lis.spin_until(lambda: clocks and clock_s(clocks[-1]) > 0.2, 60.0, "the clock of the locked node")
    finally:
        lis.close()
        rc, out = stop_node(proc)
    assert rc == 0, out
    assert "machine.speed_rpm 50.0 -> 80.0" in out


def test_a_second_node_of_the_same_name_is_refused(context):
    """A node started twice on one name and domain: the second exits 2 with one line, the first runs on."""
    first = start_node(*SMALL)
    lis = Listener(context, "tsm_test_twice")
    try:
        clocks = lis.listen("/clock", Clock, 10)
        lis.spin_until(lambda: clocks and clock_s(clocks[-1]) > 0.2, START_TIMEOUT_S, "the first node's clock")
        second = start_node(*SMALL)
        out, _ = second.communicate(timeout=120)
        assert second.returncode == 2, out
        assert "already runs on ROS_DOMAIN_ID" in out and "Traceback" not in out
        t = clock_s(clocks[-1])
        lis.spin_until(lambda: clock_s(clocks[-1]) > t + 0.2, 30.0, "the first node's clock after the refusal")
    finally:
        lis.close()
        rc, out = stop_node(first)
    assert rc == 0, out
