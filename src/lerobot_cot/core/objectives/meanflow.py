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

Times: two draws from a logit-normal, ``r`` their minimum and ``t`` their maximum, and a share
``equal_fraction`` of the rows get ``t = r`` (plain flow-matching rows, which need no JVP). The references' logit-normal
mean -0.4 puts more weight near their data end; with the time axis flipped the mean is +0.4 here.
Loss: per-sample squared error ``e`` weighted by ``1 / (e + c)^p`` (detached), the references'
adaptive weight.
"""

from __future__ import annotations

import torch
from torch import Tensor

from lerobot_cot.core.flow import interpolate, target_velocity

from .common import ObjectiveOutput, VelocityNet, bcast, masked_sq_error


def sample_interval(
    batch_size: int,
    device: torch.device | str,
    *,
    equal_fraction: float = 0.75,
    mean: float = 0.4,
    std: float = 1.0,
    generator: torch.Generator | None = None,
) -> tuple[Tensor, Tensor]:
    """``(r, t)`` (B,) each, ``0 <= r <= t <= 1``; the last ``round(equal_fraction * B)`` rows have
    ``t = r`` (MP1 sets an exact count too). The last rows, not random ones: a training batch is in random
    order already, and the rows that need the JVP then are the batch's first ones (see ``VelocityNet``)."""
    if not 0.0 <= equal_fraction <= 1.0:
        raise ValueError(f"meanflow_equal_fraction must be in [0, 1], got {equal_fraction!r}.")
    z = torch.randn(2, batch_size, device=device, generator=generator) * std + mean
    a, b = torch.sigmoid(z)
    r, t = torch.minimum(a, b), torch.maximum(a, b)
    n_interval = batch_size - round(equal_fraction * batch_size)
    return r, torch.cat([t[:n_interval], r[n_interval:]])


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
    loss_power: float = 1.0,
    loss_eps: float = 1e-3,
    generator: torch.Generator | None = None,
) -> ObjectiveOutput:
    """Per-sample MeanFlow losses.

    ``f`` runs once with gradient on the whole batch for the prediction, and once inside
    ``torch.func.jvp`` without gradient on the rows with ``t > r`` only (for ``t = r`` the correction
    ``(t - r) du/dr`` is zero and the target is ``v``). One JVP with gradient would give both at once but
    keeps the tangent pass in the autograd graph and spends it on every row. ``f`` must be a plain function
    of its inputs and the module's weights: ``torch.func.jvp`` refuses a DDP wrapper (the policy passes its inner model).
    """
    b = x1.shape[0]
    r, t = sample_interval(b, x1.device, equal_fraction=equal_fraction, mean=time_mean, std=time_std,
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
    weight = (err.detach() + loss_eps) ** -loss_power
    return ObjectiveOutput(err * weight, {"mse": float(err.detach().mean())})
