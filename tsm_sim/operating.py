"""What an operating point demands of the contact model: the fastest impact and the stiffness it needs.

A soft-sphere contact of stiffness k overlaps delta = v_n sqrt(m* / k) f(zeta) at an impact speed v_n
(f = exp(-zeta arccos(zeta) / sqrt(1 - zeta^2)), the damped peak; docs/model.md section 5). The fault
detector stops a run whose overlap passes half a radius (tsm_sim.simulator.FAULT_OVERLAP_RATIO), so the
stiffness must grow with the speeds the machine gives its particles. The fastest normal impact of an
operating point is bounded by

    v_impact = v_fall + 2 v_wall + omega_axis R_max

* v_fall = sqrt(2 g (drop height + nozzle gap + H)): a fed particle reaching the top deck (batch: a fall
  through one level, sqrt(2 g H));
* v_wall: the fastest vessel point's velocity from the vessel's translation and from its rotation about
  horizontal axes (the tilt's precession), over a revolution (Eq. 6-7 through
  tsm_sim.kinematics.frame_at); a particle that moved with a wall half a period ago meets it moving the
  other way, hence twice;
* omega_axis R_max: the turn about the vessel's own axis (spinning: the shaft speed) throws particles
  outwards; sliding out from the centre they reach about omega R at the wall.

The contacts are then stiffened to keep the overlap at v_impact below OVERLAP_TARGET of the largest radius
(the largest particle overlaps most relative to its radius, delta / r ~ sqrt(r)):
k >= m* (v_impact f / (OVERLAP_TARGET r_max))^2, with m* = m(r_max) for a wall and m(r_max) / 2 for a pair.
The automatic step follows the stiffness (t_c / solver.dt_divisor). With the defaults this floor lies
below the default 1e5 N/m up to 250 rpm for the tumbling vessel; it rises for large eccentricities at
high speed and for the spinning vessel (docs/paper_comparison.md measures both).
"""

import math

import numpy as np

from .contact import zeta_from_restitution
from .kinematics import MOTIONS, Pose, frame_at

OVERLAP_TARGET = 0.3  # overlap / radius the stiffness floor allows at the estimated fastest impact
PHASES = 36  # phases of a revolution sampled for the wall speed
ANGLES = 8  # wall points per rim sampled


def _peak_factor(e):
    """Largest overlap of a damped linear contact over that of an undamped one at the same speed."""
    z = zeta_from_restitution(e)
    if z == 0.0:
        return 1.0
    return math.exp(-z * math.acos(z) / math.sqrt(1.0 - z * z))


def wall_speed(scene, z_top, r_max_vessel):
    """(fastest vessel point's speed from translation and tilting [m/s], largest turn rate about the
    vessel's own axis [rad/s]) over a revolution at the scene's speed, tilts, eccentricity and motion."""
    om = scene["machine.speed_rpm"] * 2.0 * math.pi / 60.0
    alpha, beta = math.radians(scene["machine.alpha_deg"]), math.radians(scene["machine.beta_deg"])
    r, A, rd, Ad, wl = np.empty(3), np.empty((3, 3)), np.empty(3), np.empty((3, 3)), np.empty(3)
    th = np.linspace(0.0, 2.0 * math.pi, ANGLES, endpoint=False)
    rim = np.array([[r_max_vessel * math.cos(a), r_max_vessel * math.sin(a), z] for z in (0.0, z_top) for a in th])
    v_wall = 0.0
    w_axis = 0.0
    for phi in np.linspace(0.0, 2.0 * math.pi, PHASES, endpoint=False):
        frame_at(
            Pose(phi, om, alpha, 0.0, beta, 0.0, scene["machine.eccentricity_m"], 0.0),
            scene["machine.plate_u_m"],
            scene["machine.plate_e_m"],
            MOTIONS[scene["machine.motion"]],
            r,
            A,
            rd,
            Ad,
            wl,
        )
        w_perp = np.array([wl[0], wl[1], 0.0])
        v = rd + np.cross(w_perp, rim) @ A  # r_dot + A^T (w_perp x q), row-wise
        v_wall = max(v_wall, float(np.sqrt((v * v).sum(axis=1)).max()))
        w_axis = max(w_axis, abs(float(wl[2])))
    return v_wall, w_axis


def impact_speed(scene, z_top, r_max_vessel):
    """The bound v_impact [m/s] of the module docstring for the scene's operating point."""
    g = scene["solver.gravity"]
    if scene["feed.mode"] == "continuous":
        fall = math.sqrt(
            2.0 * g * (scene["feed.drop_height_m"] + scene["feed.nozzle_gap_m"] + scene["geometry.level_height_m"])
        )
    else:
        fall = math.sqrt(2.0 * g * scene["geometry.level_height_m"])
    v_wall, w_axis = wall_speed(scene, z_top, r_max_vessel)
    return fall + 2.0 * v_wall + w_axis * r_max_vessel


def stiffness_floor(scene, v_impact, r_max):
    """(particle, wall) stiffness [N/m] that keeps the overlap at v_impact below OVERLAP_TARGET r_max."""
    m = scene["particles.density"] * 4.0 / 3.0 * math.pi * r_max**3
    allowed = OVERLAP_TARGET * r_max
    kp = 0.5 * m * (v_impact * _peak_factor(scene["contact.particle.restitution"]) / allowed) ** 2
    kw = m * (v_impact * _peak_factor(scene["contact.wall.restitution"]) / allowed) ** 2
    return kp, kw
