"""The closed loop as one augmented ODE: plant (eq. 4) + controller integrators + command filter,
with the plant-side effects of ``quadjax.effects`` as optional parts. The only vector field."""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from quadjax import effects as fx
from quadjax.control import ControllerOptions, ControllerState, ControlOutput, Gains, control, start_controller
from quadjax.disturbances import Disturbance
from quadjax.dynamics import PlantState, plant_derivative
from quadjax.params import Vehicle
from quadjax.references import Reference, ReferenceSample, reference_at

NO_EFFECTS = fx.EffectOptions()


class Scenario(NamedTuple):
    """What the vehicle is asked to do and what it meets: reference, disturbance, initial state."""

    reference: Reference
    disturbance: Disturbance
    initial_position: jnp.ndarray  # (6,) m and rad
    initial_velocity: jnp.ndarray  # (6,) m/s and rad/s


class ClosedLoopState(NamedTuple):
    """Everything RK4 integrates. ``effects`` is None unless some effect is compiled in."""

    plant: PlantState
    controller: ControllerState
    effects: fx.EffectState | None = None


class LoopOutput(NamedTuple):
    """What the closed loop computes at one instant besides the state derivative."""

    control: ControlOutput  # control.inputs: the U_1..U_4 the controller commands
    applied: jnp.ndarray  # (4,) U_1..U_4 the plant receives (the command, through the rotor chain if on)
    reference: ReferenceSample  # the reference at t


def closed_loop_derivative(
    plant_vehicle: Vehicle,
    model: Vehicle,
    gains: Gains,
    options: ControllerOptions,
    reference: Reference,
    t: jnp.ndarray,
    state: ClosedLoopState,
    disturbance: jnp.ndarray,
    effects: fx.Effects | None = None,
    effect_options: fx.EffectOptions = NO_EFFECTS,
    held: fx.Held | None = None,
) -> tuple[ClosedLoopState, LoopOutput]:
    """Time derivative of the augmented state at time t (s) under disturbance (6,) held over the step.

    plant_vehicle: the simulated vehicle (its rotor limits act through the rotor chain);
    model: the controller's nominal vehicle. With effects compiled in (``effect_options``),
    ``effects`` holds their parameters and ``held`` what they hold over the step
    (``effects.prepare_step``): wind adds a drag force to the disturbance the plant meets, the
    sensors offset what the controller sees, the rotor chain turns the command into the inputs
    the plant receives. With none compiled in this is exactly the paper's closed loop.
    """
    sample = reference_at(reference, t)
    total = disturbance
    if effect_options.wind:
        accel = fx.wind_acceleration(held.wind, t, state.plant.velocity)
        total = disturbance + jnp.concatenate([accel, jnp.zeros(3, accel.dtype)])
    seen = fx.measured_plant(state.plant, held) if effect_options.sensors else state.plant
    out = control(model, gains, options, seen, state.controller, sample, total)
    applied, rotor_rate = out.inputs, None
    if effect_options.rotor_chain:
        speed = state.effects.rotor_speed if effect_options.motor_lag else None
        applied, rotor_rate = fx.rotor_outputs(effects, effect_options, plant_vehicle, model, out.inputs, speed, held)
    plant_rate = plant_derivative(plant_vehicle, state.plant, applied, total)
    effects_rate = None
    if effect_options.active:
        effects_rate = fx.EffectState(rotor_rate)
    return ClosedLoopState(plant_rate, out.state_derivative, effects_rate), LoopOutput(out, applied, sample)


def initial_state(
    model: Vehicle,
    gains: Gains,
    options: ControllerOptions,
    scenario: Scenario,
    effects: fx.Effects | None = None,
    effect_options: fx.EffectOptions = NO_EFFECTS,
    plant_vehicle: Vehicle | None = None,
) -> ClosedLoopState:
    """Plant at the scenario's initial state, controller initialised against the reference at t = 0,
    and, with effects compiled in, their integrated states (``effects.init_state``)."""
    dtype = jnp.result_type(float)
    plant = PlantState(jnp.asarray(scenario.initial_position, dtype), jnp.asarray(scenario.initial_velocity, dtype))
    sample = reference_at(scenario.reference, jnp.zeros((), dtype))
    controller, first = start_controller(model, gains, options, plant, sample)
    if not effect_options.active:
        return ClosedLoopState(plant, controller)
    vehicle = model if plant_vehicle is None else plant_vehicle
    return ClosedLoopState(plant, controller, fx.init_state(effects, effect_options, vehicle, model, first.inputs, dtype))
