"""``jax.random.normal`` and ``jax.random.bits`` of a short vector, drawn value by value: JAX's
numbers, bit for bit, in loops that XLA compiles in a third of the time.

Under ``vmap`` over N rollouts, ``jax.random.normal(key, (k,))`` hashes an (N, k) array of
counters in one threefry loop, and at XLA's default optimisation LLVM takes seconds to compile
that loop unless k is 1 or 8 (one 256-bit vector a rollout): at N = 1,024, 1.8-3.9 CPU-s for
k = 6 and 1.2-2.0 for k = 2-5 and 12, against 0.7 for k = 1 and 1.0 for k = 8
(benchmarks/README.md, session 29). The simulator draws the disturbance noise
(6,) in every program, and with effects the wind's initial filter states (5,) and the sensors'
stream seed (4 words). Drawn here, the default simulate program compiles in about 0.9 x the XLA
time (the study's chunk 0.92 x and the tuning gradient 0.87 x at XLA's default small-loop
threshold; about as before at the 1 MiB that ``quadjax.use_all_cores`` sets, where XLA compiles
the threefry loops as single kernels). The wind's noise, (3,), keeps ``jax.random.normal``: see
``effects.wind_noise``.

With JAX's default ``jax_threefry_partitionable``, value j of the vector is the threefry-2x32
hash of the counter (0, j) under the key, its two output words xor'ed, and a normal is that word
made a uniform in (-1, 1) and passed through sqrt(2) erfinv, as ``jax.random.uniform`` and
``normal`` do. Each value here is drawn so, by itself, on (N,) arrays. Where that layout is not
JAX's (a key of another PRNG implementation, ``jax_threefry_partitionable`` off) or the dtype is
not float32, these are ``jax.random.normal`` and ``bits`` themselves. ``tests/test_random.py``
holds them to JAX's numbers bit for bit.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.extend.random import threefry2x32_p

_THREEFRY = "threefry2x32"


def _key_words(key):
    """The key's two uint32 words when it is a threefry key whose draws JAX lays out value by value, else None."""
    if not jax.config.jax_threefry_partitionable:
        return None
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        if str(jax.random.key_impl(key)) != _THREEFRY:
            return None
        key = jax.random.key_data(key)
    elif not (key.dtype == jnp.uint32 and key.shape == (2,) and jax.config.jax_default_prng_impl == _THREEFRY):
        return None
    return key[0], key[1]


def _word(words, j: int):
    """Value j of ``jax.random.bits(key, (k,), uint32)`` for any k > j: the hash of counter (0, j)."""
    high, low = threefry2x32_p.bind(words[0], words[1], jnp.uint32(0), jnp.uint32(j))
    return high ^ low


def bits(key, count: int) -> jnp.ndarray:
    """``jax.random.bits(key, (count,), jnp.uint32)``, (count,) uint32."""
    words = _key_words(key)
    if words is None:
        return jax.random.bits(key, (count,), jnp.uint32)
    return jnp.stack([_word(words, j) for j in range(count)])


def normal(key, count: int, dtype=None) -> jnp.ndarray:
    """``jax.random.normal(key, (count,), dtype)``, (count,)."""
    dtype = jnp.dtype(dtype if dtype is not None else jnp.result_type(float))
    words = _key_words(key)
    if words is None or dtype != jnp.float32:
        return jax.random.normal(key, (count,), dtype=dtype)
    # jax.random.uniform on [lo, 1) with lo = nextafter(-1, 0), the interval of jax.random.normal:
    # 23 random mantissa bits under the exponent of 1.0 give a float in [1, 2), less 1, scaled.
    low, high = np.nextafter(np.float32(-1.0), np.float32(0.0), dtype=np.float32), np.float32(1.0)
    values = []
    for j in range(count):
        mantissa = lax.shift_right_logical(_word(words, j), jnp.uint32(32 - 23)) | jnp.uint32(np.float32(1.0).view(np.uint32))
        unit = lax.bitcast_convert_type(mantissa, jnp.float32) - jnp.float32(1.0)
        uniform = lax.max(jnp.float32(low), unit * (high - low) + low)
        values.append(lax.mul(np.float32(np.sqrt(2)), lax.erf_inv(uniform)))
    return jnp.stack(values)
