"""What every evaluation tool of this package shares: the (solver, NFE) grid, loading a checkpoint as
``lerobot-eval`` does, counting network evaluations, standard errors, setting names, and result files.

:func:`run_settings` is the one loop over sampler settings (used by ``lerobot-cot-nfe-sweep`` and
``lerobot-cot-maze-eval``); :func:`read_eval_metrics` (in :mod:`lerobot_cot.core.io`, re-exported here)
is what the model card reads of a run's results.
"""

import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

# moved to core.io so that the policy's model card can read results without importing eval; kept here
# under their old names for the tools and benchmarks that import them from eval.settings
from lerobot_cot.core.io import json_safe, load_results, read_eval_metrics  # noqa: F401
from lerobot_cot.core.objectives import check_objective_sampling


def parse_grid(spec: str, policy_type: str) -> list[tuple[str, int | None]]:
    """``"euler:1,midpoint:2,dopri5"`` -> ``[("euler", 1), ("midpoint", 2), ("dopri5", None)]``."""
    out: list[tuple[str, int | None]] = []
    cot = {"euler", "midpoint", "rk4", "dopri5", "adaflow"}  # adaflow:N, N = the most steps per sample
    allowed = {"cot": cot, "diffusion": {"ddim", "ddpm"}, "act": {"act"}}[policy_type]
    for item in filter(None, (s.strip() for s in spec.split(","))):
        name, _, n = item.partition(":")
        if name not in allowed:
            raise ValueError(f"grid entry {item!r}: solver must be one of {sorted(allowed)} for {policy_type}")
        if name == "dopri5":
            out.append((name, None))
            continue
        if not n.isdigit() or int(n) < 1:
            raise ValueError(f"grid entry {item!r}: expected {name}:<positive number of evaluations>")
        if name == "act" and int(n) != 1:
            raise ValueError(f"grid entry {item!r}: ACT predicts a chunk in one pass: 'act:1'")
        out.append((name, int(n)))
    if not out:
        raise ValueError("empty grid")
    return out


def apply_setting(policy: Any, solver: str, nfe: int | None) -> None:
    """Point a loaded policy at one sampler setting (in place)."""
    if policy.config.type == "act":  # one transformer pass per chunk, nothing to set
        return
    if policy.config.type == "cot":
        policy.config.solver = solver
        if nfe is not None:
            policy.config.num_inference_steps = nfe
        return
    from lerobot_cot.cli import require

    diffusers = require("diffusers", "bench", "sampling LeRobot's Diffusion Policy")
    DDIMScheduler, DDPMScheduler = diffusers.DDIMScheduler, diffusers.DDPMScheduler  # noqa: N806

    model = policy.diffusion
    cls = DDIMScheduler if solver == "ddim" else DDPMScheduler
    model.noise_scheduler = cls.from_config(model.noise_scheduler.config)
    model.num_inference_steps = nfe


class NfeCounter:
    """Counts network calls (the U-Net's; ACT's whole model) and chunk predictions, so NFE per chunk is
    measured.

    A hooked U-Net call counts once however many samples of the batch it evaluates. With
    ``solver="adaflow"`` each sample stops when it reaches t = 1 and later calls evaluate only the
    others, so the policy's ``last_nfe`` (the batch mean of each sample's own count) is recorded too and
    :meth:`per_chunk` reports it; :meth:`calls_per_chunk` is always the batch-level count.
    """

    def __init__(self, policy: Any):
        from lerobot.policies.act.modeling_act import ACT
        from lerobot.policies.diffusion.modeling_diffusion import DiffusionConditionalUnet1d

        self.unet_calls = 0
        self.chunks = 0
        self.sample_nfe = 0.0  # sum over adaflow chunks of the policy's per-sample mean NFE
        self.sample_chunks = 0
        self._hooks = [
            m.register_forward_hook(self._on_unet)
            for m in policy.modules()
            if isinstance(m, DiffusionConditionalUnet1d | ACT)
        ]
        if not self._hooks:
            raise TypeError(f"no DiffusionConditionalUnet1d or ACT model in {type(policy).__name__}; cannot count NFE")
        self._policy = policy
        self._orig = policy.predict_action_chunk

        def counted(*args: Any, **kwargs: Any) -> Any:
            self.chunks += 1
            out = self._orig(*args, **kwargs)
            if getattr(policy.config, "solver", None) == "adaflow" and policy.last_nfe is not None:
                self.sample_nfe += float(policy.last_nfe)
                self.sample_chunks += 1
            return out

        policy.predict_action_chunk = counted

    def _on_unet(self, *_: Any) -> None:
        self.unet_calls += 1

    def reset(self) -> None:
        self.unet_calls = self.chunks = self.sample_chunks = 0
        self.sample_nfe = 0.0

    def close(self) -> None:
        """Remove the hooks and give the policy back its own ``predict_action_chunk``."""
        for h in self._hooks:
            h.remove()
        self._hooks = []
        if "predict_action_chunk" in vars(self._policy):
            del self._policy.predict_action_chunk

    def per_chunk(self) -> float:
        """Network evaluations per chunk and sample (adaflow: each sample's own, averaged)."""
        if self.sample_chunks:
            return self.sample_nfe / self.sample_chunks
        return self.calls_per_chunk()

    def calls_per_chunk(self) -> float:
        """Batch-level U-Net calls per chunk prediction."""
        return self.unet_calls / max(self.chunks, 1)


def portable_path(path: Path) -> str:
    """``path`` as result files record it: relative to the working directory when it lies inside it, so
    a results folder written on one machine names no absolute path of that machine."""
    path = Path(path)
    try:
        return str(path.resolve().relative_to(Path.cwd().resolve())) if path.is_absolute() else str(path)
    except ValueError:
        return str(path)


def sem(x: np.ndarray) -> float:
    """Standard error of the mean (NaN for fewer than two values)."""
    return float(x.std(ddof=1) / math.sqrt(len(x))) if len(x) > 1 else float("nan")


def load_config(path: Path, device: str = "cpu") -> Any:
    """The policy config of a ``pretrained_model`` folder, pointed at its weights and ``device``."""
    import lerobot.policies  # noqa: F401  (registers LeRobot's own types: act, diffusion, ...)
    from lerobot.configs.policies import PreTrainedConfig

    import lerobot_cot  # noqa: F401  (registers "cot")

    path = Path(path)
    if not (path / "config.json").is_file():
        raise FileNotFoundError(f"{path} has no config.json; pass a checkpoint's pretrained_model folder")
    cfg = PreTrainedConfig.from_pretrained(path)
    cfg.pretrained_path = path
    cfg.device = device
    return cfg


def load_for_eval(cfg: Any, path: Path, env_cfg: Any, device: str = "cpu") -> tuple[Any, ...]:
    """(policy, preprocessor, postprocessor, env preprocessor, env postprocessor), as lerobot-eval builds them."""
    from lerobot.envs.factory import make_env_pre_post_processors
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    policy = make_policy(cfg=cfg, env_cfg=env_cfg)
    policy.eval()
    pre, post = make_pre_post_processors(
        policy_cfg=cfg, pretrained_path=str(path), preprocessor_overrides={"device_processor": {"device": device}}
    )
    env_pre, env_post = make_env_pre_post_processors(env_cfg=env_cfg, policy_cfg=cfg)
    return policy, pre, post, env_pre, env_post


def setting_name(r: dict) -> str:
    """``"euler 2"`` / ``"dopri5"``: how tables and logs name a row's sampler setting."""
    return f"{r['solver']} {r['nfe_setting']}" if r["nfe_setting"] is not None else r["solver"]


def checked_env_config(cfg: Any, env_cfg: Any, path: Path) -> Any:
    """``env_cfg`` if it can feed the checkpoint at ``path``; else one line naming the feature and shapes."""
    from lerobot_cot.policy.feature_check import FeatureMismatchError, check_env_features

    try:
        check_env_features(cfg, env_cfg)  # before anything is built
    except FeatureMismatchError as e:
        raise FeatureMismatchError(f"{path}: {e}") from None
    return env_cfg


def run_settings(
    policy: Any,
    settings: list[tuple[str, int | None]],
    evaluate: Callable[[str, int | None], dict],
    label: str,
    describe: Callable[[dict], str],
    envs: Any = None,
) -> list[dict]:
    """For each (solver, NFE): point the policy at it, run ``evaluate(solver, nfe)`` (its row's metrics)
    and add the setting, the measured network evaluations per chunk and the seconds it took. ``envs``
    (LeRobot's ``make_env`` result) are closed at the end, whatever happens."""
    counter = None
    try:
        if (
            any(solver == "adaflow" for solver, _ in settings)
            and getattr(policy, "variance_head", None) is None
        ):
            raise ValueError(
                f"{label}: grid setting 'adaflow' needs a checkpoint trained with adaflow=true (a variance "
                "head); this one has none. See docs/guide.md, AdaFlow baseline."
            )
        if policy.config.type == "cot":  # a grid setting the objective cannot sample fails before any rollout
            cfg = policy.config
            for solver, nfe in settings:
                steps = cfg.num_inference_steps if nfe is None else nfe
                check_objective_sampling(cfg.objective, solver, steps, cfg.shortcut_finest_steps)
        counter = NfeCounter(policy)
        rows = []
        for solver, nfe in settings:
            apply_setting(policy, solver, nfe)
            counter.reset()
            t0 = time.perf_counter()
            metrics = evaluate(solver, nfe)
            row = {"solver": solver, "nfe_setting": nfe, "nfe_per_chunk": counter.per_chunk(),
                   "unet_calls_per_chunk": counter.calls_per_chunk(), **metrics}  # fmt: skip
            row["seconds"] = time.perf_counter() - t0
            rows.append(row)
            print(
                f"[{label}] {solver}:{nfe or 'adaptive'} NFE/chunk {row['nfe_per_chunk']:.1f} {describe(row)} "
                f"({row['seconds']:.0f} s)",
                flush=True,
            )
        return rows
    finally:
        if counter is not None:
            counter.close()
        if envs is not None:
            from lerobot.envs.utils import close_envs

            close_envs(envs)
