"""Success rate and Trajectory Variance of maze checkpoints per (solver, NFE), with the rolled-out paths.

For each checkpoint (a ``pretrained_model`` folder) and each ``solver:nfe`` setting, rolls the policy out
``--rollouts`` times in ``--env.type=pointmaze``, every rollout from the same env seed (so the start is
the same and only the policy's noise differs), with LeRobot's own ``rollout`` loop and processors. Keeps
the successful rollouts and reports their Trajectory Variance (:mod:`lerobot_cot.eval.trajectory_variance`)
and the success rate. It also reports the first chunk alone (its ``n_action_steps`` run open loop from
the start, before feedback can break a tie): the fraction of first chunks that move the ball more than
``ROUTE_COMMIT_M`` off the start row onto one of the routes, and their TV; ``maze_first_chunk.png``
draws them. And what a user sees in closed loop: the steps to reach the goal (successful rollouts) and
the steps spent stalled, moving slower than ``STALL_SPEED`` (a ball held against a wall, or one
hesitating between the routes), per rollout. Writes ``maze_eval.json`` (summary), ``maze_paths.npz`` (the paths),
``maze_eval.md`` and ``maze_eval.png`` (one panel of paths per checkpoint and setting: successful
rollouts blue, failed ones red).

    lerobot-cot-maze-eval outputs/train/maze_cot/checkpoints/last/pretrained_model --out outputs/maze_eval
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from lerobot_cot.cli import make_parser, one_line_errors
from lerobot_cot.eval.plots import plot_paths
from lerobot_cot.eval.settings import (
    checked_env_config,
    json_safe,
    load_config,
    load_for_eval,
    parse_grid,
    portable_path,
    run_settings,
    sem,
    setting_name,
)

DEFAULT_GRID = "euler:1,euler:2,euler:5"
# A first chunk "picks a route" when it moves the ball this far off the start row (the corridors are
# 1 m above and below it; a chunk that averages the routes pushes straight at the wall in between).
ROUTE_COMMIT_M = 0.25
# A step is "stalled" when the ball moves slower than this (m/s). The demonstrations cruise at about
# 1-3 m/s; below 0.25 m/s the ball is pressed against a wall, turning around, or starting from rest
# (the first few steps of every rollout, demonstrations included, count too).
STALL_SPEED = 0.25


def rollout_paths(
    env: Any, policy: Any, processors: tuple[Any, ...], n_rollouts: int, seed: int
) -> tuple[list[np.ndarray], np.ndarray]:
    """Roll out ``n_rollouts`` episodes, all from env seed ``seed``; return (xy paths, success flags)."""
    import torch
    from lerobot.scripts.lerobot_eval import rollout

    pre, post, env_pre, env_post = processors
    paths: list[np.ndarray] = []
    success: list[bool] = []
    while len(paths) < n_rollouts:
        with torch.no_grad():
            out = rollout(
                env,
                policy,
                env_pre,
                env_post,
                pre,
                post,
                seeds=[seed] * env.num_envs,
                return_observations=True,
            )
        states = out["observation"]["observation.state"].numpy()  # (B, T + 1, 4)
        done = out["done"].numpy()  # cumulative
        ok = out["success"].numpy().any(axis=1)
        for b in range(env.num_envs):
            if len(paths) == n_rollouts:
                break
            last = int(np.argmax(done[b])) if done[b].any() else done.shape[1] - 1
            # The state before each action up to the episode's end; the observation LeRobot's vector
            # env returns with the final step is already the next episode's start (same-step reset).
            paths.append(states[b, : last + 1, :2].astype(np.float64))
            success.append(bool(ok[b]))
    return paths, np.asarray(success, dtype=bool)


def closed_loop_costs(paths: list[np.ndarray], fps: float) -> tuple[np.ndarray, np.ndarray]:
    """Per rollout: its steps (to the goal, for a successful one) and its steps slower than STALL_SPEED."""
    steps = np.array([len(p) - 1 for p in paths])
    stalled = np.array([int((np.linalg.norm(np.diff(p, axis=0), axis=1) * fps < STALL_SPEED).sum()) for p in paths])
    return steps, stalled


def default_label(path: Path) -> str:
    """``<run folder>/<checkpoint step>`` of a ``.../checkpoints/<step>/pretrained_model`` path."""
    path = Path(path)
    return f"{path.parent.parent.parent.name}/{path.parent.name}"


def evaluate_checkpoint(
    path: Path,
    grid: str = DEFAULT_GRID,
    n_rollouts: int = 50,
    seed: int = 0,
    batch_size: int = 50,
    device: str = "cpu",
    label: str | None = None,
    env_overrides: dict | None = None,
) -> dict:
    """Success rate and TV of one checkpoint per setting of ``grid``; keeps the paths for the plot."""
    from lerobot.envs.factory import make_env, make_env_config
    from lerobot.utils.random_utils import set_seed

    from lerobot_cot.eval.trajectory_variance import trajectory_variance

    path = Path(path)
    cfg = load_config(path, device)
    if cfg.type != "cot":
        raise ValueError(
            f"{path}: policy type {cfg.type!r}; lerobot-cot-maze-eval evaluates 'cot' checkpoints"
        )
    settings = parse_grid(grid, "cot")
    if n_rollouts < 1 or batch_size < 1:
        raise ValueError("--rollouts and --batch-size must be >= 1")
    env_cfg = checked_env_config(cfg, make_env_config("pointmaze", **(env_overrides or {})), path)
    policy, pre, post, env_pre, env_post = load_for_eval(cfg, path, env_cfg, device)
    envs = make_env(env_cfg, n_envs=min(batch_size, n_rollouts), use_async_envs=False)
    env = next(iter(next(iter(envs.values())).values()))

    def evaluate(solver: str, nfe: int | None) -> dict:
        set_seed(seed)
        paths, ok = rollout_paths(env, policy, (pre, post, env_pre, env_post), n_rollouts, seed)
        kept = [p for p, s in zip(paths, ok, strict=True) if s]
        # The first chunk runs open loop for n_action_steps from the one start: where the sampler's
        # averaging shows before feedback can break the tie between the routes.
        first = [p[: cfg.n_action_steps + 1] for p in paths]
        routed = np.array([abs(f[-1, 1] - f[0, 1]) > ROUTE_COMMIT_M for f in first])
        steps, stalled = closed_loop_costs(paths, env_cfg.fps)
        to_goal = steps[ok]
        return {
            "n_rollouts": n_rollouts,
            "success_rate": float(ok.mean()),
            "success_rate_sem": sem(ok.astype(np.float64)),
            "trajectory_variance": trajectory_variance(kept) if len(kept) >= 2 else float("nan"),
            "n_successful": len(kept),
            "first_chunk_routed": float(routed.mean()),
            "first_chunk_tv": trajectory_variance(first) if len(first) >= 2 else float("nan"),
            "steps_to_goal": float(to_goal.mean()) if len(to_goal) else float("nan"),
            "steps_to_goal_sem": sem(to_goal.astype(np.float64)) if len(to_goal) else float("nan"),
            "stalled_steps": float(stalled.mean()),
            "stalled_steps_sem": sem(stalled.astype(np.float64)),
            "paths": paths,
            "successes": ok.tolist(),
        }

    def describe(r: dict) -> str:
        return (
            f"success {r['success_rate']:.2f} TV {r['trajectory_variance']:.3f} ({r['n_successful']}/"
            f"{n_rollouts} successful) first chunk: routed {r['first_chunk_routed']:.2f} "
            f"TV {r['first_chunk_tv']:.3f}; steps to goal {r['steps_to_goal']:.1f}, stalled {r['stalled_steps']:.1f}"
        )

    rows = run_settings(policy, settings, evaluate, label or str(path), describe, envs)
    return {
        "label": label or default_label(path),
        "path": portable_path(path),
        "coupling": cfg.coupling,
        "seed": seed,
        "layout": env_cfg.task,
        "n_action_steps": cfg.n_action_steps,
        "results": rows,
    }


def write_report(checkpoints: list[dict], out_dir: Path) -> None:
    """``maze_eval.json`` (summary), ``maze_paths.npz`` (every rolled-out path, keyed
    ``<checkpoint>/<setting>/<rollout>``), ``maze_eval.md`` (one row per setting) and ``maze_eval.png``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    summary = [
        {**ck, "results": [{k: v for k, v in r.items() if k != "paths"} for r in ck["results"]]}
        for ck in checkpoints
    ]
    (out_dir / "maze_eval.json").write_text(json.dumps(json_safe({"checkpoints": summary}), indent=1, allow_nan=False))
    np.savez_compressed(
        out_dir / "maze_paths.npz",
        **{
            f"{ck['label']}/{setting_name(r)}/{i}": np.asarray(path, dtype=np.float32)
            for ck in checkpoints
            for r in ck["results"]
            for i, path in enumerate(r["paths"])
        },
    )
    lines = [
        "| checkpoint | coupling | setting | NFE / chunk | rollouts | success rate | TV (successful) "
        f"| first chunk picks a route | first-chunk TV | steps to goal (successful) | stalled steps (< {STALL_SPEED} m/s) |",
        "| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    panels: dict[str, list[np.ndarray]] = {}
    first_panels: dict[str, list[np.ndarray]] = {}
    flags: dict[str, list[bool]] = {}
    for ck in checkpoints:
        for r in ck["results"]:
            lines.append(
                f"| {ck['label']} | {ck['coupling']} | {setting_name(r)} | {r['nfe_per_chunk']:.1f} | "
                f"{r['n_rollouts']} | {r['success_rate']:.2f} ± {r['success_rate_sem']:.2f} | "
                f"{r['trajectory_variance']:.3f} | {r['first_chunk_routed']:.2f} | {r['first_chunk_tv']:.3f} | "
                f"{r['steps_to_goal']:.1f} ± {r['steps_to_goal_sem']:.1f} | "
                f"{r['stalled_steps']:.1f} ± {r['stalled_steps_sem']:.1f} |"
            )
            title = f"{ck['label']}, {setting_name(r)}: success {r['success_rate']:.2f}, TV {r['trajectory_variance']:.2f}"
            panels[title] = [np.asarray(p) for p in r["paths"]]
            flags[title] = r["successes"]
            first_title = f"{ck['label']}, {setting_name(r)}: picks a route {r['first_chunk_routed']:.2f}"
            first_panels[first_title] = [np.asarray(p)[: ck["n_action_steps"] + 1] for p in r["paths"]]
    (out_dir / "maze_eval.md").write_text("\n".join(lines) + "\n")
    ncols = max(len(ck["results"]) for ck in checkpoints)
    layout = checkpoints[0]["layout"]
    plot_paths(panels, out_dir / "maze_eval.png", layout, flags, ncols=ncols)
    plot_paths(first_panels, out_dir / "maze_first_chunk.png", layout, ncols=ncols)


DESCRIPTION = "Roll maze checkpoints out N times from one env seed per (solver, NFE); report success rate and Trajectory Variance of the successful rollouts, and plot the paths."


def run(argv: list[str] | None = None) -> None:
    p = make_parser("lerobot-cot-maze-eval", DESCRIPTION)
    p.add_argument("checkpoints", nargs="+", type=Path, help="pretrained_model folders of cot checkpoints")
    p.add_argument(
        "--out", type=Path, required=True,
        help="folder for maze_eval.{json,md,png}, maze_first_chunk.png and maze_paths.npz",
    )  # fmt: skip
    p.add_argument("--labels", default=None, help="comma-separated names, one per checkpoint")
    p.add_argument("--grid", default=DEFAULT_GRID, help=f"solver:nfe settings (default {DEFAULT_GRID!r})")
    p.add_argument("--rollouts", type=int, default=50, help="rollouts per setting")
    p.add_argument("--seed", type=int, default=0, help="the env seed of every rollout, and the torch seed")
    p.add_argument("--batch-size", type=int, default=50, help="parallel envs")
    p.add_argument("--device", default="cpu")
    p.add_argument("--episode-length", type=int, default=None, help="env steps before a rollout is cut off")
    a = p.parse_args(argv)
    labels = a.labels.split(",") if a.labels else [None] * len(a.checkpoints)
    if len(labels) != len(a.checkpoints):
        p.error(f"--labels has {len(labels)} names for {len(a.checkpoints)} checkpoints")
    overrides = {} if a.episode_length is None else {"episode_length": a.episode_length}
    labels = [label or default_label(ck) for ck, label in zip(a.checkpoints, labels, strict=True)]
    if len(set(labels)) != len(labels):
        p.error(f"checkpoints need distinct labels, got {labels}; name them with --labels")
    results = [
        evaluate_checkpoint(ck, a.grid, a.rollouts, a.seed, a.batch_size, a.device, label, overrides)
        for ck, label in zip(a.checkpoints, labels, strict=True)
    ]
    write_report(results, a.out)
    print(f"wrote {a.out}/maze_eval.json, maze_eval.md, maze_eval.png, maze_first_chunk.png, maze_paths.npz")


# the console script: user errors print one line (see lerobot_cot.cli.one_line_errors)
main = one_line_errors("lerobot-cot-maze-eval")(run)


if __name__ == "__main__":
    main()
