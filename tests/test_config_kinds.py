"""The one config dialect across the four kinds (simulate, sweep, study, tune), and a reader nothing gets past.

Every case runs in process through ``quadjax.cli.main`` (or the kind's parser) on a mutation of a
shipped config: exit status 2, exactly one ``quadjax: error:`` line on stderr naming the dotted key,
no traceback, nothing written to ``--out``, no XLA compilation, and no job started (the runners
are patched to fail). One test per row of issue 12's table, one per key of the old dialect, and
a hypothesis generator that mutates every shipped config kind.
"""

from __future__ import annotations

import copy
import os
import math
import sys
import time
import tomllib
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import quadjax.montecarlo
import quadjax.simulate
import quadjax.sweep
import tuning.job
import tuning.search
from quadjax import cli
from quadjax.config import CONFIG_DIR, ConfigError, load_preset, write_gains_file
from quadjax.io import toml_text
from conftest import CompileCounter

COMMANDS = {"simulate": "simulate", "sweeps": "sweep", "studies": "montecarlo", "tuning": "tune"}
SHIPPED = {f"{folder}/{p.stem}": p for folder in COMMANDS for p in sorted((CONFIG_DIR / folder).glob("*.toml"))}
BASES = {name: tomllib.loads(path.read_text()) for name, path in SHIPPED.items()}


def test_writer_round_trips_every_shipped_config():
    for name, table in BASES.items():
        assert tomllib.loads(toml_text(table)) == table, name


@pytest.fixture
def no_job(monkeypatch):
    """Any job that starts is a failure: these configs must all be refused while being read."""

    def forbidden(*args, **kwargs):
        raise AssertionError("a job started for a config that should have been refused")

    monkeypatch.setattr(sys.modules["quadjax.sweep.run"], "run_job", forbidden)
    monkeypatch.setattr(sys.modules["quadjax.montecarlo.run"], "run_job", forbidden)  # the module, not the function run
    monkeypatch.setattr(quadjax.simulate, "simulate_batch", forbidden)
    monkeypatch.setattr(tuning.job, "Problem", forbidden)
    monkeypatch.setattr(tuning.search, "Problem", forbidden)  # the cmaes and sobol jobs build theirs there


_WARM = []


def refused(tmp_path: Path, kind_folder: str, table: dict, *fragments: str, args=()) -> str:
    """Run the kind's command on ``table``; assert the one-line refusal and return the line."""
    import io
    from contextlib import redirect_stderr, redirect_stdout

    if not _WARM:  # the small eager ops that parsing uses compile once; count only what a refusal compiles
        for name, path in SHIPPED.items():
            cli_parse(name, path)
        _WARM.append(True)
    path = tmp_path / "bad.toml"
    path.write_text(toml_text(table) if isinstance(table, dict) else table)
    out, err = io.StringIO(), io.StringIO()
    target = tmp_path / "out"
    with CompileCounter() as compiled, redirect_stdout(out), redirect_stderr(err):
        code = cli.main([COMMANDS[kind_folder], str(path), "--out", str(target), *args])
    text = err.getvalue()
    assert code == 2, (code, text, out.getvalue())
    assert text.startswith("quadjax: error: ") and text.count("\n") == 1, text
    assert "Traceback" not in text + out.getvalue()
    assert out.getvalue() == "", out.getvalue()
    assert compiled.names == [], f"compiled {compiled.names} before refusing the config"
    assert not target.exists(), "a refused config must write nothing"
    for fragment in fragments:
        assert fragment in text, (fragment, text)
    return text


def cli_parse(name, path):
    from quadjax.config import load_simulate
    from quadjax.montecarlo import load_study
    from quadjax.sweep import load_sweep
    from tuning.config import load_tuning

    loader = {"simulate": load_simulate, "sweeps": load_sweep, "studies": load_study, "tuning": load_tuning}[name.split("/")[0]]
    return loader(path)


def base(name: str) -> dict:
    return copy.deepcopy(BASES[name])


SWEEP_GRID, SWEEP_SOBOL = "sweeps/iaibsmc_hover_eps_k", "sweeps/all_controllers_lambda_sobol"
STUDY, STUDY_DELAY, TUNE, SIMULATE = "studies/hover_d6_distribution", "studies/hover_d6_delay_until_failure", "tuning/iaibsmc_hover_d6", "simulate/iaibsmc_hover_d6"


@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_every_shipped_config_parses_in_the_one_dialect(name):
    cli_parse(name, SHIPPED[name])


# --- issue 12, one test per row ------------------------------------------------------------------


def test_row1_a_grid_of_1e12_points_is_refused_before_allocation(tmp_path, no_job):
    table = base(SWEEP_GRID)
    table["vary"][0]["linspace"] = [0.0, 6.0, 1_000_000]
    table["vary"][1] = {"gain": "k", "axes": ["x", "y"], "linspace": [0.25, 8.0, 1_000_000]}
    started = time.perf_counter()
    refused(tmp_path, "sweeps", table, "vary[1].linspace", "memory.max_rollouts", "--max-rollouts")
    assert time.perf_counter() - started < 10.0


def test_row1_the_rollout_limit_is_a_key_and_a_flag(tmp_path, no_job):
    table = base(SWEEP_GRID)  # 7 x 6 points x 8 seeds = 336 rollouts
    table["memory"]["max_rollouts"] = 100
    refused(tmp_path, "sweeps", table, "336 rollouts", "memory.max_rollouts = 100")
    refused(tmp_path, "sweeps", base(SWEEP_GRID), "336 rollouts", "memory.max_rollouts = 300", args=("--max-rollouts", "300"))
    refused(tmp_path, "studies", base(STUDY), "40,000 rollouts", "memory.max_rollouts = 20,000", args=("--max-rollouts", "20000"))
    refused(tmp_path, "tuning", base(TUNE), "optimizer.steps", "memory.max_rollouts = 10", args=("--max-rollouts", "10"))
    refused(tmp_path, "sweeps", base(SWEEP_GRID), "--max-rollouts", ">= 1", args=("--max-rollouts", "0"))
    table = base(SWEEP_GRID)
    table["memory"]["max_rollouts"] = 336  # exactly the job: accepted
    path = tmp_path / "ok.toml"
    path.write_text(toml_text(table))
    assert quadjax.sweep.load_sweep(path).n_rollouts == 336


@pytest.mark.parametrize("budget", [1e30, 10**18, 2**63 - 1])
def test_row2_a_huge_sobol_budget(tmp_path, no_job, budget):
    table = base(SWEEP_SOBOL)
    table["sampling"]["budget"] = budget
    refused(tmp_path, "sweeps", table, "sampling.budget")


@pytest.mark.parametrize("key,spec,fragment", [
    ("linspace", [math.nan, 6.0, 7], "vary[0].linspace[0]"),
    ("linspace", [0.0, math.inf, 7], "vary[0].linspace[1]"),
    ("linspace", [0.0, 6.0, math.nan], "vary[0].linspace"),
    ("logspace", [0.25, math.nan, 6], "vary[0].logspace[1]"),
    ("values", [1.0, math.nan], "vary[0].values[1]"),
])
def test_row3_nan_in_a_grid(tmp_path, no_job, key, spec, fragment):
    table = base(SWEEP_GRID)
    table["vary"][0] = {"gain": "epsilon", "axes": ["x", "y"], key: spec}
    refused(tmp_path, "sweeps", table, fragment, "finite" if "[" in fragment.split(".")[-1] else "")


@pytest.mark.parametrize("value", [[math.nan, 3.0], [0.5, -math.inf], [0.5, 1e39]])
def test_row3_nan_in_a_sampled_range(tmp_path, no_job, value):
    table = base(SWEEP_SOBOL)
    table["vary"][0]["range"] = value
    refused(tmp_path, "sweeps", table, "vary[0].range", "finite")


@pytest.mark.parametrize("value", [1e300, {"uniform": [0.1, 1e300]}, {"normal": [0.3, math.nan]}])
def test_row4_beyond_float32_in_a_study(tmp_path, no_job, value):
    table = base(STUDY)
    table["wind"]["drag_coefficient"] = value
    refused(tmp_path, "studies", table, "wind.drag_coefficient", "finite")


@pytest.mark.parametrize("folder,name,path,value,fragment", [
    ("sweeps", SWEEP_GRID, ("controller", "preset"), ["IAIBSMC", "IAIBSMC"], "controller.preset"),
    ("sweeps", SWEEP_GRID, ("scenario",), ["hover_d6", "hover_d6"], "scenario"),
    ("sweeps", SWEEP_GRID, ("keep",), ["mse_x", "overshoot", "mse_x"], "keep"),
    ("sweeps", SWEEP_GRID, ("seeds",), [0, 0], "seeds"),
    ("sweeps", SWEEP_GRID, ("vary", 0, "values"), [1.0, 1.0], "vary[0].values"),
    ("studies", STUDY, ("controller", "preset"), ["AIBC", "AIBC"], "controller.preset"),
    ("studies", STUDY, ("plots", "ecdf"), ["mse_x", "mse_x"], "plots.ecdf"),
    ("studies", STUDY_DELAY, ("intensity", "values"), [0, 5, 5], "intensity.values"),
    ("tuning", TUNE, ("scenario",), ["hover_d6", "hover_d6"], "scenario"),
    ("tuning", TUNE, ("seeds", "validation"), [10000, 10000], "seeds.validation"),
    ("simulate", SIMULATE, ("controller", "preset"), ["IAIBSMC", "IAIBSMC"], "controller.preset"),
])
def test_row5_duplicates_in_every_kind(tmp_path, no_job, folder, name, path, value, fragment):
    table = base(name)
    inner = table
    for part in path[:-1]:
        inner = inner[part]
    if path[0] == "vary":
        inner.pop("linspace", None)
    inner[path[-1]] = value
    refused(tmp_path, folder, table, fragment, "twice")


@pytest.mark.parametrize("folder,name,mutate,fragment", [
    ("sweeps", SWEEP_SOBOL, lambda t: t["vary"][0].update(linspace=[0.5, 3.0, 4]), "vary[0].linspace"),
    ("sweeps", SWEEP_SOBOL, lambda t: t["vary"][0].update(values=[1.0]), "vary[0].values"),
    ("sweeps", SWEEP_GRID, lambda t: t["vary"][0].update(range=[0.0, 1.0]), "vary[0].range"),
    ("sweeps", SWEEP_GRID, lambda t: t["vary"][1].update(log=True), "vary[1].log"),
    ("sweeps", SWEEP_GRID, lambda t: t["sampling"].update(budget=4), "sampling.budget"),
    ("sweeps", SWEEP_GRID, lambda t: t.update(controller={"gains_file": ["g.toml"], "column": "hover"}), "controller.column"),
    ("sweeps", SWEEP_GRID, lambda t: t.setdefault("integration", {}).update(save_every=10), "integration.save_every"),
    ("studies", STUDY, lambda t: t.update(intensity={"parameter": "wind", "values": [1.0]}), "intensity"),
    ("studies", STUDY, lambda t: t["sampling"].update(method="sobol"), "sampling.method"),
    ("simulate", SIMULATE, lambda t: t.update(memory={"budget_mb": 10}), "memory"),
    ("tuning", TUNE, lambda t: t.update(memory={"budget_mb": 10}), "memory.budget_mb"),
])
def test_row6_keys_that_do_not_apply_are_an_error(tmp_path, no_job, folder, name, mutate, fragment):
    table = base(name)
    mutate(table)
    refused(tmp_path, folder, table, fragment)


@pytest.mark.parametrize("hold", [0.0015, 0.0005])
def test_row7_noise_hold_follows_the_one_rule_in_every_kind(tmp_path, no_job, hold):
    table = base("simulate/custom_wind_gust")
    table["scenario"]["disturbance"]["noise_hold"] = hold
    refused(tmp_path, "simulate", table, "scenario.disturbance.noise_hold", "whole number", "integration.dt")
    study = base(STUDY)
    study["sensors"]["noise_hold"] = hold
    refused(tmp_path, "studies", study, "sensors.noise_hold", "whole number", "integration.dt")


def test_row7_a_named_scenario_at_a_coarser_dt(tmp_path, no_job):
    table = base(SIMULATE)  # hover_d6 holds its noise 10 ms; at dt = 4 ms that is 2.5 steps
    table["integration"].update(dt=0.004, horizon=40.0, save_every=0)
    refused(tmp_path, "simulate", table, "scenarios/hover_d6.disturbance.noise_hold", "whole number")


def test_row11_file_paths_name_their_key(tmp_path, no_job):
    table = base(SIMULATE)
    table["controller"] = {"gains_file": "missing_gains.toml"}
    refused(tmp_path, "simulate", table, "controller.gains_file", "missing_gains.toml", "does not exist")
    (tmp_path / "a_folder").mkdir()
    table["controller"] = {"gains_file": str(tmp_path / "a_folder")}
    refused(tmp_path, "simulate", table, "controller.gains_file", "a_folder", "is a directory")
    bad = tmp_path / "bad_gains.toml"
    write_gains_file(bad, load_preset("IAIBSMC", "hover"))
    bad.write_text(bad.read_text().replace("delta = ", "delta = -"))
    table["controller"] = {"gains_file": str(bad)}
    refused(tmp_path, "simulate", table, "controller.gains_file", "bad_gains.toml", "gains.delta")
    tune = base(TUNE)
    tune["controller"] = {"gains_file": "missing_gains.toml"}
    refused(tmp_path, "tuning", tune, "controller.gains_file", "does not exist")


def test_row11_values_are_echoed_as_written(tmp_path, no_job):
    table = base(SIMULATE)
    table["metrics"]["mse_window"] = 1.0
    line = refused(tmp_path, "simulate", table, "metrics.mse_window", "got 1.0")
    assert "[1.0, 1.0]" not in line
    table = base(SIMULATE)
    table["integration"]["dt"] = math.nan
    refused(tmp_path, "simulate", table, "integration.dt", "got nan")


@pytest.mark.parametrize("path", [("optimizer", "steps"), ("optimizer", "validate_every"), ("optimizer", "patience"),
                                  ("checkpoint", "every"), ("seeds", "batch"), ("report", "seeds"), ("gradient", "segment")])
@pytest.mark.parametrize("value", [1e30, 10**18])
def test_row12_counts_have_upper_bounds_that_say_what_they_are(tmp_path, no_job, path, value):
    table = base(TUNE)
    table.setdefault(path[0], {})[path[1]] = value
    line = refused(tmp_path, "tuning", table, ".".join(path))
    assert "integer" in line


def test_row12_a_huge_count_elsewhere(tmp_path, no_job):
    study = base(STUDY)
    study["sampling"]["trials"] = 10**18
    refused(tmp_path, "studies", study, "sampling.trials", "memory.max_rollouts")
    sweep = base(SWEEP_GRID)
    sweep["seeds"] = 10**18
    refused(tmp_path, "sweeps", sweep, "seeds", "memory.max_rollouts")


# --- the old dialect: every moved key names its replacement ----------------------------------------


OLD_KEYS = [
    ("simulate", SIMULATE, lambda t: t.update(seed=3), "seed", "seeds = [N]"),
    ("simulate", SIMULATE, lambda t: t.update(scenario={"name": "hover_d6"}), "scenario.name", 'scenario = "hover_d6"'),
    ("simulate", SIMULATE, lambda t: t["options"].update(tilt_limit_deg=60.0), "options.tilt_limit_deg", "limits.tilt_deg"),
    ("simulate", SIMULATE, lambda t: t["options"].update(rotor_limits=True), "options.rotor_limits", "[limits]"),
    ("simulate", SIMULATE, lambda t: t["options"].update(rotor_speed_max=2000.0), "options.rotor_speed_max", "limits.rotor_speed_max"),
    ("sweeps", SWEEP_GRID, lambda t: t.update(controllers=["IAIBSMC"]), "controllers", "[controller] preset"),
    ("sweeps", SWEEP_GRID, lambda t: t.update(column="hover"), "column", "controller.column"),
    ("sweeps", SWEEP_GRID, lambda t: t.update(scenarios=["hover_d6"]), "scenarios", "scenario = ["),
    ("sweeps", SWEEP_GRID, lambda t: t.update(output={"format": "csv"}), "output.format", "delete"),
    ("studies", STUDY, lambda t: t.update(trials=10), "trials", "sampling.trials"),
    ("studies", STUDY, lambda t: t.update(seed=1), "seed", "sampling.seed"),
    ("studies", STUDY, lambda t: t.update(output={"envelope_points": 10}), "output.envelope_points", "plots.envelope_points"),
    ("studies", "studies/hover_d6_real_rotors", lambda t: t["actuators"].update(saturation=True), "actuators.saturation", "[limits]"),
    ("studies", "studies/hover_d6_real_rotors", lambda t: t["actuators"].update(rotor_speed_max=3000.0), "actuators.rotor_speed_max",
     "limits.rotor_speed_max"),
    ("tuning", TUNE, lambda t: t["loss"].update(scenarios={"hover_d6": 1.0}), "loss.scenarios", "loss.scenario_weights"),
    ("tuning", TUNE, lambda t: t["loss"].update(mse_window=[20.0, 30.0]), "loss.mse_window", "metrics.mse_window"),
    ("tuning", TUNE, lambda t: t.setdefault("options", {}).update(rotor_limits=True), "options.rotor_limits", "[limits]"),
]


@pytest.mark.parametrize("folder,name,mutate,key,replacement", OLD_KEYS, ids=[f"{c[0]}:{c[3]}" for c in OLD_KEYS])
def test_a_key_of_the_old_dialect_names_its_replacement(tmp_path, no_job, folder, name, mutate, key, replacement):
    table = base(name)
    mutate(table)
    refused(tmp_path, folder, table, key, replacement)


# --- hypothesis: mutations of every shipped config kind ----------------------------------------------

REQUIRED = {"simulate": ("controller", "scenario"), "sweeps": ("controller", "scenario", "vary"),
            "studies": ("controller", "scenario"), "tuning": ("controller", "parameters", "seeds")}
FREE_TABLES = ("failure.above", "parameters", "loss.scenario_weights")  # their keys are names, not fixed keys


def dotted(path) -> str:
    out = ""
    for part in path:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else part)
    return out


def paths(value, path=()):
    """(path, value) of every table, array of tables and leaf; list elements of numbers too."""
    if isinstance(value, dict):
        if path:
            yield path, value
        for k, v in value.items():
            yield from paths(v, (*path, k))
    elif isinstance(value, list) and value and all(isinstance(x, dict) for x in value):
        for i, item in enumerate(value):
            yield from paths(item, (*path, i))
    else:
        yield path, value
        if isinstance(value, list):
            for i, item in enumerate(value):
                if isinstance(item, (int, float)) and not isinstance(item, bool):
                    yield (*path, i), item


def key_path(path) -> tuple:
    """The dotted key a message names: list-of-numbers indices dropped (arrays of tables keep theirs)."""
    while path and isinstance(path[-1], int):
        path = path[:-1]
    return path


def set_at(table, path, value):
    inner = table
    for part in path[:-1]:
        inner = inner[part]
    inner[path[-1]] = value


def delete_at(table, path):
    inner = table
    for part in path[:-1]:
        inner = inner[part]
    del inner[path[-1]]


NUMBER_LEAVES = {name: [(p, v) for p, v in paths(t) if isinstance(v, (int, float)) and not isinstance(v, bool)] for name, t in BASES.items()}
TABLES = {name: [p for p, v in paths(t) if isinstance(v, dict) and dotted(p) not in FREE_TABLES and not (
    len(p) >= 2 and isinstance(v, dict) and set(v) <= {"uniform", "normal"})] for name, t in BASES.items()}
LEAVES = {name: [(p, v) for p, v in paths(t) if not isinstance(v, dict)] for name, t in BASES.items()}
NAME_LISTS = {name: [(p, v) for p, v in paths(t) if isinstance(v, list) and v and all(isinstance(x, (str, int)) and not isinstance(x, bool)
                                                                                   for x in v)]
              for name, t in BASES.items()}


@st.composite
def mutations(draw):
    """(kind folder, table, fragments): one mutation of a shipped config that no reading of the docs accepts."""
    name = draw(st.sampled_from(sorted(BASES)))
    folder = name.split("/")[0]
    table = base(name)
    how = draw(st.sampled_from(["delete required", "unknown key", "wrong type", "bad number", "huge count", "duplicate",
                                "wrong method"]))
    if how == "delete required":
        key = draw(st.sampled_from([k for k in REQUIRED[folder] if k in table]))
        del table[key]
        return folder, table, (f"'{key}'",)
    if how == "unknown key":
        path = draw(st.sampled_from([(), *TABLES[name]]))
        key = draw(st.from_regex(r"zz_[a-z]{1,6}", fullmatch=True))
        target = table
        for part in path:
            target = target[part]
        target[key] = draw(st.one_of(st.integers(0, 3), st.text("abc", max_size=3), st.booleans()))
        return folder, table, ((dotted((*path, key)),) if path else (key,))
    if how == "wrong type":
        path, value = draw(st.sampled_from(LEAVES[name]))
        if path in (("description",),):
            set_at(table, path, 3)
        else:
            set_at(table, path, 3 if isinstance(value, str) else draw(st.sampled_from(["yes", "1.0 s", ""])))
        return folder, table, (dotted(key_path(path)),)
    if how in ("bad number", "huge count"):
        path, value = draw(st.sampled_from(NUMBER_LEAVES[name]))
        if how == "huge count" and isinstance(value, int):
            bad = draw(st.sampled_from([2**63 - 1, 10**18]))
        else:
            bad = draw(st.sampled_from([math.nan, math.inf, -math.inf, 1e39, -3e38 * 10]))
        set_at(table, path, bad)
        return folder, table, (dotted(key_path(path)),)
    if how == "duplicate" and NAME_LISTS[name]:
        path, value = draw(st.sampled_from(NAME_LISTS[name]))
        set_at(table, path, [*value, value[0]])
        return folder, table, (dotted(path), "twice")
    # a key that does not apply to this kind or method
    extra = {
        "simulate": lambda t: (t.setdefault("integration", {}).update(budget_mb=1), ("integration.budget_mb",)),
        "sweeps": lambda t: (t["vary"][0].update(range=[0.1, 1.0]) if "linspace" in t["vary"][0] or "logspace" in t["vary"][0]
                             or "values" in t["vary"][0] else t["vary"][0].update(linspace=[0.1, 1.0, 3]),
                             ("vary[0]",)),
        "studies": lambda t: (t.setdefault("integration", {}).update(save_every=10), ("integration.save_every",)),
        "tuning": lambda t: (t.setdefault("memory", {}).update(budget_mb=10.0), ("memory.budget_mb",)),
    }[folder]
    _, fragments = extra(table)
    return folder, table, fragments


# QUADJAX_MUTATIONS raises the number of examples (the closing notes' counts were made with 2,000), and
# QUADJAX_MUTATION_LOG names a file that receives one "kind<TAB>refused line" row per case.
@settings(max_examples=int(os.environ.get("QUADJAX_MUTATIONS", "120")), deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(mutations())
def test_any_mutation_of_a_shipped_config_is_refused_in_one_line(tmp_path_factory, no_job, case):
    folder, table, fragments = case
    line = refused(tmp_path_factory.mktemp("m"), folder, table, *fragments)
    if os.environ.get("QUADJAX_MUTATION_LOG"):
        with open(os.environ["QUADJAX_MUTATION_LOG"], "a") as log:
            log.write(f"{folder}\t{line.strip()}\n")
