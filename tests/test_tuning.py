"""The tuning loss and its gradients: agreement with simulate, finite differences, NaN safety, bounds."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import quadjax as q
from quadjax.config import load_preset, load_scenario
from tuning.config import parse_tuning
from tuning.job import Problem
from tuning.loss import LossTerms, LossWindows, aggregate, batch_rollouts, loss_options
from tuning_helpers import tiny_table


def stack(*trees):
    return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *trees)


def test_mse_equals_simulate():
    """The tuning rollout is the same closed loop as quadjax.simulate: same x MSE, peak tilt, divergence.

    Compared without rotor saturation: saturated, the Table II loop chatters between the rotor
    limits and is chaotic (float rounding differences grow by orders of magnitude within 0.5 s).
    The tuning side is the program the tuner runs within rotor limits (the rotor chain compiled
    in), flown here with limits out of reach (a negative minimum, 1e5 rad/s), then within them:
    one compiled program for both halves.
    """
    gains, sc = load_preset("IAIBSMC", "hover"), load_scenario("hover_d6").scenario
    n = 500
    windows = LossWindows(jnp.asarray([[0.25, 0.5]]), jnp.asarray([[0.25, 0.5]]))
    rollouts = jax.jit(batch_rollouts, static_argnames="options")
    copts = q.ControllerOptions(tilt_limit=math.radians(45))
    limited = loss_options(n, copts, LossTerms(rotor_speed_bounds=(0.0, 2711.0)), rotor_chain=True, save_every=1)
    metrics, _ = q.simulate_batch(stack(gains), stack(sc), jnp.arange(2), q.PAPER_VEHICLE, q.PAPER_VEHICLE,
                                  q.make_timing(horizon=0.5, mse=(0.25, 0.5)), q.SimulationOptions(n_steps=n, controller=copts))
    per = rollouts(gains, stack(sc), windows, jnp.arange(2), q.PAPER_VEHICLE.with_rotor_limits(-1.0, 1e5), q.PAPER_VEHICLE,
                   1e-3, limited)
    assert float(np.max(per["peak_command_speed"])) < 1e5  # the limits are never reached
    np.testing.assert_allclose(np.asarray(per["mse"][0, :, 0]), np.asarray(metrics["mse_x"]).ravel(), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(per["mse"][0, :, 1]), np.asarray(metrics["mse_y"]).ravel(), rtol=1e-4)
    np.testing.assert_allclose(np.asarray(per["peak_tilt"][0]), np.asarray(metrics["peak_tilt"]).ravel(), rtol=1e-4)
    assert np.array_equal(np.asarray(per["diverged"][0]), np.asarray(metrics["diverged"]).ravel())
    # With the limits on, the rotors never turn faster than the limit, but Table II asks for far more.
    per = rollouts(gains, stack(sc), windows, jnp.arange(2), q.PAPER_VEHICLE.with_rotor_limits(0.0, 2711.0), q.PAPER_VEHICLE,
                   1e-3, limited)
    from quadjax.dynamics import rotor_speeds_squared

    applied = np.asarray(per["trajectory"].inputs[0, 0])
    speeds = np.sqrt(np.maximum(np.asarray(jax.vmap(lambda u: rotor_speeds_squared(q.PAPER_VEHICLE, u))(applied)), 0.0))
    assert speeds.max() <= 2711.0 * (1 + 1e-4)
    assert float(np.max(per["peak_command_speed"])) > 2711.0 and float(np.max(per["saturated_fraction"])) > 0


def _central_difference_check(modes):
    """Gradients of the tiny job's loss in the given (mode, segment) pairs against central finite
    differences of the same loss (float64, 0.3 s of hover_d6 with noise, three gains: a tied log
    gain, a linear one and an attitude gain; rotor limits as a penalty, tilt penalty on). The loss
    for the differences is the forward-mode program's primal output (the loss itself, its tangents
    aside): no further program to compile. Returns {mode: (value, gradient)}."""
    cfg = parse_tuning(tiny_table(), "fd")
    u0 = cfg.spec.initial() + jnp.asarray([0.2, 0.3, -0.1])  # away from the bounds, epsilon > 0
    seeds = jnp.asarray([0, 1], dtype=jnp.uint32)
    results, problems = {}, {}
    for mode, segment in (("forward", 0), *modes):
        problems[mode] = Problem(dataclasses.replace(cfg, gradient=mode, segment=segment))
        (value, _), grad = problems[mode].value_and_grad(u0, seeds)
        results[mode] = (float(value), np.asarray(grad))
    loss = lambda u: problems["forward"].value_and_grad(u, seeds)[0][0]
    h = 1e-6
    fd = np.asarray([(float(loss(u0.at[i].add(h))) - float(loss(u0.at[i].add(-h)))) / (2 * h) for i in range(u0.shape[0])])
    assert np.all(np.abs(fd) > 0), fd
    for mode, (_, grad) in results.items():
        np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-9 * np.max(np.abs(fd)), err_msg=mode)
    return results


def test_gradient_matches_central_differences(x64):
    """Forward mode (the tuner's default) agrees with central finite differences of the same loss
    (float64; see ``_central_difference_check``).

    Reverse mode through checkpointed segments against the same differences is
    ``test_reverse_gradient_matches_central_differences`` under ``-m slow`` (its float64 program
    alone costs ~25 s to compile). Its smaller counterpart in the default run is
    ``test_tuning_nan.py::test_reverse_mode_equals_forward_mode``: reverse mode through checkpointed
    segments equal to forward mode in float32, value and derivative.
    """
    _central_difference_check(())


@pytest.mark.slow
def test_reverse_gradient_matches_central_differences(x64):
    """Reverse mode through checkpointed segments agrees with central finite differences, and with
    forward mode (value to 1e-12, gradient to 1e-9), in float64."""
    results = _central_difference_check((("reverse", 50),))
    (forward_value, forward_grad), (reverse_value, reverse_grad) = results["forward"], results["reverse"]
    assert abs(reverse_value - forward_value) < 1e-12 * max(1.0, abs(forward_value))
    np.testing.assert_allclose(reverse_grad, forward_grad, rtol=1e-9)


def test_cvar_is_the_mean_of_the_worst_seeds():
    x = jnp.asarray([[1.0, 5.0, 2.0, 4.0]])
    assert float(aggregate(x, 1.0)[0]) == pytest.approx(3.0)
    assert float(aggregate(x, 0.5)[0]) == pytest.approx(4.5)
    assert float(aggregate(x, 0.1)[0]) == pytest.approx(5.0)
    grad = jax.grad(lambda x: aggregate(x, 0.5)[0])(x)
    np.testing.assert_allclose(np.asarray(grad), [[0.0, 0.5, 0.0, 0.5]])


def test_reparametrisation_and_projection():
    cfg = parse_tuning(tiny_table(), "params")
    spec = cfg.spec
    u0 = spec.initial()
    np.testing.assert_allclose(np.asarray(spec.values(u0)), [e.init for e in spec.entries], rtol=1e-6)
    gains = spec.to_gains(u0, cfg.base_gains)
    assert jax.tree_util.tree_all(jax.tree_util.tree_map(lambda a, b: bool(jnp.allclose(a, b)), gains, cfg.base_gains))
    far = spec.project(u0 + jnp.asarray([100.0, -100.0, 100.0]))
    values = np.asarray(spec.values(far))
    np.testing.assert_allclose(values, [500.0, 0.0, 100.0], rtol=1e-5)
    assert spec.within_bounds(far)
    moved = spec.to_gains(far, cfg.base_gains)
    assert float(moved.gamma[0]) == float(moved.gamma[1]) == pytest.approx(500.0, rel=1e-5)  # tied x and y
    assert float(moved.gamma[2]) == 50.0  # z untouched
