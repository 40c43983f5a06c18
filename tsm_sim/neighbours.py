"""Neighbour search: rows sorted in space, then a half Verlet list (j > i) with a skin; O(N).

At a build, the active particles are binned into cubic cells of edge >= 2 r_max + skin over their
bounding box (a counting sort), and the rows of every particle array are permuted into cell order
(:func:`sort_rows`; particles that have left go last). Sorted rows make the pairs of a row close in
memory, and make a block of consecutive rows a compact region of space, so that the thread team
(tsm_sim.team) has few pairs across its blocks. Row i then scans its own cell from row i + 1 on and the
neighbouring cells of higher index (a lower cell holds only lower rows), and keeps each active j > i
with |q_i - q_j| < r_i + r_j + skin (:func:`fill_half_row`). The list is half: each pair
once, its force added to both particles (Newton's third law, tsm_sim.integrate). The rows are then
packed end to end (:func:`pack_rows`), so that the pair pass runs over the list's entries as one loop,
not a loop per row. The list stays valid while no particle has moved more than skin / 2 since the build
(the caller checks the displacement each step).
"""

import numpy as np
from numba import njit

from .bundles import Particles, unowned_particles, unowned_work
from .geometry import ST_LEFT


@njit(cache=True, inline="always")
def cell_grid(pos, st, n, cell, lo, dims):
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
def _permute3(a, order, lo, hi, tmp):
    """Rows [lo, hi) of a take the rows order[lo:hi] of a (a permutation of [lo, hi))."""
    for k in range(lo, hi):
        j = order[k]
        tmp[k, 0] = a[j, 0]
        tmp[k, 1] = a[j, 1]
        tmp[k, 2] = a[j, 2]
    for k in range(lo, hi):
        a[k, 0] = tmp[k, 0]
        a[k, 1] = tmp[k, 1]
        a[k, 2] = tmp[k, 2]


@njit(cache=True, inline="always")
def _permute1(a, order, lo, hi, tmp):
    for k in range(lo, hi):
        tmp[k] = a[order[k]]
    for k in range(lo, hi):
        a[k] = tmp[k]


@njit(cache=True)
def sort_rows(p, w, n, cell, lo, dims, ncell):
    """Counting sort of the rows into cell order (particles that have left go last), applied to every
    array of the Particles bundle ``p`` and to the per-row arrays of ``w`` that live across a build (the
    overlap record and the velocities the forces see), in place.

    Afterwards w.cstart[c] .. w.cstart[c + 1] are the rows of cell c and w.cidx[i] is the cell of row i
    (-1 for a particle that has left). Needs ncell <= len(w.cfill).
    """
    pos, st = p.pos, p.st
    count, fill, cidx, order = w.cstart, w.cfill, w.cidx, w.corder
    for c in range(ncell + 1):  # loops, not slice assignments: those compile numba's shape-error path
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
    gone = count[ncell]
    for i in range(n):
        c = cidx[i]
        if c >= 0:
            order[fill[c]] = i
            fill[c] += 1
        else:
            order[gone] = i
            gone += 1
    # rows that keep their place are not moved: between two builds few particles change cell, so the
    # permutation is the identity outside a short range [lo, hi) (new particles join the top's cells,
    # which come last in cell order)
    first = 0
    while first < n and order[first] == first:
        first += 1
    last = n
    while last > first and order[last - 1] == last - 1:
        last -= 1
    t3, t1, ti = w.swap3, w.swap1, w.swapi
    for a in (p.pos, p.vel, p.omg, p.frc, p.trq, p.prev):
        _permute3(a, order, first, last, t3)
    for a in (w.veval.T, w.weval.T):  # column-major views; the fields above are too, except below 2 rows
        _permute3(a, order, first, last, t3)
    for a in (p.rad, p.mass, p.imass, p.inv_i, w.ovl):
        _permute1(a, order, first, last, t1)
    for a in (p.lev, p.st, p.pid, p.cls):
        _permute1(a, order, first, last, ti)
    # the cell of each sorted row (from the rows' old cells: O(rows), not O(cells))
    _permute1(cidx, order, first, last, ti)


@njit(cache=True, inline="always")
def fill_half_row(i, pos, rad, cidx, dims, cstart, skin, nb, width):
    """Row i of the half list (neighbours j > i, the first ``width`` of them into nb[i]) over rows sorted
    by :func:`sort_rows`; returns (the row's full length, its largest j or -1)."""
    c = cidx[i]
    cnt = 0
    jmax = -1
    if c < 0:
        return cnt, jmax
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
                if cc < c:
                    continue  # a lower cell holds only rows below i
                for j in range(max(cstart[cc], i + 1), cstart[cc + 1]):
                    dx = xi - pos[j, 0]
                    dy = yi - pos[j, 1]
                    dz = zi - pos[j, 2]
                    rc = ri + rad[j]
                    if dx * dx + dy * dy + dz * dz < rc * rc:
                        if cnt < width:
                            nb[i, cnt] = j
                        cnt += 1
                        if j > jmax:
                            jmax = j
    return cnt, jmax


@njit(cache=True)
def fill_rows(lo, hi, p, w, dims, skin):
    """Rows [lo, hi) of the half list into w.nb, w.nbc, w.nbmax; returns the longest row's length."""
    p, w = unowned_particles(p), unowned_work(w)
    nb = w.nb
    width = nb.shape[1]
    need = 0
    for i in range(lo, hi):
        cnt, jmax = fill_half_row(i, p.pos, p.rad, w.cidx, dims, w.cstart, skin, nb, width)
        w.nbc[i] = cnt
        w.nbmax[i] = jmax
        need = max(need, cnt)
    return need


@njit(cache=True)
def pack_rows(n, w):
    """The half list's rows packed end to end, for the pair pass to run over as one loop: the fill leaves
    row i's entries at w.nb[i, :nbc[i]]; after this the list's entries, row by row and each row's in order,
    lie at the front of w.nb's memory (row i's from w.nbs[i] to w.nbs[i + 1]), w.nbi holding each entry's
    row. Each row moves to a place no later than its own, so the move reads nothing it has overwritten."""
    w = unowned_work(w)
    width = w.nb.shape[1]
    flat = w.nb.reshape(w.nb.size)
    nbs, nbi, nbc = w.nbs, w.nbi, w.nbc
    e = 0
    for i in range(n):
        nbs[i] = e
        src = i * width
        for q in range(nbc[i]):
            flat[e] = flat[src + q]
            nbi[e] = i
            e += 1
    nbs[n] = e


# ----------------------------------------------------------------------------- for tests and benchmarks


def fill_list(p, w, n, dims, skin):
    """The half list of rows [0, n) as a build leaves it for the pair pass: filled (:func:`fill_rows`) and,
    when every row fits w's width, packed (:func:`pack_rows`). Returns the longest row's length."""
    need = fill_rows(0, n, p, w, dims, skin)
    if need <= w.nb.shape[1]:
        pack_rows(n, w)
    return need


def build_neighbours(pos, rad, st, n, skin, rmax, width):
    """The full neighbour list of the first n particles in their given order, from the kernels' own
    sort and packed half list (each half entry mirrored): (nb (n, width') int32, nbc (n,)), for tests.

    The arrays given are not changed (the sort runs on copies).
    """
    from .bundles import new_work

    pos = np.array(pos[:n], dtype=np.float64, order="F")
    rad, st = np.array(rad[:n], dtype=np.float64), np.array(st[:n])
    z3 = np.zeros((n, 3), order="F")
    z1 = np.zeros(n)
    p = Particles(
        pos,
        z3.copy(order="F"),
        z3.copy(order="F"),
        z3.copy(order="F"),
        z3.copy(order="F"),
        z3.copy(order="F"),
        rad,
        z1.copy(),
        z1.copy(),
        z1.copy(),
        np.zeros(n, np.int64),
        st,
        np.arange(n, dtype=np.int64),
        np.zeros(n, np.int64),
    )
    cell = 2.0 * rmax + skin
    lo, dims = np.empty(3), np.ones(3, np.int64)
    ncell = cell_grid(pos, st, n, cell, lo, dims) if n else 1
    width = max(int(width), 1)
    while True:
        w = new_work(n, width, ncell)
        if n:
            sort_rows(p, w, n, cell, lo, dims, ncell)
        need = fill_list(p, w, n, dims, skin) if n else 0  # read as the pair pass reads it: packed
        if need <= width:
            break
        width = need
    rows = [[] for _ in range(n)]
    flat = w.nb.reshape(-1)
    for e in range(w.nbs[n]):
        i, j = int(w.nbi[e]), int(flat[e])
        a, b = int(p.pid[i]), int(p.pid[j])
        rows[a].append(b)
        rows[b].append(a)
    full = max([len(r) for r in rows] + [1])
    nb = np.zeros((n, full), np.int32)
    nbc = np.zeros(n, np.int64)
    for i, r in enumerate(rows):
        nb[i, : len(r)] = r
        nbc[i] = len(r)
    return nb, nbc


def brute_force_neighbours(pos, rad, st, skin):
    """Reference O(N^2) neighbour sets (for tests): list of sets."""
    n = len(rad)
    act = st < ST_LEFT
    d = np.linalg.norm(pos[:, None, :] - pos[None, :, :], axis=2)
    rc = rad[:, None] + rad[None, :] + skin
    m = (d < rc) & act[:, None] & act[None, :]
    np.fill_diagonal(m, False)
    return [set(np.nonzero(m[i])[0].tolist()) for i in range(n)]
