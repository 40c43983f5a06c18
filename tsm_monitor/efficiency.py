"""Screening efficiency from the level counts (paper Eq. 23-24; docs/model.md section 7), ROS-free.

The monitor, the offline MCAP report and the tests all use this one module, so the live and the
recorded efficiency are the same numbers.

    c_i = s_i / (s_i + g_i)          level i, from the particles that left through its outlets (Eq. 23)
    c   = (100 / M) (1 + sum_{i>=2} c_i)  [%]   (Eq. 24: g_1 = 0, so c_1 = 100 % by definition); a level
                                     i >= 2 with no data yet counts as c_i = 0 in the sum

The formula and the readings are tsm_sim.counting.reading_efficiency's, the function the simulator
itself uses; this module converts at its edge only: c_i in percent (the core gives fractions) and NaN
for a level with no data (the core gives 0 with has_data False).

Cumulative values use all counts since t = 0 (the paper's curves). Windowed values use the counts of
the last W seconds, the difference of two cumulative tables, so they answer a parameter change within
W. The windowed c and c_i are NaN ("-") while the counts at t - W are not known: the tracker has no
table that old and its series did not begin from zero counts (a monitor that joined a running
simulation, or a recording that starts late). Sifting rates are deck crossings per second over the
window. Everything here is in percent (c and c_i) and simulated seconds.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field

import numpy as np

from tsm_sim.counting import reading_efficiency

# columns of the level_counts table (tsm_msgs_py.contract.COUNT_COLUMNS)
SORTED, GANGUE, PRESENT, PASSED, PRESENT_SORTED, PRESENT_GANGUE = range(6)
COUNTING = ("levels", "outlets")  # the readings of tsm_sim.counting
DEFAULT_COUNTING = "levels"
STEADY_BAND_PCT = 2.0  # c within this many percentage points counts as steady
DEFAULT_WINDOW_S = 5.0  # the window W of the monitor and of the offline report unless told otherwise [s]


def level_efficiency(sorted_counts, gangue_counts, present=None):
    """Eq. 23-24 on per-level counts (tsm_sim.counting.reading_efficiency), c_i in percent.

    Args:
        sorted_counts, gangue_counts: (M,) exits, level 1 first.
        present: None (the ``outlets`` reading) or the (sorted, gangue) (M,) in each level now, added to
            the exits (the ``levels`` reading).
    Returns:
        (c [%], c_i (M,) [%] with NaN where a level has no data, has_data (M,) bool).
    """
    c, frac, has = reading_efficiency(
        np.asarray(sorted_counts, dtype=np.int64), np.asarray(gangue_counts, dtype=np.int64), present
    )
    return float(c), np.where(has, 100.0 * frac, np.nan), has


@dataclass
class EfficiencyPoint:
    """The efficiency at one time: cumulative and windowed (percent; the windowed values NaN while the
    window is not known, see the module docstring), sifting rates [1/s]."""

    t: float
    c: float
    c_i: np.ndarray
    c_window: float
    c_i_window: np.ndarray
    sift_rate: np.ndarray  # deck crossings per second over the window, per level (level 1: 0)
    has_data: np.ndarray


@dataclass
class EfficiencyTracker:
    """Efficiency over time from a stream of (t, counts) tables.

    Args:
        window_s: sliding window W [s] of the windowed values.
        counting: the reading of tsm_sim.counting: ``levels`` (the exits of a level plus the particles in
            it now; windowed: the exits of the window plus those in it now) or ``outlets`` (the exits
            only). A table without the present_sorted and present_gangue columns (older recordings) is
            read on ``outlets``.
    """

    window_s: float = DEFAULT_WINDOW_S
    counting: str = DEFAULT_COUNTING
    times: list = field(default_factory=list)
    tables: list = field(default_factory=list)
    points: list = field(default_factory=list)

    def reset(self):
        self.times.clear()
        self.tables.clear()
        self.points.clear()

    def add(self, t, counts):
        """Add the (M, 4) cumulative counts at simulated time t [s]; returns the EfficiencyPoint.

        A time earlier than the last one (the simulation was reset) starts a new series.
        """
        counts = np.asarray(counts, dtype=np.int64)
        if self.times and t < self.times[-1]:
            self.reset()
        elif self.times and t == self.times[-1]:  # the same instant again (a repeated message)
            self.times.pop()
            self.tables.pop()
            self.points.pop()
        self.times.append(float(t))
        self.tables.append(counts)
        here = None
        if self.counting == "levels" and counts.shape[1] > PRESENT_GANGUE:
            here = (counts[:, PRESENT_SORTED], counts[:, PRESENT_GANGUE])
        c, ci, has = level_efficiency(counts[:, SORTED], counts[:, GANGUE], here)
        old = self._table_at(t - self.window_s)
        d = counts[:, : PASSED + 1] - old[:, : PASSED + 1]
        if self._window_known(t):
            cw, ciw, _ = level_efficiency(d[:, SORTED], d[:, GANGUE], here)
        else:
            cw, ciw = math.nan, np.full(len(counts), math.nan)
        span = t - self._time_at(t - self.window_s)
        rate = d[:, PASSED] / span if span > 0 else np.zeros(len(counts))
        p = EfficiencyPoint(float(t), c, ci, cw, ciw, rate.astype(np.float64), has)
        self.points.append(p)
        return p

    def _index_at(self, t):
        """Index of the last table at or before t, -1 if none."""
        return bisect.bisect_right(self.times, t + 1e-12) - 1

    def _window_known(self, t):
        """Are the counts at t - W known? A table at or before then, or a series that began from zero
        cumulative counts (sorted, gangue and passed), which were then zero at every earlier time too."""
        return self._index_at(t - self.window_s) >= 0 or not self.tables[0][:, [SORTED, GANGUE, PASSED]].any()

    def _table_at(self, t):
        k = self._index_at(t)
        return self.tables[k] if k >= 0 else np.zeros_like(self.tables[-1])

    def _time_at(self, t):
        k = self._index_at(t)
        return self.times[k] if k >= 0 else 0.0

    def steady_since(self, band=STEADY_BAND_PCT, windowed=False):
        """Earliest time from which c stayed within ``band`` points of its latest value [s].

        Known only once c has been seen outside the band and has stayed within it since; NaN before that
        (c may have been steady before the tracker's first point), and NaN while the windowed c is not
        known. A windowed c not known yet (NaN) counts as not known, not as within the band.
        """
        if not self.points:
            return math.nan
        vals = np.array([p.c_window if windowed else p.c for p in self.points])
        if math.isnan(vals[-1]):
            return math.nan
        off = np.nonzero(np.isnan(vals) | (np.abs(vals - vals[-1]) > band))[0]
        if len(off) == 0 or math.isnan(vals[off[-1]]):
            return math.nan
        return float(self.points[off[-1] + 1].t)

    def table_rows(self):
        """The latest point as rows for a printed table (top level first)."""
        p = self.points[-1]
        last = self.tables[-1]
        rows = []
        for k in reversed(range(len(last))):
            rows.append(
                dict(
                    level=k + 1,
                    sorted=int(last[k, SORTED]),
                    gangue=int(last[k, GANGUE]),
                    present=int(last[k, PRESENT]),
                    passed=int(last[k, PASSED]),
                    present_sorted=int(last[k, PRESENT_SORTED]) if last.shape[1] > PRESENT_GANGUE else 0,
                    present_gangue=int(last[k, PRESENT_GANGUE]) if last.shape[1] > PRESENT_GANGUE else 0,
                    c_i=float(p.c_i[k]),
                    c_i_window=float(p.c_i_window[k]),
                    sift_rate=float(p.sift_rate[k]),
                )
            )
        return rows


def format_table(tracker):
    """The efficiency table as text, top level first, as tsm-sim run prints it."""
    if not tracker.points:
        return "no level counts received"
    p = tracker.points[-1]
    lines = [
        f"{'':>5} {'left (outlets)':>15} {'in the level':>15}",
        f"{'level':>5} {'sorted':>7} {'gangue':>7} {'sorted':>7} {'gangue':>7} {'c_i [%]':>8} {'window':>7} "
        f"{'passed':>7} {'sift/s':>7}",
    ]
    for r in tracker.table_rows():
        ci = "no data" if math.isnan(r["c_i"]) else f"{r['c_i']:.1f}"
        cw = "-" if math.isnan(r["c_i_window"]) else f"{r['c_i_window']:.1f}"
        lines.append(
            f"{r['level']:>5} {r['sorted']:>7} {r['gangue']:>7} {r['present_sorted']:>7} "
            f"{r['present_gangue']:>7} {ci:>8} {cw:>7} {r['passed']:>7} {r['sift_rate']:>7.1f}"
        )
    steady = tracker.steady_since()
    window = "-" if math.isnan(p.c_window) else f"{p.c_window:.1f} %"
    lines.append(
        f"efficiency c = {p.c:.1f} % cumulative, {window} over the last "
        f"{tracker.window_s:g} s ({tracker.counting} reading), at t = {p.t:.2f} s"
        + (f"; steady (within {STEADY_BAND_PCT:g} points) since t = {steady:.1f} s" if not math.isnan(steady) else "")
    )
    return "\n".join(lines)
