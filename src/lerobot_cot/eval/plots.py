"""Figures of the evaluation tools: maze paths from above (rolled out or demonstrated).

The maze drawing lives in :mod:`lerobot_cot.envs.pointmaze.plots` (the demonstration generator, in
``envs``, draws with it too, and ``envs`` imports nothing from ``eval``); it is re-exported here.
"""

from lerobot_cot.envs.pointmaze.plots import episodes_xy, plot_paths

__all__ = ["episodes_xy", "plot_paths"]
