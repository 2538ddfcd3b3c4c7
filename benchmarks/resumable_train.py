"""Train one state-observation run through ``lerobot_cot.data.fast_data``, resuming it if it was interrupted.

    python benchmarks/resumable_train.py --work DIR --name independent_s1000 --method independent \
        --steps 12000 --save-freq 2000 -- --seed=1000

The config is ``configs/<--config>_<--method>.json`` (default ``pusht_keypoints``; ``cup_state`` for the cup
task, with ``--dataset-root``). Everything after ``--`` goes to ``lerobot-train`` unchanged. A run whose ``checkpoints/last`` holds step
``--steps`` is finished and skipped; one with an earlier ``last`` checkpoint continues from it with
``--resume=true`` (LeRobot restores weights, optimiser, scheduler and RNG); a folder without any
checkpoint is started again from scratch. A run without a learning-rate schedule (ACT's preset) may be
taken past the steps it was started for (a budget search); a scheduled one may not. One torch thread per run, so two runs share two cores.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

from common import ROOT


def last_step(out: Path) -> int | None:
    """Training step of ``out``'s last checkpoint, or None when it has none."""
    state = out / "checkpoints" / "last" / "training_state" / "training_step.json"
    if not state.is_file():
        return None
    return int(json.loads(state.read_text())["step"])


def last_checkpoint(work: Path, name: str) -> Path:
    """``work/train/<name>``'s newest ``pretrained_model`` folder (the one :func:`train` returns)."""
    return work / "train" / name / "checkpoints" / "last" / "pretrained_model"


def train(work: Path, name: str, method: str, steps: int, save_freq: int, extra: list[str],
          threads: int = 1, dataset_root: Path | None = None, config: str = "pusht_keypoints") -> Path:
    """Train (or finish) ``work/train/<name>``; returns its last ``pretrained_model`` folder."""
    out = work / "train" / name
    log = work / "logs" / f"train_{name}.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    done = last_step(out)
    ckpt = last_checkpoint(work, name)
    if done is not None and done >= steps:
        return ckpt
    env = dict(os.environ, HF_HUB_OFFLINE="1", OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    if done is None:
        if out.exists():
            shutil.rmtree(out)  # started but never reached its first checkpoint
        root = dataset_root or work / "datasets" / "pusht_cchi_90"
        cmd = [
            sys.executable, "-m", "lerobot_cot.data.fast_data",
            f"--config_path={ROOT / 'configs' / f'{config}_{method}.json'}",
            f"--dataset.root={root}", f"--output_dir={out}", f"--job_name={name}",
            f"--steps={steps}", f"--save_freq={save_freq}", "--log_freq=100",
        ] + extra
    else:
        saved = json.loads((ckpt / "train_config.json").read_text())
        planned = saved["steps"]
        # A run without a learning-rate schedule (ACT's preset) is the same run however far it goes, so it may
        # be taken further; a scheduled run's later steps depend on its planned length.
        if planned != steps and (planned > steps or saved.get("scheduler") is not None):
            raise SystemExit(f"{out} was started for {planned} steps, not {steps}: use another --name or --work")
        cmd = [sys.executable, "-m", "lerobot_cot.data.fast_data",
               f"--config_path={ckpt / 'train_config.json'}", "--resume=true", f"--steps={steps}"]
    with open(log, "a") as f:
        f.write(f"\n# {' '.join(cmd)}\n")
        f.flush()
        rc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=env, cwd=ROOT).returncode
    if rc != 0:
        raise SystemExit(f"training {name} failed ({rc}); see {log}")
    return ckpt


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--work", type=Path, required=True)
    p.add_argument("--name", required=True)
    p.add_argument("--method", required=True, choices=["cot", "independent", "ot", "diffusion", "act"])
    p.add_argument("--steps", type=int, required=True)
    p.add_argument("--save-freq", type=int, default=2000)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--config", default="pusht_keypoints", help="configs/<CONFIG>_<method>.json")
    p.add_argument("--dataset-root", type=Path, default=None, help="default: <work>/datasets/pusht_cchi_90")
    p.add_argument("extra", nargs="*")
    a = p.parse_args()
    print(train(a.work, a.name, a.method, a.steps, a.save_freq, a.extra, a.threads, a.dataset_root, a.config))


if __name__ == "__main__":
    main()
