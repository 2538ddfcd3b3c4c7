"""The paper's 2-D moons task in quick mode: COT must beat CFM and OT-CFM at one network evaluation.

This is the check that fails when COT's pairing ignores the condition (it then equals OT-CFM, which
sends half the noise to the wrong moon).
"""

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import toy  # noqa: E402

pytestmark = pytest.mark.slow  # trains toy flows


def test_quick_mode_cot_beats_cfm_and_ot_cfm_at_nfe1_on_moons(tmp_path):
    """`benchmarks/toy.py --quick`: conditional W2^2 at euler NFE 1, with margins."""
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "toy.py"), "--quick", "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]
    w2 = {r["method"]: r["metrics"]["euler1"]["conditional"] for r in rows}
    assert w2["COT-CFM"] < 0.7 * w2["CFM"], w2
    assert w2["COT-CFM"] < 0.5 * w2["OT-CFM"], w2
    assert (tmp_path / "table.md").exists()


def test_objectives_mode_resumes_and_reports(tmp_path):
    """`toy.py --objectives`: every coupling trains the objective, the table gets its rows, and a rerun
    trains nothing again (the runs are kept per run)."""
    cmd = [sys.executable, str(ROOT / "benchmarks" / "toy.py"), "--quick", "--steps", "30", "--objectives",
           "shortcut,meanflow@0.5", "--out", str(tmp_path)]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]
    assert sorted((r["objective"], r["method"]) for r in rows) == sorted(
        (o, m) for o in ("shortcut", "meanflow@0.5") for m in toy.METHODS
    )
    assert all(math.isfinite(r["metrics"]["euler1"]["conditional"]) for r in rows)
    table = (tmp_path / "table.md").read_text()
    assert "| meanflow@0.5 | COT-CFM | 1 |" in table and "| shortcut | CFM | 1 |" in table
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0 and not [x for x in again.stdout.splitlines() if x.startswith("{")]


def test_single_cluster_cot_is_ot_cfm():
    """K = 1 reduces COT to OT-CFM: same seed, same training, identical weights."""
    task = toy.TASKS["moons"]
    torch.manual_seed(0)
    ot_model = toy.train(task, "OT-CFM", seed=1, steps=30)
    cot_model = toy.train(task, "COT-CFM", seed=1, steps=30, k=1)
    for p, q in zip(ot_model.parameters(), cot_model.parameters(), strict=True):
        assert torch.allclose(p, q, atol=1e-6)
