"""A team of OS threads that runs the whole time loop of a kernel call, on blocks of rows.

numba's parallel loops open and close a parallel region for every pass, each ending on the threading
layer's barrier; here each thread instead enters compiled code once per call of :func:`run_chunk_team`
and stays there for every step of it (``nogil``). Thread t owns the rows [lo_t, hi_t) and runs, each
step, the phases of tsm_sim.integrate on them:

    pass one of its rows (kick, drift, machine contacts)                                     barrier
    thread 0: the events, in row order
    a build when a row moved half the skin: thread 0 sorts the rows in space (barrier), every
        thread fills its rows of the half list (barrier)
    cross phase: for every lower row i < lo_t in increasing order, the pairs with a j in the block,
        their force added to row j (integrate.cross_rows); then the block's own rows in increasing
        order (integrate.pair_rows: a pair with j >= hi_t is summed into row i only)           barrier
    position Verlet: the rows' next positions take over

Row j's force so sums its machine force, the pairs of every lower row in increasing row order (those of
lower blocks in the cross phase, those of its own block in the sweep), then its own row: the order of the
one-thread pass, so a team of any size gives the same bits. A pair across two blocks is evaluated by
both: rows sorted in space (tsm_sim.neighbours) keep those few. Every thread writes only its own rows.

The blocks are re-balanced every step from the threads' measured busy cycles (:func:`_balance`; every
thread computes the same bounds from the same shared numbers); pass one, whose rows are independent,
splits the rows by its own bounds, balanced on its own cycles. A waiting thread spins, then sleeps on a
futex (x86-64 Linux; elsewhere it spins: tsm_sim.lowlevel).
"""

import contextlib
import os
import threading
from typing import NamedTuple

import numpy as np
from numba import njit, typeof

from .bundles import VELOCITY_VERLET, Frame, unowned_events, unowned_particles, unowned_vessel, unowned_work
from .feed import first_fit
from .integrate import (
    _finish,
    _segment,
    collect_events,
    cross_rows,
    pair_rows,
    pass_one,
    row_constants,
    shift_rows,
    sort_for_build,
)
from .kinematics import machine_at
from .lowlevel import FUTEX_WAIT_PRIVATE, FUTEX_WAKE_PRIVATE, atomic_add, atomic_load, cpu_relax, cycles, futex, unowned
from .neighbours import fill_rows

MAX_THREADS = 64
SPINS = int(os.environ.get("TSM_TEAM_SPINS", 100000))  # spins before a waiting thread sleeps

# the shared control block (int64)
C_COUNT = 0  # threads arrived at the barrier
C_GEN = 1  # barrier generation
C_SLEEPERS = 2  # threads asleep on the barrier's futex
C_ABORT = 3  # 1: a build needed more room; every thread leaves the loop
C_NEED = 4  # the row width or cell count a build needed
C_DIMS = 5  # the cell grid's dims of the last build (3 entries)
C_THREAD = 16  # per thread t and step parity p: C_THREAD + 4 t + 2 p (events flagged), + 1 (rows moved)
C_BUSY = C_THREAD + 4 * MAX_THREADS  # per thread t and parity p: busy cycles of its last pair phase
C_BUSY_ONE = C_BUSY + 2 * MAX_THREADS  # per thread t and parity p: busy cycles of its last pass one
C_NEEDS = C_BUSY_ONE + 2 * MAX_THREADS  # per thread: the longest row of its share of a build
CTL_SIZE = C_NEEDS + MAX_THREADS


class Crew(NamedTuple):
    """What the threads share besides the physics: ctl (CTL_SIZE,) int64 control block; share
    (threads + 1,) int64 block bounds and rate (threads,) rows per busy cycle, kept across calls;
    nthreads; spins."""

    ctl: np.ndarray
    share: np.ndarray
    rate: np.ndarray
    nthreads: int
    spins: int


@njit(cache=True, nogil=True, inline="always")
def team_barrier(ctl, nthreads, spins):
    """Wait until all ``nthreads`` threads have called this (a counter and a generation).

    A waiting thread spins for ``spins`` reads of the generation, then sleeps on a futex: with more
    runnable threads than free cores the thread being waited for may need this one's core. The last to
    arrive bumps the generation and wakes the sleepers (sleepers++ before the kernel's check of the
    generation and the bump before the read of sleepers are both sequentially consistent, so no wake-up
    is lost).
    """
    if nthreads == 1:
        return
    gen = atomic_load(ctl, C_GEN)
    if atomic_add(ctl, C_COUNT, 1) == nthreads - 1:
        atomic_add(ctl, C_COUNT, -nthreads)
        atomic_add(ctl, C_GEN, 1)
        if atomic_load(ctl, C_SLEEPERS) > 0:
            futex(ctl, C_GEN, FUTEX_WAKE_PRIVATE, nthreads)
    else:
        k = 0
        while atomic_load(ctl, C_GEN) == gen:
            cpu_relax()
            k += 1
            if k > spins:
                atomic_add(ctl, C_SLEEPERS, 1)
                while atomic_load(ctl, C_GEN) == gen:
                    futex(ctl, C_GEN, FUTEX_WAIT_PRIVATE, gen)
                atomic_add(ctl, C_SLEEPERS, -1)
                break


@njit(cache=True, nogil=True, inline="always")
def _balance(bnd, rate, ctl, slots, nthreads, n):
    """Move the block bounds toward equal busy times (every thread computes the same bounds).

    ctl[slots + 2 t]: thread t's busy cycles in the phase these bounds split. rate[t] is a running mean of
    thread t's rows per busy cycle; the new shares are proportional to it.
    A bound moves at most n / 64 rows per step, and a block keeps at least n / (4 nthreads) rows, so a
    thread stalled once shifts little work. No cycle counter (0 cycles): equal shares.
    """
    total = 0.0
    for t in range(nthreads):
        rows = bnd[t + 1] - bnd[t]
        cyc = ctl[slots + 2 * t]
        if cyc <= 0:
            return
        inst = rows / cyc
        rate[t] = inst if rate[t] == 0.0 else 0.875 * rate[t] + 0.125 * inst
        total += rate[t]
    if total <= 0.0:
        return
    lim = max(1, n // 64)
    least = n // (4 * nthreads)
    acc = 0.0
    for t in range(1, nthreads):
        acc += rate[t - 1]
        want = int(n * acc / total + 0.5)
        want = min(max(want, bnd[t] - lim), bnd[t] + lim)
        want = min(max(want, bnd[t - 1] + least), n - (nthreads - t) * least)
        bnd[t] = want


@njit(cache=True, nogil=True)
def _build(tid, crew, p, w, n, contact, solver, dims, counters):
    """A build on every thread (module docstring); returns False when it needed more room (then every
    thread leaves, C_ABORT and C_NEED say why)."""
    ctl = crew.ctl
    if tid == 0:
        need = sort_for_build(p, w, n, solver, dims)
        for d in range(3):
            ctl[C_DIMS + d] = dims[d]
        if need > 0:
            counters[0].need_cells = need
            ctl[C_ABORT] = 1
        else:
            row_constants(p, w, n, contact)
    team_barrier(ctl, crew.nthreads, crew.spins)
    if ctl[C_ABORT] != 0:
        return False
    for d in range(3):
        dims[d] = ctl[C_DIMS + d]
    lo = n * tid // crew.nthreads
    hi = n * (tid + 1) // crew.nthreads
    ctl[C_NEEDS + tid] = fill_rows(lo, hi, p, w, dims, solver.skin)
    team_barrier(ctl, crew.nthreads, crew.spins)
    need = 0
    for t in range(crew.nthreads):
        need = max(need, ctl[C_NEEDS + t])
    if need > w.nb.shape[1]:
        if tid == 0:
            counters[0].need_width = need
        return False
    return True


@njit(cache=True, nogil=True)
def _pair_phase(lo, hi, one, p, w, contact, solver, crew):
    """The pair pass of the block [lo, hi) (cross phase, then its rows), the step's closing barrier, and
    position Verlet's shift of the rows one = (lo1, hi1) that this thread's next pass one takes (after the
    barrier: other blocks read these positions before it; a thread's pass one reads only rows it shifted
    itself). Returns the busy cycles of the pair pass."""
    c0 = cycles()
    cross_rows(lo, hi, p, w, contact)
    pair_rows(lo, hi, p, w, contact, solver)
    busy = cycles() - c0
    team_barrier(crew.ctl, crew.nthreads, crew.spins)
    if solver.integrator != VELOCITY_VERLET:
        shift_rows(one[0], one[1], p, w)
    return busy


@njit(cache=True, nogil=True)
def team_worker(tid, crew, nsteps, t0, p, mach, vessel, contact, solver, ev, w, counters, noz):
    """Thread ``tid``'s share of run_chunk_team for up to nsteps steps (the module docstring; arguments as
    integrate.run_chunk, crew: the Crew). A blocked nozzle's retry (noz, as run_chunk makes it) is a
    phase of its own: a barrier (every row's step done), every thread tests the nozzle (the same rows,
    the same answer), a barrier (no row moves before every thread has tested)."""
    p, w, ev, vessel = unowned_particles(p), unowned_work(w), unowned_events(ev), unowned_vessel(vessel)
    ctl, share, rate_kept = unowned(crew.ctl), unowned(crew.share), unowned(crew.rate)
    nthreads = crew.nthreads
    spins = crew.spins
    n = p.rad.shape[0]
    h = solver.dt
    vv = solver.integrator == VELOCITY_VERLET
    f = Frame(np.empty(3), np.empty((3, 3)), np.empty(3), np.empty((3, 3)), np.empty(3))
    dims = np.ones(3, np.int64)
    cap = ev.t.shape[0]
    # the row blocks (every thread computes the same ones from the same shared timings; they start from
    # the last call's when it had as many rows: share[nthreads] == n)
    bnd = np.empty(nthreads + 1, np.int64)
    rate = np.zeros(nthreads)
    again = share[nthreads] == n
    for t in range(nthreads + 1):
        bnd[t] = share[t] if again else n * t // nthreads
    for t in range(nthreads):
        rate[t] = rate_kept[t] if again else 0.0
    # pass one has its own bounds: its rows are independent, and its cost per row differs from the pair
    # phase's (which is heavier where the bed is denser), so one split would leave a thread waiting at
    # each of the two barriers
    bnd1 = np.empty(nthreads + 1, np.int64)
    rate1 = np.zeros(nthreads)
    for t in range(nthreads + 1):
        bnd1[t] = n * t // nthreads
    build = counters[0].list_kept == 0
    done = 0
    rebuilds = 0
    busy = 0
    aborted = False
    # the nozzle's retries, as integrate.run_chunk keeps them (every thread the same)
    end = nsteps
    fold = noz.tries > 0
    t_mark = t0
    s_mark = 0
    tries = 0
    next_try = noz.next_try
    s = 0
    while True:
        lo = bnd[tid]
        hi = bnd[tid + 1]
        if build:
            if not _build(tid, crew, p, w, n, contact, solver, dims, counters):
                aborted = True
                break
            rebuilds += 1
            build = False
            if s > 0:
                busy += _pair_phase(lo, hi, (bnd1[tid], bnd1[tid + 1]), p, w, contact, solver, crew)
                done += 1
        if s == end:  # ev.n changes only in thread 0's event phase, between barriers
            if not fold or ev.n[0] > 0:
                break
            t_mark = t_mark + (s - s_mark) * h
            s_mark = s
            if t_mark >= noz.t_quit:
                break
            if t_mark + 1e-12 >= next_try:
                if tries == noz.tries:
                    break
                team_barrier(ctl, nthreads, spins)
                room = first_fit(p.pos.T, p.rad, p.st, noz.r, noz.u[tries], noz.lift, noz.spread, noz.z0) >= 0
                team_barrier(ctl, nthreads, spins)
                if room:
                    break
                tries += 1
                next_try = t_mark + noz.retry_s
            k, fold = _segment(t_mark, next_try, noz, h)
            end = s + k
        if ev.n[0] + n > cap:
            break
        par = s & 1  # this step's reduction slots (a fast thread may write the next step's
        mine = C_THREAD + 4 * tid + 2 * par  # before a slow one has read these)
        s_here = s - s_mark
        tm = t_mark + (s_here + 1) * h if vv else t_mark + s_here * h
        machine_at(mach, tm, f.r, f.A, f.rd, f.Ad, f.wl)
        c0 = cycles()
        nev, moved = pass_one(bnd1[tid], bnd1[tid + 1], p, w, f, vessel, contact, solver)
        ctl[C_BUSY_ONE + 2 * tid + par] = cycles() - c0
        ctl[mine] = nev
        ctl[mine + 1] = moved
        ctl[C_BUSY + 2 * tid + par] = busy
        busy = 0
        team_barrier(ctl, nthreads, spins)
        nev = 0
        moved = 0
        for t in range(nthreads):
            nev += ctl[C_THREAD + 4 * t + 2 * par]
            moved += ctl[C_THREAD + 4 * t + 2 * par + 1]
        if tid == 0 and nev > 0:
            collect_events(n, tm, p, w, ev)
        s += 1
        if moved > 0:
            build = True
            continue
        if nthreads > 1:
            _balance(bnd, rate, ctl, C_BUSY + par, nthreads, n)
            _balance(bnd1, rate1, ctl, C_BUSY_ONE + par, nthreads, n)
            lo = bnd[tid]
            hi = bnd[tid + 1]
        busy += _pair_phase(lo, hi, (bnd1[tid], bnd1[tid + 1]), p, w, contact, solver, crew)
        done += 1
    team_barrier(ctl, nthreads, spins)
    if tid == 0:
        if aborted:
            ctl[C_ABORT] = 1
        else:
            _finish(n, p, w, counters, done)
            counters[0].rebuilds = rebuilds
            counters[0].tries = tries
            counters[0].t_mark = t_mark
            counters[0].s_mark = s_mark
            counters[0].next_try = next_try
        for t in range(nthreads + 1):  # the bounds for the next call (the others have read them)
            share[t] = bnd[t]
        for t in range(nthreads):
            rate_kept[t] = rate[t]


class _Mailbox:
    """What the team's worker threads share with the Team, and nothing more (so that a Team no longer
    referenced is collected, and its threads told to end): the next call's arguments, a semaphore per
    worker to start it, and one that counts the calls finished."""

    def __init__(self, nworkers):
        self.args = None
        self.go = [threading.Semaphore(0) for _ in range(nworkers)]
        self.done = threading.Semaphore(0)
        self.open = True


def _serve(box, tid, crew):
    """A worker thread of the team: thread tid's share of every call, until the team is closed."""
    while True:
        box.go[tid - 1].acquire()
        if not box.open:
            return
        try:
            team_worker(tid, crew, *box.args)
        finally:
            box.done.release()


class Team:
    """``nthreads`` threads for run_chunk_team: thread 0 is the caller's own, the others are started on the
    first call and wait between calls (starting a thread per call took about 150 us, a wake-up about
    40 us), until :meth:`close` or the Team is collected."""

    def __init__(self, nthreads, spins=SPINS):
        self._box = None  # the threads' mailbox, once they are started (_start)
        self._pid = None  # the process that started them (a forked child has none of them)
        self.nthreads = int(nthreads)
        if not 1 <= self.nthreads <= MAX_THREADS:
            raise ValueError(f"team threads: {nthreads!r} is not allowed; use 1 to {MAX_THREADS}")
        self.crew = Crew(
            np.zeros(CTL_SIZE, np.int64),
            np.full(self.nthreads + 1, -1, np.int64),
            np.zeros(self.nthreads),
            self.nthreads,
            int(spins),
        )

    def _start(self):
        self._box = _Mailbox(self.nthreads - 1)
        self._pid = os.getpid()
        for t in range(1, self.nthreads):
            threading.Thread(target=_serve, args=(self._box, t, self.crew), daemon=True).start()

    def run(self, args):
        self.crew.ctl[:] = 0
        if self._box is None or self._pid != os.getpid():
            self._start()
        box = self._box
        box.args = args
        for go in box.go:
            go.release()
        try:
            team_worker(0, self.crew, *args)
        finally:
            for _ in box.go:
                box.done.acquire()
            box.args = None

    def close(self):
        """End the worker threads (they end when they next wake; a later call starts new ones)."""
        box = self._box
        if box is not None and self._pid == os.getpid():
            box.open = False
            for go in box.go:
                go.release()
        self._box = None

    def __del__(self):
        with contextlib.suppress(Exception):  # at the interpreter's exit the threads end with it anyway
            self.close()


def run_chunk_team(team, nsteps, t0, p, mach, vessel, contact, solver, ev, counters, w, noz):
    """integrate.run_chunk on a team of threads: the same arguments, the same results to the last bit."""
    for name in ("steps", "rebuilds", "need_width", "need_cells"):
        counters[0][name] = 0
    w.ovl[:] = 0.0
    w.evc[:] = 0
    team.run(_worker_args(nsteps, t0, p, mach, vessel, contact, solver, ev, counters, w, noz))


def _worker_args(nsteps, t0, p, mach, vessel, contact, solver, ev, counters, w, noz):
    """run_chunk's arguments in the order :func:`team_worker` takes them after (tid, crew)."""
    return (nsteps, t0, p, mach, vessel, contact, solver, ev, w, counters, noz)


def compile_team(args, nthreads):
    """Compile (or load from the numba cache) the team's loop (:func:`team_worker`) for a kernel call with
    ``args`` (run_chunk's, as tsm_sim.engine.Engine.chunk_args gives them), for the types
    :meth:`Team.run` passes it. warm_up does this when the team is switched on, so that a run does not
    stop to compile the loop when the machine first holds enough particles for the team."""
    crew = Team(nthreads).crew
    team_worker.compile(tuple(typeof(a) for a in (0, crew) + _worker_args(*args)))
