"""quadjax._trig: the float32 polynomial sin, cos and arcsin against float64, and ``stored``
being the identity bit for bit, in value and derivative."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadjax import _trig

# Stated bounds (the module docstring): about 2e-7 absolute, a unit or two in the last place of 1.
# Measured here: 1.3e-7 (sin), 1.2e-7 (cos), 1.6e-7 (arcsin, whose values reach pi/2, where one
# float32 ulp is 1.2e-7).
SIN_COS_ABS = 2e-7
ARCSIN_ABS = 2.5e-7


def _angles(rng):
    """float32 angles over the documented range |x| < 2e4 rad, dense near zero and near multiples of pi/2."""
    wide = rng.uniform(-2e4, 2e4, 20000)
    small = rng.uniform(-4.0, 4.0, 20000)
    near_half_turns = (np.arange(-40, 41) * (np.pi / 2))[:, None] + rng.uniform(-1e-3, 1e-3, (81, 50))
    return np.concatenate([wide, small, near_half_turns.ravel(), [0.0, -0.0, np.pi, -np.pi]]).astype(np.float32)


def test_sincos_matches_float64_within_the_stated_bound(rng):
    x = _angles(rng)
    sin_x, cos_x = jax.jit(_trig.sincos)(jnp.asarray(x))
    exact = x.astype(np.float64)  # the float32 input itself, evaluated in float64
    assert np.max(np.abs(np.asarray(sin_x, np.float64) - np.sin(exact))) < SIN_COS_ABS
    assert np.max(np.abs(np.asarray(cos_x, np.float64) - np.cos(exact))) < SIN_COS_ABS
    np.testing.assert_array_equal(np.asarray(_trig.sin(x)), np.asarray(sin_x))
    np.testing.assert_array_equal(np.asarray(_trig.cos(x)), np.asarray(cos_x))


def test_arcsin_matches_float64_within_the_stated_bound(rng):
    x = np.concatenate([rng.uniform(-1.0, 1.0, 50000), np.linspace(-1.0, 1.0, 20001),
                        [-1.0, 1.0, 0.5, -0.5, 0.0]]).astype(np.float32)
    value = np.asarray(jax.jit(_trig.arcsin)(jnp.asarray(x)), np.float64)
    assert np.max(np.abs(value - np.arcsin(x.astype(np.float64)))) < ARCSIN_ABS
    assert np.isnan(float(_trig.arcsin(jnp.float32(1.5))))


def test_float64_falls_back_to_the_library_functions(rng, x64):
    x = jnp.asarray(rng.uniform(-10.0, 10.0, 100))
    sin_x, cos_x = _trig.sincos(x)
    np.testing.assert_array_equal(sin_x, jnp.sin(x))
    np.testing.assert_array_equal(cos_x, jnp.cos(x))


# Normal floats, signed zeros, infinities and NaN (XLA:CPU flushes subnormals to zero in any
# arithmetic, this included, so they are left out).
SPECIAL = np.array([0.0, -0.0, 1.5, -2.25e-38, 3.4e38, np.inf, -np.inf, np.nan], np.float32)


@pytest.mark.parametrize("shape", [(), (3,), (2, 3), (40,)])
def test_stored_is_the_identity_bit_for_bit(rng, shape):
    values = rng.choice(SPECIAL, size=(64,) + shape).astype(np.float32)
    one = jax.jit(jax.vmap(_trig.stored))(jnp.asarray(values))
    assert np.asarray(one).dtype == np.float32
    np.testing.assert_array_equal(np.asarray(one).view(np.uint32), values.view(np.uint32))  # -0 and NaN bits kept
    for value in values[:4]:
        np.testing.assert_array_equal(np.asarray(_trig.stored(jnp.asarray(value))).view(np.uint32), value.view(np.uint32))


def test_stored_has_the_derivative_of_the_identity(rng):
    f = lambda x: jnp.sum(jnp.sin(x) * _trig.stored(x * x))
    g = lambda x: jnp.sum(jnp.sin(x) * (x * x))
    x = jnp.asarray(rng.normal(size=5), jnp.float32)
    np.testing.assert_array_equal(jax.grad(f)(x), jax.grad(g)(x))
    tangent = jnp.asarray(rng.normal(size=5), jnp.float32)
    np.testing.assert_array_equal(jax.jvp(f, (x,), (tangent,))[1], jax.jvp(g, (x,), (tangent,))[1])
    np.testing.assert_array_equal(jax.jacfwd(_trig.stored)(x), np.eye(5, dtype=np.float32))
