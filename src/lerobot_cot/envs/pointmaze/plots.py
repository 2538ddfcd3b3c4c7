"""Figures of the point-mass maze: paths from above (rolled out or demonstrated).

Here, in ``envs``, because the demonstration generator draws them too and ``envs`` imports nothing from
``eval``; :mod:`lerobot_cot.eval.plots` re-exports them for the evaluation tools.
"""

import math
from pathlib import Path

import numpy as np

from lerobot_cot.cli import require


def plot_paths(
    panels: dict[str, list[np.ndarray]],
    out: Path,
    layout: str = "PointMazeTwoRoutes-v0",
    successes: dict[str, list[bool]] | None = None,
    ncols: int | None = None,
) -> None:
    """One panel per entry: the maze from above with the given xy paths (failed ones red)."""
    require("matplotlib", "maze", "drawing maze paths").use("Agg")
    import matplotlib.pyplot as plt

    from lerobot_cot.envs.pointmaze.env import LAYOUTS, cell_center_xy, find_cell, free_cells

    maze = LAYOUTS[layout]
    rows, cols = len(maze), len(maze[0])
    free = free_cells(maze)
    start, goal = (cell_center_xy(maze, find_cell(maze, m)) for m in ("r", "g"))
    n = len(panels)
    ncols = ncols or min(n, 3)
    nrows = math.ceil(n / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(3.6 * ncols, 2.9 * nrows), squeeze=False)
    for ax in axes.flat[n:]:
        ax.axis("off")
    for ax, (title, paths) in zip(axes.flat, panels.items(), strict=False):
        ax.imshow(~free, cmap="Greys", vmin=0, vmax=1.4, extent=(-cols / 2, cols / 2, -rows / 2, rows / 2))
        ok = (successes or {}).get(title, [True] * len(paths))
        for p, s in zip(paths, ok, strict=True):
            p = np.asarray(p)
            ax.plot(p[:, 0], p[:, 1], "-", color="tab:blue" if s else "tab:red", lw=0.8, alpha=0.5)
        ax.plot(*start, "o", color="black", ms=5)
        ax.add_patch(plt.Circle(goal, 0.45, color="tab:green", alpha=0.35))
        ax.set_title(title, fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120, bbox_inches="tight")
    plt.close(fig)


def episodes_xy(dataset_root: Path) -> list[np.ndarray]:
    """The (x, y) path of every episode of a maze LeRobotDataset folder, read from its parquet files."""
    import pyarrow.parquet as pq

    files = sorted(Path(dataset_root).glob("data/*/*.parquet"))
    if not files:
        raise FileNotFoundError(f"{dataset_root} holds no data/*/*.parquet; is it a LeRobotDataset folder?")
    tables = [pq.read_table(f, columns=["episode_index", "observation.state"]) for f in files]
    ep = np.concatenate([t.column("episode_index").to_numpy() for t in tables])
    xy = np.concatenate(
        [np.stack(t.column("observation.state").to_numpy(zero_copy_only=False)) for t in tables]
    )[:, :2]
    return [xy[ep == e] for e in np.unique(ep)]
