"""Tests of MCAP recording, replay and the offline report (tsm_monitor.record / replay / report).

Recordings are read back with mcap's own readers and mcap-ros2-support's decoder (an implementation
independent of the recorder). The sim node, tsm-record and tsm-replay run in their own processes (real
cross-process discovery); every test module gets a ROS_DOMAIN_ID no other process holds (tests/ros_domain.py) and
discovery stays on this host.
"""

import json
import math
import os
import signal
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from tests import ros_domain

DOMAIN_ID = ros_domain.allocate(__name__)
os.environ["ROS_DOMAIN_ID"] = str(DOMAIN_ID)
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"

rclpy = pytest.importorskip("rclpy")
pytest.importorskip("mcap_ros2")
from mcap.reader import NonSeekingReader, SeekingReader, make_reader
from mcap.stream_reader import StreamReader
from mcap_ros2.decoder import DecoderFactory
from rclpy.duration import Duration
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message, serialize_message

from tsm_monitor import mcap_io, record, replay, report
from tsm_monitor.efficiency import EfficiencyTracker
from tsm_msgs_py import contract as tm
from tsm_msgs_py import convert
from tsm_msgs_py.definitions import message_definition

ROOT = Path(__file__).resolve().parents[1]
START_TIMEOUT_S = 180.0  # a cold numba cache compiles the kernels in the node process first
LOAD_POINTS, LOAD_RATE_HZ, LOAD_S = 3500, 30.0, 3.0
LOAD_TOPIC = "/tsm_test/particles"
SETTLE_S = 1.0  # after both sides matched, before the load (see _recorder_and_publishers)
QOS_KEYS = [
    "history",
    "depth",
    "reliability",
    "durability",
    "deadline",
    "lifespan",
    "liveliness",
    "liveliness_lease_duration",
    "avoid_ros_namespace_conventions",
]


def env(domain_id=DOMAIN_ID):
    return dict(
        os.environ,
        ROS_DOMAIN_ID=str(domain_id),
        ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
        PYTHONUNBUFFERED="1",
        PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
    )


def start(module, *args, log=None, domain_id=DOMAIN_ID):
    """``python -m module args`` in its own process, output to a pipe read when it ends, or to the file
    ``log`` (readable while it runs)."""
    out = open(log, "w") if log else subprocess.PIPE
    proc = subprocess.Popen(
        [sys.executable, "-m", module, *args],
        env=env(domain_id),
        cwd=ROOT,
        stdout=out,
        stderr=subprocess.STDOUT,
        text=True,
    )
    proc.log = log
    if log:
        out.close()  # the child has its own copy
    return proc


def stop(proc, sig=signal.SIGINT, timeout=30.0):
    """Send sig (if still running) and return (returncode, output)."""
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
        pytest.fail(f"{proc.args} did not stop on {sig!r}:\n{out or Path(proc.log).read_text()}")
    return proc.returncode, (Path(proc.log).read_text() if proc.log else out)


@pytest.fixture(scope="module")
def context():
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=DOMAIN_ID)
    yield ctx
    ctx.try_shutdown()


class Spinner:
    """Nodes of this process on one executor; spin_until(pred) with a timeout."""

    def __init__(self, context, *nodes):
        self.executor = SingleThreadedExecutor(context=context)
        for n in nodes:
            self.executor.add_node(n)

    def spin_until(self, pred, timeout, what):
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            self.executor.spin_once(timeout_sec=0.02)
            if pred():
                return
        pytest.fail(f"timed out after {timeout:g} s waiting for {what}")

    def spin_for(self, seconds):
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            self.executor.spin_once(timeout_sec=0.02)


def decoded(path, reader_cls=None):
    """[(channel, message, decoded ROS message)] by mcap-ros2-support's decoder, in file order."""
    with open(path, "rb") as f:
        factories = [DecoderFactory()]
        reader = (
            reader_cls(f, decoder_factories=factories) if reader_cls else make_reader(f, decoder_factories=factories)
        )
        return [(ch, m, d) for _, ch, m, d in reader.iter_decoded_messages(log_time_order=False)]


# ----------------------------------------------------------------------------- format helpers (no graph)
def test_qos_yaml_round_trip_and_older_integer_bags():
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, LivelinessPolicy

    q = tm.qos_profile(tm.TOPIC_LEVEL_COUNTS)
    text = mcap_io.qos_yaml([q])
    import yaml

    (d,) = yaml.safe_load(text)
    assert list(d) == QOS_KEYS
    assert d["history"] == "keep_last" and d["depth"] == 1 and d["reliability"] == "reliable"
    assert d["durability"] == "transient_local" and d["liveliness"] == "system_default"
    (back,) = mcap_io.qos_from_yaml(text)
    assert (back.history, back.depth, back.reliability, back.durability) == (q.history, 1, q.reliability, q.durability)
    # rosbag2 metadata version <= 8 (Humble, Iron) wrote the policies as rmw's integers
    old = (
        "- history: 1\n  depth: 5\n  reliability: 2\n  durability: 2\n  deadline: {sec: 9223372036, "
        "nsec: 854775807}\n  lifespan: {sec: 9223372036, nsec: 854775807}\n  liveliness: 1\n"
        "  liveliness_lease_duration: {sec: 9223372036, nsec: 854775807}\n"
        "  avoid_ros_namespace_conventions: false\n"
    )
    (o,) = mcap_io.qos_from_yaml(old)
    assert o.history == HistoryPolicy.KEEP_LAST and o.depth == 5 and o.durability == DurabilityPolicy.VOLATILE
    assert o.liveliness == LivelinessPolicy.AUTOMATIC and o.deadline.nanoseconds == mcap_io.INFINITE_NS
    assert mcap_io.qos_from_yaml("") == []


def test_stamps_come_straight_from_the_cdr_bytes():
    from rosgraph_msgs.msg import Clock
    from visualization_msgs.msg import MarkerArray

    t = 12.345678901
    ns = 12_345_678_901
    pose = convert.pose_to_msg(t, [0, 0, 0], [0, 0, 0, 1])
    cloud = convert.particles_to_cloud(t, np.zeros((3, 3)), 0.01, 1, 1, 0)
    counts = convert.counts_to_msg(np.zeros((5, 6), dtype=np.uint32), stamp_sec=t)
    markers = convert.machine_markers([0.8] * 2, [0.05, 0.25], 0.2, 0.1, [0.0], 0.1, 0.06, stamp_sec=t)
    cases = [
        (pose, "geometry_msgs/msg/PoseStamped"),
        (cloud, "sensor_msgs/msg/PointCloud2"),
        (Clock(clock=convert.stamp(t)), "rosgraph_msgs/msg/Clock"),
        (counts, "std_msgs/msg/UInt32MultiArray"),
        (markers, "visualization_msgs/msg/MarkerArray"),
    ]
    for msg, type_name in cases:
        assert mcap_io.stamp_reader(type_name)(serialize_message(msg)) == ns, type_name
    assert mcap_io.stamp_reader("visualization_msgs/msg/MarkerArray")(serialize_message(MarkerArray())) is None
    assert (
        mcap_io.stamp_reader("std_msgs/msg/UInt32MultiArray")(
            serialize_message(convert.counts_to_msg(np.zeros((5, 6), dtype=np.uint32)))
        )
        is None
    )  # counts without a stamp
    assert mcap_io.stamp_reader("std_msgs/msg/String") is None


# ----------------------------------------------------------------------------- a recorded sim node
@pytest.fixture(scope="module")
def sim_recording(context, tmp_path_factory):
    """The sim node (3 simulated s, as fast as it runs) recorded by an McapRecorder in this process while
    a live subscription of the same counts feeds an EfficiencyTracker (window 1 s).

    Discovery on localhost takes seconds, longer than the sim needs for 3 s, so the node starts nearly
    standing still (real_time_factor 1e-4) and is let go (0 = as fast as possible) once the recorder and
    the live subscription hear it.
    """
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient
    from std_msgs.msg import UInt32MultiArray

    path = tmp_path_factory.mktemp("sim") / "sim.mcap"
    rec_node, live = Node("tsm_test_recorder", context=context), Node("tsm_test_live", context=context)
    recorder = record.McapRecorder(rec_node, path)
    tracker, live_counts = EfficiencyTracker(window_s=1.0), []

    def on_counts(msg):
        live_counts.append(msg)
        tracker.add(convert.counts_stamp(msg), convert.msg_to_counts(msg))

    # the contract's reliability and durability; deeper history so this test subscriber drops nothing
    live.create_subscription(
        UInt32MultiArray, tm.TOPIC_LEVEL_COUNTS, on_counts, record.subscription_qos(tm.TOPICS[tm.TOPIC_LEVEL_COUNTS])
    )
    params = AsyncParameterClient(live, f"/{tm.NODE_SIM}")
    spin = Spinner(context, rec_node, live)
    proc = start("tsm_sim.cli", "node", "--duration", "3", "--ros-args", "-p", "solver.real_time_factor:=0.0001")
    try:
        spin.spin_until(
            lambda: (
                proc.poll() is not None
                or (
                    params.services_are_ready()
                    and live_counts
                    and all(
                        recorder.counts[t] for t in (tm.TOPIC_CLOCK, tm.TOPIC_LEVEL_COUNTS, tm.TOPIC_MACHINE_MARKERS)
                    )
                )
            ),
            START_TIMEOUT_S,
            "the sim node's topics and parameter services",
        )
        assert proc.poll() is None, stop(proc)[1]
        fut = params.set_parameters([Parameter("solver.real_time_factor", Parameter.Type.DOUBLE, 0.0)])
        spin.spin_until(fut.done, 30.0, "set real_time_factor")
        assert fut.result().results[0].successful
        spin.spin_until(lambda: proc.poll() is not None, 120.0, "the sim node to finish 3 s")
        spin.spin_for(0.5)  # what is still queued
    finally:
        counts = recorder.close()
        rc, out = stop(proc)
        rec_node.destroy_node()
        live.destroy_node()
    assert rc == 0, out
    assert counts[tm.TOPIC_LEVEL_COUNTS] > 20 and counts[tm.TOPIC_MACHINE_POSE] > 60, (counts, out)
    yield dict(path=path, counts=counts, tracker=tracker, live_counts=live_counts)


def test_recording_is_rosbag2s_mcap_and_decodes_with_the_independent_reader(sim_recording):
    path, counts = sim_recording["path"], sim_recording["counts"]
    with open(path, "rb") as f:
        reader = SeekingReader(f)
        header, summary = reader.get_header(), reader.get_summary()
    assert header.profile == "ros2" and header.library.startswith("tsm_monitor.record/")
    assert summary.chunk_indexes and {ci.compression for ci in summary.chunk_indexes} == {"zstd"}
    assert all(ci.message_index_offsets for ci in summary.chunk_indexes)  # indexed
    topics = {ch.topic: ch for ch in summary.channels.values()}
    contract = {
        tm.TOPIC_CLOCK,
        tm.TOPIC_MACHINE_POSE,
        tm.TOPIC_PARTICLES,
        tm.TOPIC_LEVEL_COUNTS,
        tm.TOPIC_MACHINE_MARKERS,
    }
    assert contract <= set(topics) <= contract | set(record.EXTRA_TOPICS)
    stats = summary.statistics.channel_message_counts
    assert {t: stats[ch.id] for t, ch in topics.items()} == {t: n for t, n in counts.items() if n}
    for topic, ch in topics.items():
        spec = tm.TOPICS.get(topic) or record.EXTRA_TOPICS[topic]
        schema = summary.schemas[ch.schema_id]
        assert ch.message_encoding == "cdr" and schema.encoding == "ros2msg" and schema.name == spec.type
        assert schema.data.decode() == message_definition(spec.type)
        import yaml

        offers = yaml.safe_load(ch.metadata["offered_qos_profiles"])
        assert offers and all(list(o) == QOS_KEYS for o in offers)
        assert offers[0]["reliability"] == spec.reliability and offers[0]["durability"] == spec.durability
    _check_decoded(path, summary)


def _check_decoded(path, summary):
    """Every message decodes (mcap-ros2-support); publish_time is the simulated stamp; log_time per
    topic is the reception order; no sequence gaps (no message of a reliable topic lost)."""
    msgs = decoded(path)
    assert len(msgs) == summary.statistics.message_count
    seqs, logs = defaultdict(list), defaultdict(list)
    clock_max = 0
    for ch, m, d in msgs:
        seqs[ch.topic].append(m.sequence)
        logs[ch.topic].append(m.log_time)
        if ch.topic in record.SIMULATED_EXTRAS:  # the frames: the transforms' simulated stamp
            t = d.transforms[0].header.stamp
            assert m.publish_time == t.sec * 10**9 + t.nanosec, ch.topic
            continue
        if ch.topic not in tm.TOPICS:  # other extras: stamped by the latest /clock
            assert m.publish_time <= clock_max or clock_max == 0
            continue
        if ch.topic == tm.TOPIC_LEVEL_COUNTS:
            assert d.layout.data_offset == 2
            expected = d.data[0] * 10**9 + d.data[1]
        else:
            t = {tm.TOPIC_CLOCK: lambda: d.clock, tm.TOPIC_MACHINE_MARKERS: lambda: d.markers[0].header.stamp}.get(
                ch.topic, lambda: d.header.stamp
            )()
            expected = t.sec * 10**9 + t.nanosec
        assert m.publish_time == expected, ch.topic
        if ch.topic == tm.TOPIC_CLOCK:
            clock_max = max(clock_max, m.publish_time)
    for topic in (tm.TOPIC_MACHINE_POSE, tm.TOPIC_LEVEL_COUNTS, tm.TOPIC_MACHINE_MARKERS):
        # from the first message heard on: the publisher's sequence numbers without a gap
        assert np.all(np.diff(seqs[topic]) == 1), topic
    assert all(np.all(np.diff(v) >= 0) for v in logs.values())


def _live_series(tracker):
    nan = lambda x: None if math.isnan(x) else x  # noqa: E731
    pts = tracker.points
    return dict(
        t=[p.t for p in pts],
        c=[nan(p.c) for p in pts],
        c_window=[nan(p.c_window) for p in pts],
        c_i=[[nan(v) for v in p.c_i] for p in pts],
        c_i_window=[[nan(v) for v in p.c_i_window] for p in pts],
    )


def test_report_equals_the_live_efficiency_point_by_point(sim_recording, tmp_path, capsys):
    path, live = sim_recording["path"], sim_recording["tracker"]
    out_json, plots = tmp_path / "report.json", tmp_path / "plots"
    assert report.main([str(path), "--json", str(out_json), "--plots", str(plots), "--window", "1.0"]) == 0
    printed = capsys.readouterr().out
    assert "efficiency c =" in printed and "over the last 1 s" in printed
    data = json.loads(out_json.read_text())
    # the same counts stream, one point per message, the same numbers
    recorded = [
        deserialize_message(bytes(m.data), type(sim_recording["live_counts"][0]))
        for _, _, m in mcap_io.iter_messages(path, topics=[tm.TOPIC_LEVEL_COUNTS])
    ]
    assert len(recorded) == len(sim_recording["live_counts"]) > 20
    assert data["series"] == _live_series(live)
    p, last = live.points[-1], live.tables[-1]
    assert data["efficiency"] == p.c > 0 and data["efficiency_window"] == p.c_window
    assert data["sim_time"] == p.t == pytest.approx(3.0, abs=1e-3)
    assert data["steady_since"] == live.steady_since() and data["window_s"] == 1.0 and data["complete"]
    assert [lv["level"] for lv in data["levels"]] == list(range(1, len(last) + 1))
    for k, lv in enumerate(data["levels"]):
        assert [
            lv["sorted"],
            lv["gangue"],
            lv["present"],
            lv["passed"],
            lv["present_sorted"],
            lv["present_gangue"],
        ] == last[k].tolist()
        assert lv["efficiency"] == (None if math.isnan(p.c_i[k]) else p.c_i[k])
        assert lv["sift_rate"] == p.sift_rate[k]
    assert data["messages"] == {t: n for t, n in sorted(sim_recording["counts"].items()) if n}
    for name in ("efficiency.png", "efficiency_levels.png", "counts.png"):
        assert (plots / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_report_reads_a_file_cut_short(sim_recording, tmp_path, capsys):
    """A file without its end (what SIGKILL leaves) reports on the complete chunks before the cut."""
    cut = tmp_path / "cut.mcap"
    data = Path(sim_recording["path"]).read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.7)])
    out_json = tmp_path / "cut.json"
    assert report.main([str(cut), "--json", str(out_json), "--window", "1.0"]) == 0
    assert "not finished" in capsys.readouterr().out
    part, full = json.loads(out_json.read_text()), _live_series(sim_recording["tracker"])
    n = len(part["series"]["t"])
    assert not part["complete"] and 0 < n < len(full["t"])
    assert part["series"]["c"] == full["c"][:n]


# ----------------------------------------------------------------------------- tsm-record under load, signals
def publish_clouds(pubs, points, rate_hz, seconds, seed=0, after=None):
    """Publish a fresh random cloud of ``points`` points (contract layout) on every publisher at rate_hz.

    Args:
        after: called with k after message k went out on every publisher (a signal in flight).
    Returns:
        (messages per publisher, achieved rate [Hz]); message k is stamped k / rate_hz [s].
    """
    rng = np.random.default_rng(seed)
    n = int(round(rate_hz * seconds))
    t0 = time.monotonic()
    for k in range(n):
        cloud = convert.particles_to_cloud(
            k / rate_hz,
            rng.uniform(-0.8, 0.8, (points, 3)),
            rng.uniform(0.01, 0.018, points),
            rng.integers(1, 6, points),
            rng.integers(1, 6, points),
            0,
        )
        for p in pubs:
            p.publish(cloud)
        if after is not None:
            after(k)
        time.sleep(max(0.0, t0 + (k + 1) / rate_hz - time.monotonic()))
    return n, n / (time.monotonic() - t0)


def _load_qos(topic):
    """The contract's QoS of the cloud (keep last 5, volatile): best effort on /tsm/particles as the sim
    node offers it, reliable on the test topic (nothing widened: depth 5 is 0.17 s at 30 Hz)."""
    q = tm.qos_profile(tm.TOPIC_PARTICLES)
    if topic != tm.TOPIC_PARTICLES:
        q.reliability = ReliabilityPolicy.RELIABLE
    return q


@pytest.fixture
def own_domain(request):
    """(context, domain id) of a domain of this test alone: our publishers can match no subscription of
    an earlier test's recorder that discovery has not yet seen leave (it would count as the match
    awaited, and the first clouds would go to it instead of this test's recorder)."""
    dom = ros_domain.allocate(request.node.nodeid)
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=dom)
    yield ctx, dom
    ctx.try_shutdown()


def _recorder_and_publishers(own_domain, path, *topics):
    """tsm-record on the load topics and this process's publishers of them, matched on both sides:
    our publishers see its subscriptions, and it printed that its subscriptions matched ours (best
    effort has no repair: a sample sent before the reader knows the writer is dropped by the reader);
    then SETTLE_S more. Measured here: clouds sent at once after the match, within the recorder
    process's first second, never reached its middleware in about 1 run of 4 (its reception stamps:
    nothing for 0.25-0.33 s, then the last 3-5 together; the first 5-7 of each topic gone, the
    reliable ones too, as the keep-last-5 publisher no longer had them to resend), while the recorder
    was idle and spinning. With SETTLE_S, or with the recorder up for 1.5 s before the publishers
    appear, none in 80 test runs."""
    from sensor_msgs.msg import PointCloud2

    context, dom = own_domain
    args = [t if t == tm.TOPIC_PARTICLES else f"{t}:sensor_msgs/msg/PointCloud2" for t in topics]
    proc = start(
        "tsm_monitor.record", "--out", str(path), "--topics", *args, log=path.with_suffix(".log"), domain_id=dom
    )
    node = Node(f"tsm_test_load_{len(topics)}", context=context)
    pubs = [node.create_publisher(PointCloud2, t, _load_qos(t)) for t in topics]
    t_end = time.monotonic() + 60.0
    while not (
        all(p.get_subscription_count() for p in pubs)
        and all(f"matched 1 publisher(s): {t}" in Path(proc.log).read_text() for t in topics)
    ):
        assert proc.poll() is None and time.monotonic() < t_end, stop(proc)[1]
        time.sleep(0.02)
    time.sleep(SETTLE_S)
    return proc, node, pubs


def _recorded_clouds(path):
    """topic -> [(sequence, publish_time, width, data bytes)] by mcap-ros2-support's decoder."""
    out = defaultdict(list)
    for ch, m, d in decoded(path):
        out[ch.topic].append((m.sequence, m.publish_time, d.width, len(d.data)))
    return out


def _assert_prefix(rec, topic, n):
    """The first n publications of the topic, in order, each a full cloud (sequence numbers from 1)."""
    assert [r[0] for r in rec] == list(range(1, n + 1)), (topic, [r[0] for r in rec])
    assert [r[1] for r in rec] == [round(k / LOAD_RATE_HZ * 1e9) for k in range(n)], topic
    assert all(r[2] == LOAD_POINTS and r[3] == LOAD_POINTS * tm.POINT_STEP for r in rec), topic


def _assert_finished(path):
    """A finished file: footer, summary with statistics, every chunk indexed, every message decodes."""
    assert path.read_bytes()[-8:] == b"\x89MCAP0\r\n"
    with open(path, "rb") as f:
        summary = SeekingReader(f).get_summary()
    assert summary is not None and summary.statistics is not None and summary.chunk_indexes
    assert all(ci.message_index_offsets for ci in summary.chunk_indexes)
    contents = mcap_io.scan(path)
    assert contents.indexed and not contents.truncated
    assert len(decoded(path)) == summary.statistics.message_count
    return {ch.topic: summary.statistics.channel_message_counts[cid] for cid, ch in summary.channels.items()}, summary


LOAD_TOPICS = (LOAD_TOPIC, tm.TOPIC_PARTICLES)


def test_record_under_load_drops_nothing_and_sigint_leaves_an_indexed_file(own_domain, tmp_path):
    """3,500-point clouds at 30 Hz on a reliable test topic and the contract's best-effort particles
    topic, both with the contract's keep-last-5 history: every message of each recorded."""
    path = tmp_path / "load.mcap"
    proc, node, pubs = _recorder_and_publishers(own_domain, path, *LOAD_TOPICS)
    try:
        n, rate = publish_clouds(pubs, LOAD_POINTS, LOAD_RATE_HZ, LOAD_S)
        pubs[0].wait_for_all_acked(Duration(seconds=5.0))
        time.sleep(0.3)  # best effort has no acknowledgements
        rc, out = stop(proc, signal.SIGINT)
    finally:
        node.destroy_node()
    assert rc == 0 and "Traceback" not in out, out
    got, summary = _assert_finished(path)
    print(
        f"load: {n} clouds of {LOAD_POINTS} points per topic at {rate:.1f} Hz; recorded {got}; "
        f"{path.stat().st_size / 1e6:.1f} MB in {summary.statistics.chunk_count} chunks"
    )
    assert got == {t: n for t in LOAD_TOPICS}, out
    assert "lost 0" in out, out
    rec = _recorded_clouds(path)
    for topic in LOAD_TOPICS:
        _assert_prefix(rec[topic], topic, n)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_under_load_leaves_a_finished_file_with_a_prefix_of_each_topic(own_domain, tmp_path, sig):
    """The signal comes after 2 s of clouds at 30 Hz while publishing goes on for 1 s more: the file is
    finished (indexed, summary, every message decodes) and holds, per topic, the publications from the
    first on without a gap up to about the signal, none of the ones a while after it."""
    path = tmp_path / f"signal_{sig.name}.mcap"
    proc, node, pubs = _recorder_and_publishers(own_domain, path, *LOAD_TOPICS)
    k_sig = int(2.0 * LOAD_RATE_HZ)  # messages 0 .. k_sig - 1 were out when the signal was sent

    def signal_at(k):
        if k == k_sig - 1:
            proc.send_signal(sig)

    try:
        n, _ = publish_clouds(pubs, LOAD_POINTS, LOAD_RATE_HZ, 3.0, after=signal_at)
        rc, out = stop(proc, sig)
    finally:
        node.destroy_node()
    assert rc == 0 and "Traceback" not in out, out
    got, _ = _assert_finished(path)
    rec = _recorded_clouds(path)
    print(f"{sig.name} after {k_sig} of {n} clouds per topic: recorded {got}")
    assert set(got) == set(LOAD_TOPICS)
    for topic in LOAD_TOPICS:
        _assert_prefix(rec[topic], topic, got[topic])
        # everything out 0.5 s before the signal is in; what went out 0.5 s after it is not (the
        # recorder's cut-off is when its handler ran, up to one 50 ms executor wait after delivery)
        assert k_sig - LOAD_RATE_HZ * 0.5 <= got[topic] <= k_sig + LOAD_RATE_HZ * 0.5 < n, (topic, got)


def test_sigkill_leaves_a_file_whose_complete_chunks_read(own_domain, tmp_path):
    path = tmp_path / "killed.mcap"
    proc, node, (rel,) = _recorder_and_publishers(own_domain, path, LOAD_TOPIC)
    try:
        n, _ = publish_clouds([rel], LOAD_POINTS, LOAD_RATE_HZ, 2.5)
        time.sleep(0.1)
        proc.send_signal(signal.SIGKILL)
        proc.communicate(timeout=30)
    finally:
        node.destroy_node()
    assert path.read_bytes()[-8:] != b"\x89MCAP0\r\n"  # no footer: the indexed reader has nothing to go by
    stream = []
    with open(path, "rb") as f:  # mcap's streaming reader reads every complete chunk
        try:
            for rec in StreamReader(f).records:
                stream.append(rec)
        except Exception as exc:  # the cut: end of file inside the last record
            print(f"stream reader stopped at the cut: {type(exc).__name__}")
    n_read = sum(type(r).__name__ == "Message" for r in stream)
    flushed = n - LOAD_RATE_HZ * (record.FLUSH_S + 0.5)  # a chunk is closed every FLUSH_S
    print(f"SIGKILL: {n} published, {n_read} in complete chunks, {path.stat().st_size / 1e6:.1f} MB")
    assert flushed <= n_read <= n
    # the same messages through the decoder and through the project's reader (replay, report)
    with open(path, "rb") as f:
        reader, dec = NonSeekingReader(f, decoder_factories=[DecoderFactory()]), []
        try:
            for _, ch, m, d in reader.iter_decoded_messages(log_time_order=False):
                dec.append((m.publish_time, d.width))
        except Exception:
            pass
    # the first n_read of what was published: both sides matched before the first, nothing missing inside
    assert dec == [(round(k / LOAD_RATE_HZ * 1e9), LOAD_POINTS) for k in range(n_read)]
    contents = mcap_io.scan(path)
    assert contents.truncated and not contents.indexed and contents.counts == {LOAD_TOPIC: n_read}


# ----------------------------------------------------------------------------- tsm-replay
def _recorded(path, topics):
    """topic -> [(log_time, data bytes)] in log-time order."""
    out = defaultdict(list)
    for _, ch, m in mcap_io.in_log_time_order(mcap_io.iter_messages(path, topics=topics)):
        out[ch.topic].append((m.log_time, bytes(m.data)))
    return out


def _raw_listener(context, name, topics):
    """A node with raw subscriptions (contract reliability/durability, deep history); topic -> [(t [s], bytes)]."""
    node = Node(name, context=context)
    got = defaultdict(list)
    for topic in topics:
        spec = tm.TOPICS[topic]
        # the middleware's reception time: callbacks of a process starved of CPU run late, in bursts
        node.create_subscription(
            spec.msg_class(),
            topic,
            lambda d, info, topic=topic: got[topic].append((info["received_timestamp"] * 1e-9, d)),
            record.subscription_qos(spec, 500),
            raw=True,
        )
    return node, got


def _assert_delivered(spec, got, sent):
    """Reliable: exactly what was sent. Best effort: in order, at most 5 % lost on the way (never seen here
    on one host, but it is the transport's right; the recorder is tested with a reliable topic)."""
    if spec.reliability == tm.RELIABLE:
        assert got == sent, spec.name
        return
    it = iter(sent)
    assert all(any(g == s for s in it) for g in got), f"{spec.name}: out of order or altered"
    assert len(got) >= 0.95 * len(sent), f"{spec.name}: {len(got)} of {len(sent)}"


def test_replay_republishes_every_message_with_its_timing_and_clock(sim_recording, context):
    path = str(sim_recording["path"])
    topics = [t for t in tm.TOPICS if sim_recording["counts"][t]]  # the contract's, /parameter_events aside
    want = _recorded(path, topics)
    logs = [lt for v in want.values() for lt, _ in v]
    rec_span = (max(logs) - min(logs)) * 1e-9
    node, got = _raw_listener(context, "tsm_test_replay", topics)
    spin, spans = Spinner(context, node), {}
    try:
        for rate in (1.0, 4.0):
            got.clear()
            proc = start(
                "tsm_monitor.replay",
                path,
                "--rate",
                str(rate),
                "--wait-for-subscribers",
                "--delay",
                "0.2",
                "--topics",
                *topics,
            )
            spin.spin_until(lambda: proc.poll() is not None, 60.0, f"tsm-replay --rate {rate:g} to end")
            spin.spin_for(0.3)
            rc, out = stop(proc)
            assert rc == 0 and "replayed" in out, out
            for topic in topics:  # every message, the same bytes, in the recorded order
                _assert_delivered(tm.TOPICS[topic], [d for _, d in got[topic]], [d for _, d in want[topic]])
            recv = [t for v in got.values() for t, _ in v]
            spans[rate] = max(recv) - min(recv)
    finally:
        node.destroy_node()
    print(
        f"replay: recorded span {rec_span:.3f} s, received over {spans[1.0]:.3f} s at rate 1, "
        f"{spans[4.0]:.3f} s at rate 4"
    )
    assert spans[1.0] == pytest.approx(rec_span, rel=0.1, abs=0.05)
    assert spans[4.0] == pytest.approx(rec_span / 4, rel=0.15, abs=0.05)
    assert tm.TOPIC_CLOCK in topics and len(got[tm.TOPIC_CLOCK]) == sim_recording["counts"][tm.TOPIC_CLOCK]


def test_monitor_on_a_replay_reproduces_the_live_efficiency(sim_recording, context):
    """tsm-replay -> the monitor node, exactly as live: the same efficiency at the same simulated times."""
    from tsm_monitor.node import make_monitor
    from std_msgs.msg import Float64MultiArray

    path = str(sim_recording["path"])
    mon = make_monitor(context=context, window_s=sim_recording["tracker"].window_s, node_name="tsm_monitor_replayed")
    probe = Node("tsm_test_eff_probe", context=context)
    eff = []
    probe.create_subscription(
        Float64MultiArray, tm.TOPIC_EFFICIENCY, eff.append, record.subscription_qos(tm.TOPICS[tm.TOPIC_EFFICIENCY], 500)
    )
    spin = Spinner(context, mon, probe)
    live = sim_recording["tracker"]
    try:
        proc = start(
            "tsm_monitor.replay",
            path,
            "--rate",
            "2",
            "--wait-for-subscribers",
            "--delay",
            "0.3",
            "--topics",
            tm.TOPIC_CLOCK,
            tm.TOPIC_LEVEL_COUNTS,
        )
        spin.spin_until(lambda: proc.poll() is not None, 60.0, "tsm-replay to end")
        spin.spin_for(0.5)
        rc, out = stop(proc)
    finally:
        mon.destroy_node()
        probe.destroy_node()
    assert rc == 0, out
    got = {round(p.t, 9): p for p in mon.tracker.points}
    want = {round(p.t, 9): p for p in live.points}
    assert set(got) == set(want) and len(got) >= 20
    for t, p in want.items():
        q = got[t]
        assert q.c == pytest.approx(p.c, abs=1e-12) and q.c_window == pytest.approx(p.c_window, abs=1e-12)
        assert np.allclose(q.c_i, p.c_i, equal_nan=True)
    # what the replayed monitor published is what it computed
    last = convert.msg_to_efficiency(eff[-1])
    assert last["c"] == pytest.approx(live.points[-1].c, abs=1e-12)


def test_replay_synthesized_clock_start_and_loop_stop_on_sigterm(sim_recording, context):
    """--clock synthesized --start 1.5 --loop: /clock from the stamps, nothing before 1.5 s but the latched
    counts, time starting over at each loop; SIGTERM ends it cleanly."""
    from geometry_msgs.msg import PoseStamped
    from rosgraph_msgs.msg import Clock
    from std_msgs.msg import UInt32MultiArray

    path, start_s = str(sim_recording["path"]), 1.5
    played = [tm.TOPIC_LEVEL_COUNTS, tm.TOPIC_MACHINE_POSE]
    stamps = sorted({m.publish_time for _, _, m in mcap_io.iter_messages(path, topics=played)})
    node = Node("tsm_test_replay_clock", context=context)
    clock, counts = [], []
    node.create_subscription(
        Clock, tm.TOPIC_CLOCK, lambda m: clock.append(m.clock.sec * 10**9 + m.clock.nanosec), QoSProfile(depth=500)
    )
    node.create_subscription(
        UInt32MultiArray,
        tm.TOPIC_LEVEL_COUNTS,
        lambda m: counts.append(convert.counts_stamp(m)),
        record.subscription_qos(tm.TOPICS[tm.TOPIC_LEVEL_COUNTS], 500),
    )
    poses = []
    node.create_subscription(
        PoseStamped,
        tm.TOPIC_MACHINE_POSE,
        lambda m: poses.append(convert.to_sec(m.header.stamp)),
        record.subscription_qos(tm.TOPICS[tm.TOPIC_MACHINE_POSE], 500),
    )
    proc = start(
        "tsm_monitor.replay",
        path,
        "--clock",
        "synthesized",
        "--start",
        str(start_s),
        "--rate",
        "4",
        "--loop",
        "--wait-for-subscribers",
        "--delay",
        "0.2",
        "--topics",
        *played,
    )
    loops = lambda: sum(b < a for a, b in zip(clock, clock[1:]))  # noqa: E731
    try:
        Spinner(context, node).spin_until(
            lambda: loops() >= 1 and len(clock) > 2 * loops() + 5 or proc.poll() is not None, 60.0, "a second loop"
        )
        rc, out = stop(proc, signal.SIGTERM)
    finally:
        node.destroy_node()
    assert rc == 0 and "replayed" in out, out
    first = clock[: next(k for k in range(1, len(clock)) if clock[k] < clock[k - 1])]
    assert np.all(np.diff(first) > 0) and first[0] >= start_s * 1e9 and set(first) <= set(stamps)
    assert first[-1] == stamps[-1]
    later = [s for s in stamps if s >= start_s * 1e9]
    assert len(first) >= 0.9 * len(later)
    # each loop: the counts latched before the start first, then the counts from the start on. A latched
    # (transient local) message can reach a subscription twice when it matches the publisher during the
    # first publications: drop repeats of the same stamp
    counts = [c for k, c in enumerate(counts) if k == 0 or c != counts[k - 1]]
    recorded = sim_recording["tracker"].times
    before = max(t for t in recorded if t < start_s)
    assert counts[0] == pytest.approx(before, abs=1e-9)
    back = [k for k in range(1, len(counts)) if counts[k] < counts[k - 1]]  # where the next loop began
    loop1 = counts[1 : back[0] if back else len(counts)]
    assert loop1 == pytest.approx([t for t in recorded if t >= start_s], abs=1e-9)
    assert min(poses[: len(poses) // 2]) >= start_s  # the first loop's poses: none before the start


# ----------------------------------------------------------------------------- bad input
def _one_line_error(capsys, *words):
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    for w in words:
        assert w in err, err


def test_bad_input_exits_2_with_one_line(tmp_path, capsys):
    from mcap.writer import Writer
    from rosgraph_msgs.msg import Clock

    text = tmp_path / "notes.mcap"
    text.write_text("not a recording\n")
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    clock_only = tmp_path / "clock.mcap"
    with open(clock_only, "wb") as f:  # a valid MCAP without level counts
        w = Writer(f)
        w.start(profile="ros2", library="test")
        sid = w.register_schema(
            "rosgraph_msgs/msg/Clock", "ros2msg", message_definition("rosgraph_msgs/msg/Clock").encode()
        )
        cid = w.register_channel("/clock", "cdr", sid, {"offered_qos_profiles": ""})
        w.add_message(cid, log_time=1, data=serialize_message(Clock()), publish_time=0)
        w.finish()
    cases = [
        (report.main, [str(tmp_path / "missing.mcap")], ["no such file"]),
        (report.main, [str(text)], ["not an MCAP"]),
        (report.main, [str(empty)], ["not an MCAP"]),
        (report.main, [str(clock_only)], ["no /tsm/level_counts", "/clock"]),
        (report.main, [str(clock_only), "--window", "0"], ["--window"]),
        (replay.main, [str(tmp_path / "missing.mcap")], ["no such file"]),
        (replay.main, [str(text)], ["not an MCAP"]),
        (replay.main, [str(clock_only), "--topics", "/tsm/particles"], ["not in", "/tsm/particles"]),
        (record.main, ["--topics", "/no/such/topic"], ["unknown topic"]),
        (record.main, ["--out", str(tmp_path / "no" / "dir.mcap")], ["no such directory"]),
    ]
    for main, args, words in cases:
        assert main(args) == 2, (main.__module__, args)
        _one_line_error(capsys, *words)
