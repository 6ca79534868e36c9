"""Population tuning: K starting points optimised at once as one batch of the simulator, with
successive halving (the risk-aware selection it ends with is ``tuning.selection``).

    result = run_population(load_tuning("configs/tuning/iaibsmc_hover_d6.toml"), "out/tune/x")

Starts (``population_starts``): the config's initial gains (Table II or its gains file), the
gains files of ``optimizer.starts_files``, then points of a scrambled Sobol sequence in the u box
of the bounds (log-uniform for log gains). With ``optimizer.screen = M`` the Sobol points are the
best of M screened on ``seeds.batch`` training seeds (forward rollouts only, within the limits).

One step, one compiled program whatever the culling: N = K x batch x C rollouts (C scenarios),
each rollout r belonging to a member m_r. The A members still alive share the N slots: each gets
K x batch / A of the step's training seeds (the same seeds for every member: common random
numbers), so compute moves to the survivors as the population shrinks while the shapes stay
fixed. The loss of member k is its scenarios' weighted mean (or CVaR) over its own rollouts
(``member_losses``); the gradient of every member comes from one forward-mode pass (tangent e_p
for all members at once: member k's loss depends on its own u only; ``tuning.gradient`` lays the
tangents out as copies of the population when its slots are few), then one optax update per
member (vmapped, so a clip_by_global_norm clips each member's own gradient).

Successive halving: every ``optimizer.halving_every`` steps the alive members are scored on
validation seeds (K x ``optimizer.cull_seeds`` slots shared the same way, so fewer members get
more seeds) and the worse half is dropped, down to ``optimizer.survivors``. At the end every
member's best validated point and its final point are compared on all validation seeds by
``tuning.selection.select`` (the same for every method): the lowest objective among the candidates that never
diverged, else the lowest Wilson upper bound of the divergence rate. The report then evaluates
the chosen gains on the held-out test seeds, which no method sees.

Checkpoints hold the population (u, optimiser states, alive mask, best points, history, rollout
counts); the schedule of seeds is a pure function of (shuffle_seed, step), so a resumed job ends
exactly as an uninterrupted one.
"""

from __future__ import annotations

import json
import math
import time
import warnings
from pathlib import Path
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from quadjax.config import load_gains_file
from quadjax.errors import ConfigError
from quadjax.io import atomic_write_text

from tuning.config import TuningConfig
from tuning.gradient import value_and_jacobian
from tuning.job import CHECKPOINT, Problem, Result, guarded, make_optimizer, make_schedule, write_npz
from tuning.loss import indexed_rollouts
from tuning.selection import score_candidates, screen_seeds, select, wilson_upper  # noqa: F401  (re-exported)

POPULATION_CHECKPOINT_VERSION = 1


# --- starts ----------------------------------------------------------------------------------------


def sobol_u(cfg: TuningConfig, n: int, seed: int) -> np.ndarray:
    """n points of a scrambled Sobol sequence in the u box of the bounds, (n, P)."""
    from scipy.stats import qmc

    spec = cfg.spec
    lo, hi = np.asarray(spec.lower(), float), np.asarray(spec.upper(), float)
    if n == 0:
        return np.zeros((0, spec.size))
    with warnings.catch_warnings():  # n need not be a power of 2 here: the first n points of the sequence
        warnings.simplefilter("ignore", UserWarning)
        x = qmc.Sobol(d=spec.size, scramble=True, seed=seed).random(n)
    return lo + (hi - lo) * x


def file_u(cfg: TuningConfig, path: Path) -> np.ndarray:
    """u of a gains file's values of the tuned entries (tied axes: their mean), clipped into the bounds."""
    gains = load_gains_file(path, "optimizer.starts_files")
    values = [float(np.mean(np.asarray(getattr(gains, e.name))[list(e.axes)])) for e in cfg.spec.entries]
    u = np.asarray([float(e.to_u(jnp.asarray(max(v, e.low) if e.transform == "log" else v))) for e, v in zip(cfg.spec.entries, values)])
    return np.asarray(cfg.spec.project(jnp.asarray(u)))


def population_starts(cfg: TuningConfig, problem: Problem, log: Callable = print) -> tuple[np.ndarray, dict]:
    """The K starts (K, P) and what they cost: initial gains, gains files, then (screened) Sobol points."""
    opt = cfg.optimizer
    fixed = [np.asarray(cfg.spec.initial())] + [file_u(cfg, Path(p)) for p in opt.starts_files]
    n_sobol = opt.population - len(fixed)
    info = {"screened": 0, "screen_rollouts": 0}
    if n_sobol <= 0:
        return np.stack(fixed[:opt.population]), info
    if not opt.screen:
        return np.concatenate([np.stack(fixed), sobol_u(cfg, n_sobol, opt.sobol_seed)]), info
    candidates = sobol_u(cfg, opt.screen, opt.sobol_seed)
    # Blocks of 64 candidates at least: small batches use the CPU's vector units poorly.
    scores, _, rollouts = score_candidates(cfg, problem, candidates, screen_seeds(cfg), chunk=min(max(opt.population, 64), opt.screen),
                                           log=log)
    best = np.argsort(np.where(np.isfinite(scores), scores, np.inf), kind="stable")[:n_sobol]
    info = {"screened": len(candidates), "screen_rollouts": rollouts, "screen_best": float(np.min(scores))}
    log(f"population: screened {len(candidates)} Sobol points on {len(screen_seeds(cfg))} training seeds "
        f"({rollouts} rollouts); best training loss {np.min(scores):.4e}")
    return np.concatenate([np.stack(fixed), candidates[best]]), info


# --- the population's loss and gradient ------------------------------------------------------------


def member_losses(objective, member, scenario, mask, n_members: int, weights, cvar_fraction: float):
    """Per-member loss (K,): sum over scenarios c of weight_c x (mean or CVaR over the member's
    rollouts on c). objective, member, scenario, mask: (N,). A member without rollouts gets 0."""
    C = weights.shape[0]
    groups = n_members * C
    group = member * C + scenario
    inside = (group[None, :] == jnp.arange(groups)[:, None]) & mask[None, :]  # (G, N)
    count = jnp.sum(inside, axis=1)
    if cvar_fraction >= 1.0:
        total = jnp.sum(jnp.where(inside, objective[None, :], 0.0), axis=1)
        value = total / jnp.maximum(count, 1)
    else:
        worst = jnp.maximum(jnp.ceil(cvar_fraction * count), 1.0)
        ranked = -jnp.sort(-jnp.where(inside, objective[None, :], -jnp.inf), axis=1)
        take = jnp.arange(objective.shape[0])[None, :] < worst[:, None]
        value = jnp.sum(jnp.where(take, ranked, 0.0), axis=1) / worst
    value = jnp.where(count > 0, value, 0.0).reshape(n_members, C)
    return jnp.sum(value * weights[None, :], axis=1)


class Slots(NamedTuple):
    """One flat batch of rollouts: whose (member), on which scenario and seed, counted or padding."""

    member: np.ndarray  # (N,) int32
    scenario: np.ndarray  # (N,) int32
    seeds: np.ndarray  # (N,) uint32
    mask: np.ndarray  # (N,) bool


def share_slots(alive: np.ndarray, per_scenario: int, pool: np.ndarray, n_scenarios: int) -> Slots:
    """Share ``per_scenario`` slots per scenario among the alive members, each getting the first
    per_scenario // A seeds of ``pool`` (at most len(pool)); slots left over are padding."""
    members = np.flatnonzero(alive)
    q = min(per_scenario // max(len(members), 1), len(pool))
    member, scenario, seeds, mask = [], [], [], []
    for c in range(n_scenarios):
        m = np.repeat(members, q)
        s = np.tile(pool[:q], len(members))
        pad = per_scenario - len(m)
        member += [m, np.zeros(pad, int)]
        seeds += [s, np.full(pad, pool[0])]
        mask += [np.ones(len(m), bool), np.zeros(pad, bool)]
        scenario.append(np.full(per_scenario, c))
    return Slots(np.concatenate(member).astype(np.int32), np.concatenate(scenario).astype(np.int32),
                 np.concatenate(seeds).astype(np.uint32), np.concatenate(mask))


def step_seeds(cfg: TuningConfig, step: int) -> np.ndarray:
    """The training seeds of population step ``step``: a permutation, a pure function of (shuffle_seed, step)."""
    train = np.asarray(cfg.train_seeds, dtype=np.uint32)
    return train[np.random.default_rng([cfg.shuffle_seed, 1, step]).permutation(len(train))]


class PopulationProblem:
    """The jitted population loss, gradient and evaluation of a job (one compiled shape each)."""

    def __init__(self, cfg: TuningConfig, problem: Problem | None = None):
        self.cfg, self.problem = cfg, problem or Problem(cfg)
        self.K = cfg.optimizer.population
        self.value_and_grad = self.problem._with_draws(jax.jit(self._value_and_grad))
        self.evaluate = self.problem._with_draws(jax.jit(self._evaluate))

    def _losses(self, U, slots: Slots, options, vehicle, draws):
        """Losses and diverged counts of the members U (K', P) on their slots; K' = g K (g copies of
        the population, ``tuning.gradient``) flies every slot g times, once per copy."""
        p, cfg = self.problem, self.cfg
        copies = U.shape[0] // self.K
        if copies > 1:
            offset = lambda x: jnp.concatenate([x + c * self.K for c in range(copies)])
            tile = lambda x: jnp.concatenate([x] * copies)
            slots = Slots(offset(slots.member), tile(slots.scenario), tile(slots.seeds), tile(slots.mask))
        gains = jax.vmap(lambda u: cfg.spec.to_gains(u, p.base))(U[slots.member])
        per = indexed_rollouts(gains, p.scenarios, p.windows, slots.scenario, slots.seeds, vehicle, p.model, p.dt, options, draws)
        losses = member_losses(per["objective"], slots.member, slots.scenario, slots.mask, U.shape[0], p.weights,
                               cfg.terms.cvar_fraction)
        diverged = jax.ops.segment_sum((per["diverged"] & slots.mask).astype(jnp.int32), slots.member, U.shape[0])
        return losses, diverged

    def _value_and_grad(self, U, slots: Slots, draws):
        """(losses (K,), diverged counts (K,)), gradients (K, P)."""
        p = self.problem
        f = lambda V: self._losses(V, slots, p.grad_options, p.train_vehicle, draws)
        if self.cfg.gradient == "reverse":
            total = lambda V: (lambda out: (jnp.sum(out[0]), out))(f(V))
            (_, out), grad = jax.value_and_grad(total, has_aux=True)(U)
            return out, grad
        # Forward mode, the tangents laid out as rollouts (tuning.gradient): f of g copies of U.
        return value_and_jacobian(f, U, slots.member.shape[0])

    def _evaluate(self, U, slots: Slots, draws):
        return self._losses(U, slots, self.problem.eval_options, self.problem.vehicle, draws)


# --- state, checkpoints ----------------------------------------------------------------------------


class PopState(NamedTuple):
    step: int
    U: np.ndarray  # (K, P)
    opt_state: object  # optax state with a leading K axis
    alive: np.ndarray  # (K,) bool
    best_u: np.ndarray  # (K, P) each member's best validated point
    best_val: np.ndarray  # (K,)
    history: list
    rollouts: dict  # {"screen", "train", "validation"}: rollouts computed
    elapsed: float


def save_population(path: Path, cfg: TuningConfig, state: PopState) -> None:
    leaves = jax.tree_util.tree_leaves(state.opt_state)
    meta = {"version": POPULATION_CHECKPOINT_VERSION, "method": "population", "fingerprint": cfg.fingerprint,
            "step": state.step, "history": state.history, "rollouts": state.rollouts, "elapsed": state.elapsed,
            "rng": {"shuffle_seed": cfg.shuffle_seed, "next_step": state.step}, "n_opt_leaves": len(leaves)}
    write_npz(path, meta, {"U": state.U, "alive": state.alive, "best_u": state.best_u, "best_val": state.best_val}, leaves)


def load_population(path: Path, cfg: TuningConfig, template) -> PopState:
    try:
        with np.load(path) as data:
            meta = json.loads(str(data["meta"]))
            arrays = {k: np.asarray(data[k]) for k in ("U", "alive", "best_u", "best_val")}
            leaves = [np.asarray(data[f"opt_{i}"]) for i in range(meta["n_opt_leaves"])]
    except (OSError, KeyError, ValueError) as exc:
        raise ConfigError(f"--resume: cannot read the checkpoint {path}: {exc}") from None
    if meta.get("version") != POPULATION_CHECKPOINT_VERSION or meta.get("method") != "population":
        raise ConfigError(f"--resume: {path} is not a population checkpoint of version {POPULATION_CHECKPOINT_VERSION}")
    if meta["fingerprint"] != cfg.fingerprint:
        raise ConfigError(f"--resume: {path} was written by a different tuning config (fingerprint {meta['fingerprint']}, "
                          f"this config {cfg.fingerprint}); use another --out or drop --resume")
    treedef = jax.tree_util.tree_structure(template)
    opt_state = jax.tree_util.tree_unflatten(treedef, [jnp.asarray(x) for x in leaves])
    return PopState(meta["step"], arrays["U"], opt_state, arrays["alive"].astype(bool), arrays["best_u"], arrays["best_val"],
                    meta["history"], meta["rollouts"], meta["elapsed"])


# --- the loop --------------------------------------------------------------------------------------


def run_population(cfg: TuningConfig, out_dir=None, *, resume: bool = False, log: Callable = print,
                   on_step: Callable | None = None, problem=None, report: bool | None = None) -> Result:
    """Run (or resume) a population job; write the checkpoint, history, tuned gains and report.

    problem: a ``PopulationProblem`` (or a ``tuning.job.Problem`` to build it on) to reuse compiled functions."""
    return guarded(cfg, out_dir, resume, lambda out: _run(cfg, out, resume=resume, log=log, on_step=on_step, problem=problem,
                                                          report=report))


def _run(cfg, out: Path, *, resume, log, on_step, problem, report) -> Result:
    opt = cfg.optimizer
    K, C = opt.population, len(cfg.scenario_names)
    pop = problem if isinstance(problem, PopulationProblem) else PopulationProblem(cfg, problem)
    optimizer = make_optimizer(opt)
    init = jax.jit(jax.vmap(optimizer.init))
    update = jax.jit(jax.vmap(optimizer.update))
    project = jax.jit(jax.vmap(cfg.spec.project))
    ckpt = out / CHECKPOINT
    started = time.perf_counter()
    if resume and ckpt.exists():
        state = load_population(ckpt, cfg, init(jnp.zeros((K, cfg.spec.size))))
        log(f"resuming {cfg.name} (population) from step {state.step} ({ckpt})")
    else:
        if resume:
            log(f"--resume: no checkpoint in {out}; starting from step 0")
        log(f"{cfg.name}: population of {K} ({len(opt.starts_files)} gains files, the initial gains, Sobol), "
            f"{cfg.spec.size} parameters, {cfg.batch} x {K} training rollouts per step and scenario, halving every "
            f"{opt.halving_every or 'never'} steps down to {opt.survivors}, {cfg.gradient}-mode gradients")
        U, info = population_starts(cfg, pop.problem, log)
        state = PopState(0, U, init(jnp.asarray(U)), np.ones(K, bool), U.copy(), np.full(K, np.inf), [],
                         {"screen": info["screen_rollouts"], "train": 0, "validation": 0}, time.perf_counter() - started)
    schedule = make_schedule(opt)
    validation = np.asarray(cfg.validation_seeds, dtype=np.uint32)
    while state.step < opt.steps:
        t0 = time.perf_counter()
        k = state.step
        slots = share_slots(state.alive, K * cfg.batch, step_seeds(cfg, k), C)
        (losses, diverged), grad = pop.value_and_grad(jnp.asarray(state.U), slots)
        losses, grad, diverged = np.asarray(losses), np.asarray(grad), np.asarray(diverged)
        ok = np.isfinite(losses) & np.all(np.isfinite(grad), axis=1) & state.alive
        grad = np.where(ok[:, None], grad, 0.0)
        updates, opt_state = update(jnp.asarray(grad), state.opt_state, jnp.asarray(state.U))
        moved = np.asarray(project(jnp.asarray(state.U) + updates))
        # A member whose gradient was not finite (or that is culled) keeps its point and optimiser state.
        U = np.where(ok[:, None], moved, state.U)
        opt_state = jax.tree_util.tree_map(lambda new, old: jnp.where(jnp.reshape(jnp.asarray(ok), (K,) + (1,) * (new.ndim - 1)), new, old),
                                           opt_state, state.opt_state)
        rollouts = dict(state.rollouts, train=state.rollouts["train"] + K * cfg.batch * C)
        step = k + 1
        alive, best_u, best_val = state.alive.copy(), state.best_u.copy(), state.best_val.copy()
        val = None
        cull = opt.halving_every and step % opt.halving_every == 0
        if cull or step == opt.steps:
            vslots = share_slots(alive, K * opt.cull_seeds, validation, C)
            val, _ = pop.evaluate(jnp.asarray(U), vslots)
            val = np.where(alive & np.isfinite(np.asarray(val)), np.asarray(val), np.inf)
            rollouts["validation"] += K * opt.cull_seeds * C
            better = val < best_val
            best_u[better], best_val[better] = U[better], val[better]
            n_alive = int(alive.sum())
            keep = max(opt.survivors, math.ceil(n_alive / 2))
            if cull and step < opt.steps and n_alive > keep:
                order = np.argsort(np.where(alive, val, np.inf), kind="stable")
                alive = np.zeros(K, bool)
                alive[order[:keep]] = True
        seconds = time.perf_counter() - t0
        live = np.flatnonzero(state.alive)
        lead = live[np.argmin(np.where(np.isfinite(losses[live]), losses[live], np.inf))]
        row = {"step": step, "loss": float(losses[lead]), "val_loss": None if val is None else float(np.min(val)),
               "grad_norm": float(np.linalg.norm(grad[lead])), "seconds": seconds, "skipped": bool(not ok[lead]),
               "diverged": int(diverged[state.alive].sum()), "lr": float(schedule(k)), "u": U[lead].tolist(),
               "alive": int(alive.sum()), "member": int(lead), "losses": [float(x) if a else None for x, a in zip(losses, state.alive)]}
        state = PopState(step, U, opt_state, alive, best_u, best_val, state.history + [row], rollouts,
                         state.elapsed + seconds)
        text = (f"step {step:>4}/{opt.steps}  best member {lead:>2} loss {row['loss']:.4e}  alive {int(state.alive.sum())}/{K}"
                f"  {seconds:.2f} s/step")
        if val is not None:
            text += f"  validation best {np.min(val):.4e}"
        log(text)
        if step % cfg.checkpoint_every == 0 or step == opt.steps:
            save_population(ckpt, cfg, state)
        if on_step is not None:
            on_step(state)

    t0 = time.perf_counter()
    members = np.flatnonzero(state.alive)
    candidates = np.concatenate([state.best_u[members], state.U[members]])
    chosen = select(cfg, pop.problem, candidates, log)
    rollouts = dict(state.rollouts, selection=chosen["rollouts"])
    elapsed = state.elapsed + time.perf_counter() - t0
    return finish(cfg, out, chosen, state.history, elapsed, rollouts, log=log, report=report, method="population")


def finish(cfg, out: Path, chosen: dict, history: list, elapsed: float, rollouts: dict, *, log, report, method: str) -> Result:
    """Write tuned_gains.toml, history.csv and selection.json (and the report) for the chosen point; the Result."""
    from quadjax.config import write_gains_file

    spec = cfg.spec
    u = np.asarray(chosen["u"])
    gains = spec.to_gains(jnp.asarray(u), cfg.base_gains)
    values = np.asarray(spec.values(jnp.asarray(u)))
    total = sum(rollouts.values())
    comment = (f"Tuned by `quadjax tune` ({cfg.name}, method {method}): {cfg.description}\n"
               f"from {cfg.label}; validation loss {chosen['val_loss']:.6g}, {chosen['diverged']}/{chosen['validation_rollouts']} "
               f"validation rollouts diverged; {total} rollouts\n"
               f"tuned: " + ", ".join(f"{l} = {v:.6g}" for l, v in zip(spec.labels, values)))
    paths = {"gains": out / "tuned_gains.toml", "history": out / "history.csv", "checkpoint": out / CHECKPOINT,
             "selection": out / "selection.json"}
    write_gains_file(paths["gains"], gains, comment)
    header = ["step", "loss", "val_loss", "grad_norm", "seconds", "alive", "member", *spec.labels]
    lines = [",".join(header)]
    for row in history:
        cells = [row["step"], row["loss"], "" if row.get("val_loss") is None else row["val_loss"], row.get("grad_norm", math.nan),
                 row["seconds"], row.get("alive", ""), row.get("member", ""), *np.asarray(spec.values(jnp.asarray(row["u"])))]
        lines.append(",".join(f"{c:.8g}" if isinstance(c, float) else str(c) for c in cells))
    atomic_write_text(paths["history"], "\n".join(lines) + "\n")
    summary = {**{k: v for k, v in chosen.items() if k not in ("u", "rollouts")},
               "method": method, "rollouts": rollouts, "rollouts_total": total, "seconds": elapsed, "u": u.tolist(),
               "tuned": dict(zip(spec.labels, map(float, values)))}
    atomic_write_text(paths["selection"], json.dumps(summary, indent=1, default=float))
    first_val = next((r["val_loss"] for r in history if r.get("val_loss") is not None), math.nan)
    result = Result(gains, u, len(history), chosen["val_loss"], first_val, len(history), [], history, elapsed, False, paths)
    log(f"{method}: chose validation loss {chosen['val_loss']:.4e} ({chosen['diverged']} of {chosen['validation_rollouts']} "
        f"validation rollouts diverged, 95 % upper bound {chosen['wilson_upper']:.3f}); {total} rollouts "
        f"({', '.join(f'{k} {v}' for k, v in rollouts.items())}) in {elapsed:.1f} s; tuned gains in {paths['gains']}")
    if report if report is not None else cfg.report.enabled:
        from tuning.report import write_report

        paths.update(write_report(cfg, out, result, log=log, selection=summary))
    return result
