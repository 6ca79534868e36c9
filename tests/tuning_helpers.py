"""A tiny tuning job for the tests: the default job (configs/tuning/iaibsmc_hover_d6.toml) on hover_d6
over a fraction of a second, three gains. Notebook 03 runs the same job at its small size, so that
its programs are the ones these tests compile (the compilation cache shares them)."""

from __future__ import annotations

import copy

from quadjax.io import toml_text

TINY = {
    "description": "tiny test job",
    "controller": {"preset": "IAIBSMC", "column": "hover"},
    "scenario": ["hover_d6"],
    "limits": {"rotor_speed_max": 2711.0, "tilt_deg": 60.0},
    "integration": {"horizon": 0.3},
    "metrics": {"mse_window": [0.15, 0.3]},
    "parameters": {
        "gamma": {"axes": ["x y"], "bounds": [1.0, 500.0]},
        "epsilon": {"axes": ["x y"], "bounds": [0.0, 10.0]},
        "k": {"axes": ["phi theta"], "bounds": [0.5, 100.0]},
    },
    "loss": {"scenario_weights": {"hover_d6": 1.0}, "actuator_weight": 1.0, "tilt_weight": 1.0, "train_saturation": False},
    "seeds": {"train": {"first": 0, "count": 4}, "validation": {"first": 100, "count": 2},
              "test": {"first": 1000, "count": 2}, "batch": 2},
    "optimizer": {"learning_rate": 0.05, "steps": 6, "validate_every": 2},
    "checkpoint": {"every": 2},
    "report": {"enabled": False},
}


def tiny_table(**sections) -> dict:
    """TINY with some sections updated, e.g. tiny_table(optimizer={"steps": 3})."""
    table = copy.deepcopy(TINY)
    for name, values in sections.items():
        if isinstance(values, dict) and name in table and name != "parameters":
            table[name].update(values)
        else:
            table[name] = values
    return table


def write_tiny_toml(path, **sections):
    """``tiny_table(**sections)`` written as a tune config file at ``path``; returns the path."""
    path.write_text(toml_text(tiny_table(**sections)))
    return path
