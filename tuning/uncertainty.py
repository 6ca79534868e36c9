"""Robust tuning: every training, validation and test seed of a job flies its own uncertain vehicle.

A tuning config may carry the random-input blocks of a Monte Carlo study, read by the study's own
readers and meaning the same (docs/config.md): ``[uncertainty]`` (vehicle spreads, initial
offsets), ``[[disturbance]]`` (random disturbance parts), ``[wind]`` (Dryden turbulence and mean
wind), ``[sensors]`` (noise and delay), with the draw seed in ``[sampling] seed``. Seed s of the
job then flies **trial s** of that draw (``quadjax.montecarlo.sampling.draw_level``, with
``sampling.seed``): the vehicle, disturbance parts, initial offsets and wind of the study's trial
number s, and the rollout key of seed s. So the training seeds 0..63 are trials 0..63 of a study
with that draw seed, the same on every scenario of the job (common random numbers), and a study
with another ``sampling.seed`` tests the gains on vehicles they were never tuned on.

The draws are made once in NumPy for the seeds the job uses (``Draws``), and picked per rollout
inside the jitted loss (``pick``); the job's rotor limits stay the simulated vehicle's.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from quadjax.closed_loop import Scenario
from quadjax.config import load_scenario
from quadjax.disturbances import Disturbance
from quadjax.effects import Effects
from quadjax.params import Vehicle

MAX_ROBUST_SEED = 99_999
"""Seed s flies trial s of the draw, so every quantity is drawn for trials 0..max seed (NumPy, once)."""


class Perturbation(NamedTuple):
    """What one rollout's draw changes: the simulated vehicle, the scenario's disturbance and initial
    state (m, rad and their rates), and the effects' parameters (``quadjax.effects.Effects``)."""

    vehicle: Vehicle
    disturbance: Disturbance
    initial_position: jnp.ndarray  # (6,)
    initial_velocity: jnp.ndarray  # (6,)
    effects: Effects


class Draws(NamedTuple):
    """The draws of every seed a job uses: ``seeds`` (T,) sorted uint32, ``table`` a ``Perturbation``
    with leading axes (C scenarios, T seeds)."""

    seeds: jnp.ndarray
    table: Perturbation


def draw(random_inputs, scenario_names, seeds) -> Draws:
    """The perturbation of each seed (trial ``seed`` of the draw) on each scenario (NumPy, then device arrays)."""
    from quadjax.montecarlo.sampling import draw_level

    used = np.unique(np.asarray(seeds, dtype=np.int64))
    if used.size == 0:
        raise ValueError("draw: no seeds")
    if used[-1] > MAX_ROBUST_SEED:
        raise ValueError(f"a robust tuning job's seeds must be <= {MAX_ROBUST_SEED} (seed s flies trial s); got {used[-1]}")
    full = dataclasses.replace(random_inputs, trials=int(used[-1]) + 1)
    per_scenario = []
    for name in scenario_names:
        level = draw_level(full, float("nan"), load_scenario(name).scenario)
        rows = lambda x: np.asarray(x)[used]
        effects = {k: rows(v) for k, v in level["effects"].items()}
        per_scenario.append(Perturbation(
            vehicle=Vehicle(**{k: rows(v) for k, v in level["vehicle"].items()}),
            disturbance=Disturbance(**{k: rows(v) for k, v in level["disturbance"].items()}),
            initial_position=rows(level["initial_position"]), initial_velocity=rows(level["initial_velocity"]),
            effects=Effects(**effects),
        ))
    as_jax = lambda x: jnp.asarray(x, jnp.int32) if np.asarray(x).dtype.kind == "i" else jnp.asarray(x, float)
    table = jax.tree_util.tree_map(lambda *xs: as_jax(np.stack(xs)), *per_scenario)
    return Draws(jnp.asarray(used, jnp.uint32), table)


def check_seeds(draws: Draws | None, seeds) -> None:
    """Refuse seeds that were not drawn (outside jit: a lookup inside would pick a wrong row)."""
    if draws is None:
        return
    missing = np.setdiff1d(np.asarray(seeds, np.int64), np.asarray(draws.seeds, np.int64))
    if missing.size:
        raise ValueError(f"seeds {missing[:5].tolist()} were not drawn for this robust job (only its train, validation and test seeds are)")


def pick(draws: Draws, scenario_index, seeds) -> Perturbation:
    """Rows of N rollouts: scenario ``scenario_index`` (N,) int, seed ``seeds`` (N,) (traced)."""
    row = jnp.searchsorted(draws.seeds, jnp.asarray(seeds, jnp.uint32))
    return jax.tree_util.tree_map(lambda x: x[scenario_index, row], draws.table)


def apply(perturbation: Perturbation, scenarios: Scenario, vehicles: Vehicle) -> tuple[Scenario, Vehicle, Effects]:
    """N rollouts' scenarios, simulated vehicles and effects with the perturbation applied; the
    vehicles keep their rotor limits (the job's ``[limits]``), everything else physical is drawn."""
    drawn = perturbation.vehicle._replace(rotor_speed_min=vehicles.rotor_speed_min, rotor_speed_max=vehicles.rotor_speed_max)
    scenarios = scenarios._replace(disturbance=perturbation.disturbance, initial_position=perturbation.initial_position,
                                   initial_velocity=perturbation.initial_velocity)
    return scenarios, drawn, perturbation.effects
