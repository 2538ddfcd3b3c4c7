"""D4RL's maze2d expert, in this package's own code: tabular q-iteration on the maze's cells, the greedy
plan through it, jittered waypoints and a PD controller. Pure numpy.

Sources (read for facts, not copied): D4RL ``d4rl/pointmaze/q_iteration.py`` (``q_iteration`` =
soft q-iteration with entropy weight 0), ``d4rl/pointmaze/gridcraft/grid_env.py`` (5 actions, a move
into a wall stays, reward of the current cell), ``d4rl/pointmaze/waypoint_controller.py`` (the plan, the
waypoint jitter and the gains), and Minari's port ``docs/tutorials/dataset_creation/point_maze_dataset.py``
(the same expert on gymnasium-robotics' PointMaze):

- cells are the maze's (row, col); 5 deterministic actions in D4RL's order: stay, col - 1, col + 1,
  row - 1, row + 1 (its NOOP, UP, DOWN, LEFT, RIGHT on a grid indexed (row, col)); a move into a wall or
  off the grid stays; reward 1 for being in the goal cell; 50 iterations, discount 0.99;
- the plan: from the start cell, the argmax action's next cell, at most 100 cells, until the goal;
  np.argmax takes the first of tied actions, so the stock expert always takes the same one of several
  equally short routes (their q-values tie bit-exactly: the same float operations on the same values);
- every waypoint but the goal is its cell centre shifted by -U(0, 1) * 0.2 per (row, col) axis;
- control: a = clip(10 (waypoint - pos) - 1 vel, -1, 1); the next waypoint once within 0.1 m (D4RL also
  asks for less than 0.1 m moved in the last step, which the 5 m/s velocity clip always meets).

What the paper adds, and this module exposes as ``q_noise``: Gaussian noise on the q-values, drawn once
per demonstration, so that tied routes are split between demonstrations (see :func:`noisy_q`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

Cell = tuple[int, int]

# D4RL gridcraft's action order (its ACT_DICT on a (row, col) grid): stay, UP, DOWN, LEFT, RIGHT.
MOVES: tuple[Cell, ...] = ((0, 0), (0, -1), (0, 1), (-1, 0), (1, 0))
NUM_ITERATIONS = 50
DISCOUNT = 0.99
MAX_PLAN_CELLS = 100
WAYPOINT_SHIFT = 0.2
KP, KD = 10.0, 1.0
SWITCH_RADIUS = 0.1


def transitions(maze_map: list[list[int | str]]) -> np.ndarray:
    """(H * W, 5) next-cell index of every cell (state index = row * W + col) and action."""
    free = np.array([[v != 1 for v in row] for row in maze_map], dtype=bool)
    h, w = free.shape
    nxt = np.empty((h * w, len(MOVES)), dtype=np.int64)
    for r in range(h):
        for c in range(w):
            for a, (dr, dc) in enumerate(MOVES):
                rr, cc = r + dr, c + dc
                ok = 0 <= rr < h and 0 <= cc < w and free[rr, cc]
                nxt[r * w + c, a] = rr * w + cc if ok else r * w + c
    return nxt


def q_iteration(
    maze_map: list[list[int | str]],
    goal: Cell,
    num_iterations: int = NUM_ITERATIONS,
    discount: float = DISCOUNT,
) -> np.ndarray:
    """Q of every (cell, action) after ``num_iterations`` Bellman backups: Q = R + discount * max Q(next).

    R is 1 in the goal cell (for every action there, as D4RL rewards the cell the agent is in), else 0.
    Indexing V by the next cell is D4RL's dot product with a one-hot transition row, exactly.
    """
    nxt = transitions(maze_map)
    w = len(maze_map[0])
    reward = np.zeros(nxt.shape[0])
    reward[goal[0] * w + goal[1]] = 1.0
    q = np.zeros(nxt.shape, dtype=np.float64)
    for _ in range(num_iterations):
        q = reward[:, None] + discount * q.max(axis=1)[nxt]
    return q


def noisy_q(q: np.ndarray, rng: np.random.Generator, std: float) -> np.ndarray:
    """``q`` plus Gaussian noise of ``std`` on every entry, drawn once (one draw per demonstration).

    At a cell d moves from the goal, a step closer has Q = discount * V(d - 1) and the next best action
    (stay, or a step back) Q = discount * V(d): a gap of discount ** d (0.87-0.99 on the routes here),
    while equally short moves tie by exactly 0. So any std well below that gap breaks only ties (for one
    seed, every std up to about 0.1 makes the same choices); a std near it sometimes makes a step that
    is not closer, and the noisy plan, a fixed function of the cell, then mostly loops (it stays, or
    steps back and forth) and never reaches the goal.
    """
    if std < 0:
        raise ValueError(f"q-noise std must be >= 0, got {std}")
    return q + std * rng.standard_normal(q.shape) if std > 0 else q


def greedy_plan(
    q: np.ndarray, maze_map: list[list[int | str]], start: Cell, goal: Cell, max_cells: int = MAX_PLAN_CELLS
) -> tuple[list[Cell], bool]:
    """The argmax rollout of ``q`` from ``start``: (its cells after the start, whether it reached ``goal``)."""
    nxt = transitions(maze_map)
    w = len(maze_map[0])
    s, g = start[0] * w + start[1], goal[0] * w + goal[1]
    cells: list[Cell] = []
    for _ in range(max_cells):
        s = int(nxt[s, int(np.argmax(q[s]))])
        cells.append((s // w, s % w))
        if s == g:
            return cells, True
    return cells, False


def waypoints(
    plan: list[Cell], cell_to_xy: Callable[[np.ndarray], np.ndarray], rng: np.random.Generator
) -> list[np.ndarray]:
    """World (x, y) of the plan's cells; all but the goal shifted by -U(0, 1) * 0.2 per (row, col) axis.

    The shift is D4RL's, on its (row, col) grid; ``cell_to_xy`` maps fractional (row, col) to the world
    (gymnasium-robotics' x runs with the column, y against the row), so it lands up and left there.
    """
    out = []
    for i, cell in enumerate(plan):
        rc = np.asarray(cell, dtype=np.float64)
        if i < len(plan) - 1:
            rc = rc - rng.uniform(size=2) * WAYPOINT_SHIFT
        out.append(np.asarray(cell_to_xy(rc), dtype=np.float64))
    return out


@dataclass
class WaypointController:
    """D4RL's PD waypoint follower; :meth:`act` returns the force for the current waypoint, then moves on
    to the next waypoint once within ``switch_radius`` (as D4RL orders it)."""

    points: list[np.ndarray]
    kp: float = KP
    kd: float = KD
    switch_radius: float = SWITCH_RADIUS
    index: int = 0

    def act(self, pos: np.ndarray, vel: np.ndarray) -> np.ndarray:
        target = self.points[self.index]
        action = np.clip(self.kp * (target - pos) - self.kd * vel, -1.0, 1.0)
        if self.index < len(self.points) - 1 and np.linalg.norm(pos - target) < self.switch_radius:
            self.index += 1
        return action
