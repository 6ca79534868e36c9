"""The simulate config (``configs/simulate/*.toml``): one controller, one scenario, one seed."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from quadjax.config.blocks import (
    apply_limits, vehicle_with_limits, check_scenario_holds, check_top, parse_controller, parse_integration, parse_limits, parse_metrics,
    parse_options, parse_output, parse_scenarios, parse_seeds,
)
from quadjax.config.library import Gains, ScenarioSpec
from quadjax.config.readers import load_toml
from quadjax.effects import EffectOptions
from quadjax.params import PAPER_VEHICLE, Vehicle
from quadjax.simulate import SimulationOptions, Timing, make_timing

SIMULATE_KEYS = ("controller", "scenario", "seeds", "integration", "options", "limits", "metrics", "output")


@dataclasses.dataclass(frozen=True)
class Experiment:
    """Everything one ``quadjax simulate`` run needs, validated."""

    label: str
    gains: Gains
    scenario: ScenarioSpec
    seed: int
    timing: Timing
    options: SimulationOptions
    output_dir: Path
    vehicle: Vehicle = PAPER_VEHICLE  # the simulated vehicle, with its rotor limits (the controller's model is Table I)


def parse_simulate(table: dict, base_dir: Path = Path(".")) -> Experiment:
    check_top(table, SIMULATE_KEYS, "simulate", required=("controller", "scenario"))
    controllers = parse_controller(table, "simulate", base_dir)
    (spec,) = parse_scenarios(table, "simulate")
    (seed,) = parse_seeds(table, "simulate", 1)
    integ = parse_integration(table, "simulate", spec.horizon)
    check_scenario_holds([spec], integ.dt)
    windows, step_axis = parse_metrics(table, spec.metrics, integ.horizon, dt=integ.dt)
    out_dir = parse_output(table, "out/simulate")
    limits = parse_limits(table)
    controller, rotor_speed = apply_limits(parse_options(table), limits)
    return Experiment(
        label=controllers.labels[0],
        gains=controllers.gains[0],
        scenario=spec,
        seed=seed,
        timing=make_timing(integ.dt, **windows, horizon=integ.horizon),
        options=SimulationOptions(n_steps=integ.n_steps, save_every=integ.save_every, step_axis=step_axis, controller=controller,
                                  effects=EffectOptions(rotors=rotor_speed is not None),
                                  divergence_position_error=limits.divergence_position_error),
        output_dir=out_dir,
        vehicle=vehicle_with_limits(rotor_speed),
    )


def load_simulate(path) -> Experiment:
    path = Path(path)
    return parse_simulate(load_toml(path), path.parent)
