"""Tests of tsm_sim.scene: defaults, config files, strict ROS-like types, cross-field checks."""

import math
from pathlib import Path

import numpy as np
import pytest

from tsm_sim.scene import SPECS, ParamSpec, Scene, SceneError, parse_set_argument, validate_value

CONFIG = Path(__file__).resolve().parents[1] / "config"
CONFIG_FILES = ["paper_continuous.yaml", "paper_batch.yaml", "stepped.yaml", "two_spheres.yaml"]

# The scene parameters, written out independently of tsm_sim.scene: key -> (kind, default, lo, hi).
TABLE = {
    "machine.speed_rpm": ("double", 50.0, 0.0, 300.0),
    "machine.alpha_deg": ("double", 1.0, 0.0, 5.0),
    "machine.beta_deg": ("double", 0.65, 0.0, 5.0),
    "machine.eccentricity_m": ("double", 0.04, 0.0, 0.3),
    "machine.plate_u_m": ("double", 0.15, 0.0, 1.0),
    "machine.plate_e_m": ("double", 0.10, 0.0, 1.0),
    "machine.ramp_time_s": ("double", 0.5, 0.0, 10.0),
    "machine.speed_ramp_time_s": ("double", 0.5, 0.0, 60.0),
    "machine.phase0_rad": ("double", 0.0, -6.2832, 6.2832),
    "machine.motion": ("string", "tumbling", None, None),
    "geometry.levels": ("integer", 5, 2, 10),
    "geometry.radius_m": ("double_array", [0.8], 0.1, 3.0),
    "geometry.base_height_m": ("double", 0.05, 0.0, 1.0),
    "geometry.level_height_m": ("double", 0.20, 0.05, 2.0),
    "geometry.inlet_radius_m": ("double", 0.10, 0.02, 1.0),
    "geometry.inlet_tube_height_m": ("double", 0.3, 0.0, 2.0),
    "geometry.outlets_per_level": ("integer", 2, 1, 8),
    "geometry.outlet_width_deg": ("double", 20.0, 1.0, 90.0),
    "geometry.outlet_height_m": ("double", 0.06, 0.01, 1.0),
    "geometry.shape": ("string", "cylinder", None, None),
    "geometry.box_m": ("double_array", [0.34, 0.34, 1.2], 0.001, 100.0),
    "mesh.model": ("string", "reduced_hole", None, None),
    "mesh.clearance_ratio": ("double", 0.8, 0.0, 0.999),
    "mesh.half_width_mm": ("double_array", [11.0, 13.0, 15.0, 17.0], 1.0, 200.0),
    "mesh.w_over_g": ("double", 1.0, 0.1, 10.0),
    "particles.density": ("double", 2500.0, 100.0, 20000.0),
    "particles.radii_mm": ("double_array", [10.0, 12.0, 14.0, 16.0, 18.0], 1.0, 100.0),
    "particles.counts": ("integer_array", [1210, 832, 611, 467, 363], 0, 1000000),
    "particles.initial": ("double_array", [], None, None),
    "feed.mode": ("string", "continuous", None, None),
    "feed.rate": ("double", 147.0, 0.1, 10000.0),
    "feed.rate_from_nozzle": ("bool", False, None, None),
    "feed.nozzle_radius_mm": ("double", 30.0, 5.0, 500.0),
    "feed.drop_height_m": ("double", 0.2, 0.0, 5.0),
    "feed.nozzle_gap_m": ("double", 0.05, 0.0, 2.0),
    "contact.particle.stiffness": ("double", 1.0e5, 1.0, 1.0e10),
    "contact.particle.restitution": ("double", 0.8, 0.01, 1.0),
    "contact.particle.friction": ("double", 0.3, 0.0, 2.0),
    "contact.wall.stiffness": ("double", 1.0e5, 1.0, 1.0e10),
    "contact.wall.restitution": ("double", 0.8, 0.01, 1.0),
    "contact.wall.friction": ("double", 0.3, 0.0, 2.0),
    "contact.slip_speed": ("double", 0.01, 1e-6, 1.0),
    "contact.limit_force": ("bool", False, None, None),
    "contact.auto_stiffness": ("bool", True, None, None),
    "contact.exact_restitution": ("bool", True, None, None),
    "solver.integrator": ("string", "velocity_verlet", None, None),
    "solver.dt": ("double", 0.0, 0.0, 0.01),
    "solver.dt_divisor": ("double", 10.0, 10.0, 1000.0),
    "solver.skin_ratio": ("double", 1.6, 0.01, 5.0),
    "solver.gravity": ("double", 9.81, 0.0, 100.0),
    "solver.duration_s": ("double", 15.0, 0.0, 1e6),
    "solver.report_interval_s": ("double", 0.1, 0.001, 100.0),
    "solver.window_s": ("double", 5.0, 0.1, 1000.0),
    "solver.counting": ("string", "levels", None, None),
    "solver.seed": ("integer", 1, 0, 2**31 - 1),
    "solver.real_time_factor": ("double", 0.0, 0.0, 100.0),
    "publish.pose_rate_hz": ("double", 30.0, 0.0, 1000.0),
    "publish.counts_rate_hz": ("double", 10.0, 0.0, 1000.0),
    "publish.particles_rate_hz": ("double", 10.0, 0.0, 1000.0),
    "publish.markers_rate_hz": ("double", 0.0, 0.0, 1000.0),
    "publish.clock": ("bool", True, None, None),
    "publish.frame_prefix": ("string", "", None, None),
    "publish.particles_reliability": ("string", "reliable", None, None),
    "security.lock": ("bool", False, None, None),
    "security.writable": ("string", "", None, None),
}


def write(tmp_path, text, name="scene.yaml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def raises(match_parts, fn, *args, **kwargs):
    """Call fn, expect a one-line SceneError containing every string in match_parts."""
    with pytest.raises(SceneError) as info:
        fn(*args, **kwargs)
    msg = str(info.value)
    assert "\n" not in msg, msg
    for part in match_parts:
        assert part in msg, f"{part!r} not in {msg!r}"
    return msg


# ----------------------------------------------------------------------------- specs and defaults


def test_specs_match_the_table_in_order():
    assert list(SPECS) == list(TABLE)
    for key, (kind, default, lo, hi) in TABLE.items():
        spec = SPECS[key]
        assert isinstance(spec, ParamSpec) and spec.key == key
        assert (spec.kind, spec.default, spec.lo, spec.hi) == (kind, default, lo, hi), key
        assert type(spec.default) is type(default)
        assert spec.description


def test_read_only_keys():
    ro = {k for k, s in SPECS.items() if s.read_only}
    expected = {k for k in SPECS if k.startswith(("geometry.", "particles."))}
    expected |= {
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
    }
    assert ro == expected


def test_choices_and_units():
    assert SPECS["mesh.model"].choices == ("reduced_hole", "geometric")
    assert SPECS["feed.mode"].choices == ("continuous", "batch", "none")
    assert SPECS["solver.integrator"].choices == ("velocity_verlet", "position_verlet")
    assert SPECS["machine.speed_rpm"].unit == "rpm"
    assert "[rpm]" in SPECS["machine.speed_rpm"].description


def test_defaults_scene():
    scene = Scene.defaults()
    assert scene.as_flat_dict() == {k: v[1] for k, v in TABLE.items()}
    assert scene["machine.speed_rpm"] == 50.0
    assert scene.get("no.such_key", 7) == 7
    assert scene.radii_per_level() == [0.8] * 5
    assert sum(scene["particles.counts"]) == 3483


# ----------------------------------------------------------------------------- config files


@pytest.mark.parametrize("name", CONFIG_FILES)
def test_config_file_loads_and_round_trips(name, tmp_path):
    scene = Scene.from_file(CONFIG / name)
    out = tmp_path / name
    scene.to_yaml(out)
    again = Scene.from_file(out)
    assert again.as_flat_dict() == scene.as_flat_dict()
    assert again == scene
    assert Scene.from_dict(scene.as_nested_dict()) == scene
    assert Scene.from_dict(scene.as_flat_dict()) == scene


def test_config_contents():
    defaults = Scene.defaults()
    assert Scene.from_file(CONFIG / "paper_continuous.yaml") == defaults
    batch = Scene.from_file(CONFIG / "paper_batch.yaml")
    assert batch.changed_keys(defaults) == ["feed.mode"] and batch["feed.mode"] == "batch"
    stepped = Scene.from_file(CONFIG / "stepped.yaml")
    assert stepped.changed_keys(defaults) == ["geometry.radius_m"]
    assert stepped.radii_per_level() == [0.8, 0.75, 0.7, 0.65, 0.6]
    two = Scene.from_file(CONFIG / "two_spheres.yaml")
    assert two["feed.mode"] == "none" and two["solver.duration_s"] == 0.5
    for key in ("machine.speed_rpm", "machine.alpha_deg", "machine.beta_deg", "machine.eccentricity_m"):
        assert two[key] == 0.0
    p = np.array(two["particles.initial"]).reshape(-1, 7)
    assert p.shape == (2, 7)
    np.testing.assert_allclose(p[:, 6], 0.01)
    np.testing.assert_allclose(p[:, 2], two["geometry.base_height_m"] + 0.01)
    assert math.isclose(np.linalg.norm(p[0, :3] - p[1, :3]), 0.1)
    closing = -np.dot(p[1, 3:6] - p[0, 3:6], p[1, :3] - p[0, :3]) / 0.1
    assert math.isclose(closing, 0.5)


def test_overrides_and_dotted_keys_in_file(tmp_path):
    path = write(
        tmp_path,
        "tsm_sim:\n  ros__parameters:\n    machine.speed_rpm: 80.0\n    contact:\n      particle.stiffness: 1.0e6\n",
    )
    scene = Scene.from_file(path, overrides={"feed.rate": 10.0})
    assert scene["machine.speed_rpm"] == 80.0
    assert scene["contact.particle.stiffness"] == 1.0e6  # 1.0e6 is a double (as in ROS 2)
    assert scene["feed.rate"] == 10.0
    raises(["machine.speed_rpm = 80", "write 80.0"], Scene.from_file, path, overrides={"machine.speed_rpm": 80})


# ----------------------------------------------------------------------------- value errors


@pytest.mark.parametrize(
    "key, value, parts",
    [
        ("machine.speed_rpm", 80, ["machine.speed_rpm = 80", "type integer", "double", "write 80.0"]),
        ("machine.speed_rpm", True, ["machine.speed_rpm = True", "type bool"]),
        ("machine.speed_rpm", "fast", ["machine.speed_rpm = 'fast'", "type string", "double"]),
        ("geometry.levels", 5.0, ["geometry.levels = 5.0", "type double", "integer", "write 5"]),
        ("geometry.levels", True, ["geometry.levels = True", "type bool", "integer"]),
        ("feed.rate_from_nozzle", 1, ["feed.rate_from_nozzle = 1", "type integer", "bool"]),
        ("mesh.model", 3, ["mesh.model = 3", "string"]),
        ("machine.speed_rpm", 400.0, ["machine.speed_rpm = 400.0", "out of range", "0.0 .. 300.0 rpm"]),
        ("geometry.levels", 11, ["geometry.levels = 11", "out of range", "2 .. 10"]),
        ("machine.speed_rpm", float("nan"), ["machine.speed_rpm = nan", "NaN is not allowed"]),
        ("machine.speed_rpm", float("inf"), ["machine.speed_rpm = inf", "infinity is not allowed"]),
        ("machine.alpha_deg", -math.inf, ["machine.alpha_deg = -inf", "infinity is not allowed"]),
        ("mesh.model", "exact", ["mesh.model = 'exact'", "reduced_hole, geometric"]),
        ("feed.mode", "Batch", ["feed.mode = 'Batch'", "continuous, batch, none"]),
        (
            "geometry.radius_m",
            [0.8, 5.0],
            ["geometry.radius_m = [0.8, 5.0]", "element 1 = 5.0", "out of range", "0.1 .. 3.0 m"],
        ),
        ("geometry.radius_m", [0.8, 1], ["element 1 = 1", "type integer", "write 1.0"]),
        ("geometry.radius_m", [float("nan")], ["geometry.radius_m", "NaN is not allowed"]),
        ("geometry.radius_m", 0.8, ["geometry.radius_m = 0.8", "double_array", "write [0.8]"]),
        ("geometry.radius_m", [], ["geometry.radius_m = []", "0 values"]),
        ("particles.counts", [10, 2.0], ["particles.counts", "element 1 = 2.0", "integer"]),
        ("particles.initial", [0.0] * 6, ["particles.initial", "6 values", "multiple of 7"]),
        ("particles.initial", [0.0] * 7, ["particles.initial", "element 6 = 0.0", "radius", "> 0"]),
        ("particles.initial", [0.0] * 6 + [math.inf], ["particles.initial", "infinity is not allowed"]),
    ],
)
def test_bad_values(key, value, parts):
    raises(parts, validate_value, key, value)
    raises(parts, Scene.defaults().with_changes, {key: value})


def test_unknown_key_suggests_closest():
    raises(
        ["unknown key 'machine.sped_rpm'", "did you mean 'machine.speed_rpm'?"],
        validate_value,
        "machine.sped_rpm",
        50.0,
    )
    raises(
        ["unknown key 'contact.particle.stifness'", "'contact.particle.stiffness'"],
        Scene.from_dict,
        {"contact": {"particle": {"stifness": 1.0e5}}},
    )
    raises(["unknown key 'bogus'"], Scene.from_dict, {"bogus": 1.0})


def test_validate_value_normalises():
    assert validate_value("geometry.radius_m", (0.8, 0.7)) == [0.8, 0.7]
    v = validate_value("geometry.radius_m", np.array([0.8, 0.7]))
    assert v == [0.8, 0.7] and all(type(x) is float for x in v)
    assert type(validate_value("machine.speed_rpm", np.float64(3.0))) is float
    assert type(validate_value("geometry.levels", np.int64(4))) is int
    assert validate_value("particles.counts", np.array([1, 2])) == [1, 2]
    assert validate_value("feed.rate_from_nozzle", np.bool_(True)) is True


# ----------------------------------------------------------------------------- cross-field checks


@pytest.mark.parametrize(
    "changes, parts",
    [
        ({"geometry.radius_m": [0.8, 0.7]}, ["geometry.radius_m", "geometry.levels = 5"]),
        ({"geometry.levels": 4}, ["mesh.half_width_mm", "geometry.levels = 4", "needs 3"]),
        ({"mesh.half_width_mm": [11.0, 15.0, 13.0, 17.0]}, ["mesh.half_width_mm", "strictly increasing"]),
        ({"particles.counts": [1, 2]}, ["particles.radii_mm", "particles.counts"]),
        ({"geometry.outlet_height_m": 0.2}, ["geometry.outlet_height_m = 0.2", "geometry.level_height_m = 0.2"]),
        ({"geometry.inlet_radius_m": 0.8}, ["geometry.inlet_radius_m = 0.8", "geometry.radius_m"]),
        ({"feed.nozzle_radius_mm": 18.0}, ["feed.nozzle_radius_mm = 18.0", "particles.radii_mm = 18.0"]),
        ({"geometry.shape": "box"}, ["geometry.shape = 'box'", "feed.mode = 'none'", "'continuous'"]),
        ({"geometry.box_m": [0.3, 0.3]}, ["geometry.box_m", "2 values", "allowed length 3 .. 3"]),
    ],
)
def test_cross_field_checks(changes, parts):
    raises(parts, Scene.defaults().with_changes, changes)


def test_cross_field_consistent_change_is_accepted():
    scene = Scene.defaults().with_changes(
        {"geometry.levels": 3, "mesh.half_width_mm": [12.0, 16.0], "geometry.radius_m": [0.9, 0.8, 0.7]}
    )
    assert scene.radii_per_level() == [0.9, 0.8, 0.7]
    assert (
        Scene.defaults().with_changes({"geometry.levels": 3, "mesh.half_width_mm": [12.0, 16.0]}).radii_per_level()
        == [0.8] * 3
    )


def test_with_changes_leaves_original_unchanged():
    scene = Scene.defaults()
    before = scene.as_flat_dict()
    changed = scene.with_changes({"machine.speed_rpm": 80.0, "geometry.radius_m": [0.7]})
    assert changed["machine.speed_rpm"] == 80.0 and changed["geometry.radius_m"] == [0.7]
    assert scene.as_flat_dict() == before
    with pytest.raises(SceneError):
        scene.with_changes({"machine.speed_rpm": 80.0, "feed.rate": -1.0})
    assert scene.as_flat_dict() == before
    scene["geometry.radius_m"].append(1.0)  # a copy: the scene cannot be mutated from outside
    assert scene["geometry.radius_m"] == [0.8]


def test_read_only_refused_when_asked():
    scene = Scene.defaults()
    raises(
        ["geometry.levels = 4", "read-only"],
        scene.with_changes,
        {"geometry.levels": 4, "mesh.half_width_mm": [1.0, 2.0, 3.0]},
        allow_read_only=False,
    )
    assert (
        scene.with_changes({"machine.speed_rpm": 10.0, "geometry.levels": 5}, allow_read_only=False)[
            "machine.speed_rpm"
        ]
        == 10.0
    )


# ----------------------------------------------------------------------------- file errors


def test_missing_file(tmp_path):
    raises(["nope.yaml", "does not exist"], Scene.from_file, tmp_path / "nope.yaml")


def test_yaml_syntax_error_names_line_and_column(tmp_path):
    path = write(
        tmp_path, "tsm_sim:\n  ros__parameters:\n    machine:\n      speed_rpm: [50.0\n    feed:\n      rate: 1.0\n"
    )
    msg = raises([str(path), "YAML syntax error"], Scene.from_file, path)
    assert f"{path}:" in msg and any(f":{n}:" in msg for n in range(1, 8))


def test_duplicate_key(tmp_path):
    path = write(tmp_path, "tsm_sim:\n  ros__parameters:\n    machine:\n      speed_rpm: 1.0\n      speed_rpm: 2.0\n")
    raises([str(path), "duplicate key 'speed_rpm'"], Scene.from_file, path)


@pytest.mark.parametrize(
    "text",
    [
        "machine:\n  speed_rpm: 50.0\n",
        "tsm_sim:\n  machine:\n    speed_rpm: 50.0\n",
        "other_node:\n  ros__parameters: {}\n",
        "- 1\n- 2\n",
        "",
    ],
)
def test_wrong_top_level(tmp_path, text):
    raises(["tsm_sim:", "ros__parameters"], Scene.from_file, write(tmp_path, text))


def test_group_not_a_mapping(tmp_path):
    path = write(tmp_path, "tsm_sim:\n  ros__parameters:\n    machine: 5.0\n")
    raises(["group 'machine' = 5.0", "mapping"], Scene.from_file, path)


def test_bad_value_in_file_names_file_and_key(tmp_path):
    path = write(tmp_path, "tsm_sim:\n  ros__parameters:\n    machine:\n      speed_rpm: 80\n")
    raises([str(path), "machine.speed_rpm = 80", "write 80.0"], Scene.from_file, path)
    path = write(tmp_path, "tsm_sim:\n  ros__parameters:\n    machine:\n      sped_rpm: 80.0\n")
    raises([str(path), "'machine.sped_rpm'", "did you mean 'machine.speed_rpm'"], Scene.from_file, path)
    path = write(tmp_path, "tsm_sim:\n  ros__parameters:\n    machine:\n      speed_rpm: .nan\n")
    raises([str(path), "NaN is not allowed"], Scene.from_file, path)


def test_empty_parameters_give_defaults(tmp_path):
    path = write(tmp_path, "/**:\n  ros__parameters: {}\n")
    assert Scene.from_file(path) == Scene.defaults()


# ----------------------------------------------------------------------------- --set


def test_parse_set_argument():
    assert parse_set_argument("machine.speed_rpm=80.0") == ("machine.speed_rpm", 80.0)
    key, value = parse_set_argument("machine.speed_rpm=80")
    assert value == 80 and type(value) is int
    assert parse_set_argument("geometry.radius_m=[1.0, 2.0]") == ("geometry.radius_m", [1.0, 2.0])
    assert parse_set_argument(" feed.mode = batch") == ("feed.mode", "batch")
    assert parse_set_argument("feed.rate_from_nozzle=true") == ("feed.rate_from_nozzle", True)
    assert parse_set_argument("contact.wall.stiffness=1e6") == ("contact.wall.stiffness", 1.0e6)
    raises(["no '='"], parse_set_argument, "machine.speed_rpm")
    raises(["no value"], parse_set_argument, "machine.speed_rpm=")
    raises(["not a valid YAML value"], parse_set_argument, "geometry.radius_m=[1.0, 2.0")
    key, value = parse_set_argument("machine.speed_rpm=80")
    raises(["machine.speed_rpm = 80", "write 80.0"], Scene.defaults().with_changes, {key: value})
