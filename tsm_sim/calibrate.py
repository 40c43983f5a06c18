"""``tsm-calibrate``: fit up to three model parameters so that the simulated efficiency c matches the paper.

    tsm-calibrate [SCENE.yaml] [--point KEY=V[,KEY=V]:C ...] [--target RPM=C ...] [--seeds N]
                  [--duration S] [--out DIR] [--param mesh.clearance_ratio [--param KEY ...]]
                  [--bounds LO,HI ...] [--also-friction] [--friction-bounds LO,HI] [--grid N]
                  [--iterations K] [--rounds R] [--set KEY=VALUE ...] [--scheduler ADDRESS] [--workers N]
                  [--quiet]

The first parameter is by default the reduced-hole clearance ratio b/w (``mesh.clearance_ratio``, paper
Eq. 14-16), the paper's own calibration knob; ``--param`` may name it and up to two more (or
``--also-friction``: the particle and wall friction coefficients as one value). Without targets the
targets are every operating point whose efficiency the paper states (``PAPER_POINTS``; docs/model.md
section 9): 40 / 78 / 72 / 58 % at 1 / 50 / 150 / 250 rpm, 76 % at alpha = 0, and about 57.5 % at
eccentricities of 0 and 300 mm. ``--target RPM=C`` gives a speed, ``--point KEY=V,...:C`` any operating
point (its keys are overrides of the scene, e.g. ``machine.alpha_deg=0.0,geometry.inlet_radius_m=0.12:76``).
The scene is the default one (or SCENE.yaml).

Objective: the RMS over the targets of (seed-mean simulated c - target c) [percentage points]. Each
evaluation is a small study (targets x seeds) through the same point runner and point store as
``tsm-study`` (``DIR/points``), so a rerun resumes and repeated values cost nothing; a faulted point makes
its evaluation's residual infinite. Search, bounded to each parameter's allowed range (or ``--bounds``,
one per parameter in order): an even grid of ``--grid`` values including both bounds, then
``--iterations`` golden-section steps inside the bracket around the best grid value, one coordinate at a
time (``--rounds`` passes of coordinate descent). The result is the evaluated point with the smallest
residual.

Writes ``DIR/calibration.json`` and ``DIR/calibration.png`` (targets against the fitted values; residual
against the first parameter). Bad input exits 2 with one line; faulted points make the exit code 3.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Callable

from .cli_common import EXIT_BAD_INPUT, EXIT_FAULT, Parser, count, positive, progress
from .scene import SPECS, Scene, SceneError, validate_value
from .study import (
    Point,
    PointStore,
    RunnerHandle,
    StudyError,
    check_scheduler,
    execute,
    jsonable,
    mean_ci,
    parse_overrides,
    point_key,
    seed_list,
    validate_cases,
)

PAPER_TARGETS = ((1.0, 40.0), (50.0, 78.0), (150.0, 72.0), (250.0, 58.0))
# every operating point whose c the paper states (its section 5; docs/model.md section 9): overrides, c [%].
# The paper's 78.2 % at alpha = 1, beta = 0.65 deg and about 80 % at 40 mm are its 50 rpm point (the
# default scene); the inlet radii are those of the paper-fig14 and paper-fig16 presets.
PAPER_POINTS = tuple(({"machine.speed_rpm": rpm}, c) for rpm, c in PAPER_TARGETS) + (
    ({"machine.alpha_deg": 0.0, "geometry.inlet_radius_m": 0.12}, 76.0),
    ({"machine.eccentricity_m": 0.0, "geometry.inlet_radius_m": 0.4}, 57.5),
    ({"machine.eccentricity_m": 0.3, "geometry.inlet_radius_m": 0.4}, 57.5),
)
MAX_PARAMS = 3  # the fitted coordinates: b/w and at most two more
FRICTION = "friction"  # the combined coordinate of --also-friction
FRICTION_KEYS = ("contact.particle.friction", "contact.wall.friction")
INVPHI = (math.sqrt(5.0) - 1.0) / 2.0
DIGITS = 6  # parameter values are rounded so that point keys and reports stay readable


# ----------------------------------------------------------------------------- the search


class Memo:
    """Wraps an objective: evaluations are kept in order and never repeated for the same values.

    Args:
        objective: values {name: float} -> dict with at least ``residual`` (float; inf for a failure).
    """

    def __init__(self, objective: Callable[[dict], dict]):
        self.objective = objective
        self.evaluations: list[dict] = []
        self._seen: dict[tuple, dict] = {}

    def __call__(self, values: dict) -> float:
        """The residual at ``values`` (rounded to DIGITS decimals), evaluated at most once."""
        values = {k: round(float(v), DIGITS) for k, v in values.items()}
        key = tuple(sorted(values.items()))
        if key not in self._seen:
            detail = dict(self.objective(values))
            self._seen[key] = dict(
                detail, values=values, residual=float(detail["residual"]), index=len(self.evaluations)
            )
            self.evaluations.append(self._seen[key])
        return self._seen[key]["residual"]

    def best(self) -> dict:
        """The evaluation with the smallest residual (the first of equal ones)."""
        return min(self.evaluations, key=lambda e: (e["residual"], e["index"]))


def golden_section(f: Callable[[float], float], a: float, b: float, iterations: int) -> None:
    """Golden-section steps on [a, b]: two interior points, then one new point per step (``iterations``
    evaluations in all, fewer when the interval shrinks to the rounding)."""
    if iterations < 1 or b - a <= 10.0**-DIGITS:
        return
    c, d = b - INVPHI * (b - a), a + INVPHI * (b - a)
    fc = f(c)
    if iterations < 2:
        return
    fd = f(d)
    for _ in range(iterations - 2):
        if fc <= fd:
            b, d, fd = d, c, fc
            c = b - INVPHI * (b - a)
            fc = f(c)
        else:
            a, c, fc = c, d, fd
            d = a + INVPHI * (b - a)
            fd = f(d)


def bounded_search(f: Callable[[float], float], lo: float, hi: float, grid: int, iterations: int) -> float:
    """Minimise f on [lo, hi]: an even grid of ``grid`` values (both bounds included), then golden-section
    steps in the bracket of the best grid value's neighbours. Every evaluated x lies in [lo, hi].

    Returns:
        the grid value or golden-section point with the smallest f seen by this search.
    """
    xs = [lo + (hi - lo) * i / (grid - 1) for i in range(grid)] if grid > 1 else [0.5 * (lo + hi)]
    seen = {}

    def g(x: float) -> float:
        x = min(max(x, lo), hi)
        seen[x] = f(x)
        return seen[x]

    fx = [g(x) for x in xs]
    i = min(range(len(xs)), key=lambda k: fx[k])
    a = xs[max(i - 1, 0)] if grid > 1 else lo
    b = xs[min(i + 1, len(xs) - 1)] if grid > 1 else hi
    golden_section(g, a, b, iterations)
    return min(seen, key=lambda x: seen[x])


def fit(
    objective: Callable[[dict], dict],
    space: list[tuple[str, float, float]],
    start: dict,
    grid: int = 5,
    iterations: int = 6,
    rounds: int = 2,
) -> dict:
    """Bounded minimisation of ``objective`` over ``space`` (coordinate descent for several coordinates).

    Args:
        objective: values {name: float} -> dict with ``residual`` (and anything to keep);
        space: [(name, lo, hi)]; start: initial values of the coordinates not yet searched;
        grid, iterations: per 1-D search (see :func:`bounded_search`); rounds: passes over the coordinates
            (1 for a single coordinate).

    Returns:
        dict: ``best`` (the evaluation with the smallest residual: ``values``, ``residual``, ...) and
        ``evaluations`` (all, in order).
    """
    memo = Memo(objective)
    current = {name: min(max(start.get(name, 0.5 * (lo + hi)), lo), hi) for name, lo, hi in space}
    for _ in range(rounds if len(space) > 1 else 1):
        for name, lo, hi in space:
            current[name] = bounded_search(lambda x: memo({**current, name: x}), lo, hi, grid, iterations)
    return dict(best=memo.best(), evaluations=memo.evaluations)


# ----------------------------------------------------------------------------- the simulated objective


def scene_changes(values: dict) -> dict:
    """Scene overrides of a set of coordinates (``friction`` sets both friction coefficients)."""
    out = {}
    for name, v in values.items():
        for key in FRICTION_KEYS if name == FRICTION else (name,):
            out[key] = float(v)
    return out


def point_label(params: dict) -> str:
    """A target point's label: its overrides as key=value, comma-separated."""
    return ", ".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in params.items())


class SimObjective:
    """c at the target points from simulations, against the targets (RMS residual in percentage points).

    Args:
        base: flat base scene; targets: [(overrides, c %)]; seeds: seed list; duration: simulated [s];
        store: PointStore; runner: RunnerHandle; on_point: called with each finished record.
    """

    def __init__(self, base, targets, seeds, duration, store, runner, on_point=None):
        self.base, self.targets, self.seeds, self.duration = base, targets, seeds, duration
        self.store, self.runner, self.on_point = store, runner, on_point
        self.counts = {"run": 0, "resumed": 0, "points": 0}

    def points(self, values: dict) -> list[Point]:
        """targets x seeds points at the coordinates ``values``."""
        out = []
        for i, (over, _) in enumerate(self.targets):
            params = {**over, **scene_changes(values)}
            for seed in self.seeds:
                flat = {**self.base, **params, "solver.seed": seed}
                out.append(Point(i, params, seed, self.duration, flat, point_key(flat, seed, self.duration)))
        return out

    def _done(self, rec: dict, resumed: bool) -> None:
        self.counts["resumed" if resumed else "run"] += 1
        if self.on_point:
            self.on_point(rec, resumed)

    def __call__(self, values: dict) -> dict:
        """Run (or load) the evaluation's points; returns residual, per-target statistics, faults."""
        pts = self.points(values)
        self.counts["points"] += len(pts)
        records, errors = execute(pts, self.store, self.runner.get, self._done)
        per_target, faults = (
            [],
            [dict(seed=p.seed, point=point_label(self.targets[p.case][0]), fault=msg) for p, msg in errors],
        )
        for i, (over, target) in enumerate(self.targets):
            recs = [r for r in records if r is not None and r["case"] == i]
            label = point_label(over)
            faults += [dict(seed=r["seed"], point=label, fault=r["fault"], key=r["key"]) for r in recs if r["fault"]]
            ok = [r["efficiency"] for r in recs if not r["fault"]]
            per_target.append(
                dict(
                    point=label,
                    params=over,
                    rpm=over.get("machine.speed_rpm", self.base["machine.speed_rpm"]),
                    target=target,
                    per_seed=ok,
                    **mean_ci(ok),
                )
            )
        bad = faults or any(t["mean"] is None for t in per_target)
        residual = (
            math.inf if bad else math.sqrt(sum((t["mean"] - t["target"]) ** 2 for t in per_target) / len(per_target))
        )
        return dict(residual=residual, targets=per_target, faults=faults)


# ----------------------------------------------------------------------------- input


def parse_target(text: str) -> tuple[float, float]:
    """``RPM=C``: a speed within machine.speed_rpm's range and an efficiency in 0..100 %.

    Raises:
        StudyError: one line naming the argument and what is allowed.
    """
    rpm_s, sep, c_s = text.partition("=")
    try:
        rpm, c = float(rpm_s), float(c_s)
    except ValueError:
        raise StudyError(f"--target {text!r}: write RPM=C with two numbers, e.g. 50.0=78.0") from None
    if not sep or not (math.isfinite(rpm) and math.isfinite(c)):
        raise StudyError(f"--target {text!r}: write RPM=C with two finite numbers, e.g. 50.0=78.0")
    try:
        validate_value("machine.speed_rpm", rpm)
    except SceneError as exc:
        raise StudyError(f"--target {text!r}: {exc}") from None
    if not 0.0 <= c <= 100.0:
        raise StudyError(f"--target {text!r}: the efficiency C = {c:g} is out of range: allowed 0 .. 100 %")
    return rpm, c


def parse_point(text: str) -> tuple[dict, float]:
    """``KEY=V[,KEY=V...]:C``: scene overrides (validated like --set) and an efficiency in 0..100 %.

    Raises:
        StudyError: one line naming the argument and what is allowed.
    """
    keys, sep, c_s = text.rpartition(":")
    try:
        c = float(c_s)
    except ValueError:
        c = math.nan
    if not sep or not keys or not math.isfinite(c):
        raise StudyError(f"--point {text!r}: write KEY=V[,KEY=V...]:C, e.g. machine.alpha_deg=0.0:76.0")
    if not 0.0 <= c <= 100.0:
        raise StudyError(f"--point {text!r}: the efficiency C = {c:g} is out of range: allowed 0 .. 100 %")
    try:
        over = parse_overrides(keys.split(","))
    except (SceneError, StudyError) as exc:
        raise StudyError(f"--point {text!r}: {exc}") from None
    return over, c


def parse_targets(texts: list[str], points: list[str] = ()) -> list[tuple[dict, float]]:
    """All --target (speeds) and --point arguments as [(overrides, c)], the paper's stated points when
    none is given; a speed or a point given twice is refused."""
    speeds = [parse_target(t) for t in texts]
    rpms = [r for r, _ in speeds]
    for r in rpms:
        if rpms.count(r) > 1:
            raise StudyError(f"--target: the speed {r:g} rpm is given twice")
    targets = [({"machine.speed_rpm": r}, c) for r, c in sorted(speeds)] + [parse_point(p) for p in points]
    if not targets:
        return [(dict(o), c) for o, c in PAPER_POINTS]
    seen = [tuple(sorted(o.items())) for o, _ in targets]
    for k in seen:
        if seen.count(k) > 1:
            raise StudyError(f"--point {point_label(dict(k))}: the point is given twice")
    return targets


def parse_bounds(text: str | None, key: str) -> tuple[float, float]:
    """``LO,HI`` within ``key``'s allowed range (its whole range when None)."""
    spec = SPECS[key]
    if text is None:
        return float(spec.lo), float(spec.hi)
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError:
        raise StudyError(f"bounds {text!r} for {key}: write LO,HI, e.g. 0.5,0.9") from None
    if not (spec.lo <= lo < hi <= spec.hi):
        raise StudyError(f"bounds {text!r} for {key}: need {spec.lo} <= LO < HI <= {spec.hi}")
    return lo, hi


def check_params(keys: list[str], also_friction: bool, targets: list[tuple[dict, float]]) -> None:
    """The fitted parameters: double scene parameters, none the targets set, at most MAX_PARAMS (StudyError)."""
    if len(keys) + also_friction > MAX_PARAMS:
        raise StudyError(
            f"--param {' '.join(keys)}{' with --also-friction' if also_friction else ''}: at most "
            f"{MAX_PARAMS} parameters are fitted at once"
        )
    for key in keys:
        if keys.count(key) > 1:
            raise StudyError(f"--param {key} is given twice")
        spec = SPECS.get(key)
        if spec is None:
            validate_value(key, 0.0)  # raises the scene's "unknown key ... (did you mean ...)" error
        if spec.kind != "double":
            raise StudyError(f"--param {key} is a parameter of type {spec.kind}: a double parameter is required")
        if any(key in over for over, _ in targets):
            raise StudyError(f"--param {key}: a target point sets it, so it cannot be fitted")
        if also_friction and key in FRICTION_KEYS:
            raise StudyError(f"--param {key} with --also-friction: the friction is already a coordinate")


# ----------------------------------------------------------------------------- building and running


def build_calibration(args: argparse.Namespace) -> dict:
    """Resolve and validate the command line (nothing is run).

    Returns:
        dict: ``base`` (flat scene), ``scene_file``, ``fixed``, ``targets`` [(overrides, c)], ``space``
        [(name, lo, hi)], ``start``, ``seeds``, ``duration`` [s], ``grid``, ``iterations``, ``rounds``.

    Raises:
        SceneError, StudyError: bad input, one line; every target point at every corner of the search
            space is built as a Simulator first, so a value the search may reach cannot fail later.
    """
    params = args.param or ["mesh.clearance_ratio"]
    targets = parse_targets(args.target, args.point)
    check_params(params, args.also_friction, targets)
    if args.bounds and len(args.bounds) > len(params):
        raise StudyError(f"--bounds is given {len(args.bounds)} times for {len(params)} --param")
    user = parse_overrides(args.set)
    for key in (*params, *(FRICTION_KEYS if args.also_friction else ())):
        if key in user:
            raise StudyError(f"--set {key}: it is set by the calibration, do not give it")
    for over, _ in targets:
        for key in over:
            if key in user:
                raise StudyError(f"--set {key}: a target point sets it, do not give it")
    if args.scene is not None and not os.path.exists(args.scene):
        raise StudyError(f"{args.scene}: no such scene file")
    fixed = user
    scene = Scene.from_file(args.scene, fixed) if args.scene else Scene(fixed)
    bounds = list(args.bounds or []) + [None] * len(params)
    space = [(key, *parse_bounds(b, key)) for key, b in zip(params, bounds)]
    if args.also_friction:
        space.append((FRICTION, *parse_bounds(args.friction_bounds, FRICTION_KEYS[0])))
    start = {**{key: scene[key] for key in params}, FRICTION: scene[FRICTION_KEYS[0]]}
    cal = dict(
        base=scene.as_flat_dict(),
        scene_file=args.scene,
        fixed=fixed,
        targets=targets,
        space=space,
        start=start,
        seeds=seed_list(scene, args.seeds),
        duration=float(args.duration if args.duration is not None else scene["solver.duration_s"]),
        grid=args.grid,
        iterations=args.iterations,
        rounds=args.rounds,
    )
    corners = [{}]
    for name, lo, hi in space:
        corners = [{**c, name: v} for c in corners for v in (lo, hi)]
    validate_cases(cal["base"], [{**over, **scene_changes(c)} for over, _ in targets for c in corners], cal["seeds"][0])
    return cal


def run_calibration(
    cal: dict,
    out: Path,
    scheduler: str | None,
    workers: int | None,
    quiet: bool,
    objective: Callable[[dict], dict] | None = None,
) -> dict:
    """Fit, then write calibration.json and calibration.png under ``out``; returns the result dict.

    Args:
        cal: :func:`build_calibration`'s dict; objective: replaces the simulations (tests).
    """
    bar = _bar(quiet)
    t0 = time.perf_counter()
    try:
        with RunnerHandle(scheduler, workers) as runner:
            sim = SimObjective(
                cal["base"],
                cal["targets"],
                cal["seeds"],
                cal["duration"],
                PointStore(out / "points"),
                runner,
                lambda rec, resumed: bar.update(1) if bar is not None else None,
            )
            found = fit(objective or sim, cal["space"], cal["start"], cal["grid"], cal["iterations"], cal["rounds"])
    finally:
        if bar is not None:
            bar.close()
    result = dict(
        param=cal["space"][0][0],
        params=[n for n, _, _ in cal["space"]],
        also_friction=any(n == FRICTION for n, _, _ in cal["space"]),
        space=[dict(name=n, lo=lo, hi=hi) for n, lo, hi in cal["space"]],
        targets=[
            dict(point=point_label(o), params=o, rpm=o.get("machine.speed_rpm", cal["base"]["machine.speed_rpm"]), c=c)
            for o, c in cal["targets"]
        ],
        seeds=cal["seeds"],
        duration=cal["duration"],
        scene_file=cal["scene_file"],
        fixed=cal["fixed"],
        search=dict(grid=cal["grid"], iterations=cal["iterations"], rounds=cal["rounds"]),
        fitted=found["best"],
        evaluations=found["evaluations"],
        points=dict(sim.counts),
        wall_time=time.perf_counter() - t0,
    )
    (out / "calibration.json").write_text(json.dumps(jsonable(result), indent=1))
    plot_calibration(out / "calibration.png", result)
    return result


def _bar(quiet: bool):
    """A tqdm bar over simulated points when stderr is a terminal (the total is not known ahead)."""
    return progress(None, "point", not quiet)


def print_result(result: dict, out: Path) -> None:
    """The fitted values, the residual and the per-target table on stdout."""
    best = result["fitted"]
    lo_hi = {s["name"]: (s["lo"], s["hi"]) for s in result["space"]}
    for name, v in best["values"].items():
        label = "contact.particle.friction = contact.wall.friction" if name == FRICTION else name
        print(f"fitted {label} = {v:g} (bounds {lo_hi[name][0]:g} .. {lo_hi[name][1]:g})")
    print(f"residual (RMS over {len(result['targets'])} targets) = {best['residual']:.3f} percentage points")
    if "targets" in best:
        width = max(len(t["point"]) for t in best["targets"])
        print(f"{'point':<{width}} {'target c':>9} {'simulated':>10} {'95% CI':>8} {'seeds':>5}")
        for t in best["targets"]:
            mean = f"{t['mean']:10.2f}" if t["mean"] is not None else f"{'-':>10}"
            ci = f"+-{t['ci95']:6.2f}" if t["ci95"] is not None else f"{'-':>8}"
            print(f"{t['point']:<{width}} {t['target']:9.1f} {mean} {ci} {t['n']:>5}")
    pts = result["points"]
    print(
        f"{len(result['evaluations'])} evaluations ({pts['points']} points: {pts['run']} run, "
        f"{pts['resumed']} from {out / 'points'}), {result['wall_time']:.1f} s wall; written: "
        f"{out / 'calibration.json'}, {out / 'calibration.png'}"
    )


def plot_calibration(path: Path, result: dict) -> None:
    """Two panels: target c and the fitted simulation's c (95 % CI) against speed; residual against the
    fitted parameter for every evaluation (coloured by friction with --also-friction)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(13, 5), constrained_layout=True)
    tg = result["targets"]
    x = list(range(len(tg)))
    a1.plot(x, [t["c"] for t in tg], "ks", label="target (paper)")
    fitted = [(i, t) for i, t in enumerate(result["fitted"].get("targets", [])) if t["mean"] is not None]
    if fitted:
        a1.errorbar(
            [i for i, _ in fitted],
            [t["mean"] for _, t in fitted],
            fmt="o",
            capsize=4,
            yerr=[t["ci95"] or 0.0 for _, t in fitted],
            label="simulated at the fitted values",
        )
    a1.set_xticks(
        x,
        [t["point"].replace("machine.", "").replace(", geometry.inlet_radius_m", "\ninlet") for t in tg],
        fontsize=6,
        rotation=30,
        ha="right",
    )
    a1.set(ylabel="efficiency c [%]", title="targets and the fitted values' efficiency")
    name = result["param"]
    ev = [e for e in result["evaluations"] if math.isfinite(e["residual"])]
    x = [e["values"][name] for e in ev]
    y = [e["residual"] for e in ev]
    if result["also_friction"]:
        sc = a2.scatter(x, y, c=[e["values"][FRICTION] for e in ev], cmap="viridis")
        fig.colorbar(sc, ax=a2, label="friction (particle = wall)")
    elif ev:
        a2.plot(*zip(*sorted(zip(x, y))), "o-", ms=4, label="evaluations")
    best = result["fitted"]
    if math.isfinite(best["residual"]):
        a2.plot([best["values"][name]], [best["residual"]], "r*", ms=14, label="fitted")
    n_bad = len(result["evaluations"]) - len(ev)
    a2.set(
        xlabel=name,
        ylabel="residual, RMS of c - target [percentage points]",
        title="residual per evaluation" + (f" ({n_bad} faulted, not shown)" if n_bad else ""),
    )
    for a in (a1, a2):
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def build_parser():
    """The tsm-calibrate argument parser (bad options exit 2 with one line)."""
    p = Parser(
        prog="tsm-calibrate",
        description="Fit up to three model parameters (default "
        "mesh.clearance_ratio) so that the simulated c at target points matches the targets (default: "
        "every point whose c the paper states).",
    )
    p.add_argument("scene", nargs="?", help="scene file (default: the default scene)")
    p.add_argument(
        "--target", action="append", default=[], metavar="RPM=C", help="target efficiency C [%%] at speed RPM"
    )
    p.add_argument(
        "--point",
        action="append",
        default=[],
        metavar="KEY=V[,KEY=V]:C",
        help="target efficiency C [%%] at the operating point given by these scene overrides",
    )
    p.add_argument(
        "--param",
        action="append",
        metavar="KEY",
        help="a fitted parameter (a double; repeatable, up to 3; default mesh.clearance_ratio)",
    )
    p.add_argument(
        "--bounds",
        action="append",
        metavar="LO,HI",
        help="search range of the --param of the same position (default: its allowed range)",
    )
    p.add_argument(
        "--also-friction",
        action="store_true",
        help="fit contact.particle.friction and contact.wall.friction (one value) too",
    )
    p.add_argument("--friction-bounds", metavar="LO,HI", help="friction search range (default 0 .. 2)")
    p.add_argument("--grid", type=count, default=5, help="grid values per coordinate (default 5)")
    p.add_argument("--iterations", type=int, default=6, help="golden-section steps per search (default 6)")
    p.add_argument("--rounds", type=count, default=2, help="coordinate-descent passes with --also-friction")
    p.add_argument("--seeds", type=count, default=2, help="seeds per target speed (default 2)")
    p.add_argument("--duration", type=positive, help="simulated seconds per point (default solver.duration_s)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="fixed scene override")
    p.add_argument("--out", metavar="DIR", default="calibration", help="output folder (default calibration)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="Dask scheduler, e.g. tcp://HOST:PORT")
    p.add_argument("--workers", type=count, help="local worker processes (default os.cpu_count())")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``tsm-calibrate``; returns the exit code (0, 2 bad input, 3 faults, 130 interrupted)."""
    args = build_parser().parse_args(argv)
    try:
        if args.iterations < 0:
            raise StudyError(f"--iterations {args.iterations}: an integer >= 0 is required")
        check_scheduler(args.scheduler, args.workers)
        cal = build_calibration(args)
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        result = run_calibration(cal, out, args.scheduler, args.workers, args.quiet)
    except (SceneError, StudyError, OSError) as exc:
        sys.stderr.write(f"tsm-calibrate: error: {' '.join(str(exc).split())}\n")
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        sys.stderr.write("tsm-calibrate: interrupted; finished points are stored, rerun to resume\n")
        return 130
    print_result(result, out)
    faults = [f for e in result["evaluations"] for f in e.get("faults", [])]
    for f in faults:
        sys.stderr.write(f"tsm-calibrate: fault at {f['point']}, seed {f['seed']}: {f['fault']}\n")
    return EXIT_FAULT if faults else 0


if __name__ == "__main__":
    sys.exit(main())
