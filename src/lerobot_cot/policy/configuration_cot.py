"""Configuration of the COT policy (conditional optimal-transport flow matching).

Defaults are the paper's simulation settings (Sochopoulos et al., 2025), which follow Diffusion
Policy's Push-T setup: 2 observations, chunks of 16 actions of which 8 are executed, the
Diffusion Policy 1-D U-Net with FiLM and a ResNet-18 image encoder (random init, GroupNorm, spatial
softmax), and a midpoint solver at 2 network evaluations per chunk (euler 1 for a ``time_sampling="zero"``
student, the one step it is trained for).
"""

import math
import warnings
from dataclasses import dataclass, field

from lerobot.configs import FeatureType, NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig
from lerobot.optim.schedulers import (
    ConstantWithWarmupSchedulerConfig,
    CosineAnnealingWithWarmupSchedulerConfig,
    LRSchedulerConfig,
)
from lerobot.utils.constants import OBS_STATE

from lerobot_cot.core.coupling import BLOCK_SCALINGS, COUPLINGS, GAMMA_RULES
from lerobot_cot.core.objectives import OBJECTIVES, TIME_SAMPLINGS, check_objective_sampling
from lerobot_cot.core.objectives.meanflow import INTERVAL_DRAWS, LOSS_REDUCTIONS
from lerobot_cot.core.solvers import FIXED_STEP_SOLVERS, SOLVERS, check_solver
from lerobot_cot.policy.rtc import CotRTCConfig, check_rtc_config

_POSITIVE_INTS = (
    "n_obs_steps",
    "kernel_size",
    "n_groups",
    "time_embed_dim",
    "spatial_softmax_num_keypoints",
    "pca_components",
    "coupler_batch_size",
    "coupler_in_memory_max_mb",
    "coupling_pool",
    "ode_max_nfe",
    "adaflow_hidden_dim",
    "shortcut_finest_steps",
)

SHORTCUT_TARGETS = ("ema", "current")
# the batch couplings of core/coupling.py, and "teacher": pairs from a frozen checkpoint (core/teacher.py)
POLICY_COUPLINGS = (*COUPLINGS, "teacher")

# The valid range of every checked field, in words: used by the errors and the README's table.
FIELD_RANGES: dict[str, str] = {
    **dict.fromkeys(_POSITIVE_INTS, "an integer >= 1"),
    "drop_n_last_frames": "an integer >= 0",
    "coupling": f"one of {list(POLICY_COUPLINGS)}",
    "teacher_path": "a checkpoint (local folder or Hub id) when coupling='teacher', else None",
    "teacher_solver": f"None (the teacher's own) or one of {[s for s in SOLVERS if s != 'adaflow']}",
    "teacher_num_inference_steps": "None (the teacher's own) or an integer >= 1",
    "teacher_state_noise": "a float >= 0; > 0 only with coupling='teacher'",
    "solver": f"one of {list(SOLVERS)}, or None (euler for time_sampling='zero', else midpoint)",
    "num_inference_steps": "an integer >= 1, a multiple of 2 for midpoint and of 4 for rk4, or None (1 for "
    "time_sampling='zero' at euler, else 2)",
    "gamma": "'auto' or a finite float >= 0",
    "gamma_ratio": "a finite float > 0",
    "gamma_rule": f"one of {list(GAMMA_RULES)}",
    "coupler_block_scaling": f"one of {list(BLOCK_SCALINGS)}",
    "num_clusters": "an integer >= 0 (0 = no clustering), at most the dataset's frames",
    "ode_atol": "a finite float > 0",
    "ode_rtol": "a finite float > 0",
    "time_scale": "a finite float > 0",
    "vision_backbone": "a torchvision ResNet name (resnet18, resnet34, ...)",
    "use_group_norm": "False when pretrained_backbone_weights is set",
    "crop_shape": "None or [H, W] of positive integers within the image size",
    "down_dims": "a non-empty list of multiples of n_groups",
    "horizon": "an integer >= 1, a multiple of 2**len(down_dims)",
    "n_action_steps": "an integer in [1, horizon - n_obs_steps + 1]",
    "ema_power": "a finite float > 0",
    "ema_inv_gamma": "a finite float > 0",
    "ema_min_decay": "a float in [0, 1)",
    "ema_max_decay": "a float in [ema_min_decay, 1)",
    "optimizer_lr": "a finite float > 0",
    "optimizer_betas": "two floats in [0, 1)",
    "optimizer_eps": "a finite float > 0",
    "optimizer_weight_decay": "a finite float >= 0",
    "optimizer_grad_clip_norm": "a finite float >= 0 (0 = no clipping)",
    "scheduler_warmup_steps": "an integer >= 0",
    "adaflow_eta": "a finite float > 0",
    "objective": f"one of {list(OBJECTIVES)}",
    "time_sampling": f"one of {list(TIME_SAMPLINGS)} ('beta': objective='flow' only; 'zero': coupling='teacher' only)",
    "shortcut_finest_steps": "a power of two >= 2",
    "shortcut_bootstrap_fraction": "a float in [0, 1)",
    "shortcut_target": f"one of {list(SHORTCUT_TARGETS)} ('ema' needs use_ema=true)",
    "meanflow_equal_fraction": "a float in [0, 1]",
    "meanflow_time_mean": "a finite float",
    "meanflow_time_std": "a finite float > 0",
    "meanflow_time_draw": f"one of {list(INTERVAL_DRAWS)}",
    "meanflow_end_mean": "a finite float",
    "meanflow_end_std": "a finite float > 0",
    "meanflow_whole_fraction": "a float in [0, 1 - meanflow_equal_fraction]",
    "meanflow_loss_power": "a finite float >= 0",
    "meanflow_loss_eps": "a finite float > 0",
    "meanflow_loss_reduction": f"one of {list(LOSS_REDUCTIONS)}",
}


def default_sampler(
    time_sampling: str, solver: str | None, num_inference_steps: int | None
) -> tuple[str, int]:
    """``(solver, num_inference_steps)`` with each None replaced by the training's own default.

    ``time_sampling="zero"`` trains the one euler step only, so its default is euler 1 (a solver set alone
    gets one step of it: midpoint 2, rk4 4); every other training defaults to midpoint 2 (the paper's).
    A value that is set is kept as it is (the config's checks judge it).
    """
    if time_sampling == "zero":
        solver = "euler" if solver is None else solver
        if num_inference_steps is None:
            num_inference_steps = FIXED_STEP_SOLVERS.get(solver, 1)
        return solver, num_inference_steps
    return ("midpoint" if solver is None else solver), (2 if num_inference_steps is None else num_inference_steps)


@PreTrainedConfig.register_subclass("cot")
@dataclass
class CotConfig(PreTrainedConfig):
    """Configuration for :class:`~lerobot_cot.policy.modeling_cot.CotPolicy`.

    Observation / action layout:
        n_obs_steps: Observations of the current and previous steps fed to the policy.
        horizon: Length of the predicted action chunk (a multiple of ``2 ** len(down_dims)``).
        n_action_steps: Actions of each chunk executed before predicting again
            (``<= horizon - n_obs_steps + 1``).
        drop_n_last_frames: Frames at each episode's end never used as a sample's first frame
            (LeRobot's sampler reads it; ``horizon - n_action_steps - n_obs_steps + 1`` by default).
        normalization_mapping: Per feature type, LeRobot's normalisation mode (as Diffusion Policy:
            MEAN_STD for images, MIN_MAX for state, environment state and actions).

    Image encoder (LeRobot's ``DiffusionRgbEncoder``):
        vision_backbone: torchvision ResNet name.
        pretrained_backbone_weights: torchvision weights name, or None for random init (the paper's).
        use_group_norm: Replace BatchNorm by GroupNorm (needs random init).
        crop_shape: (H, W) crop; random in training, centred in eval. None disables cropping.
        crop_is_random: Random crop in training (always centred in eval).
        spatial_softmax_num_keypoints: Keypoints of the spatial-softmax pooling.
        use_separate_rgb_encoder_per_camera: One encoder per camera instead of a shared one.

    Velocity network (LeRobot's ``DiffusionConditionalUnet1d``):
        down_dims: Channels of each U-Net stage.
        kernel_size: Convolution kernel size.
        n_groups: GroupNorm groups in the U-Net blocks.
        time_embed_dim: Size of the sinusoidal flow-time embedding.
        time_scale: Flow time t in [0, 1] is multiplied by this before the sinusoidal embedding
            (the embedding's frequencies were designed for integer diffusion steps).
        use_film_scale_modulation: FiLM scales as well as biases.

    Coupling (how noise is paired with actions in a batch):
        coupling: ``independent`` (CFM), ``ot`` (minibatch OT on actions: OT-CFM), ``cot``
            (conditional OT: COT-CFM) or ``teacher`` (each noise paired with the endpoint a frozen
            checkpoint's sampler integrates it to, on the same observations: reflow / distillation).
        teacher_path: The teacher checkpoint of ``coupling="teacher"`` (a ``pretrained_model`` folder or a
            Hub id), loaded frozen in eval mode on the student's device when training starts; never
            needed to load or evaluate the student (the path is kept for provenance and the model card).
            The teacher must be a ``cot`` policy with the same features, ``horizon``, ``n_obs_steps`` and
            ``normalization_mapping``, not itself trained with ``coupling="teacher"``, whose saved normaliser
            holds the student's dataset stats (within relative 1e-4 + absolute 1e-6; docs/guide.md).
        teacher_solver, teacher_num_inference_steps: The teacher's sampler for the pairs (None: the
            teacher config's own ``solver`` / ``num_inference_steps``).
        teacher_init: Start the student from the teacher's (EMA) weights; False starts it fresh.
        teacher_state_noise: Standard deviation of Gaussian noise added to the normalised state
            observations (``observation.state``, ``observation.environment_state``; not images) of each
            training batch of ``coupling="teacher"``, before the teacher labels it. The teacher's endpoint
            is its answer for the perturbed state, so the pairs stay exact; the student sees states
            beyond the demonstrations'. Each frame of the observation history gets its own draw. Refused
            for a policy without state inputs. 0 (default) adds none.
        gamma: Weight of the condition term, ``"auto"`` or a float >= 0. The cost is
            ``||x0 - x1||^2 + gamma^2 ||c0 - c1||^2`` over flattened normalised chunks.
        gamma_ratio: With ``gamma="auto"``, gamma is set per batch so that
            ``gamma^2 * mean(||c0_i - c1_j||^2) = gamma_ratio * mean(||x0_i - x1_j||^2)``, both means
            over all batch pairs (i, j). 0 when all conditions of the batch are identical.
        gamma_rule: How ``gamma="auto"`` sets gamma (ignored for a float gamma). ``paper``: the rule
            above (squared terms in the ratio ``gamma_ratio``). ``official``: the authors' code's
            ``gamma = gamma_ratio * mean(||x0_i - x1_j||) / mean(||c0_i - c1_j||)``, unsquared
            distances over all batch pairs; the cost and the plan are the same.
        coupling_pool: Solve the coupling on a pool of this many consecutive training batches at once
            (P x B noise and actions), then train on the pool's pairs over the next P steps, B random
            pairs per step. 1 = per batch. Holds P - 1 batches between steps (about 2P while a pool is
            split) and solves one (P B) x (P B) assignment per P steps. Not checkpointed.
            The first P - 1 batches of a run (or resume) are trained per batch while the first pool
            fills, and again in it; with P > 1 per-sample losses belong to the pooled pairs, not the
            incoming batch (no LeRobot sample weighting).
        num_clusters: k-means clusters K of the condition coupler; 0 = COT on the continuous features.
            K = 1 reduces COT to OT-CFM.
        pca_components: PCA components of the flattened image history.
        coupler_block_scaling: ``per_block`` (ours): the PCA block and each state block are scaled to
            total variance 1 before k-means. ``none`` (the paper's and its code's): PCA features and
            states are joined as they are. Part of the coupler's fingerprint (cache and checkpoint).
        coupler_seed: Seed of the coupler fit (PCA sketch, k-means init).
        coupler_path: A coupler file to use instead of fitting (its fingerprint must match the dataset
            and these settings).
        coupler_cache_dir: Where fitted couplers are cached per dataset and config; None =
            ``$HF_LEROBOT_HOME/cot_couplers``.
        coupler_batch_size: Samples per batch while fitting the coupler.
        coupler_in_memory_max_mb: Image data above this size is fit with streaming randomized PCA
            instead of an exact in-memory SVD.
        refit_coupler: When loading a checkpoint to train on (``--policy.path`` / ``--resume``), fit a new
            coupler on the training dataset instead of requiring the stored one to match it.

    Inference:
        solver: ``euler``, ``midpoint``, ``rk4``, adaptive ``dopri5``, or ``adaflow`` (AdaFlow's per-sample
            Euler steps sized by the variance head; needs ``adaflow=true`` and a trained head). None (the
            default) is the training's own: ``euler`` for ``time_sampling="zero"``, else ``midpoint``. The
            config holds the resolved value, so a saved checkpoint keeps it.
        num_inference_steps: Network evaluations per chunk (NFE) for the fixed-step solvers; must be
            a multiple of the solver's evaluations per step (1, 2, 4). Ignored by ``dopri5``. For
            ``adaflow`` the most Euler steps (= evaluations) a sample may take, N: each step is at least
            ``1 / N`` long. None (the default): one step of the solver for ``time_sampling="zero"`` (euler
            1), else 2.
        ode_atol, ode_rtol: dopri5 tolerances.
        ode_max_nfe: dopri5 never spends more evaluations than this: it stops with an error instead of
            starting a step (6 evaluations) that would pass it. Its step size is shared by the batch.
        clip_actions: Clip the sampled (normalised) chunk to [-1, 1], the MIN_MAX range.
        compile_unet: Run the U-Net through ``torch.compile`` when sampling (compiled on the first chunk,
            which then takes seconds to minutes; later chunks are faster, see benchmarks/README.md).
            Training is not compiled, nor is ``solver="adaflow"`` (its feature hook needs the eager U-Net).
        rtc_config: Real-Time Chunking settings (the fields of LeRobot's ``RTCConfig``), or None for none.
            ``lerobot-rollout --inference.type=rtc`` sets it from ``--inference.rtc.*``. Needs solver
            euler or midpoint; ``execution_horizon`` at most ``horizon - n_obs_steps + 1``. The guidance
            weight is capped at ``1 / (1 - t)`` per evaluation (see ``lerobot_cot.policy.rtc``).

    Training:
        do_mask_loss_for_padding: Leave copy-padded actions past an episode's end out of the loss.
        use_ema: Keep an exponential moving average of the weights, used for inference.
        ema_power, ema_inv_gamma, ema_max_decay, ema_min_decay: EMA decay at the ``k``-th update is
            ``1 - (1 + (k - 2) / inv_gamma) ** -power`` clamped to [min_decay, max_decay], and 0 for the
            first two updates (Diffusion Policy's ``EMAModel`` schedule, step for step).
        optimizer_lr, optimizer_betas, optimizer_eps, optimizer_weight_decay, optimizer_grad_clip_norm:
            AdamW preset (lerobot-train's ``--optimizer.*`` overrides it).
        scheduler_warmup_steps: Linear warm-up steps of the cosine learning-rate schedule.

    Training objective (docs/configuration.md, "Objectives"):
        objective: ``flow`` (flow matching: the network is the instantaneous velocity), ``shortcut``
            (shortcut models, Frans et al. 2024) or ``meanflow`` (MeanFlow, Geng et al. 2025). The last two
            give the U-Net a second time input, the length ``s`` of the step whose average velocity it
            predicts (shortcut: the step size ``d``; MeanFlow: the interval ``h = t_end - t``), embedded as
            ``t`` is (sinusoidal + MLP) and joined to the FiLM conditioning; ``flow`` checkpoints have no
            such embedding. Any ``coupling`` trains any objective. ``solver=euler`` with
            ``num_inference_steps=N`` is the objective's own N-step rule (steps of ``1/N``, each asking
            for the average velocity over ``1/N``); midpoint / rk4 / dopri5 integrate the instantaneous
            velocity (shortcut at ``s = 1/shortcut_finest_steps``, MeanFlow at ``s = 0``).
        time_sampling: Where ``objective=flow`` draws its flow times: ``uniform`` (U[0, 1)), ``beta``
            (``0.999 (1 - u)``, ``u ~ Beta(1.5, 1)``, pi0's and multi_task_dit's draw in our direction) or
            ``zero`` (t = 0: the direct one-step regression onto the teacher's endpoint; coupling='teacher').
            ``shortcut`` and ``meanflow`` take ``uniform`` (their own draws) or ``zero``, the same
            regression at their one step's inputs ``(t, s) = (0, 1)`` (core/objectives/regression.py).
        shortcut_finest_steps: M, the finest step ``1/M`` of a shortcut model (a power of two). Its
            ``euler`` sampling needs ``num_inference_steps`` a power of two <= M.
        shortcut_bootstrap_fraction: Share of each batch trained on the self-consistency target (the
            official 1/8); the rest are flow rows at the finest step.
        shortcut_target: Weights that make the self-consistency targets: ``ema`` (the official choice)
            or ``current``.
        meanflow_equal_fraction: Share of each batch with ``t_end = t`` (plain flow-matching rows).
        meanflow_time_mean, meanflow_time_std: The logit-normal the interval ends are drawn from
            (``paired``: both; ``separate``: the first). 0.4 / 1.0 is MP1's -0.4 / 1.0 with the time axis
            flipped to ours (noise at t = 0); py-meanflow's default is a ``separate`` draw.
        meanflow_time_draw: ``paired`` (two draws of one logit-normal, sorted), ``separate`` (the ends
            from two logit-normals: py-meanflow's draw is 0.6 / 1.6 and 4.0 / 1.6 in our direction, with
            ``meanflow_equal_fraction=0.25``) or ``uniform`` (two uniforms, sorted). How often each draws a
            long interval: ``python benchmarks/meanflow_draws.py``.
        meanflow_end_mean, meanflow_end_std: The second logit-normal of ``separate``.
        meanflow_whole_fraction: Share of each batch trained on the whole interval ``[0, 1]``, the one
            step itself (rows the logit-normal draws almost never reach).
        meanflow_loss_power, meanflow_loss_eps: The adaptive loss weight ``1 / (e + eps)^power`` of each
            sample's squared error ``e`` (detached).
        meanflow_loss_reduction: ``e`` is the ``mean`` of a sample's squared errors (MP1, power 0.5) or
            their ``sum`` (py-meanflow, power 0.75).

    AdaFlow baseline (Hu et al., 2024; docs/guide.md):
        adaflow: Add AdaFlow's variance head (a 2-layer MLP on the U-Net's mid-block features) and train
            only it, every flow parameter (and the EMA copy) frozen: ``forward`` returns its Gaussian NLL
            and the scheduler preset is a constant learning rate. Set it on a trained checkpoint
            (``--policy.path``); one saved without a head gets a fresh one.
        adaflow_eta: Step size ``h = min(max(adaflow_eta / sigma, 1 / num_inference_steps), 1 - t)``, with
            ``sigma`` the head's estimate at the current ``(x_t, t, o)``.
        adaflow_hidden_dim: Hidden width of the variance head.
    """

    # Inputs / outputs
    n_obs_steps: int = 2
    horizon: int = 16
    n_action_steps: int = 8
    drop_n_last_frames: int = 7

    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.MEAN_STD,
            "STATE": NormalizationMode.MIN_MAX,
            "ENV": NormalizationMode.MIN_MAX,
            "ACTION": NormalizationMode.MIN_MAX,
        }
    )

    # Image encoder
    vision_backbone: str = "resnet18"
    pretrained_backbone_weights: str | None = None
    use_group_norm: bool = True
    crop_shape: tuple[int, int] | None = (76, 76)
    crop_is_random: bool = True
    spatial_softmax_num_keypoints: int = 32
    use_separate_rgb_encoder_per_camera: bool = True

    # U-Net
    down_dims: tuple[int, ...] = (512, 1024, 2048)
    kernel_size: int = 5
    n_groups: int = 8
    time_embed_dim: int = 128
    time_scale: float = 100.0
    use_film_scale_modulation: bool = True

    # Coupling
    coupling: str = "cot"
    gamma: str = "auto"
    gamma_ratio: float = 10.0
    gamma_rule: str = "paper"
    coupling_pool: int = 1
    num_clusters: int = 64
    pca_components: int = 100
    coupler_block_scaling: str = "per_block"
    coupler_seed: int = 0
    coupler_path: str | None = None
    coupler_cache_dir: str | None = None
    coupler_batch_size: int = 256
    coupler_in_memory_max_mb: int = 1024
    refit_coupler: bool = False
    teacher_path: str | None = None
    teacher_solver: str | None = None
    teacher_num_inference_steps: int | None = None
    teacher_init: bool = True
    teacher_state_noise: float = 0.0

    # Inference (None: the default of the training, see default_sampler)
    solver: str | None = None
    num_inference_steps: int | None = None
    ode_atol: float = 1e-5
    ode_rtol: float = 1e-5
    ode_max_nfe: int = 1000
    clip_actions: bool = True
    compile_unet: bool = False
    rtc_config: CotRTCConfig | None = None

    # Training
    do_mask_loss_for_padding: bool = False
    use_ema: bool = True
    ema_power: float = 0.75
    ema_inv_gamma: float = 1.0
    ema_max_decay: float = 0.9999
    ema_min_decay: float = 0.0

    optimizer_lr: float = 1e-4
    optimizer_betas: tuple[float, float] = (0.95, 0.999)
    optimizer_eps: float = 1e-8
    optimizer_weight_decay: float = 1e-6
    optimizer_grad_clip_norm: float = 10.0
    scheduler_warmup_steps: int = 500

    # Training objective
    objective: str = "flow"
    time_sampling: str = "uniform"
    shortcut_finest_steps: int = 128
    shortcut_bootstrap_fraction: float = 0.125
    shortcut_target: str = "ema"
    meanflow_equal_fraction: float = 0.75
    meanflow_time_mean: float = 0.4
    meanflow_time_std: float = 1.0
    meanflow_time_draw: str = "paired"
    meanflow_end_mean: float = 4.0
    meanflow_end_std: float = 1.6
    meanflow_whole_fraction: float = 0.0
    meanflow_loss_power: float = 1.0
    meanflow_loss_eps: float = 1e-3
    meanflow_loss_reduction: str = "mean"

    # AdaFlow baseline
    adaflow: bool = False
    adaflow_eta: float = 0.5
    adaflow_hidden_dim: int = 256

    def __post_init__(self):
        super().__post_init__()
        # before every check: the rest of the package, and the saved config.json, see concrete values
        self.solver, self.num_inference_steps = default_sampler(self.time_sampling, self.solver,
                                                                self.num_inference_steps)  # fmt: skip
        self.gamma = str(self.gamma)
        if self.crop_shape is not None:
            self.crop_shape = tuple(self.crop_shape)
        self.down_dims = tuple(self.down_dims)
        self.optimizer_betas = tuple(self.optimizer_betas)
        for name, ok in self._checks().items():
            if not ok:
                raise ValueError(f"`{name}` must be {FIELD_RANGES[name]}; got {getattr(self, name)!r}.")
        check_solver(self.solver, self.num_inference_steps)
        check_objective_sampling(self.objective, self.solver, self.num_inference_steps, self.shortcut_finest_steps)
        if self.adaflow and self.objective != "flow":
            raise ValueError(
                f"`adaflow`=true needs objective='flow' (its variance head models the flow's instantaneous "
                f"velocity); got objective={self.objective!r}."
            )
        if self.solver == "adaflow" and not self.adaflow:
            raise ValueError(
                "`solver`='adaflow' needs a trained variance head, and `adaflow`=false builds none: train one "
                "with --policy.path=<checkpoint> --policy.adaflow=true --policy.solver=adaflow (docs/guide.md)."
            )
        if self.coupling == "teacher" and self.coupling_pool > 1:
            raise ValueError(
                "`coupling_pool` > 1 pools batches for a minibatch coupling; coupling='teacher' pairs each "
                "noise with its own teacher endpoint, so there is nothing to pool: set coupling_pool=1."
            )
        if self.coupling == "teacher" and self.adaflow:
            raise ValueError("`adaflow`=true trains a head on a frozen flow; it takes no coupling='teacher'.")
        if self.time_sampling == "zero" and (self.solver, self.num_inference_steps) != ("euler", 1):
            # a warning, not an error: a sampler set on purpose (or saved by an older version, whose default was
            # midpoint 2) must still load and be overridden
            warnings.warn(
                f"`time_sampling`='zero' trains the velocity at t = 0 only, the one euler step; {self.solver} with "
                f"num_inference_steps={self.num_inference_steps} evaluates it where it was never trained: sample "
                "with --policy.solver=euler --policy.num_inference_steps=1.",
                UserWarning,
                stacklevel=2,
            )
        check_rtc_config(self)

    def _checks(self) -> dict[str, bool]:
        """One validity check per field with a range (FIELD_RANGES says it in words)."""

        def pos_int(v: object) -> bool:
            return isinstance(v, int) and not isinstance(v, bool) and v >= 1

        def finite_pos(v: float) -> bool:
            return isinstance(v, int | float) and math.isfinite(v) and v > 0

        try:
            g = float("nan") if self.gamma == "auto" else float(self.gamma)
        except ValueError:
            g = float("nan")
        n_down = len(self.down_dims)
        checks = {name: pos_int(getattr(self, name)) for name in _POSITIVE_INTS}
        checks.update(
            {
                "drop_n_last_frames": isinstance(self.drop_n_last_frames, int)
                and self.drop_n_last_frames >= 0,
                "coupling": self.coupling in POLICY_COUPLINGS,
                "teacher_path": (self.teacher_path is not None) == (self.coupling == "teacher")
                and (self.teacher_path is None or (isinstance(self.teacher_path, str) and self.teacher_path != "")),
                "teacher_solver": self.teacher_solver is None
                or (self.teacher_solver in SOLVERS and self.teacher_solver != "adaflow"),
                "teacher_num_inference_steps": self.teacher_num_inference_steps is None
                or pos_int(self.teacher_num_inference_steps),
                "teacher_state_noise": isinstance(self.teacher_state_noise, int | float)
                and math.isfinite(self.teacher_state_noise)
                and self.teacher_state_noise >= 0
                and (self.teacher_state_noise == 0 or self.coupling == "teacher"),
                "solver": self.solver in SOLVERS,
                "num_inference_steps": pos_int(self.num_inference_steps),
                "gamma": self.gamma == "auto" or (math.isfinite(g) and g >= 0),
                "gamma_ratio": finite_pos(self.gamma_ratio),
                "gamma_rule": self.gamma_rule in GAMMA_RULES,
                "coupler_block_scaling": self.coupler_block_scaling in BLOCK_SCALINGS,
                "num_clusters": isinstance(self.num_clusters, int) and self.num_clusters >= 0,
                "ode_atol": finite_pos(self.ode_atol),
                "ode_rtol": finite_pos(self.ode_rtol),
                "time_scale": finite_pos(self.time_scale),
                "vision_backbone": self.vision_backbone.startswith("resnet"),
                "use_group_norm": not (self.use_group_norm and self.pretrained_backbone_weights),
                "crop_shape": self.crop_shape is None
                or (len(self.crop_shape) == 2 and all(pos_int(c) for c in self.crop_shape)),
                "down_dims": n_down >= 1
                and pos_int(self.n_groups)
                and all(pos_int(d) and d % self.n_groups == 0 for d in self.down_dims),
                "horizon": pos_int(self.horizon) and self.horizon % (2**n_down) == 0,
                "n_action_steps": pos_int(self.n_action_steps)
                and self.n_action_steps <= self.horizon - self.n_obs_steps + 1,
                "ema_power": finite_pos(self.ema_power),
                "ema_inv_gamma": finite_pos(self.ema_inv_gamma),
                "ema_min_decay": 0 <= self.ema_min_decay < 1,
                "ema_max_decay": self.ema_min_decay <= self.ema_max_decay < 1,
                "optimizer_lr": finite_pos(self.optimizer_lr),
                "optimizer_betas": len(self.optimizer_betas) == 2
                and all(0 <= b < 1 for b in self.optimizer_betas),
                "optimizer_eps": finite_pos(self.optimizer_eps),
                "optimizer_weight_decay": math.isfinite(self.optimizer_weight_decay)
                and self.optimizer_weight_decay >= 0,
                "optimizer_grad_clip_norm": math.isfinite(self.optimizer_grad_clip_norm)
                and self.optimizer_grad_clip_norm >= 0,
                "scheduler_warmup_steps": isinstance(self.scheduler_warmup_steps, int)
                and self.scheduler_warmup_steps >= 0,
                "adaflow_eta": finite_pos(self.adaflow_eta),
                "objective": self.objective in OBJECTIVES,
                "time_sampling": self.time_sampling in TIME_SAMPLINGS
                and (self.time_sampling != "beta" or self.objective == "flow")
                and (self.time_sampling != "zero" or self.coupling == "teacher"),
                "shortcut_finest_steps": pos_int(self.shortcut_finest_steps)
                and self.shortcut_finest_steps >= 2
                and not self.shortcut_finest_steps & (self.shortcut_finest_steps - 1),
                "shortcut_bootstrap_fraction": isinstance(self.shortcut_bootstrap_fraction, int | float)
                and 0 <= self.shortcut_bootstrap_fraction < 1,
                "shortcut_target": self.shortcut_target in SHORTCUT_TARGETS
                and (self.shortcut_target == "current" or self.use_ema or self.objective != "shortcut"),
                "meanflow_equal_fraction": isinstance(self.meanflow_equal_fraction, int | float)
                and 0 <= self.meanflow_equal_fraction <= 1,
                "meanflow_time_mean": isinstance(self.meanflow_time_mean, int | float)
                and math.isfinite(self.meanflow_time_mean),
                "meanflow_time_std": finite_pos(self.meanflow_time_std),
                "meanflow_time_draw": self.meanflow_time_draw in INTERVAL_DRAWS,
                "meanflow_end_mean": isinstance(self.meanflow_end_mean, int | float)
                and math.isfinite(self.meanflow_end_mean),
                "meanflow_end_std": finite_pos(self.meanflow_end_std),
                "meanflow_whole_fraction": isinstance(self.meanflow_whole_fraction, int | float)
                and 0 <= self.meanflow_whole_fraction <= 1 - self.meanflow_equal_fraction,
                "meanflow_loss_power": isinstance(self.meanflow_loss_power, int | float)
                and math.isfinite(self.meanflow_loss_power)
                and self.meanflow_loss_power >= 0,
                "meanflow_loss_eps": finite_pos(self.meanflow_loss_eps),
                "meanflow_loss_reduction": self.meanflow_loss_reduction in LOSS_REDUCTIONS,
            }
        )
        return checks

    @property
    def gamma_value(self) -> float | str:
        """``gamma`` as the coupling takes it: the string ``"auto"`` or a float."""
        return "auto" if self.gamma == "auto" else float(self.gamma)

    # ---- LeRobot hooks ---------------------------------------------------------------------------

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(lr=self.optimizer_lr, betas=self.optimizer_betas, eps=self.optimizer_eps,
                           weight_decay=self.optimizer_weight_decay, grad_clip_norm=self.optimizer_grad_clip_norm)  # fmt: skip

    def get_scheduler_preset(self) -> LRSchedulerConfig:
        if self.adaflow:  # AdaFlow's head is trained at a constant learning rate
            return ConstantWithWarmupSchedulerConfig(num_warmup_steps=0)
        return CosineAnnealingWithWarmupSchedulerConfig(num_warmup_steps=self.scheduler_warmup_steps)

    def validate_features(self) -> None:
        """Checks that need the input features (called once they are known)."""
        if not self.image_features and self.robot_state_feature is None and self.env_state_feature is None:
            raise ValueError(
                f"`coupling`={self.coupling!r}: the COT policy needs at least one input among images "
                "(observation.image*), observation.state and observation.environment_state, to condition "
                "the flow on (and, for coupling='cot', to build the pairing conditions from); the dataset "
                f"has none (input features: {list(self.input_features or {})})."
            )
        if self.action_feature is None:
            raise ValueError("COT needs an `action` output feature.")
        if self.image_features:
            first_key, first = next(iter(self.image_features.items()))
            for key, ft in self.image_features.items():
                if ft.shape != first.shape:
                    raise ValueError(
                        f"`{key}` has shape {ft.shape} but `{first_key}` has {first.shape}; "
                        "all cameras must share one shape."
                    )
            if self.crop_shape is not None and (
                self.crop_shape[0] > first.shape[1] or self.crop_shape[1] > first.shape[2]
            ):
                raise ValueError(
                    f"`crop_shape` {tuple(self.crop_shape)} does not fit in the images {first.shape}."
                )
        if self.coupling == "cot":
            image_dim = self.coupler_image_dim
            if image_dim and self.pca_components > image_dim:
                raise ValueError(
                    f"`pca_components`={self.pca_components} is larger than the flattened image feature size "
                    f"{image_dim} (cameras x n_obs_steps x C x H x W)."
                )

    @property
    def coupler_image_dim(self) -> int:
        """Size of the flattened image block the coupler's PCA sees."""
        return sum(self.n_obs_steps * math.prod(ft.shape) for ft in self.image_features.values())

    @property
    def coupler_state_keys(self) -> list[str]:
        """State features the coupler joins to the PCA block, in order."""
        return [
            k
            for k, ft in (self.input_features or {}).items()
            if (ft.type is FeatureType.STATE and k == OBS_STATE) or ft.type is FeatureType.ENV
        ]

    @property
    def observation_delta_indices(self) -> list[int]:
        return list(range(1 - self.n_obs_steps, 1))

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(1 - self.n_obs_steps, 1 - self.n_obs_steps + self.horizon))

    @property
    def reward_delta_indices(self) -> None:
        return None
