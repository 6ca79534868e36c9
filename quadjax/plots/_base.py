"""What every figure shares: the paper's colours, the figure and its atomic PNG save, trajectory checks."""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Mapping

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.layout_engine import PlaceHolderLayoutEngine

from quadjax.disturbances import AXES
from quadjax.io import atomic_write_bytes
from quadjax.simulate import TrajectorySample

DPI = 120
REFERENCE_COLOR = "black"
COLORS = {"AIBC": "green", "IAIBC": "magenta", "IAIIBC": "blue", "IAIBSMC": "red"}
_EXTRA_COLORS = ("tab:orange", "tab:brown", "tab:cyan", "tab:olive", "tab:purple", "tab:gray", "tab:pink")
AXIS_NAMES = AXES  # x, y, z, phi, theta, psi
_AXIS_LABELS = ("x", "y", "z", r"\phi", r"\theta", r"\psi")
# D enters eq. (4) as an acceleration: m/s^2 on the positions, rad/s^2 on the angles.
_DISTURBANCE_UNITS = ("m/s²",) * 3 + ("rad/s²",) * 3
# Window of Figs. 3-8 where the extra disturbances of eqs. (41)-(45) start (20 s) and the MSE is taken.
HOVER_ZOOM = (18.0, 32.0)


def controller_color(name: str, index: int = 0) -> str:
    """The paper's colour for one of its controllers, otherwise a distinct colour by position."""
    return COLORS.get(name, _EXTRA_COLORS[index % len(_EXTRA_COLORS)])


def as_numpy(trajectory) -> TrajectorySample:
    """The trajectory with every field a NumPy array, checked to have one leading time axis."""
    sample = TrajectorySample(*[np.asarray(field) for field in trajectory])
    if sample.time.ndim != 1:
        raise ValueError(
            f"a trajectory must have time of shape (T,), got {sample.time.shape}; "
            "index the batch axes first, e.g. tree_map(lambda x: x[g, c, s], trajectory)"
        )
    length = sample.time.shape[0]
    for name, field in zip(TrajectorySample._fields, sample):
        if field.shape[:1] != (length,):
            raise ValueError(f"trajectory field {name!r} has shape {field.shape}, expected a leading axis of {length}")
    return sample


def _as_dict(trajectories: Mapping) -> dict:
    if not trajectories:
        raise ValueError("trajectories must hold at least one controller")
    return {str(name): as_numpy(t) for name, t in trajectories.items()}


def _new_figure(width: float, height: float) -> Figure:
    figure = Figure(figsize=(width, height), dpi=DPI)
    FigureCanvasAgg(figure)
    return figure


def save_figure(figure: Figure, path, dpi: int | None = None) -> Path:
    """Render ``figure`` as PNG (at ``dpi``, or the figure's own) and write it atomically to ``path``.

    The parent folder is created if needed. A failed write raises ``quadjax.errors.FilesystemError``
    and leaves no partial PNG (``quadjax.io.atomic_write_bytes``). A figure already laid out by
    ``tight_layout`` loses the placeholder layout engine that call leaves behind (the axes stay
    where they are).
    """
    path = Path(os.fspath(path))
    if path.parent != Path(""):
        path.parent.mkdir(parents=True, exist_ok=True)
    if isinstance(figure.get_layout_engine(), PlaceHolderLayoutEngine):
        # ``tight_layout`` has placed the axes and left a placeholder engine, for which savefig
        # draws the whole figure once without rendering before drawing it: the same pixels, at
        # 1.35 x the CPU of one draw (benchmarks/README.md, session 30). Without an engine it
        # draws once.
        figure.set_layout_engine(None)
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", **({} if dpi is None else {"dpi": dpi}))
    atomic_write_bytes(path, buffer.getvalue())
    return path


_save = save_figure


def _line_widths(count: int, thinnest: float = 1.0, step: float = 0.35) -> list:
    """Widths decreasing along the drawing order, so a curve drawn over a near-identical one
    (AIBC and IAIBC are often within a pixel) leaves the earlier one visible at its edges."""
    return [thinnest + step * (count - 1 - index) for index in range(count)]


def _in_window(time: np.ndarray, window) -> np.ndarray:
    return (time >= window[0]) & (time <= window[1])


def _padded_limits(values: list, pad: float = 0.08, floor: float = 1e-6):
    """Y-limits around the finite values, padded, never narrower than ``floor``."""
    data = np.concatenate([np.ravel(v) for v in values]) if values else np.zeros(1)
    data = data[np.isfinite(data)]
    if data.size == 0:
        return -1.0, 1.0
    low, high = float(data.min()), float(data.max())
    span = max(high - low, floor)
    middle = 0.5 * (low + high)
    return middle - 0.5 * span * (1 + 2 * pad), middle + 0.5 * span * (1 + 2 * pad)



def _log_friendly(values: np.ndarray) -> bool:
    finite = values[np.isfinite(values)]
    return finite.size > 0 and finite.min() > 0 and finite.max() / finite.min() > 20
