"""LeRobot glue for the condition coupler: which features it sees, and fitting it on a dataset.

The coupler is fit once, before training, on every frame of the training dataset (the "dataset
preprocessing step"), cached per dataset and config, and stored in the policy checkpoint.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor
from tqdm.auto import tqdm

from lerobot_cot.core.condition_coupler import (
    ConditionCoupler,
    FitReport,
    fit_coupler,
    load_coupler,
    save_coupler,
)

from .configuration_cot import CotConfig

COUPLER_FILE = "cot_coupler.safetensors"
_FINGERPRINT_VERSION = 1


def make_coupler(config: CotConfig) -> ConditionCoupler:
    """An unfitted coupler shaped for ``config``'s input features."""
    state_dims = [config.n_obs_steps * config.input_features[k].shape[0] for k in config.coupler_state_keys]
    return ConditionCoupler(
        image_dim=config.coupler_image_dim,
        state_dims=state_dims,
        pca_components=config.pca_components,
        num_clusters=config.num_clusters,
        block_scaling=config.coupler_block_scaling,
    )


def coupler_blocks(batch: dict[str, Tensor], config: CotConfig) -> tuple[Tensor | None, list[Tensor]]:
    """The coupler's inputs from a *normalised* batch with observation history.

    Images ``(B, n_obs_steps, C, H, W)`` of every camera are flattened and joined (camera order of
    ``config.image_features``); each state ``(B, n_obs_steps, D)`` is flattened to its own block.
    The same function serves the fit and training, so both see identical features.
    """
    image = None
    if config.image_features:
        image = torch.cat([batch[k].flatten(1) for k in config.image_features], dim=1)
    return image, [batch[k].flatten(1) for k in config.coupler_state_keys]


def coupler_fingerprint(config: CotConfig, dataset_meta: Any) -> str:
    """Hash of what the fitted coupler depends on: the dataset's content summary and the settings."""
    stats = {
        k: {s: np.asarray(v).round(6).tolist() for s, v in d.items() if s in ("mean", "std", "min", "max")}
        for k, d in (dataset_meta.stats or {}).items()
        if k in config.input_features
    }
    payload = {
        "version": _FINGERPRINT_VERSION,
        "dataset": {
            "repo_id": dataset_meta.repo_id,
            "total_frames": int(dataset_meta.total_frames),
            "total_episodes": int(dataset_meta.total_episodes),
            "stats": stats,
        },
        "features": {
            k: [config.input_features[k].type.name, list(config.input_features[k].shape)]
            for k in [*config.image_features, *config.coupler_state_keys]
        },
        "normalization": {k: str(v) for k, v in sorted(config.normalization_mapping.items())},
        "n_obs_steps": config.n_obs_steps,
        "pca_components": config.pca_components,
        "num_clusters": config.num_clusters,
        "seed": config.coupler_seed,
    }
    if config.coupler_block_scaling != "per_block":
        # Only when not the default: the fingerprints of existing caches and checkpoints (all per_block)
        # stay valid, and a coupler fit with the other setting is another cache file and refused on load.
        payload["block_scaling"] = config.coupler_block_scaling
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()


def default_cache_dir() -> Path:
    from lerobot.utils.constants import HF_LEROBOT_HOME

    return Path(HF_LEROBOT_HOME) / "cot_couplers"


class DatasetFrames:
    """Every frame of a dataset held in memory once (images as uint8), served as batches of normalised
    samples with observation history, in dataset order: the batch source the coupler fit streams.

    History indices are clamped to the episode's first frame, as LeRobot pads ``delta_timestamps``.
    Batches are normalised on ``device`` (the fit's matrix work follows them there).
    """

    def __init__(
        self,
        frames: dict[str, Tensor],
        episode_index: Tensor,
        config: CotConfig,
        stats: dict,
        batch_size: int,
        device: str | torch.device = "cpu",
    ):
        from lerobot.processor import NormalizerProcessorStep

        self.config = config
        self.batch_size = batch_size
        self.device = torch.device(device)
        self.image_keys = list(config.image_features)
        keys = self.image_keys + config.coupler_state_keys
        missing = [k for k in keys if k not in frames]
        if missing:
            raise KeyError(f"the dataset has no {missing} (the policy's coupler needs {keys}).")
        self.frames = {k: frames[k] for k in keys}
        self.normalizer = NormalizerProcessorStep(
            features={k: config.input_features[k] for k in config.coupler_state_keys},
            norm_map=config.normalization_mapping,
            stats=stats,
            device=self.device,
        )
        # Images: uint8 -> normalised in one fused multiply-add per pixel, the same affine map as
        # NormalizerProcessorStep's MEAN_STD applied to x / 255 (a test checks they agree); on Push-T's
        # 25,650 x 55,296 history the step's separate ops would dominate the fit.
        self.image_affine: dict[str, tuple[Tensor, Tensor]] = {}
        for k in self.image_keys:
            mode = config.normalization_mapping.get("VISUAL")
            if getattr(mode, "value", mode) != "MEAN_STD":
                raise ValueError(
                    f"the coupler fit supports MEAN_STD image normalisation, got {mode} for {k}."
                )
            mean = torch.as_tensor(np.asarray(stats[k]["mean"]), dtype=torch.float32).reshape(-1, 1, 1)
            std = torch.as_tensor(np.asarray(stats[k]["std"]), dtype=torch.float32).reshape(-1, 1, 1)
            denom = std + self.normalizer.eps
            self.image_affine[k] = ((1 / (255 * denom)).to(self.device), (-mean / denom).to(self.device))
        n = episode_index.shape[0]
        new_ep = torch.ones(n, dtype=torch.bool)
        new_ep[1:] = episode_index[1:] != episode_index[:-1]
        first = torch.nonzero(new_ep).flatten()
        counts = torch.diff(torch.cat([first, torch.tensor([n])]))
        self.starts = torch.repeat_interleave(first, counts)  # first frame of each sample's episode
        self.num_samples = n

    @classmethod
    def from_dataset(
        cls, dataset: Any, config: CotConfig, stats: dict, batch_size: int, progress: bool = True,
        device: str | torch.device = "cpu",
    ) -> DatasetFrames:  # fmt: skip
        """Read every frame of a LeRobotDataset once (its own decoding, no observation history).

        A dataset whose cameras are stored as video is read episode by episode (:func:`read_by_episode`):
        LeRobot's per-item reading seeks in the video for every frame.
        """
        keys = list(config.image_features) + config.coupler_state_keys
        if any(k in dataset.meta.video_keys for k in config.image_features):
            frames, episode = read_by_episode(dataset, keys, progress)
        else:
            frames, episode = read_by_item(dataset, keys, batch_size, progress)
        return cls(frames, episode, config, stats, batch_size, device)

    def __call__(self) -> Iterator[tuple[Tensor | None, list[Tensor]]]:
        from lerobot.processor.converters import batch_to_transition, transition_to_batch

        offsets = torch.arange(1 - self.config.n_obs_steps, 1)
        for lo in range(0, self.num_samples, self.batch_size):
            idx = torch.arange(lo, min(lo + self.batch_size, self.num_samples))
            hist = torch.maximum(idx[:, None] + offsets[None], self.starts[idx][:, None])  # (b, n_obs)
            states = {k: self.frames[k][hist].to(self.device).float() for k in self.config.coupler_state_keys}
            batch = transition_to_batch(self.normalizer(batch_to_transition(states))) if states else {}
            for k in self.image_keys:
                scale, offset = self.image_affine[k]
                batch[k] = self.frames[k][hist].to(self.device).float().mul_(scale).add_(offset)
            yield coupler_blocks(batch, self.config)


def read_by_item(
    dataset: Any, keys: list[str], batch_size: int, progress: bool = True
) -> tuple[dict[str, Tensor], Tensor]:
    """Every frame of ``keys`` in dataset order through LeRobot's own item reading (cameras as uint8)."""
    n = len(dataset)
    frames: dict[str, Tensor] = {}
    episode = torch.empty(n, dtype=torch.long)
    # Decoding dominates on real datasets; worker processes only pay off beyond a few thousand frames.
    workers = 0 if n < 4096 else min(4, os.cpu_count() or 1)
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=workers)
    off = 0
    for item in tqdm(loader, desc="coupler: reading dataset frames", disable=not progress, leave=False):
        b = item["episode_index"].shape[0]
        for k in keys:
            v = item[k]
            if k in dataset.meta.camera_keys:  # float [0, 1] -> uint8: Push-T's 25,650 frames in 0.7 GB
                v = (v * 255).round().clamp(0, 255).to(torch.uint8)
            if k not in frames:
                frames[k] = torch.empty((n, *v.shape[1:]), dtype=v.dtype)
            frames[k][off : off + b] = v
        episode[off : off + b] = item["episode_index"]
        off += b
    return frames, episode


# frames decoded per call: one forward pass through the block, memory bounded on big cameras
VIDEO_BLOCK = 256


def read_by_episode(
    dataset: Any, keys: list[str], progress: bool = True, video_backend: str | None = None
) -> tuple[dict[str, Tensor], Tensor]:
    """Every frame of ``keys`` in dataset order, video cameras decoded sequentially per episode.

    Non-video columns come from the parquet rows in one read; each video camera is decoded with LeRobot's
    ``decode_video_frames`` (its default backend: torchcodec where it loads, else PyAV) in blocks of
    consecutive timestamps, so the decoder walks forward through each episode once instead of seeking per
    frame. Cameras come back as uint8 (C, H, W), as ``from_dataset`` keeps them.
    """
    from lerobot.datasets.video_utils import decode_video_frames
    from lerobot.utils.import_utils import get_safe_default_video_backend

    meta = dataset.meta
    if getattr(dataset, "episodes", None) is not None:
        raise ValueError("the coupler is fit on the whole dataset (dataset.episodes=None)")
    video = [k for k in keys if k in meta.video_keys]
    stored_images = [k for k in keys if k in meta.camera_keys and k not in video]
    columns = [k for k in keys if k not in meta.camera_keys]
    hf = dataset.hf_dataset
    rows = hf.with_format("numpy", columns=[*columns, "episode_index", "timestamp"])[:]
    episode = torch.from_numpy(np.asarray(rows["episode_index"], dtype=np.int64))
    frames: dict[str, Tensor] = {k: torch.from_numpy(np.asarray(rows[k])) for k in columns}
    n = episode.shape[0]
    for k in stored_images:  # a camera stored as frames beside a video one: LeRobot's own row decoding
        frames[k] = torch.cat([
            (torch.stack(hf[lo : lo + VIDEO_BLOCK][k]) * 255).round().clamp(0, 255).to(torch.uint8)
            for lo in range(0, n, VIDEO_BLOCK)
        ])  # fmt: skip
    backend = video_backend or get_safe_default_video_backend()
    logging.info("COT: reading %s from video episode by episode (backend %s)", video, backend)
    timestamps = np.asarray(rows["timestamp"], dtype=np.float64)
    bounds = torch.nonzero(torch.diff(episode, prepend=episode[:1] - 1)).flatten().tolist() + [n]
    bar = tqdm(total=n * len(video), desc=f"coupler: decoding video episodes ({backend})", disable=not progress,
               leave=False)  # fmt: skip
    for k in video:
        blocks = []
        for lo, hi in zip(bounds[:-1], bounds[1:], strict=True):
            ep = int(episode[lo])
            offset = float(meta.episodes[ep][f"videos/{k}/from_timestamp"])
            path = Path(dataset.root) / meta.get_video_file_path(ep, k)
            for b in range(lo, hi, VIDEO_BLOCK):
                ts = (timestamps[b : min(b + VIDEO_BLOCK, hi)] + offset).tolist()
                blocks.append(decode_video_frames(path, ts, dataset.tolerance_s, backend, return_uint8=True))
                bar.update(len(ts))
        frames[k] = torch.cat(blocks)
    bar.close()
    return frames, episode


def fit_coupler_on_dataset(
    coupler: ConditionCoupler, config: CotConfig, dataset_meta: Any, progress: bool = True
) -> FitReport:
    """Read every frame of the dataset behind ``dataset_meta`` and fit ``coupler`` on it."""
    from lerobot.datasets import LeRobotDataset

    dataset = LeRobotDataset(dataset_meta.repo_id, root=dataset_meta.root)
    # The fit's matrix work runs where the policy will (a GPU when there is one); frames stay on the CPU.
    device = config.device if config.device and torch.device(config.device).type != "mps" else "cpu"
    frames = DatasetFrames.from_dataset(
        dataset, config, dataset_meta.stats, config.coupler_batch_size, progress, device=device
    )
    return fit_coupler(
        coupler,
        frames,
        frames.num_samples,
        seed=config.coupler_seed,
        in_memory_max_bytes=config.coupler_in_memory_max_mb << 20,
        progress=progress,
    )


def prepare_coupler(coupler: ConditionCoupler, config: CotConfig, dataset_meta: Any) -> Path:
    """Load the coupler from ``config.coupler_path`` or the cache, or fit it and fill the cache.

    Under torch.distributed only rank 0 fits; the other ranks wait and load its file.
    Returns the coupler file used.
    """
    fingerprint = coupler_fingerprint(config, dataset_meta)
    if config.coupler_path:
        load_coupler(coupler, config.coupler_path, fingerprint)
        coupler.set_fingerprint(fingerprint)
        logging.info("COT: loaded condition coupler from %s", config.coupler_path)
        return Path(config.coupler_path)
    cache_dir = Path(config.coupler_cache_dir) if config.coupler_cache_dir else default_cache_dir()
    path = cache_dir / f"{fingerprint[:32]}.safetensors"
    dist = torch.distributed.is_available() and torch.distributed.is_initialized()
    rank = torch.distributed.get_rank() if dist else 0
    if rank == 0 and not path.exists():
        logging.info(
            "COT: fitting the condition coupler on %s (%d frames)",
            dataset_meta.repo_id,
            dataset_meta.total_frames,
        )
        # the fit must not move the global RNGs: a run that fits and one that loads the cached file
        # then initialise the network and draw their noise identically
        np_state = np.random.get_state()
        with torch.random.fork_rng(devices=[]):
            report = fit_coupler_on_dataset(coupler, config, dataset_meta)
        np.random.set_state(np_state)
        logging.info("COT: coupler fit %s", report)
        save_coupler(coupler, path, fingerprint, {"dataset": dataset_meta.repo_id, **report.__dict__})
    if dist:
        torch.distributed.barrier()
    load_coupler(coupler, path, fingerprint)
    coupler.set_fingerprint(fingerprint)
    logging.info("COT: condition coupler from %s", path)
    if dist:  # every rank says so (LeRobot silences the INFO log of the other ranks)
        print(f"COT: rank {rank} uses the condition coupler {path}", flush=True)
    return path
