"""ODE solvers that carry noise (t = 0) to actions (t = 1) along a learned velocity field.

Pure functions on tensors; nothing here imports LeRobot.

``num_inference_steps`` is the number of evaluations of the velocity field (NFE), not the number of
grid points: ``euler`` takes NFE steps of one evaluation, ``midpoint`` NFE/2 steps of two, ``rk4``
NFE/4 steps of four. ``dopri5`` is adaptive (Dormand–Prince 5(4) with FSAL) and reports the NFE it used:
one evaluation to start, then six per attempted step; it never spends more than ``max_nfe``. Its step
size is shared across the batch (the error norm is taken over every sample at once), so one hard sample
makes the whole batch take small steps, and the NFE it reports is the batch's.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

VelocityFn = Callable[[Tensor, Tensor], Tensor]
"""``v(t, x)``: ``t`` is (B,) in [0, 1], ``x`` is (B, ...); returns a tensor shaped like ``x``."""

FIXED_STEP_SOLVERS = {"euler": 1, "midpoint": 2, "rk4": 4}  # evaluations per step
# "adaflow" (core/adaflow.py) needs the policy's variance head, so ``integrate`` does not run it
SOLVERS = (*FIXED_STEP_SOLVERS, "dopri5", "adaflow")


def check_solver(solver: str, num_inference_steps: int) -> None:
    """Raise a ValueError naming the field when the (solver, NFE) pair is not valid."""
    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}.")
    if solver == "dopri5":
        return
    if isinstance(num_inference_steps, bool) or not isinstance(num_inference_steps, int):
        raise ValueError(f"num_inference_steps must be an integer, got {num_inference_steps!r}.")
    if num_inference_steps < 1:
        raise ValueError(f"num_inference_steps must be >= 1, got {num_inference_steps}.")
    per_step = FIXED_STEP_SOLVERS.get(solver, 1)  # adaflow: the most Euler steps, one evaluation each
    if num_inference_steps % per_step:
        raise ValueError(
            f"num_inference_steps={num_inference_steps} is not a multiple of {per_step}, the network "
            f"evaluations per step of solver={solver!r} (it counts evaluations, not steps)."
        )


def _t(x: Tensor, value: float) -> Tensor:
    return torch.full((x.shape[0],), value, dtype=x.dtype, device=x.device)


def _euler_step(v: VelocityFn, t: float, h: float, x: Tensor) -> Tensor:
    return x + h * v(_t(x, t), x)


def _midpoint_step(v: VelocityFn, t: float, h: float, x: Tensor) -> Tensor:
    k1 = v(_t(x, t), x)
    return x + h * v(_t(x, t + h / 2), x + (h / 2) * k1)


def _rk4_step(v: VelocityFn, t: float, h: float, x: Tensor) -> Tensor:
    k1 = v(_t(x, t), x)
    k2 = v(_t(x, t + h / 2), x + (h / 2) * k1)
    k3 = v(_t(x, t + h / 2), x + (h / 2) * k2)
    k4 = v(_t(x, t + h), x + h * k3)
    return x + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)


_STEPS = {"euler": _euler_step, "midpoint": _midpoint_step, "rk4": _rk4_step}

# Dormand–Prince 5(4) tableau.
_DP_C = (0.0, 1 / 5, 3 / 10, 4 / 5, 8 / 9, 1.0, 1.0)
_DP_A = (
    (),
    (1 / 5,),
    (3 / 40, 9 / 40),
    (44 / 45, -56 / 15, 32 / 9),
    (19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729),
    (9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656),
    (35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84),
)
_DP_B5 = (35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84, 0.0)
_DP_B4 = (5179 / 57600, 0.0, 7571 / 16695, 393 / 640, -92097 / 339200, 187 / 2100, 1 / 40)


def _dopri5(v: VelocityFn, x: Tensor, atol: float, rtol: float, max_nfe: int) -> tuple[Tensor, int]:
    t, nfe = 0.0, 0
    k1 = v(_t(x, t), x)
    nfe += 1
    # Initial step from the scale of the field (Hairer, Nørsett & Wanner, II.4, simplified).
    scale = atol + rtol * x.abs()
    d0 = (x / scale).pow(2).mean().sqrt().item()
    d1 = (k1 / scale).pow(2).mean().sqrt().item()
    h = 0.01 if d0 < 1e-5 or d1 < 1e-5 else 0.01 * d0 / d1
    h = min(max(h, 1e-4), 1.0)
    while t < 1.0 - 1e-12:
        if nfe + 6 > max_nfe:  # a step costs 6 evaluations: never start one that would pass the limit
            raise RuntimeError(
                f"dopri5 reached t={t:.3g} of 1 after {nfe} evaluations; another step would exceed "
                f"ode_max_nfe={max_nfe}. Loosen ode_atol/ode_rtol or raise ode_max_nfe."
            )
        h = min(h, 1.0 - t)
        ks = [k1]
        for i in range(1, 7):
            xi = x + h * sum(a * k for a, k in zip(_DP_A[i], ks, strict=False) if a != 0.0)
            ks.append(v(_t(x, t + _DP_C[i] * h), xi))
            nfe += 1
        x5 = x + h * sum(b * k for b, k in zip(_DP_B5, ks, strict=True) if b != 0.0)
        x4 = x + h * sum(b * k for b, k in zip(_DP_B4, ks, strict=True) if b != 0.0)
        scale = atol + rtol * torch.maximum(x.abs(), x5.abs())
        err = ((x5 - x4) / scale).pow(2).mean().sqrt().item()
        if err <= 1.0:
            t, x, k1 = t + h, x5, ks[6]  # FSAL: the last stage is the next first stage
        factor = 0.9 * (1.0 / max(err, 1e-10)) ** 0.2
        h *= min(5.0, max(0.2, factor))
    return x, nfe


def integrate(
    velocity: VelocityFn,
    x0: Tensor,
    solver: str = "midpoint",
    num_inference_steps: int = 2,
    atol: float = 1e-5,
    rtol: float = 1e-5,
    max_nfe: int = 1000,
) -> tuple[Tensor, int]:
    """Integrate ``dx/dt = velocity(t, x)`` from t = 0 to 1 starting at ``x0``.

    Returns ``(x1, nfe)``; ``nfe`` equals ``num_inference_steps`` for the fixed-step solvers.
    """
    check_solver(solver, num_inference_steps)
    if solver == "adaflow":
        raise ValueError(
            "solver='adaflow' needs a variance head: sample with lerobot_cot.core.adaflow.adaptive_euler "
            "(the policy does so when it has one)."
        )
    if solver == "dopri5":
        return _dopri5(velocity, x0, atol, rtol, max_nfe)
    per_step = FIXED_STEP_SOLVERS[solver]
    n_steps = num_inference_steps // per_step
    h = 1.0 / n_steps
    step = _STEPS[solver]
    x = x0
    for i in range(n_steps):
        x = step(velocity, i * h, h, x)
    return x, n_steps * per_step
