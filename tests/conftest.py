"""Shared helpers for the mathematical tests: tolerant pytree comparison, presets, short timings.

Compilation dominates the cost of these tests (a rollout compiles in a few seconds, then runs a
2 s horizon in milliseconds), so the helpers keep static settings few and shared: one jitted
``rollout`` for every file, and short horizons built by ``short_run``.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest

import quadjax as q
from quadjax import tree as _tree
from quadjax.config import load_preset, load_scenario
from quadjax.tree import index  # noqa: F401 (used by the tests)

PRESETS = ("AIBC", "IAIBC", "IAIIBC", "IAIBSMC")
"""The four controllers of Table II, in the paper's order."""

jit_rollout = jax.jit(q.rollout, static_argnames=("options",))
"""``rollout`` jitted once for the whole session, so files that share options share compilations."""


def stack(*trees):
    """Stack pytrees of identical structure along a new leading axis."""
    return _tree.stack(trees)


def tree_allclose(a, b, rtol: float = 1e-6, atol: float = 1e-6) -> bool:
    """True when ``a`` and ``b`` have the same structure and every pair of leaves is allclose."""
    leaves_a, tree_a = jax.tree_util.tree_flatten(a)
    leaves_b, tree_b = jax.tree_util.tree_flatten(b)
    if tree_a != tree_b:
        return False
    return all(
        np.shape(x) == np.shape(y) and np.allclose(np.asarray(x, float), np.asarray(y, float), rtol=rtol, atol=atol)
        for x, y in zip(leaves_a, leaves_b)
    )


def assert_tree_allclose(a, b, rtol: float = 1e-6, atol: float = 1e-6) -> None:
    """Like ``tree_allclose`` but names the first leaf that differs and by how much."""
    leaves_a, tree_a = jax.tree_util.tree_flatten_with_path(a)[0], jax.tree_util.tree_structure(a)
    leaves_b, tree_b = jax.tree_util.tree_flatten_with_path(b)[0], jax.tree_util.tree_structure(b)
    assert tree_a == tree_b, f"different structures: {tree_a} vs {tree_b}"
    for (path, x), (_, y) in zip(leaves_a, leaves_b):
        x, y = np.asarray(x, float), np.asarray(y, float)
        assert x.shape == y.shape, f"{jax.tree_util.keystr(path)}: shapes {x.shape} vs {y.shape}"
        if not np.allclose(x, y, rtol=rtol, atol=atol):
            worst = np.max(np.abs(x - y))
            raise AssertionError(f"{jax.tree_util.keystr(path)}: max |a - b| = {worst:.3g} (rtol={rtol}, atol={atol})")


def preset(controller: str, column: str = "hover") -> q.Gains:
    """Table II gains from ``configs/presets`` (loaded in the current float precision)."""
    return load_preset(controller, column)


def scenario(name: str) -> q.Scenario:
    """A named scenario from ``configs/scenarios`` (loaded in the current float precision)."""
    return load_scenario(name).scenario


def short_run(horizon: float, dt: float = 1e-3, save_every: int = 0, mse=None, **controller):
    """(Timing, SimulationOptions) for a short rollout; metric windows default to the horizon.

    The MSE window defaults to the second half of the horizon; ``controller`` goes to
    ``ControllerOptions``.
    """
    n_steps = int(round(horizon / dt))
    timing = q.make_timing(dt=dt, mse=mse if mse is not None else (horizon / 2, horizon), horizon=horizon)
    options = q.SimulationOptions(n_steps=n_steps, save_every=save_every, controller=q.ControllerOptions(**controller))
    return timing, options


def as_floats(metrics: dict) -> dict:
    """Metrics as Python floats (booleans become 0.0 / 1.0)."""
    return {k: float(np.asarray(v)) for k, v in metrics.items()}


@pytest.fixture
def x64():
    """Run the test body with float64 enabled; the previous setting is restored afterwards."""
    with jax.enable_x64(True):
        yield


@pytest.fixture
def rng():
    """A seeded NumPy generator, so random inputs are reproducible."""
    return np.random.default_rng(20240613)


class CompileCounter:
    """Counts XLA compilations (jax.monitoring backend-compile events) while active."""

    def __init__(self):
        self.names = []

    def __call__(self, event, duration, **kwargs):
        if event == "/jax/core/compile/backend_compile_duration":
            self.names.append(kwargs.get("fun_name", "?"))

    def __enter__(self):
        jax.monitoring.register_event_duration_secs_listener(self)
        return self

    def __exit__(self, *exc):
        jax.monitoring.unregister_event_duration_listener(self)
