"""Fault injection: bad and hostile inputs, impossible physics and a killed parent.

Every input is bounded before work starts (docs/reliability.md): each case gives exit 2 with one line
naming the problem (or a correct run), never a traceback, a hang or a silently wrong number. The sim
child of tsm-twin dies with it, and tsm-twin never deletes an earlier run.
"""

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests import ros_domain
from tests.conftest import still_machine
from tests.test_cli import BATCH, PAPER, TWO, assert_bad_input, run_cli
from tsm_sim import cli
from tsm_sim import scene as scene_mod
from tsm_sim.faults import FAULT_OVERLAP_RATIO
from tsm_sim.feed import batch_positions
from tsm_sim.scene import (
    MAX_PARTICLES,
    MAX_YAML_DEPTH,
    MAX_YAML_NODES,
    SCENE_MESSAGE_CHARS,
    Scene,
    SceneError,
)
from tsm_sim.simulator import SimulationFault, Simulator, initial_overlap

ROOT = Path(__file__).resolve().parents[1]
DOMAIN_ID = ros_domain.allocate(__name__)
HANG_GUARD_S = 120  # a subprocess still running after this is a hang (the cases take about a second)


def _scene_file(tmp_path, body, name="bad.yaml"):
    path = tmp_path / name
    path.write_bytes(body if isinstance(body, bytes) else body.encode())
    return str(path)


def _params(text):
    return "tsm_sim:\n  ros__parameters:\n" + text


def _run(*args, **kw):
    return run_cli(*args, timeout=HANG_GUARD_S, **kw)


def _node(*args):
    env = dict(
        os.environ, ROS_DOMAIN_ID=str(DOMAIN_ID), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", PYTHONPATH=str(ROOT)
    )
    return subprocess.run(
        [sys.executable, "-m", "tsm_sim.cli", "node", *args],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=HANG_GUARD_S,
    )


# ----------------------------------------------------------------------------- scene files


def _bomb(levels=12, fan=8):
    lines = ['a0: &a0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    for i in range(1, levels + 1):
        lines.append(f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * fan) + "]")
    return _params("    machine:\n      speed_rpm: 50.0\n") + "\n".join(lines) + "\n"


def test_the_yaml_alias_bomb_is_refused_while_composing(tmp_path):
    # 12 levels of 8 aliases stand for 9 * 8**12 = 6e11 strings; the loader counts each alias as the nodes
    # it repeats and stops at MAX_YAML_NODES, before anything is built
    bomb = _bomb()
    assert len(bomb) < 1000
    path = _scene_file(tmp_path, bomb)
    with pytest.raises(SceneError, match=rf"alias \*a\d+ .*beyond {MAX_YAML_NODES} nodes") as err:
        Scene.from_file(path)
    assert len(str(err.value)) < 300
    line = assert_bad_input(_run(path, "--duration", "0.01"), "bad.yaml", "alias")
    assert len(line) < 300
    # an alias or two is an ordinary scene
    ok = Scene.from_file(_scene_file(tmp_path, _params("    machine: {alpha_deg: &a 1.5, beta_deg: *a}\n"), "ok.yaml"))
    assert ok["machine.alpha_deg"] == ok["machine.beta_deg"] == 1.5


def test_the_node_count_includes_what_aliases_repeat():
    loader = scene_mod._StrictLoader("a: &x [1, 2, 3]\nb: [*x, *x]\n")
    try:
        loader.get_single_data()
        # mapping 1 + keys 2 + [1,2,3] 4 + [*x, *x] 1 + 2 * 4 = 16
        assert loader._nodes == 16
    finally:
        loader.dispose()


@pytest.mark.parametrize(
    "body, needles",
    [
        (_params("    machine:\n      speed_rpm: 5\xff0.0\n").encode("latin-1"), ["bad.yaml:4", "not UTF-8", "0xff"]),
        (_params("    ? [a, b]\n    : 1\n"), ["bad.yaml:3", "key of type array"]),
        (_params("    solver:\n      seed: " + "9" * 5001 + "\n"), ["bad.yaml", "more than 4300 digits"]),
        (
            _params("    machine: " + "[" * 100_000 + "]" * 100_000 + "\n"),
            ["bad.yaml:3", f"nesting deeper than {MAX_YAML_DEPTH}"],
        ),
        ("\x00\x01 binary", ["bad.yaml", "YAML error"]),
    ],
    ids=["non-utf8", "complex-key", "5001-digit-int", "nesting-1e5", "binary"],
)
def test_unreadable_scene_files_exit_2_with_one_line(tmp_path, body, needles):
    path = _scene_file(tmp_path, body)
    line = assert_bad_input(_run(path, "--duration", "0.01"), *needles)
    assert len(line) <= SCENE_MESSAGE_CHARS + 100


def test_an_endless_or_huge_scene_file_is_refused_unread(tmp_path):
    assert_bad_input(
        _run("/dev/zero", "--duration", "0.01"), "/dev/zero", "longer than", str(scene_mod.MAX_SCENE_BYTES)
    )
    big = tmp_path / "big.yaml"
    big.write_bytes(b"#" * (scene_mod.MAX_SCENE_BYTES + 1))
    assert_bad_input(_run(str(big), "--duration", "0.01"), "big.yaml", f"{scene_mod.MAX_SCENE_BYTES + 1} bytes")


def test_a_huge_value_is_not_echoed_back():
    with pytest.raises(SceneError) as err:
        Scene.from_dict({"machine.motion": "x" * 1_000_000})
    msg = str(err.value)
    assert msg.startswith("machine.motion = 'xxx") and msg.endswith("more characters)")
    assert len(msg) < SCENE_MESSAGE_CHARS + 40 and "\n" not in msg


# ----------------------------------------------------------------------------- caps on the work


def test_a_few_particles_in_a_large_vessel_run_without_building_every_lattice_site(tmp_path):
    # the batch lattice of a 3 m vessel with 2 m levels for 1 mm spheres has 6e9 sites; one is built
    proc = _run(
        BATCH,
        "--duration",
        "0.01",
        "--quiet",
        "--json",
        str(tmp_path / "s.json"),
        "--set",
        "geometry.radius_m=[3.0]",
        "--set",
        "geometry.level_height_m=2.0",
        "--set",
        "particles.radii_mm=[1.0]",
        "--set",
        "particles.counts=[1]",
    )
    assert proc.returncode == 0, proc.stderr
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["fed"] == s["in_machine"] == 1 and s["lost"] == 0


def test_the_lazy_lattice_gives_the_same_sites_as_the_whole_one():
    def whole(radii, level_z, level_height, radius, rng, gap_ratio=0.1):  # every site, then the first N
        rmax = float(np.max(radii))
        s = 2.0 * rmax * (1.0 + gap_ratio)
        n_xy = int(radius / s) + 1
        g = np.arange(-n_xy, n_xy + 1) * s
        xx, yy = np.meshgrid(g, g, indexing="ij")
        xy = np.column_stack([xx.ravel(), yy.ravel()])
        xy = xy[np.hypot(xy[:, 0], xy[:, 1]) < radius - s / 2 - rmax * gap_ratio]
        zs = np.arange(level_z + s / 2, level_z + level_height - s / 2 + 1e-12, s)
        sites = np.array([(x, y, z) for z in zs for x, y in xy])[: len(radii)]
        room = (s / 2 - radii)[:, None]
        return sites + (rng.random((len(radii), 3)) * 2 - 1) * room * 0.9

    radii = np.random.default_rng(1).choice([0.010, 0.012, 0.018], 2400)
    for n, radius in ((2400, 0.8), (7, 0.3), (745, 0.3)):
        a = batch_positions(radii[:n], 0.85, 0.2, radius, np.random.default_rng(5))
        b = whole(radii[:n], 0.85, 0.2, radius, np.random.default_rng(5))
        assert np.array_equal(a, b), n
    with pytest.raises(ValueError, match="holds 745 lattice sites"):
        batch_positions(radii[:746], 0.85, 0.2, 0.3, np.random.default_rng(5))


def test_the_total_particle_count_is_capped(tmp_path):
    radii = ", ".join(f"{10.0 + 0.01 * i:.2f}" for i in range(1000))
    counts = ", ".join(["1000000"] * 1000)
    assert_bad_input(
        _run(
            BATCH,
            "--duration",
            "0.01",
            "--set",
            f"particles.radii_mm=[{radii}]",
            "--set",
            f"particles.counts=[{counts}]",
        ),
        "1000000000 particles",
        f"at most {MAX_PARTICLES}",
    )
    Scene.from_dict({"particles.counts": [MAX_PARTICLES, 0, 0, 0, 0]})  # at the cap: allowed
    with pytest.raises(SceneError, match="1000001 particles"):
        Scene.from_dict(
            {"particles.counts": [MAX_PARTICLES, 0, 0, 0, 0], "particles.initial": [0.0, 0.0, 0.3, 0.0, 0.0, 0.0, 0.01]}
        )


@pytest.mark.parametrize("every", ["0.00001", "0.0000001"])
def test_a_snapshot_interval_below_the_step_exits_2(tmp_path, every):
    assert_bad_input(
        _run(TWO, "--duration", "0.1", "--states", str(tmp_path / "s.npz"), "--state-every", every),
        "--state-every",
        "below the time step",
    )


def test_too_many_snapshots_exit_2(tmp_path):
    assert_bad_input(
        _run(TWO, "--duration", "100", "--states", str(tmp_path / "s.npz"), "--state-every", "0.001"),
        "100002 snapshots",
        f"at most {cli.MAX_SNAPSHOTS}",
    )
    with pytest.raises(ValueError, match="particle rows"):
        cli.check_snapshots(0.1, 15.0, 1e-5, 200_000)
    cli.check_snapshots(0.1, 15.0, 1e-5, 3483)  # the paper's run: 152 snapshots of 3,483 particles
    # the batch package (placed at t = 0) counts once: 6,668 snapshots of the paper's 3,483 particles
    proc = _run(BATCH, "--duration", "1000", "--states", str(tmp_path / "s.npz"), "--state-every", "0.15")
    assert_bad_input(proc, "6668 snapshots of up to 3483 particles", f"at most {cli.MAX_SNAPSHOT_ROWS}")


def test_snapshots_at_one_step_end_on_time(tmp_path):
    # an interval of exactly dt: one snapshot per step, and the run ends at the duration
    sim = Simulator(Scene.from_file(TWO))
    npz = tmp_path / "s.npz"
    proc = _run(TWO, "--duration", f"{20 * sim.dt!r}", "--quiet", "--states", str(npz), "--state-every", f"{sim.dt!r}")
    assert proc.returncode == 0, proc.stderr
    t = np.load(npz)["t"]
    assert len(t) == 21 and t[-1] == pytest.approx(20 * sim.dt, rel=1e-9)


# ----------------------------------------------------------------------------- the node's parameters


@pytest.mark.parametrize(
    "ros, needles",
    [
        (["-p", "foo:=1"], ["'foo'", "no such parameter"]),
        (["-p", "machine.sped_rpm:=80.0"], ["machine.sped_rpm", "did you mean 'machine.speed_rpm'"]),
        (["-p", "machine.speed_rpm:=80"], ["machine.speed_rpm", "write 80.0"]),
        (["-p", "use_sim_time:=3"], ["use_sim_time", "bool"]),
        (["--params-file", "/nonexistent/p.yaml"], ["--params-file", "does not exist"]),
    ],
    ids=["unknown", "typo", "int-for-double", "use_sim_time-int", "params-file-missing"],
)
def test_bad_ros_args_exit_2_before_the_node_starts(ros, needles):
    assert_bad_input(_node("--duration", "0.01", "--ros-args", *ros), *needles)


@pytest.mark.parametrize(
    "body, needles",
    [
        ("garbage: [\n", ["p.yaml:2", "YAML syntax error"]),
        ("\x00\x01\x02", ["p.yaml", "YAML error"]),
        ("- a\n- b\n", ["not a mapping"]),
        ("tsm_sim: 3\n", ["'tsm_sim'", "ros__parameters"]),
        ("/**:\n  ros__parameters:\n    machine:\n      sped_rpm: 60.0\n", ["machine.sped_rpm", "no such parameter"]),
        (_bomb(), ["p.yaml", "alias"]),
    ],
    ids=["syntax", "binary", "list", "not-a-node", "unknown-key", "alias-bomb"],
)
def test_a_garbage_params_file_exits_2_with_one_line(tmp_path, body, needles):
    path = _scene_file(tmp_path, body, "p.yaml")
    line = assert_bad_input(_node("--duration", "0.01", "--ros-args", "--params-file", path), *needles)
    assert "RCLError" not in line


def test_standard_and_scene_parameters_stay_accepted(tmp_path):
    path = _scene_file(
        tmp_path,
        "/**:\n  ros__parameters:\n    use_sim_time: false\n    machine:\n"
        "      speed_rpm: 60.0\nother_node:\n  ros__parameters:\n    foo: 1\n",
        "p.yaml",
    )
    cli.check_ros_args(
        [
            "tsm-sim",
            "--ros-args",
            "-p",
            "use_sim_time:=true",
            "-p",
            "solver.real_time_factor:=0.0",
            "-p",
            "qos_overrides./clock.publisher.depth:=5",
            "-p",
            "other_node:foo:=1",
            "-p",
            "tsm_sim:machine.alpha_deg:=1.5",
            "--params-file",
            path,
            "-r",
            "__ns:=/line1",
            "--log-level",
            "warn",
        ]
    )
    with pytest.raises(SceneError, match="'tsm_sim:foo'|'foo'"):
        cli.check_ros_args(["tsm-sim", "--ros-args", "-p", "tsm_sim:foo:=1"])
    # a remapped node name: the file's entry for that name applies
    renamed = _scene_file(tmp_path, "twin_a:\n  ros__parameters:\n    bar: 1.0\n", "r.yaml")
    cli.check_ros_args(["tsm-sim", "--ros-args", "--params-file", renamed])
    with pytest.raises(SceneError, match="'bar'"):
        cli.check_ros_args(["tsm-sim", "--ros-args", "-r", "__node:=twin_a", "--params-file", renamed])


def test_the_node_runs_with_a_params_file_and_use_sim_time(tmp_path):
    path = _scene_file(
        tmp_path, "/**:\n  ros__parameters:\n    use_sim_time: false\n    machine:\n      speed_rpm: 60.0\n", "p.yaml"
    )
    out = tmp_path / "n.json"
    proc = _node(
        TWO,
        "--duration",
        "0.02",
        "--json",
        str(out),
        "--ros-args",
        "--params-file",
        path,
        "-p",
        "solver.real_time_factor:=0.0",
    )
    assert proc.returncode == 0, proc.stderr
    assert json.loads(out.read_text())["parameters"]["machine.speed_rpm"] == 60.0


# ----------------------------------------------------------------------------- physics


def test_two_coincident_spheres_are_refused_at_load():
    with pytest.raises(SceneError, match=r"particles 0 and 1 .* have the same centre"):
        Simulator(still_machine([(0.0, 0.0, 0.3, 0.0, 0.0, 0.0, 0.01)] * 2))
    line = assert_bad_input(
        _run(
            TWO, "--set", "particles.initial=[0.0, 0.0, 0.3, 0.0, 0.0, 0.0, 0.01, 0.0, 0.0, 0.3, 0.0, 0.0, 0.0, 0.01]"
        ),
        "same centre",
    )
    assert "particles 0 and 1" in line


def test_twenty_thousand_coincident_spheres_are_refused_without_pairing_them():
    with pytest.raises(SceneError, match=r"particles 0 and 1 .* have the same centre"):
        Simulator(still_machine([(0.0, 0.0, 0.3, 0.0, 0.0, 0.0, 0.01)] * 20_000))
    # nearly coincident (within a micrometre): too dense to be anything but overlapping, refused by the
    # packing bound before their 2e8 pairs are listed
    rng = np.random.default_rng(1)
    p = rng.uniform(-1e-6, 1e-6, (20_000, 3)) + [0.0, 0.0, 0.3]
    with pytest.raises(SceneError, match="packed denser than"):
        Simulator(still_machine([(*q, 0.0, 0.0, 0.0, 0.01) for q in p]))


def _brute_worst(pos, rad):
    d = np.sqrt(((pos[:, None, :] - pos[None, :, :]) ** 2).sum(axis=2))
    ratio = (rad[:, None] + rad[None, :] - d) / np.minimum(rad[:, None], rad[None, :])
    np.fill_diagonal(ratio, -np.inf)
    i, j = np.unravel_index(np.argmax(ratio), ratio.shape)
    return (min(i, j), max(i, j), ratio[i, j]) if ratio[i, j] > FAULT_OVERLAP_RATIO else None


@pytest.mark.parametrize("seed", range(8))
def test_the_overlap_check_finds_the_worst_pair_as_a_full_search_does(seed):
    rng = np.random.default_rng(seed)
    n = 400
    rad = rng.choice([0.010, 0.014, 0.018], n)
    pos = rng.uniform(-0.25, 0.25, (n, 3)) * [1.0, 1.0, 0.5 + seed / 4]
    got, want = initial_overlap(pos, rad), _brute_worst(pos, rad)
    if want is None:
        assert got is None
    else:
        assert got[:2] == tuple(int(v) for v in want[:2]) and got[2] == pytest.approx(want[2], rel=1e-12)


def test_a_dense_touching_pack_is_accepted():
    # a body-centred lattice of 25,688 touching 10 mm spheres (nearest centres 20.0 mm apart): no overlap
    a = 0.04 / math.sqrt(3.0) + 1e-9
    g = np.arange(-0.3, 0.3, a)
    z = np.arange(0.07, 0.5, a)
    pts = [(x + dx, y + dx, h + dx, 0.0, 0.0, 0.0, 0.01) for x in g for y in g for h in z for dx in (0.0, a / 2)]
    sim = Simulator(still_machine(pts))
    assert sim.fed == len(pts) > 20_000


def test_a_sphere_overlapping_beyond_the_bound_is_refused():
    r = 0.01
    gap = 2 * r - 0.99 * FAULT_OVERLAP_RATIO * r  # overlap just within the bound: allowed
    Simulator(still_machine([(0.0, 0.0, 0.3, 0.0, 0.0, 0.0, r), (gap, 0.0, 0.3, 0.0, 0.0, 0.0, r)]))
    with pytest.raises(SceneError, match=r"overlap by 90% of the smaller radius \(at most 50% allowed\)"):
        Simulator(still_machine([(0.0, 0.0, 0.3, 0.0, 0.0, 0.0, r), (0.011, 0.0, 0.3, 0.0, 0.0, 0.0, r)]))


@pytest.mark.parametrize(
    "where, needle",
    [
        ((5.0, 0.0, 0.1), "more than its radius beyond the wall of level 1"),
        ((0.0, 0.0, 0.03), "below the floor of level 1"),
        ((0.5, 0.0, 1.2), "above the lid"),
        ((0.0, 0.0, 1.5), "above the lid"),
    ],
    ids=["x=5m", "below-floor", "above-lid", "above-tube"],
)
def test_a_sphere_outside_the_vessel_is_refused(where, needle):
    with pytest.raises(SceneError, match=needle):
        Simulator(still_machine([(*where, 0.0, 0.0, 0.0, 0.01), (0.0, 0.0, 0.3, 0.0, 0.0, 0.0, 0.01)]))


def test_the_x5_sphere_is_not_counted_as_sorted(tmp_path):
    # at load: exit 2 (it was counted sorted in level 1, c = 20 %)
    assert_bad_input(
        _run(TWO, "--set", "particles.initial=[5.0, 0.0, 0.1, 0.0, 0.0, 0.0, 0.01]"),
        "particle 0 at (5, 0, 0.1) m is outside the vessel",
    )
    # a particle put there during a run leaves through the outlet at phi' = 0 from outside: a fault,
    # nothing counted
    sim = Simulator(still_machine([(0.5, 0.0, 0.1, 0.0, 0.0, 0.0, 0.01), (0.0, 0.0, 0.3, 0.0, 0.0, 0.0, 0.01)]))
    sim.state.pos[0] = [5.0, 0.0, 0.1]
    with pytest.raises(SimulationFault) as err:
        sim.advance(0.01)
    assert err.value.info["kind"] == "escape" and "not counted" in err.value.info["detail"]
    s, g, over, _ = sim.counter.counts()
    assert s.sum() == g.sum() == over.sum() == 0 and sim.counter.left == 0 and sim.in_machine == 2


def test_a_sphere_leaving_through_an_outlet_from_inside_is_counted():
    # the same sphere rolling out of the outlet at phi' = 0 from inside: counted, no fault
    sc = still_machine([(0.78, 0.0, 0.06, 1.0, 0.0, 0.0, 0.01)], solver__gravity=9.81)
    sim = Simulator(sc)
    sim.advance(0.2)
    assert sim.counter.left == 1 and sim.in_machine == 0 and not sim.faults


def test_the_fault_check_catches_coincident_centres():
    sim = Simulator(
        still_machine([(0.5, 0.0, 0.1, 0.0, 0.0, 0.0, 0.01), (0.0, 0.0, 0.3, 0.0, 0.0, 0.0, 0.01)], solver__gravity=0.0)
    )
    s = sim.state
    s.pos[1], s.prev[1], s.lev[1] = s.pos[0], s.prev[0], s.lev[0]
    with pytest.raises(SimulationFault) as err:
        sim.advance(0.01)
    assert err.value.info["kind"] == "coincident" and "same centre as particle" in err.value.info["detail"]
    assert sim.t == 0.0 and sim.counter.lost == 0


@pytest.mark.parametrize(
    "changes, needles",
    [
        (
            {
                "geometry.radius_m": [0.1],
                "geometry.inlet_radius_m": 0.02,
                "feed.mode": "none",
                "mesh.half_width_mm": [11.0, 13.0, 15.0, 80.0],
            },
            ["element 3 = 80.0 mm", "deck would be solid"],
        ),
        ({"geometry.outlets_per_level": 8, "geometry.outlet_width_deg": 45.0}, ["cover the whole wall"]),
        ({"geometry.outlet_height_m": 0.25}, ["outlet_height_m = 0.25 must be < geometry.level_height_m"]),
        (
            {
                "particles.radii_mm": [10.0, 12.0, 14.0, 16.0, 99.0],
                "geometry.level_height_m": 0.19,
                "feed.nozzle_radius_mm": 100.0,
                "geometry.inlet_tube_height_m": 0.0,
            },
            ["does not fit a level"],
        ),
    ],
    ids=["holes-wider-than-deck", "outlets-cover-wall", "outlet-taller-than-level", "particle-taller-than-level"],
)
def test_geometry_that_cannot_work_is_refused(changes, needles):
    with pytest.raises(SceneError) as err:
        Scene.from_dict(changes)
    for n in needles:
        assert n in str(err.value), str(err.value)


def test_a_feed_that_misses_the_inlet_is_refused(tmp_path):
    line = assert_bad_input(
        _run(PAPER, "--set", "machine.eccentricity_m=0.3", "--duration", "0.01"), "would miss the inlet"
    )
    assert "geometry.inlet_radius_m" in line
    with pytest.raises(SceneError, match="must be > the largest particles.radii_mm"):
        Scene.from_dict({"feed.nozzle_radius_mm": 18.0})


# ----------------------------------------------------------------------------- tsm-twin keeps runs


def _twin_env():
    return dict(
        os.environ, ROS_DOMAIN_ID=str(DOMAIN_ID), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", PYTHONUNBUFFERED="1"
    )


def _twin(*args, timeout=HANG_GUARD_S * 3):
    return subprocess.run(
        [sys.executable, "-m", "tsm_monitor.twin", *args],
        cwd=ROOT,
        env=_twin_env(),
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def _earlier_run(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    for name in ("run.mcap", "run.rrd", "summary.json"):
        (out / name).write_text(f"earlier {name}")
    return out


def _intact(out):
    return sorted(p.name for p in out.iterdir()) == ["run.mcap", "run.rrd", "summary.json"] and all(
        (out / n).read_text() == f"earlier {n}" for n in ("run.mcap", "run.rrd", "summary.json")
    )


def _no_partial(tmp_path):
    return not [p for p in tmp_path.iterdir() if ".partial-" in p.name or ".old-" in p.name]


def test_twin_refuses_an_earlier_run_without_overwrite(tmp_path):
    out = _earlier_run(tmp_path)
    proc = _twin(TWO, "--duration", "0.1", "--out", str(out))
    line = assert_bad_input(proc, "--out", "holds an earlier run", "--overwrite")
    assert "run.mcap" in line and _intact(out) and _no_partial(tmp_path)


def test_twin_keeps_the_earlier_run_when_the_new_one_has_bad_input(tmp_path):
    out = _earlier_run(tmp_path)
    bad = _scene_file(tmp_path, _params("    machine:\n      speed_rpm: 80\n"))
    assert_bad_input(_twin(bad, "--out", str(out), "--overwrite"), "machine.speed_rpm", "write 80.0")
    assert _intact(out) and _no_partial(tmp_path)
    # a scene the sim node refuses (a sphere outside the vessel): exit 2, the earlier run intact
    outside = _scene_file(
        tmp_path,
        _params("    feed: {mode: none}\n    particles:\n      initial: [5.0, 0.0, 0.1, 0.0, 0.0, 0.0, 0.01]\n"),
        "out.yaml",
    )
    proc = _twin(outside, "--duration", "0.1", "--out", str(out), "--overwrite")
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "outside the vessel" in proc.stderr and "Traceback" not in proc.stderr + proc.stdout
    assert _intact(out) and _no_partial(tmp_path)


def test_twin_overwrite_replaces_the_earlier_run_once_finished(tmp_path):
    out = _earlier_run(tmp_path)
    proc = _twin(TWO, "--duration", "0.2", "--out", str(out), "--overwrite")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert sorted(p.name for p in out.iterdir()) == ["metadata.yaml", "run.mcap", "run.rrd", "summary.json"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["sim_time"] == pytest.approx(0.2, abs=1e-3)
    assert summary["monitor"]["files"]["mcap"] == str(out / "run.mcap")
    assert (out / "run.mcap").read_bytes()[:8] == b"\x89MCAP0\r\n"
    assert _no_partial(tmp_path)


def _alive(pid):
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux")
def test_sigkill_of_tsm_twin_leaves_no_sim_node(tmp_path):
    proc = subprocess.Popen(
        [sys.executable, "-m", "tsm_monitor.twin", TWO, "--duration", "600", "--out", str(tmp_path / "run")],
        cwd=ROOT,
        env=_twin_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        line = proc.stdout.readline()
        assert "starting the sim node (pid " in line, line
        sim_pid = int(line.split("(pid ")[1].split(")")[0])
        assert _alive(sim_pid)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        t_end = time.monotonic() + 10.0
        while _alive(sim_pid) and time.monotonic() < t_end:
            time.sleep(0.05)
        assert not _alive(sim_pid), f"the sim node (pid {sim_pid}) outlived its SIGKILLed parent"
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stdout.close()
