"""PNG plots of a run's report series: efficiency c(t) (paper Fig. 11-16 style) and counts per level."""

import numpy as np


def plot_series(series, path, title=""):
    """Write a two-panel PNG: c(t) cumulative and windowed with c_i(t); sorted and gangue per level.

    Args:
        series: the report rows of Simulator.series (dicts with t, efficiency, efficiency_window, c_i,
            sorted, gangue).
        path: output PNG path.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.array([r["t"] for r in series])
    ci = np.array([r["c_i"] for r in series]) * 100.0
    s = np.array([r["sorted"] for r in series])
    g = np.array([r["gangue"] for r in series])
    m = ci.shape[1]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 4.5), constrained_layout=True)
    a1.plot(t, [r["efficiency"] for r in series], "k-", lw=2.5, label="c (cumulative)")
    a1.plot(t, [r["efficiency_window"] for r in series], "k--", lw=1.5, label="c (window)")
    colors = plt.cm.viridis(np.linspace(0, 0.9, m))
    for k in range(m):
        a1.plot(t, ci[:, k], color=colors[k], lw=1, label=f"c_{k + 1}")
        a2.plot(t, s[:, k], color=colors[k], lw=1.5, label=f"level {k + 1} sorted")
        a2.plot(t, g[:, k], color=colors[k], lw=1, ls=":", label=f"level {k + 1} gangue")
    a1.set(xlabel="simulated time [s]", ylabel="efficiency [%]", ylim=(0, 105), title="screening efficiency")
    a2.set(xlabel="simulated time [s]", ylabel="particles (cumulative)", title="left through the outlets")
    a1.legend(fontsize=8, ncol=2)
    a2.legend(fontsize=7, ncol=2)
    a1.grid(alpha=0.3)
    a2.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.savefig(path, dpi=110)
    plt.close(fig)
