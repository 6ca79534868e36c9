"""Gradient-based gain tuning for the quadjax controllers, with optax.

    quadjax tune configs/tuning/NAME.toml [--out DIR] [--resume]      (or python -m tuning ...)

- ``tuning.loss``: the differentiable loss (x MSE of eq. 46 and penalties), one rollout and batches;
- ``tuning.params``: which gains are tuned, their reparametrisation and bounds;
- ``tuning.config``: TOML parsing and validation (``ConfigError`` naming the key, before any compile);
- ``tuning.job``: the optax loop with minibatches, validation, early stopping, checkpoints and resume;
- ``tuning.search``: the random-search baseline;
- ``tuning.report``: held-out before/after evaluation, markdown and figures;
- ``tuning.cli``: the ``tune`` subcommand's arguments and runner (``quadjax tune``, ``python -m tuning``).

See docs/tuning.md for the design, the benchmark and what the tuner learned.
"""
