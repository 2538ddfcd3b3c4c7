"""D4RL's maze2d maps, their multimodal starts and the gym id, without MuJoCo.

The plugin import (``--env.type=maze2d`` must parse in every LeRobot command) reads only this module;
:mod:`lerobot_cot.envs.maze2d.env` (gymnasium-robotics, MuJoCo) loads when an env is built.

Facts carried over (D4RL ``d4rl/pointmaze/maze_model.py`` and ``d4rl/pointmaze/__init__.py``;
gymnasium-robotics ``envs/maze/maps.py``): the maps are D4RL's ``MEDIUM_MAZE`` / ``LARGE_MAZE``, which
gymnasium-robotics' ``MEDIUM_MAZE`` / ``LARGE_MAZE`` repeat cell for cell (a test checks it); cells are
(row, col) of those strings; D4RL's goals are their ``G`` cells; D4RL cuts episodes at 600 (medium) and
800 (large) steps of 10 ms.
"""

import gymnasium as gym

Cell = tuple[int, int]

# D4RL's strings ('#' wall, 'O' free, 'G' its goal), one row per line.
_D4RL = {
    "medium": """
########
#OO##OO#
#OO#OOO#
##OOO###
#OO#OOO#
#O#OO#O#
#OOO#OG#
########""",
    "large": """
############
#OOOO#OOOOO#
#O##O#O#O#O#
#OOOOOO#OOO#
#O####O###O#
#OO#O#OOOOO#
##O#O#O#O###
#OO#OOO#OGO#
############""",
}


def _parse(text: str) -> list[list[int]]:
    return [[1 if ch == "#" else 0 for ch in line] for line in text.strip().splitlines()]


# 1 = wall, 0 = free (gymnasium-robotics' map convention); the start and goal are chosen per env.
MAZES: dict[str, list[list[int]]] = {name: _parse(text) for name, text in _D4RL.items()}
# D4RL's goal cells (the 'G' of its strings).
GOALS: dict[str, Cell] = {
    name: next(
        (r, c) for r, line in enumerate(text.strip().splitlines()) for c, ch in enumerate(line) if ch == "G"
    )
    for name, text in _D4RL.items()
}
# Starts with genuinely distinct, equally short routes to D4RL's goal (the first is each maze's default):
# medium (5, 1): 2 routes of 10 moves; large (1, 1): 2 routes of 14; large (1, 8): 3 routes of 11.
STARTS: dict[str, tuple[Cell, ...]] = {"medium": ((5, 1),), "large": ((1, 1), (1, 8))}
EPISODE_LENGTH = {"medium": 600, "large": 800}  # D4RL's max_episode_steps for maze2d-{medium,large}-v1
GYM_ID = "lerobot_cot/Maze2d-v0"


def check_cells(maze: str, start: Cell, goal: Cell) -> None:
    """Refuse an unknown maze, or a start / goal that is not a free cell of it (one line each)."""
    if maze not in MAZES:
        raise ValueError(f"maze must be one of {sorted(MAZES)}, got {maze!r}")
    grid = MAZES[maze]
    for name, cell in (("start_cell", start), ("goal_cell", goal)):
        if len(cell) != 2 or not all(isinstance(v, int) for v in cell):
            raise ValueError(f"{name} must be [row, col], got {cell!r}")
        r, c = cell
        if not (0 <= r < len(grid) and 0 <= c < len(grid[0])) or grid[r][c] == 1:
            raise ValueError(f"{name} {list(cell)} is not a free cell of the {maze} maze")
    if tuple(start) == tuple(goal):
        raise ValueError(f"start_cell and goal_cell are the same cell {list(start)}")


def parse_cell(text: str) -> tuple[int, int]:
    """``"1,8"`` (or ``"[1,8]"``) -> ``(1, 8)``: the command-line tools' ``--start-cell`` / ``--goal-cell``."""
    parts = text.strip().strip("[]()").split(",")
    if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
        raise ValueError(f"a cell is ROW,COL (two integers >= 0), got {text!r}")
    return int(parts[0]), int(parts[1])


def register_gym_id() -> None:
    """Register ``lerobot_cot/Maze2d-v0`` (idempotent; a string entry point, so nothing heavy loads)."""
    if GYM_ID not in gym.registry:
        gym.register(id=GYM_ID, entry_point="lerobot_cot.envs.maze2d.env:Maze2dEnv")
