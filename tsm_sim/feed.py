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

PAPER_RATE = 147.0          # particles/s through the 30 mm radius nozzle [paper]
PAPER_NOZZLE_RADIUS = 0.030  # m
INSERT_TRIES = 32            # random positions tried per insertion before it waits
QUEUE_LEVELS = 8             # heights tried, from the nozzle exit up to QUEUE_DEPTH r into the nozzle
QUEUE_DEPTH = 8.0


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
        raise FeedError(f"feed.rate_from_nozzle: particles of mean diameter {mean_diameter_m * 1e3:.1f} mm do not "
                        f"flow through the paper's 30 mm radius anchor nozzle (Beverloo needs 60 mm > 1.4 d); "
                        f"give feed.rate instead")
    if top <= 1e-12 * ref:
        raise FeedError(f"feed.nozzle_radius_mm = {nozzle_radius_m * 1e3:g}: a nozzle of diameter "
                        f"{2 * nozzle_radius_m * 1e3:g} mm does not flow particles of mean diameter "
                        f"{mean_diameter_m * 1e3:.1f} mm (Beverloo needs D > 1.4 d = {d * 1e3:.1f} mm)")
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
        self._t_anchor = 0.0   # rate changes re-anchor the schedule
        self._n_anchor = 0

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

    def candidate(self, r, lift=0.0):
        """A random start position [m] for a particle of radius r in the nozzle disc, ``lift`` [m]
        above the nozzle exit (still inside the nozzle: it queues behind the particle below)."""
        rr = max(self.nozzle_radius - r, 0.0) * math.sqrt(self.rng.random())
        a = 2.0 * math.pi * self.rng.random()
        return np.array([rr * math.cos(a), rr * math.sin(a), self.nozzle_z + lift])

    def insert(self, t, pos, rad):
        """Place the particles due at time t that fit without overlap.

        Args:
            t: time [s]; pos (N, 3), rad (N,): particles present [m].
        Returns:
            list of (position (3,), velocity (3,), radius) of the new particles, in feed order.
        """
        out = []
        others_p = pos
        others_r = rad
        while self.fed < self.due(t):
            r = self.radii[self.fed]
            placed = None
            top = QUEUE_DEPTH * r
            dz = others_p[:, 2] - self.nozzle_z
            near = (dz > -(others_r + r)) & (dz < top + others_r + r)
            np_, nr = others_p[near], others_r[near]
            for k in range(INSERT_TRIES):
                c = self.candidate(r, lift=(k * QUEUE_LEVELS // INSERT_TRIES) * QUEUE_DEPTH * r / (QUEUE_LEVELS - 1))
                if len(nr) == 0 or np.all(np.sum((np_ - c) ** 2, axis=1) >= (nr + r) ** 2):
                    placed = c
                    break
            if placed is None:
                if not self._waiting:
                    self.delayed += 1
                    self._waiting = True
                break
            self._waiting = False
            v = np.array([0.0, 0.0, -self.speed])
            out.append((placed, v, r))
            others_p = np.vstack([others_p, placed[None, :]])
            others_r = np.append(others_r, r)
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
    xx, yy = np.meshgrid(g, g, indexing="ij")
    xy = np.column_stack([xx.ravel(), yy.ravel()])
    xy = xy[np.hypot(xy[:, 0], xy[:, 1]) < radius - s / 2 - rmax * gap_ratio]
    zs = np.arange(level_z + s / 2, level_z + level_height - s / 2 + 1e-12, s)
    sites = np.array([(x, y, z) for z in zs for x, y in xy]) if len(zs) and len(xy) else np.zeros((0, 3))
    if len(sites) < len(radii):
        raise FeedError(f"feed.mode = batch: the top level (radius {radius:g} m, height {level_height:g} m) "
                        f"holds {len(sites)} lattice sites of {s * 1e3:.1f} mm, fewer than the "
                        f"{len(radii)} particles of the package")
    sites = sites[:len(radii)]
    room = (s / 2 - radii)[:, None]          # >= rmax * gap_ratio > 0
    jitter = (rng.random((len(radii), 3)) * 2 - 1) * room * 0.9
    return sites + jitter
