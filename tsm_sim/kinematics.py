"""Kinematics of the tumbler screening machine vessel (paper Eq. 6-12; docs/model.md section 2).

Reference: Alkhaldi & Eberhard, "Particle screening phenomena in an oblique
multi-level tumbling reservoir: a numerical study using discrete element
simulation", Granular Matter 9:415-429 (2007), Eq. 6-12.

Frames
------
* ``K_g`` {O; x, y, z}: inertial frame, z up.
* ``K_l`` {O'; x', y', z'}: vessel frame, origin at the base of the auxiliary
  shaft on the inclined plate, moving with the vessel.

Quantities (all SI: m, rad, s)
------------------------------
* ``r`` (3,): translation O -> O' expressed in K_g (Eq. 6).
* ``A`` (3, 3): rotation K_g -> K_l, i.e. ``q_l = A (q_g - r)``. Eq. 7 as written is
  ``A_Eq7 = T(alpha, beta) P(phi)`` with P(phi) the rotation about z by phi: the vessel turns about its
  own axis with the shaft (``machine.motion = spinning``). A tumbler's body does not: its axis precesses
  with the shaft while its centre orbits on the eccentricity, ``A = P(phi)^T A_Eq7``
  (``machine.motion = tumbling``; docs/model.md section 2b). Both share r and the axis ``A^T z``.
* Particle position/velocity in the vessel frame (Eq. 8-10)::

      q_l = A (q_g - r)
      v_l = A (v_g - r_dot) + A_dot (q_g - r)

  ``v_l`` is the particle velocity relative to the vessel, in K_l components.
* ``r_dot``, ``A_dot``: time derivatives (Eq. 11-12). The paper writes
  ``phi = omega t``; here the phase is integrated from the speed
  (:func:`phase_at`), and alpha, beta, eps may be ramped linearly in time
  (live tuning), so the *total* derivatives are used::

      r_dot = omega dr/dphi + alpha_dot dr/dalpha + beta_dot dr/dbeta
              + eps_dot dr/deps
      A_dot = omega dA/dphi + alpha_dot dA/dalpha + beta_dot dA/dbeta

  (A does not depend on eps.) :func:`frame_at` is the one place that evaluates them.
* Angular velocity of the vessel in K_l components: with the skew matrix
  ``S = -A_dot A^T`` (so that ``A_dot = -S A``),
  ``omega_l = (S[2,1], S[0,2], S[1,0])``; a vessel-fixed point ``q_l`` has
  the inertial velocity ``r_dot + A^T (omega_l x q_l)``. Tumbling at constant
  tilt, ``omega = omega_shaft (z - A^T z)``: about its own axis the body turns
  only by ``-omega_shaft (1 - cos tilt)``, the precession's share.

Numba kernels (``@njit(cache=True)``) contain no physical constants; unit
conversions (deg -> rad, rpm -> rad/s) happen only in the Python class
:class:`MachineMotion`.
"""

import math
from typing import NamedTuple

import numpy as np
from numba import njit

__all__ = [
    "frame_at",
    "MOTIONS",
    "ramp",
    "machine_at",
    "to_vessel",
    "vessel_point_velocity",
    "MachineMotion",
    "Motion",
    "Ramp",
]


# ---------------------------------------------------------------------------
# The machine state the kernels take
# ---------------------------------------------------------------------------
class Ramp(NamedTuple):
    """A linear ramp from v0 at t0 to v1 at t0 + T (T = 0: a step at t0); units of the quantity, [s]."""

    v0: float
    v1: float
    t0: float
    T: float


class Pose(NamedTuple):
    """The kinematic values at one time and their rates: phi [rad] and om = dphi/dt [rad/s]; alpha, beta
    [rad] and ad, bd [rad/s]; eps [m] and epsd [m/s]."""

    phi: float
    om: float
    alpha: float
    ad: float
    beta: float
    bd: float
    eps: float
    epsd: float


class Motion(NamedTuple):
    """The vessel's motion as machine_at evaluates it (SI units).

    The speed ramps linearly from omega0 at t0 to omega1 at t0 + omega_ramp, the phase is its exact
    integral from phi0 at t0 (:func:`phase_at`); alpha, beta [rad] and eps [m] follow their ramps; u, e:
    plate dimensions [m]; spin: the vessel's own turn about its axis per turn of the shaft, 1 for
    spinning (Eq. 7 as written) and 0 for tumbling (:data:`MOTIONS`), a factor of the phase, not a switch.
    """

    phi0: float
    omega0: float
    omega1: float
    t0: float
    omega_ramp: float
    u: float
    e: float
    spin: float
    alpha: Ramp
    beta: Ramp
    eps: Ramp


# ---------------------------------------------------------------------------
# Eq. 6-7 and their time derivatives: the one evaluation of the vessel frame
# ---------------------------------------------------------------------------
@njit(cache=True)
def frame_at(pose, u, e, spin, r, A, r_dot, A_dot, omega_l):
    """The vessel frame from the kinematic values and their rates (Eq. 6-7, 11-12, docs/model.md 2).

    r is Eq. 6. The rotation is ``A = P((1 - spin) phi)^T A_Eq7``, with A_Eq7 = T(alpha, beta) P(phi)
    (Eq. 7 as written) and P(x) the rotation about z by x: ``spin = 1`` is Eq. 7 itself (the vessel
    turns about its own axis with the shaft), ``spin = 0`` the tumbling form
    ``P(phi)^T T(alpha, beta) P(phi)`` (the axis precesses, the body does not turn about it). The
    derivatives are total: ``r_dot = om dr/dphi + ad dr/dalpha + bd dr/dbeta + epsd dr/deps``, and
    likewise A_dot, so a partial derivative is the call with that one rate set to 1 and the rest 0.
    Every caller (the kernels, the inlet check, the pose, the tests) evaluates the frame here.
    Allocation-free.

    Args:
        pose: the Pose: phase phi [rad] and its rate om, the shaft speed [rad/s]; plate tilts alpha, beta
            [rad] and their rates ad, bd [rad/s]; shaft eccentricity eps [m] and its rate epsd [m/s].
        u, e: plate dimensions [m].
        spin: the vessel's own turn per shaft turn (1: Eq. 7 as written, 0: tumbling) [-].
        r: out (3,), translation O -> O' in K_g [m].
        A: out (3, 3), rotation K_g -> K_l [-].
        r_dot: out (3,), dr/dt [m/s].
        A_dot: out (3, 3), dA/dt [1/s].
        omega_l: out (3,), vessel angular velocity in K_l components [rad/s], from
            ``S = -A_dot A^T``: ``(S[2,1], S[0,2], S[1,0])``.
    """
    phi, om, alpha, ad, beta, bd, eps, epsd = pose
    c = math.cos(phi)
    s = math.sin(phi)
    ca = math.cos(alpha)
    sa = math.sin(alpha)
    cb = math.cos(beta)
    sb = math.sin(beta)

    # --- r (Eq. 6): r_x = u c (1 - cb) + s G, r_y = u s (1 - cb) - c G, G = e - eps - e ca + u sa sb
    g = e - eps - e * ca + u * sa * sb
    omc = 1.0 - cb
    r[0] = u * c * omc + s * g
    r[1] = u * s * omc - c * g
    r[2] = u * sb * ca + e * sa
    g_dot = ad * (e * sa + u * ca * sb) + bd * (u * sa * cb) - epsd
    omc_dot = bd * sb
    r_dot[0] = om * (-u * s * omc + c * g) + u * c * omc_dot + s * g_dot
    r_dot[1] = om * (u * c * omc + s * g) + u * s * omc_dot - c * g_dot
    r_dot[2] = ad * (-u * sb * sa + e * ca) + bd * (u * cb * ca)

    # --- A_Eq7 (Eq. 7) and its total derivative (Eq. 12 with the tilt rates)
    a00 = c * cb - s * sa * sb
    a01 = s * cb + c * sa * sb
    a02 = -ca * sb
    a10 = -s * ca
    a11 = c * ca
    a12 = sa
    a20 = c * sb + s * sa * cb
    a21 = s * sb - c * sa * cb
    a22 = ca * cb
    d00 = -om * a01 + ad * (-s * ca * sb) + bd * (-c * sb - s * sa * cb)
    d01 = om * a00 + ad * (c * ca * sb) + bd * (-s * sb + c * sa * cb)
    d02 = ad * (sa * sb) + bd * (-ca * cb)
    d10 = -om * a11 + ad * (s * sa)
    d11 = om * a10 + ad * (-c * sa)
    d12 = ad * ca
    d20 = -om * a21 + ad * (s * ca * cb) + bd * a00
    d21 = om * a20 + ad * (-c * ca * cb) + bd * a01
    d22 = ad * (-sa * cb) + bd * (-ca * sb)

    # --- A = Q^T A_Eq7 with Q = P(x), x = (1 - spin) phi: rows 0 and 1 turned back by x, row 2 kept
    x = (1.0 - spin) * phi
    xd = (1.0 - spin) * om
    cq = math.cos(x)
    sq = math.sin(x)
    A[0, 0] = cq * a00 - sq * a10
    A[0, 1] = cq * a01 - sq * a11
    A[0, 2] = cq * a02 - sq * a12
    A[1, 0] = sq * a00 + cq * a10
    A[1, 1] = sq * a01 + cq * a11
    A[1, 2] = sq * a02 + cq * a12
    A[2, 0] = a20
    A[2, 1] = a21
    A[2, 2] = a22
    # d(Q^T)/dt = xd [[-sq, -cq, 0], [cq, -sq, 0], [0, 0, 0]]
    A_dot[0, 0] = cq * d00 - sq * d10 - xd * (sq * a00 + cq * a10)
    A_dot[0, 1] = cq * d01 - sq * d11 - xd * (sq * a01 + cq * a11)
    A_dot[0, 2] = cq * d02 - sq * d12 - xd * (sq * a02 + cq * a12)
    A_dot[1, 0] = sq * d00 + cq * d10 + xd * (cq * a00 - sq * a10)
    A_dot[1, 1] = sq * d01 + cq * d11 + xd * (cq * a01 - sq * a11)
    A_dot[1, 2] = sq * d02 + cq * d12 + xd * (cq * a02 - sq * a12)
    A_dot[2, 0] = d20
    A_dot[2, 1] = d21
    A_dot[2, 2] = d22

    # --- omega_l from S = -A_dot A^T
    omega_l[0] = -(A_dot[2, 0] * A[1, 0] + A_dot[2, 1] * A[1, 1] + A_dot[2, 2] * A[1, 2])  # S[2,1]
    omega_l[1] = -(A_dot[0, 0] * A[2, 0] + A_dot[0, 1] * A[2, 1] + A_dot[0, 2] * A[2, 2])  # S[0,2]
    omega_l[2] = -(A_dot[1, 0] * A[0, 0] + A_dot[1, 1] * A[0, 1] + A_dot[1, 2] * A[0, 2])  # S[1,0]


# ---------------------------------------------------------------------------
# Ramps
# ---------------------------------------------------------------------------
@njit(cache=True)
def ramp(t, v0, v1, t0, T):
    """Linear ramp from ``v0`` at ``t0`` to ``v1`` at ``t0 + T``.

    Before ``t0`` the value is ``v0``, after ``t0 + T`` it is ``v1``, both with
    zero rate. ``T <= 0`` means a step: ``v1`` (rate 0) for ``t >= t0``,
    ``v0`` (rate 0) before.

    Args:
        t: time [s].
        v0: start value [any unit U].
        v1: end value [U].
        t0: ramp start time [s].
        T: ramp duration [s].

    Returns:
        (value [U], rate [U/s]).
    """
    if T <= 0.0:
        if t >= t0:
            return v1, 0.0
        return v0, 0.0
    if t <= t0:
        return v0, 0.0
    if t >= t0 + T:
        return v1, 0.0
    rate = (v1 - v0) / T
    return v0 + rate * (t - t0), rate


# ---------------------------------------------------------------------------
# Frame at time t from the packed machine state
# ---------------------------------------------------------------------------
@njit(cache=True, inline="always")
def phase_at(t, phi0, om0, om1, t0, T):
    """Phase and speed of a linear speed ramp from ``om0`` at ``t0`` to ``om1`` at ``t0 + T``.

    The phase is the exact integral of the speed, so it is continuous and smooth through the ramp.
    ``T <= 0`` is a step to ``om1`` at ``t0``; before ``t0`` the speed is ``om0``.

    Args:
        t: time [s]; phi0: phase at t0 [rad]; om0, om1: speeds [rad/s]; t0: start [s]; T: duration [s].
    Returns:
        (phi [rad], omega [rad/s]).
    """
    dt = t - t0
    if dt <= 0.0:
        return phi0 + om0 * dt, om0
    if T <= 0.0:
        return phi0 + om1 * dt, om1
    if dt < T:
        return phi0 + om0 * dt + 0.5 * (om1 - om0) * dt * dt / T, om0 + (om1 - om0) * dt / T
    return phi0 + 0.5 * (om0 + om1) * T + om1 * (dt - T), om1


@njit(cache=True)
def machine_at(m, t, r, A, r_dot, A_dot, omega_l):
    """Evaluate the vessel frame at simulated time ``t`` from the Motion ``m``.

    Phase and speed come from :func:`phase_at` (a speed ramp integrated exactly), alpha, beta and eps from
    their ramps with their rates; :func:`frame_at` then gives Eq. 6-7 and the total derivatives for the
    motion's spin. Allocation-free.

    Args:
        m: the Motion; t: simulated time [s]; r, A, r_dot, A_dot, omega_l: out, as :func:`frame_at`.
    """
    phi, om = phase_at(t, m.phi0, m.omega0, m.omega1, m.t0, m.omega_ramp)
    alpha, ad = ramp(t, m.alpha.v0, m.alpha.v1, m.alpha.t0, m.alpha.T)
    beta, bd = ramp(t, m.beta.v0, m.beta.v1, m.beta.t0, m.beta.T)
    eps, epsd = ramp(t, m.eps.v0, m.eps.v1, m.eps.t0, m.eps.T)
    frame_at(Pose(phi, om, alpha, ad, beta, bd, eps, epsd), m.u, m.e, m.spin, r, A, r_dot, A_dot, omega_l)


# ---------------------------------------------------------------------------
# Helpers for tests and Python callers
# ---------------------------------------------------------------------------
@njit(cache=True)
def to_vessel(q_g, v_g, r, A, r_dot, A_dot):
    """Transform a particle state from K_g to the vessel frame K_l (Eq. 8-10).

    Args:
        q_g: (3,) particle position in K_g [m].
        v_g: (3,) particle velocity in K_g [m/s].
        r: (3,) translation O -> O' in K_g [m].
        A: (3, 3) rotation K_g -> K_l [-].
        r_dot: (3,) time derivative of r [m/s].
        A_dot: (3, 3) time derivative of A [1/s].

    Returns:
        (q_l, v_l): new (3,) arrays; ``q_l = A (q_g - r)`` [m] and
        ``v_l = A (v_g - r_dot) + A_dot (q_g - r)`` [m/s], the velocity
        relative to the vessel in K_l components.
    """
    q_l = np.empty(3)
    v_l = np.empty(3)
    d0 = q_g[0] - r[0]
    d1 = q_g[1] - r[1]
    d2 = q_g[2] - r[2]
    w0 = v_g[0] - r_dot[0]
    w1 = v_g[1] - r_dot[1]
    w2 = v_g[2] - r_dot[2]
    for i in range(3):
        q_l[i] = A[i, 0] * d0 + A[i, 1] * d1 + A[i, 2] * d2
        v_l[i] = A[i, 0] * w0 + A[i, 1] * w1 + A[i, 2] * w2 + A_dot[i, 0] * d0 + A_dot[i, 1] * d1 + A_dot[i, 2] * d2
    return q_l, v_l


@njit(cache=True)
def vessel_point_velocity(q_l, r_dot, A, omega_l):
    """Inertial velocity of a vessel-fixed point.

    Args:
        q_l: (3,) point position in K_l [m].
        r_dot: (3,) time derivative of r [m/s].
        A: (3, 3) rotation K_g -> K_l [-].
        omega_l: (3,) vessel angular velocity in K_l components [rad/s].

    Returns:
        (3,) new array, ``r_dot + A^T (omega_l x q_l)`` in K_g [m/s].
    """
    w0 = omega_l[1] * q_l[2] - omega_l[2] * q_l[1]
    w1 = omega_l[2] * q_l[0] - omega_l[0] * q_l[2]
    w2 = omega_l[0] * q_l[1] - omega_l[1] * q_l[0]
    v = np.empty(3)
    for i in range(3):
        v[i] = r_dot[i] + A[0, i] * w0 + A[1, i] * w1 + A[2, i] * w2
    return v


def _rotation_to_quaternion(R):
    """Unit quaternion (x, y, z, w) of a proper rotation matrix R (Shepperd)."""
    R = np.asarray(R, dtype=np.float64)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0.0:
        S = math.sqrt(tr + 1.0) * 2.0
        w = 0.25 * S
        x = (R[2, 1] - R[1, 2]) / S
        y = (R[0, 2] - R[2, 0]) / S
        z = (R[1, 0] - R[0, 1]) / S
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        S = math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2.0
        w = (R[2, 1] - R[1, 2]) / S
        x = 0.25 * S
        y = (R[0, 1] + R[1, 0]) / S
        z = (R[0, 2] + R[2, 0]) / S
    elif R[1, 1] > R[2, 2]:
        S = math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2.0
        w = (R[0, 2] - R[2, 0]) / S
        x = (R[0, 1] + R[1, 0]) / S
        y = 0.25 * S
        z = (R[1, 2] + R[2, 1]) / S
    else:
        S = math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2.0
        w = (R[1, 0] - R[0, 1]) / S
        x = (R[0, 2] + R[2, 0]) / S
        y = (R[1, 2] + R[2, 1]) / S
        z = 0.25 * S
    q = np.array([x, y, z, w])
    q /= np.linalg.norm(q)
    if q[3] < 0.0:
        q = -q
    return q


# ---------------------------------------------------------------------------
# Live machine settings
# ---------------------------------------------------------------------------
_RPM_TO_RAD_S = 2.0 * math.pi / 60.0
#: ``machine.motion`` -> the vessel's own turn per shaft turn (Motion.spin): Eq. 7 as written turns the
#: body with the shaft, a tumbler's body does not turn (docs/model.md section 2b)
MOTIONS = {"tumbling": 0.0, "spinning": 1.0}


class MachineMotion:
    """Live kinematic settings of the tumbler screening machine.

    Holds the rotation speed (phase integrated from the speed, so a speed
    change never makes the vessel jump) and linear ramps of alpha, beta and
    eps (a target change is applied over ``ramp_time_s``, starting from the
    current ramped value). :meth:`packed` exports the state for the numba
    kernels (:func:`machine_at`).

    Args:
        speed_rpm: rotation speed [rpm].
        alpha_deg: inclination alpha [deg].
        beta_deg: inclination beta [deg].
        eccentricity_m: shaft eccentricity eps [m].
        u_m: plate dimension u [m].
        e_m: plate dimension e [m].
        ramp_time_s: duration of alpha/beta/eps ramps [s] (0 = step).
        phase0_rad: phase at t = 0 [rad].
        speed_ramp_time_s: duration of speed changes [s] (0 = step).
        motion: ``tumbling`` (the body does not turn about its own axis) or ``spinning`` (Eq. 7 as
            written, the body turns with the shaft); see :data:`MOTIONS`.
    """

    def __init__(
        self,
        speed_rpm,
        alpha_deg,
        beta_deg,
        eccentricity_m,
        u_m,
        e_m,
        ramp_time_s,
        phase0_rad=0.0,
        speed_ramp_time_s=0.0,
        motion="tumbling",
    ):
        if motion not in MOTIONS:
            raise ValueError(f"motion = {motion!r} is not allowed: choose one of {', '.join(MOTIONS)}")
        self.motion = motion
        self._speed_ramp = 0.0
        self.set_speed_ramp_time_s(speed_ramp_time_s)
        self._ramp_time = 0.0
        self.set_ramp_time_s(ramp_time_s)
        om = self._finite(speed_rpm, "speed_rpm") * _RPM_TO_RAD_S
        a = math.radians(self._finite(alpha_deg, "alpha_deg"))
        b = math.radians(self._finite(beta_deg, "beta_deg"))
        ep = self._finite(eccentricity_m, "eccentricity_m")
        self._m = Motion(
            self._finite(phase0_rad, "phase0_rad"),
            om,
            om,
            0.0,
            0.0,
            self._finite(u_m, "u_m"),
            self._finite(e_m, "e_m"),
            MOTIONS[motion],
            Ramp(a, a, 0.0, 0.0),
            Ramp(b, b, 0.0, 0.0),
            Ramp(ep, ep, 0.0, 0.0),
        )

    # -- helpers --------------------------------------------------------
    @staticmethod
    def _finite(x, name):
        x = float(x)
        if not math.isfinite(x):
            raise ValueError(f"{name} must be finite, got {x!r}")
        return x

    def _ramp_value(self, name, t):
        q = getattr(self._m, name)
        return ramp(float(t), q.v0, q.v1, q.t0, q.T)

    def _start_ramp(self, name, target, t):
        t = self._finite(t, "t")
        current, _ = self._ramp_value(name, t)
        self._m = self._m._replace(**{name: Ramp(float(current), float(target), t, self._ramp_time)})

    # -- setters --------------------------------------------------------
    def set_speed_rpm(self, rpm, t):
        """Change the speed at time ``t`` [s] from its current value, linearly over the speed ramp time
        (0: at once); the phase stays continuous (it is the speed's integral)."""
        rpm = self._finite(rpm, "rpm")
        t = self._finite(t, "t")
        phi, om = self._spin(t)
        self._m = self._m._replace(phi0=phi, t0=t, omega0=om, omega1=rpm * _RPM_TO_RAD_S, omega_ramp=self._speed_ramp)

    def set_speed_ramp_time_s(self, T):
        """Set the duration [s] of speed changes started from now on (0 = a step in speed)."""
        T = self._finite(T, "speed_ramp_time_s")
        if T < 0.0:
            raise ValueError(f"speed_ramp_time_s must be >= 0, got {T!r}")
        self._speed_ramp = T

    def _spin(self, t):
        m = self._m
        phi, om = phase_at(float(t), m.phi0, m.omega0, m.omega1, m.t0, m.omega_ramp)
        return float(phi), float(om)

    def set_alpha_deg(self, value, t):
        """Ramp alpha to ``value`` [deg] starting at time ``t`` [s] from its current value."""
        self._start_ramp("alpha", math.radians(self._finite(value, "alpha_deg")), t)

    def set_beta_deg(self, value, t):
        """Ramp beta to ``value`` [deg] starting at time ``t`` [s] from its current value."""
        self._start_ramp("beta", math.radians(self._finite(value, "beta_deg")), t)

    def set_eccentricity_m(self, value, t):
        """Ramp eps to ``value`` [m] starting at time ``t`` [s] from its current value."""
        self._start_ramp("eps", self._finite(value, "eccentricity_m"), t)

    def set_ramp_time_s(self, T):
        """Set the duration [s] of ramps started from now on (running ramps are unchanged)."""
        T = self._finite(T, "ramp_time_s")
        if T < 0.0:
            raise ValueError(f"ramp_time_s must be >= 0, got {T!r}")
        self._ramp_time = T

    # -- queries --------------------------------------------------------
    def ramps_end(self):
        """Time [s] at which every speed, tilt and eccentricity ramp started so far has ended."""
        m = self._m
        return float(max(m.t0 + m.omega_ramp, *(q.t0 + q.T for q in (m.alpha, m.beta, m.eps))))

    def phase(self, t):
        """Rotation phase phi(t) [rad] (not wrapped)."""
        return self._spin(t)[0]

    def values(self, t):
        """Kinematic values at time ``t`` [s].

        Returns:
            dict with ``phi`` [rad], ``omega`` [rad/s], ``alpha``, ``beta``
            [rad], ``eps`` [m] and ``alpha_rate``, ``beta_rate`` [rad/s],
            ``eps_rate`` [m/s].
        """
        a, ad = self._ramp_value("alpha", t)
        b, bd = self._ramp_value("beta", t)
        ep, epd = self._ramp_value("eps", t)
        return {
            "phi": self.phase(t),
            "omega": self._spin(t)[1],
            "alpha": float(a),
            "alpha_rate": float(ad),
            "beta": float(b),
            "beta_rate": float(bd),
            "eps": float(ep),
            "eps_rate": float(epd),
        }

    def frame(self, t):
        """Frame at time ``t`` [s] via :func:`machine_at`.

        Returns:
            (r [m], A [-], r_dot [m/s], A_dot [1/s], omega_l [rad/s]) as new
            numpy arrays.
        """
        r, A, r_dot, A_dot, omega_l = (np.empty(3), np.empty((3, 3)), np.empty(3), np.empty((3, 3)), np.empty(3))
        machine_at(self._m, float(t), r, A, r_dot, A_dot, omega_l)
        return r, A, r_dot, A_dot, omega_l

    def packed(self):
        """The Motion for the kernels (immutable: a later change makes a new one)."""
        return self._m

    def pose(self, t):
        """Vessel pose in K_g at time ``t`` [s].

        Returns:
            (position (3,) of O' in K_g = r [m], quaternion (x, y, z, w) of
            the rotation ``R = A^T`` mapping K_l components to K_g components).
        """
        r, A, _, _, _ = self.frame(t)
        return r, _rotation_to_quaternion(A.T)

    # -- current targets -------------------------------------------------
    @property
    def speed_rpm(self):
        """Target speed [rpm] (reached at the end of a speed ramp)."""
        return float(self._m.omega1) / _RPM_TO_RAD_S

    @property
    def alpha_deg(self):
        """Target alpha [deg]."""
        return math.degrees(self._m.alpha.v1)

    @property
    def beta_deg(self):
        """Target beta [deg]."""
        return math.degrees(self._m.beta.v1)

    @property
    def eccentricity_m(self):
        """Target eccentricity eps [m]."""
        return float(self._m.eps.v1)

    @property
    def ramp_time_s(self):
        """Duration [s] of ramps started from now on."""
        return self._ramp_time

    @property
    def u_m(self):
        """Plate dimension u [m]."""
        return float(self._m.u)

    @property
    def e_m(self):
        """Plate dimension e [m]."""
        return float(self._m.e)
