"""The stiffness an operating point needs (tsm_sim.operating) and how the Simulator applies it live."""

import math

import numpy as np
import pytest

from tsm_sim.contact import contact_time
from tsm_sim.kinematics import MachineMotion
from tsm_sim.operating import OVERLAP_TARGET, impact_speed, stiffness_floor, wall_speed
from tsm_sim.scene import Scene, SceneError
from tsm_sim.simulator import Simulator

WIDE_INLET = {"geometry.inlet_radius_m": 0.45}  # the inlet check passes at every eccentricity used here


def scene(**kw):
    return Scene.defaults().with_changes({**WIDE_INLET, **{k.replace("__", "."): v for k, v in kw.items()}})


def test_wall_speed_of_an_untilted_tumbler_is_its_orbit():
    """Untilted, the tumbling vessel translates on a circle of radius eps: every point moves at omega eps
    and it does not turn about its axis; spinning adds omega about the axis."""
    om = 120 * 2 * math.pi / 60
    for motion, w_axis in (("tumbling", 0.0), ("spinning", om)):
        sc = scene(
            machine__alpha_deg=0.0,
            machine__beta_deg=0.0,
            machine__speed_rpm=120.0,
            machine__eccentricity_m=0.1,
            machine__motion=motion,
        )
        v, w = wall_speed(sc, 1.05, 0.8)
        assert w == pytest.approx(w_axis, abs=1e-12)
        assert v == pytest.approx(om * 0.1, rel=1e-9)


def test_impact_speed_grows_with_speed_and_the_spin():
    sims = {}
    for motion in ("tumbling", "spinning"):
        v = [
            impact_speed(scene(machine__speed_rpm=rpm, machine__motion=motion), 1.05, 0.8)
            for rpm in (1.0, 50.0, 150.0, 250.0)
        ]
        assert all(b > a for a, b in zip(v, v[1:]))
        sims[motion] = v
    # at rest both are the fall of a fed particle: sqrt(2 g (0.2 + 0.05 + 0.2)) m/s
    assert sims["tumbling"][0] == pytest.approx(math.sqrt(2 * 9.81 * 0.45), rel=0.02)
    assert sims["spinning"][2] > 2.5 * sims["tumbling"][2]


def test_the_floor_keeps_the_overlap_of_the_fastest_impact_below_the_target():
    """k = m* (v f / (target r))^2: a wall contact of the largest sphere at v overlaps target r."""
    sc = scene(machine__speed_rpm=250.0, machine__eccentricity_m=0.3)
    v = impact_speed(sc, 1.05, 0.8)
    r = 0.018
    kp, kw = stiffness_floor(sc, v, r)
    m = 2500 * 4 / 3 * math.pi * r**3
    z = -math.log(0.8) / math.sqrt(math.pi**2 + math.log(0.8) ** 2)
    peak = v / math.sqrt(kw / m) * math.exp(-z * math.acos(z) / math.sqrt(1 - z * z))
    assert peak == pytest.approx(OVERLAP_TARGET * r, rel=1e-12)
    assert kp == pytest.approx(kw / 2, rel=1e-12)  # a pair of them: m* = m / 2


def test_default_scene_keeps_its_stiffness_up_to_250_rpm_and_stiffens_beyond():
    for rpm in (1.0, 50.0, 150.0, 250.0):
        sim = Simulator(scene(machine__speed_rpm=rpm, machine__motion="tumbling"))
        assert sim.stiffness() == (1e5, 1e5)
    sim = Simulator(scene(machine__speed_rpm=300.0, machine__eccentricity_m=0.3, machine__motion="tumbling"))
    kp, kw = sim.stiffness()
    assert kp > 3e5 and kw == pytest.approx(2 * kp)
    # the automatic step follows the stiffer contacts: t_c / 10 of the lightest pair at the raised k
    m = 2500 * 4 / 3 * math.pi * 0.01**3
    assert sim.dt == pytest.approx(min(contact_time(kp, m / 2, 0.8), contact_time(kw, m, 0.8)) / 10, rel=1e-12)
    off = Simulator(
        scene(
            machine__speed_rpm=300.0,
            machine__eccentricity_m=0.3,
            machine__motion="tumbling",
            contact__auto_stiffness=False,
        )
    )
    assert off.stiffness() == (1e5, 1e5) and off.dt > 1.5 * sim.dt


def test_a_user_step_the_raised_stiffness_cannot_hold_is_refused():
    sc = scene(machine__speed_rpm=300.0, machine__eccentricity_m=0.3, machine__motion="tumbling")
    dt_soft = Simulator(sc.with_changes({"contact.auto_stiffness": False})).dt
    with pytest.raises(SceneError, match=r"solver\.dt = .*raised by contact\.auto_stiffness.*t_c/10"):
        Simulator(sc.with_changes({"solver.dt": dt_soft}))


def test_a_live_change_into_a_fast_setting_re_derives_the_step_and_holds_it_through_the_ramp():
    sim = Simulator(scene(machine__motion="tumbling"))
    sim.advance(0.05)
    dt0 = sim.dt
    sim.set_param("machine.eccentricity_m", 0.3)
    sim.set_param("machine.speed_rpm", 300.0)
    k_fast = sim.stiffness()
    assert k_fast[0] > 3e5 and sim.dt < 0.6 * dt0
    # back to the default: the fast setting's stiffness holds while the machine ramps down
    sim.advance(0.6)
    sim.set_param("machine.speed_rpm", 50.0)
    sim.set_param("machine.eccentricity_m", 0.04)
    end = sim.motion.ramps_end()
    assert end == pytest.approx(sim.t + 0.5)
    assert sim.stiffness() == k_fast
    sim.advance(end - sim.t - 0.1)
    assert sim.stiffness() == k_fast
    sim.advance(0.2)  # past the ramps' end
    assert sim.stiffness() == (1e5, 1e5) and sim.dt == pytest.approx(dt0)
    assert sim.counter.lost == 0


def test_ramps_end():
    m = MachineMotion(50.0, 1.0, 0.65, 0.04, 0.15, 0.10, 0.5, speed_ramp_time_s=2.0)
    assert m.ramps_end() == 0.0
    m.set_alpha_deg(2.0, 1.0)
    assert m.ramps_end() == pytest.approx(1.5)
    m.set_speed_rpm(100.0, 1.2)
    assert m.ramps_end() == pytest.approx(3.2)
    assert np.isfinite(m.ramps_end())
