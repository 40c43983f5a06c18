"""The Simulator: a scene's machine, particles, feed and counters, advanced by the engine.

Data flow: Scene (validated) -> Simulator (state arrays, the kernels' bundles) -> reports and snapshots.
The Python loop only schedules: it has the engine (tsm_sim.engine) run the compiled time loop for as many
steps as fit before the next feed time, report time or snapshot, then inserts due particles, drains the
events (deck crossings, exits, lost particles), drops particles that have left, checks for numerical
faults (tsm_sim.faults) after every call and the particle invariant at every report. Live changes
(``set_param``) go through the same Scene validation as the scene file and act through :data:`LIVE`.
"""

import math
import time

import numpy as np

from .bundles import POSITION_VERLET, SHAPE_BOX, SHAPE_CYLINDER, VELOCITY_VERLET, Contact, Nozzle, Solver, Vessel
from .contact import contact_time, discrete_damping_law
from .counting import COUNTING, Counter, check_invariant, level_content
from .engine import Engine
from . import compiling, faults
from .faults import ADVICE, FAULT_OVERLAP_RATIO, FAULT_SPEED_FACTOR, SimulationFault
from .feed import ContinuousFeeder, FeedError, batch_positions, beverloo_rate, package_radii
from .geometry import EV_CROSS, EV_EXIT, LOST_REASONS, ST_FALLING, ST_LEFT, Geometry
from .kinematics import MOTIONS, MachineMotion, Pose, frame_at
from .operating import impact_speed, stiffness_floor
from .scene import Scene, SceneError
from .state import ParticleState

__all__ = [
    "Simulator",
    "SimulationFault",
    "ADVICE",
    "FAULT_OVERLAP_RATIO",
    "FAULT_SPEED_FACTOR",
    "LIVE",
    "warm_up",
    "inlet_excursion",
    "check_feed_reaches_inlet",
]

FEED_RETRY_S = 1e-3  # a delayed insertion is retried this much later [s]
MAX_FOLDED_TRIES = 64  # the most retries of a blocked nozzle that one kernel call makes itself
MAX_CHUNK_STEPS = 5000  # keeps progress and events responsive


_LAWS = {}


def _damping_law(e, integrator, limit, exact):
    """(zeta, z1, z2, z3, z4) of the damping law for restitution e (tsm_sim.contact), memoised."""
    key = (e, integrator, limit, exact)
    if key not in _LAWS:
        law = discrete_damping_law(e, integrator, limit)
        _LAWS[key] = law if exact else (law[0], 0.0, 0.0, 0.0, 0.0)
    return _LAWS[key]


class Simulator:
    """One run of a scene.

    Args:
        scene: a validated tsm_sim.scene.Scene.
        seed: overrides ``solver.seed`` when given.
    """

    def __init__(self, scene, seed=None):
        if seed is not None:
            scene = scene.with_changes({"solver.seed": int(seed)})
        self.scene = scene
        self.geometry = Geometry.from_scene(scene)
        self.motion = MachineMotion(
            scene["machine.speed_rpm"],
            scene["machine.alpha_deg"],
            scene["machine.beta_deg"],
            scene["machine.eccentricity_m"],
            scene["machine.plate_u_m"],
            scene["machine.plate_e_m"],
            scene["machine.ramp_time_s"],
            scene["machine.phase0_rad"],
            scene["machine.speed_ramp_time_s"],
            scene["machine.motion"],
        )
        self.rng = np.random.default_rng(scene["solver.seed"])
        self.state = ParticleState()
        self.counter = Counter(self.geometry.levels)
        self.t = 0.0
        self.steps = 0
        self.particle_steps = 0
        self.rebuilds = 0
        self.max_overlap_ratio = 0.0
        self.pid_radius = []
        self.pid_cls = []
        self.pid_t0 = []  # time each particle entered [s]
        self.residence = []  # time in the machine of each particle that left [s]
        self.series = []
        self.faults = []
        self.engine = Engine()
        init = np.asarray(scene["particles.initial"], dtype=np.float64).reshape(-1, 7)
        self.package = (
            package_radii(np.asarray(scene["particles.radii_mm"]) / 1000.0, scene["particles.counts"], self.rng)
            if scene["feed.mode"] != "none"
            else np.zeros(0)
        )
        all_r = np.concatenate([init[:, 6], self.package])
        if len(all_r) == 0:
            raise SceneError("the scene has no particles: feed.mode = none and particles.initial = []")
        self.r_min = float(all_r.min())
        self.r_max = float(all_r.max())
        self.solver = None
        self._set_vessel()
        self._stiffness_hold = None  # (until [s], particle, wall stiffness [N/m]) kept through a ramp
        self._apply_contact_and_solver(scene)
        check_feed_reaches_inlet(scene, self.r_max)
        self.feeder = None
        self._next_feed_try = 0.0
        if init.shape[0]:
            self._check_initial(init)
            self._add_initial(init)
        mode = scene["feed.mode"]
        if mode == "continuous":
            self.feeder = ContinuousFeeder(
                self.package,
                self._feed_rate(scene),
                scene["feed.nozzle_radius_mm"] / 1000.0,
                self.geometry.z_top + scene["feed.nozzle_gap_m"],
                math.sqrt(2 * scene["solver.gravity"] * scene["feed.drop_height_m"]),
                self.rng,
            )
        elif mode == "batch":
            self._add_batch()
        self._next_report = 0.0
        self.report()

    # ------------------------------------------------------------------ set-up
    def _set_vessel(self):
        """The Vessel bundle of the current geometry (and ``geo``, its per-level table)."""
        g, sc = self.geometry, self.scene
        self.geo = g.table()
        box = (0.5 * g.box[0], 0.5 * g.box[1], g.box[2]) if g.shape == "box" else (0.0, 0.0, 0.0)
        self.vessel = Vessel(
            SHAPE_BOX if g.shape == "box" else SHAPE_CYLINDER,
            int(g.levels),
            self.geo,
            float(g.H),
            float(g.z_top),
            float(g.inlet_radius),
            float(sc["geometry.inlet_tube_height_m"]),
            float(g.outlet_height),
            int(g.outlets),
            float(g.outlet_half_width),
            sc["mesh.model"] == "geometric",
            box,
        )

    @property
    def kernel_time(self):
        """Wall time spent in kernel calls [s]."""
        return self.engine.kernel_time

    @property
    def integrator(self):
        return self.solver.integrator

    def _feed_rate(self, scene):
        if not scene["feed.rate_from_nozzle"]:
            return scene["feed.rate"]
        d_mean = 2.0 * float(np.mean(self.package)) if len(self.package) else 2.0 * self.r_min
        try:
            return beverloo_rate(scene["feed.nozzle_radius_mm"] / 1000.0, d_mean)
        except FeedError as exc:
            raise SceneError(str(exc)) from None

    def stiffness(self, scene=None):
        """(particle, wall) stiffness [N/m] the contacts use: the scene's, raised with
        ``contact.auto_stiffness`` to what the operating point's fastest impact needs (tsm_sim.operating).
        While a live change of the motion ramps, the stiffness of the setting before it is kept too."""
        scene = scene or self.scene
        kp, kw = scene["contact.particle.stiffness"], scene["contact.wall.stiffness"]
        if scene["contact.auto_stiffness"]:
            v = impact_speed(scene, self.geometry.z_top, float(np.max(self.geometry.radius)))
            fp, fw = stiffness_floor(scene, v, self.r_max)
            kp, kw = max(kp, fp), max(kw, fw)
            if self._stiffness_hold is not None and self.t < self._stiffness_hold[0]:
                kp, kw = max(kp, self._stiffness_hold[1]), max(kw, self._stiffness_hold[2])
        return kp, kw

    def contact_times(self, scene=None):
        """Contact times [s] of the lightest particle-particle and particle-wall pairs."""
        scene = scene or self.scene
        kp, kw = self.stiffness(scene)
        m_min = scene["particles.density"] * 4.0 / 3.0 * math.pi * self.r_min**3
        tpp = contact_time(kp, m_min / 2, scene["contact.particle.restitution"])
        tpw = contact_time(kw, m_min, scene["contact.wall.restitution"])
        return tpp, tpw

    def _time_step(self, scene):
        """The step for ``scene``: automatic t_c / divisor, or the user's, refused above t_c / 10."""
        tc = min(self.contact_times(scene))
        dt = scene["solver.dt"]
        if dt == 0.0:
            return tc / scene["solver.dt_divisor"], tc
        if dt > tc / 10.0:
            kp, kw = self.stiffness(scene)
            raised = (kp, kw) != (scene["contact.particle.stiffness"], scene["contact.wall.stiffness"])
            why = (
                f"stiffness {kp:.4g} / {kw:.4g} N/m (particle / wall), raised by contact.auto_stiffness for "
                f"this operating point's impacts"
                if raised
                else "contact.*.stiffness"
            )
            raise SceneError(
                f"solver.dt = {dt:g} s is too large: the lightest contact lasts t_c = {tc:.4g} s "
                f"({why}, particles.density, smallest radius {self.r_min * 1e3:g} mm) "
                f"and the step may be at most t_c/10 = {tc / 10:.4g} s; use 0 for automatic "
                f"(t_c/solver.dt_divisor)"
            )
        return dt, tc

    def _apply_contact_and_solver(self, scene):
        """The Contact and Solver bundles of ``scene`` (the step, the stiffness, the damping laws)."""
        dt, tc = self._time_step(scene)
        old_dt = self.solver.dt if self.solver is not None else 0.0
        integrator = POSITION_VERLET if scene["solver.integrator"] == "position_verlet" else VELOCITY_VERLET
        exact = scene["contact.exact_restitution"]
        h_edge = dt if exact else 0.0
        laws = [
            _damping_law(scene[f"contact.{who}.restitution"], integrator, scene["contact.limit_force"], exact)
            + (h_edge,)
            for who in ("particle", "wall")
        ]
        kp, kw = self.stiffness(scene)
        mup, muw = scene["contact.particle.friction"], scene["contact.wall.friction"]
        self.contact = Contact(
            float(kp),
            laws[0],
            float(mup),
            float(kw),
            laws[1],
            float(muw),
            float(scene["contact.slip_speed"]),
            bool(scene["contact.limit_force"]),
            bool(mup > 0.0 or muw > 0.0),
        )
        self.solver = Solver(
            float(dt),
            float(scene["solver.gravity"]),
            float(scene["solver.skin_ratio"] * self.r_min),
            float(self.r_max),
            integrator,
        )
        self.dt = dt
        self.t_contact = tc
        if old_dt and old_dt != dt:
            self.state.reset_prev(dt, self.solver.g)

    def _new_pids(self, radii):
        radii = np.asarray(radii, dtype=np.float64).reshape(-1)
        pid = np.arange(len(self.pid_radius), len(self.pid_radius) + len(radii))
        cls = self.geometry.target_level(radii)
        self.pid_radius.extend(radii.tolist())
        self.pid_cls.extend(cls.tolist())
        self.pid_t0.extend([self.t] * len(radii))
        return pid, cls

    def _level_of(self, z_l):
        g = self.geometry
        return np.clip(np.floor((z_l - g.z[0]) / g.H), 0, g.levels - 1).astype(np.int64)

    def _check_initial(self, init):
        """Refuse initial particles (SceneError) wholly outside the vessel (:func:`initial_outside`), or
        that overlap one another by more than FAULT_OVERLAP_RATIO of the smaller radius (coincident centres
        included, :func:`initial_overlap`): the kernels would count, lose or fling them at the first step."""
        r, A, rd, Ad, _ = self.motion.frame(self.t)
        ql = (init[:, :3] - r) @ A.T
        outside, why = initial_outside(self.geometry, self.scene, ql, init[:, 6])
        if len(outside):
            i = int(outside[0])
            x, y, z = (float(v) for v in init[i, :3])
            more = f" ({len(outside)} particles in all)" if len(outside) > 1 else ""
            raise SceneError(
                f"particles.initial: particle {i} at ({x:.4g}, {y:.4g}, {z:.4g}) m is outside the "
                f"vessel: {why}{more}; initial particles must be in the vessel"
            )
        bad = initial_overlap(init[:, :3], init[:, 6])
        if bad is not None:
            i, j, ratio = bad
            if math.isnan(ratio):
                raise SceneError(
                    f"particles.initial: the spheres around particle {i} (centre "
                    f"{np.round(init[i, :3], 6).tolist()} m) are packed denser than spheres overlapping "
                    f"by at most {FAULT_OVERLAP_RATIO:.0%} of a radius can be: they overlap"
                )
            what = (
                "have the same centre"
                if ratio == math.inf
                else f"overlap by {ratio:.0%} of the smaller radius (at most {FAULT_OVERLAP_RATIO:.0%} allowed)"
            )
            raise SceneError(
                f"particles.initial: particles {i} and {j} (centres {np.round(init[i, :3], 6).tolist()} "
                f"and {np.round(init[j, :3], 6).tolist()} m, radii {init[i, 6]:g} and {init[j, 6]:g} m) "
                f"{what}"
            )

    def _add_initial(self, init):
        r, A, rd, Ad, _ = self.motion.frame(self.t)
        ql = (init[:, :3] - r) @ A.T
        pid, cls = self._new_pids(init[:, 6])
        self.state.append(
            init[:, :3],
            init[:, 3:6],
            init[:, 6],
            self.scene["particles.density"],
            self._level_of(ql[:, 2]),
            cls,
            pid,
            self.dt,
            self.solver.g,
        )

    def _add_batch(self):
        g = self.geometry
        try:
            ql = batch_positions(self.package, g.z[-1], g.H, g.radius[-1], self.rng)
        except FeedError as exc:
            raise SceneError(str(exc)) from None
        r, A, rd, Ad, _ = self.motion.frame(self.t)
        qg = r + ql @ A  # A^T q_l, row-wise
        vg = rd + ql @ Ad  # d/dt (A^T) q_l: at rest relative to the vessel
        pid, cls = self._new_pids(self.package)
        self.state.append(
            qg, vg, self.package, self.scene["particles.density"], g.levels - 1, cls, pid, self.dt, self.solver.g
        )

    # ------------------------------------------------------------------ counts
    @property
    def fed(self):
        return len(self.pid_radius)

    @property
    def in_machine(self):
        return int(np.count_nonzero(self.state.st < ST_LEFT))

    @property
    def delayed(self):
        return self.feeder.delayed if self.feeder else 0

    def present_per_level(self):
        """Particles in the machine per level (M,), level 1 first."""
        s = self.state
        return np.bincount(s.lev[s.st < ST_LEFT], minlength=self.geometry.levels)

    def level_content(self):
        """(sorted, gangue) (M,) of the particles in each level now (tsm_sim.counting.level_content)."""
        s = self.state
        act = s.st < ST_LEFT
        return level_content(s.lev[act], s.cls[act], self.geometry.levels)

    def efficiency(self, counting=None, window=None):
        """(c [%], c_i, has_data) now, cumulative or over the last ``window`` seconds, on the reading
        ``counting`` (``outlets`` or ``levels``, tsm_sim.counting; default: the scene's solver.counting)."""
        counting = counting or self.scene["solver.counting"]
        present = self.level_content() if counting == "levels" else None
        return self.counter.efficiency(self.t, window, present)

    def report(self):
        """Check the invariant and append a row to the time series; returns the row."""
        check_invariant(self.fed, self.in_machine, self.counter.left, self.counter.lost)
        win = self.scene["solver.window_s"]
        c, ci, has = self.efficiency()
        cw, ciw, hasw = self.efficiency(window=win)
        s, g, over, cross = self.counter.counts()
        ls, lg = self.level_content()
        other = {k: self.efficiency(k)[0] for k in COUNTING}
        row = dict(
            t=self.t,
            efficiency=c,
            efficiency_window=cw,
            c_i=ci.tolist(),
            c_i_window=ciw.tolist(),
            efficiency_outlets=other["outlets"],
            efficiency_levels=other["levels"],
            sorted=s.tolist(),
            gangue=g.tolist(),
            crossings=cross.tolist(),
            present=self.present_per_level().tolist(),
            present_sorted=ls.tolist(),
            present_gangue=lg.tolist(),
            fed=self.fed,
            in_machine=self.in_machine,
            left=self.counter.left,
            lost=self.counter.lost,
            delayed=self.delayed,
        )
        self.series.append(row)
        dt_rep = self.scene["solver.report_interval_s"]
        self._next_report = (math.floor((self.t + 0.5 * self.dt) / dt_rep) + 1) * dt_rep
        return row

    # ------------------------------------------------------------------ stepping
    def _feed(self):
        f = self.feeder
        if f is None or f.exhausted or self.t + 1e-12 < self._next_feed_try:
            return
        if f.due(self.t + 1e-12) <= f.fed:
            return
        s = self.state
        new = f.insert(self.t + 1e-12, s.pos, s.rad, s.st)
        if new:
            p = np.array([n[0] for n in new])
            v = np.array([n[1] for n in new])
            r = np.array([n[2] for n in new])
            pid, cls = self._new_pids(r)
            s.append(
                p, v, r, self.scene["particles.density"], self.geometry.levels - 1, cls, pid, self.dt, self.solver.g
            )
        self._next_feed_try = self.t + FEED_RETRY_S if f.due(self.t + 1e-12) > f.fed else 0.0

    def _other_stop(self, t_end):
        """The next stop of :meth:`advance`'s loop other than the feed's [s]: the end, a report, the end of
        a stiffness hold."""
        stops = [t_end, self._next_report]
        if self._stiffness_hold is not None:
            stops.append(max(self._stiffness_hold[0], self.t + self.dt))
        return min(stops)

    def _next_stop(self, t_end):
        t_stop = self._other_stop(t_end)
        f = self.feeder
        if f is not None and not f.exhausted:
            t_stop = min(t_stop, max(f.next_due_time(), self._next_feed_try))
        return t_stop

    def _drain_events(self):
        ev = self.engine.events
        n = int(ev.n[0])
        for k in range(n):
            kind = int(ev.kind[k])
            pid = int(ev.pid[k])
            lev = int(ev.lev[k]) + 1
            t = float(ev.t[k])
            if kind == EV_EXIT:
                self.counter.record_exit(t, lev, self.pid_cls[pid])
                self.residence.append(t - self.pid_t0[pid])
            elif kind == EV_CROSS:
                self.counter.record_cross(t, lev + 1)
            else:
                self.counter.record_lost(
                    dict(
                        pid=pid,
                        t=t,
                        level=lev,
                        reason=LOST_REASONS.get(kind, "unknown"),
                        position_vessel=ev.pos[k].tolist(),
                        radius=self.pid_radius[pid],
                    )
                )
        ev.n[0] = 0
        return n

    def _nozzle(self, t_end):
        """The blocked nozzle's retries for :meth:`advance`'s next kernel call (tsm_sim.bundles.Nozzle), when
        the call's steps end at the first of them; None when they end at another stop, or when the call is
        to make no retries (a stiffness hold, no uniforms drawn ahead).

        The call then goes on from each retry as advance's loop would go on from its own stop: the loop's
        time keeping, its stops (:meth:`_other_stop`, the report and the end) and the feed's try are
        repeated in integrate.run_chunk, and the call hands back where the loop has more to do. A new stop,
        or a new action between two of the loop's calls, goes into both (tests/test_simulator.py runs
        both ways and compares the bits)."""
        f = self.feeder
        if (
            f is None
            or f.exhausted
            or self._next_feed_try <= 0.0
            or self._stiffness_hold is not None
            or f.due(self.t + 1e-12) <= f.fed
        ):
            return None
        t_other = self._other_stop(t_end)
        t_try = max(f.next_due_time(), self._next_feed_try)
        if not t_try < t_other:  # the call ends at t_other (_next_stop)
            return None
        plan = f.retry_plan(MAX_FOLDED_TRIES)
        if plan is None:
            return None
        u, lift, r, spread, z0 = plan
        return Nozzle(
            u=u,
            lift=lift,
            r=float(r),
            spread=spread,
            z0=z0,
            tries=len(u),
            t_other=t_other,
            t_quit=min(self._next_report - 0.5 * self.dt, t_end - 0.5 * self.dt),
            next_due=f.next_due_time(),
            next_try=self._next_feed_try,
            retry_s=FEED_RETRY_S,
            max_steps=MAX_CHUNK_STEPS,
        )

    def step_chunk(self, nsteps, nozzle=None):
        """Run the kernel for up to nsteps steps from the current time; returns the steps done.

        nozzle: the blocked feed nozzle's retries that the call makes itself (:meth:`_nozzle`); it may
        then go on beyond nsteps, to where this loop would stop for something else (:meth:`advance`).

        Raises SimulationFault (with the state rolled back to before this chunk) on a numerical fault
        (tsm_sim.faults): a particle leaving the vessel other than through an outlet, NaN/inf, an overlap
        beyond FAULT_OVERLAP_RATIO of a radius, or a speed beyond :meth:`speed_limit`.
        """
        if len(self.state) == 0:
            self.t += nsteps * self.dt
            self.steps += nsteps
            return nsteps
        good = faults.save(self)
        done = self._run_kernel(nsteps, good, nozzle)
        fault = faults.find(self)
        if fault is not None:
            faults.restore(self, good)
            faults.raise_fault(self, fault, done, good)
        if nozzle is None:
            self.t += done * self.dt
        else:
            # the time as this loop keeps it, from the call's last retry, and the tries that found no room
            c = self.engine.counters[0]
            self.t = float(c["t_mark"]) + (done - int(c["s_mark"])) * self.dt
            self.feeder.tried(int(c["tries"]))
            self._next_feed_try = float(c["next_try"])
        self.steps += done
        self.particle_steps += done * len(self.state)
        self.max_overlap_ratio = max(self.max_overlap_ratio, float(self.engine.counters[0]["max_overlap"]))
        if self._drain_events():
            self.state.compact()
        return done

    def chunk_args(self):
        """The arguments of a one-thread kernel call from here (tsm_sim.engine.Engine.chunk_args)."""
        return self.engine.chunk_args(self.state, self.t, self.motion.packed(), self.vessel, self.contact, self.solver)

    def _run_kernel(self, nsteps, good=None, nozzle=None):
        """One engine call from self.t (time and counters not advanced); returns the steps done."""
        good = good or faults.save(self)
        c = self.engine.run(
            self.state,
            nsteps,
            self.t,
            self.motion.packed(),
            self.vessel,
            self.contact,
            self.solver,
            lambda: faults.restore(self, good),
            nozzle,
        )
        self.rebuilds += int(c["rebuilds"])
        return int(c["steps"])

    # ------------------------------------------------------------------ faults (tsm_sim.faults)
    def speed_limit(self):
        """Fastest plausible particle speed [m/s] (tsm_sim.faults.speed_limit)."""
        return faults.speed_limit(self)

    def last_good_state(self):
        """The current state as arrays by particle (tsm_sim.faults.last_good_state)."""
        return faults.last_good_state(self)

    def advance(self, duration, on_report=None):
        """Advance by ``duration`` simulated seconds; ``on_report(row)`` is called at every report."""
        t_end = self.t + duration
        while self.t < t_end - 0.5 * self.dt:
            self._feed()
            t_stop = self._next_stop(t_end)
            n = min(max(int(math.ceil((t_stop - self.t) / self.dt - 1e-9)), 1), MAX_CHUNK_STEPS)
            self.step_chunk(n, self._nozzle(t_end))
            self._release_stiffness_hold()
            if self.t >= self._next_report - 0.5 * self.dt:
                row = self.report()
                if on_report is not None:
                    on_report(row)
        self._feed()

    # ------------------------------------------------------------------ live changes
    def check_changes(self, changes):
        """Validate live changes {key: value} together without applying them; returns the new Scene.

        Raises SceneError for an invalid value, a read-only key, or a change that would make the time
        step too large or the feed rate impossible.
        """
        from .scene import SPECS

        for key in changes:
            spec = SPECS.get(key)
            if spec is not None and spec.read_only:
                raise SceneError(f"{key} is read-only: changing it needs a restart (reset with the new scene)")
        new = self.scene.with_changes(changes)
        self._time_step(new)
        self._feed_rate(new)
        check_feed_reaches_inlet(new, self.r_max)
        return new

    def set_param(self, key, value):
        """Validate and apply a live parameter change at the current time; returns the new Scene.

        Every key takes effect through the contact and solver bundles, rebuilt from the new scene; the keys
        of :data:`LIVE` also act on a part of the simulator, by its entry. Raises SceneError (nothing
        changed) as :meth:`check_changes` does.
        """
        new = self.check_changes({key: value})
        old_k = (self.contact.kp, self.contact.kw)
        self.scene = new
        act = LIVE.get(key)
        if act is not None:
            act(self, new[key])
        if key.startswith("machine.") and self.motion.ramps_end() > self.t:
            # the stiffness of the setting before the change holds until its ramps have ended
            held = self._stiffness_hold[1:] if self._stiffness_hold is not None else (0.0, 0.0)
            self._stiffness_hold = (self.motion.ramps_end(), max(old_k[0], held[0]), max(old_k[1], held[1]))
        self._apply_contact_and_solver(new)
        return new

    def _set_feed_rate(self, _value):
        if self.feeder:
            self.feeder.set_rate(self._feed_rate(self.scene), self.t)

    def _set_feeder(self, **attrs):
        if self.feeder:
            for name, v in attrs.items():
                setattr(self.feeder, name, v)

    def _set_mesh(self, _value):
        self.geometry = Geometry.from_scene(self.scene)
        self._set_vessel()

    def _release_stiffness_hold(self):
        """Once the ramps of a live change have ended, the stiffness follows the new setting alone."""
        if self._stiffness_hold is not None and self.t >= self._stiffness_hold[0] - 0.5 * self.dt:
            self._stiffness_hold = None
            self._apply_contact_and_solver(self.scene)

    # ------------------------------------------------------------------ output
    def rows_in_machine(self):
        """Rows of the particles in the machine, in particle-id order (the order they were fed in).

        The kernels keep the rows sorted in space (tsm_sim.neighbours), so their order changes at every
        neighbour-list build; published clouds and snapshots use this stable order instead.
        """
        s = self.state
        act = np.nonzero(s.st < ST_LEFT)[0]
        return act[np.argsort(s.pid[act], kind="stable")]

    def snapshot(self):
        """Current state by particle id (ascending): dict with t, pid, position, velocity, angular_velocity
        (K_g), level, falling."""
        s = self.state
        act = self.rows_in_machine()
        return dict(
            t=self.t,
            pid=s.pid[act].copy(),
            position=s.pos[act].copy(),
            velocity=s.vel[act].copy(),
            angular_velocity=s.omg[act].copy(),
            level=s.lev[act] + 1,
            falling=s.st[act] == ST_FALLING,
        )

    def summary(self, wall_time=None):
        """The run summary (the ``tsm-sim run --json`` schema of docs/architecture.md)."""
        c, ci, has = self.efficiency()
        cw, ciw, hasw = self.efficiency(window=self.scene["solver.window_s"])
        by = {k: self.efficiency(k) for k in COUNTING}
        s, g, over, cross = self.counter.counts()
        present = self.present_per_level()
        ls, lg = self.level_content()
        levels = []
        for k in range(self.geometry.levels):
            levels.append(
                dict(
                    level=k + 1,
                    sorted=int(s[k]),
                    gangue=int(g[k]),
                    oversize=int(over[k]),
                    left=int(s[k] + g[k] + over[k]),
                    efficiency=float(100.0 * ci[k]),
                    has_data=bool(has[k]),
                    efficiency_window=float(100.0 * ciw[k]),
                    efficiency_outlets=float(100.0 * by["outlets"][1][k]),
                    efficiency_levels=float(100.0 * by["levels"][1][k]),
                    present=int(present[k]),
                    present_sorted=int(ls[k]),
                    present_gangue=int(lg[k]),
                    deck_crossings=int(cross[k]) if k > 0 else 0,
                )
            )
        wall = self.kernel_time if wall_time is None else wall_time
        return dict(
            motion=self.motion.motion,
            counting=self.scene["solver.counting"],
            efficiency=float(c),
            efficiency_window=float(cw),
            efficiency_outlets=float(by["outlets"][0]),
            efficiency_levels=float(by["levels"][0]),
            window_s=self.scene["solver.window_s"],
            levels=levels,
            fed=self.fed,
            in_machine=self.in_machine,
            left=self.counter.left,
            lost=self.counter.lost,
            lost_events=self.counter.lost_events,
            delayed=self.delayed,
            sim_time=self.t,
            wall_time=wall,
            kernel_time=self.kernel_time,
            team_threads=self.engine.threads,
            team_share=self.engine.team_particle_steps / max(self.engine.particle_steps, 1),
            steps=self.steps,
            particle_steps=self.particle_steps,
            particle_steps_per_s=self.particle_steps / wall if wall > 0 else 0.0,
            mean_residence_time=float(np.mean(self.residence)) if self.residence else None,
            dt=self.dt,
            contact_time=self.t_contact,
            stiffness=dict(particle=self.contact.kp, wall=self.contact.kw),
            neighbour_builds=self.rebuilds,
            max_overlap_ratio=self.max_overlap_ratio,
            seed=self.scene["solver.seed"],
            faults=self.faults,
            parameters=self.scene.as_flat_dict(),
            series=self.series,
        )


# Live changes that act on a part of the simulator besides the contact and solver bundles: key -> action
# (simulator, new value). Machine changes start ramps at the current time (tsm_sim.kinematics).
LIVE = {
    "machine.speed_rpm": lambda sim, v: sim.motion.set_speed_rpm(v, sim.t),
    "machine.alpha_deg": lambda sim, v: sim.motion.set_alpha_deg(v, sim.t),
    "machine.beta_deg": lambda sim, v: sim.motion.set_beta_deg(v, sim.t),
    "machine.eccentricity_m": lambda sim, v: sim.motion.set_eccentricity_m(v, sim.t),
    "machine.ramp_time_s": lambda sim, v: sim.motion.set_ramp_time_s(v),
    "machine.speed_ramp_time_s": lambda sim, v: sim.motion.set_speed_ramp_time_s(v),
    "mesh.clearance_ratio": Simulator._set_mesh,
    "mesh.model": Simulator._set_mesh,
    "feed.rate": Simulator._set_feed_rate,
    "feed.rate_from_nozzle": Simulator._set_feed_rate,
    "feed.nozzle_radius_mm": lambda sim, v: (sim._set_feed_rate(v), sim._set_feeder(nozzle_radius=v / 1000.0)),
    "feed.drop_height_m": lambda sim, v: sim._set_feeder(speed=math.sqrt(2 * sim.scene["solver.gravity"] * v)),
    "feed.nozzle_gap_m": lambda sim, v: sim._set_feeder(nozzle_z=sim.geometry.z_top + v),
}


def inlet_excursion(scene, samples=72):
    """Largest horizontal distance [m] of the inlet centre (the lid's centre) from the shaft axis over a
    revolution, for the scene's alpha, beta, eccentricity and motion (Eq. 6-7 through
    :func:`tsm_sim.kinematics.frame_at`; the nozzle is fixed on that axis)."""
    r, A, rd, Ad, wl = np.empty(3), np.empty((3, 3)), np.empty(3), np.empty((3, 3)), np.empty(3)
    g = Geometry.from_scene(scene)
    lid = np.array([0.0, 0.0, g.z_top])
    alpha, beta = math.radians(scene["machine.alpha_deg"]), math.radians(scene["machine.beta_deg"])
    out = 0.0
    for phi in np.linspace(0.0, 2.0 * math.pi, samples, endpoint=False):
        frame_at(
            Pose(phi, 0.0, alpha, 0.0, beta, 0.0, scene["machine.eccentricity_m"], 0.0),
            scene["machine.plate_u_m"],
            scene["machine.plate_e_m"],
            MOTIONS[scene["machine.motion"]],
            r,
            A,
            rd,
            Ad,
            wl,
        )
        c = r + A.T @ lid
        out = max(out, math.hypot(c[0], c[1]))
    return out


def check_feed_reaches_inlet(scene, r_max):
    """Refuse a continuous feed whose stream misses the inlet as the vessel gyrates (SceneError).

    The nozzle is fixed in K_g on the shaft axis (docs/model.md section 4) while the inlet moves with the
    vessel: the stream disc (nozzle radius + largest particle) must stay inside the inlet at every phase.
    """
    if scene["feed.mode"] != "continuous":
        return
    exc = inlet_excursion(scene)
    need = exc + scene["feed.nozzle_radius_mm"] / 1000.0 + r_max
    if need > scene["geometry.inlet_radius_m"] + 1e-12:
        raise SceneError(
            f"machine.eccentricity_m = {scene['machine.eccentricity_m']:g} m with alpha "
            f"{scene['machine.alpha_deg']:g} and beta {scene['machine.beta_deg']:g} deg moves the inlet up to "
            f"{exc:.3f} m off the fixed nozzle's axis: the feed stream (feed.nozzle_radius_mm "
            f"{scene['feed.nozzle_radius_mm']:g} + largest particle {r_max * 1e3:g} mm) would miss the inlet of "
            f"geometry.inlet_radius_m = {scene['geometry.inlet_radius_m']:g} m; "
            f"it needs an inlet radius >= {need:.3f} m, or a smaller eccentricity or tilt"
        )


def initial_outside(geometry, scene, ql, rad):
    """Rows of the spheres (vessel-frame centres ``ql`` (N, 3), radii ``rad`` (N,) [m]) wholly outside the
    vessel, and why the first one is.

    Cylinder: below level 1's floor, above the lid (and not in the feed tube over the inlet), or beyond
    the wall of the level at the centre's height, each by more than the radius. Box: beyond a side wall or
    below the floor by more than the radius (the top is open). A sphere that straddles a wall is not
    refused here: the kernels meet it at the first step, as a numerical fault (it escapes or is pushed
    back in), or as an exit when it straddles an outlet.
    """
    g = geometry
    x, y, z = ql[:, 0], ql[:, 1], ql[:, 2]
    rho = np.hypot(x, y)
    if g.shape == "box":
        lx, ly, _ = g.box
        out = (np.abs(x) >= lx / 2 + rad) | (np.abs(y) >= ly / 2 + rad) | (z <= -rad)
        return np.nonzero(out)[0], f"the box spans |x'| <= {lx / 2:g}, |y'| <= {ly / 2:g} m, z' >= 0"
    kk = np.clip(np.floor((z - g.z[0]) / g.H), 0, g.levels - 1).astype(np.int64)
    tube = scene["geometry.inlet_tube_height_m"]
    in_tube = (rho < g.inlet_radius + rad) & (z < g.z_top + tube + rad)
    below = z <= g.z[0] - rad
    above = (z >= g.z_top + rad) & ~in_tube
    wall = ~below & ~above & (rho >= g.radius[kk] + rad)
    out = np.nonzero(below | above | wall)[0]
    if not len(out):
        return out, ""
    i = out[0]
    if below[i]:
        why = (
            f"its vessel-frame height {z[i]:.4g} m is more than its radius below the floor of level 1 "
            f"(z' = {g.z[0]:g} m)"
        )
    elif above[i]:
        why = (
            f"its vessel-frame height {z[i]:.4g} m is more than its radius above the lid "
            f"(z' = {g.z_top:g} m), outside the feed tube"
        )
    else:
        why = (
            f"its distance {rho[i]:.4g} m from the vessel axis is more than its radius beyond the wall of "
            f"level {kk[i] + 1} (radius {g.radius[kk[i]]:g} m)"
        )
    return out, why


PAIR_BLOCK = 1 << 22  # candidate pairs the initial-overlap check measures at a time


def _most_per_cell(cell, r_min):
    """More centres than one cell of side ``cell`` can hold when no two overlap by more than
    FAULT_OVERLAP_RATIO of the smaller radius: their centres are then (2 - ratio) r_min apart, so spheres of
    half that radius around them do not overlap and lie in the cell grown by that radius; Kepler's density
    bound 0.7405 gives the count, doubled for a small cell's boundary."""
    a = (1.0 - 0.5 * FAULT_OVERLAP_RATIO) * r_min
    return int(2.0 * 0.7405 * (cell + 2.0 * a) ** 3 / (4.0 / 3.0 * math.pi * a**3)) + 1


def initial_overlap(pos, rad):
    """The worst overlapping pair of spheres (centres ``pos`` (N, 3), radii ``rad`` (N,) [m]) beyond
    FAULT_OVERLAP_RATIO of the smaller radius, as (i, j, ratio) (ratio inf: the same centre), or None.

    Coincident centres are found by a sort, the other pairs on a grid of cells of two largest radii (each
    pair once, measured PAIR_BLOCK at a time). More candidate pairs than 14 cells of :func:`_most_per_cell`
    per particle cannot occur without such an overlap: that is returned as (i, i, nan), i a particle in
    the densest cell, without measuring them all.
    """
    n = len(pos)
    if n < 2:
        return None
    order = np.lexsort((pos[:, 2], pos[:, 1], pos[:, 0]))
    sp = pos[order]
    same = np.nonzero(np.all(sp[1:] == sp[:-1], axis=1))[0]
    if len(same):
        i, j = sorted((int(order[same[0]]), int(order[same[0] + 1])))
        return i, j, math.inf
    lo = pos.min(axis=0)
    extent = float(np.max(pos.max(axis=0) - lo))
    cell = max(2.0 * float(rad.max()), extent / 2.0**20, 1e-300)
    c = np.floor((pos - lo) / cell).astype(np.int64) + 1
    dims = c.max(axis=0) + 2
    key = (c[:, 0] * dims[1] + c[:, 1]) * dims[2] + c[:, 2]
    order = np.argsort(key, kind="stable")
    ks = key[order]
    offsets = [(0, 0, 0)] + [
        (a, b, d) for a in (-1, 0, 1) for b in (-1, 0, 1) for d in (-1, 0, 1) if (a, b, d) > (0, 0, 0)
    ]
    budget = len(offsets) * _most_per_cell(cell, float(rad.min())) * n
    seen = 0
    worst = None
    for a, b, d in offsets:
        shift = (a * dims[1] + b) * dims[2] + d
        start = np.searchsorted(ks, ks + shift, side="left")
        end = np.searchsorted(ks, ks + shift, side="right")
        if shift == 0:
            start = np.arange(n) + 1  # the same cell: each pair once
        cnt = np.maximum(end - start, 0)
        seen += int(cnt.sum())
        if seen > budget:
            i = int(order[np.argmax(cnt)])
            return i, i, math.nan
        cum = np.cumsum(cnt)
        b0 = 0
        while b0 < n:  # rows b0 .. b1 - 1 hold at most PAIR_BLOCK pairs (or one row, all its pairs)
            done = int(cum[b0 - 1]) if b0 else 0
            b1 = max(int(np.searchsorted(cum, done + PAIR_BLOCK, side="right")), b0 + 1)
            cb = cnt[b0:b1]
            tot = int(cb.sum())
            if tot:
                ii = np.repeat(np.arange(b0, b1), cb)
                first = np.repeat(np.cumsum(cb) - cb, cb)
                jj = np.repeat(start[b0:b1], cb) + (np.arange(tot) - first)
                pi, pj = order[ii], order[jj]
                dist = np.sqrt(np.sum((pos[pi] - pos[pj]) ** 2, axis=1))
                ratio = (rad[pi] + rad[pj] - dist) / np.minimum(rad[pi], rad[pj])
                k = int(np.argmax(ratio))
                if ratio[k] > FAULT_OVERLAP_RATIO and (worst is None or ratio[k] > worst[2]):
                    worst = (int(min(pi[k], pj[k])), int(max(pi[k], pj[k])), float(ratio[k]))
            b0 = b1
    return worst


WARM_UP_STEPS = 2  # steps of the throwaway simulators of warm_up


def _warm_up_scene():
    """Two particles in contact on the floor: a scene whose steps go through every kernel."""
    return Scene.from_dict(
        {
            "feed.mode": "none",
            "machine.speed_rpm": 10.0,
            "particles.initial": [0.0, 0.0, 0.06, 0.0, 0.0, 0.0, 0.01, 0.021, 0.0, 0.06, 0.0, 0.0, 0.0, 0.01],
        }
    )


def compile_aside():
    """The second compiling process of tsm_sim.compiling: its kernels (compiling.ASIDE), for warm_up's
    scene, into the cache."""
    sigs = compiling.kernel_signatures(Simulator(_warm_up_scene()).chunk_args())
    for name in compiling.ASIDE:
        compiling.kernel(name).compile(sigs[name])


def warm_up(scene=None):
    """Compile (or load from the numba cache) the kernels; returns seconds. On an empty cache and two
    cores, a second process compiles some of them meanwhile (tsm_sim.compiling). The thread team runs
    the same compiled loop, so it needs nothing more.

    A two-particle scene in contact runs WARM_UP_STEPS steps (every kernel, the pair force included).
    With ``scene``, a throwaway Simulator of that scene then runs WARM_UP_STEPS steps too, so the
    particles, settings and thread count it starts with have been through the kernels once. Neither
    touches any other Simulator (each has its own state and random generator), so results do not
    depend on whether or when this ran. A fault of the throwaway run is ignored (the scene's own run
    meets and reports it).
    """
    t0 = time.perf_counter()
    sim = Simulator(_warm_up_scene())
    args = sim.chunk_args()
    compiling.compile_kernels(args)
    compiling.compile_outside_loop(args)
    sim.step_chunk(WARM_UP_STEPS)
    if scene is not None:
        try:
            Simulator(scene).step_chunk(WARM_UP_STEPS)
        except SimulationFault:
            pass  # the scene's own run meets the fault again and reports it where it happens
    return time.perf_counter() - t0
