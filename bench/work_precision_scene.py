"""Run time against error on the paper's scene: the scene family of bench.work_precision.

A granular flow is chaotic, so settings are compared by statistics over seeds, never by trajectories.
Observables at the end of the run: c (paper Eq. 24), c_i per level (Eq. 23), the sorted counts per level
and the mean residence time of the particles that left. The reference is the finest setting (automatic
step t_c/50, everything else default), its ensemble mean over the seeds with a 95 % confidence interval
(Student t). Each candidate setting (step fraction, stiffness x0.1 / x0.3, integrator, friction
regularisation, deck model, b/w) reports its wall time (kernel time of one run, mean over seeds) and its
error against the reference with the 95 % CI of that difference (Welch). The default is the cheapest
setting whose error stays within the seed-to-seed noise (the CI of the difference contains 0).

The geometric deck model is the accurate reference of the reduced-hole model; b/w is calibrated by
interpolating the reduced-hole c over the b/w values run to the geometric model's c (fitted value,
residual, speed-up).
"""

from __future__ import annotations

import math
import os
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "config" / "paper_continuous.yaml"
REFERENCE = "reference_dt_tc_over_50"
BASE = "dt_tc_over_20"  # the base of the other candidates: the model's original default step, t_c/20
BASE_DIVISOR = {"solver.dt_divisor": 20.0}
# (name, changes): the candidates, each named by what it changes against the base (the paper scene file
# at t_c/20); b/w values for the calibration are added by settings(). Every setting names its step, so the
# ensemble stays comparable when the scene's default step changes (it did: t_c/20 -> t_c/10 from this).
CANDIDATES = [
    (REFERENCE, {"solver.dt_divisor": 50.0}),
    (BASE, dict(BASE_DIVISOR)),
    ("dt_tc_over_10", {"solver.dt_divisor": 10.0}),
    ("stiffness_x0.3", {**BASE_DIVISOR, "contact.particle.stiffness": 3.0e4, "contact.wall.stiffness": 3.0e4}),
    ("stiffness_x0.1", {**BASE_DIVISOR, "contact.particle.stiffness": 1.0e4, "contact.wall.stiffness": 1.0e4}),
    ("position_verlet", {**BASE_DIVISOR, "solver.integrator": "position_verlet"}),
    ("slip_speed_x10", {**BASE_DIVISOR, "contact.slip_speed": 0.1}),
    ("geometric_deck", {**BASE_DIVISOR, "mesh.model": "geometric"}),
]
BASE_BW = 0.8  # the base's b/w (the paper's b = 0.8 w)
BW_VALUES = (0.5, 0.65, 0.9, 0.95, 0.99)  # with the base's 0.8: the reduced-hole curve c(b/w)


def settings(quick):
    """The (name, changes) list to run."""
    out = list(CANDIDATES)
    bws = (BW_VALUES[0], BW_VALUES[-1]) if quick else BW_VALUES
    out += [(f"reduced_hole_bw_{b:g}", {**BASE_DIVISOR, "mesh.clearance_ratio": b}) for b in bws]
    return out


def named_setting(name):
    """(name, changes) of a setting by name: a candidate, or reduced_hole_bw_<b/w> for any b/w."""
    for n, ch in CANDIDATES:
        if n == name:
            return n, ch
    if name.startswith("reduced_hole_bw_"):
        try:
            b = float(name.rsplit("_", 1)[1])
        except ValueError:
            b = math.nan
        if 0.0 <= b < 1.0:
            return name, {**BASE_DIVISOR, "mesh.clearance_ratio": b}
    allowed = ", ".join(n for n, _ in CANDIDATES)
    raise ValueError(f"--setting {name!r} is not a setting: one of {allowed}, or reduced_hole_bw_B with 0 <= B < 1")


def run_point(name, changes, seed, duration):
    """One run (in a worker process): the observables of the paper scene with ``changes`` at ``duration``."""
    from tsm_sim.scene import Scene
    from tsm_sim.simulator import SimulationFault, Simulator

    scene = Scene.from_file(PAPER).with_changes({**changes, "solver.seed": int(seed)})
    sim = Simulator(scene)
    t0 = time.perf_counter()
    fault = None
    try:
        sim.advance(duration)
    except SimulationFault as exc:
        fault = str(exc)
    wall = time.perf_counter() - t0
    s = sim.summary(wall)
    return dict(
        setting=name,
        seed=int(seed),
        c=s["efficiency"],
        c_i=[lv["efficiency"] for lv in s["levels"]],
        sorted=[lv["sorted"] for lv in s["levels"]],
        residence=s["mean_residence_time"],
        wall_time=wall,
        kernel_time=s["kernel_time"],
        steps=s["steps"],
        dt=s["dt"],
        fault=fault,
        sim_time=s["sim_time"],
    )


def t_quantile(df):
    """Two-sided 97.5 % quantile of Student's t with df degrees of freedom (table + asymptote)."""
    table = {
        1: 12.706,
        2: 4.303,
        3: 3.182,
        4: 2.776,
        5: 2.571,
        6: 2.447,
        7: 2.365,
        8: 2.306,
        9: 2.262,
        10: 2.228,
        12: 2.179,
        15: 2.131,
        20: 2.086,
        30: 2.042,
    }
    if df <= 0:
        return math.inf
    keys = sorted(table)
    for k in keys:
        if df <= k:
            return table[k]
    return 1.96 + 2.4 / df


def mean_ci(x):
    """(mean, 95 % CI half width) of the values x."""
    x = np.asarray(x, dtype=np.float64)
    if len(x) < 2:
        return float(x.mean()) if len(x) else math.nan, math.inf
    return float(x.mean()), float(t_quantile(len(x) - 1) * x.std(ddof=1) / math.sqrt(len(x)))


def diff_ci(a, b):
    """(mean(a) - mean(b), 95 % CI half width of the difference), Welch-Satterthwaite."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    va, vb = a.var(ddof=1) / len(a), b.var(ddof=1) / len(b)
    se = math.sqrt(va + vb)
    df = (va + vb) ** 2 / (va**2 / (len(a) - 1) + vb**2 / (len(b) - 1)) if va + vb > 0 else len(a) + len(b) - 2
    return float(a.mean() - b.mean()), float(t_quantile(int(df)) * se)


def run_all(quick, seeds, duration, workers, only=None, done=()):
    """Every setting (or the ``only`` list of (name, changes)) x seed on a process pool, except the points
    in ``done`` (earlier point dicts, kept); returns the point dicts."""
    have = {(p["setting"], p["seed"]) for p in done}
    jobs = [
        (name, ch, seed)
        for name, ch in (only or settings(quick))
        for seed in range(1, seeds + 1)
        if (name, seed) not in have
    ]
    points = list(done)
    if done:
        print(f"  reusing {len(done)} points, running {len(jobs)}")
    ctx = get_context("spawn")
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        futs = [pool.submit(run_point, n, ch, s, duration) for n, ch, s in jobs]
        for k, f in enumerate(as_completed(futs)):
            p = f.result()
            points.append(p)
            print(
                f"  [{k + 1}/{len(jobs)}] {p['setting']:<28} seed {p['seed']}: c = {p['c']:.1f} %, "
                f"{p['wall_time']:.1f} s" + (f"  FAULT {p['fault']}" if p["fault"] else ""),
                flush=True,
            )
    return points


def summarise(points):
    """Per setting: wall time, c with CI, the error against the reference with the CI of the difference."""
    by = {}
    for p in points:
        by.setdefault(p["setting"], []).append(p)
    ref = by[REFERENCE]
    rc = [p["c"] for p in ref]
    rows = []
    for name, pts in by.items():
        c = [p["c"] for p in pts]
        m, ci = mean_ci(c)
        d, dci = diff_ci(c, rc) if name != REFERENCE else (0.0, mean_ci(rc)[1])
        ci_err = np.array([p["c_i"] for p in pts]).mean(0) - np.array([p["c_i"] for p in ref]).mean(0)
        srt = np.array([p["sorted"] for p in pts]).mean(0)
        srt_ref = np.array([p["sorted"] for p in ref]).mean(0)
        res = [p["residence"] for p in pts if p["residence"] is not None]
        res_ref = [p["residence"] for p in ref if p["residence"] is not None]
        rows.append(
            dict(
                setting=name,
                n=len(pts),
                wall_time=float(np.mean([p["wall_time"] for p in pts])),
                c=m,
                c_ci95=ci,
                error=abs(d),
                difference=d,
                difference_ci95=dci,
                within_noise=bool(abs(d) <= dci),
                c_i_rms_error=float(np.sqrt(np.mean(ci_err**2))),
                c_i_mean=np.array([p["c_i"] for p in pts]).mean(0).tolist(),
                steps=float(np.mean([p["steps"] for p in pts])) if all("steps" in p for p in pts) else None,
                sorted_rel_error=float(np.abs(srt - srt_ref).sum() / max(srt_ref.sum(), 1.0)),
                residence=float(np.mean(res)) if res else None,
                residence_rel_error=(
                    abs(np.mean(res) - np.mean(res_ref)) / np.mean(res_ref) if res and res_ref else None
                ),
                faults=sum(p["fault"] is not None for p in pts),
            )
        )
    rows.sort(key=lambda r: r["wall_time"])
    return rows


def choose_default(rows):
    """The cheapest deck-model-preserving setting whose error is within the seed noise."""
    ok = [
        r
        for r in rows
        if r["within_noise"]
        and r["faults"] == 0
        and r["setting"] != REFERENCE
        and not r["setting"].startswith(("reduced_hole_bw", "geometric"))
    ]
    return min(ok, key=lambda r: r["wall_time"])["setting"] if ok else BASE


def calibrate_bw(rows):
    """b/w at which the reduced-hole c equals the geometric deck's c (linear interpolation)."""
    by = {r["setting"]: r for r in rows}
    if "geometric_deck" not in by:
        return None
    target = by["geometric_deck"]["c"]
    pts = [(BASE_BW, by[BASE]["c"])] + [
        (float(n.rsplit("_", 1)[1]), r["c"]) for n, r in by.items() if n.startswith("reduced_hole_bw_")
    ]
    pts.sort()
    bw, cs = np.array([p[0] for p in pts]), np.array([p[1] for p in pts])
    best = None
    bracket = None
    for k in range(len(bw) - 1):
        lo, hi = cs[k] - target, cs[k + 1] - target
        if lo == 0 or lo * hi < 0:
            best = bw[k] + (bw[k + 1] - bw[k]) * (-lo) / (hi - lo) if hi != lo else bw[k]
            bracket = [float(bw[k]), float(bw[k + 1])]
            break
    if best is None:  # no bracket: the b/w run whose c is nearest
        best = float(bw[np.argmin(np.abs(cs - target))])
    fit = float(np.interp(best, bw, cs))
    speed = by["geometric_deck"]["wall_time"] / by[BASE]["wall_time"]
    # the residual of an interpolated fit is 0 by construction; what was measured is the bracket, and how
    # far the per-level efficiencies of the nearest run b/w are from the geometric deck's
    name_of = {BASE_BW: BASE, **{float(n.rsplit("_", 1)[1]): n for n in by if n.startswith("reduced_hole_bw_")}}
    near = min(name_of, key=lambda b: abs(b - best))
    cg = np.array(by["geometric_deck"].get("c_i_mean") or [])
    cn = np.array(by[name_of[near]].get("c_i_mean") or [])
    ci_rms = float(np.sqrt(np.mean((cn - cg) ** 2))) if len(cg) and len(cg) == len(cn) else None
    return dict(
        fitted_bw=float(best),
        geometric_c=target,
        reduced_hole_c_at_fit=fit,
        residual=fit - target,
        interpolated=bracket is not None,
        bracket=bracket,
        bracket_c=[dict(bw=b, c=by[name_of[b]]["c"], c_ci95=by[name_of[b]]["c_ci95"]) for b in bracket]
        if bracket
        else None,
        nearest_run_bw=near,
        nearest_run_c_i_rms_vs_geometric=ci_rms,
        curve=[dict(bw=float(b), c=float(c)) for b, c in pts],
        speed_up=speed,
        geometric_ci95=by["geometric_deck"]["c_ci95"],
    )


def scene_family(quick, seeds=None, duration=None, workers=None, only=None, reuse=None):
    """Run the scene family; returns the JSON keys ``scene``, ``default`` and ``calibration``.

    ``only``: setting names to run (default: all); ``reuse``: an earlier result (the JSON) whose points
    at the same duration are kept and not run again, so seeds can be added to a finished ensemble.
    """
    seeds = seeds or (3 if quick else 5)
    duration = duration or (4.0 if quick else 15.0)
    workers = workers or (os.cpu_count() or 2)
    chosen = [named_setting(n) for n in only] if only else None
    done = []
    if reuse and reuse.get("scene_config", {}).get("duration") == duration:
        done = list(reuse.get("scene_points", []))
    print(
        f"\nScene level: {len(chosen or settings(quick))} settings x {seeds} seeds, {duration:g} s simulated "
        f"each, {workers} workers"
    )
    t0 = time.perf_counter()
    points = run_all(quick, seeds, duration, workers, chosen, done)
    rows = summarise(points)
    return dict(
        scene=rows,
        scene_points=points,
        default=choose_default(rows),
        calibration=calibrate_bw(rows),
        scene_config=dict(
            seeds=max(r["n"] for r in rows),
            duration=duration,
            workers=workers,
            reference=REFERENCE,
            run_time=time.perf_counter() - t0 + (reuse or {}).get("scene_config", {}).get("run_time", 0.0) * bool(done),
        ),
    )


def print_scene_table(result):
    print(
        f"\n{'setting':<28} {'wall s':>7} {'c [%]':>13} {'error':>6} {'95% CI':>7} {'noise?':>6} "
        f"{'c_i rms':>7} {'sorted':>7} {'resid.':>7}"
    )
    for r in result["scene"]:
        res = "-" if r["residence_rel_error"] is None else f"{r['residence_rel_error']:.1%}"
        print(
            f"{r['setting']:<28} {r['wall_time']:7.1f} {r['c']:6.1f} +-{r['c_ci95']:4.1f} {r['error']:6.2f} "
            f"{r['difference_ci95']:7.2f} {'yes' if r['within_noise'] else 'no':>6} {r['c_i_rms_error']:7.2f} "
            f"{r['sorted_rel_error']:7.1%} {res:>7}"
        )
    print(f"chosen default: {result['default']}")
    cal = result["calibration"]
    if cal:
        how = (
            f"interpolated between the runs at b/w = {cal['bracket'][0]:g} and {cal['bracket'][1]:g}"
            if cal["interpolated"]
            else "no bracket: the nearest run"
        )
        print(
            f"b/w calibration: reduced-hole c matches the geometric deck's {cal['geometric_c']:.1f} % "
            f"(+-{cal['geometric_ci95']:.1f}) at b/w = {cal['fitted_bw']:.3f} ({how}; residual "
            f"{cal['residual']:+.2f} points); per-level c_i rms difference at b/w = {cal['nearest_run_bw']:g}: "
            f"{cal['nearest_run_c_i_rms_vs_geometric'] or float('nan'):.1f} points; the geometric deck costs "
            f"{cal['speed_up']:.2f}x the reduced-hole wall time"
        )


def plot_scene(result, outdir):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = result["scene"]
    cal = result.get("calibration")
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(13, 5), gridspec_kw=dict(width_ratios=[3, 2]))
    for r in rows:
        if r["setting"].startswith("reduced_hole_bw_"):
            continue  # drawn in the right-hand panel
        ax.errorbar(
            r["wall_time"],
            r["error"],
            yerr=r["difference_ci95"],
            fmt="o",
            color="tab:green" if r["within_noise"] else "tab:red",
            capsize=3,
        )
        ax.annotate(r["setting"], (r["wall_time"], r["error"]), fontsize=7, xytext=(4, 3), textcoords="offset points")
    ax.set_xlabel("wall time per run [s]")
    ax.set_ylabel("|c - c_reference| [points], bar: 95 % CI of the difference")
    ax.set_title(
        f"Paper scene, {result['scene_config']['duration']:g} s: run time against error\n"
        f"(up to {result['scene_config']['seeds']} seeds; green = within the seed noise)",
        fontsize=10,
    )
    if cal:
        by = {r["setting"]: r for r in rows}
        pts = sorted((float(n.rsplit("_", 1)[1]), r) for n, r in by.items() if n.startswith("reduced_hole_bw_"))
        pts = sorted(pts + [(BASE_BW, by[BASE])], key=lambda p: p[0])
        bx.errorbar(
            [b for b, _ in pts],
            [r["c"] for _, r in pts],
            yerr=[r["c_ci95"] for _, r in pts],
            fmt="o-",
            capsize=3,
            label="reduced hole, c(b/w)",
        )
        g = by["geometric_deck"]
        bx.axhspan(
            g["c"] - g["c_ci95"],
            g["c"] + g["c_ci95"],
            color="tab:orange",
            alpha=0.3,
            label=f"geometric deck {g['c']:.1f} +- {g['c_ci95']:.1f} %",
        )
        bx.axvline(cal["fitted_bw"], color="k", ls=":", label=f"fit b/w = {cal['fitted_bw']:.3f}")
        bx.set_xlabel("hole clearance b/w")
        bx.set_ylabel("c at 15 s [%] (95 % CI)")
        bx.set_title("Calibrating b/w to the geometric deck", fontsize=10)
        bx.legend(fontsize=8)
    fig.tight_layout()
    path = Path(outdir) / "work_precision_scene.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return [str(path)]
