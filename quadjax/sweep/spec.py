"""The sweep config: its reader (``parse_sweep``, ``load_sweep``) and what it describes (``Sweep``, ``Varied``)."""

from __future__ import annotations

import csv
import dataclasses
import functools
import hashlib
import itertools
import math
import re
from pathlib import Path
from typing import Callable

import jax
import numpy as np

from quadjax import __version__
from quadjax.config import (
    MAX_SEED, ConfigError, apply_limits, check_keys, check_number, check_scenario_holds, check_size, check_top, gains_to_table,
    is_finite, load_toml, parse_controller, parse_integration, parse_limits, parse_memory,
    parse_metrics, parse_options, parse_output, parse_scenarios, parse_seeds, read_bool, read_choice, read_int, read_names,
    read_path, show, vehicle_with_limits,
)
from quadjax.control import GAIN_NAMES
from quadjax.disturbances import AXES
from quadjax.effects import EffectOptions
from quadjax.metrics import METRIC_NAMES
from quadjax.params import PAPER_VEHICLE
from quadjax.simulate import SimulationOptions, make_timing
from quadjax.sweep.points import sample_points

METHODS = ("grid", "random", "lhs", "sobol", "table")
STATISTICS = ("mean", "median", "p95", "worst")
SWEEP_KEYS = ("controller", "scenario", "seeds", "keep", "vary", "sampling", "integration",
              "options", "limits", "metrics", "memory", "objective", "plots", "output")
DEFAULT_KEEP = ("mse_x", "mse_y", "mse_z", "max_error_x", "overshoot", "peak_tilt", "peak_rotor_speed")
VARY_KEYS = ("gain", "axes", "values", "linspace", "logspace", "range", "log")


@dataclasses.dataclass(frozen=True)
class Varied:
    """One varied gain: which gain, on which axes (tied: one value for all of them), which values."""

    gain: str
    axes: tuple  # axis indices; () for delta
    values: tuple | None  # grid values, or None when sampled
    low: float = 0.0
    high: float = 0.0
    log: bool = False

    @property
    def label(self) -> str:
        if self.gain == "delta":
            return "delta"
        return f"{self.gain}[{','.join(AXES[a] for a in self.axes)}]" if len(self.axes) < 6 else self.gain


@dataclasses.dataclass(frozen=True)
class Sweep:
    controllers: tuple
    column: str
    gains: tuple  # the Gains each controller's points start from: its preset, or its gains file
    scenarios: tuple
    seeds: tuple
    keep: tuple
    varied: tuple
    samples: np.ndarray | None  # (budget, len(varied)) sampled points; None for a grid (computed per index)
    method: str
    timing: object
    options: SimulationOptions
    memory_budget_mb: float
    objective: tuple  # (metric, statistic)
    heatmap: tuple  # two labels of varied gains, or ()
    identity: dict
    output_dir: Path = Path("out/sweeps")  # output.dir; the command's --out overrides it
    vehicle: object = PAPER_VEHICLE  # the simulated vehicle, with its rotor limits (the model is Table I)

    @property
    def n_points(self) -> int:
        return math.prod(len(v.values) for v in self.varied) if self.samples is None else len(self.samples)

    @property
    def n_rollouts(self) -> int:
        return len(self.controllers) * len(self.scenarios) * self.n_points * len(self.seeds)

    def points_at(self, p: np.ndarray) -> np.ndarray:
        """Values of the varied gains at the gain points ``p``, (len(p), len(varied)).

        A grid point is computed from its index (the last varied gain fastest, as
        ``itertools.product``), so no more of a grid exists than the rows asked for.
        """
        p = np.asarray(p, dtype=np.int64)
        if self.samples is not None:
            return self.samples[p]
        digits = np.unravel_index(p, tuple(len(v.values) for v in self.varied))
        return np.stack([np.asarray(v.values, dtype=float)[i] for v, i in zip(self.varied, digits)], axis=-1).reshape(len(p), -1)

    @functools.cached_property
    def points(self) -> np.ndarray:
        """Every gain point, (P, len(varied)): for the tables and plots, which have a row per point."""
        return self.points_at(np.arange(self.n_points))


def _grid_values(entry: dict, where: str, room: "Callable[[str, int], None]") -> tuple:
    given = [k for k in ("values", "linspace", "logspace") if k in entry]
    if len(given) != 1:
        raise ConfigError(f"{where} needs exactly one of values, linspace = [min, max, n], logspace = [min, max, n] (or range with sampling)")
    key = given[0]
    spec = entry[key]
    if key == "values":
        if not isinstance(spec, list) or not spec:
            raise ConfigError(f"{where}.values must be a non-empty list of numbers; got {show(spec)}")
        values = tuple(check_number(v, f"{where}.values[{n}]") for n, v in enumerate(spec))
        if len(set(values)) != len(values):
            raise ConfigError(f"{where}.values holds a value twice; got {show(spec)}")
        room(f"{where}.values", len(values))
        return values
    if not (isinstance(spec, list) and len(spec) == 3):
        raise ConfigError(f"{where}.{key} must be [min, max, n]; got {show(spec)}")
    low = check_number(spec[0], f"{where}.{key}[0] (min)")
    high = check_number(spec[1], f"{where}.{key}[1] (max)")
    n = spec[2]
    if not is_finite(n) or not float(n).is_integer() or n < 1:
        raise ConfigError(f"{where}.{key}: n must be an integer >= 1 (an empty grid is not allowed); got {show(n)}")
    room(f"{where}.{key}", int(n))  # refuses a grid too large for memory.max_rollouts before its values exist
    if low > high:
        raise ConfigError(f"{where}.{key}: min ({low}) must be <= max ({high})")
    if key == "logspace":
        if low <= 0:
            raise ConfigError(f"{where}.logspace: min must be > 0; got {low}")
        return tuple(float(v) for v in np.geomspace(low, high, int(n)))
    return tuple(float(v) for v in np.linspace(low, high, int(n)))


def _parse_varied(entry, where: str, method: str, room) -> Varied:
    if not isinstance(entry, dict):
        raise ConfigError(f"{where} must be a table ([[vary]])")
    check_keys(entry, VARY_KEYS, where, required=("gain",))
    gain = read_choice(entry, "gain", where, GAIN_NAMES)
    if gain == "delta":
        if "axes" in entry:
            raise ConfigError(f"{where}.axes: delta is one scalar for all axes; remove axes")
        axes = ()
    else:
        axes = tuple(AXES.index(a) for a in read_names(entry, "axes", where, AXES, AXES, what="axes"))
    if method == "grid":
        for key in ("range", "log"):
            if key in entry:
                raise ConfigError(f"{where}.{key} is for sampling.method = random, lhs or sobol; with grid use values, linspace or logspace")
        values = _grid_values(entry, where, room)
        if any(v < 0 for v in values) or (gain in ("c_i", "delta") and any(v <= 0 for v in values)):
            raise ConfigError(f"{where}: gain values must be >= 0 ({gain} > 0); got {list(values)}")
        return Varied(gain, axes, values)
    for key in ("values", "linspace", "logspace"):
        if key in entry:
            raise ConfigError(f"{where}.{key} is for sampling.method = grid; with {method} use range = [min, max] (and log)")
    if "range" not in entry:
        raise ConfigError(f"{where}.range = [min, max] is required with sampling.method = {method!r}")
    spec = entry["range"]
    if not (isinstance(spec, list) and len(spec) == 2):
        raise ConfigError(f"{where}.range must be [min, max]; got {show(spec)}")
    low, high = check_number(spec[0], f"{where}.range[0] (min)"), check_number(spec[1], f"{where}.range[1] (max)")
    if low > high:
        raise ConfigError(f"{where}.range: min ({low}) must be <= max ({high})")
    log = read_bool(entry, "log", where, False)
    if low < 0 or (gain in ("c_i", "delta") and low <= 0) or (log and low <= 0):
        raise ConfigError(f"{where}.range: min must be >= 0 (> 0 for {gain if gain in ('c_i', 'delta') else 'log sampling'}); got {low}")
    return Varied(gain, axes, None, low, high, log)


_COLUMN = re.compile(r"^(?P<gain>[a-z_]+?)(?:_(?P<axis>[xyz]|phi|theta|psi)|\[(?P<axes>[a-z,]+)\])?$")


def _column_varied(header: str, where: str) -> Varied:
    """A points-table column: ``gain`` (all axes, tied), ``gain_axis`` (one axis), ``gain[ax,...]`` (tied axes), ``delta``."""
    match = _COLUMN.match(header.strip())
    gain = match and match["gain"]
    if gain not in GAIN_NAMES:
        raise ConfigError(f"{where}: unknown column {show(header)}; a column is a gain ({', '.join(GAIN_NAMES)}), "
                          "optionally with one axis (k_x) or tied axes (k[x,y])")
    names = [match["axis"]] if match["axis"] else match["axes"].split(",") if match["axes"] else []
    if gain == "delta" and names:
        raise ConfigError(f"{where}: column {show(header)}: delta is one scalar for all axes")
    if any(a not in AXES for a in names) or len(set(names)) != len(names):
        raise ConfigError(f"{where}: column {show(header)}: axes must be distinct names from {', '.join(AXES)}")
    axes = () if gain == "delta" else tuple(AXES.index(a) for a in names) if names else tuple(range(6))
    return Varied(gain, axes, None)


def read_points_table(path: Path, where: str, max_points: int) -> tuple:
    """(varied, points (P, D)) from a CSV of gain points: a header of gain columns, one row per point."""
    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{where}: cannot read {path}: {exc}") from None
    rows = [r for r in rows if any(cell.strip() for cell in r)]
    if len(rows) < 2:
        raise ConfigError(f"{where}: {path} needs a header of gain columns and at least one row of values")
    if len(rows) - 1 > max_points:
        raise ConfigError(f"{where}: {path} has {len(rows) - 1:,} points, more than memory.max_rollouts = {max_points:,} allows; "
                          "shrink the table or raise memory.max_rollouts (or --max-rollouts)")
    varied = tuple(_column_varied(h, f"{where} ({path.name})") for h in rows[0])
    points = np.empty((len(rows) - 1, len(varied)))
    for n, row in enumerate(rows[1:]):
        if len(row) != len(varied):
            raise ConfigError(f"{where}: {path.name} row {n + 2} has {len(row)} values for {len(varied)} columns")
        for d, (cell, v) in enumerate(zip(row, varied)):
            try:
                value = float(cell)
            except ValueError:
                value = math.nan
            if not is_finite(value) or value < 0 or (v.gain in ("c_i", "delta") and value <= 0):
                raise ConfigError(f"{where}: {path.name} row {n + 2}, column {rows[0][d]}: a gain must be a finite number >= 0 "
                                  f"(> 0 for c_i and delta); got {show(cell)}")
            points[n, d] = value
    return varied, points


def _table_points(table: dict, sampling: dict, base_dir: Path, max_points: int) -> tuple:
    """``sampling.method = "table"``: the gain points are the rows of ``sampling.file`` (a CSV); no [[vary]]."""
    for key in ("budget", "seed"):
        if key in sampling:
            raise ConfigError(f"sampling.{key} is for method = random, lhs or sobol; a table's points are its rows")
    if "vary" in table:
        raise ConfigError("vary does not apply with sampling.method = \"table\": the columns of sampling.file are the varied gains")
    if "file" not in sampling:
        raise ConfigError("sampling.file (a CSV of gain points) is required with sampling.method = \"table\"")
    path = read_path(sampling, "file", "sampling", base_dir)
    varied, points = read_points_table(path, "sampling.file", max(max_points, 1))
    _check_overlap(varied, "sampling.file")
    return varied, points, hashlib.sha256(path.read_bytes()).hexdigest()


def _check_overlap(varied: tuple, where: str) -> None:
    for v, other in itertools.combinations(varied, 2):
        if v.gain == other.gain and set(v.axes) & set(other.axes) or (v.gain == other.gain == "delta"):
            raise ConfigError(f"{where}: {v.label} and {other.label} set the same gain on the same axis")


def _varied_points(table: dict, sampling: dict, method: str, fixed: int, memory) -> tuple:
    """[[vary]] with a grid (points computed per index: samples None) or sampled ranges: (varied, samples)."""
    if "file" in sampling:
        raise ConfigError(f"sampling.file is for method = \"table\"; with {method} the points come from [[vary]]")
    budget = 0
    if method != "grid":
        if "budget" not in sampling:
            raise ConfigError(f"sampling.budget (an integer >= 1) is required with sampling.method = {method!r}")
        budget = read_int(sampling, "budget", "sampling", 0, minimum=1, maximum=memory.max_rollouts, what="(memory.max_rollouts)")
    elif "budget" in sampling:
        raise ConfigError("sampling.budget is for method = random, lhs or sobol; a grid's size comes from its values")
    sample_seed = read_int(sampling, "seed", "sampling", 0, maximum=MAX_SEED, what="(seeds are uint32)")
    if "vary" not in table:
        raise ConfigError("missing key 'vary' (an array of tables [[vary]] with gain = ...), or use sampling.method = \"table\"")
    vary = table["vary"]
    if not isinstance(vary, list) or not vary:
        raise ConfigError("vary must be a non-empty array of tables ([[vary]] with gain = ...)")
    if len(vary) > 64:
        raise ConfigError(f"vary: at most 64 varied gains; got {len(vary)}")
    size = {"points": 1}

    def room(key: str, n: int) -> None:
        """Refuse, before any value is built, a grid axis that takes the job past memory.max_rollouts."""
        if fixed * size["points"] * n > memory.max_rollouts:
            raise ConfigError(f"{key}: n = {n:,} makes the job at least {fixed * size['points'] * n:,} rollouts "
                              f"(controllers x scenarios x points x seeds), more than memory.max_rollouts = {memory.max_rollouts:,}; "
                              "shrink the grid or raise memory.max_rollouts (or --max-rollouts)")

    varied = []
    for n, v in enumerate(vary):
        varied.append(_parse_varied(v, f"vary[{n}]", method, room))
        size["points"] *= len(varied[-1].values) if varied[-1].values is not None else 1
    varied = tuple(varied)
    _check_overlap(varied, "vary")
    return varied, None if method == "grid" else sample_points(varied, method, budget, sample_seed)


def parse_sweep(table: dict, max_rollouts: int | None = None, name: str = "sweep", base_dir: Path = Path(".")) -> Sweep:
    """Validate a sweep config and size it (refused beyond memory.max_rollouts) before any point is built."""
    check_top(table, SWEEP_KEYS, "sweep", required=("controller", "scenario"))
    memory = parse_memory(table, "sweep", max_rollouts)
    controllers = parse_controller(table, "sweep", base_dir)
    specs = parse_scenarios(table, "sweep")
    scenarios = tuple(spec.name for spec in specs)
    seeds = parse_seeds(table, "sweep", memory.max_rollouts)
    metric_names = tuple(m for m in METRIC_NAMES if m not in ("diverged", "divergence_time"))
    keep = read_names(table, "keep", "", metric_names, DEFAULT_KEEP, what="metrics")
    sampling = check_keys(table.get("sampling", {}), ("method", "budget", "seed", "file"), "sampling",
                          moved={"trials": "sampling.trials applies to studies; a sweep samples sampling.budget points"})
    method = read_choice(sampling, "method", "sampling", METHODS, "grid")
    fixed = len(controllers.labels) * len(scenarios) * len(seeds)  # rollouts per gain point
    if method == "table":
        varied, samples, table_digest = _table_points(table, sampling, base_dir, memory.max_rollouts // fixed)
    else:
        varied, samples = _varied_points(table, sampling, method, fixed, memory)
        table_digest = None
    n_points = math.prod(len(v.values) for v in varied) if samples is None else len(samples)
    n_rollouts = len(controllers.labels) * len(scenarios) * n_points * len(seeds)
    check_size(n_rollouts, memory, f"controllers x scenarios x points x seeds = {len(controllers.labels)} x {len(scenarios)} x {n_points:,} x {len(seeds)}")
    labels = [v.label for v in varied]

    integ = parse_integration(table, "sweep", max(s.horizon for s in specs))
    check_scenario_holds(specs, integ.dt)
    windows, step_axis = parse_metrics(table, specs[0].metrics, integ.horizon)
    limits = parse_limits(table)
    controller_options, rotor_speed = apply_limits(parse_options(table), limits)
    objective = check_keys(table.get("objective", {}), ("metric", "statistic"), "objective")
    objective_metric = read_choice(objective, "metric", "objective", tuple(keep), keep[0])
    objective_stat = read_choice(objective, "statistic", "objective", STATISTICS, "mean")
    plots = check_keys(table.get("plots", {}), ("heatmap",), "plots")
    heatmap = plots.get("heatmap", labels[:2] if len(labels) >= 2 else [])
    if not isinstance(heatmap, list) or (heatmap and (len(heatmap) != 2 or any(h not in labels for h in heatmap) or heatmap[0] == heatmap[1])):
        raise ConfigError(f"plots.heatmap must be two of the varied gains ({', '.join(labels)}); got {show(heatmap)}")
    output_dir = parse_output(table, f"out/sweeps/{name}")
    column = controllers.column
    sweep = Sweep(
        controllers=controllers.labels, column=column, gains=controllers.gains, scenarios=scenarios, seeds=seeds, keep=keep,
        varied=varied, samples=samples, method=method,
        timing=make_timing(integ.dt, **windows, horizon=integ.horizon),
        options=SimulationOptions(n_steps=integ.n_steps, step_axis=step_axis, controller=controller_options,
                                  effects=EffectOptions(rotors=rotor_speed is not None),
                                  divergence_position_error=limits.divergence_position_error),
        vehicle=vehicle_with_limits(rotor_speed),
        memory_budget_mb=memory.budget_mb, objective=(objective_metric, objective_stat), heatmap=tuple(heatmap),
        identity={"config": {k: v for k, v in table.items() if k not in ("memory", "output")}, "quadjax": __version__,
                  # what the names stand for, so that an edited preset or scenario file makes a different job
                  "presets": {c: gains_to_table(g) for c, g in zip(controllers.labels, controllers.gains)},
                  "scenarios": {spec.name: [spec.horizon, spec.metrics, jax.tree_util.tree_map(lambda x: np.asarray(x).tolist(), spec.scenario)]
                                for spec in specs}},
        output_dir=output_dir,
    )
    if table_digest:  # the table's content, so that an edited table makes a different job
        sweep.identity["points_table"] = table_digest
    return sweep


def load_sweep(path, max_rollouts: int | None = None) -> Sweep:
    return parse_sweep(load_toml(path), max_rollouts, Path(path).stem, Path(path).parent)

