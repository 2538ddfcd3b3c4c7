"""Noisy-planner demonstrations for the point-mass maze, written as a LeRobotDataset.

``lerobot-cot-maze-demos OUT_DIR --episodes 100 --seed 0`` runs, per episode, a shortest grid path chosen
by noisy cell values (:func:`lerobot_cot.envs.pointmaze.env.noisy_shortest_path`: equally short routes are taken
at random) through jittered cell-centre waypoints, tracked by a PD controller on the ball. Episodes end
when the ball reaches the goal; an episode that does not within the step limit is redrawn (and counted).
The features are the env's as LeRobot maps them: ``observation.state`` = (x, y, vx, vy), ``action`` = the
2-D force, ``next.reward`` / ``next.success`` / ``next.done`` of the state each action led to.

It needs no network and takes seconds; the same seed writes the same demonstrations.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lerobot_cot.cli import make_parser, one_line_errors
from lerobot_cot.envs.pointmaze.env import FPS, LAYOUTS, TASK, PointMazeRoutesEnv, noisy_shortest_path


@dataclass
class ExpertParams:
    """The scripted expert's knobs (defaults reach the goal in about 130-200 steps)."""

    value_noise: float = 1.0  # std of the noise on the grid values; > 0 splits demos between routes
    waypoint_jitter: float = 0.15  # uniform half-width, metres, on each intermediate waypoint
    switch_radius: float = 0.35  # go for the next waypoint once this close to the current one
    kp: float = 10.0
    kd: float = 1.0
    action_noise: float = 0.05  # std of Gaussian noise on the force, before clipping to [-1, 1]

    def __post_init__(self) -> None:
        for name in ("value_noise", "waypoint_jitter", "action_noise"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.switch_radius <= 0 or self.kp <= 0 or self.kd < 0:
            raise ValueError("switch_radius and kp must be > 0 and kd >= 0")


def add_episode(ds: Any, ep: dict) -> int:
    """Write one expert episode's frames (state, action, reward, success, done) to ``ds`` and save it;
    returns its length. The maze2d demonstrations use it too. A dataset with an
    ``observation.environment_state`` feature gets the state there as well (see :func:`maze_features`)."""
    n = len(ep["actions"])
    copy = "observation.environment_state" in ds.features
    for t in range(n):
        ds.add_frame(
            {
                "observation.state": ep["states"][t],
                **({"observation.environment_state": ep["states"][t]} if copy else {}),
                "action": ep["actions"][t],
                "next.reward": ep["rewards"][t : t + 1],
                "next.success": ep["successes"][t : t + 1],
                "next.done": np.array([t == n - 1]),
                "task": TASK,
            }
        )
    ds.save_episode()
    return n


def run_expert_episode(env: Any, rng: np.random.Generator, params: ExpertParams, max_steps: int) -> dict:
    """One episode of the noisy planner; returns states, actions, rewards, the grid path and success."""
    u = env.unwrapped
    path = noisy_shortest_path(u.maze_map, u.start_cell, u.goal_cell, rng, params.value_noise)
    waypoints = [
        u.cell_xy(c) + rng.uniform(-params.waypoint_jitter, params.waypoint_jitter, 2) for c in path[1:-1]
    ]
    waypoints.append(u.goal_xy)  # the last one is the goal itself, exactly
    obs, _ = env.reset(seed=int(rng.integers(2**31)))
    states, actions, rewards, successes = [], [], [], []
    i = 0
    for _ in range(max_steps):
        s = obs["agent_pos"]
        pos, vel = s[:2], s[2:4]
        if i < len(waypoints) - 1 and np.linalg.norm(waypoints[i] - pos) < params.switch_radius:
            i += 1
        force = (
            params.kp * (waypoints[i] - pos) - params.kd * vel + params.action_noise * rng.standard_normal(2)
        )
        action = np.clip(force, -1.0, 1.0).astype(np.float32)
        states.append(s.astype(np.float32))
        actions.append(action)
        obs, reward, terminated, truncated, info = env.step(action)
        rewards.append(float(reward))
        successes.append(bool(info["is_success"]))
        if terminated or truncated:
            break
    return {
        "states": np.stack(states),
        "actions": np.stack(actions),
        "rewards": np.asarray(rewards, dtype=np.float32),
        "successes": np.asarray(successes, dtype=bool),
        "path": path,
        "success": bool(successes[-1]),
    }


FEATURE_NAMES = {
    # the env's own names (lerobot-eval --env.type=pointmaze)
    "env": (["x", "y", "vx", "vy"], ["fx", "fy"]),
    # the simulated robot's (lerobot-rollout --robot.type=cot_sim_pointmaze); LeRobot's deployment tools
    # pass only ``*.pos`` / ``*.vel`` floats to a policy
    "robot": (["x.pos", "y.pos", "x.vel", "y.vel"], ["fx.vel", "fy.vel"]),
}


def maze_features(names: str = "env", environment_state: bool = False) -> dict[str, dict]:
    """Dataset features of the maze demonstrations, under the env's or the sim robot's names;
    ``environment_state`` adds the state's copy that the env observes with that option."""
    if names not in FEATURE_NAMES:
        raise ValueError(f"feature names must be one of {sorted(FEATURE_NAMES)}, got {names!r}")
    state_names, action_names = FEATURE_NAMES[names]
    state = {"dtype": "float32", "shape": (4,), "names": state_names}
    return {
        "observation.state": state,
        **({"observation.environment_state": dict(state)} if environment_state else {}),
        "action": {"dtype": "float32", "shape": (2,), "names": action_names},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.success": {"dtype": "bool", "shape": (1,), "names": None},
        "next.done": {"dtype": "bool", "shape": (1,), "names": None},
    }


def generate(
    out_dir: Path,
    num_episodes: int = 100,
    seed: int = 0,
    layout: str = "PointMazeTwoRoutes-v0",
    repo_id: str = "local/pointmaze_two_routes",
    params: ExpertParams | None = None,
    max_steps: int = 400,
    max_redraws: int = 100,
    feature_names: str = "env",
    environment_state: bool = False,
) -> tuple[Any, list[dict]]:
    """Write ``num_episodes`` successful demonstrations to ``out_dir``; return (dataset, episode summaries).

    ``feature_names="robot"`` names the features as the simulated robot ``cot_sim_pointmaze`` does, so a
    policy trained on them runs on it through ``lerobot-rollout``; the values are the same.
    ``environment_state`` also writes the state as ``observation.environment_state`` (a copy, as
    ``--env.environment_state=true`` observes it), for LeRobot's ACT and Diffusion Policy.
    """
    import datasets
    from lerobot.datasets import LeRobotDataset
    from tqdm import tqdm

    if num_episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {num_episodes}")
    out_dir = Path(out_dir)
    if out_dir.exists():
        raise FileExistsError(f"{out_dir} exists; the generator writes a new dataset folder")
    if environment_state and feature_names != "env":
        raise ValueError("--environment-state takes the env's feature names; the sim robot observes no env state")
    features = maze_features(feature_names, environment_state)  # refuse bad names before writing anything
    params = params or ExpertParams()
    datasets.disable_progress_bars()  # one bar per episode from save_episode otherwise
    rng = np.random.default_rng(seed)
    env = PointMazeRoutesEnv(layout=layout, render_mode=None)
    ds = LeRobotDataset.create(repo_id, fps=FPS, features=features, root=out_dir, use_videos=False)
    summaries: list[dict] = []
    redraws = 0
    with tqdm(total=num_episodes, desc="Generating maze demonstrations", unit="ep") as bar:
        while len(summaries) < num_episodes:
            ep = run_expert_episode(env, rng, params, max_steps)
            if not ep["success"]:
                redraws += 1
                if redraws > max_redraws:
                    raise RuntimeError(
                        f"the expert failed {redraws} times; its parameters {asdict(params)} do not solve "
                        f"{layout} within {max_steps} steps"
                    )
                continue
            n = add_episode(ds, ep)
            summaries.append({"length": n, "path": [list(map(int, c)) for c in ep["path"]]})
            bar.update(1)
    ds.finalize()
    env.close()
    meta = {
        "layout": layout,
        "seed": seed,
        "expert": asdict(params),
        "failed_and_redrawn": redraws,
        "episodes": summaries,
    }
    (out_dir / "maze_demos.json").write_text(json.dumps(meta, indent=1))
    return ds, summaries


DESCRIPTION = "Write noisy-planner demonstrations of the point-mass maze as a LeRobotDataset (train on it with --dataset.repo_id=REPO_ID --dataset.root=OUT_DIR)."


def run(argv: list[str] | None = None) -> None:
    p = make_parser("lerobot-cot-maze-demos", DESCRIPTION)
    p.add_argument("out_dir", type=Path, help="new dataset folder (must not exist)")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--layout", default="PointMazeTwoRoutes-v0", choices=sorted(LAYOUTS))
    p.add_argument("--repo-id", default="local/pointmaze_two_routes")
    p.add_argument("--value-noise", type=float, default=ExpertParams.value_noise)
    p.add_argument("--waypoint-jitter", type=float, default=ExpertParams.waypoint_jitter)
    p.add_argument("--action-noise", type=float, default=ExpertParams.action_noise)
    p.add_argument(
        "--feature-names",
        default="env",
        choices=sorted(FEATURE_NAMES),
        help="'robot': name the features as --robot.type=cot_sim_pointmaze does (for lerobot-rollout)",
    )
    p.add_argument(
        "--environment-state", action="store_true",
        help="also write the state as observation.environment_state (for LeRobot's ACT and Diffusion Policy)",
    )  # fmt: skip
    p.add_argument(
        "--plot", action="store_true", help="also draw the demonstrated paths to OUT_DIR/demos.png"
    )
    a = p.parse_args(argv)
    t0 = time.perf_counter()
    params = ExpertParams(
        value_noise=a.value_noise, waypoint_jitter=a.waypoint_jitter, action_noise=a.action_noise
    )
    ds, summaries = generate(
        a.out_dir, a.episodes, a.seed, a.layout, a.repo_id, params, feature_names=a.feature_names,
        environment_state=a.environment_state,
    )  # fmt: skip
    routes = {tuple(map(tuple, s["path"])) for s in summaries}
    print(
        f"wrote {ds.meta.total_episodes} episodes, {ds.meta.total_frames} frames, {len(routes)} distinct grid "
        f"routes to {a.out_dir} in {time.perf_counter() - t0:.1f} s"
    )
    if a.plot:
        from lerobot_cot.envs.pointmaze.plots import episodes_xy, plot_paths

        plot_paths({"demonstrations": episodes_xy(a.out_dir)}, a.out_dir / "demos.png", a.layout)
        print(f"wrote {a.out_dir / 'demos.png'}")


# the console script: user errors print one line (see lerobot_cot.cli.one_line_errors)
main = one_line_errors("lerobot-cot-maze-demos")(run)


if __name__ == "__main__":
    main()
