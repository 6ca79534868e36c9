"""Figures (the paper's Figs. 3-14 and Table III, sweeps, Monte Carlo studies) written to PNG files.

Every function takes plain NumPy data (jax arrays are converted with ``np.asarray``), draws on
its own ``matplotlib.figure.Figure`` with an Agg canvas and writes a PNG to ``path`` atomically
(``save_figure``); importing this package never selects a backend or touches pyplot's global state.

    hover_response      x(t) of each controller against x_d, with a zoom on the disturbed window (Figs. 3-8)
    disturbance_curve   the true D_x(t) acting on the vehicle, e.g. d6 of eq. (45) (Fig. 9)
    adaptive_estimate   the adaptive estimates D_hat(t) of eq. (29) against the true D (Fig. 10)
    tracking_figure     3-D path, x/y/z tracking and tracking errors (Figs. 11-14)
    bar_table           grouped bars of a controller x column table, e.g. Table III's MSE
    sweep_heatmap       a sweep metric over two varied gains (grid heatmap or scatter)
    sweep_slice         a sweep metric against one varied gain, median and 5-95 % band
    ecdf                empirical CDFs of a Monte Carlo metric per controller
    percentile_envelope p5 / median / p95 of a signal over Monte Carlo trials
    failure_curves      failure rate against a fault intensity, with Wilson intervals

The modules: ``_base`` (colours, figure, save), ``_paper``, ``_sweep``, ``_study``.

A trajectory is a ``quadjax.simulate.TrajectorySample`` with a leading time axis only (index a
batch first, e.g. ``tree_map(lambda x: x[g, c, s], trajectory)``). A dict of trajectories maps
controller names to trajectories; the paper's colours are used for its four controllers
(reference black, AIBC green, IAIBC magenta, IAIIBC blue, IAIBSMC red), other names get others.
"""

from quadjax.plots._base import (
    AXIS_NAMES, COLORS, DPI, HOVER_ZOOM, REFERENCE_COLOR, as_numpy, controller_color, save_figure,
)
from quadjax.plots._paper import adaptive_estimate, bar_table, disturbance_curve, hover_response, tracking_figure
from quadjax.plots._study import ecdf, failure_curves, percentile_envelope
from quadjax.plots._sweep import sweep_heatmap, sweep_slice

__all__ = [
    "AXIS_NAMES", "COLORS", "DPI", "HOVER_ZOOM", "REFERENCE_COLOR", "adaptive_estimate", "as_numpy", "bar_table",
    "controller_color", "disturbance_curve", "ecdf", "failure_curves", "hover_response", "percentile_envelope",
    "save_figure", "sweep_heatmap", "sweep_slice", "tracking_figure",
]
