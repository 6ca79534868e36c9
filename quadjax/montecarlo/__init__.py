"""Monte Carlo robustness studies: uncertain vehicles, wind, sensors, actuators and faults.

    quadjax montecarlo configs/studies/NAME.toml [--out DIR] [--resume]

A study runs every controller on the same N trials of one scenario (common random numbers: trial
t has the same vehicle, wind, noise and disturbance for every controller, and at every intensity).
Each trial draws, around the nominal model (Table I), which the controller keeps:

- the vehicle: mass, arm length, k_t, k_d and the three inertias, uniform or normal with a spread
  in % (uniform: half-width; normal: standard deviation, truncated at 3 sigma), and an initial-state
  offset;
- the disturbance: the scenario's paper families with randomised amplitude, timing, frequency and
  phase, and white noise of set intensity;
- the effects of ``quadjax.effects``: Dryden wind through drag (``quadjax.wind``), sensor noise, a
  measurement delay, rotor-speed saturation, motor lag and a loss of efficiency of one rotor.

Two kinds of study:

- ``distribution``: the distribution of every metric per controller over the N trials;
- ``intensity``: one intensity (``wind``: W20 in kt; ``delay``: steps; ``efficiency_loss``: the
  fraction of one rotor's thrust lost; ``spread``: the parameter spread in %) swept over a grid,
  N trials at each value; per controller the failure-rate curve and the intensity at which half
  the trials fail.

Failure is defined in the config: diverged, peak tilt beyond a limit, a metric beyond a bound.
It is evaluated after the run, so changing it does not invalidate the stored chunks (--resume
re-evaluates). Results in DIR: ``trials.csv`` (one row per trial: what was drawn, every metric,
diverged, failed), ``summary.csv`` (per controller and intensity, per metric over non-diverged
trials: mean, median, p95, p99, worst, CVaR_95), ``failure.csv`` (failure rate with its 95 % Wilson
interval), ``failure_intensity.csv`` (intensity studies), ``envelope.csv`` (p5 / median / p95 of the
tracking error |p - p_d| over time, distribution studies), ``summary.md`` and PNG plots (ECDFs of
metrics, the error envelope, failure rate against intensity).

Everything runs through ``quadjax.engine``: chunked, sharded, resumable, same seed same bits.
"""

from quadjax.montecarlo.sampling import (  # noqa: F401
    DISTRIBUTIONS, TRUNCATION, UNCERTAIN, PART_FIELDS, Random, _stream, unit_uniform, truncated_normal,
    truncated_normal_std, _is_number, read_random, Spread, _max_spread, _check_spread, Trials, trial_seeds, draw_level,
    _NEUTRAL, draw_trials,
)
from quadjax.montecarlo.spec import (  # noqa: F401
    KINDS, INTENSITIES, METRICS, MAX_LEVELS, STUDY_KEYS, NOT_HASHED, SENSOR_KEYS, WindSpec, SensorSpec,
    ActuatorSpec, FailureRule, Study, _parse_uncertainty, _parse_parts, _parse_wind, _hold_steps, _parse_sensors,
    _parse_actuators, _parse_failure, _parse_levels, parse_study, load_study, RandomInputs, parse_random_inputs,
    random_effect_options,
)
from quadjax.montecarlo.analysis import (  # noqa: F401
    STATISTICS, Z95, wilson_interval, tail_statistics, half_failure_intensity, Analysis, analyse, envelope,
)
from quadjax.montecarlo.report import (  # noqa: F401
    _format, _write_csv, _level_header, trial_rows, write_results, format_summary,
)
from quadjax.montecarlo.run import rollout_labels, tracking_error, build_job, run, run_study, main  # noqa: F401
