"""A live node at real_time_factor 1.0: how far its /clock falls behind wall time.

    python -m bench.live_lag [--duration S] [--scene SCENE.yaml] [--json PATH] [--png PATH]

Starts ``tsm-sim node`` on the default scene (or SCENE.yaml) with ``solver.real_time_factor:=1.0`` in its
own process and ROS domain, subscribes to /clock, and records, for every message over ``--duration``
seconds of wall time (60 by default), the wall time it arrived and the simulated time it carries. The
lag is (wall - wall at the first message) - (simulated - simulated at the first message): 0 when the
twin keeps up, growing when it falls behind. Reported: the lag's largest value and its last, and the
simulated over wall time of the whole run. Writes bench/results/live_lag.json and .png.
"""

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m bench.live_lag", description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=60.0, help="wall seconds to record")
    p.add_argument("--scene", default=None)
    p.add_argument("--domain", type=int, default=77, help="ROS_DOMAIN_ID of the node and the listener")
    p.add_argument("--json", default=str(ROOT / "bench" / "results" / "live_lag.json"))
    p.add_argument("--png", default=None)
    a = p.parse_args(argv)
    os.environ["ROS_DOMAIN_ID"] = str(a.domain)
    os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    import rclpy
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock

    cmd = (
        [sys.executable, "-m", "tsm_sim.cli", "node"]
        + ([a.scene] if a.scene else [])
        + ["--ros-args", "-p", "solver.real_time_factor:=1.0"]
    )
    proc = subprocess.Popen(cmd, env=dict(os.environ), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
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
        while proc.poll() is None and (not rows or rows[-1][0] - rows[0][0] < a.duration):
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
    w0, s0 = rows[0]
    wall = [w - w0 for w, _ in rows]
    sim = [s - s0 for _, s in rows]
    lag = [w - s for w, s in zip(wall, sim)]
    res = dict(
        benchmark="live_lag",
        scene=a.scene or "default",
        duration_wall_s=wall[-1],
        messages=len(rows),
        sim_time_s=sim[-1],
        real_time_factor=sim[-1] / wall[-1],
        lag_max_s=max(lag),
        lag_last_s=lag[-1],
        lag_min_s=min(lag),
        load=os.getloadavg()[0],
        wall=wall[::10],
        lag=lag[::10],
    )
    print(
        f"{len(rows)} /clock messages over {wall[-1]:.1f} s of wall time: {sim[-1]:.2f} s simulated "
        f"(factor {res['real_time_factor']:.3f}); lag behind wall time: largest {res['lag_max_s']:.3f} s, "
        f"last {res['lag_last_s']:.3f} s"
    )
    Path(a.json).parent.mkdir(parents=True, exist_ok=True)
    Path(a.json).write_text(json.dumps(res, indent=1))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 3.8), constrained_layout=True)
    ax.plot(wall, lag, "-", lw=1)
    ax.set(
        xlabel="wall time since the first /clock [s]",
        ylabel="lag of /clock behind wall time [s]",
        title=f"live node at real_time_factor 1.0 (simulated / wall = {res['real_time_factor']:.3f})",
    )
    ax.grid(alpha=0.3)
    png = a.png or str(Path(a.json).with_suffix(".png"))
    fig.savefig(png, dpi=110)
    print(f"wrote {a.json} and {png}")


if __name__ == "__main__":
    main()
