"""The fly-away rule: a rollout whose position error exceeds ``divergence_position_error`` is diverged.

A finite, upright rollout that drifts away (the issue saw 2 km at 76 deg) used to pass as flown and
put its MSE into means. Here: an AIBC x loop with (almost) no feedback and no adaptation, pushed by
the constant D_x = 5 m/s^2 of eq. (39), leaves its 1 m setpoint; past 10 m from it the default rule
flags it and freezes its metrics, while a huge bound lets the same rollout run on unflagged.
"""

import jax.numpy as jnp
import numpy as np
import pytest

import quadjax as q
from quadjax.config import load_preset, load_scenario
from quadjax.config.blocks import parse_limits
from quadjax.errors import ConfigError
from quadjax.rollout import DIVERGENCE_POSITION_ERROR
from quadjax.tree import stack


def _drifting_gains() -> q.Gains:
    fields = load_preset("AIBC", "hover")._asdict()
    for name, value in (("c_i", 1e-3), ("lambda_i", 0.0), ("gamma", 0.0), ("c_next", 1e-3)):
        fields[name] = fields[name].at[0].set(value)
    return q.Gains(**fields)


def _run(bound: float, mse=(0.0, 4.0)):
    options = q.SimulationOptions(n_steps=4000, divergence_position_error=bound)
    metrics, _ = q.simulate_batch(stack([_drifting_gains()]), stack([load_scenario("hover_d1").scenario]), jnp.arange(1),
                                  q.PAPER_VEHICLE, q.PAPER_VEHICLE, q.make_timing(horizon=4.0, mse=mse), options)
    return {k: float(np.asarray(v).ravel()[0]) for k, v in metrics.items()}


def test_a_fly_away_rollout_is_flagged():
    assert DIVERGENCE_POSITION_ERROR == 10.0
    flagged = _run(DIVERGENCE_POSITION_ERROR)
    compiled = q.simulate_batch._cache_size()
    free = _run(1e6)
    assert q.simulate_batch._cache_size() == compiled, "the bound is traced: one program flies both"
    # Without the rule the rollout is finite and upright, and ends more than 10 m from its setpoint.
    assert not free["diverged"] and free["max_error_x"] > 10.0 and free["peak_tilt"] < 60.0
    # With it: flagged when the error passes 10 m (about 2.8 s in), frozen at its last state within the bound.
    assert flagged["diverged"] and 2.0 < flagged["divergence_time"] < 3.5
    assert flagged["max_error_x"] <= 10.0 < free["max_error_x"]
    assert flagged["mse_x"] < free["mse_x"]


def test_the_rule_changes_nothing_before_the_flag():
    # The MSE over (0, 2) s, before the drift reaches 10 m, is the same with and without the rule.
    a, b = _run(DIVERGENCE_POSITION_ERROR, mse=(0.0, 2.0)), _run(1e6, mse=(0.0, 2.0))
    assert a["mse_x"] == b["mse_x"] > 1.0


@pytest.mark.parametrize("value", [0.0, -1.0, float("inf"), "far", True])
def test_a_bad_bound_is_refused(value):
    with pytest.raises(ConfigError, match="limits.divergence_position_error"):
        parse_limits({"limits": {"divergence_position_error": value}})
    with pytest.raises(ValueError, match="divergence_position_error"):
        q.SimulationOptions(divergence_position_error=value)


def test_every_config_kind_reads_the_bound():
    from pathlib import Path

    from quadjax.config import load_toml, parse_simulate
    from quadjax.montecarlo.spec import parse_study
    from quadjax.sweep import parse_sweep
    from tuning.config import parse_tuning

    root = Path(__file__).parent.parent / "configs"
    with_bound = lambda table: {**table, "limits": {**table.get("limits", {}), "divergence_position_error": 25.0}}
    assert parse_limits({}).divergence_position_error == DIVERGENCE_POSITION_ERROR
    simulate = {"controller": {"preset": "IAIBSMC"}, "scenario": "hover_d1"}
    assert parse_simulate(simulate).options.divergence_position_error == DIVERGENCE_POSITION_ERROR
    assert parse_simulate(with_bound(simulate)).options.divergence_position_error == 25.0
    sweep = load_toml(root / "sweeps" / "iaibsmc_hover_eps_k.toml")
    assert parse_sweep(with_bound(sweep)).options.divergence_position_error == 25.0
    study = load_toml(root / "studies" / "hover_d6_distribution.toml")
    assert parse_study(with_bound(study)).options.divergence_position_error == 25.0
    tune = parse_tuning(with_bound(load_toml(root / "tuning" / "iaibsmc_hover_d6.toml")))
    assert tune.divergence_position_error == 25.0
