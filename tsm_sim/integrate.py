"""Time integration (paper Eq. 22): velocity Verlet (default) and the paper's position Verlet.

One call of :func:`run_chunk` advances the whole particle set by many steps inside compiled code.
Each step is two parallel passes over the particles, both race-free (particle i writes only row i):

1. kick-drift (velocity Verlet) or velocity estimate (position Verlet), then the machine contacts of
   i in the vessel frame K_l (Eq. 8-10: q_l = A (q_g - r), v_l = A (v_g - dr/dt) + dA/dt (q_g - r)),
   transformed back with A^T. State changes (deck crossing, exit, lost) happen here, flagged per
   particle and collected serially afterwards in event order.
2. pair contacts from the Verlet list, then the closing kick (velocity Verlet) or the position update
   x_(n+1) = 2 x_n - x_(n-1) + h^2 a_n (position Verlet). On one thread this pass is a serial sweep that
   evaluates each pair once and hands the mirrored result to the partner's row (Newton's third law,
   _pass_two_serial); each row is still summed in its own order, so both ways give the same bits.

Velocity-dependent forces (damping, friction) need a velocity at the force time. Velocity Verlet uses
the prediction v_(n+1) ~ v_(n+1/2) + h/2 a_n (second order); position Verlet uses the paper's
backward difference (x_n - x_(n-1)) / h (first order in the damping term). The accuracy benchmark
compares the two.
"""
import math

import numpy as np
from numba import njit, prange

from .forces import (P_DT, P_G, P_KP, P_LIMIT, P_MUP, P_RMAX, P_ROT, P_SKIN, P_VREG, machine_contact,
                     neighbour_contact, pair_force_on, pair_law, particle_law)
from .geometry import EV_LOST_NAN, EV_NONE, ST_FALLING, ST_LEFT, ST_LOST
from .kinematics import machine_at
from .neighbours import build_neighbours, mirror_slots

INTEGRATOR_VELOCITY_VERLET = 0
INTEGRATOR_POSITION_VERLET = 1

# stats vector written by run_chunk
S_STEPS = 0        # steps done in this call
S_REBUILDS = 1     # neighbour-list builds in this call
S_MAX_OVERLAP = 2  # largest overlap / radius seen in this call
S_PAIR_SLOTS = 3   # neighbour-list entries at the last build
S_MAX_OVERLAP_AT = 4  # working-array index of the particle with that largest overlap
S_SIZE = 5


@njit(cache=True, inline="always")
def frame_is_still(r, A, rd, Ad, wl):
    """True when K_l = K_g exactly (A = I; r, dr/dt, dA/dt, w_l = 0): a vessel at rest, untilted."""
    for a in range(3):
        if r[a] != 0.0 or rd[a] != 0.0 or wl[a] != 0.0:
            return False
        for b in range(3):
            if A[a, b] != (1.0 if a == b else 0.0) or Ad[a, b] != 0.0:
                return False
    return True


@njit(cache=True, inline="always")
def _machine_pass_one(i, pos, vv, ww, rad, mass, lev, st, r, A, rd, Ad, wl, still, geo, prm):
    """Transform particle i to K_l, apply machine contacts, return K_g force/torque and new state.

    ``still`` (frame_is_still) skips the transforms, which are then the identity.
    """
    if still:
        x = pos[i, 0]
        y = pos[i, 1]
        z = pos[i, 2]
        vx = vv[i, 0]
        vy = vv[i, 1]
        vz = vv[i, 2]
        wx = ww[i, 0]
        wy = ww[i, 1]
        wz = ww[i, 2]
    else:
        qx = pos[i, 0] - r[0]
        qy = pos[i, 1] - r[1]
        qz = pos[i, 2] - r[2]
        ux = vv[i, 0] - rd[0]
        uy = vv[i, 1] - rd[1]
        uz = vv[i, 2] - rd[2]
        x = A[0, 0] * qx + A[0, 1] * qy + A[0, 2] * qz
        y = A[1, 0] * qx + A[1, 1] * qy + A[1, 2] * qz
        z = A[2, 0] * qx + A[2, 1] * qy + A[2, 2] * qz
        vx = A[0, 0] * ux + A[0, 1] * uy + A[0, 2] * uz + Ad[0, 0] * qx + Ad[0, 1] * qy + Ad[0, 2] * qz
        vy = A[1, 0] * ux + A[1, 1] * uy + A[1, 2] * uz + Ad[1, 0] * qx + Ad[1, 1] * qy + Ad[1, 2] * qz
        vz = A[2, 0] * ux + A[2, 1] * uy + A[2, 2] * uz + Ad[2, 0] * qx + Ad[2, 1] * qy + Ad[2, 2] * qz
        ox = ww[i, 0]
        oy = ww[i, 1]
        oz = ww[i, 2]
        wx = A[0, 0] * ox + A[0, 1] * oy + A[0, 2] * oz - wl[0]
        wy = A[1, 0] * ox + A[1, 1] * oy + A[1, 2] * oz - wl[1]
        wz = A[2, 0] * ox + A[2, 1] * oy + A[2, 2] * oz - wl[2]
    fx, fy, fz, tx, ty, tz, kk, s, ev, ovl = machine_contact(x, y, z, vx, vy, vz, wx, wy, wz,
                                                             rad[i], mass[i], lev[i], st[i], geo, prm)
    if still:
        return fx, fy, fz, tx, ty, tz, kk, s, ev, ovl, x, y, z
    gx = A[0, 0] * fx + A[1, 0] * fy + A[2, 0] * fz
    gy = A[0, 1] * fx + A[1, 1] * fy + A[2, 1] * fz
    gz = A[0, 2] * fx + A[1, 2] * fy + A[2, 2] * fz
    hx = A[0, 0] * tx + A[1, 0] * ty + A[2, 0] * tz
    hy = A[0, 1] * tx + A[1, 1] * ty + A[2, 1] * tz
    hz = A[0, 2] * tx + A[1, 2] * ty + A[2, 2] * tz
    return gx, gy, gz, hx, hy, hz, kk, s, ev, ovl, x, y, z


@njit(cache=True, inline="always")
def _pass_one_at(i, integrator, pos, vel, omg, frc, trq, prev, veval, weval, rad, mass, imass, inv_i, lev, st, ref,
                 evc, evx, ovl, r, A, rd, Ad, wl, still, geo, prm):
    """Pass one for active particle i; returns (1 if it flagged an event, 1 if it moved past skin/2).

    (At most 30 arguments: Python compiles a longer call as f(*args), which numba cannot inline.)
    """
    h = prm[P_DT]
    hh = 0.5 * h
    g = prm[P_G]
    rot = prm[P_ROT] > 0.5
    vv = integrator == INTEGRATOR_VELOCITY_VERLET
    half2 = 0.25 * prm[P_SKIN] * prm[P_SKIN]
    moved = 0
    if vv:
        im = imass[i]
        ax = frc[i, 0] * im
        ay = frc[i, 1] * im
        az = frc[i, 2] * im - g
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
            ii = inv_i[i]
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
    veval[i, 0] = ex
    veval[i, 1] = ey
    veval[i, 2] = ez
    weval[i, 0] = wx
    weval[i, 1] = wy
    weval[i, 2] = wz
    dx = px - ref[i, 0]
    dy = py - ref[i, 1]
    dz = pz - ref[i, 2]
    if dx * dx + dy * dy + dz * dz > half2:
        moved += 1
    fin = (math.isfinite(px) & math.isfinite(py) & math.isfinite(pz) & math.isfinite(ex) & math.isfinite(ey)
           & math.isfinite(ez) & math.isfinite(wx) & math.isfinite(wy) & math.isfinite(wz))
    if not fin:
        st[i] = ST_LOST
        evc[i] = EV_LOST_NAN
        return 1, moved
    gx, gy, gz, hx, hy, hz, kk, s, ev, o, x, y, z = _machine_pass_one(
        i, pos, veval, weval, rad, mass, lev, st, r, A, rd, Ad, wl, still, geo, prm)
    frc[i, 0] = gx
    frc[i, 1] = gy
    frc[i, 2] = gz
    trq[i, 0] = hx
    trq[i, 1] = hy
    trq[i, 2] = hz
    lev[i] = kk
    st[i] = s
    if o > ovl[i]:
        ovl[i] = o
    if ev != EV_NONE:
        evc[i] = ev
        evx[i, 0] = x
        evx[i, 1] = y
        evx[i, 2] = z
        return 1, moved
    return 0, moved


@njit(cache=True, parallel=True)
def _pass_one(n, integrator, pos, vel, omg, frc, trq, prev, veval, weval, rad, mass, imass, inv_i, lev, st,
              ref, evc, evx, ovl, r, A, rd, Ad, wl, still, geo, prm):
    """First pass of a step; returns (number of events flagged, number of particles past skin/2).

    imass = 1 / mass (N,) [1/kg]. The arithmetic is written out per component, in the same order as the
    per-dimension loops it replaced, so results are unchanged to the last bit.
    """
    nev = 0
    moved = 0
    for i in prange(n):
        if st[i] >= ST_LEFT:
            continue
        a, b = _pass_one_at(i, integrator, pos, vel, omg, frc, trq, prev, veval, weval, rad, mass, imass, inv_i, lev,
                            st, ref, evc, evx, ovl, r, A, rd, Ad, wl, still, geo, prm)
        nev += a
        moved += b
    return nev, moved


@njit(cache=True, inline="always")
def _close_step(i, vv, rot, h, hh, h2, g, fx, fy, fz, tx, ty, tz, o, pos, vel, omg, frc, trq, prev, xnew, imass,
                inv_i, ovl):
    """Add the pair sums to particle i's machine force and torque, then kick (VV) or update x (PV)."""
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
    if o > ovl[i]:
        ovl[i] = o
    im = imass[i]
    ax = fx * im
    ay = fy * im
    az = fz * im - g
    if vv:
        vel[i, 0] += hh * ax
        vel[i, 1] += hh * ay
        vel[i, 2] += hh * az
        if rot:
            ii = inv_i[i]
            omg[i, 0] += hh * tx * ii
            omg[i, 1] += hh * ty * ii
            omg[i, 2] += hh * tz * ii
    else:
        for d in range(3):
            a = ax if d == 0 else (ay if d == 1 else az)
            xn = 2.0 * pos[i, d] - prev[i, d] + h2 * a
            xnew[i, d] = xn
            vel[i, d] = (xn - pos[i, d]) / h
            if rot:
                omg[i, d] += h * trq[i, d] * inv_i[i]


@njit(cache=True, parallel=True)
def _pass_two(n, integrator, pos, vel, omg, frc, trq, prev, xnew, veval, weval, rad, mass, imass, inv_i, lev, st,
              nb, nbc, ovl, prm):
    """Second pass, parallel: pair forces from the full list, then the closing kick or the position-Verlet
    update (imass = 1 / mass)."""
    h = prm[P_DT]
    hh = 0.5 * h
    h2 = h * h
    g = prm[P_G]
    rot = prm[P_ROT] > 0.5
    vv = integrator == INTEGRATOR_VELOCITY_VERLET
    for i in prange(n):
        if st[i] >= ST_LEFT:
            continue
        fx, fy, fz, tx, ty, tz, o = pair_force_on(i, pos, veval, weval, rad, mass, lev, st, nb, nbc, prm)
        _close_step(i, vv, rot, h, hh, h2, g, fx, fy, fz, tx, ty, tz, o, pos, vel, omg, frc, trq, prev, xnew,
                    imass, inv_i, ovl)


@njit(cache=True)
def _pass_two_serial(n, integrator, pos, vel, omg, frc, trq, prev, xnew, veval, weval, rad, mass, imass, inv_i,
                     lev, st, nb, nbc, mate, pbuf, pstamp, stamp, ovl, prm):
    """Second pass on one thread, each pair evaluated once (Newton's third law), bitwise as _pass_two.

    The sweep runs in increasing i. A neighbour j > i is evaluated in i's turn; on contact its mirror
    (-F, e, overlap; pair_law mirrors exactly) goes to j's slot mate[i, q] (where i sits in j's row) of
    pbuf (N, width, 7), stamped with ``stamp``. A neighbour j < i was evaluated in j's turn: its slot is
    read if stamped this step. Each row is still summed in its own order with the values the full list
    would compute, so the sums are identical, with half the contact evaluations.

    The loops are written out here rather than through helpers taking arrays: inlined into a serial
    function those cost reference counting on every iteration (a parallel loop body has none). The same
    row, restricted to a block, is _sweep_row (the thread team's); this sweep written as a loop over it
    with unowned arrays gave the same bits but ran about 5 % slower (box scene, one thread, measured
    side by side).
    """
    h = prm[P_DT]
    hh = 0.5 * h
    h2 = h * h
    g = prm[P_G]
    rot = prm[P_ROT] > 0.5
    vv = integrator == INTEGRATOR_VELOCITY_VERLET
    k = prm[P_KP]
    law = particle_law(prm)
    mu = prm[P_MUP]
    vreg = prm[P_VREG]
    limit = prm[P_LIMIT] > 0.5
    for i in range(n):
        if st[i] >= ST_LEFT:
            continue
        fx = fy = fz = tx = ty = tz = 0.0
        o = 0.0
        ri = rad[i]
        mi = mass[i]
        xi = pos[i, 0]
        yi = pos[i, 1]
        zi = pos[i, 2]
        li = lev[i]
        fall_i = st[i] == ST_FALLING
        for q in range(nbc[i]):
            j = nb[i, q]
            if j < i:
                if pstamp[i, q] != stamp:
                    continue
                a = pbuf[i, q, 0]
                b = pbuf[i, q, 1]
                cc = pbuf[i, q, 2]
                e = pbuf[i, q, 3]
                f = pbuf[i, q, 4]
                gg = pbuf[i, q, 5]
                dl = pbuf[i, q, 6]
            else:
                dx = xi - pos[j, 0]
                dy = yi - pos[j, 1]
                dz = zi - pos[j, 2]
                rs = ri + rad[j]
                d2 = dx * dx + dy * dy + dz * dz
                if d2 >= rs * rs or st[j] >= ST_LEFT or (lev[j] != li and not fall_i and st[j] != ST_FALLING):
                    continue
                ok, a, b, cc, e, f, gg, dl = pair_law(
                    dx, dy, dz, d2, rs, mi, mass[j],
                    veval[i, 0] - veval[j, 0], veval[i, 1] - veval[j, 1], veval[i, 2] - veval[j, 2],
                    ri * weval[i, 0] + rad[j] * weval[j, 0], ri * weval[i, 1] + rad[j] * weval[j, 1],
                    ri * weval[i, 2] + rad[j] * weval[j, 2], k, law, mu, vreg, limit, rot)
                if not ok:
                    continue
                m = mate[i, q]
                if m >= 0:
                    pbuf[j, m, 0] = -a
                    pbuf[j, m, 1] = -b
                    pbuf[j, m, 2] = -cc
                    pbuf[j, m, 3] = e
                    pbuf[j, m, 4] = f
                    pbuf[j, m, 5] = gg
                    pbuf[j, m, 6] = dl
                    pstamp[j, m] = stamp
            fx += a
            fy += b
            fz += cc
            tx += ri * e
            ty += ri * f
            tz += ri * gg
            o = max(o, dl / ri)
        # the closing step of _close_step, written out (see the docstring)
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
        if o > ovl[i]:
            ovl[i] = o
        im = imass[i]
        ax = fx * im
        ay = fy * im
        az = fz * im - g
        if vv:
            vel[i, 0] += hh * ax
            vel[i, 1] += hh * ay
            vel[i, 2] += hh * az
            if rot:
                ii = inv_i[i]
                omg[i, 0] += hh * tx * ii
                omg[i, 1] += hh * ty * ii
                omg[i, 2] += hh * tz * ii
        else:
            for d in range(3):
                a = ax if d == 0 else (ay if d == 1 else az)
                xn = 2.0 * pos[i, d] - prev[i, d] + h2 * a
                xnew[i, d] = xn
                vel[i, d] = (xn - pos[i, d]) / h
                if rot:
                    omg[i, d] += h * trq[i, d] * inv_i[i]


@njit(cache=True, inline="always")
def _put_slot(pbuf, pstamp, j, m, a, b, cc, e, f, gg, dl, stamp):
    """Pair slot (j, m) = (a, b, cc, e, f, gg, dl), stamped with this step's ``stamp`` (for the row helpers
    of the parallel passes and the team; the serial sweep writes its slots out, see _pass_two_serial)."""
    pbuf[j, m, 0] = a
    pbuf[j, m, 1] = b
    pbuf[j, m, 2] = cc
    pbuf[j, m, 3] = e
    pbuf[j, m, 4] = f
    pbuf[j, m, 5] = gg
    pbuf[j, m, 6] = dl
    pstamp[j, m] = stamp


@njit(cache=True, inline="always")
def _sweep_row(i, hi, vv, pos, vel, omg, frc, trq, prev, xnew, veval, weval, rad, mass, imass, inv_i, lev, st, nb,
               nbc, mate, pbuf, pstamp, stamp, ovl, prm):
    """Row i of the one-writer sweep over a block of rows ending at hi, then its closing step (_close_step).

    A neighbour i < j < hi is evaluated here (neighbour_contact) and its mirror goes to j's slot
    mate[i, q]; any other neighbour (below i, or outside [lo, hi)) is read from i's own slot when stamped
    this step: j < i wrote it in its own turn, a neighbour of another block was evaluated beforehand
    (the thread team's cross phase). With hi = n this is _pass_two_serial's row, so the sums have
    the same values in the same order. Returns the new x of position Verlet through xnew only.
    """
    h = prm[P_DT]
    hh = 0.5 * h
    h2 = h * h
    g = prm[P_G]
    rot = prm[P_ROT] > 0.5
    k = prm[P_KP]
    law = particle_law(prm)
    mu = prm[P_MUP]
    vreg = prm[P_VREG]
    limit = prm[P_LIMIT] > 0.5
    fx = fy = fz = tx = ty = tz = 0.0
    o = 0.0
    ri = rad[i]
    mi = mass[i]
    xi = pos[i, 0]
    yi = pos[i, 1]
    zi = pos[i, 2]
    li = lev[i]
    fall_i = st[i] == ST_FALLING
    span = np.uint64(hi - i - 1)
    for q in range(nbc[i]):
        j = nb[i, q]
        if np.uint64(j - i - 1) >= span:     # j < i or j >= hi in one unsigned test (measured 7 % faster)
            if pstamp[i, q] != stamp:
                continue
            a = pbuf[i, q, 0]
            b = pbuf[i, q, 1]
            cc = pbuf[i, q, 2]
            e = pbuf[i, q, 3]
            f = pbuf[i, q, 4]
            gg = pbuf[i, q, 5]
            dl = pbuf[i, q, 6]
        else:
            ok, a, b, cc, e, f, gg, dl = neighbour_contact(i, j, xi, yi, zi, ri, mi, li, fall_i, pos, veval, weval,
                                                           rad, mass, lev, st, k, law, mu, vreg, limit, rot)
            if not ok:
                continue
            m = mate[i, q]
            if m >= 0:
                _put_slot(pbuf, pstamp, j, m, -a, -b, -cc, e, f, gg, dl, stamp)
        fx += a
        fy += b
        fz += cc
        tx += ri * e
        ty += ri * f
        tz += ri * gg
        o = max(o, dl / ri)
    _close_step(i, vv, rot, h, hh, h2, g, fx, fy, fz, tx, ty, tz, o, pos, vel, omg, frc, trq, prev, xnew, imass,
                inv_i, ovl)


@njit(cache=True, inline="always")
def _pair_half_row(i, jlo, jhi, pos, veval, weval, rad, mass, lev, st, nb, nbc, mate, pbuf, pstamp, stamp, k, law,
                   mu, vreg, limit, rot):
    """Row i of _pair_half: its neighbours jlo <= j < jhi (jlo > i), each result to slot (i, q) and the mirror
    to j's slot."""
    ri = rad[i]
    mi = mass[i]
    xi = pos[i, 0]
    yi = pos[i, 1]
    zi = pos[i, 2]
    li = lev[i]
    fall_i = st[i] == ST_FALLING
    for q in range(nbc[i]):
        j = nb[i, q]
        if j < jlo or j >= jhi:
            continue
        ok, a, b, cc, e, f, gg, dl = neighbour_contact(i, j, xi, yi, zi, ri, mi, li, fall_i, pos, veval, weval,
                                                       rad, mass, lev, st, k, law, mu, vreg, limit, rot)
        if not ok:
            continue
        _put_slot(pbuf, pstamp, i, q, a, b, cc, e, f, gg, dl, stamp)
        m = mate[i, q]
        if m >= 0:
            _put_slot(pbuf, pstamp, j, m, -a, -b, -cc, e, f, gg, dl, stamp)


@njit(cache=True, parallel=True)
def _pair_half(n, pos, veval, weval, rad, mass, lev, st, nb, nbc, mate, pbuf, pstamp, stamp, prm):
    """Parallel pair evaluation, each pair once: row i evaluates its neighbours j > i and writes the result
    to its own slot (i, q) and the mirror (-F, e, overlap) to j's slot mate[i, q], both stamped. Every slot
    has exactly one writer (the pair's lower index), so the threads never race; _pass_two_sums adds them up."""
    k = prm[P_KP]
    law = particle_law(prm)
    mu = prm[P_MUP]
    vreg = prm[P_VREG]
    limit = prm[P_LIMIT] > 0.5
    rot = prm[P_ROT] > 0.5
    for i in prange(n):
        if st[i] >= ST_LEFT:
            continue
        _pair_half_row(i, i + 1, n, pos, veval, weval, rad, mass, lev, st, nb, nbc, mate, pbuf, pstamp, stamp, k,
                       law, mu, vreg, limit, rot)


@njit(cache=True, inline="always")
def _sums_row(i, vv, rot, h, hh, h2, g, pos, vel, omg, frc, trq, prev, xnew, rad, imass, inv_i, nbc, pbuf, pstamp,
              stamp, ovl):
    """Row i of _pass_two_sums: its stamped slots in list order, then the closing step."""
    fx = fy = fz = tx = ty = tz = 0.0
    o = 0.0
    ri = rad[i]
    for q in range(nbc[i]):
        if pstamp[i, q] != stamp:
            continue
        fx += pbuf[i, q, 0]
        fy += pbuf[i, q, 1]
        fz += pbuf[i, q, 2]
        tx += ri * pbuf[i, q, 3]
        ty += ri * pbuf[i, q, 4]
        tz += ri * pbuf[i, q, 5]
        o = max(o, pbuf[i, q, 6] / ri)
    _close_step(i, vv, rot, h, hh, h2, g, fx, fy, fz, tx, ty, tz, o, pos, vel, omg, frc, trq, prev, xnew,
                imass, inv_i, ovl)


@njit(cache=True, parallel=True)
def _pass_two_sums(n, integrator, pos, vel, omg, frc, trq, prev, xnew, rad, imass, inv_i, st, nbc, pbuf, pstamp,
                   stamp, ovl, prm):
    """Second half of the parallel pair pass: each row sums its stamped slots in list order (the same
    values and order as the full list, so the same bits), then the closing kick or position update."""
    h = prm[P_DT]
    hh = 0.5 * h
    h2 = h * h
    g = prm[P_G]
    rot = prm[P_ROT] > 0.5
    vv = integrator == INTEGRATOR_VELOCITY_VERLET
    for i in prange(n):
        if st[i] >= ST_LEFT:
            continue
        _sums_row(i, vv, rot, h, hh, h2, g, pos, vel, omg, frc, trq, prev, xnew, rad, imass, inv_i, nbc, pbuf,
                  pstamp, stamp, ovl)


@njit(cache=True, parallel=True)
def _shift_positions(n, pos, prev, xnew, st):
    for i in prange(n):
        if st[i] >= ST_LEFT:
            continue
        for d in range(3):
            prev[i, d] = pos[i, d]
            pos[i, d] = xnew[i, d]


@njit(cache=True)
def _ordered_buffers(nb, nbc, n, serial, pbuf, pstamp):
    """Mirror slots and pair buffers of pair_force_ordered for a new list (empty when not serial).

    The buffers are kept while the row width is unchanged: a slot counts only with this step's stamp, and
    stamps grow through a run_chunk call, so entries of an older list are never read.
    """
    if not serial:
        return np.zeros((0, 0), np.int32), pbuf, pstamp
    w = nb.shape[1]
    if pbuf.shape[0] != n or pbuf.shape[1] != w:
        pbuf = np.empty((n, w, 7))
        pstamp = np.zeros((n, w), np.int64)
    return mirror_slots(nb, nbc, n), pbuf, pstamp


@njit(cache=True, inline="always")
def collect_events(n, tm, evc, evx, pid, lev, ev_kind, ev_pid, ev_lev, ev_t, ev_pos, ev_n):
    """Append the events flagged in pass one (evc[i] != EV_NONE) to ev_* in row order, at time tm, and
    clear the flags."""
    for i in range(n):
        if evc[i] != EV_NONE:
            k = ev_n[0]
            ev_kind[k] = evc[i]
            ev_pid[k] = pid[i]
            ev_lev[k] = lev[i]
            ev_t[k] = tm
            ev_pos[k, 0] = evx[i, 0]
            ev_pos[k, 1] = evx[i, 1]
            ev_pos[k, 2] = evx[i, 2]
            ev_n[0] = k + 1
            evc[i] = EV_NONE


@njit(cache=True)
def run_chunk(nsteps, t0, integrator, pos, vel, omg, frc, trq, prev, rad, mass, inv_i, lev, st, pid,
              mach, geo, prm, ev_kind, ev_pid, ev_lev, ev_t, ev_pos, ev_n, stats, nb_width, serial=False,
              halved=True):
    """Advance the first ``len(rad)`` particles by up to ``nsteps`` steps of prm[P_DT] from time t0.

    Arrays (N = number of working particles): pos, vel, omg, frc, trq, prev (N, 3) float64 in K_g
    [m, m/s, rad/s, N, N m, m]; rad [m], mass [kg], inv_i = 1/I [1/(kg m^2)] (N,); lev (0-based level),
    st (state ST_*), pid (particle id) (N,) int64. mach: packed machine state (tsm_sim.kinematics);
    geo: per-level table (tsm_sim.geometry); prm: parameter vector (tsm_sim.forces).
    Events (crossings, exits, lost) are appended to ev_* (capacity len(ev_t)); the call returns early
    when fewer than N free slots remain. With velocity Verlet, frc/trq hold the forces of the current
    positions on return (the next call's first half kick uses them); position Verlet recomputes them.
    serial: True when numba runs on one thread: the pair pass then evaluates each pair once, in a serial
    sweep (_pass_two_serial). Otherwise halved (the default) evaluates each pair once in parallel
    (_pair_half, then _pass_two_sums adds each row up); halved=False evaluates each pair from both sides
    (_pass_two, the full list, no pair buffers). All three give the same result to the last bit.

    Returns:
        the neighbour-list width to use next time; stats[S_*] are filled.
    """
    n = rad.shape[0]
    h = prm[P_DT]
    skin = prm[P_SKIN]
    rmax = prm[P_RMAX]
    veval = np.empty((n, 3))
    weval = np.empty((n, 3))
    xnew = np.empty((n, 3))
    evc = np.zeros(n, dtype=np.int64)
    evx = np.zeros((n, 3))
    ovl = np.zeros(n)
    imass = 1.0 / mass
    r = np.empty(3)
    A = np.empty((3, 3))
    rd = np.empty(3)
    Ad = np.empty((3, 3))
    wl = np.empty(3)
    ref = pos.copy()
    nb, nbc = build_neighbours(pos, rad, st, n, skin, rmax, nb_width)
    # serial (numba on one thread): each pair once through the mirror slots, same bits as the parallel loop
    buffered = serial or halved
    mate, pbuf, pstamp = _ordered_buffers(nb, nbc, n, buffered, np.empty((0, 0, 7)), np.zeros((0, 0), np.int64))
    rebuilds = 1
    cap = ev_t.shape[0]
    done = 0
    for s in range(nsteps):
        if ev_n[0] + n > cap:
            break
        # time at which pass one evaluates the machine: after the drift (VV) or now (PV)
        if integrator == INTEGRATOR_VELOCITY_VERLET:
            tm = t0 + (s + 1) * h
        else:
            tm = t0 + s * h
        machine_at(mach, tm, r, A, rd, Ad, wl)
        still = frame_is_still(r, A, rd, Ad, wl)
        nev, moved = _pass_one(n, integrator, pos, vel, omg, frc, trq, prev, veval, weval, rad, mass, imass,
                               inv_i, lev, st, ref, evc, evx, ovl, r, A, rd, Ad, wl, still, geo, prm)
        if nev > 0:
            collect_events(n, tm, evc, evx, pid, lev, ev_kind, ev_pid, ev_lev, ev_t, ev_pos, ev_n)
        if moved > 0:
            nb, nbc = build_neighbours(pos, rad, st, n, skin, rmax, nb.shape[1])
            mate, pbuf, pstamp = _ordered_buffers(nb, nbc, n, buffered, pbuf, pstamp)
            ref[:, :] = pos
            rebuilds += 1
        if serial:
            _pass_two_serial(n, integrator, pos, vel, omg, frc, trq, prev, xnew, veval, weval, rad, mass, imass,
                             inv_i, lev, st, nb, nbc, mate, pbuf, pstamp, s + 1, ovl, prm)
        elif halved:
            _pair_half(n, pos, veval, weval, rad, mass, lev, st, nb, nbc, mate, pbuf, pstamp, s + 1, prm)
            _pass_two_sums(n, integrator, pos, vel, omg, frc, trq, prev, xnew, rad, imass, inv_i, st, nbc, pbuf,
                           pstamp, s + 1, ovl, prm)
        else:
            _pass_two(n, integrator, pos, vel, omg, frc, trq, prev, xnew, veval, weval, rad, mass, imass, inv_i,
                      lev, st, nb, nbc, ovl, prm)
        if integrator == INTEGRATOR_POSITION_VERLET:
            _shift_positions(n, pos, prev, xnew, st)
        done += 1
    mo = 0.0
    imo = -1
    for i in range(n):
        if ovl[i] > mo:
            mo = ovl[i]
            imo = i
    slots = 0
    for i in range(n):
        slots += nbc[i]
    stats[0] = done
    stats[1] = rebuilds
    stats[2] = mo
    stats[3] = slots
    stats[4] = imo
    return nb.shape[1]


@njit(cache=True, parallel=True)
def _pair_pass(n, pos, vel, omg, rad, mass, lev, st, nb, nbc, prm, frc, trq):
    for i in prange(n):
        if st[i] >= ST_LEFT:
            continue
        fx, fy, fz, tx, ty, tz, o = pair_force_on(i, pos, vel, omg, rad, mass, lev, st, nb, nbc, prm)
        frc[i, 0] = fx
        frc[i, 1] = fy
        frc[i, 2] = fz
        trq[i, 0] = tx
        trq[i, 1] = ty
        trq[i, 2] = tz


@njit(cache=True)
def pair_forces(pos, vel, omg, rad, mass, lev, st, prm):
    """Pair contact forces [N] and torques [N m] (N, 3) on every particle, for tests and benchmarks."""
    n = rad.shape[0]
    nb, nbc = build_neighbours(pos, rad, st, n, prm[P_SKIN], prm[P_RMAX], 32)
    frc = np.zeros((n, 3))
    trq = np.zeros((n, 3))
    _pair_pass(n, pos, vel, omg, rad, mass, lev, st, nb, nbc, prm, frc, trq)
    return frc, trq
