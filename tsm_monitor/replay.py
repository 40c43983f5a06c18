"""tsm-replay: play an MCAP recording back onto the ROS graph, so the monitor (or RViz, Foxglove) works on
a recording exactly as on the live twin.

Each recorded topic gets a publisher of its recorded type with the QoS read back from the channel's
``offered_qos_profiles`` (reliability, durability, history depth); the messages go out as their raw CDR
bytes (no deserialisation), in log_time order, with the recorded log_time spacing divided by
``--rate`` (simulated seconds in a recording on simulated time, wall seconds in one on wall time).
/clock is the recorded one, or, when the file has none (or ``--clock synthesized``), made from the
contract topics' simulated stamps, so nodes on ``use_sim_time`` follow.

``--start S`` skips to simulated time S [s] (the messages' simulated stamps, else the latest one before
them; the t the report shows); the last message of each latched (transient-local) topic before S is
published first, as a late joiner of the live twin would get it. Ends by itself at the end of the file
(unless ``--loop``) and on SIGINT/SIGTERM, also while it waits for subscribers.

The file is read and checked whole before anything is published (tsm_monitor.mcap_io: CRCs, record
lengths, summary): a corrupt file gives exit 2 with one line naming the offset. The player's own timing
is the steady clock, whatever the node's ``use_sim_time`` says (with use_sim_time true its ROS clock
follows the /clock it publishes).
"""

from __future__ import annotations

import signal
import sys
import time
from typing import Dict, Optional

from tsm_msgs_py import contract as tm
from tsm_sim.cli_common import EXIT_BAD_INPUT, Parser, finite_nonneg, positive

from . import mcap_io

SLEEP_SLICE_S = 0.05  # longest sleep between shutdown checks [s]
WAIT_SUBSCRIBERS_S = 30.0  # longest wait for --wait-for-subscribers [s]
ACK_TIMEOUT_S = 2.0  # wait for reliable subscribers to acknowledge the last messages [s]


def choose_qos(profiles, spec: Optional[tm.TopicSpec]):
    """The QoS to offer for a topic from its recorded offers.

    One offer (or several alike): that one. Mixed offers: reliable if any publisher was reliable and
    transient-local if any was, the offer every original subscriber could match. History: keep_last with
    the recorded depth, else the contract's, else 10.
    """
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    if not profiles:
        return tm.qos_profile(spec) if spec else QoSProfile(depth=10)
    q = profiles[0]
    if any(p.reliability == ReliabilityPolicy.RELIABLE for p in profiles):
        q.reliability = ReliabilityPolicy.RELIABLE
    if any(p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in profiles):
        q.durability = DurabilityPolicy.TRANSIENT_LOCAL
    if q.history != HistoryPolicy.KEEP_ALL:
        depth = max((p.depth for p in profiles if p.history == HistoryPolicy.KEEP_LAST), default=0)
        q.history, q.depth = HistoryPolicy.KEEP_LAST, depth or (spec.depth if spec else 10)
    return q


class Player:
    """Publishers for the recorded topics and the timed playback of one file.

    Args:
        node: rclpy Node that owns the publishers. path: the .mcap file.
        contents: mcap_io.scan(path). topics: topic names to play (None: all).
        clock: 'auto' (recorded /clock if there is one, else synthesized), 'recorded', 'synthesized'
            or 'none'. rate: speed factor (> 0). start_s: simulated time to start at [s].
    """

    def __init__(self, node, path, contents, topics=None, clock="auto", rate=1.0, start_s=0.0):
        self.node, self.path, self.rate = node, str(path), float(rate)
        self.start_ns = int(round(max(0.0, start_s) * 1e9))
        self.counts: Dict[str, int] = {}
        self.wall_s = 0.0
        self._clock_ns = -1  # last synthesized /clock [ns]
        self._last_sim_ns = 0
        self._stampers = {}  # channel id -> stamp reader (None: the topic's stamps are not simulated time)
        recorded = {ch.topic for ch in contents.channels.values()}
        has_clock = tm.TOPIC_CLOCK in recorded
        self.synth_clock = clock == "synthesized" or (clock == "auto" and not has_clock)
        wanted = set(recorded if topics is None else topics)
        wanted.discard(tm.TOPIC_CLOCK)  # /clock follows --clock, whatever --topics says
        if clock in ("auto", "recorded") and has_clock:
            wanted.add(tm.TOPIC_CLOCK)
        self.pubs, self.latched = self._publishers(contents, wanted)
        self.clock_pub = None
        if self.synth_clock:
            from rosgraph_msgs.msg import Clock

            self.clock_pub = node.create_publisher(Clock, tm.TOPIC_CLOCK, tm.qos_profile(tm.TOPIC_CLOCK))

    def _publishers(self, contents, wanted):
        """One publisher per wanted topic (its first channel with a known type); latched topic names."""
        from rclpy.qos import DurabilityPolicy

        pubs, latched = {}, set()
        for ch in contents.channels.values():
            schema = contents.schemas.get(ch.schema_id)
            if ch.topic not in wanted or ch.topic in pubs or schema is None:
                continue
            try:
                cls = tm.message_class(schema.name)
            except (ImportError, AttributeError, ValueError):
                print(f"tsm-replay: skipping {ch.topic}: type {schema.name} is not installed", file=sys.stderr)
                continue
            spec = tm.TOPICS.get(ch.topic)
            qos = choose_qos(mcap_io.qos_from_yaml(ch.metadata.get(mcap_io.QOS_KEY, "")), spec)
            pubs[ch.topic] = self.node.create_publisher(cls, ch.topic, qos)
            if qos.durability == DurabilityPolicy.TRANSIENT_LOCAL:
                latched.add(ch.topic)
            self.counts[ch.topic] = 0
        if self.synth_clock:
            self.counts[tm.TOPIC_CLOCK] = 0
        return pubs, latched

    def wait_for_subscribers(self, timeout_s=WAIT_SUBSCRIBERS_S) -> bool:
        """Wait until every publisher has a subscriber (True) or timeout_s wall seconds passed (False)."""
        pubs = list(self.pubs.values()) + ([self.clock_pub] if self.clock_pub else [])
        t_end = time.monotonic() + timeout_s
        print(f"waiting up to {timeout_s:g} s for a subscriber on each of {len(pubs)} topic(s)", flush=True)
        while time.monotonic() < t_end and self.node.context.ok():
            if all(p.get_subscription_count() > 0 for p in pubs):
                return True
            time.sleep(SLEEP_SLICE_S)
        return False

    def sleep_until(self, t_wall) -> bool:
        """Sleep until monotonic time t_wall; False as soon as the context is shut down (SIGINT/SIGTERM)."""
        while True:
            if not self.node.context.ok():
                return False
            left = t_wall - time.monotonic()
            if left <= 0:
                return True
            time.sleep(min(left, SLEEP_SLICE_S))

    def _publish(self, topic, data):
        self.pubs[topic].publish(data if isinstance(data, bytes) else bytes(data))
        self.counts[topic] += 1

    def _clock_to(self, stamp_ns):
        """Synthesized /clock: publish the simulated time stamp_ns [ns] if it moves time forward."""
        from rosgraph_msgs.msg import Clock

        if stamp_ns <= self._clock_ns:
            return
        self._clock_ns = stamp_ns
        msg = Clock()
        msg.clock.sec, msg.clock.nanosec = divmod(stamp_ns, mcap_io.NS_PER_S)
        self.clock_pub.publish(msg)
        self.counts[tm.TOPIC_CLOCK] += 1

    def _sim_ns(self, schema, ch, msg) -> int:
        """Simulated time of a message [ns]: a contract topic's stamp, else the latest stamp before it
        (0 before the first)."""
        reader = self._stampers.get(ch.id, False)
        if reader is False:
            reader = mcap_io.stamp_reader(schema.name) if schema is not None and ch.topic in tm.TOPICS else None
            self._stampers[ch.id] = reader
        t = None
        if reader is not None:
            try:
                t = reader(bytes(msg.data))
            except Exception:  # a message that does not decode: the latest stamp stands for it
                t = None
        if t is None:
            return self._last_sim_ns
        self._last_sim_ns = max(self._last_sim_ns, t)
        return t

    def play_once(self) -> bool:
        """Play the file once with its recorded timing; False if interrupted (SIGINT/SIGTERM)."""
        records = mcap_io.in_log_time_order(mcap_io.iter_messages(self.path, topics=set(self.pubs)))
        t0 = None  # (monotonic wall time, log_time) of the first message played
        before = {}  # latched topic -> its last message before --start
        self._clock_ns, self._last_sim_ns = -1, 0
        w_start = time.monotonic()
        for schema, ch, msg in records:
            sim_ns = self._sim_ns(schema, ch, msg)
            if sim_ns < self.start_ns:
                if ch.topic in self.latched:
                    before[ch.topic] = msg.data
                continue
            if t0 is None:
                t0 = (time.monotonic(), msg.log_time)
                for topic, data in before.items():
                    self._publish(topic, data)
            if not self.sleep_until(t0[0] + (msg.log_time - t0[1]) * 1e-9 / self.rate):
                return False
            try:
                if self.synth_clock and ch.topic in tm.TOPICS:
                    # only the contract's stamps are simulated time; others fell back to wall time
                    self._clock_to(sim_ns)
                self._publish(ch.topic, msg.data)
            except Exception:
                if self.node.context.ok():
                    raise
                return False  # a signal shut the context down between the check and the publish
        self.wall_s += time.monotonic() - w_start
        return True

    def finish(self):
        """Give reliable subscribers the chance to acknowledge the last messages."""
        from rclpy.duration import Duration

        for p in list(self.pubs.values()) + ([self.clock_pub] if self.clock_pub else []):
            try:
                p.wait_for_all_acked(Duration(seconds=ACK_TIMEOUT_S))
            except Exception:  # context already shut down by a signal
                pass


# ---------------------------------------------------------------------------- command line
def build_parser():
    p = Parser(
        prog="tsm-replay",
        description="Play an MCAP recording back onto ROS 2.",
        epilog="Standard ROS arguments follow --ros-args (e.g. -r __ns:=/replay).",
    )
    p.add_argument("file", help="the .mcap recording (one cut short by a killed recorder plays too)")
    p.add_argument("--rate", type=positive, default=1.0, help="speed factor (default 1: recorded timing)")
    p.add_argument("--loop", action="store_true", help="start again at the end, until SIGINT/SIGTERM")
    p.add_argument(
        "--start",
        type=finite_nonneg,
        default=0.0,
        metavar="S",
        help="start at simulated time S [s] (the messages' simulated stamps)",
    )
    p.add_argument("--topics", nargs="+", metavar="T", help="topics to play (default: all recorded)")
    p.add_argument(
        "--clock",
        choices=("auto", "recorded", "synthesized", "none"),
        default="auto",
        help="/clock: recorded if present else synthesized from the stamps (auto), or as named",
    )
    p.add_argument(
        "--delay",
        type=finite_nonneg,
        default=0.5,
        metavar="S",
        help="wall seconds between creating the publishers and the first message (discovery)",
    )
    p.add_argument(
        "--wait-for-subscribers",
        action="store_true",
        help=f"before playing, wait (up to {WAIT_SUBSCRIBERS_S:g} s) until every topic has a subscriber",
    )
    return p


def _check(args, contents):
    """One-line reason why the file or the options cannot be played, or None."""
    recorded = {ch.topic for ch in contents.channels.values()}
    if not recorded:
        return f"no messages in {args.file}"
    missing = sorted(set(args.topics or ()) - recorded - {tm.TOPIC_CLOCK})
    if missing:
        return f"not in {args.file}: {', '.join(missing)} (recorded: {', '.join(sorted(recorded))})"
    if args.clock == "recorded" and tm.TOPIC_CLOCK not in recorded:
        return f"--clock recorded: {args.file} has no /clock"
    return None


class _ShutdownOnSignal:
    """SIGINT/SIGTERM shut the ROS context down (the player's loops check it) instead of raising
    KeyboardInterrupt wherever the main thread happens to be (a wait, a sleep, a publish)."""

    def __init__(self):
        import rclpy

        self.signal = None

        def handler(signum, frame):
            self.signal = signum
            rclpy.try_shutdown()

        self._old = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}

    def restore(self):
        for sig, handler in self._old.items():
            signal.signal(sig, handler)


def main(argv=None) -> int:
    """tsm-replay: 0 at the end of the file or on SIGINT/SIGTERM (also while it waits for subscribers),
    2 for bad input (a corrupt file among it)."""
    import rclpy
    from rclpy.node import Node
    from rclpy.signals import SignalHandlerOptions

    argv = list(sys.argv[1:] if argv is None else argv)
    ros_args = None
    if "--ros-args" in argv:
        i = argv.index("--ros-args")
        argv, ros_args = argv[:i], ["tsm-replay"] + argv[i:]
    args = build_parser().parse_args(argv)
    try:
        contents = mcap_io.scan(args.file)
    except mcap_io.McapInputError as exc:
        print(f"tsm-replay: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    problem = _check(args, contents)
    if problem:
        print(f"tsm-replay: {problem}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if contents.truncated:
        print(
            f"tsm-replay: {args.file} was not finished (recorder killed?); playing its complete chunks", file=sys.stderr
        )
    stop = _ShutdownOnSignal()
    rclpy.init(args=ros_args, signal_handler_options=SignalHandlerOptions.NO)
    node = Node("tsm_replay")
    rc = 0
    try:
        player = Player(node, args.file, contents, args.topics, args.clock, args.rate, args.start)
        if args.wait_for_subscribers and not player.wait_for_subscribers() and stop.signal is None:
            print("tsm-replay: not every topic has a subscriber; playing anyway", file=sys.stderr)
        if player.sleep_until(time.monotonic() + args.delay):
            while player.play_once() and args.loop:
                pass
            player.finish()
        total = sum(player.counts.values())
        print(f"replayed {total} messages in {player.wall_s:.2f} s (rate {args.rate:g})", flush=True)
        for topic, n in sorted(player.counts.items()):
            print(f"  {n:>7}  {topic}", flush=True)
    except mcap_io.McapInputError as exc:  # the file changed under the player
        print(f"tsm-replay: {exc}", file=sys.stderr)
        rc = EXIT_BAD_INPUT
    except KeyboardInterrupt:  # a second Ctrl-C before the handler was installed or after it was restored
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        stop.restore()
    return rc


if __name__ == "__main__":
    sys.exit(main())
