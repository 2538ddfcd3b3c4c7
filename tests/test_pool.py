"""The coupling pool (core/pool.py) on tensors alone: FIFO bookkeeping, permutations that keep each
sample's observation with its action, the shuffle across incoming batches, optimality."""

import pytest
import torch
from scipy.optimize import linear_sum_assignment

from lerobot_cot.core.coupling import couple, pairwise_sq_dists
from lerobot_cot.core.pool import CouplingPool


def make_batch(b: int, start: int, gen: torch.Generator) -> dict[str, torch.Tensor]:
    """``index`` names each sample; ``obs`` is derived from it, so a pair's observation can be checked."""
    index = torch.arange(start, start + b)
    return {
        "index": index,
        "obs": index[:, None].double() * 10 + torch.arange(3),
        "action": torch.randn(b, 4, 2, generator=gen),
    }


class Pairer:
    """A ``pair`` function that records what it drew: noise of the pool's shape, coupled by ``coupling``."""

    def __init__(self, coupling: str, seed: int = 0):
        self.coupling, self.gen, self.calls = coupling, torch.Generator().manual_seed(seed), []

    def __call__(self, pool):
        noise = torch.randn(pool["action"].shape, generator=self.gen)
        res = couple(noise, pool["action"], self.coupling)
        info = {"cost_after": res.cost_after}
        self.calls.append({"pool": pool, "noise": noise, "x0": res.x0, "info": info})
        return res.x0, info


def run_pool(size: int, b: int, steps: int, coupling: str = "independent", sizes=None, incoming=None):
    """``steps`` calls of a pool of ``size``; the batches handed in are appended to ``incoming``."""
    gen = torch.Generator().manual_seed(1)
    pool, pair = CouplingPool(size, generator=torch.Generator().manual_seed(2)), Pairer(coupling)
    outs, start = [], 0
    for step in range(steps):
        n = sizes[step] if sizes else b
        batch = make_batch(n, start, gen)
        if incoming is not None:
            incoming.append(batch)
        outs.append(pool.step(batch, pair))
        start += n
    return outs, pair, pool


def sorted_rows(x: torch.Tensor) -> torch.Tensor:
    return torch.sort(x.flatten(1), dim=0).values


@pytest.mark.parametrize("size,b", [(2, 5), (3, 4), (4, 1)])
def test_each_pool_is_trained_once_as_a_permutation(size, b):
    incoming = []
    outs, pair, pool = run_pool(size, b, steps=3 * size, incoming=incoming)
    # what was handed in, by sample index (the indices count up from 0)
    given = {k: torch.cat([batch[k] for batch in incoming]) for k in incoming[0]}
    # warm-up: nothing until the first pool is complete, then one batch per call
    assert outs[: size - 1] == [None] * (size - 1) and all(o is not None for o in outs[size - 1 :])
    assert len(pair.calls) == 3 and pool.collected == 0 and pool.ready == size - 1
    for p in range(2):  # pools 0 and 1, each fully consumed over `size` calls
        consumed = outs[(p + 1) * size - 1 : (p + 2) * size - 1]
        call = pair.calls[p]
        assert all(o.batch["action"].shape[0] == b and o.x0.shape[0] == b for o in consumed)
        # every one of the pool's P*B samples exactly once (they are the P incoming batches', in order)
        rows = torch.cat([o.rows for o in consumed])
        assert sorted(rows.tolist()) == list(range(size * b))
        index = torch.cat([o.batch["index"] for o in consumed])
        assert sorted(index.tolist()) == list(range(p * size * b, (p + 1) * size * b))
        # every drawn noise row exactly once
        x0 = torch.cat([o.x0 for o in consumed])
        assert torch.equal(sorted_rows(x0), sorted_rows(call["noise"]))
        for o in consumed:
            # each pair keeps its own observation, and the noise the coupling gave that sample
            assert torch.equal(o.batch["obs"], o.batch["index"][:, None].double() * 10 + torch.arange(3))
            # ... with its own action: every key of a sample is cut with the same rows
            assert torch.equal(o.batch["index"], call["pool"]["index"][o.rows])
            for k in ("obs", "action"):
                assert torch.equal(o.batch[k], given[k][o.batch["index"]]), k
            assert torch.equal(o.batch["action"], call["pool"]["action"][o.rows])
            assert torch.equal(o.x0, call["x0"][o.rows])
            assert o.info == call["info"]  # the statistics are the pool's coupling's


def test_training_batches_are_shuffled_across_the_incoming_ones():
    """Each training batch is a uniform draw of its pool: over many pools, every (incoming batch,
    training batch) cell holds about B / P of the incoming batch's B samples."""
    size, b, pools = 4, 8, 100
    outs, _, _ = run_pool(size, b, steps=pools * size + size - 1)
    counts = torch.zeros(size, size)
    for p in range(pools):
        for j, o in enumerate(outs[(p + 1) * size - 1 : (p + 2) * size - 1]):
            source = (o.batch["index"] - p * size * b) // b  # which incoming batch of the pool
            counts[:, j] += torch.bincount(source, minlength=size)
    expected = pools * b / size  # 200; binomial-like spread of about 12
    assert ((counts - expected).abs() < 50).all(), counts


def lsa_cost(cost: torch.Tensor) -> float:
    r, c = linear_sum_assignment(cost.numpy())
    return float(cost.numpy()[r, c].sum())


def test_ot_pool_pairing_is_optimal_over_the_pool():
    size, b = 4, 6
    outs, pair, _ = run_pool(size, b, steps=2 * size - 1, coupling="ot")  # the first pool, all consumed
    consumed, call = outs[size - 1 :], pair.calls[0]
    x0 = torch.cat([o.x0 for o in consumed])
    x1 = torch.cat([o.batch["action"] for o in consumed])
    ours = float(pairwise_sq_dists(x0, x1).diagonal().sum())
    noise, actions = call["noise"], call["pool"]["action"]
    assert ours == pytest.approx(lsa_cost(pairwise_sq_dists(noise, actions)), rel=1e-12)
    # ... lower than coupling each incoming batch alone with the same noise (the pool's reason to exist)
    blocks = [slice(i * b, (i + 1) * b) for i in range(size)]
    assert ours < sum(lsa_cost(pairwise_sq_dists(noise[s], actions[s])) for s in blocks)


def test_batches_of_other_sizes_keep_their_sizes():
    """LeRobot's loader does not drop the last, smaller batch of an epoch: sizes are kept in order."""
    outs, pair, _ = run_pool(3, 0, steps=5, sizes=[4, 4, 2, 4, 4])
    assert [o.batch["action"].shape[0] for o in outs[2:]] == [4, 4, 2]
    assert sorted(torch.cat([o.batch["index"] for o in outs[2:]]).tolist()) == list(range(10))


def test_size_one_couples_each_batch_alone():
    outs, pair, _ = run_pool(1, 5, steps=3, coupling="ot")
    for o, call in zip(outs, pair.calls, strict=True):
        assert torch.equal(sorted_rows(o.batch["action"]), sorted_rows(call["pool"]["action"]))


def test_pool_errors():
    with pytest.raises(ValueError, match="coupling_pool must be an integer >= 1"):
        CouplingPool(0)
    pool, gen = CouplingPool(2), torch.Generator().manual_seed(0)
    pool.step(make_batch(3, 0, gen), Pairer("independent"))
    with pytest.raises(ValueError, match="differ from the pool's"):
        pool.step({"action": torch.zeros(3, 4, 2)}, Pairer("independent"))
    with pytest.raises(ValueError, match="one batch size"):
        pool.step(
            {"action": torch.zeros(3, 4, 2), "index": torch.arange(2), "obs": torch.zeros(3, 3)},
            Pairer("independent"),
        )
    pool.clear()
    assert pool.collected == 0 and pool.ready == 0
