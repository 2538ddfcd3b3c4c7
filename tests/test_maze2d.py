"""D4RL's maze2d mazes: q-iteration expert, routes and their classifier, env + LeRobot env config, the
demonstration generator, and an end-to-end lerobot-train / lerobot-eval --env.type=maze2d /
lerobot-cot-maze-eval --env maze2d run."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from helpers import BIN, SMALL_ARGS, offline_env, run
from lerobot_cot.envs.maze2d.expert import (
    DISCOUNT,
    MOVES,
    NUM_ITERATIONS,
    WaypointController,
    greedy_plan,
    noisy_q,
    q_iteration,
    waypoints,
)
from lerobot_cot.envs.maze2d.maps import GOALS, MAZES, STARTS, parse_cell
from lerobot_cot.envs.maze2d.routes import (
    MIXED,
    NONE,
    route_counts,
    route_entropy,
    shortest_routes,
    wall_contacts,
    xy_to_rowcol,
)
from lerobot_cot.envs.pointmaze.env import cell_center_xy, free_cells

ROOT = Path(__file__).resolve().parents[1]
# A ring around one wall cell: from (1, 1) to (3, 3) over the top-right or the bottom-left, 4 moves each.
RING = [
    [1, 1, 1, 1, 1],
    [1, 0, 0, 0, 1],
    [1, 0, 1, 0, 1],
    [1, 0, 0, 0, 1],
    [1, 1, 1, 1, 1],
]
TOP_RIGHT = [(1, 2), (1, 3), (2, 3), (3, 3)]
BOTTOM_LEFT = [(2, 1), (3, 1), (3, 2), (3, 3)]
MULTIMODAL = [("medium", (5, 1), 2, 10), ("large", (1, 1), 2, 14), ("large", (1, 8), 3, 11)]


# ---- q-iteration --------------------------------------------------------------------------------------


def test_q_iteration_values_are_the_discounted_steps_to_the_goal():
    q = q_iteration(RING, (3, 3))
    g, n = DISCOUNT, NUM_ITERATIONS
    w = len(RING[0])
    dist = {(1, 1): 4, (1, 2): 3, (2, 1): 3, (1, 3): 2, (3, 1): 2, (2, 3): 1, (3, 2): 1, (3, 3): 0}
    for (r, c), d in dist.items():
        for a, (dr, dc) in enumerate(MOVES):
            n_cell = (r + dr, c + dc)
            nd = dist.get(n_cell, d)  # a move into a wall stays
            # Q_n(s, a) = R(s) + g V_{n-1}(s'), V_k at distance d = sum_{j=d}^{k-1} g^j (0 beyond the horizon)
            expected = float(d == 0) + g * sum(g**j for j in range(nd, n - 1))
            assert q[r * w + c, a] == pytest.approx(expected, rel=1e-12), ((r, c), a)


def test_equally_short_moves_tie_exactly_and_the_stock_plan_takes_the_first():
    q = q_iteration(RING, (3, 3))
    s = 1 * 5 + 1
    down, right = MOVES.index((0, 1)), MOVES.index((1, 0))  # col + 1 -> (1, 2); row + 1 -> (2, 1)
    assert q[s, down] == q[s, right]  # bit-exact, not approximately
    assert q[s, down] > q[s, MOVES.index((0, 0))]
    plan, reached = greedy_plan(q, RING, (1, 1), (3, 3))
    assert reached and plan == TOP_RIGHT  # np.argmax: the first of D4RL's order (stay, up, down, ...)
    # the same holds on D4RL's mazes: the stock expert only ever takes one route
    for maze, start, _, _ in MULTIMODAL:
        q = q_iteration(MAZES[maze], GOALS[maze])
        plans = {
            tuple(greedy_plan(noisy_q(q, np.random.default_rng(i), 0.0), MAZES[maze], start, GOALS[maze])[0])
            for i in range(5)
        }
        assert len(plans) == 1


def test_noise_on_the_q_values_breaks_ties_by_seed_and_only_ties_when_small():
    q = q_iteration(RING, (3, 3))
    plans = {}
    for seed in range(40):
        plan, reached = greedy_plan(noisy_q(q, np.random.default_rng(seed), 0.03), RING, (1, 1), (3, 3))
        assert reached and plan in (TOP_RIGHT, BOTTOM_LEFT)  # always a shortest route
        plans[seed] = plan
        again, _ = greedy_plan(noisy_q(q, np.random.default_rng(seed), 0.03), RING, (1, 1), (3, 3))
        assert again == plan  # the seed decides
        # any small std makes the same choices for a seed: only the signs of the tie-breaking noise count
        for std in (0.001, 0.1):
            assert greedy_plan(noisy_q(q, np.random.default_rng(seed), std), RING, (1, 1), (3, 3))[0] == plan
    assert 10 <= sum(p == TOP_RIGHT for p in plans.values()) <= 30  # both routes, neither rare
    # a std near the gap between a step closer and staying (discount^d ~ 1) makes plans loop
    looped = sum(
        not greedy_plan(noisy_q(q, np.random.default_rng(s), 1.0), RING, (1, 1), (3, 3))[1] for s in range(40)
    )
    assert looped >= 5
    with pytest.raises(ValueError, match="q-noise"):
        noisy_q(q, np.random.default_rng(0), -0.1)


def test_waypoints_are_shifted_up_and_left_by_at_most_0_2_except_the_goal():
    def to_xy(rc):
        return cell_center_xy(RING, rc)

    rng = np.random.default_rng(0)
    for _ in range(20):
        pts = waypoints(TOP_RIGHT, to_xy, rng)
        np.testing.assert_array_equal(pts[-1], to_xy(np.array(TOP_RIGHT[-1], dtype=float)))
        for cell, p in zip(TOP_RIGHT[:-1], pts[:-1], strict=True):
            shift = p - to_xy(np.array(cell, dtype=float))
            # D4RL's -U(0, 1) * 0.2 on (row, col): x (the column) decreases, y (against the row) increases
            assert -0.2 <= shift[0] <= 0 and 0 <= shift[1] <= 0.2 and np.abs(shift).min() > 0


def test_controller_is_d4rls_pd_law_and_moves_on_within_0_1():
    c = WaypointController([np.array([1.0, 0.0]), np.array([2.0, 0.0])])
    np.testing.assert_allclose(
        c.act(np.array([0.95, 0.0]), np.array([0.2, -0.3])), [0.3, 0.3]
    )  # 10 * 0.05 - 0.2
    assert c.index == 1  # 0.05 from the first waypoint: the next step goes for the second
    np.testing.assert_array_equal(c.act(np.array([0.0, 0.0]), np.zeros(2)), [1.0, 0.0])  # clipped
    assert c.index == 1  # the last waypoint stays


# ---- routes and the classifier ---------------------------------------------------------------------------


@pytest.mark.parametrize(("maze", "start", "n_routes", "moves"), MULTIMODAL)
def test_the_multimodal_starts_have_their_distinct_equally_short_routes(maze, start, n_routes, moves):
    assert start in STARTS[maze]
    routes = shortest_routes(MAZES[maze], start, GOALS[maze])
    assert (routes.n_routes, routes.length) == (n_routes, moves)
    assert all(len(group) == 1 for group in routes.members)  # no corner cuts to merge on these
    for group, sig in zip(routes.members, routes.signatures, strict=True):
        assert sig and sig <= set(group[0]) and start not in sig and GOALS[maze] not in sig


def test_routes_merge_paths_that_cut_a_corner_of_an_open_block():
    open_block = [[1, 1, 1, 1], [1, 0, 0, 1], [1, 0, 0, 1], [1, 1, 1, 1]]
    routes = shortest_routes(open_block, (1, 1), (2, 2))
    assert routes.n_routes == 1 and len(routes.members[0]) == 2
    ring = shortest_routes(RING, (1, 1), (3, 3))
    assert ring.n_routes == 2 and [list(g[0][1:]) for g in ring.members] == [TOP_RIGHT, BOTTOM_LEFT]
    with pytest.raises(ValueError, match="cannot be reached"):
        shortest_routes([[1, 1, 1], [1, 0, 1], [1, 1, 1], [1, 0, 1], [1, 1, 1]], (1, 1), (3, 1))


def _xy_of(maze_map, cells, per_cell=25, jitter=0.0, seed=0):
    """A dense (x, y) path through cell centres, with uniform jitter."""
    centres = np.array([cell_center_xy(maze_map, c) for c in cells])
    t = np.linspace(0, len(cells) - 1, per_cell * (len(cells) - 1) + 1)
    xy = np.stack([np.interp(t, np.arange(len(cells)), centres[:, i]) for i in range(2)], axis=1)
    return xy + np.random.default_rng(seed).uniform(-jitter, jitter, xy.shape)


def test_the_classifier_reads_hand_made_paths_by_the_cells_they_visit():
    maze, start = "large", (1, 8)
    routes = shortest_routes(MAZES[maze], start, GOALS[maze])
    m = routes.maze_map
    for k, group in enumerate(routes.members):
        assert routes.classify(_xy_of(m, group[0], jitter=0.15, seed=k)) == k  # noisy, still the route
        assert routes.classify_cells(group[0]) == k
        assert routes.classify(_xy_of(m, group[0][:3])) == k  # a path that stopped early on it
    a, b = routes.members[0][0], routes.members[1][0]
    there_and_back = [*a[:3], *a[1::-1], *b[1:]]  # onto route 0, back to the start, then route 1
    assert routes.classify(_xy_of(m, there_and_back)) == MIXED
    at_start = cell_center_xy(m, start) + np.random.default_rng(0).uniform(-0.25, 0.25, (50, 2))
    assert routes.classify(at_start) == NONE  # start noise never leaves the start cell
    # grazing another route's first cell (just across its border, 0.45 from its centre) is no visit
    other = routes.members[2][0][1]
    graze = cell_center_xy(m, start) + 0.55 * (cell_center_xy(m, other) - cell_center_xy(m, start))
    path = np.concatenate([_xy_of(m, a[:1] + a[:1]), graze[None], _xy_of(m, a)])
    assert routes.classify(path) == 0
    assert (
        routes.label(0).startswith("via (")
        and routes.label(MIXED) == "mixed"
        and routes.label(NONE) == "none"
    )
    counts = route_counts(routes, [0, 0, 1, MIXED, NONE, NONE])
    assert list(counts.values()) == [2, 1, 0, 1, 2] and list(counts)[-2:] == ["mixed", "none"]


def test_an_overshoot_into_the_other_routes_cell_and_back_is_mixed_unless_overshoots_are_ignored():
    from lerobot_cot.envs.maze2d.routes import without_overshoots

    maze, start = "large", (1, 1)
    routes = shortest_routes(MAZES[maze], start, GOALS[maze])
    m = routes.maze_map
    a, b = routes.members[0][0], routes.members[1][0]  # via (1, 2) and via (2, 1); they join at (3, 4)
    j = b.index((3, 4))
    assert (2, 4) in routes.signatures[0] and a[a.index((3, 4)) - 1] == (2, 4)
    # on route b to the junction, a swing north into route a's (2, 4) and back, then on
    swing = [*b[: j + 1], (2, 4), *b[j:]]
    assert routes.classify(_xy_of(m, swing)) == MIXED
    assert routes.classify(_xy_of(m, swing), ignore_overshoots=True) == 1
    # two cells into route a and back is more than an overshoot: mixed either way
    detour = [*b[:2], *b[:1], *a[1:3], *a[1::-1], *b[1:]]
    assert routes.classify(_xy_of(m, detour), ignore_overshoots=True) == MIXED
    # a path that ends inside the other route's cell keeps it (no return seen)
    assert routes.classify(_xy_of(m, [*b[: j + 1], (2, 4)]), ignore_overshoots=True) == MIXED
    for k, group in enumerate(routes.members):  # a clean path is its route either way
        assert routes.classify(_xy_of(m, group[0], jitter=0.15, seed=k), ignore_overshoots=True) == k
    assert without_overshoots([(0, 0), (0, 1), (0, 0), (1, 0)]) == [(0, 0), (0, 0), (1, 0)]
    assert without_overshoots([(0, 0), (0, 1)]) == [(0, 0), (0, 1)]


def test_route_entropy_in_bits():
    assert route_entropy([0, 1, 0, 1], 2) == pytest.approx(1.0)
    assert route_entropy([0, 1, 2], 3) == pytest.approx(math.log2(3))
    assert route_entropy([1, 1, MIXED, NONE], 2) == 0.0  # only routes count
    assert math.isnan(route_entropy([NONE], 2))


def test_wall_contacts_from_the_path():
    m = MAZES["medium"]
    c = cell_center_xy(m, (5, 1))  # walls left (5, 0) and right (5, 2) of it
    free = np.stack([np.full(30, c[0]), np.linspace(c[1] - 0.2, c[1] + 0.2, 30)], axis=1)
    assert wall_contacts(m, free) == (0, 0)
    touching = c + np.array([0.5 - 0.1, 0.0])  # the ball's surface on the right wall's face
    path = np.concatenate(
        [free[:5], np.repeat(touching[None], 4, 0), free[:5], np.repeat(touching[None], 2, 0)]
    )
    assert wall_contacts(m, path) == (2, 6)
    np.testing.assert_allclose(xy_to_rowcol(m, c), (5, 1))


def test_wall_contacts_from_the_path_agree_with_mujocos_contacts():
    mujoco = pytest.importorskip("mujoco")
    from lerobot_cot.envs.maze2d.env import Maze2dEnv
    from lerobot_cot.envs.maze2d.routes import BALL_RADIUS, CONTACT_TOL

    env = Maze2dEnv("medium", render_mode=None)
    env.reset(seed=0)
    model, data = env._maze.point_env.model, env._maze.point_env.data
    ball, ground = (
        mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, g) for g in ("particle_geom", "ground")
    )
    rng = np.random.default_rng(0)
    xy, touching = [], []
    for t in range(600):  # into the wall on the left, then up into the one above, then at random
        action = [-1.0, 0.0] if t < 100 else [0.0, 1.0] if t < 200 else rng.uniform(-1, 1, 2)
        obs, *_ = env.step(np.asarray(action))
        mujoco.mj_forward(model, data)  # the contacts of the position just reached
        xy.append(obs["agent_pos"][:2])
        touching.append(
            any(
                ball in (c.geom1, c.geom2) and ground not in (c.geom1, c.geom2)
                for c in data.contact[: data.ncon]
            )
        )
    env.close()
    walls = [
        cell_center_xy(env.maze_map, rc) for rc in zip(*np.nonzero(~free_cells(env.maze_map)), strict=True)
    ]
    gap = np.clip(np.abs(np.array(xy)[:, None] - np.array(walls)[None]) - 0.5, 0, None)
    geometric = np.hypot(gap[..., 0], gap[..., 1]).min(axis=1) <= BALL_RADIUS + CONTACT_TOL
    touching = np.array(touching)
    assert touching.sum() > 100 and np.mean(geometric == touching) > 0.95
    assert wall_contacts(env.maze_map, np.array(xy))[1] == geometric.sum()


# ---- env and LeRobot env config ----------------------------------------------------------------------------


def test_the_maps_are_gymnasium_robotics_and_the_cells_d4rls():
    maps = pytest.importorskip("gymnasium_robotics.envs.maze.maps")
    assert MAZES["medium"] == maps.MEDIUM_MAZE and MAZES["large"] == maps.LARGE_MAZE
    assert GOALS == {"medium": (6, 6), "large": (7, 9)}
    assert parse_cell("1,8") == parse_cell("[1, 8]") == (1, 8)
    with pytest.raises(ValueError, match="ROW,COL"):
        parse_cell("1")


def test_env_config_builds_the_env_lerobot_eval_uses():
    from lerobot.envs.factory import make_env, make_env_config
    from lerobot.envs.utils import close_envs

    assert (
        make_env_config("maze2d").max_steps == 600
        and make_env_config("maze2d", maze="large").max_steps == 800
    )
    cfg = make_env_config("maze2d", maze="large", start_cell=(1, 8), episode_length=30)
    envs = make_env(cfg, n_envs=2)
    env = envs["maze2d"][0]
    try:
        obs, _ = env.reset(seed=[3, 4])
        u = env.envs[0].unwrapped
        assert (u.start_cell, u.goal_cell) == ((1, 8), (7, 9))
        start = u.cell_xy((1, 8))
        for s in obs["agent_pos"]:  # (x, y, vx, vy): at rest, within PointMaze's 0.25 of the start centre
            assert np.all(np.abs(s[:2] - start) <= 0.25) and np.all(s[2:] == 0)
        assert not np.allclose(obs["agent_pos"][0], obs["agent_pos"][1])  # the seeds differ
        np.testing.assert_allclose(u.goal_xy, cell_center_xy(MAZES["large"], (7, 9)))  # the goal is exact
        # x runs with the column: pushing +x from (1, 8) goes to (1, 9) (free), -y to (2, 8)
        for _ in range(25):
            obs, reward, term, trunc, info = env.step(np.array([[1.0, 0.0], [0.0, -1.0]], dtype=np.float32))
        assert u.cell_of(obs["agent_pos"][0, :2]) == (1, 9) and env.envs[1].unwrapped.cell_of(
            obs["agent_pos"][1, :2]
        ) == (2, 8)
        assert not info["is_success"].any() and reward.sum() == 0
        frame = env.call("render")[0]
        assert frame.shape == (9 * 32, 12 * 32, 3) and frame.dtype == np.uint8
        for _ in range(5):
            assert not trunc.any()
            obs, reward, term, trunc, info = env.step(np.zeros((2, 2), dtype=np.float32))
        assert trunc.all()  # at episode_length = 30 steps
    finally:
        close_envs(envs)
    for bad, match in (
        ({"maze": "umaze"}, "env.maze"),
        ({"start_cell": (0, 0)}, "start_cell"),
        ({"goal_cell": (5, 1)}, "same cell"),
        ({"start_noise": 0.5}, "start_noise"),
    ):
        with pytest.raises(ValueError, match=match):
            make_env_config("maze2d", **bad)


def test_success_is_within_0_45_m_of_the_goal_and_the_state_is_x_y_vx_vy():
    from lerobot_cot.envs.maze2d.env import Maze2dEnv

    env = Maze2dEnv("medium", render_mode=None)
    try:
        env.reset(seed=0)
        point = env._maze.point_env
        (r, c), goal = env.goal_cell, env.goal_xy
        # towards a free neighbour of the goal cell, so a ball placed there touches no wall
        step = next(np.array(d) for d in ((0, 1), (0, -1), (1, 0), (-1, 0)) if MAZES["medium"][r + d[0]][c + d[1]] == 0)
        away = env.cell_xy((r + step[0], c + step[1])) - goal  # a unit vector: a cell is 1 m
        for dist, inside in ((0.43, True), (0.47, False)):  # PointMaze's own 0.45 m
            point.set_state(np.r_[goal + dist * away, point.data.qpos[2:]], np.zeros_like(point.data.qvel))
            obs, reward, term, _, info = env.step(np.zeros(2))
            assert np.linalg.norm(obs["agent_pos"][:2] - goal) == pytest.approx(dist, abs=1e-3)
            assert (info["is_success"], term, reward) == (inside, inside, float(inside))
        # the recorded state is (x, y, vx, vy): a ball moving +x at 1 m/s and -y at 2 m/s
        start = goal + 0.3 * away
        point.set_state(np.r_[start, point.data.qpos[2:]], np.r_[1.0, -2.0, point.data.qvel[2:]])
        obs, *_ = env.step(np.zeros(2))
        x, y, vx, vy = obs["agent_pos"]
        assert 0.5 < vx < 1.0 and -2.0 < vy < -1.0  # damped, not swapped
        assert x > start[0] and y < start[1]
    finally:
        env.close()


@pytest.mark.parametrize("env_type", ["maze2d", "pointmaze"])
def test_environment_state_is_a_copy_of_the_state_under_lerobots_env_key(env_type):
    from lerobot.configs.types import FeatureType
    from lerobot.envs.factory import make_env_config
    from lerobot.utils.constants import OBS_ENV_STATE

    from lerobot_cot.envs.maze2d.env import Maze2dEnv
    from lerobot_cot.envs.pointmaze.env import PointMazeRoutesEnv

    def make(**kw):
        return Maze2dEnv("medium", render_mode=None, **kw) if env_type == "maze2d" else PointMazeRoutesEnv(render_mode=None, **kw)

    plain, copy = make_env_config(env_type), make_env_config(env_type, environment_state=True)
    assert "environment_state" not in plain.features and "environment_state" not in plain.features_map
    assert copy.features["environment_state"].type is FeatureType.ENV and copy.features["environment_state"].shape == (4,)
    assert copy.features_map["environment_state"] == OBS_ENV_STATE and copy.gym_kwargs["environment_state"] is True
    env = make(environment_state=True)
    try:
        obs, _ = env.reset(seed=1)
        assert set(obs) == set(env.observation_space.spaces) == {"agent_pos", "environment_state"}
        for _ in range(3):
            np.testing.assert_array_equal(obs["environment_state"], obs["agent_pos"])
            obs["environment_state"][0] += 1.0  # a copy: changing it leaves the state alone
            assert obs["agent_pos"][0] != obs["environment_state"][0]
            obs, *_ = env.step(np.array([0.5, -0.5]))
    finally:
        env.close()
    assert set(make().reset(seed=1)[0]) == {"agent_pos"}


@pytest.mark.slow
def test_plugin_import_registers_maze2d_without_loading_mujoco():
    code = (
        "import sys, gymnasium as gym, lerobot_policy_cot\n"
        "from lerobot.envs.configs import EnvConfig\n"
        "from lerobot.envs.factory import make_env_config\n"
        "assert EnvConfig.get_choice_class('maze2d').__name__ == 'Maze2dEnvConfig'\n"
        "print(any(m in sys.modules for m in ('mujoco', 'gymnasium_robotics', 'scipy', 'matplotlib')), 'lerobot_cot/Maze2d-v0' in gym.registry)\n"
        "cfg = make_env_config('maze2d', maze='large', start_cell=[1, 8])\n"
        "print('mujoco' in sys.modules, cfg.gym_id in gym.registry)\n"
        "env = gym.make(cfg.gym_id, **cfg.gym_kwargs)\n"
        "print('mujoco' in sys.modules, env.reset(seed=0)[0]['agent_pos'].shape)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout.split("\n")
    assert out[:3] == ["False False", "False True", "True (4,)"], out


# ---- the expert in the env, and the demonstrations ---------------------------------------------------------


@pytest.mark.parametrize(("maze", "start", "n_routes", "moves"), MULTIMODAL)
def test_the_expert_reaches_the_goal_from_each_start_on_the_route_it_planned(maze, start, n_routes, moves):
    from lerobot_cot.envs.maze2d.demos import ExpertParams, run_expert_episode
    from lerobot_cot.envs.maze2d.env import Maze2dEnv
    from lerobot_cot.envs.maze2d.maps import EPISODE_LENGTH

    env = Maze2dEnv(maze, start, render_mode=None)
    routes = shortest_routes(env.maze_map, start, GOALS[maze])
    q = q_iteration(env.maze_map, GOALS[maze])
    rng = np.random.default_rng(0)
    seen = set()
    for q_noise in (0.0, *[0.03] * 5):
        ep = run_expert_episode(env, q, routes, rng, ExpertParams(q_noise=q_noise), EPISODE_LENGTH[maze])
        assert ep["success"] and len(ep["actions"]) < EPISODE_LENGTH[maze]
        assert len(ep["plan"]) == moves and ep["route"] == ep["plan_route"] >= 0  # drove the route it planned
        assert np.abs(ep["actions"]).max() <= 1.0
        seen.add(ep["route"])
    env.close()
    assert len(seen) >= 2  # the noisy expert does not stick to one route


def test_the_q_noise_sweep_prints_the_split_and_the_loops(capsys):
    from lerobot_cot.envs.maze2d.demos import run as demos_tool

    demos_tool(["--maze=medium", "--episodes=4", "--seed=0", "--q-noise-sweep=0,1"])
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| medium")]
    # the stock expert: one route, every time; noise of std 1 (about the q gap) makes plans loop
    assert rows[0] == "| medium | (5, 1) | 0 | 4 | via (4, 1) 4, via (6, 1) 0 | 0.000 | 0 | 0 | 0 |"
    assert rows[1].startswith("| medium | (5, 1) | 1 | 4 |") and rows[1].endswith("| 0 | 4 | 0 |")


def test_the_demo_tool_refuses_a_wall_cell_in_one_line(tmp_path, capsys):
    from lerobot_cot.envs.maze2d.demos import main

    with pytest.raises(SystemExit) as e:
        main([str(tmp_path / "d"), "--maze=large", "--start-cell=0,0"])
    assert e.value.code == 2 and not (tmp_path / "d").exists()
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["lerobot-cot-maze2d-demos: error: start_cell [0, 0] is not a free cell of the large maze"]


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("maze2d")
    env = offline_env(tmp)
    out = run(
        [str(BIN / "lerobot-cot-maze2d-demos"), str(tmp / "demos"), "--episodes=6", "--seed=2", "--plot"], env
    )
    return tmp, env, out


@pytest.fixture(scope="module")
def envstate_demos(demos):
    """The first 3 of ``demos``' episodes (same seed), written with the state's environment_state copy."""
    tmp, env, _ = demos
    run([str(BIN / "lerobot-cot-maze2d-demos"), str(tmp / "demos_env"), "--episodes=3", "--seed=2", "--environment-state"], env)
    return tmp / "demos_env"


@pytest.mark.slow
def test_demonstrations_store_print_and_plot_each_route(demos):
    from lerobot.datasets import LeRobotDataset

    from lerobot_cot.eval.plots import episodes_xy

    tmp, _, out = demos
    meta = json.loads((tmp / "demos" / "maze_demos.json").read_text())
    assert (meta["maze"], meta["start_cell"], meta["goal_cell"]) == ("medium", [5, 1], [6, 6])
    routes = shortest_routes(MAZES["medium"], (5, 1), (6, 6))
    labels = [e["route"] for e in meta["episodes"]]
    assert f"route of each episode: {' '.join(map(str, labels))}" in out
    assert meta["route_counts"] == route_counts(routes, labels) and sum(meta["route_counts"].values()) == 6
    assert meta["route_entropy_bits"] == pytest.approx(route_entropy(labels, 2))
    ds = LeRobotDataset("local/maze2d_medium", root=tmp / "demos")
    assert ds.meta.total_episodes == 6 and ds.meta.fps == 100
    for xy, e in zip(episodes_xy(tmp / "demos"), meta["episodes"], strict=True):
        assert routes.classify(xy) == e["route"] >= 0  # stored = what the path shows
        assert e["route_name"] == routes.names[e["route"]]
        assert (
            len(xy) == e["length"] and np.linalg.norm(xy[-1] - cell_center_xy(MAZES["medium"], (6, 6))) < 0.6
        )
    assert (tmp / "demos" / "demos.png").stat().st_size > 5000


@pytest.mark.slow
def test_demonstrations_are_deterministic_by_seed(demos, tmp_path):
    from lerobot_cot.envs.maze2d.demos import generate
    from lerobot_cot.eval.plots import episodes_xy

    tmp, _, _ = demos
    _, meta = generate(tmp_path / "again", num_episodes=3, seed=2)
    _, other = generate(tmp_path / "other", num_episodes=3, seed=3)
    first = json.loads((tmp / "demos" / "maze_demos.json").read_text())
    assert meta["episodes"] == first["episodes"][:3]
    for a, b in zip(episodes_xy(tmp_path / "again"), episodes_xy(tmp / "demos")[:3], strict=True):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(episodes_xy(tmp_path / "other")[0], episodes_xy(tmp / "demos")[0])
    assert other["episodes"] != meta["episodes"]
    with pytest.raises(FileExistsError):
        generate(tmp_path / "again", num_episodes=1)


@pytest.mark.slow
def test_environment_state_demonstrations_are_the_same_episodes_with_the_copy(demos, envstate_demos):
    from lerobot.datasets import LeRobotDataset

    from lerobot_cot.eval.plots import episodes_xy

    tmp, _, _ = demos
    meta = json.loads((envstate_demos / "maze_demos.json").read_text())
    assert meta["episodes"] == json.loads((tmp / "demos" / "maze_demos.json").read_text())["episodes"][:3]
    for a, b in zip(episodes_xy(envstate_demos), episodes_xy(tmp / "demos")[:3], strict=True):
        np.testing.assert_array_equal(a, b)
    ds = LeRobotDataset("local/maze2d_medium", root=envstate_demos)
    assert ds.meta.features["observation.environment_state"]["shape"] == (4,)
    columns = ds.hf_dataset.with_format("numpy", columns=["observation.state", "observation.environment_state"])[:]
    np.testing.assert_array_equal(columns["observation.environment_state"], columns["observation.state"])
    plain = LeRobotDataset("local/maze2d_medium", root=tmp / "demos")
    assert "observation.environment_state" not in plain.meta.features  # the flows' demonstrations are unchanged


# ---- maze-eval's route metrics, and end to end ----------------------------------------------------------------


def test_route_metrics_of_hand_made_rollouts():
    from lerobot.envs.factory import make_env_config

    from lerobot_cot.eval.maze_eval import maze2d_routes, route_metrics

    routes = maze2d_routes(make_env_config("maze2d", maze="large", start_cell=(1, 8)))
    m = routes.maze_map
    paths = [_xy_of(m, routes.members[k][0], jitter=0.1, seed=i) for i, k in enumerate((0, 0, 2, 2))]
    first = [p[:30] for p in paths]  # 30 steps of 25 per cell: into the first cell of the route
    r = route_metrics(routes, paths, first)
    assert r["route_labels"] == [0, 0, 2, 2] and r["routes_used"] == 2
    assert r["route_entropy_bits"] == pytest.approx(1.0)
    assert list(r["route_counts"].values()) == [2, 0, 2, 0, 0]
    assert r["first_chunk_route_labels"] == [0, 0, 2, 2]
    assert "successful_route_counts" not in r
    won = route_metrics(routes, paths, first, np.array([True, False, False, True]))  # one of each route
    assert list(won["successful_route_counts"].values()) == [1, 0, 1, 0, 0]
    assert won["route_counts"] == r["route_counts"]  # the all-rollouts histogram is unchanged
    won = route_metrics(routes, paths, first, np.array([True, True, False, True]))
    assert list(won["successful_route_counts"].values()) == [2, 0, 1, 0, 0]
    assert won["successful_route_entropy_bits"] == pytest.approx(0.9183, abs=1e-4)  # 2/3, 1/3
    assert r["wall_contacts"] == 0.0  # through the cell centres, 0.1 of jitter: never at a wall
    stuck = [np.repeat(cell_center_xy(m, (1, 8))[None] + [0.0, 0.4], 10, 0)]  # held against the wall above
    assert route_metrics(routes, stuck, stuck)["wall_contacts"] == 1.0


def test_maze_eval_takes_the_env_from_the_checkpoint_and_refuses_other_demos(tmp_path):
    from lerobot.envs.factory import make_env_config

    from lerobot_cot.eval.maze_eval import demo_reference, run, trained_env

    def checkpoint(name, env):
        (tmp_path / name).mkdir()
        (tmp_path / name / "train_config.json").write_text(json.dumps({"env": env}))
        return tmp_path / name

    large = checkpoint("large", {"type": "maze2d", "maze": "large", "start_cell": [1, 8], "goal_cell": None})
    assert trained_env(large) == ("maze2d", {"maze": "large", "start_cell": [1, 8]})
    assert trained_env(checkpoint("pm", {"type": "pointmaze", "task": "PointMazeTwoRoutes-v0"})) == (
        "pointmaze",
        {},
    )
    assert (
        trained_env(checkpoint("pusht", {"type": "pusht"})) is None and trained_env(tmp_path / "none") is None
    )
    with pytest.raises(SystemExit):  # maze2d's options on a pointmaze evaluation
        run([str(tmp_path / "pm"), f"--out={tmp_path / 'o'}", "--maze=large"])
    with pytest.raises(SystemExit):  # checkpoints of two envs in one report
        run([str(large), str(tmp_path / "pm"), f"--out={tmp_path / 'o'}"])
    (tmp_path / "demos").mkdir()
    demo = {"maze": "medium", "start_cell": [5, 1], "goal_cell": [6, 6], "route_counts": {"via (4, 1)": 1}}
    (tmp_path / "demos" / "maze_demos.json").write_text(
        json.dumps({**demo, "route_entropy_bits": 0, "episodes": [{}]})
    )
    with pytest.raises(
        ValueError, match=r"--demos .* are of maze medium \[5, 1\] -> \[6, 6\], the env is large"
    ):
        demo_reference(tmp_path / "demos", make_env_config("maze2d", maze="large"))


@pytest.fixture(scope="module")
def trained(demos):
    """A 2-step tiny policy trained with lerobot-train on the demonstrations (--env.type=maze2d)."""
    tmp, env, _ = demos
    run(
        [
            str(BIN / "lerobot-train"),
            f"--config_path={ROOT / 'configs' / 'maze2d_cot.json'}",
            "--dataset.repo_id=local/maze2d_medium",
            f"--dataset.root={tmp / 'demos'}",
            f"--output_dir={tmp / 'train'}",
            "--steps=2",
            "--save_freq=2",
            "--log_freq=1",
            "--batch_size=8",
            *SMALL_ARGS,
            "--policy.num_clusters=4",
        ],
        env,
    )
    return tmp / "train" / "checkpoints" / "last" / "pretrained_model"


@pytest.mark.slow
@pytest.mark.e2e
def test_train_then_lerobot_eval_on_maze2d(demos, trained):
    tmp, env, _ = demos
    assert json.loads((trained / "train_config.json").read_text())["env"]["type"] == "maze2d"
    run(
        [
            str(BIN / "lerobot-eval"),
            f"--policy.path={trained}",
            "--env.type=maze2d",
            "--env.episode_length=60",
            "--eval.n_episodes=2",
            "--eval.batch_size=2",
            f"--output_dir={tmp / 'eval'}",
            "--policy.num_inference_steps=1",
        ],
        env,
    )
    overall = json.loads((tmp / "eval" / "eval_info.json").read_text())["overall"]
    assert overall["n_episodes"] == 2 and overall["pc_success"] == 0.0  # 60 steps cannot reach the goal
    assert list((tmp / "eval").glob("videos/**/*.mp4"))  # the numpy render, as pointmaze's


@pytest.mark.slow
@pytest.mark.e2e
def test_maze_eval_on_maze2d_reports_routes_with_the_demos_classifier(demos, trained):
    tmp, env, _ = demos
    run(
        [
            str(BIN / "lerobot-cot-maze-eval"), str(trained), f"--out={tmp / 'me'}", "--labels=tiny",
            "--grid=euler:1,euler:2", "--rollouts=3", "--batch-size=3", "--episode-length=60",
            f"--demos={tmp / 'demos'}",  # no --env: the checkpoint's train_config.json says maze2d
        ],
        env,
    )  # fmt: skip
    rep = json.loads((tmp / "me" / "maze_eval.json").read_text())["checkpoints"][0]
    assert (rep["env"], rep["maze"], rep["start_cell"], rep["goal_cell"]) == (
        "maze2d",
        "medium",
        [5, 1],
        [6, 6],
    )
    demo_meta = json.loads((tmp / "demos" / "maze_demos.json").read_text())
    assert rep["demonstrations"]["route_counts"] == demo_meta["route_counts"]
    routes = shortest_routes(MAZES["medium"], (5, 1), (6, 6))
    paths = np.load(tmp / "me" / "maze_paths.npz")
    # every rollout of every setting starts at one point (the eval seed's): only the policy's noise differs
    starts = np.stack([paths[k][0] for k in paths.files])
    assert len(starts) == 6 and np.all(starts == starts[0])
    for r in rep["results"]:
        mine = [paths[f"tiny/euler {r['nfe_setting']}/{i}"] for i in range(3)]
        assert r["route_labels"] == [routes.classify(p) for p in mine]  # the classifier of the demos
        assert r["first_chunk_route_labels"] == [routes.classify(p[:51]) for p in mine]
        assert sum(r["route_counts"].values()) == 3 and r["routes_used"] == len(
            {x for x in r["route_labels"] if x >= 0}
        )
        assert r["wall_contacts"] == pytest.approx(
            np.mean([wall_contacts(MAZES["medium"], p)[0] for p in mine])
        )
    md = (tmp / "me" / "maze_eval.md").read_text()
    assert "| tiny | euler 2 | 3 |" in md and "Routes, medium (5, 1) -> (6, 6)" in md
    assert (tmp / "me" / "maze_eval.png").stat().st_size > 5000 and (
        tmp / "me" / "maze_first_chunk.png"
    ).stat().st_size > 5000
