"""Running a sweep: the engine job of a ``Sweep`` (``build_job``), ``run_sweep`` and the subcommand's ``main``."""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from quadjax.config import load_scenario
from quadjax.engine import Job, run_job, size_line
from quadjax.errors import EXIT_INTERRUPTED, FilesystemError
from quadjax.params import PAPER_VEHICLE
from quadjax.simulate import map_batched, share_common
from quadjax.sweep.points import GAIN_COLUMNS, gain_rows, preset_table, unflatten_gains
from quadjax.sweep.report import rollout_labels, write_results
from quadjax.sweep.spec import Sweep, load_sweep
from quadjax.tree import broadcast, stack_numpy


def build_job(sweep: Sweep) -> Job:
    """The engine job: rollout i's gains, scenario and seed are computed when its chunk runs."""
    presets = preset_table(sweep)
    scenarios = [load_scenario(s).scenario for s in sweep.scenarios]
    # A reference or disturbance common to all the sweep's scenarios is held once (``simulate.Shared``), in every chunk.
    stacked = share_common(stack_numpy(scenarios))
    seeds = np.asarray(sweep.seeds)
    vehicle, model = sweep.vehicle, PAPER_VEHICLE

    def make_inputs(indices):
        c, s, p, k = rollout_labels(sweep, indices)
        n = len(indices)
        scen = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype=float), map_batched(lambda x: x[s], stacked))
        return unflatten_gains(gain_rows(sweep, presets, c, p)), scen, jnp.asarray(seeds[k]), broadcast(vehicle, n), broadcast(model, n)

    return Job(sweep.n_rollouts, make_inputs, sweep.timing, sweep.options, sweep.keep, sweep.identity)


def run_sweep(config_path, out_dir=None, resume: bool = False, progress: bool = True, log=print,
              max_rollouts: int | None = None) -> dict:
    """Parse, run (or resume) and write a sweep; returns {name: path} of what was written.

    A write that fails (disk full) raises ``FilesystemError`` whose hint is the ``--resume``
    command: the finished chunks stay, and the resume writes the tables from them. ``log``
    receives a warning per controller whose best point could not be chosen among healthy points.
    """
    sweep = load_sweep(config_path, max_rollouts)
    out = Path(out_dir) if out_dir else sweep.output_dir
    cells = 5 + len(GAIN_COLUMNS) + len(sweep.keep) + 2  # rollouts.csv; aggregate.csv is smaller (one row per point)
    if jax.process_index() == 0:  # one line per job, not per process
        print(f"sweep: {len(sweep.controllers)} controllers x {len(sweep.scenarios)} scenarios x {sweep.n_points:,} points x "
              f"{len(sweep.seeds)} seeds = {sweep.n_rollouts:,} rollouts of {sweep.options.n_steps:,} steps; "
              f"{size_line(sweep.n_rollouts, len(sweep.keep) + 4, cells, out)}")
    job = build_job(sweep)
    hint = f"quadjax sweep {config_path} --out {out} --resume"
    results = run_job(job, out, memory_budget_mb=sweep.memory_budget_mb, resume=resume, progress=progress, resume_hint=hint)
    if results is None:  # a non-zero process of a multi-process run
        return {}
    notes = []
    try:
        written = write_results(sweep, results, out, notes)
    except FilesystemError as exc:
        raise exc.with_hint(f"every rollout is saved in {out}/chunks; free space, then resume with {hint}")
    for note in notes:
        log(f"warning: {note}")
    return written


def main(args) -> int:
    """``quadjax sweep``: run the config, print what was written (the plots as a count)."""
    from quadjax.engine import Interrupted, initialize_distributed

    initialize_distributed(args.coordinator, args.num_processes, args.process_id)
    try:
        written = run_sweep(args.config, args.out, resume=args.resume, progress=not args.quiet,
                            max_rollouts=getattr(args, "max_rollouts", None))
    except Interrupted:
        return EXIT_INTERRUPTED
    for name, path in written.items():
        if not name.startswith(("heatmap_", "slice_")):
            print(f"wrote {path}")
    plots = sum(name.startswith(("heatmap_", "slice_")) for name in written)
    if plots:
        print(f"wrote {plots} plots")
    return 0
