"""The risk-aware selection every tuning method ends with: candidates scored on the same seeds,
the lowest objective among those that never diverged, else the lowest Wilson upper bound."""

from __future__ import annotations

from typing import Callable

import jax.numpy as jnp
import numpy as np

from tuning.config import TuningConfig
from tuning.job import Problem

WILSON_Z = 1.959963984540054  # two-sided 95 % (quadjax.montecarlo.analysis.Z95)


# --- statistics ------------------------------------------------------------------------------------


def wilson_upper(failures, n, z: float = WILSON_Z):
    """Upper end of the Wilson score interval (95 % by default) of a rate failures / n
    (``quadjax.montecarlo.analysis.wilson_interval``); 1 for n = 0."""
    from quadjax.montecarlo.analysis import wilson_interval

    n = np.asarray(n, float)
    with np.errstate(invalid="ignore", divide="ignore"):
        high = wilson_interval(failures, np.maximum(n, 1.0), z)[1]
    return np.where(n > 0, high, 1.0)


def screen_seeds(cfg: TuningConfig) -> np.ndarray:
    """The training seeds every screened or searched candidate is scored on (common random numbers)."""
    return np.asarray(cfg.train_seeds[:cfg.batch], dtype=np.uint32)


def score_candidates(cfg: TuningConfig, problem: Problem, candidates: np.ndarray, seeds: np.ndarray, chunk: int,
                     log: Callable | None = None):
    """Forward loss of each candidate (n, P) on the same seeds, in blocks of ``chunk`` (one compiled
    shape; the last block is padded). Returns (losses (n,), diverged counts (n,), rollouts computed)."""
    n = len(candidates)
    losses, diverged = np.empty(n), np.empty(n, int)
    rollouts = 0
    many = jnp.broadcast_to(jnp.asarray(seeds, jnp.uint32), (chunk, len(seeds)))
    for first in range(0, n, chunk):
        block = candidates[first:first + chunk]
        used = len(block)
        if used < chunk:
            block = np.concatenate([block, np.repeat(block[-1:], chunk - used, axis=0)])
        loss, per = problem.evaluate_many(jnp.asarray(block), many)
        losses[first:first + used] = np.asarray(loss)[:used]
        diverged[first:first + used] = np.asarray(per["diverged"]).reshape(chunk, -1).sum(axis=1)[:used]
        rollouts += chunk * len(seeds) * len(cfg.scenario_names)
        if log is not None:
            log(f"screening: {first + used}/{n} candidates, best training loss {np.nanmin(losses[:first + used]):.4e}")
    return losses, diverged, rollouts


# --- selection -------------------------------------------------------------------------------------


def select(cfg: TuningConfig, problem: Problem, candidates: np.ndarray, log: Callable = print) -> dict:
    """Compare candidates (n, P) on every validation seed and choose one.

    The objective is the job's loss (mean or CVaR over seeds, weighted over scenarios) within the
    limits. Among the candidates that diverged on no validation rollout, the lowest objective
    wins; if every candidate diverged somewhere, the lowest 95 % Wilson upper bound of the
    divergence rate (then the objective). Returns the index, the table and the rollouts spent.
    """
    validation = np.asarray(cfg.validation_seeds, dtype=np.uint32)
    losses, diverged, rollouts = score_candidates(cfg, problem, candidates, validation, chunk=len(candidates))
    n = len(validation) * len(cfg.scenario_names)
    upper = wilson_upper(diverged, n)
    finite = np.where(np.isfinite(losses), losses, np.inf)
    safe = np.flatnonzero(diverged == 0)
    if len(safe):
        best = int(safe[np.argmin(finite[safe])])
    else:
        best = int(np.lexsort((finite, upper))[0])
    table = [{"candidate": i, "val_loss": float(losses[i]), "diverged": int(diverged[i]), "rollouts": n,
              "wilson_upper": float(upper[i])} for i in range(len(candidates))]
    log(f"selection: {len(candidates)} candidates on {len(validation)} validation seeds; chose {best}: loss "
        f"{losses[best]:.4e}, {diverged[best]}/{n} diverged (95 % upper bound {upper[best]:.3f})")
    return {"index": best, "u": np.asarray(candidates[best]), "table": table, "rollouts": rollouts,
            "val_loss": float(losses[best]), "diverged": int(diverged[best]), "validation_rollouts": n,
            "wilson_upper": float(upper[best])}
