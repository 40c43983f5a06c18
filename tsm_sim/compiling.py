"""Compiling the kernels on an empty numba cache with two of the machine's cores.

numba compiles a kernel and every kernel it calls in one Python thread. The one-thread engine's time loop
(integrate.run_chunk) calls about a dozen kernels. Pass one (integrate.pass_one, inlined into run_chunk)
calls four: the kick and drift, the two frame transforms, and the machine contacts of the rows
(integrate.machine_rows, which inlines the contact laws), the largest compile of all. On an empty cache
:func:`compile_kernels` therefore has a second process compile the sort of a build, the machine contacts
and the half list's fill and pack into the cache (ASIDE), while this one compiles the contact laws that
the machine contacts call (the second process finds them in the cache) and the other kernels that
run_chunk calls; run_chunk, compiled last, then loads the second process's kernels from the cache. Both processes
compile for the same argument types (:func:`kernel_signatures`), so each kernel is compiled once, in
one of them, and gives the bits a single process's compile gives (a kernel loaded from the cache is
called, not inlined by LLVM into its caller; one call per tile of rows or per build, which costs nothing
measurable: docs/performance.md).

A warm cache (every kernel loaded), one usable core, or TSM_PARALLEL_COMPILE=0 compile in this process
only, callees before callers (each compiled from inside its caller's typing, as numba does by itself on
run_chunk's first call, the same kernels took 25-40 % longer: docs/performance.md).
"""

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from numba import typeof

from . import feed, forces, integrate
from .bundles import Frame
from .kinematics import machine_at

# the contact laws that the machine contacts call (forces: not inlined); compiled here first, the second
# process then finds them in the cache
CALLED_BY_MACHINE_ROWS = ("surface_contact", "_geometric_deck", "_lid", "_outlet_edges", "reduced_hole_passes")
# what this process compiles while the second one compiles ASIDE: those, then the other kernels that pass
# one and run_chunk call
LEAF_KERNELS = (
    ("_finish",)
    + CALLED_BY_MACHINE_ROWS
    + (
        "kick_drift",
        "to_vessel_rows",
        "to_world_rows",
        "machine_at",
        "row_constants",
        "pair_rows",
        "shift_rows",
    )
)
# kernels a run calls outside the time loop: the feed's fit test (compiled here too while the second
# process compiles ASIDE, and by warm_up in any case, so a run's first insertion does not stop to compile;
# run_chunk calls it too, for a blocked nozzle's retries)
OUTSIDE_LOOP = ("first_fit",)
# the kernels the second process compiles, in this order: the sort first, so that by the time the machine
# contacts call the contact laws this process has put those in the cache. About as long as this process's
# share (docs/performance.md).
ASIDE = ("sort_for_build", "machine_rows", "fill_rows", "pack_rows", "collect_events")
PROBE = "_finish"  # a small kernel that only run_chunk calls: tells a warm cache from a cold one
ASIDE_TIMEOUT_S = 600.0
# the last compile on an empty cache, in seconds from its start (bench.cold_start prints it): this
# process's own kernels done (here_s), then the wait for the second process (aside_wait_s, 0 without one),
# run_chunk with what the second process left in the cache (run_chunk_s), and the whole (total_s)
timeline = {}


def kernel_signatures(args):
    """The argument types of run_chunk and of each kernel it calls, by name, for a call
    run_chunk(crew, call, p, mach, vessel, contact, solver, ev, counters, w) with these
    ``args``: the types run_chunk's own calls give them (int64 row bounds, a float64 time, the Frame it
    makes of C-contiguous arrays). A crew of any size has the same types: the team runs the same loop."""
    crew, call, p, mach, vessel, contact, solver, ev, counters, w = args
    i64, f64 = typeof(np.int64(0)), typeof(0.0)
    P, W = typeof(p), typeof(w)
    frame = Frame(np.empty(3), np.empty((3, 3)), np.empty(3), np.empty((3, 3)), np.empty(3))
    dims = typeof(np.ones(3, np.int64))
    v1, v2 = typeof(frame.r), typeof(frame.A)
    V, C, S = typeof(vessel), typeof(contact), typeof(solver)
    F = typeof(frame)
    t3 = typeof((0.0, 0.0, 0.0))  # a position, velocity or spin in the machine contacts
    return {
        "surface_contact": (t3, f64, f64, f64, t3, t3, C),
        "_geometric_deck": (t3, t3, t3, f64, f64, i64, i64, V, C),
        "_lid": (t3, t3, t3, f64, f64, f64, V, C),
        "_outlet_edges": (t3, t3, t3, f64, f64, f64, i64, f64, V, C),
        "reduced_hole_passes": (f64, f64, f64, typeof(vessel.geo), i64),
        "kick_drift": (i64, i64, P, W, S, typeof(contact.rot)),
        "to_vessel_rows": (i64, i64, P, W, F),
        "machine_rows": (i64, i64, P, W, typeof(True), V, C),
        "to_world_rows": (i64, i64, P, W, F),
        "run_chunk": tuple(typeof(a) for a in args),
        "machine_at": (typeof(mach), f64, v1, v2, v1, v2, v1),
        "sort_for_build": (P, W, i64, S, dims),
        "row_constants": (P, W, i64, C),
        "fill_rows": (i64, i64, P, W, dims, typeof(float(solver.skin))),
        "pack_rows": (i64, W),
        "pair_rows": (i64, i64, P, W, C, S),
        "shift_rows": (i64, i64, P, W),
        "collect_events": (i64, f64, P, W, typeof(ev)),
        "_finish": (i64, P, W, typeof(counters), i64),
        # centres (3, N), radii, states, radius, uniforms (INSERT_TRIES, 2), lifts, spread, nozzle height
        "first_fit": (typeof(np.zeros((3, 2))), f64[::1], i64[::1], f64, typeof(np.zeros((2, 2))), f64[::1], f64, f64),
    }


def kernel(name):
    """The dispatcher of a kernel named in kernel_signatures."""
    if name == "machine_at":
        return machine_at
    if name in OUTSIDE_LOOP:
        return getattr(feed, name)
    return getattr(forces if name in CALLED_BY_MACHINE_ROWS else integrate, name)


def usable_cores():
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def parallel_wanted():
    """True when a second compiling process may help: two usable cores, and TSM_PARALLEL_COMPILE is not 0."""
    return os.environ.get("TSM_PARALLEL_COMPILE", "1") != "0" and usable_cores() >= 2


def _loaded_from_cache(name, sig):
    """Compile (or load) kernel ``name`` for ``sig``; True when numba loaded it from its cache."""
    k = kernel(name)
    hits = sum(k.stats.cache_hits.values())
    k.compile(sig)
    return sum(k.stats.cache_hits.values()) > hits


def _start_aside():
    """The second process: it builds the warm-up scene itself and compiles ASIDE into the cache."""
    root = str(Path(__file__).resolve().parents[1])
    env = dict(os.environ, TSM_PARALLEL_COMPILE="0")
    env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH", "")) if p)
    code = "from tsm_sim.simulator import compile_aside; compile_aside()"
    return subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def compile_kernels(args, parallel=None):
    """Compile (or load) the one-thread engine's kernels for a run_chunk call with ``args``; returns
    whether a second process compiled ASIDE (see the module docstring). Nothing runs: the kernels are
    only compiled, and the caller's first call then finds them ready. Without the second process
    (``parallel`` False) this process compiles them all, callees before callers."""
    sigs = kernel_signatures(args)
    if parallel is None:
        parallel = parallel_wanted()
    if tuple(sigs["run_chunk"]) in kernel("run_chunk").overloads:
        return False
    # a small kernel that only run_chunk calls: loaded from the cache means the cache is warm (it is
    # keyed on all the kernels' sources: tsm_sim._numba_cache_dir), and nothing is left to compile here
    if _loaded_from_cache(PROBE, sigs[PROBE]):
        return False
    t0 = time.perf_counter()
    aside = _start_aside() if parallel else None
    try:
        for name in LEAF_KERNELS + OUTSIDE_LOOP:
            kernel(name).compile(sigs[name])
        here = time.perf_counter() - t0
        if aside is not None:
            aside.wait(timeout=ASIDE_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        pass  # compiled here below instead
    finally:
        if aside is not None:
            if aside.poll() is None:
                aside.kill()
            aside.wait()
    waited = time.perf_counter() - t0 - here
    # ASIDE from the cache when the second process wrote it there, else compiled here; run_chunk after them
    for name in ASIDE:
        kernel(name).compile(sigs[name])
    t1 = time.perf_counter()
    kernel("run_chunk").compile(sigs["run_chunk"])
    total = time.perf_counter() - t0
    timeline.clear()
    timeline.update(here_s=here, aside_wait_s=waited, run_chunk_s=total - (t1 - t0), total_s=total)
    return aside is not None and aside.returncode == 0


def compile_outside_loop(args):
    """Compile (or load) the kernels a run calls outside the time loop (OUTSIDE_LOOP)."""
    sigs = kernel_signatures(args)
    for name in OUTSIDE_LOOP:
        kernel(name).compile(sigs[name])
