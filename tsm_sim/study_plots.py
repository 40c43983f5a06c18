"""PNG plots of a parameter study in the paper's form (Alkhaldi & Eberhard 2007, Figs. 12, 14, 15, 16).

- ``c_vs_<key>.png``: the efficiency c [%] against the swept parameter, seed mean with 95 % CI error bars;
  with a second sweep one line per value of it; cases without the swept key (the batch reference of the
  feed study) as horizontal lines with their CI band.
- ``c_t.png``: c(t) [%] per case, the mean over the seeds at each report time (Figs. 12, 14, 15 left).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np


def _numeric(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _distinct(values) -> list:
    """The distinct values in order of appearance (arrays are values too, so no set)."""
    out = []
    for v in values:
        if v not in out:
            out.append(v)
    return out


def _x_positions(values: list) -> tuple[list, list | None]:
    """x coordinates of the swept values: the values themselves if numeric, else 0, 1, ... with labels."""
    if all(_numeric(v) for v in values):
        return [float(v) for v in values], None
    return list(range(len(values))), [str(v) for v in values]


def _plot_reference(ax, row: dict, color) -> None:
    """A case without the x key: a horizontal line at its mean c with its CI band."""
    c = row["c"]
    if c["mean"] is None:
        return
    ax.axhline(c["mean"], color=color, ls="--", lw=1.5, label=row["label"])
    if c["ci95"] is not None:
        ax.axhspan(c["mean"] - c["ci95"], c["mean"] + c["ci95"], color=color, alpha=0.15)


def plot_c_against(path: Path, study, rows: list[dict]) -> None:
    """c against ``study.x_key`` with error bars, one line per value of ``study.line_key``.

    Args:
        path: PNG to write; study: the tsm_sim.study.Study; rows: tsm_sim.study.aggregate's output.
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x_key, line_key = study.x_key, study.line_key
    swept = [r for r in rows if x_key in r["params"]]
    x_values = _distinct(r["params"][x_key] for r in swept)
    xs, ticks = _x_positions(x_values)
    lines = _distinct(r["params"].get(line_key) for r in swept) if line_key else [None]
    fig, ax = plt.subplots(figsize=(7, 4.5), constrained_layout=True)
    colors = plt.cm.viridis(np.linspace(0, 0.85, max(len(lines), 1) + 1))
    for j, lv in enumerate(lines):
        pts = [r for r in swept if line_key is None or r["params"].get(line_key) == lv]
        pts = [r for r in pts if r["c"]["mean"] is not None]
        x = [xs[x_values.index(r["params"][x_key])] for r in pts]
        y = [r["c"]["mean"] for r in pts]
        err = [r["c"]["ci95"] or 0.0 for r in pts]
        label = f"{line_key} = {lv}" if line_key else f"mean of {len(study.seeds)} seeds, 95 % CI"
        ax.errorbar(x, y, yerr=err, marker="o", capsize=4, color=colors[j], label=label)
    for k, r in enumerate(r for r in rows if x_key not in r["params"]):
        _plot_reference(ax, r, plt.cm.tab10(k + 3))
    if ticks:
        ax.set_xticks(xs, ticks)
    ax.set(xlabel=x_key, ylabel="efficiency c [%]", title=study.title)
    ax.title.set_fontsize(9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def seed_mean_series(records: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """(t [s], c [%]) averaged over the records at each report time (cut to the shortest series)."""
    n = min(len(r["series"]) for r in records)
    t = np.array([row["t"] for row in records[0]["series"][:n]])
    c = np.mean([[row["efficiency"] for row in r["series"][:n]] for r in records], axis=0)
    return t, c


def plot_c_t(path: Path, study, records: list[dict | None]) -> None:
    """c(t) per case, the seed mean of the points without a fault.

    Args:
        path: PNG to write; study: the Study; records: the point records (None for failed ones).
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from .study import case_label

    fig, ax = plt.subplots(figsize=(7, 4.5), constrained_layout=True)
    colors = plt.cm.viridis(np.linspace(0, 0.9, max(len(study.cases), 1)))
    for i, params in enumerate(study.cases):
        recs = [r for r in records if r is not None and r["case"] == i and not r["fault"] and r["series"]]
        if not recs:
            continue
        t, c = seed_mean_series(recs)
        ax.plot(t, c, color=colors[i], lw=1.5, label=case_label(params))
    ax.set(xlabel="simulated time [s]", ylabel="efficiency c [%] (cumulative)", ylim=(0, 100),
           title=f"{study.title}: c(t), mean of {len(study.seeds)} seeds")
    ax.title.set_fontsize(9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_study(out: Path, study, rows: list[dict], records: list) -> list[str]:
    """Write both plots of a study under ``out``; returns the file names."""
    name = f"c_vs_{study.x_key.replace('.', '_')}.png"
    plot_c_against(out / name, study, rows)
    plot_c_t(out / "c_t.png", study, records)
    return [name, "c_t.png"]
