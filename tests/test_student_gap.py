"""benchmarks/student_gap.py: the paired rollout comparison, the demonstration frames it draws, and the
regression error of a student against its teacher's endpoint from the same noise."""

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from helpers import config_for
from lerobot_cot.policy.modeling_cot import CotPolicy
from lerobot_cot.policy.processor_cot import make_cot_pre_post_processors

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import student_gap  # noqa: E402

ZARR = ROOT.parent / "shared" / "data" / "pusht_cchi_v7_replay.zarr"


def test_rollouts_are_compared_episode_by_episode():
    s = {"per_episode_max_reward": [0.9, 0.2, 0.5, 1.0]}
    t = {"per_episode_max_reward": [0.9, 0.8, 0.3, 0.95]}
    r = student_gap.paired_rollouts(s, t, 200000)
    assert r["n_episodes"] == 4 and r["mean_difference"] == pytest.approx((0 - 0.6 + 0.2 + 0.05) / 4)
    assert (r["student_loses"], r["student_wins"]) == (1, 1)  # seed 200001 by 0.6; seed 200002 by 0.2
    assert r["teacher_on_lost"] == pytest.approx(0.8) and r["student_on_lost"] == pytest.approx(0.2)
    assert r["worst"][0] == {"seed": 200001, "student": 0.2, "teacher": 0.8}


def test_the_student_is_paired_with_another_policys_setting_on_the_same_episodes(tmp_path):
    import json

    row = lambda solver, nfe, v: {"solver": solver, "nfe_setting": nfe, "per_episode_max_reward": v}  # noqa: E731
    dp = {"checkpoints": [{"start_seed": 200000, "results": [row("ddim", 10, [0.1, 0.1]), row("ddpm", 100, [0.5, 1.0])]}]}
    (tmp_path / "dp.json").write_text(json.dumps(dp))
    s = {"per_episode_max_reward": [0.9, 0.7]}
    r = student_gap.against_rollouts(s, tmp_path / "dp.json", "ddpm:100", 200000)
    assert r["teacher_mean"] == pytest.approx(0.75) and r["mean_difference"] == pytest.approx(0.05)
    assert (r["student_loses"], r["student_wins"], r["setting"]) == (1, 1, "ddpm:100")
    with pytest.raises(ValueError, match="other env seeds"):
        student_gap.against_rollouts(s, tmp_path / "dp.json", "ddpm:100", 100000)
    with pytest.raises(ValueError, match="no ddpm 10 row"):
        student_gap.against_rollouts(s, tmp_path / "dp.json", "ddpm:10", 200000)
    with pytest.raises(ValueError, match="the same episodes"):
        student_gap.against_rollouts({"per_episode_max_reward": [0.9]}, tmp_path / "dp.json", "ddpm:100", 200000)


def test_a_sweep_without_per_episode_figures_is_refused(tmp_path):
    import json

    path = tmp_path / "nfe_sweep.json"
    row = {"solver": "euler", "nfe_setting": 1, "avg_max_reward": 0.5}
    path.write_text(json.dumps({"checkpoints": [{"results": [row]}]}))
    with pytest.raises(ValueError, match="per_episode_max_reward"):
        student_gap.sweep_row(path, "euler", 1)
    with pytest.raises(ValueError, match="no euler 4 row"):
        student_gap.sweep_row(path, "euler", 4)


@pytest.mark.skipif(not ZARR.exists(), reason="needs ../shared/data (the Push-T demonstrations)")
def test_demonstration_frames_come_from_their_episodes_with_history_clamped_at_the_start():
    import zarr

    root = zarr.open(str(ZARR), mode="r")
    ends = np.asarray(root["meta/episode_ends"][:])
    state = np.asarray(root["data/state"][: ends[1]])
    obs, frames = student_gap.demo_observations(ZARR, range(1, 2), 1000, 2, seed=0)  # all of episode 1
    assert list(frames) == list(range(ends[0], ends[1]))
    got = obs["observation.state"].numpy()
    assert np.allclose(got[:, 1], state[frames, :2]) and np.allclose(got[1:, 0], state[frames[:-1], :2])
    assert np.allclose(got[0, 0], got[0, 1])  # the first frame has no past: its own state twice
    assert obs["observation.environment_state"].shape == (len(frames), 2, 16)


def _constant_field(meta, path: Path, value: float) -> Path:
    """A meanflow policy whose network outputs ``value`` everywhere, saved with its normaliser: every
    euler step count then lands on ``x0 + value``."""
    cfg = config_for(meta, coupling="independent", objective="meanflow", clip_actions=False)
    policy = CotPolicy(cfg)
    with torch.no_grad():
        last = policy.model.unet.final_conv[-1]
        last.weight.zero_()
        last.bias.fill_(value)
        if policy.ema_model is not None:
            policy.ema_model.load_state_dict(policy.model.state_dict())
    policy.save_pretrained(path)
    for processor in make_cot_pre_post_processors(cfg, meta.stats):
        processor.save_pretrained(path)
    return path


def test_regression_error_compares_the_students_one_step_with_the_teachers_four_from_the_same_noise(
    tiny_state_ds, tmp_path
):
    teacher = _constant_field(tiny_state_ds, tmp_path / "teacher", 0.3)
    g = torch.Generator().manual_seed(0)
    raw = {"observation.state": torch.rand(5, 2, 2, generator=g),
           "observation.environment_state": torch.rand(5, 2, 4, generator=g)}  # fmt: skip
    same, same_run = student_gap.regression_errors(teacher, teacher, raw, noises=3, seed=0)
    assert np.allclose(same, 0.0, atol=1e-10) and np.allclose(same_run, 0.0, atol=1e-10)  # one step is four here
    off, off_run = student_gap.regression_errors(_constant_field(tiny_state_ds, tmp_path / "s", 0.5), teacher, raw, 3, 0)
    assert np.allclose(off, 0.2**2, rtol=1e-5) and np.allclose(off_run, 0.2**2, rtol=1e-5)
