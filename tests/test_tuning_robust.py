"""Robust tuning (tuning/uncertainty.py): a tuning job carrying a Monte Carlo study's random inputs.

Seed s of a robust job flies trial s of the study's draw; with every spread and noise at zero the
robust job is the nominal job to the bit; a seed's draw does not depend on where it sits in the
batch; bad blocks are refused before anything compiles.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadjax.config import ConfigError, load_toml
from tuning.config import parse_tuning
from tuning.job import Problem
from tuning.uncertainty import MAX_ROBUST_SEED

from tuning_helpers import tiny_table

STUDY = "configs/studies/hover_d6_distribution.toml"
SEEDS = jnp.asarray([0, 1], jnp.uint32)  # the shape of the tiny job's validation: the nominal evaluation is test_tuning_job's program


def study_blocks() -> dict:
    table = load_toml(STUDY)
    return {k: table[k] for k in ("uncertainty", "disturbance", "wind", "sensors")}


def test_seed_s_flies_trial_s_of_the_study_draw():
    """The draws of a robust job are the study's trials: seed s = trial s of a study with the same
    blocks and sampling.seed (vehicle, disturbance parts, initial offsets, wind, sensors)."""
    import dataclasses

    from quadjax.montecarlo import draw_trials, load_study
    from tuning.uncertainty import draw

    cfg = parse_tuning(tiny_table(**study_blocks(), sampling={"seed": 7}))
    seeds = (*cfg.train_seeds, *cfg.validation_seeds, *cfg.test_seeds)
    draws = draw(cfg.random_inputs, cfg.scenario_names, seeds)
    study = dataclasses.replace(load_study(STUDY), seed=7, trials=max(seeds) + 1)
    trials = draw_trials(study)
    rows = np.asarray(sorted(set(seeds)))
    np.testing.assert_array_equal(np.asarray(draws.seeds), rows)
    expected = {
        "vehicle": trials.vehicles, "disturbance": trials.disturbance, "effects": trials.effects,
        "initial_position": trials.initial_position, "initial_velocity": trials.initial_velocity,
    }
    for name, tree in expected.items():
        got = getattr(draws.table, name)
        for a, b in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(tree)):
            np.testing.assert_allclose(np.asarray(a)[0], np.asarray(b)[0][rows].astype(np.asarray(a).dtype), rtol=1e-7)
    assert np.ptp(np.asarray(draws.table.vehicle.mass)) > 0  # the spread is drawn, not nominal


def test_zero_uncertainty_is_the_nominal_job_to_the_bit():
    """Robust blocks whose spreads and noise are all zero (the sensors, hence the effects, compiled
    in) fly the nominal job's rollouts exactly: every metric of the trajectory (errors, effort,
    tilt, peak command, saturation, divergence) is the same to the bit. The actuator penalty, a
    per-step function of the commanded rotor speeds that only the metrics compute, is fused
    differently in the two programs and rounds its last bit differently (1 ulp of 11 here, since
    the delay line of session 16), so it, the objective and the loss agree to float32 rounding.
    Real spreads change them."""
    nominal = Problem(parse_tuning(tiny_table()))
    zero = Problem(parse_tuning(tiny_table(uncertainty={"mass": 0.0}, sensors={"position_std": 0.0})))
    assert zero.eval_options.effects.sensors and not nominal.eval_options.effects.sensors
    u = jnp.asarray(nominal.spec.initial())
    loss0, per0 = nominal.evaluate(u, SEEDS)
    loss1, per1 = zero.evaluate(u, SEEDS)
    rounding = {"actuator", "objective"}
    for name in per0:
        if name not in rounding:
            np.testing.assert_array_equal(np.asarray(per1[name]), np.asarray(per0[name]), err_msg=name)
    for name in rounding:
        np.testing.assert_allclose(np.asarray(per1[name]), np.asarray(per0[name]), rtol=4e-7, atol=0, err_msg=name)
    np.testing.assert_allclose(float(loss1), float(loss0), rtol=4e-7, atol=0)
    spread = Problem(parse_tuning(tiny_table(uncertainty={"mass": 10.0, "inertia": 10.0}, sensors={"position_std": 0.0})))
    loss2, per2 = spread.evaluate(u, SEEDS)
    assert np.all(np.asarray(per2["objective"]) != np.asarray(per0["objective"]))

    # A seed keeps its own vehicle wherever it sits in the batch.
    reversed_loss, reversed_per = spread.evaluate(u, SEEDS[::-1])
    np.testing.assert_allclose(np.asarray(reversed_per["objective"])[..., ::-1], np.asarray(per2["objective"]), rtol=1e-6)
    # Seeds that were never drawn are refused before the call.
    with pytest.raises(ValueError, match="not drawn"):
        spread.evaluate(u, jnp.asarray([5, 6, 7, 8], jnp.uint32))


@pytest.mark.parametrize("change, match", [
    ({"sampling": {"seed": 1}}, "sampling.seed seeds the draws of a robust job"),
    ({"sampling": {"trials": 10}, "sensors": {"position_std": 0.01}}, "sampling.trials"),
    ({"uncertainty": {"mass": 10, "colour": 1}}, "uncertainty.*colour"),
    ({"uncertainty": {"mass": 100}}, "uncertainty.mass"),
    ({"sensors": {"delay_steps": -1}}, "sensors.delay_steps"),
    ({"wind": {"turbulence": "hurricane"}}, "wind.turbulence"),
    ({"actuators": {"motor_time_constant": 0.02}}, "actuators"),
    ({"sensors": {"position_std": 0.01}, "seeds": {"test": {"first": MAX_ROBUST_SEED, "count": 2}}}, "robust job's seeds"),
])
def test_bad_robust_blocks_are_refused_by_name(change, match):
    with pytest.raises(ConfigError, match=match):
        parse_tuning(tiny_table(**change))


def test_report_rows_fly_the_draws_of_the_test_seeds():
    """A robust job's report adds its initial and tuned gains under its own draws on every test seed:
    the numbers of ``Problem.evaluate`` on those seeds (the vmapped evaluation equals the single one)."""
    from tuning.report import UNCERTAIN_MODEL, summarise, uncertain_rows

    # A 45-deg tilt cap: with the tiny job's 60 the rotors saturate for longer and the two programs'
    # rounding differences grow chaotically (0.4 % seen).
    cfg = parse_tuning(tiny_table(uncertainty={"mass": 10.0, "inertia": 10.0}, sensors={"position_std": 0.0},
                                  limits={"tilt_deg": 45.0}))
    u = jnp.asarray(cfg.spec.initial()) * 1.1
    rows = uncertain_rows(cfg, u)
    assert [(r["gains"], r["model"], r["scenario"]) for r in rows] == [
        ("initial", UNCERTAIN_MODEL, "hover_d6"), ("tuned", UNCERTAIN_MODEL, "hover_d6")]
    _, per = Problem(cfg).evaluate(u, jnp.asarray(cfg.test_seeds, jnp.uint32))
    expected = summarise({k: np.asarray(v)[0] for k, v in per.items()})
    assert rows[1]["seeds"] == len(cfg.test_seeds)
    for key in ("mse_x", "objective", "peak_command_speed", "peak_tilt"):
        # Two compiled programs (vmapped over candidates, and not): float32 rounding differs (1.6e-5 seen).
        np.testing.assert_allclose(rows[1][key], expected[key], rtol=1e-4)
