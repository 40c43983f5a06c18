"""``tsm-twin``: the main job. Starts the sim node and the monitor, runs a scene, records it, reports.

    tsm-twin [SCENE.yaml] [--duration S] [--out DIR] [--overwrite] [--viewer] [--foxglove [HOST:]PORT]
             [--seed N] [--domain-id N]

The sim node runs in its own process (``tsm-sim node --start-paused``, as fast as possible) so it has
a core to itself; this process runs the monitor node, the MCAP recorder and the rerun log. Once the
recorder's subscriptions have matched the sim node's publishers the run is resumed, so the file starts
at t = 0. At the end DIR holds ``run.mcap`` (the topics, rosbag2 style), ``run.rrd`` (rerun) and
``summary.json`` (the ``tsm-sim run --json`` schema with the sim node's ``published`` messages per
topic, plus a ``monitor`` section: efficiency, the window, the monitor's own ``published``, the
recorder's ``recorded`` and ``lost`` per topic), and the efficiency table is printed.

Runs are kept: DIR must be new or empty, or ``--overwrite`` be given. The run writes into a fresh folder
beside DIR (``.DIR.partial-PID``) that replaces DIR only once the run's files are finished; a run that
fails before (bad input, a sim node that does not come up, a signal during the start-up) leaves DIR as it
was. The sim node is killed when tsm-twin dies, even by SIGKILL (Linux: PR_SET_PDEATHSIG).

Ctrl-C / SIGTERM during the run stops the sim node, which writes its summary; the files are finished
as at the end (exit 0). During the start-up (before the run was resumed) it stops the sim node and
exits 128 + the signal's number (130 for Ctrl-C).

Exit codes: 0; 1 the sim node did not come up (it exited, or did not offer its topics and pause
service within START_TIMEOUT_S, or refused to resume); 2 bad input; 3 the simulation hit a numerical
fault; 130 / 143 interrupted by SIGINT / SIGTERM during the start-up.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import argparse
import ctypes
import shutil

from tsm_sim.cli_common import (
    EXIT_BAD_INPUT,
    EXIT_FAILED,
    EXIT_FAULT,
    EXIT_SIGNAL_BASE,
    Parser,
    clip,
    progress,
    seconds,
    seed,
)

EXIT_START_FAILED = EXIT_FAILED
DEFAULT_SCENE = Path(__file__).resolve().parents[1] / "config" / "paper_continuous.yaml"
START_TIMEOUT_S = 300.0  # the sim node's first start on a fresh clone compiles the kernels
DRAIN_S = 1.0  # wall time to receive the last messages after the sim node ends [s]
SETTLE_S = 0.5  # wall time between seeing the sim node's publishers and resuming it [s]


def _foxglove_address(text):
    from .cli import foxglove_address

    return foxglove_address(text)


def build_parser():
    p = Parser(
        prog="tsm-twin",
        description="Run the digital twin: sim node + monitor, record, report.",
        epilog="Exit codes: 0 done (also after Ctrl-C during the run: the files are finished); 1 the sim "
        "node did not come up; 2 bad input; 3 numerical fault in the simulation; 130 / 143 "
        "Ctrl-C / SIGTERM during the start-up.",
    )
    p.add_argument("scene", nargs="?", default=str(DEFAULT_SCENE), help="scene file (default: the paper's)")
    p.add_argument("--duration", type=seconds, help="simulated seconds (default: solver.duration_s)")
    p.add_argument("--out", default="run", help="output directory (default ./run): new or empty, else --overwrite")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace the files of an earlier run in --out (only once this run's files are finished)",
    )
    p.add_argument("--viewer", action="store_true", help="also show the run live in a rerun viewer")
    p.add_argument(
        "--foxglove",
        type=_foxglove_address,
        metavar="[HOST:]PORT",
        help="also serve the run live to Foxglove (WebSocket) on PORT, on 127.0.0.1 unless HOST is named",
    )
    p.add_argument("--seed", type=seed, help="random seed (overrides solver.seed)")
    p.add_argument(
        "--domain-id", type=domain_id, help="ROS_DOMAIN_ID for both nodes (default: the environment's, else 0)"
    )
    return p


def domain_id(text):
    """A ROS_DOMAIN_ID, 0 .. 232."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{clip(text, 60)!r} is not an integer") from None
    if not 0 <= v <= 232:
        raise argparse.ArgumentTypeError(f"{text!r}: a ROS domain id 0..232 is required")
    return v


PR_SET_PDEATHSIG = 1


def _die_with_parent():
    """A ``preexec_fn``: the child gets SIGKILL when this process dies (Linux prctl PR_SET_PDEATHSIG)."""
    parent = os.getpid()  # this process: the child's parent

    def arm():
        try:
            _LIBC.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        except AttributeError:  # no prctl (not Linux): the child outlives a SIGKILLed parent
            return
        if os.getppid() != parent:  # the parent died before the prctl: go now
            os.kill(os.getpid(), signal.SIGKILL)

    return arm


try:
    _LIBC = ctypes.CDLL(None, use_errno=True)  # loaded here: the child only calls it
except OSError:  # pragma: no cover
    _LIBC = None


def prepare_out(out, overwrite):
    """Check ``--out`` and return (the folder the run writes into, beside ``out``).

    Raises:
        OSError: ``out`` is a file, holds files and ``overwrite`` is not given, or its parent is not a
            writable folder.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise OSError(f"--out {out}: is a file, a folder is required")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        names = sorted(p.name for p in out.iterdir())
        shown = ", ".join(names[:4]) + (f", ... ({len(names)} entries)" if len(names) > 4 else "")
        raise OSError(
            f"--out {out}: holds an earlier run ({shown}): give a new folder, or --overwrite to "
            f"replace it once this run has finished"
        )
    parent = out.resolve().parent
    parent.mkdir(parents=True, exist_ok=True)
    if not os.access(parent, os.W_OK):
        raise OSError(f"--out {out}: the folder {parent} is not writable")
    work = parent / f".{out.name}.partial-{os.getpid()}"
    if work.exists():
        shutil.rmtree(work)
    work.mkdir()
    return work


def install_out(work, out):
    """Put the finished run's folder ``work`` in place of ``out``: the earlier run is moved aside and
    removed only after the new folder is in place."""
    out = Path(out)
    old = None
    if out.exists():
        old = out.parent / f".{out.name}.old-{os.getpid()}"
        os.rename(out, old)
    os.rename(work, out)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _sim_command(args, duration, summary_path):
    cmd = [
        sys.executable,
        "-m",
        "tsm_sim.cli",
        "node",
        args.scene,
        "--duration",
        repr(duration),
        "--start-paused",
        "--json",
        str(summary_path),
    ]
    if args.seed is not None:
        cmd += ["--seed", str(args.seed)]
    return cmd + ["--ros-args", "-p", "solver.real_time_factor:=0.0"]


SIM_TOPICS = ("/clock", "/tsm/level_counts", "/tsm/machine_pose", "/tsm/particles", "/tsm/machine_markers")


def _wait_and_resume(node, ex, proc, recorder, stop):
    """Wait until the recorder's subscriptions matched the sim node's publishers, its pause service is
    up and its first /clock arrived, then resume it.

    Returns:
        'resumed', 'stopped' (a signal came), 'exited' (the sim node's process ended), 'timeout' or
        'refused' (the resume was answered with success = false).
    """
    from std_srvs.srv import SetBool
    from tsm_msgs_py import contract as tm

    client = node.create_client(SetBool, tm.SERVICE_PAUSE)
    t_end = time.monotonic() + START_TIMEOUT_S

    def interrupted():
        return "stopped" if stop.signal is not None else "exited" if proc.poll() is not None else None

    while time.monotonic() < t_end:
        if interrupted():
            return interrupted()
        ex.spin_once(timeout_sec=0.1)
        if (
            client.service_is_ready()
            and recorder.counts[tm.TOPIC_CLOCK] > 0
            and all(recorder.matched.get(t, 0) > 0 and node.count_publishers(t) > 0 for t in SIM_TOPICS)
        ):
            # our subscriptions matched its publishers and its timer ticks (a /clock came: its constructor
            # is done); give its side of the discovery a moment to match ours
            print(f"tsm-twin: the sim node is up and matched; resuming it in {SETTLE_S:g} s", flush=True)
            t_settle = time.monotonic() + SETTLE_S
            while time.monotonic() < t_settle and not interrupted():
                ex.spin_once(timeout_sec=0.05)
            if interrupted():
                return interrupted()
            fut = client.call_async(SetBool.Request(data=False))
            while not fut.done() and not interrupted():
                ex.spin_once(timeout_sec=0.1)
            if not fut.done():
                return interrupted()
            return "resumed" if fut.result().success else "refused"
    return "timeout"


def _progress(duration):
    return progress(
        duration, "sim s", bar_format="{l_bar}{bar}| {n:.2f}/{total:.2f} s [{elapsed}<{remaining}] {postfix}"
    )


def run_twin(args):
    """The main job; returns the exit code."""
    from tsm_sim.scene import SCENE_MESSAGE_CHARS, Scene, SceneError

    try:
        scene = Scene.from_file(args.scene)
        work = prepare_out(args.out, getattr(args, "overwrite", False))
    except (SceneError, OSError) as exc:
        sys.stderr.write(f"tsm-twin: error: {clip(exc, SCENE_MESSAGE_CHARS)}\n")
        return EXIT_BAD_INPUT
    out = Path(args.out)
    keep = False
    try:
        rc, keep = _run(args, scene, work, out)
    finally:
        if not keep and work.exists():
            shutil.rmtree(work, ignore_errors=True)  # a run that never started: nothing to keep
    return rc


def _run(args, scene, work, out):
    """Run into ``work``; install it as ``out`` once the files are finished. Returns (code, keep): keep is
    False when the run never started (``work`` is then removed), True when ``work`` was installed or is
    kept where it is (the sim node wrote no summary; its path is printed)."""
    duration = scene["solver.duration_s"] if args.duration is None else args.duration
    if args.domain_id is not None:
        os.environ["ROS_DOMAIN_ID"] = str(args.domain_id)
    paths = dict(mcap=work / "run.mcap", rrd=work / "run.rrd", summary=work / "summary.json")
    final = {k: out / v.name for k, v in paths.items()}

    from .record import _StopFlag

    stop = _StopFlag()  # Ctrl-C / SIGTERM: stop the sim node, then drain and close the files
    # started before this process has any thread (rclpy, rerun): the preexec_fn runs in a clean fork
    proc = subprocess.Popen(
        _sim_command(args, duration, paths["summary"]), env=dict(os.environ), preexec_fn=_die_with_parent()
    )
    print(f"tsm-twin: starting the sim node (pid {proc.pid}), {duration:g} s of {args.scene}", flush=True)
    try:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        from .efficiency import format_table
        from .node import make_monitor
        from .record import McapRecorder, drain
        from .rerun_log import RerunLog

        rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
        rlog = RerunLog(
            rrd=paths["rrd"],
            viewer=args.viewer,
            levels=scene["geometry.levels"],
            radii_mm=scene["particles.radii_mm"],
            half_width_mm=scene["mesh.half_width_mm"],
        )
        fox = None
        if getattr(args, "foxglove", None):
            from .cli import start_foxglove

            fox = start_foxglove(args.foxglove, scene["geometry.levels"])
            if fox is None:
                raise SystemExit(EXIT_BAD_INPUT)
        node = make_monitor(window_s=scene["solver.window_s"], rerun_log=rlog, foxglove=fox)
        recorder = McapRecorder(node, str(paths["mcap"]))
        ex = SingleThreadedExecutor()
        ex.add_node(node)
    except BaseException:
        proc.kill()
        proc.wait()
        stop.restore()
        raise
    bar = _progress(duration)
    t_wall = time.perf_counter()
    early = None  # the exit code when the run never started
    try:
        status = _wait_and_resume(node, ex, proc, recorder, stop)
        if status == "stopped":
            sys.stderr.write(f"tsm-twin: {signal.Signals(stop.signal).name} during the start-up: stopped\n")
            early = EXIT_SIGNAL_BASE + stop.signal
        elif status == "exited" and proc.returncode == EXIT_BAD_INPUT:
            sys.stderr.write("tsm-twin: error: the sim node refused its input (see its message above)\n")
            early = EXIT_BAD_INPUT
        elif status != "resumed":
            why = {
                "exited": f"its process exited with code {proc.returncode}",
                "timeout": f"no topics and pause service within {START_TIMEOUT_S:g} s",
                "refused": "it refused to resume",
            }[status]
            sys.stderr.write(f"tsm-twin: error: the sim node did not come up: {why} (see its messages above)\n")
            early = EXIT_START_FAILED
        if early is not None:
            if proc.poll() is None:
                proc.terminate()
            return early, False
        while proc.poll() is None:
            if stop.signal is not None:
                proc.terminate()  # the node writes its summary on SIGTERM
                proc.wait(timeout=60)
                break
            ex.spin_once(timeout_sec=0.05)
            if bar is not None:
                bar.n = min(node.sim_time, duration)
                p = node.tracker.points[-1] if node.tracker.points else None
                bar.set_postfix_str(f"c={p.c:.1f}%" if p else "", refresh=False)
                bar.refresh()
        t_drain = time.monotonic() + DRAIN_S
        while time.monotonic() < t_drain:
            ex.spin_once(timeout_sec=0.05)
        drain(ex, recorder)
    except KeyboardInterrupt:
        proc.terminate()
    finally:
        if bar is not None:
            bar.close()
        if proc.poll() is None:
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:  # still in its start-up (e.g. compiling): it cannot answer
                proc.kill()
                proc.wait()
        recorder.close()
        rlog.close()
        if fox is not None:
            fox.close()
        table = format_table(node.tracker)
        last = node.tracker.points[-1] if node.tracker.points else None
        monitor = dict(
            efficiency=_number(last.c) if last else None,
            efficiency_window=_number(last.c_window) if last else None,
            steady_since=_number(node.tracker.steady_since()),
            changes=node.changes,
            counts_messages=len(node.tracker.points),
            wall_time=time.perf_counter() - t_wall,
            window_s=node.tracker.window_s,
            published=dict(node.published),
            recorded=dict(recorder.counts),
            lost=dict(recorder.lost),
            recording_error=recorder.error,
            files={k: str(v) for k, v in final.items()},
        )
        node.destroy_node()
        rclpy.try_shutdown()
        stop.restore()
    rc = _finish(paths, monitor, table, proc.returncode, args.scene)
    if not paths["summary"].exists():
        sys.stderr.write(f"tsm-twin: the incomplete run's files are kept in {work}; {out} is unchanged\n")
        return rc, True
    try:
        install_out(work, out)
    except OSError as exc:
        sys.stderr.write(f"tsm-twin: error: the run's files are in {work}, they could not replace {out}: {clip(exc)}\n")
        return EXIT_FAILED, True  # the files stay where they are
    print("wrote " + ", ".join(str(p) for p in final.values()))
    return rc, True


def _finish(paths, monitor, table, sim_rc, scene_file):
    """Add the monitor's section to summary.json, print the tables; returns the exit code."""
    from tsm_sim.cli import efficiency_table

    if not paths["summary"].exists():
        sys.stderr.write(f"tsm-twin: error: the sim node wrote no summary (exit code {sim_rc})\n")
        return EXIT_FAULT
    summary = json.loads(paths["summary"].read_text())
    summary["monitor"] = monitor
    summary["scene_file"] = scene_file
    paths["summary"].write_text(json.dumps(summary, indent=1))
    print(f"Tumbler screening machine digital twin: {scene_file}")
    print(efficiency_table(summary))
    print(f"monitor (from /tsm/level_counts): {table.splitlines()[-1]}")
    if monitor.get("recording_error"):
        sys.stderr.write(f"tsm-twin: error: the recording failed: {clip(monitor['recording_error'])}\n")
        return EXIT_FAILED
    return EXIT_FAULT if summary["lost"] or summary.get("fault") else 0


def _number(x):
    """A float for summary.json: None where it is not known (NaN: JSON has no NaN)."""
    return None if x is None or (isinstance(x, float) and math.isnan(x)) else x


def main(argv=None):
    args = build_parser().parse_args(argv)
    return run_twin(args)


if __name__ == "__main__":
    sys.exit(main())
