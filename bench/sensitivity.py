"""Sensitivity of the efficiency to the parameters the paper does not state: a tornado at three speeds.

    python -m bench.sensitivity [--speeds 1,50,250] [--seeds 3] [--duration 15] [--workers 2]
                                [--set KEY=VALUE ...] [--out studies/sensitivity]

Each unstated parameter is moved one at a time to a low and a high value around its default, at each
speed, on the default scene (every other value as the scene has it): particle and wall restitution and
friction, the plate dimensions u and e, the outlets' height and width, the feed's drop height, the level
height and the contact stiffness (particle and wall together, before contact.auto_stiffness). The runs go
through tsm-study's point runner and store (``OUT/points``: a rerun resumes). For every parameter and
speed the tornado shows the change of the mean c (the levels reading, the default) from the baseline's
(percentage points, with the 95 % half-width of the difference of the two means); the JSON has the outlets
reading's changes too.

Writes ``OUT/sensitivity.json`` and ``OUT/sensitivity.png``, and copies both to bench/results/.
"""

import argparse
import json
import math
import shutil
from pathlib import Path

from tsm_sim.scene import Scene
from tsm_sim.study import Study, aggregate, parse_overrides, seed_list, validate_cases
from tsm_sim.study import PointStore, RunnerHandle, execute

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"

# (parameter, low, high): what the paper leaves open, around the scene's defaults
PARAMETERS = (
    ("contact.particle.restitution", 0.5, 0.95),
    ("contact.wall.restitution", 0.5, 0.95),
    ("contact.particle.friction", 0.1, 0.6),
    ("contact.wall.friction", 0.1, 0.6),
    ("machine.plate_u_m", 0.05, 0.3),
    ("machine.plate_e_m", 0.05, 0.2),
    ("geometry.outlet_height_m", 0.04, 0.1),
    ("geometry.outlet_width_deg", 10.0, 40.0),
    ("feed.drop_height_m", 0.05, 0.5),
    ("geometry.level_height_m", 0.15, 0.3),
    ("stiffness", 5.0e4, 3.0e5),
)
STIFFNESS_KEYS = ("contact.particle.stiffness", "contact.wall.stiffness")


def changes(name, value):
    """Scene overrides of one parameter value (``stiffness`` sets both stiffnesses)."""
    return {k: value for k in STIFFNESS_KEYS} if name == "stiffness" else {name: value}


def build(speeds, seeds, duration, fixed):
    """The study: per speed the baseline, then each parameter low and high."""
    base = Scene(fixed)
    cases, labels = [], []
    for rpm in speeds:
        cases.append({"machine.speed_rpm": rpm})
        labels.append((rpm, None, None))
        for name, lo, hi in PARAMETERS:
            for which, v in (("low", lo), ("high", hi)):
                cases.append({"machine.speed_rpm": rpm, **changes(name, v)})
                labels.append((rpm, name, which))
    study = Study(
        name="sensitivity",
        title="sensitivity of c to the unstated parameters",
        base=base.as_flat_dict(),
        fixed=fixed,
        sweeps=[],
        cases=cases,
        seeds=seed_list(base, seeds),
        duration=float(duration),
        x_key="machine.speed_rpm",
    )
    validate_cases(study.base, study.cases, study.seeds[0])
    return study, labels


def _diff(a, b):
    """Difference of two mean_ci dicts (a - b) and the half-width of its 95 % interval (quadrature)."""
    if a["mean"] is None or b["mean"] is None:
        return None, None
    ha, hb = a["ci95"] or 0.0, b["ci95"] or 0.0
    return a["mean"] - b["mean"], math.hypot(ha, hb)


def tornado(study, labels, rows, scene):
    """Per speed and parameter: low and high value, the change of c (both readings) from the baseline."""
    out = []
    base = {}
    for (rpm, name, which), row in zip(labels, rows):
        if name is None:
            base[rpm] = row
    for (rpm, name, which), row in zip(labels, rows):
        if name is None:
            continue
        entry = next((e for e in out if e["speed_rpm"] == rpm and e["parameter"] == name), None)
        if entry is None:
            default = scene[STIFFNESS_KEYS[0]] if name == "stiffness" else scene[name]
            entry = dict(
                speed_rpm=rpm,
                parameter=name,
                default=default,
                baseline=base[rpm]["c_levels"]["mean"],
                baseline_outlets=base[rpm]["c_outlets"]["mean"],
            )
            out.append(entry)
        lo_hi = dict(PARAMETERS_BY_NAME[name])
        entry[which] = dict(
            value=lo_hi[which], c_levels=row["c_levels"], c_outlets=row["c_outlets"], n=row["n"], faults=row["faults"]
        )
        entry[f"delta_{which}"], entry[f"delta_{which}_ci95"] = _diff(row["c_levels"], base[rpm]["c_levels"])
        entry[f"delta_outlets_{which}"], _ = _diff(row["c_outlets"], base[rpm]["c_outlets"])
    for e in out:
        e["swing"] = max(abs(e.get("delta_low") or 0.0), abs(e.get("delta_high") or 0.0))
    return out


PARAMETERS_BY_NAME = {n: (("low", lo), ("high", hi)) for n, lo, hi in PARAMETERS}


def plot(entries, path, speeds):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(
        1, len(speeds), figsize=(5.2 * len(speeds), 5.5), constrained_layout=True, squeeze=False, sharey=True
    )
    order = sorted(
        {e["parameter"] for e in entries}, key=lambda n: max(e["swing"] for e in entries if e["parameter"] == n)
    )
    for ax, rpm in zip(axes[0], speeds):
        rows = {e["parameter"]: e for e in entries if e["speed_rpm"] == rpm}
        for y, name in enumerate(order):
            e = rows[name]
            for which, color in (("low", "C0"), ("high", "C3")):
                d = e.get(f"delta_{which}")
                if d is None:
                    continue
                ax.barh(y, d, color=color, alpha=0.75, label=which if y == 0 else None)
                ax.errorbar(d, y, xerr=e.get(f"delta_{which}_ci95") or 0.0, fmt="none", ecolor="k", capsize=2, lw=0.8)
        ax.axvline(0.0, color="k", lw=0.8)
        base = next(iter(rows.values()))["baseline"]
        ax.set(title=f"{rpm:g} rpm (baseline c = {base:.1f} %)", xlabel="change of c [percentage points]")
        ax.set_yticks(
            range(len(order)),
            [f"{n} ({dict(PARAMETERS_BY_NAME[n])['low']:g} / {dict(PARAMETERS_BY_NAME[n])['high']:g})" for n in order],
            fontsize=7,
        )
        ax.grid(alpha=0.3, axis="x")
        ax.legend(fontsize=7)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m bench.sensitivity", description=__doc__.splitlines()[0])
    p.add_argument("--speeds", default="1,50,250", help="machine speeds [rpm], comma-separated")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--duration", type=float, default=15.0)
    p.add_argument("--workers", type=int)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--out", default="studies/sensitivity")
    a = p.parse_args(argv)
    speeds = [float(v) for v in a.speeds.split(",")]
    fixed = parse_overrides(a.set)
    study, labels = build(speeds, a.seeds, a.duration, fixed)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    with RunnerHandle(None, a.workers) as runner:
        records, errors = execute(study.points(), PointStore(out / "points"), runner.get)
    rows = aggregate(study, records)
    entries = tornado(study, labels, rows, Scene(fixed))
    result = dict(
        benchmark="sensitivity",
        speeds=speeds,
        seeds=study.seeds,
        duration=study.duration,
        fixed=fixed,
        parameters=[dict(name=n, low=lo, high=hi) for n, lo, hi in PARAMETERS],
        entries=entries,
        errors=[dict(params=pt.params, seed=pt.seed, error=m) for pt, m in errors],
    )
    (out / "sensitivity.json").write_text(json.dumps(result, indent=1))
    plot(entries, out / "sensitivity.png", speeds)
    RESULTS.mkdir(parents=True, exist_ok=True)
    shutil.copy(out / "sensitivity.json", RESULTS / "sensitivity.json")
    shutil.copy(out / "sensitivity.png", RESULTS / "sensitivity.png")
    for rpm in speeds:
        print(f"{rpm:g} rpm:")
        for e in sorted((e for e in entries if e["speed_rpm"] == rpm), key=lambda e: -e["swing"]):
            fmt = lambda v: "   --" if v is None else f"{v:+5.1f}"  # noqa: E731
            print(
                f"  {e['parameter']:<30} low {fmt(e.get('delta_low'))}  high {fmt(e.get('delta_high'))}  "
                f"(baseline {e['baseline']:.1f} %)"
            )
    print(f"wrote {out / 'sensitivity.json'}, {out / 'sensitivity.png'} (copies in {RESULTS})")


if __name__ == "__main__":
    main()
