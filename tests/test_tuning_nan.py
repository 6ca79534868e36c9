"""NaN safety of the tuning gradients: a diverged (frozen) rollout and a clipped arcsin give finite derivatives."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import quadjax as q
from quadjax import _trig
from quadjax.config import load_preset, load_scenario
from tuning.loss import LossTerms, LossWindows, flat_rollouts, loss_options


def _diverging_rollout_derivatives():
    """(forward value, tangent, outputs), (reverse value, outputs), gradient of the objective of a
    rollout that diverges (frozen by jnp.where), with respect to a scale on the reaching gains k."""
    gains = load_preset("IAIBSMC", "hover")
    sc = load_scenario("hover_d1").scenario
    limits = (0.0, 2474.0)  # rad/s: thrust-to-weight 2.5, Table II diverges
    vehicle = q.PAPER_VEHICLE.with_rotor_limits(*limits)
    windows = LossWindows(jnp.asarray([0.1, 1.0]), jnp.asarray([0.1, 1.0]))
    one = lambda tree: jax.tree_util.tree_map(lambda x: jnp.asarray(x)[None], tree)

    def objective(scale, options):
        g = gains._replace(k=gains.k * scale)
        out = flat_rollouts(one(g), one(sc), one(windows), jnp.asarray([0]), vehicle, q.PAPER_VEHICLE, 1e-3, options)
        out = jax.tree_util.tree_map(lambda x: x[0], out)
        return out["objective"], out

    terms = LossTerms(actuator_weight=1.0, rotor_speed_bounds=limits)
    forward = loss_options(1000, q.ControllerOptions(), terms, rotor_chain=True)
    reverse = loss_options(1000, q.ControllerOptions(), terms, rotor_chain=True, gradient="reverse", segment=100)
    one_ = jnp.asarray(1.0)
    value, tangent, out = jax.jit(lambda s: jax.jvp(lambda s: objective(s, forward), (s,), (one_,), has_aux=True))(one_)
    (value_r, out_r), grad = jax.jit(jax.value_and_grad(lambda s: objective(s, reverse), has_aux=True))(one_)
    return (value, tangent, out), (value_r, out_r), grad


def test_diverging_rollout_has_a_finite_gradient():
    """A rollout that diverges (frozen by jnp.where) must not leak NaN into the gradient, in either
    mode, in float32 (the precision ``tune`` runs in).

    The float64 half (finite in float64 too, and the two modes' values agreeing on the diverging
    rollout) is ``test_diverging_rollout_float64_modes_agree`` under ``-m slow``: its two float64
    programs cost as much to compile as these two (the checkpointed reverse program alone ~70 s
    of CPU). Its smaller counterpart in the default run is this test (finiteness, both modes) and
    ``test_tuning.py::test_gradient_matches_central_differences`` (float64 forward and reverse
    values and gradients agreeing, on a rollout that does not diverge).
    """
    (value, tangent, out), (value_r, out_r), grad = _diverging_rollout_derivatives()
    assert bool(out["diverged"]) and 0.5 < float(out["divergence_time"]) < 1.0, "the test needs a diverging rollout"
    assert np.isfinite(float(value)) and np.isfinite(float(tangent)), "forward mode"
    assert bool(out_r["diverged"]) and np.isfinite(float(grad)), "reverse mode"


@pytest.mark.slow
def test_diverging_rollout_float64_modes_agree():
    """The float64 half of the test above: finite derivatives in both modes, and the two modes agree
    on the loss.

    The saturated rollout is chaotic (rounding differences grow ~1e4-fold before it diverges), so
    the forward and reverse programs, which XLA fuses differently, agree on the loss to float32
    rounding times that growth only; the agreement of the two modes' values is checked in float64,
    where that is far below the bound.
    """
    with jax.enable_x64(True):
        (value, tangent, out), (value_r, out_r), grad = _diverging_rollout_derivatives()
    assert bool(out["diverged"]) and bool(out_r["diverged"]), "float64: the test needs a diverging rollout"
    assert np.isfinite(float(tangent)) and np.isfinite(float(grad)), "float64"
    assert float(value_r) == pytest.approx(float(value), rel=1e-3)


def test_clipped_arcsin_has_a_zero_derivative():
    """The desired attitude clips the argument of arcsin at +-1 (a saturated tilt demand): its
    derivative there must be 0 (the clip's), not 0 * inf = NaN, in float32 and float64."""
    f = lambda v: _trig.arcsin(jnp.clip(v, -1.0, 1.0))
    for dtype in (jnp.float32,):
        for v in (1.3, -1.0, 1.0):
            assert float(jax.grad(f)(jnp.asarray(v, dtype))) == 0.0
            assert float(jax.jvp(f, (jnp.asarray(v, dtype),), (jnp.asarray(1.0, dtype),))[1]) == 0.0
        assert float(f(jnp.asarray(1.0, dtype))) == pytest.approx(math.pi / 2)
        assert float(jax.grad(f)(jnp.asarray(0.3, dtype))) == pytest.approx(1 / math.sqrt(1 - 0.09), rel=1e-5)
    with jax.enable_x64(True):
        assert float(jax.grad(f)(jnp.asarray(1.2, jnp.float64))) == 0.0
        assert math.isnan(float(_trig.arcsin(jnp.asarray(1.5, jnp.float64))))
