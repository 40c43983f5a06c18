"""Throughput and peak memory against particle count: the settling box of bench.peer_liggghts, scaled.

    python -m bench.throughput [--json PATH] [--png PATH] [--n 1000 3500 ...] [--team T] [--steps S]

For each N the spheres (r = 10 mm, same contact law, dt = 2e-5 s) start on the simple cubic lattice of
spacing 22 mm, 15 layers high as in the peer scene, with a square footprint of ceil(sqrt(N / 15)) points
per side (the top layer partly filled) and the box footprint scaled to it, so the bed height stays the
same. Each N runs in a fresh subprocess, so ``peak_rss_mb`` (getrusage ru_maxrss) is that N's own peak,
JIT/cache load included. The child first lets the lattice fall for --settle seconds (the bottom layers
reach the floor and the columns start to compress; not timed), then times --steps steps of
``Simulator.advance`` in 5 blocks; ``particle_steps_per_s`` is the median block's rate (a block that
another job on the machine slowed down does not count), the blocks and the per-CPU-second rate come
beside it. ``--team T`` runs every N on a thread team of T (tsm_sim.team; default 1, one thread); the
load average is recorded with each row.
"""

import argparse
import json
import math
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SIZES = [1000, 3500, 10000, 30000, 100000]
LAYERS = 15
BLOCKS = 5  # the timed steps run in blocks; the rate is the median block's (robust to a busy moment)


def box_for(n, layers=LAYERS):
    """(lattice shape, box size [m]) for n spheres: square footprint, ``layers`` high."""
    from bench.peer_liggghts import BOX, OFFSET, SPACING

    side = math.ceil(math.sqrt(n / layers))
    nz = math.ceil(n / (side * side))
    length = SPACING * side + (BOX[0] - SPACING * 15)  # the peer box's 10 mm margin beyond the lattice
    assert OFFSET < SPACING
    return (side, side, nz), (length, length, BOX[2])


def run_child(n, settle, steps, team=1):
    """Measure one N in this process; returns the row (prints nothing else)."""

    from bench.peer_liggghts import DT, lattice, our_scene
    from tsm_sim.simulator import Simulator, warm_up

    jit = warm_up()
    shape, box = box_for(n)
    pos = lattice(shape, count=n)
    t0 = time.perf_counter()
    scene = our_scene(pos, box=box)
    sim = Simulator(scene)
    setup = time.perf_counter() - t0
    sim.engine.threads = team
    sim.advance(settle)
    ps0, st0 = sim.particle_steps, sim.steps
    load = os.getloadavg()[0]
    blocks = []
    c0 = time.process_time()
    for _ in range(BLOCKS):
        p0 = sim.particle_steps
        t0 = time.perf_counter()
        sim.advance(steps / BLOCKS * DT)
        blocks.append((sim.particle_steps - p0) / (time.perf_counter() - t0))
    cpu = time.process_time() - c0
    done = sim.steps - st0
    s = sim.state
    rate = statistics.median(blocks)
    return dict(
        n=len(s),
        team=team,
        lattice=list(shape),
        box_m=list(box),
        steps=done,
        cpu_s=cpu,
        particle_steps_per_s=rate,
        particle_steps_per_s_blocks=blocks,
        particle_steps_per_cpu_s=(sim.particle_steps - ps0) / cpu,
        ns_per_particle_step=1e9 / rate,
        peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        neighbour_builds=sim.rebuilds,
        lost=sim.counter.lost,
        bed_top_m=float((s.pos[:, 2] + s.rad).max()),
        load_before=load,
        load_after=os.getloadavg()[0],
        setup_s=setup,
        jit_s=jit,
        team_threads=sim.engine.threads,
    )


def plot(rows, path):
    """PNG: particle-steps/s and peak RSS against N."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = [r["n"] for r in rows]
    fig, ax = plt.subplots(figsize=(6.5, 4.4), constrained_layout=True)
    ax.plot(n, [r["particle_steps_per_s"] / 1e6 for r in rows], "o-", color="C0", label="throughput")
    ax.set_xscale("log")
    ax.set_xlabel("particles N")
    ax.set_ylabel("M particle-steps / s", color="C0")
    ax.set_ylim(bottom=0)
    ax2 = ax.twinx()
    ax2.plot(n, [r["peak_rss_mb"] for r in rows], "s--", color="C3", label="peak RSS")
    ax2.set_ylabel("peak RSS [MB]", color="C3")
    ax2.set_ylim(bottom=0)
    tm = rows[0].get("team", 1)
    who = f"a team of {tm} threads" if tm > 1 else "one thread"
    ax.set_title(f"settling box, dt = 2e-5 s, {who}")
    ax.grid(alpha=0.3)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m bench.throughput", description=__doc__.splitlines()[0])
    p.add_argument("--json", default=str(ROOT / "bench" / "results" / "throughput.json"))
    p.add_argument("--png", default=None, help="plot path (default: the JSON path with .png)")
    p.add_argument("--n", type=int, nargs="+", default=SIZES)
    p.add_argument("--team", type=int, default=1, help="thread-team size (tsm_sim.team); 1: no team")
    p.add_argument("--settle", type=float, default=0.05, help="untimed settling before the timed steps [s]")
    p.add_argument("--steps", type=int, default=500, help="timed steps per N")
    p.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.child is not None:
        print(json.dumps(run_child(a.child, a.settle, a.steps, a.team)))
        return
    rows = []
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT)] + [v for v in [os.environ.get("PYTHONPATH")] if v]))
    for n in a.n:
        cmd = [
            sys.executable,
            "-m",
            "bench.throughput",
            "--child",
            str(n),
            "--team",
            str(a.team),
            "--settle",
            str(a.settle),
            "--steps",
            str(a.steps),
        ]
        out = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=1800)
        if out.returncode != 0:
            raise RuntimeError(f"N = {n} failed: {out.stderr[-3000:]}")
        row = json.loads(out.stdout.strip().splitlines()[-1])
        rows.append(row)
        print(
            f"N = {row['n']:7d}: {row['particle_steps_per_s'] / 1e6:6.2f} M particle-steps/s "
            f"({row['ns_per_particle_step']:.1f} ns), peak RSS {row['peak_rss_mb']:.0f} MB, "
            f"{row['neighbour_builds']} builds, load {row['load_before']:.2f}",
            flush=True,
        )
    by_n = {r["n"]: r for r in rows}
    ratio = (
        by_n[100000]["particle_steps_per_s"] / by_n[3500]["particle_steps_per_s"]
        if 100000 in by_n and 3500 in by_n
        else None
    )
    out = dict(
        benchmark="throughput",
        scene="settling box (bench.peer_liggghts law), 15 layers, footprint scaled",
        dt=2e-5,
        settle_s=a.settle,
        steps=a.steps,
        team=a.team,
        rows=rows,
        ratio_100k_to_3500=ratio,
        load_avg_end=list(os.getloadavg()),
        machine=dict(cpus=os.cpu_count(), python=platform.python_version()),
    )
    Path(a.json).parent.mkdir(parents=True, exist_ok=True)
    Path(a.json).write_text(json.dumps(out, indent=1))
    png = a.png or str(Path(a.json).with_suffix(".png"))
    plot(rows, png)
    if ratio is not None:
        print(
            f"throughput at 100,000 / at 3,500: {ratio:.2f}; peak RSS at 100,000: {by_n[100000]['peak_rss_mb']:.0f} MB"
        )
    print(f"wrote {a.json} and {png}")


if __name__ == "__main__":
    main()
