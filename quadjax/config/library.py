"""What config names stand for: presets (Table II), gains files, named scenarios, and every default.

Files:
- a **gains file** or preset column: the gain keys of ``GAIN_NAMES``, each a number or a list of
  six numbers over (x, y, z, phi, theta, psi); ``delta`` a number;
- a **preset** (``configs/presets/*.toml``): ``controller`` plus ``[hover]`` and ``[tracking]``
  gain tables (Table II);
- a **scenario** (``configs/scenarios/*.toml``): reference, disturbance parts, initial state,
  horizon and default metric windows.

``DEFAULTS`` and ``default_windows`` are the one place where a default lives; the blocks of
``quadjax.config.blocks`` and the paper runs read them from here.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import jax.numpy as jnp

from quadjax.closed_loop import Scenario
from quadjax.control import GAIN_NAMES, Gains, make_gains
from quadjax.disturbances import AXES, BASE_DISTURBANCE, Disturbance, make_disturbance
from quadjax.errors import ConfigError
from quadjax.references import Reference, ellipse, hover, spiral

from quadjax.config.readers import check_keys, load_toml, read_choice, read_number, read_vector, show

CONFIG_DIR = Path(os.environ.get("QUADJAX_CONFIGS", Path(__file__).resolve().parent.parent.parent / "configs"))
CONTROLLERS = ("AIBC", "IAIBC", "IAIIBC", "IAIBSMC")
COLUMNS = ("hover", "tracking")
REFERENCE_KINDS = ("hover", "ellipse", "spiral", "custom")
PART_KINDS = {
    "pulse": ("amplitude", "start", "width"),
    "step": ("amplitude", "time"),
    "sine": ("amplitude", "frequency", "phase"),
    "noise": ("std",),
}
METRIC_KEYS = ("mse_window", "max_error_window", "step_window", "steady_state_window", "step_axis")

DEFAULTS = {
    "controller.column": "hover",
    "integration.dt": 1e-3,  # s, the paper's step (NOTES.md section 5)
    "scenario.horizon": 40.0,  # s, when a scenario file gives none
    "scenario.noise_hold": 0.01,  # s, sample-and-hold of the white noise w(t)
    "metrics.step_axis": "x",
    "options.k_estimate": "measured",
    "options.attitude_derivatives": "filter",
    "options.filter_frequency": 200.0,  # rad/s
    "options.filter_damping": 0.9,
    "limits.tilt_deg": 90.0,  # deg: no bound beyond asin's range
    "limits.rotor_speed_min": 0.0,  # rad/s
    "limits.rotor_speed_max": 3000.0,  # rad/s
    "limits.divergence_position_error": 10.0,  # m, the fly-away bound (quadjax.rollout.DIVERGENCE_POSITION_ERROR)
    "memory.max_rollouts": 10_000_000,  # refuse a larger job unless raised (memory.max_rollouts or --max-rollouts)
}


def default_windows(horizon: float, scenario: dict | None = None) -> dict:
    """The metric windows (s) of a run of ``horizon`` s: the scenario file's, else these.

    mse: eq. (46)'s (20, 30) s when the run is that long, else the whole run; max_error and step:
    the whole run; steady_state: the last 5 s. The tuning loss's max-error window defaults to its
    MSE window instead (``tuning.config``).
    """
    scenario = scenario or {}
    return {
        "mse_window": tuple(scenario.get("mse_window", (20.0, 30.0) if horizon >= 30 else (0.0, horizon))),
        "max_error_window": tuple(scenario.get("max_error_window", (0.0, horizon))),
        "step_window": tuple(scenario.get("step_window", (0.0, horizon))),
        "steady_state_window": tuple(scenario.get("steady_state_window", (max(horizon - 5.0, 0.0), horizon))),
    }




def parse_gains(table: dict, where: str = "gains") -> Gains:
    """A gain table: every name of ``GAIN_NAMES``; c_i > 0, the others >= 0, delta > 0."""
    check_keys(table, GAIN_NAMES, where, required=GAIN_NAMES)
    values = {}
    for name in GAIN_NAMES:
        if name == "delta":
            values[name] = read_number(table, name, where, positive=True)
        else:
            values[name] = read_vector(table, name, where, 6, nonnegative=name != "c_i")  # c_i: > 0, below
    if any(v <= 0 for v in values["c_i"]):
        raise ConfigError(f"{where}.c_i must be > 0 on every axis, got {list(values['c_i'])}")
    return make_gains(**values)


def gains_to_table(gains: Gains) -> dict:
    """Inverse of ``parse_gains`` (for writing gains files)."""
    import numpy as np

    # The shortest decimal that round-trips in the gains' own dtype: float32 0.004 is written
    # as 0.004, not 0.004000000189989805.
    shortest = lambda v: float(str(v))
    out = {}
    for name in GAIN_NAMES:
        value = np.asarray(getattr(gains, name))
        out[name] = shortest(value[()]) if value.ndim == 0 else [shortest(v) for v in value]
    return out


def write_gains_file(path, gains: Gains, comment: str = "") -> None:
    """Write a gains file that ``simulate`` and ``reproduce`` accept (atomically, ``quadjax.io``)."""
    lines = [f"# {line}" for line in comment.splitlines()] + ["[gains]"]
    for name, value in gains_to_table(gains).items():
        text = repr(value) if isinstance(value, float) else "[" + ", ".join(repr(v) for v in value) + "]"
        lines.append(f"{name} = {text}")
    from quadjax.io import atomic_write_text

    atomic_write_text(path, "\n".join(lines) + "\n")


def load_gains_file(path, key: str | None = None) -> Gains:
    """A gains file; ``key`` (``controller.gains_file``) is named in the errors when the path came from a config."""
    where = f"{key} = {show(str(path))}: " if key else ""
    path = Path(path)
    if key and not path.is_file():
        raise ConfigError(f"{where}{path} {'is a directory, not a file' if path.is_dir() else 'does not exist'}")
    try:
        table = load_toml(path)
    except ConfigError as exc:
        raise ConfigError(f"{where}{exc}") from None
    try:  # keys are named as written in the file ([gains] c_i -> gains.c_i), after the file's path
        check_keys(table, ("gains",), "", required=("gains",))
        return parse_gains(table["gains"], "gains")
    except ConfigError as exc:
        raise ConfigError(f"{where}{path}: {exc}") from None


def load_preset(controller: str, column: str = "hover") -> Gains:
    """Table II gains of one controller (AIBC, IAIBC, IAIIBC, IAIBSMC) for ``hover`` or ``tracking``."""
    if controller not in CONTROLLERS:
        raise ConfigError(f"controller.preset must be one of {', '.join(CONTROLLERS)}; got {controller!r}")
    if column not in COLUMNS:
        raise ConfigError(f"controller.column must be one of {', '.join(COLUMNS)}; got {column!r}")
    path = CONFIG_DIR / "presets" / f"{controller.lower()}.toml"
    table = load_toml(path)
    check_keys(table, ("controller", *COLUMNS), str(path), required=("controller", *COLUMNS))
    return parse_gains(table[column], f"{controller}.{column}")


# --- scenarios -------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ScenarioSpec:
    """A parsed scenario: the traced ``Scenario`` plus its horizon and default metric windows."""

    name: str
    description: str
    scenario: Scenario
    horizon: float  # s
    metrics: dict  # default windows from the scenario file, e.g. {"mse_window": (20, 30)}


def parse_reference(table: dict, where: str) -> Reference:
    kind = read_choice(table, "kind", where, REFERENCE_KINDS)
    if kind == "hover":
        check_keys(table, ("kind", "target", "yaw"), where)
        return hover(read_vector(table, "target", where, 3, (1.0, 0.0, 0.0)), read_number(table, "yaw", where, 0.0))
    if kind in ("ellipse", "spiral"):
        check_keys(table, ("kind",), where)
        return ellipse() if kind == "ellipse" else spiral()
    fields = ("offset", "amplitude", "frequency", "phase", "rate")
    check_keys(table, ("kind", *fields), where)
    return Reference(*(jnp.asarray(read_vector(table, f, where, 4, (0.0,) * 4), dtype=float) for f in fields))


def read_part_kind(part, where: str, used: set) -> tuple[str, str]:
    """(kind, axis) of one disturbance part table, its keys checked; ``used`` collects the
    (kind, axis) pairs seen so far, and a second part of the same kind on the same axis is refused.
    Shared by scenario files (fixed fields) and studies (fields drawn per trial)."""
    if not isinstance(part, dict):
        raise ConfigError(f"{where} must be a table")
    kind = read_choice(part, "kind", where, tuple(PART_KINDS))
    check_keys(part, ("kind", "axis", *PART_KINDS[kind]), where, required=("axis",))
    axis = read_choice(part, "axis", where, AXES)
    if (kind, axis) in used:
        raise ConfigError(f"{where}: a second {kind!r} part on axis {axis!r}; at most one of each kind per axis")
    used.add((kind, axis))
    return kind, axis


def parse_disturbance(table: dict, where: str) -> Disturbance:
    check_keys(table, ("constant", "noise_hold", "parts"), where)
    values = {name: [0.0] * 6 for name in Disturbance._fields if name not in ("constant", "noise_hold")}
    values["constant"] = list(read_vector(table, "constant", where, 6, BASE_DISTURBANCE))
    values["noise_hold"] = read_number(table, "noise_hold", where, DEFAULTS["scenario.noise_hold"], positive=True)
    parts = table.get("parts", [])
    if not isinstance(parts, list):
        raise ConfigError(f"{where}.parts must be an array of tables ([[{where}.parts]])")
    used = set()
    for n, part in enumerate(parts):
        pwhere = f"{where}.parts[{n}]"
        kind, axis = read_part_kind(part, pwhere, used)
        i = AXES.index(axis)
        if kind == "pulse":
            values["pulse_amplitude"][i] = read_number(part, "amplitude", pwhere)
            values["pulse_start"][i] = read_number(part, "start", pwhere, nonnegative=True)
            values["pulse_width"][i] = read_number(part, "width", pwhere, positive=True)
        elif kind == "step":
            values["step_amplitude"][i] = read_number(part, "amplitude", pwhere)
            values["step_time"][i] = read_number(part, "time", pwhere, nonnegative=True)
        elif kind == "sine":
            values["sine_amplitude"][i] = read_number(part, "amplitude", pwhere)
            values["sine_frequency"][i] = read_number(part, "frequency", pwhere, nonnegative=True)
            values["sine_phase"][i] = read_number(part, "phase", pwhere, 0.0)
        else:
            values["noise_std"][i] = read_number(part, "std", pwhere, nonnegative=True)
    return make_disturbance(**values)


SCENARIO_KEYS = ("description", "horizon", "reference", "disturbance", "initial", "metrics")


def parse_scenario(table: dict, name: str, where: str = "scenario") -> ScenarioSpec:
    check_keys(table, SCENARIO_KEYS, where, required=("reference",))
    horizon = read_number(table, "horizon", where, DEFAULTS["scenario.horizon"], positive=True)
    description = table.get("description", name)
    if not isinstance(description, str):
        raise ConfigError(f"{where}.description must be a string")
    initial = check_keys(table.get("initial", {}), ("position", "velocity"), f"{where}.initial")
    metrics = check_keys(table.get("metrics", {}), METRIC_KEYS, f"{where}.metrics")
    scenario = Scenario(
        reference=parse_reference(check_keys(table["reference"], ("kind", "target", "yaw", "offset", "amplitude", "frequency", "phase", "rate"), f"{where}.reference"), f"{where}.reference"),
        disturbance=parse_disturbance(table.get("disturbance", {}), f"{where}.disturbance"),
        initial_position=jnp.asarray(read_vector(initial, "position", f"{where}.initial", 6, (0.0,) * 6), dtype=float),
        initial_velocity=jnp.asarray(read_vector(initial, "velocity", f"{where}.initial", 6, (0.0,) * 6), dtype=float),
    )
    return ScenarioSpec(name, description, scenario, horizon, dict(metrics))


def scenario_names() -> tuple:
    return tuple(sorted(p.stem for p in (CONFIG_DIR / "scenarios").glob("*.toml")))


def load_scenario(name: str) -> ScenarioSpec:
    """A named scenario from ``configs/scenarios/NAME.toml``."""
    names = scenario_names()
    if name not in names:
        raise ConfigError(f"scenario.name must be one of {', '.join(names)}; got {name!r}")
    return parse_scenario(load_toml(CONFIG_DIR / "scenarios" / f"{name}.toml"), name, f"scenarios/{name}")


