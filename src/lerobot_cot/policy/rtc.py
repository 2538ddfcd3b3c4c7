"""Real-Time Chunking (RTC) for the COT policy, on LeRobot's ``RTCProcessor``.

RTC (Black et al., 2025) samples the next chunk while the robot still executes the current one and
steers the sampler so that the new chunk's first actions continue the ones the robot will execute
during inference (the "frozen prefix"). LeRobot's :class:`~lerobot.policies.rtc.modeling_rtc.RTCProcessor`
implements it for pi0's conventions; three things differ here, and this module adapts them (the
fourth point is the limit the weight cap then sets):

* **Time.** LeRobot's processor follows pi0: flow time runs from 1 (noise) to 0 (actions) and the clean
  estimate is ``x - time * v``. Ours runs from 0 to 1 with ``v = x1 - x0``, so the processor gets
  ``time = 1 - t`` and ``-v``, and its result is negated back (as LeRobot's EVO1 does).
* **Where the prefix sits.** The U-Net's chunk covers ``horizon`` steps starting ``n_obs_steps - 1``
  steps in the past; the executed actions start at index ``start = n_obs_steps - 1``. The chunk is
  rolled by ``-start`` before the processor sees it, so the prefix lines up with the executed window
  (the ``start`` past steps land at the end, where the prefix weights are zero).
* **The guidance weight.** The processor's correction is ``(prefix - x1_hat) * w_prefix``
  with the clean estimate ``x1_hat = x + (1 - t) v`` (no Jacobian: ``v`` is treated as constant). With
  guidance weight ``g`` the guided velocity is ``v + g (prefix - x1_hat)`` on frozen positions, and with
  ``g = 1 / (1 - t)`` it is exactly ``(prefix - x) / (1 - t)``: the straight path from ``x`` to the
  prefix, which euler and midpoint integrate exactly (the solution is linear in t). A larger ``g``
  overshoots: one euler step from ``t`` of size ``h`` multiplies the prefix error by ``1 - h g``, which
  is ``-9`` for LeRobot's default cap of 10 at one step. So the weight used is
  ``min(max_guidance_weight, 1 / (1 - t_stage))`` at each network evaluation, in place of pi0's
  formula (which is >= 2 everywhere and needs the cap of 10 only near t = 0). The processor computes the
  correction (its prefix-weight schedule and padding) at unit weight; the weight is applied here, and
  written into the processor's debug record (``rtc_config.debug``) in place of the unit weight.
* **The cap.** The prefix is reproduced exactly only while ``1 / (1 - t)`` stays under
  ``max_guidance_weight`` at every evaluation. The last one is at ``t = 1 - 1 / NFE`` for euler and
  midpoint alike, so it needs a weight of ``num_inference_steps``: above the cap the last steps
  under-correct. ``python benchmarks/rtc_guidance.py --random --samplers euler:10,euler:16,midpoint:12``
  (20 draws, error on 3 frozen actions, mean / max): euler 10 5e-8 / 1e-7, euler 16 0.046 / 0.072,
  midpoint 12 0.053 / 0.087 at LeRobot's cap of 10; euler 8 0.092 / 0.141 with
  ``--max-guidance-weight 5``. :func:`check_rtc_config` warns (:class:`RTCWeightCapWarning`) then.

``dopri5`` is refused (its step sizes are not known in advance and its error control fights the
guidance), and so is ``rk4`` (its last evaluation is at t = 1, where ``1 / (1 - t)`` has no value and
LeRobot's own weight is ``0 * inf -> 0``: the guidance would vanish silently); a guided evaluation at
t = 1 raises. The network runs under the caller's grad mode (``predict_action_chunk``: none), not under
the ``enable_grad`` that LeRobot's processor opens for its correction, so no autograd graph is built
through the network's weights.
"""

from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass
from typing import Any

import torch
from lerobot.configs import RTCAttentionSchedule
from torch import Tensor

RTC_MODES = ("guided", "trained")  # the values LeRobot's RTCConfig accepts
SUPPORTED_RTC_MODES = ("guided",)  # "trained" needs a policy trained with prefix conditioning


class RTCWeightCapWarning(UserWarning):
    """The sampler's last evaluations need a guidance weight above ``max_guidance_weight``."""


@dataclass
class CotRTCConfig:
    """The fields of LeRobot's ``RTCConfig`` (``lerobot.policies.rtc.configuration_rtc``), for
    ``CotConfig.rtc_config``.

    Declared here because importing LeRobot's class loads the whole ``lerobot.policies`` package (every
    policy, diffusers, SciPy: 2-3 s) on each plugin import, for every LeRobot command. The policy reads
    only these fields, so LeRobot's own ``RTCConfig`` (which ``lerobot-rollout`` assigns) works the same;
    tests/test_rtc.py checks that the fields and defaults match LeRobot's.
    """

    enabled: bool = True
    # LeRobot main: "guided" (inference-time guidance) or "trained" (a checkpoint trained to take the
    # prefix as input); accepted here as LeRobot accepts it, refused by check_rtc_config for this policy
    mode: str = "guided"
    prefix_attention_schedule: RTCAttentionSchedule = RTCAttentionSchedule.LINEAR
    max_guidance_weight: float = 10.0
    execution_horizon: int = 10
    debug: bool = False
    debug_maxlen: int = 100

    def __post_init__(self) -> None:
        if self.mode not in RTC_MODES:
            raise ValueError(f"rtc mode must be one of {RTC_MODES}, got {self.mode!r}")
        if not self.max_guidance_weight > 0:
            raise ValueError(f"rtc max_guidance_weight must be > 0, got {self.max_guidance_weight}")
        if self.debug_maxlen <= 0:
            raise ValueError(f"rtc debug_maxlen must be > 0, got {self.debug_maxlen}")


RTC_SOLVERS = ("euler", "midpoint")  # every evaluation at t < 1, so the guided field is defined


def executed_window(config: Any) -> tuple[int, int]:
    """(first index, most actions) of the chunk that a rollout can execute from the current step."""
    start = config.n_obs_steps - 1
    return start, config.horizon - start


def check_rtc_config(config: Any) -> None:
    """Raise a ValueError naming the setting when ``config.rtc_config`` cannot be used with this policy."""
    rtc = config.rtc_config
    if rtc is None or not rtc.enabled:
        return
    mode = getattr(rtc, "mode", "guided")  # LeRobot 0.6.1's RTCConfig has no mode: guided
    if mode not in SUPPORTED_RTC_MODES:
        raise ValueError(
            f"Real-Time Chunking mode={mode!r} is not supported by the COT policy: it supports "
            f"mode='guided' only (inference-time prefix guidance); 'trained' needs a checkpoint trained "
            f"with prefix conditioning, which this policy cannot train yet."
        )
    if getattr(config, "objective", "flow") != "flow":
        raise ValueError(
            f"Real-Time Chunking supports objective='flow' only (its guidance reads the network as the "
            f"instantaneous velocity); this checkpoint has objective={config.objective!r}: run it in sync mode."
        )
    if config.solver not in RTC_SOLVERS:
        why = {
            "dopri5": "it is adaptive: its steps are not known in advance and its error control fights the "
            "guidance",
            "rk4": "its last evaluation is at t = 1, where the straight path to the prefix is undefined, so "
            "the prefix is not reproduced",
            "adaflow": "its steps differ per sample, so the prefix weights cannot be matched to one time",
        }.get(config.solver, "")
        raise ValueError(
            f"Real-Time Chunking needs solver euler or midpoint; solver={config.solver!r} is refused: {why}. "
            "Pass --policy.solver=euler (or midpoint) with --policy.num_inference_steps."
        )
    _, most = executed_window(config)
    if not 1 <= rtc.execution_horizon <= most:
        raise ValueError(
            f"rtc execution_horizon={rtc.execution_horizon} must be in [1, {most}]: the chunk holds "
            f"horizon - n_obs_steps + 1 = {most} actions from the current step on."
        )
    needed = needed_guidance_weight(config.solver, config.num_inference_steps)
    if needed > rtc.max_guidance_weight * (1 + 1e-9):
        # a warning, not an error: the chunk is still guided, only less exactly (see the module docstring)
        warnings.warn(
            f"Real-Time Chunking: solver={config.solver!r} with num_inference_steps="
            f"{config.num_inference_steps} needs a guidance weight of {needed:g} at its last evaluation, "
            f"above rtc max_guidance_weight={rtc.max_guidance_weight:g}, so the frozen prefix is not "
            f"reproduced exactly; set max_guidance_weight >= {needed:g} (lerobot-rollout: "
            "--inference.rtc.max_guidance_weight) or use fewer steps.",
            RTCWeightCapWarning,
            stacklevel=2,
        )


def needed_guidance_weight(solver: str, num_inference_steps: int) -> float:
    """The largest ``1 / (1 - t)`` over the evaluation times of ``solver`` (euler or midpoint): their
    last evaluation is at ``t = 1 - 1 / num_inference_steps`` (euler: the last step's start; midpoint:
    the midpoint of its last step of ``2 / NFE``), so it is ``num_inference_steps``."""
    if solver not in RTC_SOLVERS:
        raise ValueError(f"no fixed evaluation times for solver={solver!r}; RTC needs one of {RTC_SOLVERS}")
    return float(num_inference_steps)


def guidance_weight(t: float, max_guidance_weight: float) -> float:
    """The guidance weight at flow time ``t`` (ours, 0 = noise): ``min(max, 1 / (1 - t))``."""
    return min(max_guidance_weight, 1.0 / max(1.0 - t, 1e-6))


class PrefixGuidance:
    """The velocity function of a guided sample: wraps ``v(t, x)`` for one chunk.

    ``prefix`` is (B, L, A) or (L, A) in normalised action space, aligned with the executed window
    (index 0 = the action at the current step); ``inference_delay`` of its actions are frozen (weight 1),
    the rest fade out linearly up to ``execution_horizon`` (LeRobot's schedule).
    """

    def __init__(
        self,
        rtc_config: Any,
        velocity: Any,
        prefix: Tensor,
        inference_delay: int,
        start: int,
        execution_horizon: int | None = None,
        processor: Any | None = None,
    ) -> None:
        from lerobot.policies.rtc.modeling_rtc import RTCProcessor  # here: the config import stays light

        self.max_guidance_weight = rtc_config.max_guidance_weight
        # the correction at unit weight; pi0's weight formula is >= 2 everywhere, so a cap of 1 gives 1
        self.unit = processor or RTCProcessor(dataclasses.replace(rtc_config, max_guidance_weight=1.0))
        self.velocity = velocity
        self.prefix = prefix
        self.delay = int(inference_delay)
        self.start = start
        self.execution_horizon = execution_horizon or rtc_config.execution_horizon

    def __call__(self, t: Tensor, x: Tensor) -> Tensor:
        tau = float(t.reshape(-1)[0])  # fixed-step solvers evaluate the whole batch at one time
        if tau >= 1.0:
            # 1 / (1 - t) has no value and LeRobot's weight is 0 * inf -> 0: never guide silently without it
            raise ValueError(
                f"Real-Time Chunking: the guided velocity was asked for at t = {tau:g}, where the path to "
                f"the prefix is undefined; guided sampling needs solver euler or midpoint ({RTC_SOLVERS})."
            )
        weight = guidance_weight(tau, self.max_guidance_weight)
        v_holder: list[Tensor] = []
        grad_mode = torch.is_grad_enabled()  # the caller's; LeRobot's processor turns grad on around us

        def pi_velocity(x_rolled: Tensor) -> Tensor:
            with torch.set_grad_enabled(grad_mode):  # no graph through the network's weights
                v = self.velocity(t, torch.roll(x_rolled, self.start, dims=1))
            v_holder.append(v)
            return -torch.roll(v, -self.start, dims=1)

        time = 1.0 - tau
        unit = self.unit.denoise_step(
            x_t=torch.roll(x, -self.start, dims=1),
            prev_chunk_left_over=self.prefix,
            inference_delay=self.delay,
            time=time,
            original_denoise_step_partial=pi_velocity,
            execution_horizon=self.execution_horizon,
        )
        if self.unit.is_debug_enabled():
            # the processor recorded its unit weight under this time; record the weight applied instead
            self.unit.track(time=time, guidance_weight=weight)
        v = v_holder[0]
        # unit = -v_rolled - correction, so the correction in our frame is -(unit + v_rolled)
        correction = -(unit + torch.roll(v, -self.start, dims=1))
        return v + weight * torch.roll(correction, self.start, dims=1)
