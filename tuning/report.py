"""The tuning report: loss curves, tuned gains, and a before/after table on held-out seeds.

``write_report(cfg, out, result)`` writes into ``out``:

- ``report.md``: the job, the optimisation (steps, time, skipped steps, early stop), the tuned
  gains beside their initial values, and the held-out table: every scenario of
  ``report.scenarios`` (by default every hover group d1-d6 and both tracking references, with
  and without d6), for the paper's Table II gains and the tuned gains, each in two models: with
  the job's limits (rotor saturation, tilt limit) and in the paper's model (no limits);
- ``loss_curves.png``: training and validation loss, gradient norm, tuned gains against step;
- ``response_<scenario>.png``: x(t) before/after for the hover groups d1 and d6 (step response
  and disturbance rejection), ``tracking_<scenario>.png``: paths and tracking errors for the
  tracking scenarios with d6;
- ``heldout.csv`` (one row per gains x model x scenario) and ``summary.json``.

Held-out seeds are the job's test seeds: all of them on the training scenarios, the first
``report.seeds`` on other scenarios with noise, one on noise-free scenarios (their rollouts do
not depend on the seed). "Table II" means the preset's hover column on hover scenarios and its
tracking column on tracking scenarios; the tuned gains are the same on every scenario. Every
number comes from ``tuning.loss.flat_rollouts``: the simulator's own rollouts, so its x MSE is ``quadjax.simulate``'s.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from quadjax.config import load_preset, load_scenario, vehicle_with_limits
from quadjax.control import ControllerOptions, Gains
from quadjax.io import atomic_write_text, write_csv
from quadjax.params import PAPER_VEHICLE
from quadjax.tree import stack

from tuning.config import TuningConfig
from tuning.optimizer_config import SEARCH_METHODS
from tuning.loss import LossWindows, flat_rollouts, loss_options

PAPER_MODEL = ControllerOptions()  # the paper's model: no rotor limits, no tilt limit beyond asin's range
RESPONSE_SCENARIOS = ("hover_d1", "hover_d6")
_flat_rollouts = jax.jit(flat_rollouts)  # one jit for every report: the options are a traced argument
TRACKING_FIGURES = ("ellipse_d6", "spiral_d6")


def _has_noise(spec) -> bool:
    return bool(np.any(np.asarray(spec.scenario.disturbance.noise_std) != 0))


def reference_gains(cfg: TuningConfig, scenario: str) -> Gains:
    """The paper's Table II gains for a scenario (hover or tracking column), or the job's initial gains."""
    controller = cfg.source.get("controller", {}) if cfg.source else {}
    if "preset" in controller:
        preset = controller["preset"]
        preset = preset[0] if isinstance(preset, list) else preset  # preset = ["IAIBSMC"] is allowed too
        return load_preset(preset, "hover" if scenario.startswith("hover") else "tracking")
    return cfg.spec.to_gains(cfg.spec.initial(), cfg.base_gains)


def evaluate(cfg: TuningConfig, gains: dict, scenarios, options: ControllerOptions, seeds_for: Callable,
             save_every: int = 0, dt: float | None = None, rotor_limits: tuple | None = None) -> dict:
    """Roll out every (label, scenario) on its seeds at the scenario's own horizon, with the
    controller ``options`` on a vehicle whose rotors are limited to ``rotor_limits`` (rad/s; None: no limits).

    gains: {label: Gains or {scenario: Gains}}; seeds_for(label, scenario) -> list of seeds.
    Returns {(label, scenario): dict of NumPy arrays over the seeds (and the trajectory of the first seed)}.
    """
    dt = cfg.dt if dt is None else dt
    specs = {s: load_scenario(s) for s in scenarios}
    by_horizon = {}
    for s, spec in specs.items():
        horizon = spec.horizon if cfg.report.horizon is None else min(spec.horizon, cfg.report.horizon)
        by_horizon.setdefault(horizon, []).append(s)
    out = {}
    for horizon, names in by_horizon.items():
        n_steps = round(horizon / dt)
        every = save_every if save_every and n_steps % save_every == 0 else 0
        items = []  # (label, scenario, seed)
        for label in gains:
            for s in names:
                items += [(label, s, seed) for seed in seeds_for(label, s)]
        pick = lambda label, s: gains[label][s] if isinstance(gains[label], dict) else gains[label]
        windows = []
        for _, s, _ in items:
            w = specs[s].metrics.get("mse_window", (20.0, 30.0))
            w = (min(w[0], horizon - dt), min(w[1], horizon))
            windows.append(w)
        terms = dataclasses.replace(cfg.terms, rotor_speed_bounds=rotor_limits)
        options_r = loss_options(n_steps, options, terms, rotor_chain=rotor_limits is not None, save_every=every,
                                 divergence_position_error=cfg.divergence_position_error)
        per = _flat_rollouts(
            stack([pick(l, s) for l, s, _ in items]), stack([specs[s].scenario for _, s, _ in items]),
            LossWindows(jnp.asarray(windows, dtype=float), jnp.asarray(windows, dtype=float)),
            jnp.asarray([seed for _, _, seed in items], dtype=jnp.uint32), vehicle_with_limits(rotor_limits), PAPER_VEHICLE,
            jnp.asarray(dt, dtype=float), options=options_r,
        )
        per = jax.tree_util.tree_map(np.asarray, per)
        for key in {(l, s) for l, s, _ in items}:
            rows = [i for i, it in enumerate(items) if it[:2] == key]
            entry = {k: v[rows] for k, v in per.items() if k != "trajectory"}
            if "trajectory" in per:
                entry["trajectory"] = jax.tree_util.tree_map(lambda x: x[rows[0]], per["trajectory"])
            out[key] = entry
    return out


def _mean_ok(values, diverged) -> float:
    ok = ~np.asarray(diverged, bool)
    return float(np.mean(values[ok])) if ok.any() else math.nan


def _p95_ok(values, diverged) -> float:
    ok = ~np.asarray(diverged, bool)
    return float(np.percentile(values[ok], 95)) if ok.any() else math.nan


def summarise(entry: dict) -> dict:
    from tuning.selection import wilson_upper

    d = entry["diverged"]
    return {
        "seeds": int(len(d)),
        "diverged_fraction": float(np.mean(d)),
        "diverged": int(np.sum(d)),
        "diverged_upper95": float(wilson_upper(int(np.sum(d)), len(d))),  # Wilson score bound of the divergence rate
        "mse_x_p95": _p95_ok(entry["mse"][:, 0], d),
        "mse_x": _mean_ok(entry["mse"][:, 0], d),
        "mse_y": _mean_ok(entry["mse"][:, 1], d),
        "mse_z": _mean_ok(entry["mse"][:, 2], d),
        "max_error_x": _mean_ok(entry["max_abs_error"][:, 0], d),
        "objective": float(np.mean(entry["objective"])),
        "peak_command_speed": float(np.max(entry["peak_command_speed"])),
        "saturated_fraction": float(np.mean(entry["saturated_fraction"])),
        "peak_tilt": float(np.max(entry["peak_tilt"][~d.astype(bool)])) if (~d.astype(bool)).any() else math.nan,
    }


UNCERTAIN_MODEL = "limits + uncertainty"


def uncertain_rows(cfg: TuningConfig, u) -> list:
    """A robust job's initial and tuned gains under its own draws (``tuning.uncertainty``: seed s
    flies trial s) on every test seed, within the limits, at the training horizon: report rows."""
    from tuning.job import Problem

    problem = Problem(cfg)
    test = jnp.asarray(cfg.test_seeds, jnp.uint32)
    U = jnp.stack([jnp.asarray(cfg.spec.initial()), jnp.asarray(u)])
    _, per = problem.evaluate_many(U, jnp.broadcast_to(test, (2, test.shape[0])))
    per = {k: np.asarray(v) for k, v in per.items() if k != "trajectory"}
    rows = []
    for i, label in enumerate(("initial", "tuned")):
        for c, s in enumerate(cfg.scenario_names):
            rows.append({"gains": label, "model": UNCERTAIN_MODEL, "scenario": s, **summarise({k: v[i, c] for k, v in per.items()})})
    return rows


def _fmt(x, digits=3) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    return f"{x:.{digits}g}" if abs(x) < 1e4 else f"{x:.{digits}e}"


def loss_figure(cfg: TuningConfig, history: list, path: Path) -> Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from quadjax.plots import save_figure

    steps = np.asarray([r["step"] for r in history])
    loss = np.asarray([np.nan if r["loss"] is None else r["loss"] for r in history], float)
    val_steps = np.asarray([r["step"] for r in history if r.get("val_loss") is not None])
    val = np.asarray([r["val_loss"] for r in history if r.get("val_loss") is not None], float)
    grad = np.asarray([r["grad_norm"] for r in history], float)
    values = np.asarray([np.asarray(cfg.spec.values(jnp.asarray(r["u"]))) for r in history])
    figure = Figure(figsize=(9.0, 9.0), dpi=110)
    FigureCanvasAgg(figure)
    top, middle, bottom = figure.subplots(3, 1, sharex=True)
    top.semilogy(steps, np.where(loss > 0, loss, np.nan), ".-", lw=1, label="training loss (minibatch)")
    top.semilogy(val_steps, np.where(val > 0, val, np.nan), "o-", lw=1.5, label="validation loss")
    skipped = [r["step"] for r in history if r.get("skipped")]
    for s in skipped:
        top.axvline(s, color="red", lw=0.6, alpha=0.5)
    top.set_ylabel("loss")
    top.legend(fontsize=8)
    top.grid(True, which="both", alpha=0.3)
    top.set_title(f"{cfg.name}: loss (red lines: skipped non-finite steps)" if skipped else f"{cfg.name}: loss")
    middle.semilogy(steps, np.where(grad > 0, grad, np.nan), ".-", lw=1, color="tab:gray")
    middle.set_ylabel("|gradient| in u")
    middle.grid(True, which="both", alpha=0.3)
    for n, label in enumerate(cfg.spec.labels):
        # Relative to the initial value (absolute for a gain that starts at 0); zero drawn at the floor.
        relative = values[:, n] / values[0, n] if values[0, n] != 0 else values[:, n]
        bottom.plot(steps, np.maximum(relative, 1e-3), lw=1.2, label=label + ("" if values[0, n] != 0 else " (absolute)"))
    bottom.set_yscale("log")
    bottom.set_ylabel("gain / initial gain (floor 1e-3)")
    bottom.set_xlabel("optimiser step")
    bottom.grid(True, alpha=0.3)
    bottom.legend(fontsize=7, ncol=3)
    figure.tight_layout()
    return save_figure(figure, path)


def write_report(cfg: TuningConfig, out, result, *, log: Callable = print, random_search: dict | None = None,
                 selection: dict | None = None) -> dict:
    """Evaluate on held-out seeds and write report.md, heldout.csv, summary.json and the figures."""
    from quadjax import plots

    out = Path(out)
    started = time.perf_counter()
    scenarios = list(dict.fromkeys(cfg.report.scenarios))
    test = list(cfg.test_seeds)
    specs = {s: load_scenario(s) for s in scenarios}
    training = set(cfg.scenario_names)

    def seeds_for(label, s, primary):
        if not _has_noise(specs[s]):
            return test[:1]
        if s in training and primary:
            return test
        return test[:cfg.report.seeds]

    table2 = {s: reference_gains(cfg, s) for s in scenarios}
    gains = {"Table II": table2, "tuned": result.gains}
    extra = {}
    if random_search is not None:
        gains["random search"] = random_search["gains"]
    log(f"report: held-out evaluation of {len(gains)} gain sets on {len(scenarios)} scenarios "
        f"(all {len(test)} test seeds on {', '.join(sorted(training))}, {cfg.report.seeds} on other noisy scenarios)")
    # The 'primary' comparisons (all test seeds): tuned within the limits, Table II in the paper's model.
    limited = evaluate(cfg, gains, scenarios, cfg.controller_options,
                       lambda l, s: seeds_for(l, s, l != "Table II"), save_every=cfg.report.save_every,
                       rotor_limits=cfg.rotor_limits)
    paper = evaluate(cfg, gains, scenarios, PAPER_MODEL,
                     lambda l, s: seeds_for(l, s, l == "Table II"), save_every=cfg.report.save_every)
    rows = []
    for model, results in (("limits", limited), ("paper model", paper)):
        for (label, s), entry in sorted(results.items()):
            rows.append({"gains": label, "model": model, "scenario": s, **summarise(entry)})
    if cfg.random_inputs is not None:
        rows += uncertain_rows(cfg, result.u)
    eval_seconds = time.perf_counter() - started

    # Figures.
    figures = [loss_figure(cfg, result.history, out / "loss_curves.png")]
    pairs = lambda s: {"Table II (paper model)": paper[("Table II", s)]["trajectory"],
                       "tuned (limits)": limited[("tuned", s)]["trajectory"]}
    for s in RESPONSE_SCENARIOS:
        if s in scenarios and "trajectory" in limited[("tuned", s)]:
            figures.append(plots.hover_response(pairs(s), out / f"response_{s}.png",
                                                f"{s}: x(t), Table II (no limits) vs tuned (within the limits)"))
    for s in TRACKING_FIGURES:
        if s in scenarios and "trajectory" in limited[("tuned", s)]:
            figures.append(plots.tracking_figure(pairs(s), out / f"tracking_{s}.png",
                                                 f"{s}: Table II (no limits) vs tuned (within the limits)"))

    by = {(r["gains"], r["model"], r["scenario"]): r for r in rows}
    headline = {}
    for s in cfg.scenario_names:
        before = by.get(("Table II", "paper model", s))
        before_limited = by.get(("Table II", "limits", s))
        after = by.get(("tuned", "limits", s))
        if before and after:
            headline[s] = {
                "table2_paper_model_mse_x": before["mse_x"], "table2_limits_diverged": before_limited["diverged_fraction"]
                if before_limited else None, "tuned_limits_mse_x": after["mse_x"],
                "ratio": before["mse_x"] / after["mse_x"] if after["mse_x"] and not math.isnan(after["mse_x"]) else math.nan,
                "tuned_diverged": after["diverged_fraction"], "tuned_peak_tilt": after["peak_tilt"],
                "tuned_saturated_fraction": after["saturated_fraction"], "tuned_peak_command_speed": after["peak_command_speed"],
                "seeds": after["seeds"],
            }
            if random_search is not None and ("random search", "limits", s) in by:
                rs = by[("random search", "limits", s)]
                headline[s]["random_search_limits_mse_x"] = rs["mse_x"]
                headline[s]["random_search_diverged"] = rs["diverged_fraction"]

    # heldout.csv
    keys = list(rows[0]) if rows else []
    write_csv(out / "heldout.csv", keys, [[r[k] for k in keys] for r in rows])

    summary = {
        "name": cfg.name, "steps": result.steps, "best_step": result.best_step, "best_validation_loss": result.best_val,
        "initial_validation_loss": result.initial_val, "skipped_steps": result.skipped, "stopped_early": result.stopped_early,
        "tuning_seconds": result.elapsed, "evaluation_seconds": eval_seconds, "headline": headline,
        "tuned": dict(zip(cfg.spec.labels, map(float, np.asarray(cfg.spec.values(jnp.asarray(result.u)))))),
        "limits": {"rotor_limits": cfg.rotor_limits is not None,
                   "rotor_speed_max": cfg.rotor_limits[1] if cfg.rotor_limits else None,
                   "rotor_speed_min": cfg.rotor_limits[0] if cfg.rotor_limits else None,
                   "tilt_limit_deg": math.degrees(cfg.controller_options.tilt_limit)},
        **extra,
    }
    if random_search is not None:
        summary["random_search"] = {k: v for k, v in random_search.items() if k not in ("gains", "u")}
    if selection is not None:
        summary["selection"] = selection
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=1, default=float))

    text = markdown(cfg, result, rows, headline, figures, eval_seconds, random_search, selection)
    atomic_write_text(out / "report.md", text)
    log(f"report: {out / 'report.md'} and {len(figures)} figures ({eval_seconds:.0f} s of evaluation)")
    return {"report": out / "report.md", "summary": out / "summary.json", "heldout": out / "heldout.csv",
            "figures": figures}


def markdown(cfg, result, rows, headline, figures, eval_seconds, random_search=None, selection=None) -> str:
    opts = cfg.controller_options
    search = cfg.optimizer.method in SEARCH_METHODS  # gradient-free: no optimiser, learning rate or gradients
    lines = [f"# Tuning report: {cfg.name}", "", cfg.description, ""]
    limits = (f"rotor speeds in [{cfg.rotor_limits[0]:g}, {cfg.rotor_limits[1]:g}] rad/s" if cfg.rotor_limits
              else "no rotor limits") + f", commanded tilt within {math.degrees(opts.tilt_limit):g} deg"
    lines += [
        f"- initial gains: {cfg.label}; tuned: {', '.join(cfg.spec.labels)}",
        f"- loss: {', '.join(f'{w:g} x {s}' for s, w in zip(cfg.scenario_names, cfg.scenario_weights))}; "
        f"axis weights {cfg.terms.axis_weights}; MSE windows {list(cfg.mse_windows)} s; "
        f"actuator {cfg.terms.actuator_weight:g}, tilt {cfg.terms.tilt_weight:g} (above {math.degrees(cfg.terms.tilt_penalty):g} deg), "
        f"divergence {cfg.terms.divergence_weight:g}, CVaR fraction {cfg.terms.cvar_fraction:g}; "
        f"training rollouts {'with' if cfg.train_saturation else 'without'} rotor saturation",
        f"- limits: {limits}",
        f"- rollouts: {cfg.horizon:g} s at dt = {cfg.dt:g} s ({cfg.n_steps} steps), "
        + ("forward only" if search else f"{cfg.gradient}-mode gradients")
        + (f"; the search's training rollouts at dt = {cfg.search_dt:g} s (selection and held-out at {cfg.dt:g} s)"
           if cfg.search_dt else ""),
        f"- seeds: {len(cfg.train_seeds)} training (minibatch {cfg.batch}), {len(cfg.validation_seeds)} validation, "
        f"{len(cfg.test_seeds)} held-out test",
        *([f"- search: {cfg.optimizer.method}, {result.steps} of {cfg.optimizer.steps} rounds of {cfg.optimizer.population} "
           f"candidates" + (f" (initial step {cfg.optimizer.sigma:g} of the u box)" if cfg.optimizer.method == "cmaes" else "")
           + f" in {result.elapsed:.0f} s; chosen validation loss {result.best_val:.4g}"] if search else [
            f"- optimiser: {cfg.optimizer.name}, learning rate {cfg.optimizer.learning_rate:g} ({cfg.optimizer.schedule}), "
            f"clip {cfg.optimizer.clip_norm:g}; {result.steps} of {cfg.optimizer.steps} steps in {result.elapsed:.0f} s"
            + ("; stopped early" if result.stopped_early else ""),
            f"- best validation loss {result.best_val:.4g} at step {result.best_step} (initial {result.initial_val:.4g}); "
            f"skipped steps (non-finite gradient): {result.skipped or 'none'}"]),
        *([] if selection is None else [
            f"- method {selection['method']}: {selection['rollouts_total']} rollouts "
            f"({', '.join(f'{k} {v}' for k, v in selection['rollouts'].items())}) in {selection['seconds']:.0f} s; "
            f"chosen among {len(selection['table'])} candidates on {selection['validation_rollouts']} validation rollouts: "
            f"{selection['diverged']} diverged (95 % Wilson upper bound of the divergence rate {selection['wilson_upper']:.3f})"]),
        "", "![loss curves](loss_curves.png)", "",
        "## Tuned gains", "", "| gain | initial | tuned | bounds |", "|---|---:|---:|---|",
    ]
    tuned = np.asarray(cfg.spec.values(jnp.asarray(result.u)))
    for e, v in zip(cfg.spec.entries, tuned):
        lines.append(f"| {e.label} | {e.init:.4g} | {v:.4g} | [{e.low:g}, {e.high:g}] ({e.transform}) |")
    lines += ["", "## Headline (held-out test seeds)", ""]
    for s, h in headline.items():
        lines.append(
            f"- {s}: x MSE (20-30 s) of Table II in the paper's model (no limits) {_fmt(h['table2_paper_model_mse_x'])} m^2; "
            f"Table II within the limits: {100 * (h['table2_limits_diverged'] or 0):.0f} % of seeds diverge; "
            f"tuned within the limits {_fmt(h['tuned_limits_mse_x'])} m^2 ({h['seeds']} seeds, "
            f"{100 * h['tuned_diverged']:.0f} % diverged): "
            + (f"**{_fmt(h['ratio'])} x lower** than Table II" if h["ratio"] >= 1 else
               f"**{_fmt(1 / h['ratio'])} x higher** than Table II" if h["ratio"] > 0 else "no comparison")
            + (f"; random search with the same number of rollouts: {_fmt(h.get('random_search_limits_mse_x'))} m^2, "
               f"{100 * h['random_search_diverged']:.0f} % of seeds diverged" if "random_search_limits_mse_x" in h else ""))
        lines.append(f"  tuned within the limits: peak commanded rotor speed {h['tuned_peak_command_speed']:.0f} rad/s "
                     f"(commands beyond the limits {100 * h['tuned_saturated_fraction']:.3g} % of the time), "
                     f"peak tilt {_fmt(h['tuned_peak_tilt'])} deg")
    lines += ["", "## Before / after on held-out seeds", "",
              "MSE and max |error| of x over each scenario's MSE window (20-30 s), means over the non-diverged seeds. "
              "'limits': the job's rotor saturation and tilt limit; 'paper model': neither. Table II is the preset's hover "
              "column on hover scenarios, its tracking column on tracking ones.", "",
              "| scenario | gains | model | seeds | diverged (95 % upper) | MSE x | p95 MSE x | MSE y | MSE z | max err x | peak cmd rad/s | sat % | peak tilt deg |",
              "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    order = {s: i for i, s in enumerate(cfg.report.scenarios)}
    for r in sorted(rows, key=lambda r: (order.get(r["scenario"], 99), r["gains"], r["model"])):
        lines.append(f"| {r['scenario']} | {r['gains']} | {r['model']} | {r['seeds']} | {r['diverged']} ({100 * r['diverged_upper95']:.1f} %) | "
                     f"{_fmt(r['mse_x'])} | {_fmt(r['mse_x_p95'])} | {_fmt(r['mse_y'])} | {_fmt(r['mse_z'])} | {_fmt(r['max_error_x'])} | "
                     f"{r['peak_command_speed']:.0f} | {100 * r['saturated_fraction']:.3g} | {_fmt(r['peak_tilt'])} |")
    if cfg.random_inputs is not None:
        lines += ["", f"'{UNCERTAIN_MODEL}': the job's own random inputs (tuning/uncertainty.py; seed s flies trial s of the draw "
                  f"with sampling.seed = {cfg.random_inputs.seed}) within the limits, on every test seed, over the training horizon "
                  f"({cfg.horizon:g} s); 'initial' is the job's initial gains. The other rows fly the nominal vehicle."]
    lines += ["", f"Evaluation took {eval_seconds:.0f} s.", "", "## Figures", ""]
    for f in figures[1:]:
        lines.append(f"![{Path(f).stem}]({Path(f).name})")
    return "\n".join(lines) + "\n"
