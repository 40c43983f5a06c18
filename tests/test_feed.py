"""Tests of tsm_sim.feed: the paper's package, Beverloo scaling, continuous feeder, batch fill;
and a short continuous run of the paper's scene through the Simulator (docs/model.md section 4)."""

import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np
import pytest

from tsm_sim.feed import (
    PAPER_NOZZLE_RADIUS,
    PAPER_RATE,
    ContinuousFeeder,
    FeedError,
    batch_positions,
    beverloo_rate,
    package_radii,
)
from tsm_sim import feed as feed_module
from tsm_sim.scene import Scene
from tsm_sim.geometry import ST_LEFT, ST_NORMAL

ROOT = Path(__file__).resolve().parents[1]
PAPER_RADII = np.array([10.0, 12.0, 14.0, 16.0, 18.0]) / 1000.0  # as the simulator converts mm
PAPER_COUNTS = [1210, 832, 611, 467, 363]
# a crowded exit may queue the new particle up to this many radii higher inside the nozzle (feed.py)
QUEUE_DEPTH = getattr(feed_module, "QUEUE_DEPTH", 0.0)


def _counts_by_radius(radii, classes=PAPER_RADII):
    radii = np.asarray(radii)
    return [int(np.count_nonzero(radii == r)) for r in classes]


def _max_overlap_ratio(pos, rad):
    """Largest (r_i + r_j - d_ij) / min(r_i, r_j) over all pairs (negative: no contact)."""
    pos = np.asarray(pos, dtype=np.float64)
    rad = np.asarray(rad, dtype=np.float64)
    if len(rad) < 2:
        return -np.inf
    d = np.linalg.norm(pos[:, None, :] - pos[None, :, :], axis=2)
    ov = (rad[:, None] + rad[None, :] - d) / np.minimum(rad[:, None], rad[None, :])
    iu = np.triu_indices(len(rad), 1)
    return float(ov[iu].max())


def _min_gap(pos, rad):
    """Smallest d_ij - r_i - r_j over all pairs [m]."""
    pos = np.asarray(pos, dtype=np.float64)
    rad = np.asarray(rad, dtype=np.float64)
    d = np.linalg.norm(pos[:, None, :] - pos[None, :, :], axis=2)
    gap = d - rad[:, None] - rad[None, :]
    iu = np.triu_indices(len(rad), 1)
    return float(gap[iu].min())


# ----------------------------------------------------------------------------- package


def test_package_has_the_papers_exact_counts():
    deck = package_radii(PAPER_RADII, PAPER_COUNTS, np.random.default_rng(1))
    assert deck.shape == (3483,)
    assert _counts_by_radius(deck) == PAPER_COUNTS
    assert set(np.unique(deck).tolist()) == set(PAPER_RADII.tolist())


def test_package_order_depends_on_seed_and_is_reproducible():
    a = package_radii(PAPER_RADII, PAPER_COUNTS, np.random.default_rng(7))
    b = package_radii(PAPER_RADII, PAPER_COUNTS, np.random.default_rng(7))
    c = package_radii(PAPER_RADII, PAPER_COUNTS, np.random.default_rng(8))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert _counts_by_radius(c) == PAPER_COUNTS
    # shuffled, not sorted by class
    assert not np.array_equal(a, np.sort(a))
    # the first particles already mix the classes (a sorted deck would start with 1210 x 10 mm)
    assert len(np.unique(a[:50])) >= 3


def test_package_with_zero_count_class():
    deck = package_radii([0.01, 0.02], [3, 0], np.random.default_rng(0))
    np.testing.assert_array_equal(deck, [0.01, 0.01, 0.01])


# ----------------------------------------------------------------------------- Beverloo


@pytest.mark.parametrize("d_mean", [0.010, 0.0266, 0.030])
def test_beverloo_anchor_is_147_at_30mm(d_mean):
    assert beverloo_rate(0.030, d_mean) == pytest.approx(147.0, rel=1e-12)
    assert PAPER_RATE == 147.0 and PAPER_NOZZLE_RADIUS == 0.030


@pytest.mark.parametrize("radius", [0.02, 0.025, 0.04, 0.06, 0.1])
def test_beverloo_scaling_matches_formula(radius):
    d = 0.0266
    expected = 147.0 * ((2 * radius - 1.4 * d) / (0.060 - 1.4 * d)) ** 2.5
    assert beverloo_rate(radius, d) == pytest.approx(expected, rel=1e-12)


def test_beverloo_monotonic_and_exponent():
    d = 0.02
    rates = [beverloo_rate(r, d) for r in (0.016, 0.02, 0.03, 0.05, 0.08)]
    assert all(a < b for a, b in zip(rates, rates[1:]))
    # doubling the free opening D - 1.4 d multiplies the rate by 2^2.5
    d30 = 0.060 - 1.4 * d  # 0.032
    r2 = (2 * d30 + 1.4 * d) / 2  # nozzle radius with twice the free opening
    assert beverloo_rate(r2, d) == pytest.approx(147.0 * 2**2.5, rel=1e-12)


@pytest.mark.parametrize("radius,d", [(0.7, 1.0), (0.0069, 0.010), (0.005, 0.010), (0.0, 0.01), (0.010, 0.02)])
def test_beverloo_refuses_nozzle_too_small(radius, d):
    # D = 2 radius <= 1.4 d ((0.7, 1.0) is exactly D = 1.4 d in floating point)
    assert 2 * radius <= 1.4 * d
    with pytest.raises(FeedError, match="1.4 d"):
        beverloo_rate(radius, d)


def test_beverloo_just_above_limit_is_positive_and_small():
    d = 0.01
    r = 0.7 * d + 1e-5
    rate = beverloo_rate(r, d)
    assert 0 < rate < 1e-3
    assert isinstance(FeedError("x"), ValueError)


# ----------------------------------------------------------------------------- continuous feeder


def _feeder(n=40, rate=100.0, radius=0.03, z=1.1, speed=2.0, seed=3, radii=None):
    if radii is None:
        radii = package_radii(PAPER_RADII, [n // 5] * 5, np.random.default_rng(seed))
    return ContinuousFeeder(
        np.asarray(radii, dtype=np.float64), rate, radius, z, speed, np.random.default_rng(seed + 100)
    )


def test_schedule_due_and_next_due_time():
    f = _feeder(n=10, rate=147.0)
    assert f.due(0.0) == 0
    assert f.next_due_time() == pytest.approx(1 / 147.0)
    assert f.due(1 / 147.0 - 1e-6) == 0
    assert f.due(1 / 147.0) == 1
    assert f.due(0.05) == math.floor(0.05 * 147)
    assert f.due(100.0) == 10  # never more than the package
    assert f.due(-1.0) == 0
    assert not f.exhausted


def test_positions_in_nozzle_disc_and_velocity_straight_down():
    R, z, speed = 0.03, 1.15, 1.98
    radii = np.array([0.010, 0.012, 0.014, 0.016, 0.018] * 60)
    f = _feeder(radius=R, z=z, speed=speed, radii=radii, rate=200.0)
    placed = []
    pos = np.zeros((0, 3))
    rad = np.zeros(0)
    t = 0.0
    while not f.exhausted:
        t += 1 / 200.0
        new = f.insert(t, pos, rad)
        placed.extend(new)
        # the particles move far away before the next insertion: space is always free
        pos, rad = np.zeros((0, 3)), np.zeros(0)
    assert f.fed == len(radii) == len(placed)
    assert f.delayed == 0
    assert f.next_due_time() == math.inf
    rr = []
    for k, (p, v, r) in enumerate(placed):
        assert r == radii[k]  # feed order = package order
        assert p.shape == (3,) and v.shape == (3,)
        assert p[2] == pytest.approx(z, abs=1e-15)
        rho = math.hypot(p[0], p[1])
        assert rho <= R - r + 1e-12  # centre at least r inside the rim
        rr.append(rho / (R - r))
        np.testing.assert_allclose(v, [0.0, 0.0, -speed], atol=0, rtol=0)
    rr = np.array(rr)
    # uniform in the disc: P(rho < (R - r) / sqrt 2) = 1/2, and the disc is filled to its edge
    assert 0.35 < np.mean(rr < 1 / math.sqrt(2)) < 0.65
    assert rr.max() > 0.9
    ang = np.array([math.atan2(p[1], p[0]) for p, _, _ in placed])
    assert np.mean(ang > 0) == pytest.approx(0.5, abs=0.15)


def test_fully_blocked_nozzle_waits_and_counts_one_delay():
    f = _feeder(rate=100.0, radius=0.03, z=1.0)
    # a huge particle filling the nozzle exit and the nozzle above it
    block_p = np.array([[0.0, 0.0, 1.05]])
    block_r = np.array([0.2])
    for k in range(5):
        assert f.insert(0.1 + 0.001 * k, block_p, block_r) == []
    assert f.fed == 0
    assert f.due(0.104) == 10
    assert f.delayed == 1  # one insertion delayed, not one per retry
    # free space: everything due comes in at once, without overlapping each other
    new = []
    pos, rad = np.zeros((0, 3)), np.zeros(0)
    for _ in range(200):
        if f.fed >= f.due(0.105):
            break
        got = f.insert(0.105, pos, rad)
        if len(got) > 1:  # placed together: never overlapping each other
            assert _min_gap(np.array([g[0] for g in got]), np.array([g[2] for g in got])) >= -1e-12
        new.extend(got)
        pos, rad = np.zeros((0, 3)), np.zeros(0)  # they drop away before the next try
    assert f.fed == f.due(0.105) == 10
    assert len(new) == 10


def test_a_particle_that_has_left_does_not_block_the_nozzle():
    # the same blocker as above, once in the machine and once with a state past ST_LEFT (it has left
    # through an outlet and waits for the next compaction): only the first blocks
    block_p = np.array([[0.0, 0.0, 1.05], [0.5, 0.5, 0.0]])
    block_r = np.array([0.2, 0.01])
    f = _feeder(rate=100.0, radius=0.03, z=1.0)
    assert f.insert(0.0101, block_p, block_r, np.array([ST_NORMAL, ST_NORMAL])) == []
    assert f.delayed == 1
    g = _feeder(rate=100.0, radius=0.03, z=1.0)
    got = g.insert(0.0101, block_p, block_r, np.array([ST_LEFT, ST_NORMAL]))
    assert len(got) == 1 and g.delayed == 0
    # and it lies where the blocker was: the blocker alone was in the way
    p, _, r = got[0]
    assert math.dist(p, block_p[0]) < block_r[0] + r


def test_crowded_nozzle_never_overlaps_and_catches_up():
    R, z = 0.03, 1.0
    rng = np.random.default_rng(11)
    f = _feeder(n=100, rate=500.0, radius=R, z=z, seed=5)
    # existing particles crowded around the nozzle exit, some of them overlapping its plane
    ex_r = rng.choice(PAPER_RADII, 12)
    ex_p = np.column_stack(
        [rng.uniform(-0.04, 0.04, 12), rng.uniform(-0.04, 0.04, 12), z + rng.uniform(-0.03, 0.03, 12)]
    )
    t = 0.1  # 50 due
    assert f.due(t) == 50
    new = f.insert(t, ex_p, ex_r)
    # a 30 mm nozzle disc cannot take 50 particles at once: most wait
    assert 0 <= len(new) < 50
    assert f.fed == len(new)
    assert f.delayed == 1
    if new:
        np_ = np.array([n[0] for n in new])
        nr = np.array([n[2] for n in new])
        # no overlap with the existing particles
        d = np.linalg.norm(np_[:, None, :] - ex_p[None, :, :], axis=2)
        assert np.all(d >= nr[:, None] + ex_r[None, :] - 1e-12)
        # nor among the new ones
        if len(new) > 1:
            assert _min_gap(np_, nr) >= -1e-12
        np.testing.assert_array_equal(nr, f.radii[: len(new)])
        assert np.all(np_[:, 2] >= z - 1e-12) and np.all(np_[:, 2] <= z + QUEUE_DEPTH * nr + 1e-12)
        assert np.all(np.hypot(np_[:, 0], np_[:, 1]) <= R - nr + 1e-12)

    # keep the crowd in place and add what was placed: whatever is inserted never overlaps anything
    all_p = np.vstack([ex_p] + [n[0][None, :] for n in new])
    all_r = np.concatenate([ex_r, [n[2] for n in new]])
    more = f.insert(t + 0.001, all_p, all_r)
    if more:
        all_p2 = np.vstack([all_p] + [n[0][None, :] for n in more])
        all_r2 = np.concatenate([all_r, [n[2] for n in more]])
        assert _min_gap(all_p2, all_r2) >= -1e-12

    # space becomes free (everything falls away between tries): the number fed catches up with due(t)
    tt = t + 0.002
    for _ in range(500):
        if f.fed >= f.due(tt):
            break
        f.insert(tt, np.zeros((0, 3)), np.zeros(0))
    assert f.fed == f.due(tt) == 51
    assert f.delayed >= 1


def _reference_insert(f, rng, t, pos, rad):
    """The feeder's rule written one try at a time: each try draws its two uniforms from rng, the first
    try that overlaps nothing is taken, a particle none of whose tries fits waits (and those behind it)."""
    out = []
    fed = f.fed
    while fed < f.due(t):
        r = f.radii[fed]
        placed = None
        for k in range(feed_module.INSERT_TRIES):
            lift = (
                (k * feed_module.QUEUE_LEVELS // feed_module.INSERT_TRIES)
                * QUEUE_DEPTH
                * r
                / (feed_module.QUEUE_LEVELS - 1)
            )
            rr = max(f.nozzle_radius - r, 0.0) * math.sqrt(rng.random())
            a = 2.0 * math.pi * rng.random()
            c = np.array([rr * math.cos(a), rr * math.sin(a), f.nozzle_z + lift])
            if len(rad) == 0 or np.all(np.sum((pos - c) ** 2, axis=1) >= (rad + r) ** 2):
                placed = c
                break
        if placed is None:
            break
        out.append((placed, r))
        pos = np.vstack([pos, placed[None, :]])
        rad = np.append(rad, r)
        fed += 1
    return out


def test_candidate_search_equals_one_try_at_a_time():
    """The feeder tests its tries together; the positions it takes, and what it draws from the random
    stream, are those of the rule applied one try at a time (bit for bit)."""
    R, z = 0.03, 1.0
    crowd = np.random.default_rng(3)
    f = _feeder(n=200, rate=500.0, radius=R, z=z, seed=9)
    ref_rng = np.random.default_rng(9 + 100)  # the generator _feeder gives the feeder
    t, placed_any, waited = 0.0, 0, 0
    for step in range(40):
        t += 0.01
        n_crowd = int(crowd.integers(0, 14))
        ex_r = crowd.choice(PAPER_RADII, n_crowd)
        ex_p = np.column_stack(
            [
                crowd.uniform(-0.04, 0.04, n_crowd),
                crowd.uniform(-0.04, 0.04, n_crowd),
                z + crowd.uniform(-0.03, 0.1, n_crowd),
            ]
        )
        fed0 = f.fed
        want = _reference_insert(f, ref_rng, t, ex_p, ex_r)
        got = f.insert(t, ex_p, ex_r)
        assert len(got) == len(want) == f.fed - fed0
        for (gp, gv, gr), (wp, wr) in zip(got, want):
            assert gr == wr
            np.testing.assert_array_equal(gp, wp)
        placed_any += len(got)
        waited += f.fed < f.due(t)
        # the two streams stand at the same draw
        assert f.candidate(0.01)[0] == _reference_insert_draw(ref_rng, f, 0.01)
    assert placed_any > 20 and waited > 5  # both branches exercised


def _reference_insert_draw(rng, f, r):
    rr = max(f.nozzle_radius - r, 0.0) * math.sqrt(rng.random())
    a = 2.0 * math.pi * rng.random()
    return rr * math.cos(a)


def test_crowd_above_and_below_the_exit_never_overlapped():
    """Particles may sit above the nozzle exit too (queued in the nozzle, or bounced up the feed tube)."""
    R, z = 0.03, 1.0
    for seed in range(20):
        rng = np.random.default_rng(seed)
        f = _feeder(n=50, rate=1000.0, radius=R, z=z, seed=seed)
        ex_r = rng.choice(PAPER_RADII, 6)
        ex_p = np.column_stack(
            [rng.uniform(-0.03, 0.03, 6), rng.uniform(-0.03, 0.03, 6), z + rng.uniform(-0.05, 0.07, 6)]
        )
        new = f.insert(0.05, ex_p, ex_r)
        for p, v, r in new:
            d = np.linalg.norm(ex_p - p, axis=1)
            assert np.all(d >= ex_r + r - 1e-12), f"seed {seed}: new particle overlaps an existing one"
            assert z - 1e-12 <= p[2] <= z + QUEUE_DEPTH * r + 1e-12  # at the exit or queued inside the nozzle
            assert math.hypot(p[0], p[1]) <= R - r + 1e-12
        if len(new) > 1:
            assert _min_gap(np.array([n[0] for n in new]), np.array([n[2] for n in new])) >= -1e-12


def test_particle_high_above_exit_is_not_overlapped():
    """Minimal case: the exit is blocked by A just below it, so the new particle (r = 10 mm) can only
    queue higher in the nozzle, where B (r = 30 mm, 45 mm above the exit) is. B must be seen: the new
    particle waits (or, with a deeper queue, goes above B), never overlapping it."""
    z = 1.0
    f = ContinuousFeeder(np.full(5, 0.01), 100.0, 0.015, z, 2.0, np.random.default_rng(0))
    pos = np.array(
        [
            [0.0, 0.0, z - 0.02],  # A: covers the exit, clear from 16 mm up
            [0.0, 0.0, z + 0.045],
        ]
    )  # B: covers 5 .. 85 mm above the exit
    rad = np.array([0.02, 0.03])
    new = f.insert(0.011, pos, rad)
    for p, _, r in new:
        d = np.linalg.norm(pos - p, axis=1)
        assert np.all(d >= rad + r - 1e-12), f"inserted at {p.tolist()} overlapping: gaps {(d - rad - r).tolist()} m"
    assert f.fed == len(new)
    if not new:
        assert f.delayed == 1


def test_each_new_particle_waits_counted_separately():
    f = _feeder(rate=100.0, radius=0.03, z=1.0)
    block_p = np.array([[0.0, 0.0, 1.05]])
    block_r = np.array([0.2])
    f.insert(0.0101, block_p, block_r)  # first particle delayed
    assert f.delayed == 1
    assert len(f.insert(0.0102, np.zeros((0, 3)), np.zeros(0))) == 1
    f.insert(0.0201, block_p, block_r)  # second particle delayed
    f.insert(0.0202, block_p, block_r)
    assert f.delayed == 2
    assert f.fed == 1


def test_rate_change_keeps_due_particles_due():
    f = _feeder(n=200, rate=100.0)
    t = 0.5
    assert f.due(t) == 50  # nothing inserted yet: 50 waiting
    f.set_rate(10.0, t)
    assert f.rate == 10.0
    assert f.due(t) == 50  # still due after slowing down
    assert f.due(t + 0.05) == 50
    assert f.due(t + 0.1) == 51
    assert f.next_due_time() <= t  # the next one is overdue

    g = _feeder(n=200, rate=100.0)
    while g.fed < g.due(0.5):  # caught up at t = 0.5
        g.insert(0.5, np.zeros((0, 3)), np.zeros(0))
    assert g.fed == 50
    g.set_rate(10.0, 0.5)
    assert g.next_due_time() == pytest.approx(0.6)
    g.set_rate(1000.0, 0.5)
    assert g.due(0.5) == 50
    assert g.due(0.5 + 0.0101) == 60
    assert g.next_due_time() == pytest.approx(0.501)


def test_rate_change_mid_interval_never_loses_due_count():
    f = _feeder(n=500, rate=147.0)
    for t, rate in [(0.13, 20.0), (0.4, 300.0), (0.41, 0.5), (1.0, 147.0)]:
        before = f.due(t)
        f.set_rate(rate, t)
        assert f.due(t) == before
        assert f.due(t + 0.5) >= before


# ----------------------------------------------------------------------------- batch


def test_batch_positions_non_overlapping_inside_level():
    rng = np.random.default_rng(2)
    radii = package_radii(PAPER_RADII, PAPER_COUNTS, np.random.default_rng(4))
    level_z, H, R = 0.85, 0.20, 0.8
    p = batch_positions(radii, level_z, H, R, rng)
    assert p.shape == (3483, 3)
    assert np.all(p[:, 2] >= level_z + radii - 1e-12)
    assert np.all(p[:, 2] <= level_z + H - radii + 1e-12)
    assert np.all(np.hypot(p[:, 0], p[:, 1]) < R - radii)
    # pairwise non-overlap, in chunks
    worst = np.inf
    for i0 in range(0, len(radii), 500):
        d = np.linalg.norm(p[i0 : i0 + 500, None, :] - p[None, :, :], axis=2)
        gap = d - radii[i0 : i0 + 500, None] - radii[None, :]
        idx = np.arange(i0, min(i0 + 500, len(radii)))
        gap[np.arange(len(idx)), idx] = np.inf
        worst = min(worst, float(gap.min()))
    assert worst > 0.0


def test_batch_positions_reproducible_and_jittered():
    radii = np.full(100, 0.01)
    a = batch_positions(radii, 0.0, 0.2, 0.5, np.random.default_rng(9))
    b = batch_positions(radii, 0.0, 0.2, 0.5, np.random.default_rng(9))
    c = batch_positions(radii, 0.0, 0.2, 0.5, np.random.default_rng(10))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert _min_gap(a, radii) > 0


def test_batch_positions_small_level_raises():
    radii = package_radii(PAPER_RADII, PAPER_COUNTS, np.random.default_rng(4))
    with pytest.raises(FeedError, match="3483"):
        batch_positions(radii, 0.85, 0.20, 0.2, np.random.default_rng(0))
    with pytest.raises(FeedError):
        batch_positions(np.full(2, 0.02), 0.0, 0.03, 0.5, np.random.default_rng(0))  # too low a level


def test_batch_positions_exactly_fitting_count():
    # the lattice sites are an upper bound: the count that fits is accepted, one more is refused
    radii = np.full(1, 0.01)
    R, H = 0.1, 0.05
    n = 1
    while True:
        try:
            batch_positions(np.full(n + 1, 0.01), 0.0, H, R, np.random.default_rng(0))
        except FeedError:
            break
        n += 1
        assert n < 10000
    p = batch_positions(np.full(n, 0.01), 0.0, H, R, np.random.default_rng(0))
    r = np.full(n, 0.01)
    assert np.all(np.hypot(p[:, 0], p[:, 1]) < R - r)
    assert np.all((p[:, 2] >= r) & (p[:, 2] <= H - r))
    if n > 1:
        assert _min_gap(p, r) > 0
    del radii


# ----------------------------------------------------------------------------- Simulator, paper scene


@pytest.fixture(scope="module")
def paper_run():
    from tsm_sim.simulator import Simulator

    sim = Simulator(Scene.from_file(ROOT / "config" / "paper_continuous.yaml"))
    sim.advance(0.3)
    return sim


def test_simulator_feeds_at_the_papers_rate(paper_run):
    """147/s for 0.3 s: 44 due. The nozzle disc is crowded by the stream itself (particles 13.5 mm apart
    at 2 m/s), so an insertion may wait a few ms: fed trails due by at most a few particles, and only
    when insertions were delayed (docs/model.md section 4: it waits, it never creates an overlap)."""
    sim = paper_run
    due = sim.feeder.due(sim.t + 1e-12)
    assert sim.t == pytest.approx(0.3, abs=2 * sim.dt)
    assert due == math.floor(147 * 0.3) == 44
    assert due - 5 <= sim.fed <= due, (
        f"fed {sim.fed} vs due {due} at t = {sim.t:.4f} s ({sim.delayed} delayed insertions)"
    )
    if sim.fed < due:
        assert sim.delayed > 0
    assert sim.summary()["delayed"] == sim.delayed == sim.feeder.delayed


def test_simulator_feed_lag_stays_small_and_catches_up():
    from tsm_sim.simulator import Simulator

    sim = Simulator(Scene.from_file(ROOT / "config" / "paper_continuous.yaml"))
    lags = []
    while sim.t < 0.45:
        sim.advance(0.002)
        lags.append(sim.feeder.due(sim.t + 1e-12) - sim.fed)
    lags = np.array(lags)
    assert lags.min() >= 0  # never ahead of the schedule
    assert lags.max() <= 8  # a delayed insertion is retried every ms
    assert np.count_nonzero(lags[len(lags) // 2 :] == 0) > 0  # the feed catches up again
    assert sim.fed >= math.floor(147 * 0.45) - 8


def test_simulator_feed_never_ahead_and_invariant(paper_run):
    sim = paper_run
    assert sim.fed <= sim.feeder.due(sim.t + 1e-12)
    assert sim.fed == sim.in_machine + sim.counter.left + sim.counter.lost
    assert sim.counter.lost == 0


def test_simulator_no_overlap_above_20_percent(paper_run):
    s = paper_run.state
    act = s.st < 2
    assert act.sum() >= 2
    assert _max_overlap_ratio(s.pos[act], s.rad[act]) <= 0.2


def test_simulator_fed_radii_follow_package_order(paper_run):
    sim = paper_run
    fed = np.array(sim.pid_radius)
    assert len(fed) == sim.fed
    np.testing.assert_array_equal(fed, sim.package[: sim.fed])
    assert _counts_by_radius(sim.package) == PAPER_COUNTS
    # the live particles carry the radii of their ids
    s = sim.state
    np.testing.assert_array_equal(s.rad, fed[s.pid])
    # the package is seeded by solver.seed: the same scene gives the same order
    again = package_radii(
        np.asarray(sim.scene["particles.radii_mm"]) / 1000.0,
        sim.scene["particles.counts"],
        np.random.default_rng(sim.scene["solver.seed"]),
    )
    np.testing.assert_array_equal(again, sim.package)
