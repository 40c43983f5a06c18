"""What a row costs when two threads work on the same arrays: why a team of two is not twice as fast.

    python -m bench.team_rows [--reps N] [--trials T] [--json PATH] [--png PATH]

Two OS threads run pass one and the pair pass (tsm_sim.integrate) on the box scene of bench.peer_liggghts
in free fall (3,375 spheres, t = 5 ms), each on half of the rows, ``--reps`` times in a row, with no
barrier between them; the figure is each thread's time per row (ns), from its own cycle counter. Four
cases, each from a fresh copy of the state, the median over ``--trials``:

* ``one thread``: one thread on the first half, the other idle (the cost of a row alone);
* ``two threads, one state``: the two halves of the same arrays, as the thread team runs them;
* ``two threads, two copies``: each half in its own copy of the state (the same work, no memory shared);
* ``two threads, rows apart``: the same arrays with the 300 rows on each side of the middle left out (no
  thread's rows within 300 rows of the other's).

Every case runs on a state with 256 inert rows after the last, so that the end of one array column is
not next to the start of the next (the thread team's state has no such rows).

Writes bench/results/team_rows.json and .png.
"""

import argparse
import json
import os
import statistics
import threading
from pathlib import Path

import numpy as np
from numba import njit

from bench.peer_liggghts import lattice, our_scene
from tsm_sim.bundles import Frame, Particles, new_work, unowned_particles, unowned_work
from tsm_sim.geometry import ST_LEFT
from tsm_sim.integrate import pair_rows, pass_one, row_constants, sort_for_build
from tsm_sim.kinematics import machine_at
from tsm_sim.lowlevel import cycles
from tsm_sim.neighbours import fill_list
from tsm_sim.simulator import Simulator, warm_up

ROOT = Path(__file__).resolve().parents[1]
GAP = 300  # rows left out on each side of the middle in "rows apart"
TAIL = 256  # inert rows after the last, so that no array's end meets the next column's start


@njit(nogil=True)
def _rows(reps, lo, hi, p, w, f, vessel, contact, solver, out, slot):
    p, w = unowned_particles(p), unowned_work(w)
    c0 = cycles()
    for _ in range(reps):
        pass_one(lo, hi, p, w, f, vessel, contact, solver)
        pair_rows(lo, hi, p, w, contact, solver)
    out[slot] = cycles() - c0


def _with_tail(p, k):
    def grow(a):
        shape = (a.shape[0] + k,) + a.shape[1:]
        out = np.zeros(shape, a.dtype, order="F")
        out[: a.shape[0]] = a
        if a.ndim == 2:
            out[a.shape[0] :] = 1e3 + np.arange(k)[:, None]  # far away from everything
        return out

    q = Particles(*(grow(a) for a in p))
    n = len(p.rad)
    q.st[n:] = ST_LEFT
    q.rad[n:] = p.rad[0]
    q.mass[n:] = q.imass[n:] = 1.0
    q.pid[n:] = -1
    return q


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m bench.team_rows", description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=60)
    ap.add_argument("--trials", type=int, default=5)
    ap.add_argument("--json", default=str(ROOT / "bench" / "results" / "team_rows.json"))
    ap.add_argument("--png", default=None)
    a = ap.parse_args(argv)
    warm_up()
    sim = Simulator(our_scene(lattice()))
    sim.advance(0.005)
    n = len(sim.state)
    base = _with_tail(sim.state.particles(), TAIL)
    rows = len(base.rad)
    w0 = new_work(rows, 64, 1 << 16)
    dims = np.ones(3, np.int64)
    mach, t = sim.motion.packed(), sim.t
    tsc = _tsc_hz()

    def prepared():
        f = Frame(np.empty(3), np.empty((3, 3)), np.empty(3), np.empty((3, 3)), np.empty(3))
        p, w = Particles(*(x.copy(order="K") for x in base)), type(w0)(*(x.copy() for x in w0))
        machine_at(mach, t, f.r, f.A, f.rd, f.Ad, f.wl)
        w.ref[:] = p.pos.T
        sort_for_build(p, w, rows, sim.solver, dims)
        row_constants(p, w, rows, sim.contact)
        fill_list(p, w, rows, dims, sim.solver.skin)
        pass_one(0, rows, p, w, f, sim.vessel, sim.contact, sim.solver)
        return p, w, f

    out = np.zeros(2, np.int64)

    def run(jobs):
        threads = [
            threading.Thread(target=_rows, args=(a.reps, lo, hi, p, w, f, sim.vessel, sim.contact, sim.solver, out, k))
            for k, (lo, hi, p, w, f) in enumerate(jobs)
        ]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
        return [out[k] / tsc / a.reps / (hi - lo) * 1e9 for k, (lo, hi, *_) in enumerate(jobs)]

    h = n // 2
    cases = {
        "one thread": lambda s, c: [(0, h) + s],
        "two threads, one state": lambda s, c: [(0, h) + s, (h, n) + s],
        "two threads, two copies": lambda s, c: [(0, h) + s, (h, n) + c],
        "two threads, rows apart": lambda s, c: [(0, h - GAP) + s, (h + GAP, n) + s],
    }
    run(cases["one thread"](prepared(), None))  # compile
    got = {name: [] for name in cases}
    for _ in range(a.trials):
        for name, jobs in cases.items():
            got[name].append(run(jobs(prepared(), prepared())))
    res = {name: [statistics.median(t[k] for t in v) for k in range(len(v[0]))] for name, v in got.items()}
    print(f"{n} particles in free fall, pass one and the pair pass, {a.reps} calls, median of {a.trials}:")
    for name, v in res.items():
        print(f"  {name:26s} " + "  ".join(f"thread {k}: {x:5.1f} ns per row" for k, x in enumerate(v)))
    data = dict(
        benchmark="team_rows",
        particles=n,
        reps=a.reps,
        trials=a.trials,
        gap_rows=GAP,
        tail_rows=TAIL,
        load=os.getloadavg()[0],
        ns_per_row=res,
    )
    Path(a.json).parent.mkdir(parents=True, exist_ok=True)
    Path(a.json).write_text(json.dumps(data, indent=1))
    png = a.png or str(Path(a.json).with_suffix(".png"))
    _plot(res, png)
    print(f"wrote {a.json} and {png}")


def _tsc_hz():
    """The cycle counter's rate [Hz], against the wall clock over 0.2 s."""
    import time

    c0, t0 = _read(), time.perf_counter()
    time.sleep(0.2)
    return (_read() - c0) / (time.perf_counter() - t0)


@njit
def _read():
    return cycles()


def _plot(res, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 3.6), constrained_layout=True)
    labels, values = [], []
    for name, v in res.items():
        for k, x in enumerate(v):
            labels.append(f"{name}: thread {k}")
            values.append(x)
    ax.barh(labels[::-1], values[::-1], color="tab:blue")
    ax.set(xlabel="ns per row (pass one + pair pass)", title="a row's cost when two threads share the arrays")
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
