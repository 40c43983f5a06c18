"""The message contract (tsm_msgs_py): layouts, QoS, converters (round trips), definitions, markers."""

import math
import subprocess
import sys

import numpy as np
import pytest

import tsm_msgs_py as tm
from tsm_msgs_py.definitions import SEPARATOR, dependencies, field_base_type, message_definition

convert = pytest.importorskip("tsm_msgs_py.convert")


# ---------------------------------------------------------------------------- contract (ROS-free)
def test_contract_and_definitions_import_without_rclpy():
    code = (
        "import sys, tsm_msgs_py, tsm_msgs_py.contract, tsm_msgs_py.definitions;"
        "tsm_msgs_py.message_definition('std_msgs/msg/Header');"
        "bad = [m for m in sys.modules if m.split('.')[0] in ('rclpy', 'sensor_msgs', 'std_msgs')];"
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_topic_names_reexported_and_specs():
    assert tm.TOPIC_PARTICLES == "/tsm/particles" and tm.NODE_SIM == "tsm_sim"
    assert tm.SERVICE_RESET == "/tsm_sim/reset" and tm.FRAME_VESSEL == "vessel"
    assert set(tm.TOPICS) == {
        tm.TOPIC_CLOCK,
        tm.TOPIC_MACHINE_POSE,
        tm.TOPIC_PARTICLES,
        tm.TOPIC_LEVEL_COUNTS,
        tm.TOPIC_EFFICIENCY,
        tm.TOPIC_MACHINE_MARKERS,
    }
    for name, spec in tm.TOPICS.items():
        assert spec.name == name and spec.type.count("/msg/") == 1 and spec.depth >= 1
        assert spec.msg_class().__name__ == spec.type.split("/")[-1]
    assert tm.TOPICS[tm.TOPIC_PARTICLES].frame_id == tm.FRAME_WORLD
    assert tm.topic_spec("particles") is tm.TOPICS[tm.TOPIC_PARTICLES]
    with pytest.raises(KeyError):
        tm.topic_spec("/nope")


def test_qos_profiles():
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, ReliabilityPolicy, qos_profile_sensor_data

    # the cloud is offered reliable (REP 2003: RViz and Foxglove subscribe reliable by default); consumers
    # take the sensor-data profile, which matches either offering
    p = tm.qos_profile(tm.TOPIC_PARTICLES)
    assert p.reliability == ReliabilityPolicy.RELIABLE
    assert p.durability == DurabilityPolicy.VOLATILE and p.depth == qos_profile_sensor_data.depth
    c = tm.consumer_qos(tm.TOPIC_PARTICLES)
    assert c.reliability == ReliabilityPolicy.BEST_EFFORT == qos_profile_sensor_data.reliability
    assert c.durability == DurabilityPolicy.VOLATILE and c.depth == qos_profile_sensor_data.depth
    assert tm.consumer_qos(tm.TOPIC_LEVEL_COUNTS).reliability == ReliabilityPolicy.RELIABLE
    for t in (tm.TOPIC_LEVEL_COUNTS, tm.TOPIC_MACHINE_MARKERS, tm.TOPIC_EFFICIENCY):
        q = tm.qos_profile(t)
        assert q.reliability == ReliabilityPolicy.RELIABLE
        assert q.durability == DurabilityPolicy.TRANSIENT_LOCAL
    c = tm.qos_profile(tm.TOPICS[tm.TOPIC_CLOCK])
    assert c.depth == 1 and c.history == HistoryPolicy.KEEP_LAST
    assert tm.qos_profile(tm.TOPIC_MACHINE_POSE).reliability == ReliabilityPolicy.RELIABLE


def test_particle_dtype_layout():
    dt = tm.PARTICLE_DTYPE
    assert dt.names == tm.PARTICLE_FIELDS
    for n in ("x", "y", "z", "radius"):
        assert dt.fields[n][0] == np.dtype("<f4") and dt.fields[n][1] % 4 == 0
    for n in ("level", "size_class", "state"):
        assert dt.fields[n][0] == np.dtype("u1")
    assert tm.POINT_STEP == dt.itemsize == 20
    assert (tm.STATE_IN_MACHINE, tm.STATE_FALLING, tm.STATE_LEFT) == (0, 1, 2)
    # fields do not overlap and fit in a point
    spans = sorted((off, off + dt.fields[n][0].itemsize) for n, off, _, _ in tm.particle_fields())
    assert all(a[1] <= b[0] for a, b in zip(spans, spans[1:])) and spans[-1][1] <= dt.itemsize


def test_layout_labels_and_split_sec():
    assert tm.COUNT_COLUMNS == ("sorted", "gangue", "present", "passed", "present_sorted", "present_gangue")
    assert tm.COUNT_DIM_LABELS == ("level (1 first)", "sorted,gangue,present,passed,present_sorted,present_gangue")
    assert tm.EFFICIENCY_ROWS == ("cumulative", "window")
    assert tm.efficiency_columns(3) == ("c", "c_1", "c_2", "c_3")
    assert tm.efficiency_dim_labels(3) == ("cumulative,window", "c,c_1,c_2,c_3")
    assert tm.split_sec(1.5) == (1, 500_000_000)
    assert tm.split_sec(2.9999999999) == (3, 0)
    assert tm.split_sec(-1.7) == (-2, 300_000_000)
    assert tm.split_sec(0.000000001) == (0, 1)


# ---------------------------------------------------------------------------- converters
def _random_particles(rng, n=3500):
    xyz = rng.uniform(-0.5, 1.5, size=(n, 3)).astype(np.float32)
    r = rng.uniform(0.002, 0.02, size=n).astype(np.float32)
    return xyz, r, rng.integers(1, 5, n), rng.integers(1, 5, n), rng.integers(0, 3, n)


def test_cloud_round_trip_exact(rng):
    from sensor_msgs.msg import PointField

    xyz, r, lev, cls, st = _random_particles(rng)
    msg = convert.particles_to_cloud(12.25, xyz, r, lev, cls, st)
    assert (msg.height, msg.width, msg.is_dense, msg.is_bigendian) == (1, 3500, True, False)
    assert msg.header.frame_id == tm.FRAME_WORLD and convert.to_sec(msg.header.stamp) == 12.25
    assert msg.point_step == tm.PARTICLE_DTYPE.itemsize
    assert msg.row_step == msg.point_step * msg.width and len(msg.data) == msg.row_step * msg.height
    by_name = {f.name: f for f in msg.fields}
    assert list(by_name) == list(tm.PARTICLE_FIELDS)
    for n in ("x", "y", "z", "radius"):
        assert by_name[n].datatype == PointField.FLOAT32 and by_name[n].count == 1
    for n in ("level", "size_class", "state"):
        assert by_name[n].datatype == PointField.UINT8
    assert [f.offset for f in msg.fields] == [tm.PARTICLE_DTYPE.fields[n][1] for n in tm.PARTICLE_FIELDS]
    p = convert.cloud_to_particles(msg)
    assert p.dtype == tm.PARTICLE_DTYPE and p.shape == (3500,)
    assert not p.flags.owndata  # a view of msg.data
    np.testing.assert_array_equal(np.stack([p["x"], p["y"], p["z"]], axis=1), xyz)
    np.testing.assert_array_equal(p["radius"], r)
    np.testing.assert_array_equal(p["level"], lev)
    np.testing.assert_array_equal(p["size_class"], cls)
    np.testing.assert_array_equal(p["state"], st)


def test_cloud_survives_serialization_and_empty(rng):
    from rclpy.serialization import deserialize_message, serialize_message
    from sensor_msgs.msg import PointCloud2

    xyz, r, lev, cls, st = _random_particles(rng, 50)
    msg = convert.particles_to_cloud(0.0, xyz, r, lev, cls, st)
    back = deserialize_message(serialize_message(msg), PointCloud2)
    np.testing.assert_array_equal(convert.cloud_to_particles(back), convert.cloud_to_particles(msg))
    empty = convert.particles_to_cloud(0.0, np.zeros((0, 3)), [], [], [], [])
    assert empty.width == 0 and convert.cloud_to_particles(empty).shape == (0,)


def test_cloud_foreign_layout_is_copied():
    from sensor_msgs.msg import PointCloud2, PointField

    msg = PointCloud2(height=1, width=2, point_step=16, row_step=32, is_dense=True)
    msg.fields = [PointField(name=n, offset=4 * i, datatype=PointField.FLOAT32, count=1) for i, n in enumerate("xyz")]
    raw = np.zeros((2, 4), dtype="<f4")
    raw[:, :3] = [[1, 2, 3], [4, 5, 6]]
    msg.data = raw.tobytes()
    p = convert.cloud_to_particles(msg)
    assert p.dtype == tm.PARTICLE_DTYPE
    np.testing.assert_array_equal(p["z"], [3, 6])
    np.testing.assert_array_equal(p["level"], [0, 0])


def test_pack_particles_rejects_out_of_range():
    with pytest.raises(ValueError):
        tm.pack_particles(np.zeros((1, 3)), [0.01], [256], [1], [0])


def test_counts_round_trip(rng):
    counts = rng.integers(0, 2**31, size=(4, 6)).astype(np.uint32)
    msg = convert.counts_to_msg(counts)
    # the labels say what a plain echo shows: rows are levels (level 1 first), columns named in order
    assert [d.label for d in msg.layout.dim] == [
        "level (1 first)",
        "sorted,gangue,present,passed,present_sorted,present_gangue",
    ]
    assert msg.layout.dim[1].label.split(",") == list(tm.COUNT_COLUMNS)
    assert [(d.size, d.stride) for d in msg.layout.dim] == [(4, 24), (6, 6)]
    back = convert.msg_to_counts(msg)
    assert back.dtype == np.uint32
    np.testing.assert_array_equal(back, counts)
    t = tm.pack_counts([1, 2], [3, 4], [5, 6], [7, 8], [9, 10], [11, 12])
    np.testing.assert_array_equal(convert.msg_to_counts(convert.counts_to_msg(t))[:, tm.COUNT_PASSED], [7, 8])
    np.testing.assert_array_equal(convert.msg_to_counts(convert.counts_to_msg(t))[:, tm.COUNT_PRESENT_GANGUE], [11, 12])
    with pytest.raises(ValueError):
        convert.counts_to_msg(np.zeros((3, 3)))


def test_counts_decoder_reads_sizes_and_refuses_other_tables():
    from std_msgs.msg import MultiArrayDimension, UInt32MultiArray

    table = np.arange(12, dtype=np.uint32).reshape(2, 6)
    msg = convert.counts_to_msg(table, stamp_sec=2.25)
    assert msg.layout.data_offset == 2 and convert.counts_stamp(msg) == 2.25
    np.testing.assert_array_equal(convert.msg_to_counts(msg), table)
    # labels of older recordings ('level' x 'count') decode the same: the decoder reads the sizes
    msg.layout.dim[0].label, msg.layout.dim[1].label = "level", "count"
    np.testing.assert_array_equal(convert.msg_to_counts(msg), table)
    three = UInt32MultiArray()
    three.layout.dim = [
        MultiArrayDimension(label="level", size=2, stride=6),
        MultiArrayDimension(label="count", size=3, stride=3),
    ]
    three.data = list(range(6))
    with pytest.raises(ValueError, match="6 columns"):
        convert.msg_to_counts(three)
    short = convert.counts_to_msg(table)
    short.data = short.data[:5]
    with pytest.raises(ValueError, match="2 x 6 values"):
        convert.msg_to_counts(short)
    # a recording made before the present_sorted and present_gangue columns: four columns, read as they are
    four = UInt32MultiArray()
    four.layout.dim = [
        MultiArrayDimension(label="level", size=2, stride=8),
        MultiArrayDimension(label="count", size=4, stride=4),
    ]
    four.data = list(range(8))
    np.testing.assert_array_equal(convert.msg_to_counts(four), np.arange(8).reshape(2, 4))


def test_efficiency_round_trip():
    ci, ciw = np.array([0.9, 0.5, np.nan]), np.array([1.0, 0.25, 0.0])
    msg = convert.efficiency_to_msg(70.0, ci, 41.6, ciw)
    assert [d.label for d in msg.layout.dim] == ["cumulative,window", "c,c_1,c_2,c_3"]
    assert [(d.size, d.stride) for d in msg.layout.dim] == [(2, 8), (4, 4)]
    e = convert.msg_to_efficiency(msg)
    assert e["c"] == 70.0 and e["c_window"] == 41.6
    np.testing.assert_array_equal(e["c_i"], ci)
    np.testing.assert_array_equal(e["c_i_window"], ciw)
    assert e["table"].shape == (2, 4)


def test_pose_round_trip():
    q = np.array([0.1, -0.2, 0.3, 0.9])
    q /= np.linalg.norm(q)
    msg = convert.pose_to_msg(3.000000007, [0.01, -0.02, 1.5], q)
    assert msg.header.frame_id == "world"
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (3, 7)
    t, p, qq, frame = convert.msg_to_pose(msg)
    assert abs(t - 3.000000007) < 1e-12 and frame == "world"
    np.testing.assert_array_equal(p, [0.01, -0.02, 1.5])
    np.testing.assert_array_equal(qq, q)


@pytest.mark.parametrize(
    "sec, parts", [(0.0, (0, 0)), (1.25, (1, 250_000_000)), (123456.000000001, (123456, 1)), (0.9999999996, (1, 0))]
)
def test_clock_and_stamps(sec, parts):
    c = convert.clock_msg(sec)
    assert (c.clock.sec, c.clock.nanosec) == parts
    assert 0 <= c.clock.nanosec < 1_000_000_000
    assert abs(convert.to_sec(convert.stamp(sec)) - sec) <= 1e-9


# ---------------------------------------------------------------------------- markers
def test_machine_markers():
    from visualization_msgs.msg import Marker

    m = 3
    arr = convert.machine_markers(
        [0.3, 0.35, 0.4], [0.1, 0.4, 0.7], 0.3, 0.05, [0.0, math.pi / 2, math.pi], math.radians(10), 0.08, stamp_sec=2.0
    )
    keys = [(mk.ns, mk.id) for mk in arr.markers]
    assert len(keys) == len(set(keys))
    ns = [k[0] for k in keys]
    assert ns.count("wall") == m and ns.count("deck") == m - 1 and ns.count("floor") == 1
    assert ns.count("outlet") == 3 * m and ns.count("inlet") == 1
    for mk in arr.markers:
        assert mk.header.frame_id == "vessel" and convert.to_sec(mk.header.stamp) == 2.0
        assert min(mk.scale.x, mk.scale.y, mk.scale.z) > 0 and mk.color.a > 0
        assert mk.action == Marker.ADD
        assert mk.type in (Marker.CYLINDER, Marker.CUBE, Marker.LINE_STRIP)
    walls = [mk for mk in arr.markers if mk.ns == "wall"]
    assert walls[2].scale.x == pytest.approx(0.8) and walls[2].pose.position.z == pytest.approx(0.85)
    outlet = [mk for mk in arr.markers if mk.ns == "outlet"][1]  # level 1, angle pi/2
    assert outlet.pose.position.y == pytest.approx(0.3) and outlet.pose.position.z == pytest.approx(0.14)
    inlet = [mk for mk in arr.markers if mk.ns == "inlet"][0]
    assert len(inlet.points) > 10 and inlet.points[0].z == pytest.approx(1.0)
    # per-level outlet angles
    arr2 = convert.machine_markers([0.3, 0.4], [0.0, 0.3], 0.3, 0.05, [[0.0], [1.0]], 0.1, 0.05)
    o = [mk for mk in arr2.markers if mk.ns == "outlet"]
    assert [mk.id for mk in o] == [0, 1] and o[1].pose.position.x == pytest.approx(0.4 * math.cos(1.0))


# ---------------------------------------------------------------------------- definitions
def test_field_base_type_parsing():
    assert field_base_type("float64[9]", "geometry_msgs") is None
    assert field_base_type("string<=10", "x") is None
    assert field_base_type("string<=10[<=3]", "x") is None
    assert field_base_type("uint8[]", "x") is None
    assert field_base_type("builtin_interfaces/Time", "std_msgs") == "builtin_interfaces/Time"
    assert field_base_type("geometry_msgs/msg/Point[]", "x") == "geometry_msgs/Point"
    assert field_base_type("Header", "sensor_msgs") == "std_msgs/Header"
    assert field_base_type("PointField[]", "sensor_msgs") == "sensor_msgs/PointField"
    assert field_base_type("Point[<=4]", "geometry_msgs") == "geometry_msgs/Point"
    assert dependencies("geometry_msgs/msg/PoseStamped") == ["std_msgs/Header", "geometry_msgs/Pose"]


def test_pointcloud2_definition():
    text = message_definition("sensor_msgs/msg/PointCloud2")
    assert text == message_definition("sensor_msgs/PointCloud2")
    assert text.startswith("# This message holds a collection of N-dimensional points")
    for dep in ("sensor_msgs/PointField", "std_msgs/Header", "builtin_interfaces/Time"):
        assert text.count(f"MSG: {dep}\n") == 1
    lines = text.splitlines()
    for i, line in enumerate(lines):
        if line.startswith("MSG: "):
            assert lines[i - 1] == SEPARATOR and len(SEPARATOR) == 80 and set(SEPARATOR) == {"="}
    assert text.count(SEPARATOR) == 3
    # depth first: Header then its Time, then PointField
    assert (
        text.index("MSG: std_msgs/Header")
        < text.index("MSG: builtin_interfaces/Time")
        < text.index("MSG: sensor_msgs/PointField")
    )


@pytest.mark.parametrize("spec", list(tm.TOPICS.values()), ids=lambda s: s.type)
def test_definitions_for_every_topic_are_complete(spec):
    text = message_definition(spec.type)
    declared = {line[5:] for line in text.splitlines() if line.startswith("MSG: ")}
    needed, todo = set(), [spec.type_short]
    while todo:
        for d in dependencies(todo.pop()):
            if d not in needed:
                needed.add(d)
                todo.append(d)
    assert declared == needed


def _dynamic(schema_name, text, kind):
    dyn = pytest.importorskip("mcap_ros2._dynamic")
    fn = getattr(dyn, kind)(schema_name, text)
    pkg, _, name = schema_name.split("/")
    for key in (schema_name, f"{pkg}/{name}"):
        if key in fn:
            return fn[key]
    raise KeyError(f"{schema_name} not in {sorted(fn)}")


def test_definitions_decode_with_mcap_ros2(rng):
    from rclpy.serialization import serialize_message

    xyz, r, lev, cls, st = _random_particles(rng, 20)
    cloud = convert.particles_to_cloud(5.5, xyz, r, lev, cls, st)
    dec = _dynamic(
        "sensor_msgs/msg/PointCloud2", message_definition("sensor_msgs/msg/PointCloud2"), "generate_dynamic"
    )(serialize_message(cloud))
    assert (dec.header.stamp.sec, dec.header.stamp.nanosec) == (5, 500_000_000)
    assert dec.header.frame_id == "world" and dec.width == 20 and dec.point_step == cloud.point_step
    assert [(f.name, f.offset, f.datatype) for f in dec.fields] == [
        (f.name, f.offset, f.datatype) for f in cloud.fields
    ]
    assert bytes(dec.data) == bytes(cloud.data)

    counts = convert.counts_to_msg(np.arange(18, dtype=np.uint32).reshape(3, 6))
    d2 = _dynamic(
        "std_msgs/msg/UInt32MultiArray", message_definition("std_msgs/msg/UInt32MultiArray"), "generate_dynamic"
    )(serialize_message(counts))
    assert [x.label for x in d2.layout.dim] == list(tm.COUNT_DIM_LABELS) and list(d2.data) == list(range(18))

    markers = convert.machine_markers([0.3, 0.4], [0.0, 0.3], 0.3, 0.05, [0.0, 3.0], 0.1, 0.05)
    d3 = _dynamic(
        "visualization_msgs/msg/MarkerArray",
        message_definition("visualization_msgs/msg/MarkerArray"),
        "generate_dynamic",
    )(serialize_message(markers))
    assert [(m.ns, m.id) for m in d3.markers] == [(m.ns, m.id) for m in markers.markers]

    pose = convert.pose_to_msg(1.0, [1, 2, 3], [0, 0, 0, 1])
    d4 = _dynamic(
        "geometry_msgs/msg/PoseStamped", message_definition("geometry_msgs/msg/PoseStamped"), "generate_dynamic"
    )(serialize_message(pose))
    assert (d4.pose.position.z, d4.pose.orientation.w) == (3.0, 1.0)


def test_clock_and_efficiency_decode_with_mcap_ros2():
    from rclpy.serialization import serialize_message

    clk = _dynamic("rosgraph_msgs/msg/Clock", message_definition("rosgraph_msgs/msg/Clock"), "generate_dynamic")(
        serialize_message(convert.clock_msg(7.000000003))
    )
    assert (clk.clock.sec, clk.clock.nanosec) == (7, 3)
    eff = convert.efficiency_to_msg(50.0, [0.5, 1.0], 25.0, [0.25, 0.0])
    d = _dynamic(
        "std_msgs/msg/Float64MultiArray", message_definition("std_msgs/msg/Float64MultiArray"), "generate_dynamic"
    )(serialize_message(eff))
    assert [x.label for x in d.layout.dim] == ["cumulative,window", "c,c_1,c_2"]
    assert list(d.data) == [50.0, 0.5, 1.0, 25.0, 0.25, 0.0]
