"""Forces on one particle: pair contacts in K_g, machine contacts in K_l (paper Eq. 2-5, 17-21).

Both loops call the same contact law (tsm_sim.contact) through :func:`apply_contact`. Every physical
value comes in through the parameter vector ``prm`` (indices P_* below) or the geometry table.
"""
import math

from numba import njit

from .contact import damping_law_coefficient, friction_scale, normal_force
from .geometry import (EV_CROSS, EV_EXIT, EV_LOST_CEILING, EV_LOST_DECK, EV_LOST_FLOOR, EV_LOST_LID,
                       EV_LOST_WALL, EV_NONE, G_R, G_W, G_Z, ST_FALLING, ST_LEFT, ST_LOST, ST_NORMAL,
                       hole_at, reduced_hole_passes)

# indices into the parameter vector prm (float64)
P_DT = 0          # time step [s]
P_G = 1           # gravity magnitude [m/s^2], acting along -z of K_g
P_KP = 2          # particle stiffness [N/m]
P_ZP = 3          # particle damping ratio zeta (from restitution)
P_MUP = 4         # particle friction coefficient
P_KW = 5          # wall stiffness [N/m]
P_ZW = 6          # wall damping ratio
P_MUW = 7         # wall friction coefficient
P_VREG = 8        # Coulomb regularisation speed [m/s]
P_LIMIT = 9       # 1: clip normal force at zero
P_SKIN = 10       # Verlet skin [m]
P_H = 11          # level height [m]
P_ZTOP = 12       # lid height [m]
P_INLET = 13      # inlet radius [m]
P_OUTH = 14       # outlet height [m]
P_OUTN = 15       # outlets per level
P_OUTHALF = 16    # outlet half angular width [rad]
P_GEOM = 17       # 1: geometric mesh, 0: reduced hole
P_ROT = 18        # 1: integrate rotation and friction torques
P_RMAX = 19       # largest particle radius [m] (cell size)
P_LEVELS = 20     # number of levels M
P_TUBE = 21       # feed tube height above the lid [m]
P_SHAPE = 22      # vessel shape: 0 cylinder (levels, decks, outlets), 1 box
P_BOX_HX = 23     # box half width lx / 2 along x' [m]
P_BOX_HY = 24     # box half width ly / 2 along y' [m]
P_BOX_H = 25      # box wall height lz [m] (open top)
P_ZP1 = 26        # particle damping polynomial z1..z4 (tsm_sim.contact.discrete_damping_law)
P_ZP2 = 27
P_ZP3 = 28
P_ZP4 = 29
P_ZW1 = 30        # wall damping polynomial z1..z4
P_ZW2 = 31
P_ZW3 = 32
P_ZW4 = 33
P_HEDGE = 34      # step of the edge terms and of the damping polynomial's x [s]; 0: the continuous-time law
P_SIZE = 35

SHAPE_CYLINDER = 0
SHAPE_BOX = 1


@njit(cache=True, inline="always")
def particle_law(prm):
    """The particle-particle damping law (zeta, z1, z2, z3, z4, h_edge) of tsm_sim.contact."""
    return (prm[P_ZP], prm[P_ZP1], prm[P_ZP2], prm[P_ZP3], prm[P_ZP4], prm[P_HEDGE])


@njit(cache=True, inline="always")
def wall_law(prm):
    """The particle-wall damping law (zeta, z1, z2, z3, z4, h_edge) of tsm_sim.contact."""
    return (prm[P_ZW], prm[P_ZW1], prm[P_ZW2], prm[P_ZW3], prm[P_ZW4], prm[P_HEDGE])


@njit(cache=True, inline="always")
def apply_contact(nx, ny, nz, delta, vx, vy, vz, wx, wy, wz, rad, k, c, h_edge, mu, vreg, limit, rot):
    """Force and torque on a sphere from one contact.

    Args:
        nx, ny, nz: unit normal from the other body to the sphere's centre.
        delta: overlap [m]; vx..vz: velocity of the sphere's centre relative to the other body's
        contact point [m/s]; wx..wz: the sphere's angular velocity relative to the other body [rad/s]
        (for pairs: r_i w_i + r_j w_j divided by r_i, see pair_force_on).
        rad: lever arm from centre to contact point [m]; k [N/m], c [N s/m]; h_edge: the step of the
        edge terms [s] (tsm_sim.contact.normal_force, 0 for none); mu, vreg [m/s].
        limit: clip the normal force at zero; rot: apply friction.
    Returns:
        (fx, fy, fz, tx, ty, tz) [N, N m].
    """
    # contact point velocity: v + w x (-rad n)
    cvx = vx - rad * (wy * nz - wz * ny)
    cvy = vy - rad * (wz * nx - wx * nz)
    cvz = vz - rad * (wx * ny - wy * nx)
    vn = cvx * nx + cvy * ny + cvz * nz
    fn = normal_force(delta, vn, k, c, h_edge, limit)
    fx = fn * nx
    fy = fn * ny
    fz = fn * nz
    tx = 0.0
    ty = 0.0
    tz = 0.0
    if rot and mu > 0.0:
        tvx = cvx - vn * nx
        tvy = cvy - vn * ny
        tvz = cvz - vn * nz
        vt = math.sqrt(tvx * tvx + tvy * tvy + tvz * tvz)
        s = friction_scale(vt, fn, mu, vreg)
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
def surface_contact(dx, dy, dz, dist, rad, m, vx, vy, vz, wx, wy, wz, prm):
    """Wall-law contact of a sphere with a surface point at distance ``dist`` < rad.

    (dx, dy, dz) is the vector from the surface point to the centre, in K_l.
    Returns (fx, fy, fz, tx, ty, tz, overlap ratio).
    """
    if dist <= 0.0:
        dist = 1e-300
    inv = 1.0 / dist
    k = prm[P_KW]
    c = damping_law_coefficient(wall_law(prm), k, m)
    delta = rad - dist
    fx, fy, fz, tx, ty, tz = apply_contact(dx * inv, dy * inv, dz * inv, delta, vx, vy, vz, wx, wy, wz,
                                           rad, k, c, prm[P_HEDGE], prm[P_MUW], prm[P_VREG], prm[P_LIMIT] > 0.5,
                                           prm[P_ROT] > 0.5)
    return fx, fy, fz, tx, ty, tz, delta / rad


@njit(cache=True, inline="always")
def box_contact(x, y, z, vx, vy, vz, wx, wy, wz, rad, m, kk, st, prm):
    """Contacts of one particle with the box vessel's floor z' = 0 and side walls x' = +-lx/2,
    y' = +-ly/2 (of height lz; above it the top is open). Arguments and return as machine_contact."""
    fx = fy = fz = tx = ty = tz = 0.0
    ovl = 0.0
    if z < rad:
        if z <= 0.0:
            return fx, fy, fz, tx, ty, tz, kk, ST_LOST, EV_LOST_FLOOR, 1.0
        a, b, c, d, e, f, o = surface_contact(0.0, 0.0, z, z, rad, m, vx, vy, vz, wx, wy, wz, prm)
        fx += a; fy += b; fz += c; tx += d; ty += e; tz += f; ovl = max(ovl, o)
    hx = prm[P_BOX_HX]
    hy = prm[P_BOX_HY]
    if z > prm[P_BOX_H]:
        if abs(x) >= hx or abs(y) >= hy:
            return fx, fy, fz, tx, ty, tz, kk, ST_LOST, EV_LOST_WALL, 1.0
        return fx, fy, fz, tx, ty, tz, kk, st, EV_NONE, ovl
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
                    return fx, fy, fz, tx, ty, tz, kk, ST_LOST, EV_LOST_WALL, 1.0
                a, b, c, d, e, f, o = surface_contact(ex * dist, ey * dist, 0.0, dist, rad, m,
                                                      vx, vy, vz, wx, wy, wz, prm)
                fx += a; fy += b; fz += c; tx += d; ty += e; tz += f; ovl = max(ovl, o)
    return fx, fy, fz, tx, ty, tz, kk, st, EV_NONE, ovl


@njit(cache=True, inline="always")
def machine_contact(x, y, z, vx, vy, vz, wx, wy, wz, rad, m, kk, st, geo, prm):
    """All machine contacts of one particle at level kk (0-based), everything in K_l: the box vessel's
    walls (:func:`box_contact`) when prm[P_SHAPE] is SHAPE_BOX, the cylinder's otherwise.

    Inlined into the integrator's pass (a numba call costs about as much as the box's wall checks).

    Args:
        x, y, z: centre [m]; vx..vz: velocity relative to the vessel [m/s]; wx..wz: spin relative to
        the vessel [rad/s]; rad [m], m [kg]; kk: level index; st: state (ST_*); geo, prm: tables.
    Returns:
        (fx, fy, fz, tx, ty, tz, kk', st', event, max overlap ratio).
    """
    if prm[P_SHAPE] == SHAPE_BOX:
        return box_contact(x, y, z, vx, vy, vz, wx, wy, wz, rad, m, kk, st, prm)
    return cylinder_contact(x, y, z, vx, vy, vz, wx, wy, wz, rad, m, kk, st, geo, prm)


@njit(cache=True, inline="always")
def cylinder_contact(x, y, z, vx, vy, vz, wx, wy, wz, rad, m, kk, st, geo, prm):
    """Contacts with the M-level cylindrical vessel: floor or deck, ceiling or lid and feed tube, wall
    and outlets. Arguments and return as :func:`machine_contact`."""
    fx = fy = fz = tx = ty = tz = 0.0
    ovl = 0.0
    ev = EV_NONE
    M = int(prm[P_LEVELS])
    zk = geo[kk, G_Z]
    dz = z - zk
    # --- floor or deck below --------------------------------------------------------------------
    if kk == 0:
        if dz < rad:
            if dz <= 0.0:
                return fx, fy, fz, tx, ty, tz, kk, ST_LOST, EV_LOST_FLOOR, 1.0
            a, b, c, d, e, f, o = surface_contact(0.0, 0.0, dz, dz, rad, m, vx, vy, vz, wx, wy, wz, prm)
            fx += a; fy += b; fz += c; tx += d; ty += e; tz += f; ovl = max(ovl, o)
    elif prm[P_GEOM] > 0.5:
        if dz < -rad:
            kk -= 1
            st = ST_NORMAL
            ev = EV_CROSS
            zk = geo[kk, G_Z]
            dz = z - zk
        elif abs(dz) < rad:
            ok, hx, hy = hole_at(x, y, geo, kk)
            w = geo[kk, G_W]
            if ok and abs(hx) < w and abs(hy) < w:
                st = ST_FALLING   # in the hole: may touch particles on both sides of the deck
                # rim: the four edges of the hole, foot of the perpendicular on each
                for side in range(4):
                    if side == 0:
                        ex, ey = hx - w, 0.0
                    elif side == 1:
                        ex, ey = hx + w, 0.0
                    elif side == 2:
                        ex, ey = 0.0, hy - w
                    else:
                        ex, ey = 0.0, hy + w
                    d2 = ex * ex + ey * ey + dz * dz
                    if d2 < rad * rad:
                        a, b, c, d, e, f, o = surface_contact(ex, ey, dz, math.sqrt(d2), rad, m,
                                                              vx, vy, vz, wx, wy, wz, prm)
                        fx += a; fy += b; fz += c; tx += d; ty += e; tz += f; ovl = max(ovl, o)
            else:
                st = ST_NORMAL
                a, b, c, d, e, f, o = surface_contact(0.0, 0.0, dz, abs(dz), rad, m, vx, vy, vz, wx, wy, wz, prm)
                fx += a; fy += b; fz += c; tx += d; ty += e; tz += f; ovl = max(ovl, o)
        else:
            st = ST_NORMAL
    else:
        if st == ST_FALLING:
            if dz < -rad:
                kk -= 1
                st = ST_NORMAL
                ev = EV_CROSS
                zk = geo[kk, G_Z]
                dz = z - zk
            elif dz > rad:
                st = ST_NORMAL
        elif dz < rad:
            passes = reduced_hole_passes(x, y, rad, geo, kk)
            if passes:
                st = ST_FALLING
            elif dz <= 0.0:
                return fx, fy, fz, tx, ty, tz, kk, ST_LOST, EV_LOST_DECK, 1.0
            else:
                a, b, c, d, e, f, o = surface_contact(0.0, 0.0, dz, dz, rad, m, vx, vy, vz, wx, wy, wz, prm)
                fx += a; fy += b; fz += c; tx += d; ty += e; tz += f; ovl = max(ovl, o)
    rho2 = x * x + y * y
    R = geo[kk, G_R]
    if st == ST_FALLING:
        # passing between two levels: the wall of both, solid (a particle in a deck cannot exit)
        R = min(R, geo[kk - 1, G_R])
    # --- ceiling or lid ----------------------------------------------------------------------------
    if kk < M - 1:
        dzc = zk + prm[P_H] - z
        if dzc < rad:
            if dzc <= 0.0:
                return fx, fy, fz, tx, ty, tz, kk, ST_LOST, EV_LOST_CEILING, 1.0
            a, b, c, d, e, f, o = surface_contact(0.0, 0.0, -dzc, dzc, rad, m, vx, vy, vz, wx, wy, wz, prm)
            fx += a; fy += b; fz += c; tx += d; ty += e; tz += f; ovl = max(ovl, o)
    else:
        dzl = z - prm[P_ZTOP]
        if dzl > 0.0 and rho2 > R * R:
            return fx, fy, fz, tx, ty, tz, kk, ST_LOST, EV_LOST_LID, 0.0
        inlet = prm[P_INLET]
        tube = prm[P_TUBE]
        if dzl > 0.0 and dzl < tube:
            # feed tube: a thin cylinder of radius inlet standing on the lid, contact from either side,
            # closed by a cap at its top (the feed hopper's outlet, above the nozzle)
            rho = math.sqrt(rho2)
            dr = rho - inlet
            if abs(dr) < rad and rho > 0.0:
                s = dr / rho
                a, b, c, d, e, f, o = surface_contact(s * x, s * y, 0.0, abs(dr), rad, m,
                                                      vx, vy, vz, wx, wy, wz, prm)
                fx += a; fy += b; fz += c; tx += d; ty += e; tz += f; ovl = max(ovl, o)
            dcap = tube - dzl
            if dcap < rad and dr < 0.0:
                a, b, c, d, e, f, o = surface_contact(0.0, 0.0, -dcap, dcap, rad, m, vx, vy, vz, wx, wy, wz, prm)
                fx += a; fy += b; fz += c; tx += d; ty += e; tz += f; ovl = max(ovl, o)
        elif tube > 0.0 and dzl >= tube and rho2 < inlet * inlet:
            return fx, fy, fz, tx, ty, tz, kk, ST_LOST, EV_LOST_CEILING, 1.0
        if abs(dzl) < rad:
            if rho2 >= inlet * inlet:
                a, b, c, d, e, f, o = surface_contact(0.0, 0.0, dzl, abs(dzl), rad, m, vx, vy, vz, wx, wy, wz, prm)
                fx += a; fy += b; fz += c; tx += d; ty += e; tz += f; ovl = max(ovl, o)
            elif dzl <= 0.0 or prm[P_TUBE] <= 0.0:
                # rim of the inlet (above the lid the tube wall is nearer)
                rho = math.sqrt(rho2)
                dr = inlet - rho
                d2 = dr * dr + dzl * dzl
                if d2 < rad * rad and rho > 0.0:
                    s = -dr / rho
                    a, b, c, d, e, f, o = surface_contact(s * x, s * y, dzl, math.sqrt(d2), rad, m,
                                                          vx, vy, vz, wx, wy, wz, prm)
                    fx += a; fy += b; fz += c; tx += d; ty += e; tz += f; ovl = max(ovl, o)
        if dzl > rad:
            return fx, fy, fz, tx, ty, tz, kk, st, ev, ovl
    # --- cylindrical wall with outlets --------------------------------------------------------------
    rr = R - rad
    if rho2 > rr * rr:
        rho = math.sqrt(rho2)
        zrel = z - zk
        nout = prm[P_OUTN]
        half = prm[P_OUTHALF]
        a_out = math.atan2(y, x) * nout / (2.0 * math.pi)
        j_out = math.floor(a_out + 0.5)
        dphi = (a_out - j_out) * 2.0 * math.pi / nout
        if zrel < prm[P_OUTH] and abs(dphi) < half and st != ST_FALLING:
            if rho >= R:
                return fx, fy, fz, tx, ty, tz, kk, ST_LEFT, EV_EXIT, ovl
            # the opening's two vertical edges and its top edge: the wall never appears under a particle
            for sgn in (-1.0, 1.0):
                pe = j_out * 2.0 * math.pi / nout + sgn * half
                ddx = x - R * math.cos(pe)
                ddy = y - R * math.sin(pe)
                d2 = ddx * ddx + ddy * ddy
                if d2 < rad * rad:
                    a, b, c, d, e, f, o = surface_contact(ddx, ddy, 0.0, math.sqrt(d2), rad, m,
                                                          vx, vy, vz, wx, wy, wz, prm)
                    fx += a; fy += b; fz += c; tx += d; ty += e; tz += f; ovl = max(ovl, o)
            dzt = zrel - prm[P_OUTH]
            if -dzt < rad:
                s = (rho - R) / rho
                d2 = (R - rho) * (R - rho) + dzt * dzt
                if d2 < rad * rad:
                    a, b, c, d, e, f, o = surface_contact(s * x, s * y, dzt, math.sqrt(d2), rad, m,
                                                          vx, vy, vz, wx, wy, wz, prm)
                    fx += a; fy += b; fz += c; tx += d; ty += e; tz += f; ovl = max(ovl, o)
        elif rho >= R:
            return fx, fy, fz, tx, ty, tz, kk, ST_LOST, EV_LOST_WALL, 1.0
        else:
            s = (rho - R) / rho
            a, b, c, d, e, f, o = surface_contact(s * x, s * y, 0.0, R - rho, rad, m, vx, vy, vz, wx, wy, wz, prm)
            fx += a; fy += b; fz += c; tx += d; ty += e; tz += f; ovl = max(ovl, o)
    return fx, fy, fz, tx, ty, tz, kk, st, ev, ovl


@njit(cache=True, inline="always")
def pair_law(dx, dy, dz, d2, rs, mi, mj, vx, vy, vz, ax, ay, az, k, law, mu, vreg, limit, rot):
    """Contact law of a touching pair (d2 < rs^2), scalars only: force on i and torque on i over r_i.

    Args:
        dx, dy, dz: q_i - q_j [m]; d2: its squared length [m^2]; rs = r_i + r_j [m]; mi, mj [kg];
        vx, vy, vz: v_i - v_j [m/s]; ax, ay, az: r_i w_i + r_j w_j [m/s]; k, mu, vreg, limit, rot as
        apply_contact; law: the damping law of :func:`particle_law`.
    Returns:
        (ok, fx, fy, fz, ex, ey, ez, delta): ok False for coincident centres; the torque on i is r_i e;
        delta = rs - d [m]. Swapping i and j gives exactly -F and the same e (every operation is mirrored).
    """
    d = math.sqrt(d2)
    if d <= 0.0:
        return False, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    inv = 1.0 / d
    c = damping_law_coefficient(law, k, mi * mj / (mi + mj))
    a, b, cc, e, f, g = apply_contact(dx * inv, dy * inv, dz * inv, rs - d, vx, vy, vz, ax, ay, az, 1.0,
                                      k, c, law[5], mu, vreg, limit, rot)
    return True, a, b, cc, e, f, g, rs - d


@njit(cache=True, inline="always")
def neighbour_contact(i, j, xi, yi, zi, ri, mi, li, fall_i, pos, vel, omg, rad, mass, lev, st, k, law, mu,
                      vreg, limit, rot):
    """The contact of neighbour j on particle i (centre xi, yi, zi [m], radius ri, mass mi, level li,
    fall_i: i is passing a deck; vel, omg the velocities the forces are evaluated with), as
    :func:`pair_law` returns it; ok is False when they do not touch, j has left, or a deck lies between
    them (different levels and neither is passing a deck).

    Most list entries are within the skin but not touching, so the distance is tested first.
    """
    dx = xi - pos[j, 0]
    dy = yi - pos[j, 1]
    dz = zi - pos[j, 2]
    rs = ri + rad[j]
    d2 = dx * dx + dy * dy + dz * dz
    if d2 >= rs * rs or st[j] >= ST_LEFT or (lev[j] != li and not fall_i and st[j] != ST_FALLING):
        return False, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    return pair_law(dx, dy, dz, d2, rs, mi, mass[j],
                    vel[i, 0] - vel[j, 0], vel[i, 1] - vel[j, 1], vel[i, 2] - vel[j, 2],
                    ri * omg[i, 0] + rad[j] * omg[j, 0], ri * omg[i, 1] + rad[j] * omg[j, 1],
                    ri * omg[i, 2] + rad[j] * omg[j, 2], k, law, mu, vreg, limit, rot)


@njit(cache=True, inline="always")
def pair_force_on(i, pos, vel, omg, rad, mass, lev, st, nb, nbc, prm):
    """Sum of the contact forces and torques of all neighbours on particle i (K_g), full list.

    The pair is evaluated with the same operations from both sides, so F_ij = -F_ji exactly. Two
    particles on different levels do not interact (a deck lies between them) unless one of them is
    passing through the deck (state FALLING).
    Returns (fx, fy, fz, tx, ty, tz, max overlap ratio).
    """
    fx = fy = fz = tx = ty = tz = 0.0
    ovl = 0.0
    k = prm[P_KP]
    law = particle_law(prm)
    mu = prm[P_MUP]
    vreg = prm[P_VREG]
    limit = prm[P_LIMIT] > 0.5
    rot = prm[P_ROT] > 0.5
    ri = rad[i]
    mi = mass[i]
    xi = pos[i, 0]
    yi = pos[i, 1]
    zi = pos[i, 2]
    li = lev[i]
    fall_i = st[i] == ST_FALLING
    for q in range(nbc[i]):
        ok, a, b, cc, e, f, g, dl = neighbour_contact(i, nb[i, q], xi, yi, zi, ri, mi, li, fall_i, pos, vel, omg,
                                                      rad, mass, lev, st, k, law, mu, vreg, limit, rot)
        if not ok:
            continue
        fx += a
        fy += b
        fz += cc
        # pair_law's torque used lever arm 1; the torque on i has lever arm r_i
        tx += ri * e
        ty += ri * f
        tz += ri * g
        ovl = max(ovl, dl / ri)
    return fx, fy, fz, tx, ty, tz, ovl
