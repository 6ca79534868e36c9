"""Monte Carlo figures: empirical CDFs, percentile envelopes of the tracking error, failure-rate curves."""

from __future__ import annotations

import textwrap
from pathlib import Path
from typing import Mapping

import numpy as np

from quadjax.plots._base import DPI, _log_friendly, _new_figure, _save, controller_color


def ecdf(values: Mapping, path, metric: str, title: str = "", *, diverged: Mapping | None = None, dpi: int = DPI) -> Path:
    """Empirical CDFs of one metric, every controller on one axis (a log axis when the values
    span more than a factor 20). ``values`` maps controller names to 1-D arrays (diverged trials
    left out); ``diverged`` (name -> count) is noted in the legend."""
    figure = _new_figure(6.4, 4.4)
    ax = figure.subplots()
    everything = []
    for n, (name, v) in enumerate(values.items()):
        v = np.sort(np.asarray(v, dtype=float)[np.isfinite(np.asarray(v, dtype=float))])
        everything.append(v)
        label = name + (f" ({diverged[name]} diverged)" if diverged and diverged.get(name) else "")
        if v.size:
            ax.step(v, np.arange(1, v.size + 1) / v.size, where="post", color=controller_color(name, n), label=label)
        else:
            ax.plot([], [], color=controller_color(name, n), label=label + " (no valid trial)")
    joined = np.concatenate(everything) if everything else np.zeros(0)
    if _log_friendly(joined):
        ax.set_xscale("log")
    ax.set_ylim(0.0, 1.0)
    ax.set_xlabel(metric)
    ax.set_ylabel("fraction of trials <= value")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    ax.set_title(title, fontsize=9)
    figure.tight_layout()
    return _save(figure, path, dpi)


def percentile_envelope(time, bands: Mapping, path, title: str = "", *, ylabel: str = "|p - p_d| (m)", dpi: int = DPI) -> Path:
    """The p5-p95 band and the median of a signal over trials against time, one colour per
    controller; ``bands`` maps names to (p5, median, p95[, n_valid]) arrays over ``time``."""
    time = np.asarray(time, dtype=float)
    figure = _new_figure(8.0, 4.6)
    ax = figure.subplots()
    positive = True
    for n, (name, band) in enumerate(bands.items()):
        low, median, high = (np.asarray(b, dtype=float) for b in band[:3])
        color = controller_color(name, n)
        count = f" (n = {band[3]})" if len(band) > 3 else ""
        ax.fill_between(time, low, high, color=color, alpha=0.18, linewidth=0)
        ax.plot(time, median, color=color, linewidth=1.2, label=f"{name}{count}: median, p5-p95 band")
        positive &= bool(np.all(low[np.isfinite(low)] > 0))
    if positive:
        ax.set_yscale("log")
    ax.set_xlabel("t (s)")
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3, which="both")
    ax.legend(fontsize=8, loc="best")
    ax.set_title(title, fontsize=9)
    figure.tight_layout()
    return _save(figure, path, dpi)


def failure_curves(levels, curves: Mapping, path, xlabel: str, title: str = "", *, half: Mapping | None = None, dpi: int = DPI) -> Path:
    """Failure rate against an intensity per controller with its confidence band; ``curves`` maps
    names to (rate, low, high) arrays over ``levels``; ``half`` (name -> intensity or NaN) marks
    where each curve reaches 1/2."""
    levels = np.asarray(levels, dtype=float)
    figure = _new_figure(6.8, 4.4)
    ax = figure.subplots()
    for n, (name, (rate, low, high)) in enumerate(curves.items()):
        color = controller_color(name, n)
        ax.fill_between(levels, low, high, color=color, alpha=0.15, linewidth=0)
        ax.plot(levels, rate, color=color, marker="o", ms=3, label=name)
        if half and half.get(name) is not None and np.isfinite(half[name]):
            ax.axvline(half[name], color=color, linestyle=":", linewidth=1)
    ax.axhline(0.5, color="0.4", linestyle="--", linewidth=0.8)
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("failure rate")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    ax.set_title("\n".join(textwrap.wrap(title, 90)), fontsize=8)
    figure.tight_layout()
    return _save(figure, path, dpi)
