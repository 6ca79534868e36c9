"""quadjax.noise: the sensors' stream is xoshiro128** 1.1, and its normals are Box-Muller's.

- the generator gives the outputs and end states of the authors' reference C code
  (prng.di.unimi.it/xoshiro128starstar.c) from two starting states;
- a rollout's draw is the same to the bit in any batch (the simulator's batches have two or
  more rollouts), and eager, unbatched, to float32 rounding;
- the normals are Box-Muller's transform of those words (NumPy, float64) to float32 rounding,
  distributed as a standard normal (Kolmogorov-Smirnov), bounded as documented;
- seeds of different keys differ, a seed is never the all-zero state, float64 works.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from quadjax import _random, noise

# (start state, first outputs, state after them): the authors' C code, as published by
# independent ports of it.
REFERENCE = [
    ([1, 2, 3, 4], [11520, 0, 5927040, 70819200, 2031721883, 1637235492, 1287239034, 3734860849, 3729100597, 4258142804],
     [939045227, 1864939416, 1451579149, 2199351389]),
    ([0x9E3779B9, 0x243F6A88, 0xB7E15162, 0xDEADBEEF],
     [2463954730, 5524658, 74256371, 1905451993, 3123413897, 314453775, 1263677054, 1531511215, 693760292, 1307612896],
     [4005083434, 346906862, 2347368909, 1629188934]),
]
KEYS = jax.vmap(jax.random.key)(jnp.arange(9, dtype=jnp.uint32) * 7919)


@pytest.mark.parametrize("start, outputs, end", REFERENCE)
def test_generator_is_the_reference_xoshiro128starstar(start, outputs, end):
    state, words = noise.next_words(jnp.asarray(start, jnp.uint32), len(outputs))
    np.testing.assert_array_equal(np.asarray(words), np.asarray(outputs, np.uint32))
    np.testing.assert_array_equal(np.asarray(state), np.asarray(end, np.uint32))
    # Drawn in two parts, the stream continues where it stopped.
    state, first = noise.next_words(jnp.asarray(start, jnp.uint32), 3)
    state, rest = noise.next_words(state, len(outputs) - 3)
    np.testing.assert_array_equal(np.concatenate([first, rest]), np.asarray(outputs, np.uint32))


def test_a_draw_is_the_same_in_any_batch_and_eager_within_rounding():
    # The simulator draws for batches of at least two: a rollout's draw is the same to the bit in
    # a batch of 9 and in a batch of 2 beside another rollout; eager, unbatched, XLA's logarithm
    # and the angle's multiply-adds may round a few ulp apart.
    states = jax.vmap(noise.seed)(KEYS)
    draw = jax.jit(jax.vmap(lambda s: noise.normals(s, 12, jnp.float32)))
    batched_states, batched = draw(states)
    for i in range(len(KEYS)):
        pair_states, pair = draw(states[jnp.asarray([(i + 4) % len(KEYS), i])])
        np.testing.assert_array_equal(np.asarray(pair[1]), np.asarray(batched[i]))
        np.testing.assert_array_equal(np.asarray(pair_states[1]), np.asarray(batched_states[i]))
        state, sample = noise.normals(states[i], 12, jnp.float32)
        np.testing.assert_array_equal(np.asarray(state), np.asarray(batched_states[i]))
        np.testing.assert_allclose(np.asarray(sample), np.asarray(batched[i]), rtol=0, atol=1e-6)
        np.testing.assert_array_equal(np.asarray(noise.seed(KEYS[i])), np.asarray(states[i]))


def test_normals_are_box_muller_of_the_words_and_standard_normal():
    state = noise.seed(jax.random.key(5))
    n_draws = 10_000
    draw = jax.jit(lambda s: jax.lax.scan(lambda s, _: noise.normals(s, 12, jnp.float32), s, None, length=n_draws))
    _, samples = draw(state)
    _, words = jax.jit(lambda s: jax.lax.scan(lambda s, _: noise.next_words(s, 12), s, None, length=n_draws))(state)
    u = ((np.asarray(words, np.float64) // 256) + 0.5) / 2**24  # the top 24 bits, centred
    radius = np.sqrt(-2.0 * np.log(u[:, :6]))
    angle = 2 * math.pi * (u[:, 6:] - 0.5)
    expected = np.concatenate([radius * np.cos(angle), radius * np.sin(angle)], axis=1)
    np.testing.assert_allclose(np.asarray(samples), expected, rtol=0, atol=1e-5)  # float32: |z| <= 5.9, angle to 4e-7
    z = np.asarray(samples).ravel()
    assert stats.kstest(z, "norm").pvalue > 1e-3
    assert np.max(np.abs(z)) <= math.sqrt(-2 * math.log(2.0**-25))  # u >= 2^-25
    with pytest.raises(ValueError, match="even"):
        noise.normals(state, 3)


def test_seeds_differ_by_key_and_avoid_the_zero_state(monkeypatch):
    states = np.asarray(jax.vmap(noise.seed)(KEYS))
    assert len({tuple(s) for s in states}) == len(KEYS)
    monkeypatch.setattr(_random, "bits", lambda key, count: jnp.zeros(count, jnp.uint32))
    np.testing.assert_array_equal(np.asarray(noise.seed(KEYS[0])), [1, 0, 0, 0])


def test_float64_normals(x64):
    _, z = noise.normals(noise.seed(KEYS[0]), 12, jnp.float64)
    _, z32 = noise.normals(noise.seed(KEYS[0]), 12, jnp.float32)
    assert z.dtype == jnp.float64
    np.testing.assert_allclose(np.asarray(z), np.asarray(z32), rtol=0, atol=3e-6)
