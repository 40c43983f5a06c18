"""The impact family of bench.work_precision: closed forms, physics at a fine step, observed orders."""

import json
import math

import numpy as np
import pytest

from bench import work_precision as wp
from tsm_sim.contact import clipped_restitution, contact_time, zeta_from_restitution

FINE = 200
VV, PV = wp.INTEGRATORS


def _rel(run, obs):
    return (run["measured"][obs] - run["reference"][obs]) / abs(run["reference"][obs])


def _delta(t, k, m, e):
    """Analytic overlap delta(t) / v_n of the unclipped spring-dashpot [s]."""
    z = zeta_from_restitution(e)
    w0 = math.sqrt(k / m)
    wd = w0 * math.sqrt(1 - z * z)
    return np.exp(-z * w0 * t) * np.sin(wd * t) / wd


def test_closed_forms_against_the_analytic_trajectory():
    k, m, e = 1e5, wp.sphere_mass(wp.RADIUS), 0.8
    ref = wp.normal_closed_form(k, m, e, 1.0)
    assert ref["restitution"] == pytest.approx(e, rel=1e-12)
    assert ref["duration"] == contact_time(k, m, e)
    t = np.linspace(0.0, ref["duration"], 200001)
    d = _delta(t, k, m, e)
    assert ref["max_overlap"] == pytest.approx(d.max(), rel=1e-9)
    # integral of |F_n| = m |d2 delta / dt2| over the contact, by finite differences
    acc = np.gradient(np.gradient(d, t), t)
    integral = np.sum(np.abs(acc[1:-1])) * (t[1] - t[0])
    assert wp.friction_impulse_factor(e) == pytest.approx(integral, rel=1e-3)
    e_clip = clipped_restitution(e)[0]
    assert wp.friction_impulse_factor(e, limit_force=True) == 1.0 + e_clip


@pytest.mark.parametrize("case", ["particle_particle_normal", "particle_wall_normal"])
def test_normal_impact_at_a_fine_step(case):
    e = wp.DEFAULTS["contact.wall.restitution"]
    z = zeta_from_restitution(e)
    for i, sample in enumerate(wp.SAMPLES):
        run = wp.IMPACT_CASES[case](VV, FINE, sample)
        assert run["refusal"] is None
        assert run["reference"]["restitution"] == pytest.approx(e, rel=1e-12)
        if i == 0:  # t_c / dt an integer
            assert abs(run["measured"]["restitution"] - e) < 1e-4
        # the dashpot force c v_n at zero overlap is a jump: its impulse error at the start and at the end
        # of the contact is below (c / m*) dt = 2 zeta omega_0 dt of the speed each, of opposite signs
        jump = 2 * z * math.pi / math.sqrt(1 - z * z) * run["dt"] / run["reference"]["duration"]
        assert abs(_rel(run, "restitution")) < jump
        assert abs(_rel(run, "max_overlap")) < jump
        assert abs(_rel(run, "duration")) < 1e-4


def test_oblique_impact_brakes_through_the_pulling_tail():
    run = wp.particle_wall_oblique(VV, FINE)
    assert abs(_rel(run, "tangential_change")) < 1e-3
    # the ratio of spin to tangential change is fixed by I = 2/5 m r^2 and the lever arm r
    assert run["measured"]["spin"] * wp.RADIUS / run["measured"]["tangential_change"] == pytest.approx(2.5, rel=1e-9)
    # mu (1 + e) v_n (friction only while F_n > 0) is off by more than the step explains
    textbook = run["reference"]["tangential_change_textbook"]
    assert abs(run["measured"]["tangential_change"] / textbook - 1.0) > 5e-3


@pytest.mark.parametrize("integrator", wp.INTEGRATORS)
def test_sliding_to_rolling(integrator):
    run = wp.sliding_to_rolling(integrator, 50)
    assert abs(_rel(run, "rolling_speed")) < 0.01
    assert abs(_rel(run, "rolling_speed")) < 1e-9  # angular momentum about the contact is conserved
    assert abs(run["measured"]["onset"] - run["reference"]["onset"]) < run["dt"]
    assert run["reference"]["onset"] < run["reference"]["coulomb_onset"]


def _orders(case, integrator, observable, divisors=(20, 40, 80)):
    rows = [r for d in divisors for r in wp.measure(case, integrator, d) if r["observable"] == observable]
    dts = [r["dt"] for r in rows]
    return wp.fit_order(dts, [r["error"] for r in rows]), wp.fit_order(dts, [r["error_aligned"] for r in rows])


@pytest.fixture
def continuous_law():
    wp.LAW["contact.exact_restitution"] = False
    yield
    wp.LAW["contact.exact_restitution"] = True


def test_observed_orders_of_the_normal_impact_with_the_continuous_law(continuous_law):
    worst, aligned = _orders("particle_wall_normal", VV, "restitution")
    assert aligned == pytest.approx(2.0, abs=0.15)  # t_c / dt an integer: the entry and exit errors cancel
    assert worst == pytest.approx(1.0, abs=0.2)  # otherwise the dashpot's force jump is O(dt)
    assert _orders("particle_wall_normal", VV, "duration")[0] == pytest.approx(2.0, abs=0.15)
    assert _orders("particle_wall_normal", PV, "restitution")[0] == pytest.approx(1.0, abs=0.2)


@pytest.mark.parametrize("integrator", wp.INTEGRATORS)
@pytest.mark.parametrize("case", ["particle_particle_normal", "particle_wall_normal"])
def test_restitution_within_half_a_percent_at_the_default_step(case, integrator):
    """The discrete law (tsm_sim.contact): at t_c / 10, over every sample (f, p) of where the contact starts
    and ends in a step, the restitution is within 0.5 %; the continuous-time law misses that."""
    rows = [r for r in wp.measure(case, integrator, 10) if r["observable"] == "restitution"]
    assert rows[0]["error"] < 5e-3
    wp.LAW["contact.exact_restitution"] = False
    try:
        plain = [r for r in wp.measure(case, integrator, 10) if r["observable"] == "restitution"]
    finally:
        wp.LAW["contact.exact_restitution"] = True
    assert plain[0]["error"] > 1e-2


def test_observed_orders_of_the_normal_impact():
    """With the edge terms the dashpot's jump no longer costs O(dt): the worst sample converges at
    about second order too."""
    for integ in wp.INTEGRATORS:
        worst, aligned = _orders("particle_wall_normal", integ, "restitution")
        assert worst > 1.5 and aligned > 1.5
    assert _orders("particle_wall_normal", VV, "duration")[0] == pytest.approx(2.0, abs=0.15)


def test_divisor_below_the_guard_is_refused_and_flagged():
    run = wp.particle_wall_normal(VV, 5)
    assert "t_c/10" in run["refusal"]
    assert run["dt"] == pytest.approx(run["reference"]["duration"] / 5, rel=1e-12)
    rows = wp.measure("particle_wall_normal", VV, 5)
    assert all(r["refused_by_simulator"] for r in rows)


def test_fit_order_skips_round_off():
    dts = [1e-4, 5e-5, 2.5e-5]
    assert wp.fit_order(dts, [4e-2, 1e-2, 2.5e-3]) == pytest.approx(2.0)
    assert wp.fit_order(dts, [1e-15, 2e-15, 3e-15]) is None


def test_main_writes_json_and_plots(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(wp, "QUICK_DIVISORS", (5, 10, 20, 40))
    monkeypatch.setattr(wp, "IMPACT_CASES", {"particle_wall_normal": wp.particle_wall_normal})
    out = tmp_path / "wp.json"
    wp.main(["--quick", "--json", str(out), "--plots", str(tmp_path)])
    data = json.loads(out.read_text())
    rows = data["impact"]
    assert len(rows) == 4 * 2 * 3
    for r in rows:
        assert {"case", "integrator", "dt", "dt_divisor", "error", "wall_time", "order"} <= set(r)
        assert r["refused_by_simulator"] == (r["dt_divisor"] < 10)
        assert r["wall_time"] > 0
    assert {(o["case"], o["integrator"]) for o in data["impact_order"]} == {
        ("particle_wall_normal", i) for i in wp.INTEGRATORS
    }
    assert (tmp_path / "work_precision_impact_dt.png").stat().st_size > 0
    assert (tmp_path / "work_precision_impact_wall.png").stat().st_size > 0
    assert "restitution" in capsys.readouterr().out


# ----------------------------------------------------------------------------- the scene family's statistics
def test_scene_statistics_and_the_choice_of_defaults():
    from bench import work_precision_scene as ws

    m, ci = ws.mean_ci([1.0, 2.0, 3.0])
    assert m == 2.0 and ci == pytest.approx(4.303 * 1.0 / math.sqrt(3))
    d, dci = ws.diff_ci([1.0, 2.0, 3.0], [1.0, 2.0, 3.0])
    assert d == 0.0 and dci == pytest.approx(2.776 * math.sqrt(2 / 3), rel=1e-3)  # Welch df = 4
    pts = []
    for name, c, wall in (
        (ws.REFERENCE, [50, 52, 48], 10.0),
        (ws.BASE, [49, 51, 50], 4.0),
        ("cheap_but_off", [30, 31, 29], 1.0),
        ("geometric_deck", [60, 61, 59], 6.0),
        ("reduced_hole_bw_0.5", [70, 71, 69], 4.0),
        ("reduced_hole_bw_0.9", [40, 41, 39], 4.0),
    ):
        for k, ck in enumerate(c):
            pts.append(
                dict(
                    setting=name,
                    seed=k,
                    c=float(ck),
                    c_i=[ck] * 5,
                    sorted=[10] * 5,
                    residence=1.0,
                    wall_time=wall,
                    fault=None,
                )
            )
    rows = ws.summarise(pts)
    by = {r["setting"]: r for r in rows}
    assert by[ws.BASE]["within_noise"] and not by["cheap_but_off"]["within_noise"]
    assert ws.choose_default(rows) == ws.BASE  # the cheaper setting is off by 20 points
    cal = ws.calibrate_bw(rows)
    # c(b/w): 0.5 -> 70, 0.8 -> 50, 0.9 -> 40; the geometric deck's 60 is met at b/w = 0.65
    assert cal["fitted_bw"] == pytest.approx(0.65) and cal["residual"] == pytest.approx(0.0, abs=1e-9)
    assert cal["interpolated"] and cal["bracket"] == [0.5, 0.8] and cal["nearest_run_bw"] in (0.5, 0.8)
    assert cal["nearest_run_c_i_rms_vs_geometric"] == pytest.approx(10.0)  # c_i = c: |60 - 70| or |60 - 50|
    assert cal["speed_up"] == pytest.approx(1.5)
