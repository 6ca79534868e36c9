"""A study as an engine job: the inputs of each chunk of rollouts, the run, and ``run_study`` for
the command line."""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from quadjax.closed_loop import Scenario
from quadjax.config import load_scenario
from quadjax.engine import Job, run_job, size_line
from quadjax.errors import EXIT_INTERRUPTED, FilesystemError
from quadjax.tree import stack_numpy
from quadjax.params import PAPER_VEHICLE
from quadjax.simulate import Shared
from quadjax.montecarlo.sampling import Trials, draw_trials
from quadjax.montecarlo.spec import METRICS, Study, load_study
from quadjax.montecarlo.analysis import Analysis
from quadjax.montecarlo.report import write_results


# --- the job -----------------------------------------------------------------------------------


def rollout_labels(study: Study, indices: np.ndarray):
    """(controller, level, trial) of global rollout indices (trial fastest)."""
    return np.unravel_index(np.asarray(indices), study.shape)


def tracking_error(saved) -> dict:
    """|p - p_d| (m) at every stored point, (N, P): what the envelope needs, not whole trajectories."""
    error = saved.position[..., :3] - saved.reference[..., :3]
    return {"error": jnp.sqrt(jnp.sum(error**2, axis=-1)).astype(jnp.float32)}


def build_job(study: Study, trials: Trials | None = None) -> Job:
    trials = trials or draw_trials(study)
    gains = list(study.gains)
    gains = stack_numpy(gains)
    reference = jax.tree_util.tree_map(np.asarray, load_scenario(study.scenario).scenario.reference)
    nominal = jax.tree_util.tree_map(lambda x: np.asarray(x, float), PAPER_VEHICLE)
    with_effects = study.effect_options.active
    as_float = lambda x: jnp.asarray(x, dtype=float)

    def make_inputs(indices):
        c, lvl, t = rollout_labels(study, indices)
        n = len(indices)
        pick = lambda tree: jax.tree_util.tree_map(lambda x: as_float(x[lvl, t]), tree)
        scenario = Scenario(
            reference=Shared(jax.tree_util.tree_map(as_float, reference)),  # the study's one reference, held once
            disturbance=pick(trials.disturbance),
            initial_position=as_float(trials.initial_position[lvl, t]),
            initial_velocity=as_float(trials.initial_velocity[lvl, t]),
        )
        models = jax.tree_util.tree_map(lambda x: jnp.full((n,), x, dtype=float), nominal)
        if np.all(c == c[0]):  # a chunk of one controller's trials (the engine sizes chunks so: Job.group)
            chunk_gains = Shared(jax.tree_util.tree_map(lambda x: as_float(x[c[0]]), gains))
        else:
            chunk_gains = jax.tree_util.tree_map(lambda x: as_float(x[c]), gains)
        inputs = (chunk_gains, scenario, jnp.asarray(trials.seeds[t]), pick(trials.vehicles), models)
        if with_effects:
            effects = pick(trials.effects)._replace(delay=jnp.asarray(trials.effects.delay[lvl, t], jnp.int32))
            inputs = inputs + (effects,)
        return inputs

    return Job(study.n_rollouts, make_inputs, study.timing, study.options, METRICS, study.identity,
               trajectory=tracking_error if study.save_every else None, group=study.n_rollouts // study.shape[0])


def run(study: Study, out_dir, *, resume: bool = False, progress: bool = True, resume_hint: str = "") -> tuple[dict, Analysis | None]:
    """Run (or resume) a parsed study into ``out_dir`` and write its results; returns ({name: path}, analysis)."""
    out = Path(out_dir)
    trials = draw_trials(study)
    job = build_job(study, trials)
    results = run_job(job, out, memory_budget_mb=study.memory_budget_mb, resume=resume, progress=progress, resume_hint=resume_hint)
    if results is None:  # a non-zero process of a multi-process run
        return {}, None
    try:
        return write_results(study, results, out, trials)
    except FilesystemError as exc:
        raise exc.with_hint(f"every rollout is saved in {out}/chunks; free space, then resume with {resume_hint or '--resume'}")


def run_study(config_path, out_dir=None, resume: bool = False, progress: bool = True,
              max_rollouts: int | None = None) -> tuple[dict, Analysis | None]:
    """Parse, run (or resume) and write a study config; returns ({name: path}, analysis)."""
    study = load_study(config_path, max_rollouts)
    out = Path(out_dir) if out_dir else study.output_dir
    per_rollout = len(METRICS) + 4 + (study.n_steps // study.save_every if study.save_every else 0)
    if jax.process_index() == 0:  # one line per job, not per process
        print(f"montecarlo: {len(study.controllers)} controllers x {len(study.levels)} levels x {study.trials:,} trials = "
              f"{study.n_rollouts:,} rollouts of {study.n_steps:,} steps; {size_line(study.n_rollouts, per_rollout, len(METRICS) + 20, out)}")
    return run(study, out, resume=resume, progress=progress, resume_hint=f"quadjax montecarlo {config_path} --out {out} --resume")


def main(args) -> int:
    """``quadjax montecarlo``: run the config, print the summary and what was written (the plots as a count)."""
    from quadjax.engine import Interrupted, initialize_distributed
    from quadjax.montecarlo.report import format_summary

    initialize_distributed(args.coordinator, args.num_processes, args.process_id)
    try:
        written, analysis = run_study(args.config, args.out, resume=args.resume, progress=not args.quiet,
                                      max_rollouts=getattr(args, "max_rollouts", None))
    except Interrupted:
        return EXIT_INTERRUPTED
    if analysis is not None:
        print(format_summary(analysis), end="")
    for name, path in written.items():
        if not name.startswith("plot_"):
            print(f"wrote {path}")
    plots = sum(name.startswith("plot_") for name in written)
    if plots:
        print(f"wrote {plots} plots")
    return 0
