"""Parameter studies: grids of scenes x seeds, run in parallel, stored, aggregated, plotted.

    tsm-study SCENE.yaml --sweep KEY=V1,V2,... [--sweep KEY2=...] [--set KEY=VALUE ...] [--seeds N]
              [--duration S] [--out DIR] [--scheduler ADDRESS] [--workers N] [--quiet]
    tsm-study PRESET [--set ...] [--seeds N] [--duration S] [--out DIR] [--scheduler ADDRESS] [--workers N]

A study is a list of *cases* (scene overrides: the cartesian product of the ``--sweep`` values, or a
preset's list) times a list of seeds. One (case, seed) is a *point*: a headless run of
:class:`tsm_sim.simulator.Simulator` over ``duration`` simulated seconds, in a worker process (a local
spawn-context process pool, or a Dask distributed cluster with ``--scheduler``). Every point is stored as
it finishes in ``DIR/points/<key>.json``, the key a hash of the full scene, the seed and the duration, so
an interrupted study resumes where it stopped and points shared by two studies run once. Per case the
seeds give the mean and the 95 % Student-t confidence interval of c and of each c_i (paper Eq. 23-24);
``DIR/results.json``, ``DIR/summary.csv`` and PNG plots in the paper's form (c against the swept
parameter, c(t) per case) are written at the end.

Seeds: N seeds are ``solver.seed`` .. ``solver.seed + N - 1`` of the scene (after ``--set``), so 1..N
with the shipped scenes (``solver.seed: 1``). The simulation is deterministic for a given scene, seed and
duration, so the same point gives the same result on the process pool and on a Dask cluster.

Presets (``PRESETS``) are the paper's studies (Alkhaldi & Eberhard 2007 Figs. 11-16; docs/model.md section 9).

Bad input (key, value, option) exits with code 2 and one line, before any run; a point that ends in a
numerical fault (SimulationFault, or lost particles) is stored with its message, not retried on resume
(delete its file to retry), left out of the statistics, listed at the end, and makes the exit code 3.
"""
from __future__ import annotations

import contextlib
import csv
import hashlib
import itertools
import json
import math
import os
import socket
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Iterable, Iterator

from .scene import SPECS, Scene, SceneError, parse_set_argument, validate_value

from .cli_common import EXIT_BAD_INPUT, EXIT_FAULT, Parser, count, positive, progress
POINT_SCHEMA = 2          # bump when a point file's meaning changes: old files are then rerun
CONFIDENCE = 0.95
SCHEDULER_PROTOCOLS = ("tcp", "tls", "inproc", "ucx", "ws", "wss")
SERIES_KEYS = ("t", "efficiency", "efficiency_window", "efficiency_outlets", "efficiency_levels", "c_i", "sorted",
               "gangue", "present", "present_sorted", "present_gangue", "crossings", "fed", "left", "in_machine")


class StudyError(ValueError):
    """Bad study input (an option, a sweep, a grid point); the message is one line."""


# ----------------------------------------------------------------------------- statistics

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
    for _ in range(200):      # bisection: the probability is monotone in t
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


# ----------------------------------------------------------------------------- the grid

def parse_sweep(text: str) -> tuple[str, list]:
    """Parse ``--sweep KEY=V1,V2,...``: each value YAML, typed and range-checked like ``--set``.

    The list is read as one YAML flow sequence, so array values work too (``KEY=[0.8],[0.8, 0.7]``).

    Raises:
        SceneError / StudyError: no '=', an unknown key, a bad value (one line naming key and value),
            a swept ``solver.seed`` (use --seeds), or a value given twice.
    """
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key or not raw.strip():
        raise StudyError(f"--sweep {text!r}: write KEY=V1,V2,..., e.g. machine.speed_rpm=30.0,50.0")
    if key == "solver.seed":
        raise StudyError("--sweep solver.seed: seeds are not swept, use --seeds N")
    _, values = parse_set_argument(f"{key}=[{raw}]")
    checked = [validate_value(key, v) for v in values]
    for i, v in enumerate(checked):
        if v in checked[:i]:
            raise StudyError(f"--sweep {key}: value {v!r} is given twice")
    return key, checked


def expand_grid(sweeps: list[tuple[str, list]]) -> list[dict]:
    """All combinations of the sweeps (the first sweep varies slowest), one dict of overrides each.

    Args:
        sweeps: [(key, values), ...]; keys must differ.

    Returns:
        [{key1: v1, key2: v2, ...}, ...]: product of the value counts entries; [{}] for no sweeps.
    """
    keys = [k for k, _ in sweeps]
    dup = sorted({k for k in keys if keys.count(k) > 1})
    if dup:
        raise StudyError(f"--sweep {dup[0]} is given twice: give all its values in one --sweep")
    return [dict(zip(keys, combo)) for combo in itertools.product(*(v for _, v in sweeps))]


def seed_list(scene: Scene, n: int) -> list[int]:
    """The study's seeds: ``solver.seed`` .. ``solver.seed + n - 1`` (1..n with the shipped scenes)."""
    first = scene["solver.seed"]
    if first + n - 1 > SPECS["solver.seed"].hi:
        raise StudyError(f"--seeds {n} with solver.seed = {first} goes beyond the largest seed "
                         f"{SPECS['solver.seed'].hi}")
    return list(range(first, first + n))


def point_key(scene_flat: dict, seed: int, duration: float) -> str:
    """Identity of a point: sha1 of the full scene, the seed and the duration (16 hex digits)."""
    blob = json.dumps(dict(schema=POINT_SCHEMA, scene={**scene_flat, "solver.seed": int(seed)},
                           seed=int(seed), duration=repr(float(duration))), sort_keys=True)
    return hashlib.sha1(blob.encode()).hexdigest()[:16]


def case_label(params: dict) -> str:
    """``key=value, key=value`` of a case's overrides ("base scene" for none)."""
    return ", ".join(f"{k}={_fmt_value(v)}" for k, v in params.items()) or "base scene"


def _fmt_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)     # 30.0, not 30: the value as a scene file must hold it
    return str(v)


@dataclass(frozen=True)
class Point:
    """One run of a study: case ``case`` (overrides ``params``) with ``seed`` over ``duration`` [s]."""

    case: int
    params: dict
    seed: int
    duration: float
    scene: dict          # the full flat scene, solver.seed = seed
    key: str


@dataclass
class Study:
    """A validated study: the base scene, the cases, the seeds and the duration [s].

    ``x_key`` is the parameter on the x axis of the c plot, ``line_key`` the one drawn as separate lines;
    ``cases`` may hold cases without ``x_key`` (drawn as horizontal lines, e.g. the batch reference).
    """

    name: str
    title: str
    base: dict
    fixed: dict
    sweeps: list
    cases: list
    seeds: list
    duration: float
    scene_file: str | None = None
    notes: list = field(default_factory=list)
    x_key: str | None = None
    line_key: str | None = None

    def points(self) -> list[Point]:
        """Every (case, seed) of the study, cases in order, seeds inner."""
        out = []
        for i, params in enumerate(self.cases):
            for seed in self.seeds:
                flat = {**self.base, **params, "solver.seed": seed}
                out.append(Point(i, dict(params), seed, self.duration, flat,
                                 point_key(flat, seed, self.duration)))
        return out

    def describe(self) -> dict:
        """The study as JSON-able data (results.json's ``study``)."""
        return dict(name=self.name, title=self.title, scene_file=self.scene_file, fixed=self.fixed,
                    sweeps=[dict(key=k, values=v) for k, v in self.sweeps],
                    cases=[dict(case=i, label=case_label(c), params=c) for i, c in enumerate(self.cases)],
                    seeds=self.seeds, duration=self.duration, notes=self.notes, x_key=self.x_key,
                    line_key=self.line_key, base_scene=self.base)


def validate_cases(base: dict, cases: list[dict], seed: int) -> None:
    """Build every case's scene and Simulator (no step run): the scene's cross checks, the time step
    against t_c, the feed rate and the feed stream against the gyrating inlet are all checked.

    Raises:
        StudyError: one line naming the grid point and the problem.
    """
    from .simulator import Simulator
    for params in cases:
        try:
            Simulator(Scene({**base, **params}), seed=seed)
        except SceneError as exc:
            raise StudyError(f"grid point {case_label(params)}: {exc}") from None


# ----------------------------------------------------------------------------- presets

@dataclass(frozen=True)
class Preset:
    """A study of the paper (docs/model.md section 9): fixed overrides, sweeps, extra cases, defaults."""

    name: str
    figure: str
    title: str
    fixed: dict
    sweeps: tuple
    extra_cases: tuple = ()
    notes: tuple = ()
    seeds: int = 5
    duration: float = 15.0


PRESETS: dict[str, Preset] = {p.name: p for p in (
    Preset("paper-fig11", "Figs. 11-12", "efficiency against machine speed (continuous, 147/s)",
           {}, (("machine.speed_rpm", [1.0, 30.0, 40.0, 50.0, 70.0, 100.0, 150.0, 200.0, 250.0]),),
           notes=("the default scene at every speed: contact.auto_stiffness raises the stiffness where a "
                  "speed's fastest impacts need it (tsm_sim.operating), and the step follows it",
                  "paper: c = 40 % at 1 rpm, about 78 % at 50, 72 % at 150, 58 % at 250 rpm")),
    Preset("paper-fig12", "Figs. 13-14", "efficiency against feed nozzle radius, continuous and batch",
           {"feed.rate_from_nozzle": True, "geometry.inlet_radius_m": 0.3},
           (("feed.nozzle_radius_mm", [30.0, 35.0, 45.0, 60.0, 100.0, 200.0]),),
           extra_cases=({"feed.mode": "batch"},),
           notes=("feed rate from the nozzle radius (Beverloo, 147/s at 30 mm)",
                  "geometry.inlet_radius_m is 0.3 m for every point (the batch case too): the 200 mm "
                  "nozzle's stream needs an inlet of at least 0.243 m at the default eccentricity",
                  "the batch case (feed.mode batch, the whole package at t = 0) is drawn as a "
                  "horizontal line; paper: batch beats continuous while the mesh does not block")),
    Preset("paper-fig13", "Fig. 15c-d", "efficiency against alpha at beta = 0.65 deg",
           {"machine.beta_deg": 0.65}, (("machine.alpha_deg", [0.0, 0.5, 1.0, 1.25, 2.0]),),
           notes=("paper: alpha = 1 deg, beta = 0.65 deg is the optimum at c = 78.2 %",)),
    Preset("paper-fig14", "Fig. 15a-b", "efficiency against beta at alpha = 0",
           {"machine.alpha_deg": 0.0, "geometry.inlet_radius_m": 0.12},
           (("machine.beta_deg", [0.0, 0.65, 1.0, 2.0]),),
           notes=("geometry.inlet_radius_m is 0.12 m for every point: at beta = 2 deg the inlet moves "
                  "0.054 m off the fixed nozzle's axis and the feed stream needs 0.102 m",
                  "paper: at alpha = 0, c rises with beta to 76 % at beta = 0.65 deg")),
    Preset("paper-fig16", "Fig. 16", "efficiency against shaft eccentricity",
           {"geometry.inlet_radius_m": 0.4},
           (("machine.eccentricity_m", [0.0, 0.03, 0.05, 0.1, 0.15, 0.3]),),
           notes=("geometry.inlet_radius_m is 0.4 m for every point: at 0.3 m eccentricity the inlet "
                  "moves 0.28 m off the fixed nozzle's axis (README, stability)",
                  "beta is the model's 0.65 deg as in docs/model.md section 9; the paper's Fig. 16 caption "
                  "says beta = 1 deg (add --set machine.beta_deg=1.0 for that)",
                  "paper: 0 and 300 mm give about 55-60 %, about 40 mm about 80 %; see sorted_level1 "
                  "in summary.csv for Fig. 16a")),
)}


# ----------------------------------------------------------------------------- building a study

def _overrides(set_args: list[str]) -> dict:
    """``--set`` arguments as {key: validated value}; a key given twice is refused."""
    out: dict = {}
    for text in set_args:
        key, value = parse_set_argument(text)
        if key in out:
            raise StudyError(f"--set {key} is given twice")
        out[key] = validate_value(key, value)
    return out


def _grid_of(target: str, sweeps: list[str]) -> tuple[Preset | None, list]:
    """The preset named ``target`` (or None for a scene file) and the parsed sweeps (StudyError)."""
    preset = PRESETS.get(target)
    if preset is not None:
        if sweeps:
            raise StudyError(f"{target} is a preset with its own grid: --sweep is not allowed "
                             f"(give a scene file to sweep freely)")
        return preset, [(k, list(v)) for k, v in preset.sweeps]
    if not os.path.exists(target):
        raise StudyError(f"{target}: no such scene file and not a preset ({', '.join(PRESETS)})")
    if not sweeps:
        raise StudyError(f"{target}: give at least one --sweep KEY=V1,V2,... (or a preset: "
                         f"{', '.join(PRESETS)})")
    return None, [parse_sweep(s) for s in sweeps]


def build_study(target: str, sweeps: list[str], sets: list[str], seeds: int | None,
                duration: float | None) -> Study:
    """Resolve the command line into a validated :class:`Study` (nothing is run).

    Args:
        target: a preset name or a scene file; sweeps, sets: the raw --sweep / --set arguments;
        seeds: number of seeds (None: 1, or the preset's); duration: simulated seconds per point
            (None: the scene's solver.duration_s, or the preset's).

    Raises:
        SceneError, StudyError: bad input, one line.
    """
    preset, parsed = _grid_of(target, sweeps)
    user = _overrides(sets)
    for key, _ in parsed:
        if key in user:
            raise StudyError(f"{key} is both swept and given with --set: give it once")
    fixed = {**(preset.fixed if preset else {}), **user}
    scene = Scene(fixed) if preset else Scene.from_file(target, fixed)
    dur = duration if duration is not None else (preset.duration if preset else scene["solver.duration_s"])
    study = Study(name=preset.name if preset else Path(target).stem,
                  title=f"{preset.name} ({preset.figure}): {preset.title}" if preset else
                  f"{target}: sweep of {', '.join(k for k, _ in parsed)}",
                  base=scene.as_flat_dict(), fixed=fixed, sweeps=parsed,
                  cases=expand_grid(parsed) + [dict(c) for c in (preset.extra_cases if preset else ())],
                  seeds=seed_list(scene, seeds if seeds is not None else (preset.seeds if preset else 1)),
                  duration=float(dur), scene_file=None if preset else target,
                  notes=list(preset.notes) if preset else [], x_key=parsed[0][0],
                  line_key=parsed[1][0] if len(parsed) > 1 else None)
    validate_cases(study.base, study.cases, study.seeds[0])
    return study


# ----------------------------------------------------------------------------- the worker

_WORKER = {"ready": False}


def _prepare_worker() -> float:
    """Once per worker process: the kernels compiled (or loaded from the cache). Points run side by side,
    one per core, each on one thread (the engine's default).

    Returns:
        the warm-up time [s] (0 after the first call in this process).
    """
    if _WORKER["ready"]:
        return 0.0
    from .simulator import warm_up
    jit = warm_up()
    _WORKER["ready"] = True
    return jit


def _series(rows: list[dict]) -> list[dict]:
    """The report rows a study keeps, c_i in percent (the simulator's rows hold fractions)."""
    out = []
    for r in rows:
        row = {k: r[k] for k in SERIES_KEYS}
        row["c_i"] = [100.0 * v for v in r["c_i"]]
        out.append(row)
    return out


def run_point(scene_flat: dict, seed: int, duration: float) -> dict:
    """Run one point in this process (the worker function of the pool and of Dask; picklable).

    Args:
        scene_flat: a flat scene dict (Scene.as_flat_dict); seed: random seed; duration: simulated [s].

    Returns:
        JSON-able dict: ``efficiency`` (c, %), ``levels``, ``series`` (c(t), c_i(t) [%] ...), ``fed``,
        ``in_machine``, ``left``, ``lost``, ``sim_time``, ``wall_time`` [s] (this run, JIT excluded),
        ``jit_time`` [s], ``state_sha1`` (the final particle state, a determinism check), ``fault``
        (None, or the message of a SimulationFault or of lost particles), ``fault_info``, ``worker``.
    """
    jit = _prepare_worker()
    from .simulator import SimulationFault, Simulator
    t0 = time.perf_counter()
    sim = Simulator(Scene(scene_flat), seed=seed)
    fault, info = None, None
    try:
        sim.advance(duration)
    except SimulationFault as exc:
        fault, info = str(exc), exc.info
    sim.report()
    wall = time.perf_counter() - t0
    s = sim.summary(wall)
    if fault is None and s["lost"]:
        fault = f"{s['lost']} particles lost (numerical fault): {s['lost_events'][0]}"
    digest = hashlib.sha1(b"".join(a.tobytes() for a in (sim.state.pos, sim.state.vel, sim.state.pid)))
    return dict(efficiency=s["efficiency"], efficiency_outlets=s["efficiency_outlets"],
                efficiency_levels=s["efficiency_levels"], motion=s["motion"], counting=s["counting"],
                levels=s["levels"], series=_series(s["series"]), fed=s["fed"],
                in_machine=s["in_machine"], left=s["left"], lost=s["lost"], sim_time=s["sim_time"],
                wall_time=wall, jit_time=jit, steps=s["steps"], state_sha1=digest.hexdigest(),
                fault=fault, fault_info=info, worker=f"{socket.gethostname()}:{os.getpid()}")


# ----------------------------------------------------------------------------- runners

@contextlib.contextmanager
def _environment(**values: str):
    """Set environment variables for the block (what spawned workers inherit), then restore them."""
    old = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


class LocalRunner:
    """Runs points on a local process pool (spawn: a fresh interpreter per worker, no forked numba state).

    Args:
        workers: worker processes (None: os.cpu_count()).
    """

    def __init__(self, workers: int | None = None):
        self.workers = workers or os.cpu_count() or 1
        self._pool: ProcessPoolExecutor | None = None

    def run(self, points: list[Point]) -> Iterator[tuple[Point, Any]]:
        """Yield (point, result dict or the exception it raised) as points finish."""
        if self._pool is None:
            self._pool = ProcessPoolExecutor(max_workers=min(self.workers, max(len(points), 1)),
                                             mp_context=get_context("spawn"))
        # Workers start during submit(); NUMBA_NUM_THREADS must be in their environment before numba
        # is imported there, so that they do not start one thread per core each.
        with _environment(NUMBA_NUM_THREADS="1"):
            futures = {self._pool.submit(run_point, p.scene, p.seed, p.duration): p for p in points}
        for fut in as_completed(futures):
            exc = fut.exception()
            yield futures[fut], (exc if exc is not None else fut.result())

    def close(self, abort: bool = False) -> None:
        """Stop the workers; points not started are cancelled.

        Args:
            abort: also kill the points running now (an interrupted study: they would otherwise be
                waited for, and are not stored, so a rerun does them again).
        """
        if self._pool is None:
            return
        if abort:
            # ProcessPoolExecutor has no public way to stop a running task before Python 3.14
            for proc in list(getattr(self._pool, "_processes", {}).values()):
                proc.terminate()
        self._pool.shutdown(wait=not abort, cancel_futures=True)
        self._pool = None


class DaskRunner:
    """Runs points on a Dask distributed cluster (``dask.distributed.Client(address)``).

    Workers need this package importable; start them with one thread each so that points do not share
    a process: ``NUMBA_NUM_THREADS=1 dask worker tcp://HOST:PORT --nthreads 1``.

    Raises:
        StudyError: the scheduler cannot be reached.
    """

    def __init__(self, address: str, timeout_s: float = 20.0):
        from dask.distributed import Client
        try:
            self.client = Client(address, timeout=f"{timeout_s}s")
        except (OSError, TimeoutError) as exc:
            raise StudyError(f"--scheduler {address}: cannot connect: {' '.join(str(exc).split())}") from None

    def run(self, points: list[Point]) -> Iterator[tuple[Point, Any]]:
        """Yield (point, result dict or the exception it raised) as points finish."""
        from dask.distributed import as_completed as dask_completed
        futures = {self.client.submit(run_point, p.scene, p.seed, p.duration, key=f"tsm-point-{p.key}",
                                      pure=False, retries=0): p for p in points}
        self._futures = list(futures)
        for fut in dask_completed(futures):
            exc = fut.exception()
            yield futures[fut], (exc if exc is not None else fut.result())

    def close(self, abort: bool = False) -> None:
        """Disconnect (the cluster keeps running); ``abort`` cancels the points not finished."""
        if abort and getattr(self, "_futures", None):
            self.client.cancel(self._futures)
        self.client.close()


class RunnerHandle:
    """Creates the runner on first use and keeps it (warm workers) until :meth:`close`.

    Args:
        scheduler: Dask scheduler address, or None for the local pool; workers: local pool size.
    """

    def __init__(self, scheduler: str | None = None, workers: int | None = None):
        self.scheduler, self.workers = scheduler, workers
        self._runner = None

    def get(self):
        """The DaskRunner (``scheduler`` given) or LocalRunner, created on the first call."""
        if self._runner is None:
            self._runner = DaskRunner(self.scheduler) if self.scheduler else LocalRunner(self.workers)
        return self._runner

    def close(self, abort: bool = False) -> None:
        """Close the runner if one was made (``abort``: stop the points running now too)."""
        if self._runner is not None:
            self._runner.close(abort)
            self._runner = None

    def __enter__(self) -> "RunnerHandle":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(abort=exc_type is not None)


def check_scheduler(address: str | None, workers: int | None) -> None:
    """Refuse a malformed --scheduler address, or --workers with a cluster (StudyError)."""
    if address is None:
        return
    proto, sep, rest = address.partition("://")
    if not sep or proto not in SCHEDULER_PROTOCOLS or not rest:
        raise StudyError(f"--scheduler {address!r}: expected an address like tcp://HOST:PORT "
                         f"(protocols: {', '.join(SCHEDULER_PROTOCOLS)})")
    if workers is not None:
        raise StudyError("--workers is for the local process pool: a Dask cluster has its own workers")


# ----------------------------------------------------------------------------- the point store

class PointStore:
    """One JSON file per finished point under ``root`` (``<key>.json``), written atomically."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)

    def path(self, key: str) -> Path:
        return self.root / f"{key}.json"

    def load(self, point: Point) -> dict | None:
        """The stored record of ``point``, or None (missing, unreadable or of another schema)."""
        try:
            rec = json.loads(self.path(point.key).read_text())
        except (OSError, ValueError):
            return None
        if not isinstance(rec, dict) or rec.get("key") != point.key or rec.get("schema") != POINT_SCHEMA:
            return None
        return {**rec, "case": point.case, "params": point.params}   # this study's names for it

    def save(self, point: Point, result: dict) -> dict:
        """Store a finished point (result of run_point) and return the record."""
        rec = dict(schema=POINT_SCHEMA, key=point.key, case=point.case, params=point.params, seed=point.seed,
                   duration=point.duration, **result, scene=point.scene)
        self.root.mkdir(parents=True, exist_ok=True)
        tmp = self.path(point.key).with_suffix(f".tmp{os.getpid()}")
        tmp.write_text(json.dumps(_jsonable(rec)))
        os.replace(tmp, self.path(point.key))   # a study killed mid-write leaves no half file
        return rec


def _jsonable(obj: Any) -> Any:
    """NaN and infinity as None (strict JSON), numpy scalars as Python ones."""
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if hasattr(obj, "item") and not isinstance(obj, (str, bytes)):
        return _jsonable(obj.item())
    return obj


def execute(points: list[Point], store: PointStore, get_runner, on_done=None) -> tuple[list, list]:
    """Run the points not yet in ``store``; returns (records in the order of ``points``, errors).

    Args:
        points: the points; store: where finished points are kept;
        get_runner: () -> runner (e.g. RunnerHandle.get), called only if a point has to run;
        on_done: called with (record, resumed: bool) for every point.

    Returns:
        records (dicts; None for a point whose worker raised something other than a simulation fault),
        errors: [(point, message)] for those (not stored: they run again next time).
    """
    by_key, todo = {}, []
    for p in points:
        rec = store.load(p)
        if rec is None:
            todo.append(p)
            continue
        by_key[p.key] = rec
        if on_done:
            on_done(_for_point(rec, p), True)
    errors = []
    if todo:
        for p, outcome in get_runner().run(_unique(todo)):
            if isinstance(outcome, BaseException):
                errors.append((p, f"{type(outcome).__name__}: {' '.join(str(outcome).split())}"))
                continue
            by_key[p.key] = store.save(p, outcome)
            if on_done:
                on_done(_for_point(by_key[p.key], p), False)
    return [_for_point(by_key.get(p.key), p) for p in points], errors


def _unique(points: list[Point]) -> list[Point]:
    """Points with distinct keys (two cases may describe the same scene)."""
    seen, out = set(), []
    for p in points:
        if p.key not in seen:
            seen.add(p.key)
            out.append(p)
    return out


def _for_point(rec: dict | None, p: Point) -> dict | None:
    return None if rec is None else {**rec, "case": p.case, "params": p.params}


# ----------------------------------------------------------------------------- aggregation and files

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
        rows.append(dict(case=i, label=case_label(params), params=params, n=len(ok),
                         faults=len(recs) - len(ok), seeds=[r["seed"] for r in ok],
                         c=mean_ci(r["efficiency"] for r in ok),
                         c_outlets=mean_ci(r["efficiency_outlets"] for r in ok),
                         c_levels=mean_ci(r["efficiency_levels"] for r in ok),
                         c_i=[mean_ci(r["levels"][k]["efficiency"] for r in ok) for k in range(m)],
                         sorted_level1=mean_ci(r["levels"][0]["sorted"] for r in ok),
                         sorted_level1_levels=mean_ci(r["levels"][0]["sorted"] + r["levels"][0]["present_sorted"]
                                                      for r in ok)))
    return rows


def write_csv(path: Path, study: Study, rows: list[dict]) -> None:
    """summary.csv: one line per case, its parameters, then mean / std / ci95 of c, each c_i, s_1, c on both
    readings of tsm_sim.counting and s_1 on the levels reading."""
    keys = list(dict.fromkeys(k for c in study.cases for k in c))
    m = max((len(r["c_i"]) for r in rows), default=0)
    stats = ["c"] + [f"c{k + 1}" for k in range(m)] + ["sorted_level1", "c_outlets", "c_levels",
                                                        "sorted_level1_levels"]
    header = ["case", "label", *keys, "n", "faults"] + [f"{s}_{q}" for s in stats for q in ("mean", "std", "ci95")]
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        for r in rows:
            cells = [r["c"], *r["c_i"], r["sorted_level1"], r["c_outlets"], r["c_levels"], r["sorted_level1_levels"]]
            w.writerow([r["case"], r["label"], *(_fmt_cell(r["params"].get(k, "")) for k in keys), r["n"],
                        r["faults"], *(_fmt_cell(c[q]) for c in cells for q in ("mean", "std", "ci95"))])


def _fmt_cell(v: Any) -> str:
    if v is None or v == "":
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    return str(v)


def write_results(out: Path, study: Study, records: list, rows: list, errors: list, wall: float) -> dict:
    """results.json (study, points, grid, faults) and summary.csv under ``out``; returns the results."""
    points = [{k: v for k, v in r.items() if k not in ("scene", "schema")} for r in records if r is not None]
    results = dict(study=study.describe(), points=points, grid=rows, wall_time=wall,
                   faults=[dict(case=r["case"], params=r["params"], seed=r["seed"], key=r["key"], fault=r["fault"])
                           for r in records if r is not None and r["fault"]],
                   errors=[dict(case=p.case, params=p.params, seed=p.seed, key=p.key, error=msg)
                           for p, msg in errors])
    (out / "results.json").write_text(json.dumps(_jsonable(results), indent=1))
    write_csv(out / "summary.csv", study, rows)
    return results


# ----------------------------------------------------------------------------- the command line

def build_parser():
    """The tsm-study argument parser (bad options exit 2 with one line)."""
    presets = "; ".join(f"{p.name}: {p.figure}, {p.title}" for p in PRESETS.values())
    p = Parser(prog="tsm-study", description="Parameter study: a grid of scenes x seeds, run in parallel; "
                "results.json, summary.csv and PNG plots in DIR.", epilog=f"Presets: {presets}.")
    p.add_argument("target", metavar="SCENE.yaml|PRESET", help="scene file, or a preset of the paper")
    p.add_argument("--sweep", action="append", default=[], metavar="KEY=V1,V2,...",
                   help="swept key and its values (YAML, typed like --set); several --sweep make a grid")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="fixed override of the scene")
    p.add_argument("--seeds", type=count, help="seeds per grid point: solver.seed .. solver.seed+N-1 "
                   "(default 1; presets 5)")
    p.add_argument("--duration", type=positive, help="simulated seconds per point "
                   "(default solver.duration_s; presets 15)")
    p.add_argument("--out", metavar="DIR", help="output folder (default studies/NAME); rerun to resume")
    p.add_argument("--scheduler", metavar="ADDRESS", help="Dask scheduler, e.g. tcp://HOST:PORT "
                   "(default: a local process pool)")
    p.add_argument("--workers", type=count, help="local worker processes (default os.cpu_count())")
    p.add_argument("--quiet", action="store_true", help="no progress bar or per-point lines")
    return p


def _progress(total: int, enabled: bool):
    """A tqdm bar over points when stderr is a terminal, else None."""
    return progress(total, "point", enabled)


def _reporter(total: int, quiet: bool):
    """on_done callback for :func:`execute` (the bar on a terminal, else one line per run point), the
    bar (or None) and the counts {"run": n, "resumed": n}."""
    bar = _progress(total, sys.stderr.isatty() and not quiet)
    counts = {"run": 0, "resumed": 0}

    def on_done(rec: dict, resumed: bool) -> None:
        counts["resumed" if resumed else "run"] += 1
        what = "fault" if rec["fault"] else f"c = {rec['efficiency']:.1f} %"
        if bar is not None:
            bar.update(1)
            bar.set_postfix_str(f"{case_label(rec['params'])} seed {rec['seed']}: {what}", refresh=False)
        elif not quiet and not resumed:
            sys.stderr.write(f"[{counts['run'] + counts['resumed']}/{total}] {case_label(rec['params'])}, "
                             f"seed {rec['seed']}: {what} ({rec['wall_time']:.1f} s)\n")
    return on_done, bar, counts


def print_table(study: Study, rows: list[dict], out: Path, files: list[str]) -> None:
    """The result table on stdout: one line per case with c (the scene's reading) and its 95 % CI, c on the
    outlets and the levels readings, and the particles sorted at level 1 on both (tsm_sim.counting)."""
    width = max([len(r["label"]) for r in rows] + [4])
    print(f"{'case':<{width}}  {'seeds':>5}  {'c [%]':>7}  {'95% CI':>8}  {'outlets':>7}  {'levels':>7}  "
          f"{'s_1 outlets':>11}  {'s_1 levels':>10}")

    def f(ci, w, d=2):
        return f"{ci['mean']:{w}.{d}f}" if ci and ci["mean"] is not None else f"{'-':>{w}}"
    for r in rows:
        c = r["c"]
        ci = f"+-{c['ci95']:6.2f}" if c["ci95"] is not None else f"{'-':>8}"
        print(f"{r['label']:<{width}}  {r['n']:>5}  {f(c, 7)}  {ci}  {f(r.get('c_outlets'), 7, 1)}  "
              f"{f(r.get('c_levels'), 7, 1)}  {f(r['sorted_level1'], 11, 1)}  {f(r.get('sorted_level1_levels'), 10, 1)}"
              + (f"  ({r['faults']} faulted)" if r["faults"] else ""))
    print("written: " + ", ".join(str(out / f) for f in files))


def run_study(study: Study, out: Path, scheduler: str | None = None, workers: int | None = None,
              quiet: bool = False, plots: bool = True) -> int:
    """Run (or resume) ``study`` into ``out``, write results, plots and the table; returns the exit code."""
    points = study.points()
    print(study.title, flush=True)
    for note in study.notes:    # what a preset fixed, and why, is said before its runs start
        print(f"note: {note}", flush=True)
    on_done, bar, counts = _reporter(len(points), quiet)
    t0 = time.perf_counter()
    try:
        with RunnerHandle(scheduler, workers) as runner:
            records, errors = execute(points, PointStore(out / "points"), runner.get, on_done)
    finally:
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - t0
    rows = aggregate(study, records)
    write_results(out, study, records, rows, errors, wall)
    files = ["results.json", "summary.csv"]
    if plots:
        from .study_plots import plot_study
        files += plot_study(out, study, rows, records)
    print_table(study, rows, out, files)
    print(f"{len(points)} points ({len(study.cases)} cases x {len(study.seeds)} seeds, {study.duration:g} s "
          f"simulated each): {counts['run']} run, {counts['resumed']} resumed from {out / 'points'}, "
          f"{wall:.1f} s wall")
    return _report_faults(records, errors)


def _report_faults(records: list, errors: list) -> int:
    """List faulted and failed points on stderr; returns 3 if there are any, else 0."""
    bad = [r for r in records if r is not None and r["fault"]]
    for r in bad:
        sys.stderr.write(f"tsm-study: fault at {case_label(r['params'])}, seed {r['seed']} "
                         f"(points/{r['key']}.json): {r['fault']}\n")
    for p, msg in errors:
        sys.stderr.write(f"tsm-study: error at {case_label(p.params)}, seed {p.seed}: {msg} "
                         f"(not stored: it runs again next time)\n")
    return EXIT_FAULT if bad or errors else 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``tsm-study``; returns the exit code (0, 2 bad input, 3 faults, 130 interrupted)."""
    args = build_parser().parse_args(argv)
    try:
        check_scheduler(args.scheduler, args.workers)
        study = build_study(args.target, args.sweep, args.set, args.seeds, args.duration)
        out = Path(args.out or Path("studies") / study.name)
        out.mkdir(parents=True, exist_ok=True)
        if not os.access(out, os.W_OK):
            raise OSError(f"--out {out}: not writable")
        return run_study(study, out, args.scheduler, args.workers, args.quiet)
    except (SceneError, StudyError, OSError) as exc:
        sys.stderr.write(f"tsm-study: error: {' '.join(str(exc).split())}\n")
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        sys.stderr.write("tsm-study: interrupted; finished points are stored, rerun the same command to "
                         "resume\n")
        return 130


if __name__ == "__main__":
    sys.exit(main())
