"""The monitor node against a real sim node in another process: /tsm/efficiency equals Eq. 23-24 of the
counts it was computed from, /diagnostics has one status per level, parameter changes are marked with
their old and new values, and the rerun recording verifies.
"""
import math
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

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.parameter_client import AsyncParameterClient  # noqa: E402
from std_srvs.srv import SetBool  # noqa: E402

from tsm_monitor.efficiency import level_efficiency  # noqa: E402
from tsm_monitor.node import make_monitor  # noqa: E402
from tsm_monitor.rerun_log import RerunLog  # noqa: E402
from tsm_msgs_py import contract as tm  # noqa: E402
from tsm_msgs_py import convert  # noqa: E402


def spin_until(ex, pred, timeout, what):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        ex.spin_once(timeout_sec=0.05)
        if pred():
            return
    pytest.fail(f"timed out after {timeout:g} s waiting for {what}")


def test_monitor_live_against_the_sim_node(tmp_path):
    env = dict(os.environ, PYTHONUNBUFFERED="1", ROS_DOMAIN_ID=str(DOMAIN_ID))   # other modules set theirs
    # wall-clock pace: /tsm/level_counts is latched with depth 1, so a node running as fast as possible
    # can publish faster than this single executor takes them in, and the monitor would see only some
    proc = subprocess.Popen([sys.executable, "-m", "tsm_sim.cli", "node", "--duration", "3.0", "--start-paused",
                             "--ros-args", "-p", "solver.real_time_factor:=1.0"], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=DOMAIN_ID)
    rrd = tmp_path / "live.rrd"
    rlog = RerunLog(rrd=rrd, levels=5)
    mon = make_monitor(context=ctx, rerun_log=rlog)
    probe = rclpy.node.Node("tsm_test_probe", context=ctx)
    eff, diags, counts = [], [], []
    probe.create_subscription(tm.TOPICS[tm.TOPIC_EFFICIENCY].msg_class(), tm.TOPIC_EFFICIENCY, eff.append,
                              tm.qos_profile(tm.TOPIC_EFFICIENCY))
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
        spin_until(ex, lambda: all(mon.count_publishers(t) > 0 for t in (tm.TOPIC_LEVEL_COUNTS, tm.TOPIC_CLOCK)),
                   60.0, "the sim node's publishers")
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
    # every efficiency message is Eq. 23-24 of the counts table the monitor received at that time
    assert len(eff) >= 20 and len(mon.tracker.points) >= 20
    by_t = {round(p.t, 9): (p, tab) for p, tab in zip(mon.tracker.points, mon.tracker.tables)}
    for msg in eff:
        t = convert.efficiency_stamp(msg)
        p, tab = by_t[round(t, 9)]
        e = convert.msg_to_efficiency(msg)
        c, ci, has = level_efficiency(tab[:, 0], tab[:, 1])
        assert e["c"] == pytest.approx(c) and np.allclose(e["c_i"][has], ci[has])
        assert np.all(np.isnan(e["c_i"][~has]))
    final = mon.tracker.points[-1]
    assert final.t == pytest.approx(3.0, abs=1e-3) and final.c > 0
    # diagnostics: the machine and one status per level
    last = diags[-1]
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
