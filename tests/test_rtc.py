"""Real-Time Chunking: the frozen prefix is reproduced at 1-4 steps, aligned with the executed window;
the guidance weight cap; the observation history of direct predict_action_chunk calls."""

import dataclasses
import inspect

import pytest
import torch
from lerobot.policies.rtc.configuration_rtc import RTCConfig
from lerobot.rollout.inference.rtc import supports_rtc_inference

from helpers import tiny_config
from lerobot_cot.policy.modeling_cot import CotPolicy
from lerobot_cot.policy.rtc import guidance_weight

# euler and midpoint integrate the guided field exactly; float32 rounding is what is left
PREFIX_TOL = 1e-5


def rtc_policy(solver: str = "euler", nfe: int = 1, **rtc) -> CotPolicy:
    rtc = {"execution_horizon": 10, **rtc}
    cfg = tiny_config(image_hw=None, coupling="independent", solver=solver, num_inference_steps=nfe,
                      use_ema=False, rtc_config=RTCConfig(**rtc))  # fmt: skip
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
    assert ours == theirs
    with pytest.raises(ValueError, match="max_guidance_weight"):
        CotRTCConfig(max_guidance_weight=0)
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


@pytest.mark.parametrize("solver,nfe", [("euler", 1), ("midpoint", 2), ("euler", 4), ("midpoint", 4)])
@pytest.mark.parametrize("delay", [1, 3, 6])
def test_the_frozen_prefix_is_reproduced(solver, nfe, delay):
    policy = rtc_policy(solver, nfe)
    prefix = torch.rand(1, 10, 2) * 2 - 1
    noise = torch.randn(1, 16, 2, generator=torch.Generator().manual_seed(1))
    free = policy.predict_action_chunk(state(0), noise=noise)
    policy.reset()
    guided = policy.predict_action_chunk(state(0), noise=noise, inference_delay=delay, prev_chunk_left_over=prefix)
    assert guided.shape == (1, 15, 2)  # horizon - n_obs_steps + 1 actions with RTC on
    torch.testing.assert_close(guided[:, :delay], prefix[:, :delay], atol=PREFIX_TOL, rtol=0)
    # the untrained network's own chunk is far from the random prefix, so the guidance did the work
    assert (free[:, :delay] - prefix[:, :delay]).abs().max() > 0.1
    # past the execution horizon the prefix weights are 0 and the chunk is the network's own
    assert (guided[:, 10:] - prefix.new_zeros(1, 5, 2)).abs().max() > 0  # not pulled to the zero padding


def test_lerobots_default_weight_overshoots_at_one_step():
    """pi0's weight formula capped at 10 (LeRobot's default) multiplies the prefix error by 1 - 10 at
    one euler step; the cap 1 / (1 - t) removes it. This is why the cap is applied."""
    from lerobot.policies.rtc.modeling_rtc import RTCProcessor

    policy = rtc_policy("euler", 1)
    prefix = torch.rand(1, 10, 2) * 2 - 1
    noise = torch.randn(1, 16, 2, generator=torch.Generator().manual_seed(1))
    free = policy.predict_action_chunk(state(0), noise=noise)[:, :3]
    model = policy.inference_model
    cond = model.encode(policy._observation_window(state(0)))
    proc = RTCProcessor(policy.config.rtc_config)
    x = noise.clone()
    t = torch.zeros(1)
    v = -proc.denoise_step(torch.roll(x, -1, 1), prefix, 3, 1.0,
                           lambda xr: -torch.roll(model.velocity(t, torch.roll(xr, 1, 1), cond), -1, 1))  # fmt: skip
    lerobot_default = (x + torch.roll(v, 1, 1))[:, 1:4].clamp(-1, 1)
    err_free = (free - prefix[:, :3]).abs().max()
    err_default = (lerobot_default - prefix[:, :3]).abs().max()
    assert err_default > 3 * err_free or err_default > 0.5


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
