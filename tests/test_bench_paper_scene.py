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
