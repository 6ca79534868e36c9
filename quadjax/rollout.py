"""One rollout, written once and unbatched: its options, carry, step, noise refresh and the time scan.

A rollout integrates ``closed_loop.closed_loop_derivative`` with a fixed-step integrator over
``n_steps`` steps, accumulating a set of metrics (``SimulationOptions.metrics``) in the carry and,
when asked, saving the state every ``save_every`` steps. ``quadjax.simulate`` lays many rollouts
side by side (vmap over the pieces below, one shared step counter) and is the public entry point;
every job (simulate, sweeps, Monte Carlo, the tuning loss) runs through it.

Step k (t_k = k dt, k = 0..n_steps-1):
  1. ``step_inputs``: the disturbance D held over the step (eq. 39-45, its noise from the carry) and
     what the effects hold over it (sensor offset, wind noise, rotor efficiencies);
  2. the integrator advances the closed loop; its first stage gives the inputs at t_k;
  3. ``finish_step``: the metrics see the state at t_k with those inputs (``metrics.Sample``); a
     rollout whose new state is non-finite, whose commands are non-finite, that tilts past
     90 degrees, or whose position error exceeds ``SimulationOptions.divergence_position_error``
     (a fly-away) is frozen at its last valid state and flagged ``diverged``, its metrics frozen too.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from quadjax import effects as fx
from quadjax.closed_loop import ClosedLoopState, LoopOutput, Scenario, closed_loop_derivative, initial_state
from quadjax.control import ControllerOptions, Gains
from quadjax.disturbances import disturbance_with_noise, white_noise
from quadjax.dynamics import rotor_speeds_squared, tilt_cosine
from quadjax.integrate import INTEGRATORS
from quadjax.metrics import MetricWindows, ReportMetrics, Sample
from quadjax.params import Vehicle
from quadjax.references import reference_at
from quadjax.tree import components, register_options

DIVERGENCE_POSITION_ERROR = 10.0
"""m: the default fly-away bound. Ten times the 1 m hover step and twice the ellipse's 5 m
amplitude (eq. 47): no rollout that still flies its reference comes near it, while one that
drifts away (2 km at 76 deg of tilt was seen, finite and upright) no longer enters a mean."""

@register_options("controller", "divergence_position_error")
@dataclasses.dataclass(frozen=True)
class SimulationOptions:
    """Settings of a rollout (hashable). A change recompiles, except of the numbers that the
    program only computes with, ``divergence_position_error`` and ``controller.tilt_limit``: the
    options are a pytree with those as leaves (``tree.register_options``), and the jitted entry
    points (``quadjax.simulate``, the engine, the tuning report) take them as a traced argument
    (the tuning ``Problem`` closes over its options: there they are constants of its programs).

    n_steps: number of integration steps (horizon = n_steps * dt).
    save_every: store the state every this many steps for plots; 0 stores nothing.
    step_axis: position axis (0 = x, 1 = y, 2 = z) of the step-response metrics.
    integrator: ``"rk4"`` (default) or ``"euler"``.
    controller: the controller's static options.
    effects: which plant-side effects beyond the paper's model are compiled in
        (``quadjax.effects``; the rotor chain, with the vehicle's rotor limits, among them); all
        off by default.
    metrics: the metric set accumulated in the carry: ``metrics.ReportMetrics()`` (default) or
        any hashable object with ``accumulator(step_axis) -> metrics.Accumulator`` (the tuning
        loss's ``tuning.loss.LossTerms``).
    reverse_mode: prepare the scan for reverse-mode differentiation: each step zeroes non-finite
        cotangents (what a frozen, discarded step contributes; see ``finite_cotangent``).
    segment: with ``reverse_mode``, steps per ``jax.checkpoint``-ed segment of the scan (memory
        ~ n_steps / segment + segment states instead of n_steps); 0: one plain scan.
    divergence_position_error: m, a rollout whose position error |p - p_d| (x, y, z) exceeds this
        counts as diverged (a fly-away: finite, upright, but gone); ``[limits]
        divergence_position_error`` in every config kind.
    """

    n_steps: int = 40_000
    save_every: int = 0
    step_axis: int = 0
    integrator: str = "rk4"
    controller: ControllerOptions = ControllerOptions()
    effects: fx.EffectOptions = fx.EffectOptions()
    metrics: object = ReportMetrics()
    reverse_mode: bool = False
    segment: int = 0
    divergence_position_error: float = DIVERGENCE_POSITION_ERROR

    def __post_init__(self):
        if not (isinstance(self.n_steps, int) and self.n_steps > 0):
            raise ValueError(f"n_steps must be a positive integer, got {self.n_steps!r}")
        if not (isinstance(self.save_every, int) and self.save_every >= 0):
            raise ValueError(f"save_every must be a non-negative integer, got {self.save_every!r}")
        if self.save_every and self.n_steps % self.save_every:
            raise ValueError(f"save_every ({self.save_every}) must divide n_steps ({self.n_steps})")
        if self.step_axis not in (0, 1, 2):
            raise ValueError(f"step_axis must be 0, 1 or 2, got {self.step_axis!r}")
        if self.integrator not in INTEGRATORS:
            raise ValueError(f"integrator must be one of {tuple(INTEGRATORS)}, got {self.integrator!r}")
        if not (isinstance(self.segment, int) and self.segment >= 0):
            raise ValueError(f"segment must be a non-negative integer, got {self.segment!r}")
        bound = self.divergence_position_error
        if isinstance(bound, bool) or not isinstance(bound, (int, float)) or not (math.isfinite(bound) and bound > 0):
            raise ValueError(f"divergence_position_error must be a finite number > 0 (m), got {bound!r}")
        if self.segment and (self.n_steps % self.segment or self.save_every or not self.reverse_mode):
            raise ValueError(f"segment ({self.segment}) needs reverse_mode, must divide n_steps ({self.n_steps}) "
                             "and cannot be combined with save_every")


class Timing(NamedTuple):
    """Traced time settings: the step and the metric windows."""

    dt: jnp.ndarray  # s
    windows: MetricWindows


def make_timing(dt=1e-3, mse=(20.0, 30.0), max_error=None, step=None, steady_state=None, horizon=None) -> Timing:
    """Timing with the paper's defaults; windows default to the whole horizon, or its last 5 s for the steady state."""
    end = horizon if horizon is not None else 1e9
    as_window = lambda w: jnp.asarray(w, dtype=float)
    return Timing(
        jnp.asarray(dt, dtype=float),
        MetricWindows(
            mse=as_window(mse),
            max_error=as_window(max_error if max_error is not None else (0.0, end)),
            step=as_window(step if step is not None else (0.0, end)),
            steady_state=as_window(steady_state if steady_state is not None else (max(end - 5.0, 0.0), end)),
        ),
    )


class TrajectorySample(NamedTuple):
    """A stored point of the trajectory (every ``save_every`` steps)."""

    time: jnp.ndarray  # s
    position: jnp.ndarray  # (6,)
    velocity: jnp.ndarray  # (6,)
    reference: jnp.ndarray  # (4,) x_d, y_d, z_d, psi_d
    desired_attitude: jnp.ndarray  # (2,) phi_d, theta_d before the filter
    disturbance_estimate: jnp.ndarray  # (6,) D_hat
    disturbance: jnp.ndarray  # (6,) true D
    inputs: jnp.ndarray  # (4,) U_1..U_4 applied to the plant


class Params(NamedTuple):
    """Everything per rollout that stays constant over the rollout."""

    gains: Gains
    scenario: Scenario
    key: jax.Array
    vehicle: Vehicle  # the simulated vehicle (with its rotor limits)
    model: Vehicle  # the controller's model of it
    windows: MetricWindows  # the metric windows, s
    effects: fx.Effects | None = None  # with effects compiled in


class Carry(NamedTuple):
    """What one rollout carries from step to step (the step counter is the scan's own).

    ``noise`` is the sample-and-hold w(t) of the current step (redrawn only when it can change);
    ``effects_noise`` the effects' held (wind (3,), sensor (12,)) noise; ``sensor_stream`` the
    generator the sensor noise is drawn from (``effects.sensor_stream``, (4,) uint32; None
    without sensors); ``measurements`` the sensors' delay line of past true states
    (``effects.init_buffer``; None without a delay); ``wind_filter`` the wind's five filter
    states at the step's start (``effects.init_wind``, solved exactly from step to step; None
    without wind).
    """

    state: ClosedLoopState
    metrics: tuple
    diverged: jnp.ndarray
    divergence_time: jnp.ndarray
    noise: jnp.ndarray
    effects_noise: tuple = (None, None)
    measurements: jnp.ndarray | None = None
    sensor_stream: jnp.ndarray | None = None
    wind_filter: jnp.ndarray | None = None


def accumulator(options: SimulationOptions):
    return options.metrics.accumulator(options.step_axis)


def _all_finite(tree) -> jnp.ndarray:
    """True when every leaf is finite. Per leaf, NaN and inf propagate through the sum of its
    entries, written as scalar additions (``tree.components``): a ``jnp.sum`` of a rollout's (6,)
    vector, under ``vmap`` a (N, 6) reduction, is handed by XLA:CPU to YNNPACK, a library call
    per leaf and step (the nominal step 0.97 x its time without them, benchmarks/README.md,
    session 25)."""
    return functools.reduce(
        jnp.logical_and,
        [jnp.isfinite(sum(components(jnp.ravel(x))) if jnp.ndim(x) else x) for x in jax.tree_util.tree_leaves(tree)],
    )


def init(p: Params, dt, options: SimulationOptions) -> Carry:
    """The carry at t = 0: initial state, metrics initialised on the sample at t = 0."""
    dtype = jnp.result_type(dt)
    e = options.effects
    state0 = initial_state(p.model, p.gains, options.controller, p.scenario, p.effects, e, p.vehicle)
    error0 = state0.plant.position[:3] - reference_at(p.scenario.reference, jnp.zeros((), dtype)).position[:3]
    sample0 = Sample(
        index=jnp.zeros((), jnp.int32),
        time=jnp.zeros((), dtype),
        error=error0,
        inputs=jnp.zeros(4, dtype),
        rotor_speed_squared=jnp.zeros((), dtype),
        tilt_cosine=tilt_cosine(state0.plant.position[3:]),
        commanded_speed_squared=jnp.zeros(4, dtype),
        hover_speed_squared=jnp.zeros((), dtype),
    )
    metrics = accumulator(options).init(sample0, p.windows, dt)
    held = (jnp.zeros(3, dtype) if e.wind else None, jnp.zeros(12, dtype) if e.sensors else None)
    buffer = fx.init_buffer(e, state0.plant)
    stream = fx.sensor_stream(p.key) if e.sensors else None
    return Carry(state0, metrics, jnp.zeros((), bool), jnp.zeros((), dtype), jnp.zeros(6, dtype), held, buffer, stream,
                 fx.init_wind(p.effects, e, p.key, dtype))


def draw_noise(p: Params, step, dt) -> jnp.ndarray:
    """w(t) of eq. (44) over step k, (6,) (the sample of the hold interval holding step k)."""
    return white_noise(p.key, step, dt, p.scenario.disturbance.noise_hold)


def draw_wind_noise(p: Params, step, dt, options: SimulationOptions) -> jnp.ndarray:
    """The wind's noise (3,) of step k."""
    return fx.wind_noise(fx.effects_key(p.key), step, dt, options.effects.wind_hold)


def step_inputs(carry: Carry, step, p: Params, dt, options: SimulationOptions):
    """(D (6,) held over step k, what the effects hold over it or None, the carry with the
    sensors' delay line of this step and the wind's filter states at its end)."""
    disturbance = disturbance_with_noise(p.scenario.disturbance, step * dt, carry.noise)
    if not options.effects.active:
        return disturbance, None, carry
    held, buffer, wind_filter = fx.prepare_step(p.effects, options.effects, carry.effects_noise, carry.state.plant,
                                                carry.measurements, carry.wind_filter, p.vehicle, step, dt)
    return disturbance, held, carry._replace(measurements=buffer, wind_filter=wind_filter)


def vector_field(p: Params, options: SimulationOptions, disturbance, held):
    """The closed-loop vector field of one rollout over one step: f(t, y) -> (dy/dt, LoopOutput)."""

    def field(t, y):
        return closed_loop_derivative(p.vehicle, p.model, p.gains, options.controller, p.scenario.reference, t, y,
                                      disturbance, p.effects, options.effects, held)

    return field


def finish_step(carry: Carry, step, p: Params, dt, options: SimulationOptions, proposed: ClosedLoopState,
                out: LoopOutput, disturbance):
    """The carry after step k, once the integrator has ``proposed`` the new state, and the
    trajectory sample of the step's start. ``out`` is the closed loop's output at t_k."""
    t = step * dt
    plant = carry.state.plant
    commanded = out.control.inputs
    sample = Sample(
        index=step,
        time=t,
        error=plant.position[:3] - out.reference.position[:3],
        inputs=out.applied,
        rotor_speed_squared=jnp.max(rotor_speeds_squared(p.vehicle, out.applied)),
        tilt_cosine=tilt_cosine(plant.position[3:]),
        commanded_speed_squared=rotor_speeds_squared(p.model, commanded),
        hover_speed_squared=p.model.mass * p.model.gravity / (4.0 * p.model.thrust_coefficient),
    )
    updated = accumulator(options).update(carry.metrics, sample, p.windows, dt)
    # The new position against the step's reference at t_k: a reference moves << the bound in dt.
    bound = jnp.asarray(options.divergence_position_error, plant.position.dtype)
    away = jnp.sum((proposed.plant.position[:3] - out.reference.position[:3]) ** 2) > bound**2
    bad = ~_all_finite((proposed, commanded, out.applied)) | (tilt_cosine(proposed.plant.position[3:]) <= 0.0) | away
    diverged = carry.diverged | bad
    keep = lambda old, new: jnp.where(diverged, old, new)
    saved = TrajectorySample(
        time=t,
        position=plant.position,
        velocity=plant.velocity,
        reference=out.reference.position,
        desired_attitude=out.control.desired_attitude,
        disturbance_estimate=carry.state.controller.disturbance_estimate,
        disturbance=disturbance,
        inputs=out.applied,
    )
    new = carry._replace(
        state=jax.tree_util.tree_map(keep, carry.state, proposed),
        metrics=jax.tree_util.tree_map(keep, carry.metrics, updated),
        diverged=diverged,
        # On ``diverged``, not ``bad`` (the same value here): the keep selects above already need
        # ``diverged`` stored, while a second reader of ``bad`` made XLA recompute the whole test
        # (the new state, its finiteness, tilt and distance) in a loop of its own, about 3 % of the
        # nominal step (benchmarks/README.md, session 27).
        divergence_time=jnp.where(diverged & ~carry.diverged, t + dt, carry.divergence_time),
    )
    return new, saved


def finalize(carry: Carry, p: Params, dt, options: SimulationOptions) -> dict:
    """The rollout's outputs: its metrics, ``diverged`` and ``divergence_time`` (s, 0 if none)."""
    metrics = accumulator(options).finalize(carry.metrics, p.windows, dt)
    metrics["diverged"] = carry.diverged
    metrics["divergence_time"] = carry.divergence_time
    return metrics


@jax.custom_vjp
def finite_cotangent(tree):
    """Identity whose reverse-mode derivative zeroes non-finite cotangents.

    A diverged rollout keeps its last valid state through ``jnp.where``. Forward mode selects the
    tangent of the kept branch, so NaN tangents of the discarded step never reach a gradient;
    reverse mode would multiply a zero cotangent by the discarded step's non-finite partials
    (0 * inf = NaN). Passing the step's inputs through this identity replaces those by zero,
    which is what the masked branch contributes.
    """
    return tree


def _finite_cotangent_fwd(tree):
    return tree, None


def _finite_cotangent_bwd(_, cotangent):
    # Integer and key leaves have float0 cotangents, which carry nothing.
    finite = lambda c: jnp.where(jnp.isfinite(c), c, 0.0) if jnp.issubdtype(c.dtype, jnp.inexact) else c
    return (jax.tree_util.tree_map(finite, cotangent),)


finite_cotangent.defvjp(_finite_cotangent_fwd, _finite_cotangent_bwd)


def scan(step_fn, carry0, options: SimulationOptions):
    """The one time-stepping loop: ``step_fn(carry, k) -> (carry, saved)`` over k = 0..n_steps-1.

    Returns (final carry, saved samples of k = 0, save_every, 2 save_every, ... stacked on a
    leading time axis, or None when ``save_every`` is 0). With ``segment`` the loop is a scan of
    ``jax.checkpoint``-ed segments: reverse mode keeps only the carry at segment boundaries and
    recomputes each segment's steps on the way back.
    """
    n = options.n_steps
    if options.save_every:
        def block(carry, first):
            carry, saved = jax.lax.scan(step_fn, carry, first + jnp.arange(options.save_every, dtype=jnp.int32))
            return carry, jax.tree_util.tree_map(lambda x: x[0], saved)

        return jax.lax.scan(block, carry0, jnp.arange(0, n, options.save_every, dtype=jnp.int32))
    no_output = lambda c, k: (step_fn(c, k)[0], None)
    if options.segment:
        @jax.checkpoint
        def segment(carry, first):
            return jax.lax.scan(no_output, carry, first + jnp.arange(options.segment, dtype=jnp.int32))[0], None

        final, _ = jax.lax.scan(segment, carry0, jnp.arange(0, n, options.segment, dtype=jnp.int32))
        return final, None
    final, _ = jax.lax.scan(no_output, carry0, jnp.arange(n, dtype=jnp.int32))
    return final, None
