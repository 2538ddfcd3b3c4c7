"""Sweep checkpoints over (solver, network evaluations) in gym-pusht or ``cup`` with LeRobot's own eval loop.

For each checkpoint (a ``pretrained_model`` folder, as ``lerobot-eval --policy.path`` takes) and each
setting of the grid, runs LeRobot's ``eval_policy`` on the same fixed seeds and records the average max
coverage (``avg_max_reward``, the paper's Push-T metric), the success rate, their standard errors and the
network evaluations actually spent per action chunk (counted with a hook on the U-Net, so dopri5's
adaptive count is measured, not assumed; ``adaflow:N`` reports the mean of each sample's own count, see
``NfeCounter``). ``cot`` checkpoints (any coupling) are swept over ``solver:nfe`` settings, plus
``adaflow:2`` for those trained with ``adaflow=true``; LeRobot ``diffusion`` checkpoints over their own
sampler steps (``ddim:N`` / ``ddpm:N``). Writes ``nfe_sweep.json``, ``nfe_sweep.md`` and ``nfe_sweep.png``.
``--env cup`` runs dm_control's ball-in-cup (state observations, 200 steps; success = the ball in the cup).
``--noise-seeds N`` repeats every setting on the same env seeds with N torch seeds (the policy's noise):
the COT paper's cup protocol is 150 rollouts x 2 noise seeds; the row's figures are over all N x episodes.

    lerobot-cot-nfe-sweep outputs/train/cot/checkpoints/last/pretrained_model --out outputs/sweep
    lerobot-cot-nfe-sweep --merge a/nfe_sweep.json b/nfe_sweep.json --out outputs/sweep_all
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from lerobot_cot.cli import make_parser, one_line_errors, require
from lerobot_cot.eval.settings import (
    checked_env_config,
    json_safe,
    load_config,
    load_for_eval,
    load_results,
    parse_grid,
    portable_path,
    run_settings,
    sem,
    setting_name,
)

ENVS = {"pusht": 300, "cup": 200}  # the envs the sweep builds, with their default episode length
COT_GRID = "euler:1,euler:2,euler:4,midpoint:2,midpoint:4,dopri5"
DIFFUSION_GRID = "ddim:1,ddim:2,ddim:4,ddim:10,ddpm:100"


def sweep_checkpoint(
    path: Path,
    grid: str | None = None,
    n_episodes: int = 100,
    n_episodes_high_nfe: int = 50,
    low_nfe_max: int = 2,
    start_seed: int = 100_000,
    batch_size: int = 50,
    device: str = "cpu",
    label: str | None = None,
    episode_length: int = 300,
    env: str = "pusht",
    noise_seeds: int = 1,
) -> dict:
    """Evaluate one checkpoint over a grid; settings with NFE <= ``low_nfe_max`` get ``n_episodes`` (on each of
    ``noise_seeds`` torch seeds: ``start_seed``, ``start_seed + 1``, ...)."""
    import torch
    from lerobot.envs.factory import make_env, make_env_config
    from lerobot.scripts.lerobot_eval import eval_policy
    from lerobot.utils.random_utils import set_seed

    path = Path(path)
    cfg = load_config(path, device)
    if cfg.type not in ("cot", "diffusion", "act"):
        raise ValueError(f"{path}: policy type {cfg.type!r}; the sweep knows 'cot', 'diffusion' and 'act'")
    default = COT_GRID + (",adaflow:2" if getattr(cfg, "adaflow", False) else "")  # a head: its sampler too
    default = {"cot": default, "diffusion": DIFFUSION_GRID, "act": "act:1"}[cfg.type]
    settings = parse_grid(grid or default, cfg.type)
    if env not in ENVS:
        raise ValueError(f"--env must be one of {list(ENVS)}, got {env!r}")
    if noise_seeds < 1:
        raise ValueError(f"--noise-seeds must be >= 1, got {noise_seeds}")
    image_keys = [k for k in cfg.input_features if k.startswith("observation.image")]
    if env == "pusht":
        obs_type = "pixels_agent_pos" if image_keys else "environment_state_agent_pos"
        env_cfg = make_env_config("pusht", obs_type=obs_type, observation_height=96, observation_width=96,
                                  episode_length=episode_length)  # fmt: skip
    else:  # --env.type=cup is registered by the plugin's import
        obs_type = "pixels_agent_pos" if image_keys else "state"
        env_cfg = make_env_config("cup", obs_type=obs_type, episode_length=episode_length)
    env_cfg = checked_env_config(cfg, env_cfg, path)

    policy, pre, post, env_pre, env_post = load_for_eval(cfg, path, env_cfg, device)
    envs = make_env(env_cfg, n_envs=batch_size, use_async_envs=False)
    vec_env = next(iter(next(iter(envs.values())).values()))

    def evaluate(solver: str, nfe: int | None) -> dict:
        n = n_episodes if (nfe is not None and nfe <= low_nfe_max) else n_episodes_high_nfe
        episodes = []
        for k in range(noise_seeds):  # the same env seeds each time; only the policy's noise changes
            set_seed(start_seed + k)
            with torch.no_grad():
                info = eval_policy(
                    vec_env, policy, env_pre, env_post, pre, post, n_episodes=n, start_seed=start_seed
                )
            episodes += info["per_episode"]
        max_r = np.array([e["max_reward"] for e in episodes], dtype=np.float64)
        succ = np.array([float(e["success"]) for e in episodes], dtype=np.float64)
        return {
            "n_episodes": n * noise_seeds,
            **({"noise_seeds": noise_seeds} if noise_seeds > 1 else {}),
            "avg_max_reward": float(max_r.mean()),
            "avg_max_reward_sem": sem(max_r),
            "success_rate": float(succ.mean()),
            "success_rate_sem": sem(succ),
            # per env seed, in seed order (and noise seed after noise seed): a paired comparison of two
            # checkpoints on the same episodes needs them
            "per_episode_max_reward": [round(float(x), 4) for x in max_r],
        }

    def describe(r: dict) -> str:
        return (
            f"avg_max_reward {r['avg_max_reward']:.3f} +- {r['avg_max_reward_sem']:.3f} "
            f"success {r['success_rate']:.2f} ({r['n_episodes']} episodes)"
        )

    rows = run_settings(policy, settings, evaluate, label or str(path), describe, envs)
    return {
        "label": label or path.parent.parent.parent.name or str(path),
        "path": portable_path(path),
        "policy_type": cfg.type,
        "coupling": getattr(cfg, "coupling", None),
        "start_seed": start_seed,
        **({"env": env} if env != "pusht" else {}),
        "obs_type": obs_type,
        "results": rows,
    }


def write_report(checkpoints: list[dict], out_dir: Path) -> None:
    """``nfe_sweep.json``, ``nfe_sweep.md`` (one row per setting) and ``nfe_sweep.png``."""
    require("matplotlib", "pusht", "the NFE sweep's plot").use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "nfe_sweep.json").write_text(json.dumps(json_safe({"checkpoints": checkpoints}), indent=2, allow_nan=False))
    # Push-T's reward is the coverage of the target; cup's is 1 while the ball is in the cup
    metric = "avg max coverage" if all(ck.get("env", "pusht") == "pusht" for ck in checkpoints) else "avg max reward"
    lines = [
        f"| checkpoint | policy | setting | NFE / chunk | episodes | {metric} | success rate |",
        "| --- | --- | --- | ---: | ---: | ---: | ---: |",
    ]
    for ck in checkpoints:
        kind = ck["policy_type"] + (f" ({ck['coupling']})" if ck.get("coupling") else "")
        for r in ck["results"]:
            lines.append(
                f"| {ck['label']} | {kind} | {setting_name(r)} | {r['nfe_per_chunk']:.1f} | {r['n_episodes']} | "
                f"{r['avg_max_reward']:.3f} ± {r['avg_max_reward_sem']:.3f} | "
                f"{r['success_rate']:.2f} ± {r['success_rate_sem']:.2f} |"
            )
    (out_dir / "nfe_sweep.md").write_text("\n".join(lines) + "\n")

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    markers = {"euler": "o", "midpoint": "s", "rk4": "^", "dopri5": "*", "adaflow": "X"}
    markers.update({"ddim": "D", "ddpm": "P"})
    for ck in checkpoints:
        rows = sorted(ck["results"], key=lambda r: r["nfe_per_chunk"])
        x = [r["nfe_per_chunk"] for r in rows]
        for ax, key in zip(axes, ("avg_max_reward", "success_rate"), strict=True):
            y = [r[key] for r in rows]
            e = [r[key + "_sem"] for r in rows]
            (line,) = ax.plot(x, y, "-", alpha=0.6, label=ck["label"])
            for xi, yi, ei, r in zip(x, y, e, rows, strict=True):
                ax.errorbar(xi, yi, yerr=ei, fmt=markers.get(r["solver"], "o"), color=line.get_color(), ms=5)
    for ax, title in zip(axes, (metric.replace("avg", "average"), "success rate"), strict=True):
        ax.set_xscale("log")
        ax.set_xlabel("network evaluations per action chunk")
        ax.set_title(title)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    legend = "markers: o euler, s midpoint, * dopri5, X adaflow, D DDIM, P DDPM"
    fig.text(0.5, -0.02, legend, ha="center", fontsize=8)
    fig.tight_layout()
    fig.savefig(out_dir / "nfe_sweep.png", dpi=120, bbox_inches="tight")
    plt.close(fig)


DESCRIPTION = "Evaluate checkpoints in gym-pusht or cup over a grid of (solver, NFE) on fixed seeds."


def run(argv: list[str] | None = None) -> None:
    p = make_parser("lerobot-cot-nfe-sweep", DESCRIPTION)
    p.add_argument("checkpoints", nargs="*", type=Path, help="pretrained_model folders (cot or diffusion)")
    p.add_argument("--out", type=Path, required=True, help="folder for nfe_sweep.{json,md,png}")
    p.add_argument("--labels", default=None, help="comma-separated names, one per checkpoint")
    p.add_argument("--grid", default=None, help=f"cot default {COT_GRID!r}; diffusion default {DIFFUSION_GRID!r}")
    p.add_argument("--episodes", type=int, default=100, help="episodes for settings with NFE <= --low-nfe-max")
    p.add_argument("--episodes-high-nfe", type=int, default=50, help="episodes for the other settings")
    p.add_argument("--low-nfe-max", type=int, default=2, help="settings up to this NFE get --episodes")
    p.add_argument("--seed", type=int, default=100_000, help="first env seed (same for every setting)")
    p.add_argument("--batch-size", type=int, default=50, help="parallel envs (LeRobot's eval.batch_size)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--env", default="pusht", choices=list(ENVS), help="gym-pusht, or dm_control's ball-in-cup")
    p.add_argument("--episode-length", type=int, default=None, help="env steps per episode (default: pusht 300, cup 200)")
    p.add_argument("--noise-seeds", type=int, default=1, help="torch seeds per setting, on the same env seeds")
    p.add_argument("--merge", nargs="*", type=Path, default=[], help="nfe_sweep.json files to add to the report")
    a = p.parse_args(argv)
    if not a.checkpoints and not a.merge:
        p.error("give checkpoints to sweep and/or --merge JSON files")
    labels = a.labels.split(",") if a.labels else [None] * len(a.checkpoints)
    if len(labels) != len(a.checkpoints):
        p.error(f"--labels has {len(labels)} names for {len(a.checkpoints)} checkpoints")
    results = []
    for f in a.merge:
        results.extend(load_results(f)["checkpoints"])
    for ck, label in zip(a.checkpoints, labels, strict=True):
        results.append(
            sweep_checkpoint(
                ck, a.grid, a.episodes, a.episodes_high_nfe, low_nfe_max=a.low_nfe_max, start_seed=a.seed, batch_size=a.batch_size,
                device=a.device, label=label, episode_length=a.episode_length or ENVS[a.env], env=a.env,
                noise_seeds=a.noise_seeds,
            )
        )
    write_report(results, a.out)
    print(f"wrote {a.out}/nfe_sweep.json, nfe_sweep.md, nfe_sweep.png")


# the console script: user errors print one line (see lerobot_cot.cli.one_line_errors)
main = one_line_errors("lerobot-cot-nfe-sweep")(run)


if __name__ == "__main__":
    main()
