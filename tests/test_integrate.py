"""Fixed-step integrators: convergence order on the closed loop, pytree handling, float precision."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import quadjax as q
from conftest import as_floats, jit_rollout, preset, scenario, short_run
from quadjax.closed_loop import closed_loop_derivative, initial_state
from quadjax.disturbances import disturbance_at
from quadjax.integrate import INTEGRATORS, euler_step, rk4_step

V = q.PAPER_VEHICLE


def _fit_order(dts, errors):
    """Least-squares slope of log(error) against log(dt)."""
    return float(np.polyfit(np.log(dts), np.log(errors), 1)[0])


def test_rk4_and_euler_orders_on_a_linear_pytree():
    """y' = A y for a pytree y = {a, b} with A a rotation plus decay: exact solution known.

    Each integrator runs as one jitted loop whose step count is traced (one compilation for
    every n), which also records the largest |aux - t_k| over the steps: the aux of the first
    stage (at the step's start) must come back with the new state.
    """
    with jax.enable_x64(True):
        rate, spin = -0.3, 2.0
        field = lambda t, y: ({"a": rate * y["a"] - spin * y["b"], "b": spin * y["a"] + rate * y["b"]}, t)
        exact = lambda t: np.exp(rate * t) * np.array([np.cos(spin * t), np.sin(spin * t)])

        def solver(step_fn):
            @jax.jit
            def solve(n):
                dt = 1.0 / n

                def body(k, carry):
                    y, worst = carry
                    y, aux = step_fn(field, k * dt, y, dt)
                    return y, jnp.maximum(worst, jnp.abs(aux - k * dt))

                y0 = {"a": jnp.asarray(1.0), "b": jnp.asarray(0.0)}
                y, worst = jax.lax.fori_loop(0, n, body, (y0, jnp.asarray(0.0)))
                return jnp.stack([y["a"], y["b"]]), worst

            return solve

        for step_fn, expected in ((rk4_step, 4.0), (euler_step, 1.0)):
            ns = (10, 20, 40, 80)
            solve = solver(step_fn)
            finals, worst = zip(*(solve(n) for n in ns))
            assert max(float(w) for w in worst) == 0.0  # aux is t_k, exactly
            errors = [np.max(np.abs(np.asarray(y) - exact(1.0))) for y in finals]
            assert abs(_fit_order(1.0 / np.array(ns), errors) - expected) < 0.15


def test_a_workspace_holding_anything_gives_the_fresh_step():
    """The time loop hands RK4 the previous step's buffers (``Integrator.workspace``): whatever
    they hold (here NaN, infinities, -0), the step is bit for bit the step in fresh zeros, and it
    hands back buffers shaped as it took them."""
    field = lambda t, y: ({"a": -0.3 * y["a"] - 2.0 * y["b"], "b": 2.0 * y["a"] + jnp.sin(t) * y["b"]}, {"t": t, "b": y["b"]})
    y = {"a": jnp.asarray(0.7, jnp.float32), "b": jnp.asarray(-0.2, jnp.float32)}
    t, dt = jnp.asarray(0.1, jnp.float32), jnp.asarray(1e-2, jnp.float32)
    rk4 = INTEGRATORS["rk4"]
    fresh = rk4.workspace(field, t, y)
    garbage = [jnp.nan, jnp.inf, -jnp.inf, -0.0, 3.0e38]
    leaves, treedef = jax.tree_util.tree_flatten(fresh)
    filled = jax.tree_util.tree_unflatten(treedef, [jnp.full_like(x, garbage[i % len(garbage)]) for i, x in enumerate(leaves)])
    expected = jax.jit(rk4_step, static_argnums=0)(field, t, y, dt)
    stepped, aux, handed_back = jax.jit(rk4.step, static_argnums=0)(field, t, y, dt, filled)
    for got, want in zip(jax.tree_util.tree_leaves((stepped, aux)), jax.tree_util.tree_leaves(expected)):
        np.testing.assert_array_equal(np.asarray(got).view(np.uint32), np.asarray(want).view(np.uint32))
    assert jax.tree_util.tree_structure(handed_back) == treedef
    assert [x.shape for x in jax.tree_util.tree_leaves(handed_back)] == [x.shape for x in leaves]


def _closed_loop_integrator(step_fn, gains, sc):
    """Final augmented state after n fixed steps of size dt; one compilation for every (n, dt)."""
    options = q.ControllerOptions()

    @jax.jit
    def integrate(n, dt):
        key = jax.random.key(0)

        def body(k, y):
            d = disturbance_at(sc.disturbance, key, k, dt)
            field = lambda t, y_: closed_loop_derivative(V, V, gains, options, sc.reference, t, y_, d)
            return step_fn(field, k * dt, y, dt)[0]

        final = jax.lax.fori_loop(0, n, body, initial_state(V, gains, options, sc))
        return jnp.concatenate([jnp.ravel(x) for x in jax.tree_util.tree_leaves(final)])

    return integrate


def test_closed_loop_convergence_orders(x64):
    """The whole closed loop (plant, integrators, command filter), IAIIBC hover gains (smooth: no
    sat) on hover_d1 (constant D, so holding D over a step is exact), T = 1 s, float64.

    Error of the final augmented state (max norm) against RK4 at dt = 1e-4 s, whose own error is
    about 1e-11. RK4 slope measured 4.2 over dt = 5e-3 ... 6.25e-4 s (pairwise 4.36, 4.20, 4.10);
    at dt = 1e-2 the 200 rad/s command filter (omega dt = 2) is not yet asymptotic (pairwise 4.46)
    and at 2e-2 RK4 is unstable. Euler slope measured 1.01 over 2.5e-3 ... 3.125e-4 s (it is
    unstable at 1e-2: |1 + lambda dt| > 1 for the filter's poles).
    """
    gains, sc = preset("IAIIBC"), scenario("hover_d1")
    rk4 = _closed_loop_integrator(rk4_step, gains, sc)
    euler = _closed_loop_integrator(euler_step, gains, sc)
    reference = rk4(10_000, 1e-4)
    assert np.all(np.isfinite(reference))

    def errors(integrate, dts):
        return [float(jnp.max(jnp.abs(integrate(int(round(1.0 / dt)), dt) - reference))) for dt in dts]

    dts = np.array([5e-3, 2.5e-3, 1.25e-3, 6.25e-4])
    rk4_errors = errors(rk4, dts)
    assert np.all(np.diff(rk4_errors) < 0)
    assert 3.5 <= _fit_order(dts, rk4_errors) <= 4.5, rk4_errors
    assert rk4_errors[-1] < 1e-7

    dts = np.array([2.5e-3, 1.25e-3, 6.25e-4, 3.125e-4])
    euler_errors = errors(euler, dts)
    assert 0.8 <= _fit_order(dts, euler_errors) <= 1.2, euler_errors


def test_a_rollout_with_euler_takes_euler_steps(x64):
    """``integrator = "euler"`` in a real rollout (whose time loop then carries no integrator
    workspace) is the explicit Euler step of the closed loop: every stored state is that of a
    plain loop of ``euler_step`` (float64; hover_d1's D is constant, so the key plays no part).
    Measured: equal to 4e-16; the same rollout with RK4 differs from it by up to 7e-4 in the
    positions and 0.07 in the velocities (the 200 rad/s command filter), so the tolerance tells them apart."""
    gains, sc = preset("IAIIBC"), scenario("hover_d1")
    timing, options = short_run(0.02, save_every=1)
    _, trajectory = jit_rollout(gains, sc, jax.random.key(0), V, V, timing, dataclasses.replace(options, integrator="euler"))
    euler = _closed_loop_integrator(euler_step, gains, sc)
    for k in (1, 7, options.n_steps - 1):  # sample k holds the state after k steps
        state = np.asarray(euler(k, timing.dt))
        np.testing.assert_allclose(np.asarray(trajectory.position[k]), state[:6], rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.asarray(trajectory.velocity[k]), state[6:12], rtol=0, atol=1e-12)


# Measured on hover_d1, IAIBSMC hover gains, 3 s at dt = 1e-3: the largest relative difference
# between float32 and float64 over the error and input metrics below is 6.5e-6 (peak_U3), mse_x
# 5e-6; rise and settling times agree to within one step. The tolerance 1e-4 leaves 15x margin.
F32_F64_RTOL = 1e-4
COMPARED = ("mse_x", "mse_y", "mse_z", "max_error_x", "max_error_y", "max_error_z", "overshoot",
            "steady_error_x", "steady_error_y", "steady_error_z", "peak_U1", "peak_U2", "peak_U3", "peak_U4",
            "peak_tilt")


def _hover_d1_metrics():
    # The options (and so, in float32, the compiled program) of test_control.py's
    # test_measured_k_equals_oracle_k_on_z_and_yaw: the trajectory every 10 steps is not used here.
    _, options = short_run(3.0, save_every=10)
    timing = q.make_timing(mse=(1.0, 3.0), horizon=3.0)
    metrics, _ = jit_rollout(preset("IAIBSMC"), scenario("hover_d1"), jax.random.key(0), V, V, timing, options)
    return metrics


def test_float32_agrees_with_float64():
    single = _hover_d1_metrics()
    with jax.enable_x64(True):
        double = _hover_d1_metrics()
        assert double["mse_x"].dtype == jnp.float64
    assert single["mse_x"].dtype == jnp.float32
    a, b = as_floats(single), as_floats(double)
    assert not a["diverged"] and not b["diverged"]
    for name in COMPARED:
        assert a[name] == pytest.approx(b[name], rel=F32_F64_RTOL), name
    for name in ("rise_time", "settling_time"):
        assert abs(a[name] - b[name]) <= 1.5e-3, name


def test_tied_to_adds_an_exact_zero_with_a_tangent():
    """``tree.tied_to`` (rk4_step's increment and the first carry are tied, so that scan's
    jvp/vmap fixed point holds in one pass) adds +0 even when the source holds NaN or inf (a -0
    leaf becomes +0), leaves integers alone, and gives a tangent computed from the source (an
    instantiated zero, not a symbolic one) under jvp."""
    from quadjax.tree import tied_to

    source = {"a": jnp.asarray([jnp.nan, 1.0]), "b": jnp.asarray(jnp.inf), "n": jnp.asarray(3, jnp.int32)}
    tied = tied_to({"x": jnp.asarray([-0.0, 2.5]), "z": jnp.zeros(()), "n": jnp.asarray(7, jnp.int32)}, source)
    np.testing.assert_array_equal(np.asarray(tied["x"]), [0.0, 2.5])
    assert float(tied["z"]) == 0.0 and not np.signbit(float(tied["z"]))
    assert tied["n"].dtype == jnp.int32 and int(tied["n"]) == 7
    zero_tied_to = lambda y: tied_to(jnp.zeros(()), {"a": y})
    value, tangent = jax.jvp(zero_tied_to, (jnp.ones(2),), (jnp.ones(2),))
    assert float(value) == 0.0 and float(tangent) == 0.0
    jaxpr = jax.make_jaxpr(lambda x: jax.jvp(zero_tied_to, (x,), (x,))[1])(jnp.ones(2))
    assert jaxpr.eqns, "the tangent is computed from the input, not a symbolic zero"
