"""A study's tables (CSV), plots (PNG) and Markdown summary."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from quadjax.io import atomic_write_text, write_csv
from quadjax.montecarlo.sampling import Trials, draw_trials
from quadjax.montecarlo.spec import INTENSITIES, METRICS, Study
from quadjax.montecarlo.analysis import STATISTICS, Analysis, analyse, envelope


# --- tables and plots --------------------------------------------------------------------------


def _format(v) -> str:
    if isinstance(v, (bool, np.bool_)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return "" if math.isnan(v) else f"{v:.7g}"
    return str(v)


def _write_csv(path: Path, header, rows) -> Path:
    return write_csv(path, header, ([_format(v) for v in row] for row in rows), lineterminator="\n")


def _level_header(study: Study) -> list:
    return [study.intensity] if study.kind == "intensity" else []


def trial_rows(analysis: Analysis, trials: Trials):
    study = analysis.study
    C, L, T = study.shape
    names = list(trials.columns)
    header = ["controller", *_level_header(study), "trial", "seed", *names, *METRICS, "diverged", "divergence_time", "failed"]
    rows = []
    div_time = analysis.metrics.get("divergence_time")
    for c, name in enumerate(study.controllers):
        for lvl, level in enumerate(study.levels):
            cols = [trials.columns[n][lvl] for n in names]
            mets = [analysis.metrics[m][c, lvl] for m in METRICS]
            for t in range(T):
                rows.append([name, *([level] if study.kind == "intensity" else []), t, int(trials.seeds[t]),
                             *(float(x[t]) for x in cols), *(float(x[t]) for x in mets),
                             int(analysis.diverged[c, lvl, t]), float(div_time[c, lvl, t]) if div_time is not None else math.nan,
                             int(analysis.failed[c, lvl, t])])
    return header, rows


def write_results(study: Study, results: dict, out: Path, trials: Trials | None = None) -> tuple[dict, Analysis]:
    """Write every table and plot; returns ({name: path}, analysis)."""
    from quadjax import plots

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    trials = trials or draw_trials(study)
    results = dict(results)
    analysis = analyse(study, results)
    analysis.metrics["divergence_time"] = np.asarray(results["divergence_time"])[np.argsort(results["index"])].reshape(study.shape).astype(float)
    written = {}
    header, rows = trial_rows(analysis, trials)
    written["trials"] = _write_csv(out / "trials.csv", header, rows)
    level = _level_header(study)
    strip = (lambda r: r) if study.kind == "intensity" else (lambda r: (r[0], *r[2:]))
    written["summary"] = _write_csv(out / "summary.csv", ["controller", *level, "metric", "n_valid", *STATISTICS],
                                    [strip(r) for r in analysis.summary])
    written["failure"] = _write_csv(out / "failure.csv", ["controller", *level, "trials", "diverged", "failed", "failure_rate", "ci_low", "ci_high"],
                                    [strip(r) for r in analysis.failure])
    if study.kind == "intensity":
        written["failure_intensity"] = _write_csv(
            out / "failure_intensity.csv", ["controller", f"{study.intensity}_50", "ci_low", "ci_high", "grid_below", "grid_above", "note"],
            analysis.half)
    bands = envelope(analysis)
    if bands is not None:
        time, per = bands
        rows = [(name, float(t), float(b[0][i]), float(b[1][i]), float(b[2][i]), b[3]) for name, b in per.items() for i, t in enumerate(time)]
        written["envelope"] = _write_csv(out / "envelope.csv", ["controller", "time", "p5", "median", "p95", "n_valid"], rows)
        written["plot_envelope"] = plots.percentile_envelope(
            time, per, out / "envelope.png", f"tracking error |p - p_d|, p5-p95 and median over trials ({study.scenario})")
    for lvl, value in enumerate(study.levels if study.kind == "distribution" else ()):
        for m in study.ecdf_metrics:
            values = {name: analysis.metrics[m][c, lvl][~analysis.diverged[c, lvl]] for c, name in enumerate(study.controllers)}
            lost = {name: int(analysis.diverged[c, lvl].sum()) for c, name in enumerate(study.controllers)}
            written[f"plot_ecdf_{m}"] = plots.ecdf(values, out / f"ecdf_{m}.png", m, f"{m}: {study.trials} trials of {study.scenario}", diverged=lost)
    if study.kind == "intensity":
        rows = {name: tuple(np.array([r[k] for r in analysis.failure if r[0] == name]) for k in (5, 6, 7)) for name in study.controllers}
        half = {r[0]: r[1] for r in analysis.half}  # name -> intensity_50
        written["plot_failure"] = plots.failure_curves(
            np.asarray(study.levels), rows, out / "failure_rate.png", INTENSITIES[study.intensity],
            f"failure rate ({study.failure.describe()}), {study.trials} trials per value, 95 % Wilson intervals", half=half)
    written["summary_md"] = out / "summary.md"
    atomic_write_text(out / "summary.md", format_summary(analysis))
    return written, analysis


def format_summary(analysis: Analysis, metrics=None) -> str:
    """Markdown: failure rates with their intervals, headline metric statistics, failure intensities."""
    study = analysis.study
    metrics = metrics or study.ecdf_metrics
    lines = [f"# Monte Carlo study: {study.kind}, {study.scenario}, {study.trials} trials per controller"
             + (f" and {study.intensity} value" if study.kind == "intensity" else ""), "",
             f"Failure: {study.failure.describe()}. Statistics over non-diverged trials.", ""]
    if study.kind == "distribution":
        lines += ["| controller | failure rate [95 % CI] | " + " | ".join(f"{m} median / p95 / p99 / worst / CVaR95" for m in metrics) + " |",
                  "|---|---|" + "---|" * len(metrics)]
        for name, _, T, div, k, rate, low, high in analysis.failure:
            cells = []
            for m in metrics:
                row = next(r for r in analysis.summary if r[0] == name and r[2] == m)
                s = dict(zip(STATISTICS, row[4:]))
                cells.append(" / ".join(f"{s[x]:.3g}" for x in ("median", "p95", "p99", "worst", "cvar95")))
            lines.append(f"| {name} | {rate:.3f} [{low:.3f}, {high:.3f}] ({k}/{T}, {div} diverged) | " + " | ".join(cells) + " |")
    else:
        header = " | ".join(f"{v:g}" for v in study.levels)
        lines += [f"Failure rate against {INTENSITIES[study.intensity]}:", "", f"| controller | {header} |", "|---|" + "---|" * len(study.levels)]
        for name in study.controllers:
            rows = [r for r in analysis.failure if r[0] == name]
            lines.append(f"| {name} | " + " | ".join(f"{r[5]:.2f}" for r in rows) + " |")
        lines += ["", f"Intensity at which half the trials fail ({INTENSITIES[study.intensity]}), interpolated between the grid "
                  "values around the crossing; the Wilson bracket (where the interval's bounds reach 1/2) covers sampling "
                  "error only:", "", "| controller | 50 % | between grid values | Wilson bracket |", "|---|---|---|---|"]
        for name, value, low, high, below, above, note in analysis.half:
            v = f"{value:.4g}" if not math.isnan(value) else note
            grid = f"{below:g} and {above:g}" if not (math.isnan(below) or math.isnan(above)) else "-"
            bracket = f"[{low:.4g}, {high:.4g}]" if not (math.isnan(low) or math.isnan(high)) else "-"
            lines.append(f"| {name} | {v} | {grid} | {bracket} |")
    return "\n".join(lines) + "\n"
