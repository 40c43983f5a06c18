"""Vessel geometry in the vessel frame K_l (docs/model.md section 3; paper Eq. 13-16): the levels, decks,
outlets and lid, the mesh holes, and the particle states and events. The machine contacts on this
geometry (the deck models below, walls, outlets, lid; Eq. 17-21) are in tsm_sim.forces.

Levels are numbered from the bottom, level 1 first; arrays here are 0-based (``kk = level - 1``).
Level k spans z' in [z_k, z_k + H]. Its floor is the solid floor (level 1) or a square-mesh deck; its
ceiling is the underside of the deck above (solid: nothing rises through a deck) or, for the top level,
the lid with the central inlet. Its cylindrical wall of radius R_k is open at the outlets.

Box vessel (``geometry.shape = box``, for benchmarks against other DEM codes and for tests): one level,
an open-top box |x'| <= lx/2, |y'| <= ly/2, 0 <= z' <= lz with five plane walls (floor and four sides of
height lz); no decks, outlets, lid or inlet. A centre that crosses a wall plane is a numerical fault
(lost), as for the cylinder.

Deck models:
* ``reduced_hole`` (paper Eq. 14-16): the deck is a zero-thickness plane. A particle that touches it
  (centre less than r above the plane) passes if r < w and its centre lies within the central
  2 (w - b) of a 2 w hole along both x' and y'; it then keeps falling (state FALLING, no deck force)
  until its centre is r below the plane. Otherwise it is reflected by the wall contact law.
* ``geometric``: a zero-thickness plate whose solid part is the bars between the holes. Over a bar the
  contact is the face (normal +-z'). Over a hole the particle touches the hole's rim: each of the four
  edges within reach is a contact at the foot of the perpendicular (a hole's corners are reflex corners
  of the solid, so the nearest solid point seen from a hole always lies on an edge; a sphere in a hole
  corner touches both edges there). Particles rest in holes, wedge and block them.

The mesh is the square lattice of pitch p = 2w + g centred on the axis (a hole centred at x' = y' = 0),
with at most n_k = round(R_k / (2 w_k + g_k) + 1) holes per radius (Eq. 13). Only holes whose square
lies wholly inside the deck's mesh disc (radius min(R_(k-1), R_k)) are open; outside that disc the deck
is solid (the ledge of a stepped vessel).
"""

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

# columns of the per-level geometry table ``geo`` (M, GEO_SIZE)
G_Z = 0  # floor height z_k of the level [m]
G_R = 1  # wall radius R_k [m]
G_W = 2  # hole half-width w_k of the deck at the level's floor [m] (0: solid floor)
G_P = 3  # lattice pitch 2 w + g [m]
G_WR = 4  # reduced half-width w - b [m]
G_N = 5  # max hole index n_k - 1 (as float)
G_RM = 6  # radius of the mesh disc [m]
GEO_SIZE = 7

# particle states
ST_NORMAL = 0
ST_FALLING = 1  # passing through a deck (reduced-hole: committed; geometric: centre below the plane)
ST_LEFT = 2  # left through an outlet
ST_LOST = 3  # numerical fault: escaped the vessel

# event codes (first is no event)
EV_NONE = 0
EV_EXIT = 1
EV_CROSS = 2
EV_LOST_WALL = 3
EV_LOST_FLOOR = 4
EV_LOST_CEILING = 5
EV_LOST_DECK = 6
EV_LOST_LID = 7
EV_LOST_NAN = 8
LOST_REASONS = {
    EV_LOST_WALL: "crossed the vessel wall outside an outlet",
    EV_LOST_FLOOR: "went through the solid floor of level 1",
    EV_LOST_CEILING: "rose through the ceiling of its level",
    EV_LOST_DECK: "went through the solid part of a deck",
    EV_LOST_LID: "fell off the lid outside the vessel",
    EV_LOST_NAN: "has a NaN or infinite position or velocity",
}


@dataclass(frozen=True)
class Geometry:
    """Geometry of an M-level vessel, built from a validated Scene.

    Attributes:
        levels: M.
        z: floor heights z_k (M,) [m]; H: level height [m]; z_top: lid height z_M + H [m].
        radius: R_k (M,) [m]; half_width: w_k per level (M,) [m], 0 for level 1.
        bar: g_k (M,) [m]; clearance: b_k (M,) [m]; n_holes: n_k (M,) (Eq. 13).
        inlet_radius, outlet_height [m]; outlets: count; outlet_half_width: half angular width [rad].
        geometric: True for the geometric mesh model.
    """

    levels: int
    z: np.ndarray
    H: float
    z_top: float
    radius: np.ndarray
    half_width: np.ndarray
    bar: np.ndarray
    clearance: np.ndarray
    n_holes: np.ndarray
    mesh_radius: np.ndarray
    inlet_radius: float
    outlet_height: float
    outlets: int
    outlet_half_width: float
    geometric: bool
    shape: str = "cylinder"
    box: tuple = ()

    @classmethod
    def from_scene(cls, scene):
        """Build the geometry from a validated Scene (see tsm_sim.scene)."""
        if scene["geometry.shape"] == "box":
            return cls._box(scene)
        m = int(scene["geometry.levels"])
        radius = np.array(scene.radii_per_level(), dtype=np.float64)
        h0 = scene["geometry.base_height_m"]
        H = scene["geometry.level_height_m"]
        z = h0 + H * np.arange(m, dtype=np.float64)
        w = np.zeros(m)
        w[1:] = np.array(scene["mesh.half_width_mm"], dtype=np.float64) / 1000.0  # exact: 13.0 / 1000.0 == 0.013
        g = w / scene["mesh.w_over_g"]
        b = w * scene["mesh.clearance_ratio"]
        n = np.zeros(m, dtype=np.int64)
        n[1:] = np.round(radius[1:] / (2 * w[1:] + g[1:]) + 1).astype(np.int64)
        mesh_r = radius.copy()
        mesh_r[1:] = np.minimum(radius[1:], radius[:-1])
        return cls(
            levels=m,
            z=z,
            H=H,
            z_top=float(z[-1] + H),
            radius=radius,
            half_width=w,
            bar=g,
            clearance=b,
            n_holes=n,
            mesh_radius=mesh_r,
            inlet_radius=scene["geometry.inlet_radius_m"],
            outlet_height=scene["geometry.outlet_height_m"],
            outlets=int(scene["geometry.outlets_per_level"]),
            outlet_half_width=math.radians(scene["geometry.outlet_width_deg"]) / 2,
            geometric=scene["mesh.model"] == "geometric",
        )

    @classmethod
    def _box(cls, scene):
        """The box vessel: one level spanning z' in [0, lz], no deck, outlets or inlet contact.

        The cylinder-only fields keep harmless values: the radius of the circle around the footprint (for
        drawings), the scene's inlet and outlet sizes (the kernels ignore them for a box).
        """
        lx, ly, lz = (float(v) for v in scene["geometry.box_m"])
        zero = np.zeros(1)
        return cls(
            levels=1,
            z=zero.copy(),
            H=lz,
            z_top=lz,
            radius=np.array([math.hypot(lx, ly) / 2]),
            half_width=zero.copy(),
            bar=zero.copy(),
            clearance=zero.copy(),
            n_holes=np.zeros(1, dtype=np.int64),
            mesh_radius=np.array([math.hypot(lx, ly) / 2]),
            inlet_radius=scene["geometry.inlet_radius_m"],
            outlet_height=scene["geometry.outlet_height_m"],
            outlets=int(scene["geometry.outlets_per_level"]),
            outlet_half_width=math.radians(scene["geometry.outlet_width_deg"]) / 2,
            geometric=False,
            shape="box",
            box=(lx, ly, lz),
        )

    def table(self):
        """The per-level table ``geo`` (M, GEO_SIZE) read by the kernels."""
        geo = np.zeros((self.levels, GEO_SIZE))
        geo[:, G_Z] = self.z
        geo[:, G_R] = self.radius
        geo[:, G_W] = self.half_width
        geo[:, G_P] = 2 * self.half_width + self.bar
        geo[:, G_WR] = self.half_width - self.clearance
        geo[:, G_N] = self.n_holes - 1
        geo[:, G_RM] = self.mesh_radius
        return geo

    def target_level(self, radius):
        """Size class -> level that should keep it (1-based; docs/model.md section 4).

        Level k >= 2 keeps w_k <= r < w_(k+1) (w_(M+1) = infinity); level 1 gets r < w_2.
        """
        r = np.asarray(radius, dtype=np.float64)
        edges = self.half_width[1:]  # w_2 .. w_M, increasing
        return (np.searchsorted(edges, r, side="right") + 1).astype(np.int64)


@njit(cache=True, inline="always")
def hole_at(x, y, geo, kk):
    """Nearest hole of deck ``kk`` to (x', y') and whether it is open.

    Returns:
        (open, dx, dy): dx, dy = offset of the point from the hole centre [m].
    """
    p = geo[kk, G_P]
    w = geo[kk, G_W]
    i = math.floor(x / p + 0.5)
    j = math.floor(y / p + 0.5)
    dx = x - i * p
    dy = y - j * p
    nmax = geo[kk, G_N]
    if abs(i) > nmax or abs(j) > nmax:
        return False, dx, dy
    ex = abs(i) * p + w
    ey = abs(j) * p + w
    rm = geo[kk, G_RM]
    return ex * ex + ey * ey <= rm * rm, dx, dy


@njit(cache=True, inline="always")
def hole_passes(x, y, r, geo, kk):
    """Paper Eq. 14-16: may a particle of radius r [m] centred over (x', y') [m] pass deck kk?"""
    if kk == 0 or r >= geo[kk, G_W]:
        return False
    ok, dx, dy = hole_at(x, y, geo, kk)
    wr = geo[kk, G_WR]
    return ok and abs(dx) < wr and abs(dy) < wr


@njit(cache=True)
def reduced_hole_passes(x, y, r, geo, kk):
    """:func:`hole_passes` as a called function: the machine contacts' general path calls it, compiled once."""
    return hole_passes(x, y, r, geo, kk)
