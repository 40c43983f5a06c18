"""Run time against error (work-precision) of the integrators, on cases with a closed form.

    python -m bench.work_precision [--quick] [--json PATH] [--plots DIR]

Impact family: deterministic single contacts run through the real code path (Scene -> Simulator ->
advance), for time steps dt = t_c / divisor with t_c the contact time of the contact under test, for both
integrators (``solver.integrator``). The closed forms are those of the linear spring-dashpot of docs/model.md
section 5 (paper Eq. 4-5, 17-20), for a contact of stiffness k, restitution e and effective mass m*:

    zeta = -ln(e) / sqrt(pi^2 + ln(e)^2),   omega_0 = sqrt(k / m*),   omega_d = omega_0 sqrt(1 - zeta^2)
    t_c = pi / omega_d                                  contact duration (unclipped force, the default)
    e_out = exp(-pi zeta / sqrt(1 - zeta^2)) = e        outgoing / incoming normal speed
    delta_max = v_n / omega_0 exp(-zeta arccos(zeta) / sqrt(1 - zeta^2))    largest overlap

(delta(t) = v_n / omega_d exp(-zeta omega_0 t) sin(omega_d t) peaks at omega_d t = arccos(zeta)). Cases:

* ``particle_particle_normal``: two equal spheres head on, m* = m / 2, gravity 0, frictionless.
* ``particle_wall_normal``: a sphere onto the floor of level 1, m* = m, gravity 0, frictionless.
* ``particle_wall_oblique``: the same with friction mu and a tangential speed large enough that the
  contact slides throughout (slip >> ``contact.slip_speed``, so the regularisation never acts). The
  friction impulse is mu times the integral of |F_n| (tsm_sim.contact.friction_scale uses abs(F_n), so
  the pulling tail of the unclipped force also brakes). With F_n = -m d2(delta)/dt2 and the sign change
  of F_n at t_e (tsm_sim.contact.clipped_restitution: -d(delta)/dt(t_e) = e_clip v_n):

      integral |F_n| dt = m v_n (1 + 2 e_clip - e)
      v_t' = v_t - mu v_n (1 + 2 e_clip - e),   omega' = 5 mu v_n (1 + 2 e_clip - e) / (2 r)   (I = 2/5 m r^2)

  The textbook form mu (1 + e) v_n (friction only while F_n > 0) is 2 mu v_n (e_clip - e) smaller.
* ``sliding_to_rolling``: a sphere resting on the floor (static overlap m g / k), launched at v0 with no
  spin. The slip s = v - omega r falls as v0 - 7/2 mu g t until it reaches the regularisation speed v_reg,
  at t_1 = 2 (v0 - v_reg) / (7 mu g) (pure Coulomb: 2 v0 / (7 mu g)), then decays as exp(-t / tau),
  tau = 2 v_reg / (7 mu g); the rolling speed is 5/7 v0 (angular momentum about the contact point).

Impact timing against the grid matters: the dashpot force c v_n at zero overlap makes the force jump at
the start and end of a contact, an O(dt) impulse error that depends on where in a step the contact starts
and ends; for the restitution the two ends cancel when t_c / dt is an integer. So each row runs SAMPLES:
steps detuned to dt = t_c / (divisor + f) and contacts that start a fraction p of a step after a step
(after 3 + p free-flight steps). The row's ``error`` is the worst of them, ``error_aligned`` that of the
first sample (f = 0: t_c / dt an integer, p = 0.3).

The simulator refuses dt > t_c / 10 (docs/model.md section 6). Divisors below 10 are run with the guard
bypassed after construction (:func:`make_simulator`), flagged ``refused_by_simulator`` and left out of
the fitted orders. Wall time is that of ``Simulator.advance`` (construction and JIT excluded; see
:func:`timed_run`).

Only the impact family is implemented; the scene-level family (the paper scene ensemble) is to be added
as another entry of :data:`FAMILIES`, writing its own key in the same JSON.
"""

import argparse
import json
import math
import platform
import time
from pathlib import Path
from typing import Callable, NamedTuple

import numba
import numpy as np

from tsm_sim.contact import clipped_restitution, contact_time, zeta_from_restitution
from tsm_sim.scene import Scene, SceneError
from tsm_sim.simulator import Simulator, warm_up

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
INTEGRATORS = ("velocity_verlet", "position_verlet")
DIVISORS = (5, 10, 20, 50, 100, 200)
QUICK_DIVISORS = (5, 10, 20, 50, 100)
# (f, p): detuning f of dt = t_c / (divisor + f), contact start p of a step after a step (no ties)
SAMPLES = tuple((k / 4.0, (0.3 + k / 4.0) % 1.0) for k in range(4))
GUARD_DIVISOR = 10.0  # the simulator refuses dt > t_c / GUARD_DIVISOR
FLIGHT_STEPS = 3  # whole free-flight steps before an impact starts
# relative errors below this are accumulated round-off (the rolling speed is conserved exactly by both
# integrators: 1e-15 .. 1e-8 after 10^3 .. 10^4 steps); no order is fitted through them
ROUNDOFF = 1e-9
TIMING_REPEATS = 3  # an impact takes well under a millisecond: the best of 3 is timed
RADIUS = 0.01  # sphere radius [m] (the package's smallest class)
IMPACT_SPEED = 1.0  # normal approach speed [m/s]
TANGENTIAL_SPEED = 4.0  # tangential speed of the oblique impact [m/s]
ROLL_SPEED = 1.0  # launch speed of the sliding sphere [m/s]
DEFAULTS = Scene.defaults()
# the contact law of every impact scene: the default discrete law, or the continuous-time one for the
# "before" curves (family impact_continuous; tsm_sim.contact)
LAW = {"contact.exact_restitution": True}


# ----------------------------------------------------------------------------- closed forms


def normal_closed_form(k, m_eff, e, v_n):
    """Closed form of an unclipped linear spring-dashpot impact (docs/model.md section 5).

    Args:
        k: stiffness [N/m]; m_eff: effective mass m* [kg]; e: restitution; v_n: approach speed [m/s].
    Returns:
        dict restitution (dimensionless), duration t_c [s], max_overlap delta_max [m].
    """
    z = zeta_from_restitution(e)
    w0 = math.sqrt(k / m_eff)
    sq = math.sqrt(1.0 - z * z)
    return dict(
        restitution=math.exp(-math.pi * z / sq),
        duration=contact_time(k, m_eff, e),
        max_overlap=v_n / w0 * math.exp(-z * math.acos(z) / sq),
    )


def friction_impulse_factor(e, limit_force=False):
    """Integral of |F_n| over a wall impact divided by m v_n (dimensionless).

    Args:
        e: restitution; limit_force: True when the normal force is clipped at zero.
    Returns:
        1 + 2 e_clip - e unclipped (the pulling tail also brakes), 1 + e_clip clipped.
    """
    e_clip = clipped_restitution(e)[0]
    return 1.0 + e_clip if limit_force else 1.0 + 2.0 * e_clip - e


def rolling_closed_form(v0, mu, g, v_reg):
    """Sliding to rolling on a flat floor with regularised Coulomb friction (solid sphere).

    Args:
        v0: launch speed [m/s]; mu: friction coefficient; g: gravity [m/s^2]; v_reg: slip speed [m/s].
    Returns:
        dict onset t_1 [s] (slip reaches v_reg), tau [s] (slip decay time below v_reg),
        rolling_speed [m/s], coulomb_onset 2 v0 / (7 mu g) [s].
    """
    return dict(
        onset=2.0 * (v0 - v_reg) / (7.0 * mu * g),
        tau=2.0 * v_reg / (7.0 * mu * g),
        rolling_speed=5.0 / 7.0 * v0,
        coulomb_onset=2.0 * v0 / (7.0 * mu * g),
    )


def sphere_mass(r, density=None):
    """Mass [kg] of a sphere of radius r [m], with the scene's density [kg/m^3] by default."""
    density = DEFAULTS["particles.density"] if density is None else density
    return density * 4.0 / 3.0 * math.pi * r**3


# ----------------------------------------------------------------------------- simulator set-up


def still_scene(initial, changes):
    """Flat scene dict: vessel at rest and untilted (K_l = K_g), no feed, the given particles.

    Args:
        initial: (x, y, z [m], vx, vy, vz [m/s], r [m]) tuples; changes: more dotted keys.
    Returns:
        dict of dotted keys for Scene.from_dict.
    """
    flat = {
        "feed.mode": "none",
        "machine.speed_rpm": 0.0,
        "machine.alpha_deg": 0.0,
        "machine.beta_deg": 0.0,
        "machine.eccentricity_m": 0.0,
        "particles.initial": [float(v) for p in initial for v in p],
        **LAW,
    }
    flat.update(changes)
    return flat


def make_simulator(flat, divisor):
    """A Simulator whose step is t_c / divisor, t_c being the simulator's own (lightest) contact time.

    Args:
        flat: flat scene dict; divisor: t_c / dt (non-integer allowed).
    Returns:
        (simulator, refusal): refusal is None, or the simulator's message for a divisor below the guard;
        the step is then forced after construction (sim.dt, the solver and contact bundles, position-Verlet
        history), the
        same assignments Simulator._apply_contact_and_solver makes.
    """
    if divisor >= GUARD_DIVISOR:
        return Simulator(Scene.from_dict({**flat, "solver.dt_divisor": float(divisor)})), None
    sim = Simulator(Scene.from_dict({**flat, "solver.dt_divisor": GUARD_DIVISOR}))
    dt = sim.t_contact / divisor
    try:
        Simulator(Scene.from_dict({**flat, "solver.dt": dt}))
        refusal = None
    except SceneError as exc:
        refusal = str(exc)
    sim.dt = dt
    sim.solver = sim.solver._replace(dt=dt)
    c = sim.contact
    if c.law_p[5] > 0.0:  # the discrete law's step
        sim.contact = c._replace(law_p=c.law_p[:5] + (dt,), law_w=c.law_w[:5] + (dt,))
    sim.state.reset_prev(dt, sim.solver.g)
    return sim, refusal


def timed_run(flat, divisor, duration, t_c, repeats=TIMING_REPEATS):
    """Run a fresh simulator ``repeats`` times over ``duration`` [s]; time only ``advance``.

    Args:
        flat, divisor: as :func:`make_simulator`; duration: simulated time [s]; t_c: contact time of
        the contact under test [s] (checked against the simulator's); repeats: runs (runs are identical).
    Returns:
        (the last simulator, refusal as in make_simulator, shortest wall time [s]).
    """
    walls = []
    for _ in range(repeats):
        sim, refusal = make_simulator(flat, divisor)
        _check_contact_time(sim, t_c)
        t0 = time.perf_counter()
        sim.advance(duration)
        walls.append(time.perf_counter() - t0)
    return sim, refusal, min(walls)


def _check_contact_time(sim, t_c):
    """Refuse a set-up where the simulator's step refers to another contact than the one under test."""
    if not math.isclose(sim.t_contact, t_c, rel_tol=1e-12):
        raise RuntimeError(
            f"the simulator's t_c = {sim.t_contact:.6g} s is not the tested contact's "
            f"{t_c:.6g} s: the divisor would not refer to the contact under test"
        )


def _run_record(sim, wall, refusal, measured, reference):
    """The common result dict of one case run (see the case functions)."""
    return dict(dt=sim.dt, steps=sim.steps, wall_time=wall, refusal=refusal, measured=measured, reference=reference)


# ----------------------------------------------------------------------------- impact cases


def _normal_observables(sim, t_in, v_in, gap, v_n):
    """Restitution, duration and overlap of a finished impact, from the final state.

    Both integrators follow a force-free flight exactly, so the contact started at t_in and ended
    when the post-impact straight line had zero gap: t_out = t - gap / v_n.

    Args:
        sim: the simulator after the impact; t_in: contact start [s]; v_in: approach speed [m/s];
        gap: surface gap now [m]; v_n: separation speed now [m/s].
    Returns:
        dict restitution, duration [s], max_overlap [m] (largest sampled overlap of the run).
    """
    return dict(restitution=v_n / v_in, duration=sim.t - gap / v_n - t_in, max_overlap=sim.max_overlap_ratio * RADIUS)


def particle_particle_normal(integrator, divisor, sample=SAMPLES[0]):
    """Two equal spheres head on in the middle of level 3: gravity 0, frictionless.

    Args:
        integrator: solver.integrator; divisor: nominal t_c / dt; sample: (f, p), the step is
        dt = t_c / (divisor + f) and the contact starts after FLIGHT_STEPS + p steps.
    Returns:
        dict dt [s], steps, wall_time [s], refusal (str or None), measured and reference dicts with
        restitution, duration [s], max_overlap [m].
    """
    k, e = DEFAULTS["contact.particle.stiffness"], DEFAULTS["contact.particle.restitution"]
    ref = normal_closed_form(k, sphere_mass(RADIUS) / 2.0, e, IMPACT_SPEED)
    dt = ref["duration"] / (divisor + sample[0])
    t_in = (FLIGHT_STEPS + sample[1]) * dt
    x = RADIUS + 0.5 * IMPACT_SPEED * t_in
    z = DEFAULTS["geometry.base_height_m"] + 2.5 * DEFAULTS["geometry.level_height_m"]
    v = 0.5 * IMPACT_SPEED
    flat = still_scene(
        [(-x, 0.0, z, v, 0.0, 0.0, RADIUS), (x, 0.0, z, -v, 0.0, 0.0, RADIUS)],
        {
            "solver.gravity": 0.0,
            "contact.particle.friction": 0.0,
            "contact.wall.friction": 0.0,
            "solver.integrator": integrator,
        },
    )
    sim, refusal, wall = timed_run(flat, divisor + sample[0], t_in + 1.5 * ref["duration"], ref["duration"])
    p, u = sim.state.pos, sim.state.vel
    sep = float(np.linalg.norm(p[1] - p[0]))
    v_n = float(np.dot(u[1] - u[0], p[1] - p[0])) / sep
    meas = _normal_observables(sim, t_in, IMPACT_SPEED, sep - 2.0 * RADIUS, v_n)
    return _run_record(sim, wall, refusal, meas, ref)


def _wall_sphere_changes(integrator, friction):
    """Scene keys of a single sphere on the floor: the given integrator and wall friction.

    A single sphere has no particle contact; its particle stiffness is lowered to a quarter of the wall
    stiffness so that the simulator's t_c (the lighter of the two laws) is the wall contact under test.
    """
    k_w = DEFAULTS["contact.wall.stiffness"]
    return {
        "contact.particle.stiffness": 0.25 * k_w,
        "contact.particle.friction": 0.0,
        "contact.wall.friction": friction,
        "solver.integrator": integrator,
    }


def _wall_impact(integrator, divisor, sample, v_t, friction):
    """A sphere thrown onto the floor of level 1 at normal speed IMPACT_SPEED, tangential v_t (+x).

    Returns:
        (record dict as in particle_particle_normal, the simulator after the impact).
    """
    k, e = DEFAULTS["contact.wall.stiffness"], DEFAULTS["contact.wall.restitution"]
    ref = normal_closed_form(k, sphere_mass(RADIUS), e, IMPACT_SPEED)
    dt = ref["duration"] / (divisor + sample[0])
    t_in = (FLIGHT_STEPS + sample[1]) * dt
    floor = DEFAULTS["geometry.base_height_m"]
    z0 = floor + RADIUS + IMPACT_SPEED * t_in
    flat = still_scene(
        [(-0.2, 0.1, z0, v_t, 0.0, -IMPACT_SPEED, RADIUS)],
        {"solver.gravity": 0.0, **_wall_sphere_changes(integrator, friction)},
    )
    sim, refusal, wall = timed_run(flat, divisor + sample[0], t_in + 1.5 * ref["duration"], ref["duration"])
    v_n = float(sim.state.vel[0, 2])
    meas = _normal_observables(sim, t_in, IMPACT_SPEED, float(sim.state.pos[0, 2]) - floor - RADIUS, v_n)
    return _run_record(sim, wall, refusal, meas, ref), sim


def particle_wall_normal(integrator, divisor, sample=SAMPLES[0]):
    """A sphere straight down onto the floor of level 1: gravity 0, frictionless.

    Args and returns as :func:`particle_particle_normal` (m* = m).
    """
    return _wall_impact(integrator, divisor, sample, 0.0, 0.0)[0]


def particle_wall_oblique(integrator, divisor, sample=SAMPLES[0]):
    """An oblique impact on the floor that slides throughout (Coulomb friction mu of the walls).

    Args:
        as :func:`particle_particle_normal`.
    Returns:
        the same record with measured / reference tangential_change (v_t - v_t') [m/s] and spin
        omega_y' [rad/s]; reference also has the textbook tangential_change_textbook mu (1 + e) v_n.
    Raises:
        ValueError: if the chosen incidence would stop slipping during the contact.
    """
    mu, e = DEFAULTS["contact.wall.friction"], DEFAULTS["contact.wall.restitution"]
    factor = friction_impulse_factor(e, DEFAULTS["contact.limit_force"])
    dv_t = mu * IMPACT_SPEED * factor
    # the contact point slip falls by (1 + m r^2 / I) dv_t = 7/2 dv_t; it must stay >> v_reg
    if TANGENTIAL_SPEED - 3.5 * dv_t < 100.0 * DEFAULTS["contact.slip_speed"]:
        raise ValueError("the oblique impact would stop sliding: raise TANGENTIAL_SPEED")
    rec, sim = _wall_impact(integrator, divisor, sample, TANGENTIAL_SPEED, mu)
    rec["measured"] = dict(
        tangential_change=TANGENTIAL_SPEED - float(sim.state.vel[0, 0]), spin=float(sim.state.omg[0, 1])
    )
    rec["reference"] = dict(
        tangential_change=dv_t, spin=2.5 * dv_t / RADIUS, tangential_change_textbook=mu * IMPACT_SPEED * (1.0 + e)
    )
    return rec


def _slip(sim):
    """Slip speed v_x - omega_y r of the contact point [m/s], from the velocities the simulator reports."""
    return float(sim.state.vel[0, 0] - sim.state.omg[0, 1] * RADIUS)


def _rolling_onset(sim, v_reg, t_from, max_steps):
    """Time [s] at which the slip falls to v_reg: advance to t_from, then step singly and interpolate.

    Returns:
        the interpolated crossing time, or NaN if the slip is already below v_reg at t_from or does
        not reach it within max_steps.
    """
    sim.advance(t_from)
    t_a, s_a = sim.t, _slip(sim)
    if s_a < v_reg:
        return math.nan
    for _ in range(max_steps):
        sim.step_chunk(1)
        t_b, s_b = sim.t, _slip(sim)
        if s_b < v_reg:
            return t_a + (s_a - v_reg) / (s_a - s_b) * (t_b - t_a)
        t_a, s_a = t_b, s_b
    return math.nan


def sliding_to_rolling(integrator, divisor, sample=SAMPLES[0]):
    """A sphere resting on the floor (static overlap) launched at ROLL_SPEED along +x without spin.

    Args:
        as :func:`particle_particle_normal` (t_c of the wall contact, m* = m; p is not used: the
        sphere is in contact from the start).
    Returns:
        the record with measured / reference onset [s] (slip reaches v_reg) and rolling_speed [m/s];
        reference also has coulomb_onset [s]. The wall time is that of one advance over the whole run.
        The sphere starts in contact, so both integrators start with a vertical kick of g dt / 2
        (velocity Verlet's first half kick has no contact force yet; position Verlet's history
        tsm_sim.state.ParticleState._history is that of a free flight), whose normal impulse changes
        the friction impulse.
    """
    mu, g = DEFAULTS["contact.wall.friction"], DEFAULTS["solver.gravity"]
    k, e, v_reg = (
        DEFAULTS["contact.wall.stiffness"],
        DEFAULTS["contact.wall.restitution"],
        DEFAULTS["contact.slip_speed"],
    )
    m = sphere_mass(RADIUS)
    ref = rolling_closed_form(ROLL_SPEED, mu, g, v_reg)
    t_c = contact_time(k, m, e)
    z0 = DEFAULTS["geometry.base_height_m"] + RADIUS - m * g / k
    flat = still_scene([(-0.3, 0.0, z0, ROLL_SPEED, 0.0, 0.0, RADIUS)], _wall_sphere_changes(integrator, mu))
    duration = ref["onset"] + 40.0 * ref["tau"]
    sim, refusal, wall = timed_run(flat, divisor + sample[0], duration, t_c, repeats=1)
    speed = float(sim.state.vel[0, 0])
    probe, _ = make_simulator(flat, divisor + sample[0])
    onset = _rolling_onset(probe, v_reg, 0.5 * ref["onset"], int(ref["onset"] / probe.dt) + 10)
    return _run_record(
        sim,
        wall,
        refusal,
        dict(onset=onset, rolling_speed=speed),
        dict(onset=ref["onset"], rolling_speed=ref["rolling_speed"], coulomb_onset=ref["coulomb_onset"]),
    )


IMPACT_CASES = {
    "particle_particle_normal": particle_particle_normal,
    "particle_wall_normal": particle_wall_normal,
    "particle_wall_oblique": particle_wall_oblique,
    "sliding_to_rolling": sliding_to_rolling,
}


# ----------------------------------------------------------------------------- measurement and fit


def relative_error(measured, reference):
    """|measured - reference| / |reference| (dimensionless); inf for a NaN measurement."""
    return math.inf if math.isnan(measured) else abs(measured - reference) / abs(reference)


def measure(case, integrator, divisor, samples=SAMPLES):
    """Run one case once per sample (f, p): dt = t_c / (divisor + f), contact start p (see SAMPLES).

    Returns:
        one row per observable: case, observable, integrator, dt [s] (first sample), dt_divisor,
        error (worst relative error), error_aligned (first sample), errors (signed, per sample), samples,
        wall_time [s] (median over the samples of the best of the timed repeats), steps (first sample),
        reference, refused_by_simulator, refusal.
    """
    runs = [IMPACT_CASES[case](integrator, divisor, s) for s in samples]
    rows = []
    for obs in runs[0]["measured"]:
        signed = [(r["measured"][obs] - r["reference"][obs]) / abs(r["reference"][obs]) for r in runs]
        worst = max(relative_error(r["measured"][obs], r["reference"][obs]) for r in runs)
        rows.append(
            dict(
                case=case,
                observable=obs,
                integrator=integrator,
                dt=runs[0]["dt"],
                dt_divisor=divisor,
                error=worst,
                error_aligned=abs(signed[0]),
                errors=signed,
                samples=[list(s) for s in samples],
                steps=runs[0]["steps"],
                wall_time=float(np.median([r["wall_time"] for r in runs])),
                reference=runs[0]["reference"][obs],
                refused_by_simulator=runs[0]["refusal"] is not None,
                refusal=runs[0]["refusal"],
            )
        )
    return rows


def fit_order(dts, errors):
    """Observed order: least-squares slope of log(error) against log(dt).

    Args:
        dts: steps [s]; errors: relative errors (dimensionless).
    Returns:
        the slope, or None with fewer than 3 finite errors above ROUNDOFF.
    """
    pts = [(math.log(d), math.log(e)) for d, e in zip(dts, errors) if ROUNDOFF < e < math.inf]
    if len(pts) < 3:
        return None
    x, y = np.array(pts).T
    return float(np.polyfit(x, y, 1)[0])


def fit_orders(rows):
    """Fitted orders per case, observable and integrator, on the steps the simulator accepts.

    Returns:
        list of dicts case, observable, integrator, order (worst error), order_aligned (first sample),
        divisors (those fitted); each row also gets its series' ``order`` and ``order_aligned``.
    """
    out = []
    for (case, obs, integ), series in _series(rows).items():
        used = [r for r in series if not r["refused_by_simulator"]]
        order = fit_order([r["dt"] for r in used], [r["error"] for r in used])
        aligned = fit_order([r["dt"] for r in used], [r["error_aligned"] for r in used])
        for r in series:
            r["order"], r["order_aligned"] = order, aligned
        out.append(
            dict(
                case=case,
                observable=obs,
                integrator=integ,
                order=order,
                order_aligned=aligned,
                divisors=[r["dt_divisor"] for r in used],
            )
        )
    return out


def _series(rows):
    """Rows grouped by (case, observable, integrator), in first-seen order."""
    out = {}
    for r in rows:
        out.setdefault((r["case"], r["observable"], r["integrator"]), []).append(r)
    return out


def warm_up_cases():
    """Compile or load the kernels and run every case once per integrator; returns seconds."""
    t0 = time.perf_counter()
    warm_up()
    for fn in IMPACT_CASES.values():
        for integ in INTEGRATORS:
            fn(integ, GUARD_DIVISOR)
    return time.perf_counter() - t0


def impact_family(quick=False):
    """The impact family: every case, integrator, divisor and sample.

    Args:
        quick: use QUICK_DIVISORS instead of DIVISORS.
    Returns:
        dict impact (rows, see :func:`measure`) and impact_order (see :func:`fit_orders`).
    """
    rows = []
    for case in IMPACT_CASES:
        for integ in INTEGRATORS:
            for div in QUICK_DIVISORS if quick else DIVISORS:
                rows.extend(measure(case, integ, div))
    return dict(impact=rows, impact_order=fit_orders(rows))


def impact_continuous_family(quick=False):
    """The impact family again with the continuous-time contact law (contact.exact_restitution false):
    the restitution error the discrete law removes. Keys impact_continuous and impact_continuous_order."""
    LAW["contact.exact_restitution"] = False
    try:
        r = impact_family(quick)
    finally:
        LAW["contact.exact_restitution"] = True
    return dict(impact_continuous=r["impact"], impact_continuous_order=r["impact_order"])


_LAST = {}  # the impact family's result of this run, for the before/after plot


# ----------------------------------------------------------------------------- output


def _fmt(x):
    return "      --" if x is None or not math.isfinite(x) else f"{x:8.2e}"


def print_impact_table(result):
    """Print the worst relative errors per divisor with the fitted orders, then median wall times [ms]."""
    rows = result["impact"]
    divs = sorted({r["dt_divisor"] for r in rows})
    head = " ".join(f"{'t_c/' + str(d):>9}" for d in divs)
    print(
        "\nrelative error, worst of the samples (f, p) = "
        + ", ".join(f"({f:g}, {p:g})" for f, p in SAMPLES)
        + "\n(* refused by the simulator: run with the guard bypassed, not fitted; aligned = order of "
        "the first sample)"
    )
    print(f"{'case':<25} {'observable':<18} {'integrator':<16} {head} {'order':>6} {'aligned':>7}")
    for (case, obs, integ), ser in _series(rows).items():
        by = {r["dt_divisor"]: r for r in ser}
        cells = " ".join(_fmt(by[d]["error"]) + ("*" if by[d]["refused_by_simulator"] else " ") for d in divs)
        order, aligned = (("    --" if v is None else f"{v:6.2f}") for v in (ser[0]["order"], ser[0]["order_aligned"]))
        print(f"{case:<25} {obs:<18} {integ:<16} {cells} {order} {aligned:>7}")
    print(
        f"\nwall time of Simulator.advance [ms]: median over the samples of the best of {TIMING_REPEATS} runs "
        "(one run for sliding_to_rolling)"
    )
    print(f"{'case':<25} {'integrator':<16} {head}")
    for case in dict.fromkeys(r["case"] for r in rows):
        for integ in INTEGRATORS:
            by = {r["dt_divisor"]: r for r in rows if r["case"] == case and r["integrator"] == integ}
            print(f"{case:<25} {integ:<16} " + " ".join(f"{by[d]['wall_time'] * 1e3:9.2f}" for d in divs))


def print_continuous_table(result):
    print("\n--- the same impacts with the continuous-time law (contact.exact_restitution false) ---")
    print_impact_table({"impact": result["impact_continuous"]})


def plot_before_after(result, outdir):
    """work_precision_restitution_before_after.png: the worst restitution error against dt, the continuous-time
    law (before) and the discrete law (after), per case and integrator."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    after = _LAST.get("impact")
    if after is None:
        return []
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.6), constrained_layout=True)
    for ax, case in zip(axes, ("particle_particle_normal", "particle_wall_normal")):
        for rows, style, law in (
            (result["impact_continuous"], "--", "continuous-time law"),
            (after["impact"], "-", "discrete law"),
        ):
            for k, integ in enumerate(INTEGRATORS):
                ser = [
                    r
                    for r in rows
                    if r["case"] == case and r["observable"] == "restitution" and r["integrator"] == integ
                ]
                ax.loglog(
                    [r["dt"] for r in ser],
                    [max(r["error"], 1e-16) for r in ser],
                    style,
                    marker="o",
                    ms=4,
                    color=f"C{k}",
                    label=f"{integ}, {law}",
                )
        ax.axhline(5e-3, color="k", lw=0.8, ls=":", label="0.5 %")
        ax.set(
            title=f"{case.replace('_', ' ')}: restitution",
            xlabel="time step dt [s]",
            ylabel="relative error (worst sample)",
        )
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
    path = str(Path(outdir) / "work_precision_restitution_before_after.png")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return [path]


def _plot_case(ax, rows, case, xkey, xlabel):
    """Draw one case's error series against ``xkey`` (dt or wall_time) on log-log axes ``ax``."""
    observables = list(dict.fromkeys(r["observable"] for r in rows if r["case"] == case))
    for (c, obs, integ), ser in _series(rows).items():
        if c != case:
            continue
        x = [r[xkey] for r in ser]
        y = [max(r["error"], 1e-16) for r in ser]
        order = ser[0]["order"]
        label = f"{obs}, {integ}" + ("" if order is None else f" (p = {order:.2f})")
        color = f"C{observables.index(obs)}"
        ax.loglog(x, y, "-" if integ == INTEGRATORS[0] else "--", color=color, marker="o", ms=4, label=label)
        bad = [(xx, yy) for xx, yy, r in zip(x, y, ser) if r["refused_by_simulator"]]
        if bad:
            ax.loglog(*zip(*bad), "x", color=color, ms=10)
    ax.set(title=case.replace("_", " "), xlabel=xlabel, ylabel="relative error (worst sample)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)


def plot_impact(result, outdir):
    """Write log-log PNGs: error against dt and error against wall time, one panel per case.

    Args:
        result: dict from :func:`impact_family`; outdir: folder for the PNGs.
    Returns:
        the two paths written. Colour: observable; solid: velocity Verlet, dashed: position Verlet;
        crosses: steps the simulator refuses (run with the guard bypassed).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = result["impact"]
    cases = list(dict.fromkeys(r["case"] for r in rows))
    ncol = 2 if len(cases) > 1 else 1
    nrow = -(-len(cases) // ncol)
    paths = []
    for xkey, xlabel, name in (
        ("dt", "time step dt [s]", "work_precision_impact_dt.png"),
        ("wall_time", "wall time of advance [s]", "work_precision_impact_wall.png"),
    ):
        fig, axes = plt.subplots(nrow, ncol, figsize=(6.5 * ncol, 4.6 * nrow), constrained_layout=True, squeeze=False)
        for ax, case in zip(axes.flat, cases):
            _plot_case(ax, rows, case, xkey, xlabel)
        for ax in axes.flat[len(cases) :]:
            ax.set_visible(False)
        paths.append(str(Path(outdir) / name))
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)
    return paths


class Family(NamedTuple):
    """One section of the benchmark: run(quick) returns the keys it adds to the JSON; report(result)
    prints them; plot(result, outdir) writes PNGs and returns their paths."""

    run: Callable
    report: Callable
    plot: Callable


# The sections, in order. The scene level (the paper scene ensemble) is to be added here as "scene",
# with its own JSON keys, table and plots.
def _scene_family():
    from . import work_precision_scene as ws

    return Family(
        lambda quick: ws.scene_family(
            quick,
            SCENE_OPTIONS.get("seeds"),
            SCENE_OPTIONS.get("duration"),
            SCENE_OPTIONS.get("workers"),
            SCENE_OPTIONS.get("only"),
            SCENE_OPTIONS.get("reuse"),
        ),
        ws.print_scene_table,
        ws.plot_scene,
    )


SCENE_OPTIONS = {}
FAMILIES = {
    "impact": Family(impact_family, print_impact_table, plot_impact),
    "impact_continuous": Family(impact_continuous_family, print_continuous_table, plot_before_after),
    "scene": None,
}


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m bench.work_precision", description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help=f"divisors {QUICK_DIVISORS} instead of {DIVISORS}")
    p.add_argument(
        "--json",
        help="default bench/results/work_precision.json (--quick: work_precision_quick.json, "
        "so a quick run never replaces the full results)",
    )
    p.add_argument("--plots", help="folder for the PNG plots (default bench/results, --quick: bench/results/quick)")
    p.add_argument(
        "--only",
        choices=sorted(FAMILIES),
        action="append",
        help="run only this family (impact: closed-form contacts; scene: the paper scene ensembles)",
    )
    p.add_argument("--seeds", type=int, help="scene family: seeds per setting (default 5, --quick 3)")
    p.add_argument("--duration", type=float, help="scene family: simulated seconds (default 15, --quick 4)")
    p.add_argument("--workers", type=int, help="scene family: worker processes (default: the CPU count)")
    p.add_argument(
        "--setting",
        action="append",
        metavar="NAME",
        help="scene family: run only this setting (repeatable; reduced_hole_bw_B for any b/w B)",
    )
    p.add_argument(
        "--reuse",
        action="store_true",
        help="scene family: keep the points already in --json (same duration) and run only the "
        "missing setting x seed points, e.g. to add seeds",
    )
    a = p.parse_args(argv)
    a.json = a.json or str(RESULTS / ("work_precision_quick.json" if a.quick else "work_precision.json"))
    a.plots = a.plots or str(RESULTS / "quick" if a.quick else RESULTS)
    old_json = json.loads(Path(a.json).read_text()) if (a.only or a.reuse) and Path(a.json).exists() else {}
    if a.setting:
        from . import work_precision_scene as ws

        try:
            for n in a.setting:
                ws.named_setting(n)
        except ValueError as exc:
            p.error(str(exc))
    SCENE_OPTIONS.update(
        seeds=a.seeds, duration=a.duration, workers=a.workers, only=a.setting, reuse=old_json if a.reuse else None
    )
    jit = warm_up_cases()
    out = dict(
        benchmark="work_precision",
        quick=a.quick,
        warm_up_time=jit,
        machine=dict(cpus=numba.config.NUMBA_NUM_THREADS, python=platform.python_version(), numba=numba.__version__),
    )
    Path(a.plots).mkdir(parents=True, exist_ok=True)
    plots = []
    t0 = time.perf_counter()
    out = {**old_json, **out}  # --only keeps the other family's results in the file
    for name in FAMILIES:
        if a.only and name not in a.only:
            continue
        family = FAMILIES[name] or _scene_family()
        result = family.run(a.quick)
        out.update(result)
        family.report(result)
        if name == "impact":
            _LAST["impact"] = result
        plots += family.plot(result, a.plots)
    out["run_time"] = time.perf_counter() - t0
    Path(a.json).parent.mkdir(parents=True, exist_ok=True)
    Path(a.json).write_text(json.dumps(out, indent=1))
    print(
        f"\nwarm-up (JIT or cache load) {jit:.1f} s, benchmark {out['run_time']:.1f} s; wrote {a.json}, "
        f"{', '.join(plots)}"
    )


if __name__ == "__main__":
    main()
