"""What the benchmark scripts share: where things are (the repository, the Push-T demonstrations), the
tiny-network preset of their ``--quick`` modes, and how results are written (strict JSON with paths
relative to the repository; a printed table kept next to its raw rows)."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lerobot_cot.eval.settings import json_safe
from lerobot_cot.policy.presets import TINY_NET, as_cli_args

ROOT = Path(__file__).resolve().parents[1]
# the shared Push-T human demonstrations, next to the repository (see ../shared/data/README.md)
ZARR = ROOT.parent / "shared" / "data" / "pusht_cchi_v7_replay.zarr"

# --quick networks of LeRobot's baselines: a tiny ACT, and Diffusion Policy's U-Net as TINY_NET's (less
# the fields only cot has)
ACT_QUICK = ["--policy.dim_model=16", "--policy.n_heads=2", "--policy.dim_feedforward=32", "--policy.n_encoder_layers=1",
             "--policy.n_vae_encoder_layers=1", "--policy.latent_dim=4", "--batch_size=8", "--log_freq=1"]  # fmt: skip
DP_QUICK = [a for a in as_cli_args(TINY_NET) if not a.startswith(("--policy.time_embed_dim", "--policy.spatial_softmax"))]

__all__ = ["ACT_QUICK", "DP_QUICK", "ROOT", "TINY_NET", "ZARR", "add_zarr_argument", "as_cli_args", "hide_work", "mean_sem", "mean_sem_cell", "repo_path", "save_report", "write_json"]


def add_zarr_argument(parser: argparse.ArgumentParser) -> None:
    """``--zarr``: the Push-T replay zarr (default: the shared demonstrations)."""
    parser.add_argument("--zarr", type=Path, default=ZARR, help=f"Push-T replay zarr (default {repo_path(ZARR)})")


def repo_path(path: Path) -> str:
    """``path`` relative to the repository when it lies inside it (result files name no machine paths)."""
    try:
        return str(Path(path).resolve().relative_to(ROOT))
    except ValueError:
        return str(path)


def hide_work(text: str, work: Path) -> str:
    """``text`` with the work folder (outside the repository) named ``<work>``, not by the machine's path."""
    for form in {str(Path(work).resolve()), str(work)}:
        if Path(form).is_absolute():
            text = text.replace(form, "<work>")
    return text


def mean_sem(values: list[float | None]) -> tuple[float, float]:
    """Mean and standard error of the finite values (NaN when none; the s.e. NaN for fewer than two)."""
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=np.float64)
    if v.size == 0:
        return float("nan"), float("nan")
    return float(v.mean()), float(v.std(ddof=1) / math.sqrt(v.size)) if v.size > 1 else float("nan")


def mean_sem_cell(m: float, s: float, fmt: str, signed: bool = False) -> str:
    """A table cell ``m ± s`` in ``fmt`` (``–`` for NaN; no ``±`` part when the s.e. is NaN)."""
    if not math.isfinite(m):
        return "–"
    head = fmt.replace("{:", "{:+") if signed else fmt
    return head.format(m) + ("" if not math.isfinite(s) else " ± " + fmt.format(s))


def write_json(path: Path, obj: Any, indent: int = 1) -> None:
    """Strict JSON (NaN and inf become null)."""
    Path(path).write_text(json.dumps(json_safe(obj), indent=indent, allow_nan=False))


def save_report(rows: list[dict], table: str, out: Path | None, stem: str) -> str:
    """Print ``table`` (headed by the torch thread count) and, with ``out``, write ``<stem>.json`` / ``.md``."""
    text = f"torch threads: {torch.get_num_threads()}\n\n" + table
    print(text)
    if out:
        out.mkdir(parents=True, exist_ok=True)
        write_json(out / f"{stem}.json", rows)
        (out / f"{stem}.md").write_text(text + "\n")
    return text
