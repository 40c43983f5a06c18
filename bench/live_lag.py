"""A live node at real_time_factor 1.0: how far its /clock falls behind wall time.

    python -m bench.live_lag [--duration S] [--scene SCENE.yaml] [--baseline DIR] [--json PATH] [--png PATH]

Starts ``tsm-sim node`` on the default scene (or SCENE.yaml) with ``solver.real_time_factor:=1.0`` in its
own process and ROS domain, subscribes to /clock, and records, for every message over ``--duration``
seconds of wall time (60 by default), the wall time it arrived and the simulated time it carries. The
lag is (wall - wall at the first message) - (simulated - simulated at the first message): 0 when the
twin keeps up, growing when it falls behind. Reported: the lag's largest value and its last, and the
simulated over wall time of the whole run and of its last LATE_S seconds (the machine is fullest then:
the speed-up real time needs there is one over that factor). From the node's own run summary (``tsm-sim
node --json``), where its stepping time went: the kernels, and the rest (the feed, the fault checks, the
publishing), with the kernels' time per particle-step. ``--baseline DIR`` first runs the node of another checkout
(its code, on the same scene: config/paper_continuous.yaml, the default, unless --scene) the same way,
so that the two factors are taken minutes apart on the same machine, and reports their ratio. Writes
bench/results/live_lag.json and .png.
"""

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LATE_S = 10.0  # the end of the run the late factor is taken over [s of wall time]


def record(cmd, duration, cwd, env):
    """Run the node command ``cmd`` and record its /clock for ``duration`` wall seconds: (rows, output)
    with rows (wall time [s], simulated time [s]) per message."""
    import rclpy
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock

    proc = subprocess.Popen(cmd, env=env, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    rclpy.init()
    node = Node("tsm_live_lag")
    rows = []
    node.create_subscription(
        Clock,
        "/clock",
        lambda m: rows.append((time.monotonic(), m.clock.sec + 1e-9 * m.clock.nanosec)),
        QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT),
    )
    t_start = time.monotonic()
    try:
        while proc.poll() is None and (not rows or rows[-1][0] - rows[0][0] < duration):
            rclpy.spin_once(node, timeout_sec=0.1)
            if not rows and time.monotonic() - t_start > 300:
                raise SystemExit("no /clock within 300 s")
    finally:
        node.destroy_node()
        rclpy.shutdown()
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        out = proc.communicate(timeout=30)[0]
    if len(rows) < 2:
        raise SystemExit(f"the node published no /clock:\n{out}")
    return rows, out


def summarise(rows):
    """The lag series and its figures from the recorded rows."""
    w0, s0 = rows[0]
    wall = [w - w0 for w, _ in rows]
    sim = [s - s0 for _, s in rows]
    lag = [w - s for w, s in zip(wall, sim)]
    k = next(i for i, w in enumerate(wall) if w >= wall[-1] - LATE_S)
    late = (sim[-1] - sim[k]) / (wall[-1] - wall[k]) if wall[-1] > wall[k] else float("nan")
    return dict(
        duration_wall_s=wall[-1],
        messages=len(rows),
        sim_time_s=sim[-1],
        real_time_factor=sim[-1] / wall[-1],
        late_real_time_factor=late,
        lag_max_s=max(lag),
        lag_last_s=lag[-1],
        lag_min_s=min(lag),
        load=os.getloadavg()[0],
        wall=wall[::10],
        lag=lag[::10],
    )


def stepping_split(summary):
    """Where the node's stepping time went, from its run summary (tsm-sim run --json schema): the wall time
    of its ticks [s], of that the kernels' [s] and their share, the rest [s], the kernels' time per
    particle-step [ns], and the particles in the machine at the end."""
    wall, kernel = float(summary["wall_time"]), float(summary["kernel_time"])
    ps = int(summary["particle_steps"])
    return dict(
        stepping_wall_s=wall,
        kernel_s=kernel,
        kernel_share=kernel / wall if wall > 0 else float("nan"),
        outside_kernels_s=wall - kernel,
        kernel_ns_per_particle_step=1e9 * kernel / ps if ps else float("nan"),
        steps=int(summary["steps"]),
        in_machine_end=int(summary["in_machine"]),
        team_share=summary.get("team_share"),  # of the particle-steps, run on the thread team
    )


def _split_line(sp):
    return (
        f"  stepping {sp['stepping_wall_s']:.1f} s of wall time: the kernels {sp['kernel_s']:.1f} s "
        f"({100 * sp['kernel_share']:.0f} %), the rest (feed, fault checks, publishing) "
        f"{sp['outside_kernels_s']:.1f} s; {sp['kernel_ns_per_particle_step']:.1f} ns per particle-step in the "
        f"kernels; {sp['in_machine_end']} particles in the machine at the end"
        + ("" if sp.get("team_share") is None else f"; {100 * sp['team_share']:.0f} % of them on the team")
    )


def _line(who, r):
    return (
        f"{who}: {r['messages']} /clock messages over {r['duration_wall_s']:.1f} s of wall time: "
        f"{r['sim_time_s']:.2f} s simulated (factor {r['real_time_factor']:.3f}); lag behind wall time: "
        f"largest {r['lag_max_s']:.3f} s, last {r['lag_last_s']:.3f} s; factor over the last {LATE_S:g} s "
        f"{r['late_real_time_factor']:.3f}"
    )


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m bench.live_lag", description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=60.0, help="wall seconds to record")
    p.add_argument("--scene", default=None)
    p.add_argument("--baseline", default=None, help="a checkout whose node runs first, the same way")
    p.add_argument("--domain", type=int, default=77, help="ROS_DOMAIN_ID of the node and the listener")
    p.add_argument("--json", default=str(ROOT / "bench" / "results" / "live_lag.json"))
    p.add_argument("--png", default=None)
    a = p.parse_args(argv)
    from bench import commit_of
    from bench.paper_scene import SCENE, _scene_for

    os.environ["ROS_DOMAIN_ID"] = str(a.domain)
    os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    args = ["--ros-args", "-p", "solver.real_time_factor:=1.0"]
    node = [sys.executable, "-m", "tsm_sim.cli", "node"]
    base = None
    scene = a.scene
    if a.baseline:
        scene = scene or str(SCENE)
        directory = Path(a.baseline).resolve()
        theirs = str(_scene_for(directory)) if a.scene is None else a.scene
        env = dict(os.environ, PYTHONPATH=str(directory))
        base = summarise(record(node + [theirs] + args, a.duration, str(directory), env)[0])
        base["directory"] = str(directory)
        base["commit"] = commit_of(directory)
        print(_line("baseline", base))
    with tempfile.TemporaryDirectory() as tmp:
        summary_path = Path(tmp) / "summary.json"
        cmd = node + ([scene] if scene else []) + ["--json", str(summary_path)] + args
        rows, _ = record(cmd, a.duration, str(ROOT), dict(os.environ))
        summary = json.loads(summary_path.read_text())
    res = dict(
        benchmark="live_lag",
        scene=scene or "default",
        commit=commit_of(ROOT),
        **summarise(rows),
        split=stepping_split(summary),
    )
    print(_line("this engine", res))
    print(_split_line(res["split"]))
    if base is not None:
        res["baseline"] = base
        res["factor_ratio"] = res["real_time_factor"] / base["real_time_factor"]
        print(f"real-time factor against the baseline: {res['factor_ratio']:.3f}x")
    Path(a.json).parent.mkdir(parents=True, exist_ok=True)
    Path(a.json).write_text(json.dumps(res, indent=1))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 3.8), constrained_layout=True)
    ax.plot(res["wall"], res["lag"], "-", lw=1, label=f"this engine ({res['real_time_factor']:.3f})")
    if base is not None:
        ax.plot(base["wall"], base["lag"], "--", lw=1, label=f"baseline ({base['real_time_factor']:.3f})")
    ax.set(
        xlabel="wall time since the first /clock [s]",
        ylabel="lag of /clock behind wall time [s]",
        title="live node at real_time_factor 1.0 (simulated / wall in the legend)",
    )
    ax.legend()
    ax.grid(alpha=0.3)
    png = a.png or str(Path(a.json).with_suffix(".png"))
    fig.savefig(png, dpi=110)
    print(f"wrote {a.json} and {png}")


if __name__ == "__main__":
    main()
