"""Files: atomic writes (a kill mid-write never leaves a half file under the name that loads), the
strict JSON of result files, and what a model card reads of a run's results.

Pure Python; nothing here imports LeRobot. The result-file helpers live here, below ``policy`` and
``eval``, because the policy's model card reads results that the evaluation tools write
(:mod:`lerobot_cot.eval.settings` re-exports them).
"""

import json
import math
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any


def atomic_write(path: str | Path, write: Callable[[str], None]) -> None:
    """Call ``write(tmp_name)`` on a temporary file next to ``path``, then rename it onto ``path``.

    The rename is atomic on one filesystem, so readers see the old file or the complete new one; the
    temporary file is removed if ``write`` fails.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def json_safe(obj: Any) -> Any:
    """``obj`` with every NaN or infinite float replaced by None: result files are strict JSON."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    return obj


# statistics that are undefined for too few samples and are written as null
_UNDEFINED_AS_NAN = {"trajectory_variance", "first_chunk_tv"}


def load_results(path: Path) -> dict:
    """A results JSON written by :func:`write_report` (or maze-eval), with the statistics that were
    undefined (standard errors of one episode, TV of fewer than two paths) back as NaN instead of null."""

    def restore(obj: Any) -> Any:
        if isinstance(obj, dict):
            return {
                k: float("nan") if v is None and (k.endswith("_sem") or k in _UNDEFINED_AS_NAN) else restore(v)
                for k, v in obj.items()
            }
        if isinstance(obj, list):
            return [restore(v) for v in obj]
        return obj

    return restore(json.loads(Path(path).read_text()))


def read_eval_metrics(out_dir: Path) -> dict[str, str] | None:
    """The metrics a model card shows for a training run's output folder: LeRobot's ``eval_info.json``
    (``lerobot-eval --output_dir=<that folder>``) or an ``nfe_sweep.json``; None when neither is there or
    readable (a card must never break a push)."""
    info_file, sweep_file = Path(out_dir) / "eval_info.json", Path(out_dir) / "nfe_sweep.json"
    try:
        if info_file.is_file():
            overall = json.loads(info_file.read_text()).get("overall", {})
            keys = ("avg_max_reward", "avg_sum_reward", "pc_success", "n_episodes")
            return {k: f"{overall[k]:.4g}" for k in keys if isinstance(overall.get(k), int | float)}
        if sweep_file.is_file():
            rows = load_results(sweep_file)["checkpoints"][0]["results"]
            return {
                f"{r['solver']} NFE {r['nfe_per_chunk']:.1f}: avg max coverage / success": (
                    f"{r['avg_max_reward']:.3f} / {r['success_rate']:.2f} ({r['n_episodes']} episodes)"
                )
                for r in rows
            }
    except (OSError, ValueError, KeyError, IndexError, TypeError):
        return None
    return None
