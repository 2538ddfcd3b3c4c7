"""D4RL-expert demonstrations of a maze2d maze, written as a LeRobotDataset, with the route each took.

``lerobot-cot-maze2d-demos OUT_DIR --maze medium --episodes 100 --seed 0 --plot`` runs, per episode, the
expert of :mod:`lerobot_cot.envs.maze2d.expert` (D4RL's q-iteration plan through jittered waypoints and
its PD controller) with fresh Gaussian noise of std ``--q-noise`` on the q-values, so that equally short
routes are split between episodes. Episodes end when the ball reaches the goal; an episode whose plan
loops (never reaches the goal within 100 cells) or that does not reach the goal within the step limit
is redrawn, and counted. Each episode's route (:mod:`lerobot_cot.envs.maze2d.routes`, from the cells its
path visits) is printed, stored in ``OUT_DIR/maze_demos.json`` and drawn in ``OUT_DIR/demos.png``.
The features are ``pointmaze``'s: ``observation.state`` = (x, y, vx, vy), ``action`` = the 2-D force,
``next.reward`` / ``next.success`` / ``next.done``; ``--environment-state`` also writes the state as
``observation.environment_state`` (a copy, as ``--env.environment_state=true`` observes it), for
LeRobot's ACT and Diffusion Policy, which refuse inputs with neither an image nor an environment state.
The episodes are the same with or without it.

``--q-noise-sweep 0,0.01,0.1`` writes nothing: it prints, per std, how ``--episodes`` draws of the expert
split between the routes, and how many plans looped or were longer than the shortest routes.

It needs no network; the same seed writes the same demonstrations.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lerobot_cot.cli import make_parser, one_line_errors
from lerobot_cot.core.io import json_safe
from lerobot_cot.envs.maze2d.env import Maze2dEnv
from lerobot_cot.envs.maze2d.expert import WaypointController, greedy_plan, noisy_q, q_iteration, waypoints
from lerobot_cot.envs.maze2d.maps import EPISODE_LENGTH, GOALS, MAZES, STARTS, parse_cell
from lerobot_cot.envs.maze2d.routes import (
    RouteSet,
    route_counts,
    route_entropy,
    shortest_routes,
    wall_contacts,
)
from lerobot_cot.envs.pointmaze.demos import add_episode, maze_features
from lerobot_cot.envs.pointmaze.env import FPS

# Measured with --q-noise-sweep, 100 draws per std and start (seed 0): every std from 0.01 to 0.1 made
# the same route choices (only ties are broken; 51/49, 59/41, 24/36/40), none looped; 0.3 looped 26-39%
# of plans, 0.5 83-93%. 0.03 sits well inside the safe band; 1000 draws (seed 1) split 524/476,
# 500/500 and 325/352/323.
DEFAULT_Q_NOISE = 0.03


@dataclass
class ExpertParams:
    """The expert's knobs beyond D4RL's fixed ones (gains, radius, shift: see :mod:`.expert`)."""

    q_noise: float = DEFAULT_Q_NOISE  # std of the Gaussian noise on the q-values, one draw per episode
    action_noise: float = 0.0  # std of Gaussian noise on the force before clipping (D4RL's --noisy: 0.5)

    def __post_init__(self) -> None:
        if self.q_noise < 0 or self.action_noise < 0:
            raise ValueError(
                f"q_noise and action_noise must be >= 0, got {self.q_noise}, {self.action_noise}"
            )


def run_expert_episode(
    env: Maze2dEnv,
    q: np.ndarray,
    routes: RouteSet,
    rng: np.random.Generator,
    params: ExpertParams,
    max_steps: int,
) -> dict:
    """One episode of the noisy expert from a fresh reset; the plan alone when it loops (nothing is run)."""
    obs, _ = env.reset(seed=int(rng.integers(2**31)))
    pos = obs["agent_pos"][:2]
    plan, reached = greedy_plan(
        noisy_q(q, rng, params.q_noise), env.maze_map, env.cell_of(pos), env.goal_cell
    )
    out: dict[str, Any] = {"plan": plan, "plan_loops": not reached, "success": False}
    if not reached:
        return out
    controller = WaypointController(waypoints(plan, env.cell_xy, rng))
    states, actions, rewards, successes = [], [], [], []
    for _ in range(max_steps):
        s = obs["agent_pos"]
        action = controller.act(s[:2], s[2:4])
        if params.action_noise > 0:
            action = np.clip(action + params.action_noise * rng.standard_normal(2), -1.0, 1.0)
        states.append(s.astype(np.float32))
        actions.append(action.astype(np.float32))
        obs, reward, terminated, truncated, info = env.step(action)
        rewards.append(float(reward))
        successes.append(bool(info["is_success"]))
        if terminated or truncated:
            break
    xy = np.stack(states)[:, :2].astype(np.float64)
    out.update(
        states=np.stack(states),
        actions=np.stack(actions),
        rewards=np.asarray(rewards, dtype=np.float32),
        successes=np.asarray(successes, dtype=bool),
        success=bool(successes[-1]),
        route=routes.classify(xy),
        plan_route=routes.classify_cells(plan),
        longer=len(plan) > routes.length,
        wall_contacts=wall_contacts(env.maze_map, xy)[0],
    )
    return out


def resolve_cells(
    maze: str, start: tuple[int, int] | None, goal: tuple[int, int] | None
) -> tuple[tuple, tuple]:
    """The start / goal cells, with the maze's defaults for those not given."""
    if maze not in MAZES:
        raise ValueError(f"--maze must be one of {sorted(MAZES)}, got {maze!r}")
    return tuple(start) if start else STARTS[maze][0], tuple(goal) if goal else GOALS[maze]


def route_split(
    maze: str,
    start: tuple[int, int] | None = None,
    goal: tuple[int, int] | None = None,
    q_noise: float = DEFAULT_Q_NOISE,
    draws: int = 100,
    seed: int = 0,
) -> dict:
    """How ``draws`` episodes of the expert split between the routes (nothing written): route counts of
    the successful ones, and how many plans looped, went longer than a shortest route, or failed."""
    start, goal = resolve_cells(maze, start, goal)
    env = Maze2dEnv(maze, start, goal, render_mode=None)
    routes = shortest_routes(env.maze_map, start, goal)
    q = q_iteration(env.maze_map, goal)
    rng = np.random.default_rng(seed)
    eps = [
        run_expert_episode(env, q, routes, rng, ExpertParams(q_noise=q_noise), EPISODE_LENGTH[maze])
        for _ in range(draws)
    ]
    env.close()
    ok = [e for e in eps if e["success"]]
    return {
        "maze": maze, "start": list(start), "goal": list(goal), "q_noise": q_noise, "draws": draws,
        "routes": route_counts(routes, [e["route"] for e in ok]),
        "entropy_bits": route_entropy([e["route"] for e in ok], routes.n_routes),
        "loops": sum(e["plan_loops"] for e in eps),
        "longer": sum(e.get("longer", False) for e in eps),
        "failed": sum(not e["plan_loops"] and not e["success"] for e in eps),
    }  # fmt: skip


def generate(
    out_dir: Path,
    num_episodes: int = 100,
    seed: int = 0,
    maze: str = "medium",
    start: tuple[int, int] | None = None,
    goal: tuple[int, int] | None = None,
    params: ExpertParams | None = None,
    repo_id: str | None = None,
    max_redraws: int = 100,
    plot: bool = False,
    environment_state: bool = False,
) -> tuple[Any, dict]:
    """Write ``num_episodes`` successful demonstrations to ``out_dir``; return (dataset, the summary that
    ``maze_demos.json`` holds). ``plot`` also draws the paths by route to ``out_dir/demos.png``;
    ``environment_state`` adds the state's copy as ``observation.environment_state``."""
    import datasets
    from lerobot.datasets import LeRobotDataset
    from tqdm import tqdm

    if num_episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {num_episodes}")
    start, goal = resolve_cells(maze, start, goal)
    out_dir = Path(out_dir)
    if out_dir.exists():
        raise FileExistsError(f"{out_dir} exists; the generator writes a new dataset folder")
    params = params or ExpertParams()
    env = Maze2dEnv(maze, start, goal, render_mode=None)  # refuses bad cells before anything is written
    routes = shortest_routes(env.maze_map, start, goal)
    q = q_iteration(env.maze_map, goal)
    datasets.disable_progress_bars()  # one bar per episode from save_episode otherwise
    rng = np.random.default_rng(seed)
    ds = LeRobotDataset.create(
        repo_id or f"local/maze2d_{maze}",
        fps=FPS,
        features=maze_features("env", environment_state),
        root=out_dir,
        use_videos=False,
    )
    episodes: list[dict] = []
    paths: list[np.ndarray] = []
    loops = failures = 0
    with tqdm(total=num_episodes, desc=f"Generating maze2d {maze} demonstrations", unit="ep") as bar:
        while len(episodes) < num_episodes:
            ep = run_expert_episode(env, q, routes, rng, params, EPISODE_LENGTH[maze])
            if not ep["success"]:
                loops += ep["plan_loops"]
                failures += not ep["plan_loops"]
                if loops + failures > max_redraws:
                    raise RuntimeError(
                        f"the expert failed {loops + failures} times ({loops} plans looped); q-noise "
                        f"{params.q_noise} does not solve {maze} {list(start)} -> {list(goal)}"
                    )
                continue
            n = add_episode(ds, ep)
            paths.append(ep["states"][:, :2])
            episodes.append(
                {
                    "length": n,
                    "route": int(ep["route"]),
                    "route_name": routes.label(ep["route"]),
                    "plan": [list(c) for c in ep["plan"]],
                    "wall_contacts": int(ep["wall_contacts"]),
                }
            )
            bar.update(1)
    ds.finalize()
    env.close()
    labels = [e["route"] for e in episodes]
    meta = {
        "maze": maze,
        "start_cell": list(start),
        "goal_cell": list(goal),
        "seed": seed,
        "expert": asdict(params),
        "routes": [
            {"name": name, "cells": [list(c) for c in group[0]]}
            for name, group in zip(routes.names, routes.members, strict=True)
        ],
        "route_counts": route_counts(routes, labels),
        "route_entropy_bits": route_entropy(labels, routes.n_routes),
        "plans_looped_and_redrawn": loops,
        "failed_and_redrawn": failures,
        "episodes": episodes,
    }
    # strict JSON: an entropy of no routed episode is NaN, written as null
    (out_dir / "maze_demos.json").write_text(json.dumps(json_safe(meta), indent=1, allow_nan=False))
    if plot:
        from lerobot_cot.envs.maze2d.plots import plot_route_paths

        title = f"{maze} {start} -> {goal}: {num_episodes} demonstrations, q-noise {params.q_noise:g}"
        plot_route_paths({title: (paths, labels)}, out_dir / "demos.png", routes)
    return ds, meta


def read_demos(out_dir: Path) -> dict:
    """The ``maze_demos.json`` summary of a demonstration folder."""
    f = Path(out_dir) / "maze_demos.json"
    if not f.is_file():
        raise FileNotFoundError(f"{out_dir} has no maze_demos.json; is it a lerobot-cot-maze2d-demos folder?")
    return json.loads(f.read_text())


DESCRIPTION = "Write D4RL-expert demonstrations of a maze2d maze as a LeRobotDataset, with each episode's route (train on it with --dataset.repo_id=REPO_ID --dataset.root=OUT_DIR)."


def run(argv: list[str] | None = None) -> None:
    p = make_parser("lerobot-cot-maze2d-demos", DESCRIPTION)
    p.add_argument("out_dir", type=Path, nargs="?", help="new dataset folder (must not exist)")
    p.add_argument("--maze", default="medium", choices=sorted(MAZES))
    p.add_argument(
        "--start-cell", type=parse_cell, default=None, help="ROW,COL (default: the maze's multimodal start)"
    )
    p.add_argument("--goal-cell", type=parse_cell, default=None, help="ROW,COL (default: D4RL's goal)")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--repo-id", default=None, help="default local/maze2d_<maze>")
    p.add_argument(
        "--q-noise", type=float, default=ExpertParams.q_noise, help="std of the noise on the q-values"
    )
    p.add_argument("--action-noise", type=float, default=ExpertParams.action_noise)
    p.add_argument("--plot", action="store_true", help="also draw the paths by route to OUT_DIR/demos.png")
    p.add_argument(
        "--environment-state", action="store_true",
        help="also write the state as observation.environment_state (for LeRobot's ACT and Diffusion Policy)",
    )  # fmt: skip
    p.add_argument(
        "--q-noise-sweep", default=None, metavar="STD,STD,...",
        help="write nothing; print the route split of --episodes expert draws per q-noise std",
    )  # fmt: skip
    a = p.parse_args(argv)
    t0 = time.perf_counter()
    if a.q_noise_sweep:
        stds = [float(s) for s in a.q_noise_sweep.split(",") if s.strip()]
        print(
            "| maze | start | q-noise std | draws | routes (successful) | entropy (bits) | longer plans | loops | failed |"
        )
        print("| --- | --- | ---: | ---: | --- | ---: | ---: | ---: | ---: |")
        for std in stds:
            r = route_split(a.maze, a.start_cell, a.goal_cell, std, a.episodes, a.seed)
            counts = ", ".join(f"{k} {v}" for k, v in r["routes"].items() if v or k.startswith("via"))
            print(
                f"| {a.maze} | {tuple(r['start'])} | {std:g} | {a.episodes} | {counts} | {r['entropy_bits']:.3f} | "
                f"{r['longer']} | {r['loops']} | {r['failed']} |",
                flush=True,
            )
        return
    if a.out_dir is None:
        p.error("OUT_DIR is required (unless --q-noise-sweep)")
    params = ExpertParams(q_noise=a.q_noise, action_noise=a.action_noise)
    ds, meta = generate(
        a.out_dir, a.episodes, a.seed, a.maze, a.start_cell, a.goal_cell, params, a.repo_id, plot=a.plot,
        environment_state=a.environment_state,
    )
    names = [r["name"] for r in meta["routes"]]
    print("route of each episode: " + " ".join(str(e["route"]) for e in meta["episodes"]))
    print("routes: " + "; ".join(f"{k} = {n}" for k, n in enumerate(names)))
    split = ", ".join(f"{k}: {v}" for k, v in meta["route_counts"].items())
    print(
        f"wrote {ds.meta.total_episodes} episodes, {ds.meta.total_frames} frames to {a.out_dir} in "
        f"{time.perf_counter() - t0:.1f} s; {len(names)} shortest routes, split {split}; entropy "
        f"{meta['route_entropy_bits']:.3f} bits; redrawn: {meta['plans_looped_and_redrawn']} looping plans, "
        f"{meta['failed_and_redrawn']} failed episodes"
    )
    if a.plot:
        print(f"wrote {a.out_dir / 'demos.png'}")


# the console script: user errors print one line (see lerobot_cot.cli.one_line_errors)
main = one_line_errors("lerobot-cot-maze2d-demos")(run)


if __name__ == "__main__":
    main()
