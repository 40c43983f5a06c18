"""Tests for tsm_sim.kinematics (paper Eq. 6-12).

Reference values, finite differences against the analytic partial and total
derivatives, orthonormality, angular velocity and the live-tuning class.
"""

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

_REPO = Path(__file__).resolve().parents[1]
if str(_REPO) not in sys.path:
    sys.path.insert(0, str(_REPO))

from tsm_sim import kinematics as km
from tsm_sim.kinematics import (
    MOTIONS,
    MachineMotion,
    Pose,
    frame_at,
    machine_at,
    ramp,
    to_vessel,
    vessel_point_velocity,
)

VECTORS = _REPO / "tests" / "data" / "kinematics_vectors.json"  # independent values, checked by finite differences
RPM = 2.0 * math.pi / 60.0


# ---------------------------------------------------------------------------
# Independent literal transcription of Eq. 6-7 (docs/model.md section 2)
# ---------------------------------------------------------------------------
def r_ref(phi, alpha, beta, eps, u, e):
    c, s = math.cos(phi), math.sin(phi)
    ca, sa = math.cos(alpha), math.sin(alpha)
    cb, sb = math.cos(beta), math.sin(beta)
    return np.array(
        [
            u * c - u * c * cb + e * s - eps * s + u * s * sa * sb - e * s * ca,
            u * s - u * s * cb - e * c + eps * c - u * c * sa * sb + e * c * ca,
            u * sb * ca + e * sa,
        ]
    )


def A_ref(phi, alpha, beta):
    c, s = math.cos(phi), math.sin(phi)
    ca, sa = math.cos(alpha), math.sin(alpha)
    cb, sb = math.cos(beta), math.sin(beta)
    return np.array(
        [
            [c * cb - s * sa * sb, s * cb + c * sa * sb, -ca * sb],
            [-s * ca, c * ca, sa],
            [c * sb + s * sa * cb, s * sb - c * sa * cb, ca * cb],
        ]
    )


def P_ref(phi):
    """Rotation about z by phi as Eq. 7 uses it (docs/model.md section 2a)."""
    c, s = math.cos(phi), math.sin(phi)
    return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


def A_tumbling_ref(phi, alpha, beta):
    """The tumbling form P(phi)^T A_Eq7: the vessel does not turn about its own axis."""
    return P_ref(phi).T @ A_ref(phi, alpha, beta)


def frame(phi, alpha, beta, eps, u, e, rates=(0.0, 0.0, 0.0, 0.0), spin=1.0):
    """frame_at with the rates (phi, alpha, beta, eps) given; returns (r, A, r_dot, A_dot, omega_l)."""
    out = [np.full(3, np.nan), np.full((3, 3), np.nan), np.full(3, np.nan), np.full((3, 3), np.nan), np.full(3, np.nan)]
    om, ad, bd, epsd = rates
    frame_at(Pose(phi, om, alpha, ad, beta, bd, eps, epsd), u, e, spin, *out)
    return out


def eval_derivs(phi, alpha, beta, eps, u, e, spin=1.0):
    """r, A and the partial derivatives by phi, alpha, beta and eps, each as frame_at's total derivative
    with that one rate set to 1."""
    out = {}
    for var, rates in (("phi", (1, 0, 0, 0)), ("alpha", (0, 1, 0, 0)), ("beta", (0, 0, 1, 0)), ("eps", (0, 0, 0, 1))):
        r, A, rd, Ad, _ = frame(phi, alpha, beta, eps, u, e, rates, spin)
        out["r"], out["A"] = r, A
        out["dr_d" + var], out["dA_d" + var] = rd, Ad
    return out


def eval_machine(mach, t):
    r, A, rd, Ad, om = (
        np.full(3, np.nan),
        np.full((3, 3), np.nan),
        np.full(3, np.nan),
        np.full((3, 3), np.nan),
        np.full(3, np.nan),
    )
    machine_at(mach, t, r, A, rd, Ad, om)
    return r, A, rd, Ad, om


def random_params(rng, max_angle_deg):
    a = math.radians(max_angle_deg)
    return dict(
        phi=rng.uniform(-2 * math.pi, 2 * math.pi),
        alpha=rng.uniform(-a, a),
        beta=rng.uniform(-a, a),
        eps=rng.uniform(0.0, 0.3),
        u=rng.uniform(0.05, 0.3),
        e=rng.uniform(0.05, 0.3),
    )


def param_sets():
    rng = np.random.default_rng(12345)
    sets = [random_params(rng, 2.0) for _ in range(4)]
    sets += [random_params(rng, 30.0) for _ in range(4)]
    sets.append(dict(phi=0.3, alpha=math.radians(30), beta=math.radians(-30), eps=0.3, u=0.15, e=0.10))
    return sets


PARAM_SETS = param_sets()


# ---------------------------------------------------------------------------
# Reference vectors
# ---------------------------------------------------------------------------
def _load_cases():
    if not VECTORS.is_file():
        pytest.skip(f"reference vectors not found at {VECTORS}")
    with open(VECTORS) as f:
        return json.load(f)["cases"]


def test_reference_vectors():
    cases = _load_cases()
    assert len(cases) > 0
    for case in cases:
        phi = case["phase_rad"]
        alpha = math.radians(case["alpha_deg"])
        beta = math.radians(case["beta_deg"])
        eps, u, e = case["eccentricity_m"], case["u_m"], case["e_m"]
        omega = case["speed_rpm"] * RPM
        want = {k: np.array(case[k]) for k in ("r", "A", "r_dot", "A_dot")}

        d = eval_derivs(phi, alpha, beta, eps, u, e)
        got = dict(r=d["r"], A=d["A"], r_dot=omega * d["dr_dphi"], A_dot=omega * d["dA_dphi"])
        for k in want:
            np.testing.assert_allclose(got[k], want[k], rtol=0, atol=1e-12, err_msg=f"frame_at {k} {case}")

        # Same through the packed kernel (constant alpha/beta/eps, no ramps), both motions.
        for motion in MOTIONS:
            m = MachineMotion(
                case["speed_rpm"],
                case["alpha_deg"],
                case["beta_deg"],
                eps,
                u,
                e,
                ramp_time_s=0.5,
                phase0_rad=phi - omega * 2.0,
                motion=motion,
            )
            r, A, rd, Ad, _ = m.frame(2.0)
            tumbling = motion == "tumbling"
            for k, v in (("r", r), ("A", A), ("r_dot", rd), ("A_dot", Ad)):
                key = k + "_tumbling" if tumbling and k.startswith("A") else k
                np.testing.assert_allclose(
                    v, np.array(case[key]), rtol=0, atol=1e-12, err_msg=f"machine_at {motion} {k} {case}"
                )


# ---------------------------------------------------------------------------
# Eq. 6-7 and partial derivatives
# ---------------------------------------------------------------------------
SPIN = {"spinning": 1.0, "tumbling": 0.0}
A_FORMS = {"spinning": A_ref, "tumbling": A_tumbling_ref}


@pytest.mark.parametrize("p", PARAM_SETS)
@pytest.mark.parametrize("motion", SPIN)
def test_frame_matches_equations(p, motion):
    d = eval_derivs(**p, spin=SPIN[motion])
    np.testing.assert_allclose(d["r"], r_ref(**p), rtol=0, atol=1e-14)
    np.testing.assert_allclose(d["A"], A_FORMS[motion](p["phi"], p["alpha"], p["beta"]), rtol=0, atol=1e-14)


@pytest.mark.parametrize("p", PARAM_SETS)
@pytest.mark.parametrize("var", ["phi", "alpha", "beta", "eps"])
@pytest.mark.parametrize("motion", SPIN)
def test_partials_finite_differences(p, var, motion):
    h = 1e-6
    d = eval_derivs(**p, spin=SPIN[motion])
    A_of = A_FORMS[motion]
    hi, lo = dict(p), dict(p)
    hi[var] += h
    lo[var] -= h
    dr_fd = (r_ref(**hi) - r_ref(**lo)) / (2 * h)
    dA_fd = (A_of(hi["phi"], hi["alpha"], hi["beta"]) - A_of(lo["phi"], lo["alpha"], lo["beta"])) / (2 * h)
    np.testing.assert_allclose(d["dr_d" + var], dr_fd, rtol=0, atol=1e-8)
    if var == "eps":
        np.testing.assert_array_equal(dA_fd, 0.0)
    else:
        np.testing.assert_allclose(d["dA_d" + var], dA_fd, rtol=0, atol=1e-8)


def test_frame_overwrites_outputs():
    p = PARAM_SETS[-1]
    rates = (0.3, -0.2, 0.1, 0.05)
    out = [np.full(3, 7.0), np.full((3, 3), 7.0), np.full(3, 7.0), np.full((3, 3), 7.0), np.full(3, 7.0)]
    frame_at(
        Pose(p["phi"], rates[0], p["alpha"], rates[1], p["beta"], rates[2], p["eps"], rates[3]),
        p["u"],
        p["e"],
        0.0,
        *out,
    )
    for got, want in zip(out, frame(**p, rates=rates, spin=0.0)):
        np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("motion", SPIN)
def test_A_orthonormal(motion):
    rng = np.random.default_rng(7)
    for _ in range(50):
        p = random_params(rng, 89.0)
        A = eval_derivs(**p, spin=SPIN[motion])["A"]
        np.testing.assert_allclose(A @ A.T, np.eye(3), rtol=0, atol=1e-14)
        assert abs(np.linalg.det(A) - 1.0) < 1e-13


@pytest.mark.parametrize("p", PARAM_SETS)
def test_both_motions_share_the_axis_and_the_orbit(p):
    """Only the turn about the vessel axis differs: r, the axis A^T z (A's last row) and its rate agree."""
    sp = frame(**p, rates=(0.7, 0.0, 0.0, 0.0), spin=1.0)
    tu = frame(**p, rates=(0.7, 0.0, 0.0, 0.0), spin=0.0)
    np.testing.assert_array_equal(sp[0], tu[0])
    np.testing.assert_array_equal(sp[2], tu[2])
    np.testing.assert_allclose(sp[1][2], tu[1][2], rtol=0, atol=1e-15)
    np.testing.assert_allclose(sp[3][2], tu[3][2], rtol=0, atol=1e-15)


@pytest.mark.parametrize("p", PARAM_SETS)
def test_angular_velocity_of_each_motion(p):
    """At constant tilt, spinning turns the body about the shaft: omega = omega_s z (in K_g); tumbling
    only precesses the axis: omega = omega_s (z - A^T z), so about its own axis it turns by
    -omega_s (1 - cos tilt), and not at all when untilted."""
    om = 2.3
    z = np.array([0.0, 0.0, 1.0])
    for spin, want_g in ((1.0, lambda A: om * z), (0.0, lambda A: om * (z - A.T @ z))):
        r, A, rd, Ad, wl = frame(**p, rates=(om, 0.0, 0.0, 0.0), spin=spin)
        np.testing.assert_allclose(A.T @ wl, want_g(A), rtol=0, atol=1e-12)
    cos_tilt = A[2, 2]
    assert wl[2] == pytest.approx(-om * (1.0 - cos_tilt), abs=1e-12)
    # untilted, the tumbling vessel only translates: A = I, no rotation, its origin on a circle of radius eps
    flat = dict(p, alpha=0.0, beta=0.0)
    r, A, rd, Ad, wl = frame(**flat, rates=(om, 0.0, 0.0, 0.0), spin=0.0)
    np.testing.assert_allclose(A, np.eye(3), rtol=0, atol=1e-15)
    np.testing.assert_allclose(Ad, 0.0, rtol=0, atol=1e-15)
    np.testing.assert_allclose(wl, 0.0, rtol=0, atol=1e-15)
    assert math.hypot(r[0], r[1]) == pytest.approx(flat["eps"], abs=1e-15)
    assert np.linalg.norm(rd) == pytest.approx(om * flat["eps"], abs=1e-14)


# ---------------------------------------------------------------------------
# ramp
# ---------------------------------------------------------------------------
def test_ramp():
    assert ramp(0.5, 1.0, 3.0, 1.0, 2.0) == (1.0, 0.0)
    v, rate = ramp(1.5, 1.0, 3.0, 1.0, 2.0)
    assert v == pytest.approx(1.5) and rate == pytest.approx(1.0)
    v, rate = ramp(2.0, 1.0, 3.0, 1.0, 2.0)
    assert v == pytest.approx(2.0) and rate == pytest.approx(1.0)
    assert ramp(3.0, 1.0, 3.0, 1.0, 2.0) == (3.0, 0.0)
    assert ramp(10.0, 1.0, 3.0, 1.0, 2.0) == (3.0, 0.0)
    # step
    assert ramp(0.999, 1.0, 3.0, 1.0, 0.0) == (1.0, 0.0)
    assert ramp(1.0, 1.0, 3.0, 1.0, 0.0) == (3.0, 0.0)
    assert ramp(5.0, 1.0, 3.0, 1.0, -1.0) == (3.0, 0.0)
    # decreasing ramp
    v, rate = ramp(1.25, 3.0, 1.0, 1.0, 0.5)
    assert v == pytest.approx(2.0) and rate == pytest.approx(-4.0)


# ---------------------------------------------------------------------------
# Packed layout
# ---------------------------------------------------------------------------
def test_packed_motion():
    m = MachineMotion(50.0, 1.0, 0.65, 0.04, 0.15, 0.10, 0.5, phase0_rad=0.2)
    pk = m.packed()
    assert isinstance(pk, km.Motion) and isinstance(pk.alpha, km.Ramp)
    assert pk.omega0 == pk.omega1 == pytest.approx(50.0 * RPM)
    assert pk.phi0 == pytest.approx(0.2)
    assert pk.u == 0.15 and pk.e == 0.10
    assert pk.alpha.v1 == pytest.approx(math.radians(1.0))
    assert pk.beta.v1 == pytest.approx(math.radians(0.65))
    assert pk.eps.v1 == 0.04
    m.set_alpha_deg(2.0, 1.0)
    assert m.packed().alpha == km.Ramp(math.radians(1.0), math.radians(2.0), 1.0, 0.5)
    assert pk.alpha.v1 == pytest.approx(math.radians(1.0))  # the earlier Motion is unchanged


# ---------------------------------------------------------------------------
# Total time derivatives during ramps, omega_l
# ---------------------------------------------------------------------------
def ramping_machine(large=False, motion="spinning"):
    if large:
        m = MachineMotion(120.0, 20.0, -10.0, 0.05, 0.2, 0.12, 1.0, phase0_rad=0.4, motion=motion)
        m.set_alpha_deg(35.0, 0.2)
        m.set_beta_deg(25.0, 0.25)
        m.set_eccentricity_m(0.25, 0.1)
    else:
        m = MachineMotion(50.0, 1.0, 0.65, 0.04, 0.15, 0.10, 0.5, phase0_rad=0.1, motion=motion)
        m.set_alpha_deg(2.0, 0.1)
        m.set_beta_deg(-1.5, 0.15)
        m.set_eccentricity_m(0.02, 0.05)
    return m


@pytest.mark.parametrize("large", [False, True])
@pytest.mark.parametrize("motion", SPIN)
def test_total_derivatives_during_ramp(large, motion):
    m = ramping_machine(large, motion)
    mach = m.packed()
    h = 1e-6
    for t in (0.27, 0.33, 0.41):
        vals = m.values(t)
        assert vals["alpha_rate"] != 0 and vals["beta_rate"] != 0
        assert vals["eps_rate"] != 0
        r, A, rd, Ad, _ = eval_machine(mach, t)
        r_p, A_p, *_ = eval_machine(mach, t + h)
        r_m, A_m, *_ = eval_machine(mach, t - h)
        np.testing.assert_allclose(rd, (r_p - r_m) / (2 * h), rtol=0, atol=1e-8)
        np.testing.assert_allclose(Ad, (A_p - A_m) / (2 * h), rtol=0, atol=1e-8)
        # consistency with the chain rule over the partial derivatives
        d = eval_derivs(vals["phi"], vals["alpha"], vals["beta"], vals["eps"], m.u_m, m.e_m, spin=SPIN[motion])
        np.testing.assert_allclose(r, d["r"], rtol=0, atol=1e-14)
        np.testing.assert_allclose(A, d["A"], rtol=0, atol=1e-14)
        rd_chain = (
            vals["omega"] * d["dr_dphi"]
            + vals["alpha_rate"] * d["dr_dalpha"]
            + vals["beta_rate"] * d["dr_dbeta"]
            + vals["eps_rate"] * d["dr_deps"]
        )
        Ad_chain = (
            vals["omega"] * d["dA_dphi"] + vals["alpha_rate"] * d["dA_dalpha"] + vals["beta_rate"] * d["dA_dbeta"]
        )
        np.testing.assert_allclose(rd, rd_chain, rtol=0, atol=1e-12)
        np.testing.assert_allclose(Ad, Ad_chain, rtol=0, atol=1e-12)


@pytest.mark.parametrize("large", [False, True])
@pytest.mark.parametrize("motion", SPIN)
def test_omega_l_vessel_fixed_point(large, motion):
    m = ramping_machine(large, motion)
    mach = m.packed()
    h = 1e-6
    rng = np.random.default_rng(3)
    for t in (0.0, 0.27, 0.41, 3.0):
        r, A, rd, Ad, om = eval_machine(mach, t)
        # S = -A_dot A^T is skew-symmetric
        S = -Ad @ A.T
        np.testing.assert_allclose(S, -S.T, rtol=0, atol=1e-12)
        np.testing.assert_allclose(om, [S[2, 1], S[0, 2], S[1, 0]], rtol=0, atol=1e-14)
        r_p, A_p, *_ = eval_machine(mach, t + h)
        r_m, A_m, *_ = eval_machine(mach, t - h)
        for _ in range(3):
            q_l = rng.uniform(-0.5, 0.5, 3)
            v_fd = ((r_p + A_p.T @ q_l) - (r_m + A_m.T @ q_l)) / (2 * h)
            v_an = rd + A.T @ np.cross(om, q_l)
            np.testing.assert_allclose(v_an, v_fd, rtol=0, atol=1e-8)
            np.testing.assert_allclose(vessel_point_velocity(q_l, rd, A, om), v_an, rtol=0, atol=1e-14)
            # such a point is at rest relative to the vessel
            q_g = r + A.T @ q_l
            ql2, vl = to_vessel(q_g, v_an, r, A, rd, Ad)
            np.testing.assert_allclose(ql2, q_l, rtol=0, atol=1e-14)
            np.testing.assert_allclose(vl, 0.0, rtol=0, atol=1e-12)
    # after the ramps: spinning turns at the shaft speed, tumbling at omega |z - A^T z| = omega 2 sin(tilt / 2)
    _, A, _, _, om = eval_machine(mach, 3.0)
    omega = m.values(3.0)["omega"]
    if motion == "spinning":
        assert np.linalg.norm(om) == pytest.approx(omega, rel=1e-12)
    else:
        tilt = math.acos(A[2, 2])
        assert np.linalg.norm(om) == pytest.approx(omega * 2.0 * math.sin(tilt / 2.0), rel=1e-9)


def test_to_vessel_formula():
    m = ramping_machine(True)
    r, A, rd, Ad, _ = m.frame(0.3)
    q_g = np.array([0.1, -0.2, 0.3])
    v_g = np.array([1.0, 2.0, -0.5])
    q_l, v_l = to_vessel(q_g, v_g, r, A, rd, Ad)
    np.testing.assert_allclose(q_l, A @ (q_g - r), rtol=0, atol=1e-14)
    np.testing.assert_allclose(v_l, A @ (v_g - rd) + Ad @ (q_g - r), rtol=0, atol=1e-13)


# ---------------------------------------------------------------------------
# MachineMotion
# ---------------------------------------------------------------------------
def test_speed_change_phase_continuous():
    m = MachineMotion(50.0, 1.0, 0.65, 0.04, 0.15, 0.10, 0.5, phase0_rad=0.3)
    t1 = 1.7
    assert m.phase(t1) == pytest.approx(0.3 + 50.0 * RPM * t1, abs=1e-12)
    phi_before = m.phase(t1)
    r_before, A_before, *_ = m.frame(t1)
    m.set_speed_rpm(120.0, t1)
    assert m.speed_rpm == pytest.approx(120.0)
    assert m.phase(t1) == pytest.approx(phi_before, abs=1e-12)
    r_after, A_after, *_ = m.frame(t1)
    np.testing.assert_allclose(r_after, r_before, rtol=0, atol=1e-12)
    np.testing.assert_allclose(A_after, A_before, rtol=0, atol=1e-12)
    dt = 1e-3
    assert (m.phase(t1 + dt) - m.phase(t1)) / dt == pytest.approx(120.0 * RPM, rel=1e-9)
    assert m.values(t1 + 0.5)["omega"] == pytest.approx(120.0 * RPM)
    # the frame rotates at the new speed: r_dot = omega_new * dr/dphi
    v = m.values(t1 + 0.5)
    d = eval_derivs(v["phi"], v["alpha"], v["beta"], v["eps"], 0.15, 0.10)
    np.testing.assert_allclose(m.frame(t1 + 0.5)[2], 120.0 * RPM * d["dr_dphi"], rtol=0, atol=1e-12)
    # a second change keeps continuity too
    phi2 = m.phase(4.0)
    m.set_speed_rpm(10.0, 4.0)
    assert m.phase(4.0) == pytest.approx(phi2, abs=1e-12)
    assert m.phase(5.0) == pytest.approx(phi2 + 10.0 * RPM, abs=1e-12)


def test_speed_ramp_integrates_the_phase_exactly():
    T, t1 = 0.5, 1.2
    m = MachineMotion(50.0, 1.0, 0.65, 0.04, 0.15, 0.10, 0.5, phase0_rad=0.1, speed_ramp_time_s=T)
    phi1 = m.phase(t1)
    m.set_speed_rpm(250.0, t1)
    assert m.speed_rpm == pytest.approx(250.0) and m.phase(t1) == pytest.approx(phi1, abs=1e-12)
    # the speed is linear in time over the ramp, then constant
    for tau, want in ((0.0, 50.0), (0.25, 150.0), (0.5, 250.0), (2.0, 250.0)):
        assert m.values(t1 + tau)["omega"] == pytest.approx(want * RPM, rel=1e-12)
    # the phase is the speed's integral (trapezoid on a fine grid), through and after the ramp
    ts = np.linspace(t1, t1 + 1.5, 30001)
    om = np.array([m.values(t)["omega"] for t in ts])
    integral = phi1 + np.concatenate([[0.0], np.cumsum(0.5 * (om[1:] + om[:-1]) * np.diff(ts))])
    got = np.array([m.phase(t) for t in ts])
    np.testing.assert_allclose(got, integral, atol=1e-8)
    # mid-ramp, the frame's velocity is the finite difference of its position
    t, h = t1 + 0.2, 1e-6
    r_p, A_p, *_ = m.frame(t + h)
    r_m, A_m, *_ = m.frame(t - h)
    _, _, rd, Ad, _ = m.frame(t)
    np.testing.assert_allclose(rd, (r_p - r_m) / (2 * h), atol=1e-7)
    np.testing.assert_allclose(Ad, (A_p - A_m) / (2 * h), atol=1e-7)
    # a change during a ramp starts from the speed reached so far
    m.set_speed_rpm(0.0, t1 + 0.25)
    assert m.values(t1 + 0.25)["omega"] == pytest.approx(150.0 * RPM, rel=1e-12)
    assert m.values(t1 + 0.75)["omega"] == 0.0


@pytest.mark.parametrize(
    "setter,key,scale,start,target",
    [
        ("set_alpha_deg", "alpha", math.radians(1.0), 1.0, 3.0),
        ("set_beta_deg", "beta", math.radians(1.0), 0.65, -2.0),
        ("set_eccentricity_m", "eps", 1.0, 0.04, 0.025),
    ],
)
def test_ramp_reaches_target_linearly(setter, key, scale, start, target):
    T = 0.5
    kw = dict(alpha_deg=1.0, beta_deg=0.65, eccentricity_m=0.04)
    m = MachineMotion(50.0, u_m=0.15, e_m=0.10, ramp_time_s=T, **kw)
    t0 = 2.0
    assert m.values(t0)[key] == pytest.approx(start * scale, abs=1e-15)
    getattr(m, setter)(target, t0)
    prop = {"alpha": "alpha_deg", "beta": "beta_deg", "eps": "eccentricity_m"}[key]
    assert getattr(m, prop) == pytest.approx(target)
    v0, v1 = start * scale, target * scale
    assert m.values(t0 - 0.1)[key] == pytest.approx(v0, abs=1e-15)
    assert m.values(t0)[key] == pytest.approx(v0, abs=1e-15)
    for f in (0.1, 0.25, 0.5, 0.9):
        vals = m.values(t0 + f * T)
        assert vals[key] == pytest.approx(v0 + f * (v1 - v0), abs=1e-14)
        assert vals[key + "_rate"] == pytest.approx((v1 - v0) / T, abs=1e-13)
    for dt in (T, T + 1e-9, T + 3.0):
        vals = m.values(t0 + dt)
        assert vals[key] == pytest.approx(v1, abs=1e-15)
        assert vals[key + "_rate"] == 0.0
    # other quantities untouched
    for other in {"alpha", "beta", "eps"} - {key}:
        assert m.values(t0 + 0.25)[other + "_rate"] == 0.0


def test_retarget_mid_ramp_is_continuous():
    T = 0.5
    m = MachineMotion(50.0, 1.0, 0.65, 0.04, 0.15, 0.10, T)
    m.set_alpha_deg(3.0, 1.0)
    t1 = 1.2  # 40 % of the way: 1.8 deg
    a_mid = m.values(t1)["alpha"]
    assert a_mid == pytest.approx(math.radians(1.8), abs=1e-14)
    r_b, A_b, *_ = m.frame(t1)
    m.set_alpha_deg(0.0, t1)
    assert m.values(t1)["alpha"] == pytest.approx(a_mid, abs=1e-15)
    r_a, A_a, *_ = m.frame(t1)
    np.testing.assert_allclose(r_a, r_b, rtol=0, atol=1e-14)
    np.testing.assert_allclose(A_a, A_b, rtol=0, atol=1e-14)
    # new ramp: from 1.8 deg to 0 over a full ramp_time
    assert m.values(t1 + 0.25)["alpha"] == pytest.approx(math.radians(0.9), abs=1e-14)
    assert m.values(t1 + 0.25)["alpha_rate"] == pytest.approx(-math.radians(1.8) / T, abs=1e-13)
    assert m.values(t1 + T)["alpha"] == pytest.approx(0.0, abs=1e-15)
    # new ramp time applies to ramps started afterwards
    m.set_ramp_time_s(2.0)
    assert m.ramp_time_s == 2.0
    m.set_eccentricity_m(0.05, 3.0)
    assert m.values(4.0)["eps"] == pytest.approx(0.045, abs=1e-15)
    m.set_ramp_time_s(0.0)  # step
    m.set_beta_deg(2.0, 5.0)
    assert m.values(5.0)["beta"] == pytest.approx(math.radians(2.0), abs=1e-15)
    with pytest.raises(ValueError):
        m.set_ramp_time_s(-1.0)


@pytest.mark.parametrize("motion", SPIN)
def test_pose_quaternion(motion):
    for large in (False, True):
        m = ramping_machine(large, motion)
        for t in (0.0, 0.3, 1.1, 7.3, 12.9):
            pos, q = m.pose(t)
            r, A, *_ = m.frame(t)
            np.testing.assert_allclose(pos, r, rtol=0, atol=1e-15)
            assert q.shape == (4,)
            assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-14)
            x, y, z, w = q
            R = np.array(
                [
                    [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                    [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                    [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
                ]
            )
            np.testing.assert_allclose(R, A.T, rtol=0, atol=1e-13)
            # R maps K_l components to K_g components
            q_l = np.array([0.1, 0.2, 0.3])
            np.testing.assert_allclose(A @ (pos + R @ q_l - r), q_l, rtol=0, atol=1e-13)


def test_quaternion_all_branches():
    # rotations by ~pi about each axis hit every branch of the conversion
    for axis in np.eye(3):
        for ang in (0.1, 3.1, math.pi):
            K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
            R = np.eye(3) + math.sin(ang) * K + (1 - math.cos(ang)) * K @ K
            q = km._rotation_to_quaternion(R)
            want = np.append(axis * math.sin(ang / 2), math.cos(ang / 2))
            # q and -q are the same rotation
            assert min(np.abs(q - want).max(), np.abs(q + want).max()) < 1e-12


def test_motion_choice():
    assert MachineMotion(50.0, 1.0, 0.65, 0.04, 0.15, 0.10, 0.5).motion == "tumbling"
    tu = MachineMotion(50.0, 1.0, 0.65, 0.04, 0.15, 0.10, 0.5, motion="tumbling")
    assert tu.motion == "tumbling" and tu.packed().spin == 0.0
    with pytest.raises(ValueError, match="motion = 'wobbling' is not allowed: choose one of tumbling, spinning"):
        MachineMotion(50.0, 1.0, 0.65, 0.04, 0.15, 0.10, 0.5, motion="wobbling")
    # over a revolution the tumbling vessel's outlets keep their direction: x' stays within the tilt of x
    for t in np.linspace(0.0, 1.2, 7):
        _, A, *_ = tu.frame(t)
        assert A[0, 0] > math.cos(math.radians(1.3))
