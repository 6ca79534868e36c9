"""The sensors' random stream: one xoshiro128** generator per rollout, normals by Box-Muller.

The sensors draw 12 standard normals at every step of every rollout, and a draw of counter-based
noise (``jax.random.normal(fold_in(key, step))``, JAX's threefry) cost about 0.4 x the nominal
step: 7 threefry hashes of 20 rounds and 12 inverse error functions per step (benchmarks/README.md,
session 19). A stream costs a fraction of that: the generator's 128-bit state is part of the
rollout's carry and advances once per 32-bit word, and each pair of uniforms becomes two normals.

- Generator: xoshiro128** 1.1 (Blackman and Vigna, "Scrambled linear pseudorandom number
  generators", ACM TOMS 2021; prng.di.unimi.it), their all-purpose 32-bit generator: period
  2^128 - 1, passes BigCrush and PractRand, and uses only 32-bit shifts, xors, rotations and
  multiplications, which vectorise over the rollouts. ``tests/test_noise.py`` checks it against
  the authors' reference outputs.
- Seed: 128 random bits of the rollout's key (``jax.random.bits``' threefry words, drawn by
  ``quadjax._random``): streams of different keys are independent draws of the state, so a
  rollout's noise depends on its key alone, not on its batch, chunk or device.
- Normals: Box-Muller, (r cos a, r sin a) with r = sqrt(-2 ln u1), a = 2 pi u2, from uniforms
  u = (24 random bits + 1/2) / 2^24 in (0, 1): exact in float32, never 0 or 1, so |z| <= 5.9.

The noise of step k is a pure function of (key, k) still, computed by running the stream
forward; the simulator draws it only when a hold interval starts (``effects.EffectOptions.sensor_hold``).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from quadjax import _random, _trig

STATE_WORDS = 4
"""32-bit words of a generator's state."""


def _rotate_left(x, bits: int):
    return (x << jnp.uint32(bits)) | (x >> jnp.uint32(32 - bits))


def seed(key: jax.Array) -> jnp.ndarray:
    """A generator's state from a key: (4,) uint32 (never all zero: xoshiro's one fixed point)."""
    state = _random.bits(key, STATE_WORDS)
    return state.at[0].set(jnp.where(jnp.all(state == 0), jnp.uint32(1), state[0]))


def next_words(state: jnp.ndarray, count: int) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(the state advanced by ``count`` steps, the ``count`` uint32 outputs): xoshiro128** 1.1."""
    s0, s1, s2, s3 = state[0], state[1], state[2], state[3]
    words = []
    for _ in range(count):
        words.append(_rotate_left(s1 * jnp.uint32(5), 7) * jnp.uint32(9))
        t = s1 << jnp.uint32(9)
        s2 = s2 ^ s0
        s3 = s3 ^ s1
        s1 = s1 ^ s2
        s0 = s0 ^ s3
        s2 = s2 ^ t
        s3 = _rotate_left(s3, 11)
    return jnp.stack([s0, s1, s2, s3]), jnp.stack(words)


def uniform(words: jnp.ndarray, dtype) -> jnp.ndarray:
    """Uniforms in (0, 1) from uint32 words: (the top 24 bits + 1/2) / 2^24, exact in float32."""
    return ((words >> jnp.uint32(8)).astype(dtype) + 0.5) * (2.0**-24)


def normals(state: jnp.ndarray, count: int, dtype=None) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(the advanced state, ``count`` standard normals): Box-Muller on ``count`` words (even ``count``)."""
    if count % 2:
        raise ValueError(f"count must be even (Box-Muller gives pairs), got {count}")
    dtype = jnp.dtype(dtype if dtype is not None else jnp.result_type(float))
    state, words = next_words(state, count)
    u = uniform(words, dtype)
    radius = jnp.sqrt(-2.0 * jnp.log(u[: count // 2]))
    sin_a, cos_a = _trig.sincos(jnp.asarray(2.0 * math.pi, dtype) * (u[count // 2 :] - 0.5))  # a in (-pi, pi)
    return state, jnp.concatenate([radius * cos_a, radius * sin_a])
