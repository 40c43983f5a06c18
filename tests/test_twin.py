"""The main job end to end: tsm-twin runs the sim node and the monitor, and writes a recording that an
independent reader decodes, a rerun file that verifies, and the summary; the offline report of the
recording equals the monitor's live efficiency."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests import ros_domain

ROOT = Path(__file__).resolve().parents[1]
DOMAIN_ID = ros_domain.allocate(__name__)


def test_twin_writes_the_three_files_and_the_table(tmp_path):
    env = dict(os.environ, ROS_DOMAIN_ID=str(DOMAIN_ID), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "tsm_monitor.twin", str(ROOT / "config" / "paper_continuous.yaml"),
                           "--duration", "2.0", "--out", str(out)], env=env, capture_output=True, text=True,
                          timeout=400)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "efficiency c =" in proc.stdout and "monitor (from /tsm/level_counts)" in proc.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["sim_time"] == pytest.approx(2.0, abs=1e-3) and summary["lost"] == 0
    assert summary["fed"] == summary["in_machine"] + summary["left"] + summary["lost"]
    # the live monitor saw the same final efficiency as the simulator's own counter
    assert summary["monitor"]["efficiency"] == pytest.approx(summary["efficiency"], abs=1e-9)
    # every message of the recording decodes with the independent reader
    from mcap_ros2.reader import read_ros2_messages
    topics = {}
    for m in read_ros2_messages(str(out / "run.mcap")):
        topics[m.channel.topic] = topics.get(m.channel.topic, 0) + 1
    for t in ("/clock", "/tsm/machine_pose", "/tsm/level_counts", "/tsm/particles", "/tsm/efficiency"):
        assert topics.get(t, 0) > 0, topics
    # the offline report of the file gives the live numbers
    from tsm_monitor import report
    assert report.main([str(out / "run.mcap"), "--json", str(tmp_path / "r.json")]) == 0
    rep = json.loads((tmp_path / "r.json").read_text())
    assert rep["efficiency"] == pytest.approx(summary["monitor"]["efficiency"], abs=1e-9)
    rerun = os.path.join(os.path.dirname(sys.executable), "rerun")
    r = subprocess.run([rerun, "rrd", "verify", str(out / "run.rrd")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
