"""Fast cases of the stability matrix (bench.stability): healthy runs hold no fault, lost = 0 and bounded
overlaps; the elastic closed box keeps its energy."""

import pytest

from bench import stability as st


def test_elastic_closed_box_keeps_its_energy():
    row = st.elastic_box(20_000, samples=100)
    assert row["fault"] is None and row["lost"] == 0
    assert abs(row["energy_drift"]) < 1e-3
    # a sample taken inside a contact misses the spring's share (a few %), never more energy than at the start
    assert 0.9 < row["energy_min"] and row["energy_max"] < 1.001


def test_particles_inserted_touching_stay_healthy():
    row = st.run_case("touching", st.touching_scene(n=3, layers=2), 0.1)
    assert row["ok"], row
    # the vessel moves under them from t = 0 (50 rpm, eccentric): they are hit, well within half a radius
    assert row["in_machine"] == 18 and row["max_overlap_ratio"] < 0.5


def test_speed_jump_to_250_rpm_is_ramped_and_healthy():
    row = st.run_case(
        "jump", st.paper(**{"machine.speed_rpm": 1.0, **st.STIFF}), 0.6, jumps=[(0.1, "machine.speed_rpm", 250.0)]
    )
    assert row["ok"], row["fault"]
    assert row["lost"] == 0 and row["max_overlap_ratio"] < 0.5


def test_eccentricity_beyond_the_inlet_is_refused_with_the_remedy():
    from tsm_sim.scene import SceneError
    from tsm_sim.simulator import Simulator

    with pytest.raises(SceneError, match="geometry.inlet_radius_m"):
        Simulator(st.paper(**{"machine.eccentricity_m": 0.3}))
    Simulator(st.paper(**{"machine.eccentricity_m": 0.3, "geometry.inlet_radius_m": st.WIDE_INLET_M}))
