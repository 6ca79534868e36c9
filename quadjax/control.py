"""The one per-axis control law of all four controllers, and the cascade of eqs. (33)-(38).

For one axis with dynamics  x_ddot = f + g u + d  (eq. 5), writing z = x - x_d (6), e_i = int z (8),
s = z_{i+1} = c_i z + z_dot + lambda_i e_i (18) and e_{i+1} = int s (15), the law is

    a = x_ddot_d - (1 + lambda_i) z - c_i z_dot - lambda_{i+1} e_{i+1}
        - epsilon sat(s / Delta) - (k + c_{i+1}) s - D_hat                      (29)-(32)
    u = (a - f) / g
    dD_hat/dt = gamma (s + beta K),   K = int (d - D_hat) dt                     (29), (24)

Expanding -c_{i+1} s gives the extra terms of eqs. (30)-(32), so AIBC, IAIBC, IAIIBC and IAIBSMC
are this law with different gains (paper/NOTES.md section 1); a preset is data, not a class.

The cascade (NOTES.md section 3): the z loop gives U_1 (35); the x and y loops give the virtual
inputs u_x, u_y (33), (34), inverted through eq. (3) into desired roll and pitch; a command
filter supplies their derivatives (NOTES.md section 4); the attitude loops give U_2..U_4 (36)-(38),
with the model's coupling terms a_1 theta_dot psi_dot etc. (the paper's a_1 theta psi_dot is a slip).
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from quadjax import _trig
from quadjax.dynamics import PlantState, tilt_cosine
from quadjax.params import Vehicle
from quadjax.references import ReferenceSample
from quadjax.tree import components, register_options, unstack

K_ESTIMATES = ("measured", "oracle")
ATTITUDE_DERIVATIVES = ("filter", "zero")


class Gains(NamedTuple):
    """Gains of the per-axis law, each (6,) over (x, y, z, phi, theta, psi) except ``delta`` (scalar).

    A batch of gains is the same pytree with leading batch axes.
    """

    c_i: jnp.ndarray  # c_i > 0, 1/s: error feedback of the virtual control, eq. (12)
    c_next: jnp.ndarray  # c_{i+1} >= 0, 1/s: linear feedback on z_{i+1} (AIBC-family term)
    lambda_i: jnp.ndarray  # lambda_i >= 0, 1/s^2: integral of the tracking error, eq. (9)
    lambda_next: jnp.ndarray  # lambda_{i+1} >= 0, 1/s: integral of z_{i+1}, eq. (16)
    gamma: jnp.ndarray  # gamma >= 0: adaptation rate of D_hat, eq. (29)
    beta: jnp.ndarray  # beta >= 0, 1/s: weight of K in the adaptive reaching law, eq. (29)
    epsilon: jnp.ndarray  # epsilon >= 0: switching gain of the sliding mode, eq. (19)
    k: jnp.ndarray  # k >= 0, 1/s: reaching gain, eq. (19) (not the sat slope 1/Delta)
    delta: jnp.ndarray  # Delta > 0: boundary layer of sat, eq. (20)


GAIN_NAMES = Gains._fields


def make_gains(**values) -> Gains:
    """Gains from scalars or 6-sequences (``delta`` is a scalar); every field is required."""
    missing = [n for n in GAIN_NAMES if n not in values]
    if missing:
        raise ValueError(f"missing gains: {', '.join(missing)}")
    fields = {n: jnp.broadcast_to(jnp.asarray(values[n], dtype=float), (6,)) for n in GAIN_NAMES if n != "delta"}
    return Gains(**fields, delta=jnp.asarray(values["delta"], dtype=float))


@register_options("tilt_limit")
@dataclasses.dataclass(frozen=True)
class ControllerOptions:
    """Choices the paper leaves open (NOTES.md sections 2-4). A change recompiles, except of
    ``tilt_limit``, which is traced where the options are a traced argument (``tree.register_options``;
    the simulate entry points take them so).

    k_estimate: ``"measured"`` (default) rebuilds K = int (d - D_hat) dt from measured signals
        along the closed loop (NOTES.md section 2); ``"oracle"`` integrates the simulator's true d.
    attitude_derivatives: ``"filter"`` (default) passes the desired roll and pitch through a
        second-order command filter whose outputs give the angle and its two derivatives;
        ``"zero"`` uses the raw desired angle with zero derivatives (unstable with Table II gains).
    filter_frequency: omega_n of the command filter, rad/s.
    filter_damping: zeta of the command filter.
    tilt_limit: bound on the desired roll and pitch, rad (pi/2: no bound beyond asin's range).

    The controller only knows what it commands: rotor-speed limits are a property of the
    simulated vehicle (``Vehicle.rotor_speed_min/max``), applied by the plant's rotor chain.
    """

    k_estimate: str = "measured"
    attitude_derivatives: str = "filter"
    filter_frequency: float = 200.0
    filter_damping: float = 0.9
    tilt_limit: float = math.pi / 2

    def __post_init__(self):
        if self.k_estimate not in K_ESTIMATES:
            raise ValueError(f"k_estimate must be one of {K_ESTIMATES}, got {self.k_estimate!r}")
        if self.attitude_derivatives not in ATTITUDE_DERIVATIVES:
            raise ValueError(
                f"attitude_derivatives must be one of {ATTITUDE_DERIVATIVES}, got {self.attitude_derivatives!r}"
            )
        for name in ("filter_frequency", "filter_damping", "tilt_limit"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")


class ControllerState(NamedTuple):
    """Integrators of the controller; per-axis fields are (6,), filter fields (2,) for (phi, theta)."""

    error_integral: jnp.ndarray  # e_i = int z_i dt, eq. (8)
    surface_integral: jnp.ndarray  # e_{i+1} = int z_{i+1} dt, eq. (15)
    disturbance_estimate: jnp.ndarray  # D_hat, eq. (29), m/s^2 or rad/s^2
    k_integral: jnp.ndarray  # oracle: K itself; measured: K - s, which starts at -s(0) (NOTES.md section 2)
    filter_angle: jnp.ndarray  # command-filter output (phi_f, theta_f), rad
    filter_rate: jnp.ndarray  # its derivative, rad/s


class ControlOutput(NamedTuple):
    """What the controller computes at one instant."""

    inputs: jnp.ndarray  # (4,) U_1..U_4 the controller commands
    state_derivative: ControllerState
    surface: jnp.ndarray  # (6,) s = z_{i+1}
    desired_attitude: jnp.ndarray  # (2,) phi_d, theta_d before the filter, rad
    k_estimate: jnp.ndarray  # (6,) K used in the reaching law


def saturation(sigma: jnp.ndarray) -> jnp.ndarray:
    """sat of eq. (20) written on the scaled surface sigma = s / Delta: clip(sigma, -1, 1)."""
    return jnp.clip(sigma, -1.0, 1.0)


@jax.jit  # traced once and reused by every axis (see quadjax._trig)
def sliding_surface(c_i, lambda_i, error, error_rate, error_integral):
    """s = z_{i+1} = c_i z_i + z_dot_i + lambda_i e_i, eq. (18)."""
    return c_i * error + error_rate + lambda_i * error_integral


@jax.jit  # traced once and reused by every axis (see quadjax._trig)
def commanded_acceleration(gains: Gains, error, error_rate, surface, surface_integral, disturbance_estimate, reference_acceleration):
    """The bracket of eq. (29): the acceleration f + g u that the law asks for, per axis.

    With c_{i+1} = 0 it is IAIBSMC's (29); with epsilon = k = 0 it is eqs. (30)-(32) once
    -c_{i+1} s is expanded.
    """
    return (
        reference_acceleration
        - (1.0 + gains.lambda_i) * error
        - gains.c_i * error_rate
        - gains.lambda_next * surface_integral
        - gains.epsilon * saturation(surface / gains.delta)
        - (gains.k + gains.c_next) * surface
        - disturbance_estimate
    )


def _desired_angles(virtual_x, virtual_y, yaw):
    """Eq. (3) inverted for (phi_d, theta_d), before the tilt limit, as two separate values."""
    spsi, cpsi = _trig.sincos(yaw)
    sin_phi = jnp.clip(virtual_y * cpsi - virtual_x * spsi, -1.0, 1.0)
    phi = _trig.arcsin(sin_phi)
    # cos(arcsin(a)) = sqrt(1 - a^2) on phi's range [-pi/2, pi/2]: one transcendental fewer. The
    # floor keeps theta finite (its argument clipped to +-1) when the roll demand saturates.
    cos_phi = jnp.sqrt(jnp.maximum(1.0 - sin_phi * sin_phi, jnp.finfo(jnp.result_type(sin_phi)).tiny))
    theta = _trig.arcsin(jnp.clip(-(virtual_x * cpsi + virtual_y * spsi) / cos_phi, -1.0, 1.0))
    return phi, theta


def desired_attitude(virtual_x, virtual_y, yaw, tilt_limit):
    """Invert eq. (3) for (phi_d, theta_d) given u_x, u_y and the desired yaw (NOTES.md section 3)."""
    return jnp.clip(jnp.stack(_desired_angles(virtual_x, virtual_y, yaw)), -tilt_limit, tilt_limit)


def control(
    model: Vehicle,
    gains: Gains,
    options: ControllerOptions,
    plant: PlantState,
    state: ControllerState,
    reference: ReferenceSample,
    true_disturbance: jnp.ndarray,
    start: bool = False,
) -> ControlOutput:
    """The full cascade at one instant: inputs U_1..U_4 and the controller's state derivative.

    model: the controller's (nominal) vehicle, which may differ from the simulated plant.
    true_disturbance: (6,) the simulator's D; read only when ``k_estimate == "oracle"``.
    start: the instant t = 0, where the command filter starts at rest at this instant's commanded
        roll and pitch (NOTES.md section 4; ``start_controller``): the state's filter is not read.

    The law runs axis by axis on scalars and the (6,) outputs are assembled at the end: under
    ``vmap`` every intermediate is then one array over the batch, with no concatenation or
    transposition between the axes (see ``simulate``).
    """
    if start:
        state = state._replace(filter_rate=jnp.zeros_like(state.filter_rate))  # its angle is set below
    # Every vector as its scalar entries, each split off once (``tree.components``).
    q, q_dot = components(plant.position), components(plant.velocity)
    axis_gains = unstack(gains)  # six Gains of scalars
    axis_references = unstack(reference)  # four ReferenceSamples of scalars: x, y, z, psi
    error_integral, surface_integral, disturbance_estimate, k_integral = (
        components(v) for v in (state.error_integral, state.surface_integral, state.disturbance_estimate, state.k_integral))
    filter_angle, filter_rate = components(state.filter_angle), components(state.filter_rate)

    def axis_law(i, ref_position, ref_velocity, ref_acceleration):
        """Axis i: error z (6), surface s (18) and the commanded acceleration of eq. (29)."""
        z = q[i] - ref_position
        z_dot = q_dot[i] - ref_velocity
        # s and the commanded acceleration each have many readers (the inputs, the integrators,
        # the estimates): stored once, not recomputed in each (``_trig.stored``; the same bits).
        s = _trig.stored(sliding_surface(axis_gains[i].c_i, axis_gains[i].lambda_i, z, z_dot, error_integral[i]))
        a = commanded_acceleration(
            axis_gains[i], z, z_dot, s, surface_integral[i], disturbance_estimate[i], ref_acceleration
        )
        return z, s, _trig.stored(a)

    # Position loops, eqs. (33)-(35).
    position_axes = [axis_law(i, *axis_references[i]) for i in range(3)]
    accel_x, accel_y, accel_z = (a for _, _, a in position_axes)
    # z loop, eq. (35): z_ddot = g - cos(phi) cos(theta) U_1 / m, so U_1 = -m (a_z - g) / (cos phi cos theta).
    thrust = -model.mass * (accel_z - model.gravity) / tilt_cosine(q[3:])
    # x and y loops, eqs. (33)-(34): virtual inputs u_x = m a_x / U_1, u_y = m a_y / U_1.
    virtual_x, virtual_y = model.mass * accel_x / thrust, model.mass * accel_y / thrust
    tilt_limit = jnp.asarray(options.tilt_limit, accel_x.dtype)
    desired = tuple(
        _trig.stored(jnp.clip(angle, -tilt_limit, tilt_limit))  # read by the filter, the loops and the output
        for angle in _desired_angles(virtual_x, virtual_y, axis_references[3].position)
    )

    # Desired roll and pitch with their derivatives (NOTES.md section 4).
    if options.attitude_derivatives == "filter":
        omega, zeta = options.filter_frequency, options.filter_damping
        if start:
            filter_angle = list(desired)
        filter_accel = [
            omega**2 * (desired[j] - filter_angle[j]) - 2.0 * zeta * omega * filter_rate[j] for j in range(2)
        ]
        attitude_refs = [(filter_angle[j], filter_rate[j], filter_accel[j]) for j in range(2)]
    else:
        zero = jnp.zeros_like(desired[0])
        filter_accel = [zero, zero]
        attitude_refs = [(desired[j], zero, zero) for j in range(2)]
    attitude_refs.append(tuple(axis_references[3]))

    # Attitude loops, eqs. (36)-(38).
    attitude_axes = [axis_law(3 + j, *attitude_refs[j]) for j in range(3)]
    rate = plant.velocity[3:]  # an array slice, not q_dot[3:]: XLA fuses the products of the scalars differently
    coupling, input_gain = model.coupling(), model.input_gain()
    rate_products = (rate[1] * rate[2], rate[0] * rate[2], rate[0] * rate[1])
    torques = [(attitude_axes[j][2] - coupling[j] * rate_products[j]) / input_gain[j] for j in range(3)]

    inputs = jnp.stack([thrust, *torques])

    # Controller integrators, eqs. (8), (15), (24), (29).
    error = [z for z, _, _ in position_axes + attitude_axes]
    surface = [s for _, s, _ in position_axes + attitude_axes]
    if options.k_estimate == "oracle":
        k_estimate = k_integral
        k_integral_rate = [d - d_hat for d, d_hat in zip(components(true_disturbance), disturbance_estimate)]
    else:
        # s_dot = -z - lambda_{i+1} e_{i+1} - eps sat - (k + c_{i+1}) s + (d - D_hat) along the loop,
        # so K = s - s(0) + int (z + lambda_{i+1} e_{i+1} + eps sat + (k + c_{i+1}) s) dt; the
        # integrator holds K - s, started at -s(0) (``start_controller``), so s(0) is not carried.
        k_estimate = [surface[i] + k_integral[i] for i in range(6)]
        k_integral_rate = [
            error[i]
            + g.lambda_next * surface_integral[i]
            + g.epsilon * saturation(surface[i] / g.delta)
            + (g.k + g.c_next) * surface[i]
            for i, g in enumerate(axis_gains)
        ]
    surface_vector = jnp.stack(surface)
    dtype = surface_vector.dtype
    filtering = options.attitude_derivatives == "filter"
    derivative = ControllerState(
        error_integral=jnp.stack(error),
        surface_integral=surface_vector,
        disturbance_estimate=jnp.stack([g.gamma * (surface[i] + g.beta * k_estimate[i]) for i, g in enumerate(axis_gains)]),
        k_integral=jnp.stack(k_integral_rate),
        filter_angle=state.filter_rate if filtering else jnp.zeros(2, dtype),
        filter_rate=jnp.stack(filter_accel) if filtering else jnp.zeros(2, dtype),
    )
    return ControlOutput(inputs, derivative, surface_vector, jnp.stack(desired), jnp.stack(k_estimate))


def start_controller(
    model: Vehicle, gains: Gains, options: ControllerOptions, plant: PlantState, reference: ReferenceSample
) -> tuple[ControllerState, ControlOutput]:
    """The controller's state at t = 0 and the law's output there, from one call of the law:
    integrals and D_hat zero, the command filter at rest at the first commanded angle (NOTES.md
    section 4), and the measured K's integrator at -s(0) (K(0) = 0)."""
    dtype = plant.position.dtype
    zeros6, zeros2 = jnp.zeros(6, dtype), jnp.zeros(2, dtype)
    blank = ControllerState(zeros6, zeros6, zeros6, zeros6, zeros2, zeros2)
    first = control(model, gains, options, plant, blank, reference, zeros6, start=True)
    state = blank._replace(filter_angle=first.desired_attitude.astype(dtype))
    if options.k_estimate == "oracle":
        return state, first
    # The measured K = s + k_integral is zero at t = 0 (NOTES.md section 2): k_integral = -s(0),
    # s(0) against the filter at rest.
    return state._replace(k_integral=-first.surface), first
