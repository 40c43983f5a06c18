"""``tsm-sim``: the headless command line.

    tsm-sim run SCENE.yaml [--duration S] [--seed N] [--set key=value ...] [--json PATH]
                           [--states PATH.npz --state-every S] [--plot PATH.png]
    tsm-sim node [SCENE.yaml] [--duration S] [--seed N] [--start-paused] [--json PATH]
                 [--final-state PATH.npz] [--ros-args ...]
    tsm-sim param set|get|describe|list NODE ..., topic echo TOPIC, service call SERVICE [DATA]

Bad input (scene file, --set values, options, the ``--ros-args`` parameters of ``node``) exits with code 2
and one clear line, no traceback; every input is bounded before the work starts (docs/reliability.md).
A run in which particles were lost (a numerical fault) reports each one and exits with code 3.
"""

import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

from .cli_common import EXIT_BAD_INPUT, EXIT_FAULT, Parser, clip, finite_nonneg, positive, progress, seed

MAX_SNAPSHOTS = 10_000  # --states snapshots of one run
MAX_SNAPSHOT_ROWS = 20_000_000  # --states snapshots x particles (about 80 bytes each in memory)
# parameters every ROS 2 node has besides the scene's (tsm_sim.scene.SPECS)
ROS_STANDARD_PARAMS = ("use_sim_time", "start_type_description_service")
ROS_STANDARD_PREFIXES = ("qos_overrides.",)


def build_parser():
    p = Parser(prog="tsm-sim", description="Tumbler screening machine DEM simulation (headless).")
    sub = p.add_subparsers(dest="command", required=True, parser_class=Parser)
    r = sub.add_parser("run", help="run a scene headless and print the efficiency table")
    r.add_argument("scene", help="scene file (ROS 2 parameter YAML, see config/)")
    r.add_argument("--duration", type=finite_nonneg, help="simulated seconds (default: solver.duration_s)")
    r.add_argument("--seed", type=seed, help="random seed (overrides solver.seed)")
    r.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a scene key; VALUE is YAML, as in the scene file (80.0, [1.0, 2.0], true)",
    )
    r.add_argument("--json", metavar="PATH", help="write the run summary as JSON")
    r.add_argument("--states", metavar="PATH.npz", help="write particle states (inertial frame) as npz")
    r.add_argument(
        "--state-every",
        type=positive,
        default=0.1,
        metavar="S",
        help="interval of the --states snapshots [s] (default 0.1)",
    )
    r.add_argument("--plot", metavar="PATH.png", help="write a PNG of c(t), c_i(t) and the counts per level")
    r.add_argument("--quiet", action="store_true", help="no progress bar, no table")
    r.add_argument(
        "--fault-state",
        metavar="PATH.npz",
        default="tsm_fault_state.npz",
        help="where a numerical fault writes the last good state (default tsm_fault_state.npz)",
    )
    n = sub.add_parser(
        "node",
        help="run the ROS 2 node tsm_sim (live parameters, topics, services)",
        epilog="Standard ROS arguments follow --ros-args, e.g. --ros-args -p machine.speed_rpm:=80.0 -r __ns:=/line1",
    )
    n.add_argument("scene", nargs="?", help="scene file (default: the paper's continuous scene)")
    n.add_argument(
        "--duration",
        type=finite_nonneg,
        help="stop after this many simulated seconds (default: run until SIGINT/SIGTERM)",
    )
    n.add_argument("--seed", type=seed, help="random seed (overrides solver.seed)")
    n.add_argument(
        "--start-paused", action="store_true", help="start paused; resume with the service /tsm_sim/pause (data: false)"
    )
    n.add_argument("--json", metavar="PATH", help="write the run summary (the tsm-sim run --json schema) at exit")
    n.add_argument(
        "--final-state",
        metavar="PATH.npz",
        help="at exit, write the simulator's particles as /tsm/particles has them (t, position, "
        "radius, level, size_class, state) and the /tsm/level_counts table (counts) as npz",
    )
    from .rostool import add_parsers

    add_parsers(sub, Parser)
    return p


def efficiency_table(summary):
    """The efficiency table as text (top level first, like the machine): per level the particles that left
    through its outlets and those in it now, each sorted (its target level) or gangue (undersized), c_i on
    the summary's reading (tsm_sim.counting), windowed c_i, and the particles that fell through its deck."""
    lines = [
        f"{'':>5} {'left (outlets)':>15} {'in the level':>15}",
        f"{'level':>5} {'sorted':>7} {'gangue':>7} {'sorted':>7} {'gangue':>7} {'c_i [%]':>8} {'window':>7} "
        f"{'crossed':>8}",
    ]
    for lv in reversed(summary["levels"]):
        ci = f"{lv['efficiency']:8.1f}" if lv["has_data"] else f"{'no data':>8}"
        lines.append(
            f"{lv['level']:>5} {lv['sorted']:>7} {lv['gangue']:>7} {lv['present_sorted']:>7} "
            f"{lv['present_gangue']:>7} {ci} {lv['efficiency_window']:7.1f} {lv['deck_crossings']:>8}"
        )
    other = "outlets" if summary["counting"] == "levels" else "levels"
    lines.append(
        f"efficiency c = {summary['efficiency']:.1f} % cumulative, "
        f"{summary['efficiency_window']:.1f} % over the last {summary['window_s']:g} s "
        f"({summary['counting']} reading; {summary['efficiency_' + other]:.1f} % on the {other} reading)"
    )
    lines.append(
        f"fed {summary['fed']} = in machine {summary['in_machine']} + left {summary['left']} "
        f"+ lost {summary['lost']}; delayed insertions {summary['delayed']}"
    )
    lines.append(
        f"{summary['sim_time']:.2f} s simulated in {summary['wall_time']:.1f} s wall "
        f"(JIT {summary['jit_time']:.1f} s extra), {summary['steps']} steps of {summary['dt'] * 1e6:.2f} us, "
        f"{summary['particle_steps_per_s'] / 1e6:.2f} M particle-steps/s"
    )
    return "\n".join(lines)


def _progress(total, enabled):
    return progress(
        total,
        "sim s",
        enabled,
        bar_format="{l_bar}{bar}| {n:.2f}/{total:.2f} s [{elapsed}<{remaining}, {rate_fmt}] {postfix}",
    )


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
    np.savez_compressed(
        path,
        t=np.array([s["t"] for s in snaps]),
        position=pos,
        velocity=vel,
        angular_velocity=omg,
        radius=np.array(sim.pid_radius),
        alive=alive,
        level=level,
        target_level=np.array(sim.pid_cls, dtype=np.int8),
    )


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


def _error(prog, exc):
    """Write ``prog: error: MESSAGE`` (clipped as a scene message is) and return exit code 2."""
    from .scene import SCENE_MESSAGE_CHARS

    sys.stderr.write(f"{prog}: error: {clip(exc, SCENE_MESSAGE_CHARS)}\n")
    return EXIT_BAD_INPUT


def check_snapshots(state_every, duration, dt, particles):
    """Refuse (ValueError) a --states request that cannot end or does not fit: an interval below the time
    step, more than MAX_SNAPSHOTS snapshots, or more than MAX_SNAPSHOT_ROWS particle rows in all."""
    if state_every < dt:
        raise ValueError(
            f"--state-every {state_every:g} s is below the time step dt = {dt:.4g} s: "
            f"a snapshot interval of at least one step is required"
        )
    count = math.floor(duration / state_every + 1e-9) + 2
    if count > MAX_SNAPSHOTS:
        raise ValueError(
            f"--state-every {state_every:g} s over {duration:g} s gives {count} snapshots: at most "
            f"{MAX_SNAPSHOTS} are allowed (raise --state-every)"
        )
    if count * particles > MAX_SNAPSHOT_ROWS:
        raise ValueError(
            f"--state-every {state_every:g} s over {duration:g} s gives {count} snapshots of up to "
            f"{particles} particles: at most {MAX_SNAPSHOT_ROWS} particle rows in all are allowed "
            f"(raise --state-every)"
        )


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
        duration = scene["solver.duration_s"] if args.duration is None else args.duration
        if args.states:
            check_snapshots(args.state_every, duration, sim.dt, len(scene["particles.initial"]) // 7 + len(sim.package))
    except (SceneError, OSError, ValueError) as exc:
        return _error("tsm-sim", exc)
    bar = _progress(duration, sys.stderr.isatty() and not args.quiet)
    t_wall = time.perf_counter()

    def on_report(row):
        if bar is not None:
            bar.n = min(row["t"], duration)
            bar.set_postfix_str(f"c={row['efficiency']:.1f}% in={row['in_machine']} left={row['left']}", refresh=False)
            bar.refresh()

    snaps = []
    fault = None
    try:
        if args.states:
            snaps.append(sim.snapshot())
            while sim.t < duration - 0.5 * sim.dt:
                t0 = sim.t
                sim.advance(min(args.state_every, duration - sim.t), on_report)
                snaps.append(sim.snapshot())
                if sim.t <= t0:  # no step fits what is left (below half a step): the run is done
                    break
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
        return _error("tsm-sim", f"cannot write the output: {exc}")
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
        sys.stderr.write(
            f"tsm-sim: numerical fault: particle {ev['pid']} (r = {ev['radius'] * 1e3:g} mm) "
            f"{ev['reason']} at t = {ev['t']:.5f} s, level {ev['level']}, vessel-frame position "
            f"{np.round(ev['position_vessel'], 4).tolist()} m; reduce solver.dt (or solver.dt_divisor "
            f"up) or raise contact.*.stiffness\n"
        )
    return EXIT_FAULT if summary["lost"] else 0


def _param_allowed(key):
    return key in ROS_STANDARD_PARAMS or key.startswith(ROS_STANDARD_PREFIXES)


def _flat_params(tree, prefix, source):
    """{dotted name: value} of a ``ros__parameters`` mapping (nested groups joined with '.')."""
    from .scene import SceneError

    out = {}
    for name, value in tree.items():
        if not isinstance(name, str):
            raise SceneError(f"{source}: parameter name {name!r} is not a string")
        key = f"{prefix}.{name}" if prefix else name
        if isinstance(value, dict):
            out.update(_flat_params(value, key, source))
        else:
            out[key] = value
    return out


def _check_param(key, value, source):
    """Refuse (SceneError) a parameter the node does not have, or a value its scene key does not allow."""
    from .scene import SPECS, SceneError, _unknown_key, validate_value

    if key in SPECS:
        try:
            validate_value(key, value)
        except SceneError as exc:
            raise SceneError(f"{source}: {exc}") from None
    elif key == "use_sim_time":
        if not isinstance(value, bool):
            raise SceneError(f"{source}: use_sim_time = {value!r} must be a bool (true or false)")
    elif not _param_allowed(key):
        raise SceneError(f"{source}: {_unknown_key(key)}: the node tsm_sim has no such parameter")


def _node_applies(pattern, node_name):
    """Whether a parameter file's node entry (``tsm_sim``, ``/ns/tsm_sim``, ``/**``, ``/*``) names the node."""
    if pattern.strip("/") in ("**", "*"):
        return True
    return pattern.rstrip("/").split("/")[-1] in (node_name, "*", "**")


def check_ros_args(ros_args):
    """Check the parameters that ``--ros-args`` gives the node before it is built: each ``-p name:=value``
    and each ``--params-file`` entry for the node must name a scene parameter (tsm_sim.scene.SPECS) with an
    allowed value, or a ROS 2 standard one (use_sim_time, qos_overrides.*). A missing, unreadable or
    malformed parameter file is refused the way a scene file is (the same caps).

    Raises:
        SceneError: one line naming the parameter (or the file) and what is allowed.
    """
    from .scene import NODE_NAME, SceneError, load_yaml_text

    if not ros_args:
        return
    items = list(ros_args[1:])
    node_name = NODE_NAME
    for i, tok in enumerate(items):  # a remapped node name changes which file entries apply
        if tok in ("-r", "--remap") and i + 1 < len(items) and items[i + 1].startswith(("__node:=", "__name:=")):
            node_name = items[i + 1].split(":=", 1)[1]
    in_ros = False
    i = 0
    while i < len(items):
        tok = items[i]
        if tok == "--ros-args":
            in_ros = True
        elif tok == "--":
            in_ros = False
        elif in_ros and tok in ("-p", "--param"):
            if i + 1 >= len(items):
                raise SceneError(f"--ros-args {tok} needs name:=value")
            rule = items[i + 1]
            name, sep, raw = rule.partition(":=")
            if not sep or not name:
                raise SceneError(
                    f"--ros-args {tok} {clip(rule, 80)!r}: write name:=value, e.g. machine.speed_rpm:=80.0"
                )
            node, _, key = name.rpartition(":")
            if not node or _node_applies(node, node_name):
                value = load_yaml_text(raw, f"--ros-args -p {key}") if raw.strip() else ""
                _check_param(key, value, f"--ros-args -p {key}")
            i += 1
        elif in_ros and tok == "--params-file":
            if i + 1 >= len(items):
                raise SceneError("--ros-args --params-file needs a file name")
            _check_params_file(items[i + 1], node_name)
            i += 1
        i += 1


def _check_params_file(path, node_name):
    from .scene import SceneError, _read_text, load_yaml_text

    try:
        text = _read_text(path)
    except SceneError as exc:
        raise SceneError(f"--params-file: {str(exc).replace('scene file', 'parameter file')}") from None
    tree = load_yaml_text(text, path)
    expected = "expected node names, each with a 'ros__parameters:' mapping (e.g. tsm_sim: or /**:)"
    if not isinstance(tree, dict):
        raise SceneError(f"--params-file {path}: the top level is not a mapping: {expected}")
    for node, entry in tree.items():
        if (
            not isinstance(node, str)
            or not isinstance(entry, dict)
            or not isinstance(entry.get("ros__parameters"), (dict, type(None)))
        ):
            raise SceneError(
                f"--params-file {path}: entry {clip(repr(node), 60)} is not a node with a "
                f"'ros__parameters:' mapping: {expected}"
            )
        if _node_applies(node, node_name):
            for key, value in _flat_params(entry.get("ros__parameters") or {}, "", path).items():
                _check_param(key, value, f"--params-file {path}")


def cmd_node(args, ros_args):
    from .scene import Scene, SceneError

    try:
        check_ros_args(ros_args)
        scene = Scene.from_file(args.scene) if args.scene else Scene.defaults()
        if args.seed is not None:
            scene = scene.with_changes({"solver.seed": args.seed})
        _check_writable("--json", args.json)
        _check_writable("--final-state", args.final_state)
    except (SceneError, OSError) as exc:
        return _error("tsm-sim node", exc)
    from .node import run_node

    try:
        return run_node(scene, ros_args, args.duration, args.start_paused, args.json, args.final_state)
    except (SceneError, OSError) as exc:
        return _error("tsm-sim node", exc)
    except Exception as exc:
        if type(exc).__name__ != "RCLError":  # rcl refusing the --ros-args: bad input, one line
            raise
        return _error("tsm-sim node", f"the ROS arguments were refused: {exc}")


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    from . import rostool

    if rostool.is_node_verb(argv):  # node list: the ros2-like verb, not the sim node
        return rostool.main(argv)
    ros_args = None
    if "--ros-args" in argv:  # standard ROS arguments go to rclpy untouched
        i = argv.index("--ros-args")
        argv, ros_args = argv[:i], ["tsm-sim"] + argv[i:]
    args = build_parser().parse_args(argv)
    if args.command in ("run", "node"):
        from .engine import team_setting

        try:
            team_setting(os.environ.get("TSM_TEAM_THREADS", "auto"))
        except ValueError as exc:
            return _error(f"tsm-sim {args.command}", exc)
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
