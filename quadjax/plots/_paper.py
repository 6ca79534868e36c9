"""The paper's figures: hover responses (Figs. 3-8), disturbance and estimate (9-10), tracking (11-14), Table III bars."""

from __future__ import annotations

import textwrap
from pathlib import Path
from typing import Mapping

import numpy as np
from matplotlib.patches import Patch

from quadjax.plots._base import (
    _AXIS_LABELS, _DISTURBANCE_UNITS, AXIS_NAMES, DPI, HOVER_ZOOM, REFERENCE_COLOR, _as_dict, _in_window, _line_widths, _new_figure,
    _padded_limits, _save, as_numpy, controller_color,
)


def hover_response(
    trajectories: Mapping,
    path,
    title: str = "",
    *,
    axis: int = 0,
    zoom: tuple = HOVER_ZOOM,
    dpi: int = DPI,
) -> Path:
    """Hover response of Figs. 3-8: one position coordinate of each controller against its reference.

    Top panel: the whole run, the zoom window shaded. Bottom panel: the zoom window (default
    18-32 s, around the extra disturbances that start at 20 s and the (20, 30) s MSE window of
    eq. (46)) with its own y-scale, where the controllers differ by millimetres.

    Args:
        trajectories: {controller name: TrajectorySample}, drawn in this order.
        path: PNG file to write.
        title: figure title.
        axis: position coordinate, 0 = x (the paper's), 1 = y, 2 = z.
        zoom: (start, end) s of the bottom panel.
    Returns:
        the path written.
    """
    if axis not in (0, 1, 2):
        raise ValueError(f"axis must be 0, 1 or 2, got {axis!r}")
    trajectories = _as_dict(trajectories)
    name = AXIS_NAMES[axis]
    first = next(iter(trajectories.values()))
    widths = _line_widths(len(trajectories), thinnest=0.9, step=0.6)
    figure = _new_figure(8.0, 6.4)
    full, detail = figure.subplots(2, 1, gridspec_kw={"height_ratios": (1.0, 1.1)})
    for panel in (full, detail):
        panel.plot(first.time, first.reference[:, axis], color=REFERENCE_COLOR, lw=1.4, ls="--", label=f"reference ${name}_d$")
        for index, (controller, t) in enumerate(trajectories.items()):
            panel.plot(t.time, t.position[:, axis], color=controller_color(controller, index), lw=widths[index], label=controller)
        panel.set_xlabel("time (s)")
        panel.set_ylabel(f"${name}$ (m)")
        panel.grid(True, alpha=0.3)
    full.axvspan(*zoom, color="0.85", alpha=0.6, lw=0, zorder=0)
    full.set_xlim(float(first.time.min()) if first.time.size else 0.0, float(first.time.max()) if first.time.size else 1.0)
    full.set_title("whole run (shaded: zoomed window)", fontsize=10)
    full.legend(loc="lower right", fontsize=9, ncol=min(len(trajectories) + 1, 5), framealpha=0.9)
    # The zoom's y-range from what is drawn inside the window, so the start-up transient does not flatten it.
    shown = [t.position[_in_window(t.time, zoom), axis] for t in trajectories.values()]
    shown.append(first.reference[_in_window(first.time, zoom), axis])
    detail.set_xlim(*zoom)
    detail.set_ylim(*_padded_limits(shown, floor=1e-4))
    for edge in (20.0, 30.0):
        if zoom[0] < edge < zoom[1]:
            detail.axvline(edge, color="0.5", lw=0.8, ls=":")
    detail.set_title(f"zoom {zoom[0]:g}-{zoom[1]:g} s (dotted: MSE window 20-30 s)", fontsize=10)
    if title:
        figure.suptitle(title)
    figure.tight_layout()
    return _save(figure, path, dpi)


def disturbance_curve(trajectory, path, title: str = "", *, axis: int = 0, dpi: int = DPI) -> Path:
    """The true disturbance on one axis over time, like Fig. 9 (d6 of eq. (45) on D_x).

    Args:
        trajectory: a TrajectorySample (its ``disturbance`` field is the D actually applied).
        path: PNG file to write.
        title: figure title (default names the axis).
        axis: 0..5 over x, y, z, phi, theta, psi.
    Returns:
        the path written.
    """
    if axis not in range(6):
        raise ValueError(f"axis must be in 0..5, got {axis!r}")
    t = as_numpy(trajectory)
    label = _AXIS_LABELS[axis]
    figure = _new_figure(8.0, 3.6)
    panel = figure.subplots()
    panel.plot(t.time, t.disturbance[:, axis], color="tab:blue", lw=0.7)
    panel.set_xlabel("time (s)")
    panel.set_ylabel(f"$D_{{{label}}}$ ({_DISTURBANCE_UNITS[axis]})")
    panel.set_xlim(float(t.time.min()) if t.time.size else 0.0, float(t.time.max()) if t.time.size else 1.0)
    panel.grid(True, alpha=0.3)
    panel.set_title(title or f"disturbance $D_{{{label}}}$ acting on the vehicle")
    figure.tight_layout()
    return _save(figure, path, dpi)


def adaptive_estimate(
    trajectory,
    path,
    title: str = "",
    *,
    axes=tuple(range(6)),
    show_true: bool = True,
    dpi: int = DPI,
) -> Path:
    """Adaptive estimates D_hat of eq. (29) over time, one panel per axis, like Fig. 10.

    The true D is drawn behind each estimate (thin grey), so the lag of the estimate and the
    part of the disturbance it does not follow (e.g. the white noise of eq. (44)) are visible.
    With K measured (NOTES.md section 2) the x and y estimates also absorb the attitude-loop
    lag, so they need not equal the true D even at rest.

    Args:
        trajectory: a TrajectorySample, usually of IAIBSMC.
        path: PNG file to write.
        title: figure title.
        axes: which of 0..5 (x, y, z, phi, theta, psi) to draw.
        show_true: draw the true D behind the estimate.
    Returns:
        the path written.
    """
    axes = tuple(int(a) for a in axes)
    if not axes or any(a not in range(6) for a in axes):
        raise ValueError(f"axes must be a non-empty subset of 0..5, got {axes!r}")
    t = as_numpy(trajectory)
    columns = 1 if len(axes) == 1 else (2 if len(axes) in (2, 4) else 3)
    rows = -(-len(axes) // columns)
    figure = _new_figure(4.2 * columns if columns > 1 else 8.0, 2.8 * rows + 0.6)
    panels = np.atleast_1d(figure.subplots(rows, columns, squeeze=False, sharex=True)).ravel()
    for panel, a in zip(panels, axes):
        label = _AXIS_LABELS[a]
        if show_true:
            panel.plot(t.time, t.disturbance[:, a], color="0.45", lw=0.5, label=f"true $D_{{{label}}}$")
        panel.plot(t.time, t.disturbance_estimate[:, a], color="red", lw=1.2, label=rf"estimate $\hat D_{{{label}}}$")
        panel.set_ylabel(rf"$\hat D_{{{label}}}$ ({_DISTURBANCE_UNITS[a]})")
        panel.grid(True, alpha=0.3)
        panel.legend(fontsize=8, loc="best", framealpha=0.9)
    for panel in panels[len(axes):]:
        panel.set_visible(False)
    for index, panel in enumerate(panels[: len(axes)]):
        # The lowest visible panel of each column carries the time label.
        if index + columns >= len(axes):
            panel.set_xlabel("time (s)")
            panel.tick_params(labelbottom=True)
    figure.suptitle(title or r"adaptive estimates $\hat D$ (eq. 29)")
    figure.tight_layout()
    return _save(figure, path, dpi)


def tracking_figure(
    trajectories: Mapping,
    path,
    title: str = "",
    *,
    error_zoom: tuple | None = None,
    dpi: int = DPI,
) -> Path:
    """Trajectory tracking like Figs. 11-14: (a) the 3-D path, (b) x, y, z against the references,
    (c) the tracking errors x - x_d, y - y_d, z - z_d.

    The model's z axis points down (eq. 4 with +g on z); z is drawn as simulated and labelled so.

    Args:
        trajectories: {controller name: TrajectorySample}, drawn in this order; the reference
            is taken from the first.
        path: PNG file to write.
        title: figure title.
        error_zoom: optional (low, high) m, the y-range of the error panels, to look past the
            start-up transient (the vehicle starts at rest at the origin, off the reference);
            by default the errors are shown whole.
    Returns:
        the path written.
    """
    trajectories = _as_dict(trajectories)
    first = next(iter(trajectories.values()))
    widths = _line_widths(len(trajectories), thinnest=0.9, step=0.3)
    # Constrained layout keeps the 3-D panel's labels clear of its neighbours (tight_layout does not).
    figure = _new_figure(15.0, 8.4)
    figure.set_layout_engine("constrained")
    # An empty column after the 3-D panel holds its z label, which the layout engine does not see.
    grid = figure.add_gridspec(3, 4, width_ratios=(1.4, 0.08, 1.0, 1.0))
    space = figure.add_subplot(grid[:, 0], projection="3d")
    reference = first.reference[:, :3]
    space.plot(reference[:, 0], reference[:, 1], reference[:, 2], color=REFERENCE_COLOR, lw=1.4, ls="--", label="reference")
    for index, (controller, t) in enumerate(trajectories.items()):
        p = t.position
        space.plot(p[:, 0], p[:, 1], p[:, 2], color=controller_color(controller, index), lw=widths[index], label=controller)
    space.set_xlabel("x (m)")
    space.set_ylabel("y (m)")
    space.set_zlabel("z (m, down)", labelpad=12)
    space.set_box_aspect(None, zoom=0.92)
    space.set_title("(a) 3-D trajectory")

    tracking = [figure.add_subplot(grid[row, 2]) for row in range(3)]
    errors = [figure.add_subplot(grid[row, 3]) for row in range(3)]
    for axis in range(3):
        name = AXIS_NAMES[axis]
        down = ", down" if axis == 2 else ""
        panel = tracking[axis]
        panel.plot(first.time, first.reference[:, axis], color=REFERENCE_COLOR, lw=1.4, ls="--", label="reference")
        for index, (controller, t) in enumerate(trajectories.items()):
            color = controller_color(controller, index)
            panel.plot(t.time, t.position[:, axis], color=color, lw=widths[index], label=controller)
            errors[axis].plot(t.time, t.position[:, axis] - t.reference[:, axis], color=color, lw=widths[index], label=controller)
        panel.set_ylabel(f"${name}$ (m{down})")
        errors[axis].set_ylabel(f"error ${name} - {name}_d$ (m)")
        errors[axis].axhline(0.0, color="0.4", lw=0.6)
        if error_zoom is not None:
            errors[axis].set_ylim(*error_zoom)
        for p in (panel, errors[axis]):
            p.grid(True, alpha=0.3)
            if first.time.size:
                p.set_xlim(float(first.time.min()), float(first.time.max()))
            if axis == 2:
                p.set_xlabel("time (s)")
            else:
                p.tick_params(labelbottom=False)
    tracking[0].set_title("(b) position tracking")
    errors[0].set_title("(c) position tracking error" + (" (zoomed)" if error_zoom is not None else ""))
    handles, labels = tracking[0].get_legend_handles_labels()
    figure.legend(handles, labels, loc="outside lower center", ncol=len(labels), fontsize=10, frameon=False)
    if title:
        figure.suptitle(title)
    return _save(figure, path, dpi)


def bar_table(
    values: Mapping,
    path,
    title: str = "",
    log: bool = True,
    *,
    paper_values: Mapping | None = None,
    columns=None,
    ylabel: str = "MSE (m²)",
    dpi: int = DPI,
) -> Path:
    """Grouped bars of a {controller: {column: value}} table, e.g. Table III's MSE per disturbance group.

    Columns (e.g. disturbance groups) are the groups on the x axis, one bar per controller in the
    controller's colour. With ``paper_values`` of the same shape, each of our bars (filled) has the
    paper's value beside it as an outlined, hatched bar. Missing, non-finite or (on a log axis)
    non-positive values are left out.

    Args:
        values: {controller: {column: value}}.
        path: PNG file to write.
        title: figure title.
        log: logarithmic value axis (MSEs span orders of magnitude).
        paper_values: optional second table drawn hatched for comparison.
        columns: the columns to draw, in order; by default every column, in order of first
            appearance in ``values`` and then ``paper_values``.
        ylabel: value-axis label with units.
    Returns:
        the path written.
    """
    tables = [("ours", values)] + ([("paper", paper_values)] if paper_values is not None else [])
    controllers, found = [], []
    for _, table in tables:
        for controller, row in table.items():
            if controller not in controllers:
                controllers.append(controller)
            for column in row:
                if column not in found:
                    found.append(column)
    columns = found if columns is None else list(columns)
    if not controllers or not columns:
        raise ValueError("values must hold at least one controller with one column")

    def usable(value) -> bool:
        return value is not None and np.isfinite(value) and (value > 0 or not log)

    slots = len(controllers) * len(tables)
    width = 0.82 / slots
    figure = _new_figure(max(6.0, 1.6 + 1.1 * len(columns) * max(1.0, slots / 4)), 4.8)
    panel = figure.subplots()
    centers = np.arange(len(columns), dtype=float)
    for c_index, controller in enumerate(controllers):
        color = controller_color(controller, c_index)
        for t_index, (kind, table) in enumerate(tables):
            row = table.get(controller, {})
            offset = (c_index * len(tables) + t_index - (slots - 1) / 2) * width
            xs, heights = [], []
            for k, column in enumerate(columns):
                value = row.get(column)
                value = None if value is None else float(np.asarray(value))
                if usable(value):
                    xs.append(centers[k] + offset)
                    heights.append(value)
            if not xs:
                continue
            if kind == "ours":
                panel.bar(xs, heights, width=width, color=color, edgecolor="black", linewidth=0.5)
            else:
                panel.bar(xs, heights, width=width, facecolor="white", edgecolor=color, hatch="////", linewidth=1.0)
    if log:
        panel.set_yscale("log")
    panel.set_xticks(centers)
    panel.set_xticklabels(["\n".join(textwrap.wrap(str(c), 14)) or str(c) for c in columns], fontsize=9)
    panel.set_ylabel(ylabel)
    panel.grid(True, axis="y", alpha=0.3, which="both" if log else "major")
    panel.set_axisbelow(True)
    handles = [Patch(facecolor=controller_color(c, i), edgecolor="black", linewidth=0.5, label=c) for i, c in enumerate(controllers)]
    if paper_values is not None:
        handles += [
            Patch(facecolor="0.5", edgecolor="black", linewidth=0.5, label="ours (filled)"),
            Patch(facecolor="white", edgecolor="0.3", hatch="////", label="paper (hatched)"),
        ]
    panel.legend(handles=handles, fontsize=8, ncol=min(len(handles), 3), loc="best", framealpha=0.9)
    if title:
        panel.set_title(title)
    figure.tight_layout()
    return _save(figure, path, dpi)
