"""coupling="teacher": pairs (noise, the frozen teacher's endpoint from that noise), the student's start from
the teacher's weights, the one-line refusals, and a student checkpoint that needs no teacher."""

import json
import shutil
import sys
import warnings
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from lerobot.policies.rtc.configuration_rtc import RTCConfig

from helpers import BIN, SMALL_ARGS, offline_env, random_batch, run, tiny_config
from lerobot_cot.core.teacher import teacher_endpoints
from lerobot_cot.policy.modeling_cot import CotPolicy, network_fn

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


@pytest.mark.slow
def test_lerobot_train_with_a_teacher_then_lerobot_eval(tmp_path):
    """lerobot-train a tiny teacher, then a coupling=teacher student from it, then lerobot-eval the student
    with the teacher deleted."""
    pytest.importorskip("gymnasium_robotics")
    env = offline_env(tmp_path)
    run([str(BIN / "lerobot-cot-maze-demos"), str(tmp_path / "demos"), "--episodes=6"], env)
    common = ["--policy.type=cot", "--dataset.repo_id=local/pointmaze_two_routes", f"--dataset.root={tmp_path / 'demos'}",
              "--policy.push_to_hub=false", "--policy.device=cpu", "--wandb.enable=false", "--steps=3", "--batch_size=8",
              "--save_freq=3", "--log_freq=1", "--num_workers=0", *SMALL_ARGS]  # fmt: skip
    run([str(BIN / "lerobot-train"), *common, "--policy.coupling=independent", f"--output_dir={tmp_path / 'teacher'}"], env)
    teacher = tmp_path / "teacher" / "checkpoints" / "last" / "pretrained_model"
    out = run([str(BIN / "lerobot-train"), *common, "--policy.coupling=teacher", f"--policy.teacher_path={teacher}",
               "--policy.teacher_solver=euler", "--policy.teacher_num_inference_steps=2",
               f"--output_dir={tmp_path / 'student'}"], env)  # fmt: skip
    assert "teacher_nfe:2" in out, out[-3000:]
    ckpt = tmp_path / "student" / "checkpoints" / "last" / "pretrained_model"
    cfg = json.loads((ckpt / "config.json").read_text())
    assert cfg["coupling"] == "teacher" and cfg["teacher_path"] == str(teacher)
    shutil.rmtree(tmp_path / "teacher")
    run([str(BIN / "lerobot-eval"), f"--policy.path={ckpt}", "--env.type=pointmaze", "--env.episode_length=20",
         "--eval.n_episodes=2", "--eval.batch_size=2", f"--output_dir={tmp_path / 'eval'}",
         "--policy.solver=euler", "--policy.num_inference_steps=1"], env)  # fmt: skip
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
