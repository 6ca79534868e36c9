"""TOML configs parsed into typed, validated objects. Every error names its key and what is allowed.

Validation happens here, before anything is traced or compiled: unknown keys, missing fields,
wrong types, non-positive dt, windows outside the horizon, negative gains and Delta <= 0 all
raise ``ConfigError`` with the dotted key (``options.k_estimate``) and the allowed values.

Files:
- a **gains file** or preset column: the gain keys of ``GAIN_NAMES``, each a number or a list of
  six numbers over (x, y, z, phi, theta, psi); ``delta`` a number;
- a **preset** (``configs/presets/*.toml``): ``controller`` plus ``[hover]`` and ``[tracking]``
  gain tables (Table II);
- a **scenario** (``configs/scenarios/*.toml``): reference, disturbance parts, initial state,
  horizon and default metric windows;
- a **simulate config**: controller (preset + column, or gains file), scenario (a name or an
  inline table), seed, integration, options, metrics, output.
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib
from pathlib import Path
from typing import Any

import jax.numpy as jnp

from quadjax.closed_loop import Scenario
from quadjax.control import ATTITUDE_DERIVATIVES, GAIN_NAMES, K_ESTIMATES, ControllerOptions, Gains, make_gains
from quadjax.disturbances import AXES, BASE_DISTURBANCE, Disturbance, make_disturbance
from quadjax.effects import EffectOptions
from quadjax.params import PAPER_VEHICLE, Vehicle
from quadjax.references import Reference, ellipse, hover, spiral
from quadjax.errors import ConfigError
from quadjax.io import atomic_write_text
from quadjax.simulate import SimulationOptions, Timing, make_timing

CONFIG_DIR = Path(os.environ.get("QUADJAX_CONFIGS", Path(__file__).resolve().parent.parent / "configs"))
CONTROLLERS = ("AIBC", "IAIBC", "IAIIBC", "IAIBSMC")
COLUMNS = ("hover", "tracking")
REFERENCE_KINDS = ("hover", "ellipse", "spiral", "custom")
PART_KINDS = {
    "pulse": ("amplitude", "start", "width"),
    "step": ("amplitude", "time"),
    "sine": ("amplitude", "frequency", "phase"),
    "noise": ("std",),
}


# --- small typed readers ---------------------------------------------------------------------


def _key(where: str, key: str) -> str:
    return f"{where}.{key}" if where else key


def check_keys(table: Any, allowed, where: str, required=()) -> dict:
    if not isinstance(table, dict):
        raise ConfigError(f"{where or 'config'} must be a table, got {type(table).__name__}")
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise ConfigError(f"unknown key {_key(where, unknown[0])!r}; allowed keys: {', '.join(sorted(allowed))}")
    for key in required:
        if key not in table:
            raise ConfigError(f"missing key {_key(where, key)!r}")
    return table


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


FLOAT_MAX = 3.4e38  # about the largest float32: a larger number would become inf once traced


def _is_finite(value) -> bool:
    """A number that stays finite in float32 (false for nan, inf, bools and ints too large for a float)."""
    return _is_number(value) and abs(value) <= FLOAT_MAX


def read_number(table: dict, key: str, where: str, default=None, *, positive=False, nonnegative=False) -> float:
    name = _key(where, key)
    if key not in table:
        if default is None:
            raise ConfigError(f"missing key {name!r} (a number)")
        return default
    value = table[key]
    if not _is_finite(value):
        raise ConfigError(f"{name} must be a finite number (|x| <= {FLOAT_MAX:g}), got {value!r}")
    if positive and not value > 0:
        raise ConfigError(f"{name} must be > 0, got {value!r}")
    if nonnegative and value < 0:
        raise ConfigError(f"{name} must be >= 0, got {value!r}")
    return float(value)


def read_int(table: dict, key: str, where: str, default: int, *, minimum: int = 0, maximum: int | None = None) -> int:
    name = _key(where, key)
    value = table.get(key, default)
    if not isinstance(value, int) or isinstance(value, bool) or value < minimum or (maximum is not None and value > maximum):
        bounds = f">= {minimum}" if maximum is None else f"in [{minimum}, {maximum}]"
        raise ConfigError(f"{name} must be an integer {bounds}, got {value!r}")
    return value


def read_choice(table: dict, key: str, where: str, allowed, default=None) -> str:
    name = _key(where, key)
    if key not in table:
        if default is None:
            raise ConfigError(f"missing key {name!r}; allowed values: {', '.join(allowed)}")
        return default
    value = table[key]
    if value not in allowed:
        raise ConfigError(f"{name} must be one of {', '.join(allowed)}; got {value!r}")
    return value


def read_bool(table: dict, key: str, where: str, default: bool) -> bool:
    value = table.get(key, default)
    if not isinstance(value, bool):
        raise ConfigError(f"{_key(where, key)} must be true or false, got {value!r}")
    return value


def read_vector(table: dict, key: str, where: str, length: int, default=None, *, nonnegative=False) -> tuple:
    """A number (broadcast) or a list of ``length`` numbers."""
    name = _key(where, key)
    if key not in table:
        if default is None:
            raise ConfigError(f"missing key {name!r} (a number or a list of {length} numbers)")
        return tuple(default)
    value = table[key]
    values = [value] * length if _is_number(value) else value
    if not isinstance(values, list) or len(values) != length or not all(_is_finite(v) for v in values):
        raise ConfigError(f"{name} must be a number or a list of {length} finite numbers (|x| <= {FLOAT_MAX:g}), got {value!r}")
    if nonnegative and any(v < 0 for v in values):
        raise ConfigError(f"{name} must be >= 0 on every axis, got {value!r}")
    return tuple(float(v) for v in values)


def read_window(table: dict, key: str, where: str, default, horizon: float, dt: float | None = None) -> tuple:
    name = _key(where, key)
    window = read_vector(table, key, where, 2, default)
    if not 0.0 <= window[0] < window[1] <= horizon + 1e-9:
        raise ConfigError(f"{name} must be [start, end] with 0 <= start < end <= horizon ({horizon} s), got {list(window)}")
    # The metrics count steps k with round(start/dt) <= k < round(end/dt); an empty window would report 0.
    if dt is not None and not round(window[1] / dt) > round(window[0] / dt):
        raise ConfigError(f"{name} {list(window)} contains no integration step of dt = {dt} s; widen it")
    return window


def load_toml(path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {str(path)!r} does not exist")
    try:
        with path.open("rb") as f:
            return tomllib.load(f)
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:  # tomllib lets bad UTF-8 through as UnicodeDecodeError
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    except OSError as exc:
        raise ConfigError(f"config file {str(path)!r} cannot be read: {exc.strerror or exc}") from None


# --- gains and presets -----------------------------------------------------------------------


def parse_gains(table: dict, where: str = "gains") -> Gains:
    """A gain table: every name of ``GAIN_NAMES``; c_i > 0, the others >= 0, delta > 0."""
    check_keys(table, GAIN_NAMES, where, required=GAIN_NAMES)
    values = {}
    for name in GAIN_NAMES:
        if name == "delta":
            values[name] = read_number(table, name, where, positive=True)
        else:
            values[name] = read_vector(table, name, where, 6, nonnegative=name != "c_i")  # c_i: > 0, below
    if any(v <= 0 for v in values["c_i"]):
        raise ConfigError(f"{where}.c_i must be > 0 on every axis, got {list(values['c_i'])}")
    return make_gains(**values)


def gains_to_table(gains: Gains) -> dict:
    """Inverse of ``parse_gains`` (for writing gains files)."""
    import numpy as np

    # The shortest decimal that round-trips in the gains' own dtype: float32 0.004 is written
    # as 0.004, not 0.004000000189989805.
    shortest = lambda v: float(str(v))
    out = {}
    for name in GAIN_NAMES:
        value = np.asarray(getattr(gains, name))
        out[name] = shortest(value[()]) if value.ndim == 0 else [shortest(v) for v in value]
    return out


def write_gains_file(path, gains: Gains, comment: str = "") -> None:
    """Write a gains file that ``simulate`` and ``reproduce`` accept (atomically, ``quadjax.io``)."""
    lines = [f"# {line}" for line in comment.splitlines()] + ["[gains]"]
    for name, value in gains_to_table(gains).items():
        text = repr(value) if isinstance(value, float) else "[" + ", ".join(repr(v) for v in value) + "]"
        lines.append(f"{name} = {text}")
    atomic_write_text(path, "\n".join(lines) + "\n")


def load_gains_file(path) -> Gains:
    table = load_toml(path)
    try:  # keys are named as written in the file ([gains] c_i -> gains.c_i), after the file's path
        check_keys(table, ("gains",), "", required=("gains",))
        return parse_gains(table["gains"], "gains")
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def load_preset(controller: str, column: str = "hover") -> Gains:
    """Table II gains of one controller (AIBC, IAIBC, IAIIBC, IAIBSMC) for ``hover`` or ``tracking``."""
    if controller not in CONTROLLERS:
        raise ConfigError(f"controller.preset must be one of {', '.join(CONTROLLERS)}; got {controller!r}")
    if column not in COLUMNS:
        raise ConfigError(f"controller.column must be one of {', '.join(COLUMNS)}; got {column!r}")
    path = CONFIG_DIR / "presets" / f"{controller.lower()}.toml"
    table = load_toml(path)
    check_keys(table, ("controller", *COLUMNS), str(path), required=("controller", *COLUMNS))
    return parse_gains(table[column], f"{controller}.{column}")


# --- scenarios -------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ScenarioSpec:
    """A parsed scenario: the traced ``Scenario`` plus its horizon and default metric windows."""

    name: str
    description: str
    scenario: Scenario
    horizon: float  # s
    metrics: dict  # default windows from the scenario file, e.g. {"mse_window": (20, 30)}


def parse_reference(table: dict, where: str) -> Reference:
    kind = read_choice(table, "kind", where, REFERENCE_KINDS)
    if kind == "hover":
        check_keys(table, ("kind", "target", "yaw"), where)
        return hover(read_vector(table, "target", where, 3, (1.0, 0.0, 0.0)), read_number(table, "yaw", where, 0.0))
    if kind in ("ellipse", "spiral"):
        check_keys(table, ("kind",), where)
        return ellipse() if kind == "ellipse" else spiral()
    fields = ("offset", "amplitude", "frequency", "phase", "rate")
    check_keys(table, ("kind", *fields), where)
    return Reference(*(jnp.asarray(read_vector(table, f, where, 4, (0.0,) * 4), dtype=float) for f in fields))


def parse_disturbance(table: dict, where: str) -> Disturbance:
    check_keys(table, ("constant", "noise_hold", "parts"), where)
    values = {name: [0.0] * 6 for name in Disturbance._fields if name not in ("constant", "noise_hold")}
    values["constant"] = list(read_vector(table, "constant", where, 6, BASE_DISTURBANCE))
    values["noise_hold"] = read_number(table, "noise_hold", where, 0.01, positive=True)
    parts = table.get("parts", [])
    if not isinstance(parts, list):
        raise ConfigError(f"{where}.parts must be an array of tables ([[{where}.parts]])")
    used = set()
    for n, part in enumerate(parts):
        pwhere = f"{where}.parts[{n}]"
        if not isinstance(part, dict):
            raise ConfigError(f"{pwhere} must be a table")
        kind = read_choice(part, "kind", pwhere, tuple(PART_KINDS))
        check_keys(part, ("kind", "axis", *PART_KINDS[kind]), pwhere, required=("axis",))
        axis = read_choice(part, "axis", pwhere, AXES)
        if (kind, axis) in used:
            raise ConfigError(f"{pwhere}: a second {kind!r} part on axis {axis!r}; at most one of each kind per axis")
        used.add((kind, axis))
        i = AXES.index(axis)
        if kind == "pulse":
            values["pulse_amplitude"][i] = read_number(part, "amplitude", pwhere)
            values["pulse_start"][i] = read_number(part, "start", pwhere, nonnegative=True)
            values["pulse_width"][i] = read_number(part, "width", pwhere, positive=True)
        elif kind == "step":
            values["step_amplitude"][i] = read_number(part, "amplitude", pwhere)
            values["step_time"][i] = read_number(part, "time", pwhere, nonnegative=True)
        elif kind == "sine":
            values["sine_amplitude"][i] = read_number(part, "amplitude", pwhere)
            values["sine_frequency"][i] = read_number(part, "frequency", pwhere, nonnegative=True)
            values["sine_phase"][i] = read_number(part, "phase", pwhere, 0.0)
        else:
            values["noise_std"][i] = read_number(part, "std", pwhere, nonnegative=True)
    return make_disturbance(**values)


SCENARIO_KEYS = ("description", "horizon", "reference", "disturbance", "initial", "metrics")
METRIC_KEYS = ("mse_window", "max_error_window", "step_window", "steady_state_window", "step_axis")


def parse_scenario(table: dict, name: str, where: str = "scenario") -> ScenarioSpec:
    check_keys(table, SCENARIO_KEYS, where, required=("reference",))
    horizon = read_number(table, "horizon", where, 40.0, positive=True)
    description = table.get("description", name)
    if not isinstance(description, str):
        raise ConfigError(f"{where}.description must be a string")
    initial = check_keys(table.get("initial", {}), ("position", "velocity"), f"{where}.initial")
    metrics = check_keys(table.get("metrics", {}), METRIC_KEYS, f"{where}.metrics")
    scenario = Scenario(
        reference=parse_reference(check_keys(table["reference"], ("kind", "target", "yaw", "offset", "amplitude", "frequency", "phase", "rate"), f"{where}.reference"), f"{where}.reference"),
        disturbance=parse_disturbance(table.get("disturbance", {}), f"{where}.disturbance"),
        initial_position=jnp.asarray(read_vector(initial, "position", f"{where}.initial", 6, (0.0,) * 6), dtype=float),
        initial_velocity=jnp.asarray(read_vector(initial, "velocity", f"{where}.initial", 6, (0.0,) * 6), dtype=float),
    )
    return ScenarioSpec(name, description, scenario, horizon, dict(metrics))


def scenario_names() -> tuple:
    return tuple(sorted(p.stem for p in (CONFIG_DIR / "scenarios").glob("*.toml")))


def load_scenario(name: str) -> ScenarioSpec:
    """A named scenario from ``configs/scenarios/NAME.toml``."""
    names = scenario_names()
    if name not in names:
        raise ConfigError(f"scenario.name must be one of {', '.join(names)}; got {name!r}")
    return parse_scenario(load_toml(CONFIG_DIR / "scenarios" / f"{name}.toml"), name, f"scenarios/{name}")


# --- options, timing ---------------------------------------------------------------------------

OPTION_KEYS = (
    "k_estimate", "attitude_derivatives", "filter_frequency", "filter_damping", "tilt_limit_deg",
    "rotor_limits", "rotor_speed_min", "rotor_speed_max",
)


def parse_controller_options(table: dict, where: str = "options") -> ControllerOptions:
    """The controller's options of an ``[options]`` table (its rotor keys: ``parse_rotor_limits``)."""
    check_keys(table, OPTION_KEYS, where)
    parse_rotor_limits(table, where)  # checked here too, so that a bad value is refused whoever reads the table
    tilt = read_number(table, "tilt_limit_deg", where, 90.0, positive=True)
    if tilt > 90.0:
        raise ConfigError(f"{where}.tilt_limit_deg must be in (0, 90], got {tilt}")
    return ControllerOptions(
        k_estimate=read_choice(table, "k_estimate", where, K_ESTIMATES, "measured"),
        attitude_derivatives=read_choice(table, "attitude_derivatives", where, ATTITUDE_DERIVATIVES, "filter"),
        filter_frequency=read_number(table, "filter_frequency", where, 200.0, positive=True),
        filter_damping=read_number(table, "filter_damping", where, 0.9, positive=True),
        tilt_limit=math.radians(tilt),
    )


def parse_rotor_limits(table: dict, where: str = "options") -> tuple[float, float] | None:
    """(rotor_speed_min, rotor_speed_max) in rad/s when ``rotor_limits`` is on, else None."""
    check_keys(table, OPTION_KEYS, where)
    speed_min = read_number(table, "rotor_speed_min", where, 0.0, nonnegative=True)
    speed_max = read_number(table, "rotor_speed_max", where, 3000.0, positive=True)
    if speed_min >= speed_max:
        raise ConfigError(f"{where}.rotor_speed_min ({speed_min}) must be < {where}.rotor_speed_max ({speed_max})")
    return (speed_min, speed_max) if read_bool(table, "rotor_limits", where, False) else None


def vehicle_with_limits(limits: tuple[float, float] | None, vehicle: Vehicle = PAPER_VEHICLE) -> Vehicle:
    """The simulated vehicle: ``vehicle`` with the rotor limits, when there are any."""
    return vehicle if limits is None else vehicle.with_rotor_limits(*limits)


MAX_STEPS = 2**31 - 1  # the scan's step counter is int32


def n_steps_for(horizon: float, dt: float, where: str = "integration") -> int:
    steps = horizon / dt
    if not steps <= MAX_STEPS:  # also catches inf from a subnormal dt
        raise ConfigError(f"{where}.horizon / {where}.dt ({horizon} s / {dt} s) must be at most {MAX_STEPS} steps")
    n = round(steps)
    # A thousandth of a step absorbs float rounding of decimal dt; a fixed tolerance in seconds would not
    # scale with dt (at dt = 1e-6 it would accept a horizon several steps off).
    if n < 1 or abs(steps - n) > 1e-3:
        raise ConfigError(f"{where}.horizon ({horizon} s) must be a whole number of steps {where}.dt ({dt} s)")
    return n


def default_save_every(n_steps: int, points: int = 4000) -> int:
    """The smallest divisor of ``n_steps`` that stores at most about ``points`` trajectory points."""
    low = max(n_steps // points, 1)
    divisors = {d for i in range(1, math.isqrt(n_steps) + 1) if n_steps % i == 0 for d in (i, n_steps // i)}
    return min(d for d in divisors if d >= low)


def parse_metrics(table: dict, defaults: dict, horizon: float, where: str = "metrics", dt: float | None = None) -> tuple[dict, int]:
    """Windows (s) and the step axis; ``table`` overrides the scenario's ``defaults``.

    With ``dt``, every window must also contain at least one integration step.
    """
    check_keys(table, METRIC_KEYS, where)
    merged = {**defaults, **table}
    origin = lambda key: where if key in table else "scenario.metrics"

    def window(key, default):
        try:
            return read_window(merged, key, origin(key), default, horizon, dt)
        except ConfigError as exc:
            if key in table:
                raise
            raise ConfigError(f"{exc} (the scenario's default; set {where}.{key} to override)") from None

    windows = {
        "mse": window("mse_window", (20.0, 30.0) if horizon >= 30 else (0.0, horizon)),
        "max_error": window("max_error_window", (0.0, horizon)),
        "step": window("step_window", (0.0, horizon)),
        "steady_state": window("steady_state_window", (max(horizon - 5.0, 0.0), horizon)),
    }
    axis = read_choice(merged, "step_axis", origin("step_axis"), ("x", "y", "z"), "x")
    return windows, ("x", "y", "z").index(axis)


# --- the simulate config -----------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Experiment:
    """Everything one ``quadjax simulate`` run needs, validated."""

    label: str
    gains: Gains
    scenario: ScenarioSpec
    seed: int
    timing: Timing
    options: SimulationOptions
    output_dir: Path
    vehicle: Vehicle = PAPER_VEHICLE  # the simulated vehicle, with its rotor limits


SIMULATE_KEYS = ("controller", "scenario", "seed", "integration", "options", "metrics", "output")


def parse_controller(table: dict, base_dir: Path, where: str = "controller") -> tuple[str, Gains]:
    check_keys(table, ("preset", "column", "gains_file"), where)
    if ("preset" in table) == ("gains_file" in table):
        raise ConfigError(f"{where} needs exactly one of 'preset' ({', '.join(CONTROLLERS)}) or 'gains_file' (a path)")
    if "gains_file" in table:
        if "column" in table:  # it would be silently ignored
            raise ConfigError(f"{where}.column applies to a preset only; a gains file holds one gain set")
        if not isinstance(table["gains_file"], str):
            raise ConfigError(f"{where}.gains_file must be a path string")
        path = Path(table["gains_file"])
        path = path if path.is_absolute() else base_dir / path
        return path.stem, load_gains_file(path)
    preset = read_choice(table, "preset", where, CONTROLLERS)
    column = read_choice(table, "column", where, COLUMNS, "hover")
    return preset, load_preset(preset, column)


def parse_simulate(table: dict, base_dir: Path = Path(".")) -> Experiment:
    check_keys(table, SIMULATE_KEYS, "", required=("controller", "scenario"))
    label, gains = parse_controller(table["controller"], base_dir)
    scen = table["scenario"]
    if isinstance(scen, str):
        spec = load_scenario(scen)
    elif isinstance(scen, dict) and set(scen) == {"name"}:
        spec = load_scenario(scen["name"])
    elif isinstance(scen, dict) and "name" in scen:
        extra = ", ".join(repr(k) for k in sorted(set(scen) - {"name"}))
        raise ConfigError(f"scenario.name takes no other keys (got {extra}); give a name or an inline scenario table")
    elif isinstance(scen, dict):
        spec = parse_scenario(scen, "inline", "scenario")
    else:
        raise ConfigError("scenario must be a scenario name or an inline table")
    seed = read_int(table, "seed", "", 0, maximum=2**32 - 1)  # seeds are uint32 (simulate._keys)
    integ = check_keys(table.get("integration", {}), ("dt", "horizon", "save_every"), "integration")
    dt = read_number(integ, "dt", "integration", 1e-3, positive=True)
    horizon = read_number(integ, "horizon", "integration", spec.horizon, positive=True)
    n_steps = n_steps_for(horizon, dt)
    default_every = default_save_every(n_steps) if "save_every" not in integ else 0
    save_every = read_int(integ, "save_every", "integration", default_every, minimum=0)
    if save_every and n_steps % save_every:
        raise ConfigError(f"integration.save_every ({save_every}) must divide the number of steps ({n_steps})")
    windows, step_axis = parse_metrics(table.get("metrics", {}), spec.metrics, horizon, dt=dt)
    limits = parse_rotor_limits(table.get("options", {}))
    out = check_keys(table.get("output", {}), ("dir",), "output")
    out_dir = out.get("dir", "out/simulate")
    if not isinstance(out_dir, str):
        raise ConfigError("output.dir must be a path string")
    return Experiment(
        label=label,
        gains=gains,
        scenario=spec,
        seed=seed,
        timing=make_timing(dt, **windows, horizon=horizon),
        options=SimulationOptions(
            n_steps=n_steps, save_every=save_every, step_axis=step_axis,
            controller=parse_controller_options(table.get("options", {})),
            effects=EffectOptions(rotors=limits is not None),
        ),
        output_dir=Path(out_dir),
        vehicle=vehicle_with_limits(limits),
    )


def load_simulate(path) -> Experiment:
    path = Path(path)
    return parse_simulate(load_toml(path), path.parent)
