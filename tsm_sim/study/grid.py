"""The grid of a study: sweeps and ``--set`` overrides, cases, seeds, points and their keys.

A *case* is a dict of scene overrides; a *point* is one (case, seed) run over ``duration`` simulated
seconds, identified by :func:`point_key` (a hash of the full scene, the seed and the duration).
"""

from __future__ import annotations

import hashlib
import itertools
import json
from dataclasses import dataclass, field
from typing import Any

from ..scene import SPECS, Scene, SceneError, parse_set_argument, validate_value

POINT_SCHEMA = 2  # bump when a point file's meaning changes: old files are then rerun


class StudyError(ValueError):
    """Bad study input (an option, a sweep, a grid point); the message is one line."""


def parse_sweep(text: str) -> tuple[str, list]:
    """Parse ``--sweep KEY=V1,V2,...``: each value YAML, typed and range-checked like ``--set``.

    The list is read as one YAML flow sequence, so array values work too (``KEY=[0.8],[0.8, 0.7]``).

    Raises:
        SceneError / StudyError: no '=', an unknown key, a bad value (one line naming key and value),
            a swept ``solver.seed`` (use --seeds), or a value given twice.
    """
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key or not raw.strip():
        raise StudyError(f"--sweep {text!r}: write KEY=V1,V2,..., e.g. machine.speed_rpm=30.0,50.0")
    if key == "solver.seed":
        raise StudyError("--sweep solver.seed: seeds are not swept, use --seeds N")
    _, values = parse_set_argument(f"{key}=[{raw}]")
    checked = [validate_value(key, v) for v in values]
    for i, v in enumerate(checked):
        if v in checked[:i]:
            raise StudyError(f"--sweep {key}: value {v!r} is given twice")
    return key, checked


def expand_grid(sweeps: list[tuple[str, list]]) -> list[dict]:
    """All combinations of the sweeps (the first sweep varies slowest), one dict of overrides each.

    Args:
        sweeps: [(key, values), ...]; keys must differ.

    Returns:
        [{key1: v1, key2: v2, ...}, ...]: product of the value counts entries; [{}] for no sweeps.
    """
    keys = [k for k, _ in sweeps]
    dup = sorted({k for k in keys if keys.count(k) > 1})
    if dup:
        raise StudyError(f"--sweep {dup[0]} is given twice: give all its values in one --sweep")
    return [dict(zip(keys, combo)) for combo in itertools.product(*(v for _, v in sweeps))]


def seed_list(scene: Scene, n: int) -> list[int]:
    """The study's seeds: ``solver.seed`` .. ``solver.seed + n - 1`` (1..n with the shipped scenes)."""
    first = scene["solver.seed"]
    if first + n - 1 > SPECS["solver.seed"].hi:
        raise StudyError(
            f"--seeds {n} with solver.seed = {first} goes beyond the largest seed {SPECS['solver.seed'].hi}"
        )
    return list(range(first, first + n))


def point_key(scene_flat: dict, seed: int, duration: float) -> str:
    """Identity of a point: sha1 of the full scene, the seed and the duration (16 hex digits)."""
    blob = json.dumps(
        dict(
            schema=POINT_SCHEMA,
            scene={**scene_flat, "solver.seed": int(seed)},
            seed=int(seed),
            duration=repr(float(duration)),
        ),
        sort_keys=True,
    )
    return hashlib.sha1(blob.encode()).hexdigest()[:16]


def case_label(params: dict) -> str:
    """``key=value, key=value`` of a case's overrides ("base scene" for none)."""
    return ", ".join(f"{k}={format_value(v)}" for k, v in params.items()) or "base scene"


def format_value(v: Any) -> str:
    """A value as a scene file holds it: true/false, floats with their point (30.0, not 30)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)  # 30.0, not 30: the value as a scene file must hold it
    return str(v)


@dataclass(frozen=True)
class Point:
    """One run of a study: case ``case`` (overrides ``params``) with ``seed`` over ``duration`` [s]."""

    case: int
    params: dict
    seed: int
    duration: float
    scene: dict  # the full flat scene, solver.seed = seed
    key: str


@dataclass
class Study:
    """A validated study: the base scene, the cases, the seeds and the duration [s].

    ``x_key`` is the parameter on the x axis of the c plot, ``line_key`` the one drawn as separate lines;
    ``cases`` may hold cases without ``x_key`` (drawn as horizontal lines, e.g. the batch reference).
    """

    name: str
    title: str
    base: dict
    fixed: dict
    sweeps: list
    cases: list
    seeds: list
    duration: float
    scene_file: str | None = None
    notes: list = field(default_factory=list)
    x_key: str | None = None
    line_key: str | None = None

    def points(self) -> list[Point]:
        """Every (case, seed) of the study, cases in order, seeds inner."""
        out = []
        for i, params in enumerate(self.cases):
            for seed in self.seeds:
                flat = {**self.base, **params, "solver.seed": seed}
                out.append(Point(i, dict(params), seed, self.duration, flat, point_key(flat, seed, self.duration)))
        return out

    def describe(self) -> dict:
        """The study as JSON-able data (results.json's ``study``)."""
        return dict(
            name=self.name,
            title=self.title,
            scene_file=self.scene_file,
            fixed=self.fixed,
            sweeps=[dict(key=k, values=v) for k, v in self.sweeps],
            cases=[dict(case=i, label=case_label(c), params=c) for i, c in enumerate(self.cases)],
            seeds=self.seeds,
            duration=self.duration,
            notes=self.notes,
            x_key=self.x_key,
            line_key=self.line_key,
            base_scene=self.base,
        )


def validate_cases(base: dict, cases: list[dict], seed: int) -> None:
    """Build every case's scene and Simulator (no step run): the scene's cross checks, the time step
    against t_c, the feed rate and the feed stream against the gyrating inlet are all checked.

    Raises:
        StudyError: one line naming the grid point and the problem.
    """
    from ..simulator import Simulator

    for params in cases:
        try:
            Simulator(Scene({**base, **params}), seed=seed)
        except SceneError as exc:
            raise StudyError(f"grid point {case_label(params)}: {exc}") from None


def parse_overrides(set_args: list[str]) -> dict:
    """``--set KEY=VALUE`` arguments as {key: validated value}.

    Raises:
        SceneError / StudyError: an unknown key or a bad value (one line), or a key given twice.
    """
    out: dict = {}
    for text in set_args:
        key, value = parse_set_argument(text)
        if key in out:
            raise StudyError(f"--set {key} is given twice")
        out[key] = validate_value(key, value)
    return out
