"""Wall time of the paper's continuous scene, JIT excluded and reported apart.

    python -m bench.paper_scene [--duration S] [--threads N ...] [--team T ...] [--json PATH] [--png PATH]

Runs config/paper_continuous.yaml for the given simulated time once per thread count (1 and 2 by default,
forcing the count for the whole run) and reports wall time, real-time factor, steps and particle-steps per
second, plus the efficiency so runs can be compared; ``--team`` adds runs on a thread team of that size
(tsm_sim.team). The figures in README come from this script. The PNG (default: the JSON path with .png)
shows simulated against wall time for each run, with the issue's target (15 s in at most 60 s) and
real time.
"""
import argparse
import json
import platform
import time
from pathlib import Path

import numba

from tsm_sim import simulator as simmod
from tsm_sim.scene import Scene
from tsm_sim.simulator import Simulator, warm_up

ROOT = Path(__file__).resolve().parents[1]


def run_once(scene, duration, threads, team=1):
    """One run with ``threads`` numba threads throughout (or a thread team of ``team`` > 1); returns a row."""
    old = simmod.PARALLEL_MIN_PARTICLES
    simmod.PARALLEL_MIN_PARTICLES = 0 if threads > 1 else 10 ** 12
    try:
        sim = Simulator(scene)
        sim.max_threads = threads
        sim.team_threads = team
        trace = [(0.0, sim.t)]
        t0 = time.perf_counter()
        sim.advance(duration, on_report=lambda row: trace.append((time.perf_counter() - t0, sim.t)))
        wall = time.perf_counter() - t0
    finally:
        simmod.PARALLEL_MIN_PARTICLES = old
    s = sim.summary(wall)
    return dict(threads=threads, team=team, sim_time=s["sim_time"], wall_time=wall, real_time_factor=s["sim_time"] / wall,
                steps=s["steps"], particle_steps=s["particle_steps"], particle_steps_per_s=s["particle_steps"] / wall,
                neighbour_builds=s["neighbour_builds"], efficiency=s["efficiency"], fed=s["fed"], lost=s["lost"],
                in_machine=s["in_machine"], max_overlap_ratio=s["max_overlap_ratio"],
                trace_wall_s=[w for w, _ in trace], trace_sim_s=[t for _, t in trace])


def plot(out, path, target_wall=60.0):
    """PNG: simulated time against wall time, one line per run, with the target and real time."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4.4), constrained_layout=True)
    top = max(max(r["wall_time"] for r in out["rows"]), target_wall) * 1.05
    for k, r in enumerate(out["rows"]):
        who = f"team of {r['team']}" if r["team"] > 1 else f"{r['threads']} thread" + ("s" if r["threads"] > 1 else "")
        ax.plot(r["trace_wall_s"], r["trace_sim_s"], "-", color=f"C{k}",
                label=f"{who}: {r['wall_time']:.1f} s, c = {r['efficiency']:.1f} %")
    d = out["duration"]
    ax.plot([0, target_wall], [0, d], ":", color="k", label=f"target: {d:g} s in {target_wall:g} s")
    ax.plot([0, min(d, top)], [0, min(d, top)], "--", color="0.6", label="real time")
    ax.set_xlim(0, top)
    ax.set_ylim(0, d * 1.05)
    ax.set_xlabel("wall time [s] (JIT excluded)")
    ax.set_ylabel("simulated time [s]")
    ax.set_title("paper's continuous scene (config/paper_continuous.yaml)")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m bench.paper_scene", description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=15.0)
    p.add_argument("--threads", type=int, nargs="+", default=[1],
                   help="numba thread counts to run (2 is several times slower here, see simulator.PARALLEL_MIN_PARTICLES)")
    p.add_argument("--team", type=int, nargs="*", default=[], help="thread-team sizes to run as well")
    p.add_argument("--json", default=str(ROOT / "bench" / "results" / "paper_scene.json"))
    p.add_argument("--png", default=None, help="plot (default: the JSON path with .png)")
    a = p.parse_args(argv)
    jit = warm_up()
    scene = Scene.from_file(ROOT / "config" / "paper_continuous.yaml")
    rows = []
    for th, tm in [(th, 1) for th in a.threads] + [(1, tm) for tm in a.team]:
        row = run_once(scene, a.duration, th, tm)
        rows.append(row)
        who = f"team {tm}" if tm > 1 else f"threads {th}"
        print(f"{who}: {row['sim_time']:.2f} s simulated in {row['wall_time']:.1f} s wall "
              f"(real-time factor {row['real_time_factor']:.3f}), {row['steps']} steps, "
              f"{row['particle_steps_per_s'] / 1e6:.2f} M particle-steps/s, c = {row['efficiency']:.1f} %, "
              f"fed {row['fed']}, lost {row['lost']}", flush=True)
    out = dict(benchmark="paper_scene", scene="config/paper_continuous.yaml", duration=a.duration, jit_time=jit,
               machine=dict(cpus=numba.config.NUMBA_NUM_THREADS, python=platform.python_version(),
                            numba=numba.__version__), rows=rows)
    Path(a.json).parent.mkdir(parents=True, exist_ok=True)
    Path(a.json).write_text(json.dumps(out, indent=1))
    png = a.png or str(Path(a.json).with_suffix(".png"))
    plot(out, png)
    print(f"JIT/cache load {jit:.1f} s; wrote {a.json} and {png}")


if __name__ == "__main__":
    main()
