"""Training objectives of the velocity network, one file each, and the one dispatch the policy calls.

- ``flow`` (flow.py): plain flow matching, ``||v(x_t, t) - (x1 - x0)||^2``;
- ``shortcut`` (shortcut.py): shortcut models, flow rows plus self-consistency rows over step sizes;
- ``meanflow`` (meanflow.py): MeanFlow, the average velocity over an interval by its JVP identity;
- the one-step regression onto a teacher's endpoint (regression.py): ``time_sampling="zero"``, a time
  draw of every objective (the flow network's t = 0, the step-size networks' ``(t, s) = (0, 1)``).

Each takes the network as a callable ``f(x, t, s)`` and the coupled pairs ``(x0, x1)``, so every
coupling trains every objective. :func:`sampling_step` says which second time input ``s`` a sampler
gives the network. Pure functions on tensors; nothing here imports LeRobot.
"""

from __future__ import annotations

from typing import Any

from torch import Tensor

from .common import ObjectiveOutput, VelocityNet
from .flow import TIME_SAMPLINGS, flow_loss
from .meanflow import meanflow_loss
from .regression import one_step_regression_loss
from .shortcut import check_finest_steps, shortcut_loss

OBJECTIVES = ("flow", "shortcut", "meanflow")

__all__ = [
    "OBJECTIVES",
    "TIME_SAMPLINGS",
    "ObjectiveOutput",
    "VelocityNet",
    "check_objective_sampling",
    "objective_loss",
    "sampling_step",
]


def objective_loss(
    objective: str,
    f: VelocityNet,
    x0: Tensor,
    x1: Tensor,
    mask: Tensor | None = None,
    **options: Any,
) -> ObjectiveOutput:
    """Per-sample losses of ``objective`` on the pairs ``(x0, x1)``; ``options`` are the objective's own
    keyword arguments (``flow_loss``, ``shortcut_loss``, ``meanflow_loss``). ``time_sampling="zero"``
    with ``shortcut`` or ``meanflow`` is the one-step regression (regression.py), which takes no other
    option."""
    if objective == "flow":
        return flow_loss(f, x0, x1, mask, **options)
    if objective in ("shortcut", "meanflow") and options.pop("time_sampling", "uniform") == "zero":
        return one_step_regression_loss(f, x0, x1, mask)  # "uniform": the objective's own time draw
    if objective == "shortcut":
        return shortcut_loss(f, x0, x1, mask, **options)
    if objective == "meanflow":
        return meanflow_loss(f, x0, x1, mask, **options)
    raise ValueError(f"objective must be one of {OBJECTIVES}, got {objective!r}.")


def check_objective_sampling(objective: str, solver: str, num_inference_steps: int, finest_steps: int) -> None:
    """Raise a one-line ValueError when ``objective`` cannot sample with ``(solver, num_inference_steps)``.

    A shortcut model learnt the step sizes ``2^-k`` down to ``1 / M`` only, so its own N-step rule
    (``euler`` N) needs N a power of two <= M.
    """
    if objective not in OBJECTIVES:
        raise ValueError(f"objective must be one of {OBJECTIVES}, got {objective!r}.")
    if objective != "shortcut":
        return
    check_finest_steps(finest_steps)
    n = num_inference_steps
    if solver == "euler" and (n > finest_steps or n & (n - 1)):
        raise ValueError(
            f"objective='shortcut' samples euler N with steps of 1/N, so N must be a power of two <= "
            f"shortcut_finest_steps={finest_steps}; got num_inference_steps={n}."
        )


def sampling_step(objective: str, solver: str, num_inference_steps: int, finest_steps: int) -> float | None:
    """The second time input ``s`` a sampler gives the network, or None for ``flow`` (no such input).

    ``euler`` N is the objective's own N-step rule: each step asks for the average velocity of a step of
    ``1 / N``. Every other solver (midpoint, rk4, dopri5, adaflow) integrates the instantaneous velocity:
    the finest learnt step ``1 / M`` for shortcut, ``h = 0`` for MeanFlow.
    """
    if objective == "flow":
        return None
    if solver == "euler":
        return 1.0 / num_inference_steps
    return 1.0 / finest_steps if objective == "shortcut" else 0.0
