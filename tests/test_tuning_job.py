"""Tuning jobs: checkpoint and resume, skipped non-finite steps, bounds, early stopping, CLI, gains files."""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np
import pytest

from quadjax.config import ConfigError, load_gains_file
from tuning.config import parse_tuning
from tuning.job import CHECKPOINT, Problem, batch_seeds, run
from tuning.search import random_search
from tuning_helpers import tiny_table

quiet = lambda *args: None


class Killed(Exception):
    pass


@pytest.fixture(scope="module")
def tiny():
    cfg = parse_tuning(tiny_table(), "tiny")
    return cfg, Problem(cfg)  # one Problem: its jitted functions compile once for the module


def test_resume_reaches_the_same_result(tiny, tmp_path):
    cfg, problem = tiny
    full = run(cfg, tmp_path / "full", log=quiet, problem=problem)
    assert full.steps == cfg.optimizer.steps

    def kill_after_step_3(state):
        if state.step == 3:  # the checkpoint of step 2 is on disk; step 3's work is lost
            raise Killed

    with pytest.raises(Killed):
        run(cfg, tmp_path / "killed", log=quiet, problem=problem, on_step=kill_after_step_3)
    assert not list((tmp_path / "killed").glob("*.tmp")), "checkpoints are written atomically"
    lines = []
    resumed = run(cfg, tmp_path / "killed", resume=True, log=lines.append, problem=problem)
    assert any("resuming" in line and "step 2" in line for line in lines)
    np.testing.assert_array_equal(resumed.u, full.u)
    assert resumed.best_step == full.best_step and resumed.best_val == full.best_val
    assert [r["step"] for r in resumed.history] == [r["step"] for r in full.history]
    np.testing.assert_array_equal([r["loss"] for r in resumed.history[1:]], [r["loss"] for r in full.history[1:]])
    assert (tmp_path / "killed" / "tuned_gains.toml").read_text() == (tmp_path / "full" / "tuned_gains.toml").read_text()


def test_checkpoint_guards(tiny, tmp_path):
    cfg, problem = tiny
    run(dataclasses.replace(cfg, optimizer=dataclasses.replace(cfg.optimizer, steps=2)), tmp_path, log=quiet, problem=problem)
    assert (tmp_path / CHECKPOINT).is_file()
    with pytest.raises(ConfigError, match="--resume"):  # a fresh run would overwrite it
        run(cfg, tmp_path, log=quiet, problem=problem)
    other = parse_tuning(tiny_table(optimizer={"learning_rate": 0.2}), "tiny")
    with pytest.raises(ConfigError, match="different tuning config"):
        run(other, tmp_path, resume=True, log=quiet, problem=problem)


def test_non_finite_steps_are_skipped_and_reported(tiny, tmp_path):
    cfg, problem = tiny
    original = problem.value_and_grad
    calls = []

    def poisoned(u, seeds):
        (loss, per), grad = original(u, seeds)
        calls.append(1)
        return ((loss, per), grad.at[0].set(jnp.nan)) if len(calls) == 2 else ((loss, per), grad)

    lines = []
    patched = dataclasses.replace(cfg, optimizer=dataclasses.replace(cfg.optimizer, steps=3))
    object.__setattr__(problem, "value_and_grad", poisoned)
    try:
        result = run(patched, tmp_path, log=lines.append, problem=problem)
    finally:
        object.__setattr__(problem, "value_and_grad", original)
    assert result.skipped == [2]
    assert result.history[2]["skipped"] and not result.history[1]["skipped"]
    np.testing.assert_array_equal(result.history[2]["u"], result.history[1]["u"])  # nothing moved on step 2
    assert any("SKIPPED" in line for line in lines) and any("skipped 1 step" in line for line in lines)
    assert ",1," in (tmp_path / "history.csv").read_text().splitlines()[3]  # header, step 0, 1, 2


def test_tuned_gains_respect_the_bounds(tiny, tmp_path):
    """A large learning rate drives the gains into their bounds; the projection keeps them there, and
    the gains file (what simulate and reproduce read) holds the bounded values."""
    cfg, problem = tiny
    cfg = dataclasses.replace(cfg, optimizer=dataclasses.replace(cfg.optimizer, learning_rate=3.0, steps=3, validate_every=1))
    result = run(cfg, tmp_path, log=quiet, problem=problem)
    for row in result.history:
        assert cfg.spec.within_bounds(jnp.asarray(row["u"]))
    values = np.asarray(cfg.spec.values(jnp.asarray(result.u)))
    at_bound = [math.isclose(v, e.low, rel_tol=1e-5, abs_tol=1e-6) or math.isclose(v, e.high, rel_tol=1e-5)
                for v, e in zip(values, cfg.spec.entries)]
    assert any(at_bound), values
    gains = load_gains_file(result.paths["gains"])
    assert 1.0 * (1 - 1e-6) <= float(gains.gamma[0]) <= 500.0 * (1 + 1e-6)
    assert float(gains.gamma[0]) == float(gains.gamma[1]) and float(gains.gamma[2]) == 50.0  # tied x y; z untouched
    assert 0.0 <= float(gains.epsilon[0]) <= 10.0 * (1 + 1e-6)
    assert 0.5 * (1 - 1e-6) <= float(gains.k[3]) <= 100.0 * (1 + 1e-6)
    np.testing.assert_allclose([float(gains.gamma[0]), float(gains.epsilon[0]), float(gains.k[3])], values, rtol=1e-6)


def test_early_stopping_keeps_the_best_validation_point(tiny, tmp_path):
    cfg, problem = tiny
    original = problem.evaluate
    values = iter([1.0, 0.5, 0.7, 0.8, 0.9, 1.0])  # step 0, 2, 4, 6, ...: best at step 2

    def scripted(u, seeds):
        loss, per = original(u, seeds)
        return jnp.asarray(next(values)), per

    object.__setattr__(problem, "evaluate", scripted)
    try:
        patched = dataclasses.replace(cfg, optimizer=dataclasses.replace(cfg.optimizer, steps=12, patience=2))
        result = run(patched, tmp_path, log=quiet, problem=problem)
    finally:
        object.__setattr__(problem, "evaluate", original)
    assert result.stopped_early and result.steps == 6
    assert result.best_step == 2 and result.best_val == 0.5
    np.testing.assert_array_equal(result.u, result.history[2]["u"])


def test_minibatches_cover_the_training_seeds(tiny):
    cfg, _ = tiny
    epoch = np.concatenate([batch_seeds(cfg, k) for k in range(2)])
    assert sorted(epoch.tolist()) == list(cfg.train_seeds)
    np.testing.assert_array_equal(batch_seeds(cfg, 5), batch_seeds(cfg, 5))  # a pure function of the step


def test_random_search_counts_its_rollouts(tiny):
    cfg, problem = tiny
    # 4 candidates per block and 4 validated: both evaluations have the shape of the search jobs'
    # rounds in test_tuning_population (4 x 2 seeds), one program that the compilation cache shares.
    found = random_search(cfg, n_candidates=4, n_validate=4, problem=problem, chunk=4, log=quiet)
    assert found["rollouts"] == 4 * cfg.batch + 4 * len(cfg.validation_seeds)
    assert cfg.spec.within_bounds(jnp.asarray(found["u"])) and math.isfinite(found["val_loss"])
