"""The Simulator end to end: invariant, determinism, time step rules, live changes, faults."""

import math

import numpy as np
import pytest

from conftest import still_machine
from tsm_sim.geometry import ST_LEFT
from tsm_sim.scene import Scene, SceneError
from tsm_sim.simulator import SimulationFault, Simulator


@pytest.fixture(scope="module")
def paper_run():
    sim = Simulator(Scene.from_file("config/paper_continuous.yaml"))
    rows = []
    sim.advance(1.0, rows.append)
    return sim, rows


def test_paper_run_invariant_and_feed(paper_run):
    sim, rows = paper_run
    assert sim.counter.lost == 0
    assert len(rows) == 10  # a report every 0.1 s, each one checked the invariant
    for row in rows:
        assert row["fed"] == row["in_machine"] + row["left"] + row["lost"]
        # fed on schedule (147/s), at most a few insertions waiting for room at the nozzle
        due = math.floor(147 * row["t"] + 1e-9)
        assert due - 5 <= row["fed"] <= due
    # particles that have left are not in the working arrays
    assert len(sim.state) == sim.in_machine
    assert np.all(sim.state.st < ST_LEFT)
    assert sim.max_overlap_ratio < 0.25
    s = sim.summary()
    assert sum(lv["present"] for lv in s["levels"]) == s["in_machine"]
    assert s["levels"][0]["gangue"] == 0


def test_deterministic_same_seed():
    a = Simulator(Scene.from_file("config/paper_continuous.yaml"))
    b = Simulator(Scene.from_file("config/paper_continuous.yaml"))
    c = Simulator(Scene.from_file("config/paper_continuous.yaml"), seed=7)
    for s in (a, b, c):
        s.advance(0.25)
    assert np.array_equal(a.state.pos, b.state.pos) and np.array_equal(a.state.omg, b.state.omg)
    assert not np.array_equal(a.state.rad, c.state.rad) or not np.array_equal(a.state.pos, c.state.pos)


def test_two_threads_give_the_same_result_as_one(monkeypatch):
    """The kernels write per particle only (no reductions across particles in the forces), so the
    thread count does not change a single bit; the chunking (report and feed times) is the same."""
    runs = []
    for threads in (1, 2):
        sim = Simulator(Scene.from_file("config/paper_batch.yaml"))
        sim.engine.threads = threads
        sim.advance(0.01)
        runs.append(sim)
    a, b = runs
    assert np.array_equal(a.state.pos, b.state.pos) and np.array_equal(a.state.vel, b.state.vel)
    assert np.array_equal(a.state.omg, b.state.omg)


def test_time_step_auto_and_refused():
    sc = Scene.from_file("config/paper_continuous.yaml")
    sim = Simulator(sc)
    tc = min(sim.contact_times())
    assert sim.dt == pytest.approx(tc / 10)
    # the lightest (10 mm) pair: m* = m/2, t_c = pi / omega_d
    m = 2500 * 4 / 3 * math.pi * 0.01**3
    z = -math.log(0.8) / math.sqrt(math.pi**2 + math.log(0.8) ** 2)
    assert tc == pytest.approx(math.pi / (math.sqrt(1e5 / (m / 2)) * math.sqrt(1 - z * z)), rel=1e-12)
    assert Simulator(sc.with_changes({"solver.dt": tc / 10})).dt == tc / 10
    with pytest.raises(SceneError, match=r"solver\.dt = .* t_c/10"):
        Simulator(sc.with_changes({"solver.dt": tc / 9}))


def test_live_changes():
    sim = Simulator(Scene.from_file("config/paper_continuous.yaml"))
    sim.advance(0.1)
    phi0 = sim.motion.phase(sim.t)
    sim.set_param("machine.speed_rpm", 100.0)
    assert sim.motion.phase(sim.t) == pytest.approx(phi0)  # no jump
    t0 = sim.t
    sim.advance(0.7)  # through the 0.5 s speed ramp: the phase gains the mean of 50 and 100 rpm over it
    T = sim.scene["machine.speed_ramp_time_s"]
    rpm = 2 * math.pi / 60
    assert sim.motion.phase(sim.t) - phi0 == pytest.approx(75 * rpm * T + 100 * rpm * (sim.t - t0 - T))
    # tilt ramps
    sim.set_param("machine.alpha_deg", 2.0)
    assert math.degrees(sim.motion.values(sim.t)["alpha"]) == pytest.approx(1.0)
    # stiffer contacts shorten the automatic step
    dt = sim.dt
    sim.set_param("contact.particle.stiffness", 4e5)
    assert sim.dt == pytest.approx(dt / 2, rel=0.05) or sim.dt < dt
    # refused changes leave everything as it was
    before = sim.scene
    for key, value in [
        ("geometry.levels", 4),
        ("machine.speed_rpm", 80),
        ("machine.speed_rpm", 1e9),
        ("machine.speed_rpm", float("nan")),
        ("mesh.model", "wire"),
    ]:
        with pytest.raises(SceneError):
            sim.set_param(key, value)
    assert sim.scene == before
    sim.set_param("solver.dt", sim.dt)
    with pytest.raises(SceneError, match="t_c/10"):
        sim.set_param("contact.particle.stiffness", 1e9)
    assert sim.scene["contact.particle.stiffness"] == 4e5
    rate_before = sim.feeder.rate
    sim.set_param("feed.rate", 50.0)
    assert sim.feeder.rate == 50.0 != rate_before


def _fault(sim, duration):
    """Advance until the expected SimulationFault; returns it."""
    with pytest.raises(SimulationFault) as info:
        sim.advance(duration)
    return info.value


def test_escape_stops_the_run_at_the_last_good_state():
    # a particle placed beyond the wall (not in an outlet) escapes: the run stops, saying who, where, when
    sc = still_machine([(0.0, 0.805, 0.12, 0.0, 0.0, 0.0, 0.01), (0.0, 0.0, 0.3, 0.0, 0.0, 0.0, 0.01)])
    sim = Simulator(sc)
    f = _fault(sim, 0.01)
    assert f.info["kind"] == "escape" and f.info["pid"] == 0 and f.info["level"] == 1 and "wall" in f.info["detail"]
    assert "particle 0" in str(f) and "contact.wall.stiffness" in str(f)
    # nothing lost: the state is the one before the failing stretch, the invariant holds with lost = 0
    assert sim.t == f.info["t_last_good"] == f.last_good["t"] and sim.counter.lost == 0
    assert sim.fed == sim.in_machine == 2 and len(f.last_good["pid"]) == 2
    assert sim.summary()["faults"][0]["pid"] == 0


def test_nan_stops_the_run():
    sc = still_machine([(0.1, 0.0, 0.3, 0.0, 0.0, 0.0, 0.01), (-0.1, 0.0, 0.3, 0.0, 0.0, 0.0, 0.01)])
    sim = Simulator(sc)
    sim.state.vel[1, 0] = np.nan
    f = _fault(sim, 0.001)
    assert f.info["kind"] == "nan" and f.info["pid"] == 1 and "NaN" in f.info["detail"]
    assert sim.counter.lost == 0 and sim.fed == sim.in_machine == 2


def test_runaway_overlap_stops_the_run():
    # a soft wall (k = 20 N/m) cannot stop a 10 mm glass sphere at 2 m/s within half a radius; the step
    # is t_c/40 so that one step's travel (1.8 mm) is well below the half radius it must be caught at
    sc = still_machine(
        [(0.0, 0.0, 0.10, 0.0, 0.0, -2.0, 0.01)],
        contact__wall__stiffness=20.0,
        contact__particle__stiffness=20.0,
        solver__gravity=0.0,
        solver__dt_divisor=40.0,
    )
    sim = Simulator(sc)
    f = _fault(sim, 0.2)
    assert f.info["kind"] == "overlap" and f.info["pid"] == 0 and "of its radius" in f.info["detail"]
    # located to the step: the sphere is then past half a radius into the floor (z_floor = 0.05 m), by
    # less than one step's travel at 2 m/s
    depth = 0.06 - f.info["position"][2]
    assert 0.005 < depth < 0.005 + 2.0 * sim.dt
    assert sim.t < f.info["t"] and sim.counter.lost == 0


def test_speed_jump_stops_the_run():
    sc = still_machine([(0.1, 0.0, 0.3, 0.0, 0.0, 0.0, 0.01), (-0.1, 0.0, 0.3, 0.0, 0.0, 0.0, 0.01)])
    sim = Simulator(sc)
    sim.state.vel[0] = (0.0, 0.0, 10.0 * sim.speed_limit())
    f = _fault(sim, 0.001)
    assert f.info["kind"] == "speed" and f.info["pid"] == 0 and "m/s" in f.info["detail"]


def test_position_verlet_free_fall():
    """Both integrators are exact for constant acceleration."""
    for integ in ("velocity_verlet", "position_verlet"):
        sc = still_machine([(0.1, 0.0, 0.62, 0.3, 0.0, 0.0, 0.01)], solver__integrator=integ)
        sim = Simulator(sc)
        sim.advance(0.1)
        t = sim.t
        assert sim.state.pos[0, 0] == pytest.approx(0.1 + 0.3 * t, rel=1e-9)
        assert sim.state.pos[0, 2] == pytest.approx(0.62 - 0.5 * 9.81 * t * t, rel=1e-9)


def test_batch_and_stepped_scenes_run():
    sc = Scene.from_file("config/paper_batch.yaml")
    sim = Simulator(sc)
    assert sim.fed == 3483 and sim.in_machine == 3483
    # at rest relative to the vessel at t = 0: each particle moves with the vessel point under it
    r, A, rd, Ad, _ = sim.motion.frame(0.0)
    ql = (sim.state.pos - r) @ A.T
    vl = (sim.state.vel - rd) @ A.T + (sim.state.pos - r) @ Ad.T
    assert np.abs(vl).max() < 1e-12
    assert ql[:, 2].min() > sim.geometry.z[-1] and ql[:, 2].max() < sim.geometry.z_top
    sim.advance(0.02)
    assert sim.counter.lost == 0
    st = Simulator(Scene.from_file("config/stepped.yaml"))
    st.advance(0.3)
    assert 40 <= st.fed <= 44 and st.counter.lost == 0


def test_rotation_skipped_without_friction_changes_nothing():
    """With both friction coefficients 0 the torques vanish, so skipping rotation (contact.rot False, the
    default then) gives the same bits as integrating it (what bench.skips times)."""
    sc = Scene.from_file("config/paper_batch.yaml").with_changes(
        {"contact.particle.friction": 0.0, "contact.wall.friction": 0.0}
    )
    a = Simulator(sc)
    b = Simulator(sc)
    assert a.contact.rot is False
    b.contact = b.contact._replace(rot=True)
    for s in (a, b):
        s.advance(0.02)
    assert np.array_equal(a.state.pos, b.state.pos) and np.array_equal(a.state.vel, b.state.vel)
    assert not np.any(b.state.omg)


@pytest.mark.parametrize("integrator", ["velocity_verlet", "position_verlet"])
def test_a_blocked_nozzle_retried_inside_the_kernel_call_gives_the_same_run(monkeypatch, integrator):
    """A kernel call makes the blocked nozzle's retries itself (simulator.MAX_FOLDED_TRIES at a time, where
    the feed would otherwise end a call at each): the same run to the last bit, in fewer calls. A feed
    four times the paper's rate keeps the nozzle blocked most of the time."""
    import tsm_sim.simulator as simulator_module
    from tsm_sim.state import FIELDS

    scene = Scene.from_file("config/paper_continuous.yaml").with_changes(
        {"feed.rate": 600.0, "solver.integrator": integrator}
    )

    def run(tries):
        monkeypatch.setattr(simulator_module, "MAX_FOLDED_TRIES", tries)
        sim = Simulator(scene)
        calls = []
        real = sim.engine.run

        def counting(*args, **kw):
            calls.append(kw.get("nozzle", args[8] if len(args) > 8 else None))
            return real(*args, **kw)

        monkeypatch.setattr(sim.engine, "run", counting)
        sim.advance(0.2)
        return sim, calls

    apart, calls_apart = run(0)
    folded, calls_folded = run(64)
    assert all(noz is None for noz in calls_apart)
    assert sum(noz is not None for noz in calls_folded) > 0
    assert len(calls_folded) < len(calls_apart) / 2
    assert apart.delayed == folded.delayed > 0
    assert (apart.t, apart.steps, apart.fed, apart.rebuilds) == (folded.t, folded.steps, folded.fed, folded.rebuilds)
    assert apart.feeder._u_at == folded.feeder._u_at  # the same uniforms used
    for name in FIELDS:
        np.testing.assert_array_equal(getattr(apart.state, name), getattr(folded.state, name), err_msg=name)
    assert apart.series == folded.series
