"""Cell list + Verlet list against brute force."""

import numpy as np

from tsm_sim.geometry import ST_LEFT, ST_NORMAL
from tsm_sim.neighbours import brute_force_neighbours, build_neighbours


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
