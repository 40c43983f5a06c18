"""Analytic two-body impacts and sliding-to-rolling (docs/model.md section 5; paper Eq. 2-5, 17-21)."""

import math

import numpy as np
import pytest

from conftest import still_machine
from tsm_sim.contact import clipped_restitution, contact_time, zeta_from_restitution
from tsm_sim.simulator import Simulator

R = 0.01
Z_MID = 0.05 + 2 * 0.20 + 0.10  # middle of level 3: far from every surface
FREE = dict(solver__gravity=0.0, contact__particle__friction=0.0, contact__wall__friction=0.0, solver__dt_divisor=400.0)


def _impact(sim, gap_fn, rel_v_fn, max_steps=20000):
    """Step one at a time; returns (contact duration [s], relative normal speed after / before)."""
    v_in = rel_v_fn(sim)
    t_start = t_end = None
    for _ in range(max_steps):
        sim.step_chunk(1)
        touching = gap_fn(sim) < 0.0
        if touching and t_start is None:
            t_start = sim.t
        if t_start is not None and not touching:
            t_end = sim.t
            break
    # let any pulling tail finish, then read the speed
    for _ in range(5):
        sim.step_chunk(1)
    return t_end - t_start, -rel_v_fn(sim) / v_in


def _pair_gap(sim):
    p, r = sim.state.pos, sim.state.rad
    return np.linalg.norm(p[0] - p[1]) - r[0] - r[1]


def _pair_vn(sim):
    p, v = sim.state.pos, sim.state.vel
    n = (p[0] - p[1]) / np.linalg.norm(p[0] - p[1])
    return float(np.dot(v[0] - v[1], n))


def _clipped_overlap_duration(e, tc):
    """Time the spheres overlap when the force is clipped: force contact t_e, then the leftover
    overlap delta(t_e) closes at the outgoing speed with no force."""
    e_clip, frac = clipped_restitution(e)
    z = zeta_from_restitution(e)
    wd_te = frac * math.pi
    wd = math.pi / tc
    delta_e_over_v0 = math.exp(-z * wd_te / math.sqrt(1 - z * z)) * math.sin(wd_te) / wd
    return frac * tc + delta_e_over_v0 / e_clip


def _m(r, density=2500.0):
    return density * 4 / 3 * math.pi * r**3


@pytest.mark.parametrize("limit", [False, True])
@pytest.mark.parametrize("e", [0.8, 0.5])
def test_two_sphere_head_on(limit, e):
    sc = still_machine(
        [(-0.0105, 0, Z_MID, 0.5, 0, 0, R), (0.0105, 0, Z_MID, -0.5, 0, 0, R)],
        contact__particle__restitution=e,
        contact__limit_force=limit,
        **FREE,
    )
    sim = Simulator(sc)
    dur, e_out = _impact(sim, _pair_gap, _pair_vn)
    tc = contact_time(1e5, _m(R) / 2, e)
    if limit:
        e_ref, frac = clipped_restitution(e)
        assert e_ref > e  # clipping removes the pulling tail: a livelier bounce
        assert e_out == pytest.approx(e_ref, rel=2e-3)
        assert dur == pytest.approx(_clipped_overlap_duration(e, tc), rel=0.02)
    else:
        assert e_out == pytest.approx(e, rel=2e-3)
        assert dur == pytest.approx(tc, rel=0.02)


def test_unequal_spheres_momentum_conserved():
    r2 = 0.018
    sc = still_machine([(-0.02, 0, Z_MID, 1.0, 0, 0, R), (0.0185, 0, Z_MID, 0.0, 0, 0, r2)], **FREE)
    sim = Simulator(sc)
    m = np.array([_m(R), _m(r2)])
    p0 = (m[:, None] * sim.state.vel).sum(axis=0)
    dur, e_out = _impact(sim, _pair_gap, _pair_vn)
    p1 = (m[:, None] * sim.state.vel).sum(axis=0)
    assert np.allclose(p0, p1, atol=1e-12)
    assert e_out == pytest.approx(0.8, rel=2e-3)
    assert dur == pytest.approx(contact_time(1e5, m[0] * m[1] / m.sum(), 0.8), rel=0.02)


@pytest.mark.parametrize("limit", [False, True])
def test_sphere_floor_impact(limit):
    z0 = 0.05 + R + 0.001
    sc = still_machine(
        [(0.1, 0.1, z0, 0, 0, -0.5, R)], contact__limit_force=limit, contact__wall__restitution=0.7, **FREE
    )
    sim = Simulator(sc)
    dur, e_out = _impact(sim, lambda s: s.state.pos[0, 2] - 0.05 - R, lambda s: float(s.state.vel[0, 2]))
    tc = contact_time(1e5, _m(R), 0.7)
    e_ref = clipped_restitution(0.7)[0] if limit else 0.7
    assert e_out == pytest.approx(e_ref, rel=2e-3)
    assert dur == pytest.approx(_clipped_overlap_duration(0.7, tc) if limit else tc, rel=0.02)


def test_zeta_formula():
    for e in (0.1, 0.5, 0.8, 0.99):
        z = zeta_from_restitution(e)
        assert math.exp(-math.pi * z / math.sqrt(1 - z * z)) == pytest.approx(e, rel=1e-12)
    assert zeta_from_restitution(1.0) == 0.0


def test_sliding_to_rolling():
    """A sliding sphere on a flat floor ends rolling at 5/7 of its initial speed (I = 2/5 m r^2)."""
    g, k = 9.81, 1e5
    z0 = 0.05 + R - _m(R) * g / k  # static overlap: no bounce
    v0 = 1.0
    sc = still_machine([(-0.3, 0.0, z0, v0, 0, 0, R)], contact__wall__friction=0.3)
    sim = Simulator(sc)
    t_roll = 2 * v0 / (7 * 0.3 * g)  # end of the sliding phase
    sim.advance(t_roll * 0.5)
    v_mid = sim.state.vel[0, 0]
    # sliding phase: constant deceleration mu g
    assert v_mid == pytest.approx(v0 - 0.3 * g * sim.t, rel=0.01)
    sim.advance(3 * t_roll)
    v = sim.state.vel[0]
    w = sim.state.omg[0]
    assert v[0] == pytest.approx(5 / 7 * v0, rel=0.005)
    assert abs(v[1]) < 1e-9 and abs(v[2]) < 1e-3
    # rolling without slipping: v = omega_y r
    assert w[1] * R == pytest.approx(v[0], rel=0.005)


def test_no_rotation_without_friction():
    sc = still_machine([(-0.0105, 0.001, Z_MID, 0.5, 0, 0, R), (0.0105, 0, Z_MID, -0.5, 0, 0, R)], **FREE)
    sim = Simulator(sc)
    sim.advance(0.01)
    assert np.all(sim.state.omg == 0.0)


# ----------------------------------------------------------------------------- restitution at the step used

DEFAULT_STEP = dict(solver__gravity=0.0, contact__particle__friction=0.0, contact__wall__friction=0.0)
OFFSETS = (0.0, 0.13, 0.29, 0.5, 0.71, 0.88)  # where in a step the contact starts, as a fraction of a step


def _pair_at(offset, integrator, exact):
    """Two equal spheres head on at 0.5 m/s each, the gap closing after 3 + offset steps of t_c / 10."""
    tc = contact_time(1e5, _m(R) / 2, 0.8)
    gap = (3.0 + offset) * tc / 10 * 1.0
    x0 = R + 0.5 * gap
    return still_machine(
        [(-x0, 0, Z_MID, 0.5, 0, 0, R), (x0, 0, Z_MID, -0.5, 0, 0, R)],
        solver__integrator=integrator,
        contact__exact_restitution=exact,
        **DEFAULT_STEP,
    )


K_FLOOR = 2e5 / 1.05**2  # the floor contact lasts 10.5 steps of the pair's t_c / 10: its end is off the grid


def _floor_at(offset, integrator, exact):
    """A sphere onto level 1's floor at 0.5 m/s, touching it after 3 + offset steps."""
    tc = contact_time(1e5, _m(R) / 2, 0.8)  # the shortest contact (a pair) sets the step
    z0 = 0.05 + R + (3.0 + offset) * tc / 10 * 0.5
    return still_machine(
        [(0.1, 0.1, z0, 0, 0, -0.5, R)],
        solver__integrator=integrator,
        contact__exact_restitution=exact,
        contact__wall__stiffness=K_FLOOR,
        **DEFAULT_STEP,
    )


IMPACTS = {
    "pair": (_pair_at, _pair_gap, _pair_vn),
    "floor": (_floor_at, lambda s: s.state.pos[0, 2] - 0.05 - R, lambda s: float(s.state.vel[0, 2])),
}


@pytest.mark.parametrize("integrator", ["velocity_verlet", "position_verlet"])
@pytest.mark.parametrize("case", IMPACTS)
def test_restitution_is_exact_at_the_default_step(case, integrator):
    """At the automatic step t_c / 10 an impact returns the set e within 0.5 %, wherever in a step it
    starts; the continuous-time law is off by more than 1 % for some start (docs/model.md section 5)."""
    make, gap_fn, vn_fn = IMPACTS[case]
    exact, plain = [], []
    for offset in OFFSETS:
        sim = Simulator(make(offset, integrator, True))
        assert sim.dt == pytest.approx(sim.t_contact / 10)
        exact.append(_impact(sim, gap_fn, vn_fn)[1])
        plain.append(_impact(Simulator(make(offset, integrator, False)), gap_fn, vn_fn)[1])
    err = np.abs(np.array(exact) / 0.8 - 1.0)
    assert err.max() < 0.005, exact
    assert np.abs(np.array(plain) / 0.8 - 1.0).max() > 0.01, plain


@pytest.mark.parametrize("integrator", [0, 1])
@pytest.mark.parametrize("limit", [False, True])
@pytest.mark.parametrize("e", [0.3, 0.8, 0.95])
def test_discrete_damping_law_returns_e_on_average(integrator, limit, e):
    """The fitted damping polynomial makes the one-dimensional impact of the integrator return the
    continuous restitution on average over where the contact starts in a step, at every allowed step."""
    from tsm_sim.contact import discrete_damping_law, impact_1d

    law = discrete_damping_law(e, integrator, limit)
    z = zeta_from_restitution(e)
    assert law[0] == z
    target = clipped_restitution(e)[0] if limit else e
    for divisor in (10.0, 13.0, 25.0, 60.0):
        x = math.pi / (divisor * math.sqrt(1 - z * z))
        zd = law[0] + x * (law[1] + x * (law[2] + x * (law[3] + x * law[4])))
        mean = np.mean([impact_1d(zd, x, p, integrator, limit) for p in np.linspace(0.01, 0.99, 50)])
        assert mean == pytest.approx(target, rel=2e-3 if e > 0.5 else 5e-3)


@pytest.mark.parametrize("integrator", [0, 1])
@pytest.mark.parametrize("limit", [False, True])
def test_elastic_contact_returns_e_one_on_average(integrator, limit):
    """e = 1 has no dashpot in continuous time, but the sampled contact with its edge terms returns about
    0.9997 at t_c/10, a steady loss of energy over many contacts; the law corrects it like any other e."""
    from tsm_sim.contact import discrete_damping_law, impact_1d

    law = discrete_damping_law(1.0, integrator, limit)
    assert law[0] == 0.0
    for divisor in (10.0, 13.0, 25.0, 60.0):
        x = math.pi / divisor
        zd = law[0] + x * (law[1] + x * (law[2] + x * (law[3] + x * law[4])))
        mean = np.mean([impact_1d(zd, x, p, integrator, limit) for p in np.linspace(0.01, 0.99, 50)])
        assert mean == pytest.approx(1.0, abs=1e-4)
    x = math.pi / 10.0
    uncorrected = np.mean([impact_1d(0.0, x, p, integrator, limit) for p in np.linspace(0.01, 0.99, 50)])
    assert 1.0 - uncorrected > 1e-4
