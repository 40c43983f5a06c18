"""The engine: runs the compiled time loop for a simulator, on one thread or on the thread team.

It owns what the kernels need between calls: the event log, the counters, the capacity of the half list
and of the cell grid, and the team. A call whose build needs more room than it was given stops mid-step;
the engine then has the caller restore its state and repeats the call with more room (:meth:`Engine.run`).
"""

import os
import time
from typing import NamedTuple

import numpy as np

from .bundles import SOA_ARRAYS, Events, new_counters, new_work, no_nozzle
from .crew import new_crews
from .geometry import ST_LEFT
from .integrate import run_chunk
from .state import ParticleState

# Threads of the team (tsm_sim.team: OS threads that stay in compiled code for a whole kernel call);
# 1 = the one-thread loop (the same compiled loop, on a crew of one). Same bits either way.
TEAM_THREADS = int(os.environ.get("TSM_TEAM_THREADS", 1))
# Fewer working particles than this run on one thread even with a team: a step's share per thread must
# outweigh its barriers (about 1 us each on free cores).
TEAM_MIN_PARTICLES = int(os.environ.get("TSM_TEAM_MIN_PARTICLES", 1000))


# what a half list and the rows' constants (integrate.row_constants) depend on besides the positions: a
# call may start without a build only when these are as the last call left them (Engine.run). Positions
# need no check: the kernels' own skin test rebuilds as soon as a row is past half the skin from where
# the last build saw it, whoever moved it
LIST_FIELDS = ("rad", "mass", "lev", "st", "pid")


class KeptList(NamedTuple):
    """What the last call's half list was built for: its scratch (Engine._work), the (skin, largest
    radius, contact laws) it used, and copies of the state's LIST_FIELDS as the call left them."""

    work: tuple
    laws: tuple
    rows: list


# the Work arrays passed whole to a call with fewer rows: sized by the cell grid, or laid out (3, cap)
WHOLE_ARRAYS = ("cstart", "cfill") + SOA_ARRAYS
# numpy calls an (N, 3) array of fewer than two rows both C- and Fortran-contiguous, and numba would
# compile a second variant of every kernel for it; such a state runs with inert rows added (state
# ST_LEFT, id -1: no kernel moves them or lets them touch), which are dropped again after the call
MIN_ROWS = 2
NO_NOZZLE = no_nozzle()


def new_events(cap):
    return Events(
        np.zeros(cap, np.int64),
        np.zeros(cap, np.int64),
        np.zeros(cap, np.int64),
        np.zeros(cap),
        np.zeros((cap, 3)),
        np.zeros(1, np.int64),
    )


class Engine:
    """Runs kernel calls for one simulator.

    Args:
        threads: team size (1: the one-thread loop); team_min_particles: fewer rows than this run on one
            thread.
    Attributes:
        events: the event log (tsm_sim.bundles.Events) of the last call, drained by the caller;
        counters: the COUNTERS record of the last call; kernel_time: wall time in kernel calls [s].
    """

    def __init__(self, threads=TEAM_THREADS, team_min_particles=TEAM_MIN_PARTICLES):
        self.threads = int(threads)
        self.team_min_particles = int(team_min_particles)
        self.width = 16
        self.cells = 64
        self.events = new_events(4096)
        self.counters = new_counters()
        self.kernel_time = 0.0
        self._team = None
        self._crew = new_crews(1, 0)[0]  # the crew of the one-thread calls
        self._work = None  # scratch kept from call to call (rows, width, cells, Work)
        self._kept = None  # KeptList: what the last call's list was built for (see _list_holds)
        self._sliced = None  # (scratch, n, its first n rows): the last view _scratch made

    def _scratch(self, n):
        """Scratch for n rows: the kept one's first n rows while it is large enough and its list width
        and grid match, else a new one with room for 25 % more rows (the feed adds rows call by call).
        A call reads of it only what it wrote itself first (it starts with a build), or what the last
        call left there when that still holds (:meth:`_list_holds`)."""
        kept = self._work
        if kept is None or kept[0] < n or kept[1] != self.width or kept[2] != self.cells:
            rows = max(n + n // 4, 64)
            kept = (rows, self.width, self.cells, new_work(rows, self.width, self.cells))
            self._work = kept
        w = kept[3]
        if kept[0] == n:
            return w
        last = self._sliced
        if last is not None and last[0] is w and last[1] == n:
            return last[2]
        sliced = type(w)(*(a if name in WHOLE_ARRAYS else a[:n] for name, a in zip(w._fields, w)))
        self._sliced = (w, n, sliced)
        return sliced

    def _ensure_events(self, n):
        if len(self.events.t) < 2 * n + 64:
            self.events = new_events(4 * n + 64)

    def uses_team(self, n):
        return self.threads > 1 and n >= max(2 * self.threads, self.team_min_particles)

    def _list_holds(self, state, solver, contact):
        """True when the scratch holds the last call's half list and it still holds for ``state``: the
        same scratch, the same skin, largest radius and contact laws, and the rows as the call left them
        (radii, masses, levels, states, ids: nothing added, removed or reordered since).
        The kernels then go on with that list as one longer call would have, and a call costs no build
        of its own."""
        k = self._kept
        if k is None or k.work is not self._work or k.laws != (solver.skin, solver.rmax, contact):
            return False
        for name, kept in zip(LIST_FIELDS, k.rows):
            a = getattr(state, name)
            if a.shape != kept.shape or not (a == kept).all():
                return False
        return True

    def _keep_list(self, state, solver, contact):
        rows = [getattr(state, name).copy() for name in LIST_FIELDS]
        self._kept = KeptList(self._work, (solver.skin, solver.rmax, contact), rows)

    def chunk_args(self, state, t0, mach, vessel, contact, solver):
        """The arguments of a one-thread kernel call (integrate.run_chunk) of no steps for ``state`` as
        :meth:`run` would pass them: what tsm_sim.compiling compiles the kernels for."""
        assert len(state) >= MIN_ROWS, "a state of fewer than MIN_ROWS rows runs padded"
        self._ensure_events(len(state))
        w = self._scratch(len(state))
        p = state.particles()
        return (self._crew, 0, t0, p, mach, vessel, contact, solver, self.events, self.counters, w, NO_NOZZLE)

    def run(self, state, nsteps, t0, mach, vessel, contact, solver, restore, nozzle=None):
        """Advance ``state`` (tsm_sim.state.ParticleState) by up to nsteps steps from t0; returns the counters.

        restore: called to put the state back as it was before the call when a build needs more room
        than the call had (the call is then repeated with the room it needed). nozzle: a blocked feed
        nozzle whose retries the call makes itself (tsm_sim.bundles.Nozzle), or None.
        """
        if len(state) < MIN_ROWS:
            return self._run_padded(state, nsteps, t0, mach, vessel, contact, solver, restore, nozzle)
        n = len(state)
        self._ensure_events(n)
        t_start = time.perf_counter()
        noz = NO_NOZZLE if nozzle is None else nozzle
        while True:
            p = state.particles()
            w = self._scratch(n)
            self.counters[0]["list_kept"] = int(self._list_holds(state, solver, contact))
            args = (nsteps, t0, p, mach, vessel, contact, solver, self.events, self.counters, w, noz)
            if self.uses_team(n):
                from .team import Team, run_chunk_team

                if self._team is None or self._team.nthreads != self.threads:
                    if self._team is not None:
                        self._team.close()
                    self._team = Team(self.threads)
                run_chunk_team(self._team, *args)
            else:
                run_chunk(self._crew, *args)
            c = self.counters[0]
            if c["need_width"] == 0 and c["need_cells"] == 0:
                break
            if c["need_width"]:
                self.width = max(2 * self.width, int(c["need_width"]) + 8)
            if c["need_cells"]:
                self.cells = max(2 * self.cells, 2 * int(c["need_cells"]))
            self.events.n[0] = 0
            self._kept = None  # the call stopped mid-step: its list is not the restored state's
            restore()
        self._keep_list(state, solver, contact)
        self.kernel_time += time.perf_counter() - t_start
        return self.counters[0]

    def _run_padded(self, state, nsteps, t0, mach, vessel, contact, solver, restore, nozzle):
        """:meth:`run` for a state of fewer than MIN_ROWS rows, with inert rows added (see MIN_ROWS)."""
        k = MIN_ROWS - len(state)
        padded = ParticleState()
        padded.append(
            np.zeros((k, 3)),
            np.zeros((k, 3)),
            np.full(k, solver.rmax),
            1.0,
            np.zeros(k, np.int64),
            np.ones(k, np.int64),
            np.full(k, -1),
            solver.dt,
            solver.g,
        )
        padded.st[:] = ST_LEFT
        for name in state.__dataclass_fields__:
            setattr(padded, name, np.concatenate([getattr(state, name), getattr(padded, name)]))

        def restore_padded():
            restore()
            for name in state.__dataclass_fields__:
                getattr(padded, name)[: len(state)] = getattr(state, name)

        c = self.run(padded, nsteps, t0, mach, vessel, contact, solver, restore_padded, nozzle)
        real = padded.pid >= 0
        for name in state.__dataclass_fields__:
            setattr(state, name, getattr(padded, name)[real])
        return c
