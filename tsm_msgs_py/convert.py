"""numpy <-> message converters of the contract (tsm_msgs_py.contract), used by node, monitor,
recorder and tests alike. Needs the ROS 2 message packages (imported here); the simulator core does
not import this module.

Time: simulated seconds (float) <-> builtin_interfaces/Time (sec, nanosec with 0 <= nanosec < 1e9).
Pose: the vessel frame K_l in world (paper Eq. 6-7): position of its origin [m] and orientation as a
unit quaternion (x, y, z, w).
"""

from __future__ import annotations

import array
import math
from typing import NamedTuple

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point, PoseStamped, Quaternion
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import ColorRGBA, Float64MultiArray, MultiArrayDimension, UInt32MultiArray
from visualization_msgs.msg import Marker, MarkerArray

from .contract import (
    COUNT_COLUMNS,
    COUNT_COLUMNS_V1,
    COUNT_DIM_LABELS,
    FRAME_VESSEL,
    FRAME_WORLD,
    PARTICLE_DTYPE,
    POINTFIELD_TO_NUMPY,
    efficiency_dim_labels,
    pack_particles,
    particle_fields,
    split_sec,
)
from .quaternion import quat_multiply, quat_rotate


# ---------------------------------------------------------------------------- time
def stamp(sec: float) -> Time:
    """Simulated seconds -> builtin_interfaces/Time (nanosecond rounding, nanosec in [0, 1e9))."""
    s, ns = split_sec(sec)
    return Time(sec=s, nanosec=ns)


def to_sec(t) -> float:
    """builtin_interfaces/Time -> seconds (float)."""
    return t.sec + t.nanosec * 1e-9


def clock_msg(stamp_sec: float) -> Clock:
    """rosgraph_msgs/Clock for the simulated time [s]."""
    return Clock(clock=stamp(stamp_sec))


# ---------------------------------------------------------------------------- particles
def particles_to_cloud(stamp_sec, xyz, radius, level, size_class, state, frame_id=FRAME_WORLD) -> PointCloud2:
    """Particles -> sensor_msgs/PointCloud2 in the PARTICLE_DTYPE layout.

    Args:
        stamp_sec: simulated time [s]. xyz: (N, 3) positions [m] in frame_id. radius: (N,) [m].
        level: (N,) 1-based level. size_class: (N,) 1-based target level. state: (N,) STATE_*.
    Returns:
        PointCloud2 with height 1, width N, little endian, is_dense True.
    """
    pts = pack_particles(xyz, radius, level, size_class, state)
    return structured_to_cloud(stamp_sec, pts, frame_id)


def structured_to_cloud(stamp_sec, pts: np.ndarray, frame_id=FRAME_WORLD) -> PointCloud2:
    """A PARTICLE_DTYPE array (N,) -> PointCloud2 (one copy into the message buffer)."""
    pts = np.ascontiguousarray(pts, dtype=PARTICLE_DTYPE)
    msg = PointCloud2()
    msg.header.stamp = stamp(stamp_sec)
    msg.header.frame_id = frame_id
    msg.height = 1
    msg.width = int(pts.shape[0])
    msg.fields = [PointField(name=n, offset=o, datatype=d, count=c) for n, o, d, c in particle_fields()]
    msg.is_bigendian = False
    msg.point_step = PARTICLE_DTYPE.itemsize
    msg.row_step = msg.point_step * msg.width
    msg.data = array.array("B", pts.tobytes())
    msg.is_dense = True
    return msg


def cloud_dtype(msg) -> np.dtype:
    """numpy dtype of one point of a PointCloud2 as its fields describe it (itemsize = point_step)."""
    names, formats, offsets = [], [], []
    order = ">" if msg.is_bigendian else "<"
    for f in msg.fields:
        base = np.dtype(POINTFIELD_TO_NUMPY[f.datatype]).newbyteorder(order)
        names.append(f.name)
        formats.append(base if f.count <= 1 else (base, (f.count,)))
        offsets.append(f.offset)
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": msg.point_step})


def cloud_to_particles(msg) -> np.ndarray:
    """PointCloud2 -> structured array (N,) of PARTICLE_DTYPE.

    Zero copy (a view of msg.data: writing to it changes the message) when the cloud has exactly the contract
    layout, unpadded rows and little-endian data; otherwise the fields are copied by name and missing ones are zero.
    """
    n = msg.width * msg.height
    buf = msg.data  # array.array('B') from rclpy, or bytes; both expose the buffer protocol
    src_dt = cloud_dtype(msg)
    if msg.row_step == msg.width * msg.point_step or msg.height <= 1:
        src = np.frombuffer(buf, dtype=src_dt, count=n)
    else:  # padded rows: gather each row
        raw = np.frombuffer(buf, dtype=np.uint8).reshape(msg.height, msg.row_step)
        src = np.ascontiguousarray(raw[:, : msg.width * msg.point_step]).view(src_dt).reshape(-1)
    if src_dt == PARTICLE_DTYPE:
        return src
    out = np.zeros(n, dtype=PARTICLE_DTYPE)
    for name in PARTICLE_DTYPE.names:
        if name in src_dt.names:
            out[name] = src[name]
    return out


# ---------------------------------------------------------------------------- multi arrays
def _dims(labels, shape):
    dims, stride = [], int(np.prod(shape))
    for label, size in zip(labels, shape):
        dims.append(MultiArrayDimension(label=label, size=int(size), stride=int(stride)))
        stride = stride // size if size else 0
    return dims


def _table(msg, dtype, ncols_default, what):
    data = np.frombuffer(msg.data, dtype=dtype) if len(msg.data) else np.zeros(0, dtype=dtype)
    data = data[msg.layout.data_offset :]  # offset in elements, as MultiArrayLayout's formula uses it
    dims = msg.layout.dim
    if len(dims) >= 2:
        rows, cols = dims[0].size, dims[1].size
    else:
        cols = ncols_default
        rows = data.size // cols if cols else 0
    if data.size < rows * cols:
        raise ValueError(
            f"{what}: the layout describes {rows} x {cols} values after data_offset "
            f"{msg.layout.data_offset} but the message holds {data.size}"
        )
    return data[: rows * cols].reshape(rows, cols)


def counts_to_msg(counts, stamp_sec=None) -> UInt32MultiArray:
    """(M, 6) counts (columns COUNT_COLUMNS, level 1 first) -> std_msgs/UInt32MultiArray.

    The dims are labelled COUNT_DIM_LABELS ('level (1 first)' and the column names), so a plain
    ``ros2 topic echo`` says what the rows and the columns are.

    Args:
        counts: the table. stamp_sec: simulated time [s] of the counts, or None. The type has no header,
            so the time travels in the layout's padding: data_offset = 2 and data[0:2] = (sec, nanosec);
            any reader that follows MultiArrayLayout skips it (see :func:`counts_stamp`).
    """
    a = np.ascontiguousarray(counts)
    if a.ndim != 2 or a.shape[1] != len(COUNT_COLUMNS):
        raise ValueError(f"counts must be (M, {len(COUNT_COLUMNS)}), got {a.shape}")
    if a.size and a.min() < 0:
        raise ValueError("counts must be non-negative")
    msg = UInt32MultiArray()
    msg.layout.dim = _dims(COUNT_DIM_LABELS, a.shape)
    pad = np.zeros(0, dtype=np.uint32) if stamp_sec is None else np.array(split_sec(stamp_sec), dtype=np.uint32)
    msg.layout.data_offset = int(pad.size)
    msg.data = array.array("I", np.concatenate([pad, a.astype(np.uint32).ravel()]).tobytes())
    return msg


def msg_to_counts(msg) -> np.ndarray:
    """std_msgs/UInt32MultiArray -> (M, 6) or, from recordings made before the present_sorted and
    present_gangue columns, (M, 4) uint32 array (a copy); ValueError if it is not such a table.

    The layout's sizes are read, not its labels (recordings made before the labels named the columns
    decode the same).
    """
    t = _table(msg, np.uint32, len(COUNT_COLUMNS), "level_counts")
    if t.shape[1] not in (len(COUNT_COLUMNS), len(COUNT_COLUMNS_V1)):
        raise ValueError(
            f"level_counts must have {len(COUNT_COLUMNS)} columns ({','.join(COUNT_COLUMNS)}) or "
            f"the older {len(COUNT_COLUMNS_V1)}, the layout gives {t.shape[1]}"
        )
    return t.copy()


def counts_stamp(msg):
    """Simulated time [s] carried in a level_counts message's padding, None if it has none."""
    if msg.layout.data_offset < 2:
        return None
    return float(msg.data[0]) + float(msg.data[1]) * 1e-9


def efficiency_to_msg(c_cum, ci_cum, c_win, ci_win, stamp_sec=None) -> Float64MultiArray:
    """Efficiencies -> std_msgs/Float64MultiArray, rows (cumulative, window) x columns (c, c_1 .. c_M).

    The dims are labelled ``efficiency_dim_labels(M)`` ('cumulative,window', 'c,c_1,...,c_M').

    Args:
        c_cum, c_win: overall efficiency c (paper Eq. 24); ci_cum, ci_win: per-level c_i (M,) (Eq. 23).
        Values are not rescaled; NaN is allowed where a level has no data.
        stamp_sec: simulated time [s], or None; carried as padding (data_offset = 1, data[0] = t).
    """
    ci_cum = np.asarray(ci_cum, dtype=np.float64).reshape(-1)
    ci_win = np.asarray(ci_win, dtype=np.float64).reshape(-1)
    if ci_cum.shape != ci_win.shape:
        raise ValueError("c_i cumulative and windowed must have the same length")
    table = np.empty((2, ci_cum.size + 1))
    table[0, 0], table[0, 1:] = c_cum, ci_cum
    table[1, 0], table[1, 1:] = c_win, ci_win
    msg = Float64MultiArray()
    msg.layout.dim = _dims(efficiency_dim_labels(ci_cum.size), table.shape)
    pad = np.zeros(0) if stamp_sec is None else np.array([float(stamp_sec)])
    msg.layout.data_offset = int(pad.size)
    msg.data = array.array("d", np.concatenate([pad, table.ravel()]).tobytes())
    return msg


def efficiency_stamp(msg):
    """Simulated time [s] carried in an efficiency message's padding, None if it has none."""
    return float(msg.data[0]) if msg.layout.data_offset >= 1 else None


def msg_to_efficiency(msg) -> dict:
    """std_msgs/Float64MultiArray -> dict(c, c_i, c_window, c_i_window, table (2, M+1))."""
    t = _table(msg, np.float64, 0, "efficiency").copy()
    if t.shape[0] != 2 or t.shape[1] < 1:
        raise ValueError(f"efficiency table must be (2, M+1), got {t.shape}")
    return dict(c=float(t[0, 0]), c_i=t[0, 1:], c_window=float(t[1, 0]), c_i_window=t[1, 1:], table=t)


# ---------------------------------------------------------------------------- pose
class PoseData(NamedTuple):
    stamp_sec: float
    position: np.ndarray  # (3,) [m]
    quat_xyzw: np.ndarray  # (4,)
    frame_id: str


def pose_to_msg(stamp_sec, position, quat_xyzw, frame_id=FRAME_WORLD) -> PoseStamped:
    """Vessel-frame origin [m] and orientation quaternion (x, y, z, w) -> geometry_msgs/PoseStamped."""
    p = np.asarray(position, dtype=np.float64).reshape(3)
    q = np.asarray(quat_xyzw, dtype=np.float64).reshape(4)
    msg = PoseStamped()
    msg.header.stamp = stamp(stamp_sec)
    msg.header.frame_id = frame_id
    msg.pose.position = Point(x=float(p[0]), y=float(p[1]), z=float(p[2]))
    msg.pose.orientation = Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))
    return msg


def msg_to_pose(msg) -> PoseData:
    """geometry_msgs/PoseStamped -> PoseData(stamp_sec, position (3,), quat_xyzw (4,), frame_id)."""
    p, q = msg.pose.position, msg.pose.orientation
    return PoseData(
        to_sec(msg.header.stamp), np.array([p.x, p.y, p.z]), np.array([q.x, q.y, q.z, q.w]), msg.header.frame_id
    )


# ---------------------------------------------------------------------------- markers
WALL_COLOR = (0.55, 0.65, 0.80, 0.20)
DECK_COLOR = (0.35, 0.35, 0.40, 0.55)
FLOOR_COLOR = (0.25, 0.25, 0.30, 0.80)
OUTLET_COLOR = (1.00, 0.55, 0.10, 0.85)
INLET_COLOR = (0.10, 0.70, 0.30, 1.00)


def _marker(ns, mid, mtype, frame_id, t, pos, scale, color, yaw=0.0):
    m = Marker()
    m.header.frame_id = frame_id
    m.header.stamp = t
    m.ns, m.id, m.type, m.action = ns, int(mid), mtype, Marker.ADD
    m.pose.position = Point(x=float(pos[0]), y=float(pos[1]), z=float(pos[2]))
    m.pose.orientation = Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))
    m.scale.x, m.scale.y, m.scale.z = (float(s) for s in scale)
    m.color = ColorRGBA(r=color[0], g=color[1], b=color[2], a=color[3])
    m.frame_locked = True  # follow the moving vessel frame
    return m


def _ring(radius, z, n=64):
    th = np.linspace(0.0, 2 * math.pi, n + 1)
    return [Point(x=float(radius * math.cos(a)), y=float(radius * math.sin(a)), z=float(z)) for a in th]


def machine_markers(
    radii_per_level,
    level_floor_z,
    level_height,
    inlet_radius,
    outlet_angles_rad,
    outlet_half_width_rad,
    outlet_height,
    frame_id=FRAME_VESSEL,
    stamp_sec=0.0,
) -> MarkerArray:
    """The machine for RViz / Foxglove, in the vessel frame K_l.

    Args:
        radii_per_level: R_k (M,) [m], level 1 first. level_floor_z: z_k (M,) [m]. level_height: H [m].
        inlet_radius: radius of the central inlet in the lid [m].
        outlet_angles_rad: outlet centre angles [rad], (n,) for every level or (M, n) per level.
        outlet_half_width_rad: half angular width of an outlet [rad]. outlet_height: [m] above the floor.
    Returns:
        MarkerArray: ns 'wall' (CYLINDER per level), 'floor' (disc under level 1), 'deck' (disc per deck,
        ids = level of the deck's upper side), 'outlet' (CUBE per outlet, id = k * n + j), 'inlet'
        (LINE_STRIP ring at the lid). All ADD, frame_locked.
    """
    R = np.asarray(radii_per_level, dtype=np.float64).reshape(-1)
    z = np.asarray(level_floor_z, dtype=np.float64).reshape(-1)
    m_levels = R.size
    H = float(level_height)
    ang = np.asarray(outlet_angles_rad, dtype=np.float64)
    ang = ang.reshape(m_levels, -1) if ang.ndim > 1 else np.broadcast_to(ang.reshape(1, -1), (m_levels, ang.size))
    t = stamp(stamp_sec)
    thin = max(1e-3, 0.01 * H)
    line = max(2e-3, 0.005 * float(R.max()) if m_levels else 2e-3)
    out = MarkerArray()
    for k in range(m_levels):
        out.markers.append(
            _marker(
                "wall", k + 1, Marker.CYLINDER, frame_id, t, (0, 0, z[k] + H / 2), (2 * R[k], 2 * R[k], H), WALL_COLOR
            )
        )
        if k == 0:
            out.markers.append(
                _marker(
                    "floor",
                    1,
                    Marker.CYLINDER,
                    frame_id,
                    t,
                    (0, 0, z[k] - thin / 2),
                    (2 * R[k], 2 * R[k], thin),
                    FLOOR_COLOR,
                )
            )
        else:
            out.markers.append(
                _marker(
                    "deck", k + 1, Marker.CYLINDER, frame_id, t, (0, 0, z[k]), (2 * R[k], 2 * R[k], thin), DECK_COLOR
                )
            )
        chord = max(2 * R[k] * math.sin(float(outlet_half_width_rad)), thin)
        for j, a in enumerate(ang[k]):
            pos = (R[k] * math.cos(a), R[k] * math.sin(a), z[k] + outlet_height / 2)
            out.markers.append(
                _marker(
                    "outlet",
                    k * ang.shape[1] + j,
                    Marker.CUBE,
                    frame_id,
                    t,
                    pos,
                    (max(2 * thin, 0.02 * R[k]), chord, float(outlet_height)),
                    OUTLET_COLOR,
                    yaw=float(a),
                )
            )
    if m_levels:
        ring = _marker("inlet", 0, Marker.LINE_STRIP, frame_id, t, (0, 0, 0), (line, line, line), INLET_COLOR)
        ring.points = _ring(float(inlet_radius), z[-1] + H)
        out.markers.append(ring)
    return out


def place_markers(markers: MarkerArray, position, quat_xyzw, frame_id=FRAME_WORLD, stamp_sec=None) -> MarkerArray:
    """Move markers built in the vessel frame into ``frame_id`` at the vessel pose (in place).

    The contract allows no tf2 messages, so viewers get the machine where it is: each marker's pose
    becomes (R p + r, q_vessel * q_marker) for the vessel pose (r, q_vessel) of Eq. 6-7.

    Args:
        markers: MarkerArray in the vessel frame (machine_markers). position: r (3,) [m].
        quat_xyzw: vessel orientation (x, y, z, w). stamp_sec: new header stamp [s], None keeps it.
    Returns:
        the same MarkerArray, now in frame_id and not frame-locked.
    """
    q = tuple(float(c) for c in np.asarray(quat_xyzw, dtype=np.float64).reshape(4))
    r = np.asarray(position, dtype=np.float64).reshape(3)
    t = stamp(stamp_sec) if stamp_sec is not None else None
    for m in markers.markers:
        p, o = m.pose.position, m.pose.orientation
        pw = r + quat_rotate(q, (p.x, p.y, p.z))
        qw = quat_multiply(q, (o.x, o.y, o.z, o.w))
        m.pose.position = Point(x=float(pw[0]), y=float(pw[1]), z=float(pw[2]))
        m.pose.orientation = Quaternion(x=qw[0], y=qw[1], z=qw[2], w=qw[3])
        m.header.frame_id = frame_id
        m.frame_locked = False
        if t is not None:
            m.header.stamp = t
    return markers
