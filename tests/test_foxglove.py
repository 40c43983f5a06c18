"""The live Foxglove view (tsm_monitor.foxglove_view) seen by a WebSocket client, as Foxglove sees it.

A client (``websockets``) connects with the Foxglove WebSocket subprotocol, reads the channels the server
advertises, subscribes and decodes what arrives: protobuf messages with the schema the server sent (the
FileDescriptorSet of each channel, decoded here by a small protobuf wire reader), JSON as JSON. The
decoded content must be what was fed, directly and through the monitor node against a sim node.
"""

import base64
import json
import math
import os
import struct
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from tests import ros_domain

DOMAIN_ID = ros_domain.allocate(__name__)
os.environ["ROS_DOMAIN_ID"] = str(DOMAIN_ID)
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"

pytest.importorskip("foxglove")
websockets_sync = pytest.importorskip("websockets.sync.client")
from websockets.exceptions import ConnectionClosed

from tsm_monitor import foxglove_view
from tsm_monitor.efficiency import EfficiencyTracker
from tsm_monitor.foxglove_view import FoxgloveView
from tsm_monitor.rerun_log import CLASS_COLORS, class_labels
from tsm_msgs_py import contract as tm

# the Foxglove WebSocket protocol v1: foxglove.websocket.v1 is its name in the Foxglove app and the
# older servers, foxglove.sdk.v1 in foxglove-sdk's server; a client offers both, the server picks one
SUBPROTOCOLS = ["foxglove.websocket.v1", "foxglove.sdk.v1"]
TOPICS = {
    tm.TOPIC_PARTICLES: "foxglove.PointCloud",
    "/tsm/machine": "foxglove.SceneUpdate",
    "/tf": "foxglove.FrameTransforms",
    tm.TOPIC_EFFICIENCY: None,
    "/tsm/size_classes": None,
    "/tsm/parameter_changes": "foxglove.Log",
}


# ----------------------------------------------------------------------------- protobuf, from the wire
def _varint(buf, i):
    out = shift = 0
    while True:
        b = buf[i]
        i += 1
        out |= (b & 0x7F) << shift
        shift += 7
        if b < 0x80:
            return out, i


def _wire(buf):
    """A protobuf message -> {field number: [raw values]} (int for varints, bytes for the others)."""
    out, i = {}, 0
    while i < len(buf):
        key, i = _varint(buf, i)
        number, kind = key >> 3, key & 7
        if kind == 0:
            v, i = _varint(buf, i)
        elif kind == 1:
            v, i = buf[i : i + 8], i + 8
        elif kind == 2:
            n, i = _varint(buf, i)
            v, i = buf[i : i + n], i + n
        elif kind == 5:
            v, i = buf[i : i + 4], i + 4
        else:
            raise ValueError(f"wire type {kind}")
        out.setdefault(number, []).append(v)
    return out


def _descriptors(schema_b64):
    """A FileDescriptorSet (the advertised schema) -> {'foxglove.Type': {field name: (number, type name)}}."""
    out = {}
    for file in _wire(base64.b64decode(schema_b64)).get(1, []):
        f = _wire(file)
        pkg = f.get(2, [b""])[0].decode()
        for msg in f.get(4, []):
            d = _wire(msg)
            fields = {}
            for fd in d.get(2, []):
                x = _wire(fd)
                fields[x[1][0].decode()] = (x[3][0], x.get(6, [b""])[0].decode().lstrip("."))
            out[f"{pkg}.{d[1][0].decode()}"] = fields
    return out


class Decoder:
    """Decodes the messages of the protobuf channels with their advertised schemas."""

    def __init__(self, channels):
        self.types = {}
        for c in channels:
            if c["encoding"] == "protobuf":
                self.types.update(_descriptors(c["schema"]))

    def decode(self, type_name, buf):
        """A message -> {field name: [values]}: nested messages decoded, scalars left raw."""
        fields = self.types[type_name]
        raw = _wire(buf)
        out = {}
        for name, (number, sub) in fields.items():
            vals = raw.get(number, [])
            out[name] = [self.decode(sub, v) for v in vals] if sub in self.types else vals
        return out


def _double(vals):
    """A double field (absent: proto3's default 0)."""
    return struct.unpack("<d", vals[0])[0] if vals else 0.0


def _fixed32(vals):
    return struct.unpack("<I", vals[0])[0] if vals else 0


def _vec(d):
    return [_double(d[k]) for k in ("x", "y", "z")]


# ----------------------------------------------------------------------------- a client
class Client:
    """A Foxglove WebSocket client on its own thread: the advertised channels, the messages per topic."""

    def __init__(self, url):
        self.ws = websockets_sync.connect(url, subprotocols=SUBPROTOCOLS, open_timeout=10)
        self.subprotocol = self.ws.subprotocol
        self.server_info, self.channels = None, {}
        self.messages = {}  # topic -> [(log_time_ns, payload)]
        self.times = []  # the server's time broadcasts [ns]
        self._subs = {}
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        try:
            with self.ws as ws:
                self._read(ws)
        except (ConnectionClosed, OSError):  # the server went away: the test reads what came
            return

    def _read(self, ws):
        for frame in ws:
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg["op"] == "serverInfo":
                    self.server_info = msg
                elif msg["op"] == "advertise":
                    with self._lock:
                        self.channels.update({c["topic"]: c for c in msg["channels"]})
            elif frame[0] == 1:  # message data: subscription id, log time, payload
                sub, t = struct.unpack_from("<IQ", frame, 1)
                with self._lock:
                    self.messages.setdefault(self._subs[sub], []).append((t, bytes(frame[13:])))
            elif frame[0] == 2:  # time
                self.times.append(struct.unpack_from("<Q", frame, 1)[0])

    def wait(self, pred, timeout, what):
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            with self._lock:
                if pred():
                    return
            time.sleep(0.02)
        pytest.fail(f"timed out after {timeout:g} s waiting for {what}")

    def subscribe(self, topics):
        self.wait(lambda: all(t in self.channels for t in topics), 10.0, f"the channels {topics}")
        subs = []
        for k, topic in enumerate(topics, start=len(self._subs) + 1):
            self._subs[k] = topic
            subs.append({"id": k, "channelId": self.channels[topic]["id"]})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def got(self, topic):
        with self._lock:
            return list(self.messages.get(topic, []))

    def close(self):
        self.ws.close()
        self._thread.join(timeout=10)


def _subscribed(view, client, topics):
    """Subscribe, and wait until the server has the subscriptions (what is logged then goes to the client)."""
    client.subscribe(topics)
    t_end = time.monotonic() + 10.0
    while not all(view.channels[t].has_sinks() for t in topics):
        assert time.monotonic() < t_end, f"the server did not take the subscriptions {topics}"
        time.sleep(0.02)


def _cloud(n, seed=3):
    rng = np.random.default_rng(seed)
    return tm.pack_particles(
        rng.uniform(-0.4, 0.4, (n, 3)), rng.uniform(0.009, 0.019, n), rng.integers(1, 6, n), rng.integers(1, 6, n), 0
    )


def _markers(frame_id, radii=(0.5, 0.5, 0.5)):
    from tsm_msgs_py.convert import machine_markers

    return machine_markers(
        list(radii), [0.0, 0.2, 0.4], 0.2, 0.1, [0.0, math.pi], 0.2, 0.05, frame_id=frame_id, stamp_sec=0.0
    )


# ----------------------------------------------------------------------------- the view, fed directly
@pytest.fixture
def view(monkeypatch):
    monkeypatch.setattr(foxglove_view, "RESEND_S", 1e9)  # no periodic resend: what is sent is what was fed
    v = FoxgloveView(port=0, levels=5, radii_mm=[10.0, 12.0, 14.0, 16.0, 18.0], half_width_mm=[11.0, 13.0, 15.0, 17.0])
    yield v
    v.close()


def test_view_advertises_the_channels_and_delivers_what_was_fed(view):
    client = Client(view.url)
    try:
        assert client.subprotocol in SUBPROTOCOLS
        topics = list(TOPICS)
        _subscribed(view, client, topics)
        assert client.server_info["name"] == "tsm_twin" and "time" in client.server_info["capabilities"]
        for topic, schema in TOPICS.items():
            ch = client.channels[topic]
            if schema is None:
                assert ch["encoding"] == "json", ch
            else:
                assert (ch["encoding"], ch["schemaName"]) == ("protobuf", schema), ch
        dec = Decoder(client.channels.values())

        # particles: one point per particle, the positions and radii fed, coloured by size class
        pts = _cloud(37)
        view.log_particles(1.25, pts)
        tracker = EfficiencyTracker(window_s=1.0)
        counts = np.array(
            [[3, 1, 2, 0, 0, 0], [5, 0, 1, 4, 0, 0], [0, 0, 0, 2, 0, 0], [2, 2, 0, 1, 0, 0], [7, 1, 3, 0, 0, 0]]
        )
        point = tracker.add(1.25, counts)
        view.log_efficiency(point, counts)
        view.log_pose(1.25, [0.01, -0.02, 0.003], [0.0, 0.0, math.sin(0.15), math.cos(0.15)])
        view.log_change(1.25, "machine.speed_rpm", 50.0, 80.0)
        client.wait(
            lambda: all(
                client.messages.get(t)
                for t in (tm.TOPIC_PARTICLES, tm.TOPIC_EFFICIENCY, "/tf", "/tsm/parameter_changes")
            ),
            10.0,
            "the messages",
        )
        t_ns, buf = client.got(tm.TOPIC_PARTICLES)[-1]
        assert t_ns == 1_250_000_000
        cloud = dec.decode("foxglove.PointCloud", buf)
        stride = _fixed32(cloud["point_stride"])
        data = cloud["data"][0]
        assert cloud["frame_id"] == [b"world"] and len(data) // stride == 37 and len(data) % stride == 0
        offsets = {f["name"][0].decode(): _fixed32(f["offset"]) for f in cloud["fields"]}
        assert {"x", "y", "z", "radius", "red", "green", "blue", "size_class"} <= set(offsets)
        arr = np.frombuffer(data, dtype=np.uint8).reshape(37, stride)

        def column(name, dtype):
            k = offsets[name]
            return arr[:, k : k + np.dtype(dtype).itemsize].copy().view(dtype).ravel()

        np.testing.assert_array_equal(column("x", "<f4"), pts["x"])
        np.testing.assert_array_equal(column("radius", "<f4"), pts["radius"])
        np.testing.assert_array_equal(column("size_class", "u1"), pts["size_class"])
        rgb = np.stack([column(c, "u1") for c in ("red", "green", "blue")], axis=1)
        np.testing.assert_array_equal(rgb, np.array(CLASS_COLORS)[pts["size_class"] - 1])

        # efficiency: JSON with c and c_i as the tracker computed them (null where a level has no data)
        eff = json.loads(client.got(tm.TOPIC_EFFICIENCY)[-1][1])
        assert eff["t"] == 1.25 and eff["c"] == pytest.approx(point.c)
        assert eff["c_i"][2] is None and math.isnan(point.c_i[2])
        for k in (0, 1, 3, 4):
            assert eff["c_i"][k] == pytest.approx(point.c_i[k])
        assert eff["sorted"] == [3, 5, 0, 2, 7] and eff["gangue"] == [1, 0, 0, 2, 1]

        # the frame world -> vessel
        tfs = dec.decode("foxglove.FrameTransforms", client.got("/tf")[-1][1])
        (tf,) = tfs["transforms"]
        assert tf["parent_frame_id"] == [b"world"] and tf["child_frame_id"] == [b"vessel"]
        assert _vec(tf["translation"][0]) == pytest.approx([0.01, -0.02, 0.003])
        assert _double(tf["rotation"][0]["w"]) == pytest.approx(math.cos(0.15))
        log = dec.decode("foxglove.Log", client.got("/tsm/parameter_changes")[-1][1])
        assert log["message"] == [b"t = 1.250 s: machine.speed_rpm 50.0 -> 80.0"]
        # the class labels
        classes = json.loads(client.got("/tsm/size_classes")[-1][1])["classes"]
        assert [c["label"] for c in classes] == class_labels(
            5, [10.0, 12.0, 14.0, 16.0, 18.0], [11.0, 13.0, 15.0, 17.0]
        )
        # the server's clock is the simulated time
        assert 1_250_000_000 in client.times
    finally:
        client.close()


def test_machine_goes_out_frame_locked_in_the_vessel_frame_once_per_geometry(view):
    pytest.importorskip("visualization_msgs")
    client = Client(view.url)
    try:
        _subscribed(view, client, ["/tsm/machine"])
        dec = Decoder(client.channels.values())
        view.log_markers(0.5, _markers("vessel"))
        client.wait(lambda: len(client.messages.get("/tsm/machine", [])) == 1, 10.0, "the machine")
        update = dec.decode("foxglove.SceneUpdate", client.got("/tsm/machine")[0][1])
        ents = {e["id"][0].decode(): e for e in update["entities"]}
        assert set(ents) == {f"machine/{ns}" for ns in ("wall", "floor", "deck", "outlet", "inlet")}
        assert all(e["frame_id"] == [b"vessel"] and e["frame_locked"] == [1] for e in ents.values())
        walls = ents["machine/wall"]["cylinders"]
        assert len(walls) == 3 and len(ents["machine/deck"]["cylinders"]) == 2
        assert len(ents["machine/outlet"]["cubes"]) == 6
        # a wall is a cylinder of the level's diameter and height (a cone would have other scales)
        assert _vec(walls[0]["size"][0]) == pytest.approx([1.0, 1.0, 0.2])
        assert [_double(walls[0][k]) for k in ("bottom_scale", "top_scale")] == [1.0, 1.0]
        # the same geometry again: nothing sent; another geometry: sent
        view.log_markers(0.6, _markers("vessel"))
        view.log_markers(0.7, _markers("vessel", radii=(0.5, 0.6, 0.5)))
        client.wait(lambda: len(client.messages.get("/tsm/machine", [])) >= 2, 10.0, "the new machine")
        time.sleep(0.3)
        got = client.got("/tsm/machine")
        assert [t for t, _ in got] == [500_000_000, 700_000_000]
        assert view.sent["/tsm/machine"] == 2
        # markers placed in world move with the machine: each goes out, not frame-locked
        view.log_markers(0.8, _markers("world"))
        view.log_markers(0.9, _markers("world"))
        client.wait(lambda: len(client.messages.get("/tsm/machine", [])) == 4, 10.0, "the machine in world")
        last = dec.decode("foxglove.SceneUpdate", client.got("/tsm/machine")[-1][1])
        assert all(e["frame_id"] == [b"world"] and e["frame_locked"] in ([], [0]) for e in last["entities"])
    finally:
        client.close()


def test_machine_reaches_a_client_that_subscribes_later(monkeypatch):
    pytest.importorskip("visualization_msgs")
    monkeypatch.setattr(foxglove_view, "RESEND_S", 1e9)
    v = FoxgloveView(port=0, levels=3)
    client = Client(v.url)
    try:
        v.log_markers(0.5, _markers("vessel"))
        assert v.sent["/tsm/machine"] == 1
        _subscribed(v, client, ["/tsm/machine"])
        # the next sample after the subscription sends the frame-locked machine to it
        t_end = time.monotonic() + 10.0
        while not client.got("/tsm/machine") and time.monotonic() < t_end:
            v.log_pose(0.6, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0])
            time.sleep(0.1)
        assert client.got("/tsm/machine"), "the machine was not sent to the late subscriber"
    finally:
        client.close()
        v.close()


def _listening_addresses(port):
    """The local addresses with a TCP socket listening on ``port`` (Linux /proc/net/tcp and tcp6)."""
    out = []
    for path, size in (("/proc/net/tcp", 8), ("/proc/net/tcp6", 32)):
        if not os.path.exists(path):
            continue
        with open(path) as fh:
            for line in fh.readlines()[1:]:
                local, state = line.split()[1], line.split()[3]
                addr, p = local.split(":")
                if int(p, 16) == port and state == "0A":
                    out.append(addr if size == 32 else ".".join(str(b) for b in bytes.fromhex(addr)[::-1]))
    return out


@pytest.mark.skipif(not os.path.exists("/proc/net/tcp"), reason="reads the listening sockets from /proc")
def test_server_listens_on_localhost_only_by_default():
    v = FoxgloveView(port=0)
    try:
        assert v.host == "127.0.0.1" and v.url == f"ws://127.0.0.1:{v.port}"
        assert _listening_addresses(v.port) == ["127.0.0.1"]
    finally:
        v.close()
    assert _listening_addresses(v.port) == []
    # another address only when named
    w = FoxgloveView(host="0.0.0.0", port=0)
    try:
        assert _listening_addresses(w.port) == ["0.0.0.0"]
    finally:
        w.close()


def test_monitor_cli_foxglove_address(capsys):
    from tsm_monitor import cli

    assert cli.foxglove_address("8765") == ("127.0.0.1", 8765)
    assert cli.foxglove_address("0.0.0.0:9000") == ("0.0.0.0", 9000)
    assert cli.foxglove_address("[::1]:9000") == ("::1", 9000)
    assert cli.build_parser().parse_args([]).foxglove is None
    for arg, words in (
        ("0", ["--foxglove", "'0'", "1..65535"]),
        ("host:", ["--foxglove", "integer"]),
        (":8765", ["--foxglove", "HOST:PORT"]),
        ("x:99999", ["--foxglove", "1..65535"]),
    ):
        with pytest.raises(SystemExit) as exc:
            cli.main(["--foxglove", arg])
        assert exc.value.code == 2, arg
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "Traceback" not in err, err
        assert all(w in err for w in words), (arg, err)
    # a port already taken: one line, exit 2
    v = FoxgloveView(port=0)
    try:
        assert cli.start_foxglove(("127.0.0.1", v.port), 5) is None
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and f"--foxglove 127.0.0.1:{v.port}: cannot listen" in err, err
    finally:
        v.close()


# ----------------------------------------------------------------------------- through the monitor
def test_monitor_feeds_the_view_from_a_sim_node(monkeypatch):
    """The monitor against a sim node in another process: the client gets the clouds, the frames and the
    efficiency the monitor received and computed."""
    rclpy = pytest.importorskip("rclpy")
    from rclpy.executors import SingleThreadedExecutor
    from std_srvs.srv import SetBool

    from tsm_monitor.node import make_monitor

    env = dict(os.environ, PYTHONUNBUFFERED="1", ROS_DOMAIN_ID=str(DOMAIN_ID))
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "tsm_sim.cli",
            "node",
            "--duration",
            "1.5",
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
    try:
        _monitor_feeds_the_view(monkeypatch, proc, rclpy, SingleThreadedExecutor, SetBool, make_monitor)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=30)


def _monitor_feeds_the_view(monkeypatch, proc, rclpy, SingleThreadedExecutor, SetBool, make_monitor):
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=DOMAIN_ID)
    v = FoxgloveView(port=0, levels=5)
    fed = {"particles": {}, "poses": {}}
    log_particles, log_pose = v.log_particles, v.log_pose

    def spy_particles(t, pts):
        fed["particles"][round(t * 1e9)] = len(pts)
        log_particles(t, pts)

    def spy_pose(t, position, quat):
        fed["poses"][round(t * 1e9)] = list(position)
        log_pose(t, position, quat)

    monkeypatch.setattr(v, "log_particles", spy_particles)
    monkeypatch.setattr(v, "log_pose", spy_pose)
    mon = make_monitor(context=ctx, foxglove=v)
    assert mon.views == [v]
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(mon)
    client = Client(v.url)

    def spin_until(pred, timeout, what):
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            ex.spin_once(timeout_sec=0.05)
            if pred():
                return
        pytest.fail(f"timed out after {timeout:g} s waiting for {what}")

    try:
        client.subscribe([tm.TOPIC_PARTICLES, "/tf", tm.TOPIC_EFFICIENCY, "/tsm/machine"])
        pause = mon.create_client(SetBool, tm.SERVICE_PAUSE)
        spin_until(lambda: proc.poll() is not None or pause.service_is_ready(), 180.0, "the sim node")
        assert proc.poll() is None, proc.communicate()[0]
        spin_until(lambda: mon.count_publishers(tm.TOPIC_PARTICLES) > 0, 60.0, "the particle publisher")
        t_settle = time.monotonic() + 1.0
        spin_until(lambda: time.monotonic() > t_settle, 2.0, "")
        fut = pause.call_async(SetBool.Request(data=False))
        spin_until(fut.done, 10.0, "resume")
        spin_until(lambda: proc.poll() is not None, 300.0, "the end of the run")

        def last_efficiency_came():
            return any(json.loads(b)["t"] > 1.5 - 1e-3 for _, b in client.got(tm.TOPIC_EFFICIENCY))

        # the monitor keeps spinning until the run's last efficiency has come through the view
        spin_until(last_efficiency_came, 20.0, "the run's last efficiency")
    finally:
        if proc.poll() is None:
            proc.terminate()
        out = proc.communicate(timeout=30)[0]
        client.close()
        v.close()
        mon.destroy_node()
        ctx.try_shutdown()
    assert proc.returncode == 0, out
    dec = Decoder(client.channels.values())
    # every cloud that came is the one fed at its time, point for point; the last ones hold particles
    clouds = client.got(tm.TOPIC_PARTICLES)
    assert clouds and fed["particles"]
    for t_ns, buf in clouds:
        cloud = dec.decode("foxglove.PointCloud", buf)
        stride = _fixed32(cloud["point_stride"])
        data = cloud["data"][0] if cloud["data"] else b""  # proto3 leaves out an empty field
        assert stride == 24 and len(data) // stride == fed["particles"][t_ns], t_ns
    assert max(fed["particles"].values()) > 0
    for t_ns, buf in client.got("/tf"):
        (tf,) = dec.decode("foxglove.FrameTransforms", buf)["transforms"]
        assert _vec(tf["translation"][0]) == pytest.approx(fed["poses"][t_ns], abs=1e-12)
    assert len(client.got("/tf")) >= 5
    # the efficiency of each message is the tracker's at that time
    by_t = {round(p.t * 1e9): p for p in mon.tracker.points}
    effs = [json.loads(b) for _, b in client.got(tm.TOPIC_EFFICIENCY)]
    assert len(effs) >= 5
    for e in effs:
        p = by_t[round(e["t"] * 1e9)]
        assert e["c"] == pytest.approx(p.c)
    assert effs[-1]["t"] == pytest.approx(1.5, abs=1e-3)
    # the machine from the sim node's markers
    assert client.got("/tsm/machine")


def test_monitor_command_line_serves_the_view():
    """tsm-monitor --foxglove PORT: it prints the URL, serves the channels there on 127.0.0.1, and stops
    cleanly on SIGINT."""
    pytest.importorskip("rclpy")
    import signal
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = dict(os.environ, PYTHONUNBUFFERED="1", ROS_DOMAIN_ID=str(DOMAIN_ID))
    proc = subprocess.Popen(
        [sys.executable, "-m", "tsm_monitor.cli", "--foxglove", str(port)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        line = proc.stdout.readline()
        assert line.startswith(f"foxglove: open ws://127.0.0.1:{port} in Foxglove"), line
        assert _listening_addresses(port) == ["127.0.0.1"] or not os.path.exists("/proc/net/tcp")
        client = Client(f"ws://127.0.0.1:{port}")
        try:
            client.wait(lambda: set(TOPICS) <= set(client.channels), 10.0, "the channels")
        finally:
            client.close()
        proc.send_signal(signal.SIGINT)
        out = proc.communicate(timeout=30)[0]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=30)
    assert proc.returncode == 0, out
    assert "Traceback" not in out, out


def test_a_prefixed_vessel_frame_names_the_transform_too(view):
    """With publish.frame_prefix the markers come in e.g. line1/vessel: the world -> vessel transform the
    view sends takes that name, so Foxglove places the frame-locked machine at the pose."""
    pytest.importorskip("visualization_msgs")
    client = Client(view.url)
    try:
        _subscribed(view, client, ["/tf"])
        dec = Decoder(client.channels.values())
        view.log_markers(0.5, _markers("line1/vessel"))
        view.log_pose(0.5, [0.0, 0.0, 0.1], [0.0, 0.0, 0.0, 1.0])
        client.wait(lambda: len(client.messages.get("/tf", [])) == 1, 10.0, "the transform")
        tfs = dec.decode("foxglove.FrameTransforms", client.got("/tf")[0][1])["transforms"]
        assert [t["child_frame_id"] for t in tfs] == [[b"line1/vessel"]]
        assert [t["parent_frame_id"] for t in tfs] == [[b"world"]]
    finally:
        client.close()


def test_tsm_twin_serves_foxglove_on_localhost(tmp_path):
    """tsm-twin --foxglove PORT: the URL is printed, on 127.0.0.1, and the run finishes as without it."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    scene = os.path.join(os.path.dirname(__file__), "..", "config", "paper_continuous.yaml")
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "tsm_monitor.twin",
            scene,
            "--duration",
            "0.3",
            "--out",
            str(tmp_path / "run"),
            "--foxglove",
            str(port),
        ],
        env=dict(os.environ, ROS_DOMAIN_ID=str(DOMAIN_ID), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST"),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert f"foxglove: open ws://127.0.0.1:{port}" in proc.stdout
    assert (tmp_path / "run" / "summary.json").exists()
