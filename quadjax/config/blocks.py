"""One parser per shared block, with one set of keys and one meaning in every config kind.

The kinds are ``simulate``, ``sweep``, ``study`` (``quadjax montecarlo``) and ``tune``. Shared:

    [controller]   preset (a name; a list of names where several run: sweep, study), column,
                   gains_file (instead of a preset: one path; in sweeps and studies a list of paths)
    scenario       a name; a list of names (sweep, tune); an inline scenario table (simulate)
    seeds          a seed set: a count N (seeds 0..N-1), a list, or {first, count}
                   (simulate: one seed; tune: [seeds] train / validation / test, each a seed set)
    [integration]  dt, horizon, save_every (simulate)
    [options]      k_estimate, attitude_derivatives, filter_frequency, filter_damping
    [limits]       rotor_speed_min, rotor_speed_max (rad/s; either one turns rotor limits on), tilt_deg,
                   divergence_position_error (m: a rollout farther from its reference counts as diverged)
    [metrics]      mse_window, max_error_window, step_window, steady_state_window, step_axis
    [output]       dir
    [memory]       budget_mb (sweep, study), max_rollouts (sweep, study, tune)

A key of the old dialect raises an error that names its replacement (``OLD_TOP_KEYS`` and the
``moved`` tables below). Defaults come from ``library.DEFAULTS``.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Callable

from quadjax.control import ATTITUDE_DERIVATIVES, K_ESTIMATES, ControllerOptions
from quadjax.errors import ConfigError
from quadjax.params import PAPER_VEHICLE, Vehicle

from quadjax.config.library import (
    COLUMNS, CONTROLLERS, DEFAULTS, METRIC_KEYS, ScenarioSpec, default_windows, load_gains_file, load_preset, load_scenario,
    parse_scenario, scenario_names,
)
from quadjax.config.readers import (
    MAX_SEED, check_int, check_keys, dotted, hold_steps, n_steps_for, read_choice, read_int, read_names, read_number,
    read_path, read_window, show,
)

KINDS = ("simulate", "sweep", "study", "tune")
MULTI = ("sweep", "study")  # the kinds that run several presets

OLD_TOP_KEYS = {  # the old dialect's top-level keys -> their replacement
    "controllers": "the presets are [controller] preset = [\"AIBC\", ...]",
    "column": "use controller.column",
    "scenarios": "use scenario = [\"hover_d6\", ...]",
    "seed": "use seeds = [N] (simulate) or sampling.seed (a study's draws)",
    "trials": "use sampling.trials",
    # keys that do not apply to a kind (check_top uses an entry only where the kind does not allow the key)
    "seeds": "a study draws its trials from sampling.seed (and sampling.trials per controller)",
    "memory": "[memory] applies to sweeps, studies and tuning jobs; a simulate config runs one rollout",
}


# --- [controller] ------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Controllers:
    """The gain sets a config runs: presets (Table II) of one column, or gains files."""

    labels: tuple  # preset names, or the gains file's stem
    gains: tuple  # Gains per label
    column: str  # the presets' column (hover, tracking); "" for a gains file
    gains_file: Path | tuple | None = None  # the file (several in a sweep or study), or None for presets

    @property
    def presets(self) -> tuple:
        return () if self.gains_file else self.labels


def parse_controller(top: dict, kind: str, base_dir: Path = Path(".")) -> Controllers:
    """``[controller]``: preset (+ column), or gains_file (one path; a list of paths in sweeps and studies)."""
    where = "controller"
    table = check_keys(top.get(where, {}), ("preset", "column", "gains_file"), where,
                       moved={"presets": "use controller.preset (a name or a list)"})
    if ("preset" in table) == ("gains_file" in table):
        raise ConfigError(f"{where} needs exactly one of 'preset' ({', '.join(CONTROLLERS)}) or 'gains_file' (a path)")
    if "gains_file" in table:
        if "column" in table:  # it would be silently ignored
            raise ConfigError(f"{where}.column applies to a preset only; a gains file holds one gain set")
        value = table["gains_file"]
        if isinstance(value, list) and kind not in MULTI:
            raise ConfigError(f"{where}.gains_file must be one path here (this config kind runs one gain set); got {show(value)}")
        if isinstance(value, list) and not value:
            raise ConfigError(f"{where}.gains_file must be a path or a non-empty list of paths; got []")
        entries = value if isinstance(value, list) else [value]
        paths = ((read_path(table, "gains_file", where, base_dir),) if not isinstance(value, list) else
                 tuple(read_path(dict(enumerate(value)), n, f"{where}.gains_file", base_dir) for n in range(len(value))))
        labels = tuple(path.stem for path in paths)
        twice = sorted({label for label in labels if labels.count(label) > 1})
        if twice:
            raise ConfigError(f"{where}.gains_file: two files are named {show(twice[0])} (a gains file's name labels its rows); "
                              f"got {show(value)}")
        gains = tuple(load_gains_file(path, f"{where}.gains_file") for path in paths)
        return Controllers(labels, gains, "", paths[0] if len(paths) == 1 else paths)
    presets = read_names(table, "preset", where, CONTROLLERS, single=kind not in MULTI, what="presets")
    column = read_choice(table, "column", where, COLUMNS, DEFAULTS["controller.column"])
    return Controllers(presets, tuple(load_preset(p, column) for p in presets), column)


# --- scenario ----------------------------------------------------------------------------------


def parse_scenarios(top: dict, kind: str) -> tuple:
    """``scenario``: a name, a list of names (sweep, tune), or an inline table (simulate)."""
    if "scenario" not in top:
        raise ConfigError(f"missing key 'scenario' (a scenario name from {', '.join(scenario_names())})")
    value = top["scenario"]
    if isinstance(value, dict):
        if kind != "simulate":
            raise ConfigError(f"scenario: an inline scenario table applies to simulate configs; a {kind} names scenarios from "
                              f"{', '.join(scenario_names())}")
        if "name" in value:
            raise ConfigError(f"scenario.name is not a key here: give the name as scenario = {show(value['name'])}, "
                              "or an inline scenario table (reference, horizon, disturbance, ...) without name")
        return (parse_scenario(value, "inline", "scenario"),)
    names = read_names(top, "scenario", "", scenario_names(), single=kind in ("simulate", "study"), what="scenarios")
    return tuple(load_scenario(n) for n in names)


def check_scenario_holds(specs, dt: float) -> None:
    """A scenario's noise hold follows the one rule for holds (``readers.hold_steps``) at this dt."""
    for spec in specs:
        where = "scenario.disturbance" if spec.name == "inline" else f"scenarios/{spec.name}.disturbance"
        hold_steps(float(spec.scenario.disturbance.noise_hold), dt, f"{where}.noise_hold")


# --- seeds -------------------------------------------------------------------------------------


def read_seed_set(value, where: str, max_count: int, what: str = "") -> tuple:
    """A count N (seeds 0..N-1), a list of distinct integers, or {first = F, count = N}; at most ``max_count`` seeds."""
    if isinstance(value, dict):
        check_keys(value, ("first", "count"), where, required=("count",))
        first = read_int(value, "first", where, 0, maximum=MAX_SEED, what="(seeds are uint32: at most 2^32 - 1)")
        count = read_int(value, "count", where, 0, minimum=1, maximum=max_count, what=what)
        if first + count - 1 > MAX_SEED:
            raise ConfigError(f"{where}: seeds must be at most {MAX_SEED} (seeds are uint32), got first + count - 1 = {first + count - 1}")
        return tuple(range(first, first + count))
    if isinstance(value, list):
        if not value:
            raise ConfigError(f"{where} must hold at least one seed (got none)")
        seen = set()
        for n, s in enumerate(value):
            check_int(s, dotted(where, n), maximum=MAX_SEED, what="(seeds are uint32: at most 2^32 - 1)")
            if s in seen:
                raise ConfigError(f"{where} lists seed {s} twice; got {show(value)}")
            seen.add(s)
        if len(value) > max_count:
            raise ConfigError(f"{where} holds {len(value)} seeds, more than {max_count}{' ' + what if what else ''}")
        return tuple(value)
    if isinstance(value, int) and not isinstance(value, bool):
        return tuple(range(check_int(value, where, minimum=1, maximum=max_count, what=what)))
    raise ConfigError(f"{where} must be a count, a list of seeds or {{first = F, count = N}}, got {show(value)}")


def parse_seeds(top: dict, kind: str, max_count: int) -> tuple:
    """Top-level ``seeds`` of a simulate (one seed, default 0) or sweep config (default 1: seed 0)."""
    what = "(memory.max_rollouts)" if kind != "simulate" else "(a simulate config runs one seed, e.g. seeds = [3])"
    seeds = read_seed_set(top.get("seeds", 1), "seeds", max_count, what)
    if kind == "simulate" and len(seeds) != 1:
        raise ConfigError(f"seeds: a simulate config runs one seed (e.g. seeds = [3]); got {show(top['seeds'])}")
    return seeds


# --- [integration] -----------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Integration:
    dt: float  # s
    horizon: float  # s
    n_steps: int
    save_every: int = 0  # steps between stored trajectory points (simulate); 0: none


def parse_integration(top: dict, kind: str, default_horizon: float | Callable[[float], float]) -> Integration:
    """``[integration]``: dt, horizon (default: the scenario's; a callable gets dt) and save_every (simulate)."""
    from quadjax.config.readers import default_save_every

    where = "integration"
    allowed = ("dt", "horizon", "save_every") if kind == "simulate" else ("dt", "horizon")
    table = check_keys(top.get(where, {}), allowed, where, moved={
        "save_every": "integration.save_every applies to simulate configs (a study's trajectories: plots.envelope_points)"})
    dt = read_number(table, "dt", where, DEFAULTS["integration.dt"], positive=True)
    default = default_horizon(dt) if callable(default_horizon) else default_horizon
    horizon = read_number(table, "horizon", where, default, positive=True)
    n_steps = n_steps_for(horizon, dt)
    save_every = 0
    if kind == "simulate":
        default_every = default_save_every(n_steps) if "save_every" not in table else 0
        save_every = read_int(table, "save_every", where, default_every, minimum=0, maximum=n_steps, what="(the number of steps)")
        if save_every and n_steps % save_every:
            raise ConfigError(f"integration.save_every ({save_every}) must divide the number of steps ({n_steps})")
    return Integration(dt, horizon, n_steps, save_every)


# --- [options] and [limits] --------------------------------------------------------------------


OPTION_KEYS = ("k_estimate", "attitude_derivatives", "filter_frequency", "filter_damping")
_MOVED_OPTIONS = {
    "tilt_limit_deg": "use limits.tilt_deg",
    "rotor_limits": "rotor limits are on when [limits] gives rotor_speed_min or rotor_speed_max; delete it",
    "rotor_speed_min": "use limits.rotor_speed_min",
    "rotor_speed_max": "use limits.rotor_speed_max",
}


def parse_options(top: dict) -> dict:
    """``[options]``: the controller's choices the paper leaves open (NOTES.md sections 2-4)."""
    where = "options"
    table = check_keys(top.get(where, {}), OPTION_KEYS, where, moved=_MOVED_OPTIONS)
    return {
        "k_estimate": read_choice(table, "k_estimate", where, K_ESTIMATES, DEFAULTS["options.k_estimate"]),
        "attitude_derivatives": read_choice(table, "attitude_derivatives", where, ATTITUDE_DERIVATIVES,
                                            DEFAULTS["options.attitude_derivatives"]),
        "filter_frequency": read_number(table, "filter_frequency", where, DEFAULTS["options.filter_frequency"], positive=True),
        "filter_damping": read_number(table, "filter_damping", where, DEFAULTS["options.filter_damping"], positive=True),
    }


LIMIT_KEYS = ("rotor_speed_min", "rotor_speed_max", "tilt_deg", "divergence_position_error")


@dataclasses.dataclass(frozen=True)
class Limits:
    """Physical limits: the rotors' speed range, the bound on the commanded tilt, and the fly-away
    bound (``SimulationOptions.divergence_position_error``)."""

    rotor_speed: tuple | None  # (min, max) rad/s; None: the paper's rotors, without limits
    tilt: float  # rad, bound on the commanded roll and pitch
    divergence_position_error: float = DEFAULTS["limits.divergence_position_error"]  # m


def parse_limits(top: dict) -> Limits:
    """``[limits]``: rotor_speed_min, rotor_speed_max (either turns the rotor limits on), tilt_deg,
    divergence_position_error."""
    where = "limits"
    table = check_keys(top.get(where, {}), LIMIT_KEYS, where,
                       moved={"tilt_limit_deg": "use limits.tilt_deg", "rotor_limits": _MOVED_OPTIONS["rotor_limits"]})
    speeds = None
    if "rotor_speed_min" in table or "rotor_speed_max" in table:
        low = read_number(table, "rotor_speed_min", where, DEFAULTS["limits.rotor_speed_min"], nonnegative=True)
        high = read_number(table, "rotor_speed_max", where, DEFAULTS["limits.rotor_speed_max"], positive=True)
        if low >= high:
            raise ConfigError(f"{where}.rotor_speed_min ({low}) must be < {where}.rotor_speed_max ({high})")
        speeds = (low, high)
    tilt = read_number(table, "tilt_deg", where, DEFAULTS["limits.tilt_deg"], positive=True)
    if tilt > 90.0:
        raise ConfigError(f"{where}.tilt_deg must be in (0, 90] deg, got {show(table['tilt_deg'])}")
    away = read_number(table, "divergence_position_error", where, DEFAULTS["limits.divergence_position_error"], positive=True)
    return Limits(speeds, math.radians(tilt), away)


def apply_limits(options: dict, limits: Limits) -> tuple[ControllerOptions, tuple | None]:
    """The one adapter from ``[options]`` + ``[limits]`` to the simulator's objects: the
    ``ControllerOptions`` (with the commanded-tilt bound, which is the controller's) and the
    rotor-speed range (rad/s, or None), which is the simulated vehicle's
    (``vehicle_with_limits``; applied by the rotor chain, ``EffectOptions(rotors=True)``)."""
    return ControllerOptions(**options, tilt_limit=limits.tilt), limits.rotor_speed


def vehicle_with_limits(rotor_speed: tuple | None, vehicle: Vehicle = PAPER_VEHICLE) -> Vehicle:
    """The simulated vehicle: ``vehicle`` with the rotor-speed range (rad/s), when there is one."""
    return vehicle if rotor_speed is None else vehicle.with_rotor_limits(*rotor_speed)


# --- [metrics] ---------------------------------------------------------------------------------


def parse_metrics(top: dict, defaults: dict, horizon: float, dt: float | None = None, kind: str = "simulate") -> tuple[dict, int]:
    """``[metrics]``: windows (s) and the step axis; the table overrides the scenario's ``defaults``.

    Returns ({mse, max_error, step, steady_state}: window) and the step axis index. With ``dt``
    every window must contain at least one integration step. In a tuning job only the loss's
    windows apply (mse_window, max_error_window), and max_error_window defaults to mse_window.
    """
    where = "metrics"
    keys = ("mse_window", "max_error_window") if kind == "tune" else METRIC_KEYS
    table = check_keys(top.get(where, {}), keys, where)
    base = default_windows(horizon, defaults)
    if kind == "tune":
        base["max_error_window"] = table.get("mse_window", base["mse_window"])
    merged = {**base, **table}

    def window(key):
        if key in table:
            return read_window(merged, key, where, None, horizon, dt)
        origin = "scenario.metrics" if key in defaults else "defaults"
        try:
            return read_window(merged, key, origin, None, horizon, dt)
        except ConfigError as exc:
            raise ConfigError(f"{exc} (the scenario's default; set {where}.{key} to override)") from None

    windows = {name[: -len("_window")]: window(name) for name in METRIC_KEYS if name.endswith("_window")}
    if kind == "tune":
        return windows, 0
    axis = read_choice({**defaults, **table}, "step_axis", where if "step_axis" in table else "scenario.metrics", ("x", "y", "z"),
                       DEFAULTS["metrics.step_axis"])
    return windows, ("x", "y", "z").index(axis)


# --- [output] and [memory] ---------------------------------------------------------------------


def parse_output(top: dict, default_dir: str) -> Path:
    """``[output]``: dir (the command's --out overrides it)."""
    where = "output"
    table = check_keys(top.get(where, {}), ("dir",), where, moved={
        "format": "CSV is the only format; delete output.format",
        "envelope_points": "use plots.envelope_points",
    })
    if "dir" in table and (not isinstance(table["dir"], str) or not table["dir"]):
        raise ConfigError(f"output.dir must be a path string, got {show(table['dir'])}")
    return Path(table.get("dir", default_dir))


@dataclasses.dataclass(frozen=True)
class Memory:
    budget_mb: float  # MB per chunk of rollouts (quadjax.engine)
    max_rollouts: int  # a larger job is refused before anything is built


def parse_memory(top: dict, kind: str, max_rollouts: int | None = None) -> Memory:
    """``[memory]``: budget_mb (sweep, study) and max_rollouts; ``max_rollouts`` (--max-rollouts) overrides the key."""
    from quadjax.engine import DEFAULT_MEMORY_BUDGET_MB

    where = "memory"
    keys = ("max_rollouts",) if kind == "tune" else ("budget_mb", "max_rollouts")
    table = check_keys(top.get(where, {}), keys, where, moved={"budget_mb": "memory.budget_mb applies to sweeps and studies"})
    budget = read_number(table, "budget_mb", where, float(DEFAULT_MEMORY_BUDGET_MB), positive=True, maximum=1e9, what=" MB")
    limit = read_int(table, "max_rollouts", where, DEFAULTS["memory.max_rollouts"], minimum=1, maximum=10**15)
    if max_rollouts is not None and (isinstance(max_rollouts, bool) or not isinstance(max_rollouts, int) or max_rollouts < 1):
        raise ConfigError(f"--max-rollouts must be an integer >= 1, got {max_rollouts!r}")
    return Memory(budget, max_rollouts if max_rollouts is not None else limit)


def check_size(n_rollouts: int, memory: Memory, what: str) -> None:
    """Refuse a job of more than ``memory.max_rollouts`` rollouts before anything is allocated."""
    if n_rollouts > memory.max_rollouts:
        raise ConfigError(f"{what} = {n_rollouts:,} rollouts, more than memory.max_rollouts = {memory.max_rollouts:,}; "
                          "shrink the job or raise memory.max_rollouts (or --max-rollouts)")


def check_top(top: dict, allowed, kind: str, required=()) -> dict:
    """The top-level keys of a ``kind`` config; old-dialect keys name their replacement."""
    return check_keys(top, allowed, "", required=required, moved={k: v for k, v in OLD_TOP_KEYS.items() if k not in allowed})


__all__ = [
    "Controllers", "Integration", "Limits", "Memory", "ScenarioSpec", "apply_limits", "vehicle_with_limits", "check_scenario_holds", "check_size",
    "check_top", "parse_controller", "parse_integration", "parse_limits", "parse_memory", "parse_metrics", "parse_options",
    "parse_output", "parse_scenarios", "parse_seeds", "read_seed_set",
]
