"""Plant-side models beyond the paper's: wind, the rotor chain with its limits and faults, sensors.

Two objects, like the rest of the simulator (STYLE.md): a static ``EffectOptions`` that says which
effects are compiled in (all off by default, so the nominal program is unchanged), and a traced
per-rollout ``Effects`` pytree with their parameters (a Monte Carlo batch holds one per trial).
``closed_loop.closed_loop_derivative`` is the one vector field; with an effect compiled in it uses
the models of this module:

    wind      v_air = v_mean + R(heading) sigma * H(s) w      Dryden filters, ``quadjax.wind``
              a_wind = c_drag (v_air - v) / m                 a force F = c_drag (v_air - v) on x, y, z
              the filters are solved exactly over each step (``wind.propagate``: linear, with
              the noise held), at its start, midpoint and end; over the step the drag sees the
              quadratic in t through these three values of v_air (``WindOverStep``), which at the
              RK4 nodes is v_air itself, so RK4 integrates the plant against the exact gust
    sensors   the controller sees x(t) + [x_(k-d) + n_k - x_k] over step k: the true state delayed
              by d steps (a delay line in the scan carry) plus noise n_k, the offset held over the
              step; with d = 0 and n = 0 the offset is exactly zero, so it sees the true state bit
              for bit, and at every step start it sees exactly the delayed, noisy sample
    rotors    U_cmd -> Omega^2 = eq. (2) inverted with the controller's model (the mixer)
              -> clip to the vehicle's [Omega_min^2, Omega_max^2] (``Vehicle.rotor_speed_min/max``)
              -> first-order motor lag on Omega
              -> rotor i gives eta_i k_t Omega_i^2 (eta_i = 1 - loss after the fault time)
              -> U_applied = eq. (2) with the true vehicle's k_t, k_d

The rotor chain is applied as a correction, U_applied = U_cmd + [eq2(vehicle, eta Omega_act^2) -
eq2(model, Omega_cmd^2)]: equal in exact arithmetic, and exactly U_cmd when the vehicle is the
model, no limit is hit, there is no lag and eta = 1 (so 0 % efficiency loss changes nothing, to
the bit). Without the rotor chain, the plant takes U directly and k_t, k_d and the rotor limits
do not enter it. Rotor limits are a property of the simulated vehicle and act only here.

Wind noise and sensor noise are sample-and-hold white noise, redrawn only when a hold interval
starts. The wind's is drawn from the rollout's key (``fold_in`` of the hold interval's index,
like the disturbance noise); the sensors', 12 normals at every step by default, come from a
stream seeded by the key (``quadjax.noise``: xoshiro128** in the carry, a fraction of the cost).
Both are pure functions of (key, step): reproducible, and independent of the batch.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from quadjax import wind
from quadjax._trig import stored
from quadjax.dynamics import PlantState, inputs_from_rotor_speeds_squared, rotor_speeds_squared
from quadjax import noise

_STREAM = 0x0E44EC75  # separates the effects' noise streams from the disturbance noise of the same key


@dataclasses.dataclass(frozen=True)
class EffectOptions:
    """Which effects are compiled in (static: a change recompiles). All off: the paper's model.

    wind: Dryden turbulence and mean wind acting through drag (adds five filter states to the
        carry, propagated exactly from step to step).
    rotors: the rotor-level chain of eq. (2): mixer, the vehicle's speed limits, per-rotor
        efficiency, true k_t, k_d.
    motor_lag: first-order motor lag (adds four rotor-speed states; implies ``rotors``).
    sensors: sensor noise and measurement delay on what the controller sees.
    max_delay: the largest measurement delay any rollout may use, steps (the delay line holds
        max_delay states); the delay itself is traced per rollout.
    wind_hold: steps over which one white-noise sample drives the Dryden filters (variance
        1 / (wind_hold dt)); their time constants are seconds, so 10 ms is fine and a tenth the cost.
    sensor_hold: steps over which one sensor-noise sample is held (1: a new sample every step).
    """

    wind: bool = False
    rotors: bool = False
    motor_lag: bool = False
    sensors: bool = False
    max_delay: int = 0
    wind_hold: int = 10
    sensor_hold: int = 1

    def __post_init__(self):
        for name in ("wind", "rotors", "motor_lag", "sensors"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be True or False, got {getattr(self, name)!r}")
        if not (isinstance(self.max_delay, int) and self.max_delay >= 0):
            raise ValueError(f"max_delay must be a non-negative integer, got {self.max_delay!r}")
        if self.max_delay and not self.sensors:
            raise ValueError("max_delay > 0 needs sensors=True")
        for name in ("wind_hold", "sensor_hold"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 1):
                raise ValueError(f"{name} must be an integer >= 1, got {getattr(self, name)!r}")

    @property
    def active(self) -> bool:
        return self.wind or self.rotors or self.motor_lag or self.sensors

    @property
    def rotor_chain(self) -> bool:
        return self.rotors or self.motor_lag


class Effects(NamedTuple):
    """Per-rollout parameters of the effects (a batch: the same pytree with a leading axis)."""

    wind_mean: jnp.ndarray  # (3,) mean wind in world axes (x, y, z down), m/s
    wind_sigma: jnp.ndarray  # (3,) Dryden intensities sigma_u, sigma_v, sigma_w, m/s
    wind_time: jnp.ndarray  # (3,) filter time constants T = L / V, s
    wind_heading: jnp.ndarray  # () direction the mean wind blows toward, rad from +x toward +y
    drag: jnp.ndarray  # () linear drag coefficient c_drag, N s/m
    motor_time_constant: jnp.ndarray  # () tau of the motor lag, s (0: no lag)
    rotor_efficiency: jnp.ndarray  # (4,) eta_i after the fault, 1 = healthy
    fault_time: jnp.ndarray  # () time the efficiencies take effect, s
    sensor_std: jnp.ndarray  # (12,) noise std on (x, y, z, phi, theta, psi) and their rates, SI
    delay: jnp.ndarray  # () int32, measurement delay in steps (<= EffectOptions.max_delay)


def no_effects() -> Effects:
    """Neutral parameters: with these, every effect leaves the rollout exactly nominal."""
    f = jnp.result_type(float)
    zero = jnp.zeros((), f)
    return Effects(
        wind_mean=jnp.zeros(3, f), wind_sigma=jnp.zeros(3, f), wind_time=jnp.ones(3, f), wind_heading=zero, drag=zero,
        motor_time_constant=zero, rotor_efficiency=jnp.ones(4, f), fault_time=zero, sensor_std=jnp.zeros(12, f),
        delay=jnp.zeros((), jnp.int32),
    )


class EffectState(NamedTuple):
    """The effects' part of the integrated state (None where an effect is not compiled in).

    The wind's filter states are not integrated: they are solved exactly and cross steps in the
    carry (``rollout.Carry.wind_filter``)."""

    rotor_speed: jnp.ndarray | None  # (4,) Omega_1..Omega_4, rad/s


class WindOverStep(NamedTuple):
    """The wind's drag acceleration c_drag v_air(t) / m over step k, as the quadratic
    p0 + s p1 + s^2 p2 in s = (t - t_k) / dt through its exact values at s = 0, 1/2 and 1."""

    start: jnp.ndarray  # () t_k, s
    per_second: jnp.ndarray  # () 1 / dt, 1/s
    coefficients: jnp.ndarray  # (3, 3) rows p0, p1, p2 over (x, y, z), m/s^2
    gain: jnp.ndarray  # () c_drag / m, 1/s


class Held(NamedTuple):
    """What the effects hold constant over one integration step."""

    wind: WindOverStep | None  # the drag of the air over the step
    offset: jnp.ndarray | None  # (12,) measured minus true plant state at the step start
    efficiency: jnp.ndarray | None  # (4,) rotor efficiencies in force over the step


def wind_noise(key: jax.Array, step, dt, hold: int) -> jnp.ndarray:
    """Unit-intensity white noise for the Dryden filters over step k, (3,): a standard normal
    sample per hold interval of ``hold`` steps, scaled by 1 / sqrt(hold dt) (``key``: ``effects_key``).

    ``jax.random.normal`` itself, not ``quadjax._random.normal`` (the same normals, cheaper to
    compile): XLA folds that normal's factor sqrt(2) into this scale, which it cannot do with the
    normal drawn value by value, so there a third of the samples differ in their last bit, and the
    study's step measured 1.01-1.03 x its time (benchmarks/README.md, session 29)."""
    sample = jax.random.normal(jax.random.fold_in(jax.random.fold_in(key, 0), step // hold), (3,), dtype=jnp.result_type(dt))
    return sample / jnp.sqrt(hold * dt)


def sensor_stream(key: jax.Array) -> jnp.ndarray:
    """The sensors' noise stream of a rollout at step 0, (4,) uint32 (``key``: the rollout's key)."""
    return noise.seed(jax.random.fold_in(effects_key(key), 1))


def sensor_noise(stream: jnp.ndarray, dtype) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(the stream advanced, the next sample of standard normal sensor noise, (12,)).

    One sample per hold interval: the simulator draws when an interval starts and holds the
    sample over it (``EffectOptions.sensor_hold``)."""
    return noise.normals(stream, 12, dtype)


def effects_key(key: jax.Array) -> jax.Array:
    """The rollout's key for the effects' noise (independent of its disturbance noise)."""
    return jax.random.fold_in(key, _STREAM)


def _plant_vector(plant: PlantState) -> jnp.ndarray:
    return jnp.concatenate([plant.position, plant.velocity])


def init_buffer(options: EffectOptions, plant: PlantState):
    """The sensors' delay line: the last ``max_delay`` true states x_(k-1), ..., x_(k-K), one
    after the other in a (K * 12,) vector, every slot the initial state at k = 0 (so a delayed
    measurement holds the initial state until d steps have passed); None without a delay.

    Flat, so that the simulator holds each of its floats as one array over the batch
    (``simulate._split``), and shifted rather than written at a dynamic index: a step's write and
    read are copies and selects of whole (N,) arrays. A (K + 1, 12) ring buffer written at
    ``step % (K + 1)`` made the default study's effects step 4 % slower (benchmarks/README.md,
    session 16)."""
    if not (options.sensors and options.max_delay):
        return None
    return jnp.tile(_plant_vector(plant), options.max_delay)


def measure(buffer, true_state: jnp.ndarray, delay):
    """(the delay line after step k, x_(k-d)): x_k enters the line, x_(k-K) leaves it.

    buffer: ``init_buffer``'s line before step k, or None (no delay); true_state: x_k (12,);
    delay: d in [0, K]. Exact (selects, no arithmetic); x_0 while k < d.
    """
    if buffer is None:
        return None, true_state
    past = buffer.reshape(-1, 12)
    delayed = true_state
    for lag in range(1, past.shape[0] + 1):
        delayed = jnp.where(delay == lag, past[lag - 1], delayed)
    return jnp.concatenate([true_state, buffer[:-12]]), delayed


def prepare_step(effects: Effects, options: EffectOptions, samples, plant: PlantState, buffer, wind_filter, vehicle, step, dt):
    """Everything held over step k: (Held, new buffer, the wind's filter states at step k + 1).

    samples: (wind noise (3,) or None, sensor noise (12,) or None) of this step (``wind_noise``,
    ``sensor_noise``; the simulator holds them in its carry and redraws them when due);
    wind_filter: the five filter states at t_k (``init_wind``), or None without wind; vehicle:
    the simulated one (its mass).
    """
    wind_sample, sensor_sample = samples
    wind_step = None
    if options.wind:
        wind_step, wind_filter = wind_over_step(effects, wind_filter, wind_sample, vehicle, step, dt)
    offset = None
    if options.sensors:
        true_state = _plant_vector(plant)
        buffer, delayed = measure(buffer, true_state, effects.delay)
        offset = (delayed + effects.sensor_std * sensor_sample) - true_state
    efficiency = None
    if options.rotor_chain:
        efficiency = jnp.where(step * dt >= effects.fault_time, effects.rotor_efficiency, jnp.ones_like(effects.rotor_efficiency))
    return Held(wind_step, offset, efficiency), buffer, wind_filter


def air_velocity(effects: Effects, filter_state: jnp.ndarray) -> jnp.ndarray:
    """v_air, the mean wind plus the gust of the filter states, in world axes (x, y, z): (3,), m/s."""
    gust = effects.wind_sigma * wind.filter_output(filter_state, effects.wind_time)
    return effects.wind_mean + wind.gust_in_world(gust, effects.wind_heading)


def wind_over_step(effects: Effects, filter_state: jnp.ndarray, noise: jnp.ndarray, vehicle, step, dt):
    """(the drag over step k, ``WindOverStep``; the filter states at t_k + dt): the filters are
    ``wind.propagate``d exactly to the step's midpoint and end with the step's held noise."""
    half = wind.propagate(filter_state, noise, effects.wind_time, 0.5 * dt)
    end = wind.propagate(filter_state, noise, effects.wind_time, dt)
    gain = effects.drag / vehicle.mass
    a0, a_half, a1 = (gain * air_velocity(effects, x) for x in (filter_state, half, end))
    coefficients = jnp.stack([a0, 4.0 * a_half - 3.0 * a0 - a1, 2.0 * (a0 + a1) - 4.0 * a_half])
    return WindOverStep(step * dt, 1.0 / dt, coefficients, gain), end


def wind_acceleration(held: WindOverStep, t, velocity: jnp.ndarray) -> jnp.ndarray:
    """c_drag (v_air(t) - v) / m on (x, y, z) at time t in the step: (3,), m/s^2."""
    s = (t - held.start) * held.per_second
    p0, p1, p2 = held.coefficients
    return p0 + s * (p1 + s * p2) - held.gain * velocity[:3]


def commanded_rotor_speed(vehicle, model, inputs: jnp.ndarray):
    """(Omega_cmd^2 from the mixer, the same clipped to the vehicle's speed limits), each (4,)."""
    squared = rotor_speeds_squared(model, inputs)
    low, high = vehicle.rotor_speed_squared_bounds()
    return squared, jnp.clip(squared, low, high)


def measured_plant(plant: PlantState, held: Held) -> PlantState:
    """What the controller sees at an RK4 stage: the stage's state plus the step's held offset.

    Stored once per stage (``_trig.stored``, the same bits): left to XLA, each of the control
    law's fused loops recomputed the sums it reads, about 230 additions a stage where 12 are
    needed (benchmarks/README.md, session 18)."""
    if held.offset is None:
        return plant
    return PlantState(stored(plant.position + held.offset[:6]),
                      stored(plant.velocity + held.offset[6:]))


def rotor_outputs(effects: Effects, options: EffectOptions, vehicle, model, commanded: jnp.ndarray, speed, held: Held):
    """(U_applied (4,), d Omega / dt (4,) or None): the rotor chain of the module docstring."""
    # One materialised copy of the command: XLA may otherwise recompute it inside each consumer,
    # each time with its own multiply-add contractions, and the correction below would not cancel.
    commanded = jax.lax.optimization_barrier(commanded)
    squared, clipped = commanded_rotor_speed(vehicle, model, commanded)
    rate = None
    actual = clipped
    if options.motor_lag:
        tau = effects.motor_time_constant
        lagged = tau > 0
        target = jnp.sqrt(jnp.maximum(clipped, 0.0))
        rate = jnp.where(lagged, (target - speed) / jnp.where(lagged, tau, 1.0), jnp.zeros_like(speed))
        actual = jnp.where(lagged, speed**2, clipped)
    delivered = inputs_from_rotor_speeds_squared(vehicle, held.efficiency * actual)
    asked = inputs_from_rotor_speeds_squared(model, squared)
    # Both rounded before the difference: fused into k_t a - k_t b, a multiply-add would keep one
    # product unrounded and leave a last-bit residue where the two are equal.
    delivered, asked = jax.lax.optimization_barrier((delivered, asked))
    return commanded + (delivered - asked), rate


def init_state(effects: Effects, options: EffectOptions, vehicle, model, first_inputs: jnp.ndarray, dtype) -> EffectState:
    """Integrated effect states at t = 0: motors at the speeds of the first command (like the
    command filter, NOTES.md section 4: no start-up spike)."""
    rotor = None
    if options.motor_lag:
        rotor = jnp.sqrt(jnp.maximum(commanded_rotor_speed(vehicle, model, first_inputs)[1], 0.0)).astype(dtype)
    return EffectState(rotor)


def init_wind(effects: Effects, options: EffectOptions, key: jax.Array, dtype):
    """The wind's filter states at t = 0 (``key``: the rollout's key), drawn from their stationary
    distribution so that the gust is stationary from the start; None without wind."""
    return wind.stationary_state(jax.random.fold_in(key, _STREAM + 1), effects.wind_time, dtype) if options.wind else None
