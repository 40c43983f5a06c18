"""bench.paper_comparison: the preset tables set the measured c beside the paper's stated values."""
import json

from bench import paper_comparison as pc


def _ci(mean, half):
    return dict(n=3, mean=mean, std=1.0, ci95=half)


def test_tables_put_the_paper_values_beside_the_measured_ones(tmp_path, capsys):
    grid = [dict(case=i, label=f"machine.speed_rpm={v}", params={"machine.speed_rpm": v}, n=3, faults=0,
                 c=_ci(c, 2.0), c_i=[_ci(c, 1.0)] * 5, sorted_level1=_ci(7.0, 1.0))
            for i, (v, c) in enumerate([(1.0, 30.0), (30.0, 45.0), (50.0, 60.0)])]
    res = dict(study=dict(name="paper-fig11", title="speed", duration=15.0), grid=grid, wall_time=120.0,
               points=[dict(seed=s) for s in (1, 2, 3) for _ in grid])
    d = tmp_path / "studies" / "paper-fig11"
    d.mkdir(parents=True)
    (d / "results.json").write_text(json.dumps(res))
    (d / "c_t.png").write_bytes(b"png")
    out = tmp_path / "out"
    doc = tmp_path / "report.md"
    doc.write_text(f"intro\n{pc.BEGIN}\nold\n{pc.END}\noutro\n")
    assert pc.main(["--studies", str(tmp_path / "studies"), "--out", str(out),
                    "--json", str(tmp_path / "pc.json"), "--doc", str(doc)]) == 0
    text = (out / "tables.md").read_text()
    assert "| machine.speed_rpm=1.0 | 3 | 30.0 +- 2.0 | 40 |" in text       # the paper's 40 % at 1 rpm
    assert "| machine.speed_rpm=30.0 | 3 | 45.0 +- 2.0 | - |" in text      # no stated value at 30 rpm
    assert "| machine.speed_rpm=50.0 | 3 | 60.0 +- 2.0 | 78 |" in text
    assert "Not run yet: paper-fig12, paper-fig13, paper-fig14, paper-fig16." in text
    assert (out / "paper-fig11_c_t.png").read_bytes() == b"png" and (out / "paper-fig11_vs_paper.png").exists()
    report = doc.read_text()
    assert report.startswith("intro\n") and report.endswith(f"{pc.END}\noutro\n") and "old" not in report
    assert "| machine.speed_rpm=50.0 | 3 | 60.0 +- 2.0 | 78 |" in report
    assert "](out/paper-fig11_vs_paper.png)" in report          # image links relative to the report
    data = json.loads((tmp_path / "pc.json").read_text())
    assert [r["paper_c"] for r in data["presets"]["paper-fig11"]["rows"]] == [40.0, None, 78.0]
    capsys.readouterr()
