"""Tuning configs: the default job's limits, and bad input rejected with the field named, before anything compiles."""

from __future__ import annotations

import copy
import math
import tomllib
from pathlib import Path

import pytest

from quadjax.config import ConfigError
from tuning import job as job_module
from tuning.config import load_tuning, parse_tuning

ROOT = Path(__file__).resolve().parent.parent
DEFAULT = ROOT / "configs" / "tuning" / "iaibsmc_hover_d6.toml"


def default_table() -> dict:
    return tomllib.loads(DEFAULT.read_text())


def test_default_job_matches_the_issue():
    cfg = load_tuning(DEFAULT)
    assert cfg.label.startswith("IAIBSMC")
    assert cfg.scenario_names == ("hover_d6",)
    assert len(cfg.train_seeds) == 64 and len(cfg.test_seeds) == 256
    assert not set(cfg.train_seeds) & set(cfg.test_seeds) and not set(cfg.validation_seeds) & set(cfg.train_seeds)
    opts = cfg.controller_options
    hover_speed = math.sqrt(0.75 * 9.8 / (4 * 7.5e-7))  # m g / (4 k_t), Table I
    assert cfg.rotor_limits is not None and hover_speed < cfg.rotor_limits[1] < 2 * hover_speed
    assert math.degrees(opts.tilt_limit) < 90.0
    assert cfg.terms.actuator_weight > 0 and cfg.terms.tilt_weight > 0
    # Fewer training rollouts than the issue's hand-narrowed Sobol search used (25,360).
    assert cfg.optimizer.steps * cfg.optimizer.population * cfg.batch < 25_360
    assert cfg.optimizer.search_dt >= cfg.dt
    # Every tuned gain starts inside its bounds at its Table II value.
    assert cfg.spec.within_bounds(cfg.spec.initial())


def bad(mutate):
    table = default_table()
    mutate(table)
    return table


CASES = {
    "unknown parameter": (lambda t: t["parameters"].update({"kappa": {"bounds": [0.1, 1.0]}}), "parameters.kappa"),
    "delta is not tunable": (lambda t: t["parameters"].update({"delta": {"bounds": [0.01, 1.0]}}), "parameters.delta"),
    "bounds exclude the initial value": (lambda t: t["parameters"]["gamma"].update({"bounds": [60.0, 500.0]}), "parameters.gamma.bounds"),
    "bounds reversed": (lambda t: t["parameters"]["k"].update({"bounds": [10.0, 1.0]}), "parameters.k.bounds"),
    "bounds beyond float32": (lambda t: t["parameters"]["k"].update({"bounds": [0.1, 1e39]}), "parameters.k.bounds must be [low, high] (two finite numbers within float32"),
    "init beyond float32": (lambda t: t["parameters"]["k"].update({"init": 1e39}), "parameters.k.init"),
    "log transform at zero": (lambda t: t["parameters"]["epsilon"].update({"transform": "log"}), "parameters.epsilon.bounds"),
    "learning rate zero": (lambda t: t["optimizer"].update({"learning_rate": 0.0}), "optimizer.learning_rate"),
    "learning rate negative": (lambda t: t["optimizer"].update({"learning_rate": -0.1}), "optimizer.learning_rate"),
    "zero training seeds": (lambda t: t["seeds"].update({"train": {"first": 0, "count": 0}}), "seeds.train"),
    "empty training list": (lambda t: t["seeds"].update({"train": []}), "seeds.train"),
    "validation overlaps training": (lambda t: t["seeds"].update({"validation": {"first": 60, "count": 8}}), "seeds.validation overlaps seeds.train"),
    "test overlaps training": (lambda t: t["seeds"].update({"test": [3, 100000]}), "seeds.test overlaps seeds.train"),
    "batch larger than the training set": (lambda t: t["seeds"].update({"batch": 65}), "seeds.batch"),
    "unknown axis": (lambda t: t["parameters"]["c_i"].update({"axes": ["x w"]}), "parameters.c_i.axes"),
    "tied axes with different initial values": (lambda t: t["parameters"]["k"].update({"axes": ["x z"]}), "parameters.k.axes"),
    "unknown optimizer": (lambda t: t["optimizer"].update({"name": "newton"}), "optimizer.name"),
    "unknown loss key": (lambda t: t["loss"].update({"mse_weigth": 1.0}), "loss.mse_weigth"),
    "unknown scenario": (lambda t: t.update({"scenario": ["hover_d7"]}), 'scenario: unknown scenario "hover_d7"'),
    "weight of a scenario the job does not run": (lambda t: t["loss"].update({"scenario_weights": {"hover_d1": 1.0}}),
                                                  "loss.scenario_weights.hover_d1"),
    "loss.scenarios of the old dialect": (lambda t: t["loss"].update({"scenarios": {"hover_d6": 1.0}}), "loss.scenario_weights"),
    "window past the horizon": (lambda t: t["integration"].update({"horizon": 25.0}), "metrics.mse_window"),
    "cvar above one": (lambda t: t["loss"].update({"cvar": 1.5}), "loss.cvar"),
    "actuator penalty without limits": (lambda t: [t["limits"].pop(k) for k in ("rotor_speed_min", "rotor_speed_max")],
                                        "loss.actuator_weight"),
    "segment in forward mode": (lambda t: t["gradient"].update({"segment": 100}), "gradient.segment"),
    "search_dt below dt": (lambda t: t["optimizer"].update({"search_dt": 0.0005}), "optimizer.search_dt (0.0005 s) must be >= integration.dt"),
    "search_dt negative": (lambda t: t["optimizer"].update({"search_dt": -0.002}), "optimizer.search_dt"),
    "search_dt not dividing the horizon": (lambda t: t["optimizer"].update({"search_dt": 0.007}), "optimizer.search_dt (0.007 s), the search's integration.dt: integration.horizon (30.0 s) must be a whole number of steps"),
    "search_dt against the noise hold": (lambda t: t["optimizer"].update({"search_dt": 0.003}), "optimizer.search_dt (0.003 s), the search's integration.dt: scenarios/hover_d6.disturbance.noise_hold"),
    "search_dt on a population job": (lambda t: t.update({"optimizer": {"method": "population", "search_dt": 0.002}}),
                                      "optimizer.search_dt applies to method"),
}


@pytest.mark.parametrize("case", list(CASES), ids=list(CASES))
def test_bad_input_names_the_field(case):
    mutate, field = CASES[case]
    with pytest.raises(ConfigError) as info:
        parse_tuning(bad(mutate), "bad")
    assert field in str(info.value)


def test_bad_input_fails_before_anything_compiles(tmp_path, monkeypatch):
    """The CLI path parses and validates first: the Problem (where the jitted functions live) is never built."""

    def no_problem(*args, **kwargs):
        raise AssertionError("a Problem was built for an invalid config")

    import tuning.search

    monkeypatch.setattr(job_module, "Problem", no_problem)
    monkeypatch.setattr(tuning.search, "Problem", no_problem)  # the default job's method (cmaes) builds it there
    text = DEFAULT.read_text().replace("sigma = 0.3", "sigma = -0.3")
    assert text != DEFAULT.read_text()  # the mutation applies (else this would run the whole default job)
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match="optimizer.sigma"):
        job_module.run_config(path, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_cli_reports_the_field_and_exits_2(tmp_path, capsys):
    from quadjax.cli import EXIT_CONFIG_ERROR, main

    table = default_table()
    text = DEFAULT.read_text().replace("train = { first = 0, count = 64 }", "train = { first = 0, count = 0 }")
    assert text != DEFAULT.read_text()
    path = tmp_path / "zero.toml"
    path.write_text(text)
    assert main(["tune", str(path), "--out", str(tmp_path / "out")]) == EXIT_CONFIG_ERROR
    assert "seeds.train" in capsys.readouterr().err
    assert table["seeds"]["train"]["count"] == 64  # the default config itself is untouched


def test_explicit_init_and_groups():
    table = default_table()
    table["parameters"] = {"k": {"axes": ["x y", "z"], "bounds": [0.1, 50.0], "init": [2.0, 10.0]},
                           "beta": {"axes": "per_axis", "bounds": [1e-4, 1.0]}}
    cfg = parse_tuning(copy.deepcopy(table), "init")
    assert cfg.spec.labels == ("k[x y]", "k[z]", *(f"beta[{a}]" for a in ("x", "y", "z", "phi", "theta", "psi")))
    assert [e.init for e in cfg.spec.entries[:2]] == [2.0, 10.0]
    table["parameters"]["k"]["init"] = [2.0, 60.0]
    with pytest.raises(ConfigError, match=r"parameters\.k\.bounds .* exclude the initial value 60"):
        parse_tuning(table, "init")
