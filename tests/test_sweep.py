"""Gain sweeps (``quadjax.sweep``): bad configs, sampling of the gain points, and the tables.

Bad input must raise ``ConfigError`` naming the field before anything compiles (the rollout
function is patched to fail, and XLA compilations are counted with ``jax.monitoring``), and the
CLI must turn it into one ``quadjax: error:`` line with exit code 2. Sampling is checked against
its definition (Cartesian order, bounds, log-uniformity, Latin-hypercube strata, reproducibility).
The tables are checked against NumPy recomputations from ``rollouts.csv``, on synthetic results
(so that divergence can be set per seed) and on one real, tiny sweep in which one gain point
diverges (k = 5000 makes k dt = 5, past RK4's stability limit of about 2.8 on the reaching term).
"""

from __future__ import annotations

import copy
import csv
import math
import tomllib
from pathlib import Path

import jax
import numpy as np
import pytest

import quadjax.engine
import quadjax.simulate
from quadjax import cli
from quadjax.io import toml_text
from quadjax.config import ConfigError, load_gains_file, load_preset, load_simulate
from quadjax.control import GAIN_NAMES
from quadjax.disturbances import AXES
from quadjax.montecarlo import wilson_interval
from quadjax.sweep import GAIN_COLUMNS, STATISTICS, Varied, parse_sweep, run_sweep, sample_points, write_results
from conftest import CompileCounter

# A valid, tiny sweep: 1 controller x 1 scenario x 2 points x 2 seeds, 0.2 s horizon.
BASE = {
    "controller": {"preset": ["IAIBSMC"]},
    "scenario": ["hover_d1"],
    "seeds": 2,
    "keep": ["mse_x", "peak_tilt"],
    "integration": {"horizon": 0.2},
    "metrics": {"mse_window": [0.1, 0.2], "step_window": [0.0, 0.2]},
    "vary": [{"gain": "epsilon", "axes": ["x", "y"], "values": [1.0, 3.0]}],
    "memory": {"budget_mb": 0.25},
}


def write_toml(path: Path, table: dict) -> Path:
    path.write_text(toml_text(table))
    return path


def edit(**changes) -> dict:
    """BASE with top-level keys replaced (None deletes a key)."""
    table = copy.deepcopy(BASE)
    for key, val in changes.items():
        if val is None:
            table.pop(key, None)
        else:
            table[key] = val
    return table


def vary(*entries) -> list:
    return list(entries)


def test_writer_round_trips(tmp_path):
    table = edit(sampling={"method": "lhs", "budget": 4, "seed": 3},
                 vary=vary({"gain": "k", "range": [0.1, 4.0], "log": True}, {"gain": "delta", "range": [0.01, 0.1]}))
    assert tomllib.loads(write_toml(tmp_path / "c.toml", table).read_text()) == table


# --- bad input ---------------------------------------------------------------------------------

RANDOM4 = {"method": "random", "budget": 4}
BAD = {
    # name: (config, fragments the message must contain)
    "empty values": (edit(vary=vary({"gain": "epsilon", "values": []})), ["vary[0].values"]),
    "linspace n = 0": (edit(vary=vary({"gain": "epsilon", "linspace": [1.0, 3.0, 0]})), ["vary[0].linspace", "n must be"]),
    "logspace n = 0": (edit(vary=vary({"gain": "k", "logspace": [0.1, 3.0, 0]})), ["vary[0].logspace"]),
    "unknown gain": (edit(vary=vary({"gain": "kappa", "values": [1.0]})), ["vary[0].gain", "kappa", "epsilon"]),
    "linspace min > max": (edit(vary=vary({"gain": "k", "linspace": [3.0, 1.0, 4]})), ["vary[0].linspace", "min"]),
    "range min > max": (edit(sampling=RANDOM4, vary=vary({"gain": "k", "range": [3.0, 1.0]})), ["vary[0].range", "min"]),
    "budget 0": (edit(sampling={"method": "lhs", "budget": 0}, vary=vary({"gain": "k", "range": [1.0, 2.0]})), ["sampling.budget", ">= 1"]),
    "budget negative": (edit(sampling={"method": "random", "budget": -5}, vary=vary({"gain": "k", "range": [1.0, 2.0]})), ["sampling.budget"]),
    "sobol without budget": (edit(sampling={"method": "sobol"}, vary=vary({"gain": "k", "range": [1.0, 2.0]})), ["sampling.budget", "sobol"]),
    "memory budget zero": (edit(memory={"budget_mb": 0}), ["memory.budget_mb"]),
    "memory too small for one rollout": (edit(memory={"budget_mb": 0.01}), ["memory.budget_mb", "too small for one rollout"]),
    "unknown top-level key": (edit(colour="red"), ["'colour'", "allowed keys"]),
    "unknown metric in keep": (edit(keep=["mse_x", "mse_q"]), ["keep", "mse_q"]),
    "unknown controller": (edit(controller={"preset": ["IAIBSMC", "PID"]}), ["controller.preset", "PID"]),
    "unknown scenario": (edit(scenario=["hover_d9"]), ["scenario", "hover_d9", "hover_d6"]),
    "unknown sampling method": (edit(sampling={"method": "halton", "budget": 4}), ["sampling.method", "sobol"]),
    "unknown key in vary": (edit(vary=vary({"gain": "k", "value": [1.0]})), ["vary[0].value"]),
    "unknown axis": (edit(vary=vary({"gain": "k", "axes": ["w"], "values": [1.0]})), ["vary[0].axes"]),
    "axes on delta": (edit(vary=vary({"gain": "delta", "axes": ["x"], "values": [0.05]})), ["vary[0].axes"]),
    "negative gain": (edit(vary=vary({"gain": "k", "values": [1.0, -1.0]})), ["vary[0]", ">= 0"]),
    "range on a grid": (edit(vary=vary({"gain": "k", "range": [1.0, 2.0]})), ["vary[0]", "range"]),
    "same gain twice": (edit(vary=vary({"gain": "k", "axes": ["x", "y"], "values": [1.0]}, {"gain": "k", "axes": ["y"], "values": [2.0]})), ["vary", "same gain"]),
    "no vary": (edit(vary=None), ["'vary'"]),
    "seeds 0": (edit(seeds=0), ["seeds"]),
    "seed beyond uint32": (edit(seeds=[0, 2**32]), ["seeds", "2^32 - 1"]),
    "objective not kept": (edit(objective={"metric": "mse_y"}), ["objective.metric"]),
    "heatmap of an unvaried gain": (edit(plots={"heatmap": ["epsilon[x,y]", "k"]}), ["plots.heatmap"]),
    "step window past the horizon": (edit(metrics={"mse_window": [0.1, 0.2]}), ["step_window"]),
}


@pytest.fixture
def no_rollouts(monkeypatch):
    """Make any rollout fail loudly, so a bad config that reached the simulator is a failure."""

    def forbidden(*args, **kwargs):
        raise AssertionError("simulate_rollouts was called for a bad config")

    monkeypatch.setattr(quadjax.simulate, "simulate_rollouts", forbidden)
    monkeypatch.setattr(quadjax.engine, "simulate_rollouts", forbidden)



@pytest.mark.parametrize("case", list(BAD))
def test_bad_config_is_refused_before_anything_compiles(case, tmp_path, no_rollouts):
    table, fragments = BAD[case]
    path = write_toml(tmp_path / "bad.toml", table)
    parse_sweep(copy.deepcopy(BASE))  # warm up the small eager ops that parsing uses
    with CompileCounter() as compiled, pytest.raises(ConfigError) as info:
        run_sweep(path, tmp_path / "out", progress=False)
    message = str(info.value)
    assert all(f in message for f in fragments), message
    assert compiled.names == [], f"compiled {compiled.names} before refusing the config"
    assert not (tmp_path / "out").exists(), "a refused config must write nothing"


@pytest.mark.parametrize("case", ["empty values", "unknown gain", "range min > max", "budget 0", "memory too small for one rollout", "unknown scenario"])
def test_cli_reports_bad_config_in_one_line(case, tmp_path, capsys, no_rollouts):
    table, fragments = BAD[case]
    path = write_toml(tmp_path / "bad.toml", table)
    code = cli.main(["sweep", str(path), "--out", str(tmp_path / "out")])
    captured = capsys.readouterr()
    assert code == 2
    assert captured.err.startswith("quadjax: error: ") and captured.err.count("\n") == 1, captured.err
    assert "Traceback" not in captured.err + captured.out
    assert all(f in captured.err for f in fragments), captured.err
    assert not (tmp_path / "out").exists()


def test_output_folder_that_is_a_file(tmp_path, capsys, no_rollouts):
    path = write_toml(tmp_path / "ok.toml", BASE)
    target = tmp_path / "results.txt"
    target.write_text("not a folder\n")
    with pytest.raises(ConfigError, match="output folder .*results.txt.* is a file"):
        run_sweep(path, target, progress=False)
    assert cli.main(["sweep", str(path), "--out", str(target)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("quadjax: error: output folder") and err.count("\n") == 1 and "Traceback" not in err
    assert target.read_text() == "not a folder\n"
    with pytest.raises(ConfigError, match="output folder .*results.txt/run.* cannot be created"):
        run_sweep(path, target / "run", progress=False)  # a parent that is a file


# --- sampling ----------------------------------------------------------------------------------


def test_grid_is_the_cartesian_product_last_gain_fastest():
    table = edit(vary=vary(
        {"gain": "epsilon", "axes": ["x", "y"], "values": [1.0, 2.0]},
        {"gain": "k", "linspace": [0.0, 1.0, 3]},
        {"gain": "delta", "logspace": [0.01, 1.0, 3]},
    ))
    sweep = parse_sweep(table)
    expected = [(e, k, d) for e in (1.0, 2.0) for k in (0.0, 0.5, 1.0) for d in (0.01, 0.1, 1.0)]
    np.testing.assert_allclose(sweep.points, np.array(expected), rtol=1e-12)
    assert [v.label for v in sweep.varied] == ["epsilon[x,y]", "k", "delta"]
    assert sweep.varied[1].axes == tuple(range(6))  # no axes = all six, tied
    assert sweep.n_rollouts == 1 * 1 * 18 * 2


def test_grid_points_are_computed_per_index_not_materialised():
    """A grid of 10^12 points (within a raised max_rollouts) is read without building it; any rows
    asked for equal the Cartesian product's, and a rollout's gain vector is the preset with them."""
    from quadjax.sweep import gain_rows, preset_table

    table = edit(seeds=[0], vary=vary(
        {"gain": "epsilon", "linspace": [0.0, 6.0, 1_000_000]},
        {"gain": "k", "linspace": [0.0, 6.0, 1_000_000]},
    ))
    sweep = parse_sweep(table, max_rollouts=10**13)
    assert sweep.n_points == 10**12 and sweep.samples is None and "points" not in vars(sweep)
    rows = np.array([0, 1, 999_999, 10**6, 10**12 - 1])
    step = 6.0 / 999_999
    expected = np.array([[0.0, 0.0], [0.0, step], [0.0, 6.0], [step, 0.0], [6.0, 6.0]])
    np.testing.assert_allclose(sweep.points_at(rows), expected, rtol=1e-9, atol=1e-12)
    gains = gain_rows(sweep, preset_table(sweep), np.zeros(len(rows), int), rows)
    epsilon = GAIN_COLUMNS.index("epsilon_x")
    k = GAIN_COLUMNS.index("k_x")
    np.testing.assert_allclose(gains[:, epsilon : epsilon + 6], np.repeat(expected[:, :1], 6, axis=1), atol=1e-12)
    np.testing.assert_allclose(gains[:, k : k + 6], np.repeat(expected[:, 1:], 6, axis=1), atol=1e-12)
    others = [i for i in range(len(GAIN_COLUMNS)) if not (epsilon <= i < epsilon + 6 or k <= i < k + 6)]
    np.testing.assert_array_equal(gains[:, others], np.repeat(preset_table(sweep)[:1, others], len(rows), axis=0))


def test_a_sweep_from_gains_files_varies_only_the_named_gains(tmp_path):
    """controller.gains_file (a list in a sweep): the gains not varied are the file's, not Table II's."""
    from quadjax.config import load_gains_file, load_preset, write_gains_file
    from quadjax.sweep import gain_rows, load_sweep, preset_table

    tuned = load_preset("IAIBSMC", "hover")._replace(c_i=load_preset("IAIBSMC", "hover").c_i * 1.5, delta=0.07)
    write_gains_file(tmp_path / "tuned.toml", tuned)
    write_gains_file(tmp_path / "paper.toml", load_preset("AIBC", "tracking"))
    config = write_toml(tmp_path / "s.toml", edit(controller={"gains_file": ["tuned.toml", "paper.toml"]}))  # relative to the config
    sweep = load_sweep(config)
    assert sweep.controllers == ("tuned", "paper") and sweep.n_rollouts == 2 * 2 * 2
    rows = gain_rows(sweep, preset_table(sweep), np.array([0, 0, 1]), np.array([0, 1, 1]))
    epsilon = GAIN_COLUMNS.index("epsilon_x")
    for row, gains, value in zip(rows, [tuned, tuned, load_gains_file(tmp_path / "paper.toml")], [1.0, 3.0, 3.0]):
        expected = np.concatenate([np.asarray(getattr(gains, g), dtype=float).reshape(-1) for g in GAIN_NAMES])
        expected[epsilon : epsilon + 2] = value  # the varied gain, on x and y only
        np.testing.assert_allclose(row, expected, rtol=1e-6)
    with pytest.raises(ConfigError, match=r"controller.gains_file\[1\] = .*no_such.toml.* does not exist"):
        parse_sweep(edit(controller={"gains_file": [str(tmp_path / "tuned.toml"), str(tmp_path / "no_such.toml")]}))
    from quadjax.config import parse_controller

    with pytest.raises(ConfigError, match=r"controller.gains_file must be one path here .*got \["):
        parse_controller({"controller": {"gains_file": ["tuned.toml"]}}, "simulate", tmp_path)
    with pytest.raises(ConfigError, match=r"controller.gains_file must be a path or a non-empty list of paths; got \[\]"):
        parse_sweep(edit(controller={"gains_file": []}))
    with pytest.raises(ConfigError, match='two files are named "tuned"'):
        parse_sweep(edit(controller={"gains_file": [str(tmp_path / "tuned.toml"), str(tmp_path / "tuned.toml")]}))


def test_a_table_of_gain_sets_is_the_sweeps_points(tmp_path):
    """sampling.method = "table": the rows of a CSV are the gain points (columns: gain, gain_axis, gain[axes], delta)."""
    from quadjax.sweep import gain_rows, load_sweep, preset_table

    (tmp_path / "points.csv").write_text("k_x,\"epsilon[x,y]\",delta\n0.5,2.0,0.05\n1.5,3.0,0.1\n\n2.5,4.0,0.2\n")
    table = edit(sampling={"method": "table", "file": "points.csv"}, vary=None)
    sweep = load_sweep(write_toml(tmp_path / "s.toml", table))
    assert [v.label for v in sweep.varied] == ["k[x]", "epsilon[x,y]", "delta"] and sweep.n_points == 3
    np.testing.assert_array_equal(sweep.points, [[0.5, 2.0, 0.05], [1.5, 3.0, 0.1], [2.5, 4.0, 0.2]])
    rows = gain_rows(sweep, preset_table(sweep), np.zeros(3, int), np.arange(3))
    preset = preset_table(sweep)[0]
    k, epsilon = GAIN_COLUMNS.index("k_x"), GAIN_COLUMNS.index("epsilon_x")
    np.testing.assert_array_equal(rows[:, k], [0.5, 1.5, 2.5])
    np.testing.assert_array_equal(rows[:, k + 1], [preset[k + 1]] * 3)  # k_y is not in the table
    np.testing.assert_array_equal(rows[:, epsilon : epsilon + 2], [[2.0, 2.0], [3.0, 3.0], [4.0, 4.0]])
    np.testing.assert_array_equal(rows[:, -1], [0.05, 0.1, 0.2])
    edited = tmp_path / "points.csv"
    digest = sweep.identity["points_table"]
    edited.write_text("k_x,\"epsilon[x,y]\",delta\n0.5,2.0,0.05\n")
    assert load_sweep(tmp_path / "s.toml").identity["points_table"] != digest  # an edited table is another job

    def refused(text, *fragments, **changes):
        (tmp_path / "bad.csv").write_text(text)
        config = write_toml(tmp_path / "bad.toml", {**edit(sampling={"method": "table", "file": "bad.csv"}, vary=None), **changes})
        with pytest.raises(ConfigError) as info:
            load_sweep(config)
        for fragment in fragments:
            assert fragment in str(info.value), (fragment, str(info.value))

    refused("k_w\n1.0\n", "sampling.file", "unknown column", "k_w")
    refused("kk\n1.0\n", "unknown column", "kk")
    refused("delta[x]\n1.0\n", "delta is one scalar")
    refused("k\nnan\n", "row 2, column k", "finite number >= 0", "nan")
    refused("k\n-1\n", "row 2, column k", "-1")
    refused("c_i\n0\n", "> 0 for c_i and delta")
    refused("k,k_x\n1,2\n", "k and k[x] set the same gain on the same axis")
    refused("k\n", "at least one row")
    refused("k,delta\n1\n", "row 2 has 1 values for 2 columns")
    refused("k\n1\n", "vary does not apply", vary=[{"gain": "k", "values": [1.0]}])
    refused("k\n1\n", "sampling.budget is for method = random", sampling={"method": "table", "file": "bad.csv", "budget": 3})
    with pytest.raises(ConfigError, match="sampling.file = .*missing.csv.* does not exist"):
        parse_sweep(edit(sampling={"method": "table", "file": str(tmp_path / "missing.csv")}, vary=None))
    with pytest.raises(ConfigError, match=r"sampling.file is for method = \"table\""):
        parse_sweep(edit(sampling={"method": "grid", "file": "x.csv"}))


def unit_coordinates(points: np.ndarray, varied) -> np.ndarray:
    """Map sampled points back to [0, 1] per dimension (in log space for log = true)."""
    low = np.array([v.low for v in varied])
    high = np.array([v.high for v in varied])
    logs = np.array([v.log for v in varied])
    with np.errstate(divide="ignore", invalid="ignore"):
        log_unit = (np.log(points) - np.log(low)) / (np.log(high) - np.log(low))
    return np.where(logs, log_unit, (points - low) / (high - low))


SAMPLED = (
    {"gain": "k", "axes": ["x", "y"], "range": [0.01, 100.0], "log": True},
    {"gain": "epsilon", "range": [0.5, 6.0]},
    {"gain": "delta", "range": [0.02, 0.2], "log": True},
)


@pytest.mark.parametrize("method", ["random", "lhs", "sobol"])
def test_sampled_points_in_bounds_and_reproducible(method):
    budget = 64
    table = edit(sampling={"method": method, "budget": budget, "seed": 7}, vary=vary(*SAMPLED))
    sweep = parse_sweep(table)
    points = sweep.points
    assert points.shape == (budget, 3)
    for d, v in enumerate(sweep.varied):
        assert np.all(points[:, d] >= v.low) and np.all(points[:, d] <= v.high), v.label
    assert len(np.unique(points[:, 1])) == budget  # distinct samples
    np.testing.assert_array_equal(parse_sweep(copy.deepcopy(table)).points, points)
    other = edit(sampling={"method": method, "budget": budget, "seed": 8}, vary=vary(*SAMPLED))
    assert not np.allclose(parse_sweep(other).points, points)
    assert sweep.n_rollouts == budget * 2


@pytest.mark.parametrize("method", ["random", "lhs", "sobol"])
def test_log_ranges_are_sampled_log_uniformly(method):
    # On [0.01, 100] the geometric midpoint is 1: log-uniform puts half the points below it, a
    # uniform draw about 1 %. Each decade should hold about a quarter of the points.
    varied = (Varied("k", (0,), None, 0.01, 100.0, True), Varied("epsilon", (0,), None, 0.01, 100.0, False))
    points = sample_points(varied, method, 1024, 0)
    below = (points < 1.0).mean(axis=0)
    assert abs(below[0] - 0.5) < 0.06 and below[1] < 0.03
    decades = np.histogram(np.log10(points[:, 0]), bins=[-2, -1, 0, 1, 2])[0] / 1024
    np.testing.assert_allclose(decades, 0.25, atol=0.06)


@pytest.mark.parametrize("budget", [5, 16, 37])
def test_latin_hypercube_holds_one_point_per_stratum(budget):
    varied = tuple(_parse(v) for v in SAMPLED)
    points = sample_points(varied, "lhs", budget, 11)
    strata = np.floor(unit_coordinates(points, varied) * budget).astype(int)
    for d in range(len(varied)):  # each of the `budget` equal bins (log bins when log = true) exactly once
        assert sorted(strata[:, d]) == list(range(budget)), varied[d].label


def test_sobol_power_of_two_is_balanced():
    # A scrambled Sobol' set of 2^m points is a (0, m, 1)-net in each coordinate: one point per 1/2^m bin.
    varied = tuple(_parse(v) for v in SAMPLED)
    points = sample_points(varied, "sobol", 32, 3)
    strata = np.floor(unit_coordinates(points, varied) * 32).astype(int)
    for d in range(len(varied)):
        assert sorted(strata[:, d]) == list(range(32))


def _parse(entry: dict) -> Varied:
    return parse_sweep(edit(sampling={"method": "random", "budget": 1}, vary=vary(entry))).varied[0]


# --- tables ------------------------------------------------------------------------------------


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def as_float(text: str) -> float:
    return float(text)  # 'nan' parses too


def check_tables(sweep, out: Path) -> dict:
    """Everything the tables promise, recomputed with NumPy from rollouts.csv; returns the parsed tables."""
    rollouts = read_csv(out / "rollouts.csv")
    header = list(rollouts[0])
    assert header == ["controller", "scenario", "point", *GAIN_COLUMNS, "seed", *sweep.keep, "diverged", "divergence_time"]
    assert len(rollouts) == sweep.n_rollouts
    labels = {(r["controller"], r["scenario"], int(r["point"]), int(r["seed"])) for r in rollouts}
    assert len(labels) == sweep.n_rollouts  # every combination once: none lost, none duplicated
    assert {r["diverged"] for r in rollouts} <= {"0", "1"}

    # Every gain column: the preset with the varied values substituted on their axes.
    for r in rollouts:
        base = load_preset(r["controller"], sweep.column)
        point = sweep.points[int(r["point"])]
        for name in GAIN_NAMES:
            expected = np.atleast_1d(np.asarray(getattr(base, name), dtype=float)).copy()
            for d, v in enumerate(sweep.varied):
                if v.gain == name:
                    expected[list(v.axes) if v.axes else 0] = point[d]
            got = [as_float(r[name])] if name == "delta" else [as_float(r[f"{name}_{a}"]) for a in AXES]
            np.testing.assert_allclose(got, expected, rtol=1e-6, err_msg=f"{name} of {r}")

    aggregate = read_csv(out / "aggregate.csv")
    assert len(aggregate) == len(sweep.controllers) * len(sweep.scenarios) * len(sweep.points)
    for row in aggregate:
        group = [r for r in rollouts if (r["controller"], r["scenario"], r["point"]) == (row["controller"], row["scenario"], row["point"])]
        assert len(group) == len(sweep.seeds) == int(row["n_seeds"])
        diverged = np.array([r["diverged"] == "1" for r in group])
        np.testing.assert_allclose(as_float(row["divergence_rate"]), diverged.mean(), rtol=1e-6)
        low, high = wilson_interval(diverged.sum(), len(diverged))
        np.testing.assert_allclose([as_float(row["divergence_low"]), as_float(row["divergence_high"])], [low, high], rtol=1e-6)
        assert as_float(row["divergence_low"]) <= diverged.mean() <= as_float(row["divergence_high"])
        for d, v in enumerate(sweep.varied):
            np.testing.assert_allclose(as_float(row[v.label]), sweep.points[int(row["point"]), d], rtol=1e-6)
        for m in sweep.keep:
            healthy = np.array([as_float(r[m]) for r, bad in zip(group, diverged) if not bad])
            expected = {"mean": np.mean, "median": np.median, "p95": lambda x: np.percentile(x, 95), "worst": np.max}
            for stat in STATISTICS:
                got = as_float(row[f"{m}_{stat}"])
                if healthy.size == 0:
                    assert math.isnan(got), f"{m}_{stat} of an all-diverged point must be nan, got {got}"
                else:
                    np.testing.assert_allclose(got, expected[stat](healthy), rtol=2e-6, atol=1e-12, err_msg=f"{m}_{stat} {row}")

    # The best point per controller: lowest objective (mean over scenarios) among points that never diverged.
    metric, statistic = sweep.objective
    best = read_csv(out / "best.csv")
    for controller in sweep.controllers:
        rows = [r for r in aggregate if r["controller"] == controller]
        score, unsafe = {}, {}
        for r in rows:
            p = int(r["point"])
            score.setdefault(p, []).append(as_float(r[f"{metric}_{statistic}"]))
            unsafe[p] = unsafe.get(p, False) or as_float(r["divergence_rate"]) > 0
        safe = [p for p in score if not unsafe[p]] or list(score)
        winner = min(safe, key=lambda p: (np.nanmean(score[p]) if not np.all(np.isnan(score[p])) else np.inf, p))
        first = [r for r in best if r["controller"] == controller and r["rank"] == "1"]
        assert len(first) == 1 and int(first[0]["point"]) == winner, (first, score)

        gains = load_gains_file(out / f"best_gains_{controller}.toml")
        row = next(r for r in rollouts if r["controller"] == controller and int(r["point"]) == winner)
        for name in GAIN_NAMES:
            expected = [as_float(row[name])] if name == "delta" else [as_float(row[f"{name}_{a}"]) for a in AXES]
            np.testing.assert_allclose(np.atleast_1d(np.asarray(getattr(gains, name), float)), expected, rtol=1e-6, err_msg=name)
    return {"rollouts": rollouts, "aggregate": aggregate, "best": best}


def test_tables_from_synthetic_results_with_partial_divergence(tmp_path, rng):
    # Two controllers, two scenarios, a 3 x 2 grid, 5 seeds; metrics and divergence drawn at
    # random (some points lose a few seeds, one loses all of them in one scenario).
    table = edit(controller={"preset": ["AIBC", "IAIBSMC"]}, scenario=["hover_d1", "hover_d6"], seeds=5,
                 keep=["mse_x", "overshoot", "peak_tilt"], objective={"metric": "peak_tilt", "statistic": "p95"},
                 vary=vary({"gain": "c_i", "axes": ["x"], "values": [0.5, 1.0, 2.0]}, {"gain": "delta", "values": [0.02, 0.05]}))
    sweep = parse_sweep(table)
    n = sweep.n_rollouts
    diverged = rng.random(n) < 0.2
    diverged[: len(sweep.seeds)] = True  # AIBC, hover_d1, point 0: every seed diverged
    results = {"index": np.arange(n), "diverged": diverged, "divergence_time": np.where(diverged, rng.random(n), 0.0)}
    for m in sweep.keep:
        results[m] = rng.lognormal(size=n).astype(np.float32)
    written = write_results(sweep, results, tmp_path)
    tables = check_tables(sweep, tmp_path)
    assert sum(r["diverged"] == "1" for r in tables["rollouts"]) == diverged.sum()
    assert any(0 < as_float(r["divergence_rate"]) < 1 for r in tables["aggregate"])  # the statistics really drop seeds
    assert {"heatmap_AIBC_hover_d1", "heatmap_IAIBSMC_hover_d6"} <= set(written)
    for path in written.values():
        assert Path(path).is_file() and Path(path).stat().st_size > 0
        if str(path).endswith(".png"):
            assert Path(path).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_aggregates_ignore_rollout_order(tmp_path, rng):
    # The engine hands back chunks in order, but the statistics must not depend on it.
    sweep = parse_sweep(edit(seeds=4, vary=vary({"gain": "k", "values": [0.5, 1.0, 2.0]})))
    n = sweep.n_rollouts
    results = {"index": np.arange(n), "diverged": rng.random(n) < 0.3, "divergence_time": np.zeros(n)}
    for m in sweep.keep:
        results[m] = rng.random(n).astype(np.float32)
    for name in ("ordered", "shuffled"):
        (tmp_path / name).mkdir()
    write_results(sweep, results, tmp_path / "ordered")
    order = rng.permutation(n)
    write_results(sweep, {k: v[order] for k, v in results.items()}, tmp_path / "shuffled")
    assert (tmp_path / "ordered" / "aggregate.csv").read_bytes() == (tmp_path / "shuffled" / "aggregate.csv").read_bytes()


@pytest.fixture(scope="module")
def diverging_sweep(tmp_path_factory):
    """A real sweep (0.2 s) whose chunks mix healthy points with one that diverges (k = 5000 on every axis)."""
    tmp = tmp_path_factory.mktemp("diverging")
    table = edit(controller={"preset": ["IAIBSMC", "AIBC"]}, scenario=["hover_d1", "hover_d6"], seeds=2,
                 vary=vary({"gain": "k", "values": [1.0, 5000.0]}, {"gain": "lambda_i", "axes": ["x", "y"], "values": [0.3, 0.8]}),
                 memory={"budget_mb": 0.5})
    path = write_toml(tmp / "diverging.toml", table)
    out = tmp / "out"
    written = run_sweep(path, out, progress=False)
    return parse_sweep(table), path, out, written


def test_sweep_with_diverging_points_completes_with_rows_flagged(diverging_sweep):
    sweep, _, out, written = diverging_sweep
    tables = check_tables(sweep, out)
    assert len(list((out / "chunks").glob("chunk_*.npz"))) == math.ceil(sweep.n_rollouts / 8)
    for r in tables["rollouts"]:
        bad = as_float(r["k_x"]) > 100
        assert r["diverged"] == ("1" if bad else "0"), r
        assert (0 < as_float(r["divergence_time"]) <= 0.2) == bad
        assert all(math.isfinite(as_float(r[m])) for m in sweep.keep)  # frozen at the last valid state
    for r in tables["aggregate"]:
        bad = as_float(r["k"]) > 100
        assert as_float(r["divergence_rate"]) == (1.0 if bad else 0.0)
        values = [as_float(r[f"{m}_{s}"]) for m in sweep.keep for s in STATISTICS]
        assert all(math.isnan(v) for v in values) if bad else all(math.isfinite(v) for v in values), r
    for r in tables["best"]:
        if r["rank"] == "1":
            assert as_float(r["k"]) == 1.0 and as_float(r["divergence_rate"]) == 0.0
    assert any(name.startswith("heatmap_") for name in written) and any(name.startswith("slice_") for name in written)


def test_best_gains_file_is_accepted_by_simulate(diverging_sweep, tmp_path):
    _, _, out, _ = diverging_sweep
    config = tmp_path / "sim.toml"
    config.write_text(f'scenario = "hover_d1"\n[controller]\ngains_file = "{out / "best_gains_IAIBSMC.toml"}"\n')
    experiment = load_simulate(config)
    assert experiment.label == "best_gains_IAIBSMC"
    assert float(np.asarray(experiment.gains.k)[0]) == 1.0


def test_cli_runs_and_refuses_to_overwrite(diverging_sweep, tmp_path, capsys):
    sweep, path, out, _ = diverging_sweep
    target = tmp_path / "cli"
    assert cli.main(["sweep", str(path), "--out", str(target), "--quiet"]) == 0  # the same shapes: no new compile
    captured = capsys.readouterr()
    assert f"wrote {target / 'rollouts.csv'}" in captured.out and captured.err == ""
    assert (target / "rollouts.csv").read_bytes() == (out / "rollouts.csv").read_bytes()
    assert cli.main(["sweep", str(path), "--out", str(target)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("quadjax: error:") and "--resume" in err and err.count("\n") == 1
