"""Where a step of the paper scene spends its time: the engine's phases timed one by one.

    python -m bench.phases [--scene paper|box] [--at S] [--reps N] [--json PATH] [--png PATH]

Runs the default scene to ``--at`` simulated seconds (10 by default: about 1,300 particles in the
machine), or with ``--scene box`` the settling box of bench.peer_liggghts (3,375 spheres; ``--at``
0.08 s by default, when the columns have landed and compress). Then times each phase of a step
(tsm_sim.integrate) on that state, one thread, ``--reps`` calls each after a warm call:

* pass one (kick, drift, the machine contacts in the vessel frame), and each of its four loops alone:
  kick and drift, to the vessel frame, the machine contacts, back to K_g;
* the pair pass (the half list, each pair once, the closing kick);
* a neighbour-list build (the spatial sort with the rows' constants, and the half-list fill and pack);
* the frame evaluation (Eq. 6-7).

Each call starts from the same copy of the state. Reports nanoseconds per particle per call and the
share of a step with the measured build frequency; writes bench/results/phases.json and .png
(phases_box.json and .png for the box).
"""

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from numba import njit

from tsm_sim.bundles import Frame, new_work
from tsm_sim.integrate import (
    frame_is_still,
    kick_drift,
    machine_rows,
    pair_rows,
    pass_one,
    row_constants,
    sort_for_build,
    to_vessel_rows,
    to_world_rows,
)
from tsm_sim.kinematics import machine_at
from tsm_sim.neighbours import fill_list, fill_rows, pack_rows
from tsm_sim.scene import Scene
from tsm_sim.simulator import Simulator, warm_up

ROOT = Path(__file__).resolve().parents[1]


def _copy(p):
    return type(p)(*(a.copy(order="K") for a in p))  # the kernels' layout (column-major (N, 3))


@njit(cache=True)
def _rep_frame(reps, mach, t, f):
    for k in range(reps):
        machine_at(mach, t + 1e-9 * k, f.r, f.A, f.rd, f.Ad, f.wl)


@njit(cache=True)
def _rep_pass_one(reps, n, p, w, f, vessel, contact, solver):
    for _ in range(reps):
        pass_one(0, n, p, w, f, vessel, contact, solver)


@njit(cache=True)
def _rep_kick(reps, n, p, w, contact, solver):
    for _ in range(reps):
        kick_drift(0, n, p, w, solver, contact.rot)


@njit(cache=True)
def _rep_to_vessel(reps, n, p, w, f):
    for _ in range(reps):
        to_vessel_rows(0, n, p, w, f)


@njit(cache=True)
def _rep_machine(reps, n, p, w, f, vessel, contact):
    still = frame_is_still(f)
    for _ in range(reps):
        machine_rows(0, n, p, w, still, vessel, contact)


@njit(cache=True)
def _rep_to_world(reps, n, p, w, f):
    for _ in range(reps):
        to_world_rows(0, n, p, w, f)


@njit(cache=True)
def _rep_pairs(reps, n, p, w, contact, solver):
    for _ in range(reps):
        pair_rows(0, n, p, w, contact, solver)


@njit(cache=True)
def _rep_sort(reps, n, p, w, contact, solver, dims):
    for _ in range(reps):
        sort_for_build(p, w, n, solver, dims)
        row_constants(p, w, n, contact)


@njit(cache=True)
def _rep_fill(reps, n, p, w, dims, skin):
    for _ in range(reps):
        fill_rows(0, n, p, w, dims, skin)
        pack_rows(n, w)


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m bench.phases", description=__doc__.splitlines()[0])
    ap.add_argument("--scene", choices=("paper", "box"), default="paper")
    ap.add_argument("--at", type=float, default=None, help="simulated seconds (paper: 10; box: 0.08)")
    ap.add_argument("--reps", type=int, default=200)
    ap.add_argument("--json", default=None, help="default bench/results/phases.json (box: phases_box.json)")
    ap.add_argument("--png", default=None, help="the bar chart (default: the JSON path with .png)")
    a = ap.parse_args(argv)
    warm_up()
    if a.scene == "box":
        from bench.peer_liggghts import lattice, our_scene

        scene, at, span = our_scene(lattice()), 0.08 if a.at is None else a.at, 0.01
    else:
        scene, at, span = Scene.defaults(), 10.0 if a.at is None else a.at, 0.5
    a.at = at
    a.json = a.json or str(ROOT / "bench" / "results" / ("phases_box.json" if a.scene == "box" else "phases.json"))
    sim = Simulator(scene)
    sim.advance(at)
    steps0, builds0 = sim.steps, sim.rebuilds
    sim.advance(span)  # the build frequency at this state
    per_build = (sim.steps - steps0) / max(sim.rebuilds - builds0, 1)
    base = sim.state.particles()
    n = len(base.rad)
    w0 = new_work(n, 64, 1 << 16)
    f = Frame(np.empty(3), np.empty((3, 3)), np.empty(3), np.empty((3, 3)), np.empty(3))
    dims = np.ones(3, np.int64)
    mach = sim.motion.packed()
    t = sim.t

    def prepared():
        p, w = _copy(base), type(w0)(*(x.copy() for x in w0))
        machine_at(mach, t, f.r, f.A, f.rd, f.Ad, f.wl)
        w.ref[:] = p.pos.T
        sort_for_build(p, w, n, sim.solver, dims)
        row_constants(p, w, n, sim.contact)
        fill_list(p, w, n, dims, sim.solver.skin)
        pass_one(0, n, p, w, f, sim.vessel, sim.contact, sim.solver)
        return p, w

    k = a.reps
    phases = {
        "frame (Eq. 6-7)": lambda p, w: _rep_frame(k, mach, t, f),
        "pass one (kick, drift, machine contacts)": lambda p, w: _rep_pass_one(
            k, n, p, w, f, sim.vessel, sim.contact, sim.solver
        ),
        "  kick and drift (SIMD)": lambda p, w: _rep_kick(k, n, p, w, sim.contact, sim.solver),
        "  to the vessel frame (SIMD)": lambda p, w: _rep_to_vessel(k, n, p, w, f),
        "  machine contacts (row by row)": lambda p, w: _rep_machine(k, n, p, w, f, sim.vessel, sim.contact),
        "  back to K_g (SIMD)": lambda p, w: _rep_to_world(k, n, p, w, f),
        "pair pass (half list, closing kick)": lambda p, w: _rep_pairs(k, n, p, w, sim.contact, sim.solver),
        "build: spatial sort": lambda p, w: _rep_sort(k, n, p, w, sim.contact, sim.solver, dims),
        "build: half-list fill and pack": lambda p, w: _rep_fill(k, n, p, w, dims, sim.solver.skin),
    }
    rows = {}
    for name, fn in phases.items():
        fn(*prepared())  # compile or load
        best = []
        for _ in range(3):
            p, w = prepared()
            t0 = time.perf_counter()
            fn(p, w)
            best.append((time.perf_counter() - t0) / k)
        rows[name] = min(best)
    step = (
        rows["frame (Eq. 6-7)"]
        + rows["pass one (kick, drift, machine contacts)"]
        + rows["pair pass (half list, closing kick)"]
        + (rows["build: spatial sort"] + rows["build: half-list fill and pack"]) / per_build
    )
    out = dict(
        benchmark="phases",
        scene=a.scene,
        at_s=a.at,
        particles=n,
        steps_per_build=per_build,
        load=os.getloadavg()[0],
        seconds_per_call=rows,
        step_s=step,
        share={k: (v / per_build if k.startswith("build") else v) / step for k, v in rows.items()},
        note="the rows indented by two spaces are the loops of pass one, each timed alone (not in the step)",
    )
    print(
        f"{n} particles at t = {a.at:g} s, a build every {per_build:.1f} steps; one thread, {a.reps} calls in a "
        f"row, best of 3:"
    )
    for k, v in rows.items():
        amort = v / per_build if k.startswith("build") else v
        print(f"  {k:42s} {v * 1e6:8.1f} us  {v / n * 1e9:7.1f} ns/particle  {100 * amort / step:5.1f} % of a step")
    print(f"  a step: {step * 1e6:.1f} us = {step / n * 1e9:.1f} ns per particle")
    Path(a.json).parent.mkdir(parents=True, exist_ok=True)
    Path(a.json).write_text(json.dumps(out, indent=1))
    png = a.png or str(Path(a.json).with_suffix(".png"))
    _plot(rows, n, a.at, png, "box scene" if a.scene == "box" else "paper scene")
    print(f"wrote {a.json} and {png}")


def _plot(rows, n, at, path, scene):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(rows)[::-1]
    ns = [rows[k] / n * 1e9 for k in names]
    fig, ax = plt.subplots(figsize=(8, 4.2), constrained_layout=True)
    colors = ["tab:blue" if k.startswith("  ") else "tab:gray" for k in names]
    ax.barh([k.strip() for k in names], ns, color=colors)
    for y, v in enumerate(ns):
        ax.text(v, y, f" {v:.1f}", va="center", fontsize=8)
    ax.set(
        xlabel="ns per particle per call (one thread)",
        title=f"a step's phases, {scene} at t = {at:g} s ({n:,} particles)",
    )
    ax.grid(axis="x", alpha=0.3)
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
