"""Cell list + Verlet list against brute force."""

import numpy as np

from tsm_sim.geometry import ST_LEFT, ST_NORMAL
from tsm_sim.bundles import Particles, new_work
from tsm_sim.neighbours import brute_force_neighbours, build_neighbours, cell_grid, fill_rows, pack_rows, sort_rows


def _random_cloud(rng, n, box=0.3):
    pos = rng.random((n, 3)) * box
    rad = rng.choice([0.010, 0.012, 0.014, 0.016, 0.018], n)
    st = np.full(n, ST_NORMAL, dtype=np.int64)
    return pos, rad, st


def test_matches_brute_force(rng):
    pos, rad, st = _random_cloud(rng, 600)
    st[::17] = ST_LEFT  # particles that have left are never neighbours
    skin = 0.004
    nb, nbc = build_neighbours(pos, rad, st, len(rad), skin, rad.max(), 4)  # tiny width: forces growth
    ref = brute_force_neighbours(pos, rad, st, skin)
    for i in range(len(rad)):
        got = set(nb[i, : nbc[i]].tolist()) if st[i] < ST_LEFT else set()
        assert got == ref[i], i


def test_elongated_and_degenerate_boxes(rng):
    # all particles on a line (one cell thick in two dimensions) and a single particle
    n = 200
    pos = np.zeros((n, 3))
    pos[:, 2] = np.linspace(0, 2.0, n)
    rad = np.full(n, 0.006)
    st = np.zeros(n, dtype=np.int64)
    nb, nbc = build_neighbours(pos, rad, st, n, 0.001, 0.006, 8)
    ref = brute_force_neighbours(pos, rad, st, 0.001)
    assert all(set(nb[i, : nbc[i]].tolist()) == ref[i] for i in range(n))
    nb, nbc = build_neighbours(pos[:1], rad[:1], st[:1], 1, 0.001, 0.006, 8)
    assert nbc[0] == 0


def test_packed_rows_keep_each_rows_entries_in_order(rng):
    # the pair pass reads the list packed: row i's entries, in the fill's order, from nbs[i] to nbs[i + 1]
    n, skin = 500, 0.004
    pos, rad, st = _random_cloud(rng, n)
    st[::23] = ST_LEFT
    z3 = np.zeros((n, 3), order="F")
    p = Particles(
        np.asfortranarray(pos),
        z3,
        z3,
        z3,
        z3,
        z3,
        rad,
        np.ones(n),
        np.ones(n),
        np.ones(n),
        np.zeros(n, np.int64),
        st,
        np.arange(n, dtype=np.int64),
        np.zeros(n, np.int64),
    )
    cell, lo, dims = 2.0 * rad.max() + skin, np.empty(3), np.ones(3, np.int64)
    ncell = cell_grid(p.pos, st, n, cell, lo, dims)
    w = new_work(n, 32, ncell)
    sort_rows(p, w, n, cell, lo, dims, ncell)
    assert fill_rows(0, n, p, w, dims, skin) <= 32
    dense = [w.nb[i, : w.nbc[i]].copy() for i in range(n)]
    pack_rows(n, w)
    flat = w.nb.reshape(-1)
    assert w.nbs[0] == 0 and w.nbs[n] == sum(len(r) for r in dense) > 0
    for i in range(n):
        a, b = w.nbs[i], w.nbs[i + 1]
        assert np.array_equal(flat[a:b], dense[i]), i
        assert (w.nbi[a:b] == i).all(), i
