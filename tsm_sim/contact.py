"""Contact laws (paper Eq. 2-5 and 17-21): small pure functions of overlap and velocity.

Normal force (Eq. 4-5): F_n = k delta + c d(delta)/dt along the unit normal n that points from the
other body (particle j or the wall) to particle i. The damping coefficient comes from a coefficient of
restitution e per pair: zeta = -ln(e) / sqrt(pi^2 + ln(e)^2), c = 2 zeta sqrt(k m*).

Exact restitution at the step used (``contact.exact_restitution``, the default; docs/model.md section 5).
A time-stepped contact samples the force once per step h, so the simulated restitution differs from the
closed form by an error that depends on h and on where in a step the contact starts and ends: the
dashpot force c v_n jumps at zero overlap (an O(h) impulse error, first order), and the spring force
k delta has a kink there (O(h^2)). Two measures remove it:

* Edge terms: within two steps of a contact's start or end (delta < 2 |v_n| h, tau = delta / (|v_n| h)
  the distance to the edge in steps) the sampled force is weighted so that its impulse equals the
  integral over the part of the step actually in contact, for any position of the edge in the step:
  the dashpot by w(tau) = 3/2 tau (tau < 1), 2 - tau / 2 (1 <= tau < 2), and the spring gains
  k |v_n| h g(tau), g = (tau - 1/2)^2 / 2 - (1 - tau)^2 / 8 (tau < 1), (2 - tau)^2 / 8 (1 <= tau < 2).
  Both are continuous in delta, vanish beyond two steps and as h -> 0 (:func:`edge_terms`).
* Discrete damping: what remains is a bias of the integrator itself (for velocity Verlet the dashpot
  sees a predicted velocity, for position Verlet a backward difference). The damping ratio is chosen
  per contact as a function of x = h omega_0 = h sqrt(k / m*), zeta_d(x) = zeta + x (z1 + x (z2 + x (z3
  + x z4))), fitted so that a one-dimensional impact integrated by the same integrator with the same law
  returns e on average over the contact's phase in the step (:func:`discrete_damping_law`).

With ``contact.exact_restitution = false`` both are off (h_edge = 0, zeta_d = zeta): the continuous-time
law, as other DEM codes (LIGGGHTS) integrate it.

Clipping (``contact.limit_force``): by default the normal force is NOT clipped, so the damper may pull
for a short while at the end of a contact and the outgoing normal speed is exactly
e_out = exp(-pi zeta / sqrt(1 - zeta^2)) = e after a contact time t_c = pi / omega_d. With clipping on,
the contact ends when k delta + c d(delta)/dt reaches zero; :func:`clipped_restitution` gives the
matching closed form (Schwager & Poeschel 2007), which is slightly larger than e.

Tangential force (Eq. 17-20): Coulomb friction opposing the tangential relative velocity v_t of the
contact points, |F_t| = mu |F_n|, regularised below the slip speed v_reg:
F_t = -mu |F_n| v_t / max(|v_t|, v_reg). Above v_reg this is exact Coulomb sliding friction; below it
the force falls linearly to zero with the slip speed, so a resting contact does not chatter between
+mu F_n and -mu F_n from one step to the next. The price is creep: a contact that Coulomb friction
would hold at rest slips at a speed below v_reg (default 1 cm/s).
"""

import math

import numpy as np
from numba import njit


@njit(cache=True, inline="always")
def zeta_from_restitution(e):
    """Damping ratio of a linear spring-dashpot with restitution e.

    Args:
        e: coefficient of restitution, 0 < e <= 1 (dimensionless).
    Returns:
        zeta, 0 <= zeta < 1 (dimensionless).
    """
    if e >= 1.0:
        return 0.0
    le = math.log(e)
    return -le / math.sqrt(math.pi * math.pi + le * le)


@njit(cache=True, inline="always")
def damping_coefficient(zeta, k, m_eff):
    """c = 2 zeta sqrt(k m*) [N s/m] for stiffness k [N/m] and effective mass m* [kg]."""
    return 2.0 * zeta * math.sqrt(k * m_eff)


@njit(cache=True, inline="always")
def damping_law_coefficient(law, k, m_eff):
    """c = 2 zeta_d(x) sqrt(k m*) [N s/m] with x = h_edge sqrt(k / m*) (module docstring).

    Args:
        law: (zeta, z1, z2, z3, z4, h_edge): the damping polynomial of :func:`discrete_damping_law` and
            the step h [s] (0 for the continuous-time law, which gives zeta_d = zeta exactly).
        k: stiffness [N/m]; m_eff: effective mass m* [kg].
    """
    s = math.sqrt(k * m_eff)
    x = law[5] * k / s
    return 2.0 * (law[0] + x * (law[1] + x * (law[2] + x * (law[3] + x * law[4])))) * s


@njit(cache=True, inline="always")
def edge_terms(delta, vh):
    """Weights of a contact sampled within two steps of its start or end (module docstring).

    Args:
        delta: overlap [m] (> 0); vh = |v_n| h: the overlap's change over one step [m].
    Returns:
        (w, g): the dashpot's weight and the spring's extra force over k |v_n| h; (1, 0) beyond two steps.
    """
    if delta >= 2.0 * vh:
        return 1.0, 0.0
    tau = delta / vh
    if tau < 1.0:
        return 1.5 * tau, 0.5 * (tau - 0.5) * (tau - 0.5) - 0.125 * (1.0 - tau) * (1.0 - tau)
    return 2.0 - 0.5 * tau, 0.125 * (2.0 - tau) * (2.0 - tau)


@njit(cache=True, inline="always")
def normal_force(delta, v_n, k, c, h_edge, limit):
    """Signed normal force magnitude (positive = repulsive) [N].

    Args:
        delta: overlap [m] (> 0 in contact).
        v_n: normal relative velocity of i with respect to j along n [m/s]; d(delta)/dt = -v_n.
        k: stiffness [N/m]; c: damping coefficient [N s/m].
        h_edge: the step [s] for the edge terms (:func:`edge_terms`), 0 for none. With clipping only the
            start of a contact has them (its end is where the force reaches zero, not a jump).
        limit: True clips the force at zero (no attraction).
    """
    fs = k * delta
    fd = -c * v_n
    if h_edge > 0.0 and (v_n < 0.0 or not limit):
        vh = abs(v_n) * h_edge
        w, g = edge_terms(delta, vh)
        fs += k * vh * g
        fd *= w
    f = fs + fd
    if limit and f < 0.0:
        f = 0.0
    return f


@njit(cache=True, inline="always")
def friction_scale(vt_norm, fn, mu, v_reg):
    """Factor s with F_t = -s v_t for regularised Coulomb friction [N s/m].

    Args:
        vt_norm: |v_t| tangential slip speed [m/s]; fn: normal force [N]; mu: friction coefficient;
        v_reg: regularisation speed [m/s].
    """
    return mu * abs(fn) / max(vt_norm, v_reg)


def contact_time(k, m_eff, e):
    """Duration pi / omega_d of an unclipped linear spring-dashpot contact [s]."""
    z = zeta_from_restitution(e)
    return math.pi / (math.sqrt(k / m_eff) * math.sqrt(1.0 - z * z))


def clipped_restitution(e):
    """Outgoing/incoming normal speed when the normal force is clipped at zero.

    The overlap is delta(t) = v0/omega_d exp(-zeta omega_0 t) sin(omega_d t); the force
    k delta + c d(delta)/dt vanishes at t_e with cot(omega_d t_e) = (2 zeta^2 - 1) / (2 zeta sqrt(1-zeta^2)),
    and e_clip = -d(delta)/dt(t_e) / v0.

    Returns:
        (e_clip, t_e / t_c) where t_c = pi / omega_d.
    """
    z = zeta_from_restitution(e)
    if z == 0.0:
        return 1.0, 1.0
    sq = math.sqrt(1.0 - z * z)
    # omega_d t_e in (pi/2, pi): arccot of a negative number
    x = math.atan2(2.0 * z * sq, 2.0 * z * z - 1.0)
    wd_te = x
    w0_te = wd_te / sq
    ddelta = math.exp(-z * w0_te) * (math.cos(wd_te) - z / sq * math.sin(wd_te))
    return -ddelta, wd_te / math.pi


# ----------------------------------------------------------------------------- discrete damping law
INTEGRATOR_VV = 0  # the integrators of tsm_sim.integrate (velocity Verlet, position Verlet)
INTEGRATOR_PV = 1
LAW_X_MAX = 0.6  # largest h omega_0 a contact can have under the step guard h <= t_c / 10 (e >= 0.01)
LAW_PHASES = 16  # contact starts sampled over one step
LAW_NODES = (0.04, 0.08, 0.12, 0.16, 0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5, 0.55, 0.6)
ELASTIC_ZETA_RANGE = 0.01  # the search range of the damping ratio of an elastic contact (+-)


@njit(cache=True)
def impact_1d(zeta_d, x, phase, integrator, limit):
    """Restitution of a one-dimensional impact integrated as the kernels integrate it (unit mass and
    stiffness, so omega_0 = 1 and the step is h = x), with damping ratio zeta_d and the edge terms.

    Args:
        zeta_d: damping ratio of the dashpot; x = h omega_0; phase: the contact starts this fraction of a
        step after a step; integrator: INTEGRATOR_VV or INTEGRATOR_PV; limit: clip the force at zero.
    Returns:
        outgoing / incoming speed.
    """
    h = x
    c = 2.0 * zeta_d
    gap = h * (1.0 - phase)  # sphere above the wall, approaching at unit speed
    v = -1.0
    prev = gap + h
    a = 0.0
    for n in range(int(20.0 / x) + 20):
        if integrator == INTEGRATOR_VV:
            vh = v + 0.5 * h * a
            gap += h * vh
            ve = vh + 0.5 * h * a
        else:
            ve = (gap - prev) / h
        a = normal_force(-gap, ve, 1.0, c, h, limit) if gap < 0.0 else 0.0
        if integrator == INTEGRATOR_VV:
            v = vh + 0.5 * h * a
        else:
            nxt = 2.0 * gap - prev + h * h * a
            prev = gap
            gap = nxt
            v = (gap - prev) / h
        if n > 2 and gap > 0.0 and v > 0.0 and a == 0.0:
            return v
    return v


def _mean_restitution(zeta_d, x, integrator, limit):
    return sum(impact_1d(zeta_d, x, (p + 0.5) / LAW_PHASES, integrator, limit) for p in range(LAW_PHASES)) / LAW_PHASES


def discrete_damping_law(e, integrator=INTEGRATOR_VV, limit=False):
    """Coefficients (zeta, z1, z2, z3, z4) of zeta_d(x) (module docstring) for restitution e.

    At each node x of LAW_NODES the damping ratio is solved (secant) so that the one-dimensional impact
    (:func:`impact_1d`) returns, averaged over LAW_PHASES contact starts in a step, the continuous
    restitution: e, or with clipping :func:`clipped_restitution` (e). A quartic through x = 0 (where
    zeta_d = zeta) is fitted by least squares. Takes a few milliseconds.
    """
    z0 = zeta_from_restitution(e)
    target = clipped_restitution(e)[0] if limit else e
    # An elastic contact (e = 1, zeta = 0) is solved too: sampled, it returns 0.9997 on average at t_c/10,
    # which an elastic scene accumulates over its contacts as a steady loss of energy. Its correction is a
    # damping ratio of order -1e-4, so its search range is absolute.
    lo, hi = (0.2 * z0, 5.0 * z0) if z0 > 0.0 else (-ELASTIC_ZETA_RANGE, ELASTIC_ZETA_RANGE)
    xs, dz = [], []
    for x in LAW_NODES:
        za, zb = z0, (z0 * 0.97 if z0 > 0.0 else -0.01 * ELASTIC_ZETA_RANGE)
        fa = _mean_restitution(za, x, integrator, limit) - target
        fb = _mean_restitution(zb, x, integrator, limit) - target
        for _ in range(30):
            if fb == fa or abs(fb) < 1e-13:
                break
            za, zb, fa = zb, zb - fb * (zb - za) / (fb - fa), fb
            zb = min(max(zb, lo), hi)
            fb = _mean_restitution(zb, x, integrator, limit) - target
        xs.append(x)
        dz.append((zb - z0) / x)
    # (zeta_d - zeta) / x = z1 + z2 x + z3 x^2 + z4 x^3, least squares
    X = np.vander(np.asarray(xs), 4, increasing=True)
    coef = np.linalg.lstsq(X, np.asarray(dz), rcond=None)[0]
    return (z0, float(coef[0]), float(coef[1]), float(coef[2]), float(coef[3]))
