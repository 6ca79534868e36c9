"""The paper's published numbers, and the runs that reproduce its experiments (``quadjax reproduce``, ``main``).

``reproduce`` runs Table III (hover, five disturbance groups on D_x, four controllers), Table IV
(response time and overshoot of the hover step, max x error on the ellipse with d6) and the
spiral steady-state error, writes tidy CSV tables (controller, scenario, metric, ours, paper) and
PNG figures like the paper's Figs. 3-14. Nothing here is tuned to match the paper.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from quadjax.config import CONTROLLERS, default_windows, load_gains_file, load_preset, load_scenario
from quadjax.control import Gains
from quadjax.errors import ConfigError, FilesystemError
from quadjax.io import atomic_write_text, check_output_folder, write_csv
from quadjax.params import PAPER_VEHICLE
from quadjax.simulate import SimulationOptions, TrajectorySample, make_timing, simulate_batch
from quadjax.tree import stack

HOVER_GROUPS = ("hover_d1", "hover_d2", "hover_d3", "hover_d4", "hover_d5", "hover_d6")
TABLE3_GROUPS = HOVER_GROUPS[1:]
TRACKING = ("ellipse", "spiral", "ellipse_d6", "spiral_d6")

TABLE3 = {
    # Table III: MSE of x over (20, 30) s, m^2; columns d2..d6 (instantaneous, constant, sine, white noise, comprehensive).
    "AIBC": (4.836e-5, 5.392e-4, 1.601e-4, 1.407e-4, 1.547e-3),
    "IAIBC": (4.780e-5, 5.327e-4, 1.590e-4, 1.411e-4, 1.534e-3),
    "IAIIBC": (4.161e-5, 4.769e-4, 1.348e-4, 1.313e-4, 1.344e-3),
    "IAIBSMC": (1.648e-5, 2.144e-4, 7.806e-5, 1.068e-5, 1.091e-4),
}
TABLE4 = {
    # (controller, scenario, metric): value. Table IV and the text of Sec. IV-B.
    ("IAIBSMC", "hover_d1", "rise_time"): 2.5,  # "response time", s
    ("AIBC", "hover_d1", "rise_time"): 3.0,
    ("IAIBSMC", "hover_d1", "overshoot"): 5.0,  # %
    ("AIBC", "hover_d1", "overshoot"): 7.0,
    ("IAIBSMC", "ellipse_d6", "max_error_x"): 0.191,  # m, Fig. 13(c)
    ("IAIBC", "ellipse_d6", "max_error_x"): 0.237,
    ("AIBC", "ellipse_d6", "max_error_x"): 0.245,
    ("IAIBSMC", "spiral", "steady_error_z"): 0.003,  # m, "about 3 mm", Figs. 12(c) and 14(c)
    ("IAIBSMC", "spiral_d6", "steady_error_z"): 0.003,
}
TABLE4_METRICS = {
    "hover_d1": ("rise_time", "settling_time", "overshoot"),
    "ellipse_d6": ("max_error_x",),  # y and z start 1 m off the ellipse: their max is the initial error
    "ellipse": ("max_error_x",),
    "spiral": ("steady_error_x", "steady_error_y", "steady_error_z"),
    "spiral_d6": ("steady_error_x", "steady_error_y", "steady_error_z"),
}


class Row(NamedTuple):
    controller: str
    scenario: str
    metric: str
    ours: float
    paper: float  # nan where the paper gives no value

    @property
    def ratio(self) -> float:
        return self.ours / self.paper if self.paper and not math.isnan(self.paper) else math.nan


class Run(NamedTuple):
    """One batch of the reproduction: metrics (G, C, S) and the seed-0 trajectory per (controller, scenario)."""

    controllers: tuple
    scenarios: tuple
    metrics: dict  # name -> np.ndarray (G, C, S)
    trajectories: dict  # (controller, scenario) -> TrajectorySample of NumPy arrays


def run_scenarios(controllers: dict, scenarios, horizon: float, seeds: int, save_every: int, dt: float = 1e-3, windows=None) -> Run:
    """Run every controller (name -> Gains) on every named scenario for ``seeds`` noise seeds."""
    specs = [load_scenario(name) for name in scenarios]
    n_steps = round(horizon / dt)
    clip = lambda w: (min(w[0], horizon - dt), min(w[1], horizon))
    defaults = default_windows(horizon, specs[0].metrics)  # the one place defaults live (quadjax.config.library)
    windows = windows or {}
    timing = make_timing(
        dt,
        mse=clip(windows.get("mse", defaults["mse_window"])),
        max_error=clip(windows.get("max_error", defaults["max_error_window"])),
        step=clip(windows.get("step", defaults["step_window"])),
        steady_state=clip(windows.get("steady_state", defaults["steady_state_window"])),
        horizon=horizon,
    )
    options = SimulationOptions(n_steps=n_steps, save_every=save_every)
    gains = stack(list(controllers.values()))
    metrics, traj = simulate_batch(
        gains, stack([s.scenario for s in specs]), jnp.arange(seeds), PAPER_VEHICLE, PAPER_VEHICLE, timing, options
    )
    metrics = {k: np.asarray(v) for k, v in metrics.items()}
    trajectories = {}
    if traj is not None:
        traj = jax.tree_util.tree_map(np.asarray, traj)
        for i, c in enumerate(controllers):
            for j, s in enumerate(scenarios):
                trajectories[(c, s)] = TrajectorySample(*(x[i, j, 0] for x in traj))
    return Run(tuple(controllers), tuple(scenarios), metrics, trajectories)


def _seed_mean(run: Run, metric: str, i: int, j: int) -> float:
    values = run.metrics[metric][i, j]
    ok = ~run.metrics["diverged"][i, j]
    return float(values[ok].mean()) if ok.any() else math.nan


def table3_rows(hover: Run) -> list[Row]:
    rows = []
    for i, c in enumerate(hover.controllers):
        for j, s in enumerate(hover.scenarios):
            if s not in TABLE3_GROUPS:
                continue
            paper = TABLE3[c][TABLE3_GROUPS.index(s)] if c in TABLE3 else math.nan
            rows.append(Row(c, s, "mse_x", _seed_mean(hover, "mse_x", i, j), paper))
    return rows


def table4_rows(runs: list[Run]) -> list[Row]:
    rows = []
    for run in runs:
        for i, c in enumerate(run.controllers):
            for j, s in enumerate(run.scenarios):
                for metric in TABLE4_METRICS.get(s, ()):
                    rows.append(Row(c, s, metric, _seed_mean(run, metric, i, j), TABLE4.get((c, s, metric), math.nan)))
    return rows


def divergence_rows(runs: list[Run]) -> list[Row]:
    """Fraction of diverged seeds per controller and scenario (only rows where some diverged)."""
    rows = []
    for run in runs:
        for i, c in enumerate(run.controllers):
            for j, s in enumerate(run.scenarios):
                rate = float(run.metrics["diverged"][i, j].mean())
                if rate > 0:
                    rows.append(Row(c, s, "diverged_fraction", rate, math.nan))
    return rows


def write_rows(path: Path, rows: list[Row]) -> None:
    """A tidy CSV, one row per controller x scenario x metric; written atomically."""
    cells = [[r.controller, r.scenario, r.metric, f"{r.ours:.6g}", "" if math.isnan(r.paper) else f"{r.paper:.6g}"] for r in rows]
    write_csv(path, ["controller", "scenario", "metric", "ours", "paper"], cells)


def format_rows(rows: list[Row], title: str) -> str:
    lines = [title, f"{'controller':<10} {'scenario':<11} {'metric':<15} {'ours':>11} {'paper':>11} {'ours/paper':>10}"]
    for r in rows:
        paper = "" if math.isnan(r.paper) else f"{r.paper:.4g}"
        ratio = "" if math.isnan(r.ratio) else f"{r.ratio:.2f}"
        lines.append(f"{r.controller:<10} {r.scenario:<11} {r.metric:<15} {r.ours:>11.4g} {paper:>11} {ratio:>10}")
    return "\n".join(lines)


def _number(value: float) -> str:
    if math.isnan(value):
        return ""
    return f"{value:.3e}" if value != 0 and abs(value) < 1e-2 else f"{value:.3g}"


def markdown_tables(table3: list[Row], table4: list[Row]) -> str:
    """Both tables as markdown: ours, the paper's, and the ratio."""
    controllers = list(dict.fromkeys(r.controller for r in table3))
    lines = ["### Table III: MSE of x over (20, 30) s, m^2 (ours / paper, ratio)", "",
             "| group | " + " | ".join(controllers) + " |", "|---|" + "---|" * len(controllers)]
    for group in TABLE3_GROUPS:
        cells = []
        for c in controllers:
            r = next((r for r in table3 if r.controller == c and r.scenario == group), None)
            if r is None:
                cells.append("")
            elif math.isnan(r.paper):
                cells.append(_number(r.ours))
            else:
                cells.append(f"{_number(r.ours)} / {_number(r.paper)} ({r.ratio:.2f})")
        lines.append(f"| {group[-2:]} | " + " | ".join(cells) + " |")
    lines += ["", "### Table IV and tracking metrics", "", "| controller | scenario | metric | ours | paper | ours/paper |", "|---|---|---|---:|---:|---:|"]
    for r in table4:
        ratio = "" if math.isnan(r.ratio) else f"{r.ratio:.2f}"
        lines.append(f"| {r.controller} | {r.scenario} | {r.metric} | {_number(r.ours)} | {_number(r.paper)} | {ratio} |")
    return "\n".join(lines) + "\n"


def controller_gains(column: str, extra: dict | None = None) -> dict:
    """The four Table II presets for ``column`` (hover or tracking), plus any extra gains files."""
    out = {c: load_preset(c, column) for c in CONTROLLERS}
    for name, path in (extra or {}).items():
        out[name] = load_gains_file(path)
    return out


def reproduce(
    out_dir,
    *,
    seeds: int = 8,
    hover_horizon: float = 40.0,
    tracking_horizon: float = 60.0,
    save_every: int = 20,
    extra_gains: dict | None = None,
    figures: bool = True,
    log=print,
) -> dict:
    """Run all of the paper's experiments; write table3.csv, table4.csv and figures to ``out_dir``.

    seeds: noise seeds per cell; each cell reports the mean over non-diverged seeds (only d5
    and d6 depend on the seed). Shorter horizons (for tests) clip the metric windows.
    extra_gains: {label: gains file} run beside the presets (for both hover and tracking).
    Returns {"table3": rows, "table4": rows, "figures": [paths], "seconds": wall time}.
    """
    out = check_output_folder(out_dir)
    start = time.perf_counter()
    log(f"hover: {len(CONTROLLERS) + len(extra_gains or {})} controllers x {len(HOVER_GROUPS)} groups x {seeds} seeds, {hover_horizon:g} s")
    hover = run_scenarios(controller_gains("hover", extra_gains), HOVER_GROUPS, hover_horizon, seeds, save_every)
    log(f"  done in {time.perf_counter() - start:.1f} s")
    log(f"tracking: {len(TRACKING)} scenarios x {seeds} seeds, {tracking_horizon:g} s")
    tracking = run_scenarios(controller_gains("tracking", extra_gains), TRACKING, tracking_horizon, seeds, save_every)
    log(f"  done in {time.perf_counter() - start:.1f} s")
    table3 = table3_rows(hover)
    table4 = table4_rows([hover, tracking]) + divergence_rows([hover, tracking])
    try:
        write_rows(out / "table3.csv", table3)
        write_rows(out / "table4.csv", table4)
        atomic_write_text(out / "tables.md", markdown_tables(table3, table4))
        log(format_rows(table3, "Table III: MSE of x over (20, 30) s [m^2]"))
        log(format_rows(table4, "Table IV and tracking metrics"))
        paths = make_figures(out, hover, tracking, table3) if figures else []
    except FilesystemError as exc:
        raise exc.with_hint("free space, then run the same command again") from None
    seconds = time.perf_counter() - start
    log(f"wrote {out / 'table3.csv'}, {out / 'table4.csv'}, {out / 'tables.md'} and {len(paths)} figures in {seconds:.1f} s")
    return {"table3": table3, "table4": table4, "figures": paths, "seconds": seconds}


def make_figures(out: Path, hover: Run, tracking: Run, table3: list[Row]) -> list[Path]:
    from quadjax import plots

    paths = []
    titles = {
        "hover_d1": "Fig. 3: hover, no extra disturbance (d1)",
        "hover_d2": "Fig. 4: hover, instantaneous disturbance (d2)",
        "hover_d3": "Fig. 5: hover, constant disturbance at 20 s (d3)",
        "hover_d4": "Fig. 6: hover, sine disturbance (d4)",
        "hover_d5": "Fig. 7: hover, white noise (d5)",
        "hover_d6": "Fig. 8: hover, comprehensive disturbance (d6)",
    }
    for n, s in enumerate(HOVER_GROUPS):
        trajs = {c: hover.trajectories[(c, s)] for c in hover.controllers}
        paths.append(plots.hover_response(trajs, out / f"fig{n + 3:02d}_{s}.png", titles[s]))
    reference_controller = "IAIBSMC" if "IAIBSMC" in hover.controllers else hover.controllers[-1]
    paths.append(plots.disturbance_curve(hover.trajectories[(reference_controller, "hover_d6")], out / "fig09_disturbance_d6.png"))
    paths.append(plots.adaptive_estimate(hover.trajectories[(reference_controller, "hover_d1")], out / "fig10_adaptive_estimate.png"))
    tracking_titles = {
        "ellipse": (11, "Fig. 11: ellipse tracking (47), base disturbance"),
        "spiral": (12, "Fig. 12: spiral tracking (48), base disturbance"),
        "ellipse_d6": (13, "Fig. 13: ellipse tracking with d6 on D_x"),
        "spiral_d6": (14, "Fig. 14: spiral tracking with d6 on D_x"),
    }
    for s in tracking.scenarios:
        number, title = tracking_titles[s]
        trajs = {c: tracking.trajectories[(c, s)] for c in tracking.controllers}
        paths.append(plots.tracking_figure(trajs, out / f"fig{number}_{s}.png", title))
    ours = {c: {} for c in hover.controllers}
    paper = {c: {} for c in TABLE3}
    for r in table3:
        ours[r.controller][r.scenario] = r.ours
        if not math.isnan(r.paper):
            paper[r.controller][r.scenario] = r.paper
    paths.append(plots.bar_table(ours, out / "table3_mse.png", "Table III: MSE of x over (20, 30) s", paper_values=paper))
    return [Path(p) for p in paths]


def main(args) -> int:
    """``quadjax reproduce``: check the arguments and the output folder, then run everything."""
    extra = {}
    for path in args.gains or ():
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"--gains: file {path!r} does not exist")
        extra[p.stem] = p
    if args.seeds < 1:
        raise ConfigError(f"--seeds must be >= 1, got {args.seeds}")
    reproduce(args.out, seeds=args.seeds, extra_gains=extra, figures=not args.no_figures)
    return 0
