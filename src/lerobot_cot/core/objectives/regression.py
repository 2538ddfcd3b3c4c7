"""The one-step regression onto a teacher's endpoint (Luhman & Luhman 2021), for the step-size networks.

A teacher's pairs ``(x0, T(x0 | o))`` are deterministic, so the average velocity over the whole interval
``[0, 1]`` from ``x0`` is known exactly: ``T(x0) - x0``. One step ``x0 + f(x0, 0, 1)`` lands on the
teacher's endpoint when ``f`` regresses onto it, with no JVP (MeanFlow) and no bootstrap (shortcut): the
targets come from the teacher, not from the network. Only the one step's inputs ``(t, s) = (0, 1)`` are
trained, so the student samples at euler 1. The plain flow network has no step input; its regression is
``flow_loss`` with ``time_sampling="zero"`` (reflow's loss at t = 0), the same loss.
"""

from __future__ import annotations

from torch import Tensor

from lerobot_cot.core.flow import target_velocity

from .common import ObjectiveOutput, VelocityNet, full_like_batch, masked_sq_error


def one_step_regression_loss(f: VelocityNet, x0: Tensor, x1: Tensor, mask: Tensor | None = None) -> ObjectiveOutput:
    """Per-sample ``||f(x0, 0, 1) - (x1 - x0)||^2`` (masked as every objective's error)."""
    pred = f(x0, full_like_batch(x0, 0.0), full_like_batch(x0, 1.0))
    err = masked_sq_error(pred, target_velocity(x0, x1), mask)
    return ObjectiveOutput(err, {"mse": float(err.detach().mean())})
