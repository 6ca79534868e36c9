"""The plant, eq. (4), for one vehicle, and the rotor mixing of eq. (2) and its inverse (limits: ``quadjax.effects``).

State layout: generalised coordinates ``q = (x, y, z, phi, theta, psi)`` and their rates
``q_dot``, each of shape (6,). The paper's x_1..x_12 interleave the two; keeping them apart
lets every axis share one vectorised control law.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from quadjax import _trig
from quadjax.params import Vehicle
from quadjax.tree import components


class PlantState(NamedTuple):
    """State of the rigid body of eq. (4).

    position: (6,) x, y, z in m (z down); phi, theta, psi in rad.
    velocity: (6,) time derivatives of ``position``, m/s and rad/s.
    """

    position: jnp.ndarray
    velocity: jnp.ndarray


def _thrust_direction(phi, theta, psi):
    """(u_x, u_y, cos(phi) cos(theta)) as three separate values; see ``thrust_direction``."""
    sphi, cphi = _trig.sincos(phi)
    stheta, ctheta = _trig.sincos(theta)
    spsi, cpsi = _trig.sincos(psi)
    u_x = -(cphi * stheta * cpsi + sphi * spsi)  # eq. (3)
    u_y = -(cphi * stheta * spsi - sphi * cpsi)  # eq. (3)
    return u_x, u_y, cphi * ctheta


def thrust_direction(attitude: jnp.ndarray) -> jnp.ndarray:
    """(u_x, u_y, cos(phi) cos(theta)): the direction factors of eqs. (1) and (3).

    attitude: (3,) phi, theta, psi in rad.
    """
    return jnp.stack(_thrust_direction(attitude[0], attitude[1], attitude[2]))


def plant_acceleration(
    vehicle: Vehicle, state: PlantState, inputs: jnp.ndarray, disturbance: jnp.ndarray
) -> jnp.ndarray:
    """Second derivative of the generalised coordinates, eq. (4).

    inputs: (4,) U_1 (N), U_2, U_3 (N, rotor force differences), U_4 (N m).
    disturbance: (6,) D_x, D_y, D_z (m/s^2), D_phi, D_theta, D_psi (rad/s^2).
    Returns (6,) accelerations in m/s^2 and rad/s^2.

    Written axis by axis on scalars and assembled once, so that under ``vmap`` nothing is
    concatenated or transposed between the axes.
    """
    q, d, inputs = components(state.position), components(disturbance), components(inputs)
    u_x, u_y, tilt = _thrust_direction(q[3], q[4], q[5])
    thrust_per_mass = inputs[0] / vehicle.mass
    a, b = vehicle.coupling(), vehicle.input_gain()
    rate = state.velocity[3:]  # an array slice, as in control.control (XLA fuses the products differently otherwise)
    return jnp.stack(
        [
            u_x * thrust_per_mass + d[0],
            u_y * thrust_per_mass + d[1],
            (vehicle.gravity - tilt * thrust_per_mass) + d[2],
            (a[0] * rate[1] * rate[2] + b[0] * inputs[1]) + d[3],
            (a[1] * rate[0] * rate[2] + b[1] * inputs[2]) + d[4],
            (a[2] * rate[0] * rate[1] + b[2] * inputs[3]) + d[5],
        ]
    )


def plant_derivative(
    vehicle: Vehicle, state: PlantState, inputs: jnp.ndarray, disturbance: jnp.ndarray
) -> PlantState:
    """Time derivative of the plant state, eq. (4)."""
    return PlantState(state.velocity, plant_acceleration(vehicle, state, inputs, disturbance))


def tilt_cosine(attitude: jnp.ndarray) -> jnp.ndarray:
    """cos of the angle between the body z axis and the vertical: cos(phi) cos(theta)."""
    return _trig.cos(attitude[0]) * _trig.cos(attitude[1])


# --- rotor level, eq. (2) ---------------------------------------------------------------


def rotor_speeds_squared(vehicle: Vehicle, inputs: jnp.ndarray) -> jnp.ndarray:
    """Invert eq. (2): the squared rotor speeds Omega_1^2..Omega_4^2 (rad^2/s^2) that give U_1..U_4.

    The result can be negative when the inputs ask for more than the rotors can give
    without reversing; the paper's model has no such limit (the rotor chain of ``quadjax.effects``
    clips them to the vehicle's limits).
    """
    u1 = inputs[0] / vehicle.thrust_coefficient
    u2 = inputs[1] / vehicle.thrust_coefficient
    u3 = inputs[2] / vehicle.thrust_coefficient
    u4 = inputs[3] / vehicle.drag_coefficient
    odd = 0.25 * (u1 + u4)  # rotors 1 and 3 spin one way
    even = 0.25 * (u1 - u4)  # rotors 2 and 4 the other
    return jnp.stack([odd + 0.5 * u3, even - 0.5 * u2, odd - 0.5 * u3, even + 0.5 * u2])


def inputs_from_rotor_speeds_squared(vehicle: Vehicle, speeds_squared: jnp.ndarray) -> jnp.ndarray:
    """Eq. (2): U_1..U_4 from the squared rotor speeds."""
    w1, w2, w3, w4 = speeds_squared[0], speeds_squared[1], speeds_squared[2], speeds_squared[3]
    kt, kd = vehicle.thrust_coefficient, vehicle.drag_coefficient
    return jnp.stack([kt * (w1 + w2 + w3 + w4), kt * (w4 - w2), kt * (w1 - w3), kd * (w1 + w3 - w2 - w4)])
