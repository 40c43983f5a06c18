"""The ``tsm-study`` command line: build the study, run or resume it, write and print its results."""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

from ..cli_common import EXIT_BAD_INPUT, EXIT_FAULT, Parser, count, positive, progress
from ..scene import SceneError
from .grid import Study, StudyError, case_label
from .presets import PRESETS, build_study
from .report import aggregate, plot_study, print_table, write_results
from .runners import RunnerHandle, check_scheduler, execute
from .store import PointStore


def build_parser():
    """The tsm-study argument parser (bad options exit 2 with one line)."""
    presets = "; ".join(f"{p.name}: {p.figure}, {p.title}" for p in PRESETS.values())
    p = Parser(
        prog="tsm-study",
        description="Parameter study: a grid of scenes x seeds, run in parallel; "
        "results.json, summary.csv and PNG plots in DIR.",
        epilog=f"Presets: {presets}.",
    )
    p.add_argument("target", metavar="SCENE.yaml|PRESET", help="scene file, or a preset of the paper")
    p.add_argument(
        "--sweep",
        action="append",
        default=[],
        metavar="KEY=V1,V2,...",
        help="swept key and its values (YAML, typed like --set); several --sweep make a grid",
    )
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="fixed override of the scene")
    p.add_argument(
        "--seeds", type=count, help="seeds per grid point: solver.seed .. solver.seed+N-1 (default 1; presets 5)"
    )
    p.add_argument(
        "--duration", type=positive, help="simulated seconds per point (default solver.duration_s; presets 15)"
    )
    p.add_argument("--out", metavar="DIR", help="output folder (default studies/NAME); rerun to resume")
    p.add_argument(
        "--scheduler", metavar="ADDRESS", help="Dask scheduler, e.g. tcp://HOST:PORT (default: a local process pool)"
    )
    p.add_argument("--workers", type=count, help="local worker processes (default os.cpu_count())")
    p.add_argument("--quiet", action="store_true", help="no progress bar or per-point lines")
    return p


def _reporter(total: int, quiet: bool):
    """on_done callback for :func:`execute` (the bar on a terminal, else one line per run point), the
    bar (or None) and the counts {"run": n, "resumed": n}."""
    bar = progress(total, "point", not quiet)
    counts = {"run": 0, "resumed": 0}

    def on_done(rec: dict, resumed: bool) -> None:
        counts["resumed" if resumed else "run"] += 1
        what = "fault" if rec["fault"] else f"c = {rec['efficiency']:.1f} %"
        if bar is not None:
            bar.update(1)
            bar.set_postfix_str(f"{case_label(rec['params'])} seed {rec['seed']}: {what}", refresh=False)
        elif not quiet and not resumed:
            sys.stderr.write(
                f"[{counts['run'] + counts['resumed']}/{total}] {case_label(rec['params'])}, "
                f"seed {rec['seed']}: {what} ({rec['wall_time']:.1f} s)\n"
            )

    return on_done, bar, counts


def run_study(
    study: Study,
    out: Path,
    scheduler: str | None = None,
    workers: int | None = None,
    quiet: bool = False,
    plots: bool = True,
) -> int:
    """Run (or resume) ``study`` into ``out``, write results, plots and the table; returns the exit code."""
    points = study.points()
    print(study.title, flush=True)
    for note in study.notes:  # what a preset fixed, and why, is said before its runs start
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
        files += plot_study(out, study, rows, records)
    print_table(study, rows, out, files)
    print(
        f"{len(points)} points ({len(study.cases)} cases x {len(study.seeds)} seeds, {study.duration:g} s "
        f"simulated each): {counts['run']} run, {counts['resumed']} resumed from {out / 'points'}, "
        f"{wall:.1f} s wall"
    )
    return _report_faults(records, errors)


def _report_faults(records: list, errors: list) -> int:
    """List faulted and failed points on stderr; returns 3 if there are any, else 0."""
    bad = [r for r in records if r is not None and r["fault"]]
    for r in bad:
        sys.stderr.write(
            f"tsm-study: fault at {case_label(r['params'])}, seed {r['seed']} (points/{r['key']}.json): {r['fault']}\n"
        )
    for p, msg in errors:
        sys.stderr.write(
            f"tsm-study: error at {case_label(p.params)}, seed {p.seed}: {msg} (not stored: it runs again next time)\n"
        )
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
        sys.stderr.write("tsm-study: interrupted; finished points are stored, rerun the same command to resume\n")
        return 130
