"""Feed (docs/model.md section 4): the paper's particle package, continuous feed from a nozzle, batch fill.

* Package: the radii of all particles, each size class repeated by its count (paper: 3,483 spheres),
  shuffled once with the scene's seed, so the proportions fed are exact whatever the run length.
* Continuous: particle n (1-based) is due at t = n / rate. It starts at a uniform random point of the
  nozzle disc (its centre at least r inside the nozzle rim), on the main-shaft axis in K_g, at the
  nozzle exit ``feed.nozzle_gap_m`` above the lid, moving straight down at sqrt(2 g drop_height). An
  insertion that would overlap a particle retries random positions, first at the exit, then up to
  8 r higher in the nozzle (queued behind the particle below); if all overlap it waits (counted as
  delayed) and is tried again shortly after, so no overlap is ever created and the rate catches up.
* Nozzle radius as input (Beverloo): rate = 147/s ((D - 1.4 d) / (D_30 - 1.4 d))^2.5 with D the nozzle
  diameter, D_30 = 60 mm and d the package's mean particle diameter.
* Batch: every particle placed at t = 0 in the top level on a jittered, non-overlapping lattice, at rest
  relative to the vessel.
"""

import math

import numpy as np
from numba import njit

from .geometry import ST_LEFT, ST_NORMAL

PAPER_RATE = 147.0  # particles/s through the 30 mm radius nozzle [paper]
PAPER_NOZZLE_RADIUS = 0.030  # m
INSERT_TRIES = 32  # random positions tried per insertion before it waits
QUEUE_LEVELS = 8  # heights tried, from the nozzle exit up to QUEUE_DEPTH r into the nozzle
QUEUE_DEPTH = 8.0
# candidate k's height step above the nozzle exit (of QUEUE_LEVELS - 1 up to QUEUE_DEPTH r)
LIFT_STEP = np.arange(INSERT_TRIES) * QUEUE_LEVELS // INSERT_TRIES
UNIFORM_BLOCK = 4096  # uniforms drawn from the generator at a time


@njit(cache=True)
def first_fit(pos, rad, st, r, u, lift, spread, z0):
    """Index of the first candidate start position of a particle of radius r [m] that overlaps none of the
    particles in the machine (centres pos (3, N) [m], rad (N,) [m], state st (N,) below ST_LEFT); -1 when
    every candidate does.

    Candidate k lies at radius spread sqrt(u[k, 0]) [m] and angle 2 pi u[k, 1] in the nozzle disc, lift[k]
    [m] above the nozzle exit at height z0 [m]: the same operations as ContinuousFeeder._position, so the
    position tested is the position placed, to the last bit. Only the particles within reach of the
    candidates' heights are tested. Compiled: a blocked nozzle is tried every millisecond.
    """
    n = rad.shape[0]
    lo = hi = z0 + lift[0]
    for k in range(1, lift.shape[0]):
        lo = min(lo, z0 + lift[k])
        hi = max(hi, z0 + lift[k])
    near = np.empty(n, np.int64)
    m = 0
    for j in range(n):
        reach = rad[j] + r
        if st[j] < ST_LEFT and pos[2, j] > lo - reach and pos[2, j] < hi + reach:
            near[m] = j
            m += 1
    two_pi = 2.0 * math.pi
    for k in range(u.shape[0]):
        rr = spread * math.sqrt(u[k, 0])
        a = two_pi * u[k, 1]
        cx = rr * math.cos(a)
        cy = rr * math.sin(a)
        cz = z0 + lift[k]
        fits = True
        for q in range(m):
            j = near[q]
            dx = pos[0, j] - cx
            dy = pos[1, j] - cy
            dz = pos[2, j] - cz
            reach = rad[j] + r
            if not dx * dx + dy * dy + dz * dz >= reach * reach:
                fits = False
                break
        if fits:
            return k
    return -1


class FeedError(ValueError):
    """A feed that cannot be set up (e.g. a batch that does not fit the top level)."""


def package_radii(radii_m, counts, rng):
    """Shuffled radii [m] of the whole package: each radius repeated by its count."""
    deck = np.repeat(np.asarray(radii_m, dtype=np.float64), np.asarray(counts, dtype=np.int64))
    rng.shuffle(deck)
    return deck


def beverloo_rate(nozzle_radius_m, mean_diameter_m):
    """Feed rate [1/s] of a nozzle of the given radius, Beverloo-scaled from the paper's 147/s."""
    d = 1.4 * mean_diameter_m
    top = 2.0 * nozzle_radius_m - d
    ref = 2.0 * PAPER_NOZZLE_RADIUS - d
    if ref <= 0.0:
        raise FeedError(
            f"feed.rate_from_nozzle: particles of mean diameter {mean_diameter_m * 1e3:.1f} mm do not "
            f"flow through the paper's 30 mm radius anchor nozzle (Beverloo needs 60 mm > 1.4 d); "
            f"give feed.rate instead"
        )
    if top <= 1e-12 * ref:
        raise FeedError(
            f"feed.nozzle_radius_mm = {nozzle_radius_m * 1e3:g}: a nozzle of diameter "
            f"{2 * nozzle_radius_m * 1e3:g} mm does not flow particles of mean diameter "
            f"{mean_diameter_m * 1e3:.1f} mm (Beverloo needs D > 1.4 d = {d * 1e3:.1f} mm)"
        )
    return PAPER_RATE * (top / ref) ** 2.5


class ContinuousFeeder:
    """Feeds the package at a constant rate from a fixed nozzle (K_g).

    Args:
        radii: package radii in feed order [m]; rate [1/s]; nozzle_radius [m]; nozzle_z: height of the
        nozzle exit in K_g [m]; speed: initial downward speed [m/s]; rng: numpy Generator.
    """

    def __init__(self, radii, rate, nozzle_radius, nozzle_z, speed, rng):
        self.radii = radii
        self.rate = rate
        self.nozzle_radius = nozzle_radius
        self.nozzle_z = nozzle_z
        self.speed = speed
        self.rng = rng
        self.fed = 0
        self.delayed = 0
        self._waiting = False
        self._t_anchor = 0.0  # rate changes re-anchor the schedule
        self._n_anchor = 0
        self._u = np.empty(0)  # uniforms drawn ahead from rng, used in order (the same stream as one by one)
        self._u_at = 0

    @property
    def exhausted(self):
        return self.fed >= len(self.radii)

    def due(self, t):
        """Number of particles due by time t [s] (schedule n / rate, all of the package at most)."""
        n = self._n_anchor + math.floor((t - self._t_anchor) * self.rate + 1e-9)
        return min(max(n, 0), len(self.radii))

    def next_due_time(self):
        """Time [s] at which the next particle is due (inf when the package is used up)."""
        if self.exhausted:
            return math.inf
        return self._t_anchor + (self.fed + 1 - self._n_anchor) / self.rate

    def set_rate(self, rate, t):
        """Change the rate at time t; particles already due stay due."""
        self._n_anchor = max(self.due(t), self.fed)
        self._t_anchor = t
        self.rate = rate

    def _uniforms(self, n):
        """The next n uniforms of the feed's random stream, not yet consumed (:meth:`_consume`)."""
        if self._u_at + n > len(self._u):
            self._u = np.concatenate([self._u[self._u_at :], self.rng.random(max(n, UNIFORM_BLOCK))])
            self._u_at = 0
        return self._u[self._u_at : self._u_at + n]

    def _consume(self, n):
        self._u_at += n

    def _position(self, r, u_radius, u_angle, lift):
        """Start position [m] of a particle of radius r in the nozzle disc from two uniforms, ``lift`` [m]
        above the nozzle exit (still inside the nozzle: it queues behind the particle below)."""
        rr = max(self.nozzle_radius - r, 0.0) * math.sqrt(u_radius)
        a = 2.0 * math.pi * u_angle
        return np.array([rr * math.cos(a), rr * math.sin(a), self.nozzle_z + lift])

    def candidate(self, r, lift=0.0):
        """A random start position [m] for a particle of radius r (:meth:`_position`), consumed."""
        u = self._uniforms(2)
        self._consume(2)
        return self._position(r, u[0], u[1], lift)

    def _candidates(self, r):
        """The heights [m] of a particle of radius r's candidates above the nozzle exit, and the spread
        [m] of their radii in the nozzle disc (first_fit's lift and spread)."""
        return LIFT_STEP * QUEUE_DEPTH * r / (QUEUE_LEVELS - 1), max(self.nozzle_radius - r, 0.0)

    def retry_plan(self, most):
        """The waiting particle's next tries, for a kernel call that makes them itself (tsm_sim.bundles.Nozzle):
        (u (m, INSERT_TRIES, 2), lift, r, spread, z0), m <= ``most``, the uniforms the feed's own tries
        would use, in order, from those already drawn (a try in the feed draws more); None when the
        package is used up or no uniforms are left drawn. Nothing is consumed (:meth:`tried`)."""
        m = min(most, (len(self._u) - self._u_at) // (2 * INSERT_TRIES))
        if self.exhausted or m <= 0:
            return None
        u = self._u[self._u_at : self._u_at + 2 * INSERT_TRIES * m].reshape(m, INSERT_TRIES, 2)
        r = self.radii[self.fed]
        lift, spread = self._candidates(r)
        return u, lift, r, spread, self.nozzle_z

    def tried(self, m):
        """m tries of the waiting particle found no room elsewhere (a kernel call's, :meth:`retry_plan`):
        their uniforms are used, as :meth:`insert`'s own tries use theirs."""
        self._consume(2 * INSERT_TRIES * m)

    def _first_fit(self, r, pos, rad, st):
        """Index of the first of the INSERT_TRIES candidates of a particle of radius r that overlaps none
        of the particles (pos (3, N), rad, st: :func:`first_fit`), and its position; (None,
        None) when none fits. Uses (but does not consume) the next 2 INSERT_TRIES uniforms: candidate k
        takes the pair 2k, 2k + 1."""
        u = self._uniforms(2 * INSERT_TRIES).reshape(INSERT_TRIES, 2)
        lift, spread = self._candidates(r)
        k = first_fit(pos, rad, st, r, u, lift, spread, self.nozzle_z)
        if k < 0:
            return None, None
        return k, self._position(r, u[k, 0], u[k, 1], lift[k])

    def insert(self, t, pos, rad, st=None):
        """Place the particles due at time t that fit without overlap.

        Each particle tries INSERT_TRIES random positions in the nozzle, at QUEUE_LEVELS heights from the
        nozzle exit up, and takes the first that overlaps nothing; when none fits it waits (a delayed
        insertion) and the later ones wait behind it.

        Args:
            t: time [s]; pos (N, 3), rad (N,): the particles [m]; st (N,): their states (tsm_sim.geometry;
            those at ST_LEFT or beyond are not in the machine; None: all are).
        Returns:
            list of (position (3,), velocity (3,), radius) of the new particles, in feed order.
        """
        out = []
        # the compiled test takes the centres as (3, N) rows (the state's column-major (N, 3) array
        # transposed, no copy); the particles placed in this call are added only when another is due
        others = (
            np.ascontiguousarray(np.asarray(pos, dtype=np.float64).T),
            np.ascontiguousarray(rad, dtype=np.float64),
            np.full(len(rad), ST_NORMAL, np.int64) if st is None else np.ascontiguousarray(st, dtype=np.int64),
        )
        added = 0
        while self.fed < self.due(t):
            if added < len(out):
                new = out[added:]
                others = (
                    np.hstack([others[0]] + [o[0][:, None] for o in new]),
                    np.append(others[1], [o[2] for o in new]),
                    np.append(others[2], np.full(len(new), ST_NORMAL, np.int64)),
                )
                added = len(out)
            r = self.radii[self.fed]
            k, placed = self._first_fit(r, *others)
            if placed is None:
                self._consume(2 * INSERT_TRIES)
                if not self._waiting:
                    self.delayed += 1
                    self._waiting = True
                break
            self._consume(2 * (k + 1))
            self._waiting = False
            v = np.array([0.0, 0.0, -self.speed])
            out.append((placed, v, r))
            self.fed += 1
        return out


def batch_positions(radii, level_z, level_height, radius, rng, gap_ratio=0.1):
    """Jittered lattice positions [m] in K_l for a batch in the top level, lowest layers first.

    Args:
        radii: (N,) particle radii [m]; level_z: floor height of the top level [m];
        level_height: H [m]; radius: wall radius of the top level [m]; rng: numpy Generator.
    Returns:
        (N, 3) centres, pairwise non-overlapping and clear of floor, lid and wall.
    Raises:
        FeedError when the level has fewer lattice sites than particles.
    """
    rmax = float(np.max(radii))
    s = 2.0 * rmax * (1.0 + gap_ratio)
    n_xy = int(radius / s) + 1
    g = np.arange(-n_xy, n_xy + 1) * s
    lim = radius - s / 2 - rmax * gap_ratio
    zs = np.arange(level_z + s / 2, level_z + level_height - s / 2 + 1e-12, s)
    # the sites in order (layer by layer from the bottom, each layer row by row in x, then y), built only
    # as far as the package needs: a few particles in a large vessel do not build every site of the level
    need = len(radii)
    rows = []
    have = 0
    for z in zs:
        for x in g:
            y = g[np.hypot(np.full(len(g), x), g) < lim]
            if len(y):
                rows.append(np.column_stack([np.full(len(y), x), y, np.full(len(y), z)]))
                have += len(y)
            if have >= need:
                break
        if have >= need:
            break
    sites = np.concatenate(rows) if rows else np.zeros((0, 3))
    if len(sites) < len(radii):
        raise FeedError(
            f"feed.mode = batch: the top level (radius {radius:g} m, height {level_height:g} m) "
            f"holds {len(sites)} lattice sites of {s * 1e3:.1f} mm, fewer than the "
            f"{len(radii)} particles of the package"
        )
    sites = sites[: len(radii)]
    room = (s / 2 - radii)[:, None]  # >= rmax * gap_ratio > 0
    jitter = (rng.random((len(radii), 3)) * 2 - 1) * room * 0.9
    return sites + jitter
