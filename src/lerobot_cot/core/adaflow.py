"""AdaFlow (Hu et al., 2024): per-sample step sizes from a learned variance of the flow's target velocity.

A variance head predicts ``log sigma`` of ``x1 - x0`` given ``(x_t, t, o)``; it is fit to a frozen flow
with a Gaussian negative log-likelihood (:func:`variance_nll`). Sampling takes Euler steps of size
``h = min(max(eta / sigma, 1 / N), 1 - t)`` per sample (:func:`adaptive_euler`): where the variance is low
the flow is nearly straight and one long step is accurate; where it is high, steps are no shorter than
``1 / N``, so no sample spends more than ``N`` network evaluations.

Pure functions on tensors; nothing here imports LeRobot.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

StepFn = Callable[[Tensor, Tensor, Tensor], tuple[Tensor, Tensor]]
"""``f(t, x, index) -> (v, log_sigma)``: ``t`` (b,), ``x`` (b, ...) are the still-integrating samples, whose
positions in the batch are ``index`` (b,) (to pick their conditioning); ``v`` is shaped like ``x`` and
``log_sigma`` is (b,). One call is one network evaluation."""

# a sample whose time is this close to 1 is done (float32 sums of step sizes need not hit 1 exactly)
_DONE_TOL = 1e-6


def variance_nll(v: Tensor, x0: Tensor, x1: Tensor, log_sigma: Tensor, reduction: str = "mean") -> Tensor:
    """``err / (2 sigma^2) + log sigma`` per sample, with ``err = sum (x1 - x0 - v)^2`` over the whole chunk.

    ``v`` is the frozen flow's velocity and is detached here, so only ``log_sigma`` (B,) learns; at the
    optimum ``sigma^2`` is the expected ``err`` given the head's input. ``reduction``: ``"none"`` gives (B,),
    ``"mean"`` their mean.
    """
    return nll_of_error(flow_error(v, x0, x1), log_sigma, reduction)


def flow_error(v: Tensor, x0: Tensor, x1: Tensor) -> Tensor:
    """``sum (x1 - x0 - v)^2`` over each sample's chunk, (B,), with ``v`` detached."""
    return (x1 - x0 - v.detach()).pow(2).flatten(1).sum(1)


def nll_of_error(err: Tensor, log_sigma: Tensor, reduction: str = "mean") -> Tensor:
    """:func:`variance_nll` from an already computed :func:`flow_error`."""
    if reduction not in ("none", "mean"):
        raise ValueError(f"reduction must be 'none' or 'mean', got {reduction!r}.")
    # exp(-2 log sigma) rather than 1 / sigma^2: one op, no division of tiny numbers
    per_sample = 0.5 * err * torch.exp(-2.0 * log_sigma) + log_sigma
    return per_sample if reduction == "none" else per_sample.mean()


def adaflow_step_size(log_sigma: Tensor, t: Tensor, eta: float, max_steps: int) -> Tensor:
    """``min(max(eta / sigma, 1 / max_steps), 1 - t)`` elementwise (all (b,))."""
    h = (eta * torch.exp(-log_sigma)).clamp_min(1.0 / max_steps)
    return torch.minimum(h, 1.0 - t)


def adaptive_euler(step_fn: StepFn, x0: Tensor, eta: float, max_steps: int) -> tuple[Tensor, Tensor]:
    """Integrate from t = 0 to 1 with AdaFlow's per-sample Euler steps.

    Each call of ``step_fn`` evaluates only the samples that have not reached t = 1, so a sample's
    network evaluations are its own step count. Every step is at least ``1 / max_steps`` long, and the
    ``max_steps``-th step ends at t = 1, so no sample takes more than ``max_steps`` steps.

    Returns ``(x1, nfe)``: the integrated batch and the evaluations each sample used, (B,) int64. The
    number of batch-level calls of ``step_fn`` is ``nfe.max()``.
    """
    if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
        raise ValueError(f"max_steps must be an integer >= 1, got {max_steps!r}.")
    if not eta > 0:
        raise ValueError(f"eta must be > 0, got {eta!r}.")
    b = x0.shape[0]
    x = x0.clone()
    t = torch.zeros(b, dtype=x0.dtype, device=x0.device)
    nfe = torch.zeros(b, dtype=torch.long, device=x0.device)
    index = torch.arange(b, device=x0.device)
    for k in range(max_steps):
        if k > 0:
            index = index[t[index] < 1.0 - _DONE_TOL]
            if index.numel() == 0:  # one device sync per step; at most max_steps of them
                break
        ti, xi = t[index], x[index]
        v, log_sigma = step_fn(ti, xi, index)
        h = adaflow_step_size(log_sigma.reshape(-1).to(ti.dtype), ti, eta, max_steps)
        if k == max_steps - 1:
            h = 1.0 - ti  # the last allowed step lands on t = 1 whatever the rounding of earlier ones
        x[index] = xi + h.reshape(-1, *([1] * (x.ndim - 1))) * v
        t[index] = ti + h
        nfe[index] += 1
    return x, nfe
