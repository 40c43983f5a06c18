"""Contact laws (paper Eq. 2-5 and 17-21): small pure functions of overlap and velocity.

Normal force (Eq. 4-5): F_n = k delta + c d(delta)/dt along the unit normal n that points from the
other body (particle j or the wall) to particle i. The damping coefficient comes from a coefficient of
restitution e per pair: zeta = -ln(e) / sqrt(pi^2 + ln(e)^2), c = 2 zeta sqrt(k m*).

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
def normal_force(delta, v_n, k, c, limit):
    """Signed normal force magnitude (positive = repulsive) [N].

    Args:
        delta: overlap [m] (> 0 in contact).
        v_n: normal relative velocity of i with respect to j along n [m/s]; d(delta)/dt = -v_n.
        k: stiffness [N/m]; c: damping coefficient [N s/m].
        limit: True clips the force at zero (no attraction).
    """
    f = k * delta - c * v_n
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
