"""Gain sweeps: a TOML config -> gain points x controllers x scenarios x seeds -> tidy tables and plots.

    quadjax sweep configs/sweeps/NAME.toml [--out DIR] [--resume]      (``main`` is the subcommand's runner)

Gain points are a grid, or random / Latin-hypercube / Sobol samples of ranges.

The rollouts run through ``quadjax.engine`` (chunked, sharded, resumable). Results in DIR:

- ``rollouts.csv``: one row per rollout: controller, scenario, point, every gain per axis, seed,
  the kept metrics and ``diverged``;
- ``aggregate.csv``: one row per (controller, scenario, gain point): mean, median, p95 and worst
  of each kept metric over the non-diverged seeds, and the divergence rate;
- ``best.csv`` and ``best_gains_<controller>.toml``: the best gain points by the objective, among
  the points that never diverged (``best_scores``; a gains file that ``quadjax simulate`` and
  ``quadjax reproduce --gains`` accept);
- ``heatmap_*.png`` (a metric over two varied gains) and ``slice_*.png`` (a metric against one
  gain, median with the 5-95 % spread over seeds).

The package: ``spec`` (the config and its reader), ``points`` (sampling, a rollout's gain vector),
``report`` (the tables, rankings and plots), ``run`` (the engine job, ``run_sweep``, ``main``).
"""

from quadjax.sweep.points import GAIN_COLUMNS, gain_rows, preset_table, sample_points, unflatten_gains  # noqa: F401
from quadjax.sweep.spec import (  # noqa: F401
    DEFAULT_KEEP, METHODS, STATISTICS, SWEEP_KEYS, VARY_KEYS, Sweep, Varied, load_sweep, parse_sweep,
)
from quadjax.sweep.report import aggregate, best_scores, rollout_labels, rollout_table, safe_points, write_results  # noqa: F401
from quadjax.sweep.run import build_job, main, run_sweep  # noqa: F401
