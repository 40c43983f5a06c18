"""MCAP files in the ``ros2`` profile as rosbag2 (Jazzy) writes them, shared by the recorder, replay and
report.

* Channel metadata ``offered_qos_profiles``: a YAML list with one mapping per publisher that was seen,
  keys history, depth, reliability, durability, deadline, lifespan, liveliness,
  liveliness_lease_duration, avoid_ros_namespace_conventions. Policies are written as rmw's lower-case
  names (``keep_last``, ``reliable``, ``transient_local``, ``automatic`` ...; rosbag2 metadata version 9,
  Jazzy), durations as ``{sec, nsec}``; an unspecified duration is rmw's infinity, INT64_MAX ns =
  {sec: 9223372036, nsec: 854775807}. Reading also accepts the integer policies of older bags.
  ``topic_type_hash``: the type's RIHS01 hash (:func:`type_hash`).
* rosbag2's bag information (:func:`bag_info`): ``metadata.yaml`` beside the file (:func:`bag_yaml`)
  and the ``rosbag2`` metadata record inside it (:func:`bag_record`).
* Simulated stamps straight from the CDR bytes (no deserialisation of clouds): a type whose first field
  is a std_msgs/Header or a builtin_interfaces/Time has its stamp right after the 4-byte encapsulation
  header; MarkerArray uses its first marker's header; the contract's MultiArrays carry the time in their
  layout padding (tsm_msgs_py.convert.counts_stamp / efficiency_stamp).
* Reading (:func:`iter_messages`, :func:`scan`): one pass over the records with every check (chunk
  CRCs and sizes, record lengths, the data section's and the summary's CRC, the summary's statistics,
  the footer); anything wrong raises :class:`McapInputError` with one line naming the offset (and the
  topics). A file without its footer (recorder killed, disk full) is read in order up to the first
  incomplete record. Gaps in a publisher's sequence numbers are collected (:class:`Gap`).
"""

from __future__ import annotations

import heapq
import io
import os
import struct
import zlib
from dataclasses import dataclass, field
from typing import Dict, Iterator, List, Optional, Tuple

import yaml

PROFILE = "ros2"
SCHEMA_ENCODING = "ros2msg"
MESSAGE_ENCODING = "cdr"
QOS_KEY = "offered_qos_profiles"
HASH_KEY = "topic_type_hash"  # channel metadata: the RIHS01 type hash (rosbag2 Jazzy)
BAG_RECORD = "rosbag2"  # name of the metadata record rosbag2 writes
BAG_INFO_KEY = "rosbag2_bagfile_information"
BAG_VERSION = 9  # rosbag2 metadata version of Jazzy
NS_PER_S = 1_000_000_000
INFINITE_NS = 2**63 - 1  # RMW_DURATION_INFINITE (rclpy.duration.Infinite) [ns]
QOS_POLICY_KEYS = ("history", "reliability", "durability", "liveliness")
QOS_DURATION_KEYS = ("deadline", "lifespan", "liveliness_lease_duration")


# ---------------------------------------------------------------------------- QoS <-> YAML
def _policy_enums():
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, LivelinessPolicy, ReliabilityPolicy

    return dict(
        history=HistoryPolicy, reliability=ReliabilityPolicy, durability=DurabilityPolicy, liveliness=LivelinessPolicy
    )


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
    return token in (
        "Header",
        "std_msgs/Header",
        "std_msgs/msg/Header",
        "builtin_interfaces/Time",
        "builtin_interfaces/msg/Time",
    )


def _time_at(data: bytes, offset: int) -> Optional[int]:
    """(int32 sec, uint32 nanosec) at ``offset`` of the CDR payload (after the 4-byte header) -> ns."""
    if len(data) < 4 + offset + 8:
        return None
    order = "<" if data[1] & 1 else ">"  # encapsulation kind: odd = little endian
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


# ---------------------------------------------------------------------------- rosbag2's metadata
def type_hash(type_name: str) -> str:
    """The RIHS01 type hash of ``pkg/msg/Type`` (what rosbag2 writes as ``topic_type_hash`` and
    ``type_description_hash``), from the type description ``share/<pkg>/msg/<Type>.json`` that rosidl
    installs beside the .msg; "" when the package installed none."""
    import json

    from tsm_msgs_py.definitions import msg_path, schema_name

    full = schema_name(type_name)
    try:
        desc = json.loads(msg_path(full).with_suffix(".json").read_text())
    except (OSError, ValueError):
        return ""
    for entry in desc.get("type_hashes", []):
        if entry.get("type_name") == full:
            return str(entry.get("hash_string", ""))
    return ""


def ros_distro() -> str:
    """ROS_DISTRO, else the distribution of the rclpy this runs on (jazzy)."""
    return os.environ.get("ROS_DISTRO") or "jazzy"


def bag_info(file_name: str, topics, start_ns: int, end_ns: int, custom_data=None) -> dict:
    """The ``rosbag2_bagfile_information`` mapping (metadata version 9, as Jazzy writes it) of one
    MCAP file.

    Args:
        file_name: the .mcap file's name (relative to the bag folder).
        topics: [(name, type, offered_qos_profiles as a list of mappings, type hash, messages)].
        start_ns, end_ns: the first and last log_time [ns]. custom_data: {str: str} or None.
    """
    count = sum(t[4] for t in topics)
    duration = max(0, end_ns - start_ns) if count else 0
    start = start_ns if count else 0
    return {
        "version": BAG_VERSION,
        "storage_identifier": "mcap",
        "duration": {"nanoseconds": duration},
        "starting_time": {"nanoseconds_since_epoch": start},
        "message_count": count,
        "topics_with_message_count": [
            {
                "topic_metadata": {
                    "name": name,
                    "type": type_name,
                    "serialization_format": MESSAGE_ENCODING,
                    "offered_qos_profiles": list(qos),
                    "type_description_hash": digest,
                },
                "message_count": n,
            }
            for name, type_name, qos, digest, n in topics
        ],
        "compression_format": "",  # chunk compression is the storage's own (rosbag2: storage preset)
        "compression_mode": "",
        "relative_file_paths": [file_name],
        "files": [
            {
                "path": file_name,
                "starting_time": {"nanoseconds_since_epoch": start},
                "duration": {"nanoseconds": duration},
                "message_count": count,
            }
        ],
        "custom_data": dict(custom_data) if custom_data else None,
        "ros_distro": ros_distro(),
    }


def bag_yaml(info: dict) -> str:
    """metadata.yaml's text: {rosbag2_bagfile_information: info}."""
    return yaml.safe_dump({BAG_INFO_KEY: info}, sort_keys=False, default_flow_style=False)


def bag_record(info: dict) -> dict:
    """The MCAP metadata record rosbag2 writes (name ``rosbag2``): serialized_metadata (the mapping
    without its top key, as YAML) and ros_distro."""
    return {
        "serialized_metadata": yaml.safe_dump(info, sort_keys=False, default_flow_style=False),
        "ros_distro": info.get("ros_distro") or ros_distro(),
    }


# ---------------------------------------------------------------------------- reading
class McapInputError(Exception):
    """A file that is missing, not an MCAP, unreadable or corrupt (one line for the user)."""


@dataclass
class Gap:
    """Publications of one topic missing from the file: sequence numbers ``first``..``last`` between
    the messages logged at ``after_ns`` and ``before_ns``."""

    topic: str
    first: int
    last: int
    after_ns: int
    before_ns: int

    @property
    def missing(self) -> int:
        return self.last - self.first + 1


@dataclass
class McapContents:
    """What one pass over an MCAP file found.

    Attributes:
        channels: channel id -> mcap Channel. schemas: schema id -> mcap Schema.
        counts: topic -> messages. indexed: the file is finished (data end with a valid CRC, summary,
            footer). truncated: the file ends inside a record, without a footer (recorder killed);
            what came before is kept. truncated_at: the offset of that cut.
        metadata: name -> key/value metadata records (``rosbag2``: serialized_metadata, ros_distro).
        gaps: [Gap] per topic whose publisher's sequence numbers jump (a topic with several publishers,
            whose numbers interleave, is not checked). last_log_ns: topic -> last log_time.
        where: the position of the message last yielded ('offset N' or 'chunk at offset N, byte M').
    """

    channels: Dict[int, object] = field(default_factory=dict)
    schemas: Dict[int, object] = field(default_factory=dict)
    counts: Dict[str, int] = field(default_factory=dict)
    indexed: bool = False
    truncated: bool = False
    truncated_at: Optional[int] = None
    metadata: Dict[str, Dict[str, str]] = field(default_factory=dict)
    gaps: List[Gap] = field(default_factory=list)
    last_log_ns: Dict[str, int] = field(default_factory=dict)
    where: str = ""
    _seq: Dict[int, Tuple[int, int]] = field(default_factory=dict, repr=False)
    _multi: set = field(default_factory=set, repr=False)


MAGIC = b"\x89MCAP0\r\n"
MAX_CHUNK_BYTES = 1 << 28  # an uncompressed chunk larger than this is taken as corruption


def _open(path):
    """(open file, size, ends with the magic) for ``path``; McapInputError with one line otherwise."""
    try:
        f = open(path, "rb")
    except FileNotFoundError:
        raise McapInputError(f"no such file: {path}") from None
    except IsADirectoryError:
        raise McapInputError(f"{path} is a folder, not an MCAP file") from None
    except OSError as exc:
        raise McapInputError(f"cannot open {path}: {exc.strerror}") from None
    size = os.fstat(f.fileno()).st_size
    if size < len(MAGIC) or f.read(len(MAGIC)) != MAGIC:
        f.close()
        raise McapInputError(f"not an MCAP file: {path}")
    finished = False
    if size >= 2 * len(MAGIC):
        f.seek(size - len(MAGIC))
        finished = f.read(len(MAGIC)) == MAGIC
    f.seek(len(MAGIC))
    return f, size, finished


def _record_name(opcode: int) -> str:
    from mcap.opcode import Opcode

    try:
        return Opcode(opcode).name.lower().replace("_", " ")
    except ValueError:
        return f"unknown (opcode 0x{opcode:02x})"


def _parse(cls, body: bytes, *args):
    from mcap.data_stream import ReadDataStream

    return cls.read(ReadDataStream(io.BytesIO(body)), *args)


def _decompress(chunk) -> bytes:
    """The uncompressed records of a chunk, checked against its size and CRC."""
    if chunk.uncompressed_size > MAX_CHUNK_BYTES:
        raise ValueError(f"implausible uncompressed size {chunk.uncompressed_size}")
    if chunk.compression == "":
        data = chunk.data
    elif chunk.compression == "zstd":
        import zstandard

        declared = zstandard.frame_content_size(chunk.data)
        if declared not in (-1, chunk.uncompressed_size):
            raise ValueError(f"the zstd frame holds {declared} bytes, the chunk says {chunk.uncompressed_size}")
        data = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
    elif chunk.compression == "lz4":
        import lz4.frame

        data = lz4.frame.decompress(chunk.data)
    else:
        raise ValueError(f"unknown compression {chunk.compression[:20]!r}")
    if data is None or len(data) != chunk.uncompressed_size:
        raise ValueError(
            f"decompresses to {'?' if data is None else len(data)} bytes, the chunk says {chunk.uncompressed_size}"
        )
    if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
        raise ValueError("CRC mismatch")
    return data


def _split(data: bytes, base: str):
    """(where, opcode, body) of the records in a chunk's uncompressed data."""
    pos, n = 0, len(data)
    while pos < n:
        if n - pos < 9:
            raise ValueError(f"{base}, byte {pos}: a record header cut short")
        opcode = data[pos]
        (length,) = struct.unpack_from("<Q", data, pos + 1)
        if length > n - pos - 9:
            raise ValueError(f"{base}, byte {pos}: a record of {length} bytes runs past the chunk's end")
        yield f"{base}, byte {pos}", opcode, data[pos + 9 : pos + 9 + length]
        pos += 9 + length


class _Reader:
    """One pass over a file's records with every check: the chunks' CRCs, sizes and record lengths,
    the data section's CRC, the summary's CRC and statistics, the footer. A file that ends inside a
    record without a footer was cut short (recorder killed): reading stops there. Anything else wrong
    raises McapInputError naming the offset (and the topic where a message is concerned)."""

    def __init__(self, path, topics, contents: McapContents):
        self.path, self.topics, self.c = str(path), topics, contents

    def fail(self, where, why):
        raise McapInputError(f"{self.path}: corrupt at {where}: {why}")

    def messages(self):
        from mcap.opcode import Opcode
        from mcap.records import Chunk, DataEnd, Footer, Statistics

        f, size, finished = _open(self.path)
        c = self.c
        crc = zlib.crc32(MAGIC)
        summary = None  # bytes after the data end (summary, summary offsets, footer)
        with f:
            pos = len(MAGIC)
            while True:
                where = f"offset {pos}"
                head = f.read(9)
                if len(head) == 9:
                    where = f"the {_record_name(head[0])} record at offset {pos}"
                if len(head) < 9:
                    if summary is None and not finished:
                        c.truncated, c.truncated_at = True, pos
                        return
                    self.fail(where, "the file ends before its footer")
                opcode = head[0]
                (length,) = struct.unpack_from("<Q", head, 1)
                if length > size - pos - 9:
                    if summary is None and not finished:
                        c.truncated, c.truncated_at = True, pos
                        return
                    self.fail(where, f"a record of {length} bytes runs past the end of the file")
                body = f.read(length)
                if summary is not None:
                    summary += head + body
                pos += 9 + length
                try:
                    if opcode == Opcode.DATA_END:
                        rec = _parse(DataEnd, body)
                        if rec.data_section_crc and rec.data_section_crc != crc:
                            self.fail(where, "data section CRC mismatch")
                        summary = b""
                        continue
                    if summary is None:
                        crc = zlib.crc32(body, zlib.crc32(head, crc))
                    if opcode == Opcode.CHUNK:
                        chunk = _parse(Chunk, body)
                        where = f"the chunk at offset {pos - 9 - length}"
                        try:
                            data = _decompress(chunk)
                        except Exception as exc:
                            self.fail(where + self._chunk_topics(f, size), f"{type(exc).__name__}: {exc}")
                        for inner, op, b in _split(data, where):
                            yield from self._record(inner, op, b)
                    elif opcode == Opcode.STATISTICS and summary is not None:
                        self._check_statistics(where, _parse(Statistics, body))
                    elif opcode == Opcode.FOOTER:
                        self._check_footer(where, _parse(Footer, body), summary, f.read(), pos)
                        c.indexed = True
                        return
                    elif summary is None:
                        yield from self._record(where, opcode, body)
                except McapInputError:
                    raise
                except Exception as exc:  # a record that does not parse
                    self.fail(where, f"{type(exc).__name__}: {exc}")

    def _chunk_topics(self, f, size) -> str:
        """' (topics ...)': the topics the message indexes right after a chunk name, '' if none."""
        from mcap.opcode import Opcode

        here, ids = f.tell(), []
        try:
            while here + 11 <= size:
                head = f.read(11)
                if head[0] != Opcode.MESSAGE_INDEX:
                    break
                ids.append(struct.unpack_from("<H", head, 9)[0])
                (length,) = struct.unpack_from("<Q", head, 1)
                here += 9 + length
                f.seek(here)
        except (OSError, struct.error, IndexError):
            pass
        topics = sorted({self.c.channels[i].topic for i in ids if i in self.c.channels})
        return f" (topics {', '.join(topics)})" if topics else ""

    def _record(self, where, opcode, body):
        from mcap.opcode import Opcode
        from mcap.records import Channel, Message, Metadata, Schema

        c = self.c
        try:
            if opcode == Opcode.MESSAGE:
                msg = _parse(Message, body, len(body))
                where = f"{where} (channel {msg.channel_id})"
            elif opcode == Opcode.SCHEMA:
                rec = _parse(Schema, body)
                c.schemas[rec.id] = rec
                return
            elif opcode == Opcode.CHANNEL:
                rec = _parse(Channel, body)
                if rec.schema_id and rec.schema_id not in c.schemas:
                    self.fail(where, f"channel {rec.topic!r} refers to schema {rec.schema_id}, not defined before")
                c.channels[rec.id] = rec
                return
            elif opcode == Opcode.METADATA:
                rec = _parse(Metadata, body)
                c.metadata[rec.name] = dict(rec.metadata)
                return
            else:
                return  # header, indexes, attachments: covered by the data section's CRC
        except McapInputError:
            raise
        except Exception as exc:
            self.fail(where, f"{type(exc).__name__}: {exc}")
        ch = c.channels.get(msg.channel_id)
        if ch is None:
            self.fail(where, f"a message on channel {msg.channel_id}, not defined before")
        where = where.replace(f"(channel {msg.channel_id})", f"({ch.topic})")
        c.counts[ch.topic] = c.counts.get(ch.topic, 0) + 1
        c.last_log_ns[ch.topic] = msg.log_time
        self._sequence(ch, msg)
        if self.topics is None or ch.topic in self.topics:
            c.where = where
            yield c.schemas.get(ch.schema_id), ch, msg

    def _sequence(self, ch, msg):
        """A gap where one publisher's sequence numbers jump (a repeat is a latched message re-sent;
        numbers that go back mean several publishers: that channel is not checked)."""
        c = self.c
        if ch.id in c._multi or not msg.sequence:
            return
        prev = c._seq.get(ch.id)
        c._seq[ch.id] = (msg.sequence, msg.log_time)
        if prev is None or msg.sequence == prev[0]:
            return
        if msg.sequence < prev[0]:
            c._multi.add(ch.id)
            c.gaps = [g for g in c.gaps if g.topic != ch.topic]
            return
        if msg.sequence > prev[0] + 1:
            c.gaps.append(Gap(ch.topic, prev[0] + 1, msg.sequence - 1, prev[1], msg.log_time))

    def _check_statistics(self, where, stats):
        c = self.c
        total = sum(c.counts.values())
        if stats.message_count != total:
            self.fail(where, f"the summary counts {stats.message_count} messages, the data holds {total}")
        per_topic: Dict[str, int] = {}
        for cid, n in stats.channel_message_counts.items():
            ch = c.channels.get(cid)
            if ch is None and n:
                self.fail(where, f"the summary counts messages on channel {cid}, which the data never defines")
            if ch is not None:
                per_topic[ch.topic] = per_topic.get(ch.topic, 0) + n
        if {t: n for t, n in per_topic.items() if n} != c.counts:
            self.fail(where, "the summary's message counts per channel differ from the data's")

    def _check_footer(self, where, footer, summary, rest, pos):
        if rest != MAGIC:
            self.fail(f"offset {pos}", "no magic right after the footer")
        if footer.summary_crc:
            # from the summary's start through the footer's summary_offset_start field
            covered = summary[: len(summary) - 4]
            if zlib.crc32(covered) != footer.summary_crc:
                self.fail(where, "summary CRC mismatch")


def iter_messages(
    path, topics=None, contents: Optional[McapContents] = None
) -> Iterator[Tuple[object, object, object]]:
    """(schema, channel, message) of every message in file order, every record checked.

    A corruption found late (the data section's CRC is checked at its end) raises after earlier
    messages were yielded: use the messages only once the iteration ended without an error, or
    :func:`scan` the file first.

    Args:
        path: the .mcap file. topics: topic names to keep, None for all.
        contents: filled in while reading (channels, schemas, counts, indexed, truncated, gaps, where).
    Raises:
        McapInputError: missing, not an MCAP file, or corrupt (one line: the offset and what is wrong).
    """
    contents = contents if contents is not None else McapContents()
    yield from _Reader(path, None if topics is None else set(topics), contents).messages()


def scan(path) -> McapContents:
    """Read and check the whole file once: channels, schemas, message counts, gaps, truncation.

    Raises:
        McapInputError: missing, not an MCAP file, or corrupt.
    """
    contents = McapContents()
    for _ in iter_messages(path, topics=(), contents=contents):
        pass
    return contents


def in_log_time_order(records, window_ns: int = 5 * NS_PER_S):
    """Re-order (schema, channel, message) tuples by log_time with a bounded look-ahead.

    The recorder writes in log_time order; files of other writers (or of older versions of the recorder,
    which wrote in callback order) may be out of order by a backlog: a heap holding ``window_ns`` of log
    time sorts that out lazily.
    """
    heap: List[tuple] = []
    for k, rec in enumerate(records):
        heapq.heappush(heap, (rec[2].log_time, k, rec))
        while heap and heap[0][0] < rec[2].log_time - window_ns:
            yield heapq.heappop(heap)[2]
    while heap:
        yield heapq.heappop(heap)[2]


__all__ = [
    "PROFILE",
    "SCHEMA_ENCODING",
    "MESSAGE_ENCODING",
    "QOS_KEY",
    "HASH_KEY",
    "BAG_RECORD",
    "McapContents",
    "McapInputError",
    "Gap",
    "type_hash",
    "bag_info",
    "bag_yaml",
    "bag_record",
    "qos_to_dict",
    "qos_yaml",
    "qos_from_dict",
    "qos_from_yaml",
    "stamp_reader",
    "iter_messages",
    "scan",
    "in_log_time_order",
]
