"""Disturbances D on each axis: the base values (39) plus pulse, step, sine and noise parts (40)-(45).

A disturbance is one pytree of per-axis arrays (6,) over (x, y, z, phi, theta, psi), in m/s^2 for
positions and rad/s^2 for angles (D enters eq. (4) as an acceleration). A part with zero
amplitude is off, so every scenario of the paper, and any user composition of the same parts,
has the same structure and batches under ``vmap`` without recompiling.

    D(t) = constant
           + pulse_amplitude * [t >= pulse_start] * [t < pulse_start + pulse_width]   (41)
           + step_amplitude * [t >= step_time]                                         (42)
           + sine_amplitude * sin(sine_frequency * t + sine_phase)                     (43)
           + noise_std * w(t)                                                          (44)

w(t) is a sample-and-hold standard normal white noise with hold time ``noise_hold`` (s), drawn
from a ``jax.random`` key per rollout; the paper gives neither intensity nor sample time
(NOTES.md section 5), so both are options.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from quadjax import _random, _trig
from quadjax.tree import components, unstack

AXES = ("x", "y", "z", "phi", "theta", "psi")

BASE_DISTURBANCE = (5.0, 5.0, 5.0, 3.0, 4.0, 5.0)
"""Eq. (39): D_x = D_y = D_z = 5, D_phi = 3, D_theta = 4, D_psi = 5."""


class Disturbance(NamedTuple):
    """Parameters of the disturbance on each axis; every field (6,) except ``noise_hold`` (scalar)."""

    constant: jnp.ndarray
    pulse_amplitude: jnp.ndarray
    pulse_start: jnp.ndarray  # s
    pulse_width: jnp.ndarray  # s
    step_amplitude: jnp.ndarray
    step_time: jnp.ndarray  # s
    sine_amplitude: jnp.ndarray
    sine_frequency: jnp.ndarray  # rad/s
    sine_phase: jnp.ndarray  # rad
    noise_std: jnp.ndarray
    noise_hold: jnp.ndarray  # s, sample-and-hold time of w(t)


def make_disturbance(
    constant=BASE_DISTURBANCE,
    pulse_amplitude=0.0,
    pulse_start=0.0,
    pulse_width=0.0,
    step_amplitude=0.0,
    step_time=0.0,
    sine_amplitude=0.0,
    sine_frequency=0.0,
    sine_phase=0.0,
    noise_std=0.0,
    noise_hold=0.01,
) -> Disturbance:
    """Build a disturbance; scalars broadcast to all six axes."""
    per_axis = [
        jnp.broadcast_to(jnp.asarray(v, dtype=float), (6,))
        for v in (
            constant,
            pulse_amplitude,
            pulse_start,
            pulse_width,
            step_amplitude,
            step_time,
            sine_amplitude,
            sine_frequency,
            sine_phase,
            noise_std,
        )
    ]
    return Disturbance(*per_axis, jnp.asarray(noise_hold, dtype=float))


def on_axis(axis: str, **parts) -> dict:
    """Per-axis arrays with ``parts`` on one axis and zero elsewhere, for ``make_disturbance``."""
    index = AXES.index(axis)
    return {name: tuple(value if i == index else 0.0 for i in range(6)) for name, value in parts.items()}


def paper_group(group: int, axis: str = "x") -> Disturbance:
    """The paper's disturbance groups on one axis over the base (39): d1..d6, eqs. (40)-(45)."""
    parts = {
        1: {},
        2: dict(pulse_amplitude=1.0, pulse_start=20.0, pulse_width=2.0),
        3: dict(step_amplitude=5.0, step_time=20.0),
        4: dict(sine_amplitude=1.0, sine_frequency=1.0),
        5: dict(noise_std=1.0),
    }
    if group == 6:  # d6 = d2 + d3 + d4 + d5, eq. (45)
        chosen = {k: v for g in (2, 3, 4, 5) for k, v in parts[g].items()}
    else:
        chosen = parts[group]
    return make_disturbance(**on_axis(axis, **chosen)) if chosen else make_disturbance()


@jax.jit  # traced once and reused by every axis (see quadjax._trig)
def _axis_part(d: Disturbance, t: jnp.ndarray):
    """D(t) without the noise term on one axis (every field of ``d`` a scalar)."""
    in_pulse = (t >= d.pulse_start) & (t < d.pulse_start + d.pulse_width)
    return (
        d.constant
        + jnp.where(in_pulse, d.pulse_amplitude, 0.0)
        + jnp.where(t >= d.step_time, d.step_amplitude, 0.0)
        + d.sine_amplitude * _trig.sin(d.sine_frequency * t + d.sine_phase)
    )


def deterministic_part(disturbance: Disturbance, t: jnp.ndarray) -> jnp.ndarray:
    """D(t) without the noise term, (6,); axis by axis on scalars (see ``simulate``)."""
    return jnp.stack([_axis_part(axis, t) for axis in unstack(disturbance)])


def _steps_per_sample(hold: jnp.ndarray, dt: jnp.ndarray) -> jnp.ndarray:
    """The hold time of w(t) as a whole number of integration steps, round(hold / dt), at least one."""
    return jnp.maximum(jnp.round(hold / dt), 1.0).astype(jnp.int32)


def white_noise(key: jax.Array, step: jnp.ndarray, dt: jnp.ndarray, hold: jnp.ndarray) -> jnp.ndarray:
    """Sample-and-hold standard normal noise w(t), (6,), at the start of integration step ``step``.

    The hold interval is a whole number of steps, ``round(hold / dt)`` (at least one), and the
    sample of interval j comes from ``fold_in(key, j)``: the noise is a pure function of the key
    and the step index, so it is reproducible and needs no state in the scan carry.
    """
    interval = step // _steps_per_sample(hold, dt)
    return _random.normal(jax.random.fold_in(key, interval), 6, jnp.result_type(dt))  # jax.random.normal's numbers


def noise_period(disturbance: Disturbance, dt: jnp.ndarray) -> jnp.ndarray:
    """Steps per sample of w(t), ``round(noise_hold / dt)`` (at least one): w is redrawn at the
    steps that are multiples of it, and ``white_noise`` is constant in between."""
    return _steps_per_sample(disturbance.noise_hold, dt)


def has_noise(disturbance: Disturbance) -> jnp.ndarray:
    """True when some axis has a noise part (noise_std != 0)."""
    return jnp.any(disturbance.noise_std != 0.0)


def noise_changes(disturbance: Disturbance, step: jnp.ndarray, dt: jnp.ndarray) -> jnp.ndarray:
    """True when ``white_noise`` may differ from its value at the previous step and matters:
    ``step`` starts a hold interval and some axis has noise. At every other step the held
    sample can be reused; a simulator may skip the draw, which costs more than the rest of D."""
    return (step % noise_period(disturbance, dt) == 0) & has_noise(disturbance)


def disturbance_with_noise(disturbance: Disturbance, t: jnp.ndarray, noise: jnp.ndarray) -> jnp.ndarray:
    """Total disturbance D(t), (6,), given the held noise sample w (6,), eq. (40)-(45)."""
    axes = unstack(disturbance)
    return jnp.stack([_axis_part(axis, t) + axis.noise_std * w for axis, w in zip(axes, components(noise))])


def disturbance_at(disturbance: Disturbance, key: jax.Array, step: jnp.ndarray, dt: jnp.ndarray) -> jnp.ndarray:
    """Total disturbance D, (6,), held over integration step ``step`` (evaluated at t = step * dt)."""
    return disturbance_with_noise(disturbance, step * dt, white_noise(key, step, dt, disturbance.noise_hold))
