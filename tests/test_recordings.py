"""Recordings as rosbag2 writes them and verified when read (tsm_monitor.record / mcap_io / report / replay).

One small real recording (the sim node, 2 simulated s, a thin feed) is made once for the module and read
with independent readers: rosbags (the bag folder and the file, rosbags.highlevel.AnyReader),
mcap-ros2-support, `rerun mcap check`. Then faults: 100 corrupted copies, a gap, a SIGKILLed recorder, a
full disk, Ctrl-C in tsm-replay, and the use_sim_time settings of the recorder and the replay. The sim
node, tsm-record and tsm-replay run in their own processes; every test module (and every test that
needs a clean graph) gets a ROS_DOMAIN_ID of its own (tests/ros_domain.py).
"""

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from tests import ros_domain

DOMAIN_ID = ros_domain.allocate(__name__)
os.environ["ROS_DOMAIN_ID"] = str(DOMAIN_ID)
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"

rclpy = pytest.importorskip("rclpy")
pytest.importorskip("mcap_ros2")
pytest.importorskip("rosbags")
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node

from tsm_monitor import mcap_io, record, replay, report
from tsm_msgs_py import contract as tm
from tsm_msgs_py import convert

ROOT = Path(__file__).resolve().parents[1]
START_TIMEOUT_S = 180.0  # a cold numba cache compiles the kernels in the node process first
SIM_S = 2.0  # simulated seconds of the module's recording
CONTRACT = (tm.TOPIC_CLOCK, tm.TOPIC_MACHINE_POSE, tm.TOPIC_PARTICLES, tm.TOPIC_LEVEL_COUNTS, tm.TOPIC_MACHINE_MARKERS)


def env(domain_id=DOMAIN_ID):
    return dict(
        os.environ,
        ROS_DOMAIN_ID=str(domain_id),
        ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
        PYTHONUNBUFFERED="1",
        PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
    )


def start(module, *args, log, domain_id=DOMAIN_ID):
    """``python -m module args`` in its own process, output to the file ``log`` (readable while it runs)."""
    with open(log, "w") as out:
        proc = subprocess.Popen(
            [sys.executable, "-m", module, *args],
            env=env(domain_id),
            cwd=ROOT,
            stdout=out,
            stderr=subprocess.STDOUT,
            text=True,
        )
    proc.log = Path(log)
    return proc


def stop(proc, sig=signal.SIGINT, timeout=30.0):
    """Send sig (if still running) and return (returncode, output)."""
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        pytest.fail(f"{proc.args} did not stop on {sig!r}:\n{proc.log.read_text()}")
    return proc.returncode, proc.log.read_text()


def wait_for(pred, timeout, what, spin=None):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if spin is not None:
            spin.spin_once(timeout_sec=0.02)
        else:
            time.sleep(0.02)
        if pred():
            return
    pytest.fail(f"timed out after {timeout:g} s waiting for {what}")


@pytest.fixture(scope="module")
def context():
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=DOMAIN_ID)
    yield ctx
    ctx.try_shutdown()


@pytest.fixture
def own_domain(request):
    """(context, domain id) of a domain of this test alone."""
    dom = ros_domain.allocate(request.node.nodeid)
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=dom)
    yield ctx, dom
    ctx.try_shutdown()


# ----------------------------------------------------------------------------- the module's recording
@pytest.fixture(scope="module")
def bag(context, tmp_path_factory):
    """The sim node (2 simulated s, feed 60 particles/s, as fast as it runs) and the monitor node recorded
    into bag/run.mcap by an McapRecorder on simulated time in this process, as tsm-twin does. The node
    starts nearly standing still and is let go once the recorder hears it (discovery takes longer than
    the run). One /diagnostics message goes out before the sim node starts."""
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient

    from tsm_monitor.node import make_monitor

    folder = tmp_path_factory.mktemp("bag")
    path = folder / "run.mcap"
    node = Node("tsm_test_bag_recorder", context=context)
    monitor = make_monitor(context=context, window_s=1.0, node_name="tsm_test_bag_monitor")
    recorder = record.McapRecorder(node, path)
    params = AsyncParameterClient(node, f"/{tm.NODE_SIM}")
    ex = SingleThreadedExecutor(context=context)
    ex.add_node(node)
    ex.add_node(monitor)
    early = node.create_publisher(DiagnosticArray, "/diagnostics", 10)
    wait_for(
        lambda: early.get_subscription_count() > 0 and recorder.matched["/diagnostics"],
        30.0,
        "the recorder to match /diagnostics",
        ex,
    )
    early.publish(DiagnosticArray())  # stamp 0: before any time was known
    proc = start(
        "tsm_sim.cli",
        "node",
        "--duration",
        repr(SIM_S),
        "--ros-args",
        "-p",
        "feed.rate:=60.0",
        "-p",
        "solver.real_time_factor:=0.0001",
        log=folder / "sim.log",
    )
    try:
        wait_for(
            lambda: (
                proc.poll() is not None
                or (
                    params.services_are_ready()
                    and all(
                        recorder.counts[t] for t in (tm.TOPIC_CLOCK, tm.TOPIC_LEVEL_COUNTS, tm.TOPIC_MACHINE_MARKERS)
                    )
                )
            ),
            START_TIMEOUT_S,
            "the sim node's topics and parameter services",
            ex,
        )
        assert proc.poll() is None, proc.log.read_text()
        fut = params.set_parameters([Parameter("solver.real_time_factor", Parameter.Type.DOUBLE, 0.0)])
        wait_for(fut.done, 30.0, "set real_time_factor", ex)
        wait_for(lambda: proc.poll() is not None, 120.0, "the sim node to finish", ex)
        t_end = time.monotonic() + 0.5
        while time.monotonic() < t_end:
            ex.spin_once(timeout_sec=0.02)
    finally:
        counts = recorder.close()
        rc, out = stop(proc)
        node.destroy_node()
        monitor.destroy_node()
    assert rc == 0, out
    assert counts[tm.TOPIC_LEVEL_COUNTS] >= 10 and not recorder.error, (counts, recorder.error)
    clean = folder / "clean.json"
    assert report.main([str(path), "--json", str(clean), "--window", "1.0"]) == 0
    yield dict(folder=folder, path=path, counts=counts, report=json.loads(clean.read_text()))


def _typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def test_metadata_yaml_is_rosbag2_jazzys_bag_information(bag):
    info = yaml.safe_load((bag["folder"] / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert list(info) == [
        "version",
        "storage_identifier",
        "duration",
        "starting_time",
        "message_count",
        "topics_with_message_count",
        "compression_format",
        "compression_mode",
        "relative_file_paths",
        "files",
        "custom_data",
        "ros_distro",
    ]
    assert info["version"] == 9 and info["storage_identifier"] == "mcap" and info["relative_file_paths"] == ["run.mcap"]
    assert info["ros_distro"] == "jazzy" and info["custom_data"] == {"tsm.time_base": "sim"}
    counts = {t["topic_metadata"]["name"]: t["message_count"] for t in info["topics_with_message_count"]}
    assert counts == {t: n for t, n in bag["counts"].items() if n}
    assert info["message_count"] == sum(counts.values()) == info["files"][0]["message_count"]
    ts = _typestore()
    with open(bag["path"], "rb") as f:
        logs = [m.log_time for _, _, m in make_reader(f).iter_messages(log_time_order=False)]
    assert info["starting_time"]["nanoseconds_since_epoch"] == min(logs)
    assert info["duration"]["nanoseconds"] == max(logs) - min(logs)
    for t in info["topics_with_message_count"]:
        meta = t["topic_metadata"]
        # the hash rosidl installed with the type equals rosbags' own computation from the definition
        assert meta["type_description_hash"] == ts.hash_rihs01(meta["type"]) and meta["type_description_hash"]
        assert meta["serialization_format"] == "cdr"
        spec = tm.TOPICS.get(meta["name"]) or record.EXTRA_TOPICS[meta["name"]]
        assert meta["type"] == spec.type and meta["offered_qos_profiles"][0]["reliability"] == spec.reliability


def test_mcap_has_the_rosbag2_record_type_hashes_and_one_time_base(bag):
    ts = _typestore()
    with open(bag["path"], "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        records = list(reader.iter_metadata())
        msgs = list(reader.iter_decoded_messages(log_time_order=False))
    (rec,) = records
    assert rec.name == "rosbag2" and set(rec.metadata) == {"serialized_metadata", "ros_distro"}
    assert rec.metadata["ros_distro"] == "jazzy"
    info = yaml.safe_load((bag["folder"] / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert yaml.safe_load(rec.metadata["serialized_metadata"]) == info
    for ch in summary.channels.values():
        assert ch.metadata["topic_type_hash"] == ts.hash_rihs01(summary.schemas[ch.schema_id].name)
    # rosbag2: publish_time = log_time; here both the simulated time
    assert all(m.publish_time == m.log_time for _, _, m, _ in msgs)
    logs = [m.log_time for _, _, m, _ in msgs]
    assert logs == sorted(logs)  # written in time order
    # a bag of SIM_S simulated seconds lasts SIM_S seconds (to the last step)
    assert min(logs) == 0 and max(logs) == pytest.approx(SIM_S * 1e9, abs=1e6)
    for _, ch, m, d in msgs:
        if ch.topic == tm.TOPIC_LEVEL_COUNTS:
            assert m.log_time == d.data[0] * 10**9 + d.data[1]
        elif ch.topic == tm.TOPIC_EFFICIENCY:
            from rclpy.serialization import deserialize_message
            from std_msgs.msg import Float64MultiArray

            stamp = convert.efficiency_stamp(deserialize_message(bytes(m.data), Float64MultiArray))
            assert m.log_time == round(stamp * 1e9)
        elif ch.topic in tm.TOPICS:
            t = (
                d.clock
                if ch.topic == tm.TOPIC_CLOCK
                else d.markers[0].header.stamp
                if ch.topic == tm.TOPIC_MACHINE_MARKERS
                else d.header.stamp
            )
            assert m.log_time == t.sec * 10**9 + t.nanosec, ch.topic
    diag = [(mm.log_time, dd.header.stamp.sec) for _, cc, mm, dd in msgs if cc.topic == "/diagnostics"]
    # the monitor's, stamped with the simulated time, and the first one, heard before any simulated time:
    # logged at the first simulated time heard (the first /clock), not at the wall clock
    first_clock = min(mm.log_time for _, cc, mm, _ in msgs if cc.topic == tm.TOPIC_CLOCK)
    assert len(diag) > 10 and diag[0] == (first_clock, 0)
    assert all(0 <= t <= max(logs) for t, _ in diag)
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert all(a.message_end_time <= b.message_start_time for a, b in zip(chunks, chunks[1:]))


def test_rosbags_reads_the_folder_and_the_file(bag):
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import Reader

    ts = _typestore()
    want = {t: n for t, n in bag["counts"].items() if n}
    for where in (bag["folder"], bag["path"]):
        with Reader(where) as reader:
            assert {c.topic: c.msgcount for c in reader.connections} == want, where
            assert reader.message_count == sum(want.values())
            n = 0
            for conn, t, raw in reader.messages():
                msg = ts.deserialize_cdr(raw, conn.msgtype)
                n += 1
                if conn.topic == tm.TOPIC_CLOCK:
                    assert t == msg.clock.sec * 10**9 + msg.clock.nanosec
            assert n == sum(want.values())
            if where == bag["folder"]:  # (on a bare .mcap, rosbags leaves the digest empty whatever the file says)
                assert all(c.digest == ts.hash_rihs01(c.msgtype) for c in reader.connections)
    with AnyReader([bag["folder"]], default_typestore=ts) as reader:
        got = {}
        for conn, _, raw in reader.messages():
            reader.deserialize(raw, conn.msgtype)
            got[conn.topic] = got.get(conn.topic, 0) + 1
    assert got == want


def _rerun():
    exe = shutil.which("rerun") or str(Path(sys.executable).parent / "rerun")
    return exe if os.path.exists(exe) else None


def test_rerun_mcap_check_finds_no_problem(bag):
    exe = _rerun()
    if exe is None:
        pytest.skip("no rerun binary")
    for full in ([], ["--full"]):
        out = subprocess.run(
            [exe, "mcap", "check", *full, str(bag["path"])], capture_output=True, text=True, timeout=120
        )
        text = out.stdout + out.stderr
        print(text)
        assert out.returncode == 0 and "PROBLEM" not in text and "unordered" not in text, text


# ----------------------------------------------------------------------------- corrupt files
def _one_line(text):
    lines = text.strip().splitlines()
    return len(lines) == 1 and "Traceback" not in text


def test_100_corrupt_copies_give_the_clean_figures_or_exit_2(bag, tmp_path, capsys):
    """16 random bytes overwritten at a random offset of a copy of the recording, 100 times (seeded): the
    report gives exactly the clean file's figures, or exit 2 with one line; scan() (what tsm-replay
    checks before it plays) refuses exactly the same files, and tsm-replay exits 2 on them. (Every byte of
    a finished file is under a CRC: the chunks', the data section's or the summary's.)"""
    clean = bag["report"]
    data = bag["path"].read_bytes()
    rng = np.random.default_rng(20240517)
    outcomes = {0: 0, 2: 0}
    for k in range(100):
        bad = bytearray(data)
        at = int(rng.integers(0, len(data) - 16))
        bad[at : at + 16] = rng.integers(0, 256, 16, dtype=np.uint8).tobytes()
        path = tmp_path / f"bad{k}.mcap"
        path.write_bytes(bytes(bad))
        out_json = tmp_path / f"bad{k}.json"
        rc = report.main([str(path), "--json", str(out_json), "--window", "1.0"])
        err = capsys.readouterr().err
        assert rc in (0, 2), (k, at, err)
        outcomes[rc] += 1
        try:
            mcap_io.scan(path)
            scanned = True
        except mcap_io.McapInputError as exc:
            scanned = False
            assert _one_line(str(exc)) and str(path) in str(exc), (k, at, exc)
        if rc == 0:
            got = json.loads(out_json.read_text())
            got.pop("file")
            clean_cmp = dict(clean)
            clean_cmp.pop("file")
            assert got == clean_cmp, (k, at)
            assert scanned, (k, at)
        else:
            assert _one_line(err) and err.startswith("tsm-monitor report: "), (k, at, err)
            assert not scanned or "cannot decode" in err, (k, at, err)
            if not scanned:  # tsm-replay refuses it before it publishes anything
                assert replay.main([str(path)]) == 2
                err = capsys.readouterr().err
                assert _one_line(err) and err.startswith("tsm-replay: ") and "corrupt at" in err, (k, at, err)
        path.unlink()
    print(f"corruption: {outcomes[0]} of 100 read with the clean figures, {outcomes[2]} refused (exit 2)")
    assert outcomes[2] > 50  # most of the file is compressed chunks under a CRC


def _copy(src, dst, keep):
    """Rewrite ``src`` into ``dst`` with the same channels, keeping the messages for which keep(topic, msg)."""
    from mcap.writer import Writer

    with open(src, "rb") as f, open(dst, "wb") as out:
        reader = make_reader(f)
        summary = reader.get_summary()
        w = Writer(out)
        w.start(profile="ros2", library="test")
        sids = {sid: w.register_schema(s.name, s.encoding, s.data) for sid, s in summary.schemas.items()}
        cids = {
            cid: w.register_channel(c.topic, c.message_encoding, sids[c.schema_id], c.metadata)
            for cid, c in summary.channels.items()
        }
        for _, ch, m in reader.iter_messages(log_time_order=False):
            if keep(ch.topic, m):
                w.add_message(
                    cids[ch.id], log_time=m.log_time, data=m.data, publish_time=m.publish_time, sequence=m.sequence
                )
        w.finish()


def test_a_gap_is_reported_incomplete_with_its_time_range(bag, tmp_path, capsys):
    with open(bag["path"], "rb") as f:
        counts = [m for _, ch, m in make_reader(f).iter_messages(topics=[tm.TOPIC_LEVEL_COUNTS])]
    drop = counts[5:9]  # four consecutive tables
    gone = {m.sequence for m in drop}
    path = tmp_path / "gap.mcap"
    _copy(bag["path"], path, lambda topic, m: not (topic == tm.TOPIC_LEVEL_COUNTS and m.sequence in gone))
    out_json = tmp_path / "gap.json"
    assert report.main([str(path), "--json", str(out_json), "--window", "1.0"]) == 0
    out = capsys.readouterr().out
    data = json.loads(out_json.read_text())
    assert data["complete"] is False
    (gap,) = data["gaps"]
    assert gap["topic"] == tm.TOPIC_LEVEL_COUNTS and gap["missing"] == 4
    assert gap["after_s"] == counts[4].log_time * 1e-9 and gap["before_s"] == counts[9].log_time * 1e-9
    assert "incomplete" in out and f"4 message(s) missing (sequence {min(gone)}..{max(gone)})" in out
    assert f"t = {counts[4].log_time * 1e-9:.3f} s and {counts[9].log_time * 1e-9:.3f} s" in out
    # the clean file: complete, no gaps
    assert bag["report"]["complete"] is True and bag["report"]["gaps"] == []


# ----------------------------------------------------------------------------- a recorder and publishers here
RATE_HZ = 20.0


def _publishers(node):
    from rosgraph_msgs.msg import Clock
    from std_msgs.msg import UInt32MultiArray

    return (
        node.create_publisher(Clock, tm.TOPIC_CLOCK, tm.qos_profile(tm.TOPIC_CLOCK)),
        node.create_publisher(
            UInt32MultiArray, tm.TOPIC_LEVEL_COUNTS, record.subscription_qos(tm.TOPICS[tm.TOPIC_LEVEL_COUNTS], 100)
        ),
    )


def _publish(pubs, k, sim_s=None):
    """Table k: /clock and /tsm/level_counts stamped k / RATE_HZ [s] (or sim_s)."""
    from rosgraph_msgs.msg import Clock

    t = k / RATE_HZ if sim_s is None else sim_s
    table = np.zeros((5, 6), dtype=np.uint32)
    table[:, 0], table[:, 1] = k, 2 * k
    pubs[0].publish(Clock(clock=convert.stamp(t)))
    pubs[1].publish(convert.counts_to_msg(table, stamp_sec=t))


def _recorder(own_domain, path, *extra):
    """tsm-record on /clock and the counts (in its own process) and this process's publishers, matched."""
    context, dom = own_domain
    proc = start(
        "tsm_monitor.record",
        "--out",
        str(path),
        "--topics",
        tm.TOPIC_CLOCK,
        tm.TOPIC_LEVEL_COUNTS,
        *extra,
        log=path.with_suffix(".log"),
        domain_id=dom,
    )
    node = Node("tsm_test_pub", context=context)
    pubs = _publishers(node)
    wait_for(
        lambda: (
            proc.poll() is not None
            or (
                all(p.get_subscription_count() for p in pubs)
                and all(
                    f"matched 1 publisher(s): {t}" in proc.log.read_text()
                    for t in (tm.TOPIC_CLOCK, tm.TOPIC_LEVEL_COUNTS)
                )
            )
        ),
        60.0,
        "tsm-record to match",
    )
    assert proc.poll() is None, proc.log.read_text()
    time.sleep(1.0)
    return proc, node, pubs


def _paced(pubs, n, t0_k=0):
    t0 = time.monotonic()
    for k in range(n):
        _publish(pubs, t0_k + k)
        time.sleep(max(0.0, t0 + (k + 1) / RATE_HZ - time.monotonic()))


def test_sigkill_loses_at_most_the_last_flush_and_the_report_says_so(own_domain, tmp_path, capsys):
    path = tmp_path / "killed.mcap"
    proc, node, pubs = _recorder(own_domain, path)
    n = int(3.0 * RATE_HZ)
    try:
        _paced(pubs, n)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        node.destroy_node()
    assert not (tmp_path / "metadata.yaml").exists()
    out_json = tmp_path / "killed.json"
    assert report.main([str(path), "--json", str(out_json)]) == 0
    out = capsys.readouterr().out
    data = json.loads(out_json.read_text())
    assert data["complete"] is False and data["truncated_at"] is not None and data["gaps"] == []
    assert "incomplete" in out and "not finished" in out
    got = data["series"]["t"]
    # a prefix of what was published, without a hole, and at most flush_s of wall time (plus the executor's
    # latency) missing at the end: at 20 Hz and rtf 1 that is flush_s * 20 tables
    assert got == pytest.approx([k / RATE_HZ for k in range(len(got))], abs=1e-9)
    lost = n - len(got)
    print(f"SIGKILL: {n} tables published, {len(got)} in the file, {lost} lost ({lost / RATE_HZ:.2f} s)")
    assert 0 <= lost <= (record.FLUSH_S + 0.5) * RATE_HZ
    assert data["end_s"] == pytest.approx(got[-1], abs=1e-9)


def test_use_sim_time_selects_the_recorders_time_base(own_domain, tmp_path):
    """tsm-record -p use_sim_time:=true logs on simulated time, :=false on the wall clock; --time against
    use_sim_time is refused with one line."""
    for setting, expect in (("true", "sim"), ("false", "wall")):
        path = tmp_path / f"{setting}.mcap"
        t_wall = time.time_ns()
        proc, node, pubs = _recorder(own_domain, path, "--ros-args", "-p", f"use_sim_time:={setting}")
        try:
            _paced(pubs, 10, t0_k=100)  # simulated 5.0 .. 5.45 s
            time.sleep(0.5)
            rc, out = stop(proc)
        finally:
            node.destroy_node()
        assert rc == 0 and f"{expect} time" in out, out
        with open(path, "rb") as f:
            msgs = [m for _, _, m in make_reader(f).iter_messages(log_time_order=False)]
        assert len(msgs) == 20 and all(m.publish_time == m.log_time for m in msgs)
        logs = [m.log_time for m in msgs]
        if expect == "sim":
            assert sorted(set(logs)) == [round((100 + k) / RATE_HZ * 1e9) for k in range(10)]
        else:
            assert min(logs) > t_wall and max(logs) < time.time_ns()
        info = yaml.safe_load((tmp_path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        assert info["custom_data"] == {"tsm.time_base": expect}
    bad = subprocess.run(
        [
            sys.executable,
            "-m",
            "tsm_monitor.record",
            "--out",
            str(tmp_path / "x.mcap"),
            "--time",
            "wall",
            "--ros-args",
            "-p",
            "use_sim_time:=true",
        ],
        env=env(own_domain[1]),
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert bad.returncode == 2 and _one_line(bad.stderr) and "use_sim_time" in bad.stderr, bad.stderr


# ----------------------------------------------------------------------------- a full disk
def _full_disk(room):
    """A stand-in for _WriteThrough.write: the first ``room`` bytes go to the file, then ENOSPC."""
    real, left = record._WriteThrough.write, [room]

    def write(obj, data):
        n = len(memoryview(data))
        if n > left[0]:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        left[0] -= n
        return real(obj, data)

    return write


def test_a_full_disk_stops_the_recording_with_one_error_and_no_summary(own_domain, tmp_path, monkeypatch):
    """ENOSPC is simulated (a write that raises it, monkeypatched: a small filesystem needs root to
    mount): the recorder stops with one error, the file keeps its complete chunks and gets no summary,
    no metadata.yaml is written, the report reads it as incomplete."""
    context, _ = own_domain
    path = tmp_path / "full.mcap"
    monkeypatch.setattr(record._WriteThrough, "write", _full_disk(3000))
    node, pub_node = Node("tsm_test_full", context=context), Node("tsm_test_full_pub", context=context)
    recorder = record.McapRecorder(node, path, topics=[tm.TOPIC_CLOCK, tm.TOPIC_LEVEL_COUNTS], flush_s=0.2)
    pubs = _publishers(pub_node)
    ex = SingleThreadedExecutor(context=context)
    ex.add_node(node)
    ex.add_node(pub_node)
    try:
        wait_for(
            lambda: all(p.get_subscription_count() for p in pubs) and all(recorder.matched.values()),
            30.0,
            "the recorder to match",
            ex,
        )
        for k in range(200):
            _publish(pubs, k)
            t_end = time.monotonic() + 0.02
            while time.monotonic() < t_end:
                ex.spin_once(timeout_sec=0.005)
            if recorder.error:
                break
        wait_for(lambda: recorder.error is not None, 10.0, "the write error", ex)
        recorder.close()
    finally:
        node.destroy_node()
        pub_node.destroy_node()
    assert recorder.error == f"cannot write {path}: No space left on device"
    assert recorder.summary_lines()[-1] == f"error: {recorder.error}"
    assert not (tmp_path / "metadata.yaml").exists()
    assert path.read_bytes()[-8:] != mcap_io.MAGIC and 0 < path.stat().st_size <= 3000
    contents = mcap_io.scan(path)
    assert not contents.indexed and contents.counts.get(tm.TOPIC_LEVEL_COUNTS, 0) > 0
    monkeypatch.undo()
    assert report.main([str(path)]) == 0


def test_tsm_record_on_a_full_disk_exits_1_with_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(record._WriteThrough, "write", _full_disk(0))
    assert record.main(["--out", str(tmp_path / "x.mcap"), "--duration", "0.1"]) == 1
    err = capsys.readouterr().err
    assert _one_line(err) and err.strip() == f"tsm-record: cannot write {tmp_path / 'x.mcap'}: No space left on device"


# ----------------------------------------------------------------------------- tsm-replay
def test_ctrl_c_while_replay_waits_for_subscribers_exits_cleanly(bag, own_domain, tmp_path):
    _, dom = own_domain  # nobody subscribes in this domain
    proc = start(
        "tsm_monitor.replay", str(bag["path"]), "--wait-for-subscribers", log=tmp_path / "replay.log", domain_id=dom
    )
    wait_for(lambda: "waiting" in proc.log.read_text() or proc.poll() is not None, 60.0, "the wait")
    time.sleep(0.5)
    rc, out = stop(proc, signal.SIGINT)
    assert rc == 0 and "Traceback" not in out and "KeyboardInterrupt" not in out, out
    assert "replayed 0 messages" in out


@pytest.mark.parametrize("setting", ["true", "false"])
def test_replay_plays_everything_with_either_use_sim_time(bag, own_domain, tmp_path, setting):
    """The player times itself on the steady clock: with use_sim_time true (its ROS clock following the /clock
    it publishes) or false, every counts table and /clock goes out, in order, the same bytes."""
    context, dom = own_domain
    want = {t: [] for t in (tm.TOPIC_CLOCK, tm.TOPIC_LEVEL_COUNTS)}
    with open(bag["path"], "rb") as f:
        for _, ch, m in make_reader(f).iter_messages(topics=list(want), log_time_order=False):
            want[ch.topic].append(bytes(m.data))
    node = Node("tsm_test_replay_listener", context=context)
    got = {t: [] for t in want}
    for topic in want:
        spec = tm.TOPICS[topic]
        node.create_subscription(
            spec.msg_class(), topic, got[topic].append, record.subscription_qos(spec, 500), raw=True
        )
    ex = SingleThreadedExecutor(context=context)
    ex.add_node(node)
    proc = start(
        "tsm_monitor.replay",
        str(bag["path"]),
        "--rate",
        "4",
        "--wait-for-subscribers",
        "--delay",
        "0.3",
        "--topics",
        *want,
        "--ros-args",
        "-p",
        f"use_sim_time:={setting}",
        log=tmp_path / "replay.log",
        domain_id=dom,
    )
    try:
        wait_for(lambda: proc.poll() is not None, 60.0, "tsm-replay to end", ex)
        t_end = time.monotonic() + 0.3
        while time.monotonic() < t_end:
            ex.spin_once(timeout_sec=0.02)
        rc, out = stop(proc)
    finally:
        node.destroy_node()
    assert rc == 0, out
    assert got == want


def _record_reset(context, path, base, stamps):
    """Record /clock and the counts stamped ``stamps`` (published here, in this order) on ``base`` time."""
    node = Node(f"tsm_test_reset_{base}", context=context)
    pub_node = Node(f"tsm_test_reset_pub_{base}", context=context)
    recorder = record.McapRecorder(node, path, topics=[tm.TOPIC_CLOCK, tm.TOPIC_LEVEL_COUNTS], time_base=base)
    pubs = _publishers(pub_node)
    ex = SingleThreadedExecutor(context=context)
    ex.add_node(node)
    ex.add_node(pub_node)
    try:
        wait_for(
            lambda: all(p.get_subscription_count() for p in pubs) and all(recorder.matched.values()),
            30.0,
            "the recorder to match",
            ex,
        )
        time.sleep(0.5)
        for k, t in enumerate(stamps):
            _publish(pubs, k, sim_s=t)
            t_end = time.monotonic() + 0.01
            while time.monotonic() < t_end:
                ex.spin_once(timeout_sec=0.005)
        wait_for(lambda: recorder.counts[tm.TOPIC_LEVEL_COUNTS] == len(stamps), 10.0, "every table", ex)
        recorder.close()
    finally:
        node.destroy_node()
        pub_node.destroy_node()
    return recorder


def test_a_reset_of_the_simulation_starts_a_new_epoch_of_log_time(own_domain, tmp_path):
    """Simulated time back to 0 (the sim node's reset): the log times go on from where they were, each
    message of the new epoch at its stamp plus the time of the old epoch's end, so the file stays in time
    order; on wall time nothing changes."""
    context, _ = own_domain
    stamps = [k / RATE_HZ for k in range(20)] + [k / RATE_HZ for k in range(10)]
    for base in ("sim", "wall"):
        path = tmp_path / base / "reset.mcap"
        path.parent.mkdir()
        recorder = _record_reset(context, path, base, stamps)
        with open(path, "rb") as f:
            msgs = [(ch.topic, m) for _, ch, m in make_reader(f).iter_messages(log_time_order=False)]
        logs = [m.log_time for _, m in msgs]
        assert logs == sorted(logs) and len(msgs) == 2 * len(stamps)
        counts = [m.log_time for topic, m in msgs if topic == tm.TOPIC_LEVEL_COUNTS]
        if base == "sim":
            end = round(stamps[19] * 1e9)
            assert counts == [round(t * 1e9) for t in stamps[:20]] + [round(t * 1e9) + end for t in stamps[20:]]
            assert recorder.reordered == {tm.TOPIC_CLOCK: 0, tm.TOPIC_LEVEL_COUNTS: 0}
        else:
            assert counts[20] - counts[19] < 0.5e9  # the wall clock went on


@pytest.fixture
def small_tmpfs(tmp_path):
    """A real filesystem of 256 kB with about 8 kB left, or a skip where this process may not mount."""
    mnt = tmp_path / "full"
    mnt.mkdir()
    if (
        os.geteuid() != 0
        or subprocess.run(
            ["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(mnt)], capture_output=True
        ).returncode
        != 0
    ):
        pytest.skip("mounting a tmpfs needs root (the ENOSPC tests above stand in for it)")
    try:
        free = os.statvfs(mnt).f_bavail * os.statvfs(mnt).f_frsize
        with open(mnt / "filler", "wb") as fh:
            fh.write(b"\0" * max(0, free - 8192))
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def test_a_real_full_disk_stops_tsm_record_with_one_line_and_no_summary(own_domain, small_tmpfs, tmp_path):
    """tsm-record into a filesystem that fills up: one error line, exit 1, no metadata.yaml, no traceback."""
    context, dom = own_domain
    path = small_tmpfs / "x.mcap"
    log = tmp_path / "record.log"  # outside the full filesystem
    proc = start(
        "tsm_monitor.record",
        "--out",
        str(path),
        "--topics",
        tm.TOPIC_CLOCK,
        tm.TOPIC_LEVEL_COUNTS,
        "--duration",
        "4",
        log=log,
        domain_id=dom,
    )
    node = Node("tsm_test_pub_full", context=context)
    pubs = _publishers(node)
    try:
        wait_for(
            lambda: proc.poll() is not None or all(p.get_subscription_count() for p in pubs),
            60.0,
            "the recorder's subscriptions",
        )
        _paced(pubs, int(3.0 * RATE_HZ))
        proc.wait(timeout=60)
    finally:
        node.destroy_node()
        if proc.poll() is None:
            proc.kill()
    text = log.read_text()
    assert proc.returncode == 1, text
    assert f"cannot write {path}: No space left on device" in text and "Traceback" not in text
    assert not (small_tmpfs / "metadata.yaml").exists()
