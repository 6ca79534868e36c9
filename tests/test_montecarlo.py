"""Monte Carlo studies (``quadjax.montecarlo``): draws, bad input, statistics, tables, runs.

Draws are checked against their definitions (mean and standard deviation within a few standard
errors over 40,000 trials; common random numbers across intensities). Bad input must raise
``ConfigError`` naming the field before anything compiles or is written. The statistics and
tables are checked against NumPy recomputations on synthetic results. Real runs are tiny (0.3 s
horizons): a study with zero spread and no extra disturbance must equal the nominal simulation bit
for bit, the same seed must give the same bits, and an interrupted study resumed must write the
same tables.
"""

from __future__ import annotations

import copy
import csv
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import quadjax.engine as engine
import quadjax.simulate
from quadjax import cli
from quadjax import montecarlo as mc
from quadjax.config import ConfigError, load_preset, load_scenario
from quadjax.engine import Interrupted
from quadjax.params import PAPER_VEHICLE
from quadjax.io import toml_text
from conftest import CompileCounter




def write_toml(path: Path, table: dict) -> Path:
    path.write_text(toml_text(table))
    return path

HORIZON = 0.3
TINY = {
    "controller": {"preset": ["IAIBSMC", "AIBC"]},
    "scenario": "hover_d6",
    "sampling": {"trials": 3},
    "integration": {"horizon": HORIZON},
    "metrics": {"mse_window": [0.1, 0.3], "step_window": [0.0, 0.3]},
    "memory": {"budget_mb": 0.25},
}


def study_table(**changes) -> dict:
    table = copy.deepcopy(TINY)
    for key, value in changes.items():
        if value is None:
            table.pop(key, None)
        else:
            table[key] = value
    return table


def read_csv(path: Path) -> list[dict]:
    with path.open() as f:
        return list(csv.DictReader(f))


# --- draws -------------------------------------------------------------------------------------

N_DRAWS = 40_000


def test_vehicle_spreads_have_the_configured_statistics():
    study = mc.parse_study(study_table(sampling={"trials": N_DRAWS}, uncertainty={
        "distribution": "uniform", "mass": 10, "inertia_x": {"distribution": "normal", "spread": 20}, "arm_length": 30,
        "thrust_coefficient": {"distribution": "normal", "spread": 5},
    }))
    trials = mc.draw_trials(study)
    cases = {  # name: (relative std of the draw)
        "mass": 0.10 / math.sqrt(3),
        "arm_length": 0.30 / math.sqrt(3),
        "inertia_x": 0.20 * mc.truncated_normal_std(),
        "thrust_coefficient": 0.05 * mc.truncated_normal_std(),
    }
    for name, rel_std in cases.items():
        nominal = float(getattr(PAPER_VEHICLE, name))
        values = np.asarray(getattr(trials.vehicles, name))[0] / nominal
        standard_error = rel_std / math.sqrt(N_DRAWS)
        assert abs(values.mean() - 1.0) < 4 * standard_error, name
        assert values.std() == pytest.approx(rel_std, rel=0.03), name  # the std's standard error is below 1 %
        if name in ("mass", "arm_length"):  # uniform: the support is exactly the spread
            assert 1 - rel_std * math.sqrt(3) <= values.min() < 1 - 0.99 * rel_std * math.sqrt(3)
        else:  # truncated at 3 sigma
            assert np.abs(values - 1).max() <= 3 * rel_std / mc.truncated_normal_std() + 1e-12
    for name in ("inertia_y", "inertia_z", "drag_coefficient", "gravity"):  # not listed: nominal
        assert np.all(np.asarray(getattr(trials.vehicles, name)) == float(getattr(PAPER_VEHICLE, name)))
    assert mc.truncated_normal_std() == pytest.approx(0.98658, abs=1e-5)


def test_random_disturbance_parts_and_initial_offsets_have_the_configured_statistics():
    study = mc.parse_study(study_table(
        sampling={"trials": N_DRAWS},
        uncertainty={"initial": {"distribution": "normal", "position": [0.1, 0.0, 0.0, 0.0, 0.0, 0.02]}},
        disturbance=[{"kind": "pulse", "axis": "x", "amplitude": {"normal": [1.0, 0.5]}, "start": {"uniform": [15.0, 25.0]}},
                     {"kind": "noise", "axis": "y", "std": 2.0}],
    ))
    trials = mc.draw_trials(study)
    d = trials.disturbance
    amplitude, start = np.asarray(d.pulse_amplitude)[0, :, 0], np.asarray(d.pulse_start)[0, :, 0]
    sd = 0.5 * mc.truncated_normal_std()
    assert abs(amplitude.mean() - 1.0) < 4 * sd / math.sqrt(N_DRAWS) and amplitude.std() == pytest.approx(sd, rel=0.03)
    assert abs(start.mean() - 20.0) < 4 * (10 / math.sqrt(12)) / math.sqrt(N_DRAWS)
    assert start.std() == pytest.approx(10 / math.sqrt(12), rel=0.03) and 15.0 <= start.min() and start.max() < 25.0
    np.testing.assert_array_equal(np.asarray(d.pulse_width)[0, :, 0], 2.0)  # hover_d6's own width, kept
    np.testing.assert_array_equal(np.asarray(d.step_amplitude)[0, :, 0], 5.0)  # hover_d6's step, untouched
    np.testing.assert_array_equal(np.asarray(d.noise_std)[0, :, 1], 2.0)
    x0 = trials.initial_position[0]
    assert abs(x0[:, 0].mean() - 1e-3 * 0) < 4 * 0.1 / math.sqrt(N_DRAWS)
    assert x0[:, 0].std() == pytest.approx(0.1 * mc.truncated_normal_std(), rel=0.03)
    assert x0[:, 5].std() == pytest.approx(0.02 * mc.truncated_normal_std(), rel=0.03)
    np.testing.assert_array_equal(x0[:, 1:5], 0.0)
    assert {"pulse_x_amplitude", "pulse_x_start", "x0_offset", "psi0_offset"} <= set(trials.columns)


def test_draws_are_reproducible_and_shared_across_intensities():
    table = study_table(kind="intensity", sampling={"trials": 50, "seed": 5}, uncertainty={"mass": 10, "inertia": {"distribution": "normal", "spread": 5}},
                        intensity={"parameter": "spread", "values": [0.0, 10.0, 20.0]})
    a, b = mc.draw_trials(mc.parse_study(table)), mc.draw_trials(mc.parse_study(table))
    np.testing.assert_array_equal(a.vehicles.mass, b.vehicles.mass)
    mass = np.asarray(a.vehicles.mass) / PAPER_VEHICLE.mass - 1.0
    np.testing.assert_array_equal(mass[0], 0.0)  # spread 0: nominal exactly
    np.testing.assert_allclose(mass[2], 2 * mass[1], rtol=1e-12)  # the same base draw, twice the spread
    other = mc.draw_trials(mc.parse_study({**table, "sampling": {"trials": 50, "seed": 6}}))
    assert not np.allclose(other.vehicles.mass, a.vehicles.mass)
    assert len(set(a.seeds.tolist())) == 50


# --- bad input ---------------------------------------------------------------------------------

BAD = {
    # name: (config, fragments the message must contain)
    "mass spread reaches zero": (study_table(uncertainty={"mass": 100}), ["uncertainty.mass", "non-positive"]),
    "normal inertia spread reaches zero": (study_table(uncertainty={"inertia_z": {"distribution": "normal", "spread": 40}}),
                                          ["uncertainty.inertia_z.spread", "non-positive"]),
    "inertia shorthand reaches zero": (study_table(uncertainty={"inertia": 120}), ["uncertainty.inertia", "inertia non-positive"]),
    "unknown spread distribution": (study_table(uncertainty={"mass": {"distribution": "gamma", "spread": 5}}),
                                    ["uncertainty.mass.distribution", "gamma", "uniform, normal"]),
    "unknown default distribution": (study_table(uncertainty={"distribution": "lognormal", "mass": 5}), ["uncertainty.distribution", "lognormal"]),
    "unknown value distribution": (study_table(disturbance=[{"kind": "pulse", "axis": "x", "amplitude": {"beta": [1.0, 2.0]}}]),
                                   ["disturbance[0].amplitude", "unknown distribution 'beta'"]),
    "unknown failure metric": (study_table(failure={"above": {"max_error_q": 0.5}}), ["failure.above.max_error_q", "unknown metric"]),
    "empty intensity grid": (study_table(kind="intensity", intensity={"parameter": "wind", "values": []}), ["intensity.values", "empty"]),
    "empty linspace grid": (study_table(kind="intensity", intensity={"parameter": "delay", "linspace": [0, 10, 0]}), ["intensity.linspace", "n must be"]),
    "spread grid reaches zero": (study_table(kind="intensity", uncertainty={"mass": 5}, intensity={"parameter": "spread", "values": [10, 150]}),
                                 ["intensity.values", "mass non-positive"]),
    "unknown intensity": (study_table(kind="intensity", intensity={"parameter": "gravity", "values": [1.0]}), ["intensity.parameter", "wind"]),
    "intensity without its table": (study_table(kind="intensity"), ["'intensity'"]),
    "intensity in a distribution study": (study_table(intensity={"parameter": "wind", "values": [1.0]}), ["intensity", "kind"]),
    "fractional delay": (study_table(kind="intensity", intensity={"parameter": "delay", "values": [0, 2.5]}), ["intensity.values", "whole number"]),
    "loss above one": (study_table(kind="intensity", intensity={"parameter": "efficiency_loss", "values": [0.5, 1.5]}), ["intensity.values", "[0, 1]"]),
    "pulse width can be negative": (study_table(disturbance=[{"kind": "pulse", "axis": "x", "width": {"normal": [1.0, 1.0]}}]),
                                    ["disturbance[0].width", "> 0"]),
    "unknown turbulence": (study_table(wind={"turbulence": "extreme"}), ["wind.turbulence", "light, moderate, severe"]),
    "altitude off the low-altitude model": (study_table(wind={"altitude": 500.0}), ["wind.altitude", "1000 ft"]),
    "negative drag": (study_table(wind={"drag_coefficient": -0.1}), ["wind.drag_coefficient", ">= 0"]),
    "motor lag too fast for the step": (study_table(actuators={"motor_time_constant": 0.001}), ["actuators.motor_time_constant", "2 dt"]),
    "efficiency loss above one": (study_table(actuators={"fault": {"efficiency_loss": {"uniform": [0.5, 1.2]}}}),
                                  ["actuators.fault.efficiency_loss", "<= 1"]),
    "unknown rotor": (study_table(actuators={"fault": {"rotor": 5}}), ["actuators.fault.rotor"]),
    "negative sensor noise": (study_table(sensors={"position_std": -1.0}), ["sensors.position_std", ">= 0"]),
    "unknown key": (study_table(wind={"gusts": True}), ["wind.gusts", "allowed keys"]),
    "unknown controller": (study_table(controller={"preset": ["PID"]}), ["controller.preset", "PID"]),
    "unknown scenario": (study_table(scenario="hover_d9"), ["scenario", "hover_d9"]),
    "trials 0": (study_table(sampling={"trials": 0}), ["trials"]),
    "unknown ecdf metric": (study_table(plots={"ecdf": ["mse_q"]}), ["plots.ecdf", "mse_q"]),
    "noise hold not whole steps": (study_table(sensors={"position_std": 0.01, "noise_hold": 0.0015}), ["sensors.noise_hold", "whole number"]),
}


@pytest.fixture
def no_rollouts(monkeypatch):
    def forbidden(*args, **kwargs):
        raise AssertionError("simulate_rollouts was called for a bad config")

    monkeypatch.setattr(quadjax.simulate, "simulate_rollouts", forbidden)
    monkeypatch.setattr(engine, "simulate_rollouts", forbidden)


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_is_refused_before_anything_compiles(case, tmp_path, no_rollouts):
    table, fragments = BAD[case]
    path = write_toml(tmp_path / "bad.toml", table)
    mc.parse_study(copy.deepcopy(TINY))  # warm up the small eager ops that parsing uses
    with CompileCounter() as compiled, pytest.raises(ConfigError) as info:
        mc.run_study(path, tmp_path / "out", progress=False)
    message = str(info.value)
    assert all(f in message for f in fragments), message
    assert compiled.names == [], f"compiled {compiled.names} before refusing the config"
    assert not (tmp_path / "out").exists(), "a refused config must write nothing"


@pytest.mark.parametrize("case", ["mass spread reaches zero", "unknown failure metric", "empty intensity grid"])
def test_cli_reports_bad_input_in_one_line(case, tmp_path, capsys, no_rollouts):
    table, fragments = BAD[case]
    path = write_toml(tmp_path / "bad.toml", table)
    code = cli.main(["montecarlo", str(path), "--out", str(tmp_path / "out")])
    captured = capsys.readouterr()
    assert code == 2
    assert captured.err.startswith("quadjax: error: ") and captured.err.count("\n") == 1, captured.err
    assert all(f in captured.err for f in fragments), captured.err
    assert not (tmp_path / "out").exists()


def test_shipped_studies_parse():
    for path in sorted((Path(__file__).resolve().parent.parent / "configs" / "studies").glob("*.toml")):
        study = mc.load_study(path)
        assert study.n_rollouts >= 1000, path.name


# --- statistics ----------------------------------------------------------------------------------


def test_a_study_from_gains_files_runs_the_files_gains(tmp_path):
    """controller.gains_file (a path or a list) in a study: each file is a controller, labelled by its name."""
    from quadjax.config import write_gains_file

    tuned = load_preset("IAIBSMC", "hover")._replace(k=load_preset("IAIBSMC", "hover").k * 0.5)
    write_gains_file(tmp_path / "tuned.toml", tuned)
    study = mc.load_study(write_toml(tmp_path / "s.toml", study_table(controller={"gains_file": ["tuned.toml"]})))
    assert study.controllers == ("tuned",) and study.column == ""
    np.testing.assert_allclose(np.asarray(study.gains[0].k), np.asarray(tuned.k), rtol=1e-6)
    preset = mc.parse_study(study_table())
    assert [np.asarray(g.k).tolist() for g in preset.gains] == [np.asarray(load_preset(c, "hover").k).tolist() for c in ("IAIBSMC", "AIBC")]
    assert study.identity["presets"]["tuned"] != preset.identity["presets"]["IAIBSMC"]  # an edited file is another job


def test_wilson_interval_known_values():
    low, high = mc.wilson_interval(0, 10)
    assert low == 0.0 and high == pytest.approx(0.27753, abs=1e-5)
    low, high = mc.wilson_interval(5, 10)
    assert (low, high) == (pytest.approx(0.23659, abs=1e-5), pytest.approx(0.76341, abs=1e-5))
    low, high = mc.wilson_interval(10, 10)
    assert low == pytest.approx(0.72247, abs=1e-5) and high == 1.0
    # Coverage: over many binomial draws at p = 0.1, n = 200 the interval holds p about 95 % of the time.
    k = np.random.default_rng(1).binomial(200, 0.1, size=20_000)
    low, high = mc.wilson_interval(k, 200)
    assert 0.93 < np.mean((low <= 0.1) & (0.1 <= high)) < 0.97


def test_tail_statistics_and_cvar():
    values = np.arange(1, 101, dtype=float)  # 1..100
    s = mc.tail_statistics(np.random.default_rng(0).permutation(values))
    assert s["mean"] == 50.5 and s["median"] == 50.5 and s["worst"] == 100.0
    assert s["p95"] == pytest.approx(np.percentile(values, 95)) and s["p99"] == pytest.approx(np.percentile(values, 99))
    assert s["cvar95"] == pytest.approx(np.mean([96, 97, 98, 99, 100]))  # the mean of the worst 5 %
    assert all(math.isnan(v) for v in mc.tail_statistics([]).values())
    assert mc.tail_statistics([3.0])["cvar95"] == 3.0


def test_half_failure_intensity_interpolates_the_first_crossing():
    assert mc.half_failure_intensity([0, 10, 20, 30], [0.0, 0.2, 0.8, 1.0]) == (pytest.approx(15.0), "")
    assert mc.half_failure_intensity([0, 10], [0.0, 0.5]) == (10.0, "")
    value, note = mc.half_failure_intensity([0, 10, 20], [0.0, 0.1, 0.3])
    assert math.isnan(value) and note == "> 20"
    value, note = mc.half_failure_intensity([5, 10], [0.9, 1.0])
    assert math.isnan(value) and note == "<= 5"


def synthetic_results(study, rng):
    n = study.n_rollouts
    results = {"index": rng.permutation(n), "diverged": rng.random(n) < 0.1, "divergence_time": rng.random(n)}
    for m in mc.METRICS:
        results[m] = rng.lognormal(size=n).astype(np.float32)
    if study.save_every:
        results["error"] = rng.random((n, study.n_steps // study.save_every)).astype(np.float32)
    return results


def test_tables_from_synthetic_results(tmp_path, rng):
    table = study_table(sampling={"trials": 40}, failure={"diverged": True, "tilt_deg": 5.0, "above": {"max_error_x": 2.0}},
                        plots={"envelope_points": 30})
    study = mc.parse_study(table)
    results = synthetic_results(study, rng)
    written, analysis = mc.write_results(study, results, tmp_path)
    rows = read_csv(tmp_path / "trials.csv")
    assert len(rows) == study.n_rollouts
    order = np.argsort(results["index"])
    for c, name in enumerate(study.controllers):
        mine = [r for r in rows if r["controller"] == name]
        assert [int(r["trial"]) for r in mine] == list(range(study.trials))
        sel = order[c * study.trials:(c + 1) * study.trials]
        failed = results["diverged"][sel] | (results["peak_tilt"][sel] > 5.0) | (results["max_error_x"][sel] > 2.0)
        assert [r["failed"] == "1" for r in mine] == failed.tolist()
        fail_row = next(r for r in read_csv(tmp_path / "failure.csv") if r["controller"] == name)
        assert int(fail_row["failed"]) == failed.sum()
        low, high = mc.wilson_interval(failed.sum(), study.trials)
        assert float(fail_row["ci_low"]) == pytest.approx(low, rel=1e-6) and float(fail_row["ci_high"]) == pytest.approx(high, rel=1e-6)
        ok = ~results["diverged"][sel]
        values = results["mse_x"][sel][ok].astype(float)
        summary = next(r for r in read_csv(tmp_path / "summary.csv") if r["controller"] == name and r["metric"] == "mse_x")
        assert int(summary["n_valid"]) == ok.sum()
        assert float(summary["p99"]) == pytest.approx(np.percentile(values, 99), rel=1e-6)
        assert float(summary["worst"]) == pytest.approx(values.max(), rel=1e-6)
        # The envelope is over non-diverged trials, per stored time.
        env = [r for r in read_csv(tmp_path / "envelope.csv") if r["controller"] == name]
        assert len(env) == 30
        np.testing.assert_allclose([float(r["p95"]) for r in env], np.percentile(results["error"][sel][ok], 95, axis=0), rtol=1e-5)
    for key in ("plot_envelope", "plot_ecdf_mse_x", "plot_ecdf_max_error_x"):
        assert Path(written[key]).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "| IAIBSMC |" in (tmp_path / "summary.md").read_text()


def test_intensity_tables_from_synthetic_results(tmp_path, rng):
    study = mc.parse_study(study_table(kind="intensity", sampling={"trials": 30}, intensity={"parameter": "delay", "values": [0, 4, 8, 12]}))
    results = synthetic_results(study, rng)
    labels = mc.rollout_labels(study, results["index"])
    results["diverged"] = rng.random(study.n_rollouts) < np.array([0.0, 0.2, 0.6, 1.0])[labels[1]]  # rising with the delay
    written, analysis = mc.write_results(study, results, tmp_path)
    curve = [r for r in read_csv(tmp_path / "failure.csv") if r["controller"] == "AIBC"]
    assert [float(r["delay"]) for r in curve] == [0.0, 4.0, 8.0, 12.0]
    rates = [float(r["failure_rate"]) for r in curve]
    half = next(r for r in read_csv(tmp_path / "failure_intensity.csv") if r["controller"] == "AIBC")
    expected, _ = mc.half_failure_intensity([0, 4, 8, 12], rates)
    assert float(half["delay_50"]) == pytest.approx(expected, rel=1e-6)
    assert float(half["ci_low"]) <= float(half["delay_50"]) <= float(half["ci_high"])
    assert float(half["grid_below"]) <= float(half["delay_50"]) <= float(half["grid_above"])
    assert Path(written["plot_failure"]).stat().st_size > 5000
    assert len(read_csv(tmp_path / "trials.csv")) == study.n_rollouts


# --- real runs -----------------------------------------------------------------------------------

ZERO = study_table(sampling={"trials": 3}, uncertainty={"mass": 0, "inertia": 0, "arm_length": 0, "initial": {"position": 0.0}},
                   plots={"envelope_points": 10})


@pytest.fixture(scope="module")
def zero_run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("zero")
    path = write_toml(folder / "zero.toml", ZERO)
    written, analysis = mc.run_study(path, folder / "out", progress=False)
    return path, folder / "out", written, analysis


def test_zero_spread_and_no_extra_disturbance_equal_the_nominal_simulation_exactly(zero_run):
    _, out, _, analysis = zero_run
    study = analysis.study
    assert not study.effect_options.active  # nothing beyond the paper's model is compiled in
    n = study.trials
    scen = load_scenario("hover_d6").scenario
    stacked = jax.tree_util.tree_map(lambda x: jnp.stack([x] * n), scen)
    seeds = jnp.asarray(mc.trial_seeds(study.seed, n))
    for c, name in enumerate(study.controllers):
        gains = jax.tree_util.tree_map(lambda x: jnp.stack([x] * n), load_preset(name, "hover"))
        metrics, traj = quadjax.simulate.simulate_flat(gains, stacked, seeds, PAPER_VEHICLE, PAPER_VEHICLE, study.timing, study.options)
        for m in mc.METRICS:
            np.testing.assert_array_equal(analysis.metrics[m][c, 0], np.asarray(metrics[m]), err_msg=f"{name} {m}")
        error = np.sqrt(np.sum((np.asarray(traj.position)[..., :3] - np.asarray(traj.reference)[..., :3]) ** 2, axis=-1))
        # |p - p_d| from the same positions (its own last bit depends on how XLA fuses the norm)
        np.testing.assert_allclose(analysis.error[c, 0], error, rtol=1e-6, atol=1e-9)
    assert len(set(np.round(analysis.metrics["mse_x"][0, 0], 12))) == n  # the seeds' noise really differs


def test_a_chunk_of_one_controller_holds_its_gains_and_reference_once(zero_run):
    """The study's one reference is held once in every chunk, and so are the gains of a chunk whose
    trials are all one controller's (the engine sizes chunks so, ``Job.group``); a chunk that
    straddles two controllers gives its gains per rollout (the same numbers: the test above)."""
    study = zero_run[3].study
    job = mc.build_job(study)
    per = study.n_rollouts // len(study.controllers)
    assert job.group == per
    one = job.make_inputs(np.arange(per, 2 * per))
    assert isinstance(one[0], quadjax.simulate.Shared) and isinstance(one[1].reference, quadjax.simulate.Shared)
    np.testing.assert_array_equal(one[0].tree.c_i, load_preset(study.controllers[1], "hover").c_i)
    straddling = job.make_inputs(np.arange(per - 1, per + 1))
    assert not isinstance(straddling[0], quadjax.simulate.Shared) and straddling[0].c_i.shape == (2, 6)


def test_same_seed_same_tables_and_resume_after_an_interruption(zero_run, tmp_path, monkeypatch):
    path, ref_out, _, _ = zero_run
    real = engine.make_runner
    calls = []

    def make_runner(job, chunk_size):
        run = real(job, chunk_size)

        def interrupted(indices):
            if calls:
                raise KeyboardInterrupt
            calls.append(indices)
            return run(indices)

        return interrupted

    monkeypatch.setattr(engine, "make_runner", make_runner)
    out = tmp_path / "killed"
    with pytest.raises(Interrupted):
        mc.run_study(path, out, progress=False)
    assert sorted(p.name for p in (out / "chunks").iterdir()) == ["chunk_000000.npz"] and not (out / "trials.csv").exists()
    monkeypatch.undo()
    mc.run_study(path, out, resume=True, progress=False)
    for name in ("trials.csv", "summary.csv", "failure.csv", "envelope.csv", "summary.md"):
        assert (out / name).read_bytes() == (ref_out / name).read_bytes(), name
    # Another seed draws other noise: the tables differ.
    other = write_toml(tmp_path / "other.toml", {**ZERO, "sampling": {**ZERO["sampling"], "seed": 1}})
    mc.run_study(other, tmp_path / "other", progress=False)
    assert (tmp_path / "other" / "trials.csv").read_bytes() != (ref_out / "trials.csv").read_bytes()


def test_cli_runs_a_study(zero_run, tmp_path, capsys):
    path, ref_out, _, _ = zero_run
    assert cli.main(["montecarlo", str(path), "--out", str(tmp_path / "cli"), "--quiet"]) == 0
    captured = capsys.readouterr()
    assert "| IAIBSMC |" in captured.out and f"wrote {tmp_path / 'cli' / 'trials.csv'}" in captured.out
    assert (tmp_path / "cli" / "trials.csv").read_bytes() == (ref_out / "trials.csv").read_bytes()
