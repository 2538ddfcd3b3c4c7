"""Push-T from the real demonstrations: converter against gym-pusht, the in-memory data path against
LeRobotDataset, and the configs/ files driven through lerobot-train, lerobot-eval, the NFE sweep, the
Hub push (intercepted) and --resume from the saved train_config.json."""

import json
import re
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from helpers import BIN, PUSHT_ZARR, SMALL_ARGS, needs_pusht_demos, offline_env, run

ROOT = Path(__file__).resolve().parents[1]
ZARR = PUSHT_ZARR
pytestmark = [needs_pusht_demos, pytest.mark.slow]  # converts demonstrations, trains, runs LeRobot's tools
N_EPISODES = 3


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    from lerobot_cot.data.pusht_convert import convert

    root = tmp_path_factory.mktemp("pusht") / "pusht3"
    convert(ZARR, root, repo_id="local/pusht3", num_episodes=N_EPISODES)
    return root


def _zarr():
    import zarr

    return zarr.open(str(ZARR), mode="r")


def test_converter_matches_gym_pusht(converted):
    from lerobot.datasets import LeRobotDataset

    from lerobot_cot.data.pusht_convert import make_pusht_env, set_recorded_state

    z = _zarr()
    ends = z["meta/episode_ends"][:N_EPISODES]
    ds = LeRobotDataset("local/pusht3", root=converted)
    assert ds.num_episodes == N_EPISODES and ds.num_frames == int(ends[-1])
    assert ds.meta.features["observation.image"]["shape"] == (96, 96, 3)
    assert ds.meta.features["observation.environment_state"]["shape"] == (16,)

    kp_env = make_pusht_env("environment_state_agent_pos")
    px_env = make_pusht_env("pixels_agent_pos")
    kp_env.reset(seed=0)
    px_env.reset(seed=0)
    states, actions, images = z["data/state"], z["data/action"], z["data/img"]
    starts = np.concatenate([[0], ends[:-1]])
    checked = 0
    for s, e in zip(starts, ends, strict=True):
        for i in sorted({int(s), int(s) + 1, (int(s) + int(e)) // 2, int(e) - 2, int(e) - 1}):
            item = ds[i]
            set_recorded_state(kp_env, states[i])
            obs = kp_env.unwrapped.get_obs()
            np.testing.assert_allclose(item["observation.environment_state"].numpy(), obs["environment_state"], atol=1e-3)
            np.testing.assert_allclose(item["observation.state"].numpy(), obs["agent_pos"], atol=1e-3)
            np.testing.assert_allclose(item["action"].numpy(), actions[i], atol=1e-4)
            # the stored frame is the recorded one; gym-pusht's own render of the state must agree
            set_recorded_state(px_env, states[i])
            render = px_env.unwrapped.get_obs()["pixels"].astype(np.float64)
            stored = item["observation.image"].permute(1, 2, 0).numpy() * 255.0
            assert np.abs(stored - images[i]).max() <= 0.51  # uint8 rounding of the recording
            assert np.abs(render - stored).mean() < 1.0, f"frame {i}: image differs from gym-pusht's render"
            # reward/success: gym-pusht's score of the state the action led to (the next frame)
            nxt = i + 1 if i < e - 1 else i
            set_recorded_state(kp_env, states[nxt])
            cov = kp_env.unwrapped._get_coverage()
            assert item["next.reward"].item() == pytest.approx(min(cov / 0.95, 1.0), abs=1e-5)
            assert bool(item["next.success"].item()) == (cov > 0.95)
            assert bool(item["next.done"].item()) == (i == e - 1)
            checked += 1
    assert checked >= 3 * N_EPISODES
    # each demonstration ends with the T on target: gym-pusht rewards it > 0.8 (coverage > 0.76);
    # a misplaced block (e.g. gym-pusht's own reset_to_state order) scores ~0.3-0.6 on these
    rewards = torch.stack([ds[i]["next.reward"] for i in range(ds.num_frames)]).squeeze(-1).numpy()
    for s, e in zip(starts, ends, strict=True):
        assert rewards[s:e].max() > 0.8


def test_converter_refuses_bad_input(tmp_path, converted):
    from lerobot_cot.data.pusht_convert import convert

    with pytest.raises(FileExistsError, match="exists"):
        convert(ZARR, converted, num_episodes=1)
    with pytest.raises(ValueError, match=r"--episodes must be in \[1, 206\]"):
        convert(ZARR, tmp_path / "x", num_episodes=0)
    with pytest.raises(FileNotFoundError, match="not a Push-T replay zarr"):
        convert(tmp_path, tmp_path / "y")


def test_converter_without_images(tmp_path):
    from lerobot.datasets import LeRobotDataset

    from lerobot_cot.data.pusht_convert import main

    main([str(ZARR), str(tmp_path / "kp"), "--episodes", "1", "--repo-id", "local/kp", "--no-images"])
    ds = LeRobotDataset("local/kp", root=tmp_path / "kp")
    assert "observation.image" not in ds.meta.features and ds.meta.camera_keys == []
    assert ds.num_frames == int(_zarr()["meta/episode_ends"][0])
    assert ds[0]["observation.environment_state"].shape == (16,)


def test_in_memory_frames_equal_lerobot_dataset(converted):
    from lerobot.datasets import LeRobotDataset

    from lerobot_cot.data.fast_data import InMemoryFrames

    dt = {
        "observation.state": [-0.1, 0.0],
        "observation.environment_state": [-0.1, 0.0],
        "observation.image": [-0.1, 0.0],
        "action": [round(-0.1 + 0.1 * k, 4) for k in range(16)],
    }
    ds = LeRobotDataset("local/pusht3", root=converted, delta_timestamps=dt)
    mem = InMemoryFrames(ds)
    assert len(mem) == len(ds)
    ends = ds.meta.episodes["dataset_to_index"]
    idx = sorted({0, 1, 2, len(ds) - 1, len(ds) - 2, *[int(e) - 1 for e in ends], *[int(e) for e in ends[:-1]]})
    idx += list(np.random.default_rng(0).integers(0, len(ds), 10))
    for i in idx:
        a, b = mem[int(i)], ds[int(i)]
        expected = set(b) - {"observation.image", "observation.image_is_pad"}
        assert set(a) == expected
        for k in expected:
            if isinstance(b[k], torch.Tensor):
                assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
                assert torch.equal(a[k], b[k]), (i, k)
            else:
                assert a[k] == b[k]
    assert mem.meta is ds.meta  # the sampler reads episode bounds through the wrapper


# ------------------------------------------------------------------------------------------------------
# configs/ through LeRobot's tools

SMALL_KP = SMALL_ARGS
# LeRobot's DiffusionConfig shares only the U-Net's sizes with the tiny preset
SMALL_DP = [a for a in SMALL_ARGS if a.split('=')[0] in ('--policy.down_dims', '--policy.kernel_size', '--policy.n_groups')]


def _train(config: str, converted: Path, env: dict, *extra: str, fast: bool = False) -> str:
    cmd = [sys.executable, "-m", "lerobot_cot.data.fast_data"] if fast else [str(BIN / "lerobot-train")]
    return run(
        cmd
        + [
            f"--config_path={ROOT / 'configs' / config}",
            "--dataset.repo_id=local/pusht3",
            f"--dataset.root={converted}",
            "--batch_size=8",
            "--log_freq=1",
            "--wandb.enable=false",
            *extra,
        ],
        env,
    )


def _eval_keypoints(ckpt: Path, out: Path, env: dict, episodes: int, length: int) -> dict:
    """lerobot-eval on gym-pusht's keypoint observations; returns eval_info.json's overall metrics."""
    run(
        [
            str(BIN / "lerobot-eval"), f"--policy.path={ckpt}", "--env.type=pusht",
            "--env.obs_type=environment_state_agent_pos", f"--env.episode_length={length}",
            f"--eval.n_episodes={episodes}", f"--eval.batch_size={episodes}", "--eval.use_async_envs=false",
            f"--output_dir={out}",
        ],
        env,
    )  # fmt: skip
    return json.loads((out / "eval_info.json").read_text())["overall"]


@pytest.fixture(scope="module")
def cot_run(tmp_path_factory, converted):
    tmp = tmp_path_factory.mktemp("pusht_cot")
    env = offline_env(tmp)
    out = _train(
        "pusht_keypoints_cot.json", converted, env, "--steps=3", "--save_freq=3",
        f"--output_dir={tmp / 'out'}", "--policy.num_clusters=4", *SMALL_KP,
    )
    return tmp, env, out


def test_config_trains_and_evaluates(cot_run):
    tmp, env, out = cot_run
    assert "COT: fitting the condition coupler on local/pusht3" in out
    assert re.search(r"step:3 .*loss:\d+\.\d+.*cost_after:\d+\.\d+", out), out[-3000:]
    ckpt = tmp / "out" / "checkpoints" / "last" / "pretrained_model"
    cfg = json.loads((ckpt / "config.json").read_text())
    assert cfg["type"] == "cot" and sorted(cfg["input_features"]) == [
        "observation.environment_state",
        "observation.state",
    ]
    overall = _eval_keypoints(ckpt, tmp / "eval", env, episodes=2, length=20)
    assert overall["n_episodes"] == 2 and 0.0 <= overall["avg_max_reward"] <= 1.0


def test_nfe_sweep_measures_nfe_and_writes_report(cot_run):
    tmp, env, _ = cot_run
    ckpt = tmp / "out" / "checkpoints" / "last" / "pretrained_model"
    out = run(
        [
            str(BIN / "lerobot-cot-nfe-sweep"), str(ckpt), f"--out={tmp / 'sweep'}", "--labels=cot",
            "--grid=euler:1,midpoint:2,dopri5", "--episodes=2", "--episodes-high-nfe=1", "--batch-size=2",
            "--episode-length=16",
        ],
        env,
    )
    rep = json.loads((tmp / "sweep" / "nfe_sweep.json").read_text())["checkpoints"][0]
    rows = {r["solver"]: r for r in rep["results"]}
    assert rows["euler"]["nfe_per_chunk"] == 1.0 and rows["midpoint"]["nfe_per_chunk"] == 2.0
    assert rows["dopri5"]["nfe_per_chunk"] >= 6  # adaptive: at least one accepted step of 6 stages
    assert rows["euler"]["n_episodes"] == 2 and rows["dopri5"]["n_episodes"] == 1
    for r in rows.values():  # one figure per episode, for paired comparisons; they average to the row's
        assert len(r["per_episode_max_reward"]) == r["n_episodes"]
        assert abs(sum(r["per_episode_max_reward"]) / r["n_episodes"] - r["avg_max_reward"]) < 1e-4
    assert (tmp / "sweep" / "nfe_sweep.png").stat().st_size > 1000
    assert "| cot | cot (cot) | midpoint 2 | 2.0 | 2 |" in (tmp / "sweep" / "nfe_sweep.md").read_text(), out


def test_diffusion_config_and_its_step_sweep(tmp_path, converted):
    env = offline_env(tmp_path)
    _train(
        "pusht_keypoints_diffusion.json", converted, env, "--steps=2", "--save_freq=2",
        f"--output_dir={tmp_path / 'out'}", *SMALL_DP, fast=True,
    )
    ckpt = tmp_path / "out" / "checkpoints" / "last" / "pretrained_model"
    run(
        [
            str(BIN / "lerobot-cot-nfe-sweep"), str(ckpt), f"--out={tmp_path / 'sweep'}", "--grid=ddim:2,ddpm:5",
            "--episodes=1", "--episodes-high-nfe=1", "--batch-size=1", "--episode-length=8",
        ],
        env,
    )
    rows = json.loads((tmp_path / "sweep" / "nfe_sweep.json").read_text())["checkpoints"][0]["results"]
    assert [(r["solver"], r["nfe_per_chunk"]) for r in rows] == [("ddim", 2.0), ("ddpm", 5.0)]


def test_resume_from_saved_train_config_continues_the_loss(tmp_path, converted):
    """A run cut back to its step-20 checkpoint and resumed from the train_config.json saved there
    continues at the loss level of the uninterrupted run (well below where training started), without
    refitting the coupler. (Not bit-exact: LeRobot's trainer draws from the restored RNG once more when
    it rebuilds the data loader, so the noise differs.)"""
    import os
    import shutil

    env = offline_env(tmp_path)
    straight = _train(
        "pusht_keypoints_cot.json", converted, env, "--steps=40", "--save_freq=20",
        f"--output_dir={tmp_path / 'a'}", "--policy.num_clusters=4", "--policy.optimizer_lr=3e-3",
        "--policy.scheduler_warmup_steps=0", "--batch_size=32", *SMALL_KP,
    )
    shutil.copytree(tmp_path / "a", tmp_path / "b", symlinks=True)
    ckpts = tmp_path / "b" / "checkpoints"
    shutil.rmtree(ckpts / "000040")
    os.remove(ckpts / "last")
    os.symlink("000020", ckpts / "last")
    cfg_path = ckpts / "last" / "pretrained_model" / "train_config.json"
    resumed = run(
        [str(BIN / "lerobot-train"), f"--config_path={cfg_path}", "--resume=true", f"--output_dir={tmp_path / 'b'}"],
        env,
    )
    assert "COT: fitting" not in resumed
    assert not re.search(r"step:20 ", resumed) and re.search(r"step:21 ", resumed)

    def mean_loss(text: str, steps: range) -> float:
        found = [re.search(rf"step:{s} .*?loss:([0-9.]+)", text) for s in steps]
        assert all(found), text[-3000:]
        return float(np.mean([float(m.group(1)) for m in found]))

    start = mean_loss(straight, range(1, 6))
    after = mean_loss(straight, range(21, 31))
    again = mean_loss(resumed, range(21, 31))
    assert after < 0.7 * start, (start, after)  # training did make progress by step 20
    assert abs(again - after) < 0.25 * after, (start, after, again)


def test_hub_push_uploads_the_folder_that_loads_and_evaluates(tmp_path, converted):
    """--policy.push_to_hub=true: intercept HfApi, keep what would be uploaded, then evaluate that folder."""
    env = offline_env(tmp_path)
    captured = tmp_path / "uploaded"
    shim = tmp_path / "shim"
    shim.mkdir()
    (shim / "sitecustomize.py").write_text(
        "import shutil, types, huggingface_hub\n"
        f"DEST = {str(captured)!r}\n"
        "def create_repo(self, repo_id, **kw):\n"
        "    return types.SimpleNamespace(repo_id=repo_id)\n"
        "def upload_folder(self, *, repo_id, folder_path, allow_patterns=None, ignore_patterns=None, **kw):\n"
        "    import fnmatch, os, pathlib\n"
        "    src = pathlib.Path(folder_path)\n"
        "    for f in src.rglob('*'):\n"
        "        rel = f.relative_to(src).as_posix()\n"
        "        ok = f.is_file() and (not allow_patterns or any(fnmatch.fnmatch(rel, p) for p in allow_patterns))\n"
        "        if ok and not any(fnmatch.fnmatch(rel, p) for p in (ignore_patterns or [])):\n"
        "            (pathlib.Path(DEST) / rel).parent.mkdir(parents=True, exist_ok=True)\n"
        "            shutil.copy(f, pathlib.Path(DEST) / rel)\n"
        "    with open(os.path.join(DEST, 'uploads.log'), 'a') as log: log.write(f'{repo_id} {src}\\n')\n"
        "    return types.SimpleNamespace(repo_url=types.SimpleNamespace(url=f'https://hf.co/{repo_id}'))\n"
        "huggingface_hub.HfApi.create_repo = create_repo\n"
        "huggingface_hub.HfApi.upload_folder = upload_folder\n"
        "huggingface_hub.ModelCard.validate = lambda self, **kw: None  # a Hub call\n"
    )
    captured.mkdir()
    env = {**env, "PYTHONPATH": f"{shim}:{env.get('PYTHONPATH', '')}"}
    _train(
        "pusht_keypoints_cot.json", converted, env, "--steps=2", "--save_freq=2",
        f"--output_dir={tmp_path / 'out'}", "--policy.num_clusters=4", *SMALL_KP,
        "--policy.push_to_hub=true", "--policy.repo_id=someone/cot_pusht_test",
    )
    uploads = (captured / "uploads.log").read_text().splitlines()
    assert uploads and all(u.startswith("someone/cot_pusht_test ") for u in uploads)
    card = (captured / "README.md").read_text()
    assert "- cot" in card and "local/pusht3" in card
    assert "coupling" in card and "num_clusters" in card
    # what was uploaded is a complete checkpoint: it loads with --policy.path and evaluates
    local = tmp_path / "out" / "checkpoints" / "last" / "pretrained_model"
    from safetensors.torch import load_file

    a, b = load_file(captured / "model.safetensors"), load_file(local / "model.safetensors")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert _eval_keypoints(captured, tmp_path / "eval", env, episodes=1, length=8)["n_episodes"] == 1

