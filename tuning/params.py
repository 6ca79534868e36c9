"""Which gains are tuned, how they are reparametrised, and the bounds that keep them physical.

A ``ParamSpec`` is a tuple of ``Entry``: one gain family of ``quadjax.control.Gains`` (c_i, c_next,
lambda_i, lambda_next, gamma, beta, epsilon, k) on a group of axes that share one value (tied),
with bounds [low, high] and a transform between the gain g and the optimiser's coordinate u:

    log:     u = ln g,               g = exp(u)             (needs low > 0)
    linear:  u = (g - low) / scale,  g = low + scale u      (allows low = 0)

with scale = max(init - low, (high - low) / 10). Both make one learning rate meaningful for gains
of very different sizes (beta = 0.004 beside gamma = 50): a step of 0.1 in u is a 10 % change of
a log gain, or a tenth of a linear gain's initial size (or of a tenth of its range, if larger). Positivity and bounds are kept by projection: after every optimiser update u is clipped
to [u(low), u(high)] (projected gradient descent). Gains that no entry names keep their initial
values.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

from quadjax.control import Gains
from quadjax.disturbances import AXES  # noqa: F401 (tuning.config imports it from here)

TUNABLE = ("c_i", "c_next", "lambda_i", "lambda_next", "gamma", "beta", "epsilon", "k")
"""Gain families that may be tuned (``delta``, the boundary layer of eq. (20), stays fixed)."""
TRANSFORMS = ("log", "linear")


@dataclasses.dataclass(frozen=True)
class Entry:
    """One tuned value: ``name`` on ``axes`` (indices into x, y, z, phi, theta, psi), tied."""

    name: str
    axes: tuple
    low: float
    high: float
    init: float
    transform: str = "log"

    def __post_init__(self):
        if self.name not in TUNABLE:
            raise ValueError(f"{self.name!r} is not a tunable gain; tunable: {', '.join(TUNABLE)}")
        if self.transform not in TRANSFORMS:
            raise ValueError(f"transform must be one of {TRANSFORMS}, got {self.transform!r}")
        if not 0 <= self.low < self.high or (self.transform == "log" and self.low <= 0):
            raise ValueError(f"{self.label}: bounds must satisfy 0 {'<' if self.transform == 'log' else '<='} low < high")
        if not self.low <= self.init <= self.high:
            raise ValueError(f"{self.label}: initial value {self.init} outside the bounds [{self.low}, {self.high}]")

    @property
    def label(self) -> str:
        return f"{self.name}[{' '.join(AXES[i] for i in self.axes)}]"

    @property
    def scale(self) -> float:
        """Gain change per unit of u for a linear entry."""
        return max(self.init - self.low, (self.high - self.low) / 10.0)

    def to_u(self, g):
        if self.transform == "log":
            return jnp.log(g)
        return (g - self.low) / self.scale

    def to_gain(self, u):
        if self.transform == "log":
            return jnp.exp(u)
        return self.low + self.scale * u

    def u_bounds(self) -> tuple:
        if self.transform == "log":
            return math.log(self.low), math.log(self.high)
        return 0.0, (self.high - self.low) / self.scale


@dataclasses.dataclass(frozen=True)
class ParamSpec:
    """The tuned entries, in order: u has one coordinate per entry."""

    entries: tuple

    def __post_init__(self):
        if not self.entries:
            raise ValueError("at least one parameter must be tuned")
        seen = {}
        for e in self.entries:
            for a in e.axes:
                if (e.name, a) in seen:
                    raise ValueError(f"{e.name} on axis {AXES[a]} is tuned twice ({seen[(e.name, a)]} and {e.label})")
                seen[(e.name, a)] = e.label

    @property
    def size(self) -> int:
        return len(self.entries)

    @property
    def labels(self) -> tuple:
        return tuple(e.label for e in self.entries)

    def initial(self) -> jnp.ndarray:
        """u of the initial gains, (P,)."""
        return jnp.stack([e.to_u(jnp.asarray(e.init, dtype=float)) for e in self.entries])

    def lower(self) -> jnp.ndarray:
        return jnp.asarray([e.u_bounds()[0] for e in self.entries], dtype=float)

    def upper(self) -> jnp.ndarray:
        return jnp.asarray([e.u_bounds()[1] for e in self.entries], dtype=float)

    def project(self, u: jnp.ndarray) -> jnp.ndarray:
        """Clip u into the bounds (the projection step of projected gradient descent)."""
        return jnp.clip(u, self.lower(), self.upper())

    def values(self, u) -> jnp.ndarray:
        """The tuned gain values g, (P,)."""
        return jnp.stack([e.to_gain(u[n]) for n, e in enumerate(self.entries)])

    def to_gains(self, u, base: Gains) -> Gains:
        """``base`` with every tuned entry set from u (differentiable in u)."""
        fields = base._asdict()
        for n, e in enumerate(self.entries):
            value = e.to_gain(u[n])
            fields[e.name] = fields[e.name].at[np.asarray(e.axes)].set(value)
        return Gains(**fields)

    def within_bounds(self, u, rtol: float = 1e-6) -> bool:
        g = np.asarray(self.values(u))
        return all(e.low * (1 - rtol) <= v <= e.high * (1 + rtol) + rtol for e, v in zip(self.entries, g))
