"""The condition coupler ``c = Q(E(o))`` that COT pairs noise and actions by.

Pure torch + scikit-learn; nothing here imports LeRobot.

- ``E``: PCA of the flattened image block (all cameras, the whole observation history), joined with
  the flattened state blocks (``observation.state``, ``observation.environment_state`` histories).
- Block scaling: each block is divided by the square root of its *total variance over the fitting
  set* (sum of the kept PCA variances for the image block; sum of per-dimension variances for a state
  block). Every block then contributes 1 to the expected squared distance between two random samples'
  features divided by two, whatever its dimension or units, so neither swamps k-means.
  ``block_scaling="none"`` (the paper's and its released code's choice) skips it: the PCA features and
  the states are concatenated as they are.
- ``Q``: k-means with ``num_clusters`` centroids on the scaled features; a sample's condition is its
  centroid. ``num_clusters = 0`` uses the scaled features themselves (COT without clustering).

The PCA is fitted with the dataset mean and applied with that stored mean, so a sample's condition
never depends on the rest of its batch.

The fitted state lives in buffers, so it is saved in the policy's ``model.safetensors`` and restored
by ``from_pretrained``; :func:`save_coupler` / :func:`load_coupler` write a standalone file with a
fingerprint for the per-dataset cache.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from sklearn.cluster import KMeans
from torch import Tensor, nn
from tqdm.auto import tqdm

from lerobot_cot.core.coupling import BLOCK_SCALINGS
from lerobot_cot.core.io import atomic_write

# Batches of (image block (b, image_dim) or None, [state block (b, d_i), ...]) in a fixed order.
BatchSource = Callable[[], Iterable[tuple[Tensor | None, list[Tensor]]]]


class CouplerFileError(ValueError):
    """A coupler file that cannot be used: unreadable, truncated, or fitted for something else."""


@dataclass
class FitReport:
    """What a fit measured; logged and kept in the coupler file's metadata."""

    num_samples: int
    image_dim: int
    pca_components: int
    explained_variance_ratio: float
    num_clusters: int
    kmeans_inertia_per_sample: float
    pca_method: str
    block_scaling: str = "per_block"


class ConditionCoupler(nn.Module):
    """Maps observation blocks to COT conditions. Construct with shapes, then :func:`fit_coupler`."""

    def __init__(
        self,
        image_dim: int,
        state_dims: Sequence[int],
        pca_components: int,
        num_clusters: int,
        block_scaling: str = "per_block",
    ):
        super().__init__()
        if block_scaling not in BLOCK_SCALINGS:
            raise ValueError(f"block_scaling must be one of {BLOCK_SCALINGS}, got {block_scaling!r}.")
        if image_dim < 0 or any(d <= 0 for d in state_dims):
            raise ValueError(f"invalid block sizes image_dim={image_dim}, state_dims={list(state_dims)}.")
        if image_dim == 0 and not state_dims:
            raise ValueError("the condition coupler needs an image or a state block; got neither.")
        if image_dim > 0 and not 1 <= pca_components <= image_dim:
            raise ValueError(
                f"pca_components={pca_components} must be in [1, {image_dim}] (the flattened image feature size)."
            )
        if num_clusters < 0:
            raise ValueError(f"num_clusters must be >= 0, got {num_clusters}.")
        self.image_dim = image_dim
        self.state_dims = list(state_dims)
        self.pca_components = pca_components if image_dim > 0 else 0
        self.num_clusters = num_clusters
        # Not a buffer (old checkpoints load unchanged): with "none" block_scale stays all ones, and the
        # setting is in the fingerprint, so a file fit with the other setting is refused, never reused.
        self.block_scaling = block_scaling
        self.feature_dim = self.pca_components + sum(self.state_dims)
        k = self.pca_components
        self.register_buffer("pca_mean", torch.zeros(image_dim))
        self.register_buffer("pca_basis", torch.zeros(k, image_dim))
        self.register_buffer("block_scale", torch.ones(int(image_dim > 0) + len(self.state_dims)))
        self.register_buffer("centroids", torch.zeros(num_clusters, self.feature_dim))
        self.register_buffer("fitted", torch.zeros((), dtype=torch.bool))
        # sha256 of what it was fit on (see coupler_data.coupler_fingerprint); zeros until set.
        self.register_buffer("fingerprint", torch.zeros(32, dtype=torch.uint8))

    @property
    def is_fitted(self) -> bool:
        return bool(self.fitted)

    @property
    def fingerprint_hex(self) -> str:
        return bytes(self.fingerprint.tolist()).hex()

    def set_fingerprint(self, hex_digest: str) -> None:
        self.fingerprint.copy_(torch.tensor(list(bytes.fromhex(hex_digest)), dtype=torch.uint8))

    def _check_fitted(self) -> None:
        if not self.is_fitted:
            raise RuntimeError(
                "the condition coupler is not fitted: build the policy with the dataset "
                "(lerobot-train does) or load a checkpoint that holds one."
            )

    def features(self, image: Tensor | None, states: Sequence[Tensor]) -> Tensor:
        """Scaled ``E(o)`` (B, feature_dim) from the image block (B, image_dim) and state blocks
        (unscaled with ``block_scaling="none"``)."""
        blocks = []
        if self.image_dim > 0:
            if image is None or image.shape[-1] != self.image_dim:
                got = None if image is None else tuple(image.shape)
                raise ValueError(f"image block must be (B, {self.image_dim}), got {got}.")
            blocks.append((image.float() - self.pca_mean) @ self.pca_basis.T)
        if len(states) != len(self.state_dims):
            raise ValueError(f"expected {len(self.state_dims)} state blocks, got {len(states)}.")
        for s, d in zip(states, self.state_dims, strict=True):
            if s.shape[-1] != d:
                raise ValueError(f"state block must be (B, {d}), got {tuple(s.shape)}.")
            blocks.append(s.float())
        if self.block_scaling == "none":
            return torch.cat(blocks, dim=-1)
        return torch.cat([b * self.block_scale[i] for i, b in enumerate(blocks)], dim=-1)

    def assign(self, feats: Tensor) -> Tensor:
        """Index of the nearest centroid for each row of ``feats`` (requires num_clusters > 0)."""
        if self.num_clusters == 0:
            raise ValueError("assign() needs num_clusters > 0.")
        # Direct differences: exact and row-independent (a sample's cluster never depends on its batch).
        return ((feats[:, None, :] - self.centroids[None]) ** 2).sum(-1).argmin(-1)

    def forward(self, image: Tensor | None, states: Sequence[Tensor]) -> tuple[Tensor, Tensor | None]:
        """Conditions (B, feature_dim) and cluster indices (B,) (None when num_clusters = 0)."""
        self._check_fitted()
        feats = self.features(image, states)
        if self.num_clusters == 0:
            return feats, None
        idx = self.assign(feats)
        return self.centroids[idx], idx


def _randomized_pca(
    batches: BatchSource, n: int, d: int, k: int, n_iter: int, seed: int, desc: str, device: torch.device
) -> tuple[Tensor, Tensor, Tensor, float]:
    """Streaming randomized PCA by subspace iteration on the covariance (Halko, Martinsson & Tropp 2011,
    Alg. 4.4, with Rayleigh-Ritz on the right subspace).

    ``n_iter`` products ``(X - m)^T (X - m) V``, each ONE pass over the batches (a batch's share
    ``X_b^T (X_b V)`` needs only that batch), then one pass for the Ritz projection ``(X - m) V``:
    ``n_iter + 1`` passes, the first also collecting the mean. ``n_iter = 4`` spans the same subspace,
    ``(X^T X)^4 Omega``, as the two-sided scheme with 3 power iterations (8 passes). Holds (d, l) and
    (n, l) sketches only, l = k + 10. Returns mean (d,), basis (k, d), explained variances (k,), total
    variance.
    """
    l_ = min(k + 10, d, n)
    gen = torch.Generator().manual_seed(seed)
    v = torch.randn(d, l_, generator=gen).to(device)
    bar = tqdm(total=(n_iter + 1) * n, desc=desc, unit="sample", leave=False)
    shift: Tensor | None = None  # the first batch's mean: products are accumulated about it (float32 safety)
    sum_x = torch.zeros(d, dtype=torch.float64, device=device)
    sum_sq = 0.0

    def gram_pass(v_: Tensor, first: bool) -> Tensor:
        """(X - shift)^T (X - shift) V, folding the shift into the products (no centred batch copies)."""
        nonlocal shift, sum_sq, sum_x
        z = torch.zeros(d, v_.shape[1], device=device)
        for image, _ in batches():
            if shift is None:
                shift = image.mean(0)
            if first:
                sum_x += image.sum(0).double()
                flat = image.reshape(-1)
                sum_sq += float(torch.dot(flat, flat))
            y = image @ v_ - shift @ v_  # (X_b - shift) V
            z.addmm_(image.T, y).sub_(torch.outer(shift, y.sum(0)))  # (X_b - shift)^T y
            bar.update(image.shape[0])
        return z

    z = gram_pass(v, first=True)
    mean64 = sum_x / n
    mean = mean64.float()
    total_var = float((sum_sq - n * mean64.pow(2).sum()) / max(n - 1, 1))
    assert shift is not None
    delta = mean - shift  # (X - m)^T (X - m) = (X - s)^T (X - s) - n (m - s)(m - s)^T

    def covariance_times(z_: Tensor, v_: Tensor) -> Tensor:
        return z_ - n * torch.outer(delta, delta @ v_)

    v = torch.linalg.qr(covariance_times(z, v)).Q
    for _ in range(n_iter - 1):
        v = torch.linalg.qr(covariance_times(gram_pass(v, first=False), v)).Q
    ys = []
    for image, _ in batches():
        ys.append(image @ v)
        bar.update(image.shape[0])
    bar.close()
    y = torch.cat(ys) - mean @ v  # (X - m) V, (n, l)
    _, s, wt = torch.linalg.svd(y.double(), full_matrices=False)
    basis = (v.double() @ wt.T)[:, :k].T  # Ritz vectors, (k, d)
    var = (s[:k] ** 2 / max(n - 1, 1)).float()
    return mean, basis.float(), var, total_var


def _exact_pca(images: Tensor, k: int) -> tuple[Tensor, Tensor, Tensor, float]:
    """Full-SVD PCA of an in-memory (n, d) matrix (the reference the streaming path approximates)."""
    x = images.double()
    mean = x.mean(0)
    xc = x - mean
    n = x.shape[0]
    _, s, vt = torch.linalg.svd(xc, full_matrices=False)
    # Same sign convention as scikit-learn (svd_flip on V): the largest |entry| of each axis is positive.
    signs = torch.sign(vt[torch.arange(vt.shape[0]), vt.abs().argmax(1)])
    vt = vt * signs[:, None]
    var = s**2 / max(n - 1, 1)
    total = float(xc.pow(2).sum() / max(n - 1, 1))
    return mean.float(), vt[:k].float(), var[:k].float(), total


def fit_coupler(
    coupler: ConditionCoupler,
    batches: BatchSource,
    num_samples: int,
    seed: int = 0,
    in_memory_max_bytes: int = 1 << 30,
    pca_power_iterations: int = 4,
    kmeans_n_init: int = 3,
    progress: bool = True,
) -> FitReport:
    """Fit PCA (image block), block scales and k-means on the whole source, in place.

    ``batches()`` must yield the same samples in the same order on every call. When the image block of
    all samples fits in ``in_memory_max_bytes`` (float32) the PCA is exact (full SVD); otherwise it is a
    streaming randomized PCA that holds only small sketches.
    """
    n, d, k = num_samples, coupler.image_dim, coupler.pca_components
    # The fit runs where the batches are (a GPU when the source puts them there).
    first_image, first_states = next(iter(batches()))
    device = (first_image if first_image is not None else first_states[0]).device
    home = coupler.pca_mean.device
    coupler.to(device)
    try:
        return _fit(coupler, batches, n, d, k, seed, in_memory_max_bytes, pca_power_iterations, kmeans_n_init,
                    progress, device)  # fmt: skip
    finally:
        coupler.to(home)


def _fit(
    coupler: ConditionCoupler, batches: BatchSource, n: int, d: int, k: int, seed: int, in_memory_max_bytes: int,
    pca_power_iterations: int, kmeans_n_init: int, progress: bool, device: torch.device,
) -> FitReport:  # fmt: skip
    if coupler.num_clusters > n:
        raise ValueError(
            f"num_clusters={coupler.num_clusters} is larger than the {n} frames available to fit on."
        )
    if d > 0 and k > n:
        raise ValueError(f"pca_components={k} is larger than the {n} frames available to fit on.")
    disable = not progress
    method = "none"
    explained = 1.0
    if d > 0:
        if n * d * 4 <= in_memory_max_bytes:
            method = "exact"
            imgs = [
                im for im, _ in tqdm(batches(), desc="coupler: loading images", disable=disable, leave=False)
            ]
            mean, basis, var, total = _exact_pca(torch.cat(imgs), k)
            del imgs
        else:
            method = "randomized"
            mean, basis, var, total = _randomized_pca(
                batches, n, d, k, pca_power_iterations, seed, "coupler: streaming PCA", device
            )
        coupler.pca_mean.copy_(mean)
        coupler.pca_basis.copy_(basis)
        explained = float(var.sum()) / total if total > 0 else 1.0

    # One more pass: unscaled features of every sample (n x feature_dim is small), then block variances.
    coupler.block_scale.fill_(1.0)
    feats = torch.cat(
        [
            coupler.features(im, st)
            for im, st in tqdm(batches(), desc="coupler: projecting", disable=disable, leave=False)
        ]
    )
    if feats.shape[0] != n:
        raise ValueError(f"the batch source yielded {feats.shape[0]} samples, expected {n}.")
    sizes = ([k] if d > 0 else []) + coupler.state_dims
    scales, off = [], 0
    for size in sizes:
        block_var = float(feats[:, off : off + size].double().var(0, unbiased=True).sum()) if n > 1 else 0.0
        per_block = coupler.block_scaling == "per_block" and block_var > 1e-12
        scales.append(1.0 / math.sqrt(block_var) if per_block else 1.0)
        off += size
    coupler.block_scale.copy_(torch.tensor(scales))
    feats = (feats * torch.repeat_interleave(coupler.block_scale, torch.tensor(sizes, device=device))).cpu()

    inertia = 0.0
    if coupler.num_clusters > 0:
        km = KMeans(n_clusters=coupler.num_clusters, n_init=kmeans_n_init, random_state=seed)
        if progress:
            print(f"coupler: k-means with {coupler.num_clusters} clusters on {n} x {feats.shape[1]} features")
        km.fit(feats.double().numpy())
        coupler.centroids.copy_(torch.from_numpy(km.cluster_centers_).float())
        inertia = float(km.inertia_) / n
    coupler.fitted.fill_(True)
    return FitReport(n, d, k, explained, coupler.num_clusters, inertia, method, coupler.block_scaling)


# ------------------------------------------------------------------------------------------------
# Standalone files (the cache). Written atomically: a kill mid-write never leaves a loadable half file.


def atomic_save_tensors(tensors: dict[str, Tensor], path: Path, metadata: dict[str, str]) -> None:
    cpu = {k: v.contiguous().cpu() for k, v in tensors.items()}
    atomic_write(path, lambda tmp: save_file(cpu, tmp, metadata=metadata))


def save_coupler(coupler: ConditionCoupler, path: str | Path, fingerprint: str, info: dict) -> None:
    """Write the fitted coupler with its fingerprint (what dataset and config it was fit for)."""
    coupler._check_fitted()
    coupler.set_fingerprint(fingerprint)
    meta = {"fingerprint": fingerprint, "info": json.dumps(info, sort_keys=True, default=str)}
    atomic_save_tensors(dict(coupler.state_dict()), Path(path), meta)


def load_coupler(coupler: ConditionCoupler, path: str | Path, fingerprint: str) -> dict:
    """Load a coupler file into ``coupler``; a clear error if it is unreadable or fit for something else."""
    path = Path(path)
    try:
        from safetensors import safe_open

        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
        tensors = load_file(str(path))
    except (SafetensorError, OSError, ValueError) as e:
        raise CouplerFileError(f"cannot read coupler file {path}: {e}") from e
    found = meta.get("fingerprint")
    if found != fingerprint:
        raise CouplerFileError(
            f"coupler file {path} was fit for another dataset or config (fingerprint {found}, expected "
            f"{fingerprint}); delete it or point coupler_path elsewhere to refit."
        )
    own = coupler.state_dict()
    for key, t in own.items():
        if key not in tensors or tensors[key].shape != t.shape:
            got = None if key not in tensors else tuple(tensors[key].shape)
            raise CouplerFileError(
                f"coupler file {path}: tensor {key!r} is {got}, expected {tuple(t.shape)}."
            )
        if t.is_floating_point() and not torch.isfinite(tensors[key]).all():
            raise CouplerFileError(f"coupler file {path}: tensor {key!r} holds NaN or inf.")
    coupler.load_state_dict({k: tensors[k] for k in own})
    if not coupler.is_fitted:
        raise CouplerFileError(f"coupler file {path} holds an unfitted coupler.")
    return json.loads(meta.get("info", "{}"))
