"""Tests of the tf2_msgs interfaces that the install step builds (tools/build_interfaces.py).

``make install`` builds interfaces/tf2_msgs with the rosidl generators and installs it into the
environment, so these tests fail (they do not skip) when tf2_msgs is not importable. The message layout
and type hashes are checked against rosbags' ROS 2 Jazzy type store, an implementation independent of the
rosidl build; a TFMessage with a world -> vessel transform goes between two nodes of one process and to a
subscriber in a fresh interpreter, started without any path variable set, which must get it bit for bit.

Every test module gets a ROS_DOMAIN_ID no other process holds (tests/ros_domain.py) and discovery stays
on this host.
"""

import json
import math
import os
import subprocess
import sys
import time

import pytest

from tests import ros_domain

DOMAIN_ID = ros_domain.allocate(__name__)
os.environ["ROS_DOMAIN_ID"] = str(DOMAIN_ID)
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"

rclpy = pytest.importorskip("rclpy")
from builtin_interfaces.msg import Duration, Time
from geometry_msgs.msg import TransformStamped
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.typesys import Stores, get_typestore

try:
    from tf2_msgs.action import LookupTransform
    from tf2_msgs.msg import TF2Error, TFMessage
    from tf2_msgs.srv import FrameGraph

    TF2_ERROR = None
except ImportError as exc:  # the install step did not provide it: every test fails with the reason
    TF2_ERROR = exc

WAIT_S = 30.0
JAZZY = get_typestore(Stores.ROS2_JAZZY)
TF_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)

# world -> vessel: a translation and a rotation of 30 degrees about an axis that is not a coordinate axis
HALF = math.radians(30.0) / 2.0
AXIS = (1.0 / math.sqrt(3.0),) * 3
TRANSFORM = {
    "sec": 12,
    "nanosec": 345_678_901,
    "frame_id": "world",
    "child_frame_id": "vessel",
    "translation": (0.125, -0.5, 1.75),
    "rotation": tuple(math.sin(HALF) * a for a in AXIS) + (math.cos(HALF),),
}

SUBSCRIBER = r"""
import json, sys
import rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy
from tf2_msgs.msg import TFMessage
rclpy.init()
node = rclpy.create_node("tf_listener_test")
got = []
node.create_subscription(TFMessage, "/tf", got.append, QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
print("ready", flush=True)
while not got and rclpy.ok():
    rclpy.spin_once(node, timeout_sec=0.1)
t = got[0].transforms[0]
print(json.dumps({"count": len(got[0].transforms), "sec": t.header.stamp.sec, "nanosec": t.header.stamp.nanosec,
                  "frame_id": t.header.frame_id, "child_frame_id": t.child_frame_id,
                  "translation": [t.transform.translation.x, t.transform.translation.y, t.transform.translation.z],
                  "rotation": [t.transform.rotation.x, t.transform.rotation.y, t.transform.rotation.z,
                               t.transform.rotation.w],
                  "hex": [v.hex() for v in (t.transform.translation.x, t.transform.translation.y,
                                            t.transform.translation.z, t.transform.rotation.x,
                                            t.transform.rotation.y, t.transform.rotation.z,
                                            t.transform.rotation.w)]}), flush=True)
node.destroy_node()
rclpy.shutdown()
"""


@pytest.fixture(autouse=True)
def _tf2_msgs_installed():
    if TF2_ERROR is not None:
        pytest.fail(
            f"tf2_msgs is not importable ({TF2_ERROR}); `make install` builds and installs it "
            "(tools/build_interfaces.py)"
        )


@pytest.fixture(scope="module")
def context():
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=DOMAIN_ID)
    yield ctx
    ctx.try_shutdown()


def tf_message():
    t = TransformStamped()
    t.header.stamp = Time(sec=TRANSFORM["sec"], nanosec=TRANSFORM["nanosec"])
    t.header.frame_id = TRANSFORM["frame_id"]
    t.child_frame_id = TRANSFORM["child_frame_id"]
    t.transform.translation.x, t.transform.translation.y, t.transform.translation.z = TRANSFORM["translation"]
    (t.transform.rotation.x, t.transform.rotation.y, t.transform.rotation.z, t.transform.rotation.w) = TRANSFORM[
        "rotation"
    ]
    return TFMessage(transforms=[t])


def assert_transform(t):
    """The received TransformStamped is the one sent, every float bit for bit."""
    assert (t.header.stamp.sec, t.header.stamp.nanosec) == (TRANSFORM["sec"], TRANSFORM["nanosec"])
    assert (t.header.frame_id, t.child_frame_id) == ("world", "vessel")
    tr, q = t.transform.translation, t.transform.rotation
    assert (tr.x, tr.y, tr.z) == TRANSFORM["translation"]
    assert (q.x, q.y, q.z, q.w) == TRANSFORM["rotation"]
    assert math.isclose(q.x**2 + q.y**2 + q.z**2 + q.w**2, 1.0, rel_tol=0, abs_tol=1e-15)


def test_interfaces_match_ros2_jazzy():
    """Type names, constants and fields of all four interfaces are those of ROS 2 Jazzy's tf2_msgs."""
    assert TFMessage.get_fields_and_field_types() == {"transforms": "sequence<geometry_msgs/TransformStamped>"}
    assert [
        (name, getattr(TF2Error, name))
        for name in (
            "NO_ERRORS",
            "LOOKUP_ERROR",
            "CONNECTIVITY_ERROR",
            "EXTRAPOLATION_ERROR",
            "INVALID_ARGUMENT_ERROR",
            "TIMEOUT_ERROR",
            "TRANSFORM_ERROR",
        )
    ] == [
        ("NO_ERRORS", 0),
        ("LOOKUP_ERROR", 1),
        ("CONNECTIVITY_ERROR", 2),
        ("EXTRAPOLATION_ERROR", 3),
        ("INVALID_ARGUMENT_ERROR", 4),
        ("TIMEOUT_ERROR", 5),
        ("TRANSFORM_ERROR", 6),
    ]
    assert TF2Error.get_fields_and_field_types() == {"error": "uint8", "error_string": "string"}
    assert FrameGraph.Request.get_fields_and_field_types() == {}
    assert FrameGraph.Response.get_fields_and_field_types() == {"frame_yaml": "string"}
    assert LookupTransform.Goal.get_fields_and_field_types() == {
        "target_frame": "string",
        "source_frame": "string",
        "source_time": "builtin_interfaces/Time",
        "timeout": "builtin_interfaces/Duration",
        "target_time": "builtin_interfaces/Time",
        "fixed_frame": "string",
        "advanced": "boolean",
    }
    assert LookupTransform.Result.get_fields_and_field_types() == {
        "transform": "geometry_msgs/TransformStamped",
        "error": "tf2_msgs/TF2Error",
    }
    assert LookupTransform.Feedback.get_fields_and_field_types() == {}


def test_wire_format_is_ros2_jazzy_cdr():
    """rclpy's CDR bytes of a TFMessage and a TF2Error decode with rosbags' Jazzy type store (an
    independent CDR implementation), and rosbags' bytes have the same length and decode with rclpy."""
    raw = serialize_message(tf_message())
    decoded = JAZZY.deserialize_cdr(raw, "tf2_msgs/msg/TFMessage")
    (t,) = decoded.transforms
    assert (t.header.stamp.sec, t.header.stamp.nanosec, t.header.frame_id, t.child_frame_id) == (
        TRANSFORM["sec"],
        TRANSFORM["nanosec"],
        "world",
        "vessel",
    )
    assert (t.transform.translation.x, t.transform.translation.y, t.transform.translation.z) == TRANSFORM["translation"]
    assert (
        t.transform.rotation.x,
        t.transform.rotation.y,
        t.transform.rotation.z,
        t.transform.rotation.w,
    ) == TRANSFORM["rotation"]
    # same layout (length); the bytes differ only in CDR padding, which Fast CDR leaves unwritten
    theirs = bytes(JAZZY.serialize_cdr(decoded, "tf2_msgs/msg/TFMessage"))
    assert len(theirs) == len(raw)
    (back,) = deserialize_message(theirs, TFMessage).transforms
    assert_transform(back)

    err = TF2Error(error=TF2Error.EXTRAPOLATION_ERROR, error_string="vessel: extrapolation into the future")
    e = JAZZY.deserialize_cdr(serialize_message(err), "tf2_msgs/msg/TF2Error")
    assert (e.error, e.error_string) == (3, "vessel: extrapolation into the future")
    theirs = bytes(JAZZY.serialize_cdr(e, "tf2_msgs/msg/TF2Error"))
    assert len(theirs) == len(serialize_message(err))
    assert deserialize_message(theirs, TF2Error) == err


def test_service_and_action_types_serialize():
    """The service and action type supports were built: a LookupTransform goal and result and a
    FrameGraph response survive the rmw's serializer."""
    goal = LookupTransform.Goal(
        target_frame="world",
        source_frame="vessel",
        source_time=Time(sec=3),
        timeout=Duration(sec=1, nanosec=500_000_000),
        fixed_frame="world",
        advanced=True,
    )
    result = LookupTransform.Result(transform=tf_message().transforms[0], error=TF2Error(error=TF2Error.NO_ERRORS))
    response = FrameGraph.Response(frame_yaml="world: {parent: ''}\nvessel: {parent: world}\n")
    for msg in (goal, result, response):
        back = deserialize_message(serialize_message(msg), type(msg))
        assert back == msg
        assert back is not msg
    assert_transform(deserialize_message(serialize_message(result), LookupTransform.Result).transform)


def test_publisher_and_subscriber_in_one_process(context):
    """Two nodes exchange a TFMessage on /tf; discovery reports the type and the Jazzy type hash."""
    pub_node = Node("tf_test_broadcaster", context=context)
    sub_node = Node("tf_test_listener", context=context)
    try:
        got = []
        sub_node.create_subscription(TFMessage, "/tf", got.append, TF_QOS)
        pub = pub_node.create_publisher(TFMessage, "/tf", TF_QOS)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(pub_node)
        executor.add_node(sub_node)
        deadline = time.monotonic() + WAIT_S
        while pub.get_subscription_count() < 1 and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        assert pub.get_subscription_count() == 1, "the subscription was never matched"
        pub.publish(tf_message())
        while not got and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        assert len(got) == 1, "no TFMessage arrived"
        assert len(got[0].transforms) == 1
        assert_transform(got[0].transforms[0])

        (info,) = sub_node.get_publishers_info_by_topic("/tf")
        assert (info.node_name, info.topic_type) == ("tf_test_broadcaster", "tf2_msgs/msg/TFMessage")
        assert str(info.topic_type_hash) == JAZZY.hash_rihs01("tf2_msgs/msg/TFMessage")
        executor.shutdown()
    finally:
        pub_node.destroy_node()
        sub_node.destroy_node()


def test_subscriber_in_a_fresh_interpreter_receives_it(context):
    """A subscriber in another process (a fresh interpreter with no path variables set) gets the
    world -> vessel transform that this process publishes."""
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in ("PYTHONPATH", "LD_LIBRARY_PATH", "AMENT_PREFIX_PATH", "_ROS_WHEELS_BOOTSTRAP_COMPLETE")
    }
    env.update(ROS_DOMAIN_ID=str(DOMAIN_ID), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, "-c", SUBSCRIBER], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    node = Node("tf_test_broadcaster_x", context=context)
    try:
        pub = node.create_publisher(TFMessage, "/tf", TF_QOS)
        deadline = time.monotonic() + WAIT_S
        while proc.poll() is None and time.monotonic() < deadline:
            if pub.get_subscription_count() > 0:
                pub.publish(tf_message())
            time.sleep(0.1)
        if proc.poll() is None:
            proc.kill()
        out, err = proc.communicate(timeout=10)
    finally:
        node.destroy_node()
    assert proc.returncode == 0, f"subscriber exited {proc.returncode}:\n{out}\n{err}"
    lines = out.strip().splitlines()
    assert lines[0] == "ready"
    got = json.loads(lines[-1])
    assert got["count"] == 1
    assert (got["sec"], got["nanosec"], got["frame_id"], got["child_frame_id"]) == (
        TRANSFORM["sec"],
        TRANSFORM["nanosec"],
        "world",
        "vessel",
    )
    assert got["hex"] == [v.hex() for v in TRANSFORM["translation"] + TRANSFORM["rotation"]]
