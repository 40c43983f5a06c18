"""The thread team (tsm_sim.team): the same bits as the one-thread sweep for any team size, with events,
rebuilds, both integrators and a neighbour list that outgrows its width mid-call."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import still_machine
from tsm_sim import engine as tt_engine
from tsm_sim import team as tt
from tsm_sim.scene import Scene
from tsm_sim.simulator import Simulator

R = 0.01
ROOT = Path(__file__).resolve().parents[1]


def box_lattice(nx=5, ny=5, nz=4, **changes):
    pts = [
        (-0.17 + 0.011 + 0.022 * i, -0.17 + 0.011 + 0.022 * j, 0.011 + 0.022 * k, 0.01 * i, -0.02 * j, 0.0, R)
        for k in range(nz)
        for j in range(ny)
        for i in range(nx)
    ]
    # a small skin, so that the list is rebuilt within the short runs
    return still_machine(
        pts,
        geometry__shape="box",
        geometry__box_m=[0.34, 0.34, 1.2],
        solver__dt=2e-5,
        solver__skin_ratio=0.4,
        **changes,
    )


def run(scene, duration, threads, width=None, cells=None):
    sim = Simulator(scene)
    sim.engine.threads = threads
    sim.engine.team_min_particles = 0  # the team even for these small scenes
    if width is not None:
        sim.engine.width = width
    if cells is not None:
        sim.engine.cells = cells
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
    assert np.abs(one.state.omg).max() > 0 and one.rebuilds > 1  # friction contacts and rebuilds happened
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
    """A call whose build needs a wider list stops mid-step; the engine restores the state and repeats
    it with the width needed, with the same bits as a run that never ran short."""
    from tsm_sim import engine as eng

    calls = []
    real = eng.run_chunk

    def counting(*args):
        calls.append(args[-1].nb.shape[1])  # w, the scratch
        return real(*args)

    monkeypatch.setattr(eng, "run_chunk", counting)
    scene = box_lattice()
    one = run(scene, 0.02, 1)
    calls.clear()
    narrow = run(scene, 0.02, 1, width=1)
    assert calls[0] == 1 and calls[1] > 1
    assert_same(one, narrow)


def test_rebuilds_grow_a_small_list_and_cell_grid():
    """The team's own overflow checks: a list width or a cell grid below what a build needs stops the
    call with the sizes needed; the engine repeats it, with the same bits as one thread."""
    scene = box_lattice()
    one = run(scene, 0.02, 1)
    for width, cells in ((1, None), (None, 1)):
        two = run(scene, 0.02, 2, width=width, cells=cells)
        assert two.engine.width > 1 and two.engine.cells > 1
        assert_same(one, two)


def test_the_portable_fallback_gives_the_same_bits(tmp_path):
    """Without the x86-64 Linux intrinsics (TSM_TEAM_PORTABLE=1: no PAUSE, no futex sleep) the team
    still runs and gives the bits of one thread (a child process: the choice is made at import)."""
    code = (
        "import numpy as np, sys; sys.path.insert(0, 'tests'); from test_team import box_lattice, run; "
        "from tsm_sim import lowlevel; assert not lowlevel.NATIVE; s = run(box_lattice(), 0.02, 2); "
        "np.save(sys.argv[1], np.concatenate([s.state.pos, s.state.vel, s.state.omg]))"
    )
    env = dict(os.environ, TSM_TEAM_PORTABLE="1")
    out = tmp_path / "portable.npy"
    subprocess.run(
        [sys.executable, "-c", code, str(out)],
        check=True,
        env=env,
        timeout=900,
        cwd=str(ROOT),
    )
    one = run(box_lattice(), 0.02, 1)
    np.testing.assert_array_equal(np.load(out), np.concatenate([one.state.pos, one.state.vel, one.state.omg]))


def test_the_team_runs_the_loop_warm_up_compiled():
    """The team runs the one-thread engine's compiled loop: after warm_up on one thread, a run on a team
    (switched on by TSM_TEAM_THREADS, or on the engine) compiles nothing more (a child process: the team
    size is read at import)."""
    code = (
        "import sys; sys.path.insert(0, 'tests'); from test_team import box_lattice; "
        "from tsm_sim import integrate; from tsm_sim.simulator import Simulator, warm_up; "
        "warm_up(); assert len(integrate.run_chunk.signatures) == 1, integrate.run_chunk.signatures; "
        "s = Simulator(box_lattice()); s.engine.team_min_particles = 0; s.advance(0.002); "
        "assert s.engine._team is not None and s.steps == 100, s.steps; "
        "s = Simulator(box_lattice()); s.engine.threads = 3; s.engine.team_min_particles = 0; s.advance(0.002); "
        "assert s.engine._team.nthreads == 3; "
        "assert len(integrate.run_chunk.signatures) == 1, integrate.run_chunk.signatures"
    )
    env = dict(os.environ, TSM_TEAM_THREADS="2")
    r = subprocess.run(
        [sys.executable, "-c", code],
        env=env,
        timeout=900,
        capture_output=True,
        text=True,
        cwd=str(ROOT),
    )
    assert r.returncode == 0, r.stdout + r.stderr


def test_team_size_is_checked():
    with pytest.raises(ValueError, match="team threads: 0 is not allowed"):
        tt.Team(0)


def test_the_team_keeps_its_threads_from_call_to_call_and_ends_them_when_closed():
    import threading
    import time

    def workers():
        return [th for th in threading.enumerate() if getattr(th, "_target", None) is tt._serve]

    before = len(workers())
    sim = run(box_lattice(), 0.002, 3)
    assert len(workers()) == before + 2  # two threads besides the caller's, started once
    sim.advance(0.002)
    assert len(workers()) == before + 2
    sim.engine._team.close()
    deadline = time.monotonic() + 10.0
    while len(workers()) > before and time.monotonic() < deadline:
        time.sleep(0.01)
    assert len(workers()) == before
    sim.advance(0.002)  # a closed team starts new threads on its next call
    assert len(workers()) == before + 2
    assert_same(run(box_lattice(), 0.006, 1), sim)


def test_a_blocked_nozzle_retried_inside_the_team_call_gives_the_bits_of_one_thread(monkeypatch):
    """The team makes a blocked nozzle's retries inside its call as one thread does (a phase between two
    barriers): the bits of one thread, and of one thread whose every retry ends its call."""
    import tsm_sim.simulator as simulator_module

    scene = Scene.from_file(ROOT / "config" / "paper_continuous.yaml").with_changes({"feed.rate": 600.0})
    calls = []
    real = tt.run_chunk

    def counting(crew, *args):
        if crew.tid == 0:
            calls.append(args[0].noz.tries)
        return real(crew, *args)

    monkeypatch.setattr(tt, "run_chunk", counting)
    two = run(scene, 0.2, 2)
    assert sum(tries > 0 for tries in calls) > 0  # the team's calls made retries
    one = run(scene, 0.2, 1)
    monkeypatch.setattr(simulator_module, "MAX_FOLDED_TRIES", 0)
    apart = run(scene, 0.2, 1)
    for other in (one, apart):
        assert_same(two, other)
        assert (two.t, two.fed, two.delayed) == (other.t, other.fed, other.delayed)


def test_the_auto_team_switches_between_the_paths_with_the_bits_of_one_thread():
    """TSM_TEAM_THREADS=auto: the chooser moves the calls between the team and one thread (windows of no
    time here, so every call ends one); the run keeps the bits of one thread."""
    sim = Simulator(box_lattice())
    sim.engine.threads = "auto"
    sim.engine._threads = 2  # a team of two even on a one-core machine
    sim.engine.team_min_particles = 0
    sim.engine.chooser = tt_engine.PathChooser(probe_s=0.0, keep_s=0.0)
    calls = []
    real = sim.engine.run

    def counting(*args, **kwargs):
        calls.append(sim.engine.uses_team(len(sim.state)))
        return real(*args, **kwargs)

    sim.engine.run = counting
    for _ in range(10):
        sim.advance(0.002)
    assert sim.engine.auto and True in calls and False in calls
    assert 0 < sim.engine.team_particle_steps < sim.engine.particle_steps
    one = Simulator(box_lattice())
    one.engine.threads = 1
    for _ in range(10):
        one.advance(0.002)
    assert_same(one, sim)


def test_the_chooser_runs_the_faster_path_and_probes_the_other():
    """PathChooser on given costs per particle-step: after one probe window of each path it keeps the
    faster, gives the other a probe window after each kept window, and follows a change of which is
    faster within one kept and one probe window."""
    chooser = tt_engine.PathChooser(probe_s=1.0, keep_s=10.0)
    cost = {True: 2e-9, False: 1e-9}  # the team slower (its second core taken)
    spent = {True: 0.0, False: 0.0}
    for _ in range(1000):  # 100 s of kernel time in calls of 0.1 s
        path = chooser.team
        spent[path] += 0.1
        chooser.record(0.1, round(0.1 / cost[path]))
    assert chooser.cost[True] == pytest.approx(2e-9) and chooser.cost[False] == pytest.approx(1e-9)
    assert spent[True] == pytest.approx(100.0 / 11.0, abs=1.0)  # probes only: 1 s in every 11 s
    cost[True] = 0.5e-9  # the core is free again: the team faster
    switched = None
    for k in range(200):
        path = chooser.team
        chooser.record(0.1, round(0.1 / cost[path]))
        if chooser.team and not chooser.probing and switched is None:
            switched = 0.1 * (k + 1)
    assert switched is not None and switched <= 11.0 + 1e-9
    assert chooser.team and not chooser.probing


def test_the_chooser_probes_again_when_the_rows_have_grown():
    """A machine that fills: one thread faster below 600 rows, the team faster above (its barriers weigh
    less). A choice of one thread made at 400 rows holds only until the rows have grown by row_drift: the
    team runs again within one probe window of that, long before the kept window's keep_s is over; with
    no row drift the choice holds for the whole keep_s."""

    def run(row_drift):
        chooser = tt_engine.PathChooser(probe_s=1.0, keep_s=100.0, row_drift=row_drift)
        rows = 400
        on_team_from = None
        for k in range(600):  # calls of 0.1 s, two more rows each
            path = chooser.team
            cost = (2e-9 if rows < 600 else 1e-9) if path else 1.5e-9
            chooser.record(0.1, round(0.1 / cost), rows)
            if k >= 20 and chooser.team and not chooser.probing and on_team_from is None:
                on_team_from = rows
            rows += 2
        return on_team_from

    # the probes of both at 400-440 rows choose one thread; it is kept until the rows reach 1.3 x those of
    # its window's start, the team's probe at 578-600 rows is still slower, one thread is kept from 600
    # rows, and the next drift's probe (from 780 rows) finds the team faster
    grown = run(1.3)
    assert grown is not None and grown <= 600 * 1.3 + 2 * 20
    assert run(float("inf")) is None  # 60 s of one thread: the keep window never ends in this run


def test_the_team_setting_is_checked():
    auto, threads = tt_engine.team_setting("auto")
    assert auto and 1 <= threads <= tt_engine.TEAM_AUTO_MAX
    assert tt_engine.team_setting("3") == (False, 3)
    for bad in ("0", "65", "two", ""):
        with pytest.raises(
            ValueError, match="TSM_TEAM_THREADS: .* is not allowed; use auto or a team size from 1 to 64"
        ):
            tt_engine.team_setting(bad)


def test_a_bad_team_setting_is_refused_at_the_command_line():
    env = dict(os.environ, TSM_TEAM_THREADS="many")
    r = subprocess.run(
        [sys.executable, "-m", "tsm_sim.cli", "run", str(ROOT / "config" / "two_spheres.yaml"), "--duration", "0.01"],
        env=env,
        timeout=300,
        capture_output=True,
        text=True,
        cwd=str(ROOT),
    )
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert "TSM_TEAM_THREADS: 'many' is not allowed" in r.stderr
