"""Couplings of noise and action samples within a training batch.

Pure functions on tensors; nothing here imports LeRobot.

With uniform weights and equal batch sizes the exact optimal-transport plan between two empirical
measures is a permutation (Birkhoff–von Neumann), so we solve it as a linear assignment problem and
*reorder* the noise instead of drawing pairs from the plan with replacement (which duplicates some
samples and drops others).

Costs, for flattened action chunks ``x0`` (noise) and ``x1`` (data) and conditions ``c0`` / ``c1``:

- ``independent``: no coupling, the pairs are the random draws;
- ``ot``:  ``||x0_i - x1_j||^2`` (minibatch OT, OT-CFM);
- ``cot``: ``||x0_i - x1_j||^2 + gamma^2 ||c0_i - c1_j||^2`` (conditional OT, COT-CFM), where ``c0``
  is a random permutation of ``c1``.

``gamma="auto"`` picks ``gamma`` per batch by one of two rules (:data:`GAMMA_RULES`): ``paper`` balances
the squared terms (:func:`auto_gamma`), ``official`` the unsquared distances as the authors' released code
does (:func:`official_gamma`). Both only choose the number; the plan is the same :func:`cot_plan`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

COUPLINGS = ("independent", "ot", "cot")
GAMMA_RULES = ("paper", "official")
# The condition coupler's feature scaling (core/condition_coupler.py). Kept here, beside the other options,
# because the config imports it and condition_coupler imports scikit-learn, which the plugin import avoids.
BLOCK_SCALINGS = ("per_block", "none")


def pairwise_sq_dists(a: Tensor, b: Tensor) -> Tensor:
    """Squared Euclidean distances between the rows of ``a`` (N, ...) and ``b`` (M, ...), in float64.

    float64 because the assignment must stay exact when ``gamma^2`` scales one term by up to 1e16.
    """
    a = a.reshape(a.shape[0], -1).double()
    b = b.reshape(b.shape[0], -1).double()
    # Differences, not the |a|^2 - 2ab + |b|^2 expansion (matmul mode), which cancels catastrophically
    # for (near-)identical rows: exactly the case that matters for conditions. Equal rows give exactly 0.
    return torch.cdist(a, b, compute_mode="donot_use_mm_for_euclid_dist").pow(2)


def auto_gamma(action_cost: Tensor, condition_cost: Tensor, ratio: float) -> float:
    """The ``gamma`` that makes the condition term ``ratio`` times the action term on average.

    Averages are over all N x N entries of the two cost matrices (every noise/action pair of the batch):
    ``gamma^2 * mean(condition_cost) = ratio * mean(action_cost)``. Returns 0 when every condition in
    the batch is identical (the condition term is then constant and cannot change the plan).
    """
    if ratio < 0:
        raise ValueError(f"gamma_ratio must be >= 0, got {ratio}.")
    mean_c = float(condition_cost.mean())
    mean_a = float(action_cost.mean())
    if mean_c <= 0.0 or not np.isfinite(mean_c):
        return 0.0
    return float(np.sqrt(ratio * mean_a / mean_c))


def official_gamma(action_cost: Tensor, condition_cost: Tensor, ratio: float) -> float:
    """The authors' code's ``eps``: ``ratio * mean_ij ||x0_i - x1_j|| / mean_ij ||c0_i - c1_j||``.

    Means of the *unsquared* distances over all N x N pairs (the square roots of the squared-cost
    matrices), and the cost is then ``||x0 - x1||^2 + eps^2 ||c0 - c1||^2``, so ``eps`` is our ``gamma``.
    Unlike :func:`auto_gamma` this does not make the squared terms' ratio ``ratio``: ``gamma`` grows as
    ``ratio``, not ``sqrt(ratio)``, so where distances concentrate it is ``sqrt(ratio)`` times the paper
    rule's (3.2x at the default 10), and the two differ further as distances spread (Jensen).
    0 when every condition of the batch is identical.
    """
    if ratio < 0:
        raise ValueError(f"gamma_ratio must be >= 0, got {ratio}.")
    mean_c = float(condition_cost.clamp_min(0).sqrt().mean())
    mean_a = float(action_cost.clamp_min(0).sqrt().mean())
    if mean_c <= 0.0 or not np.isfinite(mean_c):
        return 0.0
    return float(ratio * mean_a / mean_c)


def solve_assignment(cost: Tensor) -> Tensor:
    """Exact minimum-cost perfect matching of a square cost matrix.

    Returns ``perm`` (N,) such that row ``i`` is matched to column ``perm[i]``.
    """
    if cost.ndim != 2 or cost.shape[0] != cost.shape[1]:
        raise ValueError(f"cost must be a square matrix, got shape {tuple(cost.shape)}.")
    from scipy.optimize import linear_sum_assignment  # SciPy loads on the first pairing, not on import

    c = cost.detach().cpu().double().numpy()
    if not np.isfinite(c).all():
        raise ValueError(
            "cost matrix contains NaN or inf; check the batch for non-finite actions or conditions."
        )
    rows, cols = linear_sum_assignment(c)
    perm = np.empty(c.shape[0], dtype=np.int64)
    perm[rows] = cols
    return torch.from_numpy(perm)


def _group_ids(c: Tensor) -> Tensor:
    """Integer id per row of ``c``; equal rows get equal ids."""
    _, inverse = torch.unique(c.reshape(c.shape[0], -1), dim=0, return_inverse=True)
    return inverse


def _assignment_within_groups(action_cost: Tensor, group0: Tensor, group1: Tensor) -> Tensor:
    """Optimal assignment restricted to pairs of equal group id (each group square).

    Returns a CPU permutation like :func:`solve_assignment`; the bookkeeping runs on the CPU whatever
    device the costs and conditions are on (the solver itself is SciPy's).
    """
    n = action_cost.shape[0]
    action_cost, group0, group1 = action_cost.cpu(), group0.cpu(), group1.cpu()
    perm = torch.empty(n, dtype=torch.long)
    for g in torch.unique(group0):
        rows = torch.nonzero(group0 == g).flatten()
        cols = torch.nonzero(group1 == g).flatten()
        if rows.numel() != cols.numel():
            raise ValueError("noise and data conditions are not a permutation of each other.")
        sub = solve_assignment(action_cost[rows][:, cols])
        perm[rows] = cols[sub]
    return perm


def cot_plan(action_cost: Tensor, condition_cost: Tensor, gamma: float, c0: Tensor, c1: Tensor) -> Tensor:
    """Exact COT assignment for ``action_cost + gamma^2 * condition_cost``.

    ``c0`` must be a permutation of ``c1`` (as COT draws it), so a matching with zero condition cost
    always exists. When ``gamma`` is so large that any condition mismatch costs more than the whole
    range of action costs, the optimum is lexicographic: match within groups of identical conditions,
    by action cost alone. We solve that case directly, because in float64 ``gamma^2`` of 1e16 would
    round the action term away (the failure the paper reports for POT's EMD above gamma ~1e4).
    """
    g2 = float(gamma) ** 2
    if g2 == 0.0:
        return solve_assignment(action_cost)
    positive = condition_cost[condition_cost > 0]
    if positive.numel() > 0:
        n = action_cost.shape[0]
        action_range = float(action_cost.max() - action_cost.min())
        if g2 * float(positive.min()) > n * action_range:
            return _assignment_within_groups(action_cost, _group_ids(c0), _group_ids(c1))
    return solve_assignment(action_cost + g2 * condition_cost)


@dataclass
class CouplingResult:
    """Noise reordered to pair with the data, and statistics of the pairing.

    ``x0`` and ``c0`` are aligned with ``x1``/``c1``: row ``j`` of ``x0`` is the noise paired with data
    sample ``j``. Costs are batch means of the per-pair cost that the coupling minimises.
    """

    x0: Tensor
    c0: Tensor | None
    perm: Tensor
    gamma: float
    cost_before: float
    cost_after: float
    action_cost_before: float
    action_cost_after: float


def couple(
    x0: Tensor,
    x1: Tensor,
    coupling: str,
    c1: Tensor | None = None,
    gamma: float | str = "auto",
    gamma_ratio: float = 10.0,
    generator: torch.Generator | None = None,
    gamma_rule: str = "paper",
) -> CouplingResult:
    """Pair noise ``x0`` with data ``x1`` (both (N, ...)) according to ``coupling``.

    For ``cot``, ``c1`` (N, D) holds each data sample's condition; the noise conditions ``c0`` are a
    random permutation of ``c1``. ``gamma`` is a float or ``"auto"``, set by ``gamma_rule``
    (``"paper"``: :func:`auto_gamma`, ``"official"``: :func:`official_gamma`; ignored for a float gamma).
    """
    if coupling not in COUPLINGS:
        raise ValueError(f"coupling must be one of {COUPLINGS}, got {coupling!r}.")
    if gamma_rule not in GAMMA_RULES:
        raise ValueError(f"gamma_rule must be one of {GAMMA_RULES}, got {gamma_rule!r}.")
    if x0.shape != x1.shape:
        raise ValueError(f"x0 and x1 must have the same shape, got {tuple(x0.shape)} and {tuple(x1.shape)}.")
    n = x0.shape[0]
    identity = torch.arange(n)
    if coupling == "independent":
        # Only the per-pair costs (for the log): no N x N matrix on the hot path.
        before = float((x0.double() - x1.double()).flatten(1).pow(2).sum(1).mean())
        return CouplingResult(x0, None, identity, 0.0, before, before, before, before)

    # The assignment is solved on the CPU (SciPy) anyway: the N x N costs go there once, and every
    # statistic below is read there, so a GPU batch waits on the device once, not at each float().
    action_cost = pairwise_sq_dists(x0, x1).cpu()
    action_before = float(action_cost.diagonal().mean())

    if coupling == "ot":
        # Row i of the plan (noise i) goes to column perm[i] (data perm[i]); invert to align with x1.
        perm = solve_assignment(action_cost)
        inv = torch.empty_like(perm)
        inv[perm] = identity
        after = float(action_cost[inv, identity].mean())
        return CouplingResult(
            x0[inv.to(x0.device)], None, perm, 0.0, action_before, after, action_before, after
        )

    if c1 is None:
        raise ValueError("coupling='cot' needs the data conditions c1.")
    if c1.shape[0] != n:
        raise ValueError(f"c1 has {c1.shape[0]} rows for a batch of {n}.")
    # drawn on the generator's device (CPU unless a CUDA generator is passed), then moved to c1's
    on = generator.device if generator is not None else torch.device("cpu")
    shuffle = torch.randperm(n, generator=generator, device=on).to(c1.device)
    c0 = c1[shuffle]
    condition_cost = pairwise_sq_dists(c0, c1).cpu()
    if isinstance(gamma, str):
        if gamma != "auto":
            raise ValueError(f"gamma must be 'auto' or a float >= 0, got {gamma!r}.")
        rule = auto_gamma if gamma_rule == "paper" else official_gamma
        g = rule(action_cost, condition_cost, gamma_ratio)
    else:
        g = float(gamma)
        if not np.isfinite(g) or g < 0:
            raise ValueError(f"gamma must be 'auto' or a finite float >= 0, got {gamma!r}.")
    perm = cot_plan(action_cost, condition_cost, g, c0.cpu(), c1.cpu())
    inv = torch.empty_like(perm)
    inv[perm] = identity
    g2 = g * g
    # cost matrices are float64: the products stay finite for gamma up to ~1e150.
    before = float((action_cost.diagonal() + g2 * condition_cost.diagonal()).mean())
    after_a = action_cost[inv, identity]
    after = float((after_a + g2 * condition_cost[inv, identity]).mean())
    return CouplingResult(
        x0[inv.to(x0.device)], c0[inv.to(c0.device)], perm, g, before, after, action_before, float(after_a.mean())
    )
