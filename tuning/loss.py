"""The differentiable tuning loss: a metric set of ``quadjax.rollout`` and the objective built on it.

The loss runs the simulator's own rollouts (``quadjax.simulate.run``: the same closed loop, step,
batching layer and divergence rule as simulate, sweeps and studies), with ``LossTerms`` as
``SimulationOptions.metrics``: accumulators chosen for gradients instead of reporting. Per rollout

    J_r = sum_a w_a MSE_a                               eq. (46) on the axes a = x, y, z
        + w_max  sum_a w_a (mean_window |e_a|^p)^(1/p)  smooth surrogate of the max error
        + w_eff  mean_t sum_i ((Omega_i^2 - Omega_h^2) / Omega_h^2)^2 / 4      control effort
        + w_tilt mean_t relu(tilt - tilt_penalty)^2      tilt penalty (rad^2), actual attitude
        + w_act  mean_t sum_i h(relu(Omega_i^2 / Omega_max^2 - 1)) + h(relu((Omega_min^2 - Omega_i^2) / Omega_max^2))
                                                         actuator penalty on the *commanded* rotor speeds (eq. 2)
        + w_div  (1 - t_div / T) if the rollout diverged    divergence penalty

with h the Huber function (x^2 below 1, 2x - 1 above), where Omega_i^2 comes from inverting
eq. (2) for the inputs the controller asks for (before the rotor chain) and Omega_h^2 = m g /
(4 k_t) is the hover speed. Every term samples step k at its start (t_k, k = 0..n_steps-1), like
every metric of ``quadjax.metrics``, so the x MSE here is simulate's ``mse_x``. Over a batch of
seeds the per-rollout J_r are averaged, or, for risk-averse tuning, replaced by their CVaR: the
mean of the worst ``ceil(cvar_fraction * S)`` seeds. Scenarios are summed with their weights.

Divergence: a rollout whose state or command turns non-finite, that tilts past 90 degrees or
whose position error exceeds the fly-away bound (``[limits] divergence_position_error``) is frozen at its last valid state, its accumulators too (``quadjax.rollout``). The freezing uses
``jnp.where``; forward mode selects the tangent of the kept branch, and reverse mode runs with
``SimulationOptions.reverse_mode``, which zeroes the non-finite cotangents of discarded steps
(``quadjax.rollout.finite_cotangent``). The divergence penalty is piecewise constant in the gains
(no gradient); the tilt and actuator penalties are the smooth terms that keep the optimiser away.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from quadjax import simulate
from quadjax.closed_loop import Scenario
from quadjax.control import Gains
from quadjax.metrics import Accumulator, MetricWindows, _in_window
from quadjax.rollout import DIVERGENCE_POSITION_ERROR, SimulationOptions
from quadjax.tree import broadcast

GRADIENT_MODES = ("forward", "reverse")
TERM_NAMES = ("mse", "max_error", "effort", "tilt", "actuator", "divergence")


@dataclasses.dataclass(frozen=True)
class LossTerms:
    """Weights of the loss terms (static: a change recompiles). See the module docstring.

    axis_weights: w_a for x, y, z (m^-2 scale of the MSE and max-error terms).
    max_error_weight, max_error_power: w_max and p of the smooth max surrogate (p >= 2).
    effort_weight: w_eff. tilt_weight, tilt_penalty: w_tilt and the tilt (rad) above which it acts.
    actuator_weight: w_act; rotor_speed_bounds: (Omega_min, Omega_max) in rad/s that the actuator
        penalty and the saturated fraction measure the command against (None: no such terms).
    divergence_weight: w_div. cvar_fraction: in (0, 1]; 1 is the plain mean over seeds.
    """

    axis_weights: tuple = (1.0, 0.0, 0.0)
    max_error_weight: float = 0.0
    max_error_power: float = 8.0
    effort_weight: float = 0.0
    tilt_weight: float = 0.0
    tilt_penalty: float = math.pi / 2
    actuator_weight: float = 0.0
    rotor_speed_bounds: tuple | None = None
    divergence_weight: float = 1.0
    cvar_fraction: float = 1.0

    def __post_init__(self):
        if len(self.axis_weights) != 3 or any(w < 0 for w in self.axis_weights):
            raise ValueError(f"axis_weights must be three numbers >= 0, got {self.axis_weights!r}")
        if not self.max_error_power >= 2:
            raise ValueError(f"max_error_power must be >= 2, got {self.max_error_power!r}")
        if not 0 < self.cvar_fraction <= 1:
            raise ValueError(f"cvar_fraction must be in (0, 1], got {self.cvar_fraction!r}")
        if self.rotor_speed_bounds is not None and not 0 <= self.rotor_speed_bounds[0] < self.rotor_speed_bounds[1]:
            raise ValueError(f"rotor_speed_bounds must be (min, max) with 0 <= min < max, got {self.rotor_speed_bounds!r}")

    def accumulator(self, step_axis: int) -> Accumulator:
        """The accumulators of the loss's parts (``SimulationOptions.metrics`` protocol)."""
        return _loss_accumulator(self)


class LossWindows(NamedTuple):
    """Traced windows (start, end) in s of the MSE and max-error terms, each (2,)."""

    mse: jnp.ndarray
    max_error: jnp.ndarray


class _Acc(NamedTuple):
    squared_error: jnp.ndarray  # (3,) sum of e^2 over the MSE window
    mse_count: jnp.ndarray
    power_error: jnp.ndarray  # (3,) sum of |e|^p over the max-error window
    max_count: jnp.ndarray
    abs_max: jnp.ndarray  # (3,) max |e| over the max-error window (reported, not differentiated)
    effort: jnp.ndarray  # sums over steps
    tilt: jnp.ndarray
    actuator: jnp.ndarray
    saturated: jnp.ndarray  # steps with a commanded rotor speed outside the bounds
    peak_speed_squared: jnp.ndarray  # commanded, before the rotor chain
    min_tilt_cosine: jnp.ndarray
    steps: jnp.ndarray


def _huber(x):
    """x^2 up to 1, then 2x - 1: quadratic onset, linear growth (a command 1e5 times the limit
    must not overflow float32 or swamp the gradient)."""
    return jnp.where(x < 1.0, x**2, 2.0 * x - 1.0)


def _loss_accumulator(terms: LossTerms) -> Accumulator:
    p = terms.max_error_power
    cos_limit = math.cos(terms.tilt_penalty)

    def init(s, w, dt):
        zero = jnp.zeros((), s.error.dtype)
        three = jnp.zeros(3, s.error.dtype)
        return _Acc(three, zero, three, zero, three, zero, zero, zero, zero, zero, jnp.ones((), s.error.dtype), zero)

    def update(acc: _Acc, s, w, dt):
        squared = s.error**2
        in_mse = _in_window(s, w.mse, dt)
        in_max = _in_window(s, w.max_error, dt)
        speed_sq, hover_sq = s.commanded_speed_squared, s.hover_speed_squared
        cos_tilt = s.tilt_cosine
        # Tilt past the penalty threshold, rad; acos only where it is active (its slope is infinite at 0).
        over = cos_tilt < cos_limit
        tilt_excess = jnp.where(over, jnp.arccos(jnp.where(over, jnp.clip(cos_tilt, -1.0, 1.0), 0.0)) - terms.tilt_penalty, 0.0)
        actuator, outside = 0.0, False
        if terms.rotor_speed_bounds is not None:
            min_sq, max_sq = terms.rotor_speed_bounds[0] ** 2, terms.rotor_speed_bounds[1] ** 2
            actuator = jnp.sum(_huber(jax.nn.relu(speed_sq / max_sq - 1.0)) + _huber(jax.nn.relu((min_sq - speed_sq) / max_sq)))
            outside = jnp.any((speed_sq > max_sq) | (speed_sq < min_sq))
        return _Acc(
            squared_error=acc.squared_error + jnp.where(in_mse, squared, 0.0),
            mse_count=acc.mse_count + in_mse,
            power_error=acc.power_error + jnp.where(in_max, squared ** (p / 2), 0.0),
            max_count=acc.max_count + in_max,
            abs_max=jnp.maximum(acc.abs_max, jnp.where(in_max, jnp.abs(s.error), 0.0)),
            effort=acc.effort + 0.25 * jnp.sum(((speed_sq - hover_sq) / hover_sq) ** 2),
            tilt=acc.tilt + tilt_excess**2,
            actuator=acc.actuator + actuator,
            saturated=acc.saturated + outside,
            peak_speed_squared=jnp.maximum(acc.peak_speed_squared, jnp.max(speed_sq)),
            min_tilt_cosine=jnp.minimum(acc.min_tilt_cosine, cos_tilt),
            steps=acc.steps + 1.0,
        )

    def finalize(acc: _Acc, w, dt):
        steps = jnp.maximum(acc.steps, 1.0)
        return {
            "mse": acc.squared_error / jnp.maximum(acc.mse_count, 1.0),
            # (mean |e|^p)^(1/p); the tiny floor keeps the slope of x^(1/p) finite at zero error.
            "max_error": (acc.power_error / jnp.maximum(acc.max_count, 1.0) + 1e-30) ** (1.0 / p),
            "effort": acc.effort / steps,
            "tilt": acc.tilt / steps,
            "actuator": acc.actuator / steps,
            "peak_command_speed": jnp.sqrt(jnp.maximum(acc.peak_speed_squared, 0.0)),
            "saturated_fraction": acc.saturated / steps,
            "peak_tilt": jnp.degrees(jnp.arccos(jnp.clip(acc.min_tilt_cosine, -1.0, 1.0))),
            "max_abs_error": acc.abs_max,
        }

    return Accumulator(init, update, finalize)


def with_objective(per: dict, terms: LossTerms, horizon) -> dict:
    """The per-rollout outputs with the divergence penalty and the objective J_r added."""
    divergence = jnp.where(per["diverged"], 1.0 - per["divergence_time"] / horizon, 0.0)
    weights = jnp.asarray(terms.axis_weights, per["mse"].dtype)
    objective = (
        jnp.sum(weights * per["mse"], axis=-1)
        + terms.max_error_weight * jnp.sum(weights * per["max_error"], axis=-1)
        + terms.effort_weight * per["effort"]
        + terms.tilt_weight * per["tilt"]
        + terms.actuator_weight * per["actuator"]
        + terms.divergence_weight * divergence
    )
    return {**per, "divergence": divergence, "objective": objective}


def aggregate(objectives: jnp.ndarray, cvar_fraction: float) -> jnp.ndarray:
    """Mean over the last axis (seeds), or the CVaR: the mean of its worst ceil(fraction * S) values."""
    n = objectives.shape[-1]
    if cvar_fraction >= 1.0:
        return jnp.mean(objectives, axis=-1)
    worst = max(1, math.ceil(cvar_fraction * n))
    return jnp.mean(jax.lax.top_k(objectives, worst)[0], axis=-1)


def _metric_windows(windows: LossWindows) -> MetricWindows:
    # The loss reads the MSE and max-error windows only; the other two are never sampled.
    return MetricWindows(windows.mse, windows.max_error, windows.max_error, windows.max_error)


def flat_rollouts(gains: Gains, scenarios: Scenario, windows: LossWindows, seeds, vehicle, model, dt, options: SimulationOptions,
                  perturbation=None) -> dict:
    """N independent rollouts: gains, scenarios, windows and seeds all with the same leading axis N.

    ``perturbation``: a ``tuning.uncertainty.Perturbation`` per rollout (leading axis N) for a
    robust job, applied to the scenarios and the (rotor-limited) vehicle; ``options.effects`` must
    compile in what it needs (``loss_options(effects=...)``).

    ``options.metrics`` must be a ``LossTerms``. Returns the per-rollout dict (objective, mse (3,),
    max_error (3,) smooth, effort, tilt, actuator, divergence (the penalty terms before weighting),
    diverged, divergence_time (s), peak_command_speed (rad/s, before the rotor chain),
    saturated_fraction, peak_tilt (deg, actual), max_abs_error (3,) m over the max-error window);
    with ``save_every``, ``trajectory`` (a ``TrajectorySample`` with a leading time axis).
    """
    if not isinstance(options.metrics, LossTerms):
        raise ValueError(f"options.metrics must be a tuning.loss.LossTerms, got {options.metrics!r}")
    n = jnp.shape(seeds)[0]
    vehicles, effects = broadcast(vehicle, n), None
    if perturbation is not None:
        from tuning.uncertainty import apply

        scenarios, vehicles, effects = apply(perturbation, scenarios, vehicles)
    p = simulate.params(gains, scenarios, seeds, vehicles, broadcast(model, n), _metric_windows(windows), options, effects)
    per, trajectory = simulate.run(p, jnp.asarray(dt, jnp.result_type(float)), options)
    per = with_objective(per, options.metrics, options.n_steps * jnp.asarray(dt, jnp.result_type(float)))
    return {**per, "trajectory": trajectory} if trajectory is not None else per


def indexed_rollouts(gains: Gains, scenarios: Scenario, windows: LossWindows, scenario, seeds, vehicle, model, dt,
                     options: SimulationOptions, draws=None) -> dict:
    """N rollouts as one flat batch of ``flat_rollouts``: rollout i flies gains i (leading axis N) on
    scenario ``scenario[i]`` of ``scenarios`` (leading axis C, with windows of the same axis) with seed
    ``seeds[i]``; for a robust job (``draws``: ``tuning.uncertainty.Draws``) also the vehicle and
    inputs drawn for that scenario and seed."""
    # The reference stays per rollout (not ``simulate.Shared``): held once, the loss alone ran 0.93 x
    # but the forward-mode gradient 1.1-1.2 x as long (benchmarks/README.md, session 17).
    pick = lambda tree: jax.tree_util.tree_map(lambda x: x[scenario], tree)
    perturbation = None
    if draws is not None:
        from tuning.uncertainty import pick as pick_draws

        perturbation = pick_draws(draws, scenario, seeds)
    return flat_rollouts(gains, pick(scenarios), pick(windows), seeds, vehicle, model, dt, options, perturbation)


def many_rollouts(gains: Gains, scenarios: Scenario, windows: LossWindows, seeds, vehicle, model, dt, options: SimulationOptions,
                  draws=None) -> dict:
    """K gain sets (leading axis K), each on every scenario (leading axis C, with windows of the same
    axis) and on its own seeds (K, S): dict of (K, C, S).

    The K C S rollouts run as one flat batch (``indexed_rollouts``: ``simulate.run``'s batching,
    chunking and devices), not as a ``vmap`` of it over the candidates: that gave every array of
    the time loop a (K, C S) shape whose short minor axis XLA:CPU vectorises poorly, and ``run``,
    seeing C S rollouts, padded each candidate's to two per device (a CMA-ES round of 32 x 2
    rollouts ran 1.3-1.6 x slower; benchmarks/README.md, session 13).
    ``draws``: a robust job's ``tuning.uncertainty.Draws`` (seed s flies its drawn vehicle and inputs), or None.
    """
    seeds = jnp.asarray(seeds)
    K, S = seeds.shape
    C = jax.tree_util.tree_leaves(scenarios)[0].shape[0]
    grid = lambda x: jnp.reshape(jnp.broadcast_to(x, (K, C, S)), (K * C * S,))
    per_rollout = jax.tree_util.tree_map(lambda x: jnp.repeat(x, C * S, axis=0), gains)
    flat = indexed_rollouts(per_rollout, scenarios, windows, grid(jnp.arange(C)[None, :, None]), grid(seeds[:, None, :]),
                            vehicle, model, dt, options, draws)
    return jax.tree_util.tree_map(lambda x: jnp.reshape(x, (K, C, S) + x.shape[1:]), flat)


def many_losses(gains: Gains, scenarios: Scenario, windows: LossWindows, scenario_weights, seeds, vehicle, model, dt,
                options: SimulationOptions, draws=None):
    """The tuning loss of K gain sets (leading axis K) on their seeds (K, S): the sum over scenarios of
    weight x (mean or CVaR over the seeds of J_r). Returns losses (K,), per-rollout dict of (K, C, S)."""
    per = many_rollouts(gains, scenarios, windows, seeds, vehicle, model, dt, options, draws)
    per_scenario = aggregate(per["objective"], options.metrics.cvar_fraction)
    return jnp.sum(jnp.asarray(scenario_weights) * per_scenario, axis=-1), per


def batch_rollouts(gains: Gains, scenarios: Scenario, windows: LossWindows, seeds, vehicle, model, dt, options: SimulationOptions,
                   draws=None) -> dict:
    """One gain set on every scenario (leading axis C) and every seed (S,): dict of (C, S). ``many_rollouts`` with K = 1."""
    per = many_rollouts(broadcast(gains, 1), scenarios, windows, jnp.asarray(seeds)[None], vehicle, model, dt, options, draws)
    return jax.tree_util.tree_map(lambda x: x[0], per)


def batch_loss(gains: Gains, scenarios: Scenario, windows: LossWindows, scenario_weights, seeds, vehicle, model, dt, options: SimulationOptions,
               draws=None):
    """The tuning loss of one gain set on the seeds (S,): (loss, per-rollout dict of (C, S)). ``many_losses`` with K = 1."""
    loss, per = many_losses(broadcast(gains, 1), scenarios, windows, scenario_weights, jnp.asarray(seeds)[None], vehicle, model, dt,
                            options, draws)
    return loss[0], jax.tree_util.tree_map(lambda x: x[0], per)


def loss_options(n_steps: int, controller, terms: LossTerms, *, rotor_chain: bool, gradient: str = "forward",
                 segment: int = 0, save_every: int = 0, integrator: str = "rk4",
                 divergence_position_error: float = DIVERGENCE_POSITION_ERROR, effects=None) -> SimulationOptions:
    """``SimulationOptions`` of a tuning rollout: the loss's metric set, the rotor chain compiled in
    where the vehicle's rotor limits must act (on top of ``effects``, a robust job's
    ``EffectOptions``), reverse mode prepared when the gradient asks for it."""
    from quadjax.effects import EffectOptions

    if gradient not in GRADIENT_MODES:
        raise ValueError(f"gradient must be one of {GRADIENT_MODES}, got {gradient!r}")
    effects = EffectOptions() if effects is None else effects
    effects = dataclasses.replace(effects, rotors=effects.rotors or rotor_chain)
    return SimulationOptions(n_steps=n_steps, save_every=save_every, integrator=integrator, controller=controller,
                             effects=effects, metrics=terms,
                             reverse_mode=gradient == "reverse", segment=segment,
                             divergence_position_error=divergence_position_error)
