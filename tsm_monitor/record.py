"""MCAP recording of the twin's topics, written the way rosbag2's MCAP storage (Jazzy) writes them.

:class:`McapRecorder` subscribes with ``raw=True`` (the CDR bytes go to the file untouched, no
deserialise/serialise round trip) and writes profile ``ros2``: one ``ros2msg`` schema per type with the
complete definition (tsm_msgs_py.definitions.message_definition), channels with message encoding
``cdr`` and metadata ``offered_qos_profiles`` and ``topic_type_hash`` (the RIHS01 hash of the type,
tsm_monitor.mcap_io), chunked, compressed, with chunk and data-section CRCs, indexed, with statistics
(messages per channel) in the summary, the ``rosbag2`` metadata record (serialized_metadata,
ros_distro) at the end of the data, and ``metadata.yaml`` (bag information, version 9) beside the file,
so the folder is a rosbag2 bag.

Times (rosbag2 writes publish_time = log_time): with ``time_base='sim'`` (the default) both are the
simulated time: the contract's stamps (header.stamp, the clock field of /clock, the counts/efficiency
padding), and for other topics (/parameter_events, /diagnostics, whose stamps are their node's own
clock) the latest /clock heard; what is heard before the first simulated time is logged at it. A bag of
15 simulated seconds lasts 15 s. After a reset of the simulation (simulated time back to 0) the log
times go on from where they were: stamp + the log time the previous epoch ended at. With
``time_base='wall'`` both are the middleware's reception time.
Messages are written in log_time order, so the chunks follow each other in time: every half
``flush_s`` the messages of the half period before are sorted and written, those of the latest half
period that are newer than its oldest one wait for the next turn.

No message lost: every subscription has a history of ``RECORD_DEPTH`` (1000; the contract's depth
where that is larger) with the contract's reliability and durability, so a recorder busy writing a chunk
or starved of CPU has 30 s of a 30 Hz topic to catch up before the middleware would drop anything on
its side; the middleware's own message-lost events are counted per topic (``lost``) and printed at the
end. Per topic the file holds every message from the first one heard: a gap could only come from the
transport (best effort) or from a publisher whose keep-last history overwrote a sample before the
recorder acknowledged it (reliable), and ``lost`` reports either (the reader finds it too, from the
publisher's sequence numbers: tsm_monitor.mcap_io.Gap).

Crash safety: every chunk goes to the OS as soon as it is complete (no user-space buffer) and a chunk
is ended every half ``flush_s`` wall seconds, so a recorder killed with SIGKILL loses about the last
``flush_s`` and leaves a file whose complete chunks read with a streaming reader (the footer, indexes
and metadata.yaml are missing): ``tsm-monitor report`` and ``tsm-replay`` read it up to its last
complete chunk on their own; with the mcap CLI, ``mcap recover killed.mcap -o fixed.mcap`` rewrites it
with indexes. A write that fails (full disk) stops the recording with one error line (``error``); the
file keeps its complete chunks and gets no summary.

Command line::

    tsm-record [--out FILE.mcap] [--topics T ...] [--duration S] [--compression zstd|lz4|none]
               [--time sim|wall] [--ros-args ...]

stops on SIGINT/SIGTERM (or after S wall seconds), writes what the middleware had already received
when the signal came and nothing received later (:meth:`McapRecorder.stop_at`, :func:`drain`), so per
topic the file is a contiguous run of what was published, and finishes it (summary and indexes).
``--time`` defaults to sim; ``--ros-args -p use_sim_time:=false`` selects wall time, ``true`` sim time.
Exit codes: 0, 1 the file could not be written, 2 bad arguments.
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass
from datetime import datetime
from typing import Callable, Dict, Optional, Tuple

from tsm_msgs_py import contract as tm
from tsm_sim.cli_common import EXIT_BAD_INPUT, EXIT_FAILED

from . import mcap_io

CHUNK_SIZE = 1024 * 1024  # bytes of uncompressed records per chunk (mcap's default)
FLUSH_S = 1.0  # wall seconds between forced chunk ends: at most this much is lost on SIGKILL
RECORD_DEPTH = 1000  # history depth of the recorder's subscriptions (backlog it can absorb)
TIME_BASES = ("sim", "wall")  # log_time = publish_time: simulated time, or the wall-clock reception time
DEFAULT_TIME_BASE = "sim"
# a chunk ends after each message of these types: rerun's MCAP decoder (`rerun mcap check --full`, the
# viewer) reads several point clouds of one chunk as out of order on every timeline
ONE_PER_CHUNK = frozenset({"sensor_msgs/msg/PointCloud2"})
EXTRA_TOPICS = {
    # not in the contract, recorded when something publishes them; stamps are not simulated time, but for
    # the frames (SIMULATED_EXTRAS)
    "/parameter_events": tm.TopicSpec(
        "/parameter_events",
        "rcl_interfaces/msg/ParameterEvent",
        tm.RELIABLE,
        tm.VOLATILE,
        1000,
        None,
        "parameter changes of every node",
    ),
    "/diagnostics": tm.TopicSpec(
        "/diagnostics", "diagnostic_msgs/msg/DiagnosticArray", tm.RELIABLE, tm.VOLATILE, 10, None, "diagnostics"
    ),
    # the sim node's frames (tf2_msgs, built by make install): world -> <prefix>vessel, the level frames
    "/tf": tm.TopicSpec(
        "/tf", "tf2_msgs/msg/TFMessage", tm.RELIABLE, tm.VOLATILE, 100, None, "TF: world -> <prefix>vessel"
    ),
    "/tf_static": tm.TopicSpec(
        "/tf_static",
        "tf2_msgs/msg/TFMessage",
        tm.RELIABLE,
        tm.TRANSIENT_LOCAL,
        1,
        None,
        "static TF: the level frames in the vessel frame",
    ),
}


# extras whose stamps are simulated time: the sim node stamps its transforms with it
SIMULATED_EXTRAS = frozenset({"/tf", "/tf_static"})


def _library() -> str:
    from mcap.writer import LIBRARY_IDENTIFIER

    try:
        from importlib.metadata import version

        ours = version("tsm-twin")
    except Exception:  # running from a source tree that is not installed
        ours = "0+unknown"
    return f"tsm_monitor.record/{ours}; {LIBRARY_IDENTIFIER}"


def compression_type(name: str):
    """mcap CompressionType from 'zstd', 'lz4' or 'none' (ValueError if the codec is not installed)."""
    from mcap.writer import CompressionType

    name = name.lower()
    if name == "zstd":
        import zstandard  # noqa: F401  (mcap compresses with it; a dependency of the mcap package)

        return CompressionType.ZSTD
    if name == "lz4":
        import lz4.frame  # noqa: F401

        return CompressionType.LZ4
    if name == "none":
        return CompressionType.NONE
    raise ValueError(f"unknown compression {name!r}: zstd, lz4 or none")


class _WriteThrough:
    """Binary file for mcap's Writer that hands every write to the OS at once.

    The Writer wraps raw files in a BufferedWriter; this object is not one, so nothing waits in user
    space and a killed process leaves every record it wrote complete (the page cache keeps it).
    """

    def __init__(self, path):
        self._f = open(path, "wb", buffering=0)

    def write(self, data) -> int:
        view = memoryview(data)
        done = 0
        while done < len(view):  # FileIO.write may write less than asked
            done += self._f.write(view[done:])
        return len(view)

    def tell(self) -> int:
        return self._f.tell()

    def flush(self):
        pass

    def close(self):
        self._f.close()


@dataclass
class _Topic:
    """A recorded topic: its spec, whether its stamps are simulated time, its stamp reader."""

    spec: tm.TopicSpec
    simulated: bool
    stamp: Optional[Callable[[bytes], Optional[int]]]


def resolve_topic(name) -> _Topic:
    """A topic to record from a TopicSpec, a contract name ('/tsm/particles' or 'particles'), an extra
    (/parameter_events, /diagnostics) or 'NAME:pkg/msg/Type[:best_effort][:transient_local]'.

    Raises:
        KeyError: an unknown name without a type.
    """
    if isinstance(name, tm.TopicSpec):
        spec, simulated = name, True
    elif name in EXTRA_TOPICS:
        spec, simulated = EXTRA_TOPICS[name], name in SIMULATED_EXTRAS
    elif ":" in name:
        spec, simulated = _custom_spec(name), True
    else:
        spec, simulated = tm.topic_spec(name), True
    return _Topic(spec, simulated, mcap_io.stamp_reader(spec.type))


def _custom_spec(text: str) -> tm.TopicSpec:
    """'NAME:TYPE[:best_effort][:transient_local]' -> TopicSpec (reliable, volatile, depth 10 otherwise)."""
    name, type_name, *flags = text.split(":")
    unknown = set(flags) - {tm.BEST_EFFORT, tm.TRANSIENT_LOCAL}
    if not name.startswith("/") or type_name.count("/") != 2 or unknown:
        raise KeyError(f"bad topic {text!r}: use /name:pkg/msg/Type[:best_effort][:transient_local]")
    rel = tm.BEST_EFFORT if tm.BEST_EFFORT in flags else tm.RELIABLE
    dur = tm.TRANSIENT_LOCAL if tm.TRANSIENT_LOCAL in flags else tm.VOLATILE
    return tm.TopicSpec(name, type_name, rel, dur, 10)


def default_topics():
    """Every contract topic, then /parameter_events and /diagnostics."""
    return list(tm.TOPICS) + list(EXTRA_TOPICS)


def subscription_qos(spec: tm.TopicSpec, depth: int = RECORD_DEPTH, node=None):
    """The recorder's QoS for a topic: the contract's reliability and durability (so it matches the
    publisher exactly and gets latched messages), a history deep enough to absorb a backlog. With
    ``node``, it adapts as rosbag2 does: best effort when a publisher in the graph offers only that
    (``publish.particles_reliability: best_effort``)."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    rel = ReliabilityPolicy.RELIABLE if spec.reliability == tm.RELIABLE else ReliabilityPolicy.BEST_EFFORT
    if node is not None and any(
        i.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT for i in node.get_publishers_info_by_topic(spec.name)
    ):
        rel = ReliabilityPolicy.BEST_EFFORT
    dur = DurabilityPolicy.TRANSIENT_LOCAL if spec.durability == tm.TRANSIENT_LOCAL else DurabilityPolicy.VOLATILE
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=max(int(depth), spec.depth), reliability=rel, durability=dur
    )


def offered_profiles(node, spec: tm.TopicSpec) -> list:
    """QoS profiles the topic's publishers offer now (what rosbag2 stores), one per publisher.

    The middleware reports history and depth of remote publishers as unknown; the contract's history
    (keep_last, spec.depth) fills them in, so a replay offers the depth latched topics had. With no
    publisher in the graph (yet), the contract's profile stands for it.
    """
    from rclpy.duration import Infinite
    from rclpy.qos import HistoryPolicy

    out = []
    for info in node.get_publishers_info_by_topic(spec.name):
        q = info.qos_profile
        if q.history in (HistoryPolicy.UNKNOWN, HistoryPolicy.SYSTEM_DEFAULT) or q.depth == 0:
            q.history, q.depth = HistoryPolicy.KEEP_LAST, spec.depth
        out.append(q)
    if not out:
        q = tm.qos_profile(spec)
        q.deadline = q.lifespan = q.liveliness_lease_duration = Infinite  # "unspecified", as offered
        out.append(q)
    return out


class RecorderError(OSError):
    """The output file cannot be created or written (one line for the user)."""


def _os_error(path, exc) -> str:
    return f"cannot write {path}: {exc.strerror or exc}"


def time_base_of(node, requested: Optional[str] = None) -> str:
    """The time base a recorder on ``node`` uses: ``requested`` ('sim' or 'wall'), else the node's
    ``use_sim_time`` where it was set (true: 'sim', false: 'wall'), else 'sim'.

    Raises:
        ValueError: an unknown name, or a request that contradicts a use_sim_time that was set.
    """
    if requested is not None and requested not in TIME_BASES:
        raise ValueError(f"time base {requested!r}: use one of {', '.join(TIME_BASES)}")
    override = getattr(node, "_parameter_overrides", {}).get("use_sim_time")
    if override is None:
        return requested or DEFAULT_TIME_BASE
    from_param = "sim" if bool(override.value) else "wall"
    if requested is not None and requested != from_param:
        raise ValueError(
            f"--time {requested} contradicts use_sim_time:={str(bool(override.value)).lower()} "
            f"(use_sim_time true records on simulated time, false on wall time)"
        )
    return from_param


class McapRecorder:
    """Record topics of a node into an MCAP file (rosbag2's layout); the node's executor runs it.

    Args:
        node: the rclpy Node that owns the subscriptions (tsm-record's own, the monitor's, ...).
        path: output .mcap file (overwritten). ``metadata.yaml`` is written beside it at the end.
        topics: names or TopicSpecs (see :func:`resolve_topic`); None = :func:`default_topics`.
        compression: 'zstd' (default), 'lz4' or 'none', per chunk.
        chunk_size: uncompressed bytes per chunk. flush_s: wall seconds between forced chunk ends.
        depth: history depth of the subscriptions. callback_group: for the subscriptions and the timer.
        time_base: 'sim' (default): log_time = publish_time = the simulated time (the message's stamp,
            else the latest /clock); 'wall': the middleware's reception time.
        metadata_yaml: write ``metadata.yaml`` (rosbag2's bag information) beside the file.
    Attributes:
        counts: topic -> messages recorded. path: the file. time_base: 'sim' or 'wall'.
        matched: topic -> publishers matched now (the middleware's matched events).
        lost: topic -> messages the middleware reports lost before they reached the subscription.
        late: topic -> messages received after :meth:`stop_at`'s time (not written).
        reordered: topic -> messages that arrived later than the reorder window allowed and were
            logged at the time already written instead of their own (0 normally).
        error: None, or the one-line reason the file could not be written (full disk ...); the
            recording stopped there, and the file reads up to its last complete chunk.
    The callbacks take a lock, so a MultiThreadedExecutor may run them in parallel. To stop without
    losing what was already received, call :meth:`stop_at` and run :func:`drain` on the node's
    executor before :meth:`close`.
    """

    def __init__(
        self,
        node,
        path,
        topics=None,
        compression="zstd",
        chunk_size=CHUNK_SIZE,
        flush_s=FLUSH_S,
        depth=RECORD_DEPTH,
        callback_group=None,
        time_base=DEFAULT_TIME_BASE,
        metadata_yaml=True,
    ):
        from mcap.writer import Writer
        from rclpy.clock import Clock, ClockType
        from tsm_msgs_py.definitions import message_definition

        if time_base not in TIME_BASES:
            raise ValueError(f"time_base = {time_base!r}: use one of {', '.join(TIME_BASES)}")
        self.node, self.path, self.compression, self.time_base = node, str(path), compression.lower(), time_base
        codec = compression_type(self.compression)
        self.topics = [
            resolve_topic(t)
            for t in (default_topics() if topics is None else topics)
            if not (t in EXTRA_TOPICS and not _importable(EXTRA_TOPICS[t].type))
        ]
        if int(depth) < 1:
            raise ValueError(f"depth = {depth!r}: the history depth must be an integer >= 1")
        names = [t.spec.name for t in self.topics]
        self.counts: Dict[str, int] = {n: 0 for n in names}
        self.matched: Dict[str, int] = {n: 0 for n in names}
        self.lost: Dict[str, int] = {n: 0 for n in names}
        self.late: Dict[str, int] = {n: 0 for n in names}
        self.reordered: Dict[str, int] = {n: 0 for n in names}
        self.error: Optional[str] = None
        self._clock_topic = tm.TOPIC_CLOCK in names
        self._cutoff_ns: Optional[int] = None
        self._lock = threading.Lock()
        self._closed = False
        self._sim_ns: Optional[int] = None  # the latest simulated time heard [ns]
        self._first_sim_ns: Optional[int] = None
        self._offset_ns = 0  # log_time - stamp of the latest epoch (a reset starts one)
        self._topic_off: Dict[str, int] = {}  # topic -> the offset of the epoch its stamps are in
        self._topic_last: Dict[str, int] = {}  # topic -> its last stamp
        self._max_log_ns = 0
        self._buf: list = []  # [log_ns or None, k, channel, topic, data, sequence, tick, recv_ns]
        self._k, self._tick = 0, 0
        self._written_ns: Optional[int] = None  # the last log_time written: the file is in order up to it
        self._log_range: Optional[Tuple[int, int]] = None
        self._schemas: Dict[str, int] = {}
        self._channels: Dict[str, int] = {}
        self._channel_info: Dict[str, tuple] = {}  # topic -> (type, offered QoS mappings, type hash)
        self._alone: set = set()  # channels of ONE_PER_CHUNK types
        # the work of a topic's first message done now, so that no callback is slower than the others
        self._definitions = {t.spec.type: message_definition(t.spec.type).encode("utf-8") for t in self.topics}
        self._hashes = {t.spec.type: mcap_io.type_hash(t.spec.type) for t in self.topics}
        self._yaml_path = (
            os.path.join(os.path.dirname(os.path.abspath(self.path)), "metadata.yaml") if metadata_yaml else None
        )
        try:
            self._drop_stale_yaml()
            self._file = _WriteThrough(self.path)
            self._writer = Writer(self._file, chunk_size=chunk_size, compression=codec, enable_data_crcs=True)
            self._writer.start(profile=mcap_io.PROFILE, library=_library())
        except OSError as exc:
            raise RecorderError(_os_error(self.path, exc)) from None
        self._subs = [self._subscribe(t, depth, callback_group) for t in self.topics]
        # steady clock: a node on simulated time (use_sim_time) must still flush while the sim is paused.
        # Every half period the messages of the period before are written (sorted by log_time) and the
        # chunk is ended: a SIGKILL loses at most about flush_s of wall time.
        self._timer = node.create_timer(
            flush_s / 2, self._on_tick, callback_group, clock=Clock(clock_type=ClockType.STEADY_TIME)
        )

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _drop_stale_yaml(self):
        """A metadata.yaml beside the file that describes an earlier recording of this file name."""
        if self._yaml_path and os.path.exists(self._yaml_path):
            import yaml

            try:
                with open(self._yaml_path) as fh:
                    info = (yaml.safe_load(fh) or {}).get(mcap_io.BAG_INFO_KEY) or {}
            except (OSError, ValueError, AttributeError, yaml.YAMLError):
                return
            if os.path.basename(self.path) in (info.get("relative_file_paths") or []):
                os.remove(self._yaml_path)

    def _subscribe(self, topic: _Topic, depth, group):
        from rclpy.event_handler import SubscriptionEventCallbacks

        spec = topic.spec
        events = SubscriptionEventCallbacks(
            matched=lambda st: self._on_matched(spec.name, st), message_lost=lambda st: self._on_lost(spec.name, st)
        )
        return self.node.create_subscription(
            spec.msg_class(),
            spec.name,
            lambda data, info: self._on_message(topic, data, info),
            subscription_qos(spec, depth, self.node),
            callback_group=group,
            event_callbacks=events,
            raw=True,
        )

    def _on_matched(self, name, status):
        self.matched[name] = int(status.current_count)

    def _on_lost(self, name, status):
        self.lost[name] = int(status.total_count)

    def stop_at(self, t_ns: Optional[int] = None):
        """Write from now on only messages the middleware received at or before ``t_ns`` [ns, wall clock;
        default now]: what was in flight when a stop was asked for still goes in (:func:`drain`), what
        publishers send afterwards does not. Per topic, once one message is past the time every later
        one is too, so the file stays a contiguous run of each topic's publications."""
        with self._lock:
            self._cutoff_ns = time.time_ns() if t_ns is None else int(t_ns)

    def _stamp(self, topic: _Topic, data: bytes) -> Optional[int]:
        """Simulated stamp [ns] of a message of a topic whose stamps are simulated time, else None."""
        if not (topic.simulated and topic.stamp):
            return None
        try:
            return topic.stamp(data)
        except Exception:  # a malformed message still gets recorded, stamped by the clock
            return None

    def _on_message(self, topic: _Topic, data: bytes, info: dict):
        """Take one message: log_time = publish_time = its simulated time (or its reception time)."""
        recv_ns = int(info.get("received_timestamp") or 0) or time.time_ns()
        stamp = self._stamp(topic, data)
        name = topic.spec.name
        with self._lock:
            if self._closed or self.error:
                return
            if self._cutoff_ns is not None and (recv_ns > self._cutoff_ns or self.late[name]):
                self.late[name] += 1
                return
            if stamp is not None and self.time_base == "sim":
                stamp = self._epoch(name, stamp)
            if stamp is not None and (name == tm.TOPIC_CLOCK or not self._clock_topic):
                self._sim_ns = stamp if self._sim_ns is None else max(self._sim_ns, stamp)
                if self._first_sim_ns is None:
                    self._first_sim_ns = stamp
            if self.time_base == "wall":
                log_ns = recv_ns
            else:
                log_ns = stamp if stamp is not None else self._sim_ns  # None: no simulated time heard yet
                if log_ns is not None:
                    self._max_log_ns = max(self._max_log_ns, log_ns)
            try:
                cid = self._channels.get(name) or self._register(topic)
            except OSError as exc:
                self._fail(exc)
                return
            seq = int(info.get("publication_sequence_number") or 0) & 0xFFFFFFFF
            self._buf.append(
                [None if log_ns is None else max(0, log_ns), self._k, cid, name, data, seq, self._tick, recv_ns]
            )
            self._k += 1
            self.counts[name] += 1

    def _epoch(self, name, stamp) -> int:
        """A stamp in log time. A topic whose simulated time goes back (the simulation was reset to t = 0)
        enters a new epoch that starts where the log times so far ended; the topics that follow it back
        join that epoch, so log_time goes on forward (the lock is held)."""
        last = self._topic_last.get(name)
        self._topic_last[name] = stamp
        off = self._topic_off.get(name, 0)
        if last is not None and stamp < last:
            if off == self._offset_ns:  # the first topic back: a new epoch
                self._offset_ns = max(off, self._max_log_ns - stamp)
            off = self._topic_off[name] = self._offset_ns
        return stamp + off

    def _register(self, topic: _Topic) -> int:
        """Schema (once per type) and channel of a topic, at its first message (its publisher is known)."""
        from tsm_msgs_py.definitions import schema_name

        spec = topic.spec
        sid = self._schemas.get(spec.type)
        if sid is None:
            sid = self._writer.register_schema(
                schema_name(spec.type), mcap_io.SCHEMA_ENCODING, self._definitions[spec.type]
            )
            self._schemas[spec.type] = sid
        offers = [mcap_io.qos_to_dict(p) for p in offered_profiles(self.node, spec)]
        digest = self._hashes[spec.type]
        meta = {mcap_io.QOS_KEY: yaml_dump(offers), mcap_io.HASH_KEY: digest}
        cid = self._writer.register_channel(spec.name, mcap_io.MESSAGE_ENCODING, sid, meta)
        self._channels[spec.name] = cid
        if spec.type in ONE_PER_CHUNK:
            self._alone.add(cid)
        self._channel_info[spec.name] = (schema_name(spec.type), offers, digest)
        return cid

    # ------------------------------------------------------------------ writing in log_time order
    def _on_tick(self):
        """Write what arrived before this period and is not newer than the oldest message of this
        period (a later arrival can only be older than that if it lagged a whole period), end the chunk."""
        with self._lock:
            if self._closed or self.error:
                return
            recent = [e[0] for e in self._buf if e[6] == self._tick and e[0] is not None]
            self._tick += 1
            frontier = min(recent) if recent else None  # messages heard before any simulated time wait for it
            self._write(lambda e: e[0] is not None and (frontier is None or e[0] <= frontier), end_chunk=True)

    def flush(self):
        """Write every message taken so far and end the chunk (hand it to the OS); on simulated time,
        those heard before any simulated time wait for it (or for close())."""
        with self._lock:
            if not self._closed and not self.error:
                self._write(lambda e: e[0] is not None, end_chunk=True)

    def _write(self, take, end_chunk=False):
        """Write the buffered messages for which ``take`` holds, sorted by log_time (the lock is held).
        log_time never goes back: one that would is raised to the last written (``reordered``)."""
        for e in self._buf:
            if e[0] is None and self._first_sim_ns is not None:
                e[0] = self._first_sim_ns  # heard before the first simulated time: logged at it
        out = [e for e in self._buf if take(e)]
        if not out:
            return
        keep = [e for e in self._buf if not take(e)]
        out.sort(key=lambda e: (e[0] if e[0] is not None else e[7], e[1]))
        try:
            for e in out:
                log_ns = e[0] if e[0] is not None else e[7]  # no simulated time ever: its reception
                if self._written_ns is not None and log_ns < self._written_ns:
                    log_ns = self._written_ns
                    self.reordered[e[3]] += 1
                self._writer.add_message(e[2], log_time=log_ns, data=e[4], publish_time=log_ns, sequence=e[5])
                if e[2] in self._alone:
                    self._writer.flush()
                self._written_ns = log_ns
                lo, hi = self._log_range or (log_ns, log_ns)
                self._log_range = (min(lo, log_ns), max(hi, log_ns))
            self._buf = keep
            if end_chunk:
                self._writer.flush()
        except OSError as exc:
            self._fail(exc)

    def _fail(self, exc):
        """A write failed (full disk, I/O error): stop recording, keep what is on disk (the lock is held)."""
        self.error = _os_error(self.path, exc)
        self._buf = []
        try:
            self._file.close()
        except OSError:
            pass
        try:
            self.node.get_logger().error(
                f"{self.error}; recording stopped, the file reads up to its last complete chunk"
            )
        except Exception:  # context already shut down
            pass

    def bag_info(self) -> dict:
        """The rosbag2 bag information of what was written (metadata.yaml's mapping)."""
        lo, hi = self._log_range or (0, 0)
        topics = [
            (name, *self._channel_info[name][:2], self._channel_info[name][2], self.counts[name])
            for name in self._channels
        ]
        return mcap_io.bag_info(
            os.path.basename(self.path), topics, lo, hi, custom_data={"tsm.time_base": self.time_base}
        )

    def close(self) -> Dict[str, int]:
        """Finish the file (every message taken, the rosbag2 metadata record, summary with statistics,
        indexes, footer) and write metadata.yaml beside it; returns counts.

        After a write error (``error``) nothing more is written: the file keeps its complete chunks
        and gets no summary, and no metadata.yaml is written. Safe to call twice and after the ROS
        context was shut down (SIGINT): the file needs no ROS.
        """
        with self._lock:
            if self._closed:
                return dict(self.counts)
            self._closed = True
            if not self.error:
                try:
                    self._write(lambda e: True, end_chunk=True)
                    if not self.error:
                        info = self.bag_info()
                        self._writer.add_metadata(mcap_io.BAG_RECORD, mcap_io.bag_record(info))
                        self._writer.finish()
                        self._file.close()
                        if self._yaml_path:
                            tmp = self._yaml_path + ".tmp"
                            with open(tmp, "w") as fh:
                                fh.write(mcap_io.bag_yaml(info))
                            os.replace(tmp, self._yaml_path)
                except OSError as exc:
                    self._fail(exc)
        for ent, destroy in [(s, self.node.destroy_subscription) for s in self._subs] + [
            (self._timer, self.node.destroy_timer)
        ]:
            try:
                destroy(ent)
            except Exception:  # node or context already gone: nothing left to release
                pass
        return dict(self.counts)

    def summary_lines(self):
        """Human-readable lines: file, size, compression, time base, then messages per topic (and any
        the middleware reported lost); the write error, if any, last."""
        size = os.path.getsize(self.path) if os.path.exists(self.path) else 0
        lines = [
            (
                f"{self.path}: {sum(self.counts.values())} messages, {size / 1e6:.2f} MB, "
                f"compression {self.compression}, {self.time_base} time, lost {sum(self.lost.values())}"
            )
        ]
        for topic, n in self.counts.items():
            notes = [f"{self.lost[topic]} lost on the way"] if self.lost[topic] else []
            notes += [f"{self.reordered[topic]} logged late"] if self.reordered[topic] else []
            lines.append(f"  {n:>7}  {topic}" + (f"  ({', '.join(notes)})" if notes else ""))
        if self.error:
            lines.append(f"error: {self.error}")
        return lines


def yaml_dump(data) -> str:
    import yaml

    return yaml.safe_dump(data, sort_keys=False, default_flow_style=False)


def _importable(type_name: str) -> bool:
    try:
        tm.message_class(type_name)
        return True
    except (ImportError, AttributeError):
        return False


# ---------------------------------------------------------------------------- command line
def build_parser():
    p = argparse.ArgumentParser(
        prog="tsm-record",
        description="Record the twin's topics into an MCAP file (rosbag2's layout).",
        epilog="Standard ROS arguments follow --ros-args. SIGINT/SIGTERM stop and finish the file. A file "
        "left by a killed recorder still reads (tsm-replay, tsm-monitor report) up to its last "
        "complete chunk; 'mcap recover' rewrites it with indexes.",
    )
    p.add_argument("--out", "-o", help="output file (default: tsm_YYYYmmdd_HHMMSS.mcap here)")
    p.add_argument(
        "--topics",
        nargs="+",
        metavar="T",
        help="topics: contract names (/tsm/particles or particles), /parameter_events, "
        "/diagnostics, or /name:pkg/msg/Type[:best_effort][:transient_local] "
        "(default: all of the contract and both extras)",
    )
    p.add_argument("--duration", type=float, metavar="S", help="stop after S wall seconds")
    p.add_argument("--compression", default="zstd", choices=("zstd", "lz4", "none"))
    p.add_argument("--chunk-size", type=int, default=CHUNK_SIZE, metavar="BYTES")
    p.add_argument(
        "--time",
        choices=TIME_BASES,
        default=None,
        help="log_time (= publish_time): sim = the simulated time (the messages' stamps, else the "
        "latest /clock), wall = the reception time (default: sim, or wall where the node's "
        "use_sim_time is set false)",
    )
    p.add_argument(
        "--depth",
        type=int,
        default=RECORD_DEPTH,
        help=f"history depth of the subscriptions (default {RECORD_DEPTH}, at least the contract's)",
    )
    return p


def _split_ros_args(argv):
    """(our arguments, arguments for rclpy.init or None)."""
    if "--ros-args" in argv:
        i = argv.index("--ros-args")
        return argv[:i], ["tsm-record"] + argv[i:]
    return argv, None


class _StopFlag:
    """SIGINT/SIGTERM set this instead of shutting ROS down, so the recorder can still take what the
    middleware already received (and acknowledged) before it finishes the file."""

    def __init__(self):
        self.signal = None
        self.time_ns = None  # wall clock [ns] when the handler ran (the recorder's cut-off)
        self._old = {sig: signal.signal(sig, self._handler) for sig in (signal.SIGINT, signal.SIGTERM)}

    def _handler(self, signum, frame):
        if self.signal is None:
            self.time_ns = time.time_ns()
        self.signal = signum

    def restore(self):
        """Put the previous handlers back (main() may run inside another program)."""
        for sig, handler in self._old.items():
            signal.signal(sig, handler)


def _spin(executor, stop: _StopFlag, duration, recorder=None):
    """Spin until a signal arrived or ``duration`` wall seconds passed; with a recorder, print each
    change of the number of publishers matched on a topic (one line, 'matched N publisher(s): T')."""
    t_end = math.inf if duration is None else time.monotonic() + duration
    seen = {}
    while stop.signal is None and time.monotonic() < t_end:
        executor.spin_once(timeout_sec=0.05)
        if recorder is not None and recorder.matched != seen:
            for topic, n in recorder.matched.items():
                if seen.get(topic, 0) != n:
                    print(f"matched {n} publisher(s): {topic}", flush=True)
            seen = dict(recorder.matched)


def drain(executor, recorder, quiet_s=0.2, max_s=2.0):
    """Run the callbacks of messages already received until none was written for quiet_s (at most
    max_s) [s].

    Without this, messages a reliable publisher saw acknowledged just before the stop would be in the
    subscriptions' queues but never written. With publishers still running, call
    :meth:`McapRecorder.stop_at` first: then only what arrived before the stop counts.
    """
    t_end = time.monotonic() + max_s
    last, t_last = sum(recorder.counts.values()), time.monotonic()
    while time.monotonic() < t_end and time.monotonic() - t_last < quiet_s:
        executor.spin_once(timeout_sec=0.02)
        n = sum(recorder.counts.values())
        if n != last:
            last, t_last = n, time.monotonic()


def main(argv=None) -> int:
    """tsm-record: returns 0 after a clean stop, 1 when the file could not be written (full disk ...),
    2 for bad arguments."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.signals import SignalHandlerOptions

    argv = list(sys.argv[1:] if argv is None else argv)
    ours, ros_args = _split_ros_args(argv)
    args = build_parser().parse_args(ours)
    out = args.out or datetime.now().strftime("tsm_%Y%m%d_%H%M%S.mcap")
    try:
        for t in args.topics or ():
            resolve_topic(t)  # unknown names and bad types fail here, before the file exists
        compression_type(args.compression)
        if args.depth < 1:
            raise ValueError(f"--depth {args.depth}: the history depth must be an integer >= 1")
        if os.path.dirname(out) and not os.path.isdir(os.path.dirname(out)):
            raise ValueError(f"no such directory: {os.path.dirname(out)}")
    except (KeyError, ValueError, ImportError) as exc:
        print(f"tsm-record: {exc.args[0] if exc.args else exc}", file=sys.stderr)
        return 2
    stop = _StopFlag()
    rclpy.init(args=ros_args, signal_handler_options=SignalHandlerOptions.NO)
    node = Node("tsm_record")
    try:
        base = time_base_of(node, args.time)
        recorder = McapRecorder(
            node,
            out,
            args.topics,
            compression=args.compression,
            chunk_size=args.chunk_size,
            depth=args.depth,
            time_base=base,
        )
    except (ValueError, RecorderError) as exc:
        print(f"tsm-record: {exc}", file=sys.stderr)
        node.destroy_node()
        rclpy.try_shutdown()
        stop.restore()
        return EXIT_BAD_INPUT if isinstance(exc, ValueError) else EXIT_FAILED
    try:
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        print(f"recording {len(recorder.topics)} topics to {out}", flush=True)
        _spin(executor, stop, args.duration, recorder)
        recorder.stop_at(stop.time_ns)  # the signal's time, or now (--duration)
        drain(executor, recorder)
    finally:
        recorder.close()
        print("\n".join(recorder.summary_lines()), flush=True)
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
        stop.restore()
    if recorder.error:
        print(f"tsm-record: {recorder.error}", file=sys.stderr)
        return EXIT_FAILED
    return 0


if __name__ == "__main__":
    sys.exit(main())
