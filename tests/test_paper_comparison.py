"""bench.paper_comparison: the variants' c on both readings beside the paper's stated values, and scored."""

import json

import pytest

from bench import paper_comparison as pc


def _ci(mean, half):
    return dict(n=3, mean=mean, std=1.0, ci95=half)


def _results(values):
    grid = [
        dict(
            case=i,
            label=f"machine.speed_rpm={v}",
            params={"machine.speed_rpm": v},
            n=3,
            faults=0,
            c=_ci(c + 10.0, 1.0),
            c_outlets=_ci(c, 2.0),
            c_levels=_ci(c + 10.0, 1.0),
            c_i=[_ci(c, 1.0)] * 5,
            sorted_level1=_ci(7.0, 1.0),
            sorted_level1_levels=_ci(70.0, 5.0),
        )
        for i, (v, c) in enumerate(values)
    ]
    return dict(
        study=dict(name="paper-fig11", title="paper-fig11 (Figs. 11-12): speed", duration=15.0),
        grid=grid,
        wall_time=120.0,
        points=[dict(seed=s) for s in (1, 2, 3) for _ in grid],
    )


def test_tables_put_the_variants_beside_the_paper_values(tmp_path, capsys):
    for variant, values in (
        ("tumbling", [(1.0, 30.0), (30.0, 45.0), (50.0, 60.0)]),
        ("spinning", [(1.0, 50.0), (30.0, 40.0), (50.0, 30.0)]),
    ):
        d = tmp_path / "studies" / variant / "paper-fig11"
        d.mkdir(parents=True)
        (d / "results.json").write_text(json.dumps(_results(values)))
    out = tmp_path / "out"
    doc = tmp_path / "report.md"
    doc.write_text(f"intro\n{pc.BEGIN}\nold\n{pc.END}\noutro\n")
    assert (
        pc.main(
            [
                "--studies",
                str(tmp_path / "studies"),
                "--out",
                str(out),
                "--json",
                str(tmp_path / "pc.json"),
                "--doc",
                str(doc),
            ]
        )
        == 0
    )
    text = (out / "tables.md").read_text()
    # case, paper, tumbling outlets / levels, spinning outlets / levels, then the sorted counts
    assert "| machine.speed_rpm=1.0 | 40 | 30.0 +- 2.0 | 40.0 +- 1.0 | 50.0 +- 2.0 | 60.0 +- 1.0 |" in text
    assert "| machine.speed_rpm=30.0 | - | 45.0 +- 2.0 |" in text  # no stated value at 30 rpm
    assert "7.0 +- 1.0 / 70.0 +- 5.0" in text
    assert "Not run yet: paper-fig12, paper-fig13, paper-fig14, paper-fig16." in text
    assert (out / "paper-fig11_vs_paper.png").exists()
    report = doc.read_text()
    assert report.startswith("intro\n") and report.endswith(f"{pc.END}\noutro\n") and "old" not in report
    assert "](out/paper-fig11_vs_paper.png)" in report  # image links relative to the report
    data = json.loads((tmp_path / "pc.json").read_text())
    assert [r["paper_c"] for r in data["presets"]["paper-fig11"]["rows"]] == [40.0, None, 78.0]
    # scores: residuals against 40 at 1 rpm and 78 at 50 rpm
    s = data["scores"]
    assert s["tumbling"]["outlets"]["rms"] == pytest.approx(((30 - 40) ** 2 / 2 + (60 - 78) ** 2 / 2) ** 0.5)
    assert s["spinning"]["levels"]["rms"] == pytest.approx(((60 - 40) ** 2 / 2 + (40 - 78) ** 2 / 2) ** 0.5)
    assert s["tumbling"]["outlets"]["optima"]["paper-fig11"] == dict(
        at=50.0, c=60.0, paper_range=[30.0, 70.0], inside=True
    )
    assert s["spinning"]["outlets"]["optima"]["paper-fig11"]["at"] == 1.0
    assert "| tumbling | outlets |" in text
    capsys.readouterr()
