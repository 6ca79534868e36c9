"""The plant of eq. (4) and the rotor mixing of eq. (2): equilibria, invariants, round trips."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import quadjax as q
from quadjax.dynamics import (
    PlantState,
    inputs_from_rotor_speeds_squared,
    plant_acceleration,
    plant_derivative,
    rotor_speeds_squared,
)
from quadjax import effects as fx
from quadjax.integrate import rk4_step

V = q.PAPER_VEHICLE


def _hover_inputs(vehicle):
    return jnp.array([vehicle.mass * vehicle.gravity, 0.0, 0.0, 0.0])


def test_hover_is_an_equilibrium_of_eq_4(rng):
    """U_1 = m g, U_2..U_4 = 0, D = 0, level and at rest: every derivative of eq. (4) vanishes,
    at any position and any yaw (neither appears in the translational forces when level)."""
    for _ in range(8):
        position = np.concatenate([rng.uniform(-10, 10, 3), [0.0, 0.0], rng.uniform(-np.pi, np.pi, 1)])
        state = PlantState(jnp.asarray(position, jnp.float32), jnp.zeros(6))
        derivative = plant_derivative(V, state, _hover_inputs(V), jnp.zeros(6))
        np.testing.assert_array_equal(derivative.position, 0.0)
        np.testing.assert_allclose(derivative.velocity, 0.0, atol=1e-6)


def test_hover_needs_exactly_the_weight():
    """Teeth for the test above: 1 % more thrust accelerates the vehicle up (-z) by 1 % of g,
    a tilt makes it drift, and a disturbance adds to the acceleration one for one."""
    level = PlantState(jnp.zeros(6), jnp.zeros(6))
    more = _hover_inputs(V).at[0].multiply(1.01)
    np.testing.assert_allclose(plant_acceleration(V, level, more, jnp.zeros(6))[2], -0.01 * V.gravity, rtol=1e-4)
    tilted = PlantState(jnp.array([0.0, 0.0, 0.0, 0.0, 0.1, 0.0]), jnp.zeros(6))  # pitch 0.1 rad
    accel = plant_acceleration(V, tilted, _hover_inputs(V), jnp.zeros(6))
    np.testing.assert_allclose(accel[0], -V.gravity * np.sin(0.1), rtol=1e-5)  # u_x of eq. (3)
    d = jnp.arange(1.0, 7.0)
    np.testing.assert_allclose(plant_acceleration(V, level, _hover_inputs(V), d), d, atol=1e-6)


def test_rotor_mixing_round_trip(rng, x64):
    """Eq. (2) is a 4x4 linear map; rotor_speeds_squared is its inverse, both ways round."""
    for _ in range(20):
        inputs = jnp.asarray([rng.uniform(2, 15), *rng.normal(0, 1, 2), rng.normal(0, 0.1)])
        back = inputs_from_rotor_speeds_squared(V, rotor_speeds_squared(V, inputs))
        np.testing.assert_allclose(back, inputs, rtol=1e-12, atol=1e-12)
        squares = jnp.asarray(rng.uniform(1e5, 1e7, 4))
        again = rotor_speeds_squared(V, inputs_from_rotor_speeds_squared(V, squares))
        np.testing.assert_allclose(again, squares, rtol=1e-10)


def test_hover_rotor_speeds_are_equal(x64):
    """At hover every rotor carries a quarter of the weight: Omega_i = sqrt(m g / (4 k_t))."""
    speeds = jnp.sqrt(rotor_speeds_squared(V, _hover_inputs(V)))
    expected = np.sqrt(V.mass * V.gravity / (4 * V.thrust_coefficient))
    np.testing.assert_allclose(speeds, expected, rtol=1e-12)
    assert 1500 < expected < 1600  # about 1565 rad/s for Table I


def apply_rotor_limits(vehicle, inputs, low, high):
    """The inputs the rotor chain delivers for a command, on ``vehicle`` with its rotors limited to [low, high]."""
    healthy = fx.Held(None, None, jnp.ones(4))
    applied, _ = fx.rotor_outputs(fx.no_effects(), fx.EffectOptions(rotors=True), vehicle.with_rotor_limits(low, high),
                                  vehicle, inputs, None, healthy)
    return applied


def test_rotor_limits_clip_each_rotor(x64):
    """The vehicle's rotor limits, applied by the rotor chain of ``quadjax.effects``."""
    low, high = 1500.0, 2000.0  # rad/s; hover is at about 1565
    # Inside the limits nothing changes.
    hover = _hover_inputs(V)
    np.testing.assert_allclose(apply_rotor_limits(V, hover, low, high), hover, rtol=1e-12)
    # A large yaw torque asks rotors 2 and 4 to slow below the limit and 1 and 3 to exceed it.
    demand = jnp.array([1.5 * V.mass * V.gravity, 0.5, -0.5, 5.0])
    wanted = rotor_speeds_squared(V, demand)
    assert np.min(wanted) < low**2 and np.max(wanted) > high**2
    limited = apply_rotor_limits(V, demand, low, high)
    got = rotor_speeds_squared(V, limited)
    np.testing.assert_allclose(got, np.clip(wanted, low**2, high**2), rtol=1e-10)
    assert np.all(got >= low**2 * (1 - 1e-12)) and np.all(got <= high**2 * (1 + 1e-12))
    assert not np.allclose(limited, demand)


def _rotational_energy_rates(vehicle, rates):
    """Sum_i I_i w_i dw_i/dt and Sum_i I_i^2 w_i dw_i/dt from plant_derivative, with their terms."""
    state = PlantState(jnp.zeros(6), jnp.concatenate([jnp.zeros(3), rates]))
    accel = plant_derivative(vehicle, state, jnp.zeros(4), jnp.zeros(6)).velocity
    inertia = jnp.array([vehicle.inertia_x, vehicle.inertia_y, vehicle.inertia_z])
    energy_terms = inertia * rates * accel[3:]
    momentum_terms = inertia**2 * rates * accel[3:]
    return energy_terms, momentum_terms, accel


def test_unforced_rotation_conserves_energy_and_momentum(rng, x64):
    """With U = 0 and D = 0 the rotational part of eq. (4) is Euler's torque-free equations:

        d/dt (I_x p^2 + I_y q^2 + I_z r^2) / 2 = p q r [(I_y - I_z) + (I_z - I_x) + (I_x - I_y)] = 0
        d/dt (I_x^2 p^2 + I_y^2 q^2 + I_z^2 r^2) / 2 = p q r [I_x (I_y - I_z) + ...] = 0

    Each of the three terms is far from zero; only the coupling a_i of eq. (3) makes them cancel.
    """
    for _ in range(20):
        rates = jnp.asarray(rng.normal(0, 3, 3))
        energy_terms, momentum_terms, _ = _rotational_energy_rates(V, rates)
        for terms in (energy_terms, momentum_terms):
            scale = float(jnp.sum(jnp.abs(terms)))
            assert scale > 0
            assert abs(float(jnp.sum(terms))) <= 1e-12 * scale


def test_unforced_translation_is_free_flight(rng, x64):
    """Without gravity and inputs the translational acceleration is zero, so the translational
    kinetic energy m |v|^2 / 2 has zero rate; positions and yaw advance at constant rate."""
    free = q.Vehicle(gravity=0.0)
    for _ in range(10):
        state = PlantState(jnp.asarray(rng.normal(0, 0.5, 6)), jnp.asarray(rng.normal(0, 2, 6)))
        derivative = plant_derivative(free, state, jnp.zeros(4), jnp.zeros(6))
        np.testing.assert_array_equal(derivative.position, state.velocity)
        np.testing.assert_array_equal(derivative.velocity[:3], 0.0)
        assert float(jnp.dot(state.velocity[:3], derivative.velocity[:3])) == 0.0


def test_rk4_keeps_rotational_energy_along_a_tumble(x64):
    """Integrating the torque-free tumble for 2 s keeps both invariants to RK4 accuracy (not just
    their instantaneous rates): a slip in the coupling signs would drift them at O(1)."""
    free = q.Vehicle(gravity=0.0)
    inertia = jnp.array([free.inertia_x, free.inertia_y, free.inertia_z])
    field = lambda t, y: (plant_derivative(free, y, jnp.zeros(4), jnp.zeros(6)), None)

    @jax.jit
    def tumble(state):
        return jax.lax.scan(lambda s, _: (rk4_step(field, 0.0, s, 1e-3)[0], None), state, None, length=2000)[0]

    state0 = PlantState(jnp.zeros(6), jnp.array([0.0, 0.0, 0.0, 1.5, -2.0, 3.0]))
    state1 = tumble(state0)
    w0, w1 = state0.velocity[3:], state1.velocity[3:]
    assert float(jnp.max(jnp.abs(w1 - w0))) > 0.1  # the rates really changed
    np.testing.assert_allclose(jnp.sum(inertia * w1**2), jnp.sum(inertia * w0**2), rtol=1e-9)
    np.testing.assert_allclose(jnp.sum((inertia * w1) ** 2), jnp.sum((inertia * w0) ** 2), rtol=1e-9)
