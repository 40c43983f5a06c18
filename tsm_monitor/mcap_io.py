"""MCAP files in the ``ros2`` profile as rosbag2 writes them, shared by the recorder, replay and report.

* Channel metadata ``offered_qos_profiles``: a YAML list with one mapping per publisher that was seen,
  keys history, depth, reliability, durability, deadline, lifespan, liveliness,
  liveliness_lease_duration, avoid_ros_namespace_conventions. Policies are written as rmw's lower-case
  names (``keep_last``, ``reliable``, ``transient_local``, ``automatic`` ...; rosbag2 metadata version 9,
  Jazzy), durations as ``{sec, nsec}``; an unspecified duration is rmw's infinity, INT64_MAX ns =
  {sec: 9223372036, nsec: 854775807}. Reading also accepts the integer policies of older bags.
* Simulated stamps straight from the CDR bytes (no deserialisation of clouds): a type whose first field
  is a std_msgs/Header or a builtin_interfaces/Time has its stamp right after the 4-byte encapsulation
  header; MarkerArray uses its first marker's header; the contract's MultiArrays carry the time in their
  layout padding (tsm_msgs_py.convert.counts_stamp / efficiency_stamp).
* Reading that survives a recorder killed mid-file: with a summary the indexed reader is used; without
  one (no footer) the records are read in order up to the first incomplete one.
"""
from __future__ import annotations

import heapq
import struct
from dataclasses import dataclass, field
from typing import Dict, Iterator, List, Optional, Tuple

import yaml

PROFILE = "ros2"
SCHEMA_ENCODING = "ros2msg"
MESSAGE_ENCODING = "cdr"
QOS_KEY = "offered_qos_profiles"
NS_PER_S = 1_000_000_000
INFINITE_NS = 2 ** 63 - 1          # RMW_DURATION_INFINITE (rclpy.duration.Infinite) [ns]
QOS_POLICY_KEYS = ("history", "reliability", "durability", "liveliness")
QOS_DURATION_KEYS = ("deadline", "lifespan", "liveliness_lease_duration")


# ---------------------------------------------------------------------------- QoS <-> YAML
def _policy_enums():
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, LivelinessPolicy, ReliabilityPolicy
    return dict(history=HistoryPolicy, reliability=ReliabilityPolicy, durability=DurabilityPolicy,
                liveliness=LivelinessPolicy)


def _duration_dict(d) -> dict:
    """rclpy Duration -> {'sec', 'nsec'} (nsec < 1e9; infinity is INT64_MAX ns split the same way)."""
    ns = int(d.nanoseconds)
    return {"sec": ns // NS_PER_S, "nsec": ns % NS_PER_S}


def qos_to_dict(profile) -> dict:
    """One rclpy QoSProfile -> the mapping rosbag2 writes, keys in rosbag2's order."""
    return {
        "history": profile.history.name.lower(),
        "depth": int(profile.depth),
        "reliability": profile.reliability.name.lower(),
        "durability": profile.durability.name.lower(),
        "deadline": _duration_dict(profile.deadline),
        "lifespan": _duration_dict(profile.lifespan),
        "liveliness": profile.liveliness.name.lower(),
        "liveliness_lease_duration": _duration_dict(profile.liveliness_lease_duration),
        "avoid_ros_namespace_conventions": bool(profile.avoid_ros_namespace_conventions),
    }


def qos_yaml(profiles) -> str:
    """The ``offered_qos_profiles`` string of a channel from rclpy QoSProfiles (a YAML list)."""
    return yaml.safe_dump([qos_to_dict(p) for p in profiles], sort_keys=False, default_flow_style=False)


def _policy(enum, value):
    """A policy from a rosbag2 YAML value: rmw's name ('keep_last') or, in older bags, the integer."""
    if isinstance(value, int):
        return enum(value)
    return enum[str(value).strip().upper()]


def qos_from_dict(d: dict):
    """One rosbag2 QoS mapping -> rclpy QoSProfile (missing keys keep rclpy's defaults)."""
    from rclpy.duration import Duration
    from rclpy.qos import QoSProfile

    kw = {}
    for key, enum in _policy_enums().items():
        if key in d:
            kw[key] = _policy(enum, d[key])
    for key in QOS_DURATION_KEYS:
        if key in d:
            ns = min(int(d[key]["sec"]) * NS_PER_S + int(d[key]["nsec"]), INFINITE_NS)
            kw[key] = Duration(nanoseconds=ns)
    kw["depth"] = int(d.get("depth", 0))
    kw["avoid_ros_namespace_conventions"] = bool(d.get("avoid_ros_namespace_conventions", False))
    return QoSProfile(**kw)


def qos_from_yaml(text: str) -> list:
    """``offered_qos_profiles`` string -> [QoSProfile]; an empty string gives []."""
    data = yaml.safe_load(text) if text and text.strip() else []
    if not isinstance(data, list):
        raise ValueError(f"{QOS_KEY} must be a YAML list, got {type(data).__name__}")
    return [qos_from_dict(d) for d in data]


# ---------------------------------------------------------------------------- stamps from CDR
def _first_field_type(type_name: str) -> Optional[str]:
    """Type token of the first field of a message type (constants skipped), None if it has none."""
    from tsm_msgs_py.definitions import msg_text

    for line in msg_text(type_name).splitlines():
        line = line.split("#", 1)[0].strip()
        tokens = line.split()
        if len(tokens) >= 2 and "=" not in line:
            return tokens[0]
    return None


def _is_time_like(token: Optional[str]) -> bool:
    """True for a Header or builtin_interfaces/Time field token: both start with (int32 sec, uint32 nsec)."""
    return token in ("Header", "std_msgs/Header", "std_msgs/msg/Header", "builtin_interfaces/Time",
                     "builtin_interfaces/msg/Time")


def _time_at(data: bytes, offset: int) -> Optional[int]:
    """(int32 sec, uint32 nanosec) at ``offset`` of the CDR payload (after the 4-byte header) -> ns."""
    if len(data) < 4 + offset + 8:
        return None
    order = "<" if data[1] & 1 else ">"      # encapsulation kind: odd = little endian
    sec, nsec = struct.unpack_from(order + "iI", data, 4 + offset)
    return sec * NS_PER_S + nsec


def stamp_reader(type_name: str):
    """A function CDR bytes -> simulated stamp [ns] (or None) for messages of ``type_name``.

    Returns:
        None when the type carries no stamp this module knows how to find.
    """
    from tsm_msgs_py.definitions import split_type

    pkg, name = split_type(type_name)
    if (pkg, name) in (("std_msgs", "UInt32MultiArray"), ("std_msgs", "Float64MultiArray")):
        return _multiarray_stamp_reader(pkg, name)
    first = _first_field_type(type_name)
    if _is_time_like(first):
        return lambda data: _time_at(data, 0)
    if first is not None and first.endswith("[]"):
        elem = first[:-2] if "/" in first[:-2] else f"{pkg}/{first[:-2]}"
        if _is_time_like(_first_field_type(elem)):
            # sequence length (uint32) first, then the first element's header (4-byte aligned)
            return lambda data: _time_at(data, 4) if len(data) >= 8 and _seq_len(data) > 0 else None
    return None


def _seq_len(data: bytes) -> int:
    return struct.unpack_from("<I" if data[1] & 1 else ">I", data, 4)[0]


def _multiarray_stamp_reader(pkg, name):
    """Stamps of the contract's UInt32MultiArray (counts) and Float64MultiArray (efficiency)."""
    from rclpy.serialization import deserialize_message

    from tsm_msgs_py.contract import message_class
    from tsm_msgs_py.convert import counts_stamp, efficiency_stamp

    cls = message_class(f"{pkg}/msg/{name}")
    get = counts_stamp if name == "UInt32MultiArray" else efficiency_stamp

    def read(data):
        t = get(deserialize_message(data, cls))
        return None if t is None else int(round(t * NS_PER_S))
    return read


# ---------------------------------------------------------------------------- reading
class McapInputError(Exception):
    """A file that is missing, not an MCAP or unreadable (one line for the user)."""


@dataclass
class McapContents:
    """What one pass over an MCAP file found.

    Attributes:
        channels: channel id -> mcap Channel. schemas: schema id -> mcap Schema.
        counts: topic -> messages. indexed: the file has a summary with chunk indexes (finished cleanly).
        truncated: reading stopped at an incomplete record (recorder killed); what came before is kept.
    """
    channels: Dict[int, object] = field(default_factory=dict)
    schemas: Dict[int, object] = field(default_factory=dict)
    counts: Dict[str, int] = field(default_factory=dict)
    indexed: bool = False
    truncated: bool = False


def _open(path):
    """Open ``path`` and check the MCAP magic; McapInputError with one line otherwise."""
    from mcap.data_stream import ReadDataStream
    from mcap.exceptions import EndOfFile, InvalidMagic
    from mcap.stream_reader import read_magic

    try:
        f = open(path, "rb")
    except FileNotFoundError:
        raise McapInputError(f"no such file: {path}") from None
    except OSError as exc:
        raise McapInputError(f"cannot open {path}: {exc.strerror}") from None
    try:
        read_magic(ReadDataStream(f))
    except (InvalidMagic, EndOfFile):
        f.close()
        raise McapInputError(f"not an MCAP file: {path}") from None
    f.seek(0)
    return f


def _summary(f):
    """The file's summary, or None when it has no usable one (no footer: the recorder was killed)."""
    from mcap.reader import SeekingReader

    try:
        s = SeekingReader(f).get_summary()
    except Exception:   # garbage where the footer should be: a file cut short
        return None
    return s if s is not None and s.chunk_indexes else None


def iter_messages(path, topics=None, contents: Optional[McapContents] = None
                  ) -> Iterator[Tuple[object, object, object]]:
    """(schema, channel, message) of every message in file order, indexed or not.

    Args:
        path: the .mcap file. topics: topic names to keep, None for all.
        contents: filled in while reading (channels, schemas, counts, indexed, truncated).
    Raises:
        McapInputError: missing or not an MCAP file.
    """
    contents = contents if contents is not None else McapContents()
    with _open(path) as f:
        summary = _summary(f)
        f.seek(0)
        if summary is not None:
            contents.indexed = True
            contents.channels.update(summary.channels)
            contents.schemas.update(summary.schemas)
            from mcap.reader import SeekingReader
            records = SeekingReader(f).iter_messages(topics, log_time_order=False)
            for schema, channel, msg in records:
                contents.counts[channel.topic] = contents.counts.get(channel.topic, 0) + 1
                yield schema, channel, msg
            return
        yield from _stream_messages(f, topics, contents)


def _stream_messages(f, topics, contents):
    """Records in order, up to the first one cut short (complete chunks of a killed recorder read)."""
    from mcap.records import Channel, Message, Schema
    from mcap.stream_reader import StreamReader

    it = iter(StreamReader(f).records)
    while True:
        try:
            rec = next(it)
        except StopIteration:
            return
        except Exception:   # EndOfFile or a partial chunk (bad length, decompression, CRC)
            contents.truncated = True
            return
        if isinstance(rec, Schema):
            contents.schemas[rec.id] = rec
        elif isinstance(rec, Channel):
            contents.channels[rec.id] = rec
        elif isinstance(rec, Message):
            ch = contents.channels.get(rec.channel_id)
            if ch is None or (topics is not None and ch.topic not in topics):
                continue
            contents.counts[ch.topic] = contents.counts.get(ch.topic, 0) + 1
            yield contents.schemas.get(ch.schema_id), ch, rec


def scan(path) -> McapContents:
    """Channels, schemas and message counts of a file: from its summary, or one pass when it has none."""
    with _open(path) as f:
        summary = _summary(f)
    if summary is not None:
        counts = {}
        stats = summary.statistics
        for cid, ch in summary.channels.items():
            n = stats.channel_message_counts.get(cid, 0) if stats else 0
            counts[ch.topic] = counts.get(ch.topic, 0) + n
        return McapContents(dict(summary.channels), dict(summary.schemas), counts, indexed=True)
    contents = McapContents()
    for _ in iter_messages(path, contents=contents):
        pass
    return contents


def in_log_time_order(records, window_ns: int = 5 * NS_PER_S):
    """Re-order (schema, channel, message) tuples by log_time with a bounded look-ahead.

    The recorder writes in callback order and stamps log_time at reception, so the two differ by at
    most the executor's backlog; a heap holding ``window_ns`` of log time sorts that out lazily.
    """
    heap: List[tuple] = []
    for k, rec in enumerate(records):
        heapq.heappush(heap, (rec[2].log_time, k, rec))
        while heap and heap[0][0] < rec[2].log_time - window_ns:
            yield heapq.heappop(heap)[2]
    while heap:
        yield heapq.heappop(heap)[2]


__all__ = ["PROFILE", "SCHEMA_ENCODING", "MESSAGE_ENCODING", "QOS_KEY", "McapContents", "McapInputError",
           "qos_to_dict", "qos_yaml", "qos_from_dict", "qos_from_yaml", "stamp_reader", "iter_messages",
           "scan", "in_log_time_order"]
