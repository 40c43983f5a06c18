"""What a study writes: the statistics per case, results.json, summary.csv, the printed table, and PNG
plots in the paper's form (Alkhaldi & Eberhard 2007, Figs. 12, 14, 15, 16).

- ``c_vs_<key>.png``: the efficiency c [%] against the swept parameter, seed mean with 95 % CI error bars;
  with a second sweep one line per value of it; cases without the swept key (the batch reference of the
  feed study) as horizontal lines with their CI band.
- ``c_t.png``: c(t) [%] per case, the mean over the seeds at each report time (Figs. 12, 14, 15 left).
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np

from ..scene import Scene
from .grid import Study, case_label, format_value
from .stats import mean_ci
from .store import jsonable


# ----------------------------------------------------------------------------- statistics and files


def aggregate(study: Study, records: list[dict | None]) -> list[dict]:
    """Per case, over the seeds without a fault: mean, std and 95 % CI of c, of each c_i and of the
    sorted count of level 1 (the paper's "lowest sorting level"), all in % or counts.

    Returns:
        one dict per case: ``case``, ``label``, ``params``, ``n`` (seeds used), ``faults``, ``c``,
        ``c_i`` (list, level 1 first), ``sorted_level1`` (each a :func:`mean_ci` dict).
    """
    rows = []
    for i, params in enumerate(study.cases):
        recs = [r for r in records if r is not None and r["case"] == i]
        ok = [r for r in recs if not r["fault"]]
        m = len(ok[0]["levels"]) if ok else len(Scene(study.base).radii_per_level())
        rows.append(
            dict(
                case=i,
                label=case_label(params),
                params=params,
                n=len(ok),
                faults=len(recs) - len(ok),
                seeds=[r["seed"] for r in ok],
                c=mean_ci(r["efficiency"] for r in ok),
                c_outlets=mean_ci(r["efficiency_outlets"] for r in ok),
                c_levels=mean_ci(r["efficiency_levels"] for r in ok),
                c_i=[mean_ci(r["levels"][k]["efficiency"] for r in ok) for k in range(m)],
                sorted_level1=mean_ci(r["levels"][0]["sorted"] for r in ok),
                sorted_level1_levels=mean_ci(r["levels"][0]["sorted"] + r["levels"][0]["present_sorted"] for r in ok),
            )
        )
    return rows


def write_csv(path: Path, study: Study, rows: list[dict]) -> None:
    """summary.csv: one line per case, its parameters, then mean / std / ci95 of c, each c_i, s_1, c on both
    readings of tsm_sim.counting and s_1 on the levels reading."""
    keys = list(dict.fromkeys(k for c in study.cases for k in c))
    m = max((len(r["c_i"]) for r in rows), default=0)
    stats = ["c"] + [f"c{k + 1}" for k in range(m)] + ["sorted_level1", "c_outlets", "c_levels", "sorted_level1_levels"]
    header = ["case", "label", *keys, "n", "faults"] + [f"{s}_{q}" for s in stats for q in ("mean", "std", "ci95")]
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        for r in rows:
            cells = [r["c"], *r["c_i"], r["sorted_level1"], r["c_outlets"], r["c_levels"], r["sorted_level1_levels"]]
            w.writerow(
                [
                    r["case"],
                    r["label"],
                    *(_fmt_cell(r["params"].get(k, "")) for k in keys),
                    r["n"],
                    r["faults"],
                    *(_fmt_cell(c[q]) for c in cells for q in ("mean", "std", "ci95")),
                ]
            )


def _fmt_cell(v: Any) -> str:
    """A CSV cell: empty for no value, else the value as a scene file holds it."""
    return "" if v is None or v == "" else format_value(v)


def write_results(out: Path, study: Study, records: list, rows: list, errors: list, wall: float) -> dict:
    """results.json (study, points, grid, faults) and summary.csv under ``out``; returns the results."""
    points = [{k: v for k, v in r.items() if k not in ("scene", "schema")} for r in records if r is not None]
    results = dict(
        study=study.describe(),
        points=points,
        grid=rows,
        wall_time=wall,
        faults=[
            dict(case=r["case"], params=r["params"], seed=r["seed"], key=r["key"], fault=r["fault"])
            for r in records
            if r is not None and r["fault"]
        ],
        errors=[dict(case=p.case, params=p.params, seed=p.seed, key=p.key, error=msg) for p, msg in errors],
    )
    (out / "results.json").write_text(json.dumps(jsonable(results), indent=1))
    write_csv(out / "summary.csv", study, rows)
    return results


def print_table(study: Study, rows: list[dict], out: Path, files: list[str]) -> None:
    """The result table on stdout: one line per case with c (the scene's reading) and its 95 % CI, c on the
    outlets and the levels readings, and the particles sorted at level 1 on both (tsm_sim.counting)."""
    width = max([len(r["label"]) for r in rows] + [4])
    print(
        f"{'case':<{width}}  {'seeds':>5}  {'c [%]':>7}  {'95% CI':>8}  {'outlets':>7}  {'levels':>7}  "
        f"{'s_1 outlets':>11}  {'s_1 levels':>10}"
    )

    def f(ci, w, d=2):
        return f"{ci['mean']:{w}.{d}f}" if ci and ci["mean"] is not None else f"{'-':>{w}}"

    for r in rows:
        c = r["c"]
        ci = f"+-{c['ci95']:6.2f}" if c["ci95"] is not None else f"{'-':>8}"
        print(
            f"{r['label']:<{width}}  {r['n']:>5}  {f(c, 7)}  {ci}  {f(r.get('c_outlets'), 7, 1)}  "
            f"{f(r.get('c_levels'), 7, 1)}  {f(r['sorted_level1'], 11, 1)}  {f(r.get('sorted_level1_levels'), 10, 1)}"
            + (f"  ({r['faults']} faulted)" if r["faults"] else "")
        )
    print("written: " + ", ".join(str(out / f) for f in files))


# ----------------------------------------------------------------------------- plots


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
        path: PNG to write; study: the Study; rows: :func:`aggregate`'s output.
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

    fig, ax = plt.subplots(figsize=(7, 4.5), constrained_layout=True)
    colors = plt.cm.viridis(np.linspace(0, 0.9, max(len(study.cases), 1)))
    for i, params in enumerate(study.cases):
        recs = [r for r in records if r is not None and r["case"] == i and not r["fault"] and r["series"]]
        if not recs:
            continue
        t, c = seed_mean_series(recs)
        ax.plot(t, c, color=colors[i], lw=1.5, label=case_label(params))
    ax.set(
        xlabel="simulated time [s]",
        ylabel="efficiency c [%] (cumulative)",
        ylim=(0, 100),
        title=f"{study.title}: c(t), mean of {len(study.seeds)} seeds",
    )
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
