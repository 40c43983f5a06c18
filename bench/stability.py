"""Numerical stability stress matrix.

    python -m bench.stability [--quick] [--json PATH] [--plot PATH] [--cases NAME ...]

Each case runs the real Simulator on the paper's scene (or a small analytic scene) pushed to a limit and
reports ``case``, ``ok``, ``max_overlap_ratio`` (largest overlap / radius seen), ``lost``, ``nan``,
``fault`` (the SimulationFault message, if any), simulated and wall time. A healthy case has no fault
(no NaN, no escape, no overlap beyond half a radius, no speed jump), lost = 0, and its overlap is
reported. The elastic, frictionless closed box also reports its energy drift over 10^6 steps.

Cases (the paper's continuous scene unless named otherwise; cases with eccentricity 0.3 m or tilts of 5 deg
use a 0.4 m inlet, see WIDE_INLET_M; cases at 250-300 rpm use k = 1e6 N/m, and one at 300 rpm with the
default k = 1e5 N/m must end in a reported overlap fault): time step at the refusal limit t_c/10; speed 0 to
300 rpm; alpha and beta at their limits;
eccentricity 0 and 0.3 m; the batch dump of all 3,483 particles at once; live jumps mid-run (speed 1 ->
250 rpm, eccentricity 0 -> 0.3 m, alpha 0 -> 2 deg); stiffness x10 at the automatic step; feed from 1
to 2,000 particles/s; particles inserted touching; the elastic closed box.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import time
from pathlib import Path

import numpy as np

from tsm_sim.scene import Scene
from tsm_sim.simulator import SimulationFault, Simulator, warm_up

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "config" / "paper_continuous.yaml"
BATCH = ROOT / "config" / "paper_batch.yaml"
# The nozzle is fixed on the shaft axis; large eccentricities and tilts move the paper's 0.1 m inlet off
# the feed stream (Simulator refuses that), so those cases widen the inlet (and the feed tube with it).
WIDE_INLET_M = 0.4
# Relative energy drift allowed in the elastic closed box over 10^6 steps at the automatic step t_c/10.
# With the continuous-time law velocity Verlet's energy error per contact is a random walk of
# O((dt/t_c)^2) terms (-1.7e-2 over the 174 s of 10^6 steps); the discrete law, which also solves the
# elastic contact's mean restitution (tsm_sim.contact), drifts 2.1e-3. 2 % is what one collision at
# e = 0.99 dissipates; the paper scene's e = 0.8 removes 36 % per collision.
DRIFT_BOUND = 2e-2
STIFF = {"contact.particle.stiffness": 1e6, "contact.wall.stiffness": 1e6}


def paper(**changes):
    """The paper's continuous scene with dotted-key changes."""
    return Scene.from_file(PAPER).with_changes(changes)


def run_case(name, scene, duration, jumps=(), extra=None, expect=None):
    """Run ``scene`` for ``duration`` [s] with live changes ``jumps`` = [(t, key, value)]; returns a row.

    ``expect``: a fault kind the case is meant to provoke; then ok = that fault was detected and reported.
    """
    t0 = time.perf_counter()
    fault = None
    sim = None
    try:
        sim = Simulator(scene)
        for t_jump, key, value in sorted(jumps):
            sim.advance(max(t_jump - sim.t, 0.0))
            sim.set_param(key, value)
        sim.advance(max(duration - sim.t, 0.0))
    except SimulationFault as exc:
        fault = exc
    wall = time.perf_counter() - t0
    s = sim.summary(wall) if sim is not None else {}
    row = dict(
        case=name,
        ok=fault is None and s.get("lost", 1) == 0,
        max_overlap_ratio=float(s.get("max_overlap_ratio", math.nan)),
        lost=int(s.get("lost", 0)),
        nan=bool(fault is not None and fault.info["kind"] == "nan"),
        fault=None if fault is None else str(fault),
        fault_kind=None if fault is None else fault.info["kind"],
        sim_time=float(s.get("sim_time", 0.0)),
        wall_time=wall,
        fed=int(s.get("fed", 0)),
        in_machine=int(s.get("in_machine", 0)),
        left=int(s.get("left", 0)),
        dt=float(s.get("dt", 0.0)),
        steps=int(s.get("steps", 0)),
    )
    row["ok"] = row["ok"] and row["max_overlap_ratio"] < 0.5
    row["expected_fault"] = expect
    if expect is not None:
        row["ok"] = fault is not None and fault.info["kind"] == expect and row["lost"] == 0
    if extra:
        row.update(extra(sim))
    return row


# ---------------------------------------------------------------------------- the elastic closed box
def box_scene(n_side=2, radius=0.018, speed=0.5, seed=3):
    """Level 1 of a still, untilted machine as a closed box: elastic (e = 1), frictionless, no gravity;
    spheres too large for the deck's holes (w = 11 mm) and higher than the outlets (kept 10 mm high),
    with random velocities of magnitude ``speed`` [m/s]."""
    rng = np.random.default_rng(seed)
    pts = []
    for i in range(n_side):
        for j in range(n_side):
            for k in range(n_side):
                p = np.array([-0.2 + 0.2 * i, -0.2 + 0.2 * j, 0.09 + 0.06 * k])
                v = rng.normal(size=3)
                v *= speed / np.linalg.norm(v)
                pts.extend([*p, *v, radius])
    return Scene.from_dict(
        {
            "feed.mode": "none",
            "machine.speed_rpm": 0.0,
            "machine.alpha_deg": 0.0,
            "machine.beta_deg": 0.0,
            "machine.eccentricity_m": 0.0,
            "solver.gravity": 0.0,
            "geometry.outlet_height_m": 0.01,
            "geometry.outlet_width_deg": 1.0,
            "contact.particle.restitution": 1.0,
            "contact.wall.restitution": 1.0,
            "contact.particle.friction": 0.0,
            "contact.wall.friction": 0.0,
            "particles.initial": pts,
        }
    )


def kinetic_energy(sim):
    """Translational + rotational kinetic energy [J] of the particles in the machine."""
    s = sim.state
    trans = 0.5 * np.sum(s.mass * np.einsum("ij,ij->i", s.vel, s.vel))
    rot = 0.5 * np.sum(np.einsum("ij,ij->i", s.omg, s.omg) / s.inv_i)
    return float(trans + rot)


def elastic_box(steps, samples=200):
    """The elastic box over ``steps`` steps: relative energy drift, robust to samples taken mid-contact.

    With no gravity the energy is kinetic between contacts; a sample inside a contact misses the spring's
    share, so the drift compares the upper envelope (95th percentile) of the first and the last tenth.
    """
    scene = box_scene()
    t0 = time.perf_counter()
    sim = Simulator(scene)
    e0 = kinetic_energy(sim)
    every = max(steps // samples, 1)
    energies = []
    fault = None
    try:
        done = 0
        while done < steps:
            k = min(every, steps - done)
            sim.advance(k * sim.dt)
            done += k
            energies.append(kinetic_energy(sim))
    except SimulationFault as exc:
        fault = exc
    wall = time.perf_counter() - t0
    e = np.array(energies) / e0
    tenth = max(len(e) // 10, 1)
    drift = float(np.percentile(e[-tenth:], 95) - np.percentile(e[:tenth], 95)) if len(e) else math.nan
    s = sim.summary(wall)
    return dict(
        case=f"elastic_box_{steps}_steps",
        ok=fault is None and s["lost"] == 0 and abs(drift) < DRIFT_BOUND and s["max_overlap_ratio"] < 0.5,
        max_overlap_ratio=s["max_overlap_ratio"],
        lost=s["lost"],
        nan=bool(fault and fault.info["kind"] == "nan"),
        fault=None if fault is None else str(fault),
        fault_kind=None if fault is None else fault.info["kind"],
        sim_time=s["sim_time"],
        wall_time=wall,
        steps=s["steps"],
        dt=s["dt"],
        energy_drift=drift,
        energy_min=float(e.min()) if len(e) else None,
        energy_max=float(e.max()) if len(e) else None,
        fed=s["fed"],
        in_machine=s["in_machine"],
        left=s["left"],
    )


def touching_scene(n=5, layers=3, radius=0.015):
    """A lattice of spheres inserted exactly touching (centres 2 r apart) on the floor of level 1."""
    pts = []
    for i in range(n):
        for j in range(n):
            for k in range(layers):
                pts.extend(
                    [
                        -n * radius + 2 * radius * i,
                        -n * radius + 2 * radius * j,
                        0.05 + radius + 2 * radius * k,
                        0.0,
                        0.0,
                        0.0,
                        radius,
                    ]
                )
    return paper(**{"feed.mode": "none", "particles.initial": pts})


# ---------------------------------------------------------------------------- the matrix
def cases(quick):
    """(name, thunk) for every case; durations in simulated seconds."""
    d = 1.5 if quick else 5.0
    out = [
        (
            "dt_at_refusal_limit_tc_over_10",
            lambda: run_case("dt_at_refusal_limit_tc_over_10", paper(**{"solver.dt_divisor": 10.0}), d),
        )
    ]
    for rpm in (0.0, 50.0, 150.0):
        out.append(
            (
                f"speed_{rpm:g}_rpm",
                lambda rpm=rpm: run_case(f"speed_{rpm:g}_rpm", paper(**{"machine.speed_rpm": rpm}), d),
            )
        )
    # The spinning vessel above ~200 rpm flings particles from the centre against the wall at up to
    # omega R (25 m/s at 300 rpm): with k = 1e5 N/m held (no contact.auto_stiffness) that overlaps more
    # than half a radius, a real fault the detector must report. Ten times the stiffness (the automatic
    # step follows) keeps it healthy, and the default tumbling vessel at 300 rpm runs at the default k.
    spin = {"machine.motion": "spinning", "contact.auto_stiffness": False}
    out.append(
        (
            "speed_300_rpm_k1e6",
            lambda: run_case("speed_300_rpm_k1e6", paper(**{"machine.speed_rpm": 300.0, **STIFF}), d),
        )
    )
    out.append(
        (
            "speed_300_rpm_spinning_k1e5_expect_overlap_fault",
            lambda: run_case(
                "speed_300_rpm_spinning_k1e5_expect_overlap_fault",
                paper(**{"machine.speed_rpm": 300.0, **spin}),
                d,
                expect="overlap",
            ),
        )
    )
    wide = {"geometry.inlet_radius_m": WIDE_INLET_M}
    for name, ch in (
        ("alpha_5_deg", {"machine.alpha_deg": 5.0, **wide}),
        ("beta_5_deg", {"machine.beta_deg": 5.0, **wide}),
        ("alpha_beta_5_deg", {"machine.alpha_deg": 5.0, "machine.beta_deg": 5.0, **wide}),
        ("alpha_beta_0_deg", {"machine.alpha_deg": 0.0, "machine.beta_deg": 0.0}),
        ("eccentricity_0_m", {"machine.eccentricity_m": 0.0}),
        ("eccentricity_0.3_m", {"machine.eccentricity_m": 0.3, **wide}),
        ("stiffness_x10_auto_step", STIFF),
        ("feed_1_per_s", {"feed.rate": 1.0}),
        ("feed_2000_per_s", {"feed.rate": 2000.0}),
    ):
        out.append((name, lambda name=name, ch=ch: run_case(name, paper(**ch), d)))
    half = 0.5 * d
    for name, key, v0, v1, ch in (
        ("jump_speed_1_to_250_rpm_k1e6", "machine.speed_rpm", 1.0, 250.0, STIFF),
        ("jump_eccentricity_0_to_0.3_m", "machine.eccentricity_m", 0.0, 0.3, wide),
        ("jump_alpha_0_to_2_deg", "machine.alpha_deg", 0.0, 2.0, {}),
    ):
        out.append(
            (
                name,
                lambda name=name, key=key, v0=v0, v1=v1, ch=ch: run_case(
                    name, paper(**{key: v0, **ch}), d, jumps=[(half, key, v1)]
                ),
            )
        )
    out.append(("batch_dump_3483", lambda: run_case("batch_dump_3483", Scene.from_file(BATCH), 0.3 if quick else 1.0)))
    out.append(("inserted_touching", lambda: run_case("inserted_touching", touching_scene(), 0.3 if quick else 1.0)))
    out.append(("elastic_box", lambda: elastic_box(100_000 if quick else 1_000_000)))
    return out


def plot(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(10, 5))
    names = [r["case"] for r in rows]
    vals = [r["max_overlap_ratio"] for r in rows]
    ax.barh(names, vals, color=["tab:green" if r["ok"] else "tab:red" for r in rows])
    ax.axvline(0.5, color="k", ls="--", label="fault limit (half a radius)")
    ax.set_xlabel("largest overlap / radius")
    ax.set_title("Stability matrix: green = healthy (no fault, lost = 0)")
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m bench.stability", description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="short runs (1 s simulated, 10^5 box steps)")
    p.add_argument("--json", help="default bench/results/stability.json (--quick: stability_quick.json)")
    p.add_argument("--plot", help="default bench/results/stability.png (--quick: stability_quick.png)")
    p.add_argument("--cases", nargs="*", help="run only these cases (names or prefixes)")
    args = p.parse_args(argv)
    stem = "stability_quick" if args.quick else "stability"
    args.json = args.json or str(ROOT / "bench" / "results" / f"{stem}.json")
    args.plot = args.plot or str(ROOT / "bench" / "results" / f"{stem}.png")
    jit = warm_up()
    rows = []
    print(f"{'case':<34} {'ok':>3} {'overlap/r':>9} {'lost':>4} {'sim s':>6} {'wall s':>7}  note")
    for name, thunk in cases(args.quick):
        if args.cases and not any(name.startswith(c) for c in args.cases):
            continue
        r = thunk()
        rows.append(r)
        note = r["fault"] or (f"energy drift {r['energy_drift']:.2e}" if "energy_drift" in r else "")
        print(
            f"{r['case']:<34} {'yes' if r['ok'] else 'NO':>3} {r['max_overlap_ratio']:9.3f} {r['lost']:>4} "
            f"{r['sim_time']:6.2f} {r['wall_time']:7.1f}  {note}",
            flush=True,
        )
    out = dict(
        quick=args.quick,
        jit_time=jit,
        cases=rows,
        all_ok=all(r["ok"] for r in rows),
        worst_overlap_ratio=max(r["max_overlap_ratio"] for r in rows),
        machine=platform.node(),
        load_avg=list(__import__("os").getloadavg()),
    )
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(out, indent=1))
    plot(rows, args.plot)
    print(
        f"all healthy: {out['all_ok']}; worst overlap {out['worst_overlap_ratio']:.3f} of a radius; "
        f"wrote {args.json}, {args.plot}"
    )
    return 0 if out["all_ok"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
