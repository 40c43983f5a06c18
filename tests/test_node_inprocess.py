"""In-process tests of tsm_sim.node: descriptors, value conversion, the arrays behind the messages, the
publication schedule, the skipped cloud and fault handling (the node object is driven tick by tick).
"""

import math
import os
import time

import numpy as np
import pytest

from tests import ros_domain

DOMAIN_ID = ros_domain.allocate(__name__)
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
rclpy = pytest.importorskip("rclpy")

from tests.conftest import still_machine
from tsm_msgs_py import contract as tm
from tsm_msgs_py import convert
from tsm_sim import node as tn
from tsm_sim.scene import SPECS, Scene
from tsm_sim.simulator import Simulator, warm_up


@pytest.fixture(scope="module")
def context():
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=DOMAIN_ID)
    yield ctx
    ctx.try_shutdown()


def test_descriptors_state_unit_range_and_read_only():
    for key, spec in SPECS.items():
        d = tn.descriptor(spec)
        assert d.name == key and d.description == spec.description and d.read_only == spec.read_only
        if spec.kind == "double" and spec.lo is not None:
            assert (d.floating_point_range[0].from_value, d.floating_point_range[0].to_value) == (spec.lo, spec.hi)
        if spec.kind == "integer":
            assert (d.integer_range[0].from_value, d.integer_range[0].to_value) == (spec.lo, spec.hi)
        if spec.choices:
            assert all(c in d.additional_constraints for c in spec.choices)
        # the description states the unit, or says there is none
        assert "[" in d.description or any(w in d.description for w in ("dimensionless", "no unit", "count")), key


def test_values_round_trip_between_scene_and_ros():
    import array

    sc = Scene.defaults()
    for key, spec in SPECS.items():
        v = tn.to_ros_value(spec, sc[key])
        if isinstance(v, list):
            v = array.array("d" if spec.kind == "double_array" else "q", v)
        assert tn.from_ros_value(spec, v) == sc[key], key
    assert tn.to_ros_value(SPECS["particles.initial"], []) is None
    assert tn.from_ros_value(SPECS["particles.initial"], None) == []


def test_schedule_publishes_at_multiples_of_the_period():
    s = tn.Schedule(10.0, 0.0)
    dt = 3.6e-5
    times = [k * dt for k in range(int(1.0 / dt) + 2)]
    due = [t for t in times if s.due(t, dt / 2)]
    assert len(due) == 10
    np.testing.assert_allclose(due, np.arange(1, 11) / 10.0, atol=dt)
    off = tn.Schedule(0.0, 0.0)
    assert not any(off.due(t, dt / 2) for t in times)


def _sim_with_particles():
    sim = Simulator(Scene.defaults())
    sim.advance(0.6)  # fed particles on the way down through level 5 and the feed tube
    assert len(sim.state) > 20
    return sim


def test_cloud_and_counts_arrays_are_the_simulator_state():
    sim = _sim_with_particles()
    snap = sim.snapshot()
    xyz, rad, lev, cls, state = tn.cloud_arrays(sim)
    np.testing.assert_array_equal(xyz, snap["position"])
    np.testing.assert_array_equal(lev, snap["level"])
    np.testing.assert_array_equal(rad, np.asarray(sim.pid_radius)[snap["pid"]])
    np.testing.assert_array_equal(cls, sim.geometry.target_level(rad))
    np.testing.assert_array_equal(state == tm.STATE_FALLING, snap["falling"])
    pts = convert.cloud_to_particles(convert.particles_to_cloud(sim.t, xyz, rad, lev, cls, state))
    np.testing.assert_allclose(pts["z"], xyz[:, 2].astype(np.float32))
    table = tn.counts_table(sim)
    s, g, _, cross = sim.counter.counts()
    np.testing.assert_array_equal(table[:, tm.COUNT_PRESENT], sim.present_per_level())
    np.testing.assert_array_equal(table[:, tm.COUNT_SORTED], s)
    np.testing.assert_array_equal(table[1:, tm.COUNT_PASSED], cross[1:])
    assert table[:, tm.COUNT_PRESENT].sum() == sim.in_machine
    msg = convert.counts_to_msg(table, stamp_sec=sim.t)
    assert abs(convert.counts_stamp(msg) - sim.t) < 1e-9
    np.testing.assert_array_equal(convert.msg_to_counts(msg), table)


def test_markers_follow_the_vessel_pose():
    sim = Simulator(Scene.defaults())
    t = 0.37
    r, q = sim.motion.pose(t)
    arr = convert.place_markers(tn.vessel_markers(sim, "vessel", t), r, q, stamp_sec=t)
    _, A, _, _, _ = sim.motion.frame(t)
    walls = [m for m in arr.markers if m.ns == "wall"]
    g = sim.geometry
    for k, m in enumerate(walls):  # the wall centre of level k is A^T (0, 0, z_k + H/2) + r
        want = r + A.T @ np.array([0.0, 0.0, g.z[k] + g.H / 2])
        got = np.array([m.pose.position.x, m.pose.position.y, m.pose.position.z])
        np.testing.assert_allclose(got, want, atol=1e-12)
        mq = m.pose.orientation
        assert abs(abs(float(np.dot([mq.x, mq.y, mq.z, mq.w], q))) - 1.0) < 1e-12
    assert all(m.header.frame_id == "world" and abs(convert.to_sec(m.header.stamp) - t) < 1e-9 for m in arr.markers)


def _ticks(node, n):
    for _ in range(n):
        node._on_tick()


def test_cloud_is_only_built_for_a_subscriber(context):
    from sensor_msgs.msg import PointCloud2

    node = tn.make_node(Scene.defaults().with_changes({"publish.particles_rate_hz": 100.0}), context=context)
    try:
        _ticks(node, 5)
        assert node.sim.t > 0.05 and node.clouds_built == 0 and node.clouds_skipped >= 5
        node.create_subscription(PointCloud2, tm.TOPIC_PARTICLES, lambda m: None, tm.qos_profile(tm.TOPIC_PARTICLES))
        built = node.clouds_built
        _ticks(node, 5)
        assert node.clouds_built > built
    finally:
        node.destroy_node()


def test_a_lost_particle_stops_the_node_and_reset_recovers(context):
    from std_srvs.srv import SetBool, Trigger

    # a particle placed beyond the wall (not in an outlet) is lost: reported, the run stops
    sc = still_machine([(0.0, 0.805, 0.12, 0.0, 0.0, 0.0, 0.01), (0.0, 0.0, 0.3, 0.0, 0.0, 0.0, 0.01)])
    node = tn.make_node(sc, context=context, node_name="tsm_sim_fault")
    try:
        _ticks(node, 3)
        assert node.fault and "numerical fault" in node.fault and "particle 0" in node.fault
        assert "/tsm_sim_fault/reset" in node.fault
        t_fault = node.sim.t
        _ticks(node, 3)
        assert node.sim.t == t_fault  # stopped, not silently going on
        res = node._on_pause(SetBool.Request(data=False), SetBool.Response())
        assert not res.success and "reset" in res.message
        # rolled back to the last good state: nothing lost
        assert node.sim.counter.lost == 0 and node.sim.fed == node.sim.in_machine == 2
        res = node._on_reset(Trigger.Request(), Trigger.Response())
        assert res.success and node.fault is None and node.sim.t == 0.0
    finally:
        node.destroy_node()


def test_live_change_is_validated_then_applied(context):
    from rclpy.parameter import Parameter

    node = tn.make_node(Scene.defaults(), context=context, node_name="tsm_sim_live")
    try:
        _ticks(node, 2)
        res = node.set_parameters([Parameter("machine.alpha_deg", Parameter.Type.DOUBLE, 2.0)])[0]
        assert res.successful
        assert node.sim.scene["machine.alpha_deg"] == 2.0 and node.sim.motion.alpha_deg == pytest.approx(2.0)
        res = node.set_parameters([Parameter("solver.dt", Parameter.Type.DOUBLE, 1e-3)])[0]
        assert not res.successful and "t_c" in res.reason and node.sim.scene["solver.dt"] == 0.0
        res = node.set_parameters([Parameter("solver.real_time_factor", Parameter.Type.DOUBLE, 0.5)])[0]
        assert res.successful and node.pacing.rtf == 0.5
        res = node.set_parameters([Parameter("machine.speed_rpm", Parameter.Type.DOUBLE, math.inf)])[0]
        assert not res.successful and node.sim.motion.speed_rpm == 50.0
    finally:
        node.destroy_node()


def test_diagnostics_tell_the_pace_the_kernels_allow(context):
    """/diagnostics' kernel_real_time_factor is simulated time over the kernels' own wall time since the
    last status: never below the achieved factor over the same stretch (the kernels are part of that wall
    time), nan when nothing was simulated; kernel_threads says where the kernels ran."""
    node = tn.make_node(Scene.defaults(), context=context, node_name="tsm_sim_diag")
    try:
        node.pacing.restart(0.0, node.sim.t)  # as fast as it can: every tick simulates its budget
        node.diagnostics()  # the stretch starts here
        _ticks(node, 5)
        kv = {v.key: v.value for v in node.diagnostics().values}
        assert float(node.sim.t) > 0.0
        assert float(kv["kernel_real_time_factor"]) >= float(kv["real_time_factor"]) > 0.0
        assert kv["kernel_threads"] == str(
            node.sim.engine.threads if node.sim.engine.uses_team(len(node.sim.state)) else 1
        )
        kv = {v.key: v.value for v in node.diagnostics().values}  # nothing simulated since
        assert math.isnan(float(kv["kernel_real_time_factor"]))
    finally:
        node.destroy_node()


def test_echo_and_describe_text_have_the_ros2_layout():
    from tsm_sim import rostool

    table = np.array([[1, 0, 3, 0, 3, 0], [2, 5, 4, 7, 1, 3]], dtype=np.uint32)
    text = rostool.message_yaml(convert.counts_to_msg(table, stamp_sec=1.5))
    assert text.split("\n")[:8] == [
        "layout:",
        "  dim:",
        "  - label: level (1 first)",
        "    size: 2",
        "    stride: 12",
        "  - label: sorted,gangue,present,passed,present_sorted,present_gangue",
        "    size: 6",
        "    stride: 6",
    ]
    assert "data_offset: 2" in text and text.split("data:\n")[1].split("\n")[:3] == ["- 1", "- 500000000", "- 1"]
    d = tn.descriptor(SPECS["machine.speed_rpm"])
    assert rostool.descriptor_text(d).split("\n") == [
        "Parameter name: machine.speed_rpm",
        "  Type: double",
        f"  Description: {d.description}",
        "  Constraints:",
        "    Min value: 0.0",
        "    Max value: 300.0",
    ]


def test_read_only_keys_are_the_documented_ones():
    """README's node section lists these as read-only (a change needs a restart)."""
    ro = {k for k, spec in SPECS.items() if tn.descriptor(spec).read_only}
    assert ro == {k for k in SPECS if k.startswith(("geometry.", "particles."))} | {
        "mesh.half_width_mm",
        "mesh.w_over_g",
        "feed.mode",
        "solver.seed",
        "solver.integrator",
        "machine.motion",
        "publish.frame_prefix",
        "publish.particles_reliability",
        "security.lock",
        "security.writable",
    }


def test_pacing_starts_after_the_warm_up(context, monkeypatch):
    """At real_time_factor 1 the first tick targets about t = 0, not the warm-up's wall time."""
    ended = {}

    def slow_warm_up(scene=None):  # a cold numba cache: the warm-up takes a while
        time.sleep(0.6)
        ended["t"] = time.monotonic()
        return 0.6

    monkeypatch.setattr(tn, "warm_up", slow_warm_up)
    node = tn.make_node(
        Scene.defaults().with_changes({"solver.real_time_factor": 1.0}), context=context, node_name="tsm_sim_pace"
    )
    try:
        w0, t0 = node.pacing.anchor
        assert t0 == 0.0 and w0 >= ended["t"]
        assert node._target_time(time.monotonic()) < 0.3  # before the fix: >= 0.6, the warm-up caught up
        _ticks(node, 1)
        assert 0.0 < node.sim.t < 0.3
    finally:
        node.destroy_node()
    # started paused: the wall time while paused is not caught up after the resume either
    from std_srvs.srv import SetBool

    node = tn.make_node(
        Scene.defaults().with_changes({"solver.real_time_factor": 1.0}),
        context=context,
        node_name="tsm_sim_pace_paused",
        start_paused=True,
    )
    try:
        _ticks(node, 3)
        time.sleep(0.5)
        assert node.sim.t == 0.0
        assert node._on_pause(SetBool.Request(data=False), SetBool.Response()).success
        assert node._target_time(time.monotonic()) < 0.3
    finally:
        node.destroy_node()


def test_warm_up_of_the_scene_leaves_other_simulators_alone():
    """warm_up(scene) runs a throwaway Simulator of the scene: the node's own run is bit for bit the same."""
    sc = Scene.from_dict(
        {
            "feed.mode": "none",
            "machine.speed_rpm": 50.0,
            "particles.initial": [
                0.1,
                0.0,
                0.07,
                0.0,
                0.0,
                0.0,
                0.012,
                0.125,
                0.0,
                0.07,
                0.0,
                0.0,
                0.0,
                0.012,
                -0.2,
                0.1,
                0.09,
                0.3,
                0.0,
                0.0,
                0.016,
            ],
        }
    )
    a = Simulator(sc)
    assert warm_up(sc) > 0.0
    a.advance(0.05)
    b = Simulator(sc)
    b.advance(0.05)
    assert a.t == b.t and a.steps == b.steps
    np.testing.assert_array_equal(a.snapshot()["position"], b.snapshot()["position"])
    np.testing.assert_array_equal(a.snapshot()["velocity"], b.snapshot()["velocity"])
    # a scene that faults at once: the warm-up does not raise, the scene's own run reports it
    faulty = still_machine([(0.0, 0.805, 0.12, 0.0, 0.0, 0.0, 0.01), (0.0, 0.0, 0.3, 0.0, 0.0, 0.0, 0.01)])
    assert warm_up(faulty) > 0.0


def test_a_stop_during_start_up_is_a_clean_exit(monkeypatch):
    """SIGINT/SIGTERM while the node is being built shut the context down (rclpy's signal handlers), and
    building the rest of the node then fails: run_node returns 0 instead of a traceback. An error with
    the context still up is raised."""
    monkeypatch.setenv("ROS_DOMAIN_ID", str(DOMAIN_ID))
    real = tn.make_node
    calls = []

    def interrupted(*args, **kw):
        calls.append(1)
        rclpy.shutdown()  # what rclpy's handler does on the signal
        return real(*args, **kw)

    monkeypatch.setattr(tn, "make_node", interrupted)
    assert tn.run_node(Scene.defaults(), []) == 0
    assert calls and not rclpy.ok()

    def broken(*args, **kw):
        raise ValueError("not a stop")

    monkeypatch.setattr(tn, "make_node", broken)
    with pytest.raises(ValueError, match="not a stop"):
        tn.run_node(Scene.defaults(), [])
    assert not rclpy.ok()  # run_node shut its context down on the way out


def test_of_two_nodes_of_one_name_the_newer_stops(context, monkeypatch):
    """A node of the same name that discovery shows only after the start-up check: the two tell their
    start times on /diagnostics, and the newer one stops (``refused``), the older one runs on."""
    from rclpy.executors import SingleThreadedExecutor

    old = tn.make_node(Scene.defaults(), context=context, node_name="tsm_sim_twin")
    monkeypatch.setattr(tn.TsmSimNode, "_refuse_a_twin_of_the_same_name", lambda self: None)  # missed at start
    new = tn.make_node(Scene.defaults(), context=context, node_name="tsm_sim_twin")
    ex = SingleThreadedExecutor(context=context)
    ex.add_node(old)
    ex.add_node(new)
    try:
        t_end = time.monotonic() + 20.0
        while new.refused is None and time.monotonic() < t_end:
            ex.spin_once(timeout_sec=0.05)
        assert new.refused is not None and "already runs on ROS_DOMAIN_ID" in new.refused
        assert old.refused is None
    finally:
        ex.shutdown()
        old.destroy_node()
        new.destroy_node()
