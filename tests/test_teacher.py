"""coupling="teacher": pairs (noise, the frozen teacher's endpoint from that noise), the student's start from
the teacher's weights, the one-line refusals (normalisation included), a teacher that stays frozen, one crop
for both networks, a one-step student's default sampler, and a student checkpoint that needs no teacher."""

import json
import re
import shutil
import sys
import warnings
from pathlib import Path
from types import SimpleNamespace

import huggingface_hub
import pytest
import torch
from lerobot.configs import NormalizationMode
from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.rtc.configuration_rtc import RTCConfig
from safetensors.torch import load_file

from helpers import (
    BIN,
    SMALL_ARGS,
    config_for,
    make_tiny_dataset,
    offline_env,
    random_batch,
    run,
    tiny_config,
    train_steps,
)
from lerobot_cot.core.teacher import teacher_endpoints
from lerobot_cot.policy.modeling_cot import CotPolicy, network_fn
from lerobot_cot.policy.processor_cot import make_cot_pre_post_processors
from lerobot_cot.policy.teacher import same_random_crop

TRAINING = SimpleNamespace()  # stands in for lerobot-train's dataset_meta: "a fresh training run"


def state_config(**overrides):
    return tiny_config(image_hw=None, env_state=True, **overrides)


@pytest.fixture
def teacher_dir(tmp_path):
    torch.manual_seed(0)
    teacher = CotPolicy(state_config(coupling="independent", solver="midpoint", num_inference_steps=4))
    with torch.no_grad():  # a teacher whose velocity is far from zero, so endpoints tell solvers apart
        for p in teacher.parameters():
            p.add_(0.05 * torch.randn_like(p))
    teacher.save_pretrained(tmp_path / "teacher")
    return tmp_path / "teacher"


def student(teacher_dir, **overrides) -> CotPolicy:
    return CotPolicy(state_config(coupling="teacher", teacher_path=str(teacher_dir), **overrides), dataset_meta=TRAINING)


def saved_teacher(path: Path, cfg, seed: int = 0) -> Path:
    """A policy of ``cfg`` whose velocity is far from zero (endpoints tell samplers and crops apart), saved."""
    torch.manual_seed(seed)
    teacher = CotPolicy(cfg)
    with torch.no_grad():
        for p in teacher.parameters():
            p.add_(0.05 * torch.randn_like(p))
    teacher.save_pretrained(path)
    return path


def counted_unet_calls(policy: CotPolicy) -> list:
    """A list that grows by one at each evaluation of the policy's sampling network."""
    calls: list = []
    unet = policy.inference_model.unet
    forward = unet.forward
    unet.forward = lambda *a, **k: (calls.append(1), forward(*a, **k))[1]
    return calls


def refused(match: str, make) -> str:
    """The one-line ValueError ``make()`` raises, checked against ``match``."""
    with pytest.raises(ValueError, match=match) as e:
        make()
    assert "\n" not in str(e.value)
    return str(e.value)


def test_teacher_endpoints_integrate_the_field_and_clip():
    x0 = torch.zeros(3, 16, 2)
    x1, nfe = teacher_endpoints(lambda t, x: torch.full_like(x, 0.25) + t[:, None, None], x0, "midpoint", 2, clip=False)
    assert nfe == 2 and torch.allclose(x1, torch.full_like(x0, 0.75))  # the integral of 0.25 + t over [0, 1]
    x1, _ = teacher_endpoints(lambda t, x: torch.full_like(x, 3.0), x0, "euler", 1)
    assert torch.equal(x1, torch.ones_like(x0))  # clamped to the normalised action range


@pytest.mark.parametrize("override", [{}, {"teacher_solver": "euler", "teacher_num_inference_steps": 3}])
def test_pairs_are_the_teachers_own_chunks_from_the_same_noise(teacher_dir, override):
    s = student(teacher_dir, **override)
    batch = random_batch(s.config, batch_size=6, seed=1)
    _, x0, x1, info = s._teacher_pair(batch)
    teacher = CotPolicy.from_pretrained(teacher_dir)
    teacher.config.solver = override.get("teacher_solver", "midpoint")
    teacher.config.num_inference_steps = override.get("teacher_num_inference_steps", 4)
    teacher.eval()
    start, n = s.config.n_obs_steps - 1, s.config.n_action_steps
    own = teacher.predict_action_chunk({k: v for k, v in batch.items() if k.startswith("observation")}, noise=x0)
    torch.testing.assert_close(x1[:, start : start + n], own, rtol=1e-5, atol=1e-6)
    assert info["teacher_nfe"] == teacher.config.num_inference_steps
    assert not torch.allclose(x1, batch["action"])  # the pairs are the teacher's, not the dataset's


def test_the_student_starts_as_the_teacher_and_trains_on_its_pairs(teacher_dir):
    same = dict(solver="midpoint", num_inference_steps=4)  # the teacher's sampler
    s, fresh = student(teacher_dir, **same), student(teacher_dir, teacher_init=False, **same)
    teacher = CotPolicy.from_pretrained(teacher_dir).eval()
    obs = {k: v for k, v in random_batch(s.config, seed=2).items() if k.startswith("observation")}
    noise = torch.randn(8, 16, 2)
    s.eval(), fresh.eval()
    torch.testing.assert_close(s.predict_action_chunk(obs, noise=noise), teacher.predict_action_chunk(obs, noise=noise))
    assert not torch.allclose(fresh.predict_action_chunk(obs, noise=noise), teacher.predict_action_chunk(obs, noise=noise))
    s.train()
    loss, info = s(random_batch(s.config, seed=3))
    loss.backward()
    assert torch.isfinite(loss) and info["teacher_nfe"] == 4 and info["teacher_gap"] > 0
    assert not any(p.grad is not None for p in s.teacher().parameters())  # frozen
    assert not [k for k in s.state_dict() if "teacher" in k]  # never saved with the student


def test_the_loss_is_on_the_teachers_pairs_and_zero_time_regresses_onto_the_endpoint(teacher_dir):
    """The student's loss is the objective's on (noise, the teacher's endpoint), not on the dataset's
    actions; with time_sampling="zero" it is ||v(x0, 0) - (T(x0) - x0)||^2: one Euler step regresses
    onto the teacher's endpoint (Luhman & Luhman's one-step distillation)."""
    s = student(teacher_dir, time_sampling="zero", teacher_init=False, solver="euler", num_inference_steps=1)
    batch = random_batch(s.config, batch_size=4, seed=4)
    torch.manual_seed(7)
    losses, _ = s(batch, reduction="none")
    torch.manual_seed(7)  # the same noise, drawn first
    x0 = torch.randn_like(batch["action"])
    tm = s.teacher().inference_model
    x1 = teacher_endpoints(tm.sampling_velocity(tm.encode(batch)), x0, "midpoint", 4)[0]
    v = s.model.velocity(torch.zeros(4), x0, s.model.encode(batch))
    torch.testing.assert_close(losses, ((v - (x1 - x0)) ** 2).flatten(1).mean(1))
    on_data = ((v - (batch["action"] - x0)) ** 2).flatten(1).mean(1)
    assert not torch.allclose(losses, on_data)


def test_state_noise_perturbs_the_states_both_networks_see_in_training_only(teacher_dir):
    """teacher_state_noise: the teacher labels the perturbed states and the student learns on the same
    ones (exact pairs off the demonstrations' states); evaluation batches are never perturbed."""
    s = student(teacher_dir, time_sampling="zero", teacher_init=False, solver="euler", num_inference_steps=1,
                teacher_state_noise=0.1)  # fmt: skip
    batch = random_batch(s.config, batch_size=4, seed=4)
    tm = s.teacher().inference_model

    def regression(b, x0):
        x1 = teacher_endpoints(tm.sampling_velocity(tm.encode(b)), x0, "midpoint", 4)[0]
        v = s.model.velocity(torch.zeros(4), x0, s.model.encode(b))
        return ((v - (x1 - x0)) ** 2).flatten(1).mean(1)

    torch.manual_seed(7)
    losses, _ = s(batch, reduction="none")
    torch.manual_seed(7)  # the state noise is drawn first, then the pairs' noise
    noisy = dict(batch)
    for key in ("observation.state", "observation.environment_state"):
        noisy[key] = batch[key] + 0.1 * torch.randn_like(batch[key])
    x0 = torch.randn_like(batch["action"])
    with torch.no_grad():
        torch.testing.assert_close(losses, regression(noisy, x0))
        assert not torch.allclose(losses, regression(batch, x0))  # the noise reaches both networks
    s.eval()
    torch.manual_seed(7)
    clean, _ = s(batch, reduction="none")
    torch.manual_seed(7)
    with torch.no_grad():
        torch.testing.assert_close(clean, regression(batch, torch.randn_like(batch["action"])))
    refused("teacher_state_noise", lambda: state_config(coupling="independent", teacher_state_noise=0.1))
    refused("teacher_state_noise", lambda: student(teacher_dir, teacher_state_noise=-0.1))
    images_only = tiny_config(coupling="teacher", teacher_path=str(teacher_dir), teacher_state_noise=0.1)
    del images_only.input_features["observation.state"]
    assert images_only.robot_state_feature is None and images_only.env_state_feature is None
    refused("has none", lambda: CotPolicy(images_only))


def test_a_meanflow_student_regresses_its_one_step_onto_its_meanflow_teachers_endpoint(tmp_path):
    """A MeanFlow teacher teaches a MeanFlow student from its weights; with time_sampling="zero" the loss is
    ||u(x0, 0, 1) - (T(x0) - x0)||^2, T the teacher's own euler-N rule (steps of 1/N)."""
    torch.manual_seed(0)
    teacher = CotPolicy(state_config(coupling="independent", objective="meanflow", solver="euler", num_inference_steps=2))
    with torch.no_grad():
        for p in teacher.parameters():
            p.add_(0.05 * torch.randn_like(p))
    teacher.save_pretrained(tmp_path / "mf")
    s = student(tmp_path / "mf", objective="meanflow", time_sampling="zero", solver="euler", num_inference_steps=1)
    tm = s.teacher().inference_model
    for a, b in zip(s.model.parameters(), tm.parameters(), strict=True):  # from the teacher's weights
        assert torch.equal(a, b)
    batch = random_batch(s.config, batch_size=4, seed=4)
    torch.manual_seed(7)
    losses, _ = s(batch, reduction="none")
    torch.manual_seed(7)
    x0 = torch.randn_like(batch["action"])
    x1 = teacher_endpoints(tm.sampling_velocity(tm.encode(batch)), x0, "euler", 2)[0]
    u = network_fn(s.model, s.model.encode(batch))(x0, torch.zeros(4), torch.ones(4))
    torch.testing.assert_close(losses, ((u - (x1 - x0)) ** 2).flatten(1).mean(1))
    u_short = network_fn(s.model, s.model.encode(batch))(x0, torch.zeros(4), torch.full((4,), 0.5))
    assert not torch.allclose(losses, ((u_short - (x1 - x0)) ** 2).flatten(1).mean(1))  # the one step's input


def test_refusals_are_one_line(teacher_dir, tmp_path):
    def refused(match, make):
        with pytest.raises(ValueError, match=match) as e:
            make()
        assert "\n" not in str(e.value)

    refused("no policy checkpoint found", lambda: student(tmp_path / "nowhere"))
    refused("horizon=16, the student 32", lambda: student(teacher_dir, horizon=32))
    other = CotPolicy(tiny_config(image_hw=None, env_state=False, coupling="independent"))
    other.save_pretrained(tmp_path / "other")
    refused("input_features", lambda: student(tmp_path / "other"))
    student(teacher_dir).save_pretrained(tmp_path / "a_student")
    refused("itself trained with coupling='teacher'", lambda: student(tmp_path / "a_student"))
    refused("teacher_path", lambda: state_config(coupling="teacher"))
    refused("teacher_path", lambda: state_config(coupling="cot", teacher_path=str(teacher_dir)))
    refused("time_sampling", lambda: state_config(coupling="independent", time_sampling="zero"))
    # a one-step regression sampled at more steps runs where it never trained: said in one line, still built
    with pytest.warns(UserWarning, match="t = 0 only") as caught:
        state_config(coupling="teacher", teacher_path=str(teacher_dir), time_sampling="zero", solver="midpoint",
                     num_inference_steps=2)  # fmt: skip
    assert len(caught) == 1 and "\n" not in str(caught[0].message)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        state_config(coupling="teacher", teacher_path=str(teacher_dir), time_sampling="zero", solver="euler",
                     num_inference_steps=1)  # fmt: skip
    refused("coupling_pool", lambda: state_config(coupling="teacher", teacher_path="x", coupling_pool=2))
    refused("teacher_solver", lambda: state_config(coupling="teacher", teacher_path="x", teacher_solver="adaflow"))
    refused("condition the U-Net differently", lambda: student(teacher_dir, objective="shortcut"))


def test_a_one_step_student_samples_at_euler_1_unless_told_otherwise(teacher_dir, tmp_path):
    """time_sampling=zero trains the one euler step only: with no sampler set, the student samples at euler 1,
    in memory, in its saved config.json and after from_pretrained (one network evaluation per chunk). A
    sampler set as lerobot-eval's --policy.* flags set it still runs, with the one-line warning."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # its own sampler: no warning
        s = student(teacher_dir, time_sampling="zero")
    assert (s.config.solver, s.config.num_inference_steps) == ("euler", 1)
    s.save_pretrained(tmp_path / "student")
    saved = json.loads((tmp_path / "student" / "config.json").read_text())
    assert (saved["solver"], saved["num_inference_steps"]) == ("euler", 1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        loaded = CotPolicy.from_pretrained(tmp_path / "student").eval()
    assert (loaded.config.solver, loaded.config.num_inference_steps) == ("euler", 1)
    calls = counted_unet_calls(loaded)
    frame = {k: v[:, -1] for k, v in random_batch(loaded.config, batch_size=2, seed=8).items() if k.startswith("observation")}
    assert loaded.select_action(frame).shape == (2, 2)
    assert len(calls) == 1
    # lerobot-eval --policy.path=<student> --policy.solver=midpoint --policy.num_inference_steps=2
    with pytest.warns(UserWarning, match="t = 0 only") as caught:
        cfg = PreTrainedConfig.from_pretrained(tmp_path / "student", cli_overrides=["--solver=midpoint", "--num_inference_steps=2"])
    assert len(caught) == 1 and "\n" not in str(caught[0].message)
    other = CotPolicy.from_pretrained(tmp_path / "student", config=cfg).eval()
    calls = counted_unet_calls(other)
    other.select_action(frame)
    assert (other.config.solver, len(calls)) == ("midpoint", 2)
    # a flow trained on the dataset keeps the paper's midpoint 2; a solver set alone on a student takes one step of it
    assert (state_config().solver, state_config().num_inference_steps) == ("midpoint", 2)
    with pytest.warns(UserWarning, match="t = 0 only"):
        rk4 = state_config(coupling="teacher", teacher_path="x", time_sampling="zero", solver="rk4")
    assert rk4.num_inference_steps == 4


def test_a_teacher_with_another_normalization_mapping_is_refused(tmp_path):
    """A MIN_MAX teacher (the default) and a MEAN_STD student regress onto actions
    normalised two ways; refused in one line naming the feature type and both modes."""
    saved_teacher(tmp_path / "teacher", state_config(coupling="independent"))
    mapping = {"VISUAL": NormalizationMode.MEAN_STD, "STATE": NormalizationMode.MIN_MAX, "ENV": NormalizationMode.MIN_MAX,
               "ACTION": NormalizationMode.MEAN_STD}  # fmt: skip
    msg = refused(r"teacher normalisation differs from the student's: normalization_mapping\['ACTION'\] is MIN_MAX in the "
                  r"teacher, MEAN_STD in the student", lambda: student(tmp_path / "teacher", normalization_mapping=mapping))
    assert msg.startswith(f"teacher_path={str(tmp_path / 'teacher')!r}")


def test_a_teacher_trained_on_another_dataset_is_refused(tiny_state_ds, tmp_path):
    """The teacher's saved normaliser (its policy_preprocessor files, as lerobot-train writes them) must hold
    the student's dataset stats, within relative 1e-4 + absolute 1e-6. A dataset of the same shapes and
    another draw is refused in one line naming the feature and the stat."""
    cfg = config_for(tiny_state_ds, coupling="independent", solver="euler", num_inference_steps=2)
    teacher = saved_teacher(tmp_path / "teacher", cfg)
    pre, _ = make_cot_pre_post_processors(cfg, tiny_state_ds.stats)
    pre.save_pretrained(teacher)

    def student_on(meta, stats=None, path=teacher):
        kw = {} if stats is None else {"dataset_stats": stats}
        return CotPolicy(config_for(meta, coupling="teacher", teacher_path=str(path), time_sampling="zero"),
                         dataset_meta=meta, **kw)  # fmt: skip

    student_on(tiny_state_ds)  # its own dataset: accepted
    other = make_tiny_dataset(tmp_path / "other", repo_id="local/other_state", image_hw=None, env_state=True,
                              n_episodes=6, episode_len=30, seed=2).meta  # fmt: skip
    assert {k: tuple(v["min"].shape) for k, v in other.stats.items() if k in cfg.input_features} == {
        k: tuple(v["min"].shape) for k, v in tiny_state_ds.stats.items() if k in cfg.input_features}  # the same shapes
    refused(r"teacher normalisation differs from the student's: observation\.state (min|max) is \S+ in the teacher's "
            r"saved stats, \S+ in the student's dataset stats \(element \d; tolerance: relative 0\.0001 \+ absolute "
            r"1e-06\); train the teacher on the student's dataset\.", lambda: student_on(other))

    def scaled(factor):  # the dataset's stats with the action's max scaled
        stats = {k: dict(v) for k, v in tiny_state_ds.stats.items()}
        stats["action"]["max"] = stats["action"]["max"] * factor
        return stats

    student_on(tiny_state_ds, scaled(1 + 5e-5))  # within the stated tolerance (the maxima are ~400)
    refused("action max is", lambda: student_on(tiny_state_ds, scaled(1 + 3e-4)))
    bare = saved_teacher(tmp_path / "bare", cfg)  # saved without its processors: nothing to check against
    refused("holds no saved normaliser", lambda: student_on(tiny_state_ds, path=bare))


@pytest.mark.parametrize("use_ema", [True, False])
def test_the_teacher_stays_frozen_and_in_eval_mode_through_student_training(tmp_path, use_ema):
    """Through a few optimiser steps of the student (as lerobot-train runs them, after policy.train()), the
    teacher stays in eval mode in every module, no parameter of it requires or receives a gradient, and
    its weights and buffers stay bit-identical to its checkpoint. BatchNorm in the teacher's encoder: train
    mode would move its running statistics."""
    net = dict(image_hw=(64, 64), use_group_norm=False, use_ema=use_ema)  # BatchNorm needs a 2 x 2 map or more
    path = saved_teacher(tmp_path / "teacher", tiny_config(coupling="independent", solver="euler", num_inference_steps=2, **net))
    s = CotPolicy(tiny_config(coupling="teacher", teacher_path=str(path), time_sampling="zero", **net), dataset_meta=TRAINING)
    teacher = s.teacher()
    before = {k: v.clone() for k, v in teacher.state_dict().items()}
    assert before.keys() == load_file(str(path / "model.safetensors")).keys()
    for k, v in load_file(str(path / "model.safetensors")).items():
        assert torch.equal(before[k], v), k
    student_before = [p.detach().clone() for p in s.model.parameters()]
    s.train()
    train_steps(s, (random_batch(s.config, batch_size=8, seed=i) for i in range(100)), steps=3, lr=1e-3)
    assert not any(m.training for m in teacher.modules())
    assert not any(p.requires_grad for p in teacher.parameters())
    assert all(p.grad is None for p in teacher.parameters())
    after = teacher.state_dict()
    for k, v in before.items():
        assert torch.equal(after[k], v), k
    assert any(not torch.equal(a, b) for a, b in zip(student_before, s.model.parameters(), strict=True))  # it trained


def test_the_teacher_sees_the_crop_the_student_sees(tmp_path):
    """One random crop per batch for both networks: the student's loss is the regression onto the teacher's
    endpoint on exactly the crop the student encodes. On 96 x 96 images with 84 x 84 crops the encoding
    depends on the image and on the crop's offset (checked first); the teacher's own centre crop would give
    other pairs."""
    net = dict(image_hw=(96, 96), crop_shape=(84, 84))
    path = saved_teacher(tmp_path / "teacher", tiny_config(coupling="independent", solver="euler", num_inference_steps=2, **net))
    s = CotPolicy(tiny_config(coupling="teacher", teacher_path=str(path), time_sampling="zero", **net), dataset_meta=TRAINING)
    tm = s.teacher().inference_model
    batch = random_batch(s.config, batch_size=4, seed=9)
    image = batch["observation.image"]
    with torch.no_grad():  # first, that this test can fail: the encoding depends on the image and the crop
        crops = [{**batch, "observation.image": image[..., i : i + 84, j : j + 84]} for i, j in ((0, 0), (12, 12), (6, 6))]
        replaced = {**crops[0], "observation.image": torch.randn_like(crops[0]["observation.image"])}
        assert (tm.encode(replaced) - tm.encode(crops[0])).abs().max() > 1e-2
        assert (tm.encode(crops[1]) - tm.encode(crops[0])).abs().max() > 1e-2
        torch.testing.assert_close(tm.encode(batch), tm.encode(crops[2]))  # eval: the centre crop
    s.train()
    torch.manual_seed(7)
    losses, _ = s(batch, reduction="none")
    torch.manual_seed(7)  # the same crop offset, then the same noise
    crop = same_random_crop(batch, ["observation.image"], (84, 84))
    x0 = torch.randn_like(batch["action"])
    assert crop["observation.image"].shape[-2:] == (84, 84) and not torch.equal(crop["observation.image"], crops[2]["observation.image"])
    with torch.no_grad():
        x1 = teacher_endpoints(tm.sampling_velocity(tm.encode(crop)), x0, "euler", 2)[0]
        centre = teacher_endpoints(tm.sampling_velocity(tm.encode(batch)), x0, "euler", 2)[0]
        v = s.model.velocity(torch.zeros(4), x0, s.model.encode(crop))
    torch.testing.assert_close(losses, ((v - (x1 - x0)) ** 2).flatten(1).mean(1))
    assert (centre - x1).abs().max() > 1e-2  # the teacher's own crop makes other pairs


def test_a_students_card_names_its_teacher_its_sampler_and_euler_1(teacher_dir, tmp_path, monkeypatch):
    """The Hub card of a student: its teacher's path, the sampler its pairs were made with (the teacher's own
    midpoint 4 here, written into the config when the teacher loads) and the advice to sample at euler 1."""
    monkeypatch.setattr(huggingface_hub.ModelCard, "validate", lambda self, **kw: None)  # a Hub call
    s = student(teacher_dir, time_sampling="zero")
    assert (s.config.teacher_solver, s.config.teacher_num_inference_steps) == ("midpoint", 4)
    run_cfg = SimpleNamespace(output_dir=tmp_path, steps=10, batch_size=4, seed=0, optimizer=None,
                              dataset=SimpleNamespace(repo_id="local/tiny_state"))  # fmt: skip
    text = s.generate_model_card("local/tiny_state", "cot", None, None, cfg=run_cfg).text
    assert f"Distilled from the teacher `{teacher_dir}`, whose pairs were sampled with `midpoint` at 4 network evaluations" in text
    assert "Sample this student at euler 1 (`--policy.solver=euler --policy.num_inference_steps=1`)" in text
    assert "trained for that one step only" in text
    assert "A student of a teacher" not in CotPolicy(state_config(coupling="independent")).generate_model_card(
        "local/tiny_state", "cot", None, None, cfg=run_cfg).text  # fmt: skip


def test_a_student_checkpoint_loads_and_acts_without_its_teacher(teacher_dir, tmp_path):
    s = student(teacher_dir)
    s.save_pretrained(tmp_path / "student")
    shutil.rmtree(teacher_dir)
    loaded = CotPolicy.from_pretrained(tmp_path / "student").eval()
    assert loaded.config.teacher_path == str(teacher_dir)  # provenance
    for a, b in zip(loaded.state_dict().values(), s.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    obs = {k: v for k, v in random_batch(loaded.config, seed=6).items() if k.startswith("observation")}
    assert loaded.predict_action_chunk(obs).shape == (8, 8, 2)
    # Real-Time Chunking at one evaluation, as for any flow policy: the frozen prefix is reproduced
    loaded.config.solver, loaded.config.num_inference_steps = "euler", 1
    loaded.config.rtc_config = RTCConfig(execution_horizon=6)
    loaded.init_rtc_processor()
    one = {k: v[:1] for k, v in obs.items()}
    prefix = torch.rand(1, 6, 2) * 2 - 1
    guided = loaded.predict_action_chunk(one, inference_delay=3, prev_chunk_left_over=prefix)
    torch.testing.assert_close(guided[:, :3], prefix[:, :3], atol=1e-5, rtol=0)


@pytest.mark.e2e
@pytest.mark.slow
def test_lerobot_train_with_a_teacher_then_lerobot_eval(tmp_path):
    """lerobot-train a tiny teacher, then a one-step (time_sampling=zero) student from it with no sampler
    set, then lerobot-eval the student with the teacher deleted and no sampler flags: it samples at euler 1,
    the step it was trained for, without the warning."""
    pytest.importorskip("gymnasium_robotics")
    env = offline_env(tmp_path)
    run([str(BIN / "lerobot-cot-maze-demos"), str(tmp_path / "demos"), "--episodes=6"], env)
    common = ["--policy.type=cot", "--dataset.repo_id=local/pointmaze_two_routes", f"--dataset.root={tmp_path / 'demos'}",
              "--policy.push_to_hub=false", "--policy.device=cpu", "--wandb.enable=false", "--steps=3", "--batch_size=8",
              "--save_freq=3", "--log_freq=1", "--num_workers=0", *SMALL_ARGS]  # fmt: skip
    run([str(BIN / "lerobot-train"), *common, "--policy.coupling=independent", f"--output_dir={tmp_path / 'teacher'}"], env)
    teacher = tmp_path / "teacher" / "checkpoints" / "last" / "pretrained_model"
    out = run([str(BIN / "lerobot-train"), *common, "--policy.coupling=teacher", f"--policy.teacher_path={teacher}",
               "--policy.teacher_solver=euler", "--policy.teacher_num_inference_steps=2", "--policy.time_sampling=zero",
               f"--output_dir={tmp_path / 'student'}"], env)  # fmt: skip
    assert "teacher_nfe:2" in out, out[-3000:]
    assert "t = 0 only" not in out
    ckpt = tmp_path / "student" / "checkpoints" / "last" / "pretrained_model"
    cfg = json.loads((ckpt / "config.json").read_text())
    assert cfg["coupling"] == "teacher" and cfg["teacher_path"] == str(teacher)
    assert (cfg["solver"], cfg["num_inference_steps"]) == ("euler", 1)
    shutil.rmtree(tmp_path / "teacher")
    out = run([str(BIN / "lerobot-eval"), f"--policy.path={ckpt}", "--env.type=pointmaze", "--env.episode_length=20",
               "--eval.n_episodes=2", "--eval.batch_size=2", f"--output_dir={tmp_path / 'eval'}"], env)  # fmt: skip
    # lerobot-eval prints the config it evaluates
    assert re.search(r"'solver': 'euler'", out) and re.search(r"'num_inference_steps': 1\b", out), out[-3000:]
    assert "t = 0 only" not in out
    overall = json.loads((tmp_path / "eval" / "eval_info.json").read_text())["overall"]
    assert overall["n_episodes"] == 2


def test_a_students_row_names_its_teacher_run_sampler_and_steps(tmp_path):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import pusht_evidence

    ckpt = tmp_path / "train" / "independent_s2000" / "checkpoints" / "last" / "pretrained_model"
    ckpt.mkdir(parents=True)
    (ckpt / "train_config.json").write_text(json.dumps({"steps": 6000}))
    args = ["--seed=2000", "--policy.coupling=teacher", f"--policy.teacher_path={ckpt}",
            "--policy.teacher_solver=euler", "--policy.teacher_num_inference_steps=4", "--policy.time_sampling=zero"]  # fmt: skip
    assert pusht_evidence.teacher_of(args) == {
        "coupling": "teacher", "teacher_steps": 6000,
        "teacher": {"name": "independent_s2000", "solver": "euler", "num_inference_steps": 4},
    }  # fmt: skip
    assert pusht_evidence.teacher_of(["--seed=1000", "--policy.coupling=cot"]) == {}
    assert pusht_evidence.coupling_of(["--seed=1000"]) == ""


def test_a_flow_row_records_its_network_widths_and_a_students_teacher_init(teacher_dir, tmp_path):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import pusht_evidence

    s = student(teacher_dir, teacher_init=False, down_dims=(16, 32))
    s.save_pretrained(tmp_path / "small")
    assert pusht_evidence.network_of(tmp_path / "small") == {"down_dims": [16, 32], "teacher_init": False}
    assert pusht_evidence.network_of(teacher_dir) == {"down_dims": list(state_config().down_dims)}
