"""A step's row kernels, and whole steps, against another checkout's, in one process, alternated.

    python -m bench.kernels_ab --baseline DIR [--scene paper|box] [--at S] [--state NPZ] [--rounds R]
                               [--calls K] [--steps N] [--team T] [--json PATH] [--png PATH]

On a shared machine the speed of a core drifts by up to 1.7x from one second to the next, and by core,
so two processes run one after the other compare the machine as much as the code. This benchmark loads
the kernels of the checkout ``--baseline DIR`` (e.g. ``git worktree add DIR <commit>``) beside this
checkout's in the same process (each side's ``tsm_sim`` copied into a temporary package of its own, and
compiled there, so that neither side is favoured: a baseline of the same commit times 0.99-1.03x), and
times pass one, the machine contacts alone and the pair pass of both on the same state, ``--calls``
calls at a time from a fresh copy of the state, the two alternated ``--rounds`` times in turn; the best
slice of each is kept (ns per particle per call, one thread). Then whole steps: each checkout's own
Simulator, on one thread and on a team of ``--team`` threads, steps ``--steps`` steps (one kernel call,
Simulator.step_chunk) from the same state, the two alternated ``--rounds`` times, which side's engine is
built first alternating too (ns per particle-step, best call). It also says whether each kernel and each
run of the two gives the same bits.

The state: the default scene run to ``--at`` simulated seconds (10 by default), a state saved as the
arrays of tsm_sim.state.ParticleState (``--state NPZ``, with its time ``t``), or with ``--scene box``
the settling box of bench.peer_liggghts at ``--at`` (0.1 s by default: the columns have landed). Writes
bench/results/kernels_ab.json and .png (the PNG: both checkouts' ns per particle per kernel).
"""

import argparse
import dataclasses
import importlib
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench import commit_of
from tsm_sim import integrate
from tsm_sim import scene as this_scene
from tsm_sim.bundles import Frame, new_work
from tsm_sim.kinematics import machine_at
from tsm_sim.simulator import Simulator, warm_up
from tsm_sim.state import ParticleState

ROOT = Path(__file__).resolve().parents[1]
KERNELS = ("pass one", "machine contacts", "pair pass")
STEPS = ("steps, one thread", "steps, the team")
AT_MAX = {"paper": 120.0, "box": 1.0}  # the longest run to the state, simulated seconds (minutes of wall time)


def load_checkout(checkout, name, where):
    """A checkout's integrate, neighbours, simulator and scene modules, from a copy of DIR/tsm_sim named
    ``name`` (a fresh package: its kernels compile on each run, about half a minute). Both sides of the
    comparison are loaded so, this checkout's too: a side loaded from the numba cache and a side compiled
    in the process, or a side whose engine was built first, timed 1.03-1.16x apart with the same code."""
    src = Path(checkout) / "tsm_sim"
    shutil.copytree(src, Path(where) / name, ignore=shutil.ignore_patterns("__pycache__"))
    if str(where) not in sys.path:
        sys.path.insert(0, str(where))
    return [importlib.import_module(f"{name}.{m}") for m in ("integrate", "neighbours", "simulator", "scene")]


def _scene(scene_module, a):
    """The benchmark's scene as ``scene_module`` (this checkout's tsm_sim.scene or the baseline's) builds it."""
    if a.scene == "box":
        from bench.peer_liggghts import box_flat, lattice

        return scene_module.Scene.from_dict(box_flat(lattice()))
    return scene_module.Scene.defaults()


def _state(a):
    sim = Simulator(_scene(this_scene, a))
    if a.scene == "box":
        sim.advance(0.1 if a.at is None else a.at)
        return sim
    if a.state:
        z = np.load(a.state)
        arrays = {k: (np.asfortranarray(z[k]) if z[k].ndim == 2 else z[k].copy()) for k in z.files if k != "t"}
        sim.feeder = None
        sim.state = ParticleState(**arrays)
        sim.t = float(z["t"])
    else:
        sim.advance(10.0 if a.at is None else a.at)
    return sim


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m bench.kernels_ab", description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", required=True, help="a checkout of another version of this project")
    ap.add_argument("--scene", choices=("paper", "box"), default="paper")
    ap.add_argument("--at", type=float, default=None, help="simulated seconds (paper: 10; box: 0.1)")
    ap.add_argument("--state", default=None, help="a saved state (.npz of ParticleState's arrays and t)")
    ap.add_argument("--rounds", type=int, default=16)
    ap.add_argument("--calls", type=int, default=30)
    ap.add_argument("--steps", type=int, default=200, help="steps of each timed call of the whole-step runs")
    ap.add_argument("--team", type=int, default=2, help="the team's threads in the whole-step runs")
    ap.add_argument("--json", default=str(ROOT / "bench" / "results" / "kernels_ab.json"))
    ap.add_argument("--png", default=None)
    a = ap.parse_args(argv)
    for key in ("rounds", "calls", "steps"):
        if not 1 <= getattr(a, key) <= 10_000:
            ap.error(f"--{key} {getattr(a, key)}: allowed 1 to 10000")
    if not 2 <= a.team <= 64:
        ap.error(f"--team {a.team}: allowed 2 to 64")
    if not (Path(a.baseline) / "tsm_sim" / "integrate.py").exists():
        ap.error(f"--baseline {a.baseline}: no tsm_sim/integrate.py there (allowed: a checkout of this project)")
    if a.state and a.scene == "box":
        ap.error("--state: a saved state of the default scene (allowed with --scene paper only)")
    if a.state and not Path(a.state).is_file():
        ap.error(f"--state {a.state}: no such file (allowed: an .npz of ParticleState's arrays and t)")
    top = AT_MAX[a.scene]
    if a.at is not None and not 0.0 <= a.at <= top:
        ap.error(f"--at {a.at}: allowed 0 to {top:g} simulated seconds for --scene {a.scene}")
    tmp = tempfile.mkdtemp(prefix="kernels_ab_")
    try:
        sides = {
            "this": load_checkout(ROOT, "tsm_this", tmp),
            "baseline": load_checkout(a.baseline, "tsm_baseline", tmp),
        }
        warm_up()
        for _, _, side_sim, _ in sides.values():
            side_sim.warm_up()
        sim = _state(a)
        res = _compare(sim, {name: (m[0], m[1]) for name, m in sides.items()}, a)
        makers = {name: (lambda m=m: m[2].Simulator(_scene(m[3], a))) for name, m in sides.items()}
        _compare_steps(sim, makers, a, res)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    res.update(
        benchmark="kernels_ab",
        scene=a.scene,
        at_s=sim.t,
        baseline=str(a.baseline),
        commit=commit_of(ROOT),
        baseline_commit=commit_of(Path(a.baseline)),
        rounds=a.rounds,
        calls=a.calls,
        load=os.getloadavg()[0],
    )
    print(f"{res['particles']} particles, {a.scene} at t = {sim.t:g} s; best of {a.rounds} alternated slices:")
    for k in KERNELS + STEPS:
        t, b = res["ns_per_particle"]["this"][k], res["ns_per_particle"]["baseline"][k]
        same = "the same bits" if res["same_bits"][k] else "other bits"
        print(f"  {k:18s} this {t:6.2f} ns  baseline {b:6.2f} ns  ({b / t:.2f}x; {same})")
    Path(a.json).parent.mkdir(parents=True, exist_ok=True)
    Path(a.json).write_text(json.dumps(res, indent=1))
    png = a.png or str(Path(a.json).with_suffix(".png"))
    _plot(res, png)
    print(f"wrote {a.json} and {png}")


def _compare(sim, mods, a):
    base = sim.state.particles()
    n = len(base.rad)
    w0 = new_work(n, 64, 1 << 16)
    dims = np.ones(3, np.int64)
    f = Frame(np.empty(3), np.empty((3, 3)), np.empty(3), np.empty((3, 3)), np.empty(3))
    machine_at(sim.motion.packed(), sim.t, f.r, f.A, f.rd, f.Ad, f.wl)
    still = bool(integrate.frame_is_still(f))
    solver, contact, vessel = sim.solver, sim.contact, sim.vessel

    def prepared(mod):
        kin, nb = mod
        p, w = type(base)(*(x.copy(order="K") for x in base)), type(w0)(*(x.copy() for x in w0))
        w.ref[:] = p.pos.T
        kin.sort_for_build(p, w, n, solver, dims)
        kin.row_constants(p, w, n, contact)
        kin.fill_rows(0, n, p, w, dims, solver.skin)
        if hasattr(nb, "pack_rows"):
            nb.pack_rows(n, w)
        kin.pass_one(0, n, p, w, f, vessel, contact, solver)
        return p, w

    def calls(kin):
        return {
            "pass one": lambda p, w: kin.pass_one(0, n, p, w, f, vessel, contact, solver),
            "machine contacts": lambda p, w: kin.machine_rows(0, n, p, w, still, vessel, contact),
            "pair pass": lambda p, w: kin.pair_rows(0, n, p, w, contact, solver),
        }

    fns = {name: calls(mod[0]) for name, mod in mods.items()}
    same = {}
    for k in KERNELS:
        out = []
        for name, mod in mods.items():
            p, w = prepared(mod)
            fns[name][k](p, w)
            out.append(b"".join(np.ascontiguousarray(x).tobytes() for x in p) + w.fl.tobytes() + w.ovl.tobytes())
        same[k] = out[0] == out[1]
    best = {name: dict.fromkeys(KERNELS, float("inf")) for name in mods}
    names = list(mods)
    for r in range(a.rounds):
        for k in KERNELS:
            for name in names if r % 2 == 0 else names[::-1]:
                p, w = prepared(mods[name])
                t0 = time.perf_counter()
                for _ in range(a.calls):
                    fns[name][k](p, w)
                best[name][k] = min(best[name][k], (time.perf_counter() - t0) / a.calls / n * 1e9)
    ns = {m: {k: round(v, 3) for k, v in b.items()} for m, b in best.items()}
    return dict(particles=n, ns_per_particle=ns, same_bits=same)


def _compare_steps(sim, makers, a, res):
    """Whole steps of each checkout's Simulator from sim's state, one thread and the team, alternated."""
    arrays = {f.name: getattr(sim.state, f.name) for f in dataclasses.fields(sim.state)}
    n = len(sim.state)
    for label, threads in zip(STEPS, (1, a.team)):
        sims = {}
        order = list(makers) if threads == 1 else list(makers)[::-1]  # which engine is built first alternates
        for name in order:
            s = makers[name]()
            s.feeder = None  # pure stepping: no insertions during the timed calls
            s.engine.threads = threads
            sims[name] = s
        best = dict.fromkeys(sims, float("inf"))
        bits = {}
        names = list(makers)
        for r in range(a.rounds + 1):  # the first round warms each engine (its team started) and is not timed
            for name in names if r % 2 == 0 else names[::-1]:
                s = sims[name]
                s.state = type(s.state)(**{k: v.copy(order="K") for k, v in arrays.items()})
                s.t = sim.t
                for key in ("pid_radius", "pid_cls", "pid_t0"):  # the fed particles (the events name them)
                    setattr(s, key, list(getattr(sim, key)))
                t0 = time.perf_counter()
                done = s.step_chunk(a.steps)
                if r > 0:
                    best[name] = min(best[name], (time.perf_counter() - t0) / done / n * 1e9)
                st = s.state
                bits[name] = b"".join(np.ascontiguousarray(x).tobytes() for x in (st.pos, st.vel, st.omg, st.frc))
        for name in names:
            res["ns_per_particle"][name][label] = round(best[name], 3)
        res["same_bits"][label] = bits["this"] == bits["baseline"]


def _plot(res, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.4), constrained_layout=True)
    rows = KERNELS + STEPS
    y = np.arange(len(rows))
    sides = ((-0.2, "this", res["commit"], "tab:blue"), (0.2, "baseline", res["baseline_commit"], "tab:gray"))
    for off, name, commit, color in sides:
        v = [res["ns_per_particle"][name][k] for k in rows]
        ax.barh(y + off, v, height=0.38, color=color, label=f"{name} ({commit or 'not a git checkout'})")
        for yy, x in zip(y + off, v):
            ax.text(x, yy, f" {x:.1f}", va="center", fontsize=8)
    ax.set_yticks(y, rows)
    ax.invert_yaxis()
    ax.set(
        xlabel="ns per particle per call, or per particle-step (best of the alternated slices)",
        title=f"{res['scene']} at t = {res['at_s']:.3g} s, {res['particles']:,} particles: one process, alternated",
    )
    ax.legend(fontsize=8, loc="lower right")
    ax.grid(axis="x", alpha=0.3)
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
