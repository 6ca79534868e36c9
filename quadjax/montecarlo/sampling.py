"""Monte Carlo draws: per-trial random values (fixed, uniform, truncated normal), relative spreads,
and every trial's inputs (NumPy only, deterministic in the study seed)."""

from __future__ import annotations

import dataclasses
import math
import zlib
from typing import TYPE_CHECKING

import numpy as np

from quadjax import wind
from quadjax.closed_loop import Scenario
from quadjax.config import FLOAT_MAX, ConfigError, is_finite, load_scenario, show
from quadjax.disturbances import AXES, Disturbance
from quadjax.effects import Effects
from quadjax.params import PAPER_VEHICLE, Vehicle

if TYPE_CHECKING:  # a type only: spec imports this module
    from quadjax.montecarlo.spec import Study


DISTRIBUTIONS = ("uniform", "normal")
TRUNCATION = 3.0
"""Normal draws are truncated at this many standard deviations (redrawn beyond), so that a finite
spread can never make a mass or an inertia negative."""
UNCERTAIN = ("mass", "arm_length", "thrust_coefficient", "drag_coefficient", "inertia_x", "inertia_y", "inertia_z")
PART_FIELDS = {  # config field of a disturbance part -> Disturbance field
    "pulse": {"amplitude": "pulse_amplitude", "start": "pulse_start", "width": "pulse_width"},
    "step": {"amplitude": "step_amplitude", "time": "step_time"},
    "sine": {"amplitude": "sine_amplitude", "frequency": "sine_frequency", "phase": "sine_phase"},
    "noise": {"std": "noise_std"},
}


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


def draw_level(study: Study, value: float, scen: Scenario) -> dict:
    """The trial inputs at one intensity (NaN: the study's own settings). ``study`` is a ``Study``
    or a ``spec.RandomInputs`` (the attributes trials, seed, uncertainty, initial, parts, wind,
    sensors, actuators and intensity are read)."""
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
        if name in UNCERTAIN:  # the physical parameters (not gravity, not the rotor limits)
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
        if a.saturation:  # the rotor limits are the simulated vehicle's
            vehicle["rotor_speed_min"] = np.full(T, a.speed_min)
            vehicle["rotor_speed_max"] = np.full(T, a.speed_max)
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
    "drag": np.zeros(()),
    "motor_time_constant": np.zeros(()), "rotor_efficiency": np.ones(4), "fault_time": np.zeros(()),
    "sensor_std": np.zeros(12), "delay": np.zeros((), np.int32),
}


def draw_trials(study: Study) -> Trials:
    """Draw every trial of every intensity level (NumPy only; deterministic in the study seed)."""
    scen = load_scenario(study.scenario).scenario
    levels = [draw_level(study, v, scen) for v in study.levels]
    stack = lambda get: np.stack([get(lv) for lv in levels])
    vehicles = Vehicle(**{f: stack(lambda lv, f=f: lv["vehicle"][f]) for f in Vehicle._fields})
    disturbance = Disturbance(**{f: stack(lambda lv, f=f: lv["disturbance"][f]) for f in Disturbance._fields})
    effects = Effects(**{f: stack(lambda lv, f=f: lv["effects"][f]) for f in Effects._fields})
    names = list(dict.fromkeys(n for lv in levels for n in lv["columns"]))
    columns = {n: stack(lambda lv, n=n: lv["columns"][n]) for n in names}
    return Trials(vehicles, disturbance, stack(lambda lv: lv["initial_position"]), stack(lambda lv: lv["initial_velocity"]),
                  effects, trial_seeds(study.seed, study.trials), columns)
