"""Success rate and Trajectory Variance of maze checkpoints per (solver, NFE), with the rolled-out paths.

For each checkpoint (a ``pretrained_model`` folder) and each ``solver:nfe`` setting, rolls the policy out
``--rollouts`` times in ``--env.type=pointmaze``, every rollout from the same env seed (so the start is
the same and only the policy's noise differs; ``--spread-starts``: rollout i from env seed SEED + i, the
env's own start noise), with LeRobot's own ``rollout`` loop and processors. Keeps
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

``--env maze2d`` (with ``--maze``, ``--start-cell``, ``--goal-cell`` as ``--env.type=maze2d`` takes them;
by default the env and cells the checkpoint's ``train_config.json`` records) evaluates on D4RL's mazes
and adds, per setting, from the same classifier as the demonstrations
(:mod:`lerobot_cot.envs.maze2d.routes`): the route histogram of the rollouts, the number of routes used
and the entropy of the split (beside the demonstrations', with ``--demos DEMO_DIR``), the first chunk's
route pick (its histogram; "picks a route" = the chunk reached one route's own cells), and the wall
contacts per rollout. Its plots colour each path by its route (failed ones dashed).

    lerobot-cot-maze-eval CKPT --env maze2d --maze large --start-cell 1,8 --demos DEMO_DIR --out DIR

LeRobot's ACT and Diffusion Policy checkpoints are rolled out the same way at their own settings
(:data:`BASELINE_GRIDS`: ACT's one pass, DDIM 10 and DDPM 100), so their rows sit beside the flows'.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from lerobot_cot.cli import make_parser, one_line_errors
from lerobot_cot.envs.maze2d.maps import parse_cell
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
# LeRobot's baselines, evaluated on the same rollouts: ACT in its one pass, Diffusion Policy at DDIM 10
# and its training's DDPM 100
BASELINE_GRIDS = {"act": "act:1", "diffusion": "ddim:10,ddpm:100"}
# A first chunk "picks a route" when it moves the ball this far off the start row (the corridors are
# 1 m above and below it; a chunk that averages the routes pushes straight at the wall in between).
ROUTE_COMMIT_M = 0.25
# A step is "stalled" when the ball moves slower than this (m/s). The demonstrations cruise at about
# 1-3 m/s; below 0.25 m/s the ball is pressed against a wall, turning around, or starting from rest
# (the first few steps of every rollout, demonstrations included, count too).
STALL_SPEED = 0.25


def rollout_paths(
    env: Any, policy: Any, processors: tuple[Any, ...], n_rollouts: int, seed: int, spread_starts: bool = False
) -> tuple[list[np.ndarray], np.ndarray]:
    """Roll out ``n_rollouts`` episodes, all from env seed ``seed`` (one start: only the policy's noise
    differs), or rollout ``i`` from env seed ``seed + i`` with ``spread_starts`` (the env's start noise, as
    the demonstrations have); return (xy paths, success flags). Either way every checkpoint and setting
    gets the same starts."""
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
                seeds=[seed + len(paths) + b if spread_starts else seed for b in range(env.num_envs)],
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
    """Per rollout: its steps (to the goal, for a successful one) and its steps slower than STALL_SPEED.

    A path holds the state before each action (:func:`rollout_paths`), so its length is its number of
    steps; the last action's own motion is not in it and is never counted as a stall."""
    steps = np.array([len(p) for p in paths])
    stalled = np.array([int((np.linalg.norm(np.diff(p, axis=0), axis=1) * fps < STALL_SPEED).sum()) for p in paths])
    return steps, stalled


def default_label(path: Path) -> str:
    """``<run folder>/<checkpoint step>`` of a ``.../checkpoints/<step>/pretrained_model`` path."""
    path = Path(path)
    return f"{path.parent.parent.parent.name}/{path.parent.name}"


def evaluate_checkpoint(
    path: Path,
    grid: str | None = None,
    n_rollouts: int = 50,
    seed: int = 0,
    batch_size: int = 50,
    device: str = "cpu",
    label: str | None = None,
    env_overrides: dict | None = None,
    env_type: str = "pointmaze",
    demos: Path | None = None,
    spread_starts: bool = False,
) -> dict:
    """Success rate and TV of one checkpoint per setting of ``grid``; keeps the paths for the plot.

    ``env_type="maze2d"`` adds the route metrics (see the module docstring); ``demos`` (a maze2d
    demonstration folder) adds its route split for comparison. Besides ``cot`` checkpoints it takes
    LeRobot's ``act`` and ``diffusion`` ones (``grid`` None: :data:`DEFAULT_GRID` or their
    :data:`BASELINE_GRIDS` entry); a policy that reads ``observation.environment_state`` gets the env
    option that observes it."""
    from lerobot.envs.factory import make_env, make_env_config
    from lerobot.utils.constants import OBS_ENV_STATE
    from lerobot.utils.random_utils import set_seed

    from lerobot_cot.eval.trajectory_variance import trajectory_variance

    path = Path(path)
    cfg = load_config(path, device)
    if cfg.type not in ("cot", *BASELINE_GRIDS):
        raise ValueError(
            f"{path}: policy type {cfg.type!r}; lerobot-cot-maze-eval evaluates 'cot', 'act' and 'diffusion' checkpoints"
        )
    settings = parse_grid(grid or BASELINE_GRIDS.get(cfg.type, DEFAULT_GRID), cfg.type)
    if n_rollouts < 1 or batch_size < 1:
        raise ValueError("--rollouts and --batch-size must be >= 1")
    if env_type not in ENV_TYPES:
        raise ValueError(f"--env must be one of {list(ENV_TYPES)}, got {env_type!r}")
    env_overrides = dict(env_overrides or {})
    if OBS_ENV_STATE in (cfg.input_features or {}):
        env_overrides["environment_state"] = True  # the copy of the state that ACT / DP were trained on
    env_cfg = checked_env_config(cfg, make_env_config(env_type, **env_overrides), path)
    routes = maze2d_routes(env_cfg) if env_type == "maze2d" else None
    reference = demo_reference(demos, env_cfg) if demos is not None and routes is not None else None
    policy, pre, post, env_pre, env_post = load_for_eval(cfg, path, env_cfg, device)
    envs = make_env(env_cfg, n_envs=min(batch_size, n_rollouts), use_async_envs=False)
    env = next(iter(next(iter(envs.values())).values()))

    def evaluate(solver: str, nfe: int | None) -> dict:
        set_seed(seed)
        paths, ok = rollout_paths(env, policy, (pre, post, env_pre, env_post), n_rollouts, seed, spread_starts)
        kept = [p for p, s in zip(paths, ok, strict=True) if s]
        # The first chunk runs open loop for n_action_steps from the one start: where the sampler's
        # averaging shows before feedback can break the tie between the routes.
        first = [p[: cfg.n_action_steps + 1] for p in paths]
        if routes is None:
            routed = np.array([abs(f[-1, 1] - f[0, 1]) > ROUTE_COMMIT_M for f in first])
            extra = {}
        else:
            extra = route_metrics(routes, paths, first, ok)
            routed = np.array([r >= 0 for r in extra["first_chunk_route_labels"]])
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
            **extra,
        }

    def describe(r: dict) -> str:
        text = (
            f"success {r['success_rate']:.2f} TV {r['trajectory_variance']:.3f} ({r['n_successful']}/"
            f"{n_rollouts} successful) first chunk: routed {r['first_chunk_routed']:.2f} "
            f"TV {r['first_chunk_tv']:.3f}; steps to goal {r['steps_to_goal']:.1f}, stalled {r['stalled_steps']:.1f}"
        )
        if routes is not None:
            split = ", ".join(f"{k} {v}" for k, v in r["route_counts"].items())
            text += (
                f"; routes {split} ({r['routes_used']} used, {r['route_entropy_bits']:.2f} bits); "
                f"wall contacts {r['wall_contacts']:.1f}"
            )
        return text

    rows = run_settings(policy, settings, evaluate, label or str(path), describe, envs)
    out = {
        "label": label or default_label(path),
        "path": portable_path(path),
        "policy_type": cfg.type,
        "coupling": getattr(cfg, "coupling", None),
        "seed": seed,
        "starts": "spread" if spread_starts else "fixed",
        "env": env_type,
        "layout": env_cfg.task,
        "n_action_steps": cfg.n_action_steps,
        "results": rows,
    }
    if routes is not None:
        out.update(
            maze=env_cfg.maze,
            start_cell=list(env_cfg.start),
            goal_cell=list(env_cfg.goal),
            routes=routes.names,
            demonstrations=reference,
        )
    return out


ENV_TYPES = ("pointmaze", "maze2d")


def trained_env(path: Path) -> tuple[str, dict] | None:
    """(env type, its maze2d cells) that ``lerobot-train --env.type=...`` recorded in the checkpoint's
    ``train_config.json``; None when it names no env of this package (or there is no such file)."""
    f = Path(path) / "train_config.json"
    env = (json.loads(f.read_text()).get("env") or {}) if f.is_file() else {}
    if env.get("type") not in ENV_TYPES:
        return None
    keys = ("maze", "start_cell", "goal_cell") if env["type"] == "maze2d" else ()
    return env["type"], {k: env[k] for k in keys if env.get(k) is not None}


def maze2d_routes(env_cfg: Any) -> Any:
    """The :class:`~lerobot_cot.envs.maze2d.routes.RouteSet` of a ``maze2d`` env config's start and goal."""
    from lerobot_cot.envs.maze2d.env import marked_map
    from lerobot_cot.envs.maze2d.routes import shortest_routes

    return shortest_routes(marked_map(env_cfg.maze, env_cfg.start, env_cfg.goal), env_cfg.start, env_cfg.goal)


def route_metrics(
    routes: Any, paths: list[np.ndarray], first: list[np.ndarray], success: np.ndarray | None = None
) -> dict:
    """Route histogram, routes used and entropy of the rollouts and of their first chunks, wall contacts.

    With ``success``, the histogram and entropy of the successful rollouts too (``successful_*``): the
    demonstrations' split counts successful episodes only, so that is the figure to set beside it.
    ``route_counts_without_overshoots``: the histogram when a visit the path turns back from does not
    count (``RouteSet.classify(..., ignore_overshoots=True)``), how much of "mixed" is an overshoot."""
    from lerobot_cot.envs.maze2d.routes import route_counts, route_entropy, wall_contacts

    labels = [routes.classify(p) for p in paths]
    unswung = [routes.classify(p, ignore_overshoots=True) for p in paths]
    won = {}
    if success is not None:
        kept = [x for x, ok in zip(labels, success, strict=True) if ok]
        won = {"successful_route_counts": route_counts(routes, kept),
               "successful_route_entropy_bits": route_entropy(kept, routes.n_routes)}  # fmt: skip
    first_labels = [routes.classify(f) for f in first]
    contacts = np.array([wall_contacts(routes.maze_map, p) for p in paths], dtype=np.float64).reshape(-1, 2)
    return {
        "route_labels": labels,
        "route_counts": route_counts(routes, labels),
        "routes_used": len({x for x in labels if x >= 0}),
        "route_entropy_bits": route_entropy(labels, routes.n_routes),
        "first_chunk_route_labels": first_labels,
        "first_chunk_route_counts": route_counts(routes, first_labels),
        "first_chunk_route_entropy_bits": route_entropy(first_labels, routes.n_routes),
        "wall_contacts": float(contacts[:, 0].mean()),
        "wall_contacts_sem": sem(contacts[:, 0]),
        "wall_contact_steps": float(contacts[:, 1].mean()),
        "route_counts_without_overshoots": route_counts(routes, unswung),
        **won,
    }


def demo_reference(demos: Path, env_cfg: Any) -> dict:
    """The route split of a maze2d demonstration folder, refused when its maze or cells are not the env's."""
    from lerobot_cot.envs.maze2d.demos import read_demos

    meta = read_demos(demos)
    mine = (env_cfg.maze, list(env_cfg.start), list(env_cfg.goal))
    theirs = (meta["maze"], meta["start_cell"], meta["goal_cell"])
    if mine != theirs:
        raise ValueError(f"--demos {demos} are of maze {theirs[0]} {theirs[1]} -> {theirs[2]}, the env is {mine[0]} {mine[1]} -> {mine[2]}")
    counts = meta["route_counts"]
    return {
        "path": portable_path(Path(demos)),
        "route_counts": counts,
        "routes_used": sum(1 for k, v in counts.items() if v and k not in ("mixed", "none")),
        "route_entropy_bits": float("nan") if meta["route_entropy_bits"] is None else meta["route_entropy_bits"],
        "episodes": len(meta["episodes"]),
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
                f"| {ck['label']} | {ck['coupling'] or ck.get('policy_type', '-')} | {setting_name(r)} | {r['nfe_per_chunk']:.1f} | "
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
    ncols = max(len(ck["results"]) for ck in checkpoints)
    if checkpoints[0].get("env") == "maze2d":
        lines += ["", *maze2d_table(checkpoints)]
        (out_dir / "maze_eval.md").write_text("\n".join(lines) + "\n")
        plot_maze2d(checkpoints, out_dir, ncols)
        return
    (out_dir / "maze_eval.md").write_text("\n".join(lines) + "\n")
    layout = checkpoints[0]["layout"]
    plot_paths(panels, out_dir / "maze_eval.png", layout, flags, ncols=ncols)
    plot_paths(first_panels, out_dir / "maze_first_chunk.png", layout, ncols=ncols)


def _split(counts: dict[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in counts.items() if v or k.startswith("via"))


def maze2d_table(checkpoints: list[dict]) -> list[str]:
    """The route table of a maze2d evaluation: one row per checkpoint and setting."""
    first = checkpoints[0]
    lines = [
        f"Routes, {first['maze']} {tuple(first['start_cell'])} -> {tuple(first['goal_cell'])} "
        f"({len(first['routes'])} shortest routes; a path's route is the route whose own cells it visits):",
        "",
        "| checkpoint | setting | rollouts | route histogram | routes used | entropy (bits) | demonstrations: histogram, "
        "routes used, entropy | first chunk: histogram | wall contacts / rollout |",
        "| --- | --- | ---: | --- | ---: | ---: | --- | --- | ---: |",
    ]
    for ck in checkpoints:
        demos = ck.get("demonstrations")
        ref = (
            f"{_split(demos['route_counts'])}; {demos['routes_used']}; {demos['route_entropy_bits']:.2f}" if demos else "-"
        )
        for r in ck["results"]:
            lines.append(
                f"| {ck['label']} | {setting_name(r)} | {r['n_rollouts']} | {_split(r['route_counts'])} | "
                f"{r['routes_used']} | {r['route_entropy_bits']:.2f} | {ref} | {_split(r['first_chunk_route_counts'])} | "
                f"{r['wall_contacts']:.1f} ± {r['wall_contacts_sem']:.1f} |"
            )
    return lines


def plot_maze2d(checkpoints: list[dict], out_dir: Path, ncols: int) -> None:
    """``maze_eval.png`` and ``maze_first_chunk.png``: one panel per checkpoint and setting, each path
    coloured by its route (failed rollouts dashed)."""
    from lerobot_cot.envs.maze2d.env import marked_map
    from lerobot_cot.envs.maze2d.plots import plot_route_paths
    from lerobot_cot.envs.maze2d.routes import shortest_routes

    ck0 = checkpoints[0]
    start, goal = tuple(ck0["start_cell"]), tuple(ck0["goal_cell"])
    routes = shortest_routes(marked_map(ck0["maze"], start, goal), start, goal)
    panels, first_panels, flags = {}, {}, {}
    for ck in checkpoints:
        for r in ck["results"]:
            title = (
                f"{ck['label']}, {setting_name(r)}: success {r['success_rate']:.2f}, TV {r['trajectory_variance']:.2f}, "
                f"{r['routes_used']} routes"
            )
            panels[title] = ([np.asarray(p) for p in r["paths"]], r["route_labels"])
            flags[title] = r["successes"]
            first_title = f"{ck['label']}, {setting_name(r)}: first chunk picks a route {r['first_chunk_routed']:.2f}"
            first_panels[first_title] = (
                [np.asarray(p)[: ck["n_action_steps"] + 1] for p in r["paths"]],
                r["first_chunk_route_labels"],
            )
    plot_route_paths(panels, out_dir / "maze_eval.png", routes, flags, ncols=ncols)
    plot_route_paths(first_panels, out_dir / "maze_first_chunk.png", routes, ncols=ncols)


DESCRIPTION = "Roll maze checkpoints out N times from one env seed per (solver, NFE); report success rate and Trajectory Variance of the successful rollouts, and plot the paths."


def run(argv: list[str] | None = None) -> None:
    p = make_parser("lerobot-cot-maze-eval", DESCRIPTION)
    p.add_argument(
        "checkpoints", nargs="+", type=Path, help="pretrained_model folders of cot (or LeRobot's act / diffusion) checkpoints"
    )
    p.add_argument(
        "--out", type=Path, required=True,
        help="folder for maze_eval.{json,md,png}, maze_first_chunk.png and maze_paths.npz",
    )  # fmt: skip
    p.add_argument("--labels", default=None, help="comma-separated names, one per checkpoint")
    p.add_argument(
        "--grid", default=None,
        help=f"solver:nfe settings (default {DEFAULT_GRID!r}; act {BASELINE_GRIDS['act']!r}, diffusion {BASELINE_GRIDS['diffusion']!r})",
    )  # fmt: skip
    p.add_argument("--rollouts", type=int, default=50, help="rollouts per setting")
    p.add_argument("--seed", type=int, default=0, help="the env seed of every rollout, and the torch seed")
    p.add_argument(
        "--spread-starts", action="store_true",
        help="rollout i from env seed SEED + i (the env's start noise, as the demonstrations) instead of one start",
    )  # fmt: skip
    p.add_argument("--batch-size", type=int, default=50, help="parallel envs")
    p.add_argument("--device", default="cpu")
    p.add_argument("--episode-length", type=int, default=None, help="env steps before a rollout is cut off")
    p.add_argument(
        "--env", default=None, choices=ENV_TYPES,
        help="the env type of the rollouts (default: the checkpoints' train_config.json env, else pointmaze)",
    )  # fmt: skip
    p.add_argument("--maze", default=None, help="maze2d: medium or large (default medium)")
    p.add_argument("--start-cell", type=parse_cell, default=None, help="maze2d: ROW,COL of the start")
    p.add_argument("--goal-cell", type=parse_cell, default=None, help="maze2d: ROW,COL of the goal")
    p.add_argument("--demos", type=Path, default=None, help="maze2d: demonstration folder whose route split to compare")
    a = p.parse_args(argv)
    if a.env is None:
        trained = [trained_env(ck) for ck in a.checkpoints]
        if any(t != trained[0] for t in trained):
            p.error(f"the checkpoints were trained on different envs {trained}; pass --env and its cells")
        env_type, base = trained[0] or ("pointmaze", {})
    else:
        env_type, base = a.env, {}
    if env_type != "maze2d" and any(v is not None for v in (a.maze, a.start_cell, a.goal_cell, a.demos)):
        p.error("--maze, --start-cell, --goal-cell and --demos are options of --env maze2d")
    labels = a.labels.split(",") if a.labels else [None] * len(a.checkpoints)
    if len(labels) != len(a.checkpoints):
        p.error(f"--labels has {len(labels)} names for {len(a.checkpoints)} checkpoints")
    overrides = dict(base) if a.episode_length is None else {**base, "episode_length": a.episode_length}
    for key, value in (("maze", a.maze), ("start_cell", a.start_cell), ("goal_cell", a.goal_cell)):
        if value is not None:
            overrides[key] = value
    labels = [label or default_label(ck) for ck, label in zip(a.checkpoints, labels, strict=True)]
    if len(set(labels)) != len(labels):
        p.error(f"checkpoints need distinct labels, got {labels}; name them with --labels")
    results = [
        evaluate_checkpoint(ck, a.grid, a.rollouts, a.seed, a.batch_size, a.device, label, overrides, env_type, a.demos,
                            a.spread_starts)  # fmt: skip
        for ck, label in zip(a.checkpoints, labels, strict=True)
    ]
    write_report(results, a.out)
    print(f"wrote {a.out}/maze_eval.json, maze_eval.md, maze_eval.png, maze_first_chunk.png, maze_paths.npz")


# the console script: user errors print one line (see lerobot_cot.cli.one_line_errors)
main = one_line_errors("lerobot-cot-maze-eval")(run)


if __name__ == "__main__":
    main()
