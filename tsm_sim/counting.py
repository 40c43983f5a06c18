"""Counting and efficiency (model.md section 7; paper Eq. 23-24).

At level i: s_i = particles that left through level i's outlets and belong to level i (sorted),
g_i = undersized particles that left there (gangue; g_1 = 0 by construction). An oversized particle
leaving below its level (only possible through a numerical fault) is counted apart as ``oversize``.
c_i = s_i / (s_i + g_i), 0 while nothing has left level i (reported as no data);
c = (100 / M) sum_i c_i [%]. Reported from cumulative counts (the paper's curves) and over a sliding
window of the last W seconds (what an operator needs after changing a setting).
"""
from dataclasses import dataclass, field

import numpy as np


class InvariantError(RuntimeError):
    """fed != in machine + left + lost: particles were created or destroyed."""


def efficiency(sorted_counts, gangue_counts):
    """Paper Eq. 23-24.

    Args:
        sorted_counts, gangue_counts: per level, level 1 first.
    Returns:
        (c [%], c_i (M,) as fractions, has_data (M,) bool).
    """
    s = np.asarray(sorted_counts, dtype=np.float64)
    g = np.asarray(gangue_counts, dtype=np.float64)
    tot = s + g
    has = tot > 0
    ci = np.divide(s, tot, out=np.zeros_like(s), where=has)
    return 100.0 * ci.sum() / len(s), ci, has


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

    def efficiency(self, t_now=np.inf, window=None):
        """(c [%], c_i, has_data): cumulative, or over (t_now - window, t_now] when window is given."""
        t_from = -np.inf if window is None else t_now - window
        s, g, _, _ = self.counts(t_from, t_now)
        return efficiency(s, g)


def check_invariant(fed, in_machine, left, lost):
    """fed = in machine + left + lost (model.md section 7); raises InvariantError otherwise."""
    if fed != in_machine + left + lost:
        raise InvariantError(f"particle count invariant broken: fed {fed} != in machine {in_machine} "
                             f"+ left {left} + lost {lost}")
