"""The effects beyond the paper's model (``quadjax.effects``) inside the closed loop.

A batch of short hover_d6 rollouts whose per-rollout ``Effects`` differ runs in two compiled
programs, one with the upstream effects (wind, sensors with a 6-step delay line) and one with
every effect (adding the rotor chain and motor lag), and in the nominal program. Checks:

- neutral effects (no wind, drag 0, zero noise, delay 0) give the nominal rollout bit for bit,
  although wind and sensors are compiled in;
- with the rotor chain compiled in, neutral effects give the applied inputs equal to the commanded
  ones bit for bit inside the program (a 0 % efficiency loss changes nothing), and the nominal
  rollout to float32 rounding: XLA fuses the controller differently once its output feeds the
  chain, and its multiply-add contractions then round a few last bits differently (about 1e-6
  relative); a 30 % loss changes the rollout by far more;
- the delay line shifts the measured signal by exactly k steps (k = 0 .. max_delay), and the
  controller sees the true state at delay 0 and zero noise;
- the rotor chain applies the true vehicle's k_t; saturation and the motor lag act as specified;
- wind through drag is c (v_air - v) / m, and over a step the drag passes through c v_air / m of
  the filters solved exactly at the step's start, midpoint and end.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import quadjax as q
from quadjax import effects as fx
from quadjax.dynamics import PlantState, inputs_from_rotor_speeds_squared, rotor_speeds_squared
from quadjax.params import PAPER_VEHICLE
from quadjax.simulate import simulate_rollouts

from conftest import preset, scenario, stack

HORIZON = 0.4
UPSTREAM = fx.EffectOptions(wind=True, sensors=True, max_delay=6)
ALL_ON = fx.EffectOptions(wind=True, rotors=True, motor_lag=True, sensors=True, max_delay=6)


def short(effects):
    n = int(round(HORIZON / 1e-3))
    timing = q.make_timing(dt=1e-3, mse=(0.2, HORIZON), step=(0.0, HORIZON), horizon=HORIZON)
    return timing, q.SimulationOptions(n_steps=n, effects=effects)


def batch(effects_list, vehicle=PAPER_VEHICLE, controller="IAIBSMC", name="hover_d6"):
    n = len(effects_list)
    rep = lambda tree: jax.tree_util.tree_map(lambda x: jnp.stack([jnp.asarray(x, float)] * n), tree)
    effects = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *effects_list)
    return rep(preset(controller)), rep(scenario(name)), jnp.zeros(n, jnp.int32), rep(vehicle), rep(PAPER_VEHICLE), effects  # one seed: the same d5 noise


NEUTRAL = fx.no_effects()
CASES = {
    "neutral": NEUTRAL,
    "loss 0 on rotor 2": NEUTRAL._replace(rotor_efficiency=jnp.asarray([1.0, 1.0, 1.0, 1.0]), fault_time=jnp.asarray(0.1)),
    "loss 30 % on rotor 2": NEUTRAL._replace(rotor_efficiency=jnp.asarray([1.0, 0.7, 1.0, 1.0]), fault_time=jnp.asarray(0.1)),
    "delay 3": NEUTRAL._replace(delay=jnp.asarray(3, jnp.int32)),
    "sensor noise": NEUTRAL._replace(sensor_std=jnp.full(12, 1e-3)),
    "wind": NEUTRAL._replace(wind_mean=jnp.asarray([5.0, 0.0, 0.0]), wind_sigma=jnp.asarray([1.0, 1.0, 0.5]),
                             wind_time=jnp.asarray([2.0, 2.0, 0.5]), drag=jnp.asarray(0.3)),
    "lag": NEUTRAL._replace(motor_time_constant=jnp.asarray(0.02)),
}
NAMES = list(CASES)


@pytest.fixture(scope="module")
def runs():
    """Metrics of the CASES batch: {"nominal", "upstream", "all"} -> {metric: (n,) array}."""
    inputs = batch(list(CASES.values()))
    timing, nominal_options = short(fx.EffectOptions())
    out = {"nominal": simulate_rollouts(*inputs[:5], timing, nominal_options)[0]}
    for name, effects in (("upstream", UPSTREAM), ("all", ALL_ON)):
        out[name] = simulate_rollouts(*inputs[:5], timing, short(effects)[1], inputs[5])[0]
    return {k: {m: np.asarray(v) for m, v in metrics.items()} for k, metrics in out.items()}


def test_neutral_upstream_effects_equal_the_nominal_rollout_exactly(runs):
    i = NAMES.index("neutral")
    for metric in q.METRIC_NAMES:
        assert runs["upstream"][metric][i] == runs["nominal"][metric][i], metric
    assert not runs["nominal"]["diverged"].any()


def test_zero_efficiency_loss_changes_nothing(runs):
    nominal, effects = runs["nominal"], runs["all"]
    healthy, zero_loss, loss = (NAMES.index(n) for n in ("neutral", "loss 0 on rotor 2", "loss 30 % on rotor 2"))
    for metric in q.METRIC_NAMES:
        assert effects[metric][zero_loss] == effects[metric][healthy], metric  # bit for bit
        np.testing.assert_allclose(effects[metric][healthy], nominal[metric][healthy], rtol=2e-5, atol=1e-9, err_msg=metric)
    changed = [abs(effects[m][loss] / nominal[m][loss] - 1) for m in ("mse_y", "max_error_y", "peak_U2", "peak_U3")]
    assert max(changed) > 1e-3, changed  # a real loss: a hundred times the rounding


@pytest.mark.parametrize("case", ["delay 3", "sensor noise", "wind", "lag"])
def test_each_effect_changes_the_rollout(runs, case):
    i = NAMES.index(case)
    program = "upstream" if case != "lag" else "all"
    metrics = ("mse_x", "mse_y", "mse_z", "max_error_x", "peak_U1")
    assert max(abs(runs[program][m][i] / runs["nominal"][m][i] - 1) for m in metrics) > 1e-4, case
    # A motor lag needs rotors that cannot reverse, and IAIBSMC's start-up asks for reversed ones:
    # with the lag it diverges within 0.4 s (docs/montecarlo.md); the others stay bounded here.
    assert runs[program]["diverged"][i] == (case == "lag")


@pytest.mark.parametrize("delay", [0, 1, 4, 6])
def test_delay_line_delays_by_exactly_k_steps(delay):
    signal = jax.random.normal(jax.random.key(1), (40, 12))
    options = fx.EffectOptions(sensors=True, max_delay=6)
    line = fx.init_buffer(options, PlantState(signal[0, :6], signal[0, 6:]))

    def step(line, k):
        line, measured = fx.measure(line, signal[k], jnp.asarray(delay, jnp.int32))
        return line, measured

    _, measured = jax.lax.scan(step, line, jnp.arange(40))
    expected = jnp.concatenate([jnp.broadcast_to(signal[0], (delay, 12)), signal[: 40 - delay]])
    np.testing.assert_array_equal(np.asarray(measured), np.asarray(expected))  # bit for bit
    assert fx.init_buffer(fx.EffectOptions(sensors=True), PlantState(signal[0, :6], signal[0, 6:])) is None  # no delay, no line


@pytest.mark.parametrize("hold", [1, 10])
def test_sensor_noise_is_white_standard_normal_and_held(hold):
    # 6,000 steps x 12 channels of one rollout, drawn as the simulator draws them (the stream,
    # a new sample when a hold interval starts): mean 0, variance 1, no lag-1 or cross-channel
    # correlation between hold intervals (each within about 4 sigma of its sampling spread), and
    # the sample is constant over a hold interval.
    def step(carry, k):
        stream, held = carry
        stream, held = jax.lax.cond(k % hold == 0, lambda: fx.sensor_noise(stream, jnp.float32), lambda: (stream, held))
        return (stream, held), held

    _, noise = jax.lax.scan(step, (fx.sensor_stream(jax.random.key(3)), jnp.zeros(12)), jnp.arange(6000))
    noise = np.asarray(noise)
    held = noise[::hold]
    n = held.size
    assert abs(held.mean()) < 4 / np.sqrt(n) and abs(held.var() - 1) < 4 * np.sqrt(2 / n)
    lag1 = np.mean(held[1:] * held[:-1])
    cross = np.corrcoef(held.T)[np.triu_indices(12, 1)]
    assert abs(lag1) < 4 / np.sqrt(n) and np.max(np.abs(cross)) < 4.5 / np.sqrt(len(held))
    np.testing.assert_array_equal(noise, np.repeat(held, hold, axis=0))


def test_controller_sees_the_delayed_sample_and_the_true_state_at_zero_delay():
    signal = jax.random.normal(jax.random.key(2), (30, 12))
    options = fx.EffectOptions(sensors=True, max_delay=5)
    for delay in (0, 5):
        effects = fx.no_effects()._replace(delay=jnp.asarray(delay, jnp.int32))
        buffer = fx.init_buffer(options, PlantState(signal[0, :6], signal[0, 6:]))
        seen = []
        for k in range(30):
            plant = PlantState(signal[k, :6], signal[k, 6:])
            sample = fx.sensor_noise(fx.sensor_stream(jax.random.key(k)), jnp.float32)[1]  # drawn, times std 0
            held, buffer, _ = fx.prepare_step(effects, options, (None, sample), plant, buffer, None, PAPER_VEHICLE, jnp.asarray(k),
                                              jnp.asarray(1e-3))
            m = fx.measured_plant(plant, held)
            seen.append(np.concatenate([m.position, m.velocity]))
            if delay == 0:  # exactly the true state, also at an RK4 stage between samples
                np.testing.assert_array_equal(np.asarray(held.offset), 0.0)
        expected = np.concatenate([np.broadcast_to(signal[0], (delay, 12)), signal[: 30 - delay]])
        np.testing.assert_allclose(np.asarray(seen), expected, rtol=0, atol=1e-6)  # x_k + (x_(k-d) - x_k): one rounding


def test_rotor_chain_applies_the_true_thrust_coefficient():
    model = PAPER_VEHICLE
    plant = PAPER_VEHICLE._replace(thrust_coefficient=1.1 * PAPER_VEHICLE.thrust_coefficient)
    commanded = jnp.asarray([8.0, 0.05, -0.03, 0.01])
    held = fx.Held(None, None, jnp.ones(4))
    applied, rate = fx.rotor_outputs(fx.no_effects(), fx.EffectOptions(rotors=True), plant, model, commanded, None, held)
    np.testing.assert_allclose(np.asarray(applied[:3]), 1.1 * np.asarray(commanded[:3]), rtol=1e-5)
    np.testing.assert_allclose(float(applied[3]), float(commanded[3]), rtol=1e-5)  # k_d unchanged
    assert rate is None
    # One rotor at 50 %: the thrust drops by half of that rotor's share.
    held = fx.Held(None, None, jnp.asarray([0.5, 1.0, 1.0, 1.0]))
    applied, _ = fx.rotor_outputs(fx.no_effects(), fx.EffectOptions(rotors=True), model, model, commanded, None, held)
    share = float(rotor_speeds_squared(model, commanded)[0] * model.thrust_coefficient)
    np.testing.assert_allclose(float(applied[0]), float(commanded[0]) - 0.5 * share, rtol=1e-5)


def test_saturation_and_motor_lag():
    model = PAPER_VEHICLE
    plant = PAPER_VEHICLE.with_rotor_limits(0.0, 2000.0)  # the limits are the simulated vehicle's
    commanded = jnp.asarray([30.0, 0.0, 0.0, 0.0])  # 4 x 2500^2 rad^2/s^2 at k_t = 7.5e-7... above 2000 rad/s
    effects = fx.no_effects()._replace(motor_time_constant=jnp.asarray(0.05))
    held = fx.Held(None, None, jnp.ones(4))
    speed = jnp.full(4, 1000.0)
    applied, rate = fx.rotor_outputs(effects, fx.EffectOptions(rotors=True, motor_lag=True), plant, model, commanded, speed, held)
    np.testing.assert_allclose(np.asarray(rate), (2000.0 - 1000.0) / 0.05, rtol=1e-5)  # toward the clipped command
    np.testing.assert_allclose(float(applied[0]), float(inputs_from_rotor_speeds_squared(model, speed**2)[0]), rtol=1e-5)
    no_lag = effects._replace(motor_time_constant=jnp.asarray(0.0))
    applied, rate = fx.rotor_outputs(no_lag, fx.EffectOptions(rotors=True, motor_lag=True), plant, model, commanded, speed, held)
    np.testing.assert_array_equal(np.asarray(rate), 0.0)
    np.testing.assert_allclose(float(applied[0]), 4 * 2000.0**2 * model.thrust_coefficient, rtol=1e-5)  # saturated


def test_wind_enters_as_drag_on_the_relative_velocity():
    effects = fx.no_effects()._replace(wind_mean=jnp.asarray([4.0, -2.0, 0.0]), drag=jnp.asarray(0.3))
    vehicle = PAPER_VEHICLE._replace(mass=0.6)
    dt = jnp.asarray(1e-3)
    held, _ = fx.wind_over_step(effects, jnp.zeros(5), jnp.zeros(3), vehicle, jnp.asarray(7), dt)
    for t in (7 * dt, 7.5 * dt, 8 * dt):  # no gust: the air is the mean wind all through the step
        accel = fx.wind_acceleration(held, t, jnp.asarray([1.0, 0.0, 0.5, 0, 0, 0]))
        np.testing.assert_allclose(np.asarray(accel), 0.3 / 0.6 * np.array([3.0, -2.0, -0.5]), rtol=1e-5)


def test_wind_drag_over_a_step_passes_through_the_exact_air_velocity_at_the_rk4_nodes():
    """The quadratic the drag follows over a step equals c_drag v_air / m of the filter states
    propagated exactly to the step's start, midpoint and end (float32 rounding)."""
    effects = fx.no_effects()._replace(wind_mean=jnp.asarray([1.0, 0.5, 0.0]), wind_sigma=jnp.asarray([0.8, 0.6, 0.4]),
                                       wind_time=jnp.asarray([1.5, 1.5, 0.3]), wind_heading=jnp.asarray(0.7), drag=jnp.asarray(0.3))
    state, noise, dt, step = jnp.asarray([0.4, -0.3, 0.2, 0.5, -0.6]), jnp.asarray([1.0, -2.0, 3.0]), 0.01, 3
    held, end = fx.wind_over_step(effects, state, noise, PAPER_VEHICLE, step, dt)
    np.testing.assert_array_equal(np.asarray(end), np.asarray(fx.wind.propagate(state, noise, effects.wind_time, dt)))
    gain = 0.3 / float(PAPER_VEHICLE.mass)
    for fraction in (0.0, 0.5, 1.0):
        x = fx.wind.propagate(state, noise, effects.wind_time, fraction * dt)
        expected = gain * np.asarray(fx.air_velocity(effects, x))
        got = fx.wind_acceleration(held, (step + fraction) * dt, jnp.zeros(6))
        np.testing.assert_allclose(np.asarray(got), expected, rtol=0, atol=1e-6 * np.max(np.abs(expected)))
