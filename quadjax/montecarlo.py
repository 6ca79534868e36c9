"""Monte Carlo robustness studies: uncertain vehicles, wind, sensors, actuators and faults.

    quadjax montecarlo configs/studies/NAME.toml [--out DIR] [--resume]

A study runs every controller on the same N trials of one scenario (common random numbers: trial
t has the same vehicle, wind, noise and disturbance for every controller, and at every intensity).
Each trial draws, around the nominal model (Table I), which the controller keeps:

- the vehicle: mass, arm length, k_t, k_d and the three inertias, uniform or normal with a spread
  in % (uniform: half-width; normal: standard deviation, truncated at 3 sigma), and an initial-state
  offset;
- the disturbance: the scenario's paper families with randomised amplitude, timing, frequency and
  phase, and white noise of set intensity;
- the effects of ``quadjax.effects``: Dryden wind through drag (``quadjax.wind``), sensor noise, a
  measurement delay, rotor-speed saturation, motor lag and a loss of efficiency of one rotor.

Two kinds of study:

- ``distribution``: the distribution of every metric per controller over the N trials;
- ``intensity``: one intensity (``wind``: W20 in kt; ``delay``: steps; ``efficiency_loss``: the
  fraction of one rotor's thrust lost; ``spread``: the parameter spread in %) swept over a grid,
  N trials at each value; per controller the failure-rate curve and the intensity at which half
  the trials fail.

Failure is defined in the config: diverged, peak tilt beyond a limit, a metric beyond a bound.
It is evaluated after the run, so changing it does not invalidate the stored chunks (--resume
re-evaluates). Results in DIR: ``trials.csv`` (one row per trial: what was drawn, every metric,
diverged, failed), ``summary.csv`` (per controller and intensity, per metric over non-diverged
trials: mean, median, p95, p99, worst, CVaR_95), ``failure.csv`` (failure rate with its 95 % Wilson
interval), ``failure_intensity.csv`` (intensity studies), ``envelope.csv`` (p5 / median / p95 of the
tracking error |p - p_d| over time, distribution studies), ``summary.md`` and PNG plots (ECDFs of
metrics, the error envelope, failure rate against intensity).

Everything runs through ``quadjax.engine``: chunked, sharded, resumable, same seed same bits.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import zlib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from quadjax import __version__, wind
from quadjax.closed_loop import Scenario
from quadjax.config import (
    FLOAT_MAX, MAX_SEED, PART_KINDS, ConfigError, apply_limits, check_keys, check_scenario_holds, check_size, check_top,
    default_save_every, gains_to_table, hold_steps, is_finite, load_preset, load_scenario, load_toml, parse_controller,
    parse_integration, parse_limits, parse_memory, parse_metrics, parse_options, parse_output, parse_scenarios, read_bool,
    read_choice, read_int, read_names, read_number, read_vector, show,
)
from quadjax.disturbances import AXES, Disturbance
from quadjax.effects import EffectOptions, Effects
from quadjax.engine import Job, atomic_write_text, run_job
from quadjax.metrics import METRIC_NAMES
from quadjax.params import PAPER_VEHICLE, Vehicle
from quadjax.simulate import SimulationOptions, make_timing

KINDS = ("distribution", "intensity")
DISTRIBUTIONS = ("uniform", "normal")
TRUNCATION = 3.0
"""Normal draws are truncated at this many standard deviations (redrawn beyond), so that a finite
spread can never make a mass or an inertia negative."""
UNCERTAIN = ("mass", "arm_length", "thrust_coefficient", "drag_coefficient", "inertia_x", "inertia_y", "inertia_z")
INTENSITIES = {
    "wind": "W20 (kt)",
    "delay": "measurement delay (steps)",
    "efficiency_loss": "efficiency loss of one rotor (fraction)",
    "spread": "parameter spread (%)",
}
METRICS = tuple(m for m in METRIC_NAMES if m not in ("diverged", "divergence_time"))
STATISTICS = ("mean", "median", "p95", "p99", "worst", "cvar95")
Z95 = 1.959963984540054
MAX_LEVELS = 10_000  # intensity levels of one study
STUDY_KEYS = ("kind", "controller", "scenario", "sampling", "integration", "options", "limits", "metrics",
              "uncertainty", "disturbance", "wind", "sensors", "actuators", "failure", "intensity", "output", "plots", "memory")
NOT_HASHED = ("memory", "failure", "plots", "output")  # they do not change a single rollout
PART_FIELDS = {  # config field of a disturbance part -> Disturbance field
    "pulse": {"amplitude": "pulse_amplitude", "start": "pulse_start", "width": "pulse_width"},
    "step": {"amplitude": "step_amplitude", "time": "step_time"},
    "sine": {"amplitude": "sine_amplitude", "frequency": "sine_frequency", "phase": "sine_phase"},
    "noise": {"std": "noise_std"},
}
SENSOR_KEYS = ("position_std", "attitude_std", "velocity_std", "rate_std")


# --- random values -----------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Random:
    """A per-trial value: ``fixed`` (a), ``uniform`` on [a, b], or ``normal`` (mean a, std b, truncated)."""

    kind: str
    a: float
    b: float = 0.0

    @property
    def low(self) -> float:
        return self.a if self.kind != "normal" else self.a - TRUNCATION * self.b

    @property
    def high(self) -> float:
        return {"fixed": self.a, "uniform": self.b, "normal": self.a + TRUNCATION * self.b}[self.kind]

    @property
    def varies(self) -> bool:
        return self.kind != "fixed" and self.b != (self.a if self.kind == "uniform" else 0.0)

    def sample(self, seed: int, name: str, n: int) -> np.ndarray:
        if self.kind == "fixed":
            return np.full(n, self.a)
        if self.kind == "uniform":
            return self.a + unit_uniform(seed, name, n) * (self.b - self.a)
        return self.a + self.b * truncated_normal(seed, name, n)


def _stream(seed: int, name: str) -> np.random.Generator:
    """An independent generator per (study seed, quantity): adding a quantity changes no other draw."""
    return np.random.default_rng([seed, zlib.crc32(name.encode())])


def unit_uniform(seed: int, name: str, n: int) -> np.ndarray:
    return _stream(seed, name).random(n)


def truncated_normal(seed: int, name: str, n: int) -> np.ndarray:
    """Standard normal draws, each redrawn until |z| <= TRUNCATION (std 0.9866 at 3 sigma)."""
    rng = _stream(seed, name)
    z = rng.standard_normal(n)
    while True:
        bad = np.abs(z) > TRUNCATION
        if not bad.any():
            return z
        z[bad] = rng.standard_normal(int(bad.sum()))


def truncated_normal_std(k: float = TRUNCATION) -> float:
    """Standard deviation of a standard normal truncated to [-k, k]."""
    pdf = math.exp(-0.5 * k * k) / math.sqrt(2 * math.pi)
    mass = math.erf(k / math.sqrt(2))
    return math.sqrt(1.0 - 2.0 * k * pdf / mass)


def _is_number(v) -> bool:
    return is_finite(v)  # NaN, inf and beyond float32 refused (quadjax.config.readers)


def read_random(table: dict, key: str, where: str, default: Random | None = None, *, minimum=None, maximum=None,
                strict_minimum: bool = False) -> Random:
    """A number, ``{uniform = [low, high]}`` or ``{normal = [mean, std]}``; every value it can
    take (normal: within 3 sigma) must lie within [minimum, maximum] (> minimum when strict)."""
    name = f"{where}.{key}" if where else key
    if key not in table:
        if default is None:
            raise ConfigError(f"missing key {name!r} (a number, {{uniform = [low, high]}} or {{normal = [mean, std]}})")
        return default
    value = table[key]
    if _is_number(value):
        rv = Random("fixed", float(value))
    elif isinstance(value, dict):
        if len(value) != 1:
            raise ConfigError(f"{name} must be a number or one distribution: {{uniform = [low, high]}} or {{normal = [mean, std]}}; got {value!r}")
        (dist, params), = value.items()
        if dist not in DISTRIBUTIONS:
            raise ConfigError(f"{name}: unknown distribution {dist!r}; allowed: uniform = [low, high], normal = [mean, std]")
        if not (isinstance(params, list) and len(params) == 2 and all(_is_number(p) for p in params)):
            raise ConfigError(f"{name}.{dist} must be a list of two finite numbers (|x| <= {FLOAT_MAX:g}); got {show(params)}")
        a, b = float(params[0]), float(params[1])
        if dist == "uniform" and a > b:
            raise ConfigError(f"{name}.uniform: low ({a}) must be <= high ({b})")
        if dist == "normal" and b < 0:
            raise ConfigError(f"{name}.normal: std must be >= 0; got {b}")
        rv = Random(dist, a, b)
    else:
        raise ConfigError(f"{name} must be a finite number (|x| <= {FLOAT_MAX:g}), {{uniform = [low, high]}} or {{normal = [mean, std]}}; got {show(value)}")
    reach = f"can reach {rv.low:g}" if rv.kind != "fixed" else f"is {rv.a:g}"
    if minimum is not None and (rv.low <= minimum if strict_minimum else rv.low < minimum):
        raise ConfigError(f"{name} {reach}; it must stay {'>' if strict_minimum else '>='} {minimum:g}"
                          + (" (normal draws reach mean - 3 std)" if rv.kind == "normal" else ""))
    if maximum is not None and rv.high > maximum:
        raise ConfigError(f"{name} can reach {rv.high:g}; it must stay <= {maximum:g}")
    return rv


@dataclasses.dataclass(frozen=True)
class Spread:
    """Relative spread of a vehicle parameter: uniform half-width or normal std, in % of nominal."""

    distribution: str
    percent: float

    def factor(self, seed: int, name: str, n: int, percent: float | None = None) -> np.ndarray:
        """1 + spread * base draw, the base draw shared by every intensity (common random numbers)."""
        p = self.percent if percent is None else percent
        base = 2.0 * unit_uniform(seed, name, n) - 1.0 if self.distribution == "uniform" else truncated_normal(seed, name, n)
        return 1.0 + p / 100.0 * base


def _max_spread(distribution: str) -> float:
    """The spread (%) at which a draw can reach zero."""
    return 100.0 if distribution == "uniform" else 100.0 / TRUNCATION


def _check_spread(name: str, distribution: str, percent: float, where: str) -> None:
    if percent >= _max_spread(distribution):
        what = "inertia" if name.startswith("inertia") else name.replace("_", " ")
        raise ConfigError(
            f"{where} = {percent:g} % makes the {what} non-positive ({distribution} draws reach "
            f"{100 - percent * (1 if distribution == 'uniform' else TRUNCATION):g} % of nominal); allowed: a spread < "
            f"{_max_spread(distribution):.4g} % ({'half-width' if distribution == 'uniform' else 'std, truncated at 3 sigma'})"
        )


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

    @property
    def options(self) -> SimulationOptions:
        return SimulationOptions(n_steps=self.n_steps, save_every=self.save_every, step_axis=self.step_axis,
                                 controller=self.controller_options, effects=self.effect_options)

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
        if not isinstance(entry, dict):
            raise ConfigError(f"{where} must be a table")
        kind = read_choice(entry, "kind", where, tuple(PART_KINDS))
        check_keys(entry, ("kind", "axis", *PART_KINDS[kind]), where, required=("axis",))
        axis = read_choice(entry, "axis", where, AXES)
        if (kind, axis) in seen:
            raise ConfigError(f"{where}: a second {kind!r} part on axis {axis!r}; at most one of each kind per axis")
        seen.add((kind, axis))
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
    controller_options, rotor_speed = apply_limits(parse_options(table), parse_limits(table), plant=True)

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

    if wind_spec is not None:  # the fastest Dryden filter must be resolved by the step
        top = max(levels) * wind.KNOT if intensity == "wind" else wind_spec.w20
        speed = wind.mean_wind_speed(wind_spec.altitude, top) if wind_spec.mean_speed is None else wind_spec.mean_speed.high
        shortest = float(np.min(wind.time_constants(wind.dryden_parameters(wind_spec.altitude, top).scale, speed)))
        if shortest < 10 * dt:
            raise ConfigError(f"wind: the fastest Dryden filter (T = L / V = {shortest:.3g} s) is under 10 dt; lower wind.mean_speed or raise wind.altitude")

    uncertain = [n for n, s in spreads if s.percent > 0 or intensity == "spread"] or (list(UNCERTAIN) if intensity == "spread" else [])
    effect_options = EffectOptions(
        wind=wind_spec is not None,
        rotors=actuators is not None or bool({"thrust_coefficient", "drag_coefficient"} & set(uncertain)),
        motor_lag=bool(actuators and actuators.motor_time_constant > 0),
        sensors=sensors is not None,
        max_delay=int(max(levels)) if intensity == "delay" else (sensors.delay if sensors else 0),
        wind_hold=wind_spec.hold if wind_spec else 10,
        sensor_hold=sensors.hold if sensors else 1,
    )

    output_dir = parse_output(table, f"out/montecarlo/{name}")
    plots = check_keys(table.get("plots", {}), ("ecdf", "envelope_points"), "plots")
    points = read_int(plots, "envelope_points", "plots", 200 if kind == "distribution" else 0, minimum=0, maximum=n_steps,
                      what="(the number of steps)")
    save_every = default_save_every(n_steps, points) if points else 0
    ecdf = read_names(plots, "ecdf", "plots", METRICS, ("mse_x", "max_error_x"), what="metrics")
    budget = memory.budget_mb
    return Study(
        kind=kind, controllers=tuple(controllers), column=column, scenario=scenario, trials=trials, seed=seed,
        uncertainty=spreads, initial=initial, parts=parts, wind=wind_spec, sensors=sensors, actuators=actuators,
        failure=failure, intensity=intensity, levels=levels, timing=make_timing(dt, **windows, horizon=horizon),
        n_steps=n_steps, save_every=save_every, step_axis=step_axis, controller_options=controller_options,
        effect_options=effect_options, memory_budget_mb=budget, ecdf_metrics=tuple(ecdf), output_dir=output_dir,
        identity={"config": {k: v for k, v in table.items() if k not in NOT_HASHED}, "quadjax": __version__, "job": "montecarlo",
                  "save_every": save_every,  # from plots.envelope_points: it changes the stored trajectories
                  # what the names stand for, so that an edited preset or scenario file makes a different job
                  "presets": {c: gains_to_table(load_preset(c, column)) for c in controllers},
                  "scenario": [spec.horizon, spec.metrics, jax.tree_util.tree_map(lambda x: np.asarray(x).tolist(), spec.scenario)]},
    )


def load_study(path, max_rollouts: int | None = None) -> Study:
    path = Path(path)
    return parse_study(load_toml(path), path.parent, max_rollouts, path.stem)


# --- drawing the trials ------------------------------------------------------------------------


@dataclasses.dataclass
class Trials:
    """Every per-trial input, NumPy arrays with leading axes (levels, trials)."""

    vehicles: Vehicle
    disturbance: Disturbance
    initial_position: np.ndarray  # (L, T, 6)
    initial_velocity: np.ndarray  # (L, T, 6)
    effects: Effects
    seeds: np.ndarray  # (T,) uint32, shared by every level and controller
    columns: dict  # name -> (L, T): what was drawn, for trials.csv


def trial_seeds(seed: int, n: int) -> np.ndarray:
    """Distinct uint32 seeds for trials 0..n-1 (a fixed odd stride from the study seed)."""
    return ((np.uint64(seed) * np.uint64(0x9E3779B1) + np.arange(n, dtype=np.uint64)) % np.uint64(2**32)).astype(np.uint32)


def _level(study: Study, value: float, scen: Scenario) -> dict:
    """The trial inputs at one intensity (NaN: the study's own settings)."""
    T, seed = study.trials, study.seed
    columns = {}

    # Vehicle: every uncertain parameter is nominal * (1 + spread * base draw).
    spreads = dict(study.uncertainty)
    if study.intensity == "spread":
        spreads = {n: Spread(s.distribution, value) for n, s in (study.uncertainty or tuple((n, Spread("uniform", 0.0)) for n in UNCERTAIN))}
    vehicle = {}
    for name in Vehicle._fields:
        nominal = float(getattr(PAPER_VEHICLE, name))
        if name in spreads:
            vehicle[name] = nominal * spreads[name].factor(seed, f"vehicle.{name}", T)
        else:
            vehicle[name] = np.full(T, nominal)
        if name != "gravity":
            columns[name] = vehicle[name]

    # Initial state: the scenario's plus an absolute offset per axis.
    dist, pos_spread, vel_spread = study.initial
    offsets = []
    for label, spread_values in (("position", pos_spread), ("velocity", vel_spread)):
        out = np.zeros((T, 6))
        for i, s in enumerate(spread_values):
            if s > 0:
                name = f"initial.{label}.{AXES[i]}"
                base = 2.0 * unit_uniform(seed, name, T) - 1.0 if dist == "uniform" else truncated_normal(seed, name, T)
                out[:, i] = s * base
                columns[f"{AXES[i]}{'' if label == 'position' else '_dot'}0_offset"] = out[:, i]
        offsets.append(out)
    initial_position = np.asarray(scen.initial_position, float) + offsets[0]
    initial_velocity = np.asarray(scen.initial_velocity, float) + offsets[1]

    # Disturbance: the scenario's, with the configured parts drawn per trial.
    disturbance = {f: np.broadcast_to(np.asarray(getattr(scen.disturbance, f), float), (T,) + np.shape(getattr(scen.disturbance, f))).copy()
                   for f in Disturbance._fields}
    for kind, axis, fields in study.parts:
        for key, rv in fields:
            values = rv.sample(seed, f"disturbance.{kind}.{axis}.{key}", T)
            disturbance[PART_FIELDS[kind][key]][:, axis] = values
            if rv.varies:
                columns[f"{kind}_{AXES[axis]}_{key}"] = values

    # Effects.
    eff = {name: np.broadcast_to(v, (T,) + v.shape).copy() for name, v in _NEUTRAL.items()}
    if study.wind is not None:
        w = study.wind
        w20 = value * wind.KNOT if study.intensity == "wind" else w.w20
        speed = wind.mean_wind_speed(w.altitude, np.full(T, w20)) if w.mean_speed is None else w.mean_speed.sample(seed, "wind.mean_speed", T)
        heading = np.radians(w.heading.sample(seed, "wind.heading", T))
        params = wind.dryden_parameters(w.altitude, np.full(T, w20))
        eff["wind_mean"] = np.stack([speed * np.cos(heading), speed * np.sin(heading), np.zeros(T)], axis=-1)
        eff["wind_sigma"] = params.sigma
        eff["wind_time"] = wind.time_constants(params.scale, speed)
        eff["wind_heading"] = heading
        eff["drag"] = w.drag.sample(seed, "wind.drag", T)
        columns["w20_kt"] = np.full(T, w20 / wind.KNOT)
        columns["wind_mean_speed"] = speed
        if w.heading.varies:
            columns["wind_heading_deg"] = np.degrees(heading)
        if w.drag.varies:
            columns["drag"] = eff["drag"]
    if study.sensors is not None:
        eff["sensor_std"] = np.broadcast_to(np.asarray(study.sensors.std), (T, 12)).copy()
        delay = int(value) if study.intensity == "delay" else study.sensors.delay
        eff["delay"] = np.full(T, delay, np.int32)
        columns["delay_steps"] = eff["delay"]
    if study.actuators is not None:
        a = study.actuators
        if a.saturation:
            eff["speed_squared_min"] = np.full(T, a.speed_min**2)
            eff["speed_squared_max"] = np.full(T, a.speed_max**2)
        eff["motor_time_constant"] = np.full(T, a.motor_time_constant)
        loss = np.full(T, value) if study.intensity == "efficiency_loss" else a.efficiency_loss.sample(seed, "actuators.efficiency_loss", T)
        eff["rotor_efficiency"][:, a.fault_rotor] = 1.0 - loss
        eff["fault_time"] = np.full(T, a.fault_time)
        if study.intensity == "efficiency_loss" or a.efficiency_loss.varies or a.efficiency_loss.a:
            columns["efficiency_loss"] = loss
    return dict(vehicle=vehicle, disturbance=disturbance, initial_position=initial_position,
                initial_velocity=initial_velocity, effects=eff, columns=columns)


_NEUTRAL = {  # NumPy twin of ``effects.no_effects`` (no JAX op at parse or draw time)
    "wind_mean": np.zeros(3), "wind_sigma": np.zeros(3), "wind_time": np.ones(3), "wind_heading": np.zeros(()),
    "drag": np.zeros(()), "speed_squared_min": np.asarray(-np.inf), "speed_squared_max": np.asarray(np.inf),
    "motor_time_constant": np.zeros(()), "rotor_efficiency": np.ones(4), "fault_time": np.zeros(()),
    "sensor_std": np.zeros(12), "delay": np.zeros((), np.int32),
}


def draw_trials(study: Study) -> Trials:
    """Draw every trial of every intensity level (NumPy only; deterministic in the study seed)."""
    scen = load_scenario(study.scenario).scenario
    levels = [_level(study, v, scen) for v in study.levels]
    stack = lambda get: np.stack([get(lv) for lv in levels])
    vehicles = Vehicle(**{f: stack(lambda lv, f=f: lv["vehicle"][f]) for f in Vehicle._fields})
    disturbance = Disturbance(**{f: stack(lambda lv, f=f: lv["disturbance"][f]) for f in Disturbance._fields})
    effects = Effects(**{f: stack(lambda lv, f=f: lv["effects"][f]) for f in Effects._fields})
    names = list(dict.fromkeys(n for lv in levels for n in lv["columns"]))
    columns = {n: stack(lambda lv, n=n: lv["columns"][n]) for n in names}
    return Trials(vehicles, disturbance, stack(lambda lv: lv["initial_position"]), stack(lambda lv: lv["initial_velocity"]),
                  effects, trial_seeds(study.seed, study.trials), columns)


# --- the job -----------------------------------------------------------------------------------


def rollout_labels(study: Study, indices: np.ndarray):
    """(controller, level, trial) of global rollout indices (trial fastest)."""
    return np.unravel_index(np.asarray(indices), study.shape)


def tracking_error(saved) -> dict:
    """|p - p_d| (m) at every stored point, (N, P): what the envelope needs, not whole trajectories."""
    error = saved.position[..., :3] - saved.reference[..., :3]
    return {"error": jnp.sqrt(jnp.sum(error**2, axis=-1)).astype(jnp.float32)}


def build_job(study: Study, trials: Trials | None = None) -> Job:
    trials = trials or draw_trials(study)
    gains = [load_preset(c, study.column) for c in study.controllers]
    gains = jax.tree_util.tree_map(lambda *x: np.stack([np.asarray(v) for v in x]), *gains)
    reference = jax.tree_util.tree_map(np.asarray, load_scenario(study.scenario).scenario.reference)
    nominal = jax.tree_util.tree_map(lambda x: np.asarray(x, float), PAPER_VEHICLE)
    with_effects = study.effect_options.active
    as_float = lambda x: jnp.asarray(x, dtype=float)

    def make_inputs(indices):
        c, lvl, t = rollout_labels(study, indices)
        n = len(indices)
        pick = lambda tree: jax.tree_util.tree_map(lambda x: as_float(x[lvl, t]), tree)
        scenario = Scenario(
            reference=jax.tree_util.tree_map(lambda x: as_float(np.broadcast_to(x, (n,) + x.shape)), reference),
            disturbance=pick(trials.disturbance),
            initial_position=as_float(trials.initial_position[lvl, t]),
            initial_velocity=as_float(trials.initial_velocity[lvl, t]),
        )
        models = jax.tree_util.tree_map(lambda x: jnp.full((n,), x, dtype=float), nominal)
        inputs = (jax.tree_util.tree_map(lambda x: as_float(x[c]), gains), scenario, jnp.asarray(trials.seeds[t]), pick(trials.vehicles), models)
        if with_effects:
            effects = pick(trials.effects)._replace(delay=jnp.asarray(trials.effects.delay[lvl, t], jnp.int32))
            inputs = inputs + (effects,)
        return inputs

    return Job(study.n_rollouts, make_inputs, study.timing, study.options, METRICS, study.identity,
               trajectory=tracking_error if study.save_every else None)


# --- statistics --------------------------------------------------------------------------------


def wilson_interval(failures, n, z: float = Z95):
    """The Wilson score interval of a binomial proportion (95 % by default): (low, high)."""
    failures, n = np.asarray(failures, float), np.asarray(n, float)
    with np.errstate(invalid="ignore", divide="ignore"):
        p = failures / n
        denom = 1.0 + z * z / n
        centre = (p + z * z / (2 * n)) / denom
        half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # At k = 0 (k = n) the bound is exactly 0 (1); written out, it keeps a rounding residue.
    low = np.where(failures == 0, 0.0, np.clip(centre - half, 0.0, 1.0))
    high = np.where(failures == n, 1.0, np.clip(centre + half, 0.0, 1.0))
    return low, high


def tail_statistics(values) -> dict:
    """mean, median, p95, p99, worst and CVaR_95 (the mean of the worst ceil(5 %) values) of
    ``values`` (larger is worse); NaN for an empty set."""
    v = np.sort(np.asarray(values, float))
    if v.size == 0:
        return {s: math.nan for s in STATISTICS}
    tail = v[v.size - max(math.ceil(0.05 * v.size), 1):]
    return {
        "mean": float(v.mean()), "median": float(np.median(v)), "p95": float(np.percentile(v, 95)),
        "p99": float(np.percentile(v, 99)), "worst": float(v[-1]), "cvar95": float(tail.mean()),
    }


def half_failure_intensity(levels, rates):
    """The intensity at which the failure rate first reaches 1/2, by linear interpolation between
    grid values: (value, note); value is NaN with note '>' (never reached) or '<=' (already at
    the lowest value)."""
    levels, rates = np.asarray(levels, float), np.asarray(rates, float)
    hit = np.nonzero(rates >= 0.5)[0]
    if hit.size == 0:
        return math.nan, f"> {levels[-1]:g}"
    j = int(hit[0])
    if j == 0:
        return (float(levels[0]), "") if rates[0] == 0.5 else (math.nan, f"<= {levels[0]:g}")
    x0, x1, r0, r1 = levels[j - 1], levels[j], rates[j - 1], rates[j]
    return float(x0 + (0.5 - r0) / (r1 - r0) * (x1 - x0)), ""


@dataclasses.dataclass
class Analysis:
    """Everything derived from the results (arrays indexed [controller, level, trial])."""

    study: Study
    metrics: dict  # name -> (C, L, T)
    diverged: np.ndarray
    failed: np.ndarray
    error: np.ndarray | None  # (C, L, T, P) or None
    summary: list  # rows (controller, level, metric, n_valid, *STATISTICS)
    failure: list  # rows (controller, level, trials, diverged, failed, rate, low, high)
    half: list  # rows (controller, intensity_50, ci_low, ci_high, grid_below, grid_above, note)


def analyse(study: Study, results: dict) -> Analysis:
    C, L, T = study.shape
    order = np.argsort(results["index"])
    if len(order) != study.n_rollouts or not np.array_equal(np.asarray(results["index"])[order], np.arange(study.n_rollouts)):
        raise ValueError("results do not hold every rollout of the study exactly once")
    grid = lambda x: np.asarray(x)[order].reshape(C, L, T, *np.shape(x)[1:])
    metrics = {m: grid(results[m]).astype(float) for m in METRICS}
    diverged = grid(results["diverged"]).astype(bool)
    flat = {m: v.reshape(-1) for m, v in metrics.items()} | {"diverged": diverged.reshape(-1)}
    failed = study.failure.failed(flat).reshape(C, L, T)
    error = grid(results["error"]) if "error" in results else None
    summary, failure, half = [], [], []
    for c, name in enumerate(study.controllers):
        for lvl, level in enumerate(study.levels):
            ok = ~diverged[c, lvl]
            for m in METRICS:
                stats = tail_statistics(metrics[m][c, lvl][ok])
                summary.append((name, level, m, int(ok.sum()), *(stats[s] for s in STATISTICS)))
            k = int(failed[c, lvl].sum())
            low, high = wilson_interval(k, T)
            failure.append((name, level, T, int(diverged[c, lvl].sum()), k, k / T, float(low), float(high)))
        if study.kind == "intensity":
            rows = [r for r in failure if r[0] == name]
            rate = np.array([r[5] for r in rows])
            value, note = half_failure_intensity(study.levels, rate)
            # The intensities where the upper and the lower Wilson bounds reach 1/2 bracket it.
            low, _ = half_failure_intensity(study.levels, np.array([r[7] for r in rows]))
            high, _ = half_failure_intensity(study.levels, np.array([r[6] for r in rows]))
            # The grid values around the crossing: the interpolation cannot place it more finely.
            hit = np.nonzero(rate >= 0.5)[0]
            above = float(study.levels[hit[0]]) if hit.size else math.nan
            below = float(study.levels[hit[0] - 1]) if hit.size and hit[0] > 0 else math.nan
            half.append((name, value, low, high, below, above, note or ""))
    return Analysis(study, metrics, diverged, failed, error, summary, failure, half)


def envelope(analysis: Analysis, level: int = 0):
    """(time (P,), {controller: (p5, median, p95, n)}) of |p - p_d| over non-diverged trials."""
    study = analysis.study
    if analysis.error is None:
        return None
    time = np.arange(analysis.error.shape[-1]) * study.save_every * study.dt
    bands = {}
    for c, name in enumerate(study.controllers):
        ok = ~analysis.diverged[c, level]
        e = analysis.error[c, level][ok]
        if e.shape[0] == 0:
            bands[name] = (np.full(time.shape, np.nan),) * 3 + (0,)
        else:
            p5, p50, p95 = np.percentile(e, [5, 50, 95], axis=0)
            bands[name] = (p5, p50, p95, int(ok.sum()))
    return time, bands


# --- tables and plots --------------------------------------------------------------------------


def _format(v) -> str:
    if isinstance(v, (bool, np.bool_)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return "" if math.isnan(v) else f"{v:.7g}"
    return str(v)


def _write_csv(path: Path, header, rows) -> Path:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(header)
    for row in rows:
        writer.writerow([_format(v) for v in row])
    atomic_write_text(path, buffer.getvalue())
    return path


def _level_header(study: Study) -> list:
    return [study.intensity] if study.kind == "intensity" else []


def trial_rows(analysis: Analysis, trials: Trials):
    study = analysis.study
    C, L, T = study.shape
    names = list(trials.columns)
    header = ["controller", *_level_header(study), "trial", "seed", *names, *METRICS, "diverged", "divergence_time", "failed"]
    rows = []
    div_time = analysis.metrics.get("divergence_time")
    for c, name in enumerate(study.controllers):
        for lvl, level in enumerate(study.levels):
            cols = [trials.columns[n][lvl] for n in names]
            mets = [analysis.metrics[m][c, lvl] for m in METRICS]
            for t in range(T):
                rows.append([name, *([level] if study.kind == "intensity" else []), t, int(trials.seeds[t]),
                             *(float(x[t]) for x in cols), *(float(x[t]) for x in mets),
                             int(analysis.diverged[c, lvl, t]), float(div_time[c, lvl, t]) if div_time is not None else math.nan,
                             int(analysis.failed[c, lvl, t])])
    return header, rows


def write_results(study: Study, results: dict, out: Path, trials: Trials | None = None) -> tuple[dict, Analysis]:
    """Write every table and plot; returns ({name: path}, analysis)."""
    from quadjax import plots

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    trials = trials or draw_trials(study)
    results = dict(results)
    analysis = analyse(study, results)
    analysis.metrics["divergence_time"] = np.asarray(results["divergence_time"])[np.argsort(results["index"])].reshape(study.shape).astype(float)
    written = {}
    header, rows = trial_rows(analysis, trials)
    written["trials"] = _write_csv(out / "trials.csv", header, rows)
    level = _level_header(study)
    strip = (lambda r: r) if study.kind == "intensity" else (lambda r: (r[0], *r[2:]))
    written["summary"] = _write_csv(out / "summary.csv", ["controller", *level, "metric", "n_valid", *STATISTICS],
                                    [strip(r) for r in analysis.summary])
    written["failure"] = _write_csv(out / "failure.csv", ["controller", *level, "trials", "diverged", "failed", "failure_rate", "ci_low", "ci_high"],
                                    [strip(r) for r in analysis.failure])
    if study.kind == "intensity":
        written["failure_intensity"] = _write_csv(
            out / "failure_intensity.csv", ["controller", f"{study.intensity}_50", "ci_low", "ci_high", "grid_below", "grid_above", "note"],
            analysis.half)
    bands = envelope(analysis)
    if bands is not None:
        time, per = bands
        rows = [(name, float(t), float(b[0][i]), float(b[1][i]), float(b[2][i]), b[3]) for name, b in per.items() for i, t in enumerate(time)]
        written["envelope"] = _write_csv(out / "envelope.csv", ["controller", "time", "p5", "median", "p95", "n_valid"], rows)
        written["plot_envelope"] = plots.percentile_envelope(
            time, per, out / "envelope.png", f"tracking error |p - p_d|, p5-p95 and median over trials ({study.scenario})")
    for lvl, value in enumerate(study.levels if study.kind == "distribution" else ()):
        for m in study.ecdf_metrics:
            values = {name: analysis.metrics[m][c, lvl][~analysis.diverged[c, lvl]] for c, name in enumerate(study.controllers)}
            lost = {name: int(analysis.diverged[c, lvl].sum()) for c, name in enumerate(study.controllers)}
            written[f"plot_ecdf_{m}"] = plots.ecdf(values, out / f"ecdf_{m}.png", m, f"{m}: {study.trials} trials of {study.scenario}", diverged=lost)
    if study.kind == "intensity":
        rows = {name: tuple(np.array([r[k] for r in analysis.failure if r[0] == name]) for k in (5, 6, 7)) for name in study.controllers}
        half = {r[0]: r[1] for r in analysis.half}  # name -> intensity_50
        written["plot_failure"] = plots.failure_curves(
            np.asarray(study.levels), rows, out / "failure_rate.png", INTENSITIES[study.intensity],
            f"failure rate ({study.failure.describe()}), {study.trials} trials per value, 95 % Wilson intervals", half=half)
    written["summary_md"] = out / "summary.md"
    atomic_write_text(out / "summary.md", format_summary(analysis))
    return written, analysis


def format_summary(analysis: Analysis, metrics=None) -> str:
    """Markdown: failure rates with their intervals, headline metric statistics, failure intensities."""
    study = analysis.study
    metrics = metrics or study.ecdf_metrics
    lines = [f"# Monte Carlo study: {study.kind}, {study.scenario}, {study.trials} trials per controller"
             + (f" and {study.intensity} value" if study.kind == "intensity" else ""), "",
             f"Failure: {study.failure.describe()}. Statistics over non-diverged trials.", ""]
    if study.kind == "distribution":
        lines += ["| controller | failure rate [95 % CI] | " + " | ".join(f"{m} median / p95 / p99 / worst / CVaR95" for m in metrics) + " |",
                  "|---|---|" + "---|" * len(metrics)]
        for name, _, T, div, k, rate, low, high in analysis.failure:
            cells = []
            for m in metrics:
                row = next(r for r in analysis.summary if r[0] == name and r[2] == m)
                s = dict(zip(STATISTICS, row[4:]))
                cells.append(" / ".join(f"{s[x]:.3g}" for x in ("median", "p95", "p99", "worst", "cvar95")))
            lines.append(f"| {name} | {rate:.3f} [{low:.3f}, {high:.3f}] ({k}/{T}, {div} diverged) | " + " | ".join(cells) + " |")
    else:
        header = " | ".join(f"{v:g}" for v in study.levels)
        lines += [f"Failure rate against {INTENSITIES[study.intensity]}:", "", f"| controller | {header} |", "|---|" + "---|" * len(study.levels)]
        for name in study.controllers:
            rows = [r for r in analysis.failure if r[0] == name]
            lines.append(f"| {name} | " + " | ".join(f"{r[5]:.2f}" for r in rows) + " |")
        lines += ["", f"Intensity at which half the trials fail ({INTENSITIES[study.intensity]}), interpolated between the grid "
                  "values around the crossing; the Wilson bracket (where the interval's bounds reach 1/2) covers sampling "
                  "error only:", "", "| controller | 50 % | between grid values | Wilson bracket |", "|---|---|---|---|"]
        for name, value, low, high, below, above, note in analysis.half:
            v = f"{value:.4g}" if not math.isnan(value) else note
            grid = f"{below:g} and {above:g}" if not (math.isnan(below) or math.isnan(above)) else "-"
            bracket = f"[{low:.4g}, {high:.4g}]" if not (math.isnan(low) or math.isnan(high)) else "-"
            lines.append(f"| {name} | {v} | {grid} | {bracket} |")
    return "\n".join(lines) + "\n"


def run(study: Study, out_dir, *, resume: bool = False, progress: bool = True, resume_hint: str = "") -> tuple[dict, Analysis | None]:
    """Run (or resume) a parsed study into ``out_dir`` and write its results; returns ({name: path}, analysis)."""
    out = Path(out_dir)
    trials = draw_trials(study)
    job = build_job(study, trials)
    results = run_job(job, out, memory_budget_mb=study.memory_budget_mb, resume=resume, progress=progress, resume_hint=resume_hint)
    if results is None:  # a non-zero process of a multi-process run
        return {}, None
    return write_results(study, results, out, trials)


def run_study(config_path, out_dir=None, resume: bool = False, progress: bool = True,
              max_rollouts: int | None = None) -> tuple[dict, Analysis | None]:
    """Parse, run (or resume) and write a study config; returns ({name: path}, analysis)."""
    study = load_study(config_path, max_rollouts)
    out = Path(out_dir) if out_dir else study.output_dir
    per_rollout = len(METRICS) + 4 + (study.n_steps // study.save_every if study.save_every else 0)
    print(f"montecarlo: {len(study.controllers)} controllers x {len(study.levels)} levels x {study.trials:,} trials = "
          f"{study.n_rollouts:,} rollouts of {study.n_steps:,} steps; about {study.n_rollouts * per_rollout * 8 / 1e6:.3g} MB "
          "of results on the host")
    return run(study, out, resume=resume, progress=progress, resume_hint=f"quadjax montecarlo {config_path} --out {out} --resume")
