"""Tests of the parameter studies (the tsm_sim.study package) and the calibration (tsm_sim/calibrate.py).

Fast: the simulated points use a 340-particle batch scene for 0.4 s (about 0.4 s of wall time each), the
calibration's optimiser is tested on cheap analytic objectives, and the simulated calibration on two
targets, one seed and 0.3 s.
"""

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tsm_sim import calibrate, study
from tsm_sim.scene import Scene, SceneError

ROOT = Path(__file__).resolve().parents[1]
SMALL = """tsm_sim:
  ros__parameters:
    feed:
      mode: batch
    particles:
      counts: [120, 80, 60, 45, 35]
"""
# a particle beyond the wall of a 0.8 m vessel escapes at once (a SimulationFault); in 0.9 m it is inside
ESCAPE = """tsm_sim:
  ros__parameters:
    machine: {speed_rpm: 0.0, alpha_deg: 0.0, beta_deg: 0.0, eccentricity_m: 0.0}
    feed: {mode: none}
    particles:
      initial: [0.0, 0.805, 0.12, 0.0, 0.0, 0.0, 0.01, 0.0, 0.0, 0.3, 0.0, 0.0, 0.0, 0.01]
"""
SWEEP = ["--sweep", "machine.speed_rpm=30.0,150.0", "--seeds", "2", "--duration", "0.4", "--quiet"]
T_975_DF1 = 12.706204736174707  # Student t, two-sided 95 %, 1 degree of freedom (tables)


@pytest.fixture(autouse=True)
def one_numba_thread(monkeypatch):
    # Dask workers started by the tests inherit this; the process pool sets it itself
    monkeypatch.setenv("NUMBA_NUM_THREADS", "1")


@pytest.fixture(scope="module")
def small_scene(tmp_path_factory):
    path = tmp_path_factory.mktemp("scenes") / "small.yaml"
    path.write_text(SMALL)
    return str(path)


@pytest.fixture(scope="module")
def pool_study(small_scene, tmp_path_factory):
    """The small study on the local process pool: (output folder, results.json, stdout)."""
    out = tmp_path_factory.mktemp("pool")
    code, text = _main_out([small_scene, *SWEEP, "--workers", "2", "--out", str(out)])
    assert code == 0, text
    return out, json.loads((out / "results.json").read_text()), text


def _main_out(argv, entry=None):
    """Run a CLI main in-process; returns (exit code, stdout)."""
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        try:
            code = (entry or study.main)(argv)
        except SystemExit as exc:
            code = exc.code
    return code, buf.getvalue()


def _bad(capsys, argv, entry=None, *needles):
    """Exit code 2 and exactly one stderr line naming the problem, no traceback."""
    code, _ = _main_out(argv, entry)
    err = capsys.readouterr().err
    assert code == 2, err
    line = err.strip()
    assert line and "\n" not in line and "Traceback" not in err, err
    for n in needles:
        assert n in line, line
    return line


# ----------------------------------------------------------------------------- statistics


@pytest.mark.parametrize(
    "df,t", [(1, 12.7062), (2, 4.3027), (3, 3.1824), (4, 2.7764), (9, 2.2622), (30, 2.0423), (100, 1.9840)]
)
def test_t_quantile_matches_the_tables(df, t):
    assert study.t_quantile(0.95, df) == pytest.approx(t, abs=1e-4)


def test_mean_ci_against_a_hand_computation():
    # 40, 44, 48: mean 44, s = 4, half-width t_{0.975,2} * 4 / sqrt(3) = 4.302653 * 2.309401 = 9.936551
    r = study.mean_ci([40.0, 44.0, 48.0])
    assert r["n"] == 3 and r["mean"] == pytest.approx(44.0) and r["std"] == pytest.approx(4.0)
    assert r["ci95"] == pytest.approx(9.936551, abs=1e-5)
    assert study.mean_ci([5.0]) == dict(n=1, mean=5.0, std=None, ci95=None)
    assert study.mean_ci([])["mean"] is None


# ----------------------------------------------------------------------------- the grid


def test_grid_expansion_first_sweep_slowest():
    grid = study.expand_grid([("machine.speed_rpm", [30.0, 50.0]), ("machine.alpha_deg", [0.0, 1.0, 2.0])])
    assert len(grid) == 6
    assert grid[:3] == [{"machine.speed_rpm": 30.0, "machine.alpha_deg": a} for a in (0.0, 1.0, 2.0)]
    assert grid[3]["machine.speed_rpm"] == 50.0
    with pytest.raises(study.StudyError, match="given twice"):
        study.expand_grid([("machine.speed_rpm", [1.0]), ("machine.speed_rpm", [2.0])])


def test_parse_sweep_types_values_like_the_scene():
    assert study.parse_sweep("machine.speed_rpm=30.0, 50.0") == ("machine.speed_rpm", [30.0, 50.0])
    assert study.parse_sweep("geometry.radius_m=[0.8],[0.8, 0.7, 0.7, 0.6, 0.6]")[1][1] == [0.8, 0.7, 0.7, 0.6, 0.6]
    assert study.parse_sweep("contact.particle.stiffness=1e5,1.0e6")[1] == [1.0e5, 1.0e6]
    assert study.parse_sweep("mesh.model=reduced_hole,geometric")[1] == ["reduced_hole", "geometric"]
    with pytest.raises(SceneError, match="write 30.0"):
        study.parse_sweep("machine.speed_rpm=30,50.0")
    with pytest.raises(study.StudyError, match="--seeds"):
        study.parse_sweep("solver.seed=1,2")
    with pytest.raises(study.StudyError, match="twice"):
        study.parse_sweep("machine.speed_rpm=30.0,30.0")


def test_seeds_start_at_the_scenes_seed_and_keys_identify_points():
    assert study.seed_list(Scene(), 3) == [1, 2, 3]
    assert study.seed_list(Scene({"solver.seed": 7}), 2) == [7, 8]
    flat = Scene().as_flat_dict()
    k = study.point_key(flat, 1, 2.0)
    assert k == study.point_key(dict(flat), 1, 2.0) and len(k) == 16
    assert (
        len(
            {
                k,
                study.point_key(flat, 2, 2.0),
                study.point_key(flat, 1, 2.5),
                study.point_key({**flat, "machine.speed_rpm": 30.0}, 1, 2.0),
            }
        )
        == 4
    )


def test_every_preset_point_validates():
    # build_study builds a Simulator for every case (the time step, feed rate and inlet checks included)
    sizes = {}
    for name, preset in study.PRESETS.items():
        s = study.build_study(name, [], [], None, None)
        sizes[name] = len(s.cases)
        assert s.seeds == [1, 2, 3, 4, 5] and s.duration == 15.0
        for p in s.points():
            Scene(p.scene)  # every point's full scene is valid as stored
            for k, v in preset.fixed.items():
                assert p.scene[k] == v
    assert sizes == {"paper-fig11": 9, "paper-fig12": 7, "paper-fig13": 5, "paper-fig14": 4, "paper-fig16": 6}
    fig11 = study.build_study("paper-fig11", [], [], 2, 1.0)
    # the default scene at every speed: no preset fixes a stiffness (contact.auto_stiffness adapts it)
    assert all(
        p.scene["contact.particle.stiffness"] == 1.0e5 == p.scene["contact.wall.stiffness"]
        and p.scene["contact.auto_stiffness"]
        for p in fig11.points()
    )
    assert [c["machine.speed_rpm"] for c in fig11.cases] == [1.0, 30.0, 40.0, 50.0, 70.0, 100.0, 150.0, 200.0, 250.0]
    fig12 = study.build_study("paper-fig12", [], [], 1, 1.0)
    assert fig12.cases[-1] == {"feed.mode": "batch"}
    assert all(
        p.scene["geometry.inlet_radius_m"] == 0.4 for p in study.build_study("paper-fig16", [], [], 1, 1.0).points()
    )


# ----------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "args,needles",
    [
        (["--sweep", "machine.speed_rpm=30,50.0"], ["machine.speed_rpm", "integer", "30.0"]),
        (["--sweep", "machine.sped_rpm=30.0"], ["unknown key", "machine.speed_rpm"]),
        (["--sweep", "machine.speed_rpm=500.0"], ["machine.speed_rpm", "out of range"]),
        (["--sweep", "machine.speed_rpm"], ["--sweep", "KEY=V1,V2"]),
        (["--sweep", "machine.speed_rpm=30.0", "--set", "machine.speed_rpm=20.0"], ["both swept"]),
        (["--sweep", "machine.speed_rpm=30.0", "--sweep", "machine.speed_rpm=40.0"], ["given twice"]),
        (["--sweep", "machine.speed_rpm=30.0", "--seeds", "0"], ["--seeds"]),
        (["--sweep", "machine.speed_rpm=30.0", "--scheduler", "localhost:8786"], ["tcp://HOST:PORT"]),
        (["--sweep", "machine.speed_rpm=30.0", "--scheduler", "tcp://h:1", "--workers", "2"], ["--workers"]),
        ([], ["--sweep"]),
    ],
)
def test_bad_input_exits_2_with_one_line_before_any_run(capsys, small_scene, tmp_path, args, needles):
    _bad(capsys, [small_scene, *args, "--out", str(tmp_path / "o")], None, *needles)
    assert not (tmp_path / "o" / "points").exists()


def test_bad_grid_point_is_named(capsys, tmp_path):
    # the inlet check is the Simulator's: refused before anything runs, naming the grid point
    line = _bad(
        capsys,
        [
            str(ROOT / "config" / "paper_continuous.yaml"),
            "--sweep",
            "machine.eccentricity_m=0.0,0.3",
            "--out",
            str(tmp_path),
        ],
        None,
        "grid point machine.eccentricity_m=0.3",
        "geometry.inlet_radius_m",
    )
    assert "0.330" in line


def test_bad_preset_use_and_missing_file(capsys, tmp_path):
    _bad(capsys, ["paper-fig11", "--sweep", "machine.speed_rpm=1.0", "--out", str(tmp_path)], None, "preset")
    _bad(capsys, ["paper-fig99", "--out", str(tmp_path)], None, "not a preset", "paper-fig11")


def test_console_script_bad_input_has_no_traceback(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "tsm_sim.study",
            str(ROOT / "config" / "paper_continuous.yaml"),
            "--sweep",
            "machine.alpha_deg=1,2.0",
            "--out",
            str(tmp_path),
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.strip().count("\n") == 0 and "machine.alpha_deg" in proc.stderr


# ----------------------------------------------------------------------------- running a study


def test_results_json_and_csv_hold_the_points_and_their_statistics(pool_study):
    out, res, text = pool_study
    pts = res["points"]
    assert len(pts) == 4 and {(p["params"]["machine.speed_rpm"], p["seed"]) for p in pts} == {
        (30.0, 1),
        (30.0, 2),
        (150.0, 1),
        (150.0, 2),
    }
    for p in pts:
        assert {"params", "seed", "efficiency", "levels", "wall_time", "series"} <= set(p) and p["fault"] is None
        assert p["series"][-1]["t"] == pytest.approx(0.4, abs=1e-4) and len(p["series"][-1]["c_i"]) == 5
        assert p["series"][-1]["efficiency"] == pytest.approx(p["efficiency"])
    assert any(p["efficiency"] > 0 for p in pts)  # the scene is small, but particles do leave
    rows = list(csv.DictReader(open(out / "summary.csv")))
    assert [r["machine.speed_rpm"] for r in rows] == ["30.0", "150.0"]
    for r in rows:
        mine = [p for p in pts if p["params"]["machine.speed_rpm"] == float(r["machine.speed_rpm"])]
        for col, get in [("c", lambda p: p["efficiency"])] + [
            (f"c{k + 1}", lambda p, k=k: p["levels"][k]["efficiency"]) for k in range(5)
        ]:
            a, b = (get(p) for p in mine)
            assert float(r[f"{col}_mean"]) == pytest.approx((a + b) / 2)
            # two seeds: s = |a - b| / sqrt(2), half-width t * s / sqrt(2) = t |a - b| / 2
            assert float(r[f"{col}_ci95"]) == pytest.approx(T_975_DF1 * abs(a - b) / 2, abs=1e-9)
        assert r["n"] == "2" and r["faults"] == "0"
    assert (out / "c_vs_machine_speed_rpm.png").stat().st_size > 1000 and (out / "c_t.png").exists()
    assert "4 run, 0 resumed" in text


def test_resume_runs_only_the_missing_point(pool_study, small_scene):
    out, res, _ = pool_study
    files = sorted((out / "points").glob("*.json"))
    assert len(files) == 4
    gone = files[1]
    before = json.loads(gone.read_text())
    gone.unlink()
    stamps = {f: f.stat().st_mtime_ns for f in files if f != gone}
    code, text = _main_out([small_scene, *SWEEP, "--workers", "1", "--out", str(out)])
    assert code == 0 and "1 run, 3 resumed" in text
    assert {f: f.stat().st_mtime_ns for f in stamps} == stamps  # the finished points were not redone
    again = json.loads(gone.read_text())
    assert again["state_sha1"] == before["state_sha1"] and again["efficiency"] == before["efficiency"]


def test_dask_cluster_gives_the_process_pool_results(pool_study, small_scene, tmp_path):
    distributed = pytest.importorskip("dask.distributed")
    _, res, _ = pool_study
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None
    ) as cluster:
        code, text = _main_out([small_scene, *SWEEP, "--scheduler", cluster.scheduler_address, "--out", str(tmp_path)])
    assert code == 0, text
    dask_res = json.loads((tmp_path / "results.json").read_text())
    pool = {p["key"]: p for p in res["points"]}
    assert len(dask_res["points"]) == 4
    for p in dask_res["points"]:
        q = pool[p["key"]]
        assert p["efficiency"] == q["efficiency"] and p["state_sha1"] == q["state_sha1"]
        assert p["levels"] == q["levels"] and p["series"] == q["series"]
    assert len({p["worker"] for p in dask_res["points"]}) <= 2


def test_fault_is_recorded_reported_and_not_retried(capsys, tmp_path):
    scene = tmp_path / "escape.yaml"
    scene.write_text(ESCAPE)
    argv = [
        str(scene),
        "--sweep",
        "geometry.radius_m=[0.8],[0.9]",
        "--duration",
        "0.02",
        "--workers",
        "2",
        "--quiet",
        "--out",
        str(tmp_path / "o"),
    ]
    code, text = _main_out(argv)
    err = capsys.readouterr().err
    assert code == 3 and "fault at geometry.radius_m=[0.8], seed 1" in err and "[0.9]" not in err
    res = json.loads((tmp_path / "o" / "results.json").read_text())
    assert len(res["faults"]) == 1 and "numerical fault" in res["faults"][0]["fault"]
    assert [(r["n"], r["faults"]) for r in res["grid"]] == [(0, 1), (1, 0)]
    code, text = _main_out(argv)  # the faulted point is stored: the rerun runs nothing
    assert code == 3 and "0 run, 2 resumed" in text


# ----------------------------------------------------------------------------- calibration


def test_search_converges_inside_the_bounds():
    f = lambda v: dict(residual=(v["x"] - 0.37) ** 2)  # noqa: E731
    r = calibrate.fit(f, [("x", 0.0, 0.99)], {}, grid=5, iterations=14)
    ev = r["evaluations"]
    assert r["best"]["values"]["x"] == pytest.approx(0.37, abs=2e-3)
    assert r["best"]["residual"] == min(e["residual"] for e in ev)
    assert all(0.0 <= e["values"]["x"] <= 0.99 for e in ev) and len(ev) <= 5 + 14


def test_search_stops_at_the_bound_when_the_minimum_lies_outside():
    f = lambda v: dict(residual=(v["x"] - 1.5) ** 2)  # noqa: E731
    r = calibrate.fit(f, [("x", 0.0, 0.99)], {}, grid=4, iterations=6)
    assert r["best"]["values"]["x"] == 0.99
    assert all(0.0 <= e["values"]["x"] <= 0.99 for e in r["evaluations"])


def test_two_coordinates_by_coordinate_descent():
    f = lambda v: dict(residual=(v["b"] - 0.3) ** 2 + 2.0 * (v["friction"] - 0.7) ** 2)  # noqa: E731
    r = calibrate.fit(f, [("b", 0.0, 0.99), ("friction", 0.0, 2.0)], {"friction": 0.3}, grid=5, iterations=14, rounds=3)
    assert r["best"]["values"]["b"] == pytest.approx(0.3, abs=5e-3)
    assert r["best"]["values"]["friction"] == pytest.approx(0.7, abs=5e-3)
    assert calibrate.scene_changes({"friction": 0.5}) == {
        "contact.particle.friction": 0.5,
        "contact.wall.friction": 0.5,
    }


def test_the_default_targets_are_every_point_the_paper_states():
    pts = calibrate.parse_targets([], [])
    assert [c for _, c in pts] == [40.0, 78.0, 72.0, 58.0, 76.0, 57.5, 57.5]
    assert pts[4][0] == {"machine.alpha_deg": 0.0, "geometry.inlet_radius_m": 0.12}
    assert pts[6][0]["machine.eccentricity_m"] == 0.3
    over, c = calibrate.parse_point("machine.beta_deg=1.0,geometry.inlet_radius_m=0.12:71.5")
    assert over == {"machine.beta_deg": 1.0, "geometry.inlet_radius_m": 0.12} and c == 71.5
    # speeds and points together, speeds first (sorted)
    both = calibrate.parse_targets(["150.0=72.0", "1.0=40.0"], ["machine.alpha_deg=0.0:76.0"])
    assert [o for o, _ in both] == [
        {"machine.speed_rpm": 1.0},
        {"machine.speed_rpm": 150.0},
        {"machine.alpha_deg": 0.0},
    ]


def test_calibration_on_a_tiny_simulated_configuration(tmp_path):
    argv = [
        "--target",
        "50.0=78.0",
        "--target",
        "150.0=72.0",
        "--seeds",
        "1",
        "--duration",
        "0.3",
        "--grid",
        "3",
        "--iterations",
        "2",
        "--workers",
        "2",
        "--quiet",
        "--out",
        str(tmp_path),
    ]
    code, text = _main_out(argv, calibrate.main)
    assert code == 0, text
    res = json.loads((tmp_path / "calibration.json").read_text())
    ev = res["evaluations"]
    assert len(ev) == 5 and res["points"]["points"] == 10
    assert res["fitted"]["residual"] == min(e["residual"] for e in ev)
    assert all(0.0 <= e["values"]["mesh.clearance_ratio"] <= 0.999 for e in ev)
    assert [t["rpm"] for t in res["fitted"]["targets"]] == [50.0, 150.0]
    assert all(t["n"] == 1 and t["mean"] is not None for t in res["fitted"]["targets"])
    assert "fitted mesh.clearance_ratio" in text and (tmp_path / "calibration.png").exists()
    # the point store makes a rerun free
    code, text = _main_out(argv, calibrate.main)
    assert code == 0 and "0 run, 10 from" in text


@pytest.mark.parametrize(
    "args,needles",
    [
        (["--target", "50"], ["--target", "RPM=C"]),
        (["--target", "fast=70.0"], ["--target", "RPM=C"]),
        (["--target", "500.0=70.0"], ["machine.speed_rpm", "out of range"]),
        (["--target", "50.0=120.0"], ["0 .. 100"]),
        (["--target", "50.0=70.0", "--target", "50.0=60.0"], ["twice"]),
        (["--param", "geometry.levels"], ["double"]),
        (["--param", "mesh.clearence_ratio"], ["unknown key", "mesh.clearance_ratio"]),
        (["--bounds", "0.5,1.5"], ["bounds", "0.99"]),
        (["--set", "mesh.clearance_ratio=0.5"], ["set by the calibration"]),
        (["--point", "machine.alpha_deg=0.0"], ["--point", "KEY=V"]),
        (["--point", "machine.alpha_deg=0.0:140.0"], ["0 .. 100"]),
        (["--point", "machine.alfa_deg=0.0:70.0"], ["unknown key", "machine.alpha_deg"]),
        (["--point", "machine.alpha_deg=0.0:70.0", "--point", "machine.alpha_deg=0.0:60.0"], ["twice"]),
        (
            [
                "--param",
                "mesh.clearance_ratio",
                "--param",
                "contact.wall.friction",
                "--param",
                "feed.drop_height_m",
                "--param",
                "machine.plate_u_m",
            ],
            ["at most 3"],
        ),
        (["--param", "machine.eccentricity_m"], ["a target point sets it"]),
        (["--param", "mesh.clearance_ratio", "--bounds", "0.1,0.9", "--bounds", "0.1,0.9"], ["--bounds", "2 times"]),
    ],
)
def test_calibrate_bad_input_exits_2(capsys, tmp_path, args, needles):
    _bad(capsys, [*args, "--out", str(tmp_path)], calibrate.main, *needles)
    assert not (tmp_path / "points").exists()
