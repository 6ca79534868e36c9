"""Vehicle parameters of the paper's quadrotor (Table I) and the coefficients derived from them (eq. 3)."""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp


class Vehicle(NamedTuple):
    """Physical parameters of one quadrotor, Table I of the paper.

    A pytree: every field may be a traced scalar, so a batch of vehicles (e.g. a Monte Carlo
    study of uncertain mass) is the same structure with a leading axis.
    """

    mass: float = 0.75  # m, kg
    arm_length: float = 0.25  # l, m
    thrust_coefficient: float = 7.5e-7  # k_t, N s^2 (rotor force = k_t * Omega^2)
    drag_coefficient: float = 7.5e-7  # k_d, N m s^2 (rotor drag torque = k_d * Omega^2)
    inertia_x: float = 19.688e-3  # I_x, kg m^2
    inertia_y: float = 19.681e-3  # I_y, kg m^2
    inertia_z: float = 3.983e-2  # I_z, kg m^2
    gravity: float = 9.8  # g, m/s^2 (z axis points down, eq. 1)
    # What the rotors can do (not in the paper, whose model has no limits). They act only where
    # the rotor chain is compiled in (``effects.EffectOptions.rotors``): each rotor's Omega_i^2 is
    # clipped to [rotor_speed_min^2, rotor_speed_max^2]; a negative minimum means no lower bound
    # (eq. 2 then lets Omega_i^2 go negative, as the paper's algebra does).
    rotor_speed_min: float = -math.inf  # Omega_min, rad/s
    rotor_speed_max: float = math.inf  # Omega_max, rad/s

    def coupling(self) -> jnp.ndarray:
        """Gyroscopic coupling coefficients (a_1, a_2, a_3) of eq. (3), dimensionless."""
        ix, iy, iz = self.inertia_x, self.inertia_y, self.inertia_z
        return jnp.stack([(iy - iz) / ix, (iz - ix) / iy, (ix - iy) / iz])

    def input_gain(self) -> jnp.ndarray:
        """Torque input gains (b_1, b_2, b_3) of eq. (3): l/I_x, l/I_y (1/(kg m)), 1/I_z (1/(kg m^2))."""
        return jnp.stack(
            [self.arm_length / self.inertia_x, self.arm_length / self.inertia_y, 1.0 / self.inertia_z]
        )

    def hover_thrust(self) -> jnp.ndarray:
        """Total thrust U_1 that holds the vehicle still without disturbance, m g, in N."""
        return jnp.asarray(self.mass * self.gravity)

    def rotor_speed_squared_bounds(self) -> tuple:
        """(lower, upper) bound on each Omega_i^2, rad^2/s^2 (-inf / +inf where there is none)."""
        low = jnp.asarray(self.rotor_speed_min)
        return jnp.where(low >= 0, low * low, -jnp.inf), jnp.asarray(self.rotor_speed_max) ** 2

    def with_rotor_limits(self, speed_min: float, speed_max: float) -> "Vehicle":
        """This vehicle with rotor speeds limited to [speed_min, speed_max] rad/s."""
        return self._replace(rotor_speed_min=speed_min, rotor_speed_max=speed_max)


PAPER_VEHICLE = Vehicle()
"""Table I of the paper."""
