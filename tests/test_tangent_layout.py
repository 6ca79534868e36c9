"""``tuning.gradient``: forward mode with the tangents laid out as copies of the batch gives the
Jacobian of the plain vmapped ``jvp``, for every split of the parameters over the copies."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tuning import gradient


def _rows(U):
    """A row-separable f: values (M,) and an aux with the rows leading, each from its own row."""
    weights = jnp.arange(1.0, U.shape[1] + 1.0)
    values = jnp.sin(U @ weights) + jnp.sum(U**3, axis=1)
    return values, {"square": values**2, "count": jnp.full(U.shape[0], U.shape[1])}


@pytest.mark.parametrize("rows, params, rollouts", [(1, 13, 8), (1, 13, 2), (1, 13, 64), (3, 5, 6), (4, 1, 4), (2, 7, 3)])
def test_copies_give_the_plain_jacobian(rows, params, rollouts):
    U = jnp.asarray(np.random.default_rng(rows * params).normal(size=(rows, params)), jnp.float32)
    (values, aux), jacobian = gradient.value_and_jacobian(_rows, U, rollouts)
    expected_values, expected_aux = _rows(U)
    # the same arithmetic on a taller matrix: XLA may order the product's sum differently (an ulp)
    np.testing.assert_allclose(values, expected_values, rtol=1e-6)
    np.testing.assert_allclose(aux["square"], expected_aux["square"], rtol=1e-6)
    np.testing.assert_array_equal(aux["count"], expected_aux["count"])
    # the plain way: one vmapped jvp per parameter
    plain = jax.vmap(lambda t: jax.jvp(lambda V: _rows(V)[0], (U,), (t,))[1])(
        jnp.eye(params, dtype=U.dtype)[:, None, :] * jnp.ones((1, rows, 1), U.dtype))
    np.testing.assert_allclose(jacobian, plain.T, rtol=1e-6, atol=1e-6)
    assert jacobian.shape == (rows, params)


def test_copies_fill_a_device_with_lanes(monkeypatch):
    """g is the fewest copies giving a device LANES rollouts, at most one per parameter."""
    monkeypatch.setattr(gradient.simulate, "batch_device_count", lambda: 2)
    assert gradient.copies_for(13, 8) == 4  # 4 rollouts a device -> 16
    assert gradient.copies_for(13, 2) == 13  # 1 a device: one tangent per copy
    assert gradient.copies_for(13, 32) == 1  # 16 already: the plain way
    assert gradient.copies_for(13, 64) == 1
    assert gradient.copies_for(1, 2) == 1
