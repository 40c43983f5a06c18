"""Scene: the validated parameter set of one simulation (docs/model.md sections 2-9).

A scene file is a ROS 2 parameter file::

    tsm_sim:
      ros__parameters:
        machine:
          speed_rpm: 50.0

Nested groups are flattened to dotted keys (``machine.speed_rpm``,
``contact.particle.stiffness``).  The same validation serves the headless CLI
(scene file plus ``--set key=value``) and the ROS 2 node (live parameter
changes), so types are strict the way ROS 2 parameters are: a double parameter
refuses an integer (``80`` must be written ``80.0``), an integer parameter
refuses a float, a bool refuses an integer, and NaN / infinity are refused
everywhere.  Every error is a :class:`SceneError` whose message is one line
naming the key, the value given and what is allowed.

Standalone on purpose (stdlib, numpy and PyYAML only): the ROS node and the
CLI import it without pulling in the simulator.
"""

from __future__ import annotations

import collections.abc
import copy
import difflib
import math
import os
import re
import sys
from dataclasses import dataclass
from typing import Any, Iterator, Mapping

import numpy as np
import yaml

NODE_NAME = "tsm_sim"
_NODE_ALIASES = ("tsm_sim", "/tsm_sim", "/**")
KINDS = ("double", "integer", "bool", "string", "double_array", "integer_array")
# Parameters that need a restart of the simulator (geometry, package, RNG, integrator).
_READ_ONLY_EXTRA = (
    "mesh.half_width_mm",
    "mesh.w_over_g",
    "feed.mode",
    "solver.seed",
    "solver.integrator",
    "machine.motion",
    "publish.frame_prefix",
    "publish.particles_reliability",
    "security.lock",
    "security.writable",
)


# Caps on what a scene may ask for, checked before any work starts (docs/reliability.md).
MAX_SCENE_BYTES = 4 * 1024 * 1024  # a scene file larger than this is refused unread
MAX_YAML_NODES = 500_000  # YAML nodes of a scene file, each alias counted as the nodes it repeats
MAX_YAML_DEPTH = 32  # nesting of mappings and sequences (a scene needs about 5)
MAX_YAML_ALIASES = 64  # alias uses (*name) in one scene file
MAX_PARTICLES = 1_000_000  # particles of a scene: the package (sum of particles.counts) + particles.initial
SCENE_MESSAGE_CHARS = 1000  # a SceneError message is clipped to this many characters


class SceneError(ValueError):
    """A scene or a parameter change is invalid; the message is one line, at most SCENE_MESSAGE_CHARS long
    (a longer one is clipped, saying how much was left out: a huge value is never echoed back whole)."""

    def __init__(self, message: str = ""):
        text = str(message)
        head = " ".join(text[: 2 * SCENE_MESSAGE_CHARS].split())  # one line; a huge text is not scanned whole
        rest = max(len(text) - 2 * SCENE_MESSAGE_CHARS, 0)
        if len(head) > SCENE_MESSAGE_CHARS or rest:
            head = f"{head[:SCENE_MESSAGE_CHARS]}... ({len(head) - SCENE_MESSAGE_CHARS + rest} more characters)"
        super().__init__(head)


@dataclass(frozen=True)
class ParamSpec:
    """Declaration of one scene parameter (becomes a ROS 2 ParameterDescriptor).

    Attributes:
        key: dotted name, e.g. ``machine.speed_rpm``.
        kind: one of ``KINDS``.
        default: default value (lists for arrays).
        description: one sentence, stating the unit.
        lo, hi: inclusive range of the value (of every element for arrays), None if open.
        choices: allowed values of a string parameter.
        read_only: True where a change needs a restart.
        unit: unit symbol, "" for dimensionless.
        min_len, max_len: allowed array length (max_len None: unbounded).
        len_multiple: array length must be a multiple of this.
    """

    key: str
    kind: str
    default: Any
    description: str
    lo: float | int | None = None
    hi: float | int | None = None
    choices: tuple[str, ...] | None = None
    read_only: bool = False
    unit: str = ""
    min_len: int = 0
    max_len: int | None = None
    len_multiple: int = 1

    @property
    def group(self) -> str:
        """The dotted group of the key (``contact.particle`` for ``contact.particle.stiffness``)."""
        return self.key.rpartition(".")[0]

    @property
    def element_kind(self) -> str:
        """Element kind of an array parameter, the kind itself otherwise."""
        return self.kind[: -len("_array")] if self.kind.endswith("_array") else self.kind


def _d(key, default, lo, hi, unit, description, **kw) -> ParamSpec:
    return ParamSpec(key, "double", default, description, lo, hi, unit=unit, **kw)


def _i(key, default, lo, hi, unit, description, **kw) -> ParamSpec:
    return ParamSpec(key, "integer", default, description, lo, hi, unit=unit, **kw)


def _contact(group: str, what: str) -> list[ParamSpec]:
    g = f"contact.{group}"
    return [
        _d(f"{g}.stiffness", 1.0e5, 1.0, 1.0e10, "N/m", f"normal spring stiffness k of {what} contacts [N/m]"),
        _d(
            f"{g}.restitution",
            0.8,
            0.01,
            1.0,
            "",
            f"normal coefficient of restitution e of {what} contacts (dimensionless)",
        ),
        _d(f"{g}.friction", 0.3, 0.0, 2.0, "", f"Coulomb friction coefficient mu of {what} contacts (dimensionless)"),
    ]


def _build_specs() -> list[ParamSpec]:
    s: list[ParamSpec] = [
        _d("machine.speed_rpm", 50.0, 0.0, 300.0, "rpm", "main shaft speed omega [rpm] (paper optimum 50)"),
        _d("machine.alpha_deg", 1.0, 0.0, 5.0, "deg", "plate tilt alpha [deg] (paper optimum 1.0)"),
        _d("machine.beta_deg", 0.65, 0.0, 5.0, "deg", "plate tilt beta [deg] (paper optimum 0.65)"),
        _d("machine.eccentricity_m", 0.04, 0.0, 0.3, "m", "shaft eccentricity eps [m] (paper: best near 40 mm)"),
        _d("machine.plate_u_m", 0.15, 0.0, 1.0, "m", "plate dimension u [m] (not in the paper)"),
        _d("machine.plate_e_m", 0.10, 0.0, 1.0, "m", "plate dimension e [m] (not in the paper)"),
        _d("machine.ramp_time_s", 0.5, 0.0, 10.0, "s", "ramp duration for changes of alpha, beta and eccentricity [s]"),
        _d(
            "machine.speed_ramp_time_s",
            0.5,
            0.0,
            60.0,
            "s",
            "duration of a speed change [s], the drive accelerating linearly; 0 = a step in speed",
        ),
        _d("machine.phase0_rad", 0.0, -6.2832, 6.2832, "rad", "initial rotation phase phi [rad]"),
        ParamSpec(
            "machine.motion",
            "string",
            "tumbling",
            "vessel motion (no unit): tumbling (the axis precesses with the shaft and the centre orbits "
            "on the eccentricity, the body does not turn about its own axis) or spinning (paper Eq. 7 "
            "as written: the body also turns about its axis with the shaft)",
            choices=("tumbling", "spinning"),
        ),
        _i("geometry.levels", 5, 2, 10, "", "number of levels M (count)"),
        ParamSpec(
            "geometry.radius_m",
            "double_array",
            [0.8],
            "vessel radius [m]: one value (uniform) or one per level, level 1 first (stepped)",
            0.1,
            3.0,
            unit="m",
            min_len=1,
            max_len=10,
        ),
        _d("geometry.base_height_m", 0.05, 0.0, 1.0, "m", "height h0 of level 1's floor above O' [m]"),
        _d("geometry.level_height_m", 0.20, 0.05, 2.0, "m", "level height H [m]"),
        _d("geometry.inlet_radius_m", 0.10, 0.02, 1.0, "m", "radius of the lid's central inlet [m]"),
        _d(
            "geometry.inlet_tube_height_m",
            0.3,
            0.0,
            2.0,
            "m",
            "height of the capped feed tube standing on the inlet [m]; the nozzle is inside it, and it "
            "keeps particles that bounce up through the inlet in the machine; 0 = open inlet",
        ),
        _i(
            "geometry.outlets_per_level",
            2,
            1,
            8,
            "",
            "outlet openings per level (count), equally spaced from phi'=0 in K_l",
        ),
        _d("geometry.outlet_width_deg", 20.0, 1.0, 90.0, "deg", "angular width of each outlet [deg]"),
        _d("geometry.outlet_height_m", 0.06, 0.01, 1.0, "m", "outlet height above the deck [m]"),
        ParamSpec(
            "geometry.shape",
            "string",
            "cylinder",
            "vessel shape (no unit): cylinder (the M-level screening machine) or box (one open-top "
            "box of size geometry.box_m, no decks or outlets: benchmarks and tests)",
            choices=("cylinder", "box"),
        ),
        ParamSpec(
            "geometry.box_m",
            "double_array",
            [0.34, 0.34, 1.2],
            "inner size lx, ly, lz [m] of the box vessel (geometry.shape = box): it spans "
            "|x'| <= lx/2, |y'| <= ly/2, 0 <= z' <= lz in K_l, walls on all sides but the top",
            0.001,
            100.0,
            unit="m",
            min_len=3,
            max_len=3,
        ),
        ParamSpec(
            "mesh.model",
            "string",
            "reduced_hole",
            "deck contact model (no unit): reduced_hole (paper Eq. 14-16) or geometric",
            choices=("reduced_hole", "geometric"),
        ),
        _d("mesh.clearance_ratio", 0.8, 0.0, 0.999, "", "hole clearance ratio b/w (dimensionless; paper b = 0.8 w)"),
        ParamSpec(
            "mesh.half_width_mm",
            "double_array",
            [11.0, 13.0, 15.0, 17.0],
            "hole half-width w per deck [mm], level 2 (bottom deck) first",
            1.0,
            200.0,
            unit="mm",
            min_len=1,
            max_len=9,
        ),
        _d("mesh.w_over_g", 1.0, 0.1, 10.0, "", "hole half-width over bar width w/g (dimensionless; paper w/g = 1)"),
        _d("particles.density", 2500.0, 100.0, 20000.0, "kg/m^3", "particle density [kg/m^3]"),
        ParamSpec(
            "particles.radii_mm",
            "double_array",
            [10.0, 12.0, 14.0, 16.0, 18.0],
            "particle radius of each size class of the package [mm]",
            1.0,
            100.0,
            unit="mm",
            min_len=1,
        ),
        ParamSpec(
            "particles.counts",
            "integer_array",
            [1210, 832, 611, 467, 363],
            "particle count of each size class (count; paper: 3,483 particles)",
            0,
            1000000,
            min_len=1,
        ),
        ParamSpec(
            "particles.initial",
            "double_array",
            [],
            "explicit particles, 7 numbers each: x, y, z [m], vx, vy, vz [m/s], radius [m] "
            "(inertial frame, zero spin); empty by default",
            unit="m, m/s",
            len_multiple=7,
        ),
        ParamSpec(
            "feed.mode",
            "string",
            "continuous",
            "feed mode (no unit): continuous (nozzle), batch (all at t = 0) or none",
            choices=("continuous", "batch", "none"),
        ),
        _d("feed.rate", 147.0, 0.1, 10000.0, "1/s", "feed rate [particles/s] (paper: 147/s with a 30 mm nozzle)"),
        ParamSpec(
            "feed.rate_from_nozzle",
            "bool",
            False,
            "derive the feed rate [1/s] from feed.nozzle_radius_mm by Beverloo scaling instead of using feed.rate",
        ),
        _d("feed.nozzle_radius_mm", 30.0, 5.0, 500.0, "mm", "feed nozzle radius [mm]"),
        _d(
            "feed.drop_height_m",
            0.2,
            0.0,
            5.0,
            "m",
            "free-fall height giving the initial downward speed of fed particles [m]",
        ),
        _d("feed.nozzle_gap_m", 0.05, 0.0, 2.0, "m", "height of the nozzle exit above the lid [m]"),
        *_contact("particle", "particle-particle"),
        *_contact("wall", "particle-wall (walls, decks, floor, lid)"),
        _d(
            "contact.slip_speed",
            0.01,
            1e-6,
            1.0,
            "m/s",
            "Coulomb regularisation speed [m/s]: friction grows linearly below it",
        ),
        ParamSpec(
            "contact.limit_force",
            "bool",
            False,
            "clip the normal force [N] at zero (no attraction at the end of a contact)",
        ),
        ParamSpec(
            "contact.auto_stiffness",
            "bool",
            True,
            "raise the stiffness [N/m] to what the operating point's fastest impact needs, so that no "
            "overlap nears the fault limit, and derive the automatic step from it; the set stiffness "
            "is the least used (docs/model.md section 5)",
        ),
        ParamSpec(
            "contact.exact_restitution",
            "bool",
            True,
            "damping computed for the time step and integrator in use, so that a simulated impact "
            "returns the set restitution (dimensionless) at any allowed step; false: the "
            "continuous-time law, whose restitution is off by up to several % at t_c/10",
        ),
        ParamSpec(
            "solver.integrator",
            "string",
            "velocity_verlet",
            "time integrator (no unit): velocity_verlet or position_verlet (paper Eq. 22)",
            choices=("velocity_verlet", "position_verlet"),
        ),
        _d("solver.dt", 0.0, 0.0, 0.01, "s", "time step [s], 0 = automatic (t_c / solver.dt_divisor)"),
        _d("solver.dt_divisor", 10.0, 10.0, 1000.0, "", "automatic time step = t_c / dt_divisor (dimensionless)"),
        _d("solver.skin_ratio", 1.6, 0.01, 5.0, "", "Verlet skin as a fraction of the smallest radius (dimensionless)"),
        _d("solver.gravity", 9.81, 0.0, 100.0, "m/s^2", "gravitational acceleration [m/s^2]"),
        _d("solver.duration_s", 15.0, 0.0, 1e6, "s", "default simulated duration of a run [s]"),
        _d("solver.report_interval_s", 0.1, 0.001, 100.0, "s", "interval between reports [s]"),
        _d("solver.window_s", 5.0, 0.1, 1000.0, "s", "sliding window of the windowed efficiency [s]"),
        ParamSpec(
            "solver.counting",
            "string",
            "levels",
            "which particles the efficiency counts at level i (no unit): outlets (those that left "
            "through its outlets) or levels (those in it now plus those that left through its outlets); "
            "both are in the run summary",
            choices=("outlets", "levels"),
        ),
        _i("solver.seed", 1, 0, 2**31 - 1, "", "random seed (no unit)"),
        _d(
            "solver.real_time_factor",
            0.0,
            0.0,
            100.0,
            "",
            "simulated over wall-clock time (dimensionless): 1.0 = wall clock, 0 = as fast as possible",
        ),
        _d(
            "publish.pose_rate_hz",
            30.0,
            0.0,
            1000.0,
            "Hz",
            "rate of /tsm/machine_pose [1/s of simulated time]; 0 = off",
        ),
        _d(
            "publish.counts_rate_hz",
            10.0,
            0.0,
            1000.0,
            "Hz",
            "rate of /tsm/level_counts [1/s of simulated time]; 0 = off",
        ),
        _d(
            "publish.particles_rate_hz",
            10.0,
            0.0,
            1000.0,
            "Hz",
            "rate of /tsm/particles [1/s of simulated time], built only while someone subscribes; 0 = off",
        ),
        _d(
            "publish.markers_rate_hz",
            0.0,
            0.0,
            1000.0,
            "Hz",
            "re-send rate of /tsm/machine_markers [1/s of simulated time]; 0 = once, latched, and again "
            "after a reset (the machine is drawn in the vessel frame, frame-locked, so it follows TF)",
        ),
        ParamSpec(
            "publish.clock",
            "bool",
            True,
            "publish the simulated time on clock (no unit; /clock in the root namespace, <ns>/clock under a "
            "namespace); false when another node owns the clock",
        ),
        ParamSpec(
            "publish.frame_prefix",
            "string",
            "",
            "prefix of the twin's TF frames (no unit): <prefix>vessel, <prefix>level_<k>; e.g. line1/ "
            "lets two twins share one world (letters, digits, _ and /)",
        ),
        ParamSpec(
            "publish.particles_reliability",
            "string",
            "reliable",
            "QoS reliability /tsm/particles offers (no unit): reliable (RViz, Foxglove and recorders "
            "open it by default) or best_effort (never blocks on a slow subscriber)",
            choices=("reliable", "best_effort"),
        ),
        ParamSpec(
            "security.lock",
            "bool",
            False,
            "lock the running node (no unit): every parameter set from outside is refused, except the "
            "keys in security.writable; set it at start (scene file or --ros-args -p)",
        ),
        ParamSpec(
            "security.writable",
            "string",
            "",
            "the keys that stay writable under security.lock (no unit): comma-separated, e.g. "
            "machine.speed_rpm,machine.alpha_deg; empty = none",
        ),
    ]
    out = []
    for spec in s:
        ro = spec.key.startswith(("geometry.", "particles.")) or spec.key in _READ_ONLY_EXTRA
        out.append(ParamSpec(**{**spec.__dict__, "read_only": ro}))
    return out


SPECS: dict[str, ParamSpec] = {spec.key: spec for spec in _build_specs()}
_GROUPS = frozenset(p for k in SPECS for p in (k.rsplit(".", n)[0] for n in range(1, k.count(".") + 1)))


# ----------------------------------------------------------------------------- value checks


def _type_name(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, (bool, np.bool_)):
        return "bool"
    if isinstance(value, (int, np.integer)):
        return "integer"
    if isinstance(value, (float, np.floating)):
        return "double"
    if isinstance(value, str):
        return "string"
    if isinstance(value, (list, tuple, np.ndarray)):
        return "array"
    if isinstance(value, Mapping):
        return "mapping"
    return type(value).__name__


def _fmt(value: Any) -> str:
    if isinstance(value, str):
        return repr(value)
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if isinstance(value, (list, tuple)):
        items = [_fmt(v) for v in value[:8]]
        if len(value) > 8:
            items.append(f"... ({len(value)} values)")
        return "[" + ", ".join(items) + "]"
    if isinstance(value, Mapping):
        return "{...}"
    return str(value)


def _hint(kind: str, value: Any) -> str:
    """The '(write ...)' suggestion for a value of the wrong scalar type."""
    if kind == "double":
        if isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_)):
            return f" (write {int(value)}.0)"
        if isinstance(value, str):
            try:
                as_float = float(value)
            except ValueError:
                as_float = math.nan
            if math.isfinite(as_float):
                return f" (write {as_float!r}, without quotes)"
    if (
        kind == "integer"
        and isinstance(value, (float, np.floating))
        and math.isfinite(value)
        and float(value).is_integer()
    ):
        return f" (write {int(value)})"
    if kind == "bool" and isinstance(value, (int, np.integer)) and value in (0, 1):
        return f" (write {'true' if value else 'false'})"
    return ""


def _article(kind: str) -> str:
    return "an" if kind[0] in "aeiou" else "a"


def _check_scalar(spec: ParamSpec, kind: str, value: Any, where: str) -> Any:
    """Check one scalar (a value or an array element) and return it as a Python object.

    Raises SceneError with ``where`` (``key = value`` or ``key = [...]: element i = v``) in front.
    """
    ok = {
        "double": isinstance(value, (float, np.floating)),
        "integer": isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_)),
        "bool": isinstance(value, (bool, np.bool_)),
        "string": isinstance(value, str),
    }[kind]
    if not ok:
        raise SceneError(
            f"{where} has type {_type_name(value)}: {_article(kind)} {kind} is required{_hint(kind, value)}"
        )
    if kind == "double":
        value = float(value)
        if math.isnan(value):
            raise SceneError(f"{where}: NaN is not allowed ({spec.key} must be a finite double)")
        if math.isinf(value):
            raise SceneError(f"{where}: infinity is not allowed ({spec.key} must be a finite double)")
    elif kind == "integer":
        value = int(value)
    elif kind == "bool":
        value = bool(value)
    if kind in ("double", "integer") and (
        (spec.lo is not None and value < spec.lo) or (spec.hi is not None and value > spec.hi)
    ):
        unit = f" {spec.unit}" if spec.unit else ""
        lo = "-inf" if spec.lo is None else spec.lo
        hi = "inf" if spec.hi is None else spec.hi
        raise SceneError(f"{where} is out of range: allowed {lo} .. {hi}{unit}")
    if kind == "string" and spec.choices is not None and value not in spec.choices:
        raise SceneError(f"{where} is not allowed: choose one of {', '.join(spec.choices)}")
    return value


def _check_array(spec: ParamSpec, value: Any) -> list:
    head = f"{spec.key} = {_fmt(value)}"
    if isinstance(value, np.ndarray):
        if value.ndim != 1:
            raise SceneError(f"{head} has {value.ndim} dimensions: a flat {spec.kind} is required")
        value = value.tolist()
    if not isinstance(value, (list, tuple)):
        example = f" (write [{value}])" if not isinstance(value, Mapping) else ""
        raise SceneError(f"{head} has type {_type_name(value)}: {_article(spec.kind)} {spec.kind} is required{example}")
    n = len(value)
    if n < spec.min_len or (spec.max_len is not None and n > spec.max_len):
        allowed = f"{spec.min_len} .. {spec.max_len}" if spec.max_len is not None else f"at least {spec.min_len}"
        raise SceneError(f"{head} has {n} values: allowed length {allowed}")
    if n % spec.len_multiple:
        raise SceneError(f"{head} has {n} values: the length must be a multiple of {spec.len_multiple}")
    out = [_check_scalar(spec, spec.element_kind, v, f"{head}: element {i} = {_fmt(v)}") for i, v in enumerate(value)]
    if spec.key == "particles.initial":
        for i in range(6, n, 7):
            if out[i] <= 0.0:
                raise SceneError(
                    f"{head}: element {i} = {_fmt(out[i])} is particle {i // 7}'s radius: it must be > 0 m"
                )
    return out


def _unknown_key(key: str) -> SceneError:
    close = difflib.get_close_matches(key, list(SPECS), n=1, cutoff=0.6)
    if not close:  # a mistyped last part: match within the same group first
        group, _, name = key.rpartition(".")
        names = [k.rpartition(".")[2] for k in SPECS if k.rpartition(".")[0] == group]
        close = [f"{group}.{m}" for m in difflib.get_close_matches(name, names, n=1, cutoff=0.5)]
    hint = (
        f" (did you mean '{close[0]}'?)"
        if close
        else f" (known groups: {', '.join(sorted({k.split('.')[0] for k in SPECS}))})"
    )
    return SceneError(f"unknown key '{key}'{hint}")


def validate_value(key: str, value: Any) -> Any:
    """Check one parameter value against its spec.

    Args:
        key: dotted parameter name.
        value: the value as a scene file or a ROS parameter holds it.

    Returns:
        The normalised value: Python float/int/bool/str, or a list for arrays
        (tuples and numpy arrays become lists, numpy scalars Python scalars).

    Raises:
        SceneError: unknown key, wrong type, NaN/inf, out of range, bad choice or bad length.
    """
    spec = SPECS.get(key)
    if spec is None:
        raise _unknown_key(key)
    if spec.kind.endswith("_array"):
        return _check_array(spec, value)
    value = _check_scalar(spec, spec.kind, value, f"{key} = {_fmt(value)}")
    if key == "publish.frame_prefix" and not _FRAME_PREFIX.fullmatch(value):
        raise SceneError(
            f"{key} = {_fmt(value)}: allowed up to 64 letters, digits, _ and /, not starting "
            f"with / (a TF frame name), e.g. line1/"
        )
    if key == "security.writable" and value.strip():
        for k in (k.strip() for k in value.split(",")):
            if k not in SPECS or SPECS[k].read_only:
                raise SceneError(
                    f"{key} = {_fmt(value)}: {k!r} is not a live parameter; allowed: a "
                    f"comma-separated list of live keys, e.g. machine.speed_rpm,machine.alpha_deg"
                )
    return value


_FRAME_PREFIX = re.compile(r"(?:[A-Za-z0-9_][A-Za-z0-9_/]{0,63})?")


# ----------------------------------------------------------------------------- cross-field checks


def _check_cross(p: Mapping[str, Any]) -> None:
    """Checks that involve several keys; ``p`` is a flat dict of validated values."""
    levels = p["geometry.levels"]
    radii = p["geometry.radius_m"]
    if len(radii) not in (1, levels):
        raise SceneError(
            f"geometry.radius_m = {_fmt(radii)} has {len(radii)} values but "
            f"geometry.levels = {levels}: give 1 value (uniform) or {levels} (one per "
            f"level, level 1 first)"
        )
    w = p["mesh.half_width_mm"]
    if len(w) != levels - 1:
        raise SceneError(
            f"mesh.half_width_mm = {_fmt(w)} has {len(w)} values but geometry.levels = "
            f"{levels} needs {levels - 1} (one per deck, level 2 first)"
        )
    for i in range(1, len(w)):
        if not w[i] > w[i - 1]:
            raise SceneError(
                f"mesh.half_width_mm = {_fmt(w)} must be strictly increasing: level 2 "
                f"(bottom deck) first, mesh openings shrink towards the bottom "
                f"(element {i} = {w[i]} <= element {i - 1} = {w[i - 1]})"
            )
    r_mm, counts = p["particles.radii_mm"], p["particles.counts"]
    if len(r_mm) != len(counts):
        raise SceneError(
            f"particles.radii_mm has {len(r_mm)} values but particles.counts = "
            f"{_fmt(counts)} has {len(counts)}: one count per size class is required"
        )
    n_init = len(p["particles.initial"]) // 7
    n_package = sum(counts) if p["feed.mode"] != "none" else 0
    if n_package + n_init > MAX_PARTICLES:
        raise SceneError(
            f"the scene has {n_package + n_init} particles (particles.counts sum {n_package} "
            f"+ {n_init} in particles.initial): at most {MAX_PARTICLES} are allowed"
        )
    h_out, h = p["geometry.outlet_height_m"], p["geometry.level_height_m"]
    if not h_out < h:
        raise SceneError(f"geometry.outlet_height_m = {h_out} must be < geometry.level_height_m = {h}")
    if p["geometry.shape"] == "cylinder":
        _check_cylinder(p, levels, radii, w, r_mm, h)
    inlet = p["geometry.inlet_radius_m"]
    if not inlet < min(radii):
        raise SceneError(f"geometry.inlet_radius_m = {inlet} must be < the smallest geometry.radius_m = {min(radii)}")
    nozzle = p["feed.nozzle_radius_mm"]
    if not nozzle > max(r_mm):
        raise SceneError(
            f"feed.nozzle_radius_mm = {nozzle} must be > the largest "
            f"particles.radii_mm = {max(r_mm)} (a particle must fit the nozzle)"
        )
    tube, gap = p["geometry.inlet_tube_height_m"], p["feed.nozzle_gap_m"]
    need = gap + 9.0 * max(r_mm) * 1e-3
    if tube > 0.0 and not tube >= need:
        raise SceneError(
            f"geometry.inlet_tube_height_m = {tube} is too low for the nozzle inside it: "
            f"feed.nozzle_gap_m = {gap} plus the nozzle queue of 9 radii of the largest "
            f"particle needs at least {need:.3f} m (or 0 for an open inlet)"
        )
    if p["geometry.shape"] == "box" and p["feed.mode"] != "none":
        raise SceneError(
            f"geometry.shape = 'box' needs feed.mode = 'none' (got {p['feed.mode']!r}): the box "
            f"has no inlet or deck to feed; give its particles in particles.initial"
        )
    if p["solver.dt"] < 0.0:  # the range already refuses it; kept so the rule is written down
        raise SceneError(f"solver.dt = {p['solver.dt']} must be 0 (automatic) or positive")


def _check_cylinder(p: Mapping[str, Any], levels: int, radii: list, w: list, r_mm: list, h: float) -> None:
    """Geometry of the M-level cylinder that cannot work: a deck whose holes do not fit it (it would be
    solid), outlets that leave no wall between them, particles taller than a level."""
    per_level = list(radii) * levels if len(radii) == 1 else list(radii)
    for k in range(1, levels):
        rm = min(per_level[k - 1], per_level[k])
        wk = w[k - 1] / 1000.0
        if wk * math.sqrt(2.0) > rm:
            raise SceneError(
                f"mesh.half_width_mm = {_fmt(w)}: element {k - 1} = {w[k - 1]} mm gives holes "
                f"of {2 * w[k - 1]:g} mm, wider than the deck of level {k + 1} (radius {rm:g} m) "
                f"holds: the deck would be solid; allowed up to {rm / math.sqrt(2.0) * 1000:.1f} mm"
            )
    n_out, width = p["geometry.outlets_per_level"], p["geometry.outlet_width_deg"]
    if not n_out * width < 360.0:
        raise SceneError(
            f"geometry.outlets_per_level = {n_out} outlets of geometry.outlet_width_deg = "
            f"{width} deg cover the whole wall ({n_out * width:g} deg of 360): the level would "
            f"have no wall; allowed a total width < 360 deg"
        )
    if p["feed.mode"] != "none" and r_mm and not 2.0 * max(r_mm) / 1000.0 < h:
        raise SceneError(
            f"particles.radii_mm = {_fmt(r_mm)}: a particle of radius {max(r_mm)} mm does not "
            f"fit a level of geometry.level_height_m = {h} m (its diameter must be < the level "
            f"height)"
        )


# ----------------------------------------------------------------------------- flattening


def _flatten(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Flatten nested groups to dotted keys; dotted keys inside groups are allowed too."""
    flat: dict[str, Any] = {}
    for name, value in tree.items():
        if not isinstance(name, str):
            raise SceneError(
                f"key {name!r} in group '{prefix or '(top)'}' has type {_type_name(name)}: parameter names are strings"
            )
        key = f"{prefix}.{name}" if prefix else name
        if isinstance(value, Mapping) and key not in SPECS:
            if not value and key not in _GROUPS:
                raise _unknown_key(key)
            flat.update(_flatten(value, key))
        elif key in _GROUPS and key not in SPECS:
            raise SceneError(
                f"group '{key}' = {_fmt(value)} has type {_type_name(value)}: a mapping "
                f"of parameters is expected (e.g. {key}: {{...}})"
            )
        else:
            if key in flat:
                raise SceneError(f"key '{key}' is given twice")
            flat[key] = value
    return flat


def _unwrap(tree: Any, source: str = "scene") -> Mapping[str, Any]:
    """Return the ``ros__parameters`` mapping of a ROS 2 parameter file tree."""
    expected = "expected 'tsm_sim:' with a 'ros__parameters:' mapping inside"
    if not isinstance(tree, Mapping):
        raise SceneError(f"{source}: top level is {_type_name(tree)}: {expected}")
    nodes = [k for k in tree if k in _NODE_ALIASES]
    if len(nodes) != 1 or len(tree) != 1:
        raise SceneError(f"{source}: top level has keys {_fmt([str(k) for k in tree])}: {expected}")
    inner = tree[nodes[0]]
    if not isinstance(inner, Mapping) or list(inner) != ["ros__parameters"]:
        got = _fmt([str(k) for k in inner]) if isinstance(inner, Mapping) else _type_name(inner)
        raise SceneError(f"{source}: '{nodes[0]}' holds {got}: {expected}")
    params = inner["ros__parameters"]
    if params is None:
        return {}
    if not isinstance(params, Mapping):
        raise SceneError(f"{source}: 'ros__parameters' has type {_type_name(params)}: {expected}")
    return params


class _YamlLimit(yaml.MarkedYAMLError):
    """A scene file beyond one of the caps (MAX_YAML_NODES, MAX_YAML_DEPTH, MAX_YAML_ALIASES)."""


class _StrictLoader(yaml.SafeLoader):
    """SafeLoader that refuses duplicate and unhashable keys, reads ``1e5`` / ``1.0e5`` as doubles, and
    counts while it composes: more than MAX_YAML_NODES nodes (an alias counts as every node it repeats, so
    an alias bomb is refused after a few hundred nodes, before anything is built), nesting deeper than
    MAX_YAML_DEPTH or more than MAX_YAML_ALIASES alias uses stop the load at once.

    PyYAML follows YAML 1.1, where an exponent needs a dot and a sign (``1.0e+5``) and
    ``1.0e5`` is a string; ROS 2's parameter parser (and YAML 1.2) read it as a double.
    PyYAML also silently keeps the last of two equal keys.
    """

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self._nodes = 0
        self._depth = 0
        self._aliases = 0
        self._sizes: dict[int, int] = {}  # id(node) -> nodes it stands for, its aliases expanded

    def _limit(self, what, mark):
        raise _YamlLimit(None, None, what, mark)

    def compose_node(self, parent, index):
        if self.check_event(yaml.AliasEvent):
            event = self.peek_event()
            self._aliases += 1
            if self._aliases > MAX_YAML_ALIASES:
                self._limit(
                    f"more than {MAX_YAML_ALIASES} aliases (*name): not allowed in a parameter file", event.start_mark
                )
            target = self.anchors.get(event.anchor)
            if target is not None:
                self._nodes += self._sizes.get(id(target), 1)
                if self._nodes > MAX_YAML_NODES:
                    self._limit(
                        f"alias *{event.anchor} repeats its anchor's nodes beyond {MAX_YAML_NODES} "
                        f"nodes in all (an alias bomb?): not allowed in a parameter file",
                        event.start_mark,
                    )
            return super().compose_node(parent, index)
        self._depth += 1
        self._nodes += 1
        if self._depth > MAX_YAML_DEPTH or self._nodes > MAX_YAML_NODES:
            mark = self.peek_event().start_mark
            if self._depth > MAX_YAML_DEPTH:
                self._limit(f"nesting deeper than {MAX_YAML_DEPTH} levels: not allowed in a parameter file", mark)
            self._limit(f"more than {MAX_YAML_NODES} YAML nodes: not allowed in a parameter file", mark)
        start = self._nodes - 1
        try:
            node = super().compose_node(parent, index)
        finally:
            self._depth -= 1
        self._sizes[id(node)] = self._nodes - start
        return node


_StrictLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(
        r"^(?:[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+"
        r"|[-+]?\.[0-9][0-9_]*[eE][-+]?[0-9]+)$"
    ),
    list("-+0123456789."),
)


def _construct_mapping(loader: _StrictLoader, node: yaml.MappingNode, deep: bool = False):
    seen = set()
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        if not isinstance(key, collections.abc.Hashable):
            raise yaml.constructor.ConstructorError(
                None,
                None,
                f"a key of type {_type_name(key)} (a complex '? ...' key): keys are names",
                key_node.start_mark,
            )
        if key in seen:
            raise yaml.constructor.ConstructorError(None, None, f"duplicate key {key!r}", key_node.start_mark)
        seen.add(key)
    return yaml.SafeLoader.construct_mapping(loader, node, deep)


_StrictLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


class _Dumper(yaml.SafeDumper):
    """SafeDumper writing groups as blocks and arrays in flow style (``[0.8, 0.75]``)."""


_Dumper.add_representer(
    list, lambda dumper, data: dumper.represent_sequence("tag:yaml.org,2002:seq", data, flow_style=True)
)


def _read_text(path: str) -> str:
    """The file's text: at most MAX_SCENE_BYTES bytes of UTF-8 (a larger file, or an endless one such as
    /dev/zero, is refused after reading one byte more than the cap)."""
    try:
        with open(path, "rb") as f:
            if os.path.isfile(path) and os.fstat(f.fileno()).st_size > MAX_SCENE_BYTES:
                size = os.fstat(f.fileno()).st_size
                raise SceneError(f"scene file '{path}' has {size} bytes: at most {MAX_SCENE_BYTES} are allowed")
            data = f.read(MAX_SCENE_BYTES + 1)
    except FileNotFoundError:
        raise SceneError(f"scene file '{path}' does not exist") from None
    except OSError as exc:
        raise SceneError(f"scene file '{path}' cannot be read: {exc.strerror or exc}") from None
    if len(data) > MAX_SCENE_BYTES:
        raise SceneError(
            f"scene file '{path}' is longer than {MAX_SCENE_BYTES} bytes: at most {MAX_SCENE_BYTES} are allowed"
        )
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        raise SceneError(
            f"{path}:{line}: not UTF-8 text: byte 0x{data[exc.start]:02x} at offset "
            f"{exc.start} ({exc.reason}); a scene file is UTF-8"
        ) from None


def load_yaml_text(text: str, source: str) -> Any:
    """Parse a scene's YAML text under the caps (:class:`_StrictLoader`); every failure is a SceneError
    naming ``source`` and, where known, the line and column."""
    try:
        return yaml.load(text, Loader=_StrictLoader)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        where = f"{source}:{mark.line + 1}:{mark.column + 1}" if mark else source
        what = " ".join(s for s in (exc.context, exc.problem) if s)
        kind = "too large" if isinstance(exc, _YamlLimit) else "YAML syntax error"
        raise SceneError(f"{where}: {kind}: {' '.join(what.split())}") from None
    except yaml.YAMLError as exc:
        raise SceneError(f"{source}: YAML error: {' '.join(str(exc).split())}") from None
    except RecursionError:
        raise SceneError(f"{source}: nesting too deep: at most {MAX_YAML_DEPTH} levels are allowed") from None
    except (ValueError, OverflowError) as exc:  # e.g. an integer of more than 4,300 digits
        why = str(exc)
        if "digits" in why:
            why = (
                f"an integer of more than {sys.get_int_max_str_digits()} digits (every integer parameter "
                f"is below 2**31)"
            )
        raise SceneError(f"{source}: a value cannot be read: {why}") from None


def _load_yaml(path: str) -> Any:
    return load_yaml_text(_read_text(path), path)


# ----------------------------------------------------------------------------- Scene


class Scene:
    """An immutable, validated, complete parameter set (defaults filled in).

    Values are Python scalars or lists; ``scene[key]`` returns a copy of lists so
    the scene cannot be changed from outside. Use :meth:`with_changes` to derive
    a changed scene.
    """

    __slots__ = ("_p",)

    def __init__(self, flat: Mapping[str, Any] | None = None):
        """Build from a flat dict of dotted keys (missing keys take their defaults).

        Raises:
            SceneError: for any invalid key, value or combination.
        """
        params = {k: copy.deepcopy(s.default) for k, s in SPECS.items()}
        for key, value in (flat or {}).items():
            params[key] = validate_value(key, value)
        _check_cross(params)
        self._p = params

    # construction
    @classmethod
    def defaults(cls) -> "Scene":
        """The paper's continuous-screening scene (docs/model.md section 9)."""
        return cls()

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "Scene":
        """Build from a flat dotted dict, nested groups, or a whole parameter-file tree."""
        if not isinstance(data, Mapping):
            raise SceneError(f"scene data has type {_type_name(data)}: a mapping is expected")
        if any(k in _NODE_ALIASES for k in data):
            data = _unwrap(data)
        return cls(_flatten(data))

    @classmethod
    def from_file(cls, path: str | os.PathLike, overrides: Mapping[str, Any] | None = None) -> "Scene":
        """Load a ROS 2 parameter file, then apply ``overrides`` (flat dotted keys, e.g. --set).

        Raises:
            SceneError: missing file, YAML syntax error (with line and column), wrong top
                level, a group that is not a mapping, unknown key, invalid value or combination.
                File errors start with the file name.
        """
        path = os.fspath(path)
        tree = _load_yaml(path)
        if tree is None:
            raise SceneError(f"{path}: the file is empty: expected 'tsm_sim:' with a 'ros__parameters:' mapping inside")
        try:
            flat = _flatten(_unwrap(tree, path))
        except SceneError as exc:
            msg = str(exc)
            raise SceneError(msg if msg.startswith(path) else f"{path}: {msg}") from None
        try:
            for key, value in flat.items():
                flat[key] = validate_value(key, value)
        except SceneError as exc:
            raise SceneError(f"{path}: {exc}") from None
        flat.update({k: validate_value(k, v) for k, v in _flatten(overrides or {}).items()})
        try:
            return cls(flat)
        except SceneError as exc:
            raise SceneError(f"{path}: {exc}") from None

    def with_changes(self, changes: Mapping[str, Any], allow_read_only: bool = True) -> "Scene":
        """A new scene with ``changes`` (flat dotted keys or nested groups) applied.

        Args:
            changes: parameter changes.
            allow_read_only: False refuses changes of read-only keys (live changes in the node).

        Raises:
            SceneError: invalid key/value, a refused read-only change, or a failed cross-field check.
                The original scene is never modified.
        """
        changes = _flatten(changes)
        checked = {k: validate_value(k, v) for k, v in changes.items()}
        if not allow_read_only:
            for key, value in checked.items():
                if SPECS[key].read_only and value != self._p[key]:
                    raise SceneError(
                        f"{key} = {_fmt(value)} cannot be changed while running: "
                        f"it is read-only (a change needs a restart)"
                    )
        return Scene({**self._p, **checked})

    # access
    def __getitem__(self, key: str) -> Any:
        if key not in self._p:
            raise _unknown_key(key)
        return copy.copy(self._p[key])

    def get(self, key: str, default: Any = None) -> Any:
        """``scene[key]``, or ``default`` for an unknown key."""
        return copy.copy(self._p[key]) if key in self._p else default

    def __contains__(self, key: object) -> bool:
        return key in self._p

    def __iter__(self) -> Iterator[str]:
        return iter(self._p)

    def __len__(self) -> int:
        return len(self._p)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Scene) and self._p == other._p

    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        changed = {k: v for k, v in self._p.items() if v != SPECS[k].default}
        return f"Scene({changed!r})"

    def changed_keys(self, other: "Scene") -> list[str]:
        """Keys whose value differs between this scene and ``other``, in SPECS order."""
        return [k for k in self._p if self._p[k] != other._p[k]]

    def as_flat_dict(self) -> dict[str, Any]:
        """All parameters as {dotted key: value} (a deep copy, SPECS order)."""
        return copy.deepcopy(self._p)

    def as_nested_dict(self) -> dict[str, Any]:
        """The ``{'tsm_sim': {'ros__parameters': {group: {...}}}}`` form of a parameter file."""
        root: dict[str, Any] = {}
        for key, value in self._p.items():
            *groups, name = key.split(".")
            node = root
            for g in groups:
                node = node.setdefault(g, {})
            node[name] = copy.deepcopy(value)
        return {NODE_NAME: {"ros__parameters": root}}

    def to_yaml(self, path: str | os.PathLike | None = None) -> str:
        """Write the scene as a ROS 2 parameter file (arrays in flow style) and return the text.

        Args:
            path: file to write; None only returns the text.
        """
        text = "# tsm_sim scene written by tsm_sim.scene.Scene.to_yaml\n" + yaml.dump(
            self.as_nested_dict(), Dumper=_Dumper, sort_keys=False, default_flow_style=False, width=100
        )
        if path is not None:
            with open(path, "w", encoding="utf-8") as f:
                f.write(text)
        return text

    # derived values
    def radii_per_level(self) -> list[float]:
        """Vessel radius R_k [m] of each level, level 1 first (a single radius is repeated)."""
        r = self._p["geometry.radius_m"]
        return list(r) * self._p["geometry.levels"] if len(r) == 1 else list(r)


def parse_set_argument(text: str) -> tuple[str, Any]:
    """Split a ``--set key=value`` argument; the value is read as YAML, as a scene file would hold it
    (``yaml.safe_load`` rules, plus ``1e5`` read as a double as ROS 2 does).

    ``machine.speed_rpm=80.0`` gives a float, ``=80`` an int, ``=[1.0, 2.0]`` a list,
    ``=true`` a bool. The value is not validated here.

    Raises:
        SceneError: no '=', an empty key, or a value that is not valid YAML.
    """
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep:
        raise SceneError(f"--set {text!r} has no '=': write key=value, e.g. machine.speed_rpm=80.0")
    if not key:
        raise SceneError(f"--set {text!r} has no key before '=': write key=value")
    try:
        value = yaml.load(raw, Loader=_StrictLoader) if raw.strip() else None
    except (yaml.YAMLError, ValueError, OverflowError, RecursionError) as exc:
        problem = getattr(exc, "problem", None) or str(exc) or type(exc).__name__
        raise SceneError(f"--set {key} = {raw!r} is not a valid YAML value: {' '.join(str(problem).split())}") from None
    if value is None:
        raise SceneError(f"--set {key} has no value after '=': write {key}=VALUE")
    return key, value


__all__ = ["SceneError", "ParamSpec", "SPECS", "KINDS", "NODE_NAME", "Scene", "validate_value", "parse_set_argument"]
