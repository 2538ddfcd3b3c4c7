"""COT Policy: a flow-matching action-chunk policy whose training pairs noise and actions by
conditional optimal transport (Sochopoulos et al., 2025).

The network is Diffusion Policy's, reused from LeRobot: ``DiffusionRgbEncoder`` (ResNet + spatial
softmax) per camera and ``DiffusionConditionalUnet1d`` (1-D U-Net with FiLM) as the velocity field
``v(t, x | o)``. The policy class is thin; :class:`CotModel` holds the network.
"""

import atexit
import copy
import functools
import logging
import os
import tempfile
import warnings
import weakref
from collections import deque
from pathlib import Path
from typing import Any

import einops
import torch
from huggingface_hub.constants import CONFIG_NAME, SAFETENSORS_SINGLE_FILE
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.diffusion.modeling_diffusion import (
    DiffusionConditionalUnet1d,
    DiffusionRgbEncoder,
    DiffusionSinusoidalPosEmb,
)
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.policies.utils import populate_queues
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE
from lerobot.utils.device_utils import resolve_safetensors_device
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file, save_model
from torch import Tensor, nn

from lerobot_cot.core.coupling import couple
from lerobot_cot.core.io import atomic_write, read_eval_metrics
from lerobot_cot.core.objectives import objective_loss, sampling_step
from lerobot_cot.core.pool import CouplingPool
from lerobot_cot.core.solvers import integrate
from lerobot_cot.core.teacher import teacher_endpoints

from .adaflow import VarianceHead, adaflow_forward, adaflow_sample, load_missing_head
from .configuration_cot import CotConfig
from .coupler_data import coupler_blocks, coupler_fingerprint, make_coupler, prepare_coupler
from .rtc import PrefixGuidance, check_rtc_config, executed_window
from .teacher import load_teacher, same_random_crop


def diffusion_module_config(config: CotConfig) -> DiffusionConfig:
    """The DiffusionConfig that LeRobot's U-Net and image encoder read their sizes from."""
    return DiffusionConfig(
        input_features=config.input_features,
        output_features=config.output_features,
        device=config.device,
        n_obs_steps=config.n_obs_steps,
        horizon=config.horizon,
        n_action_steps=config.n_action_steps,
        vision_backbone=config.vision_backbone,
        pretrained_backbone_weights=config.pretrained_backbone_weights,
        use_group_norm=config.use_group_norm,
        crop_shape=tuple(config.crop_shape) if config.crop_shape is not None else None,
        crop_is_random=config.crop_is_random,
        spatial_softmax_num_keypoints=config.spatial_softmax_num_keypoints,
        use_separate_rgb_encoder_per_camera=config.use_separate_rgb_encoder_per_camera,
        down_dims=tuple(config.down_dims),
        kernel_size=config.kernel_size,
        n_groups=config.n_groups,
        diffusion_step_embed_dim=config.time_embed_dim,
        use_film_scale_modulation=config.use_film_scale_modulation,
    )


class CotModel(nn.Module):
    """Observation encoder + velocity U-Net. ``encode`` runs once per chunk, ``velocity`` per NFE."""

    def __init__(self, config: CotConfig):
        super().__init__()
        self.config = config
        dcfg = diffusion_module_config(config)
        cond_dim = 0
        if config.robot_state_feature is not None:
            cond_dim += config.robot_state_feature.shape[0]
        self.rgb_encoder: nn.Module | None = None
        if config.image_features:
            n_cam = len(config.image_features)
            if config.use_separate_rgb_encoder_per_camera:
                self.rgb_encoder = nn.ModuleList(DiffusionRgbEncoder(dcfg) for _ in range(n_cam))
                cond_dim += self.rgb_encoder[0].feature_dim * n_cam
            else:
                self.rgb_encoder = DiffusionRgbEncoder(dcfg)
                cond_dim += self.rgb_encoder.feature_dim * n_cam
        if config.env_state_feature is not None:
            cond_dim += config.env_state_feature.shape[0]
        # objective != "flow": the second time input s (a step length), embedded as LeRobot's U-Net embeds
        # t and joined to the FiLM conditioning (MP1 adds it to t's embedding; a concatenation feeds the
        # same FiLM layers and keeps LeRobot's U-Net as it is). Flow checkpoints have no such module.
        self.step_encoder: nn.Module | None = None
        extra = 0
        if config.objective != "flow":
            d = config.time_embed_dim
            self.step_encoder = nn.Sequential(
                DiffusionSinusoidalPosEmb(d), nn.Linear(d, d * 4), nn.Mish(), nn.Linear(d * 4, d)
            )
            extra = d
        self.unet = DiffusionConditionalUnet1d(dcfg, global_cond_dim=cond_dim * config.n_obs_steps + extra)

    def encode(self, batch: dict[str, Tensor]) -> Tensor:
        """Global conditioning (B, cond_dim * n_obs_steps) from observations with history."""
        feats = []
        if self.config.robot_state_feature is not None:
            feats.append(batch[OBS_STATE])
        if self.config.image_features:
            images = torch.stack([batch[k] for k in self.config.image_features], dim=2)  # (B, S, N, C, H, W)
            b, s = images.shape[:2]
            if self.config.use_separate_rgb_encoder_per_camera:
                per_cam = einops.rearrange(images, "b s n ... -> n (b s) ...")
                out = torch.cat([enc(x) for enc, x in zip(self.rgb_encoder, per_cam, strict=True)])
                feats.append(einops.rearrange(out, "(n b s) d -> b s (n d)", b=b, s=s))
            else:
                out = self.rgb_encoder(einops.rearrange(images, "b s n ... -> (b s n) ..."))
                feats.append(einops.rearrange(out, "(b s n) d -> b s (n d)", b=b, s=s))
        if self.config.env_state_feature is not None:
            feats.append(batch[OBS_ENV_STATE])
        return torch.cat(feats, dim=-1).flatten(1)

    def velocity(self, t: Tensor, x: Tensor, global_cond: Tensor, s: Tensor | None = None) -> Tensor:
        """``v(t, x | o)`` for flow times ``t`` (B,) in [0, 1] and chunks ``x`` (B, horizon, action_dim).

        ``s`` (B,): the second time input of ``objective`` shortcut / meanflow (the step length whose
        average velocity is asked for); required by those, refused by ``flow``.
        """
        return self.unet_call(t, x, self.conditioning(global_cond, s))

    def conditioning(self, global_cond: Tensor, s: Tensor | None) -> Tensor:
        """The U-Net's FiLM conditioning: the observation's, joined to the embedding of ``s`` when the
        objective has a second time input. A sampler's ``s`` is fixed per chunk, so it computes this once."""
        if (s is None) != (self.step_encoder is None):
            raise ValueError(
                f"objective={self.config.objective!r}: the second time input s must be "
                f"{'given' if s is None else 'None'}."
            )
        if s is None:
            return global_cond
        # scaled as t is: the sinusoidal frequencies were made for integer diffusion steps
        return torch.cat([global_cond, self.step_encoder(s * self.config.time_scale)], dim=-1)

    def unet_call(self, t: Tensor, x: Tensor, cond: Tensor) -> Tensor:
        """One network evaluation on a finished conditioning (:meth:`conditioning`)."""
        unet = self.unet
        if self.config.compile_unet and not self.training:
            # kept outside the module tree, so state_dict keys and checkpoints are unchanged
            if self.__dict__.get("_compiled_unet") is None:
                self.__dict__["_compiled_unet"] = torch.compile(self.unet, dynamic=False)
            unet = self.__dict__["_compiled_unet"]
        return unet(x, t * self.config.time_scale, global_cond=cond)

    def sample(
        self,
        global_cond: Tensor,
        noise: Tensor | None = None,
        generator: torch.Generator | None = None,
        guidance: Any | None = None,
    ) -> tuple[Tensor, int | float]:
        """Integrate the flow from noise to a (normalised) action chunk; returns it and the NFE used
        (``solver="adaflow"``: the mean over the batch of each sample's own count, a float).

        ``guidance`` (a :class:`~lerobot_cot.policy.rtc.PrefixGuidance` factory: velocity fn -> velocity
        fn) steers the sample towards a frozen prefix (Real-Time Chunking).
        """
        cfg = self.config
        if noise is None:
            shape = (global_cond.shape[0], cfg.horizon, cfg.action_feature.shape[0])
            noise = torch.randn(
                shape, device=global_cond.device, dtype=global_cond.dtype, generator=generator
            )
        if cfg.solver == "adaflow":  # per-sample Euler steps sized by the policy's head (policy/adaflow.py)
            x, per_sample = adaflow_sample(self, self.__dict__.get("variance_head"), global_cond, noise)
            return (x.clamp(-1, 1) if cfg.clip_actions else x), per_sample.double().mean().item()
        velocity = self.sampling_velocity(global_cond)
        if guidance is not None:
            velocity = guidance(velocity)
        x, nfe = integrate(
            velocity,
            noise,
            solver=cfg.solver,
            num_inference_steps=cfg.num_inference_steps,
            atol=cfg.ode_atol,
            rtol=cfg.ode_rtol,
            max_nfe=cfg.ode_max_nfe,
        )
        return (x.clamp(-1, 1) if cfg.clip_actions else x), nfe


    def sampling_velocity(self, global_cond: Tensor) -> Any:
        """``v(t, x)`` of the configured sampler for observations ``global_cond`` (B, ...): the objective's
        second time input, when it has one, fixed for the chunk and embedded once, not per evaluation."""
        cfg = self.config
        s_value = sampling_step(cfg.objective, cfg.solver, cfg.num_inference_steps, cfg.shortcut_finest_steps)
        s = None if s_value is None else global_cond.new_full((global_cond.shape[0],), s_value)
        cond = self.conditioning(global_cond, s)
        return lambda t, x: self.unet_call(t, x, cond)


def network_fn(model: CotModel, global_cond: Tensor) -> Any:
    """The network as core/objectives calls it, ``f(x, t, s)``; ``x`` of n rows is the batch's first n."""

    def f(x: Tensor, t: Tensor, s: Tensor | None) -> Tensor:
        return model.velocity(t, x, global_cond[: x.shape[0]], s)

    return f


def ema_target_fn(ema: CotModel, batch: dict[str, Tensor]) -> Any:
    """The shortcut targets' network ``f(x, t, s)`` on the EMA weights, as the official code makes them
    (``train=False``): the EMA copy in eval mode, without gradient, encoding only the rows asked for (the
    objective's target rows are the batch's first ones) once."""
    encoded: dict[int, Tensor] = {}

    def f(x: Tensor, t: Tensor, s: Tensor | None) -> Tensor:
        n = x.shape[0]
        was_training = ema.training
        ema.eval()
        try:
            with torch.no_grad():
                if n not in encoded:
                    encoded[n] = ema.encode({k: v[:n] for k, v in batch.items() if k.startswith("observation.")})
                return ema.velocity(t, x, encoded[n], s)
        finally:
            ema.train(was_training)

    return f


def ema_decay(config: CotConfig, num_updates: int) -> float:
    """Decay applied at the ``num_updates``-th EMA update (1-based), exactly as Diffusion Policy's
    ``EMAModel`` (``update_after_step=0``): its step counter starts at 0 and it subtracts one more, so the
    first two updates copy the weights (decay 0) and the power-law warm-up starts at the third."""
    step = num_updates - 2
    if step <= 0:
        return 0.0
    value = 1 - (1 + step / config.ema_inv_gamma) ** -config.ema_power
    return max(config.ema_min_decay, min(value, config.ema_max_decay))


class CotPolicy(PreTrainedPolicy):
    """COT Policy for LeRobot (``--policy.type=cot``)."""

    config_class = CotConfig
    name = "cot"

    def __init__(self, config: CotConfig, dataset_meta: Any | None = None, **kwargs: Any):
        """
        Args:
            config: The policy configuration; its input/output features must be set.
            dataset_meta: LeRobot dataset metadata. When given (lerobot-train does) and no pretrained
                checkpoint is being loaded, the condition coupler is loaded from the cache or fit on
                that dataset. Without it the coupler stays unfitted until weights are loaded.
            dataset_stats: (a keyword, as LeRobot's ``make_policy`` passes it; default ``dataset_meta.stats``)
                the stats the student is normalised with, which a ``coupling="teacher"`` teacher's saved
                normaliser must hold.
        """
        super().__init__(config)
        config.validate_features()
        self.config = config
        self.model = CotModel(config)
        self.ema_model: CotModel | None = None
        if config.use_ema:
            self.ema_model = copy.deepcopy(self.model).requires_grad_(False)
            # one config for both: sampler settings changed on policy.config must reach the EMA copy
            self.ema_model.config = self.config
        self.variance_head: VarianceHead | None = None
        if config.adaflow:  # AdaFlow baseline: the flow is frozen, only the variance head trains
            self.model.requires_grad_(False)
            self.variance_head = VarianceHead(config.down_dims[-1], config.adaflow_hidden_dim)
        for m in (self.model, self.ema_model):
            if m is not None:  # a reference outside the module tree: one head, keys `variance_head.*`
                m.__dict__["variance_head"] = self.variance_head
        self.coupler = make_coupler(config) if config.coupling == "cot" else None
        self.register_buffer("num_updates", torch.zeros((), dtype=torch.long))
        # coupling_pool > 1: the batches being pooled (not a buffer: never checkpointed, see core/pool.py)
        self._coupling_pool = CouplingPool(config.coupling_pool) if config.coupling_pool > 1 else None
        self.last_nfe: int | float | None = None
        self._nfe_total: list | None = None  # [sum, chunks] of a variable-NFE solver (see mean_nfe)
        loading = kwargs.get("_loading_pretrained", False) or bool(config.pretrained_path)
        if config.adaflow and dataset_meta is not None and not loading:
            raise ValueError(
                "`adaflow`=true trains AdaFlow's variance head on an already trained flow, which stays "
                "frozen; start from a checkpoint: --policy.path=<run>/checkpoints/last/pretrained_model."
            )
        if self.coupler is not None and dataset_meta is not None and not loading:
            prepare_coupler(self.coupler, config, dataset_meta)
        # coupling="teacher": the frozen teacher, outside the module tree (never saved, never optimised).
        # A fresh training run loads it here (so a bad teacher fails before training) and by default starts
        # from its weights; a resumed run loads it at its first training batch; evaluation never does.
        self.__dict__["_teacher"] = None
        if config.teacher_state_noise > 0 and config.robot_state_feature is None and config.env_state_feature is None:
            raise ValueError("`teacher_state_noise` perturbs state observations, and this policy has none "
                             "(observation.state or observation.environment_state); set it to 0.")  # fmt: skip
        stats = kwargs.get("dataset_stats")
        self.__dict__["_dataset_stats"] = stats if stats is not None else getattr(dataset_meta, "stats", None)
        if config.coupling == "teacher" and dataset_meta is not None and not loading:
            teacher = self.teacher()
            if config.teacher_init:
                self._init_from_teacher(teacher)
        self._queues: dict[str, deque] = {}
        self.reset()
        self.init_rtc_processor()

    # ---- Real-Time Chunking (lerobot-rollout --inference.type=rtc) ------------------------------

    def supports_rtc(self) -> bool:
        """LeRobot's RTC engine asks this; ``init_rtc_processor`` checks the settings it then gives."""
        return True

    def init_rtc_processor(self) -> None:
        """Check ``config.rtc_config`` (lerobot-rollout sets it, then calls this) and note whether RTC is on."""
        check_rtc_config(self.config)
        rtc = self.config.rtc_config
        self.rtc_enabled = rtc is not None and rtc.enabled

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path: Any, *, dataset_meta: Any | None = None, **kwargs: Any):
        """Load a checkpoint. With ``dataset_meta`` (lerobot-train's ``--resume`` / ``--policy.path``), the
        stored coupler must have been fit on that dataset with these settings; it is never refit
        silently (``refit_coupler=true`` fits a new one, e.g. to fine-tune on other data)."""
        policy = super().from_pretrained(
            pretrained_name_or_path, dataset_meta=dataset_meta, _loading_pretrained=True, **kwargs
        )
        coupler = policy.coupler
        if coupler is None or dataset_meta is None:
            return policy
        expected = coupler_fingerprint(policy.config, dataset_meta)
        if policy.config.refit_coupler or (not coupler.is_fitted and policy.config.coupler_path):
            prepare_coupler(coupler, policy.config, dataset_meta)
        elif not coupler.is_fitted:
            raise ValueError(
                f"checkpoint {pretrained_name_or_path} holds no fitted condition coupler (it was trained with "
                f"coupling != 'cot'?); pass --policy.refit_coupler=true to fit one on {dataset_meta.repo_id}."
            )
        elif coupler.fingerprint_hex != expected:
            raise ValueError(
                f"the condition coupler in checkpoint {pretrained_name_or_path} was fit on another dataset or "
                f"with other coupler settings than {dataset_meta.repo_id} with this config (fingerprint "
                f"{coupler.fingerprint_hex[:16]}..., expected {expected[:16]}...); pass "
                "--policy.refit_coupler=true to fit a new one."
            )
        return policy

    def _save_pretrained(self, save_directory: Path, state_dict: dict[str, Tensor] | None = None) -> None:
        """config.json and model.safetensors, each written to a temp file and renamed into place, so a
        kill mid-write never leaves a half file under the name that loads.

        ``state_dict`` is LeRobot 0.6.1's FSDP path (gathered by its trainer, passed on the main process).
        LeRobot 0.6.2 calls this on every rank with no ``state_dict``: as its own base class does, a sharded
        model is gathered here (a collective, so every rank takes part) and only the main rank writes.
        """
        save_directory = Path(save_directory)
        if state_dict is None:
            gathered = _gather_for_save(self)
            if gathered is _NOT_MAIN_RANK:
                return
            state_dict = gathered
        with tempfile.TemporaryDirectory(dir=save_directory, prefix=".tmp_config_") as tmp:
            # LeRobot's writer names the file itself: write it in a temp folder beside the target, then
            # rename it into place (atomic on one filesystem)
            self.config._save_pretrained(Path(tmp))
            os.replace(Path(tmp) / CONFIG_NAME, save_directory / CONFIG_NAME)
        if state_dict is None:
            atomic_write(save_directory / SAFETENSORS_SINGLE_FILE, lambda dst: save_model(self, dst))
        else:
            tensors = {k: v.contiguous() for k, v in state_dict.items()}
            atomic_write(save_directory / SAFETENSORS_SINGLE_FILE, lambda dst: save_file(tensors, dst))

    def drop_queued_actions(self) -> None:
        """Forget the actions queued from the last chunk (the next ``select_action`` samples a new one).

        LeRobot 0.6.2's rollout calls this when the task changes; the observation history is kept.
        """
        self._queues[ACTION].clear()

    @classmethod
    def _load_as_safetensor(
        cls, model: "CotPolicy", model_file: str, map_location: str, strict: bool
    ) -> "CotPolicy":
        """Load weights; any unreadable file, mismatch with the config, or non-finite tensor is an error
        naming the file (LeRobot's default only logs missing keys, which would leave a silently wrong
        policy)."""
        try:
            tensors = load_file(model_file, device=resolve_safetensors_device(map_location))
        except (SafetensorError, OSError) as e:
            raise ValueError(f"cannot read checkpoint file {model_file}: {e}") from e
        own = model.state_dict()
        missing = load_missing_head(model, sorted(set(own) - set(tensors)))  # adaflow: a fresh head
        unexpected = sorted(set(tensors) - set(own))
        shapes = [f"{k}: {tuple(tensors[k].shape)} in file, {tuple(own[k].shape)} here"
                  for k in own if k in tensors and tensors[k].shape != own[k].shape]  # fmt: skip
        if missing or unexpected or shapes:
            raise ValueError(
                f"checkpoint file {model_file} does not match this config (was it trained with other "
                f"network, feature or coupler settings?): missing {missing[:4]}, unexpected {unexpected[:4]}, "
                f"shape mismatch {shapes[:4]}"
            )
        bad = [k for k, t in tensors.items() if t.is_floating_point() and not torch.isfinite(t).all()]
        if bad:
            raise ValueError(f"checkpoint file {model_file} holds NaN or inf in {bad[:4]}")
        # not strict only when load_missing_head let a whole head be missing (it keeps its fresh init)
        model.load_state_dict(tensors, strict=set(own) <= set(tensors))
        return model

    def generate_model_card(
        self,
        dataset_repo_id: str,
        model_type: str,
        license: str | None,
        tags: list[str] | None,
        cfg: Any | None = None,
        dataset_meta: Any | None = None,
    ) -> Any:
        """LeRobot's card with the ``cot`` tags, the pairing and sampling settings, and the eval metrics
        when the run's output folder holds an ``eval_info.json`` (from ``lerobot-eval
        --output_dir=<train output_dir>``) or an ``nfe_sweep.json``.

        LeRobot 0.6.1 builds the card through this method; 0.6.2 builds it with
        ``lerobot.common.train_utils.generate_model_card`` (no policy involved), which this module wraps
        so that ``cot`` cards get the same section (:func:`install_model_card_section`).
        """
        if _POLICY_BUILDS_CARD:
            tags = sorted(set(tags or []) | set(CARD_TAGS))
            card = super().generate_model_card(dataset_repo_id, model_type, license, tags, cfg, dataset_meta)
            return add_card_section(card, self.config, cfg)
        from lerobot.common import train_utils

        return train_utils.generate_model_card(self.config, cfg=cfg, dataset_meta=dataset_meta)

    # ---- LeRobot hooks ---------------------------------------------------------------------------

    def get_optim_params(self) -> Any:
        if self.config.adaflow:  # the flow is frozen: the optimizer sees the variance head only
            return self.variance_head.parameters()
        return self.model.parameters()

    def train(self, mode: bool = True) -> "CotPolicy":
        """``nn.Module.train``; with ``adaflow=true`` the frozen flow stays in eval mode (centred crops, no
        norm-statistics updates), so the head learns on the features it sees when sampling."""
        super().train(mode)
        if self.config.adaflow:
            self.model.eval()
            if self.ema_model is not None:
                self.ema_model.eval()
        return self

    def reset(self) -> None:
        """Clear the observation and action queues; call on env.reset()."""
        n = self.config.n_obs_steps
        self._queues = {ACTION: deque(maxlen=self.config.n_action_steps)}
        for key in self._obs_keys():
            self._queues[key] = deque(maxlen=n)

    @torch.no_grad()
    def update(self) -> None:
        """Called by lerobot-train after each optimizer step: advance the EMA of the weights."""
        if self.config.adaflow:  # only the head moved: the flow, its EMA and its step count stay as loaded
            self.variance_head.num_updates += 1
            return
        self.num_updates += 1
        if self.ema_model is None:
            return
        decay = ema_decay(self.config, int(self.num_updates))
        ema_p = list(self.ema_model.parameters())
        p = [q.detach() for q in self.model.parameters()]
        torch._foreach_lerp_(ema_p, p, 1.0 - decay)
        for eb, b in zip(self.ema_model.buffers(), self.model.buffers(), strict=True):
            eb.copy_(b)

    @property
    def inference_model(self) -> CotModel:
        return self.ema_model if self.ema_model is not None else self.model

    # ---- helpers ---------------------------------------------------------------------------------

    def _obs_keys(self) -> list[str]:
        keys = list(self.config.image_features)
        if self.config.robot_state_feature is not None:
            keys.append(OBS_STATE)
        if self.config.env_state_feature is not None:
            keys.append(OBS_ENV_STATE)
        return keys

    def _with_history(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """Observation tensors as (B, n_obs_steps, ...) and shape-checked."""
        out = dict(batch)
        for key in self._obs_keys():
            if key not in batch:
                raise KeyError(
                    f"observation {key!r} is missing from the batch (the policy expects {self._obs_keys()})."
                )
            ft = self.config.input_features[key]
            x = batch[key]
            if x.ndim == len(ft.shape) + 1:
                x = x.unsqueeze(1).expand(-1, self.config.n_obs_steps, *ft.shape)
            if (
                x.ndim != len(ft.shape) + 2
                or tuple(x.shape[2:]) != tuple(ft.shape)
                or (x.shape[1] != self.config.n_obs_steps)
            ):
                raise ValueError(
                    f"observation {key!r} has shape {tuple(x.shape)}; expected (B, {self.config.n_obs_steps}, "
                    f"{', '.join(map(str, ft.shape))}) or (B, {', '.join(map(str, ft.shape))})."
                )
            out[key] = x
        return out

    def _check_finite(self, batch: dict[str, Tensor]) -> None:
        keys = [k for k in (*self._obs_keys(), ACTION) if k in batch and batch[k].is_floating_point()]
        ok = torch.stack([torch.isfinite(batch[k]).all() for k in keys])
        if not bool(ok.all()):
            bad = [k for k, good in zip(keys, ok.tolist(), strict=True) if not good]
            raise ValueError(
                f"non-finite values (NaN or inf) in batch features {bad} at update {int(self.num_updates)}; "
                "check the dataset and its normalisation stats."
            )

    # ---- training --------------------------------------------------------------------------------

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict[str, float]]:
        """Flow-matching loss on a normalised training batch.

        ``reduction="none"`` returns per-sample losses (B,) (LeRobot's sample weighting uses them).
        The dict holds coupling statistics for lerobot-train's log line: ``gamma``, the mean pairing
        cost before / after the coupling (``cost_before``, ``cost_after``), their action-only parts,
        and ``clusters`` (distinct condition clusters in the batch).

        With ``coupling_pool`` = P > 1 in training mode, the batch joins a pool of P and the loss is on
        B pairs of an earlier, complete pool (core/pool.py); the statistics are then the pool's, and
        ``pooled`` is 1 (0 while the first pool fills and the batch is coupled alone).
        """
        if self.training:
            keep_process_group_until_exit()  # under torchrun (see there); a no-op in one process
        batch = self._with_history(batch)
        if ACTION not in batch:
            raise KeyError("training batch has no 'action'.")
        self._check_finite(batch)
        if self.config.adaflow:  # the variance head's NLL, the flow frozen (policy/adaflow.py)
            return adaflow_forward(self, batch, reduction=reduction)
        cfg = self.config
        if cfg.coupling == "cot" and (self.coupler is None or not self.coupler.is_fitted):
            raise RuntimeError(
                "coupling='cot' needs a fitted condition coupler, and this policy has none: construct it "
                "with `dataset_meta` (lerobot-train does), load a checkpoint that holds one, set "
                "`coupler_path`, or train with coupling='independent' or 'ot'."
            )
        if cfg.coupling == "teacher":  # the teacher's endpoints are the targets: whole chunks, no padding
            batch, x0, x1, info = self._teacher_pair(batch)
            out = objective_loss(cfg.objective, network_fn(self.model, self.model.encode(batch)), x0, x1, None,
                                 **self._objective_options(batch))  # fmt: skip
            info.update(out.info)
            return self._checked_loss(out.losses, reduction), info
        pooled = None
        if self._coupling_pool is not None and self.training:  # eval batches never enter the pool
            keys = [*self._obs_keys(), ACTION, *(["action_is_pad"] if "action_is_pad" in batch else [])]
            pooled = self._coupling_pool.step({k: batch[k] for k in keys}, self._pair)
            if reduction == "none":
                warnings.warn(
                    "coupling_pool > 1: the per-sample losses are those of pooled pairs, not of the incoming "
                    "batch's samples, so weights computed from that batch do not apply to them.",
                    stacklevel=2,
                )
        if pooled is not None:
            batch, x0, info = pooled.batch, pooled.x0, {**pooled.info, "pooled": 1.0}
        else:  # the per-batch coupling (and the warm-up of a pool: see core/pool.py)
            x0, info = self._pair(batch)
            if self._coupling_pool is not None:
                info["pooled"] = 0.0
        x1 = batch[ACTION]
        if self.training and cfg.objective == "shortcut" and cfg.shortcut_target == "ema":
            # the EMA copy makes targets from the same images the online model sees: one random crop here,
            # which both encoders' own crops (random or centred, to the same size) leave as it is
            batch = same_random_crop(batch, list(cfg.image_features), cfg.crop_shape)
        global_cond = self.model.encode(batch)
        mask = None
        if cfg.do_mask_loss_for_padding and "action_is_pad" in batch:
            mask = ~batch["action_is_pad"]
        out = objective_loss(cfg.objective, network_fn(self.model, global_cond), x0, x1, mask,
                             **self._objective_options(batch))  # fmt: skip
        info.update(out.info)
        return self._checked_loss(out.losses, reduction), info

    def _checked_loss(self, losses: Tensor, reduction: str) -> Tensor:
        loss = losses if reduction == "none" else losses.mean()
        if not bool(torch.isfinite(loss).all()):
            raise FloatingPointError(
                f"the loss became non-finite at update {int(self.num_updates)}; lower optimizer_lr or check "
                "the data. No checkpoint is written from a non-finite loss."
            )
        return loss

    def teacher(self) -> "CotPolicy":
        """The frozen teacher of ``coupling="teacher"`` (loaded once; see policy/teacher.py)."""
        if self.__dict__["_teacher"] is None:
            teacher = load_teacher(self.config, type(self), self.__dict__["_dataset_stats"])
            # the sampler the pairs are made with, written down: the saved config and the Hub card name it
            self.config.teacher_solver = teacher.config.solver
            self.config.teacher_num_inference_steps = teacher.config.num_inference_steps
            self.__dict__["_teacher"] = teacher
        return self.__dict__["_teacher"]

    def _init_from_teacher(self, teacher: "CotPolicy") -> None:
        """Copy the teacher's inference (EMA) weights into the student's model and EMA copy."""
        if (teacher.config.objective == "flow") != (self.config.objective == "flow"):
            raise ValueError(
                f"teacher_init=true: the teacher (objective={teacher.config.objective!r}) and the student "
                f"(objective={self.config.objective!r}) condition the U-Net differently (a step-size input or "
                "none), so the weights do not carry over; set teacher_init=false to start the student fresh."
            )
        try:
            self.model.load_state_dict(teacher.inference_model.state_dict())
        except RuntimeError as e:
            first = str(e).strip().splitlines()[1].strip() if "\n" in str(e) else str(e)
            raise ValueError(f"teacher_init=true: the teacher's network differs from the student's ({first}); "
                             "give both the same network settings, or set teacher_init=false.") from None  # fmt: skip
        if self.ema_model is not None:
            self.ema_model.load_state_dict(self.model.state_dict())

    def _teacher_pair(self, batch: dict[str, Tensor]) -> tuple[dict[str, Tensor], Tensor, Tensor, dict[str, float]]:
        """(the batch as the student sees it, noise, the teacher's endpoints from that noise, statistics).

        Images get one random crop for both networks (see ``same_random_crop``) and states the noise of
        ``teacher_state_noise``; the pairs are computed without gradient on the student's normalised
        observations, by the teacher's sampler.
        """
        teacher = self.teacher()
        data = batch[ACTION]
        if next(teacher.parameters()).device != data.device:
            teacher.to(data.device)
        if self.training:
            batch = same_random_crop(batch, list(self.config.image_features), self.config.crop_shape)
            if self.config.teacher_state_noise > 0:  # both networks see the same perturbed states
                batch = dict(batch)
                for key in (OBS_STATE, OBS_ENV_STATE):
                    if key in batch:
                        batch[key] = batch[key] + self.config.teacher_state_noise * torch.randn_like(batch[key])
        x0 = torch.randn_like(data)
        tm, tcfg = teacher.inference_model, teacher.config
        with torch.no_grad():
            velocity = tm.sampling_velocity(tm.encode(batch))
            x1, nfe = teacher_endpoints(velocity, x0, tcfg.solver, tcfg.num_inference_steps, tcfg.ode_atol,
                                        tcfg.ode_rtol, tcfg.ode_max_nfe, clip=tcfg.clip_actions)  # fmt: skip
        gap = float((x1.double() - data.double()).flatten(1).pow(2).sum(1).mean())
        return batch, x0, x1, {"teacher_nfe": float(nfe), "teacher_gap": gap}

    def _objective_options(self, batch: dict[str, Tensor]) -> dict[str, Any]:
        """The keyword arguments of ``config.objective``'s loss (core/objectives)."""
        cfg = self.config
        if cfg.objective == "flow":
            return {"time_sampling": cfg.time_sampling}
        if cfg.time_sampling == "zero":  # the one-step regression of a step-size network (core/objectives/regression.py)
            return {"time_sampling": "zero"}
        if cfg.objective == "meanflow":
            return {"equal_fraction": cfg.meanflow_equal_fraction, "time_mean": cfg.meanflow_time_mean,
                    "time_std": cfg.meanflow_time_std, "time_draw": cfg.meanflow_time_draw,
                    "end_mean": cfg.meanflow_end_mean, "end_std": cfg.meanflow_end_std,
                    "whole_fraction": cfg.meanflow_whole_fraction, "loss_power": cfg.meanflow_loss_power,
                    "loss_eps": cfg.meanflow_loss_eps, "loss_reduction": cfg.meanflow_loss_reduction}  # fmt: skip
        target_f = None  # the current weights
        if cfg.shortcut_target == "ema" and self.ema_model is not None:
            target_f = ema_target_fn(self.ema_model, batch)
        return {"target_f": target_f, "finest_steps": cfg.shortcut_finest_steps,
                "bootstrap_fraction": cfg.shortcut_bootstrap_fraction}  # fmt: skip

    def _pair(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        """Noise paired with ``batch[ACTION]`` by ``config.coupling``, and the coupling's statistics.

        Called on each training batch, or (``coupling_pool`` > 1) once on a pool of P batches joined.
        """
        cfg = self.config
        x1 = batch[ACTION]
        c1, clusters = None, None
        if cfg.coupling == "cot":
            c1, clusters = self.coupler(*coupler_blocks(batch, cfg))
        x0 = torch.randn_like(x1)
        pairing = couple(x0, x1, cfg.coupling, c1=c1, gamma=cfg.gamma_value, gamma_ratio=cfg.gamma_ratio,
                         gamma_rule=cfg.gamma_rule)  # fmt: skip
        info = {
            "gamma": pairing.gamma,
            "cost_before": pairing.cost_before,
            "cost_after": pairing.cost_after,
            "action_cost_before": pairing.action_cost_before,
            "action_cost_after": pairing.action_cost_after,
        }
        if clusters is not None:
            info["clusters"] = float(torch.unique(clusters).numel())
        return pairing.x0, info

    # ---- inference -------------------------------------------------------------------------------

    @torch.no_grad()
    def predict_action_chunk(
        self,
        batch: dict[str, Tensor],
        noise: Tensor | None = None,
        inference_delay: int | None = None,
        prev_chunk_left_over: Tensor | None = None,
        execution_horizon: int | None = None,
    ) -> Tensor:
        """The next actions (B, n, action_dim) from the current step on.

        ``batch`` holds either observations with history (B, n_obs_steps, ...) or single frames (B, ...).
        Single frames are appended to the policy's observation history, as ``select_action`` does, so
        callers that only ever call this (LeRobot's RTC engine, the async policy server) still give the
        network the previous observations it was trained with; a frame equal to the newest one in the
        history (the same tick seen twice) is not appended again. Call ``reset()`` between episodes.

        ``n`` is ``n_action_steps``, or with Real-Time Chunking on (``config.rtc_config``) every action
        of the chunk from the current step on (``horizon - n_obs_steps + 1``): the RTC engine replaces
        its queue with each new chunk and pads a short left-over with zeros, which the prefix guidance
        would then pull towards. ``prev_chunk_left_over`` (normalised, index 0 = the current step) and
        ``inference_delay`` turn on the prefix guidance (see :mod:`lerobot_cot.policy.rtc`).
        """
        batch = self._observation_window(batch)
        model = self.inference_model
        start, most = executed_window(self.config)
        guidance = None
        if self.rtc_enabled and prev_chunk_left_over is not None:
            check_rtc_config(self.config)  # the solver or NFE may have changed since init_rtc_processor
            prefix = prev_chunk_left_over.to(device=batch[self._obs_keys()[0]].device)
            rtc = self.config.rtc_config

            def guidance(velocity: Any) -> PrefixGuidance:
                return PrefixGuidance(rtc, velocity, prefix, inference_delay or 0, start, execution_horizon)

        actions, self.last_nfe = model.sample(model.encode(batch), noise=noise, guidance=guidance)
        if self.config.solver in VARIABLE_NFE_SOLVERS:
            self._note_nfe(float(self.last_nfe))
        n = most if self.rtc_enabled else self.config.n_action_steps
        return actions[:, start : start + n]

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """One action (B, action_dim) per call; a new chunk is sampled every ``n_action_steps`` calls."""
        batch = {k: v for k, v in batch.items() if k != ACTION}
        self._check_frame(batch)
        self._queues = populate_queues(self._queues, batch)
        if len(self._queues[ACTION]) == 0:
            history = {k: torch.stack(list(self._queues[k]), dim=1) for k in self._obs_keys()}
            actions = self.predict_action_chunk(history, noise=noise)[:, : self.config.n_action_steps]
            self._queues[ACTION].extend(actions.transpose(0, 1))
        return self._queues[ACTION].popleft()

    def _note_nfe(self, nfe: float) -> None:
        """Keep the running mean NFE of a variable-NFE solver; lerobot-eval cannot report it, so it is
        logged once, when the policy is freed or the process exits (``COT: measured mean NFE ...``)."""
        if self._nfe_total is None:
            self._nfe_total = [0.0, 0]
            # finalize, not atexit: runs when the policy is freed or at exit, and keeps no reference to it,
            # so a sweep that loads many checkpoints does not keep them all alive
            cap = self.config.num_inference_steps if self.config.solver == "adaflow" else self.config.ode_max_nfe
            weakref.finalize(self, _log_mean_nfe, self._nfe_total, self.config.solver, cap)
        self._nfe_total[0] += nfe
        self._nfe_total[1] += 1

    @property
    def mean_nfe(self) -> float | None:
        """Mean network evaluations per chunk over every chunk sampled so far (adaflow / dopri5 only)."""
        return self._nfe_total[0] / self._nfe_total[1] if self._nfe_total and self._nfe_total[1] else None

    def _check_frame(self, batch: dict[str, Tensor]) -> None:
        for key in self._obs_keys():
            if key not in batch:
                raise KeyError(f"observation {key!r} is missing (the policy expects {self._obs_keys()}).")
            ft = self.config.input_features[key]
            if tuple(batch[key].shape[1:]) != tuple(ft.shape):
                raise ValueError(
                    f"observation {key!r} has shape {tuple(batch[key].shape)}; expected (B, "
                    f"{', '.join(map(str, ft.shape))})."
                )

    def _observation_window(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """Observations with history: as given, or single frames joined to the kept history."""
        keys = self._obs_keys()
        first = self.config.input_features[keys[0]]
        if keys[0] not in batch or batch[keys[0]].ndim != len(first.shape) + 1:
            return self._with_history(batch)  # history given (or a shape error to report)
        frame = {k: v for k, v in batch.items() if k in keys}
        self._check_frame(frame)
        queued = self._queues[keys[0]]
        if queued and queued[-1].shape[0] != frame[keys[0]].shape[0]:
            self.reset()  # another batch size: another rollout
        if not (queued and all(torch.equal(self._queues[k][-1], frame[k]) for k in keys)):
            self._queues = populate_queues(self._queues, frame)
        return {k: torch.stack(list(self._queues[k]), dim=1) for k in keys}


VARIABLE_NFE_SOLVERS = ("adaflow", "dopri5")


def _log_mean_nfe(total: list, solver: str, cap: int) -> None:
    """The measured mean NFE per chunk of a variable-NFE solver (lerobot-eval has no field for it)."""
    if total[1]:
        logging.getLogger(__name__).info(
            "COT: measured mean NFE per chunk %.3f over %d chunks (solver=%s, at most %s)",
            total[0] / total[1], total[1], solver, cap,
        )


CARD_TAGS = ("cot", "flow-matching", "optimal-transport")

# LeRobot 0.6.1: PreTrainedPolicy.generate_model_card builds the Hub card; 0.6.2 removed it.
_POLICY_BUILDS_CARD = hasattr(PreTrainedPolicy, "generate_model_card")


def card_section(config: CotConfig, train_cfg: Any | None = None) -> str:
    """The card's "COT Policy settings" table, plus measured metrics when the run folder has them."""
    c = config
    settings = {
        "coupling": c.coupling,
        "objective": c.objective,
        "gamma": c.gamma,
        "gamma_ratio": c.gamma_ratio,
        "gamma_rule": c.gamma_rule,
        "coupling_pool": c.coupling_pool,
        **({"teacher_path": c.teacher_path, "teacher_solver": c.teacher_solver or "(teacher's own)",
            "teacher_num_inference_steps": c.teacher_num_inference_steps or "(teacher's own)",
            "teacher_init": c.teacher_init} if c.coupling == "teacher" else {}),  # fmt: skip
        "num_clusters": c.num_clusters,
        "coupler_block_scaling": c.coupler_block_scaling,
        "pca_components": c.pca_components,
        "solver": c.solver,
        "num_inference_steps": c.num_inference_steps,
        "n_obs_steps": c.n_obs_steps,
        "horizon": c.horizon,
        "n_action_steps": c.n_action_steps,
        "down_dims": list(c.down_dims),
    }
    lines = ["", "## COT Policy settings", "", "| setting | value |", "| --- | --- |"]
    lines += [f"| `{k}` | `{v}` |" for k, v in settings.items()]
    if c.coupling == "teacher":
        lines += ["", "## A student of a teacher", "", student_card_text(c)]
    repo = getattr(getattr(train_cfg, "dataset", None), "repo_id", None)
    lines += ["", (f"Trained on `{repo}`. " if repo else "") + "Package: `lerobot_policy_cot`."]
    out_dir = getattr(train_cfg, "output_dir", None) if train_cfg is not None else None
    metrics = read_eval_metrics(Path(out_dir)) if out_dir else None
    if metrics:
        lines += ["", "## Measured evaluation", "", "| metric | value |", "| --- | --- |"]
        lines += [f"| {k} | {v} |" for k, v in metrics.items()]
    return "\n".join(lines) + "\n"


def student_card_text(config: CotConfig) -> str:
    """The card's paragraph for a ``coupling="teacher"`` student: its teacher, the teacher's sampler, and
    the sampler to use (euler 1: what the student was trained to take)."""
    c = config
    if c.teacher_solver is not None and c.teacher_num_inference_steps is not None:
        sampler = f"`{c.teacher_solver}` at {c.teacher_num_inference_steps} network evaluations"
    else:  # a config whose teacher was never loaded (training fills these in)
        sampler = "its own sampler"
    why = ("it was trained for that one step only (`time_sampling=zero`); other samplers evaluate it where it "
           "was never trained." if c.time_sampling == "zero" else "the teacher's pairs train it to take one step.")
    return (f"Distilled from the teacher `{c.teacher_path}`, whose pairs were sampled with {sampler}. Sample this "
            f"student at euler 1 (`--policy.solver=euler --policy.num_inference_steps=1`): {why} The teacher is "
            "not needed to load or run it.")


def add_card_section(card: Any, config: CotConfig, train_cfg: Any | None = None) -> Any:
    """Append :func:`card_section` to a LeRobot model card and add the ``cot`` tags, in place."""
    card.text = card.text.rstrip() + "\n" + card_section(config, train_cfg)
    data_tags = list(getattr(card.data, "tags", None) or [])
    card.data.tags = sorted(set(data_tags) | set(CARD_TAGS))
    return card


def install_model_card_section() -> None:
    """On LeRobot 0.6.2, wrap ``lerobot.common.train_utils.generate_model_card`` (what lerobot-train's
    push calls, looked up at call time) so that cards of ``cot`` configs get :func:`card_section`; other
    policies' cards are left as they are. Idempotent; nothing to do on 0.6.1."""
    if _POLICY_BUILDS_CARD:
        return
    from lerobot.common import train_utils

    original = train_utils.generate_model_card
    if getattr(original, "_cot_section", False):
        return

    @functools.wraps(original)
    def generate_model_card(model_cfg: Any, cfg: Any | None = None, dataset_meta: Any | None = None) -> Any:
        card = original(model_cfg, cfg=cfg, dataset_meta=dataset_meta)
        if isinstance(model_cfg, CotConfig):
            add_card_section(card, model_cfg, cfg)
        return card

    generate_model_card._cot_section = True  # type: ignore[attr-defined]
    train_utils.generate_model_card = generate_model_card


# The process groups held until exit (see keep_process_group_until_exit).
_KEPT_PROCESS_GROUPS: list = []


def keep_process_group_until_exit() -> None:
    """Hold a reference to torch.distributed's default process group, when it is a gloo one, until exit.

    Works around a deadlock in PyTorch's teardown (seen with torch 2.11, LeRobot 0.6.1, gloo on CPU) that
    hangs ``torchrun ... lerobot-train`` now and then, mostly under CPU load: ``accelerator.end_training()``
    destroys the process group, then ``train()`` returns and frees the DDP wrapper, whose C++ ``Reducer``
    holds the last reference to the ``ProcessGroupGloo``. The Reducer's Python binding frees it with the
    GIL held, and the group's destructor joins its worker thread; that thread may still be freeing the
    last collectives' work, whose tensors (LeRobot's metrics all-reduce) belong to Python objects, so it
    waits for the GIL. Each thread waits for the other for ever; the other rank exits and torchrun waits.
    With this reference the Reducer is never the last owner: the group is freed in an ``atexit`` hook,
    through the process group's own binding, which releases the GIL first.
    """
    if _KEPT_PROCESS_GROUPS:  # every training step calls this: once the group is held, nothing to do
        return
    dist = torch.distributed
    if not (dist.is_available() and dist.is_initialized()):
        return
    group = dist.group.WORLD
    if group is None:
        return
    if "gloo" not in str(dist.get_backend(group)):
        return
    if not _KEPT_PROCESS_GROUPS:
        atexit.register(_KEPT_PROCESS_GROUPS.clear)
    _KEPT_PROCESS_GROUPS.append(group)


_NOT_MAIN_RANK = object()


def _gather_for_save(policy: nn.Module) -> Any:
    """What ``_save_pretrained`` writes when LeRobot passes no ``state_dict``: None (the module itself,
    saved with ``save_model``), the gathered full state dict of a sharded module (LeRobot 0.6.2), or
    ``_NOT_MAIN_RANK`` on the ranks that must not write."""
    try:
        from lerobot.distributed.checkpoint import full_model_state_dict, is_sharded_module
        from lerobot.distributed.utils import is_main_process
    except ImportError:  # LeRobot 0.6.1: its trainer saves on the main process only
        return None
    model = policy.module if hasattr(policy, "module") else policy
    state_dict = full_model_state_dict(model) if is_sharded_module(model) else None
    return state_dict if is_main_process() else _NOT_MAIN_RANK


install_model_card_section()
