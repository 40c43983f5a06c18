"""The monitor node against a real sim node in another process: /tsm/efficiency equals Eq. 23-24 of the
counts it was computed from, /diagnostics has one status per level, parameter changes are marked with
their old and new values, and the rerun recording verifies.
"""

import os
import shutil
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

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from std_srvs.srv import SetBool

from tsm_monitor.efficiency import level_efficiency
from tsm_monitor.node import make_monitor
from tsm_monitor.rerun_log import RerunLog, class_labels
from tsm_msgs_py import contract as tm
from tsm_msgs_py import convert


def spin_until(ex, pred, timeout, what):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        ex.spin_once(timeout_sec=0.05)
        if pred():
            return
    pytest.fail(f"timed out after {timeout:g} s waiting for {what}")


def test_monitor_live_against_the_sim_node(tmp_path):
    env = dict(os.environ, PYTHONUNBUFFERED="1", ROS_DOMAIN_ID=str(DOMAIN_ID))  # other modules set theirs
    # wall-clock pace: /tsm/level_counts is latched with depth 1, so a node running as fast as possible
    # can publish faster than this single executor takes them in, and the monitor would see only some
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "tsm_sim.cli",
            "node",
            "--duration",
            "3.0",
            "--start-paused",
            "--ros-args",
            "-p",
            "solver.real_time_factor:=1.0",
        ],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=DOMAIN_ID)
    rrd = tmp_path / "live.rrd"
    rlog = RerunLog(rrd=rrd, levels=5)
    mon = make_monitor(context=ctx, rerun_log=rlog)
    probe = rclpy.node.Node("tsm_test_probe", context=ctx)
    eff, diags = [], []
    probe.create_subscription(
        tm.TOPICS[tm.TOPIC_EFFICIENCY].msg_class(), tm.TOPIC_EFFICIENCY, eff.append, tm.qos_profile(tm.TOPIC_EFFICIENCY)
    )
    probe.create_subscription(DiagnosticArray, "/diagnostics", diags.append, 50)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(mon)
    ex.add_node(probe)
    try:
        pause = probe.create_client(SetBool, tm.SERVICE_PAUSE)
        spin_until(ex, lambda: proc.poll() is not None or pause.service_is_ready(), 180.0, "the sim node")
        assert proc.poll() is None, proc.communicate()[0]
        params = AsyncParameterClient(probe, "/tsm_sim")
        spin_until(ex, lambda: len(mon.params) > 40, 60.0, "the monitor to read the sim node's parameters")
        # both sides of the discovery: we see its publishers, then give it a moment to see our subscriptions
        spin_until(
            ex,
            lambda: all(mon.count_publishers(t) > 0 for t in (tm.TOPIC_LEVEL_COUNTS, tm.TOPIC_CLOCK)),
            60.0,
            "the sim node's publishers",
        )
        t_settle = time.monotonic() + 1.0
        spin_until(ex, lambda: time.monotonic() > t_settle, 2.0, "")
        fut = pause.call_async(SetBool.Request(data=False))
        spin_until(ex, fut.done, 10.0, "resume")
        spin_until(ex, lambda: mon.sim_time > 1.0, 120.0, "one simulated second")
        fut = params.set_parameters([Parameter("machine.speed_rpm", Parameter.Type.DOUBLE, 80.0)])
        spin_until(ex, fut.done, 10.0, "set_parameters")
        assert fut.result().results[0].successful
        spin_until(ex, lambda: proc.poll() is not None, 300.0, "the end of the run")
        t_end = time.monotonic() + 1.0
        spin_until(ex, lambda: time.monotonic() > t_end, 2.0, "")
    finally:
        if proc.poll() is None:
            proc.terminate()
        out = proc.communicate(timeout=30)[0]
        rlog.close()
    assert proc.returncode == 0, out
    # every efficiency message is Eq. 23-24 of the counts table the monitor received at that time, on the
    # sim node's reading (the levels reading of the default scene: the exits plus the particles in a level)
    assert len(eff) >= 20 and len(mon.tracker.points) >= 20
    assert mon.tracker.counting == "levels"
    by_t = {round(p.t, 9): (p, tab) for p, tab in zip(mon.tracker.points, mon.tracker.tables)}
    for msg in eff:
        t = convert.efficiency_stamp(msg)
        p, tab = by_t[round(t, 9)]
        e = convert.msg_to_efficiency(msg)
        c, ci, has = level_efficiency(tab[:, 0] + tab[:, 4], tab[:, 1] + tab[:, 5])
        assert e["c"] == pytest.approx(c) and np.allclose(e["c_i"][has], ci[has])
        assert np.all(np.isnan(e["c_i"][~has]))
    final = mon.tracker.points[-1]
    assert final.t == pytest.approx(3.0, abs=1e-3) and final.c > 0
    # diagnostics: the machine and one status per level (the monitor's; the sim node reports on
    # /diagnostics too)
    last = [d for d in diags if d.status[0].name.startswith("tsm_monitor")][-1]
    names = [s.name for s in last.status]
    assert names[0] == "tsm_monitor: screening efficiency" and len(names) == 6
    assert f"{final.c:.1f} %" in last.status[0].message
    # the change is marked with what, from, to and when
    ch = [c for c in mon.changes if c["name"] == "machine.speed_rpm"]
    assert len(ch) == 1 and ch[0]["old"] == 50.0 and ch[0]["new"] == 80.0 and 1.0 <= ch[0]["t"] <= 3.0
    mon.destroy_node()
    probe.destroy_node()
    ctx.try_shutdown()
    rerun = shutil.which("rerun") or os.path.join(os.path.dirname(sys.executable), "rerun")
    r = subprocess.run([rerun, "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    # the class labels, relabelled from the sim node's particles.radii_mm and mesh.half_width_mm
    rows, labels = _rrd_contents(rrd)
    assert labels == rlog.labels == class_labels(5, mon.params["particles.radii_mm"], mon.params["mesh.half_width_mm"])
    assert labels[4] == "class 5: r >= 17 mm (package 18 mm), kept by level 5"
    assert rows["/plots/c/cumulative"] == len(mon.tracker.points)


# ----------------------------------------------------------------------------- rerun sinks and labels (no ROS)
def _rerun_exe():
    return shutil.which("rerun") or os.path.join(os.path.dirname(sys.executable), "rerun")


def _free_port():
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rrd_contents(rrd):
    """(entity path -> rows of temporal data, the class labels of /world's AnnotationContext) of an .rrd,
    by rerun's own reader (rerun.chunk.RrdReader)."""
    from rerun.chunk import RrdReader

    rows, labels = {}, None
    for chunk in RrdReader(str(rrd)).stream():
        if not chunk.is_static:
            rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
        elif chunk.entity_path == "/world":
            batch = chunk.to_record_batch()
            for name in batch.schema.names:
                if name.startswith("AnnotationContext"):
                    labels = [c["class_description"]["info"]["label"] for c in batch.column(name).to_pylist()[-1][0]]
    return rows, labels


def test_rerun_serve_and_rrd_together_both_get_everything(tmp_path):
    """--serve with --rrd: one set_sinks call with both (serve_grpc after set_sinks would replace the file
    sink, leaving the .rrd without data). A `rerun --save` client of the server saves what it streamed;
    it equals the .rrd, and both hold every point logged."""
    import signal
    from tsm_monitor.efficiency import EfficiencyTracker

    a, b = tmp_path / "file.rrd", tmp_path / "served.rrd"
    port = _free_port()
    rlog = RerunLog(rrd=a, serve=True, serve_port=port, levels=2, radii_mm=[10.0, 12.0], half_width_mm=[11.0])
    assert rlog.url.endswith(f":{port}/proxy")
    # the viewer in a process group of its own (the `rerun` command is a Python launcher of the viewer's
    # binary: a signal to the group reaches both), started with SIGINT's default action: a shell that runs
    # this test in the background without job control leaves SIGINT ignored, and the launcher would
    # inherit that (a shim resets it and execs the launcher)
    reset = "import os, signal, sys; signal.signal(signal.SIGINT, signal.SIG_DFL); os.execv(sys.argv[1], sys.argv[1:])"
    viewer = [_rerun_exe(), "--port", str(_free_port()), "--save", str(b), f"rerun+http://127.0.0.1:{port}/proxy"]
    client = subprocess.Popen(
        [sys.executable, "-c", reset, *viewer],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    try:
        tracker, n = EfficiencyTracker(window_s=1.0), 20
        for k in range(n):
            counts = np.array([[k, 1, 0, 0], [k, k, 0, 0]])
            rlog.log_efficiency(tracker.add(0.1 * k, counts), counts)
            time.sleep(0.02)
        rlog.close()
        last, t_last, t_end = -1, time.monotonic(), time.monotonic() + 30.0
        while time.monotonic() - t_last < 1.0 and time.monotonic() < t_end:  # until the saved file stops growing
            size = b.stat().st_size if b.exists() else 0
            if size != last:
                last, t_last = size, time.monotonic()
            time.sleep(0.1)
    finally:
        # the viewer's own exit is not under test, what it saved is (it stopped growing above): a viewer
        # still running 30 s after SIGINT is killed
        os.killpg(client.pid, signal.SIGINT)
        try:
            out = client.communicate(timeout=30)[0]
        except subprocess.TimeoutExpired:
            os.killpg(client.pid, signal.SIGKILL)
            out = client.communicate(timeout=30)[0]
    assert b.exists(), out
    r = subprocess.run([_rerun_exe(), "rrd", "verify", str(a)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    # (the client's file has no footer: it was stopped with SIGINT, the server's stream ends with this process)
    for path in (a, b):
        rows, labels = _rrd_contents(path)
        assert rows["/plots/c/cumulative"] == rows["/plots/c/window"] == n, (path, rows)
        assert rows["/plots/counts/level_2/sorted"] == rows["/plots/c_i/level_1"] == n, (path, rows)
        # the class labels carry the sizes
        assert labels == [
            "class 1: r < 11 mm (package 10 mm), kept by level 1",
            "class 2: r >= 11 mm (package 12 mm), kept by level 2",
        ], (path, labels)
    r = subprocess.run([_rerun_exe(), "rrd", "compare", str(a), str(b)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr


def test_class_labels_name_the_radii_each_level_keeps():
    from tsm_sim.geometry import Geometry
    from tsm_sim.scene import Scene

    scene = Scene.from_file(os.path.join(os.path.dirname(__file__), "..", "config", "paper_continuous.yaml"))
    radii, w = scene["particles.radii_mm"], scene["mesh.half_width_mm"]
    labels = class_labels(scene["geometry.levels"], radii, w)
    assert labels == [
        "class 1: r < 11 mm (package 10 mm), kept by level 1",
        "class 2: 11 <= r < 13 mm (package 12 mm), kept by level 2",
        "class 3: 13 <= r < 15 mm (package 14 mm), kept by level 3",
        "class 4: 15 <= r < 17 mm (package 16 mm), kept by level 4",
        "class 5: r >= 17 mm (package 18 mm), kept by level 5",
    ]
    # the classes are the simulator's (Geometry.target_level), also for radii between the package's
    geo = Geometry.from_scene(scene)
    probe = [9.0, 11.0, 12.9, 13.0, 16.99, 17.0, 30.0]
    got = class_labels(scene["geometry.levels"], probe, w)
    for r, k in zip(probe, geo.target_level(np.array(probe) / 1000.0)):
        assert f"{r:g}" in got[k - 1].split("package ")[1], (r, k, got)
    assert (
        class_labels(3, [10.0, 30.0], [11.0, 13.0])[1]
        == "class 2: 11 <= r < 13 mm (none in the package), kept by level 2"
    )
    assert class_labels(2) == ["class 1, kept by level 1", "class 2, kept by level 2"]
    with pytest.raises(ValueError, match=r"half_width_mm has 2 values; 5 levels need 4"):
        class_labels(5, radii, [11.0, 13.0])
    with pytest.raises(ValueError, match=r"half_width_mm = \[13.0, 11.0\]: the half-widths must increase"):
        class_labels(3, radii, [13.0, 11.0])
    with pytest.raises(ValueError, match=r"serve_port = 0: a TCP port 1..65535"):
        RerunLog(serve=True, serve_port=0)


def test_monitor_cli_bad_ports_and_windows_exit_2_with_one_line(capsys):
    from tsm_monitor import cli

    for argv, words in (
        (["--serve-port", "0"], ["--serve-port", "'0'", "1..65535"]),
        (["--serve-port", "http"], ["--serve-port", "'http'", "integer"]),
        (["--window", "-1"], ["--window", "'-1'", "> 0 s"]),
    ):
        with pytest.raises(SystemExit) as exc:
            cli.main(argv)
        assert exc.value.code == 2, argv
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "Traceback" not in err, err
        assert all(w in err for w in words), err


# ----------------------------------------------------------------------------- use_sim_time
@pytest.mark.parametrize("use_sim_time", [False, True])
def test_monitor_clock_follows_clock_only_with_use_sim_time(use_sim_time):
    """The monitor's clock (its /diagnostics stamps) is the wall clock by default and /clock with
    use_sim_time:=true; its periodic work (the STALE diagnostics) runs on whichever, also while /clock
    stands still."""
    from diagnostic_msgs.msg import DiagnosticStatus
    from rosgraph_msgs.msg import Clock

    ctx = rclpy.Context()
    flag = "true" if use_sim_time else "false"
    rclpy.init(context=ctx, domain_id=DOMAIN_ID, args=["tsm-monitor", "--ros-args", "-p", f"use_sim_time:={flag}"])
    mon = make_monitor(context=ctx, node_name=f"tsm_monitor_sim_time_{flag}", sim_node="/tsm_sim_absent")
    feeder = rclpy.node.Node(f"tsm_test_feeder_{flag}", context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    try:
        assert mon.get_parameter("use_sim_time").value is use_sim_time
        pub_clock = feeder.create_publisher(Clock, tm.TOPIC_CLOCK, tm.qos_profile(tm.TOPIC_CLOCK))
        pub_counts = feeder.create_publisher(
            tm.TOPICS[tm.TOPIC_LEVEL_COUNTS].msg_class(), tm.TOPIC_LEVEL_COUNTS, tm.qos_profile(tm.TOPIC_LEVEL_COUNTS)
        )
        diags = []
        feeder.create_subscription(DiagnosticArray, "/diagnostics", diags.append, 50)
        ex.add_node(mon)
        ex.add_node(feeder)

        def clock_in():  # /clock = 12.5 s until the monitor has it (and its clock, on sim time)
            pub_clock.publish(convert.clock_msg(12.5))
            return mon.sim_time == 12.5 and (not use_sim_time or mon.get_clock().now().nanoseconds == 12_500_000_000)

        spin_until(ex, clock_in, 30.0, "the monitor to hear /clock")
        table = np.array([[3, 1, 2, 0, 0, 0], [4, 0, 1, 2, 0, 0]], dtype=np.uint32)
        pub_counts.publish(convert.counts_to_msg(table, stamp_sec=12.5))
        spin_until(ex, lambda: any(d.status[0].level == DiagnosticStatus.OK for d in diags), 30.0, "the diagnostics")
        ok = next(d for d in diags if d.status[0].level == DiagnosticStatus.OK)
        stamp_ns = ok.header.stamp.sec * 1_000_000_000 + ok.header.stamp.nanosec
        if use_sim_time:
            assert stamp_ns == 12_500_000_000
        else:  # the wall clock, seconds since the epoch: not the 12.5 s of /clock
            assert stamp_ns > 1_000_000_000 * 1_000_000_000 and mon.get_clock().now().nanoseconds > 1e18
        assert mon.tracker.points[-1].t == 12.5 and mon.tracker.points[-1].c == pytest.approx(
            level_efficiency(table[:, 0], table[:, 1])[0]
        )
        # no more counts, /clock stands still: the STALE status comes all the same
        spin_until(
            ex, lambda: any(d.status[0].level == DiagnosticStatus.STALE for d in diags), 30.0, "the STALE diagnostics"
        )
        stale = next(d for d in diags if d.status[0].level == DiagnosticStatus.STALE)
        stale_ns = stale.header.stamp.sec * 1_000_000_000 + stale.header.stamp.nanosec
        assert (stale_ns == 12_500_000_000) if use_sim_time else (stale_ns > stamp_ns)
    finally:
        ex.shutdown()
        mon.destroy_node()
        feeder.destroy_node()
        ctx.try_shutdown()
