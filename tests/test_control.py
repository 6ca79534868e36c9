"""The unified per-axis law against the paper's equations written out, and the cascade (33)-(38).

NOTES.md section 1 claims that AIBC, IAIBC, IAIIBC and IAIBSMC are one law with different gains.
Here each preset of Table II is fed random errors, integrals and estimates, and the law's output
is compared with the paper's own bracket: eq. (30) for IAIIBC, (31) for IAIBC, (32) for AIBC and
(29) with the piecewise sat of (20) for IAIBSMC.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import quadjax as q
from conftest import PRESETS, as_floats, jit_rollout, preset, scenario, short_run, stack
from quadjax.closed_loop import ClosedLoopState, closed_loop_derivative
from quadjax.control import (ControllerOptions, ControllerState, commanded_acceleration, control, desired_attitude,
                            start_controller)
from quadjax.dynamics import PlantState, plant_acceleration, thrust_direction
from quadjax.references import reference_at

V = q.PAPER_VEHICLE
COLUMNS = ("hover", "tracking")
N = 400  # random samples per preset


def _random_axis_inputs(rng, gains, n=N):
    """Random (z, z_dot, e_i, e_{i+1}, D_hat, x_ddot_d) per axis, and s = c_i z + z_dot + lambda_i e_i (18).

    s is drawn first so that both regimes of sat (|s| <= Delta and beyond) are well covered, and
    z_dot is solved from eq. (18).
    """
    c, lam = np.asarray(gains.c_i), np.asarray(gains.lambda_i)
    delta = float(gains.delta)
    z = rng.normal(0, 1, (n, 6))
    e_i = rng.normal(0, 1, (n, 6))
    s = np.where(rng.uniform(size=(n, 6)) < 0.5, rng.uniform(-2 * delta, 2 * delta, (n, 6)), rng.normal(0, 1, (n, 6)))
    z_dot = s - c * z - lam * e_i
    e_next = rng.normal(0, 1, (n, 6))
    d_hat = rng.normal(0, 5, (n, 6))
    xdd_d = rng.normal(0, 1, (n, 6))
    return z, z_dot, e_i, e_next, d_hat, xdd_d, s


def _law(gains, z, z_dot, s, e_next, d_hat, xdd_d):
    as_j = lambda x: jnp.asarray(x)
    return np.asarray(commanded_acceleration(gains, as_j(z), as_j(z_dot), as_j(s), as_j(e_next), as_j(d_hat), as_j(xdd_d)))


@pytest.mark.parametrize("column", COLUMNS)
@pytest.mark.parametrize("controller", ["AIBC", "IAIBC", "IAIIBC"])
def test_backstepping_presets_are_eqs_30_to_32(controller, column, rng, x64):
    """epsilon = k = 0: the bracket is
    x_ddot_d - (1 + l_i + c_i c_n) z - (c_i + c_n) z_dot - l_i c_n e_i [- l_n e_n] - D_hat,
    with the l_n e_n term only in eq. (30) (IAIIBC); (31) and (32) have none."""
    gains = preset(controller, column)
    z, z_dot, e_i, e_next, d_hat, xdd_d, s = _random_axis_inputs(rng, gains)
    c, cn = np.asarray(gains.c_i), np.asarray(gains.c_next)
    li, ln = np.asarray(gains.lambda_i), np.asarray(gains.lambda_next)
    paper = xdd_d - (1 + li + c * cn) * z - (c + cn) * z_dot - li * cn * e_i - d_hat
    if controller == "IAIIBC":  # eq. (30)
        paper = paper - ln * e_next
    got = _law(gains, z, z_dot, s, e_next, d_hat, xdd_d)
    np.testing.assert_allclose(got, paper, rtol=1e-12, atol=1e-10)


def _sat_eq_20(s, delta):
    """Eq. (20) literally: 1 above Delta, s / Delta inside, -1 below -Delta."""
    return np.where(s > delta, 1.0, np.where(s < -delta, -1.0, s / delta))


@pytest.mark.parametrize("column", COLUMNS)
def test_iaibsmc_preset_is_eq_29(column, rng, x64):
    """x_ddot_d - (1 + l_i) z - c_i z_dot - l_n e_n - eps sat(s) - k s - D_hat, sat from eq. (20)."""
    gains = preset("IAIBSMC", column)
    z, z_dot, e_i, e_next, d_hat, xdd_d, s = _random_axis_inputs(rng, gains)
    delta = float(gains.delta)
    inside = np.abs(s) <= delta
    assert 0.2 < inside.mean() < 0.8  # both branches of sat are exercised
    c, li, ln = np.asarray(gains.c_i), np.asarray(gains.lambda_i), np.asarray(gains.lambda_next)
    eps, k = np.asarray(gains.epsilon), np.asarray(gains.k)
    paper = xdd_d - (1 + li) * z - c * z_dot - ln * e_next - eps * _sat_eq_20(s, delta) - k * s - d_hat
    got = _law(gains, z, z_dot, s, e_next, d_hat, xdd_d)
    np.testing.assert_allclose(got, paper, rtol=1e-12, atol=1e-10)


def test_sliding_and_backstepping_differ(rng, x64):
    """Teeth: the IAIBSMC and IAIIBC laws are not the same function of the same inputs."""
    a, b = preset("IAIBSMC"), preset("IAIIBC")
    z, z_dot, e_i, e_next, d_hat, xdd_d, s = _random_axis_inputs(rng, a, n=20)
    assert np.max(np.abs(_law(a, z, z_dot, s, e_next, d_hat, xdd_d) - _law(b, z, z_dot, s, e_next, d_hat, xdd_d))) > 1.0


def test_desired_attitude_inverts_eq_3(rng, x64):
    """thrust_direction(phi_d, theta_d, psi_d) gives back u_x, u_y for any yaw (NOTES.md section 3)."""
    for _ in range(50):
        u = rng.uniform(-0.6, 0.6, 2)
        yaw = rng.uniform(-np.pi, np.pi)
        angles = desired_attitude(u[0], u[1], yaw, np.pi / 2)
        direction = thrust_direction(jnp.concatenate([angles, jnp.asarray([yaw])]))
        np.testing.assert_allclose(direction[:2], u, atol=1e-12)
        assert float(direction[2]) > 0  # the solution keeps the thrust pointing up


def test_desired_attitude_respects_tilt_limit(x64):
    angles = desired_attitude(0.9, -0.9, 0.3, 0.2)
    assert np.all(np.abs(np.asarray(angles)) <= 0.2 + 1e-15)
    assert np.isclose(np.max(np.abs(np.asarray(angles))), 0.2)


def _zero_controller_state():
    zeros6, zeros2 = jnp.zeros(6), jnp.zeros(2)
    return ControllerState(zeros6, zeros6, zeros6, zeros6, zeros2, zeros2)


@pytest.mark.parametrize("controller", PRESETS)
def test_control_at_hover_equilibrium(controller, rng, x64):
    """On target, at rest, level, D_hat = 0 and integrals zero: U = (m g, 0, 0, 0) (eqs. 35-38),
    and the whole closed loop (plant + integrators + filter) is at rest without disturbance."""
    gains = preset(controller)
    options = ControllerOptions()
    for _ in range(4):
        target, yaw = rng.uniform(-3, 3, 3), rng.uniform(-np.pi, np.pi)
        reference = q.hover(target=tuple(target), yaw=yaw)
        plant = PlantState(jnp.asarray([*target, 0.0, 0.0, yaw]), jnp.zeros(6))
        t = jnp.asarray(rng.uniform(0, 40))
        out = control(V, gains, options, plant, _zero_controller_state(), reference_at(reference, t), jnp.zeros(6))
        np.testing.assert_allclose(out.inputs, [V.mass * V.gravity, 0.0, 0.0, 0.0], atol=1e-12)
        state = ClosedLoopState(plant, _zero_controller_state())
        derivative, _ = closed_loop_derivative(V, V, gains, options, reference, t, state, jnp.zeros(6))
        for leaf in jax.tree_util.tree_leaves(derivative):
            np.testing.assert_allclose(leaf, 0.0, atol=1e-12)


@pytest.mark.parametrize("controller", PRESETS)
def test_thrust_compensates_tilt(controller, rng, x64):
    """On target and at rest but tilted: U_1 = m g / (cos phi cos theta), eq. (35)."""
    gains = preset(controller)
    for _ in range(5):
        phi, theta = rng.uniform(-0.5, 0.5, 2)
        plant = PlantState(jnp.asarray([1.0, 0.0, 0.0, phi, theta, 0.0]), jnp.zeros(6))
        out = control(V, gains, ControllerOptions(), plant, _zero_controller_state(), reference_at(q.hover(), 0.0), jnp.zeros(6))
        np.testing.assert_allclose(out.inputs[0], V.mass * V.gravity / (np.cos(phi) * np.cos(theta)), rtol=1e-12)


def _random_closed_loop_state(rng, sample, scale=0.03):
    """A state near the reference (errors of order ``scale``), where U_1 > 0 and no clip of the
    inversion of eq. (3) is active (IAIBSMC's z loop, k = 20, asks for more than g at larger errors)."""
    near = lambda ref: jnp.asarray(rng.normal(0, scale, 6)).at[:3].add(ref[:3]).at[5].add(ref[3])
    plant = PlantState(near(sample.position), near(sample.velocity))
    ctrl = ControllerState(*(jnp.asarray(rng.normal(0, scale, 6)) for _ in range(4)),
                           jnp.asarray(rng.normal(0, scale, 2)), jnp.asarray(rng.normal(0, scale, 2)))
    return plant, ctrl


def _axis_signals(options, plant, ctrl, sample, out):
    """Per-axis z, z_dot and reference acceleration as the paper defines them (6) for eqs. (33)-(38):
    positions and yaw against the reference, roll and pitch against the command filter output."""
    ref_pos = np.concatenate([sample.position[:3], ctrl.filter_angle, sample.position[3:]])
    ref_vel = np.concatenate([sample.velocity[:3], ctrl.filter_rate, sample.velocity[3:]])
    omega, zeta = options.filter_frequency, options.filter_damping
    filter_accel = omega**2 * (np.asarray(out.desired_attitude) - ctrl.filter_angle) - 2 * zeta * omega * ctrl.filter_rate
    ref_acc = np.concatenate([sample.acceleration[:3], filter_accel, sample.acceleration[3:]])
    return np.asarray(plant.position) - ref_pos, np.asarray(plant.velocity) - ref_vel, ref_acc, filter_accel


def _paper_bracket(gains, z, z_dot, e_i, e_next, d_hat, xdd_d):
    """Eq. (29) with the extra -c_{i+1} s of (30)-(32): the acceleration each loop asks for."""
    g = {name: np.asarray(value) for name, value in gains._asdict().items()}
    s = g["c_i"] * z + z_dot + g["lambda_i"] * e_i
    sat = _sat_eq_20(s, float(g["delta"]))
    return xdd_d - (1 + g["lambda_i"]) * z - g["c_i"] * z_dot - g["lambda_next"] * e_next - g["epsilon"] * sat - (g["k"] + g["c_next"]) * s - d_hat, s


@pytest.mark.parametrize("column", COLUMNS)
@pytest.mark.parametrize("controller", PRESETS)
def test_cascade_realises_the_commanded_accelerations(controller, column, rng, x64):
    """With the model equal to the plant, the inputs of control() make eq. (4) produce exactly the
    bracket of each loop on z, phi, theta, psi (U_1 divides out cos phi cos theta; the torques
    cancel the coupling a_1 theta_dot psi_dot etc. of the model, NOTES.md section 3); on x and y
    the desired attitude with that U_1 would produce the x and y brackets (eqs. 33, 34)."""
    gains = preset(controller, column)
    options = ControllerOptions()
    reference = q.ellipse()
    for _ in range(10):
        sample = reference_at(reference, jnp.asarray(rng.uniform(0, 60)))
        plant, ctrl = _random_closed_loop_state(rng, sample)
        d = jnp.asarray(rng.normal(0, 3, 6))
        out = control(V, gains, options, plant, ctrl, sample, d)
        z, z_dot, xdd_d, _ = _axis_signals(options, plant, ctrl, sample, out)
        bracket, s = _paper_bracket(gains, z, z_dot, np.asarray(ctrl.error_integral), np.asarray(ctrl.surface_integral),
                                    np.asarray(ctrl.disturbance_estimate), xdd_d)
        np.testing.assert_allclose(out.surface, s, atol=1e-12)
        accel = np.asarray(plant_acceleration(V, plant, out.inputs, d)) - np.asarray(d)
        np.testing.assert_allclose(accel[2:], bracket[2:], rtol=1e-10, atol=1e-9)
        assert float(out.inputs[0]) > 0.3 * V.mass * V.gravity and np.all(np.abs(out.desired_attitude) < 1.2)
        yaw = sample.position[3]
        lean = thrust_direction(jnp.concatenate([out.desired_attitude, yaw[None]]))
        np.testing.assert_allclose(lean[:2] * out.inputs[0] / V.mass, bracket[:2], rtol=1e-10, atol=1e-9)


@pytest.mark.parametrize("k_estimate", ["measured", "oracle"])
@pytest.mark.parametrize("controller", PRESETS)
def test_integrator_rates(controller, k_estimate, rng, x64):
    """de_i/dt = z (8), de_{i+1}/dt = s (15), dD_hat/dt = gamma (s + beta K) (29); K is the
    oracle integral of d - D_hat (24) or the measured rebuild of NOTES.md section 2; the command
    filter obeys theta_f'' = w^2 (theta_d - theta_f) - 2 zeta w theta_f'."""
    gains = preset(controller)
    options = ControllerOptions(k_estimate=k_estimate)
    g = {name: np.asarray(value) for name, value in gains._asdict().items()}
    for _ in range(10):
        sample = reference_at(q.spiral(), jnp.asarray(rng.uniform(0, 60)))
        plant, ctrl = _random_closed_loop_state(rng, sample)
        d = jnp.asarray(rng.normal(0, 3, 6))
        out = control(V, gains, options, plant, ctrl, sample, d)
        z, z_dot, _, filter_accel = _axis_signals(options, plant, ctrl, sample, out)
        s = g["c_i"] * z + z_dot + g["lambda_i"] * np.asarray(ctrl.error_integral)
        rate = out.state_derivative
        np.testing.assert_allclose(rate.error_integral, z, atol=1e-12)
        np.testing.assert_allclose(rate.surface_integral, s, atol=1e-12)
        if k_estimate == "oracle":
            big_k = np.asarray(ctrl.k_integral)
            np.testing.assert_allclose(rate.k_integral, np.asarray(d) - np.asarray(ctrl.disturbance_estimate), atol=1e-12)
        else:
            big_k = s + np.asarray(ctrl.k_integral)
        np.testing.assert_allclose(out.k_estimate, big_k, atol=1e-12)
        np.testing.assert_allclose(rate.disturbance_estimate, g["gamma"] * (s + g["beta"] * big_k), rtol=1e-12, atol=1e-10)
        if controller == "AIBC":  # eq. (32): beta = 0, the plain adaptive law
            np.testing.assert_allclose(rate.disturbance_estimate, g["gamma"] * s, rtol=1e-12, atol=1e-10)
        np.testing.assert_allclose(rate.filter_angle, ctrl.filter_rate, atol=1e-12)
        np.testing.assert_allclose(rate.filter_rate, filter_accel, rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize("k_estimate", ["measured", "oracle"])
@pytest.mark.parametrize("controller", PRESETS)
def test_k_estimate_starts_at_zero(controller, k_estimate, rng, x64):
    """K(0) = 0 either way: the measured K = s + k_integral starts from k_integral = -s(0)
    (NOTES.md section 2), the oracle's integral from 0, away from the reference too. The law's
    output at the start (``start=True``, the filter at rest inside it) is the law's output on the
    started state: the same inputs (the effects' first inputs) and surfaces."""
    gains, options = preset(controller), ControllerOptions(k_estimate=k_estimate)
    for _ in range(3):
        sample = reference_at(q.spiral(), jnp.asarray(rng.uniform(0, 60)))
        plant, _ = _random_closed_loop_state(rng, sample, scale=0.2)
        ctrl, first = start_controller(V, gains, options, plant, sample)
        out = control(V, gains, options, plant, ctrl, sample, jnp.zeros(6))
        np.testing.assert_allclose(out.k_estimate, 0.0, atol=1e-12)
        np.testing.assert_allclose(first.inputs, out.inputs, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(first.surface, out.surface, rtol=1e-12, atol=1e-12)
        assert np.max(np.abs(np.asarray(out.surface))) > 1e-3  # s(0) itself is not zero here


@pytest.mark.parametrize("controller", PRESETS)
def test_measured_k_has_the_oracle_rate_where_the_model_is_exact(controller, rng, x64):
    """NOTES.md section 2: along the closed loop d/dt K_measured = d - D_hat exactly on the axes
    whose input reaches the acceleration directly (z, phi, theta, psi), at any state; on x and y
    it also carries the attitude lag (actual instead of desired tilt), so there it differs."""
    gains = preset(controller)
    options = ControllerOptions(k_estimate="measured")
    reference = q.ellipse()
    differs_on_xy = 0
    for _ in range(10):
        t = jnp.asarray(rng.uniform(0, 60))
        plant, ctrl = _random_closed_loop_state(rng, reference_at(reference, t))
        state = ClosedLoopState(plant, ctrl)
        d = jnp.asarray(rng.normal(0, 3, 6))
        field = lambda t_, y: closed_loop_derivative(V, V, gains, options, reference, t_, y, d)
        rate, _ = field(t, state)
        k_of = lambda t_, y: field(t_, y)[1][0].k_estimate  # aux = (control output, reference sample)
        _, k_rate = jax.jvp(k_of, (t, state), (jnp.ones_like(t), rate))
        oracle_rate = np.asarray(d) - np.asarray(ctrl.disturbance_estimate)
        np.testing.assert_allclose(k_rate[2:], oracle_rate[2:], rtol=1e-9, atol=1e-9)
        differs_on_xy += bool(np.max(np.abs(np.asarray(k_rate[:2]) - oracle_rate[:2])) > 1e-3)
    assert differs_on_xy == 10


def _z_and_yaw_scenario():
    """Hover at (0, 0, 1) m, yaw 0; D_z = 5 with a +2 step at 1 s, D_psi = 5, nothing on x, y, phi, theta."""
    return q.Scenario(
        reference=q.hover(target=(0.0, 0.0, 1.0), yaw=0.0),
        disturbance=q.make_disturbance(
            constant=(0.0, 0.0, 5.0, 0.0, 0.0, 5.0), step_amplitude=(0.0, 0.0, 2.0, 0.0, 0.0, 0.0), step_time=(0.0, 0.0, 1.0, 0.0, 0.0, 0.0)
        ),
        initial_position=jnp.zeros(6),
        initial_velocity=jnp.zeros(6),
    )


def test_measured_k_equals_oracle_k_on_z_and_yaw():
    """A rollout that excites only z and psi: the controller's model is exact there, so the
    measured K is the oracle K and the two trajectories agree to integration and float32 error
    (measured: position 3e-9, D_hat 5e-7). With x disturbances (hover_d1) they differ by
    millimetres on x (measured 8e-3 m) because the measured K absorbs the attitude lag."""
    gains = preset("IAIBSMC")
    runs = {}
    for k_estimate in ("measured", "oracle"):
        timing, options = short_run(3.0, save_every=10, k_estimate=k_estimate)
        for name, sc in (("z_psi", _z_and_yaw_scenario()), ("hover_d1", scenario("hover_d1"))):
            runs[k_estimate, name] = jit_rollout(gains, sc, jax.random.key(0), V, V, timing, options)[1]
    a, b = runs["measured", "z_psi"], runs["oracle", "z_psi"]
    assert float(np.max(np.abs(a.position[:, 2]))) > 0.5  # z really moved (towards 1 m)
    assert float(np.max(np.abs(a.disturbance_estimate[:, 2]))) > 5.0  # and D_hat_z adapted
    np.testing.assert_array_equal(a.position[:, [0, 1, 3, 4]], 0.0)  # nothing else was excited
    np.testing.assert_allclose(a.position, b.position, atol=1e-6)
    np.testing.assert_allclose(a.disturbance_estimate, b.disturbance_estimate, atol=2e-5)
    a, b = runs["measured", "hover_d1"], runs["oracle", "hover_d1"]
    assert float(np.max(np.abs(a.position[:, 0] - b.position[:, 0]))) > 1e-3
    assert float(np.max(np.abs(a.disturbance_estimate[:, 0] - b.disturbance_estimate[:, 0]))) > 0.1


def _hover_d1_all_presets(horizon, steady_state):
    timing = q.make_timing(mse=(horizon / 2, horizon), step=(0.0, horizon), steady_state=steady_state, horizon=horizon)
    options = q.SimulationOptions(n_steps=int(round(horizon / 1e-3)))
    gains = stack(*(preset(c) for c in PRESETS))
    metrics, _ = q.simulate_batch(gains, stack(scenario("hover_d1")), jnp.arange(1), V, V, timing, options)
    return {c: as_floats({k: v[i, 0, 0] for k, v in metrics.items()}) for i, c in enumerate(PRESETS)}


def test_hover_step_overshoots_about_21_percent():
    """NOTES.md section 6: on the sliding surface z'' + c_i z' + lambda_i z = 0 with c_i = 1,
    lambda_i = 0.5 from z(0) = -1, z'(0) = 1 the error peaks at t = pi with exp(-pi/2) = 20.8 %
    overshoot, whatever the inner loop does. All four presets on hover_d1 overshoot by about
    that (measured 20.9-22.5 %), not the 5 % / 7 % of Table IV. The peak is well inside 12 s."""
    for controller, m in _hover_d1_all_presets(12.0, (10.0, 12.0)).items():
        assert not m["diverged"], controller
        assert 15.0 < m["overshoot"] < 30.0, (controller, m["overshoot"])
        assert m["steady_error_x"] < 2e-2, (controller, m["steady_error_x"])  # e^{-t/2} envelope: ~5e-3 at 10 s


@pytest.mark.slow
def test_hover_step_converges():
    """hover_d1 over the paper's 40 s: the x error settles to well under a millimetre on average.
    Measured mean |e_x| over 30-40 s: AIBC 0, IAIBC 1.2e-4, IAIIBC 1.0e-3, IAIBSMC 2.9e-4 m;
    IAIIBC is slowest (a lightly damped oscillation of about 3 mm at 20-30 s from its beta K and
    lambda_{i+1} terms), so the common bound is 2 mm."""
    for controller, m in _hover_d1_all_presets(40.0, (30.0, 40.0)).items():
        assert not m["diverged"], controller
        assert m["steady_error_x"] < 2e-3, (controller, m["steady_error_x"])
        assert m["mse_x"] < 1e-4, (controller, m["mse_x"])
