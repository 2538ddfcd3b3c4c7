"""The frozen teacher of ``coupling="teacher"`` (the pair maker is :func:`lerobot_cot.core.teacher.teacher_endpoints`).

The teacher is loaded as LeRobot loads any pretrained policy (a local ``pretrained_model`` folder or a Hub
id), frozen and in eval mode, and checked against the student: a ``cot`` policy with the student's input
and output features, ``horizon`` and ``n_obs_steps``, ``normalization_mapping`` and, when the student's
dataset stats are known (lerobot-train gives them), the normalisation stats its saved preprocessor holds;
not itself a ``coupling="teacher"`` student. Every refusal is one line. Its sampler for the pairs is
``teacher_solver`` / ``teacher_num_inference_steps`` or, when unset, the teacher config's own.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from lerobot_cot.core.objectives import check_objective_sampling
from lerobot_cot.core.solvers import check_solver

from .configuration_cot import CotConfig

# A teacher's saved stats are float32 copies of its dataset's (float64 in stats.json), maybe recomputed in
# another order: equal to the student's within these, where another dataset's differ by far more.
STATS_RTOL, STATS_ATOL = 1e-4, 1e-6
# The stats each normalisation mode reads (LeRobot's NormalizerProcessorStep); IDENTITY reads none.
MODE_STATS = {"MEAN_STD": ("mean", "std"), "MIN_MAX": ("min", "max"), "QUANTILES": ("q01", "q99"),
              "QUANTILE10": ("q10", "q90")}  # fmt: skip


def _type_name(feature: Any) -> str:
    """A feature's type as its name ("STATE"), whether it holds the enum or the string."""
    return str(getattr(feature.type, "name", feature.type))


def _features(features: dict | None) -> dict[str, tuple[str, tuple[int, ...]]]:
    return {k: (_type_name(f), tuple(f.shape)) for k, f in (features or {}).items()}


def _mode(mapping: dict, feature_type: str) -> str:
    mode = (mapping or {}).get(feature_type, "IDENTITY")
    return str(getattr(mode, "value", mode))


def saved_normalizer_stats(path: str) -> dict[str, dict[str, Tensor]] | None:
    """The stats a checkpoint's normaliser was saved with (``policy_preprocessor.json`` and the state file of
    its ``normalizer_processor`` step, as LeRobot's pipeline writes them): ``{feature: {stat: tensor}}``, or
    None when the checkpoint (folder or Hub id) has no saved preprocessor."""
    from lerobot.utils.constants import POLICY_PREPROCESSOR_DEFAULT_NAME
    from safetensors.torch import load_file

    def fetch(filename: str) -> Path | None:
        if Path(path).is_dir():
            return Path(path) / filename if (Path(path) / filename).is_file() else None
        try:
            from huggingface_hub import hf_hub_download

            return Path(hf_hub_download(repo_id=path, filename=filename))
        except Exception:  # noqa: BLE001  (not on the Hub, offline: no saved stats to compare)
            return None

    config = fetch(f"{POLICY_PREPROCESSOR_DEFAULT_NAME}.json")
    if config is None:
        return None
    steps = json.loads(config.read_text()).get("steps", [])
    state = next((s.get("state_file") for s in steps if s.get("registry_name") == "normalizer_processor"), None)
    state_path = fetch(state) if state else None
    if state_path is None:
        return {}
    stats: dict[str, dict[str, Tensor]] = {}
    for key, value in load_file(str(state_path)).items():
        feature, _, stat = key.rpartition(".")  # "observation.state.mean": the stat is after the last dot
        stats.setdefault(feature, {})[stat] = value
    return stats


def _check_normalisation(student: CotConfig, teacher: Any, where: str, student_stats: dict | None,
                         teacher_stats: dict | None) -> None:  # fmt: skip
    """Refuse (one line, naming the field) a teacher that normalises the student's features another way."""
    features = {**(student.input_features or {}), **(student.output_features or {})}
    differs = f"{where}: teacher normalisation differs from the student's:"
    for ft_type in sorted({_type_name(f) for f in features.values()}):
        t, s = _mode(teacher.normalization_mapping, ft_type), _mode(student.normalization_mapping, ft_type)
        if t != s:
            raise ValueError(f"{differs} normalization_mapping[{ft_type!r}] is {t} in the teacher, {s} in the "
                             "student; give both the same normalization_mapping.")  # fmt: skip
    if student_stats is None:  # no dataset given (a policy built by hand): nothing to compare the stats with
        return
    if teacher_stats is None:
        raise ValueError(f"{where} holds no saved normaliser (policy_preprocessor.json) to check against the "
                         "student's dataset stats; give a checkpoint written by lerobot-train.")  # fmt: skip
    tol = f"tolerance: relative {STATS_RTOL:g} + absolute {STATS_ATOL:g}"
    for key, ft in features.items():
        for stat in MODE_STATS.get(_mode(student.normalization_mapping, _type_name(ft)), ()):
            if (student_stats.get(key) or {}).get(stat) is None:
                continue  # the student's dataset has none either: its own normaliser refuses that, not this check
            s = torch.as_tensor(np.asarray(student_stats[key][stat], dtype=np.float64))
            t = (teacher_stats.get(key) or {}).get(stat)
            if t is None:
                raise ValueError(f"{differs} the teacher's saved stats have no {key} {stat}.")
            t = t.double()
            if t.shape != s.shape:
                raise ValueError(f"{differs} {key} {stat} has shape {tuple(t.shape)} in the teacher, "
                                 f"{tuple(s.shape)} in the student's dataset stats.")  # fmt: skip
            excess = (t - s).abs() - (STATS_ATOL + STATS_RTOL * s.abs())
            if bool((excess > 0).any()):
                i = int(excess.flatten().argmax())
                raise ValueError(f"{differs} {key} {stat} is {t.flatten()[i].item():.6g} in the teacher's saved "
                                 f"stats, {s.flatten()[i].item():.6g} in the student's dataset stats (element {i}; "
                                 f"{tol}); train the teacher on the student's dataset.")  # fmt: skip


def check_teacher(student: CotConfig, teacher: Any, path: str, student_stats: dict | None = None,
                  teacher_stats: dict | None = None) -> None:  # fmt: skip
    """Refuse (one line) a teacher config that cannot teach ``student``.

    With ``student_stats`` (the student's dataset stats, ``{feature: {stat: array}}``) the teacher's saved
    normaliser stats ``teacher_stats`` (:func:`saved_normalizer_stats`) must equal them, for every stat the
    student's normalisation mode reads, within a relative ``STATS_RTOL`` = 1e-4 plus an absolute
    ``STATS_ATOL`` = 1e-6 (float32 rounding of a saved copy); the normalisation modes must be equal always.
    """
    where = f"teacher_path={path!r}"
    if getattr(teacher, "type", None) != "cot":
        raise ValueError(f"{where} is a {getattr(teacher, 'type', None)!r} policy; the teacher must be a 'cot' policy.")
    if teacher.coupling == "teacher":
        raise ValueError(f"{where} was itself trained with coupling='teacher'; give it the student's teacher or a "
                         "policy trained on the dataset.")  # fmt: skip
    for name in ("horizon", "n_obs_steps"):
        if getattr(teacher, name) != getattr(student, name):
            raise ValueError(f"{where} has {name}={getattr(teacher, name)}, the student {getattr(student, name)}; "
                             "they must be equal.")  # fmt: skip
    for kind in ("input_features", "output_features"):
        t, s = _features(getattr(teacher, kind)), _features(getattr(student, kind))
        if s and t != s:
            raise ValueError(f"{where} has {kind} {t}, the student {s}; they must be equal.")
    if student.teacher_solver is None and teacher.solver == "adaflow":
        raise ValueError(f"{where} samples with solver='adaflow'; set teacher_solver to a fixed-step solver.")
    _check_normalisation(student, teacher, where, student_stats, teacher_stats)


def teacher_sampler(student: CotConfig, teacher: CotConfig) -> tuple[str, int]:
    """The (solver, num_inference_steps) the teacher's pairs are integrated with."""
    solver = student.teacher_solver or teacher.solver
    steps = student.teacher_num_inference_steps or teacher.num_inference_steps
    check_solver(solver, steps)
    check_objective_sampling(teacher.objective, solver, steps, teacher.shortcut_finest_steps)
    return solver, steps


def load_teacher(student: CotConfig, policy_class: type, dataset_stats: dict | None = None) -> Any:
    """The checked, frozen teacher policy (eval mode, no gradients), on the CPU until the first batch.

    ``dataset_stats``: the student's dataset stats, which the teacher's saved normaliser must hold (None:
    not checked)."""
    from lerobot.configs.policies import PreTrainedConfig

    path = student.teacher_path
    try:
        cfg = PreTrainedConfig.from_pretrained(path)
    except Exception as e:  # noqa: BLE001  (a missing folder, an unreachable Hub id: one line either way)
        raise ValueError(f"teacher_path={path!r}: no policy checkpoint found there ({type(e).__name__}); give a "
                         "pretrained_model folder or a Hub id.") from None  # fmt: skip
    teacher_stats = saved_normalizer_stats(path) if dataset_stats is not None else None
    check_teacher(student, cfg, path, dataset_stats, teacher_stats)
    cfg.solver, cfg.num_inference_steps = teacher_sampler(student, cfg)
    cfg.device = "cpu"
    teacher = policy_class.from_pretrained(path, config=cfg)
    return teacher.eval().requires_grad_(False)


def same_random_crop(batch: dict[str, Tensor], image_keys: list[str], crop_shape: tuple[int, int] | None,
                     generator: torch.Generator | None = None) -> dict[str, Tensor]:  # fmt: skip
    """``batch`` with every image cropped once to ``crop_shape`` at one random offset (the student's random
    crop and the teacher's centre crop of an image already that size are then both the identity, so the
    teacher's target is computed on exactly what the student sees)."""
    if not image_keys or crop_shape is None:
        return batch
    h, w = batch[image_keys[0]].shape[-2:]
    ch, cw = crop_shape
    if (h, w) == (ch, cw):
        return batch
    i = int(torch.randint(0, h - ch + 1, (1,), generator=generator))
    j = int(torch.randint(0, w - cw + 1, (1,), generator=generator))
    out = dict(batch)
    for k in image_keys:
        out[k] = batch[k][..., i : i + ch, j : j + cw]
    return out
