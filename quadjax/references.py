"""Reference trajectories: the hover step, the ellipse (47) and the spiral (48), all analytic.

Every paper reference is one family, per axis of (x, y, z, psi):

    r(t) = offset + amplitude * sin(frequency * t + phase) + rate * t

hover to (1, 0, 0) is ``offset = (1, 0, 0, 0)``; the ellipse and spiral set amplitudes and
phases. Because the family is one pytree of arrays, scenarios with different references batch
under ``vmap`` without recompiling.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from quadjax import _trig
from quadjax.tree import unstack


class Reference(NamedTuple):
    """Parameters of a reference for x, y, z (m) and psi (rad); each field has shape (4,)."""

    offset: jnp.ndarray  # m (rad for psi)
    amplitude: jnp.ndarray  # m (rad for psi)
    frequency: jnp.ndarray  # rad/s
    phase: jnp.ndarray  # rad
    rate: jnp.ndarray  # m/s (rad/s for psi)


class ReferenceSample(NamedTuple):
    """Reference position, velocity and acceleration at one instant; each (4,) for x, y, z, psi."""

    position: jnp.ndarray
    velocity: jnp.ndarray
    acceleration: jnp.ndarray


@jax.jit  # traced once and reused by every axis (see quadjax._trig)
def _axis_at(offset, amplitude, frequency, phase, rate, t):
    """r(t), r_dot(t), r_ddot(t) of one axis of the family in the module docstring."""
    sine, cosine = _trig.sincos(frequency * t + phase)
    position = offset + amplitude * sine + rate * t
    velocity = amplitude * frequency * cosine + rate
    acceleration = -amplitude * frequency * frequency * sine
    # Every axis law reads these; stored once, not recomputed in each (see _trig.stored).
    return tuple(_trig.stored(v) for v in (position, velocity, acceleration))


def reference_at(reference: Reference, t: jnp.ndarray) -> ReferenceSample:
    """Evaluate the reference and its first two time derivatives analytically at time t (s).

    Axis by axis on scalars, assembled once: under ``vmap`` nothing is then computed on a
    (batch, 4) block (see ``simulate``).
    """
    axes = [_axis_at(*axis, t) for axis in unstack(reference)]
    return ReferenceSample(*(jnp.stack(values) for values in zip(*axes)))


def _reference(offset=(0.0,) * 4, amplitude=(0.0,) * 4, frequency=(0.0,) * 4, phase=(0.0,) * 4, rate=(0.0,) * 4):
    return Reference(*(jnp.asarray(v, dtype=float) for v in (offset, amplitude, frequency, phase, rate)))


def hover(target=(1.0, 0.0, 0.0), yaw: float = 0.0) -> Reference:
    """Constant set point: the paper's hover from the origin to (1, 0, 0), Sec. IV-A."""
    return _reference(offset=(*target, yaw))


def ellipse() -> Reference:
    """Eq. (47): x = 5 sin(0.2 t), y = cos(0.2 t), z = cos(0.2 t), psi = 0."""
    half_pi = jnp.pi / 2
    return _reference(amplitude=(5.0, 1.0, 1.0, 0.0), frequency=(0.2, 0.2, 0.2, 0.0), phase=(0.0, half_pi, half_pi, 0.0))


def spiral() -> Reference:
    """Eq. (48): x = 5 sin(0.2 t), y = cos(0.2 t), z = 0.2 t, psi = 0."""
    half_pi = jnp.pi / 2
    return _reference(
        amplitude=(5.0, 1.0, 0.0, 0.0), frequency=(0.2, 0.2, 0.0, 0.0), phase=(0.0, half_pi, 0.0, 0.0), rate=(0.0, 0.0, 0.2, 0.0)
    )
