"""The cup task (dm_control's ball-in-cup ``catch``): its LeRobot env config, the env's shapes, bounds,
seeding and success rule on hand-made states, and the PPO expert's resumable training."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("dm_control")

from lerobot_cot.envs.cup.configuration import CupEnvConfig  # noqa: E402
from lerobot_cot.envs.cup.env import BallInCupEnv, ball_in_cup  # noqa: E402
from lerobot_cot.envs.cup.task import BALL_NAMES, CUP_NAMES  # noqa: E402

# the ball's slide joints are relative to its rest point 0.35 below the cup's target: (0, 0.35) is in it
IN_CUP = [0.0, 0.0, 0.0, 0.35, 0.0, 0.0, 0.0, 0.0]


def test_config_features_follow_the_observation_type():
    state = CupEnvConfig()
    assert state.features["agent_pos"].shape == (4,) and state.features["environment_state"].shape == (4,)
    assert "pixels" not in state.features and state.state_names == CUP_NAMES
    assert state.features_map["agent_pos"] == "observation.state"
    assert state.features_map["environment_state"] == "observation.environment_state"
    pixels = CupEnvConfig(obs_type="pixels_agent_pos")
    assert pixels.features["pixels"].shape == (96, 96, 3) and pixels.features["agent_pos"].shape == (4,)
    assert pixels.features_map["pixels"] == "observation.image" and "environment_state" not in pixels.features
    for bad in (dict(obs_type="rgb"), dict(episode_length=0), dict(image_size=8)):
        with pytest.raises(ValueError, match=f"env.{next(iter(bad))}"):
            CupEnvConfig(**bad)


def test_reset_and_step_shapes_bounds_and_the_state():
    env = BallInCupEnv(render_mode=None)
    obs, info = env.reset(seed=0)
    assert (
        obs["agent_pos"].shape == (4,)
        and obs["environment_state"].shape == (4,)
        and info == {"is_success": False}
    )
    d = env.physics.data  # qpos / qvel: cup x, cup z, ball x, ball z
    assert np.array_equal(obs["agent_pos"], [d.qpos[0], d.qpos[1], d.qvel[0], d.qvel[1]])
    assert np.array_equal(obs["environment_state"], [d.qpos[2], d.qpos[3], d.qvel[2], d.qvel[3]])
    env.step(np.array([5.0, -5.0]))  # clipped to the action space, as dm_control's bounds
    assert np.allclose(env.physics.data.ctrl, [1.0, -1.0])
    pixels = BallInCupEnv(obs_type="pixels_agent_pos")
    obs, _ = pixels.reset(seed=0)
    assert obs["pixels"].shape == (96, 96, 3) and obs["pixels"].dtype == np.uint8 and obs["pixels"].std() > 0
    assert np.array_equal(obs["agent_pos"], pixels.state()[[0, 1, 4, 5]])  # the cup only
    assert pixels.render().shape == (256, 256, 3)


def _rollout(seed: int, steps: int = 30) -> np.ndarray:
    env = BallInCupEnv(render_mode=None)
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    states = [env.state()]
    for _ in range(steps):
        env.step(rng.uniform(-1, 1, 2))
        states.append(env.state())
    return np.stack(states)


def test_seeded_resets_reproduce_the_episode():
    assert np.array_equal(_rollout(7), _rollout(7))
    assert not np.array_equal(_rollout(7)[0], _rollout(8)[0])  # the ball starts elsewhere


def test_success_rule_on_hand_made_states():
    env = BallInCupEnv(render_mode=None)
    env.reset(seed=0)
    cases = {
        "in the cup": (IN_CUP, True),
        "in the cup, cup moved": ([0.1, 0.05, 0.1, 0.40, 0, 0, 0, 0], True),
        "above the cup": ([0, 0, 0, 0.65, 0, 0, 0, 0], False),
        "beside the cup": ([0, 0, 0.04, 0.35, 0, 0, 0, 0], False),
        "hanging below": ([0, 0, 0, 0, 0, 0, 0, 0], False),
    }
    for name, (state, inside) in cases.items():
        env.set_state(np.array(state, dtype=float))
        assert ball_in_cup(env.physics) is inside, name


def test_a_catch_ends_the_episode_and_counts_as_success():
    env = BallInCupEnv(render_mode=None)
    env.reset(seed=0)
    env.set_state(np.array(IN_CUP))
    _, reward, terminated, truncated, info = env.step(np.zeros(2))
    assert (reward, terminated, truncated, info["is_success"]) == (1.0, True, False, True)
    holding = BallInCupEnv(render_mode=None, terminate_on_success=False, episode_length=3)
    holding.reset(seed=0)
    holding.set_state(np.array(IN_CUP))
    holding.step(np.zeros(2))
    holding.set_state(np.zeros(8))  # out again: success is "in the cup at any step"
    _, reward, terminated, _, info = holding.step(np.zeros(2))
    assert (reward, terminated, info["is_success"]) == (0.0, False, True)
    *_, truncated, info = holding.step(np.zeros(2))
    assert truncated  # episode_length steps


def test_missing_extra_names_it(monkeypatch):
    """A MissingExtraError, which every command line prints as one line."""
    from lerobot_cot.cli import MissingExtraError
    from lerobot_cot.envs.cup import expert

    monkeypatch.setitem(sys.modules, "dm_control", None)
    monkeypatch.setitem(sys.modules, "dm_control.suite", None)
    with pytest.raises(MissingExtraError, match=r"pip install 'lerobot_policy_cot\[cup\]'"):
        BallInCupEnv()
    monkeypatch.setitem(sys.modules, "stable_baselines3", None)
    with pytest.raises(MissingExtraError, match=r"the cup expert needs 'stable_baselines3'.*\[cup\]"):
        expert.train(Path("unused"), steps=1)


def test_a_ball_that_starts_in_the_cup_is_no_catch_until_a_step_ends_there():
    """The official score reads the steps' rewards: success and the maximum reward agree."""
    env = BallInCupEnv(render_mode=None)
    _, info = env.reset(seed=10012)  # one of the evaluation starts with the ball already in the cup
    assert ball_in_cup(env.physics) and info["is_success"] is False
    env.set_state(np.zeros(8))  # knocked out before the first step ends
    _, reward, terminated, _, info = env.step(np.zeros(2))
    assert (reward, terminated, info["is_success"]) == (0.0, False, False)


@pytest.fixture(scope="module")
def tiny_expert(tmp_path_factory):
    """A PPO expert after 512 steps (a stand-in: it catches the ball by chance in some episodes)."""
    from lerobot_cot.envs.cup import expert

    out = tmp_path_factory.mktemp("cup_expert")
    expert.train(out, steps=512, n_envs=1, save_every=256, eval_episodes=1)
    return out


@pytest.mark.slow
def test_demos_write_a_dataset_deterministic_by_seed(tiny_expert, tmp_path):
    import torch
    from lerobot.datasets import LeRobotDataset

    from lerobot_cot.envs.cup.demos import generate

    first = generate(tmp_path / "a", tiny_expert, num_episodes=3, seed=0, repo_id="local/cup_a", max_tries=600)
    again = generate(tmp_path / "b", tiny_expert, num_episodes=3, seed=0, repo_id="local/cup_b", max_tries=600)
    other = generate(tmp_path / "c", tiny_expert, num_episodes=3, seed=1, repo_id="local/cup_c", max_tries=600)
    assert [e["seed"] for e in first["episodes"]] == [e["seed"] for e in again["episodes"]]
    assert [e["seed"] for e in first["episodes"]] != [e["seed"] for e in other["episodes"]]
    a = LeRobotDataset("local/cup_a", root=tmp_path / "a")
    b = LeRobotDataset("local/cup_b", root=tmp_path / "b")
    assert a.meta.total_episodes == 3 and a.meta.features["observation.state"]["names"] == CUP_NAMES
    assert a.meta.features["observation.environment_state"]["names"] == BALL_NAMES
    assert a.meta.fps == 50 and len(a) == sum(e["catch_step"] for e in first["episodes"])
    for key in ("observation.state", "observation.environment_state", "action"):  # every frame
        assert torch_equal(torch.stack(list(a.hf_dataset[key])), torch.stack(list(b.hf_dataset[key]))), key
    last = a[len(a) - 1]
    assert bool(last["next.success"]) and bool(last["next.done"])  # every kept episode ends at its catch
    with pytest.raises(FileExistsError):
        generate(tmp_path / "a", tiny_expert, num_episodes=1)


def torch_equal(x, y) -> bool:
    return bool((x == y).all())


@pytest.mark.slow
def test_expert_training_resumes_from_its_last_checkpoint(tiny_expert, tmp_path):
    import shutil

    from lerobot_cot.envs.cup import expert

    shutil.copytree(tiny_expert, tmp_path, dirs_exist_ok=True)
    assert expert.checkpoints(tmp_path) == [256, 512]
    model, venv = expert.load(tmp_path)
    state = _rollout(0, 0)[0]
    a = expert.act(model, venv, state, deterministic=True)
    assert a.shape == (2,) and np.all(np.abs(a) <= 1) and np.array_equal(a, expert.act(model, venv, state, True))
    expert.train(tmp_path, steps=768, n_envs=1, save_every=256, eval_episodes=1)  # continues, does not restart
    assert expert.checkpoints(tmp_path) == [256, 512, 768]
    curve = __import__("json").loads((tmp_path / "curve.json").read_text())
    assert [row["step"] for row in curve] == [256, 512, 768]
    again = expert.reevaluate(tmp_path, episodes=2)  # every checkpoint, seeded: it repeats exactly
    assert [r["step"] for r in again] == [256, 512, 768] and [r["seconds"] for r in again] == [r["seconds"] for r in curve]
    assert again == expert.reevaluate(tmp_path, episodes=2) and all(r["stochastic"]["episodes"] == 2 for r in again)
    returns = [float(line.split(",")[0]) for line in (tmp_path / "monitor.csv").read_text().splitlines()
               if line[:1].isdigit()]  # fmt: skip
    rows = expert.return_curve(tmp_path, every=400)
    assert [r["steps_to"] for r in rows][-1] == 768 and sum(r["episodes"] for r in rows) == len(returns) >= 3
    assert np.isclose(sum(r["mean_return"] * r["episodes"] for r in rows), sum(returns))


def test_expert_training_from_scratch_repeats_its_weights(tiny_expert, tmp_path):
    """The docs say a run from scratch gives the same expert again (and so the same demonstrations); a
    second seed gives another one."""
    import torch

    from lerobot_cot.envs.cup import expert

    expert.train(tmp_path / "again", steps=256, n_envs=1, save_every=256, eval_episodes=1)
    expert.train(tmp_path / "seed1", steps=256, seed=1, n_envs=1, save_every=256, eval_episodes=1)
    (first, venv_first), (again, venv_again), (other, _) = (
        expert.load(out, 256) for out in (tiny_expert, tmp_path / "again", tmp_path / "seed1")
    )
    first, again, other = (m.policy.state_dict() for m in (first, again, other))
    assert all(torch.equal(first[k], again[k]) for k in first)
    assert not all(torch.equal(first[k], other[k]) for k in first)
    assert np.array_equal(venv_first.obs_rms.mean, venv_again.obs_rms.mean)


@pytest.fixture(scope="module")
def tiny_demos(tiny_expert, tmp_path_factory):
    """Four demonstrations of the tiny expert (its lucky catches), as the demos tool writes them."""
    from lerobot_cot.envs.cup.demos import generate

    out = tmp_path_factory.mktemp("cup_demos") / "demos"
    generate(out, tiny_expert, num_episodes=4, seed=0, repo_id="local/cup", max_tries=800)
    return out


@pytest.mark.slow
def test_lerobot_train_then_lerobot_eval_on_cup(tiny_demos, tmp_path):
    """A tiny cot policy trained on cup demonstrations by lerobot-train, evaluated by lerobot-eval
    --env.type=cup with LeRobot's defaults (async envs, videos)."""
    from helpers import BIN, SMALL_ARGS, offline_env, run

    env = offline_env(tmp_path)
    run([str(BIN / "lerobot-train"), "--policy.type=cot", "--dataset.repo_id=local/cup", f"--dataset.root={tiny_demos}",
         "--policy.push_to_hub=false", "--policy.device=cpu", "--wandb.enable=false", "--steps=4", "--batch_size=8",
         "--save_freq=4", "--num_workers=0", "--policy.num_clusters=2", f"--output_dir={tmp_path / 'out'}",
         *SMALL_ARGS], env)  # fmt: skip
    ckpt = tmp_path / "out" / "checkpoints" / "last" / "pretrained_model"
    cfg = json.loads((ckpt / "config.json").read_text())
    assert cfg["input_features"]["observation.environment_state"]["shape"] == [4]
    run([str(BIN / "lerobot-eval"), f"--policy.path={ckpt}", "--env.type=cup", "--eval.n_episodes=2",
         "--eval.batch_size=2", "--policy.device=cpu", f"--output_dir={tmp_path / 'eval'}"], env)  # fmt: skip
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    overall = info["overall"]
    assert overall["n_episodes"] == 2 and 0 <= overall["pc_success"] <= 100
    assert 0 <= overall["avg_max_reward"] <= 1
    assert len(list((tmp_path / "eval" / "videos").rglob("*.mp4"))) == 2


@pytest.mark.slow
def test_cup_benchmark_quick_table_and_paired_difference(tiny_demos, tmp_path):
    """benchmarks/cup.py --quick: the paper's protocol (every setting on the same env seeds, twice) for the
    flows, Diffusion Policy and ACT, and COT - CFM paired by seed from the runs it recorded."""
    import subprocess

    root = Path(__file__).resolve().parents[1]
    cmd = [sys.executable, str(root / "benchmarks" / "cup.py"), "--quick", "--work", str(tmp_path / "work"),
           "--demos", str(tiny_demos), "--jobs", "independent:s1,cot:s1,diffusion:s1,act:s1",
           "--out", str(tmp_path / "out")]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900, cwd=root)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    runs = {r["name"]: r for r in json.loads((tmp_path / "out" / "runs.json").read_text())["runs"]}
    assert set(runs) == {"independent_s1", "cot_s1", "diffusion_s1", "act_s1"}
    settings = {n: [(x["solver"], x["nfe_setting"]) for x in r["sweep"]["results"]] for n, r in runs.items()}
    assert settings["cot_s1"] == settings["independent_s1"] == [("euler", 1), ("euler", 2), ("midpoint", 2), ("euler", 4)]
    assert settings["diffusion_s1"] == [("ddim", 4), ("ddim", 20), ("ddpm", 100)]
    assert settings["act_s1"] == [("act", 1)] and "objective" not in runs["act_s1"]
    assert json.loads((Path(runs["act_s1"]["sweep"]["path"].replace("<work>", str(tmp_path / "work"))) / "config.json")
                      .read_text())["type"] == "act"  # fmt: skip
    for name, r in runs.items():
        assert r["sweep"]["start_seed"] == 10_000 and r["sweep"]["env"] == "cup"
        noise = 1 if name == "act_s1" else 2  # ACT samples no noise: one pass over the env seeds
        assert all(x["n_episodes"] == 2 * noise and x.get("noise_seeds", 1) == noise for x in r["sweep"]["results"])
    table = (tmp_path / "out" / "table.md").read_text()
    assert [line.split(" | ")[3] for line in table.splitlines() if line.startswith("| ACT | ")] == ["act 1"]
    paired = [line for line in table.splitlines() if line.startswith("| flow | ")]
    assert len(paired) == 4
    for line in paired:
        solver, nfe = line.split(" | ")[1].split()
        cot, cfm = ({(x["solver"], x["nfe_setting"]): x["success_rate"] for x in runs[n]["sweep"]["results"]}
                    for n in ("cot_s1", "independent_s1"))  # fmt: skip
        assert line.split(" | ")[3] == f"{cot[(solver, int(nfe))] - cfm[(solver, int(nfe))]:+.3f}"
    # --evaluate-only trains nothing and, with the sweep moved away, evaluates the same checkpoint again
    work = tmp_path / "work"
    (work / "sweep" / "independent_s1").rename(work / "old_sweep")
    trained = sorted(p.name for p in (work / "train" / "independent_s1" / "checkpoints").iterdir())
    again = subprocess.run([*cmd[:-4], "--jobs", "independent:s1", "--evaluate-only", "--out", str(tmp_path / "again")],
                           capture_output=True, text=True, timeout=900, cwd=root)  # fmt: skip
    assert again.returncode == 0, again.stdout[-3000:] + again.stderr[-3000:]
    assert sorted(p.name for p in (work / "train" / "independent_s1" / "checkpoints").iterdir()) == trained
    redo = json.loads((tmp_path / "again" / "runs.json").read_text())["runs"][0]["sweep"]["results"]
    assert [x["success_rate"] for x in redo] == [x["success_rate"] for x in runs["independent_s1"]["sweep"]["results"]]
    missing = subprocess.run([*cmd[:-4], "--jobs", "cot:s2", "--evaluate-only"], capture_output=True, text=True,
                             timeout=300, cwd=root)  # fmt: skip
    assert missing.returncode != 0 and "cot_s2 has no checkpoint" in missing.stderr


def test_each_budget_run_is_evaluated_at_its_own_objectives_setting():
    """The flow at midpoint 2, Diffusion Policy at DDIM 20, the one-step objectives at euler 1: a shortcut
    run judged at midpoint 2 (not one of its settings) would pick its budget from the wrong curve."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import cup

    assert cup.budget_grid("independent", ["--seed=1000"]) == "midpoint:2"
    assert cup.budget_grid("cot", ["--policy.objective=flow"]) == "midpoint:2"
    assert cup.budget_grid("diffusion", ["--seed=1000"]) == "ddim:20"
    assert cup.budget_grid("act", ["--seed=1000"]) == "act:1"
    for objective in ("shortcut", "meanflow"):
        assert cup.budget_grid("independent", ["--seed=1", f"--policy.objective={objective}"]) == "euler:1"


def test_paired_table_keeps_one_objectives_two_budgets_apart():
    """Shortcut runs at 4,000 steps (variant `shortcut`) and at 10,000 (`shortcut10k`) are two rows of
    COT − CFM, each averaged over its own seeds, never one mean over both budgets."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import cup

    def run(method: str, variant: str, seed: int, steps: int, rate: float) -> dict:
        results = [{"solver": "euler", "nfe_setting": 1, "success_rate": rate}]
        return {"method": method, "variant": variant, "seed": seed, "steps": steps, "objective": "shortcut",
                "sweep": {"results": results}}  # fmt: skip

    runs = [run("independent", "shortcut", 1000, 4000, 0.8), run("cot", "shortcut", 1000, 4000, 0.7),
            run("independent", "shortcut10k", 1000, 10000, 0.9), run("cot", "shortcut10k", 1000, 10000, 0.95),
            run("independent", "shortcut10k", 2000, 10000, 0.9), run("cot", "shortcut10k", 2000, 10000, 0.8)]  # fmt: skip
    rows = [line.split(" | ") for line in cup.seed_table(runs).splitlines() if line.startswith("| shortcut")]
    assert [(r[0], r[2], r[4]) for r in rows] == [
        ("| shortcut", "1000", "-0.100 |"),
        ("| shortcut (shortcut10k)", "1000, 2000", "-0.025 ± 0.075 |"),
    ]
