"""The box vessel (geometry.shape = box): walls, analytic rest and impact, faults, and the scene rules."""

import math

import numpy as np
import pytest

from conftest import still_machine
from tsm_sim.contact import clipped_restitution, contact_time
from tsm_sim.bundles import SHAPE_BOX
from tsm_sim.forces import machine_contact
from tsm_sim.geometry import EV_LOST_FLOOR, EV_LOST_WALL, EV_NONE, ST_LOST, ST_NORMAL
from tsm_sim.scene import Scene, SceneError
from tsm_sim.simulator import Simulator

R = 0.01
BOX = [0.34, 0.34, 1.2]
FREE = dict(solver__gravity=0.0, contact__particle__friction=0.0, contact__wall__friction=0.0, solver__dt_divisor=400.0)


def box_scene(initial, **changes):
    return still_machine(initial, geometry__shape="box", geometry__box_m=BOX, **changes)


def _m(r, density=2500.0):
    return density * 4 / 3 * math.pi * r**3


@pytest.fixture(scope="module")
def box():
    return Simulator(box_scene([(0.0, 0.0, 0.5, 0.0, 0.0, 0.0, R)]))


def _mc(sim, x, y, z, r=R, v=(0.0, 0.0, 0.0)):
    out = machine_contact((x, y, z), tuple(v), (0.0, 0.0, 0.0), r, _m(r), 0, ST_NORMAL, sim.vessel, sim.contact)
    return np.array(out[:3]), out[7], out[8]


def test_box_parameters_and_geometry(box):
    assert box.vessel.shape == SHAPE_BOX
    assert box.vessel.box == (0.17, 0.17, 1.2)
    g = box.geometry
    assert g.levels == 1 and g.shape == "box" and g.box == (0.34, 0.34, 1.2)
    assert box.counter.levels == 1 and box.present_per_level().tolist() == [1]


def test_box_walls(box):
    k = 1e5
    f, st, ev = _mc(box, 0.0, 0.0, 0.5)  # free
    assert np.all(f == 0.0) and ev == EV_NONE
    f, st, ev = _mc(box, 0.0, 0.0, R - 0.001)  # floor, 1 mm overlap
    assert f == pytest.approx([0.0, 0.0, k * 0.001]) and st == ST_NORMAL
    f, _, _ = _mc(box, -0.17 + R - 0.001, 0.0, 0.5)  # wall x' = -lx/2 pushes +x
    assert f == pytest.approx([k * 0.001, 0.0, 0.0])
    f, _, _ = _mc(box, 0.0, 0.17 - R + 0.002, 0.5)  # wall y' = +ly/2 pushes -y
    assert f == pytest.approx([0.0, -k * 0.002, 0.0])
    f, _, _ = _mc(box, 0.17 - R + 0.001, -0.17 + R - 0.001, R - 0.001)  # corner: three walls
    assert f == pytest.approx([-k * 0.001, k * 0.001, k * 0.001])
    f, _, ev = _mc(box, 0.17 - R + 0.001, 0.0, 1.2 + 0.001)  # above the rim: open top
    assert np.all(f == 0.0) and ev == EV_NONE
    assert _mc(box, 0.0, 0.0, -0.001)[1:] == (ST_LOST, EV_LOST_FLOOR)
    assert _mc(box, 0.171, 0.0, 0.5)[1:] == (ST_LOST, EV_LOST_WALL)
    assert _mc(box, 0.0, -0.2, 1.3)[1:] == (ST_LOST, EV_LOST_WALL)  # fell off the rim outside


def test_sphere_rests_on_the_floor_at_the_static_overlap():
    """Settled on the floor, the spring carries the weight: overlap m g / k_w."""
    k, g = 2e5, 9.81
    sim = Simulator(box_scene([(0.05, -0.03, R + 0.002, 0.0, 0.0, 0.0, R)], contact__wall__stiffness=k))
    sim.advance(0.5)
    assert sim.counter.lost == 0
    assert R - sim.state.pos[0, 2] == pytest.approx(_m(R) * g / k, rel=1e-6)
    assert np.abs(sim.state.vel).max() < 1e-9
    np.testing.assert_array_equal(sim.state.pos[0, :2], [0.05, -0.03])  # no sideways drift


@pytest.mark.parametrize("limit", [False, True])
def test_sphere_hits_a_side_wall_with_the_wall_restitution(limit):
    x0 = 0.17 - R - 0.001
    sc = box_scene(
        [(x0, 0.02, 0.6, 0.7, 0.0, 0.0, R)], contact__wall__restitution=0.6, contact__limit_force=limit, **FREE
    )
    sim = Simulator(sc)
    v_in = float(sim.state.vel[0, 0])
    t_start = t_end = None
    for _ in range(20000):
        sim.step_chunk(1)
        touching = sim.state.pos[0, 0] > 0.17 - R
        if touching and t_start is None:
            t_start = sim.t
        if t_start is not None and not touching:
            t_end = sim.t
            break
    for _ in range(5):
        sim.step_chunk(1)
    e_out = -float(sim.state.vel[0, 0]) / v_in
    e_ref = clipped_restitution(0.6)[0] if limit else 0.6
    assert e_out == pytest.approx(e_ref, rel=2e-3)
    if not limit:
        assert t_end - t_start == pytest.approx(contact_time(1e5, _m(R), 0.6), rel=0.02)
    assert sim.state.vel[0, 1] == 0.0 and sim.state.vel[0, 2] == 0.0


def test_box_scene_rules():
    with pytest.raises(SceneError, match="feed.mode = 'none'"):
        Scene.from_dict({"geometry.shape": "box"})
    with pytest.raises(SceneError, match="geometry.box_m"):
        Scene.from_dict({"geometry.shape": "box", "feed.mode": "none", "geometry.box_m": [0.3, 0.3, 0.0]})


def test_lattice_in_a_box_settles_without_loss():
    """A small lattice falls, bounces and settles; nothing escapes, the bed ends near its packed height."""
    pts = [
        (-0.17 + 0.011 + 0.022 * i, -0.17 + 0.011 + 0.022 * j, 0.011 + 0.022 * k, 0.0, 0.0, 0.0, R)
        for k in range(3)
        for j in range(3)
        for i in range(3)
    ]
    sim = Simulator(box_scene(pts, solver__dt=2e-5))
    sim.advance(0.4)
    z = sim.state.pos[:, 2]
    assert sim.counter.lost == 0 and len(sim.state) == 27
    assert z.max() == pytest.approx(5 * R, abs=2e-3) and np.abs(sim.state.vel).max() < 0.05


def test_one_and_two_threads_give_identical_states():
    """The one-thread pair pass and the thread team (two and three threads, each pair's force added to
    both particles in the same order) agree to the bit."""
    pts = [
        (-0.17 + 0.011 + 0.022 * i, -0.17 + 0.011 + 0.022 * j, 0.011 + 0.022 * k, 0.01 * i, -0.02 * j, 0.0, R)
        for k in range(4)
        for j in range(5)
        for i in range(5)
    ]
    states = []
    for threads in (1, 2, 3):
        sim = Simulator(box_scene(pts, solver__dt=2e-5))
        sim.engine.threads = threads
        sim.engine.team_min_particles = 0
        sim.advance(0.04)
        states.append((sim.state.pos.copy(), sim.state.vel.copy(), sim.state.omg.copy(), sim.rebuilds))
    p1, v1, w1, b1 = states[0]
    assert np.abs(w1).max() > 0  # contacts with friction happened
    for p2, v2, w2, b2 in states[1:]:
        assert b1 == b2
        np.testing.assert_array_equal(p1, p2)
        np.testing.assert_array_equal(v1, v2)
        np.testing.assert_array_equal(w1, w2)
