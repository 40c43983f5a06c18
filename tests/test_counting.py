"""Tests of tsm_sim.counting (paper Eq. 23-24, docs/model.md section 7) and the size class -> level mapping
of tsm_sim.geometry (docs/model.md section 4)."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np
import pytest

from tsm_sim.counting import Counter, InvariantError, check_invariant, efficiency
from tsm_sim.geometry import Geometry
from tsm_sim.scene import Scene


# ----------------------------------------------------------------------------- Eq. 23-24


def test_efficiency_hand_computed():
    # level:        1  2  3  4  5
    s = [3, 4, 0, 5, 1]
    g = [0, 1, 0, 5, 3]
    c, ci, has = efficiency(s, g)
    np.testing.assert_allclose(ci, [1.0, 0.8, 0.0, 0.5, 0.25])
    np.testing.assert_array_equal(has, [True, True, False, True, True])
    assert c == pytest.approx(100.0 / 5 * (1.0 + 0.8 + 0.0 + 0.5 + 0.25))  # 51 %
    assert c == pytest.approx(51.0)


def test_efficiency_level_without_data_counts_as_zero():
    """A level i >= 2 with nothing counted yet is c_i = 0; level 1 is c_1 = 1 by Eq. 24 (g_1 = 0)."""
    c, ci, has = efficiency([0, 2, 0], [0, 0, 0])
    np.testing.assert_array_equal(ci, [1.0, 1.0, 0.0])
    np.testing.assert_array_equal(has, [True, True, False])
    assert c == pytest.approx(200.0 / 3)


def test_efficiency_nothing_left():
    """Eq. 24: c = (100 / M) (1 + sum_{i >= 2} c_i) is 100 / M before anything has left."""
    c, ci, has = efficiency([0] * 5, [0] * 5)
    assert c == pytest.approx(20.0)
    np.testing.assert_array_equal(has, [True, False, False, False, False])
    np.testing.assert_array_equal(ci, [1.0, 0.0, 0.0, 0.0, 0.0])
    assert not np.any(np.isnan(ci))


def test_efficiency_g1_zero_gives_level1_one():
    # g_1 = 0 by construction: whatever leaves level 1 is sorted there
    c, ci, has = efficiency([7, 0], [0, 7])
    np.testing.assert_allclose(ci, [1.0, 0.0])
    np.testing.assert_array_equal(has, [True, True])
    assert c == pytest.approx(50.0)


def test_level1_counts_100_percent_before_its_first_exit():
    """The 20-point jump of c when level 1's first particle leaves is gone (Eq. 24)."""
    before = efficiency([0, 3, 2, 1, 1], [0, 1, 2, 3, 3])[0]
    after = efficiency([1, 3, 2, 1, 1], [0, 1, 2, 3, 3])[0]
    assert before == after == pytest.approx(20.0 * (1 + 0.75 + 0.5 + 0.25 + 0.25))


def test_level_content_reading():
    from tsm_sim.counting import level_content

    # particles by 0-based level and target level: level 1 holds a 1 (sorted); level 2 a 2 (sorted) and a 1
    # (undersized: gangue); level 3 a 3 and a 4 (both oversized for its deck: sorted)
    s, g = level_content([0, 1, 1, 2, 2], [1, 2, 1, 3, 4], 5)
    np.testing.assert_array_equal(s, [1, 1, 2, 0, 0])
    np.testing.assert_array_equal(g, [0, 1, 0, 0, 0])
    c = Counter(5)
    c.record_exit(1.0, 2, 1)  # gangue out of level 2
    c.record_exit(2.0, 3, 3)  # sorted out of level 3
    cs, ci, _ = c.efficiency(present=(s, g))
    np.testing.assert_allclose(ci, [1.0, 1 / 3, 1.0, 0.0, 0.0])
    assert cs == pytest.approx(20.0 * (1 + 1 / 3 + 1))
    # windowed: the exits of the window only, the content as it is now
    _, ciw, _ = c.efficiency(2.5, 1.0, present=(s, g))
    np.testing.assert_allclose(ciw, [1.0, 0.5, 1.0, 0.0, 0.0])


def test_efficiency_perfect_and_all_gangue():
    assert efficiency([1, 2, 3, 4, 5], [0] * 5)[0] == pytest.approx(100.0)
    c, ci, _ = efficiency([2, 0, 0, 0, 0], [0, 3, 3, 3, 3])
    assert c == pytest.approx(20.0)


# ----------------------------------------------------------------------------- Counter


def _counter():
    c = Counter(5)
    # (t, level the particle left through, its target level)
    for t, lev, cls in [
        (0.5, 1, 1),
        (1.0, 2, 2),
        (1.5, 2, 1),
        (2.0, 5, 5),
        (2.5, 5, 3),
        (3.0, 4, 4),
        (3.5, 3, 3),
        (4.0, 3, 1),
        (4.5, 2, 2),
        (5.0, 1, 1),
    ]:
        c.record_exit(t, lev, cls)
    for t, lev in [(0.1, 5), (0.2, 5), (0.3, 4), (2.2, 2), (4.9, 5)]:
        c.record_cross(t, lev)
    return c


def test_counter_cumulative_counts():
    c = _counter()
    s, g, over, cross = c.counts()
    np.testing.assert_array_equal(s, [2, 2, 1, 1, 1])
    np.testing.assert_array_equal(g, [0, 1, 1, 0, 1])
    np.testing.assert_array_equal(over, [0, 0, 0, 0, 0])
    np.testing.assert_array_equal(cross, [0, 1, 0, 1, 3])
    assert c.left == 10
    assert c.lost == 0
    cc, ci, has = c.efficiency()
    np.testing.assert_allclose(ci, [1.0, 2 / 3, 0.5, 1.0, 0.5])
    assert cc == pytest.approx(100.0 / 5 * (1 + 2 / 3 + 0.5 + 1 + 0.5))
    assert np.all(has)


def test_counter_windowed_counts_half_open():
    c = _counter()
    # (2.0, 4.0]: exits at 2.5, 3.0, 3.5, 4.0; the one at exactly 2.0 is outside
    s, g, over, cross = c.counts(2.0, 4.0)
    np.testing.assert_array_equal(s, [0, 0, 1, 1, 0])
    np.testing.assert_array_equal(g, [0, 0, 1, 0, 1])
    np.testing.assert_array_equal(cross, [0, 1, 0, 0, 0])  # the crossing of level 2 at 2.2
    s, g, _, cross = c.counts(0.0, 0.25)
    assert s.sum() == 0 and g.sum() == 0
    np.testing.assert_array_equal(cross, [0, 0, 0, 0, 2])
    # empty window
    s, g, over, cross = c.counts(10.0, 20.0)
    for a in (s, g, over, cross):
        np.testing.assert_array_equal(a, np.zeros(5, dtype=int))
        assert a.shape == (5,)


def test_counter_windowed_efficiency():
    c = _counter()
    # window (3.0, 5.0]: 3.5 (3,3) s3, 4.0 (3,1) g3, 4.5 (2,2) s2, 5.0 (1,1) s1
    cw, ciw, hasw = c.efficiency(5.0, 2.0)
    np.testing.assert_allclose(ciw, [1.0, 1.0, 0.5, 0.0, 0.0])
    np.testing.assert_array_equal(hasw, [True, True, True, False, False])
    assert cw == pytest.approx(100.0 / 5 * 2.5)
    # the cumulative value up to t_now ignores later exits
    c1, ci1, has1 = c.efficiency(1.0)
    np.testing.assert_allclose(ci1, [1.0, 1.0, 0.0, 0.0, 0.0])
    assert c1 == pytest.approx(40.0)


def test_counter_empty():
    c = Counter(4)
    s, g, over, cross = c.counts()
    assert s.shape == g.shape == over.shape == cross.shape == (4,)
    assert s.sum() + g.sum() + over.sum() + cross.sum() == 0
    cc, ci, has = c.efficiency(1.0, 0.5)
    assert cc == pytest.approx(25.0) and has.tolist() == [True, False, False, False]  # Eq. 24: c_1 = 1


def test_oversize_counted_apart():
    c = Counter(5)
    c.record_exit(1.0, 2, 4)  # a level-4 particle leaving level 2: oversize, a numerical fault
    c.record_exit(1.1, 1, 5)
    c.record_exit(1.2, 2, 2)
    s, g, over, _ = c.counts()
    np.testing.assert_array_equal(over, [1, 1, 0, 0, 0])
    np.testing.assert_array_equal(s, [0, 1, 0, 0, 0])
    np.testing.assert_array_equal(g, [0, 0, 0, 0, 0])
    cc, ci, has = c.efficiency()
    # oversize is neither sorted nor gangue: level 1 is 100 % by Eq. 24, level 2 is clean
    np.testing.assert_array_equal(has, [True, True, False, False, False])
    np.testing.assert_allclose(ci, [1, 1, 0, 0, 0])
    assert c.left == 3  # but it did leave the machine


def test_lost_events():
    c = Counter(3)
    c.record_lost(dict(pid=4, t=0.2, level=2, reason="x"))
    assert c.lost == 1 and c.left == 0


# ----------------------------------------------------------------------------- invariant


def test_invariant_holds():
    check_invariant(10, 4, 5, 1)
    check_invariant(0, 0, 0, 0)


@pytest.mark.parametrize("fed,inm,left,lost", [(10, 3, 5, 1), (7, 8, 0, 0), (3483, 3000, 480, 0)])
def test_invariant_broken_message_names_numbers(fed, inm, left, lost):
    with pytest.raises(InvariantError) as exc:
        check_invariant(fed, inm, left, lost)
    msg = str(exc.value)
    assert f"fed {fed}" in msg
    assert f"in machine {inm}" in msg
    assert f"left {left}" in msg
    assert f"lost {lost}" in msg
    assert "\n" not in msg


# ----------------------------------------------------------------------------- size class -> level


@pytest.fixture(scope="module")
def geometry():
    return Geometry.from_scene(Scene.defaults())


def test_default_half_widths(geometry):
    np.testing.assert_allclose(geometry.half_width, [0.0, 0.011, 0.013, 0.015, 0.017])


def test_target_level_paper_package(geometry):
    radii = np.array([18.0, 16.0, 14.0, 12.0, 10.0]) * 1e-3
    np.testing.assert_array_equal(geometry.target_level(radii), [5, 4, 3, 2, 1])
    assert geometry.target_level(radii).dtype.kind == "i"


def test_target_level_scalar(geometry):
    assert int(geometry.target_level(0.016)) == 4
    assert int(geometry.target_level(0.001)) == 1


def test_target_level_boundaries(geometry):
    w = geometry.half_width  # w_1 = 0 (solid floor), w_2 .. w_5
    for k in range(2, 6):
        wk = w[k - 1]
        assert int(geometry.target_level(wk)) == k, f"r = w_{k} must go to level {k}"
        assert int(geometry.target_level(np.nextafter(wk, 0))) == k - 1, f"r just below w_{k}"
        assert int(geometry.target_level(np.nextafter(wk, 1))) == k
    # the mm values of the scene, converted as the simulator converts radii_mm
    mm = np.array([11.0, 13.0, 15.0, 17.0]) * 1e-3
    np.testing.assert_array_equal(geometry.target_level(mm), [2, 3, 4, 5])
    # level M keeps everything from w_M up; level 1 everything below w_2
    np.testing.assert_array_equal(geometry.target_level([0.0169, 0.05, 1.0, 0.0109, 0.0]), [4, 5, 5, 1, 1])


def test_target_level_other_scene():
    g = Geometry.from_scene(Scene.from_dict({"geometry.levels": 3, "mesh.half_width_mm": [5.0, 20.0]}))
    np.testing.assert_array_equal(g.target_level([0.004, 0.005, 0.0199, 0.02, 0.03]), [1, 2, 2, 3, 3])
