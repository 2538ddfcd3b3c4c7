"""The COT policy: training forward, inference, EMA, save/load, coupler handling."""

import itertools

import pytest
import torch

from helpers import config_for, random_batch, tiny_config, train_steps, training_batches
from lerobot_cot.core.condition_coupler import CouplerFileError
from lerobot_cot.policy import coupler_data
from lerobot_cot.policy.modeling_cot import CotPolicy, ema_decay


@pytest.fixture
def cache(tmp_path):
    return str(tmp_path / "coupler_cache")


def real_batch(meta, cfg, n=16):
    return next(training_batches(meta, cfg, batch_size=n))


@pytest.mark.slow  # builds and runs policies for seconds each
@pytest.mark.parametrize("ds_name", ["tiny_image_ds", "tiny_state_ds"])
@pytest.mark.parametrize("coupling", ["cot", "ot", "independent"])
def test_forward_loss_and_gradients(request, ds_name, coupling, cache):
    meta = request.getfixturevalue(ds_name)
    cfg = config_for(meta, coupling=coupling, coupler_cache_dir=cache)
    policy = CotPolicy(cfg, dataset_meta=meta)
    batch = real_batch(meta, cfg)
    torch.manual_seed(3)
    loss, info = policy(batch)
    assert loss.ndim == 0 and torch.isfinite(loss)
    loss.backward()
    grads = [p.grad for p in policy.model.parameters() if p.requires_grad]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert sum(g.abs().sum() for g in grads) > 0
    assert all(p.grad is None for p in policy.ema_model.parameters())
    if cfg.image_features:  # the images reach the loss: the backbone learns, and other images encode otherwise
        assert policy.model.rgb_encoder[0].backbone[0].weight.grad.abs().sum() > 0
        other = {**batch, "observation.image": batch["observation.image"].flip(0)}
        with torch.no_grad():
            torch.manual_seed(5)  # the same random crops for both
            a = policy.model.encode(batch)
            torch.manual_seed(5)
            b = policy.model.encode(other)
        assert (a - b).abs().max() > 1e-3
    assert set(info) >= {"gamma", "cost_before", "cost_after"}
    if coupling == "cot":
        assert info["gamma"] > 0 and 1 <= info["clusters"] <= 4
        assert info["cost_after"] <= info["cost_before"] + 1e-9
    if coupling == "independent":
        assert info["cost_after"] == info["cost_before"]


def test_per_sample_losses(tiny_state_ds, cache):
    cfg = config_for(tiny_state_ds, coupler_cache_dir=cache)
    policy = CotPolicy(cfg, dataset_meta=tiny_state_ds)
    batch = real_batch(tiny_state_ds, cfg)
    torch.manual_seed(3)
    per_sample, _ = policy(batch, reduction="none")
    torch.manual_seed(3)
    mean, _ = policy(batch)
    assert per_sample.shape == (16,)
    assert torch.allclose(per_sample.mean(), mean)


@pytest.mark.slow  # builds and runs policies for seconds each
def test_select_action_refills_every_n_action_steps(tiny_image_ds, cache):
    cfg = config_for(tiny_image_ds, coupler_cache_dir=cache, n_action_steps=4)
    policy = CotPolicy(cfg, dataset_meta=tiny_image_ds).eval()
    calls = []
    original = policy.predict_action_chunk

    def counted(*a, **k):
        calls.append(1)
        return original(*a, **k)

    policy.predict_action_chunk = counted
    obs = {"observation.state": torch.randn(3, 2), "observation.image": torch.rand(3, 3, 64, 64)}
    for i in range(9):
        a = policy.select_action(dict(obs))
        assert a.shape == (3, 2)
        assert len(calls) == i // 4 + 1
    assert policy.last_nfe == 2
    policy.reset()
    policy.select_action(dict(obs))
    assert len(calls) == 4


@pytest.mark.slow  # builds and runs policies for seconds each
@pytest.mark.parametrize("solver,nfe", [("euler", 1), ("midpoint", 4), ("rk4", 4), ("dopri5", 1)])
def test_solver_settings_reach_inference(tiny_state_ds, cache, solver, nfe):
    cfg = config_for(tiny_state_ds, coupler_cache_dir=cache, solver=solver, num_inference_steps=nfe)
    policy = CotPolicy(cfg, dataset_meta=tiny_state_ds).eval()
    calls = itertools.count()
    unet_forward = policy.ema_model.unet.forward
    policy.ema_model.unet.forward = lambda *a, **k: (next(calls), unet_forward(*a, **k))[1]
    batch = real_batch(tiny_state_ds, cfg, n=2)
    actions = policy.predict_action_chunk(batch)
    assert actions.shape == (2, cfg.n_action_steps, 2)
    used = next(calls)
    assert used == policy.last_nfe
    if solver != "dopri5":
        assert used == nfe


@pytest.mark.slow  # builds and runs policies for seconds each
def test_save_load_round_trip(tiny_image_ds, cache, tmp_path):
    cfg = config_for(tiny_image_ds, coupler_cache_dir=cache)
    policy = CotPolicy(cfg, dataset_meta=tiny_image_ds)
    # Make the EMA differ from the trained weights so both are checked.
    train_steps(policy, training_batches(tiny_image_ds, cfg, batch_size=8), steps=3, lr=1e-2)
    policy.save_pretrained(tmp_path / "ckpt")
    loaded = CotPolicy.from_pretrained(tmp_path / "ckpt")
    sd, sd2 = policy.state_dict(), loaded.state_dict()
    assert sd.keys() == sd2.keys()
    for k in sd:
        assert torch.equal(sd[k], sd2[k]), k
    assert loaded.coupler.is_fitted and int(loaded.num_updates) == 3
    policy.eval()
    obs = {"observation.state": torch.randn(2, 2), "observation.image": torch.rand(2, 3, 64, 64)}
    torch.manual_seed(7)
    a1 = policy.select_action(dict(obs))
    torch.manual_seed(7)
    a2 = loaded.select_action(dict(obs))
    assert torch.equal(a1, a2)


@pytest.mark.slow  # builds and runs policies for seconds each
def test_training_loss_goes_down(tiny_state_ds, cache):
    torch.manual_seed(0)
    cfg = config_for(tiny_state_ds, coupler_cache_dir=cache, down_dims=(32, 64), time_embed_dim=32)
    policy = CotPolicy(cfg, dataset_meta=tiny_state_ds)
    history = train_steps(policy, training_batches(tiny_state_ds, cfg, batch_size=32), steps=150, lr=1e-3)
    losses = [loss for loss, _ in history]
    first, last = sum(losses[:20]) / 20, sum(losses[-20:]) / 20
    assert last < 0.6 * first, (first, last)


def _diffusion_policy_ema_decays(n: int, power: float, inv_gamma: float, lo: float, hi: float) -> list[float]:
    """The decays Diffusion Policy's ``EMAModel.step`` applies on its first ``n`` calls (update_after_step
    0): ``get_decay(optimization_step)`` with the counter read before it is incremented."""
    out = []
    for optimization_step in range(n):
        step = max(0, optimization_step - 0 - 1)
        value = 1 - (1 + step / inv_gamma) ** -power
        out.append(0.0 if step <= 0 else max(lo, min(value, hi)))
    return out


def test_ema_schedule_matches_diffusion_policy_step_for_step():
    cfg = tiny_config(image_hw=None, coupling="independent")
    ref = _diffusion_policy_ema_decays(2000, cfg.ema_power, cfg.ema_inv_gamma, cfg.ema_min_decay, cfg.ema_max_decay)
    ours = [ema_decay(cfg, k) for k in range(1, 2001)]
    assert ours[:3] == [0.0, 0.0, pytest.approx(1 - 2**-0.75)]
    assert ours == pytest.approx(ref, rel=0, abs=0)
    assert ema_decay(cfg, 10**9) == 0.9999

    # the policy applies that decay: track a reference EMA by hand over a few updates
    policy = CotPolicy(cfg)
    expected = [p.clone() for p in policy.ema_model.parameters()]
    for k in range(1, 6):
        with torch.no_grad():
            for p in policy.model.parameters():
                p.add_(float(k))
        policy.update()
        d = ref[k - 1]
        expected = [d * e + (1 - d) * p for e, p in zip(expected, policy.model.parameters(), strict=True)]
        for e, got in zip(expected, policy.ema_model.parameters(), strict=True):
            torch.testing.assert_close(got, e, rtol=1e-6, atol=1e-6)
    # the first two updates copy the weights exactly
    assert ref[0] == ref[1] == 0.0


def test_policy_builds_from_config_alone_and_cot_needs_a_coupler():
    cfg = tiny_config()
    policy = CotPolicy(cfg)
    assert not policy.coupler.is_fitted
    with pytest.raises(RuntimeError, match="coupling='cot' needs a fitted condition coupler"):
        policy(random_batch(cfg))
    # Other couplings train without one.
    cfg2 = tiny_config(coupling="ot")
    loss, _ = CotPolicy(cfg2)(random_batch(cfg2))
    assert torch.isfinite(loss)


def test_non_finite_batch_is_an_error(tiny_state_ds, cache):
    cfg = config_for(tiny_state_ds, coupler_cache_dir=cache)
    policy = CotPolicy(cfg, dataset_meta=tiny_state_ds)
    batch = real_batch(tiny_state_ds, cfg)
    batch["observation.state"][3, 0, 1] = float("nan")
    with pytest.raises(ValueError, match=r"non-finite values .* \['observation.state'\] at update 0"):
        policy(batch)
    batch = real_batch(tiny_state_ds, cfg)
    batch["action"][0, 0, 0] = float("inf")
    with pytest.raises(ValueError, match=r"\['action'\]"):
        policy(batch)


def test_identical_conditions_give_finite_loss(tiny_state_ds, cache):
    cfg = config_for(tiny_state_ds, coupler_cache_dir=cache)
    policy = CotPolicy(cfg, dataset_meta=tiny_state_ds)
    batch = real_batch(tiny_state_ds, cfg)
    for k in ("observation.state", "observation.environment_state"):
        batch[k] = batch[k][:1].expand_as(batch[k]).clone()
    loss, info = policy(batch)
    assert torch.isfinite(loss) and info["gamma"] == 0.0 and info["clusters"] == 1


def test_coupler_is_cached_not_refit(tiny_state_ds, cache, monkeypatch):
    cfg = config_for(tiny_state_ds, coupler_cache_dir=cache)
    first = CotPolicy(cfg, dataset_meta=tiny_state_ds)

    def no_fit(*a, **k):
        raise AssertionError("the coupler was refit")

    monkeypatch.setattr(coupler_data, "fit_coupler_on_dataset", no_fit)
    second = CotPolicy(config_for(tiny_state_ds, coupler_cache_dir=cache), dataset_meta=tiny_state_ds)
    for k, v in first.coupler.state_dict().items():
        assert torch.equal(v, second.coupler.state_dict()[k])
    # Another setting is another cache entry: it must fit.
    with pytest.raises(AssertionError, match="refit"):
        CotPolicy(
            config_for(tiny_state_ds, coupler_cache_dir=cache, num_clusters=3), dataset_meta=tiny_state_ds
        )


def test_coupler_fit_uses_the_whole_dataset(tiny_state_ds, cache):
    cfg = config_for(tiny_state_ds, coupler_cache_dir=cache, num_clusters=0)
    policy = CotPolicy(cfg, dataset_meta=tiny_state_ds)
    # Block scaling makes each block's total variance over every frame 1 (history included).
    frames = coupler_data.DatasetFrames.from_dataset(
        __import__("lerobot.datasets", fromlist=["LeRobotDataset"]).LeRobotDataset(
            tiny_state_ds.repo_id, root=tiny_state_ds.root
        ),
        cfg,
        tiny_state_ds.stats,
        batch_size=50,
        progress=False,
    )
    assert frames.num_samples == tiny_state_ds.total_frames == 180
    feats = torch.cat([policy.coupler.features(im, st) for im, st in frames()])
    assert feats[:, :4].double().var(0).sum().item() == pytest.approx(1.0, rel=1e-4)
    assert feats[:, 4:].double().var(0).sum().item() == pytest.approx(1.0, rel=1e-4)


def test_coupler_file_from_another_dataset_is_rejected(tiny_state_ds, tiny_image_ds, cache, tmp_path):
    cfg = config_for(tiny_state_ds, coupler_cache_dir=cache)
    CotPolicy(cfg, dataset_meta=tiny_state_ds)
    cached = next((tmp_path / "coupler_cache").glob("*.safetensors"))
    # Same features, other settings: the fingerprint differs.
    cfg_other = config_for(tiny_state_ds, coupler_path=str(cached), coupler_seed=5)
    with pytest.raises(CouplerFileError, match="fit for another dataset or config"):
        CotPolicy(cfg_other, dataset_meta=tiny_state_ds)


def test_checkpoint_coupler_must_match_the_training_dataset(tiny_state_ds, cache, tmp_path, monkeypatch):
    cfg = config_for(tiny_state_ds, coupler_cache_dir=cache)
    CotPolicy(cfg, dataset_meta=tiny_state_ds).save_pretrained(tmp_path / "ckpt")
    # Resuming on the same dataset: loads, never refits.
    monkeypatch.setattr(coupler_data, "fit_coupler_on_dataset", lambda *a, **k: pytest.fail("refit"))
    CotPolicy.from_pretrained(tmp_path / "ckpt", dataset_meta=tiny_state_ds)
    # The same checkpoint against other data (other stats -> other fingerprint) is an error.
    other = type("Meta", (), {})()
    other.repo_id, other.root = tiny_state_ds.repo_id, tiny_state_ds.root
    other.total_frames, other.total_episodes = tiny_state_ds.total_frames + 1, tiny_state_ds.total_episodes
    other.stats = tiny_state_ds.stats
    with pytest.raises(ValueError, match="was fit on another dataset"):
        CotPolicy.from_pretrained(tmp_path / "ckpt", dataset_meta=other)


@pytest.mark.slow  # builds and runs policies for seconds each
def test_inference_input_errors(tiny_image_ds, cache):
    cfg = config_for(tiny_image_ds, coupler_cache_dir=cache)
    policy = CotPolicy(cfg, dataset_meta=tiny_image_ds).eval()
    with pytest.raises(KeyError, match="observation.image"):
        policy.select_action({"observation.state": torch.randn(1, 2)})
    with pytest.raises(
        ValueError, match=r"'observation.image' has shape \(1, 3, 96, 96\); expected \(B, 3, 64, 64\)"
    ):
        policy.select_action(
            {"observation.state": torch.randn(1, 2), "observation.image": torch.rand(1, 3, 96, 96)}
        )
    with pytest.raises(ValueError, match=r"'observation.state' has shape \(1, 5\); expected \(B, 2\)"):
        policy.select_action(
            {"observation.state": torch.randn(1, 5), "observation.image": torch.rand(1, 3, 64, 64)}
        )


@pytest.mark.slow  # builds and runs policies for seconds each
def test_two_cameras_and_a_coupler_fit_by_hand():
    """Any number of cameras: both go through the encoder and the coupler's PCA block."""
    from lerobot.configs import FeatureType, PolicyFeature

    from lerobot_cot.core.condition_coupler import fit_coupler
    from lerobot_cot.policy.coupler_data import coupler_blocks

    # 64 x 64 (crops of 60): the encoders' 2 x 2 feature maps make the encoding depend on the image
    cfg = tiny_config(image_hw=(64, 64), crop_shape=(60, 60))
    cfg.input_features["observation.images.wrist"] = PolicyFeature(type=FeatureType.VISUAL, shape=(3, 64, 64))
    policy = CotPolicy(cfg)
    assert policy.coupler.image_dim == 2 * 2 * 3 * 64 * 64
    batches = [random_batch(cfg, 16, seed=s) for s in range(4)]
    fit_coupler(policy.coupler, lambda: (coupler_blocks(b, cfg) for b in batches), 64, progress=False)
    loss, info = policy(batches[0])
    assert torch.isfinite(loss) and info["clusters"] >= 1
    assert len(policy.model.rgb_encoder) == 2
    policy.eval()
    # each camera reaches its own encoder: another wrist image moves the wrist block only, and the block is
    # that encoder's features of that image
    with torch.no_grad():
        base = policy.model.encode(batches[1]).view(16, cfg.n_obs_steps, -1)
        other = {**batches[1], "observation.images.wrist": batches[2]["observation.images.wrist"]}
        moved = policy.model.encode(other).view(16, cfg.n_obs_steps, -1)
        d = policy.model.rgb_encoder[1].feature_dim
        wrist = policy.model.rgb_encoder[1](other["observation.images.wrist"].flatten(0, 1)).view(16, cfg.n_obs_steps, d)
    state_and_front = 2 + policy.model.rgb_encoder[0].feature_dim
    torch.testing.assert_close(moved[..., :state_and_front], base[..., :state_and_front], rtol=0, atol=0)
    assert (moved[..., state_and_front:] - base[..., state_and_front:]).abs().max() > 1e-3
    torch.testing.assert_close(moved[..., state_and_front:], wrist)
    obs = {k: v[:, -1] for k, v in batches[1].items() if k.startswith("observation")}
    assert policy.select_action(obs).shape == (16, 2)


def test_more_clusters_than_frames_is_an_error(tiny_state_ds, cache):
    cfg = config_for(tiny_state_ds, coupler_cache_dir=cache, num_clusters=500)
    with pytest.raises(ValueError, match="num_clusters=500 is larger than the 180 frames"):
        CotPolicy(cfg, dataset_meta=tiny_state_ds)


def test_non_finite_loss_is_an_error_with_the_update(tiny_state_ds, cache, monkeypatch):
    cfg = config_for(tiny_state_ds, coupler_cache_dir=cache)
    policy = CotPolicy(cfg, dataset_meta=tiny_state_ds)
    policy.num_updates.fill_(41)
    monkeypatch.setattr(policy.model, "velocity", lambda t, x, g, s=None: torch.full_like(x, float("inf")))
    with pytest.raises(FloatingPointError, match="non-finite at update 41"):
        policy(real_batch(tiny_state_ds, cfg))


def test_fit_batches_are_normalised_as_the_preprocessor_does(tiny_image_ds, cache):
    """The coupler fit's fused image normalisation equals LeRobot's NormalizerProcessorStep."""
    from lerobot.datasets import LeRobotDataset

    from lerobot_cot.policy.coupler_data import coupler_blocks
    from lerobot_cot.policy.processor_cot import make_cot_pre_post_processors

    cfg = config_for(tiny_image_ds, coupler_cache_dir=cache)
    ds = LeRobotDataset(tiny_image_ds.repo_id, root=tiny_image_ds.root)
    frames = coupler_data.DatasetFrames.from_dataset(
        ds, cfg, tiny_image_ds.stats, batch_size=10, progress=False
    )
    image, states = next(iter(frames()))
    pre, _ = make_cot_pre_post_processors(cfg, tiny_image_ds.stats)
    # Samples 0..9 of episode 0: history (max(i-1, 0), i), exactly as LeRobot pads delta_timestamps.
    idx = [(max(i - 1, 0), i) for i in range(10)]
    raw = {
        "observation.image": torch.stack([torch.stack([ds[j]["observation.image"] for j in p]) for p in idx]),
        "observation.state": torch.stack([torch.stack([ds[j]["observation.state"] for j in p]) for p in idx]),
    }
    ref_image, ref_states = coupler_blocks(pre(raw), cfg)
    assert torch.allclose(image, ref_image, atol=1e-5)
    assert torch.allclose(states[0], ref_states[0], atol=1e-6)


def test_model_card_has_cot_tag_settings_and_eval_metrics(tiny_state_ds, cache, tmp_path, monkeypatch):
    import json
    import types

    import huggingface_hub

    monkeypatch.setattr(huggingface_hub.ModelCard, "validate", lambda self, **kw: None)  # a Hub call

    policy = CotPolicy(config_for(tiny_state_ds, coupler_cache_dir=cache, coupling="ot"), dataset_meta=tiny_state_ds)
    cfg = types.SimpleNamespace(output_dir=tmp_path, steps=10, batch_size=4, seed=0, optimizer=None,
                                dataset=types.SimpleNamespace(repo_id="local/tiny_state"))  # fmt: skip
    card = policy.generate_model_card("local/tiny_state", "cot", None, None, cfg=cfg, dataset_meta=tiny_state_ds)
    assert "cot" in card.data.tags and "flow-matching" in card.data.tags
    assert "| `coupling` | `ot` |" in card.text and "local/tiny_state" in card.content
    assert "## Measured evaluation" not in card.text
    overall = {"avg_max_reward": 0.8125, "avg_sum_reward": 40.0, "pc_success": 50.0, "n_episodes": 8}
    (tmp_path / "eval_info.json").write_text(json.dumps({"overall": overall}))
    card = policy.generate_model_card("local/tiny_state", "cot", None, None, cfg=cfg, dataset_meta=tiny_state_ds)
    assert "| avg_max_reward | 0.8125 |" in card.text and "| n_episodes | 8 |" in card.text


@pytest.mark.slow  # builds and runs policies for seconds each
def test_sampler_settings_changed_on_the_policy_config_reach_the_ema_model(tiny_state_ds, cache):
    policy = CotPolicy(config_for(tiny_state_ds, coupler_cache_dir=cache), dataset_meta=tiny_state_ds).eval()
    batch = {k: v[:, -1] for k, v in real_batch(tiny_state_ds, policy.config, n=2).items() if k.startswith("obs")}
    for solver, nfe in (("euler", 1), ("midpoint", 4), ("euler", 3)):
        policy.config.solver, policy.config.num_inference_steps = solver, nfe
        policy.reset()
        policy.predict_action_chunk(batch)
        assert policy.last_nfe == nfe, (solver, nfe)


def test_fitting_the_coupler_leaves_the_global_rng_alone(tiny_image_ds, tmp_path):
    """A first run (fits the coupler) and a later one (loads it from the cache) start identically."""
    cfg = lambda: config_for(tiny_image_ds, coupler_cache_dir=str(tmp_path / "c"))  # noqa: E731
    torch.manual_seed(7)
    fitted = CotPolicy(cfg(), dataset_meta=tiny_image_ds).state_dict()
    after_fit = torch.rand(3)
    torch.manual_seed(7)
    cached = CotPolicy(cfg(), dataset_meta=tiny_image_ds).state_dict()
    assert torch.equal(after_fit, torch.rand(3))
    assert fitted.keys() == cached.keys() and all(torch.equal(fitted[k], cached[k]) for k in fitted)


def test_coupling_pool_one_is_the_per_batch_loss(tiny_state_ds, cache):
    """coupling_pool=1 (the default) is the per-batch coupling, spelled out here step for step."""
    from lerobot_cot.core.coupling import couple
    from lerobot_cot.core.flow import flow_matching_loss, interpolate, sample_time

    cfg = config_for(tiny_state_ds, coupler_cache_dir=cache, coupling_pool=1)
    policy = CotPolicy(cfg, dataset_meta=tiny_state_ds)
    assert policy._coupling_pool is None
    batch = real_batch(tiny_state_ds, cfg)
    torch.manual_seed(5)
    loss, info = policy(batch)
    torch.manual_seed(5)
    b = policy._with_history(batch)
    x1 = b["action"]
    c1, _ = policy.coupler(*coupler_data.coupler_blocks(b, cfg))
    pairing = couple(torch.randn_like(x1), x1, "cot", c1=c1, gamma="auto", gamma_ratio=cfg.gamma_ratio)
    global_cond = policy.model.encode(b)
    t = sample_time(x1.shape[0], x1.device)
    v = policy.model.velocity(t, interpolate(pairing.x0, x1, t), global_cond)
    assert torch.equal(loss, flow_matching_loss(v, pairing.x0, x1))
    assert info["cost_after"] == pairing.cost_after and "pooled" not in info


def test_coupling_pool_trains_every_pooled_pair_once_and_optimally(tiny_state_ds, cache, monkeypatch):
    """P = 3 batches of 8 with coupling='ot': two warm-up steps on the incoming batch, then the first
    pool's 24 pairs over three steps, each action and noise row once, optimal over the pool."""
    from scipy.optimize import linear_sum_assignment

    from lerobot_cot.core.coupling import pairwise_sq_dists
    from lerobot_cot.policy import modeling_cot

    p, b = 3, 8
    cfg = config_for(tiny_state_ds, coupler_cache_dir=cache, coupling="ot", coupling_pool=p)
    policy = CotPolicy(cfg, dataset_meta=tiny_state_ds)
    trained, pools = [], []
    loss_fn, pair = modeling_cot.objective_loss, policy._pair

    def recording_loss(objective, f, x0, x1, *args, **kw):
        trained.append((x0.detach().clone(), x1.detach().clone()))
        return loss_fn(objective, f, x0, x1, *args, **kw)

    def recording_pair(batch):
        x0, info = pair(batch)
        pools.append((batch, x0, info))
        return x0, info

    monkeypatch.setattr(modeling_cot, "objective_loss", recording_loss)
    policy._pair = recording_pair
    batches = training_batches(tiny_state_ds, cfg, batch_size=b)
    incoming, infos = [], []
    for step in range(2 * p):
        incoming.append(next(batches))
        if step == 2 * p - 1:
            with pytest.warns(UserWarning, match="pooled pairs"):
                loss, info = policy(incoming[-1], reduction="none")
            assert loss.shape == (b,)
        else:
            loss, info = policy(incoming[-1])
            assert loss.ndim == 0
        assert torch.isfinite(loss).all()
        infos.append(info)
    loss.mean().backward()
    assert all(q.grad is not None for q in policy.model.parameters() if q.requires_grad)
    assert [i["pooled"] for i in infos] == [0.0] * (p - 1) + [1.0] * (p + 1)
    # warm-up: the incoming batch itself, coupled alone
    for step in range(p - 1):
        assert torch.equal(trained[step][1], incoming[step]["action"])
    # pooled: the coupling ran once on the first P batches joined (and once more at the last step)
    pool_batch, pool_x0, pool_info = pools[p - 1]
    assert len(pools) == p + 1 and pool_batch["action"].shape[0] == p * b
    assert torch.equal(pool_batch["action"], torch.cat([x["action"] for x in incoming[:p]]))
    x0 = torch.cat([t[0] for t in trained[p - 1 : 2 * p - 1]])
    x1 = torch.cat([t[1] for t in trained[p - 1 : 2 * p - 1]])
    assert all(t[1].shape[0] == b for t in trained[p - 1 :])

    def row_multiset(x):
        return sorted(map(tuple, x.flatten(1).tolist()))

    assert row_multiset(x1) == row_multiset(pool_batch["action"])  # each pooled action once
    assert row_multiset(x0) == row_multiset(pool_x0)  # each pooled noise row once
    ours = float(pairwise_sq_dists(x0, x1).diagonal().sum())
    cost = pairwise_sq_dists(pool_x0, pool_batch["action"]).numpy()
    r, c = linear_sum_assignment(cost)
    assert ours == pytest.approx(float(cost[r, c].sum()), rel=1e-9)
    assert all(infos[s] == {**pool_info, "pooled": 1.0} for s in range(p - 1, 2 * p - 1))
    # eval batches (lerobot-train's eval loss) are coupled alone and never enter the pool
    collected = policy._coupling_pool.collected
    policy.eval()
    _, info = policy(incoming[0])
    assert info["pooled"] == 0.0 and policy._coupling_pool.collected == collected


def test_coupler_block_scaling_is_its_own_cache_entry_and_survives_save_load(
    tiny_state_ds, cache, tmp_path, monkeypatch
):
    scaled = CotPolicy(config_for(tiny_state_ds, coupler_cache_dir=cache), dataset_meta=tiny_state_ds)
    cfg = config_for(tiny_state_ds, coupler_cache_dir=cache, coupler_block_scaling="none")
    assert coupler_data.coupler_fingerprint(cfg, tiny_state_ds) != scaled.coupler.fingerprint_hex
    plain = CotPolicy(cfg, dataset_meta=tiny_state_ds)  # fits: the per-block file is not reused
    assert len(list((tmp_path / "coupler_cache").glob("*.safetensors"))) == 2
    assert torch.equal(plain.coupler.block_scale, torch.ones(2))
    assert not torch.equal(scaled.coupler.block_scale, torch.ones(2))
    batch = plain._with_history(real_batch(tiny_state_ds, cfg))
    _, states = coupler_data.coupler_blocks(batch, cfg)
    assert torch.equal(plain.coupler.features(None, states), torch.cat(states, dim=1))
    # the checkpoint keeps the setting (config.json) and the fitted tensors, and loads without a refit
    plain.save_pretrained(tmp_path / "ckpt")
    monkeypatch.setattr(coupler_data, "fit_coupler_on_dataset", lambda *a, **k: pytest.fail("refit"))
    loaded = CotPolicy.from_pretrained(tmp_path / "ckpt", dataset_meta=tiny_state_ds)
    assert loaded.config.coupler_block_scaling == "none" and loaded.coupler.block_scaling == "none"
    for k, v in plain.coupler.state_dict().items():
        assert torch.equal(v, loaded.coupler.state_dict()[k]), k
    # ... and is refused for training with the other setting
    other = config_for(tiny_state_ds, coupler_cache_dir=cache, coupler_block_scaling="per_block")
    with pytest.raises(ValueError, match="other coupler settings"):
        CotPolicy.from_pretrained(tmp_path / "ckpt", config=other, dataset_meta=tiny_state_ds)
