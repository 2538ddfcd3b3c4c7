"""The equally short routes from a start cell to a goal cell, and which of them a path took. Pure numpy.

:func:`shortest_routes` enumerates every shortest 4-connected cell path (BFS distances, then each step
one cell closer) and groups paths that differ in one cell only, i.e. that cut a corner of an open 2 x 2
block either way: those are one route for a ball. Each route's *signature* is the set of its cells that
no other route uses. :meth:`RouteSet.classify` reads a continuous (x, y) path: the cells it visits
*deeply* (within :data:`DEEP` of the centre on both axes, so start noise or a ball grazing a cell border
does not count), then the route whose signature it visits, or :data:`MIXED` (several: it turned back and
took another) or :data:`NONE` (none: it never left the shared cells). Demonstrations and rollouts use
the same classifier. ``classify(xy, ignore_overshoots=True)`` drops an *overshoot* first: a visit to a
cell that the path leaves back to the cell it came from (a ball swinging past a junction into the other
route's first cell and back), so a route counts only where its cells are crossed.

Also here, from the path alone: wall contacts (the ball, radius :data:`BALL_RADIUS`, touching a wall
cell's box) and the route histogram's entropy.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from lerobot_cot.envs.pointmaze.env import cell_center_xy, free_cells, grid_distances

Cell = tuple[int, int]
NONE, MIXED = -1, -2
DEEP = 0.35  # a point visits a cell when within this of its centre on both axes (cells are 1 m)
BALL_RADIUS = 0.1  # PointMaze's ball (point.xml: particle_geom size 0.1)
# MuJoCo's soft contact (geom margin 0.002) holds a ball pressed on a wall with its centre about 0.1034 m
# from it; within 0.105 m MuJoCo reports a contact (98% of steps agree with its contact list: a test)
CONTACT_TOL = 0.005
MAX_PATHS = 10_000


def xy_to_rowcol(maze_map: list[list[int | str]], xy: np.ndarray) -> np.ndarray:
    """Fractional (row, col) of world points ``xy[..., 2]`` (cell centres at integers)."""
    rows, cols = len(maze_map), len(maze_map[0])
    xy = np.asarray(xy, dtype=np.float64)
    return np.stack([rows / 2 - xy[..., 1] - 0.5, xy[..., 0] + cols / 2 - 0.5], axis=-1)


def deep_cells(maze_map: list[list[int | str]], xy: np.ndarray, inner: float = DEEP) -> list[Cell]:
    """The cells a path visits deeply, in order, repeats of the same cell collapsed."""
    rc = xy_to_rowcol(maze_map, np.asarray(xy).reshape(-1, 2))
    cell = np.rint(rc)
    deep = np.all(np.abs(rc - cell) <= inner, axis=1)
    out: list[Cell] = []
    for r, c in cell[deep].astype(int):
        if not out or out[-1] != (r, c):
            out.append((int(r), int(c)))
    return out


def without_overshoots(cells: Sequence[Cell]) -> list[Cell]:
    """``cells`` (a :func:`deep_cells` sequence) less each visit that returns to the cell it came from;
    the first and the last cell always stay (a path may end inside a route)."""
    return [c for i, c in enumerate(cells) if i == 0 or i == len(cells) - 1 or cells[i - 1] != cells[i + 1]]


def _all_shortest_paths(maze_map: list[list[int | str]], start: Cell, goal: Cell) -> list[tuple[Cell, ...]]:
    dist = grid_distances(maze_map, goal)
    if not np.isfinite(dist[start]):
        raise ValueError(f"the goal {list(goal)} cannot be reached from {list(start)}")
    h, w = dist.shape
    paths: list[tuple[Cell, ...]] = []
    stack: list[tuple[Cell, ...]] = [(start,)]
    while stack:
        path = stack.pop()
        r, c = path[-1]
        if (r, c) == goal:
            paths.append(path)
            if len(paths) > MAX_PATHS:
                raise ValueError(f"more than {MAX_PATHS} shortest paths from {list(start)} to {list(goal)}")
            continue
        for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            n = (r + dr, c + dc)
            if 0 <= n[0] < h and 0 <= n[1] < w and dist[n] == dist[r, c] - 1:
                stack.append((*path, n))
    return sorted(paths)


def _group_corner_cuts(paths: list[tuple[Cell, ...]]) -> list[list[tuple[Cell, ...]]]:
    """Union of paths that differ in exactly one cell (the two corners of an open 2 x 2 block)."""
    parent = list(range(len(paths)))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    seen: dict[tuple, int] = {}
    for i, p in enumerate(paths):
        for k in range(1, len(p) - 1):
            key = (k, p[:k], p[k + 1 :])
            if key in seen:
                parent[find(i)] = find(seen[key])
            else:
                seen[key] = i
    groups: dict[int, list[tuple[Cell, ...]]] = {}
    for i, p in enumerate(paths):
        groups.setdefault(find(i), []).append(p)
    return sorted((sorted(g) for g in groups.values()), key=lambda g: g[0])


@dataclass(frozen=True)
class RouteSet:
    """The distinct shortest routes from ``start`` to ``goal`` and the classifier of paths among them."""

    maze_map: list[list[int | str]]
    start: Cell
    goal: Cell
    members: tuple[tuple[tuple[Cell, ...], ...], ...]  # every shortest cell path, grouped by route
    signatures: tuple[frozenset[Cell], ...]

    @property
    def n_routes(self) -> int:
        return len(self.members)

    @property
    def length(self) -> int:
        """Moves of a shortest route."""
        return len(self.members[0][0]) - 1

    @property
    def names(self) -> list[str]:
        """``"via (r, c)"``: each route by the first cell of its own along its first path."""
        return [
            "via " + next(f"({r}, {c})" for r, c in group[0] if (r, c) in sig)
            for group, sig in zip(self.members, self.signatures, strict=True)
        ]

    def classify_cells(self, cells: Iterable[Cell]) -> int:
        """The route whose own cells ``cells`` include; :data:`NONE` or :data:`MIXED` otherwise."""
        visited = {tuple(map(int, c)) for c in cells}
        hits = [k for k, sig in enumerate(self.signatures) if sig & visited]
        return hits[0] if len(hits) == 1 else (NONE if not hits else MIXED)

    def classify(self, xy: np.ndarray, ignore_overshoots: bool = False) -> int:
        """The route an (x, y) path took, from the cells it visits deeply (``ignore_overshoots``: less
        the visits it turns back from, :func:`without_overshoots`)."""
        cells = deep_cells(self.maze_map, xy)
        return self.classify_cells(without_overshoots(cells) if ignore_overshoots else cells)

    def label(self, route: int) -> str:
        """Name of a :meth:`classify` result: ``"via (r, c)"``, ``"mixed"`` or ``"none"``."""
        return {NONE: "none", MIXED: "mixed"}.get(route) or self.names[route]


def shortest_routes(maze_map: list[list[int | str]], start: Cell, goal: Cell) -> RouteSet:
    """The distinct equally short routes from ``start`` to ``goal`` (see the module docstring)."""
    start, goal = tuple(map(int, start)), tuple(map(int, goal))
    groups = _group_corner_cuts(_all_shortest_paths(maze_map, start, goal))
    cells = [frozenset(c for p in g for c in p) for g in groups]
    signatures = tuple(cells[k] - frozenset().union(*(cells[:k] + cells[k + 1 :])) for k in range(len(cells)))
    if len(groups) > 1 and not all(signatures):
        raise ValueError(
            f"a route from {list(start)} to {list(goal)} has no cell of its own; cannot classify"
        )
    return RouteSet(maze_map, start, goal, tuple(tuple(g) for g in groups), signatures)


def route_counts(routes: RouteSet, labels: Sequence[int]) -> dict[str, int]:
    """How many paths took each route, then ``mixed`` and ``none``, keyed by :meth:`RouteSet.label`."""
    keys = [*range(routes.n_routes), MIXED, NONE]
    return {routes.label(k): int(sum(1 for x in labels if x == k)) for k in keys}


def route_entropy(labels: Sequence[int], n_routes: int) -> float:
    """Entropy in bits of the split between routes, over the paths that took one (NaN if none did)."""
    counts = [sum(1 for x in labels if x == k) for k in range(n_routes)]
    total = sum(counts)
    if total == 0:
        return float("nan")
    return (
        float(-sum(c / total * math.log2(c / total) for c in counts if c)) + 0.0
    )  # one route: 0.0, not -0.0


def wall_contacts(maze_map: list[list[int | str]], xy: np.ndarray) -> tuple[int, int]:
    """(contacts, steps in contact) of an (x, y) path: a step is in contact when the ball reaches a wall
    cell's box, a contact is a run of such steps."""
    walls = np.array(
        [cell_center_xy(maze_map, rc) for rc in zip(*np.nonzero(~free_cells(maze_map)), strict=True)]
    )
    p = np.asarray(xy, dtype=np.float64).reshape(-1, 1, 2)
    gap = np.clip(np.abs(p - walls[None]) - 0.5, 0.0, None)  # per axis, outside each wall's box
    touching = (np.hypot(gap[..., 0], gap[..., 1]) <= BALL_RADIUS + CONTACT_TOL).any(axis=1)
    onsets = int(touching[0]) + int((touching[1:] & ~touching[:-1]).sum())
    return onsets, int(touching.sum())
