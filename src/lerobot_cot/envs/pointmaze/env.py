"""A point-mass maze with several equally short routes, on gymnasium-robotics' PointMaze (MuJoCo).

The paper's maze tasks show that COT keeps multimodal demonstrations apart at 1-2 network evaluations
where plain CFM averages them. This module is that task, offline: a fixed start and goal in a maze whose
shortest routes are equally long, so demonstrations split between routes and a policy that averages them
drives into the wall between.

The gymnasium ids ``lerobot_cot/<Layout>-v0`` (one per entry of :data:`LAYOUTS`) are registered by
:mod:`lerobot_cot.envs.pointmaze.layouts` when first asked for (and by importing this module);
:class:`lerobot_cot.envs.pointmaze.configuration.PointMazeEnvConfig` (``--env.type=pointmaze``) makes
LeRobot build it. MuJoCo (gymnasium-robotics) loads when the first env is built. Observations are ``{"agent_pos": [x, y, vx, vy]}`` (LeRobot maps ``agent_pos`` to
``observation.state``; the goal is fixed, so it is not observed); actions are the 2-D force in [-1, 1];
reward is 1 and the episode ends on reaching the goal (within 0.45 m, PointMaze's own test), and
``info["is_success"]`` says so. ``render()`` draws the maze from above with numpy, so videos need no
OpenGL.

:class:`MarkedMazeEnv` is the same env on any map with one start and one goal cell; ``--env.type=maze2d``
(:mod:`lerobot_cot.envs.maze2d`) builds on it. The grid helpers (:func:`free_cells`,
:func:`grid_distances`, :func:`noisy_shortest_path`) are pure numpy and serve the demonstration
generator (:mod:`lerobot_cot.envs.pointmaze.demos`).
"""

from __future__ import annotations

from collections import deque

import gymnasium as gym
import numpy as np

from lerobot_cot.cli import require
from lerobot_cot.envs.pointmaze.layouts import FPS, GOAL_RADIUS, LAYOUTS, NAMESPACE, TASK, register_gym_ids
from lerobot_cot.envs.task_text import TaskText

__all__ = ["FPS", "GOAL_RADIUS", "LAYOUTS", "NAMESPACE", "TASK", "MarkedMazeEnv", "PointMazeRoutesEnv"]


def find_cell(maze_map: list[list[int | str]], mark: str) -> tuple[int, int]:
    """(row, col) of the one cell marked ``mark`` (``"r"`` start, ``"g"`` goal)."""
    cells = [(r, c) for r, row in enumerate(maze_map) for c, v in enumerate(row) if v == mark]
    if len(cells) != 1:
        raise ValueError(f"a maze layout needs exactly one {mark!r} cell, found {len(cells)}")
    return cells[0]


def free_cells(maze_map: list[list[int | str]]) -> np.ndarray:
    """Boolean grid, True where the agent can be."""
    return np.array([[v != 1 for v in row] for row in maze_map], dtype=bool)


def grid_distances(maze_map: list[list[int | str]], goal: tuple[int, int]) -> np.ndarray:
    """Shortest 4-connected path length from every cell to ``goal`` (inf for walls / unreachable)."""
    free = free_cells(maze_map)
    dist = np.full(free.shape, np.inf)
    dist[goal] = 0.0
    queue = deque([goal])
    while queue:
        r, c = queue.popleft()
        for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            n = (r + dr, c + dc)
            if 0 <= n[0] < free.shape[0] and 0 <= n[1] < free.shape[1] and free[n] and dist[n] == np.inf:
                dist[n] = dist[r, c] + 1
                queue.append(n)
    return dist


def noisy_shortest_path(
    maze_map: list[list[int | str]],
    start: tuple[int, int],
    goal: tuple[int, int],
    rng: np.random.Generator,
    value_noise: float = 1.0,
) -> list[tuple[int, int]]:
    """A shortest grid path from ``start`` to ``goal``, chosen by noisy cell values.

    Each free cell's value (its distance to the goal) gets Gaussian noise of std ``value_noise``; at each
    cell the walker steps to the neighbour one step closer to the goal with the lowest noisy value. Only
    ties between equally short continuations are broken by the noise, so every path is shortest, and
    with ``value_noise > 0`` the equally short routes are all taken (the paper perturbs the values of
    D4RL's q-iteration expert the same way).
    """
    dist = grid_distances(maze_map, goal)
    if not np.isfinite(dist[start]):
        raise ValueError(f"the goal {goal} cannot be reached from {start}")
    noisy = dist + value_noise * rng.standard_normal(dist.shape)
    path = [start]
    while path[-1] != goal:
        r, c = path[-1]
        closer = [
            (r + dr, c + dc)
            for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1))
            if 0 <= r + dr < dist.shape[0]
            and 0 <= c + dc < dist.shape[1]
            and dist[r + dr, c + dc] == dist[r, c] - 1
        ]
        path.append(min(closer, key=lambda n: noisy[n]))
    return path


class MarkedMazeEnv(TaskText, gym.Env):
    """PointMaze on a map with one start cell ``"r"`` and one goal cell ``"g"``: LeRobot-style
    observations, the goal exact, the start at its cell centre plus ``start_noise``, and a numpy
    top-down render. :class:`PointMazeRoutesEnv` (``--env.type=pointmaze``) and
    :class:`lerobot_cot.envs.maze2d.env.Maze2dEnv` (``--env.type=maze2d``) are this env on their maps."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": FPS}
    TASK_TEXT = TASK

    def __init__(
        self,
        maze_map: list[list[int | str]],
        render_mode: str | None = "rgb_array",
        start_noise: float = 0.0,
        cell_pixels: int = 32,
        environment_state: bool = False,
    ) -> None:
        PointMazeEnv = require(  # noqa: N806
            "gymnasium_robotics.envs.maze.point_maze", "maze", "the point-mass maze"
        ).PointMazeEnv

        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be 'rgb_array' or None, got {render_mode!r}")
        if start_noise < 0:
            raise ValueError(f"start_noise must be >= 0, got {start_noise}")
        self.maze_map = maze_map
        self.start_cell = find_cell(self.maze_map, "r")
        self.goal_cell = find_cell(self.maze_map, "g")
        self.render_mode = render_mode
        self.cell_pixels = cell_pixels
        # continuing_task=False ends the episode at the goal; reset_target=False keeps the goal put.
        self._maze = PointMazeEnv(maze_map=self.maze_map, continuing_task=False, reset_target=False)
        # PointMaze adds uniform noise of this half-width to both start and goal; the goal stays exact
        # here (it is not observed) and the start gets ``start_noise`` (0: the same point every episode).
        self._maze.position_noise_range = 0.0
        self.start_noise = start_noise
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        state = gym.spaces.Box(-np.inf, np.inf, shape=(4,), dtype=np.float64)
        # environment_state: the same (x, y, vx, vy) under LeRobot's env-state key as well, for policies
        # (LeRobot's ACT and Diffusion Policy) that refuse inputs with neither an image nor an env state
        self.environment_state = environment_state
        self.observation_space = gym.spaces.Dict(
            {"agent_pos": state, **({"environment_state": state} if environment_state else {})}
        )
        self._pos = np.zeros(2)

    # --- geometry ---------------------------------------------------------------------------------
    def cell_xy(self, cell: tuple[int, int]) -> np.ndarray:
        """World (x, y) of a grid cell's centre (gymnasium-robotics' own mapping)."""
        return self._maze.maze.cell_rowcol_to_xy(np.asarray(cell)).astype(np.float64)

    @property
    def goal_xy(self) -> np.ndarray:
        return self.cell_xy(self.goal_cell)

    @property
    def start_xy(self) -> np.ndarray:
        return self.cell_xy(self.start_cell)

    def cell_of(self, xy: np.ndarray) -> tuple[int, int]:
        """The (row, col) of the cell holding world point ``xy`` (gymnasium-robotics' own mapping)."""
        r, c = self._maze.maze.cell_xy_to_rowcol(np.asarray(xy, dtype=np.float64))
        return int(r), int(c)

    # --- gym API ----------------------------------------------------------------------------------
    def _obs(self, point_obs: np.ndarray) -> dict[str, np.ndarray]:
        self._pos = point_obs[:2].copy()
        state = point_obs[:4].astype(np.float64)
        return {"agent_pos": state, "environment_state": state.copy()} if self.environment_state else {"agent_pos": state}

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        super().reset(seed=seed)
        cells = {"reset_cell": np.array(self.start_cell), "goal_cell": np.array(self.goal_cell)}
        o, _ = self._maze.reset(seed=seed, options=cells)
        if self.start_noise > 0:
            # Move the ball before the first step; the maze's own reset put it at the cell centre.
            qpos = self._maze.point_env.data.qpos.copy()
            qpos[:2] += self.np_random.uniform(-self.start_noise, self.start_noise, size=2)
            self._maze.point_env.set_state(qpos, self._maze.point_env.data.qvel.copy())
            o = {"observation": np.concatenate([qpos[:2], self._maze.point_env.data.qvel[:2]])}
        obs = self._obs(o["observation"])
        return obs, {"is_success": self._at_goal()}

    def _at_goal(self) -> bool:
        return bool(np.linalg.norm(self._pos - self.goal_xy) <= GOAL_RADIUS)

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        action = np.asarray(action, dtype=np.float64).reshape(2)
        if not np.all(np.isfinite(action)):
            raise ValueError(f"action must be finite, got {action}")
        o, _, _, _, _ = self._maze.step(action)
        obs = self._obs(o["observation"])
        success = self._at_goal()
        return obs, float(success), success, False, {"is_success": success}

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            return None
        return draw_maze(self.maze_map, self.cell_pixels, agent_xy=self._pos)

    def close(self) -> None:
        self._maze.close()


class PointMazeRoutesEnv(MarkedMazeEnv):
    """PointMaze on one of :data:`LAYOUTS`, from its fixed start to its fixed goal."""

    def __init__(
        self,
        layout: str = "PointMazeTwoRoutes-v0",
        render_mode: str | None = "rgb_array",
        start_noise: float = 0.0,
        cell_pixels: int = 32,
        environment_state: bool = False,
    ) -> None:
        if layout not in LAYOUTS:
            raise ValueError(f"unknown maze layout {layout!r}; known: {sorted(LAYOUTS)}")
        self.layout = layout
        super().__init__(LAYOUTS[layout], render_mode, start_noise, cell_pixels, environment_state)


def cell_center_xy(maze_map: list[list[int | str]], cell: tuple[int, int]) -> np.ndarray:
    """World (x, y) of a cell's centre, as gymnasium-robotics lays mazes out (1 m cells, centred)."""
    rows, cols = len(maze_map), len(maze_map[0])
    return np.array([cell[1] + 0.5 - cols / 2, rows / 2 - cell[0] - 0.5])


def xy_to_pixel(maze_map: list[list[int | str]], xy: np.ndarray, cell_pixels: int) -> np.ndarray:
    """Pixel (column, row) of world points ``xy[..., 2]`` in :func:`draw_maze`'s image."""
    rows, cols = len(maze_map), len(maze_map[0])
    xy = np.asarray(xy, dtype=np.float64)
    return np.stack([xy[..., 0] + cols / 2, rows / 2 - xy[..., 1]], axis=-1) * cell_pixels


def draw_maze(
    maze_map: list[list[int | str]], cell_pixels: int, agent_xy: np.ndarray | None = None
) -> np.ndarray:
    """Top-down RGB image of the maze: walls dark, goal green, agent (if given) blue."""
    free = free_cells(maze_map)
    img = np.where(free[..., None], 235, 60).astype(np.uint8)
    img = img.repeat(cell_pixels, 0).repeat(cell_pixels, 1).repeat(3, 2)
    yy, xx = np.mgrid[0 : img.shape[0], 0 : img.shape[1]] + 0.5

    def disc(xy: np.ndarray, radius_m: float, color: tuple[int, int, int]) -> None:
        c = xy_to_pixel(maze_map, xy, cell_pixels)
        img[(xx - c[0]) ** 2 + (yy - c[1]) ** 2 <= (radius_m * cell_pixels) ** 2] = color

    disc(cell_center_xy(maze_map, find_cell(maze_map, "g")), GOAL_RADIUS, (120, 200, 120))
    if agent_xy is not None:
        disc(agent_xy, 0.1, (40, 80, 220))
    return img


register_gym_ids()
