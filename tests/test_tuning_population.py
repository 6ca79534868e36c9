"""Population tuning and the gradient-free baselines (issue 10): loss lowered, selection on
validation, resume = uninterrupted, reproducible baselines with exact rollout accounting, bad configs."""

from __future__ import annotations

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadjax.config import ConfigError
from tuning.config import parse_tuning
from tuning.job import CHECKPOINT, Problem
from tuning.population import (
    PopulationProblem, member_losses, population_starts, run_population, select, share_slots, wilson_upper,
)
from tuning.search import run_search
from tuning_helpers import tiny_table

quiet = lambda *args: None
POP = {"method": "population", "population": 4, "halving_every": 2, "survivors": 1, "cull_seeds": 2, "steps": 4,
       "learning_rate": 0.1}
SEEDS = {"validation": {"first": 100, "count": 8}}


@pytest.fixture(scope="module")
def pop():
    # hover_d1 has no noise: training and validation seeds see the same loss, so the descent is visible
    # on validation after 4 steps (with d6's noise 4 steps of a 0.3 s job move less than seed-to-seed spread).
    table = tiny_table(optimizer=POP, seeds=SEEDS, scenario=["hover_d1"], limits={"tilt_deg": 45.0},
                       loss={"scenario_weights": {"hover_d1": 1.0}, "train_saturation": True})
    cfg = parse_tuning(table, "tiny_pop")
    return cfg, PopulationProblem(cfg)  # compiled once for the module


def test_wilson_upper_bound():
    # No failures in n: the closed form z^2 / (n + z^2); the bound shrinks with n and covers the rate.
    z = 1.959963984540054
    np.testing.assert_allclose(wilson_upper(0, 64), z * z / (64 + z * z), rtol=1e-12)
    assert wilson_upper(0, 256) < wilson_upper(0, 64) < wilson_upper(0, 8)
    assert 0.5 < wilson_upper(32, 64) < 0.63 and wilson_upper(0, 0) == 1.0


def test_member_losses_are_per_member_means_or_cvar():
    rng = np.random.default_rng(0)
    objective = rng.random(12)
    member = np.array([0, 0, 0, 1, 1, 1, 2, 2, 0, 0, 1, 1])
    scenario = np.array([0, 0, 0, 0, 0, 0, 0, 0, 1, 1, 1, 1])
    mask = np.array([1, 1, 1, 1, 1, 0, 1, 1, 1, 1, 1, 1], bool)
    weights = jnp.asarray([1.0, 0.5])
    mean = np.asarray(member_losses(jnp.asarray(objective), jnp.asarray(member), jnp.asarray(scenario), jnp.asarray(mask), 4,
                                    weights, 1.0))
    cvar = np.asarray(member_losses(jnp.asarray(objective), jnp.asarray(member), jnp.asarray(scenario), jnp.asarray(mask), 4,
                                    weights, 0.5))
    for k in range(4):
        want_mean = want_cvar = 0.0
        for c, w in ((0, 1.0), (1, 0.5)):
            v = objective[(member == k) & (scenario == c) & mask]
            if len(v):
                want_mean += w * v.mean()
                want_cvar += w * np.sort(v)[::-1][:max(1, math.ceil(0.5 * len(v)))].mean()
        np.testing.assert_allclose(mean[k], want_mean, rtol=1e-6)
        np.testing.assert_allclose(cvar[k], want_cvar, rtol=1e-6)
    assert mean[3] == 0.0  # no rollouts


def test_survivors_share_the_slots():
    slots = share_slots(np.array([True, False, True, False]), 8, np.arange(10, 20), 1)
    assert slots.mask.all() and sorted(set(slots.member.tolist())) == [0, 2]
    np.testing.assert_array_equal(slots.seeds[slots.member == 0], np.arange(10, 14))  # common seeds
    np.testing.assert_array_equal(slots.seeds[slots.member == 2], np.arange(10, 14))


def test_population_lowers_the_loss_and_selects_on_validation(pop, tmp_path):
    cfg, problem = pop
    starts, _ = population_starts(cfg, problem.problem, quiet)
    assert starts.shape == (4, cfg.spec.size)
    np.testing.assert_array_equal(starts[0], np.asarray(cfg.spec.initial()))  # the initial gains are a start
    # Selection picks the candidate with the lowest validation loss among those that never diverged,
    # as an independent evaluation of each candidate on every validation seed says: the population's
    # own evaluation (not select's), one candidate at a time holding all K * cull_seeds = 8 slots,
    # the shape of the cullings below (one compiled program for both).
    chosen = select(cfg, problem.problem, starts, quiet)
    validation = np.asarray(cfg.validation_seeds, dtype=np.uint32)
    slots_of = lambda i: share_slots(np.arange(len(starts)) == i, len(starts) * cfg.optimizer.cull_seeds, validation, 1)
    assert len(slots_of(0).seeds) == len(validation) and slots_of(0).mask.all()  # every validation seed, no padding
    own = []
    for i in range(len(starts)):
        loss, diverged = problem.evaluate(jnp.asarray(starts), slots_of(i))
        own.append((int(np.asarray(diverged)[i]), float(np.asarray(loss)[i])))
    safe = [i for i, (d, _) in enumerate(own) if d == 0]
    assert safe and chosen["index"] == min(safe, key=lambda i: own[i][1])
    # (select's batch of 4 x 8 rollouts and this one of 8 round differently in float32: a few 1e-4 here)
    np.testing.assert_allclose(chosen["val_loss"], own[chosen["index"]][1], rtol=5e-3)
    # The population run ends below every start on the same validation seeds.
    result = run_population(cfg, tmp_path, log=quiet, problem=problem)
    assert result.best_val < min(loss for d, loss in own if d == 0)
    assert cfg.spec.within_bounds(jnp.asarray(result.u))
    summary = json.loads((tmp_path / "selection.json").read_text())
    K, C = cfg.optimizer.population, 1
    assert summary["rollouts"]["train"] == cfg.optimizer.steps * K * cfg.batch * C
    assert summary["rollouts"]["validation"] == 2 * K * cfg.optimizer.cull_seeds * C  # cullings at steps 2 and 4
    assert [r["alive"] for r in result.history] == [4, 2, 2, 2]  # culled at step 2; none at the last step


class Killed(Exception):
    pass


def _killed_and_resumed(run_job, cfg, problem, tmp_path):
    """(uninterrupted result, resumed result, the resumed job's log): the job is killed after step 3
    (checkpoint_every = 2: step 3 is lost), then resumed from its checkpoint of step 2."""
    full = run_job(cfg, tmp_path / "full", log=quiet, problem=problem)

    def kill_after_step_3(state):  # the population job passes its state, the search jobs the step
        if getattr(state, "step", state) == 3:
            raise Killed

    with pytest.raises(Killed):
        run_job(cfg, tmp_path / "killed", log=quiet, problem=problem, on_step=kill_after_step_3)
    lines = []
    resumed = run_job(cfg, tmp_path / "killed", resume=True, log=lines.append, problem=problem)
    np.testing.assert_array_equal(resumed.u, full.u)
    assert [r["loss"] for r in resumed.history] == [r["loss"] for r in full.history]
    assert (tmp_path / "killed" / "tuned_gains.toml").read_text() == (tmp_path / "full" / "tuned_gains.toml").read_text()
    return full, resumed, lines


def test_population_resume_equals_an_uninterrupted_run(pop, tmp_path):
    cfg, problem = pop
    full, resumed, lines = _killed_and_resumed(run_population, cfg, problem, tmp_path)
    assert any("resuming" in line and "step 2" in line for line in lines)
    assert [r["alive"] for r in resumed.history] == [r["alive"] for r in full.history]
    with pytest.raises(ConfigError, match="--resume"):
        run_population(cfg, tmp_path / "full", log=quiet, problem=problem)


@pytest.mark.parametrize("method", ["sobol", "cmaes"])
def test_baselines_are_reproducible_and_count_their_rollouts(method, tmp_path):
    if method == "cmaes":
        pytest.importorskip("evosax")
    cfg = parse_tuning(tiny_table(optimizer=_search(method, steps=2)), "tiny")
    problem = _shared_problem(cfg)
    computed = []
    original = problem.evaluate_many

    def counting(u, seeds):
        computed.append(int(np.prod(seeds.shape)))
        return original(u, seeds)

    object.__setattr__(problem, "evaluate_many", counting)
    try:
        a = run_search(cfg, tmp_path / "a", log=quiet, problem=problem)
        first = sum(computed)
        b = run_search(cfg, tmp_path / "b", log=quiet, problem=problem)
    finally:
        object.__setattr__(problem, "evaluate_many", original)
    np.testing.assert_array_equal(a.u, b.u)
    assert [r["loss"] for r in a.history] == [r["loss"] for r in b.history]
    summary = json.loads((tmp_path / "a" / "selection.json").read_text())
    assert summary["rollouts_total"] == first == 2 * 4 * cfg.batch + 4 * len(cfg.validation_seeds)  # 4 candidates selected
    assert cfg.spec.within_bounds(jnp.asarray(a.u))


def test_cmaes_resume_equals_an_uninterrupted_run(tmp_path):
    """CMA-ES is the default job's method: a job killed between checkpoints resumes from the last
    one (its evosax state, every point tried) and ends where the uninterrupted job ends."""
    pytest.importorskip("evosax")
    cfg = parse_tuning(tiny_table(optimizer=_search("cmaes", steps=4)), "tiny")
    problem = _shared_problem(cfg)  # the shapes of the baselines test above: nothing new to compile
    _, _, lines = _killed_and_resumed(run_search, cfg, problem, tmp_path)
    assert any("resuming" in line and "round 2" in line for line in lines)


def test_search_dt_scores_the_rounds_at_the_coarser_step():
    """With ``optimizer.search_dt`` a search scores its rounds on the same job's rollouts at that
    step, bit for bit (notebook 03's small job compiles the same program), not at integration.dt,
    where the selection, validation and report (``evaluate_many``, unchanged) stay."""
    coarse = parse_tuning(tiny_table(optimizer={**_search("cmaes", steps=2), "search_dt": 0.002}), "tiny")
    at_coarse_dt = parse_tuning(tiny_table(optimizer=_search("cmaes", steps=2), integration={"dt": 0.002}), "tiny")
    u = jnp.stack([coarse.spec.initial()] * 4)
    seeds = jnp.broadcast_to(jnp.asarray(coarse.train_seeds[:2], jnp.uint32), (4, 2))
    searched = Problem(coarse).search_many(u, seeds)
    jax.tree_util.tree_map(np.testing.assert_array_equal, searched, Problem(at_coarse_dt).evaluate_many(u, seeds))
    fine = _shared_problem(coarse).evaluate_many(u, seeds)  # the baselines test's program, at 1 ms
    assert not np.array_equal(np.asarray(searched[0]), np.asarray(fine[0]))


def test_candidates_scored_together_equal_each_scored_alone():
    """``evaluate_many`` of K candidates, each on its own seeds, equals each candidate evaluated
    alone: the K x S rollouts run as one flat batch (``tuning.loss.many_rollouts``), the same
    closed loop per rollout whatever the batch around it (a ``vmap`` of the rollouts over the
    candidates, as before, gave these numbers to float32 rounding, 1.3-1.6 x slower). Float32
    sums over 300 steps may round one ulp apart between batches of 2 and 8 (measured: the
    effort term, 1.2e-7 relative), so the leaves are compared to 1e-6."""
    cfg = parse_tuning(tiny_table(optimizer=_search("sobol", steps=1)), "tiny")
    problem = _shared_problem(cfg)  # the baselines test's program (4 candidates x 2 seeds)
    lo, hi = np.asarray(cfg.spec.lower()), np.asarray(cfg.spec.upper())
    u = jnp.asarray(lo + (hi - lo) * np.random.default_rng(3).random((4, cfg.spec.size)), jnp.float32)
    train = np.asarray(cfg.train_seeds, np.uint32)
    seeds = jnp.asarray(train[[[0, 1], [2, 3], [1, 2], [3, 0]]])
    losses, per = problem.evaluate_many(u, seeds)
    for k in range(4):
        loss, alone = problem.evaluate(u[k], seeds[k])
        np.testing.assert_allclose(float(loss), float(losses[k]), rtol=1e-6)
        jax.tree_util.tree_map(lambda a, b: np.testing.assert_allclose(a, b[k], rtol=1e-6, atol=0), alone, per)


def _search(method: str, steps: int) -> dict:
    """A search job of 4 candidates per round on the tiny job's 2 training seeds, ending with 4
    candidates (2 x survivors) on its 2 validation seeds: the rounds and the selection evaluate
    the same shape (one compiled program), and it is notebook 03's small job, whose programs the
    compilation cache then holds."""
    return {"method": method, "population": 4, "steps": steps, "survivors": 2}


_PROBLEMS = {}


def _shared_problem(cfg):
    # sobol and cmaes jobs of the same shapes share one Problem (one compile of its evaluation).
    key = (cfg.optimizer.population, cfg.batch)
    if key not in _PROBLEMS:
        _PROBLEMS[key] = Problem(cfg)
    return _PROBLEMS[key]


BAD = [
    ({"method": "annealing"}, "optimizer.method"),
    ({"method": "population", "population": 0}, "optimizer.population"),
    ({"method": "population", "population": 2, "survivors": 3}, "optimizer.survivors"),
    ({"method": "population", "population": 2, "starts_files": ["missing_gains.toml"]}, "optimizer.starts_files"),
    ({"method": "population", "population": 4, "screen": 2}, "optimizer.screen"),
    ({"population": 4}, "optimizer.population"),  # a population key on a gradient job
    ({"method": "cmaes", "population": 1}, "optimizer.population"),
]


@pytest.mark.parametrize("optimizer, key", BAD)
def test_bad_population_configs_name_the_key(optimizer, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        parse_tuning(tiny_table(optimizer=optimizer), "bad")


def test_empty_bounds_are_refused():
    table = tiny_table(optimizer={"method": "population", "population": 2})
    table["parameters"]["gamma"]["bounds"] = []
    with pytest.raises(ConfigError, match=r"parameters\.gamma\.bounds"):
        parse_tuning(table, "bad")
    table["parameters"] = {}
    with pytest.raises(ConfigError, match=r"\[parameters\]"):
        parse_tuning(table, "bad")
