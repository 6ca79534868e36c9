"""The study config (``configs/studies/*.toml``) parsed into a validated ``Study``.

The shared blocks come from ``quadjax.config.blocks``; this module reads what only a study has
(uncertainty, disturbance parts, wind, sensors, actuators, failure, intensity). Nothing is traced
or compiled here."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import jax
import numpy as np

from quadjax import __version__, wind
from quadjax.config import (
    MAX_SEED, PART_KINDS, ConfigError, apply_limits, check_keys, check_scenario_holds, check_size, check_top,
    default_save_every, gains_to_table, hold_steps, load_toml, parse_controller, parse_integration,
    parse_limits, parse_memory, parse_metrics, parse_options, parse_output, parse_scenarios, read_bool, read_choice,
    read_int, read_names, read_number, read_vector, show,
)
from quadjax.config.library import read_part_kind
from quadjax.disturbances import AXES
from quadjax.effects import EffectOptions
from quadjax.metrics import METRIC_NAMES
from quadjax.simulate import SimulationOptions, make_timing
from quadjax.rollout import DIVERGENCE_POSITION_ERROR
from quadjax.montecarlo.sampling import DISTRIBUTIONS, UNCERTAIN, Random, _is_number, read_random, Spread, _check_spread


KINDS = ("distribution", "intensity")
INTENSITIES = {
    "wind": "W20 (kt)",
    "delay": "measurement delay (steps)",
    "efficiency_loss": "efficiency loss of one rotor (fraction)",
    "spread": "parameter spread (%)",
}
METRICS = tuple(m for m in METRIC_NAMES if m not in ("diverged", "divergence_time"))
MAX_LEVELS = 10_000  # intensity levels of one study
STUDY_KEYS = ("kind", "controller", "scenario", "sampling", "integration", "options", "limits", "metrics",
              "uncertainty", "disturbance", "wind", "sensors", "actuators", "failure", "intensity", "output", "plots", "memory")
NOT_HASHED = ("memory", "failure", "plots", "output")  # they do not change a single rollout
SENSOR_KEYS = ("position_std", "attitude_std", "velocity_std", "rate_std")


# --- the parsed study --------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class WindSpec:
    w20: float  # m/s
    altitude: float  # m
    mean_speed: Random | None  # m/s; None: the log profile from W20
    heading: Random  # deg
    drag: Random  # N s/m
    hold: int = 10  # steps of one white-noise sample driving the filters


@dataclasses.dataclass(frozen=True)
class SensorSpec:
    std: tuple  # (12,) SI
    delay: int  # steps
    hold: int = 1  # steps of one sensor-noise sample


@dataclasses.dataclass(frozen=True)
class ActuatorSpec:
    saturation: bool
    speed_min: float  # rad/s
    speed_max: float  # rad/s
    motor_time_constant: float  # s
    fault_rotor: int  # 0..3
    efficiency_loss: Random  # fraction
    fault_time: float  # s


@dataclasses.dataclass(frozen=True)
class FailureRule:
    diverged: bool = True
    tilt_deg: float | None = None
    above: tuple = ()  # ((metric, bound), ...)

    def failed(self, results: dict) -> np.ndarray:
        diverged = np.asarray(results["diverged"], bool)
        out = diverged.copy() if self.diverged else np.zeros_like(diverged)
        if self.tilt_deg is not None:
            out |= np.asarray(results["peak_tilt"], float) > self.tilt_deg
        for metric, bound in self.above:
            out |= np.asarray(results[metric], float) > bound
        return out

    def describe(self) -> str:
        parts = (["diverged"] if self.diverged else []) + ([f"peak_tilt > {self.tilt_deg:g} deg"] if self.tilt_deg is not None else [])
        parts += [f"{m} > {b:g}" for m, b in self.above]
        return " or ".join(parts) if parts else "never"


@dataclasses.dataclass(frozen=True)
class Study:
    kind: str
    controllers: tuple
    column: str
    gains: tuple  # the Gains of each controller: its preset, or its gains file
    scenario: str
    trials: int
    seed: int
    uncertainty: tuple  # ((parameter, Spread), ...)
    initial: tuple  # (distribution, position (6,), velocity (6,)) absolute spreads
    parts: tuple  # ((kind, axis, ((field, Random), ...)), ...)
    wind: WindSpec | None
    sensors: SensorSpec | None
    actuators: ActuatorSpec | None
    failure: FailureRule
    intensity: str | None
    levels: tuple  # intensity values; (nan,) for a distribution study
    timing: object
    n_steps: int
    save_every: int
    step_axis: int
    controller_options: object
    effect_options: EffectOptions
    memory_budget_mb: float
    ecdf_metrics: tuple
    identity: dict
    output_dir: Path = Path("out/montecarlo")  # output.dir; the command's --out overrides it
    divergence_position_error: float = DIVERGENCE_POSITION_ERROR  # m, limits.divergence_position_error (the fly-away bound)

    @property
    def options(self) -> SimulationOptions:
        return SimulationOptions(n_steps=self.n_steps, save_every=self.save_every, step_axis=self.step_axis,
                                 controller=self.controller_options, effects=self.effect_options,
                                 divergence_position_error=self.divergence_position_error)

    @property
    def shape(self) -> tuple:
        return len(self.controllers), len(self.levels), self.trials

    @property
    def n_rollouts(self) -> int:
        return math.prod(self.shape)

    @property
    def dt(self) -> float:
        return float(self.timing.dt)


def _parse_uncertainty(table: dict) -> tuple:
    where = "uncertainty"
    check_keys(table, ("distribution", "inertia", "initial", *UNCERTAIN), where)
    default = read_choice(table, "distribution", where, DISTRIBUTIONS, "uniform")
    if "inertia" in table and any(k in table for k in ("inertia_x", "inertia_y", "inertia_z")):
        raise ConfigError("uncertainty.inertia sets all three inertias; remove it or the inertia_x/y/z keys")
    spreads = []
    for name in UNCERTAIN:
        key = "inertia" if name.startswith("inertia") and "inertia" in table else name
        if key not in table:
            continue
        value, field = table[key], f"{where}.{key}"
        if isinstance(value, dict):
            check_keys(value, ("distribution", "spread"), field, required=("spread",))
            distribution = read_choice(value, "distribution", field, DISTRIBUTIONS, default)
            percent = read_number(value, "spread", field, nonnegative=True)
            spread_key = f"{field}.spread"
        elif _is_number(value):
            distribution, percent, spread_key = default, read_number(table, key, where, nonnegative=True), field
        else:
            raise ConfigError(f"{field} must be a spread in % or {{distribution = \"uniform\" | \"normal\", spread = %}}; got {value!r}")
        _check_spread(name, distribution, percent, spread_key)
        spreads.append((name, Spread(distribution, percent)))
    initial = check_keys(table.get("initial", {}), ("distribution", "position", "velocity"), f"{where}.initial")
    init_dist = read_choice(initial, "distribution", f"{where}.initial", DISTRIBUTIONS, "normal")
    position = read_vector(initial, "position", f"{where}.initial", 6, (0.0,) * 6, nonnegative=True)
    velocity = read_vector(initial, "velocity", f"{where}.initial", 6, (0.0,) * 6, nonnegative=True)
    return tuple(spreads), (init_dist, position, velocity)


def _parse_parts(entries) -> tuple:
    if not isinstance(entries, list):
        raise ConfigError("disturbance must be an array of tables ([[disturbance]] with kind, axis and the part's fields)")
    parts, seen = [], set()
    for n, entry in enumerate(entries):
        where = f"disturbance[{n}]"
        kind, axis = read_part_kind(entry, where, seen)
        limits = {"start": (0.0, False), "time": (0.0, False), "width": (0.0, True), "frequency": (0.0, False), "std": (0.0, False)}
        fields = []
        for key in PART_KINDS[kind]:
            if key not in entry:
                continue  # the scenario's own value
            minimum, strict = limits.get(key, (None, False))
            fields.append((key, read_random(entry, key, where, minimum=minimum, strict_minimum=strict)))
        parts.append((kind, AXES.index(axis), tuple(fields)))
    return tuple(parts)


def _parse_wind(table: dict, dt: float) -> WindSpec:
    where = "wind"
    check_keys(table, ("turbulence", "w20_kt", "altitude", "mean_speed", "heading_deg", "drag_coefficient", "noise_hold"), where)
    if "turbulence" in table and "w20_kt" in table:
        raise ConfigError("wind: give turbulence (light, moderate, severe) or w20_kt, not both")
    if "w20_kt" in table:
        w20_kt = read_number(table, "w20_kt", where, nonnegative=True)
    else:
        w20_kt = wind.W20_KNOTS[read_choice(table, "turbulence", where, tuple(wind.W20_KNOTS), "light")]
    low, high = wind.LOW_ALTITUDE_RANGE
    altitude = read_number(table, "altitude", where, 10.0, positive=True)
    if not low <= altitude <= high:
        raise ConfigError(f"wind.altitude must be in [{low:.4g}, {high:.4g}] m (10 to 1000 ft, the low-altitude Dryden model); got {altitude}")
    mean = table.get("mean_speed", "profile")
    mean_speed = None if mean == "profile" else read_random(table, "mean_speed", where, minimum=0.0)
    heading = read_random(table, "heading_deg", where, Random("uniform", 0.0, 360.0))
    drag = read_random(table, "drag_coefficient", where, Random("fixed", 0.3), minimum=0.0)
    hold = _hold_steps(table, where, 0.01, dt)
    return WindSpec(w20_kt * wind.KNOT, altitude, mean_speed, heading, drag, hold)


def _hold_steps(table: dict, where: str, default: float, dt: float) -> int:
    """A sample-and-hold time (s) as a whole number >= 1 of steps (the one rule: ``readers.hold_steps``)."""
    return hold_steps(read_number(table, "noise_hold", where, default, positive=True), dt, f"{where}.noise_hold")


def _parse_sensors(table: dict, dt: float) -> SensorSpec:
    where = "sensors"
    check_keys(table, (*SENSOR_KEYS, "delay_steps", "noise_hold"), where)
    stds = [read_number(table, k, where, 0.0, nonnegative=True) for k in SENSOR_KEYS]
    delay = read_int(table, "delay_steps", where, 0, minimum=0, maximum=10_000, what="(steps of delay)")
    return SensorSpec(tuple(np.repeat(stds, 3).tolist()), delay, _hold_steps(table, where, dt, dt))


def _parse_actuators(table: dict, dt: float, rotor_speed: tuple | None) -> ActuatorSpec:
    """``[actuators]`` (motor lag, fault) with the rotor-speed range of ``[limits]`` (None: no saturation)."""
    where = "actuators"
    moved = {"saturation": "rotor saturation is on when [limits] gives rotor_speed_min or rotor_speed_max; delete it",
             "rotor_speed_min": "use limits.rotor_speed_min", "rotor_speed_max": "use limits.rotor_speed_max"}
    check_keys(table, ("motor_time_constant", "fault"), where, moved=moved)
    saturation = rotor_speed is not None
    speed_min, speed_max = rotor_speed if saturation else (0.0, 3000.0)
    tau = read_number(table, "motor_time_constant", where, 0.0, nonnegative=True)
    if 0 < tau < 2 * dt:  # RK4 is stable for dt / tau below about 2.8; keep a margin
        raise ConfigError(f"actuators.motor_time_constant ({tau} s) must be 0 (no lag) or >= 2 dt ({2 * dt:g} s) for the RK4 step")
    fault = check_keys(table.get("fault", {}), ("rotor", "efficiency_loss", "time"), f"{where}.fault")
    rotor = read_int(fault, "rotor", f"{where}.fault", 1, minimum=1, maximum=4, what="(rotors 1 to 4)")
    loss = read_random(fault, "efficiency_loss", f"{where}.fault", Random("fixed", 0.0), minimum=0.0, maximum=1.0)
    time = read_number(fault, "time", f"{where}.fault", 0.0, nonnegative=True)
    return ActuatorSpec(saturation, speed_min, speed_max, tau, rotor - 1, loss, time)


def _parse_failure(table: dict) -> FailureRule:
    where = "failure"
    check_keys(table, ("diverged", "tilt_deg", "above"), where)
    tilt = read_number(table, "tilt_deg", where, positive=True, maximum=180.0, what=" deg") if "tilt_deg" in table else None
    above = table.get("above", {})
    if not isinstance(above, dict):
        raise ConfigError(f"failure.above must be a table of metric = bound (e.g. max_error_x = 0.5), got {show(above)}")
    rules = []
    for metric in above:
        if metric not in METRICS:
            raise ConfigError(f"failure.above.{metric}: unknown metric {metric!r}; allowed: {', '.join(METRICS)}")
        rules.append((metric, read_number(above, metric, "failure.above")))
    return FailureRule(read_bool(table, "diverged", where, True), tilt, tuple(rules))


def _parse_levels(table: dict, spreads: tuple) -> tuple[str, tuple]:
    where = "intensity"
    check_keys(table, ("parameter", "values", "linspace"), where, required=("parameter",))
    parameter = read_choice(table, "parameter", where, tuple(INTENSITIES))
    given = [k for k in ("values", "linspace") if k in table]
    if len(given) != 1:
        raise ConfigError("intensity needs exactly one of values = [...] or linspace = [min, max, n]")
    if given[0] == "values":
        values = table["values"]
        if not isinstance(values, list) or not values or len(values) > MAX_LEVELS:
            raise ConfigError(f"intensity.values must be a list of 1 to {MAX_LEVELS} numbers (intensity levels; an empty grid is not allowed); got {show(values)}")
        if not all(_is_number(v) for v in values):
            raise ConfigError(f"intensity.values must hold finite numbers only; got {values!r}")
        levels = tuple(float(v) for v in values)
        key = "intensity.values"
    else:
        spec = table["linspace"]
        if not (isinstance(spec, list) and len(spec) == 3 and all(_is_number(v) for v in spec)):
            raise ConfigError(f"intensity.linspace must be [min, max, n]; got {spec!r}")
        low, high, n = spec
        if not float(n).is_integer() or not 1 <= n <= MAX_LEVELS:
            raise ConfigError(f"intensity.linspace: n must be an integer in [1, {MAX_LEVELS}] (intensity levels; an empty grid is not allowed); got {show(n)}")
        if low > high:
            raise ConfigError(f"intensity.linspace: min ({low}) must be <= max ({high})")
        levels = tuple(float(v) for v in np.linspace(low, high, int(n)))
        key = "intensity.linspace"
    if len(set(levels)) != len(levels):
        raise ConfigError(f"{key} holds a value twice; got {list(levels)}")
    if any(v < 0 for v in levels):
        raise ConfigError(f"{key} must be >= 0 ({INTENSITIES[parameter]}); got {list(levels)}")
    if parameter == "delay" and not all(v.is_integer() and v <= 10_000 for v in levels):
        raise ConfigError(f"{key}: a delay is a whole number of steps in [0, 10000]; got {list(levels)}")
    if parameter == "efficiency_loss" and max(levels) > 1:
        raise ConfigError(f"{key}: an efficiency loss is a fraction in [0, 1]; got {list(levels)}")
    if parameter == "spread":
        for name, spread in spreads or tuple((n, Spread("uniform", 0.0)) for n in UNCERTAIN):
            _check_spread(name, spread.distribution, max(levels), f"{key} (max, applied to {name})")
    return parameter, tuple(sorted(levels))


def _check_wind_resolved(spec: WindSpec, w20: float, dt: float) -> None:
    """The fastest Dryden filter must be resolved by the step (at the strongest wind, W20 in m/s)."""
    speed = wind.mean_wind_speed(spec.altitude, w20) if spec.mean_speed is None else spec.mean_speed.high
    shortest = float(np.min(wind.time_constants(wind.dryden_parameters(spec.altitude, w20).scale, speed)))
    if shortest < 10 * dt:
        raise ConfigError(f"wind: the fastest Dryden filter (T = L / V = {shortest:.3g} s) is under 10 dt; lower wind.mean_speed or raise wind.altitude")


def random_effect_options(spreads: tuple, wind_spec: WindSpec | None, sensors: SensorSpec | None, actuators: ActuatorSpec | None,
                          intensity: str | None = None, levels: tuple = (math.nan,)) -> EffectOptions:
    """The effects a study's (or a robust tuning job's) random inputs need compiled in."""
    uncertain = [n for n, s in spreads if s.percent > 0 or intensity == "spread"] or (list(UNCERTAIN) if intensity == "spread" else [])
    return EffectOptions(
        wind=wind_spec is not None,
        rotors=actuators is not None or bool({"thrust_coefficient", "drag_coefficient"} & set(uncertain)),
        motor_lag=bool(actuators and actuators.motor_time_constant > 0),
        sensors=sensors is not None,
        max_delay=int(max(levels)) if intensity == "delay" else (sensors.delay if sensors else 0),
        wind_hold=wind_spec.hold if wind_spec else 10,
        sensor_hold=sensors.hold if sensors else 1,
    )


@dataclasses.dataclass(frozen=True)
class RandomInputs:
    """What is drawn per trial, without a study around it: the blocks ``[uncertainty]``,
    ``[[disturbance]]``, ``[wind]`` and ``[sensors]`` as a study reads them, and the draw seed
    (``sampling.seed``). ``trials`` draws are made (trial t = index t, as in a study of that
    size); ``sampling.draw_level`` reads the same attributes from a ``Study``."""

    seed: int
    trials: int
    uncertainty: tuple
    initial: tuple
    parts: tuple
    wind: WindSpec | None
    sensors: SensorSpec | None
    actuators: ActuatorSpec | None = None
    intensity: str | None = None

    @property
    def effect_options(self) -> EffectOptions:
        return random_effect_options(self.uncertainty, self.wind, self.sensors, self.actuators)


RANDOM_BLOCKS = ("uncertainty", "disturbance", "wind", "sensors")


def parse_random_inputs(table: dict, dt: float, seed: int, trials: int) -> RandomInputs | None:
    """The random-input blocks of a config that is not a study (a robust tuning job), read by the
    study's own readers; None if it has none of them."""
    if not any(k in table for k in RANDOM_BLOCKS):
        return None
    spreads, initial = _parse_uncertainty(table.get("uncertainty", {}))
    wind_spec = _parse_wind(table["wind"], dt) if "wind" in table else None
    if wind_spec is not None:
        _check_wind_resolved(wind_spec, wind_spec.w20, dt)
    return RandomInputs(seed, trials, spreads, initial, _parse_parts(table.get("disturbance", [])), wind_spec,
                        _parse_sensors(table["sensors"], dt) if "sensors" in table else None)


def parse_study(table: dict, base_dir: Path = Path("."), max_rollouts: int | None = None, name: str = "study") -> Study:
    """Validate a study config (nothing is traced or compiled here); sized before any trial is drawn."""
    check_top(table, STUDY_KEYS, "study", required=("controller", "scenario"))
    kind = read_choice(table, "kind", "", KINDS, "distribution")
    memory = parse_memory(table, "study", max_rollouts)
    ctrl = parse_controller(table, "study", base_dir)
    controllers, column = ctrl.labels, ctrl.column
    (spec,) = parse_scenarios(table, "study")
    scenario = spec.name
    sampling = check_keys(table.get("sampling", {}), ("trials", "seed"), "sampling", moved={
        "method": "a study draws every trial at random; sampling.method applies to sweeps",
        "budget": "use sampling.trials (trials per controller and intensity)"})
    trials = read_int(sampling, "trials", "sampling", 100, minimum=1, maximum=memory.max_rollouts, what="(memory.max_rollouts)")
    seed = read_int(sampling, "seed", "sampling", 0, maximum=MAX_SEED, what="(seeds are uint32)")

    integ = parse_integration(table, "study", spec.horizon)
    dt, horizon, n_steps = integ.dt, integ.horizon, integ.n_steps
    check_scenario_holds([spec], dt)
    windows, step_axis = parse_metrics(table, spec.metrics, horizon, dt=dt)
    limits = parse_limits(table)
    controller_options, rotor_speed = apply_limits(parse_options(table), limits)

    spreads, initial = _parse_uncertainty(table.get("uncertainty", {}))
    parts = _parse_parts(table.get("disturbance", []))
    wind_spec = _parse_wind(table["wind"], dt) if "wind" in table else None
    sensors = _parse_sensors(table["sensors"], dt) if "sensors" in table else None
    actuators = _parse_actuators(table.get("actuators", {}), dt, rotor_speed) if "actuators" in table or rotor_speed else None
    failure = _parse_failure(table.get("failure", {}))

    intensity, levels = None, (math.nan,)
    if kind == "intensity":
        if "intensity" not in table:
            raise ConfigError("missing key 'intensity' (kind = \"intensity\" sweeps one intensity: parameter = wind | delay | efficiency_loss | spread, values = [...])")
        intensity, levels = _parse_levels(table["intensity"], spreads)
        check_size(len(controllers) * len(levels) * trials, memory,
                   f"controllers x intensity levels x sampling.trials = {len(controllers)} x {len(levels)} x {trials:,}")
        if intensity == "wind" and wind_spec is None:
            wind_spec = _parse_wind({}, dt)
        if intensity == "delay" and sensors is None:
            sensors = SensorSpec((0.0,) * 12, 0)
        if intensity == "efficiency_loss" and actuators is None:
            actuators = _parse_actuators({}, dt, None)
    elif "intensity" in table:
        raise ConfigError("intensity applies to kind = \"intensity\" only (this study's kind is \"distribution\")")
    else:
        check_size(len(controllers) * trials, memory, f"controllers x sampling.trials = {len(controllers)} x {trials:,}")

    if wind_spec is not None:
        _check_wind_resolved(wind_spec, max(levels) * wind.KNOT if intensity == "wind" else wind_spec.w20, dt)

    effect_options = random_effect_options(spreads, wind_spec, sensors, actuators, intensity, levels)

    output_dir = parse_output(table, f"out/montecarlo/{name}")
    plots = check_keys(table.get("plots", {}), ("ecdf", "envelope_points"), "plots")
    points = read_int(plots, "envelope_points", "plots", 200 if kind == "distribution" else 0, minimum=0, maximum=n_steps,
                      what="(the number of steps)")
    save_every = default_save_every(n_steps, points) if points else 0
    ecdf = read_names(plots, "ecdf", "plots", METRICS, ("mse_x", "max_error_x"), what="metrics")
    budget = memory.budget_mb
    return Study(
        kind=kind, controllers=tuple(controllers), column=column, gains=ctrl.gains, scenario=scenario, trials=trials, seed=seed,
        uncertainty=spreads, initial=initial, parts=parts, wind=wind_spec, sensors=sensors, actuators=actuators,
        failure=failure, intensity=intensity, levels=levels, timing=make_timing(dt, **windows, horizon=horizon),
        n_steps=n_steps, save_every=save_every, step_axis=step_axis, controller_options=controller_options,
        effect_options=effect_options, memory_budget_mb=budget, ecdf_metrics=tuple(ecdf), output_dir=output_dir,
        divergence_position_error=limits.divergence_position_error,
        identity={"config": {k: v for k, v in table.items() if k not in NOT_HASHED}, "quadjax": __version__, "job": "montecarlo",
                  "save_every": save_every,  # from plots.envelope_points: it changes the stored trajectories
                  # what the names stand for, so that an edited preset or scenario file makes a different job
                  "presets": {c: gains_to_table(g) for c, g in zip(controllers, ctrl.gains)},
                  "scenario": [spec.horizon, spec.metrics, jax.tree_util.tree_map(lambda x: np.asarray(x).tolist(), spec.scenario)]},
    )


def load_study(path, max_rollouts: int | None = None) -> Study:
    path = Path(path)
    return parse_study(load_toml(path), path.parent, max_rollouts, path.stem)
