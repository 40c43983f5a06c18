"""rerun logging of the twin: particles, the moving machine, efficiency curves and parameter changes.

Entities (timeline ``sim_time``, simulated seconds):

    /world/particles         Points3D coloured by size class (an AnnotationContext labels the classes
                             with their radii: see :func:`class_labels`)
    /world/pose              the vessel frame's origin and axes (Eq. 6-7): its transform is the pose
    /world/pose/machine/...  the vessel walls, decks, outlets and inlet, from /tsm/machine_markers (in the
                             vessel frame, so they move with the pose)
    /plots/c/{cumulative,window}, /plots/c_i/level_k[/window], /plots/counts/level_k/{sorted,gangue}
    /plots/c/changes         a point on the c curve at each parameter change
    /log/params              one text entry per parameter change (what, from, to, when)

The default blueprint puts the 3D view beside the efficiency plots, the layout an operator tunes with.

Sinks (one ``set_sinks`` call, since each call replaces the sinks before it): an .rrd file
(``FileSink``), a gRPC server remote viewers connect to (``GrpcServerSink``, port ``serve_port``,
default rerun's 9876), and a local viewer spawned (or found) on ``viewer_port`` and fed as a client
(``GrpcSink``); any combination. With both a server and a local viewer on 9876 the viewer moves to 9877.
"""

from __future__ import annotations

import math
import socket

import numpy as np

from tsm_msgs_py.quaternion import quat_rotate

APP_ID = "tsm_twin"
TIMELINE = "sim_time"
SERVE_PORT = 9876  # gRPC port of --serve (rerun's default)
SERVE_HOST = "127.0.0.1"  # address --serve binds (0.0.0.0: every interface)
VIEWER_PORT = 9876  # port of the local viewer of --viewer (rerun's default)
CLASS_COLORS = [
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
    (188, 189, 34),
    (23, 190, 207),
]


def class_labels(levels, radii_mm=None, half_width_mm=None):
    """Labels of the size classes 1..M, with the radii each stands for.

    Class k is the level that should keep a particle (Geometry.target_level, docs/model.md section 4):
    level k >= 2 keeps w_k <= r < w_(k+1), level 1 r < w_2, with the hole half-widths w_2 .. w_M
    (``half_width_mm``, mesh.half_width_mm, level 2 first). ``radii_mm`` (particles.radii_mm, the
    package) adds the package radii that fall into each class; without the half-widths a label says
    only which level keeps the class (which radii those are depends on the holes).

    Returns:
        M strings, e.g. 'class 2: 11 <= r < 13 mm (package 12 mm), kept by level 2'.
    """
    w = [float(x) for x in (half_width_mm or [])]
    if w and len(w) != levels - 1:
        raise ValueError(f"half_width_mm has {len(w)} values; {levels} levels need {levels - 1} (w_2 .. w_M)")
    if w and any(b <= a for a, b in zip(w, w[1:])):
        raise ValueError(f"half_width_mm = {w}: the half-widths must increase from level 2 up")
    cls = np.searchsorted(w, np.asarray(radii_mm or [], dtype=np.float64), side="right") + 1 if w else None
    out = []
    for k in range(1, levels + 1):
        text = f"class {k}"
        if w:
            if k == 1:
                text += f": r < {w[0]:g} mm"
            elif k == levels:
                text += f": r >= {w[-1]:g} mm"
            else:
                text += f": {w[k - 2]:g} <= r < {w[k - 1]:g} mm"
            mine = [f"{float(r):g}" for r, c in zip(radii_mm or [], cls) if c == k]
            if radii_mm:
                text += f" (package {', '.join(mine)} mm)" if mine else " (none in the package)"
        out.append(text + f", kept by level {k}")
    return out


def blueprint():
    """The default layout: 3D view left, c / c_i / counts plots and the change log right."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(name="machine", origin="/world"),
            rrb.Vertical(
                rrb.TimeSeriesView(name="efficiency c [%]", origin="/plots/c"),
                rrb.TimeSeriesView(name="c_i per level [%]", origin="/plots/c_i"),
                rrb.TimeSeriesView(name="sorted / gangue per level", origin="/plots/counts"),
                rrb.TextLogView(name="parameter changes", origin="/log"),
                row_shares=[3, 3, 3, 1],
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


class RerunLog:
    """One rerun recording with its sinks.

    Args:
        rrd: path of an .rrd file to write, or None.
        viewer: spawn (or connect to) a local viewer on ``viewer_port``.
        serve: host a gRPC server on ``serve_host``:``serve_port`` for remote viewers (its URL is in
            ``self.url``); serve_host 127.0.0.1 by default (this host only), 0.0.0.0 for every interface.
        levels: number of levels M (the class labels).
        radii_mm, half_width_mm: the package radii and the hole half-widths w_2 .. w_M [mm], for the
            class labels (:func:`class_labels`); :meth:`set_classes` changes them later.
        serve_port, viewer_port: ports [1, 65535]; viewer_port None = VIEWER_PORT, or the next one
            when the server has it.
    Raises:
        ValueError: a port out of range, or both on one port.
    """

    def __init__(
        self,
        rrd=None,
        viewer=False,
        serve=False,
        levels=5,
        radii_mm=None,
        half_width_mm=None,
        serve_port=SERVE_PORT,
        viewer_port=None,
        serve_host=SERVE_HOST,
    ):
        import rerun as rr

        self.rr = rr
        self.levels = levels
        if viewer_port is None:
            viewer_port = VIEWER_PORT + 1 if serve and serve_port == VIEWER_PORT else VIEWER_PORT
        for name, port in (("serve_port", serve_port), ("viewer_port", viewer_port)):
            if not (isinstance(port, int) and 1 <= port <= 65535):
                raise ValueError(f"{name} = {port!r}: a TCP port 1..65535 is required")
        if serve and viewer and serve_port == viewer_port:
            raise ValueError(f"serve_port = viewer_port = {serve_port}: the server and the local viewer need two ports")
        self.rec = rr.RecordingStream(APP_ID)
        sinks = []
        self.url = None
        if rrd:
            sinks.append(rr.FileSink(str(rrd)))
        if serve:
            # localhost unless another address is named: the stream is not authenticated
            server = rr.GrpcServerSink(bind_ip=serve_host, port=serve_port)
            sinks.append(server)
            self.url = server.uri.replace("0.0.0.0", socket.gethostname())
        if viewer:
            rr.spawn(port=viewer_port, connect=False, hide_welcome_screen=True)
            sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{viewer_port}/proxy"))
        self.sink_kinds = [type(x).__name__ for x in sinks]
        if sinks:
            self.rec.set_sinks(*sinks, default_blueprint=blueprint())
        self._last_c = 0.0
        self._static(levels)
        self.set_classes(radii_mm, half_width_mm)

    def set_classes(self, radii_mm=None, half_width_mm=None, levels=None):
        """(Re)label the size classes with their radii (:func:`class_labels`); static, so the latest
        labels hold for the whole recording. ``levels``: the machine's M, when it differs from the one
        given at the start (the plots' styles are then logged for the new levels too).

        Raises:
            ValueError: half-widths that do not fit the levels (nothing changes).
        """
        rr = self.rr
        levels = self.levels if levels is None else int(levels)
        labels = class_labels(levels, radii_mm, half_width_mm)
        if levels != self.levels:
            self.levels = levels
            self._static(levels)
        self.labels = labels
        infos = [
            rr.AnnotationInfo(id=k, label=txt, color=CLASS_COLORS[(k - 1) % len(CLASS_COLORS)])
            for k, txt in enumerate(labels, start=1)
        ]
        self._classes = rr.AnnotationContext(infos)
        self.rec.log("/world", self._classes, static=True)

    def _static(self, levels):
        rr = self.rr
        self.rec.log("/world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        for k in range(1, levels + 1):
            col = CLASS_COLORS[(k - 1) % len(CLASS_COLORS)]
            self.rec.log(f"/plots/c_i/level_{k}", rr.SeriesLines(colors=[col], names=[f"c_{k}"]), static=True)
            self.rec.log(f"/plots/counts/level_{k}/sorted", rr.SeriesLines(colors=[col], names=[f"s_{k}"]), static=True)
            self.rec.log(
                f"/plots/counts/level_{k}/gangue",
                rr.SeriesLines(colors=[tuple(c // 2 for c in col)], names=[f"g_{k}"]),
                static=True,
            )
        self.rec.log("/plots/c/cumulative", rr.SeriesLines(colors=[(20, 20, 20)], names=["c cumulative"]), static=True)
        self.rec.log("/plots/c/window", rr.SeriesLines(colors=[(200, 60, 60)], names=["c window"]), static=True)
        self.rec.log(
            "/plots/c/changes",
            rr.SeriesPoints(colors=[(0, 90, 255)], names=["parameter change"], marker_sizes=[6.0]),
            static=True,
        )

    def _time(self, t):
        self.rec.set_time(TIMELINE, duration=float(t))

    # ------------------------------------------------------------------ data
    def log_efficiency(self, point, counts):
        """An EfficiencyPoint (tsm_monitor.efficiency) and its (M, 4) counts table."""
        rr = self.rr
        self._time(point.t)
        self.rec.log("/plots/c/cumulative", rr.Scalars(point.c))
        # while the window is not known (NaN) an empty row: a gap in the plot, not a NaN point
        self.rec.log("/plots/c/window", rr.Scalars([] if math.isnan(point.c_window) else point.c_window))
        self._last_c = point.c
        for k in range(len(counts)):
            if not math.isnan(point.c_i[k]):
                self.rec.log(f"/plots/c_i/level_{k + 1}", rr.Scalars(point.c_i[k]))
            self.rec.log(f"/plots/counts/level_{k + 1}/sorted", rr.Scalars(float(counts[k, 0])))
            self.rec.log(f"/plots/counts/level_{k + 1}/gangue", rr.Scalars(float(counts[k, 1])))

    def log_particles(self, t, pts):
        """A PARTICLE_DTYPE array (tsm_msgs_py.convert.cloud_to_particles) at time t [s]."""
        self._time(t)
        pos = np.stack([pts["x"], pts["y"], pts["z"]], axis=1)
        self.rec.log(
            "/world/particles",
            self.rr.Points3D(pos, radii=pts["radius"], class_ids=pts["size_class"].astype(np.uint16)),
        )

    def log_pose(self, t, position, quat_xyzw):
        """The vessel frame (Eq. 6-7) at time t [s]."""
        self._time(t)
        self.rec.log(
            "/world/pose",
            self.rr.Transform3D(translation=position, quaternion=self.rr.Quaternion(xyzw=quat_xyzw)),
            self.rr.TransformAxes3D(0.3),
        )

    def log_markers(self, t, marker_array):
        """The machine from a visualization_msgs/MarkerArray: rings, discs, outlet boxes.

        Markers in the vessel frame (the sim node's, frame-locked, sent once) go under /world/pose, whose
        transform is the vessel pose, so the machine moves with it; markers in world (recordings of
        earlier versions) go under /world/machine as they are."""
        self._time(t)
        frame = marker_array.markers[0].header.frame_id if marker_array.markers else ""
        root = "/world/pose/machine" if frame.endswith("vessel") else "/world/machine"
        strips, outlets_c, outlets_h, outlets_q = [], [], [], []
        for m in marker_array.markers:
            q = (m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z, m.pose.orientation.w)
            c = np.array([m.pose.position.x, m.pose.position.y, m.pose.position.z])
            if m.ns in ("wall", "deck", "floor"):
                r = 0.5 * m.scale.x
                dz = [-0.5 * m.scale.z, 0.5 * m.scale.z] if m.ns == "wall" else [0.0]
                for z in dz:
                    strips.append(_ring_world(c, q, r, z))
            elif m.ns == "outlet":
                outlets_c.append(c)
                outlets_h.append([0.5 * m.scale.x, 0.5 * m.scale.y, 0.5 * m.scale.z])
                outlets_q.append(self.rr.Quaternion(xyzw=q))
            elif m.ns == "inlet":
                pts = np.array([[p.x, p.y, p.z] for p in m.points])
                strips.append(quat_rotate(q, pts) + c)
        self.rec.log(f"{root}/rings", self.rr.LineStrips3D(strips, radii=0.002, colors=[(90, 110, 140)]))
        if outlets_c:
            self.rec.log(
                f"{root}/outlets",
                self.rr.Boxes3D(
                    centers=outlets_c, half_sizes=outlets_h, quaternions=outlets_q, colors=[(255, 140, 25)]
                ),
            )

    def log_change(self, t, name, old, new):
        """A parameter change: a text entry and a point on the c curve."""
        rr = self.rr
        self._time(t)
        self.rec.log("/log/params", rr.TextLog(f"t = {t:.3f} s: {name} {old!r} -> {new!r}", level="INFO"))
        self.rec.log("/plots/c/changes", rr.Scalars(self._last_c))

    def close(self):
        # the labels once more, last: a relabel logged within one batch of the first labels was seen to be
        # dropped from the .rrd, which then kept the labels without radii
        self.rec.log("/world", self._classes, static=True)
        self.rec.flush()
        self.rec.disconnect()


def _ring_world(centre, q, radius, z, n=48):
    th = np.linspace(0.0, 2 * math.pi, n + 1)
    local = np.stack([radius * np.cos(th), radius * np.sin(th), np.full_like(th, z)], axis=1)
    return quat_rotate(q, local) + centre
