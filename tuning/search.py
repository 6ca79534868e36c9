"""The random-search baseline of a tuning job, with a rollout budget like the gradient job's."""

from __future__ import annotations

import time
from typing import Callable

import jax.numpy as jnp
import numpy as np

from tuning.config import TuningConfig
from tuning.job import Problem, batch_seeds


def random_search(cfg: TuningConfig, n_candidates: int, n_validate: int, *, problem: Problem | None = None,
                  seed: int = 0, chunk: int = 8, log: Callable = print) -> dict:
    """Random search with a rollout budget like the gradient job's.

    Candidate i (u uniform in the box [u(low), u(high)], i.e. log-uniform for log gains) is scored
    on the minibatch of training seeds that the gradient job uses at step i; the best
    ``n_validate`` candidates (and the initial gains, candidate 0) are then scored on the
    validation seeds, and the best of those wins. Rollouts: n_candidates x batch + n_validate x
    validation seeds, the same as ``n_candidates`` optimiser steps with ``n_validate``
    validations.
    """
    problem = problem or Problem(cfg)
    spec = cfg.spec
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(spec.lower()), np.asarray(spec.upper())
    candidates = lo + (hi - lo) * rng.random((n_candidates, spec.size))
    candidates[0] = np.asarray(spec.initial())
    scores = np.empty(n_candidates)
    started = time.perf_counter()
    for first in range(0, n_candidates, chunk):
        block = candidates[first:first + chunk]
        if len(block) < chunk:  # pad the last block to the compiled shape
            block = np.concatenate([block, np.repeat(block[-1:], chunk - len(block), axis=0)])
        seeds = jnp.asarray(np.stack([batch_seeds(cfg, i) for i in range(first, first + chunk)]))
        loss, _ = problem.evaluate_many(jnp.asarray(block), seeds)
        block = block[:min(chunk, n_candidates - first)]
        scores[first:first + len(block)] = np.asarray(loss)[:len(block)]
        log(f"random search: {min(first + chunk, n_candidates)}/{n_candidates} candidates, best training loss "
            f"{np.nanmin(np.where(np.isfinite(scores[:first + len(block)]), scores[:first + len(block)], np.inf)):.4e}")
    finite = np.where(np.isfinite(scores), scores, np.inf)
    top = np.argsort(finite)[:n_validate]
    validation = jnp.asarray(cfg.validation_seeds, dtype=jnp.uint32)
    many = jnp.broadcast_to(validation, (len(top), len(validation)))
    val = np.asarray(problem.evaluate_many(jnp.asarray(candidates[top]), many)[0])
    val = np.where(np.isfinite(val), val, np.inf)
    best = top[int(np.argmin(val))]
    return {
        "u": candidates[best], "gains": problem.gains(jnp.asarray(candidates[best])), "train_loss": float(scores[best]),
        "val_loss": float(np.min(val)), "index": int(best), "seconds": time.perf_counter() - started,
        "rollouts": n_candidates * cfg.batch * len(cfg.scenario_names) + len(top) * len(cfg.validation_seeds) * len(cfg.scenario_names),
    }
