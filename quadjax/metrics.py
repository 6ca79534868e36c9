"""Metrics accumulated inside the scan carry, as (init, update, finalize) triples.

A 40 s rollout at dt = 1e-3 s has 40,000 steps; no metric here stores them. Each accumulator
sees one ``Sample`` per step k = 0..n_steps-1: the state at the step's start, t_k = k dt, and the
inputs computed from it (held over the step by RK4's first stage), and keeps a few numbers.
Windows are half-open in sample index, [round(t0/dt), round(t1/dt)): the paper's MSE window
(20, 30) s at dt = 1e-3 s averages exactly 10,000 samples. A rollout chooses its set of metrics
with ``SimulationOptions.metrics`` (``ReportMetrics``, below, by default; the tuning loss is
another set, ``tuning.loss.LossTerms``): any hashable object whose ``accumulator(step_axis)``
gives an ``Accumulator``.

Definitions (the paper defines none but the MSE, NOTES.md section 5):

- ``mse_{x,y,z}``: mean of (p - p_d)^2 over the MSE window, eq. (46). m^2.
- ``max_error_{x,y,z}``: max |p - p_d| over the max-error window. m.
- On the step axis (default x), over the step window, with e(t) = p - p_d and e0 = e(0):
  ``overshoot``: 100 * max(0, max_t -e(t)/e0) in % of the initial error (peak overshoot);
  ``rise_time``: t90 - t10, where tq is the first time the error has shrunk by q % of e0
  (10-90 % rise time; the window end if never reached); ``settling_time``: the last time
  |e| > 2 % |e0| (2 % settling time; 0 if always inside). Meaningful for set-point steps.
- ``steady_error_{x,y,z}``: mean |p - p_d| over the steady-state window. m.
- ``peak_U1..peak_U4``: max |U_j| over the run (N, N, N, N m); ``peak_rotor_speed``: max over
  rotors and time of sqrt(max(Omega_i^2, 0)) from eq. (2), rad/s; ``peak_tilt``: max angle
  between body z and vertical, acos(cos phi cos theta), deg.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import jax.numpy as jnp

POSITION_AXES = ("x", "y", "z")


class MetricWindows(NamedTuple):
    """Time windows (start, end) in s, each shape (2,). Traced: changing them does not recompile."""

    mse: jnp.ndarray
    max_error: jnp.ndarray
    step: jnp.ndarray
    steady_state: jnp.ndarray


class Sample(NamedTuple):
    """What a metric sees of step k (what no metric reads is never computed: XLA drops it)."""

    index: jnp.ndarray  # k, int
    time: jnp.ndarray  # t_k = k dt, s
    error: jnp.ndarray  # (3,) position error p - p_d at t_k, m
    inputs: jnp.ndarray  # (4,) U_1..U_4 applied over the step (after the rotor chain, if on)
    rotor_speed_squared: jnp.ndarray  # max_i Omega_i^2 of the applied inputs (eq. 2, true vehicle), rad^2/s^2
    tilt_cosine: jnp.ndarray  # cos(phi) cos(theta) at t_k
    commanded_speed_squared: jnp.ndarray  # (4,) Omega_i^2 the command asks for (eq. 2 inverted with the model)
    hover_speed_squared: jnp.ndarray  # Omega_h^2 = m g / (4 k_t) of the model, rad^2/s^2


class Accumulator(NamedTuple):
    """init(sample0, windows, dt) -> acc; update(acc, sample, windows, dt) -> acc; finalize(acc, windows, dt) -> dict."""

    init: Callable
    update: Callable
    finalize: Callable


def _in_window(sample: Sample, window, dt):
    start = jnp.round(window[0] / dt)
    end = jnp.round(window[1] / dt)
    return (sample.index >= start) & (sample.index < end)


def _per_axis(prefix, values):
    return {f"{prefix}_{a}": values[i] for i, a in enumerate(POSITION_AXES)}


def mean_square_error() -> Accumulator:
    """Eq. (46) on x, y, z over the MSE window."""

    def init(s, w, dt):
        return jnp.zeros(3, s.error.dtype), jnp.zeros((), s.error.dtype)

    def update(acc, s, w, dt):
        inside = _in_window(s, w.mse, dt)
        return acc[0] + jnp.where(inside, s.error**2, 0.0), acc[1] + inside

    def finalize(acc, w, dt):
        return _per_axis("mse", acc[0] / jnp.maximum(acc[1], 1.0))

    return Accumulator(init, update, finalize)


def max_abs_error() -> Accumulator:
    def init(s, w, dt):
        return jnp.zeros(3, s.error.dtype)

    def update(acc, s, w, dt):
        return jnp.maximum(acc, jnp.where(_in_window(s, w.max_error, dt), jnp.abs(s.error), 0.0))

    def finalize(acc, w, dt):
        return _per_axis("max_error", acc)

    return Accumulator(init, update, finalize)


class _StepAcc(NamedTuple):
    initial_error: jnp.ndarray
    peak_overshoot: jnp.ndarray
    time_10: jnp.ndarray
    time_90: jnp.ndarray
    reached_10: jnp.ndarray
    reached_90: jnp.ndarray
    last_outside: jnp.ndarray


def step_response(axis: int = 0) -> Accumulator:
    """Overshoot, 10-90 % rise time and 2 % settling time of one position axis (see module doc)."""

    def init(s, w, dt):
        e0 = s.error[axis]
        zero = jnp.zeros((), e0.dtype)
        end = jnp.asarray(w.step[1], e0.dtype)
        no = jnp.zeros((), bool)
        return _StepAcc(e0, zero, end, end, no, no, zero)

    def update(acc, s, w, dt):
        inside = _in_window(s, w.step, dt)
        e0 = acc.initial_error
        scale = jnp.where(jnp.abs(e0) > 0, e0, 1.0)
        progress = 1.0 - s.error[axis] / scale  # 0 at the start, 1 on target
        hit_10 = inside & ~acc.reached_10 & (progress >= 0.1)
        hit_90 = inside & ~acc.reached_90 & (progress >= 0.9)
        outside = inside & (jnp.abs(s.error[axis]) > 0.02 * jnp.abs(e0))
        return _StepAcc(
            e0,
            jnp.maximum(acc.peak_overshoot, jnp.where(inside, progress - 1.0, 0.0)),
            jnp.where(hit_10, s.time, acc.time_10),
            jnp.where(hit_90, s.time, acc.time_90),
            acc.reached_10 | hit_10,
            acc.reached_90 | hit_90,
            jnp.where(outside, s.time, acc.last_outside),
        )

    def finalize(acc, w, dt):
        return {
            "overshoot": 100.0 * acc.peak_overshoot,
            "rise_time": acc.time_90 - acc.time_10,
            "settling_time": acc.last_outside,
        }

    return Accumulator(init, update, finalize)


def steady_state_error() -> Accumulator:
    def init(s, w, dt):
        return jnp.zeros(3, s.error.dtype), jnp.zeros((), s.error.dtype)

    def update(acc, s, w, dt):
        inside = _in_window(s, w.steady_state, dt)
        return acc[0] + jnp.where(inside, jnp.abs(s.error), 0.0), acc[1] + inside

    def finalize(acc, w, dt):
        return _per_axis("steady_error", acc[0] / jnp.maximum(acc[1], 1.0))

    return Accumulator(init, update, finalize)


def peaks() -> Accumulator:
    """Peak |U_j|, peak rotor speed and peak tilt over the whole run."""

    def init(s, w, dt):
        dtype = s.error.dtype
        return jnp.zeros(4, dtype), jnp.zeros((), dtype), jnp.ones((), dtype)

    def update(acc, s, w, dt):
        return (
            jnp.maximum(acc[0], jnp.abs(s.inputs)),
            jnp.maximum(acc[1], s.rotor_speed_squared),
            jnp.minimum(acc[2], s.tilt_cosine),
        )

    def finalize(acc, w, dt):
        out = {f"peak_U{j + 1}": acc[0][j] for j in range(4)}
        out["peak_rotor_speed"] = jnp.sqrt(jnp.maximum(acc[1], 0.0))
        out["peak_tilt"] = jnp.degrees(jnp.arccos(jnp.clip(acc[2], -1.0, 1.0)))
        return out

    return Accumulator(init, update, finalize)


def chain(*accumulators: Accumulator) -> Accumulator:
    """Run several accumulators side by side; their finalized dicts are merged."""

    def init(s, w, dt):
        return tuple(a.init(s, w, dt) for a in accumulators)

    def update(acc, s, w, dt):
        return tuple(a.update(c, s, w, dt) for a, c in zip(accumulators, acc))

    def finalize(acc, w, dt):
        out = {}
        for a, c in zip(accumulators, acc):
            out.update(a.finalize(c, w, dt))
        return out

    return Accumulator(init, update, finalize)


def default_metrics(step_axis: int = 0) -> Accumulator:
    """Every metric listed in the module docstring."""
    return chain(mean_square_error(), max_abs_error(), step_response(step_axis), steady_state_error(), peaks())


@dataclasses.dataclass(frozen=True)
class ReportMetrics:
    """The metrics of the module docstring, ``METRIC_NAMES``: what simulate, sweeps and studies report."""

    def accumulator(self, step_axis: int) -> Accumulator:
        return default_metrics(step_axis)


METRIC_NAMES = (
    *(f"mse_{a}" for a in POSITION_AXES),
    *(f"max_error_{a}" for a in POSITION_AXES),
    "overshoot",
    "rise_time",
    "settling_time",
    *(f"steady_error_{a}" for a in POSITION_AXES),
    "peak_U1",
    "peak_U2",
    "peak_U3",
    "peak_U4",
    "peak_rotor_speed",
    "peak_tilt",
    "diverged",
    "divergence_time",
)
"""Every per-rollout output of ``simulate``, in table order."""
