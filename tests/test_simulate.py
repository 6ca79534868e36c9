"""The batch entry points: vmap against a loop, jit against eager, no recompilation, divergence flags.

Every test here shares one static setting (``TIMING``, ``OPTIONS``: 0.5 s at dt = 1e-3,
trajectory every 50 steps) so that ``simulate_batch``, ``simulate_flat`` and the jitted ``rollout`` each compile once.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

import quadjax as q
from quadjax import closed_loop
from quadjax import control as control_module
from quadjax.rollout import _all_finite as finiteness_check  # the test file has its own NumPy _all_finite
from conftest import as_floats, assert_tree_allclose, index, jit_rollout, preset, scenario, short_run, stack

V = q.PAPER_VEHICLE
TIMING, OPTIONS = short_run(0.5, save_every=50)
# Batching changes nothing, to the bit, in float32 (the precision the jobs run in): every batch
# gives each device at least two rollouts (``simulate.MIN_PER_DEVICE``; a lone rollout is padded),
# and a batch of two or more rounds exactly like any other. (A batch of one compiled to a
# different program: before the padding, up to 7.8e-3 apart in the saved inputs within 0.5 s,
# float32 last-bit differences amplified by the command filter's omega_n^2 = 4e4.)
BATCH_RTOL, BATCH_ATOL = 0.0, 0.0


def _gain_sets():
    return [preset("AIBC"), preset("IAIIBC"), preset("IAIBSMC", "tracking")]


def _scenarios():
    # Both carry white noise on D_x, so the seeds matter; the second also tracks a moving reference.
    return [scenario("hover_d5"), scenario("ellipse_d6")]


SEEDS = np.array([3, 11], dtype=np.uint32)


def _batch(gains, scenarios, seeds):
    return q.simulate_batch(stack(*gains), stack(*scenarios), seeds, V, V, TIMING, OPTIONS)


def test_simulate_batch_equals_a_loop_of_rollouts():
    """Each rollout alone holds its reference, disturbance and gains once (``simulate.Shared``);
    the batch, of two scenarios and three gain sets, holds them per rollout: the same numbers, to
    the bit."""
    gains, scenarios = _gain_sets(), _scenarios()
    metrics, trajectory = _batch(gains, scenarios, SEEDS)
    assert metrics["mse_x"].shape == (3, 2, 2)
    assert trajectory.position.shape == (3, 2, 2, OPTIONS.n_steps // OPTIONS.save_every, 6)
    for i, g in enumerate(gains):
        for j, sc in enumerate(scenarios):
            for k, seed in enumerate(SEEDS):
                alone = jit_rollout(g, sc, jax.random.key(seed), V, V, TIMING, OPTIONS)
                batched = index(index((metrics, trajectory), i), j)
                assert_tree_allclose(index(batched, k), alone, rtol=BATCH_RTOL, atol=BATCH_ATOL)
    # Teeth: the seeds, scenarios and gains each change the result.
    assert not np.allclose(trajectory.disturbance[0, 0, 0], trajectory.disturbance[0, 0, 1])
    assert not np.allclose(metrics["mse_x"][0, 0, 0], metrics["mse_x"][0, 1, 0])
    assert not np.allclose(metrics["mse_x"][0, 0, 0], metrics["mse_x"][1, 0, 0])


def test_simulate_flat_is_simulate_batch_flattened():
    gains, scenarios = _gain_sets(), _scenarios()
    batched = _batch(gains, scenarios, SEEDS)
    combos = [(i, j, k) for i in range(3) for j in range(2) for k in range(2)]
    flat = q.simulate_flat(
        stack(*(gains[i] for i, _, _ in combos)),
        stack(*(scenarios[j] for _, j, _ in combos)),
        jnp.stack([SEEDS[k] for _, _, k in combos]),
        V, V, TIMING, OPTIONS,
    )
    rearranged = jax.tree_util.tree_map(lambda x: x.reshape(3, 2, 2, *x.shape[1:]), flat)
    assert_tree_allclose(rearranged, batched, rtol=BATCH_RTOL, atol=BATCH_ATOL)


def test_common_parts_are_held_once():
    """``share_common``: a reference, disturbance or gain set that every rollout has in common becomes one
    ``Shared`` copy (the rest untouched); one that differs between rollouts, or is traced, stays
    per rollout."""
    Shared = q.simulate.Shared
    same, mixed = stack(scenario("hover_d5"), scenario("hover_d6")), stack(*_scenarios())
    one_gain_set, gain_sets = stack(*[preset("IAIBSMC")] * 3), stack(*_gain_sets())
    shared = q.simulate.share_common((same, {"inside": mixed}, one_gain_set, gain_sets))
    assert isinstance(shared[0].reference, Shared)
    assert_tree_allclose(shared[0].reference.tree, scenario("hover_d5").reference, rtol=0.0, atol=0.0)
    assert shared[0].disturbance is same.disturbance
    assert shared[1]["inside"].reference is mixed.reference
    assert isinstance(shared[2], Shared)
    assert_tree_allclose(shared[2].tree, preset("IAIBSMC"), rtol=0.0, atol=0.0)
    assert shared[3] is gain_sets
    twice = q.simulate.share_common(stack(scenario("hover_d6"), scenario("hover_d6")))
    assert isinstance(twice.reference, Shared) and isinstance(twice.disturbance, Shared)
    assert twice.initial_position.shape == (2, 6)  # read once, at t = 0: stays per rollout
    seen = []
    jax.jit(lambda s: seen.append(q.simulate.share_common(s)) or 0)((same, one_gain_set))
    assert not isinstance(seen[0][0].reference, Shared) and not isinstance(seen[0][1], Shared)


def test_jit_equals_eager(x64):
    """rollout traced and compiled by jit against the same Python run op by op (2 steps, every
    one saved; eager runs each of the step's ~10,000 operations on its own, seconds a step), in
    float64: XLA fuses and contracts the compiled program's arithmetic, eager does not."""
    timing, options = short_run(0.002, save_every=1)
    args = (preset("IAIBSMC"), scenario("hover_d6"), jax.random.key(5), V, V, timing, options)
    compiled = jit_rollout(*args)
    with jax.disable_jit():
        eager = q.rollout(*args)
    assert_tree_allclose(compiled, eager, rtol=1e-5, atol=1e-6)
    assert float(compiled[0]["max_error_x"]) > 0.9  # it really ran (x starts 1 m off target)


def test_second_call_does_not_recompile(monkeypatch):
    """New gain values, seeds, disturbance amplitudes, tilt limit and fly-away bound are traced
    data: no new compilation. A changed static option does compile (so the counter can catch a
    recompilation), and traces the control law twice: once for the initial state, once for the
    vector field, which the workspace's shapes and the RK4 stage loop share (``simulate._chunk``)."""
    gains, scenarios = _gain_sets(), _scenarios()
    jax.block_until_ready(_batch(gains, scenarios, SEEDS))
    compiled = q.simulate_batch._cache_size()
    new_gains = [g._replace(c_i=g.c_i * 1.3, gamma=g.gamma * 0.5, delta=g.delta * 2) for g in gains]
    louder = [sc._replace(disturbance=sc.disturbance._replace(noise_std=sc.disturbance.noise_std * 3,
                                                              constant=sc.disturbance.constant + 1)) for sc in scenarios]
    other = _batch(new_gains, louder, SEEDS + 100)
    jax.block_until_ready(other)
    assert q.simulate_batch._cache_size() == compiled
    assert not np.allclose(other[0]["mse_x"], _batch(gains, scenarios, SEEDS)[0]["mse_x"])
    assert q.simulate_batch._cache_size() == compiled
    limited = dataclasses.replace(OPTIONS, controller=dataclasses.replace(OPTIONS.controller, tilt_limit=0.05),
                                  divergence_position_error=0.5)
    tilted = q.simulate_batch(stack(*gains), stack(*scenarios), SEEDS, V, V, TIMING, limited)[0]
    assert q.simulate_batch._cache_size() == compiled
    # The values reach the program: a 3 deg cap holds the peak tilt down, a 0.5 m bound flags the 1 m steps.
    base = _batch(gains, scenarios, SEEDS)[0]
    assert np.all(np.asarray(tilted["peak_tilt"]) < np.asarray(base["peak_tilt"]))
    assert np.all(np.asarray(tilted["diverged"])) and not np.any(np.asarray(base["diverged"]))
    timing, options = short_run(0.01)
    traced = []
    law = closed_loop.control
    counted = lambda *args, **kwargs: traced.append(1) or law(*args, **kwargs)
    monkeypatch.setattr(closed_loop, "control", counted)
    monkeypatch.setattr(control_module, "control", counted)
    q.simulate_batch(stack(*gains), stack(*scenarios), SEEDS, V, V, timing, options)
    assert q.simulate_batch._cache_size() == compiled + 1
    assert len(traced) == 2


def test_options_are_pytrees_of_their_numbers():
    """The options' traced numbers are their leaves; every other field is their structure, so a
    changed static field is a different program (jit's cache key) and a rebuilt copy is equal."""
    options = q.SimulationOptions(n_steps=7, controller=q.ControllerOptions(tilt_limit=0.3), divergence_position_error=7.0)
    leaves, structure = jax.tree_util.tree_flatten(options)
    assert leaves == [0.3, 7.0]
    rebuilt = jax.tree_util.tree_unflatten(structure, leaves)
    assert rebuilt == options and hash(rebuilt) == hash(options)
    assert jax.tree_util.tree_structure(dataclasses.replace(options, divergence_position_error=3.0)) == structure
    assert jax.tree_util.tree_structure(dataclasses.replace(options, n_steps=8)) != structure
    k_oracle = dataclasses.replace(options, controller=q.ControllerOptions(k_estimate="oracle", tilt_limit=0.3))
    assert jax.tree_util.tree_structure(k_oracle) != structure


def _all_finite(tree) -> bool:
    return all(bool(np.all(np.isfinite(np.asarray(x, float)))) for x in jax.tree_util.tree_leaves(tree))


def test_divergence_is_flagged_and_isolated():
    """A rollout pushed over by D_phi = 3000 rad/s^2 is flagged, frozen at its last valid state
    with finite metrics; a healthy rollout batched beside it is unchanged from running it alone."""
    gains, scenarios = _gain_sets(), _scenarios()
    healthy = scenarios[0]
    wild = healthy._replace(disturbance=healthy.disturbance._replace(constant=healthy.disturbance.constant.at[3].set(3000.0)))
    metrics, trajectory = _batch(gains, [healthy, wild], SEEDS)  # same shapes as above: no new compilation
    assert np.all(np.asarray(metrics["diverged"][:, 1]))
    assert not np.any(np.asarray(metrics["diverged"][:, 0]))
    t_div = np.asarray(metrics["divergence_time"][:, 1])
    assert np.all((t_div > 0) & (t_div < 0.5))
    assert _all_finite(metrics) and _all_finite(trajectory)
    for i in range(len(gains)):
        for k in range(len(SEEDS)):
            # After the flag the state no longer moves.
            after = np.asarray(trajectory.time[i, 1, k]) > t_div[i, k]
            assert after.sum() >= 5
            frozen = np.asarray(trajectory.position[i, 1, k])[after]
            np.testing.assert_array_equal(frozen, np.broadcast_to(frozen[0], frozen.shape))
    for i, g in enumerate(gains):
        for k, seed in enumerate(SEEDS):
            alone = jit_rollout(g, healthy, jax.random.key(seed), V, V, TIMING, OPTIONS)
            assert_tree_allclose(index(index(index((metrics, trajectory), i), 0), k), alone, rtol=BATCH_RTOL, atol=BATCH_ATOL)


def test_the_finiteness_check_sees_each_entry_of_each_leaf():
    """``rollout._all_finite`` (the divergence rule's check, a sum of scalars per leaf): one NaN or
    infinity anywhere, in a vector or a 0-d leaf, makes it false; under ``vmap`` row by row."""
    tree = (jnp.ones(6), jnp.zeros(()), jnp.arange(4.0))
    assert bool(finiteness_check(tree))
    for leaf, entry, bad in ((0, 5, jnp.nan), (2, 0, -jnp.inf), (1, None, jnp.inf)):
        broken = list(tree)
        broken[leaf] = jnp.asarray(bad) if entry is None else broken[leaf].at[entry].set(bad)
        assert not bool(finiteness_check(tuple(broken)))
    rows = (jnp.ones((3, 6)).at[1, 2].set(jnp.nan), jnp.zeros(3).at[2].set(jnp.inf))
    np.testing.assert_array_equal(np.asarray(jax.vmap(finiteness_check)(rows)), [True, False, False])


def test_zero_attitude_derivatives_diverge_and_are_flagged():
    """NOTES.md section 4: zero desired-attitude derivatives make the loop unstable with Table II
    gains. AIBC on hover_d1 diverges at about 3 s (measured 2.98 s); the flag is raised and the
    metrics stay finite."""
    timing, options = short_run(4.0, attitude_derivatives="zero")
    metrics, _ = jit_rollout(preset("AIBC"), scenario("hover_d1"), jax.random.key(0), V, V, timing, options)
    m = as_floats(metrics)
    assert m["diverged"] == 1.0
    assert 1.0 < m["divergence_time"] < 4.0
    assert all(np.isfinite(v) for v in m.values())
