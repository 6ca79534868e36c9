"""Gain sweeps: a TOML config -> gain points x controllers x scenarios x seeds -> tidy tables and plots.

    quadjax sweep configs/sweeps/NAME.toml [--out DIR] [--resume]      (``main`` is the subcommand's runner)

Gain points are a grid, or random / Latin-hypercube / Sobol samples of ranges.

The rollouts run through ``quadjax.engine`` (chunked, sharded, resumable). Results in DIR:

- ``rollouts.csv``: one row per rollout: controller, scenario, point, every gain per axis, seed,
  the kept metrics and ``diverged``;
- ``aggregate.csv``: one row per (controller, scenario, gain point): mean, median, p95 and worst
  of each kept metric over the non-diverged seeds, and the divergence rate;
- ``best.csv`` and ``best_gains_<controller>.toml``: the best gain points by the objective, among
  the points that never diverged (``best_scores``; a gains file that ``quadjax simulate`` and
  ``quadjax reproduce --gains`` accept);
- ``heatmap_*.png`` (a metric over two varied gains) and ``slice_*.png`` (a metric against one
  gain, median with the 5-95 % spread over seeds).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from quadjax import __version__
from quadjax.config import (
    MAX_SEED, ConfigError, apply_limits, check_keys, check_number, check_scenario_holds, check_size, check_top, gains_to_table,
    is_finite, load_preset, load_scenario, load_toml, parse_controller, parse_integration, parse_limits, parse_memory,
    parse_metrics, parse_options, parse_output, parse_scenarios, parse_seeds, read_bool, read_choice, read_int, read_names,
    show, vehicle_with_limits, write_gains_file,
)
from quadjax.control import GAIN_NAMES, Gains
from quadjax.disturbances import AXES
from quadjax.effects import EffectOptions
from quadjax.engine import Job, run_job
from quadjax.errors import EXIT_INTERRUPTED, FilesystemError
from quadjax.io import write_csv
from quadjax.tree import broadcast, index, stack_numpy
from quadjax.metrics import METRIC_NAMES
from quadjax.params import PAPER_VEHICLE
from quadjax.simulate import SimulationOptions, make_timing

METHODS = ("grid", "random", "lhs", "sobol")
STATISTICS = ("mean", "median", "p95", "worst")
SWEEP_KEYS = ("controller", "scenario", "seeds", "keep", "vary", "sampling", "integration",
              "options", "limits", "metrics", "memory", "objective", "plots", "output")
DEFAULT_KEEP = ("mse_x", "mse_y", "mse_z", "max_error_x", "overshoot", "peak_tilt", "peak_rotor_speed")
VARY_KEYS = ("gain", "axes", "values", "linspace", "logspace", "range", "log")
GAIN_COLUMNS = tuple(f"{g}_{a}" for g in GAIN_NAMES if g != "delta" for a in AXES) + ("delta",)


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
    scenarios: tuple
    seeds: tuple
    keep: tuple
    varied: tuple
    points: np.ndarray  # (P, len(varied)) values of the varied gains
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
    def n_rollouts(self) -> int:
        return len(self.controllers) * len(self.scenarios) * len(self.points) * len(self.seeds)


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


def sample_points(varied: tuple, method: str, budget: int, seed: int) -> np.ndarray:
    """Gain points (P, D): the Cartesian grid, or ``budget`` samples (random, Latin hypercube, Sobol)."""
    if method == "grid":
        return np.array(list(itertools.product(*(v.values for v in varied))), dtype=float).reshape(-1, len(varied))
    d = len(varied)
    if method == "random":
        unit = np.random.default_rng(seed).random((budget, d))
    else:
        from scipy.stats import qmc

        if method == "lhs":
            unit = qmc.LatinHypercube(d=d, seed=seed).random(budget)
        else:
            import warnings

            with warnings.catch_warnings():  # balance needs a power-of-2 budget; any budget is allowed
                warnings.simplefilter("ignore", UserWarning)
                unit = qmc.Sobol(d=d, scramble=True, seed=seed).random(budget)
    low = np.array([v.low for v in varied])
    high = np.array([v.high for v in varied])
    logs = np.array([v.log for v in varied])
    linear = low + unit * (high - low)
    with np.errstate(divide="ignore"):
        logged = np.exp(np.log(np.where(logs, low, 1.0)) + unit * (np.log(np.where(logs, high, 1.0)) - np.log(np.where(logs, low, 1.0))))
    return np.where(logs, logged, linear)


def parse_sweep(table: dict, max_rollouts: int | None = None, name: str = "sweep") -> Sweep:
    """Validate a sweep config and size it (refused beyond memory.max_rollouts) before any point is built."""
    check_top(table, SWEEP_KEYS, "sweep", required=("controller", "scenario", "vary"))
    memory = parse_memory(table, "sweep", max_rollouts)
    controllers = parse_controller(table, "sweep")
    specs = parse_scenarios(table, "sweep")
    scenarios = tuple(spec.name for spec in specs)
    seeds = parse_seeds(table, "sweep", memory.max_rollouts)
    metric_names = tuple(m for m in METRIC_NAMES if m not in ("diverged", "divergence_time"))
    keep = read_names(table, "keep", "", metric_names, DEFAULT_KEEP, what="metrics")
    sampling = check_keys(table.get("sampling", {}), ("method", "budget", "seed"), "sampling",
                          moved={"trials": "sampling.trials applies to studies; a sweep samples sampling.budget points"})
    method = read_choice(sampling, "method", "sampling", METHODS, "grid")
    budget = 0
    if method != "grid":
        if "budget" not in sampling:
            raise ConfigError(f"sampling.budget (an integer >= 1) is required with sampling.method = {method!r}")
        budget = read_int(sampling, "budget", "sampling", 0, minimum=1, maximum=memory.max_rollouts, what="(memory.max_rollouts)")
    elif "budget" in sampling:
        raise ConfigError("sampling.budget is for method = random, lhs or sobol; a grid's size comes from its values")
    sample_seed = read_int(sampling, "seed", "sampling", 0, maximum=MAX_SEED, what="(seeds are uint32)")
    vary = table["vary"]
    if not isinstance(vary, list) or not vary:
        raise ConfigError("vary must be a non-empty array of tables ([[vary]] with gain = ...)")
    if len(vary) > 64:
        raise ConfigError(f"vary: at most 64 varied gains; got {len(vary)}")
    fixed = len(controllers.labels) * len(scenarios) * len(seeds)  # rollouts per gain point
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
    labels = [v.label for v in varied]
    for v, other in itertools.combinations(varied, 2):
        if v.gain == other.gain and set(v.axes) & set(other.axes) or (v.gain == other.gain == "delta"):
            raise ConfigError(f"vary: {v.label} and {other.label} set the same gain on the same axis")
    n_points = math.prod(len(v.values) for v in varied) if method == "grid" else budget
    n_rollouts = len(controllers.labels) * len(scenarios) * n_points * len(seeds)
    check_size(n_rollouts, memory, f"controllers x scenarios x points x seeds = {len(controllers.labels)} x {len(scenarios)} x {n_points:,} x {len(seeds)}")
    points = sample_points(varied, method, budget, sample_seed)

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
    return Sweep(
        controllers=controllers.labels, column=column, scenarios=scenarios, seeds=seeds, keep=keep,
        varied=varied, points=points, method=method,
        timing=make_timing(integ.dt, **windows, horizon=integ.horizon),
        options=SimulationOptions(n_steps=integ.n_steps, step_axis=step_axis, controller=controller_options,
                                  effects=EffectOptions(rotors=rotor_speed is not None),
                                  divergence_position_error=limits.divergence_position_error),
        vehicle=vehicle_with_limits(rotor_speed),
        memory_budget_mb=memory.budget_mb, objective=(objective_metric, objective_stat), heatmap=tuple(heatmap),
        identity={"config": {k: v for k, v in table.items() if k not in ("memory", "output")}, "quadjax": __version__,
                  # what the names stand for, so that an edited preset or scenario file makes a different job
                  "presets": {c: gains_to_table(load_preset(c, column)) for c in controllers.labels},
                  "scenarios": {spec.name: [spec.horizon, spec.metrics, jax.tree_util.tree_map(lambda x: np.asarray(x).tolist(), spec.scenario)]
                                for spec in specs}},
        output_dir=output_dir,
    )


def load_sweep(path, max_rollouts: int | None = None) -> Sweep:
    return parse_sweep(load_toml(path), max_rollouts, Path(path).stem)


# --- building the job --------------------------------------------------------------------------


def gain_table(sweep: Sweep) -> np.ndarray:
    """All gain vectors, (C, P, 49): the controller's preset with the point's values substituted."""
    out = np.empty((len(sweep.controllers), len(sweep.points), len(GAIN_COLUMNS)))
    for c, name in enumerate(sweep.controllers):
        base = load_preset(name, sweep.column)
        flat = np.concatenate([np.asarray(getattr(base, g), dtype=float).reshape(-1) for g in GAIN_NAMES])
        out[c] = flat
        for d, v in enumerate(sweep.varied):
            g = GAIN_NAMES.index(v.gain)
            columns = [len(GAIN_COLUMNS) - 1] if v.gain == "delta" else [g * 6 + a for a in v.axes]
            out[c][:, columns] = sweep.points[:, d : d + 1]
    return out


def _unflatten_gains(flat: np.ndarray) -> Gains:
    fields = {g: jnp.asarray(flat[:, i * 6 : (i + 1) * 6], dtype=float) for i, g in enumerate(GAIN_NAMES) if g != "delta"}
    return Gains(**fields, delta=jnp.asarray(flat[:, -1], dtype=float))


def rollout_labels(sweep: Sweep, indices: np.ndarray):
    """(controller, scenario, point, seed) indices of global rollout indices (seed fastest)."""
    shape = (len(sweep.controllers), len(sweep.scenarios), len(sweep.points), len(sweep.seeds))
    return np.unravel_index(indices, shape)


def build_job(sweep: Sweep) -> Job:
    gains = gain_table(sweep)
    scenarios = [load_scenario(s).scenario for s in sweep.scenarios]
    stacked = stack_numpy(scenarios)
    seeds = np.asarray(sweep.seeds)
    vehicle, model = sweep.vehicle, PAPER_VEHICLE

    def make_inputs(indices):
        c, s, p, k = rollout_labels(sweep, indices)
        n = len(indices)
        scen = jax.tree_util.tree_map(lambda x: jnp.asarray(x[s], dtype=float), stacked)
        return _unflatten_gains(gains[c, p]), scen, jnp.asarray(seeds[k]), broadcast(vehicle, n), broadcast(model, n)

    return Job(sweep.n_rollouts, make_inputs, sweep.timing, sweep.options, sweep.keep, sweep.identity)


# --- tables ----------------------------------------------------------------------------------


def _write_csv(path: Path, header, columns) -> None:
    cell = lambda v: f"{v:.7g}" if isinstance(v, (float, np.floating)) else v
    write_csv(path, header, ([cell(v) for v in row] for row in zip(*columns)))


def rollout_table(sweep: Sweep, results: dict) -> tuple[list, list]:
    index = results["index"]
    c, s, p, k = rollout_labels(sweep, index)
    gains = gain_table(sweep)[c, p]
    header = ["controller", "scenario", "point", *GAIN_COLUMNS, "seed", *sweep.keep, "diverged", "divergence_time"]
    columns = [np.asarray(sweep.controllers)[c], np.asarray(sweep.scenarios)[s], p, *gains.T, np.asarray(sweep.seeds)[k]]
    columns += [results[m].astype(float) for m in sweep.keep]
    columns += [results["diverged"].astype(int), results["divergence_time"].astype(float)]
    return header, columns


def aggregate(sweep: Sweep, results: dict) -> dict:
    """Statistics over seeds per (controller, scenario, point): arrays of shape (C, Sc, P)."""
    shape = (len(sweep.controllers), len(sweep.scenarios), len(sweep.points), len(sweep.seeds))
    order = np.argsort(results["index"])
    diverged = results["diverged"][order].reshape(shape)
    out = {"divergence_rate": diverged.mean(axis=-1)}
    for m in sweep.keep:
        values = np.where(diverged, np.nan, results[m][order].reshape(shape).astype(float))
        with np.errstate(all="ignore"), _quiet_nan():
            out[f"{m}_mean"] = np.nanmean(values, axis=-1)
            out[f"{m}_median"] = np.nanmedian(values, axis=-1)
            out[f"{m}_p95"] = np.nanpercentile(values, 95, axis=-1)
            out[f"{m}_worst"] = np.nanmax(values, axis=-1)
            out[f"{m}_p5"] = np.nanpercentile(values, 5, axis=-1)
    return out


class _quiet_nan:
    def __enter__(self):
        import warnings

        self._w = warnings.catch_warnings()
        self._w.__enter__()
        warnings.simplefilter("ignore", RuntimeWarning)

    def __exit__(self, *exc):
        self._w.__exit__(*exc)


def safe_points(divergence_rate: np.ndarray) -> np.ndarray:
    """(C, P) booleans: the points that diverged for no seed in any scenario (rates of shape (C, Sc, P))."""
    return divergence_rate.max(axis=1) == 0


def best_scores(score: np.ndarray, divergence_rate: np.ndarray) -> np.ndarray:
    """The scores (C, P) that a best point is chosen by: NaN for the points that may not be chosen.

    Per controller, the points that never diverged; where every point diverged for some seed,
    every point with a score (its statistic over the non-diverged seeds). A NaN score (every
    seed of every scenario diverged) is never chosen.
    """
    safe = safe_points(divergence_rate)
    allowed = np.where(safe.any(axis=1, keepdims=True), safe, True)
    return np.where(allowed, score, np.nan)


def write_results(sweep: Sweep, results: dict, out: Path, notes: list | None = None) -> dict:
    """Write every table, plot and gains file; return {name: path}.

    notes: if given, a list that receives a line per controller whose best point had to be
    chosen among diverged points, or could not be chosen at all.
    """
    from quadjax import plots

    notes = [] if notes is None else notes
    written = {}
    header, columns = rollout_table(sweep, results)
    _write_csv(out / "rollouts.csv", header, columns)
    written["rollouts"] = out / "rollouts.csv"
    stats = aggregate(sweep, results)
    C, Sc, P = len(sweep.controllers), len(sweep.scenarios), len(sweep.points)
    cc, ss, pp = (a.reshape(-1) for a in np.meshgrid(np.arange(C), np.arange(Sc), np.arange(P), indexing="ij"))
    stat_names = ["divergence_rate"] + [f"{m}_{s}" for m in sweep.keep for s in STATISTICS]
    header = ["controller", "scenario", "point", *(v.label for v in sweep.varied), "n_seeds", *stat_names]
    columns = [np.asarray(sweep.controllers)[cc], np.asarray(sweep.scenarios)[ss], pp, *sweep.points[pp].T,
               np.full(len(pp), len(sweep.seeds))] + [stats[n].reshape(-1) for n in stat_names]
    _write_csv(out / "aggregate.csv", header, columns)
    written["aggregate"] = out / "aggregate.csv"

    # Best points per controller: the objective statistic averaged over scenarios, among points
    # that never diverged; if every point diverged for some seed, among the points with a score
    # (said in a note); a point that diverged for every seed (score NaN) is never ranked.
    metric, statistic = sweep.objective
    with _quiet_nan():  # a point that diverged in every scenario scores NaN, without a warning
        score = np.nanmean(stats[f"{metric}_{statistic}"], axis=1)  # (C, P)
    rank_score = best_scores(score, stats["divergence_rate"])
    rows = []
    for c, name in enumerate(sweep.controllers):
        rankable = np.flatnonzero(np.isfinite(rank_score[c]))
        if not rankable.size:
            notes.append(f"{name}: every gain point diverged for every seed; no best point (no rows in best.csv, no best_gains_{name}.toml)")
            continue
        if not safe_points(stats["divergence_rate"])[c].any():
            notes.append(f"{name}: every gain point diverged for some seed; best.csv ranks them by their non-diverged seeds "
                         "(see its divergence_rate column)")
        ranking = rankable[np.argsort(rank_score[c, rankable], kind="stable")][: min(10, P)]
        for rank, p in enumerate(ranking):
            rows.append((name, rank + 1, int(p), *sweep.points[p], float(score[c, p]), float(stats["divergence_rate"][c, :, p].max())))
        best = ranking[0]
        gains = index(_unflatten_gains(gain_table(sweep)[c, best][None]), 0)
        path = out / f"best_gains_{name}.toml"
        write_gains_file(path, gains, f"best {name} point of a quadjax sweep: {metric} ({statistic} over seeds, mean over scenarios) = {score[c, best]:.6g}")
        written[f"best_gains_{name}"] = path
    best_header = ["controller", "rank", "point", *(v.label for v in sweep.varied), f"{metric}_{statistic}", "divergence_rate"]
    _write_csv(out / "best.csv", best_header, list(zip(*rows)))
    written["best"] = out / "best.csv"

    labels = [v.label for v in sweep.varied]
    for c, name in enumerate(sweep.controllers):
        for s, scen in enumerate(sweep.scenarios):
            key = f"{name}_{scen}"
            if sweep.heatmap:
                i, j = (labels.index(h) for h in sweep.heatmap)
                written[f"heatmap_{key}"] = plots.sweep_heatmap(
                    sweep.points[:, i], sweep.points[:, j], stats[f"{metric}_{statistic}"][c, s],
                    out / f"heatmap_{key}.png", labels[i], labels[j], f"{metric} ({statistic} over {len(sweep.seeds)} seeds): {name}, {scen}",
                    grid=sweep.method == "grid",
                )
            for d, label in enumerate(labels):
                written[f"slice_{key}_{d}"] = plots.sweep_slice(
                    sweep.points, d, stats[f"{metric}_median"][c, s], stats[f"{metric}_p5"][c, s], stats[f"{metric}_p95"][c, s],
                    rank_score[c], out / f"slice_{key}_{_safe(label)}.png", label, metric, f"{name}, {scen}", grid=sweep.method == "grid",
                )
    return written


def _safe(label: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in label).strip("_")


def run_sweep(config_path, out_dir=None, resume: bool = False, progress: bool = True, log=print,
              max_rollouts: int | None = None) -> dict:
    """Parse, run (or resume) and write a sweep; returns {name: path} of what was written.

    A write that fails (disk full) raises ``FilesystemError`` whose hint is the ``--resume``
    command: the finished chunks stay, and the resume writes the tables from them. ``log``
    receives a warning per controller whose best point could not be chosen among healthy points.
    """
    sweep = load_sweep(config_path, max_rollouts)
    out = Path(out_dir) if out_dir else sweep.output_dir
    host_mb = (sweep.n_rollouts * (len(sweep.keep) + 4) + sweep.points.size * (1 + len(GAIN_COLUMNS) * len(sweep.controllers))) * 8 / 1e6
    if jax.process_index() == 0:  # one line per job, not per process
        print(f"sweep: {len(sweep.controllers)} controllers x {len(sweep.scenarios)} scenarios x {len(sweep.points)} points x "
              f"{len(sweep.seeds)} seeds = {sweep.n_rollouts:,} rollouts of {sweep.options.n_steps:,} steps; "
              f"about {host_mb:.3g} MB of results on the host")
    job = build_job(sweep)
    hint = f"quadjax sweep {config_path} --out {out} --resume"
    results = run_job(job, out, memory_budget_mb=sweep.memory_budget_mb, resume=resume, progress=progress, resume_hint=hint)
    if results is None:  # a non-zero process of a multi-process run
        return {}
    notes = []
    try:
        written = write_results(sweep, results, out, notes)
    except FilesystemError as exc:
        raise exc.with_hint(f"every rollout is saved in {out}/chunks; free space, then resume with {hint}")
    for note in notes:
        log(f"warning: {note}")
    return written


def main(args) -> int:
    """``quadjax sweep``: run the config, print what was written (the plots as a count)."""
    from quadjax.engine import Interrupted, initialize_distributed

    initialize_distributed(args.coordinator, args.num_processes, args.process_id)
    try:
        written = run_sweep(args.config, args.out, resume=args.resume, progress=not args.quiet,
                            max_rollouts=getattr(args, "max_rollouts", None))
    except Interrupted:
        return EXIT_INTERRUPTED
    for name, path in written.items():
        if not name.startswith(("heatmap_", "slice_")):
            print(f"wrote {path}")
    plots = sum(name.startswith(("heatmap_", "slice_")) for name in written)
    if plots:
        print(f"wrote {plots} plots")
    return 0
