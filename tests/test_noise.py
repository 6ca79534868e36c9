"""quadjax.noise: the sensors' normal draws are jax.random.normal(fold_in(key, index)) under JAX's
original threefry scheme, bit for bit, batched or not.

- unbatched (eager and jitted), ``normal_at`` is that expression;
- its own vmap rule (batch as the minor axis) gives exactly what a Python loop of unbatched calls
  gives: over keys, over indices, over both at once, nested in a second vmap, for odd shapes;
- float64 takes JAX's own batching and still equals the loop.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadjax.noise import normal_at

KEYS = jax.vmap(jax.random.key)(jnp.arange(9, dtype=jnp.uint32) * 7919)


def _expected(key, index, shape, dtype=jnp.float32):
    with jax.threefry_partitionable(False):
        return np.asarray(jax.random.normal(jax.random.fold_in(key, index), shape, dtype))


@pytest.mark.parametrize("shape", [(12,), (5,), (2, 3)])
def test_batched_draws_equal_the_unbatched_expression(shape):
    draw = lambda key, index: normal_at(key, index, shape, jnp.float32)
    by_key = jax.jit(jax.vmap(draw, in_axes=(0, None)))(KEYS, 41)
    by_index = jax.jit(jax.vmap(draw, in_axes=(None, 0)))(KEYS[2], jnp.arange(9))
    both = jax.jit(jax.vmap(draw))(KEYS, jnp.arange(9) * 3)
    nested = jax.jit(jax.vmap(jax.vmap(draw, in_axes=(0, None)), in_axes=(None, 0)))(KEYS[:4], jnp.arange(3))
    for i, key in enumerate(KEYS):
        np.testing.assert_array_equal(np.asarray(by_key[i]), _expected(key, 41, shape))
        np.testing.assert_array_equal(np.asarray(by_index[i]), _expected(KEYS[2], i, shape))
        np.testing.assert_array_equal(np.asarray(both[i]), _expected(key, 3 * i, shape))
    np.testing.assert_array_equal(np.asarray(draw(KEYS[4], 41)), np.asarray(by_key[4]))  # eager, unbatched
    for j in range(3):
        for i in range(4):
            np.testing.assert_array_equal(np.asarray(nested[j, i]), _expected(KEYS[i], j, shape))


def test_float64_batches_take_jax_path_and_agree(x64):
    got = jax.jit(jax.vmap(lambda k: normal_at(k, 2, (12,), jnp.float64)))(KEYS)
    assert got.dtype == jnp.float64
    for i, key in enumerate(KEYS):
        np.testing.assert_array_equal(np.asarray(got[i]), _expected(key, 2, (12,), jnp.float64))
