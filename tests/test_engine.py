"""The engine's data layout: column-major particle fields, one compiled variant per kernel, and states of
fewer than two rows (which numpy calls both C- and Fortran-contiguous) run padded with inert rows."""

import os
import subprocess
import sys

import numpy as np

from conftest import still_machine
from tsm_sim.bundles import SOA_ARRAYS, new_work
from tsm_sim.contact import damping_law_coefficient
from tsm_sim.engine import MIN_ROWS
from tsm_sim.scene import Scene
from tsm_sim.simulator import Simulator
from tsm_sim.state import ParticleState, kernel_layout

FIELDS3 = ("pos", "vel", "omg", "frc", "trq", "prev")


def _assert_kernel_layout(state):
    for name in FIELDS3:
        a = getattr(state, name)
        assert a.ndim == 2 and a.shape[1] == 3 and a.flags.f_contiguous, name
    for name in ("rad", "mass", "imass", "inv_i", "lev", "st", "pid", "cls"):
        assert getattr(state, name).flags.c_contiguous, name


def test_state_fields_stay_column_major_through_append_compact_and_restore():
    s = ParticleState()
    pos = np.arange(15.0).reshape(5, 3)
    zeros, ones = np.zeros(5, int), np.ones(5, int)
    s.append(pos, np.zeros((5, 3)), np.full(5, 0.01), 2500.0, zeros, ones, np.arange(5), 1e-4, 9.81)
    _assert_kernel_layout(s)
    assert np.array_equal(s.pos, pos)  # the values, whatever the layout
    s.st[1] = 2
    assert s.compact() == 1
    _assert_kernel_layout(s)
    assert np.array_equal(s.pid, [0, 2, 3, 4])
    assert np.array_equal(s.pos, pos[[0, 2, 3, 4]])  # an (N, 3) field is taken column by column
    # a field replaced by a C-ordered copy is put back in the kernels' layout by particles(), and the
    # bundle then holds the state's own arrays (what a kernel writes stays in the state)
    s.vel = np.ascontiguousarray(s.vel + 1.0)
    p = s.particles()
    _assert_kernel_layout(s)
    p.vel[0, 0] = 42.0
    assert s.vel[0, 0] == 42.0
    assert kernel_layout(s.vel) is s.vel


def test_work_struct_of_arrays_are_three_rows():
    w = new_work(10, 4, 8)
    for name in SOA_ARRAYS:
        a = getattr(w, name)
        assert a.shape == (3, 10) and a.flags.c_contiguous, name


def test_a_lone_sphere_falls_as_the_closed_form():
    # one sphere in free fall (fewer than MIN_ROWS rows: the engine adds an inert row for the call);
    # velocity Verlet is exact for constant acceleration
    assert MIN_ROWS == 2
    g = 9.81
    sim = Simulator(still_machine([(0.1, 0.2, 0.5, 0.3, 0.0, 0.0, 0.01)], solver__gravity=g))
    sim.advance(0.05)
    t = sim.t
    assert len(sim.state) == 1 and int(sim.state.pid[0]) == 0
    _assert_kernel_layout(sim.state)
    x, y, z = sim.state.pos[0]
    assert abs(x - (0.1 + 0.3 * t)) < 1e-12
    assert y == 0.2
    assert abs(z - (0.5 - 0.5 * g * t * t)) < 1e-9
    assert abs(sim.state.vel[0, 2] + g * t) < 1e-9


def test_each_row_carries_its_own_wall_damping_after_the_builds_sort():
    # the kernels keep the wall law's damping coefficient per row (it depends on the mass only), set at
    # each build after the spatial sort has reordered the rows: it must be the row's own, c_w(m_i)
    sim = Simulator(Scene.defaults())
    sim.advance(1.0)  # particles of several sizes fed, sorted in space at every build
    n = len(sim.state)
    assert len(np.unique(sim.state.mass)) > 3
    sim._run_kernel(200)  # the state as the last build left it (no compaction after it)
    w = sim.engine._work[3]
    c = sim.contact
    want = [damping_law_coefficient(c.law_w, c.kw, m) for m in sim.state.mass]
    assert np.array_equal(w.cw[:n], want)
    # heavier spheres are damped more: c_w = 2 zeta_d sqrt(k m) grows with m
    order = np.argsort(sim.state.mass)
    assert np.all(np.diff(w.cw[:n][order]) >= 0.0)


def _bed(n_side=4, r=0.004, gap=0.0012, z0=0.07):
    """A small lattice of spheres above the centre of a still vessel's floor (falling into a bed)."""
    out = []
    step = 2 * r + gap
    for i in range(n_side):
        for j in range(n_side):
            for k in range(3):
                x = (i - (n_side - 1) / 2) * step + 1e-4 * k
                y = (j - (n_side - 1) / 2) * step - 1e-4 * i
                out.append((x, y, z0 + k * step, 0.0, 0.0, -0.1 * k, r * (1.0 - 0.05 * ((i + j + k) % 3))))
    return out


def test_a_still_vessels_run_does_not_depend_on_where_it_is_cut_into_calls():
    # the engine keeps the half list from one call to the next while it holds (the rows as the last call
    # left them): a bed falling onto the floor for 0.11 s in one call and in six calls is the same
    # trajectory to the last bit, with the same builds (a call no longer starts with a build of its own).
    # A still vessel: a moving one's time is summed call by call, so its frame differs in the last bits
    scene = still_machine(_bed())
    one, six = Simulator(scene), Simulator(scene)
    k = int(0.11 / one.dt) // 6
    assert one.step_chunk(6 * k) == 6 * k
    for _ in range(6):
        assert six.step_chunk(k) == k
    assert len(one.state) == len(six.state) == 48
    for name in ("pos", "vel", "omg", "frc", "trq", "lev", "st", "pid"):
        assert np.array_equal(getattr(one.state, name), getattr(six.state, name)), name
    assert one.rebuilds == six.rebuilds
    # the bed moved: it fell and its spheres touched (else the test would prove nothing)
    assert one.rebuilds > 2 and one.max_overlap_ratio > 0.0


def test_rows_added_between_calls_get_a_new_list():
    # a sphere appended between two calls (as the feed does), overlapping one already there, meets it at
    # once: the rows changed, so the call starts with a build. Equal and opposite impulses, apart.
    r = 0.004
    sim = Simulator(
        still_machine([(0.0, 0.0, 0.15, 0.0, 0.0, 0.0, r), (0.05, 0.0, 0.15, 0.0, 0.0, 0.0, r)], solver__gravity=0.0)
    )
    sim.step_chunk(10)
    builds = sim.rebuilds
    m = float(sim.state.mass[0])
    sim.state.append(
        np.array([[0.0018, 0.0, 0.15 + 1.8 * r]]),
        np.zeros((1, 3)),
        np.array([r]),
        m / (4.0 / 3.0 * np.pi * r**3),
        np.zeros(1, np.int64),
        np.ones(1, np.int64),
        np.array([7]),
        sim.dt,
        0.0,
    )
    sim.step_chunk(1)
    assert sim.rebuilds == builds + 1
    new, old = (int(np.flatnonzero(sim.state.pid == k)[0]) for k in (7, 0))
    assert sim.state.vel[new, 2] > 0.0 > sim.state.vel[old, 2]
    p = sim.state.mass[new] * sim.state.vel[new] + sim.state.mass[old] * sim.state.vel[old]
    assert np.all(np.abs(p) < 1e-12 * m * abs(sim.state.vel[new, 2]))


def test_a_row_moved_between_calls_gets_a_new_list():
    # a sphere put by hand onto another between two calls (far beyond the skin from where the last build
    # saw it) must meet it at once: the kept list does not hold it, and the kernels' skin test builds a
    # new one in the first step. Without gravity or walls near, the pair's contact alone acts: equal and
    # opposite impulses, pushing apart.
    r = 0.004
    sim = Simulator(
        still_machine([(-0.02, 0.0, 0.15, 0.0, 0.0, 0.0, r), (0.02, 0.0, 0.15, 0.0, 0.0, 0.0, r)], solver__gravity=0.0)
    )
    sim.step_chunk(10)
    assert np.all(sim.state.vel == 0.0)
    builds = sim.rebuilds
    a, b = (0, 1) if sim.state.pid[0] == 0 else (1, 0)
    sim.state.pos[a] = sim.state.pos[b] + (1.8 * r, 0.0, 0.0)  # 10 % of a radius deep
    sim.step_chunk(1)
    assert sim.rebuilds == builds + 1
    va, vb = sim.state.vel[a], sim.state.vel[b]
    assert va[0] > 0.0 > vb[0]  # pushed apart along x
    ma, mb = sim.state.mass[a], sim.state.mass[b]
    assert abs(ma * va[0] + mb * vb[0]) < 1e-12 * ma * abs(va[0])


def test_every_kernel_compiles_once_from_an_empty_machine_to_many_particles(tmp_path):
    # the default scene starts empty (no rows), runs through one and two rows to hundreds, on one thread
    # and then on a team of two: each kernel keeps one compiled variant (a second layout, or a literal
    # bound where the team passes an int64, would compile every row kernel again). An empty numba cache,
    # so that the kernels called from the top-level loops are compiled here, not loaded inside them.
    code = (
        "import numba, sys\n"
        "from tsm_sim.scene import Scene\n"
        "from tsm_sim.simulator import Simulator\n"
        "import tsm_sim.integrate as i, tsm_sim.neighbours as n, tsm_sim.kinematics as k, tsm_sim.forces as f\n"
        "import tsm_sim.crew as c\n"
        "s = Simulator(Scene.defaults()); s.advance(0.6)\n"
        "assert len(s.state) > 50, len(s.state)\n"
        "s.engine.threads, s.engine.team_min_particles = 2, 2\n"
        "s.advance(0.05)\n"
        "assert s.engine._team is not None\n"
        "seen = [(m.__name__, a, len(d.signatures)) for m in (i, n, k, f, c) for a, d in vars(m).items()\n"
        "        if isinstance(d, numba.core.registry.CPUDispatcher) and len(d.signatures) > 0]\n"
        "names = {a for _, a, _ in seen}\n"
        "kernels = {'run_chunk', 'machine_rows', 'kick_drift', 'pair_rows', 'fill_rows', 'crew_barrier', 'balance'}\n"
        "assert kernels <= names, names\n"
        "many = [x for x in seen if x[2] > 1]\n"
        "print(many); sys.exit(1 if many else 0)\n"
    )
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "numba"))
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600, env=env)
    assert r.returncode == 0, r.stdout + r.stderr
