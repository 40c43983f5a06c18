"""What each skip saves on the paper scene: every optimisation that leaves out work a scene does not need,
measured on and off in the same run.

    python -m bench.skips [--duration S] [--json PATH] [--png PATH]

Runs config/paper_continuous.yaml (one thread, --duration simulated seconds, 15 by default) with:

* ``baseline``: every skip on (the defaults);
* ``no compaction``: particles that left stay in the working arrays (the kernels still skip them, one
  state test per row per pass), instead of being dropped after the chunk in which they leave;
* ``skin r x``: the Verlet skin (``solver.skin_ratio``, default 1.6 r_min) at other values, down to a
  rebuild nearly every step: where reusing the list pays;
* ``frictionless``, ``frictionless, rotation forced``: both friction coefficients 0, so rotation and
  torques are skipped (contact.rot False), against the same scene integrating them anyway (results equal);
* recording: the cost of what ``tsm-sim run --states`` (a snapshot every 0.1 s) and the node's
  ``/tsm/particles`` (cloud arrays and PointCloud2 at 10 Hz) would add, timed on the baseline run's
  final state; nothing is built when nobody asks (no ``--states``, no subscriber).

Two skips have no switch, because they are how the kernels are written, and are not measured on/off:
machine contacts are tested only against the surfaces of a particle's own level (the deck and ceiling
tests fire only within a radius of them, the outlet test only at the wall), and levels without
particles cost nothing (the loops run over particles, not levels).
"""

import argparse
import json
import time
from pathlib import Path

import numpy as np

from tsm_sim.scene import Scene
from tsm_sim.simulator import Simulator, warm_up

ROOT = Path(__file__).resolve().parents[1]
SKINS = (0.05, 0.2, 0.4, 0.8, 2.4)


def run(scene, duration, label, setup=None):
    sim = Simulator(scene)
    if setup:
        setup(sim)
    t0 = time.perf_counter()
    sim.advance(duration)
    wall = time.perf_counter() - t0
    s = sim.summary(wall)
    row = dict(
        label=label,
        wall_s=wall,
        steps=s["steps"],
        particle_steps=s["particle_steps"],
        neighbour_builds=s["neighbour_builds"],
        efficiency=s["efficiency"],
        fed=s["fed"],
        lost=s["lost"],
        in_machine=s["in_machine"],
        working_rows=len(sim.state),
    )
    print(
        f"{label:32s} {wall:7.2f} s  {s['neighbour_builds']:7d} builds  c = {s['efficiency']:.2f} %  "
        f"rows {len(sim.state)}",
        flush=True,
    )
    return row, sim


def recording_costs(sim, duration):
    """Seconds that snapshots every 0.1 s and clouds at 10 Hz would add over ``duration`` (timed on sim)."""
    reps = 50
    t0 = time.perf_counter()
    for _ in range(reps):
        sim.snapshot()
    snap = (time.perf_counter() - t0) / reps
    out = dict(snapshot_s=snap, states_every_0_1_s_total_s=snap * duration / 0.1)
    try:
        from tsm_msgs_py.convert import particles_to_cloud
        from tsm_sim.node import cloud_arrays
    except ImportError as e:  # no ROS message packages: the cloud is not measured
        out["cloud_unavailable"] = str(e)
        return out
    t0 = time.perf_counter()
    for _ in range(reps):
        particles_to_cloud(sim.t, *cloud_arrays(sim))
    cloud = (time.perf_counter() - t0) / reps
    out.update(cloud_s=cloud, cloud_10_hz_total_s=cloud * duration * 10.0)
    return out


def plot(rows, base, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 0.42 * len(rows) + 1.2), constrained_layout=True)
    labels = [r["label"] for r in rows]
    walls = [r["wall_s"] for r in rows]
    ax.barh(labels, walls, color=["C2" if r["label"] == "baseline" else "C0" for r in rows])
    ax.axvline(base, color="C2", lw=1)
    for k, r in enumerate(rows):
        ax.text(r["wall_s"], k, f" {r['wall_s']:.1f} s ({r['wall_s'] / base:.2f}x)", va="center", fontsize=8)
    ax.invert_yaxis()
    ax.set_xlabel("wall time [s], one thread")
    ax.set_title("paper scene: what each skip saves (baseline = every skip on)")
    ax.set_xlim(0, max(walls) * 1.3)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m bench.skips", description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=15.0, help="simulated seconds per run (default 15)")
    p.add_argument("--json", default=str(ROOT / "bench" / "results" / "skips.json"))
    p.add_argument("--png", default=None, help="plot (default: the JSON path with .png)")
    a = p.parse_args(argv)
    if not a.duration > 0:
        p.error(f"--duration: {a.duration!r} is not allowed; give a positive number of seconds")
    jit = warm_up()
    scene = Scene.from_file(ROOT / "config" / "paper_continuous.yaml")
    rows = []
    base, sim = run(scene, a.duration, "baseline")
    rows.append(base)
    rec = recording_costs(sim, a.duration)

    def no_compaction(s):
        s.state.compact = lambda: 0  # particles that left stay in the working arrays

    rows.append(run(scene, a.duration, "no compaction", no_compaction)[0])
    r0 = scene["solver.skin_ratio"]
    for sk in SKINS:
        rows.append(run(scene.with_changes({"solver.skin_ratio": sk}), a.duration, f"skin {sk} r (default {r0})")[0])
    slick = scene.with_changes({"contact.particle.friction": 0.0, "contact.wall.friction": 0.0})
    fr, sim_a = run(slick, a.duration, "frictionless")

    def force_rotation(s):
        s.contact = s.contact._replace(rot=True)

    fr_rot, sim_b = run(slick, a.duration, "frictionless, rotation forced", force_rotation)
    same = bool(np.array_equal(sim_a.state.pos, sim_b.state.pos) and np.array_equal(sim_a.state.vel, sim_b.state.vel))
    fr["same_result_as_rotation_forced"] = fr_rot["same_result_as_skipped"] = same
    rows += [fr, fr_rot]
    b = base["wall_s"]
    saves = {
        "compaction": rows[1]["wall_s"] - b,
        "rotation_when_frictionless": fr_rot["wall_s"] - fr["wall_s"],
        "verlet_skin_vs_rebuild_nearly_every_step": next(r for r in rows if r["label"].startswith("skin 0.05"))[
            "wall_s"
        ]
        - b,
        "states_not_recorded": rec["states_every_0_1_s_total_s"],
    }
    if "cloud_10_hz_total_s" in rec:
        saves["cloud_not_built"] = rec["cloud_10_hz_total_s"]
    out = dict(
        benchmark="skips",
        scene="config/paper_continuous.yaml",
        duration=a.duration,
        jit_time=jit,
        rows=rows,
        recording=rec,
        saves_s=saves,
        note="saves_s: seconds of wall time each skip saves on this run (positive = the skip helps)",
    )
    print("saved by each skip (s): " + ", ".join(f"{k} {v:+.2f}" for k, v in saves.items()))
    print(f"frictionless runs identical with rotation skipped and forced: {same}")
    Path(a.json).parent.mkdir(parents=True, exist_ok=True)
    Path(a.json).write_text(json.dumps(out, indent=1))
    png = a.png or str(Path(a.json).with_suffix(".png"))
    plot(rows, b, png)
    print(f"wrote {a.json} and {png}")


if __name__ == "__main__":
    main()
