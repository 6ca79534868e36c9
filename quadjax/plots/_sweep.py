"""Sweep figures: a metric over two varied gains (heatmap or scatter), and against one gain (slice)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from quadjax.plots._base import DPI, _log_friendly, _new_figure, _save


def sweep_heatmap(x, y, values, path, xlabel: str, ylabel: str, title: str = "", *, grid: bool = True, dpi: int = DPI) -> Path:
    """A metric over two varied gains: a heatmap on a grid (the best value over any other varied
    gains at each cell), or a coloured scatter of sampled points. NaN cells (every seed diverged) are grey."""
    from matplotlib.colors import LogNorm, Normalize

    x, y, values = (np.asarray(a, dtype=float) for a in (x, y, values))
    norm = LogNorm() if _log_friendly(values) else Normalize()
    figure = _new_figure(6.4, 5.0)
    ax = figure.subplots()
    ax.set_facecolor("0.85")
    if grid:
        xs, ys = np.unique(x), np.unique(y)
        cells = np.full((len(ys), len(xs)), np.nan)
        for xi, yi, v in zip(np.searchsorted(xs, x), np.searchsorted(ys, y), values):
            if np.isfinite(v) and not (np.isfinite(cells[yi, xi]) and cells[yi, xi] <= v):
                cells[yi, xi] = v
        image = ax.imshow(np.ma.masked_invalid(cells), origin="lower", aspect="auto", norm=norm, cmap="viridis")
        ax.set_xticks(range(len(xs)), [f"{v:.3g}" for v in xs], rotation=45)
        ax.set_yticks(range(len(ys)), [f"{v:.3g}" for v in ys])
        for (yi, xi), v in np.ndenumerate(cells):
            if np.isfinite(v) and len(xs) * len(ys) <= 64:
                ax.text(xi, yi, f"{v:.2g}", ha="center", va="center", fontsize=7, color="white")
    else:
        ok = np.isfinite(values)
        ax.scatter(x[~ok], y[~ok], marker="x", color="0.4", label="diverged")
        image = ax.scatter(x[ok], y[ok], c=values[ok], norm=norm, cmap="viridis", s=30)
        if (~ok).any():
            ax.legend(loc="best", fontsize=8)
    figure.colorbar(image, ax=ax)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=9)
    figure.tight_layout()
    return _save(figure, path, dpi)


def sweep_slice(points, dim: int, median, low, high, score, path, label: str, metric: str, title: str = "", *, grid: bool = True, dpi: int = DPI) -> Path:
    """A metric against one varied gain: median over seeds with the 5-95 % band.

    On a grid the other varied gains are held at the best point's values (lowest ``score``);
    for sampled points every point is drawn with its 5-95 % spread.
    """
    points, median, low, high, score = (np.asarray(a, dtype=float) for a in (points, median, low, high, score))
    figure = _new_figure(6.4, 4.2)
    ax = figure.subplots()
    if grid:
        finite = np.where(np.isfinite(score), score, np.inf)
        best = int(np.argmin(finite))
        others = [d for d in range(points.shape[1]) if d != dim]
        on_slice = np.all(points[:, others] == points[best, others], axis=1) if others else np.ones(len(points), bool)
        order = np.argsort(points[on_slice, dim])
        xs = points[on_slice, dim][order]
        ax.fill_between(xs, low[on_slice][order], high[on_slice][order], color="tab:red", alpha=0.25, label="5-95 % over seeds")
        ax.plot(xs, median[on_slice][order], color="tab:red", marker="o", label="median over seeds")
        held = ", ".join(f"#{d}={points[best, d]:.3g}" for d in others)
        ax.set_title(f"{title}" + (f" (others at best: {held})" if held else ""), fontsize=8)
    else:
        xs = points[:, dim]
        ax.errorbar(xs, median, yerr=[np.clip(median - low, 0, None), np.clip(high - median, 0, None)], fmt="o", ms=3,
                    color="tab:red", ecolor="tab:red", alpha=0.6, label="median, 5-95 % over seeds")
        ax.set_title(title, fontsize=9)
    if _log_friendly(np.concatenate([median, low, high])):
        ax.set_yscale("log")
    ax.set_xlabel(label)
    ax.set_ylabel(metric)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    figure.tight_layout()
    return _save(figure, path, dpi)
