"""Typed readers of TOML values: keys, numbers, counts, names, paths, windows. Imports nothing of ours but errors.

Every reader raises ``ConfigError`` with one line that names the dotted key and echoes the value
as it was written. Numbers that reach a rollout go through ``read_number`` (or ``read_vector``):
NaN, inf and values beyond float32 are refused everywhere, so nothing traced ever sees them.
Counts go through ``read_int``, whose upper bound says what it is.
"""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path
from typing import Any

from quadjax.errors import ConfigError

FLOAT_MAX = 3.4e38  # about the largest float32: a larger number would become inf once traced
MAX_STEPS = 2**31 - 1  # the scan's step counter is int32
MAX_SEED = 2**32 - 1  # seeds become uint32 keys (simulate._keys): a larger one would wrap onto another


def dotted(where: str, key) -> str:
    """``dotted("vary[0]", "range")`` -> ``"vary[0].range"``; an int key is an array index."""
    if isinstance(key, int):
        return f"{where}[{key}]"
    return f"{where}.{key}" if where else str(key)


def show(value) -> str:
    """A value as it was written in TOML (``nan``, ``inf``, ``1e+30``, ``"text"``, ``[1, 2]``)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return "nan" if math.isnan(value) else ("inf" if value == math.inf else ("-inf" if value == -math.inf else repr(value)))
    if isinstance(value, str):
        return json.dumps(value)  # a TOML basic string; escapes line breaks and non-ASCII, so the message stays one line
    if isinstance(value, list):
        return "[" + ", ".join(show(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k if str(k).isidentifier() else json.dumps(str(k))} = {show(v)}" for k, v in value.items()) + "}"
    return repr(value)


def check_keys(table: Any, allowed, where: str, required=(), moved: dict | None = None) -> dict:
    """``table`` must be a table whose keys are in ``allowed``.

    ``moved`` maps a key of the old dialect (or one that does not apply here) to the message that
    names its replacement, e.g. ``{"seed": "seeds = [N]"}``.
    """
    if not isinstance(table, dict):
        raise ConfigError(f"{where or 'config'} must be a table, got {show(table)}")
    for key in table:
        if key in (moved or {}) and key not in allowed:
            raise ConfigError(f"{dotted(where, key)} is not a key here: {moved[key]}")
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise ConfigError(f"unknown key {dotted(where, unknown[0])!r}; allowed keys: {', '.join(sorted(allowed))}")
    for key in required:
        if key not in table:
            raise ConfigError(f"missing key {dotted(where, key)!r}")
    return table


def is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def is_finite(value) -> bool:
    """A number that stays finite in float32 (false for nan, inf, bools and ints too large for a float)."""
    return is_number(value) and abs(value) <= FLOAT_MAX


def check_number(value, name: str, *, positive=False, nonnegative=False, minimum=None, maximum=None, what: str = "") -> float:
    """The one number rule: finite in float32, then the range. ``what`` says what the bound is."""
    if not is_finite(value):
        raise ConfigError(f"{name} must be a finite number (|x| <= {FLOAT_MAX:g}), got {show(value)}")
    if positive and not value > 0:
        raise ConfigError(f"{name} must be > 0, got {show(value)}")
    if nonnegative and value < 0:
        raise ConfigError(f"{name} must be >= 0, got {show(value)}")
    if minimum is not None and value < minimum:
        raise ConfigError(f"{name} must be >= {minimum:g}{what}, got {show(value)}")
    if maximum is not None and value > maximum:
        raise ConfigError(f"{name} must be <= {maximum:g}{what}, got {show(value)}")
    return float(value)


def read_number(table: dict, key: str, where: str, default=None, **bounds) -> float:
    name = dotted(where, key)
    if key not in table:
        if default is None:
            raise ConfigError(f"missing key {name!r} (a number)")
        return default
    return check_number(table[key], name, **bounds)


def check_int(value, name: str, *, minimum: int = 0, maximum: int | None = None, what: str = "") -> int:
    """A whole number in [minimum, maximum]; ``what`` says what the upper bound is (``"(steps in int32)"``)."""
    if not isinstance(value, int) or isinstance(value, bool) or value < minimum or (maximum is not None and value > maximum):
        bounds = f">= {minimum}" if maximum is None else f"in [{minimum}, {maximum}]"
        if maximum is not None and isinstance(value, int) and not isinstance(value, bool) and value < minimum:
            bounds = f">= {minimum} (in [{minimum}, {maximum}])"
        raise ConfigError(f"{name} must be an integer {bounds}{' ' + what if what else ''}, got {show(value)}")
    return value


def read_int(table: dict, key: str, where: str, default: int, *, minimum: int = 0, maximum: int | None = None, what: str = "") -> int:
    return check_int(table.get(key, default), dotted(where, key), minimum=minimum, maximum=maximum, what=what)


def read_choice(table: dict, key: str, where: str, allowed, default=None) -> str:
    name = dotted(where, key)
    if key not in table:
        if default is None:
            raise ConfigError(f"missing key {name!r}; allowed values: {', '.join(allowed)}")
        return default
    value = table[key]
    if not isinstance(value, str) or value not in allowed:
        raise ConfigError(f"{name} must be one of {', '.join(allowed)}; got {show(value)}")
    return value


def read_bool(table: dict, key: str, where: str, default: bool) -> bool:
    value = table.get(key, default)
    if not isinstance(value, bool):
        raise ConfigError(f"{dotted(where, key)} must be true or false, got {show(value)}")
    return value


def read_string(table: dict, key: str, where: str, default: str | None = None) -> str:
    name = dotted(where, key)
    if key not in table:
        if default is None:
            raise ConfigError(f"missing key {name!r} (a string)")
        return default
    if not isinstance(table[key], str):
        raise ConfigError(f"{name} must be a string, got {show(table[key])}")
    return table[key]


def read_path(table: dict, key: str, where: str, base_dir: Path, *, file: bool = True) -> Path:
    """A path string, relative to ``base_dir``; with ``file``, an existing regular file."""
    name = dotted(where, key)
    value = table[key]
    if not isinstance(value, str) or not value:
        raise ConfigError(f"{name} must be a path string, got {show(value)}")
    path = Path(value)
    path = path if path.is_absolute() else base_dir / path
    if file and not path.is_file():
        problem = "is a directory, not a file" if path.is_dir() else "does not exist"
        raise ConfigError(f"{name} = {show(value)}: {path} {problem}")
    return path


def read_vector(table: dict, key: str, where: str, length: int, default=None, *, nonnegative=False) -> tuple:
    """A number (broadcast) or a list of ``length`` numbers."""
    name = dotted(where, key)
    if key not in table:
        if default is None:
            raise ConfigError(f"missing key {name!r} (a number or a list of {length} numbers)")
        return tuple(default)
    value = table[key]
    values = [value] * length if is_number(value) else value
    if not isinstance(values, (list, tuple)) or len(values) != length or not all(is_finite(v) for v in values):
        raise ConfigError(f"{name} must be a number or a list of {length} finite numbers (|x| <= {FLOAT_MAX:g}), got {show(value)}")
    if nonnegative and any(v < 0 for v in values):
        raise ConfigError(f"{name} must be >= 0 on every axis, got {show(value)}")
    return tuple(float(v) for v in values)


def read_names(table: dict, key: str, where: str, allowed, default=None, *, single: bool = False, what: str = "names") -> tuple:
    """A name or a non-empty list of distinct names from ``allowed`` (``single``: exactly one)."""
    name = dotted(where, key)
    if key not in table:
        if default is None:
            raise ConfigError(f"missing key {name!r}; allowed values: {', '.join(allowed)}")
        return tuple(default)
    value = table[key]
    names = [value] if isinstance(value, str) else value
    if not isinstance(names, list) or not names or not all(isinstance(v, str) for v in names):
        raise ConfigError(f"{name} must be a name or a non-empty list of {what} from {', '.join(allowed)}; got {show(value)}")
    for v in names:
        if v not in allowed:
            one = {"axes": "axis"}.get(what, what[:-1] if what.endswith("s") else what)
            raise ConfigError(f"{name}: unknown {one} {show(v)}; allowed: {', '.join(allowed)}")
    twice = sorted({v for v in names if names.count(v) > 1})
    if twice:
        raise ConfigError(f"{name} lists {show(twice[0])} twice; got {show(value)}")
    if single and len(names) != 1:
        raise ConfigError(f"{name} must name exactly one here (this config kind runs one); got {show(value)}")
    return tuple(names)


def read_window(table: dict, key: str, where: str, default, horizon: float, dt: float | None = None) -> tuple:
    """[start, end] in s with 0 <= start < end <= horizon, holding at least one step of ``dt``."""
    name = dotted(where, key)
    window = read_vector(table, key, where, 2, default)
    written = show(table[key]) if key in table else str(list(window))
    if not 0.0 <= window[0] < window[1] <= horizon + 1e-9:
        raise ConfigError(f"{name} must be [start, end] with 0 <= start < end <= horizon ({horizon} s), got {written}")
    # The metrics count steps k with round(start/dt) <= k < round(end/dt); an empty window would report 0.
    if dt is not None and not round(window[1] / dt) > round(window[0] / dt):
        raise ConfigError(f"{name} {written} contains no integration step of dt = {dt} s; widen it")
    return window


def n_steps_for(horizon: float, dt: float, where: str = "integration") -> int:
    steps = horizon / dt
    if not steps <= MAX_STEPS:  # also catches inf from a subnormal dt
        raise ConfigError(f"{where}.horizon / {where}.dt ({horizon} s / {dt} s) must be at most {MAX_STEPS} steps")
    n = round(steps)
    # A thousandth of a step absorbs float rounding of decimal dt; a fixed tolerance in seconds would not
    # scale with dt (at dt = 1e-6 it would accept a horizon several steps off).
    if n < 1 or abs(steps - n) > 1e-3:
        raise ConfigError(f"{where}.horizon ({horizon} s) must be a whole number of steps {where}.dt ({dt} s)")
    return n


def hold_steps(hold: float, dt: float, name: str) -> int:
    """The one rule for a sample-and-hold time (s): a whole number >= 1 of integration steps."""
    steps = round(hold / dt)
    if steps < 1 or abs(hold / dt - steps) > 1e-6 * max(steps, 1):
        raise ConfigError(f"{name} ({hold} s) must be a whole number >= 1 of steps integration.dt ({dt} s)")
    return steps


def default_save_every(n_steps: int, points: int = 4000) -> int:
    """The smallest divisor of ``n_steps`` that stores at most about ``points`` trajectory points."""
    low = max(n_steps // points, 1)
    divisors = {d for i in range(1, math.isqrt(n_steps) + 1) if n_steps % i == 0 for d in (i, n_steps // i)}
    return min(d for d in divisors if d >= low)


def load_toml(path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {str(path)!r} does not exist")
    try:
        with path.open("rb") as f:
            return tomllib.load(f)
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:  # tomllib lets bad UTF-8 through as UnicodeDecodeError
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    except OSError as exc:
        raise ConfigError(f"config file {str(path)!r} cannot be read: {exc.strerror or exc}") from None
