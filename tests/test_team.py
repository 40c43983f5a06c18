"""The thread team (tsm_sim.team): the same bits as the one-thread sweep for any team size, with events,
rebuilds, both integrators and a neighbour list that outgrows its width mid-call."""
import numpy as np
import pytest

from conftest import still_machine
from tsm_sim import team as tt
from tsm_sim.scene import Scene
from tsm_sim.simulator import Simulator

R = 0.01


def box_lattice(nx=5, ny=5, nz=4, **changes):
    pts = [(-0.17 + 0.011 + 0.022 * i, -0.17 + 0.011 + 0.022 * j, 0.011 + 0.022 * k, 0.01 * i, -0.02 * j, 0.0, R)
           for k in range(nz) for j in range(ny) for i in range(nx)]
    return still_machine(pts, geometry__shape="box", geometry__box_m=[0.34, 0.34, 1.2], solver__dt=2e-5,
                         **changes)


def run(scene, duration, threads):
    sim = Simulator(scene)
    sim.team_threads = threads
    sim.team_min_particles = 0    # the team even for these small scenes
    sim.advance(duration)
    return sim


def assert_same(a, b):
    for name in ("pos", "vel", "omg", "frc", "trq", "lev", "st", "pid"):
        np.testing.assert_array_equal(getattr(a.state, name), getattr(b.state, name), err_msg=name)
    assert a.rebuilds == b.rebuilds and a.steps == b.steps
    assert a.max_overlap_ratio == b.max_overlap_ratio


@pytest.mark.parametrize("integrator", ["velocity_verlet", "position_verlet"])
def test_team_sizes_give_the_bits_of_one_thread(integrator):
    scene = box_lattice(solver__integrator=integrator)
    one = run(scene, 0.04, 1)
    assert np.abs(one.state.omg).max() > 0 and one.rebuilds > 1   # friction contacts and rebuilds happened
    for threads in (2, 3):
        assert_same(one, run(scene, 0.04, threads))


def test_team_with_exits_and_crossings_matches_one_thread():
    """The paper's continuous scene: feed, deck crossings and exits (events collected in row order)."""
    scene = Scene.from_file("config/paper_continuous.yaml")
    one = run(scene, 1.2, 1)
    two = run(scene, 1.2, 2)
    assert one.fed > 100 and len(one.counter.cross_t) > 0
    assert_same(one, two)
    assert one.fed == two.fed
    assert (one.counter.cross_t, one.counter.exit_t) == (two.counter.cross_t, two.counter.exit_t)


def test_a_list_that_outgrows_its_width_repeats_the_call(monkeypatch):
    """A call that reports too small a list (the state then mid-step) is restored and repeated."""
    real = tt.run_chunk_team
    calls = []

    def narrow_first(team, *args):
        *head, nb_width, cells = args
        calls.append(nb_width)
        if len(calls) == 1:
            width, cells, ok = real(team, *head, nb_width, cells)
            assert ok
            return 1, cells, False   # as if a rebuild had overflowed, after the state moved on
        return real(team, *head, nb_width, cells)

    monkeypatch.setattr(tt, "run_chunk_team", narrow_first)
    scene = box_lattice()
    one = run(scene, 0.02, 1)
    two = run(scene, 0.02, 2)
    assert len(calls) >= 2 and calls[1] == 1
    assert_same(one, two)


def test_rebuilds_grow_a_small_list_and_cell_grid():
    """The team's own overflow checks: a list width or a cell grid below what a rebuild needs aborts the
    call with the sizes needed; the simulator then repeats it, with the same bits as one thread."""
    scene = box_lattice()
    sim = Simulator(scene)
    s = sim.state
    args = (tt.Team(2), 2000, 0.0, sim.integrator, s.pos.copy(), s.vel.copy(), s.omg.copy(), s.frc.copy(),
            s.trq.copy(), s.prev.copy(), s.rad, s.mass, s.inv_i, s.lev.copy(), s.st.copy(), s.pid, sim.motion.packed(),
            sim.geo, sim.prm, sim._ev_kind, sim._ev_pid, sim._ev_lev, sim._ev_t, sim._ev_pos, sim._ev_n, sim._stats)
    width, cells, ok = tt.run_chunk_team(*args, 8, 1)
    assert not ok and cells > 1
    width, cells2, ok = tt.run_chunk_team(*args, 8, cells)
    assert ok and cells2 == cells
    one = run(scene, 0.02, 1)
    two = Simulator(scene)
    two.team_threads = 2
    two.team_min_particles = 0
    two._team_cells = 1
    two.advance(0.02)
    assert two._team_cells > 1
    assert_same(one, two)


def test_team_size_is_checked():
    with pytest.raises(ValueError, match="team threads: 0 is not allowed"):
        tt.Team(0)
