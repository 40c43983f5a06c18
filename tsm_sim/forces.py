"""Forces on one particle: pair contacts in K_g, machine contacts in K_l (paper Eq. 2-5, 17-21).

Both call the same contact law (tsm_sim.contact) through :func:`apply_contact`. Every physical value comes
in through the bundles of tsm_sim.bundles (Contact, Vessel) or the geometry table; a particle's
position, velocity and spin travel as 3-tuples, which cost nothing once inlined.
"""

import math

from numba import njit

from .bundles import SHAPE_BOX
from .contact import damping_law_coefficient, friction_scale, normal_force
from .geometry import (
    EV_CROSS,
    EV_EXIT,
    EV_LOST_CEILING,
    EV_LOST_DECK,
    EV_LOST_FLOOR,
    EV_LOST_LID,
    EV_LOST_WALL,
    EV_NONE,
    G_R,
    G_W,
    G_Z,
    ST_FALLING,
    ST_LEFT,
    ST_LOST,
    ST_NORMAL,
    hole_at,
    hole_passes,
    reduced_hole_passes,
)

ZERO6 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


@njit(cache=True, inline="always")
def apply_contact(n, vn, delta, v, w, rad, law, contact):
    """Force and torque on a sphere from one contact.

    Args:
        n: unit normal (3-tuple) from the other body to the sphere's centre; vn: v . n, the normal
        relative velocity [m/s] (the spin adds nothing along n: (w x n) . n = 0); the caller forms it
        from the unnormalised distance vector, beside the square root and division that n waits for,
        so that the normal force does not wait for n; delta: overlap [m].
        v: velocity of the sphere's centre relative to the other body's contact point [m/s]; w: the
        sphere's angular velocity relative to the other body [rad/s] (for pairs: r_i w_i + r_j w_j
        over r_i, see pair_law). rad: lever arm from centre to contact point [m].
        law: (k [N/m], c [N s/m], mu, h_edge [s]); contact: the Contact bundle (vreg, limit, rot).
    Returns:
        (fx, fy, fz, tx, ty, tz) [N, N m].
    """
    nx, ny, nz = n
    vx, vy, vz = v
    wx, wy, wz = w
    k, c, mu, h_edge = law
    # contact point velocity: v + w x (-rad n)
    cvx = vx - rad * (wy * nz - wz * ny)
    cvy = vy - rad * (wz * nx - wx * nz)
    cvz = vz - rad * (wx * ny - wy * nx)
    fn = normal_force(delta, vn, k, c, h_edge, contact.limit)
    fx = fn * nx
    fy = fn * ny
    fz = fn * nz
    tx = 0.0
    ty = 0.0
    tz = 0.0
    if contact.rot and mu > 0.0:
        tvx = cvx - vn * nx
        tvy = cvy - vn * ny
        tvz = cvz - vn * nz
        vt = math.sqrt(tvx * tvx + tvy * tvy + tvz * tvz)
        s = friction_scale(vt, fn, mu, contact.vreg)
        ftx = -s * tvx
        fty = -s * tvy
        ftz = -s * tvz
        fx += ftx
        fy += fty
        fz += ftz
        # torque (-rad n) x F_t
        tx = -rad * (ny * ftz - nz * fty)
        ty = -rad * (nz * ftx - nx * ftz)
        tz = -rad * (nx * fty - ny * ftx)
    return fx, fy, fz, tx, ty, tz


@njit(cache=True, inline="always")
def wall_law(d, dist, rad, cw, v, w, contact):
    """Wall-law contact of a sphere with a surface point at distance ``dist`` < rad.

    d: the vector (3-tuple) from the surface point to the centre, in K_l; cw: the sphere's wall damping
    coefficient (:func:`wall_damping`) [N s/m]. Returns (fx, fy, fz, tx, ty, tz, overlap ratio).

    Every surface but the floor or deck below (:func:`floor_law`) calls it through :func:`surface_contact`.
    """
    if dist <= 0.0:
        dist = 1e-300
    inv = 1.0 / dist
    delta = rad - dist
    vn = (v[0] * d[0] + v[1] * d[1] + v[2] * d[2]) * inv
    law = (contact.kw, cw, contact.muw, contact.law_w[5])
    fx, fy, fz, tx, ty, tz = apply_contact((d[0] * inv, d[1] * inv, d[2] * inv), vn, delta, v, w, rad, law, contact)
    return fx, fy, fz, tx, ty, tz, delta / rad


@njit(cache=True, inline="always")
def floor_law(dz, rad, cw, v, w, contact):
    """:func:`wall_law` for a horizontal surface dz (0 < dz < rad) below the centre: the floor or a deck.
    The normal is +z' exactly, so the law's products with its zero components drop out (the same law as
    :func:`wall_law` with n = (0, 0, 1); that one forms n and v . n through 1 / dz, which may differ in the
    last bit)."""
    vx, vy, vz = v
    wx, wy, wz = w
    delta = rad - dz
    cvx = vx - rad * wy
    cvy = vy + rad * wx
    fn = normal_force(delta, vz, contact.kw, cw, contact.law_w[5], contact.limit)
    fx = 0.0
    fy = 0.0
    tx = 0.0
    ty = 0.0
    if contact.rot and contact.muw > 0.0:
        vt = math.sqrt(cvx * cvx + cvy * cvy)
        s = friction_scale(vt, fn, contact.muw, contact.vreg)
        fx = -s * cvx
        fy = -s * cvy
        tx = rad * fy
        ty = -rad * fx
    return fx, fy, fn, tx, ty, 0.0, delta / rad


@njit(cache=True)
def surface_contact(d, dist, rad, cw, v, w, contact):
    """:func:`wall_law` as a called function, not inlined: the machine contacts call it from about fifteen
    places, and an inlined copy at each would be compiled (type-inferred and optimised) fifteen times.
    The rare paths (the geometric deck, the lid and feed tube, an outlet's edges) are called functions
    too; the floor or deck below, the path most particles take, inlines :func:`floor_law`.
    """
    return wall_law(d, dist, rad, cw, v, w, contact)


@njit(cache=True, inline="always")
def wall_damping(m, contact):
    """The wall law's damping coefficient [N s/m] of a sphere of mass m [kg]: it depends on the sphere's
    mass and the wall law only, so the kernels compute it once per row and build
    (integrate.row_constants), not at every contact."""
    return damping_law_coefficient(contact.law_w, contact.kw, m)


@njit(cache=True, inline="always")
def _merge(acc, b):
    """Two sums of contacts: forces and torques added, the larger overlap."""
    return (acc[0] + b[0], acc[1] + b[1], acc[2] + b[2], acc[3] + b[3], acc[4] + b[4], acc[5] + b[5], max(acc[6], b[6]))


@njit(cache=True, inline="always")
def _add(acc, f):
    """acc (fx, fy, fz, tx, ty, tz, overlap) plus one surface contact's force, torque and overlap."""
    return (acc[0] + f[0], acc[1] + f[1], acc[2] + f[2], acc[3] + f[3], acc[4] + f[4], acc[5] + f[5], max(acc[6], f[6]))


@njit(cache=True, inline="always")
def box_contact(q, v, w, rad, cw, kk, st, vessel, contact):
    """Contacts of one particle with the box vessel's floor z' = 0 and side walls x' = +-lx/2,
    y' = +-ly/2 (of height lz; above it the top is open). Arguments and return as machine_contact."""
    x, y, z = q
    acc = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    if z < rad:
        if z <= 0.0:
            return ZERO6 + (kk, ST_LOST, EV_LOST_FLOOR, 1.0)
        acc = _add(acc, floor_law(z, rad, cw, v, w, contact))
    hx, hy, hz = vessel.box
    if z > hz:
        if abs(x) >= hx or abs(y) >= hy:
            return ZERO6 + (kk, ST_LOST, EV_LOST_WALL, 1.0)
        return acc[:6] + (kk, st, EV_NONE, acc[6])
    # side walls: distance of the centre from each plane; (ex, ey) points from the wall into the box
    if min(x + hx, hx - x, y + hy, hy - y) < rad:
        for side in range(4):
            if side == 0:
                dist, ex, ey = x + hx, 1.0, 0.0
            elif side == 1:
                dist, ex, ey = hx - x, -1.0, 0.0
            elif side == 2:
                dist, ex, ey = y + hy, 0.0, 1.0
            else:
                dist, ex, ey = hy - y, 0.0, -1.0
            if dist < rad:
                if dist <= 0.0:
                    return ZERO6 + (kk, ST_LOST, EV_LOST_WALL, 1.0)
                acc = _add(acc, surface_contact((ex * dist, ey * dist, 0.0), dist, rad, cw, v, w, contact))
    return acc[:6] + (kk, st, EV_NONE, acc[6])


@njit(cache=True, inline="always")
def machine_far(q, rad, kk, st, vessel):
    """True when a particle at q (K_l, 3-tuple) of radius rad, level kk and state st certainly has no
    machine contact: :func:`machine_contact` would return no force and torque, the same level and state,
    no event and no overlap. False means only that it may have one.

    Each test is the negation of the first test machine_contact makes for that surface, with the same
    operations in the same order, so the two agree to the last bit: the box's floor, top and side walls;
    the cylinder's floor or deck below (a particle passing a deck is never far), its wall and its ceiling
    or, on the top level, the lid. The test most rows of a bed fail (the deck below) comes first.
    """
    x, y, z = q
    if vessel.shape == SHAPE_BOX:
        hx, hy, hz = vessel.box
        return z >= rad and z <= hz and x + hx >= rad and hx - x >= rad and y + hy >= rad and hy - y >= rad
    if st != ST_NORMAL:
        return False
    zk = vessel.geo[kk, G_Z]
    if not z - zk >= rad:
        return False
    return _clear_of_wall_and_ceiling(x, y, z, rad, kk, zk, vessel)


@njit(cache=True, inline="always")
def _clear_of_wall_and_ceiling(x, y, z, rad, kk, zk, vessel):
    """True when a particle at (x, y, z) (K_l) of radius rad at level kk (deck height zk) is clear of its
    level's wall and of the ceiling above it, or on the top level the lid: the negations of the first
    tests :func:`cylinder_contact` makes for them, with the same operations in the same order."""
    rr = vessel.geo[kk, G_R] - rad
    if not x * x + y * y <= rr * rr:
        return False
    if kk >= vessel.levels - 1:
        return z - vessel.z_top <= -rad
    return zk + vessel.h - z >= rad


@njit(cache=True, inline="always")
def deck_only(q, rad, kk, st, vessel):
    """True when a particle of the cylinder vessel at q (K_l, 3-tuple) of radius rad, level kk and state
    st touches the floor or reduced-hole deck below it and no other surface, above that surface's plane
    and not over a hole it passes: :func:`cylinder_contact` then gives it :func:`floor_contact`'s force,
    torque and overlap, the same level and state and no event. False means only that it may not.

    Each test repeats the test cylinder_contact makes for that surface, with the same operations in the
    same order; the hole's is geometry.hole_passes inlined. Most rows of a settled bed rest on a deck,
    and this path spares them the general one (the lid's and the hole's called functions)."""
    x, y, z = q
    if st != ST_NORMAL:
        return False
    zk = vessel.geo[kk, G_Z]
    dz = z - zk
    if not (dz > 0.0 and dz < rad):
        return False
    if not _clear_of_wall_and_ceiling(x, y, z, rad, kk, zk, vessel):
        return False
    if kk == 0:
        return True
    return not vessel.geometric and not hole_passes(x, y, rad, vessel.geo, kk)


@njit(cache=True, inline="always")
def floor_contact(dz, rad, cw, v, w, contact):
    """The force, torque and overlap ratio of the floor or deck dz (0 < dz < rad) below a particle that
    touches nothing else (:func:`deck_only`): :func:`floor_law`, summed as cylinder_contact sums its
    contacts (0.0 + each term, so a -0.0 gives the same +0.0)."""
    fx, fy, fz, tx, ty, tz, o = floor_law(dz, rad, cw, v, w, contact)
    return 0.0 + fx, 0.0 + fy, 0.0 + fz, 0.0 + tx, 0.0 + ty, 0.0 + tz, max(0.0, o)


@njit(cache=True, inline="always")
def machine_contact(q, v, w, rad, m, kk, st, vessel, contact):
    """All machine contacts of one particle at level kk (0-based), everything in K_l: the box vessel's
    walls (:func:`box_contact`) for SHAPE_BOX, the cylinder's (:func:`cylinder_contact`) otherwise.

    Args:
        q: centre [m]; v: velocity relative to the vessel [m/s]; w: spin relative to the vessel [rad/s]
        (3-tuples); rad [m], m [kg]; kk: level index; st: state (ST_*); vessel, contact: bundles.
    Returns:
        (fx, fy, fz, tx, ty, tz, kk', st', event, max overlap ratio).
    """
    return machine_contact_row(q, v, w, rad, wall_damping(m, contact), kk, st, vessel, contact)


@njit(cache=True, inline="always")
def machine_contact_row(q, v, w, rad, cw, kk, st, vessel, contact):
    """:func:`machine_contact` with the particle's wall damping coefficient cw (:func:`wall_damping`) in
    place of its mass: the kernels keep it per row (integrate.row_constants). integrate.machine_rows makes
    the same choice of shape itself (one level of inlining less to compile)."""
    if vessel.shape == SHAPE_BOX:
        return box_contact(q, v, w, rad, cw, kk, st, vessel, contact)
    return cylinder_contact(q, v, w, rad, cw, kk, st, vessel, contact)


@njit(cache=True)
def _geometric_deck(q, v, w, rad, cw, kk, st, vessel, contact):
    """The geometric deck under a particle at level kk >= 1 (tsm_sim.geometry): (acc, kk', st', event).
    Called, not inlined, like the other paths most particles never take: it is compiled once."""
    x, y, z = q
    acc = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    ev = EV_NONE
    geo = vessel.geo
    dz = z - geo[kk, G_Z]
    if dz < -rad:
        kk -= 1
        st = ST_NORMAL
        ev = EV_CROSS
    elif abs(dz) < rad:
        ok, hx, hy = hole_at(x, y, geo, kk)
        hw = geo[kk, G_W]
        if ok and abs(hx) < hw and abs(hy) < hw:
            st = ST_FALLING  # in the hole: may touch particles on both sides of the deck
            # rim: the four edges of the hole, foot of the perpendicular on each
            for side in range(4):
                if side == 0:
                    ex, ey = hx - hw, 0.0
                elif side == 1:
                    ex, ey = hx + hw, 0.0
                elif side == 2:
                    ex, ey = 0.0, hy - hw
                else:
                    ex, ey = 0.0, hy + hw
                d2 = ex * ex + ey * ey + dz * dz
                if d2 < rad * rad:
                    acc = _add(acc, surface_contact((ex, ey, dz), math.sqrt(d2), rad, cw, v, w, contact))
        else:
            st = ST_NORMAL
            acc = _add(acc, surface_contact((0.0, 0.0, dz), abs(dz), rad, cw, v, w, contact))
    else:
        st = ST_NORMAL
    return acc, kk, st, ev


@njit(cache=True, inline="always")
def _deck(q, v, w, rad, cw, kk, st, vessel, contact):
    """The floor or deck under a particle at level kk: (acc, kk', st', event, lost) with acc the
    force, torque and overlap so far; lost is the loss event or EV_NONE."""
    x, y, z = q
    acc = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    ev = EV_NONE
    geo = vessel.geo
    dz = z - geo[kk, G_Z]
    if kk == 0:
        if dz < rad:
            if dz <= 0.0:
                return acc, kk, ST_LOST, EV_NONE, EV_LOST_FLOOR
            acc = _add(acc, floor_law(dz, rad, cw, v, w, contact))
    elif vessel.geometric:
        acc, kk, st, ev = _geometric_deck(q, v, w, rad, cw, kk, st, vessel, contact)
    else:
        if st == ST_FALLING:
            if dz < -rad:
                kk -= 1
                st = ST_NORMAL
                ev = EV_CROSS
            elif dz > rad:
                st = ST_NORMAL
        elif dz < rad:
            if reduced_hole_passes(x, y, rad, geo, kk):
                st = ST_FALLING
            elif dz <= 0.0:
                return acc, kk, ST_LOST, EV_NONE, EV_LOST_DECK
            else:
                acc = _add(acc, floor_law(dz, rad, cw, v, w, contact))
    return acc, kk, st, ev, EV_NONE


@njit(cache=True)
def _lid(q, v, w, rad, cw, R, vessel, contact):
    """The lid, its inlet's rim and the capped feed tube over a particle of the top level (wall radius R):
    (acc, loss event or EV_NONE, above) with above True when the particle is clear above the lid (no wall
    contact then). Called, not inlined (only the top level's particles come here)."""
    x, y, z = q
    acc = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    rho2 = x * x + y * y
    dzl = z - vessel.z_top
    if dzl > 0.0 and rho2 > R * R:
        return acc, EV_LOST_LID, False
    inlet = vessel.inlet
    tube = vessel.tube
    if dzl > 0.0 and dzl < tube:
        # feed tube: a thin cylinder of radius inlet standing on the lid, contact from either side,
        # closed by a cap at its top (the feed hopper's outlet, above the nozzle)
        rho = math.sqrt(rho2)
        dr = rho - inlet
        if abs(dr) < rad and rho > 0.0:
            s = dr / rho
            acc = _add(acc, surface_contact((s * x, s * y, 0.0), abs(dr), rad, cw, v, w, contact))
        dcap = tube - dzl
        if dcap < rad and dr < 0.0:
            acc = _add(acc, surface_contact((0.0, 0.0, -dcap), dcap, rad, cw, v, w, contact))
    elif tube > 0.0 and dzl >= tube and rho2 < inlet * inlet:
        return acc, EV_LOST_CEILING, False
    if abs(dzl) < rad:
        if rho2 >= inlet * inlet:
            acc = _add(acc, surface_contact((0.0, 0.0, dzl), abs(dzl), rad, cw, v, w, contact))
        elif dzl <= 0.0 or tube <= 0.0:
            # rim of the inlet (above the lid the tube wall is nearer)
            rho = math.sqrt(rho2)
            dr = inlet - rho
            d2 = dr * dr + dzl * dzl
            if d2 < rad * rad and rho > 0.0:
                s = -dr / rho
                acc = _add(acc, surface_contact((s * x, s * y, dzl), math.sqrt(d2), rad, cw, v, w, contact))
    return acc, EV_NONE, dzl > rad


@njit(cache=True)
def _outlet_edges(q, v, w, rad, cw, R, j_out, zrel, vessel, contact):
    """An outlet's two vertical edges and its top edge near a particle inside the opening's angular window
    (the wall never appears under a particle): their force, torque and overlap. Called, not inlined."""
    x, y, z = q
    acc = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    nout = vessel.out_n
    half = vessel.out_half
    for sgn in (-1.0, 1.0):
        pe = j_out * 2.0 * math.pi / nout + sgn * half
        ddx = x - R * math.cos(pe)
        ddy = y - R * math.sin(pe)
        d2 = ddx * ddx + ddy * ddy
        if d2 < rad * rad:
            acc = _add(acc, surface_contact((ddx, ddy, 0.0), math.sqrt(d2), rad, cw, v, w, contact))
    dzt = zrel - vessel.out_h
    if -dzt < rad:
        rho = math.sqrt(x * x + y * y)
        s = (rho - R) / rho
        d2 = (R - rho) * (R - rho) + dzt * dzt
        if d2 < rad * rad:
            acc = _add(acc, surface_contact((s * x, s * y, dzt), math.sqrt(d2), rad, cw, v, w, contact))
    return acc


@njit(cache=True, inline="always")
def cylinder_contact(q, v, w, rad, cw, kk, st, vessel, contact):
    """Contacts with the M-level cylindrical vessel: floor or deck, ceiling or lid and feed tube, wall
    and outlets. Arguments and return as :func:`machine_contact`."""
    x, y, z = q
    acc, kk, st, ev, lost = _deck(q, v, w, rad, cw, kk, st, vessel, contact)
    if lost != EV_NONE:
        return ZERO6 + (kk, ST_LOST, lost, 1.0)
    geo = vessel.geo
    zk = geo[kk, G_Z]
    rho2 = x * x + y * y
    R = geo[kk, G_R]
    if st == ST_FALLING:
        # passing between two levels: the wall of both, solid below the deck (under an outlet, see below)
        R = min(R, geo[kk - 1, G_R])
    # --- ceiling or lid ----------------------------------------------------------------------------
    if kk < vessel.levels - 1:
        dzc = zk + vessel.h - z
        if dzc < rad:
            if dzc <= 0.0:
                return ZERO6 + (kk, ST_LOST, EV_LOST_CEILING, 1.0)
            acc = _add(acc, surface_contact((0.0, 0.0, -dzc), dzc, rad, cw, v, w, contact))
    else:
        lid, lost, above = _lid(q, v, w, rad, cw, R, vessel, contact)
        if lost != EV_NONE:
            return ZERO6 + (kk, ST_LOST, lost, 0.0 if lost == EV_LOST_LID else 1.0)
        acc = _merge(acc, lid)
        if above:
            return acc[:6] + (kk, st, ev, acc[6])
    # --- cylindrical wall with outlets --------------------------------------------------------------
    rr = R - rad
    if rho2 > rr * rr:
        rho = math.sqrt(rho2)
        zrel = z - zk
        nout = vessel.out_n
        half = vessel.out_half
        a_out = math.atan2(y, x) * nout / (2.0 * math.pi)
        j_out = math.floor(a_out + 0.5)
        dphi = (a_out - j_out) * 2.0 * math.pi / nout
        # a particle passing the deck is in the opening only above the deck, where the wall below it ends
        if zrel < vessel.out_h and abs(dphi) < half and (st != ST_FALLING or zrel >= 0.0):
            if rho >= R:
                return acc[:6] + (kk, ST_LEFT, EV_EXIT, acc[6])
            acc = _merge(acc, _outlet_edges(q, v, w, rad, cw, R, j_out, zrel, vessel, contact))
            if st == ST_FALLING:
                d2 = (R - rho) * (R - rho) + zrel * zrel  # the top edge of the wall below the deck
                if d2 < rad * rad:
                    s = (rho - R) / rho
                    acc = _add(acc, surface_contact((s * x, s * y, zrel), math.sqrt(d2), rad, cw, v, w, contact))
        elif rho >= R:
            return ZERO6 + (kk, ST_LOST, EV_LOST_WALL, 1.0)
        else:
            s = (rho - R) / rho
            acc = _add(acc, surface_contact((s * x, s * y, 0.0), R - rho, rad, cw, v, w, contact))
    return acc[:6] + (kk, st, ev, acc[6])


@njit(cache=True, inline="always")
def pair_damping(m, contact):
    """The pair law's damping coefficient [N s/m] of two spheres of the same mass m [kg] (effective mass
    m m / (m + m), as pair_law forms it): the kernels keep it per row (integrate.row_constants), and a pair
    of equal masses takes it from there instead of two divisions and a square root per contact."""
    return damping_law_coefficient(contact.law_p, contact.kp, m * m / (m + m))


@njit(cache=True, inline="always")
def pair_law(d, d2, rs, mi, mj, dv, a, contact, ci=-1.0):
    """Contact law of a touching pair (d2 < rs^2): force on i and torque on i over r_i.

    Args:
        d: q_i - q_j [m] (3-tuple); d2: its squared length [m^2]; rs = r_i + r_j [m]; mi, mj [kg];
        dv: v_i - v_j [m/s]; a: r_i w_i + r_j w_j [m/s]; contact: the Contact bundle; ci: row i's
        :func:`pair_damping`, used when mj == mi (the same bits: the same operations on the same masses),
        or negative for none.
    Returns:
        (fx, fy, fz, ex, ey, ez, delta): the torque on i is r_i e and on j r_j e; delta = rs - |d| [m].
        Swapping i and j gives exactly -F and the same e (every operation is mirrored). Coincident
        centres give no direction for a force: no force, and delta = rs, an overlap the fault check
        (tsm_sim.faults) stops the run for and names.
    """
    dist = math.sqrt(d2)
    if dist <= 0.0:
        return 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, rs
    inv = 1.0 / dist
    k = contact.kp
    c = ci if mj == mi and ci >= 0.0 else damping_law_coefficient(contact.law_p, k, mi * mj / (mi + mj))
    vn = (dv[0] * d[0] + dv[1] * d[1] + dv[2] * d[2]) * inv
    law = (k, c, contact.mup, contact.law_p[5])
    fx, fy, fz, ex, ey, ez = apply_contact(
        (d[0] * inv, d[1] * inv, d[2] * inv), vn, rs - dist, dv, a, 1.0, law, contact
    )
    return fx, fy, fz, ex, ey, ez, rs - dist


@njit(cache=True, inline="always")
def pair_contact(i, j, p, veval, weval, cp, contact):
    """The contact of row j on row i as :func:`pair_law` returns it (p: Particles; veval, weval (3, N): the
    velocities the forces are evaluated with; cp (N,): each row's :func:`pair_damping`). ok is False when
    they do not touch, either has left, or a deck lies between them (different levels and neither is
    passing a deck). Most list entries are within the skin but not touching, so the distance is tested
    first."""
    pos = p.pos
    dx = pos[i, 0] - pos[j, 0]
    dy = pos[i, 1] - pos[j, 1]
    dz = pos[i, 2] - pos[j, 2]
    ri = p.rad[i]
    rj = p.rad[j]
    rs = ri + rj
    d2 = dx * dx + dy * dy + dz * dz
    st = p.st
    if (
        d2 >= rs * rs
        or st[j] >= ST_LEFT
        or st[i] >= ST_LEFT
        or (p.lev[j] != p.lev[i] and st[i] != ST_FALLING and st[j] != ST_FALLING)
    ):
        return False, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    return (True,) + pair_law(
        (dx, dy, dz),
        d2,
        rs,
        p.mass[i],
        p.mass[j],
        (veval[0, i] - veval[0, j], veval[1, i] - veval[1, j], veval[2, i] - veval[2, j]),
        (ri * weval[0, i] + rj * weval[0, j], ri * weval[1, i] + rj * weval[1, j], ri * weval[2, i] + rj * weval[2, j]),
        contact,
        cp[i],
    )
