"""The engine: runs the compiled time loop for a simulator, on one thread or on the thread team.

It owns what the kernels need between calls: the event log, the counters, the capacity of the half list
and of the cell grid, and the team. A call whose build needs more room than it was given stops mid-step;
the engine then has the caller restore its state and repeats the call with more room (:meth:`Engine.run`).
"""

import os
import time
from typing import NamedTuple

import numpy as np

from .compiling import usable_cores
from .bundles import SOA_ARRAYS, Call, Events, new_counters, new_work, no_nozzle
from .crew import MAX_THREADS, new_crews
from .geometry import ST_LEFT
from .integrate import run_chunk
from .state import ParticleState

# Threads of the team (tsm_sim.team: OS threads that stay in compiled code for a whole kernel call):
# TSM_TEAM_THREADS, a team size (1: one thread; the same compiled loop on a crew of one) or "auto" (the
# default): a team of the usable cores, at most TEAM_AUTO_MAX, run while it is faster than one thread
# (PathChooser). The same bits either way.
TEAM_AUTO_MAX = 2  # the team sizes measured (docs/performance.md): two threads on two cores
# Fewer working particles than this run on one thread even with a team: a step's share per thread must
# outweigh its barriers (about 1 us each on free cores).
TEAM_MIN_PARTICLES = int(os.environ.get("TSM_TEAM_MIN_PARTICLES", 400))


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
WHOLE_ARRAYS = ("cstart", "cfill", "nbs", "nbi") + SOA_ARRAYS
# numpy calls an (N, 3) array of fewer than two rows both C- and Fortran-contiguous, and numba would
# compile a second variant of every kernel for it; such a state runs with inert rows added (state
# ST_LEFT, id -1: no kernel moves them or lets them touch), which are dropped again after the call
MIN_ROWS = 2
NO_NOZZLE = no_nozzle()
# the auto team's windows of kernel time (PathChooser): the faster path for KEEP_S, the other for PROBE_S;
# a kept window ends early once the rows have grown or shrunk by ROW_DRIFT since it began (the two paths'
# costs per particle-step move apart as the machine fills: a choice made at 400 rows says little at 800)
PROBE_S = 0.3
KEEP_S = 6.0
ROW_DRIFT = 1.3


def team_setting(value):
    """(auto, threads) for a TSM_TEAM_THREADS value: "auto", or a team size from 1 to MAX_THREADS.
    Raises ValueError naming the variable, the value and what is allowed."""
    text = str(value).strip().lower()
    if text == "auto":
        return True, max(1, min(usable_cores(), TEAM_AUTO_MAX))
    try:
        threads = int(text)
    except ValueError:
        threads = 0
    if not 1 <= threads <= MAX_THREADS:
        raise ValueError(f"TSM_TEAM_THREADS: {value!r} is not allowed; use auto or a team size from 1 to {MAX_THREADS}")
    return False, threads


class PathChooser:
    """Which of the team and one thread runs the calls that could use the team, for the auto team.

    Both give the same bits, so only their speed decides. Each path runs in windows of kernel time and
    its cost per particle-step is measured: the faster runs for ``keep_s``, then the other for a probe of
    ``probe_s``, and the faster is chosen again from the probe and the kept path's last ``probe_s`` before
    it (the cost per particle-step grows as the machine fills: the two are compared at nearly the same
    state). A kept window also ends, and the other path is probed, once the rows have grown or shrunk by
    a factor of ``row_drift`` since the window began: which path is faster depends on the rows (the team's
    barriers weigh more on a small machine). A team whose second core is taken by other work (a study, a
    monitor or a second twin beside it) so falls back to one thread, and comes back when the core is free
    again.
    """

    def __init__(self, probe_s=PROBE_S, keep_s=KEEP_S, row_drift=ROW_DRIFT):
        self.probe_s = probe_s
        self.keep_s = keep_s
        self.row_drift = row_drift
        self.team = True  # the path of the window running now
        self.probing = True  # this window is a probe (probe_s long), else the chosen path's (keep_s)
        self.cost = {True: None, False: None}  # s per particle-step of each path's latest probe_s
        self._s = 0.0  # this window's kernel time so far
        self._part = [0.0, 0]  # its latest part: kernel time and particle-steps
        self._rows = None  # the rows when this window began

    def record(self, seconds, particle_steps, rows=None):
        """A call of ``seconds`` and ``particle_steps`` (over ``rows`` rows) ran on the path of this window."""
        if self._rows is None:
            self._rows = rows
        self._s += seconds
        part = self._part
        part[0] += seconds
        part[1] += particle_steps
        if part[0] >= self.probe_s:
            self.cost[self.team] = part[0] / max(part[1], 1)
            self._part = [0.0, 0]
        drifted = (
            not self.probing
            and rows is not None
            and self._rows is not None
            and max(rows, self._rows) > self.row_drift * min(rows, self._rows)
        )
        if self._s < (self.probe_s if self.probing else self.keep_s) and not drifted:
            return
        self._rows = None
        self._s = 0.0
        self._part = [0.0, 0]
        if self.probing and self.cost[not self.team] is not None:
            self.team = self.cost[True] <= self.cost[False]  # the faster, for keep_s
            self.probing = False
        else:
            self.team = not self.team  # a probe of the other path
            self.probing = True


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
        threads: team size (1: one thread), or "auto" (a team of the usable cores, at most TEAM_AUTO_MAX,
            while it is faster than one thread: PathChooser); None: TSM_TEAM_THREADS, default "auto".
            team_min_particles: fewer rows than this run on one thread.
    Attributes:
        events: the event log (tsm_sim.bundles.Events) of the last call, drained by the caller;
        counters: the COUNTERS record of the last call; kernel_time: wall time in kernel calls [s];
        threads: the team size (set a number to fix it, "auto" to let the chooser pick the path); auto;
        team_particle_steps, particle_steps: those run on the team, and in all.
    """

    def __init__(self, threads=None, team_min_particles=TEAM_MIN_PARTICLES):
        self.auto, self._threads = team_setting(
            os.environ.get("TSM_TEAM_THREADS", "auto") if threads is None else threads
        )
        self.chooser = PathChooser()
        self.team_particle_steps = 0
        self.particle_steps = 0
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

    @property
    def threads(self):
        return self._threads

    @threads.setter
    def threads(self, value):
        """A team size (the team runs whenever it may), or "auto" (team_setting)."""
        self.auto, self._threads = team_setting(value)

    def may_use_team(self, n):
        """Whether a call of n rows could run on the team: a team of two or more threads, and enough rows."""
        return self._threads > 1 and n >= max(2 * self._threads, self.team_min_particles)

    def uses_team(self, n):
        """Whether the next call of n rows runs on the team (auto: as the chooser says)."""
        return self.may_use_team(n) and (not self.auto or self.chooser.team)

    def threads_for(self, n):
        """The threads the next call of n rows runs on: the team's, or 1."""
        return self._threads if self.uses_team(n) else 1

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
        call = Call(0, float(t0), NO_NOZZLE)
        return (self._crew, call, p, mach, vessel, contact, solver, self.events, self.counters, w)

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
        call = Call(int(nsteps), float(t0), NO_NOZZLE if nozzle is None else nozzle)
        while True:
            p = state.particles()
            w = self._scratch(n)
            self.counters[0]["list_kept"] = int(self._list_holds(state, solver, contact))
            args = (call, p, mach, vessel, contact, solver, self.events, self.counters, w)
            on_team = self.uses_team(n)
            if on_team:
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
        seconds = time.perf_counter() - t_start
        self.kernel_time += seconds
        steps = int(self.counters[0]["steps"]) * n
        self.particle_steps += steps
        if on_team:
            self.team_particle_steps += steps
        if self.auto and self.may_use_team(n):
            self.chooser.record(seconds, steps, n)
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
