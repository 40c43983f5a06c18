"""The paper-scene benchmark's side-by-side set-up: with --fresh both sides run in child processes, in
alternating order, and the same code on both sides simulates the same thing (the timings themselves are
benchmarks, never tests)."""

import json
from pathlib import Path

from bench import paper_scene

ROOT = Path(__file__).resolve().parents[1]


def test_fresh_rounds_alternate_and_the_same_code_gives_the_same_run(tmp_path):
    out = tmp_path / "paper_scene.json"
    paper_scene.main(["--duration", "0.05", "--baseline", str(ROOT), "--fresh", "--rounds", "2", "--json", str(out)])
    d = json.loads(out.read_text())
    order = [r["engine"] for r in d["rows"]]
    assert order == ["this", "baseline", "baseline", "this"]  # the second round runs the baseline first
    assert all(r["fresh"] for r in d["rows"])
    first = d["rows"][0]
    for r in d["rows"][1:]:  # one code, one scene: the same steps, particle steps, feed and efficiency
        assert (r["steps"], r["particle_steps"], r["fed"], r["efficiency"]) == (
            first["steps"],
            first["particle_steps"],
            first["fed"],
            first["efficiency"],
        )
    assert first["fed"] > 0 and first["steps"] > 0
    # the engine's share of each run's wall time is reported, and is a share
    assert all(0 < r["kernel_time"] <= r["wall_time"] for r in d["rows"])
    assert 0 <= d["median_outside_engine_s"] and 0 <= d["baseline_median_outside_engine_s"]
    assert d["machine"]["cpu"]
    assert (tmp_path / "paper_scene.png").exists()


def test_the_baseline_runs_with_the_team_setting_it_is_compared_at(tmp_path):
    """--baseline-team auto: the baseline runs its default, our default runs beside it (each in a child
    process), and the ratio compares those two; the same code on both sides simulates the same thing."""
    out = tmp_path / "paper_scene.json"
    argv = ["--duration", "0.05", "--baseline", str(ROOT), "--baseline-team", "auto", "--fresh", "--json", str(out)]
    paper_scene.main(argv)
    d = json.loads(out.read_text())
    assert [(r["engine"], r["team"]) for r in d["rows"]] == [("this", 1), ("this", "auto"), ("baseline", "auto")]
    assert d["baseline_team"] == "auto"
    assert d["median_wall_s"] == d["rows"][1]["wall_time"]  # ours at the baseline's setting
    assert d["rows"][1]["particle_steps"] == d["rows"][2]["particle_steps"] == d["rows"][0]["particle_steps"]
