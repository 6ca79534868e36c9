"""Statistics of a study's results: failure rates with Wilson intervals, tail statistics, the
half-failure intensity, the tracking-error envelope."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from quadjax.montecarlo.spec import METRICS, Study


STATISTICS = ("mean", "median", "p95", "p99", "worst", "cvar95")
Z95 = 1.959963984540054


# --- statistics --------------------------------------------------------------------------------


def wilson_interval(failures, n, z: float = Z95):
    """The Wilson score interval of a binomial proportion (95 % by default): (low, high)."""
    failures, n = np.asarray(failures, float), np.asarray(n, float)
    with np.errstate(invalid="ignore", divide="ignore"):
        p = failures / n
        denom = 1.0 + z * z / n
        centre = (p + z * z / (2 * n)) / denom
        half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # At k = 0 (k = n) the bound is exactly 0 (1); written out, it keeps a rounding residue.
    low = np.where(failures == 0, 0.0, np.clip(centre - half, 0.0, 1.0))
    high = np.where(failures == n, 1.0, np.clip(centre + half, 0.0, 1.0))
    return low, high


def tail_statistics(values) -> dict:
    """mean, median, p95, p99, worst and CVaR_95 (the mean of the worst ceil(5 %) values) of
    ``values`` (larger is worse); NaN for an empty set."""
    v = np.sort(np.asarray(values, float))
    if v.size == 0:
        return {s: math.nan for s in STATISTICS}
    tail = v[v.size - max(math.ceil(0.05 * v.size), 1):]
    return {
        "mean": float(v.mean()), "median": float(np.median(v)), "p95": float(np.percentile(v, 95)),
        "p99": float(np.percentile(v, 99)), "worst": float(v[-1]), "cvar95": float(tail.mean()),
    }


def half_failure_intensity(levels, rates):
    """The intensity at which the failure rate first reaches 1/2, by linear interpolation between
    grid values: (value, note); value is NaN with note '>' (never reached) or '<=' (already at
    the lowest value)."""
    levels, rates = np.asarray(levels, float), np.asarray(rates, float)
    hit = np.nonzero(rates >= 0.5)[0]
    if hit.size == 0:
        return math.nan, f"> {levels[-1]:g}"
    j = int(hit[0])
    if j == 0:
        return (float(levels[0]), "") if rates[0] == 0.5 else (math.nan, f"<= {levels[0]:g}")
    x0, x1, r0, r1 = levels[j - 1], levels[j], rates[j - 1], rates[j]
    return float(x0 + (0.5 - r0) / (r1 - r0) * (x1 - x0)), ""


@dataclasses.dataclass
class Analysis:
    """Everything derived from the results (arrays indexed [controller, level, trial])."""

    study: Study
    metrics: dict  # name -> (C, L, T)
    diverged: np.ndarray
    failed: np.ndarray
    error: np.ndarray | None  # (C, L, T, P) or None
    summary: list  # rows (controller, level, metric, n_valid, *STATISTICS)
    failure: list  # rows (controller, level, trials, diverged, failed, rate, low, high)
    half: list  # rows (controller, intensity_50, ci_low, ci_high, grid_below, grid_above, note)


def analyse(study: Study, results: dict) -> Analysis:
    C, L, T = study.shape
    order = np.argsort(results["index"])
    if len(order) != study.n_rollouts or not np.array_equal(np.asarray(results["index"])[order], np.arange(study.n_rollouts)):
        raise ValueError("results do not hold every rollout of the study exactly once")
    grid = lambda x: np.asarray(x)[order].reshape(C, L, T, *np.shape(x)[1:])
    metrics = {m: grid(results[m]).astype(float) for m in METRICS}
    diverged = grid(results["diverged"]).astype(bool)
    flat = {m: v.reshape(-1) for m, v in metrics.items()} | {"diverged": diverged.reshape(-1)}
    failed = study.failure.failed(flat).reshape(C, L, T)
    error = grid(results["error"]) if "error" in results else None
    summary, failure, half = [], [], []
    for c, name in enumerate(study.controllers):
        for lvl, level in enumerate(study.levels):
            ok = ~diverged[c, lvl]
            for m in METRICS:
                stats = tail_statistics(metrics[m][c, lvl][ok])
                summary.append((name, level, m, int(ok.sum()), *(stats[s] for s in STATISTICS)))
            k = int(failed[c, lvl].sum())
            low, high = wilson_interval(k, T)
            failure.append((name, level, T, int(diverged[c, lvl].sum()), k, k / T, float(low), float(high)))
        if study.kind == "intensity":
            rows = [r for r in failure if r[0] == name]
            rate = np.array([r[5] for r in rows])
            value, note = half_failure_intensity(study.levels, rate)
            # The intensities where the upper and the lower Wilson bounds reach 1/2 bracket it.
            low, _ = half_failure_intensity(study.levels, np.array([r[7] for r in rows]))
            high, _ = half_failure_intensity(study.levels, np.array([r[6] for r in rows]))
            # The grid values around the crossing: the interpolation cannot place it more finely.
            hit = np.nonzero(rate >= 0.5)[0]
            above = float(study.levels[hit[0]]) if hit.size else math.nan
            below = float(study.levels[hit[0] - 1]) if hit.size and hit[0] > 0 else math.nan
            half.append((name, value, low, high, below, above, note or ""))
    return Analysis(study, metrics, diverged, failed, error, summary, failure, half)


def envelope(analysis: Analysis, level: int = 0):
    """(time (P,), {controller: (p5, median, p95, n)}) of |p - p_d| over non-diverged trials."""
    study = analysis.study
    if analysis.error is None:
        return None
    time = np.arange(analysis.error.shape[-1]) * study.save_every * study.dt
    bands = {}
    for c, name in enumerate(study.controllers):
        ok = ~analysis.diverged[c, level]
        e = analysis.error[c, level][ok]
        if e.shape[0] == 0:
            bands[name] = (np.full(time.shape, np.nan),) * 3 + (0,)
        else:
            p5, p50, p95 = np.percentile(e, [5, 50, 95], axis=0)
            bands[name] = (p5, p50, p95, int(ok.sum()))
    return time, bands
