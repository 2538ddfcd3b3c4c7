"""D4RL's medium / large maze on gymnasium-robotics' PointMaze (MuJoCo), from one start cell to one goal.

The env is :class:`lerobot_cot.envs.pointmaze.env.MarkedMazeEnv` (the point-mass maze of
``--env.type=pointmaze``: PointMaze reset with ``options={"reset_cell", "goal_cell"}``, the goal exact,
``observation.state`` = (x, y, vx, vy), success within 0.45 m, the numpy render behind lerobot-eval's
videos) on a map of :data:`lerobot_cot.envs.maze2d.maps.MAZES` with the chosen start and goal marked.
PointMaze's physics are D4RL's: 10 ms steps, gear 100, damping 1, actions in [-1, 1], velocity clipped
at +-5. The start gets PointMaze's default position noise, uniform +-0.25 of a cell per axis.
``environment_state=True`` also observes the state as ``environment_state`` (a copy), which LeRobot's
ACT and Diffusion Policy need (they refuse inputs with neither an image nor an environment state).
"""

from __future__ import annotations

from lerobot_cot.envs.maze2d.maps import GOALS, GYM_ID, MAZES, STARTS, Cell, check_cells, register_gym_id
from lerobot_cot.envs.pointmaze.env import MarkedMazeEnv

__all__ = ["GYM_ID", "Maze2dEnv", "marked_map"]

START_NOISE = 0.25  # PointMaze's position_noise_range default, in cells (1 m)


def marked_map(maze: str, start: Cell, goal: Cell) -> list[list[int | str]]:
    """The maze's map with ``"r"`` at the start cell and ``"g"`` at the goal (PointMaze's marks)."""
    check_cells(maze, start, goal)
    grid: list[list[int | str]] = [list(row) for row in MAZES[maze]]
    grid[start[0]][start[1]] = "r"
    grid[goal[0]][goal[1]] = "g"
    return grid


class Maze2dEnv(MarkedMazeEnv):
    """PointMaze on D4RL's ``maze`` from ``start_cell`` (default: its first multimodal start) to
    ``goal_cell`` (default: D4RL's goal)."""

    def __init__(
        self,
        maze: str = "medium",
        start_cell: Cell | None = None,
        goal_cell: Cell | None = None,
        render_mode: str | None = "rgb_array",
        start_noise: float = START_NOISE,
        cell_pixels: int = 32,
        environment_state: bool = False,
    ) -> None:
        if maze not in MAZES:
            raise ValueError(f"maze must be one of {sorted(MAZES)}, got {maze!r}")
        start = tuple(start_cell) if start_cell is not None else STARTS[maze][0]
        goal = tuple(goal_cell) if goal_cell is not None else GOALS[maze]
        self.maze = maze
        super().__init__(marked_map(maze, start, goal), render_mode, start_noise, cell_pixels, environment_state)


register_gym_id()
