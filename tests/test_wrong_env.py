"""A checkpoint meeting another env's observations stops with one line naming the feature and shapes.

Checked where a user meets it: ``lerobot-eval --policy.path=<maze checkpoint> --env.type=pusht`` (the
preprocessor's check step, at the first observation), ``lerobot-cot-nfe-sweep`` and
``lerobot-cot-maze-eval`` (before they build anything), each a subprocess whose stderr must hold the
line and no traceback.
"""

import json
import subprocess
import sys

import pytest
import torch
from lerobot.configs import FeatureType, PolicyFeature

from helpers import BIN, SMALL_NET, offline_env
from lerobot_cot.policy.configuration_cot import CotConfig
from lerobot_cot.policy.feature_check import CotObservationCheckStep, FeatureMismatchError, describe_mismatch
from lerobot_cot.policy.modeling_cot import CotPolicy
from lerobot_cot.policy.processor_cot import make_cot_pre_post_processors


def _checkpoint(path, inputs: dict[str, tuple[int, ...]]):
    """An untrained cot checkpoint (config, weights, processors) reading ``inputs``, 2-D actions."""
    types = {"observation.state": FeatureType.STATE, "observation.environment_state": FeatureType.ENV}
    cfg = CotConfig(
        input_features={k: PolicyFeature(types[k], s) for k, s in inputs.items()},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (2,))},
        coupling="independent", device="cpu", **SMALL_NET,
    )  # fmt: skip
    stats = {k: {"min": torch.zeros(s), "max": torch.ones(s)} for k, s in {**inputs, "action": (2,)}.items()}
    pre, post = make_cot_pre_post_processors(cfg, stats)
    CotPolicy(cfg).save_pretrained(path)
    pre.save_pretrained(path)
    post.save_pretrained(path)
    return path


MAZE = {"observation.state": (4,)}
PUSHT_KEYPOINTS = {"observation.state": (2,), "observation.environment_state": (16,)}


def _fails_with_one_line(cmd, tmp_path, expected: str) -> str:
    proc = subprocess.run(cmd, env=offline_env(tmp_path), capture_output=True, text=True, timeout=600)
    err = proc.stderr
    assert proc.returncode != 0, proc.stdout[-2000:] + err[-2000:]
    assert expected in err, err[-3000:]
    assert "Traceback" not in err, err[-3000:]
    assert "must match the size of tensor" not in err
    return err


@pytest.mark.slow
def test_lerobot_eval_of_a_maze_checkpoint_on_pusht(tmp_path):
    ckpt = _checkpoint(tmp_path / "maze_ckpt", MAZE)
    assert '"registry_name": "cot_observation_check"' in (ckpt / "policy_preprocessor.json").read_text()
    err = _fails_with_one_line(
        [str(BIN / "lerobot-eval"), f"--policy.path={ckpt}", "--env.type=pusht",
         "--env.obs_type=environment_state_agent_pos", "--eval.n_episodes=1", "--eval.batch_size=1",
         "--eval.use_async_envs=false", f"--output_dir={tmp_path / 'eval'}"],
        tmp_path, "observation.state: the checkpoint expects (4,), the environment gives (2,)",
    )  # fmt: skip
    assert "observation.environment_state" in err  # the extra feature is named too
    assert not (tmp_path / "eval" / "eval_info.json").exists()


@pytest.mark.slow
def test_nfe_sweep_of_a_maze_checkpoint(tmp_path):
    ckpt = _checkpoint(tmp_path / "maze_ckpt", MAZE)
    _fails_with_one_line(
        [str(BIN / "lerobot-cot-nfe-sweep"), str(ckpt), f"--out={tmp_path / 'sweep'}", "--episodes=1"],
        tmp_path, f"lerobot-cot-nfe-sweep: error: {ckpt}: observation.state: the checkpoint expects (4,), "
        "env 'pusht' gives (2,)",
    )  # fmt: skip


@pytest.mark.slow
def test_maze_eval_of_a_pusht_checkpoint(tmp_path):
    ckpt = _checkpoint(tmp_path / "pusht_ckpt", PUSHT_KEYPOINTS)
    err = _fails_with_one_line(
        [str(BIN / "lerobot-cot-maze-eval"), str(ckpt), f"--out={tmp_path / 'maze'}", "--rollouts=1"],
        tmp_path, "observation.state: the checkpoint expects (2,), env 'pointmaze' gives (4,)",
    )  # fmt: skip
    # maze-eval asks the env for the env-state copy the checkpoint reads, so the shapes are named
    assert "observation.environment_state: the checkpoint expects (16,), env 'pointmaze' gives (4,)" in err


def test_the_message_names_shapes_missing_and_extra_features():
    expected = {"observation.state": (4,), "observation.image": (3, 96, 96), "action": (2,)}
    given = {"observation.state": (2,), "observation.environment_state": (16,), "action": (2,)}
    msg = describe_mismatch(expected, given, "env 'pusht'")
    assert msg == (
        "observation.state: the checkpoint expects (4,), env 'pusht' gives (2,); missing from env 'pusht': "
        "observation.image; env 'pusht' also gives observation.environment_state (not read by this checkpoint)"
    )
    assert "\n" not in msg
    assert describe_mismatch(expected, {**expected, "observation.extra": (1,)}, "x") is None


def test_the_check_step_passes_matching_batches_with_or_without_history():
    step = CotObservationCheckStep(expected={"observation.state": [4], "observation.image": [3, 8, 8]})
    ok = {"observation.state": torch.zeros(5, 4), "observation.image": torch.zeros(5, 3, 8, 8)}
    assert step.observation(ok) is ok
    history = {"observation.state": torch.zeros(5, 2, 4), "observation.state_is_pad": torch.zeros(5, 2),
               "observation.image": torch.zeros(5, 2, 3, 8, 8)}  # fmt: skip
    step.observation(history)
    with pytest.raises(FeatureMismatchError, match=r"observation.image: the checkpoint expects \(3, 8, 8\)"):
        step.observation({**ok, "observation.image": torch.zeros(5, 3, 16, 16)})
    with pytest.raises(FeatureMismatchError, match="missing from the environment: observation.state"):
        step.observation({"observation.image": ok["observation.image"]})
    # the step survives the JSON round trip of a saved pipeline
    again = CotObservationCheckStep(**json.loads(json.dumps(step.get_config())))
    assert again.expected == step.expected


@pytest.mark.slow
def test_uncaught_mismatch_prints_one_line(tmp_path):
    code = (
        "from lerobot_cot.policy.feature_check import FeatureMismatchError, install_one_line_errors\n"
        "install_one_line_errors()\n"
        "raise FeatureMismatchError('observation.state: the checkpoint expects (4,), env gives (2,)')\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 1
    assert proc.stderr.strip() == "error: observation.state: the checkpoint expects (4,), env gives (2,)"
    other = subprocess.run(
        [sys.executable, "-c", code.replace("FeatureMismatchError('", "KeyError('")], capture_output=True, text=True
    )
    assert "Traceback" in other.stderr  # other errors keep their traceback
