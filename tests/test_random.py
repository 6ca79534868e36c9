"""quadjax._random draws JAX's own numbers (jax.random.normal and bits), value by value."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadjax import _random

COUNTS = (1, 3, 5, 6, 12)


def _keys(kind: str, n: int = 64):
    seeds = jnp.arange(n, dtype=jnp.uint32) * 7919 + 11
    if kind == "typed":
        return jax.vmap(jax.random.key)(seeds)
    return jax.vmap(jax.random.PRNGKey)(seeds)


def _same_bits(a, b):
    a, b = np.asarray(a), np.asarray(b)
    assert a.dtype == b.dtype and a.shape == b.shape
    np.testing.assert_array_equal(a.view(np.uint32) if a.dtype == np.float32 else a, b.view(np.uint32) if b.dtype == np.float32 else b)


@pytest.mark.parametrize("kind", ["typed", "raw"])
@pytest.mark.parametrize("count", COUNTS)
def test_normal_is_jax_random_normal_bit_for_bit(kind, count):
    keys = _keys(kind)
    ours = jax.jit(jax.vmap(lambda k: _random.normal(k, count, jnp.float32)))(keys)
    theirs = jax.jit(jax.vmap(lambda k: jax.random.normal(k, (count,), jnp.float32)))(keys)
    _same_bits(ours, theirs)
    _same_bits(_random.normal(keys[3], count, jnp.float32), jax.random.normal(keys[3], (count,), jnp.float32))  # eager, unbatched


@pytest.mark.parametrize("count", (1, 4, 5))
def test_bits_are_jax_random_bits(count):
    keys = _keys("typed")
    ours = jax.jit(jax.vmap(lambda k: _random.bits(k, count)))(keys)
    theirs = jax.jit(jax.vmap(lambda k: jax.random.bits(k, (count,), jnp.uint32)))(keys)
    _same_bits(ours, theirs)


def test_the_batch_is_the_inner_dimension_of_every_threefry_array():
    """The point of drawing value by value: no (N, k) uint32 array with 2 < k < 8 (the layout
    whose threefry loop LLVM compiles slowly; (N, 2) is the keys themselves); the draw of
    jax.random.normal has them."""
    keys = _keys("typed", 32)
    hlo = lambda f: jax.jit(jax.vmap(f)).lower(keys).compile().as_text()
    assert "u32[32,6]" in hlo(lambda k: jax.random.normal(k, (6,))), "the test no longer sees JAX's layout"
    ours = hlo(lambda k: _random.normal(k, 6))
    assert not any(f"u32[32,{k}]" in ours for k in range(3, 8))


def test_float64_and_other_generators_are_jax_random_itself(x64):
    keys = _keys("typed")
    _same_bits(jax.vmap(lambda k: _random.normal(k, 5, jnp.float64))(keys), jax.vmap(lambda k: jax.random.normal(k, (5,), jnp.float64))(keys))
    rbg = jax.random.key(3, impl="rbg")
    _same_bits(_random.normal(rbg, 6, jnp.float32), jax.random.normal(rbg, (6,), jnp.float32))
    _same_bits(_random.bits(rbg, 4), jax.random.bits(rbg, (4,), jnp.uint32))


def test_without_partitionable_threefry_it_is_jax_random_itself():
    keys = _keys("typed", 8)
    with jax.threefry_partitionable(False):
        ours = jax.vmap(lambda k: _random.normal(k, 6, jnp.float32))(keys)
        theirs = jax.vmap(lambda k: jax.random.normal(k, (6,), jnp.float32))(keys)
        bits_ours, bits_theirs = _random.bits(keys[0], 4), jax.random.bits(keys[0], (4,), jnp.uint32)
    _same_bits(ours, theirs)
    _same_bits(bits_ours, bits_theirs)
