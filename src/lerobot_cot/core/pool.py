"""The coupling solved on a pool of P training batches at once (``coupling_pool``).

Pure tensor bookkeeping; nothing here imports LeRobot. A minibatch coupling only sees B actions, so its
plan is a coarse approximation of the dataset-level one; pooling P consecutive batches gives it P*B.
LeRobot's trainer hands the policy one batch per ``forward()``, so the pool lives in the policy:

- incoming batches go into a FIFO; when it holds P, the P batches are joined (P*B rows, arrival order),
  ``pair`` draws P*B noise and couples it with the P*B actions (any coupling, the same code as per batch);
- the P*B (sample, noise) pairs are shuffled and cut into P training batches of the incoming sizes, each
  pair keeping its own observation; one is returned per call, over this call and the next P - 1, while
  the next pool fills. Every sample that enters a pool is trained exactly once, in exactly one pair;
  training lags the data by up to 2P - 2 calls. The shuffle makes each training batch a uniform draw of
  the pool's pairs (without it, a batch would hold the pairs of one incoming batch: the same samples as
  a per-batch step, and correlated noise).
- Warm-up: before the first pool is complete, :meth:`CouplingPool.step` returns None and the caller
  trains on the incoming batch with the per-batch coupling (no call is wasted); those first P - 1
  batches are therefore trained twice, once per batch and once in the first pool. The alternative,
  dropping them from the pool, cannot work: until a pool completes there is nothing else to train on.

Costs: between calls the pool holds P - 1 batches (collected + not yet trained; about 2P while a full
pool is joined and split). One coupling of P*B noise and actions per P calls: (P*B)^2 cost entries, and
an assignment that is O((P*B)^3) at worst, so about P^2 times the per-batch coupling's work per step.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

# pair(pool) -> (noise aligned with the pool's actions, coupling statistics)
PairFn = Callable[[dict[str, Tensor]], tuple[Tensor, dict[str, float]]]


@dataclass
class PooledBatch:
    """One training batch cut from a pool: ``x0[j]`` is the noise paired with sample ``j`` of ``batch``.

    ``rows`` are the samples' rows in the pool (its P batches joined in arrival order); ``info`` holds
    the statistics of the pool's coupling.
    """

    batch: dict[str, Tensor]
    x0: Tensor
    info: dict[str, float]
    rows: Tensor


class CouplingPool:
    """FIFO of ``size`` incoming batches, coupled together and handed out as ``size`` training batches.

    Not saved with a checkpoint: a resumed run starts collecting (and warming up) again.
    """

    def __init__(self, size: int, generator: torch.Generator | None = None):
        if not isinstance(size, int) or isinstance(size, bool) or size < 1:
            raise ValueError(f"coupling_pool must be an integer >= 1, got {size!r}.")
        self.size = size
        self.generator = generator  # None: the global CPU generator (seeded by lerobot-train)
        self._incoming: list[dict[str, Tensor]] = []
        self._ready: deque[PooledBatch] = deque()

    @property
    def collected(self) -> int:
        """Incoming batches waiting for their pool to complete."""
        return len(self._incoming)

    @property
    def ready(self) -> int:
        """Training batches cut from the last pool and not handed out yet."""
        return len(self._ready)

    def step(self, batch: dict[str, Tensor], pair: PairFn) -> PooledBatch | None:
        """Add ``batch``; return the next training batch, or None while the first pool fills (warm-up).

        ``batch`` maps names to per-sample tensors (first dimension = batch size); every batch of a pool
        must have the same keys. ``pair`` is called once per pool, on the joined batches.
        """
        sizes = {k: v.shape[0] for k, v in batch.items()}
        if not sizes or len(set(sizes.values())) != 1:
            raise ValueError(f"a pooled batch needs tensors of one batch size, got {sizes}.")
        if self._incoming and set(batch) != set(self._incoming[0]):
            raise ValueError(
                f"batch keys {sorted(batch)} differ from the pool's {sorted(self._incoming[0])}."
            )
        self._incoming.append(batch)
        if len(self._incoming) == self.size:
            self._fill(pair)
        return self._ready.popleft() if self._ready else None

    def _fill(self, pair: PairFn) -> None:
        batches, self._incoming = self._incoming, []
        sizes = [next(iter(b.values())).shape[0] for b in batches]
        pool = {k: torch.cat([b[k] for b in batches]) for k in batches[0]}
        del batches
        x0, info = pair(pool)
        order = torch.randperm(sum(sizes), generator=self.generator)
        for rows in order.split(sizes):
            part = {k: v[rows.to(v.device)] for k, v in pool.items()}
            self._ready.append(PooledBatch(part, x0[rows.to(x0.device)], dict(info), rows))

    def clear(self) -> None:
        """Forget the collected batches and the pairs not trained on yet."""
        self._incoming, self._ready = [], deque()
