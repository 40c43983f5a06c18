"""The message contract of the twin: topics, types, QoS, frames and array layouts (docs/architecture.md).

Everything here is plain Python + numpy so the ROS-free simulator core, the recorder and users' scripts
can import it without rclpy; only :func:`qos_profile` and :meth:`TopicSpec.msg_class` import ROS, inside
the function. Converters between numpy arrays and messages live in :mod:`tsm_msgs_py.convert`.

Layouts
-------
* ``/tsm/particles`` (sensor_msgs/PointCloud2, frame ``world``): one point per particle in the machine,
  little endian, fields x, y, z, radius (float32, metres), level (uint8, 1-based, level 1 at the bottom),
  size_class (uint8, the 1-based level that should keep the particle) and state (uint8, STATE_*).
  ``PARTICLE_DTYPE`` is that layout; point_step = ``PARTICLE_DTYPE.itemsize`` (one pad byte keeps
  every float32 4-byte aligned).
* ``/tsm/level_counts`` (std_msgs/UInt32MultiArray): a (M, 6) table, row k = level k + 1, columns
  ``COUNT_COLUMNS`` = sorted, gangue (the particles that left through the level's outlets: its target
  level, undersized for it), present (in the level now), passed (through its deck), present_sorted,
  present_gangue (in the level now: oversized for its deck, undersized); dims labelled
  ``COUNT_DIM_LABELS`` = 'level (1 first)' and the column names, so a plain ``ros2 topic echo`` names the
  rows and the columns. Recordings made before the last two columns have four (``COUNT_COLUMNS_V1``). The
  type has no header, so the simulated time rides in the layout's padding: data_offset = 2, data[0:2] =
  (sec, nanosec); the table follows (MultiArrayLayout readers skip the padding).
* ``/tsm/efficiency`` (std_msgs/Float64MultiArray): a (2, M + 1) table, rows ``EFFICIENCY_ROWS`` =
  cumulative, window; columns c, c_1 .. c_M (``efficiency_columns(M)``); dims labelled
  ``efficiency_dim_labels(M)`` = 'cumulative,window' and 'c,c_1,...,c_M' (the names spelled out);
  data_offset = 1, data[0] = the simulated time [s].
  The monitor publishes c and every c_i in percent (paper Eq. 23-24), NaN where a level has no data.
"""

from __future__ import annotations

import builtins
from dataclasses import dataclass
from typing import Any, Optional

import numpy as np
from numpy.typing import ArrayLike

NODE_SIM = "tsm_sim"
NODE_MONITOR = "tsm_monitor"
FRAME_WORLD = "world"
FRAME_VESSEL = "vessel"
TOPIC_CLOCK = "/clock"
TOPIC_MACHINE_POSE = "/tsm/machine_pose"
TOPIC_PARTICLES = "/tsm/particles"
TOPIC_LEVEL_COUNTS = "/tsm/level_counts"
TOPIC_EFFICIENCY = "/tsm/efficiency"
TOPIC_MACHINE_MARKERS = "/tsm/machine_markers"
SERVICE_RESET = "/tsm_sim/reset"
SERVICE_PAUSE = "/tsm_sim/pause"
SERVICE_TYPE_RESET = "std_srvs/srv/Trigger"
SERVICE_TYPE_PAUSE = "std_srvs/srv/SetBool"

# QoS vocabulary (strings, so this module needs no rclpy)
RELIABLE = "reliable"
BEST_EFFORT = "best_effort"
VOLATILE = "volatile"
TRANSIENT_LOCAL = "transient_local"


@dataclass(frozen=True)
class TopicSpec:
    """One topic of the contract.

    Attributes:
        name: fully qualified topic name.
        type: ROS 2 type string, e.g. 'sensor_msgs/msg/PointCloud2'.
        reliability: RELIABLE or BEST_EFFORT.
        durability: VOLATILE or TRANSIENT_LOCAL (latched).
        depth: history depth (KEEP_LAST).
        frame_id: header frame id of the messages, None where the type has no header.
        description: one line for docs and ``--help``.
    """

    name: str
    type: str
    reliability: str
    durability: str
    depth: int
    frame_id: Optional[str] = None
    description: str = ""

    @property
    def package(self) -> str:
        return self.type.split("/")[0]

    @property
    def type_short(self) -> str:
        """'pkg/Type' (the form used in .msg files and MCAP schema names of ros2msg)."""
        pkg, _, name = self.type.split("/")
        return f"{pkg}/{name}"

    def msg_class(self) -> builtins.type:
        """The rclpy message class (imports the message package)."""
        return message_class(self.type)


TOPICS = {
    TOPIC_CLOCK: TopicSpec(
        TOPIC_CLOCK, "rosgraph_msgs/msg/Clock", RELIABLE, VOLATILE, 1, None, "simulated time, published every tick"
    ),
    TOPIC_MACHINE_POSE: TopicSpec(
        TOPIC_MACHINE_POSE,
        "geometry_msgs/msg/PoseStamped",
        RELIABLE,
        VOLATILE,
        10,
        FRAME_WORLD,
        "origin and orientation of the vessel frame in world (Eq. 6-7)",
    ),
    TOPIC_PARTICLES: TopicSpec(
        TOPIC_PARTICLES,
        "sensor_msgs/msg/PointCloud2",
        RELIABLE,
        VOLATILE,
        5,
        FRAME_WORLD,
        "particles: x y z radius level size_class state",
    ),
    TOPIC_LEVEL_COUNTS: TopicSpec(
        TOPIC_LEVEL_COUNTS,
        "std_msgs/msg/UInt32MultiArray",
        RELIABLE,
        TRANSIENT_LOCAL,
        1,
        None,
        "per level: sorted, gangue, present, passed",
    ),
    TOPIC_EFFICIENCY: TopicSpec(
        TOPIC_EFFICIENCY,
        "std_msgs/msg/Float64MultiArray",
        RELIABLE,
        TRANSIENT_LOCAL,
        1,
        None,
        "efficiency c and c_i, cumulative and windowed (Eq. 23-24)",
    ),
    TOPIC_MACHINE_MARKERS: TopicSpec(
        TOPIC_MACHINE_MARKERS,
        "visualization_msgs/msg/MarkerArray",
        RELIABLE,
        TRANSIENT_LOCAL,
        1,
        FRAME_WORLD,
        "vessel walls, decks and outlets for RViz / Foxglove, placed at the machine pose (no tf needed)",
    ),
}


def topic_spec(topic: TopicSpec | str) -> TopicSpec:
    """A TopicSpec from a spec, a topic name ('/tsm/particles') or its last part ('particles')."""
    if isinstance(topic, TopicSpec):
        return topic
    if topic in TOPICS:
        return TOPICS[topic]
    for spec in TOPICS.values():
        if spec.name.rsplit("/", 1)[-1] == topic:
            return spec
    raise KeyError(f"unknown topic {topic!r}; known: {sorted(TOPICS)}")


def qos_profile(topic: TopicSpec | str) -> Any:  # an rclpy QoSProfile (this module imports no rclpy)
    """The rclpy QoSProfile of a contract topic (name, short name or TopicSpec)."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    spec = topic_spec(topic)
    rel = {RELIABLE: ReliabilityPolicy.RELIABLE, BEST_EFFORT: ReliabilityPolicy.BEST_EFFORT}[spec.reliability]
    dur = {VOLATILE: DurabilityPolicy.VOLATILE, TRANSIENT_LOCAL: DurabilityPolicy.TRANSIENT_LOCAL}[spec.durability]
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=spec.depth, reliability=rel, durability=dur)


# topics whose consumers take sensor-data QoS (REP 2003): best effort matches a reliable or a best-effort
# publisher, and a slow display never holds the simulation back
SENSOR_TOPICS = frozenset({TOPIC_PARTICLES})


def consumer_qos(topic: TopicSpec | str) -> Any:  # an rclpy QoSProfile
    """The QoSProfile a consumer (monitor, viewer) subscribes with: the offered profile, but best effort
    for the sensor-like topics (SENSOR_TOPICS), so it matches whatever ``publish.particles_reliability``
    the node offers."""
    from rclpy.qos import ReliabilityPolicy

    spec = topic_spec(topic)
    q = qos_profile(spec)
    if spec.name in SENSOR_TOPICS:
        q.reliability = ReliabilityPolicy.BEST_EFFORT
    return q


def message_class(type_name: str) -> type:
    """Import the rclpy class of 'pkg/msg/Type' (or 'pkg/Type')."""
    import importlib

    parts = type_name.split("/")
    pkg, name = parts[0], parts[-1]
    return getattr(importlib.import_module(f"{pkg}.msg"), name)


# ---------------------------------------------------------------------------- particles (PointCloud2)
STATE_IN_MACHINE = 0  # moving inside its level
STATE_FALLING = 1  # falling through a deck
STATE_LEFT = 2  # left through an outlet
STATE_LOST = 3  # numerical fault (tsm_sim ST_LOST); normally not published
STATE_NAMES = {STATE_IN_MACHINE: "in_machine", STATE_FALLING: "falling", STATE_LEFT: "left", STATE_LOST: "lost"}

PARTICLE_FIELDS = ("x", "y", "z", "radius", "level", "size_class", "state")
PARTICLE_DTYPE = np.dtype(
    {
        "names": list(PARTICLE_FIELDS),
        "formats": ["<f4", "<f4", "<f4", "<f4", "u1", "u1", "u1"],
        "offsets": [0, 4, 8, 12, 16, 17, 18],
        "itemsize": 20,
    }
)
POINT_STEP = PARTICLE_DTYPE.itemsize

# sensor_msgs/PointField datatype codes <-> numpy (little endian)
POINTFIELD_INT8, POINTFIELD_UINT8, POINTFIELD_INT16, POINTFIELD_UINT16 = 1, 2, 3, 4
POINTFIELD_INT32, POINTFIELD_UINT32, POINTFIELD_FLOAT32, POINTFIELD_FLOAT64 = 5, 6, 7, 8
POINTFIELD_TO_NUMPY = {1: "i1", 2: "u1", 3: "<i2", 4: "<u2", 5: "<i4", 6: "<u4", 7: "<f4", 8: "<f8"}
NUMPY_TO_POINTFIELD = {np.dtype(v).str: k for k, v in POINTFIELD_TO_NUMPY.items()}


def particle_fields() -> list[tuple[str, int, int, int]]:
    """[(name, offset, PointField datatype, count)] of PARTICLE_DTYPE, in offset order."""
    fields = PARTICLE_DTYPE.fields
    assert fields is not None  # a structured dtype
    out = []
    for name in PARTICLE_FIELDS:
        dt, off = fields[name][:2]
        out.append((name, int(off), NUMPY_TO_POINTFIELD[dt.str], 1))
    return out


def pack_particles(
    xyz: ArrayLike, radius: ArrayLike, level: ArrayLike, size_class: ArrayLike, state: ArrayLike
) -> np.ndarray:
    """Pack per-particle arrays into a PARTICLE_DTYPE array (N,).

    Args:
        xyz: positions (N, 3) [m]; radius: (N,) [m]; level, size_class: (N,) 1-based (scalars broadcast);
        state: (N,) STATE_* (scalar broadcasts).
    """
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    n = xyz.shape[0]
    out = np.empty(n, dtype=PARTICLE_DTYPE)
    out["x"], out["y"], out["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    out["radius"] = np.broadcast_to(np.asarray(radius, dtype=np.float64), (n,))
    for name, val in (("level", level), ("size_class", size_class), ("state", state)):
        v = np.broadcast_to(np.asarray(val), (n,))
        if n and (v.min() < 0 or v.max() > 255):
            raise ValueError(f"{name} out of uint8 range")
        out[name] = v
    return out


# ---------------------------------------------------------------------------- level counts
COUNT_COLUMNS = ("sorted", "gangue", "present", "passed", "present_sorted", "present_gangue")
COUNT_SORTED, COUNT_GANGUE, COUNT_PRESENT, COUNT_PASSED, COUNT_PRESENT_SORTED, COUNT_PRESENT_GANGUE = range(6)
# recordings made before the present_sorted and present_gangue columns have the first four only
COUNT_COLUMNS_V1 = COUNT_COLUMNS[:4]
# dim labels: rows are the levels, level 1 first; the column label names the columns in order
COUNT_DIM_LABELS = ("level (1 first)", ",".join(COUNT_COLUMNS))

# ---------------------------------------------------------------------------- efficiency
EFFICIENCY_ROWS = ("cumulative", "window")


def efficiency_columns(levels: int) -> tuple[str, ...]:
    """('c', 'c_1', ..., 'c_M')."""
    return ("c",) + tuple(f"c_{k}" for k in range(1, levels + 1))


def efficiency_dim_labels(levels: int) -> tuple[str, str]:
    """Dim labels of the (2, M + 1) efficiency table: ('cumulative,window', 'c,c_1,...,c_M')."""
    return ",".join(EFFICIENCY_ROWS), ",".join(efficiency_columns(levels))


# ---------------------------------------------------------------------------- time
def split_sec(sec: float) -> tuple[int, int]:
    """Seconds -> (sec, nanosec) with 0 <= nanosec < 1e9 (builtin_interfaces/Time convention)."""
    total_ns = int(round(float(sec) * 1e9))
    s, ns = divmod(total_ns, 1_000_000_000)
    return int(s), int(ns)


def pack_counts(
    sorted_counts: ArrayLike,
    gangue: ArrayLike,
    present: ArrayLike,
    passed: ArrayLike,
    present_sorted: ArrayLike,
    present_gangue: ArrayLike,
) -> np.ndarray:
    """The (M, 6) uint32 level_counts table from six per-level arrays (level 1 first; COUNT_COLUMNS)."""
    cols = [np.asarray(a).reshape(-1) for a in (sorted_counts, gangue, present, passed, present_sorted, present_gangue)]
    if any(c.shape != cols[0].shape for c in cols) or any(c.size and c.min() < 0 for c in cols):
        raise ValueError("counts must be six non-negative arrays of the same length")
    return np.stack(cols, axis=1).astype(np.uint32)
