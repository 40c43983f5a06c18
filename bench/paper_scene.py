"""Wall time of the paper's continuous scene against real time, beside a baseline engine in the same run.

    python -m bench.paper_scene [--duration S] [--team T ...] [--baseline DIR] [--baseline-team T]
                                [--rounds R] [--fresh] [--json PATH] [--png PATH]

Runs config/paper_continuous.yaml (the default scene) for the given simulated time on one thread, and on
a thread team of each ``--team`` size (tsm_sim.team; ``auto``: the engine's default, the team while it is
faster than one thread, with the share of particle-steps it ran), and reports wall time, real-time factor (simulated
over wall time; the target is >= 1), steps, particle-steps per second and the efficiency. ``--baseline DIR``
names a checkout of another version of this project (e.g. ``git worktree add DIR <commit>``): the same
scene file runs through its code in a child process, alternating with ours ``--rounds`` times, so both are
measured on the same machine at the same time (this machine is shared: compare the ratio). The baseline
runs on one thread, or as ``--baseline-team`` says (``auto``: its own default), and is compared with our
runs of the same setting. With ``--fresh`` our runs are child processes too, as the baseline's, and every
second round runs the baseline first, so neither side gains from its order or from sharing a process
with the team's threads. JIT and cache loads are excluded and reported apart. The PNG (default: the JSON path with
.png) shows simulated against wall time for each run, with real time.
"""

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numba

from bench import commit_of
from tsm_sim.scene import Scene
from tsm_sim.simulator import Simulator, warm_up

ROOT = Path(__file__).resolve().parents[1]
SCENE = ROOT / "config" / "paper_continuous.yaml"
# the child of --baseline: the baseline's code on this scene file (its own warm-up first), one JSON line out
CHILD = """
import json, sys, time
from tsm_sim.scene import Scene
from tsm_sim.simulator import Simulator, warm_up
jit = warm_up()
sim = Simulator(Scene.from_file(sys.argv[1]))
t0 = time.perf_counter()
sim.advance(float(sys.argv[2]))
wall = time.perf_counter() - t0
s = sim.summary(wall)
print(json.dumps(dict(wall_time=wall, kernel_time=s.get("kernel_time"), sim_time=s["sim_time"], steps=s["steps"],
                      particle_steps=s["particle_steps"], team_share=s.get("team_share"),
                      efficiency=s["efficiency"], fed=s["fed"], lost=s["lost"], in_machine=s["in_machine"],
                      jit_time=jit)))
"""


def _team_arg(text):
    """A --team value: a team size, or auto (the engine's default: tsm_sim.engine.team_setting)."""
    return "auto" if text == "auto" else int(text)


def _who(team):
    return "one thread" if team == 1 else ("the default team (auto)" if team == "auto" else f"team of {team}")


def run_once(scene, duration, team=1):
    """One run of our engine on one thread (team 1), on a thread team, or as the default chooses (auto);
    returns a row."""
    sim = Simulator(scene)
    sim.engine.threads = team
    trace = [(0.0, sim.t)]
    t0 = time.perf_counter()
    sim.advance(duration, on_report=lambda row: trace.append((time.perf_counter() - t0, sim.t)))
    wall = time.perf_counter() - t0
    s = sim.summary(wall)
    return dict(
        engine="this",
        team=team,
        sim_time=s["sim_time"],
        wall_time=wall,
        kernel_time=s["kernel_time"],
        real_time_factor=s["sim_time"] / wall,
        steps=s["steps"],
        particle_steps=s["particle_steps"],
        particle_steps_per_s=s["particle_steps"] / wall,
        neighbour_builds=s["neighbour_builds"],
        efficiency=s["efficiency"],
        fed=s["fed"],
        lost=s["lost"],
        in_machine=s["in_machine"],
        max_overlap_ratio=s["max_overlap_ratio"],
        motion=s["motion"],
        team_share=sim.engine.team_particle_steps / max(sim.engine.particle_steps, 1),
        trace_wall_s=[w for w, _ in trace],
        trace_sim_s=[t for _, t in trace],
    )


def _scene_for(directory):
    """This scene, for the code of ``directory``: the keys its own copy of the scene file has, with this
    file's values (its loader refuses keys added since, such as the node's publish.* and security.*)."""
    import tempfile

    import yaml

    own = directory / "config" / SCENE.name
    if not own.exists():
        return SCENE

    def known(ours, theirs):
        return {
            k: (known(v, theirs[k]) if isinstance(v, dict) and isinstance(theirs.get(k), dict) else v)
            for k, v in ours.items()
            if k in theirs
        }

    text = yaml.safe_dump(known(yaml.safe_load(SCENE.read_text()), yaml.safe_load(own.read_text())))
    fh = tempfile.NamedTemporaryFile("w", suffix=".yaml", delete=False)
    fh.write(text)
    fh.close()
    return Path(fh.name)


def cpu_model():
    """The CPU's model name (Linux), or the platform's processor string."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        lines = []
    names = [line.split(":", 1)[1].strip() for line in lines if line.startswith("model name")]
    return names[0] if names else platform.processor()


def run_baseline(directory, duration, engine="baseline", team=1):
    """The same scene through the code of ``directory`` in a child process, on one thread or as ``team``
    says (a team size, or auto); returns a row."""
    env = dict(os.environ, PYTHONPATH=str(Path(directory).resolve()), TSM_TEAM_THREADS=str(team))
    scene = _scene_for(Path(directory))
    out = (
        subprocess.run(
            [sys.executable, "-c", CHILD, str(scene), str(duration)],
            env=env,
            check=True,
            capture_output=True,
            text=True,
            cwd=str(directory),
        )
        .stdout.strip()
        .splitlines()[-1]
    )
    r = json.loads(out)
    r.update(
        engine=engine,
        fresh=True,
        team=team,
        real_time_factor=r["sim_time"] / r["wall_time"],
        particle_steps_per_s=r["particle_steps"] / r["wall_time"],
    )
    return r


def outside(row):
    """Wall time outside the engine's calls (the feed, the fault checks, the reports) [s], when known."""
    k = row.get("kernel_time")
    return None if k is None else row["wall_time"] - k


def _outside_text(row):
    o = outside(row)
    return "" if o is None else f", {o:.2f} s of it outside the engine"


def plot(out, path):
    """PNG: simulated time against wall time, one line per run of ours, with real time; the baseline's
    medians as points."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.8, 4.6), constrained_layout=True)
    rows = out["rows"]
    top = max(r["wall_time"] for r in rows) * 1.05
    for k, r in enumerate(r for r in rows if r["engine"] == "this"):
        who = _who(r["team"])
        if "trace_wall_s" not in r:  # a child process's run (--fresh): its end only
            ax.plot(
                [r["wall_time"]],
                [r["sim_time"]],
                "o",
                color=f"C{k}",
                ms=6,
                label=f"this engine, {who} (own process): {r['wall_time']:.1f} s (RTF {r['real_time_factor']:.2f})",
            )
            continue
        ax.plot(
            r["trace_wall_s"],
            r["trace_sim_s"],
            "-",
            color=f"C{k}",
            lw=1,
            label=f"this engine, {who}: {r['wall_time']:.1f} s (RTF {r['real_time_factor']:.2f})",
        )
    for r in (r for r in rows if r["engine"] == "baseline"):
        ax.plot([r["wall_time"]], [r["sim_time"]], "kx", ms=8)
    if any(r["engine"] == "baseline" for r in rows):
        ax.plot([], [], "kx", label=f"baseline engine: {out['baseline_median_wall_s']:.1f} s (median)")
    d = out["duration"]
    ax.plot([0, min(d, top)], [0, min(d, top)], "--", color="0.4", label="real time")
    ax.set(
        xlim=(0, top),
        ylim=(0, d * 1.05),
        xlabel="wall time [s] (JIT excluded)",
        ylabel="simulated time [s]",
        title="the default scene (config/paper_continuous.yaml)",
    )
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=7)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m bench.paper_scene", description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=15.0)
    p.add_argument(
        "--team", type=_team_arg, nargs="*", default=[], help="thread-team sizes to run as well, or auto (the default)"
    )
    p.add_argument("--baseline", help="a checkout of another version to run side by side")
    p.add_argument(
        "--baseline-team", type=_team_arg, default=1, help="the baseline's team size, or auto (its default); 1"
    )
    p.add_argument("--rounds", type=int, default=1, help="alternations of ours and the baseline")
    p.add_argument("--fresh", action="store_true", help="our runs in child processes too; rounds alternate the order")
    p.add_argument("--json", default=str(ROOT / "bench" / "results" / "paper_scene.json"))
    p.add_argument("--png", default=None, help="plot (default: the JSON path with .png)")
    a = p.parse_args(argv)
    jit = warm_up()
    scene = Scene.from_file(SCENE)
    rows = []

    def baseline_run():
        row = run_baseline(a.baseline, a.duration, team=a.baseline_team)
        rows.append(row)
        print(
            f"baseline ({a.baseline}): {row['sim_time']:.2f} s simulated in {row['wall_time']:.1f} s wall "
            f"(real-time factor {row['real_time_factor']:.3f}{_outside_text(row)}), c = {row['efficiency']:.1f} %, "
            f"in machine {row['in_machine']}",
            flush=True,
        )

    teams = [1] + [tm for tm in a.team if tm != 1]
    if a.baseline_team not in teams:
        teams.append(a.baseline_team)
    for k in range(max(a.rounds, 1)):
        baseline_first = a.fresh and k % 2 == 1
        if a.baseline and baseline_first:
            baseline_run()
        for tm in teams:
            if a.fresh:
                row = run_baseline(ROOT, a.duration, engine="this", team=tm)
            else:
                row = run_once(scene, a.duration, tm)
            rows.append(row)
            print(
                f"this engine, {_who(tm)}: {row['sim_time']:.2f} s simulated in "
                f"{row['wall_time']:.1f} s wall (real-time factor {row['real_time_factor']:.3f}{_outside_text(row)}), "
                f"{row['steps']} steps, {row['particle_steps_per_s'] / 1e6:.2f} M particle-steps/s, "
                f"c = {row['efficiency']:.1f} %, "
                f"fed {row['fed']}, in machine {row['in_machine']}, lost {row['lost']}",
                flush=True,
            )
        if a.baseline and not baseline_first:
            baseline_run()
    ours = [r["wall_time"] for r in rows if r["engine"] == "this" and r["team"] == a.baseline_team]
    base = [r["wall_time"] for r in rows if r["engine"] == "baseline"]
    out = dict(
        benchmark="paper_scene",
        scene="config/paper_continuous.yaml",
        duration=a.duration,
        jit_time=jit,
        machine=dict(
            cpus=os.cpu_count(),
            cpu=cpu_model(),
            load=os.getloadavg()[0],
            python=platform.python_version(),
            numba=numba.__version__,
        ),
        fresh=a.fresh,
        commit=commit_of(ROOT),
        baseline=a.baseline,
        baseline_commit=commit_of(a.baseline) if a.baseline else None,
        baseline_team=a.baseline_team,
        rows=rows,
        median_wall_s=statistics.median(ours),
        real_time_factor=a.duration / statistics.median(ours),
        median_wall_s_by_team={
            str(tm): statistics.median(r["wall_time"] for r in rows if r["engine"] == "this" and r["team"] == tm)
            for tm in teams
        },
    )
    ours_out = [o for r in rows if r["engine"] == "this" and r["team"] == 1 and (o := outside(r)) is not None]
    base_out = [o for r in rows if r["engine"] == "baseline" and (o := outside(r)) is not None]
    if ours_out:
        out.update(median_outside_engine_s=statistics.median(ours_out))
    if base_out:
        out.update(baseline_median_outside_engine_s=statistics.median(base_out))
    if base:
        out.update(
            baseline_median_wall_s=statistics.median(base),
            speedup_over_baseline=statistics.median(base) / statistics.median(ours),
        )
        print(
            f"median ({_who(a.baseline_team)}): this engine {out['median_wall_s']:.1f} s, "
            f"baseline {out['baseline_median_wall_s']:.1f} s: "
            f"{out['speedup_over_baseline']:.2f}x"
        )
    Path(a.json).parent.mkdir(parents=True, exist_ok=True)
    Path(a.json).write_text(json.dumps(out, indent=1))
    png = a.png or str(Path(a.json).with_suffix(".png"))
    plot(out, png)
    print(f"JIT/cache load {jit:.1f} s; real-time factor {out['real_time_factor']:.3f}; wrote {a.json} and {png}")


if __name__ == "__main__":
    main()
