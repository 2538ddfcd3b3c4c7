"""AdaFlow's variance head on a trained COT/CFM policy (Hu et al., 2024), as a baseline sampler.

The head is a 2-layer MLP on the U-Net's mid-block output (the last of ``unet.mid_modules``, already
FiLM-conditioned on ``t`` and the observation), averaged over the horizon; it predicts ``log sigma`` of
the target velocity ``x1 - x0`` at ``(x_t, t, o)``. The features are captured with a forward hook during
the same U-Net call that gives ``v``, so the U-Net, its state_dict keys and existing checkpoints are
unchanged, and a sampling step costs one U-Net call plus the head.

The head lives on the policy (``CotPolicy.variance_head``, state_dict keys ``variance_head.*``), once; it
reads the features of the inference model (the EMA copy when there is one), the flow that actually
samples. With ``adaflow=true`` every flow parameter is frozen and ``forward`` returns the head's NLL.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import torch
from lerobot.utils.constants import ACTION
from torch import Tensor, nn

from lerobot_cot.core.adaflow import adaptive_euler, flow_error, nll_of_error
from lerobot_cot.core.flow import interpolate, sample_time

if TYPE_CHECKING:
    from .modeling_cot import CotModel, CotPolicy

HEAD_PREFIX = "variance_head."

TRAIN_HINT = (
    "train one on this checkpoint with `lerobot-train --policy.path=<checkpoint> --policy.adaflow=true "
    "--policy.solver=adaflow ...` (docs/guide.md, AdaFlow baseline)"
)


class VarianceHead(nn.Module):
    """``log sigma`` (B,) from mid-block features (B, C): Linear -> Mish -> Linear."""

    def __init__(self, in_dim: int, hidden_dim: int):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(in_dim, hidden_dim), nn.Mish(), nn.Linear(hidden_dim, 1))
        # log sigma = 0 at init: a fresh head asks for the most steps rather than the fewest
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)
        # optimizer steps taken on this head; 0 = never trained, which sampling refuses
        self.register_buffer("num_updates", torch.zeros((), dtype=torch.long))

    def forward(self, features: Tensor) -> Tensor:
        return self.net(features).squeeze(-1)


def velocity_and_features(
    model: CotModel, t: Tensor, x: Tensor, global_cond: Tensor
) -> tuple[Tensor, Tensor]:
    """One U-Net call: ``v(t, x | o)`` and the mid-block output averaged over the horizon (B, C).

    Always the eager U-Net (``compile_unet`` is not used here): the hook must see the mid block run.
    """
    captured: list[Tensor] = []
    handle = model.unet.mid_modules[-1].register_forward_hook(lambda _m, _i, out: captured.append(out))
    try:
        v = model.unet(x, t * model.config.time_scale, global_cond=global_cond)
    finally:
        handle.remove()
    return v, captured[-1].mean(dim=-1)


def require_trained_head(head: VarianceHead | None) -> VarianceHead:
    """``head``, or a RuntimeError saying why solver='adaflow' cannot sample with it."""
    if head is None:
        raise RuntimeError(
            "solver='adaflow' needs a variance head and this policy has none (its checkpoint was trained "
            f"with adaflow=false); {TRAIN_HINT}, or pick another solver."
        )
    if int(head.num_updates) == 0:
        raise RuntimeError(
            "solver='adaflow': the variance head was never trained (it is freshly initialised: the "
            f"checkpoint holds none); {TRAIN_HINT}."
        )
    return head


def adaflow_sample(
    model: CotModel, head: VarianceHead | None, global_cond: Tensor, noise: Tensor
) -> tuple[Tensor, Tensor]:
    """AdaFlow's adaptive Euler sampling from ``noise``: the chunk and each sample's NFE (B,)."""
    head = require_trained_head(head)
    cfg = model.config

    def step(t: Tensor, x: Tensor, index: Tensor) -> tuple[Tensor, Tensor]:
        v, feats = velocity_and_features(model, t, x, global_cond[index])
        return v, head(feats)

    return adaptive_euler(step, noise, eta=cfg.adaflow_eta, max_steps=cfg.num_inference_steps)


def adaflow_forward(
    policy: CotPolicy, batch: dict[str, Tensor], reduction: str = "mean"
) -> tuple[Tensor, dict]:
    """The head's Gaussian NLL on a normalised batch (observations with history), the flow frozen.

    Pairs are independent (``x0 ~ N(0, I)``, ``t ~ U[0, 1)``, whatever coupling trained the flow), as
    AdaFlow's recipe; ``v`` and the features come from the inference model without gradients.
    """
    head = policy.variance_head
    model = policy.inference_model
    x1 = batch[ACTION]
    with torch.no_grad():
        global_cond = model.encode(batch)
        x0 = torch.randn_like(x1)
        t = sample_time(x1.shape[0], x1.device)
        v, feats = velocity_and_features(model, t, interpolate(x0, x1, t), global_cond)
        err = flow_error(v, x0, x1)  # once: the loss and the log line share it
    log_sigma = head(feats)
    loss = nll_of_error(err, log_sigma, reduction=reduction)
    if not bool(torch.isfinite(loss).all()):
        raise FloatingPointError(
            f"the variance head's loss became non-finite at head update {int(head.num_updates)}; lower "
            "optimizer_lr. No checkpoint is written from a non-finite loss."
        )
    info: dict[str, Any] = {"sigma": float(log_sigma.detach().exp().mean()), "flow_err": float(err.mean())}
    return loss, info


def load_missing_head(policy: nn.Module, missing: list[str]) -> list[str]:
    """The missing checkpoint keys that are an error. A checkpoint without any head (a plain CFM/COT one)
    loaded with ``adaflow=true`` keeps the fresh head; a partial head is still an error."""
    head = getattr(policy, "variance_head", None)
    if head is None or not policy.config.adaflow:
        return missing
    head_keys = {HEAD_PREFIX + k for k in head.state_dict()}
    if head_keys <= set(missing):
        return [k for k in missing if k not in head_keys]
    return missing
