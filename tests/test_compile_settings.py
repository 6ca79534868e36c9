"""XLA's default compilation settings, which users get, against the quicker ones the suite runs with.

``make test`` compiles with the older loop emitters and LLVM -O1 (``conftest.QUICK_COMPILE``),
which build a program in about 0.6 of the time. These tests compile the default closed loop with
each setting explicitly (per-program ``compiler_options``, whatever the run's ``XLA_FLAGS``), so
every run checks that the numbers the suite asserts are the numbers users get, and that the
batch invariance the README promises (a rollout's numbers do not depend on the batch around it,
bit for bit) holds under XLA's defaults too.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import quadjax as q

from conftest import QUICK_OPTIONS, XLA_DEFAULTS, preset, scenario, short_run

pytestmark = pytest.mark.skipif(os.environ.get("QUADJAX_TEST_XLA") == "unsupported",
                                reason="this XLA does not take the quick settings (tests/conftest.py): the run compiles with its defaults")


def _arguments(n: int):
    """n rollouts of hover_d6 (noise on) with the IAIBSMC hover gains scaled per rollout, 1 s."""
    gains = preset("IAIBSMC")
    scale = jnp.linspace(0.8, 1.2, 4)[:n]
    batch = jax.tree_util.tree_map(lambda g: g[None] * (scale.reshape((n,) + (1,) * g.ndim) if g.ndim else scale), gains)
    scenarios = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n,) + jnp.shape(x)), scenario("hover_d6"))
    timing, options = short_run(1.0)
    return batch, scenarios, jnp.arange(n), q.PAPER_VEHICLE, q.PAPER_VEHICLE, timing, options


def _run(n: int, compiler_options: dict) -> dict:
    args = _arguments(n)
    compiled = q.simulate_flat.lower(*args).compile(compiler_options)
    metrics, _ = compiled(*q.simulate_flat.arguments(*args)[0])
    return {name: np.asarray(value) for name, value in metrics.items()}


@pytest.fixture(scope="module")
def default_batch_of_four():
    return _run(4, XLA_DEFAULTS)


def test_default_settings_give_the_numbers_of_the_quick_ones(default_batch_of_four):
    """Every metric of four rollouts, compiled with XLA's defaults and with the suite's quicker
    settings: equal to float32 rounding (the two fuse and order the arithmetic differently).
    Measured (2026-12-21): at most 3.4e-6 relative (the peak of U_3; the MSEs 1e-6), the flags
    equal. A program compiled with explicit ``compiler_options`` is, bit for bit, the one the
    same settings give through ``XLA_FLAGS`` (checked by hand both ways, the same day)."""
    quick = _run(4, QUICK_OPTIONS)
    assert set(quick) == set(default_batch_of_four)
    assert not default_batch_of_four["diverged"].any()
    for name, value in default_batch_of_four.items():
        np.testing.assert_allclose(quick[name], value, rtol=1e-4, atol=1e-7, err_msg=name)


def test_default_settings_keep_a_rollout_independent_of_its_batch(default_batch_of_four):
    """The first two rollouts of the batch of four, run as a batch of two with XLA's defaults:
    bit for bit the same (``simulate.MIN_PER_DEVICE``; the README's promise)."""
    two = _run(2, XLA_DEFAULTS)
    for name, value in two.items():
        np.testing.assert_array_equal(value, default_batch_of_four[name][:2], err_msg=name)
