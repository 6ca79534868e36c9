"""The gradient-free baselines of a tuning job: a random search with the gradient job's rollout budget
(``random_search``), and Sobol search and CMA-ES (evosax) as methods of the job (``run_search``)."""

from __future__ import annotations

import math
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


# --- the gradient-free baselines of a tuning job: Sobol search and CMA-ES -----------------------------


def _cmaes():
    from evosax.algorithms import CMA_ES

    return CMA_ES


def run_search(cfg: TuningConfig, out_dir=None, *, resume: bool = False, log: Callable = print,
               on_step: Callable | None = None, problem: Problem | None = None, report: bool | None = None):
    """``optimizer.method = "sobol"`` or ``"cmaes"``: ``optimizer.steps`` rounds of
    ``optimizer.population`` candidates, each scored on ``seeds.batch`` training seeds of its
    round (the same seeds for the whole round; ``tuning.population.step_seeds``), within the
    limits. Sobol: the next points of one scrambled Sobol sequence (``optimizer.sobol_seed``) in
    the u box. CMA-ES (evosax): in the u box scaled to [0, 1]^P, from the initial gains, initial
    step ``optimizer.sigma``; a candidate outside the box is scored at its projection plus its
    squared distance to the box. Then the best ``2 x optimizer.survivors`` candidates by training
    loss (and CMA-ES's final mean) go through the same risk-aware selection on the validation
    seeds as the population method (``tuning.population.select``). Rollouts are counted as in
    the population method: every rollout computed.
    """
    from tuning.job import guarded

    return guarded(cfg, out_dir, resume, lambda out: _run_search(cfg, out, resume=resume, log=log, on_step=on_step,
                                                                 problem=problem, report=report))


def _run_search(cfg, out, *, resume, log, on_step, problem, report):
    import json

    import jax

    from quadjax.errors import ConfigError

    from tuning.job import CHECKPOINT, write_npz
    from tuning.population import finish, sobol_u, step_seeds
    from tuning.selection import select

    opt, spec = cfg.optimizer, cfg.spec
    method, K, C = opt.method, opt.population, len(cfg.scenario_names)
    problem = problem or Problem(cfg)
    lo, hi = np.asarray(spec.lower(), float), np.asarray(spec.upper(), float)
    ckpt = out / CHECKPOINT
    es = params = None
    if method == "cmaes":
        import jax.random as jr

        z0 = (np.asarray(spec.initial(), float) - lo) / (hi - lo)
        es = _cmaes()(population_size=K, solution=jnp.zeros(spec.size))
        params = es.default_params.replace(std_init=opt.sigma)
        es_state = es.init(jr.key(opt.sobol_seed), jnp.asarray(z0), params)
        ask, tell = jax.jit(es.ask), jax.jit(es.tell)
    step, tried, scores, history, elapsed = 0, np.zeros((0, spec.size)), np.zeros(0), [], 0.0
    if resume and ckpt.exists():
        with np.load(ckpt) as data:
            meta = json.loads(str(data["meta"]))
            if meta.get("method") != method or meta.get("fingerprint") != cfg.fingerprint:
                raise ConfigError(f"--resume: {ckpt} was written by a different tuning config or method; use another --out")
            step, tried, scores = meta["step"], np.asarray(data["tried"]), np.asarray(data["scores"])
            history, elapsed = meta["history"], meta["elapsed"]
            if method == "cmaes":
                leaves = [jnp.asarray(data[f"es_{i}"]) for i in range(meta["n_es_leaves"])]
                es_state = jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(es_state), leaves)
        log(f"resuming {cfg.name} ({method}) from round {step} ({ckpt})")
    log(f"{cfg.name}: {method} search, {opt.steps} rounds of {K} candidates on {cfg.batch} training seeds each")
    while step < opt.steps:
        t0 = time.perf_counter()
        if method == "sobol":
            # The points of rounds 0..step of one sequence: drawing them all keeps the scrambling fixed.
            u = sobol_u(cfg, (step + 1) * K, opt.sobol_seed)[step * K:]
            score_u = u
        else:
            key = jax.random.fold_in(jax.random.key(opt.sobol_seed), step)
            z, es_state = ask(jax.random.fold_in(key, 0), es_state, params)
            z = np.asarray(z, float)
            inside = np.clip(z, 0.0, 1.0)
            u, score_u = lo + (hi - lo) * inside, None
        seeds = jnp.broadcast_to(jnp.asarray(step_seeds(cfg, step)[:cfg.batch]), (K, cfg.batch))
        loss, per = problem.search_many(jnp.asarray(u), seeds)
        loss = np.asarray(loss, float)
        if method == "cmaes":
            fitness = np.where(np.isfinite(loss), loss, 1e6) + np.sum((z - inside) ** 2, axis=1)
            es_state, _ = tell(jax.random.fold_in(key, 1), jnp.asarray(z), jnp.asarray(fitness), es_state, params)
        tried, scores = np.concatenate([tried, u]), np.concatenate([scores, loss])
        step += 1
        seconds = time.perf_counter() - t0
        elapsed += seconds
        finite = np.where(np.isfinite(scores), scores, np.inf)
        lead = int(np.argmin(finite))
        history.append({"step": step, "loss": float(np.min(np.where(np.isfinite(loss), loss, np.inf))), "val_loss": None,
                        "grad_norm": math.nan, "seconds": seconds, "u": tried[lead].tolist(),
                        "diverged": int(np.sum(np.asarray(per["diverged"])))})
        log(f"round {step:>4}/{opt.steps}  best of round {history[-1]['loss']:.4e}  best so far {finite[lead]:.4e}  {seconds:.2f} s")
        if step % cfg.checkpoint_every == 0 or step == opt.steps:
            meta = {"method": method, "fingerprint": cfg.fingerprint, "step": step, "history": history, "elapsed": elapsed}
            arrays = {"tried": tried, "scores": scores}
            if method == "cmaes":
                leaves = jax.tree_util.tree_leaves(es_state)
                meta["n_es_leaves"] = len(leaves)
                arrays.update({f"es_{i}": np.asarray(x) for i, x in enumerate(leaves)})
            write_npz(ckpt, meta, arrays)
        if on_step is not None:
            on_step(step)
    t0 = time.perf_counter()
    finite = np.where(np.isfinite(scores), scores, np.inf)
    # 2 x survivors candidates, as the population method compares (CMA-ES: its final mean among them).
    candidates = tried[np.argsort(finite, kind="stable")[:2 * opt.survivors - (method == "cmaes")]]
    if method == "cmaes":
        mean = lo + (hi - lo) * np.clip(np.asarray(es_state.mean, float), 0.0, 1.0)
        candidates = np.concatenate([candidates, mean[None]])
    chosen = select(cfg, problem, candidates, log)
    rollouts = {"train": opt.steps * K * cfg.batch * C, "selection": chosen["rollouts"]}
    return finish(cfg, out, chosen, history, elapsed + time.perf_counter() - t0, rollouts, log=log, report=report, method=method)
