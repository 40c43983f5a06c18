"""Tables of the paper-preset studies beside the paper's numbers (issue 7), for docs/paper_comparison.md.

    python -m bench.paper_comparison [--studies DIR] [--out docs/paper] [--json PATH]

Reads ``DIR/<preset>/results.json`` written by ``tsm-study <preset>`` (default DIR: ``studies``), prints
one markdown table per preset (each grid point's c with its 95 % CI over the seeds, c_1..c_M, the sorted
count of level 1, and the paper's value where the paper states one), writes them to ``OUT/tables.md``,
copies each study's PNG plots to ``OUT/<preset>_*.png`` and writes the numbers as JSON (default
``bench/results/paper_comparison.json``). Presets that have not been run are listed as missing.

The paper's values are the ones its text states (Alkhaldi & Eberhard 2007, section 5; model.md section
8); the figures' curves are not digitised, so points without a stated value show "-".
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# (preset, swept key, {value: paper's c [%]}, paper's statement)
PAPER = {
    "paper-fig11": ("machine.speed_rpm", {1.0: 40.0, 50.0: 78.0, 150.0: 72.0, 250.0: 58.0},
                    "c = 40 % at 1 rpm (mesh blocks), about 78 % at 50 rpm (the best), 72 % at 150, 58 % at 250 "
                    "rpm; steady state in 10-20 s"),
    "paper-fig12": ("feed.nozzle_radius_mm", {},
                    "very low feed rates (30 mm) give low c, larger nozzles raise it; batch sieving beats "
                    "continuous while the mesh does not block (Fig. 14b's axis spans 58-76 %)"),
    "paper-fig13": ("machine.alpha_deg", {1.0: 78.2},
                    "at beta = 0.65 deg, alpha = 1 deg is the optimum with c = 78.2 % (Fig. 15d's axis "
                    "spans 73-79 %)"),
    "paper-fig14": ("machine.beta_deg", {0.65: 76.0},
                    "at alpha = 0, c rises with beta to 76 % at beta = 0.65 deg (Fig. 15b's axis spans "
                    "71-77 %)"),
    "paper-fig16": ("machine.eccentricity_m", {0.0: 57.5, 0.3: 57.5},
                    "0 and 300 mm are bad (about 55-60 %), about 40 mm gives about 80 %; at 300 mm about 200 "
                    "particles are sorted at the lowest level against about 500 at small eccentricities"),
}


def _fmt(ci):
    if ci["mean"] is None:
        return "-"
    half = ci.get("ci95")
    return f"{ci['mean']:.1f}" + ("" if half is None or half != half else f" +- {half:.1f}")


def _value_of(params, key):
    return params.get(key)


def table(preset, res):
    """Markdown lines and the JSON rows of one preset's results."""
    key, paper, statement = PAPER[preset]
    grid = res["grid"]
    m = max(len(r["c_i"]) for r in grid)
    head = ["case", "seeds", "c [%] (95 % CI)", "paper c [%]"] + [f"c_{k + 1}" for k in range(m)] + ["sorted, level 1"]
    lines = [f"### {preset}: {res['study'].get('title', '')}".rstrip(), "", f"Paper: {statement}.", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    rows = []
    for r in grid:
        v = _value_of(r["params"], key)
        pc = paper.get(float(v)) if isinstance(v, (int, float)) and not isinstance(v, bool) else None
        cells = [r["label"], str(r["n"]) + (f" ({r['faults']} faulted)" if r["faults"] else ""), _fmt(r["c"]),
                 "-" if pc is None else f"{pc:g}"] + [_fmt(c) for c in r["c_i"]] + [_fmt(r["sorted_level1"])]
        lines.append("| " + " | ".join(cells) + " |")
        rows.append(dict(label=r["label"], params=r["params"], n=r["n"], faults=r["faults"], c=r["c"],
                         c_i=r["c_i"], sorted_level1=r["sorted_level1"], paper_c=pc))
    wall = res.get("wall_time")
    seeds = sorted({p["seed"] for p in res["points"]})
    dur = res["study"].get("duration")
    lines += ["", f"{len(res['points'])} runs ({len(seeds)} seeds, {dur} s simulated each)"
              + (f", {wall / 60:.1f} min for the study" if wall else "") + ".", ""]
    return lines, rows


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m bench.paper_comparison", description=__doc__.splitlines()[0])
    p.add_argument("--studies", default=str(ROOT / "studies"), help="folder with <preset>/results.json")
    p.add_argument("--out", default=str(ROOT / "docs" / "paper"), help="folder for tables.md and the plots")
    p.add_argument("--json", default=str(ROOT / "bench" / "results" / "paper_comparison.json"))
    a = p.parse_args(argv)
    studies, out = Path(a.studies), Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    lines, data, missing = [], {}, []
    for preset in PAPER:
        f = studies / preset / "results.json"
        if not f.exists():
            missing.append(preset)
            continue
        res = json.loads(f.read_text())
        tl, rows = table(preset, res)
        lines += tl
        data[preset] = dict(rows=rows, study=res["study"], wall_time=res.get("wall_time"))
        for png in sorted((studies / preset).glob("*.png")):
            shutil.copy(png, out / f"{preset}_{png.name}")
    if missing:
        lines += [f"Not run yet: {', '.join(missing)}.", ""]
    text = "\n".join(lines)
    (out / "tables.md").write_text(text)
    Path(a.json).parent.mkdir(parents=True, exist_ok=True)
    Path(a.json).write_text(json.dumps(dict(presets=data, missing=missing), indent=1))
    print(text)
    print(f"wrote {out / 'tables.md'}, {a.json} and the plots in {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
