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
(u: 1, v: 2, w: 2) integrated by the same RK4 step as the closed loop; the white noise is a
sample-and-hold signal of variance 1 / h over hold intervals of h seconds (the discrete stand-in
for unit-intensity white noise, accurate while h << T), and the output is scaled by sigma. The states start from their stationary distribution, so the gust is
stationary from t = 0.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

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


def stationary_state(key: jax.Array, tc: jnp.ndarray, dtype=None) -> jnp.ndarray:
    """A draw from the filters' stationary distribution: x_u ~ N(0, 1); for v and w, x1 and x2
    are independent with variances 1 / (4 T) and 1 / (4 T^3)."""
    z = jax.random.normal(key, (N_STATES,), dtype=dtype or jnp.result_type(float))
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
    """Unit-variance gusts (n_runs, n_steps, 3) from the same RK4-with-held-noise scheme the
    closed loop uses (one noise sample of variance 1 / (hold dt) per ``hold`` steps), started
    from the stationary distribution (for tests and plots), driven by the simulator's one time
    loop, ``rollout.scan``."""
    from quadjax.integrate import rk4_step
    from quadjax.rollout import SimulationOptions, scan

    tc = jnp.asarray(tc, dtype=float)
    dt = jnp.asarray(dt, dtype=float)

    def one(run_key):
        start_key, run_key = jax.random.split(run_key)
        state0 = stationary_state(start_key, tc)

        def step(state, k):
            noise = jax.random.normal(jax.random.fold_in(run_key, k // hold), (3,), dtype=state.dtype) / jnp.sqrt(hold * dt)
            field = lambda t, y: (filter_derivative(y, noise, tc), None)
            new, _ = rk4_step(field, k * dt, state, dt)
            return new, filter_output(state, tc)

        return scan(step, state0, SimulationOptions(n_steps=n_steps, save_every=1))[1]

    return jax.jit(jax.vmap(one))(jax.random.split(key, n_runs))
