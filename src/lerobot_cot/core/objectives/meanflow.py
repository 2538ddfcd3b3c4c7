r"""MeanFlow (Geng, Deng, Bai, Kolter & He, 2025, "Mean Flows for One-step Generative Modeling").

The network learns the average velocity over an interval instead of the instantaneous one. The
references (py-meanflow, MP1) put noise at t = 1 and data at t = 0; here noise is at t = 0 and data at
t = 1, and we integrate forwards, so the identity is derived again in our direction.

Derivation. On the path ``z_tau = tau x1 + (1 - tau) x0`` the velocity is ``v(z_tau, tau)`` (its
conditional target ``x1 - x0``). For a start time ``r`` and an end time ``t >= r`` the average velocity,
a function of the state at the *start* (where a forward sampler stands), is

    u(z_r, r, t) = 1 / (t - r) * \int_r^t v(z_tau, tau) d tau,   so   z_t = z_r + (t - r) u(z_r, r, t).

Differentiate ``(t - r) u(z_r, r, t) = \int_r^t v d tau`` in ``r`` with ``t`` held fixed:

    -u + (t - r) du/dr = -v(z_r, r)    =>    u = v(z_r, r) + (t - r) du/dr,

with the total derivative along the path ``du/dr = v . d_z u + d_r u`` (``dz_r/dr = v``; ``t`` fixed).
The references' ``u = v - (t - r) du/dt`` is the same identity seen from the other end (there the state
sits at the later time and the sampler goes backwards); the sign of the correction flips with the
direction. The regression target is ``u_tgt = v + (t - r) (v . d_z u + d_r u)``, detached, and
``du/dr`` is one forward-mode JVP of ``(z, r, t) -> u`` with tangents ``(v, 1, 0)``.

The network's inputs: its time input is the start ``r`` (the time of the state it sees, so ``h = 0``
is the plain flow network's meaning), and its second time input is the interval ``h = t - r``: a zero
``h`` is the instantaneous velocity, ``x + h f(x, r, h)`` is one step, and the embedding sees the step
length directly, as the shortcut model's ``d``. (The MeanFlow paper finds ``(t, t - r)`` the better of
its input pairs.) One step: ``x1 = x0 + u(x0, 0, 1)``.

Times (``draw``): ``paired`` (the default) takes two draws from one logit-normal, ``r`` their minimum and
``t`` their maximum; ``separate`` draws the two ends from logit-normals of their own (``mean`` / ``std``
and ``end_mean`` / ``end_std``), then sorts them; ``uniform`` sorts two uniforms. A share
``equal_fraction`` of the rows get ``t = r`` (plain flow-matching rows, which need no JVP) and a share
``whole_fraction`` the whole interval ``r = 0, t = 1`` (the one step itself). In the references noise is
at t = 1, so their logit-normal means change sign here: MP1's (-0.4, 1.0) with half the rows ``t = r``
is ``paired`` (0.4, 1.0) with ``equal_fraction = 0.5``; py-meanflow's separate draws (r: -4, 1.6; t:
-0.6, 1.6) with 75 % of the rows ``r != t`` are ``separate`` (0.6, 1.6; 4.0, 1.6) with
``equal_fraction = 0.25``. :func:`interval_tail_probabilities` gives how often each draws a long interval
(``python benchmarks/meanflow_draws.py``): the default draws ``h > 0.9`` about once in a million rows.
Loss: per-sample squared error ``e`` weighted by ``1 / (e + c)^p`` (detached), the references'
adaptive weight; ``e`` is the mean over the sample's numbers by default (MP1's; py-meanflow takes the
sum, ``loss_reduction="sum"``).
"""

from __future__ import annotations

import torch
from torch import Tensor

from lerobot_cot.core.flow import interpolate, target_velocity

from .common import ObjectiveOutput, VelocityNet, bcast, kept_numbers, masked_sq_error

INTERVAL_DRAWS = ("paired", "separate", "uniform")
LOSS_REDUCTIONS = ("mean", "sum")

# The references' interval draws in this project's direction, as ``meanflow_loss`` keyword options (the
# policy's ``meanflow_*`` fields of the same names); the module docstring derives each.
NAMED_DRAWS: dict[str, dict] = {
    "default": {"equal_fraction": 0.75},
    "mp1": {"equal_fraction": 0.5},
    "separate": {"time_draw": "separate", "time_mean": 0.6, "time_std": 1.6, "end_mean": 4.0, "end_std": 1.6,
                 "equal_fraction": 0.25},  # py-meanflow's
    "uniform": {"time_draw": "uniform", "equal_fraction": 0.25},
    "whole": {"equal_fraction": 0.75, "whole_fraction": 0.1},
}  # fmt: skip


def sample_interval(
    batch_size: int,
    device: torch.device | str,
    *,
    equal_fraction: float = 0.75,
    mean: float = 0.4,
    std: float = 1.0,
    draw: str = "paired",
    end_mean: float = 4.0,
    end_std: float = 1.6,
    whole_fraction: float = 0.0,
    generator: torch.Generator | None = None,
) -> tuple[Tensor, Tensor]:
    """``(r, t)`` (B,) each, ``0 <= r <= t <= 1`` (see the module docstring for ``draw``). The first
    ``round(whole_fraction * B)`` rows are ``(0, 1)``; the last ``round(equal_fraction * B)`` rows have
    ``t = r`` (MP1 sets an exact count too). The last rows, not random ones: a training batch is in random
    order already, and the rows that need the JVP then are the batch's first ones (see ``VelocityNet``)."""
    if not 0.0 <= equal_fraction <= 1.0:
        raise ValueError(f"meanflow_equal_fraction must be in [0, 1], got {equal_fraction!r}.")
    if not 0.0 <= whole_fraction <= 1.0 - equal_fraction:
        raise ValueError(f"meanflow_whole_fraction must be in [0, 1 - meanflow_equal_fraction], got {whole_fraction!r}.")
    if draw not in INTERVAL_DRAWS:
        raise ValueError(f"meanflow_time_draw must be one of {INTERVAL_DRAWS}, got {draw!r}.")
    if draw == "uniform":
        a, b = torch.rand(2, batch_size, device=device, generator=generator)
    else:
        z = torch.randn(2, batch_size, device=device, generator=generator)
        if draw == "paired":
            a, b = torch.sigmoid(z * std + mean)
        else:
            a, b = torch.sigmoid(z[0] * std + mean), torch.sigmoid(z[1] * end_std + end_mean)
    r, t = torch.minimum(a, b), torch.maximum(a, b)
    n_whole = round(whole_fraction * batch_size)
    if n_whole:
        r, t = torch.cat([torch.zeros_like(r[:n_whole]), r[n_whole:]]), torch.cat([torch.ones_like(t[:n_whole]), t[n_whole:]])
    n_interval = batch_size - round(equal_fraction * batch_size)
    return r, torch.cat([t[:n_interval], r[n_interval:]])


def interval_tail_probabilities(rows: int = 2_000_000, lengths: tuple[float, ...] = (0.9, 0.5), seed: int = 0,
                                **options: object) -> dict[float, float]:  # fmt: skip
    """The share of rows whose interval ``h = t - r`` exceeds each of ``lengths``, over ``rows`` draws of
    :func:`sample_interval` (one batch of ``rows``); ``options`` are ``meanflow_loss``'s draw options
    (``equal_fraction``, ``time_mean``, ``time_std``, ``time_draw``, ``end_mean``, ``end_std``,
    ``whole_fraction``), so a :data:`NAMED_DRAWS` entry passes as it is."""
    renamed = {"time_mean": "mean", "time_std": "std", "time_draw": "draw"}
    draw = {renamed.get(k, k): v for k, v in options.items()}
    r, t = sample_interval(rows, "cpu", generator=torch.Generator().manual_seed(seed), **draw)
    h = (t - r).double()
    return {length: float((h > length).double().mean()) for length in lengths}


def meanflow_target(f: VelocityNet, z: Tensor, r: Tensor, t: Tensor, v: Tensor) -> Tensor:
    """``v + (t - r) du/dr`` with ``du/dr = v . d_z u + d_r u`` of ``u(z, r, t) = f(z, r, t - r)``: one
    ``torch.func.jvp`` with tangents ``(v, 1, 0)`` on ``(z, r, t)``, without gradient (the target is
    detached). ``z`` (B, ...) are states at the start times ``r`` (B,), ``t`` (B,) the end times."""

    def u_of(z: Tensor, r: Tensor, t: Tensor) -> Tensor:
        return f(z, r, t - r)

    with torch.no_grad():
        _, du_dr = torch.func.jvp(u_of, (z, r, t), (v, torch.ones_like(r), torch.zeros_like(t)))
    return v + bcast(t - r, du_dr) * du_dr


def meanflow_loss(
    f: VelocityNet,
    x0: Tensor,
    x1: Tensor,
    mask: Tensor | None = None,
    *,
    equal_fraction: float = 0.75,
    time_mean: float = 0.4,
    time_std: float = 1.0,
    time_draw: str = "paired",
    end_mean: float = 4.0,
    end_std: float = 1.6,
    whole_fraction: float = 0.0,
    loss_power: float = 1.0,
    loss_eps: float = 1e-3,
    loss_reduction: str = "mean",
    generator: torch.Generator | None = None,
) -> ObjectiveOutput:
    """Per-sample MeanFlow losses.

    ``f`` runs once with gradient on the whole batch for the prediction, and once inside
    ``torch.func.jvp`` without gradient on the rows with ``t > r`` only (for ``t = r`` the correction
    ``(t - r) du/dr`` is zero and the target is ``v``). One JVP with gradient would give both at once but
    keeps the tangent pass in the autograd graph and spends it on every row. ``f`` must be a plain function
    of its inputs and the module's weights: ``torch.func.jvp`` refuses a DDP wrapper (the policy passes its inner model).

    ``loss_reduction``: the per-sample error ``e`` the adaptive weight sees, the mean of the squared
    errors over the sample's numbers (MP1, p = 0.5) or their sum (py-meanflow, p = 0.75). With ``p < 1``
    the sum scales the gradient by ``D^(1 - p)`` (``D`` numbers per sample); with ``p = 1`` both give
    about ``grad e / e``.
    """
    if loss_reduction not in LOSS_REDUCTIONS:
        raise ValueError(f"meanflow_loss_reduction must be one of {LOSS_REDUCTIONS}, got {loss_reduction!r}.")
    b = x1.shape[0]
    r, t = sample_interval(b, x1.device, equal_fraction=equal_fraction, mean=time_mean, std=time_std,
                           draw=time_draw, end_mean=end_mean, end_std=end_std, whole_fraction=whole_fraction,
                           generator=generator)  # fmt: skip
    r, t = r.to(x1.dtype), t.to(x1.dtype)
    z = interpolate(x0, x1, r)
    v = target_velocity(x0, x1)

    u = f(z, r, t - r)
    target = v
    n = b - round(equal_fraction * b)  # the rows with t > r (sample_interval puts them first)
    if n:
        target = torch.cat([meanflow_target(f, z[:n], r[:n], t[:n], v[:n]), v[n:]])
    err = masked_sq_error(u, target, mask)
    mse = float(err.detach().mean())
    if loss_reduction == "sum":
        err = err * kept_numbers(u, mask)
    weight = (err.detach() + loss_eps) ** -loss_power
    return ObjectiveOutput(err * weight, {"mse": mse})
