"""Neighbour search: a cell list feeding a Verlet list with a skin, O(N) and parallel over particles.

Particles are binned into cubic cells of edge >= 2 r_max + skin over the bounding box of the active
particles (counting sort, serial: a few ns per particle). Each particle then scans the 27 cells around
its own (parallel, race-free: particle i writes only row i) and keeps every active j != i with
|q_i - q_j| < r_i + r_j + skin. The list is full (each pair appears in both rows) so the force loop can
run in parallel without atomics. It stays valid while no particle has moved more than skin / 2 since the
build (the caller checks the displacement each step).
"""

import numpy as np
from numba import njit, prange

from .geometry import ST_LEFT


@njit(cache=True, inline="always")
def _cell_grid(pos, st, n, cell, lo, dims):
    """Fill lo (3,) with the active particles' lowest corner and dims (3,) with the cell counts per axis;
    returns the number of cells."""
    hi0 = hi1 = hi2 = -np.inf
    lo[0] = lo[1] = lo[2] = np.inf
    for i in range(n):
        if st[i] >= ST_LEFT:
            continue
        v = pos[i, 0]
        if v < lo[0]:
            lo[0] = v
        if v > hi0:
            hi0 = v
        v = pos[i, 1]
        if v < lo[1]:
            lo[1] = v
        if v > hi1:
            hi1 = v
        v = pos[i, 2]
        if v < lo[2]:
            lo[2] = v
        if v > hi2:
            hi2 = v
    for d in range(3):
        hd = hi0 if d == 0 else (hi1 if d == 1 else hi2)
        if hd >= lo[d]:
            dims[d] = max(1, int((hd - lo[d]) / cell) + 1)
        else:
            dims[d] = 1
            lo[d] = 0.0
    return dims[0] * dims[1] * dims[2]


@njit(cache=True, inline="always")
def _sort_cells(pos, st, n, cell, lo, dims, ncell, count, order, cidx, fill):
    """Counting sort into the grid of _cell_grid: count[:ncell + 1] = cell starts, order = particles by
    cell, cidx = cell of each particle (-1 inactive); fill (>= ncell) is scratch."""
    for c in range(ncell + 1):
        count[c] = 0
    for i in range(n):
        if st[i] >= ST_LEFT:
            cidx[i] = -1
            continue
        cx = min(int((pos[i, 0] - lo[0]) / cell), dims[0] - 1)
        cy = min(int((pos[i, 1] - lo[1]) / cell), dims[1] - 1)
        cz = min(int((pos[i, 2] - lo[2]) / cell), dims[2] - 1)
        c = (cz * dims[1] + cy) * dims[0] + cx
        cidx[i] = c
        count[c + 1] += 1
    for c in range(ncell):
        count[c + 1] += count[c]
    for c in range(ncell):
        fill[c] = count[c]
    for i in range(n):
        c = cidx[i]
        if c >= 0:
            order[fill[c]] = i
            fill[c] += 1


@njit(cache=True)
def bin_particles(pos, st, n, cell):
    """Counting sort of the active particles into cells of edge ``cell`` [m].

    Returns:
        (lo (3,), dims (3,), start (ncell+1,), order (n_active,), cidx (n,)) with cidx = -1 for inactive.
    """
    lo = np.empty(3)
    dims = np.ones(3, dtype=np.int64)
    ncell = _cell_grid(pos, st, n, cell, lo, dims)
    cidx = np.full(n, -1, dtype=np.int64)
    count = np.zeros(ncell + 1, dtype=np.int64)
    order = np.empty(n, dtype=np.int64)
    fill = np.empty(ncell, dtype=np.int64)
    _sort_cells(pos, st, n, cell, lo, dims, ncell, count, order, cidx, fill)
    return lo, dims, count, order[:count[ncell]], cidx


@njit(cache=True)
def bin_particles_into(pos, st, n, cell, lo, dims, count, order, cidx, fill):
    """bin_particles into given arrays (count and fill of capacity len(fill) cells, order and cidx (n,));
    returns the number of cells, or minus it when the capacity is too small (nothing sorted then)."""
    ncell = _cell_grid(pos, st, n, cell, lo, dims)
    if ncell > fill.shape[0] or ncell + 1 > count.shape[0]:
        return -ncell
    _sort_cells(pos, st, n, cell, lo, dims, ncell, count, order, cidx, fill)
    return ncell


@njit(cache=True, inline="always")
def _fill_row(i, pos, rad, cidx, dims, start, order, skin, nb, width):
    """Row i of the Verlet list (the first ``width`` entries); returns the row's full length."""
    c = cidx[i]
    cnt = 0
    if c >= 0:
        cx = c % dims[0]
        cy = (c // dims[0]) % dims[1]
        cz = c // (dims[0] * dims[1])
        xi = pos[i, 0]
        yi = pos[i, 1]
        zi = pos[i, 2]
        ri = rad[i] + skin
        for z in range(max(cz - 1, 0), min(cz + 2, dims[2])):
            for y in range(max(cy - 1, 0), min(cy + 2, dims[1])):
                for x in range(max(cx - 1, 0), min(cx + 2, dims[0])):
                    cc = (z * dims[1] + y) * dims[0] + x
                    for k in range(start[cc], start[cc + 1]):
                        j = order[k]
                        if j == i:
                            continue
                        dx = xi - pos[j, 0]
                        dy = yi - pos[j, 1]
                        dz = zi - pos[j, 2]
                        rc = ri + rad[j]
                        if dx * dx + dy * dy + dz * dz < rc * rc:
                            if cnt < width:
                                nb[i, cnt] = j
                            cnt += 1
    return cnt


@njit(cache=True, parallel=True)
def fill_neighbours(pos, rad, cidx, dims, start, order, n, skin, nb, nbc):
    """Row i of ``nb`` gets the neighbours of i; returns the largest row length needed."""
    width = nb.shape[1]
    for i in prange(n):
        nbc[i] = _fill_row(i, pos, rad, cidx, dims, start, order, skin, nb, width)
    need = 0
    for i in range(n):
        need = max(need, nbc[i])
    return need


@njit(cache=True)
def fill_neighbours_serial(pos, rad, cidx, dims, start, order, n, skin, nb, nbc):
    """fill_neighbours on the calling thread only (the same rows)."""
    width = nb.shape[1]
    need = 0
    for i in range(n):
        c = _fill_row(i, pos, rad, cidx, dims, start, order, skin, nb, width)
        nbc[i] = c
        need = max(need, c)
    return need


@njit(cache=True)
def build_neighbours(pos, rad, st, n, skin, rmax, width):
    """Verlet list for the first n particles: (nb (n, width') int32, nbc (n,)) with width' >= width.

    A row holds the neighbour indices of particle i in the order of the cell scan; int32 halves the list's
    memory traffic in the force loop.
    """
    cell = 2.0 * rmax + skin
    lo, dims, start, order, cidx = bin_particles(pos, st, n, cell)
    while True:
        nb = np.empty((n, width), dtype=np.int32)
        nbc = np.zeros(n, dtype=np.int64)
        need = fill_neighbours(pos, rad, cidx, dims, start, order, n, skin, nb, nbc)
        if need <= width:
            return nb, nbc
        width = max(2 * width, need + 8)


@njit(cache=True, inline="always")
def _mirror_row(i, nb, nbc, mate):
    for q in range(nbc[i]):
        mate[i, q] = -1
        j = nb[i, q]
        if j > i:
            for m in range(nbc[j]):
                if nb[j, m] == i:
                    mate[i, q] = m
                    break


@njit(cache=True, parallel=True)
def mirror_slots(nb, nbc, n):
    """mate[i, q] = the position of i in the row of j = nb[i, q] when j > i, else -1 (int32, nb's shape).

    The list is symmetric for every pair that can touch (|q_i - q_j| < r_i + r_j lies well inside the
    skin); a pair missing from j's row (a rounding tie at the skin's edge) keeps -1.
    """
    mate = np.full((n, nb.shape[1]), -1, dtype=np.int32)
    for i in prange(n):
        _mirror_row(i, nb, nbc, mate)
    return mate


@njit(cache=True)
def mirror_slots_into(nb, nbc, n, mate):
    """mirror_slots into ``mate`` (at least nb's shape) on the calling thread."""
    for i in range(n):
        _mirror_row(i, nb, nbc, mate)


def brute_force_neighbours(pos, rad, st, skin):
    """Reference O(N^2) neighbour sets (for tests): list of sets."""
    n = len(rad)
    act = st < ST_LEFT
    d = np.linalg.norm(pos[:, None, :] - pos[None, :, :], axis=2)
    rc = rad[:, None] + rad[None, :] + skin
    m = (d < rc) & act[:, None] & act[None, :]
    np.fill_diagonal(m, False)
    return [set(np.nonzero(m[i])[0].tolist()) for i in range(n)]
