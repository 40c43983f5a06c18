"""Tests of the headless command line ``tsm-sim run`` (tsm_sim/cli.py), run in a subprocess.

Bad input exits with code 2 and one clear line on stderr, no traceback; a smoke run writes the JSON
summary and the npz states.
"""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
TWO = str(ROOT / "config" / "two_spheres.yaml")
PAPER = str(ROOT / "config" / "paper_continuous.yaml")
BATCH = str(ROOT / "config" / "paper_batch.yaml")


def run_cli(*args, cwd=ROOT, timeout=300):
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    # these runs have a few particles: numba's thread barriers per step would dominate, and on a busy
    # machine they stall for a time slice each (a 0.2 s run then takes a minute instead of a second)
    env.setdefault("NUMBA_NUM_THREADS", "1")
    return subprocess.run(
        [sys.executable, "-m", "tsm_sim.cli", "run", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def assert_bad_input(proc, *needles):
    """Exit code 2, exactly one line on stderr naming the problem, no traceback."""
    err = proc.stderr
    assert proc.returncode == 2, f"rc {proc.returncode}, stderr:\n{err}"
    assert "Traceback" not in err and "Traceback" not in proc.stdout
    line = err.rstrip("\n")
    assert line, "stderr is empty"
    assert "\n" not in line, f"more than one line on stderr:\n{err}"
    assert "error" in line
    for n in needles:
        assert n in line, f"{n!r} not in {line!r}"
    return line


# ----------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "args,needles",
    [
        # unknown key
        (["--set", "machine.sped_rpm=80.0"], ["machine.sped_rpm", "unknown key", "machine.speed_rpm"]),
        (["--set", "nosuchgroup.x=1.0"], ["nosuchgroup.x", "unknown key"]),
        # wrong type: ROS 2 doubles refuse integers
        (["--set", "machine.speed_rpm=80"], ["machine.speed_rpm", "integer", "double", "80.0"]),
        (["--set", "geometry.levels=5.0"], ["geometry.levels", "integer"]),
        (["--set", "contact.limit_force=1"], ["contact.limit_force", "bool"]),
        # out of range
        (["--set", "machine.speed_rpm=500.0"], ["machine.speed_rpm", "out of range", "300"]),
        (["--set", "contact.particle.restitution=1.5"], ["contact.particle.restitution", "out of range"]),
        # NaN / infinity
        (["--set", "machine.speed_rpm=.nan"], ["machine.speed_rpm", "NaN"]),
        (["--set", "machine.alpha_deg=.inf"], ["machine.alpha_deg", "infinity"]),
        # --set syntax
        (["--set", "machine.speed_rpm"], ["machine.speed_rpm", "'='"]),
        (["--set", "=5.0"], ["no key"]),
        (["--set", "machine.speed_rpm="], ["machine.speed_rpm", "no value"]),
        (["--set", "machine.speed_rpm=[1.0"], ["machine.speed_rpm", "YAML"]),
        # bad string choice
        (["--set", "mesh.model=exact"], ["mesh.model", "reduced_hole", "geometric"]),
    ],
)
def test_bad_set_values(args, needles):
    assert_bad_input(run_cli(TWO, "--duration", "0.01", *args), *needles)


@pytest.mark.parametrize("value,needle", [("-1", "-1"), ("abc", "abc"), ("nan", "nan"), ("inf", "inf")])
def test_bad_duration(value, needle):
    assert_bad_input(run_cli(TWO, "--duration", value), "--duration", needle)


@pytest.mark.parametrize(
    "args,needles",
    [
        (["--seed", "-3"], ["--seed", "-3"]),
        (["--seed", "1.5"], ["--seed", "1.5"]),
        (["--state-every", "0", "--states", "x.npz"], ["--state-every", "0"]),
    ],
)
def test_bad_options(args, needles, tmp_path):
    assert_bad_input(run_cli(TWO, "--duration", "0.01", *args, cwd=tmp_path), *needles)


def test_too_large_dt():
    line = assert_bad_input(run_cli(TWO, "--duration", "0.01", "--set", "solver.dt=0.001"), "solver.dt", "too large")
    assert "t_c" in line


def test_batch_does_not_fit():
    line = assert_bad_input(
        run_cli(BATCH, "--duration", "0.01", "--quiet", "--set", "geometry.radius_m=[0.2]"), "feed.mode = batch"
    )
    assert "3483" in line


def test_missing_file(tmp_path):
    missing = tmp_path / "nope.yaml"
    assert_bad_input(run_cli(str(missing), "--duration", "0.01"), "nope.yaml", "does not exist")


def test_directory_as_scene(tmp_path):
    assert_bad_input(run_cli(str(tmp_path), "--duration", "0.01"), str(tmp_path))


def test_yaml_syntax_error(tmp_path):
    bad = tmp_path / "broken.yaml"
    bad.write_text("tsm_sim:\n  ros__parameters:\n    machine: {speed_rpm: 50.0\n    feed:\n      mode: none\n")
    line = assert_bad_input(run_cli(str(bad), "--duration", "0.01"), "broken.yaml", "YAML syntax error")
    # file:line:column
    assert f"{bad}:" in line
    rest = line.split(f"{bad}:", 1)[1]
    assert rest.split(":")[0].isdigit() and rest.split(":")[1].isdigit()


@pytest.mark.parametrize(
    "text,needles",
    [
        ("tsm_sim:\n  ros__parameters:\n    machine:\n      speed_rpm: 80\n", ["machine.speed_rpm", "80.0"]),
        ("tsm_sim:\n  ros__parameters:\n    machine:\n      sped_rpm: 80.0\n", ["machine.sped_rpm"]),
        ("other_node:\n  ros__parameters: {}\n", ["tsm_sim"]),
        ("", ["empty"]),
        (
            "tsm_sim:\n  ros__parameters:\n    machine:\n      speed_rpm: 50.0\n      speed_rpm: 60.0\n",
            ["duplicate", "speed_rpm"],
        ),
    ],
)
def test_bad_scene_file_content(tmp_path, text, needles):
    f = tmp_path / "scene.yaml"
    f.write_text(text)
    line = assert_bad_input(run_cli(str(f), "--duration", "0.01"), *needles)
    assert "scene.yaml" in line


def test_no_scene_argument():
    proc = run_cli()
    assert_bad_input(proc, "scene")


@pytest.mark.parametrize("opt", ["--json", "--states"])
def test_unwritable_output_path(tmp_path, opt):
    target = str(tmp_path / "no_such_dir" / ("x.json" if opt == "--json" else "x.npz"))
    assert_bad_input(run_cli(TWO, "--duration", "0.01", "--quiet", opt, target), "no_such_dir")


# ----------------------------------------------------------------------------- smoke runs


@pytest.fixture(scope="module")
def two_spheres_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("two")
    proc = run_cli(TWO, "--duration", "0.2", "--json", "out.json", "--states", "st.npz", "--state-every", "0.05", cwd=d)
    return proc, d


def test_smoke_exit_and_table(two_spheres_run):
    proc, _ = two_spheres_run
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    out = proc.stdout
    assert "two_spheres.yaml" in out
    header = next(line for line in out.splitlines() if "sorted" in line)
    for col in ("level", "sorted", "gangue", "c_i"):
        assert col in header
    assert "efficiency c =" in out
    assert "fed 2 = in machine 2 + left 0 + lost 0" in out
    # one row per level, top level first
    rows = [line.split() for line in out.splitlines() if line.split() and line.split()[0].isdigit()]
    assert [int(r[0]) for r in rows[:5]] == [5, 4, 3, 2, 1]


def test_smoke_json(two_spheres_run):
    proc, d = two_spheres_run
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((d / "out.json").read_text())
    for key in (
        "efficiency",
        "levels",
        "fed",
        "in_machine",
        "left",
        "lost",
        "sim_time",
        "wall_time",
        "steps",
        "particle_steps",
        "parameters",
    ):
        assert key in summary, key
    levels = summary["levels"]
    assert len(levels) == 5
    for k, lv in enumerate(levels):
        for key in ("level", "sorted", "gangue", "efficiency"):
            assert key in lv
        assert lv["level"] == k + 1
    assert summary["fed"] == summary["in_machine"] + summary["left"] + summary["lost"]
    assert summary["fed"] == 2 and summary["lost"] == 0
    assert summary["sim_time"] == pytest.approx(0.2, abs=1e-3)
    assert summary["steps"] > 0
    assert summary["particle_steps"] == 2 * summary["steps"]  # two particles all along
    assert summary["efficiency"] == 20.0  # nothing left: c_1 = 100 % alone (Eq. 24)
    assert summary["motion"] == "tumbling" and summary["counting"] == "levels"
    assert summary["wall_time"] >= 0
    params = summary["parameters"]
    assert params["machine.speed_rpm"] == 0.0 and params["feed.mode"] == "none"
    assert summary["dt"] * summary["steps"] == pytest.approx(summary["sim_time"], rel=1e-6)


def test_smoke_states(two_spheres_run):
    proc, d = two_spheres_run
    assert proc.returncode == 0, proc.stderr
    z = np.load(d / "st.npz")
    T, N = 5, 2
    assert z["t"].shape == (T,)
    for key in ("position", "velocity", "angular_velocity"):
        assert z[key].shape == (T, N, 3), key
    assert z["radius"].shape == (N,)
    assert z["alive"].shape == (T, N)
    assert z["alive"].all()
    np.testing.assert_allclose(z["t"], [0.0, 0.05, 0.1, 0.15, 0.2], atol=1e-3)
    assert np.all(np.diff(z["t"]) > 0)
    np.testing.assert_allclose(z["radius"], [0.01, 0.01])
    # the scene's initial state
    np.testing.assert_allclose(z["position"][0], [[-0.05, 0.0, 0.06], [0.05, 0.0, 0.06]], atol=1e-12)
    np.testing.assert_allclose(z["velocity"][0], [[0.5, 0.0, 0.0], [0.0, 0.0, 0.0]], atol=1e-12)
    # before they meet (~0.16 s) sphere 0 rolls towards sphere 1, which rests on the floor
    assert 0.0 < z["position"][2, 0, 0] + 0.05 < 0.06
    np.testing.assert_allclose(z["position"][2, 1], [0.05, 0.0, 0.06], atol=5e-4)
    assert np.all(np.isfinite(z["position"]))


def test_smoke_paper_quiet(tmp_path):
    proc = run_cli(PAPER, "--duration", "0.2", "--quiet", "--json", "x.json", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == ""  # --quiet: no table
    assert "Traceback" not in proc.stderr
    s = json.loads((tmp_path / "x.json").read_text())
    due = math.floor(147 * 0.2)
    assert due == 29
    # the feed may trail its schedule by a few delayed insertions, never run ahead of it
    assert due - 5 <= s["fed"] <= due, (s["fed"], s["delayed"])
    if s["fed"] < due:
        assert s["delayed"] > 0
    assert s["fed"] == s["in_machine"] + s["left"] + s["lost"]
    assert s["lost"] == 0
    assert s["sim_time"] == pytest.approx(0.2, abs=1e-3)
    assert s["parameters"]["feed.rate"] == 147.0


def test_seed_option_overrides_solver_seed(tmp_path):
    a = run_cli(PAPER, "--duration", "0.05", "--quiet", "--json", "a.json", "--seed", "5", cwd=tmp_path)
    b = run_cli(PAPER, "--duration", "0.05", "--quiet", "--json", "b.json", "--set", "solver.seed=5", cwd=tmp_path)
    assert a.returncode == 0 and b.returncode == 0, a.stderr + b.stderr
    ja = json.loads((tmp_path / "a.json").read_text())
    jb = json.loads((tmp_path / "b.json").read_text())
    assert ja["seed"] == jb["seed"] == 5
    # same seed, same run; 7 due at 0.05 s, a few may wait (delayed insertions)
    assert ja["fed"] == jb["fed"] and ja["delayed"] == jb["delayed"]
    assert ja["in_machine"] == jb["in_machine"] and ja["steps"] == jb["steps"]
    assert 7 - 5 <= ja["fed"] <= math.floor(147 * 0.05) == 7


def test_plot_written(tmp_path):
    png = tmp_path / "c.png"
    proc = run_cli(TWO, "--duration", "0.05", "--quiet", "--plot", str(png))
    assert proc.returncode == 0, proc.stderr
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_numerical_fault_exits_3_and_keeps_the_last_good_state(tmp_path):
    # a sphere placed beyond the wall escapes at once: exit 3, one clear line, the state written
    proc = run_cli(
        TWO,
        "--set",
        "particles.initial=[0.0, 0.805, 0.12, 0.0, 0.0, 0.0, 0.01]",
        "--duration",
        "0.1",
        "--json",
        "out.json",
        "--fault-state",
        "last.npz",
        cwd=tmp_path,
    )
    assert proc.returncode == 3, proc.stderr
    assert "Traceback" not in proc.stderr
    line = [ln for ln in proc.stderr.splitlines() if "numerical fault" in ln]
    assert len(line) == 1 and "particle 0" in line[0] and "contact.wall.stiffness" in line[0]
    assert "last.npz" in line[0]
    st = np.load(tmp_path / "last.npz")
    assert st["pid"].tolist() == [0] and st["position"].shape == (1, 3) and float(st["t"]) == 0.0
    summary = json.loads((tmp_path / "out.json").read_text())
    assert summary["lost"] == 0 and summary["fed"] == summary["in_machine"] == 1
    assert summary["faults"][0]["kind"] == "escape"
