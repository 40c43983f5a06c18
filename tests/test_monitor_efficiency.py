"""tsm_monitor.efficiency against hand-computed cases (paper Eq. 23-24)."""

import math

import numpy as np
import pytest

from tsm_monitor.efficiency import EfficiencyTracker, format_table, level_efficiency
from tsm_sim.counting import efficiency as core_efficiency


def table(rows):
    """(M, 4) counts from rows (sorted, gangue, present, passed), level 1 first."""
    return np.array(rows, dtype=np.int64)


def test_hand_computed_levels_including_one_without_data():
    # level 1: 8 sorted, 0 gangue -> 100 %; level 2: 3 of 4 -> 75 %; level 3: nothing left yet
    c, ci, has = level_efficiency([8, 3, 0], [0, 1, 0])
    assert ci[0] == 100.0 and ci[1] == 75.0 and math.isnan(ci[2])
    assert list(has) == [True, True, False]
    assert c == pytest.approx((100.0 + 75.0 + 0.0) / 3)
    # the same numbers as the simulator's own counter (c in %, c_i there as fractions)
    c2, ci2, has2 = core_efficiency([8, 3, 0], [0, 1, 0])
    assert c2 == pytest.approx(c) and np.allclose(100 * ci2[has2], ci[has])


def test_window_is_the_difference_of_cumulative_counts():
    tr = EfficiencyTracker(window_s=1.0)
    tr.add(0.0, table([[0, 0, 0, 0], [0, 0, 5, 0]]))
    tr.add(0.5, table([[2, 0, 3, 0], [1, 3, 2, 4]]))
    tr.add(1.0, table([[4, 0, 3, 2], [2, 4, 1, 6]]))
    p = tr.add(2.0, table([[10, 0, 3, 5], [12, 4, 1, 16]]))
    # cumulative: level 1 10/10, level 2 12/16
    assert p.c_i[0] == 100.0 and p.c_i[1] == pytest.approx(75.0)
    assert p.c == pytest.approx((100.0 + 75.0) / 2)
    # window (1.0, 2.0]: level 2 sorted 10, gangue 0 -> 100 %; level 1 6 of 6
    assert p.c_i_window[1] == 100.0 and p.c_window == 100.0
    # sifting rate through level 2's deck: (16 - 6) / 1.0 s
    assert p.sift_rate[1] == pytest.approx(10.0)


def test_reset_starts_a_new_series_and_steady_state():
    tr = EfficiencyTracker(window_s=1.0)
    for k, s in enumerate([0, 1, 2, 6, 8, 10, 12]):  # c cumulative: level 1 sorted only -> 100 after k=1
        tr.add(0.1 * k, table([[s, 0, 0, 0], [s, s, 0, 0]]))
    # level 1 100 % (by Eq. 24, from the start), level 2 50 % once data arrive: c = 75 from t = 0.1 on, 50 at
    # t = 0
    assert tr.points[0].c == 50.0
    assert tr.steady_since() == pytest.approx(0.1)
    assert "efficiency c = 75.0 %" in format_table(tr)
    tr.add(0.0, table([[0, 0, 0, 0], [0, 0, 0, 0]]))
    assert len(tr.points) == 1 and tr.points[0].c == 50.0


def test_windowed_c_answers_a_change_within_the_window_while_cumulative_lags():
    """The sorting rates change at t0 = 10 s; counts every 0.1 s, window W = 2 s; three levels.

    Level 1 is 100 % by Eq. 24 throughout. Every 0.1 s before t0: level 2 +1 sorted +1 gangue (c_2 = 50 %),
    level 3 +3 sorted +1 gangue (75 %): c = (100 + 50 + 75) / 3 = 75 %. After t0: level 2 +3 / +1 (75 %),
    level 3 +1 / +0 (100 %): c = 91.67 %.
    """

    def eq24(c2, c3):
        return (100.0 + c2 + c3) / 3.0

    t0, w, dt = 10.0, 2.0, 0.1
    tr = EfficiencyTracker(window_s=w)
    s1 = g1 = s2 = g2 = 0
    pts = {}
    for k in range(201):  # t = 0 .. 20 s
        t = k / 10
        if k > 0:
            before = t <= t0 + 1e-9
            s1, g1 = s1 + (1 if before else 3), g1 + 1
            s2, g2 = s2 + (3 if before else 1), g2 + (1 if before else 0)
        pts[k] = tr.add(t, table([[k, 0, 0, 0], [s1, g1, 0, 0], [s2, g2, 0, 0]]))
    k0, kw = round(t0 / dt), round((t0 + w) / dt)
    assert pts[k0].c_window == pytest.approx(eq24(50, 75)) and pts[k0].c == pytest.approx(eq24(50, 75))
    # half a window after t0: 10 old and 10 new increments in the window
    # level 2: (10 + 30) / (40 + 20) = 66.67 %, level 3: (30 + 10) / (40 + 10) = 80 %
    assert pts[k0 + 10].c_window == pytest.approx(eq24(200 / 3, 80))
    # the windowed c reaches the new value exactly one window after t0, not before, and stays there
    new = eq24(75, 100)
    first = min(k for k in pts if abs(pts[k].c_window - new) < 1e-9)
    assert first == kw
    assert all(pts[k].c_window == pytest.approx(new) for k in range(kw, 201))
    # the cumulative c lags: at t0 + W, level 2 (100 + 60) / (200 + 80) = 57.14 %, level 3 (300 + 20) / 420 =
    # 76.19 %; at 20 s (five windows on) 400 / 600 and 400 / 500
    assert pts[kw].c == pytest.approx(eq24(100 * 160 / 280, 100 * 320 / 420))
    assert pts[200].c == pytest.approx(eq24(100 * 400 / 600, 100 * 400 / 500))
    assert pts[200].c < new - 9


def test_the_levels_reading_adds_the_particles_in_each_level():
    """levels: c counts the exits of a level plus the particles in it now; windowed, the exits of the window
    plus those in it now. outlets: the exits only. A four-column table is read on the exits."""
    # level 1: 2 exits; level 2: exits 3 sorted 1 gangue, in it now 5 oversized 5 undersized
    t1 = table([[2, 0, 4, 0, 4, 0], [3, 1, 10, 7, 5, 5]])
    lv = EfficiencyTracker(window_s=1.0, counting="levels")
    out = EfficiencyTracker(window_s=1.0, counting="outlets")
    for tr in (lv, out):
        tr.add(0.0, table([[0, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0]]))
        tr.add(2.0, t1)
    assert lv.points[-1].c_i[1] == pytest.approx(100 * 8 / 14) and out.points[-1].c_i[1] == pytest.approx(75.0)
    assert lv.points[-1].c == pytest.approx((100 + 100 * 8 / 14) / 2)
    # one second later: one more gangue exit from level 2, the same particles in it
    t2 = t1.copy()
    t2[1, 1] += 1
    lv.add(3.0, t2)
    assert lv.points[-1].c_i_window[1] == pytest.approx(100 * 5 / 11)  # window (2, 3]: 0 + 5 sorted, 1 + 5 gangue
    old = EfficiencyTracker(window_s=1.0, counting="levels")
    old.add(1.0, t1[:, :4])
    assert old.points[-1].c_i[1] == pytest.approx(75.0)


def test_the_report_and_the_monitor_default_to_the_same_window():
    from tsm_monitor import cli, report
    from tsm_monitor.efficiency import DEFAULT_WINDOW_S

    assert report.build_parser().parse_args(["run.mcap"]).window == DEFAULT_WINDOW_S
    assert cli.build_parser().parse_args([]).window == DEFAULT_WINDOW_S
    assert EfficiencyTracker().window_s == DEFAULT_WINDOW_S
    assert report.build_parser().parse_args(["run.mcap", "--window", "2.5"]).window == 2.5


def test_a_monitor_that_joins_late_shows_no_windowed_c_until_its_window_is_known():
    """A tracker whose first table is 10 s into a run (counts already there) knows the counts at t - W only
    from t = 10 + W on: before, the windowed c and c_i are NaN ("-"), not the cumulative values."""
    tr = EfficiencyTracker(window_s=2.0, counting="outlets")
    tr.add(10.0, table([[30, 0, 5, 0], [20, 10, 5, 40]]))
    p11 = tr.add(11.0, table([[33, 0, 5, 0], [23, 11, 5, 44]]))
    assert math.isnan(p11.c_window) and np.isnan(p11.c_i_window).all()
    assert p11.c == pytest.approx((100 + 100 * 23 / 34) / 2)  # the cumulative c is known at once
    assert "-" in format_table(tr).splitlines()[-1] and "nan" not in format_table(tr)
    p12 = tr.add(12.0, table([[36, 0, 5, 0], [26, 12, 5, 48]]))
    # window (10, 12]: level 2 sorted 26 - 20 = 6, gangue 12 - 10 = 2 -> 75 %
    assert p12.c_i_window[1] == pytest.approx(75.0) and p12.c_window == pytest.approx(87.5)
    assert "87.5 % over the last 2 s" in format_table(tr)


def test_a_series_from_zero_counts_knows_its_window_from_the_start():
    """Cumulative counts that are zero at the first table were zero before it: the window over the last W
    seconds is known at once and holds everything counted so far."""
    tr = EfficiencyTracker(window_s=5.0, counting="outlets")
    tr.add(0.0, table([[0, 0, 2, 0], [0, 0, 3, 0]]))
    p = tr.add(1.0, table([[4, 0, 2, 0], [3, 1, 2, 4]]))
    assert p.c_window == p.c == pytest.approx((100 + 75) / 2)
    assert p.c_i_window[1] == pytest.approx(75.0)


def test_steady_since_is_known_only_after_c_was_seen_outside_the_band():
    """A late monitor that sees c within the band from its first point cannot tell since when it has been
    steady (NaN, not its own start); once c moves out and settles, the time it settled is known."""
    tr = EfficiencyTracker(window_s=2.0, counting="outlets")
    for t, s2, g2 in ((10.0, 20, 10), (11.0, 23, 11), (12.0, 26, 12)):  # c = 83.3, 83.8, 84.2 %
        tr.add(t, table([[30, 0, 0, 0], [s2, g2, 0, 0]]))
    assert math.isnan(tr.steady_since())
    assert math.isnan(tr.steady_since(windowed=True))  # the windowed c before t = 12 s is not known
    assert "steady" not in format_table(tr)
    tr.add(13.0, table([[30, 0, 0, 0], [26, 32, 0, 0]]))  # 20 more gangue: c = (100 + 26/58) / 2 = 72.4 %
    tr.add(14.0, table([[30, 0, 0, 0], [26, 32, 0, 0]]))
    assert tr.points[-1].c == pytest.approx((100 + 100 * 26 / 58) / 2)
    assert tr.steady_since() == 13.0
    assert "steady (within 2 points) since t = 13.0 s" in format_table(tr)
