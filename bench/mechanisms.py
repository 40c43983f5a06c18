"""The screening mechanisms the paper names, measured on the twin: a blocked mesh, too fast motion, spirals.

    python -m bench.mechanisms [--speeds 1,50,250] [--motions tumbling,spinning] [--duration 15]
                               [--seed 1] [--sample-steps 5] [--json PATH] [--plots DIR]

Alkhaldi & Eberhard (2007) explain their speed curve by three effects (their sections 3.2 and 5.1):
at low speed "the mesh is blocked soon", at high speed the "too fast motion of particles" reduces "the
chance for undersized particles to fall down through the mesh openings", and fed material travels "from
the center towards the periphery" in "a spiral motion". Each is measured here on the paper scene, for
each speed and vessel motion, from the particle states every ``--sample-steps`` steps (0.36 ms at the
default step, shorter than any deck contact):

* **Blocked mesh**: every 0.1 s, per deck, the share of its open holes whose square holds the centre of
  a particle resting on the deck (centre less than r above it) that cannot pass it (r >= w of that
  deck), and the share held by any resting particle.
* **Hole trials and residence**: a trial is the start of a deck contact (a particle's centre coming
  within r of its level's deck). For every particle undersized for its level's deck, the trials and the
  time spent in the level until it leaves the level, through the deck (passed) or an outlet (gangue).
* **Tracks**: the paths of a few particles seen from above in the vessel frame (x', y'), from feed to exit.

The run is stepped in chunks of ``--sample-steps`` steps, so its trajectory differs in the last bits
from an uninterrupted run of the same seed (the neighbour list restarts per kernel call), an equally
valid sample. Writes bench/results/mechanisms.json and PNGs (docs/paper/mechanisms_*.png by default).
"""

import argparse
import json
import time
from pathlib import Path

import numpy as np

from tsm_sim.geometry import G_P, G_RM, G_W, G_N, ST_FALLING, ST_LEFT
from tsm_sim.scene import Scene
from tsm_sim.simulator import Simulator, warm_up

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
PLOTS = ROOT / "docs" / "paper"
BLOCK_EVERY_S = 0.1  # interval of the blocked-mesh shares [s]
TRACKS = 4  # particles tracked per run
TRACK_FROM_S = 2.0  # tracked: the first particles of distinct size classes fed after this time [s]
TRACK_EVERY_S = 0.01  # track sampling [s]


def open_holes(geo, kk):
    """Number of open holes of deck kk (squares wholly inside the mesh disc; tsm_sim.geometry.hole_at)."""
    p, w, nmax, rm = geo[kk, G_P], geo[kk, G_W], int(geo[kk, G_N]), geo[kk, G_RM]
    i = np.arange(-nmax, nmax + 1)
    ex = np.abs(i)[:, None] * p + w
    ey = np.abs(i)[None, :] * p + w
    return int(np.count_nonzero(ex * ex + ey * ey <= rm * rm))


class Probe:
    """Per-particle bookkeeping of one run, sampled between kernel calls (module docstring)."""

    def __init__(self, sim, n_max):
        self.sim = sim
        g = sim.geometry
        self.geo = sim.geo
        self.levels = g.levels
        self.holes = [0] + [open_holes(self.geo, kk) for kk in range(1, g.levels)]
        self.level = np.full(n_max, -1, dtype=np.int64)  # level index by pid, -1 not yet fed / gone
        self.on_deck = np.zeros(n_max, dtype=bool)
        self.trials = np.zeros(n_max, dtype=np.int64)  # trials in the current level
        self.t_enter = np.zeros(n_max)
        self.stays = []  # (level 1-based, undersized, passed, trials, residence [s])
        self.blocked = []  # (t, [oversized share per level], [occupied share per level])
        self.tracks = {}  # pid -> list of (t, x', y', level)
        self._next_block = 0.0
        self._next_track = 0.0
        self._track_classes = set()

    def _frame_coords(self, pos):
        r, A, *_ = self.sim.motion.frame(self.sim.t)
        return (pos - r) @ A.T

    def sample(self):
        sim, s = self.sim, self.sim.state
        t = sim.t
        act = s.st < ST_LEFT
        pid = s.pid[act]
        lev = s.lev[act]
        ql = self._frame_coords(s.pos[act])
        rad = s.rad[act]
        zdeck = sim.geometry.z[lev]
        touching = (lev > 0) & (ql[:, 2] - zdeck < rad) & (s.st[act] != ST_FALLING)
        # particles that left since the last sample, or moved down a level
        gone = np.setdiff1d(np.nonzero(self.level >= 0)[0], pid, assume_unique=False)
        for p in gone:
            self._close(p, t, passed=False)
        moved = pid[(self.level[pid] >= 0) & (self.level[pid] != lev)]
        for p in moved:
            self._close(p, t, passed=True)
        new = self.level[pid] < 0
        self.level[pid[new]] = lev[new]
        self.t_enter[pid[new]] = t
        self.trials[pid[new]] = 0
        self.on_deck[pid[new]] = False
        start = touching & ~self.on_deck[pid]
        self.trials[pid[start]] += 1
        self.on_deck[pid] = touching
        if t >= self._next_block - 1e-12:
            self._block(t, lev, ql, rad, touching)
            self._next_block += BLOCK_EVERY_S
        if t >= self._next_track - 1e-12:
            self._track(t, pid, lev, ql, s.cls[act])
            self._next_track += TRACK_EVERY_S

    def _close(self, p, t, passed):
        kk = int(self.level[p])
        cls = int(self.sim.pid_cls[p])
        undersized = cls < kk + 1
        self.stays.append((kk + 1, bool(undersized), bool(passed), int(self.trials[p]), float(t - self.t_enter[p])))
        self.level[p] = -1  # a particle that passed re-enters at its new level in the same sample
        self.on_deck[p] = False

    def _block(self, t, lev, ql, rad, touching):
        over, occ = [], []
        for kk in range(1, self.levels):
            sel = touching & (lev == kk)
            p, w = self.geo[kk, G_P], self.geo[kk, G_W]
            x, y = ql[sel, 0], ql[sel, 1]
            i, j = np.floor(x / p + 0.5), np.floor(y / p + 0.5)
            inside = (np.abs(x - i * p) < w) & (np.abs(y - j * p) < w)
            cells = i + 1e4 * j
            big = rad[sel] >= w
            n = max(self.holes[kk], 1)
            over.append(len(np.unique(cells[inside & big])) / n)
            occ.append(len(np.unique(cells[inside])) / n)
        self.blocked.append((t, over, occ))

    def _track(self, t, pid, lev, ql, cls):
        if len(self.tracks) < TRACKS and t >= TRACK_FROM_S:
            for p, c in zip(pid, cls):
                fresh = self.level[p] == self.levels - 1 and self.t_enter[p] >= TRACK_FROM_S
                if p not in self.tracks and c not in self._track_classes and fresh:
                    self.tracks[int(p)] = []
                    self._track_classes.add(int(c))
                    if len(self.tracks) == TRACKS:
                        break
        where = {int(p): k for k, p in enumerate(pid)}
        for p, path in self.tracks.items():
            k = where.get(p)
            if k is not None:
                path.append((float(t), float(ql[k, 0]), float(ql[k, 1]), int(lev[k]) + 1))


def summarise(probe, levels):
    """Per level (1-based, decks only): undersized particles' trials and residence until they passed the
    deck, and until they left through an outlet; the mean blocked shares over the run's last 5 s."""
    out = []
    st = probe.stays
    for k in range(2, levels + 1):
        row = dict(level=k)
        for how, passed in (("passed", True), ("exited", False)):
            sel = [(tr, rt) for lv, under, ps, tr, rt in st if lv == k and under and ps == passed]
            tr = np.array([a for a, _ in sel], dtype=float)
            rt = np.array([b for _, b in sel], dtype=float)
            row[how] = dict(
                n=len(sel),
                trials_mean=float(tr.mean()) if len(sel) else None,
                trials_median=float(np.median(tr)) if len(sel) else None,
                residence_mean=float(rt.mean()) if len(sel) else None,
            )
        out.append(row)
    t = np.array([b[0] for b in probe.blocked])
    late = t >= t.max() - 5.0 if len(t) else np.zeros(0, bool)
    over = np.array([b[1] for b in probe.blocked])
    occ = np.array([b[2] for b in probe.blocked])
    return dict(
        levels=out,
        blocked_late=[float(v) for v in over[late].mean(axis=0)] if late.any() else [],
        occupied_late=[float(v) for v in occ[late].mean(axis=0)] if late.any() else [],
    )


def run_one(motion, rpm, duration, seed, sample_steps):
    """One run with the probe; returns its JSON-able record."""
    scene = Scene.defaults().with_changes(
        {"machine.motion": motion, "machine.speed_rpm": float(rpm), "solver.seed": int(seed)}
    )
    sim = Simulator(scene)
    probe = Probe(sim, len(sim.package) + 16)
    t0 = time.perf_counter()
    step = sample_steps * sim.dt
    while sim.t < duration - 0.5 * sim.dt:
        sim.advance(min(step, duration - sim.t))
        probe.sample()
    sim.report()
    summ = sim.summary()
    return dict(
        motion=motion,
        speed_rpm=rpm,
        seed=seed,
        duration=duration,
        sample_steps=sample_steps,
        wall_time=time.perf_counter() - t0,
        efficiency_outlets=summ["efficiency_outlets"],
        efficiency_levels=summ["efficiency_levels"],
        holes=probe.holes[1:],
        blocked=[dict(t=t, oversized=o, occupied=c) for t, o, c in probe.blocked],
        stays=probe.stays,
        tracks={str(p): v for p, v in probe.tracks.items()},
        summary=summarise(probe, sim.geometry.levels),
        max_overlap=summ["max_overlap_ratio"],
    )


# ----------------------------------------------------------------------------- plots


def _style(motion):
    return "-" if motion == "tumbling" else "--"


def plot_blocking(runs, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    speeds = sorted({r["speed_rpm"] for r in runs})
    fig, axes = plt.subplots(1, len(speeds), figsize=(5 * len(speeds), 4), constrained_layout=True, squeeze=False)
    for ax, rpm in zip(axes[0], speeds):
        for r in (r for r in runs if r["speed_rpm"] == rpm):
            t = [b["t"] for b in r["blocked"]]
            for k in range(len(r["holes"])):
                ax.plot(
                    t,
                    [100 * b["oversized"][k] for b in r["blocked"]],
                    _style(r["motion"]),
                    color=f"C{k}",
                    lw=1,
                    label=f"level {k + 2}, {r['motion']}",
                )
        ax.set(
            title=f"{rpm:g} rpm: holes covered by particles that cannot pass",
            xlabel="time [s]",
            ylabel="share of the deck's open holes [%]",
        )
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6, ncol=2)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_trials(runs, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 4.5), constrained_layout=True)
    labels = [f"{r['speed_rpm']:g} rpm\n{r['motion']}" for r in runs]
    x = np.arange(len(runs))
    nlev = len(runs[0]["summary"]["levels"])
    wbar = 0.8 / nlev
    for k in range(nlev):
        tr = [r["summary"]["levels"][k]["passed"]["trials_mean"] or 0.0 for r in runs]
        rt = [r["summary"]["levels"][k]["passed"]["residence_mean"] or 0.0 for r in runs]
        lvl = runs[0]["summary"]["levels"][k]["level"]
        a1.bar(x + k * wbar, tr, wbar, label=f"level {lvl}")
        a2.bar(x + k * wbar, rt, wbar, label=f"level {lvl}")
    a1.set(ylabel="deck contacts before passing (mean)", title="hole trials of undersized particles")
    a2.set(ylabel="time in the level before passing [s] (mean)", title="residence of undersized particles")
    for a in (a1, a2):
        a.set_xticks(x + 0.4 - wbar / 2, labels, fontsize=7)
        a.grid(alpha=0.3, axis="y")
        a.legend(fontsize=7)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_tracks(runs, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(runs), figsize=(4 * len(runs), 4.2), constrained_layout=True, squeeze=False)
    for ax, r in zip(axes[0], runs):
        ax.add_patch(plt.Circle((0, 0), 0.8, fill=False, color="0.5"))
        for k, path_ in enumerate(r["tracks"].values()):
            if path_:
                a = np.array(path_)
                ax.plot(a[:, 1], a[:, 2], lw=0.7, color=f"C{k}")
                ax.plot(a[0, 1], a[0, 2], "o", color=f"C{k}", ms=3)
        ax.set(
            aspect="equal",
            xlim=(-0.85, 0.85),
            ylim=(-0.85, 0.85),
            title=f"{r['speed_rpm']:g} rpm, {r['motion']}",
            xlabel="x' [m]",
            ylabel="y' [m]",
        )
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m bench.mechanisms", description=__doc__.splitlines()[0])
    p.add_argument("--speeds", default="1,50,250", help="machine speeds [rpm], comma-separated")
    p.add_argument("--motions", default="tumbling,spinning", help="vessel motions, comma-separated")
    p.add_argument("--duration", type=float, default=15.0, help="simulated seconds per run")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--sample-steps", type=int, default=5, help="steps between samples")
    p.add_argument("--json", default=str(RESULTS / "mechanisms.json"))
    p.add_argument("--plots", default=str(PLOTS))
    a = p.parse_args(argv)
    warm_up()
    runs = []
    for motion in a.motions.split(","):
        for rpm in (float(v) for v in a.speeds.split(",")):
            r = run_one(motion, rpm, a.duration, a.seed, a.sample_steps)
            runs.append(r)
            s = r["summary"]
            print(
                f"{motion:9} {rpm:6g} rpm: c = {r['efficiency_outlets']:.1f} % (outlets), "
                f"{r['efficiency_levels']:.1f} % (levels); blocked (last 5 s) "
                f"{[round(100 * v, 1) for v in s['blocked_late']]} %; trials before passing "
                f"{[lv['passed']['trials_mean'] and round(lv['passed']['trials_mean'], 1) for lv in s['levels']]}; "
                f"{r['wall_time']:.0f} s",
                flush=True,
            )
    Path(a.json).parent.mkdir(parents=True, exist_ok=True)
    Path(a.json).write_text(json.dumps(dict(benchmark="mechanisms", runs=runs)))
    Path(a.plots).mkdir(parents=True, exist_ok=True)
    plot_blocking(runs, Path(a.plots) / "mechanisms_blocking.png")
    plot_trials(runs, Path(a.plots) / "mechanisms_trials.png")
    plot_tracks(runs, Path(a.plots) / "mechanisms_tracks.png")
    print(f"wrote {a.json} and {a.plots}/mechanisms_{{blocking,trials,tracks}}.png")


if __name__ == "__main__":
    main()
