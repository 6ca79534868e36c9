"""The tuning loop: optax on the reparametrised gains, minibatches of training seeds, validation,
early stopping, atomic checkpoints and resume (the random-search baseline is ``tuning.search``).

    result = run(load_tuning("configs/tuning/iaibsmc_hover_d6.toml"), "out/tune/x")

One optimiser step (``Problem.value_and_grad``): the loss of ``tuning.loss.batch_loss`` on a
minibatch of ``seeds.batch`` training seeds and its gradient in u (forward mode: one ``jvp`` per
tuned parameter, laid out as rollouts by ``tuning.gradient``; reverse mode: ``grad`` through a scan of
``jax.checkpoint``-ed segments). A step whose loss or gradient is not finite is skipped (the
parameters and the optimiser state are left as they were) and reported. Every
``optimizer.validate_every`` steps the validation loss (all validation seeds) is computed; the
parameters with the lowest validation loss are the result, and with ``optimizer.patience`` > 0
the job stops after that many validations without improvement.

Minibatches are a pure function of (shuffle_seed, step): epoch e visits the training seeds in
the order of ``numpy.random.default_rng([shuffle_seed, e]).permutation``. So the checkpoint
(parameters, optimiser state, best parameters, history, and the RNG seed and position) is all
a resumed job needs to reach the same result as an uninterrupted one.
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import sys
import time
from pathlib import Path
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from quadjax.config import load_scenario, vehicle_with_limits, write_gains_file
from quadjax.errors import ConfigError, FilesystemError
from quadjax.io import atomic_write_bytes, atomic_write_text, check_output_folder
from quadjax.control import Gains
from quadjax.params import PAPER_VEHICLE
from quadjax.tree import stack

from tuning.config import OptimizerConfig, TuningConfig
from tuning.gradient import value_and_jacobian
from tuning.loss import LossWindows, batch_loss, loss_options, many_losses

CHECKPOINT = "checkpoint.npz"
CHECKPOINT_VERSION = 1


# --- the problem: loss, gradient, evaluation -------------------------------------------------------


class Problem:
    """Arrays and jitted functions of one tuning job (compiled on first use)."""

    def __init__(self, cfg: TuningConfig, vehicle=PAPER_VEHICLE, model=PAPER_VEHICLE):
        self.cfg = cfg
        self.spec = cfg.spec
        # The simulated vehicle has the job's rotor limits; the training rollouts may leave them
        # out (train_saturation = false: the limits then act only through the actuator penalty).
        self.vehicle = vehicle_with_limits(cfg.rotor_limits, vehicle)
        self.train_vehicle = self.vehicle if cfg.train_saturation else vehicle
        self.model = model
        self.scenarios = stack([load_scenario(n).scenario for n in cfg.scenario_names])
        self.windows = LossWindows(jnp.asarray(cfg.mse_windows, dtype=float), jnp.asarray(cfg.max_error_windows, dtype=float))
        self.weights = jnp.asarray(cfg.scenario_weights, dtype=float)
        self.dt = jnp.asarray(cfg.dt, dtype=float)
        self.base = cfg.base_gains
        limited = cfg.rotor_limits is not None
        away = cfg.divergence_position_error
        effects = cfg.effect_options
        self.grad_options = loss_options(cfg.n_steps, cfg.controller_options, cfg.terms, gradient=cfg.gradient,
                                         segment=cfg.segment, rotor_chain=limited and cfg.train_saturation,
                                         divergence_position_error=away, effects=effects)
        self.eval_options = loss_options(cfg.n_steps, cfg.controller_options, cfg.terms, rotor_chain=limited,
                                         divergence_position_error=away, effects=effects)
        # A robust job's per-seed draws (tuning.uncertainty): an argument of the compiled functions,
        # not a constant folded into them.
        self.draws = None
        if cfg.random_inputs is not None:
            from tuning.uncertainty import draw

            self.draws = draw(cfg.random_inputs, cfg.scenario_names, (*cfg.train_seeds, *cfg.validation_seeds, *cfg.test_seeds))
        self.value_and_grad = self._with_draws(jax.jit(self._value_and_grad))
        self.evaluate = self._with_draws(jax.jit(self._evaluate))
        self.evaluate_many = self._with_draws(jax.jit(self._evaluate_many))  # candidates (K, P), seeds (K, S)
        # The gradient-free searches score their rounds at optimizer.search_dt (a coarser, cheaper
        # step; selection, validation and the report stay at dt): ``search_many``.
        self._search_many = None
        if cfg.search_dt is not None:
            self.search_dt = jnp.asarray(cfg.search_dt, dtype=float)
            self.search_options = dataclasses.replace(self.eval_options, n_steps=cfg.search_steps)
            self._search_many = self._with_draws(jax.jit(self._search_many_at_search_dt))

    def _with_draws(self, jitted):
        """``f(u, seeds)`` of a function jitted as ``f(u, seeds, draws)``; a robust job's seeds are checked first."""
        from tuning.uncertainty import check_seeds

        def call(u, seeds):
            check_seeds(self.draws, getattr(seeds, "seeds", seeds))  # population: Slots
            return jitted(u, seeds, self.draws)

        return call

    def search_many(self, u, seeds):
        """``evaluate_many`` at ``optimizer.search_dt`` (the rounds of a Sobol or CMA-ES search): the
        same rollouts at the coarser step, or ``evaluate_many`` itself when there is none."""
        return (self._search_many or self.evaluate_many)(u, seeds)

    def gains(self, u) -> Gains:
        return self.spec.to_gains(u, self.base)

    def _loss(self, u, seeds, options, vehicle, draws):
        return batch_loss(self.gains(u), self.scenarios, self.windows, self.weights, seeds, vehicle, self.model, self.dt, options,
                          draws)

    def _value_and_grad(self, u, seeds, draws):
        """(loss, per-rollout dict), gradient (P,)."""
        if self.cfg.gradient == "reverse":
            f = lambda v: self._loss(v, seeds, self.grad_options, self.train_vehicle, draws)
            return jax.value_and_grad(f, has_aux=True)(u)
        # Forward mode, the tangents laid out as rollouts (tuning.gradient): the losses of g copies of u.
        copies = lambda U: self._losses(U, jnp.broadcast_to(seeds, (U.shape[0],) + jnp.shape(seeds)), self.grad_options,
                                        draws, self.dt, self.train_vehicle)
        (loss, per), jacobian = value_and_jacobian(copies, u[None], self.weights.shape[0] * jnp.shape(seeds)[0])
        return (loss[0], jax.tree_util.tree_map(lambda x: x[0], per)), jacobian[0]

    def _evaluate(self, u, seeds, draws):
        return self._loss(u, seeds, self.eval_options, self.vehicle, draws)

    def _losses(self, U, seeds, options, draws, dt, vehicle=None):
        """Losses (K,) and per-rollout dict (K, C, S) of the candidates U (K, P) on their seeds (K, S): one
        flat batch, on ``vehicle`` (default: the simulated vehicle with the job's rotor limits)."""
        gains = jax.vmap(self.gains)(U)
        vehicle = self.vehicle if vehicle is None else vehicle
        return many_losses(gains, self.scenarios, self.windows, self.weights, seeds, vehicle, self.model, dt, options, draws)

    def _evaluate_many(self, U, seeds, draws):
        return self._losses(U, seeds, self.eval_options, draws, self.dt)

    def _search_many_at_search_dt(self, U, seeds, draws):
        return self._losses(U, seeds, self.search_options, draws, self.search_dt)


# --- optax -----------------------------------------------------------------------------------------


def make_schedule(opt: OptimizerConfig):
    lr, n = opt.learning_rate, opt.steps
    if opt.schedule == "constant":
        return optax.constant_schedule(lr)
    if opt.schedule == "cosine":
        return optax.cosine_decay_schedule(lr, decay_steps=n, alpha=opt.final_fraction)
    if opt.schedule == "exponential":
        return optax.exponential_decay(lr, transition_steps=1, decay_rate=opt.decay_rate)
    return optax.warmup_cosine_decay_schedule(0.0, lr, warmup_steps=max(opt.warmup_steps, 1), decay_steps=n,
                                              end_value=lr * opt.final_fraction)


def make_optimizer(opt: OptimizerConfig) -> optax.GradientTransformation:
    """clip_by_global_norm (if clip_norm > 0) followed by the chosen optimiser with its schedule."""
    schedule = make_schedule(opt)
    if opt.name == "adam":
        core = optax.adam(schedule)
    elif opt.name == "adamw":
        core = optax.adamw(schedule, weight_decay=opt.weight_decay)
    elif opt.name == "sgd":
        core = optax.sgd(schedule, momentum=opt.momentum or None)
    elif opt.name == "rmsprop":
        core = optax.rmsprop(schedule, momentum=opt.momentum)
    else:
        core = optax.adabelief(schedule)
    return optax.chain(optax.clip_by_global_norm(opt.clip_norm), core) if opt.clip_norm > 0 else core


def batch_seeds(cfg: TuningConfig, step: int) -> np.ndarray:
    """The training seeds of optimiser step ``step`` (0-based): a pure function of (shuffle_seed, step)."""
    train = np.asarray(cfg.train_seeds, dtype=np.uint32)
    per_epoch = len(train) // cfg.batch
    epoch, index = divmod(step, per_epoch)
    order = np.random.default_rng([cfg.shuffle_seed, epoch]).permutation(len(train))
    return train[order[index * cfg.batch:(index + 1) * cfg.batch]]


# --- checkpoints -------------------------------------------------------------------------------------


class State(NamedTuple):
    """Everything the loop carries from one step to the next (and what a checkpoint holds)."""

    step: int  # optimiser steps done
    u: np.ndarray
    opt_state: object
    best_u: np.ndarray
    best_val: float
    best_step: int
    since_best: int  # validations without improvement
    last_val: float
    history: list  # one dict per step (and the step-0 validation)
    skipped: list  # steps whose gradient was not finite
    elapsed: float  # s of optimisation so far (over all sessions)
    stopped_early: bool


def save_checkpoint(path: Path, cfg: TuningConfig, state: State) -> None:
    leaves = jax.tree_util.tree_leaves(state.opt_state)
    meta = {
        "version": CHECKPOINT_VERSION, "fingerprint": cfg.fingerprint, "step": state.step, "best_val": state.best_val,
        "best_step": state.best_step, "since_best": state.since_best, "last_val": state.last_val,
        "history": state.history, "skipped": state.skipped, "elapsed": state.elapsed, "stopped_early": state.stopped_early,
        "rng": {"shuffle_seed": cfg.shuffle_seed, "next_step": state.step}, "n_opt_leaves": len(leaves),
    }
    write_npz(path, meta, {"u": np.asarray(state.u), "best_u": np.asarray(state.best_u)}, leaves)


def write_npz(path: Path, meta: dict, arrays: dict, leaves=()) -> None:
    """A checkpoint: ``arrays``, the optimiser-state ``leaves`` as opt_0, opt_1, ... and ``meta`` as JSON, written atomically."""
    arrays = {**arrays, "meta": np.asarray(json.dumps(meta, default=float))}
    arrays.update({f"opt_{i}": np.asarray(leaf) for i, leaf in enumerate(leaves)})
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    atomic_write_bytes(path, buffer.getvalue())


def load_checkpoint(path: Path, cfg: TuningConfig, optimizer) -> State:
    try:
        with np.load(path) as data:
            meta = json.loads(str(data["meta"]))
            u, best_u = np.asarray(data["u"]), np.asarray(data["best_u"])
            leaves = [np.asarray(data[f"opt_{i}"]) for i in range(meta["n_opt_leaves"])]
    except (OSError, KeyError, ValueError) as exc:
        raise ConfigError(f"--resume: cannot read the checkpoint {path}: {exc}") from None
    if meta.get("version") != CHECKPOINT_VERSION:
        raise ConfigError(f"--resume: {path} has checkpoint version {meta.get('version')}, expected {CHECKPOINT_VERSION}")
    if meta["fingerprint"] != cfg.fingerprint:
        raise ConfigError(f"--resume: {path} was written by a different tuning config (fingerprint {meta['fingerprint']}, "
                          f"this config {cfg.fingerprint}); use another --out or drop --resume")
    template = optimizer.init(jnp.asarray(u))
    treedef = jax.tree_util.tree_structure(template)
    opt_state = jax.tree_util.tree_unflatten(treedef, [jnp.asarray(x) for x in leaves])
    return State(meta["step"], u, opt_state, best_u, meta["best_val"], meta["best_step"], meta["since_best"],
                 meta["last_val"], meta["history"], meta["skipped"], meta["elapsed"], meta["stopped_early"])


# --- the loop ------------------------------------------------------------------------------------------


class Result(NamedTuple):
    gains: Gains  # the tuned gains (best validation loss)
    u: np.ndarray
    best_step: int
    best_val: float
    initial_val: float
    steps: int  # optimiser steps done
    skipped: list
    history: list
    elapsed: float  # s spent in the optimisation loop (compilation included)
    stopped_early: bool
    paths: dict  # name -> Path of the files written


def _finite(*arrays) -> bool:
    return all(bool(np.all(np.isfinite(np.asarray(a)))) for a in arrays)


def format_progress(row: dict, total: int, last_val: tuple | None = None) -> str:
    """One line per step; the validation loss is this step's, or the latest one with its step in brackets."""
    if row.get("val_loss") is not None:
        val = f"{row['val_loss']:.4e}     "
    elif last_val is not None:
        val = f"{last_val[1]:.4e} ({last_val[0]:>2})"
    else:
        val = "-".ljust(15)
    text = (f"step {row['step']:>4}/{total}  loss {row['loss']:.4e}  val {val}  |grad| {row['grad_norm']:.3e}  "
            f"{row['seconds']:.2f} s/step")
    if row.get("skipped"):
        text += "  SKIPPED: non-finite loss or gradient"
    if row.get("diverged"):
        text += f"  ({row['diverged']} diverged rollouts)"
    return text


def run(
    cfg: TuningConfig,
    out_dir=None,
    *,
    resume: bool = False,
    log: Callable = print,
    on_step: Callable | None = None,
    problem: Problem | None = None,
    report: bool | None = None,
) -> Result:
    """Run (or, with ``resume``, continue) a tuning job by its ``optimizer.method``; write checkpoint,
    history, gains and report.

    on_step(state) is called after every step, after any checkpoint (tests use it to interrupt).
    """
    kwargs = dict(resume=resume, log=log, on_step=on_step, problem=problem, report=report)
    if cfg.optimizer.method == "population":
        from tuning.population import run_population

        return run_population(cfg, out_dir, **kwargs)
    if cfg.optimizer.method in ("sobol", "cmaes"):
        from tuning.search import run_search

        return run_search(cfg, out_dir, **kwargs)
    return guarded(cfg, out_dir, resume, lambda out: _run(cfg, out, **kwargs))


def guarded(cfg: TuningConfig, out_dir, resume: bool, body: Callable):
    """``body(out)`` for every method: a fresh run refuses an existing checkpoint, the output folder is
    checked before anything compiles, and a failed write says how to resume."""
    out = Path(out_dir) if out_dir is not None else cfg.output_dir
    ckpt = out / CHECKPOINT
    if ckpt.exists() and not resume:
        raise ConfigError(f"{ckpt} exists: pass --resume to continue that job, or choose another --out")
    check_output_folder(out)  # creatable and writable, before anything compiles
    try:
        return body(out)
    except FilesystemError as exc:  # the last checkpoint stays: a resume continues from it
        raise exc.with_hint(f"the last checkpoint is kept in {out}; free space, then run the same command with --resume") from None


def _run(cfg: TuningConfig, out: Path, *, resume: bool, log: Callable, on_step: Callable | None, problem: Problem | None,
         report: bool | None) -> Result:
    ckpt = out / CHECKPOINT
    optimizer = make_optimizer(cfg.optimizer)
    problem = problem or Problem(cfg)
    spec = cfg.spec
    n_steps = cfg.optimizer.steps
    validation = jnp.asarray(cfg.validation_seeds, dtype=jnp.uint32)

    if resume and ckpt.exists():
        state = load_checkpoint(ckpt, cfg, optimizer)
        log(f"resuming {cfg.name} from step {state.step} ({ckpt})")
    else:
        if resume:
            log(f"--resume: no checkpoint in {out}; starting from step 0")
        u0 = np.asarray(spec.initial())
        started = time.perf_counter()
        val0, _ = problem.evaluate(jnp.asarray(u0), validation)
        val0 = float(val0)
        row = {"step": 0, "loss": math.nan, "val_loss": val0, "grad_norm": math.nan, "seconds": time.perf_counter() - started,
               "skipped": False, "diverged": 0, "lr": math.nan, "u": u0.tolist()}
        log(f"{cfg.name}: {spec.size} parameters ({', '.join(spec.labels)}), {len(cfg.train_seeds)} training seeds "
            f"(batch {cfg.batch}), {len(cfg.validation_seeds)} validation seeds, {cfg.horizon:g} s rollouts "
            f"({cfg.n_steps} steps), {cfg.gradient}-mode gradients")
        log(f"step    0/{n_steps}  validation loss of the initial gains {val0:.4e}")
        state = State(0, u0, optimizer.init(jnp.asarray(u0)), u0, val0 if math.isfinite(val0) else math.inf, 0, 0, val0,
                      [row], [], time.perf_counter() - started, False)

    schedule = make_schedule(cfg.optimizer)
    update = jax.jit(lambda g, s, u: optimizer.update(g, s, u))
    project = jax.jit(spec.project)
    while state.step < n_steps and not state.stopped_early:
        started = time.perf_counter()
        k = state.step
        seeds = jnp.asarray(batch_seeds(cfg, k))
        (loss, per), grad = problem.value_and_grad(jnp.asarray(state.u), seeds)
        loss, grad = float(loss), np.asarray(grad)
        grad_norm = float(np.linalg.norm(grad)) if _finite(grad) else math.nan
        skipped = not (_finite(loss) and _finite(grad))
        u, opt_state, skipped_list = state.u, state.opt_state, state.skipped
        if skipped:
            skipped_list = skipped_list + [k + 1]
        else:
            updates, opt_state = update(jnp.asarray(grad), opt_state, jnp.asarray(u))
            u = np.asarray(project(jnp.asarray(u) + updates))
        step = k + 1
        val, best_u, best_val, best_step, since_best = None, state.best_u, state.best_val, state.best_step, state.since_best
        stopped = False
        if step % cfg.optimizer.validate_every == 0 or step == n_steps:
            val = float(problem.evaluate(jnp.asarray(u), validation)[0])
            if math.isfinite(val) and val < best_val * (1.0 - cfg.optimizer.min_improvement):
                best_u, best_val, best_step, since_best = u, val, step, 0
            else:
                since_best += 1
                stopped = cfg.optimizer.patience > 0 and since_best >= cfg.optimizer.patience
        seconds = time.perf_counter() - started
        row = {"step": step, "loss": loss, "val_loss": val, "grad_norm": grad_norm, "seconds": seconds, "skipped": skipped,
               "diverged": int(np.sum(np.asarray(per["diverged"]))), "lr": float(schedule(k)), "u": np.asarray(u).tolist()}
        state = State(step, u, opt_state, best_u, best_val, best_step, since_best, val if val is not None else state.last_val,
                      state.history + [row], skipped_list, state.elapsed + seconds, stopped)
        validated = [(r["step"], r["val_loss"]) for r in state.history if r.get("val_loss") is not None]
        log(format_progress(row, n_steps, validated[-1] if validated else None))
        if stopped:
            log(f"early stop: no validation improvement in {cfg.optimizer.patience} validations; best at step {best_step}")
        if step % cfg.checkpoint_every == 0 or stopped or step == n_steps:
            save_checkpoint(ckpt, cfg, state)
        if on_step is not None:
            on_step(state)

    if state.skipped:
        log(f"skipped {len(state.skipped)} step(s) with a non-finite loss or gradient: {state.skipped}")
    tuned = problem.gains(jnp.asarray(state.best_u))
    paths = write_outputs(cfg, out, state, tuned)
    result = Result(tuned, state.best_u, state.best_step, state.best_val, state.history[0]["val_loss"], state.step,
                    state.skipped, state.history, state.elapsed, state.stopped_early, paths)
    log(f"best validation loss {state.best_val:.4e} at step {state.best_step} (initial {result.initial_val:.4e}); "
        f"{state.step} steps in {state.elapsed:.1f} s; tuned gains in {paths['gains']}")
    if report if report is not None else cfg.report.enabled:
        from tuning.report import write_report

        paths.update(write_report(cfg, out, result, log=log))
    return result


def write_outputs(cfg: TuningConfig, out: Path, state: State, tuned: Gains) -> dict:
    """tuned_gains.toml (a gains file for simulate / sweep / reproduce) and history.csv."""
    gains_path = out / "tuned_gains.toml"
    values = np.asarray(cfg.spec.values(jnp.asarray(state.best_u)))
    comment = (f"Tuned by `quadjax tune` ({cfg.name}): {cfg.description}\n"
               f"from {cfg.label}; best validation loss {state.best_val:.6g} at step {state.best_step} of {state.step}\n"
               f"tuned: " + ", ".join(f"{l} = {v:.6g}" for l, v in zip(cfg.spec.labels, values)))
    write_gains_file(gains_path, tuned, comment)
    header = ["step", "loss", "val_loss", "grad_norm", "seconds", "skipped", "diverged", "lr", *cfg.spec.labels]
    lines = [",".join(header)]
    for row in state.history:
        gains = np.asarray(cfg.spec.values(jnp.asarray(row["u"])))
        cells = [row["step"], row["loss"], "" if row["val_loss"] is None else row["val_loss"], row["grad_norm"], row["seconds"],
                 int(row["skipped"]), row["diverged"], row["lr"], *gains]
        lines.append(",".join(f"{c:.8g}" if isinstance(c, float) else str(c) for c in cells))
    history_path = out / "history.csv"
    atomic_write_text(history_path, "\n".join(lines) + "\n")
    return {"gains": gains_path, "history": history_path, "checkpoint": out / CHECKPOINT}


def run_config(path, out_dir=None, *, resume: bool = False, report: bool | None = None, log: Callable = print,
               max_rollouts: int | None = None) -> Result:
    """``quadjax tune PATH``: parse and validate the config (raising ConfigError before any compile), then run."""
    from tuning.config import load_tuning

    cfg = load_tuning(path, max_rollouts)

    def flushed(*args):
        log(*args)
        sys.stdout.flush()  # progress of a long job shows up at once in a log file too

    method = cfg.optimizer.method
    flushed(f"tune: method {method}, at most {cfg.n_rollouts:,} training and validation rollouts of {cfg.n_steps:,} steps "
            + (f"(the search's: {cfg.search_steps:,} steps of {cfg.search_dt:g} s) " if cfg.search_dt else "")
            + f"({len(cfg.scenario_names)} scenarios, batch {cfg.batch}, {cfg.optimizer.steps} steps"
            + (f", population {cfg.optimizer.population})" if method != "gradient" else ")"))
    return run(cfg, out_dir, resume=resume, report=report, log=flushed)
