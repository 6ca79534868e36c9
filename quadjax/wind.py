"""Atmospheric turbulence: the Dryden model of MIL-F-8785C / MIL-HDBK-1797 as filtered white noise.

The Dryden spectra (frozen turbulence convected past the vehicle at speed V) are rational, so
each gust component is white noise through a linear shaping filter. With T = L / V:

    longitudinal  H_u(s) = sigma_u sqrt(2 L_u / (pi V)) / (1 + T_u s)                       first order
    lateral       H_v(s) = sigma_v sqrt(L_v / (pi V)) (1 + sqrt(3) T_v s) / (1 + T_v s)^2     second order
    vertical      H_w(s) = sigma_w sqrt(L_w / (pi V)) (1 + sqrt(3) T_w s) / (1 + T_w s)^2     second order

(MIL-F-8785C form, normalised so that the one-sided spectrum of unit white noise integrates to
sigma^2.) MIL-HDBK-1797 writes the lateral and vertical filters with 2 L_v and 2 L_w and halves
those scale lengths at low altitude (2 L_w = h, L_u = 2 L_v); both give the same filters, so one
implementation serves both. Autocorrelations, with tau the time lag:

    R_u(tau) = sigma_u^2 exp(-tau / T_u)
    R_v(tau) = sigma_v^2 (1 - tau / (2 T_v)) exp(-tau / T_v)      (and the same for w)

Low-altitude parameters (h < 1000 ft above ground; the formulas take h in ft, W20 in any unit):

    L_w = h,   L_u = L_v = h / (0.177 + 0.000823 h)^1.2                (ft)
    sigma_w = 0.1 W20,   sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h)^0.4
    W20, the wind speed at 20 ft: 15 kt (light), 30 kt (moderate), 45 kt (severe)

Everything here is SI at the interface (m, m/s, s): ``dryden_parameters`` converts altitude to ft
for the formulas and the scale lengths back to m, and W20 from knots to m/s. For a hovering vehicle
the airspeed of the frozen-turbulence hypothesis is the mean wind speed, so V = the mean wind
speed, floored at ``MIN_CONVECTION_SPEED`` (the model has no meaning in still air, and T = L / V
must stay finite). The mean wind follows the MIL-F-8785C logarithmic profile
W(h) = W20 ln(h / z0) / ln(20 / z0) with z0 = 0.15 ft (flight phase C, near the ground) unless a
mean speed is given.

Simulation (``quadjax.effects``): the filters run with unit intensity (sigma = 1) as five states
(u: 1, v: 2, w: 2); the white noise is a sample-and-hold signal of variance 1 / h over hold
intervals of h seconds (the discrete stand-in for unit-intensity white noise, accurate while
h << T), and the output is scaled by sigma. The states start from their stationary
distribution, so the gust is stationary from t = 0. The filters are linear and their input is
constant over a step, so they are not integrated numerically: ``propagate`` gives their state
exactly (x(t + tau) = Phi(tau) x(t) + Gamma(tau) n, the zero-order-hold solution), and the
simulator evaluates it at the start, the midpoint and the end of each step (the nodes of RK4).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from quadjax import _random

FOOT = 0.3048  # m
KNOT = 1852.0 / 3600.0  # m/s
W20_KNOTS = {"light": 15.0, "moderate": 30.0, "severe": 45.0}
"""Wind speed at 20 ft of MIL-F-8785C / MIL-HDBK-1797 for the three intensities, kt."""
LOW_ALTITUDE_RANGE = (10.0 * FOOT, 1000.0 * FOOT)
"""Altitudes (m) where the low-altitude formulas apply: 10 ft to 1000 ft."""
ROUGHNESS_LENGTH = 0.15 * FOOT
"""z0 of the logarithmic mean-wind profile (flight phase C), m."""
MIN_CONVECTION_SPEED = 0.5
"""Floor on V of the frozen-turbulence hypothesis, m/s (T = L / V must stay finite)."""
N_STATES = 5
"""Filter states: u (1), v (2), w (2)."""


class DrydenParameters(NamedTuple):
    """Intensities and scale lengths of the three gust components (u, v, w), SI units."""

    sigma: jnp.ndarray  # (3,) sigma_u, sigma_v, sigma_w, m/s
    scale: jnp.ndarray  # (3,) L_u, L_v, L_w, m


def dryden_parameters(altitude, w20) -> DrydenParameters:
    """Low-altitude Dryden intensities and scale lengths (NumPy; broadcasts over arrays).

    altitude: height above ground, m (10 ft to 1000 ft; see ``LOW_ALTITUDE_RANGE``).
    w20: wind speed at 20 ft, m/s (``W20_KNOTS[name] * KNOT`` for light / moderate / severe).
    """
    altitude, w20 = np.broadcast_arrays(np.asarray(altitude, dtype=float), np.asarray(w20, dtype=float))
    h = altitude / FOOT  # the formulas take ft
    base = 0.177 + 0.000823 * h
    sigma_w = 0.1 * w20
    sigma_uv = sigma_w / base**0.4
    long_scale = h / base**1.2 * FOOT
    return DrydenParameters(np.stack([sigma_uv, sigma_uv, sigma_w], axis=-1), np.stack([long_scale, long_scale, altitude], axis=-1))


def mean_wind_speed(altitude, w20):
    """Mean wind at ``altitude`` (m) from W20 (m/s): the MIL-F-8785C log profile, m/s (NumPy)."""
    return np.asarray(w20, dtype=float) * np.log(np.asarray(altitude, dtype=float) / ROUGHNESS_LENGTH) / math.log(20.0 * FOOT / ROUGHNESS_LENGTH)


def time_constants(scale, speed):
    """T = L / V per component, s (NumPy): ``scale`` (..., 3), ``speed`` (...), V floored at ``MIN_CONVECTION_SPEED``."""
    return np.asarray(scale, dtype=float) / np.maximum(np.asarray(speed, dtype=float), MIN_CONVECTION_SPEED)[..., None]


# --- the unit-intensity shaping filters ------------------------------------------------------------


def filter_derivative(state: jnp.ndarray, noise: jnp.ndarray, tc: jnp.ndarray) -> jnp.ndarray:
    """d/dt of the five filter states driven by unit-intensity white noise ``noise`` (3,).

    u: T x' = -x + sqrt(2 T) n_u                    (output x: variance 1, R(tau) = exp(-tau/T))
    v, w: controllable form of 1 / (1 + T s)^2:     x1' = x2,  T^2 x2' = n - x1 - 2 T x2
    tc: (3,) time constants T_u, T_v, T_w, s.
    """
    t_u, t_v, t_w = tc[0], tc[1], tc[2]
    return jnp.stack([
        (-state[0] + jnp.sqrt(2.0 * t_u) * noise[0]) / t_u,
        state[2],
        (noise[1] - state[1] - 2.0 * t_v * state[2]) / t_v**2,
        state[4],
        (noise[2] - state[3] - 2.0 * t_w * state[4]) / t_w**2,
    ])


def filter_output(state: jnp.ndarray, tc: jnp.ndarray) -> jnp.ndarray:
    """Unit-variance gusts (u, v, w), (3,): u = x; v, w = sqrt(T) (x1 + sqrt(3) T x2)."""
    t_v, t_w = tc[1], tc[2]
    return jnp.stack([
        state[0],
        jnp.sqrt(t_v) * (state[1] + math.sqrt(3.0) * t_v * state[2]),
        jnp.sqrt(t_w) * (state[3] + math.sqrt(3.0) * t_w * state[4]),
    ])


def _one_minus_decay_times_1_plus(x):
    """1 - exp(-x) (1 + x) for x >= 0, accurate to float32 rounding also for x << 1, where the
    difference cancels (about x^2 / 2): its Taylor series below x = 0.5, the formula above."""
    series = x * x * (0.5 + x * (-1.0 / 3.0 + x * (1.0 / 8.0 + x * (-1.0 / 30.0 + x * (1.0 / 144.0 + x * (-1.0 / 840.0 + x * (1.0 / 5760.0 + x * (-1.0 / 45360.0))))))))
    formula = 1.0 - jnp.exp(-x) * (1.0 + x)
    return jnp.where(x < 0.5, series, formula)


def propagate(state: jnp.ndarray, noise: jnp.ndarray, tc: jnp.ndarray, tau) -> jnp.ndarray:
    """The five filter states after ``tau`` seconds of constant input ``noise`` (3,), exactly:
    the filters of ``filter_derivative`` are linear, so x(t + tau) = Phi(tau) x(t) + Gamma(tau) n.

    u (x' = -x / T + sqrt(2 / T) n), with e = exp(-tau / T):
        x <- e x + sqrt(2 T) (1 - e) n
    v, w (a double pole at -1 / T), with x = tau / T, e = exp(-x):
        x1 <- e ((1 + x) x1 + tau x2) + (1 - e (1 + x)) n
        x2 <- e (-(x / T) x1 + (1 - x) x2) + (x / T) e n
    Every coefficient depends only on (T, tau), constants of a rollout: XLA computes them once,
    before the time loop, and a step costs about 20 multiply-adds.
    """
    ratio = tau / tc  # (3,) tau / T
    decay = jnp.exp(-ratio)
    u = decay[0] * state[0] + jnp.sqrt(2.0 * tc[0]) * -jnp.expm1(-ratio[0]) * noise[0]

    def second_order(x1, x2, n, i):
        e, x, rate = decay[i], ratio[i], ratio[i] / tc[i]
        return (e * (1.0 + x) * x1 + (e * tau) * x2 + _one_minus_decay_times_1_plus(x) * n,
                -(e * rate) * x1 + (e * (1.0 - x)) * x2 + (e * rate) * n)

    v1, v2 = second_order(state[1], state[2], noise[1], 1)
    w1, w2 = second_order(state[3], state[4], noise[2], 2)
    return jnp.stack([u, v1, v2, w1, w2])


def stationary_state(key: jax.Array, tc: jnp.ndarray, dtype=None) -> jnp.ndarray:
    """A draw from the filters' stationary distribution: x_u ~ N(0, 1); for v and w, x1 and x2
    are independent with variances 1 / (4 T) and 1 / (4 T^3)."""
    z = _random.normal(key, N_STATES, dtype or jnp.result_type(float))
    t_v, t_w = tc[1], tc[2]
    std = jnp.stack([jnp.ones_like(t_v), 0.5 / jnp.sqrt(t_v), 0.5 / t_v**1.5, 0.5 / jnp.sqrt(t_w), 0.5 / t_w**1.5])
    return z * std


def autocorrelation(tau, tc, component: str):
    """Normalised autocorrelation R(tau) / sigma^2 of one component ('u', 'v' or 'w'), NumPy."""
    x = np.abs(np.asarray(tau, dtype=float)) / tc
    return np.exp(-x) if component == "u" else (1.0 - 0.5 * x) * np.exp(-x)


def gust_in_world(gust_uvw: jnp.ndarray, heading: jnp.ndarray) -> jnp.ndarray:
    """Rotate (u along the mean wind, v to its right in the horizontal plane, w down) into the
    paper's world axes (x, y, z down); ``heading`` is the direction the mean wind blows toward,
    rad from +x toward +y."""
    c, s = jnp.cos(heading), jnp.sin(heading)
    return jnp.stack([c * gust_uvw[0] - s * gust_uvw[1], s * gust_uvw[0] + c * gust_uvw[1], gust_uvw[2]])


def simulate_filters(key: jax.Array, tc, n_steps: int, dt: float, n_runs: int = 1, hold: int = 1):
    """Unit-variance gusts (n_runs, n_steps, 3) from the scheme the closed loop uses (one noise
    sample of variance 1 / (hold dt) per ``hold`` steps, the filters ``propagate``d exactly over
    each step), started from the stationary distribution (for tests and plots), driven by the
    simulator's one time loop, ``rollout.scan``."""
    from quadjax.rollout import SimulationOptions, scan

    tc = jnp.asarray(tc, dtype=float)
    dt = jnp.asarray(dt, dtype=float)

    def one(run_key):
        start_key, run_key = jax.random.split(run_key)
        state0 = stationary_state(start_key, tc)

        def step(state, k):
            noise = jax.random.normal(jax.random.fold_in(run_key, k // hold), (3,), dtype=state.dtype) / jnp.sqrt(hold * dt)
            return propagate(state, noise, tc, dt), filter_output(state, tc)

        return scan(step, state0, SimulationOptions(n_steps=n_steps, save_every=1))[1]

    return jax.jit(jax.vmap(one))(jax.random.split(key, n_runs))
