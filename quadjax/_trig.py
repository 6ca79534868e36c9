"""sin, cos and arcsin for the closed loop, written in arithmetic that XLA's CPU loops vectorise.

XLA:CPU evaluates ``jnp.sin``, ``jnp.cos`` and ``jnp.arcsin`` one element at a time through
scalar library calls (about 3.5 ns, 3.5 ns and 9 ns per float32 element on the 2-core benchmark
machine, against 0.4 ns for a multiply-add), and it treats sin and cos as cheap, so it
recomputes them inside every fused loop that reads them. The RK4 step of one rollout needs
about 50 of them. In float32 the functions below reduce the argument to [-pi/2, pi/2] by a
three-part Cody-Waite reduction and evaluate short polynomials (sin, cos: fitted here; arcsin:
Cephes ``asinf``), accurate to about 2e-7 absolute (a unit or two in the last place of 1,
float32 rounding level) for |x| < 2e4 rad; they compile to a few fused multiply-adds that
vectorise over the batch (``tests/test_trig.py`` holds them to 2e-7, arcsin to 2.5e-7, against
float64). In float64 (or any other dtype) they are ``jnp.sin``, ``jnp.cos`` and ``jnp.arcsin``
themselves, so x64 runs keep full double precision. ``sincos`` marks its results ``stored``
(computed once per fused program rather than once per reader). The measurements behind all
this are in benchmarks/README.md.

``sincos`` and ``arcsin`` are jitted, and so are the per-axis pieces of the law, the reference
and the disturbance (``control.sliding_surface``, ``control.commanded_acceleration``,
``references._axis_at``, ``disturbances._axis_part``): a trace of the closed loop calls each at
many places with the same scalar shapes, and a jitted function is traced once and reused at the
others (``benchmarks/bench_compile.py``: the default simulate program traces and lowers in
1.1-1.2 CPU-s instead of 1.5, a forward-mode tuning gradient in 3.3 instead of 4.3). XLA inlines
the calls before it optimises, so the compiled program is the one it was (same fused loops,
same numbers).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

_f32 = np.float32
# pi split into three parts whose products with the half-turn index j stay exact for |j| < 2^13.
_PI_1, _PI_2, _PI_3 = _f32(3.140625), _f32(9.67502593994140625e-4), _f32(1.50995799097837543e-7)
# Near-minimax polynomials on [-pi/2, pi/2] (fitted for this module; abs error < 1.6e-7 in float32):
# sin r = r + r z (S3 + z (S5 + z (S7 + z S9))), cos r = 1 - z/2 + z^2 (C4 + z (C6 + z (C8 + z C10))), z = r^2.
_SIN = (_f32(2.601902906462783e-06), _f32(-1.9807417993433774e-4), _f32(8.333025500178337e-3), _f32(-1.6666656732559204e-1))
_COS = (_f32(-2.605149518331018e-07), _f32(2.476016197761055e-05), _f32(-1.3888361863791943e-3), _f32(4.166663810610771e-2))
_ASIN = (_f32(4.2163199048e-2), _f32(2.4181311049e-2), _f32(4.5470025998e-2), _f32(7.4953002686e-2), _f32(1.6666752422e-1))


@jax.custom_jvp
def stored(value):
    """``value`` itself, bit for bit, marked for XLA:CPU to compute once and store.

    XLA:CPU fuses a cheap elementwise value into every fused loop that reads it, recomputing
    it there; a value with many readers (a sine, a reference sample, a sliding surface) is then
    evaluated many times per step. A reduction is one of the operations it will not duplicate,
    so each element is written as the product of the pair (value, 1): exactly the value for
    every float (signed zeros, infinities and NaN included; XLA:CPU flushes subnormals in any
    arithmetic), stored once. A division by ``like * 0 + 1`` did the same before, at the cost of
    a divide per element: the nominal step is 3.6 % faster this way (benchmarks/README.md,
    session 21). A small array is stored element by element (``_SMALL``: reduced whole, the
    sensors' (6,) vectors made the effects step 1.6 x slower). The derivative is the value's
    derivative, stored the same way but as a sum with 0, which reverse mode can transpose.
    """
    return _each(jnp.asarray(value), _product_with_one)


@stored.defjvp
def _stored_jvp(primals, tangents):
    (value,), (tangent,) = primals, tangents
    return stored(value), _each(jnp.asarray(tangent), _sum_with_zero)


_SMALL = 16
"""Arrays of at most this many elements (a rollout's vectors, batched or not) are stored element
by element; a larger one (a time grid, a batch outside ``vmap``) is reduced whole."""


def _pair(x, other):
    """(x, other) stacked on a new leading axis, in lax primitives (a few per stored value)."""
    column = jax.lax.broadcast_in_dim(x, (1,) + x.shape, tuple(range(1, x.ndim + 1)))
    return jax.lax.concatenate([column, jax.lax.full_like(column, other)], 0)


def _product_with_one(x):
    return jax.lax.reduce(_pair(x, 1), np.array(1, x.dtype), jax.lax.mul, (0,))


def _sum_with_zero(x):
    return jax.lax.reduce(_pair(x, 0), np.array(0, x.dtype), jax.lax.add, (0,))


def _each(value, store):
    if value.ndim == 0 or value.size > _SMALL:
        return store(value)
    return jnp.stack([_each(v, store) for v in value])


def _is_f32(x) -> bool:
    return jnp.result_type(x) == jnp.float32


@jax.jit
def sincos(x):
    """(sin x, cos x) sharing one range reduction; x in rad."""
    x = jnp.asarray(x)
    if not _is_f32(x):
        return stored(jnp.sin(x)), stored(jnp.cos(x))
    j = jnp.round(x * _f32(1.0 / math.pi))  # nearest half turn: x = j pi + r, |r| <= pi/2
    r = ((x - j * _PI_1) - j * _PI_2) - j * _PI_3
    z = r * r
    sin_r = r + r * z * (_SIN[3] + z * (_SIN[2] + z * (_SIN[1] + z * _SIN[0])))
    cos_r = (_f32(1.0) - _f32(0.5) * z) + z * z * (_COS[3] + z * (_COS[2] + z * (_COS[1] + z * _COS[0])))
    odd = (j.astype(jnp.int32) & 1) != 0  # sin(r + pi) = -sin r, cos(r + pi) = -cos r
    sin_x = jnp.where(odd, -sin_r, sin_r)
    cos_x = jnp.where(odd, -cos_r, cos_r)
    return stored(sin_x), stored(cos_x)


def sin(x):
    """sin x, x in rad (see ``sincos``)."""
    return sincos(x)[0]


def cos(x):
    """cos x, x in rad (see ``sincos``)."""
    return sincos(x)[1]


@jax.jit
def arcsin(x):
    """arcsin x in rad for x in [-1, 1] (NaN outside, like ``jnp.arcsin``)."""
    x = jnp.asarray(x)
    # Derivative safety (values unchanged): at |x| = 1 exactly (a clipped argument, e.g. a
    # saturated tilt demand) the slope is infinite and the clip's zero tangent times it would be
    # NaN in jvp and grad (0 * inf), so the derivative there is taken as zero (what the clip passes
    # on); and sqrt only ever sees the z of the branch that is used, since reverse mode multiplies
    # the unused branch's zero cotangent by sqrt's slope (infinite at x = 0, where z = x^2 = 0).
    edge = jnp.abs(x) == 1.0
    if not _is_f32(x):
        return jnp.where(edge, jnp.sign(x) * (jnp.pi / 2), jnp.arcsin(jnp.where(edge, 0.0, x)))
    a = jnp.abs(x)
    large = a > _f32(0.5)  # arcsin a = pi/2 - 2 arcsin(sqrt((1 - a) / 2))
    z = jnp.where(large, _f32(0.5) * (_f32(1.0) - a), a * a)
    root = large & ~edge
    s = jnp.where(root, jnp.sqrt(jnp.where(root, z, _f32(1.0))), jnp.where(large, _f32(0.0), a))
    p = z * (_ASIN[4] + z * (_ASIN[3] + z * (_ASIN[2] + z * (_ASIN[1] + z * _ASIN[0])))) * s + s
    p = jnp.where(large, _f32(math.pi / 2) - (p + p), p)
    return jnp.where(x < 0, -p, p)
