"""The ``[optimizer]`` block of a tuning config: the method (gradient, population, sobol, cmaes) and its keys."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from quadjax.config import MAX_SEED, ConfigError, check_keys, read_choice, read_int, read_number, show

MAX_STEPS_OPTIMIZER = 1_000_000  # optimiser steps of one job
MAX_SEEDS = 1_000_000  # seeds in one seed set
OPTIMIZERS = ("adam", "adamw", "sgd", "rmsprop", "adabelief")
SCHEDULES = ("constant", "cosine", "exponential", "warmup_cosine")
OPTIMIZER_KEYS = ("method", "name", "learning_rate", "schedule", "final_fraction", "decay_rate", "warmup_steps", "momentum",
                  "weight_decay", "clip_norm", "steps", "validate_every", "patience", "min_improvement",
                  "population", "halving_every", "survivors", "cull_seeds", "screen", "starts_files", "sobol_seed", "sigma",
                  "search_dt")
METHODS = ("gradient", "population", "sobol", "cmaes")
"""gradient: one start, optax (tuning.job); population: K starts at once with successive halving
(tuning.population); sobol, cmaes: the gradient-free baselines (tuning.search), same accounting."""
SEARCH_METHODS = ("sobol", "cmaes")
POPULATION_KEYS = ("population", "halving_every", "survivors", "cull_seeds", "screen", "starts_files", "sobol_seed", "sigma")

@dataclasses.dataclass(frozen=True)
class OptimizerConfig:
    method: str = "gradient"  # METHODS
    name: str = "adam"
    learning_rate: float = 0.05
    schedule: str = "constant"
    final_fraction: float = 0.1  # cosine schedules end at this fraction of the learning rate
    decay_rate: float = 0.99  # exponential: multiplier per step
    warmup_steps: int = 0
    momentum: float = 0.9  # sgd, rmsprop
    weight_decay: float = 1e-4  # adamw
    clip_norm: float = 0.0  # global-norm clipping of the gradient in u; 0: off
    steps: int = 100
    validate_every: int = 5
    patience: int = 0  # validations without improvement before stopping; 0: never stop early
    min_improvement: float = 0.0  # relative improvement of the validation loss that counts
    # population, sobol, cmaes (tuning.population, tuning.search)
    population: int = 8  # starts (population); candidates per step (sobol, cmaes)
    halving_every: int = 0  # population: steps between cullings of the worse half; 0: never
    survivors: int = 2  # population: members never culled below this; all methods: candidates compared at the end
    cull_seeds: int = 4  # population: validation slots per member at a culling (shared among the survivors)
    screen: int = 0  # population: Sobol points screened (forward only) to pick the Sobol starts; 0: the first ones
    starts_files: tuple = ()  # population: gains files (paths) that are starts too
    sobol_seed: int = 0  # scrambling of the Sobol sequence (population starts, sobol); cmaes: its key
    sigma: float = 0.3  # cmaes: initial step size as a fraction of the u box
    search_dt: float = 0.0  # sobol, cmaes: s, the integration step of the search's training rollouts; 0: integration.dt


def _starts_files(table: dict, where: str, base_dir: Path) -> tuple:
    from quadjax.config import load_gains_file

    value = table.get("starts_files", [])
    if not isinstance(value, list) or not all(isinstance(v, str) and v for v in value):
        raise ConfigError(f"{where}.starts_files must be a list of gains-file paths, got {show(value)}")
    paths = []
    for n, v in enumerate(value):
        path = Path(v) if Path(v).is_absolute() else base_dir / v
        load_gains_file(path, f"{where}.starts_files[{n}]")  # a missing or bad file is refused now
        paths.append(str(path))
    return tuple(paths)


def parse_optimizer(table: dict, where: str = "optimizer", base_dir: Path = Path(".")) -> OptimizerConfig:
    check_keys(table, OPTIMIZER_KEYS, where)
    d = OptimizerConfig()
    method = read_choice(table, "method", where, METHODS, d.method)
    if method == "gradient":
        for key in POPULATION_KEYS:
            if key in table:
                raise ConfigError(f"{where}.{key} applies to method = \"population\", \"sobol\" or \"cmaes\"; "
                                  f"this job has method = \"gradient\"")
    if "search_dt" in table and method not in SEARCH_METHODS:
        raise ConfigError(f"{where}.search_dt applies to method = \"sobol\" or \"cmaes\" (forward rollouts only); "
                          f"this job has method = {show(method)}")
    steps = read_int(table, "steps", where, d.steps, minimum=1, maximum=MAX_STEPS_OPTIMIZER, what="(optimiser steps)")
    population = read_int(table, "population", where, d.population, minimum=1, maximum=4096, what="(starts or candidates)")
    cfg = OptimizerConfig(
        method=method,
        population=population,
        halving_every=read_int(table, "halving_every", where, d.halving_every, minimum=0, maximum=MAX_STEPS_OPTIMIZER),
        survivors=read_int(table, "survivors", where, min(d.survivors, population), minimum=1, maximum=population,
                           what="(optimizer.population)"),
        cull_seeds=read_int(table, "cull_seeds", where, d.cull_seeds, minimum=1, maximum=MAX_SEEDS),
        screen=read_int(table, "screen", where, d.screen, minimum=0, maximum=1_000_000),
        starts_files=_starts_files(table, where, base_dir),
        sobol_seed=read_int(table, "sobol_seed", where, d.sobol_seed, maximum=MAX_SEED),
        sigma=read_number(table, "sigma", where, d.sigma, positive=True, maximum=10.0),
        search_dt=read_number(table, "search_dt", where, d.search_dt, positive=True) if "search_dt" in table else d.search_dt,
        name=read_choice(table, "name", where, OPTIMIZERS, d.name),
        learning_rate=read_number(table, "learning_rate", where, d.learning_rate, positive=True),
        schedule=read_choice(table, "schedule", where, SCHEDULES, d.schedule),
        final_fraction=read_number(table, "final_fraction", where, d.final_fraction, nonnegative=True),
        decay_rate=read_number(table, "decay_rate", where, d.decay_rate, positive=True),
        warmup_steps=read_int(table, "warmup_steps", where, d.warmup_steps, minimum=0, maximum=steps),
        momentum=read_number(table, "momentum", where, d.momentum, nonnegative=True),
        weight_decay=read_number(table, "weight_decay", where, d.weight_decay, nonnegative=True),
        clip_norm=read_number(table, "clip_norm", where, d.clip_norm, nonnegative=True),
        steps=steps,
        validate_every=read_int(table, "validate_every", where, d.validate_every, minimum=1, maximum=max(steps, d.validate_every), what="(optimizer.steps)"),
        patience=read_int(table, "patience", where, d.patience, minimum=0, maximum=steps, what="(optimizer.steps)"),
        min_improvement=read_number(table, "min_improvement", where, d.min_improvement, nonnegative=True),
    )
    if cfg.final_fraction > 1:
        raise ConfigError(f"{where}.final_fraction must be in [0, 1], got {cfg.final_fraction}")
    if cfg.decay_rate > 1:
        raise ConfigError(f"{where}.decay_rate must be in (0, 1], got {cfg.decay_rate}")
    if cfg.momentum >= 1:
        raise ConfigError(f"{where}.momentum must be in [0, 1), got {cfg.momentum}")
    if len(cfg.starts_files) + 1 > cfg.population:
        raise ConfigError(f"{where}.starts_files: {len(cfg.starts_files)} files and the initial gains need "
                          f"optimizer.population >= {len(cfg.starts_files) + 1}, got {cfg.population}")
    if cfg.screen and cfg.screen < cfg.population:
        raise ConfigError(f"{where}.screen ({cfg.screen}) must be 0 or at least optimizer.population ({cfg.population})")
    if method == "cmaes":
        try:
            import evosax  # noqa: F401
        except ImportError:
            raise ConfigError(f"{where}.method = \"cmaes\" needs evosax (pip install evosax)") from None
    if method == "cmaes" and cfg.population < 2:
        raise ConfigError(f"{where}.population must be >= 2 for method = \"cmaes\" (candidates per generation), got {cfg.population}")
    return cfg
