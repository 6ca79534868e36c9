"""The Dryden turbulence model (``quadjax.wind``) against its specification.

Parameters: the low-altitude formulas of MIL-F-8785C / MIL-HDBK-1797, recomputed here in feet and
knots, must match the SI values the module returns. Filters: their exact solution over a step
(``propagate``) must equal the filters' differential equations integrated finely by RK4; the
held-noise scheme the closed loop uses, run on its own over many correlation times, must give unit
variance and the Dryden autocorrelations exp(-tau/T) (longitudinal) and (1 - tau/2T) exp(-tau/T)
(lateral and vertical), whose zero crossing sits at tau = 2T.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadjax import wind
from quadjax.integrate import rk4_step

DT = 1e-3
TC = np.array([0.05, 0.04, 0.06])  # s: short, so that 40,000 steps hold about 800 correlation times


@pytest.fixture(scope="module")
def gusts():
    return np.asarray(wind.simulate_filters(jax.random.key(7), TC, 40_000, DT, n_runs=24), dtype=float)


def test_low_altitude_parameters_match_the_formulas_in_feet():
    for altitude_m, name in [(10.0, "light"), (30.48, "moderate"), (150.0, "severe")]:
        h = altitude_m / 0.3048  # ft
        w20 = wind.W20_KNOTS[name] * 1.6878098571  # kt -> ft/s
        sigma_w = 0.1 * w20
        sigma_u = sigma_w / (0.177 + 0.000823 * h) ** 0.4
        l_u = h / (0.177 + 0.000823 * h) ** 1.2
        p = wind.dryden_parameters(altitude_m, wind.W20_KNOTS[name] * wind.KNOT)
        np.testing.assert_allclose(p.sigma, np.array([sigma_u, sigma_u, sigma_w]) * 0.3048, rtol=1e-9)
        np.testing.assert_allclose(p.scale, np.array([l_u, l_u, h]) * 0.3048, rtol=1e-9)
    # Light turbulence at 10 m: sigma_w = 1.5 kt = 0.772 m/s, L_w = 10 m, L_u = 67.4 m.
    p = wind.dryden_parameters(10.0, 15 * wind.KNOT)
    assert p.sigma[2] == pytest.approx(0.7717, abs=1e-4) and p.scale[0] == pytest.approx(67.37, abs=0.01)
    assert wind.KNOT == pytest.approx(0.514444, rel=1e-6) and wind.FOOT == 0.3048
    # The log profile gives W20 at 20 ft.
    assert wind.mean_wind_speed(20 * 0.3048, 7.0) == pytest.approx(7.0)


def test_time_constants_floor_the_convection_speed():
    tc = wind.time_constants(np.array([[60.0, 60.0, 10.0]]), np.array([0.0]))
    np.testing.assert_allclose(tc, [[120.0, 120.0, 20.0]])  # V = 0.5 m/s
    np.testing.assert_allclose(wind.time_constants(np.array([10.0, 10.0, 5.0]), np.array(5.0)), [2.0, 2.0, 1.0])


@pytest.mark.parametrize("tau, substeps", [(1e-3, 10), (0.05, 200), (0.6, 1000), (3.0, 2000)])
def test_propagate_is_the_filters_solution_under_held_noise(tau, substeps):
    """The closed form of x(t + tau) equals the filter ODE integrated by RK4 in substeps of at most
    1.5 ms (float32: rounding of the substeps' sums, about 1e-6 of the state)."""
    tc = jnp.asarray([1.7, 2.3, 0.4])
    state, noise = jnp.asarray([0.3, -0.2, 0.5, 0.1, -0.7]), jnp.asarray([1.0, -2.0, 0.5])
    substep = lambda _, y: rk4_step(lambda t, z: (wind.filter_derivative(z, noise, tc), None), 0.0, y, tau / substeps)[0]
    fine = jax.jit(lambda y: jax.lax.fori_loop(0, substeps, substep, y))(state)
    np.testing.assert_allclose(np.asarray(wind.propagate(state, noise, tc, tau)), np.asarray(fine), rtol=0, atol=5e-6)


def test_propagate_gain_without_cancellation():
    """1 - exp(-x) (1 + x), the second-order filters' noise gain, to float32 rounding also where it
    is x^2 / 2 of nearly equal terms (x = dt / T: 1e-4 .. 1e-3 at dt = 1 ms)."""
    x = np.array([1e-5, 1e-4, 1e-3, 0.1, 0.3, 0.4999, 0.5, 2.0, 20.0])
    exact = -np.expm1(-x) - x * np.exp(-x)
    got = np.asarray(wind._one_minus_decay_times_1_plus(jnp.asarray(x, jnp.float32)), dtype=float)
    np.testing.assert_allclose(got, exact, rtol=4e-7)


def test_filter_output_has_unit_variance(gusts):
    variance = gusts.reshape(-1, 3).var(axis=0)
    # About 24 x 800 independent stretches: the standard error of the variance is about 1.5 %.
    np.testing.assert_allclose(variance, 1.0, atol=0.06)
    np.testing.assert_allclose(gusts.reshape(-1, 3).mean(axis=0), 0.0, atol=0.03)


def test_filter_starts_stationary():
    first = np.asarray(wind.simulate_filters(jax.random.key(3), TC, 1, DT, n_runs=4000), dtype=float)[:, 0]
    np.testing.assert_allclose(first.var(axis=0), 1.0, atol=0.08)


@pytest.mark.parametrize("component", range(3), ids=["u", "v", "w"])
def test_autocorrelation_matches_the_dryden_form(gusts, component):
    x = gusts[:, :, component]
    tc = TC[component]
    name = "uvw"[component]
    for lags_in_t in (0.25, 0.5, 1.0, 1.5, 2.0, 3.0):
        lag = int(round(lags_in_t * tc / DT))
        measured = np.mean(x[:, :-lag] * x[:, lag:]) / np.mean(x * x)
        expected = float(wind.autocorrelation(lag * DT, tc, name))
        assert measured == pytest.approx(expected, abs=0.04), (name, lags_in_t, measured, expected)
    if name == "u":  # the correlation time: R falls to 1/e at tau = T
        assert float(wind.autocorrelation(tc, tc, "u")) == pytest.approx(math.exp(-1))
    else:  # the lateral form crosses zero at tau = 2T
        assert float(wind.autocorrelation(2 * tc, tc, name)) == pytest.approx(0.0, abs=1e-12)


def test_gust_rotation_into_world_axes():
    g = np.array([1.0, 0.0, 0.3])
    np.testing.assert_allclose(wind.gust_in_world(g, 0.0), [1.0, 0.0, 0.3], atol=1e-7)
    np.testing.assert_allclose(wind.gust_in_world(g, math.pi / 2), [0.0, 1.0, 0.3], atol=1e-6)
    np.testing.assert_allclose(wind.gust_in_world(np.array([0.0, 1.0, 0.0]), math.pi / 2), [-1.0, 0.0, 0.0], atol=1e-6)
