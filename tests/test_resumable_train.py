"""benchmarks/resumable_train.py: which interrupted or finished runs it resumes, extends or refuses."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import resumable_train  # noqa: E402


def _run_at(work: Path, step: int, planned: int, scheduler: dict | None) -> None:
    last = work / "train" / "r" / "checkpoints" / "last"
    (last / "training_state").mkdir(parents=True)
    (last / "pretrained_model").mkdir()
    (last / "training_state" / "training_step.json").write_text(json.dumps({"step": step}))
    (last / "pretrained_model" / "train_config.json").write_text(json.dumps({"steps": planned, "scheduler": scheduler}))


@pytest.fixture
def commands(monkeypatch):
    seen = []
    monkeypatch.setattr(subprocess, "run", lambda cmd, **_: seen.append(cmd) or subprocess.CompletedProcess(cmd, 0))
    return seen


def test_a_run_without_a_schedule_is_taken_further_and_a_scheduled_one_is_refused(tmp_path, commands):
    _run_at(tmp_path / "act", 10000, 10000, None)  # ACT's preset: no scheduler
    resumable_train.train(tmp_path / "act", "r", "act", 12000, 2000, [])
    (cmd,) = commands
    assert "--resume=true" in cmd and "--steps=12000" in cmd
    _run_at(tmp_path / "flow", 6000, 12000, {"type": "diffuser", "num_warmup_steps": 500})
    with pytest.raises(SystemExit, match="started for 12000 steps, not 14000"):
        resumable_train.train(tmp_path / "flow", "r", "independent", 14000, 2000, [])
    resumable_train.train(tmp_path / "flow", "r", "independent", 12000, 2000, [])  # its own plan: resumed
    assert "--steps=12000" in commands[-1] and len(commands) == 2
    with pytest.raises(SystemExit, match="started for 10000 steps, not 8000"):  # shorter is another run
        _run_at(tmp_path / "act2", 6000, 10000, None) or resumable_train.train(tmp_path / "act2", "r", "act", 8000, 2000, [])
    assert resumable_train.train(tmp_path / "act", "r", "act", 10000, 2000, []).name == "pretrained_model"
    assert len(commands) == 2  # finished at 10000: nothing run
