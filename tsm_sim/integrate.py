"""Time integration (paper Eq. 22): velocity Verlet (default) and the paper's position Verlet.

One call of :func:`run_chunk` advances the particles by many steps inside compiled code. A step is:

1. pass one (:func:`pass_one`): kick-drift (velocity Verlet) or the velocity estimate (position Verlet),
   then the machine contacts of each particle in the vessel frame K_l (Eq. 8-10:
   q_l = A (q_g - r), v_l = A (v_g - dr/dt) + dA/dt (q_g - r)), transformed back with A^T. State changes
   (deck crossing, exit, lost) are flagged per row and collected in row order afterwards.
2. a rebuild when a particle has moved half the skin: the rows are sorted in space and the half list
   refilled (tsm_sim.neighbours).
3. the pair pass (:func:`pair_rows`): each pair of the half list once, in increasing row order; its force
   goes straight to both particles (Newton's third law): to row i through a running sum, to row j > i
   at once. Then row i's closing kick (velocity Verlet) or next position (position Verlet). Row j's
   force therefore sums, in this order, its machine force, the pairs of every lower row in increasing
   row order, then its own row: the order the thread team (tsm_sim.team) keeps too, so both give the
   same bits.

Velocity-dependent forces (damping, friction) need a velocity at the force time. Velocity Verlet uses
the prediction v_(n+1) ~ v_(n+1/2) + h/2 a_n (second order); position Verlet uses the paper's
backward difference (x_n - x_(n-1)) / h (first order in the damping term); the discrete damping law of
tsm_sim.contact corrects the restitution of both.
"""

import math

import numpy as np
from numba import njit

from .bundles import (
    POSITION_VERLET,
    VELOCITY_VERLET,
    Frame,
    Particles,
    unowned_events,
    unowned_frame,
    unowned_particles,
    unowned_vessel,
    unowned_work,
)
from .forces import machine_contact, pair_contact
from .geometry import EV_LOST_NAN, EV_NONE, ST_LEFT, ST_LOST
from .kinematics import machine_at
from .neighbours import cell_grid, fill_rows, sort_rows

INTEGRATOR_VELOCITY_VERLET = VELOCITY_VERLET
INTEGRATOR_POSITION_VERLET = POSITION_VERLET


@njit(cache=True, inline="always")
def frame_is_still(f):
    """True when K_l = K_g exactly (A = I; r, dr/dt, dA/dt, w_l = 0): a vessel at rest, untilted."""
    for a in range(3):
        if f.r[a] != 0.0 or f.rd[a] != 0.0 or f.wl[a] != 0.0:
            return False
        for b in range(3):
            if f.A[a, b] != (1.0 if a == b else 0.0) or f.Ad[a, b] != 0.0:
                return False
    return True


@njit(cache=True, inline="always")
def _to_vessel(i, p, w, f, still):
    """Row i's position, velocity and spin relative to the vessel, in K_l (3-tuples); the identity when
    the frame is still."""
    pos, ve, we = p.pos, w.veval, w.weval
    if still:
        return ((pos[i, 0], pos[i, 1], pos[i, 2]), (ve[i, 0], ve[i, 1], ve[i, 2]), (we[i, 0], we[i, 1], we[i, 2]))
    r, A, rd, Ad, wl = f.r, f.A, f.rd, f.Ad, f.wl
    qx = pos[i, 0] - r[0]
    qy = pos[i, 1] - r[1]
    qz = pos[i, 2] - r[2]
    ux = ve[i, 0] - rd[0]
    uy = ve[i, 1] - rd[1]
    uz = ve[i, 2] - rd[2]
    x = A[0, 0] * qx + A[0, 1] * qy + A[0, 2] * qz
    y = A[1, 0] * qx + A[1, 1] * qy + A[1, 2] * qz
    z = A[2, 0] * qx + A[2, 1] * qy + A[2, 2] * qz
    vx = A[0, 0] * ux + A[0, 1] * uy + A[0, 2] * uz + Ad[0, 0] * qx + Ad[0, 1] * qy + Ad[0, 2] * qz
    vy = A[1, 0] * ux + A[1, 1] * uy + A[1, 2] * uz + Ad[1, 0] * qx + Ad[1, 1] * qy + Ad[1, 2] * qz
    vz = A[2, 0] * ux + A[2, 1] * uy + A[2, 2] * uz + Ad[2, 0] * qx + Ad[2, 1] * qy + Ad[2, 2] * qz
    ox = we[i, 0]
    oy = we[i, 1]
    oz = we[i, 2]
    wx = A[0, 0] * ox + A[0, 1] * oy + A[0, 2] * oz - wl[0]
    wy = A[1, 0] * ox + A[1, 1] * oy + A[1, 2] * oz - wl[1]
    wz = A[2, 0] * ox + A[2, 1] * oy + A[2, 2] * oz - wl[2]
    return (x, y, z), (vx, vy, vz), (wx, wy, wz)


@njit(cache=True, inline="always")
def _predict(i, p, w, solver, rot):
    """Kick and drift (velocity Verlet) or the backward velocity (position Verlet) of row i; the velocity
    and spin the forces see go to w.veval, w.weval. Returns the row's position (3-tuple)."""
    pos, vel, omg, frc, trq = p.pos, p.vel, p.omg, p.frc, p.trq
    h = solver.dt
    hh = 0.5 * h
    if solver.integrator == VELOCITY_VERLET:
        im = p.imass[i]
        ax = frc[i, 0] * im
        ay = frc[i, 1] * im
        az = frc[i, 2] * im - solver.g
        ux = vel[i, 0] + hh * ax
        uy = vel[i, 1] + hh * ay
        uz = vel[i, 2] + hh * az
        vel[i, 0] = ux
        vel[i, 1] = uy
        vel[i, 2] = uz
        px = pos[i, 0] + h * ux
        py = pos[i, 1] + h * uy
        pz = pos[i, 2] + h * uz
        pos[i, 0] = px
        pos[i, 1] = py
        pos[i, 2] = pz
        ex = ux + hh * ax
        ey = uy + hh * ay
        ez = uz + hh * az
        if rot:
            ii = p.inv_i[i]
            bx = trq[i, 0] * ii
            by = trq[i, 1] * ii
            bz = trq[i, 2] * ii
            ox = omg[i, 0] + hh * bx
            oy = omg[i, 1] + hh * by
            oz = omg[i, 2] + hh * bz
            omg[i, 0] = ox
            omg[i, 1] = oy
            omg[i, 2] = oz
            wx = ox + hh * bx
            wy = oy + hh * by
            wz = oz + hh * bz
        else:
            wx = wy = wz = 0.0
    else:
        prev = p.prev
        px = pos[i, 0]
        py = pos[i, 1]
        pz = pos[i, 2]
        ex = (px - prev[i, 0]) / h
        ey = (py - prev[i, 1]) / h
        ez = (pz - prev[i, 2]) / h
        if rot:
            wx = omg[i, 0]
            wy = omg[i, 1]
            wz = omg[i, 2]
        else:
            wx = wy = wz = 0.0
    w.veval[i, 0] = ex
    w.veval[i, 1] = ey
    w.veval[i, 2] = ez
    w.weval[i, 0] = wx
    w.weval[i, 1] = wy
    w.weval[i, 2] = wz
    return px, py, pz


@njit(cache=True, inline="always")
def pass_one_row(i, p, w, f, still, vessel, contact, solver):
    """Pass one of active row i (module docstring); returns (1 if it flagged an event, 1 if it moved past
    half the skin since the last build)."""
    px, py, pz = _predict(i, p, w, solver, contact.rot)
    ref = w.ref
    dx = px - ref[i, 0]
    dy = py - ref[i, 1]
    dz = pz - ref[i, 2]
    moved = 1 if dx * dx + dy * dy + dz * dz > 0.25 * solver.skin * solver.skin else 0
    ve, we = w.veval, w.weval
    fin = (
        math.isfinite(px)
        & math.isfinite(py)
        & math.isfinite(pz)
        & math.isfinite(ve[i, 0])
        & math.isfinite(ve[i, 1])
        & math.isfinite(ve[i, 2])
        & math.isfinite(we[i, 0])
        & math.isfinite(we[i, 1])
        & math.isfinite(we[i, 2])
    )
    if not fin:
        p.st[i] = ST_LOST
        w.evc[i] = EV_LOST_NAN
        return 1, moved
    q, v, om = _to_vessel(i, p, w, f, still)
    fx, fy, fz, tx, ty, tz, kk, s, ev, o = machine_contact(
        q, v, om, p.rad[i], p.mass[i], p.lev[i], p.st[i], vessel, contact
    )
    frc, trq = p.frc, p.trq
    if still:
        frc[i, 0] = fx
        frc[i, 1] = fy
        frc[i, 2] = fz
        trq[i, 0] = tx
        trq[i, 1] = ty
        trq[i, 2] = tz
    else:
        A = f.A
        frc[i, 0] = A[0, 0] * fx + A[1, 0] * fy + A[2, 0] * fz
        frc[i, 1] = A[0, 1] * fx + A[1, 1] * fy + A[2, 1] * fz
        frc[i, 2] = A[0, 2] * fx + A[1, 2] * fy + A[2, 2] * fz
        trq[i, 0] = A[0, 0] * tx + A[1, 0] * ty + A[2, 0] * tz
        trq[i, 1] = A[0, 1] * tx + A[1, 1] * ty + A[2, 1] * tz
        trq[i, 2] = A[0, 2] * tx + A[1, 2] * ty + A[2, 2] * tz
    p.lev[i] = kk
    p.st[i] = s
    if o > w.ovl[i]:
        w.ovl[i] = o
    if ev != EV_NONE:
        w.evc[i] = ev
        w.evx[i, 0] = q[0]
        w.evx[i, 1] = q[1]
        w.evx[i, 2] = q[2]
        return 1, moved
    return 0, moved


@njit(cache=True)
def pass_one(lo, hi, p, w, f, vessel, contact, solver):
    """Pass one of rows [lo, hi); returns (events flagged, rows past half the skin)."""
    p, w, f, vessel = unowned_particles(p), unowned_work(w), unowned_frame(f), unowned_vessel(vessel)
    still = frame_is_still(f)
    nev = 0
    moved = 0
    for i in range(lo, hi):
        if p.st[i] >= ST_LEFT:
            continue
        a, b = pass_one_row(i, p, w, f, still, vessel, contact, solver)
        nev += a
        moved += b
    return nev, moved


@njit(cache=True, inline="always")
def _close_row(i, force, torque, p, w, solver, rot):
    """Row i's pair sums (force, torque: 3-tuples) added to its force and torque, then its closing kick
    (velocity Verlet) or its next position into w.xnew (position Verlet)."""
    frc, trq, vel, omg = p.frc, p.trq, p.vel, p.omg
    fx, fy, fz = force
    tx, ty, tz = torque
    fx += frc[i, 0]
    fy += frc[i, 1]
    fz += frc[i, 2]
    tx += trq[i, 0]
    ty += trq[i, 1]
    tz += trq[i, 2]
    frc[i, 0] = fx
    frc[i, 1] = fy
    frc[i, 2] = fz
    trq[i, 0] = tx
    trq[i, 1] = ty
    trq[i, 2] = tz
    h = solver.dt
    im = p.imass[i]
    ax = fx * im
    ay = fy * im
    az = fz * im - solver.g
    if solver.integrator == VELOCITY_VERLET:
        hh = 0.5 * h
        vel[i, 0] += hh * ax
        vel[i, 1] += hh * ay
        vel[i, 2] += hh * az
        if rot:
            ii = p.inv_i[i]
            omg[i, 0] += hh * tx * ii
            omg[i, 1] += hh * ty * ii
            omg[i, 2] += hh * tz * ii
    else:
        pos, prev, xnew = p.pos, p.prev, w.xnew
        h2 = h * h
        for d in range(3):
            a = ax if d == 0 else (ay if d == 1 else az)
            xn = 2.0 * pos[i, d] - prev[i, d] + h2 * a
            xnew[i, d] = xn
            vel[i, d] = (xn - pos[i, d]) / h
            if rot:
                omg[i, d] += h * trq[i, d] * p.inv_i[i]


@njit(cache=True, inline="always")
def _add_to_row(j, force, torque, dl, p, ovl):
    """Row j's share of a pair evaluated in row i's turn: -F, the torque r_j e (torque = e, the pair's
    torque over its radius), the overlap dl over r_j."""
    frc, trq, rj = p.frc, p.trq, p.rad[j]
    frc[j, 0] -= force[0]
    frc[j, 1] -= force[1]
    frc[j, 2] -= force[2]
    trq[j, 0] += rj * torque[0]
    trq[j, 1] += rj * torque[1]
    trq[j, 2] += rj * torque[2]
    if dl / rj > ovl[j]:
        ovl[j] = dl / rj


@njit(cache=True)
def pair_rows(lo, hi, p, w, contact, solver):
    """The pair pass over rows [lo, hi): each half-list pair (i, j) once, its force summed into row i
    and, for j < hi, added straight to row j (a j >= hi is another block's: tsm_sim.team's cross phase
    adds it there); then row i's closing step. Rows below lo must be done already."""
    p, w = unowned_particles(p), unowned_work(w)
    rad, ovl = p.rad, w.ovl
    nb, nbc = w.nb, w.nbc
    rot = contact.rot
    for i in range(lo, hi):
        if p.st[i] >= ST_LEFT:
            continue
        fx = fy = fz = tx = ty = tz = 0.0
        o = 0.0
        ri = rad[i]
        for q in range(nbc[i]):
            j = nb[i, q]
            ok, a, b, c, e, f, g, dl = pair_contact(i, j, p, w.veval, w.weval, contact)
            if not ok:
                continue
            fx += a
            fy += b
            fz += c
            tx += ri * e
            ty += ri * f
            tz += ri * g
            o = max(o, dl / ri)
            if j < hi:
                _add_to_row(j, (a, b, c), (e, f, g), dl, p, ovl)
        if o > ovl[i]:
            ovl[i] = o
        _close_row(i, (fx, fy, fz), (tx, ty, tz), p, w, solver, rot)


@njit(cache=True)
def cross_rows(lo, hi, p, w, contact):
    """The cross phase of the block [lo, hi): for every lower row i < lo, in increasing order, the pairs
    with a j in the block, their force added to row j as :func:`pair_rows` adds it in row i's turn (row
    i's own sum is its block's)."""
    p, w = unowned_particles(p), unowned_work(w)
    ovl = w.ovl
    nb, nbc, nbmax = w.nb, w.nbc, w.nbmax
    for i in range(lo):
        if nbmax[i] < lo or p.st[i] >= ST_LEFT:
            continue
        for q in range(nbc[i]):
            j = nb[i, q]
            if j < lo or j >= hi:
                continue
            ok, a, b, c, e, f, g, dl = pair_contact(i, j, p, w.veval, w.weval, contact)
            if ok:
                _add_to_row(j, (a, b, c), (e, f, g), dl, p, ovl)


@njit(cache=True)
def shift_rows(lo, hi, p, w):
    """Position Verlet: prev = pos, pos = xnew for rows [lo, hi)."""
    p, w = unowned_particles(p), unowned_work(w)
    pos, prev, xnew, st = p.pos, p.prev, w.xnew, p.st
    for i in range(lo, hi):
        if st[i] >= ST_LEFT:
            continue
        for d in range(3):
            prev[i, d] = pos[i, d]
            pos[i, d] = xnew[i, d]


@njit(cache=True)
def collect_events(n, tm, p, w, ev):
    """Append the events flagged in pass one (w.evc[i] != EV_NONE) to ``ev`` in row order, at time tm,
    and clear the flags."""
    p, w, ev = unowned_particles(p), unowned_work(w), unowned_events(ev)
    evc = w.evc
    for i in range(n):
        if evc[i] != EV_NONE:
            k = ev.n[0]
            ev.kind[k] = evc[i]
            ev.pid[k] = p.pid[i]
            ev.lev[k] = p.lev[i]
            ev.t[k] = tm
            ev.pos[k, 0] = w.evx[i, 0]
            ev.pos[k, 1] = w.evx[i, 1]
            ev.pos[k, 2] = w.evx[i, 2]
            ev.n[0] = k + 1
            evc[i] = EV_NONE


@njit(cache=True)
def sort_for_build(p, w, n, solver, dims):
    """The serial part of a build: the cell grid, the rows sorted in space (tsm_sim.neighbours), the
    positions of the build recorded. Returns the cells the grid needed when w's grid is too small, else 0."""
    cell = 2.0 * solver.rmax + solver.skin
    lo = np.empty(3)
    ncell = cell_grid(p.pos, p.st, n, cell, lo, dims)
    if ncell > w.cfill.shape[0]:
        return ncell
    sort_rows(p, w, n, cell, lo, dims, ncell)
    for i in range(n):
        w.ref[i, 0] = p.pos[i, 0]
        w.ref[i, 1] = p.pos[i, 1]
        w.ref[i, 2] = p.pos[i, 2]
    return 0


@njit(cache=True)
def run_chunk(nsteps, t0, p, mach, vessel, contact, solver, ev, counters, w):
    """Advance the rows of ``p`` by up to ``nsteps`` steps of solver.dt from time t0, on this thread.

    mach: the packed machine state (tsm_sim.kinematics); vessel, contact, solver: bundles; ev: the event
    log (a call stops early when fewer free entries than rows remain); counters: the COUNTERS record,
    filled; w: scratch (tsm_sim.bundles.new_work) for len(p.rad) rows. With velocity Verlet, p.frc and
    p.trq hold the forces of the current positions on return (the next call's first half kick uses them);
    position Verlet recomputes them. The call starts with a build; a build that needs a wider list or a
    larger cell grid stops the call with need_width or need_cells set (the state is then mid-step: the
    caller restores it and repeats with more room).
    """
    n = p.rad.shape[0]
    f = Frame(np.empty(3), np.empty((3, 3)), np.empty(3), np.empty((3, 3)), np.empty(3))
    dims = np.ones(3, np.int64)
    c = counters[0]
    c.steps = 0
    c.rebuilds = 0
    c.need_width = 0
    c.need_cells = 0
    for i in range(n):
        w.ovl[i] = 0.0
        w.evc[i] = EV_NONE
    h = solver.dt
    cap = ev.t.shape[0]
    build = True
    done = 0
    for s in range(nsteps + 1):
        if build:
            need = sort_for_build(p, w, n, solver, dims)
            if need > 0:
                c.need_cells = need
                break
            need = fill_rows(0, n, p, w, dims, solver.skin)
            if need > w.nb.shape[1]:
                c.need_width = need
                break
            c.rebuilds += 1
            build = False
            if s > 0:
                pair_rows(0, n, p, w, contact, solver)
                if solver.integrator == POSITION_VERLET:
                    shift_rows(0, n, p, w)
                done += 1
        if s == nsteps or ev.n[0] + n > cap:
            break
        # time at which pass one evaluates the machine: after the drift (VV) or now (PV)
        tm = t0 + (s + 1) * h if solver.integrator == VELOCITY_VERLET else t0 + s * h
        machine_at(mach, tm, f.r, f.A, f.rd, f.Ad, f.wl)
        nev, moved = pass_one(0, n, p, w, f, vessel, contact, solver)
        if nev > 0:
            collect_events(n, tm, p, w, ev)
        if moved > 0:
            build = True
            continue
        pair_rows(0, n, p, w, contact, solver)
        if solver.integrator == POSITION_VERLET:
            shift_rows(0, n, p, w)
        done += 1
    _finish(n, p, w, counters, done)


@njit(cache=True)
def _finish(n, p, w, counters, done):
    """The call's counters: steps, the largest overlap and its row, the list's entries."""
    c = counters[0]
    c.steps = done
    mo = 0.0
    imo = -1
    entries = 0
    for i in range(n):
        if w.ovl[i] > mo:
            mo = w.ovl[i]
            imo = i
        entries += w.nbc[i]
    c.max_overlap = mo
    c.max_overlap_at = imo
    c.pair_entries = entries


def pair_forces(pos, vel, omg, rad, mass, lev, st, contact, solver):
    """Pair contact forces [N] and torques [N m] (N, 3) on every particle at the given positions and
    velocities (the velocities the forces see), in the given order; for tests and benchmarks.

    Runs the kernels' own build and pair pass (with a zero step, so the closing kick changes nothing) on
    copies of the arrays.
    """
    from .bundles import Solver, new_work

    n = len(rad)
    z3, z1 = np.zeros((n, 3)), np.zeros(n)
    p = Particles(
        np.array(pos, dtype=np.float64),
        np.array(vel, dtype=np.float64),
        np.array(omg, dtype=np.float64),
        z3.copy(),
        z3.copy(),
        z3.copy(),
        np.array(rad, dtype=np.float64),
        np.array(mass, dtype=np.float64),
        1.0 / np.asarray(mass, dtype=np.float64),
        z1.copy(),
        np.array(lev, dtype=np.int64),
        np.array(st, dtype=np.int64),
        np.arange(n, dtype=np.int64),
        np.zeros(n, np.int64),
    )
    still = Solver(0.0, 0.0, solver.skin, float(np.max(rad)), VELOCITY_VERLET)
    width, cells = 16, 64
    while True:
        w = new_work(n, width, cells)
        w.veval[:] = p.vel
        w.weval[:] = p.omg
        q = Particles(*(a.copy() for a in p))
        dims = np.ones(3, np.int64)
        need = sort_for_build(q, w, n, still, dims)
        if need:
            cells = need
            continue
        need = fill_rows(0, n, q, w, dims, still.skin)
        if need > width:
            width = need
            continue
        break
    pair_rows(0, n, q, w, contact, still)
    frc, trq = np.empty((n, 3)), np.empty((n, 3))
    frc[q.pid] = q.frc
    trq[q.pid] = q.trq
    return frc, trq
