"""Tuning-job configs (``configs/tuning/*.toml``) parsed into a validated ``TuningConfig``.

Everything is checked here, before anything is traced or compiled, and every error is a
``quadjax.config.ConfigError`` that names its key: unknown tables and keys, unknown gain names,
bounds that exclude the initial value, learning rates <= 0, empty seed sets, validation or test
seeds that overlap the training seeds, windows outside the horizon.

Tables (see ``configs/tuning/iaibsmc_hover_d6.toml`` for a commented example):

    [controller]   preset + column, or gains_file: the initial gains (the shared block, docs/config.md)
    scenario       the loss's scenarios: a name or a list (default hover_d6)
    [options]      the controller options, [limits] rotor speeds and tilt: the shared blocks
    [integration]  dt, horizon (default: the end of the latest loss window)
    [metrics]      the loss's mse_window and max_error_window (default: each scenario's, and the MSE window)
    [parameters.NAME]  one table per tuned gain family: axes, bounds, transform, init
    [loss]         scenario_weights, axis weights, penalty weights, cvar
    [seeds]        train, validation, test (each {first, count} or a list), batch, shuffle_seed
    [optimizer]    method (gradient | population | sobol | cmaes), name, learning_rate, schedule, clip_norm,
                   steps, validate_every, patience; population, halving_every, survivors, cull_seeds,
                   screen, starts_files, sobol_seed, sigma (docs/tuning.md, "Methods")
    [gradient]     mode (forward | reverse), segment
    [checkpoint]   every
    [output]       dir
    [report]       enabled, scenarios, seeds, save_every
    [memory]       max_rollouts (the job's training and validation rollouts; --max-rollouts)
    [uncertainty], [[disturbance]], [wind], [sensors], [sampling] seed
                   a robust job: the random inputs of a Monte Carlo study (the study's blocks), seed s
                   flying trial s of their draw (``tuning.uncertainty``)
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from pathlib import Path

from quadjax.config import (
    FLOAT_MAX, MAX_SEED, ConfigError, apply_limits, check_keys, check_scenario_holds, check_size, check_top, is_finite, load_toml,
    n_steps_for, parse_controller, parse_integration, parse_limits, parse_memory, parse_metrics, parse_options, parse_output,
    parse_scenarios, read_bool, read_choice, read_int, read_names, read_number, read_seed_set, scenario_names, show,
)
from quadjax.control import Gains
from quadjax.rollout import DIVERGENCE_POSITION_ERROR

from tuning.loss import GRADIENT_MODES, LossTerms
from tuning.optimizer_config import (  # noqa: F401  (re-exported: the [optimizer] block)
    MAX_SEEDS, MAX_STEPS_OPTIMIZER, METHODS, OPTIMIZER_KEYS, OPTIMIZERS, POPULATION_KEYS, SCHEDULES, OptimizerConfig,
    parse_optimizer,
)
from tuning.params import AXES, TRANSFORMS, TUNABLE, Entry, ParamSpec

TOP_KEYS = ("description", "controller", "scenario", "options", "limits", "integration", "metrics", "parameters", "loss",
            "seeds", "optimizer", "gradient", "checkpoint", "output", "report", "memory",
            "sampling", "uncertainty", "disturbance", "wind", "sensors")  # the last five: a robust job (tuning.uncertainty)
PARAMETER_KEYS = ("axes", "bounds", "transform", "init")
LOSS_KEYS = ("scenario_weights", "axis_weights", "max_error_weight", "max_error_power",
             "effort_weight", "tilt_weight", "tilt_penalty_deg", "actuator_weight", "divergence_weight", "cvar",
             "train_saturation")
MOVED_LOSS_KEYS = {
    "scenarios": "the scenarios are scenario = [\"hover_d6\", ...] and their weights loss.scenario_weights = {hover_d6 = 1.0}",
    "mse_window": "use metrics.mse_window",
    "max_error_window": "use metrics.max_error_window",
}
SEED_KEYS = ("train", "validation", "test", "batch", "shuffle_seed")
REPORT_KEYS = ("enabled", "scenarios", "seeds", "save_every", "horizon")
DEFAULT_SCENARIO = "hover_d6"  # the loss's scenario when a job names none
DEFAULT_REPORT_SCENARIOS = ("hover_d1", "hover_d2", "hover_d3", "hover_d4", "hover_d5", "hover_d6",
                            "ellipse", "spiral", "ellipse_d6", "spiral_d6")


@dataclasses.dataclass(frozen=True)
class ReportConfig:
    enabled: bool = True
    scenarios: tuple = DEFAULT_REPORT_SCENARIOS
    seeds: int = 32  # held-out seeds for scenarios with noise other than the training ones (the first of seeds.test)
    save_every: int = 20
    horizon: float | None = None  # s, cap on each scenario's own horizon (small runs); None: the scenario's


@dataclasses.dataclass(frozen=True)
class TuningConfig:
    """A validated tuning job."""

    name: str
    description: str
    label: str  # where the initial gains come from, e.g. "IAIBSMC (hover)"
    base_gains: Gains
    spec: ParamSpec
    controller_options: object  # quadjax.control.ControllerOptions
    rotor_limits: tuple | None  # (Omega_min, Omega_max) rad/s of the simulated vehicle, or None
    dt: float
    horizon: float
    n_steps: int
    scenario_names: tuple
    scenario_weights: tuple
    mse_windows: tuple  # per scenario (start, end)
    max_error_windows: tuple
    terms: LossTerms
    train_saturation: bool  # clip the rotors in the training rollouts (validation and report always do, if on)
    train_seeds: tuple
    validation_seeds: tuple
    test_seeds: tuple
    batch: int
    shuffle_seed: int
    optimizer: OptimizerConfig
    gradient: str
    segment: int
    checkpoint_every: int
    output_dir: Path
    report: ReportConfig
    fingerprint: str  # hash of everything that determines the optimisation (for --resume)
    source: dict = dataclasses.field(repr=False, compare=False, default_factory=dict)
    n_rollouts: int = 0  # training and validation rollouts at most (early stopping can end sooner)
    divergence_position_error: float = DIVERGENCE_POSITION_ERROR  # m, limits.divergence_position_error (the fly-away bound)
    random_inputs: object = None  # quadjax.montecarlo.spec.RandomInputs of a robust job (tuning.uncertainty), else None

    @property
    def search_dt(self) -> float | None:
        """s: the step of a Sobol or CMA-ES search's rounds when coarser than dt
        (``optimizer.search_dt``), else None (the rounds run at dt)."""
        h = self.optimizer.search_dt
        return h if h and h != self.dt else None

    @property
    def search_steps(self) -> int:
        """Steps of a search round's rollouts (``n_steps`` without a coarser search step)."""
        return self.n_steps if self.search_dt is None else round(self.horizon / self.search_dt)

    @property
    def effect_options(self):
        """The effects a robust job's draws need compiled in (None: a nominal job)."""
        return None if self.random_inputs is None else self.random_inputs.effect_options


# --- pieces ----------------------------------------------------------------------------------


def _axis_groups(value, where: str) -> list:
    """"all" (one tied group), "per_axis" (six groups) or a list of groups like ["x y", "z"]."""
    if value == "all":
        return [tuple(range(6))]
    if value == "per_axis":
        return [(i,) for i in range(6)]
    if not isinstance(value, list) or not value or not all(isinstance(g, str) for g in value):
        raise ConfigError(f"{where} must be \"all\", \"per_axis\" or a list of axis groups like [\"x y\", \"z\"]; got {value!r}")
    groups, used = [], set()
    for text in value:
        names = text.replace(",", " ").split()
        if not names:
            raise ConfigError(f"{where}: an empty axis group {text!r}")
        for n in names:
            if n not in AXES:
                raise ConfigError(f"{where}: unknown axis {n!r}; axes: {', '.join(AXES)}")
            if n in used:
                raise ConfigError(f"{where}: axis {n!r} appears twice (in two groups)")
            used.add(n)
        groups.append(tuple(AXES.index(n) for n in names))
    return groups


def parse_parameters(table, base: Gains, label: str, where: str = "parameters") -> ParamSpec:
    if not isinstance(table, dict) or not table:
        raise ConfigError(f"[{where}] must name at least one gain to tune; tunable: {', '.join(TUNABLE)}")
    entries = []
    for name, sub in table.items():
        pwhere = f"{where}.{name}"
        if name not in TUNABLE:
            extra = " (delta, the boundary layer of eq. 20, is fixed)" if name == "delta" else ""
            raise ConfigError(f"{pwhere}: unknown parameter {name!r}{extra}; tunable: {', '.join(TUNABLE)}")
        check_keys(sub, PARAMETER_KEYS, pwhere, required=("bounds",))
        groups = _axis_groups(sub.get("axes", "all"), f"{pwhere}.axes")
        bounds = sub["bounds"]
        if (not isinstance(bounds, list) or len(bounds) != 2
                or not all(is_finite(b) for b in bounds)):
            raise ConfigError(f"{pwhere}.bounds must be [low, high] (two finite numbers within float32, |x| <= {FLOAT_MAX:g}), got {bounds!r}")
        low, high = float(bounds[0]), float(bounds[1])
        default_transform = "log" if low > 0 else "linear"
        transform = read_choice(sub, "transform", pwhere, TRANSFORMS, default_transform)
        if not 0 <= low < high:
            raise ConfigError(f"{pwhere}.bounds must satisfy 0 <= low < high, got {bounds!r}")
        if transform == "log" and low <= 0:
            raise ConfigError(f"{pwhere}.bounds: a log transform needs low > 0, got {bounds!r}; use transform = \"linear\"")
        inits = sub.get("init")
        if inits is not None:
            inits = [inits] * len(groups) if isinstance(inits, (int, float)) and not isinstance(inits, bool) else inits
            if (not isinstance(inits, list) or len(inits) != len(groups)
                    or not all(is_finite(v) for v in inits)):
                raise ConfigError(f"{pwhere}.init must be a number or one number per axis group ({len(groups)}), got {sub['init']!r}")
        for n, axes in enumerate(groups):
            names = " ".join(AXES[i] for i in axes)
            if inits is not None:
                init, origin = float(inits[n]), f"{pwhere}.init"
            else:
                values = {float(getattr(base, name)[i]) for i in axes}
                if len(values) > 1:
                    raise ConfigError(
                        f"{pwhere}.axes: the tied group {names!r} has different initial values {sorted(values)} in {label}; "
                        f"split the group or give {pwhere}.init")
                init, origin = values.pop(), label
            if not low <= init <= high:
                raise ConfigError(
                    f"{pwhere}.bounds [{low:g}, {high:g}] exclude the initial value {init:g} on {names} (from {origin})")
            entries.append(Entry(name, tuple(axes), low, high, init, transform))
    try:
        return ParamSpec(tuple(entries))
    except ValueError as exc:
        raise ConfigError(f"{where}: {exc}") from None


def parse_seed_set(value, where: str) -> tuple:
    """A seed set (``quadjax.config.read_seed_set``): a count, {first = F, count = N} or a list of distinct seeds."""
    return read_seed_set(value, where, MAX_SEEDS, "(seeds in one set)")


def _overlap(a, b) -> list:
    return sorted(set(a) & set(b))


def parse_seeds(table: dict, where: str = "seeds"):
    check_keys(table, SEED_KEYS, where, required=("train", "validation"))
    train = parse_seed_set(table["train"], f"{where}.train")
    validation = parse_seed_set(table["validation"], f"{where}.validation")
    test = parse_seed_set(table.get("test", {"first": 1_000_000, "count": 256}), f"{where}.test")
    for name, seeds, other_name, other in (("validation", validation, "train", train), ("test", test, "train", train),
                                           ("test", test, "validation", validation)):
        common = _overlap(seeds, other)
        if common:
            shown = ", ".join(str(s) for s in common[:5]) + (", ..." if len(common) > 5 else "")
            raise ConfigError(f"{where}.{name} overlaps {where}.{other_name} (seeds {shown}); held-out seeds must be new")
    batch = read_int(table, "batch", where, min(8, len(train)), minimum=1, maximum=len(train))
    shuffle = read_int(table, "shuffle_seed", where, 0, maximum=MAX_SEED)
    return train, validation, test, batch, shuffle


def _scenario_weights(value, names: tuple, where: str) -> tuple:
    """{name = weight} over the job's scenarios (default 1.0 each); at least one weight > 0."""
    value = {} if value is None else value
    if not isinstance(value, dict):
        raise ConfigError(f"{where} must be a table of scenario names and weights, e.g. {{ hover_d6 = 1.0 }}; got {show(value)}")
    for name in value:
        if name not in names:
            raise ConfigError(f"{where}.{name}: not a scenario of this job; scenario = {show(list(names))}")
    out = tuple((name, read_number(value, name, where, 1.0, nonnegative=True)) for name in names)
    if not any(w > 0 for _, w in out):
        raise ConfigError(f"{where}: at least one scenario weight must be > 0")
    return out


# --- the whole job -------------------------------------------------------------------------------


def parse_tuning(table: dict, name: str = "job", base_dir: Path = Path("."), max_rollouts: int | None = None) -> TuningConfig:
    check_top(table, TOP_KEYS, "tune", required=("controller", "parameters", "seeds"))
    description = table.get("description", name)
    if not isinstance(description, str):
        raise ConfigError(f"description must be a string, got {show(description)}")
    controllers = parse_controller(table, "tune", base_dir)
    label, base = controllers.labels[0], controllers.gains[0]
    if controllers.column:
        label = f"{label} ({controllers.column})"
    limits = parse_limits(table)
    options, rotor_limits = apply_limits(parse_options(table), limits)
    spec = parse_parameters(table["parameters"], base, label)

    loss = check_keys(table.get("loss", {}), LOSS_KEYS, "loss", moved=MOVED_LOSS_KEYS)
    specs = parse_scenarios(table if "scenario" in table else {**table, "scenario": DEFAULT_SCENARIO}, "tune")
    weights = _scenario_weights(loss.get("scenario_weights"), tuple(s.name for s in specs), "loss.scenario_weights")
    axis_weights = loss.get("axis_weights", [1.0, 0.0, 0.0])
    if (not isinstance(axis_weights, list) or len(axis_weights) != 3
            or not all(is_finite(w) and w >= 0 for w in axis_weights)):
        raise ConfigError(f"loss.axis_weights must be three finite numbers >= 0 (x, y, z), got {show(axis_weights)}")

    # Windows first against the longest scenario, then the horizon defaults to the latest window end.
    longest = max(s.horizon for s in specs)
    per_scenario = {}

    def latest_window_end(dt: float) -> float:
        for s in specs:
            per_scenario[s.name] = parse_metrics(table, s.metrics, longest, dt=dt, kind="tune")[0]
        return max(max(w["mse"][1], w["max_error"][1]) for w in per_scenario.values())

    integ = parse_integration(table, "tune", latest_window_end)
    if not per_scenario:
        latest_window_end(integ.dt)
    dt, horizon, n_steps = integ.dt, integ.horizon, integ.n_steps
    check_scenario_holds(specs, dt)
    mse_windows = [per_scenario[s.name]["mse"] for s in specs]
    max_windows = [per_scenario[s.name]["max_error"] for s in specs]
    for w_list, key in ((mse_windows, "mse_window"), (max_windows, "max_error_window")):
        for s, w in zip(specs, w_list):
            if w[1] > horizon + 1e-9:
                raise ConfigError(f"metrics.{key} {list(w)} of {s.name} ends after integration.horizon ({horizon} s)")

    tilt_limit_deg = math.degrees(options.tilt_limit)
    actuator_weight = read_number(loss, "actuator_weight", "loss", 0.0, nonnegative=True)
    if actuator_weight > 0 and rotor_limits is None:
        raise ConfigError("loss.actuator_weight acts on the rotor-speed limits; give limits.rotor_speed_max (or set the weight to 0)")
    tilt_penalty = read_number(loss, "tilt_penalty_deg", "loss", tilt_limit_deg, positive=True)
    if tilt_penalty > 90:
        raise ConfigError(f"loss.tilt_penalty_deg must be in (0, 90], got {tilt_penalty}")
    cvar = read_number(loss, "cvar", "loss", 1.0, positive=True)
    if cvar > 1:
        raise ConfigError(f"loss.cvar must be in (0, 1] (the fraction of worst seeds averaged), got {cvar}")
    power = read_number(loss, "max_error_power", "loss", 8.0)
    if power < 2:
        raise ConfigError(f"loss.max_error_power must be >= 2, got {power}")
    terms = LossTerms(
        axis_weights=tuple(float(w) for w in axis_weights),
        max_error_weight=read_number(loss, "max_error_weight", "loss", 0.0, nonnegative=True),
        max_error_power=power,
        effort_weight=read_number(loss, "effort_weight", "loss", 0.0, nonnegative=True),
        tilt_weight=read_number(loss, "tilt_weight", "loss", 0.0, nonnegative=True),
        tilt_penalty=math.radians(tilt_penalty),
        actuator_weight=actuator_weight,
        rotor_speed_bounds=rotor_limits,
        divergence_weight=read_number(loss, "divergence_weight", "loss", 1.0, nonnegative=True),
        cvar_fraction=cvar,
    )

    train_saturation = read_bool(loss, "train_saturation", "loss", True)
    train, validation, test, batch, shuffle = parse_seeds(check_keys(table["seeds"], SEED_KEYS, "seeds"))
    optimizer = parse_optimizer(table.get("optimizer", {}), base_dir=base_dir)
    memory = parse_memory(table, "tune", max_rollouts)
    per_step = batch * len(specs)
    if optimizer.method == "gradient":
        n_rollouts = optimizer.steps * per_step + (optimizer.steps // optimizer.validate_every + 1) * len(validation) * len(specs)
        what = (f"optimizer.steps x seeds.batch x scenarios + validations = {optimizer.steps:,} x {batch} x "
                f"{len(specs)} + {optimizer.steps // optimizer.validate_every + 1} x {len(validation)} x {len(specs)}")
    else:
        K = optimizer.population
        cullings = (optimizer.steps // optimizer.halving_every + 1) if optimizer.method == "population" and optimizer.halving_every else 1
        selection = 2 * K * len(validation) * len(specs)
        n_rollouts = (optimizer.steps * K * per_step + optimizer.screen * per_step
                      + (cullings * K * optimizer.cull_seeds * len(specs) if optimizer.method == "population" else 0) + selection)
        what = (f"optimizer.steps x population x seeds.batch x scenarios + screening + cullings + selection = {optimizer.steps:,} x {K} x "
                f"{batch} x {len(specs)} + ...")
    check_size(n_rollouts, memory, what)
    grad = check_keys(table.get("gradient", {}), ("mode", "segment"), "gradient")
    mode = read_choice(grad, "mode", "gradient", GRADIENT_MODES, "forward")
    segment = read_int(grad, "segment", "gradient", 0, minimum=0, maximum=n_steps, what="(the number of steps)")
    if segment and n_steps % segment:
        raise ConfigError(f"gradient.segment ({segment}) must divide the number of steps ({n_steps})")
    if segment and mode != "reverse":
        raise ConfigError("gradient.segment (checkpointed scan) applies to mode = \"reverse\" only")
    checkpoint = check_keys(table.get("checkpoint", {}), ("every",), "checkpoint")
    every = read_int(checkpoint, "every", "checkpoint", 10, minimum=1, maximum=max(optimizer.steps, 10), what="(optimizer.steps)")
    out_dir = parse_output(table, f"out/tune/{name}")
    report = check_keys(table.get("report", {}), REPORT_KEYS, "report")
    rep_scenarios = read_names(report, "scenarios", "report", scenario_names(), DEFAULT_REPORT_SCENARIOS, what="scenarios")
    rep = ReportConfig(
        enabled=read_bool(report, "enabled", "report", True),
        scenarios=tuple(rep_scenarios),
        seeds=read_int(report, "seeds", "report", min(32, len(test)), minimum=1, maximum=len(test)),
        save_every=read_int(report, "save_every", "report", 20, minimum=1, maximum=n_steps, what="(the number of steps)"),
        horizon=read_number(report, "horizon", "report", 0.0, positive=True) if "horizon" in report else None,
    )
    random_inputs = _parse_random_inputs(table, dt, (*train, *validation, *test))
    if optimizer.search_dt:
        _check_search_dt(optimizer.search_dt, dt, horizon, specs, random_inputs)
    determining = {k: table.get(k) for k in ("controller", "scenario", "options", "limits", "integration", "metrics", "parameters",
                                             "loss", "seeds", "optimizer", "gradient")}
    # A robust job's blocks (only when given, so that a nominal job's fingerprint stays as it was).
    determining.update({k: table[k] for k in ("sampling", "uncertainty", "disturbance", "wind", "sensors") if k in table})
    fingerprint = hashlib.sha256(json.dumps(determining, sort_keys=True, default=str).encode()).hexdigest()[:16]
    return TuningConfig(
        name=name, description=description, label=label, base_gains=base, spec=spec, controller_options=options,
        rotor_limits=rotor_limits, dt=dt, horizon=horizon, n_steps=n_steps,
        scenario_names=tuple(n for n, _ in weights), scenario_weights=tuple(w for _, w in weights),
        mse_windows=tuple(mse_windows), max_error_windows=tuple(max_windows), terms=terms, train_saturation=train_saturation,
        train_seeds=train, validation_seeds=validation, test_seeds=test, batch=batch, shuffle_seed=shuffle,
        optimizer=optimizer, gradient=mode, segment=segment, checkpoint_every=every, output_dir=Path(out_dir),
        report=rep, fingerprint=fingerprint, source=table, n_rollouts=n_rollouts,
        divergence_position_error=limits.divergence_position_error, random_inputs=random_inputs,
    )


def _check_search_dt(search_dt: float, dt: float, horizon: float, specs, random_inputs) -> None:
    """``optimizer.search_dt``: a coarser step for the search's training rollouts (selection and
    report stay at integration.dt), a whole number of steps per horizon and per noise hold."""
    if search_dt < dt:
        raise ConfigError(f"optimizer.search_dt ({search_dt} s) must be >= integration.dt ({dt} s): it coarsens the search's rollouts")
    try:
        n_steps_for(horizon, search_dt)
        check_scenario_holds(specs, search_dt)
    except ConfigError as exc:
        raise ConfigError(f"optimizer.search_dt ({search_dt} s), the search's integration.dt: {exc}") from None
    if random_inputs is not None:
        raise ConfigError("optimizer.search_dt is not available for a robust job (its drawn delays are whole steps of integration.dt); "
                          "remove it or the uncertainty blocks")


def _parse_random_inputs(table: dict, dt: float, seeds: tuple):
    """A robust job's random inputs (the study blocks, ``tuning.uncertainty``), or None."""
    from quadjax.montecarlo.spec import RANDOM_BLOCKS, parse_random_inputs
    from tuning.uncertainty import MAX_ROBUST_SEED

    sampling = check_keys(table.get("sampling", {}), ("seed",), "sampling", moved={
        "trials": "a tuning job's trials are its seeds: seed s flies trial s of the draw (seeds.train, validation, test)"})
    if "sampling" in table and not any(k in table for k in RANDOM_BLOCKS):
        raise ConfigError(f"sampling.seed seeds the draws of a robust job; give at least one of {', '.join(RANDOM_BLOCKS)} (or delete [sampling])")
    seed = read_int(sampling, "seed", "sampling", 0, maximum=MAX_SEED, what="(seeds are uint32)")
    inputs = parse_random_inputs(table, dt, seed, 1)
    if inputs is not None and max(seeds) > MAX_ROBUST_SEED:
        raise ConfigError(f"seeds: a robust job's seeds must be <= {MAX_ROBUST_SEED} (seed s flies trial s of the draw); "
                          f"the largest is {max(seeds)}")
    return inputs


def load_tuning(path, max_rollouts: int | None = None) -> TuningConfig:
    """Parse and validate ``configs/tuning/NAME.toml`` (relative gains files resolve beside it)."""
    path = Path(path)
    return parse_tuning(load_toml(path), path.stem, path.parent, max_rollouts)
