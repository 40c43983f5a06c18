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

The package, by concern: :mod:`.stats` (mean and Student-t interval), :mod:`.grid` (sweeps, cases, seeds,
points and their keys), :mod:`.presets` (the paper's studies and :func:`build_study`), :mod:`.runners` (the
worker, the process pool, Dask, :func:`execute`), :mod:`.store` (the point files), :mod:`.report`
(statistics per case, results.json, summary.csv, the table, the plots) and :mod:`.cli` (``tsm-study``).

Bad input (key, value, option) exits with code 2 and one line, before any run; a point that ends in a
numerical fault (SimulationFault, or lost particles) is stored with its message, not retried on resume
(delete its file to retry), left out of the statistics, listed at the end, and makes the exit code 3.
"""

from .cli import build_parser, main, run_study
from .grid import (
    POINT_SCHEMA,
    Point,
    Study,
    StudyError,
    case_label,
    expand_grid,
    format_value,
    parse_overrides,
    parse_sweep,
    point_key,
    seed_list,
    validate_cases,
)
from .presets import PRESETS, Preset, build_study
from .report import aggregate, plot_study, print_table, write_csv, write_results
from .runners import (
    SCHEDULER_PROTOCOLS,
    SERIES_KEYS,
    DaskRunner,
    LocalRunner,
    RunnerHandle,
    check_scheduler,
    execute,
    run_point,
)
from .stats import CONFIDENCE, mean_ci, t_quantile
from .store import PointStore, jsonable

__all__ = [
    "CONFIDENCE",
    "POINT_SCHEMA",
    "PRESETS",
    "SCHEDULER_PROTOCOLS",
    "SERIES_KEYS",
    "DaskRunner",
    "LocalRunner",
    "Point",
    "PointStore",
    "Preset",
    "RunnerHandle",
    "Study",
    "StudyError",
    "aggregate",
    "build_parser",
    "build_study",
    "case_label",
    "check_scheduler",
    "execute",
    "expand_grid",
    "format_value",
    "jsonable",
    "main",
    "mean_ci",
    "parse_overrides",
    "parse_sweep",
    "plot_study",
    "point_key",
    "print_table",
    "run_point",
    "run_study",
    "seed_list",
    "t_quantile",
    "validate_cases",
    "write_csv",
    "write_results",
]
