"""What every training objective shares: the network callable, the output, the masked squared error."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from torch import Tensor

VelocityNet = Callable[[Tensor, Tensor, Tensor | None], Tensor]
"""``f(x, t, s)``: the network at states ``x`` (B, ...) and times ``t`` (B,), with the second time input
``s`` (B,): the length of the step whose average velocity the output is (shortcut's ``d``, MeanFlow's
``h = t_end - t``), or None for the plain flow network, which has no such input. Returns a tensor shaped
like ``x``. ``s = 0`` (MeanFlow) and ``s = 1 / M`` (shortcut) are the instantaneous velocity."""


@dataclass
class ObjectiveOutput:
    """Per-sample losses (B,) (LeRobot's sample weighting takes them) and statistics for the log line."""

    losses: Tensor
    info: dict[str, float] = field(default_factory=dict)


def bcast(t: Tensor, like: Tensor) -> Tensor:
    """``t`` (B,) shaped to broadcast over ``like`` (B, ...)."""
    return t.reshape(-1, *([1] * (like.ndim - 1)))


def masked_sq_error(pred: Tensor, target: Tensor, mask: Tensor | None = None) -> Tensor:
    """Mean of ``(pred - target)^2`` over each sample's trailing dimensions, (B,).

    ``mask`` (B, horizon) with True = keep leaves padded steps out (the mean is over the kept ones).
    """
    err = (pred - target) ** 2
    if mask is None:
        return err.flatten(1).mean(1)
    m = mask.unsqueeze(-1).to(err.dtype).expand_as(err)
    return (err * m).flatten(1).sum(1) / m.flatten(1).sum(1).clamp_min(1.0)


def kept_numbers(pred: Tensor, mask: Tensor | None = None) -> Tensor:
    """How many numbers of each sample :func:`masked_sq_error` averages over, (B,) in ``pred``'s dtype."""
    if mask is None:
        return torch.full((pred.shape[0],), float(pred[0].numel()), dtype=pred.dtype, device=pred.device)
    m = mask.unsqueeze(-1).to(pred.dtype).expand_as(pred)  # the same broadcast as masked_sq_error's
    return m.flatten(1).sum(1).clamp_min(1.0)


def full_like_batch(x: Tensor, value: float) -> Tensor:
    """A (B,) tensor of ``value`` in ``x``'s dtype and device."""
    return torch.full((x.shape[0],), value, dtype=x.dtype, device=x.device)
