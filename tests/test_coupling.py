"""The couplings against brute force, and their invariants."""

import itertools
import math

import numpy as np
import ot
import pytest
import torch

from lerobot_cot.core.coupling import (
    auto_gamma,
    cot_plan,
    couple,
    official_gamma,
    pairwise_sq_dists,
    solve_assignment,
)


def brute_force(cost: np.ndarray) -> tuple[float, tuple[int, ...]]:
    n = cost.shape[0]
    best = min(itertools.permutations(range(n)), key=lambda p: sum(cost[i, p[i]] for i in range(n)))
    return sum(cost[i, best[i]] for i in range(n)), best


def brute_force_lexicographic(a: np.ndarray, c: np.ndarray) -> float:
    """min action cost among the permutations of minimal condition cost (the gamma -> inf limit)."""
    n = a.shape[0]
    perms = list(itertools.permutations(range(n)))
    cc = [sum(c[i, p[i]] for i in range(n)) for p in perms]
    m = min(cc)
    return min(sum(a[i, p[i]] for i in range(n)) for p, v in zip(perms, cc, strict=True) if v <= m + 1e-12)


def clustered(n, k, dim, seed):
    g = torch.Generator().manual_seed(seed)
    centroids = torch.randn(k, dim, generator=g)
    return centroids[torch.randint(0, k, (n,), generator=g)]


@pytest.mark.parametrize("n", [2, 4, 6])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ot_plan_equals_brute_force(n, seed):
    g = torch.Generator().manual_seed(seed)
    x0, x1 = torch.randn(n, 3, 2, generator=g), torch.randn(n, 3, 2, generator=g)
    cost = pairwise_sq_dists(x0, x1)
    perm = solve_assignment(cost)
    ours = float(cost[torch.arange(n), perm].sum())
    best, _ = brute_force(cost.numpy())
    assert ours == pytest.approx(best, rel=1e-12, abs=1e-12)
    # POT's exact EMD (uniform weights) reaches the same optimum.
    plan = ot.emd(np.full(n, 1 / n), np.full(n, 1 / n), cost.numpy())
    assert (plan * cost.numpy()).sum() * n == pytest.approx(best, rel=1e-9)


@pytest.mark.parametrize("gamma", [0.0, 0.3, 1.0, 3.0, 30.0, 1e4, 1e6, 1e8])
@pytest.mark.parametrize("seed", [0, 1, 2, 3])
@pytest.mark.parametrize("k", [2, 3, 6])
def test_cot_pairing_equals_brute_force(gamma, seed, k):
    n = 6
    g = torch.Generator().manual_seed(100 + seed)
    x0, x1 = torch.randn(n, 8, generator=g), torch.randn(n, 8, generator=g)
    c1 = clustered(n, k, 3, seed)
    torch.manual_seed(seed)
    res = couple(x0, x1, "cot", c1=c1, gamma=gamma)
    # res.x0[j] is the noise paired with x1[j]; evaluate that pairing's true cost in float64.
    a = pairwise_sq_dists(res.x0, x1).diagonal().sum().item()
    c = pairwise_sq_dists(res.c0, c1).diagonal().sum().item()
    # Brute force over the same noise conditions c0 (re-derive them from the returned pairing).
    x0_sorted = x0.numpy()
    idx = [int(np.flatnonzero((x0_sorted == r).all(1))[0]) for r in res.x0.numpy()]
    c0 = torch.empty_like(c1)
    c0[idx] = res.c0
    a_cost = pairwise_sq_dists(x0, x1).numpy()
    c_cost = pairwise_sq_dists(c0, c1).numpy()
    if gamma >= 1e4:
        # Lexicographic optimum: zero condition cost (always reachable), then least action cost.
        assert c == pytest.approx(0.0, abs=1e-12)
        assert a == pytest.approx(brute_force_lexicographic(a_cost, c_cost), rel=1e-12)
    else:
        best, _ = brute_force(a_cost + gamma**2 * c_cost)
        assert a + gamma**2 * c == pytest.approx(best, rel=1e-10, abs=1e-10)


def test_pairing_is_a_permutation_and_keeps_marginals():
    g = torch.Generator().manual_seed(0)
    n = 64
    x0, x1 = torch.randn(n, 16, 2, generator=g), torch.randn(n, 16, 2, generator=g)
    c1 = clustered(n, 8, 5, 0)
    for coupling in ("independent", "ot", "cot"):
        res = couple(x0, x1, coupling, c1=c1)
        assert sorted(res.perm.tolist()) == list(range(n))
        # Every noise sample is used exactly once: the multiset of rows is unchanged.
        assert torch.equal(
            torch.sort(res.x0.flatten(1), dim=0).values, torch.sort(x0.flatten(1), dim=0).values
        )
        if coupling == "cot":
            assert torch.equal(torch.sort(res.c0, dim=0).values, torch.sort(c1, dim=0).values)


@pytest.mark.parametrize("gamma", [1e4, 1e8])
def test_huge_gamma_pairs_share_conditions(gamma):
    g = torch.Generator().manual_seed(1)
    n = 128
    x0, x1 = torch.randn(n, 32, generator=g) * 10, torch.randn(n, 32, generator=g) * 10
    for c1 in (clustered(n, 5, 4, 3), torch.randn(n, 4, generator=g)):  # clustered and all-distinct
        res = couple(x0, x1, "cot", c1=c1, gamma=gamma)
        assert torch.equal(res.c0, c1)
        assert res.cost_after == pytest.approx(res.action_cost_after)


def test_within_group_action_optimum_at_huge_gamma():
    """At gamma = 1e8 the action part is still optimised within each condition group."""
    g = torch.Generator().manual_seed(2)
    n = 40
    x0, x1 = torch.randn(n, 6, generator=g), torch.randn(n, 6, generator=g)
    c1 = clustered(n, 3, 2, 5)
    res = couple(x0, x1, "cot", c1=c1, gamma=1e8)
    for cval in torch.unique(c1, dim=0):
        rows = (c1 == cval).all(1)
        sub = pairwise_sq_dists(res.x0[rows], x1[rows])
        perm = solve_assignment(sub)
        assert sub.diagonal().sum().item() == pytest.approx(sub[torch.arange(len(perm)), perm].sum().item())


def test_single_cluster_equals_ot():
    """K = 1: all conditions identical, COT must pair exactly as OT-CFM (and not produce NaN)."""
    g = torch.Generator().manual_seed(3)
    n = 32
    x0, x1 = torch.randn(n, 10, generator=g), torch.randn(n, 10, generator=g)
    c1 = torch.ones(n, 4)
    for gamma in ("auto", 5.0, 1e8):
        res_cot = couple(x0, x1, "cot", c1=c1, gamma=gamma)
        res_ot = couple(x0, x1, "ot")
        assert torch.equal(res_cot.x0, res_ot.x0)
        assert np.isfinite([res_cot.gamma, res_cot.cost_before, res_cot.cost_after]).all()
    assert couple(x0, x1, "cot", c1=c1).gamma == 0.0


def test_auto_gamma_sets_the_ratio():
    g = torch.Generator().manual_seed(4)
    a = pairwise_sq_dists(torch.randn(16, 5, generator=g), torch.randn(16, 5, generator=g))
    c = pairwise_sq_dists(torch.randn(16, 3, generator=g), torch.randn(16, 3, generator=g))
    gamma = auto_gamma(a, c, ratio=10.0)
    assert gamma**2 * c.mean().item() == pytest.approx(10.0 * a.mean().item())
    assert auto_gamma(a, torch.zeros_like(c), ratio=10.0) == 0.0


def test_cot_ignoring_condition_would_be_caught():
    """With a strong gamma the COT pairing differs from OT and lowers the condition mismatch."""
    g = torch.Generator().manual_seed(5)
    n = 64
    x0, x1 = torch.randn(n, 8, generator=g), torch.randn(n, 8, generator=g)
    c1 = clustered(n, 4, 3, 1)
    res = couple(x0, x1, "cot", c1=c1)
    ot_res = couple(x0, x1, "ot")
    assert not torch.equal(res.x0, ot_res.x0)
    assert res.cost_after < res.cost_before
    assert ot_res.action_cost_after <= res.action_cost_after + 1e-9


def test_independent_is_identity():
    x0, x1 = torch.randn(8, 3), torch.randn(8, 3)
    res = couple(x0, x1, "independent")
    assert torch.equal(res.x0, x0) and res.perm.tolist() == list(range(8))


def test_errors_name_the_field():
    x0, x1 = torch.randn(4, 3), torch.randn(4, 3)
    with pytest.raises(ValueError, match="coupling must be one of"):
        couple(x0, x1, "sinkhorn")
    with pytest.raises(ValueError, match="gamma"):
        couple(x0, x1, "cot", c1=torch.randn(4, 2), gamma="big")
    with pytest.raises(ValueError, match="gamma"):
        couple(x0, x1, "cot", c1=torch.randn(4, 2), gamma=-1.0)
    with pytest.raises(ValueError, match="NaN or inf"):
        couple(x0, x1.masked_fill(x1 > 0.5, float("nan")), "ot")
    with pytest.raises(ValueError, match="c1"):
        couple(x0, x1, "cot")


def test_cot_plan_lexicographic_and_direct_agree_near_threshold():
    """Just below and above the lexicographic switch the plan cost is continuous and optimal."""
    g = torch.Generator().manual_seed(6)
    n = 6
    x0, x1 = torch.randn(n, 4, generator=g), torch.randn(n, 4, generator=g)
    c1 = clustered(n, 2, 2, 7)
    c0 = c1[torch.randperm(n, generator=g)]
    a, c = pairwise_sq_dists(x0, x1), pairwise_sq_dists(c0, c1)
    threshold = (n * float(a.max() - a.min()) / float(c[c > 0].min())) ** 0.5
    for gamma in (threshold * 0.99, threshold * 1.01):
        perm = cot_plan(a, c, gamma, c0, c1)
        total = float((a + gamma**2 * c)[torch.arange(n), perm].sum())
        best, _ = brute_force((a + gamma**2 * c).numpy())
        assert total == pytest.approx(best, rel=1e-10)


# A hand-made batch (N = 5) on which the two gamma rules give different gammas AND different plans,
# both unlike OT's. couple() draws c0 = c1[randperm(5)] with the generator: seed 0 gives [4, 0, 1, 3, 2].
HAND_X0 = [[0.0, 3.0], [-2.0, -2.0], [-3.0, 1.0], [-3.0, -2.0], [1.0, 0.0]]
HAND_X1 = [[-2.0, 0.0], [3.0, 3.0], [-3.0, 2.0], [0.0, 0.0], [-1.0, 2.0]]
HAND_C1 = [[0.0], [1.0], [2.0], [1.0], [1.0]]
HAND_SHUFFLE = [4, 0, 1, 3, 2]


def _hand_couple(rule: str, **kw):
    x0, x1, c1 = torch.tensor(HAND_X0), torch.tensor(HAND_X1), torch.tensor(HAND_C1)
    gen = torch.Generator().manual_seed(0)
    return couple(x0, x1, "cot", c1=c1, gamma_ratio=0.5, generator=gen, gamma_rule=rule, **kw)


def _hand_costs() -> tuple[np.ndarray, np.ndarray]:
    """Squared action and condition distances of every (noise i, data j) pair, by explicit loops."""
    assert torch.randperm(5, generator=torch.Generator().manual_seed(0)).tolist() == HAND_SHUFFLE
    c0 = [HAND_C1[k] for k in HAND_SHUFFLE]
    a = np.array([[math.dist(HAND_X0[i], HAND_X1[j]) ** 2 for j in range(5)] for i in range(5)])
    c = np.array([[math.dist(c0[i], HAND_C1[j]) ** 2 for j in range(5)] for i in range(5)])
    return a, c


def test_official_gamma_rule_matches_a_hand_computed_batch():
    a, c = _hand_costs()
    # eps = ratio * mean_ij ||x0_i - x1_j|| / mean_ij ||c0_i - c1_j||, unsquared distances, all 25 pairs
    eps = 0.5 * (sum(math.sqrt(v) for v in a.ravel()) / 25) / (sum(math.sqrt(v) for v in c.ravel()) / 25)
    assert eps == pytest.approx(2.671718201415945, rel=1e-12)
    res = _hand_couple("official")
    assert res.gamma == pytest.approx(eps, rel=1e-12)
    # the plan: brute force over all 120 permutations of the cost a + eps^2 c (row i -> column p[i])
    best_cost, best = brute_force(a + eps**2 * c)
    assert best == (4, 0, 2, 3, 1)
    assert tuple(res.perm.tolist()) == best
    assert res.cost_after * 5 == pytest.approx(best_cost, rel=1e-12)
    # res.x0[j] is the noise paired with data j
    for i, j in enumerate(best):
        assert res.x0[j].tolist() == HAND_X0[i]


def test_paper_gamma_rule_is_unchanged_on_the_hand_batch():
    a, c = _hand_costs()
    g = math.sqrt(0.5 * a.mean() / c.mean())  # gamma^2 mean(C) = ratio * mean(A)
    res = _hand_couple("paper")
    assert res.gamma == pytest.approx(g, rel=1e-12)
    assert res.gamma != pytest.approx(_hand_couple("official").gamma)
    _, best = brute_force(a + g**2 * c)
    assert tuple(res.perm.tolist()) == best == (1, 0, 4, 3, 2)
    assert best != brute_force(a)[1]  # ... and neither plan is OT's
    # the default rule is the paper's, bit for bit
    default = couple(torch.tensor(HAND_X0), torch.tensor(HAND_X1), "cot", c1=torch.tensor(HAND_C1),
                     gamma_ratio=0.5, generator=torch.Generator().manual_seed(0))  # fmt: skip
    assert default.gamma == res.gamma
    assert torch.equal(default.x0, res.x0) and torch.equal(default.perm, res.perm)


@pytest.mark.parametrize("rule", ["paper", "official"])
@pytest.mark.parametrize("ratio", [0.3, 10.0, 1e12])
def test_both_gamma_rules_share_the_plan_code(rule, ratio):
    """A rule only picks gamma: passing that gamma as a float gives the same pairing, also on the
    lexicographic path that a huge ratio takes (pairs then share their condition)."""
    g = torch.Generator().manual_seed(8)
    n = 24
    x0, x1 = torch.randn(n, 6, generator=g), torch.randn(n, 6, generator=g)
    c1 = clustered(n, 3, 2, 9)

    def gen():
        return torch.Generator().manual_seed(1)  # the same noise conditions c0 for both

    auto = couple(x0, x1, "cot", c1=c1, gamma_ratio=ratio, gamma_rule=rule, generator=gen())
    fixed = couple(x0, x1, "cot", c1=c1, gamma=auto.gamma, gamma_rule=rule, generator=gen())
    assert auto.gamma > 0 and torch.equal(auto.perm, fixed.perm) and torch.equal(auto.x0, fixed.x0)
    if ratio == 1e12:
        assert torch.equal(auto.c0, c1)


def test_official_gamma_is_zero_for_identical_conditions_and_rule_is_checked():
    x0, x1 = torch.randn(8, 3), torch.randn(8, 3)
    assert couple(x0, x1, "cot", c1=torch.ones(8, 2), gamma_rule="official").gamma == 0.0
    a = pairwise_sq_dists(x0, x1)
    assert official_gamma(a, torch.zeros_like(a), ratio=10.0) == 0.0
    with pytest.raises(ValueError, match="gamma_rule must be one of"):
        couple(x0, x1, "cot", c1=torch.randn(8, 2), gamma_rule="torchcfm")
