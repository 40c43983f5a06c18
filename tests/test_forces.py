"""Contact forces: Newton's third law, the deck models (paper Eq. 14-21), outlets and walls."""

import math

import numpy as np
import pytest

from tsm_sim.bundles import SHAPE_BOX
from tsm_sim.forces import machine_contact
from tsm_sim.geometry import (
    EV_CROSS,
    EV_EXIT,
    EV_LOST_WALL,
    EV_NONE,
    G_P,
    G_R,
    G_W,
    G_WR,
    G_Z,
    ST_FALLING,
    ST_LEFT,
    ST_LOST,
    ST_NORMAL,
    Geometry,
    hole_at,
    reduced_hole_passes,
)
from tsm_sim.integrate import pair_forces
from tsm_sim.scene import Scene
from tsm_sim.simulator import Simulator


@pytest.fixture(scope="module")
def sim():
    return Simulator(Scene.from_dict({"feed.mode": "none", "particles.initial": [0.0, 0.0, 0.3, 0.0, 0.0, 0.0, 0.01]}))


@pytest.fixture(scope="module")
def geo_sim():
    return Simulator(
        Scene.from_dict(
            {"feed.mode": "none", "mesh.model": "geometric", "particles.initial": [0.0, 0.0, 0.3, 0.0, 0.0, 0.0, 0.01]}
        )
    )


def _mc(sim, x, y, z, r, kk, st=ST_NORMAL, v=(0.0, 0.0, 0.0)):
    m = 2500 * 4 / 3 * math.pi * r**3
    out = machine_contact((x, y, z), tuple(v), (0.0, 0.0, 0.0), r, m, kk, st, sim.vessel, sim.contact)
    return np.array(out[:3]), out[6], out[7], out[8]


def test_newton_third_law(rng, sim):
    n = 400
    pos = rng.random((n, 3)) * 0.12  # dense: many overlapping pairs
    rad = rng.choice([0.010, 0.014, 0.018], n)
    vel = rng.normal(size=(n, 3))
    omg = rng.normal(size=(n, 3)) * 50
    mass = 2500 * 4 / 3 * np.pi * rad**3
    lev = np.zeros(n, dtype=np.int64)
    st = np.zeros(n, dtype=np.int64)
    frc, trq = pair_forces(pos, vel, omg, rad, mass, lev, st, sim.contact, sim.solver)
    scale = np.abs(frc).max()
    assert scale > 1.0  # there are contacts
    assert np.abs(frc.sum(axis=0)).max() < 1e-12 * scale * n
    # torques are non-trivial (friction acts) but forces still balance
    assert np.abs(trq).max() > 0


def test_different_levels_do_not_interact_unless_falling(sim):
    pos = np.array([[0.0, 0.0, 0.0], [0.015, 0.0, 0.0]])
    rad = np.array([0.01, 0.01])
    z = np.zeros((2, 3))
    mass = np.full(2, 0.01)
    args = (sim.contact, sim.solver)
    f_same, _ = pair_forces(pos, z, z, rad, mass, np.array([2, 2]), np.array([0, 0]), *args)
    f_diff, _ = pair_forces(pos, z, z, rad, mass, np.array([2, 1]), np.array([0, 0]), *args)
    f_fall, _ = pair_forces(pos, z, z, rad, mass, np.array([2, 1]), np.array([ST_FALLING, 0]), *args)
    assert f_same[1, 0] > 0 and np.all(f_diff == 0) and f_fall[1, 0] == f_same[1, 0]


def test_reduced_hole_rule(sim):
    """Eq. 14-16 case by case on deck 2 (w = 11 mm, b = 0.8 w, pitch 2w + g = 33 mm)."""
    geo = sim.geo
    kk = 1
    w, wr, p = geo[kk, G_W], geo[kk, G_WR], geo[kk, G_P]
    assert w == pytest.approx(0.011) and wr == pytest.approx(0.0022) and p == pytest.approx(0.033)
    assert reduced_hole_passes(0.0, 0.0, 0.010, geo, kk)  # centred, small
    assert reduced_hole_passes(0.0021, -0.0021, 0.010, geo, kk)  # inside the reduced hole
    assert not reduced_hole_passes(0.0023, 0.0, 0.010, geo, kk)  # in the hole but within b of its edge
    assert not reduced_hole_passes(0.0, 0.0, 0.011, geo, kk)  # r = w: too big
    assert not reduced_hole_passes(0.0, 0.0, 0.012, geo, kk)
    assert reduced_hole_passes(3 * p + 0.001, -2 * p, 0.010, geo, kk)  # another hole of the lattice
    assert not reduced_hole_passes(p / 2, 0.0, 0.010, geo, kk)  # over a bar
    assert not reduced_hole_passes(0.0, 0.0, 0.005, geo, 0)  # level 1: solid floor
    # holes whose square leaves the deck disc (R = 0.8 m) are closed
    i = math.floor(0.8 / p)
    assert not reduced_hole_passes(i * p, 0.0, 0.005, geo, kk)
    assert reduced_hole_passes((i - 1) * p, 0.0, 0.005, geo, kk)


def test_reduced_hole_pass_reflect_and_never_caught_half_way(sim):
    kk = 1
    zk = sim.geo[kk, G_Z]
    p = sim.geo[kk, G_P]
    r = 0.010
    # touching over a bar: reflected upwards, stays on its level
    f, kk2, st, ev = _mc(sim, p / 2, 0.0, zk + 0.8 * r, r, kk)
    assert f[2] > 0 and kk2 == kk and st == ST_NORMAL and ev == EV_NONE
    # touching over a reduced hole: no force, starts falling
    f, kk2, st, ev = _mc(sim, 0.0, 0.0, zk + 0.8 * r, r, kk)
    assert np.all(f == 0) and st == ST_FALLING
    # falling and now over a bar, centre in the deck plane: still no deck force
    f, kk2, st, ev = _mc(sim, p / 2, 0.0, zk, r, kk, ST_FALLING)
    assert np.all(f == 0) and st == ST_FALLING and kk2 == kk
    # centre r below the deck: it has crossed to the level below, counted
    f, kk2, st, ev = _mc(sim, p / 2, 0.0, zk - 1.01 * r, r, kk, ST_FALLING)
    assert kk2 == kk - 1 and st == ST_NORMAL and ev == EV_CROSS
    # an oversized particle is reflected even when centred over a hole
    f, kk2, st, ev = _mc(sim, 0.0, 0.0, zk + 0.8 * 0.012, 0.012, kk)
    assert f[2] > 0 and st == ST_NORMAL


def test_spring_force_value(sim):
    """A resting overlap delta gives k delta (wall stiffness 1e5 N/m) with no velocity."""
    zk = sim.geo[0, G_Z]
    f, *_ = _mc(sim, 0.1, 0.1, zk + 0.009, 0.010, 0)
    assert f[2] == pytest.approx(1e5 * 0.001, rel=1e-12)
    assert f[0] == 0 and f[1] == 0


def mesh_nearest_solid(x, y, z, geo, kk):
    """Point of deck kk's solid region nearest to (x', y', z') [m] in the geometric model: straight below
    over a bar (kind 0), else on the nearest edge of the hole (kind 1; the reference the contacts follow)."""
    zk = geo[kk, G_Z]
    ok, dx, dy = hole_at(x, y, geo, kk)
    w = geo[kk, G_W]
    if not ok or abs(dx) >= w or abs(dy) >= w:
        return x, y, zk, 0
    ddx, ddy = w - abs(dx), w - abs(dy)
    if ddx <= ddy:
        return x + math.copysign(ddx, dx), y, zk, 1
    return x, y + math.copysign(ddy, dy), zk, 1


def test_geometric_nearest_point(geo_sim):
    geo = geo_sim.geo
    kk = 2  # deck of level 3: w = 13 mm
    zk, w, p = geo[kk, G_Z], geo[kk, G_W], geo[kk, G_P]
    # face: over a bar the nearest solid point is straight below
    px, py, pz, kind = mesh_nearest_solid(p / 2, 0.3 * p, zk + 0.004, geo, kk)
    assert (px, py, pz, kind) == (pytest.approx(p / 2), pytest.approx(0.3 * p), zk, 0)
    # edge: inside a hole near its +x edge
    px, py, pz, kind = mesh_nearest_solid(p + w - 0.002, 0.001, zk + 0.004, geo, kk)
    assert kind == 1 and px == pytest.approx(p + w) and py == pytest.approx(0.001)
    # near a corner of the hole: the nearer of the two edges
    px, py, pz, kind = mesh_nearest_solid(w - 0.003, -(w - 0.001), zk, geo, kk)
    assert kind == 1 and py == pytest.approx(-w) and px == pytest.approx(w - 0.003)


def test_geometric_mesh_contacts(geo_sim):
    geo = geo_sim.geo
    kk = 2
    zk, w = geo[kk, G_Z], geo[kk, G_W]
    # a small sphere centred in a hole passes without touching
    f, kk2, st, ev = _mc(geo_sim, 0.0, 0.0, zk + 0.005, 0.010, kk)
    assert np.all(f == 0) and st == ST_FALLING
    # an oversized sphere centred in the hole rests on all four edges: net force straight up
    r = 0.016
    f, kk2, st, ev = _mc(geo_sim, 0.0, 0.0, zk + 0.008, r, kk)
    d = math.hypot(w, 0.008)
    assert f[2] == pytest.approx(4 * 1e5 * (r - d) * 0.008 / d, rel=1e-9)
    assert abs(f[0]) < 1e-9 and abs(f[1]) < 1e-9
    # in a hole's corner: both edges push, along the diagonal towards the hole centre
    f, *_ = _mc(geo_sim, w - 0.004, w - 0.004, zk + 0.002, 0.006, kk)
    assert f[0] < 0 and f[1] < 0 and f[0] == pytest.approx(f[1], rel=1e-12)
    # over a bar: face contact
    f, *_ = _mc(geo_sim, geo[kk, G_P] / 2, 0.0, zk + 0.009, 0.010, kk)
    assert f[2] == pytest.approx(1e5 * 0.001) and f[0] == 0
    # below the plate, centre r under it: crossed
    f, kk2, st, ev = _mc(geo_sim, 0.0, 0.0, zk - 0.0101, 0.010, kk, ST_FALLING)
    assert kk2 == kk - 1 and ev == EV_CROSS


def test_wall_outlets_and_edges(sim):
    g = Geometry.from_scene(sim.scene)
    R = g.radius[0]
    kk = 0
    zk = g.z[0]
    r = 0.01
    z = zk + 0.03  # inside the outlet height (0.06 m)
    half = g.outlet_half_width  # 10 deg
    # solid wall between the outlets: pushed inwards by k delta
    a = math.radians(90)
    f, kk2, st, ev = _mc(sim, (R - 0.009) * math.cos(a), (R - 0.009) * math.sin(a), z, r, kk)
    assert f[1] == pytest.approx(-1e5 * 0.001, rel=1e-9) and abs(f[0]) < 1e-9
    # inside the outlet at phi' = 0: no force, and leaving once the centre reaches R
    f, kk2, st, ev = _mc(sim, R - 0.009, 0.0, z, r, kk)
    assert np.all(f == 0) and ev == EV_NONE
    f, kk2, st, ev = _mc(sim, R + 1e-6, 0.0, z, r, kk)
    assert st == ST_LEFT and ev == EV_EXIT
    # the outlet at phi' = 180 deg too
    f, kk2, st, ev = _mc(sim, -(R + 1e-6), 0.0, z, r, kk)
    assert ev == EV_EXIT
    # above the outlet height the wall is solid
    f, kk2, st, ev = _mc(sim, R - 0.009, 0.0, zk + 0.1, r, kk)
    assert f[0] < 0
    f, kk2, st, ev = _mc(sim, R + 1e-6, 0.0, zk + 0.1, r, kk)
    assert st == ST_LOST and ev == EV_LOST_WALL
    # next to the opening's vertical edge (inside the window): pushed away from the edge, not through it
    a = half - 0.5 * r / R
    f, *_ = _mc(sim, (R - 0.002) * math.cos(a), (R - 0.002) * math.sin(a), z, r, kk)
    tangential = -f[0] * math.sin(a) + f[1] * math.cos(a)
    assert tangential < 0
    # a particle passing through a deck cannot exit below it: the lower level's wall is solid
    f, kk2, st, ev = _mc(sim, R - 0.009, 0.0, g.z[1] - 0.001, r, 1, ST_FALLING)
    assert f[0] == pytest.approx(-1e5 * 0.001, rel=1e-9) and ev == EV_NONE
    # above the deck, under the outlet's opening, the lower wall ends at its top edge: a particle that
    # reached into the opening meets that edge (pushed inwards and up), not a wall inside the opening
    d = math.hypot(0.004, 0.008)
    out = machine_contact(
        (R - 0.004, 0.0, g.z[1] + 0.008),
        (0.0, 0.0, 0.0),
        (0.0, 0.0, 0.0),
        r,
        2500 * 4 / 3 * math.pi * r**3,
        1,
        ST_FALLING,
        sim.vessel,
        sim.contact,
    )
    assert out[9] == pytest.approx((r - d) / r, rel=1e-9) and out[9] < 0.15
    assert out[0] < 0 and out[2] > 0 and out[2] / -out[0] == pytest.approx(2.0, rel=1e-9)
    # and once its centre is past the wall's radius there, it leaves through the outlet
    f, kk2, st, ev = _mc(sim, R + 1e-6, 0.0, g.z[1] + 0.008, r, 1, ST_FALLING)
    assert st == ST_LEFT and ev == EV_EXIT


def test_lid_inlet_and_tube(sim):
    g = Geometry.from_scene(sim.scene)
    top = g.levels - 1
    r = 0.01
    # under the lid, outside the inlet: pushed down
    f, *_ = _mc(sim, 0.3, 0.0, g.z_top - 0.009, r, top)
    assert f[2] == pytest.approx(-1e5 * 0.001)
    # in the inlet, centred: free to fall in
    f, *_ = _mc(sim, 0.0, 0.0, g.z_top, r, top)
    assert np.all(f == 0)
    # above the lid inside the feed tube, touching its wall: pushed back to the axis
    f, *_ = _mc(sim, g.inlet_radius - 0.009, 0.0, g.z_top + 0.05, r, top)
    assert f[0] == pytest.approx(-1e5 * 0.001)


def test_feed_tube_cap(sim):
    g = Geometry.from_scene(sim.scene)
    top = g.levels - 1
    h = sim.scene["geometry.inlet_tube_height_m"]
    f, *_ = _mc(sim, 0.0, 0.0, g.z_top + h - 0.009, 0.01, top)
    assert f[2] == pytest.approx(-1e5 * 0.001)  # the cap pushes it back down
    f, kk2, st, ev = _mc(sim, 0.0, 0.0, g.z_top + h + 0.001, 0.01, top)
    assert st == ST_LOST  # above the cap: escaped, reported


def test_size_class_and_deck_rule_agree_at_the_boundary(sim):
    """r = w exactly (mm values converted the same way): class k, and deck k does not let it pass."""
    g = Geometry.from_scene(sim.scene)
    for k in range(1, g.levels):
        w = g.half_width[k]
        assert w == float(sim.scene["mesh.half_width_mm"][k - 1]) / 1000.0
        assert g.target_level(np.array([w]))[0] == k + 1
        assert not reduced_hole_passes(0.0, 0.0, w, sim.geo, k)
        below = np.nextafter(w, 0.0)
        assert g.target_level(np.array([below]))[0] == k and reduced_hole_passes(0.0, 0.0, below, sim.geo, k)
    assert g.target_level(np.array([0.013]))[0] == 3  # a literal 0.013 m is the 13 mm class


def _rest_on_deck(model, offsets, kk=2, duration=1.0):
    """Spheres of radius w - 1 mm set down at rest on deck kk of a still machine, one per hole, offset
    (ox, oy) from the hole centre; returns the level index of each after ``duration`` seconds."""
    base = Simulator(Scene.from_dict({"feed.mode": "none", "particles.initial": [0.0, 0.0, 0.3, 0.0, 0.0, 0.0, 0.01]}))
    zk, w, p = base.geo[kk, G_Z], base.geo[kk, G_W], base.geo[kk, G_P]
    r = w - 0.001
    init = []
    for i, (ox, oy) in enumerate(offsets):
        cx = (i % 4 - 2) * 2 * p  # holes two pitches apart, away from the wall: the spheres never meet
        cy = (3 * (i // 4) - 1) * p
        init += [cx + ox * w, cy + oy * w, zk + r + 1e-4, 0.0, 0.0, 0.0, r]
    sim = Simulator(
        Scene.from_dict(
            {
                "feed.mode": "none",
                "mesh.model": model,
                "particles.initial": init,
                "machine.speed_rpm": 0.0,
                "machine.alpha_deg": 0.0,
                "machine.beta_deg": 0.0,
                "machine.eccentricity_m": 0.0,
            }
        )
    )
    sim.advance(duration)
    s = sim.state
    lev = np.full(len(offsets), -1)  # -1: left the machine
    lev[s.pid] = s.lev
    summ = sim.summary(0.0)
    assert summ["lost"] == 0 and summ["levels"][kk]["left"] == 0
    return lev


def test_geometric_deck_funnels_a_sphere_over_a_hole():
    """At rest, a sphere smaller than the hole whose centre is anywhere over the hole touches at most the
    rims, whose normals all point into the hole: it rolls in and passes (the deck funnels). One centred
    over a bar rests on it. The reduced-hole model (b/w = 0.8) passes only centres within w - b = 0.2 w."""
    offsets = [
        (0.0, 0.0),
        (0.1, 0.1),
        (0.4, 0.0),
        (0.6, 0.3),
        (0.8, 0.0),
        (0.9, 0.5),  # over the hole
        (1.2, 0.0),
        (1.4, 0.3),
    ]  # over a bar
    over_hole = np.array([max(abs(a), abs(b)) < 1.0 for a, b in offsets])
    geo = _rest_on_deck("geometric", offsets)
    assert np.all(geo[over_hole] < 2) and np.all(geo[~over_hole] == 2)
    red = _rest_on_deck("reduced_hole", offsets)
    inner = np.array([max(abs(a), abs(b)) < 0.2 for a, b in offsets])
    assert np.all(red[inner] < 2) and np.all(red[~inner] == 2)


def _far_cases(sim, rng, n):
    """Points around every surface of sim's vessel (K_l): each level's deck, ceiling or lid and wall."""
    v = sim.vessel
    rad = rng.choice([0.010, 0.012, 0.014, 0.016, 0.018], n)
    if v.shape == SHAPE_BOX:
        hx, hy, hz = v.box
        q = np.column_stack(
            [
                rng.uniform(-hx - 0.03, hx + 0.03, n),
                rng.uniform(-hy - 0.03, hy + 0.03, n),
                rng.uniform(-0.03, hz + 0.05, n),
            ]
        )
        return q, rad, np.zeros(n, np.int64), np.full(n, ST_NORMAL)
    kk = rng.integers(0, v.levels, n)
    st = np.where(rng.random(n) < 0.8, ST_NORMAL, ST_FALLING)
    zk, R = v.geo[kk, G_Z], v.geo[kk, G_R]
    top = kk == v.levels - 1
    ceiling = np.where(top, v.z_top, zk + v.h)
    z = zk + rng.uniform(-0.03, 1.0, n) * (ceiling - zk + 0.03)
    rho = np.sqrt(rng.random(n)) * (R + 0.03)
    phi = rng.uniform(0, 2 * np.pi, n)
    # a share exactly at a threshold: one radius above the deck, below the ceiling, inside the wall; a
    # share resting on the deck (touching it, over a hole or beside one)
    edge = rng.integers(0, 7, n)
    z = np.where(edge == 0, zk + rad, np.where(edge == 1, ceiling - rad, z))
    z = np.where(edge == 6, zk + rng.uniform(0.02, 0.98, n) * rad, z)
    rho = np.where(edge == 2, R - rad, rho)
    return np.column_stack([rho * np.cos(phi), rho * np.sin(phi), z]), rad, kk, st


@pytest.mark.parametrize("which", ["reduced", "geometric", "box"])
def test_machine_far_rows_have_no_machine_contact(rng, sim, geo_sim, which):
    # the screen that lets pass one skip rows (forces.machine_far) must never skip a row with a contact,
    # a change of level or state, an event or an overlap: where it says far, machine_contact returns
    # exactly nothing, to the bit
    from tsm_sim.forces import machine_far

    if which == "box":
        s = Simulator(
            Scene.from_dict(
                {
                    "geometry.shape": "box",
                    "geometry.box_m": [0.34, 0.34, 1.2],
                    "feed.mode": "none",
                    "machine.speed_rpm": 0.0,
                    "machine.alpha_deg": 0.0,
                    "machine.beta_deg": 0.0,
                    "machine.eccentricity_m": 0.0,
                    "particles.initial": [0.0, 0.0, 0.3, 0.0, 0.0, 0.0, 0.01],
                }
            )
        )
    else:
        s = geo_sim if which == "geometric" else sim
    q, rad, kk, st = _far_cases(s, rng, 4000)
    far = 0
    for i in range(len(rad)):
        m = 2500 * 4 / 3 * math.pi * rad[i] ** 3
        qi = (float(q[i, 0]), float(q[i, 1]), float(q[i, 2]))
        if not machine_far(qi, float(rad[i]), int(kk[i]), int(st[i]), s.vessel):
            continue
        far += 1
        out = machine_contact(
            qi, (0.1, -0.2, 0.3), (1.0, 2.0, -3.0), float(rad[i]), m, int(kk[i]), int(st[i]), s.vessel, s.contact
        )
        assert out == (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, int(kk[i]), int(st[i]), EV_NONE, 0.0), (
            qi,
            rad[i],
            kk[i],
            st[i],
            out,
        )
    # the screen does find the rows away from every surface (most of these points)
    assert 0.3 * len(rad) < far < len(rad)


@pytest.mark.parametrize("which", ["reduced", "geometric"])
def test_deck_only_rows_get_machine_contact_to_the_bit(rng, sim, geo_sim, which):
    # the short path for a row resting on the floor or a deck and touching nothing else (forces.deck_only,
    # forces.floor_contact) gives what machine_contact gives, to the bit: force, torque and overlap, the
    # same level and state and no event; and it takes no row that falls through a hole or is lost
    from tsm_sim.forces import deck_only, floor_contact, wall_damping

    s = geo_sim if which == "geometric" else sim
    v = s.vessel
    n = 4000
    rad = rng.choice([0.010, 0.012, 0.014, 0.016, 0.018], n)
    kk = rng.integers(0, v.levels, n)
    st = np.where(rng.random(n) < 0.9, ST_NORMAL, ST_FALLING)
    zk, R = v.geo[kk, G_Z], v.geo[kk, G_R]
    # resting on the deck (some exactly on its plane or one radius above it), anywhere across it, some
    # against the wall
    dz = rng.uniform(0.0, 1.0, n) * rad
    dz[rng.random(n) < 0.02] = 0.0
    dz[rng.random(n) < 0.02] = rad[0]
    rho = np.sqrt(rng.random(n)) * (R + 0.01)
    phi = rng.uniform(0, 2 * np.pi, n)
    q = np.column_stack([rho * np.cos(phi), rho * np.sin(phi), zk + dz])
    taken = passes = 0
    for i in range(n):
        qi = (float(q[i, 0]), float(q[i, 1]), float(q[i, 2]))
        m = 2500 * 4 / 3 * math.pi * rad[i] ** 3
        vel = tuple(float(x) for x in rng.normal(0.0, 0.3, 3))
        omg = tuple(float(x) for x in rng.normal(0.0, 20.0, 3))
        out = machine_contact(qi, vel, omg, float(rad[i]), m, int(kk[i]), int(st[i]), v, s.contact)
        passes += out[7] == ST_FALLING
        if not deck_only(qi, float(rad[i]), int(kk[i]), int(st[i]), v):
            continue
        taken += 1
        got = floor_contact(qi[2] - zk[i], float(rad[i]), wall_damping(m, s.contact), vel, omg, s.contact)
        assert got[:6] + (int(kk[i]), int(st[i]), EV_NONE, got[6]) == out, (i, qi, rad[i], kk[i], st[i], got, out)
        assert got[6] == (rad[i] - (qi[2] - zk[i])) / rad[i] > 0.0  # the overlap with the deck below
    # most rows resting on a reduced-hole deck take the short path; the geometric decks' never do (but
    # for the floor), and some rows of every kind pass a hole
    share = taken / n
    assert (0.5 < share < 0.95) if which == "reduced" else (0.05 < share < 0.3), share
    assert passes > 0.02 * n


@pytest.mark.parametrize("which", ["reduced", "geometric"])
def test_pass_one_machine_contacts_are_machine_contact_to_the_bit(rng, sim, geo_sim, which):
    # pass one's machine contacts (integrate.machine_rows: the screen, the row's wall damping kept from
    # the build, the tiles) are forces.machine_contact's, row by row, to the bit: force, torque, level,
    # state and overlap, over points around every surface (resting, touching, passing a deck, lost),
    # moving and spinning, in a still frame (K_l = K_g)
    from tsm_sim.bundles import VELOCITY_VERLET, Frame, Particles, Solver, new_work
    from tsm_sim.integrate import pass_one, row_constants

    s = geo_sim if which == "geometric" else sim
    n = 3000
    q, rad, kk, st = _far_cases(s, rng, n)
    vel = rng.normal(0.0, 0.3, (n, 3))
    omg = rng.normal(0.0, 20.0, (n, 3))
    mass = 2500 * 4 / 3 * np.pi * rad**3
    z3 = np.zeros((n, 3), order="F")
    p = Particles(
        np.asfortranarray(q),
        np.asfortranarray(vel),
        np.asfortranarray(omg),
        z3.copy(order="F"),
        z3.copy(order="F"),
        z3.copy(order="F"),
        rad.copy(),
        mass,
        1.0 / mass,
        1.0 / (0.4 * mass * rad**2),
        kk.astype(np.int64),
        st.astype(np.int64),
        np.arange(n, dtype=np.int64),
        np.zeros(n, np.int64),
    )
    w = new_work(n, 16, 64)
    w.ref[:] = p.pos.T
    row_constants(p, w, n, s.contact)
    still = Frame(np.zeros(3), np.eye(3), np.zeros(3), np.zeros((3, 3)), np.zeros(3))
    # a zero step: the kick and drift leave every row where it is, with the velocity and spin given
    pass_one(0, n, p, w, still, s.vessel, s.contact, Solver(0.0, 0.0, 1e-3, 0.018, VELOCITY_VERLET))
    resting = 0
    for i in range(n):
        qi = (float(q[i, 0]), float(q[i, 1]), float(q[i, 2]))
        out = machine_contact(
            qi, tuple(vel[i]), tuple(omg[i]), float(rad[i]), float(mass[i]), int(kk[i]), int(st[i]), s.vessel, s.contact
        )
        got = tuple(p.frc[i]) + tuple(p.trq[i]) + (int(p.lev[i]), int(p.st[i]))
        assert got == out[:8], (i, qi, rad[i], kk[i], st[i], got, out)
        assert w.ovl[i] == max(out[9], 0.0) or p.st[i] == ST_LOST, (i, w.ovl[i], out)
        resting += out[2] != 0.0
    assert resting > 0.1 * n  # many rows have a vertical machine force: they touch a floor, deck or ceiling


@pytest.mark.parametrize("rot", [True, False])
def test_floor_law_is_the_wall_law_with_an_exact_upward_normal(rng, sim, rot):
    """The floor or deck below (forces.floor_law) is the general wall law (forces.wall_law) whose normal is
    +z' exactly: the same force and torque to within a few units in the last place (the general law forms
    n and v . n through 1 / dz); the floor pushes up, and friction opposes the slip."""
    from tsm_sim.forces import floor_law, wall_damping, wall_law

    contact = sim.contact._replace(rot=rot)
    for _ in range(300):
        r = float(rng.choice([0.010, 0.014, 0.018]))
        dz = float(rng.uniform(0.2, 0.999)) * r
        v = tuple(float(x) for x in rng.normal(size=3))
        w = tuple(float(x) for x in rng.normal(size=3) * 30)
        cw = wall_damping(2500 * 4 / 3 * math.pi * r**3, contact)
        got = np.array(floor_law(dz, r, cw, v, w, contact))
        ref = np.array(wall_law((0.0, 0.0, dz), dz, r, cw, v, w, contact))
        np.testing.assert_allclose(got, ref, rtol=1e-13, atol=1e-13 * abs(ref[2]))
        assert got[2] >= 0.0 and got[5] == 0.0 and got[6] == pytest.approx((r - dz) / r)
        slip = (v[0] - r * w[1], v[1] + r * w[0])
        assert got[0] * slip[0] + got[1] * slip[1] <= 0.0


def test_pair_damping_kept_per_row_gives_the_pair_law_to_the_bit(rng, sim):
    """A pair of equal masses takes its damping coefficient from the row (forces.pair_damping, kept by
    integrate.row_constants): the same force, torque and overlap as the law forming it per contact, and a
    pair of unequal masses ignores it."""
    from tsm_sim.forces import pair_damping, pair_law

    c = sim.contact
    for _ in range(200):
        ri, rj = float(rng.choice([0.010, 0.014])), float(rng.choice([0.010, 0.014]))
        mi, mj = 2500 * 4 / 3 * math.pi * ri**3, 2500 * 4 / 3 * math.pi * rj**3
        d = tuple(float(x) for x in rng.normal(size=3))
        scale = (ri + rj) * float(rng.uniform(0.9, 0.999)) / math.sqrt(sum(x * x for x in d))
        d = tuple(x * scale for x in d)
        d2 = sum(x * x for x in d)
        dv = tuple(float(x) for x in rng.normal(size=3))
        a = tuple(float(x) for x in rng.normal(size=3) * 0.3)
        kept = pair_law(d, d2, ri + rj, mi, mj, dv, a, c, pair_damping(mi, c))
        assert kept == pair_law(d, d2, ri + rj, mi, mj, dv, a, c)
        assert kept[6] > 0.0
        if mi != mj:  # the row's coefficient is another mass's: not used
            assert kept == pair_law(d, d2, ri + rj, mi, mj, dv, a, c, 1e9)
