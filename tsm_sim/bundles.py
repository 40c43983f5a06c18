"""The named bundles the kernels take: particles, contact parameters, vessel, solver, pair list, events.

Every kernel argument that is more than a loop index is one of these (or a plain array of the machine's
packed state, tsm_sim.kinematics). They are NamedTuples, which numba passes as flat structs: a field is
a compile-time offset, so a bundle costs nothing per particle, and a new field is one line here instead
of an edit of every signature. Flags are typed (bool, int enums); no kernel tests a float against 0.5.
Units are SI; frames as tsm_sim.kinematics.
"""

from typing import NamedTuple

import numpy as np
from numba import njit

from .lowlevel import unowned

# vessel shapes
SHAPE_CYLINDER = 0  # the M-level screening machine
SHAPE_BOX = 1  # one open-top box (benchmarks and tests)

# integrators (tsm_sim.contact uses the same numbers for its discrete damping law)
VELOCITY_VERLET = 0
POSITION_VERLET = 1

# the counters a kernel call fills (one record)
COUNTERS = np.dtype(
    [
        ("steps", np.int64),  # steps done in this call
        ("rebuilds", np.int64),  # neighbour-list builds in this call
        ("max_overlap", np.float64),  # largest overlap / radius seen in this call
        ("max_overlap_at", np.int64),  # row of the particle with it (-1: none)
        ("pair_entries", np.int64),  # half-list entries at the last build
        ("need_width", np.int64),  # a row width the list needed and did not have (0: none)
        ("need_cells", np.int64),  # a cell count the grid needed and did not have (0: none)
        # set by the caller: 1 when the rows, their order, the half list and the rows' constants are as
        # the last call left them and still hold (tsm_sim.engine), so the call starts without a build
        ("list_kept", np.int64),
        # the blocked nozzle's tries the call made (Nozzle): tries that found no room, the time [s] and
        # step of the call's last retry boundary, and when the next try is due [s]
        ("tries", np.int64),
        ("t_mark", np.float64),
        ("s_mark", np.int64),
        ("next_try", np.float64),
    ]
)


class Particles(NamedTuple):
    """The working particles, one row each (struct of arrays, K_g).

    The (N, 3) fields are Fortran-ordered (column-major: each component contiguous, so ``a.T`` is a C
    (3, N) array the loops of pass one run over in SIMD lanes). pos, vel, omg (N, 3) [m, m/s, rad/s];
    frc, trq (N, 3) [N, N m] at the current positions (velocity Verlet); prev (N, 3) [m] one step back
    (position Verlet); rad, mass, imass = 1/mass, inv_i = 1/I (N,) [m, kg, 1/kg, 1/(kg m^2)]; lev (N,)
    0-based level; st (N,) state ST_*; pid (N,) particle id; cls (N,) 1-based target level. A rebuild
    sorts the rows in space (tsm_sim.neighbours.sort_rows).
    """

    pos: np.ndarray
    vel: np.ndarray
    omg: np.ndarray
    frc: np.ndarray
    trq: np.ndarray
    prev: np.ndarray
    rad: np.ndarray
    mass: np.ndarray
    imass: np.ndarray
    inv_i: np.ndarray
    lev: np.ndarray
    st: np.ndarray
    pid: np.ndarray
    cls: np.ndarray


class Contact(NamedTuple):
    """Contact parameters (tsm_sim.contact, tsm_sim.forces).

    kp, kw: particle and wall stiffness [N/m]; law_p, law_w: the damping laws (zeta, z1, z2, z3, z4,
    h_edge) of tsm_sim.contact.discrete_damping_law; mup, muw: friction coefficients; vreg: Coulomb
    regularisation speed [m/s]; limit: clip the normal force at zero; rot: integrate rotation and
    friction torques (False when both friction coefficients are zero).
    """

    kp: float
    law_p: tuple
    mup: float
    kw: float
    law_w: tuple
    muw: float
    vreg: float
    limit: bool
    rot: bool


class Vessel(NamedTuple):
    """The vessel as the machine contacts see it (K_l; tsm_sim.geometry).

    shape: SHAPE_CYLINDER or SHAPE_BOX; levels: M; geo: (M, GEO_SIZE) per-level table; h: level height
    [m]; z_top: lid height [m]; inlet: inlet radius [m]; tube: feed tube height above the lid [m];
    out_h: outlet height [m]; out_n: outlets per level; out_half: outlet half width [rad]; geometric:
    the geometric deck model (else reduced holes); box: (lx / 2, ly / 2, lz) of a box vessel [m].
    """

    shape: int
    levels: int
    geo: np.ndarray
    h: float
    z_top: float
    inlet: float
    tube: float
    out_h: float
    out_n: int
    out_half: float
    geometric: bool
    box: tuple


class Solver(NamedTuple):
    """dt: step [s]; g: gravity [m/s^2] along -z of K_g; skin: Verlet skin [m]; rmax: largest radius [m]
    (the cell size is 2 rmax + skin); integrator: VELOCITY_VERLET or POSITION_VERLET."""

    dt: float
    g: float
    skin: float
    rmax: float
    integrator: int


class Frame(NamedTuple):
    """The vessel frame at one time (tsm_sim.kinematics.machine_at): r (3,) [m], A (3, 3), rd (3,) [m/s],
    Ad (3, 3) [1/s], wl (3,) [rad/s]."""

    r: np.ndarray
    A: np.ndarray
    rd: np.ndarray
    Ad: np.ndarray
    wl: np.ndarray


def new_frame():
    return Frame(np.zeros(3), np.eye(3), np.zeros(3), np.zeros((3, 3)), np.zeros(3))


class Events(NamedTuple):
    """The event log a call appends to: kind (EV_*), pid, lev (0-based), t [s], pos (K_l) [m], each (cap,);
    n (1,): the entries used."""

    kind: np.ndarray
    pid: np.ndarray
    lev: np.ndarray
    t: np.ndarray
    pos: np.ndarray
    n: np.ndarray


class Nozzle(NamedTuple):
    """A blocked feed nozzle whose retries a kernel call makes itself, on one thread or on the team
    (tsm_sim.simulator folds them into one call): at each retry the caller would make between two of its
    own stops, the call tests the nozzle for room as the feed would (tsm_sim.feed.first_fit) and goes on
    while there is none.

    u (tries, INSERT_TRIES, 2): the uniforms of the next tries, in order; lift (INSERT_TRIES,) [m], r [m],
    spread [m], z0 [m]: the waiting particle's candidates (feed.first_fit); tries: how many; 0: the call
    makes none and ends after nsteps. t_other [s]: the caller's next stop other than the nozzle;
    t_quit [s]: a boundary at or after it ends the call (a report or the end of the run is due there);
    next_due [s]: when the next particle is due; next_try [s]: when the nozzle may be tried; retry_s [s]:
    the wait after a try that found no room; max_steps: the most steps between two boundaries."""

    u: np.ndarray
    lift: np.ndarray
    r: float
    spread: float
    z0: float
    tries: int
    t_other: float
    t_quit: float
    next_due: float
    next_try: float
    retry_s: float
    max_steps: int


def no_nozzle():
    """A Nozzle with no tries: the call ends after its nsteps."""
    return Nozzle(np.zeros((0, 1, 2)), np.zeros(1), 0.0, 0.0, 0.0, 0, 0.0, 0.0, 0.0, 0.0, 0.0, 0)


class Call(NamedTuple):
    """What one kernel call (tsm_sim.integrate.run_chunk) is to do: up to nsteps steps of solver.dt from
    the time t0 [s], and the retries of a blocked feed nozzle it makes itself (noz; noz.tries = 0: none,
    the call ends after nsteps)."""

    nsteps: int
    t0: float
    noz: Nozzle


class Work(NamedTuple):
    """Per-call scratch of a kernel call.

    Struct of arrays, (3, cap) with cap >= N rows (SOA_ARRAYS; the loops of pass one run over them in
    SIMD lanes): veval, weval the velocities the forces see; ref positions at the last build; ql, vl, wl
    a row's position, velocity and spin relative to the vessel in K_l; fl, tl its machine force and
    torque in K_l in pass one, its pair sums in the pair pass (integrate.close_rows). Per row (N rows):
    mc (N,) 1 for an active row whose predicted state is finite (pass one computes its machine force
    into fl, tl); xnew (N, 3) position Verlet's next positions; evc (N,) an event flagged in pass one,
    evx (N, 3) its place (K_l); ovl (N,) the largest overlap / radius; cw (N,) the row's wall damping
    coefficient [N s/m] (forces.wall_damping, set at each build: integrate.row_constants); cp (N,) its
    pair damping coefficient with a partner of the same mass [N s/m] (forces.pair_damping, set with cw);
    nb (N, width) int32 half list (j > i), nbc (N,) its row lengths, nbmax (N,) the largest j of a row;
    after a build the rows are packed end to end in nb's memory (neighbours.pack_rows), row i's entries from nbs[i] to
    nbs[i + 1] (nbs (N + 1,)), nbi (N * width,) int32 each packed entry's row; cstart (C + 1,),
    cfill (C,), cidx (N,), corder (N,): the cell grid of tsm_sim.neighbours; swap3 (N, 3), swap1 (N,),
    swapi (N,): scratch of the rows' spatial sort."""

    veval: np.ndarray
    weval: np.ndarray
    ref: np.ndarray
    ql: np.ndarray
    vl: np.ndarray
    wl: np.ndarray
    fl: np.ndarray
    tl: np.ndarray
    mc: np.ndarray
    xnew: np.ndarray
    evc: np.ndarray
    evx: np.ndarray
    ovl: np.ndarray
    cw: np.ndarray
    cp: np.ndarray
    nb: np.ndarray
    nbc: np.ndarray
    nbmax: np.ndarray
    nbs: np.ndarray
    nbi: np.ndarray
    cstart: np.ndarray
    cfill: np.ndarray
    cidx: np.ndarray
    corder: np.ndarray
    swap3: np.ndarray
    swap1: np.ndarray
    swapi: np.ndarray


# the Work arrays laid out (3, cap): a view of the first n rows is [:, :n], so a caller that keeps a
# larger scratch passes these whole (the kernels index rows below n only)
SOA_ARRAYS = ("veval", "weval", "ref", "ql", "vl", "wl", "fl", "tl")


def new_counters():
    return np.zeros(1, dtype=COUNTERS)


def new_work(n, width, cells):
    """Scratch for n rows, a half list of ``width`` entries per row, a cell grid of ``cells`` cells."""
    soa = {name: np.zeros((3, n)) for name in SOA_ARRAYS}
    return Work(
        **soa,
        mc=np.zeros(n, np.uint8),
        xnew=np.empty((n, 3)),
        evc=np.zeros(n, np.int64),
        evx=np.zeros((n, 3)),
        ovl=np.zeros(n),
        cw=np.zeros(n),
        cp=np.zeros(n),
        nb=np.empty((n, width), np.int32),
        nbc=np.zeros(n, np.int64),
        nbmax=np.full(n, -1, np.int64),
        nbs=np.zeros(n + 1, np.int64),
        nbi=np.zeros(n * width, np.int32),
        cstart=np.zeros(cells + 1, np.int64),
        cfill=np.zeros(cells, np.int64),
        cidx=np.zeros(n, np.int64),
        corder=np.zeros(n, np.int64),
        swap3=np.empty((n, 3)),
        swap1=np.empty(n),
        swapi=np.empty(n, np.int64),
    )


# ----------------------------------------------------------------------------- unowned views (kernels)
# A kernel phase takes these views of its bundles at entry, so that the inlined row helpers carry no
# reference counts (tsm_sim.lowlevel.unowned); the caller keeps the arrays alive.


@njit(cache=True, inline="always")
def unowned_particles(p):
    return Particles(
        unowned(p.pos),
        unowned(p.vel),
        unowned(p.omg),
        unowned(p.frc),
        unowned(p.trq),
        unowned(p.prev),
        unowned(p.rad),
        unowned(p.mass),
        unowned(p.imass),
        unowned(p.inv_i),
        unowned(p.lev),
        unowned(p.st),
        unowned(p.pid),
        unowned(p.cls),
    )


@njit(cache=True, inline="always")
def unowned_work(w):
    return Work(
        unowned(w.veval),
        unowned(w.weval),
        unowned(w.ref),
        unowned(w.ql),
        unowned(w.vl),
        unowned(w.wl),
        unowned(w.fl),
        unowned(w.tl),
        unowned(w.mc),
        unowned(w.xnew),
        unowned(w.evc),
        unowned(w.evx),
        unowned(w.ovl),
        unowned(w.cw),
        unowned(w.cp),
        unowned(w.nb),
        unowned(w.nbc),
        unowned(w.nbmax),
        unowned(w.nbs),
        unowned(w.nbi),
        unowned(w.cstart),
        unowned(w.cfill),
        unowned(w.cidx),
        unowned(w.corder),
        unowned(w.swap3),
        unowned(w.swap1),
        unowned(w.swapi),
    )


@njit(cache=True, inline="always")
def unowned_vessel(v):
    return Vessel(
        v.shape,
        v.levels,
        unowned(v.geo),
        v.h,
        v.z_top,
        v.inlet,
        v.tube,
        v.out_h,
        v.out_n,
        v.out_half,
        v.geometric,
        v.box,
    )


@njit(cache=True, inline="always")
def unowned_frame(f):
    return Frame(unowned(f.r), unowned(f.A), unowned(f.rd), unowned(f.Ad), unowned(f.wl))


@njit(cache=True, inline="always")
def unowned_events(e):
    return Events(unowned(e.kind), unowned(e.pid), unowned(e.lev), unowned(e.t), unowned(e.pos), unowned(e.n))
