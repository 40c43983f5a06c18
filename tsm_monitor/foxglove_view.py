"""A live Foxglove view of the twin: a Foxglove WebSocket server (foxglove-sdk), no ROS install needed.

Open it in Foxglove (app or desktop): *Open connection* -> *Foxglove WebSocket* ->
``ws://127.0.0.1:8765`` (:attr:`FoxgloveView.url`; :attr:`FoxgloveView.app_url` is a link that does it).
The server binds to 127.0.0.1 unless another address is named.

Channels (every stamp and log time is simulated time; the server broadcasts it as its time):

    /tsm/particles          foxglove.PointCloud in ``world``: x, y, z, radius (float32), red, green,
                            blue, alpha (uint8, the colour of the size class), level, size_class, state
                            (uint8); one point per particle
    /tsm/machine            foxglove.SceneUpdate: the vessel walls, floor, decks, outlets and inlet. When
                            the markers come in the vessel frame they are sent frame-locked in it, again
                            only when the geometry changes (and to clients that subscribe later); when
                            they come placed in ``world`` (they move with the pose), as they come.
    /tf                     foxglove.FrameTransforms: ``world`` -> ``vessel`` from /tsm/machine_pose
    /tsm/efficiency         JSON: t, c, c_window, c_i, c_i_window (percent, null where a level has no data),
                            sorted, gangue (per level, level 1 first); plot ``/tsm/efficiency.c`` or
                            ``/tsm/efficiency.c_i[0]`` in a Plot panel
    /tsm/size_classes       JSON: the size classes, their labels (tsm_monitor.rerun_log.class_labels) and
                            colours
    /tsm/parameter_changes  foxglove.Log: one entry per parameter change (what, from, to, when)

:class:`FoxgloveView` has the methods of :class:`tsm_monitor.rerun_log.RerunLog` that the monitor calls,
so the monitor feeds both the same way.
"""

from __future__ import annotations

import math
import socket
import threading
import time

import foxglove
import numpy as np
from foxglove import channels as ch
from foxglove import messages as m
from foxglove.websocket import Capability, ServerListener

from tsm_msgs_py import contract as tm

from .rerun_log import CLASS_COLORS, class_labels

HOST = "127.0.0.1"  # only this host, unless another address is named
PORT = 8765  # Foxglove's default WebSocket port
SERVER_NAME = "tsm_twin"
RESEND_S = 2.0  # the frame-locked machine and the class labels are sent again this often [s wall]

# the PointCloud layout: PARTICLE_DTYPE's fields and the colour of each point's size class
CLOUD_DTYPE = np.dtype(
    {
        "names": ["x", "y", "z", "radius", "red", "green", "blue", "alpha", "level", "size_class", "state"],
        "formats": ["<f4", "<f4", "<f4", "<f4", "u1", "u1", "u1", "u1", "u1", "u1", "u1"],
        "offsets": [0, 4, 8, 12, 16, 17, 18, 19, 20, 21, 22],
        "itemsize": 24,
    }
)
_PALETTE = np.array([(*c, 255) for c in CLASS_COLORS], dtype=np.uint8)

EFFICIENCY_SCHEMA = {
    "title": "tsm efficiency",
    "type": "object",
    "properties": {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
        "t": {"type": "number", "description": "simulated time [s]"},
        "c": {"type": ["number", "null"], "description": "efficiency c, cumulative [%]"},
        "c_window": {"type": ["number", "null"], "description": "efficiency c over the window [%]"},
        "c_i": {
            "type": "array",
            "items": {"type": ["number", "null"]},
            "description": "c_i per level, level 1 first, cumulative [%]",
        },
        "c_i_window": {
            "type": "array",
            "items": {"type": ["number", "null"]},
            "description": "c_i per level over the window [%]",
        },
        "sorted": {"type": "array", "items": {"type": "integer"}},
        "gangue": {"type": "array", "items": {"type": "integer"}},
    },
}
CLASSES_SCHEMA = {
    "title": "tsm size classes",
    "type": "object",
    "properties": {
        "classes": {
            "type": "array",
            "items": {
                "type": "object",
                "properties": {
                    "size_class": {"type": "integer"},
                    "label": {"type": "string"},
                    "color": {"type": "array", "items": {"type": "integer"}},
                },
            },
        }
    },
}

# visualization_msgs/Marker types
_CUBE, _SPHERE, _CYLINDER, _LINE_STRIP = 1, 2, 3, 4


def _ns(t):
    return max(round(float(t) * 1e9), 0)


def _finite(v):
    v = float(v)
    return v if math.isfinite(v) else None


class _Listener(ServerListener):
    """Notes subscriptions, so that what is sent once (the machine, the labels) reaches late clients."""

    def __init__(self):
        self.topics = set()
        self.lock = threading.Lock()

    def on_subscribe(self, client, channel):
        with self.lock:
            self.topics.add(channel.topic)

    def take(self):
        with self.lock:
            out, self.topics = self.topics, set()
        return out


def _port_free(host, port):
    """Whether a TCP listener could bind (host, port) now (no socket listens there)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((host, port))
        except OSError:
            return False
    return True


class FoxgloveView:
    """A Foxglove WebSocket server fed with the twin's particles, machine, frames and efficiency.

    Args:
        host, port: where the server listens (port 0: a free one; :attr:`port` says which).
        levels: number of levels M (the class labels until :meth:`set_classes` says more).
        radii_mm, half_width_mm: the package radii and the hole half-widths w_2 .. w_M [mm], for the
            class labels (:func:`tsm_monitor.rerun_log.class_labels`).
        world_frame, vessel_frame: the frame names of the transform world -> vessel.
        name: the server's name, shown by Foxglove.
    Raises:
        ValueError: a port out of range; RuntimeError: the server cannot listen there.
    """

    def __init__(
        self,
        host=HOST,
        port=PORT,
        levels=5,
        radii_mm=None,
        half_width_mm=None,
        world_frame=tm.FRAME_WORLD,
        vessel_frame=tm.FRAME_VESSEL,
        name=SERVER_NAME,
    ):
        if not (isinstance(port, int) and 0 <= port <= 65535):
            raise ValueError(f"port = {port!r}: a TCP port 1..65535 is required (0: a free one)")
        self.levels = int(levels)
        self.world_frame, self.vessel_frame = world_frame, vessel_frame
        self.context = foxglove.Context()
        self._listener = _Listener()
        self.server = foxglove.start_server(
            name=name,
            host=host,
            port=port,
            context=self.context,
            capabilities=[Capability.Time],
            server_listener=self._listener,
        )
        self.host, self.port = host, self.server.port
        self.url = f"ws://{host}:{self.port}"
        self.app_url = self.server.app_url()
        ctx = self.context
        self.ch_particles = ch.PointCloudChannel(tm.TOPIC_PARTICLES, context=ctx)
        self.ch_machine = ch.SceneUpdateChannel("/tsm/machine", context=ctx)
        self.ch_tf = ch.FrameTransformsChannel("/tf", context=ctx)
        self.ch_efficiency = foxglove.Channel(tm.TOPIC_EFFICIENCY, schema=EFFICIENCY_SCHEMA, context=ctx)
        self.ch_classes = foxglove.Channel("/tsm/size_classes", schema=CLASSES_SCHEMA, context=ctx)
        self.ch_changes = ch.LogChannel("/tsm/parameter_changes", context=ctx)
        self.channels = {
            c.topic(): c
            for c in (
                self.ch_particles,
                self.ch_machine,
                self.ch_tf,
                self.ch_efficiency,
                self.ch_classes,
                self.ch_changes,
            )
        }
        self.sent = {}  # topic -> messages logged
        self._t = 0.0  # the latest simulated time [s]
        self._machine = None  # (key, SceneUpdate, frame-locked) of the machine last sent
        self._resent = time.monotonic()
        self.set_classes(radii_mm, half_width_mm)

    # ------------------------------------------------------------------ plumbing
    def _log(self, channel, msg, t):
        channel.log(msg, log_time=_ns(t))
        self.sent[channel.topic()] = self.sent.get(channel.topic(), 0) + 1

    def _clock(self, t):
        """Simulated time t [s] is now: the server's time for its clients; what is due is sent again."""
        self._t = float(t)
        self.server.broadcast_time(_ns(t))
        late = self._listener.take()
        due = time.monotonic() - self._resent > RESEND_S
        if due or "/tsm/size_classes" in late:
            self._log(self.ch_classes, self._classes_msg, t)
        if self._machine is not None and self._machine[2] and (due or "/tsm/machine" in late):
            self._log(self.ch_machine, self._machine[1], t)
        if due:
            self._resent = time.monotonic()

    def _stamp(self, t):
        return m.Timestamp.from_epoch_secs(max(float(t), 0.0))

    # ------------------------------------------------------------------ the RerunLog methods
    def set_classes(self, radii_mm=None, half_width_mm=None, levels=None):
        """(Re)label the size classes (:func:`tsm_monitor.rerun_log.class_labels`).

        Raises:
            ValueError: half-widths that do not fit the levels (nothing changes).
        """
        levels = self.levels if levels is None else int(levels)
        labels = class_labels(levels, radii_mm, half_width_mm)
        self.levels, self.labels = levels, labels
        self._classes_msg = {
            "classes": [
                {"size_class": k, "label": txt, "color": list(CLASS_COLORS[(k - 1) % len(CLASS_COLORS)])}
                for k, txt in enumerate(labels, start=1)
            ]
        }
        self._log(self.ch_classes, self._classes_msg, self._t)

    def log_efficiency(self, point, counts):
        """An EfficiencyPoint (tsm_monitor.efficiency) and its (M, >= 2) counts table."""
        ts = self._stamp(point.t)
        msg = {
            "timestamp": {"sec": ts.sec, "nsec": ts.nsec},
            "t": float(point.t),
            "c": _finite(point.c),
            "c_window": _finite(point.c_window),
            "c_i": [_finite(v) for v in point.c_i],
            "c_i_window": [_finite(v) for v in point.c_i_window],
            "sorted": [int(v) for v in counts[:, tm.COUNT_SORTED]],
            "gangue": [int(v) for v in counts[:, tm.COUNT_GANGUE]],
        }
        self._clock(point.t)
        self._log(self.ch_efficiency, msg, point.t)

    def log_particles(self, t, pts):
        """A PARTICLE_DTYPE array (tsm_msgs_py.convert.cloud_to_particles) at time t [s], in world."""
        out = np.zeros(len(pts), dtype=CLOUD_DTYPE)
        for name in ("x", "y", "z", "radius", "level", "size_class", "state"):
            out[name] = pts[name]
        rgba = _PALETTE[(np.asarray(pts["size_class"], dtype=np.int64) - 1) % len(_PALETTE)]
        for j, name in enumerate(("red", "green", "blue", "alpha")):
            out[name] = rgba[:, j]
        types = {"<f4": m.PackedElementFieldNumericType.Float32, "|u1": m.PackedElementFieldNumericType.Uint8}
        fields = [
            m.PackedElementField(
                name=name, offset=int(CLOUD_DTYPE.fields[name][1]), type=types[CLOUD_DTYPE.fields[name][0].str]
            )
            for name in CLOUD_DTYPE.names
        ]
        cloud = m.PointCloud(
            timestamp=self._stamp(t),
            frame_id=self.world_frame,
            pose=_identity(m),
            point_stride=CLOUD_DTYPE.itemsize,
            fields=fields,
            data=out.tobytes(),
        )
        self._clock(t)
        self._log(self.ch_particles, cloud, t)

    def log_pose(self, t, position, quat_xyzw):
        """The vessel frame (Eq. 6-7) at time t [s]: the transform world -> vessel."""
        p = [float(v) for v in position]
        q = [float(v) for v in quat_xyzw]
        tf = m.FrameTransform(
            timestamp=self._stamp(t),
            parent_frame_id=self.world_frame,
            child_frame_id=self.vessel_frame,
            translation=m.Vector3(x=p[0], y=p[1], z=p[2]),
            rotation=m.Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]),
        )
        self._clock(t)
        self._log(self.ch_tf, m.FrameTransforms(transforms=[tf]), t)

    def log_markers(self, t, marker_array):
        """The machine from a visualization_msgs/MarkerArray (rings, discs, outlet boxes, the inlet).

        Markers in the vessel frame (any frame but world) go out frame-locked, again only when the
        geometry changes; markers placed in world go out as they come.
        """
        frame = marker_array.markers[0].header.frame_id if marker_array.markers else self.world_frame
        locked = frame != self.world_frame
        if locked:
            self.vessel_frame = frame  # the twin's own name for it (publish.frame_prefix + vessel)
        key = _geometry_key(marker_array)
        self._clock(t)
        if locked and self._machine is not None and self._machine[0] == key:
            return
        update = self._scene(t, marker_array, frame, locked)
        self._machine = (key, update, locked)
        self._log(self.ch_machine, update, t)

    def log_change(self, t, name, old, new):
        """A parameter change: one Log entry."""
        self._clock(t)
        self._log(
            self.ch_changes,
            m.Log(
                timestamp=self._stamp(t),
                level=m.LogLevel.Info,
                name="tsm_monitor",
                message=f"t = {t:.3f} s: {name} {old!r} -> {new!r}",
            ),
            t,
        )

    def close(self, timeout=2.0):
        """Stop the server (clients are disconnected). The server's thread closes its listening socket a
        moment after stop(); this waits (up to ``timeout`` seconds) until the port is free again, so that
        a new view can take the same port at once."""
        for c in self.channels.values():
            c.close()
        self.server.stop()
        t_end = time.monotonic() + timeout
        while not _port_free(self.host, self.port) and time.monotonic() < t_end:
            time.sleep(0.01)

    # ------------------------------------------------------------------ the machine
    def _scene(self, t, marker_array, frame, locked):
        """SceneUpdate: one entity per marker namespace (wall, floor, deck, outlet, inlet)."""
        groups = {}
        for mk in marker_array.markers:
            g = groups.setdefault(mk.ns, {"cubes": [], "spheres": [], "cylinders": [], "lines": []})
            pose = _pose(m, mk.pose)
            size = m.Vector3(x=float(mk.scale.x), y=float(mk.scale.y), z=float(mk.scale.z))
            color = m.Color(r=float(mk.color.r), g=float(mk.color.g), b=float(mk.color.b), a=float(mk.color.a))
            if mk.type == _CYLINDER:
                g["cylinders"].append(
                    m.CylinderPrimitive(pose=pose, size=size, bottom_scale=1.0, top_scale=1.0, color=color)
                )
            elif mk.type == _CUBE:
                g["cubes"].append(m.CubePrimitive(pose=pose, size=size, color=color))
            elif mk.type == _SPHERE:
                g["spheres"].append(m.SpherePrimitive(pose=pose, size=size, color=color))
            elif mk.type == _LINE_STRIP:
                g["lines"].append(
                    m.LinePrimitive(
                        type=m.LinePrimitiveLineType.LineStrip,
                        pose=pose,
                        thickness=float(mk.scale.x),
                        color=color,
                        points=[m.Point3(x=float(p.x), y=float(p.y), z=float(p.z)) for p in mk.points],
                    )
                )
        stamp = self._stamp(t)
        entities = [
            m.SceneEntity(timestamp=stamp, frame_id=frame, id=f"machine/{ns}", frame_locked=locked, **prims)
            for ns, prims in groups.items()
        ]
        return m.SceneUpdate(entities=entities)


def _identity(m):
    return m.Pose(position=m.Vector3(x=0.0, y=0.0, z=0.0), orientation=m.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))


def _pose(m, p):
    return m.Pose(
        position=m.Vector3(x=float(p.position.x), y=float(p.position.y), z=float(p.position.z)),
        orientation=m.Quaternion(
            x=float(p.orientation.x), y=float(p.orientation.y), z=float(p.orientation.z), w=float(p.orientation.w)
        ),
    )


def _geometry_key(marker_array):
    """What the machine looks like (frame, shapes, poses to 1 um, sizes, colours), to send it only on change."""

    def r(v):
        return round(float(v), 6)

    out = []
    for mk in marker_array.markers:
        p, o, s, c = mk.pose.position, mk.pose.orientation, mk.scale, mk.color
        out.append(
            (
                mk.header.frame_id,
                mk.ns,
                mk.id,
                mk.type,
                r(p.x),
                r(p.y),
                r(p.z),
                r(o.x),
                r(o.y),
                r(o.z),
                r(o.w),
                r(s.x),
                r(s.y),
                r(s.z),
                r(c.r),
                r(c.g),
                r(c.b),
                r(c.a),
                tuple((r(q.x), r(q.y), r(q.z)) for q in mk.points),
            )
        )
    return tuple(out)
