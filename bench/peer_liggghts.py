"""Peer comparison with LIGGGHTS 3.8.0 on a box of settling spheres, both codes with the same contact law.

    python -m bench.peer_liggghts [--json PATH] [--png PATH] [--reps N] [--ranks 1 2] [--threads 1 2] [--team 2]
                                  [--liggghts BIN]

The scene: 3,375 glass spheres (r = 10 mm, 2500 kg/m^3) on a 15 x 15 x 15 simple cubic lattice of
spacing 22 mm starting 11 mm from the corner, in a 0.34 x 0.34 x 1.2 m box with walls on all sides but
the top, gravity 9.81 m/s^2, linear spring-dashpot normal force k = 1e5 N/m for particle-particle and
particle-wall, restitution 0.8, Coulomb friction mu = 0.5, time step 2e-5 s, 5,714 steps (0.114 s: the
lattice falls onto the floor and the columns compress), Verlet skin 4 mm in both.

Ours runs through the normal engine (Simulator, geometry.shape = box, the same neighbour list, pair
forces, integrator and time loop as the screening machine), with the continuous-time damping law and the
stiffness as set (contact.exact_restitution and contact.auto_stiffness off), LIGGGHTS' law. The probe tries
one thread and a team of 2 threads (tsm_sim.team: OS threads that stay in compiled code for the whole call
and meet at spin barriers; each pair evaluated once), each in a fresh process; the fastest is used for the
timed repetitions. LIGGGHTS runs ``pair_style gran model hooke/stiffness tangential
no_history``, five ``fix wall/gran ... primitive`` planes and ``fix nve/sphere``, on 1 and 2 MPI ranks in a
probe; the faster rank count is used for the timed repetitions. The two codes alternate in every
repetition (the machine is shared, so only ratios taken side by side mean much), and the load average is
recorded with each run. Neither writes anything during the loop; the figures are the loop time (ours: the
``advance`` call after JIT and set-up; LIGGGHTS: its "Loop time"), as particle-steps per second. Per CPU
second figures come beside them (ours: process time of ``advance``; LIGGGHTS: its processes' CPU time
less that of a set-up-only run), less sensitive to the other work on the machine.

How the contact law is matched (LIGGGHTS' hooke/stiffness takes kn, kt, gamman, gammat per type pair, the
dampings per unit effective mass; type 1 = spheres, type 2 = walls):
* normal: ours F_n = k delta - c v_n with c = 2 zeta sqrt(k m*), zeta from the restitution
  (contact.zeta_from_restitution), m* = m/2 for a pair and m for a wall. LIGGGHTS F_n = kn delta -
  m* gamman v_n, so gamman = 2 zeta sqrt(k / m*): the pair and wall entries differ by sqrt(2). Identical law.
* tangential: ours is regularised Coulomb without a spring, F_t = -mu |F_n| v_t / max(|v_t|, v_reg)
  (v_reg = contact.slip_speed = 0.01 m/s), i.e. a viscous force capped at mu |F_n| whose viscosity
  mu |F_n| / v_reg grows with the normal force. The closest LIGGGHTS model is ``tangential no_history``:
  F_t = -min(mu |F_n|, m* gammat |v_t|) v_t / |v_t|, the same cap with a constant viscosity. We set gammat so
  the two agree for a contact carrying one particle's weight (m* gammat = mu m g / v_reg); under heavier
  contacts ours sticks harder below v_reg. kt is unused by no_history.
* integration: both velocity Verlet; ours evaluates the damping with the predicted velocity
  v(n+1/2) + h/2 a(n), LIGGGHTS with v(n+1/2). Both integrate rotation (I = 2/5 m r^2).
The settle check compares the bed's top (highest centre + r), mean centre height and the kinetic energy
at the end of the timed runs (the columns are still bouncing then), and once more after --rest-steps
(untimed), when both beds should rest at the static column height 2 r n - sum_k k m g / k_n.
"""

import argparse
import json
import math
import os
import platform
import re
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numba
import numpy as np

from tsm_sim.contact import zeta_from_restitution
from tsm_sim.scene import Scene
from tsm_sim.simulator import Simulator, warm_up

ROOT = Path(__file__).resolve().parents[1]

R = 0.010  # sphere radius [m]
DENSITY = 2500.0  # [kg/m^3]
SIDE = 15  # lattice points per edge
SPACING = 0.022  # [m]
OFFSET = 0.011  # first centre from the corner [m]
BOX = (0.34, 0.34, 1.2)
K = 1.0e5  # stiffness, pairs and walls [N/m]
E = 0.8  # restitution
MU = 0.5  # friction
DT = 2.0e-5  # [s]
STEPS = 5714
G = 9.81  # [m/s^2]
SKIN = 0.004  # [m]; ours: solver.skin_ratio * r_min


def lattice(shape=(SIDE, SIDE, SIDE), count=None, spacing=SPACING, offset=OFFSET):
    """Simple cubic lattice centres [m], box corner at the origin, x fastest, then y, then z.

    Args:
        shape: points along x, y, z; count: keep the first ``count`` points (the top layer partly
            filled), all by default; spacing, offset: lattice spacing and first centre from the corner [m].
    Returns:
        (count, 3) float64.
    """
    nx, ny, nz = shape
    z, y, x = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    pos = offset + spacing * np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1).astype(np.float64)
    return pos if count is None else pos[:count]


def our_scene(pos, box=BOX, dt=DT):
    """The box scene for our engine; pos has the box corner at the origin (shifted to the centred box)."""
    return Scene.from_dict(box_flat(pos, box, dt))


def box_flat(pos, box=BOX, dt=DT):
    """The box scene's parameters, flat (Scene.from_dict), for pos as :func:`our_scene` takes it."""
    q = pos - np.array([box[0] / 2, box[1] / 2, 0.0])
    init = np.zeros((len(q), 7))
    init[:, :3] = q
    init[:, 6] = R
    flat = {
        "geometry.shape": "box",
        "geometry.box_m": [float(v) for v in box],
        "feed.mode": "none",
        "machine.speed_rpm": 0.0,
        "machine.alpha_deg": 0.0,
        "machine.beta_deg": 0.0,
        "machine.eccentricity_m": 0.0,
        "particles.density": DENSITY,
        "particles.initial": init.ravel().tolist(),
        "solver.dt": dt,
        "solver.gravity": G,
        "solver.skin_ratio": SKIN / R,
        "solver.report_interval_s": 100.0,
        "contact.slip_speed": 0.01,
        # LIGGGHTS' law exactly: the continuous-time damping and the stiffness as set
        "contact.exact_restitution": False,
        "contact.auto_stiffness": False,
    }
    for who in ("particle", "wall"):
        flat.update({f"contact.{who}.stiffness": K, f"contact.{who}.restitution": E, f"contact.{who}.friction": MU})
    return flat


def settle_state(pos, vel, omg, rad, mass):
    """Bed top (highest centre + r) [m], mean centre height [m], translational and rotational KE [J]."""
    inertia = 0.4 * mass * rad**2
    return dict(
        bed_top_m=float((pos[:, 2] + rad).max()),
        mean_z_m=float(pos[:, 2].mean()),
        ke_j=float(0.5 * (mass * (vel**2).sum(axis=1)).sum()),
        ke_rot_j=float(0.5 * (inertia * (omg**2).sum(axis=1)).sum()),
    )


def static_column_top(side=SIDE, r=R, density=DENSITY, k=K, g=G):
    """Top of a resting column of ``side`` spheres on the floor [m]: contact n from the top carries n weights."""
    m = density * 4.0 / 3.0 * math.pi * r**3
    return 2 * r * side - sum(n * m * g / k for n in range(1, side + 1))


def run_ours(scene, steps=STEPS, threads=1, team=1):
    """One timed run of our engine on ``threads`` numba threads, or on a thread team of ``team`` > 1
    (tsm_sim.team, numba on one thread); returns a result row."""
    sim = Simulator(scene)
    sim.engine.threads = team
    return _time_ours(sim, steps, threads, team)


def config_name(threads, team):
    return f"team={team}" if team > 1 else f"threads={threads}"


def run_ours_subprocess(threads, steps=STEPS, team=1):
    """run_ours in a fresh interpreter (its own numba thread pool); returns its result row."""
    kw = f"threads={int(threads)}, team={int(team)}"
    code = (
        "import json, sys; from bench.peer_liggghts import lattice, our_scene, run_ours; "
        "from tsm_sim.simulator import warm_up; warm_up(); scene = our_scene(lattice()); "
        f"run_ours(scene, steps=200, {kw}); "
        f"print(json.dumps(run_ours(scene, steps={int(steps)}, {kw})))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True, timeout=600
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def _time_ours(sim, steps, threads, team=1):
    load = os.getloadavg()[0]
    c0 = time.process_time()
    t0 = time.perf_counter()
    sim.advance(steps * sim.dt)
    wall = time.perf_counter() - t0
    cpu = time.process_time() - c0
    s = sim.state
    n = len(s)
    return dict(
        code="ours",
        wall_s=wall,
        cpu_s=cpu,
        steps=sim.steps,
        n=n,
        threads=threads,
        team=team,
        config=config_name(threads, team),
        particle_steps_per_s=sim.particle_steps / wall,
        particle_steps_per_cpu_s=sim.particle_steps / cpu,
        neighbour_builds=sim.rebuilds,
        lost=sim.counter.lost,
        load_before=load,
        load_after=os.getloadavg()[0],
        **settle_state(s.pos, s.vel, s.omg, s.rad, s.mass),
    )


def liggghts_coefficients(r=R, density=DENSITY, k=K, e=E, mu=MU, g=G, v_reg=0.01):
    """hooke/stiffness coefficients (type 1 spheres, 2 walls) matching our law, see the module docstring."""
    m = density * 4.0 / 3.0 * math.pi * r**3
    zeta = zeta_from_restitution(e)
    m_pair, m_wall = m / 2.0, m
    return dict(
        kn=k,
        kt=k,
        gamman_pair=2.0 * zeta * math.sqrt(k / m_pair),
        gamman_wall=2.0 * zeta * math.sqrt(k / m_wall),
        gammat_pair=mu * m * g / (v_reg * m_pair),
        gammat_wall=mu * m * g / (v_reg * m_wall),
        mu=mu,
        mass=m,
    )


def write_liggghts_case(folder, pos, box=BOX, dt=DT, steps=STEPS, ranks=1):
    """Data file and input script of the box scene in ``folder``; returns the input path."""
    folder = Path(folder)
    lines = [
        "LIGGGHTS box scene (tsm bench.peer_liggghts)",
        "",
        f"{len(pos)} atoms",
        "2 atom types",
        "",
        f"0.0 {box[0]!r} xlo xhi",
        f"0.0 {box[1]!r} ylo yhi",
        f"0.0 {box[2]!r} zlo zhi",
        "",
        "Atoms",
        "",
    ]
    lines += [f"{i + 1} 1 {2 * R!r} {DENSITY!r} {p[0]!r} {p[1]!r} {p[2]!r}" for i, p in enumerate(pos.tolist())]
    (folder / "box.data").write_text("\n".join(lines) + "\n")
    c = liggghts_coefficients()

    def pairs(pp, pw):  # peratomtypepair 2: (1,1) (1,2) (2,1) (2,2)
        return f"2 {pp!r} {pw!r} {pw!r} {pw!r}"

    grid = "processors 2 1 1" if ranks == 2 else "processors * * 1"
    walls = [("zplane", 0.0), ("xplane", 0.0), ("xplane", box[0]), ("yplane", 0.0), ("yplane", box[1])]
    wall_fixes = "\n".join(
        f"fix w{i} all wall/gran model hooke/stiffness tangential no_history primitive type 2 {kind} {where!r}"
        for i, (kind, where) in enumerate(walls)
    )
    text = f"""# box scene of bench.peer_liggghts: same law as tsm_sim (see the bench's docstring)
atom_style granular
atom_modify map array
boundary f f f
newton off
communicate single vel yes
{grid}
units si
read_data box.data
neighbor {SKIN!r} bin
neigh_modify delay 0
fix m1 all property/global kn peratomtypepair {pairs(c['kn'], c['kn'])}
fix m2 all property/global kt peratomtypepair {pairs(c['kt'], c['kt'])}
fix m3 all property/global gamman peratomtypepair {pairs(c['gamman_pair'], c['gamman_wall'])}
fix m4 all property/global gammat peratomtypepair {pairs(c['gammat_pair'], c['gammat_wall'])}
fix m5 all property/global coefficientFriction peratomtypepair {pairs(c['mu'], c['mu'])}
pair_style gran model hooke/stiffness tangential no_history
pair_coeff * *
timestep {dt!r}
fix gravi all gravity {G!r} vector 0.0 0.0 -1.0
{wall_fixes}
fix integr all nve/sphere
compute rke all erotate/sphere
compute zmax all reduce max z
compute zavg all reduce ave z
thermo_style custom step atoms ke c_rke c_zmax c_zavg
thermo_modify format float %.12g
thermo {10 * steps}
run {steps}
"""
    path = folder / "in.box"
    path.write_text(text)
    (folder / "in.setup").write_text(text.replace(f"run {steps}\n", "run 0\n"))  # set-up only, for CPU time
    return path


def _child_cpu():
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


_LOOP = re.compile(r"Loop time of ([0-9.eE+-]+) on (\d+) procs for (\d+) steps with (\d+) atoms")


def liggghts_command(binary, ranks, script="in.box"):
    """The command line of one LIGGGHTS run (mpirun for more than one rank)."""
    cmd = [binary, "-in", script, "-log", "none", "-echo", "none"]
    if ranks > 1:
        cmd = ["mpirun", "--allow-run-as-root", "--oversubscribe", "-np", str(ranks)] + cmd
    return cmd


def liggghts_setup_cpu(binary, folder, ranks, reps=2):
    """CPU seconds of a LIGGGHTS run that only sets up (``run 0``), median of ``reps``."""
    cpu = []
    for _ in range(reps):
        c0 = _child_cpu()
        subprocess.run(
            liggghts_command(binary, ranks, "in.setup"), cwd=folder, capture_output=True, timeout=600, check=True
        )
        cpu.append(_child_cpu() - c0)
    return statistics.median(cpu)


def run_liggghts(binary, folder, ranks, steps=STEPS, setup_cpu=0.0):
    """One LIGGGHTS run in ``folder`` (case written for ``ranks``); returns a result row.

    wall_s is LIGGGHTS' own "Loop time"; cpu_s the CPU time of its processes less ``setup_cpu``.
    """
    cmd = liggghts_command(binary, ranks)
    load = os.getloadavg()[0]
    c0 = _child_cpu()
    t0 = time.perf_counter()
    out = subprocess.run(cmd, cwd=folder, capture_output=True, text=True, timeout=600)
    proc_wall = time.perf_counter() - t0
    cpu = _child_cpu() - c0 - setup_cpu
    if out.returncode != 0:
        raise RuntimeError(f"LIGGGHTS failed ({out.returncode}): {out.stdout[-2000:]} {out.stderr[-2000:]}")
    m = _LOOP.search(out.stdout)
    if m is None:
        raise RuntimeError(f"no 'Loop time' in LIGGGHTS output: {out.stdout[-2000:]}")
    loop, procs, nsteps, natoms = float(m.group(1)), int(m.group(2)), int(m.group(3)), int(m.group(4))
    last = [ln.split() for ln in out.stdout.splitlines() if re.match(rf"\s*{nsteps}\s+{natoms}\s", ln)][-1]
    ke, rke, zmax, zavg = (float(v) for v in last[2:6])
    builds = re.search(r"Neighbor list builds = (\d+)", out.stdout)
    return dict(
        code="liggghts",
        ranks=procs,
        wall_s=loop,
        cpu_s=cpu,
        process_wall_s=proc_wall,
        steps=nsteps,
        n=natoms,
        particle_steps_per_s=natoms * nsteps / loop,
        particle_steps_per_cpu_s=natoms * nsteps / cpu,
        neighbour_builds=int(builds.group(1)) if builds else None,
        load_before=load,
        load_after=os.getloadavg()[0],
        bed_top_m=zmax + R,
        mean_z_m=zavg,
        ke_j=ke,
        ke_rot_j=rke,
    )


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m bench.peer_liggghts", description=__doc__.splitlines()[0])
    p.add_argument("--json", default=str(ROOT / "bench" / "results" / "peer_liggghts.json"))
    p.add_argument("--png", default=None, help="plot (default: the JSON path with .png)")
    p.add_argument("--reps", type=int, default=5, help="timed repetitions of each code, alternating")
    p.add_argument("--ranks", type=int, nargs="+", default=[1, 2], help="LIGGGHTS MPI ranks to probe")
    p.add_argument("--threads", type=int, nargs="+", default=[1], help="(kept for old command lines: one thread)")
    p.add_argument(
        "--team",
        type=int,
        nargs="*",
        default=[2],
        help="our thread-team sizes to probe (tsm_sim.team; numba itself on one thread)",
    )
    p.add_argument("--liggghts", default=shutil.which("liggghts") or "liggghts")
    p.add_argument(
        "--rest-steps",
        type=int,
        default=25000,
        help="steps of the untimed run to rest that compares the settled beds (0: skip)",
    )
    a = p.parse_args(argv)
    if shutil.which(a.liggghts) is None:
        p.error(
            f"LIGGGHTS binary {a.liggghts!r} not found: install it (Debian: apt-get install -y liggghts) "
            f"or pass --liggghts PATH"
        )
    jit = warm_up()
    pos = lattice()
    scene = our_scene(pos)
    work = Path(tempfile.mkdtemp(prefix="peer_liggghts_"))
    folders = {}
    for nr in a.ranks:
        folders[nr] = work / f"ranks{nr}"
        folders[nr].mkdir()
        write_liggghts_case(folders[nr], pos, ranks=nr)
    rest = None
    if a.rest_steps:
        # the same scene run on to rest (untimed): both beds should end at the same height
        (work / "rest").mkdir()
        write_liggghts_case(work / "rest", pos, steps=a.rest_steps)
        rest = dict(
            steps=a.rest_steps,
            ours=run_ours(scene, steps=a.rest_steps),
            liggghts=run_liggghts(a.liggghts, work / "rest", 1, steps=a.rest_steps),
        )
        rest["static_column_top_m"] = static_column_top()
        for c in ("ours", "liggghts"):
            r = rest[c]
            print(
                f"at rest after {a.rest_steps} steps, {c:8s}: bed top {r['bed_top_m'] * 1e3:.3f} mm, mean z "
                f"{r['mean_z_m'] * 1e3:.3f} mm, KE {r['ke_j']:.3g} J",
                flush=True,
            )
        print(f"static column of {SIDE} spheres: top at {rest['static_column_top_m'] * 1e3:.3f} mm", flush=True)
    run_ours(scene, steps=200, threads=1)  # warm caches and the allocator, not timed
    setup = {nr: liggghts_setup_cpu(a.liggghts, folders[nr], nr) for nr in a.ranks}
    # probe: each rank count twice, beside our runs, to pick LIGGGHTS' best configuration here
    # and ours on each thread count, to pick our best configuration the same way
    # Our thread counts are probed in fresh processes: numba's TBB pool, once it has run two threads,
    # can slow later one-thread runs of the same process by several times (measured here), so a
    # two-thread probe in this process would spoil the timed runs that follow.
    configs = [(th, 1) for th in a.threads] + [(1, tm) for tm in a.team if tm > 1]
    probe = []
    for _ in range(2):
        for k in range(max(len(a.ranks), len(configs))):
            nr, (th, tm) = a.ranks[k % len(a.ranks)], configs[k % len(configs)]
            probe.append(run_liggghts(a.liggghts, folders[nr], nr, setup_cpu=setup[nr]))
            probe.append(run_ours_subprocess(th, team=tm))
    med_wall = lambda key, v: statistics.median(r["wall_s"] for r in probe if r.get(key) == v)  # noqa: E731
    best = min(a.ranks, key=lambda nr: med_wall("ranks", nr))
    best_th, best_tm = min(configs, key=lambda c: med_wall("config", config_name(*c)))
    print(
        "probe: LIGGGHTS ranks "
        + ", ".join(f"{nr}: {med_wall('ranks', nr):.3f} s" for nr in a.ranks)
        + f" -> {best} rank(s); ours "
        + ", ".join(f"{config_name(*c)}: {med_wall('config', config_name(*c)):.3f} s" for c in configs)
        + f" -> {config_name(best_th, best_tm)}",
        flush=True,
    )
    if (best_th, best_tm) != (1, 1):
        run_ours(scene, steps=200, threads=best_th, team=best_tm)
    runs = []
    for rep in range(a.reps):
        pair = [
            run_ours(scene, threads=best_th, team=best_tm),
            run_liggghts(a.liggghts, folders[best], best, setup_cpu=setup[best]),
        ]
        if rep % 2:
            pair.reverse()  # alternate which code goes first
        for r in pair:
            r["rep"] = rep
        runs += pair
        o, lg = (next(r for r in pair if r["code"] == c) for c in ("ours", "liggghts"))
        print(
            f"rep {rep}: ours {o['particle_steps_per_s'] / 1e6:6.2f} M/s ({o['wall_s']:.3f} s)   LIGGGHTS "
            f"{lg['particle_steps_per_s'] / 1e6:6.2f} M/s ({lg['wall_s']:.3f} s)   ratio "
            f"{o['particle_steps_per_s'] / lg['particle_steps_per_s']:.2f}   load {o['load_before']:.2f}",
            flush=True,
        )
    ours = [r for r in runs if r["code"] == "ours"]
    lig = [r for r in runs if r["code"] == "liggghts"]
    med = lambda rows, key: statistics.median(r[key] for r in rows)  # noqa: E731
    ratios = [
        o["particle_steps_per_s"] / lg["particle_steps_per_s"]
        for o, lg in zip(sorted(ours, key=lambda r: r["rep"]), sorted(lig, key=lambda r: r["rep"]))
    ]
    settle = {
        c: {k: med(rows, k) for k in ("bed_top_m", "mean_z_m", "ke_j", "ke_rot_j")}
        for c, rows in (("ours", ours), ("liggghts", lig))
    }
    out = dict(
        benchmark="peer_liggghts",
        n_particles=len(pos),
        steps=STEPS,
        dt=DT,
        ours_particle_steps_per_s=med(ours, "particle_steps_per_s"),
        liggghts_particle_steps_per_s=med(lig, "particle_steps_per_s"),
        ratio=med(ours, "particle_steps_per_s") / med(lig, "particle_steps_per_s"),
        ratio_median_of_pairs=statistics.median(ratios),
        ours_particle_steps_per_cpu_s=med(ours, "particle_steps_per_cpu_s"),
        liggghts_particle_steps_per_cpu_s=med(lig, "particle_steps_per_cpu_s"),
        ratio_cpu=med(ours, "particle_steps_per_cpu_s") / med(lig, "particle_steps_per_cpu_s"),
        liggghts_setup_cpu_s=setup,
        liggghts_command=" ".join(liggghts_command(a.liggghts, best)),
        liggghts_ranks=best,
        ours_threads=best_th,
        ours_team=best_tm,
        ours_config=config_name(best_th, best_tm),
        probe_median_wall_s={
            **{f"liggghts ranks={nr}": med_wall("ranks", nr) for nr in a.ranks},
            **{f"ours {config_name(*c)}": med_wall("config", config_name(*c)) for c in configs},
        },
        settle=settle,
        rest=rest,
        liggghts_coefficients=liggghts_coefficients(),
        scene=dict(
            radius_m=R,
            density=DENSITY,
            lattice=[SIDE] * 3,
            spacing_m=SPACING,
            offset_m=OFFSET,
            box_m=list(BOX),
            stiffness=K,
            restitution=E,
            friction=MU,
            skin_m=SKIN,
            gravity=G,
        ),
        load_avg_end=list(os.getloadavg()),
        jit_time=jit,
        machine=dict(
            cpus=os.cpu_count(),
            numba_threads=numba.config.NUMBA_NUM_THREADS,
            python=platform.python_version(),
            numba=numba.__version__,
            liggghts=_liggghts_version(a.liggghts),
        ),
        probe=probe,
        runs=runs,
    )
    print(
        f"ours {out['ours_particle_steps_per_s'] / 1e6:.2f} M particle-steps/s, LIGGGHTS ({best} rank(s)) "
        f"{out['liggghts_particle_steps_per_s'] / 1e6:.2f} M/s, ratio {out['ratio']:.2f} "
        f"(median of pairs {out['ratio_median_of_pairs']:.2f}; per CPU second {out['ratio_cpu']:.2f})"
    )
    for c in ("ours", "liggghts"):
        s = settle[c]
        print(
            f"settle {c:8s}: bed top {s['bed_top_m'] * 1e3:.3f} mm, mean z {s['mean_z_m'] * 1e3:.3f} mm, "
            f"KE {s['ke_j']:.5g} J, rotational KE {s['ke_rot_j']:.3g} J"
        )
    Path(a.json).parent.mkdir(parents=True, exist_ok=True)
    Path(a.json).write_text(json.dumps(out, indent=1))
    png = a.png or str(Path(a.json).with_suffix(".png"))
    plot(out, png)
    shutil.rmtree(work, ignore_errors=True)
    print(f"wrote {a.json} and {png}")


def plot(out, path):
    """PNG: the probe's median loop time per configuration, and each timed pair's rates with the ratio."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.2), constrained_layout=True)
    probe = out.get("probe_median_wall_s", {})
    names = list(probe)
    a1.barh(names, [probe[k] for k in names], color=["C1" if k.startswith("liggghts") else "C0" for k in names])
    for k, name in enumerate(names):
        a1.text(probe[name], k, f" {probe[name]:.2f} s", va="center", fontsize=8)
    a1.invert_yaxis()
    a1.set_xlabel("probe: median loop wall time [s]")
    a1.set_xlim(0, max(probe.values(), default=1.0) * 1.25)
    runs = out["runs"]
    reps = sorted({r["rep"] for r in runs})
    ours = [next(r for r in runs if r["rep"] == k and r["code"] == "ours")["particle_steps_per_s"] / 1e6 for k in reps]
    lig = [
        next(r for r in runs if r["rep"] == k and r["code"] == "liggghts")["particle_steps_per_s"] / 1e6 for k in reps
    ]
    a2.plot(reps, ours, "o-", color="C0", label=f"ours ({out.get('ours_config', 'threads=1')})")
    a2.plot(reps, lig, "s-", color="C1", label=f"LIGGGHTS ({out['liggghts_ranks']} rank(s))")
    a2.set_xlabel("repetition (the two codes alternate)")
    a2.set_ylabel("M particle-steps / s")
    a2.set_ylim(bottom=0)
    a2.legend(loc="lower right")
    a2.set_title(f"median ratio {out['ratio']:.2f} (target 2.0); per CPU second {out['ratio_cpu']:.2f}", fontsize=10)
    fig.suptitle(f"box scene, {out['n_particles']} spheres, {out['steps']} steps")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _liggghts_version(binary):
    try:
        out = subprocess.run(
            [binary, "-h", "-log", "none"],
            capture_output=True,
            text=True,
            timeout=30,
            input="",
            cwd=tempfile.gettempdir(),
        )
    except OSError:
        return None
    m = re.search(r"LIGGGHTS \(Version ([^,)]+)", out.stdout)
    return m.group(1) if m else None


if __name__ == "__main__":
    main()
