"""The main job end to end: tsm-twin runs the sim node and the monitor, and writes a recording that an
independent reader decodes, holding every message the nodes published from the first one the recorder
could hear on, a rerun file that verifies, and the summary; the offline report of the recording equals
the monitor's live efficiency. Also: Ctrl-C during the start-up, and a sim node that does not come up."""

import json
import os
import signal
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path
from types import SimpleNamespace

import pytest

from tests import ros_domain

ROOT = Path(__file__).resolve().parents[1]
DOMAIN_ID = ros_domain.allocate(__name__)
SCENE = str(ROOT / "config" / "paper_continuous.yaml")


def _env():
    return dict(
        os.environ, ROS_DOMAIN_ID=str(DOMAIN_ID), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", PYTHONUNBUFFERED="1"
    )


def test_twin_writes_the_three_files_and_the_table(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "tsm_monitor.twin", SCENE, "--duration", "2.0", "--out", str(out)],
        env=_env(),
        capture_output=True,
        text=True,
        timeout=400,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "efficiency c =" in proc.stdout and "monitor (from /tsm/level_counts)" in proc.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["sim_time"] == pytest.approx(2.0, abs=1e-3) and summary["lost"] == 0
    assert summary["fed"] == summary["in_machine"] + summary["left"] + summary["lost"]
    # the live monitor saw the same final efficiency as the simulator's own counter
    assert summary["monitor"]["efficiency"] == pytest.approx(summary["efficiency"], abs=1e-9)
    # every message of the recording decodes with the independent reader
    from mcap_ros2.reader import read_ros2_messages

    seqs, first_stamp = defaultdict(list), {}
    for m in read_ros2_messages(str(out / "run.mcap")):
        seqs[m.channel.topic].append(m.sequence_count)
        first_stamp.setdefault(m.channel.topic, m.publish_time_ns)
    # recorded = published, per topic: the sim node's and the monitor's own counts of what they published
    # (/diagnostics has two publishers: the sim node's status and the monitor's)
    sim_pub, mon_pub = summary["published"], summary["monitor"]["published"]
    published = {t: sim_pub.get(t, 0) + mon_pub.get(t, 0) for t in set(sim_pub) | set(mon_pub)}
    assert set(sim_pub) == {
        "/clock",
        "/tsm/machine_pose",
        "/tsm/level_counts",
        "/tsm/particles",
        "/tsm/machine_markers",
        "/diagnostics",
        "/tf",
        "/tf_static",
    }, sim_pub
    assert set(mon_pub) == {"/tsm/efficiency", "/diagnostics"}, mon_pub
    recorded = {t: len(v) for t, v in seqs.items()}
    print(f"published {published}\nrecorded  {recorded}")
    assert {t: n for t, n in summary["monitor"]["recorded"].items() if n} == recorded
    assert not any(summary["monitor"]["lost"].values()), summary["monitor"]["lost"]
    for topic, n in published.items():
        if topic in sim_pub and topic in mon_pub:
            continue  # two publishers: their sequence numbers interleave
        # the publisher's sequence numbers, from the first message heard to its last one, without a gap
        assert seqs[topic] == list(range(seqs[topic][0], n + 1)), topic
    # all of them: the latched topics (counts, markers, static frames; efficiency and the monitor's
    # /diagnostics come from tsm-twin's own monitor node) deliver their first message to a late
    # subscription too
    exact = {"/tsm/level_counts", "/tsm/machine_markers", "/tsm/efficiency", "/tf_static"}
    assert {t: recorded[t] for t in exact} == {t: published[t] for t in exact}
    # the sim node's /diagnostics are volatile, once per wall second from its start: those before the
    # recorder matched it are missed
    assert mon_pub["/diagnostics"] < recorded["/diagnostics"] <= published["/diagnostics"]
    # volatile topics: all but what the sim node published before the recorder had matched it, which can
    # only be at t = 0, before the resume: the pose and the cloud of its constructor (the cloud is sent
    # once a subscription matched on the node's side; the recorder's side may match a moment later) ...
    for topic in ("/tsm/machine_pose", "/tsm/particles", "/tf"):
        assert published[topic] - 1 <= recorded[topic] <= published[topic], topic
        assert recorded[topic] == published[topic] or first_stamp[topic] > 0, topic
    # ... and /clock, published at every tick while the node stood paused at t = 0
    assert first_stamp["/clock"] == 0 and recorded["/clock"] > 2.0 / 0.05 * 0.5
    assert summary["monitor"]["window_s"] == 5.0  # the scene's solver.window_s
    # the offline report of the file gives the live numbers
    from tsm_monitor import report

    assert report.main([str(out / "run.mcap"), "--json", str(tmp_path / "r.json")]) == 0
    rep = json.loads((tmp_path / "r.json").read_text())
    assert rep["efficiency"] == pytest.approx(summary["monitor"]["efficiency"], abs=1e-9)
    rerun = os.path.join(os.path.dirname(sys.executable), "rerun")
    r = subprocess.run([rerun, "rrd", "verify", str(out / "run.rrd")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr


@pytest.mark.parametrize(
    "sig, wait_for",
    [(signal.SIGINT, "tsm-twin: starting the sim node"), (signal.SIGTERM, "tsm-twin: the sim node is up and matched")],
    ids=["SIGINT-at-once", "SIGTERM-paused"],
)
def test_a_signal_during_the_start_up_stops_the_sim_node_and_exits_128_plus_it(tmp_path, sig, wait_for):
    """Ctrl-C right after the sim node's process was started (it is still importing), SIGTERM once it
    is up, matched and ticking (paused, SETTLE_S before the resume): tsm-twin stops it and exits 128 +
    the signal. (A sim node stopped inside its constructor, after rclpy.init and before its node exists,
    prints a traceback of its own: tsm_sim/node.py's run_node, not tsm-twin; these two moments avoid it.)"""
    proc = subprocess.Popen(
        [sys.executable, "-m", "tsm_monitor.twin", SCENE, "--duration", "2.0", "--out", str(tmp_path / "run")],
        env=_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    lines = []
    while not (lines and wait_for in lines[-1]):
        lines.append(proc.stdout.readline())
        assert lines[-1], "".join(lines)  # end of output before the line awaited
    sim_pid = int(next(x for x in lines if "starting the sim node (pid " in x).split("(pid ")[1].split(")")[0])
    t0 = time.monotonic()
    proc.send_signal(sig)
    out = "".join(lines) + proc.communicate(timeout=60)[0]
    assert proc.returncode == 128 + sig, out
    assert time.monotonic() - t0 < 35.0
    assert f"tsm-twin: {sig.name} during the start-up: stopped" in out and "Traceback" not in out, out
    assert "running at t" not in out  # never resumed
    with pytest.raises(ProcessLookupError):  # the sim node's process is gone (reaped by tsm-twin)
        os.kill(sim_pid, 0)


def test_a_sim_node_that_does_not_come_up_exits_1(tmp_path, monkeypatch, capsys):
    from tsm_monitor import twin

    monkeypatch.setenv("ROS_DOMAIN_ID", str(DOMAIN_ID))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    monkeypatch.setattr(twin, "_sim_command", lambda *a: [sys.executable, "-c", "import sys; sys.exit(4)"])
    args = SimpleNamespace(
        scene=SCENE, duration=1.0, out=str(tmp_path / "run"), viewer=False, seed=None, domain_id=None
    )
    assert twin.run_twin(args) == twin.EXIT_START_FAILED == 1
    err = capsys.readouterr().err
    assert "tsm-twin: error: the sim node did not come up: its process exited with code 4" in err, err
    assert twin.EXIT_START_FAILED not in (twin.EXIT_BAD_INPUT, twin.EXIT_FAULT)
    assert "1 the sim node did not come up" in twin.build_parser().format_help()
