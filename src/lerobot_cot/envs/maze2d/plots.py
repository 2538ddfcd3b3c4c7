"""Maze2d paths from above, coloured by the route each took (demonstrations and rollouts alike).

Here, not in :mod:`lerobot_cot.eval`, so the demonstration tool of this package can draw its split
without importing the evaluation layer; ``lerobot-cot-maze-eval`` uses it for the rollouts.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from lerobot_cot.cli import require
from lerobot_cot.envs.maze2d.routes import MIXED, NONE, RouteSet, route_counts
from lerobot_cot.envs.pointmaze.env import GOAL_RADIUS, cell_center_xy, free_cells

ROUTE_COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown", "tab:pink", "tab:olive")
OTHER_COLORS = {MIXED: "tab:gray", NONE: "black"}


def plot_route_paths(
    panels: dict[str, tuple[list[np.ndarray], list[int]]],
    out: Path,
    routes: RouteSet,
    successes: dict[str, list[bool]] | None = None,
    ncols: int | None = None,
) -> None:
    """One panel per entry ``title: (xy paths, route labels)``; each path in its route's colour (failed
    ones dashed), with the route counts in the panel's legend."""
    require("matplotlib", "maze", "drawing maze paths").use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    maze = routes.maze_map
    rows, cols = len(maze), len(maze[0])
    n = len(panels)
    ncols = ncols or min(n, 3)
    nrows = math.ceil(n / ncols)
    fig, axes = plt.subplots(
        nrows, ncols, figsize=(0.45 * cols * ncols + 1.2, 0.45 * rows * nrows + 0.8), squeeze=False
    )
    for ax in axes.flat[n:]:
        ax.axis("off")
    for ax, (title, (paths, labels)) in zip(axes.flat, panels.items(), strict=False):
        ax.imshow(
            ~free_cells(maze),
            cmap="Greys",
            vmin=0,
            vmax=1.4,
            extent=(-cols / 2, cols / 2, -rows / 2, rows / 2),
        )
        ok = (successes or {}).get(title, [True] * len(paths))
        for p, label, s in zip(paths, labels, ok, strict=True):
            p = np.asarray(p)
            color = ROUTE_COLORS[label % len(ROUTE_COLORS)] if label >= 0 else OTHER_COLORS[label]
            ax.plot(p[:, 0], p[:, 1], "-" if s else "--", color=color, lw=0.8, alpha=0.5)
        ax.plot(*cell_center_xy(maze, routes.start), "o", color="black", ms=5)
        ax.add_patch(
            plt.Circle(cell_center_xy(maze, routes.goal), GOAL_RADIUS, color="tab:green", alpha=0.35)
        )
        counts = route_counts(routes, labels)
        keys = [*range(routes.n_routes), MIXED, NONE]
        handles = [
            Line2D([], [], color=ROUTE_COLORS[k % len(ROUTE_COLORS)] if k >= 0 else OTHER_COLORS[k], lw=2)
            for k in keys
            if counts[routes.label(k)] or k >= 0
        ]
        names = [
            f"{routes.label(k)}: {counts[routes.label(k)]}" for k in keys if counts[routes.label(k)] or k >= 0
        ]
        ax.legend(handles, names, fontsize=6, loc="upper left", bbox_to_anchor=(1.0, 1.0), frameon=False)
        ax.set_title(title, fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120, bbox_inches="tight")
    plt.close(fig)
