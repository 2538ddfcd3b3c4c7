"""The PPO expert of the ``cup`` task (stable-baselines3), trained on the 8-dimensional physics state.

The COT paper's demonstrations come from a PPO agent run on the task; stable-baselines3 is the maintained
PPO on the registry, and its MLP policy on an 8-number state trains on a CPU. Training is resumable: a
checkpoint (``ppo_<steps>.zip`` with its ``vecnormalize_<steps>.pkl`` observation statistics) every
``save_every`` environment steps, and a rerun continues from the newest one; the episode returns go to
``monitor.csv`` and the evaluations to ``curve.json``.

    python -m lerobot_cot.envs.cup.expert OUT --steps 1000000

``--reevaluate`` evaluates every checkpoint again (and the final one) without training, e.g. after a
change of the env's success rule; each evaluation seeds its own sampling, so it repeats exactly.
"""

from __future__ import annotations

import argparse
import json
import re
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

from lerobot_cot.cli import require

EVAL_SEED = 10_000  # the paper's test seeds, as the policies' evaluation


def _sb3():
    return require("stable_baselines3", "cup", "the cup expert")


def make_train_env(n_envs: int, seed: int, monitor: Path | None = None):
    """``n_envs`` state envs that keep running after a catch (the reward is holding the ball)."""
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    from lerobot_cot.envs.cup.env import BallInCupEnv

    def one(i: int):
        def build():
            env = FlatState(BallInCupEnv(obs_type="state", render_mode=None, terminate_on_success=False))
            if monitor is not None and i == 0:
                env = Monitor(env, str(monitor), override_existing=False)
            env.reset(seed=seed + i)
            return env

        return build

    return DummyVecEnv([one(i) for i in range(n_envs)])


class FlatState(gym.ObservationWrapper):
    """The 8-number physics state (cup and ball, ``STATE_NAMES``) as a flat float32 Box, for an MLP policy."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(8,), dtype=np.float32)

    def observation(self, obs: dict) -> np.ndarray:
        return self.env.unwrapped.state().astype(np.float32)


def checkpoints(out: Path) -> list[int]:
    """Steps of the checkpoints in ``out``, oldest first."""
    found = [int(m.group(1)) for p in out.glob("ppo_*.zip") if (m := re.fullmatch(r"ppo_(\d+)\.zip", p.name))]
    return sorted(s for s in found if (out / f"vecnormalize_{s}.pkl").is_file())


def load(out: Path, step: int | None = None, n_envs: int = 1, seed: int = 0):
    """The PPO model and its observation normaliser at ``step`` (default: the newest checkpoint)."""
    sb3 = _sb3()
    from stable_baselines3.common.vec_env import VecNormalize

    steps = checkpoints(out)
    if not steps:
        raise FileNotFoundError(f"{out} holds no PPO checkpoint (ppo_<steps>.zip + vecnormalize_<steps>.pkl)")
    step = steps[-1] if step is None else step
    venv = VecNormalize.load(str(out / f"vecnormalize_{step}.pkl"), make_train_env(n_envs, seed))
    model = sb3.PPO.load(str(out / f"ppo_{step}.zip"), env=venv, device="cpu")
    return model, venv


def act(model, venv, state: np.ndarray, deterministic: bool) -> np.ndarray:
    """The expert's action for one raw 8-dimensional state (normalised as in training)."""
    obs = venv.normalize_obs(state[None].astype(np.float32))
    action, _ = model.predict(obs, deterministic=deterministic)
    return np.clip(action[0], -1.0, 1.0)


def evaluate(model, venv, episodes: int, seed: int, deterministic: bool) -> dict:
    """Success rate (ball in the cup at any step) and catch steps over ``episodes`` seeded episodes."""
    import torch

    from lerobot_cot.envs.cup.env import BallInCupEnv

    env = BallInCupEnv(obs_type="state", render_mode=None)
    catches = []
    with torch.random.fork_rng():  # seeded sampling that leaves training's random stream alone
        torch.manual_seed(seed)
        for e in range(episodes):
            obs, info = env.reset(seed=seed + e)
            steps, done = 0, False
            while not done:
                obs, _, terminated, truncated, info = env.step(act(model, venv, env.state(), deterministic))
                steps, done = steps + 1, terminated or truncated
            catches.append(steps if info["is_success"] else None)
    caught = [c for c in catches if c is not None]
    return {
        "episodes": episodes, "seed": seed, "deterministic": deterministic,
        "success": len(caught) / episodes, "mean_catch_step": float(np.mean(caught)) if caught else None,
    }  # fmt: skip


def evaluate_both(model, venv, episodes: int) -> dict:
    """Success with the sampled actions and with their mean, over ``episodes`` from env seed 10000."""
    return {"stochastic": evaluate(model, venv, episodes, EVAL_SEED, deterministic=False),
            "deterministic": evaluate(model, venv, episodes, EVAL_SEED, deterministic=True)}  # fmt: skip


def _success_line(row: dict) -> str:
    return (f"success {row['stochastic']['success']:.2f} (sampled) / "
            f"{row['deterministic']['success']:.2f} (mean action)")  # fmt: skip


def train(out: Path, steps: int, seed: int = 0, n_envs: int = 8, save_every: int = 100_000,
          eval_episodes: int = 20) -> Path:
    """Train (or continue) PPO in ``out`` up to ``steps`` environment steps; returns ``out``."""
    sb3 = _sb3()
    import torch
    from stable_baselines3.common.vec_env import VecNormalize

    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(1)
    done = checkpoints(out)
    curve_path = out / "curve.json"
    curve = json.loads(curve_path.read_text()) if curve_path.is_file() else []
    venv = make_train_env(n_envs, seed + 1000 * len(done), monitor=out / "monitor.csv")
    if done:
        venv = VecNormalize.load(str(out / f"vecnormalize_{done[-1]}.pkl"), venv)
        model = sb3.PPO.load(str(out / f"ppo_{done[-1]}.zip"), env=venv, device="cpu")
        print(f"cup expert: resuming from step {done[-1]}", flush=True)
    else:
        venv = VecNormalize(venv, norm_obs=True, norm_reward=True, gamma=0.99)
        model = sb3.PPO("MlpPolicy", venv, n_steps=256, batch_size=256, n_epochs=10, gamma=0.99,
                        gae_lambda=0.95, learning_rate=3e-4, ent_coef=0.0, seed=seed, device="cpu",
                        policy_kwargs={"net_arch": [256, 256]}, verbose=0)  # fmt: skip
    while model.num_timesteps < steps:
        start = time.time()
        chunk = min(save_every, steps - model.num_timesteps)
        model.learn(total_timesteps=chunk, reset_num_timesteps=False, progress_bar=False)
        step = model.num_timesteps
        model.save(str(out / f"ppo_{step}.zip"))
        venv.save(str(out / f"vecnormalize_{step}.pkl"))
        venv.training = False
        row = {"step": step, "seconds": round(time.time() - start, 1), **evaluate_both(model, venv, eval_episodes)}
        venv.training = True
        curve.append(row)
        curve_path.write_text(json.dumps(curve, indent=1))
        print(f"cup expert: step {step}: {_success_line(row)}, {row['seconds']} s", flush=True)
    return out


def reevaluate(out: Path, episodes: int = 20) -> list[dict]:
    """Evaluate every checkpoint in ``out`` again, as training did; ``curve.json`` keeps its seconds."""
    curve_path = out / "curve.json"
    old = {r["step"]: r for r in json.loads(curve_path.read_text())} if curve_path.is_file() else {}
    curve = []
    for step in checkpoints(out):
        model, venv = load(out, step)
        venv.training = False
        curve.append({"step": step, "seconds": old.get(step, {}).get("seconds"), **evaluate_both(model, venv, episodes)})
        print(f"cup expert: step {step}: {_success_line(curve[-1])}", flush=True)
    curve_path.write_text(json.dumps(curve, indent=1))
    return curve


def return_curve(out: Path, every: int = 100_000) -> list[dict]:
    """Mean episode return (steps in the cup, of 200) per ``every`` environment steps, from ``monitor.csv``.

    The monitor watches the first training env; its episodes are spread evenly over the newest
    checkpoint's steps (all envs together), which places each within a few hundred steps."""
    returns = []
    for line in (out / "monitor.csv").read_text().splitlines():
        try:
            returns.append(float(line.split(",")[0]))
        except ValueError:  # the monitor's header lines
            continue
    total = checkpoints(out)[-1]
    rows: dict[int, list[float]] = {}
    for k, r in enumerate(returns, start=1):
        rows.setdefault((k * total // len(returns) - 1) // every, []).append(r)
    return [{"steps_to": min((b + 1) * every, total), "episodes": len(v), "mean_return": float(np.mean(v))}
            for b, v in sorted(rows.items())]  # fmt: skip


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description="Train (or resume) the cup task's PPO expert.")
    p.add_argument("out", type=Path)
    p.add_argument("--steps", type=int, default=1_000_000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--n-envs", type=int, default=8)
    p.add_argument("--save-every", type=int, default=100_000)
    p.add_argument(
        "--final-episodes",
        type=int,
        default=100,
        help="episodes (env seeds from 10000) of the final success rate, written to final.json",
    )
    p.add_argument(
        "--reevaluate", action="store_true", help="evaluate every checkpoint again (curve.json) instead of training"
    )
    a = p.parse_args(argv)
    if a.reevaluate:
        reevaluate(a.out)
    else:
        train(a.out, a.steps, a.seed, a.n_envs, a.save_every)
    (a.out / "returns.json").write_text(json.dumps(return_curve(a.out), indent=1))
    if a.final_episodes > 0:
        final_evaluation(a.out, a.final_episodes)


def final_evaluation(out: Path, episodes: int = 100) -> dict:
    """The newest checkpoint's success over ``episodes`` episodes from env seed 10000, sampled and mean."""
    model, venv = load(out)
    venv.training = False
    row = {"step": checkpoints(out)[-1], **evaluate_both(model, venv, episodes)}
    (out / "final.json").write_text(json.dumps(row, indent=1))
    print(f"cup expert: step {row['step']}, {episodes} episodes: {_success_line(row)}", flush=True)
    return row


if __name__ == "__main__":
    main()
