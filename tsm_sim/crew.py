"""The threads that run one kernel call together: their shared control block, barrier and row blocks.

The time loop (tsm_sim.integrate.run_chunk) is written for a crew of one or more threads (tsm_sim.team
starts the others): thread ``tid`` of ``nthreads`` owns a block of rows, and the threads meet at a barrier
between the phases of a step. A crew of one thread is the one-thread engine: its barrier returns at once,
and its block is every row.

Threads that share a call share one control block (:class:`Crew`'s ctl, int64): the barrier's counter and
generation, what each thread reports of its phases (events flagged, rows past half the skin, busy cycles),
and a build's needs. The layout is below.
"""

from typing import NamedTuple

import numpy as np
from numba import njit

from .lowlevel import FUTEX_WAIT_PRIVATE, FUTEX_WAKE_PRIVATE, atomic_add, atomic_load, cpu_relax, futex

MAX_THREADS = 64

# the shared control block (int64)
C_COUNT = 0  # threads arrived at the barrier
C_GEN = 1  # barrier generation
C_SLEEPERS = 2  # threads asleep on the barrier's futex
C_ABORT = 3  # 1: a build needed more room; every thread leaves the loop
C_DIMS = 5  # the cell grid's dims of the last build (3 entries)
C_THREAD = 16  # per thread t and step parity p: C_THREAD + 4 t + 2 p (events flagged), + 1 (rows moved)
C_BUSY = C_THREAD + 4 * MAX_THREADS  # per thread t and parity p: busy cycles of its last pair phase
C_BUSY_ONE = C_BUSY + 2 * MAX_THREADS  # per thread t and parity p: busy cycles of its last pass one
C_NEEDS = C_BUSY_ONE + 2 * MAX_THREADS  # per thread: the longest row of its share of a build
CTL_SIZE = C_NEEDS + MAX_THREADS


class Crew(NamedTuple):
    """One thread's view of the crew running a kernel call: ctl (CTL_SIZE,) int64 control block, share
    (nthreads + 1,) int64 block bounds and rate (nthreads,) rows per busy cycle, kept across calls (these
    three shared by every thread of the crew); nthreads; spins (reads of the barrier before a waiting
    thread sleeps); tid, this thread's number (0 is the caller's thread)."""

    ctl: np.ndarray
    share: np.ndarray
    rate: np.ndarray
    nthreads: int
    spins: int
    tid: int


def new_crews(nthreads, spins):
    """The views of a crew of ``nthreads`` threads, one per thread (tid 0 to nthreads - 1)."""
    ctl = np.zeros(CTL_SIZE, np.int64)
    share = np.full(nthreads + 1, -1, np.int64)
    rate = np.zeros(nthreads)
    return [Crew(ctl, share, rate, int(nthreads), int(spins), t) for t in range(nthreads)]


@njit(cache=True, nogil=True)
def crew_barrier(ctl, nthreads, spins):
    """Wait until all ``nthreads`` threads have called this (a counter and a generation).

    A waiting thread spins for ``spins`` reads of the generation, then sleeps on a futex: with more
    runnable threads than free cores the thread being waited for may need this one's core. The last to
    arrive bumps the generation and wakes the sleepers (sleepers++ before the kernel's check of the
    generation and the bump before the read of sleepers are both sequentially consistent, so no wake-up
    is lost). One thread returns at once.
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


@njit(cache=True, nogil=True)
def balance(bnd, rate, ctl, slots, nthreads, n):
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
