"""``tsm-sim``: the headless command line.

    tsm-sim run SCENE.yaml [--duration S] [--seed N] [--set key=value ...] [--json PATH]
                           [--states PATH.npz --state-every S] [--plot PATH.png]
    tsm-sim node [SCENE.yaml] [--duration S] [--seed N] [--start-paused] [--json PATH]
                 [--final-state PATH.npz] [--ros-args ...]
    tsm-sim param set|get|describe|list NODE ..., topic echo TOPIC, service call SERVICE [DATA]

Bad input (scene file, --set values, options) exits with code 2 and one clear line, no traceback.
A run in which particles were lost (a numerical fault) reports each one and exits with code 3.
"""
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from .cli_common import EXIT_BAD_INPUT, EXIT_FAULT, Parser, finite_nonneg, positive, progress, seed


def build_parser():
    p = Parser(prog="tsm-sim", description="Tumbler screening machine DEM simulation (headless).")
    sub = p.add_subparsers(dest="command", required=True, parser_class=Parser)
    r = sub.add_parser("run", help="run a scene headless and print the efficiency table")
    r.add_argument("scene", help="scene file (ROS 2 parameter YAML, see config/)")
    r.add_argument("--duration", type=finite_nonneg, help="simulated seconds (default: solver.duration_s)")
    r.add_argument("--seed", type=seed, help="random seed (overrides solver.seed)")
    r.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scene key; VALUE is YAML, as in the scene file (80.0, [1.0, 2.0], true)")
    r.add_argument("--json", metavar="PATH", help="write the run summary as JSON")
    r.add_argument("--states", metavar="PATH.npz", help="write particle states (inertial frame) as npz")
    r.add_argument("--state-every", type=positive, default=0.1, metavar="S",
                   help="interval of the --states snapshots [s] (default 0.1)")
    r.add_argument("--plot", metavar="PATH.png", help="write a PNG of c(t), c_i(t) and the counts per level")
    r.add_argument("--quiet", action="store_true", help="no progress bar, no table")
    r.add_argument("--fault-state", metavar="PATH.npz", default="tsm_fault_state.npz",
                   help="where a numerical fault writes the last good state (default tsm_fault_state.npz)")
    n = sub.add_parser("node", help="run the ROS 2 node tsm_sim (live parameters, topics, services)",
                       epilog="Standard ROS arguments follow --ros-args, e.g. "
                              "--ros-args -p machine.speed_rpm:=80.0 -r __ns:=/line1")
    n.add_argument("scene", nargs="?", help="scene file (default: the paper's continuous scene)")
    n.add_argument("--duration", type=finite_nonneg,
                   help="stop after this many simulated seconds (default: run until SIGINT/SIGTERM)")
    n.add_argument("--seed", type=seed, help="random seed (overrides solver.seed)")
    n.add_argument("--start-paused", action="store_true",
                   help="start paused; resume with the service /tsm_sim/pause (data: false)")
    n.add_argument("--json", metavar="PATH", help="write the run summary (the tsm-sim run --json schema) at exit")
    n.add_argument("--final-state", metavar="PATH.npz",
                   help="at exit, write the simulator's particles as /tsm/particles has them (t, position, "
                        "radius, level, size_class, state) and the /tsm/level_counts table (counts) as npz")
    from .rostool import add_parsers
    add_parsers(sub, Parser)
    return p


def efficiency_table(summary):
    """The efficiency table as text (top level first, like the machine): per level the particles that left
    through its outlets and those in it now, each sorted (its target level) or gangue (undersized), c_i on
    the summary's reading (tsm_sim.counting), windowed c_i, and the particles that fell through its deck."""
    lines = [f"{'':>5} {'left (outlets)':>15} {'in the level':>15}",
             f"{'level':>5} {'sorted':>7} {'gangue':>7} {'sorted':>7} {'gangue':>7} {'c_i [%]':>8} {'window':>7} "
             f"{'crossed':>8}"]
    for lv in reversed(summary["levels"]):
        ci = f"{lv['efficiency']:8.1f}" if lv["has_data"] else f"{'no data':>8}"
        lines.append(f"{lv['level']:>5} {lv['sorted']:>7} {lv['gangue']:>7} {lv['present_sorted']:>7} "
                     f"{lv['present_gangue']:>7} {ci} {lv['efficiency_window']:7.1f} {lv['deck_crossings']:>8}")
    other = "outlets" if summary["counting"] == "levels" else "levels"
    lines.append(f"efficiency c = {summary['efficiency']:.1f} % cumulative, "
                 f"{summary['efficiency_window']:.1f} % over the last {summary['window_s']:g} s "
                 f"({summary['counting']} reading; {summary['efficiency_' + other]:.1f} % on the {other} reading)")
    lines.append(f"fed {summary['fed']} = in machine {summary['in_machine']} + left {summary['left']} "
                 f"+ lost {summary['lost']}; delayed insertions {summary['delayed']}")
    lines.append(f"{summary['sim_time']:.2f} s simulated in {summary['wall_time']:.1f} s wall "
                 f"(JIT {summary['jit_time']:.1f} s extra), {summary['steps']} steps of {summary['dt'] * 1e6:.2f} us, "
                 f"{summary['particle_steps_per_s'] / 1e6:.2f} M particle-steps/s")
    return "\n".join(lines)


def _progress(total, enabled):
    return progress(total, "sim s", enabled,
                    bar_format="{l_bar}{bar}| {n:.2f}/{total:.2f} s [{elapsed}<{remaining}, {rate_fmt}] {postfix}")


def _write_states(path, snaps, sim):
    n = sim.fed
    T = len(snaps)
    pos = np.full((T, n, 3), np.nan)
    vel = np.full((T, n, 3), np.nan)
    omg = np.full((T, n, 3), np.nan)
    alive = np.zeros((T, n), dtype=bool)
    level = np.zeros((T, n), dtype=np.int8)
    for k, s in enumerate(snaps):
        pos[k, s["pid"]] = s["position"]
        vel[k, s["pid"]] = s["velocity"]
        omg[k, s["pid"]] = s["angular_velocity"]
        alive[k, s["pid"]] = True
        level[k, s["pid"]] = s["level"]
    np.savez_compressed(path, t=np.array([s["t"] for s in snaps]), position=pos, velocity=vel,
                        angular_velocity=omg, radius=np.array(sim.pid_radius), alive=alive, level=level,
                        target_level=np.array(sim.pid_cls, dtype=np.int8))


def _check_writable(option, path):
    """Refuse an output path before the run rather than lose the run at the end."""
    if path is None:
        return
    p = Path(path)
    if p.is_dir():
        raise OSError(f"{option} {path}: is a directory, a file name is required")
    parent = p.resolve().parent
    if not parent.is_dir():
        raise OSError(f"{option} {path}: directory {parent} does not exist")
    if not os.access(parent, os.W_OK) or (p.exists() and not os.access(p, os.W_OK)):
        raise OSError(f"{option} {path}: not writable")


def cmd_run(args):
    from .scene import Scene, SceneError, parse_set_argument
    from .simulator import SimulationFault, Simulator, warm_up
    try:
        _check_writable("--json", args.json)
        _check_writable("--states", args.states)
        _check_writable("--plot", args.plot)
        overrides = dict(parse_set_argument(s) for s in args.set)
        scene = Scene.from_file(args.scene, overrides)
        jit_time = warm_up()
        sim = Simulator(scene, seed=args.seed)
    except (SceneError, OSError) as exc:
        sys.stderr.write(f"tsm-sim: error: {exc}\n")
        return EXIT_BAD_INPUT
    duration = scene["solver.duration_s"] if args.duration is None else args.duration
    bar = _progress(duration, sys.stderr.isatty() and not args.quiet)
    t_wall = time.perf_counter()

    def on_report(row):
        if bar is not None:
            bar.n = min(row["t"], duration)
            bar.set_postfix_str(f"c={row['efficiency']:.1f}% in={row['in_machine']} left={row['left']}",
                                refresh=False)
            bar.refresh()

    snaps = []
    fault = None
    try:
        if args.states:
            snaps.append(sim.snapshot())
            while sim.t < duration - 0.5 * sim.dt:
                sim.advance(min(args.state_every, duration - sim.t), on_report)
                snaps.append(sim.snapshot())
        else:
            sim.advance(duration, on_report)
    except SimulationFault as exc:
        fault = exc
    sim.report()
    wall = time.perf_counter() - t_wall
    if bar is not None:
        bar.n = duration
        bar.close()
    summary = sim.summary(wall)
    summary["jit_time"] = jit_time
    summary["scene_file"] = args.scene
    try:
        if args.json:
            with open(args.json, "w") as fh:
                json.dump(summary, fh, indent=1)
        if args.states:
            _write_states(args.states, snaps, sim)
        if args.plot:
            from .plots import plot_series
            plot_series(summary["series"], args.plot, title=f"{args.scene}, seed {summary['seed']}")
    except OSError as exc:
        sys.stderr.write(f"tsm-sim: error: cannot write the output: {exc}\n")
        return EXIT_BAD_INPUT
    if not args.quiet:
        print(f"Tumbler screening machine: {args.scene} ({summary['motion']} vessel)")
        print(efficiency_table(summary))
    if fault is not None:
        try:
            np.savez_compressed(args.fault_state, **fault.last_good)
            where = f"last good state written to {args.fault_state}"
        except OSError as exc:
            where = f"the last good state could not be written: {exc}"
        sys.stderr.write(f"tsm-sim: {fault}; {where}\n")
        return EXIT_FAULT
    for ev in summary["lost_events"]:
        sys.stderr.write(f"tsm-sim: numerical fault: particle {ev['pid']} (r = {ev['radius'] * 1e3:g} mm) "
                         f"{ev['reason']} at t = {ev['t']:.5f} s, level {ev['level']}, vessel-frame position "
                         f"{np.round(ev['position_vessel'], 4).tolist()} m; reduce solver.dt (or solver.dt_divisor "
                         f"up) or raise contact.*.stiffness\n")
    return EXIT_FAULT if summary["lost"] else 0


def cmd_node(args, ros_args):
    from .scene import Scene, SceneError
    try:
        scene = Scene.from_file(args.scene) if args.scene else Scene.defaults()
        if args.seed is not None:
            scene = scene.with_changes({"solver.seed": args.seed})
        _check_writable("--json", args.json)
        _check_writable("--final-state", args.final_state)
        from .node import run_node
        return run_node(scene, ros_args, args.duration, args.start_paused, args.json, args.final_state)
    except (SceneError, OSError) as exc:
        sys.stderr.write(f"tsm-sim node: error: {exc}\n")
        return EXIT_BAD_INPUT


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    from . import rostool
    if rostool.is_node_verb(argv):   # node list: the ros2-like verb, not the sim node
        return rostool.main(argv)
    ros_args = None
    if "--ros-args" in argv:   # standard ROS arguments go to rclpy untouched
        i = argv.index("--ros-args")
        argv, ros_args = argv[:i], ["tsm-sim"] + argv[i:]
    args = build_parser().parse_args(argv)
    if args.command == "run":
        if ros_args:
            build_parser().error("--ros-args is only for 'tsm-sim node'")
        return cmd_run(args)
    if args.command == "node":
        return cmd_node(args, ros_args)
    if args.command in ("param", "topic", "service"):
        from .rostool import run
        return run(args)
    return EXIT_BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
