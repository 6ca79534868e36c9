"""Bad input to the config layer: every malformed config raises ``ConfigError`` naming its key.

The cases start from shipped, valid configs (``configs/simulate/*.toml`` read as dicts) and break
one thing each. Choices must also list their allowed values. The CLI must reject a bad config
before anything is traced or compiled (counted with ``jax.monitoring``). Hypothesis mutates the
valid configs and gain tables at random and checks that every surely-invalid mutation is rejected
with a ``ConfigError`` (never another exception type, never a silent default).
"""

from __future__ import annotations

import copy
import datetime
import math
import tomllib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from quadjax import cli
from quadjax.io import toml_text
from quadjax.config import (
    COLUMNS,
    CONFIG_DIR,
    CONTROLLERS,
    MAX_STEPS,
    PART_KINDS,
    REFERENCE_KINDS,
    ConfigError,
    Experiment,
    gains_to_table,
    load_gains_file,
    load_preset,
    load_scenario,
    load_simulate,
    parse_gains,
    parse_simulate,
    scenario_names,
    write_gains_file,
)
from quadjax.control import ATTITUDE_DERIVATIVES, GAIN_NAMES, K_ESTIMATES, Gains
from quadjax.disturbances import AXES
from conftest import CompileCounter

SIMULATE_DIR = CONFIG_DIR / "simulate"
SCENARIOS = ("ellipse", "ellipse_d6", "hover_d1", "hover_d2", "hover_d3", "hover_d4", "hover_d5", "hover_d6", "spiral", "spiral_d6")


def _read(path) -> dict:
    with open(path, "rb") as f:
        return tomllib.load(f)


# Two valid bases: a named scenario with every section spelled out, and an inline scenario
# (reference, disturbance parts) that exposes the scenario tables to mutation.
HOVER = _read(SIMULATE_DIR / "iaibsmc_hover_d6.toml")
CUSTOM = _read(SIMULATE_DIR / "custom_wind_gust.toml")
BASES = {"hover": HOVER, "custom": CUSTOM}
PRESET_TABLES = {(c, col): _read(CONFIG_DIR / "presets" / f"{c.lower()}.toml")[col] for c in CONTROLLERS for col in COLUMNS}


def parse(table: dict) -> Experiment:
    return parse_simulate(table, SIMULATE_DIR)


def dotted(path) -> str:
    """('scenario', 'disturbance', 'parts', 0, 'std') -> 'scenario.disturbance.parts[0].std'."""
    out = ""
    for part in path:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else part)
    return out


def get(table, path):
    for part in path:
        table = table[part]
    return table


def with_value(base: dict, path, value) -> dict:
    """A copy of ``base`` with ``value`` at ``path`` (missing tables on the way are created)."""
    table = copy.deepcopy(base)
    inner = table
    for part in path[:-1]:
        inner = inner.setdefault(part, {}) if isinstance(inner, dict) else inner[part]
    inner[path[-1]] = value
    return table


def without(base: dict, path) -> dict:
    table = copy.deepcopy(base)
    del get(table, path[:-1])[path[-1]]
    return table


def edit(base: dict, **sections) -> dict:
    """Update (or create) top-level tables: edit(HOVER, integration={"dt": 0}) changes only dt."""
    table = copy.deepcopy(base)
    for name, values in sections.items():
        if isinstance(values, dict):
            table.setdefault(name, {}).update(values)
        else:
            table[name] = values
    return table


def assert_rejected(table: dict, *fragments: str) -> str:
    with pytest.raises(ConfigError) as info:
        parse(table)
    message = str(info.value)
    assert "\n" not in message, message  # the CLI prints it as one line
    for fragment in fragments:
        assert fragment in message, f"{fragment!r} not in {message!r}"
    return message


def assert_valid_experiment(exp: Experiment) -> None:
    """What every parsed Experiment must satisfy, whatever defaults filled it in."""
    assert isinstance(exp, Experiment)
    dt = float(exp.timing.dt)
    n = exp.options.n_steps
    horizon = n * dt
    assert 1 <= n <= MAX_STEPS and dt > 0
    assert exp.options.save_every >= 0 and (exp.options.save_every == 0 or n % exp.options.save_every == 0)
    assert 0 <= exp.seed < 2**32
    for window in exp.timing.windows:
        start, end = (float(v) for v in window)
        assert 0 <= start < end <= horizon * (1 + 1e-6) + 1e-6
    for leaf in jax.tree_util.tree_leaves((exp.gains, exp.scenario.scenario)):
        assert bool(jnp.all(jnp.isfinite(leaf)))
    assert bool(jnp.all(exp.gains.c_i > 0)) and float(exp.gains.delta) > 0
    assert all(bool(jnp.all(getattr(exp.gains, n) >= 0)) for n in GAIN_NAMES)


# --- valid configs parse ------------------------------------------------------------------------


@pytest.mark.parametrize("path", sorted(SIMULATE_DIR.glob("*.toml")), ids=lambda p: p.stem)
def test_shipped_simulate_configs_parse(path):
    exp = load_simulate(path)
    assert_valid_experiment(exp)
    table = _read(path)
    assert exp.seed == table.get("seeds", [0])[0]
    assert exp.label == table["controller"]["preset"]


def test_hover_config_values_reach_the_experiment():
    exp = parse(HOVER)
    assert exp.scenario.name == "hover_d6"
    assert exp.options.n_steps == 40_000 and exp.options.save_every == 10
    assert float(exp.timing.dt) == pytest.approx(1e-3)
    np.testing.assert_allclose(exp.timing.windows.mse, [20.0, 30.0])
    np.testing.assert_allclose(exp.timing.windows.step, [0.0, 20.0])
    assert exp.options.controller.k_estimate == "measured"
    assert exp.options.controller.tilt_limit == pytest.approx(math.pi / 2)
    np.testing.assert_allclose(exp.gains.epsilon, [3, 3, 4, 4, 4, 4])


def test_scenario_names_are_the_shipped_ten():
    assert scenario_names() == SCENARIOS


@pytest.mark.parametrize("name", SCENARIOS)
def test_every_scenario_parses(name):
    spec = load_scenario(name)
    assert spec.name == name and spec.horizon > 0 and spec.description
    sc = spec.scenario
    assert sc.initial_position.shape == (6,) and sc.initial_velocity.shape == (6,)
    for field in sc.reference:
        assert field.shape == (4,)
    for leaf in jax.tree_util.tree_leaves(sc):
        assert bool(jnp.all(jnp.isfinite(leaf)))
    # A scenario run with its own horizon and windows is a valid simulate config.
    assert_valid_experiment(parse({"controller": {"preset": "IAIBSMC"}, "scenario": name, "integration": {"save_every": 0}}))


@pytest.mark.parametrize("column", COLUMNS)
@pytest.mark.parametrize("controller", CONTROLLERS)
def test_every_preset_column_parses(controller, column):
    gains = load_preset(controller, column)
    assert isinstance(gains, Gains)
    for name in GAIN_NAMES:
        value = getattr(gains, name)
        assert value.shape == (() if name == "delta" else (6,))
        assert bool(jnp.all(jnp.isfinite(value))) and bool(jnp.all(value >= 0))
    assert bool(jnp.all(gains.c_i > 0)) and float(gains.delta) > 0


def test_preset_values_are_table_ii():
    g = load_preset("IAIBSMC", "hover")
    np.testing.assert_allclose(g.k, [1, 1, 20, 20, 20, 20])
    assert float(g.delta) == pytest.approx(0.05)


@pytest.mark.parametrize("column", COLUMNS)
@pytest.mark.parametrize("controller", CONTROLLERS)
def test_gains_file_round_trip(tmp_path, controller, column):
    gains = load_preset(controller, column)
    path = tmp_path / f"{controller}_{column}.toml"
    write_gains_file(path, gains, comment=f"{controller} {column}\nsecond comment line")
    back = load_gains_file(path)
    for name in GAIN_NAMES:
        np.testing.assert_array_equal(np.asarray(getattr(back, name)), np.asarray(getattr(gains, name)))
    # and a simulate config can use the file in place of the preset
    exp = parse(with_value(HOVER, ("controller",), {"gains_file": str(path)}))
    assert exp.label == path.stem
    np.testing.assert_array_equal(np.asarray(exp.gains.k), np.asarray(gains.k))


def test_gains_file_relative_to_the_config(tmp_path):
    write_gains_file(tmp_path / "mine.toml", load_preset("AIBC", "tracking"))
    cfg = tmp_path / "sim.toml"
    cfg.write_text('scenario = "hover_d1"\n[controller]\ngains_file = "mine.toml"\n')
    assert load_simulate(cfg).label == "mine"


# --- malformed simulate configs: one parametrized case per kind of mistake ----------------------

PART_PATH = ("scenario", "disturbance", "parts")
CASES = {
    # unknown keys, in every table; the message lists what is allowed
    "unknown top-level key": (with_value(HOVER, ("colour",), "red"), "'colour'", "allowed keys", "controller"),
    "unknown integration key": (with_value(HOVER, ("integration", "substeps"), 4), "integration.substeps", "dt", "save_every"),
    "misspelt option": (with_value(HOVER, ("options", "k_estmate"), "oracle"), "options.k_estmate", "k_estimate"),
    "unknown controller key": (with_value(HOVER, ("controller", "gains"), {}), "controller.gains", "gains_file", "preset"),
    "unknown metrics key": (with_value(HOVER, ("metrics", "mse"), [0, 1]), "metrics.mse", "mse_window"),
    "unknown output key": (with_value(HOVER, ("output", "path"), "x"), "output.path", "dir"),
    "unknown reference key": (with_value(CUSTOM, ("scenario", "reference", "radius"), 2.0), "scenario.reference.radius"),
    "hover key on an ellipse": (with_value(CUSTOM, ("scenario", "reference", "target"), [1, 0, 0]), "scenario.reference.target", "kind"),
    "unknown part key": (with_value(CUSTOM, (*PART_PATH, 0, "sigma"), 1.0), "scenario.disturbance.parts[0].sigma", "amplitude", "width"),
    "noise key on a pulse": (with_value(CUSTOM, (*PART_PATH, 0, "std"), 1.0), "scenario.disturbance.parts[0].std"),
    "unknown disturbance key": (with_value(CUSTOM, ("scenario", "disturbance", "gust"), 1.0), "scenario.disturbance.gust", "parts"),
    "unknown initial key": (with_value(CUSTOM, ("scenario", "initial"), {"attitude": [0, 0, 0]}), "scenario.initial.attitude", "position"),
    "name beside an inline scenario": (with_value(HOVER, ("scenario",), {"name": "hover_d6", "horizon": 10.0}), "scenario.name", "horizon"),
    # missing fields
    "no controller": (without(HOVER, ("controller",)), "'controller'"),
    "no scenario": (without(HOVER, ("scenario",)), "'scenario'"),
    "empty controller": (with_value(HOVER, ("controller",), {}), "controller", "preset", "gains_file", "IAIBSMC"),
    "inline scenario without reference": (without(CUSTOM, ("scenario", "reference")), "scenario.reference"),
    "reference without kind": (without(CUSTOM, ("scenario", "reference", "kind")), "scenario.reference.kind", "hover, ellipse, spiral, custom"),
    "part without kind": (without(CUSTOM, (*PART_PATH, 1, "kind")), "scenario.disturbance.parts[1].kind", "pulse, step, sine, noise"),
    "part without axis": (without(CUSTOM, (*PART_PATH, 1, "axis")), "scenario.disturbance.parts[1].axis"),
    "pulse without width": (without(CUSTOM, (*PART_PATH, 0, "width")), "scenario.disturbance.parts[0].width"),
    "noise without std": (without(CUSTOM, (*PART_PATH, 1, "std")), "scenario.disturbance.parts[1].std"),
    # wrong types
    "dt as a string": (with_value(HOVER, ("integration", "dt"), "0.001"), "integration.dt", "number"),
    "dt as a boolean": (with_value(HOVER, ("integration", "dt"), True), "integration.dt", "number"),
    "dt as a list": (with_value(HOVER, ("integration", "dt"), [0.001]), "integration.dt"),
    "dt as a date": (with_value(HOVER, ("integration", "dt"), datetime.date(2024, 1, 1)), "integration.dt"),
    "seed as a float": (with_value(HOVER, ("seeds",), [1.5]), "seed", "integer"),
    "seed as a boolean": (with_value(HOVER, ("seeds",), [True]), "seed", "integer"),
    "save_every as a float": (with_value(HOVER, ("integration", "save_every"), 10.0), "integration.save_every", "integer"),
    # rotor_limits (a boolean) is gone: rotor limits are on when [limits] gives a rotor speed
    "rotor_limits of the old dialect": (with_value(HOVER, ("options", "rotor_limits"), True), "options.rotor_limits", "[limits]"),
    "rotor_limits in limits": (with_value(HOVER, ("limits", "rotor_limits"), "false"), "limits.rotor_limits", "[limits]"),
    "filter_frequency as a list": (with_value(HOVER, ("options", "filter_frequency"), [200.0]), "options.filter_frequency"),
    "tilt as a boolean": (with_value(HOVER, ("limits", "tilt_deg"), False), "limits.tilt_deg", "number"),
    "options not a table": (with_value(HOVER, ("options",), "fast"), "options must be a table"),
    "integration not a table": (with_value(HOVER, ("integration",), [0.001, 40.0]), "integration must be a table"),
    "scenario a number": (with_value(HOVER, ("scenario",), 6), "scenario"),
    "description a number": (with_value(CUSTOM, ("scenario", "description"), 5), "scenario.description", "string"),
    "output.dir a number": (with_value(HOVER, ("output", "dir"), 3), "output.dir"),
    "gains_file a number": (with_value(HOVER, ("controller",), {"gains_file": 3}), "controller.gains_file"),
    "parts a table": (with_value(CUSTOM, PART_PATH, {"kind": "noise", "axis": "x", "std": 1.0}), "scenario.disturbance.parts"),
    "part a number": (with_value(CUSTOM, (*PART_PATH, 0), 1.0), "scenario.disturbance.parts[0]", "table"),
    "amplitude a string": (with_value(CUSTOM, (*PART_PATH, 0, "amplitude"), "3"), "scenario.disturbance.parts[0].amplitude"),
    "amplitude a boolean": (with_value(CUSTOM, (*PART_PATH, 0, "amplitude"), True), "scenario.disturbance.parts[0].amplitude"),
    "constant holding a boolean": (with_value(CUSTOM, ("scenario", "disturbance", "constant"), [5, 5, True, 3, 4, 5]), "scenario.disturbance.constant"),
    "window holding a string": (with_value(HOVER, ("metrics", "mse_window"), [20.0, "30"]), "metrics.mse_window"),
    # lists of the wrong length
    "constant of length 3": (with_value(CUSTOM, ("scenario", "disturbance", "constant"), [5.0, 5.0, 5.0]), "scenario.disturbance.constant", "6"),
    "constant of length 7": (with_value(CUSTOM, ("scenario", "disturbance", "constant"), [5.0] * 7), "scenario.disturbance.constant", "6"),
    "initial position of length 5": (with_value(CUSTOM, ("scenario", "initial"), {"position": [0.0] * 5}), "scenario.initial.position", "6"),
    "hover target of length 2": (with_value(HOVER, ("scenario",), {"reference": {"kind": "hover", "target": [1.0, 0.0]}}), "scenario.reference.target", "3"),
    "window of length 1": (with_value(HOVER, ("metrics", "mse_window"), [20.0]), "metrics.mse_window", "2"),
    "window of length 3": (with_value(HOVER, ("metrics", "mse_window"), [20.0, 25.0, 30.0]), "metrics.mse_window", "2"),
    "window as one number": (with_value(HOVER, ("metrics", "mse_window"), 20.0), "metrics.mse_window"),
    # non-finite numbers
    "dt nan": (with_value(HOVER, ("integration", "dt"), math.nan), "integration.dt", "finite"),
    "dt inf": (with_value(HOVER, ("integration", "dt"), math.inf), "integration.dt", "finite"),
    "horizon inf": (with_value(HOVER, ("integration", "horizon"), math.inf), "integration.horizon", "finite"),
    "filter_damping nan": (with_value(HOVER, ("options", "filter_damping"), math.nan), "options.filter_damping", "finite"),
    "constant holding nan": (with_value(CUSTOM, ("scenario", "disturbance", "constant"), [5, 5, math.nan, 3, 4, 5]), "scenario.disturbance.constant", "finite"),
    "initial velocity -inf": (with_value(CUSTOM, ("scenario", "initial"), {"velocity": -math.inf}), "scenario.initial.velocity", "finite"),
    "amplitude overflowing float32": (with_value(CUSTOM, (*PART_PATH, 0, "amplitude"), 1e39), "scenario.disturbance.parts[0].amplitude", "finite"),
    # dt and horizon
    "dt zero": (with_value(HOVER, ("integration", "dt"), 0.0), "integration.dt", "> 0"),
    "dt negative": (with_value(HOVER, ("integration", "dt"), -1e-3), "integration.dt", "> 0"),
    "dt integer zero": (with_value(HOVER, ("integration", "dt"), 0), "integration.dt", "> 0"),
    "horizon zero": (with_value(HOVER, ("integration", "horizon"), 0.0), "integration.horizon", "> 0"),
    "horizon negative": (with_value(HOVER, ("integration", "horizon"), -40.0), "integration.horizon", "> 0"),
    "scenario horizon zero": (with_value(CUSTOM, ("scenario", "horizon"), 0.0), "scenario.horizon", "> 0"),
    "horizon not a multiple of dt": (with_value(HOVER, ("integration", "horizon"), 40.0005), "integration.horizon", "integration.dt"),
    "dt longer than the horizon": (with_value(HOVER, ("integration", "dt"), 50.0), "integration.horizon", "integration.dt"),
    "dt not dividing a horizon": (edit(HOVER, integration={"dt": 0.003, "save_every": 0}), "integration.horizon", "integration.dt"),
    "subnormal dt": (with_value(HOVER, ("integration", "dt"), 1e-310), "integration.dt", str(MAX_STEPS)),
    "save_every not dividing": (with_value(HOVER, ("integration", "save_every"), 7), "integration.save_every", "40000"),
    "save_every beyond the steps": (with_value(HOVER, ("integration", "save_every"), 80_000), "integration.save_every"),
    "save_every negative": (with_value(HOVER, ("integration", "save_every"), -10), "integration.save_every", ">= 0"),
    # metric windows
    "window past the horizon": (with_value(HOVER, ("metrics", "mse_window"), [20.0, 45.0]), "metrics.mse_window", "horizon (40.0 s)"),
    "window before zero": (with_value(HOVER, ("metrics", "step_window"), [-1.0, 20.0]), "metrics.step_window", "0 <= start"),
    "window reversed": (with_value(HOVER, ("metrics", "mse_window"), [30.0, 20.0]), "metrics.mse_window", "start < end"),
    "window empty": (with_value(HOVER, ("metrics", "mse_window"), [20.0, 20.0]), "metrics.mse_window"),
    "window without a step": (with_value(HOVER, ("metrics", "max_error_window"), [1.0, 1.0004]), "metrics.max_error_window", "dt"),
    "steady window past horizon": (with_value(HOVER, ("metrics", "steady_state_window"), [35.0, 40.5]), "metrics.steady_state_window"),
    "short horizon keeps the config windows": (with_value(HOVER, ("integration", "horizon"), 10.0), "metrics.mse_window", "horizon (10.0 s)"),
    "short horizon vs scenario windows": (
        without(with_value(HOVER, ("integration", "horizon"), 10.0), ("metrics",)),
        "scenario.metrics.mse_window", "set metrics.mse_window",
    ),
    "inline scenario window past its horizon": (with_value(CUSTOM, ("scenario", "metrics"), {"step_window": [0.0, 31.0]}), "scenario.metrics.step_window"),
    "step_axis unknown": (with_value(HOVER, ("metrics", "step_axis"), "w"), "metrics.step_axis", "x, y, z"),
    "step_axis an axis index": (with_value(HOVER, ("metrics", "step_axis"), 0), "metrics.step_axis", "x, y, z"),
    # names and choices
    "unknown preset": (with_value(HOVER, ("controller", "preset"), "PID"), "controller.preset", "AIBC, IAIBC, IAIIBC, IAIBSMC"),
    "preset in lower case": (with_value(HOVER, ("controller", "preset"), "iaibsmc"), "controller.preset", "IAIBSMC"),
    "unknown column": (with_value(HOVER, ("controller", "column"), "landing"), "controller.column", "hover, tracking"),
    "unknown scenario name": (with_value(HOVER, ("scenario",), ["hover_d9"]), "scenario", "hover_d1", "spiral_d6"),
    "unknown scenario string": (with_value(HOVER, ("scenario",), "hover_d9"), "scenario", "hover_d1"),
    "scenario.name of the old dialect": (with_value(HOVER, ("scenario",), {"name": "hover_d6"}), "scenario.name", 'scenario = "hover_d6"'),
    "two scenarios in a simulate config": (with_value(HOVER, ("scenario",), ["hover_d1", "hover_d6"]), "scenario", "exactly one"),
    "unknown k_estimate": (with_value(HOVER, ("options", "k_estimate"), "foo"), "options.k_estimate", "measured, oracle"),
    "unknown attitude_derivatives": (with_value(HOVER, ("options", "attitude_derivatives"), "exact"), "options.attitude_derivatives", "filter, zero"),
    "unknown reference kind": (with_value(CUSTOM, ("scenario", "reference", "kind"), "circle"), "scenario.reference.kind", "hover, ellipse, spiral, custom"),
    "unknown part kind": (with_value(CUSTOM, (*PART_PATH, 0, "kind"), "gust"), "scenario.disturbance.parts[0].kind", "pulse, step, sine, noise"),
    "unknown part axis": (with_value(CUSTOM, (*PART_PATH, 0, "axis"), "w"), "scenario.disturbance.parts[0].axis", "x, y, z, phi, theta, psi"),
    "part axis an index": (with_value(CUSTOM, (*PART_PATH, 0, "axis"), 1), "scenario.disturbance.parts[0].axis", "x, y, z, phi, theta, psi"),
    "duplicate part": (
        with_value(CUSTOM, PART_PATH, CUSTOM["scenario"]["disturbance"]["parts"] + [dict(CUSTOM["scenario"]["disturbance"]["parts"][1], std=2.0)]),
        "scenario.disturbance.parts[2]", "'noise'", "'z'",
    ),
    # controller options ranges
    "tilt zero": (with_value(HOVER, ("limits", "tilt_deg"), 0.0), "limits.tilt_deg", "> 0"),
    "tilt negative": (with_value(HOVER, ("limits", "tilt_deg"), -10.0), "limits.tilt_deg"),
    "tilt above 90": (with_value(HOVER, ("limits", "tilt_deg"), 90.5), "limits.tilt_deg", "(0, 90]"),
    "tilt in radians by mistake": (with_value(HOVER, ("limits", "tilt_deg"), 180.0), "limits.tilt_deg", "(0, 90]"),
    "tilt_limit_deg of the old dialect": (with_value(HOVER, ("options", "tilt_limit_deg"), 60.0), "options.tilt_limit_deg", "limits.tilt_deg"),
    "rotor speeds equal": (edit(HOVER, limits={"rotor_speed_min": 2000.0, "rotor_speed_max": 2000.0}), "limits.rotor_speed_min", "limits.rotor_speed_max"),
    "rotor speeds crossed": (edit(HOVER, limits={"rotor_speed_min": 500.0, "rotor_speed_max": 100.0}), "limits.rotor_speed_min", "limits.rotor_speed_max"),
    "rotor min above the default max": (edit(HOVER, limits={"rotor_speed_min": 5000.0}), "limits.rotor_speed_min", "limits.rotor_speed_max"),
    "rotor min negative": (edit(HOVER, limits={"rotor_speed_min": -1.0}), "limits.rotor_speed_min", ">= 0"),
    "rotor max zero": (edit(HOVER, limits={"rotor_speed_max": 0.0}), "limits.rotor_speed_max", "> 0"),
    "rotor speeds in options (old dialect)": (edit(HOVER, options={"rotor_speed_max": 2000.0}), "options.rotor_speed_max", "limits.rotor_speed_max"),
    "filter_frequency zero": (edit(HOVER, options={"filter_frequency": 0.0}), "options.filter_frequency", "> 0"),
    "filter_damping negative": (edit(HOVER, options={"filter_damping": -0.9}), "options.filter_damping", "> 0"),
    # disturbance values
    "noise std negative": (with_value(CUSTOM, (*PART_PATH, 1, "std"), -0.5), "scenario.disturbance.parts[1].std", ">= 0"),
    "pulse width zero": (with_value(CUSTOM, (*PART_PATH, 0, "width"), 0.0), "scenario.disturbance.parts[0].width", "> 0"),
    "pulse start negative": (with_value(CUSTOM, (*PART_PATH, 0, "start"), -1.0), "scenario.disturbance.parts[0].start", ">= 0"),
    "noise_hold zero": (with_value(CUSTOM, ("scenario", "disturbance", "noise_hold"), 0.0), "scenario.disturbance.noise_hold", "> 0"),
    "step time negative": (with_value(CUSTOM, PART_PATH, [{"kind": "step", "axis": "x", "amplitude": 1.0, "time": -2.0}]), "scenario.disturbance.parts[0].time"),
    "sine frequency negative": (with_value(CUSTOM, PART_PATH, [{"kind": "sine", "axis": "x", "amplitude": 1.0, "frequency": -1.0}]), "scenario.disturbance.parts[0].frequency"),
    # controller and seed
    "preset and gains_file": (edit(HOVER, controller={"gains_file": "g.toml"}), "controller", "exactly one of", "preset", "gains_file"),
    "gains_file missing": (with_value(HOVER, ("controller",), {"gains_file": "no_such_gains.toml"}), "no_such_gains.toml", "does not exist"),
    "column beside gains_file": (with_value(HOVER, ("controller",), {"gains_file": "g.toml", "column": "hover"}), "controller.column"),
    "seed negative": (with_value(HOVER, ("seeds",), [-1]), "seed", "[0, 4294967295]"),
    "seed beyond uint32": (with_value(HOVER, ("seeds",), [2**32]), "seed", "4294967295"),
    "seed of the old dialect": (with_value(HOVER, ("seed",), 3), "seed", "seeds = [N]"),
    "two seeds in a simulate config": (with_value(HOVER, ("seeds",), [0, 1]), "seeds", "one seed"),
}


@pytest.mark.parametrize("case", list(CASES), ids=list(CASES))
def test_malformed_config_is_rejected_naming_the_key(case):
    table, *fragments = CASES[case]
    assert_rejected(table, *fragments)


def test_cases_are_one_mutation_from_a_valid_base():
    # Guard the test data itself: the bases parse, so each case fails for its own mutation.
    assert_valid_experiment(parse(HOVER))
    assert_valid_experiment(parse(CUSTOM))


# --- deleting each key: required ones are named, optional ones take a valid default ---------------


def key_paths(table, path=()):
    """Every key (tables, leaves, and each table in an array of tables) as a path tuple."""
    for key, value in table.items():
        yield (*path, key)
        if isinstance(value, dict):
            yield from key_paths(value, (*path, key))
        elif isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
            for i, item in enumerate(value):
                yield (*path, key, i)
                yield from key_paths(item, (*path, key, i))


REQUIRED = {
    # path: what the message must name
    ("controller",): "'controller'",
    ("scenario",): "'scenario'",
    ("controller", "preset"): "preset",
    ("scenario", "name"): "scenario.reference",  # {} is an inline scenario without a reference
    ("scenario", "reference"): "scenario.reference",
    ("scenario", "reference", "kind"): "scenario.reference.kind",
}
PART_REQUIRED = {"kind", "axis", "amplitude", "start", "width", "time", "frequency", "std"}


def deletion_cases():
    for base_name, base in BASES.items():
        for path in key_paths(base):
            yield pytest.param(base_name, path, id=f"{base_name}:{dotted(path)}")


@pytest.mark.parametrize("base_name,path", list(deletion_cases()))
def test_deleting_a_key(base_name, path):
    table = without(BASES[base_name], path)
    if path in REQUIRED:
        assert_rejected(table, REQUIRED[path])
    elif path[:3] == PART_PATH and len(path) == 5 and path[-1] in PART_REQUIRED:
        assert_rejected(table, dotted(path[:4]))
    else:  # optional: a documented default fills it in, and the result is still consistent
        assert_valid_experiment(parse(table))


# --- gain tables -------------------------------------------------------------------------------

IAIBSMC_HOVER = PRESET_TABLES[("IAIBSMC", "hover")]
GAIN_CASES = {
    "unknown gain": (dict(IAIBSMC_HOVER, kappa=1.0), "gains.kappa", "c_i", "lambda_next"),
    "not a table": ([1.0] * 10, "gains must be a table"),
    "c_i zero": (dict(IAIBSMC_HOVER, c_i=0.0), "gains.c_i", "> 0"),
    "c_i zero on one axis": (dict(IAIBSMC_HOVER, c_i=[1, 1, 1, 0, 1, 1]), "gains.c_i", "> 0"),
    "c_i negative": (dict(IAIBSMC_HOVER, c_i=-1.0), "gains.c_i", "> 0"),
    "delta zero": (dict(IAIBSMC_HOVER, delta=0.0), "gains.delta", "> 0"),
    "delta negative": (dict(IAIBSMC_HOVER, delta=-0.05), "gains.delta", "> 0"),
    "delta a list": (dict(IAIBSMC_HOVER, delta=[0.05] * 6), "gains.delta", "number"),
    "epsilon negative on one axis": (dict(IAIBSMC_HOVER, epsilon=[3, 3, -4, 4, 4, 4]), "gains.epsilon", ">= 0"),
    "k of length 5": (dict(IAIBSMC_HOVER, k=[1.0] * 5), "gains.k", "6"),
    "k nested": (dict(IAIBSMC_HOVER, k=[[1.0] * 6]), "gains.k"),
    "gamma a string": (dict(IAIBSMC_HOVER, gamma="50"), "gains.gamma"),
    "gamma a boolean": (dict(IAIBSMC_HOVER, gamma=True), "gains.gamma"),
    "gamma nan": (dict(IAIBSMC_HOVER, gamma=math.nan), "gains.gamma", "finite"),
    "beta inf": (dict(IAIBSMC_HOVER, beta=math.inf), "gains.beta", "finite"),
}
GAIN_CASES |= {f"no {n}": ({k: v for k, v in IAIBSMC_HOVER.items() if k != n}, f"gains.{n}") for n in GAIN_NAMES}
GAIN_CASES |= {f"{n} negative": (dict(IAIBSMC_HOVER, **{n: -1.0}), f"gains.{n}") for n in GAIN_NAMES}


@pytest.mark.parametrize("case", list(GAIN_CASES), ids=list(GAIN_CASES))
def test_malformed_gains_are_rejected(case):
    table, *fragments = GAIN_CASES[case]
    with pytest.raises(ConfigError) as info:
        parse_gains(table)
    for fragment in fragments:
        assert fragment in str(info.value)


def test_bad_gains_file_names_the_file_and_key(tmp_path):
    path = tmp_path / "tuned.toml"
    path.write_text("[gains]\n" + "\n".join(f"{n} = {-1.0 if n == 'gamma' else 1.0}" for n in GAIN_NAMES) + "\n")
    with pytest.raises(ConfigError, match=r"tuned\.toml.*gains\.gamma"):
        load_gains_file(path)
    with pytest.raises(ConfigError, match=r"tuned\.toml.*gains\.gamma"):
        parse(with_value(HOVER, ("controller",), {"gains_file": str(path)}))
    path.write_text("[gain]\nc_i = 1.0\n")
    with pytest.raises(ConfigError, match=r"tuned\.toml.*'gain'.*allowed keys: gains"):
        load_gains_file(path)


def test_load_preset_and_scenario_reject_unknown_names():
    with pytest.raises(ConfigError, match="controller.preset must be one of AIBC, IAIBC, IAIIBC, IAIBSMC"):
        load_preset("SMC")
    with pytest.raises(ConfigError, match="controller.column must be one of hover, tracking"):
        load_preset("IAIBSMC", "landing")
    with pytest.raises(ConfigError, match="scenario.name must be one of ellipse, "):
        load_scenario("hover_d0")


# --- files and "before anything compiles" --------------------------------------------------------


def test_missing_and_invalid_files(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_simulate(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[integration\ndt = 0.001\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_simulate(bad)
    bad.write_bytes(b"seeds = 1\n\xff\xfe = 2\n")  # not UTF-8: tomllib raises UnicodeDecodeError itself
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_simulate(bad)
    bad.write_text("seeds = 1\nseeds = 2\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_simulate(bad)



BAD_FOR_CLI = ["dt zero", "unknown k_estimate", "window past the horizon", "duplicate part", "unknown preset",
               "tilt above 90", "rotor speeds crossed", "save_every not dividing", "seed beyond uint32"]


def _write_toml(path, table) -> None:
    path.write_text(toml_text(table))


def test_toml_writer_round_trips_the_bases(tmp_path):
    for name, base in BASES.items():
        _write_toml(tmp_path / f"{name}.toml", base)
        assert _read(tmp_path / f"{name}.toml") == base


@pytest.mark.parametrize("case", BAD_FOR_CLI)
def test_cli_rejects_before_anything_compiles(case, tmp_path, monkeypatch, capsys):
    import quadjax.simulate

    def forbidden(*args, **kwargs):
        raise AssertionError("simulate_batch ran on a bad config")

    monkeypatch.setattr(quadjax.simulate, "simulate_batch", forbidden)
    parse(HOVER), parse(CUSTOM)  # warm up the small eager ops parsing uses, so only new compilations count
    capsys.readouterr()
    table, *fragments = CASES[case]
    path = tmp_path / "bad.toml"
    _write_toml(path, table)
    with CompileCounter() as compiled:
        code = cli.main(["simulate", str(path), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2
    assert compiled.names == [], f"compiled {compiled.names} before rejecting the config"
    assert err.startswith("quadjax: error: ") and err.count("\n") == 1
    assert all(f in err for f in fragments), err
    assert not (tmp_path / "out").exists()


def test_cli_runs_a_tiny_valid_config(tmp_path, capsys):
    pytest.importorskip("quadjax.plots")
    table = edit(HOVER, integration={"dt": 0.001, "horizon": 0.2, "save_every": 10},
                 metrics={"mse_window": [0.1, 0.2], "step_window": [0.0, 0.2]})
    path = tmp_path / "tiny.toml"
    _write_toml(path, table)
    out = tmp_path / "out"
    assert cli.main(["simulate", str(path), "--out", str(out)]) == 0
    rows = (out / "metrics.csv").read_text().splitlines()
    assert rows[0] == "metric,value" and len(rows) > 10
    names = {row.split(",")[0] for row in rows[1:]}
    assert {"mse_x", "diverged"} <= names
    trajectory = (out / "trajectory.csv").read_text().splitlines()
    assert len(trajectory) == 1 + 200 // 10  # header + n_steps / save_every samples
    assert "IAIBSMC" in capsys.readouterr().out


# --- hypothesis: random surely-invalid mutations are all rejected -------------------------------

CHOICES = {
    ("controller", "preset"): CONTROLLERS,
    ("controller", "column"): COLUMNS,
    ("options", "k_estimate"): K_ESTIMATES,
    ("options", "attitude_derivatives"): ATTITUDE_DERIVATIVES,
    ("scenario", "reference", "kind"): REFERENCE_KINDS,
    ("metrics", "step_axis"): ("x", "y", "z"),
}
PART_CHOICES = {"kind": tuple(PART_KINDS), "axis": AXES}
INT_KEYS = {("integration", "save_every")}
SEED_KEYS = {("seeds",)}  # a seed set; a simulate config holds one
VECTOR_LENGTHS = {"constant": 6, "position": 6, "velocity": 6, "target": 3}  # *_window: 2
POSITIVE = [("options", "filter_frequency"), ("options", "filter_damping"), ("limits", "tilt_deg"),
            ("limits", "rotor_speed_max"), ("integration", "dt"), ("integration", "horizon")]
NONNEGATIVE_PART = {"pulse": ("start",), "noise": ("std",)}
KNOWN_KEYS = {p[-1] for b in BASES.values() for p in key_paths(b)} | set(GAIN_NAMES) | {
    "rotor_speed_min", "rotor_speed_max", "rotor_limits", "tilt_deg", "tilt_limit_deg", "seeds", "seed", "max_error_window", "steady_state_window", "step_axis",
    "gains_file", "initial", "position", "velocity", "offset", "amplitude", "frequency", "phase", "rate", "target",
    "yaw", "time", "width", "start", "std", "metrics", "name"}
WINDOWS = ("mse_window", "max_error_window", "step_window", "steady_state_window")

toml_scalars = st.one_of(
    st.text(max_size=8), st.booleans(), st.integers(min_value=-(2**63), max_value=2**63 - 1),
    st.floats(allow_nan=True, allow_infinity=True), st.dates(),
)
bad_float = st.sampled_from([math.nan, math.inf, -math.inf, 1e39, -1e300])
not_a_number = st.one_of(st.text(max_size=8), st.booleans(), st.dates(), bad_float,
                         st.lists(st.floats(-10, 10), max_size=3), st.dictionaries(st.text(max_size=3), st.integers(), max_size=2))
not_a_table = st.one_of(st.text(max_size=8), st.booleans(), st.integers(), st.floats(), st.lists(st.integers(), max_size=3))
unknown_key = st.from_regex(r"[a-z][a-z_0-9]{0,11}", fullmatch=True).filter(lambda k: k not in KNOWN_KEYS)


def leaf_paths(table, path=()):
    for path in key_paths(table, path):
        value = get(table, path)
        if not isinstance(value, dict) and not (isinstance(value, list) and value and isinstance(value[0], dict)):
            yield path


def table_paths(table):
    yield ()
    for path in key_paths(table):
        if isinstance(get(table, path), dict):
            yield path


def _leaf_kind(path, value):
    last = path[-1]
    if path in CHOICES or (path[:3] == PART_PATH and last in PART_CHOICES):
        return "choice"
    if isinstance(value, bool):
        return "bool"
    if path in INT_KEYS:
        return "int"
    if path in SEED_KEYS:
        return "seeds"
    if isinstance(value, (int, float)):
        return "number"
    if isinstance(value, list):
        return "vector"
    return "string"  # free text: description, output.dir


@st.composite
def wrong_type_for(draw, path, value):
    kind = _leaf_kind(path, value)
    if kind == "choice":
        allowed = CHOICES.get(path) or PART_CHOICES[path[-1]]
        return draw(st.one_of(not_a_number, st.integers(), st.text(max_size=10).filter(lambda s: s not in allowed)))
    if kind == "bool":
        return draw(st.one_of(st.text(max_size=5), st.integers(0, 1), st.floats(), st.lists(st.booleans(), max_size=2)))
    if kind == "int":
        return draw(st.one_of(not_a_number, st.floats(allow_nan=False, allow_infinity=False)))
    if kind == "seeds":  # anything but one integer seed in [0, 2^32 - 1] (or the count 1)
        return draw(st.one_of(st.text(max_size=5), st.booleans(), st.floats(), st.dates(), st.just([]),
                              st.lists(st.floats(-10, 10), min_size=1, max_size=3), st.integers(2, 2**63 - 1),
                              st.lists(st.integers(0, 9), min_size=2, max_size=3)))
    if kind == "number":
        return draw(not_a_number)
    if kind == "vector":
        length = 2 if path[-1].endswith("_window") else VECTOR_LENGTHS[path[-1]]
        good = st.floats(-1.0, 1.0)
        wrong_length = st.integers(0, 8).filter(lambda n: n != length).flatmap(lambda n: st.lists(good, min_size=n, max_size=n))

        @st.composite
        def one_bad_element(draw2):
            items = list(value)
            items[draw2(st.integers(0, len(items) - 1))] = draw2(st.one_of(bad_float, st.text(max_size=3), st.booleans(), st.lists(good, max_size=2)))
            return items

        return draw(st.one_of(st.text(max_size=5), st.booleans(), st.dates(), st.dictionaries(st.text(max_size=3), st.integers(), max_size=2), wrong_length, one_bad_element()))
    return draw(st.one_of(st.integers(), st.floats(), st.booleans(), st.lists(st.text(max_size=3), max_size=2)))


def _horizon(base):
    inline = base["scenario"] if isinstance(base["scenario"], dict) else {}
    return base.get("integration", {}).get("horizon", inline.get("horizon", 40.0))


@st.composite
def invalid_configs(draw):
    """(table, fragment): one mutation of a valid base that no reading of the docs can accept."""
    base_name = draw(st.sampled_from(sorted(BASES)))
    base = BASES[base_name]
    horizon = _horizon(base)
    parts = get(base, PART_PATH) if base_name == "custom" else []
    mutation = draw(st.sampled_from([
        "unknown key", "wrong type", "not a table", "dt", "horizon", "not a multiple", "save_every", "window",
        "positive", "tilt", "rotor speeds", "choice", "duplicate part", "seed", "negative part", "delete required",
    ]))
    if mutation == "unknown key":
        path = draw(st.sampled_from(list(table_paths(base))))
        key = draw(unknown_key)
        # a plain scenario name takes no other keys, so the complaint is about the scenario table
        fragment = key if not path else ("scenario" if path == ("scenario",) and base_name == "hover" else dotted((*path, key)))
        return with_value(base, (*path, key), draw(toml_scalars)), fragment
    if mutation == "wrong type":
        path = draw(st.sampled_from(list(leaf_paths(base))))
        return with_value(base, path, draw(wrong_type_for(path, get(base, path)))), dotted(path)
    if mutation == "not a table":
        path = draw(st.sampled_from([p for p in table_paths(base) if p and p != ("scenario",)]))
        value = draw(not_a_table)
        return with_value(base, path, value), dotted(path)
    if mutation == "dt":
        dt = draw(st.one_of(st.floats(max_value=0.0, allow_nan=False, allow_infinity=False), st.integers(-(2**63), 0)))
        return with_value(base, ("integration", "dt"), dt), "integration.dt"
    if mutation == "horizon":
        h = draw(st.one_of(st.floats(max_value=0.0, allow_nan=False, allow_infinity=False), st.integers(-(2**63), 0)))
        return with_value(base, ("integration", "horizon"), h), "integration.horizon"
    if mutation == "not a multiple":
        dt = draw(st.sampled_from([1e-3, 2e-3, 5e-4, 1e-2]))
        steps = draw(st.integers(1, 80_000)) + draw(st.floats(0.01, 0.99))
        table = edit(base, integration={"dt": dt, "horizon": steps * dt, "save_every": 0})
        return table, "integration.horizon"
    if mutation == "save_every":
        n_steps = round(horizon / 1e-3)
        every = draw(st.integers(1, 3 * n_steps).filter(lambda s: n_steps % s))
        return edit(base, integration={"dt": 1e-3, "save_every": every}), "integration.save_every"
    if mutation == "window":
        key = draw(st.sampled_from(WINDOWS))
        start, end = draw(st.sampled_from(["before zero", "past horizon", "reversed"]).flatmap(lambda how: {
            "before zero": st.tuples(st.floats(-1e6, -1e-6), st.floats(0.01, horizon)),
            "past horizon": st.tuples(st.floats(0.0, horizon - 0.01), st.floats(horizon + 1e-6, 1e6)),
            "reversed": st.floats(0.0, horizon).flatmap(lambda a: st.tuples(st.just(a), st.floats(0.0, a))),
        }[how]))
        return edit(base, metrics={key: [start, end]}), f"metrics.{key}"
    if mutation == "positive":
        path = draw(st.sampled_from(POSITIVE))
        return with_value(base, path, draw(st.floats(max_value=0.0, allow_nan=False, allow_infinity=False))), dotted(path)
    if mutation == "tilt":
        tilt = draw(st.one_of(st.floats(max_value=0.0, allow_nan=False), st.floats(min_value=90.0, exclude_min=True, max_value=1e30)))
        return edit(base, limits={"tilt_deg": tilt}), "limits.tilt_deg"
    if mutation == "rotor speeds":
        top = draw(st.floats(1e-3, 1e5))
        low = top + draw(st.floats(0.0, 1e5))
        return edit(base, limits={"rotor_speed_min": low, "rotor_speed_max": top}), "limits.rotor_speed_min"
    if mutation == "choice":
        choices = {p: a for p, a in CHOICES.items() if p[:-1] and _has(base, p[:-1])}
        choices |= {(*PART_PATH, i, k): a for i in range(len(parts)) for k, a in PART_CHOICES.items()}
        path = draw(st.sampled_from(sorted(choices, key=str)))
        value = draw(st.text(max_size=12).filter(lambda s: s not in choices[path]))
        return with_value(base, path, value), dotted(path)
    if mutation == "duplicate part" and parts:
        copy_of = dict(draw(st.sampled_from(parts)))
        return with_value(base, PART_PATH, [*parts, copy_of]), f"scenario.disturbance.parts[{len(parts)}]"
    if mutation == "negative part" and parts:
        i = draw(st.integers(0, len(parts) - 1))
        keys = NONNEGATIVE_PART[parts[i]["kind"]]
        key = draw(st.sampled_from(keys))
        return with_value(base, (*PART_PATH, i, key), -draw(st.floats(1e-9, 1e9))), dotted((*PART_PATH, i, key))
    if mutation == "delete required" and parts:
        i = draw(st.integers(0, len(parts) - 1))
        key = draw(st.sampled_from(["kind", "axis", *PART_KINDS[parts[i]["kind"]]]))
        return without(base, (*PART_PATH, i, key)), dotted((*PART_PATH, i))
    # seed out of range (also the fallback for part mutations on the base without parts)
    seed = draw(st.one_of(st.integers(-(2**63), -1), st.integers(2**32, 2**63 - 1)))
    return with_value(base, ("seeds",), [seed]), "seeds"


def _has(table, path):
    try:
        get(table, path)
        return True
    except (KeyError, TypeError):
        return False


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(invalid_configs())
def test_random_invalid_configs_are_rejected(case):
    table, fragment = case
    assert_rejected(table, fragment)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(sorted(BASES)).flatmap(lambda b: st.tuples(st.just(b), st.sampled_from(list(leaf_paths(BASES[b])))) ), st.data())
def test_any_leaf_replacement_is_rejected_or_valid(where, data):
    """Any TOML value anywhere: a ConfigError naming that key, or an Experiment that is consistent."""
    base_name, path = where
    value = data.draw(st.one_of(toml_scalars, st.lists(st.floats(-100, 100), max_size=7), st.dictionaries(unknown_key, st.integers(), max_size=2)))
    table = with_value(BASES[base_name], path, value)
    try:
        exp = parse(table)
    except ConfigError as exc:
        message = str(exc)
        assert "\n" not in message
        assert _names_the_mutation(message, path), message
    else:
        assert_valid_experiment(exp)


def _names_the_mutation(message: str, path) -> bool:
    """The key itself, its table (a key inside it now unknown or missing), or what the change broke."""
    if dotted(path) in message or (len(path) > 1 and dotted(path[:-1]) in message):
        return True
    if path[0] == "scenario" and "scenario" in message:  # a bad name or inline table
        return True
    # a valid but different horizon or dt can leave a metric window or save_every inconsistent
    return path[-1] in ("horizon", "dt") and ("_window" in message or "integration." in message)


# --- hypothesis on gain tables -------------------------------------------------------------------

# float32-representable and normal, so the parsed (float32) gains equal the table exactly
gain_float = st.floats(0.0, 1e6, width=32, allow_subnormal=False)
gain_value = st.one_of(gain_float, st.lists(gain_float, min_size=6, max_size=6))


@st.composite
def valid_gain_tables(draw):
    table = {name: draw(gain_value) for name in GAIN_NAMES if name not in ("c_i", "delta")}
    positive = st.floats(2.0**-20, 1e6, width=32)
    table["c_i"] = draw(st.one_of(positive, st.lists(positive, min_size=6, max_size=6)))
    table["delta"] = draw(st.floats(2.0**-20, 1e3, width=32))
    return table


@st.composite
def invalid_gain_tables(draw):
    base = draw(st.one_of(st.sampled_from(list(PRESET_TABLES.values())), valid_gain_tables()))
    table = copy.deepcopy(base)
    name = draw(st.sampled_from(GAIN_NAMES))
    how = draw(st.sampled_from(["negate", "delete", "unknown", "wrong type", "wrong length", "zero"]))
    if how == "unknown":
        key = draw(unknown_key.filter(lambda k: k not in GAIN_NAMES))
        table[key] = draw(toml_scalars)
        return table, f"gains.{key}"
    if how == "delete":
        del table[name]
        return table, f"gains.{name}"
    if how == "zero" and name in ("c_i", "delta"):
        table[name] = 0.0 if name == "delta" or draw(st.booleans()) else [1.0, 1.0, 0.0, 1.0, 1.0, 1.0]
        return table, f"gains.{name}"
    if how in ("negate", "zero"):
        negative = -draw(st.floats(1e-300, 1e30))
        if name != "delta" and isinstance(table[name], list) and draw(st.booleans()):
            table[name][draw(st.integers(0, 5))] = negative
        else:
            table[name] = negative
        return table, f"gains.{name}"
    if how == "wrong length" and name != "delta":
        table[name] = draw(st.integers(0, 9).filter(lambda n: n != 6).flatmap(lambda n: st.lists(st.floats(0.1, 10), min_size=n, max_size=n)))
        return table, f"gains.{name}"
    table[name] = draw(not_a_number if name != "delta" else st.one_of(not_a_number, st.lists(st.floats(0.1, 1), min_size=6, max_size=6)))
    return table, f"gains.{name}"


@settings(max_examples=200, deadline=None)
@given(invalid_gain_tables())
def test_random_invalid_gain_tables_are_rejected(case):
    table, fragment = case
    with pytest.raises(ConfigError) as info:
        parse_gains(table)
    assert fragment in str(info.value) and "\n" not in str(info.value)


@settings(max_examples=50, deadline=None)
@given(valid_gain_tables())
def test_random_valid_gain_tables_round_trip(table):
    gains = parse_gains(table)
    again = parse_gains(gains_to_table(gains))
    for name in GAIN_NAMES:
        expected = np.broadcast_to(np.asarray(table[name], dtype=np.float32), () if name == "delta" else (6,))
        np.testing.assert_array_equal(np.asarray(getattr(gains, name)), expected)
        np.testing.assert_array_equal(np.asarray(getattr(again, name)), expected)
