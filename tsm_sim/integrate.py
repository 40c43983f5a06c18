"""Time integration (paper Eq. 22): velocity Verlet (default) and the paper's position Verlet.

One call of :func:`run_chunk` advances the particles by many steps inside compiled code, on one thread or
on each thread of a crew (tsm_sim.crew, tsm_sim.team: the same loop, each thread on its block of rows, the
phases below separated by barriers). A step is:

1. pass one (:func:`pass_one`), four loops over the rows, each a kernel of its own (called, not inlined:
   their compiles can be shared out, tsm_sim.compiling): kick-drift (velocity Verlet) or the velocity
   estimate (position Verlet) (:func:`kick_drift`); the rows into the vessel frame K_l (Eq. 8-10:
   q_l = A (q_g - r), v_l = A (v_g - dr/dt) + dA/dt (q_g - r); :func:`to_vessel_rows`); the machine
   contacts of each row there (:func:`machine_rows`; a row clear of every surface skips them); their
   forces back to K_g with A^T (:func:`to_world_rows`). The first, second and fourth run in SIMD lanes
   over struct-of-arrays views; the contacts, which branch, row by row. State changes (deck crossing,
   exit, lost) are flagged per row and collected in row order afterwards.
2. a rebuild when a particle has moved half the skin: the rows are sorted in space and the half list
   refilled (tsm_sim.neighbours).
3. the pair pass (:func:`pair_rows`): each pair of the half list once, in increasing row order, as one
   loop over the list's entries packed end to end (tsm_sim.neighbours.pack_rows); its force goes
   straight to both particles (Newton's third law): to row i's pair sums, kept for its closing step,
   and to row j > i at once. Once the rows are done, every row's closing kick (velocity Verlet) or
   next position (position Verlet) runs in a loop of its own, in SIMD lanes (:func:`close_rows`).
   Row j's force therefore sums, in this order, its machine force, the pairs of every lower row in
   increasing row order, then its own row: the order the thread team (tsm_sim.team) keeps too, so both
   give the same bits.

Velocity-dependent forces (damping, friction) need a velocity at the force time. Velocity Verlet uses
the prediction v_(n+1) ~ v_(n+1/2) + h/2 a_n (second order); position Verlet uses the paper's
backward difference (x_n - x_(n-1)) / h (first order in the damping term); the discrete damping law of
tsm_sim.contact corrects the restitution of both.
"""

import math

import numpy as np
from numba import njit

from .crew import C_ABORT, C_BUSY, C_BUSY_ONE, C_DIMS, C_NEEDS, C_THREAD, balance, crew_barrier
from .bundles import (
    POSITION_VERLET,
    SHAPE_BOX,
    VELOCITY_VERLET,
    Frame,
    Particles,
    unowned_events,
    unowned_frame,
    unowned_particles,
    unowned_vessel,
    unowned_work,
)
from .forces import (
    box_contact,
    cylinder_contact,
    deck_only,
    floor_contact,
    machine_far,
    pair_contact,
    pair_damping,
    wall_damping,
)
from .feed import first_fit
from .geometry import EV_LOST_NAN, EV_NONE, G_Z, ST_LEFT, ST_LOST
from .kinematics import machine_at
from .lowlevel import cycles, unowned
from .neighbours import cell_grid, fill_list, fill_rows, pack_rows, sort_rows

# pass one runs its four loops tile by tile, so that a tile's rows stay in cache from the first loop to
# the last (rows are independent in pass one: the same bits for any tile)
PASS_ONE_TILE = 256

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


# The loops of pass one that run over whole rows of components (kick and drift, the frame transforms)
# are written for SIMD lanes: they index struct-of-arrays views (a.T of the column-major particle fields,
# the (3, cap) work arrays) with an unsigned row index (numba then emits no negative-index wraparound, and
# LLVM vectorises the loop), and a row that has left keeps its values through a select instead of a
# branch. Each lane does the same IEEE operations in the same order as a scalar loop would: the same bits.


@njit(cache=True, inline="always")
def _row(lo, k):
    """Row lo + k as an unsigned index (see above; the row loops of the pair pass and of the machine
    contacts use it too: numba's wraparound test on a signed index costs a compare and a select at
    every array access)."""
    return np.uint64(lo + k)


@njit(cache=True, inline="always")
def _entries(m):
    """The nine entries of a 3 x 3 matrix, row by row (loaded once, outside a loop over rows)."""
    return m[0, 0], m[0, 1], m[0, 2], m[1, 0], m[1, 1], m[1, 2], m[2, 0], m[2, 1], m[2, 2]


@njit(cache=True)
def kick_drift(lo, hi, p, w, solver, rot):
    """Velocity Verlet's first half kick and drift of the active rows [lo, hi), or position Verlet's
    backward velocity; the velocity and spin the forces see into w.veval, w.weval; w.mc = 1 for an active
    row whose predicted state is finite. Returns the rows that moved past half the skin since the last
    build."""
    p, w = unowned_particles(p), unowned_work(w)
    P, V, Om, F, T, X = p.pos.T, p.vel.T, p.omg.T, p.frc.T, p.trq.T, p.prev.T
    E, W, R = w.veval, w.weval, w.ref
    imass, inv_i, st = p.imass, p.inv_i, p.st
    h = solver.dt
    hh = 0.5 * h
    g = solver.g
    half2 = 0.25 * solver.skin * solver.skin
    moved = 0
    if solver.integrator == VELOCITY_VERLET:
        for k in range(hi - lo):
            i = _row(lo, k)
            keep = st[i] < ST_LEFT
            im = imass[i]
            ax = F[0, i] * im
            ay = F[1, i] * im
            az = F[2, i] * im - g
            ux = V[0, i] + hh * ax
            uy = V[1, i] + hh * ay
            uz = V[2, i] + hh * az
            px = P[0, i] + h * ux
            py = P[1, i] + h * uy
            pz = P[2, i] + h * uz
            V[0, i] = ux if keep else V[0, i]
            V[1, i] = uy if keep else V[1, i]
            V[2, i] = uz if keep else V[2, i]
            P[0, i] = px if keep else P[0, i]
            P[1, i] = py if keep else P[1, i]
            P[2, i] = pz if keep else P[2, i]
            E[0, i] = ux + hh * ax
            E[1, i] = uy + hh * ay
            E[2, i] = uz + hh * az
        if rot:
            for k in range(hi - lo):
                i = _row(lo, k)
                keep = st[i] < ST_LEFT
                ii = inv_i[i]
                bx = T[0, i] * ii
                by = T[1, i] * ii
                bz = T[2, i] * ii
                ox = Om[0, i] + hh * bx
                oy = Om[1, i] + hh * by
                oz = Om[2, i] + hh * bz
                Om[0, i] = ox if keep else Om[0, i]
                Om[1, i] = oy if keep else Om[1, i]
                Om[2, i] = oz if keep else Om[2, i]
                W[0, i] = ox + hh * bx
                W[1, i] = oy + hh * by
                W[2, i] = oz + hh * bz
    else:
        for k in range(hi - lo):
            i = _row(lo, k)
            E[0, i] = (P[0, i] - X[0, i]) / h
            E[1, i] = (P[1, i] - X[1, i]) / h
            E[2, i] = (P[2, i] - X[2, i]) / h
        if rot:
            for k in range(hi - lo):
                i = _row(lo, k)
                W[0, i] = Om[0, i]
                W[1, i] = Om[1, i]
                W[2, i] = Om[2, i]
    if not rot:
        for k in range(hi - lo):
            i = _row(lo, k)
            W[0, i] = 0.0
            W[1, i] = 0.0
            W[2, i] = 0.0
    mc = w.mc
    for k in range(hi - lo):
        i = _row(lo, k)
        keep = st[i] < ST_LEFT
        dx = P[0, i] - R[0, i]
        dy = P[1, i] - R[1, i]
        dz = P[2, i] - R[2, i]
        moved += (dx * dx + dy * dy + dz * dz > half2) & keep
        fin = (
            math.isfinite(P[0, i])
            & math.isfinite(P[1, i])
            & math.isfinite(P[2, i])
            & math.isfinite(E[0, i])
            & math.isfinite(E[1, i])
            & math.isfinite(E[2, i])
            & math.isfinite(W[0, i])
            & math.isfinite(W[1, i])
            & math.isfinite(W[2, i])
        )
        mc[i] = keep & fin
    return moved


@njit(cache=True)
def to_vessel_rows(lo, hi, p, w, f):
    """Rows [lo, hi)'s position, velocity and spin relative to the vessel in K_l (Eq. 8-10:
    q_l = A (q_g - r), v_l = A (v_g - dr/dt) + dA/dt (q_g - r), w_l = A w_g - omega_l) into w.ql, w.vl,
    w.wl."""
    p, w, f = unowned_particles(p), unowned_work(w), unowned_frame(f)
    P, E, W, Q, U, S = p.pos.T, w.veval, w.weval, w.ql, w.vl, w.wl
    r0, r1, r2 = f.r[0], f.r[1], f.r[2]
    s0, s1, s2 = f.rd[0], f.rd[1], f.rd[2]
    o0, o1, o2 = f.wl[0], f.wl[1], f.wl[2]
    a00, a01, a02, a10, a11, a12, a20, a21, a22 = _entries(f.A)
    d00, d01, d02, d10, d11, d12, d20, d21, d22 = _entries(f.Ad)
    for k in range(hi - lo):
        i = _row(lo, k)
        qx = P[0, i] - r0
        qy = P[1, i] - r1
        qz = P[2, i] - r2
        ux = E[0, i] - s0
        uy = E[1, i] - s1
        uz = E[2, i] - s2
        Q[0, i] = a00 * qx + a01 * qy + a02 * qz
        Q[1, i] = a10 * qx + a11 * qy + a12 * qz
        Q[2, i] = a20 * qx + a21 * qy + a22 * qz
        U[0, i] = a00 * ux + a01 * uy + a02 * uz + d00 * qx + d01 * qy + d02 * qz
        U[1, i] = a10 * ux + a11 * uy + a12 * uz + d10 * qx + d11 * qy + d12 * qz
        U[2, i] = a20 * ux + a21 * uy + a22 * uz + d20 * qx + d21 * qy + d22 * qz
        ox = W[0, i]
        oy = W[1, i]
        oz = W[2, i]
        S[0, i] = a00 * ox + a01 * oy + a02 * oz - o0
        S[1, i] = a10 * ox + a11 * oy + a12 * oz - o1
        S[2, i] = a20 * ox + a21 * oy + a22 * oz - o2


@njit(cache=True)
def to_world_rows(lo, hi, p, w, f):
    """The machine force and torque of the rows [lo, hi) that pass one computed (w.mc), from K_l back to
    K_g (A^T) into p.frc, p.trq; the other rows keep theirs."""
    p, w, f = unowned_particles(p), unowned_work(w), unowned_frame(f)
    Fg, Tg, Fl, Tl, mc = p.frc.T, p.trq.T, w.fl, w.tl, w.mc
    a00, a01, a02, a10, a11, a12, a20, a21, a22 = _entries(f.A)
    for k in range(hi - lo):
        i = _row(lo, k)
        on = mc[i] != 0
        fx = Fl[0, i]
        fy = Fl[1, i]
        fz = Fl[2, i]
        tx = Tl[0, i]
        ty = Tl[1, i]
        tz = Tl[2, i]
        Fg[0, i] = a00 * fx + a10 * fy + a20 * fz if on else Fg[0, i]
        Fg[1, i] = a01 * fx + a11 * fy + a21 * fz if on else Fg[1, i]
        Fg[2, i] = a02 * fx + a12 * fy + a22 * fz if on else Fg[2, i]
        Tg[0, i] = a00 * tx + a10 * ty + a20 * tz if on else Tg[0, i]
        Tg[1, i] = a01 * tx + a11 * ty + a21 * tz if on else Tg[1, i]
        Tg[2, i] = a02 * tx + a12 * ty + a22 * tz if on else Tg[2, i]


@njit(cache=True)
def machine_rows(lo, hi, p, w, still, vessel, contact):
    """The machine contacts of the active rows [lo, hi) (forces.box_contact or forces.cylinder_contact,
    as forces.machine_contact_row chooses, with the row's wall damping coefficient w.cw, see
    :func:`row_constants`), from the vessel-frame
    state that :func:`to_vessel_rows` left in w (from K_g itself when the frame is still): the force and
    torque into p.frc, p.trq (still) or w.fl, w.tl; level, state, overlap and the events. A row whose
    predicted state is not finite (w.mc = 0) is lost (EV_LOST_NAN) and keeps its force. A row that
    forces.machine_far clears of every surface (inside the bed, away from deck, ceiling and wall) skips
    the contact code: its machine force is zero, the same bits machine_contact gives it. A row that
    forces.deck_only finds resting on the floor or a deck and touching nothing else (most of a settled
    bed) takes forces.floor_contact, the same bits again, without the general path's tests and called
    functions. Returns the events flagged.

    The vessel's shape is chosen here rather than through machine_contact_row: numba copies an inlined
    function's whole tree into its caller at every level of inlining, and one level less compiles this
    kernel about 2 s faster (docs/performance.md), for the same bits."""
    p, w, vessel = unowned_particles(p), unowned_work(w), unowned_vessel(vessel)
    pos, frc, trq = p.pos, p.frc, p.trq
    E, W = w.veval, w.weval
    Q, U, S = (E, E, E) if still else (w.ql, w.vl, w.wl)
    nev = 0
    for k in range(hi - lo):
        i = _row(lo, k)
        if p.st[i] >= ST_LEFT:
            continue
        if w.mc[i] == 0:  # not finite (kick_drift)
            p.st[i] = ST_LOST
            w.evc[i] = EV_LOST_NAN
            nev += 1
            continue
        if still:
            q = (pos[i, 0], pos[i, 1], pos[i, 2])
            v = (E[0, i], E[1, i], E[2, i])
            om = (W[0, i], W[1, i], W[2, i])
        else:
            q = (Q[0, i], Q[1, i], Q[2, i])
            v = (U[0, i], U[1, i], U[2, i])
            om = (S[0, i], S[1, i], S[2, i])
        if machine_far(q, p.rad[i], p.lev[i], p.st[i], vessel):
            # no machine contact: no force, and level, state and overlap as they are
            fx = fy = fz = tx = ty = tz = 0.0
            kk, s, ev, o = p.lev[i], p.st[i], EV_NONE, 0.0
        elif vessel.shape == SHAPE_BOX:
            fx, fy, fz, tx, ty, tz, kk, s, ev, o = box_contact(
                q, v, om, p.rad[i], w.cw[i], p.lev[i], p.st[i], vessel, contact
            )
        elif deck_only(q, p.rad[i], p.lev[i], p.st[i], vessel):
            # the floor or deck below only: its force, and level and state as they are
            kk, s, ev = p.lev[i], p.st[i], EV_NONE
            dz = q[2] - vessel.geo[kk, G_Z]
            fx, fy, fz, tx, ty, tz, o = floor_contact(dz, p.rad[i], w.cw[i], v, om, contact)
        else:
            fx, fy, fz, tx, ty, tz, kk, s, ev, o = cylinder_contact(
                q, v, om, p.rad[i], w.cw[i], p.lev[i], p.st[i], vessel, contact
            )
        if still:
            frc[i, 0] = fx
            frc[i, 1] = fy
            frc[i, 2] = fz
            trq[i, 0] = tx
            trq[i, 1] = ty
            trq[i, 2] = tz
        else:
            w.fl[0, i] = fx
            w.fl[1, i] = fy
            w.fl[2, i] = fz
            w.tl[0, i] = tx
            w.tl[1, i] = ty
            w.tl[2, i] = tz
        p.lev[i] = kk
        p.st[i] = s
        if o > w.ovl[i]:
            w.ovl[i] = o
        if ev != EV_NONE:
            w.evc[i] = ev
            w.evx[i, 0] = q[0]
            w.evx[i, 1] = q[1]
            w.evx[i, 2] = q[2]
            nev += 1
    return nev


@njit(cache=True, inline="always")
def pass_one(lo, hi, p, w, f, vessel, contact, solver):
    """Pass one of rows [lo, hi) (module docstring): kick and drift, the rows to the vessel frame, their
    machine contacts, the forces back to K_g. Returns (events flagged, rows past half the skin).

    Inlined into run_chunk: it is only a loop over tiles that calls the four kernels, and as a kernel of
    its own its module (the four linked in) was compiled and optimised once more before run_chunk's."""
    still = frame_is_still(f)
    nev = 0
    moved = 0
    for a in range(lo, hi, PASS_ONE_TILE):
        b = min(a + PASS_ONE_TILE, hi)
        moved += kick_drift(a, b, p, w, solver, contact.rot)
        if not still:
            to_vessel_rows(a, b, p, w, f)
        nev += machine_rows(a, b, p, w, still, vessel, contact)
        if not still:
            to_world_rows(a, b, p, w, f)
    return nev, moved


@njit(cache=True)
def close_rows(lo, hi, p, w, solver, rot):
    """The closing step of the active rows [lo, hi), after their pair turns: each row's pair sums (w.fl,
    w.tl, written in its turn) added to its force and torque, which hold its machine force and the shares
    of the lower rows by then, then its closing kick (velocity Verlet) or its next position into w.xnew
    (position Verlet). Velocity Verlet's loops run in SIMD lanes (see above); a row that has left keeps
    its values.

    Rows are independent here, and the pair pass reads nothing this writes (it reads positions, radii,
    masses, levels, states and the velocities the forces see), so closing the rows after the pass gives
    the bits that closing each at the end of its own turn gives."""
    p, w = unowned_particles(p), unowned_work(w)
    F, T, V, Om, SF, ST = p.frc.T, p.trq.T, p.vel.T, p.omg.T, w.fl, w.tl
    imass, inv_i, st = p.imass, p.inv_i, p.st
    h = solver.dt
    g = solver.g
    if solver.integrator == VELOCITY_VERLET:
        hh = 0.5 * h
        # a row's values loaded first, the selects between locals, the stores last: a select against an
        # element loaded after a store to the same array kept LLVM from vectorising the loop
        for k in range(hi - lo):
            i = _row(lo, k)
            keep = st[i] < ST_LEFT
            f0, f1, f2 = F[0, i], F[1, i], F[2, i]
            v0, v1, v2 = V[0, i], V[1, i], V[2, i]
            fx = SF[0, i] + f0
            fy = SF[1, i] + f1
            fz = SF[2, i] + f2
            im = imass[i]
            ux = v0 + hh * (fx * im)
            uy = v1 + hh * (fy * im)
            uz = v2 + hh * (fz * im - g)
            F[0, i] = fx if keep else f0
            F[1, i] = fy if keep else f1
            F[2, i] = fz if keep else f2
            V[0, i] = ux if keep else v0
            V[1, i] = uy if keep else v1
            V[2, i] = uz if keep else v2
        for k in range(hi - lo):
            i = _row(lo, k)
            keep = st[i] < ST_LEFT
            t0, t1, t2 = T[0, i], T[1, i], T[2, i]
            tx = ST[0, i] + t0
            ty = ST[1, i] + t1
            tz = ST[2, i] + t2
            T[0, i] = tx if keep else t0
            T[1, i] = ty if keep else t1
            T[2, i] = tz if keep else t2
            if rot:
                o0, o1, o2 = Om[0, i], Om[1, i], Om[2, i]
                ii = inv_i[i]
                ox = o0 + hh * tx * ii
                oy = o1 + hh * ty * ii
                oz = o2 + hh * tz * ii
                Om[0, i] = ox if keep else o0
                Om[1, i] = oy if keep else o1
                Om[2, i] = oz if keep else o2
        return
    pos, prev, vel, omg, trq, xnew = p.pos, p.prev, p.vel, p.omg, p.trq, w.xnew
    h2 = h * h
    for k in range(hi - lo):
        i = _row(lo, k)
        if st[i] >= ST_LEFT:
            continue
        fx = SF[0, i] + F[0, i]
        fy = SF[1, i] + F[1, i]
        fz = SF[2, i] + F[2, i]
        F[0, i] = fx
        F[1, i] = fy
        F[2, i] = fz
        T[0, i] = ST[0, i] + T[0, i]
        T[1, i] = ST[1, i] + T[1, i]
        T[2, i] = ST[2, i] + T[2, i]
        im = imass[i]
        for d in range(3):
            a = fx * im if d == 0 else (fy * im if d == 1 else fz * im - g)
            xn = 2.0 * pos[i, d] - prev[i, d] + h2 * a
            xnew[i, d] = xn
            vel[i, d] = (xn - pos[i, d]) / h
            if rot:
                omg[i, d] += h * trq[i, d] * inv_i[i]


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
    """The pair pass of the block of rows [lo, hi) (one thread: every row, lo = 0), as one loop over the
    entries of the packed half list (neighbours.pack_rows: row by row, each row's in order).

    First the block's cross phase: the entries (i, j) of the lower rows i < lo with a j in the block, in
    order, each pair's force added to row j as row i's own turn adds it (row i's own sum is its block's).
    Then the entries of the block's rows: each pair (i, j) once, its force summed into row i's pair sums
    (w.fl, w.tl, from zero) and, for j < hi, added straight to row j (a j >= hi is another block's: that
    block's cross phase adds it there); then the block's closing step (:func:`close_rows`). Every thread
    so writes only its own rows, and a pair across two blocks is evaluated by both (rows sorted in space
    keep those few). A row's sums add its pairs in the order a running sum over its row would: one loop
    over the entries gives the bits a loop per row gives, without a loop's start and end per row.
    """
    p, w = unowned_particles(p), unowned_work(w)
    rad, ovl = p.rad, w.ovl
    sf, stq = w.fl, w.tl  # the rows' pair sums, for close_rows (pass one is done with fl, tl by now)
    nb = w.nb.reshape(w.nb.size)
    nbs, nbi, nbmax = w.nbs, w.nbi, w.nbmax
    veval, weval = w.veval, w.weval
    for k in range(hi - lo):
        i = _row(lo, k)
        for x in range(3):
            sf[x, i] = 0.0
            stq[x, i] = 0.0
    # the cross phase from the first lower row whose list reaches into the block, then the block's own
    # entries, in one loop (one copy of the contact law to compile)
    first = lo
    for k in range(lo):
        if nbmax[k] >= lo:
            first = k
            break
    own_from = nbs[lo]
    for e in range(nbs[first], nbs[hi]):
        own = e >= own_from
        jj = nb[e]
        if not own and (jj < lo or jj >= hi):
            continue
        i = np.uint64(nbi[e])
        j = np.uint64(jj)
        ok, a, b, c, d, f, g, dl = pair_contact(i, j, p, veval, weval, w.cp, contact)
        if not ok:
            continue
        if own:
            ri = rad[i]
            sf[0, i] += a
            sf[1, i] += b
            sf[2, i] += c
            stq[0, i] += ri * d
            stq[1, i] += ri * f
            stq[2, i] += ri * g
            o = dl / ri
            if o > ovl[i]:
                ovl[i] = o
        if jj < hi:
            _add_to_row(j, (a, b, c), (d, f, g), dl, p, ovl)
    close_rows(lo, hi, p, w, solver, contact.rot)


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
        w.ref[0, i] = p.pos[i, 0]
        w.ref[1, i] = p.pos[i, 1]
        w.ref[2, i] = p.pos[i, 2]
    return 0


@njit(cache=True)
def row_constants(p, w, n, contact):
    """What a row's contacts need that depends only on the row and the contact laws, once per build (the
    build's sort reorders the rows): its wall damping coefficient (forces.wall_damping) into w.cw, its
    pair damping coefficient with a partner of its mass (forces.pair_damping) into w.cp."""
    for i in range(n):
        w.cw[i] = wall_damping(p.mass[i], contact)
        w.cp[i] = pair_damping(p.mass[i], contact)


@njit(cache=True, inline="always")
def _segment(t_mark, next_try, noz, h):
    """Steps from a boundary at t_mark [s] to the caller's next stop, as it counts them
    (tsm_sim.simulator.Simulator.advance), and whether that stop is a retry of the nozzle noz (Nozzle)."""
    t_try = max(noz.next_due, next_try)
    t_stop = min(noz.t_other, t_try)
    k = int(math.ceil((t_stop - t_mark) / h - 1e-9))
    return min(max(k, 1), noz.max_steps), t_try < noz.t_other


@njit(cache=True, nogil=True, inline="always")
def _build(crew, p, w, n, contact, solver, dims, counters):
    """A build, on every thread of the crew: thread 0 sorts the rows in space and sets their constants,
    then each thread fills the half list of its share of the rows. Returns False when it needed more
    room (counters' need_cells or need_width say how much; every thread then leaves the call)."""
    ctl = crew.ctl
    if crew.tid == 0:
        need = sort_for_build(p, w, n, solver, dims)
        for d in range(3):
            ctl[C_DIMS + d] = dims[d]
        if need > 0:
            counters[0].need_cells = need
            ctl[C_ABORT] = 1
        else:
            row_constants(p, w, n, contact)
    crew_barrier(ctl, crew.nthreads, crew.spins)
    if ctl[C_ABORT] != 0:
        return False
    for d in range(3):
        dims[d] = ctl[C_DIMS + d]
    lo = n * crew.tid // crew.nthreads
    hi = n * (crew.tid + 1) // crew.nthreads
    ctl[C_NEEDS + crew.tid] = fill_rows(lo, hi, p, w, dims, solver.skin)
    crew_barrier(ctl, crew.nthreads, crew.spins)
    need = 0
    for t in range(crew.nthreads):
        need = max(need, ctl[C_NEEDS + t])
    if need > w.nb.shape[1]:
        if crew.tid == 0:
            counters[0].need_width = need
        return False
    if crew.tid == 0:
        pack_rows(n, w)
    crew_barrier(ctl, crew.nthreads, crew.spins)
    return True


@njit(cache=True, nogil=True, inline="always")
def _pair_phase(lo, hi, one, p, w, contact, solver, crew):
    """The pair pass of the block [lo, hi) (the cross phase, then its rows), the step's closing barrier,
    and position Verlet's shift of the rows one = (lo1, hi1) that this thread's next pass one takes (after
    the barrier: other blocks read these positions before it; a thread's pass one reads only rows it
    shifted itself). Returns the busy cycles of the pair pass."""
    c0 = cycles()
    pair_rows(lo, hi, p, w, contact, solver)
    busy = cycles() - c0
    crew_barrier(crew.ctl, crew.nthreads, crew.spins)
    if solver.integrator != VELOCITY_VERLET:
        shift_rows(one[0], one[1], p, w)
    return busy


@njit(cache=True, nogil=True)
def run_chunk(crew, call, p, mach, vessel, contact, solver, ev, counters, w):
    """Advance the rows of ``p`` by up to call.nsteps steps of solver.dt from the time call.t0
    (tsm_sim.bundles.Call), as thread crew.tid of a crew of crew.nthreads (tsm_sim.crew; a crew of one is
    the one-thread engine, and tsm_sim.team runs the other threads of a larger one, each calling this with
    its own view of the crew).

    mach: the packed machine state (tsm_sim.kinematics); vessel, contact, solver: bundles; ev: the event
    log (a call stops early when fewer free entries than rows remain); counters: the COUNTERS record,
    filled; w: scratch (tsm_sim.bundles.new_work) for len(p.rad) rows. With velocity Verlet, p.frc and
    p.trq hold the forces of the current positions on return (the next call's first half kick uses them);
    position Verlet recomputes them. The call starts with a build unless counters' list_kept is 1 (the
    caller vouches that the last call's list still holds: tsm_sim.engine). A build that needs a wider
    list or a larger cell grid stops the call with need_width or need_cells set (the state is then
    mid-step: the caller restores it and repeats with more room).

    call.noz (tsm_sim.bundles.Nozzle): with tries > 0, the nsteps steps end at a retry of a blocked feed
    nozzle, and the call goes on from there as the caller would from its own stop: it tests the nozzle
    (tsm_sim.feed.first_fit) where the caller would, and while there is no room, and no event has come
    in the last stretch, steps on to the next retry, counting the steps and keeping the time as the
    caller does. It ends where the caller has something to do: room in the nozzle, an event, its next
    other stop, or the tries given used up. The counters say how many tries found no room and where the
    last boundary was. The steps are those the caller's own calls would make, to the last bit.

    On a crew of several threads each step runs as the module docstring says, block by block: pass one
    of the thread's rows (barrier); thread 0 collects the events; a build when a row moved half the skin
    (thread 0 sorts, barrier, every thread fills its rows, barrier); the pair pass of the thread's block,
    its cross phase first (:func:`pair_rows`; barrier); position Verlet's shift. A
    blocked nozzle's retry is a phase of its own between two barriers: every thread tests the same rows
    and gets the same answer. The blocks are re-balanced every step from the threads' busy cycles
    (tsm_sim.crew.balance; every thread computes the same bounds from the same shared numbers); pass one,
    whose rows are independent, has bounds of its own, balanced on its own cycles.
    """
    p, w, ev, vessel = unowned_particles(p), unowned_work(w), unowned_events(ev), unowned_vessel(vessel)
    nsteps, t0, noz = call.nsteps, call.t0, call.noz
    ctl, share, rate_kept = unowned(crew.ctl), unowned(crew.share), unowned(crew.rate)
    tid = crew.tid
    nthreads = crew.nthreads
    spins = crew.spins
    n = p.rad.shape[0]
    c = counters[0]
    if tid == 0:  # the call's counters and per-row maxima start from zero (the others wait below)
        c.steps = 0
        c.rebuilds = 0
        c.need_width = 0
        c.need_cells = 0
        ctl[C_ABORT] = 0
        for i in range(n):
            w.ovl[i] = 0.0
            w.evc[i] = EV_NONE
    crew_barrier(ctl, nthreads, spins)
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
    build = c.list_kept == 0
    done = 0
    rebuilds = 0
    busy = 0
    aborted = False
    # the nozzle's retries: the step and time of the last boundary, the end of the stretch to the next
    end = nsteps
    fold = noz.tries > 0
    t_mark = t0
    s_mark = 0
    tries = 0
    next_try = noz.next_try
    s = 0
    pair_due = False  # step s - 1's pair phase is still to run (after the build its pass one called for)
    while True:
        lo = bnd[tid]
        hi = bnd[tid + 1]
        if build:
            if not _build(crew, p, w, n, contact, solver, dims, counters):
                aborted = True
                break
            rebuilds += 1
            build = False
        if pair_due:
            busy += _pair_phase(lo, hi, (bnd1[tid], bnd1[tid + 1]), p, w, contact, solver, crew)
            done += 1
            pair_due = False
        if s == end:  # a stop of the caller's: the end, or a retry of the nozzle the caller would make here
            if not fold or ev.n[0] > 0:  # ev.n changes only in thread 0's event phase, between barriers
                break
            t_mark = t_mark + (s - s_mark) * h
            s_mark = s
            if t_mark >= noz.t_quit:
                break
            if t_mark + 1e-12 >= next_try:
                if tries == noz.tries:
                    break
                crew_barrier(ctl, nthreads, spins)
                room = first_fit(p.pos.T, p.rad, p.st, noz.r, noz.u[tries], noz.lift, noz.spread, noz.z0) >= 0
                crew_barrier(ctl, nthreads, spins)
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
        # time at which pass one evaluates the machine: after the drift (VV) or now (PV)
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
        crew_barrier(ctl, nthreads, spins)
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
        elif nthreads > 1:
            balance(bnd, rate, ctl, C_BUSY + par, nthreads, n)
            balance(bnd1, rate1, ctl, C_BUSY_ONE + par, nthreads, n)
        pair_due = True
    crew_barrier(ctl, nthreads, spins)
    if tid == 0:
        if not aborted:
            _finish(n, p, w, counters, done)
            c.rebuilds = rebuilds
            c.tries = tries
            c.t_mark = t_mark
            c.s_mark = s_mark
            c.next_try = next_try
        for t in range(nthreads + 1):  # the bounds for the next call (the others have read them)
            share[t] = bnd[t]
        for t in range(nthreads):
            rate_kept[t] = rate[t]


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
    z3, z1 = np.zeros((n, 3), order="F"), np.zeros(n)
    p = Particles(
        np.array(pos, dtype=np.float64, order="F"),
        np.array(vel, dtype=np.float64, order="F"),
        np.array(omg, dtype=np.float64, order="F"),
        z3.copy(order="F"),
        z3.copy(order="F"),
        z3.copy(order="F"),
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
        w.veval[:] = p.vel.T
        w.weval[:] = p.omg.T
        q = Particles(*(a.copy(order="K") for a in p))
        dims = np.ones(3, np.int64)
        need = sort_for_build(q, w, n, still, dims)
        if need:
            cells = need
            continue
        need = fill_list(q, w, n, dims, still.skin)
        if need > width:
            width = need
            continue
        break
    row_constants(q, w, n, contact)
    pair_rows(0, n, q, w, contact, still)
    frc, trq = np.empty((n, 3)), np.empty((n, 3))
    frc[q.pid] = q.frc
    trq[q.pid] = q.trq
    return frc, trq
