"""The paper's studies as presets (Alkhaldi & Eberhard 2007 Figs. 11-16; docs/model.md section 9), and
:func:`build_study`, which resolves a preset or a scene file with its sweeps into a validated Study."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from ..scene import Scene
from .grid import Study, StudyError, expand_grid, parse_overrides, parse_sweep, seed_list, validate_cases


@dataclass(frozen=True)
class Preset:
    """A study of the paper (docs/model.md section 9): fixed overrides, sweeps, extra cases, defaults."""

    name: str
    figure: str
    title: str
    fixed: dict
    sweeps: tuple
    extra_cases: tuple = ()
    notes: tuple = ()
    seeds: int = 5
    duration: float = 15.0


PRESETS: dict[str, Preset] = {
    p.name: p
    for p in (
        Preset(
            "paper-fig11",
            "Figs. 11-12",
            "efficiency against machine speed (continuous, 147/s)",
            {},
            (("machine.speed_rpm", [1.0, 30.0, 40.0, 50.0, 70.0, 100.0, 150.0, 200.0, 250.0]),),
            notes=(
                "the default scene at every speed: contact.auto_stiffness raises the stiffness where a "
                "speed's fastest impacts need it (tsm_sim.operating), and the step follows it",
                "paper: c = 40 % at 1 rpm, about 78 % at 50, 72 % at 150, 58 % at 250 rpm",
            ),
        ),
        Preset(
            "paper-fig12",
            "Figs. 13-14",
            "efficiency against feed nozzle radius, continuous and batch",
            {"feed.rate_from_nozzle": True, "geometry.inlet_radius_m": 0.3},
            (("feed.nozzle_radius_mm", [30.0, 35.0, 45.0, 60.0, 100.0, 200.0]),),
            extra_cases=({"feed.mode": "batch"},),
            notes=(
                "feed rate from the nozzle radius (Beverloo, 147/s at 30 mm)",
                "geometry.inlet_radius_m is 0.3 m for every point (the batch case too): the 200 mm "
                "nozzle's stream needs an inlet of at least 0.243 m at the default eccentricity",
                "the batch case (feed.mode batch, the whole package at t = 0) is drawn as a "
                "horizontal line; paper: batch beats continuous while the mesh does not block",
            ),
        ),
        Preset(
            "paper-fig13",
            "Fig. 15c-d",
            "efficiency against alpha at beta = 0.65 deg",
            {"machine.beta_deg": 0.65},
            (("machine.alpha_deg", [0.0, 0.5, 1.0, 1.25, 2.0]),),
            notes=("paper: alpha = 1 deg, beta = 0.65 deg is the optimum at c = 78.2 %",),
        ),
        Preset(
            "paper-fig14",
            "Fig. 15a-b",
            "efficiency against beta at alpha = 0",
            {"machine.alpha_deg": 0.0, "geometry.inlet_radius_m": 0.12},
            (("machine.beta_deg", [0.0, 0.65, 1.0, 2.0]),),
            notes=(
                "geometry.inlet_radius_m is 0.12 m for every point: at beta = 2 deg the inlet moves "
                "0.054 m off the fixed nozzle's axis and the feed stream needs 0.102 m",
                "paper: at alpha = 0, c rises with beta to 76 % at beta = 0.65 deg",
            ),
        ),
        Preset(
            "paper-fig16",
            "Fig. 16",
            "efficiency against shaft eccentricity",
            {"geometry.inlet_radius_m": 0.4},
            (("machine.eccentricity_m", [0.0, 0.03, 0.05, 0.1, 0.15, 0.3]),),
            notes=(
                "geometry.inlet_radius_m is 0.4 m for every point: at 0.3 m eccentricity the inlet "
                "moves 0.28 m off the fixed nozzle's axis (README, stability)",
                "beta is the model's 0.65 deg as in docs/model.md section 9; the paper's Fig. 16 caption "
                "says beta = 1 deg (add --set machine.beta_deg=1.0 for that)",
                "paper: 0 and 300 mm give about 55-60 %, about 40 mm about 80 %; see sorted_level1 "
                "in summary.csv for Fig. 16a",
            ),
        ),
    )
}


def _grid_of(target: str, sweeps: list[str]) -> tuple[Preset | None, list]:
    """The preset named ``target`` (or None for a scene file) and the parsed sweeps (StudyError)."""
    preset = PRESETS.get(target)
    if preset is not None:
        if sweeps:
            raise StudyError(
                f"{target} is a preset with its own grid: --sweep is not allowed (give a scene file to sweep freely)"
            )
        return preset, [(k, list(v)) for k, v in preset.sweeps]
    if not os.path.exists(target):
        raise StudyError(f"{target}: no such scene file and not a preset ({', '.join(PRESETS)})")
    if not sweeps:
        raise StudyError(f"{target}: give at least one --sweep KEY=V1,V2,... (or a preset: {', '.join(PRESETS)})")
    return None, [parse_sweep(s) for s in sweeps]


def build_study(target: str, sweeps: list[str], sets: list[str], seeds: int | None, duration: float | None) -> Study:
    """Resolve the command line into a validated :class:`Study` (nothing is run).

    Args:
        target: a preset name or a scene file; sweeps, sets: the raw --sweep / --set arguments;
        seeds: number of seeds (None: 1, or the preset's); duration: simulated seconds per point
            (None: the scene's solver.duration_s, or the preset's).

    Raises:
        SceneError, StudyError: bad input, one line.
    """
    preset, parsed = _grid_of(target, sweeps)
    user = parse_overrides(sets)
    for key, _ in parsed:
        if key in user:
            raise StudyError(f"{key} is both swept and given with --set: give it once")
    fixed = {**(preset.fixed if preset else {}), **user}
    scene = Scene(fixed) if preset else Scene.from_file(target, fixed)
    dur = duration if duration is not None else (preset.duration if preset else scene["solver.duration_s"])
    study = Study(
        name=preset.name if preset else Path(target).stem,
        title=f"{preset.name} ({preset.figure}): {preset.title}"
        if preset
        else f"{target}: sweep of {', '.join(k for k, _ in parsed)}",
        base=scene.as_flat_dict(),
        fixed=fixed,
        sweeps=parsed,
        cases=expand_grid(parsed) + [dict(c) for c in (preset.extra_cases if preset else ())],
        seeds=seed_list(scene, seeds if seeds is not None else (preset.seeds if preset else 1)),
        duration=float(dur),
        scene_file=None if preset else target,
        notes=list(preset.notes) if preset else [],
        x_key=parsed[0][0],
        line_key=parsed[1][0] if len(parsed) > 1 else None,
    )
    validate_cases(study.base, study.cases, study.seeds[0])
    return study
