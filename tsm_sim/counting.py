"""Counting and efficiency (docs/model.md section 7; paper Eq. 23-24).

c_i = s_i / (s_i + g_i) at level i (Eq. 23) and c = (100 / M) (1 + sum_{i >= 2} c_i) [%] (Eq. 24): the
lowest level has no gangue by construction (g_1 = 0), so c_1 = 100 % by definition, whether or not a
particle has reached it yet. A level i >= 2 with nothing counted yet has c_i = 0 (reported as no data).

The paper does not say which particles s_i and g_i count, so both readings are computed:

* ``outlets``: the particles that left through level i's outlets, sorted when level i is their target
  level, gangue when they are undersized for it (what the machine delivers at its chutes);
* ``levels``: the particles that ended up at level i: those in it now plus those that left through its
  outlets, sorted when oversized for its deck (they cannot pass it), gangue when undersized.

An oversized particle leaving below its level (only possible through a numerical fault) is counted
apart as ``oversize``. Values are cumulative (the paper's curves) and over a sliding window of the last
W seconds (what an operator needs after changing a setting; for ``levels`` the particles present now plus
those that left within the window).
"""

from dataclasses import dataclass, field

import numpy as np


class InvariantError(RuntimeError):
    """fed != in machine + left + lost: particles were created or destroyed."""


COUNTING = ("outlets", "levels")


def efficiency(sorted_counts, gangue_counts):
    """Paper Eq. 23-24, with c_1 = 1 by definition (g_1 = 0).

    Args:
        sorted_counts, gangue_counts: per level, level 1 first.
    Returns:
        (c [%], c_i (M,) as fractions, has_data (M,) bool); level 1 always has data.
    """
    s = np.asarray(sorted_counts, dtype=np.float64)
    g = np.asarray(gangue_counts, dtype=np.float64)
    tot = s + g
    has = tot > 0
    ci = np.divide(s, tot, out=np.zeros_like(s), where=has)
    if len(s):
        ci[0] = 1.0
        has[0] = True
    return 100.0 * ci.sum() / max(len(s), 1), ci, has


def reading_efficiency(sorted_exits, gangue_exits, present=None, oversize=None):
    """Eq. 23-24 on one reading of the counts: the core, the monitor and the offline report all call this.

    Args:
        sorted_exits, gangue_exits: per level (level 1 first), the particles that left through its outlets.
        present: None for the ``outlets`` reading; for ``levels``, the (sorted, gangue) per level of the
            particles in it now (:func:`level_content`), added to the exits.
        oversize: on the ``levels`` reading, oversized exits per level, counted as sorted (None: none).
    Returns:
        (c [%], c_i (M,) as fractions, has_data (M,) bool), as :func:`efficiency`.
    """
    s, g = np.asarray(sorted_exits), np.asarray(gangue_exits)
    if present is not None:
        if oversize is not None:
            s = s + oversize
        s, g = s + present[0], g + present[1]
    return efficiency(s, g)


def level_content(lev, cls, levels):
    """Sorted and gangue counts (M,) of the particles in each level now (the ``levels`` reading).

    Args:
        lev: 0-based level of each particle in the machine; cls: its target level (1-based);
        levels: M.
    Returns:
        (sorted, gangue): oversized for the level's deck (target level >= the level), undersized.
    """
    lev = np.asarray(lev, dtype=np.int64)
    cls = np.asarray(cls, dtype=np.int64)
    here = lev + 1
    return (
        np.bincount(lev[cls >= here], minlength=levels)[:levels],
        np.bincount(lev[cls < here], minlength=levels)[:levels],
    )


@dataclass
class Counter:
    """Cumulative counts and the event log of one run (levels 1-based in the API)."""

    levels: int
    exit_t: list = field(default_factory=list)
    exit_level: list = field(default_factory=list)
    exit_cls: list = field(default_factory=list)
    cross_t: list = field(default_factory=list)
    cross_level: list = field(default_factory=list)
    lost_events: list = field(default_factory=list)

    def record_exit(self, t, level, cls):
        """A particle of target level ``cls`` left through an outlet of ``level`` at time t [s]."""
        self.exit_t.append(t)
        self.exit_level.append(level)
        self.exit_cls.append(cls)

    def record_cross(self, t, level):
        """A particle fell through the deck of ``level`` (to level - 1) at time t [s]."""
        self.cross_t.append(t)
        self.cross_level.append(level)

    def record_lost(self, info):
        self.lost_events.append(info)

    @property
    def lost(self):
        return len(self.lost_events)

    @property
    def left(self):
        return len(self.exit_t)

    def counts(self, t_from=-np.inf, t_to=np.inf):
        """Per-level arrays (M,) of sorted, gangue, oversize and deck crossings in (t_from, t_to]."""
        m = self.levels
        t = np.asarray(self.exit_t)
        lv = np.asarray(self.exit_level, dtype=np.int64)
        cl = np.asarray(self.exit_cls, dtype=np.int64)
        sel = (t > t_from) & (t <= t_to) if len(t) else np.zeros(0, bool)
        lv, cl = lv[sel], cl[sel]
        sorted_ = np.bincount(lv[cl == lv] - 1, minlength=m)
        gangue = np.bincount(lv[cl < lv] - 1, minlength=m)
        over = np.bincount(lv[cl > lv] - 1, minlength=m)
        ct = np.asarray(self.cross_t)
        csel = (ct > t_from) & (ct <= t_to) if len(ct) else np.zeros(0, bool)
        cross = np.bincount(np.asarray(self.cross_level, dtype=np.int64)[csel] - 1, minlength=m)
        return sorted_, gangue, over, cross

    def efficiency(self, t_now=np.inf, window=None, present=None):
        """(c [%], c_i, has_data): cumulative, or over (t_now - window, t_now] when window is given.

        present: None for the ``outlets`` reading; for ``levels``, the (sorted, gangue) of
        :func:`level_content`, added to the exits (oversize exits count as sorted there).
        """
        t_from = -np.inf if window is None else t_now - window
        s, g, over, _ = self.counts(t_from, t_now)
        return reading_efficiency(s, g, present, over)


def check_invariant(fed, in_machine, left, lost):
    """fed = in machine + left + lost (docs/model.md section 7); raises InvariantError otherwise."""
    if fed != in_machine + left + lost:
        raise InvariantError(
            f"particle count invariant broken: fed {fed} != in machine {in_machine} + left {left} + lost {lost}"
        )
