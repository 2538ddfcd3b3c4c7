"""The AdaFlow baseline: the per-sample adaptive Euler sampler, the variance head on a frozen flow, its
checkpoints, its NFE accounting, and training it through lerobot-train with --policy.path."""

import json
import math
import re
import sys

import pytest
import torch
from draccus.utils import ParsingError
from safetensors.torch import load_file

from helpers import (
    BIN,
    SMALL_ARGS,
    SMALL_NET,
    config_for,
    make_tiny_dataset,
    offline_env,
    random_batch,
    run,
    tiny_config,
    train_steps,
    training_batches,
)
from lerobot_cot.core.adaflow import adaflow_step_size, adaptive_euler, variance_nll
from lerobot_cot.core.solvers import check_solver, integrate
from lerobot_cot.eval.settings import NfeCounter, parse_grid, run_settings
from lerobot_cot.policy.adaflow import velocity_and_features
from lerobot_cot.policy.configuration_cot import CotConfig
from lerobot_cot.policy.modeling_cot import CotPolicy

ADAFLOW = ["--adaflow=true", "--solver=adaflow"]


# ---- the sampler (pure tensors) ----------------------------------------------------------------------


def _constant_field(log_sigma: torch.Tensor, calls: list):
    """v = 1 everywhere; log sigma per sample of the full batch (picked by index)."""

    def step(t, x, index):
        calls.append(index.clone())
        return torch.ones_like(x), log_sigma[index]

    return step


@pytest.mark.parametrize("n", [1, 2, 5])
def test_zero_variance_takes_one_step_and_large_variance_takes_n(n):
    x0 = torch.randn(6, 4, 2)
    calls = []
    x, nfe = adaptive_euler(_constant_field(torch.full((6,), -30.0), calls), x0, eta=0.5, max_steps=n)
    assert nfe.tolist() == [1] * 6 and len(calls) == 1
    torch.testing.assert_close(x, x0 + 1.0)  # one step of h = 1
    calls = []
    x, nfe = adaptive_euler(_constant_field(torch.full((6,), 30.0), calls), x0, eta=0.5, max_steps=n)
    assert nfe.tolist() == [n] * 6 and len(calls) == n
    torch.testing.assert_close(x, x0 + 1.0)  # n steps of 1/n still end at t = 1


def test_each_sample_takes_its_own_steps_and_done_samples_are_not_evaluated():
    # eta / sigma: 1 (one step), 0.3 (4 steps: 0.3, 0.3, 0.3, 0.1), 1e-3 (clamped to 1/5: five steps)
    log_sigma = torch.log(torch.tensor([0.5, 0.5 / 0.3, 500.0]))
    calls = []
    x0 = torch.zeros(3, 2, 1)
    x, nfe = adaptive_euler(_constant_field(log_sigma, calls), x0, eta=0.5, max_steps=5)
    assert nfe.tolist() == [1, 4, 5]
    assert [c.tolist() for c in calls] == [[0, 1, 2], [1, 2], [1, 2], [1, 2], [2]]
    torch.testing.assert_close(x, torch.ones(3, 2, 1))


def test_the_step_size_follows_sigma_along_the_path():
    """sigma is asked for at every step, at the sample's current (t, x): here it changes at t = 0.5, so
    sample 0 steps 0.25, 0.25, 0.5 and sample 1 steps 0.5, 0.25, 0.25 (a size fixed at t = 0 would take
    four steps and two)."""
    eta, calls = 0.5, []

    def step(t, x, index):
        calls.append((index.tolist(), t.tolist()))
        early = torch.tensor([0.25, 0.5])[index]  # the step each sample asks for before t = 0.5
        late = torch.tensor([1.0, 0.25])[index]
        h = torch.where(t < 0.5, early, late)
        return torch.ones_like(x), torch.log(eta / h)  # eta / sigma = h

    x, nfe = adaptive_euler(step, torch.zeros(2, 3, 1), eta=eta, max_steps=8)
    assert nfe.tolist() == [3, 3]
    assert calls == [([0, 1], [0.0, 0.0]), ([0, 1], [0.25, 0.5]), ([0, 1], [0.5, 0.75])]
    torch.testing.assert_close(x, torch.ones(2, 3, 1))


def test_step_size_rule():
    t = torch.tensor([0.0, 0.0, 0.9])
    h = adaflow_step_size(torch.log(torch.tensor([0.25, 10.0, 0.01])), t, eta=0.5, max_steps=4)
    torch.testing.assert_close(h, torch.tensor([1.0, 0.25, 0.1]))


def test_nll_matches_its_formula_and_ignores_the_flow_gradient():
    v = torch.randn(3, 4, 2, requires_grad=True)
    x0, x1, log_sigma = torch.randn(3, 4, 2), torch.randn(3, 4, 2), torch.randn(3, requires_grad=True)
    err = (x1 - x0 - v).pow(2).sum((1, 2))
    expected = (err / (2 * log_sigma.exp() ** 2) + log_sigma).mean()
    loss = variance_nll(v, x0, x1, log_sigma)
    torch.testing.assert_close(loss, expected)
    loss.backward()
    assert v.grad is None and log_sigma.grad is not None


def test_solver_value_and_its_errors():
    check_solver("adaflow", 3)  # any N >= 1: it counts Euler steps of one evaluation
    with pytest.raises(ValueError, match="num_inference_steps must be >= 1"):
        check_solver("adaflow", 0)
    with pytest.raises(ValueError, match="needs a variance head"):
        integrate(lambda t, x: x, torch.zeros(1, 2), solver="adaflow")
    assert parse_grid("adaflow:2,euler:1", "cot") == [("adaflow", 2), ("euler", 1)]


# ---- config ------------------------------------------------------------------------------------------


def test_solver_adaflow_without_a_head_is_a_config_error():
    with pytest.raises(
        ValueError, match=r"^`solver`='adaflow' needs a trained variance head.*`adaflow`=false"
    ):
        CotConfig(device="cpu", solver="adaflow")
    cfg = CotConfig(device="cpu", solver="adaflow", adaflow=True)
    assert cfg.num_inference_steps == 2 and cfg.adaflow_eta == 0.5
    assert type(cfg.get_scheduler_preset()).__name__ == "ConstantWithWarmupSchedulerConfig"
    assert (
        type(CotConfig(device="cpu").get_scheduler_preset()).__name__ != "ConstantWithWarmupSchedulerConfig"
    )


def test_adaflow_from_scratch_in_lerobot_train_is_an_error(tiny_state_ds, tmp_path):
    cfg = config_for(tiny_state_ds, coupling="independent", adaflow=True)
    with pytest.raises(ValueError, match=r"`adaflow`=true .* --policy.path="):
        CotPolicy(cfg, dataset_meta=tiny_state_ds)


# ---- the policy --------------------------------------------------------------------------------------


def _cfm_checkpoint(path, steps: int = 3, **overrides):
    """A briefly trained tiny CFM policy saved to ``path`` (no head)."""
    cfg = tiny_config(image_hw=None, env_state=True, coupling="independent", **overrides)
    policy = CotPolicy(cfg)
    opt = torch.optim.Adam(policy.get_optim_params(), lr=1e-3)
    for i in range(steps):
        loss, _ = policy(random_batch(cfg, seed=i))
        loss.backward()
        opt.step()
        opt.zero_grad()
        policy.update()
    policy.save_pretrained(path)
    return cfg


def _load(path, *overrides: str, **kwargs) -> CotPolicy:
    """As lerobot-train / lerobot-eval load ``--policy.path`` with ``--policy.<field>`` overrides."""
    cfg = CotConfig.from_pretrained(path, cli_overrides=list(overrides))
    return CotPolicy.from_pretrained(path, config=cfg, **kwargs)


def _train_head(policy: CotPolicy, cfg, steps: int = 3, lr: float = 1e-2) -> None:
    policy.train()
    history = train_steps(policy, (random_batch(cfg, seed=100 + i) for i in range(steps)), steps, lr)
    assert all(math.isfinite(loss) and set(info) == {"sigma", "flow_err"} for loss, info in history)
    policy.eval()


def _force_head(policy: CotPolicy, log_sigma: float) -> None:
    last = policy.variance_head.net[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.fill_(log_sigma)
        policy.variance_head.num_updates.fill_(1)


@pytest.fixture
def cfm(tmp_path):
    cfg = _cfm_checkpoint(tmp_path / "cfm")
    return tmp_path / "cfm", cfg


def _unet_calls(policy: CotPolicy) -> list:
    calls = []
    policy.ema_model.unet.register_forward_hook(lambda m, i, o: calls.append(i[0].shape[0]))
    return calls


@pytest.mark.parametrize("n", [2, 4])
def test_forced_head_gives_one_step_or_n(cfm, n):
    path, cfg = cfm
    policy = _load(path, *ADAFLOW, f"--num_inference_steps={n}")
    calls = _unet_calls(policy)
    batch = random_batch(cfg, batch_size=4)
    _force_head(policy, -20.0)  # sigma -> 0: the flow is straight here, one step of h = 1
    policy.predict_action_chunk(batch)
    assert policy.last_nfe == 1.0 and calls == [4]
    calls.clear()
    _force_head(policy, 20.0)  # sigma huge: every step is the shortest, 1/N
    policy.predict_action_chunk(batch)
    assert policy.last_nfe == float(n) and calls == [4] * n


def test_a_zero_variance_step_is_one_euler_step_of_the_same_flow(cfm):
    path, cfg = cfm
    policy = _load(path, *ADAFLOW)
    _force_head(policy, -20.0)
    plain = _load(path, "--solver=euler", "--num_inference_steps=1")
    batch = random_batch(cfg, batch_size=3)
    noise = torch.randn(3, cfg.horizon, 2)
    assert torch.equal(
        policy.predict_action_chunk(batch, noise=noise), plain.predict_action_chunk(batch, noise=noise)
    )


def test_training_the_head_leaves_the_flow_and_its_ema_bit_identical(cfm):
    path, cfg = cfm
    policy = _load(path, *ADAFLOW)
    head_ids = {id(p) for p in policy.variance_head.parameters()}
    assert {id(p) for p in policy.get_optim_params()} == head_ids
    assert not any(p.requires_grad for p in policy.model.parameters())
    flow = {k: v.clone() for k, v in policy.state_dict().items() if not k.startswith("variance_head.")}
    head = {k: v.clone() for k, v in policy.variance_head.state_dict().items()}
    _train_head(policy, cfg, steps=3)
    for k, v in policy.state_dict().items():
        if not k.startswith("variance_head."):
            assert torch.equal(v, flow[k]), k  # model.*, ema_model.*, num_updates
    changed = [k for k, v in policy.variance_head.state_dict().items() if not torch.equal(v, head[k])]
    assert "net.0.weight" in changed and "net.2.weight" in changed
    assert int(policy.variance_head.num_updates) == 3
    # and against the file: the flow tensors are the CFM checkpoint's
    stored = load_file(str(path / "model.safetensors"))
    assert all(torch.equal(stored[k], v) for k, v in policy.state_dict().items() if k in stored)


def test_head_trains_on_the_ema_flow_in_eval_mode(cfm):
    path, cfg = cfm
    policy = _load(path, *ADAFLOW)
    policy.train()
    assert policy.variance_head.training and not policy.model.training and not policy.ema_model.training
    seen = []
    policy.ema_model.unet.register_forward_hook(lambda *a: seen.append("ema"))
    policy.model.unet.register_forward_hook(lambda *a: seen.append("raw"))
    policy(random_batch(cfg))
    assert seen == ["ema"]


def test_save_load_round_trip_keeps_the_head(cfm, tmp_path):
    path, cfg = cfm
    policy = _load(path, *ADAFLOW)
    _train_head(policy, cfg, steps=2)
    policy.save_pretrained(tmp_path / "ada")
    loaded = CotPolicy.from_pretrained(tmp_path / "ada")
    assert loaded.config.adaflow and loaded.config.solver == "adaflow"
    sd, sd2 = policy.state_dict(), loaded.state_dict()
    assert sd.keys() == sd2.keys() and any(k.startswith("variance_head.") for k in sd)
    assert all(torch.equal(sd[k], sd2[k]) for k in sd)
    batch = random_batch(cfg, batch_size=3)
    noise = torch.randn(3, cfg.horizon, 2)
    a1, a2 = policy.predict_action_chunk(batch, noise=noise), loaded.predict_action_chunk(batch, noise=noise)
    assert torch.equal(a1, a2) and policy.last_nfe == loaded.last_nfe
    # a saved head is loaded strictly: a head with a key missing is an error, not a fresh head
    tensors = load_file(str(tmp_path / "ada" / "model.safetensors"))
    del tensors["variance_head.net.0.bias"]
    from safetensors.torch import save_file

    save_file(tensors, str(tmp_path / "ada" / "model.safetensors"))
    with pytest.raises(ValueError, match=r"missing \['variance_head.net.0.bias'\]"):
        CotPolicy.from_pretrained(tmp_path / "ada")


def test_checkpoint_without_a_head_and_solver_adaflow(cfm):
    path, cfg = cfm
    # at config construction: solver=adaflow without adaflow=true (draccus wraps the config's ValueError)
    with pytest.raises(ParsingError) as err:
        _load(path, "--solver=adaflow")
    assert str(err.value.__cause__).startswith("`solver`='adaflow' needs a trained variance head")
    # at first sampling: adaflow=true gives a fresh head, which was never trained
    policy = _load(path, *ADAFLOW)
    with pytest.raises(RuntimeError, match="the variance head was never trained"):
        policy.predict_action_chunk(random_batch(cfg, batch_size=2))
    # a setting changed on a loaded policy (as the NFE sweep does) reaches the sampler's check
    plain = _load(path)
    plain.config.solver = "adaflow"
    with pytest.raises(RuntimeError, match="needs a variance head and this policy has none"):
        plain.predict_action_chunk(random_batch(cfg, batch_size=2))
    with pytest.raises(
        ValueError, match="grid setting 'adaflow' needs a checkpoint trained with adaflow=true"
    ):
        run_settings(_load(path), [("euler", 1), ("adaflow", 2)], lambda s, n: {}, "ck", str)
    # without adaflow the load stays strict: the head's keys are unexpected in a CFM policy... and a CFM
    # policy loads a CFM checkpoint with nothing missing
    assert _load(path).variance_head is None


def test_head_checkpoint_loaded_without_adaflow_is_an_error(cfm, tmp_path):
    path, cfg = cfm
    policy = _load(path, *ADAFLOW)
    _train_head(policy, cfg, steps=1)
    policy.save_pretrained(tmp_path / "ada")
    with pytest.raises(ValueError, match=r"unexpected \['variance_head"):
        _load(tmp_path / "ada", "--adaflow=false", "--solver=euler")


def test_nfe_counter_reports_the_mean_per_sample(cfm):
    path, cfg = cfm
    policy = _load(path, *ADAFLOW)
    _force_head(policy, 0.0)
    batch = random_batch(cfg, batch_size=4)
    noise = torch.randn(4, cfg.horizon, 2)
    # a head that is sure about two samples at t = 0 (picked by their features) and unsure about the others
    model = policy.ema_model
    with torch.no_grad():
        _, f0 = velocity_and_features(model, torch.zeros(4), noise, model.encode(policy._with_history(batch)))
    thr = f0.sum(-1).sort().values[1:3].mean()  # between the second and the third
    policy.variance_head.forward = lambda f: torch.where(f.sum(-1) < thr, -20.0, 20.0)
    counter = NfeCounter(policy)
    try:
        policy.predict_action_chunk(batch, noise=noise)
        assert policy.last_nfe == 1.5  # two samples took 1 step, two took 2
        assert counter.per_chunk() == 1.5 and counter.calls_per_chunk() == 2.0
    finally:
        counter.close()
    policy.config.solver, policy.config.num_inference_steps = "midpoint", 2
    counter = NfeCounter(policy)
    try:
        policy.predict_action_chunk(batch)
        assert counter.per_chunk() == counter.calls_per_chunk() == 2.0
    finally:
        counter.close()


def test_each_still_integrating_sample_keeps_its_own_observation(cfm):
    """When some samples have reached t = 1, the next network call evaluates the others only: each must
    get its own row of the conditioning, so every sample's chunk is the one it gets when sampled alone."""
    path, cfg = cfm
    policy = _load(path, *ADAFLOW)
    _force_head(policy, 0.0)
    batch = {k: v for k, v in random_batch(cfg, batch_size=4, seed=5).items() if k.startswith("observation")}
    noise = torch.randn(4, cfg.horizon, 2, generator=torch.Generator().manual_seed(6))
    model = policy.ema_model
    with torch.no_grad():
        _, f0 = velocity_and_features(model, torch.zeros(4), noise, model.encode(policy._with_history(batch)))
    done_first = f0[[0, 2]]  # samples 0 and 2 take one step, 1 and 3 two: the rest is not a prefix of the batch

    def head(f):
        near = (torch.cdist(f, done_first).min(-1).values < 1e-3 * done_first.norm(dim=-1).min()).float()
        return 40.0 * (0.5 - near)  # log sigma -20 (one step of h = 1) on samples 0 and 2, else +20

    policy.variance_head.forward = head
    together = policy.predict_action_chunk(batch, noise=noise)
    assert policy.last_nfe == 1.5
    for i in range(4):
        alone = policy.predict_action_chunk({k: v[i : i + 1] for k, v in batch.items()}, noise=noise[i : i + 1])
        assert policy.last_nfe == (1.0 if i in (0, 2) else 2.0)
        torch.testing.assert_close(together[i : i + 1], alone, atol=1e-5, rtol=1e-5)


@pytest.mark.slow  # fits a coupler and trains two policies
@pytest.mark.parametrize("coupling", ["ot", "cot"])
def test_works_on_ot_and_cot_checkpoints(tiny_state_ds, tmp_path, coupling):
    cache = str(tmp_path / "cache")
    cfg = config_for(tiny_state_ds, coupling=coupling, coupler_cache_dir=cache)
    policy = CotPolicy(cfg, dataset_meta=tiny_state_ds)
    batches = training_batches(tiny_state_ds, cfg, batch_size=8)
    train_steps(policy, batches, steps=2, lr=1e-3)
    policy.save_pretrained(tmp_path / "ck")
    ada = _load(tmp_path / "ck", *ADAFLOW, dataset_meta=tiny_state_ds)  # as lerobot-train --policy.path
    if coupling == "cot":
        assert ada.coupler.is_fitted  # the checkpoint's coupler, reused (its fingerprint matches)
        assert ada.coupler.fingerprint_hex == policy.coupler.fingerprint_hex
    flow = {k: v.clone() for k, v in ada.state_dict().items() if not k.startswith("variance_head.")}
    ada.train()
    history = train_steps(ada, batches, steps=2, lr=1e-2)
    assert all("gamma" not in info for _, info in history)  # no coupling statistics: independent pairs
    ada.eval()
    assert all(torch.equal(v, flow[k]) for k, v in ada.state_dict().items() if k in flow)
    actions = ada.predict_action_chunk(next(batches))
    assert actions.shape == (8, cfg.n_action_steps, 2) and torch.isfinite(actions).all()
    assert 1.0 <= ada.last_nfe <= 2.0


# ---- through LeRobot's trainer -----------------------------------------------------------------------

TINY = [*SMALL_ARGS, "--policy.pca_components=8", "--policy.num_clusters=4"]


def _train_cmd(tmp, fast: bool, ds: str, repo: str, out: str, *extra: str) -> list[str]:
    cmd = [sys.executable, "-m", "lerobot_cot.data.fast_data"] if fast else [str(BIN / "lerobot-train")]
    return cmd + [
        f"--dataset.repo_id={repo}", f"--dataset.root={tmp / ds}", "--policy.push_to_hub=false",
        "--policy.device=cpu", "--wandb.enable=false", "--steps=4", "--batch_size=8", "--save_freq=4",
        "--log_freq=1", "--num_workers=0", f"--output_dir={tmp / out}", *extra,
    ]  # fmt: skip


def _flow_then_head(tmp, fast: bool, repo: str, coupling: str) -> dict[str, str]:
    """Train a tiny flow on ``tmp/ds``, then its head from ``--policy.path``, checked; returns the env."""
    env = offline_env(tmp)
    run(_train_cmd(tmp, fast, "ds", repo, "cfm", "--policy.type=cot", f"--policy.coupling={coupling}", *TINY), env)
    cfm = tmp / "cfm" / "checkpoints" / "last" / "pretrained_model"
    log = run(_train_cmd(tmp, fast, "ds", repo, "ada", f"--policy.path={cfm}", "--policy.adaflow=true",
                         "--policy.solver=adaflow"), env)  # fmt: skip
    _check_head_run(tmp, "ada", log)
    return env


def _check_head_run(tmp, out: str, log: str) -> None:
    cfm = tmp / "cfm" / "checkpoints" / "last" / "pretrained_model"
    ada = tmp / out / "checkpoints" / "last" / "pretrained_model"
    assert re.search(r"step:4 .*sigma:\d+\.\d+.*flow_err:\d+\.\d+", log), log[-3000:]
    assert "COT: fitting" not in log  # the checkpoint's coupler is reused
    d, h = SMALL_NET["down_dims"][-1], CotConfig.adaflow_hidden_dim
    assert f"num_learnable_params={d * h + h + h + 1} " in log  # the head's two layers, nothing else
    cfg = json.loads((ada / "config.json").read_text())
    assert cfg["adaflow"] is True and cfg["solver"] == "adaflow"
    before, after = load_file(str(cfm / "model.safetensors")), load_file(str(ada / "model.safetensors"))
    assert set(after) - set(before) == {k for k in after if k.startswith("variance_head.")} != set()
    assert all(torch.equal(before[k], after[k]) for k in before)  # the flow (and EMA) bit-identical
    assert int(after["variance_head.num_updates"]) == 4
    train_cfg = json.loads((ada / "train_config.json").read_text())
    assert train_cfg["scheduler"]["type"] == "constant_with_warmup"
    assert (ada / "policy_preprocessor.json").exists()


@pytest.mark.slow
@pytest.mark.e2e
def test_lerobot_train_with_policy_path_trains_only_the_head_and_eval_uses_it(tmp_path):
    make_tiny_dataset(
        tmp_path / "ds", repo_id="local/ada_pusht", image_hw=(96, 96), n_episodes=3, episode_len=20
    )
    env = _flow_then_head(tmp_path, False, "local/ada_pusht", "cot")
    ada = tmp_path / "ada" / "checkpoints" / "last" / "pretrained_model"
    out = run(
        [
            str(BIN / "lerobot-eval"), f"--policy.path={ada}", "--env.type=pusht", "--env.episode_length=16",
            "--env.observation_height=96", "--env.observation_width=96", "--eval.n_episodes=1",
            "--eval.batch_size=1", "--eval.use_async_envs=false", "--policy.device=cpu",
            f"--output_dir={tmp_path / 'eval'}",
        ],
        env,
    )  # fmt: skip
    assert "'solver': 'adaflow'" in out and "'adaflow': True" in out
    # lerobot-eval has no NFE field: the policy logs the measured mean once, at exit
    m = re.search(r"COT: measured mean NFE per chunk ([0-9.]+) over (\d+) chunks \(solver=adaflow, at most 2\)", out)
    assert m and 1.0 <= float(m.group(1)) <= 2.0 and int(m.group(2)) > 0, out[-3000:]
    assert re.search(r"Overall Aggregated Metrics:\s*\n.*?'avg_max_reward': ([0-9.e-]+)", out), out[-3000:]


@pytest.mark.slow
@pytest.mark.e2e
def test_fast_trainer_takes_the_same_arguments(tmp_path):
    make_tiny_dataset(tmp_path / "ds", repo_id="local/ada_kp", image_hw=None, env_state=True, n_episodes=3)
    _flow_then_head(tmp_path, True, "local/ada_kp", "independent")
