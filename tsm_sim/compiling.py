"""Compiling the kernels on an empty numba cache with two of the machine's cores.

numba compiles a kernel and every kernel it calls in one Python thread. The one-thread engine's time loop
(integrate.run_chunk) calls about ten kernels, and pass one (integrate.pass_one, which inlines the machine
contacts) alone costs about half of the compile. On an empty cache :func:`compile_kernels` therefore has a
second process compile pass one into the cache while this one compiles the machine contacts that pass one
calls (the second process finds them in the cache) and the other kernels that run_chunk calls; run_chunk,
compiled last, then loads pass one from the cache. Both processes compile for the same argument types
(:func:`kernel_signatures`), so each kernel is compiled once, in one of them, and gives the bits a
single process's compile gives (run_chunk calls the pass one it loaded instead of inlining it; one call per
step, which costs nothing measurable: docs/performance.md).

A warm cache (every kernel loaded), one usable core, or TSM_PARALLEL_COMPILE=0 compile in this process
only, as numba does by itself.
"""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
from numba import typeof

from . import feed, forces, integrate
from .bundles import Frame
from .kinematics import machine_at

# the machine contacts that pass one calls (forces: not inlined); compiled here first, the second process
# then finds them in the cache
CALLED_BY_PASS_ONE = ("surface_contact", "_geometric_deck", "_lid", "_outlet_edges", "reduced_hole_passes")
# what this process compiles while the second one compiles pass one: those, then the kernels run_chunk calls
LEAF_KERNELS = (
    ("_finish",)
    + CALLED_BY_PASS_ONE
    + (
        "machine_at",
        "sort_for_build",
        "row_constants",
        "fill_rows",
        "pair_rows",
        "shift_rows",
        "collect_events",
    )
)
# kernels a run calls outside the time loop: the feed's fit test (compiled here too while the second
# process compiles pass one, and by warm_up in any case, so a run's first insertion does not stop to compile)
OUTSIDE_LOOP = ("first_fit",)
ASIDE = "pass_one"  # the kernel the second process compiles
PROBE = "_finish"  # a small kernel that only run_chunk calls: tells a warm cache from a cold one
ASIDE_TIMEOUT_S = 600.0


def kernel_signatures(args):
    """The argument types of run_chunk and of each kernel it calls, by name, for a call
    run_chunk(nsteps, t0, p, mach, vessel, contact, solver, ev, counters, w) with these ``args``:
    the types run_chunk's own calls give them (an int64 row count and first row, a float64 time, the Frame
    it makes of C-contiguous arrays)."""
    nsteps, t0, p, mach, vessel, contact, solver, ev, counters, w = args
    i64, f64 = typeof(np.int64(0)), typeof(0.0)
    P, W = typeof(p), typeof(w)
    frame = Frame(np.empty(3), np.empty((3, 3)), np.empty(3), np.empty((3, 3)), np.empty(3))
    dims = typeof(np.ones(3, np.int64))
    v1, v2 = typeof(frame.r), typeof(frame.A)
    V, C, S = typeof(vessel), typeof(contact), typeof(solver)
    t3 = typeof((0.0, 0.0, 0.0))  # a position, velocity or spin in the machine contacts
    return {
        "surface_contact": (t3, f64, f64, f64, t3, t3, C),
        "_geometric_deck": (t3, t3, t3, f64, f64, i64, i64, V, C),
        "_lid": (t3, t3, t3, f64, f64, f64, V, C),
        "_outlet_edges": (t3, t3, t3, f64, f64, f64, i64, f64, V, C),
        "reduced_hole_passes": (f64, f64, f64, typeof(vessel.geo), i64),
        "run_chunk": tuple(typeof(a) for a in args),
        "machine_at": (typeof(mach), f64, v1, v2, v1, v2, v1),
        "sort_for_build": (P, W, i64, S, dims),
        "row_constants": (P, W, i64, C),
        "fill_rows": (i64, i64, P, W, dims, typeof(float(solver.skin))),
        "pair_rows": (i64, i64, P, W, C, S),
        "shift_rows": (i64, i64, P, W),
        "collect_events": (i64, f64, P, W, typeof(ev)),
        "_finish": (i64, P, W, typeof(counters), i64),
        "pass_one": (i64, i64, P, W, typeof(frame), V, C, S),
        # centres (3, N), radii, states, radius, uniforms (INSERT_TRIES, 2), lifts, spread, nozzle height
        "first_fit": (typeof(np.zeros((3, 2))), f64[::1], i64[::1], f64, typeof(np.zeros((2, 2))), f64[::1], f64, f64),
    }


def kernel(name):
    """The dispatcher of a kernel named in kernel_signatures."""
    if name == "machine_at":
        return machine_at
    if name in OUTSIDE_LOOP:
        return getattr(feed, name)
    return getattr(forces if name in CALLED_BY_PASS_ONE else integrate, name)


def _cores():
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def parallel_wanted():
    """True when a second compiling process may help: two usable cores, and TSM_PARALLEL_COMPILE is not 0."""
    return os.environ.get("TSM_PARALLEL_COMPILE", "1") != "0" and _cores() >= 2


def _loaded_from_cache(name, sig):
    """Compile (or load) kernel ``name`` for ``sig``; True when numba loaded it from its cache."""
    k = kernel(name)
    hits = sum(k.stats.cache_hits.values())
    k.compile(sig)
    return sum(k.stats.cache_hits.values()) > hits


def _start_aside():
    """The second process: it builds the warm-up scene itself and compiles pass one into the cache."""
    root = str(Path(__file__).resolve().parents[1])
    env = dict(os.environ, TSM_PARALLEL_COMPILE="0")
    env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH", "")) if p)
    code = "from tsm_sim.simulator import compile_aside; compile_aside()"
    return subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def compile_kernels(args, parallel=None):
    """Compile (or load) the one-thread engine's kernels for a run_chunk call with ``args``; returns
    whether a second process compiled pass one (see the module docstring). Nothing runs: the kernels are
    only compiled, and the caller's first call then finds them ready."""
    sigs = kernel_signatures(args)
    if parallel is None:
        parallel = parallel_wanted()
    if not parallel or tuple(sigs["run_chunk"]) in kernel("run_chunk").overloads:
        return False
    # a small kernel that only run_chunk calls: loaded from the cache means the cache is warm (it is
    # keyed on all the kernels' sources: tsm_sim._numba_cache_dir), and no process is worth starting
    if _loaded_from_cache(PROBE, sigs[PROBE]):
        return False
    aside = _start_aside()
    try:
        for name in LEAF_KERNELS + OUTSIDE_LOOP:
            kernel(name).compile(sigs[name])
        aside.wait(timeout=ASIDE_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        pass  # compiled here below instead
    finally:
        if aside.poll() is None:
            aside.kill()
        aside.wait()
    # pass one from the cache when the second process wrote it there, else compiled here; run_chunk after it
    kernel(ASIDE).compile(sigs[ASIDE])
    kernel("run_chunk").compile(sigs["run_chunk"])
    return aside.returncode == 0


def compile_outside_loop(args):
    """Compile (or load) the kernels a run calls outside the time loop (OUTSIDE_LOOP)."""
    sigs = kernel_signatures(args)
    for name in OUTSIDE_LOOP:
        kernel(name).compile(sigs[name])
