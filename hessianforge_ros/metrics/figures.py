"""Error maps: predicted points coloured by their distance to the ground truth, as PNG.

Lengths are metres unless a name says otherwise (``_cm``); point arrays are float ``(N, 3)``.
"""

from __future__ import annotations

from typing import Sequence
import math
import os

import numpy as np

from ..atomic import atomic_path


def render_error_png(pred_points: np.ndarray, errors: np.ndarray, path: str | os.PathLike,
                     title: str = "", max_error: float = 0.1) -> None:
    """Top-down (x-y) view of points coloured by their error, with a colour bar in cm.

    Args:
        pred_points: ``(N, 3)`` points (m), e.g. the prediction's evaluation points.
        errors: ``(N,)`` per-point error (m), e.g. the distance to the GT.
        path: PNG to write (atomically; missing parent folders are created).
        title: figure title.
        max_error: top of the colour scale (m); larger errors take its colour.
    """
    render_meshes_side_by_side([(title, pred_points, errors)], path, max_error=max_error)


def render_meshes_side_by_side(panels: Sequence[tuple[str, np.ndarray, np.ndarray]],
                               path: str | os.PathLike, max_error: float = 0.1,
                               title: str | None = None) -> None:
    """Benchmark figure: one top-down panel per method (rows of up to 3), same axes and colour scale.

    Args:
        panels: ``(name, points (N_i, 3) in m, errors (N_i,) in m)`` per method, e.g. each
            mesh's evaluation points and their distances to the GT.
        path: PNG to write (atomically; missing parent folders are created).
        max_error: top of the shared colour scale (m).
        title: figure title above all panels.

    Each panel shows at most 300 000 points (a fixed random subset); higher points are drawn
    over lower ones, as seen from above.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure

    if not panels:
        raise ValueError("render_meshes_side_by_side needs at least one panel")
    if not max_error > 0:
        raise ValueError(f"max_error must be > 0, got {max_error}")
    shown = []
    for name, points, errors in panels:
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        errors = np.asarray(errors, dtype=np.float64).reshape(-1)
        if len(points) != len(errors):
            raise ValueError(f"panel {name!r}: {len(points)} points but {len(errors)} errors")
        if len(points) > 300_000:
            keep = np.random.default_rng(0).choice(len(points), 300_000, replace=False)
            points, errors = points[keep], errors[keep]
        order = np.argsort(points[:, 2], kind="stable")
        shown.append((name, points[order], errors[order]))
    everything = np.vstack([p for _, p, _ in shown])
    if len(everything) == 0:
        raise ValueError("no point to draw")
    lo, hi = everything[:, :2].min(axis=0), everything[:, :2].max(axis=0)
    margin = 0.02 * max(float((hi - lo).max()), 1e-6)

    # panels in rows of up to 3, each as wide as 7 in and as tall as the scene's aspect needs
    cols = min(3, len(shown))
    rows = math.ceil(len(shown) / cols)
    extent = hi - lo + 2.0 * margin
    panel_h = float(np.clip(7.0 * extent[1] / extent[0], 1.5, 7.0))
    fig = Figure(figsize=(7.0 * cols + 1.5, (panel_h + 0.9) * rows + 0.6), dpi=150,
                 layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.subplots(rows, cols, squeeze=False)
    axes = list(grid.reshape(-1))
    for spare in axes[len(shown):]:
        spare.set_visible(False)
    norm = Normalize(vmin=0.0, vmax=100.0 * max_error)
    for ax, (name, points, errors) in zip(axes, shown):
        scatter = ax.scatter(points[:, 0], points[:, 1], c=100.0 * errors, s=0.3, linewidths=0,
                             cmap="viridis", norm=norm, rasterized=True)
        ax.set_xlim(lo[0] - margin, hi[0] + margin)
        ax.set_ylim(lo[1] - margin, hi[1] + margin)
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_title(name)
    fig.colorbar(scatter, ax=axes[:len(shown)], extend="max", label="error (cm)", shrink=0.9)
    if title:
        fig.suptitle(title)

    with atomic_path(path) as temporary:
        fig.savefig(temporary, format="png")
