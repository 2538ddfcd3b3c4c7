"""Pre/post-processors of the COT policy: LeRobot's own steps, as Diffusion Policy uses them.

Pre: rename -> add batch dim -> to device -> normalise (MEAN_STD images, MIN_MAX state, environment
state and actions). Post: un-normalise actions -> to CPU.
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline, make_default_pre_post_processors

from .configuration_cot import CotConfig


def make_cot_pre_post_processors(
    config: CotConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """The processor pair LeRobot's factory resolves for ``--policy.type=cot``."""
    return make_default_pre_post_processors(config, dataset_stats)
