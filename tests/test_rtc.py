"""Real-Time Chunking: the frozen prefix is reproduced, aligned with the executed window, the guidance
acting on the prefix's window only; the guidance weight cap and its warning; the modes and solvers
refused; no autograd graph through the network; the observation history of direct predict_action_chunk
calls."""

import dataclasses
import inspect
import warnings

import draccus
import pytest
import torch
from lerobot.policies.rtc.configuration_rtc import RTCConfig
from lerobot.rollout.inference.rtc import supports_rtc_inference

from helpers import tiny_config
from lerobot_cot.core.solvers import integrate
from lerobot_cot.policy import modeling_cot
from lerobot_cot.policy.modeling_cot import CotPolicy
from lerobot_cot.policy.rtc import CotRTCConfig, PrefixGuidance, RTCWeightCapWarning, guidance_weight

# euler and midpoint integrate the guided field exactly; float32 rounding is what is left
PREFIX_TOL = 1e-5


def rtc_policy(solver: str = "euler", nfe: int = 1, n_obs_steps: int = 2, clip: bool = True, **rtc) -> CotPolicy:
    rtc = {"execution_horizon": 10, **rtc}
    cfg = tiny_config(image_hw=None, coupling="independent", solver=solver, num_inference_steps=nfe,
                      n_obs_steps=n_obs_steps, clip_actions=clip, use_ema=False,
                      rtc_config=RTCConfig(**rtc))  # fmt: skip
    torch.manual_seed(0)
    return CotPolicy(cfg).eval()


def state(seed: int, b: int = 1) -> dict[str, torch.Tensor]:
    return {"observation.state": torch.randn(b, 2, generator=torch.Generator().manual_seed(seed))}


def test_our_rtc_config_mirrors_lerobots():
    """CotConfig.rtc_config is typed with a copy of LeRobot's RTCConfig (importing LeRobot's would load
    every policy on each plugin import); the copy must keep its fields and defaults."""
    from lerobot_cot.policy.rtc import CotRTCConfig

    ours = {f.name: f.default for f in dataclasses.fields(CotRTCConfig)}
    theirs = {f.name: f.default for f in dataclasses.fields(RTCConfig)}
    # LeRobot 0.6.1's RTCConfig predates `mode` (main has it, default "guided"); every other field is shared
    assert ours == {"mode": "guided", **theirs}
    with pytest.raises(ValueError, match="max_guidance_weight"):
        CotRTCConfig(max_guidance_weight=0)
    with pytest.raises(ValueError, match="rtc mode must be one of"):
        CotRTCConfig(mode="bogus")
    # what lerobot-rollout assigns is LeRobot's own class; the policy takes it as well as ours
    policy = rtc_policy()
    policy.config.rtc_config = CotRTCConfig(execution_horizon=12)
    policy.init_rtc_processor()
    assert policy.rtc_enabled and policy.predict_action_chunk(state(0), prev_chunk_left_over=torch.zeros(1, 12, 2),
                                                              inference_delay=2).shape == (1, 15, 2)  # fmt: skip


def test_lerobot_rtc_engine_accepts_the_policy():
    policy = rtc_policy()
    assert supports_rtc_inference(policy)
    inspect.signature(policy.predict_action_chunk).bind(
        {}, inference_delay=1, prev_chunk_left_over=None, execution_horizon=10
    )


def test_trained_mode_is_refused_naming_what_is_supported():
    """LeRobot main's mode='trained' needs a policy trained with prefix conditioning; the config parses
    (as LeRobot's does) and the policy refuses it in one line, on the command line and from rollout."""
    with pytest.raises(ValueError, match=r"mode='trained' is not supported .* supports mode='guided' only"):
        tiny_config(image_hw=None, solver="euler", rtc_config=CotRTCConfig(mode="trained"))
    tiny_config(image_hw=None, solver="euler", rtc_config=CotRTCConfig(mode="trained", enabled=False))  # off: fine
    from lerobot.configs.train import TrainPipelineConfig

    import lerobot_policy_cot  # noqa: F401  (its config errors name the field, as on the command line)

    args = ["--policy.type=cot", "--dataset.repo_id=local/x", "--policy.solver=euler"]
    parsed = draccus.parse(config_class=TrainPipelineConfig, args=[*args, "--policy.rtc_config.mode=guided"])
    assert parsed.policy.rtc_config.mode == "guided"
    with pytest.raises(draccus.utils.ParsingError) as err:
        draccus.parse(config_class=TrainPipelineConfig, args=[*args, "--policy.rtc_config.mode=trained"])
    lines = [ln for ln in str(err.value).splitlines() if "mode='trained'" in ln]
    assert len(lines) == 1 and "supports mode='guided' only" in lines[0]
    if "mode" in {f.name for f in dataclasses.fields(RTCConfig)}:  # LeRobot main: what lerobot-rollout assigns
        policy = rtc_policy()
        policy.config.rtc_config = RTCConfig(mode="trained", execution_horizon=10)
        with pytest.raises(ValueError, match="supports mode='guided' only"):
            policy.init_rtc_processor()


@pytest.mark.parametrize("n_obs_steps", [1, 2, 3])
@pytest.mark.parametrize("solver,nfe", [("euler", 1), ("midpoint", 2), ("euler", 4), ("midpoint", 4)])
@pytest.mark.parametrize("delay", [1, 3, 6])
def test_the_frozen_prefix_is_reproduced(solver, nfe, delay, n_obs_steps):
    policy = rtc_policy(solver, nfe, n_obs_steps)
    most = 16 - n_obs_steps + 1  # horizon - n_obs_steps + 1 actions from the current step on
    prefix = torch.rand(1, 10, 2) * 2 - 1
    noise = torch.randn(1, 16, 2, generator=torch.Generator().manual_seed(1))
    free = policy.predict_action_chunk(state(0), noise=noise)
    policy.reset()
    guided = policy.predict_action_chunk(state(0), noise=noise, inference_delay=delay, prev_chunk_left_over=prefix)
    assert guided.shape == free.shape == (1, most, 2)
    torch.testing.assert_close(guided[:, :delay], prefix[:, :delay], atol=PREFIX_TOL, rtol=0)
    # the untrained network's own chunk is far from the random prefix, so the guidance did the work
    assert (free[:, :delay] - prefix[:, :delay]).abs().max() > 0.1


class RecordingGuidance(PrefixGuidance):
    """PrefixGuidance that also records, per evaluation, (t, x, the network's own velocity, the guided one)."""

    calls: list = []

    def __call__(self, t, x):
        guided = super().__call__(t, x)
        RecordingGuidance.calls.append((float(t[0]), x.clone(), self.velocity(t, x), guided))
        return guided


@pytest.mark.parametrize("n_obs_steps", [1, 2, 3])
@pytest.mark.parametrize("solver", ["euler", "midpoint"])
def test_the_guidance_acts_on_the_prefix_window_only(monkeypatch, solver, n_obs_steps):
    """At every evaluation, in the U-Net chunk's frame (the executed window starts at n_obs_steps - 1):
    on the frozen actions the guided velocity is the straight path to the prefix, (prefix - x) / (1 - t);
    on the past steps and past the execution horizon (prefix weight 0) it is the network's own."""
    delay, horizon = 3, 8
    monkeypatch.setattr(modeling_cot, "PrefixGuidance", RecordingGuidance)
    monkeypatch.setattr(RecordingGuidance, "calls", [])
    policy = rtc_policy(solver, 4, n_obs_steps, execution_horizon=horizon)
    start = n_obs_steps - 1
    prefix = torch.rand(1, 16 - start, 2) * 2 - 1  # a full window: weights, not its length, end the guidance
    policy.predict_action_chunk(state(0), inference_delay=delay, prev_chunk_left_over=prefix)
    assert len(RecordingGuidance.calls) == 4
    for t, x, own, guided in RecordingGuidance.calls:
        frozen = slice(start, start + delay)
        path = (prefix[:, :delay] - x[:, frozen]) / (1 - t)
        torch.testing.assert_close(guided[:, frozen], path, atol=1e-4, rtol=1e-5)
        torch.testing.assert_close(guided[:, :start], own[:, :start], atol=1e-6, rtol=0)
        torch.testing.assert_close(guided[:, start + horizon :], own[:, start + horizon :], atol=1e-6, rtol=0)
        # between the frozen actions and the horizon the weights fade out: guided, but not frozen
        assert (guided[:, start + delay : start + horizon] - own[:, start + delay : start + horizon]).abs().max() > 1e-3


def test_lerobots_default_weight_overshoots_at_one_step():
    """pi0's weight formula capped at 10 (LeRobot's default) multiplies the prefix error by 1 - 10 at
    one euler step; ours, min(cap, 1 / (1 - t)), reproduces the prefix with the same cap."""
    from lerobot.policies.rtc.modeling_rtc import RTCProcessor

    policy = rtc_policy("euler", 1, clip=False)  # unclipped: the overshoot is seen whole
    assert policy.config.rtc_config.max_guidance_weight == 10.0
    prefix = torch.rand(1, 10, 2) * 2 - 1
    noise = torch.randn(1, 16, 2, generator=torch.Generator().manual_seed(1))
    free = policy.predict_action_chunk(state(0), noise=noise)[:, :3]
    policy.reset()
    ours = policy.predict_action_chunk(state(0), noise=noise, inference_delay=3, prev_chunk_left_over=prefix)
    model = policy.inference_model
    cond = model.encode(policy._observation_window(state(0)))
    proc = RTCProcessor(policy.config.rtc_config)
    x = noise.clone()
    t = torch.zeros(1)
    v = -proc.denoise_step(torch.roll(x, -1, 1), prefix, 3, 1.0,
                           lambda xr: -torch.roll(model.velocity(t, torch.roll(xr, 1, 1), cond), -1, 1))  # fmt: skip
    lerobot_default = (x + torch.roll(v, 1, 1))[:, 1:4]
    err_free = free - prefix[:, :3]
    assert err_free.abs().max() > 0.1
    torch.testing.assert_close(lerobot_default - prefix[:, :3], -9 * err_free, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(ours[:, :3], prefix[:, :3], atol=PREFIX_TOL, rtol=0)


@pytest.mark.parametrize(
    "solver,nfe,cap", [("euler", 16, 10.0), ("midpoint", 12, 10.0), ("euler", 8, 5.0), ("euler", 10, 10.0)]
)
def test_the_weight_cap_warns_exactly_where_the_prefix_is_missed(solver, nfe, cap):
    """The last evaluation (t = 1 - 1/NFE) needs a weight of NFE: above the cap the frozen actions miss
    the prefix, and the config check says so; with the cap at NFE they are reproduced, silently."""
    binds = nfe > cap
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        policy = rtc_policy(solver, nfe, max_guidance_weight=cap)  # the config check
    assert any(issubclass(w.category, RTCWeightCapWarning) for w in seen) == binds
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        policy.config.rtc_config = RTCConfig(execution_horizon=10, max_guidance_weight=cap)  # as lerobot-rollout
        policy.init_rtc_processor()
    caps = [str(w.message) for w in seen if issubclass(w.category, RTCWeightCapWarning)]
    assert len(caps) == int(binds)
    if binds:
        assert f"needs a guidance weight of {nfe} at its last evaluation" in caps[0]
        assert f"max_guidance_weight >= {nfe}" in caps[0]
    prefix = torch.rand(1, 10, 2, generator=torch.Generator().manual_seed(4)) * 2 - 1
    noise = torch.randn(1, 16, 2, generator=torch.Generator().manual_seed(1))
    miss = {}
    for weight in (cap, float(nfe)):
        policy.config.rtc_config = CotRTCConfig(execution_horizon=10, max_guidance_weight=weight)
        policy.reset()
        guided = policy.predict_action_chunk(state(0), noise=noise, inference_delay=3, prev_chunk_left_over=prefix)
        miss[weight] = float((guided[:, :3] - prefix[:, :3]).abs().max())
    assert miss[float(nfe)] < PREFIX_TOL
    assert (miss[cap] > 1e-3) == binds


@pytest.mark.parametrize("solver,nfe", [("rk4", 4), ("dopri5", 2)])
def test_a_solver_changed_after_init_is_refused_when_guiding(solver, nfe):
    """An NFE sweep sets policy.config.solver after init_rtc_processor; a solver that evaluates at t = 1
    must not guide there (LeRobot's weight is 0 * inf -> 0 there: the guidance would vanish silently)."""
    policy = rtc_policy("euler", 2)
    policy.config.solver, policy.config.num_inference_steps = solver, nfe
    prefix = torch.rand(1, 10, 2) * 2 - 1
    with pytest.raises(ValueError, match="needs solver euler or midpoint"):
        policy.predict_action_chunk(state(0), inference_delay=2, prev_chunk_left_over=prefix)
    policy.predict_action_chunk(state(0))  # unguided, the solver is fine


def test_guided_sampling_builds_no_autograd_graph():
    """LeRobot's processor runs the network under enable_grad; with use_ema=False the network's weights
    require grad, so every guided evaluation would build a graph through them."""
    policy = rtc_policy("midpoint", 4)
    assert policy.inference_model is policy.model and next(policy.model.parameters()).requires_grad
    graphs = []
    policy.model.unet.register_forward_hook(lambda _m, _i, out: graphs.append(out.requires_grad))
    prefix = torch.rand(1, 10, 2) * 2 - 1
    out = policy.predict_action_chunk(state(0), inference_delay=3, prev_chunk_left_over=prefix)
    assert graphs == [False] * 4 and not out.requires_grad
    torch.testing.assert_close(out[:, :3], prefix[:, :3], atol=PREFIX_TOL, rtol=0)  # still guided


def test_the_debug_tracker_records_the_weight_applied():
    rtc = RTCConfig(execution_horizon=8, debug=True)
    prefix = torch.rand(1, 8, 2) * 2 - 1
    guidance = PrefixGuidance(rtc, lambda t, x: -x, prefix, inference_delay=2, start=1)
    x, _ = integrate(guidance, torch.randn(1, 16, 2), solver="euler", num_inference_steps=4)
    steps = guidance.unit.get_all_debug_steps()
    assert [s.time for s in steps] == [1.0, 0.75, 0.5, 0.25]  # LeRobot's time: 1 - ours
    assert [float(s.guidance_weight) for s in steps] == [1.0, 4 / 3, 2.0, 4.0]  # 1 / (1 - t), not 1
    torch.testing.assert_close(x[:, 1:3], prefix[:, :2], atol=PREFIX_TOL, rtol=0)


def test_guidance_weight_cap():
    assert guidance_weight(0.0, 10.0) == 1.0
    assert guidance_weight(0.5, 10.0) == 2.0
    assert guidance_weight(0.75, 10.0) == 4.0
    assert guidance_weight(0.99, 10.0) == 10.0
    assert guidance_weight(0.0, 0.5) == 0.5


def test_without_a_prefix_the_chunk_is_the_unguided_one():
    policy = rtc_policy("midpoint", 2)
    noise = torch.randn(1, 16, 2, generator=torch.Generator().manual_seed(2))
    a = policy.predict_action_chunk(state(0), noise=noise)
    policy.reset()
    b = policy.predict_action_chunk(state(0), noise=noise, inference_delay=2, prev_chunk_left_over=None)
    torch.testing.assert_close(a, b, atol=0, rtol=0)


def test_dopri5_and_a_long_horizon_are_refused():
    for solver, nfe in (("dopri5", 1), ("rk4", 4)):
        with pytest.raises(ValueError, match=f"solver={solver!r} is refused"):
            tiny_config(image_hw=None, solver=solver, num_inference_steps=nfe, rtc_config=RTCConfig())
    with pytest.raises(ValueError, match=r"execution_horizon=16 must be in \[1, 15\]"):
        tiny_config(image_hw=None, rtc_config=RTCConfig(execution_horizon=16))
    policy = rtc_policy()
    policy.config.rtc_config = dataclasses.replace(policy.config.rtc_config, execution_horizon=40)
    with pytest.raises(ValueError, match="execution_horizon=40"):
        policy.init_rtc_processor()  # what lerobot-rollout calls after setting rtc_config


def test_direct_calls_keep_the_observation_history():
    """The RTC engine and the async server call predict_action_chunk with single frames: the second
    call must see the first frame as its previous observation, as select_action would."""
    policy = rtc_policy()
    seen = []
    encode = policy.inference_model.encode
    policy.inference_model.encode = lambda batch: (seen.append(batch["observation.state"].clone()), encode(batch))[1]
    f0, f1, f2 = state(0), state(1), state(2)
    policy.predict_action_chunk(f0)
    policy.predict_action_chunk(f1)
    policy.predict_action_chunk(f1)  # the same tick twice: not appended again
    policy.predict_action_chunk(f2)
    torch.testing.assert_close(seen[0], torch.stack([f0["observation.state"]] * 2, 1))
    torch.testing.assert_close(seen[1], torch.stack([f0["observation.state"], f1["observation.state"]], 1))
    torch.testing.assert_close(seen[2], seen[1])
    torch.testing.assert_close(seen[3], torch.stack([f1["observation.state"], f2["observation.state"]], 1))
    policy.reset()
    policy.predict_action_chunk(f2)
    torch.testing.assert_close(seen[4], torch.stack([f2["observation.state"]] * 2, 1))


def test_select_action_is_unchanged_by_rtc_settings():
    """select_action executes n_action_steps per chunk, with or without rtc_config."""
    on, off = rtc_policy(), rtc_policy()
    off.config.rtc_config = None
    off.init_rtc_processor()
    noise = torch.randn(1, 16, 2, generator=torch.Generator().manual_seed(3))
    for i in range(9):
        torch.testing.assert_close(on.select_action(state(i), noise=noise), off.select_action(state(i), noise=noise))
    assert len(on._queues["action"]) == 7  # a new chunk of 8 was started at the 9th call
