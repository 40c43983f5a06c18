"""``tsm-monitor``: the monitor node, and the offline report of a recording.

    tsm-monitor [--window S] [--viewer] [--serve] [--serve-port P] [--serve-host ADDRESS] [--rrd PATH]
                [--mcap PATH] [--mcap-time sim|wall]
                [--foxglove [HOST:]PORT] [--no-particles] [--sim-node NAME] [--levels M] [--ros-args ...]
    tsm-monitor report FILE.mcap [--json PATH] [--plots DIR] [--window S]

The node runs until SIGINT/SIGTERM, then closes the .rrd and .mcap files and prints the efficiency
table. --viewer, --serve and --rrd combine (one rerun recording, all three sinks). --foxglove serves a
live Foxglove view (tsm_monitor.foxglove_view) on 127.0.0.1, or on the address named. The report's
--window has the monitor's default (DEFAULT_WINDOW_S). Bad options exit with code 2 and one line.
"""

from __future__ import annotations

import argparse
import sys

from tsm_sim.cli_common import EXIT_BAD_INPUT, Parser, clip, port, seconds

from .efficiency import DEFAULT_WINDOW_S

FOXGLOVE_HOST = "127.0.0.1"  # the Foxglove server listens on this host unless another is named


def foxglove_address(text):
    """--foxglove [HOST:]PORT -> (host, port); the host is 127.0.0.1 when only a port is given."""
    host, sep, number = str(text).rpartition(":")
    host = host.strip("[]") if sep else FOXGLOVE_HOST
    if not host:
        raise argparse.ArgumentTypeError(
            f"{clip(text, 60)!r}: HOST:PORT or PORT is required (e.g. 8765 or 0.0.0.0:8765)"
        )
    return host, port(number)


def build_parser():
    p = Parser(prog="tsm-monitor", description="Efficiency of the running twin: topics, rerun, MCAP.")
    p.add_argument(
        "--window",
        type=seconds,
        default=DEFAULT_WINDOW_S,
        help=f"sliding window of the windowed efficiency [s] (default {DEFAULT_WINDOW_S:g})",
    )
    p.add_argument(
        "--viewer",
        action="store_true",
        help="spawn (or connect to) a local rerun viewer (port 9876, 9877 beside --serve)",
    )
    p.add_argument(
        "--serve", action="store_true", help="host the rerun stream over gRPC for remote viewers (prints the URL)"
    )
    p.add_argument("--serve-port", type=port, default=9876, metavar="P", help="port of --serve (default 9876)")
    p.add_argument(
        "--serve-host",
        default="127.0.0.1",
        metavar="ADDRESS",
        help="address --serve binds (default 127.0.0.1, this host only; 0.0.0.0 for every "
        "interface: the stream is not authenticated)",
    )
    p.add_argument("--rrd", metavar="PATH", help="write the rerun recording to this .rrd file")
    p.add_argument("--mcap", metavar="PATH", help="record the twin's topics to this MCAP file (rosbag2 style)")
    p.add_argument(
        "--mcap-time",
        choices=("sim", "wall"),
        default=None,
        help="log_time = publish_time of --mcap: sim (the simulated time, the default) or wall (the "
        "reception time); without it, use_sim_time decides where it is set",
    )
    p.add_argument(
        "--foxglove",
        type=foxglove_address,
        metavar="[HOST:]PORT",
        help="serve a live Foxglove view (WebSocket) on PORT, on 127.0.0.1 unless HOST is named "
        "(Foxglove's default port is 8765)",
    )
    p.add_argument("--no-particles", action="store_true", help="do not log the particle cloud to the viewers")
    p.add_argument("--sim-node", default="/tsm_sim", help="fully qualified name of the sim node (default /tsm_sim)")
    p.add_argument(
        "--levels",
        type=int,
        default=5,
        help="number of levels, for the rerun plots and labels until the sim node's parameters are read (default 5)",
    )
    return p


def start_foxglove(address, levels):
    """The live Foxglove view on (host, port), its URL printed; None (and one line on stderr) when the
    server cannot listen there."""
    from .foxglove_view import FoxgloveView

    host, number = address
    try:
        fox = FoxgloveView(host=host, port=number, levels=levels)
    except (RuntimeError, ValueError) as exc:
        sys.stderr.write(f"tsm-monitor: error: --foxglove {host}:{number}: cannot listen: {clip(exc)}\n")
        return None
    print(f"foxglove: open {fox.url} in Foxglove (Open connection -> Foxglove WebSocket), or {fox.app_url}", flush=True)
    return fox


def run_monitor(args, ros_args):
    """Run the monitor node until shutdown; returns the exit code."""
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    from .efficiency import format_table
    from .node import make_monitor
    from .record import _StopFlag

    stop = _StopFlag()  # SIGINT/SIGTERM stop the loop; ROS stays up to drain what already arrived
    rclpy.init(args=ros_args, signal_handler_options=SignalHandlerOptions.NO)
    rlog = fox = recorder = node = ex = None
    try:
        if args.foxglove:
            fox = start_foxglove(args.foxglove, args.levels)
            if fox is None:
                return EXIT_BAD_INPUT
        if args.rrd or args.viewer or args.serve:
            from .rerun_log import RerunLog

            rlog = RerunLog(
                rrd=args.rrd,
                viewer=args.viewer,
                serve=args.serve,
                levels=args.levels,
                serve_port=args.serve_port,
                serve_host=args.serve_host,
            )
            if rlog.url:
                print(f"rerun: connect a viewer to {rlog.url}", flush=True)
        node = make_monitor(
            window_s=args.window, sim_node=args.sim_node, rerun_log=rlog, particles=not args.no_particles, foxglove=fox
        )
        if args.mcap:
            from .record import McapRecorder, time_base_of

            try:
                base = time_base_of(node, args.mcap_time)
            except ValueError as exc:
                sys.stderr.write(f"tsm-monitor: error: --mcap-time: {clip(exc)}\n")
                return EXIT_BAD_INPUT
            recorder = McapRecorder(node, args.mcap, time_base=base)
        ex = SingleThreadedExecutor()
        ex.add_node(node)
        while rclpy.ok() and stop.signal is None:
            ex.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if recorder is not None:
            from .record import drain

            if ex is not None and rclpy.ok():
                recorder.stop_at(stop.time_ns)  # what arrived before the signal, not what the sim sends on
                drain(ex, recorder)
            recorder.close()
        if rlog is not None:
            rlog.close()
        if fox is not None:
            fox.close()
        if node is not None:
            print(format_table(node.tracker))
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
        stop.restore()
    return 0


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["report"]:
        from .report import main as report_main

        return report_main(argv[1:])
    ros_args = None
    if "--ros-args" in argv:
        i = argv.index("--ros-args")
        argv, ros_args = argv[:i], ["tsm-monitor"] + argv[i:]
    args = build_parser().parse_args(argv)
    for opt in ("rrd", "mcap"):
        path = getattr(args, opt)
        if path:
            from tsm_sim.cli import _check_writable

            try:
                _check_writable(f"--{opt}", path)
            except OSError as exc:
                sys.stderr.write(f"tsm-monitor: error: {exc}\n")
                return EXIT_BAD_INPUT
    return run_monitor(args, ros_args)


if __name__ == "__main__":
    sys.exit(main())
