"""A team of OS threads that runs each kernel call together: tsm_sim.integrate.run_chunk on a crew of
several threads (tsm_sim.crew).

numba's parallel loops open and close a parallel region for every pass, each ending on the threading
layer's barrier; here each thread instead enters compiled code once per call (run_chunk is ``nogil``)
and stays there for every step of it. Thread t owns the rows [lo_t, hi_t) and runs, each step, the
phases of tsm_sim.integrate on them:

    pass one of its rows (kick, drift, machine contacts)                                     barrier
    thread 0: the events, in row order
    a build when a row moved half the skin: thread 0 sorts the rows in space (barrier), every
        thread fills its rows of the half list (barrier)
    the pair pass of the block (integrate.pair_rows): its cross phase first, for every lower row
        i < lo_t in increasing order the pairs with a j in the block, their force added to row j;
        then the block's own rows in increasing order (a pair with j >= hi_t is summed into row i
        only)                                                                                  barrier
    position Verlet: the rows' next positions take over

Row j's force so sums its machine force, the pairs of every lower row in increasing row order (those of
lower blocks in the cross phase, those of its own block in the sweep), then its own row: the order of the
one-thread pass, so a team of any size gives the same bits. A pair across two blocks is evaluated by
both: rows sorted in space (tsm_sim.neighbours) keep those few. Every thread writes only its own rows.

The one-thread engine is the same compiled loop on a crew of one, so the team compiles nothing of its
own. The blocks are re-balanced every step from the threads' measured busy cycles (tsm_sim.crew.balance);
a waiting thread spins, then sleeps on a futex (x86-64 Linux; elsewhere it spins: tsm_sim.lowlevel).
"""

import contextlib
import os
import threading

from .crew import MAX_THREADS, new_crews
from .integrate import run_chunk

SPINS = int(os.environ.get("TSM_TEAM_SPINS", 100000))  # spins before a waiting thread sleeps


class _Mailbox:
    """What the team's worker threads share with the Team, and nothing more (so that a Team no longer
    referenced is collected, and its threads told to end): the next call's arguments, a semaphore per
    worker to start it, and one that counts the calls finished."""

    def __init__(self, nworkers):
        self.args = None
        self.go = [threading.Semaphore(0) for _ in range(nworkers)]
        self.done = threading.Semaphore(0)
        self.open = True


def _serve(box, crew):
    """A worker thread of the team: thread crew.tid's share of every call, until the team is closed."""
    while True:
        box.go[crew.tid - 1].acquire()
        if not box.open:
            return
        try:
            run_chunk(crew, *box.args)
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
        self.crews = new_crews(self.nthreads, spins)  # one view of the crew per thread

    def _start(self):
        self._box = _Mailbox(self.nthreads - 1)
        self._pid = os.getpid()
        for t in range(1, self.nthreads):
            threading.Thread(target=_serve, args=(self._box, self.crews[t]), daemon=True).start()

    def run(self, args):
        """One kernel call, run_chunk's ``args`` after its crew, on every thread of the team."""
        if self._box is None or self._pid != os.getpid():
            self._start()
        box = self._box
        box.args = args
        for go in box.go:
            go.release()
        try:
            run_chunk(self.crews[0], *args)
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


def run_chunk_team(team, call, p, mach, vessel, contact, solver, ev, counters, w):
    """integrate.run_chunk on a team of threads: the same arguments after the crew, the same results to the
    last bit."""
    team.run((call, p, mach, vessel, contact, solver, ev, counters, w))
