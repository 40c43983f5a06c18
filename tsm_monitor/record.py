"""MCAP recording of the twin's topics, written the way rosbag2's MCAP storage writes them.

:class:`McapRecorder` subscribes with ``raw=True`` (the CDR bytes go to the file untouched, no
deserialise/serialise round trip) and writes profile ``ros2``: one ``ros2msg`` schema per type with the
complete definition (tsm_msgs_py.definitions.message_definition), channels with message encoding
``cdr`` and metadata ``offered_qos_profiles`` (tsm_monitor.mcap_io), chunked, compressed, indexed,
with statistics (messages per channel) in the summary.

Times: log_time is the reception time [ns, wall clock] from the middleware's message info;
publish_time is the simulated time the message is about: the contract's stamps (header.stamp, the clock
field of /clock, the counts/efficiency padding), for other topics (/parameter_events, /diagnostics,
whose stamps are their node's own clock) the latest /clock seen, else the reception time.

No message lost: every subscription has a history of ``RECORD_DEPTH`` (1000; the contract's depth
where that is larger) with the contract's reliability and durability, so a recorder busy writing a chunk
or starved of CPU has 30 s of a 30 Hz topic to catch up before the middleware would drop anything on
its side; the middleware's own message-lost events are counted per topic (``lost``) and printed at the
end. Per topic the file holds every message from the first one heard: a gap could only come from the
transport (best effort) or from a publisher whose keep-last history overwrote a sample before the
recorder acknowledged it (reliable), and ``lost`` reports either.

Crash safety: every chunk goes to the OS as soon as it is complete (no user-space buffer) and the chunk
in progress is closed every ``flush_s`` wall seconds, so a recorder killed with SIGKILL leaves a file
whose complete chunks read with a streaming reader (the footer and indexes are missing):
``tsm-monitor report`` and ``tsm-replay`` fall back to it on their own; with the mcap CLI,
``mcap recover killed.mcap -o fixed.mcap`` rewrites it with indexes.

Command line::

    tsm-record [--out FILE.mcap] [--topics T ...] [--duration S] [--compression zstd|lz4|none]
               [--ros-args ...]

stops on SIGINT/SIGTERM (or after S wall seconds), writes what the middleware had already received
when the signal came and nothing received later (:meth:`McapRecorder.stop_at`, :func:`drain`), so per
topic the file is a contiguous run of what was published, and finishes it (summary and indexes).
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
from typing import Callable, Dict, Optional

from tsm_msgs_py import contract as tm

from . import mcap_io

CHUNK_SIZE = 1024 * 1024     # bytes of uncompressed records per chunk (mcap's default)
FLUSH_S = 1.0                # wall seconds between forced chunk ends: at most this much is lost on SIGKILL
RECORD_DEPTH = 1000          # history depth of the recorder's subscriptions (backlog it can absorb)
EXTRA_TOPICS = {
    # not in the contract, recorded when something publishes them; stamps are not simulated time
    "/parameter_events": tm.TopicSpec("/parameter_events", "rcl_interfaces/msg/ParameterEvent", tm.RELIABLE,
                                      tm.VOLATILE, 1000, None, "parameter changes of every node"),
    "/diagnostics": tm.TopicSpec("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray", tm.RELIABLE,
                                 tm.VOLATILE, 10, None, "diagnostics"),
}


def _library() -> str:
    from mcap.writer import LIBRARY_IDENTIFIER
    try:
        from importlib.metadata import version
        ours = version("tsm-twin")
    except Exception:   # running from a source tree that is not installed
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
        while done < len(view):   # FileIO.write may write less than asked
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
        spec, simulated = EXTRA_TOPICS[name], False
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


def subscription_qos(spec: tm.TopicSpec, depth: int = RECORD_DEPTH):
    """The recorder's QoS for a topic: the contract's reliability and durability (so it matches the
    publisher exactly and gets latched messages), a history deep enough to absorb a backlog."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    rel = ReliabilityPolicy.RELIABLE if spec.reliability == tm.RELIABLE else ReliabilityPolicy.BEST_EFFORT
    dur = DurabilityPolicy.TRANSIENT_LOCAL if spec.durability == tm.TRANSIENT_LOCAL else DurabilityPolicy.VOLATILE
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=max(int(depth), spec.depth), reliability=rel,
                      durability=dur)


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
        q.deadline = q.lifespan = q.liveliness_lease_duration = Infinite   # "unspecified", as offered
        out.append(q)
    return out


class McapRecorder:
    """Record topics of a node into an MCAP file (rosbag2's layout); the node's executor runs it.

    Args:
        node: the rclpy Node that owns the subscriptions (tsm-record's own, the monitor's, ...).
        path: output .mcap file (overwritten).
        topics: names or TopicSpecs (see :func:`resolve_topic`); None = :func:`default_topics`.
        compression: 'zstd' (default), 'lz4' or 'none', per chunk.
        chunk_size: uncompressed bytes per chunk. flush_s: wall seconds between forced chunk ends.
        depth: history depth of the subscriptions. callback_group: for the subscriptions and the timer.
    Attributes:
        counts: topic -> messages written. path: the file.
        matched: topic -> publishers matched now (the middleware's matched events).
        lost: topic -> messages the middleware reports lost before they reached the subscription.
        late: topic -> messages received after :meth:`stop_at`'s time (not written).
    The callbacks take a lock, so a MultiThreadedExecutor may run them in parallel. To stop without
    losing what was already received, call :meth:`stop_at` and run :func:`drain` on the node's
    executor before :meth:`close`.
    """

    def __init__(self, node, path, topics=None, compression="zstd", chunk_size=CHUNK_SIZE, flush_s=FLUSH_S,
                 depth=RECORD_DEPTH, callback_group=None):
        from mcap.writer import Writer
        from rclpy.clock import Clock, ClockType
        from tsm_msgs_py.definitions import message_definition

        self.node, self.path, self.compression = node, str(path), compression.lower()
        codec = compression_type(self.compression)
        self.topics = [resolve_topic(t) for t in (default_topics() if topics is None else topics)
                       if not (t in EXTRA_TOPICS and not _importable(EXTRA_TOPICS[t].type))]
        if int(depth) < 1:
            raise ValueError(f"depth = {depth!r}: the history depth must be an integer >= 1")
        self.counts: Dict[str, int] = {t.spec.name: 0 for t in self.topics}
        self.matched: Dict[str, int] = {t.spec.name: 0 for t in self.topics}
        self.lost: Dict[str, int] = {t.spec.name: 0 for t in self.topics}
        self.late: Dict[str, int] = {t.spec.name: 0 for t in self.topics}
        self._cutoff_ns: Optional[int] = None
        self._lock = threading.Lock()
        self._closed, self._pending, self._clock_ns = False, False, None
        self._schemas: Dict[str, int] = {}
        self._channels: Dict[str, int] = {}
        # the work of a topic's first message done now, so that no callback is slower than the others
        self._definitions = {t.spec.type: message_definition(t.spec.type).encode("utf-8") for t in self.topics}
        self._file = _WriteThrough(self.path)
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=codec)
        self._writer.start(profile=mcap_io.PROFILE, library=_library())
        self._subs = [self._subscribe(t, depth, callback_group) for t in self.topics]
        # steady clock: a node on simulated time (use_sim_time) must still flush while the sim is paused
        self._timer = node.create_timer(flush_s, self.flush, callback_group,
                                        clock=Clock(clock_type=ClockType.STEADY_TIME))

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _subscribe(self, topic: _Topic, depth, group):
        from rclpy.event_handler import SubscriptionEventCallbacks

        spec = topic.spec
        events = SubscriptionEventCallbacks(
            matched=lambda st: self._on_matched(spec.name, st),
            message_lost=lambda st: self._on_lost(spec.name, st))
        return self.node.create_subscription(spec.msg_class(), spec.name,
                                             lambda data, info: self._on_message(topic, data, info),
                                             subscription_qos(spec, depth), callback_group=group,
                                             event_callbacks=events, raw=True)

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
        except Exception:   # a malformed message still gets recorded, stamped by the clock
            return None

    def _on_message(self, topic: _Topic, data: bytes, info: dict):
        """Write one message: log_time = reception [ns wall], publish_time = simulated stamp [ns]."""
        log_ns = int(info.get("received_timestamp") or 0) or time.time_ns()
        stamp = self._stamp(topic, data)
        name = topic.spec.name
        with self._lock:
            if self._closed:
                return
            if self._cutoff_ns is not None and (log_ns > self._cutoff_ns or self.late[name]):
                self.late[name] += 1
                return
            if name == tm.TOPIC_CLOCK and stamp is not None:
                self._clock_ns = stamp
            if stamp is None:
                stamp = self._clock_ns if self._clock_ns is not None else log_ns
            cid = self._channels.get(name) or self._register(topic)
            seq = int(info.get("publication_sequence_number") or 0) & 0xFFFFFFFF
            self._writer.add_message(cid, log_time=log_ns, data=data, publish_time=max(0, stamp), sequence=seq)
            self.counts[name] += 1
            self._pending = True

    def _register(self, topic: _Topic) -> int:
        """Schema (once per type) and channel of a topic, at its first message (its publisher is known)."""
        from tsm_msgs_py.definitions import schema_name

        spec = topic.spec
        sid = self._schemas.get(spec.type)
        if sid is None:
            sid = self._writer.register_schema(schema_name(spec.type), mcap_io.SCHEMA_ENCODING,
                                               self._definitions[spec.type])
            self._schemas[spec.type] = sid
        meta = {mcap_io.QOS_KEY: mcap_io.qos_yaml(offered_profiles(self.node, spec))}
        cid = self._writer.register_channel(spec.name, mcap_io.MESSAGE_ENCODING, sid, meta)
        self._channels[spec.name] = cid
        return cid

    def flush(self):
        """End the chunk in progress and hand it to the OS (the timer calls this every flush_s)."""
        with self._lock:
            if not self._closed and self._pending:
                self._writer.flush()
                self._pending = False

    def close(self) -> Dict[str, int]:
        """Finish the file (last chunk, summary with statistics, indexes, footer); returns counts.

        Safe to call twice and after the ROS context was shut down (SIGINT): the file needs no ROS.
        """
        with self._lock:
            if self._closed:
                return dict(self.counts)
            self._closed = True
            self._writer.finish()
            self._file.close()
        for ent, destroy in [(s, self.node.destroy_subscription) for s in self._subs] + \
                [(self._timer, self.node.destroy_timer)]:
            try:
                destroy(ent)
            except Exception:   # node or context already gone: nothing left to release
                pass
        return dict(self.counts)

    def summary_lines(self):
        """Human-readable lines: file, size, compression, then messages per topic (and any the
        middleware reported lost)."""
        size = os.path.getsize(self.path) if os.path.exists(self.path) else 0
        lines = [f"{self.path}: {sum(self.counts.values())} messages, {size / 1e6:.2f} MB, "
                 f"compression {self.compression}, lost {sum(self.lost.values())}"]
        lines += [f"  {n:>7}  {topic}" + (f"  ({self.lost[topic]} lost on the way)" if self.lost[topic] else "")
                  for topic, n in self.counts.items()]
        return lines


def _importable(type_name: str) -> bool:
    try:
        tm.message_class(type_name)
        return True
    except (ImportError, AttributeError):
        return False


# ---------------------------------------------------------------------------- command line
def build_parser():
    p = argparse.ArgumentParser(
        prog="tsm-record", description="Record the twin's topics into an MCAP file (rosbag2's layout).",
        epilog="Standard ROS arguments follow --ros-args. SIGINT/SIGTERM stop and finish the file. A file "
               "left by a killed recorder still reads (tsm-replay, tsm-monitor report) up to its last "
               "complete chunk; 'mcap recover' rewrites it with indexes.")
    p.add_argument("--out", "-o", help="output file (default: tsm_YYYYmmdd_HHMMSS.mcap here)")
    p.add_argument("--topics", nargs="+", metavar="T",
                   help="topics: contract names (/tsm/particles or particles), /parameter_events, "
                        "/diagnostics, or /name:pkg/msg/Type[:best_effort][:transient_local] "
                        "(default: all of the contract and both extras)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S wall seconds")
    p.add_argument("--compression", default="zstd", choices=("zstd", "lz4", "none"))
    p.add_argument("--chunk-size", type=int, default=CHUNK_SIZE, metavar="BYTES")
    p.add_argument("--depth", type=int, default=RECORD_DEPTH,
                   help=f"history depth of the subscriptions (default {RECORD_DEPTH}, at least the contract's)")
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
        self.time_ns = None   # wall clock [ns] when the handler ran (the recorder's cut-off)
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
    """tsm-record: returns 0 after a clean stop, 2 for bad arguments."""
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
            resolve_topic(t)   # unknown names and bad types fail here, before the file exists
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
    recorder = McapRecorder(node, out, args.topics, compression=args.compression, chunk_size=args.chunk_size,
                            depth=args.depth)
    try:
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        print(f"recording {len(recorder.topics)} topics to {out}", flush=True)
        _spin(executor, stop, args.duration, recorder)
        recorder.stop_at(stop.time_ns)   # the signal's time, or now (--duration)
        drain(executor, recorder)
    finally:
        recorder.close()
        print("\n".join(recorder.summary_lines()), flush=True)
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
        stop.restore()
    return 0


if __name__ == "__main__":
    sys.exit(main())
