"""Numerical faults: their detection after a kernel call, the last good state, and the report.

A run stops with the last good state restored when, after a kernel call, a particle has escaped the
vessel other than through an outlet (an event of the call), has left through an outlet from a position
it cannot have reached from inside the vessel in one step (it was outside: it is not counted), a
position or velocity is NaN or infinite, two particles have the same centre (the contact law has no
normal for them, so they would stay together unseen), an overlap exceeds FAULT_OVERLAP_RATIO of a
radius, or a particle is faster than :func:`speed_limit`. The
failed stretch is then replayed one step at a time from the last good state to name the first step and
particle showing the fault; :class:`SimulationFault` carries that description, advice, and the state.
"""

import math
from dataclasses import fields

import numpy as np

from .geometry import EV_CROSS, EV_EXIT, EV_LOST_NAN, LOST_REASONS

FAULT_OVERLAP_RATIO = 0.5  # an overlap beyond half a radius is a numerical fault, not a contact
FAULT_SPEED_FACTOR = 5.0  # a particle faster than this many times what gravity and the machine give

ADVICE = {
    "escape": "reduce solver.dt (or raise solver.dt_divisor) or raise contact.wall.stiffness",
    "nan": "reduce solver.dt (or raise solver.dt_divisor); check particles.initial for overlapping spheres",
    "overlap": "raise contact.*.stiffness, or reduce feed.rate / feed.drop_height_m, or reduce solver.dt",
    "speed": "reduce solver.dt (or raise solver.dt_divisor); check particles.initial for overlapping spheres",
    "coincident": "check particles.initial (two spheres may not share a centre) and reduce solver.dt",
}


class SimulationFault(RuntimeError):
    """A numerical fault the run cannot continue from.

    Attributes:
        info: dict with ``kind`` (escape, nan, coincident, overlap, speed), ``pid``, ``t`` [s], ``position`` [m],
            ``level`` (1-based) and ``advice`` (what to change).
        last_good: the Simulator's state before the failing stretch (:func:`last_good_state`), already
            restored into the Simulator, so nothing is lost.
    """

    def __init__(self, message, info, last_good):
        super().__init__(message)
        self.info = info
        self.last_good = last_good


def _fall_speed(sim):
    """Speed [m/s] of a free fall from the nozzle's drop height to the floor of the lowest level."""
    g = sim.geometry
    sc = sim.scene
    return math.sqrt(
        2.0
        * sc["solver.gravity"]
        * (
            g.z_top
            + sc["geometry.inlet_tube_height_m"]
            + sc["feed.nozzle_gap_m"]
            + sc["feed.drop_height_m"]
            + abs(float(g.z[0]))
        )
    )


def speed_limit(sim):
    """Fastest plausible particle speed [m/s] x FAULT_SPEED_FACTOR: free fall from the nozzle through
    the whole machine, plus the fastest wall (rotation at the largest radius, the eccentric orbit)."""
    g = sim.geometry
    sc = sim.scene
    fall = _fall_speed(sim)
    omega = abs(sim.motion.values(sim.t)["omega"])
    wall = omega * (
        float(np.max(g.radius)) + 2.0 * sc["machine.eccentricity_m"] + sc["machine.plate_u_m"] + sc["machine.plate_e_m"]
    )
    return FAULT_SPEED_FACTOR * (fall + wall + 1.0)


def save(sim):
    """The simulator's time and a copy of every particle array."""
    s = sim.state
    return dict(t=sim.t, arrays={f.name: getattr(s, f.name).copy(order="K") for f in fields(s)})


def restore(sim, good):
    """Put :func:`save`'s state back; the failed stretch's events (exits, crossings) never happened."""
    for name, arr in good["arrays"].items():
        setattr(sim.state, name, arr.copy(order="K"))
    sim.t = good["t"]
    sim.engine.events.n[0] = 0


def find(sim):
    """The first fault of the last kernel call as (kind, source, index, value), or None.

    source "event": index into the engine's event log (escape, NaN seen by the kernel);
    source "particle": row of the working arrays (NaN velocity, overlap, speed).
    """
    ev = sim.engine.events
    for k in range(int(ev.n[0])):
        kind = int(ev.kind[k])
        if kind not in (EV_EXIT, EV_CROSS):
            return ("nan" if kind == EV_LOST_NAN else "escape", "event", k, None)
        if kind == EV_EXIT and _exit_from_outside(sim, k):
            return ("escape", "event", k, None)
    s = sim.state
    v2 = np.einsum("ij,ij->i", s.vel, s.vel)
    # argmax gives the first NaN when there is one, else the first of the largest: v2[i] is finite only
    # when every speed is
    i = int(np.argmax(v2)) if len(v2) else 0
    if len(v2) and not math.isfinite(v2[i]):
        return ("nan", "particle", int(np.nonzero(~np.isfinite(v2))[0][0]), None)
    c = sim.engine.counters[0]
    if float(c["max_overlap"]) > FAULT_OVERLAP_RATIO:
        # coincident centres show as a full overlap (forces.pair_law); only then are the centres sorted
        pair = coincident(s)
        if pair is not None:
            return ("coincident", "particle", pair[0], pair[1])
        return ("overlap", "particle", int(c["max_overlap_at"]), float(c["max_overlap"]))
    # the machine's share of the limit is only evaluated for a speed above its gravity share, and that
    # only for a speed above the share's least value (a fall of no height)
    if len(v2) and v2[i] > FAULT_SPEED_FACTOR**2 and v2[i] > (FAULT_SPEED_FACTOR * (_fall_speed(sim) + 1.0)) ** 2:
        vmax = speed_limit(sim)
        if v2[i] > vmax * vmax:
            return ("speed", "particle", i, math.sqrt(v2[i]))
    return None


def _exit_from_outside(sim, k):
    """Whether exit event k lies farther outside the wall than a particle leaving from inside can be one
    step later: more than its radius plus a step at the speed limit beyond the wall of its level."""
    ev = sim.engine.events
    g = sim.geometry
    if g.shape != "cylinder":
        return False
    kk = min(max(int(ev.lev[k]), 0), g.levels - 1)
    rho = math.hypot(float(ev.pos[k, 0]), float(ev.pos[k, 1]))
    reach = float(g.radius[kk]) + float(sim.pid_radius[int(ev.pid[k])]) + speed_limit(sim) * sim.dt
    return not rho <= reach


def coincident(state):
    """Rows (i, j) of two particles in the machine with the same centre, or None (a sort of the centres)."""
    from .geometry import ST_LEFT

    act = np.nonzero(state.st < ST_LEFT)[0]
    if len(act) < 2:
        return None
    p = state.pos[act]
    order = np.lexsort((p[:, 2], p[:, 1], p[:, 0]))
    sp = p[order]
    same = np.nonzero(np.all(sp[1:] == sp[:-1], axis=1))[0]
    if not len(same):
        return None
    return int(act[order[same[0]]]), int(act[order[same[0] + 1]])


def describe(sim, f):
    """(kind, pid, t [s], level, position [m], frame, detail) of a fault found after a kernel call."""
    kind, source, k, val = f
    ev = sim.engine.events
    if source == "event":
        if int(ev.kind[k]) == EV_EXIT:
            rho = math.hypot(float(ev.pos[k, 0]), float(ev.pos[k, 1]))
            why = (
                f"left through an outlet at {rho:.4g} m from the axis, beyond the wall of level "
                f"{int(ev.lev[k]) + 1}: it was outside the vessel and is not counted"
            )
        else:
            why = LOST_REASONS.get(int(ev.kind[k]), "escaped")
        return (kind, int(ev.pid[k]), float(ev.t[k]), int(ev.lev[k]) + 1, ev.pos[k].tolist(), "vessel frame", why)
    s = sim.state
    i = min(k, len(s) - 1)
    other = int(s.pid[val]) if kind == "coincident" and val is not None and val < len(s) else -1
    detail = {
        "nan": "has a NaN/inf velocity",
        "coincident": f"has the same centre as particle {other}",
        "overlap": f"overlaps by {val or 0:.0%} of its radius (limit {FAULT_OVERLAP_RATIO:.0%})",
        "speed": f"moves at {val or 0:.3g} m/s, above the {speed_limit(sim):.3g} m/s that gravity "
        f"and the machine can give",
    }[kind]
    return kind, int(s.pid[i]), sim.t, int(s.lev[i]) + 1, s.pos[i].tolist(), "inertial frame", detail


def locate(sim, fault, done):
    """Replay the failed stretch one step at a time from the restored state, to the first step showing a
    fault; returns its description (:func:`describe`). The state is restored after."""
    good = save(sim)
    try:
        for _ in range(max(done, 1)):
            sim._run_kernel(1)
            sim.t += sim.dt
            f = find(sim)
            if f is not None:
                return describe(sim, f)
        return describe(sim, fault)
    finally:
        restore(sim, good)


def last_good_state(sim):
    """The current state (after a fault: the restored last good state) as arrays by particle."""
    s = sim.state
    return dict(
        t=sim.t,
        pid=s.pid.copy(),
        position=s.pos.copy(),
        velocity=s.vel.copy(),
        angular_velocity=s.omg.copy(),
        radius=s.rad.copy(),
        level=s.lev + 1,
        target_level=s.cls.copy(),
        state=s.st.copy(),
        fed=sim.fed,
        left=sim.counter.left,
    )


def raise_fault(sim, fault, done, good):
    """Describe the fault (located to its step when the call was longer than one step) and raise it."""
    kind, pid, t, lev, where, frame, detail = locate(sim, fault, done)
    sim.engine.events.n[0] = 0
    info = dict(
        kind=kind,
        pid=pid,
        t=t,
        position=[float(v) for v in where],
        frame=frame,
        level=lev,
        radius=float(sim.pid_radius[pid]),
        detail=detail,
        advice=ADVICE[kind],
        t_last_good=float(good["t"]),
    )
    msg = (
        f"numerical fault at t = {t:.5f} s: particle {pid} (r = {info['radius'] * 1e3:g} mm, level {lev}) "
        f"{detail}, at {np.round(where, 4).tolist()} m ({frame}); {ADVICE[kind]}. The run stopped at the "
        f"last good state, t = {good['t']:.5f} s"
    )
    sim.faults.append(info)
    raise SimulationFault(msg, info, last_good_state(sim))
