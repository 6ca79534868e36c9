"""A sweep's results as files: ``rollouts.csv``, ``aggregate.csv``, ``best.csv``, best gains files and plots."""

from __future__ import annotations

import contextlib
import warnings
from pathlib import Path

import numpy as np

from quadjax.config import write_gains_file
from quadjax.io import write_csv
from quadjax.montecarlo.analysis import wilson_interval
from quadjax.sweep.points import GAIN_COLUMNS, gain_rows, preset_table, unflatten_gains
from quadjax.sweep.spec import STATISTICS, Sweep
from quadjax.tree import index


def rollout_labels(sweep: Sweep, indices: np.ndarray):
    """(controller, scenario, point, seed) indices of global rollout indices (seed fastest)."""
    shape = (len(sweep.controllers), len(sweep.scenarios), sweep.n_points, len(sweep.seeds))
    return np.unravel_index(indices, shape)


def _write_csv(path: Path, header, columns) -> None:
    cell = lambda v: f"{v:.7g}" if isinstance(v, (float, np.floating)) else v
    write_csv(path, header, ([cell(v) for v in row] for row in zip(*columns)))


def rollout_table(sweep: Sweep, results: dict) -> tuple[list, list]:
    index = results["index"]
    c, s, p, k = rollout_labels(sweep, index)
    gains = gain_rows(sweep, preset_table(sweep), c, p)
    header = ["controller", "scenario", "point", *GAIN_COLUMNS, "seed", *sweep.keep, "diverged", "divergence_time"]
    columns = [np.asarray(sweep.controllers)[c], np.asarray(sweep.scenarios)[s], p, *gains.T, np.asarray(sweep.seeds)[k]]
    columns += [results[m].astype(float) for m in sweep.keep]
    columns += [results["diverged"].astype(int), results["divergence_time"].astype(float)]
    return header, columns


def aggregate(sweep: Sweep, results: dict) -> dict:
    """Statistics over seeds per (controller, scenario, point): arrays of shape (C, Sc, P)."""
    shape = (len(sweep.controllers), len(sweep.scenarios), sweep.n_points, len(sweep.seeds))
    order = np.argsort(results["index"])
    diverged = results["diverged"][order].reshape(shape)
    out = {"divergence_rate": diverged.mean(axis=-1)}
    # 95 % Wilson interval of the divergence rate over the seeds: with few seeds, 0 of 8 diverged
    # still allows a rate up to 32 %.
    out["divergence_low"], out["divergence_high"] = wilson_interval(diverged.sum(axis=-1), diverged.shape[-1])
    for m in sweep.keep:
        values = np.where(diverged, np.nan, results[m][order].reshape(shape).astype(float))
        with np.errstate(all="ignore"), _quiet_nan():
            out[f"{m}_mean"] = np.nanmean(values, axis=-1)
            out[f"{m}_median"] = np.nanmedian(values, axis=-1)
            out[f"{m}_p95"] = np.nanpercentile(values, 95, axis=-1)
            out[f"{m}_worst"] = np.nanmax(values, axis=-1)
            out[f"{m}_p5"] = np.nanpercentile(values, 5, axis=-1)
    return out


@contextlib.contextmanager
def _quiet_nan():
    """No RuntimeWarning for the statistics of a point whose every seed diverged (they are NaN)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        yield


def safe_points(divergence_rate: np.ndarray) -> np.ndarray:
    """(C, P) booleans: the points that diverged for no seed in any scenario (rates of shape (C, Sc, P))."""
    return divergence_rate.max(axis=1) == 0


def best_scores(score: np.ndarray, divergence_rate: np.ndarray) -> np.ndarray:
    """The scores (C, P) that a best point is chosen by: NaN for the points that may not be chosen.

    Per controller, the points that never diverged; where every point diverged for some seed,
    every point with a score (its statistic over the non-diverged seeds). A NaN score (every
    seed of every scenario diverged) is never chosen.
    """
    safe = safe_points(divergence_rate)
    allowed = np.where(safe.any(axis=1, keepdims=True), safe, True)
    return np.where(allowed, score, np.nan)


def write_results(sweep: Sweep, results: dict, out: Path, notes: list | None = None) -> dict:
    """Write every table, plot and gains file; return {name: path}.

    notes: if given, a list that receives a line per controller whose best point had to be
    chosen among diverged points, or could not be chosen at all.
    """
    from quadjax import plots

    notes = [] if notes is None else notes
    written = {}
    header, columns = rollout_table(sweep, results)
    _write_csv(out / "rollouts.csv", header, columns)
    written["rollouts"] = out / "rollouts.csv"
    stats = aggregate(sweep, results)
    C, Sc, P = len(sweep.controllers), len(sweep.scenarios), sweep.n_points
    cc, ss, pp = (a.reshape(-1) for a in np.meshgrid(np.arange(C), np.arange(Sc), np.arange(P), indexing="ij"))
    stat_names = ["divergence_rate", "divergence_low", "divergence_high"] + [f"{m}_{s}" for m in sweep.keep for s in STATISTICS]
    header = ["controller", "scenario", "point", *(v.label for v in sweep.varied), "n_seeds", *stat_names]
    columns = [np.asarray(sweep.controllers)[cc], np.asarray(sweep.scenarios)[ss], pp, *sweep.points[pp].T,
               np.full(len(pp), len(sweep.seeds))] + [stats[n].reshape(-1) for n in stat_names]
    _write_csv(out / "aggregate.csv", header, columns)
    written["aggregate"] = out / "aggregate.csv"

    # Best points per controller: the objective statistic averaged over scenarios, among points
    # that never diverged; if every point diverged for some seed, among the points with a score
    # (said in a note); a point that diverged for every seed (score NaN) is never ranked.
    metric, statistic = sweep.objective
    with _quiet_nan():  # a point that diverged in every scenario scores NaN, without a warning
        score = np.nanmean(stats[f"{metric}_{statistic}"], axis=1)  # (C, P)
    rank_score = best_scores(score, stats["divergence_rate"])
    rows = []
    for c, name in enumerate(sweep.controllers):
        rankable = np.flatnonzero(np.isfinite(rank_score[c]))
        if not rankable.size:
            notes.append(f"{name}: every gain point diverged for every seed; no best point (no rows in best.csv, no best_gains_{name}.toml)")
            continue
        if not safe_points(stats["divergence_rate"])[c].any():
            notes.append(f"{name}: every gain point diverged for some seed; best.csv ranks them by their non-diverged seeds "
                         "(see its divergence_rate column)")
        ranking = rankable[np.argsort(rank_score[c, rankable], kind="stable")][: min(10, P)]
        for rank, p in enumerate(ranking):
            rows.append((name, rank + 1, int(p), *sweep.points[p], float(score[c, p]), float(stats["divergence_rate"][c, :, p].max())))
        best = ranking[0]
        gains = index(unflatten_gains(gain_rows(sweep, preset_table(sweep), [c], [best])), 0)
        path = out / f"best_gains_{name}.toml"
        write_gains_file(path, gains, f"best {name} point of a quadjax sweep: {metric} ({statistic} over seeds, mean over scenarios) = {score[c, best]:.6g}")
        written[f"best_gains_{name}"] = path
    best_header = ["controller", "rank", "point", *(v.label for v in sweep.varied), f"{metric}_{statistic}", "divergence_rate"]
    _write_csv(out / "best.csv", best_header, list(zip(*rows)))
    written["best"] = out / "best.csv"

    labels = [v.label for v in sweep.varied]
    for c, name in enumerate(sweep.controllers):
        for s, scen in enumerate(sweep.scenarios):
            key = f"{name}_{scen}"
            if sweep.heatmap:
                i, j = (labels.index(h) for h in sweep.heatmap)
                written[f"heatmap_{key}"] = plots.sweep_heatmap(
                    sweep.points[:, i], sweep.points[:, j], stats[f"{metric}_{statistic}"][c, s],
                    out / f"heatmap_{key}.png", labels[i], labels[j], f"{metric} ({statistic} over {len(sweep.seeds)} seeds): {name}, {scen}",
                    grid=sweep.method == "grid",
                )
            for d, label in enumerate(labels):
                written[f"slice_{key}_{d}"] = plots.sweep_slice(
                    sweep.points, d, stats[f"{metric}_median"][c, s], stats[f"{metric}_p5"][c, s], stats[f"{metric}_p95"][c, s],
                    rank_score[c], out / f"slice_{key}_{_safe(label)}.png", label, metric, f"{name}, {scen}", grid=sweep.method == "grid",
                )
    return written


def _safe(label: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in label).strip("_")
