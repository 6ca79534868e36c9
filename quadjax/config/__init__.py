"""TOML configs parsed into typed, validated objects. Every error names its key and what is allowed.

Validation happens here, before anything is traced or compiled: unknown keys, missing fields,
wrong types, NaN / inf / out-of-float32 numbers, non-positive dt, windows outside the horizon,
negative gains and Delta <= 0 all raise ``ConfigError`` with the dotted key (``options.k_estimate``)
and the allowed values.

- ``readers``: typed readers of keys, numbers, counts, names, paths and windows;
- ``library``: presets, gains files, named scenarios and every default;
- ``blocks``: one parser per block shared by the config kinds (simulate, sweep, study, tune);
- ``simulate``: the simulate config.
"""

from quadjax.errors import ConfigError
from quadjax.config.readers import (
    FLOAT_MAX, MAX_SEED, MAX_STEPS, check_int, check_keys, check_number, default_save_every, dotted, hold_steps, is_finite, is_number, load_toml,
    n_steps_for, read_bool, read_choice, read_int, read_names, read_number, read_path, read_string, read_vector,
    read_window, show,
)
from quadjax.config.library import (
    COLUMNS, CONFIG_DIR, CONTROLLERS, DEFAULTS, METRIC_KEYS, PART_KINDS, REFERENCE_KINDS, ScenarioSpec, default_windows,
    gains_to_table, load_gains_file, load_preset, load_scenario, parse_disturbance, parse_gains, parse_reference,
    parse_scenario, scenario_names, write_gains_file,
)
from quadjax.config.blocks import (
    Controllers, Integration, Limits, Memory, apply_limits, check_scenario_holds, check_size, check_top, parse_controller,
    parse_integration, parse_limits, parse_memory, parse_metrics, parse_options, parse_output, parse_scenarios,
    parse_seeds, read_seed_set, vehicle_with_limits,
)
from quadjax.config.simulate import SIMULATE_KEYS, Experiment, load_simulate, parse_simulate
