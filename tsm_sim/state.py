"""Particle state, struct-of-arrays: one contiguous float64/int64 array per field; the (N, 3) fields are
column-major (Fortran order), so each of their components is contiguous too.

Only particles still in the machine are held (the working set); a particle that leaves or is lost is
dropped at the next compaction, and its id, radius and fate stay in the simulator's records.
"""

from dataclasses import dataclass, field, fields

import numpy as np

from .bundles import Particles
from .geometry import ST_LEFT, ST_NORMAL


def kernel_layout(a):
    """``a`` in the layout the kernels take: (N, 3) column-major, (N,) contiguous; ``a`` itself when it
    is already."""
    if a.ndim == 2:
        return a if a.flags.f_contiguous else np.asfortranarray(a)
    return a if a.flags.c_contiguous else np.ascontiguousarray(a)


@dataclass
class ParticleState:
    """Working arrays for N particles (all inertial frame K_g).

    Attributes:
        pos (N, 3) [m]; vel (N, 3) [m/s]; omg (N, 3) angular velocity [rad/s];
        frc (N, 3) [N] and trq (N, 3) [N m] at the current positions (velocity Verlet);
        prev (N, 3) [m]: position one step earlier (position Verlet);
        rad (N,) [m]; mass (N,) [kg]; imass (N,) 1/mass [1/kg]; inv_i (N,) 1/I with I = 2/5 m r^2
        [1/(kg m^2)];
        lev (N,) level index, 0-based; st (N,) state (tsm_sim.geometry.ST_*); pid (N,) particle id;
        cls (N,) target level, 1-based (size class).
    """

    pos: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), order="F"))
    vel: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), order="F"))
    omg: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), order="F"))
    frc: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), order="F"))
    trq: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), order="F"))
    prev: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), order="F"))
    rad: np.ndarray = field(default_factory=lambda: np.zeros(0))
    mass: np.ndarray = field(default_factory=lambda: np.zeros(0))
    imass: np.ndarray = field(default_factory=lambda: np.zeros(0))
    inv_i: np.ndarray = field(default_factory=lambda: np.zeros(0))
    lev: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    st: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    pid: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    cls: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    def __len__(self):
        return len(self.rad)

    def particles(self):
        """The kernels' Particles bundle over these arrays (the same arrays: the kernels change them).
        A field that a caller replaced with an array of another layout is put back in the kernels' layout
        first (one compiled variant of each kernel)."""
        for name in FIELDS:
            a = getattr(self, name)
            b = kernel_layout(a)
            if b is not a:
                setattr(self, name, b)
        return Particles(*(getattr(self, name) for name in FIELDS))

    def append(self, pos, vel, rad, density, level, cls, pid, dt, gravity):
        """Add particles at rest in spin. pos, vel (k, 3); rad (k,) [m]; density [kg/m^3];
        level (k,) 0-based; cls (k,) 1-based target level; pid (k,); dt [s] and gravity [m/s^2]
        seed ``prev`` (see reset_prev)."""
        pos = np.atleast_2d(np.asarray(pos, dtype=np.float64))
        vel = np.atleast_2d(np.asarray(vel, dtype=np.float64))
        rad = np.asarray(rad, dtype=np.float64).reshape(-1)
        mass = density * 4.0 / 3.0 * np.pi * rad**3
        k = len(rad)
        # what each field gains: arrays of k rows, or one value for every new row
        new = dict(
            pos=pos,
            vel=vel,
            omg=0.0,
            frc=0.0,
            trq=0.0,
            prev=self._history(pos, vel, dt, gravity),
            rad=rad,
            mass=mass,
            imass=1.0 / mass,
            inv_i=1.0 / (0.4 * mass * rad**2),
            lev=np.asarray(level, dtype=np.int64),
            st=ST_NORMAL,
            pid=np.asarray(pid, dtype=np.int64).reshape(-1),
            cls=np.asarray(cls, dtype=np.int64).reshape(-1),
        )
        n = len(self)
        for name in FIELDS:
            old = getattr(self, name)
            grown = np.empty((n + k,) + old.shape[1:], old.dtype, order="F")
            grown[:n] = old
            grown[n:] = new[name]
            setattr(self, name, grown)

    def compact(self):
        """Drop particles that have left or are lost; returns how many were dropped."""
        keep = self.st < ST_LEFT
        dropped = int(len(keep) - keep.sum())
        if dropped:
            for name in FIELDS:
                setattr(self, name, _kept_rows(getattr(self, name), keep, len(keep) - dropped))
        return dropped

    @staticmethod
    def _history(pos, vel, dt, gravity):
        """Position one step back, x - h v + h^2/2 g: position Verlet then follows a free flight exactly."""
        prev = pos - dt * vel
        prev[:, 2] -= 0.5 * dt * dt * gravity
        return prev

    def reset_prev(self, dt, gravity):
        """Re-seed the position-Verlet history (at the start and after a time-step change)."""
        self.prev = kernel_layout(self._history(self.pos, self.vel, dt, gravity))


# the fields in their order, which is the kernels' Particles bundle's
FIELDS = tuple(f.name for f in fields(ParticleState))
assert FIELDS == Particles._fields


def _kept_rows(a, keep, k):
    """The k rows of ``a`` where ``keep`` holds, in the kernels' layout. An (N, 3) column-major array is
    taken column by column: numpy's boolean index of its rows is several times slower."""
    if a.ndim == 1:
        return kernel_layout(a[keep])
    out = np.empty((k,) + a.shape[1:], a.dtype, order="F")
    for c in range(a.shape[1]):
        out[:, c] = a[:, c][keep]
    return out
