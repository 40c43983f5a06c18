"""The ros2-like verbs (tsm_sim.rostool) against a real sim node in another process, and against topics
of other nodes (this process publishes some): topic list|info|hz|echo, node list, service call, with
ros2's output and the exit codes of tsm_sim.cli_common.
"""

import os
import re
import signal
import subprocess
import sys
import threading
import time

import pytest

from tests import ros_domain

DOMAIN_ID = ros_domain.allocate(__name__)
os.environ["ROS_DOMAIN_ID"] = str(DOMAIN_ID)
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"

from tsm_sim import rostool

START_TIMEOUT_S = 180.0  # a cold numba cache compiles the kernels in the node process first
HZ_LINE = re.compile(
    r"^average rate: (\d+\.\d{3})\n\tmin: (\d+\.\d{3})s max: (\d+\.\d{3})s "
    r"std dev: (\d+\.\d{5})s window: (\d+)$"
)


def env():
    return dict(
        os.environ, ROS_DOMAIN_ID=str(DOMAIN_ID), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", PYTHONUNBUFFERED="1"
    )


def tool(*args, timeout=60):
    """tsm-sim ARGS in a process of its own: (exit code, stdout, stderr)."""
    r = subprocess.run(
        [sys.executable, "-m", "tsm_sim.cli", *args],
        env=env(),
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )
    return r.returncode, r.stdout, r.stderr


def tool_bg(*args):
    return subprocess.Popen(
        [sys.executable, "-m", "tsm_sim.cli", *args],
        env=env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


# ----------------------------------------------------------------------------- ROS-free parts
def test_rate_meter_is_ros2_topic_hz():
    """Gaps of 0.1 s and 0.3 s: 1 / mean gap, min, max, the population standard deviation, the window in
    messages (gaps + 1), and a report only when a message came since the last one."""
    m = rostool.RateMeter(window=10000)
    assert m.report() is None
    for t in (0.0, 0.1, 0.2, 0.5, 0.6):
        m.add(round(t * 1e9))
    # gaps 0.1, 0.1, 0.3, 0.1: mean 0.15, population std dev sqrt(3 * 0.05**2 + 0.15**2) / 2 = 0.0866
    assert m.report() == ("average rate: 6.667\n\tmin: 0.100s max: 0.300s std dev: 0.08660s window: 5")
    assert m.report() is None
    m.add(round(0.7 * 1e9))
    assert m.report().startswith("average rate: 7.143\n")  # 5 gaps over 0.7 s
    w = rostool.RateMeter(window=3)  # three messages: the last two gaps
    for t in (0.0, 0.5, 0.6, 0.7):
        w.add(round(t * 1e9))
    assert w.report() == "average rate: 10.000\n\tmin: 0.100s max: 0.100s std dev: 0.00000s window: 3"


def test_node_verb_is_told_from_the_sim_node():
    assert rostool.is_node_verb(["node", "list"]) and rostool.is_node_verb(["node", "list", "-a"])
    assert not rostool.is_node_verb(["node"]) and not rostool.is_node_verb(["node", "config/scene.yaml"])
    assert not rostool.is_node_verb(["topic", "list"])


def test_types_import_and_bad_types_are_refused():
    pytest.importorskip("std_msgs")
    from std_msgs.msg import String
    from std_srvs.srv import SetBool

    assert rostool.import_type("std_msgs/msg/String") is String
    assert rostool.import_type("std_msgs/String") is String
    assert rostool.import_type("std_srvs/srv/SetBool", "srv") is SetBool
    for name, kind, words in (
        ("std_msgs/msg/Nope", "msg", "unknown msg type 'std_msgs/msg/Nope'"),
        ("nope_msgs/msg/X", "msg", "no nope_msgs.msg.X is installed"),
        ("String", "msg", "pkg/msg/Type is required"),
        ("std_srvs/srv/SetBool", "msg", "is a srv type; a msg type"),
        ("std_msgs/msg/String; rm", "msg", "is not a msg type"),
    ):
        with pytest.raises(rostool.BadInput, match=re.escape(words)):
            rostool.import_type(name, kind)


def test_request_fields_from_yaml():
    pytest.importorskip("std_srvs")
    from rcl_interfaces.srv import SetParameters
    from std_srvs.srv import SetBool

    req = rostool.set_fields(SetBool.Request(), {"data": True})
    assert req.data is True
    # nested messages and sequences of messages, an integer where a double is declared
    req = rostool.set_fields(
        SetParameters.Request(),
        {"parameters": [{"name": "machine.speed_rpm", "value": {"type": 3, "double_value": 80}}]},
    )
    assert req.parameters[0].name == "machine.speed_rpm" and req.parameters[0].value.double_value == 80.0
    with pytest.raises(rostool.BadInput, match=r"has no field 'dat'; fields: data"):
        rostool.set_fields(SetBool.Request(), {"dat": True})
    with pytest.raises(rostool.BadInput, match=r"data = 3: a boolean \(true or false\) is required"):
        rostool.set_fields(SetBool.Request(), {"data": 3})
    with pytest.raises(rostool.BadInput, match=r"parameters\[0\].value.type = 'x': an integer 0..255 \(uint8\)"):
        rostool.set_fields(SetParameters.Request(), {"parameters": [{"value": {"type": "x"}}]})
    with pytest.raises(rostool.BadInput, match=r"parameters\[0\].value.type = 256: an integer 0..255"):
        rostool.set_fields(SetParameters.Request(), {"parameters": [{"value": {"type": 256}}]})
    with pytest.raises(rostool.BadInput, match=r"parameters\[0\].name = 5: a string"):
        rostool.set_fields(SetParameters.Request(), {"parameters": [{"name": 5}]})
    with pytest.raises(rostool.BadInput, match=r"parameters = 'x': a list"):
        rostool.set_fields(SetParameters.Request(), {"parameters": "x"})
    req = rostool.set_fields(
        SetParameters.Request(), {"parameters": [{"value": {"type": 8, "double_array_value": [1, 2.5]}}]}
    )
    assert list(req.parameters[0].value.double_array_value) == [1.0, 2.5]
    with pytest.raises(rostool.BadInput, match=r"must be a YAML mapping"):
        rostool.set_fields(SetBool.Request(), [True])


# ----------------------------------------------------------------------------- against a sim node
rclpy = pytest.importorskip("rclpy")
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from rosgraph_msgs.msg import Clock
from std_msgs.msg import String, UInt32MultiArray
from std_srvs.srv import SetBool

from tsm_msgs_py import contract as tm


class Probe:
    """A node of this process, spun on a thread: other nodes' topics for the tool to find."""

    def __init__(self):
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, domain_id=DOMAIN_ID)
        self.node = rclpy.node.Node("tsm_test_rostool_probe", context=self.ctx)
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self.lock = threading.Lock()
        self._stop = False
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self):
        while not self._stop:
            with self.lock:
                self.ex.spin_once(timeout_sec=0.02)
            time.sleep(0.001)

    def wait(self, pred, timeout, what):
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            with self.lock:
                if pred():
                    return
            time.sleep(0.05)
        pytest.fail(f"timed out after {timeout:g} s waiting for {what}")

    def call(self, future, what):
        self.wait(future.done, 10.0, what)
        return future.result()

    def close(self):
        self._stop = True
        self._thread.join(timeout=10)
        self.node.destroy_node()
        self.ctx.try_shutdown()


@pytest.fixture(scope="module")
def sim():
    """A sim node on wall-clock pace (real_time_factor 1), running, and a probe of this process."""
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "tsm_sim.cli",
            "node",
            "--duration",
            "600",
            "--start-paused",
            "--ros-args",
            "-p",
            "solver.real_time_factor:=1.0",
        ],
        env=env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    probe = Probe()
    try:
        with probe.lock:
            pause = probe.node.create_client(SetBool, tm.SERVICE_PAUSE)
        probe.wait(lambda: proc.poll() is not None or pause.service_is_ready(), START_TIMEOUT_S, "the sim node")
        assert proc.poll() is None, proc.communicate()[0]
        clock = []
        with probe.lock:
            probe.node.create_subscription(Clock, tm.TOPIC_CLOCK, lambda m: clock.append(m.clock.sec), 10)
            fut = pause.call_async(SetBool.Request(data=False))
        assert probe.call(fut, "resume").success
        # past the first steps (their warm-up keeps the node's process busy, and its discovery slow)
        probe.wait(lambda: clock and clock[-1] >= 1, 120.0, "one simulated second")
        yield proc, probe
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        try:
            proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()
        probe.close()


def _cli_endpoint(probe, topic, pid, subscriptions=True):
    """The tool's process (its hidden node _tsm_sim_cli_<pid>) has an endpoint on ``topic``."""
    get = probe.node.get_subscriptions_info_by_topic if subscriptions else probe.node.get_publishers_info_by_topic
    return any(i.node_name == f"_tsm_sim_cli_{pid}" for i in get(topic))


def test_topic_list_shows_every_topic_with_its_type(sim):
    _, probe = sim
    with probe.lock:
        probe.node.create_publisher(String, "/tsm_test/chatter", 10)
    rc, out, err = tool("topic", "list", "-t", "--spin-time", "5")
    assert rc == 0, err
    lines = out.splitlines()
    assert lines == sorted(lines)
    for spec in tm.TOPICS.values():
        if spec.name != tm.TOPIC_EFFICIENCY:  # the monitor's, not running here
            assert f"{spec.name} [{spec.type}]" in lines, (spec.name, out)
    assert "/tsm_test/chatter [std_msgs/msg/String]" in lines
    assert "/parameter_events [rcl_interfaces/msg/ParameterEvent]" in lines
    rc, plain, _ = tool("topic", "list", "--spin-time", "5")
    assert rc == 0 and plain.splitlines() == [line.split(" [")[0] for line in lines]
    rc, n, _ = tool("topic", "list", "-c", "--spin-time", "5")
    assert rc == 0 and int(n) == len(lines)


def test_node_list_shows_the_nodes_but_not_itself(sim):
    rc, out, err = tool("node", "list", "--spin-time", "5")
    assert rc == 0, err
    lines = out.splitlines()
    assert "/tsm_sim" in lines and "/tsm_test_rostool_probe" in lines and lines == sorted(lines)
    assert not any(n.split("/")[-1].startswith("_") for n in lines), out  # hidden nodes, this tool's own too
    rc, n, _ = tool("node", "list", "-c", "--spin-time", "5")
    assert rc == 0 and int(n) == len(lines)


def test_topic_info_counts_the_endpoints(sim):
    _, probe = sim
    with probe.lock:
        for _ in range(2):
            probe.node.create_subscription(
                UInt32MultiArray, tm.TOPIC_LEVEL_COUNTS, lambda m: None, tm.qos_profile(tm.TOPIC_LEVEL_COUNTS)
            )
    probe.wait(lambda: probe.node.count_subscribers(tm.TOPIC_LEVEL_COUNTS) == 2, 10.0, "the subscriptions")
    rc, out, err = tool("topic", "info", tm.TOPIC_LEVEL_COUNTS, "--spin-time", "5")
    assert rc == 0, err
    assert out.splitlines() == ["Type: std_msgs/msg/UInt32MultiArray", "Publisher count: 1", "Subscription count: 2"]
    rc, out, err = tool("topic", "info", tm.TOPIC_LEVEL_COUNTS, "--verbose", "--spin-time", "5")
    assert rc == 0, err
    pub = out.split("Publisher count: 1\n\n")[1].split("Subscription count:")[0]
    assert "Node name: tsm_sim\nNode namespace: /\nTopic type: std_msgs/msg/UInt32MultiArray\n" in pub
    assert "Endpoint type: PUBLISHER" in pub and "  Reliability: RELIABLE\n" in pub
    assert "  Durability: TRANSIENT_LOCAL\n" in pub
    assert out.count("Node name: tsm_test_rostool_probe") == 2 and out.count("Endpoint type: SUBSCRIPTION") == 2
    # relative names resolve under /, as in ros2
    rc, rel, _ = tool("topic", "info", tm.TOPIC_LEVEL_COUNTS.lstrip("/"))
    assert rc == 0 and rel.splitlines()[0] == "Type: std_msgs/msg/UInt32MultiArray"


def test_topic_hz_reports_like_ros2(sim):
    rc, out, err = tool("topic", "hz", tm.TOPIC_MACHINE_POSE, "--times", "2")
    assert rc == 0, err
    reports = [HZ_LINE.match(r) for r in re.split(r"\n(?=average rate)", out.strip())]
    assert len(reports) == 2 and all(reports), out
    for m in reports:
        rate, lo, hi, std, window = (float(x) for x in m.groups())
        # the average of the gaps lies between the smallest and the largest, the spread within their range
        assert lo - 5e-4 <= 1.0 / rate <= hi + 5e-4 and 0.0 <= std <= hi - lo + 5e-5 and window >= 2
    assert int(reports[1].group(5)) > int(reports[0].group(5))  # the window fills


def test_topic_echo_any_topic_as_yaml(sim):
    _, probe = sim
    # /parameter_events: changes made while echo listens (again until one reaches it: the echo's reader
    # may match the sim node's writer after the probe has seen the reader)
    proc = tool_bg("topic", "echo", "/parameter_events", "--once", "--timeout", "30")
    try:
        probe.wait(lambda: _cli_endpoint(probe, "/parameter_events", proc.pid), 30.0, "the echo's subscription")
        with probe.lock:
            params = AsyncParameterClient(probe.node, "/tsm_sim")
        t_end, k = time.monotonic() + 30.0, 0
        while proc.poll() is None and time.monotonic() < t_end:
            with probe.lock:
                fut = params.set_parameters([Parameter("machine.speed_rpm", Parameter.Type.DOUBLE, 61.0 + k % 2)])
            assert probe.call(fut, "set_parameters").results[0].successful
            k += 1
            time.sleep(0.5)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert out.endswith("---\n") and out.count("---\n") == 1
    assert (
        "node: /tsm_sim\n" in out and "changed_parameters:\n- name: machine.speed_rpm\n  value:\n    type: 3\n" in out
    )
    assert re.search(r"^    double_value: 6[12]\.0$", out, re.MULTILINE), out

    # /diagnostics, published by this process: --times 2, two YAML documents
    with probe.lock:
        pub = probe.node.create_publisher(DiagnosticArray, "/diagnostics", 10)

        def beat():
            arr = DiagnosticArray()
            arr.status.append(DiagnosticStatus(level=DiagnosticStatus.WARN, name="probe: heartbeat", message="ok"))
            pub.publish(arr)

        probe.node.create_timer(0.1, beat)
    rc, out, err = tool("topic", "echo", "/diagnostics", "--times", "2")
    assert rc == 0, err
    docs = out.split("---\n")
    assert len(docs) == 3 and docs[2] == ""
    for d in docs[:2]:
        # a byte (the level) and a string that YAML must quote, as ros2 prints them; the sim node publishes
        # its own status on /diagnostics too, once a second
        assert d.startswith("header:\n  stamp:\n") and (
            "- level: \"\\x01\"\n  name: 'probe: heartbeat'\n  message: ok\n" in d
            or re.search(r"- level: \"\\x0[0-3]\"\n  name: 'tsm_sim: simulation'\n", d)
        ), d

    # a type given: the topic need not be on the graph yet
    proc = tool_bg(
        "topic", "echo", "/tsm_test/late", "std_msgs/msg/String", "--once", "--timeout", "30", "--spin-time", "1"
    )
    try:
        probe.wait(lambda: _cli_endpoint(probe, "/tsm_test/late", proc.pid), 30.0, "the echo's subscription")
        with probe.lock:
            late = probe.node.create_publisher(String, "/tsm_test/late", 10)
        t_end = time.monotonic() + 30.0
        while proc.poll() is None and time.monotonic() < t_end:
            with probe.lock:
                late.publish(String(data="hello twin"))
            time.sleep(0.2)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert out == "data: hello twin\n---\n"


def test_topic_echo_of_the_twin_topics(sim):
    rc, out, err = tool("topic", "echo", tm.TOPIC_PARTICLES, "--once", "--no-arr")
    assert rc == 0, err
    assert "fields: '<sequence type: sensor_msgs/msg/PointField, length: 7>'\n" in out
    assert "  frame_id: world\n" in out and re.search(
        r"^data: '<sequence type: uint8, length: \d+>'$", out, re.MULTILINE
    ), out
    rc, out, err = tool("topic", "echo", "/tsm/level_counts", "--once")
    assert rc == 0 and out.rstrip().endswith("---")
    assert "  - label: level (1 first)\n" in out


def _call_lines(out):
    """service call's output; ros2's 'waiting for service...' line first when discovery was slow."""
    lines = out.splitlines()
    return lines[1:] if lines[:1] == ["waiting for service to become available..."] else lines


def test_service_call_in_ros2_syntax_and_the_short_form(sim):
    rc, out, err = tool("service", "call", tm.SERVICE_PAUSE, "std_srvs/srv/SetBool", "{data: true}")
    assert rc == 0, (out, err)
    lines = _call_lines(out)
    assert lines[:3] == ["requester: making request: std_srvs.srv.SetBool_Request(data=True)", "", "response:"]
    assert re.fullmatch(
        r"std_srvs\.srv\.SetBool_Response\(success=True, message='paused at t = [0-9.]+ s'\)", lines[3]
    ), lines[3]
    paused_at = float(re.search(r"t = ([0-9.]+) s", lines[3]).group(1))
    # the short form: the type from the graph
    rc, out, err = tool("service", "call", tm.SERVICE_PAUSE, "false")
    assert rc == 0 and "std_srvs.srv.SetBool_Request(data=False)" in out, err
    resumed_at = float(re.search(r"running at t = ([0-9.]+) s", out).group(1))
    assert resumed_at == pytest.approx(paused_at, abs=1e-9)  # no step while paused
    # the ros2 form, no values: the default request (Trigger has none)
    rc, out, err = tool("service", "call", tm.SERVICE_RESET, "std_srvs/srv/Trigger")
    assert rc == 0 and "std_srvs.srv.Trigger_Request()" in out and "success=True" in out, (out, err)


@pytest.mark.parametrize(
    "args, words",
    [
        (("topic", "echo", "/a b"), ["'/a b' is not a valid topic name"]),
        (("topic", "info", "/tsm/nope"), ["/tsm/nope is not a topic on the graph (waited 4 s)", "/tsm/particles"]),
        (("topic", "hz", "/tsm/nope", "--spin-time", "0.5"), ["/tsm/nope is not a topic on the graph"]),
        (("topic", "echo", "/tsm/particles", "foo_msgs/msg/Bar"), ["unknown msg type 'foo_msgs/msg/Bar'"]),
        (("topic", "echo", "/tsm/particles", "Bar"), ["'Bar' is not a msg type", "pkg/msg/Type"]),
        (("topic", "echo", "/tsm/particles", "--times", "0"), ["--times", "'0'", ">= 1"]),
        (
            ("service", "call", "/tsm_sim/pause", "std_srvs/srv/SetBool", "{data: 3}"),
            ["data = 3", "boolean (true or false)"],
        ),
        (("service", "call", "/tsm_sim/pause", "std_srvs/srv/SetBool", "{dat: true}"), ["no field 'dat'", "data"]),
        (("service", "call", "/tsm_sim/pause", "std_srvs/srv/SetBool", "[1"), ["'[1' is not YAML"]),
        (("service", "call", "/tsm_sim/pause", "std_srvs/srv/Nope"), ["unknown srv type 'std_srvs/srv/Nope'"]),
        (("service", "call", "/tsm_sim/pause", "std_msgs/msg/String"), ["is a msg type; a srv type"]),
        (("service", "call", "/tsm_sim/pause", "maybe"), ["std_srvs/srv/SetBool: give true or false", "'maybe'"]),
        (("service", "call", "/tsm_sim/nothing"), ["/tsm_sim/nothing is not a service on the graph", "/tsm_sim/pause"]),
        (
            ("service", "call", "/tsm_sim/pause", "std_srvs/srv/SetBool", "{data: true}", "x"),
            ["at most TYPE and VALUES"],
        ),
        (("node", "list", "--spin-time", "-1"), ["--spin-time", "'-1'"]),
    ],
)
def test_bad_names_types_and_values_exit_2_with_one_line(sim, args, words):
    rc, out, err = tool(*args)
    assert rc == 2, (args, rc, out, err)
    err = err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert all(w in err for w in words), (args, err)
