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


LIMITS = (0.0, 2474.0)  # rad/s: thrust-to-weight 2.5, Table II diverges


def _derivative_programs():
    """Jitted (forward, reverse) derivatives of the objective of one hover_d1 rollout (1 s, the
    rotor chain compiled in) with respect to a scale on the reaching gains k, each a function of
    (scale, simulated vehicle): the vehicle is traced, so the same two programs fly it within
    ``LIMITS`` (Table II diverges; frozen by jnp.where) and with rotors that never saturate.

    forward(s, v) -> (value, tangent, outputs); reverse(s, v) -> ((value, outputs), gradient).
    """
    gains = load_preset("IAIBSMC", "hover")
    sc = load_scenario("hover_d1").scenario
    windows = LossWindows(jnp.asarray([0.1, 1.0]), jnp.asarray([0.1, 1.0]))
    one = lambda tree: jax.tree_util.tree_map(lambda x: jnp.asarray(x)[None], tree)

    def objective(scale, vehicle, options):
        g = gains._replace(k=gains.k * scale)
        out = flat_rollouts(one(g), one(sc), one(windows), jnp.asarray([0]), vehicle, q.PAPER_VEHICLE, 1e-3, options)
        out = jax.tree_util.tree_map(lambda x: x[0], out)
        return out["objective"], out

    terms = LossTerms(actuator_weight=1.0, rotor_speed_bounds=LIMITS)
    forward = loss_options(1000, q.ControllerOptions(), terms, rotor_chain=True)
    reverse = loss_options(1000, q.ControllerOptions(), terms, rotor_chain=True, gradient="reverse", segment=100)
    one_ = jnp.asarray(1.0)
    fwd = jax.jit(lambda s, v: jax.jvp(lambda s: objective(s, v, forward), (s,), (one_,), has_aux=True))
    rev = jax.jit(jax.value_and_grad(lambda s, v: objective(s, v, reverse), has_aux=True))
    return fwd, rev


def _vehicle(limits):
    return q.PAPER_VEHICLE.with_rotor_limits(*limits)


@pytest.fixture(scope="module")
def programs():
    """The two float32 programs, compiled once for the tests below."""
    return _derivative_programs()


def test_diverging_rollout_has_a_finite_gradient(programs):
    """A rollout that diverges (frozen by jnp.where) must not leak NaN into the gradient, in either
    mode, in float32 (the precision ``tune`` runs in).

    The float64 half (finite in float64 too, and the two modes' values agreeing on the diverging
    rollout) is ``test_diverging_rollout_float64_modes_agree`` under ``-m slow``: its two float64
    programs cost as much to compile as these two (the checkpointed reverse program alone ~70 s
    of CPU). Its smaller counterpart in the default run is this test (finiteness, both modes) and
    ``test_reverse_mode_equals_forward_mode`` below (the same two programs agreeing on a rollout
    that does not diverge).
    """
    fwd, rev = programs
    one, vehicle = jnp.asarray(1.0), _vehicle(LIMITS)
    value, tangent, out = fwd(one, vehicle)
    (value_r, out_r), grad = rev(one, vehicle)
    assert bool(out["diverged"]) and 0.5 < float(out["divergence_time"]) < 1.0, "the test needs a diverging rollout"
    assert np.isfinite(float(value)) and np.isfinite(float(tangent)), "forward mode"
    assert bool(out_r["diverged"]) and np.isfinite(float(grad)), "reverse mode"


def test_reverse_mode_equals_forward_mode(programs):
    """Reverse mode through checkpointed segments (segment = 100 of 1000 steps, the cotangent
    guard of ``finite_cotangent`` in every step) gives forward mode's value and derivative, in
    float32, on the same compiled programs with rotors that never saturate (reversible, no upper
    bound in reach: no divergence).

    This is the default run's check of the reverse-mode tuning gradient;
    ``test_tuning.py::test_reverse_gradient_matches_central_differences`` (``-m slow``) checks it
    against finite differences in float64, and ``test_gradients.py`` checks plain-scan reverse
    mode against finite differences on every gain. Measured: the values agree to 2e-6 and 7e-8
    relative, the derivatives (-0.562 and +0.262 at the two scales: a sign change between them)
    to 1.3e-3 and 4.6e-4, float32 rounding accumulated over 1000 steps of the stiff loop (the
    200 rad/s command filter, the switching term); in float64 they agree to 1e-9 (the slow test).
    """
    fwd, rev = programs
    for scale in (1.0, 1.5):
        s, vehicle = jnp.asarray(scale), _vehicle((-1.0, 1e5))  # a negative minimum: no lower bound
        value, tangent, out = fwd(s, vehicle)
        (value_r, out_r), grad = rev(s, vehicle)
        assert not bool(out["diverged"]) and not bool(out_r["diverged"])
        assert abs(float(tangent)) > 0, "the objective must depend on k"
        assert float(value_r) == pytest.approx(float(value), rel=1e-4)
        assert float(grad) == pytest.approx(float(tangent), rel=5e-3)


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
        fwd, rev = _derivative_programs()
        one, vehicle = jnp.asarray(1.0), _vehicle(LIMITS)
        value, tangent, out = fwd(one, vehicle)
        (value_r, out_r), grad = rev(one, vehicle)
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
