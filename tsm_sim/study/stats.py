"""Seed statistics of a study: the mean and the two-sided Student-t confidence interval, in pure Python."""

from __future__ import annotations

import math
from typing import Iterable

CONFIDENCE = 0.95


def _t_two_sided_prob(t: float, df: int) -> float:
    """P(|T| < t) of Student's t with an integer ``df`` >= 1 (Abramowitz & Stegun 26.7.3-4)."""
    theta = math.atan2(t, math.sqrt(df))
    s, c2 = math.sin(theta), math.cos(theta) ** 2
    if df % 2 == 1:
        term, total = 1.0, 1.0 if df > 1 else 0.0
        for k in range(1, (df - 1) // 2):
            term *= c2 * (2 * k) / (2 * k + 1)
            total += term
        return 2.0 / math.pi * (theta + (s * math.cos(theta) * total if df > 1 else 0.0))
    term, total = 1.0, 1.0
    for k in range(1, df // 2):
        term *= c2 * (2 * k - 1) / (2 * k)
        total += term
    return s * total


def t_quantile(confidence: float, df: int) -> float:
    """Two-sided Student-t critical value: P(|T| < t) = confidence (t_{0.975, df} for 0.95).

    Args:
        confidence: e.g. 0.95; df: degrees of freedom (integer >= 1).

    Returns:
        t (12.706 for df = 1, 2.776 for 4, 1.984 for 100 at 0.95).
    """
    lo, hi = 0.0, 1.0
    while _t_two_sided_prob(hi, df) < confidence:
        hi *= 2.0
    for _ in range(200):  # bisection: the probability is monotone in t
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _t_two_sided_prob(mid, df) < confidence else (lo, mid)
        if hi - lo < 1e-12 * hi:
            break
    return 0.5 * (lo + hi)


def mean_ci(values: Iterable[float], confidence: float = CONFIDENCE) -> dict:
    """Mean, sample standard deviation and Student-t confidence half-width of ``values``.

    Returns:
        dict with ``n``, ``mean``, ``std`` (ddof 1), ``ci95`` (half-width t * std / sqrt(n)); std and
        ci95 are None for fewer than 2 values, everything but n is None for none.
    """
    v = [float(x) for x in values]
    n = len(v)
    if n == 0:
        return dict(n=0, mean=None, std=None, ci95=None)
    mean = sum(v) / n
    if n < 2:
        return dict(n=1, mean=mean, std=None, ci95=None)
    std = math.sqrt(sum((x - mean) ** 2 for x in v) / (n - 1))
    return dict(n=n, mean=mean, std=std, ci95=t_quantile(confidence, n - 1) * std / math.sqrt(n))
