"""The sensors' random draws: standard normal samples indexed by (key, index), fast under vmap.

``normal_at(key, index, shape)`` is, bit for bit, ``jax.random.normal(jax.random.fold_in(key,
index), shape)`` under JAX's original threefry scheme (``jax.threefry_partitionable(False)``,
which gets two 32-bit words from each hash: 6 hashes for 12 normals instead of 12). It is a pure
function of the rollout's key and a counter (a step, a hold interval), so a rollout's noise does
not depend on its batch; it differs from that expression only in how it is batched.

Under ``vmap`` JAX computes the expression with the batch as the leading axis: every array of
the draw is (N, shape), with a minor axis of 12 words, and XLA's CPU loops over such arrays do
not vectorise well (over an (N, 12) block LLVM's cost model rejects the 12-trip inner loop, and
``erf_inv`` then costs 20 ns a sample instead of 2.4), while each of the simulator's readers of
the sample's 12 columns strides through it. Here a batch is drawn with the batch as the minor
axis, (shape, N): the same threefry hashes on the same counters, the same conversion to a
uniform float and the same ``erf_inv``, in loops that vectorise over N. The sensors' 12 normals
a step, read column by column as the simulator reads them, cost 90-94 us a step for N = 1,024
instead of 136-146, and the default study's effects step about 5 % less (benchmarks/README.md,
session 16). Float32 only: a batch of any other dtype takes JAX's own path.

Only the sensor noise, drawn at every step, uses it. For the disturbance noise, drawn once per
10-step hold, the same rule measured 2 % slower on the nominal step, so that one (and the wind's)
stays ``jax.random.normal``.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax import custom_batching
from jax.extend.random import threefry2x32_p


def _reference(key_data, index, shape, dtype):
    """jax.random.normal(fold_in(key, index), shape, dtype) under the original threefry scheme."""
    key = jax.random.wrap_key_data(key_data, impl="threefry2x32")
    with jax.threefry_partitionable(False):
        return jax.random.normal(jax.random.fold_in(key, index), shape, dtype)


def _hash(k1, k2, x1, x2):
    """Threefry-2x32 of counters (x1, x2) under key (k1, k2), elementwise over broadcast shapes.

    JAX's own primitive: its CPU lowering is a rolled loop whose result XLA stores once. Written
    out in jnp operations instead (same bits), XLA fused the 20 rounds into each of the draw's
    readers and the sensors' step cost 1.5 x as much (benchmarks/README.md, session 16)."""
    args = (k1, k2, x1, x2)
    # One shape for all four, also under an enclosing vmap (its CPU lowering needs equal shapes):
    # a zero that depends on every argument is batched wherever any of them is.
    zero = sum(a & jnp.uint32(0) for a in args)
    return threefry2x32_p.bind(*(a + zero for a in args))


def _normal_minor(key_data, index, shape):
    """The batched draw: key_data (N, 2) uint32, index (N,) -> (N, *shape) float32."""
    k1, k2 = key_data[:, 0], key_data[:, 1]
    f1, f2 = _hash(k1, k2, jnp.zeros_like(k1), index.astype(jnp.uint32))  # fold_in: counter (0, index)
    # random_bits: counters 0..size-1 (padded with a 0 when odd), split into two halves, hashed in
    # pairs; the words are the first outputs of the pairs, then the second ones.
    size = math.prod(shape)
    half = (size + 1) // 2
    counts = np.concatenate([np.arange(size, dtype=np.uint32), np.zeros(size % 2, np.uint32)])
    y1, y2 = _hash(f1[None, :], f2[None, :], jnp.asarray(counts[:half, None]), jnp.asarray(counts[half:, None]))
    bits = jnp.concatenate([y1, y2], axis=0)[:size]
    # jax.random.uniform(lo, 1): 23 random mantissa bits of a float in [1, 2), shifted and scaled;
    # then jax.random.normal's sqrt(2) erfinv(u).
    lo = np.nextafter(np.float32(-1.0), np.float32(0.0))
    one = jnp.asarray(np.float32(1.0).view(np.uint32))
    floats = jax.lax.bitcast_convert_type((bits >> 9) | one, jnp.float32) - jnp.float32(1.0)
    span = jnp.float32(1.0) - jnp.asarray(lo)
    uniform = jax.lax.max(jnp.asarray(lo), floats * span + jnp.asarray(lo))
    normal = jnp.asarray(np.sqrt(2), jnp.float32) * jax.lax.erf_inv(uniform)
    return jnp.moveaxis(normal, 0, -1).reshape((-1,) + tuple(shape))


def normal_at(key: jax.Array, index, shape: tuple, dtype=None) -> jnp.ndarray:
    """``jax.random.normal(jax.random.fold_in(key, index), shape, dtype)`` bit for bit, under
    JAX's original threefry scheme (see the module docstring).

    key: a threefry ``jax.random.key``; index: an integer scalar (a step, a hold interval)."""
    dtype = jnp.dtype(dtype if dtype is not None else jnp.result_type(float))
    return _draw(tuple(shape), dtype)(jax.random.key_data(key), jnp.asarray(index, jnp.int32))


@functools.cache
def _draw(shape, dtype):
    """The custom-batched draw of one (shape, dtype), built once."""

    @custom_batching.custom_vmap
    def draw(key_data, index):
        return _reference(key_data, index, shape, dtype)

    @draw.def_vmap
    def batched(axis_size, in_batched, key_data, index):
        key_batched, index_batched = in_batched
        if dtype != jnp.float32:
            axes = (0 if key_batched else None, 0 if index_batched else None)
            return jax.vmap(lambda k, i: _reference(k, i, shape, dtype), in_axes=axes)(key_data, index), True
        key_data = key_data if key_batched else jnp.broadcast_to(key_data, (axis_size, 2))
        index = index if index_batched else jnp.broadcast_to(index, (axis_size,))
        return _normal_minor(key_data, index, shape), True

    return draw
