"""Cold and warm start: compiling the kernels on an empty numba cache, loading them from a warm one.

    python -m bench.cold_start [--repeats N] [--rounds N] [--baseline DIR] [--json PATH] [--png PATH]

Each measurement is a fresh Python process (as a new clone's first ``tsm-sim`` or node start is):
* cold: an empty numba cache (NUMBA_CACHE_DIR a new folder): the process imports the simulator and
  runs warm_up (every kernel of the one-thread engine compiled, a two-particle scene stepped) and, in a
  second cold process, the thread team too (a team of two stepping the paper scene). The default compile
  (two processes, tsm_sim.compiling) alternates --rounds times with the one-process
  compile (TSM_PARALLEL_COMPILE=0), each on a cache of its own; with --baseline, the default cold
  compile of another checkout (its own sources, the same interpreter) joins the alternation, and a
  warm start of it follows ours;
* warm: the same process start with that cache now filled: the kernels are only loaded;
* warm scene: the warm start plus a Simulator of the default scene built and stepped twice, what the node
  does before it publishes (tsm_sim.simulator.warm_up(scene)).
Times are wall-clock from the process start (interpreter and imports included). The targets: a cold
compile in at most 30 s, a warm node ready in at most 1 s. Writes bench/results/cold_start.json and .png.
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench import commit_of

ROOT = Path(__file__).resolve().parents[1]
ENGINE = (
    "import json, time; t0 = time.perf_counter(); from tsm_sim.simulator import warm_up; warm_up(); "
    "t = time.perf_counter() - t0; from tsm_sim import compiling; "
    "print(json.dumps(dict(s=t, timeline=getattr(compiling, 'timeline', {}))))"
)
TEAM = (
    "import time; t0 = time.perf_counter(); from tsm_sim.scene import Scene; "
    "from tsm_sim.simulator import Simulator; s = Simulator(Scene.defaults().with_changes("
    "{'feed.mode': 'batch'})); s.engine.threads = 2; s.step_chunk(2); print(time.perf_counter() - t0)"
)
SCENE = (
    "import time; t0 = time.perf_counter(); from tsm_sim.scene import Scene; "
    "from tsm_sim.simulator import warm_up; warm_up(Scene.defaults()); print(time.perf_counter() - t0)"
)


TIMELINES = []  # the compile timelines (tsm_sim.compiling.timeline) of the default cold compiles


def timed(code, cache, root=ROOT, **env_extra):
    """Wall time [s] of a fresh interpreter running ``code`` in the checkout ``root`` (its tsm_sim) with
    NUMBA_CACHE_DIR = cache, and the time the code itself reports (imports and kernels, the
    interpreter's start excluded). A report with a compile timeline (ENGINE's) adds it to TIMELINES."""
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache), **env_extra)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(root), env.get("PYTHONPATH", "")) if p)
    t0 = time.perf_counter()
    out = (
        subprocess.run([sys.executable, "-c", code], env=env, check=True, capture_output=True, text=True, cwd=str(root))
        .stdout.strip()
        .splitlines()[-1]
    )
    wall = time.perf_counter() - t0
    if not out.startswith("{"):
        return wall, float(out)
    report = json.loads(out)
    if report["timeline"] and root == ROOT and env_extra.get("TSM_PARALLEL_COMPILE") != "0":
        TIMELINES.append(report["timeline"])
    return wall, float(report["s"])


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m bench.cold_start", description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=3, help="warm starts measured (median)")
    p.add_argument("--rounds", type=int, default=2, help="cold compiles of each kind, alternated (median)")
    p.add_argument("--baseline", default=None, help="a checkout of another version to compile in the alternation")
    p.add_argument("--json", default=str(ROOT / "bench" / "results" / "cold_start.json"))
    p.add_argument("--png", default=None)
    a = p.parse_args(argv)
    base = Path(a.baseline).resolve() if a.baseline else None
    if base is not None and not (base / "tsm_sim" / "simulator.py").is_file():
        p.error(f"--baseline: {a.baseline!r} is not a checkout of this project (no tsm_sim/simulator.py there)")
    rows = {}
    kinds = ("cold_engine", "cold_engine_serial") + (("cold_baseline",) if base else ())
    runs = {k: [] for k in kinds}
    for r in range(a.rounds):
        for kind in kinds[r % len(kinds) :] + kinds[: r % len(kinds)]:  # each kind first in turn
            with tempfile.TemporaryDirectory() as cache:
                env = {"TSM_PARALLEL_COMPILE": "0"} if kind == "cold_engine_serial" else {}
                runs[kind].append(timed(ENGINE, cache, root=base if kind == "cold_baseline" else ROOT, **env))
                print(f"{kind:18s} round {r + 1}: {runs[kind][-1][0]:.2f} s")
    with tempfile.TemporaryDirectory() as cache:
        rows["cold_engine"] = timed(ENGINE, cache)
        runs["cold_engine"].append(rows["cold_engine"])
        rows["cold_team"] = timed(TEAM, cache)
        warm = [timed(ENGINE, cache) for _ in range(a.repeats)]
        scene = [timed(SCENE, cache) for _ in range(a.repeats)]
    if base is not None:
        with tempfile.TemporaryDirectory() as cache:
            runs["cold_baseline"].append(timed(ENGINE, cache, root=base))  # as ours above: one cold run more
            rows["warm_baseline"] = tuple(
                statistics.median(v) for v in zip(*(timed(ENGINE, cache, root=base) for _ in range(a.repeats)))
            )
    for kind in kinds:
        rows[kind] = tuple(statistics.median(v) for v in zip(*runs[kind]))
    rows["warm_engine"] = tuple(statistics.median(v) for v in zip(*warm))
    rows["warm_scene"] = tuple(statistics.median(v) for v in zip(*scene))
    out = dict(
        benchmark="cold_start",
        load=os.getloadavg()[0],
        cpus=os.cpu_count(),
        rows={k: dict(process_s=v[0], code_s=v[1]) for k, v in rows.items()},
        cold_runs_s={k: [v[0] for v in vs] for k, vs in runs.items()},
        cold_speedup=rows["cold_engine_serial"][0] / rows["cold_engine"][0],
        # the default cold compiles in this process: its kernels done, the wait for the second process,
        # run_chunk, in all (medians; tsm_sim.compiling.timeline)
        compile_timeline_s={k: statistics.median(t[k] for t in TIMELINES) for k in TIMELINES[0]} if TIMELINES else {},
        commit=commit_of(ROOT),
        targets=dict(cold_compile_s=30.0, warm_node_ready_s=1.0),
    )
    if base is not None:
        out.update(
            baseline=str(base),
            baseline_commit=commit_of(base),
            cold_speedup_over_baseline=rows["cold_baseline"][0] / rows["cold_engine"][0],
        )
    for k, v in rows.items():
        print(f"{k:18s} {v[0]:7.2f} s from the process start ({v[1]:.2f} s in imports and kernels)")
    tl = out["compile_timeline_s"]
    if tl:
        print(
            f"inside the default compile (medians): this process's kernels done at {tl['here_s']:.1f} s, "
            f"then {tl['aside_wait_s']:.1f} s waiting for the second process, run_chunk {tl['run_chunk_s']:.1f} s, "
            f"{tl['total_s']:.1f} s in all"
        )
    print(f"the default cold compile {out['cold_speedup']:.2f}x faster than in one process")
    if base is not None:
        print(f"the default cold compile {out['cold_speedup_over_baseline']:.2f}x faster than the baseline's")
    Path(a.json).parent.mkdir(parents=True, exist_ok=True)
    Path(a.json).write_text(json.dumps(out, indent=1))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 3.6), constrained_layout=True)
    order = ("cold_engine", "cold_baseline", "cold_engine_serial", "cold_team", "warm_engine", "warm_baseline")
    names = [k for k in order if k in rows] + [k for k in rows if k not in order]
    colours = ["C7" if k.endswith("baseline") else "C3" if k.startswith("cold") else "C0" for k in names]
    ax.barh(names, [rows[k][0] for k in names], color=colours)
    ax.axvline(30.0, color="C3", ls=":", label="cold target 30 s")
    ax.axvline(1.0, color="C0", ls=":", label="warm target 1 s")
    ax.set(xscale="log", xlabel="wall time from the process start [s]", title="kernel compile and cache load")
    ax.legend(fontsize=8)
    png = a.png or str(Path(a.json).with_suffix(".png"))
    fig.savefig(png, dpi=110)
    print(f"wrote {a.json} and {png}")


if __name__ == "__main__":
    main()
