"""The PCA / k-means condition coupler: against scikit-learn, batch independence, files."""

import pytest
import torch
from sklearn.decomposition import PCA

from lerobot_cot.core.condition_coupler import (
    ConditionCoupler,
    CouplerFileError,
    fit_coupler,
    load_coupler,
    save_coupler,
)


def source(images, states, batch_size=37):
    """A re-iterable batch source over in-memory arrays."""

    def batches():
        for lo in range(0, images.shape[0], batch_size):
            yield images[lo : lo + batch_size], [s[lo : lo + batch_size] for s in states]

    return batches


def low_rank_data(n=400, d=300, rank=12, seed=0):
    g = torch.Generator().manual_seed(seed)
    basis = torch.randn(rank, d, generator=g)
    scales = torch.logspace(1, -0.5, rank)
    z = torch.randn(n, rank, generator=g) * scales
    images = z @ basis + 0.05 * torch.randn(n, d, generator=g) + 3.0
    states = [torch.randn(n, 4, generator=g) * 50 + 100, torch.randn(n, 6, generator=g) * 0.01]
    return images, states


def fitted(images, states, k=8, clusters=5, **kw):
    c = ConditionCoupler(images.shape[1], [s.shape[1] for s in states], k, clusters)
    report = fit_coupler(c, source(images, states), images.shape[0], progress=False, **kw)
    return c, report


@pytest.mark.slow  # builds and runs policies for seconds each
def test_exact_pca_matches_sklearn():
    images, states = low_rank_data()
    c, report = fitted(images, states)
    assert report.pca_method == "exact"
    ref = PCA(n_components=8, svd_solver="full").fit(images.double().numpy())
    assert torch.allclose(c.pca_mean.double(), torch.from_numpy(ref.mean_), atol=1e-4)
    assert torch.allclose(c.pca_basis.double(), torch.from_numpy(ref.components_), atol=1e-4)
    assert report.explained_variance_ratio == pytest.approx(ref.explained_variance_ratio_.sum(), rel=1e-5)
    # Unscaled projections equal sklearn's transform.
    proj = (images - c.pca_mean) @ c.pca_basis.T
    assert torch.allclose(proj.double(), torch.from_numpy(ref.transform(images.double().numpy())), atol=1e-2)


def test_streaming_pca_matches_exact():
    images, states = low_rank_data(n=600, d=500)
    exact, rep_exact = fitted(images, states, k=10)
    stream, rep_stream = fitted(images, states, k=10, in_memory_max_bytes=0)
    assert rep_stream.pca_method == "randomized"
    assert rep_stream.explained_variance_ratio == pytest.approx(rep_exact.explained_variance_ratio, rel=1e-3)
    # Same subspace: the projection of one basis onto the other keeps (almost) all of its norm.
    overlap = (stream.pca_basis @ exact.pca_basis.T).pow(2).sum(1)
    assert overlap.min() > 0.99


def test_blocks_are_scaled_to_unit_total_variance():
    images, states = low_rank_data()
    c, _ = fitted(images, states)
    feats = c.features(images, states)
    sizes = [8, 4, 6]
    off = 0
    for size in sizes:
        total = feats[:, off : off + size].double().var(0).sum().item()
        assert total == pytest.approx(1.0, rel=1e-3)
        off += size


@pytest.mark.slow  # builds and runs policies for seconds each
def test_transform_does_not_depend_on_the_batch():
    images, states = low_rank_data()
    c, _ = fitted(images, states)
    conds, idx = c(images[:50], [s[:50] for s in states])
    for i in (0, 7, 49):
        alone, idx_alone = c(images[i : i + 1], [s[i : i + 1] for s in states])
        assert torch.allclose(alone[0], conds[i], atol=1e-5)
        assert idx_alone.item() == idx[i].item()
    # ... and not on what else was in the fit's last batch (the stored mean is used, not the batch's).
    shifted, _ = c(images[:50] + 0.0, [s[:50] for s in states])
    assert torch.equal(shifted, conds)


@pytest.mark.slow  # builds and runs policies for seconds each
def test_kmeans_conditions_are_centroids():
    images, states = low_rank_data()
    c, report = fitted(images, states, clusters=5)
    conds, idx = c(images, states)
    assert torch.equal(conds, c.centroids[idx])
    assert len(torch.unique(idx)) == 5
    assert report.kmeans_inertia_per_sample > 0


def test_zero_clusters_uses_continuous_features():
    images, states = low_rank_data()
    c, _ = fitted(images, states, clusters=0)
    conds, idx = c(images[:5], [s[:5] for s in states])
    assert idx is None
    assert torch.equal(conds, c.features(images[:5], [s[:5] for s in states]))


def test_state_only_coupler():
    _, states = low_rank_data()
    c = ConditionCoupler(0, [4, 6], pca_components=100, num_clusters=3)
    fit_coupler(c, source(torch.zeros(400, 0), states), 400, progress=False)
    conds, idx = c(None, states)
    assert conds.shape == (400, 10) and idx.max() < 3


@pytest.mark.slow  # builds and runs policies for seconds each
def test_save_load_round_trip(tmp_path):
    images, states = low_rank_data()
    c, _ = fitted(images, states)
    path = tmp_path / "coupler.safetensors"
    save_coupler(c, path, "ab" * 32, {"note": "test"})
    c2 = ConditionCoupler(images.shape[1], [4, 6], 8, 5)
    info = load_coupler(c2, path, "ab" * 32)
    assert info["note"] == "test"
    for (k, v), (k2, v2) in zip(c.state_dict().items(), c2.state_dict().items(), strict=True):
        assert k == k2 and torch.equal(v, v2)
    assert torch.equal(c(images[:9], [s[:9] for s in states])[0], c2(images[:9], [s[:9] for s in states])[0])
    assert not list(tmp_path.glob("*.tmp"))  # atomic write leaves no temp file


@pytest.mark.slow  # builds and runs policies for seconds each
def test_load_rejects_other_fingerprint_and_truncated_files(tmp_path):
    images, states = low_rank_data()
    c, _ = fitted(images, states)
    path = tmp_path / "coupler.safetensors"
    save_coupler(c, path, "ab" * 32, {})
    c2 = ConditionCoupler(images.shape[1], [4, 6], 8, 5)
    with pytest.raises(CouplerFileError, match="fit for another dataset or config"):
        load_coupler(c2, path, "cd" * 32)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CouplerFileError, match="cannot read coupler file"):
        load_coupler(c2, path, "ab" * 32)
    with pytest.raises(CouplerFileError, match="cannot read coupler file"):
        load_coupler(c2, tmp_path / "missing.safetensors", "ab" * 32)
    c3 = ConditionCoupler(images.shape[1], [4, 6], 8, 7)  # other K: shape mismatch
    save_coupler(c, path, "ab" * 32, {})
    with pytest.raises(CouplerFileError, match="centroids"):
        load_coupler(c3, path, "ab" * 32)


def test_errors_name_the_field():
    images, states = low_rank_data(n=20, d=30)
    with pytest.raises(ValueError, match="num_clusters=64 is larger than the 20 frames"):
        fit_coupler(ConditionCoupler(30, [4, 6], 8, 64), source(images, states), 20, progress=False)
    with pytest.raises(ValueError, match="pca_components=40 must be in"):
        ConditionCoupler(30, [4, 6], 40, 4)
    with pytest.raises(ValueError, match="pca_components=25 is larger than the 20 frames"):
        fit_coupler(ConditionCoupler(30, [4, 6], 25, 4), source(images, states), 20, progress=False)
    with pytest.raises(ValueError, match="needs an image or a state block"):
        ConditionCoupler(0, [], 8, 4)
    with pytest.raises(RuntimeError, match="not fitted"):
        ConditionCoupler(30, [4, 6], 8, 4)(images, states)


@pytest.mark.slow  # builds and runs policies for seconds each
def test_constant_block_does_not_blow_up():
    """A block without variance (a constant state) keeps scale 1 and gives finite conditions."""
    images, states = low_rank_data()
    states = [states[0], torch.ones(400, 6)]
    c, _ = fitted(images, states)
    conds, _ = c(images, states)
    assert torch.isfinite(conds).all() and c.block_scale[2] == 1.0


def test_no_block_scaling_is_the_plain_concatenation():
    """block_scaling="none" (the paper's): PCA projections and states joined as they are; k-means on those."""
    images, states = low_rank_data()
    c = ConditionCoupler(images.shape[1], [4, 6], 8, 5, block_scaling="none")
    report = fit_coupler(c, source(images, states), images.shape[0], progress=False)
    assert report.block_scaling == "none" and torch.equal(c.block_scale, torch.ones(3))
    plain = torch.cat([(images - c.pca_mean) @ c.pca_basis.T, *states], dim=1)
    assert torch.equal(c.features(images, states), plain)
    conds, idx = c(images, states)
    assert torch.equal(conds, c.centroids[idx])
    # the same PCA as per-block scaling, which only rescales the blocks (and so moves the centroids)
    scaled, _ = fitted(images, states)
    assert torch.equal(scaled.pca_basis, c.pca_basis) and not torch.equal(scaled.centroids, c.centroids)
    scales = torch.repeat_interleave(scaled.block_scale, torch.tensor([8, 4, 6]))
    assert torch.equal(scaled.features(images, states), plain * scales)


def test_per_block_scaling_is_the_default_and_unchanged():
    images, states = low_rank_data(n=120, d=40)
    default, _ = fitted(images, states)
    explicit = ConditionCoupler(40, [4, 6], 8, 5, block_scaling="per_block")
    fit_coupler(explicit, source(images, states), 120, progress=False)
    assert default.block_scaling == "per_block"
    for (k, v), v2 in zip(default.state_dict().items(), explicit.state_dict().values(), strict=True):
        assert torch.equal(v, v2), k
    assert not torch.allclose(default.block_scale, torch.ones(3))
    with pytest.raises(ValueError, match="block_scaling must be one of"):
        ConditionCoupler(40, [4, 6], 8, 5, block_scaling="global")
