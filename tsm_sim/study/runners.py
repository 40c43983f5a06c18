"""Running the points of a study: the worker function, a local process pool or a Dask cluster, and
:func:`execute`, which runs what the point store does not hold yet."""

from __future__ import annotations

import contextlib
import hashlib
import os
import socket
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from typing import Any, Iterator

from ..scene import Scene
from .grid import Point, StudyError
from .store import PointStore

SCHEDULER_PROTOCOLS = ("tcp", "tls", "inproc", "ucx", "ws", "wss")
SERIES_KEYS = (
    "t",
    "efficiency",
    "efficiency_window",
    "efficiency_outlets",
    "efficiency_levels",
    "c_i",
    "sorted",
    "gangue",
    "present",
    "present_sorted",
    "present_gangue",
    "crossings",
    "fed",
    "left",
    "in_machine",
)


_WORKER = {"ready": False}


def _prepare_worker() -> float:
    """Once per worker process: the kernels compiled (or loaded from the cache). Points run side by side,
    one per core, each on one thread (run_point sets it).

    Returns:
        the warm-up time [s] (0 after the first call in this process).
    """
    if _WORKER["ready"]:
        return 0.0
    from ..simulator import warm_up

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
    from ..simulator import SimulationFault, Simulator

    t0 = time.perf_counter()
    sim = Simulator(Scene(scene_flat), seed=seed)
    sim.engine.threads = 1  # the points run side by side, one per core: a team would wait on the others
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
    return dict(
        efficiency=s["efficiency"],
        efficiency_outlets=s["efficiency_outlets"],
        efficiency_levels=s["efficiency_levels"],
        motion=s["motion"],
        counting=s["counting"],
        levels=s["levels"],
        series=_series(s["series"]),
        fed=s["fed"],
        in_machine=s["in_machine"],
        left=s["left"],
        lost=s["lost"],
        sim_time=s["sim_time"],
        wall_time=wall,
        jit_time=jit,
        steps=s["steps"],
        state_sha1=digest.hexdigest(),
        fault=fault,
        fault_info=info,
        worker=f"{socket.gethostname()}:{os.getpid()}",
    )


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
            self._pool = ProcessPoolExecutor(
                max_workers=min(self.workers, max(len(points), 1)), mp_context=get_context("spawn")
            )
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

        futures = {
            self.client.submit(
                run_point, p.scene, p.seed, p.duration, key=f"tsm-point-{p.key}", pure=False, retries=0
            ): p
            for p in points
        }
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
        raise StudyError(
            f"--scheduler {address!r}: expected an address like tcp://HOST:PORT "
            f"(protocols: {', '.join(SCHEDULER_PROTOCOLS)})"
        )
    if workers is not None:
        raise StudyError("--workers is for the local process pool: a Dask cluster has its own workers")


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
