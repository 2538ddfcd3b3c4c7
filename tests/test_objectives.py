"""The training objectives (core/objectives) and their policy side: shortcut's self-consistency target,
MeanFlow's JVP and its target in our time direction, the sampling rule, save/load, the refusals, and one
lerobot-train + lerobot-eval per objective."""

import math
import re

import pytest
import torch

from helpers import (
    BIN,
    SMALL_ARGS,
    make_tiny_dataset,
    offline_env,
    random_batch,
    run,
    run_multiprocess,
    tiny_config,
)
from lerobot_cot.core.objectives import check_objective_sampling, objective_loss, sampling_step
from lerobot_cot.core.objectives.common import bcast
from lerobot_cot.core.objectives.flow import sample_flow_time
from lerobot_cot.core.objectives.meanflow import meanflow_loss, meanflow_target, sample_interval
from lerobot_cot.core.objectives.shortcut import shortcut_targets
from lerobot_cot.policy.modeling_cot import CotPolicy, network_fn

# ---- shortcut -----------------------------------------------------------------------------------


def _field(x: torch.Tensor, t: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """A nonlinear stand-in network of (x, t, s), different for every input."""
    tt, ss = t.reshape(-1, 1, 1), s.reshape(-1, 1, 1)
    return torch.sin(x) * (1 + tt) - 0.5 * x * ss + tt**2


def test_shortcut_target_is_two_half_steps_by_hand():
    g = torch.Generator().manual_seed(0)
    x0, x1 = torch.randn(16, 4, 2, generator=g), torch.rand(16, 4, 2, generator=g) * 2 - 1
    x_t, t, s, target = shortcut_targets(_field, x0, x1, finest_steps=8, bootstrap_fraction=0.5, generator=g)
    n_b = 8
    for i in range(16):
        assert torch.allclose(x_t[i], t[i] * x1[i] + (1 - t[i]) * x0[i])
        if i >= n_b:  # flow rows: the finest step, t on its grid, target x1 - x0
            assert s[i] == 1 / 8 and float(t[i] * 8).is_integer()
            assert torch.equal(target[i], x1[i] - x0[i])
            continue
        big = float(s[i])
        d = big / 2
        assert float(t[i] / big).is_integer() and t[i] + big <= 1  # t on the grid of the step 2d
        xi, ti = x_t[i : i + 1], t[i : i + 1]
        v1 = _field(xi, ti, torch.tensor([d]))
        v2 = _field(xi + d * v1, ti + d, torch.tensor([d]))
        assert torch.allclose(target[i], ((v1 + v2) / 2)[0], atol=1e-6)
    # levels k = 0 .. log2(8) - 1 = 0, 1, 2 in equal counts, the remainder to the largest steps
    steps = sorted(s[:n_b].tolist(), reverse=True)
    assert steps == [1.0, 1.0, 1.0, 0.5, 0.5, 0.5, 0.25, 0.25]


def test_shortcut_loss_uses_the_target_network_for_bootstrap_rows_only():
    g = torch.Generator().manual_seed(1)
    x0, x1 = torch.randn(8, 4, 2, generator=g), torch.rand(8, 4, 2, generator=g)
    zero = lambda x, t, s: torch.zeros_like(x)  # noqa: E731
    out = objective_loss("shortcut", zero, x0, x1, target_f=_field, finest_steps=4, bootstrap_fraction=0.25,
                         generator=torch.Generator().manual_seed(2))  # fmt: skip
    _, _, _, target = shortcut_targets(_field, x0, x1, finest_steps=4, bootstrap_fraction=0.25,
                                       generator=torch.Generator().manual_seed(2))  # fmt: skip
    assert torch.allclose(out.losses, target.pow(2).flatten(1).mean(1))
    assert out.info["bootstrap_loss"] == pytest.approx(float(target[:2].pow(2).mean()))


# ---- MeanFlow -----------------------------------------------------------------------------------


def test_meanflow_target_is_the_average_velocity_of_fields_known_in_closed_form():
    """For the exact average velocity ``u`` of a field, ``v + (t - r) du/dr`` is ``u`` again (the identity is
    a fixed point). The sign of the correction is what our time direction decides: the references' ``-``
    fails here."""
    g = torch.Generator().manual_seed(0)
    z = torch.randn(6, 4, 2, generator=g, dtype=torch.float64)
    r = torch.rand(6, generator=g, dtype=torch.float64) * 0.5
    t = r + torch.rand(6, generator=g, dtype=torch.float64) * 0.5
    b = lambda a: a.reshape(-1, 1, 1)  # noqa: E731
    a = 0.7
    cases = {
        # dz/dtau = a z: z_t = z_r exp(a h), u = (z_t - z_r) / h = z_r (exp(a h) - 1) / h (h -> 0: a z_r)
        "linear": (lambda z, r, h: z * torch.where(b(h) > 0, torch.expm1(a * b(h)) / b(h).clamp_min(1e-300), a),
                   a * z),
        # dz/dtau = c tau: u = c (t + r) / 2 = c (r + h / 2)
        "time": (lambda z, r, h: torch.ones_like(z) * 1.3 * (b(r) + b(h) / 2), torch.ones_like(z) * 1.3 * b(r)),
        # the straight line between fixed points: u = v = x1 - x0 everywhere
        "straight": (lambda z, r, h: torch.ones_like(z) * 2.0, torch.ones_like(z) * 2.0),
    }  # fmt: skip
    for name, (u, v) in cases.items():
        target = meanflow_target(u, z, r, t, v)
        assert torch.allclose(target, u(z, r, t - r), atol=1e-10), name
        if name != "straight":
            u_of = lambda z, r, t, u=u: u(z, r, t - r)  # noqa: E731
            _, du = torch.func.jvp(u_of, (z, r, t), (v, torch.ones_like(r), torch.zeros_like(t)))
            wrong = v - b(t - r) * du
            assert not torch.allclose(wrong, u(z, r, t - r), atol=1e-3), name


def test_meanflow_jvp_through_the_real_unet_matches_finite_differences():
    """meanflow.py's own target on LeRobot's U-Net: ``v + (t - r) du/dr`` with ``du/dr`` from central
    differences along the tangent ``(v, 1, 0)``."""
    torch.manual_seed(0)
    cfg = tiny_config(image_hw=None, coupling="independent", objective="meanflow")
    policy = CotPolicy(cfg).double().eval()
    batch = {k: v.double() for k, v in random_batch(cfg, 4).items()}
    f = network_fn(policy.model, policy.model.encode(policy._with_history(batch)))
    g = torch.Generator().manual_seed(3)
    z = torch.randn(4, cfg.horizon, 2, generator=g, dtype=torch.float64)
    v = torch.randn(4, cfg.horizon, 2, generator=g, dtype=torch.float64)
    r = torch.tensor([0.1, 0.3, 0.5, 0.2], dtype=torch.float64)
    t = torch.tensor([0.6, 0.4, 0.9, 0.2], dtype=torch.float64)
    u_of = lambda z, r, t: f(z, r, t - r)  # noqa: E731
    with torch.no_grad():
        eps = 1e-6
        fd = (u_of(z + eps * v, r + eps, t) - u_of(z - eps * v, r - eps, t)) / (2 * eps)
    target = meanflow_target(f, z, r, t, v)
    assert torch.allclose(target, v + (t - r).reshape(-1, 1, 1) * fd, rtol=1e-5, atol=1e-7)
    assert fd.abs().max() > 1e-3 and not torch.allclose(target[:3], v[:3])  # a real correction
    assert torch.equal(target[3], v[3])  # t = r: no correction


def test_meanflow_interval_rows_and_loss():
    r, t = sample_interval(40, "cpu", equal_fraction=0.75, generator=torch.Generator().manual_seed(0))
    assert (r <= t).all() and (r >= 0).all() and (t <= 1).all()
    assert torch.equal(t[10:], r[10:]) and (t[:10] > r[:10]).all()  # the last 30 rows have t = r
    # rows with t = r are plain flow matching: with an exact-velocity network their loss is zero
    g = torch.Generator().manual_seed(1)
    x0, x1 = torch.randn(8, 4, 2, generator=g), torch.rand(8, 4, 2, generator=g)
    exact = lambda z, rr, h: (x1 - x0)[: z.shape[0]]  # noqa: E731
    out = meanflow_loss(exact, x0, x1, equal_fraction=1.0, generator=g)
    assert torch.equal(out.losses, torch.zeros(8))
    wrong = lambda z, rr, h: torch.zeros_like(z)  # noqa: E731
    e = (x1 - x0).pow(2).flatten(1).mean(1)
    out = meanflow_loss(wrong, x0, x1, equal_fraction=1.0, loss_power=1.0, loss_eps=1e-3, generator=g)
    assert torch.allclose(out.losses, e / (e + 1e-3))  # the adaptive weight 1 / (e + c)^p


def test_meanflow_adaptive_weight_on_the_per_sample_sum():
    """``loss_reduction="sum"`` (py-meanflow's): the weight sees the sum of a sample's squared errors, over
    the kept steps only when a mask drops padded ones; an unknown reduction is one line."""
    g = torch.Generator().manual_seed(4)
    x0, x1 = torch.randn(6, 4, 2, generator=g), torch.rand(6, 4, 2, generator=g)
    wrong = lambda z, rr, h: torch.zeros_like(z)  # noqa: E731
    sq = (x1 - x0).pow(2)
    e = sq.flatten(1).sum(1)
    out = meanflow_loss(wrong, x0, x1, equal_fraction=1.0, loss_power=0.75, loss_reduction="sum", generator=g)
    torch.testing.assert_close(out.losses, e / (e + 1e-3) ** 0.75)
    mask = torch.ones(6, 4, dtype=torch.bool)
    mask[:, 3] = False
    out = meanflow_loss(wrong, x0, x1, mask, equal_fraction=1.0, loss_power=0.75, loss_reduction="sum", generator=g)
    kept = sq[:, :3].flatten(1).sum(1)
    torch.testing.assert_close(out.losses, kept / (kept + 1e-3) ** 0.75)
    with pytest.raises(ValueError, match=r"^meanflow_loss_reduction must be one of \('mean', 'sum'\)"):
        meanflow_loss(wrong, x0, x1, loss_reduction="total")


def test_meanflow_loss_regresses_onto_the_jvp_target_on_its_first_rows():
    """With rows r < t the loss is the weighted error against ``meanflow_target`` on exactly the first
    ``B - round(equal_fraction B)`` rows and against ``v`` on the rest."""
    g = torch.Generator().manual_seed(2)
    x0, x1 = torch.randn(8, 4, 2, generator=g, dtype=torch.float64), torch.rand(8, 4, 2, generator=g, dtype=torch.float64)
    w = torch.randn(8, 4, 2, generator=g, dtype=torch.float64)
    f = lambda z, rr, h: z * w[: z.shape[0]] + (rr + 2 * h).reshape(-1, 1, 1) * z**2  # noqa: E731
    out = meanflow_loss(f, x0, x1, equal_fraction=0.5, loss_power=0.5, generator=torch.Generator().manual_seed(9))
    r, t = sample_interval(8, "cpu", equal_fraction=0.5, generator=torch.Generator().manual_seed(9))
    r, t = r.double(), t.double()
    z = r.reshape(-1, 1, 1) * x1 + (1 - r.reshape(-1, 1, 1)) * x0
    v = x1 - x0
    target = torch.cat([meanflow_target(f, z[:4], r[:4], t[:4], v[:4]), v[4:]])
    err = (f(z, r, t - r) - target).pow(2).flatten(1).mean(1)
    assert torch.allclose(out.losses, err / (err + 1e-3) ** 0.5)
    plain = (f(z, r, t - r) - v).pow(2).flatten(1).mean(1)
    assert not torch.allclose(err[:4], plain[:4])  # the JVP rows' target is not v


def test_shortcut_levels_are_all_trained_at_small_batches():
    """Batch 64 (8 target rows, M = 128: 7 levels): the official cycle, the 8th row at the largest step.
    Batch 32 (4 rows): distinct random levels per batch, every level trained within a few batches."""
    f = lambda x, t, s: torch.zeros_like(x)  # noqa: E731
    x0, x1 = torch.randn(64, 16, 2), torch.randn(64, 16, 2)
    _, _, s, _ = shortcut_targets(f, x0, x1, finest_steps=128, generator=torch.Generator().manual_seed(0))
    assert s[:8].tolist() == [1.0, 0.5, 0.25, 0.125, 0.0625, 0.03125, 0.015625, 1.0]
    seen = set()
    for seed in range(30):
        _, _, s, _ = shortcut_targets(f, x0[:32], x1[:32], finest_steps=128, generator=torch.Generator().manual_seed(seed))
        assert len(set(s[:4].tolist())) == 4
        seen |= set(s[:4].tolist())
    assert seen == {2.0**-k for k in range(7)}


def test_the_policy_gives_shortcut_the_ema_weights_in_eval_mode_on_the_online_crop(monkeypatch):
    """objective=shortcut, shortcut_target=ema, an image config: the target network is the EMA copy (not
    the online weights), and with equal weights its conditioning equals the online model's: the same
    random crop of the same images, encoded in eval mode."""
    import lerobot_cot.policy.modeling_cot as modeling

    torch.manual_seed(0)
    # 64 x 64 images: the ResNet feature map is 2 x 2, so a crop offset changes the spatial softmax
    cfg = tiny_config(image_hw=(64, 64), coupling="independent", objective="shortcut", shortcut_finest_steps=8)
    policy = CotPolicy(cfg).train()
    policy.ema_model.load_state_dict(policy.model.state_dict())
    seen = {}

    def capture(objective, f, x0, x1, mask, **options):
        seen.update(f=f, target_f=options["target_f"])
        return objective_loss(objective, f, x0, x1, mask, **options)

    monkeypatch.setattr(modeling, "objective_loss", capture)
    batch = random_batch(cfg, batch_size=16, seed=1)
    with torch.no_grad():  # first, that the check can fail: two crop offsets of the same images encode apart
        corner, shifted = ({**batch, "observation.image": batch["observation.image"][..., i : i + 60, i : i + 60]}
                           for i in (0, 4))  # fmt: skip
        assert (policy.ema_model.encode(corner) - policy.ema_model.encode(shifted)).abs().max() > 1e-3
    policy(batch)
    g = torch.Generator().manual_seed(4)
    x, t, s = torch.randn(2, 16, 2, generator=g), torch.rand(2, generator=g), torch.full((2,), 0.25)
    with torch.no_grad():
        torch.testing.assert_close(seen["target_f"](x, t, s), seen["f"](x, t, s), rtol=1e-5, atol=1e-6)
        for p in policy.ema_model.parameters():
            p.add_(0.1)
        policy(batch)
        online = seen["f"](x, t, s)
        assert not torch.allclose(seen["target_f"](x, t, s), online, atol=1e-3)  # the EMA weights, not the online


# ---- flow and sampling --------------------------------------------------------------------------


def test_flow_objective_draws_time_first_as_before():
    """objective=flow is the earlier loss step for step: t = torch.rand(B) first, then one call."""
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    x0, x1 = torch.randn(8, 4, 2), torch.rand(8, 4, 2)
    out = objective_loss("flow", lambda x, t, s: x * t.reshape(-1, 1, 1), x0, x1, generator=g1)
    t = torch.rand(8, generator=g2)
    xt = t.reshape(-1, 1, 1) * x1 + (1 - t.reshape(-1, 1, 1)) * x0
    assert torch.equal(out.losses, (xt * t.reshape(-1, 1, 1) - (x1 - x0)).pow(2).flatten(1).mean(1))


def test_beta_time_sampling_is_beta_1_5_1_in_our_direction():
    t = sample_flow_time(200_000, "cpu", "beta", torch.Generator().manual_seed(0))
    assert t.min() >= 0 and t.max() <= 0.999
    u = 1 - t / 0.999  # ~ Beta(1.5, 1): CDF u^1.5, mean 0.6
    assert float(u.mean()) == pytest.approx(0.6, abs=0.005)
    for q in (0.25, 0.5, 0.9):
        assert float((u <= q).float().mean()) == pytest.approx(q**1.5, abs=0.005)


def test_sampling_step_per_objective_and_solver():
    assert sampling_step("flow", "euler", 1, 128) is None
    assert sampling_step("shortcut", "euler", 4, 128) == 0.25
    assert sampling_step("meanflow", "euler", 1, 128) == 1.0
    assert sampling_step("shortcut", "midpoint", 2, 128) == 1 / 128
    assert sampling_step("meanflow", "dopri5", 0, 128) == 0.0
    check_objective_sampling("shortcut", "euler", 8, 8)
    with pytest.raises(ValueError, match="power of two"):
        check_objective_sampling("shortcut", "euler", 3, 128)


@pytest.mark.parametrize("objective", ["shortcut", "meanflow"])
def test_euler_one_is_exactly_one_unet_call_at_the_full_step(objective):
    cfg = tiny_config(image_hw=None, coupling="independent", objective=objective, solver="euler",
                      num_inference_steps=1)  # fmt: skip
    policy = CotPolicy(cfg).eval()
    calls, steps = [], []
    policy.inference_model.unet.register_forward_hook(lambda m, args, kw, out: calls.append(1), with_kwargs=True)
    policy.inference_model.step_encoder.register_forward_hook(lambda m, args, out: steps.append(args[0].clone()))
    obs = {k: v for k, v in random_batch(cfg, 3).items() if k.startswith("observation")}
    policy.predict_action_chunk(obs)
    assert len(calls) == 1 and policy.last_nfe == 1
    assert torch.equal(steps[0], torch.full((3,), cfg.time_scale))  # s = 1 (the whole interval), scaled as t


@pytest.mark.parametrize("objective", ["shortcut", "meanflow"])
def test_save_load_round_trip_keeps_the_step_embedding(objective, tmp_path):
    torch.manual_seed(0)
    cfg = tiny_config(image_hw=None, coupling="independent", objective=objective)
    policy = CotPolicy(cfg)
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(torch.randn_like(p) * 0.01)  # not the init: a load that re-initialises differs
    policy.save_pretrained(tmp_path)
    loaded = CotPolicy.from_pretrained(tmp_path)
    a, b = policy.state_dict(), loaded.state_dict()
    assert any(k.startswith("model.step_encoder.") for k in a)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert loaded.config.objective == objective
    obs = {k: v for k, v in random_batch(cfg, 2).items() if k.startswith("observation")}
    noise = torch.randn(2, cfg.horizon, 2)
    policy.eval()
    loaded.eval()
    torch.testing.assert_close(policy.predict_action_chunk(obs, noise=noise),
                               loaded.predict_action_chunk(obs, noise=noise), rtol=0, atol=0)  # fmt: skip


def test_flow_checkpoints_have_no_step_embedding_and_refuse_one():
    flow = CotPolicy(tiny_config(image_hw=None, coupling="independent"))
    assert flow.model.step_encoder is None
    assert not any(k.split(".")[1] == "step_encoder" for k in flow.state_dict() if "." in k)
    with pytest.raises(ValueError, match="second time input"):
        flow.model.velocity(torch.zeros(1), torch.zeros(1, 16, 2), torch.zeros(1, 2 * 2), torch.zeros(1))


@pytest.mark.parametrize(
    "overrides, pattern",
    [
        ({"objective": "shortcut", "solver": "euler", "num_inference_steps": 3}, "power of two"),
        ({"objective": "shortcut", "shortcut_finest_steps": 4, "solver": "euler", "num_inference_steps": 8},
         "power of two"),
        ({"objective": "meanflow", "adaflow": True}, "adaflow"),
        ({"objective": "shortcut", "time_sampling": "beta"}, "time_sampling"),
        ({"objective": "shortcut", "use_ema": False}, "shortcut_target"),
        ({"objective": "consistency"}, "objective"),
    ],
)  # fmt: skip
def test_refusals_are_one_line(overrides, pattern):
    with pytest.raises(ValueError, match=pattern) as e:
        tiny_config(image_hw=None, coupling="independent", **overrides)
    assert "\n" not in str(e.value)


def test_an_evaluation_grid_refuses_a_shortcut_step_count_before_any_rollout():
    from lerobot_cot.eval.settings import run_settings

    policy = CotPolicy(tiny_config(image_hw=None, coupling="independent", objective="shortcut", solver="euler",
                                   num_inference_steps=2))  # fmt: skip
    evaluated = []
    with pytest.raises(ValueError, match="power of two") as e:
        run_settings(policy, [("euler", 1), ("euler", 5)], lambda s, n: evaluated.append((s, n)) or {}, "sc", str)
    assert evaluated == [] and "\n" not in str(e.value)
    rows = run_settings(policy, [("euler", 4), ("midpoint", 3)], lambda s, n: {}, "sc", str)  # midpoint: any N
    assert [(r["solver"], r["nfe_setting"]) for r in rows] == [("euler", 4), ("midpoint", 3)]


def test_rtc_refuses_the_new_objectives_in_one_line():
    from lerobot_cot.policy.rtc import CotRTCConfig

    cfg = tiny_config(image_hw=None, coupling="independent", objective="meanflow", solver="euler",
                      num_inference_steps=2)  # fmt: skip
    policy = CotPolicy(cfg)
    policy.config.rtc_config = CotRTCConfig(enabled=True, execution_horizon=4)
    with pytest.raises(ValueError, match="objective='flow' only") as e:
        policy.init_rtc_processor()
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("objective", ["shortcut", "meanflow"])
def test_every_coupling_trains_the_objective_and_the_weights_move(objective, tiny_state_ds, lerobot_home):
    from helpers import config_for, train_steps, training_batches

    for coupling in ("independent", "ot", "cot"):
        torch.manual_seed(0)
        cfg = config_for(tiny_state_ds, coupling=coupling, objective=objective, crop_shape=None)
        policy = CotPolicy(cfg, dataset_meta=tiny_state_ds if coupling == "cot" else None)
        before = {k: v.clone() for k, v in policy.model.state_dict().items()}
        hist = train_steps(policy, training_batches(tiny_state_ds, cfg, 8), 3, 1e-3)
        assert all(math.isfinite(loss) for loss, _ in hist)
        after = policy.model.state_dict()
        moved = [k for k in before if not torch.equal(before[k], after[k])]
        assert any(k.startswith("step_encoder.") for k in moved) and any(k.startswith("unet.") for k in moved)
        key = "bootstrap_loss" if objective == "shortcut" else "mse"
        assert key in hist[-1][1] and ("clusters" in hist[-1][1]) == (coupling == "cot")


# ---- LeRobot's tools ----------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.e2e
@pytest.mark.parametrize("objective", ["shortcut", "meanflow"])
def test_lerobot_train_then_lerobot_eval(objective, tmp_path):
    make_tiny_dataset(tmp_path / "ds", repo_id="local/obj", image_hw=(96, 96), n_episodes=3, episode_len=20)
    env = offline_env(tmp_path)
    out = run(
        [
            str(BIN / "lerobot-train"), "--policy.type=cot", f"--policy.objective={objective}",
            "--policy.coupling=independent", "--dataset.repo_id=local/obj", f"--dataset.root={tmp_path / 'ds'}",
            "--policy.push_to_hub=false", "--policy.device=cpu", "--wandb.enable=false", "--steps=2",
            "--batch_size=8", "--save_freq=2", "--log_freq=1", "--num_workers=0",
            f"--output_dir={tmp_path / 'out'}", *SMALL_ARGS,
        ],
        env,
    )  # fmt: skip
    assert re.search(r"step:2 .*" + ("bootstrap_loss" if objective == "shortcut" else "mse") + r":\d", out), out[-3000:]
    ckpt = tmp_path / "out" / "checkpoints" / "last" / "pretrained_model"
    out = run(
        [
            str(BIN / "lerobot-eval"), f"--policy.path={ckpt}", "--env.type=pusht", "--env.episode_length=8",
            "--env.observation_height=96", "--env.observation_width=96", "--eval.n_episodes=1",
            "--eval.batch_size=1", "--eval.use_async_envs=false", "--policy.device=cpu",
            "--policy.solver=euler", "--policy.num_inference_steps=1", f"--output_dir={tmp_path / 'eval'}",
        ],
        env,
    )  # fmt: skip
    assert f"'objective': '{objective}'" in out
    assert re.search(r"Overall Aggregated Metrics:\s*\n.*?'avg_max_reward': ([0-9.e-]+)", out), out[-3000:]


@pytest.mark.slow
@pytest.mark.e2e
def test_two_process_training_with_meanflow(tmp_path):
    """torch.func.jvp refuses a DDP module: the policy must hand it the inner model under torchrun."""
    make_tiny_dataset(tmp_path / "ds", repo_id="local/ddp_mf", image_hw=None, env_state=True, n_episodes=3,
                      episode_len=20)  # fmt: skip
    env = offline_env(tmp_path)
    out = run_multiprocess(
        [
            str(BIN / "torchrun"), "--standalone", "--nproc_per_node=2", str(BIN / "lerobot-train"),
            "--policy.type=cot", "--policy.objective=meanflow", "--policy.coupling=independent",
            "--dataset.repo_id=local/ddp_mf", f"--dataset.root={tmp_path / 'ds'}", "--policy.push_to_hub=false",
            "--policy.device=cpu", "--wandb.enable=false", "--steps=2", "--batch_size=4", "--save_freq=2",
            "--log_freq=1", "--num_workers=0", f"--output_dir={tmp_path / 'out'}", *SMALL_ARGS,
        ],
        env,
    )  # fmt: skip
    assert re.search(r"Effective batch size: 4 x 2\b.*= 8\b", out), out[-2000:]
    assert re.search(r"step:2 .*mse:\d", out), out[-3000:]
    assert (tmp_path / "out" / "checkpoints" / "000002" / "pretrained_model" / "model.safetensors").exists()


def test_the_hub_card_names_the_objective():
    from lerobot_cot.policy.modeling_cot import card_section

    text = card_section(tiny_config(image_hw=None, coupling="independent", objective="shortcut"))
    assert "| `objective` | `shortcut` |" in text
    assert "| `objective` | `flow` |" in card_section(tiny_config(image_hw=None, coupling="independent"))


def test_meanflow_interval_draws():
    """paired is the earlier draw value for value; separate draws each end from its own logit-normal;
    whole rows are exactly [0, 1] and come first, equal rows last."""
    g = torch.Generator().manual_seed(0)
    r, t = sample_interval(1000, "cpu", equal_fraction=0.0, generator=torch.Generator().manual_seed(0))
    a, b = torch.sigmoid(torch.randn(2, 1000, generator=g) * 1.0 + 0.4)
    assert torch.equal(r, torch.minimum(a, b)) and torch.equal(t, torch.maximum(a, b))
    r, t = sample_interval(200_000, "cpu", equal_fraction=0.0, draw="separate", mean=0.6, std=1.6, end_mean=4.0,
                           end_std=1.6, generator=torch.Generator().manual_seed(1))  # fmt: skip
    h = t - r
    assert 0.015 < float((h > 0.9).double().mean()) < 0.03  # py-meanflow's tail (0.018 of all rows at 75 %)
    r, t = sample_interval(8, "cpu", equal_fraction=0.5, whole_fraction=0.25, generator=torch.Generator().manual_seed(2))
    assert r[:2].tolist() == [0.0, 0.0] and t[:2].tolist() == [1.0, 1.0]
    assert torch.equal(r[4:], t[4:]) and (t[2:4] > r[2:4]).all()
    r, t = sample_interval(1000, "cpu", equal_fraction=0.0, draw="uniform", generator=torch.Generator().manual_seed(3))
    assert (r <= t).all() and abs(float((t - r).mean()) - 1 / 3) < 0.03  # E|U1 - U2| = 1/3
    with pytest.raises(ValueError, match="meanflow_whole_fraction"):
        sample_interval(8, "cpu", equal_fraction=0.75, whole_fraction=0.5)


@pytest.mark.parametrize("objective", ["shortcut", "meanflow"])
def test_zero_time_sampling_regresses_the_one_step_of_a_step_size_network(objective):
    """``time_sampling="zero"`` with a step-size objective trains ``f(x0, 0, 1)`` onto ``x1 - x0`` (the
    whole interval's average velocity of deterministic pairs) and nothing else: no JVP, no bootstrap."""
    torch.manual_seed(0)
    w = torch.randn(3)
    calls = []

    def f(x, t, s):
        calls.append((x, t, s))
        return torch.tanh(x * w[0] + bcast(t, x) * w[1] + bcast(s, x) * w[2])

    x0, x1 = torch.randn(6, 4, 2), torch.randn(6, 4, 2)
    mask = torch.ones(6, 4, dtype=torch.bool)
    mask[0, 2:] = False
    out = objective_loss(objective, f, x0, x1, mask, time_sampling="zero")
    assert len(calls) == 1  # one prediction; no target pass through the network
    x, t, s = calls[0]
    assert torch.equal(x, x0) and torch.equal(t, torch.zeros(6)) and torch.equal(s, torch.ones(6))
    pred = f(x0, torch.zeros(6), torch.ones(6))
    err = ((pred - (x1 - x0)) ** 2).mean(-1)
    expected = torch.stack([err[0, :2].mean(), *err[1:].mean(1)])
    torch.testing.assert_close(out.losses, expected)
    # "uniform" is the objective's own loss, which draws other times
    calls.clear()
    objective_loss(objective, f, x0, x1, mask, time_sampling="uniform")
    assert any(not torch.equal(c[1], torch.zeros(6)) for c in calls)
