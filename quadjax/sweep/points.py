"""Gain points of a sweep: sampling them, and the full gain vector of a rollout at a point."""

from __future__ import annotations

import itertools

import jax.numpy as jnp
import numpy as np

from quadjax.control import GAIN_NAMES, Gains
from quadjax.disturbances import AXES

GAIN_COLUMNS = tuple(f"{g}_{a}" for g in GAIN_NAMES if g != "delta" for a in AXES) + ("delta",)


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


def preset_table(sweep) -> np.ndarray:
    """Each controller's starting gains (preset or gains file) flattened to the columns of ``GAIN_COLUMNS``, (C, 49)."""
    return np.stack([np.concatenate([np.asarray(getattr(gains, g), dtype=float).reshape(-1) for g in GAIN_NAMES])
                     for gains in sweep.gains])


def gain_rows(sweep, presets: np.ndarray, controller: np.ndarray, point: np.ndarray) -> np.ndarray:
    """Gain vectors (n, 49) of rollouts: the controller's starting gains with the point's values substituted.

    Built per chunk of rollouts, so a large grid never exists as one (controllers x points) table.
    """
    out = presets[np.asarray(controller)].copy()
    values = sweep.points_at(point)
    for d, v in enumerate(sweep.varied):
        g = GAIN_NAMES.index(v.gain)
        columns = [len(GAIN_COLUMNS) - 1] if v.gain == "delta" else [g * 6 + a for a in v.axes]
        out[:, columns] = values[:, d : d + 1]
    return out


def unflatten_gains(flat: np.ndarray) -> Gains:
    """``Gains`` with a leading axis from rows of ``GAIN_COLUMNS``."""
    fields = {g: jnp.asarray(flat[:, i * 6 : (i + 1) * 6], dtype=float) for i, g in enumerate(GAIN_NAMES) if g != "delta"}
    return Gains(**fields, delta=jnp.asarray(flat[:, -1], dtype=float))
