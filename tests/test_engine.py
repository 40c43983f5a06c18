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
        "s = Simulator(Scene.defaults()); s.advance(0.6)\n"
        "assert len(s.state) > 50, len(s.state)\n"
        "s.engine.threads, s.engine.team_min_particles = 2, 2\n"
        "s.advance(0.05)\n"
        "assert s.engine._team is not None\n"
        "seen = [(m.__name__, a, len(d.signatures)) for m in (i, n, k, f) for a, d in vars(m).items()\n"
        "        if isinstance(d, numba.core.registry.CPUDispatcher) and len(d.signatures) > 0]\n"
        "names = {a for _, a, _ in seen}\n"
        "assert {'pass_one', 'pair_rows', 'fill_rows', 'cross_rows'} <= names, names\n"
        "many = [x for x in seen if x[2] > 1]\n"
        "print(many); sys.exit(1 if many else 0)\n"
    )
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "numba"))
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600, env=env)
    assert r.returncode == 0, r.stdout + r.stderr
